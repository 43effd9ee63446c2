"""`experiments/leave_one_femur_out.py`: the networks trained without one real femur, judged on it.

For each of the first ``run_folds`` entries of ``folds`` (population meshes relative to the anatomy
folder): a training dataset on the twin whose femur population leaves that femur out (deformed
instances of the others), a test set of that femur undeformed (fresh seeds), the segmenter and the
localiser trained on the first (fine-tuned from ``init_from`` when set, both at once), and both, with
the ``init_from`` models as the baseline, evaluated on the test set against the simulator's truth.
"""

import ml_collections


def get_config():
    c = ml_collections.ConfigDict()
    c.folds = ("femurs/bp3d_taro_femur_r.stl", "FemurR.stl")  # held out in turn
    c.run_folds = 2
    c.work_dir = "runs/leave_one_femur_out"  # datasets and trainings (resumable); the summary goes to --out
    c.dataset = ml_collections.ConfigDict(dict(seed=0, n_sessions=80, poses_per_session=12, workers=2,
                                               executor="local"))
    c.test = ml_collections.ConfigDict(dict(seed=12345, n_sessions=6, poses_per_session=10))
    c.segmenter = ml_collections.ConfigDict(dict(init_from="segmenter", epochs=12, patience=4))
    c.localiser = ml_collections.ConfigDict(dict(init_from="localiser", epochs=30, patience=8))
    c.labels = "auto"  # the networks' training labels: "auto" (the labeller's) | "ground_truth" (the simulator's, an oracle)
    c.docs_path = ""  # also write the markdown table here (a docs/ page)
    return c

"""Leave-one-femur-out: the segmenter and the localiser judged on a real femur they never saw.

    python experiments/leave_one_femur_out.py --out DIR [--config.run_folds=1 ...]

Per fold (experiments/configs/leave_one_femur_out.py): `mreg make-dataset` with the fold's femur
in ``anatomy.held_out`` (training data) and with ``anatomy.femur`` = that femur, undeformed (the
test set, fresh seeds); `mreg train segmenter` and `mreg train localiser` on the first, run side by
side; `mreg evaluate` of the trained and of the starting (``init_from``) checkpoints on the test set.
Every stage resumes from ``work_dir``. Writes DIR/results.json (per fold: data sizes, trained and
baseline metrics) and DIR/leave_one_femur_out.md (the paper's figures beside them).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAPER = {"weighted_iou": 0.878, "loc_error_px_mean": 5.2}
TARGETS = {"weighted_iou": 0.92, "loc_error_px_mean": 3.0}


def _mreg(*args):
    """Run one `mreg` command in a child process (its own JAX); raises on failure."""
    return subprocess.Popen([sys.executable, "-m", "mreg.cli", *map(str, args)], cwd=ROOT)


def _wait(*procs):
    codes = [p.wait() for p in procs]
    if any(codes):
        raise RuntimeError(f"a stage failed (exit codes {codes}); see its output above")


def _results(path):
    return json.loads((Path(path) / "results.json").read_text())


def _dataset(out, overrides):
    if not (Path(out) / "results.json").is_file():
        _wait(_mreg("make-dataset", "--out", out, *[f"--config.{k}={v}" for k, v in overrides.items()]))
    return _results(out)


def fold(cfg, femur, work):
    d, t = cfg.dataset, cfg.test
    train_ds = _dataset(work / "dataset", {"seed": d.seed, "n_sessions": d.n_sessions, "poses_per_session": d.poses_per_session,
                                           "workers": d.workers, "executor": d.executor, "anatomy.held_out": f"('{femur}',)"})
    test_ds = _dataset(work / "test_set", {"seed": t.seed, "n_sessions": t.n_sessions, "poses_per_session": t.poses_per_session,
                                           "n_samples": 1, "workers": d.workers, "anatomy.femur": femur})
    trainings = []
    for task in ("segmenter", "localiser"):
        c = cfg[task]
        out = work / f"train_{task}"
        if not (out / "results.json").is_file():
            trainings.append(_mreg("train", task, "--config", ROOT / "mreg" / "configs" / f"train_{task}.py",
                                   "--out", out, f"--config.data.dir={work / 'dataset'}",
                                   f"--config.train.epochs={c.epochs}", f"--config.train.patience={c.patience}",
                                   f"--config.train.init_from={c.init_from}", f"--config.data.labels={cfg.labels}",
                                   "--config.train.progress=False"))
    _wait(*trainings)
    res = {"femur": femur, "labels": cfg.labels, "train_captures": train_ds["n_captures"], "test_captures": test_ds["n_captures"],
           "train_label_iou": train_ds["auto_label_iou_mean"]}
    for task in ("segmenter", "localiser"):
        trained = _results(work / f"train_{task}")
        res[task] = {"train": {k: trained.get(k) for k in ("best_epoch", "best_val", "epochs_run", "train_seconds")}}
        for name, ckpt in (("trained", work / f"train_{task}" / "checkpoints"), ("baseline", cfg[task].init_from)):
            if not ckpt:
                continue
            out = work / f"evaluate_{task}_{name}"
            if not (out / "results.json").is_file():
                _wait(_mreg("evaluate", task, "--config", ROOT / "mreg" / "configs" / f"train_{task}.py",
                            "--out", out, f"--config.eval.checkpoint={ckpt}", f"--config.eval.data_dir={work / 'test_set'}"))
            res[task][name] = _results(out)
    return res


def _metric(res, task, name, key):
    return (res[task].get(name) or {}).get(key)


def markdown(folds):
    lines = ["# Leave-one-femur-out", "",
             "Written by `python experiments/leave_one_femur_out.py`. Each network trained on twin captures "
             "whose femurs exclude one real femur, then tested on that femur, undeformed, against the "
             "simulator's truth (its femur pixels with valid depth). Baseline: the starting checkpoints.", "",
             "| held-out femur | training labels | train / test captures | segmenter weighted IoU (baseline) | "
             "localiser error px (baseline) |",
             "|---|---|---|---|---|"]
    for r in folds:
        iou = _metric(r, "segmenter", "trained", "weighted_iou")
        iou0 = _metric(r, "segmenter", "baseline", "weighted_iou")
        px = _metric(r, "localiser", "trained", "loc_error_px_mean")
        px0 = _metric(r, "localiser", "baseline", "loc_error_px_mean")
        f = lambda v, fmt: "—" if v is None else fmt.format(v)  # noqa: E731
        lines.append(f"| `{r['femur']}` | {r['labels']} (auto-label IoU {r['train_label_iou']:.3f}) | "
                     f"{r['train_captures']} / {r['test_captures']} | {f(iou, '{:.1%}')} ({f(iou0, '{:.1%}')}) | "
                     f"{f(px, '{:.2f}')} ({f(px0, '{:.2f}')}) |")
    lines += ["", f"Paper (one cadaver, its own test set): weighted IoU {PAPER['weighted_iou']:.1%}, localisation "
              f"{PAPER['loc_error_px_mean']} px. Targets on held-out femurs: IoU ≥ {TARGETS['weighted_iou']:.0%}, "
              f"≤ {TARGETS['loc_error_px_mean']:g} px.", ""]
    return "\n".join(lines)


def main(cfg, out_dir):
    t0 = time.perf_counter()
    work = Path(cfg.work_dir)
    folds = []
    for femur in list(cfg.folds)[:int(cfg.run_folds)]:
        folds.append(fold(cfg, femur, work / Path(femur).stem))
    text = markdown(folds)
    (Path(out_dir) / "leave_one_femur_out.md").write_text(text)
    if cfg.docs_path:
        Path(cfg.docs_path).write_text(text)
    print(text)
    return {"folds": folds, "paper": PAPER, "targets": TARGETS, "seconds": time.perf_counter() - t0}


if __name__ == "__main__":
    from mreg.cli import script_main

    sys.exit(script_main(main, ROOT / "experiments" / "configs" / "leave_one_femur_out.py", description=__doc__))

"""experiments/paper.py: the paper's tracker chain as a ground truth, its tables, and the experiment end to end."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from mreg import report
from mreg.geometry import se3_np

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def paper():
    spec = importlib.util.spec_from_file_location("paper", ROOT / "experiments" / "paper.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _pose(rng, trans_mm=300.0):
    w = rng.normal(size=3)
    return se3_np.exp(np.concatenate([rng.uniform(-trans_mm, trans_mm, 3), w / np.linalg.norm(w) * rng.uniform(0.1, 3.0)]))


def test_tracker_chain_is_eq1_with_the_registrations_and_carries_the_hand_eye_error(paper):
    from mreg.sim import optical_tracker

    rng = np.random.default_rng(0)
    T_world_tracker, T_camMarker_cam, T_femurMarker_femur = _pose(rng), _pose(rng, 80.0), _pose(rng, 80.0)
    T_world_cam = np.stack([_pose(rng) for _ in range(5)])
    T_world_femur = np.stack([_pose(rng) for _ in range(5)])
    T_tracker_world = se3_np.inverse(T_world_tracker)
    T_tracker_camMarker = T_tracker_world @ T_world_cam @ se3_np.inverse(T_camMarker_cam)
    T_tracker_femurMarker = T_tracker_world @ T_world_femur @ se3_np.inverse(T_femurMarker_femur)
    T_cam_femur = se3_np.inverse(T_world_cam) @ T_world_femur
    chain = paper.tracker_chain(T_tracker_camMarker, T_tracker_femurMarker, T_camMarker_cam, T_femurMarker_femur)
    np.testing.assert_allclose(chain, T_cam_femur, atol=1e-9)  # exact calibrations: the truth
    T_cal = optical_tracker.perturb_calibration(T_camMarker_cam, 0.5, 1.0, rng)
    chain = paper.tracker_chain(T_tracker_camMarker, T_tracker_femurMarker, T_cal, T_femurMarker_femur)
    np.testing.assert_allclose(chain, optical_tracker.T_cam_femur_from_tracker(
        T_tracker_camMarker, T_tracker_femurMarker, T_cal, T_femurMarker_femur), atol=1e-9)
    np.testing.assert_allclose(chain, se3_np.inverse(T_cal) @ T_camMarker_cam @ T_cam_femur, atol=1e-9)
    assert not np.allclose(chain, T_cam_femur, atol=1e-3)


def _summaries(rng, keys, mean):
    return {k: report.summary(rng.normal(mean, 0.2, 20)) for k in keys}


def test_tables_show_the_papers_figures_beside_both_ground_truths_and_every_motion(paper):
    rng = np.random.default_rng(1)
    motion = dict(_summaries(rng, report.ERROR_KEYS[:2], 2.0), motion_seed=1, frames=30, frames_processed=20,
                  frames_without_pose=0, throughput_hz=20.0, latency_ms_median=40.0)
    res = {"static": {"truth": _summaries(rng, report.ERROR_KEYS, 0.5), "tracker_chain": _summaries(rng, report.ERROR_KEYS, 3.0),
                      "tracker_chain_vs_truth": _summaries(rng, report.ERROR_KEYS[:2], 3.5), "accepted": 19, "frames": 20},
           "dynamic": {f"motion_{k}": dict(motion, motion_seed=k) for k in (1, 2, 3, 4)},
           "update_ms": {"fixed": report.summary([40.0, 42.0]), "moving": report.summary([30.0, 31.0])},
           "false_accepts": 0, "seconds": 3.0,
           "run": {"femur": "bp3d_taro_femur_r", "static_poses": 4, "dynamic_s": 1.0, "device": "CPU"}}
    text = paper.table(res)
    assert "2.74 ± 1.13 [2.69, 2.79]" in text and "6.66 ± 3.07" in text  # Table 4
    assert "10.87 ± 5.14" in text and "8.12 ± 7.24" in text  # Table 5, motions 1 and 3
    assert "187.8 ± 14.0" in text and "182.7 ± 13.7" in text  # Table 6
    assert "| tracker chain vs the simulator's truth" in text
    assert report.summary_cell(res["static"]["tracker_chain"]["translation_mm"]) in text
    assert all(f"| motion {k} | {k} |" in text for k in (1, 2, 3, 4))  # a fourth motion has no paper figure
    assert "≤ 1: met" in text and "missed by" in text


@pytest.mark.slow
def test_paper_experiment_end_to_end_at_tiny_sizes(paper, tmp_path):
    from mreg import demo
    from mreg.config import load_config

    cfg = load_config(paper.CONFIG, ["demo.static.n_poses=2", "demo.static.frames_per_pose=2", "demo.dynamic.duration_s=0.5",
                                     f"demo.cache_dir={tmp_path / 'cache'}", "demo.track.sim.workers=1", "motions=(1, 2)",
                                     f"docs_path={tmp_path / 'paper_table.md'}"])
    out = tmp_path / "paper"
    res = paper.main(cfg, out)
    json.dumps(res)  # results.json as script_main writes it
    st = res["static"]
    assert st["frames"] == 4 and set(st) >= {"truth", "tracker_chain", "tracker_chain_vs_truth", "accepted"}
    assert set(st["truth"]) == set(st["tracker_chain"]) == set(report.ERROR_KEYS)
    assert st["truth"]["translation_mm"]["n"] == st["tracker_chain"]["translation_mm"]["n"] == st["accepted"]
    chain_mm = st["tracker_chain_vs_truth"]["translation_mm"]
    assert chain_mm["n"] == 4 and 0.0 < chain_mm["mean"] < 20.0  # the hand-eye calibration's error, at the knee
    assert list(res["dynamic"]) == ["motion_1", "motion_2"]
    assert all(m["frames"] == 15 and m["motion_seed"] == k for k, m in enumerate(res["dynamic"].values(), 1))
    sims = paper.sequence_configs(cfg.demo, (1, 2))
    one, two = (np.stack([T for *_, T in paper.frame_poses(demo.rendered(sims[name], cfg.demo.cache_dir, "")).values()])
                for name in ("motion_1", "motion_2"))
    assert not np.allclose(one, two, atol=1e-3)  # two motions of the knee
    assert len(list((tmp_path / "cache").iterdir())) == 3  # one static sequence and two motions rendered
    assert res["update_ms"]["fixed"]["n"] == 4 and res["update_ms"]["moving"]["median"] > 0
    text = (out / "table.md").read_text()
    assert "| tracker chain vs the simulator's truth" in text and "| motion 2 | 2 |" in text
    assert (tmp_path / "paper_table.md").read_text() == text
    for png in ("static_errors.png", "static_errors_tracker_chain.png", "dynamic_error_motion_1.png",
                "dynamic_error_motion_2.png"):
        assert (out / png).stat().st_size > 1000

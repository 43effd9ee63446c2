"""mreg.report (the paper beside mreg) and `mreg report` / `mreg demo` end to end."""

import json
from pathlib import Path

import numpy as np
import pytest

from mreg import cli, report


def test_summary_matches_numpy():
    x = np.random.default_rng(0).normal(2.0, 0.5, 200)
    s = report.summary(list(x) + [None, float("nan")])
    assert s["n"] == 200
    assert s["mean"] == pytest.approx(x.mean()) and s["sd"] == pytest.approx(x.std(ddof=1))
    half = 1.96 * x.std(ddof=1) / np.sqrt(200)
    np.testing.assert_allclose(s["ci95"], [x.mean() - half, x.mean() + half])
    assert report.summary([]) == {"mean": None, "sd": None, "ci95": None, "median": None, "p95_abs": None, "n": 0}


def _fake_run(tmp_path, static_mm=0.5, dynamic_mm=2.0):
    rng = np.random.default_rng(1)
    for name, mm, key in (("static", static_mm, "error"), ("dynamic", dynamic_mm, "error_delivered")):
        (tmp_path / name).mkdir()
        with open(tmp_path / name / "errors.jsonl", "w") as f:
            for i in range(30):
                e = {k: float(rng.normal(0.5, 0.1)) for k in report.ERROR_KEYS}
                e["translation_mm"] = float(mm + rng.normal(0, 0.05))
                f.write(json.dumps({"index": i, "timestamp_s": i / 30, "accepted": i != 3, key: e,
                                    "error" if key != "error" else "error_delivered": None}) + "\n")
    st = report.error_summary(report.read_errors(tmp_path / "static" / "errors.jsonl", "error"))
    dy = report.error_summary(report.read_errors(tmp_path / "dynamic" / "errors.jsonl", "error_delivered"),
                              report.ERROR_KEYS[:2])
    res = {"static": dict(st, accepted=29), "dynamic": dict(dy, frames_without_pose=0),
           "update_ms": {"static": report.summary([40.0, 42.0]), "dynamic": report.summary([30.0, 31.0])},
           "files": {"static_errors": "static/errors.jsonl", "dynamic_errors": "dynamic/errors.jsonl"},
           "seconds": 1.0, "false_accepts": 0}
    (tmp_path / "results.json").write_text(json.dumps(res))
    return res


def test_report_rebuilds_from_the_run_folder_and_says_what_is_missed(tmp_path):
    res = _fake_run(tmp_path)
    assert res["static"]["translation_mm"]["n"] == 29  # the rejected frame is not a static error
    assert cli.main(["report", str(tmp_path)]) == 0
    text = (tmp_path / "report.md").read_text()
    assert "2.74 ± 1.13" in text and "6.66 ± 3.07" in text and "187.8 ± 14.0" in text  # the paper's Tables 4-6
    assert "≤ 1: met" in text  # static translation 0.5 mm
    excess = res["dynamic"]["translation_mm"]["mean"] - 1.5
    assert f"missed by {excess:.2f}" in text  # dynamic translation 2 mm against 1.5
    for png in ("static_errors.png", "dynamic_error.png"):
        assert (tmp_path / png).stat().st_size > 1000


def test_report_of_a_folder_without_results_is_a_clear_error(tmp_path, capsys):
    assert cli.main(["report", str(tmp_path)]) == 2
    assert "no results to report" in capsys.readouterr().err


@pytest.mark.slow
def test_demo_runs_end_to_end_and_writes_the_keys_it_promises(tmp_path):
    out = tmp_path / "demo"
    assert cli.main(["demo", "--out", str(out), "--config.static.n_poses=2", "--config.static.frames_per_pose=2",
                     "--config.dynamic.duration_s=1.0", "--config.cache_dir=", "--config.overlay_every=10"]) == 0
    res = json.loads((out / "results.json").read_text())
    for section, key in (("static", "translation_mm"), ("static", "rotation_deg"), ("dynamic", "translation_mm"),
                         ("dynamic", "rotation_deg")):
        s = res[section][key]  # a mean over the poses there are (none: None, and the report says so)
        assert (s["n"] == 0 and s["mean"] is None) or (s["n"] > 0 and s["mean"] >= 0.0)
    assert res["update_ms"]["median"] > 0 and res["seconds"] > 0
    assert res["run"]["static_frames"] == 4 and res["run"]["dynamic_frames"] == 30
    assert (out / "report.md").is_file() and (out / "overlay.png").is_file()
    assert json.loads((out / "config.json").read_text())["static"]["n_poses"] == 2


@pytest.mark.slow
def test_ablations_track_each_variant_as_the_demo_does(tmp_path):
    """Three variants on one bench: a pipeline variant on the default's static frames (its frame count
    and the rendered cache shared), a dynamic-only variant; the table and the distance bins cover them."""
    import importlib.util

    import ml_collections

    from mreg.config import load_config

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("ablations", root / "experiments" / "ablations.py")
    ablations = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ablations)
    cfg = load_config(ablations.CONFIG, ["demo.static.n_poses=2", "demo.static.frames_per_pose=1", "demo.dynamic.duration_s=1.0",
                                         f"demo.cache_dir={tmp_path / 'cache'}", "distance_bins_mm=(300.0, 700.0, 1100.0)"])
    cfg.variants = ml_collections.ConfigDict({
        "default": ((), ("static", "dynamic")), "uniform_weights": (("track.tracking.weighting=uniform",), ("static",)),
        "filter_none": (("track.tracking.filter=none",), ("dynamic",))})
    out = tmp_path / "abl"
    res = ablations.main(cfg, out)
    v = res["variants"]
    assert list(v) == ["default", "filter_none", "uniform_weights"]
    assert v["default"]["static"]["frames"] == v["uniform_weights"]["static"]["frames"] == 2
    assert "dynamic" not in v["uniform_weights"] and "static" not in v["filter_none"]
    assert len(list((tmp_path / "cache").iterdir())) == 2  # one static and one dynamic sequence rendered
    assert sum(b["n"] for b in res["distance"]) == 2
    text = (out / "table.md").read_text()
    assert all(f"| {name} |" in text for name in v)
    assert (out / "ablations.png").stat().st_size > 1000 and (out / "distance.png").stat().st_size > 1000

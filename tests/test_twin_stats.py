"""experiments/twin_stats.py: its statistics on images with known answers, and a small run."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import twin_stats  # noqa: E402


def _disc(h=60, w=80, r=15):
    rows, cols = np.mgrid[:h, :w]
    return ((rows - 30) ** 2 + (cols - 40) ** 2 <= r * r).astype(np.uint8)


def test_colour_edge_ratio_is_the_edge_jump_over_the_inside_jump():
    label = _disc()
    rng = np.random.default_rng(0)
    noise = rng.normal(0, 2.0, label.shape + (3,))
    flat = np.full(label.shape + (3,), 100.0) + noise
    assert twin_stats.colour_edge_ratio(flat, label) == pytest.approx(1.0, abs=0.15)  # edge invisible in colour
    step = flat + 60.0 * label[..., None]
    # a 60-per-channel step: the jump across is about 60 * sqrt(3); inside, the median norm of two pixels' noise difference
    ratio = twin_stats.colour_edge_ratio(step, label)
    inside = np.median(np.linalg.norm(rng.normal(0, 2.0, (20000, 3)) - rng.normal(0, 2.0, (20000, 3)), axis=1))
    assert ratio == pytest.approx(60 * np.sqrt(3) / inside, rel=0.1)
    assert np.isnan(twin_stats.colour_edge_ratio(flat, np.zeros_like(label)))


def test_crop_share_and_centre_of_a_disc():
    label = _disc(r=15)
    centre = twin_stats.femur_centre_px(label)
    np.testing.assert_allclose(centre, [30, 40], atol=1e-9)
    share = twin_stats.femur_crop_share(label, centre, 40)
    assert share == pytest.approx(label.sum() / 1600)  # the whole disc lies inside the window
    assert twin_stats.femur_crop_share(label, centre, 10) == 1.0
    assert twin_stats.femur_crop_share(label, (0, 0), 20) == 0.0  # clipped at the image corner
    assert twin_stats.femur_centre_px(np.zeros_like(label)) is None


@pytest.mark.slow
def test_a_small_run_writes_every_key_with_its_target(tmp_path):
    from mreg.cli import script_main

    cfg = Path(twin_stats.__file__).parent / "configs" / "twin_stats.py"
    assert script_main(twin_stats.main, cfg, ["--out", str(tmp_path), "--config.n_sessions=2",
                                              "--config.poses_per_session=1", "--config.camera.width=640"]) == 0
    res = json.loads((tmp_path / "results.json").read_text())
    for key in twin_stats.TARGETS:
        assert key in res and key in res["targets"]
    assert res["n_frames"] == 2 and len(res["sessions"]) == 2
    assert 0 < res["femur_crop_share_mean"] < 1 and 0 < res["femur_valid_fraction_p10"] <= 1
    assert res["colour_edge_ratio"] > 1
    assert (tmp_path / "twin_stats.png").stat().st_size > 0

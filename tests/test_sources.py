"""Frame sources without librealsense: FrameDirSource over `mreg simulate`-style records, open_source."""

import subprocess
import sys

import numpy as np
import pytest

from mreg.io.frames import GroundTruth, SensorFrame, save_frame
from mreg.io.realsense import open_source
from mreg.io.sources import FrameDirSource, FrameSource, SourceError, record_index


def _record(k, H=6, W=8, truth=True):
    rec = {"rgb": np.full((H, W, 3), k, np.uint8), "xyz": np.zeros((H, W, 3), np.float32), "valid": np.zeros((H, W), bool),
           "K": np.eye(3), "timestamp_s": np.float64(10.0 + k / 30.0), "depth_unit_mm": np.float64(1.0)}
    rec["xyz"][2, 3] = (1.0, 2.0, 300.0 + k)
    rec["valid"][2, 3] = True
    if truth:
        rec.update(label=np.full((H, W), 1, np.uint8), T_cam_femur=np.eye(4) * (k + 1), T_tracker_camMarker=np.eye(4),
                   T_tracker_femurMarker=np.eye(4))
    return rec


def _write(directory, numbers, truth=True):
    for k in numbers:
        save_frame(directory / f"{k:06d}.npz", _record(k, truth=truth), require_truth=truth)
    return directory


def test_frame_dir_in_name_order_with_truth_and_gaps(tmp_path):
    _write(tmp_path / "run" / "frames", [0, 1, 2, 4, 5])
    (tmp_path / "run" / "frames" / "000002.npz").write_bytes(b"PK\x03\x04 cut")  # corrupt: skipped, counted
    src = FrameDirSource(tmp_path / "run")
    assert isinstance(src, FrameSource)
    assert src.info == {"kind": "frames", "device_id": "frames:run", "width": 8, "height": 6,
                        "fps": pytest.approx(30.0), "depth_unit_mm": 1.0, "path": str(tmp_path / "run"), "n_records": 5}
    with src:
        got = list(src.frames())
    assert [f.index for f in got] == [0, 1, 4, 5]
    assert src.stats["delivered"] == 4 and src.stats["skipped_corrupt"] == 1 and "000002.npz" in src.stats["skipped"][0]
    f = got[2]
    assert isinstance(f, SensorFrame) and isinstance(f.truth, GroundTruth)
    np.testing.assert_array_equal(f.truth.T_cam_femur, np.eye(4) * 5)
    assert f.xyz[2, 3, 2] == 304.0 and f.valid.sum() == 1 and f.rgb[0, 0, 0] == 4
    assert f.timestamp_s == pytest.approx(10.0 + 4 / 30.0) and f.device_id == "frames:run"


def test_frame_dir_flat_and_sensor_only(tmp_path):
    _write(tmp_path / "flat", [7, 8], truth=False)
    (tmp_path / "flat" / "000009.tmp.npz").write_bytes(b"half-written")  # save_frame's temporary: not a record
    with open_source(str(tmp_path / "flat")) as src:
        got = list(src)
    assert [f.index for f in got] == [7, 8] and all(f.truth is None for f in got)
    assert src.stats["skipped_corrupt"] == 0


def test_frame_dir_errors(tmp_path):
    with pytest.raises(SourceError, match="frame directory not found"):
        FrameDirSource(tmp_path / "none")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match=r"no frame records \(\*\.npz\)"):
        FrameDirSource(tmp_path / "empty")
    with pytest.raises(SourceError, match="takes no options"):
        open_source(str(tmp_path / "empty"), fps=30)


def test_open_source_refuses_other_specs(tmp_path):
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(SourceError, match=r"not a directory or a recording.*realsense:SERIAL.*\.bag or \.db3"):
        open_source(str(tmp_path / "notes.txt"))
    with pytest.raises(SourceError, match=r"'sim' \(no such file or directory\)"):
        open_source("sim")  # the tracking runner handles "sim" itself


def test_record_index():
    assert record_index("frames/000123.npz", 0) == 123
    assert record_index("cap_s2_f17.npz", 0) == 17
    assert record_index("frame.npz", 4) == 4


def test_importing_sources_stays_light():
    code = ("import sys, mreg.io.sources, mreg.io.realsense; "
            "print(sorted(m for m in ('jax', 'pyrealsense2', 'mreg.sim', 'mreg.tracking') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.slow
def test_sim_source_names_the_sessions_d415_unit():
    from mreg.config import load_config
    from mreg.configs import CONFIGS_DIR
    from mreg.sim.stream import SimSource

    cfg = load_config(CONFIGS_DIR / "simulate.py", ["static.n_poses=1", "static.frames_per_pose=1"])
    ids = [SimSource(cfg, session=s, n_frames=1).device_id for s in (0, 1)]
    units = [SimSource(cfg, session=s, n_frames=1).bench.device.unit_id for s in (0, 1)]
    assert ids == [f"sim:{u}" for u in units] and ids[0] != ids[1]  # a population: one unit per session
    cfg.camera.device.population = False
    assert SimSource(cfg, n_frames=1).device_id == f"sim:{cfg.camera.device_seed}"

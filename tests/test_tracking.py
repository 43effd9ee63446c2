"""The tracking pipeline on frames of the digital twin: acquisition, tracking, faults, the runner."""

import dataclasses
import json

import numpy as np
import pytest

from mreg.config import load_config
from mreg.geometry.pose_error import pose_errors
from mreg.io.frames import save_frame
from mreg.tracking import pipeline
from mreg.tracking.run import track

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def setup():
    from mreg.sim.stream import SimSource
    from mreg.tracking.setup import load_model_for

    # the pipeline's mechanics on the tidy bench with the networks trained on it (mreg/shipped_models/tidy): on the default
    # twin the decision (calibrated on the tidy bench) refuses most registrations and acquisition fails
    from mreg.sim.defaults import tidy_overrides

    cfg = load_config("mreg/configs/track.py", ["sim.seed=31337", "sim.static.n_poses=2",
                                                        "sim.static.frames_per_pose=4", "pace=fast",
                                                        "models.localiser=tidy/localiser", "models.segmenter=tidy/segmenter",
                                                        *tidy_overrides("sim.")])
    src = SimSource(cfg.sim)
    frames = list(src.frames())
    pipe = pipeline.Pipeline.build(cfg, load_model_for(cfg, src.bench.knee))
    return cfg, pipe, frames


def _run(pipe, frames):
    state, out = pipe.init_state(), []
    for f in frames:
        state, est = pipe.step(state, f)
        out.append(est)
    return out


def _error(pipe, est, frame):
    e = pose_errors(est.T_cam_femur, frame.truth.T_cam_femur, pipe.model.frame)
    return float(e["translation_mm"]), float(e["rotation_deg"])


def test_acquires_tracks_and_reacquires_after_the_camera_moves(setup):
    cfg, pipe, frames = setup
    ests = _run(pipe, frames)
    assert ests[0].mode == pipeline.ACQUIRE and ests[0].accepted and "localise" in ests[0].stage_ms
    for est, f in zip(ests, frames):
        if est.accepted:
            t, r = _error(pipe, est, f)
            assert t < 2.0 and r < 2.0, (est.index, t, r)
    # while tracking the localiser is off the per-frame path
    assert all("localise" not in e.stage_ms for e in ests[1:4]) and all(e.mode == pipeline.TRACK for e in ests[1:4])
    # the camera jumps to a new pose at frame 4: the tracked registration is refused, then re-acquired
    assert not ests[4].accepted and any(f.startswith("rejected") for f in ests[4].flags)
    assert any(e.accepted for e in ests[5:])
    assert any(f.startswith("reacquired_after_s") for e in ests[5:] for f in e.flags)


def test_faults_are_flagged_and_tracking_recovers(setup):
    cfg, pipe, frames = setup
    f0, f1, f2, f3 = frames[:4]
    no_depth = dataclasses.replace(f2, valid=np.zeros_like(f2.valid), xyz=np.zeros_like(f2.xyz), index=3)
    femur_gone = []  # the femur leaves the view: its pixels (and the other bones') lose their depth
    for k, f in enumerate((f2, f3, f2, f3, f2, f3, f2)):
        bone = np.isin(f.truth.label, (1, 2, 3))
        femur_gone.append(dataclasses.replace(f, valid=f.valid & ~bone, xyz=np.where(bone[..., None], 0, f.xyz),
                                              index=4 + k, timestamp_s=f0.timestamp_s + (4 + k) / 30))
    back = [dataclasses.replace(f, index=11 + k, timestamp_s=f0.timestamp_s + (11 + k) / 30) for k, f in
            enumerate((f2, f3))]
    seq = [f0, dataclasses.replace(f2, index=2)] + [no_depth] + femur_gone + back  # frame 1 dropped
    ests = _run(pipe, seq)
    assert "dropped:1" in ests[1].flags
    assert "no_depth" in ests[2].flags and not ests[2].accepted
    gone = ests[3:10]
    assert not any(e.accepted for e in gone)
    assert any("coasting" in e.flags for e in gone) and any("lost" in e.flags for e in gone)
    assert gone[-1].T_cam_femur is None  # lost: no pose is delivered
    assert ests[-1].accepted and any(f.startswith("reacquired_after_s") for e in ests[10:] for f in e.flags)
    t, r = _error(pipe, ests[-1], f3)
    assert t < 2.0 and r < 2.0


class _FailingSource:
    """Delivers some frames, then the camera is unplugged."""

    def __init__(self, frames, n_ok):
        self._frames, self.n_ok, self.info, self.closed = frames, n_ok, {"kind": "test"}, False

    def frames(self):
        from mreg.io.sources import SourceError

        yield from self._frames[:self.n_ok]
        raise SourceError("camera disconnected (test)")

    def close(self):
        self.closed = True


def test_runner_keeps_what_it_wrote_when_the_source_fails(setup, tmp_path):
    cfg, pipe, frames = setup
    src = _FailingSource(frames, 3)
    res = track(cfg, tmp_path, pipeline=pipe, source=src, progress=False)
    rows = [json.loads(line) for line in (tmp_path / "poses.jsonl").read_text().splitlines()]
    assert len(rows) == 3 == res["n_frames"] and src.closed
    assert "camera disconnected" in res["source_error"]
    assert rows[0]["accepted"] and np.asarray(rows[2]["T_cam_femur"]).shape == (4, 4)
    assert res["errors"]["translation_mm"]["max"] < 2.0 and res["false_accepts"] == 0


def test_mreg_track_command_on_a_frames_folder(setup, tmp_path):
    from mreg.cli import main

    cfg, pipe, frames = setup
    for f in frames[:3]:
        rec = {"rgb": f.rgb, "xyz": f.xyz, "valid": f.valid, "K": f.K, "timestamp_s": np.float64(f.timestamp_s)}
        save_frame(tmp_path / "frames" / f"{f.index:06d}.npz", rec, require_truth=False)
    out = tmp_path / "run"
    assert main(["track", "--source", str(tmp_path / "frames"), "--out", str(out), "--config.pace=fast",
                 "--config.models.localiser=tidy/localiser", "--config.models.segmenter=tidy/segmenter"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["n_frames"] == 3 and res["accepted"] >= 2 and "errors" not in res  # no ground truth here
    assert (out / "config.json").is_file() and len((out / "poses.jsonl").read_text().splitlines()) == 3


def test_tracks_a_librealsense_recording_of_twin_frames(setup, tmp_path):
    """Twin frames written into a real librealsense recording (z16 depth), played back and tracked:
    the poses stay within the static accuracy of the unquantised frames."""
    from mreg.io.realsense import RecordingSource, export_recording

    cfg, pipe, frames = setup
    path = export_recording(frames[:4], tmp_path / "twin.db3", depth_unit_mm=0.1)["path"]
    res = track(cfg, tmp_path / "run", pipeline=pipe, source=RecordingSource(path), progress=False)
    rows = [json.loads(line) for line in (tmp_path / "run" / "poses.jsonl").read_text().splitlines()]
    assert res["n_frames"] == 4 and all(r["accepted"] for r in rows), [r["flags"] for r in rows]
    for r, f in zip(rows, frames):
        e = pose_errors(np.asarray(r["T_cam_femur_estimated"]), f.truth.T_cam_femur, pipe.model.frame)
        assert e["translation_mm"] < 2.0 and e["rotation_deg"] < 2.0


def test_overlay_and_rerun_recording(setup, tmp_path):
    from mreg.tracking.overlay import overlay_image

    cfg, pipe, frames = setup
    state, est = pipe.step(pipe.init_state(), frames[0])
    img = overlay_image(frames[0], est, pipe.model)
    assert img.shape == frames[0].rgb.shape and img.dtype == np.uint8
    assert np.any(np.all(img == (40, 220, 60), -1))  # the registered model's outline is drawn
    pytest.importorskip("rerun")
    cfg2 = load_config("mreg/configs/track.py", ["pace=fast", "output.viewer=rerun", "output.overlay_every=2"])
    track(cfg2, tmp_path, pipeline=pipe, source=_FailingSource(frames, 3), progress=False)
    assert (tmp_path / "track.rrd").stat().st_size > 10_000
    assert sorted(p.name for p in (tmp_path / "overlays").iterdir()) == ["000000.png", "000002.png"]


def test_nothing_compiles_after_the_warm_up(setup, caplog):
    """Tracking, a loss and a re-acquisition run on programs compiled by warm_up: no frame pays for XLA."""
    import logging

    import jax

    cfg, pipe, frames = setup
    pipe.warm_up(frames[0].shape)
    jax.config.update("jax_log_compiles", True)
    try:
        with caplog.at_level(logging.WARNING):
            ests = _run(pipe, frames)
    finally:
        jax.config.update("jax_log_compiles", False)
    assert sum(e.accepted for e in ests) >= 6 and any(e.mode == pipeline.LOST for e in ests)
    compiled = [r.getMessage()[:120] for r in caplog.records if "Compiling" in r.getMessage()]
    assert compiled == []


def test_depth_correction_undoes_a_known_device_bias(setup):
    """Frames read through a unit with a smooth 3 mm bias: with the unit's correction the pipeline's poses are
    those of the unbiased frames; without it they move."""
    from mreg.data import depth_correction
    from mreg.geometry import se3_np

    cfg, pipe, frames = setup
    T_depth_colour = se3_np.translation([-15.1, 0.1, 0.3])
    gy, gx = 36, 64
    xs, ys = np.linspace(-0.66, 0.66, gx), np.linspace(-0.38, 0.38, gy)
    bias = (3.0 + 2.0 * np.sin(6.0 * xs[None, :]) * np.cos(4.0 * ys[:, None])).astype(np.float32)
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    corr = depth_correction.DepthCorrection(bias_mm=bias, x_range=f32((-0.66, 0.66)), y_range=f32((-0.38, 0.38)),
                              z_ref_mm=f32(500.0), T_depth_colour=f32(T_depth_colour),
                              T_colour_depth=f32(se3_np.inverse(T_depth_colour)))

    def biased(frame):
        p = se3_np.transform_points(T_depth_colour, frame.xyz.reshape(-1, 3).astype(np.float64))
        z = np.where(p[:, 2] > 0, p[:, 2], 1.0)
        e = np.asarray(depth_correction.error_mm(corr, p.astype(np.float32)), np.float64)
        p = p * ((z + e) / z)[:, None]
        xyz = se3_np.transform_points(se3_np.inverse(T_depth_colour), p).reshape(frame.xyz.shape)
        return dataclasses.replace(frame, xyz=np.where(frame.valid[..., None], xyz, 0.0).astype(np.float32))

    few = frames[:3]
    plain = _run(pipe, few)
    read = [biased(f) for f in few]
    corrected = _run(dataclasses.replace(pipe, depth_correction=corr), read)
    uncorrected = _run(pipe, read)
    for a, b, c in zip(plain, corrected, uncorrected):
        assert a.accepted and b.accepted
        moved = np.linalg.norm(b.T_cam_femur[:3, 3] - a.T_cam_femur[:3, 3])
        assert moved < 0.3, moved
        if c.T_cam_femur is not None:
            assert np.linalg.norm(c.T_cam_femur[:3, 3] - a.T_cam_femur[:3, 3]) > 1.0


@pytest.mark.parametrize("override, message", [("tracking.weighting=binary", "tracking.weighting must be one of"),
                                               ("tracking.filter=median", "tracking.filter: unknown pose filter")])
def test_unknown_tracking_choices_are_refused_before_anything_loads(override, message):
    from mreg.config import ConfigError

    cfg = load_config("mreg/configs/track.py", [override, "models.segmenter=/nonexistent"])
    with pytest.raises(ConfigError, match=message):
        pipeline.Pipeline.build(cfg)

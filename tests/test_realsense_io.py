"""RealSense sources with real librealsense and no camera: export -> playback round trip, broken
recordings, a live pipeline replaced by a software device, the record/export commands."""

import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

rs = pytest.importorskip("pyrealsense2")

from mreg import cli  # noqa: E402
from mreg.geometry.camera import deproject_depth  # noqa: E402
from mreg.io.frames import SensorFrame, quantise_to_z16, save_frame, sensor_frame_from_depth  # noqa: E402
from mreg.io.realsense import (RealSenseSource, RecordingSource, depth_unit_mm_from_scale, export_recording,  # noqa: E402
                               open_source, record)
from mreg.io.sources import FrameDirSource, SourceError  # noqa: E402


def _within(seconds, fn, *args, **kwargs):
    """fn(*args) in a thread; fail the test if it has not returned in ``seconds`` (librealsense may hang)."""
    out = {}

    def target():
        try:
            out["value"] = fn(*args, **kwargs)
        except BaseException as e:  # handed to the test thread
            out["error"] = e

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(seconds)
    assert not t.is_alive(), f"{getattr(fn, '__name__', fn)} did not return within {seconds} s"
    if "error" in out:
        raise out["error"]
    return out.get("value")


def _read(path, **kwargs):
    with RecordingSource(path, **kwargs) as src:
        return list(src.frames()), dict(src.stats), dict(src.info)


def synthetic_frames(n=5, H=48, W=64, indices=None, t0=12.3456789):
    """Smooth depth ramp (310-690 mm, not on the z16 grid), invalid holes, a colour pattern."""
    K = np.array([[57.3, 0.0, 31.27], [0.0, 56.9, 23.61], [0.0, 0.0, 1.0]])
    v, u = np.mgrid[0:H, 0:W]
    indices = list(range(n)) if indices is None else indices
    frames = []
    for k, index in enumerate(indices):
        z = 310.0 + 380.0 * (u / (W - 1)) * (0.6 + 0.4 * v / (H - 1)) + 0.0137 * k
        valid = np.ones((H, W), bool)
        valid[5:9, 10:20] = False  # a hole
        valid[:, :3] = False  # the left invalid band
        valid[(u + 3 * v + k) % 17 == 0] = False  # scattered dropouts
        xyz = deproject_depth(np.where(valid, z, 0.0), K).astype(np.float32)
        rgb = np.stack([(u * 4 + k) % 256, (v * 5) % 256, ((u ^ v) * 7 + 3 * k) % 256], -1).astype(np.uint8)
        frames.append(SensorFrame(rgb, xyz, valid, K, t0 + k / 30.0, "sim:415", index))
    return frames


def expected(frame, unit, K=None):
    """What playback must give for an exported frame: the frame requantised to z16, deprojected with K
    (the played-back K: librealsense stores intrinsics as float32)."""
    return sensor_frame_from_depth(frame.rgb, quantise_to_z16(frame, unit), unit, frame.K if K is None else K,
                                   frame.timestamp_s)


@pytest.mark.parametrize("unit", [0.1, 1.0])
def test_export_then_playback_is_pixel_identical(tmp_path, unit):
    frames = synthetic_frames(indices=[0, 1, 3, 4, 5])  # a dropped frame at 2
    out = tmp_path / "sim.db3"
    res = _within(30, export_recording, frames, out, depth_unit_mm=unit)
    assert res["n_frames"] == 5 and res["depth_unit_mm"] == unit
    played, stats, info = _within(30, _read, out)
    assert [f.index for f in played] == [0, 1, 3, 4, 5]
    assert stats == {"delivered": 5, "skipped_corrupt": 0, "unmatched": 0, "depth_frames_read": 5}
    assert info["depth_unit_mm"] == unit and info["device_id"] == "sim:415" and info["depth_in_colour_geometry"]
    assert (info["width"], info["height"], info["n_depth_frames"]) == (64, 48, 5)
    for orig, got in zip(frames, played):
        want = expected(orig, unit, got.K)
        np.testing.assert_array_equal(got.rgb, orig.rgb)
        np.testing.assert_array_equal(got.valid, want.valid)
        np.testing.assert_array_equal(got.xyz, want.xyz)
        np.testing.assert_allclose(got.K, orig.K, rtol=1e-7)  # librealsense keeps intrinsics as float32
        np.testing.assert_array_equal(got.xyz[..., 2], expected(orig, unit).xyz[..., 2])
        np.testing.assert_allclose(got.xyz, expected(orig, unit).xyz, atol=1e-4)  # x, y with the float64 K
        assert abs(got.timestamp_s - orig.timestamp_s) < 1e-9
        assert got.device_id == "sim:415"
        assert np.abs(got.xyz[..., 2] - orig.xyz[..., 2])[orig.valid & got.valid].max() <= unit / 2 + 1e-3


def test_depth_unit_from_scale():
    assert depth_unit_mm_from_scale(np.float32(0.0001)) == 0.1
    assert depth_unit_mm_from_scale(np.float32(0.001)) == 1.0
    assert depth_unit_mm_from_scale(9.999999747378752e-05) == 0.1


def test_export_refuses_bag_and_oversized_depth(tmp_path):
    with pytest.raises(SourceError, match=".db3 files only"):
        export_recording(synthetic_frames(1), tmp_path / "x.bag")
    f = synthetic_frames(1)[0]
    with pytest.raises(ValueError, match="exceeds 65535 units"):
        export_recording([f], tmp_path / "x.db3", depth_unit_mm=0.001)


@pytest.mark.slow
def test_playback_at_640x360_keeps_every_frame(tmp_path, capsys):
    frames = synthetic_frames(30, H=360, W=640)
    out = tmp_path / "vga.db3"
    t = time.perf_counter()
    _within(60, export_recording, frames, out)
    t_export = time.perf_counter() - t
    t = time.perf_counter()
    played, stats, _ = _within(60, _read, out)
    t_play = time.perf_counter() - t
    assert [f.index for f in played] == list(range(30)) and stats["delivered"] == 30
    np.testing.assert_array_equal(played[-1].xyz, expected(frames[-1], 0.1, played[-1].K).xyz)
    with capsys.disabled():
        print(f"\n640x360: export {30 / t_export:.0f} frames/s, playback to SensorFrames {30 / t_play:.0f} frames/s")


def test_slow_consumer_loses_nothing(tmp_path):
    out = tmp_path / "s.db3"
    export_recording(synthetic_frames(12), out)

    def slow():
        got = []
        with RecordingSource(out) as src:
            for f in src.frames():
                time.sleep(0.03)
                got.append(f.index)
        return got

    assert _within(30, slow) == list(range(12))


def test_close_mid_stream_returns(tmp_path):
    out = tmp_path / "c.db3"
    export_recording(synthetic_frames(20), out)

    def first_two():
        src = RecordingSource(out)
        it = src.frames()
        got = [next(it).index, next(it).index]
        src.close()  # librealsense's thread may be blocked on the full queue
        return got

    assert _within(20, first_two) == [0, 1]


_ABANDONED_READER = r"""
import sys
sys.path.insert(0, {root!r})
from mreg.io.realsense import RecordingSource
src = RecordingSource({path!r})
frames = src.frames()
print(next(frames).index, next(frames).index)
{close}
"""


@pytest.mark.slow
@pytest.mark.parametrize("close", ["", "src.close()"])
def test_exit_with_a_playback_open_or_closed_is_clean(tmp_path, close):
    """A playback device destroyed during interpreter finalisation aborted the process (its thread calls
    back into Python): close() releases it, and an atexit hook closes the playbacks left open."""
    out = tmp_path / "a.db3"
    export_recording(synthetic_frames(20), out)
    code = _ABANDONED_READER.format(root=os.path.dirname(os.path.dirname(__file__)), path=str(out), close=close)
    for _ in range(2):
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
        assert proc.returncode == 0 and proc.stdout.split() == ["0", "1"], proc.stderr[-2000:]


def test_broken_recordings_raise_source_error(tmp_path):
    (tmp_path / "text.bag").write_text("not a recording\n")
    (tmp_path / "text.db3").write_text("not a recording\n")
    (tmp_path / "random.db3").write_bytes(np.random.default_rng(0).bytes(50_000))
    good = tmp_path / "good.db3"
    export_recording(synthetic_frames(4), good)
    data = good.read_bytes()
    (tmp_path / "half.db3").write_bytes(data[: len(data) // 2])
    (tmp_path / "tail.db3").write_bytes(data[:-4096])
    cases = {"missing.db3": "recording not found", "missing.bag": "recording not found",
             "text.bag": "not a readable librealsense recording", "text.db3": "not a readable librealsense recording",
             "random.db3": "not a readable librealsense recording", "half.db3": "not a readable",
             "tail.db3": "not a readable"}
    for name, message in cases.items():
        with pytest.raises(SourceError, match=message) as e:
            _within(20, _read, tmp_path / name)
        assert name in str(e.value)


def _keep_topics(src, out, where):
    """A copy of the recording ``src`` with only the topics (and their messages) that match ``where``."""
    shutil.copy(src, out)
    with sqlite3.connect(out) as db:
        db.execute(f"DELETE FROM messages WHERE topic_id NOT IN (SELECT id FROM topics WHERE {where})")
        db.execute(f"DELETE FROM topics WHERE NOT ({where})")


@pytest.mark.parametrize("where, missing", [
    ("name = '/file_version'", "no device description and no depth stream and no colour stream"),
    ("name NOT LIKE '%Color%'", "no colour stream")])
def test_recording_cut_before_its_descriptions_is_refused_before_librealsense_reads_it(tmp_path, where, missing):
    """A .db3 cut before the recorder wrote the device's description (librealsense's loader spins on
    it forever, holding Python's lock) or one of its streams: a SourceError that names what is missing.
    Run in a subprocess, so that a regression fails this test instead of hanging the suite."""
    good = tmp_path / "good.db3"
    export_recording(synthetic_frames(3), good)
    cut = tmp_path / "cut.db3"
    _keep_topics(good, cut, where)
    code = (f"import sys; sys.path.insert(0, {os.path.dirname(os.path.dirname(__file__))!r})\n"
            "from mreg.io.realsense import RecordingSource\nfrom mreg.io.sources import SourceError\n"
            f"try:\n    RecordingSource({str(cut)!r})\nexcept SourceError as e:\n    print(e)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert f"cut.db3: the recording holds {missing} (the recorder stopped before writing them)" in proc.stdout


def _corrupt_depth_message(path, frame_position):
    with sqlite3.connect(path) as db:
        ids = [r[0] for r in db.execute("SELECT m.id FROM messages m JOIN topics t ON m.topic_id = t.id "
                                        "WHERE t.name LIKE '%Depth_0/image/data%' ORDER BY m.timestamp")]
        db.execute("UPDATE messages SET data = ? WHERE id = ?", (b"\x07" * 999, ids[frame_position]))


def test_corrupt_frame_ends_playback_after_the_good_frames(tmp_path):
    out = tmp_path / "cut.db3"
    export_recording(synthetic_frames(8), out)
    _corrupt_depth_message(out, 5)
    got = []

    def play():
        with RecordingSource(out) as src:
            for f in src.frames():
                got.append(f.index)

    with pytest.raises(SourceError, match=r"stopped after 5 of the file's 8 depth frames .*corrupt or truncated"):
        _within(20, play)
    assert got == [0, 1, 2, 3, 4]


_KILLED_WRITER = r"""
import os, signal, sys, time
signal.signal(signal.SIGINT, signal.default_int_handler)  # a background job's shell starts it with SIGINT ignored
sys.path.insert(0, {tests!r}); sys.path.insert(0, {root!r})
from test_realsense_io import synthetic_frames
from mreg.io.realsense import export_recording
def frames():
    for k, f in enumerate(synthetic_frames(10)):
        if k == 6:
            time.sleep({delay})
            os.kill(os.getpid(), signal.{sig})
        yield f
export_recording(frames(), {out!r})
"""


@pytest.mark.slow
@pytest.mark.parametrize("sig, delay", [("SIGINT", 0.0), ("SIGKILL", 0.0), ("SIGKILL", 0.5)])
def test_recording_cut_by_a_crash_plays_back_to_its_last_frame(tmp_path, sig, delay):
    """KeyboardInterrupt: the recorder is closed and keeps all 6 frames handed to it. SIGKILL: librealsense
    writes on its own thread, so the frames still queued there are lost (all 6 survive once it has caught up);
    what is in the file plays back and is intact."""
    out = tmp_path / "crash.db3"
    code = _KILLED_WRITER.format(tests=os.path.dirname(__file__), root=os.path.dirname(os.path.dirname(__file__)),
                                 sig=sig, delay=delay, out=str(out))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=60)
    assert proc.returncode in (-signal.SIGKILL, -signal.SIGINT), proc.stderr.decode()[-2000:]
    if sig == "SIGKILL" and delay == 0.0:
        try:
            played, stats, info = _within(20, _read, out)
        except SourceError as e:  # killed before the recorder wrote its descriptions (a loaded machine): said so
            said = ("the recorder stopped before writing them", "has no z16 depth stream", "has no rgb8/bgr8 colour stream")
            assert any(text in str(e) for text in said), str(e)
            return
    else:
        played, stats, info = _within(20, _read, out)
    indices = [f.index for f in played]
    if sig == "SIGKILL" and delay == 0.0:
        assert indices == list(range(len(indices))) and len(indices) <= 6
    else:
        assert indices == list(range(6))
    assert stats["depth_frames_read"] == info["n_depth_frames"]
    for orig, got in zip(synthetic_frames(6), played):
        np.testing.assert_array_equal(got.xyz, expected(orig, 0.1, got.K).xyz)
        np.testing.assert_array_equal(got.rgb, orig.rgb)


def test_recording_needing_alignment_is_aligned_to_colour(tmp_path):
    """A camera-style recording (depth in its own geometry, 15 mm from colour) goes through rs.align."""
    W, H = 64, 48
    out = tmp_path / "cam.db3"
    K = (60.0, 60.0, 31.0, 23.5)
    dev, (ds, dp), (cs, cp) = _software_camera(W, H, depth_K=K, colour_K=K, translation_m=(0.015, 0.0, 0.0))
    rec = rs.recorder(str(out), dev)
    for s, p in ((ds, dp), (cs, cp)):
        s.open(p)
        s.start(lambda f: None)
    for k in range(4):
        _inject(ds, dp, np.full((H, W), 500, np.uint16), 2, 100.0 + 33.3 * k, k)  # 500 mm
        _inject(cs, cp, np.full((H, W, 3), 40 + k, np.uint8), 3, 100.0 + 33.3 * k, k)
    for s in (ds, cs):
        s.stop()
        s.close()
    del rec
    played, stats, info = _within(20, _read, out)
    assert not info["depth_in_colour_geometry"] and stats["delivered"] == 4
    f = played[0]
    np.testing.assert_allclose(f.K, [[60, 0, 31], [0, 60, 23.5], [0, 0, 1]])
    # a plane at 500 mm seen from 15 mm to the right: shifted 15 / 500 * 60 = 1.8 px, no depth left of it
    assert not f.valid[:, 0].any() and f.valid[:, 2:].all()
    np.testing.assert_allclose(f.xyz[..., 2][f.valid], 500.0)


# ----------------------------------------------------------------------------- live path, no camera

def test_no_camera_connected():
    if len(rs.context().query_devices()):
        pytest.skip("a RealSense camera is connected")
    with pytest.raises(SourceError, match="no RealSense camera connected"):
        RealSenseSource()
    with pytest.raises(SourceError, match="no RealSense camera connected"):
        open_source("realsense:123456789")


def test_record_command_without_camera_is_a_clear_error(tmp_path, capsys):
    if len(rs.context().query_devices()):
        pytest.skip("a RealSense camera is connected")
    rc = cli.main(["record", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("mreg: error: no RealSense camera connected") and "Traceback" not in err


def _software_camera(W, H, depth_K, colour_K, translation_m=(0.0, 0.0, 0.0), unit_m=0.001, serial="FAKE415"):
    def stream(kind, uid, fmt, bpp, K):
        intr = rs.intrinsics()
        intr.width, intr.height = W, H
        intr.fx, intr.fy, intr.ppx, intr.ppy = K
        intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
        s = rs.video_stream()
        s.type, s.index, s.uid, s.width, s.height, s.fps, s.fmt, s.bpp, s.intrinsics = kind, 0, uid, W, H, 30, fmt, bpp, intr
        return s

    dev = rs.software_device()
    ds, cs = dev.add_sensor("Stereo Module"), dev.add_sensor("RGB Camera")
    dp = ds.add_video_stream(stream(rs.stream.depth, 0, rs.format.z16, 2, depth_K))
    cp = cs.add_video_stream(stream(rs.stream.color, 1, rs.format.rgb8, 3, colour_K))
    ds.add_read_only_option(rs.option.depth_units, unit_m)
    e = rs.extrinsics()
    e.rotation, e.translation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], list(translation_m)
    dp.register_extrinsics_to(cp, e)
    dev.register_info(rs.camera_info.serial_number, serial)
    return dev, (ds, dp), (cs, cp)


def _inject(sensor, profile, pixels, bpp, t_ms, number):
    f = rs.software_video_frame()
    f.pixels, f.stride, f.bpp = np.ascontiguousarray(pixels), pixels.shape[1] * bpp, bpp
    f.timestamp, f.domain, f.frame_number = t_ms, rs.timestamp_domain.hardware_clock, number
    f.profile = profile.as_video_stream_profile()
    sensor.on_video_frame(f)


class FakePipeline:
    """rs.pipeline's start/wait_for_frames/stop over a software device: real framesets, then a lost camera.

    ``script``: per call of wait_for_frames, "frame" (depth + colour), "depth_only" (a broken
    frameset) or an exception to raise.
    """

    def __init__(self, script, W=64, H=48):
        self.W, self.H, self.script = W, H, list(script)
        K = (57.3, 56.9, 31.27, 23.61)
        self.dev, (self.ds, self.dp), (self.cs, self.cp) = _software_camera(W, H, K, K)
        self.queues = {}
        for s, p, kind in ((self.ds, self.dp, "depth"), (self.cs, self.cp, "colour")):
            self.queues[kind] = rs.frame_queue(4, keep_frames=True)
            s.open(p)
            s.start(self.queues[kind])
        self.out = rs.frame_queue(2, keep_frames=True)
        self.parts = None
        self.block = rs.processing_block(lambda f, src: src.frame_ready(src.allocate_composite_frame(self.parts)))
        self.block.start(self.out)
        self.n, self.stopped, self.started_with = 0, False, None
        self.rgbs = []

    def start(self, config):
        self.started_with = config
        return self

    # the pipeline_profile part
    def get_device(self):
        return self.dev

    def get_stream(self, kind):
        return self.cp if kind == rs.stream.color else self.dp

    def wait_for_frames(self, timeout_ms):
        step = self.script.pop(0) if self.script else RuntimeError(f"Frame didn't arrive within {timeout_ms}")
        if isinstance(step, BaseException):
            raise step
        k, t = self.n, 1000.0 + 33.3 * self.n
        self.n += 1
        depth = np.full((self.H, self.W), 400 + k, np.uint16)
        depth[0, 0] = 0
        rgb = np.full((self.H, self.W, 3), k, np.uint8)
        self.rgbs.append(rgb)
        _inject(self.ds, self.dp, depth, 2, t, 100 + k)
        _inject(self.cs, self.cp, rgb, 3, t, 100 + k)
        d, c = self.queues["depth"].wait_for_frame(1000), self.queues["colour"].wait_for_frame(1000)
        self.parts = [d] if step == "depth_only" else [d, c]
        self.block.invoke(d)
        return self.out.wait_for_frame(1000).as_frameset()

    def stop(self):
        self.stopped = True


def test_live_source_delivers_until_the_camera_is_lost():
    fake = FakePipeline(["frame", "frame", "depth_only", "frame"])
    got = []
    with RealSenseSource(pipeline=fake, width=64, height=48, timeout_ms=100) as src:
        assert src.info["device_id"] == "FAKE415" and src.info["depth_unit_mm"] == 1.0
        with pytest.raises(SourceError, match="camera disconnected .*FAKE415.*after 3 frames"):
            for f in src.frames():
                got.append(f)
        assert src.stats == {"delivered": 3, "skipped_corrupt": 1}
    assert fake.stopped
    assert [f.index for f in got] == [100, 101, 103]  # the broken frameset's number is missing
    for f, k in zip(got, [0, 1, 3]):
        np.testing.assert_array_equal(f.rgb, fake.rgbs[k])
        # through rs.align: same geometry, yet align's pixel footprints move a few pixels' validity
        assert f.valid.mean() > 0.85
        np.testing.assert_array_equal(np.unique(f.xyz[..., 2][f.valid]), [400 + k])
        assert f.timestamp_s == pytest.approx((1000.0 + 33.3 * k) / 1000.0)
        np.testing.assert_allclose(f.K, [[57.3, 0, 31.27], [0, 56.9, 23.61], [0, 0, 1]], rtol=1e-7)


def test_unknown_preset_is_refused():
    with pytest.raises(SourceError, match="unknown visual preset 'shiny'.*high_accuracy"):
        RealSenseSource(visual_preset="shiny", pipeline=FakePipeline([]))


def test_record_closes_the_camera_on_every_exit(tmp_path):
    fake = FakePipeline(["frame"] * 5)
    res = record(tmp_path / "r.db3", {"pipeline": fake, "width": 64, "height": 48}, n_frames=3)
    assert res["n_frames"] == 3 and fake.stopped and res["device_id"] == "FAKE415" and not res["interrupted"]
    assert fake.started_with is not None  # an rs.config (with enable_record_to_file) reached the pipeline
    fake = FakePipeline(["frame", "frame", KeyboardInterrupt()])  # Ctrl-C ends the recording
    res = record(tmp_path / "r.db3", {"pipeline": fake}, seconds=60.0)
    assert res["interrupted"] and res["n_frames"] == 2 and fake.stopped
    fake = FakePipeline(["frame"])
    with pytest.raises(SourceError, match=r"camera disconnected .*r\.db3 holds the recording up to then \(1 frames"):
        record(tmp_path / "r.db3", {"pipeline": fake, "timeout_ms": 50}, seconds=10.0)
    assert fake.stopped
    with pytest.raises(SourceError, match=".db3 files only"):
        record(tmp_path / "r.bag", {"pipeline": FakePipeline([])}, n_frames=1)


# ----------------------------------------------------------------------------- commands and open_source

def _frame_dir(tmp_path, frames, unit=None):
    d = tmp_path / "sim"
    for f in frames:
        rec = {"rgb": f.rgb, "xyz": f.xyz, "valid": f.valid, "K": f.K, "timestamp_s": np.float64(f.timestamp_s),
               "T_cam_femur": np.eye(4)}
        if unit is not None:
            rec["depth_unit_mm"] = np.float64(unit)
        save_frame(d / "frames" / f"{f.index:06d}.npz", rec, require_truth=False)
    return d


def test_export_command_round_trip(tmp_path):
    frames = synthetic_frames(4)
    d = _frame_dir(tmp_path, frames, unit=1.0)
    out = tmp_path / "run"
    assert cli.main(["export-recording", "--frames", str(d), "--out", str(out)]) == 0
    path = out / "recording.db3"
    with open_source(str(path)) as src:
        assert isinstance(src, RecordingSource) and src.info["depth_unit_mm"] == 0.1  # the config's default
        played = list(src.frames())
    for orig, got in zip(frames, played):
        np.testing.assert_array_equal(got.xyz, expected(orig, 0.1, got.K).xyz)
    other = tmp_path / "elsewhere" / "x.db3"
    assert cli.main(["export-recording", "--frames", str(d), "--out", str(out), "--recording", str(other),
                     "--config.depth_unit_mm=0"]) == 0
    with RecordingSource(other) as src:
        assert src.info["depth_unit_mm"] == 1.0 and len(list(src.frames())) == 4  # the records' unit


def test_export_command_errors(tmp_path, capsys):
    assert cli.main(["export-recording", "--frames", str(tmp_path / "none"), "--out", str(tmp_path / "run")]) == 2
    assert "mreg: error: frame directory not found" in capsys.readouterr().err


def test_open_source_forms(tmp_path):
    out = tmp_path / "a.db3"
    export_recording(synthetic_frames(2), out)
    with open_source(str(out)) as src:
        assert src.info["kind"] == "recording"
    with open_source(str(_frame_dir(tmp_path, synthetic_frames(2)))) as src:
        assert isinstance(src, FrameDirSource)
    with pytest.raises(SourceError, match="recording not found"):
        open_source(str(tmp_path / "none.bag"))
    with pytest.raises(SourceError, match=r"cannot open source 'webcam' .*realsense:SERIAL.*\.db3"):
        open_source("webcam")


@pytest.mark.slow
def test_twin_frames_survive_export_and_playback(tmp_path):
    from mreg.config import load_config
    from mreg.io.frames import sensor_frame_from_record
    from mreg.sim import capture
    from mreg.sim.run import protocol_frames

    from mreg.sim.defaults import tidy_overrides

    # the tidy bench: its colour-frame points' small offsets from their pixels' rays set the tolerances below
    cfg = load_config("mreg/configs/simulate.py", ["static.n_poses=1", "static.frames_per_pose=3", *tidy_overrides()])
    bench = capture.make_bench(cfg, 0)
    rc = capture.raycaster_for(bench, np.eye(4))
    records = [capture.capture_frame(bench, s["T_world_cam"], s["T_world_femur"], timestamp_s=s["timestamp_s"],
                                     rng=np.random.default_rng(i), raycaster=rc) for i, s in enumerate(protocol_frames(bench, cfg))]
    frames = [sensor_frame_from_record(r, "sim:415", i) for i, r in enumerate(records)]
    out = tmp_path / "twin.db3"
    export_recording(frames, out)  # 0.1 mm units
    played, stats, _ = _within(30, _read, out)
    assert stats["delivered"] == 3
    for orig, got in zip(frames, played):
        np.testing.assert_array_equal(got.rgb, orig.rgb)
        np.testing.assert_array_equal(got.valid, orig.valid)
        np.testing.assert_array_equal(got.xyz, expected(orig, 0.1, got.K).xyz)
        v = orig.valid
        assert np.abs(got.xyz[..., 2] - orig.xyz[..., 2])[v].max() <= 0.05 + 1e-4
        # the twin's colour-frame points sit slightly off their pixel's ray (median 0.02 mm); z16 puts them on it
        assert np.median(np.linalg.norm(got.xyz - orig.xyz, axis=-1)[v]) < 0.05

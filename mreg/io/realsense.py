"""Intel RealSense sources and recordings (librealsense through pyrealsense2, imported when used).

- ``RealSenseSource``: a live D400 camera (``rs.pipeline``), depth z16 + colour rgb8 in one
  mode, depth aligned to colour with ``rs.align(rs.stream.color)``.
- ``RecordingSource``: playback of a librealsense recording (.db3, or a ROS1 .bag as older
  librealsense versions wrote them), not in real time by default, aligned to colour as live.
- ``record``: a live camera into a recording (``rs.config.enable_record_to_file``).
- ``export_recording``: SensorFrames (the digital twin's) into a recording through an
  ``rs.software_device`` and ``rs.recorder``, so a recording of the twin plays back through
  exactly the code path of a camera's recording.
- ``open_source``: the source a spec names (a live camera, a recording or a folder of frame
  records, ``mreg.io.sources.FrameDirSource``).

Frames: ``SensorFrame`` (mreg.io.frames). ``timestamp_s`` = the frameset's timestamp (ms) / 1000;
``depth_unit_mm`` = the depth sensor's depth scale (metres) x 1000, read as the shortest
decimal of the float32 librealsense stores (0.0001 m -> 0.1 mm); ``K`` = the colour stream's
intrinsics (float32 in librealsense); ``index`` = the depth frame's frame number.
The file layout and what an exported recording holds: data_specs/recording.md.

librealsense 2.59 facts the code is built on (tests/test_realsense_io.py checks them):
- ``rs.recorder`` writes .db3 (ROS2 sqlite) only, on its own thread, committing each frame:
  a recording cut by a crash plays back up to the last frame that thread wrote.
- Playback starts reading when the first sensor starts and drops the frames of a sensor not
  yet started, so pipeline playback (``enable_device_from_file`` + ``rs.pipeline``) loses
  first frames now and then, and its framesets also pair a new depth frame with the previous
  colour frame. ``pause()`` before the start avoids the loss but ``resume()`` then blocks for
  10 s now and then (data_specs/recording.md has the counts). Playback
  here drives the recording's sensors directly: ``context.load_device``, real time off, the
  frame callback holds the first frame until both sensors are started, every frame goes into
  a bounded queue (the blocking put holds non-real-time playback back instead of dropping),
  depth and colour are paired by timestamp here and the pair made one frameset for ``rs.align``.
- A corrupt frame inside a recording stops librealsense's playback there without an error;
  for .db3 the number of depth frames in the file (its sqlite ``messages`` table) tells a
  premature stop from the end, and the source raises SourceError after the last good frame.
- ``rs.align`` is not the identity on a depth image already in the colour geometry (it moves
  some pixels at the edges of holes), so a recording whose depth stream has the colour
  intrinsics and identity extrinsics to colour (an export) passes depth through unchanged.
- A playback device destroyed during interpreter finalisation calls back into Python from its
  thread and aborts the process, so ``RecordingSource.close`` releases it (and an atexit hook
  closes playbacks left open).
"""

from __future__ import annotations

import atexit
import contextlib
import fnmatch
import itertools
import queue
import sqlite3
import threading
import time
import weakref
from pathlib import Path

import numpy as np

from mreg.io.frames import FrameError, SensorFrame, quantise_to_z16, sensor_frame_from_depth, validate_sensor_frame
from mreg.io.sources import FrameDirSource, FrameSource, SourceError, record_index

VISUAL_PRESETS = ("custom", "default", "hand", "high_accuracy", "high_density", "medium_density",
                  "remove_ir_pattern", "edge_enhancement")  # librealsense rs400_visual_preset names
RECORDING_SUFFIXES = (".bag", ".db3")
ACCEPTED_FORMS = ('"realsense" (first camera found)', '"realsense:SERIAL"',
                  "a recording path ending .bag or .db3", "a directory of frame records (DIR/frames/*.npz or DIR/*.npz)")
_END = object()  # playback finished (the status callback's marker in the frame queue)
_PLAYING = weakref.WeakSet()  # RecordingSources whose sensors run: stopped at exit (see _stop_all_playback)


def _rs():
    try:
        import pyrealsense2 as rs
    except ImportError as e:
        raise SourceError("pyrealsense2 is not installed (pip install pyrealsense2); it is needed for cameras and recordings") from e
    return rs


def depth_unit_mm_from_scale(scale_m):
    """Depth unit in mm from ``get_depth_scale()`` (metres, a float32): 9.9999997e-05 -> 0.1."""
    unit_m = float(np.format_float_positional(np.float32(scale_m), unique=True, trim="-"))
    return round(unit_m * 1000.0, 12)


def intrinsics_to_K(intr):
    """3x3 float64 K from ``rs.intrinsics`` (librealsense pixel centres are integers, as mreg's)."""
    return np.array([[intr.fx, 0.0, intr.ppx], [0.0, intr.fy, intr.ppy], [0.0, 0.0, 1.0]], np.float64)


def _frame_to_sensor(depth, colour, timestamp_ms, depth_unit_mm, K, device_id, index, bgr=False):
    """Aligned depth + colour rs frames -> SensorFrame (the arrays are copied out of librealsense)."""
    rgb = np.array(np.asanyarray(colour.get_data()), np.uint8)
    if bgr:
        rgb = rgb[..., ::-1].copy()
    z16 = np.array(np.asanyarray(depth.get_data()), np.uint16)
    if z16.shape != rgb.shape[:2]:
        raise FrameError(f"aligned depth {z16.shape} and colour {rgb.shape[:2]} differ in size")
    return sensor_frame_from_depth(rgb, z16, depth_unit_mm, K, timestamp_ms / 1000.0, device_id, index)


# ----------------------------------------------------------------------------- live camera

class RealSenseSource(FrameSource):
    """A live D400 camera: depth z16 + colour rgb8 at ``width`` x ``height`` @ ``fps``, depth aligned to colour.

    ``serial``: the camera to open (None: the first found). ``visual_preset``: a librealsense
    rs400 visual preset name (``VISUAL_PRESETS``), applied to the depth sensor.
    ``timeout_ms``: how long ``wait_for_frames`` waits before the camera counts as lost.
    ``record_to``: also record the camera's streams to this .db3 (see ``record``).
    ``pipeline``: an object with rs.pipeline's ``start(config)``, ``wait_for_frames(ms)`` and
    ``stop()`` used instead of a real pipeline (device enumeration is then skipped); tests
    inject one that yields software-device framesets.

    Raises SourceError: no camera connected, serial not found, mode not supported; from
    ``frames()``: "camera disconnected" when frames stop arriving (after every frame before).
    A frameset without depth or colour is skipped and counted (``stats["skipped_corrupt"]``).
    """

    def __init__(self, serial=None, width=640, height=360, fps=30, visual_preset="default", timeout_ms=5000,
                 record_to=None, pipeline=None):
        rs = _rs()
        if visual_preset not in VISUAL_PRESETS:
            raise SourceError(f"unknown visual preset {visual_preset!r}; librealsense rs400 presets: {', '.join(VISUAL_PRESETS)}")
        self._rs = rs
        self.timeout_ms = int(timeout_ms)
        self.stats = {"delivered": 0, "skipped_corrupt": 0}
        self._pipeline = None
        if pipeline is None:
            devices = list(rs.context().query_devices())
            if not devices:
                raise SourceError("no RealSense camera connected (librealsense found no device); "
                                  "connect a D400 camera, or play a recording (a .db3/.bag path) instead")
            serials = [d.get_info(rs.camera_info.serial_number) for d in devices]
            if serial and serial not in serials:
                raise SourceError(f"no RealSense camera with serial {serial}; connected: {', '.join(serials)}")
            pipeline = rs.pipeline()
        config = rs.config()
        if serial:
            config.enable_device(str(serial))
        config.enable_stream(rs.stream.depth, int(width), int(height), rs.format.z16, int(fps))
        config.enable_stream(rs.stream.color, int(width), int(height), rs.format.rgb8, int(fps))
        if record_to is not None:
            config.enable_record_to_file(str(record_to))
        try:
            profile = pipeline.start(config)
        except RuntimeError as e:
            raise SourceError(f"could not start RealSense camera {serial or '(first found)'} at {width}x{height} @ {fps} fps "
                              f"(depth z16 + colour rgb8): {e}") from e
        self._pipeline = pipeline
        try:
            device = profile.get_device()
            depth_sensor = device.first_depth_sensor()
            preset = None
            if depth_sensor.supports(rs.option.visual_preset):
                depth_sensor.set_option(rs.option.visual_preset, float(getattr(rs.rs400_visual_preset, visual_preset)))
                preset = visual_preset
            self.depth_unit_mm = depth_unit_mm_from_scale(depth_sensor.get_depth_scale())
            colour = profile.get_stream(rs.stream.color).as_video_stream_profile()
            self.K = intrinsics_to_K(colour.get_intrinsics())
            self.device_id = str(device.get_info(rs.camera_info.serial_number))
        except RuntimeError as e:
            self.close()
            raise SourceError(f"RealSense camera {serial or ''} started but could not be read: {e}") from e
        self._align = rs.align(rs.stream.color)
        self.info = {"kind": "realsense", "device_id": self.device_id, "width": int(width), "height": int(height),
                     "fps": float(fps), "depth_unit_mm": self.depth_unit_mm, "path": str(record_to) if record_to else None,
                     "visual_preset": preset}

    def frames(self):
        while self._pipeline is not None:
            try:
                frameset = self._pipeline.wait_for_frames(self.timeout_ms)
            except RuntimeError as e:
                if self._pipeline is None:  # closed while waiting
                    return
                raise SourceError(f"camera disconnected or stopped delivering frames (RealSense {self.device_id}, "
                                  f"after {self.stats['delivered']} frames, timeout {self.timeout_ms} ms): {e}") from e
            try:
                depth_raw = frameset.get_depth_frame()
                if not depth_raw or not frameset.get_color_frame():
                    raise FrameError("frameset without a depth or a colour frame")
                index = int(depth_raw.get_frame_number())
                aligned = self._align.process(frameset)
                frame = _frame_to_sensor(aligned.get_depth_frame(), aligned.get_color_frame(), frameset.get_timestamp(),
                                         self.depth_unit_mm, self.K, self.device_id, index)
            except (RuntimeError, FrameError):
                self.stats["skipped_corrupt"] += 1
                continue
            self.stats["delivered"] += 1
            yield frame

    def close(self):
        pipeline, self._pipeline = self._pipeline, None
        if pipeline is not None:
            with contextlib.suppress(RuntimeError):
                pipeline.stop()  # also closes a recording (enable_record_to_file) properly


# ----------------------------------------------------------------------------- playback

def db3_depth_frame_count(path):
    """Number of depth image messages in a .db3 recording (its sqlite tables), None if unreadable."""
    try:
        with contextlib.closing(sqlite3.connect(f"file:{Path(path).resolve()}?mode=ro", uri=True)) as db:
            (n,) = db.execute("SELECT COUNT(*) FROM messages m JOIN topics t ON m.topic_id = t.id "
                              "WHERE t.name LIKE '%/Depth\\_%/image/data%' ESCAPE '\\'").fetchone()
        return int(n)
    except sqlite3.Error:
        return None


def db3_missing_descriptions(path):
    """What a .db3 recording lacks of the descriptions librealsense needs before any frame: the
    device's info and the depth and colour streams' info topics. [] when all are there; None when
    the file's tables cannot be read. (librealsense's loader spins forever, holding Python's lock,
    on a file cut before these were written, so they are checked here first.)"""
    try:
        with contextlib.closing(sqlite3.connect(f"file:{Path(path).resolve()}?mode=ro", uri=True)) as db:
            names = [row[0] for row in db.execute("SELECT name FROM topics")]
    except sqlite3.Error:
        return None
    wanted = {"device description": "/device_*/info", "depth stream": "/device_*/sensor_*/Depth_*/info",
              "colour stream": "/device_*/sensor_*/Color_*/info"}
    return [what for what, pattern in wanted.items() if not any(fnmatch.fnmatchcase(n, pattern) for n in names)]


def _is_identity(extrinsics, tol=1e-6):
    return (np.allclose(np.reshape(extrinsics.rotation, 9), np.eye(3).ravel(), atol=tol)
            and np.allclose(extrinsics.translation, 0.0, atol=tol))


def _same_intrinsics(a, b):
    return (a.width, a.height) == (b.width, b.height) and np.allclose([a.fx, a.fy, a.ppx, a.ppy], [b.fx, b.fy, b.ppx, b.ppy])


class RecordingSource(FrameSource):
    """Frames of a librealsense recording (.db3 or .bag), depth aligned to colour, to its end.

    ``real_time=False`` reads as fast as the consumer takes frames (no frame is dropped);
    True plays at the recorded pace. ``timeout_ms``: a playback that delivers nothing for this
    long counts as stalled (SourceError). Depth and colour frames are paired by timestamp
    (within half a frame period); a frame without a partner is counted in
    ``stats["unmatched"]``. A depth stream already in the colour geometry (colour intrinsics,
    identity extrinsics: ``mreg export-recording``) is passed through; any other is aligned
    with ``rs.align(rs.stream.color)``.

    Raises SourceError: missing file, not a librealsense recording (foreign or truncated
    file; a .db3 cut before its device and stream descriptions), no z16 depth or no
    rgb8/bgr8 colour stream; from ``frames()``: playback that stops
    before the file's last depth frame (.db3: corrupt or truncated there), or stalls.
    """

    def __init__(self, path, real_time=False, timeout_ms=5000):
        rs = _rs()
        self._rs = rs
        self.path = Path(path)
        self.timeout_ms = int(timeout_ms)
        if not self.path.is_file():
            raise SourceError(f"recording not found: {self.path}")
        if self.path.suffix.lower() not in (".bag", ".db3"):
            raise SourceError(f"{self.path}: a recording must be a .db3 or .bag file")
        if self.path.suffix.lower() == ".db3":
            missing = db3_missing_descriptions(self.path)
            if missing is None:
                raise SourceError(f"{self.path}: not a readable librealsense recording (not an sqlite file, or corrupt)")
            if missing:
                raise SourceError(f"{self.path}: the recording holds no {' and no '.join(missing)} "
                                  "(the recorder stopped before writing them)")
        self._ctx = rs.context()
        try:
            self._device = self._ctx.load_device(str(self.path))
        except RuntimeError as e:
            raise SourceError(f"{self.path}: not a readable librealsense recording (foreign, truncated or corrupt): {e}") from e
        self._playback = self._device.as_playback()
        self._playback.set_real_time(bool(real_time))
        self._pick_streams()
        self.device_id = self._device_id()
        self.n_depth_frames = db3_depth_frame_count(self.path) if self.path.suffix.lower() == ".db3" else None
        self.stats = {"delivered": 0, "skipped_corrupt": 0, "unmatched": 0, "depth_frames_read": 0}
        c = self._colour_profile
        self.info = {"kind": "recording", "device_id": self.device_id, "width": c.width(), "height": c.height(),
                     "fps": float(c.fps()), "depth_unit_mm": self.depth_unit_mm, "path": str(self.path),
                     "depth_in_colour_geometry": not self._needs_align, "n_depth_frames": self.n_depth_frames}
        self._queue = queue.Queue(maxsize=8)
        self._closing = threading.Event()
        self._listening = threading.Event()  # both sensors started
        self._state = "new"  # new -> playing -> stopped

    def _pick_streams(self):
        rs = self._rs
        depth = colour = None
        for sensor in self._device.query_sensors():
            for p in sensor.get_stream_profiles():
                if p.stream_type() == rs.stream.depth and p.format() == rs.format.z16 and depth is None:
                    depth = (sensor, p.as_video_stream_profile())
                elif p.stream_type() == rs.stream.color and p.format() in (rs.format.rgb8, rs.format.bgr8) and colour is None:
                    colour = (sensor, p.as_video_stream_profile())
        if depth is None or colour is None:
            raise SourceError(f"{self.path}: the recording has no {'z16 depth' if depth is None else 'rgb8/bgr8 colour'} stream")
        (self._depth_sensor, self._depth_profile), (self._colour_sensor, self._colour_profile) = depth, colour
        self._bgr = colour[1].format() == rs.format.bgr8
        self.depth_unit_mm = depth_unit_mm_from_scale(self._depth_sensor.as_depth_sensor().get_depth_scale())
        di, ci = self._depth_profile.get_intrinsics(), self._colour_profile.get_intrinsics()
        self.K = intrinsics_to_K(ci)
        try:
            identity = _is_identity(self._depth_profile.get_extrinsics_to(self._colour_profile))
        except RuntimeError:  # no extrinsics recorded between the streams
            identity = False
        self._needs_align = not (identity and _same_intrinsics(di, ci))

    def _device_id(self):
        rs = self._rs
        if self._device.supports(rs.camera_info.serial_number):
            return str(self._device.get_info(rs.camera_info.serial_number))
        return self.path.name

    # librealsense threads -> the frame queue
    def _on_frame(self, frame):
        # Playback starts with the first sensor's start; holding its first frame here holds the
        # reader until the second sensor listens (otherwise its first frames are dropped).
        while not self._listening.wait(0.1):
            if self._closing.is_set():
                return
        frame.keep()
        self._put(frame)

    def _on_status(self, status):
        if status == self._rs.playback_status.stopped:
            self._put(_END)

    def _put(self, item):
        while not self._closing.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return
            except queue.Full:
                pass

    def _start(self):
        if self._state != "new":
            raise SourceError(f"{self.path}: frames() was already called; open the recording again to replay it")
        self._state = "playing"
        self._playback.set_status_changed_callback(self._on_status)
        for sensor, profile in ((self._depth_sensor, self._depth_profile), (self._colour_sensor, self._colour_profile)):
            sensor.open(profile)
        _PLAYING.add(self)
        for sensor in (self._depth_sensor, self._colour_sensor):
            sensor.start(self._on_frame)
        self._listening.set()

    def _next_items(self):
        """Frames from the queue until playback ends (then what is still queued), or SourceError on a stall."""
        while True:
            try:
                item = self._queue.get(timeout=self.timeout_ms / 1000.0)
            except queue.Empty:
                raise SourceError(f"{self.path}: playback stalled: no frame for {self.timeout_ms} ms after "
                                  f"{self.stats['depth_frames_read']} depth frames") from None
            if item is _END:
                break
            yield item
        while True:  # frames a dispatcher thread queued after the status callback
            try:
                item = self._queue.get(timeout=0.05)
            except queue.Empty:
                return
            if item is not _END:
                yield item

    def frames(self):
        rs = self._rs
        self._start()
        aligner = _Aligner(rs) if self._needs_align else None
        tol_ms = 500.0 / max(self.info["fps"], 1.0)
        pending = {rs.stream.depth: [], rs.stream.color: []}
        last_index = None
        try:
            for f in self._next_items():
                kind = f.get_profile().stream_type()
                if kind not in pending:
                    continue
                if kind == rs.stream.depth:
                    self.stats["depth_frames_read"] += 1
                pending[kind].append(f)
                for depth, colour in _pair(pending[rs.stream.depth], pending[rs.stream.color], tol_ms, self.stats):
                    index = int(depth.get_frame_number())
                    try:
                        if aligner is not None:
                            depth = aligner.align(depth, colour)
                        frame = _frame_to_sensor(depth, colour, colour.get_timestamp(), self.depth_unit_mm, self.K,
                                                 self.device_id, index, self._bgr)
                    except (RuntimeError, FrameError):
                        self.stats["skipped_corrupt"] += 1
                        continue
                    self.stats["delivered"] += 1
                    last_index = index
                    yield frame
            self.stats["unmatched"] += len(pending[rs.stream.depth]) + len(pending[rs.stream.color])
            n_file, n_read = self.n_depth_frames, self.stats["depth_frames_read"]
            if n_file is not None and n_read < n_file:
                raise SourceError(f"{self.path}: playback stopped after {n_read} of the file's {n_file} depth frames "
                                  f"(last frame delivered: {last_index}): the recording is corrupt or truncated there")
        finally:
            self._stop()

    def _stop(self):
        if self._state == "stopped":  # also the frames() generator collected at exit, module globals gone
            return
        self._closing.set()
        while True:  # frees a librealsense thread blocked on a full queue
            try:
                self._queue.get_nowait()
            except Exception:
                break
        if self._state == "playing":
            for sensor in (self._depth_sensor, self._colour_sensor):
                for step in (sensor.stop, sensor.close):
                    try:
                        step()
                    except Exception:
                        pass
        # Release the playback device now: destroyed later, during interpreter finalisation, its
        # thread calls the status callback into Python and the process aborts.
        self._depth_sensor = self._colour_sensor = self._depth_profile = self._colour_profile = None
        self._playback = self._device = self._ctx = None
        self._state = "stopped"
        _PLAYING.discard(self)

    def close(self):
        self._stop()


@atexit.register
def _stop_all_playback():
    """Stop playbacks left open: a librealsense thread calling back into a finalising interpreter aborts it."""
    for source in list(_PLAYING):
        source.close()


def _pair(depths, colours, tol_ms, stats):
    """Yield (depth, colour) pairs of the oldest pending frames whose timestamps agree within tol_ms.

    The older of two disagreeing frames can have no partner any more (frames arrive in time
    order per stream) and is dropped, counted in ``stats["unmatched"]``.
    """
    while depths and colours:
        td, tc = depths[0].get_timestamp(), colours[0].get_timestamp()
        if abs(td - tc) <= tol_ms:
            yield depths.pop(0), colours.pop(0)
        else:
            (depths if td < tc else colours).pop(0)
            stats["unmatched"] += 1


class _Aligner:
    """``rs.align(rs.stream.color)`` for a depth and a colour frame that arrived separately.

    rs.align takes a frameset; a processing block makes one from the pair.
    """

    def __init__(self, rs):
        self._align = rs.align(rs.stream.color)
        self._out = rs.frame_queue(2, keep_frames=True)
        self._pair = None
        self._block = rs.processing_block(lambda f, src: src.frame_ready(src.allocate_composite_frame(list(self._pair))))
        self._block.start(self._out)

    def align(self, depth, colour):
        self._pair = (depth, colour)
        self._block.invoke(depth)
        frameset = self._out.wait_for_frame(5000).as_frameset()
        return self._align.process(frameset).get_depth_frame()


# ----------------------------------------------------------------------------- writing recordings

def _require_db3(path):
    path = Path(path)
    if path.suffix.lower() != ".db3":
        raise SourceError(f"{path}: librealsense 2.59 records .db3 files only (rs.recorder refuses other names)")
    return path


def record(out_path, source_kwargs, seconds=None, n_frames=None):
    """Record a live camera to ``out_path`` (.db3) for ``seconds`` (wall clock) or ``n_frames`` frames.

    ``source_kwargs`` go to ``RealSenseSource`` (serial, width, height, fps, visual_preset,
    timeout_ms, pipeline). The recording holds the camera's raw streams (depth in the depth
    imager's geometry, colour, their intrinsics and extrinsics); playback aligns it. Ctrl-C
    (KeyboardInterrupt) ends the recording early (``interrupted`` True); a camera lost
    mid-recording raises SourceError naming the file and the frames delivered. The camera and
    its recorder are stopped on every exit, and the frames written before stay playable.
    Returns a dict: path, n_frames (delivered while recording), seconds, interrupted,
    device_id, stats, width, height, fps, depth_unit_mm.
    """
    if (seconds is None) == (n_frames is None):
        raise ValueError("give exactly one of seconds and n_frames")
    out_path = _require_db3(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    if out_path.exists():
        out_path.unlink()
    source = RealSenseSource(record_to=out_path, **source_kwargs)
    n, t0, interrupted = 0, time.monotonic(), False
    try:
        for _ in source.frames():
            n += 1
            if (n_frames is not None and n >= n_frames) or (seconds is not None and time.monotonic() - t0 >= seconds):
                break
    except KeyboardInterrupt:
        interrupted = True
    except SourceError as e:
        raise SourceError(f"{e}; {out_path} holds the recording up to then ({n} frames delivered)") from e
    finally:
        source.close()
    return {"path": str(out_path), "n_frames": n, "seconds": time.monotonic() - t0, "interrupted": interrupted,
            "device_id": source.device_id, "stats": dict(source.stats), "width": source.info["width"],
            "height": source.info["height"], "fps": source.info["fps"], "depth_unit_mm": source.depth_unit_mm}


def _as_sensor_frames(frames):
    """SensorFrames from SensorFrames or frame-record paths (records are read with their depth_unit_mm)."""
    from mreg.io.frames import load_frame, sensor_frame_from_record

    for position, f in enumerate(frames):
        if isinstance(f, SensorFrame):
            yield f, None
        else:
            record_ = load_frame(f, require_truth=False)
            unit = record_.get("depth_unit_mm")
            yield (sensor_frame_from_record(record_, index=record_index(f, position)),
                   float(unit) if unit is not None else None)


def _software_stream(rs, kind, uid, W, H, fps, fmt, bpp, K):
    intr = rs.intrinsics()
    intr.width, intr.height = W, H
    intr.fx, intr.fy, intr.ppx, intr.ppy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
    s = rs.video_stream()
    s.type, s.index, s.uid, s.width, s.height, s.fps, s.fmt, s.bpp, s.intrinsics = kind, 0, uid, W, H, int(fps), fmt, bpp, intr
    return s


def export_recording(frames, out_file, depth_unit_mm=0.1, fps=30, device_id=None):
    """Write SensorFrames (or frame-record paths) into a librealsense recording ``out_file`` (.db3).

    A software device with a depth sensor (z16, the depth units option = ``depth_unit_mm``) and
    a colour sensor (rgb8) feeds ``rs.recorder``. The frames are aligned to colour already, so
    the depth stream is stored in the colour camera's geometry: both streams carry the colour
    intrinsics from K and the extrinsics between them are the identity. Depth =
    ``quantise_to_z16(frame, depth_unit_mm)``; frame numbers = ``frame.index`` (the position
    where it is negative); timestamps = ``timestamp_s`` in ms. ``depth_unit_mm`` None: the
    records' own ``depth_unit_mm`` (0.1 where they have none or SensorFrames are given). The
    twin's colour-frame depth is not on any z16 grid, so the export rounds it by up to half a
    unit: 0.05 mm at the default 0.1 mm (0.5 mm at the simulated D415's 1 mm).
    ``device_id`` None: the first frame's. Every frame is committed to the file as written.

    Returns a dict: path, n_frames, depth_unit_mm, width, height, fps, device_id, seconds.
    Raises ValueError for frames of another size or K than the first, or depth beyond 65535 units.
    """
    rs = _rs()
    out_file = _require_db3(out_file)
    out_file.parent.mkdir(parents=True, exist_ok=True)
    if out_file.exists():
        out_file.unlink()
    it = _as_sensor_frames(frames)
    try:
        head = next(it)
    except StopIteration:
        raise ValueError("export_recording: no frames to export") from None
    first, unit_of_record = head
    unit = float(depth_unit_mm if depth_unit_mm is not None else (unit_of_record or 0.1))
    H, W = first.shape
    K = np.asarray(first.K, np.float64)
    device_id = str(device_id if device_id is not None else (first.device_id or "mreg"))

    dev = rs.software_device()
    depth_sensor, colour_sensor = dev.add_sensor("Stereo Module"), dev.add_sensor("RGB Camera")
    depth_profile = depth_sensor.add_video_stream(_software_stream(rs, rs.stream.depth, 0, W, H, fps, rs.format.z16, 2, K))
    colour_profile = colour_sensor.add_video_stream(_software_stream(rs, rs.stream.color, 1, W, H, fps, rs.format.rgb8, 3, K))
    depth_sensor.add_read_only_option(rs.option.depth_units, unit / 1000.0)
    identity = rs.extrinsics()
    identity.rotation, identity.translation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], [0.0, 0.0, 0.0]
    depth_profile.register_extrinsics_to(colour_profile, identity)
    dev.register_info(rs.camera_info.serial_number, device_id)
    dev.register_info(rs.camera_info.name, "mreg export (depth in the colour geometry)")
    recorder = rs.recorder(str(out_file), dev)
    streams = ((depth_sensor, depth_profile.as_video_stream_profile(), 2), (colour_sensor, colour_profile.as_video_stream_profile(), 3))
    t0, n = time.monotonic(), 0
    opened = []
    try:
        for sensor, profile, _ in streams:
            sensor.open(profile)
            opened.append(sensor)
            sensor.start(lambda f: None)
        for position, (frame, _) in enumerate(itertools.chain([head], it)):
            _check_export_frame(frame, W, H, K)
            z16 = _z16(frame, unit)
            index = frame.index if frame.index >= 0 else position
            for (sensor, profile, bpp), pixels in zip(streams, (z16, np.ascontiguousarray(frame.rgb))):
                sf = rs.software_video_frame()
                sf.pixels, sf.stride, sf.bpp = pixels, W * bpp, bpp
                sf.timestamp, sf.domain, sf.frame_number = frame.timestamp_s * 1000.0, rs.timestamp_domain.hardware_clock, index
                sf.profile = profile
                if bpp == 2:
                    sf.depth_units = unit / 1000.0
                sensor.on_video_frame(sf)
            n += 1
    finally:
        for sensor in opened:
            with contextlib.suppress(RuntimeError):
                sensor.stop()
            with contextlib.suppress(RuntimeError):
                sensor.close()
        del recorder  # the recorder's destructor finishes the file
    return {"path": str(out_file), "n_frames": n, "depth_unit_mm": unit, "width": W, "height": H, "fps": fps,
            "device_id": device_id, "seconds": time.monotonic() - t0}


def _check_export_frame(frame, W, H, K):
    validate_sensor_frame(frame, f"frame {frame.index}")
    if frame.shape != (H, W):
        raise ValueError(f"frame {frame.index} is {frame.shape[1]}x{frame.shape[0]}; the recording's streams are {W}x{H}")
    if not np.allclose(frame.K, K):
        raise ValueError(f"frame {frame.index} has other intrinsics than the first frame; a stream has one K")


def _z16(frame, unit):
    z = frame.xyz[..., 2][frame.valid]
    if z.size and float(z.max()) / unit > 65535:
        raise ValueError(f"frame {frame.index}: depth {z.max():.1f} mm exceeds 65535 units of {unit} mm; use a larger depth_unit_mm")
    return quantise_to_z16(frame, unit)


def open_source(spec, **opts):
    """The source a spec names: "realsense[:SERIAL]" (live), a .bag/.db3 path (playback), a directory.

    ``opts`` go to the source's constructor (``RealSenseSource`` / ``RecordingSource``).
    Anything else raises SourceError listing the accepted forms.
    """
    spec = str(spec)
    if spec == "realsense" or spec.startswith("realsense:"):
        serial = spec.partition(":")[2] or None
        return RealSenseSource(serial=serial, **opts)
    if spec.lower().endswith(RECORDING_SUFFIXES):
        return RecordingSource(spec, **opts)
    if Path(spec).is_dir():
        if opts:
            raise SourceError(f"a frame directory takes no options; got {sorted(opts)}")
        return FrameDirSource(spec)
    why = "no such file or directory" if not Path(spec).exists() else "not a directory or a recording"
    raise SourceError(f"cannot open source {spec!r} ({why}); accepted: {'; '.join(ACCEPTED_FORMS)}")


# ----------------------------------------------------------------------------- commands

def record_cmd(cfg, out_dir, args):
    """``mreg record``: the camera of ``cfg.camera`` into OUT/recording.db3 for cfg.seconds or cfg.n_frames."""
    from mreg.config import UserError

    cam = cfg.camera
    source_kwargs = dict(serial=cam.serial or None, width=cam.width, height=cam.height, fps=cam.fps,
                         visual_preset=cam.visual_preset, timeout_ms=cam.timeout_ms)
    limit = {"n_frames": cfg.n_frames} if cfg.n_frames > 0 else {"seconds": cfg.seconds}
    try:
        return record(Path(out_dir) / "recording.db3", source_kwargs, **limit)
    except SourceError as e:
        raise UserError(str(e)) from e


def add_export_args(sp):
    sp.add_argument("--frames", required=True, help="directory of frame records (DIR/frames/*.npz or DIR/*.npz), e.g. a `mreg simulate` run")
    sp.add_argument("--recording", default=None,
                    help="the .db3 file to write (default OUT/recording.db3, OUT being --out, the run folder)")


def export_cmd(cfg, out_dir, args):
    """``mreg export-recording``: the frame records of --frames into a librealsense .db3 (default OUT/recording.db3)."""
    from mreg.config import UserError

    path = Path(args.recording) if args.recording else Path(out_dir) / "recording.db3"
    try:
        source = FrameDirSource(args.frames)
        with source:
            result = export_recording(source.frames(), path, depth_unit_mm=cfg.depth_unit_mm or source.info["depth_unit_mm"],
                                      fps=cfg.fps)  # 0: the records' unit
    except (SourceError, ValueError) as e:
        raise UserError(str(e)) from e
    result["skipped_corrupt_records"] = source.stats["skipped"]
    return result

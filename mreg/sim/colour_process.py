"""The colour camera's branch of a capture (render + shade) in a process of its own.

Python threads share one interpreter lock, and the simulator's NumPy stages (the adaptive
cast's fills, the shader, the D415 model) hold it between their many small operations: on the
2-core machine two threads run them barely faster than one (0.36 against 0.38 s per 1280x720
frame; two shading passes take 0.14 s on two threads, 0.06-0.075 s in two processes).
``ColourProcess`` renders and shades the colour camera in a child process, on its own copy of
the scene, while the capturing process renders the depth imager and applies the D415 model;
the outputs the frame needs (rgb, label, hit, depth_mm) come back through shared memory.

The results are those of the same functions run in the capturing process (deterministic
stages); ``capture.capture_frame`` uses this when the bench was made with
``camera.colour_worker = "process"``. A child costs a start-up of about a second (spawn,
imports, the scene's BVH), so it pays off for many frames of one bench (one frame at a time);
generation across worker processes (``mreg simulate``, ``make-dataset``) keeps the default
"thread".
"""

from __future__ import annotations

import multiprocessing as mp
import traceback
from multiprocessing import shared_memory

import numpy as np

from mreg.sim.render import render_view
from mreg.sim.shading import render_fields, shade_rgb, shade_session

OUTPUTS = {"rgb": (3, np.uint8), "label": (None, np.uint8), "hit": (None, np.bool_), "depth_mm": (None, np.float32)}
"""The colour view's outputs a frame needs: name -> (channels or None, dtype)."""


def colour_image(rc, K, T_world_cam, width, height, shade_seed, adaptive, colour=None, nthreads=0):
    """(colour view dict, RGB (H, W, 3) uint8) of the colour camera ``K``, in this thread (the child's job)."""
    cv = render_view(rc, K, T_world_cam, width, height, fields=render_fields(colour), adaptive=adaptive,
                     nthreads=nthreads)
    if colour is None:
        return cv, shade_rgb(cv, T_world_cam, seed=shade_seed)
    return cv, shade_session(cv, T_world_cam, colour, raycaster=rc, frame_seed=shade_seed)


class ColourProcessError(RuntimeError):
    """The colour child process failed (its traceback is in the message) or is gone."""


def _arrays(shms, height, width):
    out = {}
    for name, (ch, dt) in OUTPUTS.items():
        shape = (height, width) if ch is None else (height, width, ch)
        out[name] = np.ndarray(shape, dt, buffer=shms[name].buf)
    return out


def _child(conn, parts, width, height, names):
    """Child main loop: build the scene once, then render + shade one job per message."""
    shms = {}
    try:
        from mreg.sim.render import SceneRaycaster

        shms = {k: shared_memory.SharedMemory(name=n) for k, n in names.items()}
        out = _arrays(shms, height, width)
        rc = SceneRaycaster(parts)
        conn.send(("ready", None))
        while True:
            job = conn.recv()
            if job is None:
                break
            T_world_scene, K, T_world_cam, shade_seed, adaptive, nthreads, colour = job
            try:
                cv, rgb = colour_image(rc.posed(T_world_scene), K, T_world_cam, width, height, shade_seed, adaptive,
                                       colour, nthreads)
                out["rgb"][...] = rgb
                out["label"][...] = cv["label"]
                out["hit"][...] = cv["hit"]
                out["depth_mm"][...] = cv["depth_mm"]
                conn.send(("ok", None))
            except Exception:  # noqa: BLE001 - reported to the parent, which raises it
                conn.send(("error", traceback.format_exc()))
    except Exception:  # noqa: BLE001
        try:
            conn.send(("error", traceback.format_exc()))
        except (BrokenPipeError, OSError):
            pass
    finally:
        for s in shms.values():
            s.close()


class ColourProcess:
    """A child process rendering and shading the colour camera of one scene (``parts``), ``width`` x ``height``.

    ``submit(...)`` starts one frame's job and returns at once; ``result()`` waits for it and
    returns copies of the outputs (dict, ``OUTPUTS``). ``close()`` stops the child (also done at
    garbage collection and interpreter exit).
    """

    def __init__(self, parts, width, height, start_timeout_s=120.0):
        self.width, self.height = int(width), int(height)
        self._shms, self._proc, self._pending = {}, None, False
        for name, (ch, dt) in OUTPUTS.items():
            n = self.width * self.height * (ch or 1) * np.dtype(dt).itemsize
            self._shms[name] = shared_memory.SharedMemory(create=True, size=n)
        self._out = _arrays(self._shms, self.height, self.width)
        ctx = mp.get_context("spawn")  # never fork a process holding Embree / TBB threads
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_child, name="mreg-colour",
                                 args=(child, list(parts), self.width, self.height,
                                       {k: s.name for k, s in self._shms.items()}), daemon=True)
        self._proc.start()
        child.close()
        self._expect("ready", start_timeout_s)

    def _expect(self, what, timeout_s):
        waited = 0.0
        while not self._conn.poll(0.5):  # check on the child while waiting: a dead one never answers
            waited += 0.5
            if not self._proc.is_alive() or waited >= timeout_s:
                code = self._proc.exitcode
                self.close()
                raise ColourProcessError(f"the colour process exited (code {code}) without answering" if code is not None
                                         else f"the colour process did not answer within {timeout_s:.0f} s")
        try:
            kind, detail = self._conn.recv()
        except EOFError:
            self.close()
            raise ColourProcessError("the colour process exited unexpectedly") from None
        if kind != what:
            raise ColourProcessError(f"the colour process failed:\n{detail}")

    def submit(self, T_world_scene, K, T_world_cam, shade_seed, adaptive, nthreads=0, colour=None):
        """Start rendering + shading the view ``K``, ``T_world_cam`` of the scene posed by ``T_world_scene``.

        ``adaptive`` and ``nthreads`` (Embree threads, 0: all cores) as for ``render_view``;
        ``colour`` the bench's SessionColour (None: today's fixed-colour shader).
        """
        if self._pending:
            raise ColourProcessError("submit: the previous job's result() was not collected")
        if self._proc is None or not self._proc.is_alive():
            raise ColourProcessError("the colour process is not running")
        self._conn.send((np.asarray(T_world_scene, np.float64), np.asarray(K, np.float64),
                         np.asarray(T_world_cam, np.float64), int(shade_seed), bool(adaptive), int(nthreads), colour))
        self._pending = True

    def result(self, timeout_s=600.0):
        """The submitted job's outputs: dict of copies (rgb (H, W, 3) uint8, label, hit, depth_mm)."""
        if not self._pending:
            raise ColourProcessError("result: nothing was submitted")
        self._pending = False
        self._expect("ok", timeout_s)
        return {k: v.copy() for k, v in self._out.items()}

    def close(self):
        """Stop the child and free the shared memory (idempotent)."""
        if self._proc is not None:
            try:
                if self._proc.is_alive():
                    self._conn.send(None)
                    self._proc.join(5.0)
            except (BrokenPipeError, OSError):
                pass
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join(5.0)
            self._proc = None
            self._conn.close()
        self._out = {}
        for s in self._shms.values():
            s.close()
            try:
                s.unlink()
            except FileNotFoundError:
                pass
        self._shms = {}

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

"""The digital twin as a frame source: a ``mreg simulate`` protocol rendered frame by frame.

``SimSource(cfg).frames()`` yields ``mreg.io.frames.SensorFrame``s with their ``GroundTruth``,
in protocol order, the same frames ``mreg simulate`` writes for that config (same seeds). With
``workers`` > 1 the frames are rendered ahead in spawned worker processes (at most
``2 * workers`` in flight), so a consumer on the main process keeps a core of its own. The
source does not pace: the tracking runner paces any source by its timestamps.
"""

from __future__ import annotations

import json
import multiprocessing
from collections import deque
from concurrent.futures import ProcessPoolExecutor

from mreg.io.frames import sensor_frame_from_record

_SPAWN = multiprocessing.get_context("spawn")
_RC_CACHE = {}  # a worker process's posed raycaster


def _render(cfg_json, session, i, spec):
    from mreg.sim.run import render_spec

    return render_spec(cfg_json, session, i, spec, _RC_CACHE)


def _worker_init():
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")


class SimSource:
    """Frames of the simulate config's protocol (``cfg.protocol`` static | hand_held); see the module docstring.

    ``n_frames`` > 0 keeps the first n; ``start`` skips the first frames of the protocol.
    """

    def __init__(self, cfg, *, workers=1, session=0, n_frames=0, start=0):
        from mreg.config import to_dict
        from mreg.sim.capture import make_bench
        from mreg.sim.run import _BENCH, protocol_frames

        self.cfg = cfg
        self.session = int(session)
        self.workers = max(1, int(workers))
        self._cfg_json = json.dumps(to_dict(cfg), sort_keys=True)
        bench = make_bench(cfg, self.session)
        _BENCH.clear()
        _BENCH[(self._cfg_json, self.session)] = bench  # in-process rendering reuses it
        specs = list(enumerate(protocol_frames(bench, cfg)))[int(start):]
        self.specs = specs[:int(n_frames)] if n_frames else specs
        self.bench = bench  # its knee holds the femur mesh and frame the frames show
        # the session's D415 unit (a population draws one per session), else the single unit of device_seed
        unit = bench.device.unit_id if bench.device is not None else int(cfg.camera.device_seed)
        self.device_id = f"sim:{int(unit)}"
        self.info = {"kind": "sim", "device_id": self.device_id, "protocol": cfg.protocol,
                     "width": int(cfg.camera.width), "height": int(cfg.camera.height),
                     "n_frames": len(self.specs), "depth_unit_mm": float(bench.cam.depth_unit_mm),
                     "parametric_bones": bool(bench.knee.parametric),
                     "femur_instance": bench.knee.femur_source.instance}
        self._pool = None

    def _records(self):
        if self.workers == 1:
            rc_cache = {}
            from mreg.sim.run import render_spec

            for i, spec in self.specs:
                yield i, render_spec(self._cfg_json, self.session, i, spec, rc_cache)
            return
        self._pool = ProcessPoolExecutor(self.workers, initializer=_worker_init, mp_context=_SPAWN)
        todo = iter(self.specs)
        pending = deque()
        for i, spec in todo:
            pending.append((i, self._pool.submit(_render, self._cfg_json, self.session, i, spec)))
            if len(pending) >= 2 * self.workers:
                break
        while pending:
            i, job = pending.popleft()
            record = job.result()
            nxt = next(todo, None)
            if nxt is not None:
                pending.append((nxt[0], self._pool.submit(_render, self._cfg_json, self.session, *nxt)))
            yield i, record

    def frames(self):
        try:
            for i, record in self._records():
                yield sensor_frame_from_record(record, device_id=self.device_id, index=i)
        finally:
            self.close()

    def close(self):
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

"""The online pipeline, one frame at a time: ``step(state, frame) -> (state, estimate)``.

Modes (``TrackState.mode``):

- ``acquire``: no pose yet (or lost). The localiser finds the surgical site on the RGB image
  (paper section II-B), the U-Net segments the femur in the point-map crop there, and the
  probability-weighted points are registered from scratch (``registration.global_init``). An
  accepted registration starts the Kalman filter and tracking.
- ``track``: the constant-velocity model predicts the femur's pose at the frame's time; the
  prediction places the crop (the projection of the visible femur surface's centroid) and
  starts the ICP, so the localiser is off the per-frame path. The registration is judged
  (``registration.decision``, with the prediction) and, when accepted, fused by the filter.
  A rejected frame is retried from a few starts about the prediction; if still rejected the
  pose coasts on the prediction (flag ``coasting``, not ``accepted``) for at most
  ``tracking.max_coast_frames`` frames or ``tracking.max_coast_s``, then the mode becomes
  ``lost`` and the next frame re-acquires.

Every estimate carries the mode, the flags that explain it and the fit figures, so a wrong or
unsure pose is never silent: ``accepted`` is True only for a registration that passed the
decision in this frame. The output pose is the one of the configured filter (``none``: the
registration itself; ``moving_average``: the paper's; ``kalman``: the filter's posterior).

``Pipeline`` holds what is fixed for a run (networks, the bone model, compiled solvers and the
config); ``step`` is a function of (state, frame) alone: no I/O, no clock, no globals.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import NamedTuple, Optional

import jax.numpy as jnp
import numpy as np

from mreg import inference
from mreg.geometry import se3_np
from mreg.geometry.camera import project
from mreg.registration import icp
from mreg.registration import init
from mreg.tracking import filters

ACQUIRE, TRACK, LOST = "acquire", "track", "lost"


class TrackState(NamedTuple):
    """What the pipeline carries from one frame to the next."""

    mode: str = ACQUIRE
    kalman: Optional[filters.KalmanState] = None  # the motion model (tracking only)
    average: filters.MovingAverageState = filters.MovingAverageState(poses=())
    centre_visible_femur: Optional[np.ndarray] = None  # (3,) centroid of the registered points, femur frame
    misses: int = 0  # consecutive frames without an accepted registration while tracking
    last_accept_s: float = -np.inf
    last_index: int = -1
    lost_since_s: Optional[float] = None  # when tracking was last lost (or the run started)


class Estimate(NamedTuple):
    """The pipeline's answer for one frame."""

    index: int
    timestamp_s: float
    mode: str  # the mode the frame was processed in
    accepted: bool  # a registration of this frame passed the decision
    T_cam_femur: Optional[np.ndarray]  # output pose (filtered; the prediction when coasting), None without one
    T_cam_femur_registered: Optional[np.ndarray]  # this frame's registration (accepted or not)
    velocity: Optional[np.ndarray]  # (6,) spatial velocity of the Kalman filter (mm/s, rad/s)
    flags: tuple  # strings that explain the estimate ("no_depth", "dropped:2", "rejected:...", "coasting", ...)
    fit: dict  # rmse_mm, fitness, n_points, iterations, nis, ...
    roi_centre_rc: Optional[np.ndarray]
    crop_origin_rc: Optional[np.ndarray]
    prob: Optional[np.ndarray]  # (crop, crop) femur probability (for overlays)
    stage_ms: dict  # localise, segment, register, filter, total

    def summary(self):
        """A JSON-ready dict (poses as nested lists)."""
        as_list = lambda T: None if T is None else np.asarray(T).tolist()  # noqa: E731
        return {"index": self.index, "timestamp_s": self.timestamp_s, "mode": self.mode, "accepted": self.accepted,
                "T_cam_femur": as_list(self.T_cam_femur), "T_cam_femur_registered": as_list(self.T_cam_femur_registered),
                "flags": list(self.flags), "fit": self.fit,
                "roi_centre_rc": as_list(self.roi_centre_rc), "stage_ms": self.stage_ms}


def icp_config(block):
    """ICPConfig from a config block with ICPConfig's field names."""
    return icp.ICPConfig(**{k: block[k] for k in block.keys()})


def kalman_config(block):
    return filters.KalmanConfig(**{k: float(block[k]) for k in block.keys()})


def decision_config(block):
    from mreg.registration.decision import DecisionConfig

    return DecisionConfig(**{k: block[k] for k in block.keys()})


def global_config(cfg):
    """GlobalConfig from the ``init`` block, with the run's ``icp`` and ``decision`` settings."""
    from mreg.registration.global_init import GlobalConfig

    return GlobalConfig(**{k: cfg.init[k] for k in cfg.init.keys()}, icp=icp_config(cfg.icp),
                        decision=decision_config(cfg.decision))


def _check_tracking(tcfg):
    """The ``tracking`` block's named choices, checked before anything is loaded."""
    from mreg.config import ConfigError

    try:
        filters.check_filter(tcfg.filter)
    except filters.FilterError as e:
        raise ConfigError(f"tracking.filter: {e}") from None
    if tcfg.weighting not in inference.WEIGHTINGS:
        raise ConfigError(f"tracking.weighting must be one of {', '.join(inference.WEIGHTINGS)}, not {tcfg.weighting!r}")


def _ms(t0):
    return round(1e3 * (time.perf_counter() - t0), 3)


@dataclasses.dataclass(frozen=True, eq=False)
class Pipeline:
    """What stays fixed during a run; ``step`` is the per-frame function (see the module docstring)."""

    cfg: object  # the track config (ConfigDict): tracking, icp, kalman, decision, init blocks
    model: object  # registration.bone_model.BoneModel
    localise: inference.Localise
    segment: inference.Segment
    depth_correction: object = None  # data.depth_correction.DepthCorrection of the camera; None: none

    @classmethod
    def build(cls, cfg, model=None):
        """Networks from ``cfg.models``, the bone model from ``cfg.anatomy`` (or the given one), the
        camera's depth correction from ``cfg.depth_correction`` (a file; "" = none)."""
        from mreg.data import depth_correction
        from mreg.tracking.setup import load_model_for

        _check_tracking(cfg.tracking)
        model = load_model_for(cfg) if model is None else model
        tta = cfg.models.tta
        return cls(cfg=cfg, model=model,
                   localise=inference.Localise(inference.load_network(cfg.models.localiser), tta=tta),
                   segment=inference.Segment(inference.load_network(cfg.models.segmenter), tta=tta),
                   depth_correction=depth_correction.load(cfg.depth_correction) if cfg.depth_correction else None)

    # ------------------------------------------------------------------ pieces

    @property
    def tcfg(self):
        return self.cfg.tracking

    # the solvers' static settings, built once from the config (a ConfigDict read is slow per frame)
    @functools.cached_property
    def icp_cfg(self):
        return icp_config(self.cfg.icp)

    @functools.cached_property
    def decision_cfg(self):
        return decision_config(self.cfg.decision)

    @functools.cached_property
    def kalman_cfg(self):
        return kalman_config(self.cfg.kalman)

    @functools.cached_property
    def global_cfg(self):
        return global_config(self.cfg)

    @functools.cached_property
    def _corrected_xyz(self):
        import jax

        from mreg.data import depth_correction

        return jax.jit(functools.partial(depth_correction.apply, self.depth_correction))

    def _corrected(self, frame):
        """The frame with the camera's depth correction applied to its point map (if there is one)."""
        if self.depth_correction is None:
            return frame
        return dataclasses.replace(frame, xyz=np.asarray(self._corrected_xyz(frame.xyz, frame.valid)))

    def _points(self, frame, prob, origin):
        s = self.segment.crop
        pts, w = inference.crop_points(frame.xyz, np.asarray(prob), origin, s, int(self.tcfg.point_stride),
                                       float(self.tcfg.min_prob), str(self.tcfg.weighting))
        return np.ascontiguousarray(pts, np.float32), np.ascontiguousarray(w, np.float32)

    def _judge(self, result, points, weights, T_cam_femur_pred, gap_s):
        """The decision on a tracked registration: its fit against the residual noise the D415 is expected
        to leave at the points (``decision.expected_residual_mm``, as for the global initialisation),
        and its consistency with the prediction, whose gates widen with the time ``gap_s`` since the
        last accepted registration (``tracking.gate_growth_*``: the motion model's error grows with
        the horizon)."""
        from mreg.registration import decision

        tc = self.tcfg
        dcfg = self.decision_cfg
        extra = max(float(gap_s) - 1.0 / 30.0, 0.0)
        dcfg = dcfg._replace(max_pred_mm=dcfg.max_pred_mm + float(tc.gate_growth_mm_s) * extra,
                             max_pred_deg=dcfg.max_pred_deg + float(tc.gate_growth_deg_s) * extra)
        noise = decision.expected_residual_mm(self.model.field, points[weights > 0], result.pose)
        return decision.decide(result, noise, dcfg, T_predicted=se3_np.inverse(T_cam_femur_pred),
                          centre_model=self.model.distal_centre)

    def _register_from(self, points, weights, T_cam_femur_start):
        return icp.to_numpy(icp.icp(self.model.field, jnp.asarray(points), jnp.asarray(weights),
                                jnp.asarray(se3_np.inverse(T_cam_femur_start), jnp.float32), cfg=self.icp_cfg))

    def _local_restarts(self, points, weights, T_cam_femur_pred):
        """ICP from ``tracking.local_restarts`` starts about the prediction (rotations about the visible
        centroid, vmapped); the best by the multi-start cost."""
        n = int(self.tcfg.local_restarts)
        rot = init.rotation_set(max(n - 1, 1), (float(self.tcfg.local_restart_deg),))[:n]
        T0 = init.initial_poses(points, weights, rot, T_guess=se3_np.inverse(T_cam_femur_pred))
        allr = icp.icp_batch(self.model.field, jnp.asarray(points), jnp.asarray(weights), jnp.asarray(T0, jnp.float32),
                           cfg=self.icp_cfg)
        k = int(jnp.argmin(init.selection_cost(allr, self.icp_cfg)))
        return icp.to_numpy(type(allr)(*[a[k] for a in allr]))

    def _acquire(self, points, weights):
        """Registration from scratch: the set-up prior's hypotheses first (~0.1 s), and only when that is
        refused the full initialisation with the FPFH + RANSAC hypotheses too (seconds)."""
        from mreg.registration import global_init

        full = self.global_cfg
        g = global_init.global_register(self.model, points, weights, full._replace(fpfh_seeds=0))
        if g.decision.accept or full.fpfh_seeds == 0:
            return g
        return global_init.global_register(self.model, points, weights, full)

    def _expected_roi(self, T_cam_femur_pred, centre_femur, K, shape_hw):
        uv = project(se3_np.transform_points(T_cam_femur_pred, centre_femur)[None], K)[0]
        H, W = shape_hw
        rc = np.array([uv[1], uv[0]], np.float32)
        inside = 0 <= rc[0] < H and 0 <= rc[1] < W and np.all(np.isfinite(rc))
        return np.clip(np.nan_to_num(rc), 0, [H - 1, W - 1]).astype(np.float32), bool(inside)

    # ------------------------------------------------------------------ the step

    def init_state(self):
        return TrackState(lost_since_s=None)

    def warm_up(self, shape_hw):
        """Compile every jitted path for frames of ``shape_hw`` (networks, the tracked ICP, the restarts,
        the global initialisation's stages) on model points, so no frame pays for a compilation."""
        from mreg.io.frames import SensorFrame

        H, W = shape_hw
        K = np.array([[600.0, 0, (W - 1) / 2], [0, 600.0, (H - 1) / 2], [0, 0, 1]])
        frame = SensorFrame(rgb=np.zeros((H, W, 3), np.uint8), xyz=np.zeros((H, W, 3), np.float32),
                            valid=np.zeros((H, W), bool), K=K, timestamp_s=0.0)
        frame = self._corrected(frame)
        centre = np.asarray(self.localise(frame.rgb))
        prob, origin = self.segment(frame.xyz, frame.valid, frame.rgb, centre)
        # a camera-frame view of the model's distal vertices, as many as the tracked crop holds
        n = len(self._points(frame, np.asarray(prob), origin)[0])
        v = self.model.distal_vertices[:: max(1, len(self.model.distal_vertices) // n)][:n]
        T_cam_femur = se3_np.translation([0.0, 0.0, 500.0]) @ se3_np.translation(-self.model.distal_centre)
        points = np.zeros((n, 3), np.float32)
        points[:len(v)] = se3_np.transform_points(T_cam_femur, v)
        weights = (np.arange(n) < len(v)).astype(np.float32)
        self._register_from(points, weights, T_cam_femur)
        if int(self.tcfg.local_restarts) > 0:
            self._local_restarts(points, weights, T_cam_femur)
        from mreg.registration import global_init

        from mreg.registration import decision

        full = self.global_cfg
        for gcfg in {full._replace(fpfh_seeds=0), full}:  # both hypothesis counts of _acquire
            global_init.global_register(self.model, points, weights, gcfg)
        for b in (b for b in icp.POINT_BUCKETS if b <= n):  # the decision's lookups, one per point-count bucket
            decision.expected_residual_mm(self.model.field, points[:b], np.linalg.inv(T_cam_femur))

    def _observe(self, state, frame, T_pred, flags, fit, stage):
        """Localise (acquiring) or place the crop from the prediction (tracking), segment, register and
        judge. Returns (roi, crop origin, prob, points, weights, ICP result, decision); the last four
        None where the frame gave nothing to register (its flags say why)."""
        tc = self.tcfg
        if int(np.count_nonzero(frame.valid)) < int(tc.min_valid_pixels):
            flags.append("no_depth")
            return None, None, None, None, None, None, None
        frame = self._corrected(frame)
        roi_ok = T_pred is not None
        if roi_ok:
            roi, roi_ok = self._expected_roi(T_pred, state.centre_visible_femur, frame.K, frame.shape)
            if not roi_ok:
                flags.append("predicted_outside_image")
        if not roi_ok:
            t0 = time.perf_counter()
            roi = np.asarray(self.localise(frame.rgb), np.float32)
            stage["localise"] = _ms(t0)
        t0 = time.perf_counter()
        prob, origin = self.segment(frame.xyz, frame.valid, frame.rgb, roi)
        prob = np.asarray(prob)
        points, weights = self._points(frame, prob, origin)
        stage["segment"] = _ms(t0)
        fit["n_points"] = int(np.count_nonzero(weights))
        if fit["n_points"] < int(tc.min_points):
            flags.append("few_points")
            return roi, origin, prob, None, None, None, None
        t0 = time.perf_counter()
        if T_pred is not None:
            result = self._register_from(points, weights, T_pred)
            gap = float(frame.timestamp_s) - state.last_accept_s
            decision = self._judge(result, points, weights, T_pred, gap)
            if not decision.accept and int(tc.local_restarts) > 0:
                retry = self._local_restarts(points, weights, T_pred)
                d2 = self._judge(retry, points, weights, T_pred, gap)
                if d2.accept:
                    result, decision = retry, d2
                    flags.append("restarted")
        else:
            g = self._acquire(points, weights)
            result, decision = g.icp, g.decision
            fit["hypotheses"] = int(g.n_hypotheses)
        stage["register"] = _ms(t0)
        fit.update(rmse_mm=float(result.rmse_mm), fitness=float(result.fitness), iterations=int(result.iterations),
                   n_inliers=int(result.n_inliers))
        fit.update({k: (v if np.isfinite(v) else None) for k, v in decision.summary().items()
                    if k not in ("accept", "reasons")})
        if not decision.accept:
            flags.append("rejected:" + "; ".join(decision.reasons))
        return roi, origin, prob, points, weights, result, decision

    def _fuse(self, state, t, T_reg, result, points, weights, tracking, flags, fit):
        """The filters and the mode after this frame: (state, output pose or None)."""
        tc, kcfg = self.tcfg, self.kalman_cfg
        kalman, average = state.kalman, state.average
        if T_reg is not None:  # an accepted registration
            R = filters.measurement_cov(T_reg, result.covariance, self.model.distal_centre, kcfg)
            if tracking:
                kalman, nis = filters.kalman_update(filters.kalman_predict(kalman, t, kcfg), T_reg, R)
                fit["nis"] = round(nis, 3)
            else:
                kalman = filters.kalman_init(T_reg, R, t, self.model.distal_centre, kcfg)
                average = filters.moving_average_init()
                again = state.last_accept_s > -np.inf or state.mode == LOST
                flags.append(f"{'reacquired' if again else 'acquired'}_after_s:{t - state.lost_since_s:.3f}")
            w = weights.astype(np.float64)
            centre = (w[:, None] * points).sum(0) / w.sum()
            average, T_avg = filters.moving_average_update(average, T_reg, int(tc.moving_average_n))
            state = state._replace(centre_visible_femur=se3_np.transform_points(se3_np.inverse(T_reg), centre),
                                   misses=0, last_accept_s=t, mode=TRACK, lost_since_s=None, kalman=kalman,
                                   average=average)
            return state, {"none": T_reg, "moving_average": T_avg, "kalman": kalman.T}[filters.check_filter(tc.filter)]
        if tracking:
            misses = state.misses + 1
            if misses > int(tc.max_coast_frames) or t - state.last_accept_s > float(tc.max_coast_s):
                flags.append("lost")
                return state._replace(mode=LOST, misses=0, lost_since_s=t, kalman=None), None
            flags.append("coasting")
            kalman = filters.kalman_predict(kalman, t, kcfg)
            return state._replace(misses=misses, kalman=kalman), kalman.T
        return (state if state.mode == LOST else state._replace(mode=ACQUIRE)), None

    def step(self, state, frame):
        """One frame: (state, SensorFrame) -> (state, Estimate). See the module docstring."""
        t_start = time.perf_counter()
        t = float(frame.timestamp_s)
        flags, fit, stage = [], {}, {}
        if state.lost_since_s is None:
            state = state._replace(lost_since_s=t)
        if state.last_index >= 0 and frame.index > state.last_index + 1:
            flags.append(f"dropped:{frame.index - state.last_index - 1}")
        state = state._replace(last_index=max(int(frame.index), state.last_index))
        tracking = state.mode == TRACK and state.kalman is not None
        mode = TRACK if tracking else (LOST if state.mode == LOST else ACQUIRE)
        T_pred = filters.predicted_pose(state.kalman, t) if tracking else None

        roi, origin, prob, points, weights, result, decision = self._observe(state, frame, T_pred, flags, fit, stage)
        T_reg = None if result is None else se3_np.inverse(np.asarray(result.pose, np.float64))
        accepted = decision is not None and bool(decision.accept)
        t0 = time.perf_counter()
        state, out_T = self._fuse(state, t, T_reg if accepted else None, result, points, weights, tracking, flags, fit)
        stage["filter"] = _ms(t0)
        stage["total"] = _ms(t_start)
        est = Estimate(index=int(frame.index), timestamp_s=t, mode=mode, accepted=accepted, T_cam_femur=out_T,
                       T_cam_femur_registered=T_reg, velocity=None if state.kalman is None else state.kalman.xi.copy(),
                       flags=tuple(flags), fit=fit, roi_centre_rc=roi, crop_origin_rc=origin, prob=prob,
                       stage_ms=stage)
        return state, est


def deliver(estimate, t_deliver, extrapolate=True, max_extrapolate_s=0.1):
    """The pose as delivered at ``t_deliver`` (camera clock): extrapolated with the filter's velocity
    over the processing latency (at most ``max_extrapolate_s``) when ``extrapolate`` and a velocity
    is known, else as estimated."""
    if estimate.T_cam_femur is None:
        return None
    if not extrapolate or estimate.velocity is None:
        return estimate.T_cam_femur
    dt = min(max(float(t_deliver) - estimate.timestamp_s, 0.0), float(max_extrapolate_s))
    return se3_np.exp(estimate.velocity * dt) @ estimate.T_cam_femur

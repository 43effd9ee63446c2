"""Automatic labelling of femur pixels, as the paper's section II-A.

1. Probe-digitised femur points ``P_f`` (femur-marker frame) are moved into the
   camera frame through the tracker readings and the hand-eye calibration
   (paper eq. 1): ``P_c = T_cam_camMarker @ inv(T_tracker_camMarker) @ T_tracker_femurMarker @ P_f``.
2. The residual misalignment (calibration and tracking error) is corrected by
   ICP of ``P_c`` against the frame's point map (occlusion-aware, normal-gated, with a
   prior on the calibration error: ``refine_alignment``).
3. Depth pixels whose points lie within ``label_distance_mm`` of the aligned
   probe surface, on it within a range-dependent gate (depth noise grows with z^2),
   with a point-map normal that agrees with the surface's, are labelled femur; the
   mask is cleaned (specks dropped, the noise's holes inside the bone filled).
4. Optionally (``colour_refine``) the label's edge is moved, within a few pixels, onto the
   edges of the frame's colour image (``refine_with_colour``: a graph cut).

With a camera and knee held still for a few frames (the static protocol), the labeller may
run on their mean point map (``averaged_frame``): the depth noise is independent from frame
to frame, so the per-pixel test sees sqrt(k) less of it (the device's bias field stays).

NumPy/Open3D at the edge of the data pipeline, but for the alignment: ``registration.icp`` (JAX).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from mreg.geometry.normals import point_cloud_normals_towards
from mreg.geometry.se3 import inverse, transform_points
from mreg.registration.correspondences import VertexModel, vertex_kdtree
from mreg.registration.icp import ICPConfig, bucket_size, icp, pad_points
from mreg.registration.priors import pose_prior


class LabellingError(ValueError):
    """A frame that cannot be labelled; ``reason`` is a short key for counting skips."""

    def __init__(self, message, reason="labelling_failed"):
        super().__init__(message)
        self.reason = reason


@dataclasses.dataclass(frozen=True)
class LabelResult:
    """Outcome of labelling one frame."""

    mask: np.ndarray  # (H, W) bool, femur pixels
    T_correction: np.ndarray  # (4, 4): aligned P_c = T_correction @ P_c
    fitness: float  # fraction of probe points with a depth point within the ICP gate
    rmse_mm: float  # ICP inlier RMSE
    n_labelled: int
    depth_vote: np.ndarray | None = None  # (H, W) float32 in [-1, 1]: each pixel's own depth test (depth_vote)


def probe_points_in_camera(P_femurMarker, T_tracker_camMarker, T_tracker_femurMarker, T_camMarker_cam):
    """Paper eq. 1: probe points (N, 3) in the femur-marker frame -> camera frame (N, 3), mm."""
    T_cam_femurMarker = (
        np.asarray(inverse(np.asarray(T_camMarker_cam, np.float64)), np.float64)
        @ np.linalg.inv(np.asarray(T_tracker_camMarker, np.float64))
        @ np.asarray(T_tracker_femurMarker, np.float64)
    )
    P = np.asarray(P_femurMarker, np.float64)
    return P @ T_cam_femurMarker[:3, :3].T + T_cam_femurMarker[:3, 3]


def _points_near(xyz, valid, P, margin_mm):
    """Valid point-map points inside the probe points' bounding box grown by margin."""
    lo, hi = P.min(0) - margin_mm, P.max(0) + margin_mm
    pts = xyz[valid].astype(np.float64)
    keep = np.all((pts >= lo) & (pts <= hi), axis=1)
    return pts[keep]


def _tukey(r, c):
    return np.where(np.abs(r) < c, (1.0 - (r / c) ** 2) ** 2, 0.0)


TARGET_BUCKETS = (16384,)  # depth points near a probe scan (1 mm voxels): padded to a multiple of this


def _pad_rows(a, n, fill):
    """(M, 3) float32 rows padded with ``fill`` rows to n."""
    a = np.asarray(a, np.float32)
    return np.concatenate([a, np.full((n - len(a), 3), fill, np.float32)])


@functools.partial(jax.jit, static_argnames="stages")
def _align_stages(target, points, weights, normals, prior, stages):
    """ICP of the points onto the target (a VertexModel) through the coarse-to-fine ``stages`` (ICPConfigs),
    each from the last one's pose. Returns (T_target_points, fitness within the last gate, last stage's rmse,
    NaN without inliers)."""
    T = jnp.eye(4, dtype=points.dtype)
    for cfg in stages:
        result = icp(target, points, weights, T, prior, cfg, normals=normals)
        T = result.pose
    used = weights > 0
    x = transform_points(T, points)
    x = jnp.where(used[:, None], x, x[0])  # the padding queried at a probe point, near the data (a quick query)
    q, _, _ = vertex_kdtree(target, x)
    d2 = jnp.sum((x - q) ** 2, -1)
    fitness = jnp.sum(used & (d2 < stages[-1].max_distance_mm ** 2)) / jnp.maximum(jnp.sum(used), 1)
    return T, fitness, jnp.where(result.n_inliers > 0, result.rmse_mm, jnp.nan)


def refine_alignment(P_c, xyz, valid, *, max_dist_mm=(5.0, 3.0, 1.5), iterations=10, voxel_mm=1.0, min_normal_cos=0.9,
                     prior_rot_deg=0.5, prior_trans_mm=1.0, noise_mm=4.0, behind_mm=1.5):
    """MAP alignment of the probe points onto the point map. Returns (T_correction, fitness, rmse_mm).

    Point-to-plane ICP (``registration.icp``; correspondences ``vertex_kdtree``: the nearest of the
    point map's points near the probe scan, voxel-downsampled to ``voxel_mm``; coarse-to-fine
    correspondence gates ``max_dist_mm``, ``iterations`` Gauss-Newton steps at most in each; Tukey
    kernel as wide as the gate) made robust to the small incision, where the probe scan (taken at
    maximum exposure) covers much more bone than the frame shows and plain ICP swings it several
    degrees about the bone until its unseen part lies on the skin, wound walls and remnants:

    - occlusion-aware kernel (``kernel_scale_behind_mm``): a probe point behind the depth surface may
      be hidden under tissue (consistent), one in front of it is in free space (the bone is opaque,
      so it must come back); behind the surface the kernel is only ``behind_mm`` wide, in front the
      gate's width (``behind_mm=None``: the gate's width on both sides);
    - normal compatibility (``correspondences.normal_compatible``): a probe point pairs only with a
      depth point whose normal agrees with the probe surface's (|cos| >= ``min_normal_cos``), so walls
      at other orientations do not attract;
    - Gaussian prior on the correction (``priors.PosePrior`` about the identity; MAP rather than pure
      ICP): what eq. 1 leaves is the hand-eye calibration's error, a rotation of about
      ``prior_rot_deg`` about the camera and a translation of about ``prior_trans_mm``, against data
      residuals of scale ``noise_mm``. ``prior_rot_deg=None`` drops the prior.

    ``T_correction`` is the ICP's ``T_model_points`` with the point map as the model: both frames
    are the camera's. The probe points are padded to ``icp.bucket_size`` and the depth points to a
    multiple of ``TARGET_BUCKETS`` (the compiled program only hands them to the k-d tree), so one
    compiled alignment serves all captures of similar size. ``fitness`` is the fraction of
    probe points with a depth point within the last gate; ``rmse_mm`` the last stage's inlier RMS
    point-to-plane residual (NaN without inliers). The alignment runs in float32.
    """
    import open3d as o3d

    target_pts = _points_near(xyz, valid, P_c, max(max_dist_mm) * 2)
    if len(target_pts) < 50:
        raise LabellingError(f"only {len(target_pts)} valid depth points near the probed femur surface")
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target_pts))
    if voxel_mm > 0:
        target = target.voxel_down_sample(voxel_mm)
    tp = np.asarray(target.points)
    m = bucket_size(len(tp), TARGET_BUCKETS)
    model = VertexModel(vertices=jnp.asarray(_pad_rows(tp, m, np.inf)),
                        normals=jnp.asarray(_pad_rows(point_cloud_normals_towards(tp), m, 0.0)))
    P = np.asarray(P_c, np.float64)
    points, weights = pad_points(P.astype(np.float32))
    normals = _pad_rows(point_cloud_normals_towards(P), len(points), 0.0)
    prior = None if prior_rot_deg is None else pose_prior(np.eye(4), max(prior_trans_mm, 1e-3),
                                                          max(prior_rot_deg, 1e-3), residual_sigma_mm=noise_mm)
    stages = tuple(ICPConfig(max_iterations=iterations, step_tol_mm=1e-4, step_tol_rad=1e-6, max_distance_mm=float(d),
                             kernel="tukey", kernel_scale_mm=float(d),
                             kernel_scale_behind_mm=None if behind_mm is None else float(min(d, behind_mm)),
                             min_normal_cos=float(min_normal_cos), correspondence="vertex_kdtree")
                   for d in max_dist_mm)
    T, fitness, rmse = _align_stages(model, jnp.asarray(points), jnp.asarray(weights), jnp.asarray(normals), prior, stages)
    return np.asarray(T, np.float64), float(fitness), float(rmse)


def _box_mean(values, weights, k):
    """Mean of ``values`` over a k x k window, weighted by ``weights`` (both (H, W) float32)."""
    import cv2

    num = cv2.boxFilter(values * weights, -1, (k, k), normalize=False)
    den = cv2.boxFilter(weights, -1, (k, k), normalize=False)
    return num / np.maximum(den, 1e-6)


def detrend_offsets(s, rows, cols, width, *, core_mm=1.5, tukey_mm=1.0, iterations=4, degree=1):
    """Signed offsets ``s`` (M,) minus a robust plane a + b u + c v fitted over the image, and
    with ``degree`` > 1 minus a robust polynomial of that degree over the pixels too.

    What is left after ICP is a smooth offset between the probe surface and the point map
    (the depth camera's bias, residual tilt): a Tukey-weighted least-squares plane in image
    coordinates, started from the pixels within ``core_mm`` of the surface, removes its
    low-order part, so that tissue lying on the bone shows as a positive residual. A D415's
    bias also has ripples and rings a plane cannot follow (several mm at 1 m): a polynomial in
    the pixels' coordinates (centred and scaled to their extent), Tukey-weighted with a width
    halving from 4 ``tukey_mm`` to ``tukey_mm`` (graduated, so ripples of several mm are
    followed while tissue patches stay outliers), removes that. Returns s unchanged when fewer
    than 3 core pixels exist.
    """
    s = np.asarray(s, np.float64)
    w = (np.abs(s) < core_mm).astype(np.float64)
    if w.sum() < 3:
        return s
    rows, cols = np.asarray(rows), np.asarray(cols)
    A = np.stack([np.ones_like(s), cols / width, rows / width], 1)
    coef = np.zeros(3)
    for _ in range(iterations):
        coef = np.linalg.lstsq(A * w[:, None], s * w, rcond=None)[0]
        r = s - A @ coef
        w = _tukey(r, tukey_mm)
        if w.sum() < 3:
            break
    r = s - A @ coef
    degree = int(degree)
    if degree <= 1:
        return r
    u = (cols - cols.mean()) / max(float(np.ptp(cols)), 1.0)
    v = (rows - rows.mean()) / max(float(np.ptp(rows)), 1.0)
    B = np.stack([u ** i * v ** j for i in range(degree + 1) for j in range(degree + 1 - i)], 1)
    if len(r) <= 2 * B.shape[1]:
        return r
    level = np.zeros_like(r)
    for it in range(iterations + 2):
        w = _tukey(r - level, max(tukey_mm, 4.0 * tukey_mm * 0.5 ** it))
        level = B @ np.linalg.lstsq(B * w[:, None], r * w, rcond=None)[0]
    return r - level


def clean_mask(mask, *, min_component_px=0, fill=None):
    """Morphological clean-up of a label mask (H, W) bool.

    Connected components (4-connected) smaller than ``min_component_px`` are dropped (specks on
    wound walls and instruments); then the holes of the mask (background regions it encloses)
    are filled where ``fill`` (H, W) bool allows it (pixels that pass a looser surface test: the
    depth noise's blobs inside the bone). A clean mask comes back unchanged.
    """
    from scipy import ndimage

    mask = np.asarray(mask, bool).copy()
    if min_component_px > 0 and mask.any():
        lab, n = ndimage.label(mask)
        small = np.bincount(lab.ravel(), minlength=n + 1) < int(min_component_px)
        small[0] = False
        mask &= ~small[lab]
    if fill is not None:
        mask |= ndimage.binary_fill_holes(mask) & np.asarray(fill, bool)
    return mask


def label_from_surface(xyz, valid, surface_points, max_dist_mm, *, surface_normals=None, outside_mm=None,
                       inside_mm=None, min_normal_cos=0.5, smooth_px=5, noise_mm_at_500=0.0, noise_k=1.0,
                       detrend=False, detrend_degree=1, fill_outside_mm=None, min_component_px=0, surface_k=1,
                       surface_sigma_mm=1.5,
                       return_vote=False):
    """(H, W) bool: valid pixels whose point lies on the probed surface.

    Without ``surface_normals``: every valid pixel within ``max_dist_mm`` of a surface point.
    With them (unit, (N, 3), facing the camera) the test is per pixel on the probe points q_i
    with normals n_i among its ``surface_k`` nearest within ``max_dist_mm``: the signed distance
    s = sum w_i n_i . (p - q_i) / sum w_i, w_i = exp(-|p - q_i|^2 / (2 surface_sigma_mm^2))
    (``surface_k=1``: the nearest point's tangent plane; more points smooth a sparse scan's
    normal noise and curvature), and n their weighted mean normal; s is averaged over a
    ``smooth_px`` window of neighbouring candidates to beat the depth noise, must lie in
    [-inside_mm, outside] (tissue left on the bone sits outside it), and the point
    map's normal must agree with n (cos >= min_normal_cos; this drops the wound walls that
    meet the bone at the rim).

    ``outside`` = max(outside_mm, noise_k * noise_mm_at_500 * (z / 500 mm)^2): the depth
    noise of a stereo camera grows with z^2, so the gate widens with range (``noise_mm_at_500``
    is the window-averaged noise at 500 mm; 0 keeps a fixed gate). ``detrend`` removes a
    robust image-plane fit from s first (``detrend_offsets``). ``fill_outside_mm`` fills the
    mask's holes whose pixels pass [-inside_mm, fill_outside_mm]; ``min_component_px`` drops
    smaller components (``clean_mask``). ``return_vote``: also return the per-pixel test without
    the window (``depth_vote``), as (mask, vote).
    """
    from scipy.spatial import cKDTree

    mask = np.zeros(valid.shape, bool)
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        return (mask, np.zeros(valid.shape, np.float32)) if return_vote else mask
    pts = xyz.reshape(-1, 3)[idx].astype(np.float64)
    P = np.asarray(surface_points, np.float64)
    k = max(1, int(surface_k))
    d, j = cKDTree(P).query(pts, k=k, distance_upper_bound=max_dist_mm)
    d, j = d.reshape(len(pts), k), j.reshape(len(pts), k)
    near = np.isfinite(d[:, 0])
    if surface_normals is None:
        if return_vote:
            raise ValueError("label_from_surface: return_vote needs surface_normals (the vote is a signed offset)")
        mask.reshape(-1)[idx[near]] = True
        return mask
    d, j = d[near], j[near]
    j = np.where(np.isfinite(d), j, 0)  # the nearest is always found; farther ones only within max_dist_mm
    N = np.asarray(surface_normals, np.float64)
    w = np.exp(-0.5 * (d / float(surface_sigma_mm)) ** 2)  # 0 for the ones not found (d = inf)
    w[:, 0] = np.maximum(w[:, 0], 1e-12)
    s_val = np.einsum("mk,mkc,mkc->m", w, N[j], pts[near][:, None, :] - P[j]) / w.sum(1)
    n_q = np.einsum("mk,mkc->mc", w, N[j])
    n_q /= np.maximum(np.linalg.norm(n_q, axis=1, keepdims=True), 1e-12)
    return _gate_offsets(xyz, valid, idx[near], pts[near, 2], s_val, n_q, max_dist_mm=max_dist_mm, outside_mm=outside_mm,
                         inside_mm=inside_mm, min_normal_cos=min_normal_cos, smooth_px=smooth_px,
                         noise_mm_at_500=noise_mm_at_500, noise_k=noise_k, detrend=detrend,
                         detrend_degree=detrend_degree,
                         fill_outside_mm=fill_outside_mm, min_component_px=min_component_px, return_vote=return_vote)


def label_from_mesh(xyz, valid, vertices, triangles, T_cam_mesh, max_dist_mm, return_vote=False, **gates):
    """(H, W) bool: ``label_from_surface``'s per-pixel test against a triangle mesh's exact surface.

    ``vertices`` (V, 3) mm and ``triangles`` (F, 3) in the mesh's own frame, posed into the
    camera frame by ``T_cam_mesh`` (4, 4); q and n are each pixel's closest point on the mesh
    and that triangle's normal (turned to face the camera). ``gates`` are label_from_surface's
    keywords from ``outside_mm`` on. With a bone model at its true pose this gives the test's
    ceiling: what remains is the depth noise, not the probe scan or the alignment.
    ``return_vote``: (mask, ``depth_vote``) as label_from_surface.
    """
    import open3d as o3d

    mask = np.zeros(valid.shape, bool)
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        return (mask, np.zeros(valid.shape, np.float32)) if return_vote else mask
    T = np.asarray(T_cam_mesh, np.float64)
    V = np.asarray(vertices, np.float64) @ T[:3, :3].T + T[:3, 3]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(np.asarray(triangles, np.uint32)))
    pts = xyz.reshape(-1, 3)[idx].astype(np.float64)
    hit = scene.compute_closest_points(o3d.core.Tensor(pts.astype(np.float32)))
    q = hit["points"].numpy().astype(np.float64)
    n_q = hit["primitive_normals"].numpy().astype(np.float64)
    n_q *= np.where(np.sum(n_q * q, axis=1) > 0, -1.0, 1.0)[:, None]  # face the camera at the origin
    near = np.linalg.norm(pts - q, axis=1) < max_dist_mm
    s_val = np.sum(n_q[near] * (pts[near] - q[near]), axis=1)
    return _gate_offsets(xyz, valid, idx[near], pts[near, 2], s_val, n_q[near], max_dist_mm=max_dist_mm,
                         return_vote=return_vote, **gates)


def _gate_offsets(xyz, valid, cand, z, s_val, n_q, *, max_dist_mm, outside_mm=None, inside_mm=None, min_normal_cos=0.5,
                  smooth_px=5, noise_mm_at_500=0.0, noise_k=1.0, detrend=False, detrend_degree=1,
                  fill_outside_mm=None, min_component_px=0, return_vote=False):
    """The per-pixel test of label_from_surface on candidate pixels ``cand`` (flat indices) with
    depth ``z``, signed offsets ``s_val`` and surface normals ``n_q`` (M, 3); with ``return_vote``
    also ``depth_vote`` of the offsets (detrended as the test's, not window-averaged)."""
    import cv2

    from mreg.geometry.normals import point_map_normals

    H, W = valid.shape
    mask = np.zeros(H * W, bool)
    if cand.size == 0:
        return (mask.reshape(H, W), np.zeros((H, W), np.float32)) if return_vote else mask.reshape(H, W)
    outside_mm = max_dist_mm if outside_mm is None else outside_mm
    inside_mm = max_dist_mm if inside_mm is None else inside_mm
    s_map = np.zeros(H * W, np.float32)
    w_map = np.zeros(H * W, np.float32)
    s_map[cand], w_map[cand] = s_val, 1.0
    k = int(smooth_px)
    s_smooth = _box_mean(s_map.reshape(H, W), w_map.reshape(H, W), k).reshape(-1)[cand]
    if detrend:
        s_smooth = detrend_offsets(s_smooth, cand // W, cand % W, W, degree=detrend_degree)
    # normals of a box-smoothed point map (noise at 640x360 makes per-pixel normals rough)
    num = cv2.boxFilter(np.where(valid[..., None], xyz, 0).astype(np.float32), -1, (5, 5), normalize=False)
    cnt = cv2.boxFilter(valid.astype(np.float32), -1, (5, 5), normalize=False)
    xyz_s = num / np.maximum(cnt, 1e-6)[..., None]
    n_img, ok = point_map_normals(xyz_s, valid & (cnt > 0.5 * 25))
    cos = np.abs(np.sum(n_img.reshape(-1, 3)[cand] * n_q, axis=1))
    gate = np.maximum(outside_mm, noise_k * noise_mm_at_500 * (np.asarray(z) / 500.0) ** 2)
    keep = (s_smooth <= gate) & (s_smooth >= -inside_mm) & (~ok.reshape(-1)[cand] | (cos >= min_normal_cos))
    mask[cand[keep]] = True
    fill = None
    if fill_outside_mm is not None:
        fill = np.zeros(H * W, bool)
        fill[cand[(s_smooth <= fill_outside_mm) & (s_smooth >= -inside_mm)]] = True
        fill = fill.reshape(H, W)
    mask = clean_mask(mask.reshape(H, W), min_component_px=min_component_px, fill=fill)
    if not return_vote:
        return mask
    s_raw = (detrend_offsets(s_val, cand // W, cand % W, W, degree=detrend_degree) if detrend
             else np.asarray(s_val, np.float64))
    vote = np.zeros(H * W, np.float32)
    vote[cand] = depth_vote(s_raw, gate, inside_mm)
    return mask, vote.reshape(H, W)


def depth_vote(s_mm, gate_mm, inside_mm, ramp_mm=0.1):
    """Each pixel's own depth test as a soft vote in [-1, 1] (+1: on the surface, -1: off it).

    ``s_mm`` signed offsets from the probed surface (one pixel's, not window-averaged), ``gate_mm``
    the gate above it (scalar or per pixel), ``inside_mm`` below it: +1 well inside the gate, -1
    above it (tissue on the bone) or deeper than ``inside_mm``, linear over ``ramp_mm`` either side
    of the upper gate. The colour refinement weighs it against the colour edges.
    """
    s = np.asarray(s_mm, np.float64)
    v = np.clip((np.asarray(gate_mm, np.float64) - s) / float(ramp_mm), -1.0, 1.0)
    return np.where(s < -float(inside_mm), -1.0, v).astype(np.float32)


def colour_edge_features(rgb, offset=8.0):
    """(H, W, 3) float32 features of an RGB image (H, W, 3) uint8 for colour edges.

    100 ln((R + offset) / (G + offset)), 100 ln((B + offset) / (G + offset)) and the mean level
    mean(R, G, B) + offset (8-bit levels): the log-chromaticity does not change under a common
    factor on all channels (shading, the albedo's brightness texture), so material boundaries
    stand out against the texture; ``offset`` tames the dark pixels' noise.
    """
    c = np.asarray(rgb, np.float32) + np.float32(offset)
    g = c[..., 1]
    return np.stack([100.0 * np.log(c[..., 0] / g), 100.0 * np.log(c[..., 2] / g), c.mean(-1)], -1).astype(np.float32)


def _min_cut(n, ei, ej, w, cost_bg, cost_fg, scale=1000.0):
    """Binary labelling (n,) bool (True: foreground) of least energy by max-flow / min-cut (scipy).

    Energy: sum of ``cost_bg`` (n,) over background nodes, ``cost_fg`` (n,) over foreground nodes,
    and ``w`` (E,) over the pairs (ei, ej) labelled differently. Costs are >= 0, rounded to 1 / scale.
    """
    from scipy import sparse
    from scipy.sparse.csgraph import breadth_first_order, maximum_flow

    S, T = n, n + 1
    rows = np.concatenate([ei, ej, np.full(n, S), np.arange(n)])
    cols = np.concatenate([ej, ei, np.arange(n), np.full(n, T)])
    cap = np.round(np.concatenate([w, w, cost_bg, cost_fg]) * scale).astype(np.int32)
    keep = cap > 0
    C = sparse.csr_array((cap[keep], (rows[keep], cols[keep])), shape=(n + 2, n + 2))
    C.sum_duplicates()
    residual = (C - maximum_flow(C, S, T).flow).tocsr()
    residual.data = (residual.data > 0).astype(np.int32)
    residual.eliminate_zeros()
    fg = np.zeros(n + 2, bool)
    fg[breadth_first_order(residual, S, directed=True, return_predecessors=False)] = True  # source side of the cut
    return fg[:n]


_NEIGHBOURS = ((0, 1), (1, 0), (1, 1), (1, -1))  # 8-connectivity, each pair once


def refine_with_colour(rgb, valid, mask, *, band_px=3, prior_per_px=4.0, edge_weight=10.0, edge_beta=4.0, depth_vote=None,
                       depth_weight=0.0):
    """Move the edge of a depth label (H, W) bool onto the colour image's edges; (H, W) bool, within ``valid``.

    Only a band of ``band_px`` pixels either side of the label's edge is relabelled (the depth
    test's window blurs the edge by about that much); pixels deeper inside stay femur, farther
    outside stay not. In the band a graph cut (8-connected) minimises
      sum_i prior_per_px * |sdf_i| [label_i differs from the depth label]
      + sum_ij edge_weight / |i - j| * exp(-edge_beta * |f_i - f_j|^2 / (2 <|f_i - f_j|^2>)) [label_i != label_j]
    with sdf the signed distance (px) to the depth label's edge and f ``colour_edge_features``
    (<.> the mean over the band's pairs): the cut prefers a colour edge near the depth edge. With
    ``depth_vote`` (H, W) in [-1, 1] (each pixel's own depth test, ``depth_vote``; 0 where it has
    none) the unary also carries ``depth_weight`` * vote: the depth label's window blurs its edge,
    a pixel's own offset does not (its noise is what the colour edge and the prior outvote). The
    colours of pixels without valid depth shape the edges, but those pixels are never labelled.
    ``rgb`` (H, W, 3) uint8 must be pixel-aligned with ``mask``.
    """
    import cv2

    mask = np.asarray(mask, bool)
    valid = np.asarray(valid, bool)
    if band_px < 1 or not mask.any():
        return mask & valid
    H, W = mask.shape
    rows, cols = np.nonzero(mask)
    r0, r1 = max(rows.min() - band_px - 1, 0), min(rows.max() + band_px + 2, H)
    c0, c1 = max(cols.min() - band_px - 1, 0), min(cols.max() + band_px + 2, W)
    m = mask[r0:r1, c0:c1].astype(np.uint8)
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * band_px + 1, 2 * band_px + 1))
    sure_fg = cv2.erode(m, disk) > 0
    band = (cv2.dilate(m, disk) > 0) & ~sure_fg
    node = np.flatnonzero(band)
    if node.size == 0:
        return mask & valid
    h, w = m.shape
    index = np.full(h * w, -1, np.int64)
    index[node] = np.arange(node.size)
    index = index.reshape(h, w)
    inside, outside = cv2.distanceTransform(m, cv2.DIST_L2, 5), cv2.distanceTransform(1 - m, cv2.DIST_L2, 5)
    sdf = np.where(m > 0, inside - 0.5, 0.5 - outside)  # px, > 0 inside the depth label
    u = prior_per_px * sdf.reshape(-1)[node]  # > 0: the depth label says femur
    if depth_vote is not None and depth_weight:
        u = u + float(depth_weight) * np.asarray(depth_vote, np.float32)[r0:r1, c0:c1].reshape(-1)[node]
    cost_bg, cost_fg = np.maximum(u, 0.0), np.maximum(-u, 0.0)
    f = colour_edge_features(rgb[r0:r1, c0:c1])
    pairs = []
    for dy, dx in _NEIGHBOURS:
        a = (slice(0, h - dy), slice(max(0, -dx), w - max(0, dx)))
        b = (slice(dy, h), slice(max(0, dx), w - max(0, -dx)))
        d2 = np.sum((f[a] - f[b]) ** 2, -1)
        pairs.append((index[a], index[b], sure_fg[a], sure_fg[b], d2, np.hypot(dy, dx)))
    d2_band = np.concatenate([d2[(ia >= 0) | (ib >= 0)] for ia, ib, _, _, d2, _ in pairs])
    beta = edge_beta / (2.0 * max(float(d2_band.mean()), 1e-6))
    ei, ej, we = [], [], []
    for ia, ib, fa, fb, d2, dist in pairs:
        wt = edge_weight / dist * np.exp(-beta * d2)
        both = (ia >= 0) & (ib >= 0)
        ei.append(ia[both])
        ej.append(ib[both])
        we.append(wt[both])
        for i_node, other_node, other_fg in ((ia, ib, fb), (ib, ia, fa)):  # a band pixel next to a fixed one
            edge = (i_node >= 0) & (other_node < 0)
            np.add.at(cost_bg, i_node[edge & other_fg], wt[edge & other_fg])  # fixed femur neighbour
            np.add.at(cost_fg, i_node[edge & ~other_fg], wt[edge & ~other_fg])  # fixed non-femur neighbour
    fg = _min_cut(node.size, np.concatenate(ei), np.concatenate(ej), np.concatenate(we), cost_bg, cost_fg)
    crop = sure_fg.reshape(-1).copy()
    crop[node[fg]] = True
    out = np.zeros_like(mask)
    out[r0:r1, c0:c1] = crop.reshape(h, w)
    return out & valid


def auto_label(frame, P_femurMarker, T_camMarker_cam, *, icp=True, label_distance_mm=3.0, outside_mm=0.5,
               inside_mm=3.0, min_normal_cos=0.7, max_dist_mm=(5.0, 3.0, 1.5), min_fitness=0.1, smooth_px=7,
               noise_mm_at_500=0.45, noise_k=1.0, detrend=True, detrend_degree=1, fill_outside_mm=2.5,
               min_component_px=50,
               prior_rot_deg=0.5, prior_trans_mm=1.0, icp_noise_mm=4.0, icp_min_normal_cos=0.9, icp_behind_mm=1.5,
               colour_refine=False, colour_band_px=3, colour_prior_per_px=4.0, colour_edge_weight=10.0,
               colour_edge_beta=4.0, colour_depth_weight=0.0, surface_k=1, surface_sigma_mm=1.5):
    """Label the femur pixels of one frame record. Returns LabelResult.

    ``T_camMarker_cam`` is the hand-eye calibration as the bench knows it (with its
    error); ``icp=False`` labels straight from eq. 1 (to show what ICP buys). ``prior_rot_deg`` /
    ``prior_trans_mm`` are that calibration's expected error, ``icp_noise_mm`` / ``icp_min_normal_cos``
    the alignment's residual scale and normal gate, ``icp_behind_mm`` its kernel behind the depth
    surface (``refine_alignment``).
    The per-pixel test and its keys (``surface_k`` / ``surface_sigma_mm``: how many probe points
    make the surface at a pixel) are ``label_from_surface``'s (data_specs/dataset.md).
    ``colour_refine`` then moves the label's edge onto the frame's colour edges (``refine_with_colour``
    with ``band_px``, ``prior_per_px``, ``edge_weight``, ``edge_beta``, ``depth_weight`` = the ``colour_*``
    keys, and the depth test's per-pixel ``depth_vote``, which the result carries).
    Raises LabellingError for a frame without usable depth near the femur.
    """
    xyz, valid = frame["xyz"], frame["valid"]
    if not valid.any():
        raise LabellingError("frame has no valid depth", reason="no_valid_depth")
    P_c = probe_points_in_camera(P_femurMarker, frame["T_tracker_camMarker"], frame["T_tracker_femurMarker"], T_camMarker_cam)
    T, fitness, rmse = np.eye(4), float("nan"), float("nan")
    if icp:
        T, fitness, rmse = refine_alignment(P_c, xyz, valid, max_dist_mm=max_dist_mm, min_normal_cos=icp_min_normal_cos,
                                            prior_rot_deg=prior_rot_deg, prior_trans_mm=prior_trans_mm, noise_mm=icp_noise_mm,
                                            behind_mm=icp_behind_mm)
        if fitness < min_fitness:
            raise LabellingError(f"probe surface does not match the depth (ICP fitness {fitness:.2f} < {min_fitness})")
    P_aligned = P_c @ T[:3, :3].T + T[:3, 3]
    mask, vote = label_from_surface(xyz, valid, P_aligned, label_distance_mm, surface_normals=point_cloud_normals_towards(P_aligned),
                                    outside_mm=outside_mm, inside_mm=inside_mm, min_normal_cos=min_normal_cos,
                                    smooth_px=smooth_px, noise_mm_at_500=noise_mm_at_500, noise_k=noise_k, detrend=detrend,
                                    detrend_degree=detrend_degree,
                                    fill_outside_mm=fill_outside_mm, min_component_px=min_component_px,
                                    surface_k=surface_k, surface_sigma_mm=surface_sigma_mm, return_vote=True)
    if colour_refine and mask.any():
        mask = refine_with_colour(frame["rgb"], valid, mask, band_px=colour_band_px, prior_per_px=colour_prior_per_px,
                                  edge_weight=colour_edge_weight, edge_beta=colour_edge_beta, depth_vote=vote,
                                  depth_weight=colour_depth_weight)
    if not mask.any():
        raise LabellingError("no depth pixel lies on the probed femur surface (femur not in view?)", reason="empty_label")
    return LabelResult(mask=mask, T_correction=T, fitness=fitness, rmse_mm=rmse, n_labelled=int(mask.sum()), depth_vote=vote)


def mean_point_map(xyz, valid, min_fraction=0.5):
    """Mean point map of k frames of a still camera: (xyz (H, W, 3) float32, valid (H, W) bool).

    ``xyz`` (k, H, W, 3) mm, ``valid`` (k, H, W): each pixel's mean over the frames where it is
    valid, valid where it is in at least ``min_fraction`` of them (0 elsewhere).
    """
    xyz = np.asarray(xyz, np.float32)
    valid = np.asarray(valid, bool)
    if xyz.ndim != 4 or xyz.shape[-1] != 3 or valid.shape != xyz.shape[:3] or len(xyz) == 0:
        raise ValueError(f"mean_point_map needs xyz (k, H, W, 3) and valid (k, H, W), got {xyz.shape} and {valid.shape}")
    n = valid.sum(0)
    total = np.einsum("khwc,khw->hwc", xyz, valid.astype(np.float32))
    ok = n >= max(1, int(np.ceil(min_fraction * len(xyz))))
    mean = np.where(ok[..., None], total / np.maximum(n, 1)[..., None], np.float32(0.0)).astype(np.float32)
    return mean, ok


def averaged_frame(frames, min_fraction=0.5):
    """The first frame record of a still burst (``capture.capture_burst``) with the burst's mean point map.

    ``xyz`` / ``valid`` are replaced by ``mean_point_map`` of all frames; everything else
    (RGB, tracker readings, ...) is the first frame's. One frame: that frame.
    """
    frames = list(frames)
    if len(frames) == 1:
        return frames[0]
    xyz, valid = mean_point_map(np.stack([f["xyz"] for f in frames]), np.stack([f["valid"] for f in frames]),
                                min_fraction)
    return dict(frames[0], xyz=xyz, valid=valid)


GATE_KEYS = ("outside_mm", "inside_mm", "min_normal_cos", "smooth_px", "noise_mm_at_500", "noise_k", "detrend",
             "detrend_degree", "fill_outside_mm", "min_component_px")  # the per-pixel test's keywords (label_from_surface / label_from_mesh)
COLOUR_KEYS = ("colour_refine", "colour_band_px", "colour_prior_per_px", "colour_edge_weight",
               "colour_edge_beta", "colour_depth_weight")  # the colour refinement's keywords (refine_with_colour without the prefix)
LABEL_KEYS = ("icp", "label_distance_mm", "surface_k", "surface_sigma_mm", *GATE_KEYS, "prior_rot_deg",
              "prior_trans_mm", "icp_noise_mm", "icp_min_normal_cos", "icp_behind_mm", *COLOUR_KEYS)


def label_kwargs(cfg_labelling):
    """auto_label keyword arguments from a dataset config's ``labelling`` block (keys it lacks keep their defaults)."""
    return {k: cfg_labelling[k] for k in LABEL_KEYS if k in cfg_labelling}


def mask_iou(pred, truth, valid=None):
    """IoU of two boolean masks over the ``valid`` pixels (1.0 when both are empty)."""
    pred, truth = np.asarray(pred, bool), np.asarray(truth, bool)
    if valid is not None:
        pred, truth = pred & valid, truth & valid
    union = np.logical_or(pred, truth).sum()
    return 1.0 if union == 0 else float(np.logical_and(pred, truth).sum() / union)

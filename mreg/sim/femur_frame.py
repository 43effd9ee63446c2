"""The femur's anatomical frame and landmarks, from a femur mesh of either side.

Head centre (sphere fit), distal centre, epicondyles, trochlea and posterior condyles, all in the
femur file's coordinates (mm); see data_specs/anatomy.md for the definitions.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mreg.geometry.fitting import fit_sphere
from mreg.geometry.se3_np import from_rt, orthogonalise, unit
from mreg.io.mesh import MeshError, raycasting_scene

SIDES = ("right", "left")


class AnatomyError(ValueError):
    """Bad arguments to the anatomy functions (side, flexion, patella mode, gap)."""



def side_sign(side):
    """+1 for a right femur, -1 for a left one; AnatomyError for anything else."""
    if side not in SIDES:
        raise AnatomyError(f"side must be 'right' or 'left', got {side!r}")
    return 1.0 if side == "right" else -1.0



AXES_AGREEMENT_COS = float(np.cos(np.deg2rad(45.0)))  # a femur_axes override must agree this well with the bone

FEMUR_LANDMARKS = ("hip_centre", "distal_centre", "medial_epicondyle", "lateral_epicondyle", "trochlea",
                   "posterior_medial_condyle", "posterior_lateral_condyle")


@dataclasses.dataclass(frozen=True, eq=False)
class FemurFrame:
    """The femur's anatomical frame and landmarks, all in femur-file coordinates (mm).

    ``T_femur_anat`` maps anat coordinates into femur coordinates: origin at the distal
    centre (midpoint of the transepicondylar axis), z proximal along the mechanical axis,
    x towards the subject's right (lateral for a right femur, medial for a left one),
    y = z cross x (anterior); see data_specs/anatomy.md.
    """

    side: str
    head_centre: np.ndarray  # (3,) femoral head centre = hip joint centre
    head_radius_mm: float
    distal_centre: np.ndarray  # (3,) midpoint of the transepicondylar axis
    mechanical_axis: np.ndarray  # (3,) unit, distal centre -> head centre
    transepicondylar_axis: np.ndarray  # (3,) unit, medial -> lateral epicondyle
    posterior_condylar_axis: np.ndarray  # (3,) unit, posterior medial -> posterior lateral condyle
    length_mm: float  # extent of the bone along the mechanical axis
    epicondylar_width_mm: float  # medial-lateral epicondyle distance
    ap_depth_mm: float  # anterior-posterior extent of the distal 35 mm
    T_femur_anat: np.ndarray  # (4, 4)
    landmarks: dict  # name -> (3,), FEMUR_LANDMARKS

    @property
    def lateral_axis(self):
        """Unit vector pointing lateral (femur coords)."""
        return self.transepicondylar_axis

    @property
    def anterior_axis(self):
        return self.T_femur_anat[:3, 1].copy()

    @property
    def flexion_axis(self):
        """Unit vector along the transepicondylar line about which a positive rotation flexes the knee.

        It points to the subject's left (-x of anat) for either side.
        """
        return -self.T_femur_anat[:3, 0].copy()


def _fit_head(v, up, medial):
    """Femoral head: iterative shell-restricted sphere fit seeded at the proximal apex.

    The head must lie medial of the middle of the proximal femur (the greater trochanter being
    lateral): this catches a femur of the other side.
    """
    h = v @ up
    L = h.max() - h.min()
    prox = v[h > h.max() - 0.2 * L]
    ml = prox @ medial
    seed = prox[np.argmax(prox @ up)]  # the top of the head stands above the greater trochanter
    c, r = seed - 22.0 * up, 22.0
    sel = np.linalg.norm(v - c, axis=1) < 30.0
    for _ in range(12):
        if sel.sum() < 30:
            raise MeshError("femoral head not found: too few vertices near the proximal apex")
        c, r, _ = fit_sphere(v[sel])
        d = np.linalg.norm(v - c, axis=1)
        new = np.abs(d - r) < max(2.5, 0.12 * r)
        if np.array_equal(new, sel):
            break
        sel = new
    if not 10.0 < r < 45.0:
        raise MeshError(f"femoral head sphere fit gave radius {r:.1f} mm: not a femur?")
    if c @ medial <= 0.5 * (ml.min() + ml.max()):
        raise MeshError("the femoral head is not on the medial side of the proximal femur (the greater "
                        "trochanter is lateral): wrong side= for this mesh?")
    return c, r, int(sel.sum())


def _trochlea(mesh, up, anterior, lateral, centre, h_bot, L):
    """Deepest point of the anterior trochlear groove between the two facets.

    The anterior surface is sampled by rays cast posteriorly on a 1 mm grid (ML within
    +-30 mm of the distal centre, levels every 2 mm from 6 mm to 0.15 L above the distal end).
    At each level where every ray within +-25 mm hits, the groove depth at an ML position
    (|ml| <= 20 mm) is how far its surface lies behind the lower of the two facet crests
    (the most anterior points medial and lateral of it). The surface point with the greatest
    depth is returned.
    """
    import open3d as o3d

    scene = raycasting_scene([mesh])
    ml = np.arange(-30.0, 30.0 + 1e-9, 1.0)
    levels = np.arange(6.0, 0.15 * L, 2.0)
    h_c = centre @ up
    far = 200.0
    o = (centre[None, None] + anterior * far + ml[None, :, None] * lateral
         + (h_bot + levels - h_c)[:, None, None] * up)
    rays = np.concatenate([o, np.broadcast_to(-anterior, o.shape)], -1).reshape(-1, 6)
    t = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy().reshape(o.shape[:2])
    prof = far - t  # anterior coordinate of the surface, -inf where the ray missed
    best = (1.0, None)
    inner = np.abs(ml) <= 25.0
    for i in range(len(levels)):
        row = prof[i]
        if not np.all(np.isfinite(row[inner])):
            continue
        for k in np.flatnonzero(np.abs(ml) <= 20.0):
            depth = min(row[:k].max(), row[k + 1:].max()) - row[k]
            if best[0] < depth < 20.0:
                best = (depth, (i, k))
    if best[1] is None:
        raise MeshError("no trochlear groove (>= 1 mm deep) found on the anterior distal femur")
    i, k = best[1]
    return o[i, k] - anterior * t[i, k]


def _shaft_axis(v):
    """Shaft axis of a long bone: (point (3,), unit direction (3,)) of the line through the centroids of
    8 cross-sections of its middle 40 %, the sections cut along the principal axis of the vertices
    (then along the fitted line, once more). The direction's sign is arbitrary."""
    c = v.mean(0)
    a = np.linalg.svd(v - c, full_matrices=False)[2][0]
    for _ in range(2):
        h = (v - c) @ a
        edges = h.min() + np.ptp(h) * np.linspace(0.3, 0.7, 9)
        cuts = [v[(h >= e0) & (h < e1)] for e0, e1 in zip(edges[:-1], edges[1:])]
        if min(len(k) for k in cuts) < 3:
            raise MeshError("femur shaft not found: too few vertices in the middle of the bone")
        cen = np.array([k.mean(0) for k in cuts])
        c = cen.mean(0)
        a2 = np.linalg.svd(cen - c, full_matrices=False)[2][0]
        a = a2 if a2 @ a >= 0 else -a2
    return c, a


def _check_side(v, up, anterior, side):
    """Refuse a femur of the other side: the condyles must project posteriorly of the shaft.

    In the distal 15 % the bone reaches much farther behind the shaft axis (the condyles) than in
    front of it (the trochlea); with the wrong side the computed anterior points posteriorly.
    """
    c, a = _shaft_axis(v)
    h = v @ up
    band = h < h.min() + 0.15 * np.ptp(h)
    ap = (v[band] - c) @ orthogonalise(anterior, a)
    if ap.max() >= -ap.min():
        raise MeshError(f"femur does not look like a {side} femur: its condyles project anteriorly "
                        f"({ap.max():.0f} mm in front of the shaft axis, {-ap.min():.0f} mm behind) with side={side!r}")


def femur_axes_guess(vertices):
    """Rough (up, medial) unit vectors of a femur in any orientation, from its shape alone.

    up: along the shaft axis (``_shaft_axis``) towards the end whose extreme 3 % tip lies farthest
    from the axis (the femoral head, which sits medial of the shaft; the condyles straddle it);
    medial: from the axis towards that tip's centroid, perpendicular to up (off the true medial
    direction by about the neck's anteversion, ~10 deg).
    """
    v = np.asarray(vertices, dtype=np.float64)
    c, a = _shaft_axis(v)
    h = (v - c) @ a
    r = v - c - np.outer(h, a)
    L = np.ptp(h)
    tips = [r[(sg * h) > (sg * h).max() - 0.03 * L].mean(0) for sg in (1.0, -1.0)]
    k = int(np.argmax([np.linalg.norm(t) for t in tips]))
    up = a if k == 0 else -a
    return up, unit(tips[k])


def _posterior_condylar_direction(v, up, posterior):
    """Posterior unit vector normal to the posterior condylar line (perpendicular to up).

    The distal 15 % of the bone is projected on the plane normal to up; of its convex hull's
    edges whose outward normal lies within 45 deg of the rough ``posterior``, the longest is the
    line tangent to both posterior condyles (it bridges the intercondylar notch).
    """
    from scipy.spatial import ConvexHull

    h = v @ up
    band = v[h < h.min() + 0.15 * np.ptp(h)]
    e1 = orthogonalise(posterior, up)
    e2 = np.cross(up, e1)
    P = np.stack([band @ e1, band @ e2], 1)
    hull = ConvexHull(P)
    best, n_best = 0.0, None
    for i, j in hull.simplices:
        d = P[j] - P[i]
        n = np.array([d[1], -d[0]]) / max(np.linalg.norm(d), 1e-12)
        if n @ (P[i] - P.mean(0)) < 0:
            n = -n
        if n[0] > np.cos(np.radians(45.0)) and np.linalg.norm(d) > best:
            best, n_best = float(np.linalg.norm(d)), n
    if n_best is None:
        raise MeshError("posterior condyles not found: no hull edge behind the distal femur")
    return unit(n_best[0] * e1 + n_best[1] * e2)


def _epicondyles(v, up, anterior, s):
    """Indices of the medial and lateral epicondyles: the extreme vertices along the medial direction
    (s * up x anterior) within the band 2-15 % of the length above the distal end along up."""
    medial = s * unit(np.cross(up, anterior))
    h = v @ up
    h_bot, L = h.min(), np.ptp(h)
    idx = np.flatnonzero((h > h_bot + 0.02 * L) & (h < h_bot + 0.15 * L))
    ml = v[idx] @ medial
    return int(idx[np.argmax(ml)]), int(idx[np.argmin(ml)])


def femur_anatomical_frame(mesh, side="right", axes=None):
    """The femur's anatomical frame and landmarks from the mesh alone. Returns a FemurFrame.

    mesh: femur Mesh in mm, in any orientation and position (the file's own frame). Rough axes come
    from the shape (``femur_axes_guess``: shaft axis, head end, medial side), or from ``axes`` =
    (superior, anterior) rough unit vectors in file coords (``parse_femur_axes``: the override for
    a mesh whose shape leaves them ambiguous); the side then fixes
    anterior (right: medial x up), and a femur whose condyles project anteriorly of the shaft is
    the other side's (MeshError). The femoral head is fitted, the anterior seed of the epicondyle
    search is the normal of the posterior condylar line, and the landmark code runs in two passes
    (long axis: the shaft axis, then the mechanical axis). Every step is computed in the mesh's own
    coordinates, so a rigidly moved mesh gives the moved frame (data_specs/anatomy.md).
    """
    s = side_sign(side)
    v = np.asarray(mesh.vertices, dtype=np.float64)
    if len(v) < 100:
        raise MeshError(f"femur mesh has only {len(v)} vertices")
    if axes is None:
        up, medial = femur_axes_guess(v)
    else:
        up, anterior_hint = unit(axes[0]), unit(axes[1])
        medial = s * unit(np.cross(up, anterior_hint))
    anterior = s * unit(np.cross(medial, up))
    try:
        head_c, head_r, _ = _fit_head(v, up, medial)
    except MeshError as e:
        raise MeshError(f"femur does not look like a {side} femur: {e}") from None
    _check_side(v, up, anterior, side)
    seed = -_posterior_condylar_direction(v, up, -anterior)  # anterior
    for _ in range(2):  # pass 1: the shaft axis as long axis; pass 2: the mechanical axis found in pass 1
        i_med, i_lat = _epicondyles(v, up, orthogonalise(seed, up), s)
        med_epi, lat_epi = v[i_med], v[i_lat]
        centre = 0.5 * (med_epi + lat_epi)
        up = unit(head_c - centre)
    z = up
    x = orthogonalise(s * (lat_epi - med_epi), z)
    y = np.cross(z, x)
    R = np.stack([x, y, z], 1)
    anterior, lateral = y, s * x
    medial = -lateral
    h = v @ z
    h_bot, L = h.min(), h.max() - h.min()
    rel = v - centre
    near = h < h_bot + 0.15 * L
    mlr = rel @ medial
    apr = rel @ anterior
    pm = np.flatnonzero(near & (mlr > 10.0))
    pl = np.flatnonzero(near & (mlr < -10.0))
    if len(pm) == 0 or len(pl) == 0:
        raise MeshError("femoral condyles not found on both sides of the distal centre")
    post_med, post_lat = v[pm[np.argmin(apr[pm])]], v[pl[np.argmin(apr[pl])]]
    if axes is not None and (z @ unit(axes[0]) < AXES_AGREEMENT_COS or y @ unit(axes[1]) < AXES_AGREEMENT_COS):
        raise MeshError(f"the femur_axes override (superior {np.round(axes[0], 3)}, anterior {np.round(axes[1], 3)}) "
                        f"disagrees with the frame found on the bone (superior {np.round(z, 2)}, anterior "
                        f"{np.round(y, 2)}): more than 45 deg apart")
    trochlea = _trochlea(mesh, z, anterior, lateral, centre, h_bot, L)
    dist35 = h < h_bot + 35.0
    ap_depth = float(np.ptp(v[dist35] @ anterior))
    landmarks = {
        "hip_centre": head_c, "distal_centre": centre, "medial_epicondyle": med_epi.copy(),
        "lateral_epicondyle": lat_epi.copy(), "trochlea": trochlea,
        "posterior_medial_condyle": post_med.copy(), "posterior_lateral_condyle": post_lat.copy(),
    }
    return FemurFrame(
        side=side, head_centre=head_c, head_radius_mm=head_r, distal_centre=centre,
        mechanical_axis=z.copy(), transepicondylar_axis=unit(lat_epi - med_epi),
        posterior_condylar_axis=unit(post_lat - post_med), length_mm=float(L),
        epicondylar_width_mm=float(np.linalg.norm(lat_epi - med_epi)), ap_depth_mm=ap_depth,
        T_femur_anat=from_rt(R, centre), landmarks=landmarks,
    )

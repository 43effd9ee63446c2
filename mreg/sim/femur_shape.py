"""A shape space of femurs: smooth deformations of a real femur mesh, drawn per capture session.

Every deformation is a map of 3-D space applied to the vertices (the triangles are kept), in
the femur's anatomical frame ``anat`` of a right femur (mm; origin the distal centre, x lateral,
y anterior, z proximal; data_specs/anatomy.md). Applied in this order:

| step | parameters | map p -> p' |
|---|---|---|
| condyles | ``medial_condyle``, ``lateral_condyle`` (relative) | p + s (p - c) exp(-abs(p - c)^2 / (2 (1.5 r)^2)) about each posterior condyle's fitted sphere (c, r) |
| trochlea | ``trochlea_depth_mm`` (+ deeper) | p - d w(p) y: w a Gaussian about the groove (8 mm ML, 18 mm along z) times a sigmoid that keeps the posterior bone still |
| osteophytes | ``osteophytes``: (angle_rad, height_mm, size_mm) each | p + h exp(-abs(p - a)^2 / (2 h^2)) u: a bump of height h at the distal periphery a (the extreme vertex along u = (cos angle, sin angle, 0) at that height above the distal end) |
| varus / valgus | ``varus_deg`` (+ varus: the distal end turned medially) | rotation about anat y through (0, 0, 50 mm) by varus_deg blended from 1 below z = 20 mm to 0 above 80 mm |
| smooth warp | ``warp_amplitude_mm`` (RMS), ``warp_length_mm``, ``warp_seed`` | p + sum_k a_k sin(w_k . p + phi_k), 8 random Fourier terms, w_k ~ N(0, I / length^2) |
| size | ``ml_scale``, ``ap_scale``, ``length_scale`` | (x, y, z) scaled about the distal centre |

Each step's displacement has a Lipschitz constant below 1 (checked; ``FemurShapeError`` beyond
0.8), so each map is injective: a closed mesh stays closed and free of self-intersections, with
the same connectivity (watertight stays watertight). ``FemurShape()`` is the identity and
``deform_femur`` then returns the mesh itself. Landmarks of a deformed femur are recomputed from
its geometry (``femur_frame.femur_anatomical_frame``) by whoever needs them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json

import numpy as np

from mreg.geometry.fitting import fit_sphere


class FemurShapeError(ValueError):
    """Shape parameters outside what the deformation keeps plausible and injective, or a bad config."""


@dataclasses.dataclass(frozen=True)
class FemurShape:
    """Parameters of one femur deformation (the defaults are the identity); see the module docstring."""

    ml_scale: float = 1.0
    ap_scale: float = 1.0
    length_scale: float = 1.0
    warp_amplitude_mm: float = 0.0
    warp_length_mm: float = 60.0
    warp_seed: int = 0
    medial_condyle: float = 0.0
    lateral_condyle: float = 0.0
    trochlea_depth_mm: float = 0.0
    osteophytes: tuple = ()  # ((angle_rad, height_mm, size_mm), ...)
    varus_deg: float = 0.0

    def is_identity(self):
        """True when no step moves a vertex (the warp's length and seed do nothing at zero amplitude)."""
        return dataclasses.replace(self, warp_length_mm=FemurShape.warp_length_mm, warp_seed=0) == FemurShape()

    def as_dict(self):
        d = dataclasses.asdict(self)
        d["osteophytes"] = [list(o) for o in self.osteophytes]
        return d

    def short_id(self):
        """8 hex digits naming these parameters."""
        return hashlib.sha1(json.dumps(self.as_dict(), sort_keys=True).encode()).hexdigest()[:8]


N_WARP_TERMS = 8
MAX_LIPSCHITZ = 0.8  # largest displacement gradient bound accepted per step
VARUS_PIVOT_MM = 50.0  # pivot height above the distal centre
VARUS_BLEND_MM = (20.0, 80.0)  # full angulation below, none above
OSTEOPHYTE_HEIGHT_MM = (3.0, 20.0)  # where osteophytes sit, above the distal end (the articular margins, below the epicondyles)
OSTEOPHYTE_EXCLUDED_SECTOR_DEG = 45.0  # half-width of the posterior sector kept free (articular, not margin)


def _check_lipschitz(bound, step):
    if not bound < MAX_LIPSCHITZ:
        raise FemurShapeError(f"femur shape step {step!r} would fold the surface (displacement gradient bound "
                              f"{bound:.2f} >= {MAX_LIPSCHITZ}): reduce its amplitude or enlarge its length scale")


def _condyle_sphere(p, medial):
    """(centre, radius) of a posterior condyle (anat coords of a right femur: medial = -x)."""
    z0 = p[:, 2].min()
    sel = (p[:, 1] < -5.0) & (p[:, 2] < z0 + 45.0) & ((-p[:, 0] if medial else p[:, 0]) > 8.0)
    c, r, _ = fit_sphere(p[sel])
    if not 10.0 <= r <= 45.0:
        raise FemurShapeError(f"{'medial' if medial else 'lateral'} posterior condyle fit gave radius {r:.1f} mm: not a femur?")
    return c, r


def condyle_map(p, scale, centre, radius):
    """Radial growth (scale > 0) or shrinkage of the bone about a condyle's centre, fading with distance."""
    if scale == 0.0:
        return p
    _check_lipschitz(abs(scale), "condyle")
    sigma = 1.5 * radius
    d = p - centre
    w = np.exp(-np.sum(d * d, 1) / (2 * sigma**2))
    return p + scale * d * w[:, None]


def trochlea_map(p, depth_mm, trochlea):
    """The trochlear groove deepened by depth_mm (posteriorly; < 0: shallower) about the trochlea landmark."""
    if depth_mm == 0.0:
        return p
    sx, sz, sy = 8.0, 18.0, 4.0
    _check_lipschitz(abs(depth_mm) * (np.exp(-0.5) / sx + np.exp(-0.5) / sz + 0.25 / sy), "trochlea")
    gx = np.exp(-((p[:, 0] - trochlea[0]) ** 2) / (2 * sx**2))
    gz = np.exp(-((p[:, 2] - trochlea[2] - 10.0) ** 2) / (2 * sz**2))
    sig = 1.0 / (1.0 + np.exp(-(p[:, 1] - (trochlea[1] - 12.0)) / sy))
    out = p.copy()
    out[:, 1] -= depth_mm * gx * gz * sig
    return out


def osteophyte_map(p, angle_rad, height_mm, size_mm, surface):
    """A bony bump of size_mm at the distal periphery: the vertex of ``surface`` (anat coords) farthest
    along (cos angle, sin angle, 0) within 2 mm of height_mm above the distal end."""
    if size_mm <= 0.0:
        return p
    u = np.array([np.cos(angle_rad), np.sin(angle_rad), 0.0])
    z0 = surface[:, 2].min()
    slab = surface[np.abs(surface[:, 2] - (z0 + height_mm)) < 2.0]
    if len(slab) == 0:
        raise FemurShapeError(f"no vertices {height_mm:.1f} mm above the distal end for an osteophyte")
    a = slab[np.argmax(slab @ u)]
    d = p - a
    return p + size_mm * np.exp(-np.sum(d * d, 1) / (2 * size_mm**2))[:, None] * u


def _smoothstep(t):
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3 - 2 * t)


def varus_map(p, varus_deg):
    """The distal femur angulated in the coronal plane: + varus (distal end medially, for a right femur)."""
    if varus_deg == 0.0:
        return p
    theta = np.deg2rad(varus_deg)
    lo, hi = VARUS_BLEND_MM
    _check_lipschitz(abs(theta) * (1.0 + 1.5 * 80.0 / (hi - lo)), "varus")
    q = np.array([0.0, 0.0, VARUS_PIVOT_MM])
    a = theta * (1.0 - _smoothstep((p[:, 2] - lo) / (hi - lo)))
    d = p - q
    c, s = np.cos(a), np.sin(a)
    out = p.copy()
    out[:, 0] = q[0] + c * d[:, 0] + s * d[:, 2]
    out[:, 2] = q[2] - s * d[:, 0] + c * d[:, 2]
    return out


def _warp_terms(amplitude_mm, length_mm, seed):
    rng = np.random.default_rng([int(seed), 1811])
    omega = rng.normal(0.0, 1.0 / length_mm, (N_WARP_TERMS, 3))
    phase = rng.uniform(0.0, 2 * np.pi, N_WARP_TERMS)
    a = rng.normal(0.0, 1.0, (N_WARP_TERMS, 3))
    a *= amplitude_mm * np.sqrt(2.0 / np.sum(a * a))  # E|u|^2 = amplitude^2
    return omega, phase, a


def warp_map(p, amplitude_mm, length_mm, seed):
    """A smooth random displacement field of RMS amplitude_mm and length scale length_mm."""
    if amplitude_mm == 0.0:
        return p
    if not length_mm > 0:
        raise FemurShapeError(f"warp_length_mm must be > 0, got {length_mm}")
    omega, phase, a = _warp_terms(amplitude_mm, length_mm, seed)
    _check_lipschitz(float(np.sum(np.linalg.norm(a, axis=1) * np.linalg.norm(omega, axis=1))), "warp")
    return p + np.sin(p @ omega.T + phase) @ a


def deform_femur(mesh, frame, shape):
    """The femur Mesh deformed by a FemurShape (same triangles). frame: the mesh's FemurFrame (right femur)."""
    if shape.is_identity():
        return mesh
    if frame.side != "right":
        raise FemurShapeError("deform_femur works on a right femur (mirror a left one first)")
    for name in ("ml_scale", "ap_scale", "length_scale"):
        if not 0.5 <= getattr(shape, name) <= 1.5:
            raise FemurShapeError(f"{name} must be within 0.5-1.5, got {getattr(shape, name)}")
    T = frame.T_femur_anat
    R, o = T[:3, :3], T[:3, 3]
    p = (np.asarray(mesh.vertices, np.float64) - o) @ R
    lm = {k: (v - o) @ R for k, v in frame.landmarks.items()}
    if shape.medial_condyle or shape.lateral_condyle:
        spheres = [_condyle_sphere(p, medial) for medial in (True, False)]
        p = condyle_map(p, shape.medial_condyle, *spheres[0])
        p = condyle_map(p, shape.lateral_condyle, *spheres[1])
    p = trochlea_map(p, shape.trochlea_depth_mm, lm["trochlea"])
    for angle, height, size in shape.osteophytes:
        p = osteophyte_map(p, angle, height, size, p)
    p = varus_map(p, shape.varus_deg)
    p = warp_map(p, shape.warp_amplitude_mm, shape.warp_length_mm, shape.warp_seed)
    p = p * np.array([shape.ml_scale, shape.ap_scale, shape.length_scale])
    return dataclasses.replace(mesh, vertices=p @ R.T + o, source=f"{mesh.source} [shape {shape.short_id()}]")


def _uniform(rng, lo_hi):
    lo, hi = (float(x) for x in lo_hi)
    if hi < lo:
        raise FemurShapeError(f"range {lo_hi} has its upper end below its lower end")
    return float(rng.uniform(lo, hi))


def draw_femur_shape(shape_cfg, rng):
    """A FemurShape drawn from the ``anatomy.shape`` config block (the identity when not enabled)."""
    if not shape_cfg.enabled:
        return FemurShape()
    c = shape_cfg
    ml, ap, length = _uniform(rng, c.ml_scale), _uniform(rng, c.ap_scale), _uniform(rng, c.length_scale)
    warp = _uniform(rng, c.warp_amplitude_mm)
    warp_seed = int(rng.integers(1 << 31))
    med, lat = _uniform(rng, c.condyle_scale), _uniform(rng, c.condyle_scale)
    troch = _uniform(rng, c.trochlea_depth_mm)
    lo, hi = (int(x) for x in c.osteophytes)
    n = int(rng.integers(lo, hi + 1))
    free = np.deg2rad(OSTEOPHYTE_EXCLUDED_SECTOR_DEG)
    ost = []
    for _ in range(n):
        # around the periphery, leaving the posterior sector (-90 deg +- the excluded half-width) free
        angle = -np.pi / 2 + free + float(rng.uniform(0.0, 2 * np.pi - 2 * free))
        ost.append((angle, _uniform(rng, OSTEOPHYTE_HEIGHT_MM), _uniform(rng, c.osteophyte_size_mm)))
    varus = _uniform(rng, c.varus_valgus_deg)
    return FemurShape(ml_scale=ml, ap_scale=ap, length_scale=length, warp_amplitude_mm=warp,
                      warp_length_mm=float(c.warp_length_mm), warp_seed=warp_seed, medial_condyle=med,
                      lateral_condyle=lat, trochlea_depth_mm=troch, osteophytes=tuple(ost), varus_deg=varus)


FEMUR_STREAM = 181  # the per-session random stream of the femur draw: default_rng([seed, session, 181])


def session_femur(anatomy_cfg, seed, session):
    """(femur path or "" for the parametric femur, FemurShape) of a capture session.

    ``anatomy.femur`` set: that femur, undeformed, for every session. Else an entry of
    ``anatomy.population`` minus ``anatomy.held_out`` (uniformly), then a FemurShape, both from the
    session's own stream ``default_rng([seed, session, FEMUR_STREAM])``. ``anatomy.parametric``:
    the built-in femur, deformed by the drawn shape.
    """
    if anatomy_cfg.femur:
        if anatomy_cfg.parametric:
            raise FemurShapeError("anatomy.femur and anatomy.parametric=True exclude each other")
        return str(anatomy_cfg.femur), FemurShape()
    rng = np.random.default_rng([int(seed), int(session), FEMUR_STREAM])
    if anatomy_cfg.parametric:
        return "", draw_femur_shape(anatomy_cfg.shape, rng)
    population = [str(e) for e in anatomy_cfg.population]
    unknown = [e for e in anatomy_cfg.held_out if e not in population]
    if unknown:
        raise FemurShapeError(f"anatomy.held_out names {unknown}, not in anatomy.population {population}")
    pool = [e for e in population if e not in set(anatomy_cfg.held_out)]
    if not pool:
        raise FemurShapeError(f"anatomy.held_out {list(anatomy_cfg.held_out)} leaves no femur of the population to draw")
    entry = pool[int(rng.integers(len(pool)))]
    return entry, draw_femur_shape(anatomy_cfg.shape, rng)

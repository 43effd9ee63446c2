"""Bone meshes: loading with unit detection, the femur's anatomical frame, knee assembly.

Meshes are plain ``Mesh`` values (vertices in mm, triangles); Open3D objects
are made at the edges. The default meshes are the Visible Human Female bones in
``../shared/data/anatomy`` (zlib licence, see that folder's SOURCE.md); they are
read from there, never copied into the repository.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from pathlib import Path

import numpy as np

from mreg.geometry.fitting import fit_sphere
from mreg.geometry.normals import triangle_areas, triangle_normals
from mreg.geometry.se3_np import (from_rt, inverse, minimal_rotation, orthogonalise, rotation_about_line,
                                  transform_points, translation, unit)

# The repository's sibling ``shared/data/anatomy``; override with MREG_ANATOMY_DIR
# or the ``anatomy.dir`` config key.
DEFAULT_ANATOMY_DIR = Path(__file__).resolve().parents[3] / "shared" / "data" / "anatomy"

BONE_FILES = {"femur": "FemurR.stl", "tibia": "TibiaR.stl", "patella": "PatellaR.stl", "fibula": "FibulaR.stl"}

# Plausible largest bounding-box extent of each bone, in mm (adult, generous).
EXTENT_RANGE_MM = {"femur": (300.0, 600.0), "tibia": (250.0, 500.0), "fibula": (250.0, 500.0),
                   "patella": (25.0, 80.0), None: (10.0, 1000.0)}


class MeshError(ValueError):
    """A mesh file that is missing, unreadable, empty or of implausible size."""


@dataclasses.dataclass(frozen=True)
class Mesh:
    """A triangle mesh in mm: vertices (V, 3) float64, triangles (F, 3) int32."""

    vertices: np.ndarray
    triangles: np.ndarray
    name: str = ""
    source: str = ""  # file it came from, or "parametric"
    scale_to_mm: float = 1.0  # factor applied to the file's coordinates

    def transformed(self, T):
        """Copy with vertices mapped by the 4x4 transform T."""
        v = self.vertices @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]
        return dataclasses.replace(self, vertices=v)


def anatomy_dir(path=None):
    """Resolve the anatomy folder: explicit path, else $MREG_ANATOMY_DIR, else ../shared/data/anatomy."""
    return Path(path or os.environ.get("MREG_ANATOMY_DIR") or DEFAULT_ANATOMY_DIR)


def detect_scale_to_mm(extent, bone=None, units="auto"):
    """Factor that converts file units to mm, judged from the largest extent.

    ``units`` may be "m", "mm" or "auto". Raises MeshError when the size makes
    no sense for the bone in either unit.
    """
    lo, hi = EXTENT_RANGE_MM.get(bone, EXTENT_RANGE_MM[None])
    if units == "mm":
        scale = 1.0
    elif units == "m":
        scale = 1000.0
    elif units == "auto":
        if lo <= extent <= hi:
            scale = 1.0
        elif lo <= extent * 1000.0 <= hi:
            scale = 1000.0
        else:
            raise MeshError(
                f"mesh of {bone or 'bone'} has largest extent {extent:g} file units: neither mm "
                f"nor m gives a plausible size ({lo:g}-{hi:g} mm); pass units='mm' or 'm' if it is right"
            )
    else:
        raise MeshError(f"units must be 'auto', 'm' or 'mm', got {units!r}")
    if not lo <= extent * scale <= hi:
        raise MeshError(f"{bone or 'bone'} mesh is {extent * scale:.1f} mm long with units={units!r}; expected {lo:g}-{hi:g} mm")
    return scale


def load_mesh(path, bone=None, units="auto"):
    """Load an STL/PLY/OBJ bone mesh, converting m -> mm when needed. Returns a Mesh."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise MeshError(f"mesh file not found: {path} (set MREG_ANATOMY_DIR or the config's anatomy.dir)")
    if path.suffix.lower() not in (".stl", ".ply", ".obj", ".off", ".gltf", ".glb"):
        raise MeshError(f"unsupported mesh format {path.suffix!r}: use STL, PLY or OBJ")
    m = o3d.io.read_triangle_mesh(str(path))
    m.remove_duplicated_vertices()
    m.remove_unreferenced_vertices()
    v = np.asarray(m.vertices, dtype=np.float64)
    f = np.asarray(m.triangles, dtype=np.int32)
    if len(v) < 4 or len(f) < 4:
        raise MeshError(f"{path}: no usable triangles (read {len(v)} vertices, {len(f)} triangles)")
    if not np.all(np.isfinite(v)):
        raise MeshError(f"{path}: vertices hold NaN or inf")
    extent = float(np.max(v.max(0) - v.min(0)))
    scale = detect_scale_to_mm(extent, bone, units)
    return Mesh(vertices=v * scale, triangles=f, name=bone or path.stem, source=str(path), scale_to_mm=scale)


def load_bone(bone, directory=None):
    """Load one of the default bones ('femur', 'tibia', 'patella', 'fibula') from the anatomy folder."""
    if bone not in BONE_FILES:
        raise MeshError(f"unknown bone {bone!r}; known: {sorted(BONE_FILES)}")
    return load_mesh(anatomy_dir(directory) / BONE_FILES[bone], bone=bone)


def to_open3d(mesh):
    """Mesh -> open3d.geometry.TriangleMesh (with vertex normals)."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.array(mesh.vertices, dtype=np.float64)),
                                  o3d.utility.Vector3iVector(np.array(mesh.triangles, dtype=np.int32)))
    m.compute_vertex_normals()
    return m


# ---------------------------------------------------------------------------
# Sides, flexion and the knee's constants
# ---------------------------------------------------------------------------

SIDES = ("right", "left")
PATELLA_MODES = ("native", "retracted", "everted")
FLEXION_RANGE_DEG = (0.0, 120.0)
DEFAULT_JOINT_GAP_MM = 5.0  # bone-to-bone: femoral + tibial cartilage (~2.5 mm each)
JOINT_GAP_RANGE_MM = (0.0, 30.0)
PATELLA_FLEXION_RATIO = 0.7  # patellar flexion relative to the femur, per degree of knee flexion
PATELLA_EVERSION_DEG = 90.0
PATELLA_RETRACTION_MM = 40.0  # lateral displacement of a retracted patella
PATELLA_CLEARANCE_MM = 3.0  # least bone-to-bone distance of a retracted or everted patella
FIBULA_HEAD_DROP_MM = 12.0  # fibular head apex below the top of the tibia
FIBULA_CLEARANCE_MM = 1.0  # tibiofibular joint space
FIBULA_MALLEOLUS_ML_MM = 25.0  # distal fibula lateral of the ankle centre
MIRROR_Y = np.diag([1.0, -1.0, 1.0, 1.0])  # reflection across the file frame's sagittal (x-z) plane


class AnatomyError(ValueError):
    """Bad arguments to the anatomy functions (side, flexion, patella mode, gap)."""


def _face_normals_areas(mesh):
    v, f = mesh.vertices, mesh.triangles
    return triangle_normals(v, f), triangle_areas(v, f), v[f].mean(1)


def mesh_volume_mm3(mesh):
    """Signed volume of a closed mesh in mm^3 (positive when the winding is outward)."""
    v = mesh.vertices[mesh.triangles]
    return float(np.sum(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2]))) / 6.0)


def _side_sign(side):
    if side not in SIDES:
        raise AnatomyError(f"side must be 'right' or 'left', got {side!r}")
    return 1.0 if side == "right" else -1.0


def mirror_mesh(mesh):
    """Mirror a bone across the file frame's sagittal plane (y -> -y): a right bone becomes a left one.

    The triangle winding is flipped so normals stay outward (the volume stays positive).
    The name is kept (it names the bone); ``source`` is marked as mirrored.
    """
    v = np.asarray(mesh.vertices, dtype=np.float64) * np.array([1.0, -1.0, 1.0])
    f = np.ascontiguousarray(np.asarray(mesh.triangles)[:, [0, 2, 1]])
    return dataclasses.replace(mesh, vertices=v, triangles=f, source=f"{mesh.source} [mirrored y->-y]")


# ---------------------------------------------------------------------------
# The femur's anatomical frame
# ---------------------------------------------------------------------------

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


def _raycast_scene(mesh):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.triangles, np.uint32)))
    return scene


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

    scene = _raycast_scene(mesh)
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
    s = _side_sign(side)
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


# ---------------------------------------------------------------------------
# Parametric bones: signed-distance models meshed by marching tetrahedra
# ---------------------------------------------------------------------------

def _sd_sphere(p, c, r):
    return np.linalg.norm(p - np.asarray(c, float), axis=-1) - r


def _sd_capsule(p, a, b, r):
    a, b = np.asarray(a, float), np.asarray(b, float)
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - a - t[..., None] * ab, axis=-1) - r


def _sd_ellipsoid(p, c, radii):
    """Approximate signed distance to an axis-aligned ellipsoid (exact on the surface's zero set)."""
    q = (p - np.asarray(c, float)) / np.asarray(radii, float)
    k0 = np.linalg.norm(q, axis=-1)
    k1 = np.linalg.norm(q / np.asarray(radii, float), axis=-1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)


def _smin(a, b, k):
    """Smooth union of two signed distances (blend width k mm)."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1 - h) + a * h - k * h * (1 - h)


def _ssub(a, b, k):
    """Smooth subtraction: a minus b."""
    return -_smin(-a, b, k)


# Kuhn triangulation of the unit cube into 6 tetrahedra sharing the 000-111 diagonal; it is
# conforming across neighbouring cubes, so the extracted surface is closed.
_CUBE = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def _kuhn_tets():
    import itertools

    tets = []
    for perm in itertools.permutations(range(3)):
        c = np.zeros(3, int)
        path = [c.copy()]
        for ax in perm:
            c[ax] = 1
            path.append(c.copy())
        tets.append([int(np.flatnonzero((_CUBE == q).all(1))[0]) for q in path])
    return np.array(tets)


def marching_tetrahedra(field, origin, step):
    """Closed, outward-wound triangle surface of {field < 0} on a regular grid.

    field: (nx, ny, nz) values at grid points origin + step * (i, j, k); negative inside and
    positive on the whole grid boundary. Returns (vertices (V, 3) float64, triangles (F, 3) int32).
    """
    f = np.asarray(field, dtype=np.float64).copy()
    f[f == 0] = 1e-9
    nx, ny, nz = f.shape
    if (f[[0, -1]] < 0).any() or (f[:, [0, -1]] < 0).any() or (f[:, :, [0, -1]] < 0).any():
        raise MeshError("the shape touches the grid boundary: enlarge the grid")
    idx = np.arange(f.size).reshape(f.shape)
    corner = np.stack([idx[i:nx - 1 + i, j:ny - 1 + j, k:nz - 1 + k].ravel() for i, j, k in _CUBE], 1)
    flat = f.ravel()
    # keep only cubes that the surface crosses
    cf = flat[corner]
    crossing = (cf.min(1) < 0) & (cf.max(1) > 0)
    corner = corner[crossing]
    grid_pts = lambda ids: origin + step * np.stack(np.unravel_index(ids, f.shape), -1).astype(np.float64)
    edge_keys, tri_pairs, refs = [], [], []
    for tet in _kuhn_tets():
        t = corner[:, tet]  # (N, 4) grid ids
        val = flat[t]
        inside = val < 0
        code = inside @ (1 << np.arange(4))
        for c in range(1, 15):
            sel = code == c
            if not sel.any():
                continue
            tin = [i for i in range(4) if c >> i & 1]
            tout = [i for i in range(4) if not c >> i & 1]
            ts = t[sel]
            if len(tin) in (1, 3):
                a = tin[0] if len(tin) == 1 else tout[0]
                others = [i for i in range(4) if i != a]
                tris = [[(a, others[0]), (a, others[1]), (a, others[2])]]
            else:
                (a, b), (cc, d) = tin, tout
                tris = [[(a, cc), (a, d), (b, d)], [(a, cc), (b, d), (b, cc)]]
            ref = grid_pts(ts[:, tout]).mean(1) - grid_pts(ts[:, tin]).mean(1)
            for tri in tris:
                keys = []
                for i, j in tri:
                    lo = np.minimum(ts[:, i], ts[:, j]).astype(np.int64)
                    hi = np.maximum(ts[:, i], ts[:, j]).astype(np.int64)
                    keys.append(lo * f.size + hi)
                edge_keys.append(np.stack(keys, 1))
                refs.append(ref)
    keys = np.concatenate(edge_keys)
    ref = np.concatenate(refs)
    uniq, inv = np.unique(keys.ravel(), return_inverse=True)
    lo, hi = uniq // f.size, uniq % f.size
    fl, fh = flat[lo], flat[hi]
    w = np.clip(fl / (fl - fh), 0.02, 0.98)[:, None]
    verts = grid_pts(lo) * (1 - w) + grid_pts(hi) * w
    tris = inv.reshape(-1, 3).astype(np.int32)
    n = np.cross(verts[tris[:, 1]] - verts[tris[:, 0]], verts[tris[:, 2]] - verts[tris[:, 0]])
    flip = np.einsum("ij,ij->i", n, ref) < 0
    tris[flip] = tris[flip][:, [0, 2, 1]]
    return verts, tris


def _mesh_sdf(sdf, lo, hi, grid_mm, name):
    lo = np.asarray(lo, float) - 2 * grid_mm
    hi = np.asarray(hi, float) + 2 * grid_mm
    axes = [np.arange(a, b + grid_mm, grid_mm) for a, b in zip(lo, hi)]
    P = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    field = sdf(P.reshape(-1, 3)).reshape(P.shape[:3])
    v, f = marching_tetrahedra(field, lo, grid_mm)
    return Mesh(vertices=v, triangles=f, name=name, source="parametric", scale_to_mm=1.0)


def _check_grid(grid_mm):
    if not 0.5 <= grid_mm <= 6.0:
        raise AnatomyError(f"grid_mm must be within 0.5-6 mm, got {grid_mm}")


def parametric_femur(length_mm=430.0, head_radius_mm=23.0, epicondylar_width_mm=80.0,
                     neck_shaft_angle_deg=127.0, anteversion_deg=12.0, grid_mm=2.5):
    """A built-in right femur: closed, outward-wound triangle mesh in mm, name 'parametric_femur'.

    Shaft, neck + spherical head, greater trochanter, metaphysis, two distal condyles with an
    intercondylar notch, epicondyles and an anterior trochlear groove, as a smooth union of
    simple solids meshed by marching tetrahedra (``grid_mm`` spacing). Axes as FemurR.stl:
    +z superior, +x anterior, +y medial; the distal end at z = 0, the head top at z = length_mm.
    """
    if not 250.0 <= length_mm <= 600.0:
        raise AnatomyError(f"length_mm must be within 250-600, got {length_mm}")
    if not 12.0 <= head_radius_mm <= 35.0:
        raise AnatomyError(f"head_radius_mm must be within 12-35, got {head_radius_mm}")
    if not 55.0 <= epicondylar_width_mm <= 110.0:
        raise AnatomyError(f"epicondylar_width_mm must be within 55-110, got {epicondylar_width_mm}")
    _check_grid(grid_mm)
    return _parametric_femur(float(length_mm), float(head_radius_mm), float(epicondylar_width_mm),
                             float(neck_shaft_angle_deg), float(anteversion_deg), float(grid_mm))


@functools.lru_cache(maxsize=8)
def _parametric_femur(L, rh, W, nsa_deg, av_deg, grid_mm):
    u = W / 80.0
    off = 42.0 * u  # head offset from the shaft axis
    av = np.deg2rad(av_deg)
    head = np.array([off * np.sin(av), off * np.cos(av), L - rh])
    neck_len = off / np.sin(np.deg2rad(180.0 - nsa_deg))
    neck_base = np.array([0.0, 0.0, head[2] - neck_len * np.cos(np.deg2rad(180.0 - nsa_deg))])

    # trochlear groove: a tube following the trochlear block's sagittal (y = 0) profile, sunk
    # 5u mm below it (tube radius 9u)
    r_g, depth = 9.0 * u, 5.0 * u
    ang = np.deg2rad(np.linspace(-55.0, 62.0, 14))
    path = np.stack([2 * u + (24 * u + r_g - depth) * np.cos(ang), np.zeros_like(ang),
                     38 * u + (32 * u + r_g - depth) * np.sin(ang)], 1)

    def sdf(p):
        d = _sd_ellipsoid(p, (-10 * u, 19 * u, 25 * u), (27 * u, 13 * u, 25 * u))  # medial condyle
        d = _smin(d, _sd_ellipsoid(p, (-10 * u, -19 * u, 25 * u), (27 * u, 13 * u, 25 * u)), 3.0)  # lateral
        for sgn in (1.0, -1.0):  # epicondyles
            d = _smin(d, _sd_sphere(p, (-6 * u, sgn * (W / 2 - 8 * u), 30 * u), 8 * u), 5.0)
        d = _smin(d, _sd_ellipsoid(p, (2 * u, 0.0, 38 * u), (24 * u, 34 * u, 32 * u)), 4.0)  # trochlear block
        d = _smin(d, _sd_ellipsoid(p, (-4 * u, 0.0, 72 * u), (20 * u, 30 * u, 42 * u)), 8.0)  # metaphysis
        d = _smin(d, _sd_capsule(p, (0, 0, 60 * u), (0, 0, head[2] - 25.0), 13.5 * u), 10.0)  # shaft
        d = _smin(d, _sd_capsule(p, neck_base, head, 15.0 * u), 6.0)  # neck
        d = _smin(d, _sd_sphere(p, head, rh), 3.0)  # head
        d = _smin(d, _sd_ellipsoid(p, (-5 * u, -20 * u, head[2] - 18.0), (17 * u, 13 * u, 26 * u)), 8.0)  # greater trochanter
        groove = np.full(len(p), 1e6)
        near = (p[:, 0] > -5 * u) & (p[:, 2] < 85 * u) & (np.abs(p[:, 1]) < 2 * r_g)
        q = p[near]
        groove[near] = np.min([_sd_capsule(q, path[i], path[i + 1], r_g) for i in range(len(path) - 1)], 0)
        d = _ssub(d, groove, 2.0)  # trochlear groove
        d = _ssub(d, _sd_capsule(p, (-50 * u, 0, 5 * u), (-4 * u, 0, 8 * u), 9.0 * u), 2.0)  # intercondylar notch
        return d

    lo = (-40 * u, -W / 2 - 6, -2.0)
    hi = (max(32 * u, head[0] + rh), head[1] + rh + 2, L + 2.0)
    return _readonly(_mesh_sdf(sdf, lo, hi, grid_mm, "parametric_femur"))


@functools.lru_cache(maxsize=4)
def parametric_tibia(length_mm=360.0, plateau_width_mm=76.0, grid_mm=2.5):
    """A built-in right tibia (with tuberosity and medial malleolus): +z superior, +x anterior,
    +y medial; the ankle end near z = 0, the plateau top at z = length_mm. Name 'parametric_tibia'."""
    _check_grid(grid_mm)
    L, u = float(length_mm), plateau_width_mm / 76.0

    def sdf(p):
        d = _sd_ellipsoid(p, (-2 * u, 0, L - 20), (25 * u, 38 * u, 20))  # plateau / condyles
        d = _smin(d, _sd_ellipsoid(p, (20 * u, -5 * u, L - 42), (9 * u, 11 * u, 16)), 5.0)  # tuberosity
        d = _smin(d, _sd_capsule(p, (0, 0, 40), (0, 0, L - 30), 12.0 * u), 10.0)  # shaft
        d = _smin(d, _sd_ellipsoid(p, (0, 0, 25), (20 * u, 24 * u, 22)), 8.0)  # distal end
        d = _smin(d, _sd_ellipsoid(p, (0, 20 * u, 14), (8 * u, 7 * u, 15)), 3.0)  # medial malleolus
        return d

    return _readonly(_mesh_sdf(sdf, (-30 * u, -42 * u, -3.0), (32 * u, 42 * u, L + 2), grid_mm, "parametric_tibia"))


@functools.lru_cache(maxsize=4)
def parametric_fibula(length_mm=345.0, grid_mm=2.5):
    """A built-in right fibula: shaft, head and lateral malleolus, centred on z = 0. Name 'parametric_fibula'."""
    _check_grid(grid_mm)
    h = float(length_mm) / 2

    def sdf(p):
        d = _sd_capsule(p, (0, 0, -h + 25), (0, 0, h - 20), 7.0)
        d = _smin(d, _sd_ellipsoid(p, (-2, 0, h - 13), (12, 12, 13)), 6.0)  # head
        d = _smin(d, _sd_ellipsoid(p, (0, -2, -h + 18), (10, 8, 18)), 6.0)  # lateral malleolus
        return d

    return _readonly(_mesh_sdf(sdf, (-16, -16, -h - 2), (16, 16, h + 2), grid_mm, "parametric_fibula"))


@functools.lru_cache(maxsize=4)
def parametric_patella(width_mm=44.0, grid_mm=1.5):
    """A built-in right patella: a flattened ellipsoid with a posterior median ridge; +x anterior
    (the articular surface faces -x), centred at the origin. Name 'parametric_patella'."""
    _check_grid(grid_mm)
    u = width_mm / 44.0

    def sdf(p):
        d = _sd_ellipsoid(p, (1 * u, 0, 0), (10 * u, 22 * u, 22 * u))
        d = _smin(d, _sd_ellipsoid(p, (-4 * u, 0, 0), (8 * u, 7 * u, 17 * u)), 3.0)  # median ridge
        return d

    return _readonly(_mesh_sdf(sdf, (-14 * u, -24 * u, -24 * u), (13 * u, 24 * u, 24 * u), grid_mm, "parametric_patella"))


def _readonly(mesh):
    for a in (mesh.vertices, mesh.triangles):
        a.setflags(write=False)
    return mesh


# ---------------------------------------------------------------------------
# Landmarks of the other bones (right bones, file coordinates)
# ---------------------------------------------------------------------------

_SUBSET_MAX = 20000  # most vertices per bone used as query points in contact queries


def _weighted_centroid(points, weights):
    if weights.sum() <= 0:
        raise MeshError("no faces of the requested orientation found")
    return (points * weights[:, None]).sum(0) / weights.sum()


def _tibia_landmarks(mesh):
    """Plateau centre, ankle centre, long axis, anterior direction and tuberosity of a right tibia.

    plateau centre: area-weighted centroid of the superior-facing faces (normal within 37 deg
    of the long axis) in the proximal 20 mm; ankle centre: the same for inferior-facing faces
    in the distal 25 mm (plafond and malleolus tip); long axis: ankle -> plateau centre (two
    passes); ML axis: the medial and lateral extremes of the proximal 20 mm; anterior = axis x
    lateral; tuberosity: the most anterior point 20-55 mm below the top.
    """
    v = mesh.vertices
    n, area, cen = _face_normals_areas(mesh)
    up = np.array([0.0, 0, 1])
    for _ in range(2):
        h, hv = cen @ up, v @ up
        top, bot = hv.max(), hv.min()
        plateau = _weighted_centroid(cen, area * ((h > top - 20) & (n @ up > 0.8)))
        ankle = _weighted_centroid(cen, area * ((h < bot + 25) & (n @ up < -0.8)))
        up = unit(plateau - ankle)
    hv = v @ up
    top = hv.max()
    prox = np.flatnonzero(hv > top - 20)
    med_dir = orthogonalise(np.array([0.0, 1, 0]), up)
    ml = v[prox] @ med_dir
    med, lat = v[prox[np.argmax(ml)]], v[prox[np.argmin(ml)]]
    x = orthogonalise(lat - med, up)  # lateral = subject's right for a right tibia
    y = np.cross(up, x)  # anterior
    if y[0] < 0.7:
        raise MeshError("tibia does not look like a right tibia in the file axes (+z superior, +x anterior)")
    band = np.flatnonzero((hv < top - 20) & (hv > top - 55))
    tub = v[band[np.argmax(v[band] @ y)]]
    if (tub - plateau) @ y < 10.0:
        raise MeshError("tibial tuberosity not found anterior to the plateau")
    return {"plateau_centre": plateau, "ankle_centre": ankle, "R": np.stack([x, y, up], 1),
            "tuberosity": tub.copy(), "length_mm": float(np.ptp(hv))}


def _patella_landmarks(mesh):
    """Centroid, articular-surface centre (posterior-facing faces) and frame of a right patella.

    Frame columns (patella coords): subject's right (-y), anterior (+x), superior (+z).
    """
    n, area, cen = _face_normals_areas(mesh)
    post = np.array([-1.0, 0, 0])
    art = _weighted_centroid(cen, area * (n @ post > 0.5))
    R = np.array([[0.0, 1, 0], [-1, 0, 0], [0, 0, 1]])
    return {"centroid": _weighted_centroid(cen, area), "articular_centre": art, "R": R,
            "thickness_mm": float(np.ptp(mesh.vertices[:, 0]))}


class _Contact:
    """Bone-to-bone distances (mm; negative = interpenetration depth) with open3d ray scenes.

    Exact point-to-surface distances are computed only for the query vertices that can be the
    closest (a KD-tree on the other bone's vertices bounds them: the surface lies within the
    largest triangle circumradius of its vertices); interpenetration by occupancy tests.
    """

    def __init__(self, meshes, regions, strides):
        from scipy.spatial import cKDTree

        self.scenes, self.trees, self.rmax, self.queries = {}, {}, {}, {}
        for name, (bone, keep) in regions.items():
            m = meshes[bone]
            self.scenes[name] = _raycast_scene(m)
            pts = np.asarray(m.vertices)[keep]
            self.trees[name] = cKDTree(pts)
            self.queries[name] = np.ascontiguousarray(pts[::strides[name]])
            tri = np.asarray(m.vertices)[np.asarray(m.triangles)[keep[np.asarray(m.triangles)].all(1)]]
            a, b_, c = (np.linalg.norm(tri[:, i] - tri[:, j], axis=1) for i, j in ((1, 2), (0, 2), (0, 1)))
            area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
            # farthest a surface point can be from its nearest vertex: the circumradius of an
            # acute triangle, half the longest edge of an obtuse one
            e = np.sort(np.stack([a, b_, c], 1), 1)
            acute = e[:, 2] ** 2 < e[:, 0] ** 2 + e[:, 1] ** 2
            r = np.where(acute, a * b_ * c / np.maximum(4 * area, 1e-9), 0.5 * e[:, 2])
            self.rmax[name] = float(r.max()) if len(tri) else 50.0

    def _one_way(self, name, points):
        """Least distance from points (in bone `name` coords) to its surface; negative if inside."""
        import open3d as o3d

        pts = o3d.core.Tensor(points.astype(np.float32))
        inside = self.scenes[name].compute_occupancy(pts).numpy() > 0.5
        if inside.any():
            d = self.scenes[name].compute_distance(o3d.core.Tensor(points[inside].astype(np.float32))).numpy()
            return -float(d.max())
        tree = self.trees[name]
        # a bound on the least vertex distance from a sample, then a pruned query of all points
        bound = tree.query(points[:: max(1, len(points) // 256)])[0].min() + self.rmax[name]
        dvv, _ = tree.query(points, distance_upper_bound=bound + 1e-6)
        cand = points[dvv <= dvv.min() + self.rmax[name]]
        return float(self.scenes[name].compute_distance(o3d.core.Tensor(cand.astype(np.float32))).numpy().min())

    def distance(self, a, T_a, b, T_b):
        """Least signed distance between bone region a at pose T_a and b at pose T_b (femur coords)."""
        T_ab = inverse(T_a) @ T_b
        return min(self._one_way(a, transform_points(T_ab, self.queries[b])),
                   self._one_way(b, transform_points(inverse(T_ab), self.queries[a])))

    def distance_to(self, statics, b, T_b):
        return min(self.distance(a, T_a, b, T_b) for a, T_a in statics)

    def approach(self, statics, b, T_start, direction, target, tol=0.02):
        """Translate bone b from T_start along direction until its least distance to statics is target."""
        direction = unit(direction)
        t = 0.0
        for _ in range(300):
            T = translation(t * direction) @ T_start
            d = self.distance_to(statics, b, T)
            if 0.0 <= d - target < tol:
                return T
            if d < target:  # too close: back off past the target, then approach again
                t -= (target - d) + 2.0
            else:
                t += d - target
            if abs(t) > 1000.0:
                break
        raise MeshError(f"could not place the {b}: no contact found along {np.round(direction, 3)}")

    def clear(self, statics, b, T_start, direction, clearance):
        """Translate bone b along direction (t >= 0) until its least distance to statics is >= clearance."""
        direction = unit(direction)
        t = 0.0
        for _ in range(300):
            T = translation(t * direction) @ T_start
            d = self.distance_to(statics, b, T)
            if d >= clearance:
                return T
            t += clearance - d + 0.01
        raise MeshError(f"could not clear the {b} from the other bones")


# ---------------------------------------------------------------------------
# Femurs in any file frame: side, the twin's femur frame, provenance
# ---------------------------------------------------------------------------

_FILE_AXES = {"x": 0, "y": 1, "z": 2}


def parse_femur_axes(spec):
    """The ``anatomy.femur_axes`` override: (superior, anterior) unit vectors in file coords, or None.

    spec: "" (found from the shape, ``femur_axes_guess``) or "SUPERIOR,ANTERIOR" as signed file
    axes, e.g. "+z,+x" (FemurR.stl), "+z,-y" (BodyParts3D), "+y,+z" (a CT export with +y superior,
    +z anterior). The frame is then refined from the geometry as usual.
    """
    if not spec:
        return None
    parts = [q.strip().lower() for q in str(spec).split(",")]
    vecs = []
    for q in parts:
        if len(q) != 2 or q[0] not in "+-" or q[1] not in _FILE_AXES:
            break
        e = np.zeros(3)
        e[_FILE_AXES[q[1]]] = 1.0 if q[0] == "+" else -1.0
        vecs.append(e)
    if len(parts) != 2 or len(vecs) != 2 or abs(vecs[0] @ vecs[1]) > 0.5:
        raise AnatomyError(f"femur_axes must be '' (found from the shape) or 'SUPERIOR,ANTERIOR' as two different "
                           f"signed file axes, e.g. '+z,+x' or '+y,+z'; got {spec!r}")
    return vecs[0], vecs[1]


def femur_side(mesh, axes=None):
    """(side, FemurFrame): the side ('right' | 'left') whose anatomical frame the femur's shape fits.

    Exactly one side fits a femur (the head must lie medially and the condyles posteriorly);
    MeshError naming both reasons when neither does.
    """
    errors = {}
    for side in SIDES:
        try:
            return side, femur_anatomical_frame(mesh, side, axes)
        except MeshError as e:
            errors[side] = e
    raise MeshError(f"{mesh.source or mesh.name}: does not look like a femur of either side (right: {errors['right']}; "
                    f"left: {errors['left']}); if the shape is ambiguous, set anatomy.femur_axes (e.g. '+z,+x')")


@functools.lru_cache(maxsize=64)
def _file_sha256(path, size, mtime_ns):
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def file_sha256(path):
    """sha256 (hex) of a file's bytes (cached per path, size and modification time)."""
    st = os.stat(path)
    return _file_sha256(str(path), st.st_size, st.st_mtime_ns)


def mesh_sha256(mesh):
    """sha256 (hex) of a mesh's vertex (float64) and triangle (int32) arrays: the id of a mesh without a file."""
    import hashlib

    h = hashlib.sha256(np.ascontiguousarray(mesh.vertices, np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.triangles, np.int32).tobytes())
    return h.hexdigest()


def resolve_femur_path(femur, directory=None):
    """Absolute path of a femur mesh: as given (absolute or relative to the working directory), else
    relative to the anatomy folder. MeshError when neither exists."""
    p = Path(femur).expanduser()
    if not p.is_file() and not p.is_absolute():
        p = anatomy_dir(directory) / p
    if not p.is_file():
        raise MeshError(f"femur mesh not found: {femur} (neither as given nor in the anatomy folder {anatomy_dir(directory)})")
    return str(p.resolve())


def resolve_anatomy_config(anatomy_cfg):
    """Write the resolved anatomy folder (absolute; $MREG_ANATOMY_DIR or the default when "") and the
    resolved ``femur`` path into an ``anatomy`` config block, in place, so a run's config names what it used."""
    anatomy_cfg.dir = str(anatomy_dir(anatomy_cfg.dir or None).resolve())
    if anatomy_cfg.femur:
        anatomy_cfg.femur = resolve_femur_path(anatomy_cfg.femur, anatomy_cfg.dir)
    return anatomy_cfg


@functools.lru_cache(maxsize=4)
def _reference_frame(dir_key):
    """The anatomical frame of the anatomy folder's FemurR.stl: the twin's femur frame is that file's."""
    return femur_anatomical_frame(_readonly(load_bone("femur", dir_key)), "right")


@functools.lru_cache(maxsize=16)
def _twin_femur(path_key, dir_key, axes_spec):
    """(right femur Mesh in twin femur coords, file side, T_twin_file 4x4) of a femur file.

    The twin's femur coords are FemurR.stl's: a femur is moved rigidly so that its anatomical
    frame (from its geometry, ``axes_spec`` the override) coincides with FemurR.stl's; FemurR.stl
    itself is used as read (T = identity). A left femur is mirrored (y -> -y) first: T_twin_file
    then includes the reflection (det -1).
    """
    mesh = load_mesh(path_key, bone="femur")
    axes = parse_femur_axes(axes_spec)
    side, ff = femur_side(mesh, axes)
    M = np.eye(4)
    if side == "left":
        mesh, M = mirror_mesh(mesh), MIRROR_Y.copy()
        ff = femur_anatomical_frame(mesh, "right", None if axes is None else tuple(a * np.array([1.0, -1.0, 1.0]) for a in axes))
    if path_key == str((Path(dir_key) / BONE_FILES["femur"]).resolve()) and side == "right":
        return _readonly(mesh), side, np.eye(4)
    T = _reference_frame(dir_key).T_femur_anat @ inverse(ff.T_femur_anat)
    return _readonly(mesh.transformed(T)), side, T @ M


@dataclasses.dataclass(frozen=True, eq=False)
class FemurSource:
    """Where a knee's femur came from and what was done to it (provenance of every frame record).

    T_femur_file maps the file's coordinates (mm after unit detection) into the knee's femur
    coords: the rigid move into the twin's femur frame, with a reflection (det -1) when the bone
    was mirrored; for a deformed femur it holds for the undeformed bone.
    """

    name: str  # file stem, or "parametric_femur"
    path: str  # resolved absolute path, or "parametric"
    sha256: str  # of the file's bytes (parametric: mesh_sha256 of its arrays)
    file_side: str  # side of the bone in its file
    mirrored: bool  # the knee's femur is the file's mirror image (a femur of the other side)
    T_femur_file: np.ndarray  # (4, 4)
    shape: dict  # femur_shape.FemurShape parameters ({} = the bone as in its file)
    instance: str  # short id of the femur and its deformation, e.g. "FemurR-2f1c09ab" or "FemurR-2f1c09ab-s5d0e77c1"
    bone_scale: float  # the tibia, fibula and patella are scaled by this (femur epicondylar width / their own femur's)


@dataclasses.dataclass(frozen=True, eq=False)
class _RightKnee:
    meshes: dict
    femur_frame: FemurFrame
    tibia: dict
    patella: dict
    T_tibia_fibula: np.ndarray
    contact: _Contact
    parametric: bool
    file_side: str
    T_twin_file: np.ndarray
    sha256: str
    bone_scale: float


def _dir_key(directory):
    return str(anatomy_dir(directory).resolve())


@functools.lru_cache(maxsize=4)
def _companion_bones(dir_key, parametric):
    """The tibia, fibula and patella (read-only) and the epicondylar width of the femur they came with."""
    if parametric:
        bones = {"tibia": parametric_tibia(), "fibula": parametric_fibula(), "patella": parametric_patella()}
        return bones, femur_anatomical_frame(parametric_femur(), "right").epicondylar_width_mm
    bones = {b: _readonly(load_bone(b, dir_key)) for b in ("tibia", "fibula", "patella")}
    return bones, _reference_frame(dir_key).epicondylar_width_mm


def _scaled(mesh, k):
    return _readonly(dataclasses.replace(mesh, vertices=np.asarray(mesh.vertices) * k))


@functools.lru_cache(maxsize=16)
def _right_knee(dir_key, parametric, femur_key=None, shape=None):
    """The right knee's bones, landmarks and contact structures.

    femur_key: (resolved femur path, femur_axes spec), None = the folder's FemurR.stl (or the
    parametric femur); shape: a femur_shape.FemurShape (None = none).
    """
    from mreg.sim import femur_shape

    others, ref_width = _companion_bones(dir_key, parametric)
    if parametric:
        femur, file_side, T_twin_file = parametric_femur(), "right", np.eye(4)
        sha = mesh_sha256(femur)
    else:
        path_key, axes_spec = femur_key or (str((Path(dir_key) / BONE_FILES["femur"]).resolve()), "")
        femur, file_side, T_twin_file = _twin_femur(path_key, dir_key, axes_spec)
        sha = file_sha256(path_key)
    if shape is not None and not shape.is_identity():
        femur = _readonly(femur_shape.deform_femur(femur, femur_anatomical_frame(femur, "right"), shape))
    ff = femur_anatomical_frame(femur, "right")
    bone_scale = float(ff.epicondylar_width_mm / ref_width)
    if bone_scale != 1.0:
        others = {b: _scaled(m, bone_scale) for b, m in others.items()}
    meshes = {"femur": femur, **others}
    tib = _tibia_landmarks(meshes["tibia"])
    pat = _patella_landmarks(meshes["patella"])
    hf = (meshes["femur"].vertices - ff.distal_centre) @ ff.mechanical_axis
    ht = meshes["tibia"].vertices @ tib["R"][:, 2]
    regions = {"femur": ("femur", hf < hf.min() + 0.25 * ff.length_mm),
               "tibia": ("tibia", np.ones(len(ht), bool)),
               "tibia_proximal": ("tibia", ht > ht.max() - 90.0),
               "fibula": ("fibula", np.ones(len(meshes["fibula"].vertices), bool)),
               "patella": ("patella", np.ones(len(meshes["patella"].vertices), bool))}
    strides = {k: max(1, int(np.ceil(keep.sum() / _SUBSET_MAX))) for k, (_, keep) in regions.items()}
    contact = _Contact(meshes, regions, strides)
    # fibula in tibia coords: its head centre level with the lateral edge and the posterior third
    # of the tibia, apex FIBULA_HEAD_DROP_MM below the tibia's top; its distal end
    # FIBULA_MALLEOLUS_ML_MM lateral of and 5 mm behind the ankle centre; then moved medially onto
    # the tibia until the tibiofibular space is FIBULA_CLEARANCE_MM
    fv = meshes["fibula"].vertices
    head = fv[fv[:, 2] > fv[:, 2].max() - 20].mean(0)
    foot = fv[fv[:, 2] < fv[:, 2].min() + 20].mean(0)
    x_t, y_t, z_t = tib["R"].T
    tv = meshes["tibia"].vertices
    top = (tv @ z_t).max()
    apex = fv[:, 2].max() - head[2]
    level = top - FIBULA_HEAD_DROP_MM - apex
    slab = tv[np.abs(tv @ z_t - level) < 6.0]
    ap = slab @ y_t
    head_t = level * z_t + (slab @ x_t).max() * x_t + (ap.min() + 0.3 * np.ptp(ap)) * y_t
    ank = tib["ankle_centre"]
    foot_t = ((ank @ x_t) + FIBULA_MALLEOLUS_ML_MM) * x_t + ((ank @ y_t) - 5.0) * y_t
    L_f = np.linalg.norm(head - foot)
    dxy = head_t - (head_t @ z_t) * z_t - foot_t
    axis_t = unit(dxy + np.sqrt(max(L_f**2 - dxy @ dxy, 1.0)) * z_t)
    R_tf = minimal_rotation(head - foot, axis_t)
    T_start = from_rt(R_tf, head_t + 30.0 * x_t - R_tf @ head)
    T_tf = contact.approach([("tibia", np.eye(4))], "fibula", T_start, -x_t, FIBULA_CLEARANCE_MM)
    return _RightKnee(meshes=meshes, femur_frame=ff, tibia=tib, patella=pat, T_tibia_fibula=T_tf,
                      contact=contact, parametric=parametric, file_side=file_side, T_twin_file=T_twin_file,
                      sha256=sha, bone_scale=bone_scale)


PATELLA_HEIGHT_MM = 20.0  # patellar articular centre above the distal centre in extension


@functools.lru_cache(maxsize=1024)
def _right_knee_poses(dir_key, parametric, femur_key, shape, flexion_deg, patella, gap):
    k = _right_knee(dir_key, parametric, femur_key, shape)
    ff, tib, pat, c = k.femur_frame, k.tibia, k.patella, k.contact
    R_F, d = ff.T_femur_anat[:3, :3], ff.distal_centre
    axis = ff.flexion_axis
    theta = np.deg2rad(flexion_deg)
    flex = rotation_about_line(d, axis, theta)
    # tibia: long axis along the mechanical axis, anterior to anterior, plateau centre on the
    # mechanical axis 60 mm below the distal centre; flexed about the flexion axis, then moved
    # along its own long axis until the bone-to-bone gap is `gap`
    R_ft = R_F @ tib["R"].T
    T0 = from_rt(R_ft, d - 60.0 * ff.mechanical_axis - R_ft @ tib["plateau_centre"])
    femur = [("femur", np.eye(4))]
    T_tibia = c.approach(femur, "tibia_proximal", flex @ T0, flex[:3, :3] @ ff.mechanical_axis, gap)
    T_fibula = T_tibia @ k.T_tibia_fibula
    # patella: native pose tracks the trochlea, flexing PATELLA_FLEXION_RATIO as much as the knee
    pflex = rotation_about_line(d, axis, PATELLA_FLEXION_RATIO * theta)
    R_fp = pflex[:3, :3] @ R_F @ pat["R"].T
    lateral_f = ff.T_femur_anat[:3, 0]  # subject's right = lateral for a right femur
    ml = (ff.landmarks["trochlea"] - d) @ lateral_f
    q = transform_points(pflex, d + ml * lateral_f + PATELLA_HEIGHT_MM * ff.mechanical_axis)
    ant = R_fp[:, 0]  # patella +x (anterior) in femur coords
    T_start = from_rt(R_fp, q + 60.0 * ant - R_fp @ pat["articular_centre"])
    statics = femur + [("tibia_proximal", T_tibia)]
    T_pat = c.approach(statics, "patella", T_start, -ant, gap)
    if patella == "retracted":
        T_pat = c.clear(statics, "patella", translation(PATELLA_RETRACTION_MM * lateral_f) @ T_pat, ant,
                        PATELLA_CLEARANCE_MM)
    elif patella == "everted":
        cen = transform_points(T_pat, pat["centroid"])
        sup = T_pat[:3, :3] @ np.array([0.0, 0, 1])
        ev = rotation_about_line(cen, sup, -np.deg2rad(PATELLA_EVERSION_DEG))  # medial border -> anterior
        # beside the lateral condyle: centroid level with the lateral epicondyle (ML) and the
        # trochlea (AP, flexed with the patella), then moved laterally until clear
        anterior_f = pflex[:3, :3] @ ff.anterior_axis
        shift = (((ff.landmarks["lateral_epicondyle"] - cen) @ lateral_f) * lateral_f
                 + ((transform_points(pflex, ff.landmarks["trochlea"]) - cen) @ anterior_f) * anterior_f)
        T_pat = c.clear(statics, "patella", translation(shift) @ ev @ T_pat, lateral_f, PATELLA_CLEARANCE_MM)
    poses = {"femur": np.eye(4), "tibia": T_tibia, "fibula": T_fibula, "patella": T_pat}
    lm = dict(ff.landmarks)
    lm["tibia_plateau_centre"] = transform_points(T_tibia, tib["plateau_centre"])
    lm["ankle_centre"] = transform_points(T_tibia, tib["ankle_centre"])
    lm["tibial_tuberosity"] = transform_points(T_tibia, tib["tuberosity"])
    lm["patella_centre"] = transform_points(T_pat, pat["centroid"])
    return poses, lm


@functools.lru_cache(maxsize=16)
def _left_meshes(dir_key, parametric, femur_key=None, shape=None):
    k = _right_knee(dir_key, parametric, femur_key, shape)
    meshes = {b: _readonly(mirror_mesh(m)) for b, m in k.meshes.items()}
    return meshes, femur_anatomical_frame(meshes["femur"], "left")


KNEE_BONES = ("femur", "tibia", "fibula", "patella")
KNEE_LANDMARKS = FEMUR_LANDMARKS + ("tibia_plateau_centre", "ankle_centre", "tibial_tuberosity", "patella_centre")


@dataclasses.dataclass(frozen=True, eq=False)
class Knee:
    """An assembled knee in femur coordinates (mm).

    meshes: bone -> Mesh in its own file coords (mirrored for a left knee); T_femur_bone: bone
    -> 4x4 pose in femur coords (femur = identity); landmarks in femur coords (KNEE_LANDMARKS);
    parametric: True when the built-in parametric bones were used. The hip is a ball joint at
    ``femur_frame.head_centre``; the knee flexes about ``femur_frame.flexion_axis`` through
    ``femur_frame.distal_centre``. femur_source: where the femur came from (FemurSource).
    """

    side: str
    flexion_deg: float
    patella: str
    joint_gap_mm: float
    meshes: dict
    T_femur_bone: dict
    femur_frame: FemurFrame
    landmarks: dict
    parametric: bool
    femur_source: FemurSource = None

    def bone_in_femur(self, bone):
        """The bone's Mesh with vertices in femur coords."""
        if bone not in self.meshes:
            raise MeshError(f"unknown bone {bone!r}; the knee has {sorted(self.meshes)}")
        return self.meshes[bone].transformed(self.T_femur_bone[bone])


def _bones_present(directory):
    d = anatomy_dir(directory)
    return all((d / BONE_FILES[b]).is_file() for b in KNEE_BONES)


def assemble_knee(flexion_deg=30.0, side="right", patella="everted", joint_gap_mm=DEFAULT_JOINT_GAP_MM,
                  directory=None, parametric=False, allow_parametric=False, femur=None, femur_axes="", shape=None,
                  allow_mirror=True):
    """Femur, tibia, fibula and patella placed relative to the femur. Returns a Knee.

    flexion_deg: knee flexion in [0, 120] (the ankle moves posteriorly); side: 'right' or 'left'
    (a left knee is the mirror image of the right one); patella: 'native' (on the trochlea,
    joint_gap_mm from it), 'retracted' (displaced PATELLA_RETRACTION_MM laterally) or 'everted'
    (turned PATELLA_EVERSION_DEG about its long axis, medial border forward, lying lateral to the
    lateral condyle); joint_gap_mm: least bone-to-bone distance femur-tibia (cartilage space);
    directory: the anatomy folder (see anatomy_dir); parametric: use the built-in bones;
    allow_parametric: fall back to them when the folder lacks the meshes.

    femur: a femur mesh file (STL/PLY/OBJ, m or mm, any file frame; relative paths also tried in
    the folder), None or "" = the folder's FemurR.stl; it is moved into the twin's femur frame
    (``_twin_femur``; ``femur_axes`` = ``parse_femur_axes`` override). A femur of the other side
    than ``side`` is mirrored when ``allow_mirror``, else refused (MeshError). shape: a
    femur_shape.FemurShape deforming the femur (None = none). The tibia, fibula and patella are
    scaled by the femur's epicondylar width over that of the femur they came with. Results are cached.
    """
    _side_sign(side)
    try:
        flexion = float(flexion_deg)
    except (TypeError, ValueError):
        raise AnatomyError(f"flexion_deg must be a number, got {flexion_deg!r}") from None
    lo, hi = FLEXION_RANGE_DEG
    if not lo <= flexion <= hi:
        raise AnatomyError(f"flexion_deg must be within {lo:g}-{hi:g} deg, got {flexion_deg}")
    if patella not in PATELLA_MODES:
        raise AnatomyError(f"patella must be one of {PATELLA_MODES}, got {patella!r}")
    gap = float(joint_gap_mm)
    if not JOINT_GAP_RANGE_MM[0] <= gap <= JOINT_GAP_RANGE_MM[1]:
        raise AnatomyError(f"joint_gap_mm must be within {JOINT_GAP_RANGE_MM[0]:g}-{JOINT_GAP_RANGE_MM[1]:g} mm, got {joint_gap_mm}")
    if parametric and femur:
        raise AnatomyError("parametric=True uses the built-in femur: leave femur empty (or set parametric=False)")
    parse_femur_axes(femur_axes)
    if not parametric and not _bones_present(directory):
        if not allow_parametric or femur:
            missing = [BONE_FILES[b] for b in KNEE_BONES if not (anatomy_dir(directory) / BONE_FILES[b]).is_file()]
            raise MeshError(f"anatomy folder {anatomy_dir(directory)} lacks {missing}: set MREG_ANATOMY_DIR, "
                            f"pass directory= (config anatomy.dir), or use parametric=True / allow_parametric=True")
        parametric = True
    parametric = bool(parametric)
    key = "" if parametric else _dir_key(directory)
    femur_key = None
    if not parametric:
        path = resolve_femur_path(femur, directory) if femur else str((Path(key) / BONE_FILES["femur"]).resolve())
        femur_key = (path, str(femur_axes or ""))
    k = _right_knee(key, parametric, femur_key, shape)
    mirrored = k.file_side != side
    if mirrored and not allow_mirror:
        raise MeshError(f"{femur_key[0] if femur_key else 'the femur'} is a {k.file_side} femur but the knee is {side!r}: "
                        f"set knee.side={k.file_side!r} (or pass a {side} femur)")
    poses, lm = _right_knee_poses(key, parametric, femur_key, shape, round(flexion, 6), patella, round(gap, 6))
    if side == "right":
        meshes, frame = dict(k.meshes), k.femur_frame
        T = {b: p.copy() for b, p in poses.items()}
        lm = {n: p.copy() for n, p in lm.items()}
        T_femur_file = k.T_twin_file.copy()
    else:
        meshes, frame = _left_meshes(key, parametric, femur_key, shape)
        meshes = dict(meshes)
        T = {b: MIRROR_Y @ p @ MIRROR_Y for b, p in poses.items()}
        lm = {n: p * np.array([1.0, -1.0, 1.0]) for n, p in lm.items()}
        lm.update({n: frame.landmarks[n].copy() for n in FEMUR_LANDMARKS})
        T_femur_file = MIRROR_Y @ k.T_twin_file
    name = "parametric_femur" if parametric else Path(femur_key[0]).stem
    shape_params = {} if shape is None or shape.is_identity() else shape.as_dict()
    instance = f"{name}-{k.sha256[:8]}" + (f"-s{shape.short_id()}" if shape_params else "") + ("-mirrored" if mirrored else "")
    source = FemurSource(name=name, path="parametric" if parametric else femur_key[0], sha256=k.sha256,
                         file_side=k.file_side, mirrored=mirrored, T_femur_file=T_femur_file, shape=shape_params,
                         instance=instance, bone_scale=k.bone_scale)
    return Knee(side=side, flexion_deg=flexion, patella=patella, joint_gap_mm=gap, meshes=meshes,
                T_femur_bone=T, femur_frame=frame, landmarks=lm, parametric=parametric, femur_source=source)

"""The bench's bones: the default meshes, their landmarks, femurs in any file frame, knee assembly.

Meshes are plain ``mreg.io.mesh.Mesh`` values (vertices in mm, triangles); the femur's frame is
``mreg.sim.femur_frame``, the parametric stand-ins ``mreg.sim.parametric``. The default meshes are the Visible Human Female bones in
``../shared/data/anatomy`` (zlib licence, see that folder's SOURCE.md); they are
read from there, never copied into the repository.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from pathlib import Path

import numpy as np

from mreg.geometry.normals import triangle_areas, triangle_normals
from mreg.geometry.se3_np import (from_rt, inverse, minimal_rotation, orthogonalise, rotation_about_line,
                                  transform_points, translation, unit)
from mreg.io.mesh import MeshError, load_mesh, raycasting_scene, read_only
from mreg.sim.femur_frame import FEMUR_LANDMARKS, SIDES, AnatomyError, FemurFrame, femur_anatomical_frame, side_sign
from mreg.sim.femur_shape import deform_femur, session_femur
from mreg.sim.parametric import parametric_femur, parametric_fibula, parametric_patella, parametric_tibia

# The repository's sibling ``shared/data/anatomy``; override with MREG_ANATOMY_DIR
# or the ``anatomy.dir`` config key.
DEFAULT_ANATOMY_DIR = Path(__file__).resolve().parents[3] / "shared" / "data" / "anatomy"

BONE_FILES = {"femur": "FemurR.stl", "tibia": "TibiaR.stl", "patella": "PatellaR.stl", "fibula": "FibulaR.stl"}


def anatomy_dir(path=None):
    """Resolve the anatomy folder: explicit path, else $MREG_ANATOMY_DIR, else ../shared/data/anatomy."""
    return Path(path or os.environ.get("MREG_ANATOMY_DIR") or DEFAULT_ANATOMY_DIR)


def load_bone(bone, directory=None):
    """Load one of the default bones ('femur', 'tibia', 'patella', 'fibula') from the anatomy folder."""
    if bone not in BONE_FILES:
        raise MeshError(f"unknown bone {bone!r}; known: {sorted(BONE_FILES)}")
    return load_mesh(anatomy_dir(directory) / BONE_FILES[bone], bone=bone)


# ---------------------------------------------------------------------------
# Sides, flexion and the knee's constants
# ---------------------------------------------------------------------------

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


def _face_normals_areas(mesh):
    v, f = mesh.vertices, mesh.triangles
    return triangle_normals(v, f), triangle_areas(v, f), v[f].mean(1)


def mesh_volume_mm3(mesh):
    """Signed volume of a closed mesh in mm^3 (positive when the winding is outward)."""
    v = mesh.vertices[mesh.triangles]
    return float(np.sum(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2]))) / 6.0)


def mirror_mesh(mesh):
    """Mirror a bone across the file frame's sagittal plane (y -> -y): a right bone becomes a left one.

    The triangle winding is flipped so normals stay outward (the volume stays positive).
    The name is kept (it names the bone); ``source`` is marked as mirrored.
    """
    v = np.asarray(mesh.vertices, dtype=np.float64) * np.array([1.0, -1.0, 1.0])
    f = np.ascontiguousarray(np.asarray(mesh.triangles)[:, [0, 2, 1]])
    return dataclasses.replace(mesh, vertices=v, triangles=f, source=f"{mesh.source} [mirrored y->-y]")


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
            self.scenes[name] = raycasting_scene([m])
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
    return femur_anatomical_frame(read_only(load_bone("femur", dir_key)), "right")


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
        return read_only(mesh), side, np.eye(4)
    T = _reference_frame(dir_key).T_femur_anat @ inverse(ff.T_femur_anat)
    return read_only(mesh.transformed(T)), side, T @ M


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
    bones = {b: read_only(load_bone(b, dir_key)) for b in ("tibia", "fibula", "patella")}
    return bones, _reference_frame(dir_key).epicondylar_width_mm


def _scaled(mesh, k):
    return read_only(dataclasses.replace(mesh, vertices=np.asarray(mesh.vertices) * k))


@functools.lru_cache(maxsize=16)
def _right_knee(dir_key, parametric, femur_key=None, shape=None):
    """The right knee's bones, landmarks and contact structures.

    femur_key: (resolved femur path, femur_axes spec), None = the folder's FemurR.stl (or the
    parametric femur); shape: a femur_shape.FemurShape (None = none).
    """
    others, ref_width = _companion_bones(dir_key, parametric)
    if parametric:
        femur, file_side, T_twin_file = parametric_femur(), "right", np.eye(4)
        sha = mesh_sha256(femur)
    else:
        path_key, axes_spec = femur_key or (str((Path(dir_key) / BONE_FILES["femur"]).resolve()), "")
        femur, file_side, T_twin_file = _twin_femur(path_key, dir_key, axes_spec)
        sha = file_sha256(path_key)
    if shape is not None and not shape.is_identity():
        femur = read_only(deform_femur(femur, femur_anatomical_frame(femur, "right"), shape))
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
    meshes = {b: read_only(mirror_mesh(m)) for b, m in k.meshes.items()}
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
    side_sign(side)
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


def session_knee(cfg, session, *, flexion_deg=None, seed=None):
    """The assembled knee (Knee) of a capture session of a simulate/dataset config: its femur
    from ``femur_shape.session_femur``, the ``knee`` block's side, flexion (unless given) and patella.
    ``anatomy.femur_axes`` applies to ``anatomy.femur``; population femurs are read by their shape."""
    seed = int(cfg.seed if seed is None else seed)
    femur, shape = session_femur(cfg.anatomy, seed, session)
    return assemble_knee(
        flexion_deg=float(cfg.knee.flexion_deg if flexion_deg is None else flexion_deg),
        side=cfg.knee.side, patella=cfg.knee.patella, directory=cfg.anatomy.dir or None,
        parametric=bool(cfg.anatomy.parametric), femur=femur,
        femur_axes=cfg.anatomy.femur_axes if cfg.anatomy.femur else "", shape=shape,
        allow_mirror=not cfg.anatomy.femur)

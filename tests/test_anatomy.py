"""Bone meshes: loading and unit detection, the femur's anatomical frame, mirroring, knee assembly,
parametric bones. The shared Visible Human Female bones are used when present."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial import cKDTree

from mreg.geometry import se3_np
from mreg.sim import anatomy
from mreg.io.mesh import Mesh, MeshError, load_mesh, raycasting_scene, to_open3d
from mreg.sim.anatomy import assemble_knee, load_bone, mesh_volume_mm3, mirror_mesh
from mreg.sim.femur_frame import FEMUR_LANDMARKS, AnatomyError, femur_anatomical_frame, femur_axes_guess
from mreg.sim.parametric import marching_tetrahedra, parametric_femur

HAVE_BONES = anatomy._bones_present(None)
needs_bones = pytest.mark.skipif(not HAVE_BONES, reason="shared anatomy meshes not found")
M3 = np.diag([1.0, -1.0, 1.0])


def _closed_manifold(mesh):
    """Every edge in exactly two triangles, traversed once each way; Euler characteristic 2."""
    f = np.asarray(mesh.triangles)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    directed_unique = len(np.unique(e, axis=0)) == len(e)
    und, counts = np.unique(np.sort(e, 1), axis=0, return_counts=True)
    euler = len(mesh.vertices) - len(und) + len(f)
    return directed_unique and bool(np.all(counts == 2)) and euler == 2


def _vertex_gap(knee, a, b):
    va = knee.bone_in_femur(a).vertices
    vb = knee.bone_in_femur(b).vertices
    return float(cKDTree(va).query(vb)[0].min())


def _inside_count(knee, a, b):
    """Vertices of b inside a (Open3D occupancy)."""
    import open3d as o3d

    scene = raycasting_scene([knee.bone_in_femur(a)])
    q = o3d.core.Tensor(knee.bone_in_femur(b).vertices.astype(np.float32))
    return int(scene.compute_occupancy(q, nsamples=3).numpy().sum())


@pytest.fixture(scope="module")
def femur():
    return load_bone("femur")


@pytest.fixture(scope="module")
def frame(femur):
    return femur_anatomical_frame(femur, "right")


# --- loading, units ------------------------------------------------------------

def test_missing_mesh_and_unknown_bone(tmp_path):
    with pytest.raises(MeshError, match="not found"):
        load_mesh(tmp_path / "nope.stl", bone="femur")
    with pytest.raises(MeshError, match="unknown bone"):
        load_bone("hipbone")
    with pytest.raises(MeshError, match="lacks"):
        assemble_knee(0.0, directory=tmp_path)


@needs_bones
def test_units_detected_or_refused(tmp_path, femur):
    import open3d as o3d

    def write(scale, name):
        m = to_open3d(dataclasses.replace(femur, vertices=femur.vertices / 1000.0 * scale))
        path = tmp_path / name
        assert o3d.io.write_triangle_mesh(str(path), m)
        return path

    mm = load_mesh(write(1000.0, "femur_mm.stl"), bone="femur")  # a file in mm is kept as mm
    assert mm.scale_to_mm == 1.0
    assert np.allclose(np.sort(mm.vertices, 0), np.sort(femur.vertices, 0), atol=1e-3)
    with pytest.raises(MeshError, match="plausible"):
        load_mesh(write(1e-3, "femur_km.stl"), bone="femur")  # 0.4 mm long: neither m nor mm
    with pytest.raises(MeshError, match="plausible"):
        load_mesh(write(1e6, "femur_um.stl"), bone="femur")  # 424 m long


# --- the femur's anatomical frame -----------------------------------------------------------

@needs_bones
def test_femur_frame_sizes_and_landmarks(femur, frame):
    assert 400.0 <= frame.length_mm <= 480.0
    assert 18.0 <= frame.head_radius_mm <= 28.0
    assert 70.0 <= frame.epicondylar_width_mm <= 90.0
    assert 50.0 <= frame.ap_depth_mm <= 80.0
    # head centre near the top: one radius below the proximal-most point, in the proximal 10 %
    h = femur.vertices @ frame.mechanical_axis
    h_head = frame.head_centre @ frame.mechanical_axis
    assert h.max() - h_head == pytest.approx(frame.head_radius_mm, abs=4.0)
    assert h_head > h.max() - 0.1 * frame.length_mm
    # the head vertices lie on the fitted sphere
    d = np.linalg.norm(femur.vertices - frame.head_centre, axis=1)
    shell = np.abs(d - frame.head_radius_mm) < 3.0
    assert shell.sum() > 50 and np.sqrt(np.mean((d[shell] - frame.head_radius_mm) ** 2)) < 1.5
    # frame: orthonormal, right-handed, origin at the distal centre, axes as documented
    T = frame.T_femur_anat
    R = T[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(T[:3, 3], frame.distal_centre)
    assert np.allclose(R[:, 2], frame.mechanical_axis)
    assert np.allclose(frame.mechanical_axis, se3_np.unit(frame.head_centre - frame.distal_centre))
    assert R[1, 0] < -0.95  # x: subject's right = lateral = -y of a right femur file
    assert R[0, 1] > 0.95 and R[2, 2] > 0.95  # y anterior (+x file), z superior (+z file)
    lm = {k: (v - frame.distal_centre) @ R for k, v in frame.landmarks.items()}  # in anat coords
    assert set(lm) == set(FEMUR_LANDMARKS)
    assert np.allclose(lm["distal_centre"], 0.0)
    assert lm["lateral_epicondyle"][0] > 30 and lm["medial_epicondyle"][0] < -30
    assert np.allclose(frame.landmarks["distal_centre"],
                       0.5 * (frame.landmarks["medial_epicondyle"] + frame.landmarks["lateral_epicondyle"]))
    assert lm["trochlea"][1] > 10 and abs(lm["trochlea"][0]) < 20  # anterior, near the midline
    for k in ("posterior_medial_condyle", "posterior_lateral_condyle"):
        assert lm[k][1] < -20  # posterior
    assert lm["posterior_lateral_condyle"][0] > lm["posterior_medial_condyle"][0]
    assert lm["hip_centre"][2] == pytest.approx(np.linalg.norm(frame.head_centre - frame.distal_centre))
    # the axes' directions: medial -> lateral
    assert frame.transepicondylar_axis @ R[:, 0] > 0.99
    assert frame.posterior_condylar_axis @ R[:, 0] > 0.9


@needs_bones
def test_mirrored_femur_gives_left_frame(femur, frame):
    left = mirror_mesh(femur)
    assert mesh_volume_mm3(left) == pytest.approx(mesh_volume_mm3(femur)) and mesh_volume_mm3(left) > 0
    assert _closed_manifold(left)
    lf = femur_anatomical_frame(left, "left")
    assert lf.side == "left"
    R_r, R_l = frame.T_femur_anat[:3, :3], lf.T_femur_anat[:3, :3]
    assert np.linalg.det(R_l) == pytest.approx(1.0)  # still right-handed
    # the same bone seen in a mirror: x (subject's right) is now medial, the other axes mirror
    assert np.allclose(R_l, M3 @ R_r @ np.diag([-1.0, 1.0, 1.0]), atol=1e-9)
    assert R_l[1, 0] < -0.95  # x still towards -y (the subject's right) ...
    assert lf.transepicondylar_axis[1] > 0.95 and frame.transepicondylar_axis[1] < -0.95  # ... lateral flips
    for k in FEMUR_LANDMARKS:
        assert np.allclose(lf.landmarks[k], M3 @ frame.landmarks[k], atol=1e-9), k
    assert lf.length_mm == pytest.approx(frame.length_mm)
    with pytest.raises(MeshError, match="right femur"):
        femur_anatomical_frame(left, "right")
    with pytest.raises(AnatomyError, match="side"):
        femur_anatomical_frame(femur, "up")


def _rigid(seed):
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = np.random.default_rng(seed).uniform(-500.0, 500.0, 3)
    return T


def _angle_deg(Ra, Rb):
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1.0) / 2.0, -1.0, 1.0))))


@needs_bones
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_frame_moves_with_the_mesh(femur, frame, seed):
    T = _rigid(seed)
    moved = femur_anatomical_frame(femur.transformed(T), "right")
    for k in FEMUR_LANDMARKS:
        assert np.linalg.norm(se3_np.transform_points(T, frame.landmarks[k]) - moved.landmarks[k]) < 0.01, k
    assert _angle_deg(T[:3, :3] @ frame.T_femur_anat[:3, :3], moved.T_femur_anat[:3, :3]) < 0.01
    assert moved.length_mm == pytest.approx(frame.length_mm) and moved.head_radius_mm == pytest.approx(frame.head_radius_mm)
    # the mirrored femur in another frame is still refused as a right one, accepted as a left one
    left = mirror_mesh(femur).transformed(T)
    with pytest.raises(MeshError, match="right femur"):
        femur_anatomical_frame(left, "right")
    assert femur_anatomical_frame(left, "left").side == "left"


def test_axes_guess_finds_the_long_axis_and_the_head(femur, frame):
    up, medial = femur_axes_guess(femur.vertices)
    assert up @ frame.mechanical_axis > 0.98  # the shaft (anatomical) axis runs some 5-10 deg off the mechanical axis
    assert medial @ -frame.transepicondylar_axis > 0.9  # the head sits medially (and a little anterior)


BP3D = anatomy.anatomy_dir() / "femurs" / "bp3d_taro_femur_r.stl"


@pytest.mark.skipif(not BP3D.is_file(), reason="BodyParts3D femur not found")
def test_bodyparts3d_femur_in_its_own_file_frame():
    # +z proximal, +x towards the subject's left (medial for this right femur), +y posterior
    m = load_mesh(BP3D, bone="femur")
    ff = femur_anatomical_frame(m, "right")
    R = ff.T_femur_anat[:3, :3]
    assert R[2, 2] > 0.95  # z: proximal = +z file
    assert R[0, 0] < -0.95  # x: subject's right = -x file
    assert R[1, 1] < -0.95  # y: anterior = -y file
    assert 400.0 <= ff.length_mm <= 480.0 and 18.0 <= ff.head_radius_mm <= 28.0
    assert 70.0 <= ff.epicondylar_width_mm <= 90.0 and 50.0 <= ff.ap_depth_mm <= 80.0
    lm = {k: (v - ff.distal_centre) @ R for k, v in ff.landmarks.items()}
    assert lm["lateral_epicondyle"][0] > 30 and lm["medial_epicondyle"][0] < -30
    assert lm["trochlea"][1] > 10 and abs(lm["trochlea"][0]) < 20
    for k in ("posterior_medial_condyle", "posterior_lateral_condyle"):
        assert lm[k][1] < -15
    with pytest.raises(MeshError, match="right femur"):
        femur_anatomical_frame(mirror_mesh(m), "right")


# --- knee assembly --------------------------------------------------------------------------

@needs_bones
@pytest.mark.slow
def test_knee_at_extension_gap_and_alignment():
    gap = 5.0
    k = assemble_knee(0.0, patella="native", joint_gap_mm=gap)
    ff = k.femur_frame
    assert not k.parametric and k.side == "right" and set(k.meshes) == set(anatomy.KNEE_BONES)
    assert np.allclose(k.T_femur_bone["femur"], np.eye(4))
    for b, T in k.T_femur_bone.items():
        assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0), b
    assert gap <= _vertex_gap(k, "femur", "tibia") <= gap + 2.5
    assert _inside_count(k, "femur", "tibia") == 0 and _inside_count(k, "tibia", "femur") == 0
    assert _inside_count(k, "tibia", "fibula") == 0 and _inside_count(k, "fibula", "tibia") == 0
    lm = k.landmarks
    up, ant, lat = ff.mechanical_axis, ff.anterior_axis, ff.T_femur_anat[:3, 0]
    d = ff.distal_centre
    assert (lm["tibia_plateau_centre"] - d) @ up < -gap
    tib_axis = se3_np.unit(lm["tibia_plateau_centre"] - lm["ankle_centre"])
    assert tib_axis @ up > np.cos(np.deg2rad(0.5))  # tibial long axis along the mechanical axis
    assert (lm["tibial_tuberosity"] - lm["tibia_plateau_centre"]) @ ant > 10.0  # tuberosity anterior
    assert 300.0 < (d - lm["ankle_centre"]) @ up < 420.0
    # fibula: lateral of the tibia, head below the plateau
    fib = k.bone_in_femur("fibula").vertices
    assert (fib.mean(0) - lm["tibia_plateau_centre"]) @ lat > 15.0
    assert (fib @ up).max() < (k.bone_in_femur("tibia").vertices @ up).max()


@needs_bones
@pytest.mark.slow
@pytest.mark.parametrize("flexion", [30.0, 90.0, 120.0])
def test_flexion_rotates_shank_posteriorly_about_flexion_axis(flexion):
    k0 = assemble_knee(0.0, patella="native")
    k = assemble_knee(flexion, patella="native")
    ff = k.femur_frame
    axis, d = ff.flexion_axis, ff.distal_centre
    R_rel = k.T_femur_bone["tibia"][:3, :3] @ k0.T_femur_bone["tibia"][:3, :3].T
    assert np.allclose(R_rel, se3_np.axis_angle(axis, np.deg2rad(flexion)), atol=1e-9)
    T_tibia_fibula = lambda kn: np.linalg.inv(kn.T_femur_bone["tibia"]) @ kn.T_femur_bone["fibula"]
    assert np.allclose(T_tibia_fibula(k), T_tibia_fibula(k0), atol=1e-9)  # the fibula moves with the tibia

    def in_plane(p):
        v = p - d
        return v - (v @ axis) * axis

    a0, a1 = in_plane(k0.landmarks["ankle_centre"]), in_plane(k.landmarks["ankle_centre"])
    angle = np.degrees(np.arctan2(np.cross(a0, a1) @ axis, a0 @ a1))
    assert angle == pytest.approx(flexion, abs=0.1)
    assert (k.landmarks["ankle_centre"] - d) @ ff.anterior_axis < -100.0  # the ankle goes posterior
    assert k.joint_gap_mm <= _vertex_gap(k, "femur", "tibia") <= k.joint_gap_mm + 2.5  # contact kept
    assert _inside_count(k, "femur", "tibia") == 0


@needs_bones
@pytest.mark.slow
def test_patella_modes():
    flexion, gap = 30.0, 5.0
    native = assemble_knee(flexion, patella="native", joint_gap_mm=gap)
    ff = native.femur_frame
    lat, ant = ff.T_femur_anat[:3, 0], ff.anterior_axis  # lateral for a right knee
    troch = ff.landmarks["trochlea"]
    art = lambda k: k.T_femur_bone["patella"][:3, :3] @ np.array([-1.0, 0, 0])  # articular normal
    c_nat = native.landmarks["patella_centre"]
    assert gap <= _vertex_gap(native, "femur", "patella") <= gap + 2.5
    assert _inside_count(native, "femur", "patella") == 0
    assert abs((c_nat - troch) @ lat) < 10.0  # over the groove
    pflex = se3_np.axis_angle(ff.flexion_axis, np.deg2rad(anatomy.PATELLA_FLEXION_RATIO * flexion))
    assert art(native) @ (pflex @ -ant) > np.cos(np.deg2rad(1.0))  # facing the trochlea
    assert (c_nat - ff.distal_centre) @ (pflex @ ant) > 35.0  # in front of the femur

    retracted = assemble_knee(flexion, patella="retracted", joint_gap_mm=gap)
    c_ret = retracted.landmarks["patella_centre"]
    assert (c_ret - c_nat) @ lat >= anatomy.PATELLA_RETRACTION_MM - 1e-6
    assert art(retracted) @ art(native) > 0.999
    assert _vertex_gap(retracted, "femur", "patella") >= anatomy.PATELLA_CLEARANCE_MM

    everted = assemble_knee(flexion, patella="everted", joint_gap_mm=gap)
    c_ev = everted.landmarks["patella_centre"]
    assert np.degrees(np.arccos(np.clip(art(everted) @ art(native), -1, 1))) == pytest.approx(90.0, abs=1.0)
    assert art(everted) @ -lat > np.cos(np.deg2rad(10.0))  # articular surface faces medially
    assert (c_ev - ff.landmarks["lateral_epicondyle"]) @ lat > 5.0  # beside the lateral condyle
    for b in ("femur", "tibia"):
        assert _vertex_gap(everted, b, "patella") >= anatomy.PATELLA_CLEARANCE_MM
    # the tibia does not depend on the patella mode
    for k in (retracted, everted):
        assert np.allclose(k.T_femur_bone["tibia"], native.T_femur_bone["tibia"])


@needs_bones
@pytest.mark.slow
def test_left_knee_is_the_mirror_image():
    r = assemble_knee(45.0, side="right", patella="everted")
    l = assemble_knee(45.0, side="left", patella="everted")
    M = anatomy.MIRROR_Y
    assert l.side == "left" and l.femur_frame.side == "left"
    for b in anatomy.KNEE_BONES:
        assert np.allclose(l.T_femur_bone[b], M @ r.T_femur_bone[b] @ M)
        assert np.linalg.det(l.T_femur_bone[b][:3, :3]) == pytest.approx(1.0)
        assert np.allclose(l.bone_in_femur(b).vertices, r.bone_in_femur(b).vertices * [1, -1, 1])
        assert mesh_volume_mm3(l.meshes[b]) > 0
    for n in anatomy.KNEE_LANDMARKS:
        assert np.allclose(l.landmarks[n], M3 @ r.landmarks[n], atol=1e-9), n
    # the lateral side is +y in a left knee's femur coords: the everted patella lies there
    assert l.landmarks["patella_centre"][1] > l.femur_frame.distal_centre[1] + 30


@needs_bones
def test_assemble_knee_bad_input_and_caching():
    for kw, match in [({"flexion_deg": -5.0}, "flexion"), ({"flexion_deg": 130.0}, "flexion"),
                      ({"flexion_deg": "lots"}, "flexion"), ({"side": "middle"}, "side"),
                      ({"patella": "flipped"}, "patella"), ({"joint_gap_mm": -1.0}, "joint_gap")]:
        with pytest.raises(AnatomyError, match=match):
            assemble_knee(**kw)
    k1 = assemble_knee(30.0, patella="native")
    k1.T_femur_bone["tibia"][:] = 0.0  # callers get copies: the cache is not touched
    k2 = assemble_knee(30.0, patella="native")
    assert np.allclose(k2.T_femur_bone["tibia"][3], [0, 0, 0, 1])
    assert k2.meshes["femur"] is k1.meshes["femur"]  # meshes are cached, read-only
    assert not k2.meshes["femur"].vertices.flags.writeable
    with pytest.raises(MeshError, match="unknown bone"):
        k2.bone_in_femur("hipbone")


# --- parametric bones -----------------------------------------------------------------------

@pytest.fixture(scope="module")
def pfemur():
    return parametric_femur(grid_mm=3.0)


def test_parametric_femur_is_watertight_with_valid_frame(pfemur):
    assert pfemur.source == "parametric" and "parametric" in pfemur.name
    assert _closed_manifold(pfemur)
    assert mesh_volume_mm3(pfemur) > 3e5
    m = to_open3d(pfemur)  # works on the cached, read-only arrays
    assert m.is_edge_manifold() and m.is_vertex_manifold() and m.is_orientable()
    ff = femur_anatomical_frame(pfemur, "right")
    assert ff.length_mm == pytest.approx(430.0, abs=10.0)
    assert ff.head_radius_mm == pytest.approx(23.0, abs=1.5)
    assert ff.epicondylar_width_mm == pytest.approx(80.0, abs=5.0)
    R = ff.T_femur_anat[:3, :3]
    assert np.linalg.det(R) == pytest.approx(1.0) and R[1, 0] < -0.95 and R[0, 1] > 0.95
    lm = {k: (v - ff.distal_centre) @ R for k, v in ff.landmarks.items()}
    assert lm["trochlea"][1] > 10 and abs(lm["trochlea"][0]) < 10
    assert lm["lateral_epicondyle"][0] > 30 and lm["posterior_medial_condyle"][1] < -20
    left = femur_anatomical_frame(mirror_mesh(pfemur), "left")
    assert np.allclose(left.head_centre, M3 @ ff.head_centre)


def test_parametric_bad_arguments():
    with pytest.raises(AnatomyError, match="length_mm"):
        parametric_femur(length_mm=40.0)
    with pytest.raises(AnatomyError, match="grid_mm"):
        parametric_femur(grid_mm=0.01)


def test_marching_tetrahedra_sphere():
    g = np.arange(-12.0, 12.01, 1.0)
    P = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1)
    v, f = marching_tetrahedra(np.linalg.norm(P, axis=-1) - 8.0, np.array([-12.0] * 3), 1.0)
    mesh = Mesh(vertices=v, triangles=f)
    assert _closed_manifold(mesh)
    assert np.allclose(np.linalg.norm(v, axis=1), 8.0, atol=0.2)
    assert mesh_volume_mm3(mesh) == pytest.approx(4 / 3 * np.pi * 8.0**3, rel=0.03)
    with pytest.raises(MeshError, match="boundary"):
        marching_tetrahedra(np.linalg.norm(P, axis=-1) - 20.0, np.array([-12.0] * 3), 1.0)


@pytest.mark.slow
def test_parametric_knee(tmp_path):
    k = assemble_knee(60.0, patella="native", directory=tmp_path, allow_parametric=True)
    assert k.parametric and "parametric" in k.meshes["femur"].name
    assert k.joint_gap_mm <= _vertex_gap(k, "femur", "tibia") <= k.joint_gap_mm + 2.5
    assert _inside_count(k, "femur", "tibia") == 0
    assert (k.landmarks["ankle_centre"] - k.femur_frame.distal_centre) @ k.femur_frame.anterior_axis < -100
    assert k.joint_gap_mm <= _vertex_gap(k, "femur", "patella") <= k.joint_gap_mm + 2.5
    k2 = assemble_knee(60.0, patella="native", parametric=True)
    assert np.allclose(k2.T_femur_bone["tibia"], k.T_femur_bone["tibia"])


# --- femurs in any file frame -----------------------------------------------------------------

def _random_move(rng):
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
    T[:3, 3] = rng.uniform(-400.0, 400.0, 3)
    return T


def _write_stl(mesh, path, T=np.eye(4), scale=1.0):
    import open3d as o3d

    m = to_open3d(mesh.transformed(T))
    m.vertices = o3d.utility.Vector3dVector(np.asarray(m.vertices) * scale)
    assert o3d.io.write_triangle_mesh(str(path), m)
    return path


def _landmark_spread(k1, k2):
    return max(np.linalg.norm(k1.landmarks[n] - k2.landmarks[n]) for n in anatomy.KNEE_LANDMARKS)


@needs_bones
@pytest.mark.slow
def test_femur_r_in_a_random_file_frame_assembles_the_same_knee(tmp_path):
    rng = np.random.default_rng(5)
    k0 = assemble_knee(30.0)
    T = _random_move(rng)
    path = _write_stl(load_bone("femur"), tmp_path / "moved_femur_m.stl", T, scale=1e-3)  # in metres
    k = assemble_knee(30.0, femur=str(path))
    src = k.femur_source
    assert src.file_side == "right" and not src.mirrored and src.path == str(path.resolve())
    assert _landmark_spread(k, k0) < 0.05  # mm
    # the knee's femur is the file's bone moved back into FemurR.stl's frame
    np.testing.assert_allclose(src.T_femur_file @ T, np.eye(4), atol=2e-5)
    np.testing.assert_allclose(k.meshes["femur"].vertices, k0.meshes["femur"].vertices, atol=0.01)
    assert src.bone_scale == pytest.approx(1.0, abs=1e-4)
    # a CT-like file frame (+y superior, +z anterior) with the override gives the same knee
    R = np.array([[0.0, 1, 0], [0, 0, 1], [1, 0, 0]])  # FemurR (+z sup, +x ant) -> +y sup, +z ant
    ct = _write_stl(load_bone("femur"), tmp_path / "ct.stl", se3_np.from_rt(R, [10.0, 20.0, 30.0]))
    k_ct = assemble_knee(30.0, femur=str(ct), femur_axes="+y,+z")
    assert _landmark_spread(k_ct, k0) < 0.05
    assert _landmark_spread(assemble_knee(30.0, femur=str(ct)), k0) < 0.05  # found without the override too
    for wrong in ("+y,-z", "+z,+y", "+x,+y"):  # overrides that contradict the bone
        with pytest.raises(MeshError):
            assemble_knee(30.0, femur=str(ct), femur_axes=wrong)
    with pytest.raises(AnatomyError, match="femur_axes"):
        assemble_knee(30.0, femur=str(ct), femur_axes="up,front")


@needs_bones
@pytest.mark.slow
def test_bodyparts3d_femur_assembles_in_the_twin_frame_from_any_file_frame(tmp_path):
    if not BP3D.is_file():
        pytest.skip("BodyParts3D femur not found")
    k = assemble_knee(30.0, femur=str(BP3D))
    ref = anatomy._reference_frame(anatomy._dir_key(None))
    # its anatomical frame is FemurR.stl's: the twin's femur coords
    np.testing.assert_allclose(k.femur_frame.T_femur_anat, ref.T_femur_anat, atol=1e-6)
    assert k.femur_source.name == "bp3d_taro_femur_r" and k.femur_source.bone_scale == pytest.approx(
        k.femur_frame.epicondylar_width_mm / ref.epicondylar_width_mm)
    assert k.joint_gap_mm <= _vertex_gap(k, "femur", "tibia") <= k.joint_gap_mm + 2.5
    assert _inside_count(k, "femur", "tibia") == 0 and _inside_count(k, "femur", "patella") == 0
    # the same bone under a random rigid move: the same knee
    moved = _write_stl(load_mesh(BP3D, bone="femur"), tmp_path / "bp3d_moved.stl", _random_move(np.random.default_rng(9)))
    k2 = assemble_knee(30.0, femur=str(moved))
    assert _landmark_spread(k, k2) < 0.05
    np.testing.assert_allclose(k2.meshes["femur"].vertices, k.meshes["femur"].vertices, atol=0.01)


@needs_bones
@pytest.mark.slow
def test_a_left_femur_is_refused_for_a_right_knee_and_used_for_a_left_one(tmp_path):
    rng = np.random.default_rng(2)
    T = _random_move(rng)
    left = mirror_mesh(load_bone("femur"))
    path = _write_stl(left, tmp_path / "left.stl", T)
    with pytest.raises(MeshError, match="left femur but the knee is 'right'"):
        assemble_knee(30.0, side="right", femur=str(path), allow_mirror=False)
    k = assemble_knee(30.0, side="left", femur=str(path), allow_mirror=False)
    src = k.femur_source
    assert src.file_side == "left" and not src.mirrored and np.linalg.det(src.T_femur_file[:3, :3]) == pytest.approx(1.0)
    file_v = load_mesh(path, bone="femur").vertices
    np.testing.assert_allclose(se3_np.transform_points(src.T_femur_file, file_v), k.meshes["femur"].vertices, atol=1e-6)
    k_left = assemble_knee(30.0, side="left")  # the mirrored FemurR.stl knee
    assert _landmark_spread(k, k_left) < 0.05
    # mirrored on request (a population femur of the other side)
    k_m = assemble_knee(30.0, side="right", femur=str(path))
    assert k_m.femur_source.mirrored and k_m.femur_source.instance.endswith("-mirrored")
    assert _landmark_spread(k_m, assemble_knee(30.0)) < 0.05


def test_resolved_anatomy_config_names_the_folder(monkeypatch, tmp_path):
    from mreg.sim.defaults import sim_config

    monkeypatch.setenv("MREG_ANATOMY_DIR", str(tmp_path))
    (tmp_path / "mine.stl").write_text("solid x\nendsolid x\n")
    a = sim_config().anatomy
    a.femur = "mine.stl"
    anatomy.resolve_anatomy_config(a)
    assert a.dir == str(tmp_path.resolve()) and a.femur == str((tmp_path / "mine.stl").resolve())
    a.femur = "missing.stl"
    with pytest.raises(MeshError, match="not found"):
        anatomy.resolve_anatomy_config(a)


def test_parametric_with_a_femur_is_refused():
    with pytest.raises(AnatomyError, match="parametric"):
        assemble_knee(30.0, parametric=True, femur="x.stl")

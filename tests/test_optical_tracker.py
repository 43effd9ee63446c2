"""Tests of the simulated optical tracker, hand-eye calibration, the eq. (1) chain and the probe."""

import numpy as np
import pytest

from mreg.geometry import se3_np
from mreg.geometry.normals import point_cloud_normals
from mreg.sim import optical_tracker
from mreg.sim.anatomy import load_bone


def random_pose(rng, trans_scale=200.0):
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, rng.standard_normal(3) * trans_scale
    return T


def pose_error(T_est, T_true):
    """(rotation deg, translation mm) of T_est @ inv(T_true)."""
    E = T_est @ se3_np.inverse(T_true)
    return float(se3_np.rotation_angle_deg(E[:3, :3])), float(np.linalg.norm(E[:3, 3]))


@pytest.fixture(scope="module")
def femur():
    V = load_bone("femur").vertices
    z = V[:, 2]
    head = V[z > z.max() - 40].mean(0)
    distal = V[z < z.min() + 30].mean(0)
    return V, head, distal


@pytest.fixture(scope="module")
def scene(femur):
    """A bench: supine knee at the origin (world z up = anterior, x = superior), the D415 450 mm above
    it, the tracker ~1.6 m away on the head side, looking at the knee."""
    V, head, distal = femur
    T_world_femur = np.eye(4)
    T_world_femur[:3, :3] = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])
    T_world_femur[:3, 3] = -T_world_femur[:3, :3] @ distal  # distal femur centre at the world origin
    T_world_tracker = se3_np.look_at([1000.0, -600.0, 1100.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0])
    from mreg.sim.motion import look_at

    T_world_cam = look_at([-60.0, 40.0, 450.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    T_camMarker_cam = optical_tracker.default_T_camMarker_cam()
    T_femurMarker_femur = optical_tracker.femur_marker_mount(V, head, distal)
    T_w_t_inv = se3_np.inverse(T_world_tracker)
    return {
        "T_world_femur": T_world_femur,
        "T_world_tracker": T_world_tracker,
        "T_world_cam": T_world_cam,
        "T_camMarker_cam": T_camMarker_cam,
        "T_femurMarker_femur": T_femurMarker_femur,
        "T_tracker_camMarker": T_w_t_inv @ T_world_cam @ se3_np.inverse(T_camMarker_cam),
        "T_tracker_femurMarker": T_w_t_inv @ T_world_femur @ se3_np.inverse(T_femurMarker_femur),
        "T_cam_femur": se3_np.inverse(T_world_cam) @ T_world_femur,
        "distal": distal,
    }


def test_kabsch_recovers_pose_exactly_without_noise():
    rng = np.random.default_rng(0)
    for _ in range(20):
        T = random_pose(rng)
        P = rng.standard_normal((5, 3)) * 40.0
        Q = P @ T[:3, :3].T + T[:3, 3]
        np.testing.assert_allclose(optical_tracker.kabsch(P, Q), T, atol=1e-9)
    # Planar fiducials (as on real markers) work too, and a mirror image never gives a reflection.
    m = optical_tracker.default_femur_marker()
    T = random_pose(rng)
    np.testing.assert_allclose(optical_tracker.kabsch(m.fiducials_mm, m.fiducials_mm @ T[:3, :3].T + T[:3, 3]), T, atol=1e-9)
    Q = P * np.array([1.0, 1.0, -1.0])
    assert np.linalg.det(optical_tracker.kabsch(P, Q)[:3, :3]) == pytest.approx(1.0)


def test_kabsch_and_marker_reject_bad_input():
    with pytest.raises(optical_tracker.TrackerError, match="collinear"):
        optical_tracker.kabsch(np.outer(np.arange(4.0), [1.0, 2.0, 3.0]), np.outer(np.arange(4.0), [1.0, 2.0, 3.0]))
    with pytest.raises(optical_tracker.TrackerError):
        optical_tracker.kabsch(np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(optical_tracker.TrackerError, match="4..6"):
        optical_tracker.Marker(np.zeros((3, 3)))
    with pytest.raises(optical_tracker.TrackerError, match="collinear"):
        optical_tracker.Marker(np.outer(np.arange(4.0) * 30, [1.0, 0.0, 0.0]))
    with pytest.raises(optical_tracker.TrackerError, match="apart"):
        optical_tracker.Marker(np.array([[0, 0, 0], [1.0, 0, 0], [0, 50.0, 0], [50.0, 50, 0]]))


def test_default_markers_are_distinct_and_plausible():
    cam, fem, probe = optical_tracker.default_camera_marker(), optical_tracker.default_femur_marker(), optical_tracker.default_probe_marker()
    for m in (cam, fem, probe):
        assert 4 <= m.n_fiducials <= 6
        np.testing.assert_allclose(m.fiducials_mm.mean(0), 0.0, atol=1e-12)  # origin at the centroid
        d = np.linalg.norm(m.fiducials_mm[:, None] - m.fiducials_mm[None], axis=-1)[np.triu_indices(4, 1)]
        assert 45.0 <= d.min() and d.max() <= 110.0
    # Distinct geometries: sorted inter-fiducial distances differ (the tracker tells them apart).
    dists = [np.sort(np.linalg.norm(m.fiducials_mm[:, None] - m.fiducials_mm[None], axis=-1)[np.triu_indices(4, 1)])
             for m in (cam, fem, probe)]
    assert np.abs(dists[0] - dists[1]).max() > 5 and np.abs(dists[1] - dists[2]).max() > 5
    assert probe.tip_mm is not None and cam.tip_mm is None


def test_measure_marker_without_noise_is_exact(scene):
    model = optical_tracker.TrackerModel(fiducial_rms_mm=0.0)
    T = scene["T_tracker_femurMarker"]
    np.testing.assert_allclose(optical_tracker.measure_marker(T, optical_tracker.default_femur_marker(), model, np.random.default_rng(0)), T, atol=1e-12)


@pytest.mark.parametrize("anisotropy", [1.0, 3.0])
def test_marker_pose_noise_is_0p1mm_rms_at_origin(scene, anisotropy):
    rng = np.random.default_rng(1)
    marker = optical_tracker.default_femur_marker()
    model = optical_tracker.TrackerModel.for_marker_rms(0.1, marker.n_fiducials, depth_anisotropy=anisotropy)
    T = scene["T_tracker_femurMarker"]
    Tm = optical_tracker.measure_markers(np.broadcast_to(T, (3000, 4, 4)), marker, model, rng)
    err = Tm[:, :3, 3] - T[:3, 3]
    rms = np.sqrt(np.mean(np.sum(err**2, 1)))
    assert rms == pytest.approx(0.1, rel=0.06)
    assert np.abs(err.mean(0)).max() < 0.01  # unbiased
    # Errors along the tracker's line of sight are anisotropy times those across it.
    los = T[:3, 3] / np.linalg.norm(T[:3, 3])
    along = err @ los
    across = np.linalg.norm(err - along[:, None] * los, axis=1) / np.sqrt(2)
    assert np.std(along) / np.sqrt(np.mean(across**2)) == pytest.approx(anisotropy, rel=0.1)
    rot = se3_np.rotation_angle_deg(np.einsum("ij,njk->nik", T[:3, :3].T, Tm[:, :3, :3]))
    assert 0.01 < np.sqrt(np.mean(rot**2)) < 0.5  # a few 0.1 mm over ~50 mm lever: ~0.1 deg


def test_working_volume_flag(scene):
    marker = optical_tracker.default_femur_marker()
    model = optical_tracker.TrackerModel()
    T = scene["T_tracker_femurMarker"]
    assert optical_tracker.marker_visible(T, marker, model)
    assert optical_tracker.marker_visible(scene["T_tracker_camMarker"], optical_tracker.default_camera_marker(), model)
    _, vis = optical_tracker.measure_marker(T, marker, model, np.random.default_rng(0), return_visible=True)
    assert vis
    far = T.copy()
    far[:3, 3] = T[:3, 3] / np.linalg.norm(T[:3, 3]) * 3500.0
    assert not optical_tracker.marker_visible(far, marker, model)
    _, vis = optical_tracker.measure_marker(far, marker, model, np.random.default_rng(0), return_visible=True)
    assert not vis
    away = T.copy()
    away[:3, :3] = T[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # fiducials face away from the tracker
    assert not optical_tracker.marker_visible(away, marker, model)
    with pytest.raises(optical_tracker.TrackerError, match="working volume"):
        optical_tracker.measure_marker(far, marker, optical_tracker.TrackerModel(enforce_working_volume=True), np.random.default_rng(0))


def test_perturb_calibration_error_is_exactly_requested():
    rng = np.random.default_rng(2)
    T = optical_tracker.default_T_camMarker_cam()
    for rot, trans in [(0.0, 0.0), (1.5, 2.0), (5.0, 0.5), (0.3, 10.0)]:
        T_cal, E = optical_tracker.perturb_calibration(T, rot, trans, rng, return_error=True)
        D = se3_np.inverse(T) @ T_cal
        np.testing.assert_allclose(D, E, atol=1e-12)
        assert se3_np.rotation_angle_deg(D[:3, :3]) == pytest.approx(rot, abs=1e-9)
        assert np.linalg.norm(D[:3, 3]) == pytest.approx(trans, abs=1e-9)
        np.testing.assert_allclose(T_cal[:3, :3].T @ T_cal[:3, :3], np.eye(3), atol=1e-12)
    with pytest.raises(optical_tracker.TrackerError):
        optical_tracker.perturb_calibration(T, -1.0, 0.0, rng)


def test_camera_marker_mount_is_plausible():
    T_cam_camMarker = se3_np.inverse(optical_tracker.default_T_camMarker_cam())
    t = T_cam_camMarker[:3, 3]
    assert 50.0 < np.linalg.norm(t) < 150.0 and t[1] < 0  # above the camera body (y down)
    z = T_cam_camMarker[:3, 2]
    assert z @ np.array([0.0, -1.0, 0.0]) > 0.5 and z[2] < 0  # faces up and back, never into the scene
    np.testing.assert_allclose(np.linalg.det(T_cam_camMarker[:3, :3]), 1.0)


def test_femur_marker_mount_distal_lateral_with_standoff(femur, scene):
    V, head, distal = femur
    T_fm_f = scene["T_femurMarker_femur"]
    T_f_fm = se3_np.inverse(T_fm_f)
    origin = T_f_fm[:3, 3]
    gap = np.min(np.linalg.norm(V - origin, axis=1))
    assert 100.0 <= gap <= 150.0
    axis = (head - distal) / np.linalg.norm(head - distal)
    assert 80.0 < (origin - distal) @ axis < 160.0  # distal shaft, above the condyles
    assert origin[1] - distal[1] < -80.0  # lateral (-y for this right femur)
    assert T_f_fm[:3, 2] @ np.array([1.0, 0.0, 0.0]) > 0.8  # fiducials face anteriorly
    np.testing.assert_allclose(np.linalg.det(T_f_fm[:3, :3]), 1.0)


def test_chain_zero_noise_is_exact(scene):
    s = scene
    T = optical_tracker.T_cam_femur_from_tracker(s["T_tracker_camMarker"], s["T_tracker_femurMarker"], s["T_camMarker_cam"],
                                    s["T_femurMarker_femur"])
    np.testing.assert_allclose(T, s["T_cam_femur"], atol=1e-9)
    # Eq. (1) literally: P_c = T_cam_camMarker @ inv(T_tracker_camMarker) @ T_tracker_femurMarker @ P_f.
    P_f = np.random.default_rng(0).standard_normal((10, 3)) * 50
    P_c_eq1 = (se3_np.inverse(s["T_camMarker_cam"]) @ np.linalg.inv(s["T_tracker_camMarker"])
               @ s["T_tracker_femurMarker"] @ np.c_[P_f, np.ones(10)].T).T[:, :3]
    Tc = optical_tracker.T_cam_femurMarker_from_tracker(s["T_tracker_camMarker"], s["T_tracker_femurMarker"], s["T_camMarker_cam"])
    np.testing.assert_allclose(P_f @ Tc[:3, :3].T + Tc[:3, 3], P_c_eq1, atol=1e-9)
    # Broadcasting over stacks.
    Ts = optical_tracker.T_cam_femurMarker_from_tracker(np.stack([s["T_tracker_camMarker"]] * 3), s["T_tracker_femurMarker"],
                                           s["T_camMarker_cam"])
    assert Ts.shape == (3, 4, 4)
    with pytest.raises(optical_tracker.TrackerError, match="4x4"):
        optical_tracker.T_cam_femurMarker_from_tracker(np.eye(3), np.eye(4), np.eye(4))


def test_chain_with_tracker_noise(scene):
    s = scene
    n = 800
    d = s["distal"]
    p_true = s["T_cam_femur"][:3, :3] @ d + s["T_cam_femur"][:3, 3]

    def distal_rms(model, seed):
        rng = np.random.default_rng(seed)
        Tc = optical_tracker.measure_markers(np.broadcast_to(s["T_tracker_camMarker"], (n, 4, 4)), optical_tracker.default_camera_marker(), model, rng)
        Tf = optical_tracker.measure_markers(np.broadcast_to(s["T_tracker_femurMarker"], (n, 4, 4)), optical_tracker.default_femur_marker(), model, rng)
        T = optical_tracker.T_cam_femur_from_tracker(Tc, Tf, s["T_camMarker_cam"], s["T_femurMarker_femur"])
        p_est = T[:, :3, :3] @ d + T[:, :3, 3]
        rot = se3_np.rotation_angle_deg(np.einsum("ij,njk->nik", s["T_cam_femur"][:3, :3].T, T[:, :3, :3]))
        return np.sqrt(np.mean(np.sum((p_est - p_true) ** 2, 1))), np.sqrt(np.mean(rot**2))

    rms, rot = distal_rms(optical_tracker.TrackerModel(), 3)  # 0.1 mm RMS at the 4-fiducial marker origins
    # Two marker readings of 0.1 mm each at their origins, plus lever arms (~150-500 mm) times their
    # rotation noise: a few tenths of a mm to ~2 mm at the distal femur.
    assert 0.14 < rms < 3.0 and rot < 0.5
    # Small-noise regime: the error is linear in the fiducial noise.
    rms_half, _ = distal_rms(optical_tracker.TrackerModel(fiducial_rms_mm=0.1), 4)
    assert rms / rms_half == pytest.approx(2.0, rel=0.1)


def test_chain_propagates_calibration_error_exactly(scene):
    s = scene
    rng = np.random.default_rng(4)
    rot_deg, trans_mm = 2.0, 3.0
    T_cal = optical_tracker.perturb_calibration(s["T_camMarker_cam"], rot_deg, trans_mm, rng)
    T = optical_tracker.T_cam_femur_from_tracker(s["T_tracker_camMarker"], s["T_tracker_femurMarker"], T_cal, s["T_femurMarker_femur"])
    r, t = pose_error(T, s["T_cam_femur"])  # error in the camera frame: exactly inv(E)
    assert r == pytest.approx(rot_deg, abs=1e-9)
    assert t == pytest.approx(trans_mm, abs=1e-9)
    # Point errors are the calibration error E propagated: p_est = inv(E) @ p_true in the camera frame.
    _, E = optical_tracker.perturb_calibration(s["T_camMarker_cam"], rot_deg, trans_mm, np.random.default_rng(4), return_error=True)
    V = load_bone("femur").vertices[::50]
    p_true = V @ s["T_cam_femur"][:3, :3].T + s["T_cam_femur"][:3, 3]
    p_est = V @ T[:3, :3].T + T[:3, 3]
    Ei = se3_np.inverse(E)
    np.testing.assert_allclose(p_est, p_true @ Ei[:3, :3].T + Ei[:3, 3], atol=1e-9)
    e = np.linalg.norm(p_est - p_true, axis=1)
    chord = 2 * np.sin(np.radians(rot_deg) / 2) * np.linalg.norm(p_true, axis=1)
    assert np.all(e <= trans_mm + chord + 1e-9)
    assert e.mean() > 5.0  # at 0.4-0.6 m, 2 deg is ~15 mm: the reason the paper needed ICP to label


@pytest.fixture(scope="module")
def exposed(femur):
    """Points on the distal 60 mm of the femur's anterior/distal side (a stand-in exposure), with normals."""
    import open3d as o3d

    mesh = load_bone("femur")
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices), o3d.utility.Vector3iVector(mesh.triangles))
    m.compute_vertex_normals()
    o3d.utility.random.seed(0)
    pc = m.sample_points_uniformly(40000, use_triangle_normal=True)
    P, N = np.asarray(pc.points), np.asarray(pc.normals)
    zmin = mesh.vertices[:, 2].min()
    keep = (P[:, 2] < zmin + 60.0) & ((N[:, 0] > 0.2) | (N[:, 2] < -0.5))
    return mesh, P[keep], N[keep]


def _mesh_distance(mesh, points):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def test_digitise_points_on_surface_with_tip_noise(exposed, scene):
    mesh, P, N = exposed
    T_fm_f = scene["T_femurMarker_femur"]
    rng = np.random.default_rng(5)
    P_f, det = optical_tracker.digitise(P, N, 500, T_fm_f, rng=rng, tip_noise_mm=0.25, return_details=True)
    assert P_f.shape == (500, 3)
    res = P_f - det["true_points_femurMarker"]
    assert np.sqrt(np.mean(np.sum(res**2, 1))) == pytest.approx(0.25, rel=0.1)
    # In the femur-marker frame: mapping back to the femur frame puts them on the mesh, within tip noise.
    back = P_f @ se3_np.inverse(T_fm_f)[:3, :3].T + se3_np.inverse(T_fm_f)[:3, 3]
    dist = _mesh_distance(mesh, back)
    assert dist.max() < 4 * 0.25
    assert np.sqrt(np.mean(dist**2)) < 0.25
    np.testing.assert_allclose(det["true_points_femurMarker"], (P[det["indices"]] @ T_fm_f[:3, :3].T + T_fm_f[:3, 3]))
    # Well spread: distinct surface samples, coverage of the whole exposure, strokes are continuous paths.
    idx, stroke = det["indices"], det["stroke_id"]
    assert len(np.unique(idx)) == len(idx)
    from scipy.spatial import cKDTree

    cover = cKDTree(P[idx]).query(P)[0]
    assert np.percentile(cover, 99) < 6.0
    same = stroke[1:] == stroke[:-1]
    steps = np.linalg.norm(np.diff(P[idx], axis=0), axis=1)[same]
    assert same.mean() > 0.7 and len(idx) / (stroke.max() + 1) > 4  # strokes, not isolated dabs
    nn = cKDTree(P[idx]).query(P[idx], 2)[0][:, 1]
    assert np.percentile(steps, 95) < 4.0 * np.median(nn)


def test_digitise_with_tracker_noise_and_estimated_normals(exposed, scene):
    mesh, P, _ = exposed
    rng = np.random.default_rng(6)
    P_f, det = optical_tracker.digitise(P, None, 300, scene["T_femurMarker_femur"], rng=rng, tip_noise_mm=0.25,
                           model=optical_tracker.TrackerModel(), T_tracker_femurMarker=scene["T_tracker_femurMarker"],
                           return_details=True)
    err = np.linalg.norm(P_f - det["true_points_femurMarker"], axis=1)
    rms = np.sqrt(np.mean(err**2))
    assert 0.3 < rms < 1.2  # tip noise plus probe and femur-marker tracking over ~140 mm lever arms
    with pytest.raises(optical_tracker.TrackerError, match="T_tracker_femurMarker"):
        optical_tracker.digitise(P, None, 10, scene["T_femurMarker_femur"], rng=rng, model=optical_tracker.TrackerModel())
    with pytest.raises(optical_tracker.TrackerError):
        optical_tracker.digitise(P[:, :2], None, 10, scene["T_femurMarker_femur"], rng=rng)
    with pytest.raises(optical_tracker.TrackerError, match="distinct"):
        optical_tracker.digitise(P[:5], None, 10, scene["T_femurMarker_femur"], rng=rng)


def test_estimated_normals_match_mesh_normals(exposed):
    _, P, N = exposed
    n = point_cloud_normals(P[::4])
    assert np.median(np.sum(n * N[::4], 1)) > 0.95

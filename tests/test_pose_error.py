"""Pose-error metrics (Table 4): analytic rotations in the anatomical frame, batching, summaries."""

import numpy as np
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation

from mreg.geometry.pose_error import PoseErrorError, cardan_xyz, pose_errors, summarize, summarize_errors


def _random_rotation(rng):
    return Rotation.random(random_state=rng).as_matrix()


def _T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


@pytest.fixture
def frame_and_gt():
    rng = np.random.default_rng(0)
    T_femur_anat = _T(_random_rotation(rng), rng.normal(0, 100, 3))
    T_gt = _T(_random_rotation(rng), rng.normal(0, 300, 3))
    return T_femur_anat, T_gt


def _perturb_in_anat(T_gt, T_femur_anat, R_anat, t_anat=(0.0, 0.0, 0.0)):
    """Estimate = truth moved by (R_anat, t_anat) expressed in the anatomical frame."""
    return T_gt @ T_femur_anat @ _T(R_anat, t_anat) @ np.linalg.inv(T_femur_anat)


def test_identity_gives_zero(frame_and_gt):
    T_fa, T_gt = frame_and_gt
    e = pose_errors(T_gt, T_gt, T_fa)
    for k, v in e.items():
        assert v.shape == ()
        assert abs(float(v)) < 1e-9, k


@pytest.mark.parametrize("side", ["right", "left"])
@pytest.mark.parametrize("deg", [7.0, -12.5])
def test_single_plane_rotations(frame_and_gt, side, deg):
    T_fa, T_gt = frame_and_gt
    s = 1.0 if side == "right" else -1.0
    # (anat axis, key, expected sign): sagittal about x, coronal about y, transverse about z
    for axis, key, sign in ((0, "sagittal_deg", 1.0), (1, "coronal_deg", -s), (2, "transverse_deg", -s)):
        rv = np.zeros(3)
        rv[axis] = np.deg2rad(deg)
        e = pose_errors(_perturb_in_anat(T_gt, T_fa, Rotation.from_rotvec(rv).as_matrix()), T_gt, T_fa, side=side)
        assert e[key] == pytest.approx(sign * deg, abs=1e-9)
        assert e["rotation_deg"] == pytest.approx(abs(deg), abs=1e-9)
        for other in {"sagittal_deg", "coronal_deg", "transverse_deg"} - {key}:
            assert abs(e[other]) < 1e-9
        assert e["translation_mm"] < 1e-9  # the rotation is about the distal centre


def test_sign_meanings_right_knee(frame_and_gt):
    """Flexion tilts the proximal axis posteriorly; varus puts the distal end lateral; retroversion
    turns the anterior surface laterally. For a right femur anat x is lateral, y anterior, z proximal."""
    T_fa, T_gt = frame_and_gt
    # hip-flexion-like: proximal end (z) tilted towards posterior (-y)
    R = Rotation.from_rotvec([0.1, 0, 0]).as_matrix()
    assert (R @ [0, 0, 1])[1] < 0
    assert pose_errors(_perturb_in_anat(T_gt, T_fa, R), T_gt, T_fa)["sagittal_deg"] > 0
    # proximal end tilted medially (-x) = distal end lateral relative to it: varus
    R = Rotation.from_rotvec([0, -0.1, 0]).as_matrix()
    assert (R @ [0, 0, 1])[0] < 0
    assert pose_errors(_perturb_in_anat(T_gt, T_fa, R), T_gt, T_fa)["coronal_deg"] > 0
    # anterior direction (+y) turned lateral (+x): external rotation = retroversion
    R = Rotation.from_rotvec([0, 0, -0.1]).as_matrix()
    assert (R @ [0, 1, 0])[0] > 0
    assert pose_errors(_perturb_in_anat(T_gt, T_fa, R), T_gt, T_fa)["transverse_deg"] > 0


def test_cardan_roundtrip_and_mirror_symmetry(frame_and_gt):
    T_fa, T_gt = frame_and_gt
    a, b, c = np.deg2rad([10.0, -6.0, 15.0])
    R = Rotation.from_euler("XYZ", [a, b, c]).as_matrix()  # intrinsic x, y', z''
    assert np.allclose(cardan_xyz(R), (a, b, c))
    right = pose_errors(_perturb_in_anat(T_gt, T_fa, R), T_gt, T_fa, side="right")
    assert right["sagittal_deg"] == pytest.approx(10.0)
    assert right["coronal_deg"] == pytest.approx(6.0)
    assert right["transverse_deg"] == pytest.approx(-15.0)
    # the mirror image of this error on a left femur: reflect across the sagittal (anat y-z) plane
    M = np.diag([-1.0, 1.0, 1.0])
    R_left = M @ R @ M
    left = pose_errors(_perturb_in_anat(T_gt, T_fa, R_left), T_gt, T_fa, side="left")
    for k in right:
        assert left[k] == pytest.approx(right[k], abs=1e-9), k


def test_translation_at_distal_centre(frame_and_gt):
    T_fa, T_gt = frame_and_gt
    R = Rotation.from_rotvec([0.2, -0.1, 0.3]).as_matrix()
    t = np.array([3.0, -4.0, 12.0])
    e = pose_errors(_perturb_in_anat(T_gt, T_fa, R, t), T_gt, T_fa)
    assert e["translation_mm"] == pytest.approx(13.0)
    assert e["rotation_deg"] == pytest.approx(np.rad2deg(np.linalg.norm([0.2, -0.1, 0.3])))
    # a rotation about another point moves the distal centre
    T_est = T_gt @ _T(R, np.zeros(3))
    d = T_fa[:3, 3]
    assert pose_errors(T_est, T_gt, T_fa)["translation_mm"] == pytest.approx(np.linalg.norm(R @ d - d))


def test_batched_matches_loop(frame_and_gt):
    T_fa, T_gt = frame_and_gt
    rng = np.random.default_rng(1)
    T_est = np.stack([[_T(_random_rotation(rng), rng.normal(0, 50, 3)) for _ in range(4)] for _ in range(3)])
    e = pose_errors(T_est, T_gt, T_fa)
    assert e["rotation_deg"].shape == (3, 4)
    for i in range(3):
        for j in range(4):
            ej = pose_errors(T_est[i, j], T_gt, T_fa)
            for k in e:
                assert e[k][i, j] == pytest.approx(float(ej[k]), abs=1e-9)
    # screw angle against scipy
    R_rel = np.swapaxes(T_gt[:3, :3], -1, -2) @ T_est[..., :3, :3]
    ref = np.rad2deg(Rotation.from_matrix(R_rel.reshape(-1, 3, 3)).magnitude()).reshape(3, 4)
    assert np.allclose(e["rotation_deg"], ref, atol=1e-7)


def test_accepts_femur_frame_and_checks_side():
    from mreg.sim.femur_frame import femur_anatomical_frame
    from mreg.sim.parametric import parametric_femur

    ff = femur_anatomical_frame(parametric_femur(grid_mm=3.0), "right")
    T = np.eye(4)
    R = Rotation.from_rotvec(0.05 * ff.T_femur_anat[:3, 0]).as_matrix()  # about the ML axis (femur coords)
    e = pose_errors(_T(R, np.zeros(3)), T, ff)
    assert e["sagittal_deg"] == pytest.approx(np.rad2deg(0.05))
    with pytest.raises(PoseErrorError, match="right femur"):
        pose_errors(T, T, ff, side="left")


def test_bad_input():
    T = np.eye(4)
    with pytest.raises(PoseErrorError, match="4x4"):
        pose_errors(T, T, np.eye(3))
    with pytest.raises(PoseErrorError, match="proper rotation"):
        pose_errors(T, T, np.diag([1.0, -1.0, 1.0, 1.0]))
    with pytest.raises(PoseErrorError, match="side"):
        pose_errors(T, T, T, side="up")
    with pytest.raises(PoseErrorError, match=r"\(\.\.\., 4, 4\)"):
        pose_errors(np.eye(3), T, T)
    bad = T.copy()
    bad[0, 3] = np.nan
    with pytest.raises(PoseErrorError, match="NaN"):
        pose_errors(bad, T, T)


def test_summarize_against_numpy():
    x = np.random.default_rng(2).normal(3.0, 2.0, 37)
    s = summarize(x)
    assert s["n"] == 37
    assert s["mean"] == pytest.approx(np.mean(x))
    assert s["sd"] == pytest.approx(np.std(x, ddof=1))
    lo, hi = stats.t.interval(0.95, 36, loc=np.mean(x), scale=stats.sem(x))
    assert s["ci95_low"] == pytest.approx(lo) and s["ci95_high"] == pytest.approx(hi)
    s2 = summarize(np.append(x, np.nan))
    assert s2["n"] == 37 and s2["mean"] == pytest.approx(s["mean"])
    one = summarize([4.0])
    assert one["n"] == 1 and one["mean"] == 4.0 and np.isnan(one["sd"])
    assert summarize([])["n"] == 0


def test_summarize_errors_keys(frame_and_gt):
    T_fa, T_gt = frame_and_gt
    rng = np.random.default_rng(3)
    T_est = np.stack([_perturb_in_anat(T_gt, T_fa, Rotation.from_rotvec(rng.normal(0, 0.03, 3)).as_matrix(),
                                       rng.normal(0, 2, 3)) for _ in range(10)])
    e = pose_errors(T_est, T_gt, T_fa)
    s = summarize_errors(e)
    assert set(s) == set(e)
    for k in e:
        assert s[k]["n"] == 10
        assert s[k]["mean"] == pytest.approx(np.mean(e[k]))

"""Capture views (mreg/sim/view.py, motion.static_protocol's view="offset"): the target at a drawn pixel
of the central image, distances in range, the femur's image centre and crop share."""

import numpy as np
import pytest

from mreg.geometry import se3_np
from mreg.geometry.camera import intrinsics_matrix, project
from mreg.io.frames import LABELS
from mreg.sim import motion
from mreg.sim.view import ViewError, aim_target_at_pixel, femur_centre_px, femur_crop_share, sample_target_px

K = intrinsics_matrix(460.0, 460.0, 319.5, 179.5)


def _pixel_of(T_world_cam, p):
    q = np.linalg.inv(T_world_cam) @ np.append(p, 1.0)
    uv = project(q[None, :3], K)[0]
    return np.array([uv[1], uv[0]]), q[2]


def test_aim_target_at_pixel_puts_the_target_there():
    T = se3_np.look_at(np.array([0.0, 0, 600]), np.zeros(3), np.array([0.0, 1, 0]), 0.3)
    for rc in ((10.0, 20.0), (179.5, 319.5), (300.0, 600.0)):
        T2 = aim_target_at_pixel(T, np.zeros(3), K, rc)
        px, z = _pixel_of(T2, np.zeros(3))
        np.testing.assert_allclose(px, rc, atol=1e-6)
        assert z > 0
        np.testing.assert_allclose(T2[:3, 3], T[:3, 3])
        np.testing.assert_allclose(T2[:3, :3].T @ T2[:3, :3], np.eye(3), atol=1e-12)


def test_offset_view_spreads_the_target_over_the_central_image_within_the_distances():
    target = np.array([10.0, -20.0, 30.0])
    frames = motion.static_protocol(300, 1, target, rng=np.random.default_rng(0), distance_range_mm=(400.0, 1000.0),
                                    view="offset", K=K, image_size=(640, 360), view_fraction=0.6,
                                    view_rng=np.random.default_rng(1))
    px = []
    for f in frames:
        p, z = _pixel_of(f["T_world_cam"], target)
        np.testing.assert_allclose(p, f["target_rc"], atol=1e-6)
        assert 400.0 <= np.linalg.norm(f["T_world_cam"][:3, 3] - target) <= 1000.0
        px.append(p)
    px = np.array(px)
    off = px - [179.5, 319.5]
    assert np.all(np.abs(off[:, 0]) <= 0.3 * 360 + 1e-9) and np.all(np.abs(off[:, 1]) <= 0.3 * 640 + 1e-9)
    # it fills the central 60 %, not only its middle
    assert np.abs(off[:, 0]).max() > 0.27 * 360 and np.abs(off[:, 1]).max() > 0.27 * 640
    assert 0.15 * 640 < off[:, 1].std() < 0.2 * 640


def test_centred_view_is_the_protocol_of_before():
    kw = dict(rng=None, distance_range_mm=(300.0, 700.0), cone_deg=40.0)
    a = motion.static_protocol(5, 2, np.zeros(3), **{**kw, "rng": np.random.default_rng(4)})
    b = motion.static_protocol(5, 2, np.zeros(3), **{**kw, "rng": np.random.default_rng(4)}, view="centred", K=K,
                               image_size=(640, 360), view_rng=np.random.default_rng(9))
    assert [sorted(f) for f in a] == [sorted(f) for f in b]
    for f, g in zip(a, b):
        np.testing.assert_array_equal(f["T_world_cam"], g["T_world_cam"])
    with pytest.raises(motion.MotionError, match="view"):
        motion.static_protocol(2, 1, np.zeros(3), rng=np.random.default_rng(0), view="sideways")
    with pytest.raises(motion.MotionError, match="K and image_size"):
        motion.static_protocol(2, 1, np.zeros(3), rng=np.random.default_rng(0), view="offset")


def test_femur_centre_and_crop_share():
    label = np.zeros((360, 640), np.uint8)
    label[100:164, 200:264] = LABELS["femur"]  # 64 x 64 square: a quarter of the 128 window
    label[0:10, 0:10] = LABELS["tibia"]
    frame = {"label": label, "valid": np.ones_like(label, bool)}
    c = femur_centre_px(frame)
    np.testing.assert_allclose(c, [131.5, 231.5])
    assert femur_crop_share(label, c) == pytest.approx(0.25)
    # windows are shifted inside the image, as the crops are cut
    corner = np.zeros((360, 640), np.uint8)
    corner[:32, :32] = LABELS["femur"]
    assert femur_crop_share(corner, (0.0, 0.0)) == pytest.approx(32 * 32 / 128**2)
    assert femur_centre_px({"label": np.zeros((360, 640), np.uint8)}) is None
    frame["valid"] = np.zeros_like(label, bool)
    assert femur_centre_px(frame) is None and femur_centre_px(frame, use_valid=False) is not None
    with pytest.raises(ViewError):
        femur_crop_share(np.zeros((100, 100), np.uint8), (50, 50))
    r = sample_target_px(np.random.default_rng(0), (640, 360), 0.0)
    np.testing.assert_allclose(r, [179.5, 319.5])


@pytest.mark.slow
def test_offset_view_distance_density():
    kw = dict(rng=np.random.default_rng(3), distance_range_mm=(400.0, 1000.0), view="offset", K=K, image_size=(640, 360))
    d0 = np.array([f["distance_mm"] for f in motion.static_protocol(4000, 1, np.zeros(3), **kw)])
    kw["rng"] = np.random.default_rng(3)
    d2 = np.array([f["distance_mm"] for f in motion.static_protocol(4000, 1, np.zeros(3), view_distance_power=2.0, **kw)])
    assert d0.min() >= 400 and d2.min() >= 400 and d0.max() <= 1000 and d2.max() <= 1000
    assert np.mean(d0) == pytest.approx(700.0, abs=10.0)
    # density ~ d**2 on [400, 1000]: mean = 3/4 (1000^4 - 400^4) / (1000^3 - 400^3)
    assert np.mean(d2) == pytest.approx(0.75 * (1e12 - 400.0**4) / (1e9 - 400.0**3), abs=10.0)
    assert np.all(np.diff(d2[np.argsort(d0)]) >= 0)  # the same draws, mapped monotonically

"""Synthetic partial views of a bone for registration tests and experiments (no simulator needed).

A pinhole camera (librealsense convention, pixel centres at integers) looks at the
distal femur from anterior-inferior; rays are cast at the mesh with Open3D's
RaycastingScene and the hits on the distal part are kept (a perfect segmentation),
with optional Gaussian depth noise.
"""

from __future__ import annotations

import numpy as np

from mreg.geometry import camera, se3
from mreg.geometry.se3_np import look_at
from mreg.registration.field import distal_axis

D415_640x360 = camera.intrinsics_matrix(460.0, 460.0, 319.5, 179.5)


def distal_centre(vertices, length_mm=60.0, axis=2):
    """Centroid (3,) of the vertices within length_mm of the distal end (lowest along axis: a file
    axis index or a proximal direction, e.g. the mechanical axis)."""
    v = np.asarray(vertices)
    h = v @ distal_axis(axis)
    return v[h <= h.min() + length_mm].mean(0)


def anterior_inferior_camera(vertices, distance_mm=350.0, elevation_deg=35.0, azimuth_deg=0.0):
    """T_femur_cam of a camera anterior (+x) and inferior (-z) of the distal femur, looking at it."""
    c = distal_centre(vertices)
    el, az = np.radians(elevation_deg), np.radians(azimuth_deg)
    d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)])
    return look_at(c + distance_mm * d, c, np.array([0.0, 0.0, 1.0]))


def setup_camera(frame, rng, distance_mm=(300.0, 700.0), cone_deg=35.0, flexion_deg=(30.0, 90.0),
                 roll_deg=(-30.0, 30.0), flip_prob=0.5, aim_jitter_mm=10.0):
    """T_femur_cam (4, 4) of a camera placed as in the twin's set-up, in the mesh's coordinates.

    frame: the femur's FemurFrame. The camera looks at the distal centre (+ a jitter in a ball of
    aim_jitter_mm) from distance_mm (uniform), from a direction uniform on the cap of cone_deg
    about the leg's 'up' (anterior tilted distally by half a flexion uniform in flexion_deg, as
    ``mreg.sim.leg.leg_axes`` gives it), image up along the femur's long axis rolled by roll_deg
    (uniform), turned upside down with probability flip_prob.
    """
    from mreg.sim import motion

    R = frame.T_femur_anat[:3, :3]
    half = np.radians(rng.uniform(*flexion_deg)) / 2.0
    up = R @ np.array([0.0, np.cos(half), -np.sin(half)])
    d = motion.sample_cap(up, np.radians(cone_deg), rng)
    aim = frame.distal_centre + motion.sample_cap(rng.standard_normal(3), np.pi, rng) * aim_jitter_mm * rng.uniform() ** (1 / 3)
    roll = np.radians(rng.uniform(*roll_deg)) + (np.pi if rng.uniform() < flip_prob else 0.0)
    return look_at(aim + rng.uniform(*distance_mm) * d, aim, frame.mechanical_axis, roll)


def partial_view(mesh, T_femur_cam=None, n_points=3000, noise_mm=0.0, distal_mm=100.0, K=D415_640x360,
                 size=(360, 640), seed=0, axis=2):
    """Ray-cast a partial view of the mesh; returns (points_cam (n, 3) float64, T_cam_femur (4, 4)).

    Keeps hits within distal_mm of the distal end (lowest along axis: a file axis index or the
    proximal direction, e.g. the mechanical axis), draws n_points of them at random (all if
    fewer) and adds Gaussian noise along the viewing rays (depth): noise_mm RMS, or a callable
    of the depth (mm) giving the RMS per point (e.g. ``mreg.sim.d415.expected_depth_noise_mm``).
    """
    import open3d as o3d

    if T_femur_cam is None:
        T_femur_cam = anterior_inferior_camera(mesh.vertices)
    T_femur_cam = np.asarray(T_femur_cam, np.float64)
    H, W = size
    d_cam = camera.ray_directions(H, W, K).reshape(-1, 3)
    d_fem = d_cam @ T_femur_cam[:3, :3].T
    o_fem = np.broadcast_to(T_femur_cam[:3, 3], d_fem.shape)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(np.asarray(mesh.vertices, np.float32), np.asarray(mesh.triangles, np.uint32))
    rays = o3d.core.Tensor(np.concatenate([o_fem, d_fem], 1).astype(np.float32))
    t = scene.cast_rays(rays)["t_hit"].numpy().astype(np.float64)
    hit = np.isfinite(t)
    p_fem = o_fem + t[:, None] * d_fem
    a = distal_axis(axis)
    h = np.where(hit, np.where(hit[:, None], p_fem, 0.0) @ a, np.inf)
    keep = np.flatnonzero(h <= (np.asarray(mesh.vertices) @ a).min() + distal_mm)
    rng = np.random.default_rng(seed)
    if len(keep) > n_points:
        keep = np.sort(rng.choice(keep, n_points, replace=False))  # raster order, as from a depth image
    sigma = noise_mm(t[keep]) if callable(noise_mm) else noise_mm  # t is the depth: the rays have unit z
    z = t[keep] + sigma * rng.standard_normal(len(keep))
    pts = z[:, None] * d_cam[keep]
    return pts, np.asarray(se3.inverse(T_femur_cam), np.float64)


def perturb(T_model_points, angle_rad, trans_mm, centre_model, rng):
    """Left-perturb a pose: rotate by angle_rad about a random axis through centre_model, translate by trans_mm.

    The rotation and translation magnitudes are exact; directions are uniform at random.
    """
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    tdir = rng.standard_normal(3)
    tdir /= np.linalg.norm(tdir)
    R = np.asarray(se3.so3_exp(angle_rad * axis), np.float64)
    D = np.eye(4)
    D[:3, :3] = R
    D[:3, 3] = centre_model - R @ centre_model + trans_mm * tdir
    return D @ np.asarray(T_model_points, np.float64)


def pose_error(T_a, T_b, centre=None):
    """(translation error mm, rotation error deg) between two poses; translation of `centre` if given."""
    T_a, T_b = np.asarray(T_a, np.float64), np.asarray(T_b, np.float64)
    D = T_a @ np.linalg.inv(T_b)
    R = D[:3, :3]
    s = np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    ang = float(np.degrees(np.arctan2(s, (np.trace(R) - 1.0) / 2.0)))
    if centre is None:
        return float(np.linalg.norm(D[:3, 3])), ang
    c = np.asarray(centre, np.float64)
    return float(np.linalg.norm(D[:3, :3] @ c + D[:3, 3] - c)), ang

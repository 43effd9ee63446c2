"""The clutter of a knee arthroplasty's wound and room, as SceneMesh parts in the femur frame (mm).

Pure functions of the knee, the wound's geometry and a random generator, each returning
``scene_parts.SceneMesh`` parts that ``scene.build_scene`` adds when ``clutter`` is on:

- ``retractors``: 0-4 retractors hooking the wound rim, of three shapes: ``hohmann`` (a
  blade down the wound wall with a hooked tip and a round grip), ``rake`` (four round prongs
  on a crossbar), ``rod`` (a bent round bar); label instrument, material metal.
- ``gloved_hands``: 0-2 hands (palm, four fingers of three phalanges and a thumb, cuff, gown
  sleeve) that rest on the wound margin with the fingers reaching in, or hold a retractor's
  grip. A resting hand's reach is set so that the hands together cover a drawn fraction of the
  wound opening (``wound_coverage``: seen along the wound's outward normal). Label background.
- ``femur_marker``: the optical tracker's femur marker where the bench mounts it
  (``optical_tracker.femur_marker_mount``): two bicortical pins from the anterolateral femoral shaft, a
  clamp, a rod and a four-armed array with a reflective sphere (5.75 mm radius) centred at each
  fiducial of ``optical_tracker.default_femur_marker``. Label instrument.
- ``sponges``: crumpled gauze pads on the margin or tucked into the wound, white or soaked.
- ``suction``: a Yankauer tip reaching into the wound and its tube over the drapes.
- ``wound_contents``: the menisci on the tibial plateau (under the femoral condyles, never
  into them) and the infrapatellar fat pad (label soft tissue).
- ``operating_room``: floor, walls and ceiling, and equipment (anaesthesia machine, back table,
  Mayo stand, IV pole, monitor cart, a surgical lamp) at 1.5-4 m (label background).

No prop reaches into a bone: every prop that could (hands, sponges, the suction tip) is lifted
along the wound's normal until its vertices clear the bones by ``CLEARANCE_MM``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mreg.geometry.se3_np import axis_angle, orthogonalise, unit
from mreg.io.frames import LABELS
from mreg.io.mesh import raycasting_scene
from mreg.sim.leg import leg_axes
from mreg.sim.mesh_primitives import (box, concat_meshes, cylinder, frame_z_to, grid_triangles, make_mesh, polyline_spline,
                                      sphere, sweep_rect)
from mreg.sim.scene_parts import SceneError, SceneMesh

CLEARANCE_MM = 1.0  # least distance of a lifted prop's vertices from the bones
SPHERE_RADIUS_MM = 5.75  # passive reflective marker sphere (11.5 mm)
RETRACTOR_SHAPES = ("hohmann", "rake", "rod")
# the parts of operating_room: fixed in the world, not to the leg (a moving-leg protocol poses them apart)
ROOM_PART_NAMES = ("floor", "walls", "anaesthesia_machine", "anaesthesia_monitor", "back_table", "back_table_drape",
                   "mayo_tray", "mayo_pole", "iv_pole", "iv_bag", "monitor_cart", "surgical_lamp", "lamp_arm")


@dataclasses.dataclass(frozen=True)
class Wound:
    """The incision's rim and bottom loops (femur frame, mm): rim (n, 3) on the skin, its outward
    normals (n, 3), bottom (n, 3) where the wall meets the bone, to_centre (n, 3) tangent directions
    to the wound's centre; centre (3,) and normal (3,) the skin point and outward normal at the
    incision's centre."""

    rim: np.ndarray
    rim_normal: np.ndarray
    bottom: np.ndarray
    to_centre: np.ndarray
    centre: np.ndarray
    normal: np.ndarray


def make_wound(rim, rim_normal, bottom, to_centre):
    """A Wound from its loops; its centre is the rim's centroid, its normal the normal of the rim's
    least-squares plane, turned outwards (from the bottom loop towards the rim)."""
    rim, bottom = np.asarray(rim, float), np.asarray(bottom, float)
    c = rim.mean(0)
    n = np.linalg.svd(rim - c, full_matrices=False)[2][-1]
    if n @ (c - bottom.mean(0)) < 0:
        n = -n
    return Wound(rim=rim, rim_normal=np.asarray(rim_normal, float), bottom=bottom,
                 to_centre=np.asarray(to_centre, float), centre=c, normal=n)


def wound_from_parts(parts):
    """The Wound of a built scene, recovered from its wound wall bands (rim: the skin band's top row,
    1 mm above the skin; bottom: the muscle band's last row)."""
    by_name = {p.name: p.mesh for p in parts}
    if "wound_skin" not in by_name or "wound_muscle" not in by_name:
        raise SceneError("the scene has no wound wall bands (wound_skin, wound_muscle)")
    skin, muscle = by_name["wound_skin"].vertices, by_name["wound_muscle"].vertices
    n_rim = len(skin) // 2
    rim, bottom = skin[:n_rim], muscle[-n_rim:]
    to_c = rim.mean(0) - rim
    w = make_wound(rim, np.zeros_like(rim), bottom, to_c)
    to_c = unit(to_c - np.outer(to_c @ w.normal, w.normal))
    return dataclasses.replace(w, to_centre=to_c, rim_normal=np.broadcast_to(w.normal, rim.shape).copy())


@dataclasses.dataclass(frozen=True)
class Grip:
    """A retractor's grip: centre (3,), unit axis (3,), radius (mm)."""

    centre: np.ndarray
    axis: np.ndarray
    radius_mm: float


# --------------------------------------------------------------------------- meshes


def _tube(path, radii, n_sides=8, name="tube"):
    """Closed tube of circular section along ``path`` (P, 3) with radius per station ``radii`` (P,)."""
    path = np.asarray(path, float)
    radii = np.broadcast_to(np.asarray(radii, float), (len(path),))
    tang = unit(np.gradient(path, axis=0))
    ref = np.array([0.0, 0.0, 1.0]) if abs(tang[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.empty_like(path)
    prev = unit(ref - (ref @ tang[0]) * tang[0])
    for i, t in enumerate(tang):  # transported frame (no twist)
        prev = prev - (prev @ t) * t
        prev = prev / max(np.linalg.norm(prev), 1e-12)
        u[i] = prev
    v = np.cross(tang, u)
    phi = np.linspace(0, 2 * np.pi, n_sides, endpoint=False)
    ring = np.cos(phi)[None, :, None] * u[:, None] + np.sin(phi)[None, :, None] * v[:, None]
    V = path[:, None] + radii[:, None, None] * ring
    P = len(path)
    tri = grid_triangles(P, n_sides, wrap_cols=True)
    j = np.arange(n_sides)
    a, b = P * n_sides, P * n_sides + 1
    caps = np.concatenate([np.stack([np.full(n_sides, a), (j + 1) % n_sides, j], -1),
                           np.stack([np.full(n_sides, b), (P - 1) * n_sides + j, (P - 1) * n_sides + (j + 1) % n_sides], -1)])
    return make_mesh(np.concatenate([V.reshape(-1, 3), path[:1], path[-1:]]), np.concatenate([tri, caps]), name)


def _ellipsoid(centre, axes, radii, resolution=8, rng=None, roughness_mm=0.0, name="ellipsoid"):
    """Ellipsoid with semi-axes ``radii`` along the columns of ``axes`` (3, 3); optional radial roughness."""
    m = sphere(np.zeros(3), 1.0, resolution, name)
    v = m.vertices * np.asarray(radii, float)
    if rng is not None and roughness_mm > 0:
        v = v + roughness_mm * rng.uniform(-1, 1, (len(v), 1)) * unit(m.vertices)
    return dataclasses.replace(m, vertices=v @ np.asarray(axes, float).T + np.asarray(centre, float))


def _basis(forward, normal):
    """Orthonormal (f, l, n): f along ``forward``, n the part of ``normal`` perpendicular to it, l = n x f."""
    f = unit(forward)
    n = orthogonalise(normal, f)
    return f, np.cross(n, f), n


# --------------------------------------------------------------------------- clearance from the bones


class BoneClearance:
    """Signed test of points against the posed bones: inside or nearer than the clearance."""

    def __init__(self, bone_meshes):
        import open3d as o3d

        self._o3d = o3d
        self.scene = raycasting_scene(list(bone_meshes))

    def too_close(self, points, clearance_mm=CLEARANCE_MM):
        """(N,) bool: points inside a bone or within clearance_mm of one."""
        q = self._o3d.core.Tensor(np.asarray(points, np.float32))
        inside = self.scene.compute_occupancy(q).numpy() > 0.5
        near = self.scene.compute_distance(q).numpy() < clearance_mm
        return inside | near

    def lift(self, meshes, direction, step_mm=2.0, max_mm=60.0):
        """The meshes moved along ``direction`` by the least multiple of step_mm that clears the bones."""
        d = unit(direction)
        V = np.concatenate([m.vertices for m in meshes])
        for k in range(int(max_mm / step_mm) + 1):
            if not self.too_close(V + k * step_mm * d).any():
                return [dataclasses.replace(m, vertices=m.vertices + k * step_mm * d) for m in meshes]
        return None


# --------------------------------------------------------------------------- retractors


def _retractor_path(wound, j, rng, depth=0.75):
    """Centre line of a retractor hooked over rim point j: tip down the wall, bent over the rim, handle out and up."""
    P0, e, Pb, to_c = wound.rim[j], wound.rim_normal[j], wound.bottom[j], wound.to_centre[j]
    out, wall = -to_c, unit(Pb - P0)
    deep = P0 + depth * (Pb - P0)
    ctrl = [deep + 3.0 * to_c + 3.0 * wall, deep + 2.5 * to_c, P0 + 0.6 * depth * (Pb - P0) + 2.5 * to_c,
            P0 + 2.5 * to_c + 2.0 * e, P0 + 10.0 * out + 7.0 * e, P0 + 45.0 * out + 28.0 * e,
            P0 + (95.0 + rng.uniform(-10, 10)) * out + (60.0 + rng.uniform(-10, 15)) * e]
    return polyline_spline(ctrl, 36), out, e


def _grip_of(path, length_mm, radius_mm):
    d = unit(path[-1] - path[-4])
    return Grip(centre=path[-1] + (length_mm / 2 - 5.0) * d, axis=d, radius_mm=radius_mm), d


def hohmann_retractor(wound, j, rng, name="retractor", depth=0.75):
    """(Mesh, Grip): a Hohmann blade (20 mm wide) down the wall at rim point j, hooked tip, 80 mm round grip."""
    path, out, e = _retractor_path(wound, j, rng, depth)
    width_dir = np.cross(e, out)[None].repeat(len(path), 0)
    frac = np.linspace(0, 1, len(path))
    widths = np.interp(frac, [0, 0.03, 0.45, 0.6, 1], [14.0, 20.0, 20.0, 13.0, 13.0])
    thicks = np.interp(frac, [0, 0.45, 0.6, 1], [1.4, 1.6, 3.0, 3.0])
    blade = sweep_rect(path, width_dir, widths, thicks, name)
    grip, d = _grip_of(path, 85.0, 9.0)
    g = cylinder(path[-1] - 5 * d, path[-1] + 80 * d, 9.0, 14, name + "_grip")
    return concat_meshes([blade, g], name), grip


def rake_retractor(wound, j, rng, name="retractor", depth=0.75):
    """(Mesh, Grip): a rake: a flat shank from the rim outwards, a 30 mm crossbar and four hooked round prongs."""
    path, out, e = _retractor_path(wound, j, rng, depth)
    P0, to_c, Pb = wound.rim[j], wound.to_centre[j], wound.bottom[j]
    w = unit(np.cross(e, out))
    shank = path[len(path) // 3:]
    frac = np.linspace(0, 1, len(shank))
    bar = sweep_rect(shank, w[None].repeat(len(shank), 0), np.interp(frac, [0, 1], [10.0, 12.0]),
                      np.full(len(shank), 3.0), name + "_shank")
    top = shank[0]
    cross = box(top, _frame_from(w, e), [16.0, 3.0, 2.0], name + "_bar")
    prongs = []
    deep = depth * (0.7 + 0.3 * rng.uniform())
    for k, off in enumerate((-12.0, -4.0, 4.0, 12.0)):
        c = [top + off * w, P0 + off * w + 3.0 * to_c, P0 + deep * (Pb - P0) + off * w + 3.0 * to_c,
             P0 + (deep + 0.05) * (Pb - P0) + off * w + 6.0 * to_c]
        prongs.append(_tube(polyline_spline(c, 10), 1.3, 6, f"{name}_prong{k}"))
    grip, d = _grip_of(shank, 85.0, 9.0)
    g = cylinder(shank[-1] - 5 * d, shank[-1] + 80 * d, 9.0, 14, name + "_grip")
    return concat_meshes([bar, cross, g] + prongs, name), grip


def _frame_from(x, z):
    x = unit(x)
    z = orthogonalise(z, x)
    return np.stack([x, np.cross(z, x), z], 1)


def rod_retractor(wound, j, rng, name="retractor", depth=0.75):
    """(Mesh, Grip): a smooth bent round bar (6 mm) over the rim point j, its end a 75 mm grip."""
    path, _, _ = _retractor_path(wound, j, rng, 0.8 * depth)
    rod = _tube(path, 3.0, 8, name)
    grip, d = _grip_of(path, 80.0, 8.0)
    g = cylinder(path[-1] - 5 * d, path[-1] + 75 * d, 8.0, 12, name + "_grip")
    return concat_meshes([rod, g], name), grip


_RETRACTOR_FNS = {"hohmann": hohmann_retractor, "rake": rake_retractor, "rod": rod_retractor}


def retractors(wound, n, shapes, clearance, rng):
    """``n`` retractors (SceneMesh list) and their grips, spread around the rim, shapes drawn from ``shapes``.

    Each reaches 75 % of the way down the wound wall, or less (60, 45, 30 %) where its tip would
    come within 0.3 mm of a bone; one that never clears is left out.
    """
    bad = [s for s in shapes if s not in _RETRACTOR_FNS]
    if bad or not shapes:
        raise SceneError(f"retractor shapes must be a non-empty subset of {RETRACTOR_SHAPES}, got {tuple(shapes)}")
    n_rim = len(wound.rim)
    j0 = int(rng.integers(n_rim))
    parts, grips = [], []
    for k in range(int(n)):
        j = (j0 + k * n_rim // max(int(n), 1) + int(rng.integers(-8, 9))) % n_rim
        shape = shapes[int(rng.integers(len(shapes)))]
        state = rng.bit_generator.state
        for depth in (0.75, 0.6, 0.45, 0.3):
            rng.bit_generator.state = state  # the same shape detail at every depth
            mesh, grip = _RETRACTOR_FNS[shape](wound, j, rng, f"retractor_{k}_{shape}", depth)
            if not clearance.too_close(mesh.vertices, 0.3).any():
                break
        else:
            continue
        parts.append(SceneMesh(mesh, LABELS["instrument"], "metal", mesh.name))
        grips.append(grip)
    return parts, grips


# --------------------------------------------------------------------------- gloved hands

# finger (index, middle, ring, little): knuckle offset across the hand (mm), length, radius
_FINGERS = ((-26.0, 70.0, 8.5), (-8.5, 78.0, 9.0), (8.5, 73.0, 8.5), (25.0, 58.0, 7.5))
_PALM = (48.0, 42.0, 13.0)  # half length, half width, half thickness


def hand_meshes(wrist, forward, dorsal, thumb_side, curl_rad, name="hand"):
    """(glove Mesh, cuff Mesh): a right-or-left gloved hand, wrist at ``wrist``, fingers along ``forward``.

    ``dorsal``: the direction the back of the hand faces; ``thumb_side`` +1 puts the thumb on the
    side of dorsal x forward; ``curl_rad``: flexion of each finger joint (bends to the palm side).
    """
    f, l0, n = _basis(forward, dorsal)
    l = thumb_side * l0
    palm = _ellipsoid(wrist + 50.0 * f, np.stack([f, l, n], 1), _PALM, 8, name=name + "_palm")
    parts = [palm]
    for k, (off, length, r) in enumerate(_FINGERS):
        base = wrist + 84.0 * f + off * l
        segs = (0.45 * length, 0.32 * length, 0.23 * length)
        pts, d, p = [base - 8.0 * f], f.copy(), base.copy()
        pts.append(p.copy())
        for s in segs:
            d = axis_angle(l0, curl_rad) @ d  # towards the palm side (-n)
            for q in (0.5, 1.0):
                pts.append(p + q * s * d)
            p = p + s * d
        pts = np.array(pts)
        radii = np.concatenate([[r * 0.95] * (len(pts) - 1), [r * 0.45]])
        parts.append(_tube(pts, radii, 8, f"{name}_finger{k}"))
    tb = wrist + 28.0 * f + 32.0 * l
    td = unit(0.6 * f + 0.75 * l - 0.25 * n)
    thumb = [tb, tb + 25.0 * td, tb + 45.0 * unit(td + 0.4 * f), tb + 60.0 * unit(td + 0.8 * f)]
    parts.append(_tube(polyline_spline(thumb, 7), np.array([11.0, 10.5, 10.0, 9.5, 9.0, 8.5, 4.5]), 8, name + "_thumb"))
    cuff = cylinder(wrist - 70.0 * f, wrist + 12.0 * f, 28.0, 12, name + "_cuff")
    return concat_meshes(parts + [cuff], name + "_glove"), wrist - 70.0 * f


def _sleeve(elbow_from, back_dir, name):
    return cylinder(elbow_from + 5.0 * back_dir, elbow_from + 260.0 * back_dir, 42.0, 12, name)


def resting_hand(wound, j, reach_mm, pitch_rad, thumb_side, curl_rad, name="hand"):
    """(glove, sleeve) of a hand on the margin at rim point j, fingertips ``reach_mm`` past the rim towards the centre."""
    P0, e, to_c = wound.rim[j], wound.rim_normal[j], wound.to_centre[j]
    f = unit(np.cos(pitch_rad) * to_c - np.sin(pitch_rad) * e)
    tip_len = 84.0 + 0.8 * 75.0
    tip = P0 + reach_mm * to_c + 12.0 * e
    wrist = tip - tip_len * f
    glove, cuff_end = hand_meshes(wrist, f, e, thumb_side, curl_rad, name)
    back = unit(-f + 0.6 * e)
    return glove, _sleeve(cuff_end, back, name + "_sleeve")


def holding_hand(grip, up, thumb_side, name="hand"):
    """(glove, sleeve) of a hand round a retractor's grip: palm against it, fingers curled round."""
    a = grip.axis
    side = unit(np.cross(a, up)) if np.linalg.norm(np.cross(a, up)) > 1e-6 else frame_z_to(a)[:, 0]
    # fingers wrap the grip: the hand's forward runs across the grip, its dorsal away from it
    dorsal = unit(up - (up @ a) * a)
    f = side
    palm_c = grip.centre + (grip.radius_mm + _PALM[2]) * dorsal
    wrist = palm_c - 50.0 * f
    glove, cuff_end = hand_meshes(wrist, f, dorsal, thumb_side, 0.9, name)
    return glove, _sleeve(cuff_end, unit(-f + 0.8 * dorsal), name + "_sleeve")


def wound_coverage(wound, meshes, spacing_mm=1.5):
    """Fraction of the wound opening hidden by ``meshes``, seen along the wound's normal (orthographic).

    The opening is the rim loop projected on the plane through ``wound.centre`` perpendicular to
    ``wound.normal``, sampled on a ``spacing_mm`` grid; a sample is covered when a ray from 400 mm
    above it down the normal hits one of the meshes.
    """
    import cv2

    import open3d as o3d

    n = unit(wound.normal)
    u = unit(np.cross(n, [1.0, 0, 0]) if abs(n[0]) < 0.9 else np.cross(n, [0, 1.0, 0]))
    v = np.cross(n, u)
    rel = wound.rim - wound.centre
    uv = np.stack([rel @ u, rel @ v], 1)
    lo = uv.min(0) - 2 * spacing_mm
    size = np.ceil((uv.max(0) - lo) / spacing_mm).astype(int) + 2
    mask = np.zeros((size[1], size[0]), np.uint8)
    cv2.fillPoly(mask, [np.round((uv - lo) / spacing_mm * 16).astype(np.int32)], 1, shift=4)
    rows, cols = np.nonzero(mask)
    if len(rows) == 0 or not meshes:
        return 0.0
    pts = wound.centre + (lo[0] + cols * spacing_mm)[:, None] * u + (lo[1] + rows * spacing_mm)[:, None] * v + 400.0 * n
    sc = raycasting_scene(list(meshes))
    rays = np.concatenate([pts, np.broadcast_to(-n, pts.shape)], 1).astype(np.float32)
    t = sc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return float(np.isfinite(t).mean())


def gloved_hands(wound, grips, up, clearance, rng, *, n_hands, cover_range, hold_prob, sleeve_material,
                 max_iter=10):
    """SceneMesh parts of ``n_hands`` gloved hands and their total wound coverage.

    Each hand holds a free retractor grip with probability ``hold_prob``, else rests at a random rim
    point; the resting hands' reaches are found by bisection so that the hands together cover a
    fraction of the opening drawn uniformly in ``cover_range`` (each resting hand an equal share
    of what the holding hands leave), then lifted clear of the bones.
    """
    lo, hi = (float(x) for x in cover_range)
    if not 0.0 <= lo <= hi <= 1.0:
        raise SceneError(f"scene.hand_cover_range must be 0 <= low <= high <= 1, got {tuple(cover_range)}")
    target = rng.uniform(lo, hi)
    n_rim = len(wound.rim)
    free = list(range(len(grips)))
    placed, resting = [], []
    j_used = int(rng.integers(n_rim))
    for k in range(int(n_hands)):
        thumb = 1.0 if k % 2 == 0 else -1.0
        if free and rng.uniform() < hold_prob:
            g = grips[free.pop(int(rng.integers(len(free))))]
            placed.append(holding_hand(g, up, thumb, f"hand_{k}"))
        else:
            j = (j_used + k * n_rim // 2 + int(rng.integers(-20, 21))) % n_rim
            resting.append((k, j, rng.uniform(np.radians(12), np.radians(35)), thumb, rng.uniform(0.1, 0.45)))
    while placed and wound_coverage(wound, [m for h in placed for m in h]) > hi:
        placed.pop()  # a grip over the wound: that hand lets go
    base = wound_coverage(wound, [m for h in placed for m in h])
    hands = list(placed)
    if resting:
        share = max(target - base, 0.0) / len(resting)
        for k, j, pitch, thumb, curl in resting:
            def build(reach):
                return resting_hand(wound, j, reach, pitch, thumb, curl, f"hand_{k}")

            a, b = -120.0, 90.0
            for _ in range(max_iter):
                mid = 0.5 * (a + b)
                if wound_coverage(wound, list(build(mid))) <= share:
                    a = mid
                else:
                    b = mid
            hands.append(build(a))
    parts = []
    for glove, sleeve in hands:
        lifted = clearance.lift([glove, sleeve], wound.normal)
        if lifted is None:
            continue
        glove, sleeve = lifted
        parts.append(SceneMesh(glove, LABELS["background"], "glove", glove.name))
        parts.append(SceneMesh(sleeve, LABELS["background"], sleeve_material, sleeve.name))
    cover = wound_coverage(wound, [p.mesh for p in parts if p.material == "glove"] +
                           [p.mesh for p in parts if p.name.endswith("_sleeve")])
    return parts, cover


# --------------------------------------------------------------------------- the femur marker


def femur_marker_pose(knee):
    """``T_femurMarker_femur`` of the bench's femur marker (as ``capture.make_bench`` mounts it)."""
    from mreg.sim import optical_tracker

    fr = knee.femur_frame
    return optical_tracker.femur_marker_mount(knee.meshes["femur"].vertices, fr.head_centre, fr.distal_centre,
                                      lateral_dir=fr.lateral_axis, anterior_dir=fr.anterior_axis)


def femur_marker(femur_mesh, T_femur_femurMarker, fiducials_marker, clearance=None, name="femur_marker"):
    """The tracker's femur marker as mounted (SceneMesh list): pins, clamp, rod, array plate, spheres.

    ``T_femur_femurMarker`` (4, 4) maps marker coordinates into the femur frame (the inverse of the
    bench's ``T_femurMarker_femur``); ``fiducials_marker`` (F, 3) the sphere centres in the marker
    frame. The marker's +x is the pin direction (from the bone outwards), +z the array's face.
    """
    import open3d as o3d

    T = np.asarray(T_femur_femurMarker, float)
    R, o = T[:3, :3], T[:3, 3]
    x, y, z = R[:, 0], R[:, 1], R[:, 2]
    fem = raycasting_scene([femur_mesh])
    parts = []
    pins = []
    ends = []
    for k, off in enumerate((-11.0, 11.0)):
        start = o + off * y - 6.0 * z
        hit = fem.cast_rays(o3d.core.Tensor(np.concatenate([start, -x])[None].astype(np.float32)))["t_hit"].numpy()[0]
        if not np.isfinite(hit):
            raise SceneError("the femur marker's pin axis misses the femur: check the marker mount")
        end = start - (float(hit) - 1.2) * x
        clamp_at = end + 45.0 * x
        pins.append(cylinder(end, clamp_at + 8.0 * x, 2.5, 10, f"{name}_pin{k}"))
        ends.append(clamp_at)
    clamp_c = 0.5 * (ends[0] + ends[1])
    pins.append(box(clamp_c, np.stack([x, y, z], 1), [9.0, 20.0, 8.0], f"{name}_clamp"))
    plate_c = o - 8.0 * z
    pins.append(cylinder(clamp_c + 8.0 * x, plate_c - 4.0 * z + 0.0 * x, 4.0, 10, f"{name}_rod"))
    hardware = concat_meshes(pins, f"{name}_pins")
    parts.append(SceneMesh(hardware, LABELS["instrument"], "metal", hardware.name))
    F = np.asarray(fiducials_marker, float) @ R.T + o
    arms = []
    for k, p in enumerate(F):
        foot = p - 8.0 * z
        d = foot - plate_c
        L = float(np.linalg.norm(d))
        if L > 1e-6:
            ax = _frame_from(d / L, z)
            arms.append(box(plate_c + d / 2, ax, [L / 2 + 5.0, 5.0, 2.0], f"{name}_arm{k}"))
        arms.append(cylinder(foot, p - 0.5 * SPHERE_RADIUS_MM * z, 2.0, 8, f"{name}_post{k}"))
    array = concat_meshes(arms, f"{name}_array")
    parts.append(SceneMesh(array, LABELS["instrument"], "plastic", array.name))
    spheres = concat_meshes([sphere(p, SPHERE_RADIUS_MM, 8, f"{name}sphere{k}") for k, p in enumerate(F)], f"{name}_spheres")
    parts.append(SceneMesh(spheres, LABELS["instrument"], "marker", spheres.name))
    return parts


# --------------------------------------------------------------------------- sponges, suction


def sponges(wound, clearance, rng, *, n, blood_prob):
    """``n`` crumpled gauze pads (SceneMesh list) on the margin or tucked into the wound."""
    parts = []
    n_rim = len(wound.rim)
    for k in range(int(n)):
        j = int(rng.integers(n_rim))
        P0, e, to_c = wound.rim[j], wound.rim_normal[j], wound.to_centre[j]
        radii = (rng.uniform(22, 40), rng.uniform(18, 32), rng.uniform(5, 11))
        c = P0 + rng.uniform(-45.0, 15.0) * to_c + radii[2] * e
        axes = _frame_from(axis_angle(e, rng.uniform(0, np.pi)) @ to_c, e)
        m = _ellipsoid(c, axes, radii, 9, rng=rng, roughness_mm=2.5, name=f"sponge_{k}")
        lifted = clearance.lift([m], wound.normal)
        if lifted is None:
            continue
        mat = "gauze_bloody" if rng.uniform() < blood_prob else "gauze"
        parts.append(SceneMesh(lifted[0], LABELS["background"], mat, m.name))
    return parts


def suction(wound, clearance, table_top, up, rng):
    """A Yankauer suction tip into the wound at a random rim point and its tube to the table's edge."""
    n_rim = len(wound.rim)
    j = int(rng.integers(n_rim))
    P0, e, to_c = wound.rim[j], wound.rim_normal[j], wound.to_centre[j]
    tip = P0 + rng.uniform(10, 35) * to_c - rng.uniform(0, 15) * e
    out = -to_c
    side = unit(np.cross(e, out))
    ctrl = [tip, tip + 30 * unit(-0.3 * to_c + e), P0 + 40 * out + 90 * e + 10 * side, P0 + 120 * out + 150 * e + 20 * side,
            P0 + 200 * out + 170 * e + 30 * side]
    path = polyline_spline(ctrl, 24)
    frac = np.linspace(0, 1, len(path))
    radii = np.interp(frac, [0, 0.03, 0.08, 0.4, 1.0], [3.0, 4.5, 3.5, 4.5, 6.5])
    handle = _tube(path, radii, 8, "suction_tip")
    lifted = clearance.lift([handle], wound.normal)
    if lifted is None:
        return []
    handle = lifted[0]
    end = handle.vertices[-1]
    h_table = float(table_top @ up)
    ground = end - (end @ up - h_table - 8.0) * up
    tube_ctrl = [end, end + 60 * out + 20 * side, ground + 150 * out + 60 * side + 40 * up,
                 ground + 320 * out + 120 * side + 10 * up, ground + 500 * out + 200 * side]
    tube = _tube(polyline_spline(tube_ctrl, 30), 4.5, 8, "suction_tube")
    return [SceneMesh(handle, LABELS["background"], "plastic", "suction_tip"),
            SceneMesh(tube, LABELS["background"], "plastic", "suction_tube")]


# --------------------------------------------------------------------------- wound contents


def _surface_heights(scene, points, direction, reach_mm=60.0):
    """Distance along ``direction`` from each point to the first surface within reach (nan if none)."""
    import open3d as o3d

    d = np.broadcast_to(unit(direction), points.shape)
    rays = np.concatenate([points, d], 1).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(float)
    return np.where(t < reach_mm, t, np.nan)


def menisci(knee, bones, rng):
    """The medial and lateral menisci (SceneMesh list): C-shaped wedges on the plateau, under the condyles."""
    ax = leg_axes(knee)
    plateau = np.asarray(knee.landmarks["tibia_plateau_centre"], float)
    up, lat, ant = ax.shin_up, unit(ax.lateral - (ax.lateral @ ax.shin_up) * ax.shin_up), ax.shin_anterior
    tib, fem = raycasting_scene([bones["tibia"]]), raycasting_scene([bones["femur"]])
    parts = []
    n_phi, n_r = 18, 4
    for side, nm in ((1.0, "lateral"), (-1.0, "medial")):
        c = plateau + side * 20.0 * lat
        R_ap, R_ml = rng.uniform(17, 22), rng.uniform(13, 17)
        # open towards the intercondylar eminence (-side * lat)
        gap = np.radians(rng.uniform(50, 80))
        phi = np.linspace(gap / 2, 2 * np.pi - gap / 2, n_phi) + (np.pi if side > 0 else 0.0)
        rr = np.linspace(0.55, 1.0, n_r)
        P, RR = [], []
        for q in rr:
            ring = c + q * (np.cos(phi)[:, None] * R_ml * lat + np.sin(phi)[:, None] * R_ap * ant)
            P.append(ring)
            RR.append(np.full(n_phi, q))
        P, RR = np.stack(P, 1), np.stack(RR, 1)  # (n_phi, n_r, 3)
        flat = P.reshape(-1, 3)
        base_t = _surface_heights(tib, flat + 30.0 * up, -up)
        base = flat + 30.0 * up - np.nan_to_num(base_t, nan=30.0)[:, None] * up
        room = _surface_heights(fem, base, up, reach_mm=40.0)
        h = (1.0 + 6.0 * (RR.reshape(-1) - 0.55) / 0.45) * rng.uniform(0.8, 1.1)
        h = np.minimum(h, np.nan_to_num(room, nan=40.0) - 1.5)
        h = np.maximum(h, 0.2)
        top = (base + h[:, None] * up).reshape(n_phi, n_r, 3)
        bot = (base - 0.6 * up).reshape(n_phi, n_r, 3)
        V = np.concatenate([top.reshape(-1, 3), bot.reshape(-1, 3)])
        t_top = grid_triangles(n_phi, n_r)
        t_bot = grid_triangles(n_phi, n_r)[:, ::-1] + n_phi * n_r
        sides = []
        for col in (0, n_r - 1):  # inner and outer walls
            a = np.arange(n_phi) * n_r + col
            b = a + n_phi * n_r
            s = np.concatenate([np.stack([a[:-1], b[:-1], a[1:]], 1), np.stack([a[1:], b[:-1], b[1:]], 1)])
            sides.append(s if col else s[:, ::-1])
        for row in (0, n_phi - 1):  # the horns' ends
            a = row * n_r + np.arange(n_r)
            b = a + n_phi * n_r
            s = np.concatenate([np.stack([a[:-1], a[1:], b[:-1]], 1), np.stack([a[1:], b[1:], b[:-1]], 1)])
            sides.append(s if row else s[:, ::-1])
        m = make_mesh(V, np.concatenate([t_top, t_bot] + sides), f"meniscus_{nm}")
        if _clear_of(fem, m.vertices):
            parts.append(SceneMesh(m, LABELS["soft_tissue"], "cartilage", m.name))
    return parts


def _clear_of(scene, points, clearance_mm=0.3):
    """True when no point lies inside the scene's (closed) mesh or within clearance_mm of it."""
    import open3d as o3d

    q = o3d.core.Tensor(np.asarray(points, np.float32))
    return bool(not (scene.compute_occupancy(q).numpy() > 0.5).any() and scene.compute_distance(q).numpy().min() >= clearance_mm)


def fat_pad(knee, clearance, rng):
    """The infrapatellar fat pad (SceneMesh list): a lumpy ellipsoid anterior to the plateau, above the tuberosity."""
    ax = leg_axes(knee)
    plateau = np.asarray(knee.landmarks["tibia_plateau_centre"], float)
    tub = np.asarray(knee.landmarks["tibial_tuberosity"], float)
    c = 0.65 * plateau + 0.35 * tub + rng.uniform(8, 16) * ax.shin_anterior + 4.0 * ax.shin_up
    axes = _frame_from(ax.lateral, ax.shin_anterior)
    m = _ellipsoid(c, axes, (rng.uniform(15, 21), rng.uniform(10, 14), rng.uniform(8, 12)), 9, rng=rng,
                   roughness_mm=1.2, name="fat_pad")
    lifted = clearance.lift([m], ax.shin_anterior, step_mm=2.0, max_mm=30.0)
    return [] if lifted is None else [SceneMesh(lifted[0], LABELS["soft_tissue"], "fat", "fat_pad")]


def split_patella(mesh, R_femur_patella):
    """(bone part, cartilage part) of the posed patella: faces towards its posterior (-x of its own frame) are cartilage."""
    post = np.asarray(R_femur_patella, float) @ np.array([-1.0, 0.0, 0.0])
    v = mesh.vertices[mesh.triangles]
    fn = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    fn = fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
    art = fn @ post > 0.5
    out = []
    for sel, mat in ((~art, "bone"), (art, "cartilage")):
        if np.any(sel):
            out.append((make_mesh(mesh.vertices, mesh.triangles[sel], f"patella_{mat}"), mat))
    return out


# --------------------------------------------------------------------------- the room


def operating_room(ax, table_top, rng, *, wall_distance_mm, equipment_distance_mm, floor_below_table_mm, drape_material):
    """Floor, walls, ceiling and equipment around the table (SceneMesh list, label background)."""
    up = ax.up
    along = unit(ax.thigh_up - (ax.thigh_up @ up) * up)
    side = np.cross(up, along)
    H = np.stack([along, side, up], 1)
    floor_h = rng.uniform(*floor_below_table_mm)
    knee_foot = table_top - floor_h * up
    walls = [rng.uniform(*wall_distance_mm) for _ in range(4)]  # +along, -along, +side, -side
    ceiling = rng.uniform(2800.0, 3200.0)
    cx = 0.5 * (walls[0] - walls[1])
    cy = 0.5 * (walls[2] - walls[3])
    hx, hy = 0.5 * (walls[0] + walls[1]), 0.5 * (walls[2] + walls[3])
    centre = knee_foot + cx * along + cy * side
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) * [hx, hy]
    fl = centre + corners @ np.stack([along, side])
    floor = make_mesh(fl, [[0, 2, 1], [0, 3, 2]], "floor")
    top = fl + ceiling * up
    V = np.concatenate([fl, top])
    tris = []
    for i in range(4):
        a, b = i, (i + 1) % 4
        tris += [[a, b, 4 + b], [a, 4 + b, 4 + a]]
    tris += [[4, 5, 6], [4, 6, 7]]
    room = make_mesh(V, tris, "walls")
    parts = [SceneMesh(floor, LABELS["background"], "floor", "floor"),
             SceneMesh(room, LABELS["background"], "wall", "walls")]
    items = []

    def spot():
        for _ in range(20):
            r, a = rng.uniform(*equipment_distance_mm), rng.uniform(0, 2 * np.pi)
            p = knee_foot + r * (np.cos(a) * along + np.sin(a) * side)
            rel = p - centre
            if abs(rel @ along) < hx - 400 and abs(rel @ side) < hy - 400:
                return p, a
        return knee_foot + equipment_distance_mm[0] * side, np.pi / 2

    def yaw(a):
        return np.stack([np.cos(a) * along + np.sin(a) * side, -np.sin(a) * along + np.cos(a) * side, up], 1)

    p, a = spot()
    items.append((box(p + 700 * up, yaw(a), [330, 300, 700], "anaesthesia_machine"), "equipment"))
    items.append((box(p + 1550 * up + 100 * yaw(a)[:, 1], yaw(a), [260, 40, 180], "anaesthesia_monitor"), "equipment"))
    p, a = spot()
    items.append((box(p + 430 * up, yaw(a), [700, 350, 430], "back_table"), "equipment"))
    items.append((box(p + 880 * up, yaw(a), [760, 410, 20], "back_table_drape"), drape_material))
    p, a = spot()
    tray_h = floor_h + rng.uniform(100, 250)
    items.append((box(p + tray_h * up, yaw(a), [250, 180, 12], "mayo_tray"), "metal"))
    items.append((cylinder(p, p + tray_h * up, 18, 10, "mayo_pole"), "metal"))
    p, a = spot()
    items.append((cylinder(p, p + 2000 * up, 12, 8, "iv_pole"), "metal"))
    items.append((box(p + 1850 * up + 60 * yaw(a)[:, 0], yaw(a), [60, 30, 100], "iv_bag"), "plastic"))
    p, a = spot()
    items.append((box(p + 650 * up, yaw(a), [300, 250, 650], "monitor_cart"), "equipment"))
    lamp = knee_foot + rng.uniform(-600, 600) * along + rng.uniform(-600, 600) * side + (ceiling - 900) * up
    items.append((cylinder(lamp, lamp + 120 * up, 320, 16, "surgical_lamp"), "equipment"))
    items.append((cylinder(lamp + 120 * up, knee_foot + ceiling * up, 30, 8, "lamp_arm"), "equipment"))
    for m, mat in items:
        parts.append(SceneMesh(m, LABELS["instrument"] if mat == "metal" else LABELS["background"], mat, m.name))
    return parts

"""A D415 frame of a moving scene: rolling shutter, exposure blur, the depth-to-colour time offset, and the leg posed by groups.

The models, which ``capture.capture_moving_frame`` composes into a frame record.

Time of a frame. A frame's ``timestamp_s`` t is the mid-exposure of the colour image's centre
row; its ground truth (``T_cam_femur`` ...) is the pose at t. Both D415 imagers are rolling
shutter (the colour sensor and the two depth imagers are OmniVision OV2740s; the D435's depth
imagers are the global-shutter ones): row v of an image of height H is exposed about

    t_row(v) = t0 + (v - (H - 1) / 2) * readout / H,      t0 = t (colour), t + offset (depth),

``readout`` the sensor's top-to-bottom readout time and ``offset`` the depth frame's timestamp
against the colour one (the two streams are matched by timestamps, not exposed together). A
view is rendered in row bands (``bands``), each with the poses at its centre row's time (the
band's own rows differ by at most readout / (2 bands)).

Exposure blur. Over an exposure e each surface point moves in the image by its smear
s = p(t_row + e / 2) - p(t_row - e / 2) (its group's rigid motion and the camera's, projected);
the blurred colour image is the mean of the sharp one sampled along the smear,
I_e(u) = mean_k I(u + f_k s), f_k evenly spaced in [-1/2, 1/2] (the smear of the point seen at
u stands for that of its neighbours; a still background is not smeared by a moving edge in
front of it). Depth: the stereo matcher sees the depth imagers' blurred images; a pixel whose
smear crosses a depth edge (depth along the smear spanning more than ``depth_smear_edge_mm``)
does not match (invalid).

Depth against colour. The point map holds the depth frame's surface (at depth-row times) along
the colour pixels' rays (``rs.align``'s result): the colour camera's geometry is rendered once
more at the depth rows' times, and the D415 measurement re-sampled onto it; labels and colour
are those of the colour image's times. A surface moving at speed v along the line of sight is
thus off by v * offset in depth, and a lateral motion moves depth edges against colour edges.

Leg groups (``part_group``). In the hand-held protocol only the leg moves: the table, the drape
sheet and the rig's posts and cradle ("world") stay at ``FrameMotion.T_world_rest`` while the
rest of the scene (the leg) moves with ``T_world_femur``. The leg is rebuilt once per frame at
the frame time's flexion: the tibia, fibula, shin drape ("tibia") and the patella ("patella")
moved by their assembly poses at that flexion (``T_femur_bone`` of the knee assembled on a
2.5 deg grid, interpolated), the skin and wound walls ("knee") blended between femur and tibia
(linear blend skinning over +-``KNEE_BLEND_MM`` about the knee's bisector plane). Within a
frame the flexion is held (it changes by < 1 deg per frame); the rolling shutter's bands take
the femur and camera poses at their own times. Unknown part names move with the femur.
"""

from __future__ import annotations

import dataclasses
import weakref

import numpy as np

from mreg.geometry import se3_np
from mreg.sim.props import ROOM_PART_NAMES
from mreg.sim.render import GroupedRaycaster, SceneRaycaster, camera_grid, render_view


class MotionEffectsError(ValueError):
    """Bad motion-effects settings or frame motion."""


GROUPS = ("femur", "world", "tibia", "patella", "knee")  # how a part moves (part_group)
WORLD_PARTS = frozenset({"table", "drape_sheet", "hip_post", "hip_base", "shin_cradle", "shin_post", *ROOM_PART_NAMES})
TIBIA_PREFIXES = ("tibia", "fibula", "drape_shin")
PATELLA_PREFIXES = ("patella",)
SKINNED_PREFIXES = ("skin", "wound_")
KNEE_BLEND_MM = 50.0  # half-width of the skin's blend between thigh and shank
FLEXION_GRID_DEG = 2.5  # spacing of the knee assemblies the tibia / patella poses are interpolated between
_OFFSET_STREAM = 1801  # the per-session draw of the depth-colour offset: rng([seed, session, 1801])


def part_group(name):
    """The group (one of GROUPS) a scene part moves with, by its name; unknown parts move with the femur."""
    if name in WORLD_PARTS:
        return "world"
    if name.startswith(TIBIA_PREFIXES):
        return "tibia"
    if name.startswith(PATELLA_PREFIXES):
        return "patella"
    if name.startswith(SKINNED_PREFIXES):
        return "knee"
    return "femur"


@dataclasses.dataclass(frozen=True)
class MotionEffects:
    """A capture session's motion-effect settings (``cfg.camera.motion``), times in s."""

    enabled: bool = False
    colour_readout_s: float = 0.0
    depth_readout_s: float = 0.0
    colour_exposure_s: float = 0.0
    depth_exposure_s: float = 0.0
    depth_colour_offset_s: float = 0.0  # the capture session's draw
    bands: int = 1
    blur_samples_max: int = 9
    depth_smear_edge_mm: float = 10.0


def motion_effects_config(block, seed, session):
    """MotionEffects of a capture session from ``cfg.camera.motion`` (the depth-colour offset drawn per session)."""
    lo, hi = (float(x) for x in block.depth_colour_offset_ms)
    vals = dict(readout_colour=block.colour_readout_ms, readout_depth=block.depth_readout_ms,
                exposure_colour=block.colour_exposure_ms, exposure_depth=block.depth_exposure_ms)
    if any(float(v) < 0 for v in vals.values()) or not lo <= hi:
        raise MotionEffectsError(f"camera.motion: readout and exposure times must be >= 0 and the offset range (lo, hi) "
                                 f"with lo <= hi, got {vals}, ({lo}, {hi})")
    if int(block.bands) < 1 or int(block.blur_samples_max) < 2 or float(block.depth_smear_edge_mm) <= 0:
        raise MotionEffectsError(f"camera.motion: bands >= 1, blur_samples_max >= 2 and depth_smear_edge_mm > 0, got "
                                 f"{block.bands}, {block.blur_samples_max}, {block.depth_smear_edge_mm}")
    offset_ms = np.random.default_rng([int(seed), int(session), _OFFSET_STREAM]).uniform(lo, hi)
    return MotionEffects(enabled=bool(block.enabled), colour_readout_s=float(block.colour_readout_ms) / 1e3,
                         depth_readout_s=float(block.depth_readout_ms) / 1e3,
                         colour_exposure_s=float(block.colour_exposure_ms) / 1e3,
                         depth_exposure_s=float(block.depth_exposure_ms) / 1e3,
                         depth_colour_offset_s=float(offset_ms) / 1e3, bands=int(block.bands),
                         blur_samples_max=int(block.blur_samples_max),
                         depth_smear_edge_mm=float(block.depth_smear_edge_mm))


@dataclasses.dataclass(frozen=True, eq=False)
class FrameMotion:
    """The motion a frame is captured in: ``pose_at(t) -> (T_world_cam, T_world_femur, flexion_deg)`` at any time t (s).

    ``leg_only``: the world-fixed parts (``WORLD_PARTS``) stay at ``T_world_rest`` (the femur's pose
    the scene was built in) while the leg moves; False: the whole scene moves with the femur.
    """

    pose_at: object
    leg_only: bool = True
    T_world_rest: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(4))


def row_times(t0, readout_s, height, rows):
    """Exposure mid-times (s) of image rows (array) of a rolling-shutter image ``height`` rows tall."""
    return t0 + (np.asarray(rows, np.float64) - (height - 1) / 2.0) * (readout_s / height)


# ----------------------------------------------------------------------------- the leg in groups


class LegRig:
    """A bench's scene as two posed groups: the world-fixed parts and the leg at a flexion (``raycaster``); one per bench (``leg_rig``)."""

    def __init__(self, bench):
        from mreg.sim.leg import leg_axes

        self.bench = bench
        knee = bench.knee
        self.flexion0_deg = float(knee.flexion_deg)
        ax = leg_axes(knee)
        normal = ax.thigh_up + ax.shin_up
        normal = normal / np.linalg.norm(normal)
        self._leg = []  # (SceneMesh, group name, tibia vertex weights or None), the leg's parts
        world = []
        for p in bench.parts:
            g = part_group(p.name)
            if g == "world":
                world.append(p)
                continue
            w = None
            if g == "knee":
                h = (np.asarray(p.mesh.vertices, np.float64) - ax.pivot) @ normal  # > 0 towards the hip
                q = np.clip((KNEE_BLEND_MM - h) / (2 * KNEE_BLEND_MM), 0.0, 1.0)
                w = q * q * (3 - 2 * q)  # 0 on the thigh, 1 on the shank
            self._leg.append((p, g, w))
        self._world = SceneRaycaster(world) if world else None
        self._bone_poses = {}  # flexion -> T_femur_bone dict (grid nodes and recent flexions)
        self._leg_rc = {}  # flexion -> SceneRaycaster of the leg
        self._plain = None

    def plain(self):
        """All parts in one SceneRaycaster (``capture.raycaster_for``'s scene), for a scene posed by one pose."""
        if self._plain is None:
            self._plain = SceneRaycaster(self.bench.parts)
        return self._plain

    def _assembly(self, flexion_deg):
        key = round(float(flexion_deg), 6)
        if key not in self._bone_poses:
            if key == round(self.flexion0_deg, 6):
                self._bone_poses[key] = self.bench.knee.T_femur_bone
            else:
                if self.bench.knee_at is None:
                    raise MotionEffectsError("the bench has no knee_at: it cannot assemble the knee at another flexion")
                self._bone_poses[key] = self.bench.knee_at(flexion_deg=float(flexion_deg)).T_femur_bone
        return self._bone_poses[key]

    def T_femur_bone(self, flexion_deg):
        """dict bone -> (4, 4) pose in the femur frame at a flexion (the assembly's, interpolated on the grid)."""
        theta = float(flexion_deg)
        if theta == self.flexion0_deg:
            return self.bench.knee.T_femur_bone
        from mreg.sim.anatomy import FLEXION_RANGE_DEG

        lo, hi = FLEXION_RANGE_DEG
        if not lo <= theta <= hi:
            raise MotionEffectsError(f"flexion {theta} deg is outside the knee's range {lo:g}-{hi:g} deg")
        k0 = np.floor((theta - self.flexion0_deg) / FLEXION_GRID_DEG)
        th_a = float(np.clip(self.flexion0_deg + k0 * FLEXION_GRID_DEG, lo, hi))
        th_b = float(np.clip(self.flexion0_deg + (k0 + 1) * FLEXION_GRID_DEG, lo, hi))
        a = self._assembly(th_a)
        alpha = 0.0 if th_b == th_a else (theta - th_a) / (th_b - th_a)
        if alpha == 0.0:
            return a
        b = self._assembly(th_b)
        return {n: se3_np.interpolate(a[n], b[n], alpha) for n in a}

    def deltas(self, flexion_deg):
        """dict group -> femur-frame motion of that group from the session's flexion to this one (tibia, patella)."""
        if float(flexion_deg) == self.flexion0_deg:
            return {"tibia": np.eye(4), "patella": np.eye(4)}
        T0, T = self.bench.knee.T_femur_bone, self.T_femur_bone(flexion_deg)
        return {"tibia": T["tibia"] @ se3_np.inverse(T0["tibia"]), "patella": T["patella"] @ se3_np.inverse(T0["patella"])}

    def _leg_member(self, flexion_deg):
        key = float(flexion_deg)
        rc = self._leg_rc.get(key)
        if rc is None:
            parts = [p for p, _, _ in self._leg]
            if key != self.flexion0_deg:
                D = self.deltas(key)
                parts = []
                for p, g, w in self._leg:
                    V = np.asarray(p.mesh.vertices, np.float64)
                    if g in D:
                        V = V @ D[g][:3, :3].T + D[g][:3, 3]
                    elif w is not None:  # linear blend skinning between the femur and the tibia
                        V = V + w[:, None] * (V @ (D["tibia"][:3, :3] - np.eye(3)).T + D["tibia"][:3, 3])
                    parts.append(dataclasses.replace(p, mesh=dataclasses.replace(p.mesh, vertices=V)))
            rc = SceneRaycaster(parts)
            if len(self._leg_rc) >= 2:
                self._leg_rc.clear()
            self._leg_rc[key] = rc
        return rc

    def raycaster(self, flexion_deg):
        """A GroupedRaycaster (members: the leg at ``flexion_deg``, then the world-fixed parts), unposed."""
        members = [self._leg_member(flexion_deg)] + ([self._world] if self._world is not None else [])
        grc = GroupedRaycaster(members)
        grc.group_names = ("leg", "world")[:len(members)]
        grc.geometry_group = np.array([g for g, m in enumerate(members) for _ in m.parts] + [-1], np.int64)
        return grc

    @staticmethod
    def group_poses(T_world_femur, motion):
        """dict group -> T_world_group at a femur pose."""
        T_wf = np.asarray(T_world_femur, np.float64)
        return {"leg": T_wf, "world": np.asarray(motion.T_world_rest, np.float64) if motion.leg_only else T_wf}

    def single_pose(self, T_world_femur, flexion_deg, motion):
        """True when one pose places every part as the bench built them (``capture.raycaster_for``'s scene)."""
        poses = self.group_poses(T_world_femur, motion)
        return float(flexion_deg) == self.flexion0_deg and np.array_equal(poses["leg"], poses["world"])

    def posed(self, grc, T_world_femur, motion):
        poses = self.group_poses(T_world_femur, motion)
        return grc.posed_groups([poses[g] for g in grc.group_names])


_RIGS = weakref.WeakKeyDictionary()


def leg_rig(bench):
    """The bench's LegRig (built on first use)."""
    rig = _RIGS.get(bench)
    if rig is None:
        rig = _RIGS[bench] = LegRig(bench)
    return rig


def raycaster_at(bench, motion, t):
    """The bench's scene posed at time t of ``motion`` (a SceneRaycaster when one pose places every part)."""
    rig = leg_rig(bench)
    _, T_wf, flex = motion.pose_at(float(t))
    if rig.single_pose(T_wf, flex, motion):
        return rig.plain().posed(np.asarray(T_wf, np.float64))
    return rig.posed(rig.raycaster(flex), T_wf, motion)


# ----------------------------------------------------------------------------- rolling shutter and blur


def _band_edges(height, bands):
    """Row edges (bands + 1,) of ``bands`` row bands, on multiples of 4 rows (the adaptive cast's lattice)."""
    e = np.unique(np.clip(np.round(np.linspace(0, height / 4.0, bands + 1)) * 4, 0, height).astype(int))
    e[-1] = height
    return e


def render_rolling(rig, grc, motion, time_of_rows, K, T_cam_view, width, height, fields, bands, adaptive):
    """A rolling-shutter view: ``render_view`` dict stitched from row bands, each rendered with the poses at its centre row's time.

    ``time_of_rows(rows) -> times`` (s); ``T_cam_view`` the view's pose in the moving camera's
    frame (the depth imager: ``T_colour_depth``). Adds ``band_edges`` (B + 1,) and
    ``band_times_s`` (B,). K, T_world_cam and T_world_scene are those of the band holding the
    image's centre row.
    """
    edges = _band_edges(int(height), int(bands))
    views, times = [], []
    for r0, r1 in zip(edges[:-1], edges[1:]):
        t = float(time_of_rows(np.array([(r0 + r1 - 1) / 2.0]))[0])
        T_wc, T_wf, _ = motion.pose_at(t)
        Kb = np.array(K, np.float64)
        Kb[1, 2] -= r0
        rc = rig.posed(grc, T_wf, motion)
        views.append(render_view(rc, Kb, np.asarray(T_wc, np.float64) @ T_cam_view, width, int(r1 - r0), fields=fields,
                                 adaptive=adaptive))
        times.append(t)
    centre = int(np.searchsorted(edges, (height - 1) / 2.0, side="right") - 1)
    out = {k: np.concatenate([v[k] for v in views], 0) for k, a in views[0].items() if isinstance(a, np.ndarray)
           and a.ndim >= 2 and a.shape[0] == views[0]["hit"].shape[0] and k not in ("K", "T_world_cam", "T_world_scene")}
    out.update(K=np.array(K, np.float64), T_world_cam=views[centre]["T_world_cam"], T_world_scene=views[centre]["T_world_scene"],
               band_edges=edges, band_times_s=np.asarray(times))
    return out


def _moved_points(rig, grc, motion, view, T_cam_view, band_target_times):
    """Yield (rows v, columns u, P (4, N) view-frame points at their band's time, [M (4, 4) per target]) per band and group.

    ``band_target_times(t_band) -> list of times``; M maps a point of the pixel's group from
    the band's time to a target time: T_view_world(t') T_world_group(t') T_group_world(t) T_world_view(t).
    """
    H, W = view["hit"].shape
    K = view["K"]
    xn, yn = camera_grid(K, W, H)
    group = np.take(grc.geometry_group, view["geometry_id"], mode="clip")
    group[~view["hit"]] = -1
    edges, times = view["band_edges"], view["band_times_s"]

    def cam_and_groups(t):
        T_wc, T_wf, _ = motion.pose_at(t)
        poses = rig.group_poses(T_wf, motion)
        return np.asarray(T_wc, np.float64) @ T_cam_view, [poses[g] for g in grc.group_names]

    for r0, r1, t in zip(edges[:-1], edges[1:], times):
        T_wv, T_wg = cam_and_groups(t)
        targets = [cam_and_groups(s) for s in band_target_times(t)]
        gb = group[r0:r1]
        z = view["depth_mm"][r0:r1]
        for g in range(len(grc.group_names)):
            v, u = np.nonzero(gb == g)
            if not len(v):
                continue
            zz = z[v, u].astype(np.float64)
            P = np.stack([xn[u] * zz, yn[v + r0] * zz, zz, np.ones(len(u))], 0)
            Ms = [se3_np.inverse(T_wv_e) @ T_wg_e[g] @ se3_np.inverse(T_wg[g]) @ T_wv for T_wv_e, T_wg_e in targets]
            yield v + r0, u, P, Ms


def smear_px(rig, grc, motion, view, T_cam_view, exposure_s):
    """(su, sv) (H, W) float32: each pixel's image displacement over the exposure (0 on a miss or a still point)."""
    H, W = view["hit"].shape
    su, sv = np.zeros((H, W), np.float32), np.zeros((H, W), np.float32)
    if exposure_s <= 0:
        return su, sv
    K = view["K"]
    ends = lambda t: [t - exposure_s / 2, t + exposure_s / 2]
    for v, u, P, (M0, M1) in _moved_points(rig, grc, motion, view, T_cam_view, ends):
        Q0, Q1 = M0 @ P, M1 @ P
        su[v, u] = K[0, 0] * (Q1[0] / Q1[2] - Q0[0] / Q0[2])
        sv[v, u] = K[1, 1] * (Q1[1] / Q1[2] - Q0[1] / Q0[2])
    return su, sv


def depth_along_rays_at(rig, grc, motion, view, time_of_rows):
    """(H, W) float32 z of each pixel's surface, moved to the time ``time_of_rows`` gives its row, along the pixel's ray.

    Each hit pixel's surface is taken as its tangent plane (point and ``normal_cam``) moved
    rigidly with its group; where the moved plane is seen edge-on the depth is kept.
    """
    H, W = view["hit"].shape
    out = view["depth_mm"].copy()
    xn, yn = camera_grid(view["K"], W, H)
    edges = view["band_edges"]
    centre_time = {}
    for r0, r1 in zip(edges[:-1], edges[1:]):
        centre_time[r0] = float(time_of_rows(np.array([(r0 + r1 - 1) / 2.0]))[0])
    band_of = dict(zip(view["band_times_s"], edges[:-1]))
    target = lambda t: [centre_time[band_of[t]]]
    for v, u, P, (M,) in _moved_points(rig, grc, motion, view, np.eye(4), target):
        Q = M @ P
        n = view["normal_cam"][v, u].astype(np.float64).T
        n = M[:3, :3] @ n
        d = np.stack([xn[u], yn[v], np.ones(len(u))], 0).astype(np.float64)
        den = np.sum(n * d, 0)
        num = np.sum(n * Q[:3], 0)
        ok = np.abs(den) > 1e-3
        out[v[ok], u[ok]] = (num[ok] / den[ok]).astype(np.float32)
    return out


def _samples(su, sv, max_samples):
    n = float(np.sqrt(np.max(su * su + sv * sv, initial=0.0)))
    return int(np.clip(np.ceil(n) + 1, 2, max_samples))


def blur_along(image, su, sv, max_samples, min_px=0.05):
    """``image`` (H, W[, C]) averaged along each pixel's smear (su, sv) px; pixels smeared < ``min_px`` unchanged."""
    import cv2

    moving = su * su + sv * sv >= min_px * min_px
    if not moving.any():
        return image
    H, W = su.shape
    n = _samples(su, sv, max_samples)
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    src = image.astype(np.float32)
    acc = np.zeros(src.shape, np.float32)
    for f in np.linspace(-0.5, 0.5, n, dtype=np.float32):
        acc += cv2.remap(src, uu + f * su, vv + f * sv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    acc /= np.float32(n)
    if np.issubdtype(image.dtype, np.integer):
        acc = np.clip(np.rint(acc), np.iinfo(image.dtype).min, np.iinfo(image.dtype).max)
    out = image.copy()
    mask = moving if image.ndim == 2 else moving[..., None].repeat(image.shape[2], -1)
    np.copyto(out, acc.astype(image.dtype), where=mask)
    return out


def smear_edge_mask(depth_mm, su, sv, max_samples, edge_mm, min_px=0.5):
    """(H, W) bool: pixels whose smear crosses a depth edge (depth along it, nearest pixels, spans > ``edge_mm``; a miss counts as 0)."""
    import cv2

    moving = su * su + sv * sv >= min_px * min_px
    out = np.zeros(su.shape, bool)
    if not moving.any():
        return out
    H, W = su.shape
    n = _samples(su, sv, max_samples)
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    z = np.asarray(depth_mm, np.float32)
    lo, hi = z.copy(), z.copy()
    for f in np.linspace(-0.5, 0.5, n, dtype=np.float32):
        s = cv2.remap(z, uu + f * su, vv + f * sv, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
        np.minimum(lo, s, out=lo)
        np.maximum(hi, s, out=hi)
    return moving & (hi - lo > np.float32(edge_mm))


def world_texture_view(rig, grc, motion, view):
    """``view`` as the shader must see the world-fixed parts (texture and blood in their own frame), or None.

    The shader places textures in the scene frame (the femur's); the world-fixed parts take
    ``T_world_rest`` instead, with normals in that frame (from ``normal_cam``: the shader uses
    their axis only). None when no world part is posed apart from the femur.
    """
    if "world" not in grc.group_names or not motion.leg_only:
        return None
    T_rest = np.asarray(motion.T_world_rest, np.float64)
    if np.array_equal(T_rest, np.asarray(view["T_world_scene"], np.float64)):
        return None
    R = (se3_np.inverse(T_rest) @ np.asarray(view["T_world_cam"], np.float64))[:3, :3].astype(np.float32)
    n = view["normal_cam"]
    normal_rest = np.stack([n[..., 0] * R[i, 0] + n[..., 1] * R[i, 1] + n[..., 2] * R[i, 2] for i in range(3)], -1)
    return dict(view, T_world_scene=T_rest, normal_scene=normal_rest)

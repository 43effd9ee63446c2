"""The surgical scene around an assembled knee, as labelled triangle meshes in the femur frame.

``build_scene(knee, exposure=...)`` returns a list of ``SceneMesh`` (mesh in mm in
the **femur** frame, ground-truth class, material name): the posed bones (the
articular surfaces split off as cartilage), a closed soft-tissue envelope around
thigh, knee and shin that follows the tibia with flexion, an anterior incision
whose size is set by ``exposure`` with skin/fat/muscle wound walls running down
to the bone, tissue remnants on the bone near the wound rim, retractors hooking
the wound edges, drapes, the table and the rig (hip ball-joint fixture and a shin
holder). Every part is built procedurally from parametric surfaces on grids.
With ``clutter`` (the ``scene`` config block) on, ``mreg.sim.props`` adds the clutter of a
real arthroplasty: retractors of several shapes, gloved hands, the femur marker, sponges,
suction, menisci, fat pad, drapes of several colours and the operating room.
The caller poses the whole scene with one ``T_world_femur``.

The leg's axes, envelope, incision and wound are built in ``mreg.sim.leg``, the procedural meshes
in ``mreg.sim.mesh_primitives``; materials, ``SceneMesh`` and ``SceneError`` are ``mreg.sim.scene_parts``. The scene's geometry is described in data_specs/scene.md.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mreg.geometry.se3_np import unit
from mreg.io.frames import LABELS
from mreg.io.mesh import raycasting_scene
from mreg.sim.leg import (build_envelope, envelope_mesh, leg_axes, make_incision, posed_bone_meshes,
                          widen_incision_to, wound_walls)
from mreg.sim.mesh_primitives import (box, concat_meshes, cylinder, grid_triangles, make_mesh, polyline_spline, ray_hits,
                                      smooth_noise, sphere, sweep_rect)
from mreg.sim.scene_parts import BONE_LABELS, DRAPE_MATERIALS, SceneError, SceneMesh

# --------------------------------------------------------------------------- remnants


def _remnants(femur, rim_bottom, rng, n_patches=8):
    """Thin tissue patches conforming to the femur near the wound's bottom loop.

    Each patch is the femur's surface within 5-12 mm of a seed point (subdivided once), lifted
    along the vertex normals by a dome of 0.8-2.5 mm height.
    """
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.array(femur.vertices, np.float64)), o3d.utility.Vector3iVector(np.array(femur.triangles, np.int32)))
    m.compute_vertex_normals()
    V, F = femur.vertices, femur.triangles
    nrm = np.asarray(m.vertex_normals)
    # Seeds: femur vertices near the bottom loop (where the wound wall meets the bone).
    from scipy.spatial import cKDTree

    tree = cKDTree(rim_bottom)
    dist, _ = tree.query(V)
    cand = np.flatnonzero(dist < 6.0)
    if len(cand) == 0:
        return []
    seeds = rng.choice(cand, size=min(n_patches, len(cand)), replace=False)
    patches = []
    for k, i in enumerate(seeds):
        rho = rng.uniform(5.0, 12.0)
        h = rng.uniform(0.8, 2.5)
        dv = np.linalg.norm(V - V[i], axis=1)
        inside = dv < rho
        ftri = F[np.all(inside[F], axis=1)]
        if len(ftri) < 2:
            continue
        used = np.unique(ftri)
        remap = -np.ones(len(V), int)
        remap[used] = np.arange(len(used))
        pm = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.array(V[used], np.float64)), o3d.utility.Vector3iVector(np.array(remap[ftri], np.int32)))
        pm.vertex_normals = o3d.utility.Vector3dVector(np.array(nrm[used], np.float64))
        pm = pm.subdivide_midpoint(1)
        pv, pn = np.asarray(pm.vertices), unit(np.asarray(pm.vertex_normals))
        q = np.clip(np.linalg.norm(pv - V[i], axis=1) / rho, 0, 1)
        lift = 0.3 + h * (1 - q**2) ** 2 * (1 + 0.25 * rng.standard_normal(len(pv)))
        patches.append(make_mesh(pv + lift[:, None] * pn, np.asarray(pm.triangles), f"remnant_{k}"))
    return patches


# --------------------------------------------------------------------------- retractors


def _retractor(P0, e, Pb, to_c, rng, name):
    """A Hohmann-style retractor: blade down the wound wall with a hooked tip, bent over the rim, handle outwards."""
    out = -to_c
    wall = unit(Pb - P0)
    deep = P0 + 0.85 * (Pb - P0)
    ctrl = [
        deep + 3.0 * to_c + 3.0 * wall,  # hooked tip, over the bone edge
        deep + 2.5 * to_c,
        P0 + 0.45 * (Pb - P0) + 2.5 * to_c,
        P0 + 2.5 * to_c + 2.0 * e,
        P0 + 10.0 * out + 7.0 * e,
        P0 + 45.0 * out + 28.0 * e,
        P0 + (95.0 + rng.uniform(-10, 10)) * out + (60.0 + rng.uniform(-10, 15)) * e,
    ]
    path = polyline_spline(ctrl, 44)
    width_dir = np.cross(e, out)[None].repeat(len(path), 0)
    frac = np.linspace(0, 1, len(path))
    widths = np.interp(frac, [0, 0.03, 0.45, 0.6, 1], [14.0, 20.0, 20.0, 13.0, 13.0])
    thicks = np.interp(frac, [0, 0.45, 0.6, 1], [1.4, 1.6, 3.0, 3.0])
    blade = sweep_rect(path, width_dir, widths, thicks, name)
    grip_dir = unit(path[-1] - path[-4])
    grip = cylinder(path[-1] - 5 * grip_dir, path[-1] + 80 * grip_dir, 9.0, 20, name + "_grip")
    return concat_meshes([blade, grip], name)


# --------------------------------------------------------------------------- drapes, table, rig


def _drape_sleeve(env, s_range, rng, gap=5.0, name="drape"):
    """A wavy open tube of drape over the envelope for s in s_range (with folds)."""
    lo, hi = s_range
    if hi - lo < 10:
        return None
    s = np.linspace(lo, hi, max(3, int((hi - lo) / 8)))
    A = 96
    theta = np.linspace(0, 2 * np.pi, A, endpoint=False)
    ss, tt = np.meshgrid(s, theta, indexing="ij")
    P, e = env.point_at(ss, tt)
    folds = 3.0 * np.sin(9 * tt + 0.03 * ss + rng.uniform(0, 6.3)) * (0.5 + 0.5 * np.sin(0.02 * ss + rng.uniform(0, 6.3)))
    folds = folds + 2.0 * smooth_noise(rng, ss.shape, (2.0, 3.0), wrap_axes=(1,))
    P = P + (gap + np.abs(folds))[..., None] * e
    return make_mesh(P.reshape(-1, 3), grid_triangles(len(s), A, wrap_cols=True), name)


def _table_and_sheet(env, ax, rng):
    """Table box under the leg and a wavy drape sheet on it. Returns (table, sheet, table_top_point)."""
    P = env.points().reshape(-1, 3)
    up = ax.up
    along = unit(ax.thigh_up - (ax.thigh_up @ up) * up)
    side = np.cross(up, along)
    h = float(np.min(P @ up)) - 2.0
    proj = P @ along
    lo, hi = float(proj.min()) - 150.0, float(proj.max()) + 150.0
    cen_side = float(np.mean(P @ side))
    top_c = h * up + (lo + hi) / 2 * along + cen_side * side
    axes = np.stack([along, side, up], 1)
    table = box(top_c - 20.0 * up - 4.0 * up, axes, [(hi - lo) / 2, 300.0, 20.0], "table")
    # Sheet: height field over the table top, a little above it, hanging over the sides. Its
    # waves are some 35 mm wide and more, so ~18 x 23 mm cells render them to < 0.1 mm (a finer
    # grid only costs rays: every triangle edge in view makes the adaptive cast cast); 10 mm
    # cells where it folds over the table's edges.
    nu = 60
    u = np.linspace(lo, hi, nu)
    edge = np.linspace(300.0, 340.0, 5)[1:]
    v = np.concatenate([-edge[::-1], np.linspace(-300.0, 300.0, 27), edge])
    nv = len(v)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    z = 1.5 + 4.0 * (1 + smooth_noise(rng, uu.shape, (2.0, 1.5))) + 3.0 * np.sin(uu / 37.0 + rng.uniform(0, 6)) * np.cos(vv / 53.0)
    z = np.maximum(z, 0.5)
    over = np.clip(np.abs(vv) - 300.0, 0, None)
    z = z - 6.0 * over  # hangs down over the table edges
    pts = top_c[None, None] + (uu - (lo + hi) / 2)[..., None] * along + vv[..., None] * side + z[..., None] * up
    sheet = make_mesh(pts.reshape(-1, 3), grid_triangles(nu, nv), "drape_sheet")
    return table, sheet, top_c


def _rig(env, ax, table_top, rng):
    """Hip ball-joint fixture at the proximal end and a shin holder, standing on the table."""
    up = ax.up
    h_table = float(table_top @ up)
    parts = []
    # Cup over the proximal end of the thigh, a ball on a stem, a post down to the table.
    c_top, T_top, r_top = env.centre[-1], env.tangent[-1], float(env.radius[-1].mean())
    cup = sphere(c_top, r_top * 0.95 + 8.0, 28, "hip_cup")
    v = cup.vertices
    keep_v = (v - c_top) @ T_top > -0.15 * r_top
    tri = cup.triangles[np.all(keep_v[cup.triangles], 1)]
    parts.append(dataclasses.replace(cup, triangles=tri))
    ball_c = c_top + (r_top + 35.0) * T_top
    parts.append(cylinder(c_top + r_top * 0.8 * T_top, ball_c, 10.0, 20, "hip_stem"))
    parts.append(sphere(ball_c, 24.0, 20, "hip_ball"))
    socket = ball_c + 10.0 * T_top
    foot = socket - (socket @ up - h_table) * up
    parts.append(cylinder(ball_c, foot, 14.0, 20, "hip_post"))
    parts.append(box(foot + 6.0 * up, np.stack([T_top - (T_top @ up) * up + 1e-9, np.cross(up, unit(T_top - (T_top @ up) * up + 1e-9)), up], 1)
                      if abs(T_top @ up) < 0.99 else np.eye(3), [60.0, 60.0, 6.0], "hip_base"))
    # Shin holder: a cradle (half tube) under the distal shin on a post.
    s_h = ax.ankle_s + 70.0
    cen, n, b = env.frame_at(np.array([s_h]))
    cen = cen[0]
    th = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    ss = np.linspace(s_h - 30, s_h + 30, 6)
    SS, TT = np.meshgrid(ss, th, indexing="ij")
    P, e = env.point_at(SS, TT)
    below = np.sum(e * up, -1) < -0.2
    P = P + 4.0 * e
    grid = grid_triangles(len(ss), len(th), wrap_cols=True)
    keep = np.all(below.reshape(-1)[grid], 1)
    if np.any(keep):
        parts.append(make_mesh(P.reshape(-1, 3), grid[keep], "shin_cradle"))
        low = P.reshape(-1, 3)[np.argmin(P.reshape(-1, 3) @ up)]
        parts.append(cylinder(low, low - (low @ up - h_table) * up, 10.0, 16, "shin_post"))
    return parts


# --------------------------------------------------------------------------- cartilage split


def _split_articular(mesh, ax, bone):
    """(bone part, cartilage part) of a femur or tibia: the articular surfaces are cartilage."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.array(mesh.vertices, np.float64)), o3d.utility.Vector3iVector(np.array(mesh.triangles, np.int32)))
    m.compute_triangle_normals()
    fn = np.asarray(m.triangle_normals)
    fc = mesh.vertices[mesh.triangles].mean(1)
    if bone == "femur":
        h = (fc - ax.pivot) @ ax.thigh_up
        h0 = float(np.min((mesh.vertices - ax.pivot) @ ax.thigh_up))
        art = ((h - h0) < 48.0) & (np.abs(fn @ ax.lateral) < 0.55) & ~((fn @ ax.thigh_up > 0.5))
        # The anterior trochlea stops ~45 mm above the distal tip; posterior condyles ~40 mm.
        art &= ~((fn @ ax.thigh_anterior < -0.3) & ((h - h0) > 40.0))
    else:
        h = (fc - ax.shin_point) @ ax.shin_up
        h1 = float(np.max((mesh.vertices - ax.shin_point) @ ax.shin_up))
        art = ((h1 - h) < 8.0) & (fn @ ax.shin_up > 0.6)
    parts = []
    for sel, mat in ((~art, "bone"), (art, "cartilage")):
        if np.any(sel):
            parts.append((make_mesh(mesh.vertices, mesh.triangles[sel], f"{bone}_{mat}"), mat))
    return parts


# --------------------------------------------------------------------------- the scene


def build_scene(knee, *, exposure=0.7, n_retractors=2, remnants=True, seed=0, drapes=True, rig=True, table=True,
                retractors=True, clutter=None, clutter_key=(0, 0)):
    """The full surgical scene for a Knee, as a list of SceneMesh in the femur frame (mm).

    ``exposure`` in [0, 1] sets the incision (0: small window over the trochlea, 1: maximum
    exposure of the distal femur); ``n_retractors`` retractors hook the wound edges (medial and
    lateral first; -1: a number drawn in ``clutter.retractor_count_range``); ``remnants`` adds
    tissue patches on the femur near the rim; ``seed`` drives all random shape detail. About
    100-140k triangles in all.

    ``clutter``: None, or the ``scene`` config block (mreg/sim/defaults.py); with
    ``clutter.clutter`` on, the wound and room get the props of ``mreg.sim.props`` (retractors
    of several shapes, gloved hands, the femur marker, sponges, suction, menisci, fat pad, the
    patella's cartilage, a distally longer incision, drapes of several colours, the operating
    room), all drawn from ``np.random.default_rng([*clutter_key, 184])`` (``clutter_key`` =
    (config seed, capture session)); the parts of the tidy scene keep their order and come first.
    With ``clutter`` None or off (and ``n_retractors`` >= 0) the scene is exactly the tidy one.
    """
    if not 0.0 <= float(exposure) <= 1.0:
        raise SceneError(f"exposure must lie in [0, 1], got {exposure}")
    if int(n_retractors) < -1 or int(n_retractors) > 6:
        raise SceneError(f"n_retractors must be -1 (drawn) or 0..6, got {n_retractors}")
    if int(n_retractors) == -1 and clutter is None:
        raise SceneError("n_retractors = -1 draws the number from the scene config: pass clutter=cfg.scene")
    rng = np.random.default_rng(seed)
    prng = np.random.default_rng([int(k) for k in clutter_key] + [184])
    on = clutter is not None and bool(clutter.clutter)
    if int(n_retractors) == -1:
        lo, hi = (int(k) for k in clutter.retractor_count_range)
        if not 0 <= lo <= hi <= 6:
            raise SceneError(f"scene.retractor_count_range must be 0 <= low <= high <= 6, got {(lo, hi)}")
        n_retractors = int(prng.integers(lo, hi + 1))
    if on:
        from mreg.sim import props
    ax = leg_axes(knee)
    bones = posed_bone_meshes(knee)
    parts = []
    for name, mesh in bones.items():
        if name in ("femur", "tibia"):
            for sub, mat in _split_articular(mesh, ax, name):
                parts.append(SceneMesh(sub, BONE_LABELS[name], mat, sub.name))
        elif name == "patella" and on:
            for sub, mat in props.split_patella(mesh, np.asarray(knee.T_femur_bone["patella"])[:3, :3]):
                parts.append(SceneMesh(sub, BONE_LABELS[name], mat, sub.name))
        else:
            parts.append(SceneMesh(mesh, BONE_LABELS.get(name, LABELS["background"]), "bone", name))
    bone_scene = raycasting_scene(list(bones.values()))
    env = build_envelope(knee, bones, seed=int(rng.integers(1 << 31)))
    inc = make_incision(knee, env, float(exposure))
    if on:  # the arthrotomy runs on to the tibial tuberosity
        inc = dataclasses.replace(inc, s_lo=inc.s_lo - float(prng.uniform(*clutter.incision_distal_mm)))
        if bool(clutter.expose_patella) and "patella" in bones and getattr(knee, "patella", "") == "everted":
            inc = widen_incision_to(inc, env, np.asarray(knee.landmarks["patella_centre"], float), margin_mm=float(prng.uniform(*clutter.patella_margin_mm)))
    ss, tt = np.meshgrid(env.s, env.theta, indexing="ij")
    cut = inc.inside(ss, tt, env.radius)
    parts.append(SceneMesh(envelope_mesh(env, cut, "skin"), LABELS["soft_tissue"], "skin", "skin"))
    bands, P0, e, Pb, to_c, depth = wound_walls(env, inc, bone_scene, rng, exposure=float(exposure))
    for mat, mesh in bands.items():
        parts.append(SceneMesh(mesh, LABELS["soft_tissue"], mat, mesh.name))
    if remnants:
        # Loop points that lie on the femur.
        fscene = raycasting_scene([bones["femur"]])
        import open3d as o3d

        dist = fscene.compute_distance(o3d.core.Tensor(Pb.astype(np.float32))).numpy()
        on_femur = Pb[dist < 4.0]
        if len(on_femur):
            for patch in _remnants(bones["femur"], on_femur, rng, n_patches=6 + int(4 * exposure)):
                parts.append(SceneMesh(patch, LABELS["soft_tissue"], "remnant", patch.name))
    wound = grips = None
    if on:
        wound = props.make_wound(P0, e, Pb, to_c)
    if retractors and n_retractors > 0 and on:
        ret_parts, grips = props.retractors(wound, n_retractors, tuple(clutter.retractor_shapes),
                                            props.BoneClearance(bones.values()), prng)
        parts.extend(ret_parts)
    elif retractors and n_retractors > 0:
        n = len(P0)
        starts = [n // 4, 3 * n // 4, n // 2, 0, n // 8, 5 * n // 8][:n_retractors]
        for k, j in enumerate(starts):
            j = (j + int(rng.integers(-6, 7))) % n
            r = _retractor(P0[j], e[j], Pb[j], to_c[j], rng, f"retractor_{k}")
            parts.append(SceneMesh(r, LABELS["instrument"], "metal", r.name))
    sleeve_mat = sheet_mat = "drape"
    if on:
        choices = tuple(clutter.drape_materials)
        if not choices or any(m not in DRAPE_MATERIALS for m in choices):
            raise SceneError(f"scene.drape_materials must be a non-empty subset of {DRAPE_MATERIALS}, got {choices}")
        sleeve_mat = choices[int(prng.integers(len(choices)))]
        sheet_mat = choices[int(prng.integers(len(choices)))] if prng.uniform() < 0.3 else sleeve_mat
    if drapes:
        margin = 60.0
        for rng_s, nm in (((inc.s_hi + margin, env.s[-1] - 5.0), "drape_thigh"), ((env.s[0] + 5.0, inc.s_lo - margin), "drape_shin")):
            sl = _drape_sleeve(env, rng_s, rng, name=nm)
            if sl is not None:
                parts.append(SceneMesh(sl, LABELS["background"], sleeve_mat, nm))
    top = None
    if table or rig or drapes or on:
        tab, sheet, top = _table_and_sheet(env, ax, rng)
        if table:
            parts.append(SceneMesh(tab, LABELS["background"], "table", "table"))
        if drapes:
            parts.append(SceneMesh(sheet, LABELS["background"], sheet_mat, "drape_sheet"))
        if rig:
            for p in _rig(env, ax, top, rng):
                parts.append(SceneMesh(p, LABELS["background"], "rig", p.name))
    if on:
        parts.extend(_clutter(knee, bones, ax, wound, grips or [], top, sleeve_mat, clutter, prng))
    return parts


def _clutter(knee, bones, ax, wound, grips, table_top, sleeve_mat, cfg, prng):
    """The props of ``mreg.sim.props`` for a scene with clutter on (see build_scene), in a fixed draw order."""
    from mreg.sim import props

    clearance = props.BoneClearance(bones.values())
    out = []
    if bool(cfg.wound_contents):
        out += props.menisci(knee, bones, prng)
        out += props.fat_pad(knee, clearance, prng)
    if bool(cfg.femur_marker):
        T = np.linalg.inv(props.femur_marker_pose(knee))
        from mreg.sim.optical_tracker import default_femur_marker

        out += props.femur_marker(bones["femur"], T, default_femur_marker().fiducials_mm)
    n_hands = int(prng.integers(0, int(cfg.n_hands_max) + 1))
    hands, _ = props.gloved_hands(wound, grips, ax.up, clearance, prng, n_hands=n_hands,
                                  cover_range=tuple(cfg.hand_cover_range), hold_prob=float(cfg.hand_hold_prob),
                                  sleeve_material=sleeve_mat)
    out += hands
    out += props.sponges(wound, clearance, prng, n=int(prng.integers(0, int(cfg.n_sponges_max) + 1)),
                         blood_prob=float(cfg.sponge_blood_prob))
    if prng.uniform() < float(cfg.suction_prob):
        out += props.suction(wound, clearance, table_top, ax.up, prng)
    if bool(cfg.room):
        out += props.operating_room(ax, table_top, prng, wall_distance_mm=tuple(cfg.wall_distance_mm),
                                    equipment_distance_mm=tuple(cfg.equipment_distance_mm),
                                    floor_below_table_mm=tuple(cfg.floor_below_table_mm), drape_material=sleeve_mat)
    return out


def scene_triangle_count(parts):
    """Total number of triangles of a scene."""
    return int(sum(len(p.mesh.triangles) for p in parts))


def exposed_femur_points(knee, exposure=1.0, n=2000, seed=0, *, n_views=64, rays_per_view=6000, clutter=None,
                         clutter_key=(0, 0), n_retractors=2):
    """Femur-frame points (N, 3) on the femur that are visible through the incision from above.

    Casts rays from ``n_views`` viewpoints on a cap of directions (within 55 deg of the wound's
    outward normal, 250-450 mm away) at the wound opening through the scene built with
    ``exposure`` (remnants included, retractors left out: the surgeon moves them while
    digitising); keeps the first hits on the femur, thinned on a 1.5 mm grid and subsampled to n.
    ``clutter`` / ``clutter_key`` / ``n_retractors``: the session's, as ``build_scene`` took them, so the
    incision is the session's (its distal extension, its widening over the patella); of the scene
    only the bones and tissue stand in the way (hands, sponges, suction and instruments are moved
    aside while digitising).
    """
    if n <= 0:
        raise SceneError(f"n must be positive, got {n}")
    rng = np.random.default_rng(seed)
    parts = build_scene(knee, exposure=exposure, retractors=False, seed=seed, clutter=clutter, clutter_key=clutter_key,
                        n_retractors=n_retractors)
    anatomy_labels = {LABELS[k] for k in ("femur", "tibia", "patella", "soft_tissue")}
    parts = [p for p in parts if p.label in anatomy_labels]
    scene = raycasting_scene([p.mesh for p in parts])
    labels = np.array([p.label for p in parts])
    env = build_envelope(knee, seed=0)
    inc = make_incision(knee, env, exposure)
    sc = (inc.s_hi + inc.s_lo) / 2
    Pc, ec = env.point_at(np.array([sc]), np.array([inc.theta_c]))
    Pc, ec = Pc[0], ec[0]
    s_b, th_b = inc.boundary(env, 64)
    rim, _ = env.point_at(s_b, th_b)
    hits = []
    for _ in range(n_views):
        while True:
            d = unit(rng.standard_normal(3))
            if d @ ec > np.cos(np.radians(55)):
                break
        origin = Pc + rng.uniform(250, 450) * d
        # Targets: random points inside the opening (convex combos of the rim and the centre).
        w = rng.dirichlet(np.ones(3), rays_per_view)
        idx = rng.integers(0, len(rim), (rays_per_view, 2))
        tgt = w[:, :1] * Pc + w[:, 1:2] * rim[idx[:, 0]] + w[:, 2:3] * rim[idx[:, 1]]
        dirs = unit(tgt - origin)
        t, gid = ray_hits(scene, np.broadcast_to(origin, dirs.shape), dirs)
        ok = np.isfinite(t)
        ok[ok] = labels[gid[ok]] == LABELS["femur"]
        hits.append(origin + t[ok, None] * dirs[ok])
    pts = np.concatenate(hits) if hits else np.zeros((0, 3))
    if len(pts) == 0:
        raise SceneError(f"no femur surface is visible through the incision at exposure {exposure}")
    key = np.floor(pts / 1.5).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    pts = pts[np.sort(first)]
    if len(pts) > n:
        pts = pts[rng.choice(len(pts), n, replace=False)]
    return pts

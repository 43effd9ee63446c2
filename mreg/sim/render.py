"""Ray-casting renderer of a labelled scene (Open3D RaycastingScene, Embree, CPU).

``SceneRaycaster`` holds the scene meshes in their own frame (the femur frame for
``build_scene``) and a pose ``T_world_scene``; rays given in the world frame are
mapped into the scene frame, so re-posing the scene (``posed``) costs nothing.
``GroupedRaycaster`` holds groups of parts with a pose each (the world-fixed table and the
moving leg): rays are cast into every group and the nearest hit wins.
``render_view`` builds one ray per pixel with pixel centres at integer coordinates
(``x = (u - cx) / fx * z``, not Open3D's +0.5) and returns z-depth, normals, labels,
materials and barycentric coordinates; for the colour shader also smooth normals (vertex
normals interpolated at the hit) and the distance to the nearest surface of the other tissue
class (``SHADING_FIELDS``). ``blocked_segments`` / ``visible_from`` test segments for occlusion.
"""

from __future__ import annotations

import copy

import numpy as np

from mreg.geometry.normals import triangle_normals, vertex_normals
from mreg.geometry.se3_np import inverse
from mreg.sim.blocks import block_rows, hit_column_span

INVALID_ID = np.uint32(0xFFFFFFFF)
_SHADING_CACHE = {}  # tuple of the scene parts' ids -> (parts, shading table): raycasters of one bench share it
UNKNOWN_ROW = np.uint32(0xFFFFFFFF)  # the adaptive cast's pixels not yet cast or filled (never a table row)


class RenderError(ValueError):
    """Bad renderer input: empty scene, malformed intrinsics, poses or ray arrays."""


def _rotate_rows(v, R, out=None):
    """v @ R.T for v (N, 3) float32 by column arithmetic (no BLAS: its threads fight Open3D's)."""
    R = np.asarray(R, np.float32)
    if out is None:
        out = np.empty(v.shape, np.float32)
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    for i in range(3):
        col = out[:, i]
        np.multiply(x, R[i, 0], out=col)
        col += y * R[i, 1]
        col += z * R[i, 2]
    return out


def _check_T(T, name):
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise RenderError(f"{name} must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-5) or abs(np.linalg.det(R) - 1) > 1e-5:
        raise RenderError(f"{name} must be a rigid transform (orthonormal rotation, det +1)")
    return T


class SceneRaycaster:
    """Ray caster over a list of SceneMesh (or (mesh, label, material_id) triples) posed by ``T_world_scene``.

    ``geometry_label[g]`` / ``geometry_material[g]`` give the class and material id of Open3D
    geometry ``g`` (the order of the input list).
    """

    def __init__(self, parts, T_world_scene=None):
        import open3d as o3d

        from mreg.sim.scene_parts import MATERIAL_IDS

        parts = list(parts)
        if not parts:
            raise RenderError("SceneRaycaster needs at least one mesh")
        self._scene = o3d.t.geometry.RaycastingScene()
        labels, mats, names = [], [], []
        for p in parts:
            mesh = p.mesh
            V = np.asarray(mesh.vertices, np.float32)
            F = np.asarray(mesh.triangles)
            if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
                raise RenderError(f"scene part {getattr(p, 'name', '')!r}: vertices must be (V,3), triangles (F,3), F>0")
            if F.min() < 0 or F.max() >= len(V):
                raise RenderError(f"scene part {getattr(p, 'name', '')!r}: triangle index out of range")
            gid = self._scene.add_triangles(o3d.core.Tensor(V), o3d.core.Tensor(F.astype(np.uint32)))
            assert gid == len(labels)
            labels.append(int(p.label))
            mats.append(MATERIAL_IDS[p.material])
            names.append(getattr(p, "name", ""))
        # Per-triangle tables, one row per triangle of the scene plus a last row for a miss
        # (_tri_offset[g] is geometry g's first row): unit normal (as Embree reports it:
        # (v1 - v0) x (v2 - v0); zero on the miss row) and plane offset n . v0 (a camera at o sees
        # a triangle's front, n . ray < 0 for every ray that meets it, iff n . o > n . v0); then
        # Open3D's ids, class and material. The adaptive cast works on rows.
        normals, planes, offs = [], [], [0]
        for p in parts:
            V = np.asarray(p.mesh.vertices, np.float32).astype(np.float64)  # the coordinates Embree holds
            F = np.asarray(p.mesh.triangles)
            n = triangle_normals(V, F).astype(np.float32)
            normals.append(n)
            planes.append(np.einsum("ij,ij->i", n.astype(np.float64), V[F[:, 0]]))
            offs.append(offs[-1] + len(F))
        self._tri_normals = np.concatenate(normals + [np.zeros((1, 3), np.float32)])
        self._tri_plane = np.concatenate(planes + [np.zeros(1)])
        self._tri_offset = np.asarray(offs, np.int64)  # offs[-1]: the zero row
        self.geometry_label = np.asarray(labels + [0], np.uint8)  # last entry: miss
        self.geometry_material = np.asarray(mats + [-1], np.int16)
        self.geometry_name = tuple(names)
        self.parts = tuple(parts)
        self.miss_row = np.uint32(self._tri_offset[-1])  # the row of a miss in every per-triangle table
        n_tri = np.diff(self._tri_offset)
        self._tri_geometry = np.append(np.repeat(np.arange(len(parts), dtype=np.uint32), n_tri), INVALID_ID)
        self._tri_primitive = np.append(np.concatenate([np.arange(n, dtype=np.uint32) for n in n_tri]), INVALID_ID)
        self._tri_label = np.take(self.geometry_label, self._tri_geometry, mode="clip")
        self._tri_material = np.take(self.geometry_material, self._tri_geometry, mode="clip")
        self._ray_cache = {}
        self._shading = {}  # the lazily built shading table (shared by ``posed`` copies)
        self.T_world_scene = _check_T(np.eye(4) if T_world_scene is None else T_world_scene, "T_world_scene")
        self.T_scene_world = inverse(self.T_world_scene)
        # Open3D commits the scene (builds the BVH) lazily on the first query; do it now, so that
        # queries from several threads (capture_frame's colour worker) never race on it.
        self._scene.test_occlusions(o3d.core.Tensor(np.array([[0, 0, 0, 0, 0, 1]], np.float32)))

    def posed(self, T_world_scene):
        """The same scene under another pose (shares the Open3D scene; no rebuild)."""
        other = copy.copy(self)
        other.T_world_scene = _check_T(T_world_scene, "T_world_scene")
        other.T_scene_world = inverse(other.T_world_scene)
        return other

    def triangle_rows(self, geometry_ids, primitive_ids):
        """(N,) uint32 rows of the per-triangle tables for raw Open3D ids (``miss_row`` on a miss)."""
        g = np.asarray(geometry_ids)
        row = np.take(self._tri_offset, g, mode="clip")  # a miss clips onto the miss row
        row += np.where(g != INVALID_ID, np.asarray(primitive_ids), 0)
        return row.astype(np.uint32)

    def shading_table(self):
        """(n_tri + 1, 17) float32 per-triangle affine maps of the scene-frame hit point p (last row: a miss).

        Columns 0-8 (A, row-major) and 9-11 (b): the smooth normal A p + b, the triangle's vertex
        normals (area-weighted means of the faces around each vertex of its mesh, in the faces'
        orientation) interpolated barycentrically (a corner whose vertex normal is more than
        ``CREASE_DEG`` off the face's keeps the face normal: boxes and blades stay sharp); not
        unit length. Columns 12-14 (a) and 15 (b): the contact distance a . p + b (mm), the
        distance from the vertex to the nearest surface of the other tissue class (bone and
        cartilage against skin, fat, muscle and remnants, and back), interpolated the same way;
        ``NO_CONTACT_MM`` on every other material. Column 16: the material id of that nearest
        surface (at the triangle's corner nearest to it; -1: none). Built on first use (0.4 s for a 110k-triangle
        scene) and shared by the raycasters of the same parts (the last four scenes are kept).
        """
        if "table" not in self._shading:
            key = tuple(id(p) for p in self.parts)
            hit = _SHADING_CACHE.get(key)
            if hit is None:
                hit = (self.parts, _shading_table(self.parts))  # the parts kept alive: their ids stay theirs
                if len(_SHADING_CACHE) >= 4:
                    _SHADING_CACHE.pop(next(iter(_SHADING_CACHE)))
                _SHADING_CACHE[key] = hit
            self._shading["table"] = hit[1]
        return self._shading["table"]

    @property
    def open3d_scene(self):
        return self._scene

    def _test_occlusions(self, rays_scene, tnear, tfar, nthreads=0):
        """(N,) bool any-hit test of (N, 6) float32 rays given in the scene frame (Open3D ``test_occlusions``)."""
        import open3d as o3d

        rays_scene = np.ascontiguousarray(rays_scene, np.float32)
        return self._scene.test_occlusions(o3d.core.Tensor.from_numpy(rays_scene), tnear=tnear, tfar=tfar,
                                           nthreads=int(nthreads)).numpy().astype(bool, copy=False)

    def _cast_raw(self, rays_scene, nthreads=0):
        """Cast (N, 6) float32 rays given in the scene frame; Open3D's result as NumPy views (no copies).

        ``nthreads``: Embree threads (0: Open3D's default, all cores).
        """
        import open3d as o3d

        rays_scene = np.ascontiguousarray(rays_scene, np.float32)
        out = self._scene.cast_rays(o3d.core.Tensor.from_numpy(rays_scene), nthreads=int(nthreads))
        return {k: out[k].numpy() for k in ("t_hit", "geometry_ids", "primitive_ids", "primitive_normals", "primitive_uvs")}

    def _lookup(self, gid):
        """(label uint8, material int16) of raw Open3D geometry ids (0xFFFFFFFF on a miss -> 0, -1)."""
        # mode="clip" sends the miss id onto the table's last entry (the miss row).
        return (np.take(self.geometry_label, gid, mode="clip"), np.take(self.geometry_material, gid, mode="clip"))

    def _cast_scene(self, rays_scene):
        """Cast (N, 6) float32 rays given in the scene frame; all per-ray results as NumPy arrays."""
        raw = self._cast_raw(rays_scene)
        gid = raw["geometry_ids"]
        label, material = self._lookup(gid)
        return {
            "t_hit": raw["t_hit"],
            "geometry_id": gid.view(np.int32),  # -1 on a miss
            "primitive_id": raw["primitive_ids"].view(np.int32),
            "label": label,
            "material_id": material,
            "normal_scene": raw["primitive_normals"],
            "primitive_uv": raw["primitive_uvs"],
            "hit": gid != INVALID_ID,
        }

    def cast(self, origins, directions):
        """Cast rays given in the world frame.

        origins, directions: (N, 3) mm (directions need not be unit: ``t_hit`` is in units of
        their length, the hit point is ``origin + t_hit * direction``). Returns dict with t_hit
        (N,) float32 (inf on a miss), label (N,) uint8 (0 on a miss), material_id (N,) int16 (-1 on
        a miss), geometry_id (N,) int32 (-1), primitive_id (N,), normal_world (N, 3) float32 (the
        hit triangle's outward normal), primitive_uv (N, 2) float32 and hit (N,) bool.
        """
        o = np.asarray(origins)
        d = np.asarray(directions)
        if o.ndim != 2 or o.shape[1] != 3 or d.shape != o.shape:
            raise RenderError(f"origins and directions must both be (N, 3), got {o.shape} and {d.shape}")
        R, t = self.T_scene_world[:3, :3], self.T_scene_world[:3, 3]
        rays = np.empty((len(o), 6), np.float32)
        # Origins in float64 before the cast to float32 (world coordinates can be large).
        o64 = np.asarray(o, np.float64)
        for i in range(3):
            col = o64[:, 0] * R[i, 0]
            col += o64[:, 1] * R[i, 1]
            col += o64[:, 2] * R[i, 2]
            col += t[i]
            rays[:, i] = col
        _rotate_rows(np.asarray(d, np.float32), R, out=rays[:, 3:])
        out = self._cast_scene(rays)
        out["normal_world"] = _rotate_rows(out.pop("normal_scene"), self.T_world_scene[:3, :3])
        return out

    def _camera_grid(self, K, width, height):
        """Cached (xn (W,), yn (H,)) float32 normalised image coordinates of the pixel centres."""
        key = (width, height) + tuple(np.asarray(K, np.float64).reshape(-1)[[0, 1, 2, 4, 5]])
        g = self._ray_cache.get(key)
        if g is None:
            g = camera_grid(K, width, height)
            if len(self._ray_cache) > 8:
                self._ray_cache.clear()
            self._ray_cache[key] = g
        return g


def _transform_rays(rays, T):
    """(N, 6) float32 rays (origin, direction) mapped by the rigid T (4, 4): (R o + t, R d)."""
    out = np.empty(rays.shape, np.float32)
    _rotate_rows(rays[:, :3], T[:3, :3], out=out[:, :3])
    out[:, :3] += np.asarray(T[:3, 3], np.float32)
    _rotate_rows(rays[:, 3:], T[:3, :3], out=out[:, 3:])
    return out


class GroupedRaycaster(SceneRaycaster):
    """Groups of scene parts, each a ``SceneRaycaster`` with its own pose (e.g. the world-fixed table and the leg).

    ``members`` are posed SceneRaycasters; the scene frame is the first member's frame
    (``T_world_scene`` is its pose), so ``render_view`` and the shader see one scene: rays are
    cast into every member (mapped into its frame; not mapped where it shares the scene frame)
    and the nearest hit wins (a tie goes to the earlier member). Geometry ids number the members'
    geometries in order; the per-triangle tables hold the members' triangles in the scene frame.
    ``posed_groups`` re-poses the members (no rebuild).
    """

    def __init__(self, members):
        members = tuple(members)
        if not members or not all(isinstance(m, SceneRaycaster) and not isinstance(m, GroupedRaycaster)
                                  for m in members):
            raise RenderError("GroupedRaycaster needs one or more (ungrouped) SceneRaycasters")
        n_geo = [len(m.parts) for m in members]
        n_tri = [int(m._tri_offset[-1]) for m in members]
        self._geo_base = np.concatenate([[0], np.cumsum(n_geo)]).astype(np.int64)
        tri_base = np.concatenate([[0], np.cumsum(n_tri)]).astype(np.int64)
        self._tri_offset = np.concatenate([m._tri_offset[:-1] + b for m, b in zip(members, tri_base)] + [tri_base[-1:]])
        self.geometry_label = np.concatenate([m.geometry_label[:-1] for m in members] + [np.zeros(1, np.uint8)])
        self.geometry_material = np.concatenate([m.geometry_material[:-1] for m in members] + [np.full(1, -1, np.int16)])
        self.geometry_name = sum((m.geometry_name for m in members), ())
        self.parts = sum((m.parts for m in members), ())
        self.miss_row = np.uint32(tri_base[-1])
        self._tri_geometry = np.concatenate([m._tri_geometry[:-1] + np.uint32(b) for m, b in zip(members, self._geo_base)]
                                            + [np.array([INVALID_ID], np.uint32)])
        self._tri_primitive = np.concatenate([m._tri_primitive[:-1] for m in members] + [np.array([INVALID_ID], np.uint32)])
        self._tri_label = np.take(self.geometry_label, self._tri_geometry, mode="clip")
        self._tri_material = np.take(self.geometry_material, self._tri_geometry, mode="clip")
        self._ray_cache = {}
        self._set_members(members)

    def _set_members(self, members):
        self.members = tuple(members)
        self.T_world_scene = members[0].T_world_scene
        self.T_scene_world = members[0].T_scene_world
        # T_member_scene per member (None: the member's frame is the scene frame, rays pass unchanged)
        self._T_member_scene = [None if np.array_equal(m.T_world_scene, self.T_world_scene) else
                                m.T_scene_world @ self.T_world_scene for m in members]
        self._tables = None
        self._shading_rows = None

    def shading_table(self):
        """``SceneRaycaster.shading_table`` of every member's triangles, their affine maps moved into the scene frame."""
        if self._shading_rows is None:
            rows = []
            for m, T in zip(self.members, self._T_member_scene):
                tab = m.shading_table()[:-1]
                if T is not None:  # p_member = R p + t: n_scene = R^T (A p_member + b), contact a . p_member + c
                    R, t = np.asarray(T[:3, :3], np.float64), np.asarray(T[:3, 3], np.float64)
                    A = tab[:, :9].astype(np.float64).reshape(-1, 3, 3)
                    b, a = tab[:, 9:12].astype(np.float64), tab[:, 12:15].astype(np.float64)
                    A_scene = np.einsum("ji,fjk,kl->fil", R, A, R)
                    b_scene = (np.einsum("fij,j->fi", A, t) + b) @ R
                    tab = np.concatenate([A_scene.reshape(-1, 9), b_scene, a @ R, (tab[:, 15] + a @ t)[:, None],
                                          tab[:, 16:17]], axis=1).astype(np.float32)
                rows.append(tab)
            self._shading_rows = np.concatenate(rows + [self.members[0].shading_table()[-1:]])
        return self._shading_rows

    def _pose_tables(self):
        """(normals (T + 1, 3) float32, plane offsets (T + 1,)) of every member's triangles in the scene frame."""
        if self._tables is None:
            normals, planes = [], []
            for m, T in zip(self.members, self._T_member_scene):
                n, pl = m._tri_normals[:-1], m._tri_plane[:-1]
                if T is not None:  # n_s = R_scene_member n; n_s . v0_s = n . v0 + n_s . t_scene_member
                    T_sm = inverse(T)
                    n = _rotate_rows(n, T_sm[:3, :3])
                    pl = pl + n.astype(np.float64) @ T_sm[:3, 3]
                normals.append(n)
                planes.append(pl)
            self._tables = (np.concatenate(normals + [np.zeros((1, 3), np.float32)]), np.concatenate(planes + [np.zeros(1)]))
        return self._tables

    @property
    def _tri_normals(self):
        return self._pose_tables()[0]

    @property
    def _tri_plane(self):
        return self._pose_tables()[1]

    def posed_groups(self, T_world_groups):
        """The same groups under new poses (one (4, 4) per member, in order; no rebuild)."""
        T_world_groups = list(T_world_groups)
        if len(T_world_groups) != len(self.members):
            raise RenderError(f"posed_groups: got {len(T_world_groups)} poses for {len(self.members)} groups")
        other = copy.copy(self)
        other._ray_cache = self._ray_cache
        other._set_members([m.posed(T) for m, T in zip(self.members, T_world_groups)])
        return other

    def posed(self, T_world_scene):
        """Every group moved rigidly so that the scene frame lands at ``T_world_scene`` (relative poses kept)."""
        move = _check_T(T_world_scene, "T_world_scene") @ self.T_scene_world
        return self.posed_groups([move @ m.T_world_scene for m in self.members])

    @property
    def open3d_scene(self):
        raise RenderError("a GroupedRaycaster has one Open3D scene per group (see .members)")

    def _cast_raw(self, rays_scene, nthreads=0):
        rays_scene = np.ascontiguousarray(rays_scene, np.float32)
        out = None
        for m, T, g0 in zip(self.members, self._T_member_scene, self._geo_base):
            raw = m._cast_raw(rays_scene if T is None else _transform_rays(rays_scene, T), nthreads)
            if out is None:  # the first member's arrays (Open3D's buffers) receive the nearer hits of the others
                out = dict(raw)
                sel = slice(None)
            else:
                sel = np.flatnonzero(raw["t_hit"] < out["t_hit"])
                if not len(sel):
                    continue
            gid = raw["geometry_ids"][sel]
            if g0:
                gid = np.where(gid != INVALID_ID, gid + np.uint32(g0), gid)
            normals = raw["primitive_normals"][sel]
            if T is not None:
                normals = _rotate_rows(normals, inverse(T)[:3, :3])
            if isinstance(sel, slice):
                out["geometry_ids"], out["primitive_normals"] = gid, normals
                continue
            for k, v in (("t_hit", raw["t_hit"][sel]), ("geometry_ids", gid), ("primitive_ids", raw["primitive_ids"][sel]),
                         ("primitive_normals", normals), ("primitive_uvs", raw["primitive_uvs"][sel])):
                out[k][sel] = v
        return out

    def _test_occlusions(self, rays_scene, tnear, tfar, nthreads=0):
        rays_scene = np.ascontiguousarray(rays_scene, np.float32)
        hit = np.zeros(len(rays_scene), bool)
        for m, T in zip(self.members, self._T_member_scene):
            hit |= m._test_occlusions(rays_scene if T is None else _transform_rays(rays_scene, T), tnear, tfar, nthreads)
        return hit


def camera_grid(K, width, height):
    """(xn (W,), yn (H,)) float32: ray of pixel (u, v) is (xn[u], yn[v], 1) (unit z, integer pixel centres).

    Needs K without skew (K[0, 1] == 0), as librealsense intrinsics.
    """
    K = np.asarray(K, np.float64)
    if K[0, 1] != 0:
        raise RenderError("K with skew (K[0, 1] != 0) is not supported")
    xn = ((np.arange(width) - K[0, 2]) / K[0, 0]).astype(np.float32)
    yn = ((np.arange(height) - K[1, 2]) / K[1, 1]).astype(np.float32)
    return xn, yn


def _check_K(K):
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise RenderError(f"K must be a 3x3 intrinsics matrix with fx, fy > 0, got {K.tolist() if K.size < 20 else K.shape}")
    return K


FIELDS = ("depth_mm", "hit", "normal_cam", "normal_scene", "label", "material", "uv", "geometry_id", "primitive_id")
"""Per-pixel outputs of ``render_view`` (``fields=None``); ``depth_mm`` and ``hit`` are always returned."""
SHADING_FIELDS = ("normal_smooth_cam", "contact_mm", "contact_material")
"""Further outputs on request, from ``SceneRaycaster.shading_table`` (computed after the cast from the hit
triangle and point): normal_smooth_cam (H, W, 3) float32 unit smooth normals in the camera frame, on the
side of normal_cam (0 on a miss); contact_mm (H, W) float32 distance to the other tissue class (mm);
contact_material (H, W) int16 the material id of that nearest surface (-1: none)."""
CREASE_DEG = 40.0  # a vertex normal this far off a face's normal is not used for that face (a sharp edge)
NO_CONTACT_MM = 1.0e4  # contact distance of materials that do not blend (instruments, drapes, ...)
_BONE_MATERIALS = ("bone", "cartilage")
_SOFT_MATERIALS = ("skin", "fat", "muscle", "remnant")


def _contact_distances(parts):
    """Per part: ((V,) float64 distance of its vertices to the nearest surface of the other tissue class (mm),
    (V,) int16 material id of that surface, -1 where none)."""
    import open3d as o3d

    from mreg.sim.scene_parts import MATERIAL_IDS

    groups = {"bone": [p for p in parts if p.material in _BONE_MATERIALS],
              "soft": [p for p in parts if p.material in _SOFT_MATERIALS]}
    scenes = {}
    for name, members in groups.items():
        if members:
            sc = o3d.t.geometry.RaycastingScene()
            for p in members:
                sc.add_triangles(o3d.core.Tensor(np.asarray(p.mesh.vertices, np.float32)),
                                 o3d.core.Tensor(np.asarray(p.mesh.triangles).astype(np.uint32)))
            scenes[name] = (sc, np.array([MATERIAL_IDS[p.material] for p in members], np.int16))
    out = []
    for p in parts:
        n = len(p.mesh.vertices)
        other = "soft" if p.material in _BONE_MATERIALS else "bone" if p.material in _SOFT_MATERIALS else None
        d, mat = np.full(n, NO_CONTACT_MM), np.full(n, -1, np.int16)
        if other is not None and other in scenes:
            sc, mats = scenes[other]
            V = np.asarray(p.mesh.vertices, np.float32)
            used = np.zeros(n, bool)
            used[np.asarray(p.mesh.triangles).reshape(-1)] = True
            q = o3d.core.Tensor(np.ascontiguousarray(V[used]))
            cp = sc.compute_closest_points(q)
            d[used] = np.linalg.norm(cp["points"].numpy().astype(np.float64) - V[used], axis=1)
            mat[used] = mats[cp["geometry_ids"].numpy().astype(np.int64)]
        out.append((np.minimum(d, NO_CONTACT_MM), mat))
    return out


def _shading_table(parts):
    """``SceneRaycaster.shading_table`` of scene parts (see there)."""
    rows = []
    cos_crease = np.cos(np.radians(CREASE_DEG))
    for p, (dist, near_mat) in zip(parts, _contact_distances(parts)):
        V = np.asarray(p.mesh.vertices, np.float32).astype(np.float64)
        F = np.asarray(p.mesh.triangles)
        v0, e1, e2 = V[F[:, 0]], V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]
        cr = np.cross(e1, e2)
        ln = np.linalg.norm(cr, axis=1)
        ok = ln > 1e-12
        n_face = np.divide(cr, ln[:, None], out=np.zeros_like(cr), where=ok[:, None])
        vn = vertex_normals(V, F)
        corner = vn[F]  # (F, 3 corners, 3)
        sharp = np.einsum("fkj,fj->fk", corner, n_face) < cos_crease
        corner = np.where(sharp[..., None], n_face[:, None, :], corner)
        # barycentric (l1, l2) = rows 0, 1 of M^-1 (p - v0), M = [e1 e2 n]
        M = np.stack([e1, e2, n_face], axis=2)
        M[~ok] = np.eye(3)
        Minv = np.linalg.inv(M)
        L = Minv[:, :2, :]  # (F, 2, 3)
        dN = np.stack([corner[:, 1] - corner[:, 0], corner[:, 2] - corner[:, 0]], axis=2)  # (F, 3, 2)
        A = np.where(ok[:, None, None], dN @ L, 0.0)
        b = corner[:, 0] - np.einsum("fij,fj->fi", A, v0)
        s = dist[F]  # (F, 3)
        a = (s[:, 1] - s[:, 0])[:, None] * L[:, 0] + (s[:, 2] - s[:, 0])[:, None] * L[:, 1]
        a = np.where(ok[:, None], a, 0.0)
        bs = s[:, 0] - np.einsum("fj,fj->f", a, v0)
        corner_mat = near_mat[F]  # the material of the corner nearest to the other class
        mat = np.take_along_axis(corner_mat, np.argmin(s, axis=1)[:, None], axis=1)
        rows.append(np.concatenate([A.reshape(-1, 9), b, a, bs[:, None], mat.astype(np.float64)], axis=1))
    miss = np.zeros((1, 17))
    miss[0, 15], miss[0, 16] = NO_CONTACT_MM, -1
    return np.concatenate(rows + [miss]).astype(np.float32)


def _smooth_outputs(raycaster, row, T_scene_cam, xn, yn, depth, normal_cam, hit, fields):
    """``SHADING_FIELDS`` of one view: (H, W, 3) smooth camera-frame normals, (H, W) contact distance (mm) and material.

    The hit point p = t + z R (xn, yn, 1) (scene frame) goes through the hit triangle's affine maps
    (``SceneRaycaster.shading_table``); the normal is made unit, rotated into the camera frame
    and turned to the side of the (camera-facing) triangle normal ``normal_cam``. Zero normal and
    ``NO_CONTACT_MM`` on a miss. Row blocks, only the columns between the block's first and last hit.
    """
    H, W = depth.shape
    table = raycaster.shading_table()
    R = np.asarray(T_scene_cam[:3, :3], np.float32)
    t = np.asarray(T_scene_cam[:3, 3], np.float32)
    row = row.reshape(H, W)
    out = {}
    if "normal_smooth_cam" in fields:
        out["normal_smooth_cam"] = np.zeros((H, W, 3), np.float32)
    if "contact_mm" in fields:
        out["contact_mm"] = np.full((H, W), np.float32(NO_CONTACT_MM), np.float32)
    if "contact_material" in fields:
        out["contact_material"] = np.full((H, W), -1, np.int16)
    rows = block_rows(W)
    for r0 in range(0, H, rows):
        r1 = min(H, r0 + rows)
        c0, c1 = hit_column_span(hit[r0:r1])
        if c1 <= c0:
            continue
        px_ = np.s_[r0:r1, c0:c1]
        z = depth[px_]
        x, y = xn[None, c0:c1] * z, yn[r0:r1, None] * z
        p = [x * R[i, 0] + y * R[i, 1] + z * R[i, 2] + t[i] for i in range(3)]
        tab = np.take(table, row[px_], axis=0)  # (h, w, 17)
        if "contact_material" in out:
            out["contact_material"][px_] = tab[..., 16]
        if "contact_mm" in out:
            d = tab[..., 15] + tab[..., 12] * p[0] + tab[..., 13] * p[1] + tab[..., 14] * p[2]
            out["contact_mm"][px_] = np.maximum(d, np.float32(0.0))
        if "normal_smooth_cam" in out:
            ns = [tab[..., 9 + i] + tab[..., 3 * i] * p[0] + tab[..., 3 * i + 1] * p[1] + tab[..., 3 * i + 2] * p[2]
                  for i in range(3)]
            nc = [ns[0] * R[0, i] + ns[1] * R[1, i] + ns[2] * R[2, i] for i in range(3)]  # R^T n
            fc = normal_cam[px_]
            s = nc[0] * fc[..., 0] + nc[1] * fc[..., 1] + nc[2] * fc[..., 2]
            ln = np.sqrt(nc[0] * nc[0] + nc[1] * nc[1] + nc[2] * nc[2])
            inv = np.where(s < 0, np.float32(-1.0), np.float32(1.0)) / np.maximum(ln, np.float32(1e-12))
            inv *= hit[px_]
            o = out["normal_smooth_cam"][px_]
            for i in range(3):
                o[..., i] = nc[i] * inv
    return out


def _check_fields(fields):
    if fields is None:
        return frozenset(FIELDS)
    if isinstance(fields, str):
        fields = (fields,)
    fields = frozenset(fields)
    bad = sorted(fields - set(FIELDS) - set(SHADING_FIELDS))
    if bad:
        raise RenderError(f"unknown render field(s) {bad}; choose from {list(FIELDS) + list(SHADING_FIELDS)}")
    return fields | {"depth_mm", "hit"}


def _view_rays(raycaster, K, T_world_cam, width, height, out):
    """Fill ``out`` (H*W, 6) float32 with the scene-frame rays of one view; returns (R_scene_cam, xn, yn)."""
    T_scene_cam = raycaster.T_scene_world @ T_world_cam
    R, t = T_scene_cam[:3, :3], T_scene_cam[:3, 3]
    xn, yn = raycaster._camera_grid(K, width, height)
    xs = [(xn * np.float32(R[i, 0]))[None, :] for i in range(3)]
    ys = [(yn * np.float32(R[i, 1]) + np.float32(R[i, 2]))[:, None] for i in range(3)]
    rows = block_rows(width)
    for r0 in range(0, height, rows):  # row blocks: the strided column writes stay in cache
        r1 = min(height, r0 + rows)
        blk = out[r0 * width:r1 * width]
        blk[:, :3] = t.astype(np.float32)
        for i in range(3):  # d_scene[i] = R[i,0] xn[u] + R[i,1] yn[v] + R[i,2]: an outer sum, no (N,3)@(3,3)
            np.add(xs[i], ys[i][r0:r1], out=blk[:, 3 + i].reshape(r1 - r0, width))
    return R, xn, yn


def _normals_cam(ns, R, xn, yn, hit):
    """(H, W, 3) float32 camera-frame normals R^T n of scene normals ``ns`` (H, W, 3), flipped to face the camera.

    Zero where ``hit`` (H, W) is False; per row block only the columns between the first and the
    last hit are computed.
    """
    H, W = ns.shape[:2]
    out = np.empty((H, W, 3), np.float32)
    Rt = np.asarray(R, np.float32)  # n_cam[i] = sum_j R[j, i] n_scene[j]
    rows = block_rows(W)
    for r0 in range(0, H, rows):
        r1 = min(H, r0 + rows)
        c0, c1 = hit_column_span(hit[r0:r1])
        out[r0:r1, :c0] = 0.0
        out[r0:r1, c1:] = 0.0
        if c1 <= c0:
            continue
        n = ns[r0:r1, c0:c1]
        o = out[r0:r1, c0:c1]
        n0, n1, n2 = n[..., 0], n[..., 1], n[..., 2]
        cols = []
        for i in range(3):
            c = n0 * Rt[0, i]
            c += n1 * Rt[1, i]
            c += n2 * Rt[2, i]
            cols.append(c)
        # Face the camera: n . d < 0 with d = (xn[u], yn[v], 1).
        s = cols[0] * xn[None, c0:c1]
        s += cols[1] * yn[r0:r1, None]
        s += cols[2]
        flip = s > 0
        for i in range(3):
            np.negative(cols[i], out=cols[i], where=flip)
            o[..., i] = cols[i]
    return out


def _normals_cam_from_table(raycaster, row, T_scene_cam, H, W):
    """(H, W, 3) camera-frame normals of the hit triangles (table ``row``s), facing the camera (0 on a miss).

    The scene's triangle table is rotated once per view and flipped per triangle: for every ray
    from the camera centre o that meets a triangle's plane in front of the camera, n . ray has the
    sign of n . v0 - n . o.
    """
    R, o = np.asarray(T_scene_cam[:3, :3], np.float64), np.asarray(T_scene_cam[:3, 3], np.float64)
    table = raycaster._tri_normals @ R.astype(np.float32)  # rows n_scene -> n_cam = R^T n_scene; zero row stays 0
    no = raycaster._tri_normals[:, 0] * o[0] + raycaster._tri_normals[:, 1] * o[1] + raycaster._tri_normals[:, 2] * o[2]
    np.negative(table, out=table, where=(raycaster._tri_plane > no)[:, None])
    return np.take(table, row, axis=0).reshape(H, W, 3)


def _view_outputs(raycaster, raw, R, xn, yn, K, T_world_cam, width, height, fields):
    """render_view's dict from one view's cast: Open3D's raw output, or the adaptive cast's (t_hit, row)."""
    H, W = height, width
    row = raw.get("row")  # the adaptive cast: per-triangle table rows
    hit = row != raycaster.miss_row if row is not None else raw["geometry_ids"] != INVALID_ID
    depth = raw["t_hit"]  # unit-z directions: t_hit is the z-depth
    np.copyto(depth, np.float32(0.0), where=~hit)
    res = {"depth_mm": depth.reshape(H, W), "hit": hit.reshape(H, W)}
    if row is not None:
        for f, table in (("label", raycaster._tri_label), ("material", raycaster._tri_material),
                         ("geometry_id", raycaster._tri_geometry), ("primitive_id", raycaster._tri_primitive)):
            if f in fields:
                res[f] = np.take(table, row).reshape(H, W)
        for f in ("geometry_id", "primitive_id"):
            if f in res:
                res[f] = res[f].view(np.int32)
        if "normal_cam" in fields:
            T_scene_cam = raycaster.T_scene_world @ T_world_cam
            res["normal_cam"] = _normals_cam_from_table(raycaster, row, T_scene_cam, H, W)
        if "normal_scene" in fields:
            res["normal_scene"] = np.take(raycaster._tri_normals, row, axis=0).reshape(H, W, 3)
    else:
        if fields & set(SHADING_FIELDS):
            row = raycaster.triangle_rows(raw["geometry_ids"], raw["primitive_ids"])
        gid = raw["geometry_ids"]
        if "label" in fields or "material" in fields:
            label, material = raycaster._lookup(gid)
            if "label" in fields:
                res["label"] = label.reshape(H, W)
            if "material" in fields:
                res["material"] = material.reshape(H, W)
        ns = raw["primitive_normals"]  # scene frame, zero on a miss
        if "normal_cam" in fields:
            res["normal_cam"] = _normals_cam(ns.reshape(H, W, 3), R, xn, yn, res["hit"])
        if "normal_scene" in fields:
            res["normal_scene"] = ns.reshape(H, W, 3)
        if "uv" in fields:
            res["uv"] = raw["primitive_uvs"].reshape(H, W, 2)
        if "geometry_id" in fields:
            res["geometry_id"] = gid.view(np.int32).reshape(H, W)
        if "primitive_id" in fields:
            res["primitive_id"] = raw["primitive_ids"].view(np.int32).reshape(H, W)
    if fields & set(SHADING_FIELDS):
        T_scene_cam = raycaster.T_scene_world @ T_world_cam
        n_flat = res["normal_cam"] if "normal_cam" in res else \
            _normals_cam_from_table(raycaster, row, T_scene_cam, H, W)
        res.update(_smooth_outputs(raycaster, row, T_scene_cam, xn, yn, res["depth_mm"], n_flat, res["hit"], fields))
    res.update(K=K, T_world_cam=T_world_cam, T_world_scene=raycaster.T_world_scene.copy())
    return res


def _lattice_unknown_pixels(row, r0, c0, spacing):
    """(v, u) pixel rows and columns (intp) where ``row`` (H, W) is UNKNOWN_ROW on the lattice rows r0::spacing, columns c0::spacing."""
    sub = row[r0::spacing, c0::spacing]
    idx = np.flatnonzero(sub == UNKNOWN_ROW)
    v, u = np.divmod(idx, sub.shape[1])
    return v * spacing + r0, u * spacing + c0


def _pixel_rays_scene(t_scene_cam, R_scene_cam, xn, yn, v, u):
    """(N, 6) float32 scene-frame rays of pixels (v, u): origin t_scene_cam (3,), direction R_scene_cam (xn[u], yn[v], 1) (unit z).

    ``t_scene_cam`` (3,) and ``R_scene_cam`` (3, 3) float32; xn (W,), yn (H,) the normalised image coordinates.
    """
    rays = np.empty((len(v), 6), np.float32)
    rays[:, :3] = t_scene_cam
    x, y = xn[u], yn[v]
    for i in range(3):
        col = rays[:, 3 + i]
        np.multiply(x, R_scene_cam[i, 0], out=col)
        col += y * R_scene_cam[i, 1]
        col += R_scene_cam[i, 2]
    return rays


def _cast_unknown_pixels(raycaster, camera, iz, row, r0, c0, spacing, nthreads):
    """Cast the still unknown pixels of the lattice (r0::spacing, c0::spacing); writes their 1 / z into ``iz`` and table row into ``row``.

    ``camera``: (t_scene_cam, R_scene_cam, xn, yn) as for ``_pixel_rays_scene``; iz, row (H, W).
    """
    v, u = _lattice_unknown_pixels(row, r0, c0, spacing)
    if not len(v):
        return
    raw = raycaster._cast_raw(_pixel_rays_scene(*camera, v, u), nthreads)
    flat = v * row.shape[1] + u
    iz.reshape(-1)[flat] = np.float32(1.0) / raw["t_hit"]
    row.reshape(-1)[flat] = raycaster.triangle_rows(raw["geometry_ids"], raw["primitive_ids"])


def _fill_halfway(iz, row, r0, c0, spacing, pairs, fresh):
    """Fill unknown pixels of the lattice (r0::spacing, c0::spacing) halfway between known pairs on one triangle; writes iz, row.

    A filled pixel takes the pair's table row and the mean of their 1 / z (``_cast_view_adaptive``).
    ``pairs``: ((dr_a, dc_a), (dr_b, dc_b)) offsets of the two neighbours, tried in order; the
    neighbours are always known (the lattices they lie on were cast or filled before), and
    ``fresh``: no pixel of this lattice is known yet.
    """
    H, W = row.shape
    S = spacing
    for (dra, dca), (drb, dcb) in pairs:
        nr = len(range(r0, H - max(dra, drb, 0), S))
        nc = len(range(c0, W - max(dca, dcb, 0), S))
        if nr <= 0 or nc <= 0:
            continue
        d = np.s_[r0:r0 + S * nr:S, c0:c0 + S * nc:S]
        A = np.s_[r0 + dra:r0 + dra + S * nr:S, c0 + dca:c0 + dca + S * nc:S]
        B = np.s_[r0 + drb:r0 + drb + S * nr:S, c0 + dcb:c0 + dcb + S * nc:S]
        rA = row[A]
        izm = iz[A] + iz[B]
        izm *= np.float32(0.5)
        if fresh:  # every pixel is still unknown: write the fills, mark the rest unknown
            row[d] = np.where(rA == row[B], rA, UNKNOWN_ROW)
            iz[d] = izm
            fresh = False
        else:
            ok = rA == row[B]  # one triangle, or two misses (the miss row)
            ok &= row[d] == UNKNOWN_ROW
            np.copyto(iz[d], izm, where=ok)
            np.copyto(row[d], rA, where=ok)


def _refine_lattice(raycaster, camera, iz, row, spacing, nthreads):
    """Make every pixel of the spacing/2 lattice known from the known spacing one (fills, then casts); writes iz, row."""
    S, s = spacing, spacing // 2
    _fill_halfway(iz, row, 0, s, S, [((0, -s), (0, s))], True)  # between row neighbours
    _fill_halfway(iz, row, s, 0, S, [((-s, 0), (s, 0))], True)  # between column neighbours
    _fill_halfway(iz, row, s, s, S, [((-s, -s), (s, s)), ((-s, s), (s, -s))], True)  # between diagonal ones
    _cast_unknown_pixels(raycaster, camera, iz, row, 0, s, S, nthreads)
    _cast_unknown_pixels(raycaster, camera, iz, row, s, 0, S, nthreads)
    _fill_halfway(iz, row, s, s, S, [((-s, 0), (s, 0)), ((0, -s), (0, s))], False)  # from the row / column pixels just known
    _cast_unknown_pixels(raycaster, camera, iz, row, s, s, S, nthreads)


def _cast_view_adaptive(raycaster, K, T_world_cam, width, height, nthreads=0, levels=2):
    """t_hit (H*W,) float32 and per-triangle table ``row`` (H*W,) uint32 of every pixel of one view, from fewer rays.

    Casts every ``2**levels``-th pixel of every ``2**levels``-th row, then refines level by level
    (spacing S -> s = S / 2): a pixel halfway between two known pixels (horizontal, vertical or
    diagonal neighbours s away) that hit the same triangle is filled: its ray meets that
    triangle at the point halfway along the segment between the two hits (a triangle is
    convex), where 1 / z is the mean of theirs (for a plane 1 / z is affine in the normalised
    image coordinates; exact to float32 rounding), with the triangle's row; between two misses
    it misses. The pixels between samples in a row or column are filled and then cast where that
    failed, then the pixels between four samples, from either diagonal or from the pixels just
    cast. What this can miss: a surface nearer than that triangle (or in the void) which covers
    the pixel but neither sample, i.e. geometry narrower than the spacing or the tip of an
    occluder poking between two samples (measured against the full cast in
    tests/test_simulate.py: a few pixels in 10^5).
    """
    H, W = int(height), int(width)
    T_scene_cam = raycaster.T_scene_world @ T_world_cam
    xn, yn = raycaster._camera_grid(K, W, H)
    camera = (T_scene_cam[:3, 3].astype(np.float32), T_scene_cam[:3, :3].astype(np.float32), xn, yn)
    iz = np.empty((H, W), np.float32)  # 1 / z (0 on a miss): the fills average it
    row = np.full((H, W), UNKNOWN_ROW, np.uint32)
    S = 1 << int(levels)
    _cast_unknown_pixels(raycaster, camera, iz, row, 0, 0, S, nthreads)
    while S > 1:
        _refine_lattice(raycaster, camera, iz, row, S, nthreads)
        S //= 2
    with np.errstate(divide="ignore"):
        return {"t_hit": np.divide(np.float32(1.0), iz, out=iz).reshape(-1), "row": row.reshape(-1)}


def render_views(raycaster, views, fields=None, nthreads=0, adaptive=False):
    """Render several pinhole views with ONE Open3D ray cast (e.g. the D415 depth imager and its colour camera).

    ``views``: sequence of (K, T_world_cam, width, height) as for ``render_view``. ``fields``: None
    (all of ``FIELDS``), one collection of field names for every view, or a list with one
    collection (or None) per view. ``nthreads``: Embree threads (0: all cores). ``adaptive``:
    cast each view with ``_cast_view_adaptive`` (22-26 % of the rays at 1280x720, 32-38 % at 640x360;
    views asking for "uv" are cast in full). Returns a list of ``render_view`` dicts, in order.
    """
    views = list(views)
    if not views:
        raise RenderError("render_views needs at least one view")
    if fields is None or isinstance(fields, str) or (len(fields) and all(isinstance(f, str) for f in fields)):
        per_view = [_check_fields(fields)] * len(views)
    else:
        fields = list(fields)
        if len(fields) != len(views):
            raise RenderError(f"fields: got {len(fields)} entries for {len(views)} views")
        per_view = [_check_fields(f) for f in fields]
    checked = []
    for v in views:
        if len(v) != 4:
            raise RenderError("each view must be (K, T_world_cam, width, height)")
        K, T, w, h = v
        K, T, w, h = _check_K(K), _check_T(T, "T_world_cam"), int(w), int(h)
        if w <= 0 or h <= 0:
            raise RenderError(f"image size must be positive, got {w}x{h}")
        checked.append((K, T, w, h))
    if adaptive and not any("uv" in f for f in per_view):
        out = []
        for (K, T, w, h), f in zip(checked, per_view):
            raw = _cast_view_adaptive(raycaster, K, T, w, h, nthreads)
            R = (raycaster.T_scene_world @ T)[:3, :3]
            xn, yn = raycaster._camera_grid(K, w, h)
            out.append(_view_outputs(raycaster, raw, R, xn, yn, K, T, w, h, f))
        return out
    n = [w * h for _, _, w, h in checked]
    offs = np.concatenate([[0], np.cumsum(n)])
    rays = np.empty((int(offs[-1]), 6), np.float32)
    geo = [_view_rays(raycaster, K, T, w, h, rays[a:b]) for (K, T, w, h), a, b in zip(checked, offs[:-1], offs[1:])]
    raw = raycaster._cast_raw(rays, nthreads)
    out = []
    for (K, T, w, h), (R, xn, yn), a, b, f in zip(checked, geo, offs[:-1], offs[1:], per_view):
        part = {k: v[a:b] for k, v in raw.items()}
        out.append(_view_outputs(raycaster, part, R, xn, yn, K, T, w, h, f))
    return out


def render_view(raycaster, K, T_world_cam, width, height, fields=None, nthreads=0, adaptive=False):
    """Render one pinhole view of the scene.

    K (3, 3) intrinsics (pixel centres at integer coordinates, no skew), T_world_cam (4, 4) camera
    pose (camera frame x right, y down, z forward), image size in pixels. Returns dict:
    depth_mm float32 (H, W) z-depth, 0 where nothing was hit; hit bool (H, W); and, as chosen by
    ``fields`` (None: all of ``FIELDS``): normal_cam float32 (H, W, 3) unit normals of the hit
    triangles in the camera frame, facing the camera (0 on a miss); normal_scene (H, W, 3) the
    same normals in the scene frame, as stored (outward, not flipped); label uint8 (H, W);
    material int16 (H, W) (-1 on a miss); uv float32 (H, W, 2) barycentric coordinates within
    the hit triangle; geometry_id int32 (H, W) (-1 on a miss) and primitive_id; always K,
    T_world_cam and T_world_scene (float64) for the shader; on request ``SHADING_FIELDS``. ``nthreads``: Embree threads (0: all cores).
    ``adaptive``: fill the pixels between cast samples on one triangle instead of casting them
    (``_cast_view_adaptive``; not with "uv").
    """
    return render_views(raycaster, [(K, T_world_cam, width, height)], fields=[fields], nthreads=nthreads,
                        adaptive=adaptive)[0]


def blocked_segments(raycaster, T_world_frame, origin, points, tol_mm=0.5, nthreads=0):
    """(N,) bool: True where a surface lies on the segment from ``origin`` (3,) to a point
    more than ``tol_mm`` before the point (so a point on a surface sees past its own triangle).

    ``origin`` and ``points`` (mm) are in the frame that ``T_world_frame`` (4, 4) places in the
    world; ``points`` is (N, 3) (float32 or float64) or a tuple of its three (N,) columns. One
    Embree any-hit query per segment (``test_occlusions``: it stops at the first surface found):
    the ray runs along the segment shortened by ``tol_mm``, with that length as its direction's,
    and ``tfar = 1``. Points within ``tol_mm`` of the origin are never blocked. ``nthreads``:
    Embree threads (0: all cores).
    """
    o = np.asarray(origin, np.float64).reshape(-1)
    cols = tuple(points) if isinstance(points, tuple) else None
    if cols is None:
        p = np.asarray(points)
        if p.ndim != 2 or p.shape[1] != 3:
            raise RenderError(f"points must be (N, 3) or three (N,) columns, got shape {p.shape}")
        cols = (p[:, 0], p[:, 1], p[:, 2])
    if o.shape != (3,) or len(cols) != 3 or any(np.shape(c) != np.shape(cols[0]) or np.ndim(c) != 1 for c in cols):
        raise RenderError(f"origin must be (3,) and points (N, 3) or three (N,) columns, got {o.shape}")
    T = raycaster.T_scene_world @ _check_T(T_world_frame, "T_world_frame")
    d = []  # segment vectors, float32; a float64 input is differenced in float64 (world coordinates can be large)
    for c, o_i in zip(cols, o):
        c = np.asarray(c)
        d.append((c - (o_i if c.dtype == np.float64 else np.float32(o_i))).astype(np.float32, copy=False))
    dist = d[0] * d[0]
    dist += d[1] * d[1]
    dist += d[2] * d[2]
    np.sqrt(dist, out=dist)
    far = dist > np.float32(tol_mm)
    out = np.zeros(len(dist), bool)
    if not far.any():
        return out
    idx = None if far.all() else np.flatnonzero(far)
    if idx is not None:
        d, dist = [c[idx] for c in d], dist[idx]
    k = np.subtract(dist, np.float32(tol_mm))
    k /= dist  # direction = k * segment: length dist - tol
    rays = np.empty((len(dist), 6), np.float32)
    rays[:, :3] = (T[:3, :3] @ o + T[:3, 3]).astype(np.float32)
    R = T[:3, :3].astype(np.float32)
    for i in range(3):
        col = d[0] * R[i, 0]
        col += d[1] * R[i, 1]
        col += d[2] * R[i, 2]
        col *= k
        rays[:, 3 + i] = col
    hit = raycaster._test_occlusions(rays, 0.0, 1.0, nthreads)
    if idx is None:
        return hit
    out[idx] = hit
    return out


def visible_from(raycaster, origin_world, points_world, tol_mm=0.5):
    """(N,) bool: True where the segment from ``origin_world`` (3,) to each point (N, 3) is unobstructed.

    A point counts as visible when no surface lies on the segment more than ``tol_mm`` before
    the point (so a point on a surface sees past its own triangle); see ``blocked_segments``.
    """
    return ~blocked_segments(raycaster, np.eye(4), origin_world, points_world, tol_mm=tol_mm)

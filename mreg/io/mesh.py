"""Triangle meshes in mm: the ``Mesh`` value, reading mesh files with unit detection, Open3D at the edge.

A ``Mesh`` holds vertices (V, 3) float64 in mm and triangles (F, 3) int32. Files in m or mm
are recognised from the bone's plausible size (``EXTENT_RANGE_MM``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from mreg.config import UserError
# Plausible largest bounding-box extent of each bone, in mm (adult, generous).
EXTENT_RANGE_MM = {"femur": (300.0, 600.0), "tibia": (250.0, 500.0), "fibula": (250.0, 500.0),
                   "patella": (25.0, 80.0), None: (10.0, 1000.0)}


class MeshError(UserError, ValueError):
    """A mesh file that is missing, unreadable, empty or of implausible size (a UserError: the ``mreg``
    command prints it without a traceback)."""


@dataclasses.dataclass(frozen=True)
class Mesh:
    """A triangle mesh in mm: vertices (V, 3) float64, triangles (F, 3) int32."""

    vertices: np.ndarray
    triangles: np.ndarray
    name: str = ""
    source: str = ""  # file it came from, or "parametric"
    scale_to_mm: float = 1.0  # factor applied to the file's coordinates

    def transformed(self, T):
        """Copy with vertices mapped by the 4x4 transform T."""
        v = self.vertices @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]
        return dataclasses.replace(self, vertices=v)


def detect_scale_to_mm(extent, bone=None, units="auto"):
    """Factor that converts file units to mm, judged from the largest extent.

    ``units`` may be "m", "mm" or "auto". Raises MeshError when the size makes
    no sense for the bone in either unit.
    """
    lo, hi = EXTENT_RANGE_MM.get(bone, EXTENT_RANGE_MM[None])
    if units == "mm":
        scale = 1.0
    elif units == "m":
        scale = 1000.0
    elif units == "auto":
        if lo <= extent <= hi:
            scale = 1.0
        elif lo <= extent * 1000.0 <= hi:
            scale = 1000.0
        else:
            raise MeshError(
                f"mesh of {bone or 'bone'} has largest extent {extent:g} file units: neither mm "
                f"nor m gives a plausible size ({lo:g}-{hi:g} mm); pass units='mm' or 'm' if it is right"
            )
    else:
        raise MeshError(f"units must be 'auto', 'm' or 'mm', got {units!r}")
    if not lo <= extent * scale <= hi:
        raise MeshError(f"{bone or 'bone'} mesh is {extent * scale:.1f} mm long with units={units!r}; expected {lo:g}-{hi:g} mm")
    return scale


def load_mesh(path, bone=None, units="auto"):
    """Load an STL/PLY/OBJ bone mesh, converting m -> mm when needed. Returns a Mesh."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise MeshError(f"mesh file not found: {path} (set MREG_ANATOMY_DIR or the config's anatomy.dir)")
    if path.suffix.lower() not in (".stl", ".ply", ".obj", ".off", ".gltf", ".glb"):
        raise MeshError(f"unsupported mesh format {path.suffix!r}: use STL, PLY or OBJ")
    m = o3d.io.read_triangle_mesh(str(path))
    m.remove_duplicated_vertices()
    m.remove_unreferenced_vertices()
    v = np.asarray(m.vertices, dtype=np.float64)
    f = np.asarray(m.triangles, dtype=np.int32)
    if len(v) < 4 or len(f) < 4:
        raise MeshError(f"{path}: no usable triangles (read {len(v)} vertices, {len(f)} triangles)")
    if not np.all(np.isfinite(v)):
        raise MeshError(f"{path}: vertices hold NaN or inf")
    extent = float(np.max(v.max(0) - v.min(0)))
    scale = detect_scale_to_mm(extent, bone, units)
    return Mesh(vertices=v * scale, triangles=f, name=bone or path.stem, source=str(path), scale_to_mm=scale)


def to_open3d(mesh):
    """Mesh -> open3d.geometry.TriangleMesh (with vertex normals)."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.array(mesh.vertices, dtype=np.float64)),
                                  o3d.utility.Vector3iVector(np.array(mesh.triangles, dtype=np.int32)))
    m.compute_vertex_normals()
    return m


def read_only(mesh):
    """The mesh with its vertex and triangle arrays marked read-only (for meshes shared from a cache)."""
    for a in (mesh.vertices, mesh.triangles):
        a.setflags(write=False)
    return mesh


def raycasting_scene(meshes):
    """An Open3D ``RaycastingScene`` of the meshes (a list; geometry ids in list order), float32."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    for m in meshes:
        scene.add_triangles(o3d.core.Tensor(np.asarray(m.vertices, np.float32)),
                            o3d.core.Tensor(np.asarray(m.triangles, np.uint32)))
    return scene

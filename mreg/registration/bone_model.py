"""The pre-operative femur model as registration needs it, in the model file's own frame.

``load_bone_model`` reads a femur mesh (any orientation and position, mm or m), finds its
anatomical frame (``mreg.sim.femur_frame.femur_anatomical_frame``) and builds (or reads from the
cache) the closest-point field over the distal region *along the mechanical axis*: the
vertices within ``length_mm`` of the distal-most vertex, heights measured along
``FemurFrame.mechanical_axis``, plus ``margin_mm`` (``field.region_bounds``). The distal
vertices and their area-weighted normals serve FPFH features and the visible-surface
centroids of the global initialisation. Everything is in the model file's coordinates, mm.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from mreg.geometry.normals import vertex_normals
from mreg.io.mesh import EXTENT_RANGE_MM, MeshError, load_mesh
from mreg.registration.field import ClosestPointField, cached_field


class BoneModel(NamedTuple):
    """A femur model: mesh, anatomical frame, closest-point field of the distal region (model frame, mm)."""

    mesh: object                 # mreg.io.mesh.Mesh (vertices mm)
    frame: object                # mreg.sim.femur_frame.FemurFrame
    field: ClosestPointField     # over the distal region (+ margin)
    field_path: str              # its cache file
    distal_vertices: np.ndarray  # (M, 3) float64: vertices within length_mm of the distal end
    distal_normals: np.ndarray   # (M, 3) float64 unit outward vertex normals (area-weighted)
    distal_centre: np.ndarray    # (3,) the frame's distal centre (midpoint of the epicondyles)
    length_mm: float             # the distal region's length along the mechanical axis


def distal_mask(vertices, frame, length_mm):
    """Vertices (V,) bool within length_mm of the distal-most vertex along the mechanical axis."""
    h = np.asarray(vertices, np.float64) @ frame.mechanical_axis
    return h <= h.min() + length_mm


def load_bone_model(mesh_or_path, side="right", voxel_mm=1.0, length_mm=120.0, margin_mm=15.0, cache_dir=None,
                    units="auto", region="distal"):
    """A BoneModel from a femur Mesh or mesh file (STL/PLY/OBJ).

    region: "distal" (the field over the distal length_mm along the mechanical axis) or "full"
    (the whole bone; distal_vertices are still the distal ones).

    Raises mreg.io.mesh.MeshError when the file is missing or unreadable, the size fits
    neither mm nor m for a femur, or the shape is not that of a femur of this side.
    """
    from mreg.sim.femur_frame import femur_anatomical_frame

    if isinstance(mesh_or_path, (str, Path)):
        mesh = load_mesh(mesh_or_path, bone="femur", units=units)
    else:
        mesh = mesh_or_path
        extent = float(np.max(np.ptp(np.asarray(mesh.vertices), 0)))
        lo, hi = EXTENT_RANGE_MM["femur"]
        if not lo <= extent <= hi:
            raise MeshError(f"femur model is {extent:.1f} mm long (expected {lo:g}-{hi:g} mm): wrong units?")
    name = getattr(mesh, "source", "") or getattr(mesh, "name", "") or "the mesh"
    try:
        frame = femur_anatomical_frame(mesh, side)
    except MeshError as e:
        raise MeshError(f"{name}: not usable as a {side} femur model: {e}") from None
    except (ValueError, IndexError, np.linalg.LinAlgError) as e:  # e.g. a hull or fit on a shape unlike a femur
        raise MeshError(f"{name}: not usable as a {side} femur model: its shape does not fit a femur "
                                f"({type(e).__name__}: {e})") from None
    field, path = cached_field(mesh, voxel_mm=voxel_mm, region=region, length_mm=length_mm, margin_mm=margin_mm,
                                 cache_dir=cache_dir, axis=frame.mechanical_axis)
    keep = distal_mask(mesh.vertices, frame, length_mm)
    normals = vertex_normals(mesh.vertices, mesh.triangles)
    return BoneModel(mesh=mesh, frame=frame, field=field, field_path=str(path),
                     distal_vertices=np.asarray(mesh.vertices, np.float64)[keep], distal_normals=normals[keep],
                     distal_centre=np.asarray(frame.distal_centre, np.float64).copy(), length_mm=float(length_mm))

"""The scene's vocabulary: its materials, the labels of the bones, the ``SceneMesh`` part, ``SceneError``.

Material ids are indices into ``MATERIALS``; the renderer, the shader and the D415 model read them.
"""

from __future__ import annotations

import dataclasses

from mreg.io.frames import LABELS, LABEL_NAMES
from mreg.io.mesh import Mesh


class SceneError(ValueError):
    """Bad scene parameters or a knee that lacks what the scene needs."""


MATERIALS = ("bone", "cartilage", "skin", "fat", "muscle", "remnant", "metal", "drape", "table", "rig",
             # the clutter of props.py (appended: the first ten keep their ids)
             "glove", "gauze", "gauze_bloody", "plastic", "marker", "drape_blue", "drape_green", "floor", "wall",
             "equipment")
DRAPE_MATERIALS = ("drape", "drape_blue", "drape_green")  # teal, blue, green
MATERIAL_IDS = {m: i for i, m in enumerate(MATERIALS)}

BONE_LABELS = {"femur": LABELS["femur"], "tibia": LABELS["tibia"], "fibula": LABELS["tibia"], "patella": LABELS["patella"]}


@dataclasses.dataclass(frozen=True)
class SceneMesh:
    """One scene part: ``mesh`` (mm, femur frame), ground-truth ``label`` (LABELS) and ``material`` (MATERIALS)."""

    mesh: Mesh
    label: int
    material: str
    name: str = ""

    def __post_init__(self):
        if int(self.label) not in LABEL_NAMES:
            raise SceneError(f"scene part {self.name!r}: label {self.label} is not one of {sorted(LABEL_NAMES)}")
        if self.material not in MATERIAL_IDS:
            raise SceneError(f"scene part {self.name!r}: material {self.material!r} is not one of {MATERIALS}")
        if len(self.mesh.triangles) == 0:
            raise SceneError(f"scene part {self.name!r} has no triangles")

    @property
    def material_id(self):
        return MATERIAL_IDS[self.material]

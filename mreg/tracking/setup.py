"""What a tracking run needs before its first frame: the femur model to register to."""

from __future__ import annotations


def femur_mesh_for(cfg, sim_knee=None):
    """The pre-operative femur mesh: ``cfg.anatomy.femur`` if set, else the twin's own femur (the
    knee of a sim source, parametric or not), else FemurR of the anatomy folder."""
    from mreg.sim import anatomy

    if cfg.anatomy.femur:
        return anatomy.load_mesh(cfg.anatomy.femur, bone="femur")
    if sim_knee is not None:
        return sim_knee.meshes["femur"]
    return anatomy.load_bone("femur", cfg.sim.anatomy_dir or None)


def load_model_for(cfg, sim_knee=None):
    """The BoneModel (mesh, anatomical frame, closest-point field) of the run's femur."""
    from mreg.registration.bone_model import load_bone_model

    f = cfg.field
    return load_bone_model(femur_mesh_for(cfg, sim_knee), side=cfg.anatomy.side, voxel_mm=f.voxel_mm,
                           length_mm=f.length_mm, margin_mm=f.margin_mm, cache_dir=f.cache_dir or None)

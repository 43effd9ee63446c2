"""What a tracking run needs before its first frame: the femur model to register to."""

from __future__ import annotations


def femur_mesh_for(cfg, sim_knee=None):
    """(mesh, side) of the pre-operative femur.

    With the twin as source (``cfg.source == "sim"``): the twin's own femur, the mesh of the
    knee the frames show (``sim_knee``, else session 0's knee of ``cfg.sim``), in the femur frame
    of the frames' truth: the drawn (possibly deformed) population femur, or ``cfg.anatomy.femur``
    moved into the twin's femur frame (``tracking.run.open_source`` hands it to the twin). Else
    ``cfg.anatomy.femur``, else FemurR.stl of the sim config's anatomy folder.
    """
    from mreg.io.mesh import load_mesh
    from mreg.sim import anatomy

    if sim_knee is None and str(cfg.source) == "sim":
        from mreg.sim.anatomy import session_knee

        sim_knee = session_knee(sim_config_for(cfg), 0)
    if sim_knee is not None:
        return sim_knee.meshes["femur"], sim_knee.side
    if cfg.anatomy.femur:
        return load_mesh(cfg.anatomy.femur, bone="femur"), cfg.anatomy.side
    return anatomy.load_bone("femur", cfg.sim.anatomy.dir or None), cfg.anatomy.side


def sim_config_for(cfg):
    """The track config's ``sim`` block, showing ``cfg.anatomy.femur`` when that is set and the twin's
    ``anatomy.femur`` is not (the twin then shows the patient's femur)."""
    if cfg.anatomy.femur and not cfg.sim.anatomy.femur:
        cfg.sim.anatomy.femur = str(cfg.anatomy.femur)
    return cfg.sim


def load_model_for(cfg, sim_knee=None):
    """The BoneModel (mesh, anatomical frame, closest-point field) of the run's femur."""
    from mreg.registration.bone_model import load_bone_model

    f = cfg.field
    mesh, side = femur_mesh_for(cfg, sim_knee)
    return load_bone_model(mesh, side=side, voxel_mm=f.voxel_mm,
                           length_mm=f.length_mm, margin_mm=f.margin_mm, cache_dir=f.cache_dir or None)

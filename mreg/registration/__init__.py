"""Registration of a segmented point set to the pre-operative bone model (paper section III-A).

Gauss-Newton point-to-plane ICP in JAX against a precomputed closest-point field. The solver
is ``mreg.registration.icp.icp`` / ``icp_batch`` (pose convention there: ``pose = T_model_points``,
i.e. T_femur_cam for camera points). Submodules: field, correspondences, kernels, priors, icp, hip, init,
bone_model (the femur model in its file frame), global_init (registration from scratch), decision
(accept / reject), diff, synthetic, register_cli. The names below are imported lazily, so that importing the
package (e.g. for ``register_cli.add_args``) does not load JAX or Open3D.
"""

import importlib

_EXPORTS = {
    "VertexModel": "correspondences", "brute_force_nn": "correspondences", "mesh_exact_correspond": "correspondences",
    "ClosestPointField": "field", "FieldError": "field", "build_field": "field", "cached_field": "field",
    "load_field": "field", "save_field": "field",
    "HipPrior": "priors", "PosePrior": "priors", "pose_prior": "priors", "ICPConfig": "icp", "ICPResult": "icp", "RegistrationError": "icp", "check_result": "icp",
    "status_messages": "icp", "summary": "icp", "pad_points": "icp",
    "BoneModel": "bone_model", "load_bone_model": "bone_model",
    "GlobalConfig": "global_init", "GlobalResult": "global_init", "global_register": "global_init",
    "Decision": "decision", "DecisionConfig": "decision", "decide": "decision", "expected_residual_mm": "decision",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"mreg.registration.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'mreg.registration' has no attribute {name!r}")

"""Geometry: SE(3) in JAX (``se3``) and NumPy float64 (``se3_np``), fits, normals, the pinhole camera, pose errors.

Conventions for the whole code base, stated here once:

- ``T_a_b`` is a 4x4 homogeneous rigid transform that maps frame-b coordinates into frame a
  (``p_a = T_a_b @ p_b``); lengths are mm, angles rad unless a name says ``_deg``.
- A twist is ``xi = (v, w)`` = (rho, phi): ``v`` the translational part (mm) first, ``w`` the
  rotation vector (rad) second, as in jaxlie. Updates are right-multiplicative,
  ``T <- T @ exp(delta)``: ``delta`` lives in the body frame of ``T``.
- Cameras: x right, y down, z forward along the optical axis (librealsense); ``look_at``
  returns ``T_world_cam``.

``se3`` is for jitted code (float32 on the device), ``se3_np`` for the simulator and host-side
bookkeeping (float64); both follow these conventions. ``fitting`` holds the least-squares
sphere; ``normals`` the mesh and point-cloud normals.
"""

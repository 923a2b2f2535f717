"""Named frames of docs/conventions.md as data: camera mount and map -> NED.

- vehicle v: body FRD; camera c: OpenCV optical (x right, y down, z along the axis);
- map i: z up (ENU-like); NED: the autopilot's local frame.
"""
from __future__ import annotations

import numpy as np

from estimator import lie

# Optical axes expressed in a forward-right-down "camera body" frame: z_c = forward,
# x_c = right, y_c = down. Columns are the optical x, y, z axes.
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0],
                           [1.0, 0.0, 0.0],
                           [0.0, 1.0, 0.0]])

# Default map (ENU-like) -> NED: x_ned = y_map, y_ned = x_map, z_ned = -z_map.
R_NED_MAP_ENU = np.array([[0.0, 1.0, 0.0],
                          [1.0, 0.0, 0.0],
                          [0.0, 0.0, -1.0]])


def camera_mount(position=(0.0, 0.0, 0.0), rpy_deg=(0.0, 0.0, 0.0)) -> np.ndarray:
    """T_cv (4, 4): vehicle -> camera optical frame for a camera whose FRD "camera body"
    sits at ``position`` (m, vehicle FRD) rotated by ZYX ``rpy_deg`` from the vehicle axes.

    ``rpy_deg = (0, 0, 0)`` is a forward-looking camera (c_x = v_y, c_y = v_z, c_z = v_x);
    a camera tilted 20 deg down is ``rpy_deg = (0, -20, 0)``.
    """
    pos = np.asarray(position, dtype=float)
    rpy = np.radians(np.asarray(rpy_deg, dtype=float))
    if pos.shape != (3,) or rpy.shape != (3,):
        raise ValueError(f"camera mount: position and rpy_deg need 3 values each, got {pos.shape} and {rpy.shape}")
    R_vc = lie.euler_zyx_to_rotation(*rpy) @ R_BODY_OPTICAL
    return lie.se3_inverse(lie.make_transform(R_vc, pos))


def map_to_ned(R_ned_map=None, t_ned_map=None) -> np.ndarray:
    """T_ned_map (4, 4): map -> NED (default: the ENU swap of the conventions, no offset)."""
    R = R_NED_MAP_ENU if R_ned_map is None else lie.check_rotation(R_ned_map, "R_ned_map")
    t = np.zeros(3) if t_ned_map is None else np.asarray(t_ned_map, dtype=float)
    return lie.make_transform(R, t)


def mount_parameters(T_cv) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`camera_mount`: (position (3,) m, rpy_deg (3,)) of a mount T_cv."""
    T_vc = lie.se3_inverse(T_cv)
    R_vcb = T_vc[:3, :3] @ R_BODY_OPTICAL.T
    return T_vc[:3, 3].copy(), np.degrees(lie.rotation_to_euler_zyx(R_vcb))


def ned_from_config(map_cfg: dict) -> np.ndarray:
    """T_ned_map (4, 4) from the [map] section: rotation preset, heading, offset."""
    base = R_NED_MAP_ENU if map_cfg["ned_rotation"] == "enu" else np.eye(3)
    Rz = lie.euler_zyx_to_rotation(0.0, 0.0, np.radians(map_cfg["yaw_deg"]))  # map heading, about its vertical
    return map_to_ned(base @ Rz, map_cfg["ned_offset"])

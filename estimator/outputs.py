"""The vehicle pose and its covariance in the frames the autopilot and the bus use:
map and local NED, (x, y, z, roll, pitch, yaw) with the 6x6 covariance transformed from the
filter's se(3) covariance (VISION_POSITION_ESTIMATE, docs/conventions.md)."""
from __future__ import annotations

import math

import numpy as np

from estimator import lie
from estimator.frames import R_NED_MAP_ENU
from estimator.linalg import sym

__all__ = ["pose_output_jacobian", "pose_outputs"]


def euler_rate_matrix(rpy: np.ndarray) -> np.ndarray:
    """d(roll, pitch, yaw)/d theta for R = R_bar exp(theta^) (body-frame rotation), ZYX: the
    Euler rates of a body rate w are euler_rate_matrix(rpy) @ w."""
    if np.shape(rpy) == (3,):   # one attitude (per frame and per estimate sent), in Python floats
        r1, p1 = float(rpy[0]), float(rpy[1])
        s1, c1, t1, i1 = math.sin(r1), math.cos(r1), math.tan(p1), 1.0 / math.cos(p1)
        return np.array([[1.0, s1 * t1, c1 * t1], [0.0, c1, -s1], [0.0, s1 * i1, c1 * i1]])
    r, p = rpy[..., 0], rpy[..., 1]
    sr, cr, tp = np.sin(r), np.cos(r), np.tan(p)
    icp = 1.0 / np.cos(p)
    z, o = np.zeros_like(r), np.ones_like(r)
    return np.stack([np.stack([o, sr * tp, cr * tp], -1),
                     np.stack([z, cr, -sr], -1),
                     np.stack([z, sr * icp, cr * icp], -1)], -2)


def pose_output_jacobian(T_vi, R_out_map=None) -> np.ndarray:
    """J (..., 6, 6) = d(x, y, z, roll, pitch, yaw)/d dxi of the vehicle pose in an output
    frame o (position R_om p_map + t, attitude of the body w.r.t. o, ZYX Euler).

    With T_vi = exp(dxi^) T_bar_vi, T_iv = T_bar_iv exp(-dxi^): the position moves by
    -C_iv rho and the attitude by a body-frame rotation -phi, hence
    J = [[-R_om C_iv, 0], [0, -E^-1]] with E^-1 the ZYX Euler-rate matrix.
    """
    T_vi = np.asarray(T_vi, dtype=float)
    R_om = np.eye(3) if R_out_map is None else np.asarray(R_out_map, dtype=float)
    C_iv = np.swapaxes(T_vi[..., :3, :3], -1, -2)
    R_ob = R_om @ C_iv
    rpy = lie.rotation_to_euler_zyx(R_ob, validate=False)
    J = np.zeros(T_vi.shape[:-2] + (6, 6))
    J[..., :3, :3] = -R_ob
    J[..., 3:, 3:] = -euler_rate_matrix(rpy)
    return J


def pose_outputs(T_vi, P, R_ned_map=None, t_ned_map=None) -> dict:
    """Vehicle pose in the map frame and in NED, with 6x6 covariances of
    (x, y, z, roll, pitch, yaw) transformed from the se(3) covariance P (J P J^T, see
    :func:`pose_output_jacobian`), as VISION_POSITION_ESTIMATE needs it.

    ``R_ned_map`` (3, 3) defaults to the ENU -> NED swap, ``t_ned_map`` (3,) to zero.
    Returns position_map (..., 3), R_map_body (..., 3, 3), rpy_map, position_ned,
    R_ned_body, rpy_ned (..., 3), q_ned (..., 4) (w, x, y, z), cov_xyz_rpy_map and
    cov_xyz_rpy_ned (..., 6, 6). Euler angles are ZYX of body FRD w.r.t. the frame.
    """
    T_vi = np.asarray(T_vi, dtype=float)
    P = np.asarray(P, dtype=float)
    R_nm = R_NED_MAP_ENU if R_ned_map is None else lie.check_rotation(R_ned_map, "R_ned_map")
    t_nm = np.zeros(3) if t_ned_map is None else np.asarray(t_ned_map, dtype=float)
    C_iv = np.swapaxes(T_vi[..., :3, :3], -1, -2)
    p_map = -(C_iv @ T_vi[..., :3, 3:])[..., 0]
    R_nb = R_nm @ C_iv
    J_map = pose_output_jacobian(T_vi)
    J_ned = pose_output_jacobian(T_vi, R_nm)
    Jt = lambda J: np.swapaxes(J, -1, -2)  # noqa: E731
    return {
        "position_map": p_map,
        "R_map_body": C_iv,
        "rpy_map": lie.rotation_to_euler_zyx(C_iv, validate=False),
        "position_ned": p_map @ R_nm.T + t_nm,
        "R_ned_body": R_nb,
        "rpy_ned": lie.rotation_to_euler_zyx(R_nb, validate=False),
        "q_ned": lie.rotation_to_quaternion(R_nb, validate=False),
        "cov_xyz_rpy_map": sym(J_map @ P @ Jt(J_map)),
        "cov_xyz_rpy_ned": sym(J_ned @ P @ Jt(J_ned)),
    }

"""The fake autopilot's scoring of one estimate it received: a VISION_POSITION_ESTIMATE or
ODOMETRY decoded (by field name, as MAVSDK's MavlinkDirectServer gives it) into a
:class:`link.types.VisionReport`, with its error against the truth at its time of validity.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

from estimator import lie
from link.types import VisionEstimate, VisionReport, upper_to_cov


def _nan(v) -> float:
    return float("nan") if v is None else float(v)


def decode_estimate(name: str, f: dict) -> tuple[VisionEstimate, np.ndarray]:
    """The estimate of a VISION_POSITION_ESTIMATE or ODOMETRY's fields, and its rotation (NED <- body)."""
    if name == "VISION_POSITION_ESTIMATE":
        est = VisionEstimate(time_us=int(f["usec"]), position_ned=np.array([f["x"], f["y"], f["z"]], float),
                             rpy=np.array([f["roll"], f["pitch"], f["yaw"]], float),
                             covariance=upper_to_cov([_nan(c) for c in f["covariance"]]),
                             reset_counter=int(f["reset_counter"]))
        return est, lie.euler_zyx_to_rotation(*est.rpy)
    q = np.array([_nan(c) for c in f["q"]])
    R_est = lie.quaternion_to_rotation(q / np.linalg.norm(q))
    R_ned_body = R_est
    vb = np.array([_nan(f["vx"]), _nan(f["vy"]), _nan(f["vz"])])
    est = VisionEstimate(time_us=int(f["time_usec"]), position_ned=np.array([f["x"], f["y"], f["z"]], float),
                         rpy=lie.rotation_to_euler_zyx(R_est),
                         covariance=upper_to_cov([_nan(c) for c in f["pose_covariance"]]),
                         reset_counter=int(f["reset_counter"]), quality=int(f["quality"]),
                         velocity_ned=None if not np.isfinite(vb).all() else R_ned_body @ vb)
    return est, R_est


def vision_report(name: str, f: dict, truth: Callable[[float], tuple], offset_us: int,
                  ekf_noise: Callable[[np.ndarray], dict | None]) -> VisionReport:
    """The report of message ``name`` with fields ``f`` (``_fused`` set by the intake), scored
    against ``truth(t_s)`` at its time of validity on the true clock (the reported one less
    ``offset_us``); a fused one gets ``f["_ekf_noise"] = ekf_noise(covariance)``."""
    est, R_est = decode_estimate(name, f)
    # time of validity on the reported clock -> true time
    t_true_s = (est.time_us - offset_us) / 1e6
    p, _, rpy, *_ = truth(t_true_s)
    p, rpy = np.asarray(p, float), np.asarray(rpy, float)
    R_true = lie.euler_zyx_to_rotation(*rpy)
    rot_err = float(np.linalg.norm(lie.so3_log(lie.project_to_rotation(R_true.T @ R_est))))
    if f.get("_fused"):
        f["_ekf_noise"] = ekf_noise(est.covariance)
    return VisionReport(kind=name, estimate=est, truth_position_ned=p, truth_rpy=rpy,
                        position_error=est.position_ned - p, rotation_error_rad=rot_err, fields=f)

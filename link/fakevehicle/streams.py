"""What the fake autopilot streams: the fields (by name, as MAVSDK's MavlinkDirectServer takes
them) of ATTITUDE, LOCAL_POSITION_NED, HIGHRES_IMU and ODOMETRY from its navigation state, and
of HIGHRES_IMU from one IMU sample.
"""
from __future__ import annotations

import numpy as np

from estimator import lie

GRAVITY_NED = np.array([0.0, 0.0, 9.80665])

#: The messages streamed from the navigation state (:func:`state_fields`).
STATE_MESSAGES = ("ATTITUDE", "LOCAL_POSITION_NED", "HIGHRES_IMU", "ODOMETRY")


def imu_sample_fields(time_usec: int, acc, gyro) -> dict:
    """HIGHRES_IMU of one IMU sample (accelerometer and gyro; the rest fixed)."""
    return {"time_usec": time_usec, "xacc": acc[0], "yacc": acc[1],
            "zacc": acc[2], "xgyro": gyro[0], "ygyro": gyro[1], "zgyro": gyro[2],
            "xmag": 0.2, "ymag": 0.0, "zmag": 0.4, "abs_pressure": 1013.25,
            "diff_pressure": 0.0, "pressure_alt": 0.0, "temperature": 20.0,
            "fields_updated": 0x003F, "id": 0}


def state_fields(name: str, t_us: int, p: np.ndarray, v: np.ndarray, rpy: np.ndarray, w: np.ndarray,
                 a: np.ndarray) -> dict:
    """Message ``name`` (one of :data:`STATE_MESSAGES`) at reported time ``t_us`` of position
    ``p``, velocity ``v`` and acceleration ``a`` (NED), attitude ``rpy`` and body rates ``w``."""
    if name == "ATTITUDE":
        return {"time_boot_ms": t_us // 1000, "roll": rpy[0], "pitch": rpy[1], "yaw": rpy[2],
                "rollspeed": w[0], "pitchspeed": w[1], "yawspeed": w[2]}
    if name == "LOCAL_POSITION_NED":
        return {"time_boot_ms": t_us // 1000, "x": p[0], "y": p[1], "z": p[2],
                "vx": v[0], "vy": v[1], "vz": v[2]}
    if name == "HIGHRES_IMU":
        R_ned_body = lie.euler_zyx_to_rotation(*rpy)
        f_body = R_ned_body.T @ (a - GRAVITY_NED)  # specific force: an IMU at rest reads -g
        return {"time_usec": t_us, "xacc": f_body[0], "yacc": f_body[1], "zacc": f_body[2],
                "xgyro": w[0], "ygyro": w[1], "zgyro": w[2], "xmag": 0.2, "ymag": 0.0,
                "zmag": 0.4, "abs_pressure": 1013.25, "diff_pressure": 0.0,
                "pressure_alt": -p[2], "temperature": 20.0, "fields_updated": 0x1FFF, "id": 0}
    if name == "ODOMETRY":
        R = lie.euler_zyx_to_rotation(*rpy)
        vb = R.T @ v
        return {"time_usec": t_us, "frame_id": 1, "child_frame_id": 12, "x": p[0], "y": p[1],
                "z": p[2], "q": [float(c) for c in lie.rotation_to_quaternion(R)],
                "vx": vb[0], "vy": vb[1], "vz": vb[2], "rollspeed": w[0], "pitchspeed": w[1],
                "yawspeed": w[2], "pose_covariance": [0.0] * 21, "velocity_covariance": [0.0] * 21,
                "reset_counter": 0, "estimator_type": 2, "quality": 100}
    raise ValueError(f"fake autopilot: no stream {name!r}; expected one of {STATE_MESSAGES}")

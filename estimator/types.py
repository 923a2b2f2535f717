"""The estimator's inputs and output as typed values: the body twist and the IMU sample it
propagates on, and the pose estimate it sends (``link`` puts them on and takes them off the wire).

Times are integers in microseconds on the VEHICLE's clock (microseconds since the
autopilot's boot, the clock of its own time_boot_ms / time_usec fields), see
docs/conventions.md "MAVLink output".
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def vec3(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float).reshape(-1)
    if a.shape != (3,):
        raise ValueError(f"{name}: expected 3 values, got shape {np.shape(x)}")
    return a


@dataclass(frozen=True)
class Twist:
    """Body twist input for the motion model (eqs. [8]-[9]): v, omega in the vehicle frame FRD.

    time_us: vehicle clock; v_body (3,) m/s; w_body (3,) rad/s; source: which messages made it
    (e.g. "LOCAL_POSITION_NED+ATTITUDE" or "ODOMETRY").
    """

    time_us: int
    v_body: np.ndarray
    w_body: np.ndarray
    source: str

    def __post_init__(self):
        object.__setattr__(self, "v_body", vec3(self.v_body, "Twist.v_body"))
        object.__setattr__(self, "w_body", vec3(self.w_body, "Twist.w_body"))


@dataclass(frozen=True)
class ImuSample:
    """HIGHRES_IMU: specific force (3,) m/s^2 and gyro (3,) rad/s in body FRD."""

    time_us: int
    accel: np.ndarray
    gyro: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "accel", vec3(self.accel, "ImuSample.accel"))
        object.__setattr__(self, "gyro", vec3(self.gyro, "ImuSample.gyro"))


@dataclass(frozen=True)
class VisionEstimate:
    """One pose estimate for the autopilot (VISION_POSITION_ESTIMATE / ODOMETRY).

    time_us: time of validity (frame capture time) on the vehicle clock; position_ned (3,);
    rpy (3,) ZYX roll, pitch, yaw of body FRD w.r.t. NED; covariance (6, 6) of
    (x, y, z, roll, pitch, yaw); reset_counter: increments on every re-initialisation, taken
    modulo 256 (a uint8 on the wire; PX4 and ArduPilot look for a change, not a value);
    quality 0-100; velocity_ned (3,) or None; velocity_covariance (3, 3) or None.
    """

    time_us: int
    position_ned: np.ndarray
    rpy: np.ndarray
    covariance: np.ndarray
    reset_counter: int = 0
    quality: int = 100
    velocity_ned: np.ndarray | None = None
    velocity_covariance: np.ndarray | None = None

    def __post_init__(self):
        if not isinstance(self.time_us, (int, np.integer)) or self.time_us < 0:
            raise ValueError(f"VisionEstimate.time_us: expected a vehicle-clock time in us (int >= 0), "
                             f"got {self.time_us!r}")
        object.__setattr__(self, "position_ned", vec3(self.position_ned, "VisionEstimate.position_ned"))
        object.__setattr__(self, "rpy", vec3(self.rpy, "VisionEstimate.rpy"))
        C = np.asarray(self.covariance, dtype=float)
        if C.shape != (6, 6):
            raise ValueError(f"VisionEstimate.covariance: expected (6, 6), got {C.shape}")
        object.__setattr__(self, "covariance", C)
        if self.velocity_ned is not None:
            object.__setattr__(self, "velocity_ned", vec3(self.velocity_ned, "VisionEstimate.velocity_ned"))
        if self.velocity_covariance is not None:
            V = np.asarray(self.velocity_covariance, dtype=float)
            if V.shape != (3, 3):
                raise ValueError(f"VisionEstimate.velocity_covariance: expected (3, 3), got {V.shape}")
            object.__setattr__(self, "velocity_covariance", V)
        if not 0 <= int(self.quality) <= 100:
            raise ValueError(f"VisionEstimate.quality: expected 0-100, got {self.quality}")
        if isinstance(self.reset_counter, bool) or not isinstance(self.reset_counter, (int, np.integer)) \
                or self.reset_counter < 0:
            raise ValueError(f"VisionEstimate.reset_counter: expected a count (int >= 0), got {self.reset_counter!r}")
        object.__setattr__(self, "reset_counter", int(self.reset_counter) % 256)


__all__ = ["Twist", "ImuSample", "VisionEstimate"]

"""``tagnav sitl``'s mission: the commanded path (a figure in front of the tag wall, or a pass
along it) and where it is centred.

ArduCopter's GUIDED mode takes SET_POSITION_TARGET_LOCAL_NED's position, velocity and
acceleration as a kinematic target that it advances between messages
(``ModeGuided::posvelaccel_control_run`` -> ``AC_PosControl::input_pos_vel_accel_NE_m``:
``update_pos_vel_accel_xy`` with the target's velocity and acceleration), and shapes its own
desired state onto it with its acceleration and jerk limits (``shape_pos_vel_accel_xy``:
``WPNAV_ACCEL``, and ``PSC_JERK_XY`` capped at 0.5 sqrt(WPNAV_ACCEL x ATC_ACCEL_R/P_MAX x g),
``AC_PosControl::set_max_speed_accel_NE_m``). A target it can follow without trailing is one
whose acceleration and jerk stay within those limits and whose position, velocity and
acceleration agree: the pass is such a profile (:func:`scurve`), sent with its acceleration.
"""
from __future__ import annotations

import math

import numpy as np

GRAVITY = 9.80665
# ArduPilot's defaults (AC_WPNav.h WPNAV_ACCELERATION, AC_PosControl.h POSCONTROL_JERK_NE_MSSS,
# AC_AttitudeControl.h AC_ATTITUDE_CONTROL_ACCEL_RP_MAX_DEFAULT_CDSS)
WPNAV_ACCEL_DEFAULT_CMSS = 250.0
PSC_JERK_XY_DEFAULT = 5.0
ATC_ACCEL_RP_MAX_DEFAULT_CDSS = 110000.0


def horizontal_limits(params: dict) -> tuple[float, float]:
    """(acceleration m/s^2, jerk m/s^3) GUIDED's horizontal shaping works within for these SITL
    parameters (ArduPilot's defaults where one is not given)."""
    accel = float(params.get("WPNAV_ACCEL", WPNAV_ACCEL_DEFAULT_CMSS)) / 100.0
    jerk = float(params.get("PSC_JERK_XY", PSC_JERK_XY_DEFAULT))
    snap_cdss = min(float(params.get("ATC_ACCEL_R_MAX", ATC_ACCEL_RP_MAX_DEFAULT_CDSS)),
                    float(params.get("ATC_ACCEL_P_MAX", ATC_ACCEL_RP_MAX_DEFAULT_CDSS)))
    snap = math.radians(snap_cdss / 100.0) * GRAVITY
    if snap > 0:
        jerk = min(jerk, 0.5 * math.sqrt(accel * snap))
    return accel, jerk


def scurve(length: float, speed: float, accel: float, jerk: float) -> list[tuple[float, float]]:
    """A rest-to-rest move over ``length`` (m) at up to ``speed``, ``accel`` and ``jerk``: the
    seven (duration s, jerk m/s^3) segments of the jerk-limited profile. Raises ValueError when
    the move is too short to reach ``speed`` within the limits."""
    if min(length, speed, accel, jerk) <= 0:
        raise ValueError(f"scurve: length, speed, accel and jerk must be > 0, got {length}, {speed}, {accel}, {jerk}")
    tj = min(accel / jerk, math.sqrt(speed / jerk))   # the jerk phase (accel reaches jerk * tj <= accel)
    ta = speed / (jerk * tj) - tj                        # at constant acceleration (0 unless accel binds)
    d_acc = speed * (2 * tj + ta) / 2                     # the speed-up's length (mean speed speed / 2)
    if 2 * d_acc > length * (1 + 1e-9):
        raise ValueError(f"a move of {length:.2f} m cannot reach {speed:g} m/s within {accel:g} m/s^2 and "
                         f"{jerk:g} m/s^3 (it needs {2 * d_acc:.2f} m): raise WPNAV_ACCEL / PSC_JERK_XY "
                         "(--param) or lower --speed")
    tv = max(length - 2 * d_acc, 0.0) / speed
    return [(tj, jerk), (ta, 0.0), (tj, -jerk), (tv, 0.0), (tj, -jerk), (ta, 0.0), (tj, jerk)]


def scurve_at(segments: list[tuple[float, float]], t: float) -> tuple[float, float, float]:
    """(distance, speed, acceleration) ``t`` s into the move (held at its ends)."""
    s = v = a = 0.0
    t = max(t, 0.0)
    for dur, j in segments:
        tau = min(t, dur)
        s, v, a = s + v * tau + a * tau ** 2 / 2 + j * tau ** 3 / 6, v + a * tau + j * tau ** 2 / 2, a + j * tau
        t -= tau
        if t <= 0:
            break
    if t > 0:   # past the end: at rest
        a = v = 0.0
    return s, v, a


class Pattern:
    """The commanded path in NED (from the EKF origin): a figure in front of the wall, or a
    pass along it at a given speed; both face the wall (yaw ``yaw_rad``).

    The pass goes back and forth over 2 m along the wall with 1 s holds, each leg the
    jerk-limited profile of ``MARGIN`` x ``limits`` (GUIDED's acceleration m/s^2 and jerk m/s^3:
    :func:`horizontal_limits`)."""

    HOLD_S = 1.0
    MARGIN = 0.6   # of the shaping's limits: the rest is the controller's to correct its errors with

    def __init__(self, centre_ned, duration_s: float, yaw_rad: float, speed: float | None = None,
                 span_e: float = 0.4, span_n: float = 0.4, span_d: float = 0.15,
                 limits: tuple[float, float] | None = None):
        self.c = np.asarray(centre_ned, dtype=float)
        self.T = float(duration_s)
        self.yaw = float(yaw_rad)
        self.speed = speed
        self.span = np.array([span_n, span_e, span_d])
        self.half = max(span_e, 1.0)
        self.legs = None
        if speed:
            accel, jerk = limits or horizontal_limits({})
            try:
                self.legs = scurve(2 * self.half, speed, self.MARGIN * accel, self.MARGIN * jerk)
            except ValueError as exc:
                raise ValueError(f"--speed {speed:g}: {exc} (the pass keeps to {self.MARGIN:g} of GUIDED's "
                                 f"{accel:g} m/s^2 and {jerk:.3g} m/s^3)") from None
            self.leg_s = sum(d for d, _ in self.legs)
            # whole legs only: the pass ends at rest at one end
            n_legs = max(1, math.floor((self.T + self.HOLD_S) / (self.leg_s + self.HOLD_S)))
            self.pass_s = n_legs * (self.leg_s + self.HOLD_S) - self.HOLD_S

    def at(self, t: float):
        """(position, velocity) at t s into the pattern (held at the ends)."""
        p, v, _ = self.state(t)
        return p, v

    def state(self, t: float):
        """(position, velocity, acceleration) at t s into the pattern (held at the ends)."""
        t = min(max(t, 0.0), self.T)
        if self.legs is not None:
            k, u = divmod(min(t, self.pass_s), self.leg_s + self.HOLD_S)
            s, ds, dds = scurve_at(self.legs, u)
            sign = 1.0 if int(k) % 2 == 0 else -1.0
            east = np.array([0.0, 1.0, 0.0])
            return self.c + sign * (s - self.half) * east, sign * ds * east, sign * dds * east
        w = 2 * math.pi / self.T
        # a Lissajous figure: east 1 cycle, north 2, down 3 over the pattern, from and back to the centre
        ph = np.array([2 * w, w, 3 * w])
        p = self.c + self.span * np.sin(ph * t)
        v = self.span * ph * np.cos(ph * t)
        a = -self.span * ph ** 2 * np.sin(ph * t)
        return p, v, a


def pattern_centre(tagmap):
    """A point 1.5 m in front of the tags' centroid, at its height, and the map yaw facing them."""
    Ts = [t.T_it for t in tagmap.tags.values()]
    c = np.mean([T[:3, 3] for T in Ts], axis=0)
    n = np.mean([T[:3, 2] for T in Ts], axis=0)   # tag z: out of the printed face
    n[2] = 0.0
    n /= np.linalg.norm(n)
    p = c + 1.5 * n
    return p, math.atan2(-n[1], -n[0])

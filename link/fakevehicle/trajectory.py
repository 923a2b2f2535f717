"""Trajectories of the fake vehicle and of the Monte Carlo: smooth closed-form functions of time.

``pose(t)`` is ``T_vi`` (map -> vehicle); ``twist(t)`` is the body twist ``varpi = [v; w]``
with ``dT_iv/dt = T_iv varpi^`` (``T_iv = T_vi^-1``), i.e. the input of the motion model
eq. [8]: ``T_vi(k) = exp(-dt varpi^) T_vi(k-1)``. Both come from the same analytic
derivatives, so they agree to numerical precision. Frames follow docs/conventions.md.
"""
from __future__ import annotations

import math

import numpy as np

from estimator import lie

__all__ = ["Trajectory", "LineTrajectory", "CircleTrajectory", "HoverTrajectory", "WaypointTrajectory",
           "R_IV_FACING_WALL"]

# Vehicle facing the wall (+y_map): columns forward (0,1,0), right (1,0,0), down (0,0,-1).
R_IV_FACING_WALL = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def _minjerk(tau):
    """Minimum-jerk progress s(tau) on [0, 1] and ds/dtau (zero velocity and acceleration at the ends)."""
    tau = np.clip(tau, 0.0, 1.0)
    s = tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)
    ds = 30.0 * tau * tau * (1.0 - tau) ** 2
    return s, ds


def _rot_axis(axis: int, angle):
    """Rotation about a coordinate axis, batched over ``angle`` (...,) -> (..., 3, 3)."""
    angle = np.asarray(angle, dtype=float)
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros(angle.shape + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[..., axis, axis] = 1.0
    R[..., i, i] = c
    R[..., j, j] = c
    R[..., i, j] = -s
    R[..., j, i] = s
    return R


class Trajectory:
    """A smooth flight: position r_iv(t) in the map, yaw about map z, optional body wobble.

    Attitude ``C_iv(t) = Rz(psi) R_IV_FACING_WALL Ry(pitch) Rx(roll)``: yaw psi = 0 faces the
    wall (+y_map), positive yaw turns left (counter-clockwise seen from above); roll and pitch
    are small sinusoidal body wobbles (``wobble_deg``, ``wobble_period``), zero by default.
    Subclasses implement ``_position(t) -> (r, dr/dt)`` and ``_yaw(t, r, dr) -> (psi, dpsi/dt)``.
    """

    duration: float = 60.0

    def __init__(self, duration: float, wobble_deg=(0.0, 0.0), wobble_period: float = 7.0):
        self.duration = float(duration)
        self.wobble = np.radians(np.asarray(wobble_deg, dtype=float))
        self.wobble_period = float(wobble_period)

    # -- to implement
    def _position(self, t):  # pragma: no cover - abstract
        raise NotImplementedError

    def _yaw(self, t, r, dr):
        z = np.zeros_like(t)
        return z, z

    # -- shared
    def _angles(self, t):
        """(roll, pitch) and their rates: incommensurate sinusoids so the wobble is not periodic in sync."""
        w1 = 2.0 * np.pi / self.wobble_period
        w2 = w1 * 0.77
        roll = self.wobble[0] * np.sin(w1 * t)
        droll = self.wobble[0] * w1 * np.cos(w1 * t)
        pitch = self.wobble[1] * np.sin(w2 * t + 1.0)
        dpitch = self.wobble[1] * w2 * np.cos(w2 * t + 1.0)
        return roll, droll, pitch, dpitch

    def _state(self, t):
        t = np.asarray(t, dtype=float)
        r, dr = self._position(t)
        psi, dpsi = self._yaw(t, r, dr)
        roll, droll, pitch, dpitch = self._angles(t)
        Rz, Ry, Rx = _rot_axis(2, psi), _rot_axis(1, pitch), _rot_axis(0, roll)
        C_iv = Rz @ R_IV_FACING_WALL @ Ry @ Rx
        # Body rate of a product of axis rotations: w = sum_k (A_{k+1}..A_n)^T a_k dalpha_k.
        RyRx = Ry @ Rx
        ez_in_body = np.einsum("...ji,j->...i", R_IV_FACING_WALL @ RyRx, np.array([0.0, 0.0, 1.0]))
        ey_in_body = np.swapaxes(Rx, -1, -2)[..., :, 1]
        w = ez_in_body * dpsi[..., None] + ey_in_body * dpitch[..., None]
        w = w + np.array([1.0, 0.0, 0.0]) * droll[..., None]
        v = np.einsum("...ji,...j->...i", C_iv, dr)  # v = C_vi dr_iv/dt
        return r, C_iv, v, w

    def position(self, t) -> np.ndarray:
        """Vehicle position r_i^{vi} in the map (..., 3)."""
        return self._position(np.asarray(t, dtype=float))[0]

    def pose_iv(self, t) -> np.ndarray:
        """T_iv (..., 4, 4): vehicle -> map."""
        r, C_iv, _, _ = self._state(t)
        return lie.make_transform(C_iv, r)

    def pose(self, t) -> np.ndarray:
        """T_vi (..., 4, 4): map -> vehicle (the filter's state)."""
        r, C_iv, _, _ = self._state(t)
        C_vi = np.swapaxes(C_iv, -1, -2)
        return lie.make_transform(C_vi, -np.einsum("...ij,...j->...i", C_vi, r))

    def twist(self, t):
        """Body twist (v (..., 3) m/s, w (..., 3) rad/s) in the vehicle frame: dT_iv/dt = T_iv [v; w]^."""
        _, _, v, w = self._state(t)
        return v, w


class _FacingYaw:
    """Yaw either fixed (``yaw_deg``) or toward a horizontal look-at point."""

    def _init_yaw(self, yaw_deg: float = 0.0, look_at=None):
        self.yaw0 = math.radians(float(yaw_deg))
        self.look_at = None if look_at is None else np.asarray(look_at, dtype=float)

    def _yaw(self, t, r, dr):
        if self.look_at is None:
            return np.full(t.shape, self.yaw0), np.zeros(t.shape)
        # forward = Rz(psi) (0,1,0) = (-sin psi, cos psi) points at look_at: psi = atan2(-(Lx-x), Ly-y)
        a = r[..., 0] - self.look_at[0]
        b = self.look_at[1] - r[..., 1]
        da, db = dr[..., 0], -dr[..., 1]
        return np.arctan2(a, b), (b * da - a * db) / (a * a + b * b)


class LineTrajectory(_FacingYaw, Trajectory):
    """Straight line back and forth between ``start`` and ``end``: ``legs`` legs in ``duration``,
    minimum-jerk (or cosine) progress so that velocity is continuous and zero at the turns.
    Periodic beyond ``duration`` when ``legs`` is even."""

    def __init__(self, start, end, legs: int, duration: float, profile: str = "minjerk",
                 yaw_deg: float = 0.0, look_at=None, **kw):
        super().__init__(duration, **kw)
        self.start = np.asarray(start, dtype=float)
        self.end = np.asarray(end, dtype=float)
        self.legs = int(legs)
        self.profile = profile
        self._init_yaw(yaw_deg, look_at)

    def _position(self, t):
        T_leg = self.duration / self.legs
        u = t / T_leg
        k = np.floor(u)
        tau = u - k
        if self.profile == "cosine":
            s, ds = 0.5 - 0.5 * np.cos(np.pi * tau), 0.5 * np.pi * np.sin(np.pi * tau)
        else:
            s, ds = _minjerk(tau)
        back = (k.astype(np.int64) % 2) == 1
        s = np.where(back, 1.0 - s, s)
        ds = np.where(back, -ds, ds) / T_leg
        d = self.end - self.start
        return self.start + s[..., None] * d, ds[..., None] * d


class CircleTrajectory(_FacingYaw, Trajectory):
    """Horizontal circle (``radius`` around ``center``, ``laps`` in ``duration``) with a height
    oscillation ``z_amplitude * sin(z_cycles * Omega t)``: the paper's 3D circle (3DC)."""

    def __init__(self, center, radius: float, laps: float, duration: float, z_amplitude: float = 0.0,
                 z_cycles: float = 1.0, phase_deg: float = -90.0, yaw_deg: float = 0.0, look_at=None, **kw):
        super().__init__(duration, **kw)
        self.center = np.asarray(center, dtype=float)
        self.radius = float(radius)
        self.omega = 2.0 * np.pi * float(laps) / self.duration
        self.z_amplitude = float(z_amplitude)
        self.z_cycles = float(z_cycles)
        self.phase = math.radians(phase_deg)
        self._init_yaw(yaw_deg, look_at)

    def _position(self, t):
        a = self.omega * t + self.phase
        b = self.z_cycles * self.omega * t
        r = np.stack([self.center[0] + self.radius * np.cos(a), self.center[1] + self.radius * np.sin(a),
                      self.center[2] + self.z_amplitude * np.sin(b)], axis=-1)
        dr = np.stack([-self.radius * self.omega * np.sin(a), self.radius * self.omega * np.cos(a),
                       self.z_amplitude * self.z_cycles * self.omega * np.cos(b)], axis=-1)
        return r, dr


class HoverTrajectory(_FacingYaw, Trajectory):
    """Hover at ``position`` (a wobble, if configured, still moves the attitude)."""

    def __init__(self, position, duration: float, yaw_deg: float = 0.0, look_at=None, **kw):
        super().__init__(duration, **kw)
        self.p0 = np.asarray(position, dtype=float)
        self._init_yaw(yaw_deg, look_at)

    def _position(self, t):
        shape = t.shape + (3,)
        return np.broadcast_to(self.p0, shape).copy(), np.zeros(shape)


class WaypointTrajectory(Trajectory):
    """User waypoints ``(t_s, x, y, z, yaw_deg)``: minimum-jerk between consecutive ones (the
    vehicle stops at each), holding the first before ``t_0`` and the last after ``t_n``."""

    def __init__(self, waypoints, **kw):
        w = np.asarray(waypoints, dtype=float)
        super().__init__(float(w[-1, 0]), **kw)
        self.t_wp, self.p_wp, self.yaw_wp = w[:, 0], w[:, 1:4], np.radians(w[:, 4])

    def _segment(self, t):
        i = np.clip(np.searchsorted(self.t_wp, t, side="right") - 1, 0, len(self.t_wp) - 2)
        T = self.t_wp[i + 1] - self.t_wp[i]
        s, ds = _minjerk((t - self.t_wp[i]) / T)
        return i, s, ds / T

    def _position(self, t):
        i, s, ds = self._segment(t)
        d = self.p_wp[i + 1] - self.p_wp[i]
        return self.p_wp[i] + s[..., None] * d, ds[..., None] * d

    def _yaw(self, t, r, dr):
        i, s, ds = self._segment(t)
        d = self.yaw_wp[i + 1] - self.yaw_wp[i]
        return self.yaw_wp[i] + s * d, ds * d

"""Simulated inertial sensing for batch studies: an IMU strapped to a known trajectory, and the
navigation of a GPS-denied autopilot that integrates it and fuses the pose it is sent.

Both are batched over B independent vehicles flying the same trajectory (the Monte Carlo's
iterations), so that a study runs one vectorised step for all of them.

:func:`simulate_imu` samples the trajectory as an IMU on the body would (the model of
:mod:`estimator.imu`): gyro = body rate w + b_g + n_g, accelerometer = specific force
f = C_vi (a_map - g_map) + b_a + n_a, body FRD, with the white noise of
:class:`estimator.imu.ImuNoise` (default the ICM-42688-P datasheet figures) at the sampling rate
(per-sample std sigma sqrt(rate)), turn-on biases drawn from ``bias_scale`` times the
datasheet's zero-rate output / zero-g tolerances, then random walks (the bias instability).
The map acceleration is the central difference of the map velocity C_iv v_body, as the fake
vehicle's IMU (``link.fakevehicle.ins.ImuSimulator``) computes it.

:class:`BatchIns` is the INS of ``link.fakevehicle.ins.GpsDeniedIns`` (strapdown in NED with
the mean of each interval's end samples, 15-state error-state EKF over [dp, dv, dtheta, db_a,
db_g] with a global attitude error, vision position + yaw fused with floored variances and a
chi-square gate waived after a gap), the same equations written for B vehicles at once and fed
the samples instead of drawing them. Vision is fused at the newest IMU step, which is the
GpsDeniedIns's delayed-state correction with nothing to re-propagate. Its velocity error is a
random walk driven by the accelerometer and attitude errors, pulled back by the fused poses:
what a GPS-denied autopilot reports as its velocity.

Pure computation: the trajectory is any object with ``pose(t)`` (T_vi, (n, 4, 4) for t (n,))
and ``twist(t)`` (body v, w, (n, 3) each).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from estimator import lie
from estimator.imu import GRAVITY, ICM42688P, ImuNoise, ImuSamples
from estimator.linalg import sym

__all__ = ["imu_truth", "SimulatedImu", "simulate_imu", "BatchIns", "G_NED"]

#: Gravity in NED (m/s^2), z down.
G_NED = np.array([0.0, 0.0, GRAVITY])
_P, _V, _TH, _BA, _BG = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)


def _map_velocity(trajectory, t):
    T = trajectory.pose(t)
    v, _ = trajectory.twist(t)
    return np.einsum("...ji,...j->...i", T[..., :3, :3], v)


def imu_truth(trajectory, t, duration: float, g_map=None, diff_s: float = 1e-4):
    """Noise-free IMU of ``trajectory`` at times t (n,): (f_body (n, 3), w_body (n, 3)).

    f = C_vi (a_map - g_map), a_map the central difference (step ``diff_s``) of the map
    velocity, one-sided at the ends of [0, ``duration``]; past ``duration`` the vehicle is held
    still (f = -C_vi g_map, w = 0). ``g_map`` defaults to (0, 0, -g) (map z up)."""
    g_map = ICM42688P.g_map if g_map is None else np.asarray(g_map, dtype=float)
    t = np.clip(np.asarray(t, dtype=float), 0.0, float(duration))
    T = trajectory.pose(t)
    _, w = trajectory.twist(t)
    h = float(diff_s)
    lo, hi = np.clip(t - h, 0.0, duration), np.clip(t + h, 0.0, duration)
    span = np.where(hi > lo, hi - lo, 1.0)
    a_map = np.where((hi > lo)[:, None],
                     (_map_velocity(trajectory, hi) - _map_velocity(trajectory, lo)) / span[:, None], 0.0)
    held = (t >= duration)[:, None]
    w = np.where(held, 0.0, np.asarray(w, dtype=float))
    a_map = np.where(held, 0.0, a_map)
    f = np.einsum("nij,nj->ni", T[:, :3, :3], a_map - g_map)
    return f, w


@dataclass(frozen=True)
class SimulatedImu:
    """IMU samples of B vehicles: ``t`` (n,) s; ``acc``, ``gyro`` (n, B, 3) what the sensors
    read; ``b_a``, ``b_g`` (n, B, 3) the true biases at each sample; ``f_true``, ``w_true``
    (n, 3) the noise-free specific force and rate (common to the batch)."""

    t: np.ndarray
    acc: np.ndarray
    gyro: np.ndarray
    b_a: np.ndarray
    b_g: np.ndarray
    f_true: np.ndarray
    w_true: np.ndarray

    def samples(self) -> ImuSamples:
        """The readings as :class:`estimator.imu.ImuSamples` for ``TagEKF.predict_imu``."""
        return ImuSamples(self.t, self.acc, self.gyro)


def simulate_imu(trajectory, duration: float, rate_hz: float, batch: int, rng: np.random.Generator,
                 noise: ImuNoise = ICM42688P, bias_scale: float = 1.0, diff_s: float = 1e-4) -> SimulatedImu:
    """Samples t_j = j / ``rate_hz``, j = 0 .. floor(duration rate), of ``batch`` IMUs on
    ``trajectory``: the readings and true biases of :class:`SimulatedImu`.

    Turn-on biases ~ N(0, (bias_scale * prior)^2) per axis with the priors
    ``noise.gyro_bias_sigma`` / ``accel_bias_sigma`` (the datasheet tolerances; 1 is the raw
    sensor), then random walks of densities ``gyro_bias_walk`` / ``accel_bias_walk``; white
    noise ``noise.sample_std(rate_hz)`` per sample. Draw order (part of the stream): turn-on
    biases (gyro, accel), walks (gyro, accel), white noise (gyro, accel)."""
    rate = float(rate_hz)
    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"simulate_imu: rate_hz must be > 0, got {rate_hz!r}")
    if not (math.isfinite(bias_scale) and bias_scale >= 0):
        raise ValueError(f"simulate_imu: bias_scale must be >= 0, got {bias_scale!r}")
    B = int(batch)
    if B < 1:
        raise ValueError(f"simulate_imu: batch must be >= 1, got {batch!r}")
    n = int(math.floor(float(duration) * rate + 1e-9)) + 1
    t = np.arange(n) / rate
    f, w = imu_truth(trajectory, t, duration, noise.g_map, diff_s)
    dt = 1.0 / rate
    bg0 = rng.normal(scale=bias_scale * noise.gyro_bias_sigma, size=(B, 3))
    ba0 = rng.normal(scale=bias_scale * noise.accel_bias_sigma, size=(B, 3))
    walk_g = rng.normal(scale=noise.gyro_bias_walk * math.sqrt(dt), size=(n, B, 3))
    walk_a = rng.normal(scale=noise.accel_bias_walk * math.sqrt(dt), size=(n, B, 3))
    walk_g[0] = 0.0
    walk_a[0] = 0.0
    b_g = bg0 + np.cumsum(walk_g, axis=0)
    b_a = ba0 + np.cumsum(walk_a, axis=0)
    sg, sa = noise.sample_std(rate)
    gyro = w[:, None] + b_g + rng.normal(scale=sg, size=(n, B, 3))
    acc = f[:, None] + b_a + rng.normal(scale=sa, size=(n, B, 3))
    return SimulatedImu(t, acc, gyro, b_a, b_g, f, w)


def _yaw(C):
    """ZYX yaw (B,) of body -> NED rotations C (B, 3, 3)."""
    return np.arctan2(C[:, 1, 0], C[:, 0, 0])


def _wrap(a):
    return (a + np.pi) % (2.0 * np.pi) - np.pi


class BatchIns:
    """B GPS-denied INSs (the equations of ``link.fakevehicle.ins.GpsDeniedIns``), driven by
    given IMU samples.

    State per vehicle: p, v (NED, m), C (body FRD -> NED), b_a, b_g, P (15, 15) over
    [dp, dv, dtheta, db_a, db_g] with C_true = Exp(dtheta) C. ``Q_density`` (15,) and
    ``Q_sample`` (15,): the step's process variance is Q_density dt + Q_sample dt^2 per state
    (densities for a filter matched to its sensor, per-sample rate std for an autopilot's
    tuning). Vision: ``min_pos_sigma_m``, ``min_yaw_sigma_rad`` floor its variances;
    ``gate_sigma`` gates its innovation (4 components) while vision was fused within
    ``gate_reset_s`` (s)."""

    def __init__(self, t0: float, acc0, gyro0, p0, v0, C0, b_a0, b_g0, P0, Q_density, Q_sample,
                 min_pos_sigma_m: float, min_yaw_sigma_rad: float, gate_sigma: float, gate_reset_s: float):
        b_g0 = np.asarray(b_g0, dtype=float)
        B = b_g0.shape[0]
        rep = lambda x, shape: np.broadcast_to(np.asarray(x, dtype=float), (B,) + shape).copy()  # noqa: E731
        self.batch = B
        self.t = float(t0)
        self.acc, self.gyro = rep(acc0, (3,)), rep(gyro0, (3,))
        self.p, self.v, self.C = rep(p0, (3,)), rep(v0, (3,)), rep(C0, (3, 3))
        self.b_a, self.b_g = rep(b_a0, (3,)), b_g0.copy()
        self.P = rep(P0, (15, 15))
        self.Qc = np.asarray(Q_density, dtype=float)
        self.Qs = np.asarray(Q_sample, dtype=float)
        self.min_pos_var = float(min_pos_sigma_m) ** 2
        self.min_yaw_var = float(min_yaw_sigma_rad) ** 2
        self.gate2 = float(gate_sigma) ** 2
        self.gate_reset_s = float(gate_reset_s)
        self.last_fused = np.full(B, -np.inf)
        self.fused = np.zeros(B, dtype=int)
        self.gated = np.zeros(B, dtype=int)
        self.nis = np.full(B, np.nan)

    def step(self, t: float, acc, gyro) -> None:
        """Integrate over (self.t, t] with the samples (B, 3) read at t."""
        dt = float(t) - self.t
        w = 0.5 * (self.gyro + gyro) - self.b_g
        a = 0.5 * (self.acc + acc) - self.b_a
        Cm = self.C @ lie.so3_exp(0.5 * dt * w)
        Cma = (Cm @ a[..., None])[..., 0]
        a_n = Cma + G_NED
        self.p = self.p + self.v * dt + 0.5 * dt * dt * a_n
        self.v = self.v + a_n * dt
        self.C = self.C @ lie.so3_exp(dt * w)
        B = self.batch
        F = np.broadcast_to(np.eye(15), (B, 15, 15)).copy()
        F[:, _P, _V] = dt * np.eye(3)
        F[:, _V, _TH] = -dt * lie.so3_hat(Cma)
        F[:, _V, _BA] = -dt * Cm
        F[:, _TH, _BG] = -dt * Cm
        F[:, _P, _TH] = 0.5 * dt * F[:, _V, _TH]
        F[:, _P, _BA] = 0.5 * dt * F[:, _V, _BA]
        P = F @ self.P @ np.swapaxes(F, -1, -2)
        i = np.arange(15)
        P[:, i, i] += self.Qc * dt + self.Qs * (dt * dt)
        self.P = sym(P)
        self.t = float(t)
        self.acc, self.gyro = np.array(acc, dtype=float), np.array(gyro, dtype=float)

    def body_twist(self):
        """What the autopilot reports as its body twist: (v_body = C^T v, w_body = gyro - b_g), (B, 3) each."""
        return (np.swapaxes(self.C, -1, -2) @ self.v[..., None])[..., 0], self.gyro - self.b_g

    def fuse_vision(self, position_ned, yaw, covariance) -> np.ndarray:
        """Fuse a vision estimate valid at the newest step: NED position (B, 3), yaw (B,) (rad,
        ZYX of body w.r.t. NED), ``covariance`` (B, 6, 6) of (x, y, z, roll, pitch, yaw).
        Returns which vehicles fused it (B,) bool; the others were gated."""
        B = self.batch
        pos = np.asarray(position_ned, dtype=float)
        cov = np.asarray(covariance, dtype=float)
        Rm = np.zeros((B, 4, 4))
        Rp = sym(cov[:, :3, :3])
        d = np.einsum("bii->bi", Rp)
        Rm[:, :3, :3] = Rp + np.einsum("bi,ij->bij", np.maximum(self.min_pos_var - d, 0.0), np.eye(3))
        Rm[:, 3, 3] = np.maximum(cov[:, 5, 5], self.min_yaw_var)
        C = self.C
        H = np.zeros((B, 4, 15))
        H[:, :3, _P] = np.eye(3)
        # d yaw(Exp(dth) C) / d dth: yaw = atan2(C10, C00), dC = dth^ C
        c00, c10, c20 = C[:, 0, 0], C[:, 1, 0], C[:, 2, 0]
        den = c00 * c00 + c10 * c10
        H[:, 3, 6] = -c00 * c20 / den
        H[:, 3, 7] = -c10 * c20 / den
        H[:, 3, 8] = 1.0
        y = np.concatenate([pos - self.p, _wrap(np.asarray(yaw, dtype=float) - _yaw(C))[:, None]], axis=1)
        P = self.P
        PHt = P @ np.swapaxes(H, -1, -2)
        S = H @ PHt + Rm
        Sy = np.linalg.solve(S, y[..., None])[..., 0]
        self.nis = np.einsum("bi,bi->b", y, Sy)
        ok = ~((self.nis > self.gate2) & (self.t - self.last_fused < self.gate_reset_s))
        self.gated += ~ok
        self.fused += ok
        K = np.swapaxes(np.linalg.solve(S, np.swapaxes(PHt, -1, -2)), -1, -2)     # P H^T S^-1
        dx = np.einsum("bij,bj->bi", K, y) * ok[:, None]
        IKH = np.eye(15) - K @ H
        Pn = sym(IKH @ P @ np.swapaxes(IKH, -1, -2) + K @ Rm @ np.swapaxes(K, -1, -2))   # Joseph form
        self.P = np.where(ok[:, None, None], Pn, P)
        self.p = self.p + dx[:, _P]
        self.v = self.v + dx[:, _V]
        self.C = lie.so3_exp(dx[:, _TH]) @ C
        self.b_a = self.b_a + dx[:, _BA]
        self.b_g = self.b_g + dx[:, _BG]
        self.last_fused = np.where(ok, self.t, self.last_fused)
        return ok

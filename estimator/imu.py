"""Inertial measurements for the filter's "imu" propagation (:class:`estimator.filter.propagation.ImuPropagation`).

An IMU sample is the specific force ``acc`` (m/s^2) and angular rate ``gyro`` (rad/s) in the
vehicle body frame FRD at time ``t`` (s), as MAVLink's HIGHRES_IMU carries them (xacc..zacc,
xgyro..zgyro; SCALED_IMU / RAW_IMU once scaled to SI). At rest and level, acc = (0, 0, -g).
The map frame is z up (docs/conventions.md), so gravity is g_map = (0, 0, -g) and the
specific force is f = C_vi (a_map - g_map).

Measurement model (the one OpenVINS' ``Propagator`` and Forster et al. 2017 use):
acc = f + b_a + n_a, gyro = w + b_g + n_g with n white (continuous densities sigma_a, sigma_g)
and the biases random walks (densities sigma_ba, sigma_bg).

:class:`ImuNoise` holds those densities, the prior of the biases and of the camera-IMU time
offset, and gravity. Its defaults are a TDK InvenSense ICM-42688-P (datasheet DS-000347
rev 1.7, section 3.1 gyroscope / 3.2 accelerometer specifications, low-noise mode):

- gyro rate noise spectral density 2.8 mdps/sqrt(Hz) -> sigma_g = 4.887e-5 rad/s/sqrt(Hz);
- accelerometer noise spectral density 70 ug/sqrt(Hz) -> sigma_a = 6.865e-4 m/s^2/sqrt(Hz);
- the datasheet gives no Allan bias instability; what it gives is the initial zero-rate
  output tolerance (+-0.5 dps) and zero-g level (+-20 mg), used as the biases' prior standard
  deviations (8.73e-3 rad/s, 0.196 m/s^2), and their temperature coefficients (ZRO variation
  +-0.005 dps/degC, zero-g change +-0.15 mg/degC). The bias random walk is taken as that
  drift for a 1 degC change every 100 s: sigma_bg = 0.005 dps / sqrt(100 s) = 8.7e-6
  rad/s/sqrt(s), sigma_ba = 0.15 mg / sqrt(100 s) = 1.5e-4 m/s^2/sqrt(s) (an assumption, not a
  datasheet figure; configurable).

A white density sigma (unit/sqrt(Hz)) sampled at rate r has per-sample standard deviation
sigma sqrt(r) (:meth:`ImuNoise.sample_std`), what a simulator adds to each sample.

Use with the filter (``FilterConfig(propagation="imu", imu=ImuNoise(...))``):

- keep the vehicle's IMU messages (HIGHRES_IMU: xacc.., xgyro..; SCALED_IMU / RAW_IMU scaled
  to m/s^2 and rad/s), stamped on the clock the frames are stamped with, in a buffer;
- for every frame stamped t (capture or arrival time): ``f.predict_imu(t, ImuSamples(...))``
  with the samples around [t_prev - margin, t + margin] (the first and last samples are held
  beyond them; 100 ms either side covers t_d within its prior), then
  ``f.update(...)`` / ``f.update_detections(...)`` as with the twist models. Each filter is
  propagated to t + t_d_hat, so with arrival stamps the latency is estimated, not configured;
- before the filter is initialised ``predict_imu`` only records t: the PnP initialisation of
  ``update_detections`` then starts the state at that frame, with velocity 0 +- ``velocity_sigma``,
  biases 0 +- their priors and t_d at ``time_offset_s`` +- ``time_offset_sigma_s`` (a vehicle
  hovering at the start is the easy case; a moving one converges within a second or two of
  frames). The states are read with ``f.propagation.nav_state(f)``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["ImuNoise", "ImuSamples", "GRAVITY", "ICM42688P"]

#: Standard gravity (m/s^2).
GRAVITY = 9.80665
_DEG = math.pi / 180.0


@dataclass(frozen=True)
class ImuNoise:
    """IMU noise, bias and time-offset priors (SI units; densities per sqrt(Hz) = per sqrt(s)
    for random walks). ``gyro_noise`` rad/s/sqrt(Hz), ``accel_noise`` m/s^2/sqrt(Hz),
    ``gyro_bias_walk`` rad/s/sqrt(s), ``accel_bias_walk`` m/s^2/sqrt(s); ``gyro_bias_sigma``
    (rad/s) and ``accel_bias_sigma`` (m/s^2): prior std of each bias axis; ``velocity_sigma``
    (m/s): prior std of the velocity at (re-)initialisation (zero mean); ``time_offset_s`` and
    ``time_offset_sigma_s``: prior mean and std of the camera-IMU offset t_d with
    t_imu = t_camera_stamp + t_d (OpenVINS' ``calib_dt_CAMtoIMU``); ``time_offset_velocity_gate``
    (m/s): t_d is estimated once the velocity's std is below this on every axis;
    ``gravity`` (m/s^2)."""

    gyro_noise: float = 2.8e-3 * _DEG
    accel_noise: float = 70e-6 * GRAVITY
    gyro_bias_walk: float = 0.005 * _DEG / 10.0
    accel_bias_walk: float = 0.15e-3 * GRAVITY / 10.0
    gyro_bias_sigma: float = 0.5 * _DEG
    accel_bias_sigma: float = 20e-3 * GRAVITY
    velocity_sigma: float = 1.0
    time_offset_s: float = 0.0
    time_offset_sigma_s: float = 0.05
    time_offset_velocity_gate: float = 0.1
    time_offset_accel_bias_gate: float = 0.02
    gravity: float = GRAVITY

    def __post_init__(self):
        for name in ("gyro_noise", "accel_noise", "gyro_bias_walk", "accel_bias_walk", "gyro_bias_sigma",
                     "accel_bias_sigma", "velocity_sigma", "time_offset_sigma_s", "time_offset_velocity_gate",
                     "time_offset_accel_bias_gate", "gravity"):
            x = getattr(self, name)
            if not (isinstance(x, (int, float)) and math.isfinite(x) and x > 0):
                raise ValueError(f"ImuNoise.{name}: must be a finite number > 0, got {x!r}")
        if not math.isfinite(self.time_offset_s):
            raise ValueError(f"ImuNoise.time_offset_s: must be finite, got {self.time_offset_s!r}")

    def sample_std(self, rate_hz: float) -> tuple[float, float]:
        """Per-sample white-noise std (gyro rad/s, accel m/s^2) at ``rate_hz``."""
        s = math.sqrt(float(rate_hz))
        return self.gyro_noise * s, self.accel_noise * s

    @property
    def g_map(self) -> np.ndarray:
        """Gravity in the map frame (z up): (0, 0, -g)."""
        return np.array([0.0, 0.0, -self.gravity])


#: The defaults: TDK InvenSense ICM-42688-P (see the module docstring for the figures' source).
ICM42688P = ImuNoise()


@dataclass(frozen=True)
class ImuSamples:
    """A run of IMU samples: ``t`` (N,) increasing times (s, on the clock the frames are stamped
    with), ``acc`` and ``gyro`` (N, 3), or (N, B, 3) for a batch of B filters, body FRD,
    specific force (m/s^2) and rate (rad/s)."""

    t: np.ndarray
    acc: np.ndarray
    gyro: np.ndarray

    def __post_init__(self):
        t = np.asarray(self.t, dtype=float)
        acc = np.asarray(self.acc, dtype=float)
        gyro = np.asarray(self.gyro, dtype=float)
        if t.ndim != 1 or t.size == 0:
            raise ValueError(f"ImuSamples.t: must be a non-empty (N,) array, got shape {t.shape}")
        N = t.size
        for name, x in (("acc", acc), ("gyro", gyro)):
            if x.ndim not in (2, 3) or x.shape[0] != N or x.shape[-1] != 3:
                raise ValueError(f"ImuSamples.{name}: must be ({N}, 3) or ({N}, B, 3), got shape {x.shape}")
            if not np.isfinite(x).all():
                k = int(np.argwhere(~np.isfinite(x))[0][0])
                raise ValueError(f"ImuSamples.{name}: sample {k} (t = {t[k]}) is not finite")
        if not np.isfinite(t).all() or (N > 1 and not np.all(np.diff(t) > 0)):
            raise ValueError("ImuSamples.t: times must be finite and strictly increasing")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "acc", acc)
        object.__setattr__(self, "gyro", gyro)

    def __len__(self) -> int:
        return self.t.size

    def at(self, t) -> tuple[np.ndarray, np.ndarray]:
        """(acc, gyro) linearly interpolated at times t (B,), held beyond the run: (B, 3) each."""
        t = np.asarray(t, dtype=float)
        N = self.t.size
        k = np.clip(np.searchsorted(self.t, t, side="right"), 1, max(N - 1, 1))
        if N == 1:
            lam, i, j = np.zeros(t.shape), np.zeros(t.shape, dtype=int), np.zeros(t.shape, dtype=int)
        else:
            i, j = k - 1, k
            lam = np.clip((t - self.t[i]) / (self.t[j] - self.t[i]), 0.0, 1.0)
        return _pick(self.acc, i, j, lam), _pick(self.gyro, i, j, lam)

    def intervals(self, t0: np.ndarray, t1: np.ndarray):
        """The input over [t0_b, t1_b] for each filter b, one piece per interval between
        consecutive samples: (dt (K, B), acc (K, B, 3), gyro (K, B, 3)) for the K intervals
        some filter overlaps, in time order, with the samples linearly interpolated at the
        middle of each filter's piece of the interval (the mean of the interpolated end values,
        as OpenVINS' ``select_imu_readings`` / ``interpolate_data`` and its discrete mean), the
        first and last samples held before and after the run; dt is 0 for filters an interval
        does not concern. K may be 0."""
        t = self.t
        t0 = np.asarray(t0, dtype=float)
        t1 = np.asarray(t1, dtype=float)
        lo, hi = float(np.min(t0)), float(np.max(t1))
        N = t.size
        # interval k spans (t[k-1], t[k]) with t[-1] = -inf, t[N] = +inf: those overlapping (lo, hi)
        k = np.arange(int(np.searchsorted(t, lo, side="right")), min(int(np.searchsorted(t, hi, side="left")), N) + 1)
        i, j = np.maximum(k - 1, 0), np.minimum(k, N - 1)
        a = np.where(k > 0, t[i], -np.inf)[:, None]
        b = np.where(k < N, t[j], np.inf)[:, None]
        start, end = np.maximum(a, t0), np.minimum(b, t1)
        dt = np.clip(end - start, 0.0, None)
        keep = np.any(dt > 0, axis=1)
        i, j, a, b, start, end, dt = i[keep], j[keep], a[keep], b[keep], start[keep], end[keep], dt[keep]
        inner = (i != j)[:, None]                          # not before the first / after the last sample
        span = np.where(inner, b - a, 1.0)
        lam = np.where(inner, np.clip((0.5 * (start + end) - np.where(inner, a, 0.0)) / span, 0.0, 1.0), 0.0)
        return dt, _pick(self.acc, i, j, lam), _pick(self.gyro, i, j, lam)


def _pick(x, i, j, lam):
    """(1 - lam) x[i] + lam x[j]: x (N, 3) or (N, B, 3) and i, j, lam (B,) -> (B, 3) (sample
    i_b, j_b of filter b); or i, j (K,) and lam (K, B) -> (K, B, 3) (samples i_k, j_k of every filter)."""
    if lam.ndim == 2:
        xi, xj = (x[i][:, None], x[j][:, None]) if x.ndim == 2 else (x[i], x[j])
        return (1.0 - lam[..., None]) * xi + lam[..., None] * xj
    lam = lam[:, None]
    if x.ndim == 2:
        return (1.0 - lam) * x[i] + lam * x[j]
    b = np.arange(i.shape[0])
    return (1.0 - lam) * x[i, b] + lam * x[j, b]

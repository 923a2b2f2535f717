"""The navigation of a GPS-denied autopilot, simulated: its IMU and a small INS fused with the
external vision it receives (the fake vehicle's ``gps-denied`` autopilot).

:class:`ImuSimulator` samples a scenario trajectory as an IMU strapped to the body would:
gyro = body rate, accelerometer = specific force f = C_vi (a_map - g_map) (the acceleration
differentiated from the trajectory's map velocity), both body FRD, each with the white noise
and bias model of :class:`estimator.imu.ImuNoise` (default ICM-42688-P, datasheet DS-000347:
2.8 mdps/sqrt(Hz), 70 ug/sqrt(Hz)); the biases start at a draw of ``bias_scale`` times the
datasheet's zero-rate output and zero-g tolerances (+-0.5 dps, +-20 mg) and then walk. The
default ``bias_scale = 0.25`` (0.125 dps, 5 mg) stands for what is left after an autopilot's
accelerometer calibration (an assumption, not a datasheet figure); 1 is the raw sensor.

:class:`GpsDeniedIns` integrates those samples (strapdown in NED: p, v, C_nb) with an error-state
EKF over [dp, dv, dtheta, db_a, db_g] (15 states, global attitude error C = Exp(dtheta) C_hat), as
ArduPilot's EKF3 (``libraries/AP_NavEKF3/AP_NavEKF3_core.cpp`` ``UpdateStrapdownEquationsNED``,
``CovariancePrediction``) and PX4's EKF2 (``src/modules/ekf2/EKF/covariance.cpp``) do in
spirit, at the IMU rate. Before the first vision it assumes the gyro calibration an autopilot
does at boot at rest (``AP_InertialSensor::init_gyro``): its gyro-bias estimate starts within
``gyro_cal_sigma`` of the truth; the accelerometer bias starts at 0 with the prior the IMU's
is drawn from.

Vision (VISION_POSITION_ESTIMATE as the fake autopilot decodes it) is fused as EKF3 with
``EK3_SRC1_POSXY/POSZ/YAW = 6`` uses it: NED position (the message's 3x3 position covariance)
and yaw (its yaw variance; roll and pitch are left to the IMU), each variance floored at
``min_pos_sigma_m`` / ``min_yaw_sigma_rad`` as EKF3 bounds it below by ``VISO_POS_M_NSE`` /
``VISO_YAW_M_NSE`` and PX4 by ``EKF2_EVP_NOISE`` / ``EKF2_EVA_NOISE``, at its **time of
validity**: delayed-state correction. The INS keeps its last ``history_s`` of IMU steps
(state, covariance, samples); a measurement valid at t is applied to the stored state at the
last IMU step at or before t (at most one IMU period earlier: 5 ms at 200 Hz), and the steps
after it are re-propagated with the stored samples, so the current state is what the EKF
would have had with the measurement on time (EKF3 and EKF2 instead run their filter on a
delayed time horizon with an output predictor; the result is the same to first order).
Measurements older than the history (EKF3 compensates at most 250 ms, ``VISO_DELAY_MS``) are
refused and counted; an innovation beyond ``gate_sigma`` (chi-square of the 4 components) is
refused while vision was fused within ``gate_reset_s`` (EKF3's ``EK3_EVP_I_GATE`` = 5 sigma),
after a longer gap the INS accepts it (the reset to vision of EKF3 after a loss of aiding);
a change of ``reset_counter`` inflates the position covariance first (a jump of the vision
frame is expected).

Without vision the INS dead-reckons: the position error grows with the accelerometer bias
(0.5 b_a t^2) and the tilt from the gyro bias (g b_g t^3 / 6), as its covariance says.

Time: everything here is in flight seconds (the fake vehicle converts to its clock). Thread-safe:
the autopilot thread advances it and reads its state, the MAVSDK thread fuses vision.
"""
from __future__ import annotations

import bisect
import math
import threading
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from estimator.imu import GRAVITY, ICM42688P, ImuNoise

__all__ = ["InsOptions", "ImuSimulator", "GpsDeniedIns"]

_I3 = np.eye(3)
G_NED = np.array([0.0, 0.0, GRAVITY])
_P, _V, _TH, _BA, _BG = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)


def _hat(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _exp(phi):
    """Rodrigues, (3,) -> (3, 3), with its small-angle series (hot path: no validation)."""
    th2 = float(phi @ phi)
    K = _hat(phi)
    if th2 < 1e-10:
        return _I3 + K + 0.5 * (K @ K)
    th = math.sqrt(th2)
    return _I3 + (math.sin(th) / th) * K + ((1.0 - math.cos(th)) / th2) * (K @ K)


def _yaw(C):
    """ZYX yaw of body -> NED rotation C."""
    return math.atan2(C[1, 0], C[0, 0])


def _wrap(a):
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _rpy(C):
    return np.array([math.atan2(C[2, 1], C[2, 2]), math.asin(max(-1.0, min(1.0, -C[2, 0]))), _yaw(C)])


def _rot_zyx(roll, pitch, yaw):
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


@dataclass(frozen=True)
class InsOptions:
    """The simulated autopilot's IMU and INS. ``noise``: the IMU (also the INS's noise model and
    bias priors); ``bias_scale``: true turn-on biases ~ N(0, (bias_scale * prior)^2);
    ``gyro_cal_sigma`` (rad/s): residual of the boot gyro calibration; ``history_s``: the
    delayed-state buffer; floors of the vision noise; ``gate_sigma``, ``gate_reset_s``: the
    innovation gate and how long without fused vision it is waived; ``init_*``: the INS's
    initial uncertainty about the pose and velocity it starts from (the truth at t = 0).

    Process noise as the autopilots tune it, far above the datasheet's (vibration, timing and
    model errors): ``acc_process_noise`` (m/s^2) and ``gyro_process_noise`` (rad/s) are the
    per-sample standard deviations of the IMU's rates, variance (dt sigma)^2 per step as in
    PX4's ``ExtendedKalmanFilter::predictCovariance`` (``EKF2_ACC_NOISE`` 0.35, ``EKF2_GYR_NOISE``
    0.015; ArduPilot's ``EK3_ACC_P_NSE`` and ``EK3_GYRO_P_NSE`` have the same defaults); the bias
    ones (m/s^3, rad/s^2) likewise (``EKF2_ACC_B_NOISE`` 0.003, ``EKF2_GYR_B_NOISE`` 0.001). None:
    the IMU's own datasheet densities (a filter matched to its simulated sensor)."""

    imu_rate_hz: float = 200.0
    noise: ImuNoise = ICM42688P
    bias_scale: float = 0.25
    acc_process_noise: float | None = 0.35
    gyro_process_noise: float | None = 0.015
    acc_bias_process_noise: float = 0.003
    gyro_bias_process_noise: float = 0.001
    gyro_cal_sigma: float = math.radians(0.05)
    history_s: float = 0.5
    min_pos_sigma_m: float = 0.005
    min_yaw_sigma_rad: float = math.radians(0.5)
    gate_sigma: float = 5.0
    gate_reset_s: float = 1.0
    init_pos_sigma_m: float = 0.01
    init_vel_sigma_m_s: float = 0.02
    init_att_sigma_rad: float = math.radians(0.5)
    init_yaw_sigma_rad: float = math.radians(2.0)

    def __post_init__(self):
        for name in ("imu_rate_hz", "history_s", "min_pos_sigma_m", "min_yaw_sigma_rad", "gate_sigma",
                     "gate_reset_s", "init_pos_sigma_m", "init_vel_sigma_m_s", "init_att_sigma_rad",
                     "init_yaw_sigma_rad"):
            x = getattr(self, name)
            if not (isinstance(x, (int, float)) and math.isfinite(x) and x > 0):
                raise ValueError(f"InsOptions.{name}: must be a finite number > 0, got {x!r}")
        for name in ("acc_process_noise", "gyro_process_noise"):
            x = getattr(self, name)
            if x is not None and not (math.isfinite(x) and x > 0):
                raise ValueError(f"InsOptions.{name}: must be a number > 0 or None, got {x!r}")
        for name in ("bias_scale", "gyro_cal_sigma", "acc_bias_process_noise", "gyro_bias_process_noise"):
            x = getattr(self, name)
            if not (math.isfinite(x) and x >= 0):
                raise ValueError(f"InsOptions.{name}: must be a finite number >= 0, got {x!r}")


class ImuSimulator:
    """IMU samples of ``trajectory`` (scenario ``.pose(t)`` T_vi, ``.twist(t)`` body (v, w)) on the
    grid t_k = k / rate, body FRD; ``T_ned_map`` only to report the true state in NED.

    The map acceleration is the central difference of the map velocity C_iv v_body (step
    ``diff_s``); past ``duration`` the vehicle is held still (the truth is clamped there)."""

    def __init__(self, trajectory, duration: float, rate_hz: float = 200.0, noise: ImuNoise = ICM42688P,
                 rng: np.random.Generator | None = None, bias_scale: float = 1.0, diff_s: float = 1e-4):
        self.traj, self.duration, self.rate, self.noise = trajectory, float(duration), float(rate_hz), noise
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.dt = 1.0 / self.rate
        self.diff_s = float(diff_s)
        self.g_map = noise.g_map
        self.sigma_g, self.sigma_a = noise.sample_std(self.rate)
        s = float(bias_scale)
        self.b_g = self.rng.normal(scale=s * noise.gyro_bias_sigma, size=3)      # turn-on biases
        self.b_a = self.rng.normal(scale=s * noise.accel_bias_sigma, size=3)
        self.k_next = 0

    def _map_velocity(self, t):
        T = self.traj.pose(t)
        v, _ = self.traj.twist(t)
        C_iv = np.swapaxes(T[..., :3, :3], -1, -2)
        return np.einsum("...ij,...j->...i", C_iv, v)

    def truth(self, t):
        """(C_vi (n, 3, 3), f_body (n, 3), w_body (n, 3)) at times t (n,), noise-free."""
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration)
        T = self.traj.pose(t)
        _, w = self.traj.twist(t)
        h = self.diff_s
        lo, hi = np.clip(t - h, 0.0, self.duration), np.clip(t + h, 0.0, self.duration)
        span = np.where(hi > lo, hi - lo, 1.0)
        a_map = np.where((hi > lo)[:, None], (self._map_velocity(hi) - self._map_velocity(lo)) / span[:, None], 0.0)
        held = (np.asarray(t) >= self.duration)[:, None]
        w = np.where(held, 0.0, w)
        a_map = np.where(held, 0.0, a_map)
        C_vi = T[..., :3, :3]
        f = np.einsum("...ij,...j->...i", C_vi, a_map - self.g_map)
        return C_vi, f, np.asarray(w, dtype=float)

    def next_samples(self, t_until: float):
        """The samples with t_k <= t_until not yet produced: (t (n,), acc (n, 3), gyro (n, 3))."""
        k1 = int(math.floor(t_until * self.rate + 1e-9))
        if k1 < self.k_next:
            return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
        k = np.arange(self.k_next, k1 + 1)
        self.k_next = k1 + 1
        t = k * self.dt
        _, f, w = self.truth(t)
        n = t.size
        n_ = self.noise
        walk_g = np.cumsum(self.rng.normal(scale=n_.gyro_bias_walk * math.sqrt(self.dt), size=(n, 3)), axis=0)
        walk_a = np.cumsum(self.rng.normal(scale=n_.accel_bias_walk * math.sqrt(self.dt), size=(n, 3)), axis=0)
        bg, ba = self.b_g + walk_g, self.b_a + walk_a
        self.b_g, self.b_a = bg[-1].copy(), ba[-1].copy()
        gyro = w + bg + self.rng.normal(scale=self.sigma_g, size=(n, 3))
        acc = f + ba + self.rng.normal(scale=self.sigma_a, size=(n, 3))
        return t, acc, gyro


@dataclass
class _Step:
    """One IMU step of the INS: the state after integrating up to sample (t, acc, gyro)."""

    t: float
    acc: np.ndarray
    gyro: np.ndarray
    p: np.ndarray
    v: np.ndarray
    C: np.ndarray          # body FRD -> NED
    b_a: np.ndarray
    b_g: np.ndarray
    P: np.ndarray          # (15, 15) over [dp, dv, dtheta, db_a, db_g]


@dataclass
class InsCounters:
    imu_steps: int = 0
    vision_fused: int = 0
    vision_late: int = 0        # older than the delayed-state history
    vision_future: int = 0      # valid after the INS's newest IMU sample
    vision_gated: int = 0
    vision_bad: int = 0         # non-finite values
    vision_resets: int = 0      # reset_counter changes
    repropagated_steps: int = 0
    last: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class GpsDeniedIns:
    """The autopilot's navigation: IMU from ``trajectory``, strapdown + error-state EKF, vision
    fused at its time of validity. ``T_ned_map`` (4, 4) maps the scenario's map to NED."""

    def __init__(self, trajectory, duration: float, T_ned_map, options: InsOptions | None = None, seed: int = 0):
        self.opt = o = options or InsOptions()
        self.T_ned_map = np.asarray(T_ned_map, dtype=float)
        self.R_nm = self.T_ned_map[:3, :3]
        rng = np.random.default_rng([int(seed), 15])
        self.imu = ImuSimulator(trajectory, duration, o.imu_rate_hz, o.noise, rng, o.bias_scale)
        self.counters = InsCounters()
        self._lock = threading.Lock()
        self._raw: deque = deque(maxlen=int(4 * o.imu_rate_hz))     # (t, acc, gyro) for HIGHRES_IMU
        self._hist: deque[_Step] = deque(maxlen=max(2, int(math.ceil(o.history_s * o.imu_rate_hz)) + 1))
        self._last_fused_t = -math.inf
        self._reset_counter: int | None = None
        n = o.noise
        # (density^2, per-sample std^2): the step's variance is density^2 dt + (std dt)^2
        self._Qc, self._Qs = np.zeros(15), np.zeros(15)
        for sl, std, dens in ((_V, o.acc_process_noise, n.accel_noise), (_TH, o.gyro_process_noise, n.gyro_noise)):
            if std is None:
                self._Qc[sl] = dens ** 2
            else:
                self._Qs[sl] = std ** 2
        self._Qc[_BA] = n.accel_bias_walk ** 2
        self._Qc[_BG] = n.gyro_bias_walk ** 2
        self._Qs[_BA] = o.acc_bias_process_noise ** 2
        self._Qs[_BG] = o.gyro_bias_process_noise ** 2
        # the state at t = 0: the truth (where the vehicle booted), the boot gyro calibration
        t, acc, gyro = self.imu.next_samples(0.0)
        T0 = trajectory.pose(0.0)
        v_b, _ = trajectory.twist(0.0)
        C_iv = T0[:3, :3].T
        p0 = self.R_nm @ (-C_iv @ T0[:3, 3]) + self.T_ned_map[:3, 3]
        C0 = self.R_nm @ C_iv
        b_g0 = self.imu.b_g + rng.normal(scale=o.gyro_cal_sigma, size=3)
        P0 = np.diag(np.concatenate([
            [o.init_pos_sigma_m ** 2] * 3, [o.init_vel_sigma_m_s ** 2] * 3,
            [o.init_att_sigma_rad ** 2] * 2, [o.init_yaw_sigma_rad ** 2], [max(o.bias_scale * n.accel_bias_sigma, 1e-3) ** 2] * 3,
            [max(o.gyro_cal_sigma, 1e-6) ** 2] * 3]))
        self._hist.append(_Step(float(t[0]), acc[0], gyro[0], p0, C0 @ np.asarray(v_b, float), C0,
                                np.zeros(3), b_g0, P0))
        self._raw.append((float(t[0]), acc[0].copy(), gyro[0].copy()))

    # ------------------------------------------------------------------ propagation
    def _propagate(self, s: _Step, t: float, acc, gyro) -> _Step:
        """Strapdown over (s.t, t] with the mean of the interval's end samples, and the
        covariance (first-order discrete transition, noise integrated over dt)."""
        dt = t - s.t
        w = 0.5 * (s.gyro + gyro) - s.b_g
        a = 0.5 * (s.acc + acc) - s.b_a
        Cm = s.C @ _exp(0.5 * dt * w)          # mid-interval attitude rotates the specific force
        a_n = Cm @ a + G_NED
        p = s.p + s.v * dt + 0.5 * dt * dt * a_n
        v = s.v + a_n * dt
        C = s.C @ _exp(dt * w)
        F = np.eye(15)
        F[_P, _V] = dt * _I3
        F[_V, _TH] = -dt * _hat(Cm @ a)
        F[_V, _BA] = -dt * Cm
        F[_TH, _BG] = -dt * Cm
        F[_P, _TH] = 0.5 * dt * F[_V, _TH]
        F[_P, _BA] = 0.5 * dt * F[_V, _BA]
        P = F @ s.P @ F.T
        P[np.diag_indices(15)] += self._Qc * dt + self._Qs * (dt * dt)
        return _Step(t, acc, gyro, p, v, C, s.b_a, s.b_g, 0.5 * (P + P.T))

    def advance_to(self, t: float) -> None:
        """Integrate every IMU sample up to flight time t."""
        with self._lock:
            ts, acc, gyro = self.imu.next_samples(t)
            for k in range(ts.size):
                self._hist.append(self._propagate(self._hist[-1], float(ts[k]), acc[k], gyro[k]))
                self._raw.append((float(ts[k]), acc[k], gyro[k]))
            self.counters.imu_steps += ts.size

    # ------------------------------------------------------------------ outputs
    def state(self) -> dict:
        """The INS's newest state: t, position_ned, velocity_ned, rpy (ZYX, body FRD w.r.t. NED),
        C_nb, rates (bias-corrected gyro, body), b_a, b_g, P (15, 15)."""
        with self._lock:
            s = self._hist[-1]
            return dict(t=s.t, position_ned=s.p.copy(), velocity_ned=s.v.copy(), rpy=_rpy(s.C), C_nb=s.C.copy(),
                        rates=s.gyro - s.b_g, b_a=s.b_a.copy(), b_g=s.b_g.copy(), P=s.P.copy())

    def imu_since(self, t_after: float) -> list[tuple[float, np.ndarray, np.ndarray]]:
        """The raw IMU samples (t, acc, gyro) after flight time ``t_after`` (the last ~4 s are kept)."""
        with self._lock:
            return [r for r in self._raw if r[0] > t_after]

    def true_biases(self) -> tuple[np.ndarray, np.ndarray]:
        """(b_g, b_a) of the simulated IMU at its newest sample."""
        return self.imu.b_g.copy(), self.imu.b_a.copy()

    # ------------------------------------------------------------------ vision
    def fuse_vision(self, t_valid: float, position_ned, rpy, covariance=None, reset_counter: int | None = None) -> str:
        """Fuse one external-vision estimate valid at flight time ``t_valid``: NED position (3,),
        ZYX ``rpy`` (3,) (its yaw is used), ``covariance`` (6, 6) of (x, y, z, roll, pitch, yaw)
        or None. Returns what happened: fused, late, future, gated, bad."""
        c = self.counters
        pos = np.asarray(position_ned, dtype=float)
        rpy = np.asarray(rpy, dtype=float)
        cov = np.full((6, 6), np.nan) if covariance is None else np.asarray(covariance, dtype=float)
        if not (np.isfinite(pos).all() and np.isfinite(rpy[2])):
            c.vision_bad += 1
            return "bad"
        o = self.opt
        Rp = cov[:3, :3] if np.isfinite(cov[:3, :3]).all() else np.zeros((3, 3))
        Rp = 0.5 * (Rp + Rp.T)
        d = np.diag(Rp)
        Rp = Rp + np.diag(np.maximum(o.min_pos_sigma_m ** 2 - d, 0.0))
        r_yaw = cov[5, 5] if math.isfinite(cov[5, 5]) else 0.0
        r_yaw = max(r_yaw, o.min_yaw_sigma_rad ** 2)
        Rm = np.zeros((4, 4))
        Rm[:3, :3] = Rp
        Rm[3, 3] = r_yaw
        with self._lock:
            hist = self._hist
            if t_valid > hist[-1].t + 1e-9:
                c.vision_future += 1
                return "future"
            times = [s.t for s in hist]
            k = bisect.bisect_right(times, t_valid + 1e-9) - 1
            if k < 0 or (k == 0 and t_valid - times[0] > 1.0 / o.imu_rate_hz):
                c.vision_late += 1
                return "late"
            s = hist[k]
            P = s.P
            if reset_counter is not None and self._reset_counter is not None and reset_counter != self._reset_counter:
                c.vision_resets += 1
                P = P.copy()
                P[_P, _P] += np.eye(3)
                self._last_fused_t = -math.inf
            if reset_counter is not None:
                self._reset_counter = reset_counter
            H = np.zeros((4, 15))
            H[:3, _P] = _I3
            # d yaw(Exp(dth) C) / d dth, by central differences (exact enough, 3 evaluations)
            for i in range(3):
                e = np.zeros(3)
                e[i] = 1e-6
                H[3, 6 + i] = _wrap(_yaw(_exp(e) @ s.C) - _yaw(_exp(-e) @ s.C)) / 2e-6
            y = np.concatenate([pos - s.p, [_wrap(rpy[2] - _yaw(s.C))]])
            S = H @ P @ H.T + Rm
            nis = float(y @ np.linalg.solve(S, y))
            c.last = dict(t=t_valid, nis=nis, innovation=y.tolist())
            if nis > o.gate_sigma ** 2 and t_valid - self._last_fused_t < o.gate_reset_s:
                c.vision_gated += 1
                return "gated"
            K = np.linalg.solve(S, H @ P).T
            dx = K @ y
            IKH = np.eye(15) - K @ H
            Pn = IKH @ P @ IKH.T + K @ Rm @ K.T                  # Joseph form
            hist[k] = _Step(s.t, s.acc, s.gyro, s.p + dx[_P], s.v + dx[_V], _exp(dx[_TH]) @ s.C,
                            s.b_a + dx[_BA], s.b_g + dx[_BG], 0.5 * (Pn + Pn.T))
            for j in range(k + 1, len(hist)):                    # re-propagate to now
                nxt = hist[j]
                hist[j] = self._propagate(hist[j - 1], nxt.t, nxt.acc, nxt.gyro)
            c.repropagated_steps += len(hist) - 1 - k
            c.vision_fused += 1
            self._last_fused_t = max(self._last_fused_t, t_valid)
            return "fused"

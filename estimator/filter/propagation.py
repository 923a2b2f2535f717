"""Propagation models of the tag filter: the motion model between frames (eqs. [8]-[9], [20a]).

Each model moves the pose mean ``T_vi`` and the navigation block of the filter's error-state
covariance (:mod:`estimator.filter.state`) over ``dt`` with the body twist given by the
autopilot; the consider part of the state (tag and mount errors) is constant, so only its
cross-covariance with the navigation block moves (P_nc <- Phi P_nc). As OpenVINS keeps its
``Propagator`` (ov_msckf/src/state/Propagator.cpp) apart from the updaters, the update
(:mod:`estimator.filter.tagekf`) does not know which model ran.

- :class:`TwistPropagation` ("twist"): the twist is the truth plus white noise ``Sigma_w``;
  Xi = exp(-dt [v; w]^), F = Ad(Xi), Q = dt^2 Sigma_w (docs/conventions.md).
- :class:`TwistBiasPropagation` ("twist-bias"): the linear velocity input carries an error b
  in the frame the autopilot estimates it (local NED), v_input_ned = v_ned + b, modelled as a
  first-order Gauss-Markov process (time constant tau, stationary std sigma):
  b_k = exp(-dt / tau) b_{k-1} + w_b, Var(w_b) = sigma^2 (1 - exp(-2 dt / tau)). In the GPS-
  denied loop the autopilot's velocity is its own EKF's, which fuses this filter's output, so
  its error is correlated in time and not white; carried as a state, it is estimated through
  the tags (a velocity error makes the pose drift, which the corners see).
- :class:`ImuPropagation` ("imu"): no velocity input at all; the IMU's specific force and rate
  (:mod:`estimator.imu`) propagate pose, map-frame velocity, gyro and accelerometer biases,
  with the camera-IMU time offset t_d as a state (OpenVINS ``Propagator`` /
  ``StateHelper``). Driven by :meth:`estimator.filter.tagekf.TagEKF.predict_imu`, not by
  ``predict``.
"""
from __future__ import annotations

import math

import numpy as np

from estimator import lie
from estimator.frames import R_NED_MAP_ENU
from estimator.imu import ImuNoise, ImuSamples
from estimator.linalg import sym

__all__ = ["TwistPropagation", "TwistBiasPropagation", "ImuPropagation", "make_propagation"]


class TwistPropagation:
    """Body twist as given, white noise: eqs. [8]-[9] and [20a]."""

    name = "twist"
    n_states = 0

    def __init__(self, config=None):
        self.config = config

    def initial(self, batch: int):
        """Mean (B, n) and covariance (n, n) of the model's states at (re-)initialisation."""
        return np.zeros((batch, 0)), np.zeros((0, 0))

    def capture_shift(self, f):
        """The pose error at the frame's capture time is dxi + u t_d_error: (u (B, 6), index of
        t_d in the state, extra pose covariance (B, 6, 6) for the update, filters (B,) whose
        t_d is a consider state in it), or None when the model has no time offset (the state
        is at the frame's time)."""
        return None

    def predict(self, f, dt: float, xi, Sigma_w, measured: bool = True) -> None:
        """T <- Xi T, P_nav <- F P_nav F^T + dt^2 Sigma_w on filter ``f``; xi = -dt [v; w] (B, 6).
        ``measured``: whether the twist is the autopilot's (the twist model does not care)."""
        Xi, F = lie.se3_exp_adjoint(xi)
        f.T_vi = Xi @ f.T_vi
        Pj = f.P_joint
        # P_pp <- F P_pp F^T + Q, P_pc <- F P_pc for the consider part, which is constant
        Pj[:, :6, :] = F @ Pj[:, :6, :]
        Pj[:, :, :6] = Pj[:, :, :6] @ np.swapaxes(F, -1, -2)
        Pj[:, :6, :6] = sym(Pj[:, :6, :6] + (dt * dt) * Sigma_w)


class TwistBiasPropagation(TwistPropagation):
    """Twist whose linear velocity carries a Gauss-Markov error b (3,) in local NED.

    Mean: v_body = v_input - C b with C = R_vi R_map_ned (NED -> vehicle), b <- exp(-dt/tau) b.
    Error state [dxi; db]: with T_true = exp(dxi^) T_bar, b_true = b_bar + db and, to first
    order in dt as for the twist noise, dxi+ = F dxi - dt du where the twist error is
    du = [(C b)^ dphi - C db; 0], so
    Phi = [[F + [[0, -dt (C b)^], [0, 0]], [dt C; 0]], [0, exp(-dt/tau) 1_3]] and
    Q = blockdiag(dt^2 Sigma_w, sigma^2 (1 - exp(-2 dt / tau)) 1_3).
    """

    name = "twist-bias"
    n_states = 3

    def __init__(self, config):
        super().__init__(config)
        self.tau = float(config.velocity_bias_tau_s)
        self.sigma = float(config.velocity_bias_sigma)
        R_nm = R_NED_MAP_ENU if config.R_ned_map is None else np.asarray(config.R_ned_map, dtype=float)
        self.R_map_ned = np.ascontiguousarray(R_nm.T)

    def initial(self, batch: int):
        return np.zeros((batch, 3)), (self.sigma ** 2) * np.eye(3)

    def transition(self, T_vi, b, dt: float, xi, measured: bool = True):
        """Mean and error-state transition over ``dt``: (T_vi+ (B, 4, 4), b+ (B, 3), Phi (B, 9, 9))
        from T_vi (B, 4, 4), b (B, 3) and xi = -dt [v_input; w] (B, 6). ``measured`` False: the
        twist is not the autopilot's (stale telemetry, no motion assumed), so its error b does
        not enter the motion; b only evolves."""
        xi_in = xi
        a = math.exp(-dt / self.tau)
        Phi = np.zeros((len(T_vi), 9, 9))
        if measured:
            C = T_vi[:, :3, :3] @ self.R_map_ned                          # NED -> vehicle (B, 3, 3)
            Cb = (C @ b[..., None])[..., 0]
            xi_in = xi.copy()
            xi_in[:, :3] += dt * Cb                                       # -dt (v_input - C b)
        Xi, F = lie.se3_exp_adjoint(xi_in)
        Phi[:, :6, :6] = F
        if measured:
            Phi[:, :3, 3:6] -= dt * lie.so3_hat(Cb)
            Phi[:, :3, 6:9] = dt * C
        Phi[:, 6:9, 6:9] = a * np.eye(3)
        return Xi @ T_vi, a * b, Phi

    def predict(self, f, dt: float, xi, Sigma_w, measured: bool = True) -> None:
        f.T_vi, f.bias, Phi = self.transition(f.T_vi, f.bias, dt, xi, measured)
        Pj = f.P_joint
        Pj[:, :9, :] = Phi @ Pj[:, :9, :]
        Pj[:, :, :9] = Pj[:, :, :9] @ np.swapaxes(Phi, -1, -2)
        Q = np.zeros((f.batch, 9, 9) if Sigma_w.ndim == 3 else (9, 9))
        Q[..., :6, :6] = (dt * dt) * Sigma_w
        Q[..., 6:9, 6:9] = (self.sigma ** 2) * (-math.expm1(-2.0 * dt / self.tau)) * np.eye(3)
        Pj[:, :9, :9] = sym(Pj[:, :9, :9] + Q)


def _so3_exp_right_jacobian(phi):
    """Exp(phi) and the right Jacobian J_r(phi) = J_l(-phi) (n, 3, 3) of phi (n, 3) in one
    pass (Rodrigues, :mod:`estimator.lie`'s coefficients; Taylor series below theta = 1e-3),
    the IMU step's hot path."""
    t2 = np.einsum("ni,ni->n", phi, phi)
    small = t2 < 1e-6
    th = np.sqrt(np.where(small, 1.0, t2))
    sn = np.sin(th)
    A = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, sn / th)
    Bc = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - np.cos(th)) / (th * th))
    Cc = np.where(small, 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0, (th - sn) / (th * th * th))
    P = np.zeros((phi.shape[0], 3, 3))
    P[:, 0, 1], P[:, 0, 2], P[:, 1, 2] = -phi[:, 2], phi[:, 1], -phi[:, 0]
    P[:, 1, 0], P[:, 2, 0], P[:, 2, 1] = phi[:, 2], -phi[:, 1], phi[:, 0]
    P2 = P @ P
    eye = np.eye(3)
    return (eye + A[:, None, None] * P + Bc[:, None, None] * P2,
            eye - Bc[:, None, None] * P + Cc[:, None, None] * P2)


# Index map of the IMU model's error in its own working coordinates (:meth:`ImuPropagation.step`):
# [dp (map), dth (body, right), dv (map), db_g, db_a, dt_d].
_P, _TH, _V, _BG, _BA, _TD = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15), 15


class ImuPropagation(TwistPropagation):
    """Strapdown IMU propagation on SE(3) x R^3 with gyro / accelerometer biases and the
    camera-IMU time offset (OpenVINS ov_msckf/src/state/Propagator.cpp ``predict_and_compute``,
    Forster et al. 2017, "On-Manifold Preintegration", eqs. (24)-(26) and their bias Jacobians).

    Model states (``TagEKF.bias``, 10 per filter, after the pose): v (map-frame velocity of the
    vehicle, m/s), b_g (rad/s), b_a (m/s^2), t_d (s; t_imu = t_camera_stamp + t_d, OpenVINS'
    ``calib_dt_CAMtoIMU``). The pose keeps the filter's left perturbation T_vi = exp(dxi^) T_bar
    (vehicle frame); the others are additive, so the update moves them as it moves any model
    state. Noise and priors: ``FilterConfig.imu`` (:class:`estimator.imu.ImuNoise`, default the
    ICM-42688-P's datasheet figures).

    Mean, per interval dt between IMU samples with w = gyro - b_g, a = acc - b_a (the mean of the
    interval's two end samples) and C = C_iv: C+ = C Exp(w dt), C_m = C Exp(w dt / 2),
    v+ = v + (g + C_m a) dt, p+ = p + v dt + (g + C_m a) dt^2 / 2 (the mid-interval attitude
    rotates the specific force, so a turn at 1 g does not leave an O(dt) velocity bias).

    Error state: the step's Jacobian Phi_s is that of the textbook error (dp = p - p_bar, C =
    C_bar Exp(dth), dv, db) (OpenVINS' propagation page, with a right attitude error); the
    interval's product Phi_s,N .. Phi_s,1 and summed noise Q_s are computed once per frame and
    mapped to the filter's coordinates with x_s = A(C) x, A = blockdiag(-C_iv, -1_3, 1_10)
    (to first order p_true = p_bar - C_iv rho and C_true = C_bar Exp(-phi)):
    Phi = A(C_1)^-1 Phi_s A(C_0), Q = A(C_1)^-1 Q_s A(C_1)^-T, applied to the navigation block and
    its cross-covariance with the consider states once per frame, as OpenVINS'
    ``StateHelper::EKFPropagation`` does with its summed Phi.

    Time offset: the state is propagated to t_frame + t_d_hat (per filter); the frame was taken
    at t_frame + t_d, so its pose is exp(-dt_d [v_b; w]^) T (the motion over the offset error),
    i.e. the corners see dxi - [v_b; w] dt_d (OpenVINS' clone Jacobian w.r.t. calib_dt). The
    update takes that through :meth:`capture_shift` as a change of variables, so the corner
    update itself is unchanged.
    """

    name = "imu"
    n_states = 10
    #: Index of t_d among the model's states.
    TIME_OFFSET = 9

    def __init__(self, config):
        super().__init__(config)
        self.noise = getattr(config, "imu", None) or ImuNoise()
        self.g = self.noise.g_map
        self.t_frame = None        # (B,) stamp of the frame the state was last propagated to
        self.t_state = None        # (B,) IMU-clock time of the state
        self.w_last = None         # (B, 3) bias-corrected body rate at the state's time

    def initial(self, batch: int):
        """Prior of [v; b_g; b_a; t_d]: zero velocity and biases, t_d at its prior, diagonal
        covariance (:class:`estimator.imu.ImuNoise`). Re-anchors the state's IMU time to the
        last frame's stamp with the prior offset (the pose set by an initialisation is that frame's)."""
        n = self.noise
        mean = np.zeros((batch, 10))
        mean[:, 9] = n.time_offset_s
        cov = np.diag([n.velocity_sigma ** 2] * 3 + [n.gyro_bias_sigma ** 2] * 3 + [n.accel_bias_sigma ** 2] * 3
                      + [n.time_offset_sigma_s ** 2])
        if self.t_frame is not None:
            self.t_state = self.t_frame + n.time_offset_s
        self.w_last = np.zeros((batch, 3))
        return mean, cov

    def predict(self, f, dt: float, xi, Sigma_w, measured: bool = True) -> None:
        raise ValueError("predict: FilterConfig.propagation 'imu' is driven by IMU samples "
                         "(TagEKF.predict_imu), not by a twist")

    # ------------------------------------------------------------------ mean and step Jacobian
    def steps(self, C, p, v, bg, ba, dt, acc, gyro):
        """A frame's K intervals at once: (C+, p+, v+ after the last, w (K, B, 3), Phi_s (K, B, 16,
        16), Q_s (K, B, 16, 16) of each interval) from C = C_iv (B, 3, 3), p, v (B, 3) in the map,
        the biases (B, 3), dt (K, B) and the intervals' samples acc, gyro (K, B, 3), in the
        working coordinates (``_P`` ..). Only the attitude is chained interval by interval; the
        rotations, the velocity and position sums and every Jacobian are one array operation
        over all K x B pieces (the hot path of the service's imu propagation)."""
        n = self.noise
        K, B = dt.shape
        M = K * B
        w = gyro - bg
        a = (acc - ba).reshape(M, 3)
        d = dt.reshape(M)
        phi = (w * dt[..., None]).reshape(M, 3)
        Rs, Js = _so3_exp_right_jacobian(np.concatenate([phi, 0.5 * phi]))   # full and half step
        R, Rh, Jr, Jh = Rs[:M], Rs[M:], Js[:M], Js[M:]
        Cs = np.empty((K + 1, B, 3, 3))
        Cs[0] = C
        R_k = R.reshape(K, B, 3, 3)
        for k in range(K):
            Cs[k + 1] = Cs[k] @ R_k[k]
        Cm = Cs[:-1].reshape(M, 3, 3) @ Rh
        acc_map = self.g + (Cm @ a[..., None])[..., 0]
        dv = (acc_map * d[:, None]).reshape(K, B, 3)
        v_start = v + np.cumsum(dv, axis=0) - dv                # the velocity at each interval's start
        dtc = dt[..., None]
        p1 = p + np.sum(v_start * dtc + 0.5 * dv * dtc, axis=0)
        v1 = v + dv.sum(axis=0)
        Ax = Cm @ lie.so3_hat(a)
        dv_dth = -Ax @ np.swapaxes(Rh, -1, -2)                 # d(C_m a) / d dth
        d1, d2 = d[:, None, None], 0.5 * (d * d)[:, None, None]
        dv_dbg = 0.5 * d1 * (Ax @ Jh)                           # d(C_m a) / d db_g (half-step rotation)
        Phi = np.broadcast_to(np.eye(16), (M, 16, 16)).copy()
        Phi[:, _TH, _TH] = np.swapaxes(R, -1, -2)
        Phi[:, _TH, _BG] = -d1 * Jr
        Phi[:, _V, _TH] = d1 * dv_dth
        Phi[:, _V, _BG] = d1 * dv_dbg
        Phi[:, _V, _BA] = -d1 * Cm
        Phi[:, _P, _V] = d1 * np.eye(3)
        Phi[:, _P, _TH] = d2 * dv_dth
        Phi[:, _P, _BG] = d2 * dv_dbg
        Phi[:, _P, _BA] = -d2 * Cm
        # White sample noise enters as the biases do, Phi[:9, bias] n with Var(n) = sigma^2 / dt:
        # Q = sigma^2 dt G G^T with G = Phi[:9, bias] / dt (written without the division).
        Gg = np.zeros((M, 16, 3))
        Ga = np.zeros((M, 16, 3))
        Gg[:, _TH] = -Jr
        Gg[:, _V] = dv_dbg
        Gg[:, _P] = 0.5 * d1 * dv_dbg
        Ga[:, _V] = -Cm
        Ga[:, _P] = -0.5 * d1 * Cm
        Q = (n.gyro_noise ** 2) * d1 * (Gg @ np.swapaxes(Gg, -1, -2)) \
            + (n.accel_noise ** 2) * d1 * (Ga @ np.swapaxes(Ga, -1, -2))
        i = np.arange(3)
        Q[:, 9 + i, 9 + i] += (n.gyro_bias_walk ** 2) * d[:, None]
        Q[:, 12 + i, 12 + i] += (n.accel_bias_walk ** 2) * d[:, None]
        return Cs[-1], p1, v1, w, Phi.reshape(K, B, 16, 16), Q.reshape(K, B, 16, 16)

    @staticmethod
    def to_working(C_iv):
        """A (B, 16, 16) with x_working = A x_filter (first order; see the class docstring)."""
        B = C_iv.shape[0]
        A = np.broadcast_to(np.eye(16), (B, 16, 16)).copy()
        A[:, :3, :3] = -C_iv
        A[:, 3:6, 3:6] = -np.eye(3)
        return A

    @staticmethod
    def from_working(C_iv):
        """A^-1 (B, 16, 16) of :meth:`to_working`."""
        return ImuPropagation.to_working(np.swapaxes(C_iv, -1, -2))

    def transition(self, T_vi, x, t0, t1, samples: ImuSamples):
        """Mean and error-state transition from IMU time t0 to t1 (B,) each: (T_vi+ (B, 4, 4),
        x+ (B, 10), Phi (B, 16, 16), Q (B, 16, 16), w_end (B, 3) or None if no interval was
        crossed) in the filter's coordinates [dxi; dv; db_g; db_a; dt_d]."""
        B = T_vi.shape[0]
        C0 = np.swapaxes(T_vi[:, :3, :3], -1, -2)
        C, p = C0, -(C0 @ T_vi[:, :3, 3:])[..., 0]
        v, bg, ba = x[:, 0:3], x[:, 3:6], x[:, 6:9]
        dt, acc, gyro = samples.intervals(t0, t1)
        if dt.shape[0]:
            C, p, v, w, Phi, Q = self.steps(C, p, v, bg, ba, dt, acc, gyro)
            w_end = w[-1]
            Phi_s, Q_s = Phi[0], Q[0]
            for Phi_k, Q_k in zip(Phi[1:], Q[1:]):
                Phi_s = Phi_k @ Phi_s
                Q_s = Phi_k @ Q_s @ np.swapaxes(Phi_k, -1, -2) + Q_k
        else:                                          # no interval crossed: no motion
            w_end = None
            Phi_s = np.broadcast_to(np.eye(16), (B, 16, 16)).copy()
            Q_s = np.zeros((B, 16, 16))
        Ainv = self.from_working(C)
        Phi_f = Ainv @ Phi_s @ self.to_working(C0)
        Q_f = Ainv @ Q_s @ np.swapaxes(Ainv, -1, -2)
        C_vi = np.swapaxes(lie.project_to_rotation(C), -1, -2)
        T1 = np.broadcast_to(np.eye(4), (B, 4, 4)).copy()
        T1[:, :3, :3] = C_vi
        T1[:, :3, 3] = -(C_vi @ p[..., None])[..., 0]
        x1 = x.copy()
        x1[:, 0:3] = v
        return T1, x1, Phi_f, Q_f, w_end

    def predict_imu(self, f, t_frame: float, samples: ImuSamples) -> None:
        """Propagate filter ``f`` to the frame stamped ``t_frame``: each filter b from its IMU
        time to t_frame + t_d_hat_b (never backwards) over ``samples``. Before ``f`` is
        initialised (or on the first call) this only records the frame's time: the state
        starts there."""
        B = f.batch
        if self.t_state is None or not f.initialized:
            self.t_frame = np.full(B, float(t_frame))
            self.t_state = self.t_frame + f.bias[:, self.TIME_OFFSET]
            return
        t0 = self.t_state
        t1 = np.maximum(float(t_frame) + f.bias[:, self.TIME_OFFSET], t0)
        f.T_vi, f.bias, Phi, Q, w_end = self.transition(f.T_vi, f.bias, t0, t1, samples)
        if w_end is not None:
            self.w_last = samples.at(t1)[1] - f.bias[:, 3:6]               # body rate at the state's time
        self.t_frame = np.full(B, float(t_frame))
        self.t_state = t1
        Pj = f.P_joint
        Pj[:, :16, :] = Phi @ Pj[:, :16, :]
        Pj[:, :, :16] = Pj[:, :, :16] @ np.swapaxes(Phi, -1, -2)
        Pj[:, :16, :16] = sym(Pj[:, :16, :16] + Q)

    def capture_shift(self, f):
        """(u, index of t_d, extra, consider): the frame's pose error is dxi + u dt_d with
        u = -[v_b; w] (B, 6) (see the class docstring); ``extra`` (B, 6, 6) the covariance of
        what that first-order term leaves out, added to the pose block for the update;
        ``consider`` (B,) the filters whose t_d is a consider state in this update.

        The EKF drops the product of the velocity / rate errors and the offset error
        (1 m/s x 50 ms = 5 cm right after initialisation); its variance sigma_td^2 Sigma_u,
        Sigma_u = blockdiag(C_vi Sigma_v C_vi^T, Sigma_bg), is carried instead. And until a
        filter's velocity and accelerometer bias are settled (every axis' std below
        ``ImuNoise.time_offset_velocity_gate`` / ``time_offset_accel_bias_gate``), t_d is a
        consider state (Schmidt: the pose covariance accounts for it, its own mean and variance
        are not updated): from rest, an accelerometer-bias or tilt error of 2 mg makes the
        same pose drift as tens of ms of offset, and t_d would be "learned" from them."""
        u = np.empty((f.batch, 6))
        C_vi = f.T_vi[:, :3, :3]
        u[:, :3] = -(C_vi @ f.bias[:, 0:3, None])[..., 0]                     # body velocity C_vi v
        u[:, 3:] = -self.w_last
        Pj = f.P_joint
        c = 6 + self.TIME_OFFSET
        extra = np.zeros((f.batch, 6, 6))
        extra[:, :3, :3] = C_vi @ Pj[:, 6:9, 6:9] @ np.swapaxes(C_vi, -1, -2)
        extra[:, 3:, 3:] = Pj[:, 9:12, 9:12]
        n = self.noise
        consider = (np.einsum("bii->bi", Pj[:, 6:9, 6:9]).max(-1) > n.time_offset_velocity_gate ** 2) | (
            np.einsum("bii->bi", Pj[:, 12:15, 12:15]).max(-1) > n.time_offset_accel_bias_gate ** 2)
        return u, c, Pj[:, c, c][:, None, None] * extra, consider

    def nav_state(self, f, b: int = 0) -> dict:
        """Filter ``b``'s model states with their standard deviations: v (map, m/s), b_g (rad/s),
        b_a (m/s^2), t_d (s), and the IMU time t of the state."""
        x = f.bias[b]
        sd = np.sqrt(np.diag(f.P_joint[b, 6:16, 6:16]))
        return dict(v=x[0:3].copy(), b_g=x[3:6].copy(), b_a=x[6:9].copy(), t_d=float(x[9]),
                    sigma_v=sd[0:3], sigma_b_g=sd[3:6], sigma_b_a=sd[6:9], sigma_t_d=float(sd[9]),
                    t=None if self.t_state is None else float(self.t_state[b]))


def make_propagation(config):
    """The propagation model of ``config.propagation``."""
    if config.propagation == "twist":
        return TwistPropagation(config)
    if config.propagation == "twist-bias":
        return TwistBiasPropagation(config)
    if config.propagation == "imu":
        return ImuPropagation(config)
    raise ValueError(f"FilterConfig.propagation: unknown {config.propagation!r}")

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
"""
from __future__ import annotations

import math

import numpy as np

from estimator import lie
from estimator.frames import R_NED_MAP_ENU
from estimator.linalg import sym

__all__ = ["TwistPropagation", "TwistBiasPropagation", "make_propagation"]


class TwistPropagation:
    """Body twist as given, white noise: eqs. [8]-[9] and [20a]."""

    name = "twist"
    n_states = 0

    def __init__(self, config=None):
        self.config = config

    def initial(self, batch: int):
        """Mean (B, n) and covariance (n, n) of the model's states at (re-)initialisation."""
        return np.zeros((batch, 0)), np.zeros((0, 0))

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


def make_propagation(config):
    """The propagation model of ``config.propagation``."""
    if config.propagation == "twist":
        return TwistPropagation(config)
    if config.propagation == "twist-bias":
        return TwistBiasPropagation(config)
    raise ValueError(f"FilterConfig.propagation: unknown {config.propagation!r}")

"""The filter's update algebra on the whole error state (:mod:`estimator.filter.state`), given
what a measurement contributes; the measurement preparation (projection, Jacobians, gating,
which tags enter the state) is :class:`estimator.filter.tagekf.TagEKF`'s. As OpenVINS'
``StateHelper::EKFUpdate`` (ov_msckf/src/state/StateHelper.cpp) these know nothing of tags.

Two kinds of measurement reach them:

- the TIE-EKF / EKF corners, whose installation error is marginalised into the noise
  (eq. [19]): they inform the pose rows only, as information Lambda (B, 6, 6) and
  beta (B, 6) summed over the used tags (:func:`information_update`, its square-root form
  :func:`information_update_sqrt`);
- the Schmidt / augmented corners, linear in the whole state through H = [G, 0, E', M] with
  noise sigma_px^2 1 (:func:`kalman_update`, stacked; :func:`schmidt_update_sequential`, tag
  by tag for the consider filter).

Each returns the posterior covariance and the correction dx (B, D) of the error state; the
caller moves the mean (the pose by exp(dxi^) T, the rest additively).
"""
from __future__ import annotations

import numpy as np

from estimator.linalg import sym, whiten

__all__ = ["information_update", "information_update_sqrt", "kalman_update", "schmidt_update_sequential"]

_EYE6 = np.eye(6)


def information_update(P, Lam, beta):
    """(P+, dx) for information (Lam, beta) on the pose rows of a state with covariance P
    (B, D, D), any PSD P (np.linalg; the reference of :func:`information_update_sqrt`).

    Eqs. [20b]-[20c] with the stacked G, R, written with E = [1_6; 0] (the measurement sees
    the pose): A = 1 - K H = (1 + P E Lam E^T)^-1, dx = K nu = A P E beta and the Joseph form
    (1 - K H) P (1 - K H)^T + K R K^T = A (P + P E Lam E^T P) A^T."""
    D = P.shape[-1]
    Pp = P[:, :, :6]
    PL = Pp @ Lam
    if D == 6:
        A = np.linalg.inv(_EYE6 + PL)
    else:
        IPL = np.broadcast_to(np.eye(D), P.shape).copy()
        IPL[:, :, :6] += PL
        A = np.linalg.inv(IPL)
    dx = (A @ (Pp @ beta[..., None]))[..., 0]
    return sym(A @ (P + PL @ P[:, :6, :]) @ np.swapaxes(A, -1, -2)), dx


def information_update_sqrt(L_x, Lam, beta):
    """:func:`information_update` in square-root form, from the lower Cholesky factor L_x
    (B, D, D) of P: with L_6 = L_x's first six rows (the pose's) and
    1 + L_6^T Lam L_6 = L_N L_N^T, X = L_N^-1 L_x^T gives P+ = X^T X = (P^-1 + E Lam E^T)^-1
    and dx = P+ E beta; the D x D Cholesky is the entry-wise one of :func:`estimator.linalg.whiten`."""
    D = L_x.shape[-1]
    L6 = L_x[:, :6, :]
    L6T = np.swapaxes(L6, -1, -2)
    X, _ = whiten((_EYE6 if D == 6 else np.eye(D)) + L6T @ Lam @ L6, np.swapaxes(L_x, -1, -2))
    Xt = np.swapaxes(X, -1, -2)
    return Xt @ X, (Xt @ (X[:, :, :6] @ beta[..., None]))[..., 0]


def kalman_update(P, H, nu, s2: float, consider_from: int | None = None):
    """(P+, dx) of the stacked update with H (B, m, D), innovation nu (B, m) and noise
    s2 1_m: S = H P H^T + s2 1, K = P H^T S^-1, with the gain's rows from ``consider_from`` on
    set to zero (the Schmidt-Kalman gain of consider states; None: the optimal gain), and the
    Joseph form (1 - K H) P (1 - K H)^T + s2 K K^T, valid for any gain."""
    PHs = P @ np.swapaxes(H, -1, -2)                                   # (B, D, m)
    S = H @ PHs + s2 * np.eye(H.shape[-2])
    K = np.swapaxes(np.linalg.solve(S, np.swapaxes(PHs, -1, -2)), -1, -2)   # P H^T S^-1 (S symmetric)
    if consider_from is not None:
        K[:, consider_from:] = 0.0
    IKH = np.eye(P.shape[-1]) - K @ H
    P_new = sym(IKH @ P @ np.swapaxes(IKH, -1, -2) + s2 * (K @ np.swapaxes(K, -1, -2)))
    return P_new, (K @ nu[..., None])[..., 0]


def schmidt_update_sequential(P, G, Ep, Em, nu, slot_cols, used, s2: float, consider_from: int,
                              mount_index: int):
    """(P+, dx) of the Schmidt update (:func:`kalman_update` with ``consider_from``), tag by tag.

    Tag j's rows are H_j = [G_j (B, 8, 6) on the pose, Ep_j (B, 8, d) on its slot's columns
    ``slot_cols`` (B, M, d), Em_j (B, 8, 6) on the mount's (from ``mount_index``; Em None: no
    mount state)]; ``used`` (B, M) selects the tags, nu (B, M, 8) their innovations.

    The Schmidt gain's estimated rows are the optimal gain's, so its Joseph form equals the
    optimal (Kalman) update for the estimated block and its cross-covariances, with the
    consider states' mean and covariance then put back to the prior. The optimal update of
    independent measurement blocks (R = s2 1) can be processed one tag at a time with H fixed
    at the prior (nu_j - H_j dx of the tags already processed): per tag an 8x8
    S_j = H_j P H_j^T + s2 1 = L L^T, Z = L^-1 [H_j P | nu_j - H_j dx], P <- P - Z^T Z,
    dx <- dx + Z^T z_nu; at the end P_cc <- P_cc(prior) and the consider part of dx is
    dropped by the caller. Same result as the 8M x 8M stacked solve, at 8x8 cost."""
    B, M = used.shape
    Pj = P.copy()
    D = Pj.shape[-1]
    c0 = consider_from
    Pee0 = P[:, c0:, c0:]
    dx = np.zeros((B, D))
    bidx = np.arange(B)[:, None]
    eye8 = s2 * np.eye(8)
    m = mount_index
    ds = slot_cols.shape[-1]
    for j in range(M):
        u = used[:, j]
        if not u.any():
            continue
        s_idx = slot_cols[:, j]                                                       # (B, ds)
        Gj = G[:, j] * u[:, None, None]
        Ej = Ep[:, j] * u[:, None, None]
        EjT = np.swapaxes(Ej, -1, -2)
        C = Gj @ Pj[:, :6] + Ej @ Pj[bidx, s_idx]                                     # H_j P (B, 8, D)
        innov = np.where(u[:, None], nu[:, j], 0.0) - (Gj @ dx[:, :6, None])[..., 0] \
            - (Ej @ np.take_along_axis(dx, s_idx, axis=1)[..., None])[..., 0]
        if Em is not None:
            Mj = Em[:, j] * u[:, None, None]
            C = C + Mj @ Pj[:, m:m + 6]
            innov = innov - (Mj @ dx[:, m:m + 6, None])[..., 0]
        C_s = np.take_along_axis(C, np.broadcast_to(s_idx[:, None, :], (B, 8, ds)), axis=2)
        S = C[:, :, :6] @ np.swapaxes(Gj, -1, -2) + C_s @ EjT + eye8                     # H_j P H_j^T + s2 1
        if Em is not None:
            S = S + C[:, :, m:m + 6] @ np.swapaxes(Mj, -1, -2)
        Z, _ = whiten(S, np.concatenate([C, innov[..., None]], axis=-1))            # (B, 8, D + 1)
        Zc = Z[..., :D]
        Pj -= np.swapaxes(Zc, -1, -2) @ Zc
        dx += np.einsum("bki,bk->bi", Zc, Z[..., D])
    Pj[:, c0:, c0:] = Pee0
    return sym(Pj), dx

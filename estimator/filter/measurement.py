"""Measurement model of the tag corners, eqs. [10]-[19]: predicted ideal pixels, the pose
Jacobian G = S Z (eq. [13]), the installation-error Jacobian E' (eq. [18b]), the mount
Jacobian, and the per-tag noise block R_j of eq. [19].

Corners are in *ideal* pinhole pixels (undistorted, :meth:`estimator.camera.Camera.undistort`),
so the pinhole model below is exact; docs/conventions.md fixes the frames and corner order.
"""
from __future__ import annotations

import numpy as np

from estimator import lie
from estimator.camera import Camera
from estimator.linalg import sym
from estimator.tagmap import tag_corners

__all__ = ["project_and_jacobian", "project_flat", "measurement_model", "mount_jacobian", "tag_noise_block"]


def project_and_jacobian(R_vi, t_vi, p_map, R_cv, t_cv, K):
    """Core of eqs. [10]-[14]: map points p_map (..., 3) seen from T_vi.

    Returns ideal pixels y (..., 2), depth Z (...), and G (..., 2, 6) = S_k Z_k with
    Z_k = D^T T_cv (T_vi p)^odot = R_cv [1 | -q^] (q = T_vi p in the vehicle frame).
    With A = S_k R_cv (2x3), a row a of A gives the row [a, q x a] of G since
    -a q^ = (q x a)^T. Shapes broadcast: R_vi (..., 3, 3), t_vi (..., 3).
    """
    q = (R_vi @ p_map[..., None])[..., 0] + t_vi
    z = q @ R_cv.T + t_cv
    Zc = z[..., 2]
    iz = 1.0 / np.where(np.abs(Zc) > 1e-12, Zc, 1e-12)
    # With Kp = [[fx, s, 0], [0, fy, 0]] and c = (cx, cy): y = Kp z / Z + c and
    # S_k = (Kp - (y - c) e3^T) / Z (eq. [14a]), so A = S_k R_cv needs only Kp R_cv, R_cv[2].
    Kp = np.array([[K[0, 0], K[0, 1], 0.0], [0.0, K[1, 1], 0.0]])
    m = (z @ Kp.T) * iz[..., None]
    y = m + K[:2, 2]
    A = iz[..., None, None] * ((Kp @ R_cv) - m[..., :, None] * R_cv[2])     # (..., 2, 3)
    q0, q1, q2 = q[..., None, 0], q[..., None, 1], q[..., None, 2]
    a0, a1, a2 = A[..., 0], A[..., 1], A[..., 2]
    G = np.concatenate([A, np.stack([q1 * a2 - q2 * a1, q2 * a0 - q0 * a2, q0 * a1 - q1 * a0], -1)], -1)
    return y, Zc, G


def project_flat(R_vi, t_vi, p_flat, R_cv, t_cv, K):
    """:func:`project_and_jacobian` for B poses R_vi (B, 3, 3), t_vi (B, 3) and one set of
    map points p_flat (P, 3): y (B, P, 2), Z (B, P), G (B, P, 2, 6). The point transforms are
    two (P, 3) x (3, 3) products per pose, the rest scalar formulas on (B, P) arrays."""
    q = p_flat @ np.swapaxes(R_vi, -1, -2) + t_vi[:, None]                 # vehicle frame (B, P, 3)
    z = q @ R_cv.T + t_cv
    Zc = z[..., 2]
    iz = 1.0 / np.where(np.abs(Zc) > 1e-12, Zc, 1e-12)
    fx, sk, fy = K[0, 0], K[0, 1], K[1, 1]
    m0 = (fx * z[..., 0] + sk * z[..., 1]) * iz
    m1 = (fy * z[..., 1]) * iz
    y = np.stack([m0 + K[0, 2], m1 + K[1, 2]], axis=-1)
    # A = S_k R_cv (eq. [14a]): row r is ((Kp R_cv)_r - m_r R_cv[2]) / Z; G row = [a, q x a]
    KpR = np.array([[fx, sk, 0.0], [0.0, fy, 0.0]]) @ R_cv
    r2 = R_cv[2]
    q0, q1, q2 = q[..., 0], q[..., 1], q[..., 2]
    rows = []
    for r, m in ((0, m0), (1, m1)):
        miz = m * iz
        a0, a1, a2 = (KpR[r, 0] * iz - r2[0] * miz, KpR[r, 1] * iz - r2[1] * miz, KpR[r, 2] * iz - r2[2] * miz)
        rows += [a0, a1, a2, q1 * a2 - q2 * a1, q2 * a0 - q0 * a2, q0 * a1 - q1 * a0]
    G = np.stack(rows, axis=-1).reshape(Zc.shape + (2, 6))
    return y, Zc, G


def measurement_model(T_vi, T_cv, camera: Camera, T_it, size):
    """Predicted ideal-pixel corners and Jacobians of one tag, eqs. [12]-[18].

    T_vi (..., 4, 4), T_it (..., 4, 4) (broadcast), size scalar or (...).
    Returns ``y`` (..., 4, 2) corners in convention order, ``G`` (..., 8, 6) = d y / d dxi
    (eq. [13]: G = S Z) and ``Eprime`` (..., 8, 6) = d y / d eps_tau (eq. [18b]:
    E' = S D^T T_cv T_vi (T_it P_n)^odot). Rows are (u0, v0, u1, v1, ...).
    E' equals G Ad(T_vi) because T_vi exp(eps^) = exp((Ad(T_vi) eps)^) T_vi.
    """
    T_vi = np.asarray(T_vi, dtype=float)
    T_it = np.asarray(T_it, dtype=float)
    T_cv = np.asarray(T_cv, dtype=float)
    size = np.asarray(size, dtype=float)
    P = tag_corners(1.0) * size[..., None, None]                      # (..., 4, 3)
    p_map = np.einsum("...ij,...nj->...ni", T_it[..., :3, :3], P) + T_it[..., None, :3, 3]
    y, _, G = project_and_jacobian(T_vi[..., None, :3, :3], T_vi[..., None, :3, 3], p_map,
                                   T_cv[:3, :3], T_cv[:3, 3], camera.K)
    G = G.reshape(G.shape[:-3] + (8, 6))
    Ad = lie.adjoint(T_vi, validate=False)
    Eprime = G @ Ad
    return y, G, Eprime


def mount_jacobian(G, T_cv) -> np.ndarray:
    """d y / d e_m (..., 8, 6) of the corners for a camera-mount error T_cv_true = exp(e_m^) T_cv
    (left perturbation in the camera frame): S D^T (T_cv T_vi p)^odot, eq. [13] with the
    camera-frame point. Equal to G Ad(T_cv)^-1 since T_cv exp(dxi^) = exp((Ad(T_cv) dxi)^) T_cv;
    G (..., 8, 6) from :func:`measurement_model`."""
    return np.asarray(G, dtype=float) @ lie.adjoint(lie.se3_inverse(lie.check_transform(T_cv, "T_cv")))


def tag_noise_block(Eprime, Sigma_tau, sigma_px: float) -> np.ndarray:
    """R_j = E'_j Sigma_tau E'_j^T + sigma_px^2 1_8 (eq. [19]); (..., 8, 6) -> (..., 8, 8)."""
    Eprime = np.asarray(Eprime, dtype=float)
    R = Eprime @ np.asarray(Sigma_tau, dtype=float) @ np.swapaxes(Eprime, -1, -2)
    R = sym(R)
    R = R + (float(sigma_px) ** 2) * np.eye(Eprime.shape[-2])
    return R

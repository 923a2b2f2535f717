"""Consider states of the Schmidt filter: the moments of a tag's corner displacements under
its installation error (docs/schmidt.md, "Why corners").
"""
from __future__ import annotations

import numpy as np

from estimator import lie
from estimator.linalg import sym
from estimator.tagmap import tag_corners

__all__ = ["corner_displacement_moments", "corner_displacement_nodes"]


def corner_displacement_moments(T_it, Sigma_tau, size, points: int = 4):
    """Mean (M, 4, 3) and covariance (M, 12, 12) of the world displacements
    d_k = exp(eps^) p_k - p_k of each tag's four corners p_k = T_it P_k (convention order),
    eps ~ N(0, Sigma_tau) the world-frame left installation error of eq. [16]; T_it (M, 4, 4)
    or (4, 4), Sigma_tau (M, 6, 6) or (6, 6), size (M,) or scalar.

    Computed on the exact map by Gauss-Hermite quadrature over the range of Sigma_tau
    (eps = L z, z ~ N(0, 1_r), r = rank; ``points`` nodes per axis, 4: exact for polynomials
    of degree 7 in each z, 4^6 = 4096 points and about 5 ms at full rank, once per tag; within
    1e-5 of 7 nodes at 10 deg, tests/test_schmidt.py). To first
    order d_k = [1 | -p_k^] eps (eq. [18b]); to second order the corners are also pulled toward the centre of rotation by phi x (phi x p_k) / 2 (a
    rotated square's corners lie on a circle, not on its tangents), which is the mean the
    first-order model leaves out. The covariance's terms of fourth order in eps (that pull's
    spread, and the third-order term's correlation with the first) partly cancel, so a
    truncated expansion gets them wrong; the quadrature does not truncate."""
    T_it = np.asarray(T_it, dtype=float)
    Sigma = np.asarray(Sigma_tau, dtype=float)
    single = T_it.ndim == 2
    T_it, Sigma = T_it.reshape(-1, 4, 4), Sigma.reshape(-1, 6, 6)
    size = np.broadcast_to(np.asarray(size, dtype=float), (len(T_it),))
    mean, cov = np.zeros((len(T_it), 4, 3)), np.zeros((len(T_it), 12, 12))
    for m in range(len(T_it)):
        nodes = corner_displacement_nodes(T_it[m], Sigma[m], size[m], points)
        if nodes is None:
            continue
        d, wz = nodes[0].reshape(-1, 12), nodes[1]
        mu = wz @ d
        dc = d - mu
        mean[m] = mu.reshape(4, 3)
        cov[m] = sym((dc * wz[:, None]).T @ dc)
    return (mean[0], cov[0]) if single else (mean, cov)


def corner_displacement_nodes(T_it, Sigma_tau, size, points: int = 4):
    """The quadrature of :func:`corner_displacement_moments` for one tag: the corner
    displacements d (n, 4, 3) = exp(eps^) p_k - p_k at the Gauss-Hermite nodes eps = L z
    (``points`` per axis over the r = rank(Sigma_tau) directions, n = points^r) and their
    weights (n,) (sum 1); None when Sigma_tau = 0."""
    lam, V = np.linalg.eigh(sym(np.asarray(Sigma_tau, dtype=float)))
    keep = lam > 1e-12 * max(lam.max(), 0.0)
    if not keep.any():
        return None
    x, w = np.polynomial.hermite_e.hermegauss(int(points))
    w = w / w.sum()
    L = V[:, keep] * np.sqrt(lam[keep])
    r = L.shape[1]
    z = np.stack(np.meshgrid(*([x] * r), indexing="ij"), -1).reshape(-1, r)
    wz = np.prod(np.stack(np.meshgrid(*([w] * r), indexing="ij"), -1).reshape(-1, r), axis=1)
    E = lie.se3_exp(z @ L.T)                                                      # (n, 4, 4)
    T_it = np.asarray(T_it, dtype=float)
    p = tag_corners(float(size)) @ T_it[:3, :3].T + T_it[:3, 3]                     # (4, 3)
    return np.einsum("nij,kj->nki", E[:, :3, :3], p) + E[:, None, :3, 3] - p, wz

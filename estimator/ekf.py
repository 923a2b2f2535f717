"""The tag installation error-aware on-manifold EKF (TIE-EKF, paper eqs. [8]-[20]).

State: ``T_vi`` (map -> vehicle) in SE(3) with the 6x6 covariance ``P`` of the *left*
perturbation ``T_vi = exp(dxi^) T_bar_vi`` (vehicle frame, [rho; phi]); docs/conventions.md.

Measurements are the four corners of each visible tag in *ideal* pinhole pixels (undistort
first, :meth:`estimator.camera.Camera.undistort`). Each tag contributes an 8x8 noise block
``R_j = E'_j Sigma_tau_j E'_j^T + sigma_px^2 1`` (eq. [19]) that keeps the correlation of its
corners through their common installation error; ``mode="ekf"`` is the plain EKF of
Kayhani et al. 2022 (Sigma_tau = 0) with the same code.

Beyond the paper (docs/schmidt.md): ``mode="schmidt"`` augments the state with the
installation error eps_tau of each tag in view as a *consider* state (cross-covariances
propagated and updated, the tag errors' mean and covariance kept at the map's prior), so
repeated views of a misplaced tag are correlated; ``mode="augmented"`` estimates eps_tau as
well (full gain), for the tag audit. Both keep ``P`` as the 6x6 pose block.

Everything is batched: ``TagEKF(batch=B)`` runs B independent filters (the Monte Carlo's
iterations) with per-filter visibility masks; B = 1 is the live service. Arrays are
``(B, ...)``; there is no Python loop over the batch.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from estimator import lie
from estimator.camera import Camera
from estimator.frames import R_NED_MAP_ENU
from estimator.tagmap import TagMap, tag_corners

MODES = ("tie", "ekf", "schmidt", "augmented")
#: Modes whose state is augmented with per-tag installation errors (docs/schmidt.md).
JOINT_MODES = ("schmidt", "augmented")
#: What a tag's consider state is in "schmidt" (FilterConfig.consider).
CONSIDER = ("corners", "pose")
_EYE6 = np.eye(6)
#: Smallest batch for the entry-wise (vectorised over the batch) update paths; below it the
#: np.linalg per-matrix path is faster (tools/bench_filter.py: single vs batched).
_FAST_MIN_BATCH = 8


# =============================================================================== helpers
def chi2_ppf_even(p: float, dof: int) -> float:
    """Quantile of the chi-square distribution with an even number of degrees of freedom.

    For even k the CDF is closed form, 1 - exp(-x/2) sum_{i<k/2} (x/2)^i / i!, so bisection
    gives the gate without depending on scipy at run time.
    """
    if dof <= 0 or dof % 2:
        raise ValueError(f"chi2_ppf_even: dof must be a positive even integer, got {dof}")
    if not 0.0 < p < 1.0:
        raise ValueError(f"chi2_ppf_even: probability must be in (0, 1), got {p}")

    def cdf(x: float) -> float:
        h = 0.5 * x
        term, s = 1.0, 1.0
        for i in range(1, dof // 2):
            term *= h / i
            s += term
        return 1.0 - math.exp(-h) * s

    lo, hi = 0.0, float(dof)
    while cdf(hi) < p:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if cdf(mid) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12 * hi:
            break
    return 0.5 * (lo + hi)


def _sym(A: np.ndarray) -> np.ndarray:
    return 0.5 * (A + np.swapaxes(A, -1, -2))


def _exp_coeffs(th2: float):
    """A = sin t / t, B = (1 - cos t) / t^2, C = (t - sin t) / t^3, series for small t."""
    if th2 < 1e-8:
        return 1.0 - th2 / 6.0 + th2 * th2 / 120.0, 0.5 - th2 / 24.0 + th2 * th2 / 720.0, \
            1.0 / 6.0 - th2 / 120.0 + th2 * th2 / 5040.0
    th = math.sqrt(th2)
    sn, cs = math.sin(th), math.cos(th)
    return sn / th, (1.0 - cs) / th2, (th - sn) / (th2 * th)


def se3_exp_adjoint(xi, with_adjoint: bool = True):
    """exp(xi^) (B, 4, 4) and Ad(exp(xi^)) (B, 6, 6) for xi (B, 6), the filter's hot path.

    Same closed form as :func:`estimator.lie.se3_exp` (eq. [3a]) and eq. [6]; without input
    validation (the caller checks once) and, for B = 1, in scalar arithmetic, where numpy's
    per-call overhead would dominate.
    """
    xi = np.asarray(xi, dtype=float)
    B = xi.shape[0]
    if B == 1:
        r0, r1, r2, p0, p1, p2 = xi[0].tolist()
        th2 = p0 * p0 + p1 * p1 + p2 * p2
        a, b, c = _exp_coeffs(th2)
        # Phi^2 = phi phi^T - th2 1
        R = [[1.0 + b * (p0 * p0 - th2), -a * p2 + b * p0 * p1, a * p1 + b * p0 * p2],
             [a * p2 + b * p0 * p1, 1.0 + b * (p1 * p1 - th2), -a * p0 + b * p1 * p2],
             [-a * p1 + b * p0 * p2, a * p0 + b * p1 * p2, 1.0 + b * (p2 * p2 - th2)]]
        V = [[1.0 + c * (p0 * p0 - th2), -b * p2 + c * p0 * p1, b * p1 + c * p0 * p2],
             [b * p2 + c * p0 * p1, 1.0 + c * (p1 * p1 - th2), -b * p0 + c * p1 * p2],
             [-b * p1 + c * p0 * p2, b * p0 + c * p1 * p2, 1.0 + c * (p2 * p2 - th2)]]
        t = [V[i][0] * r0 + V[i][1] * r1 + V[i][2] * r2 for i in range(3)]
        T = np.array([[R[0][0], R[0][1], R[0][2], t[0]], [R[1][0], R[1][1], R[1][2], t[1]],
                      [R[2][0], R[2][1], R[2][2], t[2]], [0.0, 0.0, 0.0, 1.0]])[None]
        if not with_adjoint:
            return T, None
        tx = [[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]]
        tR = [[tx[i][0] * R[0][j] + tx[i][1] * R[1][j] + tx[i][2] * R[2][j] for j in range(3)] for i in range(3)]
        z = [0.0, 0.0, 0.0]
        Ad = np.array([R[0] + tR[0], R[1] + tR[1], R[2] + tR[2], z + R[0], z + R[1], z + R[2]])[None]
        return T, Ad
    return _se3_exp_batch(xi, with_adjoint)


def _project_and_jacobian(R_vi, t_vi, p_map, R_cv, t_cv, K):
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


def _project_flat(R_vi, t_vi, p_flat, R_cv, t_cv, K):
    """:func:`_project_and_jacobian` for B poses R_vi (B, 3, 3), t_vi (B, 3) and one set of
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


def _se3_exp_batch(xi, with_adjoint: bool = True):
    """exp(xi^) (B, 4, 4) and Ad (B, 6, 6) for B > 1, eq. [3a] and [6], on (B,) scalar arrays."""
    rho, phi = xi[:, :3], xi[:, 3:]
    x, y, z = phi[:, 0], phi[:, 1], phi[:, 2]
    th2 = x * x + y * y + z * z
    small = th2 < 1e-8
    ts2 = np.where(small, 1.0, th2)
    th = np.sqrt(ts2)
    sn, cs = np.sin(th), np.cos(th)
    a = np.where(small, 1.0 - th2 / 6.0 + th2 * th2 / 120.0, sn / th)
    b = np.where(small, 0.5 - th2 / 24.0 + th2 * th2 / 720.0, (1.0 - cs) / ts2)
    c = np.where(small, 1.0 / 6.0 - th2 / 120.0 + th2 * th2 / 5040.0, (th - sn) / (ts2 * th))
    B = xi.shape[0]
    T = np.zeros((B, 4, 4))
    R = T[:, :3, :3]
    bx, by, bz = b * x, b * y, b * z
    d = 1.0 - b * th2
    R[:, 0, 0] = d + bx * x
    R[:, 1, 1] = d + by * y
    R[:, 2, 2] = d + bz * z
    R[:, 0, 1] = bx * y - a * z
    R[:, 1, 0] = bx * y + a * z
    R[:, 0, 2] = bx * z + a * y
    R[:, 2, 0] = bx * z - a * y
    R[:, 1, 2] = by * z - a * x
    R[:, 2, 1] = by * z + a * x
    # V rho = rho + b phi x rho + c phi x (phi x rho)
    r0, r1, r2 = rho[:, 0], rho[:, 1], rho[:, 2]
    u0, u1, u2 = y * r2 - z * r1, z * r0 - x * r2, x * r1 - y * r0
    w0, w1, w2 = y * u2 - z * u1, z * u0 - x * u2, x * u1 - y * u0
    T[:, 0, 3] = r0 + b * u0 + c * w0
    T[:, 1, 3] = r1 + b * u1 + c * w1
    T[:, 2, 3] = r2 + b * u2 + c * w2
    T[:, 3, 3] = 1.0
    if not with_adjoint:
        return T, None
    t0, t1, t2 = T[:, 0, 3], T[:, 1, 3], T[:, 2, 3]
    Ad = np.zeros((B, 6, 6))
    Ad[:, :3, :3] = R
    Ad[:, 3:, 3:] = R
    # t^ R, row by row: (t x R[:, j]) for each column j
    R0, R1, R2 = R[:, 0], R[:, 1], R[:, 2]                                 # rows (B, 3)
    Ad[:, 0, 3:] = t1[:, None] * R2 - t2[:, None] * R1
    Ad[:, 1, 3:] = t2[:, None] * R0 - t0[:, None] * R2
    Ad[:, 2, 3:] = t0[:, None] * R1 - t1[:, None] * R0
    return T, Ad


def _to_entries(A):
    """(..., n, k) -> (n, k, prod(...)) contiguous: each matrix entry one vector over the batch."""
    n, k = A.shape[-2:]
    return np.ascontiguousarray(np.moveaxis(A.reshape(-1, n, k), 0, -1))


def _from_entries(X, batch_shape):
    return np.moveaxis(X, -1, 0).reshape(tuple(batch_shape) + X.shape[:2])


def _cholesky_entries(At):
    """Lower Cholesky factor of SPD matrices given as entries At (n, n, batch) (:func:`_to_entries`).

    Unrolled over the n(n+1)/2 entries, each a vector operation over the whole batch: for the
    filter's many small matrices (n <= 8, batch ~10^3) this is several times faster than
    np.linalg's per-matrix LAPACK calls. Returns (L, inv_diag) with L[i][j] (batch,) for j <= i.
    Not positive definite -> NaN (the caller checks)."""
    n = At.shape[0]
    L = [[None] * n for _ in range(n)]
    inv_d = [None] * n
    with np.errstate(invalid="ignore", divide="ignore"):
        for j in range(n):
            s = At[j, j]
            for k in range(j):
                s = s - L[j][k] * L[j][k]
            d = np.sqrt(np.where(s > 0.0, s, np.nan))
            L[j][j] = d
            inv_d[j] = 1.0 / d
            for i in range(j + 1, n):
                s = At[i, j]
                for k in range(j):
                    s = s - L[i][k] * L[j][k]
                L[i][j] = s * inv_d[j]
    return L, inv_d


def _forward_entries(L, inv_d, Bt):
    """X = L^-1 B for B given as entries (n, k, batch); returns (n, k, batch)."""
    n = len(L)
    X = np.empty_like(Bt)
    for i in range(n):
        r = Bt[i]
        for j in range(i):
            r = r - L[i][j] * X[j]
        X[i] = r * inv_d[i]
    return X


def _whiten(A, Bm):
    """(L^-1 B, ok) with A = L L^T SPD (..., n, n), B (..., n, k); ok (...) false where A is not
    positive definite. The Cholesky-based solve of the update (see :func:`_cholesky_entries`)."""
    shape = A.shape[:-2]
    L, inv_d = _cholesky_entries(_to_entries(A))
    X = _forward_entries(L, inv_d, _to_entries(np.broadcast_to(Bm, shape + Bm.shape[-2:])))
    ok = np.isfinite(inv_d[-1]).reshape(shape) if shape else np.isfinite(inv_d[-1][0])
    return _from_entries(X, shape), ok


def _cholesky(A):
    """Lower Cholesky factor (..., n, n) of SPD A (LAPACK) and ok: False if any A of the
    batch is not positive definite (then the factor is not usable)."""
    try:
        return np.linalg.cholesky(A), True
    except np.linalg.LinAlgError:
        return None, False


# =============================================================================== public model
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
    y, _, G = _project_and_jacobian(T_vi[..., None, :3, :3], T_vi[..., None, :3, 3], p_map,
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
    R = _sym(R)
    R = R + (float(sigma_px) ** 2) * np.eye(Eprime.shape[-2])
    return R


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
        cov[m] = _sym((dc * wz[:, None]).T @ dc)
    return (mean[0], cov[0]) if single else (mean, cov)


def corner_displacement_nodes(T_it, Sigma_tau, size, points: int = 4):
    """The quadrature of :func:`corner_displacement_moments` for one tag: the corner
    displacements d (n, 4, 3) = exp(eps^) p_k - p_k at the Gauss-Hermite nodes eps = L z
    (``points`` per axis over the r = rank(Sigma_tau) directions, n = points^r) and their
    weights (n,) (sum 1); None when Sigma_tau = 0."""
    lam, V = np.linalg.eigh(_sym(np.asarray(Sigma_tau, dtype=float)))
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


# =============================================================================== filter
@dataclass
class FilterConfig:
    """Filter options. ``mode``: "tie" (TIE-EKF) or "ekf" (Sigma_tau = 0); ``sigma_px``: pixel
    noise std of a corner (ideal pixels); ``gate_prob``: chi-square probability of the
    per-tag innovation gate (8 dof); ``min_depth``: a tag with a corner closer than this (m)
    in front of the camera, or behind it, is not used. "schmidt" / "augmented": the consider /
    fully augmented filters of docs/schmidt.md; ``max_tags``: how many tag errors their state
    holds at most (least recently seen tags are marginalised out first). ``nis``: compute the
    per-tag NIS of :class:`UpdateResult` also when not gating (False: NaN there, a faster update
    for batch runs that do not look at it, such as the Monte Carlo; with gating it is computed).
    ``Sigma_mount`` (6, 6), "schmidt" only: prior covariance of the camera-mount error e_m,
    ``T_cv_true = exp(e_m^) T_cv`` (left perturbation in the camera frame, [rho; phi]), carried
    as one more consider state (docs/schmidt.md). None (default): no mount state, the filter
    assumes a perfect mount (as before); zeros: the state is there with zero covariance,
    which gives the same numbers. ``consider``, "schmidt" only: what each tag's consider state
    is. "corners" (default): the world displacements of its four corners (12 per tag), with
    the mean and covariance of the exact exp(eps^) p - p (:func:`corner_displacement_moments`);
    "pose": eps_tau itself (6 per tag), the first-order model of eq. [18b]. At 5 deg the
    second-order pull of the corners toward the centre of rotation (0.4 % of the tag's size
    for a turn about its centre) is a bias the first-order filter has no variance for and
    grows over-confident about (docs/schmidt.md, "Why corners")."""

    mode: str = "tie"
    sigma_px: float = 1.0
    gate_prob: float = 0.999
    gating: bool = True
    min_depth: float = 0.05
    max_tags: int = 8
    nis: bool = True
    Sigma_mount: np.ndarray | None = None
    consider: str = "corners"

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"FilterConfig.mode: unknown mode {self.mode!r}; expected one of {', '.join(MODES)}")
        if isinstance(self.max_tags, bool) or not isinstance(self.max_tags, (int, np.integer)) or self.max_tags < 1:
            raise ValueError(f"FilterConfig.max_tags: must be an integer >= 1, got {self.max_tags!r}")
        if not (np.isfinite(self.sigma_px) and self.sigma_px > 0):
            raise ValueError(f"FilterConfig.sigma_px: must be > 0, got {self.sigma_px}")
        if not 0.0 < self.gate_prob < 1.0:
            raise ValueError(f"FilterConfig.gate_prob: must be in (0, 1), got {self.gate_prob}")
        if not self.min_depth >= 0:
            raise ValueError(f"FilterConfig.min_depth: must be >= 0, got {self.min_depth}")
        if self.consider not in CONSIDER:
            raise ValueError(f"FilterConfig.consider: unknown {self.consider!r}; expected one of {', '.join(CONSIDER)}")
        if self.Sigma_mount is not None:
            if self.mode != "schmidt":
                raise ValueError(f"FilterConfig.Sigma_mount: the mount consider state is for mode 'schmidt' only, "
                                 f"got mode {self.mode!r}")
            S = np.array(self.Sigma_mount, dtype=float)
            if S.shape != (6, 6) or not np.all(np.isfinite(S)):
                raise ValueError(f"FilterConfig.Sigma_mount: must be a finite (6, 6) covariance, got shape {S.shape}")
            if np.abs(S - S.T).max() > 1e-12 * max(np.abs(S).max(), 1e-300):
                raise ValueError("FilterConfig.Sigma_mount: not symmetric")
            if np.linalg.eigvalsh(S).min() < -1e-12 * max(np.abs(S).max(), 1e-300):
                raise ValueError("FilterConfig.Sigma_mount: not positive semi-definite")
            S.setflags(write=False)
            self.Sigma_mount = S

    @property
    def gate(self) -> float:
        return chi2_ppf_even(self.gate_prob, 8)


@dataclass
class UpdateResult:
    """What one update did, per filter b and tag j: ``used`` (fed to the filter), ``gated``
    (dropped by the chi-square gate), ``behind`` (a corner behind/too close to the camera at
    the prior, dropped), ``nis`` (normalized innovation squared of the tag, NaN if not
    evaluated); ``n_unknown``: detections of ids not in the map (ignored);
    ``n_duplicate``: ids detected twice in one frame (both ignored); ``initialized``: this
    call initialized the filter from PnP."""

    used: np.ndarray
    gated: np.ndarray
    nis: np.ndarray
    behind: np.ndarray = None
    n_unknown: int = 0
    n_duplicate: int = 0
    initialized: bool = False
    ids: list = field(default_factory=list)


class TagEKF:
    """B independent TIE-EKFs over the same camera, mount and tag map (eqs. [8]-[20])."""

    def __init__(self, camera: Camera, tagmap: TagMap, T_cv, config: FilterConfig | None = None,
                 batch: int = 1):
        if int(batch) < 1:
            raise ValueError(f"TagEKF: batch must be >= 1, got {batch}")
        self.camera = camera
        self.tagmap = tagmap
        self.T_cv = lie.check_transform(T_cv, "T_cv").copy()
        self.config = config if config is not None else FilterConfig()
        self.batch = int(batch)
        self._gate = self.config.gate
        self.joint = self.config.mode in JOINT_MODES
        if self.joint:
            # Fixed-size joint state [dxi; s_1 .. s_N] per filter (s_j: tag j's slot); empty
            # slots hold zero rows/columns, so every filter of the batch runs the same array code.
            self.n_slots = max(1, min(int(self.config.max_tags), len(tagmap)))
            # A slot holds eps_tau (6) or, in "schmidt" with consider="corners", the world
            # displacements of the tag's four corners (12).
            self.corners = self.config.mode == "schmidt" and self.config.consider == "corners"
            self.slot_dim = 12 if self.corners else 6
            # Optional mount error e_m after the tag slots: [dxi; eps_1 .. eps_N; e_m].
            self.has_mount = self.config.Sigma_mount is not None
            self.mount_index = 6 + self.slot_dim * self.n_slots
            # d y / d e_m = G Ad(T_cv)^-1, since exp(e_m^) T_cv = T_cv exp((Ad(T_cv)^-1 e_m)^)
            self._Ad_vc = lie.adjoint(lie.se3_inverse(self.T_cv))                     # see mount_jacobian
            D = self.mount_index + (6 if self.has_mount else 0)
            self.P_joint = np.zeros((self.batch, D, D))
            self.slot_ids = np.full((self.batch, self.n_slots), -1, dtype=np.int64)
            self.slot_seen = np.zeros((self.batch, self.n_slots), dtype=np.int64)
            # Tag mean poses exp(eps_hat^) T_bar_it per slot (stay T_bar_it in "schmidt").
            self.T_it_hat = np.broadcast_to(np.eye(4), (self.batch, self.n_slots, 4, 4)).copy()
            self.n_marginalised = 0
            self._step = 0
        self.T_vi = np.broadcast_to(np.eye(4), (self.batch, 4, 4)).copy()
        self.P = np.broadcast_to(np.eye(6), (self.batch, 6, 6)).copy()
        self.initialized = False
        # counters of survived faults, for status reporting
        self.n_resets = 0
        self.n_updates = 0
        self.n_gated = 0
        self.n_unknown = 0
        self.n_behind = 0
        self._cache: dict[tuple, tuple] = {}
        self._moments: dict[int, tuple] = {}

    # ------------------------------------------------------------------ state
    @property
    def P(self) -> np.ndarray:
        """Pose covariance (B, 6, 6) of dxi; in the joint modes a view of P_joint's pose block."""
        return self.P_joint[:, :6, :6] if self.joint else self._P

    @P.setter
    def P(self, value) -> None:
        if self.joint:
            self.P_joint[:, :6, :6] = value
        else:
            self._P = value

    def initialize(self, T_vi, P) -> None:
        """Set the state: T_vi (B, 4, 4) or (4, 4), P (B, 6, 6) or (6, 6). In the joint modes
        the tag errors leave the state (they re-enter at their prior when next seen); the mount
        error (``Sigma_mount``) is reset to its prior, uncorrelated with the pose."""
        T = lie.check_transform(T_vi, "T_vi")
        Pm = np.asarray(P, dtype=float)
        if Pm.shape[-2:] != (6, 6) or Pm.ndim not in (2, 3) or not np.all(np.isfinite(Pm)):
            raise ValueError(f"initialize: P must be finite (6, 6) or (B, 6, 6), got shape {Pm.shape}")
        if T.ndim not in (2, 3) or (T.ndim == 3 and T.shape[0] != self.batch) or (
                Pm.ndim == 3 and Pm.shape[0] != self.batch):
            raise ValueError(f"initialize: expected leading batch {self.batch}, got T_vi {T.shape}, P {Pm.shape}")
        if np.abs(Pm - np.swapaxes(Pm, -1, -2)).max() > 1e-9 * max(np.abs(Pm).max(), 1e-300):
            raise ValueError("initialize: P is not symmetric")
        self.T_vi = np.broadcast_to(T, (self.batch, 4, 4)).copy()
        if self.joint:
            self.P_joint[:] = 0.0
            self.slot_ids[:] = -1
            self.slot_seen[:] = 0
            self.T_it_hat[:] = np.eye(4)
            if self.has_mount:
                m = self.mount_index
                self.P_joint[:, m:, m:] = self.config.Sigma_mount      # P_mm = prior, P_pm = 0
        self.P = np.broadcast_to(_sym(Pm), (self.batch, 6, 6)).copy()
        self.initialized = True
        self.n_resets += 1

    # ------------------------------------------------------------------ predict
    def predict(self, dt: float, v, w, Sigma_w) -> None:
        """Motion model, eqs. [8]-[9] and [20a]: T <- Xi T, P <- F P F^T + Q.

        ``v``, ``w``: body-frame (FRD) linear velocity (m/s) and angular rate (rad/s), (3,)
        or (B, 3), constant over ``dt``; Xi = exp(-dt [v; w]^), F = Ad(Xi) and
        Q = dt^2 Sigma_w with ``Sigma_w`` (6, 6) or (B, 6, 6) the twist noise covariance
        in [v; w] order (first order in dt; docs/conventions.md).
        """
        dt = float(dt)
        if not (dt >= 0.0 and math.isfinite(dt)):
            raise ValueError(f"predict: dt must be finite and >= 0, got {dt}")
        v = np.asarray(v, dtype=float)
        w = np.asarray(w, dtype=float)
        B = self.batch
        if v.shape not in ((3,), (B, 3)) or w.shape not in ((3,), (B, 3)):
            raise ValueError(f"predict: v and w must be (3,) or ({B}, 3), got {v.shape} and {w.shape}")
        xi = np.empty((B, 6))
        xi[:, :3] = v
        xi[:, 3:] = w
        xi *= -dt
        if not np.isfinite(xi).all():
            raise ValueError("predict: v or w is not finite")
        Sw = np.asarray(Sigma_w, dtype=float)
        if Sw.shape not in ((6, 6), (B, 6, 6)):
            raise ValueError(f"predict: Sigma_w must be (6, 6) or ({B}, 6, 6), got {Sw.shape}")
        Xi, F = se3_exp_adjoint(xi)
        self.T_vi = Xi @ self.T_vi
        if self.joint:
            # Tag (and mount) errors are constant: P_pp <- F P_pp F^T + Q, P_pe <- F P_pe
            # (P_pm <- F P_pm), P_ee (P_em, P_mm) unchanged.
            Pj = self.P_joint
            Pj[:, :6, :] = F @ Pj[:, :6, :]
            Pj[:, :, :6] = Pj[:, :, :6] @ np.swapaxes(F, -1, -2)
            Pj[:, :6, :6] = _sym(Pj[:, :6, :6] + (dt * dt) * Sw)
            return
        self.P = _sym(F @ self.P @ np.swapaxes(F, -1, -2) + (dt * dt) * Sw)

    # ------------------------------------------------------------------ update
    def _check_known(self, ids) -> None:
        missing = [i for i in ids if i not in self.tagmap]
        if missing:
            raise ValueError(f"update: tag id {missing[0]} is not in the tag map {self.tagmap.name!r}")

    def _tag_arrays(self, ids: tuple):
        """Map-frame corners (M, 4, 3) and Sigma_tau (M, 6, 6) of ``ids``, cached."""
        hit = self._cache.get(ids)
        if hit is None:
            self._check_known(ids)
            T_it, Sigma, sizes = self.tagmap.arrays(ids)
            P = tag_corners(1.0)[None] * sizes[:, None, None]
            p_map = np.einsum("mij,mnj->mni", T_it[:, :3, :3], P) + T_it[:, None, :3, 3]
            # Sigma_tau = L L^T (eigen-factor: PSD, possibly singular as in eq. [15])
            lam, V = np.linalg.eigh(Sigma)
            L_tau = V * np.sqrt(np.clip(lam, 0.0, None))[:, None, :]
            # The fast update only needs the r columns of L with non-zero eigenvalues (eigh sorts
            # them ascending): r = 3 at the paper's single/all levels, 6 in the extreme case.
            tol = 1e-12 * max(float(lam.max()), 1e-300)
            r = int((lam > tol).sum(-1).max()) if lam.size else 0
            L_r = np.ascontiguousarray(L_tau[..., 6 - r:])
            hit = (p_map, L_tau, bool(np.any(Sigma != 0)), p_map.reshape(-1, 3), L_r)
            if len(self._cache) > 256:
                self._cache.clear()
            self._cache[ids] = hit
        return hit

    def update(self, ids, corners, mask=None) -> UpdateResult:
        """Correction with all visible tags at once, eqs. [10]-[20].

        ``ids``: M tag ids (each must be in the map, else ValueError naming it; no repeats);
        ``corners``: (B, M, 4, 2) or (M, 4, 2) ideal pixels in convention order;
        ``mask``: (B, M) or (M,) visibility (default all visible). Entries not visible may
        hold anything (NaN included). A tag is used when visible, in front of the camera
        and, with gating, its NIS passes the 8-dof chi-square gate; the update equals that
        of each filter run alone with only its used tags. Joseph-form covariance.
        """
        ids = tuple(int(i) for i in ids)
        B, M = self.batch, len(ids)
        if len(set(ids)) != M:
            dup = next(i for i in ids if ids.count(i) > 1)
            raise ValueError(f"update: tag id {dup} appears twice in one update")
        y_meas = np.asarray(corners, dtype=float)
        if y_meas.shape == (M, 4, 2):
            y_meas = np.broadcast_to(y_meas, (B, M, 4, 2))
        elif y_meas.shape != (B, M, 4, 2):
            raise ValueError(f"update: corners must be ({M}, 4, 2) or ({B}, {M}, 4, 2) for {M} tag ids, got {y_meas.shape}")
        if mask is None:
            vis = np.ones((B, M), dtype=bool)
        else:
            vis = np.asarray(mask)
            if vis.shape == (M,):
                vis = np.broadcast_to(vis, (B, M))
            if vis.shape != (B, M):
                raise ValueError(f"update: mask must be ({M},) or ({B}, {M}), got {vis.shape}")
            vis = vis.astype(bool)
        nan = np.full((B, M), np.nan)
        empty = np.zeros((B, M), dtype=bool)
        if M == 0:
            return UpdateResult(empty, empty, nan, empty, ids=list(ids))
        finite = np.isfinite(y_meas).all(axis=(-1, -2))
        bad = vis & ~finite
        if bad.any():
            b, j = np.argwhere(bad)[0]
            raise ValueError(f"update: corners of tag id {ids[j]} (filter {b}) are not finite")
        if self.joint:
            return self._update_joint(ids, y_meas, vis)
        fast = self._update_fast(ids, y_meas, vis)
        if fast is not None:
            return fast
        return self._update_reference(ids, y_meas, vis)

    def _update_fast(self, ids: tuple, y_meas, vis):
        """The update of :meth:`update` (eqs. [10]-[20], TIE-EKF / EKF) in square-root
        information form, all per-tag algebra on 6x6 (or r x r) SPD matrices solved by the
        batched Cholesky of :func:`_cholesky_entries`:

        - R_j^-1 by Woodbury with Sigma_tau = L L^T (rank r) and U = G Ad(T_vi) L:
          W = s2 1_r + U^T U = L_w L_w^T, Y = L_w^-1 [U^T G | U^T nu]; then
          Lambda_j = G^T R_j^-1 G = (G^T G - Y_G^T Y_G) / s2, beta_j = G^T R_j^-1 nu likewise,
          nu^T R_j^-1 nu = (nu^T nu - |Y_nu|^2) / s2 (eq. [19]);
        - NIS_j = nu^T (G P G^T + R_j)^-1 nu = nu^T R_j^-1 nu - |L_n^-1 L_p^T beta_j|^2 with
          P = L_p L_p^T and 1 + L_p^T Lambda_j L_p = L_n L_n^T (Woodbury again);
        - with Lambda, beta summed over the used tags and 1 + L_p^T Lambda L_p = L_N L_N^T,
          X = L_N^-1 L_p^T: P+ = X^T X = (P^-1 + Lambda)^-1, which is what the Joseph form
          (1 - K G) P (1 - K G)^T + K R K^T of eq. [20c] equals with the optimal gain, and
          dxi = K nu = P+ beta (eq. [20b]).

        Returns None (the caller falls back to :meth:`_update_reference`) when P is not
        positive definite, so a singular P behaves exactly as before, and for batches smaller
        than ``_FAST_MIN_BATCH`` (the live service's B = 1), where the entry-wise Cholesky's
        per-operation overhead costs more than np.linalg's per-matrix calls."""
        B, M = self.batch, len(ids)
        if B < _FAST_MIN_BATCH:
            return None
        p_map, L_tau, has_sigma, p_flat, L_r = self._tag_arrays(ids)
        cfg = self.config
        Lp, ok = _cholesky(self.P)
        if not ok:
            return None
        T = self.T_vi
        y_pred, Zc, G = _project_flat(T[:, :3, :3], T[:, :3, 3], p_flat, self.T_cv[:3, :3], self.T_cv[:3, 3],
                                      self.camera.K)
        front = (Zc.reshape(B, M, 4) > cfg.min_depth).all(axis=-1)        # (B, M)
        behind = vis & ~front
        cand = vis & front
        G = G.reshape(B, M, 8, 6) * cand[..., None, None]
        nu = np.where(cand[..., None], (y_meas - y_pred.reshape(B, M, 4, 2)).reshape(B, M, 8), 0.0)
        s2 = cfg.sigma_px ** 2
        Gt = np.ascontiguousarray(np.swapaxes(G, -1, -2))                 # contiguous: a faster matmul
        H = Gt @ G                                                          # G^T G (B, M, 6, 6)
        b = (Gt @ nu[..., None])[..., 0]                                    # G^T nu (B, M, 6)
        nn = np.einsum("bmi,bmi->bm", nu, nu)
        r = L_r.shape[-1]
        if cfg.mode == "tie" and has_sigma and r > 0:
            U = lie.adjoint(T, validate=False)[:, None] @ L_r[None]          # Ad L (B, M, 6, r)
            Ut = np.swapaxes(U, -1, -2)
            UH = Ut @ H                                                     # (G U)^T G
            W = s2 * np.eye(r) + UH @ U
            rhs = np.concatenate([UH, (Ut @ b[..., None])], axis=-1)        # (B, M, r, 7)
            Y, _ = _whiten(W, rhs)
            YG, Yn = Y[..., :6], Y[..., 6]
            Lam = (H - np.swapaxes(YG, -1, -2) @ YG) / s2
            beta = (b - np.einsum("bmri,bmr->bmi", YG, Yn)) / s2
            nRn = (nn - np.einsum("bmr,bmr->bm", Yn, Yn)) / s2
        else:
            Lam, beta, nRn = H / s2, b / s2, nn / s2
        LpT = np.swapaxes(Lp, -1, -2)
        if cfg.gating or cfg.nis:
            Nj = _EYE6 + LpT[:, None] @ Lam @ Lp[:, None]
            z, _ = _whiten(Nj, (LpT[:, None] @ beta[..., None]))
            nis_all = nRn - np.einsum("bmi,bmi->bm", z[..., 0], z[..., 0])
            nis = np.where(cand, nis_all, np.nan)
        else:
            nis = np.full((B, M), np.nan)
        gated = cand & (nis_all > self._gate) if cfg.gating else np.zeros((B, M), dtype=bool)
        used = cand & ~gated
        # Tags not used contribute exact zeros: the update equals that without them.
        Lam = np.where(used[..., None, None], Lam, 0.0).sum(1)
        beta = np.where(used[..., None], beta, 0.0).sum(1)
        X, _ = _whiten(_EYE6 + LpT @ Lam @ Lp, LpT)                         # L_N^-1 L_p^T
        Xt = np.swapaxes(X, -1, -2)
        self.P = Xt @ X
        dxi = (Xt @ (X @ beta[..., None]))[..., 0]
        self.T_vi = se3_exp_adjoint(dxi, with_adjoint=False)[0] @ T
        self.n_updates += 1
        self.n_gated += int(np.count_nonzero(gated))
        self.n_behind += int(np.count_nonzero(behind))
        return UpdateResult(used, gated, nis, behind, ids=list(ids))

    def _update_reference(self, ids: tuple, y_meas, vis) -> UpdateResult:
        """The update of :meth:`update` with np.linalg solves (any PSD P, including singular);
        the reference the fast path is tested against."""
        B, M = self.batch, len(ids)
        empty = np.zeros((B, M), dtype=bool)
        p_map, L_tau, has_sigma = self._tag_arrays(ids)[:3]
        cfg = self.config

        # Predicted corners and Jacobians at the prior (eqs. [12]-[14]).
        T = self.T_vi
        y_pred, Zc, G = _project_and_jacobian(T[:, None, None, :3, :3], T[:, None, None, :3, 3],
                                              p_map[None], self.T_cv[:3, :3], self.T_cv[:3, 3],
                                              self.camera.K)
        front = (Zc > cfg.min_depth).all(axis=-1)                       # (B, M)
        behind = vis & ~front
        cand = vis & front
        G = G.reshape(B, M, 8, 6) * cand[..., None, None]
        nu = np.where(cand[..., None, None], y_meas - y_pred, 0.0).reshape(B, M, 8)

        # Everything below works on 6x6 per-tag quantities: with R_j = s2 1 + (E'L)(E'L)^T,
        # E' = G Ad(T_vi) and Sigma_tau = L L^T, Woodbury turns the 8x8 inverses into 6x6 ones.
        s2 = cfg.sigma_px ** 2
        Gt = np.swapaxes(G, -1, -2)
        H = Gt @ G                                                       # G_j^T G_j (B, M, 6, 6)
        b = (Gt @ nu[..., None])[..., 0]                                 # G_j^T nu_j (B, M, 6)
        nn = (nu * nu).sum(-1)
        tie = cfg.mode == "tie" and has_sigma
        if tie:
            Ad = lie.adjoint(T, validate=False)
            Mj = Ad[:, None] @ L_tau[None]                               # Ad L (B, M, 6, 6)
            Sigma_v = Mj @ np.swapaxes(Mj, -1, -2)                       # Ad Sigma_tau Ad^T
            C = self.P[:, None] + Sigma_v
        else:
            C = np.broadcast_to(self.P[:, None], (B, M, 6, 6))
        # NIS_j = nu^T (G C G^T + s2 1)^-1 nu = (nu^T nu - b^T C (s2 1 + H C)^-1 b) / s2
        Snis = s2 * _EYE6 + H @ C
        if tie:
            # Per-tag information Lambda_j = G^T R_j^-1 G, beta_j = G^T R_j^-1 nu (eq. [19])
            # needs W^-1, W = s2 1 + M^T H M; one solve call serves both systems.
            MjT = np.swapaxes(Mj, -1, -2)
            HM = H @ Mj
            W = s2 * _EYE6 + MjT @ HM
            rhs = np.concatenate([np.swapaxes(HM, -1, -2), (MjT @ b[..., None])], axis=-1)
            rhs_nis = np.zeros_like(rhs)
            rhs_nis[..., 6] = b
            sol = np.linalg.solve(np.stack([Snis, W]), np.stack([rhs_nis, rhs]))
            X, Y = sol[0, ..., 6], sol[1]
        else:
            X = np.linalg.solve(Snis, b[..., None])[..., 0]
        nis_all = (nn - np.einsum("bmi,bmij,bmj->bm", b, C, X)) / s2
        nis = np.where(cand, nis_all, np.nan)
        gated = cand & (nis_all > self._gate) if cfg.gating else empty
        used = cand & ~gated

        if tie:
            Lam = (H - HM @ Y[..., :6]) / s2
            beta = (b - (HM @ Y[..., 6:])[..., 0]) / s2
        else:
            Lam = H / s2
            beta = b / s2
        # Tags not used contribute exact zeros: the update equals that without them.
        Lam = np.where(used[..., None, None], Lam, 0.0).sum(1)
        beta = np.where(used[..., None], beta, 0.0).sum(1)
        # Eqs. [20b]-[20c] with the stacked G, R: K G = P (1 + Lam P)^-1 Lam... Written with
        # A = 1 - K G = (1 + P Lam)^-1, K nu = A P beta and the Joseph form
        # (1 - K G) P (1 - K G)^T + K R K^T = A (P + P Lam P) A^T, all 6x6.
        P = self.P
        PL = P @ Lam
        A = np.linalg.inv(_EYE6 + PL)
        dxi = (A @ (P @ beta[..., None]))[..., 0]
        self.P = _sym(A @ (P + PL @ P) @ np.swapaxes(A, -1, -2))
        self.T_vi = se3_exp_adjoint(dxi, with_adjoint=False)[0] @ T
        self.n_updates += 1
        self.n_gated += int(gated.sum())
        self.n_behind += int(behind.sum())
        return UpdateResult(used, gated, nis, behind, ids=list(ids))

    # ------------------------------------------------------------------ joint (schmidt / augmented)
    def _joint_tag_arrays(self, ids: tuple):
        """T_bar_it (M, 4, 4), the slot prior (M, d, d) (Sigma_tau, or the corner displacements'
        covariance with consider="corners"), corners in the tag frame (M, 4, 3) and the mean
        map-frame corners (M, 4, 3) the "schmidt" prediction uses (T_bar_it's, plus the mean
        displacement with consider="corners"), cached."""
        key = ("joint",) + ids
        hit = self._cache.get(key)
        if hit is None:
            self._check_known(ids)
            T_bar, Sigma, sizes = self.tagmap.arrays(ids)
            P_tag = tag_corners(1.0)[None] * sizes[:, None, None]
            p_mean = np.einsum("mij,mnj->mni", T_bar[:, :3, :3], P_tag) + T_bar[:, None, :3, 3]
            if self.corners:
                mu, Sigma = (np.stack(x) for x in zip(*(self._corner_moments(i) for i in ids)))
                p_mean = p_mean + mu
            hit = (T_bar, Sigma, P_tag, p_mean)
            if len(self._cache) > 256:
                self._cache.clear()
            self._cache[key] = hit
        return hit

    def _corner_moments(self, tag_id: int):
        """Mean (4, 3) and covariance (12, 12) of tag ``tag_id``'s corner displacements, cached
        per tag (:func:`corner_displacement_moments`)."""
        hit = self._moments.get(tag_id)
        if hit is None:
            t = self.tagmap[tag_id]
            hit = self._moments[tag_id] = corner_displacement_moments(t.T_it, t.Sigma, t.size)
        return hit

    def _find_slots(self, ids) -> np.ndarray:
        """Slot (B, M) of each tag in each filter's state, -1 if not in it."""
        slot = np.full((self.batch, len(ids)), -1, dtype=np.int64)
        for j, tid in enumerate(ids):
            match = self.slot_ids == tid
            slot[:, j] = np.where(match.any(1), match.argmax(1), -1)
        return slot

    def _enter_tags(self, ids, slot, want, T_bar, Sigma) -> np.ndarray:
        """Give a slot to each wanted tag not yet in the state: an empty one, else that of the
        least recently seen tag not in this frame (marginalised out: its rows and columns are
        dropped). The new tag enters at its prior: P_ee = Sigma_tau, P_pe = 0, mean T_bar.
        Returns ``want`` restricted to tags that have a slot."""
        prot = np.zeros(self.slot_ids.shape, dtype=bool)
        for j, tid in enumerate(ids):
            prot |= (self.slot_ids == tid) & want[:, j:j + 1]
        rows = np.arange(self.batch)
        for j in range(len(ids)):
            need = want[:, j] & (slot[:, j] < 0)
            if not need.any():
                continue
            score = np.where(self.slot_ids < 0, -1.0, self.slot_seen.astype(float))
            score[prot] = np.inf
            s = score.argmin(1)
            ok = need & np.isfinite(score[rows, s])
            want[need & ~ok, j] = False              # more tags in view than slots: not used
            b, s = rows[ok], s[ok]
            if b.size == 0:
                continue
            self.n_marginalised += int((self.slot_ids[b, s] >= 0).sum())
            idx = 6 + self.slot_dim * s[:, None] + np.arange(self.slot_dim)      # (n, d) state indices
            self.P_joint[b[:, None], idx, :] = 0.0
            self.P_joint[b[:, None], :, idx] = 0.0
            self.P_joint[b[:, None, None], idx[:, :, None], idx[:, None, :]] = Sigma[j]
            self.slot_ids[b, s] = ids[j]
            self.T_it_hat[b, s] = T_bar[j]
            slot[b, j] = s
            prot[b, s] = True
        return want

    def _update_joint(self, ids: tuple, y_meas, vis) -> UpdateResult:
        """Consider (Schmidt) or fully augmented update on the joint error [dxi; eps_tau].

        For tag j: H_j = [G_j, E'_j] on (pose, slot of j) (eqs. [13], [18b]);
        S = H P H^T + sigma_px^2 1, K = P H^T S^-1 with, in "schmidt", the tag rows of K set
        to zero (the Schmidt-Kalman gain: the map's prior is never "corrected" by one flight);
        Joseph form P <- (1 - K H) P (1 - K H)^T + K R K^T with that gain, so P_ee stays at
        the prior and P_pe is updated. Per-tag NIS nu_j^T (H_j P H_j^T + R_j)^-1 nu_j for the
        8-dof gate, as in the TIE-EKF but with the pose-tag correlation.
        With ``Sigma_mount``, H_j = [G_j, E'_j, M_j] on (pose, slot of j, mount), M_j =
        d y / d e_m = S D^T (T_cv T_vi p)^odot = G_j Ad(T_cv)^-1 (eq. [13] with the camera-frame
        point); the mount rows of K are zero as well (a consider state like the tags).
        """
        B, M, N = self.batch, len(ids), self.n_slots
        cfg = self.config
        T_bar, Sigma, P_tag, p_mean = self._joint_tag_arrays(ids)
        slot = self._find_slots(ids)
        rows = np.arange(B)[:, None]
        # Tag mean poses: the state's where the tag is in it, the map's otherwise.
        T = self.T_vi
        if cfg.mode == "schmidt":
            # the tag means stay at the prior: one set of map points for the whole batch
            p_flat = p_mean.reshape(-1, 3)
            y_pred, Zc, G = _project_flat(T[:, :3, :3], T[:, :3, 3], p_flat, self.T_cv[:3, :3], self.T_cv[:3, 3],
                                          self.camera.K)
            y_pred, Zc, G = y_pred.reshape(B, M, 4, 2), Zc.reshape(B, M, 4), G.reshape(B, M, 4, 2, 6)
        else:
            T_hat = np.where((slot >= 0)[..., None, None], self.T_it_hat[rows, np.maximum(slot, 0)], T_bar[None])
            p_map = np.einsum("bmij,mnj->bmni", T_hat[..., :3, :3], P_tag) + T_hat[..., None, :3, 3]
            y_pred, Zc, G = _project_and_jacobian(T[:, None, None, :3, :3], T[:, None, None, :3, 3], p_map,
                                                  self.T_cv[:3, :3], self.T_cv[:3, 3], self.camera.K)
        front = (Zc > cfg.min_depth).all(axis=-1)
        behind = vis & ~front
        cand = self._enter_tags(ids, slot, vis & front, T_bar, Sigma)
        G = G.reshape(B, M, 8, 6) * cand[..., None, None]
        nu = np.where(cand[..., None, None], y_meas - y_pred, 0.0).reshape(B, M, 8)
        if self.corners:
            # d y / d d (B, M, 8, 12): corner k's 2x3 block d y_k / d p_k = G_k[:, :3] R_vi
            # (G's first three columns are d y / d q of the vehicle-frame point q = T_vi p).
            Ac = G.reshape(B, M, 4, 2, 6)[..., :3] @ T[:, None, None, :3, :3]
            Ep = np.zeros((B, M, 4, 2, 4, 3))
            for k in range(4):
                Ep[:, :, k, :, k] = Ac[:, :, k]
            Ep = Ep.reshape(B, M, 8, 12)
        else:
            Ep = G @ lie.adjoint(T, validate=False)[:, None]              # E' = G Ad(T_vi)
        Em = G @ self._Ad_vc if self.has_mount else None                  # d y / d e_m (B, M, 8, 6)
        ds = self.slot_dim
        D = self.P_joint.shape[-1]
        H = np.zeros((B, M, 8, D))
        H[..., :6] = G
        b_i, j_i = np.nonzero(cand)
        cols = 6 + ds * slot[b_i, j_i, None] + np.arange(ds)              # (n, ds)
        H[b_i[:, None, None], j_i[:, None, None], np.arange(8)[None, :, None], cols[:, None, :]] = Ep[b_i, j_i]
        if self.has_mount:
            H[..., self.mount_index:] = Em
        Pj = self.P_joint
        s2 = cfg.sigma_px ** 2
        eye8 = np.eye(8)
        empty = np.zeros((B, M), dtype=bool)
        if cfg.gating or cfg.nis or cfg.mode != "schmidt" or B < _FAST_MIN_BATCH:
            PHt = Pj[:, None] @ np.swapaxes(H, -1, -2)                   # (B, M, D, 8)
            S_j = H @ PHt + s2 * eye8
            if B >= _FAST_MIN_BATCH:
                w, _ = _whiten(S_j, nu[..., None])                       # NIS = |L_S^-1 nu|^2
                nis_all = np.einsum("bmi,bmi->bm", w[..., 0], w[..., 0])
            else:
                nis_all = np.einsum("bmi,bmi->bm", nu, np.linalg.solve(S_j, nu[..., None])[..., 0])
            nis = np.where(cand, nis_all, np.nan)
        else:
            nis = np.full((B, M), np.nan)
        gated = cand & (nis_all > self._gate) if cfg.gating else empty
        used = cand & ~gated
        self.slot_seen[np.nonzero(cand)[0], slot[cand]] = self._step + 1
        self._step += 1
        if cfg.mode == "schmidt" and B >= _FAST_MIN_BATCH:
            self._schmidt_sequential(G, Ep, Em, nu, slot, used, s2)
            self.n_updates += 1
            self.n_gated += int(gated.sum())
            self.n_behind += int(behind.sum())
            return UpdateResult(used, gated, nis, behind, ids=list(ids))

        # Stacked update over the used tags; unused tags have zero rows and zero innovation,
        # so they contribute nothing (each filter updates as if run alone).
        Hs = (H * used[..., None, None]).reshape(B, 8 * M, -1)
        nus = (nu * used[..., None]).reshape(B, 8 * M)
        PHs = Pj @ np.swapaxes(Hs, -1, -2)                                # (B, D, 8M)
        S = Hs @ PHs + s2 * np.eye(8 * M)
        K = np.swapaxes(np.linalg.solve(S, np.swapaxes(PHs, -1, -2)), -1, -2)   # P H^T S^-1 (S symmetric)
        if cfg.mode == "schmidt":
            K[:, 6:] = 0.0
        IKH = np.eye(Pj.shape[-1]) - K @ Hs
        self.P_joint = _sym(IKH @ Pj @ np.swapaxes(IKH, -1, -2) + s2 * (K @ np.swapaxes(K, -1, -2)))
        dx = (K @ nus[..., None])[..., 0]
        self.T_vi = se3_exp_adjoint(dx[:, :6], with_adjoint=False)[0] @ T
        if cfg.mode == "augmented":
            de = dx[:, 6:].reshape(B * N, 6)
            self.T_it_hat = (lie.se3_exp(de) @ self.T_it_hat.reshape(B * N, 4, 4)).reshape(B, N, 4, 4)
        self.n_updates += 1
        self.n_gated += int(gated.sum())
        self.n_behind += int(behind.sum())
        return UpdateResult(used, gated, nis, behind, ids=list(ids))

    def _schmidt_sequential(self, G, Ep, Em, nu, slot, used, s2: float) -> None:
        """The stacked Schmidt update of :meth:`_update_joint`, computed tag by tag.

        The Schmidt gain's pose rows are the optimal gain's, so its Joseph form equals the
        optimal (Kalman) update for P_pp and P_pe, with the tag errors' mean and P_ee then put
        back to the prior. The optimal update of independent measurement blocks (R = s2 1) can
        be processed one tag at a time with H fixed at the prior (nu_j - H_j dx of the tags
        already processed): per tag an 8x8 S_j = H_j P H_j^T + s2 1 = L L^T, Z = L^-1 [H_j P |
        nu_j - H_j dx], P <- P - Z^T Z, dx <- dx + Z^T z_nu; at the end P_ee <- P_ee(prior),
        the tags' dx is dropped. Same result as the 8M x 8M stacked solve, at 8x8 cost. With the
        mount state (``Em`` not None) H_j gains the block M_j = Em_j on the mount's columns,
        which are reset to the prior with the tags'."""
        B, M = used.shape
        Pj = self.P_joint.copy()
        D = Pj.shape[-1]
        Pee0 = self.P_joint[:, 6:, 6:]
        dx = np.zeros((B, D))
        bidx = np.arange(B)[:, None]
        eye8 = s2 * np.eye(8)
        m = self.mount_index
        ds = self.slot_dim
        for j in range(M):
            u = used[:, j]
            if not u.any():
                continue
            s_idx = 6 + ds * np.maximum(slot[:, j], 0)[:, None] + np.arange(ds)      # (B, ds)
            Gj = G[:, j] * u[:, None, None]
            Ej = Ep[:, j] * u[:, None, None]
            EjT = np.swapaxes(Ej, -1, -2)
            C = Gj @ Pj[:, :6] + Ej @ Pj[bidx, s_idx]                                 # H_j P (B, 8, D)
            innov = np.where(u[:, None], nu[:, j], 0.0) - (Gj @ dx[:, :6, None])[..., 0] \
                - (Ej @ np.take_along_axis(dx, s_idx, axis=1)[..., None])[..., 0]
            if Em is not None:
                Mj = Em[:, j] * u[:, None, None]
                C = C + Mj @ Pj[:, m:m + 6]
                innov = innov - (Mj @ dx[:, m:m + 6, None])[..., 0]
            C_s = np.take_along_axis(C, np.broadcast_to(s_idx[:, None, :], (B, 8, ds)), axis=2)
            S = C[:, :, :6] @ np.swapaxes(Gj, -1, -2) + C_s @ EjT + eye8                 # H_j P H_j^T + s2 1
            if Em is not None:
                S = S + C[:, :, m:m + 6] @ np.swapaxes(Mj, -1, -2)
            Z, _ = _whiten(S, np.concatenate([C, innov[..., None]], axis=-1))        # (B, 8, D + 1)
            Zc = Z[..., :D]
            Pj -= np.swapaxes(Zc, -1, -2) @ Zc
            dx += np.einsum("bki,bk->bi", Zc, Z[..., D])
        Pj[:, 6:, 6:] = Pee0
        self.P_joint = _sym(Pj)
        self.T_vi = se3_exp_adjoint(dx[:, :6], with_adjoint=False)[0] @ self.T_vi

    def tag_states(self, b: int = 0) -> dict:
        """The tag errors filter ``b`` holds: ``{tag_id: dict(eps (6,), Sigma_eps (6, 6),
        P_pe (6, 6), last_seen)}`` with eps = log(T_hat_it T_bar_it^-1) the world-frame left
        error of eq. [16] (zero in "schmidt") and Sigma_eps its covariance (the prior in
        "schmidt"). With consider="corners" the slot holds the corners' world displacements
        instead: ``dict(d (4, 3), Sigma_d (12, 12), P_pd (6, 12), last_seen)``, d their mean
        (the prior's). Empty outside the joint modes."""
        if not self.joint:
            return {}
        out = {}
        ds = self.slot_dim
        for s, tid in enumerate(self.slot_ids[b].tolist()):
            if tid < 0:
                continue
            i = 6 + ds * s
            cov, cross = self.P_joint[b, i:i + ds, i:i + ds].copy(), self.P_joint[b, :6, i:i + ds].copy()
            if self.corners:
                out[tid] = dict(d=self._corner_moments(tid)[0].copy(), Sigma_d=cov, P_pd=cross,
                                last_seen=int(self.slot_seen[b, s]))
                continue
            eps = lie.se3_log(self.T_it_hat[b, s] @ lie.se3_inverse(self.tagmap[tid].T_it), validate=False)
            out[tid] = dict(eps=eps, Sigma_eps=cov, P_pe=cross, last_seen=int(self.slot_seen[b, s]))
        return out

    def mount_state(self, b: int = 0) -> dict | None:
        """The camera-mount consider state of filter ``b``: ``dict(Sigma_m (6, 6), P_pm (6, 6))``
        (Sigma_m stays at ``FilterConfig.Sigma_mount``), or None without a mount state."""
        if not (self.joint and self.has_mount):
            return None
        m = self.mount_index
        return dict(Sigma_m=self.P_joint[b, m:, m:].copy(), P_pm=self.P_joint[b, :6, m:].copy())

    def update_detections(self, detections) -> UpdateResult:
        """Batch-1 update from detector output: objects with ``.tag_id`` and ``.corners``
        (4, 2) ideal pixels. Unknown ids are ignored and counted; an id seen twice in one
        frame is ambiguous and both are ignored. Before the filter is initialized, this
        initializes it by PnP (:func:`init_from_pnp`) instead of updating."""
        if self.batch != 1:
            raise ValueError(f"update_detections: only for batch 1 (this filter has batch {self.batch})")
        seen: dict[int, np.ndarray] = {}
        dups: set[int] = set()
        n_unknown = 0
        for k, det in enumerate(detections):
            try:
                tid = int(det.tag_id)
                c = np.asarray(det.corners, dtype=float)
            except (AttributeError, TypeError, ValueError):
                raise ValueError(f"update_detections: detection {k} needs an integer .tag_id and "
                                 "(4, 2) .corners") from None
            if c.shape != (4, 2):
                raise ValueError(f"update_detections: tag id {tid}: corners must be (4, 2), got {c.shape}")
            if not np.all(np.isfinite(c)):
                raise ValueError(f"update_detections: tag id {tid}: corners are not finite")
            if tid not in self.tagmap:
                n_unknown += 1
                continue
            if tid in seen:
                dups.add(tid)
            seen[tid] = c
        for tid in dups:
            del seen[tid]
        self.n_unknown += n_unknown
        ids = sorted(seen)
        corners = np.stack([seen[i] for i in ids]) if ids else np.zeros((0, 4, 2))
        if not self.initialized:
            init = init_from_pnp(self.camera, self.tagmap, self.T_cv, ids, corners, self.config) if ids else None
            M = len(ids)
            res = UpdateResult(np.zeros((1, M), bool), np.zeros((1, M), bool), np.full((1, M), np.nan),
                               np.zeros((1, M), bool), n_unknown, len(dups), False, ids)
            if init is not None:
                self.initialize(*init)
                res.used[:] = True
                res.initialized = True
            return res
        res = self.update(ids, corners)
        res.n_unknown = n_unknown
        res.n_duplicate = len(dups)
        return res


# =============================================================================== initialization
def init_from_pnp(camera: Camera, tagmap: TagMap, T_cv, ids, corners, config: FilterConfig | None = None,
                  iterations: int = 10):
    """Initial (T_vi (4, 4), P (6, 6)) from one frame, or None.

    PnP over the corners of all known tags among ``ids`` (corners (M, 4, 2) ideal pixels):
    OpenCV IPPE for a single tag (its two planar solutions are both tried), SQPNP for
    several; then Gauss-Newton on the same weighted residual as the filter, with the noise
    blocks R_j of eq. [19] (installation error included in "tie" mode), and
    P = (sum_j G_j^T R_j^-1 G_j)^-1. None when no known tag is given, PnP fails, a corner
    ends up behind the camera, or (with gating) the weighted residual fails the chi-square
    test with 8M - 6 degrees of freedom.
    """
    import cv2

    config = config if config is not None else FilterConfig()
    T_cv = lie.check_transform(T_cv, "T_cv")
    ids = [int(i) for i in ids]
    corners = np.asarray(corners, dtype=float)
    if corners.shape != (len(ids), 4, 2):
        raise ValueError(f"init_from_pnp: corners must be ({len(ids)}, 4, 2), got {corners.shape}")
    keep = [j for j, i in enumerate(ids) if i in tagmap]
    if not keep:
        return None
    ids_k = [ids[j] for j in keep]
    y_meas = corners[keep]
    if not np.all(np.isfinite(y_meas)):
        raise ValueError("init_from_pnp: corners are not finite")
    T_it, Sigma, sizes = tagmap.arrays(ids_k)
    if config.mode == "ekf":
        Sigma = np.zeros_like(Sigma)
    M = len(ids_k)
    obj = np.concatenate([tagmap[i].corners_map() for i in ids_k]).astype(np.float64)
    img = y_meas.reshape(-1, 2).astype(np.float64)
    flags = cv2.SOLVEPNP_IPPE if M == 1 else cv2.SOLVEPNP_SQPNP
    try:
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, camera.K, None, flags=flags)
    except cv2.error:
        n = 0
    if not n and M > 1:  # SQPNP can fail on degenerate layouts; all-coplanar tags suit IPPE
        try:
            n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, camera.K, None, flags=cv2.SOLVEPNP_IPPE)
        except cv2.error:
            n = 0
    if not n:
        return None
    T_vc = lie.se3_inverse(T_cv)
    best = None
    for rvec, tvec in zip(rvecs, tvecs):
        R_ci, _ = cv2.Rodrigues(rvec)
        T_vi = T_vc @ lie.make_transform(R_ci, np.asarray(tvec, dtype=float).ravel())
        T_vi[:3, :3] = lie.project_to_rotation(T_vi[:3, :3])
        for _ in range(iterations):
            y, G, Ep = measurement_model(T_vi, T_cv, camera, T_it, sizes)
            R = tag_noise_block(Ep, Sigma, config.sigma_px)
            r = (y_meas - y).reshape(M, 8)
            W = np.linalg.inv(R)
            H = np.einsum("mki,mkl,mlj->ij", G, W, G)
            g = np.einsum("mki,mkl,ml->i", G, W, r)
            try:
                d = np.linalg.solve(H, g)
            except np.linalg.LinAlgError:
                break
            T_vi = lie.se3_exp(d) @ T_vi
            if np.linalg.norm(d) < 1e-12:
                break
        y, G, Ep = measurement_model(T_vi, T_cv, camera, T_it, sizes)
        z = lie.transform_points(T_cv @ T_vi, np.concatenate([tagmap[i].corners_map() for i in ids_k]))
        if np.any(z[:, 2] <= config.min_depth):
            continue
        R = tag_noise_block(Ep, Sigma, config.sigma_px)
        r = (y_meas - y).reshape(M, 8)
        W = np.linalg.inv(R)
        cost = float(np.einsum("mk,mkl,ml->", r, W, r))
        H = np.einsum("mki,mkl,mlj->ij", G, W, G)
        if best is None or cost < best[0]:
            best = (cost, T_vi, H)
    if best is None:
        return None
    cost, T_vi, H = best
    if config.gating and cost > chi2_ppf_even(config.gate_prob, 8 * M - 6):
        return None
    try:
        P = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(P)):
        return None
    return T_vi, _sym(P)


# =============================================================================== outputs
def _euler_rate_inverse(rpy: np.ndarray) -> np.ndarray:
    """d(roll, pitch, yaw)/d theta for R = R_bar exp(theta^) (body-frame rotation), ZYX."""
    r, p = rpy[..., 0], rpy[..., 1]
    sr, cr, tp = np.sin(r), np.cos(r), np.tan(p)
    icp = 1.0 / np.cos(p)
    z, o = np.zeros_like(r), np.ones_like(r)
    return np.stack([np.stack([o, sr * tp, cr * tp], -1),
                     np.stack([z, cr, -sr], -1),
                     np.stack([z, sr * icp, cr * icp], -1)], -2)


def pose_output_jacobian(T_vi, R_out_map=None) -> np.ndarray:
    """J (..., 6, 6) = d(x, y, z, roll, pitch, yaw)/d dxi of the vehicle pose in an output
    frame o (position R_om p_map + t, attitude of the body w.r.t. o, ZYX Euler).

    With T_vi = exp(dxi^) T_bar_vi, T_iv = T_bar_iv exp(-dxi^): the position moves by
    -C_iv rho and the attitude by a body-frame rotation -phi, hence
    J = [[-R_om C_iv, 0], [0, -E^-1]] with E^-1 the ZYX Euler-rate matrix.
    """
    T_vi = np.asarray(T_vi, dtype=float)
    R_om = np.eye(3) if R_out_map is None else np.asarray(R_out_map, dtype=float)
    C_iv = np.swapaxes(T_vi[..., :3, :3], -1, -2)
    R_ob = R_om @ C_iv
    rpy = lie.rotation_to_euler_zyx(R_ob, validate=False)
    J = np.zeros(T_vi.shape[:-2] + (6, 6))
    J[..., :3, :3] = -R_ob
    J[..., 3:, 3:] = -_euler_rate_inverse(rpy)
    return J


def pose_outputs(T_vi, P, R_ned_map=None, t_ned_map=None) -> dict:
    """Vehicle pose in the map frame and in NED, with 6x6 covariances of
    (x, y, z, roll, pitch, yaw) transformed from the se(3) covariance P (J P J^T, see
    :func:`pose_output_jacobian`), as VISION_POSITION_ESTIMATE needs it.

    ``R_ned_map`` (3, 3) defaults to the ENU -> NED swap, ``t_ned_map`` (3,) to zero.
    Returns position_map (..., 3), R_map_body (..., 3, 3), rpy_map, position_ned,
    R_ned_body, rpy_ned (..., 3), q_ned (..., 4) (w, x, y, z), cov_xyz_rpy_map and
    cov_xyz_rpy_ned (..., 6, 6). Euler angles are ZYX of body FRD w.r.t. the frame.
    """
    T_vi = np.asarray(T_vi, dtype=float)
    P = np.asarray(P, dtype=float)
    R_nm = R_NED_MAP_ENU if R_ned_map is None else lie.check_rotation(R_ned_map, "R_ned_map")
    t_nm = np.zeros(3) if t_ned_map is None else np.asarray(t_ned_map, dtype=float)
    C_iv = np.swapaxes(T_vi[..., :3, :3], -1, -2)
    p_map = -np.einsum("...ij,...j->...i", C_iv, T_vi[..., :3, 3])
    R_nb = R_nm @ C_iv
    J_map = pose_output_jacobian(T_vi)
    J_ned = pose_output_jacobian(T_vi, R_nm)
    Jt = lambda J: np.swapaxes(J, -1, -2)  # noqa: E731
    return {
        "position_map": p_map,
        "R_map_body": C_iv,
        "rpy_map": lie.rotation_to_euler_zyx(C_iv, validate=False),
        "position_ned": p_map @ R_nm.T + t_nm,
        "R_ned_body": R_nb,
        "rpy_ned": lie.rotation_to_euler_zyx(R_nb, validate=False),
        "q_ned": lie.rotation_to_quaternion(R_nb, validate=False),
        "cov_xyz_rpy_map": _sym(J_map @ P @ Jt(J_map)),
        "cov_xyz_rpy_ned": _sym(J_ned @ P @ Jt(J_ned)),
    }

"""SO(3) and SE(3) for the on-manifold filter (paper section 2, eqs. [1]-[6]).

Conventions (docs/conventions.md): se(3) vectors are ``xi = [rho; phi]`` with the
translation first; uncertain poses use the *left* perturbation ``T = exp(eps^) T_bar``
(eq. [5]). Every function broadcasts over leading batch axes: ``(..., 6)`` maps to
``(..., 4, 4)`` and back, so the Monte Carlo runs hundreds of filters through the same
code as the live service.

Invalid input (wrong trailing shape, NaN/inf, a matrix that is not a rotation where one is
required) raises ``ValueError`` that names the argument and the defect.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = [
    "so3_hat", "so3_vee", "so3_exp", "so3_log", "so3_left_jacobian", "so3_left_jacobian_inv",
    "hat", "vee", "odot", "se3_exp", "se3_log", "se3_inverse", "adjoint",
    "se3_left_jacobian", "se3_left_jacobian_inv", "make_transform", "transform_points",
    "rotation_to_quaternion", "quaternion_to_rotation", "rotation_to_euler_zyx",
    "euler_zyx_to_rotation", "check_rotation", "check_transform", "project_to_rotation",
    "se3_exp_adjoint",
]

# Below these angles the closed forms lose digits to cancellation; Taylor series take over.
_SMALL_EXP = 1e-5      # theta for sin(t)/t (series through t^4: error < t^6/5040)
_SMALL_JAC = 0.1       # theta for the Jacobian coefficients (series through t^6)
ROTATION_TOL = 1e-6    # |R R^T - 1| and |det R - 1| accepted as a rotation


# --------------------------------------------------------------------------- validation
def _as_array(x, tail: tuple[int, ...], name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim < len(tail) or a.shape[a.ndim - len(tail):] != tail:
        raise ValueError(f"{name}: expected shape (..., {', '.join(map(str, tail))}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains non-finite values (NaN or inf)")
    return a


def check_rotation(R, name: str = "R", tol: float = ROTATION_TOL) -> np.ndarray:
    """Return ``R`` as float array (..., 3, 3) after checking it is a rotation matrix."""
    R = _as_array(R, (3, 3), name)
    r0, r1, r2 = R[..., 0, :], R[..., 1, :], R[..., 2, :]
    # Rows orthonormal (R R^T = 1) and right-handed (det = r0 . (r1 x r2) = +1), elementwise.
    gram = np.stack([_dot3(r0, r0) - 1, _dot3(r1, r1) - 1, _dot3(r2, r2) - 1,
                     _dot3(r0, r1), _dot3(r0, r2), _dot3(r1, r2)], -1)
    err = np.abs(gram).max(initial=0.0)
    if err > tol:
        raise ValueError(f"{name}: not a rotation matrix (|R R^T - 1| = {err:.3g} > {tol:g})")
    det = _dot3(r0, _cross(r1, r2))
    if np.any(det < 0):
        raise ValueError(f"{name}: not a rotation matrix (determinant {np.min(det):.3g} < 0, a reflection)")
    return R


def check_transform(T, name: str = "T", tol: float = ROTATION_TOL) -> np.ndarray:
    """Return ``T`` (..., 4, 4) after checking it is an SE(3) matrix."""
    T = _as_array(T, (4, 4), name)
    bottom = np.abs(T[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(initial=0.0)
    if bottom > tol:
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1] (off by {bottom:.3g})")
    check_rotation(T[..., :3, :3], f"{name}[:3, :3]", tol)
    return T


def project_to_rotation(R) -> np.ndarray:
    """Nearest rotation matrix (SVD), for re-orthonormalising accumulated products."""
    R = _as_array(R, (3, 3), "R")
    U, _, Vt = np.linalg.svd(R)
    d = np.sign(np.linalg.det(U @ Vt))
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt


# --------------------------------------------------------------------------- so(3)
def _dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a . b over a last axis of 3 (a numpy reduction over 3 elements is slow for big batches)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (np.cross costs ~20 us of overhead per call)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def so3_hat(phi) -> np.ndarray:
    """phi (..., 3) -> skew-symmetric phi^ (..., 3, 3), eq. [3b]."""
    phi = _as_array(phi, (3,), "phi")
    out = np.zeros(phi.shape[:-1] + (3, 3))
    x, y, z = phi[..., 0], phi[..., 1], phi[..., 2]
    out[..., 0, 1], out[..., 0, 2] = -z, y
    out[..., 1, 0], out[..., 1, 2] = z, -x
    out[..., 2, 0], out[..., 2, 1] = -y, x
    return out


def so3_vee(Phi) -> np.ndarray:
    """(..., 3, 3) skew matrix -> (..., 3). The antisymmetric part is used."""
    Phi = _as_array(Phi, (3, 3), "Phi")
    return 0.5 * np.stack([Phi[..., 2, 1] - Phi[..., 1, 2],
                           Phi[..., 0, 2] - Phi[..., 2, 0],
                           Phi[..., 1, 0] - Phi[..., 0, 1]], axis=-1)


def _coeffs_exp(theta: np.ndarray):
    """A = sin(t)/t, B = (1-cos t)/t^2 without cancellation."""
    small = theta < _SMALL_EXP
    t2 = theta * theta
    safe = np.where(small, 1.0, theta)
    A = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(safe) / safe)
    half = np.sin(0.5 * safe) / safe
    B = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, 2.0 * half * half)
    return A, B


def _coeff_C(theta: np.ndarray):
    """C = (t - sin t)/t^3."""
    small = theta < _SMALL_JAC
    t2 = theta * theta
    safe = np.where(small, 1.0, theta)
    series = 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0 - t2 ** 3 / 362880.0
    return np.where(small, series, (safe - np.sin(safe)) / safe ** 3)


def _coeff_D(theta: np.ndarray):
    """D = 1/t^2 - cot(t/2)/(2t), the phi^2 coefficient of J_l^-1 (finite up to t = pi)."""
    small = theta < _SMALL_JAC
    t2 = theta * theta
    safe = np.where(small, 1.0, theta)
    half = 0.5 * safe
    series = 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0 + t2 ** 3 / 1209600.0
    return np.where(small, series, 1.0 / safe ** 2 - np.cos(half) / (2.0 * safe * np.sin(half)))


def so3_exp(phi) -> np.ndarray:
    """Rodrigues: phi (..., 3) -> C (..., 3, 3)."""
    phi = _as_array(phi, (3,), "phi")
    theta = np.sqrt(_dot3(phi, phi))
    A, B = _coeffs_exp(theta)
    return _rotation_from_coeffs(phi, theta, A, B)


def rotation_to_quaternion(R, validate: bool = True) -> np.ndarray:
    """Rotation (..., 3, 3) -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    R = check_rotation(R) if validate else np.asarray(R, dtype=float)
    if R.shape == (3, 3):
        return _rotation_to_quaternion_one(R)
    shape = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    tr = np.trace(R, axis1=-2, axis2=-1)
    d = np.stack([tr, R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], axis=-1)
    k = np.argmax(d, axis=-1)
    q = np.empty((R.shape[0], 4))
    r = R
    # Branch on the largest of (w, x, y, z) for accuracy everywhere, including near pi.
    for case in range(4):
        m = k == case
        if not np.any(m):
            continue
        Rm = r[m]
        if case == 0:
            s = 2.0 * np.sqrt(1.0 + tr[m])
            q[m] = np.stack([0.25 * s, (Rm[:, 2, 1] - Rm[:, 1, 2]) / s,
                             (Rm[:, 0, 2] - Rm[:, 2, 0]) / s, (Rm[:, 1, 0] - Rm[:, 0, 1]) / s], -1)
        elif case == 1:
            s = 2.0 * np.sqrt(1.0 + Rm[:, 0, 0] - Rm[:, 1, 1] - Rm[:, 2, 2])
            q[m] = np.stack([(Rm[:, 2, 1] - Rm[:, 1, 2]) / s, 0.25 * s,
                             (Rm[:, 0, 1] + Rm[:, 1, 0]) / s, (Rm[:, 0, 2] + Rm[:, 2, 0]) / s], -1)
        elif case == 2:
            s = 2.0 * np.sqrt(1.0 + Rm[:, 1, 1] - Rm[:, 0, 0] - Rm[:, 2, 2])
            q[m] = np.stack([(Rm[:, 0, 2] - Rm[:, 2, 0]) / s, (Rm[:, 0, 1] + Rm[:, 1, 0]) / s,
                             0.25 * s, (Rm[:, 1, 2] + Rm[:, 2, 1]) / s], -1)
        else:
            s = 2.0 * np.sqrt(1.0 + Rm[:, 2, 2] - Rm[:, 0, 0] - Rm[:, 1, 1])
            q[m] = np.stack([(Rm[:, 1, 0] - Rm[:, 0, 1]) / s, (Rm[:, 0, 2] + Rm[:, 2, 0]) / s,
                             (Rm[:, 1, 2] + Rm[:, 2, 1]) / s, 0.25 * s], -1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q.reshape(shape + (4,))


def _rotation_to_quaternion_one(R: np.ndarray) -> np.ndarray:
    """rotation_to_quaternion of one (3, 3) matrix in Python floats (the same branches; the
    batch code's numpy overhead is most of its cost for one matrix, as MAVLink sends need)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
    tr = r00 + r11 + r22
    d = (tr, r00, r11, r22)
    case = d.index(max(d))   # the first largest, as np.argmax
    if case == 0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif case == 1:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif case == 2:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    out = np.array(q)
    if out[0] < 0:
        out = -out
    return out / np.linalg.norm(out)


def quaternion_to_rotation(q) -> np.ndarray:
    """Quaternion (w, x, y, z) (..., 4) -> rotation (..., 3, 3). Normalised first; zero norm is an error."""
    q = _as_array(q, (4,), "q")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise ValueError("q: quaternion of zero norm")
    w, x, y, z = np.moveaxis(q / n, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def so3_log(R, validate: bool = True) -> np.ndarray:
    """C (..., 3, 3) -> phi (..., 3) with |phi| <= pi, accurate near 0 and near pi.

    theta = atan2(|s|, c) with s = vee(C - C^T)/2 = sin(theta) a and c = cos(theta) keeps
    full precision near 0; within ~8 deg of pi, where s carries no digits of the axis, the
    quaternion (Shepperd's method) of those elements gives it instead.
    """
    R = check_rotation(R) if validate else np.asarray(R, dtype=float)
    s = 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                        R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    n = np.sqrt(_dot3(s, s))
    theta = np.arctan2(n, c)
    small = n < 1e-6
    scale = np.where(small, 1.0 + n * n / 6.0, theta / np.where(small, 1.0, n))
    phi = scale[..., None] * s
    near_pi = c < -0.99
    if np.any(near_pi):
        q = rotation_to_quaternion(R[near_pi], validate=False)
        w, v = q[..., 0], q[..., 1:]
        vn = np.linalg.norm(v, axis=-1)
        phi[near_pi] = (2.0 * np.arctan2(vn, w) / vn)[..., None] * v
    return phi


def so3_left_jacobian(phi) -> np.ndarray:
    """J_l(phi) = 1 + B phi^ + C phi^2 (..., 3, 3)."""
    phi = _as_array(phi, (3,), "phi")
    theta = np.sqrt(_dot3(phi, phi))
    _, B = _coeffs_exp(theta)
    C = _coeff_C(theta)
    P = so3_hat(phi)
    return np.eye(3) + B[..., None, None] * P + C[..., None, None] * (P @ P)


def so3_left_jacobian_inv(phi) -> np.ndarray:
    """J_l(phi)^-1 = 1 - phi^/2 + D phi^2 (..., 3, 3), valid for |phi| < 2 pi."""
    phi = _as_array(phi, (3,), "phi")
    theta = np.sqrt(_dot3(phi, phi))
    D = _coeff_D(theta)
    P = so3_hat(phi)
    return np.eye(3) - 0.5 * P + D[..., None, None] * (P @ P)


# --------------------------------------------------------------------------- se(3)
def hat(xi) -> np.ndarray:
    """xi = [rho; phi] (..., 6) -> xi^ (..., 4, 4), eq. [3b] (bottom row zero)."""
    xi = _as_array(xi, (6,), "xi")
    out = np.zeros(xi.shape[:-1] + (4, 4))
    out[..., :3, :3] = so3_hat(xi[..., 3:])
    out[..., :3, 3] = xi[..., :3]
    return out


def vee(X) -> np.ndarray:
    """(..., 4, 4) se(3) matrix -> [rho; phi] (..., 6)."""
    X = _as_array(X, (4, 4), "X")
    return np.concatenate([X[..., :3, 3], so3_vee(X[..., :3, :3])], axis=-1)


def odot(p) -> np.ndarray:
    """Dot operator of eq. [3c]: p^odot (..., 4, 6) with xi^ p = p^odot xi.

    ``p`` is homogeneous (..., 4) = [eps; eta]; a (..., 3) point is taken with eta = 1.
    """
    p = np.asarray(p, dtype=float)
    if p.shape[-1:] == (3,):
        p = np.concatenate([p, np.ones(p.shape[:-1] + (1,))], axis=-1)
    p = _as_array(p, (4,), "p")
    out = np.zeros(p.shape[:-1] + (4, 6))
    out[..., :3, :3] = p[..., 3, None, None] * np.eye(3)
    out[..., :3, 3:] = -so3_hat(p[..., :3])
    return out


def make_transform(R, t) -> np.ndarray:
    """Build (..., 4, 4) from rotation (..., 3, 3) and translation (..., 3)."""
    R = _as_array(R, (3, 3), "R")
    t = _as_array(t, (3,), "t")
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def transform_points(T, p) -> np.ndarray:
    """Apply T (..., 4, 4) to 3-D points p (..., 3)."""
    T = np.asarray(T, dtype=float)
    p = np.asarray(p, dtype=float)
    return np.einsum("...ij,...j->...i", T[..., :3, :3], p) + T[..., :3, 3]


def _rotation_from_coeffs(phi, theta, A, B) -> np.ndarray:
    """C = 1 + A phi^ + B phi^2, written with phi^2 = phi phi^T - theta^2 1 (no matmul)."""
    x, y, z = phi[..., 0], phi[..., 1], phi[..., 2]
    d = 1.0 - B * theta * theta
    R = np.empty(phi.shape[:-1] + (3, 3))
    Bx, By, Bz = B * x, B * y, B * z
    R[..., 0, 0] = d + Bx * x
    R[..., 1, 1] = d + By * y
    R[..., 2, 2] = d + Bz * z
    R[..., 0, 1] = Bx * y - A * z
    R[..., 1, 0] = Bx * y + A * z
    R[..., 0, 2] = Bx * z + A * y
    R[..., 2, 0] = Bx * z - A * y
    R[..., 1, 2] = By * z - A * x
    R[..., 2, 1] = By * z + A * x
    return R


def se3_exp(xi) -> np.ndarray:
    """exp(xi^) (..., 4, 4) in closed form: [[C, J_l(phi) rho], [0, 1]] (eq. [3a])."""
    xi = _as_array(xi, (6,), "xi")
    rho, phi = xi[..., :3], xi[..., 3:]
    theta = np.sqrt(_dot3(phi, phi))
    A, B = _coeffs_exp(theta)
    C = _coeff_C(theta)
    T = np.zeros(xi.shape[:-1] + (4, 4))
    T[..., :3, :3] = _rotation_from_coeffs(phi, theta, A, B)
    # V rho = rho + B phi x rho + C phi x (phi x rho)
    pxr = _cross(phi, rho)
    T[..., :3, 3] = rho + B[..., None] * pxr + C[..., None] * _cross(phi, pxr)
    T[..., 3, 3] = 1.0
    return T


def se3_log(T, validate: bool = True) -> np.ndarray:
    """ln(T)^vee (..., 6), eq. [4]: phi = log(C), rho = J_l(phi)^-1 r."""
    T = check_transform(T) if validate else np.asarray(T, dtype=float)
    phi = so3_log(T[..., :3, :3], validate=False)
    r = T[..., :3, 3]
    # J_l(phi)^-1 r = r - phi x r / 2 + D phi x (phi x r), without building the matrix
    theta = np.sqrt(_dot3(phi, phi))
    pxr = _cross(phi, r)
    rho = r - 0.5 * pxr + _coeff_D(theta)[..., None] * _cross(phi, pxr)
    return np.concatenate([rho, phi], axis=-1)


def se3_inverse(T, validate: bool = True) -> np.ndarray:
    """T^-1 = [[C^T, -C^T r], [0, 1]]."""
    T = check_transform(T) if validate else np.asarray(T, dtype=float)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def adjoint(T, validate: bool = True) -> np.ndarray:
    """Ad(T) (..., 6, 6) = [[C, r^ C], [0, C]], eq. [6]; T xi^ T^-1 = (Ad(T) xi)^."""
    T = check_transform(T) if validate else np.asarray(T, dtype=float)
    R = T[..., :3, :3]
    r = T[..., :3, 3]
    out = np.zeros(T.shape[:-2] + (6, 6))
    out[..., :3, :3] = R
    out[..., 3:, 3:] = R
    # r^ C row by row: r^ = [[0, -r2, r1], [r2, 0, -r0], [-r1, r0, 0]]
    r0, r1, r2 = r[..., 0, None], r[..., 1, None], r[..., 2, None]
    R0, R1, R2 = R[..., 0, :], R[..., 1, :], R[..., 2, :]
    out[..., 0, 3:] = r1 * R2 - r2 * R1
    out[..., 1, 3:] = r2 * R0 - r0 * R2
    out[..., 2, 3:] = r0 * R1 - r1 * R0
    return out


def _barfoot_Q(rho: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Top-right block of the SE(3) left Jacobian (Barfoot 2017, eq. 7.86b)."""
    theta = np.sqrt(_dot3(phi, phi))
    small = theta < _SMALL_JAC
    t = np.where(small, 1.0, theta)
    t2 = theta * theta
    c1 = _coeff_C(theta)
    c2 = np.where(small, 1.0 / 24.0 - t2 / 720.0 + t2 * t2 / 40320.0 - t2 ** 3 / 3628800.0,
                  (t * t + 2.0 * np.cos(t) - 2.0) / (2.0 * t ** 4))
    c3 = np.where(small, 1.0 / 120.0 - t2 / 2520.0 + t2 * t2 / 120960.0 - t2 ** 3 / 9979200.0,
                  (2.0 * t - 3.0 * np.sin(t) + t * np.cos(t)) / (2.0 * t ** 5))
    Rh, Ph = so3_hat(rho), so3_hat(phi)
    PR, RP = Ph @ Rh, Rh @ Ph
    PRP = PR @ Ph
    PP = Ph @ Ph
    e = lambda c: c[..., None, None]  # noqa: E731
    return (0.5 * Rh + e(c1) * (PR + RP + PRP) + e(c2) * (PP @ Rh + RP @ Ph - 3.0 * PRP)
            + e(c3) * (PRP @ Ph + PP @ RP))


def se3_left_jacobian(xi) -> np.ndarray:
    """J_l(xi) (..., 6, 6) = [[J, Q], [0, J]] with J the SO(3) left Jacobian."""
    xi = _as_array(xi, (6,), "xi")
    J = so3_left_jacobian(xi[..., 3:])
    out = np.zeros(xi.shape[:-1] + (6, 6))
    out[..., :3, :3] = J
    out[..., 3:, 3:] = J
    out[..., :3, 3:] = _barfoot_Q(xi[..., :3], xi[..., 3:])
    return out


def se3_left_jacobian_inv(xi) -> np.ndarray:
    """J_l(xi)^-1 (..., 6, 6) = [[J^-1, -J^-1 Q J^-1], [0, J^-1]]."""
    xi = _as_array(xi, (6,), "xi")
    Ji = so3_left_jacobian_inv(xi[..., 3:])
    out = np.zeros(xi.shape[:-1] + (6, 6))
    out[..., :3, :3] = Ji
    out[..., 3:, 3:] = Ji
    out[..., :3, 3:] = -Ji @ _barfoot_Q(xi[..., :3], xi[..., 3:]) @ Ji
    return out


# --------------------------------------------------------------------------- Euler angles
def euler_zyx_to_rotation(roll, pitch, yaw) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (aerospace ZYX; body FRD w.r.t. NED in MAVLink)."""
    if isinstance(roll, float) and isinstance(pitch, float) and isinstance(yaw, float):
        # one attitude (MAVLink; np.float64 is a float too), in Python floats
        roll, pitch, yaw = float(roll), float(pitch), float(yaw)
        if not (math.isfinite(roll) and math.isfinite(pitch) and math.isfinite(yaw)):
            bad = next(n for n, a in (("roll", roll), ("pitch", pitch), ("yaw", yaw)) if not math.isfinite(a))
            raise ValueError(f"{bad}: contains non-finite values (NaN or inf)")
        c_r, s_r, c_p, s_p = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
        c_y, s_y = math.cos(yaw), math.sin(yaw)
        return np.array([[c_y * c_p, c_y * s_p * s_r - s_y * c_r, c_y * s_p * c_r + s_y * s_r],
                         [s_y * c_p, s_y * s_p * s_r + c_y * c_r, s_y * s_p * c_r - c_y * s_r],
                         [-s_p, c_p * s_r, c_p * c_r]])
    roll, pitch, yaw = (np.asarray(a, dtype=float) for a in (roll, pitch, yaw))
    for name, a in (("roll", roll), ("pitch", pitch), ("yaw", yaw)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: contains non-finite values (NaN or inf)")
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    cr, sr, cp, sp, cy, sy = np.broadcast_arrays(cr, sr, cp, sp, cy, sy)
    return np.stack([
        np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
        np.stack([-sp, cp * sr, cp * cr], -1),
    ], -2)


def rotation_to_euler_zyx(R, validate: bool = True) -> np.ndarray:
    """Rotation (..., 3, 3) -> (roll, pitch, yaw) (..., 3), inverse of ``euler_zyx_to_rotation``.

    At gimbal lock (|pitch| = 90 deg) roll and yaw are not separable: roll is set to 0 and
    the whole rotation about the vertical goes to yaw, so the result still reproduces R.
    """
    R = check_rotation(R) if validate else np.asarray(R, dtype=float)
    if R.shape == (3, 3):   # one attitude (the estimate sent per frame), in Python floats
        (r00, r01, _), (r10, r11, _), (r20, r21, r22) = R.tolist()
        cp1 = math.hypot(r00, r10)
        if cp1 < 1e-9:
            return np.array([0.0, math.atan2(-r20, cp1), math.atan2(-r01, r11)])
        return np.array([math.atan2(r21, r22), math.atan2(-r20, cp1), math.atan2(r10, r00)])
    # atan2 keeps pitch accurate near +-90 deg, where arcsin(-R20) loses digits.
    cp = np.hypot(R[..., 0, 0], R[..., 1, 0])
    pitch = np.arctan2(-R[..., 2, 0], cp)
    lock = cp < 1e-9
    roll = np.where(lock, 0.0, np.arctan2(R[..., 2, 1], R[..., 2, 2]))
    # Locked, with roll = 0: R01 = -sin(yaw), R11 = cos(yaw) for either sign of pitch.
    yaw = np.where(lock, np.arctan2(-R[..., 0, 1], R[..., 1, 1]), np.arctan2(R[..., 1, 0], R[..., 0, 0]))
    return np.stack([roll, pitch, yaw], axis=-1)


# --------------------------------------------------------------------------- filter hot path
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

    Same closed form as :func:`se3_exp` (eq. [3a]) and eq. [6]; without input validation (the
    caller checks once) and, for B = 1, in scalar arithmetic, where numpy's per-call overhead
    would dominate.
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
    return _se3_exp_adjoint_batch(xi, with_adjoint)


def _se3_exp_adjoint_batch(xi, with_adjoint: bool = True):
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

"""SE(3) toolkit (estimator/lie.py): group axioms, closed forms vs. series, Jacobians."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.linalg import expm

from estimator import lie
from tests.helpers import numerical_jacobian

finite = st.floats(-3.0, 3.0, allow_nan=False, allow_infinity=False)
vec6 = arrays(np.float64, 6, elements=finite)
vec3 = arrays(np.float64, 3, elements=finite)


def _xi_within_pi(xi):
    """Scale the rotation part so that |phi| < pi - 1e-3 (log's principal branch)."""
    xi = xi.copy()
    th = np.linalg.norm(xi[3:])
    if th > np.pi - 1e-3:
        xi[3:] *= (np.pi - 1e-3) / th
    return xi


@settings(max_examples=200, deadline=None)
@given(vec6)
def test_log_exp_roundtrip(xi):
    xi = _xi_within_pi(xi)
    np.testing.assert_allclose(lie.se3_log(lie.se3_exp(xi)), xi, atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(vec6)
def test_exp_log_roundtrip(xi):
    T = lie.se3_exp(xi)  # any pose, including |phi| > pi
    np.testing.assert_allclose(lie.se3_exp(lie.se3_log(T)), T, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(vec6, vec6)
def test_adjoint_identity(xi_T, xi):
    T = lie.se3_exp(xi_T)
    lhs = T @ lie.hat(xi) @ lie.se3_inverse(T)
    np.testing.assert_allclose(lhs, lie.hat(lie.adjoint(T) @ xi), atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(vec6, vec3, st.floats(0.1, 3.0))
def test_odot_identity(xi, p3, s):
    p = np.r_[s * p3, s]
    np.testing.assert_allclose(lie.hat(xi) @ p, lie.odot(p) @ xi, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(vec6, vec6)
def test_composition_and_inverse(a, b):
    Ta, Tb = lie.se3_exp(a), lie.se3_exp(b)
    np.testing.assert_allclose(lie.se3_inverse(Ta @ Tb), lie.se3_inverse(Tb) @ lie.se3_inverse(Ta), atol=1e-9)
    np.testing.assert_allclose(Ta @ lie.se3_inverse(Ta), np.eye(4), atol=1e-12)
    # Ad is a homomorphism: Ad(Ta Tb) = Ad(Ta) Ad(Tb)
    np.testing.assert_allclose(lie.adjoint(Ta @ Tb), lie.adjoint(Ta) @ lie.adjoint(Tb), atol=1e-9)


def test_batch_equals_elementwise():
    rng = np.random.default_rng(1)
    xi = rng.normal(size=(5, 7, 6))
    T = lie.se3_exp(xi)
    assert T.shape == (5, 7, 4, 4)
    for idx in np.ndindex(5, 7):
        np.testing.assert_allclose(T[idx], lie.se3_exp(xi[idx]), atol=0, rtol=0)
        np.testing.assert_allclose(lie.se3_log(T)[idx], lie.se3_log(T[idx]), atol=1e-15)
        np.testing.assert_allclose(lie.adjoint(T)[idx], lie.adjoint(T[idx]), atol=0)
        np.testing.assert_allclose(lie.se3_inverse(T)[idx], lie.se3_inverse(T[idx]), atol=0)
        np.testing.assert_allclose(lie.se3_left_jacobian(xi)[idx], lie.se3_left_jacobian(xi[idx]), atol=0)
    q = lie.rotation_to_quaternion(T[..., :3, :3])
    assert q.shape == (5, 7, 4)
    np.testing.assert_allclose(q[2, 3], lie.rotation_to_quaternion(T[2, 3, :3, :3]), atol=0)


@pytest.mark.parametrize("angle", [1e-12, 1e-9, 1e-6, 1e-4, 1e-2, 0.1, 0.5, 1.0, 2.0, 3.0, np.pi - 1e-6])
def test_exp_matches_expm(angle):
    rng = np.random.default_rng(int(angle * 1e6) % 1000)
    for _ in range(5):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        xi = np.r_[rng.normal(size=3), angle * axis]
        np.testing.assert_allclose(lie.se3_exp(xi), expm(lie.hat(xi)), atol=1e-12, rtol=0)
        np.testing.assert_allclose(lie.so3_exp(xi[3:]), expm(lie.so3_hat(xi[3:])), atol=1e-12, rtol=0)


@pytest.mark.parametrize("delta", [1e-6, 1e-7, 1e-9, 0.0])
def test_log_near_pi(delta):
    rng = np.random.default_rng(3)
    for _ in range(10):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        phi = (np.pi - delta) * axis
        phi_back = lie.so3_log(lie.so3_exp(phi))
        if delta == 0.0:  # at exactly pi the axis sign is ambiguous; the rotation is not
            np.testing.assert_allclose(lie.so3_exp(phi_back), lie.so3_exp(phi), atol=1e-9)
            assert abs(np.linalg.norm(phi_back) - np.pi) < 1e-9
        else:
            np.testing.assert_allclose(phi_back, phi, atol=1e-9)
        xi = np.r_[rng.normal(size=3), phi]
        np.testing.assert_allclose(lie.se3_exp(lie.se3_log(lie.se3_exp(xi))), lie.se3_exp(xi), atol=1e-9)


def _jac_points(rng):
    pts = [np.zeros(6), np.r_[1e-7 * rng.normal(size=6)]]
    pts += [rng.normal(size=6) for _ in range(4)]
    return pts


def test_se3_left_jacobian_fd():
    """exp((xi + d)^) = exp((J_l(xi) d)^) exp(xi^) to first order."""
    rng = np.random.default_rng(4)
    for xi in _jac_points(rng):
        T = lie.se3_exp(xi)
        f = lambda x, T=T: lie.se3_log(lie.se3_exp(x) @ lie.se3_inverse(T))  # noqa: E731
        Jn = numerical_jacobian(f, xi)
        np.testing.assert_allclose(lie.se3_left_jacobian(xi), Jn, atol=1e-7)
        np.testing.assert_allclose(lie.se3_left_jacobian_inv(xi) @ lie.se3_left_jacobian(xi), np.eye(6), atol=1e-10)


def test_so3_left_jacobian_fd():
    rng = np.random.default_rng(5)
    for xi in _jac_points(rng):
        phi = xi[3:]
        C = lie.so3_exp(phi)
        f = lambda x, C=C: lie.so3_log(lie.so3_exp(x) @ C.T)  # noqa: E731
        np.testing.assert_allclose(lie.so3_left_jacobian(phi), numerical_jacobian(f, phi), atol=1e-7)
        np.testing.assert_allclose(lie.so3_left_jacobian_inv(phi) @ lie.so3_left_jacobian(phi), np.eye(3), atol=1e-12)


def test_jacobian_small_angle_branches_are_continuous():
    """Series and closed forms agree where they meet (theta = the switch-over angle)."""
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    rho = np.array([0.4, -1.2, 0.7])
    for switch in (1e-5, 0.1):
        a = lie.se3_left_jacobian(np.r_[rho, (switch * (1 - 1e-9)) * axis])
        b = lie.se3_left_jacobian(np.r_[rho, (switch * (1 + 1e-9)) * axis])
        np.testing.assert_allclose(a, b, atol=1e-11)


def test_euler_quaternion_roundtrip_and_gimbal_lock():
    rng = np.random.default_rng(6)
    for _ in range(200):
        rpy = np.r_[rng.uniform(-np.pi, np.pi), rng.uniform(-np.pi / 2 + 1e-3, np.pi / 2 - 1e-3), rng.uniform(-np.pi, np.pi)]
        R = lie.euler_zyx_to_rotation(*rpy)
        np.testing.assert_allclose(lie.rotation_to_euler_zyx(R), rpy, atol=1e-9)
        q = lie.rotation_to_quaternion(R)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(lie.quaternion_to_rotation(q), R, atol=1e-12)
    for pitch in (np.pi / 2, -np.pi / 2):
        R = lie.euler_zyx_to_rotation(0.4, pitch, 1.1)
        rpy = lie.rotation_to_euler_zyx(R)
        assert rpy[0] == 0.0 and abs(rpy[1] - pitch) < 1e-9
        np.testing.assert_allclose(lie.euler_zyx_to_rotation(*rpy), R, atol=1e-9)
    # ZYX order: yaw about z first when read left to right (R = Rz Ry Rx)
    np.testing.assert_allclose(lie.euler_zyx_to_rotation(0, 0, np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-15)


def test_quaternion_matches_scipy():
    from scipy.spatial.transform import Rotation

    R = Rotation.random(50, random_state=8).as_matrix()
    q = lie.rotation_to_quaternion(R)
    xyzw = Rotation.from_matrix(R).as_quat()
    ref = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    ref *= np.sign(ref[:, :1])
    np.testing.assert_allclose(q, ref, atol=1e-12)


@pytest.mark.parametrize("bad, match", [
    (np.zeros(5), r"\(\.\.\., 6\)"),
    (np.r_[np.zeros(5), np.nan], "non-finite"),
])
def test_bad_vectors(bad, match):
    with pytest.raises(ValueError, match=match):
        lie.se3_exp(bad)


def test_bad_matrices():
    with pytest.raises(ValueError, match="not a rotation"):
        lie.se3_log(np.diag([1.0, 2.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="reflection"):
        lie.so3_log(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="last row"):
        T = np.eye(4)
        T[3, 0] = 1.0
        lie.adjoint(T)
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, 4\)"):
        lie.se3_inverse(np.eye(3))
    with pytest.raises(ValueError, match="zero norm"):
        lie.quaternion_to_rotation(np.zeros(4))
    with pytest.raises(ValueError, match="roll"):
        lie.euler_zyx_to_rotation(np.inf, 0, 0)


def test_fast_exp_adjoint_matches_lie():
    """The filter's hot path (scalar for B = 1, entry-wise for B > 1) against se3_exp / adjoint."""
    rng = np.random.default_rng(3)
    for xi in (rng.normal(size=(1, 6)), rng.normal(size=(4, 6)), np.full((1, 6), 1e-9), np.zeros((1, 6))):
        T, Ad = lie.se3_exp_adjoint(xi)
        np.testing.assert_allclose(T, lie.se3_exp(xi), atol=1e-14)
        np.testing.assert_allclose(Ad, lie.adjoint(lie.se3_exp(xi)), atol=1e-14)


def test_one_attitude_paths_equal_the_batch_code():
    """euler_zyx_to_rotation of three floats and rotation_to_quaternion of one matrix take
    Python-float paths (MAVLink's per-message calls); they give the batch code's numbers."""
    rng = np.random.default_rng(7)
    angles = rng.uniform(-np.pi, np.pi, (500, 3))
    angles[::9, 1] = np.pi / 2
    angles[1::9, 1] = -np.pi / 2
    batch_R = lie.euler_zyx_to_rotation(angles[:, 0], angles[:, 1], angles[:, 2])
    batch_q = lie.rotation_to_quaternion(batch_R)
    specials = [np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]
    for k, (r, p, y) in enumerate(angles.tolist()):
        R = lie.euler_zyx_to_rotation(r, p, y)
        np.testing.assert_array_equal(R, batch_R[k])
        np.testing.assert_array_equal(lie.euler_zyx_to_rotation(*angles[k]), batch_R[k])   # np.float64 scalars
        np.testing.assert_array_equal(lie.rotation_to_quaternion(R), batch_q[k])
    for R in specials:
        np.testing.assert_array_equal(lie.rotation_to_quaternion(R), lie.rotation_to_quaternion(R[None])[0])
    with pytest.raises(ValueError, match="pitch"):
        lie.euler_zyx_to_rotation(0.0, float("nan"), 0.0)


def test_one_matrix_euler_paths_agree_with_the_batch_code():
    """rotation_to_euler_zyx of one matrix and euler_rate_matrix of one attitude take
    Python-float paths (the estimate sent per frame); they agree with the batch code to an ulp
    (math.hypot may round the last bit differently from np.hypot), gimbal lock included.

    Compared in ulps of each angle, not in an absolute tolerance: near +-pi one ulp is 4.4e-16.
    Pitch is atan2(-r20, hypot(r00, r10)): one ulp of hypot moves it by at most one ulp of the
    angle (d pitch / d h = -r20 / (r20^2 + h^2), times h's ulp), and atan2 rounds once more, so
    the two paths may differ by two ulps; roll and yaw take the same atan2 of the same entries."""
    from estimator.outputs import euler_rate_matrix

    rng = np.random.default_rng(11)
    angles = rng.uniform(-np.pi, np.pi, (600, 3))
    angles[:, 1] /= 2.0
    angles[::9, 1] = np.pi / 2
    angles[1::9, 1] = -np.pi / 2
    R = lie.euler_zyx_to_rotation(angles[:, 0], angles[:, 1], angles[:, 2])
    batch = lie.rotation_to_euler_zyx(R)
    one = np.array([lie.rotation_to_euler_zyx(r) for r in R])
    np.testing.assert_array_max_ulp(one, batch, maxulp=2)
    np.testing.assert_allclose(lie.euler_zyx_to_rotation(*one.T), R, rtol=0, atol=1e-15)
    ok = np.abs(np.abs(batch[:, 1]) - np.pi / 2) > 1e-3     # tan(pitch) blows up at the lock
    E = euler_rate_matrix(batch[ok])
    np.testing.assert_array_equal(np.array([euler_rate_matrix(a) for a in batch[ok]]), E)

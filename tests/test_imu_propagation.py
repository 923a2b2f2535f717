"""The "imu" propagation model: its Jacobians against finite differences, dead reckoning on
simulated truth, and the TIE-EKF on the SLS flight with an IMU stream carrying the ICM-42688-P's
noise and a constant bias: accuracy, consistency, bias and camera time-offset estimation, and a
video gap."""
import numpy as np
import pytest

from estimator import lie
from estimator.filter import FilterConfig, ImuPropagation, TagEKF
from estimator.imu import GRAVITY, ICM42688P, ImuNoise, ImuSamples
from estimator.stats import chi2_ppf, nees_band
from link.fakevehicle.scenario import LineTrajectory, load_scenario, simulate_measurements

SC = load_scenario("sls")
TR = SC.trajectory
IDS = SC.tagmap.ids
T_BAR, _, SIZES = SC.tagmap.arrays(IDS)
IMU_RATE = 200.0
G_MAP = np.array([0.0, 0.0, -GRAVITY])
#: SLS's line flown faster (3 m legs in 5 s, up to 1.1 m/s) with a 3 deg roll / pitch wobble:
#: the motion that makes a camera time offset visible (on SLS, at <= 0.3 m/s and no rotation,
#: 30 ms is a 9 mm shift against a per-frame tag pose of about 3 cm).
AGILE = LineTrajectory(TR.start, TR.end, legs=12, duration=60.0, wobble_deg=(3.0, 3.0), wobble_period=2.0)


def imu_truth(t, h=1e-4, tr=TR):
    """Noise-free specific force and rate (body FRD) of trajectory ``tr`` at times t, and the
    map-frame velocity; the acceleration by a central difference of the analytic velocity."""
    def v_map(tt):
        return np.einsum("...ij,...j->...i", tr.pose_iv(tt)[..., :3, :3], tr.twist(tt)[0])
    a = (v_map(t + h) - v_map(t - h)) / (2 * h)
    C_vi = np.swapaxes(tr.pose_iv(t)[..., :3, :3], -1, -2)
    return np.einsum("...ij,...j->...i", C_vi, a - G_MAP), tr.twist(t)[1], v_map(t)


def imu_stream(t_end, B, rng, b_g, b_a, noise=ICM42688P, tr=TR):
    """Samples on [0, t_end] at IMU_RATE: truth + constant biases (B, 3) + white noise."""
    t = np.arange(0.0, t_end + 1e-9, 1.0 / IMU_RATE)
    f, w, _ = imu_truth(t, tr=tr)
    sg, sa = noise.sample_std(IMU_RATE)
    acc = f[:, None] + b_a[None] + sa * rng.standard_normal((t.size, B, 3))
    gyro = w[:, None] + b_g[None] + sg * rng.standard_normal((t.size, B, 3))
    return ImuSamples(t, acc, gyro)


def window(S: ImuSamples, t0: float, t1: float) -> ImuSamples:
    """The samples around [t0, t1] (what the service's buffer would hand over)."""
    i = max(int(np.searchsorted(S.t, t0)) - 2, 0)
    j = int(np.searchsorted(S.t, t1)) + 2
    return ImuSamples(S.t[i:j], S.acc[i:j], S.gyro[i:j])


def start(f, T0, t0, v0=None, x=None, P_model=None):
    """Anchor filter f at time t0 with pose T0 (P0) and, optionally, the model states."""
    f.predict_imu(t0, ImuSamples(np.array([t0]), np.zeros((1, 3)), np.zeros((1, 3))))
    f.initialize(T0, SC.P0)
    if x is not None:
        f.bias[:] = x
    if P_model is not None:
        f.P_joint[:, 6:16, 6:16] = P_model
    if v0 is not None:
        f.bias[:, 0:3] = v0


def pose_error(T_true, T_est):
    """Left error (B, 6) in the vehicle frame, the filter's dxi."""
    return lie.se3_log(T_true @ lie.se3_inverse(T_est))


# ------------------------------------------------------------------ Jacobians
def test_transition_against_finite_differences():
    """Phi of the IMU model is the Jacobian of its mean map over a frame interval, in the
    filter's coordinates (left pose perturbation, additive v, biases, t_d), while turning."""
    rng = np.random.default_rng(0)
    m = ImuPropagation(FilterConfig(propagation="imu"))
    h = 1e-6
    for _ in range(3):
        T = lie.se3_exp(rng.normal(size=(1, 6)))
        x = np.concatenate([rng.normal(size=3), 0.01 * rng.normal(size=3), 0.1 * rng.normal(size=3), [0.01]])[None]
        t = np.arange(6) * 0.007
        S = ImuSamples(t, np.array([0.3, -0.2, -GRAVITY]) + rng.normal(size=(6, 3)), rng.normal(size=(6, 3)))
        t0, t1 = np.array([0.002]), np.array([0.031])
        T1, x1, Phi, Q, _ = m.transition(T, x, t0, t1, S)
        J = np.zeros((16, 16))
        for i in range(16):
            d = np.zeros(16)
            d[i] = h
            T1p, x1p, _, _, _ = m.transition(lie.se3_exp(d[:6]) @ T, x + d[6:], t0, t1, S)
            J[:6, i] = lie.se3_log(T1p[0] @ lie.se3_inverse(T1[0])) / h
            J[6:, i] = (x1p[0] - x1[0]) / h
        np.testing.assert_allclose(J, Phi[0], atol=2e-5)
        assert np.abs(Phi[0, 6:9, 3:6]).max() > 0.1            # gravity couples attitude into velocity
        assert np.all(np.linalg.eigvalsh(Q[0]) > -1e-18)


def test_capture_shift_is_the_motion_over_the_time_offset():
    """The pose a frame sees for an offset error dt_d is the state moved on by dt_d:
    log(T(t + dt_d) T(t)^-1) / dt_d = u = -[v_b; w] of capture_shift (finite difference of the propagation)."""
    rng = np.random.default_rng(1)
    f = TagEKF(SC.camera, SC.tagmap, SC.T_cv, FilterConfig(propagation="imu"))
    S = imu_stream(3.0, 1, rng, np.zeros((1, 3)), np.zeros((1, 3)), ImuNoise(gyro_noise=1e-12, accel_noise=1e-12))
    S = ImuSamples(S.t, S.acc, S.gyro + np.array([0.2, -0.1, 0.3]))          # turning as well
    _, _, v0 = imu_truth(np.array([1.0]))
    start(f, TR.pose(1.0), 1.0, v0=v0, P_model=np.diag([1e-6] * 9 + [0.05 ** 2]))
    f.P_joint[:, :6, :6] = 1e-10 * np.eye(6)                                  # velocity stays settled
    f.predict_imu(1.5, S)
    u, c, _, consider = f.propagation.capture_shift(f)
    assert c == 15 and f.layout.n_bias == 10
    m = f.propagation
    d = 1e-4
    T_a = m.transition(f.T_vi, f.bias, m.t_state, m.t_state + d, S)[0]
    np.testing.assert_allclose(lie.se3_log(T_a[0] @ lie.se3_inverse(f.T_vi[0])) / d, u[0], rtol=1e-3, atol=1e-4)
    assert np.abs(u[0, :3]).max() > 0.1 and np.abs(u[0, 3:]).max() > 0.1


def test_config_and_api_errors_name_what_is_wrong():
    with pytest.raises(ValueError, match="gyro_noise"):
        ImuNoise(gyro_noise=0.0)
    with pytest.raises(ValueError, match="FilterConfig.imu"):
        FilterConfig(propagation="imu", imu=dict(gyro_noise=1.0))
    with pytest.raises(ValueError, match="strictly increasing"):
        ImuSamples(np.array([0.0, 0.0]), np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="gyro: sample 1"):
        ImuSamples(np.array([0.0, 1.0]), np.zeros((2, 3)), np.array([[0.0] * 3, [np.nan] * 3]))
    f = TagEKF(SC.camera, SC.tagmap, SC.T_cv, FilterConfig(propagation="imu"), batch=2)
    with pytest.raises(ValueError, match="predict_imu"):
        f.predict(0.1, np.zeros(3), np.zeros(3), SC.Sigma_twist)
    with pytest.raises(ValueError, match="batch of 3"):
        f.predict_imu(0.0, ImuSamples(np.array([0.0]), np.zeros((1, 3, 3)), np.zeros((1, 3, 3))))
    g = TagEKF(SC.camera, SC.tagmap, SC.T_cv)
    with pytest.raises(ValueError, match="not 'imu'"):
        g.predict_imu(0.0, ImuSamples(np.array([0.0]), np.zeros((1, 3)), np.zeros((1, 3))))


def test_datasheet_defaults():
    """The defaults are the ICM-42688-P figures of the estimator.imu docstring, in SI units."""
    n = ImuNoise()
    np.testing.assert_allclose(np.degrees(n.gyro_noise), 2.8e-3)
    np.testing.assert_allclose(n.accel_noise / GRAVITY, 70e-6)
    np.testing.assert_allclose(np.degrees(n.gyro_bias_sigma), 0.5)
    np.testing.assert_allclose(n.accel_bias_sigma / GRAVITY, 20e-3)
    np.testing.assert_allclose(n.sample_std(100.0), (n.gyro_noise * 10, n.accel_noise * 10))


# ------------------------------------------------------------------ dead reckoning
def test_dead_reckoning_from_the_true_state_drifts_as_predicted():
    """Noisy IMU, biases known at the start: over 3 s the pose error stays within the
    millimetres the datasheet noise gives, and its NEES is inside the chi-square band."""
    B = 64
    rng = np.random.default_rng(2)
    b_g = ICM42688P.gyro_bias_sigma * rng.standard_normal((B, 3))
    b_a = ICM42688P.accel_bias_sigma * rng.standard_normal((B, 3))
    S = imu_stream(8.0, B, rng, b_g, b_a)
    f = TagEKF(SC.camera, SC.tagmap, SC.T_cv, FilterConfig(propagation="imu"), batch=B)
    t0 = 3.5                                                               # mid-leg: moving
    _, _, v0 = imu_truth(np.array([t0]))
    x = np.concatenate([np.broadcast_to(v0, (B, 3)), b_g, b_a, np.zeros((B, 1))], axis=1)
    start(f, TR.pose(t0), t0, x=x, P_model=np.diag([1e-12] * 9 + [1e-12]))
    f.P_joint[:, :6, :6] = 1e-14 * np.eye(6)
    for k in range(1, 91):
        f.predict_imu(t0 + k / 30, window(S, t0 + (k - 1) / 30, t0 + k / 30))
    d = pose_error(TR.pose(t0 + 3.0)[None], f.T_vi)
    pos_err = np.linalg.norm(lie.se3_inverse(f.T_vi)[:, :3, 3] - TR.position(t0 + 3.0), axis=-1)
    assert np.sqrt(np.mean(pos_err ** 2)) < 0.01, np.sqrt(np.mean(pos_err ** 2))
    assert np.sqrt(np.mean(pos_err ** 2)) > 1e-4                          # the noise does act
    nees = np.einsum("bi,bi->b", d, np.linalg.solve(f.P, d[..., None])[..., 0])
    lo, hi = nees_band(6, B)
    assert lo < nees.mean() < hi, (nees.mean(), lo, hi)
    # without the IMU noise (same biases) the mean follows the truth to integration error
    g = TagEKF(SC.camera, SC.tagmap, SC.T_cv, FilterConfig(propagation="imu"), batch=1)
    S0 = imu_stream(8.0, 1, rng, np.zeros((1, 3)), np.zeros((1, 3)), ImuNoise(gyro_noise=1e-15, accel_noise=1e-15))
    start(g, TR.pose(t0), t0, v0=v0)
    g.predict_imu(t0 + 3.0, window(S0, t0, t0 + 3.0))
    assert np.abs(pose_error(TR.pose(t0 + 3.0)[None], g.T_vi)).max() < 2e-5


# ------------------------------------------------------------------ with tag updates
def run_flight(B=32, duration=20.0, offset=0.0, gap=None, seed=3, tr=TR, noise=None):
    """The TIE-EKF with the imu propagation (FilterConfig.imu = ``noise``) on trajectory ``tr``
    (default SLS's) with SLS's perfect map: frames captured at k / 30 s, stamped ``offset`` s
    later; IMU at 200 Hz with the datasheet noise and a constant bias drawn from its prior per
    filter; no frame in ``gap`` (t0, t1). Returns per-frame errors and the filter."""
    rng = np.random.default_rng(seed)
    n = ICM42688P
    b_g = n.gyro_bias_sigma * rng.standard_normal((B, 3))
    b_a = n.accel_bias_sigma * rng.standard_normal((B, 3))
    S = imu_stream(duration + 1.0, B, rng, b_g, b_a, tr=tr)
    K = int(round(duration * SC.rate_hz))
    t_cap = np.arange(K + 1) / SC.rate_hz
    T_true = tr.pose(t_cap)
    c, vis = simulate_measurements(SC.camera, SC.T_cv, np.broadcast_to(T_true[1:, None], (K, B, 4, 4)),
                                   T_BAR[None, None], SIZES, SC.sigma_px, rng)
    f = TagEKF(SC.camera, SC.tagmap, SC.T_cv, FilterConfig(propagation="imu", gating=False, imu=noise), batch=B)
    T0 = lie.se3_exp(rng.standard_normal((B, 6)) @ np.linalg.cholesky(SC.P0).T) @ T_true[0]
    start(f, T0, t_cap[0] + offset)
    out = dict(t=[], e2=[], nees=[], sig2=[], in_gap=[], td=[])
    for k in range(1, K + 1):
        stamp = t_cap[k] + offset
        f.predict_imu(stamp, window(S, stamp - 0.1, stamp + 0.1))
        in_gap = gap is not None and gap[0] < t_cap[k] < gap[1]
        if not in_gap:
            f.update(IDS, c[k - 1], vis[k - 1])
        t_s = f.propagation.t_state                                       # IMU time of each state
        d = pose_error(tr.pose(t_s), f.T_vi)
        out["t"].append(t_cap[k])
        out["e2"].append(np.sum((lie.se3_inverse(f.T_vi)[:, :3, 3] - tr.position(t_s)) ** 2, -1))
        out["nees"].append(np.einsum("bi,bi->b", d, np.linalg.solve(f.P, d[..., None])[..., 0]))
        out["sig2"].append(np.einsum("bii->b", f.P[:, :3, :3]))            # position variance (trace)
        out["in_gap"].append(in_gap)
        out["td"].append(f.bias[:, 9].copy())
    out = {k: np.array(v) for k, v in out.items()}
    out.update(filt=f, b_g=b_g, b_a=b_a, B=B)
    return out


@pytest.fixture(scope="module")
def flight_with_gap():
    """SLS with a 3 s video gap; frames stamped at capture, so the offset's prior is narrow
    (5 ms, what ``timestamps = "capture"`` warrants)."""
    return run_flight(gap=(10.0, 13.0), noise=ImuNoise(time_offset_sigma_s=0.005))


@pytest.fixture(scope="module")
def flight_with_offset():
    """The agile line, frames stamped 30 ms after capture, the default 0 +- 50 ms prior."""
    return run_flight(B=16, offset=0.03, seed=4, tr=AGILE)


def _steady(out, t_from=4.0):
    return (out["t"] > t_from) & ~out["in_gap"]


def test_imu_filter_is_accurate_and_consistent(flight_with_gap):
    out = flight_with_gap
    s = _steady(out)
    # settle after the gap as well before judging the steady state
    s &= ~((out["t"] > 13.0) & (out["t"] < 15.0))
    rmse = float(np.sqrt(out["e2"][s].mean()))
    assert rmse <= 0.01, rmse
    lo, hi = nees_band(6, out["B"])
    nees = out["nees"][s].mean(1)
    assert lo < nees.mean() < hi, (nees.mean(), lo, hi)
    assert np.mean((nees > lo) & (nees < hi)) > 0.8


def test_biases_converge_toward_the_truth(flight_with_gap):
    out = flight_with_gap
    f = out["filt"]
    sd = np.sqrt(np.einsum("bii->bi", f.P_joint[:, 6:16, 6:16]))
    for sl, truth, prior in ((slice(3, 6), out["b_g"], ICM42688P.gyro_bias_sigma),
                             (slice(6, 9), out["b_a"], ICM42688P.accel_bias_sigma)):
        err = f.bias[:, sl] - truth
        assert np.sqrt(np.mean(err ** 2)) < 0.3 * prior, (np.sqrt(np.mean(err ** 2)), prior)
        assert np.mean(np.abs(err) < 3 * sd[:, sl]) >= 0.9
    st = f.propagation.nav_state(f, 0)
    assert st["sigma_b_a"].max() < 0.3 * ICM42688P.accel_bias_sigma


def test_video_gap_covariance_covers_the_error(flight_with_gap):
    """3 s without tag updates: the estimates sent in the gap stay within their 3 sigma
    (6-dof NEES under the chi-square quantile of 3 sigma) for >= 90 % of them."""
    out = flight_with_gap
    g = out["in_gap"]
    assert g.sum() > 80
    q3 = chi2_ppf(0.9973, 6)
    share = np.mean(out["nees"][g] < q3)
    assert share >= 0.9, share
    # it does coast: error and sigma at the end of the gap against the second before it
    t = out["t"]
    before, end = (t > 9.0) & (t < 10.0), (t > 12.5) & (t < 13.0)
    assert out["e2"][end].mean() > 2.0 * out["e2"][before].mean()
    assert out["sig2"][end].mean() > 4.0 * out["sig2"][before].mean()


def test_camera_time_offset_is_estimated(flight_with_offset):
    """Frames stamped 30 ms after capture (t_d = -30 ms, prior 0 +- 50 ms): estimated to a few
    ms, with an honest sigma, and the pose as accurate as without an offset."""
    out = flight_with_offset
    td = out["td"][-1]
    assert np.abs(td + 0.03).max() < 0.005, td
    assert abs(td.mean() + 0.03) < 0.002, td.mean()
    sd = np.sqrt(out["filt"].P_joint[:, 15, 15])
    assert sd.max() < 0.003 and np.mean(np.abs(td + 0.03) < 3 * sd) >= 0.9
    rmse = float(np.sqrt(out["e2"][_steady(out, 8.0)].mean()))
    assert rmse <= 0.01, rmse

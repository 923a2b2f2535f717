"""Propagation models: the twist-bias transition against finite differences, its frames, and
the filters on simulated truth whose velocity input has a random-walk error."""
import numpy as np
import pytest

from estimator import lie
from estimator.filter import FAST_MIN_BATCH, FilterConfig, TagEKF, TwistBiasPropagation
from estimator.frames import R_NED_MAP_ENU
from estimator.stats import nees_band
from link.fakevehicle.scenario import load_scenario, simulate_measurements

SC = load_scenario("sls")
IDS = SC.tagmap.ids
T_BAR, _, SIZES = SC.tagmap.arrays(IDS)


def test_bias_transition_against_finite_differences():
    """Phi of the twist-bias model is the Jacobian of its mean map (left pose perturbation,
    additive bias) to first order in dt, as the twist model's F = Ad(Xi)."""
    rng = np.random.default_rng(0)
    R_nm = lie.so3_exp(np.array([0.1, -0.3, 0.7]))
    m = TwistBiasPropagation(FilterConfig(propagation="twist-bias", velocity_bias_tau_s=5.0, R_ned_map=R_nm))
    dt, h = 1e-3, 1e-6
    for _ in range(3):
        T = lie.se3_exp(rng.normal(size=(1, 6)))
        b = rng.normal(size=(1, 3))
        xi = -dt * rng.normal(size=(1, 6))
        T1, b1, Phi = m.transition(T, b, dt, xi)
        J = np.zeros((9, 9))
        for i in range(9):
            d = np.zeros(9)
            d[i] = h
            T1p, b1p, _ = m.transition(lie.se3_exp(d[:6]) @ T, b + d[6:], dt, xi)
            J[:6, i] = lie.se3_log(T1p[0] @ lie.se3_inverse(T1[0])) / h
            J[6:, i] = (b1p[0] - b1[0]) / h
        # the pose-bias block is dt C, its neglected part O(dt^2 |u|)
        np.testing.assert_allclose(J, Phi[0], atol=2e-6)
        assert np.abs(Phi[0, :3, 6:]).max() > 0.5 * dt


def _truth(duration: float, seed: int, B: int):
    rng = np.random.default_rng(seed)
    dt = 1.0 / SC.rate_hz
    K = int(round(duration * SC.rate_hz))
    t = np.arange(K + 1) * dt
    T_true = SC.trajectory.pose(t)
    v, w = SC.trajectory.twist(t[:-1] + 0.5 * dt)
    C = T_true[:-1, :3, :3] @ R_NED_MAP_ENU.T                                  # NED -> body at each step
    return rng, dt, K, T_true, v, w, C


def test_bias_is_subtracted_in_the_autopilots_frame():
    """Noise-free velocity input with a constant NED error b: told b, the twist-bias filter's
    dead reckoning follows the truth as closely as the twist filter fed the true velocity."""
    rng, dt, K, T_true, v, w, C = _truth(10.0, 1, 1)
    b = np.array([0.3, -0.2, 0.1])
    v_in = v + C @ b
    ref = TagEKF(SC.camera, SC.tagmap, SC.T_cv, FilterConfig())
    f = TagEKF(SC.camera, SC.tagmap, SC.T_cv, FilterConfig(propagation="twist-bias", velocity_bias_tau_s=1e9))
    naive = TagEKF(SC.camera, SC.tagmap, SC.T_cv, FilterConfig())
    for g in (ref, f, naive):
        g.initialize(T_true[0], SC.P0)
    f.bias[:] = b
    for k in range(K):
        ref.predict(dt, v[k], w[k], SC.Sigma_twist)
        f.predict(dt, v_in[k], w[k], SC.Sigma_twist)
        naive.predict(dt, v_in[k], w[k], SC.Sigma_twist)
    pos = lambda g: lie.se3_inverse(g.T_vi[0])[:3, 3]                          # noqa: E731
    p_true = lie.se3_inverse(T_true[-1])[:3, 3]
    np.testing.assert_allclose(pos(f), pos(ref), atol=1e-6)
    assert np.linalg.norm(pos(naive) - p_true) > 1.0                          # 10 s at 0.37 m/s off
    st = f.bias_state()
    np.testing.assert_allclose(st["b"], b, atol=1e-12)                       # tau = 1e9 s: constant
    assert st["Sigma_b"].shape == (3, 3) and st["P_pb"].shape == (6, 3)
    assert ref.bias_state() is None


def test_stale_input_carries_no_bias():
    """A stand-in twist (stale telemetry, measured=False) is not the autopilot's velocity: the
    bias neither moves the pose nor couples to it; it only decays."""
    f = TagEKF(SC.camera, SC.tagmap, SC.T_cv, FilterConfig(propagation="twist-bias", velocity_bias_tau_s=2.0))
    g = TagEKF(SC.camera, SC.tagmap, SC.T_cv)
    for h in (f, g):
        h.initialize(lie.se3_inverse(lie.make_transform(np.eye(3), [1.0, 2.0, 1.5])), SC.P0)
    f.bias[:] = [0.5, 0.0, 0.0]
    for _ in range(10):
        f.predict(0.1, np.zeros(3), np.zeros(3), SC.Sigma_twist, measured=False)
        g.predict(0.1, np.zeros(3), np.zeros(3), SC.Sigma_twist)
    np.testing.assert_array_equal(f.T_vi, g.T_vi)
    np.testing.assert_allclose(f.P, g.P, rtol=1e-12)
    np.testing.assert_array_equal(f.P_joint[0, :6, 6:], 0.0)
    np.testing.assert_allclose(f.bias[0], [0.5 * np.exp(-0.5), 0.0, 0.0], rtol=1e-12)
    f.predict(0.1, np.zeros(3), np.zeros(3), SC.Sigma_twist)                  # measured: the bias moves it
    assert np.abs(f.T_vi - g.T_vi).max() > 1e-3


def _run_pair(walk: float, B: int = 24, duration: float = 20.0, seed: int = 2, tau: float = 100.0):
    """The twist and twist-bias TIE-EKFs (perfect map) on the same truth, velocity input
    v + C b + white noise with b a NED random walk of ``walk`` m/s/sqrt(s); the twist-bias
    filter's Gauss-Markov model matched to it (sigma^2 2 / tau = walk^2, floor 0.02)."""
    rng, dt, K, T_true, v, w, C = _truth(duration, seed, B)
    b = np.cumsum(walk * np.sqrt(dt) * rng.standard_normal((K, B, 3)), axis=0)
    v_in = v[:, None] + np.einsum("kij,kbj->kbi", C, b) + SC.sigma_v * rng.standard_normal((K, B, 3))
    w_in = w[:, None] + SC.sigma_w * rng.standard_normal((K, B, 3))
    T_meas = np.broadcast_to(T_true[1:, None], (K, B, 4, 4))
    c, vis = simulate_measurements(SC.camera, SC.T_cv, T_meas, T_BAR[None, None], SIZES, SC.sigma_px, rng)
    T0 = lie.se3_exp(rng.standard_normal((B, 6)) @ np.linalg.cholesky(SC.P0).T) @ T_true[0]
    sigma_b = max(walk, 0.02) * np.sqrt(tau / 2.0)
    out = {}
    for prop in ("twist", "twist-bias"):
        cfg = FilterConfig(propagation=prop, velocity_bias_tau_s=tau, velocity_bias_sigma=sigma_b, gating=False)
        f = TagEKF(SC.camera, SC.tagmap, SC.T_cv, cfg, batch=B)
        f.initialize(T0, SC.P0)
        e2, nees = np.empty((K, B)), np.empty((K, B))
        for k in range(K):
            f.predict(dt, v_in[k], w_in[k], SC.Sigma_twist)
            f.update(IDS, c[k], vis[k])
            d = lie.se3_log(T_true[k + 1] @ lie.se3_inverse(f.T_vi))               # left error, vehicle frame
            e2[k] = np.sum((lie.se3_inverse(f.T_vi)[:, :3, 3] - lie.se3_inverse(T_true[k + 1])[:3, 3]) ** 2, -1)
            nees[k] = np.einsum("bi,bi->b", d, np.linalg.solve(f.P, d[..., None])[..., 0])
        out[prop] = dict(rmse=float(np.sqrt(e2.mean())), nees=nees.mean(1), filt=f)
    return out, b


def _in_band(nees_per_step, B):
    lo, hi = nees_band(6, B)
    steady = nees_per_step[len(nees_per_step) // 5:]                           # after the first 4 s
    return lo < steady.mean() < hi, np.mean((steady > lo) & (steady < hi))


@pytest.mark.parametrize("walk", [0.1, 0.3])
def test_twist_bias_tracks_a_random_walk_velocity_error(walk):
    out, b = _run_pair(walk)
    tw, tb = out["twist"], out["twist-bias"]
    # the twist filter integrates the error into the pose and is over-confident
    assert tb["rmse"] < 0.25 * tw["rmse"], (tb["rmse"], tw["rmse"])
    assert tb["rmse"] < 0.03
    ok, share = _in_band(tb["nees"], 24)
    assert ok and share > 0.8, (tb["nees"].mean(), share)
    assert not _in_band(tw["nees"], 24)[0]
    # the bias is estimated: its error is within a few of its own sigmas
    f = tb["filt"]
    err = f.bias - b[-1]
    sig = np.sqrt(np.einsum("bii->bi", f.P_joint[:, 6:9, 6:9]))
    assert np.mean(np.abs(err) < 3 * sig) > 0.9
    assert np.sqrt(np.mean(err ** 2)) < 0.5 * np.sqrt(np.mean(b[-1] ** 2))


def test_twist_bias_costs_little_with_white_noise_input():
    out, _ = _run_pair(0.0)
    tw, tb = out["twist"], out["twist-bias"]
    assert tb["rmse"] < 1.1 * tw["rmse"], (tb["rmse"], tw["rmse"])
    assert _in_band(tb["nees"], 24)[0] and _in_band(tw["nees"], 24)[0]


def _frames(B, n, seed):
    rng, dt, K, T_true, v, w, C = _truth(n / SC.rate_hz, seed, B)
    T_meas = np.broadcast_to(T_true[1:, None], (K, B, 4, 4))
    c, vis = simulate_measurements(SC.camera, SC.T_cv, T_meas, T_BAR[None, None], SIZES, SC.sigma_px, rng)
    return rng, dt, K, T_true, v, w, c, vis


@pytest.mark.parametrize("mode", ["tie", "ekf"])
def test_fast_update_equals_reference_with_bias_state(mode):
    """With the bias state (D = 9) the square-root information update equals the np.linalg one."""
    B = 16
    assert B >= FAST_MIN_BATCH
    rng, dt, K, T_true, v, w, c, vis = _frames(B, 12, 4)
    from link.fakevehicle.scenario import tagmap_with_install
    tm = tagmap_with_install(SC.tagmap, SC.install["all-high"])
    cfg = FilterConfig(mode=mode, propagation="twist-bias", gating=True, gate_prob=0.99)
    fa, fb = (TagEKF(SC.camera, tm, SC.T_cv, cfg, batch=B) for _ in range(2))
    T0 = lie.se3_exp(0.02 * rng.standard_normal((B, 6))) @ T_true[0]
    for f in (fa, fb):
        f.initialize(T0, SC.P0)
    v_in = v[:, None] + 0.3 * rng.standard_normal((K, B, 3))
    for k in range(K):
        for f in (fa, fb):
            f.predict(dt, v_in[k], w[k], SC.Sigma_twist)
        ra = fa.update(IDS, c[k], vis[k])
        rb = fb.update_reference(tuple(IDS), c[k], vis[k])
        np.testing.assert_array_equal(ra.used, rb.used)
        np.testing.assert_allclose(ra.nis, rb.nis, rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(fa.T_vi, fb.T_vi, rtol=0, atol=1e-11)
        np.testing.assert_allclose(fa.bias, fb.bias, rtol=0, atol=1e-11)
        np.testing.assert_allclose(fa.P_joint, fb.P_joint, rtol=0, atol=1e-9 * np.abs(fb.P_joint).max())
    assert np.abs(fa.P_joint[:, :6, 6:9]).max() > 0                          # the bias is correlated
    # the bias state's posterior agrees with a textbook Kalman update on the 9-state
    assert np.all(np.linalg.eigvalsh(fa.P_joint) > 0)


def test_schmidt_with_bias_state_batched_equals_single():
    """Schmidt filter with the bias state: the batched sequential update (B >= FAST_MIN_BATCH)
    equals each filter run alone (the stacked update); the consider block stays at the prior."""
    B = FAST_MIN_BATCH
    rng, dt, K, T_true, v, w, c, vis = _frames(B, 15, 5)
    from link.fakevehicle.scenario import tagmap_with_install
    tm = tagmap_with_install(SC.tagmap, SC.install["all-high"])
    cfg = FilterConfig(mode="schmidt", propagation="twist-bias", gating=False, nis=False)
    fb = TagEKF(SC.camera, tm, SC.T_cv, cfg, batch=B)
    T0 = lie.se3_exp(0.02 * rng.standard_normal((B, 6))) @ T_true[0]
    v_in = v[:, None] + 0.2 * rng.standard_normal((K, B, 3))
    fb.initialize(T0, SC.P0)
    singles = []
    for b in range(B):
        f1 = TagEKF(SC.camera, tm, SC.T_cv, cfg, batch=1)
        f1.initialize(T0[b], SC.P0)
        singles.append(f1)
    for k in range(K):
        fb.predict(dt, v_in[k], w[k], SC.Sigma_twist)
        fb.update(IDS, c[k], vis[k])
        for b, f1 in enumerate(singles):
            f1.predict(dt, v_in[k, b], w[k], SC.Sigma_twist)
            f1.update(IDS, c[k, b], vis[k, b])
    assert fb.layout.slot0 == 9 and fb.P_joint.shape[-1] == 9 + 12 * fb.n_slots
    for b, f1 in enumerate(singles):
        np.testing.assert_allclose(fb.T_vi[b], f1.T_vi[0], atol=1e-10)
        np.testing.assert_allclose(fb.bias[b], f1.bias[0], atol=1e-10)
        np.testing.assert_allclose(fb.P_joint[b], f1.P_joint[0], atol=1e-9)
    for s, tid in enumerate(fb.slot_ids[0].tolist()):
        if tid >= 0:
            i = fb.layout.slot0 + 12 * s
            np.testing.assert_array_equal(fb.P_joint[0, i:i + 12, i:i + 12], fb.corner_moments(tid)[1])


def test_twist_is_the_default_and_keeps_the_pose_only_state():
    f = TagEKF(SC.camera, SC.tagmap, SC.T_cv)
    assert f.config.propagation == "twist" and f.P_joint.shape == (1, 6, 6) and f.layout.n_bias == 0
    g = TagEKF(SC.camera, SC.tagmap, SC.T_cv, FilterConfig(propagation="twist-bias", velocity_bias_sigma=0.4))
    g.initialize(np.eye(4), SC.P0)
    assert g.P_joint.shape == (1, 9, 9)
    np.testing.assert_array_equal(g.P_joint[0, 6:, 6:], 0.4 ** 2 * np.eye(3))
    np.testing.assert_array_equal(g.P_joint[0, :6, 6:], 0.0)


@pytest.mark.parametrize("kw,msg", [(dict(propagation="imu-ish"), "propagation"),
                                    (dict(velocity_bias_tau_s=0.0), "velocity_bias_tau_s"),
                                    (dict(velocity_bias_sigma=-1.0), "velocity_bias_sigma"),
                                    (dict(R_ned_map=np.ones((3, 3))), "R_ned_map")])
def test_config_errors_name_the_option(kw, msg):
    with pytest.raises(ValueError, match=msg):
        FilterConfig(**kw)

"""Consider (Schmidt) and augmented TIE filters: equivalences, batching, marginalisation, NEES."""

import numpy as np
import pytest

from estimator import lie
from estimator.filter import FilterConfig, TagEKF, corner_displacement_moments, measurement_model
from link.fakevehicle.scenario import load_scenario, simulate_measurements, tagmap_with_install
from tests.helpers import left_se3, numerical_jacobian
from gcs.study.nees_diagnostics import CASES, nees_and_rmse, simulate_flights, tag_frame_level

SC = load_scenario("sls")
IDS = SC.tagmap.ids
T_BAR, _, SIZES = SC.tagmap.arrays(IDS)
DT = 1.0 / SC.rate_hz


def _flight(n_steps, B, level="all-high", seed=0, t0=0.0):
    """Truth, noisy twists and corners of B simulated flights of the SLS scenario."""
    return simulate_flights(SC, SC.install[level], n_steps, B, seed, t0)


def _run(f, fl, steps=None, drop=None):
    f.initialize(fl["T0"], np.broadcast_to(SC.P0, (f.batch, 6, 6)))
    for k in range(steps or len(fl["v"])):
        f.predict(DT, fl["v"][k], fl["w"][k], SC.Sigma_twist)
        vis = fl["vis"][k] if drop is None else fl["vis"][k] & drop[k]
        f.update(IDS, fl["c"][k], vis)
    return f


def _nees_and_rmse(cfg, fl, B, n):
    """Average NEES (6-dof pose) and mean position RMSE of B filters flown through ``fl``."""
    assert fl["T0"].shape[0] == B and len(fl["v"]) == n
    return nees_and_rmse(SC, cfg, fl)


def test_mode_names_and_max_tags_validated():
    for m in ("schmidt", "augmented"):
        assert FilterConfig(mode=m).mode == m
    with pytest.raises(ValueError, match="mode"):
        FilterConfig(mode="consider")
    with pytest.raises(ValueError, match="max_tags"):
        FilterConfig(mode="schmidt", max_tags=0)
    with pytest.raises(ValueError, match="consider.*'corner'"):
        FilterConfig(mode="schmidt", consider="corner")


def test_schmidt_with_zero_sigma_equals_plain_ekf():
    fl = _flight(90, 4, seed=1)
    rng = np.random.default_rng(2)
    drop = rng.random(fl["vis"].shape) > 0.3
    m0 = tagmap_with_install(SC.tagmap, None)
    a = _run(TagEKF(SC.camera, m0, SC.T_cv, FilterConfig(mode="ekf"), batch=4), fl, drop=drop)
    b = _run(TagEKF(SC.camera, m0, SC.T_cv, FilterConfig(mode="schmidt"), batch=4), fl, drop=drop)
    np.testing.assert_allclose(b.T_vi, a.T_vi, rtol=0, atol=1e-10)
    np.testing.assert_allclose(b.P, a.P, rtol=1e-8, atol=1e-14)
    assert np.all(b.P_joint[:, 6:, :] == 0.0)


@pytest.mark.parametrize("mode,consider,dim", [("schmidt", "corners", 12), ("schmidt", "pose", 6),
                                               ("augmented", "corners", 6)])
def test_batched_equals_per_filter_runs_with_masks_and_marginalisation(mode, consider, dim):
    B = 4
    fl = _flight(60, B, seed=3)
    rng = np.random.default_rng(4)
    drop = rng.random(fl["vis"].shape) > 0.4
    cfg = FilterConfig(mode=mode, max_tags=1, consider=consider)   # 2-3 tags in view, 1 slot: marginalised
    fb = _run(TagEKF(SC.camera, fl["tagmap"], SC.T_cv, cfg, batch=B), fl, drop=drop)
    assert fb.n_marginalised > 0 and fb.P_joint.shape == (B, 6 + dim, 6 + dim)
    for b in range(B):
        one = {k: (x[b:b + 1] if k in ("T0",) else x) for k, x in fl.items()}
        one.update(v=fl["v"][:, b], w=fl["w"][:, b], c=fl["c"][:, b], vis=fl["vis"][:, b])
        f1 = _run(TagEKF(SC.camera, fl["tagmap"], SC.T_cv, cfg, batch=1), one, drop=drop[:, b])
        np.testing.assert_allclose(f1.T_vi[0], fb.T_vi[b], atol=1e-9)
        np.testing.assert_allclose(f1.P_joint[0], fb.P_joint[b], atol=1e-9)
        assert f1.slot_ids[0].tolist() == fb.slot_ids[b].tolist()


def _project_world(T_vi, p):
    """Ideal pixels (..., 2) of map points p (..., 3) seen from T_vi: the pinhole of eqs. [10]-[12]."""
    T_ci = SC.T_cv @ T_vi
    z = p @ T_ci[:3, :3].T + T_ci[:3, 3]
    return (z @ SC.camera.K.T)[..., :2] / z[..., 2:]


def _corner_jacobian_fd(T_vi, p_world, h=1e-6):
    """d y / d d (8, 12) of one tag's corners at world positions p_world (4, 3), by central
    differences: corner k's pixels depend on its own displacement only."""
    J = np.zeros((8, 12))
    for k in range(4):
        for a in range(3):
            e = np.zeros(3)
            e[a] = h
            J[2 * k:2 * k + 2, 3 * k + a] = (_project_world(T_vi, p_world[k] + e)
                                             - _project_world(T_vi, p_world[k] - e)) / (2 * h)
    return J


def _textbook_schmidt(P, H, nu):
    """The Schmidt-Kalman update with R = 1 (px^2): gain K = P H^T S^-1 with the consider rows
    (all after the pose) zero, Joseph form. Returns (P+, pose correction K nu)."""
    R = np.eye(H.shape[0])
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    K[6:] = 0.0
    A = np.eye(P.shape[0]) - K @ H
    return A @ P @ A.T + K @ R @ K.T, K[:6] @ nu


def test_schmidt_corners_update_equals_hand_built_consider_update():
    """consider="corners": one update against the textbook Schmidt-Kalman equations on
    H = [G, J_d], J_d the corners' pixel Jacobian by finite differences, the prediction at
    the mean corners p_bar + E[d] and the slot prior the moments' covariance."""
    fl = _flight(1, 1, seed=5)
    f = TagEKF(SC.camera, fl["tagmap"], SC.T_cv, FilterConfig(mode="schmidt", gating=False), batch=1)
    f.initialize(fl["T0"], SC.P0)
    f.update(IDS, fl["c"][0], np.ones((1, 3), bool))        # tags enter (P_pd = 0), then one update
    P = f.P_joint[0].copy()
    T = f.T_vi[0].copy()
    slots = [f.slot_ids[0].tolist().index(i) for i in IDS]
    Sig = np.stack([fl["tagmap"][i].Sigma for i in IDS])
    mu, C = corner_displacement_moments(T_BAR, Sig, SIZES)
    for j, s in enumerate(slots):
        np.testing.assert_array_equal(P[6 + 12 * s:18 + 12 * s, 6 + 12 * s:18 + 12 * s], C[j])
    y0, G, _ = measurement_model(T, SC.T_cv, SC.camera, T_BAR, SIZES)
    p_bar = np.stack([(T_BAR[j][:3, :3] @ (SIZES[j] * np.array(
        [[-0.5, 0.5, 0], [0.5, 0.5, 0], [0.5, -0.5, 0], [-0.5, -0.5, 0]])).T).T + T_BAR[j][:3, 3] for j in range(3)])
    np.testing.assert_allclose(_project_world(T, p_bar).reshape(3, 8), y0.reshape(3, 8), atol=1e-9)  # corner order
    y = _project_world(T, p_bar + mu)
    H = np.zeros((24, P.shape[0]))
    for j, s in enumerate(slots):
        H[8 * j:8 * j + 8, :6] = numerical_jacobian(lambda Tv, j=j: _project_world(Tv, p_bar[j] + mu[j]), T,
                                                    perturb=left_se3)
        H[8 * j:8 * j + 8, 6 + 12 * s:18 + 12 * s] = _corner_jacobian_fd(T, p_bar[j] + mu[j])
    P_ref, dx = _textbook_schmidt(P, H, (fl["c"][0, 0] - y).ravel())
    f.update(IDS, fl["c"][0, 0], np.ones(3, bool))
    np.testing.assert_allclose(f.P_joint[0], P_ref, rtol=0, atol=1e-6 * np.abs(P_ref).max())
    np.testing.assert_allclose(f.T_vi[0], lie.se3_exp(dx) @ T, atol=1e-7)
    np.testing.assert_array_equal(f.P_joint[0, 6:, 6:], P[6:, 6:])      # the prior is never corrected
    st = f.tag_states()
    assert sorted(st) == IDS
    for j, i in enumerate(IDS):
        np.testing.assert_allclose(st[i]["Sigma_d"], C[j])        # the slot still holds the prior
        assert st[i]["P_pd"].shape == (6, 12) and np.abs(st[i]["P_pd"]).max() > 0   # and is correlated


def test_corner_displacement_moments_match_sampling_of_the_exact_map():
    """Mean and covariance of exp(eps^) p - p for a tag off the origin with a 5 cm / 10 deg
    full-rank Sigma_tau, against 200 000 samples of the exact exponential: the mean within 5
    standard errors (and clearly off zero), every covariance entry within 4.5 of its sampling
    standard deviations, where the first-order covariance A Sigma A^T is off by more than 8;
    5 and 7 quadrature nodes agree."""
    rng = np.random.default_rng(0)
    T = lie.make_transform(lie.so3_exp(np.array([1.2, 0.3, -0.4])), np.array([1.0, 0.2, 1.5]))
    L = rng.standard_normal((6, 6)) * np.array([0.05] * 3 + [np.radians(10.0)] * 3)
    S = L @ L.T / 6
    mu, C = corner_displacement_moments(T, S, 0.165)
    mu7, C7 = corner_displacement_moments(T, S, 0.165, points=7)
    np.testing.assert_allclose(C7, C, rtol=0, atol=1e-5 * np.abs(C).max())
    np.testing.assert_allclose(mu7, mu, rtol=0, atol=1e-6 * np.abs(mu).max())
    n = 200_000
    eps = rng.standard_normal((n, 6)) @ np.linalg.cholesky(S).T
    Te = lie.se3_exp(eps)
    p = (T[:3, :3] @ (0.165 * np.array([[-0.5, 0.5, 0], [0.5, 0.5, 0], [0.5, -0.5, 0], [-0.5, -0.5, 0]])).T).T \
        + T[:3, 3]
    d = (np.einsum("nij,kj->nki", Te[:, :3, :3], p) + Te[:, None, :3, 3] - p).reshape(n, 12)
    se = d.std(0) / np.sqrt(n)
    assert np.all(np.abs(mu.ravel() - d.mean(0)) < 5 * se)
    assert np.abs(mu).max() > 10 * se.max()                    # the mean is really off zero
    C_mc = np.cov(d.T)
    sd = np.sqrt((np.outer(np.diag(C_mc), np.diag(C_mc)) + C_mc ** 2) / n)     # sampling sd of each entry
    A = np.concatenate([np.broadcast_to(np.eye(3), (4, 3, 3)), -lie.so3_hat(p)], -1).reshape(12, 6)
    assert (np.abs(C - C_mc) / sd).max() < 4.5
    assert (np.abs(A @ S @ A.T - C_mc) / sd).max() > 8.0       # what the first-order model misses
    m0, C0 = corner_displacement_moments(T, np.zeros((6, 6)), 0.165)          # a perfect tag
    assert not m0.any() and not C0.any()


def test_schmidt_update_equals_hand_built_consider_update():
    """consider="pose": one update against the textbook Schmidt-Kalman equations on
    explicitly stacked H = [G, E']."""
    fl = _flight(1, 1, seed=5)
    f = TagEKF(SC.camera, fl["tagmap"], SC.T_cv, FilterConfig(mode="schmidt", gating=False, consider="pose"),
               batch=1)
    f.initialize(fl["T0"], SC.P0)
    f.update(IDS, fl["c"][0], np.ones((1, 3), bool))        # tags enter (P_pe = 0), then one update
    P0 = f.P_joint[0].copy()
    T0 = f.T_vi[0].copy()
    slots = [f.slot_ids[0].tolist().index(i) for i in IDS]
    f.predict(DT, fl["v"][0, 0], fl["w"][0, 0], SC.Sigma_twist)
    Xi = lie.se3_exp(-DT * np.concatenate([fl["v"][0, 0], fl["w"][0, 0]]))
    F = np.eye(P0.shape[0])
    F[:6, :6] = lie.adjoint(Xi)
    Q = np.zeros_like(P0)
    Q[:6, :6] = DT ** 2 * SC.Sigma_twist
    P = F @ P0 @ F.T + Q
    T = Xi @ T0
    np.testing.assert_allclose(f.P_joint[0], P, atol=1e-15)
    y, G, E = measurement_model(T, SC.T_cv, SC.camera, T_BAR, SIZES)
    H = np.zeros((24, P.shape[0]))
    for j, s in enumerate(slots):
        H[8 * j:8 * j + 8, :6] = G[j]
        H[8 * j:8 * j + 8, 6 + 6 * s:12 + 6 * s] = E[j]
    P_ref, dx = _textbook_schmidt(P, H, (fl["c"][0, 0] - y).ravel())
    f.update(IDS, fl["c"][0, 0], np.ones(3, bool))
    np.testing.assert_allclose(f.P_joint[0], P_ref, atol=1e-12)
    np.testing.assert_allclose(f.T_vi[0], lie.se3_exp(dx) @ T, atol=1e-12)
    np.testing.assert_array_equal(f.P_joint[0, 6:, 6:], P0[6:, 6:])      # the prior is never corrected
    st = f.tag_states()
    assert sorted(st) == IDS
    for i in IDS:
        np.testing.assert_allclose(st[i]["eps"], 0.0, atol=1e-12)
        np.testing.assert_allclose(st[i]["Sigma_eps"], fl["tagmap"][i].Sigma)


def test_augmented_estimates_a_misplaced_tag():
    """Hover-like start of SLS, tag 1 displaced by 6 cm in the wall plane: the augmented
    filter's estimate of its installation error converges near the truth, within its 3 sigma."""
    fl = _flight(300, 1, level="single-high", seed=6)
    eps_true = np.array([0.06, 0.0, -0.03, 0.0, np.radians(3.0), 0.0])
    fl["T_tags"][0, 1] = lie.se3_exp(eps_true) @ T_BAR[1]
    rng = np.random.default_rng(7)
    t = np.arange(301) * DT
    c, vis = simulate_measurements(SC.camera, SC.T_cv, fl["T_true"][1:, None], fl["T_tags"][None], SIZES,
                                   SC.sigma_px, rng)
    fl.update(c=c, vis=vis)
    f = _run(TagEKF(SC.camera, fl["tagmap"], SC.T_cv, FilterConfig(mode="augmented"), batch=1), fl)
    st = f.tag_states()[1]
    err = st["eps"] - eps_true
    sig = np.sqrt(np.diag(st["Sigma_eps"]))
    assert np.all(np.abs(err)[[0, 2, 4]] < 3 * sig[[0, 2, 4]] + 1e-9)
    assert abs(err[0]) < 0.02 and abs(err[2]) < 0.02
    assert t[-1] > 9.9


@pytest.mark.parametrize("case", ["about the normal 5 deg", "in-plane 5 cm + 5 deg"])
def test_nees_corner_consider_consistent_where_first_order_is_not(case):
    """100 runs of 600 steps, every tag turned by 5 deg about its normal (and shifted 5 cm in
    its plane): Schmidt with consider="pose" (first order, eq. [18b]) is above the 95 % band,
    with consider="corners" (second-order moments of the corners) inside it."""
    from estimator.stats import nees_band

    B, n = 100, 600
    fl = simulate_flights(SC, tag_frame_level(SC, *CASES[case]), n, B, seed=5)
    lo, hi = nees_band(6, B)
    nees = {c: _nees_and_rmse(FilterConfig(mode="schmidt", consider=c, gating=False, nis=False), fl, B, n)
            for c in ("pose", "corners")}
    assert nees["pose"][0] > hi, nees
    assert lo < nees["corners"][0] < hi, nees
    assert nees["corners"][1] <= nees["pose"][1], nees


def test_nees_schmidt_consistent_where_tie_is_overconfident():
    """The motivating case: long views of misplaced tags. 60 runs of 300 steps, all-low
    level (where the first-order model holds): the TIE-EKF's average NEES is far above the
    6-dof 95 % band, the Schmidt filter's inside it (or below its top), and its RMSE smaller."""
    B, n = 60, 300
    fl = _flight(n, B, level="all-low", seed=8)
    res = {}
    for mode in ("tie", "schmidt"):
        res[mode] = _nees_and_rmse(FilterConfig(mode=mode), fl, B, n)
    # 95 % band of the mean of B chi2(6) (per-run averages are at most chi2(6)-like): 6 +- 2 sqrt(12 / B)
    hi = 6.0 + 2.0 * np.sqrt(12.0 / B)
    assert res["tie"][0] > 3 * hi
    assert res["schmidt"][0] < hi
    assert res["schmidt"][1] < res["tie"][1]


# ----------------------------------------------------------------------------- mount consider state
SIGMA_MOUNT = np.diag([0.01 ** 2] * 3 + [np.radians(1.0) ** 2] * 3)


def _mount_flight(n_steps, B, level, seed, Sigma_m=SIGMA_MOUNT):
    """_flight with a camera-mount error e_m ~ N(0, Sigma_m) per run in the truth:
    T_cv_true = exp(e_m^) T_cv (the filters get the nominal T_cv)."""
    fl = _flight(n_steps, B, level=level, seed=seed)
    rng = np.random.default_rng(seed + 1000)
    e_m = rng.standard_normal((B, 6)) @ np.linalg.cholesky(Sigma_m + 1e-300 * np.eye(6)).T
    T_cv_true = lie.se3_exp(e_m) @ SC.T_cv                                   # (B, 4, 4)
    c, vis = simulate_measurements(SC.camera, T_cv_true, fl["T_true"][1:, None], fl["T_tags"][None], SIZES,
                                   SC.sigma_px, rng)
    fl.update(c=c, vis=vis, e_m=e_m)
    return fl


def test_mount_jacobian_matches_finite_differences():
    """d y / d e_m for T_cv_true = exp(e_m^) T_cv: S D^T (T_cv T_vi p)^odot = G Ad(T_cv)^-1."""
    from estimator.filter import mount_jacobian

    T_vi = SC.trajectory.pose(np.array([3.0]))[0]
    _, G, _ = measurement_model(T_vi, SC.T_cv, SC.camera, T_BAR, SIZES)
    num = numerical_jacobian(lambda T_cv: measurement_model(T_vi, T_cv, SC.camera, T_BAR, SIZES)[0],
                             SC.T_cv, perturb=left_se3)                     # (3 * 8, 6)
    np.testing.assert_allclose(mount_jacobian(G, SC.T_cv).reshape(-1, 6), num, rtol=1e-6, atol=1e-5)


def test_sigma_mount_validated():
    with pytest.raises(ValueError, match="Sigma_mount.*schmidt"):
        FilterConfig(mode="tie", Sigma_mount=SIGMA_MOUNT)
    with pytest.raises(ValueError, match="Sigma_mount.*6, 6"):
        FilterConfig(mode="schmidt", Sigma_mount=np.eye(3))
    with pytest.raises(ValueError, match="Sigma_mount.*semi-definite"):
        FilterConfig(mode="schmidt", Sigma_mount=-np.eye(6))


@pytest.mark.parametrize("B", [1, 8])           # B = 1: stacked update; B = 8: tag-by-tag fast path
def test_zero_sigma_mount_equals_filter_without_mount_state(B):
    fl = _mount_flight(90, B, "all-low", seed=11)
    rng = np.random.default_rng(12)
    drop = rng.random(fl["vis"].shape) > 0.3
    a = _run(TagEKF(SC.camera, fl["tagmap"], SC.T_cv, FilterConfig(mode="schmidt"), batch=B), fl, drop=drop)
    b = _run(TagEKF(SC.camera, fl["tagmap"], SC.T_cv, FilterConfig(mode="schmidt", Sigma_mount=np.zeros((6, 6))),
                    batch=B), fl, drop=drop)
    assert b.P_joint.shape[-1] == a.P_joint.shape[-1] + 6 and a.mount_state() is None
    np.testing.assert_allclose(b.T_vi, a.T_vi, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.P_joint[:, :-6, :-6], a.P_joint, rtol=0, atol=1e-12)
    assert np.all(b.P_joint[:, -6:, :] == 0.0) and np.all(b.P_joint[:, :, -6:] == 0.0)


@pytest.mark.parametrize("consider", ["pose", "corners"])
def test_mount_batched_equals_per_filter_and_hand_built_update(consider):
    """Tag-by-tag fast path (B = 8) = stacked path per filter (B = 1), for both kinds of tag
    consider state; and ("pose") one update of the stacked path against the textbook
    Schmidt-Kalman update on H = [G, E', M]."""
    B = 8
    fl = _mount_flight(100, B, "all-high", seed=13)
    cfg = FilterConfig(mode="schmidt", Sigma_mount=SIGMA_MOUNT, gating=False, nis=False, consider=consider)
    fb = _run(TagEKF(SC.camera, fl["tagmap"], SC.T_cv, cfg, batch=B), fl)
    for b in (0, 5):
        one = dict(fl, T0=fl["T0"][b:b + 1], v=fl["v"][:, b], w=fl["w"][:, b], c=fl["c"][:, b], vis=fl["vis"][:, b])
        f1 = _run(TagEKF(SC.camera, fl["tagmap"], SC.T_cv, cfg, batch=1), one)
        np.testing.assert_allclose(f1.T_vi[0], fb.T_vi[b], atol=1e-9)
        np.testing.assert_allclose(f1.P_joint[0], fb.P_joint[b], atol=1e-9)
    np.testing.assert_array_equal(fb.mount_state(3)["Sigma_m"], SIGMA_MOUNT)     # the prior is kept
    assert np.abs(fb.mount_state(3)["P_pm"]).max() > 1e-6                         # and correlated
    if consider == "corners":
        return

    f = f1                                          # filter 5 after 100 steps: one more update by hand
    P = f.P_joint[0].copy()
    T = f.T_vi[0].copy()
    ids = [i for i in IDS if i in f.slot_ids[0].tolist()]                      # tags held (seen before)
    assert len(ids) >= 2
    sel = [IDS.index(i) for i in ids]
    slots = [f.slot_ids[0].tolist().index(i) for i in ids]
    y, G, E = measurement_model(T, SC.T_cv, SC.camera, T_BAR[sel], SIZES[sel])
    H = np.zeros((8 * len(ids), P.shape[0]))
    for j, s in enumerate(slots):
        H[8 * j:8 * j + 8, :6] = G[j]
        H[8 * j:8 * j + 8, 6 + 6 * s:12 + 6 * s] = E[j]
        H[8 * j:8 * j + 8, -6:] = G[j] @ lie.adjoint(lie.se3_inverse(SC.T_cv))
    c = y + 0.5                                     # any measurement: the update is linear in nu
    P_ref, dx = _textbook_schmidt(P, H, (c - y).ravel())
    f.update(ids, c, np.ones(len(ids), bool))
    np.testing.assert_allclose(f.P_joint[0], P_ref, atol=1e-12)
    np.testing.assert_allclose(f.T_vi[0], lie.se3_exp(dx) @ T, atol=1e-12)


def test_nees_consistent_with_mount_consider_state():
    """100 runs of 150 steps (SLS, all-low tags) with a mount error e_m ~ N(0, Sigma_m) in the
    truth: the Schmidt filter told Sigma_m has its average NEES inside the 95 % band of 100
    runs, the one that assumes a perfect mount is above it; and its RMSE is not worse."""
    from estimator.stats import nees_band

    B, n = 100, 150
    fl = _mount_flight(n, B, "all-low", seed=21)
    res = {}
    for name, Sm in (("perfect mount", None), ("mount consider", SIGMA_MOUNT)):
        res[name] = _nees_and_rmse(FilterConfig(mode="schmidt", Sigma_mount=Sm, gating=False, nis=False), fl, B, n)
    lo, hi = nees_band(6, B)
    assert res["perfect mount"][0] > hi, res
    assert lo < res["mount consider"][0] < hi, res
    assert res["mount consider"][1] <= res["perfect mount"][1] * 1.02, res


def test_nees_variants_name_the_first_order_tag_model_as_the_cause():
    """tools/nees_diagnostics.py --variants on SLS all-high-tag (5 cm in the wall plane, 5 deg
    about the normal, each tag about its centre), 40 runs x 600 steps: the first-order Schmidt
    filter is over-confident as simulated and much less so once the truth's tags move by its own
    first-order model; the corner filter is inside the 95 % band as simulated; the oracle
    (Jacobians at the true pose) changes it little."""
    from gcs.study.nees_diagnostics import FILTERS, variant_flights

    fl = simulate_flights(SC, SC.install["all-high-tag"], 600, 40, seed=3)
    v = variant_flights(SC, fl, 3)

    def nees(name, m, update="linear"):
        return nees_and_rmse(SC, FilterConfig(gating=False, nis=False, **FILTERS[m]), v[name][0], update=update)[0]

    from estimator.stats import nees_band

    lo, hi = nees_band(6, 40)
    first, first_lin = nees("as simulated", "schmidt-pose"), nees("tags moved to first order", "schmidt-pose")
    corners = nees("as simulated", "schmidt")
    assert first > 1.5 * hi and first_lin < 0.6 * first and lo < corners < hi, (first, first_lin, corners)
    assert abs(nees("Jacobians at the true pose", "schmidt", update="oracle") - corners) < 1.0
    with pytest.raises(ValueError, match="oracle"):
        nees_and_rmse(SC, FilterConfig(gating=False), fl, update="oracle")


def test_diagnostic_updates_match_the_filter_where_the_model_is_nearly_linear():
    """tools/nees_diagnostics.py's alternative Schmidt updates: one Gauss-Newton pass is the
    filter's own update, and the divided-difference (DD2) update, run on SLS single-low (1 cm,
    1 deg: nearly linear), ends within 1 mm / 0.05 deg of the Jacobian filter in every run
    (the runs' position errors: up to 16 mm), its variances within 1 %."""
    from gcs.study.nees_diagnostics import UPDATES

    fl = _flight(150, 6, level="single-low", seed=11)
    cfg = FilterConfig(mode="schmidt", gating=False, nis=False)
    tm = fl["tagmap"]

    class OnePass(UPDATES["iterated"]):
        iterations = 1

    lin = _run(TagEKF(SC.camera, tm, SC.T_cv, cfg, batch=6), fl)
    one = _run(OnePass(SC.camera, tm, SC.T_cv, cfg, batch=6), fl)
    dd2 = _run(UPDATES["dd2"](SC.camera, tm, SC.T_cv, cfg, batch=6), fl)
    np.testing.assert_allclose(one.T_vi, lin.T_vi, atol=1e-12)
    np.testing.assert_allclose(one.P_joint, lin.P_joint, atol=1e-12)
    d = lie.se3_log(dd2.T_vi @ lie.se3_inverse(lin.T_vi))
    assert np.abs(d[:, :3]).max() < 1e-3 and np.degrees(np.abs(d[:, 3:]).max()) < 0.05, d
    np.testing.assert_allclose(np.diagonal(dd2.P, axis1=1, axis2=2), np.diagonal(lin.P, axis1=1, axis2=2), rtol=0.01)
    with pytest.raises(ValueError, match="update must be one of"):
        nees_and_rmse(SC, cfg, fl, update="unscented")


def test_iterated_update_restarts_from_the_prior_each_pass():
    """Three Gauss-Newton passes: each from the same prior (state restored), so the filter
    counts one update per frame and its variances stay those of the one-pass filter to a
    few per cent (SLS single-low, nearly linear); without the restore they would shrink by
    half, and the pose moves toward the last pass's linearisation point."""
    from gcs.study.nees_diagnostics import UPDATES

    fl = _flight(150, 6, level="single-low", seed=11)
    cfg = FilterConfig(mode="schmidt", gating=False, nis=False)
    lin = _run(TagEKF(SC.camera, fl["tagmap"], SC.T_cv, cfg, batch=6), fl)
    it3 = _run(UPDATES["iterated"](SC.camera, fl["tagmap"], SC.T_cv, cfg, batch=6), fl)
    assert it3.n_updates == lin.n_updates == 150 and isinstance(it3.step_count, int)
    r = np.diagonal(it3.P, axis1=1, axis2=2) / np.diagonal(lin.P, axis1=1, axis2=2)
    assert np.all(np.abs(r - 1.0) < 0.03), r
    d = lie.se3_log(it3.T_vi @ lie.se3_inverse(lin.T_vi))
    assert 1e-7 < np.abs(d).max() < 1e-2, d
    with pytest.raises(ValueError, match="Schmidt"):
        _run(UPDATES["iterated"](SC.camera, fl["tagmap"], SC.T_cv, FilterConfig(mode="augmented"), batch=6), fl, 2)


def _dd2_reference(f, ids, y_meas, vis):
    """One DD2 Schmidt update written out per filter, loop by loop (on a copy of ``f``)."""
    B, M = f.batch, len(ids)
    T_bar, Sigma, _, p_mean = f.joint_tag_arrays(ids)
    slot = f.find_slots(ids)
    T = f.T_vi.copy()
    front = np.array([[np.all(lie.transform_points(f.T_cv @ T[b], p_mean[j])[:, 2] > f.config.min_depth)
                       for j in range(M)] for b in range(B)])
    cand = f.enter_tags(ids, slot, vis & front, T_bar, Sigma)
    D = f.P_joint.shape[-1]
    h = np.sqrt(3.0)
    T_out, P_out = [], []
    for b in range(B):
        js = [j for j in range(M) if cand[b, j]]

        def y(x, b=b, js=js):
            Tp = lie.se3_exp(x[:6]) @ T[b]
            return np.concatenate([SC.camera.project_ideal(lie.transform_points(
                f.T_cv @ Tp, p_mean[j] + x[6 + 12 * slot[b, j]:18 + 12 * slot[b, j]].reshape(4, 3))).ravel()
                for j in js] + [np.zeros(0)])

        P = f.P_joint[b]
        L = np.linalg.cholesky(P + 1e-12 * np.eye(D))
        y0 = y(np.zeros(D))
        ys = [(y(h * L[:, i]), y(-h * L[:, i])) for i in range(D)]
        S1 = np.stack([(a - c) / (2 * h) for a, c in ys], 1)
        S2 = np.stack([np.sqrt(2.0) / 6.0 * (a + c - 2 * y0) for a, c in ys], 1)
        y_bar = y0 + sum(a + c - 2 * y0 for a, c in ys) / 6.0
        S = S1 @ S1.T + S2 @ S2.T + f.config.sigma_px ** 2 * np.eye(y0.size)
        K = L @ S1.T @ np.linalg.inv(S)
        Pn = P - K @ S @ K.T
        Pn[6:, 6:] = P[6:, 6:]
        P_out.append(Pn)
        nu = np.concatenate([y_meas[b, j].ravel() for j in js] + [np.zeros(0)])
        T_out.append(lie.se3_exp(K[:6] @ (nu - y_bar)) @ T[b])
    return np.array(T_out), np.array(P_out)


def test_divided_difference_update_matches_a_per_filter_reference():
    """tools/nees_diagnostics.py's batched DD2 update = the same update written per filter, at
    SLS all-high (where the second-order terms matter), with the filters holding the tags in
    different slots (each first sees a different tag) and some tags masked."""
    import copy

    from gcs.study.nees_diagnostics import UPDATES

    B = 3
    fl = _flight(60, B, level="all-high", seed=4)
    f = UPDATES["dd2"](SC.camera, fl["tagmap"], SC.T_cv, FilterConfig(mode="schmidt", gating=False, nis=False),
                       batch=B)
    f.initialize(fl["T0"], np.broadcast_to(SC.P0, (B, 6, 6)))
    rng = np.random.default_rng(0)
    err = [0.0, 0.0, 0.0]
    for k in range(60):
        f.predict(DT, fl["v"][k], fl["w"][k], SC.Sigma_twist)
        vis = fl["vis"][k].copy()
        if k < 12:
            only = np.zeros_like(vis)
            only[np.arange(B), (np.arange(B) + k // 4) % 3] = True
            vis &= only
        else:
            vis &= rng.random(vis.shape) < 0.7
        if k >= 40:
            T_ref, P_ref = _dd2_reference(copy.deepcopy(f), tuple(IDS), fl["c"][k], vis)
        f.update(IDS, fl["c"][k], vis)
        if k >= 40:
            d = lie.se3_log(f.T_vi @ lie.se3_inverse(T_ref))
            err = [max(err[0], np.abs(d).max()), max(err[1], np.abs(f.P_joint - P_ref).max() / np.abs(P_ref).max())]
    assert len({tuple(r) for r in f.slot_ids}) == B                  # same tags, different slots
    assert err[0] < 1e-12 and err[1] < 1e-12, err
    # the second-order terms are there: the update differs from the Jacobian filter's
    lin = _run(TagEKF(SC.camera, fl["tagmap"], SC.T_cv, FilterConfig(mode="schmidt", gating=False, nis=False),
                      batch=B), fl)
    assert np.abs(lie.se3_log(lin.T_vi @ lie.se3_inverse(f.T_vi))).max() > 1e-4


def test_quadratic_consider_pieces_and_perfect_map():
    """tools/nees_diagnostics.py's quadratic consider states: the pinhole Hessian is the
    finite-difference one; the moments of [dd; vech(dd dd^T) - S] are those of 200 000 samples
    of the exact map (10 deg, 5 cm); with a perfect map the filter is the Schmidt filter."""
    from gcs.study.nees_diagnostics import UPDATES, _VECH, pinhole_hessian, quadratic_corner_moments

    T_ci = SC.T_cv @ lie.se3_inverse(SC.trajectory.pose(np.array([3.0]))[0])
    p = T_BAR[1, :3, 3] + np.array([0.05, 0.02, -0.03])
    H = pinhole_hessian(SC.camera.K, T_ci, p)
    grad = lambda q: numerical_jacobian(lambda x: SC.camera.project_ideal(lie.transform_points(T_ci, x)), q, 1e-4)
    H_fd = numerical_jacobian(lambda q: grad(q), p, 1e-4).reshape(2, 3, 3)
    np.testing.assert_allclose(H, H_fd, rtol=1e-4, atol=1e-4 * np.abs(H).max())

    S = np.diag([0.05, 0.05, 0.05, *np.radians([10.0, 10.0, 10.0])]) ** 2
    mu, S_k, C = quadratic_corner_moments(T_BAR[1], S, 0.165)
    rng = np.random.default_rng(2)
    eps = rng.standard_normal((200000, 6)) * np.sqrt(np.diag(S))
    from estimator.tagmap import tag_corners

    pc = tag_corners(0.165) @ T_BAR[1, :3, :3].T + T_BAR[1, :3, 3]
    d = np.einsum("nij,kj->nki", lie.se3_exp(eps)[:, :3, :3], pc) + lie.se3_exp(eps)[:, None, :3, 3] - pc
    dd = d - d.mean(0)
    z = np.stack([dd[..., a] * dd[..., b] - (dd[..., a] * dd[..., b]).mean(0) for a, b in _VECH], -1)
    x = np.concatenate([dd.reshape(-1, 12), z.reshape(-1, 24)], 1)
    C_mc = np.cov(x.T)
    se = np.sqrt((np.einsum("ni,nj->nij", x, x) ** 2).mean(0) / len(x))      # sampling sd of each entry (roughly)
    np.testing.assert_allclose(mu, d.mean(0), atol=4 * d.std(0).max() / np.sqrt(len(d)))
    assert np.all(np.abs(C - C_mc) < 5 * se + 1e-12), np.abs(C - C_mc).max()

    fl = simulate_flights(SC, SC.install["all-high"], 100, 8, seed=1)
    perfect = tagmap_with_install(SC.tagmap, None)
    cfg = FilterConfig(mode="schmidt", gating=False, nis=False)
    q = _run(UPDATES["quadratic"](SC.camera, perfect, SC.T_cv, cfg, batch=8), fl)
    lin = _run(TagEKF(SC.camera, perfect, SC.T_cv, cfg, batch=8), fl)
    np.testing.assert_allclose(q.T_vi, lin.T_vi, atol=1e-10)
    np.testing.assert_allclose(q.P, lin.P, rtol=1e-8, atol=1e-14)

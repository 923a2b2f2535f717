"""TIE-EKF: Jacobians, noise blocks, motion model sign, convergence, batching, gating, NEES."""
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from scipy import stats

from estimator import lie
from estimator.camera import load_camera
from estimator.filter import FilterConfig, TagEKF, measurement_model, tag_noise_block
from estimator.init import init_from_pnp
from estimator.outputs import pose_output_jacobian, pose_outputs
from estimator.stats import chi2_cdf, chi2_ppf, nees_band
from estimator.tagmap import load_tagmap, parse_tagmap_toml
from tests.helpers import left_se3, numerical_jacobian

ROOT = Path(__file__).resolve().parents[1]
CAM = load_camera(ROOT / "configs" / "cameras" / "bebop2.yaml")
MAP = load_tagmap(ROOT / "configs" / "maps" / "lab3.toml")
IDS = [0, 1, 2]
# forward camera on an FRD body: c_x = v_y, c_y = v_z, c_z = v_x
T_CV = lie.make_transform(np.array([[0.0, 1, 0], [0, 0, 1], [1, 0, 0]]), np.zeros(3))
# vehicle at y = -2 facing +y (forward (0,1,0), right (1,0,0), down (0,0,-1))
T_IV0 = lie.make_transform(np.column_stack([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]]), [0.0, -2.0, 1.5])
T_VI0 = lie.se3_inverse(T_IV0)
SIGMA_TAG = np.diag([0.02, 0.02, 0.0, 0.0, 0.0, np.deg2rad(2.0)]) ** 2    # in-plane, tag frame


def corners_of(T_vi, T_it, sizes):
    return measurement_model(T_vi, T_CV, CAM, T_it, sizes)[0]


def test_G_and_Eprime_against_finite_differences():
    rng = np.random.default_rng(1)
    T_it, _, sizes = MAP.arrays(IDS)
    for k in range(3):
        T_vi = lie.se3_exp(rng.normal(scale=0.1, size=6)) @ T_VI0
        _, G, E = measurement_model(T_vi, T_CV, CAM, T_it[k], sizes[k])
        Gn = numerical_jacobian(lambda T, k=k: measurement_model(T, T_CV, CAM, T_it[k], sizes[k])[0], T_vi, perturb=left_se3)
        En = numerical_jacobian(lambda T, k=k, T_vi=T_vi: measurement_model(T_vi, T_CV, CAM, T, sizes[k])[0], T_it[k], perturb=left_se3)
        np.testing.assert_allclose(G, Gn, atol=1e-5 * np.abs(Gn).max())
        np.testing.assert_allclose(E, En, atol=1e-5 * np.abs(En).max())


def test_pose_output_jacobian_against_finite_differences():
    rng = np.random.default_rng(2)
    R_nm = lie.so3_exp(np.array([0.1, -0.2, 0.3]))
    for T_vi in (T_VI0, lie.se3_exp(rng.normal(scale=0.4, size=6)) @ T_VI0):
        for R in (None, R_nm):
            Rm = np.eye(3) if R is None else R
            rpy0 = pose_outputs(T_vi, np.eye(6), R_ned_map=Rm)["rpy_ned"]

            def f(T, Rm=Rm, rpy0=rpy0):
                o = pose_outputs(T, np.eye(6), R_ned_map=Rm)
                d = o["rpy_ned"] - rpy0                     # roll = 180 deg here: unwrap
                return np.concatenate([o["position_ned"], (d + np.pi) % (2 * np.pi) - np.pi])
            J = pose_output_jacobian(T_vi, np.eye(3) if R is None else R)
            np.testing.assert_allclose(J, numerical_jacobian(f, T_vi, perturb=left_se3), atol=1e-7)
    P = np.diag([1e-4, 2e-4, 3e-4, 1e-5, 2e-5, 3e-5])
    o = pose_outputs(T_VI0, P)
    np.testing.assert_allclose(o["position_ned"], [-2.0, 0.0, -1.5], atol=1e-12)   # ENU -> NED
    np.testing.assert_allclose(o["R_ned_body"], np.eye(3), atol=1e-12)            # facing north, level
    np.testing.assert_allclose(o["q_ned"], [1, 0, 0, 0], atol=1e-12)
    J = pose_output_jacobian(T_VI0, o["R_ned_body"] @ o["R_map_body"].T)
    np.testing.assert_allclose(o["cov_xyz_rpy_ned"], J @ P @ J.T)


def test_chi2_quantile():
    # even dof (the gate's 8, PnP's 8M - 6) by the closed form, odd and large by the series
    for p in (0.025, 0.5, 0.95, 0.999):
        for k in (1, 2, 3, 7, 8, 18, 101, 1200, 12000):
            assert chi2_ppf(p, k) == pytest.approx(stats.chi2.ppf(p, k), rel=1e-9)
    for x in (0.3, 4.0, 30.0):
        for k in (1, 6, 8, 9):
            assert chi2_cdf(x, k) == pytest.approx(stats.chi2.cdf(x, k), rel=1e-10)
    assert nees_band(6, 200) == pytest.approx(tuple(stats.chi2.ppf([0.025, 0.975], 1200) / 200), rel=1e-10)
    with pytest.raises(ValueError, match="dof"):
        chi2_ppf(0.5, 0)
    with pytest.raises(ValueError, match="probability"):
        chi2_ppf(1.0, 8)


def test_noise_block_matches_monte_carlo_of_installation_error():
    """R_j (eq. [19]) vs the empirical covariance of corner residuals, 10 000 sampled tags."""
    rng = np.random.default_rng(4)
    T_it, _, sizes = MAP.arrays([1])
    Sigma_w = lie.adjoint(T_it[0]) @ SIGMA_TAG @ lie.adjoint(T_it[0]).T
    Sigma_w[3, 3] += np.deg2rad(1.0) ** 2                   # an out-of-plane tilt too
    y0, G, E = measurement_model(T_VI0, T_CV, CAM, T_it[0], sizes[0])
    R = tag_noise_block(E, Sigma_w, 0.5)
    eps = rng.multivariate_normal(np.zeros(6), Sigma_w, size=10_000)
    y = corners_of(T_VI0, lie.se3_exp(eps) @ T_it[0], sizes[0]) + rng.normal(scale=0.5, size=(10_000, 4, 2))
    C = np.cov((y - y0).reshape(-1, 8).T)
    assert np.linalg.norm(C - R) / np.linalg.norm(R) < 0.05
    assert np.abs(R - np.diag(np.diag(R))).max() > 0.5 * np.abs(np.diag(R)).max()   # corners correlated


def reference_update(T_vi, P, ids, y_meas, sigma_px, tagmap):
    """The textbook stacked EKF of eqs. [20b]-[20c] with a 8M x 8M R_k, Joseph form."""
    T_it, Sigma, sizes = tagmap.arrays(ids)
    y, G, E = measurement_model(T_vi, T_CV, CAM, T_it, sizes)
    R = tag_noise_block(E, Sigma, sigma_px)
    M = len(ids)
    Gs = G.reshape(8 * M, 6)
    Rs = np.zeros((8 * M, 8 * M))
    for j in range(M):
        Rs[8 * j:8 * j + 8, 8 * j:8 * j + 8] = R[j]
    K = P @ Gs.T @ np.linalg.inv(Gs @ P @ Gs.T + Rs)
    A = np.eye(6) - K @ Gs
    return lie.se3_exp(K @ (y_meas - y).ravel()) @ T_vi, A @ P @ A.T + K @ Rs @ K.T


@pytest.mark.parametrize("mode", ["tie", "ekf"])
def test_update_equals_textbook_stacked_joseph_update(mode):
    rng = np.random.default_rng(5)
    tm = MAP.with_sigma(SIGMA_TAG, frame="tag")
    T_true = lie.se3_exp(rng.normal(scale=0.05, size=6)) @ T_VI0
    T_it, _, sizes = tm.arrays(IDS)
    y = corners_of(T_true, T_it, sizes) + rng.normal(scale=1.0, size=(3, 4, 2))
    P0 = np.diag([0.05, 0.05, 0.05, 0.02, 0.02, 0.02]) ** 2
    f = TagEKF(CAM, tm, T_CV, FilterConfig(mode=mode, gating=False))
    f.initialize(T_VI0, P0)
    f.update(IDS, y)
    T_ref, P_ref = reference_update(T_VI0, P0, IDS, y, 1.0, tm if mode == "tie" else MAP)
    np.testing.assert_allclose(f.T_vi[0], T_ref, atol=1e-10)
    np.testing.assert_allclose(f.P[0], P_ref, atol=1e-12 * np.abs(P_ref).max() * 1e3)


def test_static_vehicle_viewing_one_tag_converges():
    rng = np.random.default_rng(6)
    T_it, _, sizes = MAP.arrays([1])
    f = TagEKF(CAM, MAP, T_CV, FilterConfig())
    x0 = np.array([0.06, -0.05, 0.04, 0.01, -0.012, 0.015])
    f.initialize(lie.se3_exp(x0) @ T_VI0, np.diag(np.abs(x0) * 2) ** 2)
    for _ in range(1000):
        f.predict(0.05, np.zeros(3), np.zeros(3), np.diag([1e-3] * 3 + [1e-4] * 3) ** 2)
        r = f.update([1], corners_of(T_VI0, T_it, sizes) + rng.normal(scale=0.5, size=(1, 4, 2)))
        assert r.used.all()
    err = lie.se3_log(f.T_vi[0] @ T_IV0)
    o = pose_outputs(f.T_vi, f.P)
    d = o["position_map"][0] - T_IV0[:3, 3]
    assert np.linalg.norm(d) < 0.02 and np.all(np.abs(d) < 3 * np.sqrt(np.diag(o["cov_xyz_rpy_map"][0])[:3]))
    assert np.linalg.norm(err[3:]) < np.deg2rad(1.0)   # one 0.165 m tag at 2 m: attitude is weakly observed


def truth_trajectory(n, dt, v, w):
    """T_iv(t) = T_iv(0) exp(t [v; w]^): a constant body twist, integrated independently of
    the filter's Xi = exp(-dt [v; w]^) (the body moves by v dt along its own axes)."""
    xi = np.concatenate([v, w])
    return [lie.se3_inverse(T_IV0 @ lie.se3_exp(k * dt * xi)) for k in range(n + 1)]


def test_motion_model_sign_prediction_only():
    v, w, dt = np.array([0.5, 0.0, 0.0]), np.array([0.0, 0.0, 0.3]), 0.05
    truth = truth_trajectory(40, dt, v, w)
    f = TagEKF(CAM, MAP, T_CV, FilterConfig())
    f.initialize(T_VI0, np.eye(6) * 1e-4)
    for _k in range(40):
        f.predict(dt, v, w, np.zeros((6, 6)))
    np.testing.assert_allclose(f.T_vi[0], truth[-1], atol=1e-9)
    # forward along FRD x from facing +y: the vehicle moved toward the wall (+y), turning right (yaw)
    p = lie.se3_inverse(f.T_vi[0])[:3, 3]
    assert p[1] > -2.0 + 0.5 and p[0] > 0.0


def test_moving_vehicle_tracks_trajectory_with_updates():
    rng = np.random.default_rng(7)
    v, w, dt, n = np.array([0.3, 0.1, 0.0]), np.array([0.0, 0.0, 0.1]), 0.05, 60
    truth = truth_trajectory(n, dt, v, w)
    T_it, _, sizes = MAP.arrays(IDS)
    f = TagEKF(CAM, MAP, T_CV, FilterConfig(sigma_px=0.5))
    f.initialize(lie.se3_exp(np.array([0.05, 0.05, -0.05, 0.01, 0.01, -0.01])) @ truth[0], np.eye(6) * 0.01)
    errs = []
    for k in range(1, n + 1):
        f.predict(dt, v, w, np.eye(6) * 1e-3)
        y = corners_of(truth[k], T_it, sizes)
        inview = CAM.in_image(y).all(-1)
        r = f.update(IDS, y + rng.normal(scale=0.5, size=y.shape), mask=inview)
        assert not r.gated.any()
        errs.append(np.linalg.norm(lie.se3_inverse(f.T_vi[0])[:3, 3] - lie.se3_inverse(truth[k])[:3, 3]))
    assert max(errs[-20:]) < 0.03


def test_batched_equals_per_filter_runs_with_masks():
    rng = np.random.default_rng(8)
    B, n = 5, 15
    tm = MAP.with_sigma(SIGMA_TAG, frame="tag")
    T_it, _, sizes = tm.arrays(IDS)
    T0 = lie.se3_exp(rng.normal(scale=0.05, size=(B, 6))) @ T_VI0
    P0 = np.broadcast_to(np.eye(6) * 0.01, (B, 6, 6)) * rng.uniform(0.5, 2, (B, 1, 1))
    v, w = rng.normal(scale=0.1, size=(n, B, 3)), rng.normal(scale=0.05, size=(n, B, 3))
    y = corners_of(T_VI0, T_it, sizes) + rng.normal(scale=1.0, size=(n, B, 3, 4, 2))
    masks = rng.random((n, B, 3)) < 0.6
    y[~masks] = np.nan                                   # what is not seen may be anything
    y[3, 1, 2] = corners_of(T_VI0, T_it, sizes)[2] + 80.0  # an outlier for the gate
    masks[3, 1, 2] = True
    cfg = FilterConfig()
    fb = TagEKF(CAM, tm, T_CV, cfg, batch=B)
    fb.initialize(T0, P0)
    res_b = []
    for k in range(n):
        fb.predict(0.05, v[k], w[k], np.eye(6) * 1e-4)
        res_b.append(fb.update(IDS, y[k], mask=masks[k]))
    assert res_b[3].gated[1, 2]
    for b in range(B):
        f = TagEKF(CAM, tm, T_CV, cfg)
        f.initialize(T0[b], P0[b])
        for k in range(n):
            f.predict(0.05, v[k, b], w[k, b], np.eye(6) * 1e-4)
            seen = [i for i, m in zip(IDS, masks[k, b]) if m]
            r = f.update(seen, y[k, b][masks[k, b]])
            assert (r.used[0] == res_b[k].used[b][masks[k, b]]).all()
        np.testing.assert_allclose(f.T_vi[0], fb.T_vi[b], atol=1e-9)
        np.testing.assert_allclose(f.P[0], fb.P[b], atol=1e-9)


def test_gating_drops_a_moved_tag_and_counts_it():
    T_it, _, sizes = MAP.arrays(IDS)
    moved = T_it.copy()
    moved[1, 0, 3] += 0.25                          # tag 1 was moved 25 cm along the wall
    f = TagEKF(CAM, MAP, T_CV, FilterConfig())
    f.initialize(T_VI0, np.eye(6) * 1e-4)
    y = corners_of(T_VI0, moved, sizes)
    for _ in range(5):
        r = f.update(IDS, y)
        assert r.gated[0].tolist() == [False, True, False] and r.used[0].tolist() == [True, False, True]
    assert f.n_gated == 5
    np.testing.assert_allclose(f.T_vi[0], T_VI0, atol=1e-9)


def test_tags_behind_camera_are_ignored():
    tm = parse_tagmap_toml("""family = "tag36h11"
[[tags]]
id = 1
size = 0.165
position = [0.0, 0.0, 1.5]
rpy_deg = [90, 0, 0]
[[tags]]
id = 4
size = 0.165
position = [0.0, -4.0, 1.5]
rpy_deg = [90, 0, 0]
""")
    f = TagEKF(CAM, tm, T_CV, FilterConfig())
    f.initialize(T_VI0, np.eye(6) * 1e-4)
    T_it, _, sizes = tm.arrays([1, 4])
    y = corners_of(T_VI0, T_it, sizes)             # tag 4 "projects" from behind the camera
    r = f.update([1, 4], y)
    assert r.behind[0].tolist() == [False, True] and r.used[0].tolist() == [True, False]
    np.testing.assert_allclose(f.T_vi[0], T_VI0, atol=1e-9)


def test_pnp_initialization_and_detections():
    T_it, _, sizes = MAP.arrays(IDS)
    T_true = lie.se3_exp(np.array([0.2, 0.1, -0.1, 0.05, -0.03, 0.1])) @ T_VI0
    y = corners_of(T_true, T_it, sizes)
    for ids in ([0, 1, 2], [1], [2, 7]):
        yy = np.stack([y[i] if i in IDS else y[0] + 5 for i in ids])
        T, P = init_from_pnp(CAM, MAP, T_CV, ids, yy, FilterConfig())
        np.testing.assert_allclose(T, T_true, atol=1e-6)
        assert np.all(np.linalg.eigvalsh(P) > 0)
    assert init_from_pnp(CAM, MAP, T_CV, [9], y[:1], FilterConfig()) is None
    # installation error makes the initial covariance larger
    _, P0 = init_from_pnp(CAM, MAP, T_CV, IDS, y, FilterConfig())
    _, P1 = init_from_pnp(CAM, MAP.with_sigma(SIGMA_TAG, frame="tag"), T_CV, IDS, y, FilterConfig())
    assert np.trace(P1[:3, :3]) > 1.5 * np.trace(P0[:3, :3])
    # the live path: first frame initializes, unknown ids are ignored and counted
    f = TagEKF(CAM, MAP, T_CV, FilterConfig())
    dets = [SimpleNamespace(tag_id=i, corners=y[i]) for i in IDS] + [SimpleNamespace(tag_id=42, corners=y[0])]
    r = f.update_detections(dets)
    assert r.initialized and r.n_unknown == 1 and f.initialized and f.n_resets == 1
    np.testing.assert_allclose(f.T_vi[0], T_true, atol=1e-6)
    r = f.update_detections(dets[1:])
    assert not r.initialized and r.used.all() and r.ids == [1, 2] and f.n_unknown == 2


def test_malformed_inputs_raise():
    f = TagEKF(CAM, MAP, T_CV, FilterConfig())
    f.initialize(T_VI0, np.eye(6) * 1e-4)
    good = np.zeros((1, 4, 2)) + 100
    with pytest.raises(ValueError, match="tag id 9 is not in the tag map"):
        f.update([9], good)
    with pytest.raises(ValueError, match="tag id 1 appears twice"):
        f.update([1, 1], np.zeros((2, 4, 2)))
    with pytest.raises(ValueError, match=r"corners must be \(1, 4, 2\)"):
        f.update([1], np.zeros((1, 3, 2)))
    with pytest.raises(ValueError, match="corners of tag id 1 .* not finite"):
        f.update([1], np.full((1, 4, 2), np.nan))
    with pytest.raises(ValueError, match=r"mask must be"):
        f.update([1], good, mask=np.ones(3, bool))
    with pytest.raises(ValueError, match="tag id 2: corners must be"):
        f.update_detections([SimpleNamespace(tag_id=2, corners=np.zeros(8))])
    with pytest.raises(ValueError, match="tag id 2: corners are not finite"):
        f.update_detections([SimpleNamespace(tag_id=2, corners=np.full((4, 2), np.inf))])
    with pytest.raises(ValueError, match="detection 0 needs"):
        f.update_detections([object()])
    with pytest.raises(ValueError, match="dt must be"):
        f.predict(-0.1, np.zeros(3), np.zeros(3), np.eye(6))
    with pytest.raises(ValueError, match="Sigma_w"):
        f.predict(0.1, np.zeros(3), np.zeros(3), np.eye(3))
    with pytest.raises(ValueError, match="not finite"):
        f.predict(0.1, np.array([np.nan, 0, 0]), np.zeros(3), np.eye(6))
    with pytest.raises(ValueError, match="mode"):
        FilterConfig(mode="ukf")


def run_nees(mode, runs=200, steps=60, seed=9):
    """Average NEES at the last step when installation errors are drawn afresh every frame."""
    rng = np.random.default_rng(seed)
    tm = MAP.with_sigma(SIGMA_TAG, frame="tag")
    T_it, Sigma, sizes = tm.arrays(IDS)
    L = np.linalg.cholesky(Sigma + 1e-18 * np.eye(6))
    dt, sig_px = 0.05, 1.0
    Sw = np.diag([0.05, 0.05, 0.05, 0.02, 0.02, 0.02]) ** 2
    P0 = np.diag([0.05, 0.05, 0.05, 0.02, 0.02, 0.02]) ** 2
    v, w = np.array([0.1, 0.0, 0.0]), np.array([0.0, 0.0, 0.05])
    truth = np.broadcast_to(T_VI0, (runs, 4, 4)).copy()
    f = TagEKF(CAM, tm, T_CV, FilterConfig(mode=mode, gating=False), batch=runs)
    f.initialize(lie.se3_exp(rng.multivariate_normal(np.zeros(6), P0, size=runs)) @ truth, P0)
    for _ in range(steps):
        n = rng.multivariate_normal(np.zeros(6), Sw, size=runs)
        truth = lie.se3_exp(-dt * (np.concatenate([v, w]) + n)) @ truth
        f.predict(dt, v, w, Sw)
        eps = np.einsum("mij,rmj->rmi", L, rng.normal(size=(runs, 3, 6)))
        y = corners_of(truth[:, None], lie.se3_exp(eps) @ T_it, sizes)
        f.update(IDS, y + rng.normal(scale=sig_px, size=y.shape))
    e = lie.se3_log(truth @ lie.se3_inverse(f.T_vi))       # T_true = exp(e^) T_est
    return np.einsum("ri,rij,rj->r", e, np.linalg.inv(f.P), e).mean()


def test_nees_consistency_tie_vs_plain_ekf():
    runs = 200
    lo, hi = stats.chi2.ppf([0.025, 0.975], 6 * runs) / runs
    nees_tie = run_nees("tie", runs)
    nees_ekf = run_nees("ekf", runs)
    assert lo <= nees_tie <= hi, (nees_tie, lo, hi)
    assert nees_ekf > hi, (nees_ekf, lo, hi)

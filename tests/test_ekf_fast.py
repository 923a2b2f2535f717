"""The fast (square-root information) TIE-EKF update equals the np.linalg reference update."""
import numpy as np
import pytest

from estimator import lie
from estimator.filter import FAST_MIN_BATCH, FilterConfig, TagEKF
from estimator.linalg import whiten
from link.fakevehicle.scenario import load_scenario, sample_tag_poses, simulate_measurements, tagmap_with_install

SC = load_scenario("3dc")
IDS = SC.tagmap.ids
T_BAR, _, SIZES = SC.tagmap.arrays(IDS)


def _frames(level, B, n, seed):
    rng = np.random.default_rng(seed)
    inst = SC.install[level]
    T_tags = np.broadcast_to(T_BAR, (B,) + T_BAR.shape).copy()
    T_tags[:, [IDS.index(i) for i in inst.ids]] = sample_tag_poses(SC.tagmap, inst.ids, inst.Sigma, rng, B)
    t = np.linspace(0.0, 20.0, n)
    T_true = SC.trajectory.pose(t)
    c, vis = simulate_measurements(SC.camera, SC.T_cv_true, T_true[:, None], T_tags[None], SIZES, 1.0, rng)
    d0 = rng.standard_normal((n, B, 6)) * 0.02                    # priors scattered around the truth
    return lie.se3_exp(d0) @ T_true[:, None], c, vis, tagmap_with_install(SC.tagmap, inst)


@pytest.mark.parametrize("mode,level", [("tie", "all-high"), ("tie", "extreme"), ("tie", "single-low"),
                                        ("ekf", "all-high")])
def test_fast_update_equals_reference(mode, level):
    B = 16
    assert B >= FAST_MIN_BATCH
    T0, c, vis, tm = _frames(level, B, 12, seed=4)
    rng = np.random.default_rng(5)
    assert 0.2 < vis.mean() < 1.0
    for k in range(len(T0)):
        A = rng.standard_normal((B, 6, 6)) * 0.02
        P = A @ np.swapaxes(A, -1, -2) + 1e-5 * np.eye(6)
        fa = TagEKF(SC.camera, tm, SC.T_cv, FilterConfig(mode=mode, gating=True, gate_prob=0.99), batch=B)
        fb = TagEKF(SC.camera, tm, SC.T_cv, FilterConfig(mode=mode, gating=True, gate_prob=0.99), batch=B)
        for f in (fa, fb):
            f.initialize(T0[k], P)
        ra = fa.update(IDS, c[k], vis[k])
        rb = fb.update_reference(tuple(IDS), c[k], vis[k])
        np.testing.assert_array_equal(ra.used, rb.used)
        np.testing.assert_array_equal(ra.gated, rb.gated)
        np.testing.assert_allclose(ra.nis, rb.nis, rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(fa.T_vi, fb.T_vi, rtol=0, atol=1e-11)
        np.testing.assert_allclose(fa.P, fb.P, rtol=0, atol=1e-9 * np.abs(fb.P).max())
    assert fa.n_gated == fb.n_gated


def test_nis_off_skips_only_the_nis():
    B = 8
    assert B >= FAST_MIN_BATCH
    T0, c, vis, tm = _frames("all-high", B, 3, seed=6)
    fa = TagEKF(SC.camera, tm, SC.T_cv, FilterConfig(gating=False), batch=B)
    fb = TagEKF(SC.camera, tm, SC.T_cv, FilterConfig(gating=False, nis=False), batch=B)
    for f in (fa, fb):
        f.initialize(T0[1], SC.P0)
    ra, rb = fa.update(IDS, c[1], vis[1]), fb.update(IDS, c[1], vis[1])
    assert np.isfinite(ra.nis[ra.used]).all() and ra.used.any() and np.isnan(rb.nis).all()
    np.testing.assert_array_equal(fa.T_vi, fb.T_vi)
    np.testing.assert_array_equal(fa.P, fb.P)


def test_singular_prior_falls_back_to_the_reference():
    """A positive semi-definite (singular) P is still accepted, as before the fast path."""
    B = 8
    assert B >= FAST_MIN_BATCH                                   # the fast path is tried first
    T0, c, vis, tm = _frames("all-low", B, 3, seed=7)
    P = np.diag([1e-4, 1e-4, 1e-4, 1e-5, 1e-5, 0.0])
    fa = TagEKF(SC.camera, tm, SC.T_cv, FilterConfig(gating=False), batch=B)
    fb = TagEKF(SC.camera, tm, SC.T_cv, FilterConfig(gating=False), batch=B)
    for f in (fa, fb):
        f.initialize(T0[2], P)
    ra = fa.update(IDS, c[2], vis[2])
    fb.update_reference(tuple(IDS), c[2], vis[2])
    assert ra.used.any()
    np.testing.assert_array_equal(fa.T_vi, fb.T_vi)
    np.testing.assert_array_equal(fa.P, fb.P)


def test_batched_cholesky_whitening():
    rng = np.random.default_rng(1)
    for n, k in ((3, 7), (6, 1), (8, 4)):
        A = rng.standard_normal((5, 2, n, n))
        A = A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(n)
        Bm = rng.standard_normal((5, 2, n, k))
        X, ok = whiten(A, Bm)
        assert ok.all()
        np.testing.assert_allclose(np.linalg.cholesky(A) @ X, Bm, atol=1e-10)
    A[0, 1] = -np.eye(n)
    assert not whiten(A, Bm)[1][0, 1] and whiten(A, Bm)[1][1].all()


@pytest.mark.parametrize("max_tags", [8, 1])
def test_schmidt_tag_by_tag_equals_stacked_update(max_tags):
    """Batched Schmidt (tag-by-tag form) = the stacked 8M x 8M Joseph update of a batch-1 filter,
    over a flight with dropped detections and, with 1 slot, marginalised tags."""
    B, n = FAST_MIN_BATCH, 40
    sc = load_scenario("sls")
    ids = sc.tagmap.ids
    T_bar, _, sizes = sc.tagmap.arrays(ids)
    rng = np.random.default_rng(11)
    inst = sc.install["all-high"]
    T_tags = np.broadcast_to(T_bar, (B,) + T_bar.shape).copy()
    T_tags[:] = sample_tag_poses(sc.tagmap, inst.ids, inst.Sigma, rng, B)
    t = np.arange(n + 1) / sc.rate_hz + 3.0
    T_true = sc.trajectory.pose(t)
    v, w = sc.trajectory.twist(t[:-1] + 0.5 / sc.rate_hz)
    v = v[:, None] + sc.sigma_v * rng.standard_normal((n, B, 3))
    w = w[:, None] + sc.sigma_w * rng.standard_normal((n, B, 3))
    c, vis = simulate_measurements(sc.camera, sc.T_cv, T_true[1:, None], T_tags[None], sizes, 1.0, rng)
    vis = vis & (rng.random(vis.shape) > 0.3)
    T0 = lie.se3_exp(rng.standard_normal((B, 6)) * 0.02) @ T_true[0]
    tm = tagmap_with_install(sc.tagmap, inst)
    cfg = FilterConfig(mode="schmidt", gating=False, nis=False, max_tags=max_tags)

    def run(batch, sl):
        f = TagEKF(sc.camera, tm, sc.T_cv, cfg, batch=batch)
        f.initialize(T0[sl], sc.P0)
        for k in range(n):
            f.predict(1.0 / sc.rate_hz, v[k, sl], w[k, sl], sc.Sigma_twist)
            f.update(ids, c[k, sl], vis[k, sl])
        return f

    fb = run(B, slice(None))
    assert vis.mean() > 0.3 and (max_tags == 8 or fb.n_marginalised > 0)
    for b in (0, B // 2, B - 1):
        f1 = run(1, slice(b, b + 1))
        np.testing.assert_allclose(fb.T_vi[b], f1.T_vi[0], atol=1e-10)
        np.testing.assert_allclose(fb.P_joint[b], f1.P_joint[0], atol=1e-12)

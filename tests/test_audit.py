"""Tag audit: batch smoother and augmented filter find the one tag that was moved."""
import math

import numpy as np
import pytest

from estimator import lie
from estimator.smoother import (AuditFrame, OnlineAudit, _solve_arrow, audit_flight, chi2_sf, significance,
                                tag_motion)
from gcs.study.audit import simulated_flight as gcs_simulated_flight
from link.fakevehicle.scenario import load_scenario, tagmap_with_install

SC = load_scenario("sls")
IDS = SC.tagmap.ids
T_BAR, _, SIZES = SC.tagmap.arrays(IDS)
MAP = tagmap_with_install(SC.tagmap, SC.install["all-low"])       # 1 cm / 1 deg stated tolerance


def moved_pose(T_bar, d, angle_deg):
    """The tag displaced by d (map frame) and turned by angle about its own normal (tag z)."""
    R = T_bar[:3, :3] @ lie.so3_exp(np.array([0.0, 0.0, math.radians(angle_deg)]))
    return lie.make_transform(R, T_bar[:3, 3] + d)


def simulated_flight(T_tags, duration=30.0, rate=15.0, seed=0):
    """AuditFrames of SLS without video: ideal-pixel corners + noise, twists + noise."""
    return gcs_simulated_flight(SC, T_tags, duration=duration, rate=rate, seed=seed)


def test_chi2_sf_matches_scipy():
    from scipy import stats
    for dof in (1, 3, 6):
        for x in (0.1, 2.0, 12.6, 40.0):
            assert chi2_sf(x, dof) == pytest.approx(stats.chi2.sf(x, dof), rel=1e-9, abs=1e-12)


def test_arrow_solver_equals_dense_solve():
    rng = np.random.default_rng(1)
    K, n = 7, 12
    J = rng.normal(size=(60, 6 * K + n))
    H = J.T @ J + np.eye(6 * K + n)
    for k in range(K):          # make the pose part block tridiagonal
        for l in range(K):
            if abs(k - l) > 1:
                H[6 * k:6 * k + 6, 6 * l:6 * l + 6] = 0.0
    H += (6 * K + n) * np.eye(6 * K + n)
    g = rng.normal(size=6 * K + n)
    A = np.stack([H[6 * k:6 * k + 6, 6 * k:6 * k + 6] for k in range(K)])
    E = np.stack([np.zeros((6, 6))] + [H[6 * k:6 * k + 6, 6 * k - 6:6 * k] for k in range(1, K)])
    C = np.stack([H[6 * k:6 * k + 6, 6 * K:] for k in range(K)])
    x_p, x_t, cov = _solve_arrow(A, E, C, H[6 * K:, 6 * K:], g[:6 * K].reshape(K, 6), g[6 * K:])
    x = np.linalg.solve(H, g)
    np.testing.assert_allclose(np.concatenate([x_p.ravel(), x_t]), x, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(cov, np.linalg.inv(H)[6 * K:, 6 * K:], rtol=1e-9, atol=1e-14)


def test_audit_flags_the_moved_tag_only_and_measures_it():
    """Issue acceptance: one tag displaced by 10 cm and rotated by 5 deg, the others where the
    map says; the audit flags that tag and only that tag, displacement within 2 cm."""
    d = np.array([0.06, 0.0, -0.08])                     # 10 cm in the wall plane
    T_tags = T_BAR.copy()
    T_tags[1] = moved_pose(T_BAR[1], d, 5.0)
    frames, T_true = simulated_flight(T_tags)
    res = audit_flight(SC.camera, MAP, SC.T_cv, frames, SC.Sigma_twist, SC.sigma_px, level=0.01)
    assert res.flagged == [1]
    a = res.tags[1]
    assert np.linalg.norm(a.displacement - d) < 0.02
    assert abs(a.rotation_deg - 5.0) < 1.0
    for i in (0, 2):
        assert not res.tags[i].flagged and np.linalg.norm(res.tags[i].displacement) < 0.01
    # the corrected map puts tag 1 where it really is, with a posterior covariance
    cm = res.corrected_map(MAP)
    assert np.linalg.norm(cm[1].T_it[:3, 3] - T_tags[1][:3, 3]) < 0.02
    assert np.all(np.linalg.eigvalsh(cm[1].Sigma) > 0)
    # smoothed trajectory vs truth (after the moved tag is released): centimetre level
    p_s = -np.einsum("kji,kj->ki", res.smoother.T_vi[:, :3, :3], res.smoother.T_vi[:, :3, 3])
    p_t = -np.einsum("kji,kj->ki", T_true[:, :3, :3], T_true[:, :3, 3])
    assert np.sqrt(np.mean(np.sum((p_s - p_t[-len(p_s):]) ** 2, -1))) < 0.02


def test_audit_of_a_perfect_site_flags_nothing():
    frames, _ = simulated_flight(T_BAR.copy(), duration=20.0, seed=3)
    res = audit_flight(SC.camera, MAP, SC.T_cv, frames, SC.Sigma_twist, SC.sigma_px, level=0.01)
    assert res.flagged == [] and sorted(res.tags) == IDS
    for a in res.tags.values():
        assert np.linalg.norm(a.displacement) < 0.01


def test_online_audit_reports_the_moved_tag():
    d = np.array([0.06, 0.0, -0.08])
    T_tags = T_BAR.copy()
    T_tags[1] = moved_pose(T_BAR[1], d, 5.0)
    frames, _ = simulated_flight(T_tags, duration=24.0, seed=4)
    oa = OnlineAudit(SC.camera, MAP, SC.T_cv, SC.Sigma_twist, SC.sigma_px, level=0.001, window_s=15.0,
                     every_s=8.0)
    payloads = [p for fr in frames if (p := oa.add_frame(fr.time, fr.segments, fr.detections)) is not None]
    assert len(payloads) == 3 and oa.n_runs == 3
    assert all(p["moved"] == [1] for p in payloads) and oa.moved == [1]
    t1 = next(t for t in payloads[-1]["tags"] if t["id"] == 1)
    assert np.linalg.norm(np.array(t1["displacement_m"]) - d) < 0.02
    assert payloads[-1]["frames"] <= 15.0 * 15 + 1


def test_online_audit_restarts_its_window_when_a_tag_starts_looking_moved():
    """Tag 1 is moved 12 cm at t = 12 s of a 30 s flight; from t = 12.5 s the service's gate says
    it looks moved. The window restarts there (the straddling result is dropped) and every
    later audit sees only the moved site: it flags tag 1 alone, its displacement within 2 cm.
    Without the hint, windows that straddle the move flag other tags."""
    d = np.array([0.12, 0.0, 0.0])
    T_moved = T_BAR.copy()
    T_moved[1] = moved_pose(T_BAR[1], d, 0.0)
    before, _ = simulated_flight(T_BAR.copy(), duration=30.0, seed=5)
    after, _ = simulated_flight(T_moved, duration=30.0, seed=5)
    frames = [b if b.time < 12.0 else a for b, a in zip(before, after)]
    def run(hint):
        oa = OnlineAudit(SC.camera, MAP, SC.T_cv, SC.Sigma_twist, SC.sigma_px, level=0.001, window_s=15.0,
                         every_s=5.0)
        out = [oa.add_frame(fr.time, fr.segments, fr.detections,
                            looking_moved=[1] if hint and fr.time >= 12.5 else []) for fr in frames]
        return oa, [p for p in out if p is not None]

    # why: without the restart, the windows that straddle the move blame other tags too
    _, straddling = run(hint=False)
    assert any(p["moved"] not in ([], [1]) for p in straddling), [p["moved"] for p in straddling]
    oa, payloads = run(hint=True)
    assert oa.n_restarts == 1
    later = [p for p in payloads if p["time_s"] > 12.5]
    assert len(later) >= 2
    assert all(p["moved"] == [1] for p in later) and oa.moved == [1]
    assert all(p["frames"] <= (p["time_s"] - 12.5) * 15 + 1 for p in later)      # no frame from before the move
    t1 = next(t for t in later[-1]["tags"] if t["id"] == 1)
    assert np.linalg.norm(np.array(t1["displacement_m"]) - d) < 0.02


def test_bad_input_is_named():
    frames, _ = simulated_flight(T_BAR.copy(), duration=1.0)
    frames[3].detections.append((1, np.zeros((3, 2))))
    with pytest.raises(ValueError, match="frame 3.*tag id 1"):
        audit_flight(SC.camera, MAP, SC.T_cv, frames, SC.Sigma_twist)
    with pytest.raises(ValueError, match="level"):
        audit_flight(SC.camera, MAP, SC.T_cv, frames, SC.Sigma_twist, level=1.5)
    with pytest.raises(ValueError, match="no frame"):
        audit_flight(SC.camera, MAP, SC.T_cv, [AuditFrame(0.0)], SC.Sigma_twist)


def test_significance_and_motion_helpers():
    S = np.diag([1e-4] * 3 + [1e-4] * 3)
    assert significance(np.zeros(6), 0.5 * S, S)[2] == pytest.approx(1.0)
    d2, dof, p = significance(np.full(6, 0.1), 0.5 * S, S)
    assert dof == 6 and d2 == pytest.approx(6 * 0.01 / 0.5e-4) and p < 1e-12
    T = moved_pose(T_BAR[0], np.array([0.01, 0.02, 0.03]), 3.0)
    eps = lie.se3_log(T @ lie.se3_inverse(T_BAR[0]))
    disp, rot = tag_motion(T_BAR[0], eps)
    np.testing.assert_allclose(disp, [0.01, 0.02, 0.03], atol=1e-12)
    assert rot == pytest.approx(3.0)


def test_audit_outputs_corrected_map_png_and_json(tmp_path):
    import json as _json

    from estimator.tagmap import parse_tagmap_toml
    from gcs.study.audit import report_table, write_outputs
    T_tags = T_BAR.copy()
    T_tags[2] = moved_pose(T_BAR[2], np.array([-0.05, 0.0, 0.05]), -3.0)
    frames, _ = simulated_flight(T_tags, duration=20.0, seed=5)
    res = audit_flight(SC.camera, MAP, SC.T_cv, frames, SC.Sigma_twist, SC.sigma_px, level=0.01)
    assert res.flagged == [2]
    write_outputs(res, MAP, tmp_path / "m.toml", tmp_path / "a.png", tmp_path / "a.json")
    cm = parse_tagmap_toml((tmp_path / "m.toml").read_text(), "m.toml")
    assert np.linalg.norm(cm[2].T_it[:3, 3] - T_tags[2][:3, 3]) < 0.02
    np.testing.assert_allclose(cm[2].Sigma, res.tags[2].cov, rtol=1e-8, atol=1e-14)
    assert (tmp_path / "a.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rep = _json.loads((tmp_path / "a.json").read_text())
    assert rep["flagged"] == [2] and [t["id"] for t in rep["tags"]] == IDS
    assert "MOVED" in report_table(res).splitlines()[3]


def test_online_audit_forgets_a_hint_after_a_window_and_restarts_on_its_return():
    """A tag in looking_moved restarts the window once while it stays there; gone for longer
    than window_s, its return restarts the window again (the tag may have been moved twice)."""
    frames, _ = simulated_flight(T_BAR.copy(), duration=30.0, seed=6)

    def restarts(hinted):
        oa = OnlineAudit(SC.camera, MAP, SC.T_cv, SC.Sigma_twist, SC.sigma_px, level=0.001, window_s=8.0,
                         every_s=100.0)
        when = []
        for fr in frames:
            n = oa.n_restarts
            oa.add_frame(fr.time, fr.segments, fr.detections, looking_moved=[2] if hinted(fr.time) else [])
            if oa.n_restarts > n:
                when.append(fr.time)
        return when

    assert restarts(lambda t: t >= 2.0) == [2.0]                               # stays: one restart
    assert restarts(lambda t: 2.0 <= t < 5.0 or t >= 20.0) == [2.0, 20.0]      # gone > 8 s, back
    assert restarts(lambda t: 2.0 <= t < 5.0 or t >= 10.0) == [2.0]            # gone < 8 s: same episode


def test_online_audit_starts_a_new_window_across_skipped_frames():
    """Frames the service skips (audit queue full, an overloaded machine) leave intervals the
    next frame's segments do not cover. A window straddling them reads those intervals as no
    motion and blames the perfect map's tags; the online audit starts a new window at each
    gap instead (``n_gaps``) and flags nothing."""
    frames, _ = simulated_flight(T_BAR.copy(), duration=30.0, seed=7)
    kept = [fr for k, fr in enumerate(frames) if not (100 <= k < 130 or 250 <= k < 290)]
    straddling = audit_flight(SC.camera, MAP, SC.T_cv, kept[:200], SC.Sigma_twist, SC.sigma_px, 0.001)
    assert straddling.flagged, "why: the window across the gaps flags tags of a perfect map"
    oa = OnlineAudit(SC.camera, MAP, SC.T_cv, SC.Sigma_twist, SC.sigma_px, level=0.001, window_s=15.0,
                     every_s=5.0)
    payloads = [p for fr in kept if (p := oa.add_frame(fr.time, fr.segments, fr.detections)) is not None]
    assert oa.n_gaps == 2 and len(payloads) >= 3
    assert all(p["moved"] == [] for p in payloads) and oa.moved == []
    oa2 = OnlineAudit(SC.camera, MAP, SC.T_cv, SC.Sigma_twist, SC.sigma_px, level=0.001, window_s=15.0,
                      every_s=5.0)
    for fr in frames:
        oa2.add_frame(fr.time, fr.segments, fr.detections)
    assert oa2.n_gaps == 0                                   # a continuous flight has none

"""The service's estimation core, offline: twists + simulated tag corners in, estimates out.

Uses the scenario module's truth and measurement simulator (no sockets), so that the state
machine, the twist buffer and the filter wiring are checked against ground truth.
"""
from collections import namedtuple

import numpy as np
import pytest

from estimator.frames import map_to_ned
from gcs.config import SCHEMA
from estimator.buffers import TwistBuffer
from estimator.core import COASTING, INITIALIZING, LOST, TRACKING, EstimatorCore
from link.fakevehicle.scenario import load_scenario, simulate_measurements
from link.types import Twist

Det = namedtuple("Det", "tag_id corners")


def _filter_cfg(**kw):
    cfg = {k: o.default for k, o in SCHEMA["filter"].items()}
    cfg.update(kw)
    return cfg


def _fly(core, sc, t_end, rng, dropout=(), extra_tag=False, twist_rate=50.0, boot_us=5_000_000, t_start=0.0):
    """Feed the core like the service does: twists at twist_rate, frames at 30 Hz; the
    vehicle clock reads ``boot_us`` at the flight's t = 0 (it does not start there)."""
    tags = sc.tagmap.ids
    T_it = np.stack([sc.tagmap[i].T_it for i in tags])
    sizes = np.array([sc.tagmap[i].size for i in tags])
    t_tw = t_start
    results = []
    for t in np.arange(t_start, t_end, 1.0 / 30.0):
        while t_tw <= t:
            v, w = sc.trajectory.twist(t_tw)
            core.add_twist(Twist(boot_us + int(t_tw * 1e6), v + rng.normal(scale=sc.sigma_v, size=3),
                                 w + rng.normal(scale=sc.sigma_w, size=3), "test"))
            t_tw += 1.0 / twist_rate
        if any(a <= t < b for a, b in dropout):
            continue
        T_vi = sc.trajectory.pose(t)
        uv, vis = simulate_measurements(sc.camera, sc.T_cv, T_vi, T_it, sizes, sc.sigma_px, rng)
        dets = [Det(i, uv[k]) for k, i in enumerate(tags) if vis[k]]
        if extra_tag:
            dets.append(Det(99, uv[0] + 40.0))  # a tag that is not in the map
        res = core.process_frame(None, boot_us + int(t * 1e6), seq=len(results) + 1, detections=dets)
        results.append((t, res, T_vi))
    return results


def _core(sc, **kw):
    return EstimatorCore(sc.camera, sc.tagmap, sc.T_cv, map_to_ned(), _filter_cfg(**kw))


def test_tracks_sls_and_reports_ned():
    sc = load_scenario("sls")
    rng = np.random.default_rng(0)
    core = _core(sc)
    out = _fly(core, sc, 12.0, rng, extra_tag=True)
    # Starts at the end of the line with one tag in view: waits for a second one (no planar
    # ambiguity), then tracks through the single-tag stretches.
    k0 = next(k for k, (_, res, _) in enumerate(out) if res.state == TRACKING)
    first = out[k0][1]
    assert str(first.events[0]).startswith(f"{INITIALIZING} -> {TRACKING}")
    assert sum(d["used"] for d in first.detections) >= 2
    assert all(res.estimate is None for _, res, _ in out[:k0])
    R_nm = map_to_ned()[:3, :3]
    err = []
    for _t, res, T_vi in out[k0 + 15:]:
        assert res.estimate is not None and res.state == TRACKING
        p_map = -T_vi[:3, :3].T @ T_vi[:3, 3]
        err.append(res.estimate.position_ned - R_nm @ p_map)
    err = np.array(err)
    rmse = np.sqrt(np.mean(np.sum(err ** 2, axis=1)))
    assert rmse < 0.03, rmse
    assert core.counters["tags_unknown"] == len(out)  # tag 99, every frame, never fed to the filter
    assert core.reset_counter == 0


def test_coasting_then_lost_then_reinitialised_with_reset_counter():
    sc = load_scenario("sls")
    rng = np.random.default_rng(1)
    core = _core(sc, max_coast_s=1.0)

    class NoTags:  # frames still arrive during the "dropout" but show no tag
        pass

    tags = sc.tagmap.ids
    T_it = np.stack([sc.tagmap[i].T_it for i in tags])
    sizes = np.array([sc.tagmap[i].size for i in tags])
    states = []
    for k, t in enumerate(np.arange(0.0, 9.0, 1.0 / 30.0)):
        v, w = sc.trajectory.twist(t)
        core.add_twist(Twist(int(t * 1e6), v, w, "test"))
        T_vi = sc.trajectory.pose(t)
        uv, vis = simulate_measurements(sc.camera, sc.T_cv, T_vi, T_it, sizes, 1.0, rng)
        blind = 5.0 <= t < 7.0
        dets = [] if blind else [Det(i, uv[j]) for j, i in enumerate(tags) if vis[j]]
        res = core.process_frame(None, int(t * 1e6), seq=k, detections=dets)
        states.append((t, res.state, res.estimate is not None))
    seq = [s for _, s, _ in states]
    assert COASTING in seq and LOST in seq
    first_coast = next(t for t, s, _ in states if s == COASTING)
    first_lost = next(t for t, s, _ in states if s == LOST)
    assert 5.0 <= first_coast < 5.1 and 6.0 <= first_lost < 6.15
    assert all(not sent for t, s, sent in states if s == LOST)
    assert any(sent for t, s, sent in states if s == COASTING)  # trusted while coasting briefly
    assert states[-1][1] == TRACKING and core.reset_counter == 1


def test_repeated_and_late_frames_are_not_processed_twice():
    sc = load_scenario("sls")
    core = _core(sc)
    rng = np.random.default_rng(2)
    _fly(core, sc, 4.0, rng)
    assert core.t_filter_us is not None
    n = core.counters["frames"]
    res = core.process_frame(None, 10, seq=999, detections=[])  # older than the filter
    assert res.estimate is None and core.counters["frames_late"] == 1
    res = core.process_frame(None, 2_000_000_000, seq=999, detections=[])
    res2 = core.process_frame(None, 2_000_100_000, seq=999, detections=[])  # same frame seq again
    assert res2.estimate is None and core.counters["frames_repeated"] == 1 and core.counters["frames"] == n + 1


def test_twist_buffer_interpolates_between_samples_and_holds_after_the_last():
    buf = TwistBuffer()
    buf.add(Twist(1_000_000, [1, 0, 0], [0, 0, 0.1], "a"))
    buf.add(Twist(1_500_000, [2, 0, 0], [0, 0, 0.2], "a"))
    buf.add(Twist(1_200_000, [9, 0, 0], [0, 0, 0], "late"))  # arrives out of order
    assert buf.out_of_order == 1
    segs = buf.segments(1_100_000, 1_600_000, timeout_us=500_000)
    assert [round(s[0], 6) for s in segs] == [0.1, 0.3, 0.1]
    # [1.1, 1.2]: between 1 (t = 1.0) and 9 (t = 1.2), at its midpoint 1.15: 7; [1.2, 1.5]:
    # between 9 and 2 at 1.35: 5.5; after the last sample, that sample held
    np.testing.assert_allclose([s[1][0] for s in segs], [7.0, 5.5, 2.0], rtol=1e-12)
    np.testing.assert_allclose([s[2][2] for s in segs], [0.025, 0.1, 0.2], rtol=1e-12)
    # a gap longer than the timeout is not bridged: the sample before it is held
    held = buf.segments(1_100_000, 1_200_000, timeout_us=150_000)
    assert held[0][1][0] == 1 and not held[0][3]
    stale = buf.segments(2_000_001, 2_100_000, timeout_us=500_000)
    assert stale[0][3] and not np.any(stale[0][1])


def test_twist_buffer_takes_rates_that_lag_the_motion_at_the_time_they_describe():
    """Rates reported 11 ms late (a low-passed gyro: ATTITUDE's ``time_boot_ms`` is when it was
    sent, its rates the motion 11 ms before): with ``rates_delay_s`` the integral over a frame
    interval matches the true one to a tenth of the error of the rates as stamped; velocities
    are not shifted; with no delay the buffer is what it was."""
    f_hz, dt_us, lag_us = 2.0, 20_000, 11_000
    w_ = 2 * np.pi * f_hz
    late, plain = TwistBuffer(rates_delay_s=0.011), TwistBuffer()
    for k in range(200):
        t = 1_000_000 + k * dt_us
        tw = Twist(t, [t * 1e-6, 0, 0], [0, np.sin(w_ * (t - lag_us) * 1e-6), 0], "ATTITUDE")
        late.add(tw)
        plain.add(tw)
    errs, as_stamped = [], []
    for t0 in range(1_500_000, 4_500_000, 33_333):
        t1 = t0 + 33_333
        true = (np.cos(w_ * t0 * 1e-6) - np.cos(w_ * t1 * 1e-6)) / w_
        segs = late.segments(t0, t1, timeout_us=100_000)
        errs.append(sum(dt * w[1] for dt, _, w, _ in segs) - true)
        as_stamped.append(sum(dt * w[1] for dt, _, w, _ in plain.segments(t0, t1, timeout_us=100_000)) - true)
        np.testing.assert_allclose([v[0] for _, v, _, _ in segs], [v[0] for _, v, _, _ in plain.segments(
            t0, t1, timeout_us=100_000)], rtol=1e-12)
    assert np.max(np.abs(errs)) < 0.1 * np.max(np.abs(as_stamped)), (np.max(np.abs(errs)), np.max(np.abs(as_stamped)))
    # after the newest sample the newest rate is held
    last = late.segments(4_990_000, 5_050_000, timeout_us=100_000)
    assert last[-1][2][1] == pytest.approx(np.sin(w_ * (1_000_000 + 199 * dt_us - lag_us) * 1e-6))
    with pytest.raises(ValueError, match="rates_delay_s"):
        TwistBuffer(rates_delay_s=-0.01)


def test_twist_buffer_integrates_a_sampled_rate_without_the_hold_lag():
    """A pitch rate of 1 rad/s at 2 Hz sampled at 50 Hz, as ATTITUDE streams it: the angle the
    pieces integrate to over one frame interval matches the true integral to well under what
    a zero-order hold gives (which lags the motion by half the sample interval, 10 ms)."""
    f_hz, dt_us = 2.0, 20_000
    buf = TwistBuffer()
    for k in range(200):
        t = 1_000_000 + k * dt_us
        buf.add(Twist(t, [0, 0, 0], [0, np.sin(2 * np.pi * f_hz * t * 1e-6), 0], "ATTITUDE"))
    errs, hold = [], []
    for t0 in range(1_500_000, 4_500_000, 33_333):
        t1 = t0 + 33_333
        segs = buf.segments(t0, t1, timeout_us=100_000)
        got = sum(dt * w[1] for dt, _, w, _ in segs)
        w_ = 2 * np.pi * f_hz
        true = (np.cos(w_ * t0 * 1e-6) - np.cos(w_ * t1 * 1e-6)) / w_
        errs.append(got - true)
        zoh = 0.0                                                    # the hold, for comparison
        i0 = (t0 - 1_000_000) // dt_us
        cuts = [t0] + [1_000_000 + k * dt_us for k in range(i0 + 1, 200) if t0 < 1_000_000 + k * dt_us < t1] + [t1]
        for a, b in zip(cuts[:-1], cuts[1:]):
            ts = 1_000_000 + ((a - 1_000_000) // dt_us) * dt_us
            zoh += (b - a) * 1e-6 * np.sin(w_ * ts * 1e-6)
        hold.append(zoh - true)
    assert np.max(np.abs(errs)) < 0.1 * np.max(np.abs(hold)), (np.max(np.abs(errs)), np.max(np.abs(hold)))


def test_twist_buffer_stays_bounded_without_pruning():
    """Ten minutes of 50 Hz telemetry with the estimator never integrating (no tag in view):
    the buffer keeps the last 2 horizons (10 s) plus the sample held at the cut, and still
    integrates the recent past."""
    buf = TwistBuffer()
    for k in range(30000):
        buf.add(Twist(1_000_000 + 20_000 * k, [k * 1e-4, 0, 0], [0, 0, 0], "a"))
    assert len(buf._t) <= 502 and buf._t[0] <= buf._t[-1] - 2 * buf.horizon_us
    t_end = buf.latest_time()
    segs = buf.segments(t_end - 1_000_000, t_end, timeout_us=100_000)
    assert len(segs) == 50 and not any(s[3] for s in segs)
    assert abs(segs[0][1][0] - (29999 - 50 + 0.5) * 1e-4) < 1e-12   # between samples 29949 and 29950


def _fly_rendered(cores, sc, t0=2.0, t1=6.0, seed=0):
    """Rendered SLS frames at 30 fps through several cores; per core the estimates (or None)
    and the true positions (NED)."""
    from link.fakevehicle.render import Renderer

    ren = Renderer(sc.camera, sc.tagmap, T_cv=sc.T_cv, seed=seed, noise_sigma=1.0)
    out = {key: [] for key in cores}
    truth = []
    T_nm = map_to_ned()
    for k, t in enumerate(np.arange(t0, t1, 1.0 / 30.0)):
        T = sc.trajectory.pose(t)
        img = ren.render(T)
        truth.append(T_nm[:3, :3] @ np.linalg.inv(T)[:3, 3])
        v, w = sc.trajectory.twist(t)
        for key, core in cores.items():
            core.add_twist(Twist(int(t * 1e6) - 1000, v, w, "test"))
            res = core.process_frame(img, int(t * 1e6), seq=k)
            out[key].append(None if res.estimate is None else res.estimate.position_ned)
    return out, truth


def test_tracking_search_boxes_match_full_frame_detection():
    """With rendered frames: searching only around the predicted tags gives the estimates of
    full-frame detection, and it is actually used."""
    from estimator.detect import Detector

    sc = load_scenario("sls")
    cores = {roi: EstimatorCore(sc.camera, sc.tagmap, sc.T_cv, map_to_ned(), _filter_cfg(),
                                Detector(), roi_tracking=roi, full_frame_every=10, direct_tracking=False)
             for roi in (True, False)}
    out, _ = _fly_rendered(cores, sc)
    assert cores[True].counters["detect_boxes"] > 60 and cores[False].counters["detect_boxes"] == 0
    pairs = [(a, b) for a, b in zip(out[True], out[False]) if a is not None or b is not None]
    assert len(pairs) > 100 and all(a is not None and b is not None for a, b in pairs)
    assert max(np.abs(a - b).max() for a, b in pairs) < 1e-6


def test_direct_tracking_finds_the_tags_without_a_marker_search_and_is_as_accurate():
    """Direct tracking (refinement from the predicted corners, the code checked there) finds
    every tag the marker search finds on rendered frames, with no box search at all, and its
    estimates are as close to the truth as full-frame detection's."""
    from estimator.detect import Detector

    sc = load_scenario("sls")
    cores = {key: EstimatorCore(sc.camera, sc.tagmap, sc.T_cv, map_to_ned(), _filter_cfg(), Detector(),
                                roi_tracking=key != "full", full_frame_every=10, direct_tracking=key == "direct")
             for key in ("direct", "boxes", "full")}
    out, truth = _fly_rendered(cores, sc)
    c = cores["direct"].counters
    assert c["detect_tracked"] > 150 and c["detect_boxes"] == 0
    assert c["detections"] >= cores["boxes"].counters["detections"]
    rmse = {}
    for key, est in out.items():
        pairs = [(e, p) for e, p in zip(est, truth) if e is not None]
        assert len(pairs) > 100
        rmse[key] = float(np.sqrt(np.mean([np.sum((e - p) ** 2) for e, p in pairs])))
    assert rmse["direct"] < 0.02 and rmse["direct"] <= 1.2 * rmse["full"] + 0.002, rmse
    both = [(a, b) for a, b in zip(out["direct"], out["full"]) if a is not None and b is not None]
    assert max(np.abs(a - b).max() for a, b in both) < 0.01


def test_the_periodic_full_frame_search_comes_after_the_estimate_and_adds_the_tags_it_finds():
    """With direct tracking the frame due for the full-frame search is tracked like the others
    and the search runs after it (search_new_tags, as the service and the replay call it): a
    tag the camera stopped tracking is found there and tracked from the next frame on. A
    caller that does not call it still gets the search, at the next frame."""
    from estimator.detect import Detector
    from link.fakevehicle.render import Renderer

    sc = load_scenario("sls")
    ren = Renderer(sc.camera, sc.tagmap, T_cv=sc.T_cv, seed=0, noise_sigma=1.0)
    cores = {key: EstimatorCore(sc.camera, sc.tagmap, sc.T_cv, map_to_ned(), _filter_cfg(), Detector(),
                                full_frame_every=10) for key in ("after", "inline")}
    dropped, seen = {}, {}
    for k, t in enumerate(np.arange(2.0, 5.0, 1.0 / 30.0)):
        img = ren.render(sc.trajectory.pose(t))
        v, w = sc.trajectory.twist(t)
        for key, core in cores.items():
            core.add_twist(Twist(int(t * 1e6) - 1000, v, w, "test"))
            ch = core.channels[0]
            if core.state == TRACKING and len(ch.prev_ids) >= 2 and key not in dropped and ch.frames_since_full == 2:
                dropped[key] = (k, max(ch.prev_ids))      # the camera forgets one of its tags
                ch.prev_ids.discard(dropped[key][1])
            full_before, tracking = core.counters["detect_full"], core.state in (TRACKING, COASTING) and ch.prev_ids
            res = core.process_frame(img, int(t * 1e6), seq=k)
            if key == "after":
                assert not (tracking and core.counters["detect_full"] > full_before)   # never in the frame's time
                core.search_new_tags(img)
            if key in dropped and dropped[key][1] in {d.tag_id for d in res.known}:
                seen.setdefault(key, k)
    after, inline = cores["after"].counters, cores["inline"].counters
    assert after["detect_full_after"] >= 5 and inline["detect_full_after"] == 0 and inline["detect_full"] >= 5
    # the dropped tag came back with the next periodic search, a frame later without the call
    assert dropped["after"][0] < seen["after"] <= dropped["after"][0] + 10
    assert dropped["inline"][0] < seen["inline"] <= dropped["inline"][0] + 11
    assert after["detect_tracked"] > inline["detect_tracked"]      # its search frames were tracked


def test_direct_tracking_refuses_a_prediction_that_is_off():
    """Corners predicted a cell away from the tag (or onto another tag's place) do not pass the
    code check: the tag is reported as not found, for a marker search, never as a detection."""
    from estimator.detect import Detector
    from link.fakevehicle.render import Renderer

    sc = load_scenario("sls")
    ren = Renderer(sc.camera, sc.tagmap, T_cv=sc.T_cv, seed=0, noise_sigma=1.0)
    det = Detector()
    img = ren.render(sc.trajectory.pose(3.0))
    full = det.detect(img)
    assert len(full) >= 2
    a, b = full[0], full[1]
    got, missed = det.track(img, {a.tag_id: a.corners})
    assert [d.tag_id for d in got] == [a.tag_id] and missed == []
    assert np.abs(got[0].corners - a.corners).max() < 0.05
    side = float(np.linalg.norm(a.corners[1] - a.corners[0]))
    for shift in (np.array([side / 4, 0.0]), np.array([0.0, side / 3]), np.array([side, side])):
        got, missed = det.track(img, {a.tag_id: a.corners + shift})
        assert got == [] and missed == [a.tag_id], shift
    got, missed = det.track(img, {a.tag_id: b.corners})          # another tag's place
    assert got == [] and missed == [a.tag_id]


def test_schmidt_with_mount_uncertainty_runs_in_the_core():
    """camera.mount_sigma_* reach the Schmidt filter as a consider state: same track,
    a wider (honest) covariance than without."""
    sc = load_scenario("sls")
    out = {}
    for sig in ((0.0, 0.0), (0.02, 2.0)):
        core = EstimatorCore(sc.camera, sc.tagmap, sc.T_cv, map_to_ned(), _filter_cfg(mode="schmidt"),
                             mount_sigma=sig)
        res = _fly(core, sc, 6.0, np.random.default_rng(4))
        t, r, T_vi = [x for x in res if x[1].estimate is not None][-1]
        truth = map_to_ned()[:3, :3] @ (-T_vi[:3, :3].T @ T_vi[:3, 3])
        out[sig] = (np.linalg.norm(r.estimate.position_ned - truth), np.sqrt(np.diag(r.estimate.covariance)[:3]))
    (e0, s0), (e1, s1) = out[(0.0, 0.0)], out[(0.02, 2.0)]
    assert e0 < 0.03 and e1 < 0.03
    assert np.all(s1 > 1.5 * s0)


def test_coast_forecasts_leave_the_filter_at_its_last_frame_and_lose_on_the_callers_clock():
    """During a video gap the service sends forecasts; a frame captured before them that is
    still on its way is used when it comes, and with telemetry gone too the state goes to
    lost after max_coast_s judged on the clock the caller gives."""
    sc = load_scenario("sls")
    rng = np.random.default_rng(4)
    core = _core(sc, max_coast_s=1.0)
    out = _fly(core, sc, 6.0, rng)
    assert out[-1][1].state == TRACKING
    boot_us = 5_000_000
    t_last = out[-1][0]
    t_filter, P_before = core.t_filter_us, core.filter.P[0].copy()
    errs, sig = [], []
    for dt in np.arange(0.05, 0.5, 0.04):  # forecasts, with the twists still coming in
        t = t_last + dt
        v, w = sc.trajectory.twist(t)
        core.add_twist(Twist(boot_us + int(t * 1e6), v, w, "test"))
        res = core.coast(boot_us + int(t * 1e6))
        assert res.state == COASTING and res.estimate is not None
        true_ned = map_to_ned()[:3, :3] @ np.linalg.inv(sc.trajectory.pose(t))[:3, 3]
        errs.append(res.estimate.position_ned - true_ned)
        sig.append(np.sqrt(np.diag(res.estimate.covariance)[:3]))
    assert core.t_filter_us == t_filter and np.array_equal(core.filter.P[0], P_before)  # not moved
    errs, sig = np.array(errs), np.array(sig)
    assert np.all(np.abs(errs) < 3 * sig) and np.max(np.linalg.norm(errs, axis=1)) < 0.05
    assert np.all(np.diff(sig[:, 0]) >= 0)  # the covariance grows with the forecast
    # A frame captured at t_last + 0.1 s (before the forecasts above) arrives now: it is used.
    tags = sc.tagmap.ids
    T_it = np.stack([sc.tagmap[i].T_it for i in tags])
    sizes = np.array([sc.tagmap[i].size for i in tags])
    t = t_last + 0.1
    uv, vis = simulate_measurements(sc.camera, sc.T_cv, sc.trajectory.pose(t), T_it, sizes, sc.sigma_px, rng)
    res = core.process_frame(None, boot_us + int(t * 1e6), seq=10_000,
                             detections=[Det(i, uv[k]) for k, i in enumerate(tags) if vis[k]])
    assert res.state == TRACKING and res.estimate is not None and core.counters["frames_late"] == 0
    # Video and telemetry both stop: forecasts on the caller's clock alone go to lost.
    states = []
    for dt in np.arange(0.1, 1.6, 0.1):
        res = core.coast(boot_us + int((t + dt) * 1e6))
        states.append(None if res is None else (res.state, res.estimate is not None))
    assert states[0] == (COASTING, True)
    k = states.index((LOST, False))
    assert 8 <= k <= 10 and all(s is None for s in states[k + 1:])  # 1.0 s after the last tag; nothing after


def test_a_vehicle_clock_reset_drops_the_old_clock_and_reinitialises():
    """A reboot: the vehicle clock starts again near 0. After reset() nothing of the old clock
    is used (old twists would be 'in the future' of every new frame), the next frames
    re-initialise with reset_counter + 1, and the estimates on the new clock are right."""
    sc = load_scenario("sls")
    rng = np.random.default_rng(5)
    core = _core(sc)
    out = _fly(core, sc, 8.0, rng, boot_us=600_000_000)
    assert out[-1][1].state == TRACKING and core.reset_counter == 0
    events = core.reset("vehicle clock reset")
    assert [str(e) for e in events] == ["tracking -> initializing: vehicle clock reset"] and core.twists.latest_time() is None
    out = _fly(core, sc, 14.0, rng, boot_us=-7_000_000, t_start=8.0)  # t = 8 s is 1 s after the reboot
    k0 = next(k for k, (_, res, _) in enumerate(out) if res.estimate is not None)
    assert out[k0][0] - 8.0 < 0.2 and core.reset_counter == 1 and core.counters["frames_late"] == 0
    err = [np.linalg.norm(res.estimate.position_ned - map_to_ned()[:3, :3] @ np.linalg.inv(T_vi)[:3, 3])
           for _, res, T_vi in out[k0:] if res.estimate is not None]
    assert max(err) < 0.05 and all(res.estimate.time_us < 7_000_000 for _, res, _ in out[k0:] if res.estimate)


def test_frame_size_taken_from_the_stream_or_a_mismatch_refused():
    """A calibration without an image size takes the first frame's; a frame of another size
    than the calibration's is refused (counted, said once), never projected with the wrong K."""
    from estimator.camera import Camera

    sc = load_scenario("sls")
    cam = sc.camera
    unsized = Camera(K=cam.K, width=None, height=None, dist=cam.dist, model=cam.model, name="no size")
    core = EstimatorCore(unsized, sc.tagmap, sc.T_cv, map_to_ned(), _filter_cfg())
    img = np.zeros((cam.height, cam.width), np.uint8)
    core.process_frame(img, 1_000_000, seq=1, detections=[])
    assert (core.camera.width, core.camera.height) == (cam.width, cam.height) and core.filter.camera is core.camera
    core = _core(sc)
    res = core.process_frame(np.zeros((cam.height // 2, cam.width // 2), np.uint8), 1_000_000, seq=1, detections=[])
    assert res.estimate is None and core.counters["frames_wrong_size"] == 1 and core.counters["frames"] == 0
    assert f"{cam.width // 2}x{cam.height // 2}" in core.frame_size_error


def test_single_tag_init_refused_while_its_two_planar_poses_both_fit():
    """One small tag far away: IPPE's two solutions both pass the chi-square test, and the
    wrong one is far off with a small covariance. The core does not initialise from such a
    frame (it waits for a second tag or a closer view); with two tags it does."""
    from estimator.init import init_from_pnp

    sc = load_scenario("sls")
    rng = np.random.default_rng(7)
    tags = sc.tagmap.ids
    T_it = np.stack([sc.tagmap[i].T_it for i in tags])
    sizes = np.array([sc.tagmap[i].size for i in tags])
    core = _core(sc, init_wait_s=0.0)   # would take one tag at once
    n_amb = n_wrong = 0
    for t in np.arange(0.0, 20.0, 0.25):
        T_vi = sc.trajectory.pose(t)
        uv, vis = simulate_measurements(sc.camera, sc.T_cv, T_vi, T_it, sizes, sc.sigma_px, rng)
        for k in np.flatnonzero(vis):
            ids, c = [tags[k]], uv[k][None]
            loose = init_from_pnp(sc.camera, sc.tagmap, sc.T_cv, ids, c, core.fcfg)
            strict = init_from_pnp(sc.camera, sc.tagmap, sc.T_cv, ids, c, core.fcfg, reject_ambiguous=True)
            if loose is not None and strict is None:
                n_amb += 1
                n_wrong += np.linalg.norm(np.linalg.inv(loose[0])[:3, 3] - np.linalg.inv(T_vi)[:3, 3]) > 0.3
            if strict is not None:   # what is kept is right, as its covariance says
                from estimator import lie

                d = lie.se3_log(T_vi @ lie.se3_inverse(strict[0]))
                assert d @ np.linalg.solve(strict[1], d) < 27.9, (t, d)   # chi-square 6 dof, 1e-4
        vis_k = list(np.flatnonzero(vis))
        if len(vis_k) >= 2:   # two tags on one wall far away keep the ambiguity
            ids, c = [tags[k] for k in vis_k[:2]], uv[vis_k[:2]]
            strict = init_from_pnp(sc.camera, sc.tagmap, sc.T_cv, ids, c, core.fcfg, reject_ambiguous=True)
            if strict is not None:
                from estimator import lie

                d = lie.se3_log(T_vi @ lie.se3_inverse(strict[0]))
                assert d @ np.linalg.solve(strict[1], d) < 27.9, (t, d)
    assert n_amb > 10 and n_wrong > 0      # the trap is real in SLS
    # the core: a one-tag frame that is ambiguous is refused, then a two-tag frame initialises
    T_vi = sc.trajectory.pose(0.0)
    uv, vis = simulate_measurements(sc.camera, sc.T_cv, T_vi, T_it, sizes, sc.sigma_px, rng)
    amb = [k for k in np.flatnonzero(vis)
           if init_from_pnp(sc.camera, sc.tagmap, sc.T_cv, [tags[k]], uv[k][None], core.fcfg) is not None
           and init_from_pnp(sc.camera, sc.tagmap, sc.T_cv, [tags[k]], uv[k][None], core.fcfg,
                             reject_ambiguous=True) is None]
    assert amb   # SLS starts with one tag in view, far enough to be ambiguous
    res = core.process_frame(None, 1_000_000, seq=1, detections=[Det(tags[amb[0]], uv[amb[0]])])
    assert res.state == INITIALIZING and core.counters["init_refused"] == 1

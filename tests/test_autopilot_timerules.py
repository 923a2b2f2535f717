"""The fake autopilot's time rules, as PX4's Timesync and ArduPilot's JitterCorrection apply them.

The filters are replayed on simulated time (deterministic); one loopback test checks the
MAVSDK autopilot sends PX4's TIMESYNC requests on its clock and stamps what it receives
with the rules.
"""
from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest

from estimator import lie
from link.fakevehicle.timerules import (
    PX4_CONVERGENCE_WINDOW, JitterCorrection, Px4Timesync, TimeRules,
)

RNG = np.random.default_rng(11)


def _px4_exchange(ts: Px4Timesync, n: int, remote_minus_px4_us: int, rtt_ms=(2.0, 6.0), t0_us=1_000_000,
                  period_us=100_000, jump_at: int | None = None, jump_us: int = 0):
    """n TIMESYNC requests from PX4 at 10 Hz answered by a remote whose clock is PX4's + offset."""
    results = []
    for k in range(n):
        off = remote_minus_px4_us + (jump_us if jump_at is not None and k >= jump_at else 0)
        t_req = t0_us + k * period_us
        rtt = int(RNG.uniform(*rtt_ms) * 1000)
        t_remote = t_req + rtt // 2 + off              # symmetric path
        results.append(ts.update(t_req + rtt, t_remote * 1000, t_req * 1000))
    return results


def test_px4_converges_after_500_used_samples_and_stamps_arrival_before():
    ts = Px4Timesync()
    D = 7_654_321  # remote clock ahead of PX4's by 7.65 s
    _px4_exchange(ts, PX4_CONVERGENCE_WINDOW - 1, D)
    assert not ts.converged
    assert ts.sync_stamp(123, now_us=999_999) == 999_999        # arrival time, the usec is ignored
    _px4_exchange(ts, 1, D, t0_us=60_000_000)
    assert ts.converged and ts.sequence == PX4_CONVERGENCE_WINDOW
    usec = 50_000_000 + D                                      # remote time of validity
    assert abs(ts.sync_stamp(usec, now_us=0) - 50_000_000) < 1000   # PX4 clock, within 1 ms


def test_px4_ignores_round_trips_of_10_ms_and_more():
    ts = Px4Timesync()
    res = _px4_exchange(ts, 600, 1_000_000, rtt_ms=(10.0, 80.0))
    assert set(res) == {"rtt"} and ts.rejected_rtt == 600
    assert not ts.converged and ts.sequence == 0
    assert ts.sync_stamp(5, now_us=42) == 42


def test_px4_resets_after_more_than_10_samples_off_by_100_ms():
    ts = Px4Timesync()
    res = _px4_exchange(ts, 520, 3_000_000, jump_at=510, jump_us=-2_000_000)
    assert res[510:520] == ["deviation"] * 10
    res = _px4_exchange(ts, 1, 1_000_000, t0_us=100_000_000)
    assert res == ["reset"] and ts.resets == 1 and not ts.converged and ts.sequence == 0
    _px4_exchange(ts, PX4_CONVERGENCE_WINDOW, 1_000_000, t0_us=200_000_000)
    assert ts.converged and abs(ts.offset_us + 1_000_000) < 1000


def test_px4_applies_the_offset_a_second_time_when_timesync_and_stamps_are_on_different_clocks():
    """A companion that answers TIMESYNC with its own clock but stamps on the vehicle clock."""
    ts = Px4Timesync()
    companion_minus_px4 = -40_000_000
    _px4_exchange(ts, PX4_CONVERGENCE_WINDOW, companion_minus_px4, t0_us=100_000_000)
    capture_on_px4_clock = 90_000_000
    assigned = ts.sync_stamp(capture_on_px4_clock, now_us=0)
    assert abs((assigned - capture_on_px4_clock) - (-companion_minus_px4)) < 1000   # 40 s off
    # answering on the clock it stamps with: the capture time itself
    ts2 = Px4Timesync()
    _px4_exchange(ts2, PX4_CONVERGENCE_WINDOW, 0)
    assert abs(ts2.sync_stamp(capture_on_px4_clock, 0) - capture_on_px4_clock) < 1000


def test_ardupilot_maps_any_epoch_by_the_smallest_lag():
    jc = JitterCorrection()
    epoch = 3_600_000_000_000          # sender clock: an hour-plus epoch, unrelated to ArduPilot's
    base_lag = 45_000                  # processing + link: vanishes into the offset
    errs = []
    for k in range(400):
        t_local_capture = 10_000_000 + k * 33_333
        arrival = t_local_capture + base_lag + int(RNG.exponential(8_000))
        est = jc.correct(t_local_capture + epoch, arrival)
        errs.append(est - t_local_capture)
    errs = np.array(errs[100:])
    # after the first block the estimate is the capture time + the least lag seen
    assert np.all(errs >= base_lag) and np.all(errs <= base_lag + 3_000)
    rules = TimeRules("ardupilot", ev_delay_ms=base_lag / 1000)
    for k in range(300):
        cap = 10_000_000 + k * 33_333
        assigned = rules.assign_us(cap + epoch, cap + base_lag + int(RNG.exponential(8_000)))
    assert abs(assigned - cap) <= 3_000   # VISO_DELAY_MS = the measured least latency puts it at capture


def test_ardupilot_follows_drift_by_reanchoring_every_100_samples():
    jc = JitterCorrection()
    worst = 0
    for k in range(3000):
        t = 1_000_000 + k * 33_333
        sender = int(t * (1 + 200e-6))                   # sender clock 200 ppm fast
        est = jc.correct(sender, t + 20_000 + int(RNG.exponential(2_000)))
        if k > 200:
            worst = max(worst, abs(est - t - 20_000))
    assert worst < 3_000     # 100 samples x 33 ms x 200 ppm = 0.7 ms of drift per block


def test_ardupilot_clamps_lag_above_500_ms():
    jc = JitterCorrection()
    first = jc.correct(1_000_000, 1_000_000 + 800_000)    # first sample: its lag becomes the offset
    assert first == 1_800_000 and jc.clamped == 0
    est = jc.correct(2_000_000, 2_000_000 + 2_000_000)    # 2 s lag: more than 500 ms behind, clamped
    assert est == 2_000_000 + 2_000_000 - 500_000 and jc.clamped == 1


def test_time_rules_flavours():
    assert TimeRules("ideal").assign_us(123_456, 999_999) == 123_456
    px4 = TimeRules("px4", ev_delay_ms=30)
    assert px4.sends_timesync and px4.assign_us(5, 1_000_000) == 1_000_000 - 30_000
    ap = TimeRules("ardupilot")
    assert ap.ev_delay_ms == 10 and not ap.sends_timesync
    assert ap.assign_us(1_234_567, 2_000_999) % 1000 == 0       # ms resolution
    with pytest.raises(ValueError, match="time rules 'apm'"):
        TimeRules("apm")
    with pytest.raises(ValueError, match="ev_delay_ms"):
        TimeRules("px4", ev_delay_ms=-5)


@pytest.fixture()
def companion():
    """A pymavlink companion on udpin that answers TIMESYNC on (vehicle clock + D) if told to."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    from tests.mavlink_peer import free_udp_port

    port = free_udp_port()
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=197,
                                      dialect="common")
    state = dict(requests=[], clock=None, stop=threading.Event())

    def run():
        while not state["stop"].is_set():
            m = conn.recv_match(type="TIMESYNC", blocking=True, timeout=0.1)
            if m is None or m.tc1 != 0:
                continue
            state["requests"].append((m.ts1, time.monotonic_ns()))
            if state["clock"] is not None:
                conn.mav.timesync_send(state["clock"](), m.ts1)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    yield port, conn, state
    state["stop"].set()
    th.join(2)
    conn.close()


def test_mavsdk_px4_rules_send_timesync_on_its_clock_and_stamp_arrival_before_convergence(companion):
    from link.fakevehicle.autopilot import FakeAutopilot

    port, conn, state = companion
    fake = FakeAutopilot(f"udpout://127.0.0.1:{port}", flavour="px4", time_rules="px4").start()
    D_ns = 2_500_000_000
    try:
        state["clock"] = lambda: fake.vehicle_time_us() * 1000 + D_ns
        t_end = time.monotonic() + 10
        while time.monotonic() < t_end and fake.time_status()["timesync_samples"] < 8:
            time.sleep(0.05)
        st = fake.time_status()
        assert len(state["requests"]) >= 8 and st["timesync_samples"] >= 8, (st, fake.counters.as_dict())
        ts1, got_ns = state["requests"][-1]
        assert abs(ts1 / 1e3 - fake.vehicle_time_us()) < 2e6      # ts1 is the vehicle clock in ns
        assert abs(st["timesync_offset_us"] + D_ns / 1e3) < 5_000  # PX4 clock - companion clock
        assert not st["timesync_converged"]
        n0 = len(fake.reports)
        usec = fake.vehicle_time_us() + D_ns // 1000 - 30_000
        conn.mav.vision_position_estimate_send(usec, 0.0, 0.0, -1.5, 0.0, 0.0, 0.5, [float("nan")] * 21, 0)
        t_end = time.monotonic() + 5
        while time.monotonic() < t_end and len(fake.reports) == n0:
            time.sleep(0.02)
        f = fake.reports[-1].fields
        assert f["_assigned_us"] == f["_arrival_us"]               # not converged: arrival time
    finally:
        fake.stop()


# ----------------------------------------------------------------------------- a constant-latency sender
def _fly_sender(flavour: str, send_delay_ms: float, ev_delay_ms: float, seed: int = 3, n: int = 1500,
                drop_late_us: int | None = None, lateness: list | None = None):
    """Frames at 30 Hz through a pipeline of varying latency, TagNav's hold (link.mavlink.HoldQueue),
    the wifi profile's down link (netem's channel: 30 +/- 8 ms, correlated jitter, 1 % loss) and
    the autopilot's time rules, all on simulated time (us on the vehicle clock). Returns the
    fusion time - capture time of every estimate that arrived (ms), and the pipeline's p95.
    ``drop_late_us``: a held estimate leaving later than its slot by more is not sent (the link's
    rule for an autopilot that stamps on arrival); ``lateness`` collects each arrival's lateness (us)."""
    import random

    from link.fakevehicle.netem import _Channel, profile
    from link.mavlink import HoldQueue

    rng = np.random.default_rng(seed)
    ch = _Channel(profile("wifi").mavlink_down, random.Random(seed))
    rules = TimeRules(flavour, ev_delay_ms=ev_delay_ms)
    hold = HoldQueue(int(send_delay_ms * 1000))
    # decode + detection on a busy machine: 45 ms at least, a long tail (p50 ~ 60, p95 ~ 95 ms)
    pipeline_us = (45_000 + rng.gamma(1.5, 12_000, n)).astype(int)
    events = sorted((10_000_000 + k * 33_333 + int(pipeline_us[k]), k) for k in range(n))
    sends = []                                # (send time, capture time, lateness behind the slot)
    for t_ready, k in events:
        cap = 10_000_000 + k * 33_333
        for c, _late in hold.pop_due(t_ready):   # what fell due meanwhile leaves at its due time
            sends.append((c + hold.delay_us, c, 0))
        if send_delay_ms == 0 or not hold.push(cap, cap, t_ready):
            late = t_ready - cap - hold.delay_us
            if send_delay_ms and drop_late_us is not None and late > drop_late_us:
                continue
            sends.append((t_ready, cap, max(0, late) if send_delay_ms else 0))
    sends += [(c + hold.delay_us, c, 0) for c, _late in hold.pop_due(None)]
    dt = []
    for t_send, cap, late in sorted(sends):
        due = ch.schedule(129, t_send / 1e6)  # a VISION_POSITION_ESTIMATE frame
        if due is None:
            continue
        arrival = int(round(due * 1e6))
        dt.append((rules.assign_us(cap, arrival) - cap) / 1000.0)   # usec = the capture time
        if lateness is not None:
            lateness.append(late)
    return np.array(dt), float(np.percentile(pipeline_us, 95)) / 1000.0


def test_hold_queue_releases_in_due_order_and_reports_late_items():
    from link.mavlink import HOLD_EARLY_US, HoldQueue

    q = HoldQueue(50_000)
    assert q.push(1_000_000, "a", 1_010_000) and q.push(1_005_000, "b", 1_012_000)
    assert not q.push(900_000, "late", 1_000_000) and q.late == 1 and list(q.late_us) == [50_000]
    assert q.pop_due(1_049_000) == [] and q.wait_us(1_049_000) == pytest.approx(1_000 - HOLD_EARLY_US)
    assert q.pop_due(1_050_000) == [("a", 0)] and q.pop_due(1_060_000) == [("b", 5_000)] and len(q) == 0
    assert list(q.release_us) == [0, 5_000]
    q.push(2_000_000, "c", 2_000_000)
    assert q.pop_due(None) == [("c", None)]   # the clock is gone: everything leaves, to be judged
    assert q.wait_us(0) == float("inf")


def test_px4_arrival_stamping_sees_only_the_link_jitter_behind_a_hold():
    """PX4 before convergence stamps arrival - EKF2_EV_DELAY. Sent as soon as ready, the
    pipeline's varying latency is a time error; held to capture + D (D = the pipeline's p95)
    with EKF2_EV_DELAY = D + the link's mean one-way time, what is left is the link's jitter."""
    free, p95 = _fly_sender("px4", 0.0, 0.0)
    ev_free = float(np.median(free))          # the best a constant EKF2_EV_DELAY can do unheld
    free, _ = _fly_sender("px4", 0.0, ev_free)
    d = 5.0 * np.ceil(p95 / 5.0)
    held, _ = _fly_sender("px4", d, d + 30.0)
    assert len(held) > 1400 and len(free) > 1400
    # unheld: the pipeline's spread (gamma tail) stays in; held: 8 ms of link jitter, 95 % within 20 ms
    assert np.percentile(np.abs(free), 95) > 25.0
    assert np.percentile(np.abs(held), 95) <= 20.0 and abs(np.median(held)) <= 3.0
    assert np.mean(np.abs(held) > 20.0) <= 0.06 < np.mean(np.abs(free) > 20.0)


def test_px4_on_arrival_a_late_estimate_is_dropped_and_the_rest_have_an_honest_time_sigma():
    """With D at the pipeline's median, half the estimates are late for their slot; PX4 on arrival
    fuses each one that much late. The link drops those later than ARRIVAL_LATE_MAX_US and folds
    sigma_t = sqrt(jitter^2 + lateness^2) into the rest (link.mavlink.vision.VisionOutput.time_sigma): the time
    errors left are then within 3 sigma_t, as a covariance that says so must be."""
    from link.mavlink import ARRIVAL_LATE_MAX_US

    _, p95 = _fly_sender("px4", 0.0, 0.0)
    d = 60.0                                   # about the pipeline's median: many late ones
    late_sent: list = []
    kept, _ = _fly_sender("px4", d, d + 30.0, lateness=late_sent)
    late_drop: list = []
    dropped, _ = _fly_sender("px4", d, d + 30.0, drop_late_us=ARRIVAL_LATE_MAX_US, lateness=late_drop)
    assert np.percentile(np.abs(kept), 99) > 40.0                       # sent late: fused late
    assert 0.3 * len(kept) < len(dropped) < 0.9 * len(kept)
    assert np.max(late_drop) <= ARRIVAL_LATE_MAX_US
    jitter_ms = 8.0                            # the wifi profile's one-way jitter (what the link measures)
    sigma = np.sqrt(jitter_ms ** 2 + (np.asarray(late_drop) / 1e3) ** 2)
    dt0 = dropped - np.median(dropped)         # EKF2_EV_DELAY set to the median, as time_advice says
    assert np.mean(np.abs(dt0) <= 3 * sigma) >= 0.99
    assert np.percentile(np.abs(dropped), 95) < np.percentile(np.abs(kept), 95)


def test_time_uncertainty_covariance_is_the_pose_motion_over_sigma_t():
    """sigma_t^2 J J^T with J the pose's time derivative: checked against the pose a moving vehicle
    has dt later (finite differences on the ZYX Euler angles of R(t) = R0 exp(w dt))."""
    from link.mavlink import time_uncertainty_covariance

    rpy = np.array([0.3, -0.4, 2.5])
    v_body, w_body = np.array([1.0, -0.5, 0.2]), np.array([0.2, -0.3, 0.5])
    R0 = lie.euler_zyx_to_rotation(*rpy)
    h = 1e-6
    R1 = R0 @ lie.so3_exp(w_body * h)
    rpy1 = np.array(lie.rotation_to_euler_zyx(R1))
    J = np.concatenate([R0 @ v_body, (rpy1 - rpy) / h])
    C0 = np.diag([1e-4] * 3 + [1e-5] * 3)
    C = time_uncertainty_covariance(C0, rpy, v_body, w_body, 0.02)
    np.testing.assert_allclose(C - C0, np.outer(J, J) * 0.02 ** 2, rtol=1e-4, atol=1e-12)
    np.testing.assert_array_equal(time_uncertainty_covariance(C0, rpy, v_body, w_body, 0.0), C0)


def test_ardupilot_behind_a_hold_places_every_estimate_at_its_capture():
    """ArduPilot maps each estimate by the least lag of the last block: behind a hold every
    estimate has the lag D + one-way, so VISO_DELAY_MS = D + the least one-way time puts all of
    them at their capture time, even with D at the pipeline's median (the late ones too)."""
    _, p95 = _fly_sender("ardupilot", 0.0, 0.0)
    for d in (60.0, 5.0 * np.ceil(p95 / 5.0)):
        dt0, _ = _fly_sender("ardupilot", d, 0.0)
        lag = float(np.median(dt0[200:]))    # what the jitter correction settled on: D + least one-way
        assert d <= lag <= d + 30.0
        dt, _ = _fly_sender("ardupilot", d, lag)
        assert np.all(np.abs(dt[200:]) <= 20.0), (d, np.abs(dt[200:]).max())


def test_ardupilot_one_estimate_on_the_old_clock_after_a_boot_puts_the_next_200_half_a_second_back():
    """Why TagNav sends nothing to a silent (rebooting) vehicle: the first sample after ArduPilot's
    boot sets its least lag; one stamped on the old clock (60 s ahead) makes that lag -59.5 s, so
    every later sample is clamped to the 500 ms maximum lag, and the block minimum it re-anchors
    on after 100 samples is that same -59.5 s: two blocks fused half a second early."""
    rules = TimeRules("ardupilot", ev_delay_ms=200.0)
    lag = 200_000                                        # D + one way: what VISO_DELAY_MS covers
    rules.assign_us(60_000_000, 500_000)                 # old clock: usec 60 s, arrived 0.5 s after boot
    caps = range(600_000, 600_000 + 260 * 33_333, 33_333)
    dts = np.array([rules.assign_us(cap, cap + lag) - cap for cap in caps])
    assert np.all(np.abs(dts[:199] + 500_000) <= 1000)   # 199 estimates 500 ms early
    assert np.all(np.abs(dts[199:]) <= 1000)             # then at their capture again
    clean = TimeRules("ardupilot", ev_delay_ms=200.0)
    assert all(abs(clean.assign_us(cap, cap + lag) - cap) <= 1000 for cap in caps)

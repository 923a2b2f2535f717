"""Time sync for real links: the clock filter on simulated time, then the link on loopback UDP.

The simulated link draws each one-way delay from N(30 ms, 8 ms) (a 60 +/- 16 ms round trip,
WiFi-like), loses 2 % of the datagrams each way, and the vehicle clock runs at an offset with
a drift. The real-socket tests use a vehicle that answers TIMESYNC after the same delays, and a
vehicle that reboots or whose clock jumps.
"""
from __future__ import annotations

import heapq
import random
import threading
import time
from statistics import NormalDist

import numpy as np
import pytest

from link.mavlink import MavlinkLink, TimesyncFilter
from tests.mavlink_peer import RawVehicle
from tests.helpers import ManualClock, free_port, wait_for

MS = 1_000_000


class SimLink:
    """TIMESYNC round trips on simulated time (ns): ours starts at t0, the vehicle's is offset and drifts."""

    def __init__(self, seed=0, offset_ns=123_456_789_000, drift=50e-6, d_mean=30 * MS, d_sd=8 * MS, loss=0.02,
                 t0=1_000_000_000_000):
        self.rng = np.random.default_rng(seed)
        self.offset, self.drift, self.d_mean, self.d_sd, self.loss = offset_ns, drift, d_mean, d_sd, loss
        self.t0 = self.t = t0

    def vehicle(self, t_ns):
        return t_ns + self.offset + self.drift * (t_ns - self.t0)

    def true_offset(self, t_ns):
        return self.vehicle(t_ns) - t_ns

    def delay(self):
        return max(1 * MS, self.rng.normal(self.d_mean, self.d_sd))

    def run(self, f: TimesyncFilter, seconds: float, period_s: float = 0.1):
        """Requests every period_s for seconds; yields (result, now) for every answer that arrives."""
        for _ in range(int(round(seconds / period_s))):
            self.t += int(period_s * 1e9)
            ts1 = self.t
            if self.rng.random() < self.loss:
                continue
            up, down = self.delay(), self.delay()
            tc1 = int(self.vehicle(ts1 + up))
            if self.rng.random() < self.loss:
                continue
            now = int(ts1 + up + down)
            yield f.update(tc1, ts1, now), now


@pytest.mark.parametrize("seed", range(5))
def test_converges_within_5s_at_60ms_rtt_with_2pc_loss(seed):
    sim, f = SimLink(seed), TimesyncFilter()
    results = [r for r, _ in sim.run(f, 5.0)]
    now = sim.t
    err_ms = (f.offset_at(now) - sim.true_offset(now)) / MS
    assert f.converged and results.count("ok") >= 40 and "reset" not in results
    assert abs(err_ms) < 3.0, err_ms
    unc_ms = f.uncertainty_ns / MS
    assert 10 < unc_ms < 35 and abs(err_ms) < unc_ms      # about half the best round trip, and it holds
    p50, p95 = f.rtt_percentiles_ms()
    assert 50 < p50 < 70 and p50 < p95 < 100


def test_tracks_drift_over_minutes_at_one_request_a_second():
    sim, f = SimLink(seed=11, drift=50e-6), TimesyncFilter()
    list(sim.run(f, 5.0))
    errs = np.array([abs(f.offset_at(now) - sim.true_offset(now)) / MS for _, now in sim.run(f, 300.0, period_s=1.0)])
    # 50 ppm is 15 ms over those 5 minutes; a single sample is off by 5.7 ms (1 sigma) here
    assert errs.max() < 8.0 and np.median(errs) < 2.0, (errs.max(), np.median(errs))
    assert f.drift_ppm == pytest.approx(50.0, abs=20.0)
    # between samples (1 s apart) the drift term carries the estimate
    t = sim.t + 900 * MS
    assert abs(f.offset_at(t) - sim.true_offset(t)) / MS < 5.0


def test_heavy_tailed_delays_never_look_like_a_jump():
    sim, f = SimLink(seed=3), TimesyncFilter()
    base = sim.delay
    sim.delay = lambda: base() + sim.rng.exponential(60 * MS)       # queueing bursts, up to ~0.5 s
    results = [r for r, _ in sim.run(f, 200.0)]
    assert "reset" not in results and f.resets == 0
    assert results.count("rejected") < 0.02 * len(results)          # round trips above 1 s only
    assert abs(f.offset_at(sim.t) - sim.true_offset(sim.t)) < f.uncertainty_ns


def test_answers_late_in_their_round_trip_after_answers_early_in_theirs_are_the_same_clock():
    """A vehicle that answered at once while our side read late (theta below the offset by half
    each round trip), then answers late while we read at once (theta above it): as far apart as
    the round trips allow, never a clock jump (seen on a loaded machine: a reset and a vision-delay
    advice 22 ms short). The estimate is within half the largest round trip it was made from."""
    f, off, t = TimesyncFilter(), 5_000_000_000, 10 ** 12
    for k in range(12):
        t += 100 * MS
        if k % 4 == 0:    # a fast trip, answered half-way
            r = f.update(t + 50 * MS + off, t, t + 100 * MS)
        else:             # a slow trip, answered 1 ms after the request left
            r = f.update(t + 1 * MS + off, t, t + 202 * MS)
        assert r == "ok", (k, r)
    assert f.offset_ns - off == pytest.approx(-75 * MS, abs=1 * MS)
    for k in range(10):   # now answered 1 ms before ours read it
        t += 100 * MS
        assert f.update(t + 99 * MS + off, t, t + 100 * MS) == "ok", k
    assert f.resets == 0 and abs(f.offset_ns - off) <= 101 * MS


@pytest.mark.parametrize("jump_s", [10.0, -3.0, 0.5])
def test_clock_jump_resets_on_the_third_sample(jump_s):
    sim, f = SimLink(seed=4, loss=0.0), TimesyncFilter()
    list(sim.run(f, 3.0))
    sim.offset += int(jump_s * 1e9)
    results = [r for r, _ in sim.run(f, 0.3)]
    assert results == ["suspect", "suspect", "reset"]             # 0.3 s at the 10 Hz of a suspect clock
    assert abs(f.offset_at(sim.t) - sim.true_offset(sim.t)) < f.uncertainty_ns + 20 * MS
    assert f.resets == 1 and not f.converged                      # starts over from the three samples


@pytest.mark.parametrize("rate", [0.991, 1.02])
def test_a_simulators_clock_at_another_rate_is_tracked_not_taken_as_jumps(rate):
    """PX4's SIH in lockstep runs at 0.99x real time (measured here against PX4's own SITL): the
    offset moves 9 ms a second, a crystal's bound (500 ppm) cannot follow it, and a window's
    mean fell 20 ms behind within seconds: a "clock jump" every 5 s, each a new clock epoch.
    Its rate is taken once a line explains the suspects; the offset then holds to the truth,
    and a real jump on that clock still resets it."""
    sim, f = SimLink(seed=5, drift=rate - 1.0, d_mean=0.3 * MS, d_sd=0.1 * MS, loss=0.0), TimesyncFilter()
    results = [r for r, _ in sim.run(f, 120.0, period_s=1.0)]
    assert "reset" not in results and f.resets == 0 and results.count("rate") == 1, results
    assert f.drift_ppm == pytest.approx((rate - 1.0) * 1e6, abs=50)
    errs = [abs(f.offset_at(now) - sim.true_offset(now)) / MS for _, now in sim.run(f, 30.0, period_s=1.0)]
    assert max(errs) < 1.0, max(errs)
    t = sim.t + 900 * MS   # between samples the rate carries the estimate
    assert abs(f.offset_at(t) - sim.true_offset(t)) / MS < 1.0
    sim.offset += 2_000_000_000   # the simulator restarts its clock: still a jump
    assert [r for r, _ in sim.run(f, 0.3)] == ["suspect", "suspect", "reset"]


def test_a_simulators_pace_that_changes_with_its_load_is_followed():
    """SIH's pace follows its load: 0.993x at rest, 0.991x once the flight loads the machine
    (seen as a clock jump 30 s into a pass before the line was fitted to the last 20 s only)."""
    sim = SimLink(seed=8, drift=-0.007, d_mean=0.3 * MS, d_sd=0.1 * MS, loss=0.0)
    f = TimesyncFilter()
    results = [r for r, _ in sim.run(f, 90.0, period_s=1.0)]
    t_change = sim.t
    base = sim.vehicle

    def slower(t_ns):   # from here on 0.2 % slower still, eased in over 10 s
        x = max(0.0, t_ns - t_change)
        ramp = min(x, 10e9)
        return base(t_ns) - 0.002 * (ramp / 2 if x <= 10e9 else x - 5e9)

    sim.vehicle = slower
    results += [r for r, _ in sim.run(f, 120.0, period_s=1.0)]
    assert "reset" not in results and f.resets == 0, results
    errs = [abs(f.offset_at(now) - (sim.vehicle(now) - now)) / MS for _, now in sim.run(f, 20.0, period_s=1.0)]
    assert max(errs) < 2.0, max(errs)


def test_a_lockstep_simulators_stall_is_followed_not_a_reboot():
    """A lockstep SITL held up by its host stops its clock and goes on from there: its offset
    steps back by the stall for good (seen against PX4's SIH right after it took the origin).
    On a clock at a simulator's pace a step of 60 ms is followed without a reset, the rate kept;
    one of 2 s (a restart) still resets; on a crystal's clock 60 ms is still a jump."""
    sim = SimLink(seed=9, drift=-0.009, d_mean=0.3 * MS, d_sd=0.1 * MS, loss=0.0)
    f = TimesyncFilter()
    results = [r for r, _ in sim.run(f, 40.0, period_s=1.0)]
    assert "rate" in results and "reset" not in results
    drift = f.drift_ppm
    sim.offset -= 60 * MS
    after = [r for r, _ in sim.run(f, 0.3)]
    assert after == ["suspect", "suspect", "slew"] and f.resets == 0 and f.slews == 1 and f.converged
    assert f.drift_ppm == pytest.approx(drift, abs=1.0)
    errs = [abs(f.offset_at(now) - sim.true_offset(now)) / MS for _, now in sim.run(f, 30.0, period_s=1.0)]
    assert max(errs) < 2.0, max(errs)
    sim.offset -= 2_000_000_000
    assert [r for r, _ in sim.run(f, 0.3)] == ["suspect", "suspect", "reset"]

    crystal = SimLink(seed=9, drift=20e-6, d_mean=0.3 * MS, d_sd=0.1 * MS, loss=0.0)
    g = TimesyncFilter()
    list(crystal.run(g, 40.0, period_s=1.0))
    crystal.offset -= 60 * MS
    assert [r for r, _ in crystal.run(g, 0.3)] == ["suspect", "suspect", "reset"]


def test_a_small_jump_on_a_steady_clock_is_a_jump_not_a_rate():
    """25 ms, just past the jump margin, after a minute on a crystal's clock: no line with the
    samples of that minute meets the samples after it."""
    sim, f = SimLink(seed=6, drift=20e-6, d_mean=0.3 * MS, d_sd=0.1 * MS, loss=0.0), TimesyncFilter()
    list(sim.run(f, 60.0, period_s=1.0))
    sim.offset += 25 * MS
    results = [r for r, _ in sim.run(f, 0.3)]
    assert results == ["suspect", "suspect", "reset"], results


def test_round_trip_limit_is_configurable():
    f = TimesyncFilter(max_rtt_ns=100 * MS)
    assert f.update(5 * 10 ** 9, 0, 150 * MS) == "rejected" and f.offset_ns is None
    assert f.update(5 * 10 ** 9, 0, 90 * MS) == "ok" and f.offset_ns == pytest.approx(5e9 - 45 * MS)
    assert TimesyncFilter().max_rtt_ns == 1000 * MS


# ----------------------------------------------------------------------------- real sockets
class DelayingVehicle(threading.Thread):
    """A vehicle behind a slow link: each TIMESYNC request is 'received' d_up after it arrives and
    answered d_down later (both N(30, 8) ms), 2 % lost each way; heartbeats at 2 Hz."""

    def __init__(self, port, offset_us=7_000_000, seed=1, loss=0.02):
        super().__init__(daemon=True)
        self.veh = RawVehicle(port, offset_us=offset_us)
        self.veh.sock.settimeout(0.005)
        self.rng, self.loss = random.Random(seed), loss
        self._stop_ev = threading.Event()

    def delay(self):
        return max(0.001, self.rng.gauss(0.030, 0.008))

    def run(self):
        out, next_hb = [], 0.0
        while not self._stop_ev.is_set():
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + 0.5
                self.veh.heartbeat()
            while out and out[0][0] <= now:
                _, _, msg = heapq.heappop(out)
                self.veh.send(msg)
            for m in self.veh.pump(0.0, answer_timesync=False):
                if m.get_type() == "TIMESYNC" and m.tc1 == 0 and self.rng.random() > 2 * self.loss:
                    # times from the moment the request is read (a stall of this thread only
                    # lengthens the round trip; it must never shorten it)
                    up, down, t_read = self.delay(), self.delay(), time.monotonic()
                    tc1 = (self.veh.clock_us() + int(up * 1e6)) * 1000
                    heapq.heappush(out, (t_read + up + down, id(m), self.veh.enc.timesync_encode(tc1, m.ts1)))

    def stop(self):
        self._stop_ev.set()
        self.join(2.0)
        self.veh.close()


def test_real_link_60ms_rtt_converges_and_reports_its_quality():
    port = free_port()
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", request_rates={})
    link.start()
    veh = DelayingVehicle(port)
    veh.start()
    try:
        assert wait_for(lambda: link.timesync_converged, 10.0), link.counters()
        # a few more samples into the window, then the offset against the vehicle's true clock
        assert wait_for(lambda: link.counters()["timesync_samples"] >= 12, 10.0)
        err_ms = (link.vehicle_time_us() - veh.veh.clock_us()) / 1e3
        c = link.counters()
        # within its own stated uncertainty: half the best round trip, so at most half the median
        # one, and at least half the least of n draws of N(60, 8 sqrt 2) ms that a 1e-4 chance
        # allows (about 5 ms at n = 20); the simulated tests measure the accuracy
        n = c["timesync_samples"]
        least_rtt_ms = 60.0 + 8.0 * np.sqrt(2.0) * NormalDist().inv_cdf(1e-4 / n)
        assert least_rtt_ms / 2 * 1e3 <= c["timesync_uncertainty_us"] <= c["rtt_ms_p50"] / 2 * 1e3, (c, least_rtt_ms)
        assert abs(err_ms) <= c["timesync_uncertainty_us"] / 1e3 + 2.0, (err_ms, c)
        # the round trip is two N(30, 8) ms draws (DelayingVehicle.delay) plus scheduling, which
        # only lengthens it: its median over n samples is at least 60 ms less 4 standard errors
        # of a median (1.2533 x 8 sqrt 2 / sqrt n, 44 ms at n = 12); above, only the CPU bounds it
        least_ms = 60.0 - 4 * 1.2533 * 8.0 * np.sqrt(2.0) / np.sqrt(n)
        assert c["rtt_ms_p50"] >= least_ms and c["rtt_ms_p95"] >= c["rtt_ms_p50"], (c["rtt_ms_p50"], least_ms, n)
        assert c["timesync_rejected"] == 0 and c["clock_epoch"] == 0
    finally:
        veh.stop()
        link.stop()


def clocked_link():
    port = free_port()
    twists, resets = [], []
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", request_rates={}, on_twist=twists.append,
                       on_clock_reset=lambda epoch, why: resets.append((epoch, why)))
    link.start()
    veh = RawVehicle(port, offset_us=100_000_000)       # up for 100 s
    veh.heartbeat()
    if not wait_for(lambda: (veh.pump(0.05), link.timesync_converged)[1], 5.0):
        link.stop()
        raise AssertionError(link.counters())
    return link, veh, twists, resets


def test_vehicle_reboot_is_detected_from_the_streams_and_reported():
    link, veh, twists, resets = clocked_link()
    try:
        for _ in range(5):
            veh.twist()
            veh.pump(0.02)
        assert wait_for(lambda: len(twists) == 5, 10.0)
        veh.offset_us = 2_000_000 - time.monotonic_ns() // 1000     # rebooted: boot clock at 2 s
        veh.twist()                      # ATTITUDE, LOCAL_POSITION_NED back 98 s: suspicious ...
        assert wait_for(lambda: link.counters()["rx_time_back"] == 2, 10.0)
        assert resets == [] and link.clock_epoch == 0
        veh.twist()                      # ... the second ATTITUDE on the new clock: a reboot
        assert wait_for(lambda: resets, 10.0)
        assert resets[0][0] == 1 == link.clock_epoch and "reboot" in resets[0][1]
        # the new clock is synchronised again (fast requests) and its twists are used
        assert wait_for(lambda: (veh.pump(0.05), link.timesync_converged)[1], 5.0)
        assert abs(link.vehicle_time_us() - veh.clock_us()) < 5000
        n = len(twists)
        veh.twist()
        assert wait_for(lambda: len(twists) == n + 1, 10.0)
        assert abs(twists[-1].time_us - veh.clock_us()) < 1e6 and len(resets) == 1
    finally:
        veh.close()
        link.stop()


def test_one_old_frame_is_not_a_reboot():
    link, veh, twists, resets = clocked_link()
    try:
        veh.twist()
        veh.twist(t_us=veh.clock_us() - 30_000_000)      # a replayed/reordered frame from 30 s ago
        veh.twist()
        veh.pump(0.2)
        assert wait_for(lambda: len(twists) == 2, 10.0)
        assert resets == [] and link.clock_epoch == 0 and link.counters()["rx_time_back"] == 2
    finally:
        veh.close()
        link.stop()


def test_timesync_far_off_for_three_samples_resets_the_clock():
    link, veh, twists, resets = clocked_link()
    try:
        veh.offset_us += 10_000_000                        # the vehicle clock jumps 10 s forward
        assert wait_for(lambda: (veh.pump(0.05), resets)[1], 5.0), link.counters()
        c = link.counters()
        assert resets[0][0] == 1 and "TIMESYNC" in resets[0][1]
        assert c["timesync_suspect"] == 2                  # reset on the third far-off answer
        assert abs(link.vehicle_time_us() - veh.clock_us()) < 20_000
    finally:
        veh.close()
        link.stop()


def test_vehicle_timesync_requests_are_answered_on_the_vehicle_clock():
    """PX4 (Timesync.cpp) estimates its own offset from our answers and adds it to every usec we
    send (sync_stamp): answered on the clock the estimates are stamped on, that offset is ~0."""
    link, veh, twists, resets = clocked_link()
    try:
        veh.pump(0.0)
        veh.received.clear()
        t_req = veh.clock_us() * 1000
        veh.send(veh.enc.timesync_encode(0, t_req))
        assert wait_for(lambda: [m for m in veh.pump(0.05, answer_timesync=False) + veh.received
                                 if m.get_type() == "TIMESYNC" and m.ts1 == t_req], 10.0)
        t_back = veh.clock_us() * 1000
        ans = [m for m in veh.received if m.get_type() == "TIMESYNC" and m.ts1 == t_req][0]
        # PX4's offset estimate: (ts1 + now) / 2 - tc1, here within the round trip of 0
        assert abs((t_req + t_back) / 2 - ans.tc1) <= (t_back - t_req) / 2 + 2_000_000
    finally:
        veh.close()
        link.stop()


# ----------------------------------------------------------------------------- constant-latency hold
def _estimate(time_us: int):
    from link.types import VisionEstimate
    return VisionEstimate(time_us=int(time_us), position_ned=[1.0, 2.0, -1.5], rpy=[0.0, 0.0, 0.5],
                          covariance=np.eye(6) * 1e-4, reset_counter=0)


def test_held_estimates_leave_at_their_time_plus_the_delay_never_before():
    """mavlink.send_delay_ms = 300: an estimate handed over 10 ms after its capture waits until
    capture + 300 ms on the vehicle clock; one handed over after 400 ms leaves at once (late)."""
    port = free_port()
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", request_rates={}, send_delay_ms=300.0)
    link.start()
    veh = RawVehicle(port, offset_us=100_000_000)
    veh.heartbeat()
    try:
        assert wait_for(lambda: (veh.pump(0.05), link.timesync_converged)[1], 5.0), link.counters()
        sent = {}
        for k in range(5):
            t = link.vehicle_time_us() - 10_000 - 25_000 * k    # > 20 ms apart: EKF3 keeps each (not decimated)
            sent[t] = "held"
            link.send_vision(_estimate(t))
        t_late = link.vehicle_time_us() - 400_000
        sent[t_late] = "late"
        link.send_vision(_estimate(t_late))
        arrivals = {}

        def collect():
            veh.heartbeat()                       # a vehicle that keeps talking (not a silent one)
            for m in veh.pump(0.01, answer_timesync=True):
                if m.get_type() == "VISION_POSITION_ESTIMATE":
                    arrivals[m.usec] = veh.clock_us()
            return len(arrivals) == len(sent)
        assert wait_for(collect, 5.0), (arrivals, link.counters())
        c = link.counters()
        unc_us = c["timesync_uncertainty_us"] + 1000
        for usec, kind in sent.items():
            # measured on the vehicle's own clock, after the datagram was read: never before due
            assert arrivals[usec] - usec >= (300_000 if kind == "held" else 400_000) - 300 - unc_us, (kind, c)
        assert c["hold"] == dict(held=5, late=1, dropped_clock_reset=0)
        assert c["tx_age_ms_min"] >= 300.0 - 0.3 and c["send_delay_ms"] == 300.0
        assert c["queued_age_ms_p50"] < 300.0 - 0.3 <= c["tx_age_ms_p50"]
        # the least lag ArduPilot will see: measured on our estimate of the vehicle clock, as the
        # hold is, so off by that estimate's error as the arrivals are
        assert c["time_advice"]["viso_delay_ms"] >= 300.0 - 0.3 - unc_us / 1000
    finally:
        veh.close()
        link.stop()


def test_held_estimates_die_with_the_vehicle_clock():
    """A reboot while estimates are held: they were stamped on the old clock and are never sent."""
    link = MavlinkLink("udpin:127.0.0.1:0", request_rates={}, send_delay_ms=100.0)   # not started
    for t in (5_000_000, 5_010_000):
        link.vision.take((_estimate(t), False, False, None, link.clock_epoch))
    assert len(link.vision.held) == 2
    link.clock.reset("vehicle reboot: test")
    c = link.counters()
    assert len(link.vision.held) == 0 and c["hold"]["dropped_clock_reset"] == 2 and c["tx_old_clock"] == 2


def test_send_delay_validation_and_advice():
    from link.mavlink import MavlinkError, send_time_advice
    with pytest.raises(MavlinkError, match="send_delay_ms"):
        MavlinkLink("udpin:127.0.0.1:0", send_delay_ms=-1.0)
    # WiFi, held at 100 ms: PX4 stamps on arrival -> the hold + half the round trip
    a = send_time_advice("PX4", 100.0, (99.8, 100.2, 104.0), 60.0, 44.0)
    assert not a["px4_timesync_converges"] and a["ekf2_ev_delay_ms"] == pytest.approx(130.2)
    assert "EKF2_EV_DELAY = 130" in a["note"]
    # a wired link: PX4 converges, its sync_stamp gives the capture time
    assert send_time_advice("PX4", 0.0, (20.0, 40.0, 60.0), 1.5, 1.0)["ekf2_ev_delay_ms"] == 0.0
    # ArduPilot on a radio: the least lag is above what VISO_DELAY_MS can hold
    a = send_time_advice("ArduPilot", 0.0, (120.0, 160.0, 200.0), 300.0, 280.0)
    assert a["viso_delay_ms"] == 260.0 and a["viso_delay_over_limit"] and "above ArduPilot's 250 ms" in a["note"]
    assert "no estimate" in send_time_advice("ArduPilot", 0.0, None, None, None)["note"]
    # a least one-way time below zero (our clock estimate ahead of the vehicle's stamps) is added as it is
    assert send_time_advice("ArduPilot", 0.0, (20.0, 30.0, 40.0), 1.0, -4.0)["viso_delay_ms"] == 18.0
    assert send_time_advice("ArduPilot", 0.0, (1.0, 30.0, 40.0), 1.0, -4.0)["viso_delay_ms"] == 0.0


def test_least_one_way_time_is_not_clipped_at_zero():
    """A vehicle whose TIMESYNC answers are stamped 10 ms early and late in turn (stamped at its
    loop's time, not on arrival): the offset sits between them, so the requests it stamped early
    arrive, on that offset, about 10 ms before they left, and so does what ArduPilot's least lag
    sees of an estimate stamped on it. The status says so instead of 0.0."""
    port = free_port()
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", request_rates={})
    link.start()
    veh = RawVehicle(port)
    try:
        veh.heartbeat()
        answers = 0

        def stamp_error_us() -> int:   # +10 ms, -10 ms, +10 ms, ... one answer each
            nonlocal answers
            answers += 1
            return 10_000 if answers % 2 else -10_000

        assert wait_for(lambda: (veh.pump(0.02, tc1_offset_us=stamp_error_us),
                                 link.counters()["one_way_ms_min"])[1] is not None, 30.0), link.counters()
        c = link.counters()
        assert c["timesync_resets"] == 0 and c["timesync_samples"] >= 10
        # the second answer (stamped 10 ms early) meets an offset halfway between the first two:
        # its trip reads about rtt / 2 - 10 ms; none can read below -20 ms (the offset within the
        # stamps' +-10 ms) less a round trip
        assert -20.0 - c["rtt_ms_p95"] < c["one_way_ms_min"] < -3.0, c
    finally:
        veh.close()
        link.stop()


@pytest.mark.parametrize("shown_by", ["streams", "timesync"])
def test_no_estimate_reaches_a_silent_vehicle(shown_by):
    """A vehicle that stops talking (rebooting, link down) gets no estimate: one stamped on its old
    clock would reach it booted on a new one (ArduPilot would take its lag as the least). Nor when
    it speaks again, until its clock is seen: two samples of a timed stream, or a TIMESYNC answer."""
    port = free_port()
    clock = ManualClock()   # the link's rules read it: a silence is skipped, not slept
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", request_rates={}, local_clock=clock)
    link.start()
    veh = RawVehicle(port, offset_us=100_000_000)
    try:
        def talk():
            veh.heartbeat()
            veh.twist()
            veh.pump(0.02)
            return link.timesync_converged
        assert wait_for(talk, 5.0), link.counters()
        for _ in range(20):
            talk()
        link.send_vision(_estimate(link.vehicle_time_us() - 5_000))
        assert wait_for(lambda: [m for m in veh.pump(0.02) if m.get_type() == "VISION_POSITION_ESTIMATE"], 10.0)
        clock.advance(1.5)                         # silent: nothing sent, TIMESYNC unanswered
        veh.sock.settimeout(0.001)
        while veh.pump(0.0, answer_timesync=False):
            pass
        link.send_vision(_estimate(link.vehicle_time_us() - 5_000))
        assert wait_for(lambda: link.counters()["tx_vehicle_silent"] == 1, 2.0), link.counters()
        assert not [m for m in veh.pump(0.1, answer_timesync=False) if m.get_type() == "VISION_POSITION_ESTIMATE"]
        # It speaks again, heartbeats only (a rebooting autopilot's first frames), for longer than
        # VEHICLE_RESUME_S: its clock is not seen yet, so still nothing
        for _ in range(10):                        # 0.5 s on the link's clock, each gap a short one
            veh.heartbeat()
            veh.pump(0.02, answer_timesync=False)
            clock.advance(0.05)
        link.send_vision(_estimate(link.vehicle_time_us() - 5_000))
        assert wait_for(lambda: link.counters()["tx_vehicle_silent"] == 2, 2.0), link.counters()
        assert not [m for m in veh.pump(0.1, answer_timesync=False) if m.get_type() == "VISION_POSITION_ESTIMATE"]
        # its clock as it was, in two samples of its timed streams or a TIMESYNC answer: estimates go out again
        for _ in range(3 if shown_by == "streams" else 15):
            veh.heartbeat()
            if shown_by == "streams":
                veh.twist()
            veh.pump(0.03, answer_timesync=shown_by == "timesync")
        link.send_vision(_estimate(link.vehicle_time_us() - 5_000))
        assert wait_for(lambda: [m for m in veh.pump(0.02, answer_timesync=False)
                                 if m.get_type() == "VISION_POSITION_ESTIMATE"], 5.0), link.counters()
        assert link.counters()["tx_vehicle_silent"] == 2
    finally:
        veh.close()
        link.stop()


def test_the_least_one_way_time_is_on_the_offset_of_now_not_of_its_first_trips():
    """Two first answers whose requests took 12 ms to the vehicle (a busy host) pull the offset
    of the first few samples 6 ms ahead; the fast trips after them take it back. The least
    one-way time ArduPilot's mapping sees (the time advice's) is a fast trip's, about 0, not
    what a fast trip measured against that early offset (-3 ms)."""
    from types import SimpleNamespace

    from link.mavlink.clock import ClockSync
    from link.mavlink.wire import Events

    requests: list[int] = []
    clock = ClockSync(Events(), lambda name, *a: requests.append(a[1]) if name == "timesync_send" else None)
    offset_ns = 5_000_000_000
    for k in range(14):
        clock.poll(1000.0 + k)   # a request now (each call far past the last's schedule)
        ts1 = requests[-1]
        up_ns = 12_000_000 if k < 2 else 0
        tc1 = ts1 + up_ns + offset_ns   # the vehicle's clock as the request arrives
        while time.monotonic_ns() < ts1 + up_ns:
            time.sleep(0.001)
        clock.on_TIMESYNC(SimpleNamespace(tc1=tc1, ts1=ts1))
    assert clock.filter.converged
    assert abs(clock.filter.offset_ns - offset_ns) < 1_000_000   # within a fast trip's scheduling
    assert clock.one_way_ms_min() > -1.0
    assert max(clock.down_ns) >= 11_000_000   # the slow trips' own up leg, 12 ms, as it was

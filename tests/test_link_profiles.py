"""End to end over emulated links (link.fakevehicle.netem), scored as each autopilot fuses the estimates.

One short SLS flight per test (<= 20 s) through the real service, fake vehicle (MAVSDK,
H.264) and a loopback relay per link. The assertions are on what a loaded machine does not
change: counts decided by the relay, clocks compared with the true offset, errors against
the truth at the time the autopilot's rules assign, never durations.

Several of these need the service side's time rules for real links (TIMESYNC over round
trips up to 1 s, answers on the clock the estimates are stamped with, rates that fit a
57.6 kbit/s radio, video that survives datagram loss); each says which in its docstring
("Needs:"). They fail until that lands: that is the point of them.
"""
from __future__ import annotations

import math

import numpy as np

from link.fakevehicle.netem import PROFILES
from tests.helpers import assert_frames_accounted, fly_steady

RADIO_BYTES_S = 57_600 / 8


def _fly(link, flavour=None, duration=15.0, vehicle_args=(), overrides=None):
    return fly_steady("sls", duration=duration, log=lambda *_: None, link=link, flavour=flavour,
                      vehicle_args=list(vehicle_args), overrides=overrides or {})


def _true_offset_us(vehicle: dict) -> float:
    """Vehicle clock - CLOCK_MONOTONIC (the service's own clock), from the vehicle's report."""
    c = vehicle["clock"]
    return -c["boot_monotonic_s"] * 1e6 + c["offset_us"]


def _assert_timesync_matches_truth(res):
    """The service's vehicle-clock estimate is within its own stated uncertainty (+2 ms) of the truth."""
    m = res["service"]["mavlink"]
    off, unc = m.get("timesync_offset_us"), m.get("timesync_uncertainty_us")
    assert off is not None and unc is not None, {k: m.get(k) for k in m if "timesync" in k or "rtt" in k}
    err_us = abs(off - _true_offset_us(res["vehicle"]))
    assert err_us <= unc + 2000, (err_us, unc)


def test_wifi_estimates_on_the_vehicle_clock():
    """WiFi (30 +/- 8 ms each way, 1 % loss): time sync over 60 ms round trips, estimates at their capture time.

    Needs: the service's time sync for real links (round trips above 10 ms accepted) and video
    that keeps decoding through 1 % datagram loss.
    """
    res = _fly("wifi", duration=10.0)
    v = res["vehicle"]
    ln = v["link"]
    # the emulated link was really in the way
    assert ln["mavlink"]["up"]["lost"] > 0 and ln["video"]["up"]["lost"] > 0
    assert v.get("estimates", 0) > 0, res["service"]["state"]
    _assert_timesync_matches_truth(res)
    ap = v["autopilot"]
    assert ap["from_the_future"] == 0 and ap["wrong_time"] == 0, ap
    assert ap["position_rmse_m"] <= 0.03
    # 1 % datagram loss costs most of the frames: every frame after a lost datagram waits for
    # the next key frame (docs/video-pipelines.md); forecasts fill in. How many decode is the
    # loss draw against the GOP (a short flight's count spreads by a third of itself), how many of
    # those get an estimate the CPU left; what holds on any draw and machine: every frame sent
    # was decoded, or counted undecodable (corrupt, skipped to the next key frame), or lost
    # whole with its datagrams; and every decoded frame and estimate is accounted for.
    vid = res["service"]["video"]
    lost = ln["video"]["up"]["lost"]
    in_relay = 3      # frames still in the relay's 30 ms + jitter when the vehicle stopped
    assert vid["decoded"] + vid["corrupt"] + vid["skipped"] + lost >= v["frames_sent"] - in_relay, (vid, lost)
    assert vid["decoded"] > 0 and v["estimates"] > 0
    # the status says what the loss cost: the frames refused of the last 10 s, and the camera's
    # key frame every 1/3 s (10 frames at 30 Hz) that bounds each loss's cost
    r = vid["refused_after_loss"]
    assert r["refused"] > 0 and r["units"] > r["refused"] and r["key_frame_interval"] == 10, r
    assert_frames_accounted(res)


def test_wifi_px4_timesync_answers_are_on_the_vehicle_clock():
    """PX4 over WiFi: its 10 Hz TIMESYNC requests are answered on the clock TagNav stamps with.

    PX4's own filter never converges here (every round trip is above its 10 ms gate), so it
    stamps every estimate on arrival; what TagNav controls is that its answers carry the
    vehicle clock (offset about 0, within half a round trip), so that ``sync_stamp`` gives the
    capture time once PX4 does converge, instead of adding the offset a second time, and
    that each estimate leaves a constant time after its capture (``mavlink.send_delay_ms``).

    Needs: the service answering TIMESYNC requests with its vehicle-clock estimate.
    """
    # EKF2_EV_DELAY = D + the profile's 30 ms one way, what time_advice says (checked below)
    res = _fly("wifi", flavour="px4", duration=10.0, overrides={"mavlink.send_delay_ms": 120.0},
               vehicle_args=["--ev-delay-ms", "150"])
    ap = res["vehicle"]["autopilot"]
    assert ap["timesync_answers"] >= 50, ap
    assert ap["timesync_samples"] == 0 and ap["timesync_rejected_rtt"] >= 50    # PX4's 10 ms gate
    assert ap["answer_offset_ms_p50"] <= ap["answer_rtt_ms_p50"] / 2 + 5.0, ap
    v = res["vehicle"]
    assert v.get("estimates", 0) > 0
    assert v["position_rmse_m"] <= 0.03       # at the sender's time of validity
    # held to capture + 120 ms (mavlink.send_delay_ms): none left earlier, and the status says
    # what EKF2_EV_DELAY must be for PX4's arrival stamps (the hold + the link's one-way time)
    m = res["service"]["mavlink"]
    assert m["hold"]["held"] + m["hold"]["late"] >= v["estimates"] and m["tx_age_ms_min"] >= 120.0 - 0.3, m["hold"]
    adv = m["time_advice"]
    assert not adv["px4_timesync_converges"] and adv["ekf2_ev_delay_ms"] >= 120.0 + 15.0, adv
    assert "EKF2_EV_DELAY" in adv["note"]
    # PX4 places each estimate within the link's one-way jitter (8 ms in the profile) of its
    # capture once EKF2_EV_DELAY is set: the sigma sent says so (the time sigma folded in), and
    # covers the error at the time PX4 fuses it
    # one_way_jitter_ms is half the 16-84 % spread of the last one-way trips to the vehicle
    # (link/mavlink/clock.py): for the profile's normal jitter (sd 8 ms down) an estimate of the
    # sd, whose standard error over n trips is 0.96 sd / sqrt(n) (the two sample quantiles'
    # variances p (1 - p) / (n f^2) and their covariance p^2 / (n f^2), at p = 0.16), times
    # sqrt((1 + rho) / (1 - rho)) for trips 100 ms apart (TIMESYNC's rate until it converges) on
    # a jitter correlated over jitter_tau_ms. The machine's scheduling only adds to the trips, so
    # it only widens the spread: the bound is below, 3 standard errors under the sd (a chance of
    # about 1 in 700 of a false failure; 19 trips in this 10 s flight: 1.9 ms), none above.
    # Each estimate's sigma folds in the jitter known when it left, and that estimate moves as
    # trips come in (and with the load), so the status's last jitter is no bound on the
    # window's p95 sigma; that sigma covers the error at the time PX4 fuses it (below).
    from link.mavlink.clock import DOWN_WINDOW, JITTER_MIN_SAMPLES, TIMESYNC_FAST_PERIOD_S

    down = PROFILES["wifi"].mavlink_down
    trips = min(m["timesync_samples"], DOWN_WINDOW)
    rho = math.exp(-TIMESYNC_FAST_PERIOD_S * 1e3 / down.jitter_tau_ms)
    se = 0.96 * down.jitter_ms / math.sqrt(max(1, trips)) * math.sqrt((1 + rho) / (1 - rho))
    assert m["stamps_on_arrival"] and trips >= JITTER_MIN_SAMPLES, (trips, m["stamps_on_arrival"])
    assert m["one_way_jitter_ms"] >= down.jitter_ms - 3 * se, (m["one_way_jitter_ms"], trips, se)
    assert m["time_sigma_ms_p95"] > 0.0
    assert ap["within_3sigma"] >= 0.9, ap


def test_radio_requested_rates_and_estimates_fit_57k6():
    """Radio (57.6 kbit/s, 150 ms, 3 % loss; video on its own WiFi) with ArduPilot's time rules.

    What TagNav asks the autopilot to stream, and what it sends back, fit the radio: no
    datagram waits in the radio's queue long enough to be dropped either way, telemetry up
    under 80 % of the link. ArduPilot maps the estimates by the smallest lag it saw; the
    lag is in its status.

    Needs: stream rates chosen for the link (ATTITUDE / LOCAL_POSITION_NED at 50 Hz and an
    unused HIGHRES_IMU do not fit), estimate output that fits the radio, time sync over
    300+ ms round trips.
    """
    res = _fly("radio", flavour="ardupilot", duration=10.0)
    v = res["vehicle"]
    m = v["link"]["mavlink"]
    assert m["up"]["bytes_per_s_in"] <= 0.8 * RADIO_BYTES_S, m["up"]
    assert m["up"]["dropped_queue"] == 0 and m["down"]["dropped_queue"] == 0, m
    assert v.get("estimates", 0) > 0
    _assert_timesync_matches_truth(res)
    ap = v["autopilot"]
    assert ap["from_the_future"] == 0
    assert v["position_rmse_m"] <= 0.03
    # ArduPilot's lag is the least (arrival - usec) it saw, usec being the capture: at least the
    # video's and the radio's one-way delays less what their normal jitter can take off one
    # datagram (4 sigma over a flight's few thousand samples), whatever the pipeline's own
    # latency on this machine adds
    prof = PROFILES["radio"]
    least_ms = sum(max(0.0, m.delay_ms - 4 * m.jitter_ms) for m in (prof.video_up, prof.mavlink_down))
    assert ap["lag_offset_us"] is not None, ap
    assert ap["lag_offset_us"] >= least_ms * 1e3, (ap["lag_offset_us"], least_ms)


def test_lossy_link_stays_honest_and_says_why():
    """10 % loss in bursts both ways: most H.264 key frames lose a datagram, so most of the
    video cannot be decoded (every frame after a loss depends on what was lost, until the
    next key frame). What TagNav guarantees there: the frames it does decode give estimates
    at the right time and as good as their sigma says, it coasts and goes lost in between
    instead of guessing, re-initialises when video returns, and the status says why.
    (The fix for such a link is on the sender: FEC, a shorter GOP: docs/video-pipelines.md.)

    Needs: time sync over a lossy 60 ms link and video that recovers at the next key frame.
    """
    res = _fly("lossy")
    v, s = res["vehicle"], res["service"]
    # bursts of ~8 datagrams: over 15 s the share lost varies around 10 %; the link was in the way
    assert v["link"]["mavlink"]["up"]["lost"] > 0.02 * v["link"]["mavlink"]["up"]["received"]
    assert v.get("estimates", 0) > 0, s["state"]
    ap = v["autopilot"]
    assert ap["from_the_future"] == 0 and ap["wrong_time"] == 0, ap
    assert v["position_rmse_m"] <= 0.05, {k: v.get(k) for k in ("position_rmse_m", "within_2sigma", "estimates",
                                                                 "sigma_ned_median_m", "position_error_max_m")}
    tr = res["trace"]
    err = np.abs(np.asarray(tr["est"]) - np.asarray(tr["truth"]))
    assert np.mean(np.all(err <= 3 * np.asarray(tr["sigma"]), axis=1)) >= 0.9   # honest through the gaps
    vid = s["video"]
    assert vid["corrupt"] + vid["skipped"] > 0 and vid["decoded"] > 0
    assert vid["unusable"] >= 1 or vid["video_error"] is None   # a long undecodable stretch is reported


def test_camera_on_its_own_epoch_with_mapped_timestamps():
    """A camera whose PTS is the vehicle clock + 1 h drifting 50 ppm, with ``video.timestamps = "mapped"``.

    No estimate is stamped an hour ahead; each one's time is its frame's capture time
    within the 20 ms the scoring allows. Runs on the service's mapped timestamps mode.
    """
    res = _fly(None, duration=10.0, vehicle_args=["--camera-pts-offset", "3600", "--camera-drift-ppm", "50"],
               overrides={"video.timestamps": "mapped", "video.latency_ms": 10.0})
    v = res["vehicle"]
    assert v["camera_clock"]["offset_s"] == 3600.0
    assert v.get("estimates", 0) > 0, res["service"]["video"]
    ap = v["autopilot"]
    assert ap["from_the_future"] == 0 and ap["wrong_time"] == 0, ap
    assert v["position_rmse_m"] <= 0.03


def test_reboot_first_estimate_on_the_new_clock():
    """Autopilot reboot at 5 s (boot clock back to 0, 0.5 s silent): estimates resume on the new clock.

    Needs: the service's reboot handling (detected within 1 s, estimator reset, first
    estimate on the new clock within 3 s, nothing from the old clock sent after it).
    """
    res = _fly(None, duration=15.0, vehicle_args=["--reboot", "5"])
    v = res["vehicle"]
    (rb,) = v["reboots"]
    assert rb["first_estimate_s"] is not None and rb["first_estimate_s"] <= 3.0 + 0.5, rb
    assert rb["old_clock_estimates"] == 0 and rb["max_error_5s_m"] <= 0.5, rb
    assert np.isfinite(v["position_rmse_m"])


def test_reboot_summary_tells_an_old_clock_stamp_from_a_new_one_a_little_ahead():
    """After a reboot at 5 s: a stamp of the old clock read on the new one leads its arrival by
    seconds (old), one on the new clock leads by the new offset's error (100 ms under load: new),
    one before the reboot is old."""
    import threading

    from link.fakevehicle.score import Check, VehicleReport

    class Report(VehicleReport):
        def __init__(self):
            self._lock, self.reboot_times = threading.Lock(), [5.0]

    def check(t, t_arrival):
        return Check(t=t, usec=0, position_ned=np.zeros(3), true_position_ned=np.zeros(3), yaw_error_deg=0.0,
                     latency_ms=0.0, sigma_ned=np.ones(3), reset_counter=0, message="VISION_POSITION_ESTIMATE",
                     t_arrival=t_arrival, assigned_position_error=np.zeros(3))
    old_read_on_new = check(5.0 + 5.2 - 0.1, 5.6)        # usec 5.1 s of the old boot clock, arriving 0.6 s after
    ahead = check(5.7 + 0.1, 5.7)                       # new clock, 100 ms ahead of its arrival
    before = check(4.9, 5.8)
    (rb,) = Report()._reboot_summary([ahead, old_read_on_new, before])
    assert rb["old_clock_estimates"] == 2 and abs(rb["first_estimate_s"] - 0.7) < 1e-9
    assert {s["t"] for s in rb["old_clock_samples"]} == {round(old_read_on_new.t, 4), 4.9}

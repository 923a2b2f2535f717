"""What each autopilot does with TagNav's messages (link/autopilots.py): the numbers defined once,
the fake autopilot's EKF intake (what it keeps, what it drops, the noise EKF3 fuses with), and the
link keeping to them: decimation to each EKF's rate, one message per estimate, the VISO_*_M_NSE
advice and the floor flag, the frame size in the time advice, and the on-sent hook."""
from __future__ import annotations

import ast
import math
import time
from pathlib import Path

import numpy as np
import pytest

import link.autopilots as ap
from link.fakevehicle.autopilot import ExtNavIntake, FakeAutopilot
from link.mavlink import MavlinkLink, send_time_advice
from link.mavlink.vision import VPE_EXTRA_BYTES
from link.types import VisionEstimate
from tests.helpers import ManualClock, wait_for
from tests.mavlink_peer import PymavlinkAutopilot, free_udp_port

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------- the numbers, once
def _module_constants(path: Path) -> dict[str, object]:
    """Module-level NAME = <number literal> assignments of a file."""
    out: dict[str, object] = {}
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.Assign) and isinstance(node.value, ast.Constant) \
                and isinstance(node.value.value, (int, float)) and not isinstance(node.value.value, bool):
            for t in node.targets:
                if isinstance(t, ast.Name):
                    out[t.id] = node.value.value
    return out


AUTOPILOT_NAME = ("AP_", "PX4_", "ARDUPILOT", "EKF", "VISO")


def test_every_autopilot_number_is_written_once_in_link_autopilots():
    """No module of link/ (the link and the fake autopilot) writes an autopilot's number as a
    literal of its own: a constant named after ArduPilot / PX4 / their EKF comes from link/autopilots.py."""
    home = ROOT / "link" / "autopilots.py"
    assert _module_constants(home)["AP_EXTNAV_INTERVAL_MIN_MS"] == 20
    twice = []
    for path in sorted((ROOT / "link").rglob("*.py")):
        if path == home:
            continue
        for name, value in _module_constants(path).items():
            if name.startswith(AUTOPILOT_NAME) or any(k in name for k in ("_EKF", "VISO_", "PX4", "ARDUPILOT")):
                twice.append(f"{path.relative_to(ROOT)}: {name} = {value}")
    assert not twice, "autopilot numbers written outside link/autopilots.py:\n" + "\n".join(twice)


def test_the_finder_sees_a_number_written_twice(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("from link.autopilots import AP_JITTER_MAX_LAG_MS\nPX4_MAX_RTT_MS = 10.0\nAP_X = AP_JITTER_MAX_LAG_MS\n")
    assert _module_constants(f) == {"PX4_MAX_RTT_MS": 10.0}


def test_link_and_fake_autopilot_import_the_same_numbers():
    """Both sides import link.autopilots (the link's vision output, the fake's time rules and intake)."""
    for rel in ("link/mavlink/vision.py", "link/mavlink/link.py", "link/fakevehicle/autopilot.py",
                "link/fakevehicle/timerules.py"):
        tree = ast.parse((ROOT / rel).read_text())
        mods = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
        assert "link.autopilots" in mods, rel
    from link.fakevehicle import timerules
    from link.mavlink import vision
    assert timerules.PX4_MAX_RTT_SAMPLE_US == vision.PX4_MAX_RTT_MS * 1000 == ap.PX4_TIMESYNC_MAX_RTT_US
    assert timerules.AP_CONVERGENCE_LOOPS == vision.AP_LAG_BLOCK == ap.AP_JITTER_CONVERGENCE_LOOPS


# ---------------------------------------------------------------------------------- EKF3's noise
def test_ardupilot_noise_floors_as_ekf3_does():
    cm1 = np.diag([1e-4] * 3 + [1e-4] * 3)     # 1 cm, 0.01 rad
    n = ap.ardupilot_noise(cm1, 0.1, 0.05)
    assert n["pos_err_sent"] == pytest.approx(math.cbrt(3 * 1e-8))   # cbrtf(sq(var) * 3): 3.1 mm
    assert n["horizontal_m"] == n["vertical_m"] == 0.1                # VISO_POS_M_NSE hides it
    assert n["yaw_rad"] == pytest.approx(math.radians(5))             # writeExtNavData's 5 deg
    cm20 = np.diag([0.04] * 3 + [0.09] * 3)    # 20 cm, 0.3 rad
    n = ap.ardupilot_noise(cm20, 0.1, 0.05)
    assert n["horizontal_m"] == n["vertical_m"] == pytest.approx(math.cbrt(3 * 0.04 ** 2))   # 16.9 cm
    assert n["yaw_rad"] == pytest.approx(math.cbrt(3 * 0.09 ** 2))
    s = ap.ardupilot_noise(np.diag([0.0009] * 3 + [1e-4] * 3), 0.1, 0.05, norm="sqrt")   # 3 cm, later masters
    assert s["pos_err_sent"] == pytest.approx(math.sqrt(0.0027)) and s["horizontal_m"] == 0.1
    v = ap.ardupilot_noise(np.diag([1e-4] * 3 + [1e-4] * 3), 0.1, 0.05)
    assert v["vertical_m"] == 0.1                                     # posDownObsNoise floor 0.1 m
    nan = ap.ardupilot_noise(np.diag([np.nan] * 6), 0.2, 0.2)
    assert nan["horizontal_m"] == 0.2 and nan["pos_err_sent"] == 0.0  # no covariance: the parameter
    with pytest.raises(ValueError, match="norm"):
        ap.ardupilot_err([1, 1, 1], "l1")


# ---------------------------------------------------------------------------------- the fake's intake
def test_fake_intake_keeps_what_each_ekf_keeps():
    t60 = [int(round(k * 1e6 / 60)) for k in range(60)]            # a 60 Hz camera, 1 s
    a = ExtNavIntake("ardupilot")
    kept = [t for t in t60 if a.take("VISION_POSITION_ESTIMATE", t, {}) is None]
    assert len(kept) == 30 and a.dropped == {"too_soon": 30}        # EKF3: every second one, 30 Hz
    assert all(b - c >= 20_000 for b, c in zip(kept[1:], kept[:-1], strict=False))
    p = ExtNavIntake("px4")
    assert all(p.take("VISION_POSITION_ESTIMATE", t, {}) is None for t in t60)   # 16.7 ms > 10 ms
    t120 = [int(round(k * 1e6 / 120)) for k in range(120)]
    p = ExtNavIntake("px4")
    assert sum(p.take("VISION_POSITION_ESTIMATE", t, {}) is None for t in t120) == 60   # "EV data too fast"
    for flavour in ("ardupilot", "px4"):                            # ODOMETRY beside VPE, same time
        i = ExtNavIntake(flavour)
        odo = {"frame_id": 20, "child_frame_id": 12}
        for t in range(0, 1_000_000, 40_000):
            assert i.take("VISION_POSITION_ESTIMATE", t, {}) is None
            assert i.take("ODOMETRY", t, odo) == "too_soon"
        assert i.fused == {"VISION_POSITION_ESTIMATE": 25} and i.dropped == {"too_soon": 25}
    a = ExtNavIntake("ardupilot")
    assert a.take("ODOMETRY", 0, {"frame_id": 1, "child_frame_id": 12}) == "odometry_frame"   # NED: ignored
    a.take("VISION_POSITION_ESTIMATE", 100_000, {})
    assert a.take("VISION_POSITION_ESTIMATE", 50_000, {}) is None   # earlier: uint32 wrap, kept
    ideal = ExtNavIntake("ideal")
    assert all(ideal.take("VISION_POSITION_ESTIMATE", 0, {}) is None for _ in range(3))


def _est(t_us, sigma=0.01, rpy=(0.0, 0.0, 0.5)):
    return VisionEstimate(time_us=int(t_us), position_ned=[0.0, 0.0, -1.5], rpy=list(rpy),
                          covariance=np.diag([sigma ** 2] * 3 + [1e-4] * 3))


@pytest.fixture(scope="module")
def ardupilot_pair():
    """The link and the fake ArduPilot (EKF3's intake) on loopback. Its intake judges the estimates
    by their usec (``ideal`` time rules): ArduPilot's jitter correction would judge them by their
    arrival too, and on a loaded machine a stalled thread that sends two at once makes EKF3 drop
    the second (the jitter correction maps both onto one arrival time), which is the machine's
    doing, not the rule tested here."""
    port = free_udp_port()
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", request_rates={"ATTITUDE": 20.0, "LOCAL_POSITION_NED": 20.0})
    link.start()
    # a clock long since boot, so that a series of estimates a second back is on it
    fake = FakeAutopilot(f"udpout://127.0.0.1:{port}", flavour="ardupilot", time_rules="ideal", ext_nav="ardupilot",
                         clock=lambda: time.monotonic_ns() // 1000).start()
    try:
        assert wait_for(lambda: link.connected and link.timesync_converged and link.autopilot == "ArduPilot", 8.0), \
            link.counters()
        yield link, fake
    finally:
        link.stop()
        fake.stop()


def _send_series(link, fake, n, interval_us, odometry=False, sigma=0.01, age_us=30_000):
    """``n`` estimates ``interval_us`` apart (usec), each handed to the link ``age_us`` after its time,
    as a camera's come (ArduPilot's jitter correction maps a burst of them onto one arrival time)."""
    n0 = len(fake.reports)
    t0 = link.vehicle_time_us() + 25_000 - age_us   # 25 ms after the last series: none decimated
    for k in range(n):
        t = t0 + k * interval_us
        while link.vehicle_time_us() < t + age_us:
            time.sleep(0.001)
        link.send_vision(_est(t, sigma), odometry=odometry)
    return n0, t0


def test_link_at_60_hz_sends_what_ekf3_keeps_and_the_fake_drops_none(ardupilot_pair):
    """A 60 Hz camera to ArduPilot: the link sends every second estimate (EKF3 keeps one per 20 ms),
    counts the others, and the fake's EKF3 keeps all it got: the same set an EKF3 fed all 60 keeps."""
    link, fake = ardupilot_pair
    dec0 = link.counters()["tx_decimated"]
    interval = int(round(1e6 / 60))
    n0, t0 = _send_series(link, fake, 60, interval)
    assert wait_for(lambda: len(fake.reports) >= n0 + 30 and link.counters()["tx_decimated"] >= dec0 + 30, 10.0)
    time.sleep(0.3)
    got = fake.reports[n0:]
    assert link.counters()["tx_decimated"] - dec0 == 30 and len(got) == 30
    assert all(r.fields["_fused"] for r in got), [r.fields["_dropped"] for r in got]
    ekf3 = ExtNavIntake("ardupilot")   # all 60, as a real EKF3 would receive them without the decimation
    kept = [t0 + k * interval for k in range(60) if ekf3.take("VISION_POSITION_ESTIMATE", t0 + k * interval, {}) is None]
    assert [r.estimate.time_us for r in got] == kept


def test_odometry_beside_vpe_is_dropped_by_the_fake_as_by_ekf3(ardupilot_pair):
    link, fake = ardupilot_pair
    n0, _ = _send_series(link, fake, 10, 40_000, odometry=True)
    assert wait_for(lambda: len(fake.reports) >= n0 + 20, 10.0)
    got = fake.reports[n0:]
    assert {r.kind for r in got if r.fields["_fused"]} == {"VISION_POSITION_ESTIMATE"}
    assert [r.fields["_dropped"] for r in got if r.kind == "ODOMETRY"] == ["too_soon"] * 10
    st = fake.ext_nav_status()
    assert st["dropped"]["too_soon"] >= 10 and st["fused"]["VISION_POSITION_ESTIMATE"] >= 10
    assert any(r.fields["_ekf_noise"]["horizontal_m"] == 0.1 for r in got if r.fields["_fused"])


def test_noise_advice_and_the_floor_hiding_a_degradation(ardupilot_pair):
    """1 cm for 40 estimates, then 4 cm: EKF3 still fuses at VISO_POS_M_NSE (the cube-root norm of
    4 cm is 2 cm), so the status says the floor hides it; at 20 cm EKF3 sees it and the flag is off."""
    link, fake = ardupilot_pair
    _send_series(link, fake, 40, 30_000, sigma=0.01)
    assert wait_for(lambda: link.counters()["noise_advice"].get("pos_err_sent_m_p50") is not None, 5.0)
    adv = link.counters()["noise_advice"]
    assert adv["recommended_viso_pos_m_nse"] == 0.017   # the norm of three 1 cm sigmas
    assert adv["recommended_viso_yaw_m_nse"] == 0.05
    assert adv["ekf3_horizontal_m"] == 0.1 and adv["ekf3_yaw_rad"] == pytest.approx(math.radians(5), abs=1e-4)
    assert adv["floor_hides_degradation"] is False
    n0, _ = _send_series(link, fake, 12, 30_000, sigma=0.04)
    assert wait_for(lambda: len(fake.reports) >= n0 + 12, 5.0)
    assert wait_for(lambda: link.counters()["noise_advice"]["floor_hides_degradation"], 3.0)
    assert all(r.fields["_ekf_noise"]["horizontal_m"] == 0.1 for r in fake.reports[n0:])   # EKF3 sees 10 cm
    n0, _ = _send_series(link, fake, 12, 30_000, sigma=0.2)
    assert wait_for(lambda: len(fake.reports) >= n0 + 12, 5.0)
    time.sleep(0.2)
    assert link.counters()["noise_advice"]["floor_hides_degradation"] is False
    assert fake.reports[-1].fields["_ekf_noise"]["horizontal_m"] > 0.15   # seen by EKF3


# ---------------------------------------------------------------------------------- the on-sent hook
def test_on_sent_is_called_for_what_left_only():
    """The pymavlink peer receives exactly the estimates on_sent names: not the one too old by the
    time it leaves, not the one 5 ms after the last (EKF3's 20 ms), not one queued before a vehicle."""
    port = free_udp_port()
    sent: list[int] = []
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", on_sent=lambda e: sent.append(e.time_us))
    link.start()
    peer = PymavlinkAutopilot(port).start()
    try:
        assert wait_for(lambda: link.connected and link.timesync_converged, 8.0)
        now = link.vehicle_time_us()
        keep = [now - 100_000, now - 60_000]
        link.send_vision(_est(keep[0]))
        link.send_vision(_est(keep[0] + 5_000))                   # decimated (ArduPilot peer)
        link.send_vision(_est(now - 2_000_000), max_age_ms=500)    # too old when it leaves
        link.send_vision(_est(keep[1]))
        assert wait_for(lambda: len(peer.of_type("VISION_POSITION_ESTIMATE")) >= 2 and len(sent) >= 2, 5.0)
        time.sleep(0.3)
        got = [m.usec for m in peer.of_type("VISION_POSITION_ESTIMATE")]
        assert got == keep and sent == keep
        c = link.counters()
        assert c["tx_decimated"] == 1 and c["tx_too_old"] == 1
    finally:
        link.stop()
        peer.stop()


# ---------------------------------------------------------------------------------- SiK frame size
def test_time_advice_adds_the_frame_size_at_the_link_rate():
    base = send_time_advice("ArduPilot", 0.0, (40.0, 50.0, 60.0), 300.0, 300.0)
    rate = 57_600 / 8.0
    extra = VPE_EXTRA_BYTES / rate * 1e3
    assert VPE_EXTRA_BYTES == 129 - 28 and extra == pytest.approx(14.03, abs=0.01)   # 101 bytes at 57.6 kbit/s
    adv = send_time_advice("ArduPilot", 0.0, (40.0, 50.0, 60.0), 300.0, 300.0, extra)
    assert adv["viso_delay_ms"] == pytest.approx(base["viso_delay_ms"] + extra, abs=0.1)
    assert adv["ekf2_ev_delay_ms"] == pytest.approx(base["ekf2_ev_delay_ms"] + extra, abs=0.1)


def test_viso_delay_advice_matches_ardupilots_least_lag_on_the_radio_profile():
    """Through the `radio` profile's 57.6 kbit/s and 150 ms (its jitter and loss off, frames
    serialised at the rate: a SiK radio's serial side), the VISO_DELAY_MS advice is the least lag
    the fake ArduPilot's jitter correction measures; without the frame-size term it was ~14 ms short."""
    from link.fakevehicle.netem import PROFILES, UdpRelay, with_overrides
    radio = with_overrides(PROFILES["radio"].mavlink_down, jitter_ms=0.0, loss=0.0, burst_bytes=1, queue_ms=1000.0)
    port = free_udp_port()
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", request_rates={"ATTITUDE": 10.0, "LOCAL_POSITION_NED": 10.0},
                       link_kbit_s=radio.rate_bps / 1000.0)
    link.start()
    relay = UdpRelay(("127.0.0.1", port), radio, radio, name="radio").start()
    fake = FakeAutopilot(f"udpout://127.0.0.1:{relay.port}", flavour="ardupilot", time_rules="ardupilot").start()
    try:
        assert wait_for(lambda: link.connected and link.timesync_converged
                        and link.clock.one_way_ms_min() is not None, 20.0), link.counters()
        n0 = len(fake.reports)
        deadline = time.monotonic() + 12.0
        while time.monotonic() < deadline and len(fake.reports) < n0 + 120:
            link.send_vision(_est(link.vehicle_time_us() - 30_000))   # 30 ms old when handed over
            time.sleep(0.05)
        assert len(fake.reports) >= n0 + 100, (len(fake.reports), relay.stats())
        lag_ms = fake.time_status()["lag_offset_us"] / 1e3      # least (arrival - usec): what VISO_DELAY_MS must be
        adv = link.counters()["time_advice"]
        print(f"radio: least lag {lag_ms:.1f} ms, advice {adv['viso_delay_ms']} ms (frame {adv['frame_extra_ms']} ms)")
        assert adv["frame_extra_ms"] == pytest.approx(VPE_EXTRA_BYTES / 7.2, abs=0.1)   # 101 bytes: 14.0 ms
        assert abs(adv["viso_delay_ms"] - lag_ms) < 4.0, (adv, lag_ms)
        assert lag_ms - (adv["viso_delay_ms"] - adv["frame_extra_ms"]) > 9.0, (adv, lag_ms)   # the old advice
    finally:
        fake.stop()
        relay.stop()
        link.stop()


def test_ros2_gets_a_pose_only_once_the_link_sent_it():
    """The service on a real link (raw pymavlink vehicle on loopback) with ROS 2 on a real Zenoh
    session: two tracked frames reach the vehicle and ROS 2; then the vehicle falls silent, the
    core forecasts, the service hands the forecasts to the link, the link's last check drops them
    (tx_vehicle_silent), and ROS 2 publishes none of them either."""
    import socket

    from estimator.core import COASTING, TRACKING
    from link.mavlink import MavlinkLink
    from tests.mavlink_peer import RawVehicle
    from tests.test_one_gate import _scene, _service, _talking, _vision

    from link.fakevehicle.scenario import load_scenario
    sc = load_scenario("sls")
    port = free_udp_port()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        bus_port = s.getsockname()[1]
    svc = _service(sc, port)
    svc.cfg.bus.listen = [f"tcp/127.0.0.1:{bus_port}"]
    svc.cfg.bus.ros2, svc.cfg.bus.ros2_keys, svc.cfg.bus.ros2_stamp = ["pose"], ["bridge"], "vehicle"
    svc._start_bus()
    assert svc.ros2 is not None, svc.errors
    clock = ManualClock()   # the link's rules read it: the vehicle's silence is skipped, not slept
    svc.link = MavlinkLink(svc.cfg.mavlink.url, request_rates={}, on_twist=svc._on_twist, on_sent=svc._on_link_sent,
                           local_clock=clock)
    svc.link.start()
    veh = RawVehicle(port, offset_us=100_000_000)
    try:
        talk = _talking(svc, veh)
        assert wait_for(talk, 5.0), svc.link.counters()
        for _ in range(10):
            talk()
        svc._on_events(svc.core.link_ready("autopilot heartbeat and time sync"))
        (frame,) = _scene(sc, [(sc.camera, sc.T_cv)], min_tags=(2,))
        got = []
        for seq in (1, 2, 3):
            talk()
            res = svc.core.process_frame(None, svc.link.vehicle_time_us() - 20_000, seq, detections=frame)
            svc._send(res, time.perf_counter())
            got += _vision(veh, 0.05)
        assert res.state == TRACKING
        def dropped():   # by the link's last checks (on a loaded machine a check may drop one here too)
            c = svc.link.counters()
            return sum(c[k] for k in ("tx_too_old", "tx_vehicle_silent", "tx_old_clock", "tx_future", "tx_decimated"))
        assert wait_for(lambda: got.extend(_vision(veh, 0.02)) or len(got) + dropped() >= svc.sent, 5.0), \
            svc.link.counters()
        assert wait_for(lambda: svc.ros2.counters["published"] == len(got) >= 1, 3.0), \
            (svc.ros2.counters, len(got), svc.sent)
        clock.advance(0.6)   # silent: no frame, no telemetry, TIMESYNC unanswered
        veh.sock.settimeout(0.001)
        while veh.pump(0.0, answer_timesync=False):
            pass
        handed = svc.sent
        for _ in range(5):   # the service's video gap rule, at the coast rate on the same clock
            clock.advance(0.05)
            svc._coast_if_video_gap(clock.monotonic())
        assert svc.core.state == COASTING and svc.sent - handed >= 3, (svc.sent, handed)   # handed to the link ...
        assert wait_for(lambda: svc.link.counters()["tx_vehicle_silent"] >= 3, 2.0), \
            {k: v for k, v in svc.link.counters().items() if k.startswith("tx_")}   # the drops, not cut off
        assert not _vision(veh, 0.2, answer_timesync=False)                               # ... dropped there
        time.sleep(0.2)
        assert svc.ros2.counters["published"] == len(got), svc.ros2.counters            # and not on ROS 2
    finally:
        veh.close()
        svc.link.stop()
        if svc.bus is not None:
            svc.bus.close()

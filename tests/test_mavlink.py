"""Service side of the MAVLink link (link/mavlink/) against a pymavlink autopilot on loopback,
plus the cross-implementation test against the MAVSDK fake autopilot (tests below)."""
from __future__ import annotations

import time

import numpy as np
import pytest

from estimator import lie
from link.mavlink import HEARTBEAT_TIMEOUT_S, MavlinkError, MavlinkLink, TimesyncFilter, load_signing_key, mavlink2, parse_url
from link.types import VisionEstimate, cov_to_upper, upper_to_cov
from tests.helpers import ManualClock, wait_for
from tests.mavlink_peer import PymavlinkAutopilot, free_udp_port


_RNG = np.random.default_rng(3)   # one stream across calls: every estimate gets its own covariance


def make_estimate(t_us, rng=_RNG):
    A = rng.normal(size=(6, 6))
    return VisionEstimate(time_us=t_us, position_ned=[1.5, -2.25, -3.0], rpy=[0.05, -0.1, 2.0],
                          covariance=A @ A.T * 1e-3 + np.eye(6) * 1e-4, reset_counter=3, quality=77,
                          velocity_ned=[0.5, -0.25, 0.1], velocity_covariance=np.diag([0.01, 0.02, 0.03]))


def assert_cov_plus_time_term(decoded, sent, max_sigma_t_s=0.05, max_rate=3.0):
    """What left is what was sent plus the time-of-validity term (link.mavlink.time_uncertainty_covariance):
    a symmetric rank-1 PSD addition J J^T sigma_t^2, bounded by a speed/rate of ``max_rate`` and ``max_sigma_t_s``."""
    D = np.asarray(decoded, float) - np.asarray(sent, float)
    scale = 1e-6 * np.max(np.abs(sent))                      # float32 on the wire
    np.testing.assert_allclose(D, D.T, atol=scale)
    w = np.linalg.eigvalsh(0.5 * (D + D.T))
    assert w[0] >= -scale and w[-2] <= scale, w              # PSD, one direction only
    assert w[-1] <= 6 * (max_rate * max_sigma_t_s) ** 2 + scale, w


ALL_RATES = {"ATTITUDE": 50.0, "LOCAL_POSITION_NED": 50.0, "HIGHRES_IMU": 50.0}


@pytest.fixture(scope="module")
def pair():
    port = free_udp_port()
    twists, events = [], []
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", on_twist=twists.append, on_event=events.append,
                       request_rates=ALL_RATES, local_clock=ManualClock())
    link.start()
    peer = PymavlinkAutopilot(port).start()
    try:
        assert wait_for(lambda: link.connected and link.timesync_converged and len(twists) > 5, 8.0), \
            link.counters()
        yield link, peer, twists, events
    finally:
        link.stop()
        peer.stop()


def test_identity_rates_and_twist(pair):
    link, peer, twists, events = pair
    hb = wait_for(lambda: peer.of_type("HEARTBEAT"))
    m = hb[-1]
    assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 197)   # default sysid = the vehicle's
    assert m.type == 18 and m.autopilot == 8                      # ONBOARD_CONTROLLER, INVALID
    assert wait_for(lambda: "HIGHRES_IMU" in link.rate_status)
    assert link.rate_status["ATTITUDE"] == "accepted"
    assert link.rate_status["LOCAL_POSITION_NED"] == "accepted"
    assert link.rate_status["HIGHRES_IMU"] == "MAV_RESULT_UNSUPPORTED"  # the peer refuses it: ack checked
    intervals = {int(c.param1): c.param2 for c in peer.of_type("COMMAND_LONG") if c.command == 511}
    assert intervals[30] == pytest.approx(20000.0) and intervals[32] == pytest.approx(20000.0)
    assert link.autopilot == "ArduPilot" and link.target_system == 1
    tw = twists[-1]
    R_ned_body = lie.euler_zyx_to_rotation(*peer.attitude)
    np.testing.assert_allclose(tw.v_body, R_ned_body.T @ np.array(peer.v_ned), atol=1e-6)
    np.testing.assert_allclose(tw.w_body, peer.rates, atol=1e-7)
    # on the vehicle's clock (the peer's clock is 5 s ahead of ours)
    assert abs(tw.time_us - peer.clock_ns() / 1000) < 0.5e6


def test_timesync_offset_matches_vehicle_clock(pair):
    link, peer, *_ = pair
    err_us = link.vehicle_time_us() - peer.clock_ns() / 1000
    assert abs(err_us) < 2000, err_us   # loopback: well under a ms in practice


def test_outputs_decoded_by_peer_field_by_field(pair):
    link, peer, *_ = pair
    est = make_estimate(link.vehicle_time_us())
    link.send_vision(est, odometry=True, speed=True)
    link.send_statustext("state: tracking (" + "x" * 60 + ")", 4)
    link.set_origin(47.3977419, 8.5455938, 488.25)
    assert wait_for(lambda: peer.of_type("VISION_SPEED_ESTIMATE") and peer.of_type("SET_HOME_POSITION")
                    and peer.of_type("SET_GPS_GLOBAL_ORIGIN") and len(peer.of_type("STATUSTEXT")) >= 2, timeout=15.0)
    v = peer.of_type("VISION_POSITION_ESTIMATE")[-1]
    assert v.usec == est.time_us and v.reset_counter == 3
    np.testing.assert_allclose([v.x, v.y, v.z], est.position_ned, rtol=1e-6)
    np.testing.assert_allclose([v.roll, v.pitch, v.yaw], est.rpy, rtol=1e-6)
    assert_cov_plus_time_term(upper_to_cov(v.covariance), est.covariance)
    o = peer.of_type("ODOMETRY")[-1]
    assert (o.frame_id, o.child_frame_id, o.estimator_type, o.quality) == (20, 12, 3, 77)
    R = lie.euler_zyx_to_rotation(*est.rpy)
    np.testing.assert_allclose(o.q, lie.rotation_to_quaternion(R), atol=1e-6)
    np.testing.assert_allclose([o.vx, o.vy, o.vz], R.T @ est.velocity_ned, atol=1e-6)
    np.testing.assert_allclose(o.pose_covariance, v.covariance, rtol=1e-6)   # the same pose, the same covariance
    s = peer.of_type("VISION_SPEED_ESTIMATE")[-1]
    np.testing.assert_allclose([s.x, s.y, s.z], est.velocity_ned, rtol=1e-6)
    np.testing.assert_allclose(np.reshape(s.covariance, (3, 3)), est.velocity_covariance, rtol=1e-6)
    texts = peer.of_type("STATUSTEXT")[-2:]
    assert texts[0].id == texts[1].id != 0 and [t.chunk_seq for t in texts] == [0, 1]
    assert "".join(t.text for t in texts) == "state: tracking (" + "x" * 60 + ")"
    g = peer.of_type("SET_GPS_GLOBAL_ORIGIN")[-1]
    h = peer.of_type("SET_HOME_POSITION")[-1]
    assert (g.latitude, g.longitude, g.altitude) == (473977419, 85455938, 488250)
    assert (h.latitude, h.longitude, h.altitude) == (473977419, 85455938, 488250)
    assert wait_for(lambda: link.origin_state == "confirmed")   # the peer echoed GPS_GLOBAL_ORIGIN
    n, sends = len(peer.of_type("SET_GPS_GLOBAL_ORIGIN")), link.counters()["origin_sends"]
    for _ in range(2):   # past the resend period on the link's clock (not slept), each time until a poll ran
        hb = len(peer.of_type("HEARTBEAT"))
        link.local_clock.advance(1.3)
        assert wait_for(lambda hb=hb: len(peer.of_type("HEARTBEAT")) > hb, 3.0)   # due at once, sent by that poll
    assert len(peer.of_type("SET_GPS_GLOBAL_ORIGIN")) == n <= 2   # confirmed: no more resends
    assert link.counters()["origin_sends"] == sends
    assert link.counters()["origin"] == "confirmed"
    assert wait_for(lambda: not link.clock.vehicle_silent(), 3.0)   # heard again after the skipped time


def test_disconnect_is_seen_and_reported(pair):
    link, peer, twists, events = pair
    n = len(twists)
    peer.stream = False
    time.sleep(0.3)
    n_after = len(twists)
    time.sleep(0.3)
    assert len(twists) == n_after >= n       # streams stopped: no new twists, no crash
    peer.stream = True
    assert wait_for(lambda: len(twists) > n_after)


def test_timesync_filter_follows_clock_jump():
    f = TimesyncFilter(max_rtt_ns=1_000_000_000)
    off = 7_000_000_000
    for k in range(20):
        t = 1_000_000_000 + k * 10_000_000
        assert f.update(t + 500_000 + off, t, t + 1_000_000) == "ok"
    assert f.offset_ns == pytest.approx(off, abs=1)
    assert f.update(10, 0, 1_200_000_000) == "rejected"          # 1.2 s round trip
    jump = off + 2_000_000_000
    res = [f.update(t + 500_000 + jump, t, t + 1_000_000) for t in (2_000_000_000, 2_010_000_000, 2_020_000_000)]
    assert res == ["suspect", "suspect", "reset"] and f.offset_ns == pytest.approx(jump, abs=1)


def test_default_rates_request_only_what_is_used_and_fit_a_radio():
    link = MavlinkLink("udpin:127.0.0.1:0")
    assert set(link.request_rates) == {"ATTITUDE", "LOCAL_POSITION_NED"}   # no HIGHRES_IMU by default
    # a 57.6 kbit/s radio carries ~5760 B/s; the requested telemetry must leave room for the rest
    assert link.requested_bytes_per_s() < 0.75 * 57600 / 10
    assert MavlinkLink("udpin:127.0.0.1:0", request_rates=ALL_RATES).requested_bytes_per_s() > 57600 / 10


def test_reset_counter_wraps_modulo_256():
    assert make_estimate(0).reset_counter == 3
    e = VisionEstimate(0, [0, 0, 0], [0, 0, 0], np.eye(6), reset_counter=256 + 7)
    assert e.reset_counter == 7
    assert VisionEstimate(0, [0, 0, 0], [0, 0, 0], np.eye(6), reset_counter=255).reset_counter == 255
    with pytest.raises(ValueError, match="reset_counter"):
        VisionEstimate(0, [0, 0, 0], [0, 0, 0], np.eye(6), reset_counter=-1)


def test_configuration_errors_name_what(tmp_path):
    bad = tmp_path / "key.bin"
    bad.write_bytes(b"x" * 31)
    with pytest.raises(MavlinkError, match="key.bin.*32 raw bytes"):
        load_signing_key(bad)
    with pytest.raises(MavlinkError, match="cannot read"):
        load_signing_key(tmp_path / "missing.key")
    hexkey = tmp_path / "key.hex"
    hexkey.write_text("ab" * 32 + "\n")
    assert load_signing_key(hexkey) == bytes([0xAB]) * 32
    with pytest.raises(MavlinkError, match="udpin:HOST:PORT"):
        parse_url("udpin:127.0.0.1")
    with pytest.raises(MavlinkError, match="serial device"):
        parse_url("/dev/ttyACM0")
    assert parse_url("/dev/ttyACM0:921600") == ("/dev/ttyACM0", {"baud": 921600})
    assert parse_url("serial:/dev/ttyUSB1,57600") == ("/dev/ttyUSB1", {"baud": 57600})
    assert parse_url("tcpin:127.0.0.1:5760") == ("tcpin:127.0.0.1:5760", {})
    with pytest.raises(MavlinkError, match="request_rates.*'NOPE'"):
        MavlinkLink("udpin:127.0.0.1:0", request_rates={"NOPE": 10})
    with pytest.raises(ValueError, match="time_us"):
        make_estimate(None)
    with pytest.raises(ValueError, match="covariance"):
        VisionEstimate(0, [0, 0, 0], [0, 0, 0], np.eye(5))


def test_covariance_layout_is_upper_triangle_row_major():
    C = np.arange(36.0).reshape(6, 6)
    C = C + C.T
    u = cov_to_upper(C)
    assert len(u) == 21 and u[:6] == list(C[0]) and u[6:11] == list(C[1, 1:]) and u[-1] == C[5, 5]
    np.testing.assert_array_equal(upper_to_cov(u), C)


# ---------------------------------------------------------------------- pymavlink <-> MAVSDK
def moving_truth(t):
    """A slow circle with yaw drift: position, velocity NED, rpy, body rates, accel NED."""
    return (np.array([np.sin(t), 2.0 + np.cos(t), -1.5]), np.array([np.cos(t), -np.sin(t), 0.1]),
            np.array([0.1, -0.05, 0.5 + 0.1 * t]), np.array([0.01, 0.02, 0.1]),
            np.array([-np.sin(t), -np.cos(t), 0.0]))


@pytest.fixture(scope="module")
def mavsdk_pair():
    from link.fakevehicle.autopilot import FakeAutopilot
    port = free_udp_port()
    twists, events, imu = [], [], []
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", on_twist=twists.append, on_event=events.append,
                       on_imu=imu.append, request_rates=ALL_RATES, local_clock=ManualClock())
    link.start()
    fake = FakeAutopilot(f"udpout://127.0.0.1:{port}", truth=moving_truth, flavour="px4").start()
    try:
        assert wait_for(lambda: link.connected and link.timesync_converged and len(twists) > 5 and imu, 8.0), \
            link.counters()
        yield link, fake, twists, events, imu
    finally:
        link.stop()
        fake.stop()


def test_mavsdk_streams_decoded_by_pymavlink(mavsdk_pair):
    link, fake, twists, events, imu = mavsdk_pair
    assert link.autopilot == "PX4"
    assert wait_for(lambda: len(link.rate_status) == 3)
    assert link.rate_status == {"ATTITUDE": "accepted", "LOCAL_POSITION_NED": "accepted", "HIGHRES_IMU": "accepted"}
    assert all(dt == pytest.approx(0.02) for dt in fake.intervals_s.values())
    hb = [h for h in fake.of_type("HEARTBEAT") if h["_component_id"] == 197][-1]
    assert (hb["type"], hb["autopilot"]) == (18, 8)
    tw = twists[-1]
    p, v, rpy, w, _ = moving_truth(tw.time_us / 1e6)
    # LOCAL_POSITION_NED and ATTITUDE are sampled up to a stream period apart: 20 ms of motion
    np.testing.assert_allclose(tw.v_body, lie.euler_zyx_to_rotation(*rpy).T @ v, atol=0.03)
    np.testing.assert_allclose(tw.w_body, w, atol=1e-6)
    s = imu[-1]
    p, v, rpy, w, a = moving_truth(s.time_us / 1e6)
    np.testing.assert_allclose(s.gyro, w, atol=1e-6)
    np.testing.assert_allclose(s.accel, lie.euler_zyx_to_rotation(*rpy).T @ (a - [0, 0, 9.80665]), atol=1e-4)
    assert abs(link.vehicle_time_us() - fake.vehicle_time_us()) < 2000


def test_pymavlink_outputs_decoded_by_mavsdk(mavsdk_pair):
    link, fake, *_ = mavsdk_pair
    t = link.vehicle_time_us()
    p, v, rpy, *_ = moving_truth(t / 1e6)
    A = np.random.default_rng(1).normal(size=(6, 6))
    est = VisionEstimate(t, p, rpy, A @ A.T * 1e-3, reset_counter=4, quality=66, velocity_ned=v)
    n0 = len(fake.reports)
    link.send_vision(est, odometry=True, speed=True)
    link.send_statustext("TagNav: tracking", 6)
    link.set_origin(-33.8688197, 151.2092955, 12.5)
    # everything sent is waited for: the STATUSTEXT leaves through the link's 1 Hz text queue,
    # and on a starved machine it reached MAVSDK after the other messages were checked
    assert wait_for(lambda: len(fake.reports) >= n0 + 2 and all(fake.of_type(t) for t in (
        "SET_HOME_POSITION", "SET_GPS_GLOBAL_ORIGIN", "VISION_SPEED_ESTIMATE", "STATUSTEXT")), timeout=15.0)
    by_kind = {r.kind: r for r in fake.reports[n0:]}
    for _kind, r in by_kind.items():
        assert r.estimate.time_us == t and r.estimate.reset_counter == 4
        np.testing.assert_allclose(r.position_error, 0, atol=1e-6)     # float32 on the wire
        assert r.rotation_error_rad < 1e-6
        assert_cov_plus_time_term(r.estimate.covariance, est.covariance)
    assert set(by_kind) == {"VISION_POSITION_ESTIMATE", "ODOMETRY"}
    o = by_kind["ODOMETRY"].fields
    assert (o["frame_id"], o["child_frame_id"], o["estimator_type"], o["quality"]) == (20, 12, 3, 66)
    np.testing.assert_allclose(by_kind["ODOMETRY"].estimate.velocity_ned, v, atol=1e-6)
    assert o["velocity_covariance"][0] is None                           # NaN: unknown
    sp = fake.of_type("VISION_SPEED_ESTIMATE")[-1]
    np.testing.assert_allclose([sp["x"], sp["y"], sp["z"]], v, rtol=1e-6)
    assert sp["usec"] == t and sp["reset_counter"] == 4
    st = fake.of_type("STATUSTEXT")[-1]
    assert (st["text"], st["severity"]) == ("TagNav: tracking", 6)
    g, h = fake.of_type("SET_GPS_GLOBAL_ORIGIN")[-1], fake.of_type("SET_HOME_POSITION")[-1]
    for m in (g, h):
        assert (m["latitude"], m["longitude"], m["altitude"], m["target_system"]) == (-338688197, 1512092955, 12500, 1)
    assert h["q"] == [1.0, 0.0, 0.0, 0.0]


def test_mavsdk_faults_clock_jump_and_telemetry_loss(mavsdk_pair):
    link, fake, twists, events, _ = mavsdk_pair
    fake.set_clock_offset(5.0)
    assert wait_for(lambda: link.counters()["timesync_resets"] >= 1, 6.0)
    assert any("clock jumped" in e for e in events)
    # the filter restarts from one round trip and re-converges on the next ones (loopback
    # jitter under load can put a single sample a few ms off)
    assert wait_for(lambda: link.timesync_converged
                    and abs(link.vehicle_time_us() - fake.vehicle_time_us()) < 2000, 5.0)
    fake.inject_garbage(200, seed=5)
    fake.set_telemetry_loss(True)
    link.local_clock.advance(HEARTBEAT_TIMEOUT_S)   # no heartbeat for that long: skipped on the link's clock
    assert wait_for(lambda: not link.connected, 5.0)
    assert wait_for(lambda: any("lost" in e for e in events), 10.0)
    def garbage() -> int:   # every injected frame read and counted, the I/O thread still up
        c = link.counters()
        return c["rx_bad_crc"] + c["rx_malformed"] + c["rx_unknown"]
    assert wait_for(lambda: garbage() >= 200, 5.0) and link.running, link.counters()
    fake.set_telemetry_loss(False)
    n = len(twists)
    assert wait_for(lambda: link.connected and len(twists) > n, 5.0)
    fake.set_clock_offset(0.0)


def test_time_sigma_follows_each_autopilots_time_rules():
    """What the link folds into an estimate's covariance as its time-of-validity sigma
    (link.mavlink.vision.VisionOutput.time_sigma), per autopilot, from the one-way jitter it measured."""
    link = MavlinkLink("udpin:127.0.0.1:0")          # not started: no socket
    link.clock.jitter_us, link.clock.rtt_p50_ms = 8_000.0, 62.0
    link.clock.filter._samples.append((0, 0.0, 60_000_000))   # best round trip 60 ms: uncertainty 30 ms
    link.clock.filter._fit()
    link.vehicle.autopilot = "PX4"                    # 62 ms round trips: PX4 stamps on arrival
    assert link.stamps_on_arrival
    assert link.vision.time_sigma(None) == pytest.approx(8_000.0)        # its own clock does not matter
    assert link.vision.time_sigma(6_000) == pytest.approx(10_000.0)      # a known lateness adds
    link.clock.rtt_p50_ms = 4.0                            # a wired link: PX4 converges, keeps our usec
    assert not link.stamps_on_arrival
    assert link.vision.time_sigma(None) == pytest.approx((8_000.0 ** 2 + 30_000.0 ** 2) ** 0.5)
    link.vehicle.autopilot, link.clock.rtt_p50_ms = "ArduPilot", 62.0   # least lag: any sender clock
    assert link.vision.time_sigma(None) == pytest.approx(8_000.0 * 5 ** 0.5)   # its first block of 100
    link.vision.sent_on_clock = 100
    assert link.vision.time_sigma(None) == pytest.approx(8_000.0)


def test_each_counter_belongs_to_one_capability_and_the_status_has_them_all():
    """The link's capabilities count on their own; merged into the status no name may hide another,
    and every counter the status has always carried (link.types.LinkCounters) is there."""
    from dataclasses import fields

    from link.types import LinkCounters

    link = MavlinkLink("udpin:127.0.0.1:0")          # not started: no socket
    names = [n for cap in link._capabilities for n in cap.counters.as_dict()] + list(link.counters_own.as_dict())
    assert len(names) == len(set(names)), sorted(n for n in names if names.count(n) > 1)
    status = link.counters()
    assert {f.name for f in fields(LinkCounters)} <= set(names) <= set(status)
    assert all(status[n] == 0 for n in names)


# ---------------------------------------------------------------------- the EKF origin (issue 30)
ORIGIN = (47.3977419, 8.5455938, 488.25)
ORIGIN_E7 = (473977419, 85455938, 488250)


def test_origin_wiped_by_the_ekf_start_is_noticed_and_sent_again():
    """TagNav up before the autopilot boots, the usual order in the field: ArduPilot takes and echoes
    the origin while EKF3 is starting, and the start discards it. The link sees it go ("EKF3 IMU0
    initialised" after it was sent), sends it again, and ends confirmed by a vehicle that has it;
    an origin the vehicle then loses without a word is found gone by asking for it, and sent again;
    after a reboot (the vehicle clock reset) it is sent again, and again after the new EKF start."""
    from link.fakevehicle.autopilot import FakeAutopilot
    from link.mavlink.text import ORIGIN_LOST_S
    port = free_udp_port()
    events: list[str] = []
    clock = ManualClock()   # the link's rules read it: the origin's time without a report is skipped
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", request_rates={}, on_event=events.append, local_clock=clock)
    link.start()
    link.set_origin(*ORIGIN)
    fake = None
    try:
        assert link.origin_state == "sending" and not link.connected
        fake = FakeAutopilot(f"udpout://127.0.0.1:{port}", flavour="ardupilot", ekf_start_s=3.0).start()

        def settled() -> bool:
            st = fake.origin_status()
            return st["ekf_started"] and st["origin"] is not None and link.origin_state == "confirmed"

        assert wait_for(settled, 20.0), (link.counters(), fake.origin_status())
        log = [what for _, what in fake.origin_status()["log"]]
        assert log[:2] == ["set", "wiped"] and "set" in log[2:], log   # taken early, wiped, taken again
        assert fake.origin == ORIGIN_E7
        c = link.counters()
        assert c["origin_losses"] == 1 and "EKF3 IMU0 initialised" in c["origin_lost_reason"], c
        assert c["origin_confirmations"] == 2 and c["origin_reports"] >= 2 and c["origin_seen_s_ago"] is not None
        assert any(e.startswith("origin lost: the vehicle says 'EKF3 IMU0 initialised'") for e in events)

        fake.forget_origin()   # gone without a STATUSTEXT: only the periodic request can tell
        clock.advance(ORIGIN_LOST_S)   # not reported for that long (the vehicle answers nothing now)
        assert wait_for(lambda: link.counters()["origin_losses"] == 2, 15.0), (link.counters(), fake.origin_status())
        assert "not reported it" in link.counters()["origin_lost_reason"]
        assert wait_for(lambda: fake.origin == ORIGIN_E7 and link.origin_state == "confirmed", 10.0), \
            (link.counters(), fake.origin_status())

        # a reboot: the clock starts again, the origin is gone, and the new EKF start wipes the next one
        n_log = len(fake.origin_status()["log"])
        fake.reboot(-fake.clock() / 1e6)
        assert wait_for(lambda: link.clock_epoch == 1 and settled(), 20.0), (link.counters(), fake.origin_status())
        log = [what for _, what in fake.origin_status()["log"][n_log:]]
        assert log[0] == "rebooted" and "wiped" in log and log[-1] == "set", log
        c = link.counters()
        assert c["origin_losses"] >= 3 and fake.origin == ORIGIN_E7, c
    finally:
        link.stop()
        if fake is not None:
            fake.stop()


def _wire(msg):
    """A message as the link receives it: packed by pymavlink as system 1, decoded from the bytes."""
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    return mavlink2.MAVLink(None).decode(bytearray(msg.pack(mav)))


def test_origin_state_follows_what_the_vehicle_reports():
    """Confirmed only by a matching GPS_GLOBAL_ORIGIN (ArduPilot's cm altitude within tolerance);
    lost on a vehicle clock reset, on another origin, or on an EKF start after it was sent; an EKF
    start before anything was sent changes nothing."""
    link = MavlinkLink("udpin:127.0.0.1:0")          # not started: messages fed as decoded bytes
    assert link.counters()["origin"] == "none"
    link.set_origin(*ORIGIN)
    link.origin.poll(0.0, 1, 1)                      # no heartbeat yet: which autopilot is not known
    assert link.counters()["origin_sends"] == 0 and "no heartbeat" in link.counters()["origin_held_for"]
    link._on_HEARTBEAT(_wire(mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR,
                                                              mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3)))
    link.origin._next = 0.0
    ekf_start = _wire(mavlink2.MAVLink_statustext_message(6, b"EKF3 IMU0 initialised", 0, 0))
    link._on_STATUSTEXT(ekf_start)
    assert link.origin_state == "sending" and link.counters()["origin_losses"] == 0
    link.origin.poll(0.0, 1, 1)                      # one send (no socket: counted as a send error)
    assert link.counters()["origin_sends"] == 1
    echo = _wire(mavlink2.MAVLink_gps_global_origin_message(473977419, 85455938, 488250, 0))
    link._on_GPS_GLOBAL_ORIGIN(echo)
    assert link.origin_state == "confirmed" and link.counters()["origin_reports"] == 1
    link.clock.reset("vehicle reboot: test")
    c = link.counters()
    assert c["origin"] == "lost" and c["origin_losses"] == 1 and "vehicle reboot: test" in c["origin_lost_reason"]
    link._on_GPS_GLOBAL_ORIGIN(echo)
    assert link.origin_state == "confirmed"
    link._on_GPS_GLOBAL_ORIGIN(_wire(mavlink2.MAVLink_gps_global_origin_message(1, 2, 3, 0)))
    assert link.origin_state == "lost" and link.counters()["origin_lost_reason"] == "the vehicle reports another origin"
    link._on_GPS_GLOBAL_ORIGIN(echo)
    link._on_STATUSTEXT(_wire(mavlink2.MAVLink_statustext_message(6, b"EKF3 IMU0 origin set", 0, 0)))
    assert link.origin_state == "confirmed"          # its own report of the origin is no loss
    link._on_STATUSTEXT(ekf_start)
    assert link.origin_state == "lost" and link.counters()["origin_losses"] == 3


def test_a_starting_px4_gets_the_origin_only_once_its_ekf2_runs():
    """PX4 takes an origin sent while it boots, before EKF2's filter starts, and every height
    after is off by the origin's altitude (PX4's SITL: LOCAL_POSITION_NED z +488 m, the vehicle
    climbed away in OFFBOARD). So a PX4 whose heartbeat says MAV_STATE_UNINIT (its pre-flight
    checks not yet passed) and whose clock reads under 10 s gets none; at STANDBY it does, after
    2 s of asking whether it has one; one that reports it (a service restarted in flight, where a
    second origin did the same to EKF2's heights) is not sent it again. An ArduPilot gets it at
    once whatever its state."""
    def hb(autopilot, state):
        return _wire(mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, autopilot, 0, 0, state, 3))

    link = MavlinkLink("udpin:127.0.0.1:0")
    link.set_origin(*ORIGIN)
    link._on_HEARTBEAT(hb(mavlink2.MAV_AUTOPILOT_PX4, mavlink2.MAV_STATE_UNINIT))
    assert link.vehicle.autopilot == "PX4"
    for k in range(5):
        link.origin.poll(float(k), 1, 1)
    c = link.counters()
    assert c["origin_sends"] == 0 and c["origin"] == "sending" and "EKF2" in c["origin_held_for"], c
    link._on_HEARTBEAT(hb(mavlink2.MAV_AUTOPILOT_PX4, mavlink2.MAV_STATE_STANDBY))
    link.origin.poll(10.0, 1, 1)                       # first it asks whether the vehicle has one
    link.origin.poll(11.0, 1, 1)
    c = link.counters()
    assert c["origin_sends"] == 0 and c["origin_held_for"] is None, c
    link.origin.poll(12.0, 1, 1)                       # none reported in 2 s: sent
    c = link.counters()
    assert c["origin_sends"] == 1, c
    link.clock.reset("vehicle reboot: test")           # its STANDBY was before the reboot
    link.origin.poll(20.0, 1, 1)
    c = link.counters()
    assert c["origin_sends"] == 1 and c["origin"] == "sending" and "EKF2" in c["origin_held_for"], c

    restarted = MavlinkLink("udpin:127.0.0.1:0")     # a service restarted in flight: the PX4 has it
    restarted.set_origin(*ORIGIN)
    restarted._on_HEARTBEAT(hb(mavlink2.MAV_AUTOPILOT_PX4, mavlink2.MAV_STATE_ACTIVE))
    restarted.origin.poll(0.0, 1, 1)
    lat, lon, alt = ORIGIN
    restarted._on_GPS_GLOBAL_ORIGIN(_wire(mavlink2.MAVLink_gps_global_origin_message(
        int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)), 0)))
    for k in range(1, 6):
        restarted.origin.poll(float(k), 1, 1)
    c = restarted.counters()
    assert c["origin"] == "confirmed" and c["origin_sends"] == 0, c

    other = MavlinkLink("udpin:127.0.0.1:0")
    other.set_origin(*ORIGIN)
    other._on_HEARTBEAT(hb(mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink2.MAV_STATE_UNINIT))
    other.origin.poll(0.0, 1, 1)
    assert other.counters()["origin_sends"] == 1


def test_a_streaming_autopilot_is_asked_for_its_heartbeat():
    """TagNav started while the autopilot flies: the vehicle streams ATTITUDE but its next
    heartbeat is up to a second away. The link asks for it (MAV_CMD_REQUEST_MESSAGE to the
    frame's sender) and pins the vehicle from the answer; an autopilot that sends heartbeats
    only when asked is connected at all only so."""
    import threading

    from pymavlink import mavutil

    port = free_udp_port()
    link = MavlinkLink(f"udpin:127.0.0.1:{port}")
    link.start()
    ap = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1,
                                    dialect="common")
    asked: list = []
    stop = threading.Event()

    def autopilot():
        while not stop.is_set():
            ap.mav.attitude_send(int(time.monotonic() * 1e3) & 0xFFFFFFFF, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
            m = ap.recv_match(type="COMMAND_LONG", blocking=True, timeout=0.02)
            if m is not None and m.command == mavlink2.MAV_CMD_REQUEST_MESSAGE and int(m.param1) == 0:
                asked.append((m.target_system, m.target_component))
                ap.mav.heartbeat_send(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0)

    th = threading.Thread(target=autopilot, daemon=True)
    th.start()
    try:
        assert wait_for(lambda: link.connected, 5.0), link.counters()
        assert asked and asked[0] == (1, 1)
        assert link.target_system == 1 and link.autopilot == "ArduPilot"
    finally:
        stop.set()
        th.join(2.0)
        link.stop()
        ap.close()

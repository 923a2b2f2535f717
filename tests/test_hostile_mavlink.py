"""Hostile peers against the service's MAVLink link on loopback UDP.

Each test runs one attack with real sockets: a pymavlink autopilot (tests/mavlink_peer.py) is
the vehicle, and the attacker is another socket sending crafted MAVLink 2 bytes. What must
hold: the attacker receives nothing, cannot lock the vehicle out, cannot move the clock or
the twists the motion model sees, and every such event is counted and logged once.
"""
from __future__ import annotations

import logging
import socket
import time

import numpy as np

from link.mavlink import MavlinkLink
from tests.mavlink_peer import PymavlinkAutopilot, RawVehicle
from tests.helpers import ManualClock, free_port, wait_for
from tests.test_mavlink import make_estimate

KEY = bytes(range(32))
RATES = {"ATTITUDE": 50.0, "LOCAL_POSITION_NED": 50.0}


def start_pair(peer_kw=None, **link_kw):
    port = free_port()
    twists, events = [], []
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", on_twist=twists.append, on_event=events.append,
                       request_rates=RATES, **link_kw)
    link.start()
    peer = PymavlinkAutopilot(port, **(peer_kw or {})).start()
    ok = wait_for(lambda: link.connected and link.timesync_converged and len(twists) > 5, 8.0)
    if not ok:
        link.stop()
        peer.stop()
        raise AssertionError(f"pair did not come up: {link.counters()}")
    return link, peer, twists, events


def received_nothing(sock: socket.socket, seconds: float) -> bool:
    sock.settimeout(seconds)
    try:
        sock.recvfrom(65535)
    except (TimeoutError, socket.timeout, BlockingIOError):
        return True
    return False


def test_junk_senders_never_become_recipients():
    link, peer, twists, events = start_pair()
    junk = RawVehicle(link.port, system_id=200, component_id=190)   # a "GCS" that says hello
    try:
        junk.send(junk.enc.heartbeat_encode(6, 8, 0, 0, 4))
        junk.sock.sendto(b"\x00hello", junk.dest)
        many = []
        for k in range(2000):   # 2000 one-datagram senders (pymavlink's udpin would keep them all)
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.sendto(b"\xfd\x01", ("127.0.0.1", link.port))
            if k < 50:
                many.append(s)    # these 50 listen for anything sent back
            else:
                s.close()
            if k % 100 == 99:     # paced, so that the kernel never drops one
                assert wait_for(lambda k=k: link.counters()["rx_datagrams"] > k + 2, 10.0, 0.002)
        assert wait_for(lambda: link.counters()["rx_datagrams"] > 2000, 5.0)
        n0 = len(peer.of_type("VISION_POSITION_ESTIMATE"))
        t0 = link.vehicle_time_us() - 100_000
        for k in range(5):   # 20 ms apart: EKF3 keeps each (the link decimates closer ones)
            link.send_vision(make_estimate(t0 + 20_000 * k))
        assert wait_for(lambda: len(peer.of_type("VISION_POSITION_ESTIMATE")) >= n0 + 5, 10.0)
        assert received_nothing(junk.sock, 1.0)            # no heartbeat, no estimate, nothing
        assert sum(received_nothing(s, 0.0) for s in many) == 50
        assert link.recipients == [peer.address]
        assert link.counters()["recipients"] == ["%s:%d" % peer.address]
        for s in many:
            s.close()
    finally:
        junk.close()
        link.stop()
        peer.stop()


def test_configured_destination_gets_a_copy():
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", 0))
    dest = "127.0.0.1:%d" % listener.getsockname()[1]
    link, peer, *_ = start_pair(destinations=[dest])
    try:
        link.send_vision(make_estimate(link.vehicle_time_us()))
        mon = RawVehicle(1)   # only its decoder
        listener.settimeout(2.0)
        kinds = set()
        t_end = time.monotonic() + 3.0
        while "VISION_POSITION_ESTIMATE" not in kinds and time.monotonic() < t_end:
            data, _ = listener.recvfrom(65535)
            kinds |= {m.get_type() for m in mon.dec.parse_buffer(data) or []}
        assert "VISION_POSITION_ESTIMATE" in kinds and "HEARTBEAT" in kinds
        assert link.recipients == [peer.address, listener.getsockname()]
        mon.close()
    finally:
        listener.close()
        link.stop()
        peer.stop()


def test_forged_signature_with_huge_timestamp_does_not_lock_out(tmp_path):
    key_file = tmp_path / "signing.key"
    key_file.write_bytes(KEY)
    link, peer, twists, events = start_pair(peer_kw=dict(key=KEY, link_id=1), signing_key_file=str(key_file))
    forger = RawVehicle(link.port, key=bytes(32), link_id=1)   # the vehicle's ids and link id, wrong key
    try:
        forger.enc.signing.timestamp = 2 ** 48 - 100
        forger.heartbeat()
        assert wait_for(lambda: link.counters()["rx_bad_signature"] == 1, 10.0)
        n = len(twists)
        # the genuine autopilot (timestamps ~ now since 2015, far below 2^48) keeps getting in
        assert wait_for(lambda: len(twists) > n + 20, 3.0), link.counters()
        c = link.counters()
        assert c["connected"] and c["rx_bad_signature"] == 1 and c["rx_replayed"] == 0
    finally:
        forger.close()
        link.stop()
        peer.stop()


def test_replayed_signed_frame_is_rejected(tmp_path):
    key_file = tmp_path / "signing.key"
    key_file.write_bytes(KEY)
    port = free_port()
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", signing_key_file=str(key_file), request_rates={})
    link.start()
    veh = RawVehicle(port, key=KEY, link_id=3)
    try:
        veh.enc.signing.timestamp = int((time.time() - 1420070400) * 1e5)   # 10 us since 2015, as pymavlink
        frame = bytes(veh.enc.heartbeat_encode(2, 3, 0, 0, 4).pack(veh.enc))
        veh.sock.sendto(frame, veh.dest)
        veh.sock.sendto(frame, veh.dest)      # the same signed bytes again
        assert wait_for(lambda: link.counters()["rx_datagrams"] == 2, 10.0)
        c = link.counters()
        assert c["rx_handled"] == 1 and c["rx_replayed"] == 1 and c["rx_bad_signature"] == 0
    finally:
        veh.close()
        link.stop()


def test_vehicle_ids_from_config_and_other_components_ignored():
    port = free_port()
    twists, events = [], []
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", target_system=2, target_component=1, on_twist=twists.append,
                       on_event=events.append, request_rates={})
    link.start()
    other = RawVehicle(port, system_id=1)             # an autopilot, but not ours
    veh = RawVehicle(port, system_id=2)
    sibling = RawVehicle(port, system_id=2, component_id=42)   # our system id, another component
    try:
        other.heartbeat()
        sibling.heartbeat()
        assert wait_for(lambda: link.counters()["rx_messages"] == 2, 10.0)
        assert link.target_system == 2 and link.vehicle_address is None and not link.connected
        veh.heartbeat()
        assert wait_for(lambda: (veh.pump(0.05), link.vehicle_time_us())[1] is not None, 10.0)
        sibling.twist(v_ned=(3.0, 0.0, 0.0), t_us=veh.clock_us())
        veh.twist(v_ned=(1.0, 0.0, 0.0))
        assert wait_for(lambda: twists, 10.0)
        time.sleep(0.2)
        assert [round(float(t.v_body[0]), 3) for t in twists] == [1.0]   # never the sibling's 3 m/s
        c = link.counters()
        assert c["vehicle"] == dict(system_id=2, component_id=1, address="%s:%d" % veh.address, pinned_by="config",
                                    streams_seen=False, replaced=[])   # one twist: not yet PIN_PROOF_SAMPLES
        assert c["rx_other_system"] >= 1 and c["rx_other_component"] >= 3
    finally:
        for v in (other, veh, sibling):
            v.close()
        link.stop()


def test_second_autopilot_with_same_ids_and_a_clock_100s_ahead(caplog):
    caplog.set_level(logging.WARNING, logger="link.mavlink")
    link, peer, twists, events = start_pair()
    impostor = RawVehicle(link.port, system_id=1, component_id=1,
                          offset_us=peer.offset_ns // 1000 + 100_000_000)
    try:
        n0, t_begin = len(twists), peer.clock_ns() / 1000
        for _ in range(40):
            impostor.heartbeat()
            impostor.twist(v_ned=(9.0, 0.0, 0.0))
            # unsolicited TIMESYNC answers +100 s, with ts1 guessed as "about now"
            impostor.send(impostor.enc.timesync_encode(impostor.clock_us() * 1000, time.monotonic_ns()))
            time.sleep(0.01)
        assert wait_for(lambda: len(twists) > n0 + 20, 10.0)
        t_end = peer.clock_ns() / 1000
        times = [tw.time_us for tw in twists[n0:]]
        assert all(t_begin - 0.5e6 < t <= t_end for t in times), (t_begin, t_end, times)   # none 100 s on
        assert all(abs(tw.v_body[0]) < 5 for tw in twists), [tw.v_body for tw in twists]
        assert abs(link.vehicle_time_us() - peer.clock_ns() / 1000) < 5000
        c = link.counters()
        assert c["rx_other_address"] >= 120 and c["timesync_resets"] == 0 and c["clock_epoch"] == 0
        assert received_nothing(impostor.sock, 0.5)
        said = [r.message for r in caplog.records if "not the vehicle's" in r.message]
        assert len(said) == 1, said                                      # logged once, then counted
    finally:
        impostor.close()
        link.stop()
        peer.stop()


def vehicle_link(**kw):
    port = free_port()
    twists, events = [], []
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", on_twist=twists.append, on_event=events.append,
                       request_rates={}, **kw)
    link.start()
    veh = RawVehicle(port)
    veh.heartbeat()
    if not wait_for(lambda: (veh.pump(0.05), link.timesync_converged)[1], 5.0):
        link.stop()
        veh.close()
        raise AssertionError(f"no clock: {link.counters()}")
    return link, veh, twists, events


def test_implausible_twists_are_refused_counted_and_logged_once(caplog):
    caplog.set_level(logging.WARNING, logger="link.mavlink")
    link, veh, twists, events = vehicle_link()
    try:
        t_begin = veh.clock_us()
        for _ in range(5):
            veh.twist(v_ned=(1000.0, 0.0, 0.0))          # 1000 m/s
            veh.pump(0.02)
        veh.twist(rates=(0.0, 0.0, 100.0))                # 100 rad/s yaw rate
        # ODOMETRY stamped 2^62 us: would make the twist buffer's newest sample ~146 000 years out
        veh.send(veh.enc.odometry_encode(2 ** 62, 20, 12, 0, 0, 0, [1, 0, 0, 0], 1.0, 0, 0, 0, 0, 0,
                                         [float("nan")] + [0.0] * 20, [float("nan")] + [0.0] * 20, 0, 3, 100))
        veh.twist(v_ned=(1.0, 0.0, 0.0), t_us=veh.clock_us() - 5_000_000)   # 5 s old
        veh.pump(0.1)
        for _ in range(5):                                  # then ordinary telemetry: still used
            veh.twist(v_ned=(1.0, 0.0, 0.0))
            veh.send(veh.enc.odometry_encode(veh.clock_us(), 20, 12, 0, 0, 0, [1, 0, 0, 0], 1.0, 0, 0, 0, 0, 0,
                                             [float("nan")] + [0.0] * 20, [float("nan")] + [0.0] * 20, 0, 3, 100))
            veh.pump(0.02)
        assert wait_for(lambda: len(twists) >= 10, 2.0), link.counters()
        now = link.vehicle_time_us()
        assert all(np.linalg.norm(t.v_body) < 2 and np.abs(t.w_body).max() < 1 for t in twists)
        assert all(t_begin - 1e6 < t.time_us <= now for t in twists)   # neither 2^62 nor 5 s old
        c = link.counters()
        assert c["twists_rejected_speed"] == 5 and c["twists_rejected_rate"] >= 1
        assert c["twists_rejected_future"] == 1
        assert c["twists_rejected_age"] + c["rx_time_back"] >= 1 and c["clock_epoch"] == 0
        for word in ("speed", "body rate", "after the vehicle's now"):
            said = [r.message for r in caplog.records if word in r.message]
            assert len(said) == 1, (word, said)
    finally:
        veh.close()
        link.stop()


def test_estimates_stale_or_in_the_future_are_not_sent():
    link, veh, *_ = vehicle_link()
    try:
        now = link.vehicle_time_us()
        link.send_vision(make_estimate(now - 2_000_000), max_age_ms=200)   # 2 s old
        link.send_vision(make_estimate(now + 1_000_000))                   # 1 s ahead
        link.send_vision(make_estimate(now), max_age_ms=200)
        veh.pump(0.5)
        got = [m for m in veh.received if m.get_type() == "VISION_POSITION_ESTIMATE"]
        assert [m.usec for m in got] == [now]
        c = link.counters()
        assert c["tx_too_old"] == 1 and c["tx_future"] == 1
        assert 0 <= c["tx_age_ms_p50"] < 500       # the age of what did leave, measured as it left
        assert c["capture_to_vehicle_ms"] >= c["tx_age_ms_p50"]   # plus the one-way link (half the best RTT)
    finally:
        veh.close()
        link.stop()


def _texts(veh) -> list[str]:
    return [m.text for m in veh.received if m.get_type() == "STATUSTEXT"]


def test_statustext_at_most_one_a_second():
    from link.mavlink.text import STATUSTEXT_MIN_INTERVAL_S
    clock = ManualClock()   # the link's rules read it: the rate limit's window passes on it, not in a wait
    link, veh, *_ = vehicle_link(local_clock=clock)
    try:
        veh.pump(0.0)
        veh.received.clear()
        clock.freeze()   # no window passes while the 30 are handed over, however slow the machine
        for k in range(30):
            link.send_statustext(f"TagNav state {k}")
            veh.pump(0.02)
        assert wait_for(lambda: sum(link.counters()[k] for k in ("statustext_sent", "statustext_suppressed")) == 29,
                        5.0), link.counters()   # all queued: the first sent, 28 replaced, the newest waiting
        veh.pump(0.1)
        assert _texts(veh) == ["TagNav state 0"]                     # one at once ...
        clock.advance(STATUSTEXT_MIN_INTERVAL_S)
        assert wait_for(lambda: len((veh.pump(0.02), _texts(veh))[1]) >= 2, 5.0), _texts(veh)
        veh.pump(0.1)
        assert _texts(veh) == ["TagNav state 0", "TagNav state 29"]   # ... then the newest, a window later
        c = link.counters()
        assert c["statustext_sent"] == 2 and c["statustext_suppressed"] == 28
    finally:
        veh.close()
        link.stop()


def test_statustext_rate_limit_keeps_the_severe_text():
    from link.mavlink.text import STATUSTEXT_MIN_INTERVAL_S
    clock = ManualClock()   # the link's rules read it: each window passes on it, not in a wait
    link, veh, *_ = vehicle_link(local_clock=clock)
    try:
        veh.pump(0.0)
        clock.freeze()   # the window stays open until the test moves the clock, however slow the machine
        link.send_statustext("TagNav warming up", 6)            # goes out at once, opens the 1 s window
        assert wait_for(lambda: [m for m in veh.pump(0.02) + veh.received if m.get_type() == "STATUSTEXT"], 10.0)
        link.send_statustext("TagNav coasting -> lost", 2)      # critical: waits for the window
        for k in range(5):
            link.send_statustext(f"TagNav lost -> initializing {k}", 5)
        assert wait_for(lambda: link.counters()["statustext_suppressed"] == 4, 5.0)   # queued, 4 replaced ...
        veh.pump(0.1)
        assert _texts(veh) == ["TagNav warming up"]                                  # ... none sent in the window
        for n in (2, 3):   # a window each: the critical text, then the newest of the others
            clock.advance(STATUSTEXT_MIN_INTERVAL_S)
            assert wait_for(lambda n=n: len((veh.pump(0.02), _texts(veh))[1]) >= n, 5.0), _texts(veh)
        texts = _texts(veh)
        assert texts == ["TagNav warming up", "TagNav coasting -> lost", "TagNav lost -> initializing 4"], texts
        assert link.counters()["statustext_suppressed"] == 4
    finally:
        veh.close()
        link.stop()


def test_mavlink1_only_vehicle_is_reported_once(caplog):
    caplog.set_level(logging.WARNING, logger="link.mavlink")
    port = free_port()
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", request_rates={})
    link.start()
    veh = RawVehicle(port, mavlink1=True)
    try:
        for _ in range(12):
            veh.heartbeat()
        assert wait_for(lambda: link.counters()["rx_mavlink1"] == 12, 10.0)
        c = link.counters()
        assert "SERIALn_PROTOCOL=2" in c["protocol_warning"] and "MAV_PROTO_VER" in c["protocol_warning"]
        assert len([r for r in caplog.records if "MAVLink 1" in r.message]) == 1
        assert c["target_system"] is None and not c["connected"]
    finally:
        veh.close()
        link.stop()


def test_origin_resent_until_confirmed_or_timeout():
    """A vehicle that never reports GPS_GLOBAL_ORIGIN back (test_mavlink covers the one that does)."""
    from link.mavlink.text import ORIGIN_CHECK_S, ORIGIN_RESEND_S
    clock = ManualClock()   # the link's rules read it: the resend periods and the timeout pass on it
    link, peer, *_ = start_pair(peer_kw=dict(echo_origin=False), origin_confirm_timeout_s=2.5, local_clock=clock)
    try:
        def requests() -> int:
            return sum(1 for c in peer.of_type("COMMAND_LONG") if c.command == 512 and int(c.param1) == 49)

        def step(dt: float) -> None:   # the link's clock on by dt, until the poll that made due sent its request
            r = requests()
            clock.advance(dt)
            assert wait_for(lambda: requests() > r, 5.0), link.counters()

        link.set_origin(47.3977419, 8.5455938, 488.25)
        assert wait_for(lambda: len(peer.of_type("SET_GPS_GLOBAL_ORIGIN")) >= 1 and requests() >= 1, 10.0)
        step(ORIGIN_RESEND_S)
        assert len(peer.of_type("SET_GPS_GLOBAL_ORIGIN")) >= 2 and link.origin_state == "sending"
        for _ in range(3):   # past the 2.5 s confirm timeout
            if link.origin_state == "unconfirmed":
                break
            step(ORIGIN_RESEND_S)
        assert link.origin_state == "unconfirmed"
        n = len(peer.of_type("SET_GPS_GLOBAL_ORIGIN"))
        assert requests() >= n                         # GPS_GLOBAL_ORIGIN asked for with each send ...
        r = requests()
        step(ORIGIN_CHECK_S)                           # ... and still, every 2 s, after giving up
        step(ORIGIN_CHECK_S)
        assert requests() >= r + 2
        assert len(peer.of_type("SET_GPS_GLOBAL_ORIGIN")) == n and 2 <= n <= 4   # but no more sends
        assert link.origin_state == "unconfirmed" and link.counters()["origin_reports"] == 0
    finally:
        link.stop()
        peer.stop()


def test_vehicle_address_relearnt_only_after_3s_of_silence():
    """A vehicle that reconnects from a new port (a radio bridge restarting) is followed, but only
    once its old address fell silent: while it is heard, the same ids elsewhere are an impostor."""
    from link.mavlink import HEARTBEAT_TIMEOUT_S
    clock = ManualClock()   # the link's rules read it: the 3 s of silence are skipped, not waited for
    link, veh, twists, events = vehicle_link(local_clock=clock)
    moved = RawVehicle(link.port)                    # same ids, another socket
    try:
        moved.heartbeat()
        veh.heartbeat()
        veh.pump(0.3)
        assert link.vehicle_address == veh.address and link.counters()["rx_other_address"] >= 1
        assert received_nothing(moved.sock, 0.3)
        # the old address stops; after 3 s without a heartbeat the link is disconnected ...
        assert link.connected
        clock.advance(HEARTBEAT_TIMEOUT_S)
        assert not link.connected
        moved.heartbeat()                            # ... and the vehicle's next heartbeat moves it
        assert wait_for(lambda: link.vehicle_address == moved.address, 10.0)
        assert wait_for(lambda: any(m.get_type() == "HEARTBEAT" for m in moved.pump(0.1)), 10.0)
        assert any("vehicle address" in e and "after 3 s of silence" in e for e in events)
    finally:
        moved.close()
        veh.close()
        link.stop()


def test_two_clocks_answering_as_the_vehicle_behind_one_address():
    """Behind a MAVLink router a second autopilot with the vehicle's ids, 100 s ahead, shares the
    vehicle's address and answers every TIMESYNC request first: the clock stays the vehicle's."""
    port = free_port()
    twists, resets = [], []
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", request_rates={}, on_twist=twists.append,
                       on_clock_reset=lambda *a: resets.append(a))
    link.start()
    veh = RawVehicle(port)
    try:
        veh.heartbeat()
        assert wait_for(lambda: (veh.pump(0.05), link.timesync_converged)[1], 5.0)
        for _ in range(60):          # 3 s: the impostor answers first, the vehicle second
            for m in veh.pump(0.05, answer_timesync=False):
                if m.get_type() == "TIMESYNC" and m.tc1 == 0:
                    veh.send(veh.enc.timesync_encode((veh.clock_us() + 100_000_000) * 1000, m.ts1))
                    veh.send(veh.enc.timesync_encode(veh.clock_us() * 1000, m.ts1))
            veh.twist(v_ned=(9.0, 0.0, 0.0), t_us=veh.clock_us() + 100_000_000)   # the impostor's
            veh.twist(v_ned=(1.0, 0.0, 0.0))
        err_us = abs(link.vehicle_time_us() - veh.clock_us())
        # the vehicle's clock, not +100 s: within the error bound of the samples it uses (no
        # round trip above twice the best, so about twice the stated uncertainty)
        assert err_us <= 2 * link.timesync_uncertainty_us + 2000, err_us
        assert resets == [] and link.clock_epoch == 0
        assert twists and all(abs(t.v_body[0] - 1.0) < 1e-6 for t in twists)
        c = link.counters()
        assert c["timesync_conflicts"] >= 3 and c["twists_rejected_future"] >= 30
    finally:
        veh.close()
        link.stop()


def _replaced_by_the_autopilot(attacker_heartbeats: bool):
    """A heartbeat from system 42 before the autopilot (system 1) speaks, with vehicle_system_id = 0;
    then the real autopilot: heartbeats, TIMESYNC answers, the streams asked for."""
    from link.mavlink import HEARTBEAT_TIMEOUT_S, PIN_PROVE_S
    port = free_port()
    twists, events = [], []
    clock = ManualClock()   # the link's rules read it: the pin's time runs out on it, not in sleeps
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", on_twist=twists.append, on_event=events.append,
                       request_rates=RATES, local_clock=clock)
    link.start()
    spoof = RawVehicle(port, system_id=42)
    peer = None
    try:
        spoof.heartbeat()
        assert wait_for(lambda: link.target_system == 42, 5.0), link.counters()
        c = link.counters()["vehicle"]
        assert c["pinned_by"] == "heartbeat" and not c["streams_seen"] and c["replaced"] == []
        if attacker_heartbeats:   # PIN_PROVE_S of heartbeats, each within the heartbeat timeout of the last
            step = HEARTBEAT_TIMEOUT_S * 0.8
            for _ in range(int(PIN_PROVE_S // step) + 1):
                n = link.counters()["rx_handled"]
                clock.advance(step)
                spoof.heartbeat()
                assert wait_for(lambda n=n: link.counters()["rx_handled"] > n, 5.0), link.counters()
            assert link.connected and link.target_system == 42
        else:                     # its one heartbeat times out
            clock.advance(HEARTBEAT_TIMEOUT_S)
            assert not link.connected
        peer = PymavlinkAutopilot(port).start()

        def real_vehicle_flying() -> bool:
            if attacker_heartbeats:
                spoof.heartbeat()
                spoof.pump(0.1)
            return link.target_system == 1 and len(twists) > 5 and link.counters()["vehicle"]["streams_seen"]

        assert wait_for(real_vehicle_flying, 20.0), link.counters()
        c = link.counters()
        assert c["vehicle"]["address"] == "%s:%d" % peer.address and c["vehicle_repins"] == 1
        gone = c["vehicle"]["replaced"]
        assert [(g["system_id"], g["address"]) for g in gone] == [(42, "%s:%d" % spoof.address)]
        assert c["clock_epoch"] == 1 and c["rates"]["ATTITUDE"] == "accepted"
        assert any("replaced by system 1" in e for e in events)
        return link, spoof, peer, gone[0]["reason"]
    except BaseException:
        link.stop()
        spoof.close()
        if peer is not None:
            peer.stop()
        raise


def test_a_heartbeat_before_the_autopilot_does_not_keep_it_out():
    """One unsigned HEARTBEAT from system 42 before the autopilot speaks (issue 27 item 6): the pin it
    took never saw the telemetry TagNav needs, and yields when the real vehicle arrives."""
    link, spoof, peer, reason = _replaced_by_the_autopilot(attacker_heartbeats=False)
    try:
        assert "no heartbeat from it for 3 s" in reason, reason
    finally:
        link.stop()
        spoof.close()
        peer.stop()


def test_a_heartbeating_spoofer_yields_and_cannot_take_back_a_vehicle_that_streams():
    """A spoofer that keeps heartbeating as system 42 holds the pin only PIN_PROVE_S without telemetry;
    once the real vehicle sent its streams, the pin is for good: the spoofer's heartbeats are counted,
    however long it has been."""
    from link.mavlink import PIN_PROVE_S
    link, spoof, peer, reason = _replaced_by_the_autopilot(attacker_heartbeats=True)
    try:
        assert "s after it was pinned" in reason and float(reason.split("; ")[-1].split(" s")[0]) >= PIN_PROVE_S
        link.vehicle._pinned_at -= 100.0            # as if pinned long ago: proof, not age, holds it now
        n = link.counters()["rx_other_system"]
        for _ in range(5):
            spoof.heartbeat()
        assert wait_for(lambda: link.counters()["rx_other_system"] >= n + 5, 5.0)
        c = link.counters()
        assert link.target_system == 1 and c["vehicle_repins"] == 1 and link.connected
    finally:
        link.stop()
        spoof.close()
        peer.stop()

"""Fuzz: 10 000 random and mutated MAVLink frames into the service's udpin port.

Sent in phases from a plain UDP socket; after each phase the link's counters must have moved
exactly as the phase determines (CRC-mutated -> rx_bad_crc, truncated -> rx_malformed,
other systems -> rx_other_system, bit flips / random bytes -> errors only, no message).
"""
from __future__ import annotations

import os
import random
import socket

import numpy as np

from link.mavlink import MavlinkLink
from tests.mavlink_peer import RawVehicle
from tests.test_mavlink import wait_for

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mav2  # noqa: E402

N_CRC, N_TRUNC, N_FLIP, N_RANDOM, N_OTHER = 2500, 2500, 2000, 2000, 1000


def frames(rng: random.Random, system_id: int, n: int) -> list[bytes]:
    enc = mav2.MAVLink(None, srcSystem=system_id, srcComponent=1)
    out = []
    for k in range(n):
        kind = k % 3
        if kind == 0:
            m = enc.attitude_encode(k, rng.uniform(-1, 1), 0.1, 0.2, 0.0, 0.0, 0.0)
        elif kind == 1:
            m = enc.local_position_ned_encode(k, 1.0, 2.0, 3.0, rng.uniform(-1, 1), 0.0, 0.0)
        else:
            m = enc.heartbeat_encode(2, 3, 0, 0, 4)
        out.append(bytes(m.pack(enc)))
    return out


def test_fuzz_10000_frames_leave_link_running_and_counted():
    rng = random.Random(1234)
    twists = []
    link = MavlinkLink("udpin:127.0.0.1:0", target_system=1, on_twist=twists.append, request_rates={})
    link.start()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    dest = ("127.0.0.1", link.port)
    sent = 0

    def send_phase(payloads):
        nonlocal sent
        before = link.counters()
        for i in range(0, len(payloads), 100):   # paced, so the kernel never drops a datagram
            for p in payloads[i:i + 100]:
                sock.sendto(p, dest)
            sent += len(payloads[i:i + 100])
            assert wait_for(lambda sent=sent: link.counters()["rx_datagrams"] >= sent, 5.0, 0.002), link.counters()
        after = link.counters()
        return {k: after[k] - before[k] for k in before if isinstance(before[k], int)}

    try:
        good = frames(rng, 1, N_CRC + N_TRUNC + N_FLIP)
        crc_bad = []
        for f in good[:N_CRC]:
            b = bytearray(f)
            b[-1 - rng.randrange(2)] ^= 1 << rng.randrange(8)
            crc_bad.append(bytes(b))
        d = send_phase(crc_bad)
        assert d["rx_bad_crc"] == N_CRC and d["rx_messages"] == 0 and d["rx_malformed"] == 0

        trunc = [f[:rng.randrange(1, len(f))] for f in good[N_CRC:N_CRC + N_TRUNC]]
        d = send_phase(trunc)
        assert d["rx_malformed"] == N_TRUNC and d["rx_messages"] == 0 and d["rx_bad_crc"] == 0

        flipped = []
        for f in good[N_CRC + N_TRUNC:]:
            b = bytearray(f)
            for bit in rng.sample(range(8 * (len(b) - 2)), rng.randint(1, 4)):  # distinct bits, header/payload
                b[bit // 8] ^= 1 << (bit % 8)
            flipped.append(bytes(b))
        d = send_phase(flipped)
        errors = d["rx_bad_crc"] + d["rx_malformed"] + d["rx_unknown"] + d["rx_mavlink1"]
        assert d["rx_messages"] == 0 and errors >= N_FLIP

        rnd = [bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))) for _ in range(N_RANDOM)]
        d = send_phase(rnd)
        assert d["rx_messages"] == 0 and d["rx_bad_crc"] + d["rx_malformed"] + d["rx_unknown"] >= N_RANDOM

        other = [f for sid in range(N_OTHER) for f in frames(rng, 2 + sid % 250, 1)]
        d = send_phase(other)
        assert d["rx_other_system"] == N_OTHER == d["rx_messages"] and d["rx_handled"] == 0
        assert not twists and link.running
        assert sent == N_CRC + N_TRUNC + N_FLIP + N_RANDOM + N_OTHER == 10_000

        assert link.recipients == []   # nobody of the 10 000 became a recipient

        # still alive and decoding: our vehicle's heartbeat pins its address, one TIMESYNC round
        # trip gives the clock, then ATTITUDE + LOCAL_POSITION_NED -> a twist
        veh = RawVehicle(link.port)
        veh.heartbeat()
        assert wait_for(lambda: (veh.pump(0.05), link.vehicle_time_us())[1] is not None, 3.0), link.counters()
        t_ms = veh.clock_us() // 1000
        veh.send(veh.enc.attitude_encode(t_ms, 0.0, 0.0, np.pi / 2, 0.0, 0.0, 0.3))
        veh.send(veh.enc.local_position_ned_encode(t_ms, 0, 0, 0, 1.0, 0.0, 0.0))
        assert wait_for(lambda: twists, 10.0)
        np.testing.assert_allclose(twists[0].v_body, [0.0, -1.0, 0.0], atol=1e-6)  # north, seen facing east
        np.testing.assert_allclose(twists[0].w_body, [0.0, 0.0, 0.3], atol=1e-7)
        assert link.recipients == [veh.address]
        veh.close()
    finally:
        sock.close()
        link.stop()

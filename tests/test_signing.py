"""MAVLink 2 signing on the service link: signed traffic passes, unsigned or wrongly signed is rejected.

The peer is a second pymavlink connection: MAVSDK 4.1's C API has no signing (no signing
symbol in libcmavsdk), so no cross-implementation signing test is possible.
"""
from __future__ import annotations

import time

import pytest

from link.mavlink import MavlinkLink
from tests.mavlink_peer import PymavlinkAutopilot
from tests.helpers import free_port, wait_for

KEY = bytes(range(32))


@pytest.fixture
def key_file(tmp_path):
    p = tmp_path / "signing.key"
    p.write_bytes(KEY)
    return str(p)


def run_pair(key_file, peer_key, sign_outgoing=True, seconds=1.0):
    port = free_port()
    twists = []
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", signing_key_file=key_file, on_twist=twists.append,
                       request_rates={"ATTITUDE": 20, "LOCAL_POSITION_NED": 20})
    link.start()
    peer = PymavlinkAutopilot(port, key=peer_key, sign_outgoing=sign_outgoing).start()
    try:
        if peer_key == KEY:
            assert wait_for(lambda: len(twists) > 3, 5.0), link.counters()
        else:
            time.sleep(seconds)
        return link.counters(), peer, twists, link
    finally:
        link.stop()
        peer.stop()


def test_signed_traffic_passes_both_ways(key_file):
    c, peer, twists, link = run_pair(key_file, KEY)
    assert c["connected"] and c["rx_unsigned_rejected"] == 0 and c["rx_bad_signature"] == 0
    assert c["rate_requests_acked"] >= 1
    hb = [m for m in peer.of_type("HEARTBEAT") if m.get_srcComponent() == 197]
    assert hb and all(m._signed for m in hb)   # the peer only accepts signed frames
    assert c["rx_messages"] == c["rx_handled"] > 0


def test_unsigned_input_is_rejected_and_counted(key_file):
    c, peer, twists, link = run_pair(key_file, None)
    assert not c["connected"] and c["target_system"] is None and not twists
    assert c["rx_unsigned_rejected"] >= 2 and c["rx_messages"] == 0
    assert c["rx_unsigned_rejected"] == c["rx_datagrams"]   # every frame the peer sent


def test_wrongly_signed_input_is_rejected_and_counted(key_file):
    c, peer, twists, link = run_pair(key_file, bytes(32))
    assert not c["connected"] and not twists
    assert c["rx_bad_signature"] == c["rx_datagrams"] >= 2 and c["rx_unsigned_rejected"] == 0


def test_key_never_from_command_line_only_file():
    with pytest.raises(TypeError):
        MavlinkLink("udpin:127.0.0.1:0", signing_key=KEY)  # no such parameter: keys come from a file

"""Key-frame requests over RTCP (RFC 4585 Picture Loss Indication): an RTP receiver that lost a
datagram asks the camera for an IDR, and decodes again a round trip and a frame later instead of
at the next periodic key frame. Real libx264 through PyAV, real UDP on loopback, the link
emulator's relay carrying the request back through its own delay."""
from __future__ import annotations

import struct
import time

import numpy as np
import pytest

from link.fakevehicle.netem import LinkModel, UdpRelay
from link.fakevehicle.streamer import H264Streamer, capture_us_to_pts
from link.video import open_video
from link.video.rtp import has_idr, pli_media_ssrcs, pli_packet
from tests.helpers import ManualClock, free_port, now_us, wait_for
from tests.helpers import scene as support_scene

W, H = 320, 240
GOP = 300    # a periodic key frame every 10 s: only a request brings one within the test
LOST = 20    # the frame that loses a datagram


def scene(i: int) -> np.ndarray:
    return support_scene(i, W, H)


class _LossyStreamer(H264Streamer):
    """Drops the datagrams whose indices (counted from 0 over the stream) are in ``drop``, and
    keeps which frames were sent as IDRs."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.drop: set[int] = set()
        self.n = 0
        self.idr_frames: list[int] = []
        self.frame = -1

    def _send_rtp(self, au: bytes, pts: int) -> None:
        if has_idr(au):
            self.idr_frames.append(self.frame)
        super()._send_rtp(au, pts)

    def _transmit(self, datagram: bytes) -> None:
        k, self.n = self.n, self.n + 1
        if k in self.drop:
            self.datagrams_lost += 1
            return
        super()._transmit(datagram)


def _send(st: _LossyStreamer, i: int, sent: dict) -> None:
    st.frame = i
    t = now_us()
    st.send(scene(i), t)
    sent[capture_us_to_pts(t) % (1 << 32)] = i


def _shown(frames: list, sent: dict) -> list[int]:
    """The indices of the frames delivered (``on_frame``), each checked equal to the one sent."""
    out = []
    for f in list(frames):
        i = sent.get(f.source_pts % (1 << 32))
        if i is None:   # decoded before the sender's loop noted it
            continue
        err = np.abs(f.image.astype(int) - scene(i).astype(int)).mean()
        assert err < 4.0, f"frame {i}: mean abs error {err:.1f} grey levels (a concealed picture)"
        out.append(i)
    return out


def test_a_pli_is_a_compound_rtcp_packet_that_names_the_stream():
    pkt = pli_packet(0x1234, 0xCAFEBABE)
    # a receiver report without blocks, then PSFB (206) FMT 1 of 3 words, sender and media SSRC
    assert pkt[:8] == bytes([0x80, 201, 0, 1]) + struct.pack("!I", 0x1234)
    assert pkt[8:] == bytes([0x81, 206, 0, 2]) + struct.pack("!II", 0x1234, 0xCAFEBABE)
    assert pli_media_ssrcs(pkt) == [0xCAFEBABE]
    assert pli_media_ssrcs(pkt[8:]) == [0xCAFEBABE]          # reduced-size RTCP (RFC 5506)
    assert pli_media_ssrcs(pkt[:8]) == []                    # a report alone asks for nothing
    assert pli_media_ssrcs(pkt[:-1]) == []                   # cut short
    fir = bytes([0x84, 206, 0, 2]) + pkt[12:]                # FMT 4 (FIR) is not a PLI
    assert pli_media_ssrcs(fir) == []
    rtp = bytes([0x80, 96]) + bytes(10) + b"\x65\x88"       # an RTP packet (payload type 96)
    assert pli_media_ssrcs(rtp) == []


@pytest.mark.parametrize("via", ["direct", "relay"])
def test_a_lost_datagram_is_answered_by_an_idr_on_the_next_frame(via):
    """Frame 20 loses a datagram: the receiver refuses it and asks for a key frame; the camera
    (periodic key frames 10 s apart) makes the first frame it encodes after the request an IDR,
    and decoding is back there. Through the relay the request goes back over the link's delay."""
    port, sent, got = free_port(), {}, []
    relay = None
    target = port
    if via == "relay":
        relay = UdpRelay(("127.0.0.1", port), LinkModel(delay_ms=30.0), LinkModel(delay_ms=30.0), name="video").start()
        target = relay.port
    try:
        with open_video(f"rtp://127.0.0.1:{port}", max_age_ms=1e9, on_frame=got.append) as src, \
                _LossyStreamer(f"rtp://127.0.0.1:{target}", W, H, container="rtp", gop=GOP) as st:
            t_next = time.monotonic()
            for i in range(LOST):
                _send(st, i, sent)
                t_next += 1 / 30
                time.sleep(max(0.0, t_next - time.monotonic()))
            assert wait_for(lambda: LOST - 1 in _shown(got, sent), 5.0), _shown(got, sent)
            st.drop = {st.n + 1}                        # the lost frame's second datagram
            _send(st, LOST, sent)
            _send(st, LOST + 1, sent)                   # ends the lost frame if its last datagram was lost
            assert wait_for(lambda: st.read_feedback() > 0 or st.pli_received > 0, 5.0), src.counters()
            for i in range(LOST + 2, LOST + 12):
                _send(st, i, sent)
                time.sleep(1 / 30)
            assert wait_for(lambda: LOST + 11 in _shown(got, sent), 5.0), _shown(got, sent)
            c = src.counters()
    finally:
        if relay is not None:
            relay.stop()
    assert c["pli_sent"] >= 1 and c["pli_errors"] == 0, c
    assert st.idr_frames[0] == 0 and LOST + 2 in st.idr_frames and st.idr_forced >= 1, st.idr_frames
    after = [i for i in _shown(got, sent) if i >= LOST]
    assert LOST not in after, after                               # the damaged frame is not shown
    assert after and after[0] == LOST + 2, (after, c)             # back at the first frame after the request
    assert after == list(range(LOST + 2, LOST + 12)), after
    if relay is not None:
        s = relay.stats()
        assert s["down"]["forwarded"] >= 1 and s["up"]["forwarded"] >= 30, s


def test_requests_come_at_most_every_100_ms_and_not_at_all_with_rtcp_off():
    """The receiver's clock is frozen and the camera does not answer: a loss sends one request;
    frames refused after it repeat it only once the clock has moved on 250 ms (an answer on its
    way is not asked for twice); a new loss within 100 ms of a request is held back and goes out
    when the 100 ms have passed. ``?rtcp=off`` sends none (decoding waits for the periodic key
    frame)."""
    clock = ManualClock()
    port, sent, got = free_port(), {}, []
    with open_video(f"rtp://127.0.0.1:{port}", max_age_ms=1e9, local_clock=clock, on_frame=got.append) as src, \
            _LossyStreamer(f"rtp://127.0.0.1:{port}", W, H, container="rtp", gop=GOP, answer_pli=False) as st:
        def refused(i: int) -> int:
            """Send frame i and wait until the gate has refused it; the requests sent so far."""
            n = src.counters()["skipped"] + src.counters()["corrupt"]
            _send(st, i, sent)
            assert wait_for(lambda: src.counters()["skipped"] + src.counters()["corrupt"] > n, 5.0), src.counters()
            return src.counters()["pli_sent"]

        for i in range(5):
            _send(st, i, sent)
        assert wait_for(lambda: 4 in _shown(got, sent), 5.0), _shown(got, sent)
        clock.freeze()
        st.drop = {st.n}
        assert [refused(i) for i in range(5, 12)] == [1] * 7
        clock.advance(0.11)
        assert refused(12) == 1                         # no new loss: not repeated within 250 ms
        clock.advance(0.15)
        assert refused(13) == 2                         # 260 ms on: repeated
        st.drop = {st.n}
        assert refused(14) == 2                         # a new loss at once: held back
        clock.advance(0.11)
        assert refused(15) == 3                         # ...and sent 110 ms on
        assert wait_for(lambda: st.read_feedback() >= 0 and st.pli_received == 3, 5.0), st.pli_received
        assert st.idr_forced == 0
    port, sent, got = free_port(), {}, []
    with open_video(f"rtp://127.0.0.1:{port}?rtcp=off", max_age_ms=1e9, on_frame=got.append) as src, \
            _LossyStreamer(f"rtp://127.0.0.1:{port}", W, H, container="rtp", gop=GOP) as st:
        for i in range(5):
            _send(st, i, sent)
        st.drop = {st.n}
        for i in range(5, 10):
            _send(st, i, sent)
            time.sleep(1 / 30)
        assert wait_for(lambda: src.counters()["skipped"] >= 3, 5.0), src.counters()
        c = src.counters()
        st.read_feedback()
    assert c["pli_sent"] == 0 and st.pli_received == 0 and st.idr_frames == [0], (c, st.idr_frames)


def test_a_request_to_a_port_nobody_listens_on_is_counted_and_the_video_goes_on():
    """``?rtcp=HOST:PORT`` naming a closed port: the requests go out and nothing answers; the
    stream keeps decoding, again from its next periodic key frame (here every 10 frames)."""
    port, closed, sent, got = free_port(), free_port(), {}, []
    with open_video(f"rtp://127.0.0.1:{port}?rtcp=127.0.0.1:{closed}", max_age_ms=1e9, on_frame=got.append) as src, \
            _LossyStreamer(f"rtp://127.0.0.1:{port}", W, H, container="rtp", gop=10) as st:
        st.drop = {5}
        t_next = time.monotonic()
        for i in range(40):
            _send(st, i, sent)
            t_next += 1 / 30
            time.sleep(max(0.0, t_next - time.monotonic()))
        assert wait_for(lambda: 39 in _shown(got, sent), 5.0), _shown(got, sent)
        c = src.counters()
    assert c["pli_sent"] >= 1 and c["thread_errors"] == 0 and src.state != "failed", c
    assert _shown(got, sent)[-1] == 39 and c["decoded"] >= 30, c


def test_the_rtcp_option_is_checked():
    with pytest.raises(ValueError, match="rtcp='nowhere'"):
        open_video(f"rtp://127.0.0.1:{free_port()}?rtcp=nowhere")


def test_the_sitl_camera_answers_a_request_on_a_frame_captured_before_it_arrived():
    """The SITL's camera holds each frame for its capture-to-wire latency before the encoder
    (a sensor's readout and ISP), so a request that arrives while frame 1 waits makes frame 1 an
    IDR: recovery costs the round trip, not the camera's latency on top of it."""
    import socket

    from link.sitl_camera import _HeldStreamer
    from link.video.rtp import RTPDepacketizer

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(5.0)
    cam = _HeldStreamer(f"udp://127.0.0.1:{rx.getsockname()[1]}", W, H, 30.0, gop=GOP)
    try:
        t = time.monotonic()
        cam.send(scene(0), 0, t + 0.1)
        cam.send(scene(1), 33_333, t + 2.0)       # captured now, on the wire 2 s later
        depack, units = RTPDepacketizer(96), []
        while not units:
            data, sender = rx.recvfrom(65536)
            units += depack.feed(data, time.monotonic())
        rx.sendto(pli_packet(1, struct.unpack_from("!I", data, 8)[0]), sender)
        while len(units) < 2:
            data, _ = rx.recvfrom(65536)
            units += depack.feed(data, time.monotonic())
    finally:
        cam.close()
        rx.close()
    assert [has_idr(u.data) for u in units[:2]] == [True, True], [len(u.data) for u in units]
    assert cam.streamer.pli_received == 1 and cam.streamer.idr_forced == 1

"""H.264 over UDP (fake-vehicle streamer -> link.video), files, V4L2 errors, image payloads.

Every stream runs over real UDP sockets on 127.0.0.1 with ephemeral ports; the "vehicle
clock" is this host's monotonic clock in microseconds, so latency = arrival - capture.
"""
from __future__ import annotations

import time

import numpy as np
import pytest

from estimator.timebase import ns_to_us, s_to_ns, s_to_us
from link.fakevehicle.streamer import H264Streamer, capture_us_to_pts, split_annexb
from link.video import (RTPDepacketizer, TSDemuxer, Unwrapper, VideoSource, has_idr, open_video,
                        pack_image, parse_sdp_payload_type, unpack_image)
from tests.helpers import ManualClock, now_us, rtp_packet, wait_for
from tests.helpers import scene as support_scene

W, H = 856, 480


def scene(i: int) -> np.ndarray:
    return support_scene(i, W, H)


def stream(src: VideoSource, st: H264Streamer, n: int, first: int = 0, fps: float = 30.0, take: bool = True,
           wait: float = 0.15):
    """Send n frames at fps, taking the newest frame after each; returns (sent, got) lists."""
    sent, got = {}, []
    t_next = time.monotonic()
    for i in range(first, first + n):
        t = now_us()
        st.send(scene(i), t)
        sent[t] = i
        if take:
            f = src.latest(wait)
            if f is not None:
                got.append(f)
        t_next += 1.0 / fps
        time.sleep(max(0.0, t_next - time.monotonic()))
    return sent, got


def wait_decoded(src: VideoSource, n: int, timeout: float = 10.0) -> dict:
    """Counters once the source has decoded n frames (a loaded machine decodes late, not never)."""
    deadline = time.monotonic() + timeout
    while src.counters()["decoded"] < n and time.monotonic() < deadline:
        time.sleep(0.02)
    return src.counters()


def match(sent: dict, f) -> int:
    """The index of the sent frame whose stamp is the frame's, to the 90 kHz tick. These sources
    have no clock model, so a stamp is known only modulo its counter's wrap (RTP's 32 bits:
    13.3 h; the sent stamps are this host's monotonic clock, past that on a host up that long):
    the ticks are compared modulo 2**32 (also a whole number of TS's 2**33 wraps apart)."""
    def off(s: int) -> int:   # ticks from the frame's stamp to s, modulo the wrap, signed
        return (capture_us_to_pts(s) - f.source_pts + (1 << 31)) % (1 << 32) - (1 << 31)

    t = min(sent, key=lambda s: abs(off(s)))
    assert off(t) == 0 and abs((f.capture_time_us - t) - round((f.capture_time_us - t) / WRAP32_US) * WRAP32_US) <= 6, \
        (t, f.capture_time_us, f.source_pts)
    return sent[t]


WRAP32_US = (1 << 32) * 100 / 9   # RTP's wrap in microseconds


def assert_image(f, i: int) -> None:
    err = np.abs(f.image.astype(int) - scene(i).astype(int)).mean()
    assert f.image.shape == (H, W) and f.image.dtype == np.uint8
    assert err < 4.0, f"frame {i}: mean abs error {err:.1f} grey levels"


@pytest.mark.parametrize("container,scheme", [("mpegts", "udp"), ("rtp", "rtp")])
def test_frames_arrive_decoded_with_their_capture_time(container, scheme):
    # latency is measured by tools/bench_video.py; here: the right image at the right time, each once
    with open_video(f"{scheme}://127.0.0.1:0", max_age_ms=1e9) as src:
        port = src.local_address[1]
        with H264Streamer(f"udp://127.0.0.1:{port}", W, H, container=container) as st:
            sent, got = stream(src, st, 45)
        c = wait_decoded(src, 45)
    assert len(got) >= 10  # taken live: a loaded machine takes fewer (each decoded frame is counted below)
    for f in got:
        assert_image(f, match(sent, f))
        assert f.arrival_time * 1e6 >= f.capture_time_us  # decoded after it was captured
    seqs = [f.seq for f in got]
    assert seqs == sorted(set(seqs))  # never the same frame twice, never backwards
    assert c["corrupt"] == 0 and c["decoded"] == 45 and c["reconnects"] == 0


def test_interrupted_stream_recovers_after_2s():
    with open_video("udp://127.0.0.1:0", stall_timeout=0.5, max_age_ms=1e9) as src:
        with H264Streamer(f"udp://127.0.0.1:{src.local_address[1]}", W, H, gop=15) as st:
            stream(src, st, 15)
            st.muted = True  # radio dropout: frames encoded, not transmitted
            sent_gap, got_gap = stream(src, st, 62, first=15, wait=0.0)  # 2 s, resume mid-GOP
            assert src.state == "stalled" and not got_gap
            st.muted = False
            sent, got = stream(src, st, 30, first=77)
    assert src.state == "streaming"
    assert len(got) >= 10
    for f in got:  # after the gap: right times and clean images (decoding resumed at an IDR)
        assert_image(f, match(sent, f))
    c = src.counters()
    assert c["reconnects"] == 1
    assert c["gaps"] == 1 and c["skipped"] >= 1  # P-frames after the gap reference lost frames
    assert c["decoded"] < 107


def test_sender_restart_and_packet_loss_are_survived():
    clock = ManualClock()
    with open_video("rtp://127.0.0.1:0", max_age_ms=1e9, local_clock=clock) as src:
        url = f"udp://127.0.0.1:{src.local_address[1]}"
        with H264Streamer(url, W, H, container="rtp", gop=10, loss_rate=0.01, seed=3) as st:
            sent, got = stream(src, st, 40, wait=0.05)
            assert st.datagrams_lost > 0
        for f in got:  # damaged units are never shown
            assert_image(f, match(sent, f))
        assert src.counters()["corrupt"] >= 1
        # every datagram of the old stream in, then its silence (not slept: the source's clock moved on)
        assert wait_for(lambda: src.counters()["received"] == st.datagrams_sent, 5.0), src.counters()
        clock.advance(src.relock_s)  # the pinned stream is silent long enough: another sender may take its place
        with H264Streamer(url, W, H, container="rtp") as st:  # new SSRC, new sequence numbers
            sent, got = stream(src, st, 10, first=40)
        # the restarted sender's first frame is an IDR: decoded despite the sequence gap
        assert got and all(match(sent, f) >= 40 for f in got) and match(sent, got[0]) <= 41
        assert src.counters()["relocks"] == 1


def _stream_with_loss(loss_rate: float, n: int = 90, gop: int = 10) -> tuple[dict, list[tuple[bool, bool]]]:
    """n frames over RTP, datagrams dropped at random by the sender (seeded); returns the source's
    counters and, per frame, whether the sender dropped any of its datagrams, and some but not all.
    The receiver sends no key-frame requests (``?rtcp=off``): decoding restarts at the periodic
    key frames (tests/test_rtcp.py has the requests)."""
    lost: list[tuple[bool, bool]] = []
    with open_video("rtp://127.0.0.1:0?rtcp=off", max_age_ms=1e9) as src:
        with H264Streamer(f"udp://127.0.0.1:{src.local_address[1]}", W, H, container="rtp", gop=gop,
                          loss_rate=loss_rate, seed=11) as st:
            t_next = time.monotonic()
            for i in range(n):
                before, sent_before = st.datagrams_lost, st.datagrams_sent
                st.send(scene(i), now_us())
                some = st.datagrams_lost > before
                lost.append((some, some and st.datagrams_sent > sent_before))
                src.latest(0.05)
                t_next += 1 / 30
                time.sleep(max(0.0, t_next - time.monotonic()))
        c = src.counters()
        for _ in range(50):   # the last datagrams on their way through the receiver
            time.sleep(0.02)
            c = src.counters()
            if c["refused_after_loss"]["units"] == c["decoded"] + c["corrupt"] + c["skipped"]:
                break
    return c, lost


def test_frames_refused_after_lost_datagrams_are_a_share_on_the_status():
    """What a lossy link costs the video is said on the status: of the access units of the last
    10 s, how many the decoder gate refused (the damaged frame and every frame after it until the
    next key frame), the key-frame interval the stream shows, and from a tenth on a note that says
    why and what helps. Real H.264 over RTP on loopback, the sender dropping datagrams (seeded):
    the refused frames are at least the frames that lost some of their datagrams (an IDR that
    lost only its SPS or PPS still decodes on the ones it had, and the last frame's loss shows
    only in the next frame) and at most the frames from the first loss of a GOP to its end; a
    clean stream shows none."""
    gop = 10
    clean, _ = _stream_with_loss(0.0, n=40, gop=gop)
    r = clean["refused_after_loss"]
    assert r["refused"] == 0 and r["share"] == 0.0 and "note" not in r, r
    assert r["units"] == clean["decoded"] > 0 and r["key_frame_interval"] == gop, (r, clean["decoded"])

    c, lost = _stream_with_loss(0.02, gop=gop)
    r = c["refused_after_loss"]
    assert r["refused"] == c["corrupt"] + c["skipped"], (r, c)
    assert r["units"] == c["decoded"] + c["corrupt"] + c["skipped"], (r, c)
    assert r["key_frame_interval"] == gop, r
    damaged = [i for i, (_, part) in enumerate(lost) if part]          # arrived, in part
    hit = [i for i, (any_lost, _) in enumerate(lost) if any_lost]       # arrived in part, or not at all
    idr_damaged = [i for i in damaged if i % gop == 0]
    most = sum(gop - min(i for i in hit if i // gop == g) % gop for g in {i // gop for i in hit})
    assert damaged and len(damaged) - len(idr_damaged) - 1 <= r["refused"] <= most, (r, damaged, hit)
    assert r["share"] == round(r["refused"] / r["units"], 3)
    assert ("note" in r) == (r["share"] >= 0.1 and r["units"] >= 30), r
    if "note" in r:
        assert f"one every {gop} frames" in r["note"] and "key-frame interval" in r["note"], r["note"]


def test_the_refused_share_forgets_what_left_its_window_and_keeps_the_usual_key_frame_interval():
    """RefusedShare over explicit arrival times: units older than the window leave the share; a
    key frame lost whole (an interval of 20 among intervals of 10) does not move the interval."""
    from link.video.base import RefusedShare

    r = RefusedShare(window_s=10.0)
    t = 0.0
    for i in range(60):                       # 2 s at 30 Hz, a key frame every 10, frames 5-9 refused
        r.note(t, refused=5 <= i < 10, idr=i % 10 == 0 and i != 30)   # the IDR of frame 30 lost whole
        t += 1 / 30
    s = r.summary()
    assert (s["units"], s["refused"], s["key_frame_interval"]) == (60, 5, 10), s
    assert "note" not in s    # 5 of 60 is under a tenth
    for i in range(60, 360):                  # 10 s more, all decoded: the refused ones leave the window
        r.note(t, refused=False, idr=i % 10 == 0)
        t += 1 / 30
    s = r.summary()
    assert s["refused"] == 0 and 299 <= s["units"] <= 301 and s["key_frame_interval"] == 10, s   # 10 s at 30 Hz
    assert r.summary(now=t + 10.5)["units"] == 0    # the stream stopped: after 10 s nothing is left to say


def test_latest_hands_out_only_the_newest_and_counts_dropped():
    with open_video("udp://127.0.0.1:0", max_age_ms=1e9) as src:
        with H264Streamer(f"udp://127.0.0.1:{src.local_address[1]}", W, H) as st:
            sent, _ = stream(src, st, 10, take=False)
        wait_decoded(src, 10)
        deadline = time.monotonic() + 10.0   # "decoded" is counted just before the frame is handed over
        while src.counters()["dropped"] < 9 and time.monotonic() < deadline:
            time.sleep(0.02)
        f = src.latest(0.5)
        assert f is not None and match(sent, f) == 9
        assert src.latest(0.1) is None  # not the same frame twice
        assert src.counters()["dropped"] == 9


class AheadClock:
    """A clock model whose vehicle clock runs `offset_s` ahead of the local monotonic clock."""

    def __init__(self, offset_s: float):
        self.offset_s = offset_s

    def to_vehicle_us(self, local_monotonic_ns: int) -> int:
        return ns_to_us(local_monotonic_ns) + s_to_us(self.offset_s)


def test_frames_older_than_max_age_are_late_and_withheld():
    # the vehicle clock is 1 s ahead: every stream-stamped frame looks 1 s old
    with open_video("udp://127.0.0.1:0", clock=AheadClock(1.0), max_age_ms=250) as src:
        with H264Streamer(f"udp://127.0.0.1:{src.local_address[1]}", W, H) as st:
            _, got = stream(src, st, 10)
        c = wait_decoded(src, 10)
    assert not got
    assert c["late"] == c["decoded"] == 10


def test_arrival_timestamps_go_through_the_clock_model():
    clock = AheadClock(5.0)
    with open_video("udp://127.0.0.1:0", timestamps="arrival", latency_ms=40, clock=clock, max_age_ms=1e9) as src:
        with H264Streamer(f"udp://127.0.0.1:{src.local_address[1]}", W, H) as st:
            sent, got = stream(src, st, 10)
    assert len(got) >= 5
    for f in got[1:]:
        # capture = arrival of the frame's first datagram - 40 ms, on the vehicle clock (+5 s):
        # after the frame was sent and before it was decoded (no bound on the machine's load).
        t_sent = f.source_pts * 100 // 9  # the stream's 90 kHz stamp: the send time (local monotonic us)
        lo = min(sent, key=lambda s: abs(s - t_sent)) + 5_000_000 - 40_000
        hi = clock.to_vehicle_us(s_to_ns(f.arrival_time)) - 40_000
        assert lo - 1000 <= f.capture_time_us <= hi + 1000


def test_pts_wraps_at_33_bits_without_a_jump():
    wrap_us = (1 << 33) * 100 // 9  # 26.5 h of vehicle clock
    with open_video("udp://127.0.0.1:0") as src:
        with H264Streamer(f"udp://127.0.0.1:{src.local_address[1]}", W, H) as st:
            times = []
            for i in range(12):
                t = wrap_us - 200_000 + i * 33_333
                st.send(scene(i), t)
                times.append(t)
                f = src.latest(5.0)  # waits for the frame, however loaded the machine
                assert f is not None
                assert abs(f.capture_time_us - t) <= 6, (i, f.capture_time_us - t)
    assert times[0] < wrap_us < times[-1]


def test_unwrapper_and_pts_rounding():
    u = Unwrapper(33)
    assert u((1 << 33) - 10) == (1 << 33) - 10
    assert u(5) == (1 << 33) + 5
    assert u((1 << 33) - 3) == (1 << 33) - 3  # a late, pre-wrap value goes back, not forward
    assert capture_us_to_pts(1_000_000) == 90_000
    assert capture_us_to_pts(11) == 1 and capture_us_to_pts(5) == 0


def test_rtp_depacketizer_rebuilds_fu_a_and_flags_gaps():
    nal_idr = bytes([0x65, 0x88]) + bytes(range(256)) * 20   # first_mb_in_slice 0
    sps = bytes([0x67, 1, 2, 3])

    body = nal_idr[1:]
    frags = [body[k:k + 1000] for k in range(0, len(body), 1000)]
    pkts = [rtp_packet(0, 9000, sps)]
    for n, fr in enumerate(frags):
        fu = (0x80 if n == 0 else 0) | (0x40 if n == len(frags) - 1 else 0) | 5
        pkts.append(rtp_packet(n + 1, 9000, bytes([0x60 | 28, fu]) + fr, marker=n == len(frags) - 1))
    d = RTPDepacketizer(96)
    units = [u for p in pkts for u in d.feed(p, 0.0)]
    assert len(units) == 1 and not units[0].corrupt and units[0].pts == 9000
    assert split_annexb(units[0].data) == [sps, nal_idr] and has_idr(units[0].data)
    d = RTPDepacketizer(96)
    units = [u for k, p in enumerate(pkts) if k != 2 for u in d.feed(p, 0.0)]
    assert len(units) == 1 and units[0].corrupt and d.seq_errors == 1


def test_an_idr_that_lost_its_first_slice_is_not_a_restart_point():
    """x264 cuts frames into slices; a loss just before an IDR may take its first slice only.
    The rest is intact and of NAL type 5, but decoding from it conceals the missing rows and
    every later frame references them: decoding restarts only at an IDR whose first slice
    starts at macroblock 0."""
    from fractions import Fraction

    import av

    ctx = av.CodecContext.create("libx264", "w")
    ctx.width, ctx.height, ctx.pix_fmt = W, H, "yuv420p"
    ctx.time_base, ctx.framerate, ctx.gop_size, ctx.max_b_frames = Fraction(1, 90000), Fraction(30), 30, 0
    ctx.options = {"preset": "ultrafast", "tune": "zerolatency", "x264-params": "slices=2"}
    ctx.open()
    frame = av.VideoFrame.from_ndarray(scene(0), format="gray").reformat(format="yuv420p")
    frame.pts = 0
    au = b"".join(bytes(p) for p in ctx.encode(frame))
    nals = split_annexb(au)
    assert [n[0] & 0x1F for n in nals].count(5) == 2 and has_idr(au)

    def packets(start_seq):  # one RTP packet per NAL, FU-A for the large ones
        out, seq = [], start_seq
        for k, nal in enumerate(nals):
            frags = [nal[1:][j:j + 1200] for j in range(0, len(nal) - 1, 1200)]
            for n, fr in enumerate(frags):
                fu = (0x80 if n == 0 else 0) | (0x40 if n == len(frags) - 1 else 0) | (nal[0] & 0x1F)
                last = k == len(nals) - 1 and n == len(frags) - 1
                out.append((k, bytes([0x80, (0x80 if last else 0) | 96]) + seq.to_bytes(2, "big")
                            + (3000).to_bytes(4, "big") + (77).to_bytes(4, "big")
                            + bytes([(nal[0] & 0xE0) | 28, fu]) + fr))
                seq += 1
        return out

    first_slice = next(k for k, n in enumerate(nals) if n[0] & 0x1F == 5)
    d = RTPDepacketizer(96)
    d.feed(bytes([0x80, 0x80 | 96]) + (9).to_bytes(2, "big") + (0).to_bytes(4, "big") + (77).to_bytes(4, "big")
           + bytes([0x41, 0x9A]), 0.0)  # the frame before, complete (marker set)
    units = [u for k, p in packets(10) if k > first_slice - 1 and k != first_slice for u in d.feed(p, 0.0)]
    assert len(units) == 1 and units[0].after_gap and not units[0].corrupt
    assert [n[0] & 0x1F for n in split_annexb(units[0].data)] == [5]   # the second IDR slice, intact
    assert not has_idr(units[0].data)


def test_a_unit_of_which_only_a_fragment_tail_arrived_is_still_a_loss():
    """Frames 50 and 51 lost but the last FU-A fragment of 51: nothing of 51 is usable, and the
    loss must still reach the decoder's gate, or frame 52 (a P-frame) decodes on missing references."""
    d = RTPDepacketizer(96)
    units = d.feed(rtp_packet(1, 3000, b"\x41\x9a" + bytes(50), marker=True), 0.0)        # frame 49, complete
    units += d.feed(rtp_packet(9, 9000, bytes([0x5C, 0x41]) + bytes(50), marker=True), 0.0)  # tail of 51's slice
    units += d.feed(rtp_packet(10, 12000, b"\x41\x9a" + bytes(50), marker=True), 0.0)      # frame 52, intact
    assert [u.pts for u in units] == [3000, 9000, 12000]
    assert not units[0].corrupt and units[1].corrupt and not units[2].corrupt


def test_ts_demuxer_ignores_garbage_and_counts_cc_errors():
    d = TSDemuxer()
    assert d.feed(b"\x00" * 188 * 3, 0.0) == [] and d.sync_errors == 3


def test_a_ts_frame_of_unknown_length_is_not_cut_by_a_pause_of_its_sender():
    """A video PES above 64 KiB carries no length (nor does any frame of a muxer that omits it):
    it ends where the next one starts. A loaded sender pauses in the middle of such a frame;
    cut there, the frame would decode concealed (and, an IDR, be every later frame's reference)."""
    import socket

    class Capture:
        def __init__(self):
            self.frames: list[list[bytes]] = []

        def sendto(self, data, _addr):
            self.frames[-1].append(bytes(data))
            return len(data)

    cap = Capture()
    st = H264Streamer("udp://127.0.0.1:9", W, H, sock=cap)   # encode now, send below
    t0 = now_us() + 200_000
    for i in range(32):
        cap.frames.append([])
        st.send(scene(i), t0 + i * 33_333)
    st.close()

    def unbounded(datagrams) -> bool:  # the frame's PES has PES_packet_length 0
        for d in datagrams:
            for k in range(0, len(d), 188):
                p = d[k:k + 188]
                if p[1] & 0x40 and ((p[1] & 0x1F) << 8 | p[2]) != 0:
                    pos = 5 + p[4] if (p[3] >> 4) & 2 else 4
                    if p[pos:pos + 3] == b"\x00\x00\x01" and p[pos + 4:pos + 6] == b"\x00\x00" and p[pos + 3] >= 0xE0:
                        return True
        return False

    big = [i for i in range(32) if unbounded(cap.frames[i])]
    assert 30 in big, big   # the second IDR (rate control gives it > 64 KiB)
    sent = {t0 + i * 33_333: i for i in range(32)}
    got = []
    with open_video("udp://127.0.0.1:0", max_age_ms=1e9) as src:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        dest = ("127.0.0.1", src.local_address[1])
        try:
            for i in range(32):
                dgs = cap.frames[i]
                if i == 30:  # the sender is preempted half-way through the frame
                    for d in dgs[:len(dgs) // 2]:
                        tx.sendto(d, dest)
                    f = src.latest(0.12)
                    if f is not None:
                        got.append(f)
                    dgs = dgs[len(dgs) // 2:]
                for d in dgs:
                    tx.sendto(d, dest)
                    time.sleep(0.0002)
                f = src.latest(0.1)
                if f is not None:
                    got.append(f)
        finally:
            tx.close()
        c = wait_decoded(src, 32)
    assert c["decoded"] == 32 and c["corrupt"] == 0
    for f in got:
        assert_image(f, match(sent, f))


def test_ffmpeg_default_udp_datagrams_split_ts_packets_and_still_decode():
    """FFmpeg's udp:// output without pkt_size sends 1472-byte datagrams: TS packets straddle them."""
    import threading

    import av

    n = 45
    with open_video("udp://127.0.0.1:0", timestamps="mapped", max_age_ms=1e9) as src:
        port = src.local_address[1]

        def send():
            out = av.open(f"udp://127.0.0.1:{port}", "w", format="mpegts")
            st = out.add_stream("libx264", rate=30)
            st.width, st.height, st.pix_fmt = W, H, "yuv420p"
            st.options = {"tune": "zerolatency", "preset": "ultrafast", "g": "15", "bf": "0"}
            t0 = time.monotonic()
            for i in range(n):
                fr = av.VideoFrame.from_ndarray(scene(i), format="gray").reformat(format="yuv420p")
                fr.pts = i
                for pkt in st.encode(fr):
                    out.mux(pkt)
                time.sleep(max(0.0, t0 + (i + 1) / 30 - time.monotonic()))
            for pkt in st.encode(None):
                out.mux(pkt)
            out.close()

        th = threading.Thread(target=send, daemon=True)
        th.start()
        th.join(30)
        time.sleep(0.3)
        c = src.counters()
    assert c["decoded"] >= n - 2 and c["corrupt"] == 0 and c["gaps"] == 0, c


def test_ts_demuxer_joins_packets_split_across_datagrams_and_resyncs_after_a_loss():
    import av

    chunks: list[bytes] = []

    class Sink:
        def write(self, b):
            chunks.append(bytes(b))
            return len(b)

    with av.open(Sink(), "w", format="mpegts", options={"omit_video_pes_length": "0"}) as out:
        s = out.add_stream("libx264", rate=30)
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        s.codec_context.options = {"preset": "ultrafast", "tune": "zerolatency", "g": "5"}
        for i in range(20):
            fr = av.VideoFrame.from_ndarray(scene(i), format="gray").reformat(format="yuv420p")
            fr.pts = i
            for p in s.encode(fr):
                out.mux(p)
    data = b"".join(chunks)
    datagrams = [data[k:k + 1472] for k in range(0, len(data), 1472)]
    d = TSDemuxer()
    units = [u for g in datagrams for u in d.feed(g, 0.0)] + d.flush()
    assert len(units) == 20 and not any(u.corrupt for u in units) and d.sync_errors == 0
    d = TSDemuxer()
    lost = [g for k, g in enumerate(datagrams) if k != len(datagrams) // 2]
    units = [u for g in lost for u in d.feed(g, 0.0)] + d.flush()
    assert 17 <= len(units) <= 20 and sum(u.corrupt for u in units) >= 1 and d.sync_errors >= 1
    assert sum(not u.corrupt and not u.after_gap for u in units) >= 16  # the loss hurt only where it fell


def test_file_source_reads_all_frames_with_their_times(tmp_path):
    import av
    from fractions import Fraction

    path = tmp_path / "clip.mkv"
    with av.open(str(path), "w") as out:
        s = out.add_stream("libx264", rate=30)
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        s.codec_context.options = {"preset": "ultrafast", "tune": "zerolatency"}
        for i in range(12):
            fr = av.VideoFrame.from_ndarray(scene(i), format="gray").reformat(format="yuv420p")
            fr.pts, fr.time_base = i, Fraction(1, 30)
            for p in s.encode(fr):
                out.mux(p)
        for p in s.encode(None):
            out.mux(p)
    got = []
    src = open_video(f"file:{path}", realtime=False, on_frame=got.append, max_age_ms=1e9)
    with src:
        deadline = time.monotonic() + 5
        while src.state != "ended" and time.monotonic() < deadline:
            time.sleep(0.02)
    assert src.state == "ended" and len(got) == 12
    for i, f in enumerate(got):
        assert abs(f.capture_time_us - round(i * 1e6 / 30)) <= 1000  # mkv stamps in ms
        assert_image(f, i)


def test_missing_v4l2_device_is_retried_not_fatal():
    with open_video("v4l2:/dev/video-does-not-exist") as src:
        assert wait_for(lambda: src.counters()["open_errors"] >= 1, 5.0)   # the first attempt failed ...
        assert src.latest(0.05) is None                                      # ... and the source lives on
        c = src.counters()
    assert c["open_errors"] >= 1 and c["state"] == "waiting"
    assert "video-does-not-exist" in src.last_error


def test_a_second_source_on_the_same_port_is_refused():
    with open_video("udp://127.0.0.1:0") as src:
        port = src.local_address[1]
        with pytest.raises(ValueError, match=f"cannot bind UDP 127.0.0.1:{port}"):
            open_video(f"rtp://127.0.0.1:{port}")
    open_video(f"udp://127.0.0.1:{port}").stop()  # free again once the first one closed


def test_bad_uris_and_sdp_are_named():
    for uri, word in [("udp://127.0.0.1", "HOST:PORT"), ("http://x/y", "unknown scheme"), ("zenoh:a/@b", "@"),
                      ("udp://127.0.0.1:99999", "port 0..65535"), ("rtp://127.0.0.1:5600?pt=300", "payload type")]:
        with pytest.raises(ValueError, match=word):
            open_video(uri)
    with pytest.raises(ValueError, match="timestamps"):
        open_video("udp://127.0.0.1:0", timestamps="wall")
    assert parse_sdp_payload_type("m=video 5600 RTP/AVP 97\na=rtpmap:97 H264/90000\n") == 97
    with pytest.raises(ValueError, match="cam.sdp.*rtpmap"):
        parse_sdp_payload_type("m=video 5600 RTP/AVP 97\n", "cam.sdp")
    with pytest.raises(ValueError, match="shape"):
        H264Streamer("udp://127.0.0.1:9", W, H).send(np.zeros((10, 10), np.uint8), 1)


def test_image_payload_roundtrip_and_errors():
    img = scene(3)
    raw, enc = pack_image(img, 123456789, 7, jpeg_quality=None)
    out, t, seq = unpack_image(raw)
    assert enc == "application/octet-stream" and (out == img).all() and t == 123456789 and seq == 7
    jpg, enc = pack_image(img, 5, 8)
    out, t, seq = unpack_image(jpg)
    assert enc == "image/jpeg" and len(jpg) < len(raw) and np.abs(out.astype(int) - img).mean() < 3
    with pytest.raises(ValueError, match="magic"):
        unpack_image(b"XXXX" + raw[4:])
    with pytest.raises(ValueError, match="raw body"):
        unpack_image(raw[:-1])


class NsClock:
    """Like link.mavlink.MavlinkLink: nanosecond input, None until time sync converged."""

    def __init__(self):
        self.synced = False

    def to_vehicle_us(self, local_monotonic_ns: int):
        return int(local_monotonic_ns / 1000 + 2_000_000) if self.synced else None


def test_nanosecond_clock_and_unsynced_clock_withhold_arrival_frames():
    clock = NsClock()
    with open_video("udp://127.0.0.1:0", timestamps="arrival", clock=clock, max_age_ms=1e9) as src:
        with H264Streamer(f"udp://127.0.0.1:{src.local_address[1]}", W, H) as st:
            _, got = stream(src, st, 5, wait=0.05)
            wait_decoded(src, 4)
            assert not got and src.counters()["no_clock"] >= 4
            clock.synced = True
            sent, got = stream(src, st, 8, first=5)
    assert len(got) >= 4
    for f in got:  # vehicle clock = local + 2 s: captured (arrived) after it was sent, before it was decoded
        t_sent = f.source_pts * 100 // 9
        assert t_sent - 1000 <= f.capture_time_us - 2_000_000 <= f.arrival_time * 1e6 + 1000


def test_a_loss_the_continuity_counter_wraps_over_is_still_caught():
    """Exactly 16 TS packets lost across a frame boundary leave the 4-bit continuity counter
    in step: the unit before loses its tail and the next its start. The demuxer must still
    flag it (a unit overrunning its PES length, or data outside any unit), so the decoder
    waits for a key frame instead of decoding one frame's bytes as another's."""
    import socket

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    with H264Streamer(f"udp://127.0.0.1:{rx.getsockname()[1]}", W, H) as st:
        for i in range(12):
            st.send(scene(i), 1_000_000 + i * 33_333)
    data = b""
    try:
        while True:
            data += rx.recv(65536)
    except socket.timeout:
        pass
    rx.close()
    pkts = [data[k:k + 188] for k in range(0, len(data), 188)]
    vpid = None
    starts = []
    for k, p in enumerate(pkts):
        pid = ((p[1] & 0x1F) << 8) | p[2]
        if p[1] & 0x40 and p[4:7] == b"\x00\x00\x01" if not p[3] & 0x20 else False:
            vpid = pid if vpid is None and pid > 0x20 else vpid
        if vpid is not None and pid == vpid and p[1] & 0x40:
            starts.append(k)
    clean = TSDemuxer().feed(b"".join(pkts), 0.0)
    assert len(clean) >= 10 and not any(u.corrupt or u.after_gap for u in clean[1:])
    hit = starts[6]                       # the start of a P frame in the middle of the GOP
    lossy = pkts[:hit - 8] + pkts[hit + 8:]
    units = TSDemuxer().feed(b"".join(lossy), 0.0)
    assert any(u.corrupt or u.after_gap for u in units[4:8]), [(u.corrupt, u.after_gap) for u in units]


def _muxed_ts(bounded_pes: bool, n: int = 12) -> bytes:
    """n frames of H.264 in MPEG-TS from FFmpeg's muxer; ``bounded_pes``: video PES with their
    lengths (FFmpeg leaves them 0, unbounded, by default)."""
    import av

    chunks: list[bytes] = []

    class Sink:
        def write(self, b):
            chunks.append(bytes(b))
            return len(b)

    with av.open(Sink(), "w", format="mpegts", options={"omit_video_pes_length": "0" if bounded_pes else "1"}) as out:
        s = out.add_stream("libx264", rate=30)
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        s.codec_context.options = {"preset": "ultrafast", "tune": "zerolatency", "g": "5"}
        for i in range(n):
            fr = av.VideoFrame.from_ndarray(scene(i), format="gray").reformat(format="yuv420p")
            fr.pts = i
            for p in s.encode(fr):
                out.mux(p)
    return b"".join(chunks)


@pytest.mark.parametrize("bounded_pes", [False, True])
def test_ts_demuxer_one_pass_path_gives_what_packet_by_packet_gives(bounded_pes, monkeypatch):
    """TSDemuxer.feed takes a datagram that only continues the open PES in one pass
    (``_continues``); on FFmpeg's TS cut into 7-packet datagrams, then damaged (datagrams lost,
    repeated, swapped, truncated, bytes flipped in headers and payloads), it gives the units,
    flags and error counts the packet-by-packet path gives."""
    data = _muxed_ts(bounded_pes)
    clean = [data[k:k + 1316] for k in range(0, len(data), 1316)]

    def run(datagrams, one_pass: bool):
        d = TSDemuxer()
        if not one_pass:
            monkeypatch.setattr(d, "_continues", lambda data: None)
        took = 0
        if one_pass:
            orig = d._continues

            def spy(b):
                nonlocal took
                r = orig(b)
                took += r is not None
                return r
            monkeypatch.setattr(d, "_continues", spy)
        units = [u for g in datagrams for u in d.feed(g, 0.0)] + d.flush()
        return [(u.data, u.pts, u.corrupt, u.after_gap) for u in units], d.cc_errors, d.sync_errors, took

    rng = np.random.default_rng(3)
    cases = [clean]
    for _ in range(60):
        g = list(clean)
        for _ in range(int(rng.integers(1, 4))):
            k = int(rng.integers(0, len(g)))
            kind = int(rng.integers(0, 5))
            if kind == 0:
                del g[k]
            elif kind == 1:
                g.insert(k, g[k])
            elif kind == 2 and k + 1 < len(g):
                g[k], g[k + 1] = g[k + 1], g[k]
            elif kind == 3:
                g[k] = g[k][:int(rng.integers(1, len(g[k])))]
            else:
                b = bytearray(g[k])
                pos = int(rng.integers(0, 4)) + 188 * int(rng.integers(0, len(b) // 188)) if rng.random() < 0.7 \
                    else int(rng.integers(0, len(b)))
                b[pos] ^= 1 << int(rng.integers(0, 8))
                g[k] = bytes(b)
        cases.append(g)
    fast_total = 0
    for g in cases:
        a, b = run(g, False), run(g, True)
        assert a[:3] == b[:3]
        fast_total += b[3]
    ref = run(clean, True)
    assert len(ref[0]) == 12 and not any(c or gap for _, _, c, gap in ref[0])
    assert ref[3] > len(clean) // 2          # most datagrams took the one pass
    assert fast_total > 0

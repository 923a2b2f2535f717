"""Hostile and broken video input: other senders, crafted timestamps, camera clocks, unusable streams.

Real UDP sockets on 127.0.0.1, real H.264 from the fake vehicle's streamer (PyAV/libx264);
the attacks are crafted datagrams sent from a second socket or, where the attacker is assumed
to share the camera's address, from the streamer's own socket. The vehicle clock is this
host's monotonic clock (``LocalClock``), so a capture time can be checked against "now".
"""
from __future__ import annotations

import logging
import random
import socket
import struct
import time

import numpy as np
import pytest

from estimator.timebase import ns_to_us
from gcs.config_schema import SCHEMA
from link.fakevehicle.streamer import H264Streamer, capture_us_to_pts
from link.video import (ImageTooLarge, PtsClockMap, PtsTracker, jpeg_size, open_video, pack_image,
                        unpack_image)
from tests.helpers import LocalClock, ManualClock, free_port, now_us, rtp_packet, wait_for
from tests.helpers import scene as support_scene

W, H = 320, 240
VIDEO_PID = 0x100  # FFmpeg's mpegts muxer: the first elementary stream


def scene(i: int) -> np.ndarray:
    return support_scene(i, W, H)


def attacker() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def _rtp(seq: int, ts: int, ssrc: int, payload: bytes, pt: int = 96) -> bytes:
    """One whole-frame RTP datagram (marker set) of stream ``ssrc``."""
    return rtp_packet(seq, ts, payload, ssrc=ssrc, marker=True, pt=pt)


def pes_pts(pts: int) -> bytes:
    pts &= (1 << 33) - 1
    return bytes((0x21 | ((pts >> 29) & 0x0E), (pts >> 22) & 0xFF, 0x01 | ((pts >> 14) & 0xFE), (pts >> 7) & 0xFF,
                  0x01 | ((pts << 1) & 0xFE)))


def ts_packet_discontinuity(pid: int, pts: int, cc: int, rng: random.Random) -> bytes:
    """A TS packet on `pid` that starts a PES with `pts`, its adaptation field flagging a discontinuity."""
    pes = b"\x00\x00\x01\xe0\x00\x00\x80\x80\x05" + pes_pts(pts) + b"\x00\x00\x00\x01\x65" + rng.randbytes(60)
    af = bytes((0x80,))  # discontinuity_indicator
    head = bytes((0x47, 0x40 | (pid >> 8), pid & 0xFF, 0x30 | (cc & 0xF)))
    stuffing = 188 - 4 - 1 - len(af) - len(pes)
    return head + bytes((len(af) + stuffing,)) + af + b"\xff" * stuffing + pes


class Run:
    """Stream frames stamped with the local clock; collect every frame the source hands out."""

    def __init__(self, container: str = "rtp", gop: int = 10, **kw):
        self.got: list = []
        self.sent: dict[int, int] = {}
        scheme = "rtp" if container == "rtp" else "udp"
        kw.setdefault("clock", LocalClock())
        kw.setdefault("max_age_ms", 1e9)  # these tests are about times, not the machine's speed
        self.src = open_video(f"{scheme}://127.0.0.1:0", on_frame=self.got.append, **kw)
        self.port = self.src.local_address[1]
        self.st = H264Streamer(f"udp://127.0.0.1:{self.port}", W, H, container=container, gop=gop)
        self.i = 0

    def __enter__(self) -> "Run":
        self.src.start()
        return self

    def __exit__(self, *exc) -> None:
        self.st.close()
        time.sleep(0.2)
        self.src.stop()

    def frames(self, n: int, fps: float = 30.0, between=None, stamp=None) -> None:
        t_next = time.monotonic()
        for _ in range(n):
            t = now_us()
            self.st.send(scene(self.i), t if stamp is None else stamp(t))
            self.sent[t if stamp is None else stamp(t)] = self.i
            if between is not None:
                between(self.i)
            self.i += 1
            t_next += 1.0 / fps
            time.sleep(max(0.0, t_next - time.monotonic()))
        time.sleep(0.2)

    def check_times(self, since_index: int = 0) -> list:
        """Frames handed out for sent index >= since_index; each carries its own capture time exactly."""
        out = []
        for f in self.got:
            t = min(self.sent, key=lambda s: abs(s - f.capture_time_us))
            assert abs(t - f.capture_time_us) <= 6, f"frame stamped {(f.capture_time_us - t) / 1e6:+.3f} s off"
            assert f.capture_time_us <= f.arrival_time * 1e6 + 50_000, "a frame stamped in the future was handed out"
            if self.sent[t] >= since_index:
                out.append(f)
        return out


# --------------------------------------------------------------------------------------
# 1. the stream is pinned: other senders cannot move its timestamps or cut it
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("same_address", [False, True])
def test_crafted_rtp_packets_with_random_ssrc_do_not_shift_timestamps(same_address):
    rng = random.Random(1)
    with Run("rtp") as run:
        evil = run.st._sock if same_address else attacker()
        run.frames(15)
        base = capture_us_to_pts(now_us()) + (1 << 30)
        for k in range(4):  # timestamps stepping 2**30 from the stream's: four of them are one 32-bit wrap
            pkt = _rtp(rng.randrange(1 << 16), base + k * (1 << 30), rng.randrange(1, 1 << 32),
                             b"\x65" + rng.randbytes(200))
            evil.sendto(pkt, ("127.0.0.1", run.port))
        run.frames(30)
        after = run.check_times(since_index=15)
        c = run.src.counters()
    assert len(after) >= 20, c
    assert c["foreign_packets"] >= 4 and c["relocks"] == 0


@pytest.mark.parametrize("same_address", [False, True])
def test_ts_discontinuity_packets_stepping_2_31_do_not_shift_timestamps(same_address):
    rng = random.Random(2)
    with Run("mpegts", gop=10) as run:
        evil = run.st._sock if same_address else attacker()
        run.frames(15)
        base = capture_us_to_pts(now_us()) + (1 << 31)
        for k in range(4):  # PTS stepping 2**31 from the stream's: four of them are one 33-bit wrap
            evil.sendto(ts_packet_discontinuity(VIDEO_PID, base + k * (1 << 31), rng.randrange(16), rng),
                        ("127.0.0.1", run.port))
            time.sleep(0.03)
        run.frames(40)
        after = run.check_times(since_index=15)
        c = run.src.counters()
    assert len(after) >= 20, c  # decoding resumes at the next IDR (every 10 frames) at worst
    if not same_address:
        assert c["foreign_packets"] == 4


@pytest.mark.parametrize("container", ["rtp", "mpegts"])
def test_random_datagrams_before_and_during_the_stream_change_nothing(container):
    rng = random.Random(3)
    evil = attacker()
    with Run(container) as run:
        for _ in range(1000):  # before the camera starts: nothing to pin yet
            evil.sendto(rng.randbytes(rng.randrange(12, 1400)), ("127.0.0.1", run.port))

        def junk(i):
            for _ in range(17):
                evil.sendto(rng.randbytes(rng.randrange(12, 1400)), ("127.0.0.1", run.port))

        run.frames(60, between=junk)
        got = run.check_times()
        c = run.src.counters()
    assert len(got) >= 45, c
    assert c["foreign_packets"] >= 1900  # all 2000, but a few may find the socket buffer full


def test_sixty_random_ssrc_packets_a_second_do_not_cut_delivery():
    rng = random.Random(4)
    with Run("rtp") as run:
        sock = run.st._sock  # from the camera's own address: only the SSRC tells them apart

        def flood(i):
            for _ in range(2):  # 2 a frame at 30 fps
                sock.sendto(_rtp(rng.randrange(1 << 16), rng.randrange(1 << 32), rng.randrange(1, 1 << 32),
                                       b"\x41" + rng.randbytes(100)), ("127.0.0.1", run.port))

        run.frames(90, between=flood)
        got = run.check_times()
        c = run.src.counters()
    assert len(got) >= 0.8 * 90, c  # not one a second (a new SSRC used to restart the depacketizer)
    assert c["foreign_packets"] >= 170


@pytest.mark.parametrize("container", ["rtp", "mpegts"])
def test_a_second_sender_one_hour_ahead_is_never_used(container):
    with Run(container) as run:
        other = H264Streamer(f"udp://127.0.0.1:{run.port}", W, H, container=container)
        try:
            run.frames(10)

            def ahead(i):
                if i < 13:
                    other.send(scene(i), now_us() + 3600 * 1_000_000)

            run.frames(40, between=ahead)
        finally:
            other.close()
        got = run.check_times(since_index=13)
        c = run.src.counters()
    assert len(got) >= 30, c
    assert c["foreign_packets"] >= 3 and c["frames_future"] == 0  # dropped before decoding


def test_an_encoder_restarted_on_the_same_socket_is_followed_at_once():
    with Run("rtp") as run:
        run.frames(15)
        old = run.st
        new = H264Streamer(f"udp://127.0.0.1:{run.port}", W, H, container="rtp", gop=10)  # a new SSRC
        new._sock.close()
        new._sock, old._sock = old._sock, socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the same source address
        old.close()
        run.st = new
        # no wait: the old SSRC has been quiet since frames() returned (0.2 s), longer than the
        # few frames (relock_same_address_s) after which a new SSRC of its address takes over, not 1 s
        run.frames(15)
        got = run.check_times(since_index=15)
        c = run.src.counters()
    assert c["relocks"] == 1 and len(got) >= 12, c


def test_stream_pin_on_simulated_time():
    from link.video import StreamPin

    cam, evil = ("127.0.0.1", 5000), ("127.0.0.1", 6000)
    pin = StreamPin("rtp", payload_type=96)
    rng = random.Random(8)
    assert pin.admit(rng.randbytes(300), evil, 0.0) == ([], False)  # not RTP: never pinned
    assert pin.admit(_rtp(1, 0, 7, b"\x41"), cam, 0.01)[0] == []  # held until it proves to be a stream
    assert pin.admit(_rtp(2, 0, 7, b"\x41"), cam, 0.02)[0] == []
    out, relocked = pin.admit(_rtp(3, 0, 7, b"\x41"), cam, 0.03)
    assert [t for _, t in out] == [0.01, 0.02, 0.03] and not relocked and pin.describe() == "127.0.0.1:5000 SSRC 0x00000007"
    for k in range(3):  # another sender's proper stream while the camera talks: dropped
        assert pin.admit(_rtp(k, 0, 8, b"\x41"), evil, 0.04 + k / 100)[0] == []
        assert pin.admit(_rtp(4 + k, 0, 7, b"\x41"), cam, 0.04 + k / 100)[0]
    # the camera falls silent: the other stream takes over after relock_s, with its recent packets
    assert pin.admit(_rtp(3, 0, 8, b"\x41"), evil, 0.5)[0] == []
    out, relocked = pin.admit(_rtp(4, 0, 8, b"\x41"), evil, 1.1)
    assert relocked and len(out) == 5 and pin.relocks == 1
    assert pin.foreign == 1  # dropped for good: the junk; the new stream's held packets were handed over
    assert pin.admit(_rtp(5, 0, 8, b"\x41", pt=97), evil, 1.2)[0]  # the pinned stream's own bad packets go on
    rtcp_rr = bytes((0x81, 201)) + struct.pack("!HII", 7, 8, 99) + bytes(20)  # a receiver report
    assert pin.admit(rtcp_rr, cam, 1.3) == ([], False) and pin.foreign == 1


class WarpStreamer(H264Streamer):
    """A camera whose clock may step back (the streamer itself refuses stamps that do not increase)."""

    def send(self, image, capture_time_us):
        self._last_pts = None
        super().send(image, capture_time_us)


def test_one_future_frame_of_the_pinned_stream_does_not_make_later_frames_late():
    with Run("rtp") as run:
        run.st.close()
        run.st = WarpStreamer(f"udp://127.0.0.1:{run.port}", W, H, container="rtp", gop=10)
        run.frames(10)
        run.frames(1, stamp=lambda t: t + 1_000_000)  # within the jump bound, but 1 s ahead of the vehicle
        run.frames(1, stamp=lambda t: t + 3600 * 1_000_000)  # beyond it
        run.frames(30)
        got = run.check_times(since_index=12)
        c = run.src.counters()
    assert len(got) >= 25, c
    assert c["frames_future"] == 1 and c["pts_refused"] == 1 and c["pts_reanchors"] == 0 and c["late"] == 0


def test_a_persistent_step_of_the_pinned_stream_reanchors_and_future_frames_are_counted(caplog):
    caplog.set_level(logging.WARNING, logger="tagnav.video")
    with Run("rtp") as run:
        run.frames(10)
        run.frames(20, stamp=lambda t: t + 3600 * 1_000_000)  # the camera's clock stepped an hour ahead
        got = run.check_times()
        c = run.src.counters()
    assert len(got) >= 7 and not run.check_times(since_index=10)
    assert c["pts_refused"] == 4  # the 5th frame of the new timeline confirms it...
    assert c["frames_future"] >= 14 and c["pts_reanchors"] == 0  # ...but it lies in the future: never used
    future_logs = [r for r in caplog.records if "future" in r.getMessage()]
    assert len(future_logs) == 1


def test_pts_tracker_refuses_wrap_attacks_and_follows_a_reboot():
    t = PtsTracker(33)
    arrival = 0.0

    def feed(raw):
        nonlocal arrival
        arrival += 1 / 30
        v, verdict = t.propose(raw, arrival)
        if v is not None:
            t.commit()
        return v

    base = 5_000_000_000
    assert [feed(base + 3000 * k) for k in range(3)] == [base, base + 3000, base + 6000]
    for k in range(4):  # 4 stamps stepping 2**31 (from a random start): never 5 in a row that agree
        assert feed(base + 6000 + 10 ** 9 + k * (1 << 31)) is None
    assert feed(base + 9000) == base + 9000 and t.reanchors == 0 and t.refused == 4
    reboot = [feed(3000 * k) for k in range(6)]  # the vehicle rebooted: its clock starts again
    assert reboot[:4] == [None] * 4 and reboot[4] is not None and t.reanchors == 1
    assert reboot[5] - reboot[4] == 3000
    # a sender quiet for 20 s resumes 20 s on: plausible, not a jump
    arrival += 20.0
    last = reboot[5]
    assert feed((last + 20 * 90_000) % (1 << 33)) == last + 20 * 90_000


# --------------------------------------------------------------------------------------
# 3. camera clocks: PTS on another epoch, drifting, mapped onto the vehicle clock
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("drift_ppm", [50.0, -50.0])
def test_clock_map_recovers_capture_times_on_another_epoch_with_drift(drift_ppm):
    rng = np.random.default_rng(5)
    m = PtsClockMap(latency_us=20_000)
    epoch = 3600e6 + 123_456.0  # the camera's PTS: vehicle boot time + 3600 s
    errs = []
    for k in range(30 * 180):  # 3 minutes at 30 fps: 9 ms of drift
        truth = 10e6 + k * 33_333.3
        pts = int(epoch + truth * (1 + drift_ppm * 1e-6))
        # the link: 20 ms fixed, exponential jitter (mean 6 ms), a 200 ms stall now and then
        delay = 20_000 + rng.exponential(6_000) + (200_000 if rng.random() < 0.01 else 0)
        arrival = int(truth + delay)
        m.add(pts, arrival)
        errs.append(m.capture_us(pts, arrival) - truth)
    errs = np.array(errs[30 * 5:]) / 1000  # after 5 s
    assert np.abs(errs).max() < 3.0, (errs.min(), errs.max())
    assert abs(np.median(errs)) < 1.0
    assert abs(m.drift_ppm - drift_ppm) < 15


def test_clock_map_follows_a_vehicle_clock_going_back_and_refuses_one_going_ahead_until_reset():
    """Back: no frame arrives before it was sent, so the old envelope is void at once. Ahead, the
    lag rises as it does when the link holds the video: the offset does not follow (the frames
    are stamped on the old clock, as old as they are on the new one: late) until ``reset()``,
    which the source calls when the clock model's ``clock_epoch`` changes."""
    for jump_s in (-100.0, 100.0):
        m = PtsClockMap()
        caps = []
        for k in range(300):
            if k == 250 and jump_s > 0:
                m.reset()
            truth = 5e6 + k * 33_333 + (jump_s * 1e6 if k >= 150 else 0)  # the vehicle clock steps at frame 150
            pts = 1_000_000 + k * 33_333
            m.add(pts, int(truth + 4_000))
            caps.append(m.capture_us(pts, int(truth + 4_000)) - truth)
        caps = np.array(caps)
        if jump_s < 0:
            assert m.resets == 1 and np.abs(caps[160:]).max() <= 4_000
        else:
            assert np.abs(caps[150:250] + jump_s * 1e6).max() <= 4_000, "stamped on the old clock"
            assert m.latency_steps == 1 and m.resets == 1 and np.abs(caps[250:]).max() <= 4_000


class OffsetClock:
    """A vehicle clock ``offset_us`` ahead of the local monotonic clock."""

    def __init__(self, offset_us: int):
        self.offset_us = int(offset_us)

    def to_vehicle_us(self, local_monotonic_ns: int) -> int:
        return ns_to_us(local_monotonic_ns) + self.offset_us


class EpochClock(OffsetClock):
    """A clock model that, like link.mavlink's, counts its resets in ``clock_epoch``."""

    clock_epoch = 0


def test_mapped_frames_follow_a_vehicle_clock_reset_of_the_clock_model():
    epoch_us = 3600 * 1_000_000
    clock = EpochClock(0)
    with Run("rtp", timestamps="mapped", clock=clock, max_age_ms=250.0) as run:
        run.frames(45, stamp=lambda t: t + epoch_us)
        n = len(run.got)
        clock.offset_us, clock.clock_epoch = 100_000_000, 1  # the vehicle clock 100 s ahead, a reset
        run.frames(45, stamp=lambda t: t + epoch_us)
        c = run.src.counters()
    assert n >= 30 and len(run.got) - n >= 30 and c["clock_map"]["resets"] == 1, c
    for f in run.got[n + 5:]:
        truth = min(run.sent, key=lambda s: abs(s - f.source_pts * 100 / 9)) - epoch_us + 100_000_000
        assert 0 <= f.capture_time_us - truth <= 50_000, (f.capture_time_us - truth)


def test_clock_map_reset_follows_a_new_epoch():
    m = PtsClockMap()
    for k in range(100):
        m.add(1_000_000 + k * 33_333, 50_000_000 + k * 33_333)
    m.reset()
    m.add(7, 60_000_000)
    assert m.capture_us(7 + 33_333, 60_033_333) == 60_033_333 and m.resets == 1


@pytest.mark.parametrize("container", ["rtp", "mpegts"])
def test_mapped_timestamps_put_a_camera_an_hour_ahead_on_the_vehicle_clock(container):
    epoch_us = 3600 * 1_000_000
    with Run(container, timestamps="mapped", latency_ms=0.0) as run:
        run.frames(60, stamp=lambda t: t + epoch_us)
        c = run.src.counters()
    assert len(run.got) >= 50 and c["frames_future"] == 0, c
    assert abs(c["clock_map"]["offset_s"] + 3600) < 0.05  # vehicle - camera time, in the status
    errs_ms = []
    for f in run.got:
        truth = min((s - epoch_us for s in run.sent), key=lambda s: abs(s + epoch_us - f.source_pts * 100 / 9))
        errs_ms.append((f.capture_time_us - truth) / 1000)
    errs_ms = np.array(errs_ms[10:])
    # the capture time of the fastest frames' lag (encode + loopback): milliseconds, not an hour
    assert errs_ms.min() >= -1.0 and np.median(errs_ms) <= 25.0, errs_ms


@pytest.mark.parametrize("container, bits", [("rtp", 32), ("mpegts", 33)])
def test_a_vehicle_clock_past_the_stamps_wrap_reads_them_as_they_are(container, bits):
    """A vehicle up for longer than its camera's counter wraps (RTP 13.3 h, TS 26.5 h): the
    stamps on its clock are read on the wrap nearest to its now, the capture times are the
    stamps sent, none is taken for another wrap's (far in the past, or in the future)."""
    wrap_us = (1 << bits) * 100 // 9
    off = wrap_us + 20_000_000 - now_us()     # the vehicle clock 20 s past a wrap
    with Run(container, clock=OffsetClock(off)) as run:
        run.frames(30, stamp=lambda t: t + off)
        c = run.src.counters()
    assert len(run.got) >= 25 and c["frames_future"] == 0 and c["pts_refused"] == 0, c
    for f in run.got:
        t = min(run.sent, key=lambda s: abs(s - f.capture_time_us))
        assert abs(t - f.capture_time_us) <= 6, f"frame stamped {(f.capture_time_us - t) / 1e6:+.3f} s off"


def test_stream_timestamps_an_hour_ahead_are_refused_as_future():
    with Run("rtp") as run:
        run.frames(20, stamp=lambda t: t + 3600 * 1_000_000)
        c = run.src.counters()
    assert not run.got and c["frames_future"] >= 18


@pytest.mark.parametrize("delay_s, hold_s", [(0.5, 14.0), (1.5, 5.0)])
def test_a_video_delay_that_sets_in_mid_stream_is_refused_not_absorbed_into_the_offset(delay_s, hold_s):
    """A relay between camera and service (tagnav's link emulator, real UDP) passes the first
    3 s untouched, then holds every datagram ``delay_s``. The least lag steps up by that much:
    a latency change, not drift (100 ppm is 1.4 ms over 14 s). No frame is handed out as fresh
    while it is ``max_age_ms`` old or more (the frame's time is what an estimate is stamped
    with): the frames are late, counted, and the step is on the status; once the delay ends,
    frames flow again on the old offset."""
    from link.fakevehicle.netem import LinkModel, UdpRelay

    epoch_us = 3600 * 1_000_000  # the camera's own epoch
    max_age_ms = 250.0
    got: list = []
    src = open_video("rtp://127.0.0.1:0", timestamps="mapped", latency_ms=0.0, clock=LocalClock(),
                     max_age_ms=max_age_ms, on_frame=got.append)
    relay = UdpRelay(src.local_address, LinkModel(), name="video").start()
    st = H264Streamer(f"udp://127.0.0.1:{relay.port}", W, H, container="rtp", gop=10)
    sent: dict[int, int] = {}  # RTP timestamp (32 bits) -> true capture time, µs
    phases: dict[str, dict] = {}
    src.start()
    try:
        i, t_next = 0, time.monotonic()
        for phase, seconds, model in (("good", 3.0, LinkModel()), ("delayed", hold_s, LinkModel(delay_ms=delay_s * 1e3)),
                                      ("over", 3.0 + delay_s, LinkModel())):
            relay.set_models(up=model)
            for _ in range(int(seconds * 30)):
                t = now_us()
                sent[capture_us_to_pts(t + epoch_us) & 0xFFFFFFFF] = t
                st.send(scene(i), t + epoch_us)
                i += 1
                t_next += 1 / 30
                time.sleep(max(0.0, t_next - time.monotonic()))
            phases[phase] = dict(src.counters(), handed_out=len(got))
    finally:
        st.close()
        relay.stop()
        src.stop()
    assert phases["good"]["handed_out"] >= 60, phases["good"]
    # A frame's stamp is late by the least lag of the good start (encoding and loopback, a few ms,
    # which latency_ms = 0 does not declare and mapped cannot see): that much, and no more
    # (the first second's frames are stamped on the least lag seen so far, which the first frames,
    # waiting for the encoder and the decoder to start, overstate)
    lag0_ms = min(f.capture_time_us - sent[f.source_pts & 0xFFFFFFFF] for f in got) / 1e3
    settled = min(sent.values()) + 1_000_000
    # the offset may rise at the clocks' drift bound (100 ppm: 1.4 ms over 14 s), so a frame's
    # true age may pass max_age_ms by the start's lag plus that much
    t0_us = min(sent.values())
    stale = []
    for f in got:
        truth = sent[f.source_pts & 0xFFFFFFFF]
        age_ms = (f.arrival_time * 1e6 - truth) / 1e3
        drift_ms = 100e-6 * (truth - t0_us) / 1e3
        if age_ms >= max_age_ms + lag0_ms + drift_ms or (truth > settled and (f.capture_time_us - truth) / 1e3 > lag0_ms + 20):
            stale.append((round(age_ms), round((f.arrival_time * 1e6 - f.capture_time_us) / 1e3)))
    assert 0 <= lag0_ms < 30, lag0_ms
    assert not stale, f"{len(stale)} frames handed out {max_age_ms} ms old or more, or stamped more than 20 ms " \
                      f"later than the start's {lag0_ms:.1f} ms (true age, stamped age ms): {stale[:5]}; " \
                      f"{phases['delayed']}"
    d, o = phases["delayed"], phases["over"]
    assert d["late"] >= 30 * (hold_s - delay_s - 1), d  # the first delay_s of the phase is still on the way
    cm = d["clock_map"]
    assert cm["latency_steps"] == 1 and abs(cm["lag_excess_ms"] - delay_s * 1e3) < 100, cm
    assert abs(cm["offset_s"] + 3600) < 0.05, cm  # the offset stayed where the good start put it
    assert o["handed_out"] - d["handed_out"] >= 30, o  # back on the old offset once the delay ended
    assert o["clock_map"]["lag_excess_ms"] < 50, o["clock_map"]


# --------------------------------------------------------------------------------------
# 4. unusable video is reported, not ignored
# --------------------------------------------------------------------------------------
def _hevc_ts_datagrams(n: int) -> list[bytes]:
    import av

    out: list[bytes] = []

    class Sink:
        def write(self, b):
            out.append(bytes(b))
            return len(b)

    with av.open(Sink(), "w", format="mpegts") as c:
        s = c.add_stream("libx265", rate=30)
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        s.codec_context.options = {"preset": "ultrafast", "x265-params": "log-level=none"}
        for i in range(n):
            fr = av.VideoFrame.from_ndarray(scene(i), format="gray").reformat(format="yuv420p")
            fr.pts = i
            for p in s.encode(fr):
                c.mux(p)
    data = b"".join(out)
    data = data[: len(data) // 1316 * 1316]
    return [data[k:k + 1316] for k in range(0, len(data), 1316)]


def _hevc_rtp_datagrams(n: int) -> list[bytes]:
    """H.265 in RTP as RFC 7798 packs it: single NAL units, FU (type 49) above 1400 bytes."""
    import av

    from link.fakevehicle.streamer import split_annexb

    ctx = av.CodecContext.create("libx265", "w")
    ctx.width, ctx.height, ctx.pix_fmt = W, H, "yuv420p"
    ctx.options = {"preset": "ultrafast", "tune": "zerolatency", "x265-params": "log-level=none"}
    out, seq = [], 0
    for i in range(n):
        fr = av.VideoFrame.from_ndarray(scene(i), format="gray").reformat(format="yuv420p")
        fr.pts = i
        for pkt in ctx.encode(fr):
            for nal in split_annexb(bytes(pkt)):
                if len(nal) <= 1400:
                    parts = [nal]
                else:
                    hdr = bytes(((49 << 1) | (nal[0] & 0x81), nal[1]))
                    body = nal[2:]
                    parts = [hdr + bytes(((0x80 if k == 0 else 0) | (0x40 if k + 1398 >= len(body) else 0) |
                                          ((nal[0] >> 1) & 0x3F),)) + body[k:k + 1398]
                             for k in range(0, len(body), 1398)]
                for part in parts:
                    out.append(_rtp(seq, i * 3000, 0x265, part))
                    seq += 1
    return out


def _jpeg(i: int) -> bytes:
    import cv2

    return cv2.imencode(".jpg", scene(i))[1].tobytes()


@pytest.mark.parametrize("case,uri,expect", [
    ("hevc_ts", "udp", "H.265/HEVC"),
    ("hevc_rtp", "rtp", "H.265/HEVC"),
    ("mjpeg_udp", "udp", "JPEG"),
    ("mjpeg_rtp", "rtp", "payload type 26"),
    ("garbage", "rtp", "unrecognised"),
    ("bad_h264", "rtp", "H.264 that does not decode"),
    ("rtp_on_udp", "udp", "use an rtp://"),
])
def test_unusable_video_is_reported_with_what_was_received(case, uri, expect, caplog):
    caplog.set_level(logging.ERROR, logger="tagnav.video")
    rng = random.Random(6)
    sock = attacker()
    clock = ManualClock()   # the source's rules read it: UNUSABLE_AFTER_S of data passes in fewer datagrams
    with open_video(f"{uri}://127.0.0.1:0", local_clock=clock) as src:
        dest = ("127.0.0.1", src.local_address[1])
        if case == "hevc_ts":
            datagrams = _hevc_ts_datagrams(45)
        elif case == "hevc_rtp":
            datagrams = _hevc_rtp_datagrams(45)
        elif case == "mjpeg_udp":
            datagrams = [_jpeg(i)[:60000] for i in range(45)]
        elif case == "mjpeg_rtp":  # RFC 2435: 8-byte JPEG header + scan data, payload type 26
            datagrams = [_rtp(i, i * 3000, 77, b"\x00" * 8 + _jpeg(i)[600:1800], pt=26) for i in range(45)]
        elif case == "garbage":
            datagrams = [bytes((0x13,)) + rng.randbytes(800) for _ in range(45)]
        elif case == "bad_h264":  # well-formed RTP and NAL headers, slices that are noise
            datagrams = [_rtp(i, i * 3000, 99, (b"\x67\x42\x00\x1f" + rng.randbytes(30)) if i % 15 == 0 else
                                    b"\x65" + rng.randbytes(900)) for i in range(45)]
        else:
            datagrams = [_rtp(i, i * 3000, 5, b"\x65" + rng.randbytes(900)) for i in range(45)]
        t_end = time.monotonic() + 8.0
        k = 0
        while time.monotonic() < t_end and src.video_error is None:  # a camera keeps sending
            sock.sendto(datagrams[k % len(datagrams)], dest)
            k += 1
            time.sleep(0.02)
            clock.advance(0.08)   # 0.1 s between datagrams on the source's clock
        err = src.video_error
        c = src.counters()
    assert err is not None and expect in err, err
    assert c["video_error"] == err and c["unusable"] == 1 and c["decoded"] == 0
    logged = [r.getMessage() for r in caplog.records if "unusable video" in r.getMessage()]
    assert len(logged) == 1 and expect in logged[0]


def test_video_error_clears_when_a_real_stream_arrives():
    sock = attacker()
    clock = ManualClock()   # the source's rules read it: UNUSABLE_AFTER_S of data passes in fewer datagrams
    with Run("mpegts", local_clock=clock) as run:
        deadline = time.monotonic() + 8.0
        while run.src.video_error is None and time.monotonic() < deadline:
            sock.sendto(b"\xff\xd8\xff" + bytes(500), ("127.0.0.1", run.port))
            time.sleep(0.02)
            clock.advance(0.08)   # 0.1 s between datagrams on the source's clock
        assert run.src.video_error is not None
        # no wait: the JPEG datagrams are neither RTP nor MPEG-TS, never pinned, so the camera
        # takes the port at once (no relock)
        run.frames(30)
        c = run.src.counters()
    assert len(run.got) >= 20 and c["video_error"] is None and c["relocks"] == 0, c


def test_a_flight_whose_video_link_starts_holding_the_video_sends_nothing_stamped_fresh():
    """The service in flight (fake vehicle, camera PTS an hour off the vehicle clock,
    ``timestamps = "mapped"``), its video through a relay that starts holding every datagram
    500 ms once 30 estimates went out. Every frame is then 500 ms old, above ``max_age_ms``:
    after the forecasts of ``filter.max_coast_s`` the vehicle receives no estimate (the relay's
    delay absorbed into the clock offset made them resume, stamped fresh, about 10 s later)."""
    from gcs.demo import fly
    from link.fakevehicle.netem import LinkModel, UdpRelay

    svc_port = free_port()
    relay = UdpRelay(("127.0.0.1", svc_port), LinkModel(), name="video").start()
    step: dict = {}

    def monitor(svc) -> None:
        if "vnow" not in step and svc.sent >= 30 and svc.link.vehicle_time_us() is not None:
            relay.set_models(up=LinkModel(delay_ms=500.0))
            step["vnow"] = svc.link.vehicle_time_us()

    ov = {"video.source": f"udp://127.0.0.1:{svc_port}", "video.timestamps": "mapped", "video.latency_ms": 0.0,
          "audit.enabled": False}
    try:
        res = fly("sls", duration=24.0, overrides=ov, monitor=monitor, log=lambda *a: None,
                  vehicle_args=["--video", f"udp://127.0.0.1:{relay.port}", "--camera-pts-offset", "3600"])
    finally:
        relay.stop()
    assert "vnow" in step, "30 estimates never went out"
    usec = np.array(res["trace"]["usec"])
    coast_us = (SCHEMA["filter"]["max_coast_s"].default + 1.5) * 1e6  # and the frames on their way
    after = usec[usec > step["vnow"] + coast_us]
    v = res["service"]["video"]
    assert (usec <= step["vnow"]).sum() >= 20, len(usec)
    assert after.size == 0, (f"{after.size} estimates stamped {(after[0] - step['vnow']) / 1e6:.1f} s and more after "
                             f"the video was held 500 ms", v)
    assert v["late"] >= 100 and v["clock_map"]["latency_steps"] >= 1, v


def _wav(path) -> None:
    """One second of silence: a file FFmpeg opens, with no video stream in it."""
    import av

    with av.open(str(path), "w") as out:
        s = out.add_stream("pcm_s16le", rate=8000)
        fr = av.AudioFrame.from_ndarray(np.zeros((1, 8000), np.int16), format="s16", layout="mono")
        fr.sample_rate = 8000
        for pkt in [*s.encode(fr), *s.encode(None)]:
            out.mux(pkt)


def _h264_file(path, n: int = 12, title: str | None = None) -> None:
    """``n`` frames of ``scene`` in H.264; ``title``: a container tag written in latin-1."""
    import av
    from fractions import Fraction

    with av.open(str(path), "w", metadata_encoding="latin-1") as out:
        if title is not None:
            out.metadata["title"] = title
        s = out.add_stream("libx264", rate=30)
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        s.codec_context.options = {"preset": "ultrafast", "tune": "zerolatency"}
        for i in range(n):
            fr = av.VideoFrame.from_ndarray(scene(i), format="gray").reformat(format="yuv420p")
            fr.pts, fr.time_base = i, Fraction(1, 30)
            for pkt in s.encode(fr):
                out.mux(pkt)
        for pkt in s.encode(None):
            out.mux(pkt)


@pytest.mark.parametrize("case", ["urandom", "noise_tags", "no_video_stream", "text", "noise_mjpeg", "oversize"])
def test_a_file_that_is_not_usable_video_ends_with_the_fault_on_the_status(case, tmp_path, monkeypatch):
    """``file:`` sources of noise, audio only, text, or frames above max_image_pixels: the source
    ends within seconds with ``video_error`` naming the file and what is wrong, nothing handed
    out, and no thread dies with a traceback."""
    import threading

    died = []
    monkeypatch.setattr(threading, "excepthook", lambda a: died.append(a))
    path, kw = {"urandom": ("/dev/urandom", {}), "noise_tags": (tmp_path / "noise_tags.bin", {}), "no_video_stream": (tmp_path / "tone.wav", {}),
                "text": (tmp_path / "notes.mp4", {}), "noise_mjpeg": (tmp_path / "noise.mjpeg", {}), "oversize": (tmp_path / "clip.mkv", {"max_image_pixels": W * H - 1})
                }[case]
    if case == "no_video_stream":
        _wav(path)
    elif case == "text":
        path.write_text("not a video\n" * 1000)
    elif case == "oversize":
        _h264_file(path)
    elif case == "noise_mjpeg":  # FFmpeg takes it for an MJPEG stream by its name, and nothing decodes
        path.write_bytes(random.Random(1).randbytes(4 << 20))
    elif case == "noise_tags":  # noise FFmpeg probes as a container whose tags are not UTF-8 (PyAV raised
        path.write_bytes(random.Random(2700).randbytes(1 << 16))   # UnicodeDecodeError from av.open, on /dev/urandom too)
    got = []
    src = open_video(f"file:{path}", realtime=False, on_frame=got.append, max_age_ms=1e9, **kw)
    with src:
        assert wait_for(lambda: src.state == "ended", timeout=10.0), src.counters()
        c = src.counters()
    assert not died, [f"{a.exc_type.__name__}: {a.exc_value}" for a in died]
    assert not got and c["decoded"] == 0, c
    err = c["video_error"] or ""
    expect = {"urandom": "file /dev/urandom: ", "noise_tags": f"file {path}: ",
              "no_video_stream": f"file {path}: no video stream (format wav, streams: audio)",
              "text": f"file {path}: cannot open as video: ",
              "noise_mjpeg": f"file {path}: ",
              "oversize": f"file {path}: video of {W}x{H} pixels, above max_image_pixels = {W * H - 1}: not decoded"}[case]
    assert err.startswith(expect) and (case != "noise_mjpeg" or "of mjpeg in mjpeg and no frame decoded" in err), err
    assert c["unusable"] == 1, c


def test_a_clip_whose_tags_are_not_utf8_plays(tmp_path):
    """A container tag in latin-1 (a camera's title "Bühne 3"): every frame is handed out, the
    title is not a reason to refuse the file."""
    import av

    path = tmp_path / "buehne.mkv"
    _h264_file(path, n=12, title="B\u00fchne 3")
    with pytest.raises(UnicodeDecodeError), av.open(str(path)):   # what PyAV's default reading does with it
        pass
    got = []
    src = open_video(f"file:{path}", realtime=False, on_frame=got.append, max_age_ms=1e9)
    with src:
        assert wait_for(lambda: src.state == "ended", timeout=10.0), src.counters()
        c = src.counters()
    assert c["video_error"] is None and c["decoded"] == 12 and len(got) == 12, c


def test_the_service_puts_a_video_file_of_noise_on_its_status(tmp_path):
    """``video.source = "file:/dev/urandom"``: the status names it among its errors (not ``[]``)."""
    from pathlib import Path

    from gcs.config import load_config
    from gcs.service import Service

    root = Path(__file__).resolve().parents[1] / "configs"
    p = tmp_path / "site.toml"
    p.write_text(f'[mavlink]\nurl = "udpin:127.0.0.1:{free_port()}"\n[video]\nsource = "file:/dev/urandom"\n'
                 f'[camera]\ncalibration = "{root}/cameras/bebop2.yaml"\n[map]\nfile = "{root}/maps/lab3.toml"\n'
                 '[bus]\nenabled = false\n[audit]\nenabled = false\n')
    svc = Service(load_config(p))
    svc.start()
    try:
        assert wait_for(lambda: any(e.startswith("video:") for e in svc.status()["errors"]), timeout=10.0), \
            svc.status()["errors"]
        st = svc.status()
    finally:
        svc.stop(timeout=2.0)
    errors = [e for e in st["errors"] if e.startswith("video:")]
    assert errors == [f"video: {st['video']['video_error']}"] and "/dev/urandom" in errors[0], st["errors"]
    assert st["video_state"] == "ended"


# --------------------------------------------------------------------------------------
# 5. Zenoh images: the caller's session, and a bound on image size
# --------------------------------------------------------------------------------------
def _giant_jpeg_payload(claim_header: bool = True) -> bytes:
    """A real 16x16 JPEG whose frame header says 12000 x 12000 (a decoder would allocate 144 MB)."""
    data, _ = pack_image(scene(0)[:16, :16], 5, 1)
    hdr, body = bytearray(data[:24]), bytearray(data[24:])
    k = body.find(b"\xff\xc0")
    struct.pack_into(">HH", body, k + 5, 12000, 12000)
    if claim_header:
        struct.pack_into("<HH", hdr, 4, 12000, 12000)
    return bytes(hdr + body)


def test_oversized_images_are_refused_from_their_headers():
    big = _giant_jpeg_payload()
    assert jpeg_size(big[24:]) == (12000, 12000)
    with pytest.raises(ImageTooLarge, match="12000x12000"):
        unpack_image(big)
    with pytest.raises(ImageTooLarge, match="JPEG of 12000x12000"):  # our header says 16x16: the JPEG's is read too
        unpack_image(_giant_jpeg_payload(claim_header=False))
    img, t, seq = unpack_image(pack_image(scene(1), 9, 2)[0])
    assert img.shape == (H, W) and t == 9 and seq == 2


def _zenoh_pair():
    import json

    import zenoh

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    pub_cfg = {"mode": "peer", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
               "scouting": {"multicast": {"enabled": False}}}
    sub_cfg = {"mode": "peer", "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
               "scouting": {"multicast": {"enabled": False}}}
    pub = zenoh.open(zenoh.Config.from_json5(json.dumps(pub_cfg)))
    return pub, zenoh.Config.from_json5(json.dumps(sub_cfg))


@pytest.mark.parametrize("give", ["session", "config"])
def test_zenoh_source_uses_the_callers_session_and_refuses_giant_images(give):
    import zenoh

    pub, sub_cfg = _zenoh_pair()
    session = zenoh.open(sub_cfg) if give == "session" else None
    key = "tagnav/v1/uav1/video"
    got = []
    try:
        kw = dict(bus=session) if give == "session" else dict(bus_config=sub_cfg)
        with open_video(f"zenoh:{key}", on_frame=got.append, max_age_ms=1e9, **kw) as src:
            deadline = time.monotonic() + 10.0  # until the sessions have found each other
            i = 0
            while not (got and src.counters()["oversize"]) and time.monotonic() < deadline:
                pub.put(key, _giant_jpeg_payload())
                pub.put(key, pack_image(scene(0), 1_000_000 + i, i)[0])
                i += 1
                time.sleep(0.02)
            c = src.counters()
        assert got and got[0].image.shape == (H, W) and 1_000_000 <= got[0].capture_time_us < 1_000_000 + i
        assert c["oversize"] >= 1 and c["corrupt"] == 0
        if session is not None:  # the caller's session is the caller's to close
            session.put(key, b"still open")
    finally:
        if session is not None:
            session.close()
        pub.close()


def test_the_service_reports_h265_video_in_its_status_errors(tmp_path):
    """The service's status names unusable video (the camera set to H.265) among its errors."""
    from pathlib import Path

    from gcs.config import load_config
    from gcs.service import Service

    root = Path(__file__).resolve().parents[1] / "configs"
    video_port = free_port()
    p = tmp_path / "site.toml"
    p.write_text(f'[mavlink]\nurl = "udpin:127.0.0.1:{free_port()}"\n[video]\nsource = "udp://127.0.0.1:{video_port}"\n'
                 f'[camera]\ncalibration = "{root}/cameras/bebop2.yaml"\n[map]\nfile = "{root}/maps/lab3.toml"\n'
                 '[bus]\nenabled = false\n[audit]\nenabled = false\n')
    svc = Service(load_config(p))
    svc.start()
    sock = attacker()
    try:
        datagrams = _hevc_ts_datagrams(30)
        deadline = time.monotonic() + 10.0
        k = 0
        while time.monotonic() < deadline and not any(e.startswith("video:") for e in svc.status()["errors"]):
            sock.sendto(datagrams[k % len(datagrams)], ("127.0.0.1", video_port))
            k += 1
            time.sleep(0.02)
        st = svc.status()
    finally:
        svc.stop(timeout=2.0)
    errors = [e for e in st["errors"] if e.startswith("video:")]
    assert len(errors) == 1 and "H.265/HEVC" in errors[0], st["errors"]
    assert "H.265/HEVC" in st["video"]["video_error"] and st["video"]["unusable"] == 1

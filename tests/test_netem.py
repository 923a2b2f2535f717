"""Link emulator: real UDP sockets on loopback through the relay; delay, loss, bursts, bandwidth, order.

Bounds are one-sided where a loaded machine can only make things later (delays grow,
throughput does not exceed the configured rate), two-sided only for counts the relay
decides itself (loss draws).
"""
from __future__ import annotations

import random
import socket
import struct
import threading
import time

import numpy as np
import pytest

from link.fakevehicle.netem import PROFILES, EmulatedLink, LinkModel, UdpRelay, _Channel, profile
from tests.helpers import wait_for

HDR = struct.Struct("!Id")  # sequence number, send time (monotonic s)


def _sink():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.2)
    return s


class Collector:
    """Receives on a sink socket in its own thread, stamping each datagram on arrival."""

    def __init__(self, sock):
        self.sock, self.got = sock, []
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                data, _ = self.sock.recvfrom(65536)
            except socket.timeout:
                continue
            except OSError:
                return
            seq, t_sent = HDR.unpack_from(data)
            self.got.append((seq, t_sent, time.monotonic(), len(data)))

    def wait(self, n=None, quiet_s=0.8, limit_s=15.0):
        """Until ``n`` datagrams came, or nothing came for ``quiet_s``; then stop."""
        t_end = time.monotonic() + limit_s
        last_n, last_t = -1, time.monotonic()
        while time.monotonic() < t_end:
            k = len(self.got)
            if n is not None and k >= n:
                break
            if k != last_n:
                last_n, last_t = k, time.monotonic()
            elif time.monotonic() - last_t > quiet_s:
                break
            time.sleep(0.02)
        self._stop.set()
        self._th.join(1)
        return list(self.got)


def _blast(addr, n, size=64, period_s=0.0, catch_up=True):
    """n datagrams, period_s apart; catch_up=False: never faster than the period (a stall delays the rest)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    pad = b"x" * max(0, size - HDR.size)
    t0 = time.monotonic()
    for k in range(n):
        if period_s:
            dt = t0 + k * period_s - time.monotonic()
            if dt > 0:
                time.sleep(dt)
            elif not catch_up:
                t0 -= dt
        s.sendto(HDR.pack(k, time.monotonic()) + pad, addr)
    s.close()


def test_delay_and_jitter_per_datagram():
    sink = _sink()
    col = Collector(sink)
    with UdpRelay(sink.getsockname(), LinkModel(delay_ms=50.0, jitter_ms=6.0, jitter_tau_ms=0.0), seed=1) as relay:
        _blast(relay.address, 300, period_s=0.003)
        got = col.wait(300)
    sink.close()
    assert len(got) == 300
    d = np.array([(r - s) * 1e3 for _, s, r, _ in got])
    # never earlier than the model allows (-5 sigma); load only adds
    assert d.min() >= 50.0 - 5 * 6.0
    assert 47.0 <= np.median(d) <= 90.0
    assert np.std(d) >= 2.0                       # jitter present (FIFO smooths it a little)
    seqs = [g[0] for g in got]
    assert seqs == sorted(seqs)                   # no reorder asked: FIFO


def test_independent_loss_rate_and_counters():
    sink = _sink()
    col = Collector(sink)
    with UdpRelay(sink.getsockname(), LinkModel(loss=0.10), seed=2) as relay:
        _blast(relay.address, 2000, period_s=0.0005)
        got = col.wait()
        st = relay.stats()["up"]
    sink.close()
    assert st["received"] == 2000
    assert st["lost"] + st["forwarded"] == 2000
    assert len(got) == st["forwarded"]            # what the relay counts is what arrived
    assert 0.07 <= st["lost"] / 2000 <= 0.13      # +/- 4.5 binomial sigmas


def _runs(lost: np.ndarray) -> list[int]:
    runs, n = [], 0
    for x in lost:
        if x:
            n += 1
        elif n:
            runs.append(n)
            n = 0
    return runs + ([n] if n else [])


def test_gilbert_elliott_bursts_have_the_mean_loss_and_length():
    m = LinkModel(loss=0.10, burst_len=8.0, burst_loss=0.9)
    ch = _Channel(m, random.Random(3))
    lost = np.array([ch.schedule(100, k * 1e-3) is None for k in range(60000)])
    assert 0.08 <= lost.mean() <= 0.12
    assert np.mean(_runs(lost)) >= 4.0            # independent 10 % loss gives runs of ~1.1
    ind = _Channel(LinkModel(loss=0.10), random.Random(3))
    lost_i = np.array([ind.schedule(100, k * 1e-3) is None for k in range(60000)])
    assert np.mean(_runs(lost_i)) < 1.3


def test_token_bucket_limits_throughput_and_drops_when_the_queue_is_full():
    sink = _sink()
    col = Collector(sink)
    rate = 400_000  # bit/s = 50 kB/s
    m = LinkModel(rate_bps=rate, burst_bytes=1000, queue_ms=400.0)
    with UdpRelay(sink.getsockname(), m, seed=4) as relay:
        _blast(relay.address, 200, size=500)      # 100 kB at once: 2 s at the rate, queue holds 0.4 s
        got = col.wait()
        st = relay.stats()["up"]
    sink.close()
    assert st["dropped_queue"] > 0
    assert st["max_queue_ms"] <= 400.0
    n = len(got)
    assert n == st["forwarded"]
    # about 0.4 s worth of datagrams fit in the queue (+ the bucket's depth)
    assert 0.4 * 50_000 / 500 * 0.8 <= n <= (0.4 * 50_000 + 1000) / 500 + 2
    t = np.array([g[2] for g in got])
    if n > 5:
        # never faster than the rate, slower only under load: the slope of the bytes received
        # against their arrival, fitted over all of them (the span's two ends alone give a
        # receiver that read the first datagram a few ms late a rate above the link's)
        thr = np.polyfit(t - t[0], np.cumsum([g[3] for g in got]), 1)[0]
        assert thr <= 50_000 * 1.1, thr
    d = np.array([(r - s) * 1e3 for _, s, r, _ in got])
    assert d.max() >= 300.0                       # the queue made the last ones wait


def test_rate_limited_link_below_its_rate_adds_no_queue():
    sink = _sink()
    col = Collector(sink)
    m = LinkModel(rate_bps=57_600, burst_bytes=512, queue_ms=500.0)
    with UdpRelay(sink.getsockname(), m, seed=5) as relay:
        _blast(relay.address, 40, size=60, period_s=0.02, catch_up=False)    # 3 kB/s on a 7.2 kB/s link
        got = col.wait(40)
        st = relay.stats()["up"]
    sink.close()
    assert len(got) == 40 and st["dropped_queue"] == 0
    assert st["max_queue_ms"] <= 10.0


def test_reordering_only_when_asked():
    sink = _sink()
    col = Collector(sink)
    with UdpRelay(sink.getsockname(), LinkModel(delay_ms=5.0, reorder=0.2, reorder_gap_ms=30.0), seed=6) as relay:
        _blast(relay.address, 300, period_s=0.002)
        got = col.wait(300)
        st = relay.stats()["up"]
    sink.close()
    seqs = [g[0] for g in got]
    assert len(seqs) == 300
    inversions = sum(1 for a, b in zip(seqs, seqs[1:]) if b < a)
    assert inversions >= 0.5 * st["reordered"] > 0


def test_answers_go_back_to_the_sender_through_the_down_link():
    server = _sink()
    stop = threading.Event()

    def echo():
        while not stop.is_set():
            try:
                data, addr = server.recvfrom(2048)
            except socket.timeout:
                continue
            server.sendto(data, addr)

    th = threading.Thread(target=echo, daemon=True)
    th.start()
    client = _sink()
    client.settimeout(1.0)
    rtts = []
    with UdpRelay(server.getsockname(), LinkModel(delay_ms=20.0), LinkModel(delay_ms=40.0), seed=7) as relay:
        for k in range(20):
            client.sendto(HDR.pack(k, time.monotonic()), relay.address)
            try:
                data, addr = client.recvfrom(2048)
            except socket.timeout:
                continue
            assert addr == relay.address
            rtts.append((time.monotonic() - HDR.unpack_from(data)[1]) * 1e3)
        time.sleep(0.2)   # the relay counts a datagram after its sendto returns
        st = relay.stats()
    stop.set()
    th.join(1)
    server.close()
    client.close()
    assert len(rtts) >= 15
    assert min(rtts) >= 59.0                      # 20 up + 40 down
    assert st["up"]["forwarded"] >= len(rtts) and st["down"]["forwarded"] >= len(rtts)


def test_profiles_and_validation():
    assert set(PROFILES) == {"wifi", "radio", "lossy"}
    r = profile("radio")
    assert r.mavlink_up.rate_bps == 57_600 and r.mavlink_up.delay_ms == 150 and r.mavlink_up.loss == 0.03
    assert r.video_up.delay_ms == 20 and not r.video_up.rate_bps
    w = profile("wifi")
    assert (w.mavlink_up.delay_ms, w.mavlink_up.jitter_ms, w.mavlink_up.loss) == (30, 8, 0.01)
    with pytest.raises(ValueError, match="link profile 'lte'"):
        profile("lte")
    with pytest.raises(ValueError, match="LinkModel.loss"):
        LinkModel(loss=1.5)
    with pytest.raises(ValueError, match="LinkModel.delay_ms"):
        LinkModel(delay_ms=-1)
    with pytest.raises(ValueError, match="127.0.0.1 only"):
        UdpRelay(("0.0.0.0", 5600), LinkModel())


def test_emulated_link_relays_video_and_mavlink():
    mav, vid = _sink(), _sink()
    cm, cv = Collector(mav), Collector(vid)
    with EmulatedLink(profile("wifi"), mav.getsockname(), vid.getsockname(), seed=8) as link:
        _blast(link.mavlink_address, 200, period_s=0.002)
        _blast(link.video_address, 200, size=1316, period_s=0.002)
        got_m, got_v = cm.wait(), cv.wait()
        st = link.stats()
    mav.close()
    vid.close()
    assert st["mavlink"]["up"]["received"] == 200 and st["video"]["up"]["received"] == 200
    assert len(got_m) == st["mavlink"]["up"]["forwarded"] >= 180
    assert len(got_v) == st["video"]["up"]["forwarded"] >= 180
    d = np.array([(r - s) * 1e3 for _, s, r, _ in got_v])
    # correlated jitter (50 ms): over 0.4 s of datagrams the median wanders by ~4 ms
    assert d.min() >= 0.0 and np.median(d) >= 15.0


def test_jitter_is_the_same_for_dense_and_sparse_streams():
    """Correlated jitter: the FIFO does not make a busy direction slower than a quiet one."""
    m = LinkModel(delay_ms=30.0, jitter_ms=8.0)
    for period_s in (0.005, 0.25):
        ch = _Channel(m, random.Random(9))
        d = np.array([(ch.schedule(60, k * period_s) - k * period_s) * 1e3 for k in range(4000)])
        assert 28.0 <= d.mean() <= 33.5, (period_s, d.mean())
        assert 5.0 <= d.std() <= 10.0
    ind = _Channel(LinkModel(delay_ms=30.0, jitter_ms=8.0, jitter_tau_ms=0.0), random.Random(9))
    d = np.array([(ind.schedule(60, k * 0.005) - k * 0.005) * 1e3 for k in range(4000)])
    assert d.mean() > 32.0       # independent jitter behind a FIFO: a dense stream waits for the slower ones


def test_blackout_also_drops_what_is_on_the_way():
    """A link that goes down loses what was on the air: a datagram accepted before the blackout
    but due during it never arrives (a rebooting vehicle must not receive it as it boots)."""
    sink = _sink()
    col = Collector(sink)
    with UdpRelay(sink.getsockname(), LinkModel(delay_ms=1500.0), seed=1) as relay:
        _blast(relay.address, 3)
        assert wait_for(lambda: relay.stats()["queued"] == 3, 1.4)   # accepted, not yet due
        relay.set_blackout(True)
        time.sleep(1.6)                       # due while the link is down
        relay.set_blackout(False)
        _blast(relay.address, 1)              # the link is back: this one arrives
        got = col.wait(1, quiet_s=2.0, limit_s=5.0)
        st = relay.stats()["up"]
    sink.close()
    assert len(got) == 1 and st["blackout"] == 3 and st["forwarded"] == 1, st

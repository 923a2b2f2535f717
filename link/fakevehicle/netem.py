"""Link emulation for the fake vehicle: a UDP relay with delay, jitter, loss, bandwidth and reordering.

A :class:`UdpRelay` sits between the fake vehicle and the service on loopback, the way
Linux ``tc netem`` + ``tbf`` would sit on a real interface, but without root and per
port. The vehicle sends to the relay's ``listen`` port; the relay forwards to ``target``
from its own ephemeral socket, and whatever the target answers to that socket goes back
to the last vehicle address seen (the service's ``udpin`` replies to its sender, so
MAVLink flows both ways through one relay; on the video relay what comes back is an RTP
receiver's RTCP, its key-frame requests, to the camera's socket).

Each direction has its own :class:`LinkModel`:

- ``delay_ms`` + ``jitter_ms``: one-way delay, normal around the mean, clipped at 0
  (``tc netem delay 30ms 8ms distribution normal``). The jitter is correlated in time
  (a Gauss-Markov process with time constant ``jitter_tau_ms``, like the ``correlation``
  of netem but per second rather than per packet): datagrams close in time see about the
  same delay, so a dense stream (telemetry at 150 messages/s) and a sparse one (a few
  commands a second) have the same mean delay, as on a real link where the jitter comes
  from the medium, not from each datagram. ``jitter_tau_ms`` 0: independent per datagram;
- ``loss``: independent datagram loss, or Gilbert-Elliott bursts with ``burst_loss``
  (loss probability in the bad state) and ``burst_len`` (mean datagrams a burst lasts):
  the mean loss is then ``loss`` and bursts have the given length;
- ``rate_bps`` / ``burst_bytes`` / ``queue_ms``: a token bucket (``tc tbf``) in front of
  the delay: a datagram leaves when the bucket holds its size, so a link that is asked
  for more than its rate queues (delay grows) up to ``queue_ms``, then drops the tail,
  as a serial telemetry radio's buffer does;
- ``reorder``: probability that a datagram is held back by ``reorder_gap_ms`` so later
  ones overtake it. Otherwise datagrams keep their order (a real radio or WiFi link is a
  FIFO: jitter delays a datagram and everything queued behind it).

Everything binds 127.0.0.1 only. One thread per relay; :meth:`UdpRelay.stop` returns
within a second. Counters (``stats()``) say what each direction forwarded, lost and
queued, and the bytes per second it carried.
"""
from __future__ import annotations

import heapq
import math
import random
import select
import socket
import threading
import time
from dataclasses import dataclass, field, replace

LOOPBACK = "127.0.0.1"


@dataclass(frozen=True)
class LinkModel:
    """One direction of a link. Times in ms, rates in bit/s, probabilities in [0, 1]."""

    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    jitter_tau_ms: float = 50.0
    loss: float = 0.0
    burst_len: float = 0.0         # > 1: losses come in Gilbert-Elliott bursts of this mean length
    burst_loss: float = 1.0        # loss probability inside a burst
    rate_bps: float = 0.0          # 0: unlimited
    burst_bytes: int = 1500        # token bucket depth
    queue_ms: float = 1000.0       # a datagram that would wait longer for tokens is dropped
    reorder: float = 0.0
    reorder_gap_ms: float = 20.0

    def __post_init__(self):
        for name in ("delay_ms", "jitter_ms", "jitter_tau_ms", "rate_bps", "queue_ms", "reorder_gap_ms", "burst_len"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"LinkModel.{name}: expected a finite number >= 0, got {v!r}")
        for name in ("loss", "burst_loss", "reorder"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise ValueError(f"LinkModel.{name}: expected a probability in [0, 1], got {v!r}")
        if self.burst_len and self.burst_len < 1:
            raise ValueError(f"LinkModel.burst_len: expected 0 (independent loss) or >= 1, got {self.burst_len!r}")
        if self.burst_len and self.loss >= self.burst_loss:
            raise ValueError(f"LinkModel: mean loss {self.loss} must be below burst_loss {self.burst_loss}")
        if self.rate_bps and self.burst_bytes < 1:
            raise ValueError(f"LinkModel.burst_bytes: expected >= 1, got {self.burst_bytes!r}")

    @property
    def ideal(self) -> bool:
        return not (self.delay_ms or self.jitter_ms or self.loss or self.rate_bps or self.reorder)


@dataclass(frozen=True)
class LinkProfile:
    """A named pair of links (MAVLink telemetry and video), each with its up (vehicle -> GCS) and down model
    (``video_down`` None: the video link's way back, which carries RTCP, is ``video_up``'s model)."""

    name: str
    mavlink_up: LinkModel
    mavlink_down: LinkModel
    video_up: LinkModel
    description: str = ""
    # How a camera is set up for this link's video loss (when the scenario does not say): a lost
    # datagram voids every frame up to the next IDR, and an IDR of n datagrams arrives whole with
    # (1 - loss)^n, so lossy links want short key-frame intervals and a lower bitrate (small IDRs).
    camera_keyframe_s: float | None = None
    camera_bitrate_kbit_s: float | None = None
    video_down: LinkModel | None = None


_WIFI = LinkModel(delay_ms=30.0, jitter_ms=8.0, loss=0.01)
# SiK-style 57.6 kbit/s telemetry radio: 150 ms one way, 3 % loss, a small buffer (~0.5 s).
_RADIO = LinkModel(delay_ms=150.0, jitter_ms=10.0, loss=0.03, rate_bps=57_600, burst_bytes=512, queue_ms=500.0)
_VIDEO_WIFI_20 = LinkModel(delay_ms=20.0, jitter_ms=4.0, loss=0.005)
# 10 % mean loss in bursts of ~8 datagrams (Gilbert-Elliott), WiFi-like delay.
_LOSSY = LinkModel(delay_ms=30.0, jitter_ms=8.0, loss=0.10, burst_len=8.0, burst_loss=0.9)

PROFILES: dict[str, LinkProfile] = {
    "wifi": LinkProfile("wifi", _WIFI, _WIFI, _WIFI, "WiFi: 30 +/- 8 ms each way, 1 % loss, both links",
                        camera_keyframe_s=1 / 3, camera_bitrate_kbit_s=2000.0),
    "radio": LinkProfile("radio", _RADIO, _RADIO, _VIDEO_WIFI_20,
                         "telemetry radio 57.6 kbit/s, 150 ms, 3 % loss; video on its own 20 ms WiFi",
                         camera_keyframe_s=0.5, camera_bitrate_kbit_s=2000.0),
    "lossy": LinkProfile("lossy", _LOSSY, _LOSSY, _LOSSY, "30 +/- 8 ms, 10 % loss in bursts of ~8 datagrams",
                         camera_keyframe_s=1 / 3, camera_bitrate_kbit_s=2000.0),
}


def profile(name: str) -> LinkProfile:
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"link profile {name!r}: expected one of {', '.join(PROFILES)} (or 'none')") from None


@dataclass
class DirectionStats:
    received: int = 0
    forwarded: int = 0
    lost: int = 0                 # by the loss model
    dropped_queue: int = 0        # the token bucket's queue was full
    reordered: int = 0            # held back on purpose
    blackout: int = 0             # dropped while the link was down (set_blackout)
    bytes_in: int = 0
    bytes_out: int = 0
    max_queue_ms: float = 0.0
    first_s: float | None = None
    last_s: float | None = None

    def as_dict(self) -> dict:
        d = dict(self.__dict__)
        span = (self.last_s - self.first_s) if self.first_s is not None and self.last_s is not None else 0.0
        d["bytes_per_s_in"] = self.bytes_in / span if span > 0 else 0.0
        d.pop("first_s")
        d.pop("last_s")
        return d


class _Channel:
    """The loss / token bucket / delay pipeline of one direction (deterministic given its rng)."""

    def __init__(self, model: LinkModel, rng: random.Random):
        self.m = model
        self.rng = rng
        self.stats = DirectionStats()
        self._bad = False
        self._tokens = float(model.burst_bytes)
        self._bucket_t: float | None = None
        self._last_due = -math.inf
        self._jit = 0.0              # the jitter process, ms
        self._jit_t: float | None = None
        self.set_model(model)

    def set_model(self, model: LinkModel) -> None:
        self.m = model
        # Gilbert-Elliott: P(bad -> good) = 1 / burst_len; P(good -> bad) such that the stationary
        # loss is m.loss = pi_bad * burst_loss.
        if model.burst_len:
            pi_bad = model.loss / model.burst_loss
            self._p_exit = 1.0 / model.burst_len
            self._p_enter = self._p_exit * pi_bad / max(1e-12, 1.0 - pi_bad)

    def _lose(self) -> bool:
        m = self.m
        if m.burst_len:
            if self._bad:
                if self.rng.random() < self._p_exit:
                    self._bad = False
            elif self.rng.random() < self._p_enter:
                self._bad = True
            return self._bad and self.rng.random() < m.burst_loss
        return m.loss > 0 and self.rng.random() < m.loss

    def _jitter(self, now: float) -> float:
        """Gauss-Markov (Ornstein-Uhlenbeck) jitter sampled at ``now``: stationary sd ``jitter_ms``."""
        m = self.m
        if not m.jitter_tau_ms or self._jit_t is None:
            self._jit = self.rng.gauss(0.0, m.jitter_ms)
        else:
            a = math.exp(-max(0.0, now - self._jit_t) * 1e3 / m.jitter_tau_ms)
            self._jit = a * self._jit + m.jitter_ms * math.sqrt(max(0.0, 1.0 - a * a)) * self.rng.gauss(0.0, 1.0)
        self._jit_t = now
        return self._jit

    def schedule(self, size: int, now: float) -> float | None:
        """Departure time of a datagram of ``size`` bytes arriving at ``now`` (s), None when dropped."""
        m, st = self.m, self.stats
        st.received += 1
        st.bytes_in += size
        st.first_s = now if st.first_s is None else st.first_s
        st.last_s = now
        if self._lose():
            st.lost += 1
            return None
        t = now
        if m.rate_bps:
            rate = m.rate_bps / 8.0
            if self._bucket_t is not None:
                self._tokens = min(float(m.burst_bytes), self._tokens + rate * (now - self._bucket_t))
            self._bucket_t = now
            wait = max(0.0, (size - self._tokens) / rate)
            if wait * 1e3 > m.queue_ms:
                st.dropped_queue += 1
                return None
            self._tokens -= size     # may go negative: the debt is the queue in front of the next one
            st.max_queue_ms = max(st.max_queue_ms, wait * 1e3)
            t = now + wait
        d = m.delay_ms + (self._jitter(now) if m.jitter_ms else 0.0)
        due = t + max(0.0, d) * 1e-3
        if m.reorder and self.rng.random() < m.reorder:
            st.reordered += 1
            return due + m.reorder_gap_ms * 1e-3   # later datagrams keep their FIFO slot and overtake
        due = max(due, self._last_due)             # FIFO
        self._last_due = due
        return due


class UdpRelay:
    """Relay ``127.0.0.1:listen_port`` -> ``target`` through ``up``; answers back through ``down``.

    ``listen_port`` 0 picks a free port (read :attr:`port`). ``down`` None: answers pass
    without delay or loss. ``seed`` makes the loss and jitter draws repeatable.
    """

    def __init__(self, target: tuple[str, int], up: LinkModel, down: LinkModel | None = None,
                 listen_port: int = 0, seed: int | None = 0, name: str = "relay"):
        host, port = target
        if host != LOOPBACK:
            raise ValueError(f"UdpRelay {name}: target {host}:{port}: the link emulator relays on {LOOPBACK} only")
        self.name = name
        self.target = (host, int(port))
        rng = random.Random(seed)
        self.up = _Channel(up, random.Random(rng.getrandbits(64)))
        self.down = _Channel(down or LinkModel(), random.Random(rng.getrandbits(64)))
        self._front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for s in (self._front, self._back):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        try:
            self._front.bind((LOOPBACK, int(listen_port)))
        except OSError as e:
            self._front.close()
            self._back.close()
            raise OSError(f"UdpRelay {name}: cannot bind {LOOPBACK}:{listen_port}: {e}") from e
        self._back.bind((LOOPBACK, 0))
        self.port = self._front.getsockname()[1]
        self._peer: tuple[str, int] | None = None
        self._heap: list = []
        self._seq = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self.blackout = False

    def set_blackout(self, down: bool) -> None:
        """Link down (True): every datagram either way is dropped until it comes back (False),
        those already on their way too (what was on the air when a radio or the vehicle behind
        it went down never arrives).

        The relay keeps its sockets, so the far side sees the same source address afterwards,
        as with a radio modem or router that stays up while the link or the vehicle behind it
        is down."""
        self.blackout = bool(down)

    def set_models(self, up: LinkModel | None = None, down: LinkModel | None = None) -> None:
        """Change a direction's link from the next datagram on (what is on the way keeps its
        time): a link that turns bad mid-flight, e.g. a relay that starts holding every video
        datagram 500 ms after a good start. The order of datagrams is kept (a FIFO link)."""
        with self._lock:
            if up is not None:
                self.up.set_model(up)
            if down is not None:
                self.down.set_model(down)

    @property
    def address(self) -> tuple[str, int]:
        return (LOOPBACK, self.port)

    def start(self) -> "UdpRelay":
        self._thread = threading.Thread(target=self._run, name=f"netem-{self.name}", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 1.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self._front.close()
        self._back.close()

    def __enter__(self) -> "UdpRelay":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def stats(self) -> dict:
        with self._lock:
            return dict(up=self.up.stats.as_dict(), down=self.down.stats.as_dict(), queued=len(self._heap))

    def _run(self) -> None:
        socks = [self._front, self._back]
        while not self._stop.is_set():
            now = time.monotonic()
            timeout = 0.1
            if self._heap:
                timeout = min(timeout, max(0.0, self._heap[0][0] - now))
            try:
                ready, _, _ = select.select(socks, [], [], timeout)
            except (OSError, ValueError):
                return
            now = time.monotonic()
            for s in ready:
                # drain everything waiting: one select per datagram would add its own delay under load
                for _ in range(256):
                    try:
                        data, addr = s.recvfrom(65536)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:  # ICMP port unreachable from a previous send: not a datagram
                        break
                    self._accept(s is self._front, data, addr, now)
                    if not select.select([s], [], [], 0)[0]:
                        break
            self._flush(time.monotonic())

    def _accept(self, upward: bool, data: bytes, addr, now: float) -> None:
        with self._lock:
            if upward:
                self._peer = addr
                ch, sock, dest = self.up, self._back, self.target
            else:
                if self._peer is None:   # nobody to answer to yet
                    return
                ch, sock, dest = self.down, self._front, self._peer
            if self.blackout:
                ch.stats.blackout += 1
                return
            due = ch.schedule(len(data), now)
            if due is None:
                return
            self._seq += 1
            heapq.heappush(self._heap, (due, self._seq, sock, dest, data, ch))

    def _flush(self, now: float) -> None:
        while True:
            with self._lock:
                if not self._heap or self._heap[0][0] > now:
                    return
                _, _, sock, dest, data, ch = heapq.heappop(self._heap)
                if self.blackout:
                    ch.stats.blackout += 1
                    continue
            try:
                sock.sendto(data, dest)
            except OSError:  # receiver not up yet: a real link drops it too
                continue
            with self._lock:
                ch.stats.forwarded += 1
                ch.stats.bytes_out += len(data)


@dataclass
class EmulatedLink:
    """The relays of one profile: MAVLink and video (both ways: RTCP goes back to the camera),
    started and stopped together.

    ``mavlink_target`` / ``video_target``: the service's ports. The vehicle sends to
    :attr:`mavlink_address` / :attr:`video_address` instead.
    """

    profile: LinkProfile
    mavlink_target: tuple[str, int]
    video_target: tuple[str, int]
    seed: int = 0
    mavlink: UdpRelay | None = field(default=None, init=False)
    video: UdpRelay | None = field(default=None, init=False)

    def start(self) -> "EmulatedLink":
        p = self.profile
        self.mavlink = UdpRelay(self.mavlink_target, p.mavlink_up, p.mavlink_down, seed=self.seed,
                                name=f"{p.name}-mavlink").start()
        self.video = UdpRelay(self.video_target, p.video_up, p.video_down or p.video_up, seed=self.seed + 1,
                              name=f"{p.name}-video").start()
        return self

    @property
    def mavlink_address(self) -> tuple[str, int]:
        return self._started(self.mavlink).address

    @property
    def video_address(self) -> tuple[str, int]:
        return self._started(self.video).address

    @staticmethod
    def _started(relay: UdpRelay | None) -> UdpRelay:
        if relay is None:
            raise RuntimeError("EmulatedLink: not started (call start() first)")
        return relay

    def stats(self) -> dict:
        return dict(profile=self.profile.name, mavlink=self.mavlink.stats() if self.mavlink else None,
                    video=self.video.stats() if self.video else None)

    def stop(self) -> None:
        for r in (self.mavlink, self.video):
            if r is not None:
                r.stop()

    def __enter__(self) -> "EmulatedLink":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def with_overrides(model: LinkModel, **kw) -> LinkModel:
    """A copy of ``model`` with some fields changed (validated)."""
    return replace(model, **kw)

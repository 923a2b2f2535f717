"""Video sources for the service: H.264 over UDP (MPEG-TS or RTP), files, V4L2, Zenoh images.

``open_video(uri, ...)`` returns a ``VideoSource``; ``start()`` runs it in a thread and
``latest(timeout)`` hands out the newest decoded frame, never the same one twice. Frames carry
their capture time on the vehicle clock:

- ``timestamps="stream"``: the stream's own timestamps (MPEG-TS PES PTS, 33-bit wrap; RTP
  timestamp, 32-bit wrap; both 90 kHz), unwrapped and converted to microseconds, then through
  ``clock.stream_to_vehicle_us(us)`` when the clock model has it (identity otherwise: the fake
  vehicle writes vehicle time into the PTS);
- ``timestamps="arrival"``: arrival time of the frame's first datagram minus ``latency_ms``,
  through ``clock.to_vehicle_us`` (local monotonic seconds, or nanoseconds when its first
  parameter is named ``*_ns`` as in ``link.mavlink``; local monotonic µs without a clock).

UDP sources own their socket (recv with timeouts) and do the MPEG-TS demux / RTP depacketizing
here, so there is no blocking FFmpeg read that can hang; FFmpeg (PyAV) decodes the H.264 with
low-delay settings. Counters (``counters()``): received (datagrams or packets), decoded, dropped
(superseded before ``latest`` took them), late (older than ``max_age_ms``, never handed out),
corrupt (damaged access units or decode errors; decoding resumes at the next IDR), gaps
(data lost between units: resume at the next IDR, which may be this unit), skipped (frames
waiting for that IDR), reconnects (stalled -> streaming), open_errors, no_clock
(arrival-stamped frames withheld because the clock model has not converged).
"""
from __future__ import annotations

import inspect
import socket
import struct
import threading
import time
from dataclasses import dataclass
from fractions import Fraction
from typing import Any, Callable
from urllib.parse import parse_qs, urlparse

import numpy as np

PTS_HZ = 90_000
STATES = ("waiting", "streaming", "stalled", "ended")


@dataclass(frozen=True)
class VideoFrame:
    """One decoded frame. image: (H, W) uint8 gray; capture_time_us on the vehicle clock;
    seq: per-source frame counter; arrival_time: time.monotonic() when the decoded frame became
    available; source_pts: the unwrapped stream timestamp (90 kHz ticks for UDP, else the
    container's units) or None."""

    image: np.ndarray
    capture_time_us: int
    seq: int
    arrival_time: float
    source_pts: int | None


@dataclass
class AccessUnit:
    """One H.264 access unit (Annex-B bytes) from a demuxer/depacketizer."""

    data: bytes
    pts: int | None  # raw wire timestamp (90 kHz, wrapped)
    corrupt: bool
    first_arrival: float
    after_gap: bool = False  # intact, but data before it was lost: decodable only if an IDR


# --------------------------------------------------------------------------------------
# MPEG-TS demux (ISO/IEC 13818-1): PAT -> PMT -> the H.264 elementary stream (type 0x1B)
# --------------------------------------------------------------------------------------
class TSDemuxer:
    """Reassemble H.264 PES packets from 188-byte TS packets; flags continuity-counter gaps."""

    def __init__(self) -> None:
        self.pmt_pid: int | None = None
        self.video_pid: int | None = None
        self._cc: int | None = None
        self._pes: bytearray | None = None
        self._pes_len = 0  # expected total PES bytes, 0 = unknown (ends at next unit start)
        self._corrupt = False
        self._after_gap = False
        self._arrival = 0.0
        self.cc_errors = 0
        self.sync_errors = 0

    def pending_unbounded(self) -> bool:
        return self._pes is not None and self._pes_len == 0

    def feed(self, data: bytes, arrival: float) -> list[AccessUnit]:
        out: list[AccessUnit] = []
        if len(data) % 188:
            self.sync_errors += 1
        for k in range(0, len(data) - 187, 188):
            pkt = data[k:k + 188]
            if pkt[0] != 0x47:
                self.sync_errors += 1
                self._corrupt = self._pes is not None
                continue
            pid = ((pkt[1] & 0x1F) << 8) | pkt[2]
            pusi = bool(pkt[1] & 0x40)
            afc = (pkt[3] >> 4) & 0x3
            cc = pkt[3] & 0xF
            pos = 4
            discontinuity = False
            if afc & 0x2:
                alen = pkt[4]
                if alen > 0:
                    discontinuity = bool(pkt[5] & 0x80)
                pos = 5 + alen
            if not afc & 0x1 or pos >= 188:
                continue
            payload = pkt[pos:]
            if pid == 0 and pusi:
                self._parse_pat(payload)
            elif pid == self.pmt_pid and pusi:
                self._parse_pmt(payload)
            elif pid == self.video_pid:
                # a loss damages the unit it hit and breaks the reference chain of the next one
                gap = self._cc is not None and not discontinuity and cc != (self._cc + 1) & 0xF and cc != self._cc
                if gap:
                    self.cc_errors += 1
                    self._corrupt = True
                self._cc = cc
                if pusi:
                    au = self._finish()
                    if au:
                        out.append(au)
                    self._after_gap = gap
                    self._pes = bytearray(payload)
                    self._arrival = arrival
                    if len(payload) >= 6 and payload[:3] == b"\x00\x00\x01":
                        n = (payload[4] << 8) | payload[5]
                        self._pes_len = n + 6 if n else 0
                    else:
                        self._pes_len = 0
                        self._corrupt = True
                elif self._pes is not None:
                    self._pes += payload
                else:
                    continue  # joined mid-PES: wait for the next unit start
                if self._pes_len and len(self._pes) >= self._pes_len:
                    au = self._finish()
                    if au:
                        out.append(au)
        return out

    def flush(self) -> list[AccessUnit]:
        """Emit a pending PES of unknown length (the sender went quiet: the frame is complete)."""
        au = self._finish()
        return [au] if au else []

    def reset(self) -> None:
        self._pes, self._cc, self._corrupt, self._after_gap = None, None, False, False

    def _finish(self) -> AccessUnit | None:
        pes, self._pes = self._pes, None
        corrupt, self._corrupt = self._corrupt, False
        after_gap, self._after_gap = self._after_gap, False
        if pes is None:
            return None
        if self._pes_len and len(pes) < self._pes_len:
            corrupt = True
        if len(pes) < 9 or pes[:3] != b"\x00\x00\x01":
            return AccessUnit(b"", None, True, self._arrival)
        flags, hlen = pes[7], pes[8]
        pts = None
        if flags & 0x80 and hlen >= 5:
            p = pes[9:14]
            pts = (((p[0] >> 1) & 0x7) << 30) | (p[1] << 22) | ((p[2] >> 1) << 15) | (p[3] << 7) | (p[4] >> 1)
        end = self._pes_len if self._pes_len else len(pes)
        return AccessUnit(bytes(pes[9 + hlen:end]), pts, corrupt, self._arrival, after_gap)

    @staticmethod
    def _section(payload: bytes) -> bytes | None:
        ptr = payload[0]
        sec = payload[1 + ptr:]
        if len(sec) < 8:
            return None
        length = ((sec[1] & 0x0F) << 8) | sec[2]
        return sec[:3 + length] if len(sec) >= 3 + length else None

    def _parse_pat(self, payload: bytes) -> None:
        sec = self._section(payload)
        if sec is None or sec[0] != 0x00:
            return
        for k in range(8, len(sec) - 4, 4):
            program = (sec[k] << 8) | sec[k + 1]
            if program != 0:
                self.pmt_pid = ((sec[k + 2] & 0x1F) << 8) | sec[k + 3]
                return

    def _parse_pmt(self, payload: bytes) -> None:
        sec = self._section(payload)
        if sec is None or sec[0] != 0x02:
            return
        k = 12 + (((sec[10] & 0x0F) << 8) | sec[11])
        while k + 5 <= len(sec) - 4:
            stream_type = sec[k]
            pid = ((sec[k + 1] & 0x1F) << 8) | sec[k + 2]
            if stream_type == 0x1B:  # H.264
                if pid != self.video_pid:
                    self.video_pid = pid
                    self.reset()
                return
            k += 5 + (((sec[k + 3] & 0x0F) << 8) | sec[k + 4])


# --------------------------------------------------------------------------------------
# RTP H.264 depacketizer (RFC 3550 + RFC 6184: single NAL, STAP-A, FU-A)
# --------------------------------------------------------------------------------------
class RTPDepacketizer:
    """Reassemble access units from RTP packets; a sequence gap marks the unit corrupt."""

    def __init__(self, payload_type: int | None = None) -> None:
        self.payload_type = payload_type
        self._seq: int | None = None
        self._ssrc: int | None = None
        self._ts: int | None = None
        self._au = bytearray()
        self._corrupt = False
        self._in_fu = False
        self._after_gap = False
        self._arrival = 0.0
        self.seq_errors = 0
        self.bad_packets = 0

    def pending_unbounded(self) -> bool:
        return self._ts is not None and bool(self._au)

    def feed(self, pkt: bytes, arrival: float) -> list[AccessUnit]:
        out: list[AccessUnit] = []
        if len(pkt) < 12 or pkt[0] >> 6 != 2:
            self.bad_packets += 1
            return out
        pt = pkt[1] & 0x7F
        if self.payload_type is not None and pt != self.payload_type:
            self.bad_packets += 1
            return out
        marker = bool(pkt[1] & 0x80)
        seq, ts, ssrc = struct.unpack_from("!HII", pkt, 2)
        pos = 12 + 4 * (pkt[0] & 0x0F)
        if pkt[0] & 0x10:  # header extension
            if len(pkt) < pos + 4:
                self.bad_packets += 1
                return out
            pos += 4 + 4 * struct.unpack_from("!H", pkt, pos + 2)[0]
        end = len(pkt) - (pkt[-1] if pkt[0] & 0x20 else 0)
        if pos >= end:
            self.bad_packets += 1
            return out
        if ssrc != self._ssrc:  # a new sender: start over
            out += self.flush()
            self._ssrc, self._seq = ssrc, None
        gap = self._seq is not None and seq != (self._seq + 1) & 0xFFFF
        if gap:
            self.seq_errors += 1
            if self._ts is not None:
                self._corrupt = True  # the pending unit lost its tail or a middle part
        self._seq = seq
        if self._ts is not None and ts != self._ts:
            out += self.flush()  # marker of the previous unit was lost
            self._corrupt = False  # ...and the loss may lie before this unit: after_gap below
        if self._ts is None:
            self._ts, self._arrival = ts, arrival
            self._after_gap = gap
        payload = pkt[pos:end]
        nal_type = payload[0] & 0x1F
        if 1 <= nal_type <= 23:
            self._au += b"\x00\x00\x00\x01" + payload
        elif nal_type == 24:  # STAP-A
            k = 1
            while k + 2 <= len(payload):
                n = struct.unpack_from("!H", payload, k)[0]
                self._au += b"\x00\x00\x00\x01" + payload[k + 2:k + 2 + n]
                k += 2 + n
        elif nal_type == 28 and len(payload) >= 2:  # FU-A
            fu = payload[1]
            if fu & 0x80:
                self._au += b"\x00\x00\x00\x01" + bytes(((payload[0] & 0xE0) | (fu & 0x1F),))
                self._in_fu = True
            elif not self._in_fu:
                self._corrupt = True  # the start fragment was lost
                return out
            self._au += payload[2:]
            if fu & 0x40:
                self._in_fu = False
        else:
            self.bad_packets += 1
        if marker:
            out += self.flush()
        return out

    def flush(self) -> list[AccessUnit]:
        if self._ts is None:
            return []
        au = AccessUnit(bytes(self._au), self._ts, self._corrupt or self._in_fu, self._arrival, self._after_gap)
        self._au, self._ts, self._corrupt, self._in_fu, self._after_gap = bytearray(), None, False, False, False
        return [au] if au.data else []


def has_idr(annexb: bytes) -> bool:
    """True if the access unit holds an IDR slice (NAL type 5): decoding can (re)start there."""
    i = annexb.find(b"\x00\x00\x01")
    while 0 <= i < len(annexb) - 3:
        t = annexb[i + 3] & 0x1F
        if t == 5:
            return True
        if t == 1:
            return False
        i = annexb.find(b"\x00\x00\x01", i + 3)
    return False


class Unwrapper:
    """Unwrap a counter that wraps at 2**bits (33 for TS PTS, 32 for RTP) around its last value."""

    def __init__(self, bits: int) -> None:
        self.modulus = 1 << bits
        self.last: int | None = None

    def __call__(self, raw: int) -> int:
        if self.last is None:
            self.last = raw
        else:
            half = self.modulus // 2
            self.last += (raw - self.last + half) % self.modulus - half
        return self.last


# --------------------------------------------------------------------------------------
# The source
# --------------------------------------------------------------------------------------
class VideoSource:
    """A video stream decoded in a background thread; see the module docstring.

    uri: ``udp://HOST:PORT`` (MPEG-TS), ``rtp://HOST:PORT[?pt=96][&sdp=FILE]``,
    ``file:PATH`` or a plain path (``realtime`` paces it at its native rate),
    ``v4l2:/dev/videoN`` (``options`` passed to FFmpeg's v4l2 demuxer), ``zenoh:KEY``
    (frames published with ``pack_image``; needs ``bus`` or ``bus_config``).
    """

    def __init__(
        self,
        uri: str,
        timestamps: str = "stream",
        latency_ms: float = 0.0,
        clock: Any = None,
        on_frame: Callable[[VideoFrame], None] | None = None,
        *,
        max_age_ms: float = 250.0,
        stall_timeout: float = 0.5,
        realtime: bool = True,
        options: dict[str, str] | None = None,
        bus: Any = None,
        bus_config: Any = None,
        vehicle_id: str = "fleet",
        rcvbuf: int = 8 << 20,
    ):
        if timestamps not in ("stream", "arrival"):
            raise ValueError(f"VideoSource timestamps={timestamps!r}: expected 'stream' or 'arrival'")
        self.uri = uri
        self.kind, self.target, self.query = _parse_uri(uri)
        self.timestamps = timestamps
        self.latency_ms = float(latency_ms)
        self.clock = clock
        self._to_vehicle = _vehicle_clock(clock)
        self.on_frame = on_frame
        self.max_age_ms = float(max_age_ms)
        self.stall_timeout = float(stall_timeout)
        self.realtime = realtime
        self.options = dict(options or {})
        self._bus, self._bus_config, self._vehicle_id = bus, bus_config, vehicle_id
        self._own_bus = False
        self.rcvbuf = rcvbuf
        self.state = "waiting"
        self.last_error: str | None = None
        self._counts = dict(received=0, decoded=0, dropped=0, late=0, corrupt=0, skipped=0, reconnects=0,
                            open_errors=0, callback_errors=0, no_clock=0, gaps=0)
        self._cond = threading.Condition()
        self._slot: VideoFrame | None = None
        self._taken_seq = -1
        self._seq = 0
        self._last_frame_time: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self._sub = None
        self.local_address: tuple[str, int] | None = None
        if self.kind in ("udp", "rtp"):
            # bind now, so that a sender started right after open_video() is not lost
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
            host, port = self.target
            try:
                self._sock.bind((host, port))
            except OSError as exc:
                self._sock.close()
                raise ValueError(f"video source {uri!r}: cannot bind UDP {host}:{port}: {exc}") from exc
            self.local_address = self._sock.getsockname()

    # -- public ---------------------------------------------------------------------------
    def start(self) -> "VideoSource":
        if self._thread is not None:
            return self
        self._stop.clear()
        if self.kind == "zenoh":
            self._start_zenoh()
        target = {"udp": self._run_udp, "rtp": self._run_udp, "file": self._run_av, "v4l2": self._run_av,
                  "zenoh": self._run_watchdog}[self.kind]
        self._thread = threading.Thread(target=target, name=f"video:{self.uri}", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception:
                pass
            self._sub = None
        if self._own_bus and self._bus is not None:
            self._bus.close()
            self._bus = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        with self._cond:
            self._cond.notify_all()

    close = stop

    def __enter__(self) -> "VideoSource":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def latest(self, timeout: float = 1.0) -> VideoFrame | None:
        """The newest frame not handed out before, waiting up to ``timeout`` s; None if none."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._slot is None or self._slot.seq == self._taken_seq:
                left = deadline - time.monotonic()
                if left <= 0 or self._stop.is_set():
                    return None
                self._cond.wait(left)
            self._taken_seq = self._slot.seq
            return self._slot

    def counters(self) -> dict:
        with self._cond:
            c = dict(self._counts)
        c["state"] = self.state
        return c

    # -- frame delivery -------------------------------------------------------------------
    def _count(self, key: str, n: int = 1) -> None:
        with self._cond:
            self._counts[key] += n

    def _capture_us(self, stream_us: int | None, first_arrival: float) -> int | None:
        if self.timestamps == "stream" and stream_us is not None:
            f = getattr(self.clock, "stream_to_vehicle_us", None)
            return int(f(stream_us)) if f else int(stream_us)
        t = first_arrival - self.latency_ms / 1000.0
        if self._to_vehicle is None:
            return int(round(t * 1e6))
        return self._to_vehicle(t)

    def _deliver(self, image: np.ndarray, stream_us: int | None, source_pts: int | None, first_arrival: float) -> None:
        now = time.monotonic()
        capture = self._capture_us(stream_us, first_arrival)
        self._note_frame(now)
        if capture is None:  # arrival stamps need the clock model, which has not converged yet
            self._count("no_clock")
            return
        vnow = self._to_vehicle(now) if self._to_vehicle is not None else None
        if vnow is not None:
            age_ms = (vnow - capture) / 1000.0
        else:  # only the local part of the delay is measurable without a clock model
            age_ms = (now - first_arrival) * 1000.0 + self.latency_ms
        if age_ms > self.max_age_ms:
            self._count("late")
            return
        with self._cond:
            frame = VideoFrame(image, capture, self._seq, now, source_pts)
            self._seq += 1
            if self._slot is not None and self._slot.seq != self._taken_seq:
                self._counts["dropped"] += 1
            self._slot = frame
            self._cond.notify_all()
        if self.on_frame is not None:
            try:
                self.on_frame(frame)
            except Exception as exc:  # a consumer bug must not kill the video thread
                self.last_error = f"on_frame: {exc!r}"
                self._count("callback_errors")

    def _note_frame(self, now: float) -> None:
        if self.state == "stalled":
            self._count("reconnects")
        self.state = "streaming"
        self._last_frame_time = now

    def _check_stall(self) -> None:
        if self.state == "streaming" and self._last_frame_time is not None and \
                time.monotonic() - self._last_frame_time > self.stall_timeout:
            self.state = "stalled"

    # -- UDP (MPEG-TS / RTP) --------------------------------------------------------------
    def _run_udp(self) -> None:
        import av

        sock = self._sock
        if self.kind == "udp":
            demux: TSDemuxer | RTPDepacketizer = TSDemuxer()
            unwrap = Unwrapper(33)
        else:
            demux = RTPDepacketizer(_rtp_payload_type(self.query, self.uri))
            unwrap = Unwrapper(32)
        decoder = _make_decoder(av)
        need_idr = True
        while not self._stop.is_set():
            # a frame of unknown length ends when the sender goes quiet: wait only briefly then
            sock.settimeout(0.004 if demux.pending_unbounded() else 0.05)
            try:
                data = sock.recv(65536)
            except socket.timeout:
                units = demux.flush() if demux.pending_unbounded() else []
                self._check_stall()
                if not units:
                    continue
            except OSError:
                if self._stop.is_set():
                    return
                raise
            else:
                self._count("received")
                units = demux.feed(data, time.monotonic())
            for au in units:
                if au.corrupt:
                    self._count("corrupt")
                    need_idr = True
                    continue
                if au.after_gap:
                    self._count("gaps")
                    need_idr = True
                if need_idr:
                    if not has_idr(au.data):
                        self._count("skipped")
                        continue
                    need_idr = False
                pts = unwrap(au.pts) if au.pts is not None else None
                try:
                    packet = av.Packet(au.data)
                    packet.pts = pts
                    frames = decoder.decode(packet)
                except av.FFmpegError as exc:
                    self.last_error = f"decode: {exc}"
                    self._count("corrupt")
                    need_idr = True
                    continue
                for frame in frames:
                    self._count("decoded")
                    fpts = frame.pts if frame.pts is not None else pts
                    stream_us = None if fpts is None else (fpts * 100 + 4) // 9  # round to nearest µs
                    self._deliver(frame.to_ndarray(format="gray"), stream_us, fpts, au.first_arrival)

    # -- files and V4L2 through FFmpeg's demuxers -----------------------------------------
    def _run_av(self) -> None:
        import av

        while not self._stop.is_set():
            try:
                if self.kind == "v4l2":
                    container = av.open(self.target, format="v4l2", options=self.options, timeout=2.0)
                else:
                    container = av.open(self.target, options=self.options, timeout=2.0)
            except (av.FFmpegError, OSError) as exc:
                self.last_error = f"open {self.target}: {exc}"
                self._count("open_errors")
                if self.kind == "file":
                    self.state = "ended"
                    return
                self._stop.wait(1.0)  # a camera may be plugged in later
                continue
            try:
                ended = self._demux_av(av, container)
            finally:
                container.close()
            if ended and self.kind == "file":
                self.state = "ended"
                return
            if not self._stop.is_set():
                self.state = "stalled"
                self._stop.wait(0.5)

    def _demux_av(self, av, container) -> bool:
        stream = container.streams.video[0]
        stream.thread_type = "SLICE"  # frame threads would hold frames back
        tb = stream.time_base or Fraction(1, 1_000_000)
        t0_media = t0_wall = None
        try:
            for packet in container.demux(stream):
                if self._stop.is_set():
                    return False
                arrival = time.monotonic()
                self._count("received")
                try:
                    frames = packet.decode()
                except av.FFmpegError as exc:
                    self.last_error = f"decode: {exc}"
                    self._count("corrupt")
                    continue
                for frame in frames:
                    self._count("decoded")
                    stream_us = None if frame.pts is None else int(round(frame.pts * tb * 1_000_000))
                    if self.kind == "file" and self.realtime and stream_us is not None:
                        if t0_media is None:
                            t0_media, t0_wall = stream_us, time.monotonic()
                        delay = t0_wall + (stream_us - t0_media) / 1e6 - time.monotonic()
                        if delay > 0 and self._stop.wait(delay):
                            return False
                        arrival = time.monotonic()
                    if self.kind == "v4l2" and self.timestamps == "stream":
                        stream_us = None  # V4L2 stamps are the host's clock: treat as arrival
                    self._deliver(frame.to_ndarray(format="gray"), stream_us, frame.pts, arrival)
        except av.FFmpegError as exc:
            self.last_error = f"read {self.target}: {exc}"
            return False
        return True

    # -- Zenoh images ---------------------------------------------------------------------
    def _start_zenoh(self) -> None:
        if self._bus is None:
            from link.bus import Bus, BusConfig

            self._bus = Bus(self._bus_config or BusConfig(), self._vehicle_id)
            self._own_bus = True
        self._sub = self._bus.subscribe(self.target, self._on_zenoh)

    def _on_zenoh(self, key: str, payload) -> None:
        arrival = time.monotonic()
        self._count("received")
        try:
            if not isinstance(payload, (bytes, bytearray)):
                raise ValueError("not an image payload")
            image, capture_us, _seq = unpack_image(bytes(payload))
        except ValueError as exc:
            self.last_error = f"{key}: {exc}"
            self._count("corrupt")
            return
        self._count("decoded")
        self._deliver(image, capture_us, None, arrival)

    def _run_watchdog(self) -> None:
        while not self._stop.wait(0.05):
            self._check_stall()


def _vehicle_clock(clock: Any) -> Callable[[float], int | None] | None:
    """``clock.to_vehicle_us`` as a function of local monotonic seconds.

    The clock model may take seconds (``to_vehicle_us(local_monotonic_s)``) or, like
    ``link.mavlink.MavlinkLink``, nanoseconds (first parameter named ``*_ns``); time.monotonic()
    and time.monotonic_ns() read the same clock. It returns None until it has converged.
    """
    f = getattr(clock, "to_vehicle_us", None)
    if f is None:
        return None
    try:
        first = next(iter(inspect.signature(f).parameters))
    except (StopIteration, TypeError, ValueError):
        first = ""
    if first.endswith("_ns"):
        return lambda t: (lambda v: None if v is None else int(v))(f(int(round(t * 1e9))))
    return lambda t: (lambda v: None if v is None else int(v))(f(t))


def _make_decoder(av):
    ctx = av.CodecContext.create("h264", "r")
    ctx.thread_type = "SLICE"  # frame threading delays output by thread_count - 1 frames
    ctx.thread_count = 1
    ctx.options = {"flags": "low_delay"}
    return ctx


def _parse_uri(uri: str) -> tuple[str, Any, dict]:
    if uri.startswith(("udp://", "rtp://")):
        u = urlparse(uri)
        try:
            port = u.port
        except ValueError:
            port = None
        if not u.hostname or port is None:
            raise ValueError(f"video uri {uri!r}: expected {u.scheme}://HOST:PORT")
        return u.scheme, (u.hostname, port), parse_qs(u.query)
    if uri.startswith("v4l2:"):
        return "v4l2", uri[5:] or "/dev/video0", {}
    if uri.startswith("zenoh:"):
        key = uri[6:]
        if not key or any(chunk.startswith("@") for chunk in key.split("/")):
            raise ValueError(f"video uri {uri!r}: expected zenoh:KEY (no chunk starting with '@')")
        return "zenoh", key, {}
    if uri.startswith("file:"):
        return "file", uri[5:], {}
    if "://" in uri:
        raise ValueError(f"video uri {uri!r}: unknown scheme (udp://, rtp://, file:, v4l2:, zenoh:)")
    return "file", uri, {}


def _rtp_payload_type(query: dict, uri: str) -> int | None:
    if "pt" in query:
        return int(query["pt"][0])
    if "sdp" in query:
        path = query["sdp"][0]
        try:
            text = open(path, encoding="utf-8").read()
        except OSError as exc:
            raise ValueError(f"video uri {uri!r}: cannot read sdp file {path!r}: {exc}") from exc
        return parse_sdp_payload_type(text, path)
    return None


def parse_sdp_payload_type(text: str, where: str = "sdp") -> int:
    """The payload type of the first ``a=rtpmap:<pt> H264/90000`` line of an SDP."""
    for line in text.splitlines():
        line = line.strip()
        if line.startswith("a=rtpmap:") and "H264/" in line.upper():
            return int(line[9:].split()[0])
    raise ValueError(f"{where}: no 'a=rtpmap:<pt> H264/90000' line (only H.264 RTP is supported)")


# --------------------------------------------------------------------------------------
# Images on the bus: 24-byte header + body (docs/bus.md, topic "video")
# --------------------------------------------------------------------------------------
IMAGE_MAGIC = b"TNI1"
_IMAGE_HEADER = struct.Struct("<4sHHBBxxQI")  # magic, width, height, format, channels, capture_us, seq
FORMAT_RAW, FORMAT_JPEG = 0, 1


def pack_image(image: np.ndarray, capture_time_us: int, seq: int, jpeg_quality: int | None = 90) -> tuple[bytes, str]:
    """Frame -> (payload, encoding) for the ``video`` topic; JPEG unless jpeg_quality is None."""
    image = np.ascontiguousarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise ValueError(f"pack_image: shape {image.shape} dtype {image.dtype}, expected uint8 (H, W) or (H, W, 3)")
    h, w = image.shape[:2]
    ch = 1 if image.ndim == 2 else 3
    if jpeg_quality is None:
        body, fmt, encoding = image.tobytes(), FORMAT_RAW, "application/octet-stream"
    else:
        import cv2

        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if not ok:
            raise ValueError("pack_image: JPEG encoding failed")
        body, fmt, encoding = buf.tobytes(), FORMAT_JPEG, "image/jpeg"
    return _IMAGE_HEADER.pack(IMAGE_MAGIC, w, h, fmt, ch, int(capture_time_us), int(seq) & 0xFFFFFFFF) + body, encoding


def unpack_image(payload: bytes) -> tuple[np.ndarray, int, int]:
    """``pack_image`` payload -> (gray image (H, W) uint8, capture_time_us, seq)."""
    if len(payload) < _IMAGE_HEADER.size:
        raise ValueError(f"image payload of {len(payload)} bytes: shorter than its {_IMAGE_HEADER.size}-byte header")
    magic, w, h, fmt, ch, capture_us, seq = _IMAGE_HEADER.unpack_from(payload)
    if magic != IMAGE_MAGIC:
        raise ValueError(f"image payload: magic {magic!r}, expected {IMAGE_MAGIC!r}")
    body = payload[_IMAGE_HEADER.size:]
    if fmt == FORMAT_RAW:
        if len(body) != w * h * ch:
            raise ValueError(f"image payload: raw body of {len(body)} bytes, expected {w}x{h}x{ch}")
        image = np.frombuffer(body, np.uint8).reshape((h, w, ch) if ch == 3 else (h, w))
    elif fmt == FORMAT_JPEG:
        import cv2

        image = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_UNCHANGED)
        if image is None or image.shape[:2] != (h, w):
            raise ValueError(f"image payload: JPEG body does not decode to {w}x{h}")
    else:
        raise ValueError(f"image payload: unknown format {fmt} (0 raw, 1 JPEG)")
    if image.ndim == 3:
        import cv2

        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return image, capture_us, seq


def open_video(uri: str, **kwargs) -> VideoSource:
    """A ``VideoSource`` for ``uri`` (not started); keyword arguments as ``VideoSource``."""
    return VideoSource(uri, **kwargs)

"""What every kind of video source shares: its settings and counters, the stamping of a
decoded frame on the vehicle clock and its hand-over (``SourceBase``); the receivers of each
kind (``udp_receiver``, ``container``, ``zenoh_images``) build on it, ``source.VideoSource``
puts them together."""
from __future__ import annotations

import logging
import socket
import threading
from collections import deque
from typing import Any, Callable

import numpy as np

from estimator.timebase import SYSTEM_CLOCK, MonotonicClock, VehicleClock, s_to_us, us_to_ticks
from link.video.clock import PtsClockMap, vehicle_clock
from link.video.frames import VideoFrame
from link.video.image import MAX_IMAGE_PIXELS
from link.video.uri import (TIMESTAMPS, UDP_FORMATS, _rtp_payload_type, check_timestamps, default_timestamps, parse_uri,
                            rtcp_feedback)

log = logging.getLogger("tagnav.video")

UNUSABLE_AFTER_S = 1.5  # data but no frame for this long: say why (a GOP of up to 1.5 s is normal)
RTSP_RETRY_S = 1.0
REFUSED_WINDOW_S = 10.0  # the status's share of access units the decoder gate refused, over this long
REFUSED_NOTE_SHARE = 0.1  # ... said in words (``loss_note``) from this share on,
REFUSED_NOTE_UNITS = 30   # ... over at least this many access units


class RefusedShare:
    """What datagram loss costs a stream: of the H.264 access units of the last ``window_s``,
    the share the decoder gate refused (damaged by a lost datagram, or decodable only from a
    damaged reference: every frame up to the next key frame), and the key-frame interval the
    stream shows (access units from one IDR to the next, the median of the last 8 intervals: a
    key frame lost whole doubles one of them). Over a lossy link these refused
    frames are most of TagNav's error: the service forecasts on the twists in between
    (docs/service.md, "TagNav's own error over a lossy link")."""

    def __init__(self, window_s: float = REFUSED_WINDOW_S) -> None:
        self.window_s = float(window_s)
        self._units: deque[tuple[float, bool]] = deque()   # (arrival s, refused)
        self._refused = 0
        self._since_idr: int | None = None
        self._intervals: deque[int] = deque(maxlen=8)

    @property
    def key_frame_interval(self) -> int | None:
        return sorted(self._intervals)[(len(self._intervals) - 1) // 2] if self._intervals else None

    def note(self, t: float, refused: bool, idr: bool) -> None:
        """One access unit that arrived at ``t`` (monotonic s): refused or fed to the decoder; an IDR?"""
        if idr:
            if self._since_idr is not None:
                self._intervals.append(self._since_idr)
            self._since_idr = 0
        if self._since_idr is not None:
            self._since_idr += 1
        self._units.append((t, bool(refused)))
        self._refused += bool(refused)
        self._forget(t)

    def _forget(self, now: float) -> None:
        while self._units and self._units[0][0] < now - self.window_s:
            self._refused -= self._units.popleft()[1]

    def summary(self, now: float | None = None) -> dict[str, Any]:
        """The window's counts (those older than ``window_s`` before ``now`` forgotten: a stream
        that stopped shows nothing after a while) and the note."""
        if now is not None:
            self._forget(now)
        n = len(self._units)
        share = self._refused / n if n else 0.0
        out: dict[str, Any] = dict(window_s=self.window_s, units=n, refused=self._refused, share=round(share, 3),
                                   key_frame_interval=self.key_frame_interval)
        if n >= REFUSED_NOTE_UNITS and share >= REFUSED_NOTE_SHARE:
            every = (f", one every {self.key_frame_interval} frames here" if self.key_frame_interval else "")
            out["note"] = (f"{share:.0%} of the last {n} frames refused after lost datagrams (a damaged frame and "
                           f"every frame after it until the next key frame{every}): the service forecasts in "
                           f"between, so its error grows; a shorter key-frame interval, FEC or a cleaner link "
                           f"keeps more of them (docs/video-pipelines.md)")
        return out


class SourceBase:
    """A video source's settings, counters, frame slot and stamping; see ``VideoSource``."""

    def __init__(
        self,
        uri: str,
        timestamps: str | None = None,
        latency_ms: float = 0.0,
        clock: VehicleClock | None = None,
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
        relock_s: float = 1.0,
        max_jump_s: float = 2.0,
        future_ms: float = 50.0,
        max_image_pixels: int = MAX_IMAGE_PIXELS,
        on_access_unit: Callable[[bytes, int | None, int | None, list, int], None] | None = None,
        rtsp_timeout: float = 2.0,
        local_clock: MonotonicClock = SYSTEM_CLOCK,
    ):
        if timestamps is not None and timestamps not in TIMESTAMPS:
            raise ValueError(f"VideoSource timestamps={timestamps!r}: expected one of {', '.join(TIMESTAMPS)}")
        self.uri = uri
        self.kind, self.target, self.query = parse_uri(uri)
        timestamps = default_timestamps(uri) if timestamps is None else timestamps
        check_timestamps(uri, timestamps)
        self.timestamps = timestamps
        self.latency_ms = float(latency_ms)
        self.clock = clock
        self._to_vehicle = vehicle_clock(clock)
        # arrivals, and the rules on them (pinning and relock, stall, unusable video), read this
        # clock; the vehicle clock maps its times (``estimator.timebase.MonotonicClock``)
        self.local_clock = local_clock
        self.on_frame = on_frame
        # udp:// and rtp:// only: every H.264 access unit fed to the decoder, as
        # (annex_b_bytes, wire_pts, capture_time_us, seqs of the frames it yielded, decoder epoch),
        # so that a recording can re-decode exactly the frames the service saw (gcs/mcap_record.py)
        self.on_access_unit = on_access_unit
        self.max_age_ms = float(max_age_ms)
        self.stall_timeout = float(stall_timeout)
        self.realtime = realtime
        self.options = dict(options or {})
        self._bus, self._bus_config, self._vehicle_id = bus, bus_config, vehicle_id
        self._own_bus = False
        self.rcvbuf = rcvbuf
        self.relock_s = float(relock_s)
        self.max_jump_s = float(max_jump_s)
        self.future_ms = float(future_ms)
        self.max_image_pixels = int(max_image_pixels)
        self.payload_type = _rtp_payload_type(self.query, uri) if self.kind == "rtp" else None
        # udp:// and rtp:// carrying RTP: where key-frame requests go (``?rtcp=``, link.video.uri.rtcp_feedback)
        self.rtcp_feedback = rtcp_feedback(self.query, uri) if self.kind in ("udp", "rtp") else "off"
        # what the UDP datagrams carry: "mpegts", "rtp", or None until the first ones tell
        self.transport: str | None = {"rtp": "rtp", "rtsp": "rtp"}.get(self.kind)
        if self.kind == "udp" and "format" in self.query:
            self.transport = UDP_FORMATS[self.query["format"][0].lower()]
        self.rtsp_timeout = float(rtsp_timeout)
        self._sprop = b""  # SPS/PPS an RTSP camera gave in its SDP, put before IDRs that lack them
        self._epoch = 0  # decoder epoch handed to on_access_unit: +1 at each relock and RTSP session
        self.state = "waiting"
        self.last_error: str | None = None
        self.video_error: str | None = None  # why the data received does not decode, while it does not
        self._counts = dict(received=0, decoded=0, dropped=0, late=0, corrupt=0, skipped=0, reconnects=0,
                            open_errors=0, callback_errors=0, no_clock=0, gaps=0, foreign_packets=0, relocks=0,
                            pts_refused=0, pts_reanchors=0, frames_future=0, oversize=0, unusable=0,
                            thread_errors=0, recovery_points=0, recovering=0, pli_sent=0,
                            pli_errors=0)
        self._cond = threading.Condition()
        self._slot: VideoFrame | None = None
        self._taken_seq = -1
        self._seq = 0
        self._last_frame_time: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self._sub = None
        self._mapper = PtsClockMap(self.latency_ms * 1000.0)
        self._refused_share = RefusedShare()   # udp://, rtp://, rtsp://: what the decoder gate refused
        self._clock_epoch: Any = None  # the clock model's clock_epoch the mapping was made on
        self._future_logged = False
        self.local_address: tuple[str, int] | None = None
        if self.kind in ("udp", "rtp"):
            # bind now, so that a sender started right after open_video() is not lost
            # no SO_REUSEADDR: with it Linux lets a second process bind the port and take a share of the datagrams
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
            host, port = self.target
            try:
                self._sock.bind((host, port))
            except OSError as exc:
                self._sock.close()
                raise ValueError(f"video source {uri!r}: cannot bind UDP {host}:{port}: {exc}") from exc
            self.local_address = self._sock.getsockname()


    # -- frame delivery -------------------------------------------------------------------
    @property
    def local_port(self) -> int:
        """The UDP port a ``udp://`` or ``rtp://`` source is bound to (``:0`` picks a free one)."""
        if self.local_address is None:
            raise ValueError(f"video source {self.uri!r}: not a UDP source, no local port")
        return int(self.local_address[1])

    def _count(self, key: str, n: int = 1) -> None:
        with self._cond:
            self._counts[key] += n

    def _note_unit(self, refused: bool, idr: bool) -> None:
        """An access unit the decoder gate refused (lost datagrams, a broken reference) or fed."""
        with self._cond:
            self._refused_share.note(self.local_clock.monotonic(), refused, idr)

    def _vehicle_us(self, t: float) -> int | None:
        """Local monotonic seconds on the vehicle clock (local µs without a clock model)."""
        return s_to_us(t) if self._to_vehicle is None else self._to_vehicle(t)

    def _near_ticks(self, first_arrival: float) -> int | None:
        """The vehicle's clock at a frame's arrival in 90 kHz ticks, to unwrap its stream stamp
        near (PtsTracker ``near``): None without a clock model, or for stamps that a clock
        converts itself (``stream_to_vehicle_us``), whose epoch is not the vehicle's."""
        if self._to_vehicle is None or getattr(self.clock, "stream_to_vehicle_us", None) is not None:
            return None
        if self.timestamps not in ("stream", "mapped"):
            return None
        v = self._to_vehicle(first_arrival)
        return None if v is None else us_to_ticks(v)

    def _capture_us(self, stream_us: int | None, first_arrival: float) -> int | None:
        if stream_us is not None and self.timestamps == "stream":
            f = getattr(self.clock, "stream_to_vehicle_us", None)
            return int(f(stream_us)) if f else int(stream_us)
        if stream_us is not None and self.timestamps == "mapped":
            arrival_us = self._vehicle_us(first_arrival)
            if arrival_us is None:
                return None
            m = self._mapper
            epoch = getattr(self.clock, "clock_epoch", None)  # link.mavlink: +1 at each vehicle clock reset
            if epoch != self._clock_epoch:
                if self._clock_epoch is not None:
                    log.warning("video %s: the vehicle clock was reset (clock epoch %s): the camera's clock map "
                                "starts again (clock_map.resets)", self.uri, epoch)
                    m.reset()
                self._clock_epoch = epoch
            steps = m.latency_steps
            m.add(stream_us, arrival_us)
            if m.latency_steps != steps:
                self.last_error = (f"clock map: the least lag rose {m.lag_excess_us / 1e6:+.3f} s above the "
                                   f"camera's clock offset, faster than clocks drift ({m.max_drift * 1e6:g} ppm): "
                                   f"latency added on the link, not absorbed; frames keep the old offset and "
                                   f"are as old as they are (clock_map.latency_steps)")
                log.warning("video %s: %s", self.uri, self.last_error)
            return m.capture_us(stream_us, arrival_us)
        return self._vehicle_us(first_arrival - self.latency_ms / 1000.0)

    def _deliver(self, image: np.ndarray, stream_us: int | None, source_pts: int | None, first_arrival: float) -> str:
        """Stamp and hand out a decoded frame; returns "used", "late", "future" or "no_clock"."""
        now = self.local_clock.monotonic()
        capture = self._capture_us(stream_us, first_arrival)
        self._note_frame(now)
        if capture is None:  # arrival stamps need the clock model, which has not converged yet
            self._count("no_clock")
            return "no_clock"
        # without a clock model, stream stamps are on an unknown epoch (a file's media time)
        vnow = self._vehicle_us(now) if (self._to_vehicle is not None or self.timestamps != "stream") else None
        if vnow is not None and capture > vnow + self.future_ms * 1000.0:
            # a capture time ahead of the vehicle is a lie: used, it would make every real frame after it look old
            self._count("frames_future")
            if not self._future_logged:
                log.warning("video %s: frame stamped %.3f s in the future of the vehicle clock: not used, counted "
                            "(frames_future)", self.uri, (capture - vnow) / 1e6)
                self._future_logged = True
            return "future"
        self._future_logged = False
        if vnow is not None:
            age_ms = (vnow - capture) / 1000.0
        else:  # only the local part of the delay is measurable without a clock model
            age_ms = (now - first_arrival) * 1000.0 + self.latency_ms
        if age_ms > self.max_age_ms:
            self._count("late")
            return "late"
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
        return "used"

    def _note_frame(self, now: float) -> None:
        if self.state == "stalled":
            self._count("reconnects")
        self.state = "streaming"
        self._last_frame_time = now

    def _check_stall(self) -> None:
        if self.state == "streaming" and self._last_frame_time is not None and \
                self.local_clock.monotonic() - self._last_frame_time > self.stall_timeout:
            self.state = "stalled"

    def _set_video_error(self, msg: str | None) -> None:
        """The status carries the newest description; the log and ``unusable`` count each kind of trouble once."""
        old, self.video_error = self.video_error, msg
        if msg is None:
            if old is not None:
                log.info("video %s: decoding again", self.uri)
            return
        self.last_error = msg
        if old is None or old.split(":")[0] != msg.split(":")[0]:
            self._count("unusable")
            log.error("video %s: unusable video: %s", self.uri, msg)


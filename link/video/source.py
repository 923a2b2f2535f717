"""The video source: a UDP socket (MPEG-TS or RTP), an RTSP session, a file, a V4L2 device or
Zenoh images, decoded in a background thread; see ``link.video`` for what it guarantees."""
from __future__ import annotations

import functools
import logging
import socket
import threading
import time
from fractions import Fraction
from typing import Any, Callable
from urllib.parse import parse_qs, urlparse

import numpy as np

from estimator.timebase import media_to_us, s_to_us, ticks_to_us, us_to_ticks
from link.video.clock import REANCHOR, REFUSED, PtsClockMap, PtsTracker, vehicle_clock
from link.video.diagnose import Diagnosis
from link.video.frames import VideoFrame
from link.video.gray import to_gray
from link.video.image import MAX_IMAGE_PIXELS, ImageTooLarge, unpack_image
from link.video.pin import StreamPin
from link.video.frames import AccessUnit
from link.video.rtp import RTPDepacketizer, has_idr, parse_sdp_payload_type, rtp_header
from link.video.rtsp import RTSPClient, RTSPError, split_rtsp_uri
from link.video.ts import TSDemuxer, looks_like_ts

log = logging.getLogger("tagnav.video")

TIMESTAMPS = ("stream", "arrival", "mapped")
UNUSABLE_AFTER_S = 1.5  # data but no frame for this long: say why (a GOP of up to 1.5 s is normal)
UDP_FORMATS = {"ts": "mpegts", "mpegts": "mpegts", "rtp": "rtp"}  # udp://...?format=
RTSP_RETRY_S = 1.0
# An MPEG-TS video PES of unknown length (PES_packet_length 0: frames above 64 KiB, and every
# frame of muxers that omit it) ends where the next one starts. Only a sender silent this long
# ends it otherwise (the last frame of a stream): a sender preempted in the middle of a frame
# (a loaded camera or companion computer pauses for tens of milliseconds) must not cut it.
TS_UNBOUNDED_QUIET_S = 0.25
FILE_JUMP_S = 10.0  # a file's media time that jumps by more than this is played on, not waited for


class VideoSource:
    """A video stream decoded in a background thread; see ``link.video``.

    uri: ``udp://HOST:PORT`` (MPEG-TS or RTP, told apart by the first datagrams;
    ``?format=ts`` or ``?format=rtp`` fixes it), ``rtp://HOST:PORT[?pt=96][&sdp=FILE]``,
    ``rtsp://[USER:PASS@]HOST[:PORT]/PATH[?transport=udp|tcp]`` (TagNav is the RTSP client,
    ``link.video.rtsp``; ``rtsp_timeout`` bounds each request), ``file:PATH`` or a plain path
    (``realtime`` paces it at its native rate),
    ``v4l2:/dev/videoN`` (``options`` passed to FFmpeg's v4l2 demuxer), ``zenoh:KEY``
    (frames published with ``pack_image``; ``bus``: a ``link.bus.Bus`` or a ``zenoh.Session``
    to subscribe with, else ``bus_config``: a ``link.bus.BusConfig`` or a ``zenoh.Config`` for
    a session of its own).
    """

    def __init__(
        self,
        uri: str,
        timestamps: str | None = None,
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
        relock_s: float = 1.0,
        max_jump_s: float = 2.0,
        future_ms: float = 50.0,
        max_image_pixels: int = MAX_IMAGE_PIXELS,
        on_access_unit: Callable[[bytes, int | None, int | None, list, int], None] | None = None,
        rtsp_timeout: float = 2.0,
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
                            thread_errors=0)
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

    # -- public ---------------------------------------------------------------------------
    def start(self) -> "VideoSource":
        if self._thread is not None:
            return self
        self._stop.clear()
        if self.kind == "zenoh":
            self._start_zenoh()
        target = {"udp": self._run_udp, "rtp": self._run_udp, "rtsp": self._run_rtsp, "file": self._run_av,
                  "v4l2": self._run_av, "zenoh": self._run_watchdog}[self.kind]
        self._thread = threading.Thread(target=self._guarded, args=(target,), name=f"video:{self.uri}", daemon=True)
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
        c["video_error"] = self.video_error
        if self.kind in ("udp", "rtp"):  # what the datagrams turned out to carry
            c["transport"] = self.transport or "detecting"
        elif self.kind == "rtsp":
            c["transport"] = "rtsp/" + split_rtsp_uri(self.uri)[1]
        if self.timestamps == "mapped":  # vehicle time - camera time now, and the camera's drift
            m = self._mapper
            off = None if m.last_pts_us is None else m.offset_us(m.last_pts_us)
            c["clock_map"] = dict(offset_s=None if off is None else round(off / 1e6, 6),
                                  drift_ppm=None if m.drift_ppm is None else round(m.drift_ppm, 1), resets=m.resets,
                                  lag_excess_ms=round(m.lag_excess_us / 1e3, 1), latency_steps=m.latency_steps,
                                  latency_step_now=m.stepped)
        return c

    def _guarded(self, target: Callable[[], None]) -> None:
        """The video thread. A fault no handler foresaw (in this module or in FFmpeg's bindings)
        is put on the status (``video_error``, counted in ``thread_errors``, logged with its
        traceback once a kind) instead of ending the thread with a traceback and an empty
        status; a file then ends, a live source starts again after RTSP_RETRY_S."""
        logged: set[str] = set()
        while not self._stop.is_set():
            try:
                target()
                return
            except Exception as exc:  # noqa: BLE001 - the point: whatever it is, say it
                if self._stop.is_set():
                    return
                self._count("thread_errors")
                kind = type(exc).__name__
                log.error("video %s: the video thread failed: %s: %s", self.uri, kind, exc,
                          exc_info=kind not in logged)
                logged.add(kind)
                self._set_video_error(f"video thread: {kind}: {exc}"[:300])
                if self.kind == "file":
                    self.state = "ended"
                    return
                if self.state == "streaming":
                    self.state = "stalled"
                self._stop.wait(RTSP_RETRY_S)

    # -- frame delivery -------------------------------------------------------------------
    def _count(self, key: str, n: int = 1) -> None:
        with self._cond:
            self._counts[key] += n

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
        now = time.monotonic()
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
                time.monotonic() - self._last_frame_time > self.stall_timeout:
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

    # -- UDP (MPEG-TS / RTP) --------------------------------------------------------------
    def _new_stream(self):
        """Demuxer and timestamp tracker for a newly pinned stream."""
        if self.transport == "mpegts":
            return TSDemuxer(), PtsTracker(33, max_forward_s=self.max_jump_s)
        return RTPDepacketizer(self.payload_type), PtsTracker(32, max_forward_s=self.max_jump_s)

    def _run_udp(self, rtsp: RTSPClient | None = None) -> None:
        """Demux, depacketize and decode what the UDP socket (or the RTSP session) receives."""
        import av

        sock = self._sock
        # udp:// without ?format=: both pins listen until one confirms a stream (an RTP one only of a
        # dynamic payload type, where H.264 is), which decides the transport
        pins = {t: StreamPin("udp" if t == "mpegts" else "rtp", self.payload_type, relock_s=self.relock_s)
                for t in ((self.transport,) if self.transport else ("mpegts", "rtp"))}
        pin = pins[self.transport] if self.transport else None
        diag = Diagnosis("udp" if self.transport != "rtp" else "rtp", self.payload_type, auto=self.transport is None)
        demux, tracker = self._new_stream() if self.transport else (_Undecided(), None)
        detected = self.transport is None
        decoder, epoch = _make_decoder(av), self._epoch  # a new RTSP session starts a new decoder epoch
        need_idr = True
        bad_since: float | None = None  # first datagram since the last decoded frame
        decode_errors, skipped, fed = 0, 0, 0
        foreign_logged = refused_logged = False
        last_rx = time.monotonic()  # the newest datagram's arrival
        while not self._stop.is_set():
            # an MPEG-TS frame of unknown length ends at the next frame's start, or after the sender was
            # quiet for TS_UNBOUNDED_QUIET_S (a shorter pause is a preempted sender, and the frame cut
            # there would decode concealed). An RTP frame ends at its marker bit (or the next timestamp):
            # a pause within it is no end either, and without its last packet it would be incomplete
            unbounded = self.transport == "mpegts" and demux.pending_unbounded()
            wait = 0.05
            now = time.monotonic()
            try:
                if rtsp is not None:
                    data, addr = rtsp.recv(wait)
                else:
                    sock.settimeout(wait)
                    data, addr = sock.recvfrom(65536)
            except socket.timeout:
                quiet = unbounded and time.monotonic() - last_rx >= TS_UNBOUNDED_QUIET_S
                units = demux.flush() if quiet else []
                self._check_stall()
            except OSError:
                if self._stop.is_set():
                    return
                raise
            else:
                now = last_rx = time.monotonic()
                diag.datagram(data, now)
                if bad_since is None:
                    bad_since = now
                if rtsp is not None and addr[0] != rtsp.server_ip:
                    datagrams, relocked = [], False  # not the camera we play from
                    if pin.pinned is not None:
                        pin.foreign += 1
                elif pin is None:
                    datagrams, relocked = self._detect(pins, data, addr, now)
                    if datagrams:
                        pin = pins[self.transport]
                        diag.kind = "udp" if self.transport == "mpegts" else "rtp"
                        demux, tracker = self._new_stream()
                        log.info("video %s: %s from %s", self.uri, "MPEG-TS" if self.transport == "mpegts" else
                                 "RTP", pin.describe())
                else:
                    datagrams, relocked = pin.admit(data, addr, now)
                if relocked:
                    log.warning("video %s: the pinned stream fell silent: re-locked onto %s (relocks)", self.uri,
                                pin.describe())
                    demux, tracker = self._new_stream()
                    self._mapper.reset()
                    decoder, need_idr = _make_decoder(av), True
                    epoch = self._epoch = epoch + 1
                    foreign_logged = False
                    self._count("relocks")
                if not datagrams and not foreign_logged and pin is not None and pin.pinned is not None:
                    log.warning("video %s: datagrams from %s:%d that are not the pinned stream (%s): dropped, "
                                "counted (foreign_packets)", self.uri, addr[0], addr[1], pin.describe())
                    foreign_logged = True
                with self._cond:   # one lock a datagram
                    self._counts["received"] += 1
                    self._counts["foreign_packets"] = pin.foreign if pin is not None else 0
                units = [u for d, t in datagrams for u in demux.feed(d, t)]
            # a sender that stops mid-frame is a stall, not unusable video: only data that keeps coming counts
            if bad_since is not None and now - bad_since >= UNUSABLE_AFTER_S and diag.datagrams >= 8 and \
                    now - diag.last_arrival < 0.5:
                msg = diag.describe(demux, decode_errors, self.last_error, skipped, fed)
                if detected and self.transport and not msg.startswith(("RTP", "MPEG-TS")):  # what udp:// found
                    msg = ("RTP (told from the datagrams; use an rtp:// source to take only RTP): "
                           if self.transport == "rtp" else
                           "MPEG-TS (told from the datagrams; use ?format=ts to take only MPEG-TS): ") + msg
                if pin is not None and pin.foreign and pin.pinned is not None:
                    msg += f"; {pin.foreign} datagrams so far from streams other than the pinned {pin.describe()}"
                self._set_video_error(msg)
                bad_since, decode_errors, skipped, fed = None, 0, 0, 0
                diag.reset()
            for au in units:
                if self._sprop and not au.corrupt and has_idr(au.data) and not _has_sps(au.data):
                    au = AccessUnit(self._sprop + au.data, au.pts, au.corrupt, au.first_arrival, au.after_gap)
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
                        skipped += 1
                        continue
                    need_idr = False
                try:
                    # the raw wire stamp: it is unwrapped only for a frame that decodes (PtsTracker)
                    packet = av.Packet(au.data)
                    packet.pts = au.pts
                    fed += 1
                    seq0 = self._seq
                    frames = decoder.decode(packet)
                except av.FFmpegError as exc:
                    self.last_error = f"decode: {exc}"
                    self._count("corrupt")
                    decode_errors += 1
                    need_idr = True
                    self._access_unit(au, seq0, epoch)
                    continue
                for frame in frames:
                    bad_since, decode_errors, skipped, fed = None, 0, 0, 0
                    diag.reset()
                    if frame.width * frame.height > self.max_image_pixels:  # its SPS said so: not used
                        self._count("oversize")
                        self._set_video_error(f"H.264 frames of {frame.width}x{frame.height} pixels, above "
                                              f"max_image_pixels = {self.max_image_pixels}: not used (oversize)")
                        continue
                    self._count("decoded")
                    if self.video_error is not None:
                        self._set_video_error(None)
                    raw = frame.pts if frame.pts is not None else au.pts
                    if raw is None:
                        self._deliver(to_gray(frame), None, None, au.first_arrival)
                        continue
                    pts, verdict = tracker.propose(int(raw), au.first_arrival,
                                                   functools.partial(self._near_ticks, au.first_arrival))
                    if verdict == REFUSED:
                        self._count("pts_refused")
                        if not refused_logged:
                            log.warning("video %s: timestamp step of %+.3f s in the pinned stream: frames refused "
                                        "until %d in a row agree (pts_refused)", self.uri, tracker.last_jump_s,
                                        tracker.confirm_frames)
                            refused_logged = True
                        continue
                    refused_logged = False
                    if verdict == REANCHOR:
                        self._mapper.reset()
                    stream_us = ticks_to_us(pts)
                    outcome = self._deliver(to_gray(frame), stream_us, pts, au.first_arrival)
                    if outcome != "future":
                        if verdict == REANCHOR:
                            self._count("pts_reanchors")
                            log.warning("video %s: timestamps re-anchored after a step of %+.3f s that persisted "
                                        "for %d frames (pts_reanchors)", self.uri, tracker.last_jump_s,
                                        tracker.confirm_frames)
                        tracker.commit()
                self._access_unit(au, seq0, epoch)

    def _detect(self, pins: dict, data: bytes, addr, now: float) -> tuple[list, bool]:
        """udp:// without ?format=: offer a datagram to the MPEG-TS and RTP pins; the first that
        pins a stream sets ``self.transport`` and gets its datagrams."""
        h = rtp_header(data)
        for transport, p in pins.items():
            if transport == "rtp" and (h is None or not 96 <= h[0] <= 127 or looks_like_ts(data)):
                continue
            datagrams, _ = p.admit(data, addr, now)
            if datagrams:
                self.transport = transport
                return datagrams, False
        return [], False

    def _run_rtsp(self) -> None:
        """Play the RTSP session; a lost one is opened again every ``RTSP_RETRY_S``."""
        sessions = 0
        while not self._stop.is_set():
            client = RTSPClient(self.uri, timeout=self.rtsp_timeout, rcvbuf=self.rcvbuf)
            try:
                client.open()
            except (RTSPError, ValueError, UnicodeError) as exc:  # whatever a camera answers, say what
                self._count("open_errors")
                self._set_video_error(str(exc) if isinstance(exc, RTSPError) else f"RTSP {self.uri}: {exc}")
                if self.state == "streaming":
                    self.state = "stalled"
                self._stop.wait(RTSP_RETRY_S)
                continue
            self.payload_type, self._sprop = client.payload_type, client.sprop
            if sessions:
                self._mapper.reset()  # a new session: a new random timestamp base
                self._epoch += 1
            sessions += 1
            log.info("video %s: playing over %s (payload type %d)", self.uri, client.transport.upper(),
                     client.payload_type)
            try:
                self._run_udp(client)
            except (RTSPError, ValueError, UnicodeError) as exc:
                self._count("open_errors")
                self._set_video_error(str(exc) if isinstance(exc, RTSPError) else f"RTSP {self.uri}: {exc}")
                if self.state == "streaming":
                    self.state = "stalled"
            finally:
                client.close()
            self._stop.wait(0.2)

    def _access_unit(self, au, seq0: int, epoch: int) -> None:
        """``on_access_unit`` for an AU the decoder was fed; its frames are seq0 .. the newest
        (only this thread hands out seqs)."""
        if self.on_access_unit is None:
            return
        seqs = list(range(seq0, self._seq))
        capture = self._slot.capture_time_us if seqs and self._slot is not None else None
        try:
            self.on_access_unit(bytes(au.data), au.pts, capture, seqs, epoch)
        except Exception as exc:  # a consumer bug must not kill the video thread
            self.last_error = f"on_access_unit: {exc!r}"
            self._count("callback_errors")

    def _run_av(self) -> None:
        import av

        what = f"{self.kind} {self.target}"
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
                    self._set_video_error(f"{what}: cannot open as video: {exc}")
                    self.state = "ended"
                    return
                self._stop.wait(1.0)  # a camera may be plugged in later
                continue
            try:
                ended = self._demux_av(av, container, what)
            finally:
                container.close()
            if ended and self.kind == "file":
                self.state = "ended"
                return
            if not self._stop.is_set():
                self.state = "stalled"
                self._stop.wait(0.5)

    def _demux_av(self, av, container, what: str) -> bool:
        """Decode a file's or a V4L2 device's video; True at the end of a file (or a fault that
        ends it: ``video_error`` says which)."""
        if not container.streams.video:
            found = ", ".join(sorted({s.type for s in container.streams})) or "none"
            self._set_video_error(f"{what}: no video stream (format {container.format.name}, streams: {found})")
            return True
        stream = container.streams.video[0]
        stream.thread_type = "SLICE"  # frame threads would hold frames back
        cc = stream.codec_context
        if (cc.width or 0) * (cc.height or 0) > self.max_image_pixels:  # from the header, before decoding
            self._count("oversize")
            self._set_video_error(f"{what}: video of {cc.width}x{cc.height} pixels, above max_image_pixels = "
                                  f"{self.max_image_pixels}: not decoded (oversize)")
            return True
        tb = stream.time_base or Fraction(1, 1_000_000)
        t0_media = t0_wall = None
        # data that never decodes (a file of noise that FFmpeg took for video): a file ends,
        # a device is described, within UNUSABLE_AFTER_S of reading
        bad_since: float | None = None
        packets = corrupt = 0
        decoded_any = False
        try:
            for packet in container.demux(stream):
                if self._stop.is_set():
                    return False
                arrival = time.monotonic()
                self._count("received")
                packets += 1
                bad_since = arrival if bad_since is None else bad_since
                try:
                    frames = packet.decode()
                except av.FFmpegError as exc:
                    self.last_error = f"decode: {exc}"
                    self._count("corrupt")
                    corrupt += 1
                    frames = []
                for frame in frames:
                    bad_since, packets, corrupt, decoded_any = None, 0, 0, True
                    if frame.width * frame.height > self.max_image_pixels:
                        self._count("oversize")
                        self._set_video_error(f"{what}: frames of {frame.width}x{frame.height} pixels, above "
                                              f"max_image_pixels = {self.max_image_pixels}: not used (oversize)")
                        continue
                    self._count("decoded")
                    if self.video_error is not None:
                        self._set_video_error(None)
                    stream_us = None if frame.pts is None else media_to_us(frame.pts, tb)
                    if self.kind == "file" and self.realtime and stream_us is not None:
                        if t0_media is None:
                            t0_media, t0_wall = stream_us, time.monotonic()
                        delay = t0_wall + (stream_us - t0_media) / 1e6 - time.monotonic()
                        if not -FILE_JUMP_S < delay < FILE_JUMP_S:  # the media time jumped: play on from here
                            t0_media, t0_wall, delay = stream_us, time.monotonic(), 0.0
                        if delay > 0 and self._stop.wait(delay):
                            return False
                        arrival = time.monotonic()
                    if self.kind == "v4l2" and self.timestamps == "stream":
                        stream_us = None  # V4L2 stamps are the host's clock: treat as arrival
                    self._deliver(to_gray(frame), stream_us, frame.pts, arrival)
                if bad_since is not None and time.monotonic() - bad_since >= UNUSABLE_AFTER_S:
                    self._undecodable(what, packets, corrupt, stream, container)
                    if self.kind == "file":
                        return True
                    bad_since, packets, corrupt = None, 0, 0
        except av.FFmpegError as exc:
            self.last_error = f"read {self.target}: {exc}"
            self._set_video_error(f"{what}: cannot read: {exc}")
            return self.kind == "file"
        if not decoded_any:  # a file that ended without one frame
            self._undecodable(what, packets, corrupt, stream, container)
        return True

    def _undecodable(self, what: str, packets: int, corrupt: int, stream, container) -> None:
        self._set_video_error(f"{what}: {packets} packets of {stream.codec_context.name} in {container.format.name} "
                              f"and no frame decoded ({corrupt} decode errors"
                              + (f"; last: {self.last_error})" if corrupt else ")"))

    # -- Zenoh images ---------------------------------------------------------------------
    def _start_zenoh(self) -> None:
        bus = self._bus
        if bus is None:
            cfg = self._bus_config
            if cfg is not None and not hasattr(cfg, "to_zenoh_json"):  # a zenoh.Config
                import zenoh

                bus = zenoh.open(cfg)
            else:
                from link.bus import Bus, BusConfig

                bus = Bus(cfg or BusConfig(), self._vehicle_id)
            self._bus, self._own_bus = bus, True
        if hasattr(bus, "subscribe"):  # link.bus.Bus
            self._sub = bus.subscribe(self.target, self._on_zenoh)
        else:  # a zenoh.Session
            def on_sample(sample) -> None:
                self._on_zenoh(str(sample.key_expr), sample.payload.to_bytes())

            self._sub = bus.declare_subscriber(self.target, on_sample)

    def _on_zenoh(self, key: str, payload) -> None:
        arrival = time.monotonic()
        self._count("received")
        try:
            if not isinstance(payload, (bytes, bytearray)):
                raise ValueError("not an image payload")
            image, capture_us, _seq = unpack_image(bytes(payload), self.max_image_pixels)
        except ImageTooLarge as exc:
            self.last_error = f"{key}: {exc}"
            if not self._counts["oversize"]:
                log.warning("video %s: %s: refused before decoding, counted (oversize)", self.uri, self.last_error)
            self._count("oversize")
            return
        except ValueError as exc:
            self.last_error = f"{key}: {exc}"
            self._count("corrupt")
            return
        self._count("decoded")
        self._deliver(image, capture_us, None, arrival)

    def _run_watchdog(self) -> None:
        while not self._stop.wait(0.05):
            self._check_stall()


class _Undecided:
    """The demuxer while ``udp://`` has not told MPEG-TS from RTP yet."""

    video_pid = None
    stream_types: dict = {}

    def pending_unbounded(self) -> bool:
        return False

    def flush(self) -> list:
        return []

    def feed(self, data: bytes, arrival: float) -> list:
        return []


def _has_sps(annexb: bytes) -> bool:
    """True if an SPS (NAL type 7) comes before the access unit's first slice."""
    i = annexb.find(b"\x00\x00\x01")
    while 0 <= i < len(annexb) - 3:
        t = annexb[i + 3] & 0x1F
        if t == 7:
            return True
        if 1 <= t <= 5:
            return False
        i = annexb.find(b"\x00\x00\x01", i + 3)
    return False


def default_timestamps(uri: str) -> str:
    """``timestamps`` when none is given: ``mapped`` for RTSP (a camera's own clock), else ``stream``."""
    return "mapped" if uri.startswith("rtsp://") else "stream"


def check_timestamps(uri: str, timestamps: str) -> None:
    """ValueError for a ``timestamps`` mode the source cannot have."""
    if uri.startswith("rtsp://") and timestamps == "stream":
        raise ValueError(f"video source {uri!r}: timestamps 'stream' cannot be used with RTSP: an RTSP session's "
                         f"RTP timestamps start at a random value (RFC 3550 section 5.1), never on the vehicle "
                         f"clock; use 'mapped' (the default for rtsp://) or 'arrival'")


def _make_decoder(av):
    ctx = av.CodecContext.create("h264", "r")
    ctx.thread_type = "SLICE"  # frame threading delays output by thread_count - 1 frames
    ctx.thread_count = 1
    ctx.options = {"flags": "low_delay"}
    return ctx


def parse_uri(uri: str) -> tuple[str, Any, dict]:
    """(kind, target, query) of a video URI; ValueError naming the URI and what was expected."""
    if uri.startswith(("udp://", "rtp://")):
        u = urlparse(uri)
        try:
            port = u.port
        except ValueError:
            port = None
        if not u.hostname or port is None:
            raise ValueError(f"video uri {uri!r}: expected {u.scheme}://HOST:PORT (port 0..65535)")
        query = parse_qs(u.query)
        if u.scheme == "rtp" and "pt" in query:
            _rtp_payload_type({"pt": query["pt"]}, uri)
        if u.scheme == "udp" and "format" in query and query["format"][0].lower() not in UDP_FORMATS:
            raise ValueError(f"video uri {uri!r}: format={query['format'][0]!r}, expected ts or rtp (leave it out "
                             f"to tell them apart by the first datagrams)")
        return u.scheme, (u.hostname, port), query
    if uri.startswith("rtsp://"):
        _, transport, address, _, _ = split_rtsp_uri(uri)
        return "rtsp", address, {"transport": [transport]}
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
        raise ValueError(f"video uri {uri!r}: unknown scheme (udp://, rtp://, rtsp://, file:, v4l2:, zenoh:)")
    return "file", uri, {}


def _rtp_payload_type(query: dict, uri: str) -> int | None:
    if "pt" in query:
        try:
            pt = int(query["pt"][0])
        except ValueError:
            pt = -1
        if not 0 <= pt <= 127:
            raise ValueError(f"video uri {uri!r}: pt={query['pt'][0]!r}, expected an RTP payload type 0..127")
        return pt
    if "sdp" in query:
        path = query["sdp"][0]
        try:
            text = open(path, encoding="utf-8").read()
        except OSError as exc:
            raise ValueError(f"video uri {uri!r}: cannot read sdp file {path!r}: {exc}") from exc
        return parse_sdp_payload_type(text, path)
    return None


_parse_uri = parse_uri


def open_video(uri: str, **kwargs) -> VideoSource:
    """A ``VideoSource`` for ``uri`` (not started); keyword arguments as ``VideoSource``."""
    return VideoSource(uri, **kwargs)

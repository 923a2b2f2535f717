"""UDP video (MPEG-TS or RTP datagrams, an RTSP session's RTP): pin, demux or depacketize,
unwrap the stream stamps and decode (``UdpReceiver``)."""
from __future__ import annotations

import functools
import logging
import random
import socket

from estimator.timebase import ticks_to_us
from link.video.clock import REANCHOR, REFUSED, PtsTracker
from link.video.diagnose import Diagnosis
from link.video.gray import to_gray
from link.video.pin import StreamPin
from link.video.frames import AccessUnit
from link.video.rtp import RTPDepacketizer, pli_packet, restart_point, rtp_header
from link.video.rtsp import RTSPClient, RTSPError
from link.video.image import MAX_IMAGE_PIXELS
from link.video.sps import claimed_size
from link.video.ts import TSDemuxer, looks_like_ts
from link.video.base import RTSP_RETRY_S, UNUSABLE_AFTER_S, SourceBase

log = logging.getLogger("tagnav.video")

# An MPEG-TS video PES of unknown length (PES_packet_length 0: frames above 64 KiB, and every
# frame of muxers that omit it) ends where the next one starts. Only a sender silent this long
# ends it otherwise (the last frame of a stream): a sender preempted in the middle of a frame
# (a loaded camera or companion computer pauses for tens of milliseconds) must not cut it.
TS_UNBOUNDED_QUIET_S = 0.25

# An RTP receiver that loses a datagram asks the sender for a key frame (RTCP PLI, RFC 4585
# section 6.3.1) at once, and again for each later loss (the key frame itself may be hit), at most
# this often: about a round trip of a WiFi link plus a frame, the time the answer takes (a
# camera's next frame as an IDR).
PLI_MIN_INTERVAL_S = 0.1
# Without a new loss (a request or its answer lost whole, a receiver that joins mid-stream), frames
# still refused repeat the request this often: an answer on its way is not asked for twice.
PLI_REPEAT_S = 0.25


class UdpReceiver(SourceBase):
    """The ``udp://``, ``rtp://`` and ``rtsp://`` kinds of ``VideoSource``."""

    def _new_stream(self) -> tuple[TSDemuxer | RTPDepacketizer, PtsTracker]:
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
        demux: TSDemuxer | RTPDepacketizer | _Undecided = _Undecided()
        tracker: PtsTracker | None = None   # None until the transport is known (no access units before)
        if self.transport:
            demux, tracker = self._new_stream()
        detected = self.transport is None
        decoder, epoch = _make_decoder(av, self.max_image_pixels), self._epoch  # a new RTSP session starts a new decoder epoch
        need_idr, recovering = True, 0   # recovering: units to feed before a frame is shown
        bad_since: float | None = None  # first datagram since the last decoded frame
        decode_errors, skipped, fed = 0, 0, 0
        foreign_logged = refused_logged = False
        last_rx = self.local_clock.monotonic()  # the newest datagram's arrival
        self._pli_last, self._pli_logged, self._pli_pending, seq_errors = -float("inf"), False, False, 0
        self._rtcp_ssrc = random.randrange(1, 1 << 32)   # this receiver's SSRC in its RTCP
        while not self._stop.is_set():
            # an MPEG-TS frame of unknown length ends at the next frame's start, or after the sender was
            # quiet for TS_UNBOUNDED_QUIET_S (a shorter pause is a preempted sender, and the frame cut
            # there would decode concealed). An RTP frame ends at its marker bit (or the next timestamp):
            # a pause within it is no end either, and without its last packet it would be incomplete
            unbounded = self.transport == "mpegts" and demux.pending_unbounded()
            wait = 0.05
            now = self.local_clock.monotonic()
            try:
                if rtsp is not None:
                    data, addr = rtsp.recv(wait)
                else:
                    assert sock is not None   # bound by __init__ for udp:// and rtp://; RTSP brings its client
                    sock.settimeout(wait)
                    data, addr = sock.recvfrom(65536)
            except socket.timeout:
                quiet = unbounded and self.local_clock.monotonic() - last_rx >= TS_UNBOUNDED_QUIET_S
                units = demux.flush() if quiet else []
                self._check_stall()
            except ConnectionRefusedError:
                # ICMP port unreachable for a key-frame request sent where nobody listens, on a system
                # that reports it on an unconnected socket's next receive: not a video fault
                self._count("pli_errors")
                units = []
            except OSError:
                if self._stop.is_set():
                    return
                raise
            else:
                now = last_rx = self.local_clock.monotonic()
                diag.datagram(data, now)
                if bad_since is None:
                    bad_since = now
                datagrams: list[tuple[bytes, float]]
                if rtsp is not None and addr[0] != rtsp.server_ip:
                    datagrams, relocked = [], False  # not the camera we play from
                    if pin is not None and pin.pinned is not None:
                        pin.foreign += 1
                elif pin is None:
                    datagrams, relocked = self._detect(pins, data, addr, now)
                    if datagrams:
                        assert self.transport is not None   # _detect set it
                        pin = pins[self.transport]
                        diag.kind = "udp" if self.transport == "mpegts" else "rtp"
                        demux, tracker = self._new_stream()
                        log.info("video %s: %s from %s", self.uri, "MPEG-TS" if self.transport == "mpegts" else
                                 "RTP", pin.describe())
                else:
                    datagrams, relocked = pin.admit(data, addr, now)
                if relocked and pin is not None:
                    log.warning("video %s: the pinned stream fell silent: re-locked onto %s (relocks)", self.uri,
                                pin.describe())
                    demux, tracker = self._new_stream()
                    self._mapper.reset()
                    decoder, need_idr = _make_decoder(av, self.max_image_pixels), True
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
                if isinstance(demux, RTPDepacketizer) and demux.seq_errors != seq_errors:
                    seq_errors = demux.seq_errors   # a datagram lost: ask for a key frame before the unit ends
                    self._request_key_frame(pin, rtsp, now, loss=True)
            if self._pli_pending:   # a loss's request the interval held back: due now perhaps
                self._request_key_frame(pin, rtsp, now, loss=True)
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
                restart = restart_point(au.data) if au.data else None   # 0: an IDR; n: a recovery point
                if self._sprop and not au.corrupt and restart is not None and not _has_sps(au.data):
                    au = AccessUnit(self._sprop + au.data, au.pts, au.corrupt, au.first_arrival, au.after_gap)
                idr = restart is not None
                if au.corrupt:
                    self._count("corrupt")
                    self._note_unit(True, idr)
                    need_idr = True
                    self._request_key_frame(pin, rtsp, now)
                    continue
                if au.after_gap:
                    self._count("gaps")
                    need_idr = True
                if need_idr:
                    if restart is None:
                        self._count("skipped")
                        self._note_unit(True, idr)
                        skipped += 1
                        self._request_key_frame(pin, rtsp, now)
                        continue
                    need_idr, recovering = False, restart
                    self._pli_pending = False   # decoding restarts: what a held-back request would ask for has come
                    if restart:
                        # an intra-refresh stream's recovery point: a new decoder, so that no reference
                        # from before the loss is used, and no frame shown until the refresh has swept
                        # the picture (FFmpeg's decoder holds those back as well)
                        decoder = _make_decoder(av, self.max_image_pixels)
                        self._count("recovery_points")
                claimed = claimed_size(au.data) if _has_sps(au.data) else None
                if claimed is not None and claimed[0] * claimed[1] > self.max_image_pixels:
                    # refused before the decoder sees it (which max_pixels bounds as well)
                    self._count("oversize")
                    sender = pin.describe() if pin is not None else "none"
                    self._set_video_error(f"H.264 stream {self.uri} from {sender}: its SPS claims {claimed[0]}x"
                                          f"{claimed[1]} pixels, above max_image_pixels = {self.max_image_pixels}: "
                                          f"not decoded (oversize)")
                    bad_since, need_idr = None, True
                    continue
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
                    self._note_unit(True, idr)
                    decode_errors += 1
                    need_idr = True
                    self._request_key_frame(pin, rtsp, now)
                    self._access_unit(au, seq0, epoch)
                    continue
                self._note_unit(False, idr)
                if recovering:
                    recovering -= 1
                    if frames:
                        self._count("recovering", len(frames))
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
                    if raw is None or tracker is None:
                        self._deliver(to_gray(frame), None, None, au.first_arrival)
                        continue
                    pts, verdict = tracker.propose(int(raw), au.first_arrival,
                                                   functools.partial(self._near_ticks, au.first_arrival))
                    if verdict == REFUSED or pts is None:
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

    def _request_key_frame(self, pin: StreamPin | None, rtsp: RTSPClient | None, now: float,
                           loss: bool = False) -> None:
        """Ask the pinned RTP sender for a key frame: an RTCP PLI (``link.video.rtp.pli_packet``)
        from the receiving socket to ``self.rtcp_feedback`` (``?rtcp=``). For a new loss at most
        every ``PLI_MIN_INTERVAL_S``, one the interval holds back going out once it has passed
        unless decoding restarted at a key frame by then; for frames refused with no new loss, every
        ``PLI_REPEAT_S``. Counted (``pli_sent``, ``pli_errors``). A sender that does not answer
        costs nothing: decoding restarts at its next periodic key frame."""
        if (self.transport != "rtp" or rtsp is not None or self.rtcp_feedback == "off" or self._sock is None
                or pin is None or pin.pinned is None):
            return
        if now - self._pli_last < (PLI_MIN_INTERVAL_S if loss else PLI_REPEAT_S):
            self._pli_pending = self._pli_pending or loss
            return
        self._pli_last, self._pli_pending = now, False
        (host, port), ssrc = pin.pinned[0][:2], pin.pinned[1]
        fb = self.rtcp_feedback
        dest = (host, port) if fb == "source" else (host, port + 1) if fb == "source+1" else fb
        try:
            self._sock.sendto(pli_packet(self._rtcp_ssrc, ssrc), dest)
        except OSError as exc:
            self._count("pli_errors")
            if not self._pli_logged:
                log.warning("video %s: key-frame request (RTCP PLI) to %s:%s failed: %s (pli_errors)", self.uri,
                            dest[0], dest[1], exc)
                self._pli_logged = True
            return
        self._count("pli_sent")

    def _detect(self, pins: dict[str, StreamPin], data: bytes, addr: tuple[str, int],
                now: float) -> tuple[list[tuple[bytes, float]], bool]:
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



def _make_decoder(av, max_pixels: int = MAX_IMAGE_PIXELS):
    """The H.264 decoder of a stream; ``max_pixels`` bounds the picture an SPS may make it
    allocate (FFmpeg's ``max_pixels``: a larger one is an error, not an allocation)."""
    ctx = av.CodecContext.create("h264", "r")
    ctx.thread_type = "SLICE"  # frame threading delays output by thread_count - 1 frames
    ctx.thread_count = 1
    ctx.options = {"flags": "low_delay", "max_pixels": str(int(max_pixels))}
    return ctx



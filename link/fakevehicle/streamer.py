"""The fake vehicle's camera link: H.264 encoder + UDP sender.

Frames are encoded with FFmpeg (PyAV, libx264 when the build has it) in low-delay mode
(``tune=zerolatency``, ``preset=ultrafast``, no B-frames) and sent to one UDP address as

- ``container="mpegts"``: MPEG-TS (ISO/IEC 13818-1), 7 TS packets (1316 bytes) a datagram,
  the convention of drone video links on port 5600;
- ``container="rtp"``: RTP with the H.264 payload format of RFC 6184 (single NAL units and
  FU-A fragments, payload type 96), ``sdp()`` gives the matching session description.

The capture time travels in the stream's own timestamps: the PES PTS (90 kHz, 33-bit wrap)
for MPEG-TS, the RTP timestamp (90 kHz, 32-bit wrap) for RTP. By default it is the capture
time on the vehicle clock, so the receiver (``link.video``) recovers it exactly (to 1/90 ms)
without a side channel. A :class:`CameraClock` puts it on a camera's own clock instead, as
real cameras do: another epoch (GStreamer starts at 0, IP cameras at their own) and an
oscillator that drifts (ppm) against the vehicle's.

Rate control: by default libx264's average bitrate (``bitrate``, 4 Mbit/s) with no cap on
single frames. ``bitrate_kbit_s`` sets a camera link's budget instead: that average and a
VBV cap (``maxrate`` = the bitrate, ``bufsize`` = half a second of it), so an IDR frame
cannot burst past what the radio carries; the encoder then raises the quantiser.
``encoded_bytes`` counts the H.264 bytes produced (what the bitrate is measured on).

Key-frame requests (``container="rtp"``): the sender reads RTCP from its own socket (where a
receiver's feedback comes with symmetric RTP, RFC 4961) before each frame, and answers a
Picture Loss Indication for its SSRC (RFC 4585 section 6.3.1) by encoding that frame as an IDR,
as GStreamer's ``x264enc`` does on ``force-key-unit`` (``pli_received``, ``idr_forced``). An
intra-refresh stream does not answer (its sweeps are its recovery points), nor does a stream
sent pre-encoded (:meth:`send_encoded`).

Fault injection (used by the fake vehicle's dropout scenarios): while ``muted`` is true frames
are encoded but not transmitted, as in a radio dropout, so the receiver sees a real gap in
continuity counters / sequence numbers; ``loss_rate`` drops single datagrams at random.
"""
from __future__ import annotations

import random
import socket
from dataclasses import dataclass
from fractions import Fraction
from urllib.parse import urlparse

import av
import numpy as np
from av.container import OutputContainer
from av.video.codeccontext import VideoCodecContext
from av.video.frame import PictureType
from av.video.stream import VideoStream

from estimator.timebase import us_to_ticks
from link.video.rtp import pli_media_ssrcs

TS_PACKET = 188
TS_PER_DATAGRAM = 7  # 1316 bytes: fits one Ethernet MTU, the usual choice of TS-over-UDP
RTP_PAYLOAD_TYPE = 96
RTP_MTU = 1400  # RTP payload bytes per datagram (header excluded)

PTS_HZ = 90_000


def capture_us_to_pts(capture_time_us: int) -> int:
    """Vehicle-clock microseconds -> 90 kHz stream ticks (unwrapped; the wire keeps 33/32 bits)."""
    return us_to_ticks(capture_time_us)


class CameraClock:
    """The clock a camera stamps PTS with, as a function of the vehicle's.

    ``offset_s``: PTS = vehicle clock + offset (e.g. +3600 s); ``start_s``: an independent
    clock that reads ``start_s`` at the first frame (0: GStreamer's running time) and keeps
    running through vehicle clock jumps and reboots; ``drift_ppm``: the camera's
    oscillator runs that much fast (negative: slow) against the true time since the first
    frame. All zero / None: PTS is the vehicle clock itself.
    """

    def __init__(self, offset_s: float = 0.0, start_s: float | None = None, drift_ppm: float = 0.0):
        checks = [("offset_s", offset_s), ("drift_ppm", drift_ppm)] + ([("start_s", start_s)] if start_s is not None else [])
        for name, v in checks:
            if not (isinstance(v, (int, float)) and np.isfinite(v)):
                raise ValueError(f"CameraClock {name}: expected a finite number, got {v!r}")
        if start_s is not None and start_s < 0:
            raise ValueError(f"CameraClock start_s: expected >= 0 (PTS cannot be negative), got {start_s!r}")
        if abs(drift_ppm) > 1000:
            raise ValueError(f"CameraClock drift_ppm: expected within +/-1000 ppm, got {drift_ppm!r}")
        self.offset_us = int(round(offset_s * 1e6))
        self.start_us = None if start_s is None else int(round(start_s * 1e6))
        self.drift = float(drift_ppm) * 1e-6
        self._true0: int | None = None

    @property
    def independent(self) -> bool:
        """True when PTS does not follow the vehicle clock (its jumps and reboots)."""
        return self.start_us is not None

    def pts_time_us(self, vehicle_us: int, true_us: int) -> int:
        """PTS time (us) of a frame captured at ``vehicle_us`` on the vehicle clock / ``true_us`` true time."""
        if self._true0 is None:
            self._true0 = int(true_us)
        elapsed = int(true_us) - self._true0
        drift_us = int(round(elapsed * self.drift))
        if self.start_us is not None:
            return self.start_us + elapsed + drift_us
        return int(vehicle_us) + self.offset_us + drift_us


def pick_h264_encoder() -> str:
    """The H.264 encoder this PyAV build offers: libx264 first (software, always low-delay)."""
    available = av.codecs_available
    for name in ("libx264", "h264_nvenc", "h264_qsv", "h264_amf", "h264_v4l2m2m"):
        if name in available:
            return name
    raise RuntimeError(
        "no H.264 encoder in this PyAV/FFmpeg build (looked for libx264, h264_nvenc, h264_qsv, "
        "h264_amf, h264_v4l2m2m in av.codecs_available)"
    )


def encoder_options(encoder: str, bitrate: int = 4_000_000, bitrate_kbit_s: float | None = None) -> tuple[int, dict]:
    """(bit_rate, codec options) of the fake camera's encoder: low delay; with ``bitrate_kbit_s``
    that average and a VBV cap of the same rate over half a second (module doc)."""
    opts = {"preset": "ultrafast", "tune": "zerolatency"} if encoder == "libx264" else {}
    if bitrate_kbit_s is None:
        return int(bitrate), opts
    if isinstance(bitrate_kbit_s, bool) or not (isinstance(bitrate_kbit_s, (int, float)) and 50 <= bitrate_kbit_s <= 100_000):
        raise ValueError(f"H264Streamer bitrate_kbit_s: expected 50..100000 kbit/s, got {bitrate_kbit_s!r}")
    bitrate = int(round(bitrate_kbit_s * 1000))
    return bitrate, dict(opts, maxrate=str(bitrate), bufsize=str(bitrate // 2))


def _parse_udp_url(url: str) -> tuple[str, int]:
    u = urlparse(url)
    if u.scheme not in ("udp", "rtp") or not u.hostname or not u.port:
        raise ValueError(f"streamer url {url!r}: expected udp://HOST:PORT or rtp://HOST:PORT")
    return u.hostname, u.port


def split_annexb(data: bytes) -> list[bytes]:
    """Split an H.264 Annex-B byte stream into NAL units (start codes removed)."""
    nals: list[bytes] = []
    i = data.find(b"\x00\x00\x01")
    while i >= 0:
        start = i + 3
        j = data.find(b"\x00\x00\x01", start)
        end = len(data) if j < 0 else j
        nal = data[start:end]
        # a 4-byte start code leaves a trailing zero on the previous NAL
        if j >= 0 and nal.endswith(b"\x00"):
            nal = nal.rstrip(b"\x00")
        if nal:
            nals.append(nal)
        i = j
    return nals


@dataclass(frozen=True)
class EncodedPacket:
    """One H.264 packet of :meth:`H264Streamer.encode`: its bytes, whether it is a key frame,
    and its PTS / DTS as offsets (90 kHz ticks) from the PTS of the frame whose encoding gave it."""

    data: bytes
    keyframe: bool
    pts_offset: int = 0
    dts_offset: int = 0


class _DatagramWriter:
    """File-like sink for the MPEG-TS muxer: slices its output into TS-aligned datagrams."""

    def __init__(self, streamer: "H264Streamer"):
        self._streamer = streamer

    def write(self, data) -> int:
        data = bytes(data)
        step = TS_PACKET * TS_PER_DATAGRAM
        for k in range(0, len(data), step):
            self._streamer._transmit(data[k:k + step])
        return len(data)

    def flush(self) -> None:  # datagrams leave in write()
        pass


class H264Streamer:
    """Encode frames to H.264 and send them over UDP with the capture time as timestamp.

    ``send(image, capture_time_us)``: image (H, W) uint8 gray or (H, W, 3) uint8 BGR of the
    configured size; capture times must increase. Counters: ``frames_sent``,
    ``frames_muted``, ``datagrams_sent``, ``datagrams_lost`` (injected), ``bytes_sent``,
    ``encoded_bytes`` (H.264 access units, muted frames included), ``pli_received``,
    ``idr_forced``. ``gop``: frames between IDRs (default one a second); with ``intra_refresh``
    no IDR after the first, an intra sweep every ``gop`` frames instead (libx264 only).
    ``answer_pli`` (RTP): a receiver's key-frame request makes the next frame an IDR.
    """

    def __init__(
        self,
        url: str = "udp://127.0.0.1:5600",
        width: int = 856,
        height: int = 480,
        fps: float = 30,
        bitrate: int = 4_000_000,
        container: str = "mpegts",
        gop: int | None = None,
        loss_rate: float = 0.0,
        seed: int | None = None,
        sock: socket.socket | None = None,
        bitrate_kbit_s: float | None = None,
        intra_refresh: bool = False,
        answer_pli: bool = True,
    ):
        if container not in ("mpegts", "rtp"):
            raise ValueError(f"H264Streamer container {container!r}: expected 'mpegts' or 'rtp'")
        if width % 2 or height % 2 or width <= 0 or height <= 0:
            raise ValueError(f"H264Streamer size {width}x{height}: width and height must be even and > 0")
        self.url = url
        self.host, self.port = _parse_udp_url(url)
        self.width, self.height, self.fps = int(width), int(height), float(fps)
        self.container = container
        self.muted = False
        self.loss_rate = float(loss_rate)
        self._rng = random.Random(seed)
        self.frames_sent = self.frames_muted = 0
        self.datagrams_sent = self.datagrams_lost = self.bytes_sent = 0
        self.encoded_bytes = 0
        self.pli_received = self.idr_forced = 0
        self.answer_pli = bool(answer_pli) and container == "rtp" and not intra_refresh
        self._key_frame_asked = False
        self._last_pts: int | None = None
        # ``sock``: keep sending from a previous streamer's socket (same source address), e.g. when
        # the encoder restarts after a reboot; the caller then owns it
        self._own_sock = sock is None
        self._sock = sock if sock is not None else socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if self._own_sock:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        self._muting_frame = False
        self._capture: list[EncodedPacket] | None = None
        self.encoder = pick_h264_encoder()
        gop = int(gop if gop is not None else round(self.fps))  # one IDR a second bounds recovery
        bitrate, opts = encoder_options(self.encoder, bitrate, bitrate_kbit_s)
        if intra_refresh:
            # no IDR after the first: a column of intra blocks sweeps the picture every gop frames,
            # each sweep's start a recovery point SEI (with SPS/PPS repeated before it)
            if self.encoder != "libx264":
                raise ValueError(f"H264Streamer intra_refresh: needs libx264, this PyAV build offers {self.encoder}")
            opts = dict(opts, **{"x264-params": "intra-refresh=1"})
        elif self.encoder == "libx264" and self.answer_pli:
            opts = dict(opts, **{"forced-idr": "1"})   # a frame forced to I is an IDR, not an open-GOP I frame
        self._rtp_seq = self._rng.randrange(1 << 16)
        self._rtp_ssrc = self._rng.randrange(1, 1 << 32)
        self._out: OutputContainer | None = None
        self._stream: VideoStream | None = None
        ctx: VideoCodecContext
        if container == "mpegts":
            self._out = av.open(
                _DatagramWriter(self), "w", format="mpegts",
                # copyts: no 0.7 s mux delay added to PTS; PES length set when it fits (the
                # receiver then emits a frame as soon as its last byte arrives)
                options={"mpegts_copyts": "1", "omit_video_pes_length": "0", "flush_packets": "1"},
                buffer_size=TS_PACKET * TS_PER_DATAGRAM * 8,
            )
            stream = self._out.add_stream(self.encoder, rate=Fraction(self.fps).limit_denominator(1001))
            assert isinstance(stream, VideoStream)
            stream.time_base = Fraction(1, PTS_HZ)
            self._stream = stream
            ctx = stream.codec_context
        else:
            created = av.CodecContext.create(self.encoder, "w")
            assert isinstance(created, VideoCodecContext)
            ctx = created
            ctx.framerate = Fraction(self.fps).limit_denominator(1001)
        ctx.width, ctx.height, ctx.pix_fmt = self.width, self.height, "yuv420p"
        ctx.time_base = Fraction(1, PTS_HZ)
        ctx.bit_rate = int(bitrate)
        ctx.gop_size = gop
        ctx.max_b_frames = 0
        ctx.options = opts
        self._ctx = ctx
        if container == "rtp":
            ctx.open()
        self._closed = False

    # -- sending ----------------------------------------------------------------------
    def send(self, image: np.ndarray, capture_time_us: int) -> None:
        """Encode one frame, PTS = capture time on the vehicle clock (90 kHz), and send it."""
        if self._closed:
            raise RuntimeError("H264Streamer.send after close()")
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.shape[:2] != (self.height, self.width) or image.ndim not in (2, 3) or (
            image.ndim == 3 and image.shape[2] != 3
        ):
            raise ValueError(
                f"H264Streamer.send image: shape {image.shape} dtype {image.dtype}, expected uint8 "
                f"({self.height}, {self.width}) gray or ({self.height}, {self.width}, 3) BGR"
            )
        pts = capture_us_to_pts(capture_time_us)
        if self._last_pts is not None and pts <= self._last_pts:
            raise ValueError(
                f"H264Streamer.send capture_time_us={capture_time_us}: not after the previous frame "
                f"(stream timestamps must increase by >= 1/90 ms)"
            )
        self._last_pts = pts
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="gray" if image.ndim == 2 else "bgr24")
        frame = frame.reformat(format="yuv420p")
        frame.pts = pts
        frame.time_base = Fraction(1, PTS_HZ)
        self.read_feedback()
        if self._key_frame_asked and self._capture is None:
            frame.pict_type = PictureType.I
            self._key_frame_asked = False
            self.idr_forced += 1
        self._muting_frame = self.muted
        if self.muted:
            self.frames_muted += 1
        else:
            self.frames_sent += 1
        self._emit(self._ctx.encode(frame) if self._stream is None else self._stream.encode(frame))

    def read_feedback(self) -> int:
        """Take the RTCP that receivers sent to this sender's socket; a PLI for this stream's SSRC
        makes the next frame :meth:`send` encodes an IDR (``answer_pli``). Returns the PLIs read."""
        if self.container != "rtp" or self._closed:
            return 0
        n = 0
        for _ in range(64):
            try:
                data, _ = self._sock.recvfrom(2048, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:   # ICMP port unreachable of an earlier datagram: read on
                continue
            except OSError:   # e.g. a socket not bound yet: nothing to read
                break
            ours = [s for s in pli_media_ssrcs(data) if s == self._rtp_ssrc]
            if ours:
                n += 1
                self.pli_received += 1
                self._key_frame_asked = self._key_frame_asked or self.answer_pli
        return n

    def encode(self, image: np.ndarray, capture_time_us: int) -> list[EncodedPacket]:
        """Encode one frame as :meth:`send` does, and return its packets instead of sending them
        (for :meth:`send_encoded` later; the encoder's output does not depend on the PTS values)."""
        self._capture = []
        try:
            self.send(image, capture_time_us)
            return self._capture
        finally:
            self.frames_sent -= 1
            self._capture = None

    def flush_encoded(self) -> list[EncodedPacket]:
        """The encoder's last packets (those :meth:`close` would send), then close."""
        self._capture = []
        try:
            self.close()
            return self._capture
        finally:
            self._capture = None

    def send_encoded(self, packets: list[EncodedPacket], capture_time_us: int) -> None:
        """Send one frame that :meth:`encode` encoded, stamped with ``capture_time_us``: the same
        datagrams :meth:`send` gives for that image and time (packetizing and muxing only)."""
        if self._closed:
            raise RuntimeError("H264Streamer.send_encoded after close()")
        pts = capture_us_to_pts(capture_time_us)
        if self._last_pts is not None and pts <= self._last_pts:
            raise ValueError(
                f"H264Streamer.send_encoded capture_time_us={capture_time_us}: not after the previous frame "
                f"(stream timestamps must increase by >= 1/90 ms)"
            )
        self._last_pts = pts
        self._muting_frame = self.muted
        if self.muted:
            self.frames_muted += 1
        else:
            self.frames_sent += 1
        self._emit_encoded(packets, pts)

    def close_encoded(self, packets: list[EncodedPacket]) -> None:
        """:meth:`close` for a stream sent with :meth:`send_encoded`: its flush packets
        (``flush_encoded``), stamped from the last frame's PTS."""
        if self._closed:
            return
        self._closed = True
        try:
            self._muting_frame = self.muted
            self._emit_encoded(packets, self._last_pts or 0)
            if self._out is not None:
                self._out.close()
        finally:
            if self._own_sock:
                self._sock.close()

    def _emit_encoded(self, packets: list[EncodedPacket], pts: int) -> None:
        out = []
        for ep in packets:
            pkt = av.Packet(ep.data)
            pkt.pts, pkt.dts = pts + ep.pts_offset, pts + ep.dts_offset
            pkt.time_base = Fraction(1, PTS_HZ)
            pkt.is_keyframe = ep.keyframe
            if self._stream is not None:
                pkt.stream = self._stream
            out.append(pkt)
        self._emit(out)

    def _emit(self, packets) -> None:
        if self._capture is not None:   # encode(): kept, not sent
            self._capture.extend(EncodedPacket(bytes(p), bool(p.is_keyframe), int(p.pts) - (self._last_pts or 0),
                                               int(p.dts) - (self._last_pts or 0)) for p in packets)
            return
        for packet in packets:
            self.encoded_bytes += packet.size
            if self._out is not None:
                self._out.mux(packet)
            else:
                self._send_rtp(bytes(packet), int(packet.pts))

    def _send_rtp(self, au: bytes, pts: int) -> None:
        """RFC 6184 packetization: single NAL unit packets, FU-A for NALs above the MTU."""
        ts = pts & 0xFFFFFFFF
        payloads: list[bytes] = []
        for nal in split_annexb(au):
            if len(nal) <= RTP_MTU:
                payloads.append(nal)
                continue
            indicator = (nal[0] & 0xE0) | 28
            nal_type = nal[0] & 0x1F
            body = nal[1:]
            for k in range(0, len(body), RTP_MTU - 2):
                first, last = k == 0, k + RTP_MTU - 2 >= len(body)
                fu_header = (0x80 if first else 0) | (0x40 if last else 0) | nal_type
                payloads.append(bytes((indicator, fu_header)) + body[k:k + RTP_MTU - 2])
        for n, payload in enumerate(payloads):
            marker = 0x80 if n == len(payloads) - 1 else 0
            header = bytes((0x80, marker | RTP_PAYLOAD_TYPE)) + self._rtp_seq.to_bytes(2, "big") + ts.to_bytes(
                4, "big") + self._rtp_ssrc.to_bytes(4, "big")
            self._rtp_seq = (self._rtp_seq + 1) & 0xFFFF
            self._transmit(header + payload)

    def _transmit(self, datagram: bytes) -> None:
        if self._muting_frame:
            return
        if self.loss_rate > 0 and self._rng.random() < self.loss_rate:
            self.datagrams_lost += 1
            return
        try:
            self._sock.sendto(datagram, (self.host, self.port))
        except OSError:
            # nobody listening (ICMP port unreachable) is a survivable link fault
            self.datagrams_lost += 1
            return
        self.datagrams_sent += 1
        self.bytes_sent += len(datagram)

    def sdp(self) -> str:
        """Session description for ``rtp`` (what ffplay/VLC/GStreamer need to play it)."""
        return (
            "v=0\r\no=- 0 0 IN IP4 {h}\r\ns=TagNav fake vehicle\r\nc=IN IP4 {h}\r\nt=0 0\r\n"
            "m=video {p} RTP/AVP {pt}\r\na=rtpmap:{pt} H264/90000\r\n"
            "a=fmtp:{pt} packetization-mode=1\r\n"
        ).format(h=self.host, p=self.port, pt=RTP_PAYLOAD_TYPE)

    def close(self) -> None:
        """Flush the encoder, close the muxer and the socket (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._muting_frame = self.muted
            if self._out is not None and self._stream is not None:
                self._emit(self._stream.encode(None))
                self._out.close()
            else:
                self._emit(self._ctx.encode(None))
        finally:
            if self._own_sock:
                self._sock.close()

    def __enter__(self) -> "H264Streamer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

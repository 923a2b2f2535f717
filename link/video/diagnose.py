"""Say what a UDP video port receives when nothing decodes: H.265, MJPEG, the other
transport, garbage, or H.264 the decoder refuses. The message goes to the status
(``video_error``) and the log, so a wrong camera setting is not a silent "no frames"."""
from __future__ import annotations

from link.video.rtp import rtp_header
from link.video.ts import STREAM_TYPE_NAMES, looks_like_ts

# RTP static payload types (RFC 3551 table 5) a camera might send instead of H.264
RTP_STATIC = {26: "JPEG (RFC 2435, MJPEG)", 32: "MPEG-1/2 video", 33: "MPEG-2 TS (RFC 2250)", 34: "H.263"}
# H.265 NAL unit types (ITU-T H.265 table 7-1) a camera's stream starts with or fragments into
_HEVC_TYPES = set(range(0, 22)) | {32, 33, 34, 35, 39, 40, 48, 49}


def _looks_hevc(payload: bytes) -> bool:
    """An H.265 NAL header (RFC 7798 section 1.1.4): F = 0, layer id 0, temporal id + 1 >= 1."""
    if len(payload) < 2 or payload[0] & 0x81 or payload[1] & 0xF8 or not payload[1] & 0x07:
        return False
    return (payload[0] >> 1) & 0x3F in _HEVC_TYPES  # of H.264's NAL headers only an SEI can pass this


def _looks_jpeg(data: bytes) -> bool:
    return data[:3] == b"\xff\xd8\xff"


class Diagnosis:
    """Tally of the datagrams received since the last decoded frame."""

    def __init__(self, kind: str, payload_type: int | None, auto: bool = False) -> None:
        self.kind = kind  # "udp" (MPEG-TS) or "rtp": what the source takes the datagrams for
        self.payload_type = payload_type
        self.auto = auto  # udp:// telling MPEG-TS from RTP by the datagrams: neither was found
        self.reset()

    def reset(self) -> None:
        self.datagrams = 0
        self.bytes = 0
        self.ts = self.rtp = self.jpeg = self.other = 0
        self.rtp_pts: dict[int, int] = {}
        self.hevc = 0
        self.first_bytes = b""
        self.last_arrival = 0.0

    def datagram(self, data: bytes, arrival: float = 0.0) -> None:
        self.last_arrival = arrival
        self.datagrams += 1
        self.bytes += len(data)
        if looks_like_ts(data):
            self.ts += 1
            return
        if _looks_jpeg(data):
            self.jpeg += 1
            return
        h = rtp_header(data)
        if h is not None:
            self.rtp += 1
            if h[0] in self.rtp_pts or len(self.rtp_pts) < 8:
                self.rtp_pts[h[0]] = self.rtp_pts.get(h[0], 0) + 1
            pos = 12 + 4 * (data[0] & 0x0F)
            payload = data[pos:]
            if _looks_hevc(payload):
                self.hevc += 1
            elif _looks_jpeg(payload[8:]) or h[0] == 26:
                self.jpeg += 1
            return
        self.other += 1
        self.first_bytes = bytes(data[:8])

    def describe(self, demux, decode_errors: int, last_decode_error: str | None, skipped: int, fed: int) -> str:
        """What arrived since the last decoded frame; fed: access units given to the decoder."""
        n = f"{self.datagrams} datagrams ({self.bytes} bytes)"
        if self.kind == "udp":
            if self.ts:
                types = {pid: t for pid, t in getattr(demux, "stream_types", {}).items()}
                if demux.video_pid is None:
                    if types:
                        listed = ", ".join(f"0x{t:02x} {STREAM_TYPE_NAMES.get(t, 'unknown')} on PID {pid}"
                                           for pid, t in sorted(types.items()))
                        return f"MPEG-TS without an H.264 stream: {n}, PMT lists {listed}"
                    return f"MPEG-TS without PAT/PMT or an H.264 stream: {n}"
                return self._h264(n, decode_errors, last_decode_error, skipped, fed)
            if self.rtp and self.auto:
                pts = sorted(self.rtp_pts, key=lambda p: -self.rtp_pts[p])
                static = [p for p in pts if p in RTP_STATIC]
                what = f"payload type {static[0]} {RTP_STATIC[static[0]]}, not H.264" if static else \
                    f"payload types {sorted(pts)}, none dynamic (96-127, where H.264 is sent)"
                return f"RTP of {what}: {n}; if it is H.264, use an rtp://HOST:PORT?pt=N source"
            if self.rtp:
                return f"RTP, not MPEG-TS: {n} (payload types {sorted(self.rtp_pts)}); use an rtp:// source"
            if self.jpeg:
                return f"JPEG images (MJPEG), not H.264 in MPEG-TS{' or RTP' if self.auto else ''}: {n}"
            return f"unrecognised data, neither MPEG-TS nor RTP: {n}, first bytes {self.first_bytes.hex(' ')}"
        if self.rtp:
            pts = sorted(self.rtp_pts, key=lambda p: -self.rtp_pts[p])
            static = [p for p in pts if p in RTP_STATIC]
            if static:
                return f"RTP payload type {static[0]} {RTP_STATIC[static[0]]}, not H.264: {n}"
            if self.payload_type is not None and self.payload_type not in self.rtp_pts:
                return f"RTP payload types {pts}, expected {self.payload_type} (H.264): {n}"
            if self.hevc * 2 > self.rtp:
                return f"H.265/HEVC NAL units in RTP (RFC 7798), not H.264: {n}"
            if self.jpeg * 2 > self.rtp:
                return f"JPEG in RTP (MJPEG), not H.264: {n}"
            return self._h264(n, decode_errors, last_decode_error, skipped, fed)
        if self.ts:
            return f"MPEG-TS, not RTP: {n}; use a udp:// source"
        if self.jpeg:
            return f"JPEG images (MJPEG), not H.264 in RTP: {n}"
        return f"unrecognised data, neither RTP nor MPEG-TS: {n}, first bytes {self.first_bytes.hex(' ')}"

    @staticmethod
    def _h264(n: str, decode_errors: int, last_decode_error: str | None, skipped: int, fed: int) -> str:
        if decode_errors or fed:
            last = f" (last: {last_decode_error})" if decode_errors and last_decode_error else ""
            return (f"H.264 that does not decode: {n}, {fed} access units gave no picture, "
                    f"{decode_errors} decode errors{last}")
        if skipped:
            return f"H.264 without a decodable key frame: {n}, {skipped} access units skipped waiting for an IDR"
        return f"no complete H.264 access unit: {n}"

"""RTP H.264 depacketizer (RFC 3550 + RFC 6184: single NAL, STAP-A, FU-A) and SDP payload types."""
from __future__ import annotations

import struct

from link.video.frames import AccessUnit
from link.video.sps import Bits, rbsp


def rtp_header(pkt: bytes) -> tuple[int, int, int, int] | None:
    """(payload type, sequence number, timestamp, SSRC) of an RTP version 2 packet, else None."""
    if len(pkt) < 12 or pkt[0] >> 6 != 2:
        return None
    seq, ts, ssrc = struct.unpack_from("!HII", pkt, 2)
    return pkt[1] & 0x7F, seq, ts, ssrc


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
        self.payload_types: dict[int, int] = {}  # payload type -> packets, for diagnosing a stream without H.264
        self.nal_types: dict[int, int] = {}  # first NAL header byte type -> packets

    def pending_unbounded(self) -> bool:
        return self._ts is not None and bool(self._au)

    def feed(self, pkt: bytes, arrival: float) -> list[AccessUnit]:
        out: list[AccessUnit] = []
        if len(pkt) < 12 or pkt[0] >> 6 != 2:
            self.bad_packets += 1
            return out
        pt = pkt[1] & 0x7F
        if pt in self.payload_types or len(self.payload_types) < 8:
            self.payload_types[pt] = self.payload_types.get(pt, 0) + 1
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
        self.nal_types[nal_type] = self.nal_types.get(nal_type, 0) + 1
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
        if not au.data:
            # nothing usable arrived of this unit (e.g. only the tail of a fragmented NAL after a
            # loss): it is still a loss, which the next unit's references depend on
            return [AccessUnit(b"", au.pts, True, au.first_arrival, True)] if (au.corrupt or au.after_gap) else []
        return [au]


def recovery_frame_cnt(sei: bytes) -> int | None:
    """``recovery_frame_cnt`` of the recovery point message (payloadType 6, H.264 D.1.7) in an
    SEI NAL unit (type 6, its header byte first); None when it has none or is cut short."""
    d = rbsp(sei)
    i = 0
    while i < len(d) and d[i] != 0x80:   # rbsp_trailing_bits after the last message
        fields = []
        for _ in range(2):               # payloadType, then payloadSize: 0xFF bytes add 255 each
            v = 0
            while i < len(d) and d[i] == 0xFF:
                v, i = v + 255, i + 1
            if i >= len(d):
                return None
            fields.append(v + d[i])
            i += 1
        ptype, size = fields
        if i + size > len(d):
            return None
        if ptype == 6:
            try:
                return Bits(d[i:i + size]).ue()
            except ValueError:
                return None
        i += size
    return None


def restart_point(annexb: bytes) -> int | None:
    """How many frames after this access unit decoding that (re)starts here is exact: 0 at an
    IDR (:func:`has_idr`); ``recovery_frame_cnt`` at a unit that carries a recovery point SEI,
    the random access point of a stream without IDRs after its first (x264's and most hardware
    encoders' intra refresh: a column of intra blocks sweeps the picture instead of whole key
    frames); None if decoding cannot restart here. As for an IDR, the unit's first slice must
    start at macroblock 0 (a unit that lost its first slices is no restart point)."""
    recovery = None
    i = annexb.find(b"\x00\x00\x01")
    while 0 <= i < len(annexb) - 3:
        j = annexb.find(b"\x00\x00\x01", i + 3)
        t = annexb[i + 3] & 0x1F   # the header byte; only an SEI is copied out (a slice is read in place)
        if t == 6 and recovery is None:
            recovery = recovery_frame_cnt(annexb[i + 3:j if j >= 0 else len(annexb)])
        elif 1 <= t <= 5:
            starts_at_0 = i + 4 < len(annexb) and bool(annexb[i + 4] & 0x80)
            if t == 5:
                return 0 if starts_at_0 else None
            return recovery if starts_at_0 and t == 1 else None
        i = j
    return None


def has_idr(annexb: bytes) -> bool:
    """True if decoding can (re)start at this access unit at a key frame: its first slice is an
    IDR slice (NAL type 5) that starts at macroblock 0.

    An encoder may cut a frame into several slices (x264's sliced threads do). After a loss
    that ends just before a unit, the unit may lack its first slices: its remaining IDR slices
    would decode into a concealed, partly wrong picture, and every frame after it would
    reference that picture. ``first_mb_in_slice`` is the slice header's first field, an
    Exp-Golomb code whose value 0 is the single bit 1.
    """
    return restart_point(annexb) == 0


def parse_sdp_payload_type(text: str, where: str = "sdp") -> int:
    """The payload type of the first ``a=rtpmap:<pt> H264/90000`` line of an SDP."""
    for line in text.splitlines():
        line = line.strip()
        if line.startswith("a=rtpmap:") and "H264/" in line.upper():
            return int(line[9:].split()[0])
    raise ValueError(f"{where}: no 'a=rtpmap:<pt> H264/90000' line (only H.264 RTP is supported)")



# RTCP feedback (RFC 4585 section 6.3.1): a receiver that lost part of the picture asks the
# sender for a key frame with a Picture Loss Indication, payload type 206 (PSFB), FMT 1.
RTCP_RR, RTCP_PSFB, PSFB_PLI = 201, 206, 1


def pli_packet(sender_ssrc: int, media_ssrc: int) -> bytes:
    """A compound RTCP packet asking ``media_ssrc`` for a key frame: an empty receiver report
    (RFC 3550 section 6.4.2: every compound packet starts with one) and a PLI (RFC 4585
    section 6.3.1: no feedback control information, length 2 words)."""
    rr = struct.pack("!BBHI", 0x80, RTCP_RR, 1, sender_ssrc & 0xFFFFFFFF)
    pli = struct.pack("!BBHII", 0x80 | PSFB_PLI, RTCP_PSFB, 2, sender_ssrc & 0xFFFFFFFF, media_ssrc & 0xFFFFFFFF)
    return rr + pli


def pli_media_ssrcs(data: bytes) -> list[int]:
    """The media SSRCs that the PLIs of a (compound, or RFC 5506 reduced-size) RTCP packet ask
    for a key frame; [] for anything else (an RTP packet, a malformed or unrelated datagram)."""
    out: list[int] = []
    i = 0
    while i + 4 <= len(data):
        first, pt, words = struct.unpack_from("!BBH", data, i)
        size = 4 * (words + 1)
        if first >> 6 != 2 or not 192 <= pt <= 223 or i + size > len(data):   # not RTCP (RFC 5761 section 4)
            return out
        if pt == RTCP_PSFB and first & 0x1F == PSFB_PLI and size >= 12:
            out.append(struct.unpack_from("!I", data, i + 8)[0])
        i += size
    return out

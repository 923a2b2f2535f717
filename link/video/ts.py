"""MPEG-TS demux (ISO/IEC 13818-1): PAT -> PMT -> the H.264 elementary stream (type 0x1B)."""
from __future__ import annotations

from link.video.frames import AccessUnit

# PMT stream types worth naming when a stream carries no H.264 (ISO/IEC 13818-1 table 2-34)
STREAM_TYPE_NAMES = {0x01: "MPEG-1 video", 0x02: "MPEG-2 video", 0x03: "MPEG-1 audio", 0x04: "MPEG-2 audio",
                     0x0F: "AAC audio", 0x10: "MPEG-4 part 2 video", 0x1B: "H.264", 0x24: "H.265/HEVC",
                     0x33: "H.266/VVC", 0x06: "private data (e.g. JPEG, Opus)", 0x15: "metadata (KLV)"}


def ts_sync_offset(data: bytes) -> int | None:
    """Offset of the first TS packet: a sync byte (0x47) followed by sync bytes every 188 bytes
    as far as the data goes (at least one more when the data holds one); None if there is none."""
    n = len(data)
    for o in range(min(188, n)):
        if data[o] != 0x47:
            continue
        if o + 188 >= n:
            return o if o == 0 else None  # a lone packet (or its start) is trusted only at offset 0
        rest = data[o + 188::188]   # the sync bytes of the packets after it
        if rest.count(0x47) == len(rest):
            return o
    return None


def looks_like_ts(data: bytes) -> bool:
    """Whole TS packets, or a run of them split at the datagram's ends: >= 3 sync bytes 188 apart."""
    if len(data) >= 188 and len(data) % 188 == 0:
        syncs = data[::188]
        if syncs.count(0x47) == len(syncs):
            return True
    o = ts_sync_offset(data)
    return o is not None and len(range(o, len(data), 188)) >= 3


class TSDemuxer:
    """Reassemble H.264 PES packets from 188-byte TS packets; flags continuity-counter gaps."""

    def __init__(self) -> None:
        self.pmt_pid: int | None = None
        self.video_pid: int | None = None
        self._cc: int | None = None
        self._pes: bytearray | None = None
        self._pes_len = 0  # expected total PES bytes, 0 = unknown (ends at next unit start)
        self._corrupt = False
        self._stray = False      # data seen outside a unit since the last unit start
        self._cc_seen = False    # a video packet was seen (so stray data means a loss)
        self._after_gap = False
        self._arrival = 0.0
        self.cc_errors = 0
        self.sync_errors = 0
        self.stream_types: dict[int, int] = {}  # PID -> PMT stream type, for diagnosing a stream without H.264
        self._carry = b""  # the start of a packet that continues in the next datagram

    def pending_unbounded(self) -> bool:
        return self._pes is not None and self._pes_len == 0

    def feed(self, data: bytes, arrival: float) -> list[AccessUnit]:
        """TS bytes of one datagram. Packets may straddle datagrams (FFmpeg's udp:// sends 1472-byte
        datagrams unless told ``pkt_size=1316``): a partial packet at the end waits for the next."""
        fast = self._continues(data)
        if fast is not None:
            return fast
        out: list[AccessUnit] = []
        buf, self._carry = (self._carry + data, b"") if self._carry else (data, b"")
        if len(buf) > 188 and buf[188] != 0x47 and len(buf) > len(data):
            buf = data  # the carried part does not continue here: a datagram was lost in between
            self.sync_errors += 1
        start = ts_sync_offset(buf)
        if start is None:
            self.sync_errors += max(1, len(buf) // 188)
            self._corrupt = self._pes is not None
            return out
        if start:
            self.sync_errors += 1
            self._corrupt = self._pes is not None
        end = start + (len(buf) - start) // 188 * 188
        if end < len(buf):
            if buf[end] == 0x47 and len(buf) - end < 188:
                self._carry = bytes(buf[end:])
            else:
                self.sync_errors += 1
        for k in range(start, end, 188):
            pkt = buf[k:k + 188]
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
                    self._after_gap = gap or self._stray
                    self._stray = False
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
                    # mid-PES data with no unit open: joined mid-stream, or (after a unit
                    # completed) a loss the 4-bit counter wrapped over: the next unit's
                    # references are not to be trusted
                    self._stray = self._stray or self._cc_seen
                    self._cc_seen = True
                    continue
                self._cc_seen = True
                if self._pes_len and len(self._pes) > self._pes_len:
                    # a PES ends at a packet boundary (stuffing in the adaptation field): bytes
                    # beyond its length are another unit's, joined over a loss the counter missed
                    self._corrupt = True
                if self._pes_len and len(self._pes) >= self._pes_len:
                    au = self._finish()
                    if au:
                        out.append(au)
        return out

    def _continues(self, data: bytes) -> list[AccessUnit] | None:
        """The common datagram in one pass: whole packets of the video PID that only continue the
        open PES (no unit start, no adaptation field, each continuity counter one more than the
        last) and do not complete it before the last one. Appends their payloads and returns what
        :meth:`feed` returns; None for anything else, which takes the packet-by-packet path (the
        same result for these datagrams, tests/test_video.py)."""
        n, rem = divmod(len(data), 188)
        pid = self.video_pid
        if rem or not n or self._carry or self._pes is None or pid is None or self._cc is None:
            return None
        if data[0::188] != b"\x47" * n or data[1::188] != bytes([pid >> 8]) * n \
                or data[2::188] != bytes([pid & 0xFF]) * n:
            return None
        cc = self._cc
        if data[3::188] != bytes(0x10 | ((cc + 1 + i) & 0xF) for i in range(n)):
            return None
        if self._pes_len and len(self._pes) + 184 * (n - 1) >= self._pes_len:
            return None   # it would complete before its last packet
        self._pes += b"".join([data[k + 4:k + 188] for k in range(0, 188 * n, 188)])
        self._cc = (cc + n) & 0xF
        self._cc_seen = True
        if self._pes_len and len(self._pes) > self._pes_len:
            self._corrupt = True
        if self._pes_len and len(self._pes) >= self._pes_len:
            au = self._finish()
            return [au] if au else []
        return []

    def flush(self) -> list[AccessUnit]:
        """Emit a pending PES of unknown length (the sender has been quiet long enough that the
        frame is taken as complete: ``TS_UNBOUNDED_QUIET_S`` in link/video/source.py)."""
        au = self._finish()
        return [au] if au else []

    def reset(self) -> None:
        self._pes, self._cc, self._corrupt, self._after_gap = None, None, False, False
        self._stray = self._cc_seen = False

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
                if self.pmt_pid is None:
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
            if len(self.stream_types) < 16:
                self.stream_types[pid] = stream_type
            if stream_type == 0x1B:  # H.264
                if self.video_pid is None:  # pinned: a later PMT cannot move the stream to another PID
                    self.video_pid = pid
                    self.reset()
                return
            k += 5 + (((sec[k + 3] & 0x0F) << 8) | sec[k + 4])



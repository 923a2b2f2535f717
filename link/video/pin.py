"""Pin a UDP video source to one sender's stream.

A UDP port takes datagrams from anyone. The stream first seen is pinned: RTP by (source
address, SSRC) (RFC 3550 section 8: the SSRC names the source; a restarted sender gets a new
one), MPEG-TS by source address (the demuxer then pins the video PID of its PMT). Datagrams of
any other stream are counted as foreign and dropped before they reach the depacketizer, so they
can neither end the pinned stream's access units nor touch its timestamps.

A stream is a candidate until it proves to be one: RTP needs ``confirm_packets`` packets of
one SSRC with consecutive sequence numbers (random datagrams never do that), MPEG-TS a datagram
of 188-byte packets that all start with the sync byte (``ts.looks_like_ts``). A candidate
replaces the pinned
stream only after the pinned one has been silent for ``relock_s`` (a camera restart), or for
``relock_same_address_s`` when it comes from the pinned stream's own address with a new SSRC
(an encoder restarted on the same socket); its most recent packets are kept meanwhile and
handed over at the switch, so no key frame is lost.
"""
from __future__ import annotations

from collections import OrderedDict, deque

from link.video.rtp import rtp_header
from link.video.ts import looks_like_ts


class _Candidate:
    __slots__ = ("seq", "run", "last_seen", "buffer")

    def __init__(self, keep: int) -> None:
        self.seq: int | None = None
        self.run = 0
        self.last_seen = 0.0
        self.buffer: deque[tuple[bytes, float]] = deque(maxlen=keep)  # (datagram, arrival)


class StreamPin:
    """``admit(data, addr, now)`` -> ([(datagram, arrival), ...] to demux, relocked). See the module docstring.

    kind: "rtp" or "udp" (MPEG-TS); payload_type: the RTP payload type to accept (None: any).
    Counters: ``foreign`` (datagrams dropped as another stream's), ``relocks``; ``pinned`` is
    the pinned stream's key, ``describe()`` names it.
    """

    def __init__(self, kind: str, payload_type: int | None = None, relock_s: float = 1.0, confirm_packets: int = 3,
                 keep_packets: int = 64, max_candidates: int = 8, relock_same_address_s: float = 0.15) -> None:
        self.kind = kind
        self.payload_type = payload_type
        self.relock_s = float(relock_s)
        self.relock_same_address_s = min(float(relock_same_address_s), self.relock_s)
        self.confirm_packets = int(confirm_packets)
        self.keep_packets = int(keep_packets)
        self.max_candidates = int(max_candidates)
        self.pinned: tuple | None = None
        self._pinned_seen = 0.0
        self._cands: OrderedDict[tuple, _Candidate] = OrderedDict()
        self.foreign = 0
        self.relocks = 0

    def _key(self, data: bytes, addr) -> tuple[tuple | None, int | None]:
        """(stream key, RTP sequence number) of a datagram that may start a stream, (None, None) otherwise."""
        if self.kind == "rtp":
            h = rtp_header(data)
            if h is None or (self.payload_type is not None and h[0] != self.payload_type):
                return None, None
            return (addr, h[3]), h[1]
        return ((addr,), None) if looks_like_ts(data) else (None, None)

    def _of_pinned(self, data: bytes, addr) -> bool:
        if self.kind == "rtp":
            h = rtp_header(data)
            if self.pinned is None:
                return False
            # a malformed datagram from the pinned address goes on to be counted as a bad packet
            return addr == self.pinned[0] and (h is None or h[3] == self.pinned[1])
        return (addr,) == self.pinned

    def admit(self, data: bytes, addr, now: float) -> tuple[list[tuple[bytes, float]], bool]:
        if self.kind == "rtp" and len(data) >= 8 and data[0] >> 6 == 2 and 72 <= data[1] & 0x7F <= 76:
            return [], False  # RTCP multiplexed on the RTP port (RFC 5761 section 4): not video, not foreign
        if self.pinned is not None and self._of_pinned(data, addr):
            self._pinned_seen = now
            return [(data, now)], False
        key, seq = self._key(data, addr)
        if key is None:
            self.foreign += 1
            return [], False
        cand = self._cands.get(key)
        if cand is None:
            if len(self._cands) >= self.max_candidates:
                _, old = self._cands.popitem(last=False)  # the least recently heard
                del old
            cand = self._cands[key] = _Candidate(self.keep_packets)
        else:
            self._cands.move_to_end(key)
        if seq is None:
            cand.run = self.confirm_packets
        elif cand.seq is not None and seq == (cand.seq + 1) & 0xFFFF:
            cand.run += 1
        else:
            cand.run = 1
        cand.seq, cand.last_seen = seq, now
        cand.buffer.append((data, now))
        if self.pinned is None:
            pinned_silent = True
        else:
            same = self.kind == "rtp" and key[0] == self.pinned[0]
            pinned_silent = now - self._pinned_seen >= (self.relock_same_address_s if same else self.relock_s)
        if cand.run >= self.confirm_packets and pinned_silent:
            relocked = self.pinned is not None
            self.relocks += relocked
            self.pinned, self._pinned_seen = key, now
            del self._cands[key]
            out = list(cand.buffer)
            self.foreign -= len(out) - 1  # the candidate's earlier packets were counted when held
            return out, relocked
        self.foreign += 1
        return [], False

    def describe(self, key: tuple | None = None) -> str:
        key = self.pinned if key is None else key
        if key is None:
            return "none"
        host, port = key[0][:2]
        return f"{host}:{port} SSRC 0x{key[1]:08x}" if self.kind == "rtp" else f"{host}:{port}"

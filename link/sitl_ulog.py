"""A PX4 SITL's exact truth from its own ULog, read while the log is written.

PX4's SIH simulator (src/modules/simulation/simulator_sih/sih.cpp) publishes its state as
``vehicle_local_position_groundtruth`` (x, y, z in m NED from SIH's origin, vx..vz, ax..az, heading)
and ``vehicle_attitude_groundtruth`` (q[4], w x y z, body to NED), stamped with ``timestamp_sample``,
PX4's boot clock in us. The SITL's logger takes them every 20 ms and 10 ms, and EKF2's
``vehicle_local_position`` at every sample (src/modules/logger/logged_topics.cpp, ``add_topic``
under CONFIG_ARCH_BOARD_PX4_SITL), into ``log/YYYY-MM-DD/HH_MM_SS.ulg`` in the SITL's working
directory. It copies the topics to its buffer every 3.5 ms (src/modules/logger/logger.cpp
``log_interval``) and its writer thread writes the buffer out once it holds 4 kB
(src/modules/logger/log_writer_file.cpp ``LogWriterFile::run``, ``_min_write_chunk``): every 21 ms
at the ~200 kB/s of a SIH quadx. Followed with ``poll_s`` 0.02, a sample arrives 20 ms (median),
35 ms (95 %), at most 50 ms later than the quickest one (measured on a SIH quadx built here).

The format (https://docs.px4.io/main/en/dev_log/ulog_file_format.html, src/modules/logger/messages.h;
pyulog's core.py is the reference reader): a 16-byte header, then messages of uint16 size, uint8 type
and payload: 'F' defines a type, 'A' binds a msg_id to a topic's instance (multi_id), 'D' is a msg_id
and the struct packed little-endian, 'S' (sync, every 0.5 s: ``Logger::run``) marks a new start.
"""
from __future__ import annotations

import struct
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from link.sitl_log import LogFollower

MAGIC = b"ULog\x01\x12\x35"
SYNC = b"\x2f\x73\x13\x20\x25\x0c\xbb\x12"
HEAD = struct.Struct("<HB")
#: ULog's basic types as struct codes (also numpy type codes); char is int8, as pyulog reads it.
BASIC = {"int8_t": "b", "uint8_t": "B", "int16_t": "h", "uint16_t": "H", "int32_t": "i", "uint32_t": "I",
         "int64_t": "q", "uint64_t": "Q", "float": "f", "double": "d", "bool": "?", "char": "b"}
#: Longer messages are corruption (pyulog's bound for unknown types; PX4's largest is a 1.3 kB format).
MAX_MSG = 10000
SYNC_TYPE = ord("S")
FIXED = {SYNC_TYPE: len(SYNC), ord("O"): 2, ord("R"): 2}   # the sizes of sync, dropout and remove
Message = tuple[str, int, dict]


class ULogParser:
    """Incremental ULog parser: ``feed(bytes)`` returns the data messages of the wanted ``topics``
    completed by them, as (topic, multi_id, {field: value}), the fields named as pyulog names them
    (arrays ``q[0]``..``q[3]``, nested types ``outer.inner``) but for ``_padding*``, left out. Data
    of other topics are skipped by their size, and so are messages of an unknown type or msg_id
    (counted in ``unknown``). A size that makes no sense (0, over MAX_MSG, not its type's) or sync
    bytes inside another message are corruption: the bytes up to the next sync are skipped (counted
    in ``skipped``). ``dropouts`` sums the logger's dropouts (ms). Only a header that is not ULog's
    raises (ValueError). Appended data (flag bits) are not followed."""

    def __init__(self, topics: Iterable[str]):
        self.topics = set(topics)
        self.formats: dict[str, list[tuple[str, int, str]]] = {}
        self.fields: dict[str, list[tuple[str, str]]] = {}   # wanted topic -> [(key, struct code)]
        self._subs: dict[int, tuple[int, int, tuple[str, int, struct.Struct, list[str]] | None]] = {}
        self._buf = bytearray()
        self._started = self._lost = False
        self.version = self.start_us = 0
        self.messages = self.skipped = self.unknown = self.dropouts = 0

    def feed(self, data: bytes) -> list[Message]:
        buf = self._buf
        buf += data
        if not self._started:
            k = min(len(buf), len(MAGIC))
            if buf[:k] != MAGIC[:k]:
                raise ValueError(f"not a ULog file: it starts with {bytes(buf[:16])!r}, not {MAGIC!r}")
            if len(buf) < 16:
                return []
            self.version, self.start_us, self._started = buf[7], struct.unpack_from("<Q", buf, 8)[0], True
            del buf[:16]
        out: list[Message] = []
        i, n = 0, len(buf)
        while True:
            if self._lost:
                j = buf.find(SYNC, i)
                if j < 0:   # keep what may be the start of one
                    self.skipped += max(0, n - len(SYNC) + 1 - i)
                    i = max(i, n - len(SYNC) + 1)
                    break
                self.skipped += j - i
                i, self._lost = j + len(SYNC), False
                self.messages += 1
                continue
            if n - i < 3:
                break
            size, typ = HEAD.unpack_from(buf, i)
            p = buf[i + 3:i + 3 + size]   # a sync inside another message: that message's size was wrong
            sane = typ != 0 and 0 < size <= MAX_MSG and FIXED.get(typ, size) == size
            sane = sane and (typ == SYNC_TYPE or SYNC not in p)
            if sane and n - i < 3 + size:
                break
            if sane and self._message(chr(typ), p, out):
                i, self.messages = i + 3 + size, self.messages + 1
            else:
                i, self._lost, self.skipped = i + 1, True, self.skipped + 1
        del buf[:i]
        return out

    def _message(self, typ: str, p: bytearray, out: list[Message]) -> bool:
        """Handles one message; False if its bytes are not what its type says (corruption)."""
        if typ == "D":
            return len(p) >= 2 and self._data(p, out)
        if typ == "F":
            return self._format(p.decode("utf-8", "replace"))
        if typ == "A":
            return len(p) >= 4 and self._add(p[0], int.from_bytes(p[1:3], "little"), p[3:].decode("utf-8", "replace"))
        if typ == "R":
            self._subs.pop(int.from_bytes(p, "little"), None)
        elif typ == "O":
            self.dropouts += int.from_bytes(p, "little")
        elif typ == "S":
            return p == SYNC
        else:
            self.unknown += typ not in "BIMPQLC"
        return True

    def _data(self, p: bytearray, out: list[Message]) -> bool:
        sub = self._subs.get(int.from_bytes(p[:2], "little"))
        if sub is None:
            self.unknown += 1
            return True
        lo, hi, want = sub
        ok = lo <= len(p) - 2 <= hi
        if ok and want is not None:
            name, multi, st, keys = want
            out.append((name, multi, dict(zip(keys, st.unpack_from(p, 2)))))
        return ok

    def _format(self, text: str) -> bool:
        name, colon, body = text.rstrip("\x00").partition(":")
        fields = []
        for f in filter(None, body.split(";")):
            typ, _, fname = f.partition(" ")
            typ, bracket, count = typ.partition("[")
            count = count.removesuffix("]") if bracket else "0"
            if not colon or not fname or not count.isdecimal() or int(count) > MAX_MSG:
                return False
            fields.append((typ, int(count), fname))
        self.formats[name] = fields
        return True

    def _leaves(self, typ: str, prefix: str, depth: int = 0) -> list[tuple[str, str]]:
        """The flat fields of type ``typ`` as (key, struct code)."""
        if depth > 8:
            raise ValueError("types nested too deep")
        out: list[tuple[str, str]] = []
        for ftyp, count, fname in self.formats[typ]:
            names = [f"{prefix}{fname}[{k}]" for k in range(count)] if count else [prefix + fname]
            for key in names:
                if ftyp not in BASIC:
                    out += self._leaves(ftyp, key + ".", depth + 1)
                else:   # padding as pad bytes, which are not in the dict
                    code = BASIC[ftyp]
                    out.append((key, "x" * struct.calcsize(code) if fname.startswith("_padding") else code))
                if len(out) > MAX_MSG:
                    raise ValueError("type larger than a message")
        return out

    def _add(self, multi: int, msg_id: int, name: str) -> bool:
        try:
            leaves = self._leaves(name, "")
        except (KeyError, ValueError):   # data of an undefined type: skipped as unknown
            self._subs.pop(msg_id, None)
            return True
        hi = struct.calcsize("<" + "".join(c for _, c in leaves))
        while leaves and leaves[-1][1].startswith("x"):   # the writer may leave trailing padding out
            leaves.pop()
        st = struct.Struct("<" + "".join(c for _, c in leaves))
        if name in self.topics:
            self.fields[name] = [(k, c) for k, c in leaves if c[0] != "x"]
        want = (name, multi, st, [k for k, _ in self.fields[name]]) if name in self.topics else None
        self._subs[msg_id] = (st.size, hi, want)
        return True


class ULogFollower(LogFollower):
    """Follows the newest ``*.ulg`` under ``log_dir`` (in its dated folders) modified since ``since``
    (wall time), and hands every message of ``topics`` in it to ``sink(topic, multi_id, fields)``."""

    def __init__(self, log_dir: Path, sink: Callable[[str, int, dict], None], topics: Iterable[str],
                 since: float | None = None, poll_s: float = 0.02):
        super().__init__(log_dir, ULogParser(topics), "*.ulg", recursive=True, since=since, poll_s=poll_s,
                         name="sitl-ulog")
        self.sink = sink

    def _deliver(self, item) -> None:
        name, multi, d = item
        self.last_t = d.get("timestamp_sample", d.get("timestamp", 0)) * 1e-6
        self.sink(name, multi, d)


def read_ulog(path, topics: Iterable[str]) -> dict[str, dict[str, np.ndarray]]:
    """The wanted topics of a finished log as columns in their own types, keyed by the topic's
    name for instance (multi_id) 0 and ``name/1``, ``name/2``... for the others."""
    parser = ULogParser(topics)
    rows: dict[str, list[dict]] = {}
    for name, multi, d in parser.feed(Path(path).read_bytes()):
        rows.setdefault(f"{name}/{multi}" if multi else name, []).append(d)
    return {key: {k: np.array([r[k] for r in rs], dtype=c) for k, c in parser.fields[key.split("/")[0]]}
            for key, rs in rows.items()}

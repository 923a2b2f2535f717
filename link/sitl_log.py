"""The SITL's exact truth: SIM2 from its own dataflash log, read while the log is written.

SIM_STATE, the truth the SITL sends over MAVLink, comes in steps of 1.11 cm (link/sitl.py
``TruthTrack``); rebuilt from its velocity it is still 5-7 mm off in each horizontal axis
(measured against SIM2 over the f6 flights of docs/setup-ardupilot.md section 9). The SITL
also logs its exact state: SIM2 (libraries/SITL/SIM_Aircraft.cpp ``Aircraft::update_dynamics``),
the position from home as doubles and the velocity, at every scheduler tick (400 Hz for
ArduCopter), stamped with the SITL's ``AP_HAL::micros64()``, the clock ``time_boot_ms`` counts.
The log is ``logs/NNNNNNNN.BIN`` in the SITL's working directory; its file backend writes in
chunks of 4 kB, or whatever it holds every 2 s (libraries/AP_Logger/AP_Logger_File.cpp
``AP_Logger_File::io_timer``), so SIM2 arrives here 0.1-0.2 s after the state it records.
``TruthTrack`` carries it forward over that time with SIM_STATE's velocity.

The dataflash format (libraries/AP_Logger/LogStructure.h): each message is 0xA3 0x95, a type
byte and its fields packed little-endian; FMT (type 128) messages define each type's length,
name and field format (pymavlink.DFReader ``FORMAT_TO_STRUCT``).
"""
from __future__ import annotations

import struct
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

HEAD = b"\xa3\x95"
FMT_TYPE = 128
FMT_STRUCT = struct.Struct("<BB4s16s64s")   # type, length, name, format, columns


def _struct_of(fmt: str) -> struct.Struct:
    from pymavlink.DFReader import FORMAT_TO_STRUCT

    return struct.Struct("<" + "".join(FORMAT_TO_STRUCT[c][0] for c in fmt))


class DataflashParser:
    """Incremental dataflash parser: ``feed(bytes)`` returns the SIM2 messages completed by
    them as (t_s, (pn, pe, pd), (vn, ve, vd)) on the SITL's clock. Bytes that are not a known
    message are skipped to the next header (counted in ``skipped``)."""

    def __init__(self, want: str = "SIM2"):
        self.want = want
        self.lengths: dict[int, int] = {FMT_TYPE: 3 + FMT_STRUCT.size}
        self._want_type: int | None = None
        self._want: tuple[struct.Struct, list[str]] | None = None
        self._buf = bytearray()
        self.skipped = 0
        self.messages = 0

    def feed(self, data: bytes) -> list[tuple[float, tuple, tuple]]:
        buf = self._buf
        buf += data
        out = []
        i = 0
        n = len(buf)
        while n - i >= 3:
            if buf[i] != 0xA3 or buf[i + 1] != 0x95:
                j = buf.find(HEAD, i + 1)
                if j < 0:
                    self.skipped += n - i - 1
                    i = n - 1
                    break
                self.skipped += j - i
                i = j
                continue
            typ = buf[i + 2]
            length = self.lengths.get(typ)
            if length is None or length < 3:
                self.skipped += 1
                i += 1
                continue
            if n - i < length:
                break
            body = bytes(buf[i + 3:i + length])
            i += length
            self.messages += 1
            if typ == FMT_TYPE:
                t, ln, name, fmt, cols = FMT_STRUCT.unpack(body)
                self.lengths[t] = ln
                nm = name.rstrip(b"\x00").decode("ascii", "replace")
                if nm == self.want:
                    s = _struct_of(fmt.rstrip(b"\x00").decode("ascii"))
                    if s.size == ln - 3:
                        self._want_type = t
                        self._want = (s, cols.rstrip(b"\x00").decode("ascii").split(","))
            elif typ == self._want_type and self._want is not None:
                s, cols = self._want
                d = dict(zip(cols, s.unpack(body)))
                out.append((d["TimeUS"] * 1e-6, (d["PN"], d["PE"], d["PD"]), (d["VN"], d["VE"], d["VD"])))
        del buf[:i]
        return out


class LogFollower:
    """Follows the newest log file matching ``pattern`` under ``log_dir`` (``recursive``: in its
    sub-folders too) modified since ``since`` (wall time), feeding what is appended to it to
    ``parser.feed`` as it is written, and each item the parser returns to :meth:`_deliver`. A
    thread of its own; an exception in it ends the following and is kept in ``error`` (the flight
    goes on without the log's truth; the report says so). Subclasses: :class:`SimLogFollower`
    here, link/sitl_ulog.py ``ULogFollower``."""

    def __init__(self, log_dir: Path, parser, pattern: str, recursive: bool = False, since: float | None = None,
                 poll_s: float = 0.02, name: str = "sitl-log"):
        self.log_dir = Path(log_dir)
        self.parser = parser
        self.pattern, self.recursive = pattern, bool(recursive)
        self.since = time.time() - 1.0 if since is None else float(since)
        self.poll_s = float(poll_s)
        self.path: Path | None = None
        self.samples = 0
        self.last_t: float | None = None
        self.error: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)

    def start(self):
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)

    def _deliver(self, item) -> None:
        raise NotImplementedError

    def _find(self) -> Path | None:
        try:
            found = self.log_dir.rglob(self.pattern) if self.recursive else self.log_dir.glob(self.pattern)
            cands = [(m, p) for p in found if (m := p.stat().st_mtime) >= self.since]
        except OSError:
            return None
        return max(cands)[1] if cands else None

    def _loop(self) -> None:
        f = None
        try:
            while not self._stop.is_set():
                if f is None:
                    self.path = self._find()
                    if self.path is None:
                        self._stop.wait(0.2)
                        continue
                    f = open(self.path, "rb")
                data = f.read(1 << 20)   # in pieces, for stop() to stay quick on a long log
                if not data:
                    self._stop.wait(self.poll_s)
                    continue
                for item in self.parser.feed(data):
                    self.samples += 1
                    self._deliver(item)
        except Exception as e:
            self.error = f"{self.path}: {type(e).__name__}: {e}"
        finally:
            if f is not None:
                f.close()


class SimLogFollower(LogFollower):
    """Follows the newest ``*.BIN`` in ``log_dir`` written since ``since`` (wall time), and
    hands every SIM2 in it to ``sink(t, p, v)`` as it is written."""

    def __init__(self, log_dir: Path, sink: Callable[[float, tuple, tuple], None], since: float | None = None,
                 poll_s: float = 0.02):
        super().__init__(log_dir, DataflashParser(), "*.BIN", since=since, poll_s=poll_s)
        self.sink = sink

    def _deliver(self, item) -> None:
        t, p, v = item
        self.last_t = t
        self.sink(t, p, v)


def read_sim2(path) -> np.ndarray:
    """Every SIM2 of a finished log: (n, 7) rows of t (SITL s), N, E, D (m from home), vN, vE, vD."""
    rows = [(t, *p, *v) for t, p, v in DataflashParser().feed(Path(path).read_bytes())]
    return np.array(rows, dtype=float).reshape(-1, 7)

"""pymavlink, contained: its dialect (MAVLink 2, chosen by an environment variable at import time),
the connection-string grammar, signing keys, frame sizes, and what every capability of the link
shares (errors, counters, events).

Only the modules of this package import pymavlink, and only through this one.
"""
from __future__ import annotations

import logging
import os
import socket
import sys
import threading
from collections.abc import Callable
from pathlib import Path

os.environ["MAVLINK20"] = "1"  # before mavutil: covariance/reset_counter are MAVLink 2 extensions


def _import_mavutil():
    """pymavlink's mavutil without the dialects the link never uses. At import it loads the
    dialect named by MAVLINK_DIALECT ("all" when unset: every message of every dialect) and,
    for PyInstaller's sake, the MAVLink 1 "all" dialect; the connection is then opened on
    ``common`` (``Transport.open``). Unset, MAVLINK_DIALECT becomes ``common``, and the MAVLink 1
    import fails into mavutil's own ``except`` (a ``None`` entry in ``sys.modules``, removed after).
    Both are most of pymavlink's import time, which a service restarted in flight waits through
    (docs/service.md, "Start-up time")."""
    os.environ.setdefault("MAVLINK_DIALECT", "common")
    v1_all = "pymavlink.dialects.v10.all"
    skip_v1 = v1_all not in sys.modules
    if skip_v1:
        sys.modules[v1_all] = None   # type: ignore[assignment]
    try:
        from pymavlink import mavutil as mod
    finally:
        if skip_v1 and sys.modules.get(v1_all, 0) is None:
            del sys.modules[v1_all]
    return mod


mavutil = _import_mavutil()
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

log = logging.getLogger("link.mavlink")

COMP_ID_VIO = mavlink2.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY  # 197
MAVLINK2_OVERHEAD = 12         # header 10 + checksum 2
SIGNATURE_LEN = 13             # link id 1 + timestamp 6 + signature 6

__all__ = ["COMP_ID_VIO", "MAVLINK2_OVERHEAD", "SIGNATURE_LEN", "Counters", "Events", "MavlinkError",
           "load_signing_key", "log", "message_bytes", "mavlink2", "mavutil", "parse_destination",
           "parse_url", "payload_bytes"]


class MavlinkError(Exception):
    """Configuration error of the MAVLink link (URL, key file, system id)."""


def load_signing_key(path: str | os.PathLike) -> bytes:
    """Read a MAVLink 2 signing key: exactly 32 raw bytes, or 64 hex characters (whitespace ignored)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise MavlinkError(f"signing key file {p}: cannot read ({e.strerror})") from e
    if len(data) == 32:
        return data
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (ValueError, UnicodeDecodeError):
            pass
    raise MavlinkError(f"signing key file {p}: expected exactly 32 raw bytes or 64 hex characters, "
                       f"got {len(data)} bytes")


def parse_url(url: str) -> tuple[str, dict]:
    """Check a connection string and return (pymavlink device, kwargs).

    Accepted: ``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``tcpin:HOST:PORT``,
    and serial devices ``/dev/ttyX:BAUD`` or ``serial:/dev/ttyX:BAUD`` (``,BAUD`` also accepted).
    """
    if not isinstance(url, str) or not url:
        raise MavlinkError(f"MAVLink url: expected a string such as 'udpin:127.0.0.1:14550', got {url!r}")
    scheme, _, rest = url.partition(":")
    if scheme in ("udpin", "udpout", "tcp", "tcpin"):
        host, _, port = rest.rpartition(":")
        if not host or not port.isdigit() or not 0 <= int(port) < 65536:
            raise MavlinkError(f"MAVLink url {url!r}: expected {scheme}:HOST:PORT")
        return f"{scheme}:{host}:{int(port)}", {}
    dev = rest if scheme == "serial" else url
    for sep in (":", ","):
        path, s, baud = dev.rpartition(sep)
        if s and baud.isdigit() and path:
            return path, {"baud": int(baud)}
    raise MavlinkError(f"MAVLink url {url!r}: expected udpin:/udpout:/tcp:/tcpin:HOST:PORT "
                       "or a serial device with a baud rate, e.g. /dev/ttyACM0:921600")


def parse_destination(text: str) -> tuple[str, int]:
    """``HOST:PORT`` of an extra UDP destination (an IPv4 address: nothing is resolved per packet)."""
    host, _, port = str(text).rpartition(":")
    try:
        socket.inet_aton(host)
        ok = port.isdigit() and 0 < int(port) < 65536 and host.count(".") == 3
    except OSError:
        ok = False
    if not ok:
        raise MavlinkError(f"MAVLink destination {text!r}: expected IPV4:PORT, e.g. 127.0.0.1:14551")
    return host, int(port)


def payload_bytes(name: str) -> int:
    """Full payload of a MAVLink 2 message in bytes, extensions included (pymavlink's unpacker size)."""
    msg_id = getattr(mavlink2, f"MAVLINK_MSG_ID_{name}", None)
    if msg_id is None:
        raise MavlinkError(f"MAVLink message {name!r}: not in the common dialect")
    return mavlink2.mavlink_map[msg_id].unpacker.size


def message_bytes(name: str) -> int:
    """Bytes of one MAVLink 2 frame of this message at full payload (unsigned): header 10 + CRC 2."""
    return payload_bytes(name) + MAVLINK2_OVERHEAD


class Counters:
    """A capability's own counters: the names given, all 0, counted under a lock (the I/O thread
    counts, the status reads from another thread)."""

    def __init__(self, *names: str):
        self._lock = threading.Lock()
        self._values = dict.fromkeys(names, 0)

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            if name not in self._values:
                raise KeyError(f"counter {name!r}: not one of {sorted(self._values)}")
            self._values[name] += n

    def __getitem__(self, name: str) -> int:
        return self._values[name]

    def as_dict(self) -> dict[str, int]:
        with self._lock:
            return dict(self._values)


class Events:
    """What the link says: logged, and passed to ``on_event`` (a faulty callback never reaches the
    I/O thread); a warning that may repeat at the packet rate is said once."""

    def __init__(self, on_event: Callable[[str], None] | None = None):
        self.on_event = on_event
        self._said: set[str] = set()

    def say(self, text: str, level: int = logging.INFO) -> None:
        log.log(level, "mavlink: %s", text)
        if self.on_event is not None:
            try:
                self.on_event(text)
            except Exception:  # a faulty callback must not kill the I/O thread
                log.exception("on_event callback failed")

    def once(self, key: str, text: str) -> None:
        """A warning for an event that may repeat at the packet rate: logged the first time only."""
        if self.first(key):
            self.say(text + " (counted from now on, logged once)", logging.WARNING)

    def first(self, key: str) -> bool:
        """True the first time ``key`` is asked for."""
        if key in self._said:
            return False
        self._said.add(key)
        return True


def call(cb, *args) -> None:
    """A user callback; its exception is logged, never raised into the I/O thread."""
    if cb is not None:
        try:
            cb(*args)
        except Exception:
            log.exception("mavlink callback failed")

"""Transport: the pymavlink connection (UDP, TCP, serial), MAVLink 2 signing, where frames go, and
the receive path up to decoded MAVLink 2 frames (bad CRC, unsigned, forged, replayed, MAVLink 1
and unknown frames counted and dropped here).

pymavlink connections are not thread-safe: one I/O thread owns this object.
"""
from __future__ import annotations

import functools
import hashlib
import hmac
import logging
import select
import socket
import struct
import time
from collections.abc import Callable
from typing import Any

from link.mavlink.vehicle import Vehicle
from link.mavlink.wire import Counters, Events, MavlinkError, call, mavlink2, mavutil

RECV_TIMEOUT_S = 0.02          # every receive waits at most this long
RECV_BURST = 64                # UDP datagrams read per loop turn at most
MAVLINK1_NOTICE_FRAMES = 5     # MAVLink 1 frames and not one MAVLink 2 frame: say so
MAVLINK1_ADVICE = ("vehicle speaks MAVLink 1 only; TagNav needs MAVLink 2: set SERIALn_PROTOCOL=2 "
                   "(ArduPilot) or MAV_PROTO_VER=2 (PX4)")
_SIGN_TS = struct.Struct("<IH")


def _check_signature_first(mav, msgbuf, srcSystem: int, srcComponent: int, note: Callable[[str], None]) -> bool:
    """pymavlink's ``MAVLink.check_signature`` with the order fixed: HMAC first, timestamp second.

    pymavlink (dialects/v20 ``MAVLink.check_signature``) stores a frame's signing timestamp
    for its (link id, system, component) stream *before* comparing the signature, so one
    forged frame with a timestamp near 2^48 makes every later genuine frame "old". Here
    nothing about the stream changes unless the SHA-256 signature (MAVLink 2 signing
    spec: first 6 bytes of sha256(key + frame without the signature)) is right.
    """
    s = mav.signing
    digest = hashlib.sha256(s.secret_key + bytes(msgbuf[:-6])).digest()[:6]
    if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
        note("bad_signature")
        return False
    tlow, thigh = _SIGN_TS.unpack(bytes(msgbuf[-12:-6]))
    timestamp = tlow + (thigh << 32)
    stream = (msgbuf[-13], srcSystem, srcComponent)
    last = s.stream_timestamps.get(stream)
    # the same replay rules as pymavlink: a known stream must move forward, a new one may
    # be at most a minute behind our own timestamp (10 us units)
    if (last is not None and timestamp <= last) or (last is None and timestamp + 6_000_000 < s.timestamp):
        note("replayed")
        return False
    s.stream_timestamps[stream] = timestamp
    s.timestamp = max(s.timestamp, timestamp)
    return True


class Transport:
    """One connection; :meth:`receive` hands every valid MAVLink 2 frame to ``on_frame(msg, addr)``
    (``addr``: the UDP source, None on TCP and serial); :meth:`send` counts what leaves.

    Outputs go only to the vehicle's address and to configured destinations, never to whoever
    sent a datagram (pymavlink's udpin mode would answer every sender).
    """

    COUNTERS = ("rx_bytes", "rx_datagrams", "rx_messages", "rx_bad_crc", "rx_malformed", "rx_unknown",
                "rx_mavlink1", "rx_unsigned_rejected", "rx_bad_signature", "rx_replayed",
                "tx_messages", "tx_errors")

    def __init__(self, events: Events, device: str, kwargs: dict, url: str, vehicle: Vehicle,
                 destinations: list[tuple[str, int]], key: bytes | None = None, link_id: int = 0,
                 on_raw: Callable[[bytes], None] | None = None):
        self.events, self.device, self.kwargs, self.url = events, device, kwargs, url
        self.vehicle = vehicle
        self.destinations = destinations
        self.key, self.link_id = key, int(link_id)
        self.on_raw = on_raw  # every datagram / serial read as received, before parsing (recordings)
        self.counters = Counters(*self.COUNTERS)
        self.udp = device.startswith("udp")
        self.conn: Any = None                  # pymavlink's connection (untyped)
        self._udpout_addr: tuple[str, int] | None = None
        self._only: tuple[str, int] | None = None   # send_to's one address
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._sig_reason: str | None = None
        self.protocol_warning: str | None = None
        self.last_error: str | None = None

    def open(self, source_system: int, source_component: int) -> None:
        try:
            conn = mavutil.mavlink_connection(self.device, source_system=source_system,
                                              source_component=source_component,
                                              dialect="common", autoreconnect=True, **self.kwargs)
        except Exception as e:  # pymavlink raises bare OSError/SerialException: name the url
            raise MavlinkError(f"MAVLink url {self.url!r}: cannot open ({e})") from e
        if not isinstance(conn.mav, mavlink2.MAVLink):
            conn.close()
            raise MavlinkError("pymavlink did not load the MAVLink 2 common dialect")
        conn.mav.robust_parsing = True
        if self.key is not None:
            conn.setup_signing(self.key, sign_outgoing=True, allow_unsigned_callback=lambda m, i: False,
                               link_id=self.link_id)
            conn.mav.check_signature = functools.partial(_check_signature_first, conn.mav,
                                                         note=self._note_signature)
        if self.udp:
            # pymavlink's mavudp (mavutil.py) in udpin mode adds every datagram's source to
            # `clients` forever and write() sends to all of them: any sender would receive the
            # estimates, and thousands of senders delay them. Replace the write path: frames go
            # to the vehicle's address and to the configured destinations only.
            conn.write = self._udp_write
            if not conn.udp_server:
                self._udpout_addr = conn.destination_addr
        self.conn = conn
        # queued output wakes the I/O thread out of its receive wait: an estimate leaves at once,
        # not up to RECV_TIMEOUT_S later (it is checked against max_age_ms as it leaves)
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)

    def close(self) -> None:
        if self.conn is not None:
            try:
                self.conn.close()
            except OSError:
                pass
            self.conn = None
        for s in (self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        self._wake_r = self._wake_w = None

    def wake(self) -> None:
        """Cut the I/O thread's receive wait short (output is waiting)."""
        w = self._wake_w
        if w is not None:
            try:
                w.send(b"\0")
            except OSError:   # full (the thread is behind anyway) or closed by stop()
                pass

    @property
    def port(self) -> int | None:
        """Local port of a UDP/TCP connection (useful with port 0 in tests)."""
        try:
            return self.conn.port.getsockname()[1]
        except (AttributeError, OSError):
            return None

    @property
    def recipients(self) -> list[tuple[str, int]]:
        """Where a UDP link sends: the vehicle's address (or the udpout destination) + configured ones."""
        if not self.udp:
            return []
        first = self._udpout_addr or self.vehicle.address
        out = [first] if first is not None else []
        return out + [d for d in self.destinations if d not in out]

    def send(self, name: str, *args) -> None:
        """``conn.mav.<name>(*args)``, counted; a failure is counted and kept, never raised."""
        try:
            getattr(self.conn.mav, name)(*args)
            self.counters.count("tx_messages")
        except Exception as e:  # OSError, struct.error on out-of-range fields: counted, survived
            self.last_error = f"send {name}: {e}"
            self.counters.count("tx_errors")

    def send_to(self, addr, name: str, *args) -> None:
        """:meth:`send` to one UDP address only (a vehicle not pinned yet is no recipient)."""
        self._only = addr
        try:
            self.send(name, *args)
        finally:
            self._only = None

    def _udp_write(self, buf) -> None:
        for addr in [self._only] if self._only is not None else self.recipients:
            try:
                self.conn.port.sendto(buf, addr)
            except OSError as e:  # ECONNREFUSED from an ICMP of a previous datagram, buffer full
                self.last_error = f"sendto {addr[0]}:{addr[1]}: {e}"

    def _note_signature(self, reason: str) -> None:
        self._sig_reason = reason

    # ------------------------------------------------------------------ receive side
    def receive(self, on_frame: Callable, timeout: float = RECV_TIMEOUT_S) -> None:
        """Wait at most ``timeout`` (RECV_TIMEOUT_S) for bytes, then parse every frame they hold.

        UDP: up to RECV_BURST datagrams per call, so that a flood of junk does not make the
        vehicle's own frames wait one loop turn each behind it.
        """
        conn = self.conn
        if not self.udp:
            try:
                if not conn.select(timeout):
                    return
                data = conn.recv(65535)
            except OSError as e:
                self.last_error = f"recv: {e}"
                time.sleep(RECV_TIMEOUT_S)
                return
            if data:
                self._datagram(data, None, on_frame)
            return
        wake = self._wake_r
        if wake is None:   # closed
            return
        try:
            # straight from the socket: mavudp.recv would add the sender to its recipients
            r, _, _ = select.select([conn.port, wake], [], [], timeout)
        except (OSError, ValueError) as e:
            self.last_error = f"recv: {e}"
            time.sleep(RECV_TIMEOUT_S)
            return
        if wake in r:
            try:
                wake.recv(4096)
            except OSError:
                pass
            if conn.port not in r:
                return   # output waiting: back to the loop, which sends it
        for _ in range(RECV_BURST):
            try:
                data, addr = conn.port.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:   # ECONNREFUSED: an ICMP for an earlier datagram of ours
                self.last_error = f"recv: {e}"
                return
            if data:
                self._datagram(data, addr, on_frame)

    def _datagram(self, data: bytes, addr, on_frame: Callable) -> None:
        if self.on_raw is not None:
            call(self.on_raw, data)
        self.counters.count("rx_bytes", len(data))
        self.counters.count("rx_datagrams")
        mav = self.conn.mav
        self._sig_reason = None
        try:
            msgs = mav.parse_buffer(data) or []
        except Exception as e:  # robust_parsing should catch all; never let a frame kill the link
            msgs = []
            self.counters.count("rx_malformed")
            self.last_error = f"parse: {e!r}"
        if self.udp and mav.buf_len() > 0:
            # A datagram carries whole frames: leftover bytes are a truncated frame, and must
            # not swallow the start of the next datagram.
            self.counters.count("rx_malformed")
            mav.buf, mav.buf_index = bytearray(), 0
            mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        for m in msgs:
            t = self._classify(m)
            if t is not None:
                on_frame(m, t, addr)

    def _classify(self, m) -> str | None:
        """The message type of a valid MAVLink 2 frame; None (counted) for anything else."""
        count = self.counters.count
        t = m.get_type()
        if t == "BAD_DATA":
            reason = getattr(m, "reason", "")
            if reason.startswith("invalid MAVLink CRC"):
                count("rx_bad_crc")
            elif reason == "Invalid signature":
                signed = len(m.data) > 2 and m.data[0] == 0xFD and (m.data[2] & 0x01)
                if not signed:
                    count("rx_unsigned_rejected")
                elif self._sig_reason == "replayed":
                    count("rx_replayed")
                else:
                    count("rx_bad_signature")
            else:
                count("rx_malformed")
            return None
        if t.startswith("UNKNOWN_"):
            count("rx_unknown")
            return None
        if m.get_msgbuf()[0] != 0xFD:
            count("rx_mavlink1")
            c = self.counters
            if (self.protocol_warning is None and c["rx_messages"] == 0
                    and c["rx_mavlink1"] >= MAVLINK1_NOTICE_FRAMES):
                self.protocol_warning = MAVLINK1_ADVICE
                self.events.say(f"{c['rx_mavlink1']} MAVLink 1 frames and no MAVLink 2 frame: {MAVLINK1_ADVICE}",
                                logging.WARNING)
            return None
        count("rx_messages")
        if self.protocol_warning == MAVLINK1_ADVICE:
            self.protocol_warning = None
        return t

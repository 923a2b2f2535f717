"""A minimal pymavlink autopilot for the service-side MAVLink tests (sys 1, comp 1).

Real UDP on 127.0.0.1; everything it does is bounded by timeouts. Its clock is
time.monotonic_ns() + offset_ns, so tests know the true vehicle-clock offset.
"""
from __future__ import annotations

import os
import socket
import threading
import time

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mav2  # noqa: E402

from tests.helpers import free_port  # noqa: E402


#: tests/helpers.free_port under the name the MAVLink tests import it by
free_udp_port = free_port


class PymavlinkAutopilot:
    def __init__(self, port: int, system_id: int = 1, offset_ns: int = 5_000_000_000, key: bytes | None = None,
                 sign_outgoing: bool = True, attitude=(0.1, -0.2, 1.0), rates=(0.01, 0.02, 0.03),
                 v_ned=(1.0, 2.0, -0.5), link_id: int = 1, echo_origin: bool = True):
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=system_id,
                                               source_component=1, dialect="common")
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=sign_outgoing,
                                    allow_unsigned_callback=lambda m, i: False, link_id=link_id)
        self.echo_origin = echo_origin   # answer SET_GPS_GLOBAL_ORIGIN with GPS_GLOBAL_ORIGIN (ArduPilot)
        self.offset_ns = offset_ns
        self.attitude, self.rates, self.v_ned = attitude, rates, v_ned
        self.intervals: dict[int, float] = {}
        self.received: list = []
        self.stream = True
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @property
    def address(self) -> tuple[str, int]:
        """Where its datagrams come from (its socket is bound to the wildcard on the first send)."""
        return "127.0.0.1", self.conn.port.getsockname()[1]

    def clock_ns(self) -> int:
        return time.monotonic_ns() + self.offset_ns

    def start(self):
        self._thread.start()
        return self

    def stop(self):
        self._stop.set()
        self._thread.join(2.0)
        self.conn.close()

    def of_type(self, t: str) -> list:
        return [m for m in list(self.received) if m.get_type() == t]

    def _run(self):
        c = self.conn
        next_hb = 0.0
        last_sent: dict[int, float] = {}
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + 0.5
                c.mav.heartbeat_send(mav2.MAV_TYPE_QUADROTOR, mav2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                                     mav2.MAV_STATE_ACTIVE)
            t_ms = self.clock_ns() // 1_000_000
            for msg_id, interval in list(self.intervals.items()):
                if self.stream and now - last_sent.get(msg_id, 0.0) >= interval:
                    last_sent[msg_id] = now
                    if msg_id == mav2.MAVLINK_MSG_ID_ATTITUDE:
                        c.mav.attitude_send(t_ms, *self.attitude, *self.rates)
                    elif msg_id == mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                        c.mav.local_position_ned_send(t_ms, 0.0, 0.0, 0.0, *self.v_ned)
            m = c.recv_match(blocking=True, timeout=0.005)
            while m is not None:
                self._handle(m)
                m = c.recv_match(blocking=False)

    def _handle(self, m):
        t = m.get_type()
        if t == "BAD_DATA":
            return
        self.received.append(m)
        c = self.conn
        if t == "TIMESYNC" and m.tc1 == 0:
            c.mav.timesync_send(self.clock_ns(), m.ts1)
        elif t == "SET_GPS_GLOBAL_ORIGIN" and self.echo_origin:
            c.mav.gps_global_origin_send(m.latitude, m.longitude, m.altitude, self.clock_ns() // 1000)
        elif t == "COMMAND_LONG" and m.command == mav2.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id = int(m.param1)
            ok = msg_id in (mav2.MAVLINK_MSG_ID_ATTITUDE, mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
            if ok:
                self.intervals[msg_id] = m.param2 / 1e6
            c.mav.command_ack_send(m.command, mav2.MAV_RESULT_ACCEPTED if ok else mav2.MAV_RESULT_UNSUPPORTED,
                                   0, 0, m.get_srcSystem(), m.get_srcComponent())


class RawVehicle:
    """A vehicle made of one plain UDP socket and pymavlink's encoder, driven step by step by a test.

    ``clock_us`` is its boot clock (local monotonic + offset); ``pump()`` answers the link's
    TIMESYNC requests and returns every frame it received. Used to craft exactly the frames an
    attack needs (another clock, impossible telemetry) from the vehicle's own address.
    """

    def __init__(self, port: int, system_id: int = 1, component_id: int = 1, offset_us: int = 5_000_000,
                 key: bytes | None = None, link_id: int = 0, mavlink1: bool = False):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.dest = ("127.0.0.1", port)
        self.enc = mav2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        if key is not None:
            self.enc.signing.secret_key, self.enc.signing.sign_outgoing = key, True
            self.enc.signing.link_id, self.enc.signing.timestamp = link_id, 1
        self.dec = mav2.MAVLink(None)
        self.dec.robust_parsing = True
        self.offset_us = offset_us
        self.mavlink1 = mavlink1
        self.received: list = []

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def clock_us(self) -> int:
        return time.monotonic_ns() // 1000 + self.offset_us

    def send(self, msg) -> None:
        self.sock.sendto(bytes(msg.pack(self.enc, force_mavlink1=self.mavlink1)), self.dest)

    def heartbeat(self, autopilot=mav2.MAV_AUTOPILOT_ARDUPILOTMEGA) -> None:
        self.send(self.enc.heartbeat_encode(mav2.MAV_TYPE_QUADROTOR, autopilot, 0, 0, mav2.MAV_STATE_ACTIVE))

    def twist(self, v_ned=(1.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0), t_us: int | None = None) -> None:
        """ATTITUDE (level, facing north) + LOCAL_POSITION_NED at ``t_us`` (default: now)."""
        t_ms = (self.clock_us() if t_us is None else t_us) // 1000
        self.send(self.enc.attitude_encode(t_ms, 0.0, 0.0, 0.0, *rates))
        self.send(self.enc.local_position_ned_encode(t_ms, 0.0, 0.0, 0.0, *v_ned))

    def pump(self, seconds: float = 0.0, answer_timesync: bool = True, tc1_offset_us=0) -> list:
        """Receive for ``seconds`` (at least one read), answering TIMESYNC requests on our clock
        (+ ``tc1_offset_us``: a number, or a callable asked once per answer)."""
        got, t_end = [], time.monotonic() + seconds
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except (TimeoutError, socket.timeout):
                data = b""
            for m in (self.dec.parse_buffer(data) or []) if data else []:
                if m.get_type() == "BAD_DATA":
                    continue
                got.append(m)
                if m.get_type() == "TIMESYNC" and m.tc1 == 0 and answer_timesync:
                    off = tc1_offset_us() if callable(tc1_offset_us) else tc1_offset_us
                    self.send(self.enc.timesync_encode((self.clock_us() + off) * 1000, m.ts1))
            if time.monotonic() >= t_end:
                break
        self.received += got
        return got

    def close(self) -> None:
        self.sock.close()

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


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class PymavlinkAutopilot:
    def __init__(self, port: int, system_id: int = 1, offset_ns: int = 5_000_000_000, key: bytes | None = None,
                 sign_outgoing: bool = True, attitude=(0.1, -0.2, 1.0), rates=(0.01, 0.02, 0.03),
                 v_ned=(1.0, 2.0, -0.5)):
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=system_id,
                                               source_component=1, dialect="common")
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=sign_outgoing,
                                    allow_unsigned_callback=lambda m, i: False)
        self.offset_ns = offset_ns
        self.attitude, self.rates, self.v_ned = attitude, rates, v_ned
        self.intervals: dict[int, float] = {}
        self.received: list = []
        self.stream = True
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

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
        elif t == "COMMAND_LONG" and m.command == mav2.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id = int(m.param1)
            ok = msg_id in (mav2.MAVLINK_MSG_ID_ATTITUDE, mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
            if ok:
                self.intervals[msg_id] = m.param2 / 1e6
            c.mav.command_ack_send(m.command, mav2.MAV_RESULT_ACCEPTED if ok else mav2.MAV_RESULT_UNSUPPORTED,
                                   0, 0, m.get_srcSystem(), m.get_srcComponent())

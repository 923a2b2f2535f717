"""The fake vehicle's autopilot side, on MAVSDK 4.x's C++ stack (ctypes binding, no gRPC).

A second, independent MAVLink implementation facing link/mavlink/ (pymavlink): MAVSDK's
server component with its MavlinkDirectServer plugin (messages as JSON by field name)
sends HEARTBEAT as component 1 of an ArduPilot or PX4 quadrotor, answers
MAV_CMD_SET_MESSAGE_INTERVAL with COMMAND_ACK and streams ATTITUDE, LOCAL_POSITION_NED and
HIGHRES_IMU at the requested rates, answers TIMESYNC on its own clock, and decodes every
VISION_POSITION_ESTIMATE / ODOMETRY it receives into a :class:`VisionReport` holding the
error against the truth at the estimate's time of validity.

``time_rules`` (:mod:`link.fakevehicle.timerules`) says at which time on its clock the
autopilot fuses each estimate: ``ideal`` (the sender's usec as is), ``px4`` (PX4's
Timesync: it also sends TIMESYNC requests at 10 Hz and stamps with ``sync_stamp``) or
``ardupilot`` (jitter correction and VISO_DELAY_MS). Each report's ``fields`` carry
``_arrival_us`` and ``_assigned_us`` (the vehicle clock at arrival, the fusion time).

MAVSDK facts this relies on (read from the installed 4.1 source and checked on loopback):
the server component always sends its own generic heartbeat too (MAV_TYPE_GENERIC,
MAV_AUTOPILOT_GENERIC), the C API has no MAVLink 2 signing, and it does not answer TIMESYNC
with a settable clock, so TIMESYNC is answered here through MavlinkDirectServer.
"""
from __future__ import annotations

import json
import logging
import math
import random
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from link.autopilots import AP_ERR_NORM_DEFAULT, AP_VISO_POS_M_NSE_MIN, AP_VISO_YAW_M_NSE_MIN, PX4_TIMESYNC_RATE_HZ
from link.fakevehicle.ekf_origin import EkfOrigin
from link.fakevehicle.extnav import ExtNavIntake
from link.fakevehicle.reports import vision_report
from link.fakevehicle.streams import GRAVITY_NED, STATE_MESSAGES, imu_sample_fields, state_fields
from link.fakevehicle.timerules import TimeRules
from link.types import VisionReport

__all__ = ["AUTOPILOT", "GRAVITY_NED", "MSG_ID", "TICK_S", "AutopilotCounters", "EkfOrigin", "ExtNavIntake",
           "FakeAutopilot", "hover_truth"]

log = logging.getLogger(__name__)

MSG_ID = {"ATTITUDE": 30, "LOCAL_POSITION_NED": 32, "HIGHRES_IMU": 105, "ODOMETRY": 331}
MSG_ID_GPS_GLOBAL_ORIGIN = 49
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_RESULT_ACCEPTED, MAV_RESULT_DENIED, MAV_RESULT_UNSUPPORTED = 0, 2, 3
MAV_SEVERITY_INFO = 6
MAV_TYPE_QUADROTOR = 2
AUTOPILOT = {"ardupilot": 3, "px4": 12}  # MAV_AUTOPILOT_ARDUPILOTMEGA, MAV_AUTOPILOT_PX4
TICK_S = 0.002


def hover_truth(t_s: float):
    """Default truth: hovering 1.5 m up, yaw 30 deg, still."""
    z = np.zeros(3)
    return np.array([0.0, 0.0, -1.5]), z, np.array([0.0, 0.0, math.radians(30)]), z, z


@dataclass
class AutopilotCounters:
    tx_messages: int = 0
    tx_errors: int = 0
    tx_suppressed: int = 0       # telemetry loss fault
    rx_messages: int = 0
    rx_decode_errors: int = 0
    garbage_sent: int = 0
    timesync_requests: int = 0   # PX4 rules: requests sent
    timesync_answers: int = 0    # answers to them received
    by_name: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {k: (dict(v) if isinstance(v, dict) else v) for k, v in self.__dict__.items()}


class FakeAutopilot:
    """MAVSDK-based autopilot of the fake vehicle.

    url: MAVSDK connection URL towards the service, e.g. ``udpout://127.0.0.1:14550`` for a
    service on ``udpin:127.0.0.1:14550``. truth(t_s) -> (position_ned (3,), velocity_ned (3,),
    rpy (3,), body rates (3,), accel_ned (3,) or omitted) at true vehicle time t_s.
    clock() -> true vehicle time in us (default: us since start()). Messages carry the
    vehicle's *reported* clock, which is the true one plus set_clock_offset()'s fault.
    nav(t_s): what the autopilot believes, same tuple as truth, streamed in ATTITUDE,
    LOCAL_POSITION_NED, ODOMETRY (default: truth; estimates are always scored against truth).
    imu(after_us, until_us) -> [(t_us, acc (3,), gyro (3,))]: the IMU samples on the true clock
    in (after_us, until_us]; with it HIGHRES_IMU carries those samples (decimated to the
    requested interval, each with its own time_usec) instead of one made from truth.

    The EKF origin, as ArduPilot keeps it (:class:`link.fakevehicle.ekf_origin.EkfOrigin`): a
    SET_GPS_GLOBAL_ORIGIN it takes is said ("EKF3 IMU0 origin set") and echoed as
    GPS_GLOBAL_ORIGIN; MAV_CMD_REQUEST_MESSAGE for GPS_GLOBAL_ORIGIN is answered only while
    there is one (``send_ekf_origin``). ``ekf_start_s``: the EKF starts this long after boot
    ("EKF3 IMU0 initialised") and discards an origin set before it; None: it started before
    anything arrived. A reboot forgets the origin and starts the EKF again.

    What its EKF keeps of the estimates (:class:`ExtNavIntake`: ArduPilot's 20 ms, PX4's 10 ms,
    the ODOMETRY frame; ``ext_nav``: whose, by default the time rules' flavour;
    ``viso_pos_m_nse`` / ``viso_yaw_m_nse`` / ``err_norm``: ArduPilot's parameters and covariance norm): each report's ``fields`` carry ``_fused`` (True, or False
    with ``_dropped`` the reason) and, to ArduPilot, ``_ekf_noise`` (what EKF3 fuses it with);
    :meth:`ext_nav_status` counts both.
    """

    def __init__(self, url: str = "udpout://127.0.0.1:14550", system_id: int = 1, flavour: str = "ardupilot",
                 truth: Callable[[float], tuple] | None = None, clock: Callable[[], int] | None = None,
                 on_vision: Callable[[VisionReport], None] | None = None,
                 supported_streams: tuple[str, ...] = ("ATTITUDE", "LOCAL_POSITION_NED", "HIGHRES_IMU"),
                 time_rules: str = "ideal", ev_delay_ms: float | None = None,
                 nav: Callable[[float], tuple] | None = None,
                 imu: Callable[[int, int], list] | None = None,
                 ekf_start_s: float | None = None, viso_pos_m_nse: float = AP_VISO_POS_M_NSE_MIN,
                 viso_yaw_m_nse: float = AP_VISO_YAW_M_NSE_MIN, err_norm: str = AP_ERR_NORM_DEFAULT,
                 ext_nav: str | None = None):
        if flavour not in AUTOPILOT:
            raise ValueError(f"FakeAutopilot flavour: expected one of {sorted(AUTOPILOT)}, got {flavour!r}")
        if "://" not in url:
            raise ValueError(f"FakeAutopilot url: expected a MAVSDK URL such as udpout://127.0.0.1:14550, got {url!r}")
        self.url, self.system_id, self.flavour = url, int(system_id), flavour
        self.truth = truth or hover_truth
        self.nav, self.imu = nav, imu
        self._imu_last_us: int | None = None
        self._t0: int | None = None
        self.clock = clock or self._since_start_us
        self.on_vision = on_vision
        self.supported = set(supported_streams)
        self.intervals_s: dict[str, float] = {}
        self.reports: list[VisionReport] = []
        self.received: dict[str, list[dict]] = {}
        self.counters = AutopilotCounters()
        self._lock = threading.Lock()
        self._loss = False
        self._offset_us = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sdk: Any = None   # mavsdk's objects (a ctypes binding without types)
        self.rules = TimeRules(time_rules, ev_delay_ms)
        # the EKF's intake: the time rules' flavour unless said (an ideal autopilot keeps everything)
        if (ext_nav or time_rules) not in AUTOPILOT and (ext_nav or time_rules) != "ideal":
            raise ValueError(f"FakeAutopilot ext_nav: expected ideal, ardupilot or px4, got {ext_nav!r}")
        self.intake = ExtNavIntake(ext_nav or time_rules, viso_pos_m_nse, viso_yaw_m_nse, err_norm)
        self.rules_converged_at_us: int | None = None   # vehicle clock when PX4's filter converged
        self.ekf = EkfOrigin(lambda: int(self.clock()), ekf_start_s)

    def _since_start_us(self) -> int:
        """The default clock: us since start() (0 before)."""
        return 0 if self._t0 is None else (time.monotonic_ns() - self._t0) // 1000

    @property
    def origin(self) -> tuple[int, int, int] | None:
        """(lat degE7, lon degE7, alt mm) the EKF has, or None."""
        return self.ekf.current()

    @property
    def origin_log(self) -> list[tuple[int, str]]:
        """(true clock us, "set" | "wiped" | "ignored" | "rebooted") of the origin's changes."""
        return self.ekf.status()["log"]

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "FakeAutopilot":
        from mavsdk import Configuration, Mavsdk
        from mavsdk.plugins.mavlink_direct_server import MavlinkDirectServer

        self._t0 = time.monotonic_ns()
        self.ekf.boot()
        cfg = Configuration.create_manual(self.system_id, 1, False)
        self._sdk = Mavsdk(cfg)
        cfg.destroy()
        try:
            self._conn_handle = self._sdk.add_any_connection_with_handle(self.url)
        except Exception as e:
            self._sdk.destroy()
            raise ConnectionError(f"FakeAutopilot: MAVSDK cannot open {self.url!r}: {e}") from e
        self._server = self._sdk.server_component()
        self._direct = MavlinkDirectServer(self._server)
        self._direct.subscribe_message("", self._on_message)
        self._direct.subscribe_command(MAV_CMD_SET_MESSAGE_INTERVAL, self._on_set_interval)
        self._direct.subscribe_command(MAV_CMD_REQUEST_MESSAGE, self._on_request_message)
        self._thread = threading.Thread(target=self._run, name="fake-autopilot", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        if self._sdk is not None:
            self._sdk.destroy()
            self._sdk = None

    # ------------------------------------------------------------------ faults
    def set_telemetry_loss(self, lost: bool) -> None:
        """Radio link down: MAVSDK's connection is removed (its own heartbeat stops too), then re-added."""
        lost = bool(lost)
        if lost == self._loss or self._sdk is None:
            return
        self._loss = lost
        if lost:
            self._sdk.remove_connection(self._conn_handle)
        else:
            self._conn_handle = self._sdk.add_any_connection_with_handle(self.url)

    def set_clock_offset(self, dt_s: float) -> None:
        """Clock jump: the reported vehicle clock becomes true clock + dt_s."""
        self._offset_us = int(round(dt_s * 1e6))

    def reboot(self, dt_s: float) -> None:
        """A reboot: the clock offset becomes dt_s (boot time back to 0), the time filters start afresh,
        the origin is forgotten and the EKF starts again (after ``ekf_start_s``)."""
        with self._lock:
            self._offset_us = int(round(dt_s * 1e6))
            self.rules.reboot()
            self.intake.reset()
            self.rules_converged_at_us = None
        self.ekf.boot()

    def forget_origin(self) -> None:
        """The EKF loses its origin without a word (what TagNav can only see by asking for it)."""
        self.ekf.forget()

    def inject_garbage(self, count: int, seed: int = 0) -> int:
        """Corrupted packets: ``count`` junk datagrams (random bytes, 0xFD-prefixed junk) to the service's port."""
        host, port = self._peer_address()
        rng = random.Random(seed)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for k in range(count):
                body = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 80)))
                s.sendto((b"\xfd" + body) if k % 2 else body, (host, port))
        self.counters.garbage_sent += count
        return count

    def _peer_address(self) -> tuple[str, int]:
        scheme, _, rest = self.url.partition("://")
        host, _, port = rest.rpartition(":")
        if scheme != "udpout" or not port.isdigit():
            raise ValueError(f"inject_garbage needs a udpout://HOST:PORT url, got {self.url!r}")
        return host, int(port)

    # ------------------------------------------------------------------ time
    def vehicle_time_us(self) -> int:
        """The clock the vehicle reports (true clock + injected offset)."""
        return int(self.clock()) + self._offset_us

    # ------------------------------------------------------------------ sending
    def _send(self, name: str, fields: dict, target: tuple[int, int] = (0, 0)) -> None:
        from mavsdk.plugins.mavlink_direct_server import MavlinkMessage
        if self._loss:
            self.counters.tx_suppressed += 1
            return
        msg = MavlinkMessage(message_name=name, system_id=self.system_id, component_id=1,
                             target_system_id=target[0], target_component_id=target[1],
                             fields_json=json.dumps(fields))
        try:
            self._direct.send_message(msg)
            self.counters.tx_messages += 1
        except Exception as e:  # MavlinkDirectServerError or a destroyed plugin during stop
            self.counters.tx_errors += 1
            log.debug("fake autopilot send %s failed: %s", name, e)

    def _truth_now(self):
        t_true_us = int(self.clock())
        out = (self.nav or self.truth)(t_true_us / 1e6)
        p, v, rpy, w = (np.asarray(out[i], dtype=float) for i in range(4))
        a = np.asarray(out[4], dtype=float) if len(out) > 4 else np.zeros(3)
        return t_true_us + self._offset_us, p, v, rpy, w, a

    def _stream_imu(self, imu: Callable[[int, int], list], interval_s: float) -> None:
        """HIGHRES_IMU from the IMU samples since the last one sent, one per requested interval."""
        now_us = int(self.clock())
        step_us = interval_s * 1e6
        last_us = int(now_us - step_us) if self._imu_last_us is None else self._imu_last_us
        for t_us, acc, gyro in imu(last_us, now_us):
            if t_us - last_us < step_us - 500:      # decimate to the requested rate
                continue
            self._imu_last_us = last_us = int(t_us)
            self._send("HIGHRES_IMU", imu_sample_fields(int(t_us) + self._offset_us, acc, gyro))

    def _stream(self, name: str) -> None:
        if name == "HIGHRES_IMU" and self.imu is not None:
            with self._lock:
                interval = self.intervals_s.get(name, 0.1)
            self._stream_imu(self.imu, interval)
            return
        if name in STATE_MESSAGES:
            self._send(name, state_fields(name, *self._truth_now()))

    def _run(self) -> None:
        next_hb = 0.0
        next_ts = 0.0
        last: dict[str, float] = {}
        while not self._stop.is_set():
            now = time.monotonic()
            if self.rules.sends_timesync and now >= next_ts:
                # PX4 onboard mode streams TIMESYNC requests (tc1 = 0, ts1 = its time in ns) at 10 Hz
                next_ts = now + 1.0 / PX4_TIMESYNC_RATE_HZ
                if not self._loss:
                    self.counters.timesync_requests += 1
                self._send("TIMESYNC", {"tc1": 0, "ts1": self.vehicle_time_us() * 1000,
                                        "target_system": 0, "target_component": 0})
            self._ekf_step()
            if now >= next_hb:
                next_hb = now + 1.0
                self._send("HEARTBEAT", {"type": MAV_TYPE_QUADROTOR, "autopilot": AUTOPILOT[self.flavour],
                                         "base_mode": 0, "custom_mode": 0, "system_status": 4,
                                         "mavlink_version": 3})
            with self._lock:
                intervals = dict(self.intervals_s)
            for name, dt in intervals.items():
                if now - last.get(name, -1e9) >= dt:
                    last[name] = now
                    try:
                        self._stream(name)
                    except Exception:  # a bad truth sample must not stop the vehicle
                        log.exception("fake autopilot: streaming %s failed", name)
            self._stop.wait(TICK_S)

    # ------------------------------------------------------------------ the EKF origin
    def _ekf_step(self) -> None:
        """The EKF starts ``ekf_start_s`` after boot and discards an origin set before it."""
        if self.ekf.step():
            self._text("EKF3 IMU0 initialised")

    def _text(self, text: str) -> None:
        self._send("STATUSTEXT", {"severity": MAV_SEVERITY_INFO, "text": text, "id": 0, "chunk_seq": 0})

    def _send_origin(self) -> None:
        o = self.ekf.current()
        if o is not None:
            self._send("GPS_GLOBAL_ORIGIN", {"latitude": o[0], "longitude": o[1], "altitude": o[2],
                                             "time_usec": self.vehicle_time_us()})

    def _on_set_origin(self, f: dict) -> None:
        lat, lon = int(f["latitude"]), int(f["longitude"])
        if int(f.get("target_system", 0)) not in (0, self.system_id) \
                or not (abs(lat) <= 900_000_000 and abs(lon) <= 1_800_000_000):
            return
        if self.ekf.take(lat, lon, int(f["altitude"])):
            self._text("EKF3 IMU0 origin set")
            self._send_origin()

    def _on_request_message(self, msg, _ud=None) -> None:
        f = json.loads(msg.fields_json)
        msg_id = int(round(f["param1"]))
        ok = msg_id == MSG_ID_GPS_GLOBAL_ORIGIN
        self._send("COMMAND_ACK", {"command": MAV_CMD_REQUEST_MESSAGE,
                                   "result": MAV_RESULT_ACCEPTED if ok else MAV_RESULT_UNSUPPORTED, "progress": 0,
                                   "result_param2": 0, "target_system": msg.system_id,
                                   "target_component": msg.component_id}, (msg.system_id, msg.component_id))
        if ok:
            self._send_origin()

    def origin_status(self) -> dict:
        return self.ekf.status()

    # ------------------------------------------------------------------ receiving (MAVSDK callback thread)
    def _on_set_interval(self, msg, _ud=None) -> None:
        f = json.loads(msg.fields_json)
        msg_id, interval_us = int(round(f["param1"])), float(f["param2"])
        name = next((n for n, i in MSG_ID.items() if i == msg_id), None)
        if name is None or name not in self.supported:
            result = MAV_RESULT_UNSUPPORTED
        elif interval_us == -1:      # -1 disables, 0 = default rate
            result = MAV_RESULT_ACCEPTED
            with self._lock:
                self.intervals_s.pop(name, None)
        elif interval_us >= 0:
            result = MAV_RESULT_ACCEPTED
            with self._lock:
                self.intervals_s[name] = interval_us / 1e6 if interval_us > 0 else 0.1
        else:
            result = MAV_RESULT_DENIED
        self._send("COMMAND_ACK", {"command": MAV_CMD_SET_MESSAGE_INTERVAL, "result": result, "progress": 0,
                                   "result_param2": 0, "target_system": msg.system_id,
                                   "target_component": msg.component_id}, (msg.system_id, msg.component_id))

    def _on_message(self, msg, _ud=None) -> None:
        arrival_us = self.vehicle_time_us()
        name = msg.message_name
        try:
            f = json.loads(msg.fields_json)
        except ValueError:
            self.counters.rx_decode_errors += 1
            return
        f["_system_id"], f["_component_id"] = msg.system_id, msg.component_id
        self.counters.rx_messages += 1
        self.counters.by_name[name] = self.counters.by_name.get(name, 0) + 1
        with self._lock:
            self.received.setdefault(name, []).append(f)
        try:
            if name == "TIMESYNC" and int(f["tc1"]) == 0:
                self._send("TIMESYNC", {"tc1": self.vehicle_time_us() * 1000, "ts1": int(f["ts1"]),
                                        "target_system": msg.system_id, "target_component": msg.component_id},
                           (msg.system_id, msg.component_id))
            elif name == "TIMESYNC" and self.rules.sends_timesync:
                # an answer to one of our requests (MavlinkTimesync::handle_message, tc1 > 0)
                self.counters.timesync_answers += 1
                with self._lock:
                    self.rules.timesync.update(arrival_us, int(f["tc1"]), int(f["ts1"]))
                    if self.rules.converged and self.rules_converged_at_us is None:
                        self.rules_converged_at_us = arrival_us
            elif name == "SET_GPS_GLOBAL_ORIGIN":
                self._on_set_origin(f)
            elif name in ("VISION_POSITION_ESTIMATE", "ODOMETRY"):
                usec = int(f["usec"] if name == "VISION_POSITION_ESTIMATE" else f["time_usec"])
                with self._lock:
                    f["_assigned_us"] = self.rules.assign_us(usec, arrival_us)
                    why = self.intake.take(name, f["_assigned_us"], f)
                f["_fused"], f["_dropped"] = why is None, why
                f["_arrival_us"] = arrival_us
                self._report(name, f)
        except (KeyError, ValueError, TypeError):
            self.counters.rx_decode_errors += 1

    def time_status(self) -> dict:
        """The time rules' state: flavour, EV delay, PX4's timesync filter or ArduPilot's lag offset."""
        with self._lock:
            out = self.rules.status()
        out["converged_at_us"] = self.rules_converged_at_us
        return out

    def ext_nav_status(self) -> dict:
        """What the EKF kept of the estimates (by message) and dropped (by reason)."""
        with self._lock:
            return self.intake.status()

    def of_type(self, name: str) -> list[dict]:
        with self._lock:
            return list(self.received.get(name, []))

    def _report(self, name: str, f: dict) -> None:
        rep = vision_report(name, f, self.truth, self._offset_us, self.intake.noise)
        with self._lock:
            self.reports.append(rep)
        if self.on_vision is not None:
            self.on_vision(rep)

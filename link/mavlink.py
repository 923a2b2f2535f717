"""MAVLink 2 link to the autopilot: the ONE module of TagNav that imports pymavlink.

pymavlink picks its dialect from an environment variable at import time and its
connections are not thread-safe: both are contained here. One I/O thread owns the
connection; other threads talk to it through a queue (outputs) and callbacks (inputs).

Wire formats: docs/conventions.md "MAVLink output". Time: every input and output is on
the vehicle's clock, through a TIMESYNC offset filter (MAVLink timesync service).
"""
from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

os.environ["MAVLINK20"] = "1"  # before mavutil: covariance/reset_counter are MAVLink 2 extensions
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from estimator import lie  # noqa: E402
from link.types import (Attitude, ImuSample, LinkCounters, Twist, VisionEstimate,  # noqa: E402
                        cov_to_upper)

log = logging.getLogger(__name__)

COMP_ID_VIO = mavlink2.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY  # 197
DEFAULT_RATES = {"ATTITUDE": 50.0, "LOCAL_POSITION_NED": 50.0, "HIGHRES_IMU": 50.0}
HEARTBEAT_TIMEOUT_S = 3.0
RECV_TIMEOUT_S = 0.02          # every receive waits at most this long
ACK_TIMEOUT_S = 0.5            # per SET_MESSAGE_INTERVAL attempt
ACK_ATTEMPTS = 5
TIMESYNC_PERIOD_S = 1.0
TIMESYNC_FAST_PERIOD_S = 0.1   # until the filter has converged
TIMESYNC_MAX_RTT_NS = 10_000_000    # PX4's timesync rejects round trips > 10 ms
TIMESYNC_JUMP_NS = 100_000_000      # a deviation this large is a clock jump, not noise
TIMESYNC_JUMP_SAMPLES = 3           # consecutive such samples before the filter resets
TIMESYNC_CONVERGED = 10             # samples at the fast gain before the slow one
STATUSTEXT_LEN = 50
QUEUE_SIZE = 256

# Heartbeat types that are not an autopilot (never learnt as the target vehicle).
_NOT_AUTOPILOT_TYPES = {mavlink2.MAV_TYPE_GCS, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                        mavlink2.MAV_TYPE_CAMERA, mavlink2.MAV_TYPE_GIMBAL, mavlink2.MAV_TYPE_ADSB}
_AUTOPILOT_NAMES = {mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA: "ArduPilot", mavlink2.MAV_AUTOPILOT_PX4: "PX4",
                    mavlink2.MAV_AUTOPILOT_GENERIC: "generic"}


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


class TimesyncFilter:
    """Offset of the vehicle clock w.r.t. ours, from TIMESYNC round trips (MAVLink timesync service).

    offset = tc1 - (ts1 + t_now) / 2, assuming a symmetric path; exponentially filtered
    (fast gain until converged, then slow), samples with a long round trip rejected, and
    reset after several consecutive samples that disagree by more than a clock jump.
    """

    def __init__(self):
        self.offset_ns: float | None = None
        self.samples = 0
        self._jumps = 0

    def update(self, tc1_ns: int, ts1_ns: int, now_ns: int) -> str:
        """Feed one answered request; returns "ok", "rejected" or "reset"."""
        rtt = now_ns - ts1_ns
        if rtt < 0 or rtt > TIMESYNC_MAX_RTT_NS:
            return "rejected"
        sample = tc1_ns - (ts1_ns + now_ns) / 2.0
        if self.offset_ns is None:
            self.offset_ns, self.samples = sample, 1
            return "ok"
        if abs(sample - self.offset_ns) > TIMESYNC_JUMP_NS:
            self._jumps += 1
            if self._jumps < TIMESYNC_JUMP_SAMPLES:
                return "rejected"
            self.offset_ns, self.samples, self._jumps = sample, 1, 0
            return "reset"
        self._jumps = 0
        alpha = 0.3 if self.samples < TIMESYNC_CONVERGED else 0.05
        self.offset_ns += alpha * (sample - self.offset_ns)
        self.samples += 1
        return "ok"

    @property
    def converged(self) -> bool:
        return self.samples >= TIMESYNC_CONVERGED


def _f32(x) -> float:
    return float(np.float32(x))


class MavlinkLink:
    """Service side of the MAVLink link (issue 6).

    Heartbeat 1 Hz as component 197; requests telemetry with MAV_CMD_SET_MESSAGE_INTERVAL
    (acks checked); turns ATTITUDE + LOCAL_POSITION_NED (or ODOMETRY) into :class:`Twist`
    inputs for the motion model (eqs. [8]-[9]) on the vehicle clock; sends
    VISION_POSITION_ESTIMATE (+ ODOMETRY, VISION_SPEED_ESTIMATE), STATUSTEXT and the
    origin. With a signing key, unsigned or wrongly signed input is rejected and counted.
    """

    def __init__(self, url: str, system_id: int | None = None, component_id: int = COMP_ID_VIO,
                 target_system: int | None = None, signing_key_file: str | None = None,
                 request_rates: dict[str, float] | None = None,
                 on_twist: Callable[[Twist], None] | None = None,
                 on_event: Callable[[str], None] | None = None,
                 on_attitude: Callable[[Attitude], None] | None = None,
                 on_imu: Callable[[ImuSample], None] | None = None,
                 target_component: int = mavlink2.MAV_COMP_ID_AUTOPILOT1,
                 signing_link_id: int = 0):
        self.device, self._kwargs = parse_url(url)
        self.url = url
        for name, v in (("system_id", system_id), ("target_system", target_system)):
            if v is not None and not 1 <= int(v) <= 255:
                raise MavlinkError(f"MAVLink {name}: expected 1-255, got {v}")
        if not 1 <= int(component_id) <= 255:
            raise MavlinkError(f"MAVLink component_id: expected 1-255, got {component_id}")
        rates = dict(DEFAULT_RATES if request_rates is None else request_rates)
        for name, hz in rates.items():
            if not hasattr(mavlink2, f"MAVLINK_MSG_ID_{name}"):
                raise MavlinkError(f"MAVLink request_rates: unknown message {name!r}")
            if not (hz > 0 and np.isfinite(hz)):
                raise MavlinkError(f"MAVLink request_rates[{name!r}]: expected a rate > 0 Hz, got {hz}")
        self.request_rates = rates
        self.system_id = None if system_id is None else int(system_id)
        self.component_id = int(component_id)
        self.target_system = None if target_system is None else int(target_system)
        self.target_component = int(target_component)
        self._key = load_signing_key(signing_key_file) if signing_key_file else None
        self._link_id = int(signing_link_id)
        self.on_twist, self.on_event, self.on_attitude, self.on_imu = on_twist, on_event, on_attitude, on_imu

        self._counters = LinkCounters()
        self._lock = threading.Lock()        # guards counters and the small shared state below
        self._queue: queue.Queue = queue.Queue(QUEUE_SIZE)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._conn = None
        self._timesync = TimesyncFilter()
        self._last_hb_local: float | None = None
        self._was_connected = False
        self.autopilot: str | None = None
        self.rate_status: dict[str, str] = {}
        self._origin: tuple[float, float, float] | None = None
        self._origin_sent = False
        self._attitude: Attitude | None = None
        self._statustext_id = 0
        self.last_error: str | None = None

    # ------------------------------------------------------------------ public API
    def start(self) -> None:
        """Open the connection (errors raise here) and spawn the single I/O thread."""
        if self._thread is not None:
            raise RuntimeError("MavlinkLink already started")
        src = self.system_id if self.system_id is not None else (self.target_system or 255)
        try:
            conn = mavutil.mavlink_connection(self.device, source_system=src,
                                              source_component=self.component_id,
                                              dialect="common", autoreconnect=True, **self._kwargs)
        except Exception as e:  # pymavlink raises bare OSError/SerialException: name the url
            raise MavlinkError(f"MAVLink url {self.url!r}: cannot open ({e})") from e
        if not isinstance(conn.mav, mavlink2.MAVLink):
            conn.close()
            raise MavlinkError("pymavlink did not load the MAVLink 2 common dialect")
        conn.mav.robust_parsing = True
        if self._key is not None:
            conn.setup_signing(self._key, sign_outgoing=True, allow_unsigned_callback=lambda m, i: False,
                               link_id=self._link_id)
        self._conn = conn
        self._udp = self.device.startswith("udp")
        self._thread = threading.Thread(target=self._run, name="mavlink-io", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the I/O thread (joined within ``timeout``) and close the connection."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                log.warning("mavlink I/O thread did not stop within %.1f s", timeout)
                return
        if self._conn is not None:
            try:
                self._conn.close()
            except OSError:
                pass
            self._conn = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def connected(self) -> bool:
        """An autopilot heartbeat was seen in the last 3 s."""
        t = self._last_hb_local
        return t is not None and time.monotonic() - t < HEARTBEAT_TIMEOUT_S

    @property
    def port(self) -> int | None:
        """Local port of a UDP/TCP connection (useful with port 0 in tests)."""
        try:
            return self._conn.port.getsockname()[1]
        except (AttributeError, OSError):
            return None

    def vehicle_time_us(self) -> int | None:
        """Current vehicle clock estimate (us since autopilot boot), None before the first TIMESYNC."""
        return self.to_vehicle_us(time.monotonic_ns())

    def to_vehicle_us(self, local_monotonic_ns: int) -> int | None:
        """Convert a time.monotonic_ns() stamp (e.g. a frame's capture time) to the vehicle clock."""
        off = self._timesync.offset_ns
        if off is None:
            return None
        return int(round((local_monotonic_ns + off) / 1000.0))

    @property
    def timesync_converged(self) -> bool:
        return self._timesync.converged

    def counters(self) -> dict:
        with self._lock:
            d = self._counters.as_dict()
        d.update(connected=self.connected, target_system=self.target_system,
                 autopilot=self.autopilot, rates=dict(self.rate_status),
                 timesync_offset_us=None if self._timesync.offset_ns is None else self._timesync.offset_ns / 1e3)
        return d

    def send_vision(self, est: VisionEstimate, odometry: bool = False, speed: bool = False) -> None:
        """Queue one estimate: VISION_POSITION_ESTIMATE, optionally ODOMETRY and VISION_SPEED_ESTIMATE."""
        if not isinstance(est, VisionEstimate):
            raise TypeError(f"send_vision: expected VisionEstimate, got {type(est).__name__}")
        if not (np.all(np.isfinite(est.position_ned)) and np.all(np.isfinite(est.rpy))):
            raise ValueError(f"send_vision: non-finite pose at time_us={est.time_us}")
        self._put(("vision", est, bool(odometry), bool(speed)))

    def send_statustext(self, text: str, severity: int = mavlink2.MAV_SEVERITY_INFO) -> None:
        """Queue a STATUSTEXT (split into 50-character chunks when longer)."""
        if not 0 <= int(severity) <= 7:
            raise ValueError(f"send_statustext: severity must be a MAV_SEVERITY 0-7, got {severity}")
        self._put(("statustext", str(text), int(severity)))

    def set_origin(self, lat_deg: float, lon_deg: float, alt_m: float) -> None:
        """Send SET_GPS_GLOBAL_ORIGIN + SET_HOME_POSITION once, as soon as the vehicle is known."""
        if not (-90 <= lat_deg <= 90 and -180 <= lon_deg <= 180 and np.isfinite(alt_m)):
            raise ValueError(f"set_origin: invalid lat/lon/alt {lat_deg}, {lon_deg}, {alt_m}")
        self._origin = (float(lat_deg), float(lon_deg), float(alt_m))
        self._origin_sent = False

    # ------------------------------------------------------------------ internals
    def _put(self, item) -> None:
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self._count("tx_dropped")

    def _count(self, name: str, n: int = 1) -> None:
        with self._lock:
            setattr(self._counters, name, getattr(self._counters, name) + n)

    def _event(self, text: str) -> None:
        log.info("mavlink: %s", text)
        if self.on_event is not None:
            try:
                self.on_event(text)
            except Exception:  # a faulty callback must not kill the I/O thread
                log.exception("on_event callback failed")

    def _call(self, cb, arg) -> None:
        if cb is not None:
            try:
                cb(arg)
            except Exception:
                log.exception("mavlink callback failed")

    def _send(self, fn, *args, **kw) -> None:
        try:
            fn(*args, **kw)
            self._count("tx_messages")
        except Exception as e:  # OSError, struct.error on out-of-range fields: counted, survived
            self.last_error = f"send {getattr(fn, '__name__', fn)}: {e}"
            self._count("tx_errors")

    def _run(self) -> None:
        conn = self._conn
        next_hb = next_ts = 0.0
        rate_todo = list(self.request_rates.items())
        rate_attempt, rate_deadline = 0, 0.0
        self._pending_rate: str | None = None
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                ready = self.target_system is not None
                if ready and self.system_id is None:
                    self.system_id = self.target_system
                    conn.mav.srcSystem = self.system_id
                if ready:
                    if now >= next_hb:
                        next_hb = now + 1.0
                        self._send(conn.mav.heartbeat_send, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                                   mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE)
                    if now >= next_ts:
                        next_ts = now + (TIMESYNC_PERIOD_S if self._timesync.converged else TIMESYNC_FAST_PERIOD_S)
                        self._send(conn.mav.timesync_send, 0, time.monotonic_ns())
                    # One SET_MESSAGE_INTERVAL outstanding at a time: COMMAND_ACK does not say which message.
                    if self.connected and (rate_todo or self._pending_rate) and now >= rate_deadline:
                        if self._pending_rate is not None and rate_attempt >= ACK_ATTEMPTS:
                            self.rate_status[self._pending_rate] = "no ack"
                            self._count("rate_requests_failed")
                            self._event(f"no ack to SET_MESSAGE_INTERVAL for {self._pending_rate}")
                            self._pending_rate = None
                        if self._pending_rate is None and rate_todo:
                            self._pending_rate, self._pending_hz = rate_todo.pop(0)
                            rate_attempt = 0
                        if self._pending_rate is not None:
                            msg_id = getattr(mavlink2, f"MAVLINK_MSG_ID_{self._pending_rate}")
                            self._send(conn.mav.command_long_send, self.target_system, self.target_component,
                                       mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, rate_attempt, msg_id,
                                       1e6 / self._pending_hz, 0, 0, 0, 0, 0)
                            rate_attempt += 1
                            rate_deadline = now + ACK_TIMEOUT_S
                    if self._origin is not None and not self._origin_sent:
                        self._send_origin(conn)
                self._drain_queue(conn)
                self._receive(conn)
                connected = self.connected
                if connected != self._was_connected:
                    self._was_connected = connected
                    self._event(f"autopilot system {self.target_system} ({self.autopilot}) "
                                + ("connected" if connected else "lost: no heartbeat for 3 s"))
        except Exception as e:  # last resort: say why the link died instead of dying silently
            self.last_error = f"I/O thread: {e!r}"
            log.exception("mavlink I/O thread failed")
            self._event(f"MAVLink I/O thread failed: {e!r}")

    def _drain_queue(self, conn) -> None:
        for _ in range(QUEUE_SIZE):
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return
            if self.target_system is None and item[0] != "statustext":
                continue  # nowhere to send yet; the estimate would be stale anyway
            kind = item[0]
            try:
                if kind == "vision":
                    self._send_vision(conn, *item[1:])
                elif kind == "statustext":
                    self._send_statustext(conn, item[1], item[2])
            except (ValueError, TypeError, OverflowError) as e:  # a bad item is dropped, not fatal
                self.last_error = f"send {kind}: {e}"
                self._count("tx_errors")

    def _send_vision(self, conn, est: VisionEstimate, odometry: bool, speed: bool) -> None:
        """VISION_POSITION_ESTIMATE (102), ODOMETRY (331), VISION_SPEED_ESTIMATE (103)."""
        x, y, z = (float(v) for v in est.position_ned)
        roll, pitch, yaw = (float(v) for v in est.rpy)
        cov = cov_to_upper(est.covariance)
        usec = int(est.time_us)
        self._send(conn.mav.vision_position_estimate_send, usec, x, y, z, roll, pitch, yaw, cov,
                   int(est.reset_counter))
        if odometry:
            R_ned_body = lie.euler_zyx_to_rotation(roll, pitch, yaw)
            q = [float(v) for v in lie.rotation_to_quaternion(R_ned_body)]
            nan = float("nan")
            if est.velocity_ned is not None:
                v_body = R_ned_body.T @ est.velocity_ned  # ODOMETRY velocity is in the child frame
                vcov = [nan] + [0.0] * 20
                if est.velocity_covariance is not None:
                    V = np.zeros((6, 6))
                    V[:3, :3] = R_ned_body.T @ est.velocity_covariance @ R_ned_body
                    V[3:, 3:] = np.diag([nan] * 3)
                    vcov = cov_to_upper(V)
            else:
                v_body, vcov = np.full(3, nan), [nan] + [0.0] * 20
            self._send(conn.mav.odometry_send, usec, mavlink2.MAV_FRAME_LOCAL_FRD, mavlink2.MAV_FRAME_BODY_FRD,
                       x, y, z, q, float(v_body[0]), float(v_body[1]), float(v_body[2]), nan, nan, nan,
                       cov, vcov, int(est.reset_counter), mavlink2.MAV_ESTIMATOR_TYPE_VIO, int(est.quality))
        if speed and est.velocity_ned is not None:
            vcov9 = ([float(v) for v in est.velocity_covariance.ravel()] if est.velocity_covariance is not None
                     else [float("nan")] + [0.0] * 8)
            vx, vy, vz = (float(v) for v in est.velocity_ned)
            self._send(conn.mav.vision_speed_estimate_send, usec, vx, vy, vz, vcov9, int(est.reset_counter))

    def _send_statustext(self, conn, text: str, severity: int) -> None:
        raw = text.encode("utf-8", "replace")
        if len(raw) <= STATUSTEXT_LEN:
            self._send(conn.mav.statustext_send, severity, raw, 0, 0)
            return
        self._statustext_id = self._statustext_id % 65535 + 1
        chunks = [raw[i:i + STATUSTEXT_LEN] for i in range(0, len(raw), STATUSTEXT_LEN)]
        for seq, chunk in enumerate(chunks[:256]):
            self._send(conn.mav.statustext_send, severity, chunk, self._statustext_id, seq)

    def _send_origin(self, conn) -> None:
        lat, lon, alt = self._origin
        lat_e7, lon_e7, alt_mm = int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000))
        t_us = self.vehicle_time_us() or 0
        self._send(conn.mav.set_gps_global_origin_send, self.target_system, lat_e7, lon_e7, alt_mm, t_us)
        self._send(conn.mav.set_home_position_send, self.target_system, lat_e7, lon_e7, alt_mm,
                   0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, t_us)
        self._origin_sent = True
        self._event(f"origin sent: lat {lat:.7f} lon {lon:.7f} alt {alt:.2f} m")

    # ------------------------------------------------------------------ receive side
    def _receive(self, conn) -> None:
        """Wait at most RECV_TIMEOUT_S for bytes, then parse every frame they hold."""
        try:
            if not conn.select(RECV_TIMEOUT_S):
                return
            data = conn.recv(65535)
        except OSError as e:
            self.last_error = f"recv: {e}"
            time.sleep(RECV_TIMEOUT_S)
            return
        if not data:
            return
        with self._lock:
            self._counters.rx_bytes += len(data)
            self._counters.rx_datagrams += 1
        mav = conn.mav
        try:
            msgs = mav.parse_buffer(data) or []
        except Exception as e:  # robust_parsing should catch all; never let a frame kill the link
            msgs = []
            self._count("rx_malformed")
            self.last_error = f"parse: {e!r}"
        if self._udp and mav.buf_len() > 0:
            # A datagram carries whole frames: leftover bytes are a truncated frame, and must
            # not swallow the start of the next datagram.
            self._count("rx_malformed")
            mav.buf, mav.buf_index = bytearray(), 0
            mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        for m in msgs:
            self._classify(m)

    def _classify(self, m) -> None:
        t = m.get_type()
        if t == "BAD_DATA":
            reason = getattr(m, "reason", "")
            if reason.startswith("invalid MAVLink CRC"):
                self._count("rx_bad_crc")
            elif reason == "Invalid signature":
                signed = len(m.data) > 2 and m.data[0] == 0xFD and (m.data[2] & 0x01)
                self._count("rx_bad_signature" if signed else "rx_unsigned_rejected")
            else:
                self._count("rx_malformed")
            return
        if t.startswith("UNKNOWN_"):
            self._count("rx_unknown")
            return
        if m.get_msgbuf()[0] != 0xFD:
            self._count("rx_mavlink1")
            return
        self._count("rx_messages")
        src, comp = m.get_srcSystem(), m.get_srcComponent()
        if t == "HEARTBEAT" and self.target_system is None:
            if m.autopilot != mavlink2.MAV_AUTOPILOT_INVALID and m.type not in _NOT_AUTOPILOT_TYPES:
                self.target_system, self.target_component = src, comp
                self._event(f"learnt target system {src} component {comp} from its heartbeat")
        if src != self.target_system or (src == self.system_id and comp == self.component_id):
            self._count("rx_other_system")
            return
        self._count("rx_handled")
        handler = getattr(self, f"_on_{t}", None)
        if handler is not None:
            try:
                handler(m)
            except (ValueError, TypeError, AttributeError) as e:
                self.last_error = f"{t} from {src}/{comp}: {e}"
                self._count("rx_malformed")

    def _on_HEARTBEAT(self, m) -> None:
        if m.autopilot == mavlink2.MAV_AUTOPILOT_INVALID or m.type in _NOT_AUTOPILOT_TYPES:
            return
        self._last_hb_local = time.monotonic()
        # MAVSDK-based vehicles also send a generic heartbeat: keep the specific flavour once known.
        name = _AUTOPILOT_NAMES.get(m.autopilot, f"autopilot {m.autopilot}")
        if self.autopilot in (None, "generic"):
            self.autopilot = name

    def _on_TIMESYNC(self, m) -> None:
        now = time.monotonic_ns()
        if m.tc1 == 0:  # a request from the vehicle: answer with our clock
            self._send(self._conn.mav.timesync_send, now, m.ts1)
            return
        r = self._timesync.update(int(m.tc1), int(m.ts1), now)
        if r == "rejected":
            self._count("timesync_rejected")
        else:
            self._count("timesync_samples")
            if r == "reset":
                self._count("timesync_resets")
                self._event("vehicle clock jumped: timesync offset reset")

    def _on_COMMAND_ACK(self, m) -> None:
        if m.command != mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL or self._pending_rate is None:
            return
        name = self._pending_rate
        if m.result == mavlink2.MAV_RESULT_ACCEPTED:
            self.rate_status[name] = "accepted"
            self._count("rate_requests_acked")
        else:
            res = mavlink2.enums["MAV_RESULT"].get(m.result)
            self.rate_status[name] = res.name if res else f"result {m.result}"
            self._count("rate_requests_failed")
            self._event(f"SET_MESSAGE_INTERVAL for {name} refused: {self.rate_status[name]}")
        self._pending_rate = None

    def _on_ATTITUDE(self, m) -> None:
        a = Attitude(time_us=int(m.time_boot_ms) * 1000, roll=float(m.roll), pitch=float(m.pitch),
                     yaw=float(m.yaw), rates=(m.rollspeed, m.pitchspeed, m.yawspeed))
        if not (np.isfinite([a.roll, a.pitch, a.yaw]).all() and np.isfinite(a.rates).all()):
            raise ValueError("ATTITUDE: non-finite angle or rate")
        self._attitude = a
        self._call(self.on_attitude, a)

    def _on_HIGHRES_IMU(self, m) -> None:
        self._call(self.on_imu, ImuSample(time_us=int(m.time_usec), accel=(m.xacc, m.yacc, m.zacc),
                                          gyro=(m.xgyro, m.ygyro, m.zgyro)))

    def _on_LOCAL_POSITION_NED(self, m) -> None:
        """v_body = R_ned_body^T v_ned, R_ned_body = euler_zyx_to_rotation(ATTITUDE); w_body = (p, q, r)."""
        a = self._attitude
        if a is None:
            return
        v_ned = np.array([m.vx, m.vy, m.vz], dtype=float)
        if not np.isfinite(v_ned).all():
            raise ValueError("LOCAL_POSITION_NED: non-finite velocity")
        R_ned_body = lie.euler_zyx_to_rotation(a.roll, a.pitch, a.yaw)
        self._emit_twist(Twist(time_us=int(m.time_boot_ms) * 1000, v_body=R_ned_body.T @ v_ned,
                               w_body=a.rates, source="LOCAL_POSITION_NED+ATTITUDE"))

    def _on_ODOMETRY(self, m) -> None:
        if m.child_frame_id != mavlink2.MAV_FRAME_BODY_FRD:
            return  # velocity not in the body frame: LOCAL_POSITION_NED + ATTITUDE do the job
        v, w = np.array([m.vx, m.vy, m.vz], float), np.array([m.rollspeed, m.pitchspeed, m.yawspeed], float)
        if not (np.isfinite(v).all() and np.isfinite(w).all()):
            return
        self._emit_twist(Twist(time_us=int(m.time_usec), v_body=v, w_body=w, source="ODOMETRY"))

    def _emit_twist(self, tw: Twist) -> None:
        self._count("twists")
        self._call(self.on_twist, tw)

"""A real ArduCopter SITL as the vehicle: its process, its MAVLink, its truth, and a camera.

``tagnav sitl`` (gcs/sitl.py) flies TagNav against ArduPilot's own EKF3. This module holds the
parts that touch the SITL:

- :class:`SitlProcess` starts the ``arducopter`` binary directly (no sim_vehicle.py, no
  MAVProxy): ``--model quad --home LAT,LON,ALT,HDG --defaults copter.parm,extra.parm``, SERIAL0
  to this harness and SERIAL1 to TagNav, both ``udpclient:127.0.0.1:PORT``; the other TCP
  serial ports it would listen on are turned off (``none``).
- :class:`SitlLink` is the harness' own MAVLink channel (SERIAL0): it maps the SITL's boot
  clock onto this host's monotonic clock (the least arrival - ``time_boot_ms`` of ATTITUDE;
  the SITL's present time from the last one),
  dates SIM_STATE (108) for the truth (link/sitl_truth.py), records what EKF3 reports
  (LOCAL_POSITION_NED, ATTITUDE, EKF_STATUS_REPORT, STATUSTEXT) and what TagNav sent (the
  autopilot routes the VISION_POSITION_ESTIMATEs it receives on SERIAL1 to this channel
  too), and commands the flight (mode, arm, take-off, position targets, land).
- ``link/sitl_camera.py`` ``SitlCamera`` renders the camera from that truth with the fake vehicle's renderer
  and streams it as H.264 with the capture time on a camera clock of its own, as a real
  camera does (the service runs with ``video.timestamps = "mapped"``).

The harness parses MAVLink with its own ``ardupilotmega`` parser over a plain UDP socket, so
pymavlink's process-wide dialect (link/mavlink.py owns it for the service) is not touched.

The truth (SIM2 of the SITL's log, SIM_STATE rebuilt where it has not come) is
link/sitl_truth.py ``TruthTrack``.
"""
from __future__ import annotations

import math
import os
import socket
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path


os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as apm  # noqa: E402

from link.sitl_truth import TruthTrack  # noqa: E402

#: ArduCopter's flight modes (ArduCopter/mode.h ``Mode::Number``).
COPTER_MODES = {"STABILIZE": 0, "ALT_HOLD": 2, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9}


def gps_denied_parameters(viso_delay_ms: float = 10.0, posz_source: int = 6, extra: dict | None = None) -> dict:
    """The GPS-denied external-vision parameters of docs/setup-ardupilot.md, for a SITL.

    ``posz_source``: ``EK3_SRC1_POSZ``, 6 (ExternalNav) or 1 (Baro); with 6, ``EK3_OGN_HGT_MASK``
    = 4 keeps EKF3's heights on the ones it fuses (docs/setup-ardupilot.md section 5).
    ``VISO_POS_M_NSE`` 0.01 m: EKF3's own floor, about the norm of TagNav's sigmas (section 3). The serial
    ports: SERIAL0 (this harness) and SERIAL1 (TagNav) MAVLink 2.
    """
    p = {
        "SERIAL0_PROTOCOL": 2, "SERIAL1_PROTOCOL": 2,
        "AHRS_EKF_TYPE": 3, "EK2_ENABLE": 0, "EK3_ENABLE": 1,
        "EK3_SRC1_POSXY": 6, "EK3_SRC1_VELXY": 0, "EK3_SRC1_POSZ": int(posz_source), "EK3_SRC1_VELZ": 0,
        "EK3_SRC1_YAW": 6, "EK3_SRC_OPTIONS": 0,
        "VISO_TYPE": 1, "VISO_DELAY_MS": float(viso_delay_ms), "VISO_POS_M_NSE": 0.01, "VISO_YAW_M_NSE": 0.05,
        "VISO_POS_X": 0, "VISO_POS_Y": 0, "VISO_POS_Z": 0, "VISO_ORIENT": 0,
        "GPS1_TYPE": 0, "SIM_GPS1_ENABLE": 0,
        "COMPASS_USE": 0, "COMPASS_USE2": 0, "COMPASS_USE3": 0, "COMPASS_ENABLE": 0,
        "ARMING_CHECK": 1,
    }
    if int(posz_source) == 6:
        p["EK3_OGN_HGT_MASK"] = 4
    p.update(extra or {})
    return p


def write_parm(path: Path, params: dict) -> Path:
    path = Path(path)
    path.write_text("".join(f"{k} {v}\n" for k, v in params.items()))
    return path


def default_parm_for(binary: Path) -> Path | None:
    """Tools/autotest/default_params/copter.parm of the source tree ``binary`` was built in
    (``<tree>/build/sitl/bin/arducopter``), if it is there."""
    b = Path(binary).resolve()
    for up in b.parents:
        cand = up / "Tools" / "autotest" / "default_params" / "copter.parm"
        if cand.is_file():
            return cand
    return None


@dataclass
class Home:
    lat_deg: float
    lon_deg: float
    alt_m: float
    heading_deg: float = 0.0

    @property
    def arg(self) -> str:
        return f"{self.lat_deg:.7f},{self.lon_deg:.7f},{self.alt_m:.2f},{self.heading_deg:g}"

    @property
    def lat_e7(self) -> int:
        return int(round(self.lat_deg * 1e7))

    @property
    def lon_e7(self) -> int:
        return int(round(self.lon_deg * 1e7))

    @property
    def lon_scale(self) -> float:
        """libraries/AP_Common/Location.cpp ``Location::longitude_scale`` at home."""
        return max(math.cos(self.lat_e7 * 1e-7 * math.pi / 180.0), 0.01)


class SitlProcess:
    """The ``arducopter`` SITL process, run in ``workdir`` (its eeprom.bin and logs)."""

    def __init__(self, binary, home: Home, defaults: list, harness_port: int, tagnav_port: int,
                 workdir: Path, instance: int = 0, speedup: float = 1.0):
        self.binary = Path(binary)
        self.home = home
        self.defaults = [str(Path(d).resolve()) for d in defaults]
        self.harness_port, self.tagnav_port = int(harness_port), int(tagnav_port)
        self.workdir = Path(workdir)
        self.instance = int(instance)
        self.speedup = float(speedup)
        self.proc: subprocess.Popen | None = None
        self.log_path = self.workdir / "arducopter.log"

    def command(self) -> list[str]:
        cmd = [str(self.binary), "--model", "quad", "--home", self.home.arg, "--speedup", f"{self.speedup:g}",
               "-I", str(self.instance), "-w", "--defaults", ",".join(self.defaults),
               "--serial0", f"udpclient:127.0.0.1:{self.harness_port}",
               "--serial1", f"udpclient:127.0.0.1:{self.tagnav_port}"]
        for n in (2, 5, 6, 7, 8):   # SITL listens on TCP (all interfaces) for these unless told not to
            cmd += [f"--serial{n}", "none"]
        return cmd

    def start(self) -> "SitlProcess":
        if not self.binary.is_file() or not os.access(self.binary, os.X_OK):
            raise FileNotFoundError(f"arducopter binary {self.binary}: not an executable file")
        self.workdir.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(self.command(), cwd=self.workdir, stdout=self._log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, start_new_session=True)
        return self

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout: float = 5.0) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout)
        self._log.close()


class BootClock:
    """SITL boot time (s) <-> this host's ``time.monotonic()``: the least arrival - boot time of
    the ATTITUDEs of the last ``window_s`` (a SITL starved of CPU runs its clock slower than
    the wall's; the window follows it). ``rate()`` is the SITL clock's rate against the host's
    over the run (1.0: real time)."""

    def __init__(self, window_s: float = 2.0):
        from collections import deque

        self.window_s = float(window_s)
        self._d: deque = deque()
        self.offset: float | None = None   # host - boot, least in the window
        self.n = 0
        self._first: tuple[float, float] | None = None
        self._last: tuple[float, float] | None = None

    def observe(self, boot_s: float, host_s: float) -> None:
        d = host_s - boot_s
        q = self._d
        while q and q[-1][1] >= d:
            q.pop()
        q.append((host_s, d))
        while q[0][0] < host_s - self.window_s:
            q.popleft()
        self.offset = q[0][1]
        self.n += 1
        if self._first is None:
            self._first = (boot_s, host_s)
        self._last = (boot_s, host_s)

    def rate(self) -> float | None:
        if self._first is None or self._last is None or self._last[1] - self._first[1] < 1.0:
            return None
        return (self._last[0] - self._first[0]) / (self._last[1] - self._first[1])

    def present(self, host_s: float) -> float | None:
        """The SITL's own time at host time ``host_s``: the last ATTITUDE's boot time plus the
        host time since it arrived. A SITL short of CPU falls behind the wall clock and
        catches up (``tagnav sitl`` prints how far its messages arrive beyond the least lag);
        what its physics and its EKF3 are at is this, not the least-lag mapping of
        :meth:`to_boot`, which is the SITL at its most punctual."""
        last = self._last
        if last is None or host_s - last[1] > 0.25:
            return self.to_boot(host_s)
        return last[0] + (host_s - last[1])

    def to_boot(self, host_s: float) -> float | None:
        return None if self.offset is None else host_s - self.offset

    def to_host(self, boot_s: float) -> float | None:
        return None if self.offset is None else boot_s + self.offset


@dataclass
class Records:
    """What the harness heard, each on the SITL's clock (s since boot)."""

    ekf_pos: list = field(default_factory=list)       # (t, x, y, z, vx, vy, vz) LOCAL_POSITION_NED
    ekf_att: list = field(default_factory=list)       # (t, roll, pitch, yaw, host arrival, p, q, r) ATTITUDE
    ekf_status: list = field(default_factory=list)    # (t, flags, vel, pos_h, pos_v, compass, terrain)
    vision: list = field(default_factory=list)        # (t_usec, t_arrival, x, y, z, roll, pitch, yaw, sx, sy, sz, reset)
    statustext: list = field(default_factory=list)    # (t, severity, text)
    heartbeat: dict = field(default_factory=dict)     # last: custom_mode, armed, system_status
    origin: list = field(default_factory=list)        # (t, lat, lon, alt_mm) GPS_GLOBAL_ORIGIN
    home: list = field(default_factory=list)          # (t, lat, lon, alt_mm) HOME_POSITION
    acks: list = field(default_factory=list)          # (t, command, result)
    params: dict = field(default_factory=dict)        # name -> value (PARAM_VALUE)


class SitlLink:
    """The harness' MAVLink channel to the SITL's SERIAL0 (``udpclient`` to our port)."""

    def __init__(self, home: Home, port: int = 0, system_id: int = 255, component_id: int = 190):
        self.home = home
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", int(port)))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.mav = apm.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self.peer: tuple[str, int] | None = None
        self.target_system = 1
        self.clock = BootClock()
        self.truth = TruthTrack(home)
        self.rec = Records()
        self._last_att: tuple[float, float] | None = None   # (boot s, host arrival)
        self._text_parts: dict = {}
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, name="sitl-mavlink", daemon=True)
        self.on_message = None   # optional callback(msg, host_s)

    def start(self) -> "SitlLink":
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        self.sock.close()

    # ------------------------------------------------------------ receiving
    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65536)
            except socket.timeout:
                continue
            except OSError:
                return
            host = time.monotonic()
            self.peer = addr
            try:
                msgs = self.mav.parse_buffer(data) or []
            except apm.MAVError:
                continue
            for m in msgs:
                self._handle(m, host)

    def boot_now(self) -> float | None:
        return self.clock.present(time.monotonic())

    def _handle(self, m, host: float) -> None:
        t = m.get_type()
        r = self.rec
        if t == "ATTITUDE":
            b = m.time_boot_ms * 1e-3
            self.clock.observe(b, host)
            self._last_att = (b, host)
            r.ekf_att.append((b, m.roll, m.pitch, m.yaw, host, m.rollspeed, m.pitchspeed, m.yawspeed))
        elif t == "SIM_STATE":
            # no timestamp of its own: the ATTITUDE sent beside it in the same burst dates it
            la = self._last_att
            if la is not None and host - la[1] < 0.004:
                b = la[0]
            else:
                b = self.clock.to_boot(host)
            if b is not None:
                self.truth.add(b, m)
        elif t == "LOCAL_POSITION_NED":
            r.ekf_pos.append((m.time_boot_ms * 1e-3, m.x, m.y, m.z, m.vx, m.vy, m.vz))
        elif t == "EKF_STATUS_REPORT":
            r.ekf_status.append((self.clock.to_boot(host), m.flags, m.velocity_variance, m.pos_horiz_variance,
                                 m.pos_vert_variance, m.compass_variance, m.terrain_alt_variance))
        elif t == "VISION_POSITION_ESTIMATE":
            cov = list(getattr(m, "covariance", []) or [])
            sig = [math.sqrt(cov[i]) if len(cov) == 21 and cov[i] == cov[i] and cov[i] >= 0 else math.nan
                   for i in (0, 6, 11)]
            r.vision.append((m.usec * 1e-6, self.clock.to_boot(host), m.x, m.y, m.z, m.roll, m.pitch, m.yaw,
                             *sig, getattr(m, "reset_counter", 0)))
        elif t == "STATUSTEXT":
            key = (m.get_srcSystem(), m.get_srcComponent(), getattr(m, "id", 0))
            raw = m.text if isinstance(m.text, str) else bytes(m.text).decode("utf-8", "replace")
            text: str | None = raw.rstrip("\x00")
            if key[2]:   # a chunked text: join its chunks (MAVLink 2 id / chunk_seq)
                self._text_parts.setdefault(key, []).append(raw.rstrip("\x00"))
                if len(raw.rstrip("\x00")) < 50:
                    text = "".join(self._text_parts.pop(key))
                else:
                    text = None
            if text is not None:
                r.statustext.append((self.clock.to_boot(host), m.severity, text, m.get_srcComponent()))
        elif t == "HEARTBEAT" and m.get_srcComponent() == 1:
            r.heartbeat = dict(custom_mode=m.custom_mode, armed=bool(m.base_mode & 128),
                               system_status=m.system_status, host=host)
            self.target_system = m.get_srcSystem()
        elif t == "GPS_GLOBAL_ORIGIN":
            r.origin.append((self.clock.to_boot(host), m.latitude, m.longitude, m.altitude))
        elif t == "HOME_POSITION":
            r.home.append((self.clock.to_boot(host), m.latitude, m.longitude, m.altitude))
        elif t == "COMMAND_ACK":
            r.acks.append((self.clock.to_boot(host), m.command, m.result))
        elif t == "PARAM_VALUE":
            name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
            r.params[name.rstrip("\x00")] = m.param_value
        if self.on_message is not None:
            self.on_message(m, host)

    # ------------------------------------------------------------ sending
    def send(self, msg) -> None:
        if self.peer is None:
            return
        with self._lock:
            buf = msg.pack(self.mav)
            self.mav.seq = (self.mav.seq + 1) % 256
        try:
            self.sock.sendto(buf, self.peer)
        except OSError:
            pass

    def command_long(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(apm.MAVLink_command_long_message(self.target_system, 1, command, 0, *p))

    def set_message_interval(self, msg_id: int, rate_hz: float) -> None:
        self.command_long(apm.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / rate_hz if rate_hz > 0 else -1)

    def request_message(self, msg_id: int) -> None:
        self.command_long(apm.MAV_CMD_REQUEST_MESSAGE, msg_id)

    def set_mode(self, name: str) -> None:
        self.command_long(apm.MAV_CMD_DO_SET_MODE, 1, COPTER_MODES[name])

    def mode(self) -> int | None:
        return self.rec.heartbeat.get("custom_mode")

    def armed(self) -> bool:
        return bool(self.rec.heartbeat.get("armed"))

    def arm(self, arm: bool = True) -> None:
        self.command_long(apm.MAV_CMD_COMPONENT_ARM_DISARM, 1 if arm else 0)

    def takeoff(self, alt_m: float) -> None:
        self.command_long(apm.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, alt_m)

    def goto_ned(self, p_ned, v_ned=(0.0, 0.0, 0.0), yaw_rad: float = 0.0, a_ned=None) -> None:
        """SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED: from the EKF origin): position,
        velocity feed-forward, the acceleration if given (GUIDED then takes the three as one
        kinematic target, ``ModeGuided::set_destination_posvelaccel``) and yaw."""
        mask = apm.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
        if a_ned is None:
            a_ned = (0.0, 0.0, 0.0)
            mask |= (apm.POSITION_TARGET_TYPEMASK_AX_IGNORE | apm.POSITION_TARGET_TYPEMASK_AY_IGNORE
                     | apm.POSITION_TARGET_TYPEMASK_AZ_IGNORE)
        b = self.boot_now() or 0.0
        self.send(apm.MAVLink_set_position_target_local_ned_message(
            int(b * 1e3) & 0xFFFFFFFF, self.target_system, 1, apm.MAV_FRAME_LOCAL_NED, mask,
            float(p_ned[0]), float(p_ned[1]), float(p_ned[2]), float(v_ned[0]), float(v_ned[1]), float(v_ned[2]),
            float(a_ned[0]), float(a_ned[1]), float(a_ned[2]), float(yaw_rad), 0))

    def param_set(self, name: str, value: float) -> None:
        self.send(apm.MAVLink_param_set_message(self.target_system, 1, name.encode(), float(value),
                                                apm.MAV_PARAM_TYPE_REAL32))

    def param_request(self, name: str) -> None:
        self.send(apm.MAVLink_param_request_read_message(self.target_system, 1, name.encode(), -1))

    def heartbeat(self) -> None:
        self.send(apm.MAVLink_heartbeat_message(apm.MAV_TYPE_GCS, apm.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))

    def texts(self) -> list[str]:
        return [t for (_, _, t, _) in self.rec.statustext]

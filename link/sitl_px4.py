"""A real PX4 SITL (SIH) as the vehicle: its process, its parameters, its MAVLink and its truth.

``tagnav sitl --autopilot px4`` (gcs/sitl_px4.py) flies TagNav against PX4's own EKF2. PX4's
``px4_sitl_default`` build with SIH (``PX4_SIM_MODEL=sihsim_quadx``) simulates the vehicle
inside the px4 process: no Gazebo, no simulator socket. This module holds the parts that touch
it:

- :class:`Px4Process` starts ``px4`` in a working folder of its own, with the external-vision
  parameters of docs/setup-px4.md given as ``PX4_PARAM_<NAME>`` (``ROMFS/px4fmu_common/
  init.d-posix/rcS`` sets each before the modules start) and SIH's origin at the site's.
  Its MAVLink ports are PX4's own for the instance (``init.d-posix/px4-rc.mavlink``): the
  ground-station link on UDP 18570 + i (this harness: PX4 sends to whoever last sent to it),
  the Onboard link from 14580 + i to 14540 + i on 127.0.0.1 (TagNav listens there, ``udpin``,
  as MAVSDK does: PX4 sends to that port from its start; in Onboard mode it streams TIMESYNC
  at 10 Hz, which its clock synchronisation lives on).
- :class:`Px4Link` is the harness' channel, :class:`link.sitl.SitlLink` with PX4's modes and
  messages: ESTIMATOR_STATUS for the test ratios, HIL_STATE_QUATERNION for the live truth.
- The exact truth is SIH's ``vehicle_local_position_groundtruth`` (float x, y, z from SIH's
  origin, 50 Hz, ``src/modules/logger/logged_topics.cpp``), read from PX4's ULog while it is
  written (link/sitl_ulog.py), as ArduPilot's SIM2 is from its dataflash log.
  HIL_STATE_QUATERNION (``src/modules/mavlink/streams/HIL_STATE_QUATERNION.hpp``) sends that
  position in whole 1e-7 degrees and the velocity in cm/s, with no timestamp: it carries the
  exact truth over the log's delay, and its quaternion (floats) is the attitude.
"""
from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import IO

import numpy as np

from link.sitl import Home, SitlLink, apm

#: PX4's (main mode, sub mode) (src/modules/commander/px4_custom_mode.h).
PX4_MODES = {"POSCTL": (3, 0), "OFFBOARD": (6, 0), "HOLD": (4, 3), "LAND": (4, 6)}


def px4_custom_mode(name: str) -> int:
    main, sub = PX4_MODES[name]
    return (main << 16) | (sub << 24)


def ev_parameters(ev_delay_ms: float = 0.0, extra: dict | None = None) -> dict:
    """The external-vision parameters of docs/setup-px4.md section 1 for a SITL: EKF2 on
    vision alone (no GPS, no magnetometer, vision height, SIH's range finder unused), the sent
    covariance used down to docs' floors (``EKF2_EV_NOISE_MD`` 0, ``EKF2_EVP_NOISE`` 0.01 m,
    ``EKF2_EVA_NOISE`` 0.05 rad), no stick input (``COM_RC_IN_MODE`` 4: no RC-loss failsafe in a
    simulator without one), and the log from boot (``SDLOG_MODE`` 2) so that the exact truth
    is there before arming."""
    p: dict = {
        "EKF2_GPS_CTRL": 0, "SYS_HAS_GPS": 0,
        "EKF2_EV_CTRL": 11,          # horizontal + vertical position + yaw
        "EKF2_HGT_REF": 3,           # vision
        "EKF2_MAG_TYPE": 5, "SYS_HAS_MAG": 0,
        "EKF2_EV_NOISE_MD": 0,
        "EKF2_EVP_NOISE": 0.01, "EKF2_EVA_NOISE": 0.05,   # the floors under the sent covariance (default 0.1)
        "EKF2_RNG_CTRL": 0,          # SIH carries a range finder; the height is the tags'
        "EKF2_EV_DELAY": float(ev_delay_ms),
        # SIH's IMU when its motors turn (sih.cpp reconstruct_sensors_signals): white noise of 0.14 /
        # 0.07 / 0.03 rad/s and 0.5 / 1.7 / 1.4 m/s^2 a sample (fixed-wing aerobatics' levels), ten
        # times EKF2's defaults (0.015, 0.35): at them EKF2's tilt was 1.2 deg off, at these 0.3-0.6
        "EKF2_GYR_NOISE": 0.1, "EKF2_ACC_NOISE": 1.0,
        "COM_RC_IN_MODE": 4,
        "SDLOG_MODE": 2,
    }
    p.update(extra or {})
    return p


def sih_home(lat_deg: float, lon_deg: float, alt_m: float) -> Home:
    """SIH's origin as SIH holds it: ``SIH_LOC_LAT0`` / ``SIH_LOC_LON0`` are float parameters
    (sih.hpp), so the origin it projects from is the float32 nearest the site's (0.1-0.5 m
    from it at mid latitudes). Its local frame, and so the truth, is from that point; TagNav's
    NED frame is the map's, anchored where the vehicle starts, whatever the latitude."""
    return Home(float(np.float32(lat_deg)), float(np.float32(lon_deg)), float(np.float32(alt_m)), 0.0)


class Px4Process:
    """``px4`` (SIH) in its own working folder; its console goes to ``px4.log``."""

    def __init__(self, binary, home: Home, params: dict, work: Path, instance: int = 0,
                 model: str = "sihsim_quadx"):
        self.binary = Path(binary).resolve()
        self.etc = self.binary.parent.parent / "etc"
        if not self.binary.is_file():
            raise FileNotFoundError(f"PX4 SITL binary {self.binary}: not a file (build px4_sitl_default)")
        if not (self.etc / "init.d-posix" / "rcS").is_file():
            raise FileNotFoundError(f"{self.etc}/init.d-posix/rcS: the px4 binary's etc folder is not beside it "
                                    "(give build/px4_sitl_default/bin/px4)")
        self.home = home
        self.params = dict(params)
        self.work = (Path(work) / "px4").resolve()
        self.instance = int(instance)
        self.model = model
        self.gcs_port = 18570 + self.instance
        if not 0 <= self.instance <= 9:
            raise ValueError(f"PX4 instance {self.instance}: 0-9 (px4-rc.mavlink shares one Onboard port above 9)")
        self.onboard_port = 14540 + self.instance   # where the Onboard link sends (px4-rc.mavlink)
        self.log_path = Path(work) / "px4.log"
        self.log_dir = self.work / "log"
        self.proc: subprocess.Popen | None = None
        self._log: IO[bytes] | None = None

    def command(self) -> list[str]:
        return [str(self.binary), "-i", str(self.instance), "-d", "-s", str(self.work / "tagnav-rcS"),
                "-w", str(self.work), str(self.etc)]

    def env(self) -> dict:
        h = self.home
        env = dict(os.environ, PX4_SIM_MODEL=self.model, PX4_SIMULATOR="sihsim")
        for k, v in {"SIH_LOC_LAT0": h.lat_deg, "SIH_LOC_LON0": h.lon_deg, "SIH_LOC_H0": h.alt_m,
                     **self.params}.items():
            env[f"PX4_PARAM_{k}"] = repr(float(v)) if isinstance(v, float) else str(v)
        return env

    def start(self) -> "Px4Process":
        self.work.mkdir(parents=True, exist_ok=True)
        # rcS ends with the modules a build may leave out (replay): px4 exits when its startup
        # script fails, so the harness' script runs rcS and succeeds
        (self.work / "tagnav-rcS").write_text("#!/bin/sh\n. etc/init.d-posix/rcS\ntrue\n")
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(self.command(), cwd=self.work, env=self.env(), stdout=self._log,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
        return self

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout: float = 5.0) -> None:
        if self.proc is not None and self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
                self.proc.wait(timeout)
            except (subprocess.TimeoutExpired, ProcessLookupError):
                try:
                    os.killpg(self.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                self.proc.wait(timeout)
        if self._log is not None:
            self._log.close()
            self._log = None


class Px4Link(SitlLink):
    """The harness' MAVLink channel to PX4's ground-station port (it speaks first: PX4 sends
    to whoever last sent to it)."""

    KEEP_S = 0.3   # OFFBOARD needs a target at least every COM_OF_LOSS_T (1 s): the last is resent after this
    # long without one (longer than the pattern's 10 Hz: a resend between its targets would drop their velocity)

    def __init__(self, home: Home, gcs_port: int):
        super().__init__(home, 0)
        self.peer = ("127.0.0.1", int(gcs_port))
        self._target: tuple | None = None   # (position NED, yaw, host time sent)
        self._keeper = threading.Thread(target=self._keep, name="px4-targets", daemon=True)

    def start(self) -> "Px4Link":
        super().start()
        self._keeper.start()
        return self

    def goto_ned(self, p_ned, v_ned=(0.0, 0.0, 0.0), yaw_rad: float = 0.0, a_ned=None) -> None:
        self._target = (tuple(float(x) for x in p_ned), float(yaw_rad), time.monotonic())
        super().goto_ned(p_ned, v_ned, yaw_rad, a_ned)

    def release_targets(self) -> None:
        """No more targets (landing): the keeper stops resending the last one."""
        self._target = None

    def _keep(self) -> None:
        """Between the harness' own targets (take-off, waits) the last position is resent, without
        its velocity and acceleration: OFFBOARD falls back to its failsafe without targets."""
        while not self._stop.wait(self.KEEP_S / 2):
            tg = self._target
            if tg is not None and time.monotonic() - tg[2] >= self.KEEP_S:
                SitlLink.goto_ned(self, tg[0], yaw_rad=tg[1])

    def _handle(self, m, host: float) -> None:
        t = m.get_type()
        if t == "HIL_STATE_QUATERNION":
            b = self.clock.to_boot(host)
            if b is not None:   # as SIM_STATE: whole 1e-7 degrees, here with the altitude in mm
                q = m.attitude_quaternion
                self.truth.add(b, SimpleNamespace(lat_int=m.lat, lon_int=m.lon, alt=m.alt * 1e-3, vn=m.vx * 1e-2,
                                                  ve=m.vy * 1e-2, vd=m.vz * 1e-2, q1=q[0], q2=q[1], q3=q[2],
                                                  q4=q[3]))
            if self.on_message is not None:
                self.on_message(m, host)
            return
        if t == "ESTIMATOR_STATUS":
            # EKF2's innovation test ratios (src/modules/mavlink/streams/ESTIMATOR_STATUS.hpp):
            # the ratios themselves, where ArduPilot's EKF_STATUS_REPORT gives their square roots
            self.rec.ekf_status.append((self.clock.to_boot(host), m.flags, m.vel_ratio, m.pos_horiz_ratio,
                                        m.pos_vert_ratio, m.mag_ratio, m.hagl_ratio))
            if self.on_message is not None:
                self.on_message(m, host)
            return
        super()._handle(m, host)

    def set_mode(self, name: str) -> None:
        main, sub = PX4_MODES[name]
        self.command_long(apm.MAV_CMD_DO_SET_MODE, apm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)

    def in_mode(self, name: str) -> bool:
        mode = self.mode()
        return mode is not None and (int(mode) & 0xFFFF0000) == px4_custom_mode(name)

    def land(self) -> None:
        self.command_long(apm.MAV_CMD_NAV_LAND, 0, 0, 0, float("nan"), float("nan"), float("nan"), float("nan"))

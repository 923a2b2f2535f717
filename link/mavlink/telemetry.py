"""Telemetry in: ATTITUDE, the IMU streams, LOCAL_POSITION_NED and ODOMETRY, each on the vehicle
clock and through plausibility gates, turned into :class:`Attitude`, :class:`ImuSample` and the
:class:`Twist` inputs of the motion model (eqs. [8]-[9])."""
from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from estimator import lie
from link.mavlink.clock import TWIST_FUTURE_US, ClockSync
from link.mavlink.wire import Counters, Events, call, mavlink2
from link.types import Attitude, ImuSample, Twist

IMU_SOURCES = ("HIGHRES_IMU", "SCALED_IMU", "RAW_IMU")   # preferred first
IMU_SOURCE_TIMEOUT_S = 1.0
MG = 9.80665e-3                # m/s^2 per milli-g
TWIST_MAX_AGE_US = 1_000_000   # a twist older than this is not used
DEFAULT_MAX_SPEED = 50.0       # m/s, |v| of a plausible twist (configurable)
DEFAULT_MAX_RATE = np.radians(2000.0)  # rad/s per axis: the usual gyro full scale


class Telemetry:
    """The vehicle's telemetry handlers; ``last_twist`` is the newest plausible twist (how fast the
    pose moves, for the vision output's time-uncertainty term)."""

    COUNTERS = ("twists", "twists_no_clock", "twists_rejected", "twists_rejected_speed", "twists_rejected_rate",
                "twists_rejected_future", "twists_rejected_age")
    STREAMS = ("ATTITUDE", "LOCAL_POSITION_NED", "ODOMETRY") + IMU_SOURCES

    def __init__(self, events: Events, clock: ClockSync, max_speed_m_s: float = DEFAULT_MAX_SPEED,
                 max_rate_rad_s: float = DEFAULT_MAX_RATE,
                 on_twist: Callable[[Twist], None] | None = None,
                 on_attitude: Callable[[Attitude], None] | None = None,
                 on_imu: Callable[[ImuSample], None] | None = None):
        self.events, self.clock = events, clock   # the IMU source timeout reads clock.local_clock
        self.counters = Counters(*self.COUNTERS)
        self.max_speed = float(max_speed_m_s)
        self.max_rate = float(max_rate_rad_s)
        self.on_twist, self.on_attitude, self.on_imu = on_twist, on_attitude, on_imu
        self.attitude: Attitude | None = None
        self.last_twist: Twist | None = None
        self._imu_source: tuple[str, float] | None = None   # (message, monotonic time) of the IMU stream used
        self.imu_duplicates = 0                # samples of a lesser IMU stream not used
        self.seen: dict[str, int] = {}         # samples on the vehicle clock, per stream
        self.used = 0                          # samples handed to the motion model (twists, IMU) on this clock
        clock.reset_listeners.append(self._on_clock_reset)

    def handlers(self) -> dict[str, Callable]:
        return {name: getattr(self, f"on_{name}") for name in self.STREAMS}

    def _on_clock_reset(self) -> None:
        self.attitude = None
        self.last_twist = None
        self.used = 0

    def _on_clock(self, stream: str, t_us: int) -> bool:
        if not self.clock.stream_time(stream, t_us, self._reject_future):
            return False
        self.seen[stream] = self.seen.get(stream, 0) + 1
        return True

    def _reject_future(self, text: str) -> None:
        self._reject("future", text)

    def on_ATTITUDE(self, m) -> None:
        a = Attitude(time_us=int(m.time_boot_ms) * 1000, roll=float(m.roll), pitch=float(m.pitch),
                     yaw=float(m.yaw), rates=(float(m.rollspeed), float(m.pitchspeed), float(m.yawspeed)))
        if not all(math.isfinite(v) for v in (a.roll, a.pitch, a.yaw, *a.rates)):
            raise ValueError("ATTITUDE: non-finite angle or rate")
        if not self._on_clock("ATTITUDE", a.time_us):
            return
        rate = max(abs(v) for v in a.rates)
        if rate > self.max_rate:
            self._reject("rate", f"ATTITUDE body rate {rate:.1f} rad/s above {self.max_rate:.1f}")
            return
        self.attitude = a
        call(self.on_attitude, a)

    def on_HIGHRES_IMU(self, m) -> None:
        self._emit_imu("HIGHRES_IMU", int(m.time_usec), (m.xacc, m.yacc, m.zacc), (m.xgyro, m.ygyro, m.zgyro))

    def on_SCALED_IMU(self, m) -> None:
        """mg and mrad/s (common.xml), time since boot in ms."""
        self._emit_imu("SCALED_IMU", int(m.time_boot_ms) * 1000, np.array([m.xacc, m.yacc, m.zacc]) * MG,
                       np.array([m.xgyro, m.ygyro, m.zgyro]) * 1e-3)

    def on_RAW_IMU(self, m) -> None:
        """RAW_IMU scaled as ArduPilot fills it (GCS_Common.cpp ``send_raw_imu``: accel * 1000 / g,
        gyro * 1000): mg and mrad/s like SCALED_IMU; time_usec since boot."""
        self._emit_imu("RAW_IMU", int(m.time_usec), np.array([m.xacc, m.yacc, m.zacc]) * MG,
                       np.array([m.xgyro, m.ygyro, m.zgyro]) * 1e-3)

    def _emit_imu(self, kind: str, t_us: int, accel, gyro) -> None:
        """One IMU sample to ``on_imu``, from the best stream the vehicle sends: HIGHRES_IMU, else
        SCALED_IMU, else RAW_IMU (a lesser one is used only while the better one is silent for
        IMU_SOURCE_TIMEOUT_S, so a vehicle streaming several does not send each sample twice)."""
        now = self.clock.local_clock.monotonic()
        best = self._imu_source
        rank = IMU_SOURCES.index(kind)
        if best is not None and best[0] != kind and IMU_SOURCES.index(best[0]) < rank \
                and now - best[1] < IMU_SOURCE_TIMEOUT_S:
            self.imu_duplicates += 1
            return
        if not self._on_clock(kind, t_us):
            return
        self._imu_source = (kind, now)
        self.used += 1
        call(self.on_imu, ImuSample(time_us=t_us, accel=accel, gyro=gyro))

    def on_LOCAL_POSITION_NED(self, m) -> None:
        """v_body = R_ned_body^T v_ned, R_ned_body = euler_zyx_to_rotation(ATTITUDE); w_body = (p, q, r)."""
        t_us = int(m.time_boot_ms) * 1000
        if not self._on_clock("LOCAL_POSITION_NED", t_us):
            return
        a = self.attitude
        if a is None:
            return
        vx, vy, vz = float(m.vx), float(m.vy), float(m.vz)
        if not (math.isfinite(vx) and math.isfinite(vy) and math.isfinite(vz)):
            raise ValueError("LOCAL_POSITION_NED: non-finite velocity")
        v_ned = np.array([vx, vy, vz])
        R_ned_body = lie.euler_zyx_to_rotation(a.roll, a.pitch, a.yaw)
        self._emit_twist(Twist(time_us=t_us, v_body=R_ned_body.T @ v_ned,
                               w_body=np.asarray(a.rates), source="LOCAL_POSITION_NED+ATTITUDE"))

    def on_ODOMETRY(self, m) -> None:
        if m.child_frame_id != mavlink2.MAV_FRAME_BODY_FRD:
            return  # velocity not in the body frame: LOCAL_POSITION_NED + ATTITUDE do the job
        v, w = np.array([m.vx, m.vy, m.vz], float), np.array([m.rollspeed, m.pitchspeed, m.yawspeed], float)
        if not (np.isfinite(v).all() and np.isfinite(w).all()):
            return
        if not self._on_clock("ODOMETRY", int(m.time_usec)):
            return
        self._emit_twist(Twist(time_us=int(m.time_usec), v_body=v, w_body=w, source="ODOMETRY"))

    def _reject(self, why: str, text: str) -> None:
        self.counters.count("twists_rejected")
        self.counters.count(f"twists_rejected_{why}")
        self.events.once(f"twist_{why}", f"implausible telemetry not used: {text}")

    def _emit_twist(self, tw: Twist) -> None:
        """Plausibility gates before the motion model: speed, rates, time against the vehicle's now."""
        speed = math.hypot(*(float(v) for v in tw.v_body))
        if speed > self.max_speed:
            self._reject("speed", f"{tw.source} speed {speed:.1f} m/s above {self.max_speed:.1f} m/s")
            return
        if max(abs(float(v)) for v in tw.w_body) > self.max_rate:
            self._reject("rate", f"{tw.source} body rate above {self.max_rate:.1f} rad/s")
            return
        vnow = self.clock.now_us()
        if vnow is None:
            self.counters.count("twists_no_clock")   # nothing to judge its time against, nothing to use it for
            return
        unc = self.clock.uncertainty_us or 0.0
        if tw.time_us > vnow + TWIST_FUTURE_US + unc:
            self.clock.ask_soon()   # the clock may have jumped forward: check it
            self._reject("future", f"{tw.source} stamped {(tw.time_us - vnow) / 1e6:.3f} s after the "
                                   "vehicle's now")
            return
        if tw.time_us < vnow - TWIST_MAX_AGE_US - unc:
            self._reject("age", f"{tw.source} {(vnow - tw.time_us) / 1e6:.3f} s old")
            return
        self.counters.count("twists")
        self.used += 1
        self.last_twist = tw
        call(self.on_twist, tw)

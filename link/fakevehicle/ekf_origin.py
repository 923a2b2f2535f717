"""The fake autopilot's EKF origin, as ArduPilot keeps it.

SET_GPS_GLOBAL_ORIGIN is taken only while there is no origin (GCS_Common.cpp
``set_ekf_origin``), with its altitude in cm (``altitude / 10``); the EKF starts
``ekf_start_s`` after boot and discards an origin set before it (AP_NavEKF3_core.cpp
``InitialiseVariables``: ``validOrigin = false``); a reboot forgets the origin. The messages
this causes (the STATUSTEXTs, the GPS_GLOBAL_ORIGIN echo) are the autopilot's to send: the
methods say when.
"""
from __future__ import annotations

import math
import threading
from collections.abc import Callable


class EkfOrigin:
    """``clock()``: the vehicle's true clock, us; ``ekf_start_s``: how long after boot the EKF
    starts (None: it started before anything arrived). ``log``: (true clock us, ``set`` |
    ``wiped`` | ``ignored`` | ``rebooted``) of every change or refusal. Thread-safe."""

    def __init__(self, clock: Callable[[], int], ekf_start_s: float | None = None):
        if ekf_start_s is not None and not (math.isfinite(ekf_start_s) and ekf_start_s >= 0):
            raise ValueError(f"FakeAutopilot ekf_start_s: expected None or seconds >= 0, got {ekf_start_s}")
        self.clock = clock
        self.ekf_start_s = ekf_start_s
        self.origin: tuple[int, int, int] | None = None   # (lat degE7, lon degE7, alt mm) the EKF has
        self.log: list[tuple[int, str]] = []
        self.boot_us = 0                                   # true clock at the last boot
        self.started = ekf_start_s is None
        self._lock = threading.Lock()

    def boot(self) -> None:
        """The autopilot (re)boots: the EKF starts again (after ``ekf_start_s``), the origin is forgotten."""
        with self._lock:
            self.boot_us = int(self.clock())
            self.started = self.ekf_start_s is None
            if self.origin is not None:
                self.origin = None
                self.log.append((self.boot_us, "rebooted"))

    def step(self) -> bool:
        """True once, when the EKF starts (``ekf_start_s`` after boot; it discards an origin set
        before): say "EKF3 IMU0 initialised"."""
        with self._lock:
            if self.started or self.ekf_start_s is None \
                    or int(self.clock()) - self.boot_us < self.ekf_start_s * 1e6:
                return False
            self.started = True
            if self.origin is not None:
                self.origin = None
                self.log.append((int(self.clock()), "wiped"))
        return True

    def forget(self) -> None:
        """The EKF loses its origin without a word."""
        with self._lock:
            if self.origin is not None:
                self.origin = None
                self.log.append((int(self.clock()), "wiped"))

    def take(self, latitude: int, longitude: int, altitude_mm: int) -> bool:
        """SET_GPS_GLOBAL_ORIGIN (degE7, degE7, mm; checked in range by the caller): True when
        it is the EKF's origin now (say "EKF3 IMU0 origin set" and echo it); an origin once set
        stays."""
        with self._lock:
            if self.origin is not None:   # set_ekf_origin: an origin once set stays
                self.log.append((int(self.clock()), "ignored"))
                return False
            alt_cm = int(int(altitude_mm) / 10)   # C integer division: toward zero
            self.origin = (int(latitude), int(longitude), alt_cm * 10)
            self.log.append((int(self.clock()), "set"))
        return True

    def current(self) -> tuple[int, int, int] | None:
        with self._lock:
            return self.origin

    def status(self) -> dict:
        with self._lock:
            return dict(origin=self.origin, ekf_started=self.started, log=list(self.log))

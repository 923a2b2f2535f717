"""Text and origin: STATUSTEXT to the autopilot's GCS (rate-limited, long texts in chunks) and the
EKF origin (SET_GPS_GLOBAL_ORIGIN + SET_HOME_POSITION until the vehicle reports it back)."""
from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np

from link.mavlink.clock import VehicleClock
from link.mavlink.wire import Counters, Events, mavlink2

STATUSTEXT_LEN = 50
STATUSTEXT_MIN_INTERVAL_S = 1.0
ORIGIN_RESEND_S = 1.0


class StatusText:
    """At most one text a second reaches the autopilot (its GCS shows every one): a text that
    arrives sooner waits, replaced by any newer one that is as severe or more; replaced texts are
    counted, not sent. A text longer than 50 bytes goes as chunks of one id (MAVLink 2 STATUSTEXT)."""

    COUNTERS = ("statustext_sent", "statustext_suppressed")

    def __init__(self, send: Callable):
        self._send = send
        self.counters = Counters(*self.COUNTERS)
        self._id = 0
        self._last = -1e9
        self._pending: list[tuple[str, int]] = []

    def queue(self, text: str, severity: int) -> None:
        """A newer text replaces a waiting one, unless the waiting one is more severe (a "lost"
        must not vanish behind the "initializing" that follows it): then both wait, at most two."""
        p = self._pending
        while p and p[-1][1] >= severity:   # MAV_SEVERITY: lower is more severe
            p.pop()
            self.counters.count("statustext_suppressed")
        p.append((text, severity))
        if len(p) > 2:
            del p[1:-1]
            self.counters.count("statustext_suppressed")

    def poll(self, now: float) -> None:
        if self._pending and now - self._last >= STATUSTEXT_MIN_INTERVAL_S:
            text, sev = self._pending.pop(0)
            self._last = now
            self._send_text(text, sev)

    def _send_text(self, text: str, severity: int) -> None:
        raw = text.encode("utf-8", "replace")
        self.counters.count("statustext_sent")
        if len(raw) <= STATUSTEXT_LEN:
            self._send("statustext_send", severity, raw, 0, 0)
            return
        self._id = self._id % 65535 + 1
        chunks = [raw[i:i + STATUSTEXT_LEN] for i in range(0, len(raw), STATUSTEXT_LEN)]
        for seq, chunk in enumerate(chunks[:256]):
            self._send("statustext_send", severity, chunk, self._id, seq)


class Origin:
    """SET_GPS_GLOBAL_ORIGIN + SET_HOME_POSITION every second until the vehicle reports the origin.

    Confirmed by a GPS_GLOBAL_ORIGIN that matches (ArduPilot sends one after it set the
    origin; it is also requested with MAV_CMD_REQUEST_MESSAGE); after ``confirm_timeout_s``
    without one the link stops and says "unconfirmed".
    """

    def __init__(self, events: Events, send: Callable, clock: VehicleClock, confirm_timeout_s: float = 30.0):
        self.events, self._send, self.clock = events, send, clock
        self.confirm_timeout_s = float(confirm_timeout_s)
        self._origin: tuple[float, float, float] | None = None
        self.state = "none"
        self.sends = 0
        self._first = self._next = 0.0

    def set(self, lat_deg: float, lon_deg: float, alt_m: float) -> None:
        if not (-90 <= lat_deg <= 90 and -180 <= lon_deg <= 180 and np.isfinite(alt_m)):
            raise ValueError(f"set_origin: invalid lat/lon/alt {lat_deg}, {lon_deg}, {alt_m}")
        self._origin = (float(lat_deg), float(lon_deg), float(alt_m))
        self.state, self.sends, self._next = "sending", 0, 0.0

    def _ints(self) -> tuple[int, int, int]:
        assert self._origin is not None
        lat, lon, alt = self._origin
        return int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000))

    def poll(self, now: float, target_system: int, target_component: int) -> None:
        if self.state != "sending" or now < self._next:
            return
        if self.sends == 0:
            self._first = now
        elif now - self._first > self.confirm_timeout_s:
            self.state = "unconfirmed"
            self.events.say(f"origin not confirmed by the vehicle (no matching GPS_GLOBAL_ORIGIN) after "
                            f"{self.sends} sends in {self.confirm_timeout_s:.0f} s", logging.WARNING)
            return
        lat_e7, lon_e7, alt_mm = self._ints()
        t_us = self.clock.now_us() or 0
        self._send("set_gps_global_origin_send", target_system, lat_e7, lon_e7, alt_mm, t_us)
        self._send("set_home_position_send", target_system, lat_e7, lon_e7, alt_mm,
                   0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, t_us)
        self._send("command_long_send", target_system, target_component,
                   mavlink2.MAV_CMD_REQUEST_MESSAGE, 0, mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, 0, 0, 0, 0, 0, 0)
        self.sends += 1
        self._next = now + ORIGIN_RESEND_S
        if self.sends == 1:
            lat, lon, alt = self._origin
            self.events.say(f"origin sent: lat {lat:.7f} lon {lon:.7f} alt {alt:.2f} m (resent every "
                            f"{ORIGIN_RESEND_S:.0f} s until the vehicle reports it)")

    def on_GPS_GLOBAL_ORIGIN(self, m) -> None:
        if self._origin is None or self.state == "confirmed":
            return
        lat_e7, lon_e7, alt_mm = self._ints()
        if abs(m.latitude - lat_e7) <= 1 and abs(m.longitude - lon_e7) <= 1 and abs(m.altitude - alt_mm) <= 10:
            self.state = "confirmed"
            self.events.say(f"origin confirmed by the vehicle (GPS_GLOBAL_ORIGIN) after {self.sends} send(s)")
        else:
            self.events.once("origin_mismatch", f"vehicle reports origin {m.latitude / 1e7:.7f}, "
                                                f"{m.longitude / 1e7:.7f}, {m.altitude / 1e3:.2f} m, not the "
                                                "configured one")

    def status(self) -> dict:
        return dict(origin=self.state, origin_sends=self.sends)

"""Text and origin: STATUSTEXT to the autopilot's GCS (rate-limited, long texts in chunks) and the
EKF origin (sent until the vehicle reports it, then watched, and sent again whenever it is gone)."""
from __future__ import annotations

import logging
import re
from collections.abc import Callable

import numpy as np

from link.autopilots import PX4_ORIGIN_ASK_US, PX4_ORIGIN_UPTIME_US
from link.mavlink.clock import ClockSync
from link.mavlink.wire import Counters, Events, mavlink2

STATUSTEXT_LEN = 50
STATUSTEXT_MIN_INTERVAL_S = 1.0
ORIGIN_RESEND_S = 1.0        # not confirmed: SET_GPS_GLOBAL_ORIGIN + SET_HOME_POSITION + a request this often
ORIGIN_CHECK_S = 2.0         # confirmed (or given up): GPS_GLOBAL_ORIGIN asked for this often
ORIGIN_LOST_S = 5.0          # confirmed, then no matching report for this long (two requests unanswered): lost
# An EKF (re)starting (AP_NavEKF3_core.cpp InitialiseFilterBootstrap; EKF2 alike): discards the origin
EKF_START_TEXT = re.compile(r"EKF\d? IMU\d+ initialised")
#: A PX4 gets the origin once its heartbeat says one of these (its pre-flight checks pass: EKF2 is
#: running) or once it has been up PX4_ORIGIN_UPTIME_US (link/autopilots.py: why).
PX4_READY_STATES = (mavlink2.MAV_STATE_STANDBY, mavlink2.MAV_STATE_ACTIVE, mavlink2.MAV_STATE_CRITICAL,
                    mavlink2.MAV_STATE_EMERGENCY)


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
    """The EKF origin, confirmed only by what the vehicle keeps reporting.

    While not confirmed: SET_GPS_GLOBAL_ORIGIN + SET_HOME_POSITION + a request for GPS_GLOBAL_ORIGIN
    (MAV_CMD_REQUEST_MESSAGE) every ORIGIN_RESEND_S. A matching GPS_GLOBAL_ORIGIN confirms it; once
    confirmed it is asked for every ORIGIN_CHECK_S, and it is ``lost`` (and sent again) when no
    matching report came for ORIGIN_LOST_S, when the vehicle reports another origin, when its clock
    is reset (a reboot), or when it says its EKF started ("EKF3 IMU0 initialised") after the origin
    was sent: ArduPilot accepts and echoes an origin while EKF3 is starting
    (GCS_Common.cpp ``handle_set_gps_global_origin`` -> ``set_ekf_origin``), and the start then
    discards it (AP_NavEKF3_core.cpp ``InitialiseVariables``: ``validOrigin = false``); it sends no
    GPS_GLOBAL_ORIGIN without an origin (``send_ekf_origin``), and takes a new one only then.

    States: ``none`` (no origin configured), ``sending``, ``confirmed``, ``lost`` (was confirmed,
    gone, being sent again), ``unconfirmed`` (``sending`` for ``confirm_timeout_s`` without a
    report: only asked for from then on, and sent again after a reboot or an EKF start).
    """

    def __init__(self, events: Events, send: Callable, clock: ClockSync, confirm_timeout_s: float = 30.0,
                 vehicle=None):
        self.events, self._send, self.clock = events, send, clock
        self.vehicle = vehicle      # link/mavlink/vehicle.py Vehicle: which autopilot, its MAV_STATE
        self.confirm_timeout_s = float(confirm_timeout_s)
        self._origin: tuple[float, float, float] | None = None
        self.state = "none"
        self.sends = 0             # SET_GPS_GLOBAL_ORIGIN sent
        self.reports = 0           # matching GPS_GLOBAL_ORIGIN received
        self.confirmations = 0     # times it went to confirmed
        self.losses = 0            # times a confirmed origin was found gone
        self.lost_reason: str | None = None
        self._sends_at_confirm = 0
        self._seen_at: float | None = None   # monotonic time of the last matching report
        self._first: float | None = None     # when the current attempt began (its first send, or ask)
        self._next = 0.0
        clock.reset_listeners.append(self._on_clock_reset)

    def set(self, lat_deg: float, lon_deg: float, alt_m: float) -> None:
        if not (-90 <= lat_deg <= 90 and -180 <= lon_deg <= 180 and np.isfinite(alt_m)):
            raise ValueError(f"set_origin: invalid lat/lon/alt {lat_deg}, {lon_deg}, {alt_m}")
        self._origin = (float(lat_deg), float(lon_deg), float(alt_m))
        self.state, self.sends, self._sends_at_confirm = "sending", 0, 0
        self._first, self._next = None, 0.0

    def _ints(self) -> tuple[int, int, int]:
        assert self._origin is not None
        lat, lon, alt = self._origin
        return int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000))

    def _again(self, state: str) -> None:
        """Send it again from the next turn of the I/O loop, in a new attempt."""
        self.state, self._first, self._next = state, None, 0.0

    def _lose(self, reason: str) -> None:
        self.losses += 1
        self.lost_reason = reason
        self._seen_at = None
        self._again("lost")
        self.events.say(f"origin lost: {reason}; sending it again", logging.WARNING)

    def held_for(self) -> str | None:
        """Why the origin waits (a PX4 whose EKF2 has not started: PX4_ORIGIN_UPTIME_US), or None."""
        v = self.vehicle
        if v is None:
            return None
        if v.autopilot is None:   # a pinned vehicle before its first heartbeat: which autopilot is not known
            return "no heartbeat from the vehicle yet (a PX4 takes an origin sent while it starts wrongly)"
        if v.autopilot != "PX4" or v.system_status in PX4_READY_STATES:
            return None
        up = self.clock.now_us()
        if up is not None and up >= PX4_ORIGIN_UPTIME_US:
            return None
        return "PX4 starting (its EKF2 would take the origin's altitude as an offset of every height)"

    def poll(self, now: float, target_system: int, target_component: int) -> None:
        if self._origin is None or now < self._next:
            return
        if self.vehicle is not None and self.vehicle.autopilot == "PX4":
            self.events.once("origin_px4", "origin configured for a PX4: with vision height (EKF2_HGT_REF 3) its EKF2 "
                                           "sets the height to the vision's at every reset of it (a reset_counter "
                                           "change, the vision back after 0.4 s) without the origin's altitude, and "
                                           "every LOCAL_POSITION_NED z after is off by that altitude "
                                           "(docs/setup-px4.md section 4)")
        if self.state in ("sending", "lost") and (why := self.held_for()) is not None:
            self.events.once("origin_held", f"origin held until the vehicle is ready: {why}")
            self._next = now + 0.2
            return
        if self.state == "confirmed" and self._seen_at is not None and now - self._seen_at > ORIGIN_LOST_S:
            self._lose(f"the vehicle has not reported it for {now - self._seen_at:.1f} s (GPS_GLOBAL_ORIGIN "
                       f"asked for every {ORIGIN_CHECK_S:.0f} s)")
        if self.state in ("sending", "lost"):
            if self._first is None:
                self._first = now
            elif self.state == "sending" and now - self._first > self.confirm_timeout_s:
                self.state = "unconfirmed"
                self.events.say(f"origin not confirmed by the vehicle (no matching GPS_GLOBAL_ORIGIN) after "
                                f"{self.sends} sends in {self.confirm_timeout_s:.0f} s; asking for it every "
                                f"{ORIGIN_CHECK_S:.0f} s", logging.WARNING)
        lat_e7, lon_e7, alt_mm = self._ints()
        asking = (self.state in ("sending", "lost") and self._first is not None and self.vehicle is not None
                  and self.vehicle.autopilot == "PX4" and now - self._first < PX4_ORIGIN_ASK_US * 1e-6)
        if asking:   # does it have it already? (a restarted service): then it is not sent again
            period = ORIGIN_RESEND_S
        elif self.state in ("sending", "lost"):
            t_us = self.clock.now_us() or 0
            self._send("set_gps_global_origin_send", target_system, lat_e7, lon_e7, alt_mm, t_us)
            self._send("set_home_position_send", target_system, lat_e7, lon_e7, alt_mm,
                       0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, t_us)
            self.sends += 1
            if self.sends == 1:
                lat, lon, alt = self._origin
                self.events.say(f"origin sent: lat {lat:.7f} lon {lon:.7f} alt {alt:.2f} m (resent every "
                                f"{ORIGIN_RESEND_S:.0f} s until the vehicle reports it, then asked for every "
                                f"{ORIGIN_CHECK_S:.0f} s)")
            # a lost origin is sent at the resend period for as long as a first one would be, then slower
            slow = self._first is not None and now - self._first > self.confirm_timeout_s
            period = ORIGIN_CHECK_S if slow else ORIGIN_RESEND_S
        else:
            period = ORIGIN_CHECK_S
        self._send("command_long_send", target_system, target_component,
                   mavlink2.MAV_CMD_REQUEST_MESSAGE, 0, mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, 0, 0, 0, 0, 0, 0)
        self._next = now + period

    def on_GPS_GLOBAL_ORIGIN(self, m) -> None:
        if self._origin is None:
            return
        lat_e7, lon_e7, alt_mm = self._ints()
        # ArduPilot keeps the altitude in cm (handle_set_gps_global_origin: altitude / 10)
        if abs(m.latitude - lat_e7) <= 1 and abs(m.longitude - lon_e7) <= 1 and abs(m.altitude - alt_mm) <= 10:
            self.reports += 1
            self._seen_at = self.clock.local_clock.monotonic()
            if self.state != "confirmed":
                self.state = "confirmed"
                self.confirmations += 1
                self.events.say(f"origin confirmed by the vehicle (GPS_GLOBAL_ORIGIN) after "
                                f"{self.sends - self._sends_at_confirm} send(s)")
                self._sends_at_confirm = self.sends
            return
        self.events.once("origin_mismatch", f"vehicle reports origin {m.latitude / 1e7:.7f}, "
                                            f"{m.longitude / 1e7:.7f}, {m.altitude / 1e3:.2f} m, not the "
                                            "configured one")
        if self.state == "confirmed":
            self._lose("the vehicle reports another origin")

    def on_STATUSTEXT(self, m) -> None:
        """The vehicle's EKF (re)starting after the origin was sent: the origin it had is gone."""
        if self._origin is None or not self.sends:
            return
        text = m.text if isinstance(m.text, str) else bytes(m.text).decode("utf-8", "replace")
        if not EKF_START_TEXT.match(text):
            return
        if self.state == "confirmed":
            self._lose(f"the vehicle says {text.strip()!r} (its EKF start discards an origin set before)")
        else:
            self._again("lost" if self.state == "lost" else "sending")

    def _on_clock_reset(self) -> None:
        if self.vehicle is not None:   # a reboot: its state before says nothing of the EKF now starting
            self.vehicle.system_status = None
        if self._origin is None or not self.sends:
            return
        if self.state == "confirmed":
            self._lose(f"vehicle clock reset ({self.clock.last_reset})")
        else:
            self._again("lost" if self.state == "lost" else "sending")

    def status(self) -> dict:
        seen = self._seen_at
        return dict(origin=self.state, origin_sends=self.sends, origin_reports=self.reports,
                    origin_confirmations=self.confirmations, origin_losses=self.losses,
                    origin_lost_reason=self.lost_reason,
                    origin_held_for=self.held_for() if self.state in ("sending", "lost") else None,
                    origin_seen_s_ago=None if seen is None else round(self.clock.local_clock.monotonic() - seen, 3))

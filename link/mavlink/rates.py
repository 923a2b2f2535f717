"""Message rates: the telemetry streams asked for with MAV_CMD_SET_MESSAGE_INTERVAL (acks checked,
one request outstanding at a time) and what they take of the link."""
from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np

from link.mavlink.wire import Counters, Events, MavlinkError, SIGNATURE_LEN, mavlink2, message_bytes

# What the motion model uses: ATTITUDE (rates, attitude) + LOCAL_POSITION_NED (velocity).
# HIGHRES_IMU is requested only when a consumer asks for it (on_imu + a rate): at 50 Hz it
# alone is ~30 kbit/s, which with the two above does not fit a 57.6 kbit/s telemetry radio.
DEFAULT_RATES = {"ATTITUDE": 50.0, "LOCAL_POSITION_NED": 50.0}
ACK_TIMEOUT_S = 0.5            # per SET_MESSAGE_INTERVAL attempt
ACK_ATTEMPTS = 5


def check_rates(request_rates: dict[str, float] | None) -> dict[str, float]:
    """The rates to request (DEFAULT_RATES when None), each a known message at a rate > 0 Hz."""
    rates = dict(DEFAULT_RATES if request_rates is None else request_rates)
    for name, hz in rates.items():
        if not hasattr(mavlink2, f"MAVLINK_MSG_ID_{name}"):
            raise MavlinkError(f"MAVLink request_rates: unknown message {name!r}")
        if not (hz > 0 and np.isfinite(hz)):
            raise MavlinkError(f"MAVLink request_rates[{name!r}]: expected a rate > 0 Hz, got {hz}")
    return rates


class MessageRates:
    """SET_MESSAGE_INTERVAL for each requested stream, in turn; ``status[name]`` says "accepted",
    the MAV_RESULT of a refusal, or "no ack" after ACK_ATTEMPTS."""

    COUNTERS = ("rate_requests_acked", "rate_requests_failed")

    def __init__(self, events: Events, send: Callable, request_rates: dict[str, float], signed: bool):
        self.events, self._send = events, send
        self.counters = Counters(*self.COUNTERS)
        self.request_rates = request_rates
        self.signed = signed
        self.status: dict[str, str] = {}
        self._todo = list(request_rates.items())
        self._pending: str | None = None
        self._pending_hz = 0.0
        self._attempt = 0
        self._deadline = 0.0

    def poll(self, now: float, target_system: int, target_component: int) -> None:
        """One SET_MESSAGE_INTERVAL outstanding at a time: COMMAND_ACK does not say which message."""
        if not (self._todo or self._pending) or now < self._deadline:
            return
        if self._pending is not None and self._attempt >= ACK_ATTEMPTS:
            self.status[self._pending] = "no ack"
            self.counters.count("rate_requests_failed")
            self.events.say(f"no ack to SET_MESSAGE_INTERVAL for {self._pending}")
            self._pending = None
        if self._pending is None and self._todo:
            self._pending, self._pending_hz = self._todo.pop(0)
            self._attempt = 0
        if self._pending is not None:
            msg_id = getattr(mavlink2, f"MAVLINK_MSG_ID_{self._pending}")
            self._send("command_long_send", target_system, target_component,
                       mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, self._attempt, msg_id,
                       1e6 / self._pending_hz, 0, 0, 0, 0, 0)
            self._attempt += 1
            self._deadline = now + ACK_TIMEOUT_S

    def restart(self) -> None:
        """Ask for every stream again (another vehicle was pinned)."""
        self._todo = list(self.request_rates.items())
        self._pending, self._attempt, self._deadline = None, 0, 0.0
        self.status.clear()

    def on_COMMAND_ACK(self, m) -> None:
        if m.command != mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL or self._pending is None:
            return
        name = self._pending
        if m.result == mavlink2.MAV_RESULT_ACCEPTED:
            self.status[name] = "accepted"
            self.counters.count("rate_requests_acked")
        else:
            res = mavlink2.enums["MAV_RESULT"].get(m.result)
            self.status[name] = res.name if res else f"result {m.result}"
            self.counters.count("rate_requests_failed")
            self.events.say(f"SET_MESSAGE_INTERVAL for {name} refused: {self.status[name]}")
        self._pending = None

    def requested_bytes_per_s(self) -> float:
        """Telemetry this link asks the vehicle for, in bytes/s (full payloads, unsigned)."""
        extra = SIGNATURE_LEN if self.signed else 0
        return float(sum(hz * (message_bytes(n) + extra) for n, hz in self.request_rates.items()))

    def check_bandwidth(self, baud: int | None) -> None:
        """On a serial link the baud rate is known: say when the requested telemetry does not fit."""
        need = self.requested_bytes_per_s()
        if baud and need > 0.5 * baud / 10.0:
            self.events.say(f"requested telemetry {need:.0f} B/s is more than half of what {baud} baud carries "
                            f"({baud / 10:.0f} B/s): lower mavlink.*_rate_hz", logging.WARNING)

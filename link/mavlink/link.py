"""The MAVLink link: one connection, one I/O thread, and the capabilities over it (MAVSDK's plugins
over one connection): transport (:mod:`.transport`), the vehicle (:mod:`.vehicle`), its clock
(:mod:`.clock`), telemetry in (:mod:`.telemetry`), vision out (:mod:`.vision`), message rates
(:mod:`.rates`), text and origin (:mod:`.text`). :class:`MavlinkLink` wires them and is the one
gate for what leaves: everything other threads send goes through its queue and the I/O thread.
"""
from __future__ import annotations

import queue
import threading
from collections.abc import Callable

import numpy as np

from estimator.timebase import SYSTEM_CLOCK, MonotonicClock
from link.autopilots import (AP_ERR_NORM_DEFAULT, AP_ERR_NORMS, AP_VISO_POS_M_NSE_MAX, AP_VISO_POS_M_NSE_MIN, AP_VISO_POS_M_NSE_USABLE_MIN,
                             AP_VISO_YAW_M_NSE_MAX, AP_VISO_YAW_M_NSE_MIN)
from link.mavlink.clock import ClockSync
from link.mavlink.rates import MessageRates, check_rates
from link.mavlink.telemetry import DEFAULT_MAX_RATE, DEFAULT_MAX_SPEED, Telemetry
from link.mavlink.text import Origin, StatusText
from link.mavlink.timesync import TIMESYNC_MAX_RTT_MS
from link.mavlink.transport import RECV_TIMEOUT_S, Transport
from link.mavlink.vehicle import Vehicle
from link.mavlink.vision import SEND_DELAY_MAX_MS, VisionOutput
from link.mavlink.wire import (COMP_ID_VIO, Counters, Events, MavlinkError, load_signing_key, log, mavlink2,
                               parse_destination, parse_url)
from link.types import Attitude, ImuSample, Twist, VisionEstimate

QUEUE_SIZE = 256
HEARTBEAT_PERIOD_S = 1.0


class MavlinkLink:
    """Service side of the MAVLink link.

    Heartbeat 1 Hz as component 197; requests telemetry with MAV_CMD_SET_MESSAGE_INTERVAL
    (acks checked); turns ATTITUDE + LOCAL_POSITION_NED (or ODOMETRY) into :class:`Twist`
    inputs for the motion model (eqs. [8]-[9]) on the vehicle clock; sends
    VISION_POSITION_ESTIMATE (+ ODOMETRY, VISION_SPEED_ESTIMATE), STATUSTEXT and the
    origin. With a signing key, unsigned or wrongly signed input is rejected and counted.

    The vehicle: ``target_system`` / ``target_component`` (None = the first autopilot
    heartbeat's, then pinned). A vehicle reboot or clock jump (boot time going back in a
    stream, TIMESYNC far off for several samples) bumps :attr:`clock_epoch` and calls
    ``on_clock_reset(epoch, reason)``: everything stamped on the old clock is void, and
    :meth:`vehicle_time_us` is None until the new clock is synchronised.

    ``send_delay_ms`` D > 0 holds every estimate until the vehicle clock reads its time of
    validity + D (:class:`link.mavlink.vision.VisionOutput`). ``on_sent(estimate)`` is called
    from the I/O thread for every estimate that really left (not for one the last checks drop).
    ``viso_noise`` (ArduPilot's VISO_POS_M_NSE, VISO_YAW_M_NSE) and ``err_norm`` (its version's
    covariance norm, link/autopilots.py) for the noise advice; ``link_kbit_s`` the telemetry
    link's capacity (0: not limited), for the time advice. ``local_clock``
    (``estimator.timebase.MonotonicClock``, the system's by default) is the clock the time-based
    rules read: the vehicle's silence and resume, the heartbeat timeout, the periods of what is
    due to the vehicle (heartbeat, TIMESYNC, rates, origin, STATUSTEXT).
    """

    COUNTERS = ("tx_dropped", "tx_no_vehicle")

    def __init__(self, url: str, system_id: int | None = None, component_id: int = COMP_ID_VIO,
                 target_system: int | None = None, signing_key_file: str | None = None,
                 request_rates: dict[str, float] | None = None,
                 on_twist: Callable[[Twist], None] | None = None,
                 on_event: Callable[[str], None] | None = None,
                 on_attitude: Callable[[Attitude], None] | None = None,
                 on_imu: Callable[[ImuSample], None] | None = None,
                 target_component: int | None = None,
                 signing_link_id: int = 0,
                 destinations: list[str] | tuple = (),
                 timesync_max_rtt_ms: float = TIMESYNC_MAX_RTT_MS,
                 max_speed_m_s: float = DEFAULT_MAX_SPEED,
                 max_rate_rad_s: float = DEFAULT_MAX_RATE,
                 origin_confirm_timeout_s: float = 30.0,
                 on_clock_reset: Callable[[int, str], None] | None = None,
                 on_raw: Callable[[bytes], None] | None = None,
                 send_delay_ms: float = 0.0,
                 on_sent: Callable[[VisionEstimate], None] | None = None,
                 viso_noise: tuple[float, float] = (AP_VISO_POS_M_NSE_MIN, AP_VISO_YAW_M_NSE_MIN),
                 err_norm: str = AP_ERR_NORM_DEFAULT,
                 link_kbit_s: float = 0.0,
                 local_clock: MonotonicClock = SYSTEM_CLOCK):
        device, kwargs = parse_url(url)
        self.url = url
        for name, ident in (("system_id", system_id), ("target_system", target_system),
                            ("target_component", target_component)):
            if ident is not None and not 1 <= int(ident) <= 255:
                raise MavlinkError(f"MAVLink {name}: expected 1-255, got {ident}")
        if not 1 <= int(component_id) <= 255:
            raise MavlinkError(f"MAVLink component_id: expected 1-255, got {component_id}")
        rates = check_rates(request_rates)
        for name, v in (("timesync_max_rtt_ms", timesync_max_rtt_ms), ("max_speed_m_s", max_speed_m_s),
                        ("max_rate_rad_s", max_rate_rad_s), ("origin_confirm_timeout_s", origin_confirm_timeout_s)):
            if not (np.isfinite(v) and v > 0):
                raise MavlinkError(f"MAVLink {name}: expected a number > 0, got {v}")
        if not (np.isfinite(send_delay_ms) and 0.0 <= send_delay_ms <= SEND_DELAY_MAX_MS):
            raise MavlinkError(f"MAVLink send_delay_ms: expected 0 (off) to {SEND_DELAY_MAX_MS:.0f} ms, "
                               f"got {send_delay_ms}")
        if not (np.isfinite(link_kbit_s) and link_kbit_s >= 0):
            raise MavlinkError(f"MAVLink link_kbit_s: expected 0 (not limited) or a number > 0, got {link_kbit_s}")
        if err_norm not in AP_ERR_NORMS:
            raise MavlinkError(f"MAVLink err_norm: expected one of {', '.join(AP_ERR_NORMS)}, got {err_norm!r}")
        for name, v, lo, hi in (("VISO_POS_M_NSE", viso_noise[0], AP_VISO_POS_M_NSE_USABLE_MIN, AP_VISO_POS_M_NSE_MAX),
                                ("VISO_YAW_M_NSE", viso_noise[1], AP_VISO_YAW_M_NSE_MIN, AP_VISO_YAW_M_NSE_MAX)):
            if not (np.isfinite(v) and lo <= v <= hi):
                raise MavlinkError(f"MAVLink viso_noise {name}: expected {lo}-{hi} (what ArduPilot takes), got {v}")
        key = load_signing_key(signing_key_file) if signing_key_file else None
        self.events = Events(on_event)
        self.counters_own = Counters(*self.COUNTERS)
        self.vehicle = Vehicle(self.events, None if system_id is None else int(system_id), int(component_id),
                               None if target_system is None else int(target_system),
                               None if target_component is None else int(target_component), device.startswith("udp"),
                               on_repin=self._on_repin, local_clock=local_clock)
        self.transport = Transport(self.events, device, kwargs, url, self.vehicle,
                                   [parse_destination(d) for d in destinations], key, signing_link_id, on_raw)
        send = self.transport.send
        self.local_clock = local_clock
        self.clock = ClockSync(self.events, send, timesync_max_rtt_ms, on_clock_reset, local_clock)
        self.telemetry = Telemetry(self.events, self.clock, max_speed_m_s, max_rate_rad_s,
                                   on_twist, on_attitude, on_imu)
        self.vision = VisionOutput(self.events, send, self.clock, self.telemetry, lambda: self.vehicle.autopilot,
                                   int(round(float(send_delay_ms) * 1000.0)), on_sent, viso_noise, err_norm,
                                   link_kbit_s * 1000.0 / 8.0)
        self.rates = MessageRates(self.events, send, rates, key is not None)
        self.text = StatusText(send)
        self.origin = Origin(self.events, send, self.clock, origin_confirm_timeout_s, self.vehicle)
        self._handlers: dict[str, Callable] = {
            "HEARTBEAT": self.vehicle.on_HEARTBEAT, "TIMESYNC": self.clock.on_TIMESYNC,
            "COMMAND_ACK": self.rates.on_COMMAND_ACK, "GPS_GLOBAL_ORIGIN": self.origin.on_GPS_GLOBAL_ORIGIN,
            "STATUSTEXT": self.origin.on_STATUSTEXT,
            **self.telemetry.handlers()}
        self._capabilities = (self.transport, self.vehicle, self.clock, self.telemetry, self.vision,
                              self.rates, self.text)
        self._queue: queue.Queue = queue.Queue(QUEUE_SIZE)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._was_connected = False
        self._next_hb = 0.0
        self._next_hb_ask = 0.0

    # ------------------------------------------------------------------ public API
    def start(self) -> None:
        """Open the connection (errors raise here) and spawn the single I/O thread."""
        if self._thread is not None:
            raise RuntimeError("MavlinkLink already started")
        v = self.vehicle
        self.transport.open(v.system_id if v.system_id is not None else (v.target_system or 255), v.component_id)
        self.rates.check_bandwidth(self.transport.kwargs.get("baud"))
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
        self.transport.close()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def connected(self) -> bool:
        """An autopilot heartbeat was seen in the last 3 s."""
        return self.vehicle.connected

    @property
    def port(self) -> int | None:
        """Local port of a UDP/TCP connection (useful with port 0 in tests)."""
        return self.transport.port

    @property
    def recipients(self) -> list[tuple[str, int]]:
        return self.transport.recipients

    def vehicle_time_us(self) -> int | None:
        """Current vehicle clock estimate (us since autopilot boot), None before the first TIMESYNC."""
        return self.clock.now_us()

    def to_vehicle_us(self, local_monotonic_ns: int) -> int | None:
        """Convert a time.monotonic_ns() stamp (e.g. a frame's capture time) to the vehicle clock."""
        return self.clock.to_vehicle_us(local_monotonic_ns)

    def to_vehicle_ns(self, local_monotonic_ns: int) -> float | None:
        return self.clock.to_vehicle_ns(local_monotonic_ns)

    @property
    def timesync_converged(self) -> bool:
        return self.clock.filter.converged

    @property
    def timesync_uncertainty_us(self) -> float | None:
        return self.clock.uncertainty_us

    @property
    def clock_epoch(self) -> int:
        return self.clock.epoch

    @property
    def last_clock_reset(self) -> str | None:
        return self.clock.last_reset

    @property
    def stamps_on_arrival(self) -> bool:
        return self.vision.stamps_on_arrival

    @property
    def origin_state(self) -> str:
        """"none", "sending", "confirmed" (the vehicle keeps reporting it), "lost" (it was, and is gone:
        sent again) or "unconfirmed" (never reported in ``origin_confirm_timeout_s``: asked for only)."""
        return self.origin.state

    @property
    def target_system(self) -> int | None:
        return self.vehicle.target_system

    @property
    def target_component(self) -> int | None:
        return self.vehicle.target_component

    @property
    def vehicle_address(self) -> tuple[str, int] | None:
        return self.vehicle.address

    @property
    def autopilot(self) -> str | None:
        return self.vehicle.autopilot

    @property
    def rate_status(self) -> dict[str, str]:
        return self.rates.status

    @property
    def request_rates(self) -> dict[str, float]:
        return self.rates.request_rates

    @property
    def imu_duplicates(self) -> int:
        return self.telemetry.imu_duplicates

    @property
    def protocol_warning(self) -> str | None:
        return self.transport.protocol_warning

    @property
    def last_error(self) -> str | None:
        """The newest error the link survived (a send, a receive, a malformed message), for a log."""
        return self.transport.last_error

    @last_error.setter
    def last_error(self, text: str | None) -> None:
        self.transport.last_error = text

    @property
    def send_delay_us(self) -> int:
        return self.vision.send_delay_us

    def requested_bytes_per_s(self) -> float:
        """Telemetry this link asks the vehicle for, in bytes/s (full payloads, unsigned)."""
        return self.rates.requested_bytes_per_s()

    def counters(self) -> dict:
        """The status: every capability's counters, then what each says of itself."""
        d: dict = {}
        for cap in self._capabilities:
            d.update(cap.counters.as_dict())
        d.update(self.counters_own.as_dict())
        vision = self.vision.status()
        one_way = self.clock.one_way_ms_min()
        d.update(connected=self.connected, target_system=self.target_system,
                 autopilot=self.autopilot, rates=dict(self.rates.status),
                 vehicle=self.vehicle.status(),
                 recipients=[f"{h}:{p}" for h, p in self.recipients],
                 **self.clock.status(),
                 one_way_ms_min=None if one_way is None else round(one_way, 3),
                 **vision,
                 clock_epoch=self.clock.epoch, last_clock_reset=self.clock.last_reset,
                 **self.origin.status(),
                 requested_bytes_per_s=self.requested_bytes_per_s(),
                 protocol_warning=self.protocol_warning)
        return d

    def send_vision(self, est: VisionEstimate, odometry: bool = False, speed: bool = False,
                    max_age_ms: float | None = None) -> None:
        """Queue one estimate: VISION_POSITION_ESTIMATE, optionally ODOMETRY and VISION_SPEED_ESTIMATE.

        Checked again when it leaves: not sent (counted) when the vehicle clock changed epoch
        since it was queued, when its time is later than the vehicle's now + 50 ms, or when it
        is older than ``max_age_ms`` by then.
        """
        if not isinstance(est, VisionEstimate):
            raise TypeError(f"send_vision: expected VisionEstimate, got {type(est).__name__}")
        if not (np.all(np.isfinite(est.position_ned)) and np.all(np.isfinite(est.rpy))):
            raise ValueError(f"send_vision: non-finite pose at time_us={est.time_us}")
        self._put(("vision", (est, bool(odometry), bool(speed), max_age_ms, self.clock.epoch)))

    def send_statustext(self, text: str, severity: int = mavlink2.MAV_SEVERITY_INFO) -> None:
        """Queue a STATUSTEXT (split into 50-character chunks when longer).

        At most one text a second reaches the autopilot (its GCS shows every one): a text that
        arrives sooner waits, replaced by any newer one that is as severe or more; replaced
        texts are counted, not sent.
        """
        if not 0 <= int(severity) <= 7:
            raise ValueError(f"send_statustext: severity must be a MAV_SEVERITY 0-7, got {severity}")
        self._put(("statustext", (str(text), int(severity))))

    def set_origin(self, lat_deg: float, lon_deg: float, alt_m: float) -> None:
        """Send SET_GPS_GLOBAL_ORIGIN + SET_HOME_POSITION until the vehicle reports the origin, then
        keep asking for it and send it again whenever it is gone (:class:`link.mavlink.text.Origin`)."""
        self.origin.set(lat_deg, lon_deg, alt_m)

    def __getattr__(self, name: str):
        # the message handlers under their old names (_on_ATTITUDE, ...), for callers that feed
        # decoded messages to the link directly
        if name.startswith("_on_") and "_handlers" in self.__dict__:
            h = self.__dict__["_handlers"].get(name[4:])
            if h is not None:
                return h
        raise AttributeError(f"{type(self).__name__!s} has no attribute {name!r}")

    # ------------------------------------------------------------------ the I/O thread
    def _put(self, item) -> None:
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.counters_own.count("tx_dropped")
            return
        self.transport.wake()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                now = self.local_clock.monotonic()
                ready = self._ready()
                if ready:
                    self._poll(now)
                self._drain_queue(now, ready)
                wait = self.vision.release_held() if len(self.vision.held) else float("inf")
                self.transport.receive(self._on_frame, min(RECV_TIMEOUT_S, wait))
                connected = self.connected
                if connected != self._was_connected:
                    self._was_connected = connected
                    self.events.say(f"autopilot system {self.target_system} ({self.autopilot}) "
                                    + ("connected" if connected else "lost: no heartbeat for 3 s"))
        except Exception as e:  # last resort: say why the link died instead of dying silently
            self.last_error = f"I/O thread: {e!r}"
            log.exception("mavlink I/O thread failed")
            self.events.say(f"MAVLink I/O thread failed: {e!r}")

    def _ready(self) -> bool:
        """A vehicle to send to: its system id known, and on UDP somewhere to send."""
        v, t = self.vehicle, self.transport
        ready = v.target_system is not None and (not t.udp or bool(t.recipients))
        if ready and v.system_id is None:
            v.system_id = v.target_system
            t.conn.mav.srcSystem = v.system_id
        return ready

    def _poll(self, now: float) -> None:
        """What is due to the vehicle: heartbeat, TIMESYNC, rate requests, the origin."""
        v = self.vehicle
        if now >= self._next_hb:
            self._next_hb = now + HEARTBEAT_PERIOD_S
            self.transport.send("heartbeat_send", mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                                mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE)
        self.clock.poll(now)
        target = v.target_system
        if target is None:   # _ready() said there is one
            return
        if v.connected:
            self.rates.poll(now, target, v.component)
        self.origin.poll(now, target, v.component)

    def _drain_queue(self, now: float, ready: bool) -> None:
        for _ in range(QUEUE_SIZE):
            try:
                kind, item = self._queue.get_nowait()
            except queue.Empty:
                break
            if not ready:
                self.counters_own.count("tx_no_vehicle")
                continue  # nowhere to send yet; the estimate would be stale anyway
            try:
                if kind == "vision":
                    self.vision.take(item)
                elif kind == "statustext":
                    self.text.queue(*item)
            except (ValueError, TypeError, OverflowError) as e:  # a bad item is dropped, not fatal
                self.last_error = f"send {kind}: {e}"
                self.transport.counters.count("tx_errors")
        self.text.poll(now)

    def _on_repin(self, reason: str) -> None:
        """Another vehicle pinned: the old one's clock and rate answers are void."""
        self.clock.reset(reason)
        self.rates.restart()

    def _ask_heartbeat(self, m, addr) -> None:
        """An autopilot streams but its heartbeat has not pinned it (TagNav started while it flies):
        ask for the heartbeat now (MAV_CMD_REQUEST_MESSAGE, which ArduPilot's
        ``GCS_MAVLINK::handle_command_request_message`` and PX4 answer) rather than wait up to
        its 1 s period; at most once a second. The pin itself is still the heartbeat's."""
        src, comp = m.get_srcSystem(), m.get_srcComponent()
        now = self.local_clock.monotonic()
        if comp != mavlink2.MAV_COMP_ID_AUTOPILOT1 or now < self._next_hb_ask \
                or self.vehicle._config_system not in (None, src):
            return
        self._next_hb_ask = now + HEARTBEAT_PERIOD_S
        args = (src, comp, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0, mavlink2.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0)
        if addr is not None and self.transport.udp:
            self.transport.send_to(addr, "command_long_send", *args)
        else:
            self.transport.send("command_long_send", *args)

    def _on_frame(self, m, t: str, addr) -> None:
        if t != "HEARTBEAT" and not self.vehicle.connected:
            self._ask_heartbeat(m, addr)
        if not self.vehicle.admit(m, t, addr):
            return
        self.clock.heard(self.local_clock.monotonic())
        handler = self._handlers.get(t)
        if handler is not None:
            try:
                handler(m)
            except (ValueError, TypeError, AttributeError, OverflowError) as e:
                self.last_error = f"{t} from {m.get_srcSystem()}/{m.get_srcComponent()}: {e}"
                self.transport.counters.count("rx_malformed")
            if not self.vehicle.streams_seen:
                self.vehicle.note_streams(self.telemetry.used)

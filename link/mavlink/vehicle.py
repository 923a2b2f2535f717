"""Which vehicle the link serves: pinned by system id, component id and (UDP) source address from
its first autopilot heartbeat or from the configuration; every frame from anyone else is counted
and ignored (docs/service.md "Threat model").

A pin taken from a heartbeat holds for good once that vehicle has sent the telemetry TagNav needs
(PIN_PROOF_SAMPLES samples to the motion model); until then it yields to another autopilot's
heartbeat when it has fallen silent (no heartbeat for HEARTBEAT_TIMEOUT_S) or has had PIN_PROVE_S
to show its streams: one unsigned heartbeat sent before the autopilot speaks cannot keep the real
vehicle out (issue 27 item 6). The status lists the pins replaced and why.
"""
from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable

from estimator.timebase import SYSTEM_CLOCK, MonotonicClock
from link.mavlink.wire import Counters, Events, call, mavlink2

HEARTBEAT_TIMEOUT_S = 3.0
PIN_PROVE_S = 5.0              # a heartbeat pin without the telemetry TagNav needs yields after this long
PIN_PROOF_SAMPLES = 3          # ... or holds for good once this many samples reached the motion model
PIN_REPLACED_KEPT = 4          # replaced pins listed in the status

# Heartbeat types that are not an autopilot (never learnt as the target vehicle).
NOT_AUTOPILOT_TYPES = {mavlink2.MAV_TYPE_GCS, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                       mavlink2.MAV_TYPE_CAMERA, mavlink2.MAV_TYPE_GIMBAL, mavlink2.MAV_TYPE_ADSB}
AUTOPILOT_NAMES = {mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA: "ArduPilot", mavlink2.MAV_AUTOPILOT_PX4: "PX4",
                   mavlink2.MAV_AUTOPILOT_GENERIC: "generic"}


def is_autopilot(m) -> bool:
    return m.autopilot != mavlink2.MAV_AUTOPILOT_INVALID and m.type not in NOT_AUTOPILOT_TYPES


class Vehicle:
    """The pinned vehicle: ``target_system`` / ``target_component`` (None = the first autopilot
    heartbeat's, then pinned), its address, which autopilot it is, and whether it is connected."""

    COUNTERS = ("rx_other_system", "rx_other_component", "rx_other_address", "rx_handled", "vehicle_repins")

    def __init__(self, events: Events, system_id: int | None, component_id: int,
                 target_system: int | None, target_component: int | None, udp: bool,
                 on_repin: Callable[[str], None] | None = None, local_clock: MonotonicClock = SYSTEM_CLOCK):
        self.events = events
        self.local_clock = local_clock         # the heartbeat timeout and the pin's proof read it
        self.counters = Counters(*self.COUNTERS)
        self.system_id = system_id             # our own (None: the vehicle's, once known)
        self._own_id_configured = system_id is not None
        self.component_id = component_id
        self.on_repin = on_repin               # another vehicle pinned: whatever was learnt of the old one is void
        self.streams_seen = False              # the pinned vehicle sent the telemetry TagNav needs
        self._pinned_at: float | None = None
        self.replaced: deque[dict] = deque(maxlen=PIN_REPLACED_KEPT)
        self.target_system = target_system
        self.target_component = target_component
        self._config_system = target_system
        self._config_component = target_component
        self._udp = udp
        self.address: tuple[str, int] | None = None
        self.pinned_by: str | None = "config" if target_system is not None else None
        self.autopilot: str | None = None
        self.system_status: int | None = None   # MAV_STATE of the last autopilot heartbeat
        self._last_hb_local: float | None = None

    @property
    def connected(self) -> bool:
        """An autopilot heartbeat was seen in the last 3 s."""
        t = self._last_hb_local
        return t is not None and self.local_clock.monotonic() - t < HEARTBEAT_TIMEOUT_S

    @property
    def provisional(self) -> bool:
        """Pinned from a heartbeat, and no telemetry TagNav needs seen from it yet."""
        return self.pinned_by == "heartbeat" and not self.streams_seen

    def note_streams(self, samples: int) -> None:
        """``samples`` of the pinned vehicle's telemetry reached the motion model on its clock."""
        if not self.streams_seen and samples >= PIN_PROOF_SAMPLES:
            self.streams_seen = True
            if self.pinned_by == "heartbeat":
                self.events.say(f"vehicle: system {self.target_system} sends the telemetry TagNav needs; "
                                "pinned for good")

    @property
    def component(self) -> int:
        """The component commands go to."""
        return self.target_component if self.target_component is not None else mavlink2.MAV_COMP_ID_AUTOPILOT1

    def admit(self, m, t: str, addr) -> bool:
        """Whether a decoded frame is the vehicle's (a heartbeat may pin it first); others counted."""
        src, comp = m.get_srcSystem(), m.get_srcComponent()
        if t == "HEARTBEAT":
            self._maybe_pin(m, src, comp, addr)
        if src != self.target_system or (src == self.system_id and comp == self.component_id):
            self.counters.count("rx_other_system")
            return False
        if self.target_component is not None and comp != self.target_component:
            self.counters.count("rx_other_component")
            return False
        if addr is not None and self.address is not None and addr != self.address:
            self.counters.count("rx_other_address")
            self.events.once("addr", f"frames claiming to be system {src} component {comp} from "
                                     f"{addr[0]}:{addr[1]}, not the vehicle's {self.address[0]}:"
                                     f"{self.address[1]}: ignored")
            return False
        if self._udp and self.address is None:
            self.counters.count("rx_other_address")   # the vehicle's own heartbeat has not told us where it is
            return False
        self.counters.count("rx_handled")
        return True

    def _maybe_pin(self, m, src: int, comp: int, addr) -> None:
        """The vehicle: the first autopilot heartbeat matching the configured ids, then pinned.

        Its address (UDP) is re-learnt only after the vehicle fell silent for 3 s (a reconnect
        from a new port), never while it is connected.
        """
        if not is_autopilot(m):
            return
        if self._config_system is not None and src != self._config_system:
            return
        if self._config_component is not None and comp != self._config_component:
            return
        if self.target_system is None or self.target_component is None \
                or (self._udp and self.address is None):
            if self.target_system is None:
                self.pinned_by = "heartbeat"
            self.target_system, self.target_component = src, comp
            self.address = addr
            self._pinned_at = self.local_clock.monotonic()
            where = "" if addr is None else f" at {addr[0]}:{addr[1]}"
            self.events.say(f"vehicle: system {src} component {comp}{where} (from its heartbeat; pinned)")
            return
        if (src, comp) != (self.target_system, self.target_component) and self.provisional:
            now = self.local_clock.monotonic()
            if not self.connected:
                why = f"no heartbeat from it for {HEARTBEAT_TIMEOUT_S:.0f} s"
            elif self._pinned_at is not None and now - self._pinned_at >= PIN_PROVE_S:
                why = f"{now - self._pinned_at:.1f} s after it was pinned"
            else:
                return
            self._repin(src, comp, addr, f"never sent the telemetry TagNav needs; {why}")
            return
        if (src, comp) == (self.target_system, self.target_component) and addr is not None \
                and addr != self.address and not self.connected:
            old = self.address
            self.address = addr
            where = "" if old is None else f"{old[0]}:{old[1]} -> "
            self.events.say(f"vehicle address {where}{addr[0]}:{addr[1]} (after 3 s of silence)")

    def _repin(self, src: int, comp: int, addr, reason: str) -> None:
        old = self.address
        gone = dict(system_id=self.target_system, component_id=self.target_component,
                    address=None if old is None else f"{old[0]}:{old[1]}", reason=reason)
        self.replaced.append(gone)
        self.counters.count("vehicle_repins")
        self.target_system, self.target_component, self.address = src, comp, addr
        self._pinned_at = self.local_clock.monotonic()
        self._last_hb_local = None
        self.autopilot = None
        self.system_status = None
        self.streams_seen = False
        if not self._own_id_configured:
            self.system_id = None              # ours follows the vehicle's (set again when ready)
        where = "" if addr is None else f" at {addr[0]}:{addr[1]}"
        text = (f"vehicle: system {gone['system_id']} component {gone['component_id']} replaced by system {src} "
                f"component {comp}{where}: the first {reason}")
        self.events.say(text, logging.WARNING)
        call(self.on_repin, text)

    def on_HEARTBEAT(self, m) -> None:
        if not is_autopilot(m):
            return
        self._last_hb_local = self.local_clock.monotonic()
        self.system_status = int(m.system_status)
        # MAVSDK-based vehicles also send a generic heartbeat: keep the specific flavour once known.
        name = AUTOPILOT_NAMES.get(m.autopilot, f"autopilot {m.autopilot}")
        if self.autopilot in (None, "generic"):
            self.autopilot = name

    def status(self) -> dict:
        a = self.address
        return dict(system_id=self.target_system, component_id=self.target_component,
                    address=None if a is None else f"{a[0]}:{a[1]}", pinned_by=self.pinned_by,
                    streams_seen=self.streams_seen, replaced=list(self.replaced))

"""The service's outputs on Zenoh: the session of ``[bus]`` with its queryables and guard, and
the ROS 2 publisher of ``bus.ros2``. Both are outputs: a failure to open one is reported and
the service runs on without it."""
from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

from gcs.config import Config, bus_config
from link.bus import Bus, BusConfig
from link.ros2 import Ros2Publisher

log = logging.getLogger("tagnav.service")


def bus_settings(cfg: Config) -> BusConfig:
    """``link.bus.BusConfig`` of ``cfg``'s [bus] table, its files resolved against the config."""
    return bus_config(vars(cfg.bus), cfg.resolve)


def video_bus(cfg: Config, bus: Bus | None, source: str) -> dict[str, Any]:
    """A ``zenoh:`` video source subscribes on the service's bus session, or on one opened from ``[bus]``."""
    if not source.startswith("zenoh:"):
        return {}
    if bus is not None:
        return dict(bus=bus)
    return dict(bus_config=bus_settings(cfg), vehicle_id=cfg.service.vehicle_id)


def open_bus(cfg: Config, status: Callable[[], dict], map_payload: Callable[[], dict],
             on_error: Callable[[str], None]) -> tuple[Bus | None, Ros2Publisher | None]:
    """The bus session serving ``status`` and ``map``, and the ROS 2 publisher if ``bus.ros2``
    asks for one; None for what could not be opened (``on_error`` says why)."""
    try:
        bus = Bus(bus_settings(cfg), cfg.service.vehicle_id)
        bus.serve("status", status)
        bus.serve("map", map_payload)
        bus.liveliness_token("service")
        bus.guard(on_impostor=on_error)  # another session answering for us: logged once, in the status
        log.info("bus: Zenoh session id %s (consumers check query replies against it, docs/bus.md)", bus.zid)
    except Exception as exc:  # the bus is an output; the vehicle still gets its vision
        on_error(f"bus: cannot open Zenoh session ({exc}); continuing without the bus")
        return None, None
    b = cfg.bus
    if not b.ros2:
        return bus, None
    try:
        ros2 = Ros2Publisher(bus, b.ros2, b.ros2_keys, namespace=b.ros2_namespace or "",
                             domain_id=b.ros2_domain_id, frame_id=b.ros2_frame_id,
                             child_frame_id=b.ros2_child_frame_id)
    except Exception as exc:  # the JSON bus stays up
        on_error(f"bus: ROS 2 publisher: {exc}; continuing with JSON only")
        return bus, None
    log.info("bus: ROS 2 %s on %s", ", ".join(b.ros2),
             ", ".join(k for ks in ros2.info()["keys"].values() for k in ks))
    return bus, ros2


class Ros2Handoff:
    """ROS 2 gets a pose only once the link sent its estimate to the autopilot: a pose handed to
    the link waits here for the link's ``on_sent`` (its I/O thread) of the same ``usec``, or the
    other way round when the estimate left first. A pose whose estimate the link's last checks
    dropped is never published (counted as ``withheld`` once 64 newer ones wait)."""

    MAX_WAITING = 64

    def __init__(self, publish: Callable[[dict], None]) -> None:
        self._publish = publish
        self._wait: dict[int, dict | None] = {}   # usec -> pose handed to the link (None: it left first)
        self._lock = threading.Lock()

    def handed(self, pose: dict, usec: int, ros2: Ros2Publisher) -> None:
        """The pose of an estimate handed to the link."""
        dropped = 0
        with self._lock:
            left = usec in self._wait and self._wait.pop(usec) is None
            if not left:
                self._wait[usec] = pose
            while len(self._wait) > self.MAX_WAITING:
                dropped += self._wait.pop(next(iter(self._wait))) is not None
        ros2.counters["withheld"] += dropped
        if left:
            self._publish(pose)

    def sent(self, usec: int) -> None:
        """The link's on_sent: the estimate of ``usec`` left for the autopilot."""
        with self._lock:
            pose = self._wait.pop(usec, None)
            if pose is None:   # it left before the pose was made
                self._wait[usec] = None
        if pose is not None:
            self._publish(pose)

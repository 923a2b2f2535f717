"""The service's outputs on Zenoh: the session of ``[bus]`` with its queryables and guard, the
ROS 2 publisher of ``bus.ros2``, and what the service publishes on them (:class:`BusOutputs`).
Both are outputs: a failure to open one is reported and the service runs on without it."""
from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from estimator.core import FrameResult
from gcs.config import Config, bus_config
from link.bus import Bus, BusConfig
from link.mavlink import MavlinkLink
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


class BusOutputs:
    """What :class:`gcs.service.Service` publishes on the bus and ROS 2 (the attributes below are
    the service's): each frame's pose and detections, the audit, and the ROS 2 pose once the
    link sent its estimate. A failed publish is reported (``_error``) and the service goes on."""

    cfg: Config
    link: MavlinkLink | None
    bus: Bus | None
    ros2: Ros2Publisher | None
    _ros2_handoff: Ros2Handoff
    _error: Callable[..., None]
    _pose_payload: Callable[[FrameResult], dict[str, Any]]

    def _publish_result(self, res: FrameResult, sent: bool) -> None:
        """A frame's (or forecast's) pose, ``sent``: its estimate went to the autopilot; and its detections."""
        if self.bus is None:
            return
        if res.pose is not None:
            payload = dict(self._pose_payload(res), sent=sent)
            self._publish("pose", payload)
            if self.ros2 is not None:
                if payload["sent"] and res.estimate is not None:   # published once the link sent it
                    self._ros2_after_link(payload, int(res.estimate.time_us))   # (its last checks may drop it)
                else:
                    self._publish_ros2(payload)
        if self.cfg.bus.publish_detections and res.seq >= 0:
            self._publish("detections", dict(time_us=res.capture_time_us, frame_seq=res.seq,
                                             detections=res.detections))

    def _publish_audit(self, payload: dict) -> None:
        if self.bus is not None:
            self._publish("audit", payload)

    def _publish(self, topic: str, payload: dict) -> None:
        if self.bus is None:
            return
        try:
            self.bus.publish(topic, payload)
        except Exception as exc:
            self._error(f"bus publish {topic}: {exc}")

    def _ros2_after_link(self, pose: dict, usec: int) -> None:
        """A pose handed to the link reaches ROS 2 once the link sent its estimate."""
        if self.ros2 is not None:
            self._ros2_handoff.handed(pose, usec, self.ros2)

    def _on_link_sent(self, est) -> None:
        """The link's on_sent (its I/O thread): the estimate left for the autopilot."""
        if self.ros2 is not None:
            self._ros2_handoff.sent(int(est.time_us))

    def _publish_ros2(self, pose: dict) -> None:
        """The pose as ROS 2 messages, stamped with the capture time on the clock of
        ``bus.ros2_stamp`` (``unix``: the vehicle clock mapped through this host's now)."""
        t_us = pose["time_us"]
        if self.ros2 is None:
            return
        stamp_ns: int | None
        if self.cfg.bus.ros2_stamp == "vehicle":
            stamp_ns = int(t_us) * 1000
        else:
            vnow = self.link.vehicle_time_us() if self.link is not None else None
            stamp_ns = None if vnow is None else time.time_ns() - (int(vnow) - int(t_us)) * 1000
        try:
            self.ros2.publish(pose, stamp_ns)
        except Exception as exc:
            self.ros2.counters["errors"] += 1
            self._error(f"bus publish ROS 2 pose: {exc}")

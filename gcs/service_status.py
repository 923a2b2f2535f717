"""What the service says about itself: the status (bus ``status`` query, logs, recordings,
tests), what it still waits for before it can send vision, and the pose and map payloads."""
from __future__ import annotations

import time
from typing import Any

import numpy as np

from estimator.core import COASTING, INITIALIZING, LOST, TRACKING, EstimatorCore, FrameResult
from estimator.tagmap import TagMap
from gcs.config import Config
from gcs.service_audit import AuditFeed
from link.bus import Bus
from link.mavlink import MavlinkLink
from link.ros2 import Ros2Publisher
from link.video import VideoSource


def pose_payload(res: FrameResult, reset_counter: int) -> dict[str, Any]:
    """The bus ``pose`` message of a frame result with a pose."""
    p = res.pose
    assert p is not None
    return dict(time_us=res.capture_time_us, frame_seq=res.seq, state=res.state,
                reset_counter=reset_counter,
                position_map=np.asarray(p["position_map"]).tolist(),
                position_ned=np.asarray(p["position_ned"]).tolist(),
                rpy_ned=np.asarray(p["rpy_ned"]).tolist(),
                q_ned=np.asarray(p["q_ned"]).tolist(),
                covariance_ned=np.asarray(p["cov_xyz_rpy_ned"]).tolist(),
                sent=res.estimate is not None,
                tags_used=[d["id"] for d in res.detections if d["used"]])


def map_payload(tagmap: TagMap) -> dict[str, Any]:
    """The bus ``map`` query's answer: the tag map the service runs on."""
    return dict(family=tagmap.family, tags=[
        dict(id=t.id, size=t.size, T_it=np.asarray(t.T_it).tolist(), Sigma=np.asarray(t.Sigma).tolist())
        for t in tagmap.tags.values()])


class StatusMixin:
    """The status part of :class:`gcs.service.Service` (the attributes below are the service's)."""

    cfg: Config
    core: EstimatorCore
    tagmap: TagMap
    link: MavlinkLink | None
    video: VideoSource | None
    videos: list[VideoSource]
    bus: Bus | None
    ros2: Ros2Publisher | None
    audit_feed: AuditFeed | None
    sent: int
    not_sent: dict[str, int]
    latencies_ms: list[float]
    errors: list[str]
    started: float
    clock_resets: int
    frames_before_clock_reset: int
    step_failures: int

    def waiting_for(self) -> list[str]:
        """What the service still waits for before it can send vision (empty when it sends)."""
        if self.core.state in (TRACKING, COASTING):
            return []
        out = []
        if self.link is None or not self.link.connected:
            out.append(f"an autopilot heartbeat on {self.cfg.mavlink.url}")
        elif self.link.vehicle_time_us() is None:
            out.append("time sync with the vehicle (TIMESYNC answers)")
        decoded = False
        sources: list[VideoSource | None] = list(self.videos) or [None]
        for e, src in zip(self.cfg.cameras, sources):
            vc = src.counters() if src is not None else {}
            decoded |= bool(vc.get("decoded"))
            if not vc.get("decoded"):
                out.append(f"video on {e.video.source}" + (f" (camera {e.name})" if len(self.cfg.cameras) > 1 else "")
                           + (f" ({vc['video_error']})" if vc.get("video_error") else ""))
        if decoded and self.core.state == INITIALIZING:
            out.append(f"a frame with {self.cfg.filter.init_min_tags} known tag(s) of the map in view")
        elif decoded and self.core.state == LOST:
            out.append("tags in view to re-initialise")
        return out

    def _pose_payload(self, res: FrameResult) -> dict[str, Any]:
        return pose_payload(res, self.core.reset_counter)

    def _map_payload(self) -> dict[str, Any]:
        return map_payload(self.tagmap)

    def status(self) -> dict[str, Any]:
        """What the service is doing, for the bus, logs and tests."""
        lat = np.array(self.latencies_ms[-300:]) if self.latencies_ms else None
        feed = self.audit_feed
        return dict(
            state=self.core.state, waiting_for=self.waiting_for(), reset_counter=self.core.reset_counter,
            mode=self.cfg.filter.mode,
            uptime_s=round(time.monotonic() - self.started, 3), link_connected=bool(self.link and self.link.connected),
            estimates_sent=self.sent, estimates_not_sent=dict(self.not_sent), core=dict(self.core.counters),
            # the least latency: what ArduPilot's jitter correction anchors on (VISO_DELAY_MS, docs/setup-ardupilot.md)
            latency_ms_min=None if lat is None else float(lat.min()),
            latency_ms_p50=None if lat is None else float(np.percentile(lat, 50)),
            latency_ms_p95=None if lat is None else float(np.percentile(lat, 95)),
            video=self.video.counters() if self.video else None, video_state=getattr(self.video, "state", None),
            cameras=[dict(name=ch.name, source=e.video.source, core=dict(ch.counters),
                          video=self.videos[k].counters() if k < len(self.videos) else None,
                          errors=[ch.frame_size_error] if ch.frame_size_error else [])
                     for k, (ch, e) in enumerate(zip(self.core.channels, self.cfg.cameras))],
            mavlink=self.link.counters() if self.link else None,
            tags_looking_moved=sorted(set(self.core.tags_looking_moved()) | set(feed.audit.moved if feed else [])),
            audit=None if feed is None else feed.status(),
            clock_resets=self.clock_resets, frames_before_clock_reset=self.frames_before_clock_reset,
            errors=list(self.errors[-5:]), step_failures=self.step_failures,
            bus=self.bus.info() if self.bus is not None else None,
            ros2=self.ros2.info() if self.ros2 is not None else None,
        )

"""The live tag audit beside the service: which frames it gets (at most ``audit.rate_hz``, with
the prediction segments of the frames left out), the queue to its thread, and that thread."""
from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from estimator.smoother import OnlineAudit
from estimator.core import COASTING, TRACKING, EstimatorCore, FrameResult

log = logging.getLogger("tagnav.service")


@dataclass(frozen=True)
class AuditItem:
    """One frame handed to the audit thread."""
    t_s: float                  # capture time, vehicle clock, seconds
    segments: list              # the prediction segments since the last frame fed
    known: list                 # the frame's detections of known tags
    stale_telemetry: bool       # the twists were not the motion: the audit starts a new window
    looking_moved: list[int]    # tags the filter sees as moved at this frame


class AuditFeed:
    """Frames to the live audit (:meth:`feed`, estimator thread) and its runs (:meth:`run`, its
    own thread). ``publish(payload)`` gets each run's result; ``on_error(msg)`` its failures."""

    def __init__(self, audit: OnlineAudit, rate_hz: float, on_error: Callable[[str], None],
                 publish: Callable[[dict[str, Any]], None]):
        self.audit = audit
        self.rate_hz = rate_hz
        self.dropped = 0
        self._q: queue.Queue[AuditItem | None] = queue.Queue(maxsize=300)   # None: look at the stop event
        self._pending: list = []                          # segments of the frames left out since the last fed
        self._last: tuple[float, set[int]] | None = None  # (time s, ids looking moved) of the last frame fed
        self._on_error = on_error
        self._publish = publish

    def feed(self, res: FrameResult, core: EstimatorCore) -> None:
        """Hand a tracking or coasting frame to the audit, at most audit.rate_hz a second: a frame
        left out passes its prediction segments on to the next one fed, so the segments still
        span the time between the frames the audit gets. Always fed: a frame with stale
        telemetry and one where a tag starts looking moved (both restart the audit's window)."""
        if res.state not in (TRACKING, COASTING):
            self._pending = []    # the next frame fed starts a new window (a gap), as it should
            return
        t_s = res.capture_time_us * 1e-6
        segments = self._pending + list(core.last_segments)
        moved = core.tags_looking_moved()
        last = self._last
        if (last is not None and not res.stale_telemetry and 0.0 <= t_s - last[0] < 0.75 / self.rate_hz
                and set(moved) <= last[1]):
            self._pending = segments
            return
        self._pending = []
        self._last = (t_s, set(moved))
        try:  # stale telemetry: the twists are not the motion, so the audit starts a new window
            self._q.put_nowait(AuditItem(t_s, segments, res.known, res.stale_telemetry, list(moved)))
        except queue.Full:  # the audit is behind: it skips frames, the vision feed does not wait
            self.dropped += 1

    def run(self, stop: threading.Event) -> None:
        """The live tag audit, in its own thread (a run takes ~0.3 s every audit.every_s)."""
        while not stop.is_set():
            try:
                item = self._q.get(timeout=0.2)
            except queue.Empty:
                continue
            if item is None:
                continue
            if item.stale_telemetry:
                self.audit.frames.clear()
                continue
            try:
                payload = self.audit.add_frame(item.t_s, item.segments, item.known, item.looking_moved)
            except Exception as exc:  # survive and say so
                self._on_error(f"audit: {type(exc).__name__}: {exc}")
                continue
            if payload is not None and not stop.is_set():   # a run that ends after the stop goes unsaid
                if payload.get("moved"):
                    log.warning("audit at t = %.1f s: tag(s) %s look moved", item.t_s, payload["moved"])
                self._publish(payload)

    def wake(self) -> None:
        """End :meth:`run`'s wait for a frame (it then sees its stop event); a full queue means it
        is not waiting."""
        try:
            self._q.put_nowait(None)
        except queue.Full:
            pass

    def status(self) -> dict[str, Any]:
        a = self.audit
        return dict(runs=a.n_runs, failed=a.n_failed, restarts=a.n_restarts, gaps=a.n_gaps,
                    frames_skipped=self.dropped, moved=a.moved)

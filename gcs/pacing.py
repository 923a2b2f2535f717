"""When the estimator thread forecasts: when a video gap calls for the next forecast (forecasts
keep the autopilot taking vision while no frame comes), and how long it waits for a frame."""
from __future__ import annotations

import time

from link.autopilots import AP_VISUALODOM_TIMEOUT_MS, PX4_EV_TIMEOUT_US

COAST_RATE_HZ = 25.0      # forecasts during a video gap (PX4 restarts vision fusion on samples < 200 ms apart)
# The first forecast of a video gap. A forecast carries nothing the autopilot's own IMU does not
# (in a GPS-denied vehicle TagNav's twists are the autopilot's velocity fed back) and it is further
# off than a frame estimate, so it is sent only when the autopilot would otherwise stop taking
# vision: before ArduPilot calls it unhealthy (300 ms) and PX4 stops fusing it (400 ms), with room
# for the link's delay and jitter.
COAST_LINK_ROOM_S = 0.1
COAST_AFTER_S = min(AP_VISUALODOM_TIMEOUT_MS * 1e-3, PX4_EV_TIMEOUT_US * 1e-6) - COAST_LINK_ROOM_S
IDLE_WAIT_S = 0.01        # the estimator thread's wait for a frame when a forecast is due or cannot go out
IDLE_WAIT_MAX_S = 0.05    # ... and at most, so status and stop are seen


class FramePacing:
    """The frames' pace (monotonic seconds) and the forecasts' schedule during a gap."""

    def __init__(self, now: float):
        self.last_frame_at = now
        self.last_coast_at = 0.0

    def frame(self, now: float) -> None:
        """A frame is processed at ``now``."""
        self.last_frame_at = now

    def coast_due_at(self) -> float:
        """When the next forecast is due (monotonic s): ``COAST_AFTER_S`` after the last frame,
        inside both autopilots' vision timeouts (a shorter gap, such as the frames a lossy link
        refuses until the next key frame, is left to the autopilot's IMU; a camera slower than
        1 / COAST_AFTER_S gets forecasts between its frames), then at COAST_RATE_HZ."""
        return max(self.last_frame_at + COAST_AFTER_S, self.last_coast_at + 1.0 / COAST_RATE_HZ)

    def frame_wait_s(self) -> float:
        """How long the estimator thread waits for a frame: until a forecast would be due, at
        most IDLE_WAIT_MAX_S; IDLE_WAIT_S when one is due already (or cannot go out). A frame
        ends the wait at once, so while frames flow the thread wakes once a frame, not every
        IDLE_WAIT_S."""
        wait = self.coast_due_at() - time.monotonic()
        return IDLE_WAIT_S if wait < 1e-3 else min(IDLE_WAIT_MAX_S, wait)

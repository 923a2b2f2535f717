"""When the estimator thread forecasts: the running time between frames, and when a video gap
calls for the next forecast (forecasts keep the autopilot fed while no frame comes)."""
from __future__ import annotations

import time

from link.autopilots import AP_VISUALODOM_TIMEOUT_MS

COAST_RATE_HZ = 25.0      # forecasts during a video gap (PX4 restarts vision fusion on samples < 200 ms apart)
# The first forecast of a gap comes 2.5 frame intervals after the last frame, and at most half of
# ArduPilot's 300 ms vision timeout after it (PX4's is 400 ms): the other half is room for the
# link's delay and jitter. A later first forecast (200 ms) was flown in ArduCopter's SITL and not
# kept: no better over the wifi profile, and through a 1 s video gap EKF3 was 1.00-1.01 cm against
# 0.96-0.97 (docs/setup-ardupilot.md, section 9).
COAST_AFTER_MAX_S = AP_VISUALODOM_TIMEOUT_MS * 1e-3 / 2
COAST_AFTER_MIN_S = 0.05
IDLE_WAIT_S = 0.01        # the estimator thread's wait for a frame when a forecast is due or cannot go out
IDLE_WAIT_MAX_S = 0.05    # ... and at most, so status and stop are seen


class FramePacing:
    """The frames' pace (monotonic seconds) and the forecasts' schedule during a gap."""

    def __init__(self, now: float):
        self.last_frame_at = now
        self.last_coast_at = 0.0
        self.frame_interval_s = 1.0 / 30.0   # running estimate of the time between frames

    def frame(self, now: float) -> None:
        """A frame is processed at ``now``."""
        if 0.0 < now - self.last_frame_at < 0.5:
            self.frame_interval_s += 0.05 * (now - self.last_frame_at - self.frame_interval_s)
        self.last_frame_at = now

    def coast_due_at(self) -> float:
        """When the next forecast is due (monotonic s): 2.5 frame intervals after the last frame
        (``COAST_AFTER_MIN_S``-``COAST_AFTER_MAX_S``, 50-150 ms), then at COAST_RATE_HZ. 2.5
        intervals let a 15 Hz camera's late frame (2.5 x 67 ms) arrive before the state flips to
        coasting and back; a camera slower than 1 / COAST_AFTER_MAX_S gets forecasts between its
        frames."""
        gap_s = min(COAST_AFTER_MAX_S, max(COAST_AFTER_MIN_S, 2.5 * self.frame_interval_s))
        return max(self.last_frame_at + gap_s, self.last_coast_at + 1.0 / COAST_RATE_HZ)

    def frame_wait_s(self) -> float:
        """How long the estimator thread waits for a frame: until a forecast would be due, at
        most IDLE_WAIT_MAX_S; IDLE_WAIT_S when one is due already (or cannot go out). A frame
        ends the wait at once, so while frames flow the thread wakes once a frame, not every
        IDLE_WAIT_S."""
        wait = self.coast_due_at() - time.monotonic()
        return IDLE_WAIT_S if wait < 1e-3 else min(IDLE_WAIT_MAX_S, wait)

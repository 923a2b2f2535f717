"""When the service forecasts through a video gap (gcs.pacing): soon after a frame is overdue,
inside both autopilots' vision timeouts, and then often enough for PX4 to restart its fusion."""
from __future__ import annotations

import numpy as np

from gcs.pacing import COAST_AFTER_MAX_S, COAST_AFTER_MIN_S, COAST_RATE_HZ, FramePacing
from link.autopilots import AP_VISUALODOM_TIMEOUT_MS, PX4_EV_MAX_INTERVAL_US, PX4_EV_TIMEOUT_US


def schedule(frames: list[float], until: float, step: float = 1e-3) -> tuple[list[float], list[float]]:
    """The estimator thread's schedule, stepped on its clock: (frame times, forecast times)."""
    pacing, forecasts = FramePacing(frames[0]), []
    pending = sorted(frames)
    for now in np.arange(frames[0], until, step):
        while pending and pending[0] <= now + 1e-12:
            pacing.frame(pending.pop(0))
        if now >= pacing.coast_due_at():
            pacing.last_coast_at = now
            forecasts.append(float(now))
    return frames, forecasts


def test_the_first_forecast_comes_inside_both_autopilots_timeouts_with_room_for_the_link():
    assert 2 * COAST_AFTER_MAX_S <= AP_VISUALODOM_TIMEOUT_MS * 1e-3 + 1e-12
    assert 2 * COAST_AFTER_MAX_S <= PX4_EV_TIMEOUT_US * 1e-6
    assert 1.0 / COAST_RATE_HZ < PX4_EV_MAX_INTERVAL_US * 1e-6   # forecasts restart PX4's fusion


def test_a_gap_gets_its_first_forecast_after_two_and_a_half_frames_then_the_coast_rate():
    t30 = list(np.arange(0.0, 2.0, 1 / 30))       # 30 Hz, a 1 s dropout, 30 Hz again
    after = list(np.arange(3.0, 3.5, 1 / 30))
    frames, forecasts = schedule(t30 + after, 3.5)
    last = max(t for t in frames if t < 2.5)
    gap = [f for f in forecasts if last < f < 3.0]
    assert abs(gap[0] - (last + 2.5 / 30)) < 5e-3, (gap[0] - last)
    assert np.max(np.diff(gap)) <= 1 / COAST_RATE_HZ + 2e-3
    assert not [f for f in forecasts if f < last or f > 3.0]   # none while frames flow
    every = np.sort(np.array(frames + forecasts))
    assert np.max(np.diff(every)) <= COAST_AFTER_MAX_S + 2e-3


def test_a_camera_slower_than_the_longest_onset_gets_forecasts_between_its_frames():
    frames, forecasts = schedule(list(np.arange(0.0, 3.0, 0.25)), 3.0)   # 4 Hz
    every = np.sort(np.array(frames + forecasts))
    assert len(forecasts) > 0 and np.max(np.diff(every)) <= COAST_AFTER_MAX_S + 2e-3
    frames, forecasts = schedule(list(np.arange(0.0, 3.0, 1 / 120)), 3.0)   # 120 Hz: never sooner than the floor
    assert forecasts == [] and COAST_AFTER_MIN_S > 2.5 / 120

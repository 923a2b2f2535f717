"""When the service forecasts through a video gap (gcs.pacing): only when the autopilot would
otherwise stop taking vision, and then often enough for both autopilots."""
from __future__ import annotations

import numpy as np

from gcs.pacing import COAST_AFTER_S, COAST_LINK_ROOM_S, COAST_RATE_HZ, FramePacing
from link.autopilots import AP_VISUALODOM_TIMEOUT_MS, PX4_EV_MAX_INTERVAL_US, PX4_EV_TIMEOUT_US


def samples(frames: list[float], until: float, step: float = 1e-3) -> tuple[list[float], list[float]]:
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
    assert COAST_AFTER_S + COAST_LINK_ROOM_S <= AP_VISUALODOM_TIMEOUT_MS * 1e-3 + 1e-12
    assert COAST_AFTER_S + COAST_LINK_ROOM_S <= PX4_EV_TIMEOUT_US * 1e-6 + 1e-12
    assert 1.0 / COAST_RATE_HZ < PX4_EV_MAX_INTERVAL_US * 1e-6   # forecasts restart PX4's fusion


def test_a_short_gap_is_left_to_the_autopilot_and_a_long_one_is_fed_at_the_coast_rate():
    # 30 Hz, then the frames a lossy link refuses until the next key frame (5 frames: 0.2 s), then
    # 30 Hz again, then a 1 s dropout
    t30 = list(np.arange(0.0, 1.0, 1 / 30))
    refused = list(np.arange(1.0 + 5 / 30, 2.0, 1 / 30))
    after = list(np.arange(3.0, 3.5, 1 / 30))
    frames, forecasts = samples(t30 + refused + after, 3.5)
    short = [f for f in forecasts if f < 2.0]
    assert short == []                                   # a 0.2 s hole gets no forecast
    gap = [f for f in forecasts if 2.0 <= f < 3.0]
    last = max(t for t in frames if t < 2.0)
    assert abs(gap[0] - (last + COAST_AFTER_S)) < 2e-3
    assert np.max(np.diff(gap)) <= 1 / COAST_RATE_HZ + 2e-3
    assert not [f for f in forecasts if f > 3.0]         # frames again: no forecast between them
    every = np.sort(np.array(frames + forecasts))
    assert np.max(np.diff(every)) <= COAST_AFTER_S + 2e-3   # never longer without a sample


def test_a_camera_slower_than_the_first_forecast_gets_forecasts_between_its_frames():
    frames, forecasts = samples(list(np.arange(0.0, 3.0, 0.25)), 3.0)   # 4 Hz
    every = np.sort(np.array(frames + forecasts))
    assert len(forecasts) > 0
    assert np.max(np.diff(every)) <= COAST_AFTER_S + 2e-3

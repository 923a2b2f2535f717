"""When an autopilot thinks an external-vision sample was valid: PX4's and ArduPilot's time rules.

An estimate's ``usec`` is the sender's time of validity. Neither autopilot fuses it at that
number as is; each maps it onto its own clock first, and what the EKF then fuses is the
estimate *at the mapped time*. The classes here redo that mapping as the autopilots' sources
do, on plain integers (no sockets, no clocks read), so they run on simulated time in tests
and inside :class:`link.fakevehicle.autopilot.FakeAutopilot` on real time.

PX4 (PX4/PX4-Autopilot):

- ``src/lib/timesync/Timesync.cpp`` ``Timesync::update``: from the answer to its own
  TIMESYNC request (``tc1`` = the remote's time in ns, ``ts1`` = PX4's time when it asked),
  ``offset_us = (ts1/1000 + now_us - 2 tc1/1000) / 2`` (PX4 clock minus remote clock,
  symmetric round trip assumed); samples with ``rtt >= MAX_RTT_SAMPLE`` (10 ms) are not used;
  once converged, a sample more than ``MAX_DEVIATION_SAMPLE`` (100 ms) off the estimate is
  not used, and more than ``MAX_CONSECUTIVE_HIGH_DEVIATION`` (10) in a row reset the filter
  ("Time jump detected"); ``add_sample``: double exponential smoothing of offset and skew
  with gains scheduled by a sigmoid from 0.05 to 0.003 over ``CONVERGENCE_WINDOW`` = 500
  samples; ``sync_stamp(usec)``: ``usec + offset`` once 500 samples were used, else
  ``hrt_absolute_time()``, the time of arrival.
- ``src/modules/mavlink/mavlink_main.cpp``: in onboard mode PX4 streams TIMESYNC requests
  at 10 Hz (``configure_stream_local("TIMESYNC", 10.0f)``); ``mavlink_timesync.cpp``
  ``MavlinkTimesync::handle_message`` answers a request (``tc1 == 0``) with ``tc1 = now``
  on its own clock.
- ``src/modules/mavlink/mavlink_receiver.cpp`` ``handle_message_vision_position_estimate``
  and ``handle_message_odometry``: ``timestamp_sample = _mavlink_timesync.sync_stamp(usec)``.
- ``src/modules/ekf2/EKF/estimator_interface.cpp`` ``EstimatorInterface::setExtVisionData``:
  the EKF fuses at ``time_us - EKF2_EV_DELAY`` (less half an EKF step, a few ms, left out
  here).

ArduPilot (ArduPilot/ardupilot):

- ``libraries/GCS_MAVLink/GCS_Common.cpp`` ``GCS_MAVLINK::correct_offboard_timestamp_usec_to_ms``
  runs the link's ``JitterCorrection lag_correction`` (``libraries/AP_RTC/JitterCorrection.cpp``
  ``correct_offboard_timestamp_usec``, defaults ``max_lag_ms`` 500, ``convergence_loops``
  100): the offset is the smallest (arrival - usec) seen, re-anchored to the smallest of each
  block of 100 samples (drift); a sample implying more than 500 ms of lag is clamped to 500
  ms. Any sender clock works; a constant processing delay vanishes into the offset.
- ``libraries/AP_VisualOdom/AP_VisualOdom_MAV.cpp`` ``handle_pose_estimate`` passes
  ``VISO_DELAY_MS`` (default 10, range 0-250) to EKF3, whose
  ``NavEKF3_core::writeExtNavData`` (``AP_NavEKF3_Measurements.cpp``) fuses at
  ``timeStamp_ms - delay_ms`` (less half a filter step, left out here).

``ideal`` takes ``usec`` as a time on the autopilot's clock, unchanged: what a companion
that stamps on the vehicle clock means, and what no real autopilot does.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from link.autopilots import (  # the autopilots' numbers, each defined once with its source
    AP_JITTER_CONVERGENCE_LOOPS as AP_CONVERGENCE_LOOPS,
    AP_JITTER_MAX_LAG_MS as AP_MAX_LAG_MS,
    AP_VISO_DELAY_MS_DEFAULT,
    PX4_TIMESYNC_ALPHA_GAIN_FINAL as PX4_ALPHA_GAIN_FINAL,
    PX4_TIMESYNC_ALPHA_GAIN_INITIAL as PX4_ALPHA_GAIN_INITIAL,
    PX4_TIMESYNC_BETA_GAIN_FINAL as PX4_BETA_GAIN_FINAL,
    PX4_TIMESYNC_BETA_GAIN_INITIAL as PX4_BETA_GAIN_INITIAL,
    PX4_TIMESYNC_CONVERGENCE_WINDOW as PX4_CONVERGENCE_WINDOW,
    PX4_TIMESYNC_MAX_CONSECUTIVE_HIGH_DEVIATION as PX4_MAX_CONSECUTIVE_HIGH_DEVIATION,
    PX4_TIMESYNC_MAX_DEVIATION_US as PX4_MAX_DEVIATION_SAMPLE_US,
    PX4_TIMESYNC_MAX_RTT_US as PX4_MAX_RTT_SAMPLE_US)

FLAVOURS = ("ideal", "px4", "ardupilot")


class Px4Timesync:
    """PX4's ``Timesync`` filter, sample for sample (times in us on PX4's clock, remote's in ns)."""

    def __init__(self):
        self.reset_filter()
        self.resets = 0
        self.rejected_rtt = 0
        self.rejected_deviation = 0
        self.last_rtt_us: int | None = None
        # every answer, used or not: (arrival us, observed offset us, rtt us), to judge the remote's clock
        self.observed: deque[tuple[int, int, int]] = deque(maxlen=600)

    def reset_filter(self) -> None:
        self.sequence = 0
        self.time_offset = 0.0
        self.time_skew = 0.0
        self.alpha = PX4_ALPHA_GAIN_INITIAL
        self.beta = PX4_BETA_GAIN_INITIAL
        self.high_deviation_count = 0

    @property
    def converged(self) -> bool:
        return self.sequence >= PX4_CONVERGENCE_WINDOW

    @property
    def offset_us(self) -> int:
        return int(self.time_offset)

    def update(self, now_us: int, remote_timestamp_ns: int, originate_timestamp_ns: int) -> str:
        """One TIMESYNC answer; returns 'used', 'rtt' (too slow), 'deviation' or 'reset'."""
        if remote_timestamp_ns <= 0:
            return "rtt"
        offset_us = int((originate_timestamp_ns // 1000 + now_us - (remote_timestamp_ns // 1000) * 2) / 2)
        rtt_us = now_us - originate_timestamp_ns // 1000
        self.last_rtt_us = rtt_us
        self.observed.append((int(now_us), offset_us, rtt_us))
        if not rtt_us < PX4_MAX_RTT_SAMPLE_US:
            self.rejected_rtt += 1
            return "rtt"
        deviation = abs(int(self.time_offset) - offset_us)
        if self.converged and deviation > PX4_MAX_DEVIATION_SAMPLE_US:
            self.high_deviation_count += 1
            self.rejected_deviation += 1
            if self.high_deviation_count > PX4_MAX_CONSECUTIVE_HIGH_DEVIATION:
                self.reset_filter()     # "Time jump detected. Resetting time synchroniser."
                self.resets += 1
                return "reset"
            return "deviation"
        if not self.converged:
            progress = self.sequence / PX4_CONVERGENCE_WINDOW
            p = 1.0 - math.exp(0.5 * (1.0 - 1.0 / (1.0 - progress)))
            self.alpha = p * PX4_ALPHA_GAIN_FINAL + (1.0 - p) * PX4_ALPHA_GAIN_INITIAL
            self.beta = p * PX4_BETA_GAIN_FINAL + (1.0 - p) * PX4_BETA_GAIN_INITIAL
        else:
            self.alpha, self.beta = PX4_ALPHA_GAIN_FINAL, PX4_BETA_GAIN_FINAL
        self._add_sample(offset_us)
        self.sequence += 1
        self.high_deviation_count = 0
        return "used"

    def _add_sample(self, offset_us: int) -> None:
        prev = self.time_offset
        if self.sequence == 0:
            self.time_offset = float(offset_us)
        else:
            self.time_offset = self.alpha * offset_us + (1.0 - self.alpha) * (self.time_offset + self.time_skew)
            self.time_skew = self.beta * (self.time_offset - prev) + (1.0 - self.beta) * self.time_skew

    def sync_stamp(self, usec: int, now_us: int) -> int:
        """The remote ``usec`` on PX4's clock once converged, else the arrival time ``now_us``."""
        if self.converged:
            return int(usec) + int(self.time_offset)
        return int(now_us)


class JitterCorrection:
    """ArduPilot's ``JitterCorrection::correct_offboard_timestamp_usec`` (AP_RTC/JitterCorrection.cpp)."""

    def __init__(self, max_lag_ms: int = AP_MAX_LAG_MS, convergence_loops: int = AP_CONVERGENCE_LOOPS):
        self.max_lag_ms, self.convergence_loops = int(max_lag_ms), int(convergence_loops)
        self.initialised = False
        self.link_offset_usec = 0
        self.min_sample_us = 0
        self.min_sample_counter = 0
        self.clamped = 0

    def correct(self, offboard_usec: int, local_usec: int) -> int:
        diff_us = int(local_usec) - int(offboard_usec)
        if not self.initialised or diff_us < self.link_offset_usec:
            # a timestamp implying it came from the future: take the smaller lag
            self.link_offset_usec = diff_us
            self.initialised = True
        estimate_us = int(offboard_usec) + self.link_offset_usec
        if estimate_us + self.max_lag_ms * 1000 < int(local_usec):
            # older than max_lag_ms: assume the maximum lag
            estimate_us = int(local_usec) - self.max_lag_ms * 1000
            self.link_offset_usec = estimate_us - int(offboard_usec)
            self.clamped += 1
        if self.min_sample_counter == 0:
            self.min_sample_us = diff_us
        self.min_sample_counter += 1
        if diff_us < self.min_sample_us:
            self.min_sample_us = diff_us
        if self.min_sample_counter == self.convergence_loops:
            # re-anchor on the least lag of the block: follows long-term drift
            self.link_offset_usec = self.min_sample_us
            self.min_sample_counter = 0
        return estimate_us


@dataclass
class TimeRules:
    """Maps a received estimate's ``usec`` to the time the autopilot's EKF fuses it at (its own clock, us).

    flavour: ``ideal``, ``px4`` or ``ardupilot``. ``ev_delay_ms`` is ``EKF2_EV_DELAY`` (PX4)
    or ``VISO_DELAY_MS`` (ArduPilot; default 10 as ArduPilot's); ``ideal`` ignores it.
    """

    flavour: str = "ideal"
    ev_delay_ms: float | None = None

    def __post_init__(self):
        if self.flavour not in FLAVOURS:
            raise ValueError(f"time rules {self.flavour!r}: expected one of {', '.join(FLAVOURS)}")
        if self.ev_delay_ms is None:
            self.ev_delay_ms = AP_VISO_DELAY_MS_DEFAULT if self.flavour == "ardupilot" else 0.0
        if not (math.isfinite(self.ev_delay_ms) and 0 <= self.ev_delay_ms <= 1000):
            raise ValueError(f"time rules ev_delay_ms: expected 0-1000 ms, got {self.ev_delay_ms!r}")
        self.reboot()

    def reboot(self) -> None:
        """A new boot: PX4's filter and ArduPilot's lag correction start from nothing."""
        self.timesync = Px4Timesync()
        self.jitter = JitterCorrection()

    @property
    def sends_timesync(self) -> bool:
        return self.flavour == "px4"

    @property
    def converged(self) -> bool:
        return self.timesync.converged if self.flavour == "px4" else self.jitter.initialised or self.flavour == "ideal"

    def assign_us(self, usec: int, arrival_us: int) -> int:
        """Fusion time on the autopilot's clock of a sample stamped ``usec`` that arrived at ``arrival_us``."""
        if self.flavour == "ideal":
            return int(usec)
        delay_us = int(round((self.ev_delay_ms or 0.0) * 1000))   # set by __post_init__
        if self.flavour == "px4":
            return self.timesync.sync_stamp(usec, arrival_us) - delay_us
        # ms resolution: correct_offboard_timestamp_usec_to_ms returns ms since boot
        t_ms = self.jitter.correct(usec, arrival_us) // 1000
        return int(t_ms * 1000 - delay_us)

    def status(self) -> dict:
        ts = self.timesync
        out = dict(flavour=self.flavour, ev_delay_ms=self.ev_delay_ms)
        if self.flavour == "px4":
            last = list(ts.observed)[-50:]
            out.update(timesync_converged=ts.converged, timesync_samples=ts.sequence, timesync_offset_us=ts.offset_us,
                       timesync_rejected_rtt=ts.rejected_rtt, timesync_resets=ts.resets,
                       timesync_last_rtt_us=ts.last_rtt_us, timesync_answers=len(ts.observed),
                       # how far the remote's TIMESYNC answers are from PX4's clock (0: the same clock)
                       answer_offset_ms_p50=_median([abs(o) / 1e3 for _, o, _ in last]),
                       answer_rtt_ms_p50=_median([r / 1e3 for _, _, r in last]))
        elif self.flavour == "ardupilot":
            out.update(lag_offset_us=self.jitter.link_offset_usec if self.jitter.initialised else None,
                       lag_clamped=self.jitter.clamped)
        return out


def _median(x: list) -> float | None:
    if not x:
        return None
    y = sorted(x)
    n = len(y)
    return y[n // 2] if n % 2 else 0.5 * (y[n // 2 - 1] + y[n // 2])

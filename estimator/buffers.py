"""The core's time-ordered input buffers: body twists and IMU samples on the vehicle clock,
bounded in memory (telemetry may stream for hours with no tag in view).
"""
from __future__ import annotations

import bisect

import numpy as np

from estimator.imu import ImuSamples
from estimator.types import ImuSample, Twist


class TwistBuffer:
    """Time-ordered body twists on the vehicle clock, integrated piecewise linearly.

    A sample is the vehicle's twist at its time, so between two samples the twist is taken as
    their linear interpolation (each piece gets its mean, the interpolant at its midpoint); a
    zero-order hold instead lags the motion by half the sample interval (10 ms at 50 Hz: a
    pitch error proportional to the pitch rate, and with it a height error at a distance).
    After the newest sample, and across a gap longer than the timeout, the last sample is
    held.

    The estimator prunes what it has integrated (:meth:`prune`); while it is not tracking
    (waiting for tags, lost) nothing is integrated, so :meth:`add` itself keeps no more than
    ``2 horizon_s`` behind the newest sample (plus the one held at that cut): telemetry
    streaming for hours with no tag in view takes bounded memory.

    ``rates_delay_s``: how far the body rates lag the motion they describe (an autopilot
    reports its low-passed gyro: ArduPilot's ``INS_GYRO_FILTER``, a second-order Butterworth,
    delays by sqrt(2) / (2 pi f_c), 11 ms at 20 Hz). A piece then takes the rates interpolated
    that much after it (held after the newest sample); the velocities are taken as they are."""

    def __init__(self, horizon_s: float = 5.0, rates_delay_s: float = 0.0):
        if not (np.isfinite(rates_delay_s) and 0.0 <= rates_delay_s <= 0.2):
            raise ValueError(f"TwistBuffer rates_delay_s: expected 0-0.2 s, got {rates_delay_s}")
        self.rates_delay_us = int(round(rates_delay_s * 1e6))
        self._t: list[int] = []
        self._tw: list[Twist] = []
        self.horizon_us = int(horizon_s * 1e6)
        self.out_of_order = 0

    def add(self, tw: Twist) -> None:
        if self._t and tw.time_us < self._t[-1]:
            self.out_of_order += 1
        i = bisect.bisect_right(self._t, tw.time_us)
        self._t.insert(i, tw.time_us)
        self._tw.insert(i, tw)
        i = bisect.bisect_right(self._t, self._t[-1] - 2 * self.horizon_us) - 1
        if i > 0:
            del self._t[:i]
            del self._tw[:i]

    def latest_time(self) -> int | None:
        return self._t[-1] if self._t else None

    def prune(self, before_us: int) -> None:
        """Drop samples no longer needed to integrate from ``before_us`` on (keep one before)."""
        i = bisect.bisect_right(self._t, before_us - self.horizon_us)
        i = min(i, max(0, bisect.bisect_right(self._t, before_us) - 1))
        if i > 0:
            del self._t[:i]
            del self._tw[:i]

    def segments(self, t0_us: int, t1_us: int, timeout_us: int):
        """Piecewise-constant twists over [t0, t1]: list of (dt_s, v, w, stale).

        The pieces are cut at the samples' times. Each piece takes the mean of the linear
        interpolation between the samples around it (the interpolant at its midpoint), or the
        latest sample at or before its start where no later one is within ``timeout_us`` of
        it; a sample older than ``timeout_us`` at the piece's start is not held (stale: no
        motion assumed, the caller inflates the noise).
        """
        if t1_us <= t0_us:
            return []
        cuts = [t0_us] + [t for t in self._t if t0_us < t < t1_us] + [t1_us]
        out = []
        n = len(self._t)
        for a, b in zip(cuts[:-1], cuts[1:]):
            i = bisect.bisect_right(self._t, a) - 1
            if i >= 0 and a - self._t[i] <= timeout_us:
                tw = self._tw[i]
                if i + 1 < n and 0 < self._t[i + 1] - self._t[i] <= timeout_us:
                    nx = self._tw[i + 1]
                    f = (0.5 * (a + b) - self._t[i]) / (self._t[i + 1] - self._t[i])
                    v, w = tw.v_body + f * (nx.v_body - tw.v_body), tw.w_body + f * (nx.w_body - tw.w_body)
                else:
                    v, w = tw.v_body, tw.w_body
                if self.rates_delay_us:
                    w = self._rates_at(0.5 * (a + b) + self.rates_delay_us, i, timeout_us)
                out.append(((b - a) * 1e-6, v, w, False))
            else:
                out.append(((b - a) * 1e-6, np.zeros(3), np.zeros(3), True))
        return out

    def _rates_at(self, t: float, i0: int, timeout_us: int) -> np.ndarray:
        """The body rates interpolated at ``t`` (from sample ``i0`` on; the last one reached
        is held across a gap longer than the timeout and after the newest sample)."""
        n = len(self._t)
        i = max(i0, bisect.bisect_right(self._t, t) - 1)
        tw = self._tw[i]
        if i + 1 < n and 0 < self._t[i + 1] - self._t[i] <= timeout_us:
            f = min(1.0, (t - self._t[i]) / (self._t[i + 1] - self._t[i]))
            return tw.w_body + f * (self._tw[i + 1].w_body - tw.w_body)
        return tw.w_body


class ImuBuffer:
    """Time-ordered IMU samples on the vehicle clock for the ``imu`` propagation, bounded like
    :class:`TwistBuffer`: :meth:`add` keeps at most ``2 horizon_s`` behind the newest sample,
    :meth:`prune` drops what the filter no longer needs (it keeps ``keep_s`` before the filter's
    time: the time-offset estimate may move the state's IMU time back a little)."""

    def __init__(self, horizon_s: float = 2.0, keep_s: float = 0.2):
        self._t: list[int] = []
        self._s: list[ImuSample] = []
        self.horizon_us = int(horizon_s * 1e6)
        self.keep_us = int(keep_s * 1e6)
        self.out_of_order = 0

    def __len__(self) -> int:
        return len(self._t)

    def add(self, s: ImuSample) -> None:
        if self._t and s.time_us <= self._t[-1]:
            self.out_of_order += 1
            if s.time_us in self._t[-8:]:
                return            # a repeated sample: ImuSamples needs strictly increasing times
        i = bisect.bisect_right(self._t, s.time_us)
        self._t.insert(i, s.time_us)
        self._s.insert(i, s)
        i = bisect.bisect_right(self._t, self._t[-1] - 2 * self.horizon_us) - 1
        if i > 0:
            del self._t[:i]
            del self._s[:i]

    def latest_time(self) -> int | None:
        return self._t[-1] if self._t else None

    def prune(self, before_us: int) -> None:
        i = bisect.bisect_right(self._t, before_us - self.keep_us) - 1
        if i > 0:
            del self._t[:i]
            del self._s[:i]

    def window(self, t0_us: int, t1_us: int) -> ImuSamples | None:
        """The samples over [t0, t1] plus one either side (held beyond the run), in seconds; None if empty."""
        if not self._t:
            return None
        i = max(0, bisect.bisect_left(self._t, t0_us) - 1)
        j = min(len(self._t), bisect.bisect_right(self._t, t1_us) + 1)
        sel = self._s[i:j] or self._s[-1:]
        return ImuSamples(np.array([x.time_us for x in sel], dtype=float) * 1e-6,
                          np.stack([x.accel for x in sel]), np.stack([x.gyro for x in sel]))

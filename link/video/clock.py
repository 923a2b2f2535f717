"""Stream timestamps -> capture times on the vehicle clock.

- ``Unwrapper``: a 90 kHz counter (33-bit TS PTS, 32-bit RTP timestamp) unwrapped around its
  last value.
- ``PtsTracker``: the same, with a plausibility bound. A step beyond ``max_forward_s`` (plus
  the time that passed since the last frame) or back beyond ``max_backward_s`` is taken only
  when the following ``confirm_frames`` frames agree with it (a camera restart, a vehicle
  reboot); until then the frames are refused. One crafted timestamp therefore cannot move the
  unwrapping by a wrap, as happens when the unwrapper simply follows every value. A counter
  tells its time only modulo its wrap (13.3 h of RTP, 26.5 h of TS PTS): given ``near``, the
  vehicle's now in the same ticks, the timeline starts (and restarts) on the wrap nearest to
  it, so that stamps on the vehicle clock of a vehicle up for longer than a wrap are read as
  the times they are, and a camera's own epoch as the offset nearest to zero.
- ``PtsClockMap``: PTS on any epoch (GStreamer starts at 0, IP cameras at their own epoch) ->
  vehicle clock. The offset is the lower envelope of (arrival on the vehicle clock - PTS):
  the frame that travelled fastest shows the offset plus the link's fixed latency. Minima per
  1 s bucket over a sliding 30 s window; the drift of the camera's crystal (tens of ppm) from
  the fastest frame of each half of the window, the envelope from the lowest of the last 10 s.
  The same idea as NTP's clock filter (RFC 5905 section 10: the sample with the least delay is
  the most accurate) and ArduPilot's jitter correction (libraries/AP_RTC/JitterCorrection.cpp,
  ``JitterCorrection::correct_offboard_timestamp_usec``: the offset of the message with the
  least lag, re-taken from the minimum of each ``convergence_loops`` samples for drift).
  The offset follows the envelope down at once (a frame that arrived faster proves the offset
  lower: frames then look older, never fresher) but up only at ``max_drift_ppm``: two clocks
  drift apart by that much at most, so a least lag that rises faster is the link's latency
  rising (a relay holding the video, bufferbloat), not the clocks. Such frames keep the old
  offset, so they are stamped when they were captured and come out as old as they are; a rise
  of more than ``step_s`` that lasts ``step_buckets`` buckets is counted (``latency_steps``) and
  its size kept (``lag_excess_us``). The map never re-anchors on the lag: only ``reset()``
  (a timestamp step of the stream, a new session, a vehicle clock reset) does, and the caller
  counts it. What the map cannot see is a latency present from the first frame on: it measures
  changes of the least lag, never the lag itself.
"""
from __future__ import annotations

from typing import Callable

from estimator.timebase import VehicleClock, round_half_up, s_to_ticks, s_to_us, ticks_to_s, vehicle_us_at


class Unwrapper:
    """Unwrap a counter that wraps at 2**bits (33 for TS PTS, 32 for RTP) around its last value."""

    def __init__(self, bits: int) -> None:
        self.modulus = 1 << bits
        self.last: int | None = None

    def __call__(self, raw: int) -> int:
        if self.last is None:
            self.last = raw
        else:
            half = self.modulus // 2
            self.last += (raw - self.last + half) % self.modulus - half
        return self.last


OK, REFUSED, REANCHOR = "ok", "refused", "reanchor"


class PtsTracker:
    """Unwrap 90 kHz timestamps with a bound on jumps (see the module docstring).

    ``propose(raw, arrival_s)`` -> (unwrapped ticks or None, verdict); only ``commit()`` makes
    the proposal the new reference, so a frame the caller does not use (in the future of the
    vehicle clock, say) leaves no trace. Counters: ``refused`` frames, ``reanchors``.
    """

    def __init__(self, bits: int, max_forward_s: float = 2.0, max_backward_s: float = 0.25,
                 confirm_frames: int = 5) -> None:
        self.modulus = 1 << bits
        self.max_forward = s_to_ticks(max_forward_s)
        self.max_backward = s_to_ticks(max_backward_s)
        self.confirm_frames = int(confirm_frames)
        self.last: int | None = None  # unwrapped ticks of the last committed frame
        self._last_raw = 0
        self._last_arrival = 0.0
        self._cand: tuple[int, int, float, int] | None = None  # (raw, unwrapped, arrival, frames agreeing)
        self._proposal: tuple[int, int, float, str, bool] | None = None   # ..., placed near the vehicle's now
        self.refused = 0
        self.reanchors = 0
        self.last_jump_s = 0.0  # size of the last step that was refused or re-anchored, seconds
        self.anchored = False   # the timeline was placed on the wrap nearest to a ``near``

    def _nearest(self, value: int, near: int) -> int:
        """``value`` moved by whole wraps to the one nearest to ``near``."""
        return value + self.modulus * ((near - value + self.modulus // 2) // self.modulus)

    def _step(self, raw: int, ref_raw: int) -> int:
        half = self.modulus // 2
        return (raw - ref_raw + half) % self.modulus - half

    def _plausible(self, d: int, elapsed_s: float) -> bool:
        # a sender that went quiet for 20 s resumes 20 s later: the bound grows with the wall time
        return -self.max_backward <= d <= self.max_forward + s_to_ticks(max(0.0, elapsed_s) * 1.1)

    def propose(self, raw: int, arrival_s: float,
                near: Callable[[], int | None] | None = None) -> tuple[int | None, str]:
        """``near()``: the vehicle's now in ticks, or None while unknown (see the module
        docstring); asked only when the timeline is to be placed, not for every frame."""
        if self.last is None:
            n = near() if near is not None else None
            value = raw if n is None else self._nearest(raw, n)
            self._proposal = (raw, value, arrival_s, OK, n is not None)
            return value, OK
        d = self._step(raw, self._last_raw)
        if self._plausible(d, arrival_s - self._last_arrival):
            value = self.last + d
            n = near() if near is not None and not self.anchored else None   # started before the clock was known
            if n is not None:
                value = self._nearest(value, n)
            self._proposal = (raw, value, arrival_s, OK, n is not None)
            return value, OK
        self.last_jump_s = ticks_to_s(d)
        if self._cand is not None:
            c_raw, c_value, c_arrival, n = self._cand
            dc = self._step(raw, c_raw)
            if self._plausible(dc, arrival_s - c_arrival):
                self._cand = (raw, c_value + dc, arrival_s, n + 1)
            else:
                self._cand = (raw, self.last + d, arrival_s, 1)
        else:
            self._cand = (raw, self.last + d, arrival_s, 1)
        raw_c, value, _, n = self._cand
        if n >= self.confirm_frames:
            v_now = near() if near is not None else None
            if v_now is not None:
                value = self._nearest(value, v_now)
            self._proposal = (raw, value, arrival_s, REANCHOR, v_now is not None)
            return value, REANCHOR
        self._proposal = None
        self.refused += 1
        return None, REFUSED

    def commit(self) -> None:
        """Make the last proposal the reference (the caller used the frame, or it was only late)."""
        if self._proposal is None:
            return
        raw, value, arrival, verdict, placed = self._proposal
        self._proposal = None
        self.last, self._last_raw, self._last_arrival = value, raw, arrival
        self.anchored = self.anchored or placed
        if verdict == REANCHOR:
            self.reanchors += 1
            self._cand = None
        elif verdict == OK:
            self._cand = None  # the old timeline goes on: a half-confirmed jump was noise


class PtsClockMap:
    """Map stream time (µs, any epoch) onto the vehicle clock (see the module docstring).

    ``add(pts_us, arrival_us)`` with the arrival of the frame's first datagram on the vehicle
    clock, then ``capture_us(pts_us, arrival_us)`` = pts + offset(pts) - latency, never later
    than arrival - latency. ``reset()`` on a PTS discontinuity (the new epoch is unrelated) or a
    vehicle clock reset. Counters: ``resets``, ``latency_steps``; ``lag_excess_us``: how far the
    least lag of the last complete bucket is above the offset (the latency added since the anchor).
    """

    def __init__(self, latency_us: float = 0.0, window_s: float = 30.0, bucket_s: float = 1.0,
                 max_drift_ppm: float = 100.0, jump_s: float = 1.0, step_s: float = 0.05,
                 step_buckets: int = 2) -> None:
        self.latency_us = float(latency_us)
        self.jump_us = s_to_us(jump_s)
        self.step_us = s_to_us(step_s)
        self.step_buckets = int(step_buckets)
        self.window = max(1, int(round(window_s / bucket_s)))
        self.bucket_us = s_to_us(bucket_s)
        self.max_drift = max_drift_ppm * 1e-6
        self.min_drift_span_us = 20e6  # a shorter baseline measures the link's jitter, not the crystal
        self.envelope_buckets = 10
        self.resets = 0
        self.latency_steps = 0
        self.last_pts_us: int | None = None
        self.reset(count=False)

    def reset(self, count: bool = True) -> None:
        self._buckets: dict[int, tuple[float, float]] = {}  # bucket -> (pts_us at the minimum, min lag)
        self._fit: tuple[float, float, float] | None = None  # (pts_ref, offset at pts_ref, drift)
        self.lag_excess_us = 0.0
        self._high = 0         # complete buckets in a row whose least lag is above the offset by step_us
        self.stepped = False   # a latency step is on now (counted once in latency_steps)
        self.resets += count

    def add(self, pts_us: int, arrival_us: int) -> None:
        self.last_pts_us = pts_us
        lag = float(arrival_us - pts_us)
        predicted = self.offset_us(pts_us)
        # the vehicle clock went back (a reboot): no frame arrives before it was sent, so the old
        # envelope is void at once. Ahead is no different, for the lag, from a latency step: only
        # a reset says so (the source's on a vehicle clock reset)
        if predicted is not None and lag < predicted - self.jump_us:
            self.reset()
        b = int(pts_us // self.bucket_us)
        old = self._buckets.get(b)
        if old is None or lag < old[1]:
            self._buckets[b] = (float(pts_us), lag)
        if old is None:
            prev = max((k for k in self._buckets if k < b), default=None)
            if prev is not None:
                self._judge(self._buckets[prev])
            for k in [k for k in self._buckets if k <= b - self.window]:
                del self._buckets[k]
        if old is None or lag < old[1]:
            self._fit = self._bounded(self._refit())

    def _judge(self, done: tuple[float, float]) -> None:
        """A bucket is complete: is its least lag above the offset by a latency step?"""
        off = self.offset_us(int(done[0]))
        if off is None:
            return
        self.lag_excess_us = max(0.0, done[1] - off)
        if self.lag_excess_us > self.step_us:
            self._high += 1
            if self._high >= self.step_buckets and not self.stepped:
                self.stepped = True
                self.latency_steps += 1
        elif self.lag_excess_us <= self.step_us / 2:
            self._high, self.stepped = 0, False

    def _bounded(self, fit: tuple[float, float, float]) -> tuple[float, float, float]:
        """The new envelope, but the offset up by no more than the drift bound allows since the last."""
        if self._fit is None:
            return fit
        ref, base, drift = fit
        old_ref, old_base, _ = self._fit
        allowed = old_base + self.max_drift * abs(ref - old_ref)
        return ref, min(base, allowed), drift

    def _refit(self) -> tuple[float, float, float]:
        pts = sorted(self._buckets.values())
        ref = pts[-1][0]
        # the bucket still filling may not have seen its fast frame yet: fit on the complete ones
        done = pts[:-1] if len(pts) > 3 else pts
        drift = 0.0
        if len(done) >= 4 and done[-1][0] - done[0][0] >= self.min_drift_span_us:
            # drift: from the fastest frame of each half of the window to the other's. Minima are what
            # the link's jitter cannot inflate; a least-squares line through all buckets would follow it.
            half = len(done) // 2
            p1, v1 = min(done[:half], key=lambda b: b[1])
            p2, v2 = min(done[half:], key=lambda b: b[1])
            if p2 - p1 >= self.min_drift_span_us / 2:
                drift = min(self.max_drift, max(-self.max_drift, (v2 - v1) / (p2 - p1)))
        # the envelope: the lowest recent lag, each carried to the newest frame along the drift
        recent = pts[-self.envelope_buckets:]
        base = min(v - drift * (p - ref) for p, v in recent)
        return ref, base, drift

    @property
    def drift_ppm(self) -> float | None:
        """How fast the camera's clock runs against the vehicle's (ppm; the lag shrinks as it gains)."""
        return None if self._fit is None else -self._fit[2] * 1e6

    def offset_us(self, pts_us: int) -> float | None:
        """Vehicle time - stream time at pts_us, latency included; None before the first sample."""
        if self._fit is None:
            return None
        ref, base, drift = self._fit
        return base + drift * (pts_us - ref)

    def capture_us(self, pts_us: int, arrival_us: int) -> int:
        off = self.offset_us(pts_us)
        lag = float(arrival_us - pts_us)
        off = lag if off is None else min(off, lag)  # a frame never arrives before it was captured
        return round_half_up(pts_us + off - self.latency_us)


def vehicle_clock(clock: VehicleClock | None) -> Callable[[float], int | None] | None:
    """``clock.to_vehicle_us`` (``estimator.timebase.VehicleClock``: local monotonic ns in,
    vehicle µs or None out) as a function of local monotonic seconds; None without a clock."""
    if clock is None:
        return None
    if not isinstance(clock, VehicleClock):
        raise TypeError(f"video clock {type(clock).__name__}: expected a to_vehicle_us(local_monotonic_ns) method "
                        f"(estimator.timebase.VehicleClock)")
    return vehicle_us_at(clock)

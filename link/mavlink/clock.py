"""The vehicle clock: TIMESYNC requests and answers, clock epochs (reboots, jumps), the boot time of
each timed stream, and whether the vehicle is silent or back without its clock seen again.

Every input and output of the link is on this clock. A reboot or a jump bumps :attr:`ClockSync.epoch`:
whatever was stamped on the old clock is void (the other capabilities are told first, then the user).
"""
from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable

import numpy as np

from estimator.timebase import NS_PER_US, SYSTEM_CLOCK, MonotonicClock, round_half_up

from link.mavlink.timesync import (TIMESYNC_JUMP_MARGIN_NS, TIMESYNC_JUMP_SAMPLES, TIMESYNC_MAX_RTT_MS,
                                   TimesyncFilter)
from link.mavlink.wire import Counters, Events, call

TIMESYNC_PERIOD_S = 1.0
TIMESYNC_FAST_PERIOD_S = 0.1   # until the filter has converged, and while the clock looks wrong
TIMESYNC_PENDING = 64          # outstanding requests remembered (answers must echo one of them)
STREAM_BACK_US = 500_000       # a stream's boot time going back by more than this ...
STREAM_BACK_SAMPLES = 2        # ... in this many consecutive samples is a vehicle reboot
TWIST_FUTURE_US = 200_000      # a twist later than the vehicle's "now" + this (+ sync uncertainty)
JITTER_MIN_SAMPLES = 10        # one-way trips before their spread counts as the link's jitter
DOWN_WINDOW = 100              # TIMESYNC trips to the vehicle its least one-way time is taken over
VEHICLE_SILENT_S = 0.25        # no estimate to a vehicle silent this long (and 10 of its usual gaps)
VEHICLE_RESUME_S = 0.2         # ... nor in this long after it is heard again, nor before its clock is
                               # seen again: STREAM_BACK_SAMPLES samples of one timed stream, or a
                               # TIMESYNC answer to a request sent after it spoke again
FAST_AFTER_DOUBT_S = 2.0       # TIMESYNC at the fast period this long after the clock looked wrong


class ClockSync:
    """The link's synchronisation with the vehicle's clock: its offset (TIMESYNC), epoch and
    liveness (nanoseconds local: time.monotonic_ns). A vehicle clock in the sense of
    ``estimator.timebase.VehicleClock`` (``to_vehicle_us``).

    The time-based rules (the vehicle's silence and resume, the TIMESYNC request schedule, the
    fast period after a doubt, the no-reset window after a conflict) read ``local_clock``
    (``estimator.timebase.MonotonicClock``, the system's by default); the TIMESYNC stamps the
    offset is measured on are this host's ``time.monotonic_ns()``, the timebase of every
    capture time the link maps to the vehicle clock."""

    COUNTERS = ("timesync_samples", "timesync_rejected", "timesync_suspect", "timesync_rate_found", "timesync_slews",
                "timesync_unsolicited",
                "timesync_duplicates", "timesync_conflicts", "timesync_resets", "rx_time_back")

    def __init__(self, events: Events, send: Callable, max_rtt_ms: float = TIMESYNC_MAX_RTT_MS,
                 on_clock_reset: Callable[[int, str], None] | None = None,
                 local_clock: MonotonicClock = SYSTEM_CLOCK):
        self.events = events
        self.local_clock = local_clock
        self._send = send                      # transport.send(name, *args)
        self.counters = Counters(*self.COUNTERS)
        self.filter = TimesyncFilter(max_rtt_ns=int(max_rtt_ms * 1e6))
        self.on_clock_reset = on_clock_reset   # the user's, after the capabilities' own
        self.reset_listeners: list[Callable[[], None]] = []   # the capabilities' own state on the old clock
        self.epoch = 0
        self.last_reset: str | None = None
        self._pending: dict[int, None] = {}   # ts1 of outstanding TIMESYNC requests (insertion order)
        self._answered: dict[int, tuple[float, int]] = {}   # ts1 -> (offset sample, rtt) of answered ones
        self._conflict_until = 0.0
        self._fast_until = 0.0
        self._next_request = 0.0
        self._stream_last: dict[str, int] = {}
        self._stream_back: dict[str, int] = {}
        # our requests' trips to the vehicle (mid time, theta, round trip), for the one-way times
        self._trips: deque[tuple[int, float, int]] = deque(maxlen=DOWN_WINDOW)
        self.jitter_us = 0.0                   # spread of the one-way time to the vehicle (see _update_jitter)
        self.rtt_p50_ms: float | None = None
        self._last_rx_local: float | None = None   # monotonic time of the vehicle's last frame
        self._rx_gap_s: float | None = None
        self._resumed_at = -1e9                    # when the vehicle was heard again after a silence
        self._resumed_ns = -(1 << 62)              # ... as a TIMESYNC stamp (time.monotonic_ns)
        self._clock_unseen = False                 # heard again, but its clock not seen since (a reboot?)
        self._clock_seen: dict[str, int] = {}      # ... samples per timed stream since it spoke again

    # ------------------------------------------------------------------ reading the clock
    def to_vehicle_us(self, local_monotonic_ns: int) -> int | None:
        """A time.monotonic_ns() stamp (e.g. a frame's capture time) on the vehicle clock, us."""
        off = self.filter.offset_at(local_monotonic_ns)
        if off is None:
            return None
        return round_half_up((local_monotonic_ns + off) / NS_PER_US)

    def to_vehicle_ns(self, local_monotonic_ns: int) -> float | None:
        off = self.filter.offset_at(local_monotonic_ns)
        return None if off is None else local_monotonic_ns + off

    def now_us(self) -> int | None:
        """Current vehicle clock estimate (us since autopilot boot), None before the first TIMESYNC."""
        return self.to_vehicle_us(time.monotonic_ns())

    @property
    def uncertainty_us(self) -> float | None:
        u = self.filter.uncertainty_ns
        return None if u is None else u / 1e3

    def ask_soon(self, now: float | None = None) -> None:
        """The clock may have changed: TIMESYNC at the fast period for a while."""
        self._fast_until = (self.local_clock.monotonic() if now is None else now) + FAST_AFTER_DOUBT_S

    # ------------------------------------------------------------------ TIMESYNC
    def poll(self, now: float) -> None:
        """Send a TIMESYNC request when one is due (fast until converged and after a doubt)."""
        fast = not self.filter.converged or now < self._fast_until
        if now >= self._next_request or (fast and self._next_request - now > TIMESYNC_FAST_PERIOD_S):
            self._next_request = now + (TIMESYNC_FAST_PERIOD_S if fast else TIMESYNC_PERIOD_S)
            ts1 = time.monotonic_ns()
            self._pending[ts1] = None
            while len(self._pending) > TIMESYNC_PENDING:
                del self._pending[next(iter(self._pending))]
            self._send("timesync_send", 0, ts1)

    def on_TIMESYNC(self, m) -> None:
        now = time.monotonic_ns()
        if m.tc1 == 0:
            # A request from the vehicle (PX4 sends them at 10 Hz, Timesync.cpp): answer on the
            # vehicle's clock, the clock every estimate is stamped on, so that PX4's own offset
            # stays ~0 and its sync_stamp(usec) keeps our time of validity. Before we know that
            # clock there is no consistent answer, so none.
            v_ns = self.to_vehicle_ns(now)
            if v_ns is not None:
                self._send("timesync_send", int(v_ns), m.ts1)
            return
        ts1, tc1 = int(m.ts1), int(m.tc1)
        theta, rtt = tc1 - (ts1 + now) / 2.0, now - ts1
        count = self.counters.count
        if ts1 in self._pending:
            del self._pending[ts1]
            self._answered[ts1] = (theta, rtt)
            while len(self._answered) > TIMESYNC_PENDING:
                del self._answered[next(iter(self._answered))]
        elif ts1 in self._answered:
            # A second answer to one request: behind a MAVLink router two systems with the
            # vehicle's ids may both answer. Two clocks: say so, and let no answer reset the
            # clock for a while (the filter keeps the clock it has; the streams still see a reboot).
            count("timesync_duplicates")
            theta0, rtt0 = self._answered[ts1]
            if abs(theta - theta0) > (rtt + rtt0) / 2.0 + TIMESYNC_JUMP_MARGIN_NS:
                count("timesync_conflicts")
                self._conflict_until = self.local_clock.monotonic() + 10.0
                self.events.once("ts_conflict", f"two systems answer TIMESYNC as the vehicle, clocks "
                                                f"{(theta - theta0) / 1e9:+.3f} s apart (a second autopilot or a "
                                                "spoofer on the vehicle's address); no TIMESYNC clock reset for 10 s")
        else:   # an answer to nothing we asked
            count("timesync_unsolicited")
            return
        allow_reset = self.local_clock.monotonic() >= self._conflict_until
        r = self.filter.update(tc1, ts1, now, allow_reset=allow_reset)
        if r == "rejected":
            count("timesync_rejected")
            return
        count("timesync_samples")
        if r == "suspect":
            count("timesync_suspect")
            self.ask_soon()   # decide quickly whether the clock jumped
        elif r == "reset":
            self.reset("vehicle clock jumped: TIMESYNC off by more than its round trip "
                       f"in {TIMESYNC_JUMP_SAMPLES} samples; timesync offset reset", keep_timesync=True)
        else:
            if r == "slew":
                count("timesync_slews")
                self.events.once("ts_slew", "vehicle clock stepped on a simulator's pace (a lockstep SITL held up "
                                            "by its host): followed, not taken as a reboot")
            if r == "rate":
                count("timesync_rate_found")
                self.events.once("ts_rate", f"vehicle clock runs at {1 + self.filter.drift_ppm * 1e-6:.4f}x ours "
                                            "(a simulator's pace, not a crystal's): its rate is tracked, not taken "
                                            "as jumps")
            self._trips.append(((ts1 + now) // 2, theta, rtt))   # its one-way time: down_ns
            if ts1 >= self._resumed_ns:   # asked after the vehicle spoke again
                self._clock_unseen = False
        self._update_jitter()

    @property
    def down_ns(self) -> list[float]:
        """The one-way times of our last DOWN_WINDOW requests to the vehicle (ns), on the offset
        estimate of now. tc1 is a request's arrival on the vehicle clock, so down = rtt / 2 +
        (theta - offset); the least of these is what ArduPilot's least-lag mapping sees on top
        of an estimate's age (a half round trip overstates it). Each is taken against the
        offset the estimates are stamped with now, not the one of its own time: the first
        trips, against an offset of a few samples, would keep the error of those in the least
        for DOWN_WINDOW trips."""
        out = []
        for mid, theta, rtt in self._trips:
            off = self.filter.offset_at(mid)
            if off is not None:
                out.append(rtt / 2.0 + (theta - off))
        return out

    def _update_jitter(self) -> None:
        """The one-way jitter to the vehicle: half the 16-84 % spread of the one-way times (their
        standard deviation for a normal jitter, robust to the odd queued trip), or while fewer
        than JITTER_MIN_SAMPLES are in, of the round trips over sqrt 2 (up and down jitter alike)."""
        down = np.asarray(self.down_ns, dtype=float)
        rtts = np.asarray(self.filter.rtts_ns(), dtype=float)
        if down.size >= JITTER_MIN_SAMPLES:
            lo, hi = np.percentile(down, [16, 84])
            self.jitter_us = float(hi - lo) / 2e3
        elif rtts.size >= 3:
            lo, hi = np.percentile(rtts, [16, 84])
            self.jitter_us = float(hi - lo) / 2e3 / math.sqrt(2.0)
        elif rtts.size:
            self.jitter_us = float(rtts[-1]) / 2e3   # one trip: at most its half either way
        self.rtt_p50_ms = self.filter.rtt_percentiles_ms()[0]

    # ------------------------------------------------------------------ epochs
    def reset(self, reason: str, keep_timesync: bool = False) -> None:
        """The vehicle clock changed under us: void everything stamped on the old one."""
        self.epoch += 1
        self.last_reset = reason
        self.counters.count("timesync_resets")
        if not keep_timesync:
            self.filter.reset()
        self._pending.clear()          # answers in flight are on the old clock
        self._answered.clear()
        self._trips.clear()            # their thetas are on the old clock (a jump: the filter's
                                       # samples are already the new clock's)
        self.ask_soon()
        self._stream_last.clear()
        self._stream_back.clear()
        self._clock_unseen = False     # a new clock: nothing stamped on the old one is sent
        for listener in self.reset_listeners:
            listener()
        self.events.say(f"{reason} (clock epoch {self.epoch})", logging.WARNING)
        call(self.on_clock_reset, self.epoch, reason)

    def stream_time(self, stream: str, t_us: int, on_future: Callable[[str], None]) -> bool:
        """Track a stream's boot time; False when the sample is not on the current clock.

        Boot time going back by more than STREAM_BACK_US in STREAM_BACK_SAMPLES consecutive
        samples of one stream is a reboot (a single old frame is a replay or reordering and is dropped).
        A sample later than the vehicle's now is refused (``on_future(text)``) before it can become
        the stream's newest.
        """
        vnow = self.now_us()
        if vnow is not None and t_us > vnow + TWIST_FUTURE_US + (self.uncertainty_us or 0.0):
            self.ask_soon()   # the clock may have jumped forward: check it
            on_future(f"{stream} stamped {(t_us - vnow) / 1e6:.3f} s after the vehicle's now")
            return False
        last = self._stream_last.get(stream)
        if last is not None and t_us < last - STREAM_BACK_US:
            n = self._stream_back.get(stream, 0) + 1
            self._stream_back[stream] = n
            self.counters.count("rx_time_back")
            if n >= STREAM_BACK_SAMPLES:
                self.reset(f"vehicle reboot: {stream} boot time went back {(last - t_us) / 1e6:.1f} s")
                self._stream_last[stream] = t_us
            return False
        self._stream_back.pop(stream, None)
        if last is None or t_us > last:
            self._stream_last[stream] = t_us
        if self._clock_unseen:   # back after a silence: enough samples of one stream on this clock
            n = self._clock_seen[stream] = self._clock_seen.get(stream, 0) + 1
            self._clock_unseen = n < STREAM_BACK_SAMPLES
        return True

    # ------------------------------------------------------------------ silence and resume
    def heard(self, now: float) -> None:
        """A frame of the vehicle's arrived (monotonic ``now``): its usual gap, and whether it is back
        after a silence (then maybe on a new clock: asked for at once)."""
        if self._last_rx_local is not None:   # the vehicle's usual gap between frames (EWMA)
            if self._silence_s(now) > 0:
                self._resumed_at, self._resumed_ns = now, time.monotonic_ns()
                self._clock_unseen, self._clock_seen = True, {}
                self.ask_soon(now)
            gap = min(now - self._last_rx_local, 1.0)
            self._rx_gap_s = gap if self._rx_gap_s is None else 0.95 * self._rx_gap_s + 0.05 * gap
        self._last_rx_local = now

    def vehicle_silent(self, now: float | None = None) -> bool:
        """Nothing from the vehicle for VEHICLE_SILENT_S and for 10 of its usual gaps between frames,
        or heard again less than VEHICLE_RESUME_S ago, or heard again without its clock seen since
        (a rebooted vehicle's first frames may be heartbeats: time alone would let an estimate on
        the old clock out before its timed streams show the reboot, on a loaded machine or a slow link)."""
        now = self.local_clock.monotonic() if now is None else now
        return self._silence_s(now) > 0 or now - self._resumed_at < VEHICLE_RESUME_S or self._clock_unseen

    def _silence_s(self, now: float) -> float:
        """How far the time since the vehicle's last frame is beyond what counts as silent (<= 0: not silent)."""
        if self._last_rx_local is None or self._rx_gap_s is None:
            return 0.0
        return now - self._last_rx_local - max(VEHICLE_SILENT_S, 10.0 * self._rx_gap_s)

    def status(self) -> dict:
        ts = self.filter
        p50, p95 = ts.rtt_percentiles_ms()
        return dict(timesync_offset_us=None if ts.offset_ns is None else ts.offset_ns / 1e3,
                    timesync_uncertainty_us=self.uncertainty_us,
                    timesync_converged=ts.converged, timesync_drift_ppm=round(ts.drift_ppm, 3),
                    rtt_ms_p50=p50, rtt_ms_p95=p95)

    def one_way_ms_min(self) -> float | None:
        """The least one-way time to the vehicle of the last DOWN_WINDOW trips (ms), None before 10.

        Each is the request's arrival on the vehicle clock (its tc1) less the time it left on our
        estimate of that clock: the estimate's own error is in it, so it is negative when the
        estimate runs ahead of the vehicle's stamps by more than the trip (TIMESYNC places the
        offset in the middle of the round trip; a vehicle that stamps its answer after a variable
        wait, or a path slower up than down, moves it). Not clipped: an estimate is stamped with
        the same offset, so this signed time is what ArduPilot's least lag adds to an estimate's
        age on the wire (docs/setup-ardupilot.md).
        """
        down = np.asarray(list(self.down_ns), dtype=float) / 1e6
        return None if down.size < 10 else float(np.min(down))

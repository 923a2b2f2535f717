"""The vehicle clock's offset from ours, from TIMESYNC round trips: :class:`TimesyncFilter`
(MAVLink timesync service; NTP's clock filter, RFC 5905 section 10)."""
from __future__ import annotations

from collections import deque

import numpy as np

TIMESYNC_MAX_RTT_MS = 1000.0   # default limit of an accepted round trip (WiFi, telemetry radios)
TIMESYNC_WINDOW = 256          # samples in the sliding window: ~4 min at 1 Hz, for the drift
TIMESYNC_CONVERGED = 10        # samples since the last reset before the offset counts as converged
TIMESYNC_JUMP_MARGIN_NS = 20_000_000   # beyond a sample's own error bound: a clock jump, not noise
TIMESYNC_JUMP_SAMPLES = 3      # consecutive such samples, agreeing among themselves, reset the filter
TIMESYNC_MAX_DRIFT = 5e-4      # |d offset / dt| bound (crystals are ~50 ppm)
TIMESYNC_DRIFT_MIN_SPAN_NS = 30_000_000_000   # drift is fitted only over at least 30 s of samples
#: A vehicle clock up to this far from ours in rate is a simulator's, not a crystal's: PX4's SIH in
#: lockstep runs at 0.99x real time (src/modules/simulation/simulator_sih/sih.cpp ``lockstep_loop``
#: sleeps a step's interval less its compute, and every sleep overshoots). Its offset moves 10 ms
#: a second; a window's mean lags it past the jump margin within seconds. Suspects that one line of
#: such a slope explains, with the window, are that rate (:meth:`TimesyncFilter.update`), not a jump.
TIMESYNC_MAX_RATE = 0.05
TIMESYNC_RATE_MIN_SPAN_NS = 2_000_000_000   # the rate is taken from at least this span of samples
#: ... each within its half round trip and this of the line: a simulator's clock advances in its
#: steps (SIH: 2.5 ms), which TIMESYNC's answers carry
TIMESYNC_RATE_FIT_NS = 5_000_000
#: ... and the rate is a simulator's pace, which follows its load (SIH: 0.991-0.993x as the flight
#: begins): only the samples of this last span make the line
TIMESYNC_RATE_WINDOW_NS = 20_000_000_000
#: A simulator in lockstep (PX4's SIH) stops its clock while its process is held up and goes on
#: from there: its offset steps back by the stall for good (tens of ms on a loaded host), where a
#: real clock only jumps at a reboot. On a clock shown to run at a simulator's pace, a step back of
#: up to this is followed (the window starts again from the suspects, the rate kept), not a reset.
TIMESYNC_SLEW_MAX_NS = 250_000_000


class TimesyncFilter:
    """Offset of the vehicle clock w.r.t. ours, from TIMESYNC round trips (NTP's clock filter).

    Each answered request gives a sample theta = tc1 - (ts1 + t_now) / 2 with round trip
    delta = t_now - ts1; on any path whose one-way delays are >= 0 the true offset lies in
    [theta - delta/2, theta + delta/2], so the samples with the smallest delta are the most
    trustworthy (RFC 5905 section 10, the clock filter). The estimate comes from the lower-delay
    half of a sliding window of TIMESYNC_WINDOW samples (see _fit), with the drift tracked.
    Its uncertainty is half the best round trip in the window. A sample whose error interval
    cannot meet the estimate's (half the largest round trip the estimate was made from) is a suspect;
    TIMESYNC_JUMP_SAMPLES consecutive suspects that agree among themselves are a clock jump
    and restart the filter from them.

    Times are nanoseconds: tc1 on the vehicle clock, ts1 / now on ours (time.monotonic_ns).
    """

    def __init__(self, max_rtt_ns: int = int(TIMESYNC_MAX_RTT_MS * 1e6), window: int = TIMESYNC_WINDOW):
        if not max_rtt_ns > 0:
            raise ValueError(f"TimesyncFilter: max_rtt_ns must be > 0, got {max_rtt_ns}")
        self.max_rtt_ns = int(max_rtt_ns)
        self.window = int(window)
        self._samples: deque[tuple[int, float, int]] = deque(maxlen=self.window)  # (t_mid, theta, rtt)
        self._suspects: list[tuple[int, float, int]] = []
        self._rtts: deque[int] = deque(maxlen=64)   # every answered round trip, for the status
        self._a = 0.0          # offset at _t_ref
        self._b = 0.0          # drift (ns per ns)
        self._t_ref = 0
        self._uncertainty_ns: float | None = None   # half the window's best round trip (set by _fit)
        self._fit_bound_ns = 0.0   # half the largest round trip among the samples of the fit (set by _fit)
        self._free_rate = False    # a rate beyond a crystal's was shown: fitted from every window
        self.samples = 0       # accepted since the last reset
        self.resets = 0
        self.slews = 0         # a simulator's clock steps followed (TIMESYNC_SLEW_MAX_NS)

    def reset(self) -> None:
        """Forget the vehicle clock (a reboot): offset unknown until the next sample."""
        self._samples.clear()
        self._suspects.clear()
        self._a, self._b, self.samples = 0.0, 0.0, 0
        self._uncertainty_ns = None
        self._fit_bound_ns = 0.0
        self._free_rate = False

    @property
    def offset_ns(self) -> float | None:
        """Offset (vehicle - ours) at the newest sample, None before the first one."""
        return None if not self._samples else self._a

    def offset_at(self, local_ns: int) -> float | None:
        if not self._samples:
            return None
        return self._a + self._b * (local_ns - self._t_ref)

    @property
    def drift_ppm(self) -> float:
        return self._b * 1e6

    @property
    def converged(self) -> bool:
        return self.samples >= TIMESYNC_CONVERGED

    @property
    def uncertainty_ns(self) -> float | None:
        """About half the best round trip in the window (the selected samples' error bound);
        kept by :meth:`_fit` (every message the link judges asks for it), None after a reset."""
        return self._uncertainty_ns

    def rtts_ns(self) -> list[int]:
        """The answered round trips of the window (ns), oldest first."""
        return list(self._rtts)

    def rtt_percentiles_ms(self) -> tuple[float | None, float | None]:
        if not self._rtts:
            return None, None
        r = np.asarray(self._rtts, dtype=float) / 1e6
        return float(np.percentile(r, 50)), float(np.percentile(r, 95))

    def update(self, tc1_ns: int, ts1_ns: int, now_ns: int, allow_reset: bool = True) -> str:
        """Feed one answered request; returns "ok", "rejected" (round trip), "suspect", "rate" (the
        suspects are the vehicle clock running at another rate: tracked from now on), "slew" (a
        simulator's clock stepped: followed, TIMESYNC_SLEW_MAX_NS) or "reset" (only with
        ``allow_reset``; otherwise suspects stay suspects)."""
        rtt = int(now_ns) - int(ts1_ns)
        if rtt < 0:
            return "rejected"
        self._rtts.append(rtt)
        if rtt > self.max_rtt_ns:
            return "rejected"
        t_mid = (int(ts1_ns) + int(now_ns)) // 2
        sample = (t_mid, float(tc1_ns) - (float(ts1_ns) + float(now_ns)) / 2.0, rtt)
        if self._samples:
            # On one clock every sample's theta is within half its round trip of the true offset
            # (the answer left the vehicle between ts1 and now), so the estimate, a mean of such
            # samples, is within half the largest of their round trips: a sample further off than
            # both halves (and the margin) cannot be on the clock the estimate was made on.
            dev = sample[1] - (self._a + self._b * (t_mid - self._t_ref))   # offset_at: samples exist
            bound = (rtt / 2.0 + self._fit_bound_ns + TIMESYNC_JUMP_MARGIN_NS
                     + TIMESYNC_MAX_DRIFT * abs(t_mid - self._t_ref))
            if abs(dev) > bound:
                self._suspects.append(sample)
                del self._suspects[:-TIMESYNC_JUMP_SAMPLES]
                if (len(self._suspects) >= TIMESYNC_JUMP_SAMPLES and allow_reset
                        and self._a_rate_explains(self._suspects)):
                    self._samples.extend(self._suspects)
                    self.samples += len(self._suspects)
                    self._suspects.clear()
                    self._free_rate = True
                    self._fit()
                    return "rate"
                if (len(self._suspects) < TIMESYNC_JUMP_SAMPLES or not self._agree(self._suspects)
                        or not allow_reset):
                    return "suspect"
                fresh = list(self._suspects)
                if self._free_rate and -TIMESYNC_SLEW_MAX_NS <= dev < 0:   # a stall loses time, never gains it
                    self._samples.clear()
                    self._suspects.clear()
                    self._samples.extend(fresh)
                    self.samples += len(fresh)
                    self.slews += 1
                    self._fit()
                    return "slew"
                self.reset()
                self.resets += 1
                self._samples.extend(fresh)
                self.samples = len(fresh)
                self._fit()
                return "reset"
        self._suspects.clear()
        self._samples.append(sample)
        self.samples += 1
        self._fit()
        return "ok"

    def _a_rate_explains(self, suspects) -> bool:
        """One line through the window's last TIMESYNC_RATE_WINDOW_NS and the suspects, its slope
        within TIMESYNC_MAX_RATE, with every fast sample (round trip within twice the best + 2 ms)
        within half the best round trip + TIMESYNC_RATE_FIT_NS of it: a clock of another rate.
        The window's own samples must span half TIMESYNC_RATE_MIN_SPAN_NS, and all of them the
        whole, so that a jump,
        which leaves the samples before it and after it on two lines, shows as a line no fit
        meets: two tight clusters (just after a reset or a slew) would always fit one."""
        t_new = suspects[-1][0]
        window = [x for x in self._samples if x[0] >= t_new - TIMESYNC_RATE_WINDOW_NS]
        if len(window) < 2 or window[-1][0] - window[0][0] < TIMESYNC_RATE_MIN_SPAN_NS / 2:
            return False
        pts = window + list(suspects)
        best = min(p[2] for p in pts)
        pts = [p for p in pts if p[2] <= 2 * best + 2_000_000]
        if (len(pts) < 5 or not any(p in pts for p in suspects)
                or pts[-1][0] - pts[0][0] < TIMESYNC_RATE_MIN_SPAN_NS):
            return False
        t = np.array([p[0] for p in pts], dtype=float)
        th = np.array([p[1] for p in pts], dtype=float)
        A = np.column_stack([np.ones_like(t), t - t[-1]])
        coef = np.linalg.lstsq(A, th, rcond=None)[0]
        if abs(coef[1]) > TIMESYNC_MAX_RATE:
            return False
        return bool(np.all(np.abs(th - A @ coef) <= best / 2.0 + TIMESYNC_RATE_FIT_NS))

    @staticmethod
    def _agree(samples) -> bool:
        """The suspects bound one offset: their error intervals overlap (up to the margin)."""
        lo = max(th - r / 2.0 for _, th, r in samples)
        hi = min(th + r / 2.0 for _, th, r in samples)
        return lo <= hi + TIMESYNC_JUMP_MARGIN_NS

    def _fit(self) -> None:
        """The lower-delay half of the window (and none slower than twice the best round trip):
        their mean offset, or once they span 30 s a line through them (offset at the newest
        sample and drift, bounded to 500 ppm); a line at once, bounded to TIMESYNC_MAX_RATE,
        once the clock was shown to run at another rate.

        Why half and not NTP's single best sample: with symmetric jitter the error (up - down) / 2
        does not depend on the round trip up + down, so averaging many samples is what helps;
        dropping the slower half still removes the queueing bursts that make a sample lopsided.
        """
        allv = list(self._samples)
        self._t_ref = allv[-1][0]
        if self._free_rate:   # a simulator's pace: its recent samples only (TIMESYNC_RATE_WINDOW_NS)
            allv = [x for x in allv if x[0] >= self._t_ref - TIMESYNC_RATE_WINDOW_NS]
        self._uncertainty_ns = min(r for _, _, r in allv) / 2.0
        by_rtt = sorted(allv, key=lambda x: x[2])
        # at most twice the best round trip (+2 ms): with a few fast samples among slow ones
        # (a busy peer answering late) only the fast ones count, so the error stays within
        # about the best round trip whatever the rest do
        limit = min(by_rtt[(len(by_rtt) - 1) // 2][2], 2 * by_rtt[0][2] + 2_000_000)
        sel = [x for x in by_rtt if x[2] <= limit]
        if len(sel) < 3:
            sel = by_rtt[:3]
        self._fit_bound_ns = max(x[2] for x in sel) / 2.0
        t = np.array([x[0] for x in sel], dtype=float) - self._t_ref
        th = np.array([x[1] for x in sel], dtype=float)
        if self._free_rate and len(sel) >= 3 and np.ptp(t) >= TIMESYNC_RATE_MIN_SPAN_NS:   # a simulator's rate
            A = np.column_stack([np.ones_like(t), t])
            _, b = np.linalg.lstsq(A, th, rcond=None)[0]
            self._b = float(np.clip(b, -TIMESYNC_MAX_RATE, TIMESYNC_MAX_RATE))
        elif not self._free_rate and len(sel) >= 8 and np.ptp(t) >= TIMESYNC_DRIFT_MIN_SPAN_NS:
            A = np.column_stack([np.ones_like(t), t])
            _, b = np.linalg.lstsq(A, th, rcond=None)[0]
            self._b = float(np.clip(b, -TIMESYNC_MAX_DRIFT, TIMESYNC_MAX_DRIFT))
        self._a = float(np.mean(th - self._b * t))


"""One timebase: the vehicle-clock protocol and the conversions between 90 kHz ticks, µs, ns
and seconds, all with one rounding rule.

- **Units.** Capture times and the vehicle clock are integer µs (MAVLink's ``usec``, the
  filter's times). Local monotonic time is ``time.monotonic_ns()`` (integer ns) or
  ``time.monotonic()`` (float s, the same clock). Video stream stamps are 90 kHz ticks: the
  RTP clock rate of H.264 (RFC 6184 section 8.2.1) and the MPEG-TS PTS/DTS unit.
- **One rounding rule:** to the nearest unit, halves up (towards +infinity), i.e.
  ``floor(x + 1/2)``; integer ratios in integer arithmetic, so no float can move a tick. A
  tick is 100/9 µs, so a tick -> µs -> tick round trip gives the same tick back (its error,
  at most 4/9 µs, is less than half a tick), for negative values too; a µs count that falls
  between ticks goes to the nearest. Wrapping (32-bit RTP, 33-bit PTS) is ``wrap_ticks``.
- **The vehicle-clock protocol** (``VehicleClock``): ``to_vehicle_us(local_monotonic_ns)``,
  the vehicle's clock in µs at a local monotonic time, or None while unknown.
  ``link.mavlink.MavlinkLink`` is one; a test's or a tool's clock is another.
- **The clock time-based rules read** (``MonotonicClock``): ``monotonic()`` (s) and
  ``monotonic_ns()``, ``SYSTEM_CLOCK`` (``time.monotonic`` / ``time.monotonic_ns``) by default.
  A rule that fires after a time (a video stream silent long enough to give its port to
  another sender, a vehicle silent long enough to get no estimate, a resend period) takes
  the clock as a constructor argument, so that a test can move it instead of sleeping.
  Reading the clock is not I/O; the clock itself is the caller's.

Pure computation, so it lives in ``estimator`` (the bottom layer): the video receiver, the
fake vehicle's streamer, the link and the tools use the same functions.
"""
from __future__ import annotations

import math
import time
from fractions import Fraction
from typing import Callable, Protocol, runtime_checkable

TICKS_HZ = 90_000      # RTP H.264 clock rate and MPEG-TS PTS rate
US_PER_S = 1_000_000
NS_PER_US = 1_000
NS_PER_S = 1_000_000_000
RTP_BITS = 32
PTS_BITS = 33


def _div_nearest(num: int, den: int) -> int:
    """num / den to the nearest integer, halves up (den > 0)."""
    return (num + den // 2) // den if den % 2 == 0 else (2 * num + den) // (2 * den)


def ticks_to_us(ticks: int) -> int:
    """90 kHz ticks -> µs (nearest)."""
    return _div_nearest(int(ticks) * 100, 9)


def us_to_ticks(us: int) -> int:
    """µs -> 90 kHz ticks (nearest, halves up)."""
    return _div_nearest(int(us) * 9, 100)


def ns_to_us(ns: int) -> int:
    """ns -> µs (nearest, halves up)."""
    return _div_nearest(int(ns), NS_PER_US)


def us_to_ns(us: int) -> int:
    return int(us) * NS_PER_US


def round_half_up(x: float) -> int:
    """The one rounding rule for a float: ``floor(x + 1/2)``."""
    return math.floor(x + 0.5)


def s_to_us(s: float) -> int:
    """Seconds -> µs (nearest, halves up)."""
    return round_half_up(s * US_PER_S)


def s_to_ns(s: float) -> int:
    """Seconds -> ns (nearest, halves up)."""
    return round_half_up(s * NS_PER_S)


def s_to_ticks(s: float) -> int:
    """Seconds -> 90 kHz ticks (nearest, halves up)."""
    return round_half_up(s * TICKS_HZ)


def media_to_us(value: int, time_base: Fraction) -> int:
    """A container's timestamp in its ``time_base`` (s per unit) -> µs (nearest, halves up)."""
    return _div_nearest(int(value) * time_base.numerator * US_PER_S, time_base.denominator)


def ticks_to_s(ticks: int) -> float:
    return ticks / TICKS_HZ


def us_to_s(us: float) -> float:
    return us / US_PER_S


def wrap_ticks(ticks: int, bits: int) -> int:
    """Ticks as a ``bits``-bit wire counter (32 for RTP, 33 for MPEG-TS PTS) carries them."""
    return int(ticks) % (1 << bits)


@runtime_checkable
class VehicleClock(Protocol):
    """The vehicle's clock as seen from here (see the module docstring)."""

    def to_vehicle_us(self, local_monotonic_ns: int) -> int | None:
        """The vehicle's clock (µs) at a local monotonic time (ns), or None while unknown."""
        ...


def vehicle_us_at(clock: VehicleClock) -> Callable[[float], int | None]:
    """``clock`` as a function of local monotonic seconds (``time.monotonic()``)."""
    def at(t: float) -> int | None:
        v = clock.to_vehicle_us(s_to_ns(t))
        return None if v is None else int(v)
    return at


class MonotonicClock(Protocol):
    """The local monotonic clock a time-based rule reads (see the module docstring)."""

    def monotonic(self) -> float:
        """Seconds, as ``time.monotonic()``."""
        ...

    def monotonic_ns(self) -> int:
        """The same clock in integer ns, as ``time.monotonic_ns()``."""
        ...


class SystemClock:
    """This host's monotonic clock: ``time.monotonic`` and ``time.monotonic_ns``."""

    def monotonic(self) -> float:
        return time.monotonic()

    def monotonic_ns(self) -> int:
        return time.monotonic_ns()


SYSTEM_CLOCK = SystemClock()   # the default of every rule's ``local_clock``

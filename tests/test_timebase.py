"""The one timebase (estimator.timebase): one rounding rule for every unit, pinned."""
from __future__ import annotations

from fractions import Fraction

import pytest

from estimator.timebase import (PTS_BITS, RTP_BITS, VehicleClock, media_to_us, ns_to_us, s_to_ns, s_to_ticks,
                                s_to_us, ticks_to_us, us_to_ticks, vehicle_us_at, wrap_ticks)
from link.video import Unwrapper
from link.video.clock import vehicle_clock


def test_ticks_to_us_and_back_is_exact_for_every_tick_also_negative():
    for t in list(range(-2000, 2000)) + [(1 << 33) - 1, 1 << 33, -(1 << 33), 3 * (1 << 32) + 17]:
        assert us_to_ticks(ticks_to_us(t)) == t


def test_the_rounding_is_to_the_nearest_halves_up():
    # one tick is 100/9 us = 11.11 us
    assert [ticks_to_us(t) for t in (1, 2, 4, 5, -1, -2, -5)] == [11, 22, 44, 56, -11, -22, -56]
    # 50 us is 4.5 ticks: halves go up, for negative values too (towards +infinity)
    assert [us_to_ticks(u) for u in (50, 49, 51, -50, -51, -49, 0)] == [5, 4, 5, -4, -5, -4, 0]
    assert [ns_to_us(n) for n in (500, 499, -500, -501, 1_499)] == [1, 0, 0, -1, 1]
    assert [s_to_us(x) for x in (0.0000005, 0.0000004999, -0.0000005, 2.5e-6)] == [1, 0, 0, 3]
    assert s_to_ticks(2.0) == 180_000 and s_to_ticks(-0.25) == -22_500 and s_to_ns(1.5e-9) == 2


def test_every_microsecond_goes_to_its_nearest_tick():
    for u in range(-3000, 3000):
        t = us_to_ticks(u)
        assert abs(t * 100 - u * 9) <= 50   # |t - u * 9/100| <= 1/2 tick


def test_container_time_bases_use_the_same_rule():
    assert media_to_us(1, Fraction(1, 90_000)) == ticks_to_us(1)
    assert all(media_to_us(t, Fraction(1, 90_000)) == ticks_to_us(t) for t in range(-500, 500))
    assert media_to_us(1, Fraction(1, 2_000_000)) == 1 and media_to_us(-1, Fraction(1, 2_000_000)) == 0
    assert media_to_us(3, Fraction(1001, 30_000)) == 100_100


def test_wrapped_wire_counters_unwrap_to_the_ticks_of_the_microseconds():
    for bits in (RTP_BITS, PTS_BITS):
        # capture times 1/30 s apart (3000 ticks), from 300 ticks before the counter wraps
        truth_us = [ticks_to_us((1 << bits) - 300 + 3000 * k) for k in range(5)]
        unwrap = Unwrapper(bits)
        got = [unwrap(wrap_ticks(us_to_ticks(u), bits)) for u in truth_us]
        assert [ticks_to_us(t) for t in got] == truth_us and got[-1] >= 1 << bits
        # a time between ticks lands on its nearest, within half a tick (50/9 us)
        assert all(abs(ticks_to_us(unwrap(wrap_ticks(us_to_ticks(u + 3), bits))) - (u + 3)) <= 50 / 9
                   for u in truth_us)


class _Clock:
    def to_vehicle_us(self, local_monotonic_ns: int) -> int | None:
        return ns_to_us(local_monotonic_ns) + 7


class _Seconds:
    def to_vehicle_seconds(self, t: float) -> float:
        return t


def test_the_vehicle_clock_protocol_takes_nanoseconds():
    assert isinstance(_Clock(), VehicleClock) and not isinstance(_Seconds(), VehicleClock)
    assert vehicle_us_at(_Clock())(2.5) == 2_500_007
    to_vehicle = vehicle_clock(_Clock())
    assert to_vehicle is not None and to_vehicle(1e-6) == 8
    assert vehicle_clock(None) is None
    with pytest.raises(TypeError, match="_Seconds: expected a to_vehicle_us"):
        vehicle_clock(_Seconds())


def test_the_rules_read_the_system_clock_unless_given_another():
    """The one seam for time-based rules: by default the system's monotonic clock (behaviour as
    ``time.monotonic``), one clock per video source and per link, shared by the link's parts; a
    test's ManualClock is that clock moved on, never back."""
    import time

    from estimator.timebase import SYSTEM_CLOCK
    from link.mavlink import MavlinkLink
    from link.video import open_video
    from tests.helpers import ManualClock

    a = time.monotonic_ns()
    b, s = SYSTEM_CLOCK.monotonic_ns(), SYSTEM_CLOCK.monotonic()
    c = time.monotonic_ns()
    assert a <= b <= c and a / 1e9 <= s <= c / 1e9
    link = MavlinkLink("udpin:127.0.0.1:0")
    assert link.local_clock is link.clock.local_clock is link.vehicle.local_clock is SYSTEM_CLOCK
    src = open_video("udp://127.0.0.1:0")
    assert src.local_clock is SYSTEM_CLOCK
    src.stop()
    clock = ManualClock()
    link = MavlinkLink("udpin:127.0.0.1:0", local_clock=clock)
    assert link.clock.local_clock is link.vehicle.local_clock is clock
    t0 = clock.monotonic_ns()
    clock.advance(1.5)
    moved = clock.monotonic_ns() - t0
    assert 1_500_000_000 <= moved < 1_500_000_000 + (time.monotonic_ns() - a)
    with pytest.raises(ValueError, match="does not go back"):
        clock.advance(-0.1)
    clock.freeze()
    held = clock.monotonic_ns()
    t = time.monotonic_ns()
    while time.monotonic_ns() == t:   # real time passes ...
        pass
    assert clock.monotonic_ns() == held   # ... a frozen clock does not
    clock.advance(0.25)
    assert clock.monotonic_ns() == held + 250_000_000 and clock.monotonic() == (held + 250_000_000) / 1e9

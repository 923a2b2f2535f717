"""The timed checks at both ends of machine speed, in the normal suite.

One short SLS flight with a camera of a quarter of the pixels (428 x 240: the detector, the
decoder and the renderer do about a quarter of the work, as on a machine about 4x faster),
and one at the full 856 x 480 beside two busy loops started here (on two cores the service,
the fake vehicle and the test share what the loops leave: a machine about half as fast).
The same assertions hold at both ends: each is what the code guarantees (nothing vanishes
without a counter, the age rule on the wire, the estimates at their capture time, the
covariance honest), not what one machine's speed gave. Each flight also scores an
autopilot's time rules on loopback, where the pipeline's own latency is all the lag there
is: ArduPilot's least lag at the fast end (the end where a bound on it tied to a slow CPU
fails), PX4's fusion at arrival at the slow end. ``tools/speed_ends.py`` runs the whole
flight tier at both ends.
"""
from __future__ import annotations

import numpy as np
import pytest

from gcs.config import SCHEMA
from gcs.demo import fly
from link.fakevehicle.scenario import scenario_path
from tests.helpers import (assert_frames_accounted, busy_loops, scaled_camera_yaml, trace_within_k_sigma,
                           tx_withheld)

ROOT = scenario_path("sls").parents[1]      # configs/
FLIGHT_S = 10.0
PIXEL_SCALE = 0.5                            # per axis: a quarter of the pixels


def _scaled_camera(path, scale: float) -> str:
    """The scenario's camera (configs/cameras/bebop2.yaml) scaled by ``scale`` per axis."""
    path.write_text(scaled_camera_yaml((ROOT / "cameras" / "bebop2.yaml").read_text(), scale))
    return str(path)


@pytest.fixture(scope="module")
def fast_scenario(tmp_path_factory):
    """configs/scenarios/sls.toml on the scaled camera, with absolute paths."""
    d = tmp_path_factory.mktemp("fast")
    text = scenario_path("sls").read_text()
    text = text.replace('map = "../maps/lab3.toml"', f'map = "{ROOT / "maps" / "lab3.toml"}"')
    text = text.replace('camera = "../cameras/bebop2.yaml"', f'camera = "{_scaled_camera(d / "cam.yaml", PIXEL_SCALE)}"')
    assert str(ROOT) in text
    out = d / "sls-fast.toml"
    out.write_text(text)
    return str(out)


def _assert_holds_at_any_speed(res):
    v, s = res["vehicle"], res["service"]
    # (no "never lost": a service starved past filter.max_coast_s goes lost, as it must)
    assert v["estimates"] > 0, s["state"]
    assert_frames_accounted(res)
    m = s["mavlink"]
    # every estimate sent reaches the autopilot on loopback, but for what the link withheld and
    # counted and those still in flight when the vehicle stopped listening (its last 0.5 s)
    withheld = tx_withheld(m)
    tail = 0.5 * v["estimates"] / max(1e-9, v["duration_s"] - v["first_estimate_t"]) + 2
    assert v["estimates"] >= s["estimates_sent"] - withheld - tail, (v["estimates"], s["estimates_sent"], withheld)
    # the age at the vehicle, from its own trace: most arrivals within the service's max_age_ms
    assert np.median(res["trace"]["latency_ms"]) <= SCHEMA["filter"]["max_age_ms"].default
    # nothing arrives stamped after its arrival (wrong_time is not the check here: an autopilot's
    # time rules fuse at arrival or at the least lag, by design away from the capture time)
    assert v["autopilot"]["from_the_future"] == 0, v["autopilot"]
    assert trace_within_k_sigma(res["trace"], 3) >= 0.9


def _assert_time_rules(res, flavour: str):
    """On loopback, each autopilot's rules: PX4 before convergence fuses at arrival, ArduPilot at
    the smallest lag minus VISO_DELAY_MS; the fake vehicle scores at that time, not at usec."""
    ap = res["vehicle"]["autopilot"]
    assert ap["time_rules"] == flavour
    if flavour == "px4":
        # not converged in 10 s (it takes 500 samples at 10 Hz, 50 s): every estimate fused at its arrival
        assert ap["timesync_converged"] is False and ap["latency_ms_p95"] == pytest.approx(0.0, abs=1e-3)
        # the loopback round trip passes PX4's gate, and the answers are on the vehicle clock:
        # off by at most half the round trip (the trips' asymmetry) and our clock's 2 ms
        assert ap["timesync_samples"] > 0 and ap["answer_offset_ms_p50"] <= ap["answer_rtt_ms_p50"] / 2 + 2.0
    else:
        # the least (arrival - capture): the pipeline's latency, however fast, and never below 0
        assert ap["lag_offset_us"] is not None and ap["lag_offset_us"] > 0
    # fused at a time later than the capture by the latency: scored there, errors differ from usec's
    assert ap["time_error_ms_p50"] > 0


def test_fast_end_a_quarter_of_the_pixels(fast_scenario):
    res = fly(fast_scenario, duration=FLIGHT_S, log=lambda *_: None, flavour="ardupilot")
    vid, core = res["service"]["video"], res["service"]["core"]
    print(dict(decoded=vid["decoded"], core_frames=core["frames"], dropped=vid["dropped"], late=vid["late"]))
    # the fast end is fast: at a quarter of the pixels the core keeps up with most frames (it
    # takes about 4x less than a full frame's work), also beside two busy loops; a service
    # several times slower than that drops most of them (video.dropped) and fails here
    assert vid["decoded"] > 0 and core["frames"] >= 0.5 * vid["decoded"], dict(decoded=vid["decoded"], **core)
    _assert_holds_at_any_speed(res)
    _assert_time_rules(res, "ardupilot")


def test_slow_end_beside_two_busy_loops(request):
    # two in all: those of the session (--busy-loops) count. On two workers the other one's test
    # runs beside them too, as every test does in a suite run beside two busy loops.
    with busy_loops(max(0, 2 - request.config.getoption("--busy-loops"))):
        res = fly("sls", duration=FLIGHT_S, log=lambda *_: None, flavour="px4")
    _assert_holds_at_any_speed(res)
    _assert_time_rules(res, "px4")

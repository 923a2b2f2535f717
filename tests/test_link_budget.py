"""The telemetry link budget: frame sizes as pymavlink packs them, and what fits a 57.6k radio."""
import os

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from gcs.service import MAVLINK2_OVERHEAD, PAYLOAD_BYTES, link_budget  # noqa: E402


def test_payload_sizes_are_what_pymavlink_packs():
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=197)
    cov = [0.1] * 21
    msgs = dict(
        VISION_POSITION_ESTIMATE=mavlink2.MAVLink_vision_position_estimate_message(1, 1, 2, 3, 0.1, 0.2, 0.3, [0.1] * 21, 7),
        ODOMETRY=mavlink2.MAVLink_odometry_message(1, 1, 8, 1, 2, 3, [1, 0, 0, 0], 1, 1, 1, 1, 1, 1, cov, cov, 7, 3, 90),
        ATTITUDE=mavlink2.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0.1, 0.2, 0.3),
        TIMESYNC=mavlink2.MAVLink_timesync_message(2 ** 60 + 1, 2 ** 61 + 1),
    )
    for name, m in msgs.items():
        assert len(m.pack(mav)) <= PAYLOAD_BYTES[name] + MAVLINK2_OVERHEAD, name
        assert len(m.pack(mav)) >= PAYLOAD_BYTES[name] + MAVLINK2_OVERHEAD - 2, name  # trailing-zero truncation aside


def test_57k6_radio_budget():
    rates = {"ATTITUDE": 50.0, "LOCAL_POSITION_NED": 50.0}
    assert link_budget(0.0, rates, True, False) == (rates, 0.0, True)     # unlimited: unchanged
    fitted, hz, odo = link_budget(57.6, rates, True, False)
    cap = 57_600 / 8
    up = sum(r * (PAYLOAD_BYTES[k] + MAVLINK2_OVERHEAD) for k, r in fitted.items())
    assert up <= 0.5 * cap + 1e-6 and fitted["ATTITUDE"] == fitted["LOCAL_POSITION_NED"]
    assert not odo and 20.0 <= hz and hz * (PAYLOAD_BYTES["VISION_POSITION_ESTIMATE"] + MAVLINK2_OVERHEAD) <= 0.6 * cap
    # the downlink's share holds the estimates and what TagNav sends beside them each second once its
    # clock has converged: TIMESYNC (its requests at the steady period and its answers to PX4's), a
    # heartbeat and a STATUSTEXT, and no more is left unused than one estimate
    from gcs.link_budget import TIMESYNC_FRAMES_HZ
    from link.autopilots import PX4_TIMESYNC_RATE_HZ
    from link.mavlink.clock import TIMESYNC_PERIOD_S
    assert TIMESYNC_FRAMES_HZ == 1 / TIMESYNC_PERIOD_S + PX4_TIMESYNC_RATE_HZ
    frame = {k: PAYLOAD_BYTES[k] + MAVLINK2_OVERHEAD for k in PAYLOAD_BYTES}
    beside = TIMESYNC_FRAMES_HZ * frame["TIMESYNC"] + frame["HEARTBEAT"] + frame["STATUSTEXT"]
    assert 0 <= 0.6 * cap - beside - hz * frame["VISION_POSITION_ESTIMATE"] < 1e-6 * cap
    _, hz_signed, _ = link_budget(57.6, rates, False, True)
    assert hz_signed < hz                                                  # signatures cost bytes too


def test_the_configuration_docs_show_the_stream_bandwidth_the_link_budget_computes():
    from gcs.config import markdown
    from gcs.link_budget import stream_table

    assert stream_table() in markdown()

"""What fits a telemetry radio: the stream rates to request and the vision output rate, from
the link's capacity (``mavlink.link_kbit_s``) and the MAVLink 2 frame sizes."""
from __future__ import annotations

import logging

from gcs.config import MavlinkSection
from link.autopilots import PX4_TIMESYNC_RATE_HZ
from link.mavlink import MAVLINK2_OVERHEAD, SIGNATURE_LEN, payload_bytes
from link.mavlink.clock import TIMESYNC_PERIOD_S

__all__ = ["DOWNLINK_SHARE", "IMU_RATE_HZ", "MAVLINK2_OVERHEAD", "PAYLOAD_BYTES", "TIMESYNC_FRAMES_HZ", "UPLINK_SHARE", "link_budget",
           "requested_rates"]

log = logging.getLogger("tagnav.service")

#: HIGHRES_IMU rate requested for the imu propagation when mavlink.imu_rate_hz is 0.
IMU_RATE_HZ = 200.0

# MAVLink 2 frame sizes for the link budget: header 10 + checksum 2 (+ 13 when signed) +
# payload (common.xml, extensions included; pymavlink's unpacker sizes, from link.mavlink).
PAYLOAD_BYTES = {n: payload_bytes(n) for n in ("VISION_POSITION_ESTIMATE", "ODOMETRY", "ATTITUDE", "LOCAL_POSITION_NED",
                                               "HIGHRES_IMU", "TIMESYNC", "HEARTBEAT", "STATUSTEXT")}
UPLINK_SHARE, DOWNLINK_SHARE = 0.5, 0.6   # of a radio's capacity: room for retries, parameters, a GCS
# TIMESYNC frames TagNav sends each second once its clock has converged: its own requests and its
# answers to PX4's. The fast requests until convergence (and for FAST_AFTER_DOUBT_S after a doubt)
# are a transient of a few seconds that the share left above absorbs.
TIMESYNC_FRAMES_HZ = 1.0 / TIMESYNC_PERIOD_S + PX4_TIMESYNC_RATE_HZ


def link_budget(kbit_s: float, rates: dict[str, float], odometry: bool,
                signed: bool) -> tuple[dict[str, float], float, bool]:
    """Requested stream rates and vision output that fit a telemetry radio of ``kbit_s``.

    Returns (rates, max_vision_hz, odometry): the streams scaled down together to use at most
    ``UPLINK_SHARE`` of the link, and the estimates limited to ``DOWNLINK_SHARE`` after the
    heartbeat, TIMESYNC (``TIMESYNC_FRAMES_HZ``) and STATUSTEXT (<= 1/s); ODOMETRY is dropped
    first when both would fall below 15 Hz. ``kbit_s`` 0: no limit."""
    if not kbit_s:
        return dict(rates), 0.0, odometry
    cap = kbit_s * 1000.0 / 8.0
    frame = {k: v + MAVLINK2_OVERHEAD + (SIGNATURE_LEN if signed else 0) for k, v in PAYLOAD_BYTES.items()}
    up = sum(r * frame[k] for k, r in rates.items())
    scale = min(1.0, UPLINK_SHARE * cap / up) if up > 0 else 1.0
    fitted = {k: r * scale for k, r in rates.items()}
    fixed = frame["HEARTBEAT"] + TIMESYNC_FRAMES_HZ * frame["TIMESYNC"] + frame["STATUSTEXT"]
    room = max(0.0, DOWNLINK_SHARE * cap - fixed)
    per = frame["VISION_POSITION_ESTIMATE"] + (frame["ODOMETRY"] if odometry else 0)
    if odometry and room / per < 15.0:
        odometry, per = False, frame["VISION_POSITION_ESTIMATE"]
    return fitted, room / per, odometry


def requested_rates(m: MavlinkSection, use_imu: bool, signed: bool) -> tuple[dict[str, float], float, bool]:
    """The [mavlink] table's stream rates (HIGHRES_IMU for the imu propagation, which needs
    100-200 Hz), fitted to ``m.link_kbit_s`` by :func:`link_budget`: (rates, max_vision_hz, odometry)."""
    rates = {"ATTITUDE": m.attitude_rate_hz, "LOCAL_POSITION_NED": m.local_position_rate_hz}
    if m.imu_rate_hz > 0 or use_imu:
        rates["HIGHRES_IMU"] = m.imu_rate_hz or IMU_RATE_HZ
    rates, max_vision_hz, odometry = link_budget(m.link_kbit_s, rates, m.send_odometry, signed)
    if m.link_kbit_s:
        log.info("telemetry link %.1f kbit/s: streams requested at %s, estimates at most %.1f Hz%s",
                 m.link_kbit_s, ", ".join(f"{k} {r:.0f} Hz" for k, r in rates.items()),
                 max_vision_hz, "" if odometry or not m.send_odometry else " (no ODOMETRY: it does not fit)")
    return rates, max_vision_hz, odometry


def stream_table(rate_hz: float = 50.0, signed: bool = False) -> str:
    """The telemetry streams' bandwidth at ``rate_hz`` (docs/configuration.md, "Telemetry links")."""
    rows = ["| message | frame bytes | kbit/s at %g Hz |" % rate_hz, "|---|---|---|"]
    for name in ("ATTITUDE", "LOCAL_POSITION_NED", "HIGHRES_IMU", "VISION_POSITION_ESTIMATE", "ODOMETRY"):
        frame = PAYLOAD_BYTES[name] + MAVLINK2_OVERHEAD + (SIGNATURE_LEN if signed else 0)
        rows.append(f"| {name} | {frame} | {frame * rate_hz * 8 / 1000:.1f} |")
    return "\n".join(rows)


if __name__ == "__main__":  # pragma: no cover
    print(stream_table())

"""MAVLink 2 link to the autopilot: the ONE package of TagNav that imports pymavlink.

pymavlink picks its dialect from an environment variable at import time and its
connections are not thread-safe: both are contained here (:mod:`.wire`). One I/O thread owns
the connection; other threads talk to it through a queue (outputs) and callbacks (inputs).

Wire formats: docs/conventions.md "MAVLink output". Time: every input and output is on
the vehicle's clock, through a TIMESYNC offset filter (MAVLink timesync service).

What the link trusts (docs/service.md "Threat model"): one vehicle, pinned by system id,
component id and (UDP) source address from its first autopilot heartbeat or from the
configuration; everything else is counted and ignored. Its telemetry passes plausibility
gates before it reaches the motion model. Outputs go only to the vehicle's address and to
destinations the configuration names, never to whoever sent a datagram.

One module per capability, as MAVSDK splits plugins over one connection: :mod:`.transport`
(sockets, signing), :mod:`.vehicle` (pinning, heartbeats), :mod:`.clock` and :mod:`.timesync`
(the vehicle clock), :mod:`.telemetry`, :mod:`.vision` (what leaves, and when), :mod:`.rates`,
:mod:`.text` (STATUSTEXT, origin); :mod:`.link` wires them into :class:`MavlinkLink`.
"""
from link.mavlink.clock import (DOWN_WINDOW, JITTER_MIN_SAMPLES, STREAM_BACK_SAMPLES, STREAM_BACK_US,
                                TIMESYNC_FAST_PERIOD_S, TIMESYNC_PENDING, TIMESYNC_PERIOD_S, TWIST_FUTURE_US,
                                VEHICLE_RESUME_S, VEHICLE_SILENT_S, ClockSync)
from link.mavlink.link import QUEUE_SIZE, MavlinkLink
from link.mavlink.rates import ACK_ATTEMPTS, ACK_TIMEOUT_S, DEFAULT_RATES, MessageRates
from link.mavlink.telemetry import (DEFAULT_MAX_RATE, DEFAULT_MAX_SPEED, IMU_SOURCE_TIMEOUT_S, IMU_SOURCES, MG,
                                    TWIST_MAX_AGE_US, Telemetry)
from link.mavlink.text import (EKF_START_TEXT, ORIGIN_CHECK_S, ORIGIN_LOST_S, ORIGIN_RESEND_S, STATUSTEXT_LEN,
                              STATUSTEXT_MIN_INTERVAL_S, Origin, StatusText)
from link.mavlink.timesync import (TIMESYNC_CONVERGED, TIMESYNC_DRIFT_MIN_SPAN_NS, TIMESYNC_JUMP_MARGIN_NS,
                                   TIMESYNC_JUMP_SAMPLES, TIMESYNC_MAX_DRIFT, TIMESYNC_MAX_RTT_MS, TIMESYNC_WINDOW,
                                   TimesyncFilter)
from link.mavlink.transport import MAVLINK1_ADVICE, MAVLINK1_NOTICE_FRAMES, RECV_BURST, RECV_TIMEOUT_S, Transport
from link.mavlink.vehicle import HEARTBEAT_TIMEOUT_S, PIN_PROOF_SAMPLES, PIN_PROVE_S, Vehicle
from link.mavlink.vision import (AP_LAG_BLOCK, ARRIVAL_LATE_MAX_US, ESTIMATE_FUTURE_US, HOLD_EARLY_US,
                                 LATENCY_WINDOW, PX4_MAX_RTT_MS, SEND_DELAY_MAX_MS, VISO_DELAY_MAX_MS, HoldQueue,
                                 VisionOutput, send_time_advice, time_uncertainty_covariance)
from link.mavlink.wire import (COMP_ID_VIO, MAVLINK2_OVERHEAD, SIGNATURE_LEN, MavlinkError, load_signing_key,
                               mavlink2, mavutil, message_bytes, parse_destination, parse_url, payload_bytes)

__all__ = [
    "ACK_ATTEMPTS", "ACK_TIMEOUT_S", "AP_LAG_BLOCK", "ARRIVAL_LATE_MAX_US", "COMP_ID_VIO", "DEFAULT_MAX_RATE",
    "DEFAULT_MAX_SPEED", "DEFAULT_RATES", "DOWN_WINDOW", "EKF_START_TEXT", "ESTIMATE_FUTURE_US", "HEARTBEAT_TIMEOUT_S",
    "HOLD_EARLY_US", "IMU_SOURCES", "IMU_SOURCE_TIMEOUT_S", "JITTER_MIN_SAMPLES", "LATENCY_WINDOW",
    "MAVLINK1_ADVICE", "MAVLINK1_NOTICE_FRAMES", "MAVLINK2_OVERHEAD", "MG", "ORIGIN_CHECK_S", "ORIGIN_LOST_S",
    "PIN_PROOF_SAMPLES", "PIN_PROVE_S",
    "ORIGIN_RESEND_S", "PX4_MAX_RTT_MS",
    "QUEUE_SIZE", "RECV_BURST", "RECV_TIMEOUT_S", "SEND_DELAY_MAX_MS", "SIGNATURE_LEN", "STATUSTEXT_LEN",
    "STATUSTEXT_MIN_INTERVAL_S", "STREAM_BACK_SAMPLES", "STREAM_BACK_US", "TIMESYNC_CONVERGED",
    "TIMESYNC_DRIFT_MIN_SPAN_NS", "TIMESYNC_FAST_PERIOD_S", "TIMESYNC_JUMP_MARGIN_NS", "TIMESYNC_JUMP_SAMPLES",
    "TIMESYNC_MAX_DRIFT", "TIMESYNC_MAX_RTT_MS", "TIMESYNC_PENDING", "TIMESYNC_PERIOD_S", "TIMESYNC_WINDOW",
    "TWIST_FUTURE_US", "TWIST_MAX_AGE_US", "VEHICLE_RESUME_S", "VEHICLE_SILENT_S", "VISO_DELAY_MAX_MS",
    "ClockSync", "HoldQueue", "MavlinkError", "MavlinkLink", "MessageRates", "Origin", "StatusText", "Telemetry",
    "TimesyncFilter", "Transport", "Vehicle", "VisionOutput", "load_signing_key", "mavlink2",
    "mavutil", "message_bytes", "parse_destination", "parse_url", "payload_bytes", "send_time_advice",
    "time_uncertainty_covariance"]

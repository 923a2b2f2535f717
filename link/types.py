"""Typed messages shared by link/ and gcs/ (no pymavlink types leak out of link/mavlink.py). The
estimator's own types (Twist, ImuSample, VisionEstimate: estimator/types.py) are handed on from
here, so the link's code names one module for every message.

Times are integers in microseconds on the VEHICLE's clock (microseconds since the
autopilot's boot, the clock of its own time_boot_ms / time_usec fields), see
docs/conventions.md "MAVLink output".
"""
from __future__ import annotations

import functools
from dataclasses import asdict, dataclass, field

import numpy as np

from estimator.types import ImuSample, Twist, VisionEstimate, vec3


@functools.cache
def _triu(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Row-major upper-triangle indices of an n x n matrix (np.triu_indices, computed once)."""
    return np.triu_indices(n)


def cov_to_upper(C, n: int = 6) -> list[float]:
    """(n, n) symmetric covariance -> upper triangle row-major (n(n+1)/2 floats) for MAVLink."""
    C = np.asarray(C, dtype=float)
    if C.shape != (n, n):
        raise ValueError(f"covariance: expected shape ({n}, {n}), got {C.shape}")
    return C[_triu(n)].tolist()


def upper_to_cov(u, n: int = 6) -> np.ndarray:
    """Upper triangle row-major (n(n+1)/2 floats) -> symmetric (n, n); inverse of cov_to_upper."""
    u = np.asarray(u, dtype=float).ravel()
    m = n * (n + 1) // 2
    if u.size != m:
        raise ValueError(f"covariance: expected {m} floats (upper triangle of {n}x{n}), got {u.size}")
    C = np.zeros((n, n))
    iu = _triu(n)
    C[iu] = u
    C.T[iu] = u
    return C


@dataclass(frozen=True)
class Attitude:
    """ATTITUDE from the autopilot: ZYX Euler angles of body FRD w.r.t. NED, body rates (p, q, r)."""

    time_us: int
    roll: float
    pitch: float
    yaw: float
    rates: tuple[float, float, float]   # rad/s

    def __post_init__(self):
        object.__setattr__(self, "rates", vec3(self.rates, "Attitude.rates"))


@dataclass
class LinkCounters:
    """What a MAVLink link saw and did; dict-able for the service's status.

    rx_messages counts every frame that decoded with a valid CRC (any system); the
    rx_* error counters each count one parser event (a datagram can hold several).
    """

    rx_bytes: int = 0
    rx_datagrams: int = 0
    rx_messages: int = 0
    rx_bad_crc: int = 0
    rx_malformed: int = 0          # bad prefix / length / flags / truncated frame
    rx_unknown: int = 0            # message id not in the dialect
    rx_mavlink1: int = 0           # valid MAVLink 1 frames: ignored (MAVLink 2 only)
    rx_other_system: int = 0       # valid frames from a system that is not our vehicle
    rx_other_component: int = 0    # the vehicle's system id, another component
    rx_other_address: int = 0      # the vehicle's ids from another UDP address (or before its heartbeat)
    rx_unsigned_rejected: int = 0  # signing on, frame unsigned
    rx_bad_signature: int = 0      # signing on, signature wrong
    rx_replayed: int = 0           # signing on, signature right, timestamp not newer (replay)
    rx_time_back: int = 0          # a stream's boot time went back (replay, reorder, or a reboot)
    rx_handled: int = 0            # frames from our vehicle that were used
    tx_messages: int = 0
    tx_errors: int = 0
    tx_dropped: int = 0            # outgoing queue full
    tx_no_vehicle: int = 0         # queued before the vehicle (and its address) was known
    tx_old_clock: int = 0          # estimate stamped before a vehicle clock reset, or with no clock
    tx_future: int = 0             # estimate stamped after the vehicle's now: never sent
    tx_too_old: int = 0            # estimate older than max_age_ms when it would have left
    tx_missed_slot: int = 0        # held estimate too late for its slot, to an autopilot that stamps on arrival
    statustext_sent: int = 0
    statustext_suppressed: int = 0  # replaced by a newer text within the 1 s rate limit
    timesync_samples: int = 0
    timesync_rejected: int = 0     # round trip above the limit
    timesync_suspect: int = 0      # outside its error bound around the estimate
    timesync_unsolicited: int = 0  # an answer to no request of ours
    timesync_duplicates: int = 0   # a second answer to one request (a router with two answerers)
    timesync_conflicts: int = 0    # ... on another clock: two systems claim to be the vehicle
    timesync_resets: int = 0       # vehicle clock resets (jumps, reboots): see clock_epoch
    rate_requests_acked: int = 0
    rate_requests_failed: int = 0
    twists: int = 0
    twists_no_clock: int = 0       # before the vehicle clock was known
    twists_rejected: int = 0       # failed a plausibility gate (the sum of the next four)
    twists_rejected_speed: int = 0
    twists_rejected_rate: int = 0
    twists_rejected_future: int = 0
    twists_rejected_age: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)

    def rx_errors(self) -> int:
        return (self.rx_bad_crc + self.rx_malformed + self.rx_unknown + self.rx_mavlink1
                + self.rx_unsigned_rejected + self.rx_bad_signature + self.rx_replayed)


@dataclass(frozen=True)
class VisionReport:
    """The fake vehicle's verdict on one received estimate, against the truth at its time of validity.

    kind: "VISION_POSITION_ESTIMATE" or "ODOMETRY"; estimate: the decoded message as our type;
    position_error (3,) m estimate - truth (NED); rotation_error_rad: angle of R_true^T R_est.
    """

    kind: str
    estimate: VisionEstimate
    truth_position_ned: np.ndarray
    truth_rpy: np.ndarray
    position_error: np.ndarray
    rotation_error_rad: float
    fields: dict = field(default_factory=dict)  # the raw decoded fields (MAVSDK JSON)


__all__ = ["cov_to_upper", "upper_to_cov", "Twist", "Attitude", "ImuSample", "VisionEstimate",
           "LinkCounters", "VisionReport"]

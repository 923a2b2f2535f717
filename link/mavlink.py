"""MAVLink 2 link to the autopilot: the ONE module of TagNav that imports pymavlink.

pymavlink picks its dialect from an environment variable at import time and its
connections are not thread-safe: both are contained here. One I/O thread owns the
connection; other threads talk to it through a queue (outputs) and callbacks (inputs).

Wire formats: docs/conventions.md "MAVLink output". Time: every input and output is on
the vehicle's clock, through a TIMESYNC offset filter (MAVLink timesync service).

What the link trusts (docs/service.md "Threat model"): one vehicle, pinned by system id,
component id and (UDP) source address from its first autopilot heartbeat or from the
configuration; everything else is counted and ignored. Its telemetry passes plausibility
gates before it reaches the motion model. Outputs go only to the vehicle's address and to
destinations the configuration names, never to whoever sent a datagram.
"""
from __future__ import annotations

import functools
import hashlib
import heapq
import hmac
import logging
import math
import os
import queue
import select
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np

os.environ["MAVLINK20"] = "1"  # before mavutil: covariance/reset_counter are MAVLink 2 extensions
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from estimator import lie  # noqa: E402
from estimator.outputs import euler_rate_matrix  # noqa: E402
from link.types import (Attitude, ImuSample, LinkCounters, Twist, VisionEstimate,  # noqa: E402
                        cov_to_upper)

log = logging.getLogger(__name__)

COMP_ID_VIO = mavlink2.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY  # 197
# What the motion model uses: ATTITUDE (rates, attitude) + LOCAL_POSITION_NED (velocity).
# HIGHRES_IMU is requested only when a consumer asks for it (on_imu + a rate): at 50 Hz it
# alone is ~30 kbit/s, which with the two above does not fit a 57.6 kbit/s telemetry radio.
DEFAULT_RATES = {"ATTITUDE": 50.0, "LOCAL_POSITION_NED": 50.0}
HEARTBEAT_TIMEOUT_S = 3.0
IMU_SOURCES = ("HIGHRES_IMU", "SCALED_IMU", "RAW_IMU")   # preferred first
IMU_SOURCE_TIMEOUT_S = 1.0
MG = 9.80665e-3                # m/s^2 per milli-g
RECV_TIMEOUT_S = 0.02          # every receive waits at most this long
RECV_BURST = 64                # UDP datagrams read per loop turn at most
ACK_TIMEOUT_S = 0.5            # per SET_MESSAGE_INTERVAL attempt
ACK_ATTEMPTS = 5
TIMESYNC_PERIOD_S = 1.0
TIMESYNC_FAST_PERIOD_S = 0.1   # until the filter has converged, and while the clock looks wrong
TIMESYNC_MAX_RTT_MS = 1000.0   # default limit of an accepted round trip (WiFi, telemetry radios)
TIMESYNC_WINDOW = 256          # samples in the sliding window: ~4 min at 1 Hz, for the drift
TIMESYNC_CONVERGED = 10        # samples since the last reset before the offset counts as converged
TIMESYNC_JUMP_MARGIN_NS = 20_000_000   # beyond a sample's own error bound: a clock jump, not noise
TIMESYNC_JUMP_SAMPLES = 3      # consecutive such samples, agreeing among themselves, reset the filter
TIMESYNC_MAX_DRIFT = 5e-4      # |d offset / dt| bound (crystals are ~50 ppm)
TIMESYNC_DRIFT_MIN_SPAN_NS = 30_000_000_000   # drift is fitted only over at least 30 s of samples
TIMESYNC_PENDING = 64          # outstanding requests remembered (answers must echo one of them)
STREAM_BACK_US = 500_000       # a stream's boot time going back by more than this ...
STREAM_BACK_SAMPLES = 2        # ... in this many consecutive samples is a vehicle reboot
TWIST_FUTURE_US = 200_000      # a twist later than the vehicle's "now" + this (+ sync uncertainty)
TWIST_MAX_AGE_US = 1_000_000   # or older than this is not used
DEFAULT_MAX_SPEED = 50.0       # m/s, |v| of a plausible twist (configurable)
DEFAULT_MAX_RATE = np.radians(2000.0)  # rad/s per axis: the usual gyro full scale
ESTIMATE_FUTURE_US = 50_000    # an estimate stamped later than now + this is never sent
SEND_DELAY_MAX_MS = 1000.0     # longest configurable hold (mavlink.send_delay_ms)
HOLD_EARLY_US = 300            # a held estimate leaves when its time is this close (timer granularity)
ARRIVAL_LATE_MAX_US = 10_000   # to an autopilot that stamps on arrival, a held estimate later than its slot
                               # by more than this is not sent (it would be fused that much late)
JITTER_MIN_SAMPLES = 10        # one-way trips before their spread counts as the link's jitter
AP_LAG_BLOCK = 100             # ArduPilot's JitterCorrection convergence_loops: samples before its least lag settles
LATENCY_WINDOW = 300           # estimates the latency percentiles in the status are taken over
DOWN_WINDOW = 100              # TIMESYNC trips to the vehicle its least one-way time is taken over
PX4_MAX_RTT_MS = 10.0          # PX4 uses only TIMESYNC round trips below this (Timesync.hpp MAX_RTT_SAMPLE)
VISO_DELAY_MAX_MS = 250.0      # ArduPilot: VISO_DELAY_MS range, and EKF3's buffer never reaches further
VEHICLE_SILENT_S = 0.25        # no estimate to a vehicle silent this long (and 10 of its usual gaps)
VEHICLE_RESUME_S = 0.2         # ... nor in this long after it is heard again, nor before its clock is
                               # seen again: STREAM_BACK_SAMPLES samples of one timed stream, or a
                               # TIMESYNC answer to a request sent after it spoke again
STATUSTEXT_LEN = 50
STATUSTEXT_MIN_INTERVAL_S = 1.0
ORIGIN_RESEND_S = 1.0
MAVLINK1_NOTICE_FRAMES = 5     # MAVLink 1 frames and not one MAVLink 2 frame: say so
QUEUE_SIZE = 256
MAVLINK1_ADVICE = ("vehicle speaks MAVLink 1 only; TagNav needs MAVLink 2: set SERIALn_PROTOCOL=2 "
                   "(ArduPilot) or MAV_PROTO_VER=2 (PX4)")

# Heartbeat types that are not an autopilot (never learnt as the target vehicle).
_NOT_AUTOPILOT_TYPES = {mavlink2.MAV_TYPE_GCS, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                        mavlink2.MAV_TYPE_CAMERA, mavlink2.MAV_TYPE_GIMBAL, mavlink2.MAV_TYPE_ADSB}
_AUTOPILOT_NAMES = {mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA: "ArduPilot", mavlink2.MAV_AUTOPILOT_PX4: "PX4",
                    mavlink2.MAV_AUTOPILOT_GENERIC: "generic"}
_SIGN_TS = struct.Struct("<IH")


class MavlinkError(Exception):
    """Configuration error of the MAVLink link (URL, key file, system id)."""


def load_signing_key(path: str | os.PathLike) -> bytes:
    """Read a MAVLink 2 signing key: exactly 32 raw bytes, or 64 hex characters (whitespace ignored)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise MavlinkError(f"signing key file {p}: cannot read ({e.strerror})") from e
    if len(data) == 32:
        return data
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (ValueError, UnicodeDecodeError):
            pass
    raise MavlinkError(f"signing key file {p}: expected exactly 32 raw bytes or 64 hex characters, "
                       f"got {len(data)} bytes")


def parse_url(url: str) -> tuple[str, dict]:
    """Check a connection string and return (pymavlink device, kwargs).

    Accepted: ``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``tcpin:HOST:PORT``,
    and serial devices ``/dev/ttyX:BAUD`` or ``serial:/dev/ttyX:BAUD`` (``,BAUD`` also accepted).
    """
    if not isinstance(url, str) or not url:
        raise MavlinkError(f"MAVLink url: expected a string such as 'udpin:127.0.0.1:14550', got {url!r}")
    scheme, _, rest = url.partition(":")
    if scheme in ("udpin", "udpout", "tcp", "tcpin"):
        host, _, port = rest.rpartition(":")
        if not host or not port.isdigit() or not 0 <= int(port) < 65536:
            raise MavlinkError(f"MAVLink url {url!r}: expected {scheme}:HOST:PORT")
        return f"{scheme}:{host}:{int(port)}", {}
    dev = rest if scheme == "serial" else url
    for sep in (":", ","):
        path, s, baud = dev.rpartition(sep)
        if s and baud.isdigit() and path:
            return path, {"baud": int(baud)}
    raise MavlinkError(f"MAVLink url {url!r}: expected udpin:/udpout:/tcp:/tcpin:HOST:PORT "
                       "or a serial device with a baud rate, e.g. /dev/ttyACM0:921600")


def parse_destination(text: str) -> tuple[str, int]:
    """``HOST:PORT`` of an extra UDP destination (an IPv4 address: nothing is resolved per packet)."""
    host, _, port = str(text).rpartition(":")
    try:
        socket.inet_aton(host)
        ok = port.isdigit() and 0 < int(port) < 65536 and host.count(".") == 3
    except OSError:
        ok = False
    if not ok:
        raise MavlinkError(f"MAVLink destination {text!r}: expected IPV4:PORT, e.g. 127.0.0.1:14551")
    return host, int(port)


MAVLINK2_OVERHEAD = 12         # header 10 + checksum 2
SIGNATURE_LEN = 13             # link id 1 + timestamp 6 + signature 6


def payload_bytes(name: str) -> int:
    """Full payload of a MAVLink 2 message in bytes, extensions included (pymavlink's unpacker size)."""
    msg_id = getattr(mavlink2, f"MAVLINK_MSG_ID_{name}", None)
    if msg_id is None:
        raise MavlinkError(f"MAVLink message {name!r}: not in the common dialect")
    return mavlink2.mavlink_map[msg_id].unpacker.size


def message_bytes(name: str) -> int:
    """Bytes of one MAVLink 2 frame of this message at full payload (unsigned): header 10 + CRC 2."""
    return payload_bytes(name) + MAVLINK2_OVERHEAD


class TimesyncFilter:
    """Offset of the vehicle clock w.r.t. ours, from TIMESYNC round trips (NTP's clock filter).

    Each answered request gives a sample theta = tc1 - (ts1 + t_now) / 2 with round trip
    delta = t_now - ts1; on any path whose one-way delays are >= 0 the true offset lies in
    [theta - delta/2, theta + delta/2], so the samples with the smallest delta are the most
    trustworthy (RFC 5905 section 10, the clock filter). The estimate comes from the lower-delay
    half of a sliding window of TIMESYNC_WINDOW samples (see _fit), with the drift tracked.
    Its uncertainty is half the best round trip in the window. A sample outside its own error bound around the estimate is a suspect;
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
        self.samples = 0       # accepted since the last reset
        self.resets = 0

    def reset(self) -> None:
        """Forget the vehicle clock (a reboot): offset unknown until the next sample."""
        self._samples.clear()
        self._suspects.clear()
        self._a, self._b, self.samples = 0.0, 0.0, 0
        self._uncertainty_ns = None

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

    def rtt_percentiles_ms(self) -> tuple[float | None, float | None]:
        if not self._rtts:
            return None, None
        r = np.asarray(self._rtts, dtype=float) / 1e6
        return float(np.percentile(r, 50)), float(np.percentile(r, 95))

    def update(self, tc1_ns: int, ts1_ns: int, now_ns: int, allow_reset: bool = True) -> str:
        """Feed one answered request; returns "ok", "rejected" (round trip), "suspect" or "reset"
        (only with ``allow_reset``; otherwise suspects stay suspects)."""
        rtt = int(now_ns) - int(ts1_ns)
        if rtt < 0:
            return "rejected"
        self._rtts.append(rtt)
        if rtt > self.max_rtt_ns:
            return "rejected"
        t_mid = (int(ts1_ns) + int(now_ns)) // 2
        sample = (t_mid, float(tc1_ns) - (float(ts1_ns) + float(now_ns)) / 2.0, rtt)
        if self._samples:
            best = min(r for _, _, r in self._samples)
            dev = sample[1] - self.offset_at(t_mid)
            bound = (rtt + best) / 2.0 + TIMESYNC_JUMP_MARGIN_NS + TIMESYNC_MAX_DRIFT * abs(t_mid - self._t_ref)
            if abs(dev) > bound:
                self._suspects.append(sample)
                del self._suspects[:-TIMESYNC_JUMP_SAMPLES]
                if (len(self._suspects) < TIMESYNC_JUMP_SAMPLES or not self._agree(self._suspects)
                        or not allow_reset):
                    return "suspect"
                fresh = list(self._suspects)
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

    @staticmethod
    def _agree(samples) -> bool:
        """The suspects bound one offset: their error intervals overlap (up to the margin)."""
        lo = max(th - r / 2.0 for _, th, r in samples)
        hi = min(th + r / 2.0 for _, th, r in samples)
        return lo <= hi + TIMESYNC_JUMP_MARGIN_NS

    def _fit(self) -> None:
        """The lower-delay half of the window (and none slower than twice the best round trip):
        their mean offset, or once they span 30 s a line through them (offset at the newest
        sample and drift, bounded to 500 ppm).

        Why half and not NTP's single best sample: with symmetric jitter the error (up - down) / 2
        does not depend on the round trip up + down, so averaging many samples is what helps;
        dropping the slower half still removes the queueing bursts that make a sample lopsided.
        """
        allv = list(self._samples)
        self._t_ref = allv[-1][0]
        self._uncertainty_ns = min(r for _, _, r in allv) / 2.0
        by_rtt = sorted(allv, key=lambda x: x[2])
        # at most twice the best round trip (+2 ms): with a few fast samples among slow ones
        # (a busy peer answering late) only the fast ones count, so the error stays within
        # about the best round trip whatever the rest do
        limit = min(by_rtt[(len(by_rtt) - 1) // 2][2], 2 * by_rtt[0][2] + 2_000_000)
        sel = [x for x in by_rtt if x[2] <= limit]
        if len(sel) < 3:
            sel = by_rtt[:3]
        t = np.array([x[0] for x in sel], dtype=float) - self._t_ref
        th = np.array([x[1] for x in sel], dtype=float)
        if len(sel) >= 8 and np.ptp(t) >= TIMESYNC_DRIFT_MIN_SPAN_NS:
            A = np.column_stack([np.ones_like(t), t])
            _, b = np.linalg.lstsq(A, th, rcond=None)[0]
            self._b = float(np.clip(b, -TIMESYNC_MAX_DRIFT, TIMESYNC_MAX_DRIFT))
        self._a = float(np.mean(th - self._b * t))


def _check_signature_first(mav, msgbuf, srcSystem: int, srcComponent: int, note: Callable[[str], None]) -> bool:
    """pymavlink's ``MAVLink.check_signature`` with the order fixed: HMAC first, timestamp second.

    pymavlink (dialects/v20 ``MAVLink.check_signature``) stores a frame's signing timestamp
    for its (link id, system, component) stream *before* comparing the signature, so one
    forged frame with a timestamp near 2^48 makes every later genuine frame "old". Here
    nothing about the stream changes unless the SHA-256 signature (MAVLink 2 signing
    spec: first 6 bytes of sha256(key + frame without the signature)) is right.
    """
    s = mav.signing
    digest = hashlib.sha256(s.secret_key + bytes(msgbuf[:-6])).digest()[:6]
    if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
        note("bad_signature")
        return False
    tlow, thigh = _SIGN_TS.unpack(bytes(msgbuf[-12:-6]))
    timestamp = tlow + (thigh << 32)
    stream = (msgbuf[-13], srcSystem, srcComponent)
    last = s.stream_timestamps.get(stream)
    # the same replay rules as pymavlink: a known stream must move forward, a new one may
    # be at most a minute behind our own timestamp (10 us units)
    if (last is not None and timestamp <= last) or (last is None and timestamp + 6_000_000 < s.timestamp):
        note("replayed")
        return False
    s.stream_timestamps[stream] = timestamp
    s.timestamp = max(s.timestamp, timestamp)
    return True


def _f32(x) -> float:
    return float(np.float32(x))


class HoldQueue:
    """Estimates held until their time of validity + a constant delay D (all times us, vehicle clock).

    Pure bookkeeping, no clock read: :meth:`push` with the current time either keeps the item
    (due at ``time_us + D``) or says it is already late; :meth:`pop_due` returns what is due,
    in due order. An item whose due time is within ``HOLD_EARLY_US`` counts as due (the I/O
    loop cannot wake more precisely than that).
    """

    def __init__(self, delay_us: int):
        self.delay_us = int(delay_us)
        self._heap: list = []
        self._seq = 0
        self.held = 0
        self.late = 0
        self.late_us: deque[int] = deque(maxlen=LATENCY_WINDOW)      # how late the late ones came
        self.release_us: deque[int] = deque(maxlen=LATENCY_WINDOW)   # held ones: released - due

    def __len__(self) -> int:
        return len(self._heap)

    def push(self, time_us: int, item, now_us: int | None) -> bool:
        """Keep ``item`` (True), or False: it is due already (counted late) and should go now."""
        due = int(time_us) + self.delay_us
        if now_us is not None and now_us + HOLD_EARLY_US >= due:
            self.late += 1
            self.late_us.append(int(now_us) - due)
            return False
        self.held += 1
        self._seq += 1
        heapq.heappush(self._heap, (due, self._seq, item))
        return True

    def pop_due(self, now_us: int | None) -> list:
        """``(item, late_us)`` for the items due at ``now_us``, in due order: ``late_us`` is how far
        after its due time it leaves (None: the clock is gone, so all of them, to be judged as they leave)."""
        out = []
        while self._heap and (now_us is None or self._heap[0][0] <= now_us + HOLD_EARLY_US):
            due, _, item = heapq.heappop(self._heap)
            late = None
            if now_us is not None:
                late = int(now_us) - due
                self.release_us.append(late)
            out.append((item, late))
        return out

    def wait_us(self, now_us: int) -> float:
        """Microseconds until the next item is due (inf: nothing held)."""
        return float("inf") if not self._heap else max(0.0, self._heap[0][0] - HOLD_EARLY_US - now_us)

    def clear(self) -> int:
        n = len(self._heap)
        self._heap.clear()
        return n


def time_uncertainty_covariance(cov: np.ndarray, rpy, v_body, w_body, sigma_t_s: float) -> np.ndarray:
    """``cov`` (6x6, x y z roll pitch yaw, NED) plus what a time-of-validity error of standard
    deviation ``sigma_t_s`` costs: the autopilot fuses the pose at t + dt, where the vehicle has
    moved by v dt and turned by (Euler rates) dt, so ``J J^T sigma_t^2`` is added with J the
    time derivative of the pose: v_ned = R_ned_body v_body, and the ZYX Euler rates from the
    body rates w_body."""
    out = np.array(cov, dtype=float, copy=True)
    if not (sigma_t_s > 0 and np.isfinite(sigma_t_s)):
        return out
    rpy = np.asarray(rpy, dtype=float)
    v_ned = lie.euler_zyx_to_rotation(*rpy) @ np.asarray(v_body, dtype=float)
    euler_rates = euler_rate_matrix(rpy) @ np.asarray(w_body, dtype=float)
    J = np.concatenate([v_ned, euler_rates])
    return out + np.outer(J, J) * float(sigma_t_s) ** 2


def send_time_advice(autopilot: str | None, send_delay_ms: float, sent_age_ms: tuple | None,
                     rtt_ms_p50: float | None, rtt_ms_best: float | None) -> dict:
    """The autopilot's vision delay parameter for what this link measured (docs/setup-px4.md,
    docs/setup-ardupilot.md).

    ``sent_age_ms``: (min, p50, p95) of capture -> on the wire, vehicle clock; the round
    trips: TIMESYNC's median, and ``rtt_ms_best`` twice the least one-way time to the vehicle
    (or the best round trip). One-way times are half of these.

    - PX4 converges its TIMESYNC only on round trips under 10 ms; then ``sync_stamp`` gives the
      time TagNav sent (the capture time) and ``EKF2_EV_DELAY`` is 0. Otherwise every estimate
      is stamped on arrival: ``EKF2_EV_DELAY`` = the typical capture-to-arrival time, median
      age on the wire + half the median round trip (with a hold, the age is the hold).
    - ArduPilot maps each estimate by the least (arrival - usec) of the last 100: ``VISO_DELAY_MS``
      = the least age on the wire + the least one-way time; above 250 ms it cannot be set.
    """
    out: dict = dict(send_delay_ms=send_delay_ms)
    if sent_age_ms is None or rtt_ms_p50 is None:
        out["note"] = "no estimate sent yet (or no TIMESYNC answer): nothing measured"
        return out
    age_min, age_p50, _ = sent_age_ms
    best = rtt_ms_best if rtt_ms_best is not None else rtt_ms_p50
    px4_converges = rtt_ms_p50 < PX4_MAX_RTT_MS
    ev = 0.0 if px4_converges else age_p50 + rtt_ms_p50 / 2.0
    viso = age_min + best / 2.0
    out.update(px4_timesync_converges=px4_converges, ekf2_ev_delay_ms=round(ev, 1), viso_delay_ms=round(viso, 1))
    notes = []
    if autopilot in (None, "PX4", "generic") and not px4_converges:
        notes.append(f"PX4 stamps on arrival (round trip {rtt_ms_p50:.0f} ms >= 10 ms): set EKF2_EV_DELAY = "
                     f"{ev:.0f} ms" + ("" if send_delay_ms else "; mavlink.send_delay_ms (the pipeline's p95) "
                                       "makes that latency constant"))
    if autopilot in (None, "ArduPilot", "generic"):
        if viso > VISO_DELAY_MAX_MS:
            notes.append(f"VISO_DELAY_MS would have to be {viso:.0f} ms, above ArduPilot's 250 ms limit: EKF3 fuses "
                         f"every estimate {viso - VISO_DELAY_MAX_MS:.0f} ms late; lower the latency "
                         "(a faster link, mavlink.send_delay_ms lower, fewer telemetry streams)")
        else:
            notes.append(f"set VISO_DELAY_MS = {viso:.0f} ms")
    out["note"] = "; ".join(notes) if notes else None
    out["viso_delay_over_limit"] = viso > VISO_DELAY_MAX_MS
    return out


class MavlinkLink:
    """Service side of the MAVLink link.

    Heartbeat 1 Hz as component 197; requests telemetry with MAV_CMD_SET_MESSAGE_INTERVAL
    (acks checked); turns ATTITUDE + LOCAL_POSITION_NED (or ODOMETRY) into :class:`Twist`
    inputs for the motion model (eqs. [8]-[9]) on the vehicle clock; sends
    VISION_POSITION_ESTIMATE (+ ODOMETRY, VISION_SPEED_ESTIMATE), STATUSTEXT and the
    origin. With a signing key, unsigned or wrongly signed input is rejected and counted.

    The vehicle: ``target_system`` / ``target_component`` (None = the first autopilot
    heartbeat's, then pinned). A vehicle reboot or clock jump (boot time going back in a
    stream, TIMESYNC far off for several samples) bumps :attr:`clock_epoch` and calls
    ``on_clock_reset(epoch, reason)``: everything stamped on the old clock is void, and
    :meth:`vehicle_time_us` is None until the new clock is synchronised.

    ``send_delay_ms`` D > 0 holds every estimate until the vehicle clock reads its time of
    validity + D, so that it leaves TagNav a constant time after the capture whatever the
    pipeline took (one slower than D leaves at once, counted ``hold_late``). An autopilot
    that stamps on arrival (PX4 before its TIMESYNC converges) then sees only the link's
    jitter, and ArduPilot's least-lag mapping sees the same lag for every estimate.
    """

    def __init__(self, url: str, system_id: int | None = None, component_id: int = COMP_ID_VIO,
                 target_system: int | None = None, signing_key_file: str | None = None,
                 request_rates: dict[str, float] | None = None,
                 on_twist: Callable[[Twist], None] | None = None,
                 on_event: Callable[[str], None] | None = None,
                 on_attitude: Callable[[Attitude], None] | None = None,
                 on_imu: Callable[[ImuSample], None] | None = None,
                 target_component: int | None = None,
                 signing_link_id: int = 0,
                 destinations: list[str] | tuple = (),
                 timesync_max_rtt_ms: float = TIMESYNC_MAX_RTT_MS,
                 max_speed_m_s: float = DEFAULT_MAX_SPEED,
                 max_rate_rad_s: float = DEFAULT_MAX_RATE,
                 origin_confirm_timeout_s: float = 30.0,
                 on_clock_reset: Callable[[int, str], None] | None = None,
                 on_raw: Callable[[bytes], None] | None = None,
                 send_delay_ms: float = 0.0):
        self.device, self._kwargs = parse_url(url)
        self.url = url
        for name, v in (("system_id", system_id), ("target_system", target_system),
                        ("target_component", target_component)):
            if v is not None and not 1 <= int(v) <= 255:
                raise MavlinkError(f"MAVLink {name}: expected 1-255, got {v}")
        if not 1 <= int(component_id) <= 255:
            raise MavlinkError(f"MAVLink component_id: expected 1-255, got {component_id}")
        rates = dict(DEFAULT_RATES if request_rates is None else request_rates)
        for name, hz in rates.items():
            if not hasattr(mavlink2, f"MAVLINK_MSG_ID_{name}"):
                raise MavlinkError(f"MAVLink request_rates: unknown message {name!r}")
            if not (hz > 0 and np.isfinite(hz)):
                raise MavlinkError(f"MAVLink request_rates[{name!r}]: expected a rate > 0 Hz, got {hz}")
        for name, v in (("timesync_max_rtt_ms", timesync_max_rtt_ms), ("max_speed_m_s", max_speed_m_s),
                        ("max_rate_rad_s", max_rate_rad_s), ("origin_confirm_timeout_s", origin_confirm_timeout_s)):
            if not (np.isfinite(v) and v > 0):
                raise MavlinkError(f"MAVLink {name}: expected a number > 0, got {v}")
        if not (np.isfinite(send_delay_ms) and 0.0 <= send_delay_ms <= SEND_DELAY_MAX_MS):
            raise MavlinkError(f"MAVLink send_delay_ms: expected 0 (off) to {SEND_DELAY_MAX_MS:.0f} ms, "
                               f"got {send_delay_ms}")
        self.send_delay_us = int(round(float(send_delay_ms) * 1000.0))
        self.request_rates = rates
        self.system_id = None if system_id is None else int(system_id)
        self.component_id = int(component_id)
        self.target_system = None if target_system is None else int(target_system)
        self.target_component = None if target_component is None else int(target_component)
        self._config_system = self.target_system
        self._config_component = self.target_component
        self._key = load_signing_key(signing_key_file) if signing_key_file else None
        self._link_id = int(signing_link_id)
        self.destinations = [parse_destination(d) for d in destinations]
        self.max_speed = float(max_speed_m_s)
        self.max_rate = float(max_rate_rad_s)
        self.origin_confirm_timeout_s = float(origin_confirm_timeout_s)
        self.on_twist, self.on_event, self.on_attitude, self.on_imu = on_twist, on_event, on_attitude, on_imu
        self.on_clock_reset = on_clock_reset
        self.on_raw = on_raw  # every datagram / serial read as received, before parsing (recordings)

        self._counters = LinkCounters()
        self._lock = threading.Lock()        # guards counters and the small shared state below
        self._queue: queue.Queue = queue.Queue(QUEUE_SIZE)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._conn = None
        self._wake_r = self._wake_w = None
        self._udp = self.device.startswith("udp")
        self._udpout_addr: tuple[str, int] | None = None
        self._sig_reason: str | None = None
        self._timesync = TimesyncFilter(max_rtt_ns=int(timesync_max_rtt_ms * 1e6))
        self._pending_ts: dict[int, None] = {}   # ts1 of outstanding TIMESYNC requests (insertion order)
        self._answered: dict[int, tuple[float, int]] = {}   # ts1 -> (offset sample, rtt) of answered ones
        self._ts_conflict_until = 0.0
        self._ts_fast_until = 0.0
        self.clock_epoch = 0
        self.last_clock_reset: str | None = None
        self._stream_last: dict[str, int] = {}
        self._stream_back: dict[str, int] = {}
        self._last_hb_local: float | None = None
        self._was_connected = False
        self.vehicle_address: tuple[str, int] | None = None
        self.vehicle_pinned_by: str | None = "config" if self.target_system is not None else None
        self.autopilot: str | None = None
        self.rate_status: dict[str, str] = {}
        self._origin: tuple[float, float, float] | None = None
        self._origin_state = "none"
        self._origin_sends = 0
        self._origin_first = self._origin_next = 0.0
        self._attitude: Attitude | None = None
        self._imu_source: tuple[str, float] | None = None   # (message, monotonic time) of the IMU stream used
        self.imu_duplicates = 0                # samples of a lesser IMU stream not used
        self._statustext_id = 0
        self._statustext_last = -1e9
        self._statustext_pending: list[tuple[str, int]] = []
        self._said: set[str] = set()           # warnings logged once
        self._tx_age_us: deque[int] = deque(maxlen=LATENCY_WINDOW)   # estimate age when it left, vehicle clock
        self._tx_age_max_us = 0                                     # the oldest that ever left (status)
        self._queued_age_us: deque[int] = deque(maxlen=LATENCY_WINDOW)   # ... when handed to the link
        self._down_ns: deque[float] = deque(maxlen=DOWN_WINDOW)   # one-way times to the vehicle
        self._jitter_us = 0.0                  # spread of the one-way time to the vehicle (see _update_jitter)
        self._rtt_p50_ms: float | None = None
        self._last_twist: Twist | None = None    # the newest plausible twist: how fast the pose moves
        self._time_sigma_us: deque[float] = deque(maxlen=LATENCY_WINDOW)   # sigma_t folded into sent estimates
        self._sent_on_clock = 0                # timestamped messages sent on the current vehicle clock
        self._last_rx_local: float | None = None   # monotonic time of the vehicle's last frame
        self._rx_gap_s: float | None = None
        self._resumed_at = -1e9                    # when the vehicle was heard again after a silence
        self._clock_unseen = False                 # heard again, but its clock not seen since (a reboot?)
        self._clock_seen: dict[str, int] = {}      # ... samples per timed stream since it spoke again
        self.tx_vehicle_silent = 0                 # estimates withheld from a silent vehicle
        self._held = HoldQueue(self.send_delay_us)   # estimates waiting for capture + send_delay
        self._held_dropped = 0                        # ... dropped by a vehicle clock reset
        self.protocol_warning: str | None = None
        self.last_error: str | None = None

    # ------------------------------------------------------------------ public API
    def start(self) -> None:
        """Open the connection (errors raise here) and spawn the single I/O thread."""
        if self._thread is not None:
            raise RuntimeError("MavlinkLink already started")
        src = self.system_id if self.system_id is not None else (self.target_system or 255)
        try:
            conn = mavutil.mavlink_connection(self.device, source_system=src,
                                              source_component=self.component_id,
                                              dialect="common", autoreconnect=True, **self._kwargs)
        except Exception as e:  # pymavlink raises bare OSError/SerialException: name the url
            raise MavlinkError(f"MAVLink url {self.url!r}: cannot open ({e})") from e
        if not isinstance(conn.mav, mavlink2.MAVLink):
            conn.close()
            raise MavlinkError("pymavlink did not load the MAVLink 2 common dialect")
        conn.mav.robust_parsing = True
        if self._key is not None:
            conn.setup_signing(self._key, sign_outgoing=True, allow_unsigned_callback=lambda m, i: False,
                               link_id=self._link_id)
            conn.mav.check_signature = functools.partial(_check_signature_first, conn.mav,
                                                         note=self._note_signature)
        if self._udp:
            # pymavlink's mavudp (mavutil.py) in udpin mode adds every datagram's source to
            # `clients` forever and write() sends to all of them: any sender would receive the
            # estimates, and thousands of senders delay them. Replace the write path: frames go
            # to the vehicle's address and to the configured destinations only.
            conn.write = self._udp_write
            if not conn.udp_server:
                self._udpout_addr = conn.destination_addr
        self._conn = conn
        # queued output wakes the I/O thread out of its receive wait: an estimate leaves at once,
        # not up to RECV_TIMEOUT_S later (it is checked against max_age_ms as it leaves)
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._check_bandwidth()
        self._thread = threading.Thread(target=self._run, name="mavlink-io", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the I/O thread (joined within ``timeout``) and close the connection."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                log.warning("mavlink I/O thread did not stop within %.1f s", timeout)
                return
        if self._conn is not None:
            try:
                self._conn.close()
            except OSError:
                pass
            self._conn = None
        for s in (self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        self._wake_r = self._wake_w = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def connected(self) -> bool:
        """An autopilot heartbeat was seen in the last 3 s."""
        t = self._last_hb_local
        return t is not None and time.monotonic() - t < HEARTBEAT_TIMEOUT_S

    @property
    def port(self) -> int | None:
        """Local port of a UDP/TCP connection (useful with port 0 in tests)."""
        try:
            return self._conn.port.getsockname()[1]
        except (AttributeError, OSError):
            return None

    @property
    def recipients(self) -> list[tuple[str, int]]:
        """Where a UDP link sends: the vehicle's address (or the udpout destination) + configured ones."""
        if not self._udp:
            return []
        first = self._udpout_addr or self.vehicle_address
        out = [first] if first is not None else []
        return out + [d for d in self.destinations if d not in out]

    def vehicle_time_us(self) -> int | None:
        """Current vehicle clock estimate (us since autopilot boot), None before the first TIMESYNC."""
        return self.to_vehicle_us(time.monotonic_ns())

    def to_vehicle_us(self, local_monotonic_ns: int) -> int | None:
        """Convert a time.monotonic_ns() stamp (e.g. a frame's capture time) to the vehicle clock."""
        off = self._timesync.offset_at(local_monotonic_ns)
        if off is None:
            return None
        return int(round((local_monotonic_ns + off) / 1000.0))

    @property
    def timesync_converged(self) -> bool:
        return self._timesync.converged

    @property
    def timesync_uncertainty_us(self) -> float | None:
        u = self._timesync.uncertainty_ns
        return None if u is None else u / 1e3

    @property
    def origin_state(self) -> str:
        """"none", "sending", "confirmed" (the vehicle reported it back) or "unconfirmed" (gave up)."""
        return self._origin_state

    def counters(self) -> dict:
        with self._lock:
            d = self._counters.as_dict()
        ts = self._timesync
        p50, p95 = ts.rtt_percentiles_ms()
        ages = np.asarray(list(self._tx_age_us), dtype=float) / 1e3   # capture -> on the wire
        # ages in ms to the microsecond, all from the same percentile (a coarser rounding of one
        # would order them wrongly)
        age_p50 = None if not ages.size else round(float(np.percentile(ages, 50)), 3)
        age_p95 = None if not ages.size else round(float(np.percentile(ages, 95)), 3)
        age_min = None if not ages.size else round(float(np.min(ages)), 3)
        queued = np.asarray(list(self._queued_age_us), dtype=float) / 1e3   # capture -> handed to the link
        late = np.asarray(list(self._held.late_us), dtype=float) / 1e3
        release = np.asarray(list(self._held.release_us), dtype=float) / 1e3
        down = np.asarray(list(self._down_ns), dtype=float) / 1e6
        down_min = None if down.size < 10 else max(0.0, float(np.min(down)))
        advice = send_time_advice(self.autopilot, self.send_delay_us / 1e3,
                                  None if age_p50 is None else (age_min, age_p50, age_p95), p50,
                                  None if down_min is None else 2.0 * down_min)
        if advice.get("viso_delay_over_limit") and self.autopilot == "ArduPilot" and ages.size >= 100 \
                and "viso_limit" not in self._said:
            self._said.add("viso_limit")
            self._event(advice["note"], logging.WARNING)
        d.update(connected=self.connected, target_system=self.target_system,
                 autopilot=self.autopilot, rates=dict(self.rate_status),
                 vehicle=dict(system_id=self.target_system, component_id=self.target_component,
                              address=None if self.vehicle_address is None else f"{self.vehicle_address[0]}:"
                                                                                 f"{self.vehicle_address[1]}",
                              pinned_by=self.vehicle_pinned_by),
                 recipients=[f"{h}:{p}" for h, p in self.recipients],
                 timesync_offset_us=None if ts.offset_ns is None else ts.offset_ns / 1e3,
                 timesync_uncertainty_us=self.timesync_uncertainty_us,
                 timesync_converged=ts.converged, timesync_drift_ppm=round(ts.drift_ppm, 3),
                 rtt_ms_p50=p50, rtt_ms_p95=p95,
                 one_way_ms_min=None if down_min is None else round(down_min, 3),
                 tx_age_ms_p50=age_p50, tx_age_ms_p95=age_p95, tx_age_ms_min=age_min,
                 tx_age_ms_max=round(self._tx_age_max_us / 1e3, 3) if ages.size else None,   # since start
                 # capture -> handed to the link, before any hold: what mavlink.send_delay_ms must cover
                 queued_age_ms_p50=None if not queued.size else round(float(np.percentile(queued, 50)), 3),
                 queued_age_ms_p95=None if not queued.size else round(float(np.percentile(queued, 95)), 3),
                 send_delay_ms=self.send_delay_us / 1e3, tx_vehicle_silent=self.tx_vehicle_silent,
                 hold=dict(held=self._held.held, late=self._held.late, dropped_clock_reset=self._held_dropped),
                 hold_late_ms_p95=None if not late.size else round(float(np.percentile(late, 95)), 3),
                 # a held estimate's release after its due time: the I/O thread's wake-up precision
                 hold_release_ms_p95=None if not release.size else round(float(np.percentile(release, 95)), 3),
                 time_advice=advice,
                 # how well the autopilot will place an estimate in time (folded into its covariance)
                 stamps_on_arrival=self.stamps_on_arrival, one_way_jitter_ms=round(self._jitter_us / 1e3, 3),
                 time_sigma_ms_p95=None if not self._time_sigma_us else round(
                     float(np.percentile(np.asarray(self._time_sigma_us), 95)) / 1e3, 3),
                 # typical capture -> arrival at the vehicle (median age on the wire + half the best
                 # round trip); the autopilots' delay parameters are in time_advice
                 capture_to_vehicle_ms=None if age_p50 is None or ts.uncertainty_ns is None
                 else round(age_p50 + ts.uncertainty_ns / 1e6, 3),
                 clock_epoch=self.clock_epoch, last_clock_reset=self.last_clock_reset,
                 origin=self._origin_state, origin_sends=self._origin_sends,
                 requested_bytes_per_s=self.requested_bytes_per_s(),
                 protocol_warning=self.protocol_warning)
        return d

    def requested_bytes_per_s(self) -> float:
        """Telemetry this link asks the vehicle for, in bytes/s (full payloads, unsigned)."""
        extra = 13 if self._key is not None else 0
        return float(sum(hz * (message_bytes(n) + extra) for n, hz in self.request_rates.items()))

    def send_vision(self, est: VisionEstimate, odometry: bool = False, speed: bool = False,
                    max_age_ms: float | None = None) -> None:
        """Queue one estimate: VISION_POSITION_ESTIMATE, optionally ODOMETRY and VISION_SPEED_ESTIMATE.

        Checked again when it leaves: not sent (counted) when the vehicle clock changed epoch
        since it was queued, when its time is later than the vehicle's now + 50 ms, or when it
        is older than ``max_age_ms`` by then.
        """
        if not isinstance(est, VisionEstimate):
            raise TypeError(f"send_vision: expected VisionEstimate, got {type(est).__name__}")
        if not (np.all(np.isfinite(est.position_ned)) and np.all(np.isfinite(est.rpy))):
            raise ValueError(f"send_vision: non-finite pose at time_us={est.time_us}")
        self._put(("vision", est, bool(odometry), bool(speed), max_age_ms, self.clock_epoch))

    def send_statustext(self, text: str, severity: int = mavlink2.MAV_SEVERITY_INFO) -> None:
        """Queue a STATUSTEXT (split into 50-character chunks when longer).

        At most one text a second reaches the autopilot (its GCS shows every one): a text that
        arrives sooner waits, replaced by any newer one that is as severe or more; replaced
        texts are counted, not sent.
        """
        if not 0 <= int(severity) <= 7:
            raise ValueError(f"send_statustext: severity must be a MAV_SEVERITY 0-7, got {severity}")
        self._put(("statustext", str(text), int(severity)))

    def set_origin(self, lat_deg: float, lon_deg: float, alt_m: float) -> None:
        """Send SET_GPS_GLOBAL_ORIGIN + SET_HOME_POSITION every second until the vehicle reports the origin.

        Confirmed by a GPS_GLOBAL_ORIGIN that matches (ArduPilot sends one after it set the
        origin; it is also requested with MAV_CMD_REQUEST_MESSAGE); after
        ``origin_confirm_timeout_s`` without one the link stops and says "unconfirmed".
        """
        if not (-90 <= lat_deg <= 90 and -180 <= lon_deg <= 180 and np.isfinite(alt_m)):
            raise ValueError(f"set_origin: invalid lat/lon/alt {lat_deg}, {lon_deg}, {alt_m}")
        self._origin = (float(lat_deg), float(lon_deg), float(alt_m))
        self._origin_state, self._origin_sends, self._origin_next = "sending", 0, 0.0

    # ------------------------------------------------------------------ internals
    def _put(self, item) -> None:
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self._count("tx_dropped")
            return
        w = self._wake_w
        if w is not None:
            try:
                w.send(b"\0")
            except OSError:   # full (the thread is behind anyway) or closed by stop()
                pass

    def _count(self, name: str, n: int = 1) -> None:
        with self._lock:
            setattr(self._counters, name, getattr(self._counters, name) + n)

    def _event(self, text: str, level: int = logging.INFO) -> None:
        log.log(level, "mavlink: %s", text)
        if self.on_event is not None:
            try:
                self.on_event(text)
            except Exception:  # a faulty callback must not kill the I/O thread
                log.exception("on_event callback failed")

    def _once(self, key: str, text: str) -> None:
        """A warning for an event that may repeat at the packet rate: logged the first time only."""
        if key not in self._said:
            self._said.add(key)
            self._event(text + " (counted from now on, logged once)", logging.WARNING)

    def _call(self, cb, *args) -> None:
        if cb is not None:
            try:
                cb(*args)
            except Exception:
                log.exception("mavlink callback failed")

    def _send(self, fn, *args, **kw) -> None:
        try:
            fn(*args, **kw)
            self._count("tx_messages")
        except Exception as e:  # OSError, struct.error on out-of-range fields: counted, survived
            self.last_error = f"send {getattr(fn, '__name__', fn)}: {e}"
            self._count("tx_errors")

    def _udp_write(self, buf) -> None:
        for addr in self.recipients:
            try:
                self._conn.port.sendto(buf, addr)
            except OSError as e:  # ECONNREFUSED from an ICMP of a previous datagram, buffer full
                self.last_error = f"sendto {addr[0]}:{addr[1]}: {e}"

    def _note_signature(self, reason: str) -> None:
        self._sig_reason = reason

    def _check_bandwidth(self) -> None:
        """On a serial link the baud rate is known: say when the requested telemetry does not fit."""
        baud = self._kwargs.get("baud")
        need = self.requested_bytes_per_s()
        if baud and need > 0.5 * baud / 10.0:
            self._event(f"requested telemetry {need:.0f} B/s is more than half of what {baud} baud carries "
                        f"({baud / 10:.0f} B/s): lower mavlink.*_rate_hz", logging.WARNING)

    def _run(self) -> None:
        conn = self._conn
        next_hb = next_ts = 0.0
        rate_todo = list(self.request_rates.items())
        rate_attempt, rate_deadline = 0, 0.0
        self._pending_rate: str | None = None
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                ready = self.target_system is not None and (not self._udp or self.recipients)
                if ready and self.system_id is None:
                    self.system_id = self.target_system
                    conn.mav.srcSystem = self.system_id
                if ready:
                    if now >= next_hb:
                        next_hb = now + 1.0
                        self._send(conn.mav.heartbeat_send, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                                   mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE)
                    fast = not self._timesync.converged or now < self._ts_fast_until
                    if now >= next_ts or (fast and next_ts - now > TIMESYNC_FAST_PERIOD_S):
                        next_ts = now + (TIMESYNC_FAST_PERIOD_S if fast else TIMESYNC_PERIOD_S)
                        ts1 = time.monotonic_ns()
                        self._pending_ts[ts1] = None
                        while len(self._pending_ts) > TIMESYNC_PENDING:
                            del self._pending_ts[next(iter(self._pending_ts))]
                        self._send(conn.mav.timesync_send, 0, ts1)
                    # One SET_MESSAGE_INTERVAL outstanding at a time: COMMAND_ACK does not say which message.
                    if self.connected and (rate_todo or self._pending_rate) and now >= rate_deadline:
                        if self._pending_rate is not None and rate_attempt >= ACK_ATTEMPTS:
                            self.rate_status[self._pending_rate] = "no ack"
                            self._count("rate_requests_failed")
                            self._event(f"no ack to SET_MESSAGE_INTERVAL for {self._pending_rate}")
                            self._pending_rate = None
                        if self._pending_rate is None and rate_todo:
                            self._pending_rate, self._pending_hz = rate_todo.pop(0)
                            rate_attempt = 0
                        if self._pending_rate is not None:
                            msg_id = getattr(mavlink2, f"MAVLINK_MSG_ID_{self._pending_rate}")
                            self._send(conn.mav.command_long_send, self.target_system, self._target_comp(),
                                       mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, rate_attempt, msg_id,
                                       1e6 / self._pending_hz, 0, 0, 0, 0, 0)
                            rate_attempt += 1
                            rate_deadline = now + ACK_TIMEOUT_S
                    if self._origin_state == "sending" and now >= self._origin_next:
                        self._send_origin(conn, now)
                self._drain_queue(conn, now, ready)
                wait = self._release_held(conn) if len(self._held) else float("inf")
                self._receive(conn, min(RECV_TIMEOUT_S, wait))
                connected = self.connected
                if connected != self._was_connected:
                    self._was_connected = connected
                    self._event(f"autopilot system {self.target_system} ({self.autopilot}) "
                                + ("connected" if connected else "lost: no heartbeat for 3 s"))
        except Exception as e:  # last resort: say why the link died instead of dying silently
            self.last_error = f"I/O thread: {e!r}"
            log.exception("mavlink I/O thread failed")
            self._event(f"MAVLink I/O thread failed: {e!r}")

    def _target_comp(self) -> int:
        return self.target_component if self.target_component is not None else mavlink2.MAV_COMP_ID_AUTOPILOT1

    def _drain_queue(self, conn, now: float, ready: bool) -> None:
        for _ in range(QUEUE_SIZE):
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            kind = item[0]
            if not ready:
                self._count("tx_no_vehicle")
                continue  # nowhere to send yet; the estimate would be stale anyway
            try:
                if kind == "vision" and self.send_delay_us:
                    self._hold(conn, item)
                elif kind == "vision":
                    self._note_queued_age(item[1])
                    self._send_vision_checked(conn, *item[1:])
                elif kind == "statustext":
                    self._queue_statustext(item[1], item[2])
            except (ValueError, TypeError, OverflowError) as e:  # a bad item is dropped, not fatal
                self.last_error = f"send {kind}: {e}"
                self._count("tx_errors")
        if self._statustext_pending and now - self._statustext_last >= STATUSTEXT_MIN_INTERVAL_S:
            text, sev = self._statustext_pending.pop(0)
            self._statustext_last = now
            self._send_statustext(conn, text, sev)

    def _note_queued_age(self, est: VisionEstimate) -> int | None:
        vnow = self.vehicle_time_us()
        if vnow is None:
            return None
        self._queued_age_us.append(vnow - int(est.time_us))
        return vnow

    def _hold(self, conn, item) -> None:
        """Keep an estimate until the vehicle clock reads its time + send_delay (or send it now if later)."""
        vnow = self._note_queued_age(item[1])
        if not self._held.push(int(item[1].time_us), item, vnow):
            late = None if vnow is None else vnow - (int(item[1].time_us) + self.send_delay_us)
            self._send_vision_checked(conn, *item[1:], late_us=late)

    def _release_held(self, conn) -> float:
        """Send the held estimates that are due; returns seconds until the next one (inf: none)."""
        for item, late in self._held.pop_due(self.vehicle_time_us()):
            self._send_vision_checked(conn, *item[1:], late_us=late)   # no clock: judged (and dropped) here
        vnow = self.vehicle_time_us()
        return float("inf") if vnow is None else self._held.wait_us(vnow) / 1e6

    def _queue_statustext(self, text: str, severity: int) -> None:
        """A newer text replaces a waiting one, unless the waiting one is more severe (a "lost"
        must not vanish behind the "initializing" that follows it): then both wait, at most two."""
        p = self._statustext_pending
        while p and p[-1][1] >= severity:   # MAV_SEVERITY: lower is more severe
            p.pop()
            self._count("statustext_suppressed")
        p.append((text, severity))
        if len(p) > 2:
            del p[1:-1]
            self._count("statustext_suppressed")

    def _send_vision_checked(self, conn, est: VisionEstimate, odometry: bool, speed: bool,
                             max_age_ms: float | None, epoch: int, late_us: int | None = None) -> None:
        """Judge an estimate as it leaves; ``late_us``: how far after its hold slot it leaves (None: no hold)."""
        vnow = self.vehicle_time_us()
        if epoch != self.clock_epoch or vnow is None:
            self._count("tx_old_clock")
            return
        unc = self.timesync_uncertainty_us or 0.0
        if est.time_us > vnow + ESTIMATE_FUTURE_US + unc:
            self._count("tx_future")
            self._once("tx_future", f"estimate stamped {(est.time_us - vnow) / 1e3:.0f} ms after the vehicle's "
                                    "now: not sent")
            return
        if max_age_ms is not None and vnow - est.time_us > max_age_ms * 1e3:
            self._count("tx_too_old")
            return
        if self._vehicle_silent():
            # Rebooting, or the link is down: an estimate on the clock it had would reach a vehicle
            # that boots on a new one, and ArduPilot's jitter correction would take its lag (hugely
            # negative) as the least one, placing every later estimate 500 ms back for two blocks of 100.
            self.tx_vehicle_silent += 1
            return
        arrival = self.stamps_on_arrival
        if arrival and late_us is not None and late_us > ARRIVAL_LATE_MAX_US:
            # PX4 would fuse it at its arrival - EKF2_EV_DELAY: this much after its capture time
            self._count("tx_missed_slot")
            self._once("tx_missed_slot", f"estimate {late_us / 1e3:.0f} ms after its slot (capture + "
                                         f"send_delay_ms) not sent: the autopilot stamps on arrival and would "
                                         "fuse it that late (raise mavlink.send_delay_ms above the pipeline's p95)")
            return
        sigma_t_us = self._time_sigma(late_us if arrival else None)
        tw = self._last_twist
        cov = est.covariance
        if sigma_t_us > 0 and tw is not None and abs(vnow - tw.time_us) <= TWIST_MAX_AGE_US:
            cov = time_uncertainty_covariance(cov, est.rpy, tw.v_body, tw.w_body, sigma_t_us * 1e-6)
        self._time_sigma_us.append(sigma_t_us)
        self._tx_age_us.append(vnow - est.time_us)
        self._tx_age_max_us = max(self._tx_age_max_us, vnow - est.time_us)
        self._sent_on_clock += 1 + bool(odometry) + bool(speed and est.velocity_ned is not None)
        self._send_vision(conn, est, odometry, speed, cov)

    @property
    def stamps_on_arrival(self) -> bool:
        """PX4 whose round trips are 10 ms or more: its TIMESYNC never converges (Timesync.hpp
        MAX_RTT_SAMPLE), so sync_stamp() gives the arrival time, not the usec sent."""
        return self.autopilot == "PX4" and self._rtt_p50_ms is not None and self._rtt_p50_ms >= PX4_MAX_RTT_MS

    def _time_sigma(self, late_us: int | None) -> float:
        """Standard deviation (us) of the time the autopilot will fuse an estimate at, about its capture time.

        - The link's one-way jitter, always: PX4 on arrival sees it whole; ArduPilot's least lag
          of 100 samples moves with it from block to block.
        - To PX4 on arrival, a known lateness behind the hold slot (up to ARRIVAL_LATE_MAX_US).
        - To ArduPilot, for its first AP_LAG_BLOCK samples on a clock, twice the jitter more: its
          least lag is then the least of the few seen so far, up to ~2.5 jitters above the one it
          settles on (JitterCorrection.cpp; seen: 27 ms late at 8 ms jitter in the first second).
        - To an autopilot that keeps the usec sent (PX4 converged, a generic one), the
          uncertainty of our own vehicle clock (half the best round trip).
        """
        var = self._jitter_us ** 2
        if late_us is not None:
            var += float(max(0, late_us)) ** 2
        elif self.autopilot == "ArduPilot":
            if self._sent_on_clock < AP_LAG_BLOCK:
                var += (2.0 * self._jitter_us) ** 2
        elif not self.stamps_on_arrival:
            var += (self.timesync_uncertainty_us or 0.0) ** 2
        return math.sqrt(var)

    def _update_jitter(self) -> None:
        """The one-way jitter to the vehicle: half the 16-84 % spread of the one-way times (their
        standard deviation for a normal jitter, robust to the odd queued trip), or while fewer
        than JITTER_MIN_SAMPLES are in, of the round trips over sqrt 2 (up and down jitter alike)."""
        down = np.asarray(self._down_ns, dtype=float)
        rtts = np.asarray(self._timesync._rtts, dtype=float)
        if down.size >= JITTER_MIN_SAMPLES:
            lo, hi = np.percentile(down, [16, 84])
            self._jitter_us = float(hi - lo) / 2e3
        elif rtts.size >= 3:
            lo, hi = np.percentile(rtts, [16, 84])
            self._jitter_us = float(hi - lo) / 2e3 / math.sqrt(2.0)
        elif rtts.size:
            self._jitter_us = float(rtts[-1]) / 2e3   # one trip: at most its half either way
        self._rtt_p50_ms = self._timesync.rtt_percentiles_ms()[0]

    def _vehicle_silent(self, now: float | None = None) -> bool:
        """Nothing from the vehicle for VEHICLE_SILENT_S and for 10 of its usual gaps between frames,
        or heard again less than VEHICLE_RESUME_S ago, or heard again without its clock seen since
        (a rebooted vehicle's first frames may be heartbeats: time alone would let an estimate on
        the old clock out before its timed streams show the reboot, on a loaded machine or a slow link)."""
        now = time.monotonic() if now is None else now
        return self._silence_s(now) > 0 or now - self._resumed_at < VEHICLE_RESUME_S or self._clock_unseen

    def _silence_s(self, now: float) -> float:
        """How far the time since the vehicle's last frame is beyond what counts as silent (<= 0: not silent)."""
        if self._last_rx_local is None or self._rx_gap_s is None:
            return 0.0
        return now - self._last_rx_local - max(VEHICLE_SILENT_S, 10.0 * self._rx_gap_s)

    def _send_vision(self, conn, est: VisionEstimate, odometry: bool, speed: bool, covariance) -> None:
        """VISION_POSITION_ESTIMATE (102), ODOMETRY (331), VISION_SPEED_ESTIMATE (103) of ``est``
        with the pose covariance ``covariance`` (6, 6): the estimate's, its time sigma folded in."""
        x, y, z = (float(v) for v in est.position_ned)
        roll, pitch, yaw = (float(v) for v in est.rpy)
        cov = cov_to_upper(covariance)
        usec = int(est.time_us)
        self._send(conn.mav.vision_position_estimate_send, usec, x, y, z, roll, pitch, yaw, cov,
                   int(est.reset_counter))
        if odometry:
            R_ned_body = lie.euler_zyx_to_rotation(roll, pitch, yaw)
            q = lie.rotation_to_quaternion(R_ned_body, validate=False).tolist()
            nan = float("nan")
            if est.velocity_ned is not None:
                v_body = R_ned_body.T @ est.velocity_ned  # ODOMETRY velocity is in the child frame
                vcov = [nan] + [0.0] * 20
                if est.velocity_covariance is not None:
                    V = np.zeros((6, 6))
                    V[:3, :3] = R_ned_body.T @ est.velocity_covariance @ R_ned_body
                    V[3:, 3:] = np.diag([nan] * 3)
                    vcov = cov_to_upper(V)
            else:
                v_body, vcov = np.full(3, nan), [nan] + [0.0] * 20
            self._send(conn.mav.odometry_send, usec, mavlink2.MAV_FRAME_LOCAL_FRD, mavlink2.MAV_FRAME_BODY_FRD,
                       x, y, z, q, float(v_body[0]), float(v_body[1]), float(v_body[2]), nan, nan, nan,
                       cov, vcov, int(est.reset_counter), mavlink2.MAV_ESTIMATOR_TYPE_VIO, int(est.quality))
        if speed and est.velocity_ned is not None:
            vcov9 = ([float(v) for v in est.velocity_covariance.ravel()] if est.velocity_covariance is not None
                     else [float("nan")] + [0.0] * 8)
            vx, vy, vz = (float(v) for v in est.velocity_ned)
            self._send(conn.mav.vision_speed_estimate_send, usec, vx, vy, vz, vcov9, int(est.reset_counter))

    def _send_statustext(self, conn, text: str, severity: int) -> None:
        raw = text.encode("utf-8", "replace")
        self._count("statustext_sent")
        if len(raw) <= STATUSTEXT_LEN:
            self._send(conn.mav.statustext_send, severity, raw, 0, 0)
            return
        self._statustext_id = self._statustext_id % 65535 + 1
        chunks = [raw[i:i + STATUSTEXT_LEN] for i in range(0, len(raw), STATUSTEXT_LEN)]
        for seq, chunk in enumerate(chunks[:256]):
            self._send(conn.mav.statustext_send, severity, chunk, self._statustext_id, seq)

    def _origin_ints(self) -> tuple[int, int, int]:
        lat, lon, alt = self._origin
        return int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000))

    def _send_origin(self, conn, now: float) -> None:
        if self._origin_sends == 0:
            self._origin_first = now
        elif now - self._origin_first > self.origin_confirm_timeout_s:
            self._origin_state = "unconfirmed"
            self._event(f"origin not confirmed by the vehicle (no matching GPS_GLOBAL_ORIGIN) after "
                        f"{self._origin_sends} sends in {self.origin_confirm_timeout_s:.0f} s", logging.WARNING)
            return
        lat_e7, lon_e7, alt_mm = self._origin_ints()
        t_us = self.vehicle_time_us() or 0
        self._send(conn.mav.set_gps_global_origin_send, self.target_system, lat_e7, lon_e7, alt_mm, t_us)
        self._send(conn.mav.set_home_position_send, self.target_system, lat_e7, lon_e7, alt_mm,
                   0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, t_us)
        self._send(conn.mav.command_long_send, self.target_system, self._target_comp(),
                   mavlink2.MAV_CMD_REQUEST_MESSAGE, 0, mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, 0, 0, 0, 0, 0, 0)
        self._origin_sends += 1
        self._origin_next = now + ORIGIN_RESEND_S
        if self._origin_sends == 1:
            lat, lon, alt = self._origin
            self._event(f"origin sent: lat {lat:.7f} lon {lon:.7f} alt {alt:.2f} m (resent every "
                        f"{ORIGIN_RESEND_S:.0f} s until the vehicle reports it)")

    # ------------------------------------------------------------------ receive side
    def _receive(self, conn, timeout: float = RECV_TIMEOUT_S) -> None:
        """Wait at most ``timeout`` (RECV_TIMEOUT_S) for bytes, then parse every frame they hold.

        UDP: up to RECV_BURST datagrams per call, so that a flood of junk does not make the
        vehicle's own frames wait one loop turn each behind it.
        """
        if not self._udp:
            try:
                if not conn.select(timeout):
                    return
                data = conn.recv(65535)
            except OSError as e:
                self.last_error = f"recv: {e}"
                time.sleep(RECV_TIMEOUT_S)
                return
            if data:
                self._datagram(conn, data, None)
            return
        try:
            # straight from the socket: mavudp.recv would add the sender to its recipients
            r, _, _ = select.select([conn.port, self._wake_r], [], [], timeout)
        except (OSError, ValueError) as e:
            self.last_error = f"recv: {e}"
            time.sleep(RECV_TIMEOUT_S)
            return
        if self._wake_r in r:
            try:
                self._wake_r.recv(4096)
            except OSError:
                pass
            if conn.port not in r:
                return   # output waiting: back to the loop, which sends it
        for _ in range(RECV_BURST):
            try:
                data, addr = conn.port.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:   # ECONNREFUSED: an ICMP for an earlier datagram of ours
                self.last_error = f"recv: {e}"
                return
            if data:
                self._datagram(conn, data, addr)

    def _datagram(self, conn, data: bytes, addr) -> None:
        if self.on_raw is not None:
            self._call(self.on_raw, data)
        with self._lock:
            self._counters.rx_bytes += len(data)
            self._counters.rx_datagrams += 1
        mav = conn.mav
        self._sig_reason = None
        try:
            msgs = mav.parse_buffer(data) or []
        except Exception as e:  # robust_parsing should catch all; never let a frame kill the link
            msgs = []
            self._count("rx_malformed")
            self.last_error = f"parse: {e!r}"
        if self._udp and mav.buf_len() > 0:
            # A datagram carries whole frames: leftover bytes are a truncated frame, and must
            # not swallow the start of the next datagram.
            self._count("rx_malformed")
            mav.buf, mav.buf_index = bytearray(), 0
            mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        for m in msgs:
            self._classify(m, addr)

    def _classify(self, m, addr) -> None:
        t = m.get_type()
        if t == "BAD_DATA":
            reason = getattr(m, "reason", "")
            if reason.startswith("invalid MAVLink CRC"):
                self._count("rx_bad_crc")
            elif reason == "Invalid signature":
                signed = len(m.data) > 2 and m.data[0] == 0xFD and (m.data[2] & 0x01)
                if not signed:
                    self._count("rx_unsigned_rejected")
                elif self._sig_reason == "replayed":
                    self._count("rx_replayed")
                else:
                    self._count("rx_bad_signature")
            else:
                self._count("rx_malformed")
            return
        if t.startswith("UNKNOWN_"):
            self._count("rx_unknown")
            return
        if m.get_msgbuf()[0] != 0xFD:
            self._count("rx_mavlink1")
            c = self._counters
            if (self.protocol_warning is None and c.rx_messages == 0
                    and c.rx_mavlink1 >= MAVLINK1_NOTICE_FRAMES):
                self.protocol_warning = MAVLINK1_ADVICE
                self._event(f"{c.rx_mavlink1} MAVLink 1 frames and no MAVLink 2 frame: {MAVLINK1_ADVICE}",
                            logging.WARNING)
            return
        self._count("rx_messages")
        if self.protocol_warning == MAVLINK1_ADVICE:
            self.protocol_warning = None
        src, comp = m.get_srcSystem(), m.get_srcComponent()
        if t == "HEARTBEAT":
            self._maybe_pin(m, src, comp, addr)
        if src != self.target_system or (src == self.system_id and comp == self.component_id):
            self._count("rx_other_system")
            return
        if self.target_component is not None and comp != self.target_component:
            self._count("rx_other_component")
            return
        if addr is not None and self.vehicle_address is not None and addr != self.vehicle_address:
            self._count("rx_other_address")
            self._once("addr", f"frames claiming to be system {src} component {comp} from "
                               f"{addr[0]}:{addr[1]}, not the vehicle's {self.vehicle_address[0]}:"
                               f"{self.vehicle_address[1]}: ignored")
            return
        if self._udp and self.vehicle_address is None:
            self._count("rx_other_address")   # the vehicle's own heartbeat has not told us where it is
            return
        self._count("rx_handled")
        now = time.monotonic()
        if self._last_rx_local is not None:   # the vehicle's usual gap between frames (EWMA)
            if self._silence_s(now) > 0:
                self._resumed_at = now        # back after a silence: maybe on a new clock
                self._clock_unseen, self._clock_seen = True, {}
                self._ts_fast_until = now + 2.0   # ask for its clock at once
            gap = min(now - self._last_rx_local, 1.0)
            self._rx_gap_s = gap if self._rx_gap_s is None else 0.95 * self._rx_gap_s + 0.05 * gap
        self._last_rx_local = now
        handler = getattr(self, f"_on_{t}", None)
        if handler is not None:
            try:
                handler(m)
            except (ValueError, TypeError, AttributeError, OverflowError) as e:
                self.last_error = f"{t} from {src}/{comp}: {e}"
                self._count("rx_malformed")

    def _maybe_pin(self, m, src: int, comp: int, addr) -> None:
        """The vehicle: the first autopilot heartbeat matching the configured ids, then pinned.

        Its address (UDP) is re-learnt only after the vehicle fell silent for 3 s (a reconnect
        from a new port), never while it is connected.
        """
        if m.autopilot == mavlink2.MAV_AUTOPILOT_INVALID or m.type in _NOT_AUTOPILOT_TYPES:
            return
        if self._config_system is not None and src != self._config_system:
            return
        if self._config_component is not None and comp != self._config_component:
            return
        if self.target_system is None or self.target_component is None \
                or (self._udp and self.vehicle_address is None):
            if self.target_system is None:
                self.vehicle_pinned_by = "heartbeat"
            self.target_system, self.target_component = src, comp
            self.vehicle_address = addr
            where = "" if addr is None else f" at {addr[0]}:{addr[1]}"
            self._event(f"vehicle: system {src} component {comp}{where} (from its heartbeat; pinned)")
            return
        if (src, comp) == (self.target_system, self.target_component) and addr is not None \
                and addr != self.vehicle_address and not self.connected:
            old = self.vehicle_address
            self.vehicle_address = addr
            self._event(f"vehicle address {old[0]}:{old[1]} -> {addr[0]}:{addr[1]} (after 3 s of silence)")

    def _on_HEARTBEAT(self, m) -> None:
        if m.autopilot == mavlink2.MAV_AUTOPILOT_INVALID or m.type in _NOT_AUTOPILOT_TYPES:
            return
        self._last_hb_local = time.monotonic()
        # MAVSDK-based vehicles also send a generic heartbeat: keep the specific flavour once known.
        name = _AUTOPILOT_NAMES.get(m.autopilot, f"autopilot {m.autopilot}")
        if self.autopilot in (None, "generic"):
            self.autopilot = name

    # ------------------------------------------------------------------ time
    def _on_TIMESYNC(self, m) -> None:
        now = time.monotonic_ns()
        if m.tc1 == 0:
            # A request from the vehicle (PX4 sends them at 10 Hz, Timesync.cpp): answer on the
            # vehicle's clock, the clock every estimate is stamped on, so that PX4's own offset
            # stays ~0 and its sync_stamp(usec) keeps our time of validity. Before we know that
            # clock there is no consistent answer, so none.
            v_ns = self.to_vehicle_ns(now)
            if v_ns is not None:
                self._send(self._conn.mav.timesync_send, int(v_ns), m.ts1)
            return
        ts1, tc1 = int(m.ts1), int(m.tc1)
        theta, rtt = tc1 - (ts1 + now) / 2.0, now - ts1
        if ts1 in self._pending_ts:
            del self._pending_ts[ts1]
            self._answered[ts1] = (theta, rtt)
            while len(self._answered) > TIMESYNC_PENDING:
                del self._answered[next(iter(self._answered))]
        elif ts1 in self._answered:
            # A second answer to one request: behind a MAVLink router two systems with the
            # vehicle's ids may both answer. Two clocks: say so, and let no answer reset the
            # clock for a while (the filter keeps the clock it has; the streams still see a reboot).
            self._count("timesync_duplicates")
            theta0, rtt0 = self._answered[ts1]
            if abs(theta - theta0) > (rtt + rtt0) / 2.0 + TIMESYNC_JUMP_MARGIN_NS:
                self._count("timesync_conflicts")
                self._ts_conflict_until = time.monotonic() + 10.0
                self._once("ts_conflict", f"two systems answer TIMESYNC as the vehicle, clocks "
                                          f"{(theta - theta0) / 1e9:+.3f} s apart (a second autopilot or a "
                                          "spoofer on the vehicle's address); no TIMESYNC clock reset for 10 s")
        else:   # an answer to nothing we asked
            self._count("timesync_unsolicited")
            return
        allow_reset = time.monotonic() >= self._ts_conflict_until
        r = self._timesync.update(tc1, ts1, now, allow_reset=allow_reset)
        if r == "rejected":
            self._count("timesync_rejected")
            return
        self._count("timesync_samples")
        if r == "suspect":
            self._count("timesync_suspect")
            self._ts_fast_until = time.monotonic() + 2.0   # decide quickly whether the clock jumped
        elif r == "reset":
            self._clock_reset("vehicle clock jumped: TIMESYNC off by more than its round trip "
                              f"in {TIMESYNC_JUMP_SAMPLES} samples; timesync offset reset", keep_timesync=True)
        else:
            # our request's trip to the vehicle: tc1 is its arrival on the vehicle clock, so
            # down = rtt / 2 + (theta - offset); the least of these is what ArduPilot's least-lag
            # mapping sees on top of an estimate's age (a half round trip overstates it)
            off = self._timesync.offset_at((ts1 + now) // 2)
            if off is not None:
                self._down_ns.append(rtt / 2.0 + (theta - off))
            if ts1 >= self._resumed_at * 1e9:   # asked after the vehicle spoke again (ts1: monotonic_ns)
                self._clock_unseen = False
        self._update_jitter()

    def to_vehicle_ns(self, local_monotonic_ns: int) -> float | None:
        off = self._timesync.offset_at(local_monotonic_ns)
        return None if off is None else local_monotonic_ns + off

    def _clock_reset(self, reason: str, keep_timesync: bool = False) -> None:
        """The vehicle clock changed under us: void everything stamped on the old one."""
        self.clock_epoch += 1
        self.last_clock_reset = reason
        self._count("timesync_resets")
        if not keep_timesync:
            self._timesync.reset()
        self._pending_ts.clear()          # answers in flight are on the old clock
        n = self._held.clear()            # estimates held for the old clock: never sent
        if n:
            self._held_dropped += n
            self._count("tx_old_clock", n)
        self._answered.clear()
        self._ts_fast_until = time.monotonic() + 2.0
        self._stream_last.clear()
        self._stream_back.clear()
        self._attitude = None
        self._last_twist = None
        self._sent_on_clock = 0
        self._clock_unseen = False        # a new clock: nothing stamped on the old one is sent
        self._event(f"{reason} (clock epoch {self.clock_epoch})", logging.WARNING)
        self._call(self.on_clock_reset, self.clock_epoch, reason)

    def _stream_time(self, stream: str, t_us: int) -> bool:
        """Track a stream's boot time; False when the sample is not on the current clock.

        Boot time going back by more than STREAM_BACK_US in STREAM_BACK_SAMPLES consecutive
        samples of one stream is a reboot (a single old frame is a replay or reordering and is dropped).
        A sample later than the vehicle's now is refused before it can become the stream's newest.
        """
        vnow = self.vehicle_time_us()
        if vnow is not None and t_us > vnow + TWIST_FUTURE_US + (self.timesync_uncertainty_us or 0.0):
            self._ts_fast_until = time.monotonic() + 2.0   # the clock may have jumped forward: check it
            self._reject_twist("future", f"{stream} stamped {(t_us - vnow) / 1e6:.3f} s after the vehicle's now")
            return False
        last = self._stream_last.get(stream)
        if last is not None and t_us < last - STREAM_BACK_US:
            n = self._stream_back.get(stream, 0) + 1
            self._stream_back[stream] = n
            self._count("rx_time_back")
            if n >= STREAM_BACK_SAMPLES:
                self._clock_reset(f"vehicle reboot: {stream} boot time went back {(last - t_us) / 1e6:.1f} s")
                self._stream_last[stream] = t_us
            return False
        self._stream_back.pop(stream, None)
        if last is None or t_us > last:
            self._stream_last[stream] = t_us
        if self._clock_unseen:   # back after a silence: enough samples of one stream on this clock
            n = self._clock_seen[stream] = self._clock_seen.get(stream, 0) + 1
            self._clock_unseen = n < STREAM_BACK_SAMPLES
        return True

    # ------------------------------------------------------------------ telemetry
    def _on_COMMAND_ACK(self, m) -> None:
        if m.command != mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL or self._pending_rate is None:
            return
        name = self._pending_rate
        if m.result == mavlink2.MAV_RESULT_ACCEPTED:
            self.rate_status[name] = "accepted"
            self._count("rate_requests_acked")
        else:
            res = mavlink2.enums["MAV_RESULT"].get(m.result)
            self.rate_status[name] = res.name if res else f"result {m.result}"
            self._count("rate_requests_failed")
            self._event(f"SET_MESSAGE_INTERVAL for {name} refused: {self.rate_status[name]}")
        self._pending_rate = None

    def _on_GPS_GLOBAL_ORIGIN(self, m) -> None:
        if self._origin is None or self._origin_state == "confirmed":
            return
        lat_e7, lon_e7, alt_mm = self._origin_ints()
        if abs(m.latitude - lat_e7) <= 1 and abs(m.longitude - lon_e7) <= 1 and abs(m.altitude - alt_mm) <= 10:
            self._origin_state = "confirmed"
            self._event(f"origin confirmed by the vehicle (GPS_GLOBAL_ORIGIN) after {self._origin_sends} send(s)")
        else:
            self._once("origin_mismatch", f"vehicle reports origin {m.latitude / 1e7:.7f}, {m.longitude / 1e7:.7f}, "
                                          f"{m.altitude / 1e3:.2f} m, not the configured one")

    def _on_ATTITUDE(self, m) -> None:
        a = Attitude(time_us=int(m.time_boot_ms) * 1000, roll=float(m.roll), pitch=float(m.pitch),
                     yaw=float(m.yaw), rates=(float(m.rollspeed), float(m.pitchspeed), float(m.yawspeed)))
        if not all(math.isfinite(v) for v in (a.roll, a.pitch, a.yaw, *a.rates)):
            raise ValueError("ATTITUDE: non-finite angle or rate")
        if not self._stream_time("ATTITUDE", a.time_us):
            return
        rate = max(abs(v) for v in a.rates)
        if rate > self.max_rate:
            self._reject_twist("rate", f"ATTITUDE body rate {rate:.1f} rad/s above {self.max_rate:.1f}")
            return
        self._attitude = a
        self._call(self.on_attitude, a)

    def _on_HIGHRES_IMU(self, m) -> None:
        self._emit_imu("HIGHRES_IMU", int(m.time_usec), (m.xacc, m.yacc, m.zacc), (m.xgyro, m.ygyro, m.zgyro))

    def _on_SCALED_IMU(self, m) -> None:
        """mg and mrad/s (common.xml), time since boot in ms."""
        self._emit_imu("SCALED_IMU", int(m.time_boot_ms) * 1000, np.array([m.xacc, m.yacc, m.zacc]) * MG,
                       np.array([m.xgyro, m.ygyro, m.zgyro]) * 1e-3)

    def _on_RAW_IMU(self, m) -> None:
        """RAW_IMU scaled as ArduPilot fills it (GCS_Common.cpp ``send_raw_imu``: accel * 1000 / g,
        gyro * 1000): mg and mrad/s like SCALED_IMU; time_usec since boot."""
        self._emit_imu("RAW_IMU", int(m.time_usec), np.array([m.xacc, m.yacc, m.zacc]) * MG,
                       np.array([m.xgyro, m.ygyro, m.zgyro]) * 1e-3)

    def _emit_imu(self, kind: str, t_us: int, accel, gyro) -> None:
        """One IMU sample to ``on_imu``, from the best stream the vehicle sends: HIGHRES_IMU, else
        SCALED_IMU, else RAW_IMU (a lesser one is used only while the better one is silent for
        IMU_SOURCE_TIMEOUT_S, so a vehicle streaming several does not send each sample twice)."""
        now = time.monotonic()
        best = self._imu_source
        rank = IMU_SOURCES.index(kind)
        if best is not None and best[0] != kind and IMU_SOURCES.index(best[0]) < rank \
                and now - best[1] < IMU_SOURCE_TIMEOUT_S:
            self.imu_duplicates += 1
            return
        if not self._stream_time(kind, t_us):
            return
        self._imu_source = (kind, now)
        self._call(self.on_imu, ImuSample(time_us=t_us, accel=accel, gyro=gyro))

    def _on_LOCAL_POSITION_NED(self, m) -> None:
        """v_body = R_ned_body^T v_ned, R_ned_body = euler_zyx_to_rotation(ATTITUDE); w_body = (p, q, r)."""
        t_us = int(m.time_boot_ms) * 1000
        if not self._stream_time("LOCAL_POSITION_NED", t_us):
            return
        a = self._attitude
        if a is None:
            return
        vx, vy, vz = float(m.vx), float(m.vy), float(m.vz)
        if not (math.isfinite(vx) and math.isfinite(vy) and math.isfinite(vz)):
            raise ValueError("LOCAL_POSITION_NED: non-finite velocity")
        v_ned = np.array([vx, vy, vz])
        R_ned_body = lie.euler_zyx_to_rotation(a.roll, a.pitch, a.yaw)
        self._emit_twist(Twist(time_us=t_us, v_body=R_ned_body.T @ v_ned,
                               w_body=a.rates, source="LOCAL_POSITION_NED+ATTITUDE"))

    def _on_ODOMETRY(self, m) -> None:
        if m.child_frame_id != mavlink2.MAV_FRAME_BODY_FRD:
            return  # velocity not in the body frame: LOCAL_POSITION_NED + ATTITUDE do the job
        v, w = np.array([m.vx, m.vy, m.vz], float), np.array([m.rollspeed, m.pitchspeed, m.yawspeed], float)
        if not (np.isfinite(v).all() and np.isfinite(w).all()):
            return
        if not self._stream_time("ODOMETRY", int(m.time_usec)):
            return
        self._emit_twist(Twist(time_us=int(m.time_usec), v_body=v, w_body=w, source="ODOMETRY"))

    def _reject_twist(self, why: str, text: str) -> None:
        self._count("twists_rejected")
        self._count(f"twists_rejected_{why}")
        self._once(f"twist_{why}", f"implausible telemetry not used: {text}")

    def _emit_twist(self, tw: Twist) -> None:
        """Plausibility gates before the motion model: speed, rates, time against the vehicle's now."""
        speed = math.hypot(*(float(v) for v in tw.v_body))
        if speed > self.max_speed:
            self._reject_twist("speed", f"{tw.source} speed {speed:.1f} m/s above {self.max_speed:.1f} m/s")
            return
        if max(abs(float(v)) for v in tw.w_body) > self.max_rate:
            self._reject_twist("rate", f"{tw.source} body rate above {self.max_rate:.1f} rad/s")
            return
        vnow = self.vehicle_time_us()
        if vnow is None:
            self._count("twists_no_clock")   # nothing to judge its time against, nothing to use it for
            return
        unc = self.timesync_uncertainty_us or 0.0
        if tw.time_us > vnow + TWIST_FUTURE_US + unc:
            self._ts_fast_until = time.monotonic() + 2.0   # the clock may have jumped forward: check it
            self._reject_twist("future", f"{tw.source} stamped {(tw.time_us - vnow) / 1e6:.3f} s after the "
                                         "vehicle's now")
            return
        if tw.time_us < vnow - TWIST_MAX_AGE_US - unc:
            self._reject_twist("age", f"{tw.source} {(vnow - tw.time_us) / 1e6:.3f} s old")
            return
        self._count("twists")
        self._last_twist = tw
        self._call(self.on_twist, tw)

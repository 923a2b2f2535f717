"""Vision out: VISION_POSITION_ESTIMATE (+ ODOMETRY, VISION_SPEED_ESTIMATE), each judged as it
leaves (clock epoch, future, age, a silent vehicle, a missed hold slot), held to a constant delay
after its capture when asked (:class:`HoldQueue`), its covariance widened by how well the autopilot
will place it in time (:func:`time_uncertainty_covariance`), and the autopilot's delay parameter
for what was measured (:func:`send_time_advice`). Wire formats: docs/conventions.md "MAVLink output"."""
from __future__ import annotations

import heapq
import logging
import math
from collections import deque
from collections.abc import Callable

import numpy as np

from estimator import lie
from estimator.outputs import euler_rate_matrix
from link.autopilots import (AP_EXTNAV_INTERVAL_MIN_MS,
                             AP_JITTER_CONVERGENCE_LOOPS, AP_VISO_DELAY_MS_MAX, AP_VISO_POS_M_NSE_ADVICE_MIN, AP_VISO_POS_M_NSE_MAX, AP_VISO_POS_M_NSE_MIN, AP_VISO_YAW_M_NSE_MAX,
                             AP_VISO_YAW_M_NSE_MIN, PX4_EV_MIN_OBS_INTERVAL_US, PX4_TIMESYNC_MAX_RTT_US,
                             ardupilot_fused, ardupilot_noise)
from link.mavlink.clock import ClockSync
from link.mavlink.telemetry import TWIST_MAX_AGE_US, Telemetry
from link.mavlink.wire import Counters, Events, call, mavlink2, message_bytes
from link.types import VisionEstimate, cov_to_upper

ESTIMATE_FUTURE_US = 50_000    # an estimate stamped later than now + this is never sent
SEND_DELAY_MAX_MS = 1000.0     # longest configurable hold (mavlink.send_delay_ms)
HOLD_EARLY_US = 300            # a held estimate leaves when its time is this close (timer granularity)
ARRIVAL_LATE_MAX_US = 10_000   # to an autopilot that stamps on arrival, a held estimate later than its slot
                               # by more than this is not sent (it would be fused that much late)
AP_LAG_BLOCK = AP_JITTER_CONVERGENCE_LOOPS   # ArduPilot: samples before its least lag settles
LATENCY_WINDOW = 300           # estimates the latency percentiles in the status are taken over
PX4_MAX_RTT_MS = PX4_TIMESYNC_MAX_RTT_US / 1e3   # PX4 uses only TIMESYNC round trips below this
VISO_DELAY_MAX_MS = float(AP_VISO_DELAY_MS_MAX)   # ArduPilot: the most VISO_DELAY_MS can be
# The least time between two estimates each autopilot's EKF keeps (by their usec): closer ones are
# not sent (tx_decimated), they would be dropped on arrival (link/autopilots.py)
MIN_INTERVAL_US = {"ArduPilot": AP_EXTNAV_INTERVAL_MIN_MS * 1000, "PX4": PX4_EV_MIN_OBS_INTERVAL_US}
# A VISION_POSITION_ESTIMATE frame is this much longer than the TIMESYNC request the one-way time
# to the vehicle is measured with: on a link of limited byte rate it arrives that much later
VPE_EXTRA_BYTES = message_bytes("VISION_POSITION_ESTIMATE") - message_bytes("TIMESYNC")
DEGRADED_RATIO = 2.0           # the position sigma this many times its median of the window is a degradation
RECENT = 10                    # estimates the "now" of the position sigma is the median of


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
                     rtt_ms_p50: float | None, rtt_ms_best: float | None, frame_extra_ms: float = 0.0) -> dict:
    """The autopilot's vision delay parameter for what this link measured (docs/setup-px4.md,
    docs/setup-ardupilot.md).

    ``sent_age_ms``: (min, p50, p95) of capture -> on the wire, vehicle clock; the round
    trips: TIMESYNC's median, and ``rtt_ms_best`` twice the least one-way time to the vehicle
    (or the best round trip). One-way times are half of these. ``frame_extra_ms``: how much
    longer a VISION_POSITION_ESTIMATE takes to the vehicle than the TIMESYNC request the one-way
    time was measured with, on a link of limited byte rate (:data:`VPE_EXTRA_BYTES` at its rate).

    - PX4 converges its TIMESYNC only on round trips under 10 ms; then ``sync_stamp`` gives the
      time TagNav sent (the capture time) and ``EKF2_EV_DELAY`` is 0. Otherwise every estimate
      is stamped on arrival: ``EKF2_EV_DELAY`` = the typical capture-to-arrival time, median
      age on the wire + half the median round trip (with a hold, the age is the hold).
    - ArduPilot maps each estimate by the least (arrival - usec) of the last 100: ``VISO_DELAY_MS``
      = the least age on the wire + the least one-way time (signed: measured on the clock the
      estimates are stamped with) + ``frame_extra_ms``, at least 0; above 250 ms it cannot be set.
    """
    out: dict = dict(send_delay_ms=send_delay_ms, frame_extra_ms=round(frame_extra_ms, 1))
    if sent_age_ms is None or rtt_ms_p50 is None:
        out["note"] = "no estimate sent yet (or no TIMESYNC answer): nothing measured"
        return out
    age_min, age_p50, _ = sent_age_ms
    best = rtt_ms_best if rtt_ms_best is not None else rtt_ms_p50
    px4_converges = rtt_ms_p50 < PX4_MAX_RTT_MS
    ev = 0.0 if px4_converges else age_p50 + rtt_ms_p50 / 2.0 + frame_extra_ms
    viso = max(0.0, age_min + best / 2.0 + frame_extra_ms)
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



class VisionOutput:
    """Estimates to the vehicle. An item is ``(estimate, odometry, speed, max_age_ms, epoch)``, the
    epoch the vehicle clock had when it was queued.

    ``send_delay_us`` D > 0 holds every estimate until the vehicle clock reads its time of
    validity + D, so that it leaves TagNav a constant time after the capture whatever the
    pipeline took (one slower than D leaves at once, counted ``hold_late``). An autopilot
    that stamps on arrival (PX4 before its TIMESYNC converges) then sees only the link's
    jitter, and ArduPilot's least-lag mapping sees the same lag for every estimate.

    What each autopilot keeps (link/autopilots.py): an estimate less than ``MIN_INTERVAL_US``
    after the last one sent (by usec: EKF3's 20 ms, 50 Hz; EKF2's 10 ms) is not sent, counted
    ``tx_decimated``. ``on_sent(estimate)`` is called (I/O thread) for each estimate that left.
    ``viso_noise``: the (VISO_POS_M_NSE, VISO_YAW_M_NSE) ArduPilot is set to, and ``err_norm`` the
    norm its version makes of the covariance: the status says what EKF3 fuses, advises both
    parameters and says when the floor hides a degradation. ``link_bytes_per_s``: the link's
    byte rate (0: not limited), for the time advice.
    """

    COUNTERS = ("tx_old_clock", "tx_future", "tx_too_old", "tx_missed_slot", "tx_vehicle_silent", "tx_decimated")

    def __init__(self, events: Events, send: Callable, clock: ClockSync, telemetry: Telemetry,
                 autopilot: Callable[[], str | None], send_delay_us: int = 0,
                 on_sent: Callable[[VisionEstimate], None] | None = None,
                 viso_noise: tuple[float, float] = (AP_VISO_POS_M_NSE_MIN, AP_VISO_YAW_M_NSE_MIN),
                 err_norm: str = "cbrt", link_bytes_per_s: float = 0.0):
        self.events, self._send, self.clock, self.telemetry = events, send, clock, telemetry
        self._autopilot = autopilot
        self.counters = Counters(*self.COUNTERS)
        self.on_sent = on_sent
        self.viso_noise = (float(viso_noise[0]), float(viso_noise[1]))
        self.err_norm = err_norm
        ardupilot_noise(np.eye(6), *self.viso_noise, norm=err_norm)   # an unknown norm raises here
        self.frame_extra_ms = VPE_EXTRA_BYTES / link_bytes_per_s * 1e3 if link_bytes_per_s > 0 else 0.0
        self._last_sent_us: int | None = None   # usec of the last estimate sent on this clock
        self._pos_err: deque[float] = deque(maxlen=LATENCY_WINDOW)   # ArduPilot's posErr of each sent one
        self._ang_err: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._pos_sigma: deque[float] = deque(maxlen=LATENCY_WINDOW)   # sqrt(mean of x y z variances)
        self.floor_hides = False               # now: a degradation EKF3 does not see (status)
        self.floor_hidden = 0                  # estimates sent while it was so
        self.send_delay_us = int(send_delay_us)
        self.held = HoldQueue(self.send_delay_us)   # estimates waiting for capture + send_delay
        self._held_dropped = 0                        # ... dropped by a vehicle clock reset
        self._tx_age_us: deque[int] = deque(maxlen=LATENCY_WINDOW)   # estimate age when it left, vehicle clock
        self._tx_age_max_us = 0                                     # the oldest that ever left (status)
        self._queued_age_us: deque[int] = deque(maxlen=LATENCY_WINDOW)   # ... when handed to the link
        self._time_sigma_us: deque[float] = deque(maxlen=LATENCY_WINDOW)   # sigma_t folded into sent estimates
        self.sent_on_clock = 0                 # timestamped messages sent on the current vehicle clock
        clock.reset_listeners.append(self._on_clock_reset)

    def _on_clock_reset(self) -> None:
        n = self.held.clear()            # estimates held for the old clock: never sent
        if n:
            self._held_dropped += n
            self.counters.count("tx_old_clock", n)
        self.sent_on_clock = 0
        self._last_sent_us = None

    def take(self, item: tuple) -> None:
        """An estimate handed to the link: held for its slot, or judged and sent now."""
        vnow = self.clock.now_us()
        if vnow is not None:
            self._queued_age_us.append(vnow - int(item[0].time_us))
        est, odometry, speed, max_age_ms, epoch = item
        if not self.send_delay_us:
            self.send_checked(est, odometry, speed, max_age_ms, epoch)
        elif not self.held.push(int(est.time_us), item, vnow):
            late = None if vnow is None else vnow - (int(est.time_us) + self.send_delay_us)
            self.send_checked(est, odometry, speed, max_age_ms, epoch, late_us=late)

    def release_held(self) -> float:
        """Send the held estimates that are due; returns seconds until the next one (inf: none)."""
        for (est, odometry, speed, max_age_ms, epoch), late in self.held.pop_due(self.clock.now_us()):
            self.send_checked(est, odometry, speed, max_age_ms, epoch, late_us=late)   # no clock: judged here
        vnow = self.clock.now_us()
        return float("inf") if vnow is None else self.held.wait_us(vnow) / 1e6

    @property
    def stamps_on_arrival(self) -> bool:
        """PX4 whose round trips are 10 ms or more: its TIMESYNC never converges (Timesync.hpp
        MAX_RTT_SAMPLE), so sync_stamp() gives the arrival time, not the usec sent."""
        rtt = self.clock.rtt_p50_ms
        return self._autopilot() == "PX4" and rtt is not None and rtt >= PX4_MAX_RTT_MS

    def send_checked(self, est: VisionEstimate, odometry: bool, speed: bool, max_age_ms: float | None,
                     epoch: int, late_us: int | None = None) -> None:
        """Judge an estimate as it leaves; ``late_us``: how far after its hold slot it leaves (None: no hold)."""
        clock, count = self.clock, self.counters.count
        vnow = clock.now_us()
        if epoch != clock.epoch or vnow is None:
            count("tx_old_clock")
            return
        unc = clock.uncertainty_us or 0.0
        if est.time_us > vnow + ESTIMATE_FUTURE_US + unc:
            count("tx_future")
            self.events.once("tx_future", f"estimate stamped {(est.time_us - vnow) / 1e3:.0f} ms after the "
                                          "vehicle's now: not sent")
            return
        if max_age_ms is not None and vnow - est.time_us > max_age_ms * 1e3:
            count("tx_too_old")
            return
        if clock.vehicle_silent():
            # Rebooting, or the link is down: an estimate on the clock it had would reach a vehicle
            # that boots on a new one, and ArduPilot's jitter correction would take its lag (hugely
            # negative) as the least one, placing every later estimate 500 ms back for two blocks of 100.
            count("tx_vehicle_silent")
            return
        arrival = self.stamps_on_arrival
        if arrival and late_us is not None and late_us > ARRIVAL_LATE_MAX_US:
            # PX4 would fuse it at its arrival - EKF2_EV_DELAY: this much after its capture time
            count("tx_missed_slot")
            self.events.once("tx_missed_slot", f"estimate {late_us / 1e3:.0f} ms after its slot (capture + "
                                               "send_delay_ms) not sent: the autopilot stamps on arrival and would "
                                               "fuse it that late (raise mavlink.send_delay_ms above the pipeline's "
                                               "p95)")
            return
        min_us = MIN_INTERVAL_US.get(self._autopilot() or "")
        last = self._last_sent_us
        if min_us is not None and last is not None and 0 <= est.time_us - last < min_us:
            # EKF3 (writeExtNavData) / EKF2 (setExtVisionData) would drop it on arrival
            count("tx_decimated")
            self.events.once("tx_decimated", f"estimates less than {min_us / 1e3:.0f} ms apart not sent: "
                                             f"{self._autopilot()}'s EKF keeps at most {1e6 / min_us:.0f} Hz")
            return
        sigma_t_us = self.time_sigma(late_us if arrival else None)
        tw = self.telemetry.last_twist
        cov = est.covariance
        if sigma_t_us > 0 and tw is not None and abs(vnow - tw.time_us) <= TWIST_MAX_AGE_US:
            cov = time_uncertainty_covariance(cov, est.rpy, tw.v_body, tw.w_body, sigma_t_us * 1e-6)
        self._time_sigma_us.append(sigma_t_us)
        self._tx_age_us.append(vnow - est.time_us)
        self._tx_age_max_us = max(self._tx_age_max_us, vnow - est.time_us)
        self.sent_on_clock += 1 + bool(odometry) + bool(speed and est.velocity_ned is not None)
        self._last_sent_us = int(est.time_us)
        self._send_vision(est, odometry, speed, cov)
        self._note_noise(cov)
        if odometry and self._autopilot() in MIN_INTERVAL_US:
            self.events.once("odometry_copy", "ODOMETRY beside VISION_POSITION_ESTIMATE with the same usec: "
                                              f"{self._autopilot()}'s EKF drops the second copy "
                                              "(mavlink.send_odometry = false sends one message per estimate)")
        call(self.on_sent, est)

    def _note_noise(self, cov) -> None:
        """What ArduPilot makes of the covariance sent, and whether its floor hides a degradation:
        the position sigma now (median of the last RECENT) above DEGRADED_RATIO times its median
        of the window, while the posErr ArduPilot makes of it is still at or below VISO_POS_M_NSE."""
        n = ardupilot_noise(cov, *self.viso_noise, norm=self.err_norm)
        self._pos_err.append(n["pos_err_sent"])
        self._ang_err.append(n["ang_err_sent"])
        self._pos_sigma.append(math.sqrt(max(0.0, float(np.mean(np.diag(np.asarray(cov, float))[:3])))))
        sig = np.asarray(self._pos_sigma)
        recent = sig[-RECENT:]
        hides = False
        if self._autopilot() == "ArduPilot" and sig.size >= 3 * RECENT:
            now, typical = float(np.median(recent)), float(np.median(sig))
            err_now = float(np.median(np.asarray(self._pos_err)[-RECENT:]))
            hides = now > DEGRADED_RATIO * typical and err_now <= self.viso_noise[0]
        if hides and not self.floor_hides:
            self.events.say(f"position sigma {float(np.median(recent)) * 100:.1f} cm, {DEGRADED_RATIO:.0f}x its "
                            f"usual, below ArduPilot's floor VISO_POS_M_NSE {self.viso_noise[0]:.2f} m: EKF3 does not "
                            "see the degradation", logging.WARNING)
        self.floor_hides = hides
        self.floor_hidden += hides

    def noise_advice(self) -> dict:
        """ArduPilot's view of the covariances sent (link/autopilots.py ``ardupilot_noise``): the norms
        it makes of them, what EKF3 fuses with, the parameters to set, and whether the floor hides a
        degradation now."""
        pos_nse, yaw_nse = self.viso_noise
        out: dict = dict(viso_pos_m_nse=pos_nse, viso_yaw_m_nse=yaw_nse, err_norm=self.err_norm,
                         floor_hides_degradation=self.floor_hides, floor_hidden=self.floor_hidden)
        if not self._pos_err:
            out["note"] = "no estimate sent yet"
            return out
        pos = float(np.median(np.asarray(self._pos_err)))
        ang = float(np.median(np.asarray(self._ang_err)))
        sigma_p50 = float(np.median(np.asarray(self._pos_sigma)))
        # a floor at the norm of TagNav's three position sigmas (sqrt of the trace, what a later
        # ArduPilot master makes of the covariance), never below EKF3's own 0.01 m
        rec_pos = min(max(pos, math.sqrt(3.0) * sigma_p50, AP_VISO_POS_M_NSE_ADVICE_MIN), AP_VISO_POS_M_NSE_MAX)
        rec_yaw = min(max(ang, AP_VISO_YAW_M_NSE_MIN), AP_VISO_YAW_M_NSE_MAX)
        fused = ardupilot_fused(pos, ang, pos_nse, yaw_nse)
        out.update(pos_err_sent_m_p50=round(pos, 4), ang_err_sent_rad_p50=round(ang, 4),
                   position_sigma_m_p50=round(sigma_p50, 4),
                   ekf3_horizontal_m=round(fused["horizontal_m"], 4), ekf3_vertical_m=round(fused["vertical_m"], 4),
                   ekf3_yaw_rad=round(fused["yaw_rad"], 4),
                   recommended_viso_pos_m_nse=round(rec_pos, 3), recommended_viso_yaw_m_nse=round(rec_yaw, 3))
        notes = [f"set VISO_POS_M_NSE = {rec_pos:.2f}, VISO_YAW_M_NSE = {rec_yaw:.2f}"]
        if pos < pos_nse:
            notes.append(f"EKF3 fuses every estimate at VISO_POS_M_NSE {pos_nse:.2f} m, not the {pos:.3f} m sent")
        out["note"] = "; ".join(notes)
        return out

    def time_sigma(self, late_us: int | None) -> float:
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
        jitter = self.clock.jitter_us
        var = jitter ** 2
        if late_us is not None:
            var += float(max(0, late_us)) ** 2
        elif self._autopilot() == "ArduPilot":
            if self.sent_on_clock < AP_LAG_BLOCK:
                var += (2.0 * jitter) ** 2
        elif not self.stamps_on_arrival:
            var += (self.clock.uncertainty_us or 0.0) ** 2
        return math.sqrt(var)

    def _send_vision(self, est: VisionEstimate, odometry: bool, speed: bool, covariance) -> None:
        """VISION_POSITION_ESTIMATE (102), ODOMETRY (331), VISION_SPEED_ESTIMATE (103) of ``est``
        with the pose covariance ``covariance`` (6, 6): the estimate's, its time sigma folded in."""
        x, y, z = (float(v) for v in est.position_ned)
        roll, pitch, yaw = (float(v) for v in est.rpy)
        cov = cov_to_upper(covariance)
        usec = int(est.time_us)
        self._send("vision_position_estimate_send", usec, x, y, z, roll, pitch, yaw, cov, int(est.reset_counter))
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
            self._send("odometry_send", usec, mavlink2.MAV_FRAME_LOCAL_FRD, mavlink2.MAV_FRAME_BODY_FRD,
                       x, y, z, q, float(v_body[0]), float(v_body[1]), float(v_body[2]), nan, nan, nan,
                       cov, vcov, int(est.reset_counter), mavlink2.MAV_ESTIMATOR_TYPE_VIO, int(est.quality))
        if speed and est.velocity_ned is not None:
            vcov9 = ([float(v) for v in est.velocity_covariance.ravel()] if est.velocity_covariance is not None
                     else [float("nan")] + [0.0] * 8)
            vx, vy, vz = (float(v) for v in est.velocity_ned)
            self._send("vision_speed_estimate_send", usec, vx, vy, vz, vcov9, int(est.reset_counter))

    def status(self) -> dict:
        """Latencies (capture -> on the wire, capture -> handed to the link), the hold, and the
        autopilot's delay parameters for what was measured (``time_advice``)."""
        clock = self.clock
        ages = np.asarray(list(self._tx_age_us), dtype=float) / 1e3   # capture -> on the wire
        # ages in ms to the microsecond, all from the same percentile (a coarser rounding of one
        # would order them wrongly)
        age_p50 = None if not ages.size else round(float(np.percentile(ages, 50)), 3)
        age_p95 = None if not ages.size else round(float(np.percentile(ages, 95)), 3)
        age_min = None if not ages.size else round(float(np.min(ages)), 3)
        queued = np.asarray(list(self._queued_age_us), dtype=float) / 1e3   # capture -> handed to the link
        late = np.asarray(list(self.held.late_us), dtype=float) / 1e3
        release = np.asarray(list(self.held.release_us), dtype=float) / 1e3
        down_min = clock.one_way_ms_min()
        autopilot = self._autopilot()
        advice = send_time_advice(autopilot, self.send_delay_us / 1e3,
                                  None if age_p50 is None else (age_min, age_p50, age_p95),
                                  clock.filter.rtt_percentiles_ms()[0],
                                  None if down_min is None else 2.0 * down_min, self.frame_extra_ms)
        if advice.get("viso_delay_over_limit") and autopilot == "ArduPilot" and ages.size >= 100 \
                and self.events.first("viso_limit"):
            self.events.say(advice["note"], logging.WARNING)
        unc_ns = clock.filter.uncertainty_ns
        return dict(
            tx_age_ms_p50=age_p50, tx_age_ms_p95=age_p95, tx_age_ms_min=age_min,
            tx_age_ms_max=round(self._tx_age_max_us / 1e3, 3) if ages.size else None,   # since start
            # capture -> handed to the link, before any hold: what mavlink.send_delay_ms must cover
            queued_age_ms_p50=None if not queued.size else round(float(np.percentile(queued, 50)), 3),
            queued_age_ms_p95=None if not queued.size else round(float(np.percentile(queued, 95)), 3),
            send_delay_ms=self.send_delay_us / 1e3,
            hold=dict(held=self.held.held, late=self.held.late, dropped_clock_reset=self._held_dropped),
            hold_late_ms_p95=None if not late.size else round(float(np.percentile(late, 95)), 3),
            # a held estimate's release after its due time: the I/O thread's wake-up precision
            hold_release_ms_p95=None if not release.size else round(float(np.percentile(release, 95)), 3),
            time_advice=advice, noise_advice=self.noise_advice(),
            # how well the autopilot will place an estimate in time (folded into its covariance)
            stamps_on_arrival=self.stamps_on_arrival, one_way_jitter_ms=round(clock.jitter_us / 1e3, 3),
            time_sigma_ms_p95=None if not self._time_sigma_us else round(
                float(np.percentile(np.asarray(self._time_sigma_us), 95)) / 1e3, 3),
            # typical capture -> arrival at the vehicle (median age on the wire + half the best
            # round trip); the autopilots' delay parameters are in time_advice
            capture_to_vehicle_ms=None if age_p50 is None or unc_ns is None else round(age_p50 + unc_ns / 1e6, 3))

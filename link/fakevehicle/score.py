"""The fake vehicle's report: every estimate the autopilot side received, compared with the
truth (:class:`Check`), and the flight's summary and trace built from them.

Statistics come from :mod:`estimator.stats` (``rms_norm``, ``within_k_sigma``), the ones the
Monte Carlo and the tools use.
"""
from __future__ import annotations

import json
import math
import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from estimator.stats import rms_norm, within_k_sigma
from link.fakevehicle.streamer import CameraClock

#: How far an estimate's time on the new boot clock may lead its arrival after a reboot and still
#: count as stamped on that clock (s). Right after a reboot the sender's offset comes from a few
#: TIMESYNC round trips and is off by up to half of one (a loaded machine: 100 ms and more), on
#: top of the 50 ms a link lets an estimate lead (link.mavlink.vision.ESTIMATE_FUTURE_US). A stamp
#: of the old clock, read on the new one, leads by the old clock's time at the reboot less the
#: time since it: seconds for a reboot after the first seconds of a flight.
NEW_CLOCK_LEAD_S = 0.5

if TYPE_CHECKING:
    from link.fakevehicle.autopilot import FakeAutopilot
    from link.fakevehicle.ins import GpsDeniedIns
    from link.fakevehicle.netem import EmulatedLink
    from link.fakevehicle.scenario import Scenario
    from link.fakevehicle.options import VehicleOptions


@dataclass
class Check:
    """One estimate received by the autopilot side, compared with the truth."""

    t: float                 # flight time of validity, s
    usec: int
    position_ned: np.ndarray
    true_position_ned: np.ndarray
    yaw_error_deg: float
    latency_ms: float
    sigma_ned: np.ndarray    # 1-sigma of x, y, z from the sent covariance
    reset_counter: int
    message: str
    t_assigned: float = math.nan       # flight time the autopilot fuses it at
    t_arrival: float = math.nan
    t_capture: float | None = None     # capture time of the frame usec points at
    time_error_ms: float = 0.0         # fusion time - true time of validity
    wrong_time: bool = False
    # estimate - truth at the fusion time
    assigned_position_error: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    assigned_latency_ms: float = 0.0   # arrival - fusion time, what the autopilot compensates


def _assigned_errors(checks: list[Check]) -> np.ndarray:
    return np.array([c.assigned_position_error for c in checks], dtype=float).reshape(len(checks), 3)


class VehicleReport:
    """The report side of :class:`link.fakevehicle.vehicle.FakeVehicle` (a mixin over the
    vehicle's counters and checks)."""

    sc: Scenario
    opt: VehicleOptions
    duration: float
    camera_clock: CameraClock
    checks: list[Check]
    _lock: threading.Lock
    _t0: float | None
    _boot: float
    _clock_offset_us: int
    autopilot: FakeAutopilot | None
    ins: GpsDeniedIns | None
    link: EmulatedLink | None
    _ins_checks: list[tuple[float, np.ndarray, np.ndarray]]
    frames_sent: int
    frames_sent_by_camera: dict[str, int]
    frames_dropped_by_fault: int
    frames_dropped_by_reboot: int
    received_while_booting: int
    received: dict[str, int]
    corrupt_sent: int
    render_ms: list[float]
    frame_times: list[float]
    frame_sent_at: list[float]
    reboot_times: list[float]
    video_prepare: dict[str, Any] | None

    def flight_time(self, vehicle_us: int | None = None) -> float:  # pragma: no cover - the vehicle's
        raise NotImplementedError

    def summary(self, settle_s: float = 1.0) -> dict[str, Any]:
        """Errors as the autopilot saw them (VISION_POSITION_ESTIMATE), metres and degrees."""
        with self._lock:
            checks = [c for c in self.checks if c.message == "VISION_POSITION_ESTIMATE"]
        flown = min(self.duration, self.flight_time()) if self._t0 else 0.0
        expected = self.frames_sent
        cc = self.camera_clock
        with self._lock:
            ft = list(self.frame_times)
            sent_at = list(self.frame_sent_at)
        # the camera's longest pause (a starved machine: the vehicle's own thread did not run),
        # from the flight's start to its first frame, between frames, and from its last to the end;
        # pre-encoded, between the times the frames left (their capture times are the grid)
        edges = [0.0] + (sent_at if self.video_prepare is not None else ft) + [flown]
        gaps = np.diff(edges) if len(edges) > 1 else np.zeros(1)
        k_gap = int(np.argmax(gaps))
        out: dict[str, Any] = dict(scenario=self.sc.name, install_level=self.opt.install_level, duration_s=round(flown, 3),
                   frames_sent=self.frames_sent, frames_sent_by_camera=dict(self.frames_sent_by_camera),
                   frames_dropped_by_fault=self.frames_dropped_by_fault,
                   frames_dropped_by_reboot=self.frames_dropped_by_reboot, received_while_booting=self.received_while_booting,
                   received=dict(self.received), corrupt_packets_sent=self.corrupt_sent,
                   statustexts=self._statustexts()[-20:],
                   render_ms_p50=float(np.median(self.render_ms)) if self.render_ms else None,
                   camera_gap_max_s=round(float(gaps[k_gap]), 3), camera_gap_at_s=round(edges[k_gap], 3),
                   flavour=self.opt.flavour, time_rules=self.opt.time_rules,
                   camera_clock=dict(offset_s=cc.offset_us / 1e6, start_s=None if cc.start_us is None else cc.start_us / 1e6,
                                     drift_ppm=cc.drift * 1e6),
                   # the vehicle clock is CLOCK_MONOTONIC - boot + offset: lets a peer on this machine
                   # compute the true offset of its own monotonic clock to the vehicle's
                   clock=dict(boot_monotonic_s=self._boot, t0_monotonic_s=self._t0, offset_us=self._clock_offset_us),
                   link=self.link.stats() if self.link is not None else None,
                   reboot_times=list(self.reboot_times), preencoded=self.video_prepare)
        if self.video_prepare is not None and ft:   # how late the frames left against their capture
            out["camera_late_max_s"] = round(max(s - t for s, t in zip(sent_at, ft, strict=True)), 4)
        if self.autopilot is not None:
            out["autopilot_counters"] = self.autopilot.counters.as_dict()
        if not checks:
            out.update(estimates=0, estimate_ratio=0.0)
            return out
        use = [c for c in checks if c.t >= settle_s] or checks
        err = np.array([c.position_ned - c.true_position_ned for c in use])
        yaw = np.array([c.yaw_error_deg for c in use])
        lat = np.array([c.latency_ms for c in checks])
        sig = np.array([c.sigma_ned for c in use])
        span = max(1e-9, checks[-1].t - checks[0].t)
        t_first = checks[0].t
        after = sum(1 for ft in self.frame_times if ft >= t_first - 1e-6)
        out.update(
            estimates=len(checks), estimate_ratio=len(checks) / max(1, expected),
            first_estimate_t=t_first,
            estimate_ratio_after_init=sum(1 for c in checks if c.usec >= 0) / max(1, after),
            rate_hz=(len(checks) - 1) / span if len(checks) > 1 else 0.0,
            position_rmse_m=float(rms_norm(err)),
            position_error_max_m=float(np.max(np.linalg.norm(err, axis=1))),
            yaw_error_rms_deg=float(rms_norm(yaw[:, None])), yaw_error_max_deg=float(np.max(np.abs(yaw))),
            latency_ms_p50=float(np.percentile(lat, 50)), latency_ms_p95=float(np.percentile(lat, 95)),
            sigma_ned_median_m=np.median(sig, axis=0).tolist(),
            within_2sigma=float(within_k_sigma(err, sig, 2)),
            within_3sigma=float(within_k_sigma(err, sig, 3)),
            reset_counter_max=int(max(c.reset_counter for c in checks)),
            settle_s=settle_s,
        )
        out["autopilot"] = self._autopilot_summary(checks, use)
        if self.ins is not None:
            out["ins"] = self._ins_summary(self.ins, settle_s)
        out["reboots"] = self._reboot_summary(checks)
        return out

    def _autopilot_summary(self, checks: list[Check], use: list[Check]) -> dict[str, Any]:
        """Errors as the autopilot fuses them: at its time (time rules), wrong times, its latency."""
        err = _assigned_errors(use)
        terr = np.abs([c.time_error_ms for c in checks])
        lat = np.array([c.assigned_latency_ms for c in checks])
        wrong = sum(c.wrong_time for c in checks)
        ts = self.autopilot.time_status() if self.autopilot is not None else {}
        conv = ts.get("converged_at_us")
        t_conv = None if conv is None else self.flight_time(conv)
        after = [c for c in checks if t_conv is not None and c.t_arrival >= t_conv]
        if after:   # PX4 once its own timesync converged: sync_stamp instead of arrival
            e = _assigned_errors(after)
            ts["after_convergence"] = dict(estimates=len(after), wrong_time=int(sum(c.wrong_time for c in after)),
                                           position_rmse_m=float(rms_norm(e)),
                                           time_error_ms_p95=float(np.percentile(
                                               np.abs([c.time_error_ms for c in after]), 95)))
        sig = np.array([c.sigma_ned for c in use])
        return dict(
            time_rules=self.opt.time_rules, wrong_time_ms=self.opt.wrong_time_ms,
            position_rmse_m=float(rms_norm(err)),
            # the sent sigma against the error at the fusion time: does it cover the time error too?
            within_2sigma=float(within_k_sigma(err, sig, 2)),
            within_3sigma=float(within_k_sigma(err, sig, 3)),
            position_error_max_m=float(np.max(np.linalg.norm(err, axis=1))),
            wrong_time=int(wrong), wrong_time_ratio=wrong / len(checks),
            from_the_future=int(sum(c.t > c.t_arrival + 1e-3 for c in checks)),
            time_error_ms_p50=float(np.percentile(terr, 50)), time_error_ms_p95=float(np.percentile(terr, 95)),
            latency_ms_p50=float(np.percentile(lat, 50)), latency_ms_p95=float(np.percentile(lat, 95)),
            converged_at_s=t_conv, **{
                k: v for k, v in ts.items() if k not in ("converged_at_us", "flavour")})

    def _ins_summary(self, ins: GpsDeniedIns, settle_s: float) -> dict[str, Any]:
        """The gps-denied autopilot's own errors (what it reports) right after each vision it fused."""
        with self._lock:
            rows = [r for r in self._ins_checks if r[0] >= settle_s]
        out: dict[str, Any] = dict(counters={k: v for k, v in ins.counters.as_dict().items() if k != "last"},
                                   imu_rate_hz=ins.opt.imu_rate_hz)
        if rows:
            pe, ve = np.array([r[1] for r in rows]), np.array([r[2] for r in rows])
            out.update(position_rmse_m=float(rms_norm(pe)),
                       velocity_rmse_m_s=float(rms_norm(ve)),
                       velocity_error_max_m_s=float(np.max(np.linalg.norm(ve, axis=1))))
        return out

    def _reboot_summary(self, checks: list[Check]) -> list[dict[str, Any]]:
        """Per reboot: the first estimate on the new clock (s after the reboot), the worst error in the next 5 s."""
        out = []
        with self._lock:
            times = list(self.reboot_times)
        for k, t_r in enumerate(times):
            t_next = times[k + 1] if k + 1 < len(times) else math.inf
            after = [c for c in checks if t_r <= c.t_arrival < t_next]
            new_clock = [c for c in after if t_r <= c.t <= c.t_arrival + NEW_CLOCK_LEAD_S]
            window = [c for c in after if c.t_arrival < t_r + 5.0]
            errs = [float(np.linalg.norm(c.assigned_position_error)) for c in window]
            stale = [c for c in after if not t_r <= c.t <= c.t_arrival + NEW_CLOCK_LEAD_S]
            out.append(dict(t=t_r, first_estimate_s=(new_clock[0].t_arrival - t_r) if new_clock else None,
                            estimates_in_5s=len(window), old_clock_estimates=len(stale),
                            # the first few, to tell an old-clock stamp (t before the reboot or far
                            # ahead) from a new-clock one a little in the future
                            old_clock_samples=[dict(message=c.message, usec=c.usec, t=round(c.t, 4),
                                                    t_arrival=round(c.t_arrival, 4)) for c in stale[:5]],
                            wrong_time_in_5s=int(sum(c.wrong_time for c in window)),
                            max_error_5s_m=max(errs) if errs else None))
        return out

    def _statustexts(self) -> list[str]:
        msgs = self.autopilot.of_type("STATUSTEXT") if self.autopilot is not None else []
        return [m.get("text", "") if isinstance(m, dict) else str(m) for m in msgs]

    def trace(self) -> dict[str, list[Any]]:
        """Per-estimate arrays for plots: flight time, estimate, truth, 1-sigma (NED)."""
        with self._lock:
            checks = [c for c in self.checks if c.message == "VISION_POSITION_ESTIMATE"]
        return dict(t=[c.t for c in checks], usec=[c.usec for c in checks], est=[c.position_ned.tolist() for c in checks],
                    truth=[c.true_position_ned.tolist() for c in checks], sigma=[c.sigma_ned.tolist() for c in checks],
                    latency_ms=[c.latency_ms for c in checks], t_assigned=[c.t_assigned for c in checks],
                    time_error_ms=[c.time_error_ms for c in checks], wrong_time=[c.wrong_time for c in checks])

    def write_report(self, path: str) -> None:
        with open(path, "w") as f:
            json.dump(dict(summary=self.summary(), trace=self.trace()), f)

"""The fake vehicle: flies a scenario, streams rendered H.264 video and MAVLink telemetry
like a real drone, and checks every estimate the service sends back against the truth.

Clocks: the vehicle clock is microseconds since this object's "boot" (plus any injected
clock jump); flight time t = 0 at :meth:`FakeVehicle.start`. Video frames carry their capture
time on the vehicle clock in the stream timestamps; the autopilot side (MAVSDK) stamps its
messages with the same clock and answers TIMESYNC with it.
"""
from __future__ import annotations

import json
import logging
import math
import socket
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from estimator import lie
from estimator.frames import map_to_ned
from link.fakevehicle.render import Renderer
from link.fakevehicle.scenario import Scenario, sample_tag_poses

log = logging.getLogger("tagnav.fakevehicle")


def _mavsdk_url(url: str) -> str:
    """pymavlink-style ``udpout:HOST:PORT`` -> MAVSDK's ``udpout://HOST:PORT`` (either is accepted)."""
    if "://" in url:
        return url
    scheme, _, rest = url.partition(":")
    return f"{scheme}://{rest}"


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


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


@dataclass
class VehicleOptions:
    mavlink_url: str = "udpout:127.0.0.1:14550"   # where the autopilot sends (the service's udpin)
    video_url: str = "udp://127.0.0.1:5600"
    install_level: str | None = None              # scenario install spec to apply ("all-high", ...)
    seed: int = 0
    flavour: str = "ardupilot"
    duration: float | None = None                 # default: the scenario's
    noise_sigma: float = 2.0                      # sensor noise of the rendered frames (grey levels)
    vehicle_id: str = "drone1"
    bus: object | None = None                     # a link.bus.Bus to publish truth and checks on
    corrupt_target: tuple[str, int] | None = None  # where corrupted packets go (the service's port)


class FakeVehicle:
    def __init__(self, scenario: Scenario, options: VehicleOptions | None = None):
        self.sc = scenario
        self.opt = options or VehicleOptions()
        self.duration = float(self.opt.duration or scenario.duration)
        # One generator per thread that draws (numpy generators are not thread-safe).
        self.rng = np.random.default_rng(self.opt.seed)
        self._noise_rng = np.random.default_rng([self.opt.seed, 1])
        self._fault_rng = np.random.default_rng([self.opt.seed, 2])
        self.T_ned_map = map_to_ned()
        # The true tag poses: sampled once for the flight (eq. [16]) around the nominal map.
        ids = scenario.tagmap.ids
        self.true_T_it = {i: scenario.tagmap[i].T_it.copy() for i in ids}
        if self.opt.install_level:
            spec = scenario.install.get(self.opt.install_level)
            if spec is None:
                raise ValueError(f"scenario {scenario.name}: no install level {self.opt.install_level!r}; "
                                 f"expected one of {', '.join(scenario.install) or '(none)'}")
            Sig = np.stack([spec.Sigma_of(i) for i in ids])
            T = sample_tag_poses(scenario.tagmap, ids, Sig, self.rng, 1)[0]
            self.true_T_it = {i: T[k] for k, i in enumerate(ids)}
        self._renderers = [(0.0, self._renderer(self.true_T_it))]
        moved = dict(self.true_T_it)
        for (t_move, tag_id, xi) in sorted(scenario.faults.tag_moves, key=lambda m: m[0]):
            moved = dict(moved)
            moved[int(tag_id)] = lie.se3_exp(np.asarray(xi, dtype=float)) @ moved[int(tag_id)]
            self._renderers.append((float(t_move), self._renderer(moved)))
        self._boot = time.monotonic()
        self._t0: float | None = None
        self._clock_offset_us = 0
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.checks: list[Check] = []
        self._lock = threading.Lock()
        self.frames_sent = 0
        self.frames_dropped_by_fault = 0
        self.corrupt_sent = 0
        self.autopilot = None
        self.streamer = None
        self.received = dict(VISION_POSITION_ESTIMATE=0, ODOMETRY=0, VISION_SPEED_ESTIMATE=0, STATUSTEXT=0)
        self.render_ms: list[float] = []
        self.frame_times: list[float] = []   # flight times of the frames streamed

    def _renderer(self, T_it: dict) -> Renderer:
        tags = [(i, self.sc.tagmap[i].size, T_it[i]) for i in self.sc.tagmap.ids]
        return Renderer(self.sc.camera, tags, family=self.sc.tagmap.family, T_cv=self.sc.T_cv_true,
                        seed=self.opt.seed, noise_sigma=self.opt.noise_sigma)

    # ---------------------------------------------------------------- clocks and truth
    def true_clock_us(self) -> int:
        return int((time.monotonic() - self._boot) * 1e6)

    def vehicle_time_us(self) -> int:
        """The clock the vehicle reports (true clock plus any injected jump)."""
        return self.true_clock_us() + self._clock_offset_us

    def flight_time(self, vehicle_us: int | None = None) -> float:
        if self._t0 is None:
            return 0.0
        if vehicle_us is None:
            return time.monotonic() - self._t0
        return (vehicle_us - self._clock_offset_us) * 1e-6 - (self._t0 - self._boot)

    def truth(self, t: float) -> dict:
        """Truth at flight time t (clamped to the flight): NED position, velocity, attitude, rates."""
        t = float(np.clip(t, 0.0, self.duration))
        T_vi = self.sc.trajectory.pose(t)
        v_body, w_body = self.sc.trajectory.twist(t)
        R_iv = T_vi[:3, :3].T
        p_map = -R_iv @ T_vi[:3, 3]
        R_nm = self.T_ned_map[:3, :3]
        R_ned_body = R_nm @ R_iv
        return dict(t=t, T_vi=T_vi, position_ned=R_nm @ p_map + self.T_ned_map[:3, 3],
                    velocity_ned=R_ned_body @ v_body, rpy=lie.rotation_to_euler_zyx(R_ned_body, validate=False),
                    rates=np.asarray(w_body, dtype=float), v_body=np.asarray(v_body, dtype=float))

    def _autopilot_truth(self, t_true_s: float):
        """FakeAutopilot's truth callback: its state at true vehicle time t (with sensor noise)."""
        st = self.autopilot_state(t_true_s - (self._t0 - self._boot) if self._t0 else 0.0)
        return st["position_ned"], st["velocity_ned"], st["rpy"], st["rates"]

    def autopilot_state(self, t: float | None = None) -> dict:
        """What the autopilot believes: the truth plus the scenario's velocity and rate noise."""
        tr = self.truth(self.flight_time() if t is None else t)
        tr["velocity_ned"] = tr["velocity_ned"] + self._noise_rng.normal(scale=self.sc.sigma_v, size=3)
        tr["rates"] = tr["rates"] + self._noise_rng.normal(scale=self.sc.sigma_w, size=3)
        return tr

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> None:
        from link.fakevehicle.autopilot import FakeAutopilot
        from link.fakevehicle.streamer import H264Streamer

        cam = self.sc.camera
        self.streamer = H264Streamer(self.opt.video_url, width=cam.width, height=cam.height, fps=self.sc.rate_hz)
        self.autopilot = FakeAutopilot(_mavsdk_url(self.opt.mavlink_url), system_id=1, flavour=self.opt.flavour,
                                       truth=self._autopilot_truth, clock=self.true_clock_us,
                                       on_vision=self._on_vision)
        self.autopilot.start()
        self._t0 = time.monotonic()
        self._threads = [threading.Thread(target=self._camera_loop, name="fake-camera", daemon=True),
                         threading.Thread(target=self._fault_loop, name="fake-faults", daemon=True)]
        for th in self._threads:
            th.start()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the flight is over (True) or ``timeout`` passes (False)."""
        end = None if timeout is None else time.monotonic() + timeout
        while not self._stop.is_set():
            if self._t0 is not None and time.monotonic() - self._t0 >= self.duration:
                return True
            if end is not None and time.monotonic() >= end:
                return False
            time.sleep(0.05)
        return True

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(timeout)
        if self.autopilot is not None:
            self.autopilot.stop(timeout=timeout)
        if self.streamer is not None:
            self.streamer.close()

    # ---------------------------------------------------------------- loops
    def _in(self, intervals, t: float) -> bool:
        return any(a <= t < b for a, b in intervals)

    def _camera_loop(self) -> None:
        period = 1.0 / self.sc.rate_hz
        k = 0
        while not self._stop.is_set():
            t_due = self._t0 + k * period
            delay = t_due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            t = time.monotonic() - self._t0
            if t > self.duration:
                break
            k = int(t / period) + 1  # skip frames we are late for, as a real camera would
            capture_us = self.vehicle_time_us()
            if self._in(self.sc.faults.video_dropouts, t):
                self.frames_dropped_by_fault += 1
                continue
            renderer = [r for (tm, r) in self._renderers if tm <= t][-1]
            tr = self.truth(t)
            t_r = time.perf_counter()
            img = renderer.render(tr["T_vi"])
            self.render_ms.append((time.perf_counter() - t_r) * 1e3)
            try:
                self.streamer.send(img, capture_us)
                self.frames_sent += 1
                self.frame_times.append(t)
            except OSError as exc:  # nobody listening yet (ICMP unreachable): a real link drops it too
                log.debug("video send: %s", exc)
            if self.opt.bus is not None and k % 3 == 0:
                self._publish("truth", dict(time_us=capture_us, t=t, position_ned=tr["position_ned"].tolist(),
                                            rpy_ned=tr["rpy"].tolist(), velocity_ned=tr["velocity_ned"].tolist()))

    def _fault_loop(self) -> None:
        f = self.sc.faults
        jumps = sorted(f.clock_jumps)
        sock = None
        if f.corrupt_packet_rate > 0 and self.opt.corrupt_target:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        loss_on = False
        next_corrupt = 0.0
        while not self._stop.is_set():
            t = self.flight_time()
            if t > self.duration:
                break
            loss = self._in(f.telemetry_losses, t)
            if loss != loss_on and self.autopilot is not None:
                self.autopilot.set_telemetry_loss(loss)
                loss_on = loss
            while jumps and jumps[0][0] <= t:
                _, dt = jumps.pop(0)
                self._clock_offset_us += int(dt * 1e6)
                self.autopilot.set_clock_offset(self._clock_offset_us * 1e-6)
                log.info("clock jump of %+.3f s at t = %.1f s", dt, t)
            if sock is not None and t >= next_corrupt:
                # corrupt_packet_rate: junk datagrams per telemetry message (~150 messages/s)
                n = max(1, int(round(f.corrupt_packet_rate * 150 * 0.05)))
                for _ in range(n):
                    rng = self._fault_rng
                    junk = bytes(rng.integers(0, 256, size=int(rng.integers(1, 280)), dtype=np.uint8))
                    if rng.random() < 0.5:
                        junk = b"\xfd" + junk  # looks like the start of a MAVLink 2 frame
                    try:
                        sock.sendto(junk, self.opt.corrupt_target)
                        self.corrupt_sent += 1
                    except OSError:
                        pass
                next_corrupt = t + 0.05
            time.sleep(0.01)
        if sock is not None:
            sock.close()

    # ---------------------------------------------------------------- what comes back
    def _on_vision(self, report) -> None:
        """Called by the autopilot side for every estimate the service sends (decoded by MAVSDK)."""
        name = report.kind
        est = report.estimate
        with self._lock:
            self.received[name] = self.received.get(name, 0) + 1
        usec = int(est.time_us)
        now = self.vehicle_time_us()
        t = self.flight_time(usec)
        tr = self.truth(t)
        pos = np.asarray(est.position_ned, dtype=float)
        yaw_err = math.degrees(float(_wrap(est.rpy[2] - tr["rpy"][2])))
        cov = np.asarray(est.covariance, dtype=float) if est.covariance is not None else np.full((6, 6), np.nan)
        chk = Check(t=t, usec=usec, position_ned=pos, true_position_ned=tr["position_ned"], yaw_error_deg=yaw_err,
                    latency_ms=(now - usec) * 1e-3, sigma_ned=np.sqrt(np.abs(np.diag(cov)[:3])),
                    reset_counter=int(est.reset_counter or 0), message=name)
        with self._lock:
            self.checks.append(chk)
        if self.opt.bus is not None and name == "VISION_POSITION_ESTIMATE":
            self._publish("check", dict(time_us=usec, t=t, error_m=float(np.linalg.norm(pos - tr["position_ned"])),
                                        yaw_error_deg=yaw_err, latency_ms=chk.latency_ms))

    def _publish(self, topic: str, payload: dict) -> None:
        try:
            self.opt.bus.publish(topic, payload)
        except Exception as exc:  # the bus is optional for the vehicle
            log.debug("bus: %s", exc)

    # ---------------------------------------------------------------- summary
    def summary(self, settle_s: float = 1.0) -> dict:
        """Errors as the autopilot saw them (VISION_POSITION_ESTIMATE), metres and degrees."""
        with self._lock:
            checks = [c for c in self.checks if c.message == "VISION_POSITION_ESTIMATE"]
        flown = min(self.duration, self.flight_time()) if self._t0 else 0.0
        expected = self.frames_sent
        out = dict(scenario=self.sc.name, install_level=self.opt.install_level, duration_s=round(flown, 3),
                   frames_sent=self.frames_sent, frames_dropped_by_fault=self.frames_dropped_by_fault,
                   received=dict(self.received), corrupt_packets_sent=self.corrupt_sent,
                   statustexts=self._statustexts()[-20:],
                   render_ms_p50=float(np.median(self.render_ms)) if self.render_ms else None)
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
            position_rmse_m=float(np.sqrt(np.mean(np.sum(err ** 2, axis=1)))),
            position_error_max_m=float(np.max(np.linalg.norm(err, axis=1))),
            yaw_error_rms_deg=float(np.sqrt(np.mean(yaw ** 2))), yaw_error_max_deg=float(np.max(np.abs(yaw))),
            latency_ms_p50=float(np.percentile(lat, 50)), latency_ms_p95=float(np.percentile(lat, 95)),
            sigma_ned_median_m=np.median(sig, axis=0).tolist(),
            within_2sigma=float(np.mean(np.all(np.abs(err) <= 2 * sig, axis=1))),
            reset_counter_max=int(max(c.reset_counter for c in checks)),
            settle_s=settle_s,
        )
        return out

    def _statustexts(self) -> list[str]:
        msgs = self.autopilot.of_type("STATUSTEXT") if self.autopilot is not None else []
        return [m.get("text", "") if isinstance(m, dict) else str(m) for m in msgs]

    def trace(self) -> dict:
        """Per-estimate arrays for plots: flight time, estimate, truth, 1-sigma (NED)."""
        with self._lock:
            checks = [c for c in self.checks if c.message == "VISION_POSITION_ESTIMATE"]
        return dict(t=[c.t for c in checks], usec=[c.usec for c in checks], est=[c.position_ned.tolist() for c in checks],
                    truth=[c.true_position_ned.tolist() for c in checks], sigma=[c.sigma_ned.tolist() for c in checks],
                    latency_ms=[c.latency_ms for c in checks])

    def write_report(self, path) -> None:
        with open(path, "w") as f:
            json.dump(dict(summary=self.summary(), trace=self.trace()), f)

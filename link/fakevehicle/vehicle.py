"""The fake vehicle: flies a scenario, streams rendered H.264 video and MAVLink telemetry
like a real drone, and checks every estimate the service sends back against the truth.

Clocks: the vehicle clock is microseconds since this object's "boot" (its creation, or the
end of :meth:`FakeVehicle.prepare` for a pre-encoded flight; plus any injected clock jump; a
reboot sets it back to 0); flight time t = 0 at :meth:`FakeVehicle.start`.
Video frames carry their capture time in the stream timestamps, on the vehicle clock or on a
camera clock of its own (``camera_clock`` in the scenario, ``camera_*`` options: another
epoch, drift); the autopilot side (MAVSDK) stamps its messages with the vehicle clock and
answers TIMESYNC with it.

Scoring: every estimate is checked at two times, the sender's time of validity (``usec``
read on the vehicle clock) and the time the autopilot fuses it at under its time rules
(``time_rules``: ``ideal``, ``px4``, ``ardupilot``, see :mod:`link.fakevehicle.timerules`).
An estimate is *at a wrong time* when that fusion time is more than ``wrong_time_ms`` off
its true time of validity: the capture time of the frame its ``usec`` points at (a streamed
frame within ``capture_match_ms``, 3 ms, of it), else its own ``usec`` (a forecast between
frames, which the service sends while frames are missing, is valid at its own time; matched
to a frame up to half a frame period away it was scored up to 16 ms off), or when its
``usec`` lies after its arrival (from the future). A time-of-validity error of TagNav's own
beyond 3 ms shows in the position error at ``usec``.

Cameras (:mod:`link.fakevehicle.camera`; rendered live, or pre-encoded before take-off by
:mod:`link.fakevehicle.prerender`): a scenario's extra cameras (``[[cameras]]``) are rendered
at the same capture instants as the first one, each from its own mount (with the same camera realism), and each
streamed on its own UDP port (the video port + its ``port_offset``, or ``camera_videos``),
straight to the service (the link emulation carries the first camera's stream only).

Link: MAVLink always leaves through a relay on loopback (:mod:`link.fakevehicle.netem`),
the vehicle's radio: its address stays the same through telemetry losses and reboots, as a
radio modem's or a router's does. With ``link`` (a netem profile) that relay, and one for
the video, emulate the link's delay, jitter, loss and bandwidth; without, it is ideal.

The report (summary, trace) is :mod:`link.fakevehicle.score`'s; the options
:mod:`link.fakevehicle.options`'s.
"""
from __future__ import annotations

import bisect
import logging
import math
import socket
import threading
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from estimator import lie
from estimator.frames import map_to_ned
from link.fakevehicle.camera import PreEncodedVideo, VehicleCamera, extra_video_url
from link.fakevehicle.camera import url_target as _url_target
from link.fakevehicle.options import AUTOPILOTS, VIDEO_CACHE_ENV, Publisher, VehicleOptions
from link.fakevehicle.render import Renderer
from link.fakevehicle.scenario import Scenario, in_intervals, sample_tag_poses
from link.fakevehicle.score import Check, VehicleReport
from link.fakevehicle.streamer import CameraClock, H264Streamer

if TYPE_CHECKING:
    from link.fakevehicle.autopilot import FakeAutopilot
    from link.fakevehicle.ins import GpsDeniedIns
    from link.fakevehicle.netem import EmulatedLink, UdpRelay

__all__ = ["AUTOPILOTS", "Check", "FakeVehicle", "Publisher", "VIDEO_CACHE_ENV", "VehicleOptions", "extra_video_url"]

log = logging.getLogger("tagnav.fakevehicle")

def _mavsdk_url(url: str) -> str:
    """pymavlink-style ``udpout:HOST:PORT`` -> MAVSDK's ``udpout://HOST:PORT`` (either is accepted)."""
    if "://" in url:
        return url
    scheme, _, rest = url.partition(":")
    return f"{scheme}://{rest}"


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


class FakeVehicle(VehicleCamera, VehicleReport):
    """The simulated drone (module doc): the camera side is :class:`~link.fakevehicle.camera.VehicleCamera`,
    the report :class:`~link.fakevehicle.score.VehicleReport`; here the clocks, the truth, the
    autopilot, the faults and what comes back."""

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
        unknown = sorted(set(self.opt.camera_videos) - {c.name for c in scenario.extra_cameras})
        if unknown:
            raise ValueError(f"scenario {scenario.name}: no extra camera {unknown[0]!r}; expected one of "
                             f"{', '.join(c.name for c in scenario.extra_cameras) or '(none)'}")
        # per camera (the first, then the extra ones): (flight time from which it holds, Renderer)
        self._cam_renderers: list[list[tuple[float, Renderer]]] = [[(0.0, self._renderer(self.true_T_it, k))]
                                           for k in range(1 + len(scenario.extra_cameras))]
        moved = dict(self.true_T_it)
        for (t_move, tag_id, xi) in sorted(scenario.faults.tag_moves, key=lambda m: m[0]):
            moved = dict(moved)
            moved[int(tag_id)] = lie.se3_exp(np.asarray(xi, dtype=float)) @ moved[int(tag_id)]
            for k, rs in enumerate(self._cam_renderers):
                rs.append((float(t_move), self._renderer(moved, k)))
        self._renderers = self._cam_renderers[0]
        self.extra_streamers: list[H264Streamer] = []
        self._extra_socks: list[socket.socket] = []
        self.video: PreEncodedVideo | None = None     # the pre-encoded flight video (prepare())
        self.video_prepare: dict[str, Any] | None = None
        self.encoder_restarts = 0
        self.frames_sent_by_camera = {c: 0 for c in [scenario.camera_name] + [c.name for c in scenario.extra_cameras]}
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
        self.autopilot: FakeAutopilot | None = None
        self.streamer: H264Streamer | None = None
        self.received = dict(VISION_POSITION_ESTIMATE=0, ODOMETRY=0, VISION_SPEED_ESTIMATE=0, STATUSTEXT=0)
        self.render_ms: list[float] = []
        self.frame_times: list[float] = []   # flight times of the frames streamed (their capture)
        self.frame_sent_at: list[float] = []   # flight times they left at
        cc = scenario.camera_clock
        o = self.opt
        self.camera_clock = CameraClock(
            offset_s=cc.offset_s if o.camera_pts_offset_s is None else o.camera_pts_offset_s,
            start_s=cc.start_s if o.camera_pts_start_s is None else o.camera_pts_start_s,
            drift_ppm=cc.drift_ppm if o.camera_drift_ppm is None else o.camera_drift_ppm)
        from link.fakevehicle.timerules import TimeRules
        TimeRules(o.time_rules, o.ev_delay_ms)   # validate before anything starts
        if o.link is not None:
            from link.fakevehicle.netem import profile
            profile(o.link)
        if not o.reboot_silence_s >= 0:
            raise ValueError(f"reboot_silence_s: expected >= 0, got {o.reboot_silence_s!r}")
        self.reboot_plan = sorted(set(scenario.faults.reboots) | {float(t) for t in o.reboots})
        self.reboot_times: list[float] = []   # flight times the reboots happened at
        self._silent_until = -1.0
        self._stream_lock = threading.Lock()
        self.frames_dropped_by_reboot = 0
        self.received_while_booting = 0   # estimates that reached the autopilot while it rebooted
        self.link: EmulatedLink | None = None
        self._radio: UdpRelay | None = None
        # gps-denied: what the autopilot reports is its INS (IMU + the vision it receives)
        if o.autopilot not in AUTOPILOTS:
            raise ValueError(f"fake vehicle autopilot: expected one of {', '.join(AUTOPILOTS)}, got {o.autopilot!r}")
        self.ins: GpsDeniedIns | None = None
        self._ins_checks: list[tuple[float, np.ndarray, np.ndarray]] = []   # (t, INS position error, velocity error) at each vision fused
        if o.autopilot == "gps-denied":
            from link.fakevehicle.ins import GpsDeniedIns
            self.ins = GpsDeniedIns(scenario.trajectory, self.duration, self.T_ned_map, seed=o.seed)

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

    def _true_flight_s(self, t_true_s: float) -> float:
        return t_true_s - (self._t0 - self._boot) if self._t0 else 0.0

    def _ground_truth(self, t_true_s: float):
        tr = self.truth(self._true_flight_s(t_true_s))
        return tr["position_ned"], tr["velocity_ned"], tr["rpy"], tr["rates"]

    def _gps_denied_ins(self) -> GpsDeniedIns:
        if self.ins is None:
            raise RuntimeError("fake vehicle: no INS (the autopilot is not gps-denied)")
        return self.ins

    def _started_autopilot(self) -> FakeAutopilot:
        if self.autopilot is None:
            raise RuntimeError("fake vehicle: not started (its autopilot does not run)")
        return self.autopilot

    def _ins_nav(self, t_true_s: float):
        """The gps-denied autopilot's belief: its INS advanced to now (t_true_s is now)."""
        ins = self._gps_denied_ins()
        ins.advance_to(min(self._true_flight_s(t_true_s), self.duration))
        st = ins.state()
        return st["position_ned"], st["velocity_ned"], st["rpy"], st["rates"]

    def _ins_imu(self, after_us: int, until_us: int) -> list:
        """Its IMU samples in (after_us, until_us] on the true clock."""
        base = (self._t0 - self._boot) if self._t0 else 0.0
        ins = self._gps_denied_ins()
        ins.advance_to(min(until_us * 1e-6 - base, self.duration))
        return [(int(round((base + t) * 1e6)), a, g) for t, a, g in ins.imu_since(after_us * 1e-6 - base)
                if (base + t) * 1e6 <= until_us]

    def autopilot_state(self, t: float | None = None) -> dict:
        """What the autopilot believes: the truth plus the scenario's velocity and rate noise."""
        tr = self.truth(self.flight_time() if t is None else t)
        tr["velocity_ned"] = tr["velocity_ned"] + self._noise_rng.normal(scale=self.sc.sigma_v, size=3)
        tr["rates"] = tr["rates"] + self._noise_rng.normal(scale=self.sc.sigma_w, size=3)
        return tr

    # ---------------------------------------------------------------- lifecycle
    def prepare(self) -> None:
        """Pre-encoded flights (``preencode`` or ``video_cache``): render and encode the whole
        video now, or read it from the cache; ``video_prepare`` says which and how long."""
        if self.video is not None or not (self.opt.preencode or self.opt.video_cache):
            return
        from link.fakevehicle.prerender import load_or_encode

        self.video, self.video_prepare = load_or_encode(self, self.opt.video_cache)
        self.render_ms = list(self.video.render_ms)
        self._boot = time.monotonic()   # the vehicle powers on with its video ready, as live
        log.info("video pre-encoded: %d frames, cache %s, %.1f s", len(self.video.frames),
                 self.video_prepare["cache"], self.video_prepare["seconds"])

    def start(self) -> None:
        from link.fakevehicle.autopilot import FakeAutopilot

        self.prepare()
        self._video_url = self.opt.video_url
        mav_url = _mavsdk_url(self.opt.mavlink_url)
        from link.fakevehicle.netem import EmulatedLink, LinkModel, UdpRelay, profile

        scheme = mav_url.split("://", 1)[0]
        if scheme != "udpout":
            raise ValueError(f"fake vehicle mavlink url {self.opt.mavlink_url!r}: expected udpout:HOST:PORT "
                             f"(the service's udpin)")
        mav_target = _url_target(self.opt.mavlink_url, "mavlink")
        if self.opt.link is not None:
            self.link = EmulatedLink(profile(self.opt.link), mav_target, _url_target(self.opt.video_url, "video"),
                                     seed=self.opt.seed).start()
            self._radio = EmulatedLink._started(self.link.mavlink)
            vs = self.opt.video_url.split("://", 1)[0]
            self._video_url = f"{vs}://127.0.0.1:{self.link.video_address[1]}"
            log.info("link %s: MAVLink via 127.0.0.1:%d, video via 127.0.0.1:%d", self.opt.link,
                     self.link.mavlink_address[1], self.link.video_address[1])
            radio = self._radio
        else:
            radio = self._radio = UdpRelay(mav_target, LinkModel(), LinkModel(), name="radio").start()
        mav_url = f"udpout://127.0.0.1:{radio.port}"
        self._open_video()
        gps_denied = self.ins is not None
        self.autopilot = FakeAutopilot(mav_url, system_id=1, flavour=self.opt.flavour,
                                       truth=self._ground_truth if gps_denied else self._autopilot_truth,
                                       clock=self.true_clock_us,
                                       on_vision=self._on_vision, time_rules=self.opt.time_rules,
                                       ev_delay_ms=self.opt.ev_delay_ms,
                                       nav=self._ins_nav if gps_denied else None,
                                       imu=self._ins_imu if gps_denied else None)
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
        self._close_video()
        if self.link is not None:
            self.link.stop()
        elif self._radio is not None:
            self._radio.stop()

    # ---------------------------------------------------------------- loops
    def _fault_loop(self) -> None:
        f = self.sc.faults
        jumps = sorted(f.clock_jumps)
        sock = None
        target = self.opt.corrupt_target
        if f.corrupt_packet_rate > 0 and target:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        loss_on = False
        next_corrupt = 0.0
        reboots = list(self.reboot_plan)
        while not self._stop.is_set():
            t = self.flight_time()
            if t > self.duration:
                break
            while reboots and reboots[0] <= t:
                reboots.pop(0)
                self._reboot(t)
            loss = in_intervals(f.telemetry_losses, t) or t < self._silent_until
            if loss != loss_on and self._radio is not None:
                self._radio.set_blackout(loss)
                loss_on = loss
            while jumps and jumps[0][0] <= t:
                _, dt = jumps.pop(0)
                self._clock_offset_us += int(dt * 1e6)
                self._started_autopilot().set_clock_offset(self._clock_offset_us * 1e-6)
                log.info("clock jump of %+.3f s at t = %.1f s", dt, t)
            if sock is not None and target is not None and t >= next_corrupt:
                # corrupt_packet_rate: junk datagrams per telemetry message (~150 messages/s)
                n = max(1, int(round(f.corrupt_packet_rate * 150 * 0.05)))
                for _ in range(n):
                    rng = self._fault_rng
                    junk = bytes(rng.integers(0, 256, size=int(rng.integers(1, 280)), dtype=np.uint8))
                    if rng.random() < 0.5:
                        junk = b"\xfd" + junk  # looks like the start of a MAVLink 2 frame
                    try:
                        sock.sendto(junk, target)
                        self.corrupt_sent += 1
                    except OSError:
                        pass
                next_corrupt = t + 0.05
            time.sleep(0.01)
        if sock is not None:
            sock.close()

    def _reboot(self, t: float) -> None:
        """Autopilot reboot at flight time t: boot clock back to 0, time filters reset, silent for a while."""
        self._silent_until = t + self.opt.reboot_silence_s
        with self._stream_lock:   # the camera reads the clock and its encoder under this lock
            self._clock_offset_us = -self.true_clock_us()
            if not self.camera_clock.independent:
                # PTS on the vehicle clock goes back with it: the encoder restarts (same source address)
                self._restart_encoders()
        self._started_autopilot().reboot(self._clock_offset_us * 1e-6)
        with self._lock:
            self.reboot_times.append(t)
        log.info("reboot at t = %.1f s: vehicle clock back to 0, silent for %.1f s", t, self.opt.reboot_silence_s)

    # ---------------------------------------------------------------- what comes back
    def _on_vision(self, report) -> None:
        """Called by the autopilot side for every estimate the service sends (decoded by MAVSDK)."""
        name = report.kind
        est = report.estimate
        if self._t0 is not None and self.flight_time() < self._silent_until:
            # rebooting: an autopilot's MAVLink is not up while it boots, so what was in
            # flight at the reboot is never fused
            with self._lock:
                self.received_while_booting += 1
            return
        with self._lock:
            self.received[name] = self.received.get(name, 0) + 1
        usec = int(est.time_us)
        now = self.vehicle_time_us()
        t = self.flight_time(usec)
        tr = self.truth(t)
        pos = np.asarray(est.position_ned, dtype=float)
        yaw_err = math.degrees(float(_wrap(est.rpy[2] - tr["rpy"][2])))
        cov = np.asarray(est.covariance, dtype=float) if est.covariance is not None else np.full((6, 6), np.nan)
        arrival_us = int(report.fields.get("_arrival_us", now))
        assigned_us = int(report.fields.get("_assigned_us", usec))
        t_arr, t_asg = self.flight_time(arrival_us), self.flight_time(assigned_us)
        t_cap = self._capture_near(t)
        t_ref = t if t_cap is None else t_cap
        time_err_ms = (t_asg - t_ref) * 1e3
        wrong = abs(time_err_ms) > self.opt.wrong_time_ms or t > t_arr + 1e-3
        chk = Check(t=t, usec=usec, position_ned=pos, true_position_ned=tr["position_ned"], yaw_error_deg=yaw_err,
                    latency_ms=(now - usec) * 1e-3, sigma_ned=np.sqrt(np.abs(np.diag(cov)[:3])),
                    reset_counter=int(est.reset_counter or 0), message=name, t_assigned=t_asg, t_arrival=t_arr,
                    t_capture=t_cap, time_error_ms=time_err_ms, wrong_time=bool(wrong),
                    assigned_position_error=pos - self.truth(t_asg)["position_ned"],
                    assigned_latency_ms=(arrival_us - assigned_us) * 1e-3)
        with self._lock:
            self.checks.append(chk)
        if self.ins is not None and name == "VISION_POSITION_ESTIMATE" and report.fields.get("_fused"):
            # the autopilot fuses what its EKF's intake kept (ExtNavIntake: EKF3's 20 ms rule, EKF2's
            # 10 ms) at its own time of validity (its time rules), then reports the result
            self.ins.advance_to(min(self.flight_time(), self.duration))
            self.ins.fuse_vision(t_asg, pos, est.rpy, cov, int(est.reset_counter or 0))
            st = self.ins.state()
            tn = self.truth(st["t"])
            with self._lock:
                self._ins_checks.append((st["t"], st["position_ned"] - tn["position_ned"],
                                         st["velocity_ned"] - tn["velocity_ned"]))
        if self.opt.bus is not None and name == "VISION_POSITION_ESTIMATE":
            self._publish("check", dict(time_us=usec, t=t, error_m=float(np.linalg.norm(pos - tr["position_ned"])),
                                        yaw_error_deg=yaw_err, latency_ms=chk.latency_ms))

    def _capture_near(self, t: float) -> float | None:
        """Flight time of the streamed frame nearest t, if within ``capture_match_ms``."""
        with self._lock:
            ft = self.frame_times
            i = bisect.bisect_left(ft, t)
            near = [ft[j] for j in (i - 1, i) if 0 <= j < len(ft)]
        if not near:
            return None
        best = min(near, key=lambda x: abs(x - t))
        return best if abs(best - t) <= self.opt.capture_match_ms * 1e-3 else None

    def _publish(self, topic: str, payload: dict[str, Any]) -> None:
        if self.opt.bus is None:
            return
        try:
            self.opt.bus.publish(topic, payload)
        except Exception as exc:  # the bus is optional for the vehicle
            log.debug("bus: %s", exc)

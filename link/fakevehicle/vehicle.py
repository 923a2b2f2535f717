"""The fake vehicle: flies a scenario, streams rendered H.264 video and MAVLink telemetry
like a real drone, and checks every estimate the service sends back against the truth.

Clocks: the vehicle clock is microseconds since this object's "boot" (plus any injected
clock jump; a reboot sets it back to 0); flight time t = 0 at :meth:`FakeVehicle.start`.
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

Cameras: a scenario's extra cameras (``[[cameras]]``) are rendered at the same capture
instants as the first one, each from its own mount (with the same camera realism), and each
streamed on its own UDP port (the video port + its ``port_offset``, or ``camera_videos``),
straight to the service (the link emulation carries the first camera's stream only).

Link: MAVLink always leaves through a relay on loopback (:mod:`link.fakevehicle.netem`),
the vehicle's radio: its address stays the same through telemetry losses and reboots, as a
radio modem's or a router's does. With ``link`` (a netem profile) that relay, and one for
the video, emulate the link's delay, jitter, loss and bandwidth; without, it is ideal.
"""
from __future__ import annotations

import bisect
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
from estimator.stats import rms_norm, within_k_sigma
from link.fakevehicle.render import Renderer
from link.fakevehicle.scenario import Scenario, sample_tag_poses
from link.fakevehicle.streamer import CameraClock

log = logging.getLogger("tagnav.fakevehicle")

#: What the autopilot reports: ``ideal`` the truth plus the scenario's white velocity and rate
#: noise (the paper's setting); ``gps-denied`` its INS (link/fakevehicle/ins.py) fed by its IMU
#: and the vision estimates it receives, and its IMU samples in HIGHRES_IMU.
AUTOPILOTS = ("ideal", "gps-denied")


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
    t_assigned: float = math.nan       # flight time the autopilot fuses it at
    t_arrival: float = math.nan
    t_capture: float | None = None     # capture time of the frame usec points at
    time_error_ms: float = 0.0         # fusion time - true time of validity
    wrong_time: bool = False
    assigned_position_error: np.ndarray | None = None   # estimate - truth at the fusion time
    assigned_latency_ms: float = 0.0   # arrival - fusion time, what the autopilot compensates


def _url_target(url: str, what: str) -> tuple[str, int]:
    """``udpout:HOST:PORT``, ``udpout://HOST:PORT`` or ``udp://HOST:PORT`` -> (HOST, PORT)."""
    rest = url.split("://", 1)[1] if "://" in url else url.split(":", 1)[1]
    host, _, port = rest.rpartition(":")
    if not port.isdigit() or not host:
        raise ValueError(f"fake vehicle {what} url {url!r}: expected SCHEME:HOST:PORT or SCHEME://HOST:PORT")
    return host, int(port)


def extra_video_url(scenario: Scenario, options: "VehicleOptions", k: int) -> str:
    """Where the scenario's extra camera ``k`` (0-based in its [[cameras]]) streams to: its
    ``options.camera_videos`` entry, else the first camera's URL with the port + its offset."""
    c = scenario.extra_cameras[k]
    if c.name in options.camera_videos:
        return options.camera_videos[c.name]
    host, port = _url_target(options.video_url, "video")
    return f"{options.video_url.split('://', 1)[0]}://{host}:{port + c.port_offset}"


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
    time_rules: str = "ideal"                     # when the autopilot fuses an estimate: ideal, px4, ardupilot
    ev_delay_ms: float | None = None              # EKF2_EV_DELAY / VISO_DELAY_MS (default: the autopilot's)
    wrong_time_ms: float = 20.0                   # fusion time this far off the truth: "at a wrong time"
    capture_match_ms: float = 3.0                 # an estimate this close to a frame's capture is that frame's
    link: str | None = None                       # emulated link profile (netem.PROFILES) or None
    camera_pts_offset_s: float | None = None      # camera clock: None = the scenario's
    camera_pts_start_s: float | None = None
    camera_drift_ppm: float | None = None
    reboots: tuple[float, ...] = ()               # flight times of extra reboots (with the scenario's)
    reboot_silence_s: float = 0.5                 # the vehicle sends nothing for this long after a reboot
    autopilot: str = "ideal"                      # ideal: truth + white noise; gps-denied: its INS (ins.py)
    camera_videos: dict = field(default_factory=dict)  # extra camera name -> stream URL (default: port + offset)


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
        unknown = sorted(set(self.opt.camera_videos) - {c.name for c in scenario.extra_cameras})
        if unknown:
            raise ValueError(f"scenario {scenario.name}: no extra camera {unknown[0]!r}; expected one of "
                             f"{', '.join(c.name for c in scenario.extra_cameras) or '(none)'}")
        # per camera (the first, then the extra ones): (flight time from which it holds, Renderer)
        self._cam_renderers: list[list] = [[(0.0, self._renderer(self.true_T_it, k))]
                                           for k in range(1 + len(scenario.extra_cameras))]
        moved = dict(self.true_T_it)
        for (t_move, tag_id, xi) in sorted(scenario.faults.tag_moves, key=lambda m: m[0]):
            moved = dict(moved)
            moved[int(tag_id)] = lie.se3_exp(np.asarray(xi, dtype=float)) @ moved[int(tag_id)]
            for k, rs in enumerate(self._cam_renderers):
                rs.append((float(t_move), self._renderer(moved, k)))
        self._renderers = self._cam_renderers[0]
        self.extra_streamers: list = []
        self._extra_socks: list = []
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
        self.autopilot = None
        self.streamer = None
        self.received = dict(VISION_POSITION_ESTIMATE=0, ODOMETRY=0, VISION_SPEED_ESTIMATE=0, STATUSTEXT=0)
        self.render_ms: list[float] = []
        self.frame_times: list[float] = []   # flight times of the frames streamed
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
        self.link = None
        self._radio = None
        # gps-denied: what the autopilot reports is its INS (IMU + the vision it receives)
        if o.autopilot not in AUTOPILOTS:
            raise ValueError(f"fake vehicle autopilot: expected one of {', '.join(AUTOPILOTS)}, got {o.autopilot!r}")
        self.ins = None
        self._ins_checks: list[tuple] = []   # (t, INS position error, velocity error) at each vision fused
        if o.autopilot == "gps-denied":
            from link.fakevehicle.ins import GpsDeniedIns
            self.ins = GpsDeniedIns(scenario.trajectory, self.duration, self.T_ned_map, seed=o.seed)

    def _renderer(self, T_it: dict, k: int = 0) -> Renderer:
        """What camera ``k`` (0: the first, then the scenario's extra cameras) sees of the tags at ``T_it``."""
        tags = [(i, self.sc.tagmap[i].size, T_it[i]) for i in self.sc.tagmap.ids]
        cam = self.sc if k == 0 else self.sc.extra_cameras[k - 1]
        return Renderer(cam.camera, tags, family=self.sc.tagmap.family, T_cv=cam.T_cv_true,
                        seed=self.opt.seed + 1000 * k, noise_sigma=self.opt.noise_sigma)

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

    def _ins_nav(self, t_true_s: float):
        """The gps-denied autopilot's belief: its INS advanced to now (t_true_s is now)."""
        self.ins.advance_to(min(self._true_flight_s(t_true_s), self.duration))
        st = self.ins.state()
        return st["position_ned"], st["velocity_ned"], st["rpy"], st["rates"]

    def _ins_imu(self, after_us: int, until_us: int) -> list:
        """Its IMU samples in (after_us, until_us] on the true clock."""
        base = (self._t0 - self._boot) if self._t0 else 0.0
        self.ins.advance_to(min(until_us * 1e-6 - base, self.duration))
        return [(int(round((base + t) * 1e6)), a, g) for t, a, g in self.ins.imu_since(after_us * 1e-6 - base)
                if (base + t) * 1e6 <= until_us]

    def autopilot_state(self, t: float | None = None) -> dict:
        """What the autopilot believes: the truth plus the scenario's velocity and rate noise."""
        tr = self.truth(self.flight_time() if t is None else t)
        tr["velocity_ned"] = tr["velocity_ned"] + self._noise_rng.normal(scale=self.sc.sigma_v, size=3)
        tr["rates"] = tr["rates"] + self._noise_rng.normal(scale=self.sc.sigma_w, size=3)
        return tr

    # ---------------------------------------------------------------- lifecycle
    def _new_streamer(self, sock=None):
        from link.fakevehicle.streamer import H264Streamer

        cam = self.sc.camera
        return H264Streamer(self._video_url, width=cam.width, height=cam.height, fps=self.sc.rate_hz, sock=sock,
                            **self._encoder_settings())

    def _encoder_settings(self) -> dict:
        """The camera's bitrate and key-frame interval: the scenario's [camera_realism], else what the
        emulated link's profile says a camera on that link is set to, else the streamer's defaults."""
        cr = self.sc.camera_realism
        lp = None
        if self.opt.link is not None:
            from link.fakevehicle.netem import profile
            lp = profile(self.opt.link)
        rate = cr.bitrate_kbit_s if cr.bitrate_kbit_s is not None else (lp and lp.camera_bitrate_kbit_s)
        key_s = cr.keyframe_s if cr.keyframe_s is not None else (lp and lp.camera_keyframe_s)
        return dict(bitrate_kbit_s=rate, gop=None if not key_s else max(1, round(key_s * self.sc.rate_hz)))

    def extra_video_url(self, k: int) -> str:
        """Where extra camera ``k`` (0-based in the scenario's [[cameras]]) streams to."""
        return extra_video_url(self.sc, self.opt, k)

    def _new_extra_streamers(self, socks) -> list:
        from link.fakevehicle.streamer import H264Streamer

        return [H264Streamer(self.extra_video_url(k), width=c.camera.width, height=c.camera.height,
                             fps=self.sc.rate_hz, sock=socks[k], **self._encoder_settings())
                for k, c in enumerate(self.sc.extra_cameras)]

    def start(self) -> None:
        from link.fakevehicle.autopilot import FakeAutopilot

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
            self._radio = self.link.mavlink
            vs = self.opt.video_url.split("://", 1)[0]
            self._video_url = f"{vs}://127.0.0.1:{self.link.video_address[1]}"
            log.info("link %s: MAVLink via 127.0.0.1:%d, video via 127.0.0.1:%d", self.opt.link,
                     self.link.mavlink_address[1], self.link.video_address[1])
        else:
            self._radio = UdpRelay(mav_target, LinkModel(), LinkModel(), name="radio").start()
        mav_url = f"udpout://127.0.0.1:{self._radio.port}"
        self._video_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._video_sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        self.streamer = self._new_streamer(self._video_sock)
        self._extra_socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in self.sc.extra_cameras]
        for sk in self._extra_socks:
            sk.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        self.extra_streamers = self._new_extra_streamers(self._extra_socks)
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
        if self.streamer is not None:
            with self._stream_lock:
                self.streamer.close()
                for st in self.extra_streamers:
                    st.close()
            self._video_sock.close()
            for sk in self._extra_socks:
                sk.close()
        if self.link is not None:
            self.link.stop()
        elif self._radio is not None:
            self._radio.stop()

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
            with self._stream_lock:   # the clock and the encoder it stamps for, together
                true_us = self.true_clock_us()
                capture_us = self.vehicle_time_us()
                streamer_at_capture = self.streamer
                extra_at_capture = list(self.extra_streamers)
            if self._in(self.sc.faults.video_dropouts, t):
                self.frames_dropped_by_fault += 1
                continue
            if t < self._silent_until:
                self.frames_dropped_by_reboot += 1
                continue
            renderer = [r for (tm, r) in self._renderers if tm <= t][-1]
            tr = self.truth(t)
            t_r = time.perf_counter()
            cr = self.sc.camera_realism   # rolling shutter, exposure, gain: rendered from the pose of time
            img = cr.render(renderer, lambda s: self.sc.trajectory.pose(min(max(s, 0.0), self.duration)), t) \
                if cr.renders else renderer.render(tr["T_vi"])
            self.render_ms.append((time.perf_counter() - t_r) * 1e3)
            try:
                with self._stream_lock:
                    if streamer_at_capture is not self.streamer:
                        # a reboot restarted the encoder while this frame rendered: its capture
                        # time is on the old clock, as a real camera's frame in flight would be
                        self.frames_dropped_by_reboot += 1
                        continue
                    self.streamer.send(img, self.camera_clock.pts_time_us(capture_us, true_us))
                self.frames_sent += 1
                self.frames_sent_by_camera[self.sc.camera_name] += 1
                with self._lock:
                    self.frame_times.append(t)
            except OSError as exc:  # nobody listening yet (ICMP unreachable): a real link drops it too
                log.debug("video send: %s", exc)
            for j, st in enumerate(extra_at_capture):   # the other cameras, same capture time
                c = self.sc.extra_cameras[j]
                r_k = [r for (tm, r) in self._cam_renderers[j + 1] if tm <= t][-1]
                img_k = cr.render(r_k, lambda s: self.sc.trajectory.pose(min(max(s, 0.0), self.duration)), t) \
                    if cr.renders else r_k.render(tr["T_vi"])
                try:
                    with self._stream_lock:
                        if st is not self.extra_streamers[j]:
                            continue   # restarted by a reboot while it rendered
                        st.send(img_k, self.camera_clock.pts_time_us(capture_us, true_us))
                    self.frames_sent_by_camera[c.name] += 1
                except OSError as exc:
                    log.debug("video send (camera %s): %s", c.name, exc)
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
        reboots = list(self.reboot_plan)
        while not self._stop.is_set():
            t = self.flight_time()
            if t > self.duration:
                break
            while reboots and reboots[0] <= t:
                reboots.pop(0)
                self._reboot(t)
            loss = self._in(f.telemetry_losses, t) or t < self._silent_until
            if loss != loss_on and self._radio is not None:
                self._radio.set_blackout(loss)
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

    def _reboot(self, t: float) -> None:
        """Autopilot reboot at flight time t: boot clock back to 0, time filters reset, silent for a while."""
        self._silent_until = t + self.opt.reboot_silence_s
        with self._stream_lock:   # the camera reads the clock and its encoder under this lock
            self._clock_offset_us = -self.true_clock_us()
            if not self.camera_clock.independent:
                # PTS on the vehicle clock goes back with it: the encoder restarts (same source address)
                old, self.streamer = self.streamer, self._new_streamer(self._video_sock)
                old.close()
                olds, self.extra_streamers = self.extra_streamers, self._new_extra_streamers(self._extra_socks)
                for st in olds:
                    st.close()
        self.autopilot.reboot(self._clock_offset_us * 1e-6)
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
        if self.ins is not None and name == "VISION_POSITION_ESTIMATE":
            # the autopilot fuses it at its own time of validity (its time rules), then reports the result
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
        cc = self.camera_clock
        with self._lock:
            ft = list(self.frame_times)
        # the camera's longest pause (a starved machine: the vehicle's own thread did not run),
        # from the flight's start to its first frame, between frames, and from its last to the end
        edges = [0.0] + ft + [flown]
        gaps = np.diff(edges) if len(edges) > 1 else np.zeros(1)
        k_gap = int(np.argmax(gaps))
        out = dict(scenario=self.sc.name, install_level=self.opt.install_level, duration_s=round(flown, 3),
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
                   reboot_times=list(self.reboot_times))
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
            yaw_error_rms_deg=float(np.sqrt(np.mean(yaw ** 2))), yaw_error_max_deg=float(np.max(np.abs(yaw))),
            latency_ms_p50=float(np.percentile(lat, 50)), latency_ms_p95=float(np.percentile(lat, 95)),
            sigma_ned_median_m=np.median(sig, axis=0).tolist(),
            within_2sigma=float(within_k_sigma(err, sig, 2)),
            within_3sigma=float(within_k_sigma(err, sig, 3)),
            reset_counter_max=int(max(c.reset_counter for c in checks)),
            settle_s=settle_s,
        )
        out["autopilot"] = self._autopilot_summary(checks, use)
        if self.ins is not None:
            out["ins"] = self._ins_summary(settle_s)
        out["reboots"] = self._reboot_summary(checks)
        return out

    def _autopilot_summary(self, checks: list, use: list) -> dict:
        """Errors as the autopilot fuses them: at its time (time rules), wrong times, its latency."""
        err = np.array([c.assigned_position_error for c in use])
        terr = np.abs([c.time_error_ms for c in checks])
        lat = np.array([c.assigned_latency_ms for c in checks])
        wrong = sum(c.wrong_time for c in checks)
        ts = self.autopilot.time_status() if self.autopilot is not None else {}
        conv = ts.get("converged_at_us")
        t_conv = None if conv is None else self.flight_time(conv)
        after = [c for c in checks if t_conv is not None and c.t_arrival >= t_conv]
        if after:   # PX4 once its own timesync converged: sync_stamp instead of arrival
            e = np.array([c.assigned_position_error for c in after])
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

    def _ins_summary(self, settle_s: float) -> dict:
        """The gps-denied autopilot's own errors (what it reports) right after each vision it fused."""
        with self._lock:
            rows = [r for r in self._ins_checks if r[0] >= settle_s]
        out = dict(counters={k: v for k, v in self.ins.counters.as_dict().items() if k != "last"},
                   imu_rate_hz=self.ins.opt.imu_rate_hz)
        if rows:
            pe, ve = np.array([r[1] for r in rows]), np.array([r[2] for r in rows])
            out.update(position_rmse_m=float(rms_norm(pe)),
                       velocity_rmse_m_s=float(rms_norm(ve)),
                       velocity_error_max_m_s=float(np.max(np.linalg.norm(ve, axis=1))))
        return out

    def _reboot_summary(self, checks: list) -> list[dict]:
        """Per reboot: the first estimate on the new clock (s after the reboot), the worst error in the next 5 s."""
        out = []
        with self._lock:
            times = list(self.reboot_times)
        for k, t_r in enumerate(times):
            t_next = times[k + 1] if k + 1 < len(times) else math.inf
            after = [c for c in checks if t_r <= c.t_arrival < t_next]
            new_clock = [c for c in after if t_r <= c.t <= c.t_arrival + 1e-3]
            window = [c for c in after if c.t_arrival < t_r + 5.0]
            errs = [float(np.linalg.norm(c.assigned_position_error)) for c in window]
            stale = [c for c in after if not t_r <= c.t <= c.t_arrival + 1e-3]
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

    def trace(self) -> dict:
        """Per-estimate arrays for plots: flight time, estimate, truth, 1-sigma (NED)."""
        with self._lock:
            checks = [c for c in self.checks if c.message == "VISION_POSITION_ESTIMATE"]
        return dict(t=[c.t for c in checks], usec=[c.usec for c in checks], est=[c.position_ned.tolist() for c in checks],
                    truth=[c.true_position_ned.tolist() for c in checks], sigma=[c.sigma_ned.tolist() for c in checks],
                    latency_ms=[c.latency_ms for c in checks], t_assigned=[c.t_assigned for c in checks],
                    time_error_ms=[c.time_error_ms for c in checks], wrong_time=[c.wrong_time for c in checks])

    def write_report(self, path) -> None:
        with open(path, "w") as f:
            json.dump(dict(summary=self.summary(), trace=self.trace()), f)

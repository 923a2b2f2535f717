"""The live service: MAVLink, video and bus wired to the estimation core.

One owner per resource: the MAVLink link runs its own I/O thread (link/mavlink.py), each
video source (one per camera) its own decoding thread (link/video.py), and the estimator
thread here owns the filter: it takes the newest frame of each camera, feeds the twists that
arrived before them, runs the core on them in capture order, and sends each estimate at once. Faults it can survive (no video, no telemetry, bad
packets, unknown tags) are counted and shown in the status, never fatal.
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from estimator.core import COASTING, LOST, TRACKING, WAITING, StateChange
from estimator.types import ImuSample, Twist
from gcs.assembly import build_audit, build_core, core_values, load_cameras, load_map, open_recorder
from gcs.config import Config
from gcs.link_budget import IMU_RATE_HZ, MAVLINK2_OVERHEAD, PAYLOAD_BYTES, link_budget, requested_rates
from gcs.service_audit import AuditFeed
from gcs.mcap_record import McapRecorder
from gcs.pacing import COAST_RATE_HZ, FramePacing
from gcs.record import Recorder
from gcs.service_bus import BusOutputs, Ros2Handoff, open_bus, video_bus
from gcs.service_status import StatusMixin
from gcs.recording import recorder_video
from link.bus import Bus
from link.mavlink import MavlinkLink
from link.ros2 import Ros2Publisher
from link.video import VideoSource

__all__ = ["COAST_RATE_HZ", "IMU_RATE_HZ", "MAVLINK2_OVERHEAD", "PAYLOAD_BYTES", "Service", "link_budget"]

log = logging.getLogger("tagnav.service")

# MAVLink STATUSTEXT severities
SEV_CRITICAL, SEV_WARNING, SEV_NOTICE, SEV_INFO = 2, 4, 5, 6
WAIT_LOG_S = 5.0         # while not sending vision, say what is missing this often


@dataclass(frozen=True)
class _ClockReset:
    """Marker in the twist queue: the vehicle clock was reset (epoch, why, monotonic time)."""
    epoch: int
    reason: str
    at: float


AUDIT_STOP_WAIT_S = 0.05   # how long stop() waits for the audit thread (it ends between runs at once)


class Service(StatusMixin, BusOutputs):
    """``tagnav run``: start(), then stop() (or run_forever())."""

    def __init__(self, cfg: Config, recorder: Recorder | McapRecorder | None = None):
        self.cfg = cfg
        many = len(cfg.cameras) > 1
        # (name, Camera, T_cv) of each camera; the first is also self.camera / self.T_cv
        self.cameras = load_cameras(cfg)
        self.camera, self.T_cv = self.cameras[0][1], self.cameras[0][2]
        self.tagmap = load_map(cfg)
        self.core = build_core(core_values(cfg), self.cameras, self.tagmap, wait_for_link=True)
        if recorder is None and cfg.service.record:
            recorder = open_recorder(cfg.resolve(cfg.service.record), cfg, video=recorder_video(cfg.video.source))
        self.recorder = recorder
        self._last_record_status = 0.0
        self.audit = build_audit(cfg, self.core)
        self.audit_feed = None if self.audit is None else AuditFeed(self.audit, cfg.audit.rate_hz, self._error,
                                                                     self._publish_audit)
        if cfg.audit.enabled and many:
            log.info("live tag audit off: it runs with one camera (%d configured)", len(cfg.cameras))
        self.step_failures = 0
        self._last_failure = ""
        self._twists: queue.SimpleQueue[Twist | ImuSample | _ClockReset] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._audit_thread: threading.Thread | None = None
        self.link: MavlinkLink | None = None
        self.video: VideoSource | None = None     # the first camera's source
        self.videos: list[VideoSource] = []   # one per camera, in the order of self.cameras
        self._video_error_kinds: dict[int, str | None] = {}
        self.bus: Bus | None = None
        self.ros2: Ros2Publisher | None = None  # with bus.ros2 set
        self._ros2_handoff = Ros2Handoff(self._publish_ros2)
        self.sent = 0
        # what the service itself withheld; the link counts what it withholds as it sends
        # (a silent vehicle, an old clock: link.mavlink tx_*), the core what it never made
        self.not_sent = dict(too_old=0, no_clock=0, lost=0, link_budget=0)
        self.max_vision_hz, self.send_odometry = 0.0, bool(cfg.mavlink.send_odometry)
        self._last_vision_at = float("-inf")
        self.latencies_ms: list[float] = []      # capture -> sent, on the vehicle clock
        self.proc_ms: list[float] = []            # frame taken -> estimate sent
        self.pipeline_ms: list[float] = []        # decoded frame available -> estimate sent
        self.detect_ms: list[float] = []
        self.errors: list[str] = []
        self.started = time.monotonic()
        self._last_status = 0.0
        self._last_telemetry = 0.0
        self._state_published: str | None = None
        self.pacing = FramePacing(time.monotonic())
        self._last_wait_log = time.monotonic()
        self._clock_reset_at = float("-inf")    # monotonic time of the last vehicle clock reset
        self.clock_resets = 0
        self.frames_before_clock_reset = 0
        #: Called with each batch of the core's state changes (estimator thread), before they are logged.
        self.event_hooks: list[Callable[[Sequence[StateChange]], None]] = []

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> None:
        c = self.cfg
        use_imu = c.filter.propagation == "imu"
        key = c.resolve(c.mavlink.signing_key_file)
        rates, self.max_vision_hz, self.send_odometry = requested_rates(c.mavlink, use_imu, key is not None)
        self.link = MavlinkLink(c.mavlink.url, system_id=c.mavlink.system_id or None,
                                component_id=c.mavlink.component_id,
                                signing_key_file=str(key) if key else None, request_rates=rates,
                                target_system=c.mavlink.vehicle_system_id or None,
                                target_component=c.mavlink.vehicle_component_id or None,
                                destinations=c.mavlink.destinations,
                                timesync_max_rtt_ms=c.mavlink.timesync_max_rtt_ms,
                                max_speed_m_s=c.mavlink.max_speed_m_s,
                                max_rate_rad_s=np.radians(c.mavlink.max_rate_deg_s),
                                origin_confirm_timeout_s=c.mavlink.origin_confirm_s,
                                send_delay_ms=c.mavlink.send_delay_ms,
                                on_twist=self._on_twist,  # the link logs its own events
                                on_imu=self._on_imu if use_imu else None,
                                on_clock_reset=self._on_clock_reset,
                                on_raw=getattr(self.recorder, "mavlink", None),  # MCAP keeps the raw frames
                                on_sent=self._on_link_sent, link_kbit_s=c.mavlink.link_kbit_s,
                                viso_noise=(c.mavlink.viso_pos_m_nse, c.mavlink.viso_yaw_m_nse),
                                err_norm=c.mavlink.ardupilot_err_norm)
        self.link.start()
        lat, lon, alt = c.mavlink.origin_lat_deg, c.mavlink.origin_lon_deg, c.mavlink.origin_alt_m
        if lat is not None and lon is not None and alt is not None:   # all three or none (validated)
            self.link.set_origin(lat, lon, alt)
        if c.bus.enabled:
            self._start_bus()
        for e in c.cameras:
            v = e.video
            src = VideoSource(v.source, timestamps=v.timestamps, latency_ms=v.latency_ms,
                              clock=self.link, max_image_pixels=v.max_image_pixels,
                              on_access_unit=getattr(self.recorder, "access_unit", None),  # MCAP keeps the H.264
                              **video_bus(c, self.bus, v.source))
            self.videos.append(src)
            src.start()
        self.video = self.videos[0]
        self._thread = threading.Thread(target=self._loop, name="tagnav-estimator", daemon=True)
        self._thread.start()
        if self.audit_feed is not None:
            self._audit_thread = threading.Thread(target=self.audit_feed.run, args=(self._stop,), name="tagnav-audit",
                                                  daemon=True)
            self._audit_thread.start()
        log.info("service started: video %s, mavlink %s, filter %s, map %s (%d tags)",
                 ", ".join(f"{e.name} {e.video.source}" for e in c.cameras) if len(c.cameras) > 1 else c.video.source,
                 c.mavlink.url, c.filter.mode, self.cfg.map.file, len(self.tagmap))

    def _start_bus(self) -> None:
        self.bus, self.ros2 = open_bus(self.cfg, self.status, self._map_payload, self._error)

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        deadline = time.monotonic() + timeout
        if self.audit_feed is not None:
            self.audit_feed.wake()
        if self._thread is not None:
            self._thread.join(max(0.1, deadline - time.monotonic()))
        if self._audit_thread is not None:
            # an audit run (~0.3 s, more on a loaded host) is not waited for: the service stops,
            # and a restart starts, that much sooner; the run's result goes unsaid (the thread
            # is a daemon)
            self._audit_thread.join(AUDIT_STOP_WAIT_S)
        for part in (*self.videos, self.link):
            if part is not None:
                try:
                    part.stop(timeout=max(0.1, deadline - time.monotonic()))
                except Exception as exc:  # pragma: no cover - best effort on the way out
                    log.warning("stop: %s", exc)
        if self.bus is not None:
            try:
                self.bus.publish("status", self.status())
                self.bus.close(timeout=max(0.1, deadline - time.monotonic()))
            except Exception as exc:  # pragma: no cover
                log.warning("bus close: %s", exc)
        if self.recorder is not None:
            self.recorder.close()

    # ---------------------------------------------------------------- inputs
    def _on_twist(self, tw) -> None:  # MAVLink I/O thread
        self._twists.put(tw)

    def _on_imu(self, sample) -> None:  # MAVLink I/O thread; in the twist queue, ordered with clock resets
        self._twists.put(sample)

    def _on_clock_reset(self, epoch: int, reason: str) -> None:  # MAVLink I/O thread
        # In the twist queue, so the estimator sees it exactly between the old clock's
        # twists and the new one's.
        self._twists.put(_ClockReset(epoch, reason, time.monotonic()))

    def _drain_twists(self) -> None:
        while True:
            try:
                tw = self._twists.get_nowait()
            except queue.Empty:
                return
            if isinstance(tw, _ClockReset):
                # Nothing stamped on the old clock may reach the filter or the autopilot: drop
                # the filter and its twists, and frames that arrived before the reset; wait
                # for the link to synchronise the new clock, then re-initialise.
                self._clock_reset_at = tw.at
                self.clock_resets += 1
                self._on_events(self.core.reset(f"vehicle clock reset ({tw.reason})"[:120], to_state=WAITING))
                continue
            if isinstance(tw, ImuSample):
                self.core.add_imu(tw)
                continue
            self.core.add_twist(tw)
            if self.recorder is not None:
                self.recorder.twist(tw)
            if self.bus is not None and self.cfg.bus.publish_telemetry and time.monotonic() - self._last_telemetry > 0.1:
                self._last_telemetry = time.monotonic()
                self._publish("telemetry", dict(time_us=tw.time_us, v_body=tw.v_body.tolist(),
                                                w_body=tw.w_body.tolist(), source=tw.source))

    # ---------------------------------------------------------------- the estimator thread
    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self._step()
            except Exception as exc:  # survive and say so; a bug must not take the vision feed down silently
                msg = f"estimator: {type(exc).__name__}: {exc}"
                self.step_failures += 1
                if msg != self._last_failure:  # the traceback once, then only the count
                    log.exception("estimator step failed")
                    self._last_failure = msg
                self._error(msg, quiet=True)
                time.sleep(0.05)

    def _step(self) -> None:
        if len(self.videos) > 1:
            self._step_cameras()
            return
        frame = self.videos[0].latest(timeout=self.pacing.frame_wait_s())
        self._drain_twists()
        now = time.monotonic()
        if not self._link_ready(now):
            return
        if frame is not None and frame.arrival_time < self._clock_reset_at:
            self.frames_before_clock_reset += 1   # its capture time is on the old clock
            frame = None
        if frame is None:
            self._coast_if_video_gap(now)
            self._periodic(now)
            return
        self._frame(frame, 0, now)
        self._periodic(now)

    def _link_ready(self, now: float) -> bool:
        """Whether the core may run: while it waits for the link, the autopilot's heartbeat and
        clock end the wait (no estimate without the autopilot's clock to stamp it)."""
        if self.core.state != WAITING:
            return True
        assert self.link is not None   # start() opened it before the estimator thread
        if not self.link.connected or self.link.vehicle_time_us() is None:
            self._periodic(now)
            return False
        self._on_events(self.core.link_ready("autopilot heartbeat and time sync"))
        return True

    def _step_cameras(self) -> None:
        """:meth:`_step` with several cameras: the newest frame of each, fused in capture order
        (a frame captured before the last one fused is counted late by the core)."""
        first = self.videos[0].latest(timeout=0.005)
        frames = [(first, 0)] if first is not None else []
        frames += [(f, k) for k, src in enumerate(self.videos[1:], 1) if (f := src.latest(timeout=0.0)) is not None]
        if not frames:
            time.sleep(0.002)
        self._drain_twists()
        now = time.monotonic()
        if not self._link_ready(now):
            return
        fresh = [(f, k) for f, k in frames if f.arrival_time >= self._clock_reset_at]
        self.frames_before_clock_reset += len(frames) - len(fresh)   # their capture times are on the old clock
        if not fresh:
            self._coast_if_video_gap(now)
        order = sorted(fresh, key=lambda fk: (fk[0].capture_time_us, fk[1]))
        for i, (f, k) in enumerate(order):
            # cameras that capture together: one estimate, after the last of their frames
            follows = i + 1 < len(order) and order[i + 1][0].capture_time_us == f.capture_time_us
            self._frame(f, k, now, same_time_follows=follows)
        self._periodic(now)

    def _frame(self, frame, k: int, now: float, same_time_follows: bool = False) -> None:
        """One frame of camera ``k``: the core, the estimate out (none when ``same_time_follows``:
        a frame of another camera with the same capture time follows), the audit."""
        self.pacing.frame(now)
        t_taken = time.perf_counter()
        if self.recorder is not None:
            self.recorder.frame(frame)
        res = self.core.process_frame(frame.image, frame.capture_time_us, frame.seq, camera=k,
                                      same_time_follows=same_time_follows)
        self._on_events(res.events)
        if self.core.frame_size_error and self.core.frame_size_error not in self.errors:
            self._error(f"video: {self.core.frame_size_error}")
        if self.recorder is not None:
            if res.estimate is not None:
                self.recorder.estimate(res.seq, res.estimate)
            self.recorder.detections(res)
        self._send(res, t_taken, arrival=frame.arrival_time)
        if self.audit_feed is not None:
            self.audit_feed.feed(res, self.core)
        self.core.search_new_tags(frame.image, k)   # the periodic full-frame search, off the estimate's latency
        self.detect_ms.append(res.timing_ms.get("detect", 0.0))
        del self.detect_ms[:-2000]

    def _coast_if_video_gap(self, now: float) -> None:
        """No frame for a while: keep the autopilot fed with forecasts on the twists.

        ArduPilot calls vision unhealthy after 300 ms without a sample and PX4 stops fusing it
        after 400 ms, so the first forecast goes out once a frame is clearly overdue (2.5 frame
        intervals, 50-150 ms: ``gcs.pacing``) and then at ``COAST_RATE_HZ``. A forecast is valid at the vehicle's "now" less the
        pipeline's usual latency (so ArduPilot's constant VISO_DELAY_MS fits it as it fits
        the frame estimates) and is judged on that clock: with telemetry stopped too, the
        state still goes to lost after ``filter.max_coast_s``. A vehicle that fell silent (it
        may be rebooting: a forecast on the clock it had would reach it as it comes back) gets
        none: the link withholds every estimate to it (link.mavlink ``tx_vehicle_silent``)."""
        if now < self.pacing.coast_due_at():
            return
        vnow = self.link.vehicle_time_us() if self.link is not None else None
        if vnow is None:
            return
        lat_us = int(np.median(self.latencies_ms[-30:]) * 1e3) if self.latencies_ms else 0
        t = vnow - lat_us
        self.pacing.last_coast_at = now
        res = self.core.coast(t)
        if res is not None:
            if self.recorder is not None:
                self.recorder.coast(t)
            self._on_events(res.events)
            self._send(res, time.perf_counter())

    def _send(self, res, t_taken: float, arrival: float | None = None) -> None:
        assert self.link is not None   # start() opened it before the estimator thread
        sent_before = self.sent  # the pose's `sent`: went to the autopilot (not only estimated)
        if res.estimate is not None:
            vnow = self.link.vehicle_time_us()
            if vnow is None:
                self.not_sent["no_clock"] += 1
            else:
                age_ms = (vnow - res.estimate.time_us) * 1e-3
                if age_ms > self.cfg.filter.max_age_ms:
                    self.not_sent["too_old"] += 1
                elif self.max_vision_hz and time.monotonic() - self._last_vision_at < 0.9 / self.max_vision_hz:
                    self.not_sent["link_budget"] += 1   # the telemetry radio would queue it
                else:
                    # The filter's state is the pose alone: no velocity of its own to send as
                    # VISION_SPEED_ESTIMATE (echoing the autopilot's would be circular).
                    self._last_vision_at = time.monotonic()
                    self.link.send_vision(res.estimate, odometry=self.send_odometry,
                                          max_age_ms=self.cfg.filter.max_age_ms)  # checked again on the wire
                    self.sent += 1
                    self.latencies_ms.append(age_ms)
                    self.proc_ms.append((time.perf_counter() - t_taken) * 1e3)
                    if arrival is not None:  # decoded frame available -> estimate sent
                        self.pipeline_ms.append((time.monotonic() - arrival) * 1e3)
                    del self.latencies_ms[:-2000], self.proc_ms[:-2000], self.pipeline_ms[:-2000]
        elif res.state == LOST:
            self.not_sent["lost"] += 1
        self._publish_result(res, sent=self.sent > sent_before)

    def _periodic(self, now: float) -> None:
        if now - self._last_wait_log >= WAIT_LOG_S:
            self._last_wait_log = now
            waits = self.waiting_for()
            if waits:
                log.info("%s: waiting for %s", self.core.state, "; ".join(waits))
        for k, src in enumerate(self.videos):
            err = getattr(src, "video_error", None)  # data arrives but does not decode (link.video logs it)
            kind = None if err is None else err.split(":")[0]
            if kind is not None and kind != self._video_error_kinds.get(k):
                name = f" (camera {self.cameras[k][0]})" if len(self.videos) > 1 else ""
                self._error(f"video{name}: {err}", quiet=True)
            self._video_error_kinds[k] = kind
        if self.bus is not None and (now - self._last_status > 1.0 or self._state_published != self.core.state):
            self._last_status = now
            self._state_published = self.core.state
            self._publish("status", self.status())
        if self.recorder is not None and now - self._last_record_status >= 1.0:
            self._last_record_status = now
            self.recorder.status(self.status())

    def _on_events(self, events: Sequence[StateChange]) -> None:
        """Log each StateChange and tell the autopilot's GCS (the link splits a long text in chunks)."""
        for hook in self.event_hooks:
            hook(events)
        for ev in events:
            log.info("state %s", ev)
            sev = {LOST: SEV_CRITICAL, COASTING: SEV_WARNING, TRACKING: SEV_INFO}.get(ev.new, SEV_NOTICE)
            try:
                assert self.link is not None
                self.link.send_statustext(f"TagNav {ev}", sev)
            except Exception as exc:  # pragma: no cover
                self._error(f"statustext: {exc}")

    def _error(self, msg: str, quiet: bool = False) -> None:
        if not quiet:
            log.warning(msg)
        if not self.errors or self.errors[-1] != msg:
            self.errors = (self.errors + [msg])[-20:]

    def run_forever(self, stop_event: threading.Event) -> None:
        while not stop_event.is_set() and not self._stop.is_set():
            stop_event.wait(0.2)

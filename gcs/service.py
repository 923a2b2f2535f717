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
from dataclasses import dataclass

import numpy as np

from estimator.core import COASTING, INITIALIZING, LOST, TRACKING, WAITING
from estimator.types import ImuSample
from gcs.assembly import build_audit, build_core, core_values, load_cameras, load_map, open_recorder
from gcs.config import bus_config
from gcs.recording import recorder_video
from link.mavlink import MAVLINK2_OVERHEAD, SIGNATURE_LEN, payload_bytes

log = logging.getLogger("tagnav.service")

#: HIGHRES_IMU rate requested for the imu propagation when mavlink.imu_rate_hz is 0.
IMU_RATE_HZ = 200.0

# MAVLink STATUSTEXT severities
SEV_CRITICAL, SEV_WARNING, SEV_NOTICE, SEV_INFO = 2, 4, 5, 6
WAIT_LOG_S = 5.0         # while not sending vision, say what is missing this often
COAST_RATE_HZ = 25.0      # forecasts during a video gap (>= 20 Hz: PX4 wants samples < 200 ms apart)
IDLE_WAIT_S = 0.01        # the estimator thread's wait for a frame when a forecast is due or cannot go out
IDLE_WAIT_MAX_S = 0.05    # ... and at most, so status and stop are seen


@dataclass(frozen=True)
class _ClockReset:
    """Marker in the twist queue: the vehicle clock was reset (epoch, why, monotonic time)."""
    epoch: int
    reason: str
    at: float


# MAVLink 2 frame sizes for the link budget: header 10 + checksum 2 (+ 13 when signed) +
# payload (common.xml, extensions included; pymavlink's unpacker sizes, from link.mavlink).
PAYLOAD_BYTES = {n: payload_bytes(n) for n in ("VISION_POSITION_ESTIMATE", "ODOMETRY", "ATTITUDE", "LOCAL_POSITION_NED",
                                               "HIGHRES_IMU", "TIMESYNC", "HEARTBEAT", "STATUSTEXT")}
UPLINK_SHARE, DOWNLINK_SHARE = 0.5, 0.6   # of a radio's capacity: room for retries, parameters, a GCS


def link_budget(kbit_s: float, rates: dict[str, float], odometry: bool, signed: bool):
    """Requested stream rates and vision output that fit a telemetry radio of ``kbit_s``.

    Returns (rates, max_vision_hz, odometry): the streams scaled down together to use at most
    ``UPLINK_SHARE`` of the link, and the estimates limited to ``DOWNLINK_SHARE`` after the
    heartbeat, TIMESYNC (PX4 asks at 10 Hz; ours) and STATUSTEXT (<= 1/s); ODOMETRY is dropped
    first when both would fall below 15 Hz. ``kbit_s`` 0: no limit."""
    if not kbit_s:
        return dict(rates), 0.0, odometry
    cap = kbit_s * 1000.0 / 8.0
    frame = {k: v + MAVLINK2_OVERHEAD + (SIGNATURE_LEN if signed else 0) for k, v in PAYLOAD_BYTES.items()}
    up = sum(r * frame[k] for k, r in rates.items())
    scale = min(1.0, UPLINK_SHARE * cap / up) if up > 0 else 1.0
    fitted = {k: r * scale for k, r in rates.items()}
    fixed = frame["HEARTBEAT"] + 12.0 * frame["TIMESYNC"] + frame["STATUSTEXT"]
    room = max(0.0, DOWNLINK_SHARE * cap - fixed)
    per = frame["VISION_POSITION_ESTIMATE"] + (frame["ODOMETRY"] if odometry else 0)
    if odometry and room / per < 15.0:
        odometry, per = False, frame["VISION_POSITION_ESTIMATE"]
    return fitted, room / per, odometry


class Service:
    """``tagnav run``: start(), then stop() (or run_forever())."""

    def __init__(self, cfg, recorder=None):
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
        self._audit_q: queue.Queue | None = None if self.audit is None else queue.Queue(maxsize=300)
        if cfg.audit.enabled and many:
            log.info("live tag audit off: it runs with one camera (%d configured)", len(cfg.cameras))
        self.audit_dropped = 0
        self._audit_pending: list = []          # segments of the frames left out since the last fed
        self._audit_last: tuple | None = None   # (time s, ids looking moved) of the last frame fed
        self.step_failures = 0
        self._last_failure = ""
        self._twists: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._audit_thread: threading.Thread | None = None
        self.link = None
        self.video = None     # the first camera's source
        self.videos: list = []   # one per camera, in the order of self.cameras
        self._video_error_kinds: dict[int, str | None] = {}
        self.bus = None
        self.ros2 = None  # link.ros2.Ros2Publisher with bus.ros2 set
        self._ros2_wait: dict[int, dict | None] = {}   # usec -> pose handed to the link (None: it left first)
        self._ros2_lock = threading.Lock()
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
        self._state_published = None
        self._last_frame_at = time.monotonic()
        self._last_coast_at = 0.0
        self._frame_interval_s = 1.0 / 30.0   # running estimate of the time between frames
        self._last_wait_log = time.monotonic()
        self._clock_reset_at = float("-inf")    # monotonic time of the last vehicle clock reset
        self.clock_resets = 0
        self.frames_before_clock_reset = 0

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> None:
        from link.mavlink import MavlinkLink
        from link.video import VideoSource

        c = self.cfg
        rates = {"ATTITUDE": c.mavlink.attitude_rate_hz, "LOCAL_POSITION_NED": c.mavlink.local_position_rate_hz}
        use_imu = c.filter.propagation == "imu"
        if c.mavlink.imu_rate_hz > 0 or use_imu:   # the imu propagation needs 100-200 Hz
            rates["HIGHRES_IMU"] = c.mavlink.imu_rate_hz or IMU_RATE_HZ
        key = c.resolve(c.mavlink.signing_key_file)
        rates, self.max_vision_hz, self.send_odometry = link_budget(c.mavlink.link_kbit_s, rates,
                                                                    c.mavlink.send_odometry, key is not None)
        if c.mavlink.link_kbit_s:
            log.info("telemetry link %.1f kbit/s: streams requested at %s, estimates at most %.1f Hz%s",
                     c.mavlink.link_kbit_s, ", ".join(f"{k} {r:.0f} Hz" for k, r in rates.items()),
                     self.max_vision_hz, "" if self.send_odometry or not c.mavlink.send_odometry
                     else " (no ODOMETRY: it does not fit)")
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
        if c.mavlink.origin_lat_deg is not None:
            self.link.set_origin(c.mavlink.origin_lat_deg, c.mavlink.origin_lon_deg, c.mavlink.origin_alt_m)
        if c.bus.enabled:
            self._start_bus()
        for e in c.cameras:
            v = e.video
            src = VideoSource(v.source, timestamps=v.timestamps, latency_ms=v.latency_ms,
                              clock=self.link, max_image_pixels=v.max_image_pixels,
                              on_access_unit=getattr(self.recorder, "access_unit", None),  # MCAP keeps the H.264
                              **self._video_bus(v.source))
            self.videos.append(src)
            src.start()
        self.video = self.videos[0]
        self._thread = threading.Thread(target=self._loop, name="tagnav-estimator", daemon=True)
        self._thread.start()
        if self.audit is not None:
            self._audit_thread = threading.Thread(target=self._audit_loop, name="tagnav-audit", daemon=True)
            self._audit_thread.start()
        log.info("service started: video %s, mavlink %s, filter %s, map %s (%d tags)",
                 ", ".join(f"{e.name} {e.video.source}" for e in c.cameras) if len(c.cameras) > 1 else c.video.source,
                 c.mavlink.url, c.filter.mode, self.cfg.map.file, len(self.tagmap))

    def _bus_config(self):
        return bus_config(vars(self.cfg.bus), self.cfg.resolve)

    def _video_bus(self, source: str | None = None) -> dict:
        """A ``zenoh:`` video source subscribes on the service's bus session, or on one opened from ``[bus]``."""
        if not (source or self.cfg.video.source).startswith("zenoh:"):
            return {}
        if self.bus is not None:
            return dict(bus=self.bus)
        return dict(bus_config=self._bus_config(), vehicle_id=self.cfg.service.vehicle_id)

    def _start_bus(self) -> None:
        from link.bus import Bus

        try:
            self.bus = Bus(self._bus_config(), self.cfg.service.vehicle_id)
            self.bus.serve("status", self.status)
            self.bus.serve("map", self._map_payload)
            self.bus.liveliness_token("service")
            self.bus.guard(on_impostor=self._error)  # another session answering for us: logged once, in the status
            log.info("bus: Zenoh session id %s (consumers check query replies against it, docs/bus.md)", self.bus.zid)
        except Exception as exc:  # the bus is an output; the vehicle still gets its vision
            self._error(f"bus: cannot open Zenoh session ({exc}); continuing without the bus")
            self.bus = None
            return
        b = self.cfg.bus
        if b.ros2:
            from link.ros2 import Ros2Publisher

            try:
                self.ros2 = Ros2Publisher(self.bus, b.ros2, b.ros2_keys, namespace=b.ros2_namespace or "",
                                          domain_id=b.ros2_domain_id, frame_id=b.ros2_frame_id,
                                          child_frame_id=b.ros2_child_frame_id)
            except Exception as exc:  # the JSON bus stays up
                self._error(f"bus: ROS 2 publisher: {exc}; continuing with JSON only")
                return
            log.info("bus: ROS 2 %s on %s", ", ".join(b.ros2),
                     ", ".join(k for ks in self.ros2.info()["keys"].values() for k in ks))

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        deadline = time.monotonic() + timeout
        for th in (self._thread, self._audit_thread):
            if th is not None:
                th.join(max(0.1, deadline - time.monotonic()))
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
        frame = self.video.latest(timeout=self._frame_wait_s())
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
        if self._last_frame_at is not None and 0.0 < now - self._last_frame_at < 0.5:
            self._frame_interval_s += 0.05 * (now - self._last_frame_at - self._frame_interval_s)
        self._last_frame_at = now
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
        if self._audit_q is not None:
            self._feed_audit(res)
        self.core.search_new_tags(frame.image, k)   # the periodic full-frame search, off the estimate's latency
        self.detect_ms.append(res.timing_ms.get("detect", 0.0))
        del self.detect_ms[:-2000]

    def _feed_audit(self, res) -> None:
        """Hand a tracking or coasting frame to the audit, at most audit.rate_hz a second: a frame
        left out passes its prediction segments on to the next one fed, so the segments still
        span the time between the frames the audit gets. Always fed: a frame with stale
        telemetry and one where a tag starts looking moved (both restart the audit's window)."""
        if res.state not in (TRACKING, COASTING):
            self._audit_pending = []    # the next frame fed starts a new window (a gap), as it should
            return
        t_s = res.capture_time_us * 1e-6
        segments = self._audit_pending + list(self.core.last_segments)
        moved = self.core.tags_looking_moved()
        last = self._audit_last
        if (last is not None and not res.stale_telemetry and 0.0 <= t_s - last[0] < 0.75 / self.cfg.audit.rate_hz
                and set(moved) <= last[1]):
            self._audit_pending = segments
            return
        self._audit_pending = []
        self._audit_last = (t_s, set(moved))
        try:  # stale telemetry: the twists are not the motion, so the audit starts a new window
            self._audit_q.put_nowait((t_s, segments, res.known, res.stale_telemetry, moved))
        except queue.Full:  # the audit is behind: it skips frames, the vision feed does not wait
            self.audit_dropped += 1

    def _coast_due_at(self) -> float:
        """When the next forecast is due (monotonic s): 2.5 frame intervals (50-150 ms) after the
        last frame, and at most COAST_RATE_HZ. 150 ms keeps the first forecast inside both
        autopilots' 200-300 ms vision timeouts, and lets a 15 Hz camera's late frame (2.5 x 67 ms)
        arrive before the state flips to coasting and back."""
        gap_s = min(0.15, max(0.05, 2.5 * self._frame_interval_s))
        return max(self._last_frame_at + gap_s, self._last_coast_at + 1.0 / COAST_RATE_HZ)

    def _frame_wait_s(self) -> float:
        """How long the estimator thread waits for a frame: until a forecast would be due
        (:meth:`_coast_if_video_gap`), at most IDLE_WAIT_MAX_S; IDLE_WAIT_S when one is due
        already (or cannot go out). A frame ends the wait at once, so while frames flow the
        thread wakes once a frame, not every IDLE_WAIT_S."""
        wait = self._coast_due_at() - time.monotonic()
        return IDLE_WAIT_S if wait < 1e-3 else min(IDLE_WAIT_MAX_S, wait)

    def _coast_if_video_gap(self, now: float) -> None:
        """No frame for a while: keep the autopilot fed with forecasts on the twists.

        Both autopilots call vision unhealthy after 200-300 ms without a sample, so the first
        forecast goes out once a frame is clearly overdue (2.5 frame intervals, 50-150 ms) and
        then at ``COAST_RATE_HZ``. A forecast is valid at the vehicle's "now" less the
        pipeline's usual latency (so ArduPilot's constant VISO_DELAY_MS fits it as it fits
        the frame estimates) and is judged on that clock: with telemetry stopped too, the
        state still goes to lost after ``filter.max_coast_s``. A vehicle that fell silent (it
        may be rebooting: a forecast on the clock it had would reach it as it comes back) gets
        none: the link withholds every estimate to it (link.mavlink ``tx_vehicle_silent``)."""
        if now < self._coast_due_at():
            return
        vnow = self.link.vehicle_time_us() if self.link is not None else None
        if vnow is None:
            return
        lat_us = int(np.median(self.latencies_ms[-30:]) * 1e3) if self.latencies_ms else 0
        t = vnow - lat_us
        self._last_coast_at = now
        res = self.core.coast(t)
        if res is not None:
            if self.recorder is not None:
                self.recorder.coast(t)
            self._on_events(res.events)
            self._send(res, time.perf_counter())

    def _send(self, res, t_taken: float, arrival: float | None = None) -> None:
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
        if self.bus is not None:
            if res.pose is not None:
                payload = dict(self._pose_payload(res), sent=self.sent > sent_before)
                self._publish("pose", payload)
                if self.ros2 is not None:
                    if payload["sent"]:   # published once the link sent it (its last checks may drop it)
                        self._ros2_after_link(payload, int(res.estimate.time_us))
                    else:
                        self._publish_ros2(payload)
            if self.cfg.bus.publish_detections and res.seq >= 0:
                self._publish("detections", dict(time_us=res.capture_time_us, frame_seq=res.seq,
                                                 detections=res.detections))

    def _audit_loop(self) -> None:
        """The live tag audit, in its own thread (a run takes ~0.3 s every audit.every_s)."""
        while not self._stop.is_set():
            try:
                t_s, segments, dets, stale, looking_moved = self._audit_q.get(timeout=0.2)
            except queue.Empty:
                continue
            if stale:
                self.audit.frames.clear()
                continue
            try:
                payload = self.audit.add_frame(t_s, segments, dets, looking_moved)
            except Exception as exc:  # survive and say so
                self._error(f"audit: {type(exc).__name__}: {exc}")
                continue
            if payload is not None:
                if payload.get("moved"):
                    log.warning("audit at t = %.1f s: tag(s) %s look moved", t_s, payload["moved"])
                if self.bus is not None:
                    self._publish("audit", payload)

    def waiting_for(self) -> list[str]:
        """What the service still waits for before it can send vision (empty when it sends)."""
        if self.core.state in (TRACKING, COASTING):
            return []
        out = []
        if self.link is None or not self.link.connected:
            out.append(f"an autopilot heartbeat on {self.cfg.mavlink.url}")
        elif self.link.vehicle_time_us() is None:
            out.append("time sync with the vehicle (TIMESYNC answers)")
        decoded = False
        for e, src in zip(self.cfg.cameras, self.videos or [None]):
            vc = src.counters() if src is not None else {}
            decoded |= bool(vc.get("decoded"))
            if not vc.get("decoded"):
                out.append(f"video on {e.video.source}" + (f" (camera {e.name})" if len(self.cfg.cameras) > 1 else "")
                           + (f" ({vc['video_error']})" if vc.get("video_error") else ""))
        if decoded and self.core.state == INITIALIZING:
            out.append(f"a frame with {self.cfg.filter.init_min_tags} known tag(s) of the map in view")
        elif decoded and self.core.state == LOST:
            out.append("tags in view to re-initialise")
        return out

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

    def _on_events(self, events) -> None:
        """Log each StateChange and tell the autopilot's GCS (the link splits a long text in chunks)."""
        for ev in events:
            log.info("state %s", ev)
            sev = {LOST: SEV_CRITICAL, COASTING: SEV_WARNING, TRACKING: SEV_INFO}.get(ev.new, SEV_NOTICE)
            try:
                self.link.send_statustext(f"TagNav {ev}", sev)
            except Exception as exc:  # pragma: no cover
                self._error(f"statustext: {exc}")

    def _publish(self, topic: str, payload: dict) -> None:
        try:
            self.bus.publish(topic, payload)
        except Exception as exc:
            self._error(f"bus publish {topic}: {exc}")

    def _ros2_after_link(self, pose: dict, usec: int) -> None:
        """A pose handed to the link reaches ROS 2 once the link sent its estimate (:meth:`_on_link_sent`)."""
        dropped = 0
        with self._ros2_lock:
            left = usec in self._ros2_wait and self._ros2_wait.pop(usec) is None
            if not left:
                self._ros2_wait[usec] = pose
            while len(self._ros2_wait) > 64:   # the link's last checks dropped these: never published
                dropped += self._ros2_wait.pop(next(iter(self._ros2_wait))) is not None
        self.ros2.counters["withheld"] += dropped
        if left:
            self._publish_ros2(pose)

    def _on_link_sent(self, est) -> None:
        """The link's on_sent (its I/O thread): the estimate left for the autopilot, so ROS 2 gets its pose."""
        if self.ros2 is None:
            return
        with self._ros2_lock:
            pose = self._ros2_wait.pop(int(est.time_us), None)
            if pose is None:   # it left before the pose was made
                self._ros2_wait[int(est.time_us)] = None
        if pose is not None:
            self._publish_ros2(pose)

    def _publish_ros2(self, pose: dict) -> None:
        """The pose as ROS 2 messages, stamped with the capture time on the clock of
        ``bus.ros2_stamp`` (``unix``: the vehicle clock mapped through this host's now)."""
        t_us = pose["time_us"]
        if self.cfg.bus.ros2_stamp == "vehicle":
            stamp_ns = int(t_us) * 1000
        else:
            vnow = self.link.vehicle_time_us() if self.link is not None else None
            stamp_ns = None if vnow is None else time.time_ns() - (int(vnow) - int(t_us)) * 1000
        try:
            self.ros2.publish(pose, stamp_ns)
        except Exception as exc:
            self.ros2.counters["errors"] += 1
            self._error(f"bus publish ROS 2 pose: {exc}")

    def _error(self, msg: str, quiet: bool = False) -> None:
        if not quiet:
            log.warning(msg)
        if not self.errors or self.errors[-1] != msg:
            self.errors = (self.errors + [msg])[-20:]

    # ---------------------------------------------------------------- outputs
    def _pose_payload(self, res) -> dict:
        p = res.pose
        return dict(time_us=res.capture_time_us, frame_seq=res.seq, state=res.state,
                    reset_counter=self.core.reset_counter,
                    position_map=np.asarray(p["position_map"]).tolist(),
                    position_ned=np.asarray(p["position_ned"]).tolist(),
                    rpy_ned=np.asarray(p["rpy_ned"]).tolist(),
                    q_ned=np.asarray(p["q_ned"]).tolist(),
                    covariance_ned=np.asarray(p["cov_xyz_rpy_ned"]).tolist(),
                    sent=res.estimate is not None,
                    tags_used=[d["id"] for d in res.detections if d["used"]])

    def _map_payload(self) -> dict:
        return dict(family=self.tagmap.family, tags=[
            dict(id=t.id, size=t.size, T_it=np.asarray(t.T_it).tolist(), Sigma=np.asarray(t.Sigma).tolist())
            for t in self.tagmap.tags.values()])

    def status(self) -> dict:
        """What the service is doing, for the bus, logs and tests."""
        lat = np.array(self.latencies_ms[-300:]) if self.latencies_ms else None
        return dict(
            state=self.core.state, waiting_for=self.waiting_for(), reset_counter=self.core.reset_counter,
            mode=self.cfg.filter.mode,
            uptime_s=round(time.monotonic() - self.started, 3), link_connected=bool(self.link and self.link.connected),
            estimates_sent=self.sent, estimates_not_sent=dict(self.not_sent), core=dict(self.core.counters),
            # the least latency: what ArduPilot's jitter correction anchors on (VISO_DELAY_MS, docs/setup-ardupilot.md)
            latency_ms_min=None if lat is None else float(lat.min()),
            latency_ms_p50=None if lat is None else float(np.percentile(lat, 50)),
            latency_ms_p95=None if lat is None else float(np.percentile(lat, 95)),
            video=self.video.counters() if self.video else None, video_state=getattr(self.video, "state", None),
            cameras=[dict(name=ch.name, source=e.video.source, core=dict(ch.counters),
                          video=self.videos[k].counters() if k < len(self.videos) else None,
                          errors=[ch.frame_size_error] if ch.frame_size_error else [])
                     for k, (ch, e) in enumerate(zip(self.core.channels, self.cfg.cameras))],
            mavlink=self.link.counters() if self.link else None,
            tags_looking_moved=sorted(set(self.core.tags_looking_moved()) | set(self.audit.moved if self.audit else [])),
            audit=None if self.audit is None else dict(runs=self.audit.n_runs, failed=self.audit.n_failed,
                                                      restarts=self.audit.n_restarts, gaps=self.audit.n_gaps,
                                                      frames_skipped=self.audit_dropped, moved=self.audit.moved),
            clock_resets=self.clock_resets, frames_before_clock_reset=self.frames_before_clock_reset,
            errors=list(self.errors[-5:]), step_failures=self.step_failures,
            bus=self.bus.info() if self.bus is not None else None,
            ros2=self.ros2.info() if self.ros2 is not None else None,
        )

    def run_forever(self, stop_event: threading.Event) -> None:
        while not stop_event.is_set() and not self._stop.is_set():
            stop_event.wait(0.2)

"""The per-frame estimation core: twist buffer, state machine, TIE-EKF. One per vehicle.

It is deterministic and free of threads, sockets and files: the live service (gcs/service.py)
feeds it twists and frames in arrival order, ``tagnav replay`` feeds it the same events
from a recording, and both get the same estimates.

A vehicle with several cameras has one core and one filter: each frame names the camera
that took it (:class:`CameraChannel`: calibration, mount T_cv, its own detection state and
counters) and updates the filter through that camera's model. Frames are fused in capture
order; one older than the last fused frame cannot be used (the filter keeps no past states)
and is counted late for its camera.

States (docs/service.md): waiting_for_link -> initializing -> tracking <-> coasting -> lost
-> initializing (re-initialised with reset_counter + 1). Every change is a
:class:`StateChange` in the result that made it; only the core changes its state (a caller
asks, :meth:`EstimatorCore.wait_for_link`, :meth:`EstimatorCore.link_ready`, :meth:`EstimatorCore.reset`).

The core's parts, each with one job: :mod:`estimator.tracking` (where to look for the tags in
a frame: each camera's channel, ROI and direct tracking), :mod:`estimator.propagator` (the
motion between frames: the buffered twists or IMU samples, the prediction and the forecast),
the filter (:mod:`estimator.filter`); the core itself admits each frame, initialises, fuses
the measurements and runs the state machine.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from estimator.filter import FilterConfig, TagEKF
from estimator.imu import ImuNoise
from estimator.init import init_from_pnp
from estimator.outputs import pose_outputs
from estimator.propagator import Propagator
from estimator.tracking import TRACK_BORDER_PX, CameraChannel, TagTracker
from estimator.types import ImuSample, Twist, VisionEstimate

__all__ = ["COASTING", "INITIALIZING", "LOST", "SEEING_US", "STATES", "TRACKING", "TRACK_BORDER_PX", "WAITING",
           "CameraChannel", "EstimatorCore", "FrameResult", "State", "StateChange"]


class State(StrEnum):
    """The core's state; its value is the name the status, logs and STATUSTEXT show."""

    WAITING = "waiting_for_link"
    INITIALIZING = "initializing"
    TRACKING = "tracking"
    COASTING = "coasting"
    LOST = "lost"


WAITING, INITIALIZING, TRACKING, COASTING, LOST = State
STATES = tuple(State)


@dataclass(frozen=True)
class StateChange:
    """One change of the core's state and why; ``str()`` is the line logs and STATUSTEXT carry
    (``"tracking -> coasting: no known tag accepted in view"``)."""

    old: State
    new: State
    why: str = ""

    def __str__(self) -> str:
        return f"{self.old} -> {self.new}" + (f": {self.why}" if self.why else "")


@dataclass
class FrameResult:
    """What one frame produced."""

    seq: int
    capture_time_us: int
    state: State
    estimate: VisionEstimate | None      # None: nothing trustworthy to send
    pose: dict | None                     # pose_outputs() of the filter after this frame
    detections: list                      # [{id, corners, used, gated, nis}]
    n_unknown: int = 0
    stale_telemetry: bool = False
    events: list[StateChange] = field(default_factory=list)   # for STATUSTEXT and logs
    timing_ms: dict = field(default_factory=dict)
    known: list = field(default_factory=list)         # the known tags' detections (ideal pixels)


#: How long a camera's last frame with a tag accepted keeps the core tracking while another
#: camera's frames have none (a few frame periods: cameras take turns, none is required).
SEEING_US = 200_000


class EstimatorCore:
    """Twists + frames in, estimates out. One instance per vehicle.

    ``camera``, ``T_cv``: the (first) camera and its mount; ``extra_cameras``: (name, camera,
    T_cv) of the vehicle's other cameras, whose frames :meth:`process_frame` takes with
    ``camera=k`` (1, 2, ...; 0 is the first, named ``camera_name``). ``wait_for_link``: start in
    ``waiting_for_link`` (the live service, until the autopilot's clock is known:
    :meth:`link_ready`), else in ``initializing`` (a replay)."""

    def __init__(self, camera, tagmap, T_cv, T_ned_map, filter_cfg: dict, detector=None,
                 roi_tracking: bool = True, full_frame_every: int = 15, mount_sigma=(0.0, 0.0),
                 extra_cameras=(), camera_name: str = "camera", direct_tracking: bool = True,
                 wait_for_link: bool = False):
        self.camera = camera
        self.tagmap = tagmap
        self.T_cv = np.asarray(T_cv, dtype=float)
        self.channels = [CameraChannel(camera_name, camera, self.T_cv)] + [
            CameraChannel(str(n), c, np.asarray(T, dtype=float)) for n, c, T in extra_cameras]
        names = [ch.name for ch in self.channels]
        if len(set(names)) != len(names):
            raise ValueError(f"EstimatorCore: camera names must be unique, got {names}")
        self.T_ned_map = np.asarray(T_ned_map, dtype=float)
        self.cfg = dict(filter_cfg)
        mode = self.cfg["mode"]
        s_m, s_deg = (float(x) for x in mount_sigma)
        # The camera-mount calibration error as a consider state (Schmidt filter only).
        Sigma_mount = (np.diag([s_m ** 2] * 3 + [np.radians(s_deg) ** 2] * 3)
                       if mode == "schmidt" and (s_m > 0 or s_deg > 0) else None)
        self.fcfg = FilterConfig(mode=mode, sigma_px=self.cfg["sigma_px"], gate_prob=self.cfg["gate_prob"],
                                 gating=self.cfg["gating"], Sigma_mount=Sigma_mount,
                                 propagation=self.cfg.get("propagation", "twist"),
                                 velocity_bias_tau_s=self.cfg.get("velocity_bias_tau_s", 20.0),
                                 velocity_bias_sigma=self.cfg.get("velocity_bias_sigma", 1.0),
                                 R_ned_map=self.T_ned_map[:3, :3],
                                 imu=ImuNoise() if self.cfg.get("propagation") == "imu" else None)
        self.use_imu = self.fcfg.propagation == "imu"
        self.motion = Propagator(self.cfg, self.use_imu)
        self.filter = TagEKF(camera, tagmap, self.T_cv, self.fcfg, batch=1)
        self.last_segments: list = []
        self._confirm_pending = False   # initialised, not yet confirmed by a second frame
        self.frame_size_error: str | None = None
        self._last_channel: CameraChannel | None = None   # the camera of the last frame fused
        self.state: State = WAITING if wait_for_link else INITIALIZING
        self.reset_counter = 0
        self._initialised_once = False
        self.t_filter_us: int | None = None
        self._init_first_seen_us: int | None = None   # first frame with a known tag while not tracking
        self.last_tag_time_us: int | None = None
        self.last_seq: int | None = None
        self._last_estimate_us: int | None = None   # time of validity of the last frame estimate out
        self.counters = dict(frames=0, frames_late=0, frames_repeated=0, estimates=0, detections=0,
                             tags_used=0, tags_gated=0, tags_unknown=0, inits=0, resets=0, lost=0,
                             stale_predictions=0, diverged=0, coast_predictions=0,
                             detect_full=0, detect_boxes=0, detect_tracked=0, detect_full_after=0, clock_resets=0,
                             frames_wrong_size=0, init_refused=0, init_unconfirmed=0, same_time=0)
        self.tag_stats: dict[int, dict] = {}
        self.tracker = TagTracker(detector, tagmap, self.counters, roi_tracking, full_frame_every, direct_tracking)

    # ---------------------------------------------------------------- its parts, by their old names
    @property
    def twists(self):
        """The buffered twists (:attr:`motion`)."""
        return self.motion.twists

    @property
    def imu(self):
        """The buffered IMU samples (:attr:`motion`)."""
        return self.motion.imu

    @property
    def Sigma_w(self) -> np.ndarray:
        """The twists' process noise (:attr:`motion`)."""
        return self.motion.Sigma_w

    @property
    def detector(self):
        return self.tracker.detector

    @property
    def direct_tracking(self) -> bool:
        return self.tracker.direct_tracking

    @direct_tracking.setter
    def direct_tracking(self, on: bool) -> None:
        self.tracker.direct_tracking = bool(on)

    def _tracking(self) -> bool:
        return self.state in (TRACKING, COASTING)

    # ---------------------------------------------------------------- inputs
    def add_twist(self, tw: Twist) -> None:
        self.motion.add_twist(tw)

    def add_imu(self, s: ImuSample) -> None:
        """An IMU sample on the vehicle clock (``imu`` propagation; ignored by the others)."""
        self.motion.add_imu(s)

    def predicted_corners(self, ids, camera: int = 0, border: list | None = None):
        """Where the filter expects tags ``ids`` in the (distorted) image of camera ``camera``
        (:meth:`estimator.tracking.TagTracker.predicted_corners`)."""
        return self.tracker.predicted_corners(self.channels[camera], self.filter.T_vi[0], ids, border)

    def search_new_tags(self, image, camera: int = 0) -> int:
        """The periodic full-frame search of a tracking camera, after its frame's estimate is out
        (call it after :meth:`process_frame` with the same image; the service and the replay
        do): with direct tracking, the frame that is due for it is tracked like the others, and
        the known tags this search finds that the camera does not track yet are tracked from the
        next frame on. The full-frame search (6-8 ms at 856x480) stays off the estimate's
        latency. Returns how many tags it added; does nothing when no search is due."""
        return self.tracker.search_new_tags(image, self.channels[camera], self._tracking())

    def _set_state(self, new: State, events: list[StateChange], why: str = "") -> None:
        if new != self.state:
            events.append(StateChange(self.state, new, why))
            self.state = new

    def link_ready(self, why: str) -> list[StateChange]:
        """The autopilot's clock is known (``waiting_for_link`` -> ``initializing``); the events."""
        events: list[StateChange] = []
        if self.state == WAITING:
            self._set_state(INITIALIZING, events, why)
        return events

    def process_frame(self, image, capture_time_us: int, seq: int, detections=None, camera: int = 0,
                      same_time_follows: bool = False) -> FrameResult:
        """Predict to the capture time, detect (unless ``detections`` are given), update.
        ``camera``: which of the vehicle's cameras took the frame (index into ``channels``).

        One estimate per time of validity reaches the autopilot: a frame with the capture time
        of the last frame estimate (another camera's) gives none, and ``same_time_follows``
        (the caller holds another camera's frame of this capture time, fused next) holds this
        one's back for the next, which has both frames' tags. Counted ``same_time``."""
        t_start = time.perf_counter()
        events: list[StateChange] = []
        timing = {}
        k = int(camera)
        ch = self.channels[k]
        if not self._admit(image, capture_time_us, seq, k):
            return FrameResult(seq, capture_time_us, self.state, None, None, [], events=events)
        stale = False
        t_from = self.t_filter_us
        # tracking: initialised, so the filter has a time (else the frame initialises it)
        tracking = self._tracking() and t_from is not None
        if tracking and t_from is not None:  # predict first: the prediction also says where to look for the tags
            stale, self.last_segments = self.motion.predict(self.filter, t_from, capture_time_us)
            self.t_filter_us = capture_time_us
            if stale:
                self.counters["stale_predictions"] += 1
            timing["predict"] = (time.perf_counter() - t_start) * 1e3
        t1 = time.perf_counter()
        if detections is None:
            detections = self.tracker.detect(image, ch, self.filter.T_vi[0], self._tracking())
        timing["detect"] = (time.perf_counter() - t1) * 1e3
        self.counters["detections"] += len(detections)
        ch.counters["detections"] += len(detections)
        known = [d for d in detections if int(d.tag_id) in self.tagmap]
        n_unknown = len(detections) - len(known)
        self.counters["tags_unknown"] += n_unknown
        det_out = [dict(id=int(d.tag_id), corners=np.asarray(d.corners).round(3).tolist(), used=False,
                        gated=False, nis=None, known=int(d.tag_id) in self.tagmap) for d in detections]
        if not tracking:
            self._initialise(ch, capture_time_us, known, det_out, events)
        else:
            t2 = time.perf_counter()
            self._measure(ch, k, capture_time_us, known, det_out, events)
            timing["update"] = (time.perf_counter() - t2) * 1e3

        pose, estimate = self._output(self.filter, capture_time_us, events)
        if estimate is not None and (same_time_follows or capture_time_us == self._last_estimate_us):
            self.counters["same_time"] += 1
            estimate = None
        elif estimate is not None:
            self._last_estimate_us = capture_time_us
            self.counters["estimates"] += 1
        timing["total"] = (time.perf_counter() - t_start) * 1e3
        return FrameResult(seq, capture_time_us, self.state, estimate, pose, det_out, n_unknown, stale, events, timing,
                           known=known)

    def _count(self, ch: CameraChannel, key: str) -> None:
        self.counters[key] += 1
        ch.counters[key] += 1

    def _admit(self, image, capture_time_us: int, seq: int, k: int) -> bool:
        """Whether camera ``k``'s frame can be fused: of the camera's size (a calibration without
        an image size takes the stream's), not a repeat of its last, not older than the filter.
        A frame admitted is counted and becomes the camera's last."""
        ch = self.channels[k]
        if image is not None and image.shape[:2] != ch.frame_shape:
            try:  # a calibration without an image size takes the stream's; another size is refused
                cam = ch.camera.for_frame(image.shape[1], image.shape[0])
            except ValueError as exc:
                self._count(ch, "frames_wrong_size")
                # the service reports it (status errors, log)
                ch.frame_size_error = self.frame_size_error = (f"camera {ch.name}: {exc}" if k else str(exc))
                return False
            ch.camera = cam
            if k == 0:
                self.camera = self.filter.camera = cam
            ch.frame_shape = image.shape[:2]
            ch.frame_size_error = None
            self.frame_size_error = next((c.frame_size_error for c in self.channels if c.frame_size_error), None)
        if ch.last_seq is not None and seq == ch.last_seq:
            self._count(ch, "frames_repeated")
            return False
        if self.t_filter_us is not None and (capture_time_us < self.t_filter_us or (
                capture_time_us == self.t_filter_us and ch is self._last_channel)):
            # older than the filter: cannot be used causally (another camera's frame at the
            # same capture time can: the prediction between them is zero)
            self._count(ch, "frames_late")
            return False
        ch.last_seq = self.last_seq = seq
        self._last_channel = ch
        self._count(ch, "frames")
        return True

    def _initialise(self, ch: CameraChannel, capture_time_us: int, known: list, det_out: list[dict],
                    events: list[StateChange]) -> None:
        """Not tracking: initialise the filter by PnP from the frame's known tags, once there are
        ``init_min_tags`` of them or after ``init_wait_s`` with fewer."""
        self.last_segments = []
        if known and self._init_first_seen_us is None:
            self._init_first_seen_us = capture_time_us
        waited = 0.0 if self._init_first_seen_us is None else (capture_time_us - self._init_first_seen_us) * 1e-6
        if not (known and (len(known) >= self.cfg["init_min_tags"] or waited >= self.cfg["init_wait_s"])):
            return
        init = init_from_pnp(ch.camera, self.tagmap, ch.T_cv, [int(d.tag_id) for d in known],
                             np.stack([np.asarray(d.corners, dtype=float) for d in known]), self.fcfg,
                             reject_ambiguous=True)
        if init is None:
            self.counters["init_refused"] += 1   # no PnP, a failed test, or two poses that both fit
            return
        T_vi, P = init
        if self.use_imu:   # the IMU state starts at this frame (records its time)
            self.filter = TagEKF(self.camera, self.tagmap, self.T_cv, self.fcfg, batch=1)
            self.motion.predict_imu(self.filter, capture_time_us, None)
        self.filter.initialize(T_vi, P)
        self.t_filter_us = capture_time_us
        self.last_tag_time_us = ch.last_seen_us = capture_time_us
        self.counters["inits"] += 1
        if self._initialised_once:
            self.reset_counter += 1
            self.counters["resets"] += 1
        self._initialised_once = True
        self._confirm_pending = True   # no estimate is sent until a second frame agrees
        self._init_first_seen_us = None
        self._set_state(TRACKING, events, f"initialised from {len(known)} tag(s) by PnP"
                        + (f" (camera {ch.name})" if len(self.channels) > 1 else "")
                        + (f", reset_counter {self.reset_counter}" if self.reset_counter else ""))
        for d in det_out:
            d["used"] = d["known"]

    def _measure(self, ch: CameraChannel, k: int, capture_time_us: int, known: list, det_out: list[dict],
                 events: list[StateChange]) -> None:
        """Tracking: update the filter with the frame's known tags (gated), and the state with
        what they said: tracking while a tag is accepted (by this camera or, recently, another),
        else coasting; back to initialising when the frame after the initialisation accepts none."""
        n_used = 0
        if known:
            res = (self.filter.update_detections(known, camera=ch.camera, T_cv=ch.T_cv) if k
                   else self.filter.update_detections(known))
            used = np.asarray(res.used).reshape(-1)
            gated = np.asarray(res.gated).reshape(-1)
            nis = np.asarray(res.nis).reshape(-1)
            n_used = int(used.sum())
            self.counters["tags_used"] += n_used
            self.counters["tags_gated"] += int(gated.sum())
            ch.counters["tags_used"] += n_used
            ch.counters["tags_gated"] += int(gated.sum())
            by_id = {int(d.tag_id): j for j, d in enumerate(known)}
            for d in det_out:
                j = by_id.get(d["id"])
                if j is not None:
                    d.update(used=bool(used[j]), gated=bool(gated[j]), nis=float(nis[j]) if np.isfinite(nis[j]) else None)
                    st = self.tag_stats.setdefault(d["id"], dict(seen=0, gated=0, recent=[]))
                    st["seen"] += 1
                    st["gated"] += int(gated[j])
                    st["recent"] = (st["recent"] + [bool(gated[j])])[-30:]
        if self._confirm_pending and known:
            if n_used:
                self._confirm_pending = False   # a second frame agrees with the initial pose
            else:
                # every tag of the frame after the initialisation fails the gate: the
                # initial pose was wrong (a damaged frame, a misread id); start again
                self.counters["init_unconfirmed"] += 1
                self._set_state(INITIALIZING, events, "initial pose not confirmed by the next frame")
                return
        if n_used > 0:
            self.last_tag_time_us = ch.last_seen_us = capture_time_us
            self._set_state(TRACKING, events)
        elif n_used == 0 and not any(
                c is not ch and c.last_seen_us is not None and 0 <= capture_time_us - c.last_seen_us <= SEEING_US
                for c in self.channels):   # another camera that sees tags keeps it tracking
            self._set_state(COASTING, events, "no known tag accepted in view")

    def _output(self, flt: TagEKF, time_us: int, events: list[StateChange]):
        """Pose outputs of filter ``flt`` and the estimate to send, or (pose, None) when it is not
        trustworthy; (None, None) while not tracking."""
        if not self._tracking() or self.last_tag_time_us is None:
            return None, None
        pose = None
        estimate = None
        P = flt.P[0]
        if not (np.all(np.isfinite(P)) and np.all(np.isfinite(flt.T_vi[0]))):
            self.counters["diverged"] += 1
            self._lose(events, "filter diverged (non-finite state)")
            return None, None
        pose = pose_outputs(flt.T_vi[0], P, self.T_ned_map[:3, :3], self.T_ned_map[:3, 3])
        cov = np.asarray(pose["cov_xyz_rpy_ned"])
        sigma_pos = float(np.sqrt(np.max(np.diag(cov)[:3])))
        coast_s = (time_us - self.last_tag_time_us) * 1e-6
        if coast_s > self.cfg["max_coast_s"]:
            self._lose(events, f"coasting for {coast_s:.1f} s > filter.max_coast_s")
        elif self._confirm_pending:
            pass   # one frame is not enough evidence to send: pose published, no estimate
        elif sigma_pos > self.cfg["max_position_sigma_m"]:
            self._lose(events, f"position sigma {sigma_pos:.2f} m > filter.max_position_sigma_m")
        else:
            quality = int(np.clip(round(100 * (1 - sigma_pos / self.cfg["max_position_sigma_m"])), 0, 100))
            estimate = VisionEstimate(time_us=int(time_us),
                                      position_ned=np.asarray(pose["position_ned"], dtype=float),
                                      rpy=np.asarray(pose["rpy_ned"], dtype=float), covariance=cov,
                                      reset_counter=self.reset_counter, quality=quality)
        return pose, estimate

    def coast(self, time_us: int) -> FrameResult | None:
        """No frame for a while: the estimate at ``time_us`` predicted on the twists alone.

        A forecast, not a step: the filter stays at its last frame, so a frame captured
        before ``time_us`` that is still on its way is used as usual when it arrives, and a
        replay that skips the forecasts gets the same frame estimates. The covariance grows
        with the prediction (stale telemetry inflates it); after ``max_coast_s`` without a
        tag, judged at ``time_us`` (the caller's clock, so also when telemetry stops), the
        state goes to lost.
        """
        t_real = self.t_filter_us
        if not self._tracking() or t_real is None or time_us <= t_real:
            return None
        events: list[StateChange] = []
        key = (id(self.filter), t_real, self.counters["frames"], self.reset_counter)
        flt, stale = self.motion.forecast(self.filter, t_real, time_us, key)
        self.counters["coast_predictions"] += 1
        self._set_state(COASTING, events, "no video")
        pose, estimate = self._output(flt, time_us, events)
        self.counters["estimates"] += estimate is not None
        return FrameResult(-1, time_us, self.state, estimate, pose, [], 0, stale, events)

    def reset(self, why: str, to_state: State = INITIALIZING) -> list[StateChange]:
        """The vehicle's clock was reset (a reboot) or jumped: nothing of the old clock may
        reach the filter or the autopilot again. Drops the filter, the buffered twists and
        the last frame, and re-initialises from the next frames (reset_counter + 1 then).
        Returns the state-change events."""
        events: list[StateChange] = []
        self.motion.reset()
        self.t_filter_us = None
        self.last_seq = None
        self._last_estimate_us = None
        self.last_tag_time_us = None
        self._init_first_seen_us = None
        for ch in self.channels:
            ch.prev_ids, ch.last_seq, ch.last_seen_us = set(), None, None
            ch.full_pending = False
        self._last_channel = None
        self.last_segments = []
        self.counters["clock_resets"] += 1
        self._set_state(to_state, events, why)
        return events

    def _lose(self, events: list[StateChange], why: str) -> None:
        self.counters["lost"] += 1
        self._set_state(LOST, events, why)

    def tags_looking_moved(self, min_seen: int = 15, share: float = 0.5) -> list[int]:
        """Tags gated in more than ``share`` of their last (up to 30) sightings."""
        out = []
        for tid, st in self.tag_stats.items():
            r = st["recent"]
            if len(r) >= min_seen and sum(r) > share * len(r):
                out.append(tid)
        return sorted(out)

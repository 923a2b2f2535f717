"""The fake vehicle's cameras: what each one sees (the renderers), its encoders, and the loop
that streams the frames at their capture times, rendered live or pre-encoded.

Live, the camera loop renders and encodes every frame when it is due, and stamps it with
the clock it reads then: a frame the machine is late for is skipped, as a real camera
would, and a late frame is stamped late. Pre-encoded (``VehicleOptions.preencode``), the
whole flight's video is rendered and encoded before take-off (:mod:`link.fakevehicle.prerender`,
or read from its cache), and the loop only sends frame k at flight time k / rate, stamped
with that capture time: the flight no longer depends on the harness's CPU. The datagrams are
the ones the live path gives for the same images and times.
"""
from __future__ import annotations

import logging
import socket
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from link.fakevehicle.render import Renderer, image_size
from link.fakevehicle.scenario import in_intervals
from link.fakevehicle.streamer import CameraClock, EncodedPacket, H264Streamer

if TYPE_CHECKING:
    from link.fakevehicle.options import VehicleOptions
    from link.fakevehicle.scenario import Scenario

log = logging.getLogger("tagnav.fakevehicle")


def url_target(url: str, what: str) -> tuple[str, int]:
    """``udpout:HOST:PORT``, ``udpout://HOST:PORT`` or ``udp://HOST:PORT`` -> (HOST, PORT)."""
    rest = url.split("://", 1)[1] if "://" in url else url.split(":", 1)[1]
    host, _, port = rest.rpartition(":")
    if not port.isdigit() or not host:
        raise ValueError(f"fake vehicle {what} url {url!r}: expected SCHEME:HOST:PORT or SCHEME://HOST:PORT")
    return host, int(port)


def extra_video_url(scenario: Scenario, options: VehicleOptions, k: int) -> str:
    """Where the scenario's extra camera ``k`` (0-based in its [[cameras]]) streams to: its
    ``options.camera_videos`` entry, else the first camera's URL with the port + its offset."""
    c = scenario.extra_cameras[k]
    if c.name in options.camera_videos:
        return str(options.camera_videos[c.name])
    host, port = url_target(options.video_url, "video")
    return f"{options.video_url.split('://', 1)[0]}://{host}:{port + c.port_offset}"


@dataclass(frozen=True)
class PlannedFrame:
    """One frame of the camera grid: flight time, encoder segment (restarts by reboots), and
    ``dropped``: ``"fault"`` (a video dropout), ``"reboot"`` (a reboot's silence) or None."""

    t: float
    segment: int
    dropped: str | None = None


@dataclass
class PreEncodedVideo:
    """A flight's encoded video: ``packets[camera][frame]`` (empty for a dropped frame) and
    ``flush[camera][segment]`` (the encoder's last packets at each restart and at the end)."""

    key: str
    frames: list[PlannedFrame]
    packets: list[list[list[EncodedPacket]]]
    flush: list[list[list[EncodedPacket]]]
    render_ms: list[float]


class VehicleCamera:
    """The camera side of :class:`link.fakevehicle.vehicle.FakeVehicle` (a mixin: the vehicle
    owns the clocks, the lock and the flight's state these methods read)."""

    sc: Scenario
    opt: VehicleOptions
    duration: float
    camera_clock: CameraClock
    _cam_renderers: list[list[tuple[float, Renderer]]]
    _video_url: str
    _video_sock: socket.socket
    _extra_socks: list[socket.socket]
    streamer: H264Streamer | None
    extra_streamers: list[H264Streamer]
    video: PreEncodedVideo | None
    encoder_restarts: int
    reboot_plan: list[float]
    _t0: float | None
    _boot: float
    _clock_offset_us: int
    _silent_until: float
    _stop: threading.Event
    _lock: threading.Lock
    _stream_lock: threading.Lock
    frames_sent: int
    frames_sent_by_camera: dict[str, int]
    frames_dropped_by_fault: int
    frames_dropped_by_reboot: int
    frame_times: list[float]
    frame_sent_at: list[float]
    render_ms: list[float]

    def true_clock_us(self) -> int:  # pragma: no cover - the vehicle's
        raise NotImplementedError

    def vehicle_time_us(self) -> int:  # pragma: no cover - the vehicle's
        raise NotImplementedError

    def truth(self, t: float) -> dict[str, Any]:  # pragma: no cover - the vehicle's
        raise NotImplementedError

    def _publish(self, topic: str, payload: dict[str, Any]) -> None:  # pragma: no cover - the vehicle's
        raise NotImplementedError

    # ---------------------------------------------------------------- what each camera sees
    def _renderer(self, T_it: dict[int, np.ndarray], k: int = 0) -> Renderer:
        """What camera ``k`` (0: the first, then the scenario's extra cameras) sees of the tags at ``T_it``."""
        tags = [(i, self.sc.tagmap[i].size, T_it[i]) for i in self.sc.tagmap.ids]
        if k == 0:
            camera, T_cv = self.sc.camera, self.sc.T_cv_true
        else:
            camera, T_cv = self.sc.extra_cameras[k - 1].camera, self.sc.extra_cameras[k - 1].T_cv_true
        return Renderer(camera, tags, family=self.sc.tagmap.family, T_cv=T_cv,
                        seed=self.opt.seed + 1000 * k, noise_sigma=self.opt.noise_sigma)

    def _pose_at(self, s: float) -> np.ndarray:
        return np.asarray(self.sc.trajectory.pose(min(max(s, 0.0), self.duration)))

    def image(self, k: int, t: float, T_vi: np.ndarray) -> np.ndarray:
        """Camera ``k``'s frame at flight time ``t`` (the vehicle at ``T_vi``), with the camera realism."""
        renderer = [r for (tm, r) in self._cam_renderers[k] if tm <= t][-1]
        cr = self.sc.camera_realism   # rolling shutter, exposure, gain: rendered from the pose of time
        return cr.render(renderer, self._pose_at, t) if cr.renders else renderer.render(T_vi)

    # ---------------------------------------------------------------- encoders
    def encoder_settings(self) -> dict[str, Any]:
        """The camera's bitrate and key-frame interval: the scenario's [camera_realism], else what the
        emulated link's profile says a camera on that link is set to, else the streamer's defaults."""
        cr = self.sc.camera_realism
        rate, key_s = cr.bitrate_kbit_s, cr.keyframe_s
        if self.opt.link is not None:
            from link.fakevehicle.netem import profile

            lp = profile(self.opt.link)
            rate = rate if rate is not None else lp.camera_bitrate_kbit_s
            key_s = key_s if key_s is not None else lp.camera_keyframe_s
        out: dict[str, Any] = dict(bitrate_kbit_s=rate, gop=None if not key_s else max(1, round(key_s * self.sc.rate_hz)))
        if cr.intra_refresh:
            out["intra_refresh"] = True
        return out

    def camera_sizes(self) -> list[tuple[int, int]]:
        """(width, height) of each camera, the first one first."""
        return [image_size(c) for c in [self.sc.camera] + [e.camera for e in self.sc.extra_cameras]]

    def _new_streamer(self, sock: socket.socket | None = None) -> H264Streamer:
        w, h = self.camera_sizes()[0]
        return H264Streamer(self._video_url, width=w, height=h, fps=self.sc.rate_hz, sock=sock,
                            **self.encoder_settings())

    def extra_video_url(self, k: int) -> str:
        """Where extra camera ``k`` (0-based in the scenario's [[cameras]]) streams to."""
        return extra_video_url(self.sc, self.opt, k)

    def _new_extra_streamers(self, socks: list[socket.socket]) -> list[H264Streamer]:
        sizes = self.camera_sizes()[1:]
        return [H264Streamer(self.extra_video_url(k), width=sizes[k][0], height=sizes[k][1],
                             fps=self.sc.rate_hz, sock=socks[k], **self.encoder_settings())
                for k in range(len(self.sc.extra_cameras))]

    def _open_video(self) -> None:
        self._video_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._video_sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        self.streamer = self._new_streamer(self._video_sock)
        self._extra_socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in self.sc.extra_cameras]
        for sk in self._extra_socks:
            sk.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        self.extra_streamers = self._new_extra_streamers(self._extra_socks)

    def _close_streamer(self, st: H264Streamer, camera: int, segment: int) -> None:
        """Close one camera's streamer: live, its encoder's last packets; pre-encoded, those it had."""
        if self.video is None:
            st.close()
        else:
            st.close_encoded(self.video.flush[camera][segment])

    def _restart_encoders(self) -> None:
        """A reboot with the PTS on the vehicle clock: the encoders restart (same source address).
        Called under the stream lock."""
        segment = self.encoder_restarts
        assert self.streamer is not None
        old, self.streamer = self.streamer, self._new_streamer(self._video_sock)
        self._close_streamer(old, 0, segment)
        olds, self.extra_streamers = self.extra_streamers, self._new_extra_streamers(self._extra_socks)
        for j, st in enumerate(olds):
            self._close_streamer(st, j + 1, segment)
        self.encoder_restarts += 1

    def _close_video(self) -> None:
        if self.streamer is None:
            return
        with self._stream_lock:
            self._close_streamer(self.streamer, 0, self.encoder_restarts)
            for j, st in enumerate(self.extra_streamers):
                self._close_streamer(st, j + 1, self.encoder_restarts)
        self._video_sock.close()
        for sk in self._extra_socks:
            sk.close()

    # ---------------------------------------------------------------- loops
    def _camera_loop(self) -> None:
        if self.video is not None:
            self._camera_loop_preencoded(self.video)
            return
        assert self._t0 is not None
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
            if in_intervals(self.sc.faults.video_dropouts, t):
                self.frames_dropped_by_fault += 1
                continue
            if t < self._silent_until:
                self.frames_dropped_by_reboot += 1
                continue
            tr = self.truth(t)
            t_r = time.perf_counter()
            img = self.image(0, t, tr["T_vi"])
            self.render_ms.append((time.perf_counter() - t_r) * 1e3)
            pts_us = self.camera_clock.pts_time_us(capture_us, true_us)
            if streamer_at_capture is None or not self._send_frame(
                    0, streamer_at_capture, t, pts_us, image=img):
                continue
            for j, st in enumerate(extra_at_capture):   # the other cameras, same capture time
                img_k = self.image(j + 1, t, tr["T_vi"])
                self._send_frame(j + 1, st, t, pts_us, image=img_k)
            if self.opt.bus is not None and k % 3 == 0:
                self._publish_truth(capture_us, t, tr)

    def _camera_loop_preencoded(self, video: PreEncodedVideo) -> None:
        """Send the pre-encoded frames at their capture times (t0 + k / rate), stamped with them."""
        assert self._t0 is not None
        for i, fr in enumerate(video.frames):
            delay = self._t0 + fr.t - time.monotonic()
            if delay > 0 and self._stop.wait(delay) or self._stop.is_set():
                break
            if fr.dropped == "fault":
                self.frames_dropped_by_fault += 1
                continue
            true_us = int(round((self._t0 - self._boot + fr.t) * 1e6))
            with self._stream_lock:
                capture_us = true_us + self._clock_offset_us
                streamer_at_capture = self.streamer
                extra_at_capture = list(self.extra_streamers)
                restarts = self.encoder_restarts
            if fr.dropped == "reboot" or fr.t < self._silent_until or fr.segment != restarts:
                self.frames_dropped_by_reboot += 1
                continue
            pts_us = self.camera_clock.pts_time_us(capture_us, true_us)
            if streamer_at_capture is None or not self._send_frame(
                    0, streamer_at_capture, fr.t, pts_us, packets=video.packets[0][i]):
                continue
            for j, st in enumerate(extra_at_capture):
                self._send_frame(j + 1, st, fr.t, pts_us, packets=video.packets[j + 1][i])
            if self.opt.bus is not None and (i + 1) % 3 == 0:
                self._publish_truth(capture_us, fr.t, self.truth(fr.t))

    def _send_frame(self, camera: int, st: H264Streamer, t: float, pts_us: int, image: np.ndarray | None = None,
                    packets: list[EncodedPacket] | None = None) -> bool:
        """Send one camera's frame (its ``image`` to encode, or its pre-encoded ``packets``), unless a reboot restarted its encoder
        since the capture (that frame's time is on the old clock, as a real camera's in flight):
        False then."""
        name = self.sc.camera_name if camera == 0 else self.sc.extra_cameras[camera - 1].name
        try:
            with self._stream_lock:
                current = self.streamer if camera == 0 else self.extra_streamers[camera - 1]
                if st is not current:
                    if camera == 0:
                        self.frames_dropped_by_reboot += 1
                    return False
                if packets is not None:
                    st.send_encoded(packets, pts_us)
                else:
                    assert image is not None
                    st.send(image, pts_us)
            self.frames_sent_by_camera[name] += 1
            if camera == 0:
                self.frames_sent += 1
                sent_at = time.monotonic() - (self._t0 or 0.0)
                with self._lock:
                    self.frame_times.append(t)
                    self.frame_sent_at.append(sent_at)
        except OSError as exc:  # nobody listening yet (ICMP unreachable): a real link drops it too
            log.debug("video send (camera %s): %s", name, exc)
        return True

    def _publish_truth(self, capture_us: int, t: float, tr: dict[str, Any]) -> None:
        self._publish("truth", dict(time_us=capture_us, t=t, position_ned=tr["position_ned"].tolist(),
                                    rpy_ned=tr["rpy"].tolist(), velocity_ned=tr["velocity_ned"].tolist()))

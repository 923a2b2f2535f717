"""The vehicle's camera in ``tagnav sitl``: rendered from a real SITL's truth (link/sitl.py
``SitlLink``) with the fake vehicle's renderer, streamed as H.264 over RTP (RFC 6184, what a
drone's IP camera sends to port 5600, and what QGroundControl plays there) on a camera clock of
its own with a fixed capture-to-wire latency, as a real camera does (the service runs with
``video.timestamps = "mapped"``). It answers the service's key-frame requests (RTCP PLI) with an
IDR on the next frame it encodes.
"""
from __future__ import annotations

import threading
import time

import numpy as np

from link.sitl import SitlLink

class _HeldStreamer:
    """An H264Streamer sending RTP whose frames are encoded and sent a chosen time after their
    capture: a camera whose capture-to-wire latency lies before its encoder (exposure, readout,
    the ISP), so that a receiver's key-frame request (RTCP PLI, answered by
    ``H264Streamer``) reaches the next frame the encoder takes. A thread of its own encodes
    (``ENCODE_LEAD_S`` before the release time) and sends, so the next frame renders meanwhile."""

    ENCODE_LEAD_S = 0.02   # the encoder starts this long before the datagrams are due (a frame takes a few ms)

    def __init__(self, url: str, width: int, height: int, fps: float, gop: int | None = None,
                 bitrate_kbit_s: float | None = None):
        import queue

        from link.fakevehicle.streamer import H264Streamer

        outer = self

        class _Streamer(H264Streamer):
            def _transmit(self, datagram: bytes) -> None:
                if outer._holding:
                    outer._held.append(datagram)
                else:
                    super()._transmit(datagram)

        self._holding = False
        self._held: list[bytes] = []
        self.streamer = _Streamer(url, width=width, height=height, fps=fps, gop=gop, bitrate_kbit_s=bitrate_kbit_s,
                                  container="rtp")
        self._queue: queue.Queue = queue.Queue()
        self.late = 0   # frames that left more than 5 ms after their release time
        self.encode_ms: list[float] = []
        self._thread = threading.Thread(target=self._send_loop, name="sitl-camera-tx", daemon=True)
        self._thread.start()

    def send(self, image, pts_us: int, release_host_s: float) -> None:
        """Encode at ``release_host_s - ENCODE_LEAD_S`` and send at ``release_host_s`` (at once if later)."""
        self._queue.put((release_host_s, image, pts_us))

    def _send_loop(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            release, image, pts_us = item
            wait = release - self.ENCODE_LEAD_S - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            t0 = time.monotonic()
            self._holding = True
            try:
                self.streamer.send(image, pts_us)
            except OSError:
                self._held = []
                continue
            finally:
                self._holding = False
            self.encode_ms.append((time.monotonic() - t0) * 1e3)
            held, self._held = self._held, []
            wait = release - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            elif wait < -0.005:
                self.late += 1
            for d in held:
                self.streamer._transmit(d)

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(2.0)
        self.streamer.close()


class SitlCamera:
    """The vehicle's camera, rendered from the SITL's truth.

    A frame captured at host time h shows the truth at the SITL time of h; the truth comes
    ``truth_delay_s`` late (SIM_STATE at 50 Hz plus its way here), so the camera captures
    ``truth_delay_s`` in the past and interpolates. Its datagrams leave ``hold_s`` after the
    capture, so the capture-to-arrival latency is constant (set the service's
    ``video.latency_ms`` to it); the stream's PTS is a camera clock of its own (0 at the first
    frame), which the service maps (``video.timestamps = "mapped"``). That clock counts the
    SITL's time, not this host's: a real camera's crystal and the autopilot's agree within
    about 100 ppm (the bound the service's clock map assumes), whereas a SITL short of CPU runs
    its clock some hundreds of ppm slow against the host (``tagnav sitl`` prints the rate).
    """

    def __init__(self, link: SitlLink, camera, tags, family: str, T_cv, T_ned_map, video_url: str,
                 rate_hz: float = 30.0, truth_delay_s: float = 0.03, hold_s: float = 0.1,
                 noise_sigma: float = 2.0, seed: int = 0, keyframe_s: float | None = None,
                 bitrate_kbit_s: float | None = None):
        from link.fakevehicle.render import Renderer

        self.link = link
        self.renderer = Renderer(camera, tags, family=family, T_cv=T_cv, seed=seed, noise_sigma=noise_sigma)
        self.T_map_ned = np.linalg.inv(T_ned_map)
        self.rate_hz = float(rate_hz)
        self.truth_delay_s = float(truth_delay_s)
        self.hold_s = float(hold_s)
        gop = max(1, round(keyframe_s * rate_hz)) if keyframe_s else None
        self.stream = _HeldStreamer(video_url, camera.width, camera.height, rate_hz, gop, bitrate_kbit_s)
        self.frames: list[tuple[float, int]] = []   # (capture, SITL boot s; PTS us)
        self.render_ms: list[float] = []
        self.encode_ms = self.stream.encode_ms
        self.paused: list[tuple[float, float]] = []  # (from, to) SITL boot s: no frames (a video gap)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="sitl-camera", daemon=True)
        self._pts0: float | None = None

    def start(self) -> "SitlCamera":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(3.0)
        self.stream.close()

    @property
    def late(self) -> int:
        """Frames whose datagrams left more than 5 ms after capture + hold."""
        return self.stream.late

    def pts_us(self, b_cap: float) -> int | None:
        """The stream stamp of a frame captured at SITL time ``b_cap``: the SITL's clock from
        the first frame (None if it is not after the last frame's)."""
        if self._pts0 is None:
            self._pts0 = b_cap
        pts = int(round((b_cap - self._pts0) * 1e6))
        return None if self.frames and pts <= self.frames[-1][1] else pts

    def T_vi(self, p_ned, R_ned_body) -> np.ndarray:
        """Map -> vehicle (FRD) from the NED truth."""
        T_ned_v = np.eye(4)
        T_ned_v[:3, :3] = R_ned_body
        T_ned_v[:3, 3] = p_ned
        T_map_v = self.T_map_ned @ T_ned_v
        return np.linalg.inv(T_map_v)

    def _loop(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now < next_t:
                time.sleep(next_t - now)
                continue
            next_t += period
            if next_t < now:   # late: skip the frames missed, as a camera does
                next_t = now + period
            h_cap = now - self.truth_delay_s
            b_cap = self.link.clock.present(h_cap)   # the SITL's own time at the capture
            if b_cap is None:
                continue
            if any(a <= b_cap < z for a, z in self.paused):
                continue
            st = self.link.truth.at(b_cap)
            if st is None:
                continue
            p, _, R = st
            t0 = time.perf_counter()
            img = self.renderer.render(self.T_vi(p, R))
            self.render_ms.append((time.perf_counter() - t0) * 1e3)
            pts_us = self.pts_us(b_cap)
            if pts_us is None:
                continue   # the SITL's clock stood still since the last frame
            self.stream.send(img, pts_us, h_cap + self.hold_s)
            self.frames.append((b_cap, pts_us))

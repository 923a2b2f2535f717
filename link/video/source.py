"""The video source: a UDP socket (MPEG-TS or RTP), an RTSP session, a file, a V4L2 device or
Zenoh images, decoded in a background thread; see ``link.video`` for what it guarantees."""
from __future__ import annotations

import logging
import threading
import time
from typing import Any, Callable

from link.video.frames import VideoFrame
from link.video.rtsp import split_rtsp_uri
from link.video.base import RTSP_RETRY_S, UNUSABLE_AFTER_S, SourceBase
from link.video.container import FILE_JUMP_S, ContainerReader
from link.video.udp_receiver import TS_UNBOUNDED_QUIET_S, UdpReceiver, _has_sps, _make_decoder, _Undecided
from link.video.uri import TIMESTAMPS, UDP_FORMATS, _rtp_payload_type, check_timestamps, default_timestamps, parse_uri
from link.video.zenoh_images import ZenohImages

log = logging.getLogger("tagnav.video")

__all__ = ["FILE_JUMP_S", "RTSP_RETRY_S", "TIMESTAMPS", "TS_UNBOUNDED_QUIET_S", "UDP_FORMATS", "UNUSABLE_AFTER_S",
           "SourceBase", "VideoSource", "_Undecided", "_has_sps", "_make_decoder", "_parse_uri", "_rtp_payload_type",
           "check_timestamps", "default_timestamps", "open_video", "parse_uri"]


class VideoSource(UdpReceiver, ContainerReader, ZenohImages):
    """A video stream decoded in a background thread; see ``link.video``.

    uri: ``udp://HOST:PORT`` (MPEG-TS or RTP, told apart by the first datagrams;
    ``?format=ts`` or ``?format=rtp`` fixes it), ``rtp://HOST:PORT[?pt=96][&sdp=FILE]``,
    ``rtsp://[USER:PASS@]HOST[:PORT]/PATH[?transport=udp|tcp]`` (TagNav is the RTSP client,
    ``link.video.rtsp``; ``rtsp_timeout`` bounds each request), ``file:PATH`` or a plain path
    (``realtime`` paces it at its native rate),
    ``v4l2:/dev/videoN`` (``options`` passed to FFmpeg's v4l2 demuxer), ``zenoh:KEY``
    (frames published with ``pack_image``; ``bus``: a ``link.bus.Bus`` or a ``zenoh.Session``
    to subscribe with, else ``bus_config``: a ``link.bus.BusConfig`` or a ``zenoh.Config`` for
    a session of its own). ``local_clock`` (``estimator.timebase.MonotonicClock``, the system's
    by default) is the clock arrivals are stamped on and the time-based rules read: pinning and
    relock, stall, unusable video.
    """

    # -- public ---------------------------------------------------------------------------
    def start(self) -> "VideoSource":
        if self._thread is not None:
            return self
        self._stop.clear()
        if self.kind == "zenoh":
            self._start_zenoh()
        target = {"udp": self._run_udp, "rtp": self._run_udp, "rtsp": self._run_rtsp, "file": self._run_av,
                  "v4l2": self._run_av, "zenoh": self._run_watchdog}[self.kind]
        self._thread = threading.Thread(target=self._guarded, args=(target,), name=f"video:{self.uri}", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception:
                pass
            self._sub = None
        if self._own_bus and self._bus is not None:
            self._bus.close()
            self._bus = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        with self._cond:
            self._cond.notify_all()

    close = stop

    def __enter__(self) -> "VideoSource":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def latest(self, timeout: float = 1.0) -> VideoFrame | None:
        """The newest frame not handed out before, waiting up to ``timeout`` s; None if none."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._slot is None or self._slot.seq == self._taken_seq:
                left = deadline - time.monotonic()
                if left <= 0 or self._stop.is_set():
                    return None
                self._cond.wait(left)
            self._taken_seq = self._slot.seq
            return self._slot

    def counters(self) -> dict[str, Any]:
        with self._cond:
            c: dict[str, Any] = dict(self._counts)
            if self.kind in ("udp", "rtp", "rtsp"):
                c["refused_after_loss"] = self._refused_share.summary(self.local_clock.monotonic())
        c["state"] = self.state
        c["video_error"] = self.video_error
        if self.kind in ("udp", "rtp"):  # what the datagrams turned out to carry
            c["transport"] = self.transport or "detecting"
        elif self.kind == "rtsp":
            c["transport"] = "rtsp/" + split_rtsp_uri(self.uri)[1]
        if self.timestamps == "mapped":  # vehicle time - camera time now, and the camera's drift
            m = self._mapper
            off = None if m.last_pts_us is None else m.offset_us(m.last_pts_us)
            c["clock_map"] = dict(offset_s=None if off is None else round(off / 1e6, 6),
                                  drift_ppm=None if m.drift_ppm is None else round(m.drift_ppm, 1), resets=m.resets,
                                  lag_excess_ms=round(m.lag_excess_us / 1e3, 1), latency_steps=m.latency_steps,
                                  latency_step_now=m.stepped)
        return c

    def _guarded(self, target: Callable[[], None]) -> None:
        """The video thread. A fault no handler foresaw (in this module or in FFmpeg's bindings)
        is put on the status (``video_error``, counted in ``thread_errors``, logged with its
        traceback once a kind) instead of ending the thread with a traceback and an empty
        status; a file then ends, a live source starts again after RTSP_RETRY_S."""
        logged: set[str] = set()
        while not self._stop.is_set():
            try:
                target()
                return
            except Exception as exc:  # noqa: BLE001 - the point: whatever it is, say it
                if self._stop.is_set():
                    return
                self._count("thread_errors")
                kind = type(exc).__name__
                log.error("video %s: the video thread failed: %s: %s", self.uri, kind, exc,
                          exc_info=kind not in logged)
                logged.add(kind)
                self._set_video_error(f"video thread: {kind}: {exc}"[:300])
                if self.kind == "file":
                    self.state = "ended"
                    return
                if self.state == "streaming":
                    self.state = "stalled"
                self._stop.wait(RTSP_RETRY_S)


_parse_uri = parse_uri


def open_video(uri: str, **kwargs) -> VideoSource:
    """A ``VideoSource`` for ``uri`` (not started); keyword arguments as ``VideoSource``."""
    return VideoSource(uri, **kwargs)


"""Video files and V4L2 devices, demuxed and decoded by FFmpeg (``ContainerReader``)."""
from __future__ import annotations

import time
from fractions import Fraction

from estimator.timebase import media_to_us
from link.video.gray import to_gray
from link.video.base import UNUSABLE_AFTER_S, SourceBase

FILE_JUMP_S = 10.0  # a file's media time that jumps by more than this is played on, not waited for



class ContainerReader(SourceBase):
    """The ``file:`` and ``v4l2:`` kinds of ``VideoSource``."""

    def _run_av(self) -> None:
        import av

        what = f"{self.kind} {self.target}"
        # FFmpeg's max_pixels bounds the pictures the probe of the streams decodes (a crafted SPS)
        options = {"max_pixels": str(self.max_image_pixels), **self.options}
        # a container's tags are text in any encoding (a camera's latin-1 title, or noise FFmpeg
        # took for a header): read as UTF-8 with the rest replaced (metadata_errors), never a reason
        # to refuse the video
        while not self._stop.is_set():
            try:
                if self.kind == "v4l2":
                    container = av.open(self.target, format="v4l2", options=options, timeout=2.0,
                                        metadata_errors="replace")
                else:
                    container = av.open(self.target, options=options, timeout=2.0,
                                        metadata_errors="replace")
            except (av.FFmpegError, OSError) as exc:
                self.last_error = f"open {self.target}: {exc}"
                self._count("open_errors")
                if self.kind == "file":
                    self._set_video_error(f"{what}: cannot open as video: {exc}")
                    self.state = "ended"
                    return
                self._stop.wait(1.0)  # a camera may be plugged in later
                continue
            try:
                ended = self._demux_av(av, container, what)
            finally:
                container.close()
            if ended and self.kind == "file":
                self.state = "ended"
                return
            if not self._stop.is_set():
                self.state = "stalled"
                self._stop.wait(0.5)

    def _demux_av(self, av, container, what: str) -> bool:
        """Decode a file's or a V4L2 device's video; True at the end of a file (or a fault that
        ends it: ``video_error`` says which)."""
        if not container.streams.video:
            found = ", ".join(sorted({s.type for s in container.streams})) or "none"
            self._set_video_error(f"{what}: no video stream (format {container.format.name}, streams: {found})")
            return True
        stream = container.streams.video[0]
        stream.thread_type = "SLICE"  # frame threads would hold frames back
        cc = stream.codec_context
        if (cc.width or 0) * (cc.height or 0) > self.max_image_pixels:  # from the header, before decoding
            self._count("oversize")
            self._set_video_error(f"{what}: video of {cc.width}x{cc.height} pixels, above max_image_pixels = "
                                  f"{self.max_image_pixels}: not decoded (oversize)")
            return True
        tb = stream.time_base or Fraction(1, 1_000_000)
        t0_media: int | None = None
        t0_wall = 0.0
        # data that never decodes (a file of noise that FFmpeg took for video): a file ends,
        # a device is described, within UNUSABLE_AFTER_S of reading
        bad_since: float | None = None
        packets = corrupt = 0
        decoded_any = False
        try:
            for packet in container.demux(stream):
                if self._stop.is_set():
                    return False
                arrival = self.local_clock.monotonic()
                self._count("received")
                packets += 1
                bad_since = arrival if bad_since is None else bad_since
                try:
                    frames = packet.decode()
                except av.FFmpegError as exc:
                    self.last_error = f"decode: {exc}"
                    self._count("corrupt")
                    corrupt += 1
                    frames = []
                for frame in frames:
                    bad_since, packets, corrupt, decoded_any = None, 0, 0, True
                    if frame.width * frame.height > self.max_image_pixels:
                        self._count("oversize")
                        self._set_video_error(f"{what}: frames of {frame.width}x{frame.height} pixels, above "
                                              f"max_image_pixels = {self.max_image_pixels}: not used (oversize)")
                        continue
                    self._count("decoded")
                    if self.video_error is not None:
                        self._set_video_error(None)
                    stream_us = None if frame.pts is None else media_to_us(frame.pts, tb)
                    if self.kind == "file" and self.realtime and stream_us is not None:
                        if t0_media is None:
                            t0_media, t0_wall = stream_us, time.monotonic()
                        delay = t0_wall + (stream_us - t0_media) / 1e6 - time.monotonic()
                        if not -FILE_JUMP_S < delay < FILE_JUMP_S:  # the media time jumped: play on from here
                            t0_media, t0_wall, delay = stream_us, time.monotonic(), 0.0
                        if delay > 0 and self._stop.wait(delay):
                            return False
                        arrival = self.local_clock.monotonic()
                    if self.kind == "v4l2" and self.timestamps == "stream":
                        stream_us = None  # V4L2 stamps are the host's clock: treat as arrival
                    self._deliver(to_gray(frame), stream_us, frame.pts, arrival)
                if bad_since is not None and self.local_clock.monotonic() - bad_since >= UNUSABLE_AFTER_S:
                    self._undecodable(what, packets, corrupt, stream, container)
                    if self.kind == "file":
                        return True
                    bad_since, packets, corrupt = None, 0, 0
        except av.FFmpegError as exc:
            self.last_error = f"read {self.target}: {exc}"
            self._set_video_error(f"{what}: cannot read: {exc}")
            return self.kind == "file"
        if not decoded_any:  # a file that ended without one frame
            self._undecodable(what, packets, corrupt, stream, container)
        return True

    def _undecodable(self, what: str, packets: int, corrupt: int, stream, container) -> None:
        self._set_video_error(f"{what}: {packets} packets of {stream.codec_context.name} in {container.format.name} "
                              f"and no frame decoded ({corrupt} decode errors"
                              + (f"; last: {self.last_error})" if corrupt else ")"))


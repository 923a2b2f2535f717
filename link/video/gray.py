"""Grey images of decoded frames, exactly as ``frame.to_ndarray(format="gray")``, for less.

FFmpeg's swscale makes a grey image of a YUV frame from its luma plane alone, one pixel at
a time: limited-range luma (16-235) is stretched to 0-255, full-range luma is copied. That
conversion took 0.52 ms of an 856x480 frame here, a third of the decode's cost; a lookup
table over the luma plane, read in place, takes 0.18 ms. The table is swscale's own: it is
measured once per pixel format and colour range by converting a probe frame that holds
every luma value, so the result is the same image bit for bit (tests/test_video_gray.py).
Formats whose first plane is not 8-bit luma go through swscale as before.
"""
from __future__ import annotations

import cv2
import numpy as np

# 8-bit formats whose plane 0 is the luma plane, one byte a pixel
LUMA_FORMATS = frozenset({"yuv420p", "yuvj420p", "yuv422p", "yuvj422p", "yuv444p", "yuvj444p", "nv12", "nv21",
                          "gray"})

_tables: dict[tuple[str, int], np.ndarray | None] = {}


def _probe_table(av, fmt: str, color_range: int) -> np.ndarray | None:
    """swscale's luma -> grey mapping for this format and range (None: not per pixel)."""
    probe = av.VideoFrame(256, 16, fmt)
    probe.color_range = color_range
    luma = np.zeros((16, probe.planes[0].line_size), np.uint8)
    luma[:, :256] = np.arange(256, dtype=np.uint8)
    probe.planes[0].update(luma.tobytes())
    for plane in probe.planes[1:]:
        plane.update(bytes([128]) * plane.buffer_size)
    g = probe.to_ndarray(format="gray")
    if g.shape != (16, 256) or not (g == g[0]).all():
        return None
    return np.ascontiguousarray(g[0])


def to_gray(frame) -> np.ndarray:
    """The frame as a contiguous uint8 (height, width) grey image, as swscale makes it."""
    fmt = frame.format.name
    color_range = getattr(frame, "color_range", None)   # an older PyAV may not expose it
    if fmt not in LUMA_FORMATS or color_range is None:
        return frame.to_ndarray(format="gray")
    key = (fmt, int(color_range))
    if key not in _tables:
        import av

        try:
            _tables[key] = _probe_table(av, *key)
        except (ValueError, AttributeError, TypeError, av.FFmpegError):
            _tables[key] = None   # swscale as before
    table = _tables[key]
    if table is None:
        return frame.to_ndarray(format="gray")
    plane = frame.planes[0]
    luma = np.frombuffer(plane, np.uint8).reshape(frame.height, plane.line_size)[:, :frame.width]
    return cv2.LUT(luma, table)

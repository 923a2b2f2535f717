"""The values the video modules hand each other: decoded frames and H.264 access units."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimator.timebase import TICKS_HZ

PTS_HZ = TICKS_HZ
STATES = ("waiting", "streaming", "stalled", "ended")


@dataclass(frozen=True)
class VideoFrame:
    """One decoded frame. image: (H, W) uint8 gray; capture_time_us on the vehicle clock;
    seq: per-source frame counter; arrival_time: time.monotonic() when the decoded frame became
    available; source_pts: the unwrapped stream timestamp (90 kHz ticks for UDP, else the
    container's units) or None."""

    image: np.ndarray
    capture_time_us: int
    seq: int
    arrival_time: float
    source_pts: int | None


@dataclass
class AccessUnit:
    """One H.264 access unit (Annex-B bytes) from a demuxer/depacketizer."""

    data: bytes
    pts: int | None  # raw wire timestamp (90 kHz, wrapped)
    corrupt: bool
    first_arrival: float
    after_gap: bool = False  # intact, but data before it was lost: decodable only if an IDR

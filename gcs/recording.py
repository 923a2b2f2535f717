"""What every recording format shares: the meta record (config, calibration and map texts),
the checks of every record a reader yields, the bounds on what a file may ask a reader to
allocate, and the queued writer thread. The formats stand beside it: ``.tnrec``
(gcs/record.py) and MCAP (gcs/mcap_record.py); gcs/assembly.py opens the one a file name asks for.

A recording is input from outside like any other: a reader bounds every length before
reading it, checks every record (:func:`check_record`), and nothing in a file is used as a
path (the meta record's file texts are parsed from memory, ``gcs.replay.core_from_meta``).
"""
from __future__ import annotations

import logging
import queue
import struct
import threading
from pathlib import Path
from typing import BinaryIO, TypeGuard

import numpy as np

from estimator.camera import MAX_IMAGE_SIDE
from gcs.config import SCHEMA


class RecordError(ValueError):
    pass


def recording_meta(cfg) -> dict:
    """What a recording keeps to replay a flight: the config and the texts of its calibration
    and map (never their paths as paths: a replay reads the texts)."""
    files = {}
    for section, key in (("camera", "calibration"), ("map", "file")):
        p = cfg.resolve(getattr(getattr(cfg, section), key))
        files[f"{section}.{key}"] = dict(path=str(p), text=Path(p).read_text())
    return dict(config=cfg.as_dict(), files=files)


def recorded_camera(meta: dict, source: str):
    """The camera of a recording's meta (its calibration text; the config's ``camera.name``
    picks one of a multi-camera file); ``source`` names it in errors."""
    from estimator.camera import parse_camera

    return parse_camera(meta["files"]["camera.calibration"]["text"], source=source,
                        name=(meta["config"].get("camera") or {}).get("name") or None)


class QueuedWriter:
    """Drains a queue in call order from its own thread, so encoding and disk writes stay off
    the estimator's per-frame path. A subclass opens ``self._f``, defines ``_writer`` (return
    on ``None``) and may define ``_finish``; ``close`` ends the thread within a timeout."""

    thread_name = "tagnav-recorder"
    path: Path         # the file written
    _f: BinaryIO       # opened by the subclass
    #: what a file whose writer did not catch up ends without
    unfinished = "the recording ends with its last complete record"

    def _start_writer(self) -> None:
        self._lock = threading.Lock()
        self._closing = False
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._writer, name=self.thread_name, daemon=True)
        self._thread.start()

    def _writer(self) -> None:  # pragma: no cover - every subclass has one
        raise NotImplementedError

    def _finish(self) -> None:
        self._f.close()

    def close(self, timeout: float = 10.0) -> None:
        with self._lock:
            if self._closing:
                return
            self._closing = True
            self._q.put(None)
        self._thread.join(timeout)
        if self._thread.is_alive():  # finishing now would race the writer
            logging.getLogger("tagnav.record").warning(
                "%s: the recorder did not catch up within %.0f s; %s", self.path, timeout, self.unfinished)
            return
        self._finish()


def recorder_video(source: str) -> str:
    """How an MCAP recording keeps the frames of this video source: the H.264 access units
    for UDP (MPEG-TS or RTP), RTP and RTSP, which hand them over (``VideoSource(on_access_unit=...)``);
    else each processed frame as PNG (files, V4L2 and Zenoh images are decoded elsewhere)."""
    return "h264" if source.startswith(("udp://", "rtp://", "rtsp://")) else "png"


# Bounds on what a recording may ask the reader to allocate: the meta header carries the
# calibration and map texts, a frame payload one PNG image; anything larger is not ours.
MAX_META_HEADER = 16 << 20
MAX_HEADER = 64 << 10
MAX_FRAME_PAYLOAD = 64 << 20
META_FILES = ("camera.calibration", "map.file")
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def reject_constant(name: str):
    raise ValueError(f"{name} is not a number JSON allows")


def is_int(v: object) -> TypeGuard[int]:
    """An int (not a bool) that fits 64 bits signed."""
    return isinstance(v, int) and not isinstance(v, bool) and -(1 << 63) <= v < (1 << 63)


def _is_vec(v, n: int) -> bool:
    return (isinstance(v, list) and len(v) == n
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) for x in v))


def check_record(kind: bytes, header, payload: bytes | None) -> str | None:
    """What is wrong with one record (None: nothing), so that no field of a file reaches the
    core, the file system or an allocation unchecked."""
    if not isinstance(header, dict):
        return f"header is a JSON {type(header).__name__}, expected an object"
    ints = {b"T": ("time_us",), b"F": ("seq", "capture_time_us"), b"C": ("time_us",),
            b"E": ("seq", "time_us", "reset_counter")}.get(kind, ())
    for k in ints:
        if not is_int(header.get(k)):
            return f"{k}: got {header.get(k)!r}, expected a 64-bit integer"
    if kind == b"T":
        for k in ("v_body", "w_body"):
            if not _is_vec(header.get(k), 3):
                return f"{k}: got {header.get(k)!r}, expected a list of 3 finite numbers"
        if not isinstance(header.get("source"), str):
            return f"source: got {header.get('source')!r}, expected a string"
    elif kind == b"E":
        for k, n in (("position_ned", 3), ("rpy", 3)):
            if not _is_vec(header.get(k), n):
                return f"{k}: got {header.get(k)!r}, expected a list of {n} finite numbers"
    elif kind == b"F" and payload is not None:  # None: an MCAP frame record, its image elsewhere
        if payload[:8] != _PNG_MAGIC or len(payload) < 24:
            return "payload is not a PNG image"
        w, h = struct.unpack(">II", payload[16:24])
        if not (0 < w <= MAX_IMAGE_SIDE and 0 < h <= MAX_IMAGE_SIDE):
            return f"image of {w} x {h} pixels; expected each side in [1, {MAX_IMAGE_SIDE}]"
    elif kind == b"M":
        if not isinstance(header.get("config"), dict):
            return "config: expected a table of config values"
        files = header.get("files")
        if not isinstance(files, dict) or set(files) != set(META_FILES):
            got = sorted(files) if isinstance(files, dict) else files
            return f"files: got keys {got!r}, expected exactly {list(META_FILES)}"
        for k, f in files.items():
            if not (isinstance(f, dict) and isinstance(f.get("path"), str) and isinstance(f.get("text"), str)):
                return f"files[{k!r}]: expected an object with string 'path' and 'text'"
    return None


def image_limits(meta: dict, source: str = "<recording>") -> tuple:
    """What a recorded frame's image may be, from a (checked) meta record: ``(size, max_pixels)``,
    size the recorded calibration's ``(width, height)`` (None: it takes the stream's) and
    max_pixels the recorded ``video.max_image_pixels``. A frame is held to them by its PNG
    header, before anything is decoded."""
    opt = SCHEMA["video"]["max_image_pixels"]
    lo, hi = opt.minimum, opt.maximum
    assert lo is not None and hi is not None   # the key has a range (gcs/config_schema.py)
    recorded = ((meta.get("config") or {}).get("video") or {}).get("max_image_pixels")
    # out of range: the replay refuses such a config; until then, the default bound
    pixels: int = recorded if is_int(recorded) and lo <= recorded <= hi else opt.default
    try:
        cam = recorded_camera(meta, source)
    except (ValueError, KeyError, TypeError, AttributeError):   # refused when the replay builds its core
        cam = None
    return ((cam.width, cam.height) if cam is not None and cam.size_known else None), int(pixels)


def check_image(payload: bytes, limits: tuple) -> str | None:
    """What is wrong with a frame's PNG for a recording of these ``image_limits`` (None: nothing),
    from its header alone: a PNG of 30000 x 30000 pixels is refused before it is decoded."""
    if payload[:8] != _PNG_MAGIC or len(payload) < 24 or payload[12:16] != b"IHDR":
        return "payload is not a PNG image"
    w, h = struct.unpack(">II", payload[16:24])
    size, pixels = limits
    if not (0 < w <= MAX_IMAGE_SIDE and 0 < h <= MAX_IMAGE_SIDE):
        return f"image of {w} x {h} pixels; expected each side in [1, {MAX_IMAGE_SIDE}]"
    if size is not None and (w, h) != tuple(size):
        return f"image of {w} x {h} pixels; expected the recorded calibration's {size[0]} x {size[1]}"
    if w * h > pixels:
        return f"image of {w} x {h} = {w * h} pixels; expected at most video.max_image_pixels = {pixels}"
    return None

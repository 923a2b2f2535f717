"""Flight recordings: the estimation core's inputs (and the live outputs) in one file.

``tagnav record --config FILE --out flight.tnrec [--duration S]`` runs the service and
records; ``service.record = "flight.tnrec"`` in a config does the same for ``tagnav run``.
``tagnav replay flight.tnrec`` runs the recorded inputs through the same core offline.
A name ending in ``.mcap`` records MCAP instead (gcs/mcap_record.py, :func:`open_recorder`).

Format (little endian): the magic ``b"TNREC1\\n"``, then records of
``type (1 byte) | header length (u32) | JSON header | payload length (u32) | payload``:
- ``M`` meta: config values, resolved calibration/map paths and their text;
- ``T`` twist: time_us, v_body, w_body, source;
- ``F`` frame: seq, capture_time_us; payload = the decoded grey image as PNG (lossless);
- ``C`` coast: time_us (a video gap: the core predicted to it on the twists alone);
- ``E`` estimate sent live: seq, time_us, position_ned, rpy, covariance, reset_counter.
The order of records is the order in which the core saw them, so a replay is exact.

A recording is input from outside like any other: ``read_records`` bounds every length
before reading it, checks every header, and nothing in a file is used as a path (the meta
record's file texts are parsed from memory, ``gcs.replay.core_from_meta``).
"""
from __future__ import annotations

import json
import logging
import queue
import struct
import threading
from pathlib import Path

import numpy as np

from estimator.camera import MAX_IMAGE_SIDE

MAGIC = b"TNREC1\n"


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


class Recorder(QueuedWriter):
    """Writes ``.tnrec`` records (a PNG per frame) in call order from its own thread."""

    def __init__(self, path, cfg):
        self.path = Path(path)
        meta = recording_meta(cfg)
        if len(json.dumps(meta).encode()) > MAX_META_HEADER:  # a reader would refuse it: say so before the flight
            raise RecordError(f"{self.path}: the calibration and map texts exceed {MAX_META_HEADER} bytes; "
                              "a recording cannot hold them")
        self._f = open(self.path, "wb")
        self._f.write(MAGIC)
        self._start_writer()
        self._write(b"M", meta)
        self.frames = 0

    def _write(self, kind: bytes, header: dict, payload=b"") -> None:
        self._q.put((kind, header, payload))

    def _writer(self) -> None:
        import cv2

        while True:
            item = self._q.get()
            if item is None:
                return
            kind, header, payload = item
            if isinstance(payload, np.ndarray):  # a frame: encode here, losslessly
                ok, png = cv2.imencode(".png", payload, [cv2.IMWRITE_PNG_COMPRESSION, 1])
                if not ok:
                    continue
                payload = png.tobytes()
            h = json.dumps(header).encode()
            self._f.write(kind + struct.pack("<I", len(h)) + h + struct.pack("<I", len(payload)) + payload)

    def twist(self, tw) -> None:
        self._write(b"T", dict(time_us=int(tw.time_us), v_body=tw.v_body.tolist(), w_body=tw.w_body.tolist(),
                               source=tw.source))

    def frame(self, frame) -> None:
        self.frames += 1
        self._write(b"F", dict(seq=int(frame.seq), capture_time_us=int(frame.capture_time_us)), frame.image)

    def coast(self, time_us: int) -> None:
        self._write(b"C", dict(time_us=int(time_us)))

    def estimate(self, seq: int, est) -> None:
        self._write(b"E", dict(seq=int(seq), time_us=int(est.time_us), position_ned=np.asarray(est.position_ned).tolist(),
                               rpy=np.asarray(est.rpy).tolist(), covariance=np.asarray(est.covariance).tolist(),
                               reset_counter=int(est.reset_counter)))

    def detections(self, res) -> None:  # .tnrec keeps the core's inputs and estimates only
        pass

    def status(self, status: dict) -> None:
        pass



RECORD_FORMATS = (".tnrec", ".mcap")


def recorder_video(source: str) -> str:
    """How an MCAP recording keeps the frames of this video source: the H.264 access units
    for UDP (MPEG-TS or RTP), RTP and RTSP, which hand them over (``VideoSource(on_access_unit=...)``);
    else each processed frame as PNG (files, V4L2 and Zenoh images are decoded elsewhere)."""
    return "h264" if source.startswith(("udp://", "rtp://", "rtsp://")) else "png"


def open_recorder(path, cfg, video: str = "png"):
    """A recorder for ``path``, its format chosen by the extension: ``.mcap`` (gcs/mcap_record.py;
    ``video="h264"`` when the video source hands over its access units) or ``.tnrec``."""
    suffix = Path(path).suffix.lower()
    if suffix == ".mcap":
        from gcs.mcap_record import McapRecorder

        return McapRecorder(path, cfg, video=video)
    if suffix == ".tnrec":
        return Recorder(path, cfg)
    raise RecordError(f"service.record = {str(path)!r}: unknown recording format {suffix!r}; "
                      f"expected a file ending in {' or '.join(RECORD_FORMATS)}")


# Bounds on what a recording may ask the reader to allocate: the meta header carries the
# calibration and map texts, a frame payload one PNG image; anything larger is not ours.
MAX_META_HEADER = 16 << 20
MAX_HEADER = 64 << 10
MAX_FRAME_PAYLOAD = 64 << 20
KINDS = {b"M": "meta", b"T": "twist", b"F": "frame", b"C": "coast", b"E": "estimate"}
META_FILES = ("camera.calibration", "map.file")
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def reject_constant(name: str):
    raise ValueError(f"{name} is not a number JSON allows")


def is_int(v) -> bool:
    """An int (not a bool) that fits 64 bits signed."""
    return isinstance(v, int) and not isinstance(v, bool) and -(1 << 63) <= v < (1 << 63)


def _is_vec(v, n: int) -> bool:
    return (isinstance(v, list) and len(v) == n
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) for x in v))


def check_record(kind: bytes, header, payload: bytes) -> str | None:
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
    from gcs.config import SCHEMA

    opt = SCHEMA["video"]["max_image_pixels"]
    pixels = ((meta.get("config") or {}).get("video") or {}).get("max_image_pixels")
    if not (is_int(pixels) and opt.minimum <= pixels <= opt.maximum):
        pixels = opt.default   # the replay refuses such a config; until then, the default bound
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


def read_records(path, warn=None):
    """Yield (kind, header, payload) from a recording, every record checked (``check_record``).

    A file that ends inside a record (the recorder was killed mid-write) ends the stream
    cleanly after the last whole record, with one warning through ``warn(msg)`` (default: the
    ``tagnav.record`` logger). Anything else malformed raises RecordError naming the file, the
    byte offset, the record type and what is wrong."""
    import logging

    path = Path(path)
    warn = warn or logging.getLogger("tagnav.record").warning
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise RecordError(f"{path}: not a TagNav recording (bad magic)")
        offset = len(MAGIC)
        limits = None   # the frames' image bounds, from the meta record

        def truncated(what: str) -> None:
            warn(f"{path}: truncated at byte {offset} (inside a record's {what}): "
                 "the recording ends after the last complete record")

        while True:
            kind = f.read(1)
            if not kind:
                return
            if kind not in KINDS:
                raise RecordError(f"{path}: record at byte {offset}: unknown record type {kind!r}; "
                                  f"expected one of {', '.join(k.decode() for k in KINDS)}")
            name = KINDS[kind]

            def fail(msg: str):
                raise RecordError(f"{path}: {name} record at byte {offset}: {msg}") from None

            raw = f.read(4)
            if len(raw) < 4:
                return truncated("header length")
            (hl,) = struct.unpack("<I", raw)
            limit = MAX_META_HEADER if kind == b"M" else MAX_HEADER
            if hl > limit:
                fail(f"header of {hl} bytes; at most {limit} allowed")
            hb = f.read(hl)
            if len(hb) < hl:
                return truncated("header")
            raw = f.read(4)
            if len(raw) < 4:
                return truncated("payload length")
            (pl,) = struct.unpack("<I", raw)
            limit = MAX_FRAME_PAYLOAD if kind == b"F" else 0
            if pl > limit:
                fail(f"payload of {pl} bytes; at most {limit} allowed" if limit else
                     f"a {name} record carries no payload, got {pl} bytes")
            payload = f.read(pl)
            if len(payload) < pl:
                return truncated("payload")
            try:
                header = json.loads(hb.decode("utf-8"), parse_constant=reject_constant)
            except (UnicodeDecodeError, ValueError, RecursionError) as exc:
                fail(f"header is not valid JSON ({exc})")
            problem = check_record(kind, header, payload)
            if not problem and kind == b"M":
                limits = image_limits(header, f"{path}: meta.files['camera.calibration']")
            elif not problem and kind == b"F" and limits is not None:
                problem = check_image(payload, limits)
            if problem:
                fail(problem)
            offset = f.tell()
            yield kind.decode(), header, payload


def configure(parser) -> None:
    from gcs.cli import positive_float

    parser.add_argument("--config", default=None, help="service config (default: configs/default.toml)")
    parser.add_argument("--out", required=True, help="recording file to write (.mcap or .tnrec)")
    parser.add_argument("--duration", type=positive_float, default=None, help="stop after this many seconds")


def run(args) -> int:
    """Run the service with recording on (like ``tagnav run``)."""
    import argparse

    from gcs import daemon

    ns = argparse.Namespace(config=args.config, log_format=None, duration=args.duration)
    return daemon.run(ns, record_to=args.out)

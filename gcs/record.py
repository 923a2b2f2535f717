"""Flight recordings: the estimation core's inputs (and the live outputs) in one file.

``tagnav record --config FILE --out flight.tnrec [--duration S]`` runs the service and
records; ``service.record = "flight.tnrec"`` in a config does the same for ``tagnav run``.
``tagnav replay flight.tnrec`` runs the recorded inputs through the same core offline.

Format (little endian): the magic ``b"TNREC1\\n"``, then records of
``type (1 byte) | header length (u32) | JSON header | payload length (u32) | payload``:
- ``M`` meta: config values, resolved calibration/map paths and their text;
- ``T`` twist: time_us, v_body, w_body, source;
- ``F`` frame: seq, capture_time_us; payload = the decoded grey image as PNG (lossless);
- ``C`` coast: time_us (a video gap: the core predicted to it on the twists alone);
- ``E`` estimate sent live: seq, time_us, position_ned, rpy, covariance, reset_counter.
The order of records is the order in which the core saw them, so a replay is exact.
"""
from __future__ import annotations

import json
import queue
import struct
import threading
from pathlib import Path

import numpy as np

MAGIC = b"TNREC1\n"


class RecordError(ValueError):
    pass


class Recorder:
    """Writes records in call order from its own thread, so PNG encoding and disk writes
    stay off the estimator's per-frame path."""

    def __init__(self, path, cfg):
        self.path = Path(path)
        self._f = open(self.path, "wb")
        self._lock = threading.Lock()
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._f.write(MAGIC)
        self._thread = threading.Thread(target=self._writer, name="tagnav-recorder", daemon=True)
        self._thread.start()
        files = {}
        for section, key in (("camera", "calibration"), ("map", "file")):
            p = cfg.resolve(getattr(getattr(cfg, section), key))
            files[f"{section}.{key}"] = dict(path=str(p), text=Path(p).read_text())
        self._write(b"M", dict(config=cfg.as_dict(), files=files))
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

    def close(self, timeout: float = 10.0) -> None:
        with self._lock:
            if self._f.closed:
                return
            self._q.put(None)
            self._thread.join(timeout)
            self._f.close()


def read_records(path):
    """Yield (kind, header, payload) from a recording; a truncated tail ends the stream cleanly."""
    path = Path(path)
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise RecordError(f"{path}: not a TagNav recording (bad magic)")
        offset = len(MAGIC)
        while True:
            kind = f.read(1)
            if not kind:
                return
            try:
                (hl,) = struct.unpack("<I", f.read(4))
                header = json.loads(f.read(hl))
                (pl,) = struct.unpack("<I", f.read(4))
                payload = f.read(pl)
                if len(payload) != pl:
                    raise EOFError
            except (struct.error, EOFError, json.JSONDecodeError, UnicodeDecodeError):
                raise RecordError(f"{path}: record at byte {offset} is truncated or corrupt") from None
            if kind not in (b"M", b"T", b"F", b"C", b"E"):
                raise RecordError(f"{path}: unknown record type {kind!r} at byte {offset}")
            offset = f.tell()
            yield kind.decode(), header, payload


def configure(parser) -> None:
    parser.add_argument("--config", default=None, help="service config (default: configs/default.toml)")
    parser.add_argument("--out", required=True, help="recording file to write (.tnrec)")
    parser.add_argument("--duration", type=float, default=None, help="stop after this many seconds")


def run(args) -> int:
    """Run the service with recording on (like ``tagnav run``)."""
    import argparse

    from gcs import daemon

    ns = argparse.Namespace(config=args.config, log_format=None, duration=args.duration)
    return daemon.run(ns, record_to=args.out)

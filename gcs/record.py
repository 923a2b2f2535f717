"""Flight recordings: the estimation core's inputs (and the live outputs) in one file.

``tagnav record --config FILE --out flight.tnrec [--duration S]`` runs the service and
records (gcs/record_cmd.py); ``service.record = "flight.tnrec"`` in a config does the same for
``tagnav run``. ``tagnav replay flight.tnrec`` runs the recorded inputs through the same core
offline. A name ending in ``.mcap`` records MCAP instead (gcs/mcap_record.py, beside this format
on the shared base gcs/recording.py; ``gcs.assembly.open_recorder`` picks one by the name).

Format (little endian): the magic ``b"TNREC1\\n"``, then records of
``type (1 byte) | header length (u32) | JSON header | payload length (u32) | payload``:
- ``M`` meta: config values, resolved calibration/map paths and their text;
- ``T`` twist: time_us, v_body, w_body, source;
- ``F`` frame: seq, capture_time_us; payload = the decoded grey image as PNG (lossless);
- ``C`` coast: time_us (a video gap: the core predicted to it on the twists alone);
- ``E`` estimate sent live: seq, time_us, position_ned, rpy, covariance, reset_counter.
The order of records is the order in which the core saw them, so a replay is exact.

A recording is input from outside like any other: ``read_records`` bounds every length
before reading it, checks every header (``gcs.recording.check_record``), and nothing in a file
is used as a path (the meta record's file texts are parsed from memory, ``gcs.replay.core_from_meta``).
"""
from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from gcs.recording import (MAX_FRAME_PAYLOAD, MAX_HEADER, MAX_META_HEADER, QueuedWriter, RecordError,
                           check_image, check_record, image_limits, recording_meta, reject_constant)

MAGIC = b"TNREC1\n"

KINDS = {b"M": "meta", b"T": "twist", b"F": "frame", b"C": "coast", b"E": "estimate"}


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

            def fail(msg: str, name=name, offset=offset):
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

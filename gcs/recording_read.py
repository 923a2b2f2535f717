"""One reader for both recording formats: gcs/record.py's ``.tnrec`` and gcs/mcap_record.py's
MCAP, told apart by their magic (or an ``.mcap`` name), as one stream of checked records with
every frame decoded. Replay, audit, survey and convert read recordings through it, so each
format's checks and each malformed file's error are the same for all of them.
"""
from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from gcs.recording import RecordError


def is_mcap_recording(path) -> bool:
    from gcs.mcap_read import is_mcap

    return is_mcap(path) or Path(path).suffix.lower() == ".mcap"


def read_recording(path, warn: Callable[[str], None] | None = None) -> Iterator[tuple[str, dict, Any]]:
    """Yield ``(kind, header, data)``: the meta record ``"M"`` first and once, then twists
    ``"T"``, frames ``"F"`` (data: the decoded grey image), coast steps ``"C"`` and live
    estimates ``"E"`` (data: None) in the recorded order. A recording cut short ends after its
    last whole record with one warning through ``warn``; anything else malformed raises
    :class:`gcs.recording.RecordError` naming the file and what is wrong."""
    import cv2

    from gcs.mcap_read import records as mcap_records
    from gcs.record import read_records

    source = mcap_records(path, warn=warn) if is_mcap_recording(path) else read_records(path, warn=warn)
    seen_meta = False
    for kind, h, payload in source:
        if kind == "M":
            if seen_meta:
                raise RecordError(f"{path}: a second meta record")
            seen_meta = True
            yield kind, h, None
            continue
        if not seen_meta:
            raise RecordError(f"{path}: the first record must be the meta record")
        if kind == "F":
            img = payload if isinstance(payload, np.ndarray) else \
                cv2.imdecode(np.frombuffer(payload, np.uint8), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise RecordError(f"{path}: frame {h.get('seq')} does not decode")
            yield kind, h, img
        else:
            yield kind, h, None
    if not seen_meta:
        raise RecordError(f"{path}: no meta record")


def read_meta(path) -> dict:
    """The meta record of a recording (its first record), without reading further."""
    for kind, h, _ in read_recording(path):
        if kind == "M":
            return h
    raise RecordError(f"{path}: no meta record")   # pragma: no cover - read_recording raises first

"""``tagnav replay FILE``: run a recorded flight through the estimation core offline.

The core sees the recorded twists and frames in the recorded order, so its estimates are
those of the live run; the replay says how far they are from the estimates recorded live
(zero, up to floating-point noise) and how much faster than real time it ran.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path, PurePath

import numpy as np

from gcs.cli import EXIT_USAGE, describe_os_error, error
from gcs.config import validate
from gcs.recording import RecordError, recorded_camera


def core_from_meta(meta: dict, mode: str | None = None, source: str = "<recording>", overrides: dict | None = None):
    """An EstimatorCore built exactly as the live service built it, from the meta record.

    The recorded config goes through the same validation as a config file, and the recorded
    calibration and map texts are parsed from memory: a path in the file is only a label in
    messages (its extension picks the map format), never a place to read or write.
    ``overrides`` ({section: {key: value}}) replace recorded settings before the validation."""
    from estimator.frames import camera_mount
    from estimator.tagmap import parse_tagmap
    from gcs.assembly import build_core

    config = meta["config"]
    if overrides:
        config = {sec: dict(body) if isinstance(body, dict) else body for sec, body in config.items()}
        for sec, body in overrides.items():
            config.setdefault(sec, {}).update(body)
    cfg = validate(config, source=f"{source}: meta.config", check_files=False)
    files = meta["files"]

    def label(key: str) -> str:
        return f"{source}: meta.files[{key!r}] (recorded from {files[key]['path']!r})"

    camera = recorded_camera(dict(meta, config=cfg), source=label("camera.calibration"))
    tagmap = parse_tagmap(files["map.file"]["text"], PurePath(files["map.file"]["path"]).suffix,
                          source=label("map.file"), family=cfg["map"].get("family") or None,
                          bundle=cfg["map"].get("bundle") or None)
    T_cv = camera_mount(cfg["camera"]["position"], cfg["camera"]["rpy_deg"])
    return build_core(cfg, [(cfg["camera"].get("name") or "camera", camera, T_cv)], tagmap, mode=mode)


def core_events(path, mode: str | None = None, warn=None, overrides: dict | None = None):
    """Rebuild the core from a recording (``.tnrec`` or MCAP, told apart by magic or name) and
    feed it the recorded twists; yields ``(core, kind, header, data)`` for the other records in
    order: ``"F"`` frames (data: the decoded grey image), ``"C"`` coast steps and ``"E"`` live
    estimates (data: None)."""
    from estimator.types import Twist
    from gcs.recording_read import read_recording

    core = None
    for kind, h, img in read_recording(path, warn=warn):
        if kind == "M":
            core = core_from_meta(h, mode, source=str(path), overrides=overrides)
            continue
        assert core is not None   # read_recording yields the meta record first
        if kind == "T":
            core.add_twist(Twist(h["time_us"], h["v_body"], h["w_body"], h["source"]))
        else:
            yield core, kind, h, img


def replay(path, mode: str | None = None, on_result=None, warn=None, overrides: dict | None = None) -> dict:
    """Run the recording through the core; the summary says how it compares with the live run
    (``warnings``: e.g. a truncated tail, which ends the replay at the last complete record).
    ``overrides``: settings other than the recorded ones (:func:`core_from_meta`)."""
    warnings: list[str] = []

    def on_warning(msg: str) -> None:
        warnings.append(msg)
        if warn:
            warn(msg)

    core = None
    live: dict[int, dict] = {}
    results = {}
    t0 = time.perf_counter()
    first_us = last_us = None
    for core, kind, h, img in core_events(path, mode, warn=on_warning, overrides=overrides):
        if kind == "F":
            res = core.process_frame(img, h["capture_time_us"], h["seq"])
            core.search_new_tags(img)   # as the service does after each frame
            first_us = first_us if first_us is not None else h["capture_time_us"]
            last_us = h["capture_time_us"]
            if res.estimate is not None:
                results[h["seq"]] = res.estimate
            if on_result:
                on_result(res)
        elif kind == "C":
            core.coast(h["time_us"])
        elif kind == "E":
            live[h["seq"]] = h
    wall = time.perf_counter() - t0
    common = sorted(set(live) & set(results))
    dpos = [float(np.max(np.abs(results[s].position_ned - np.asarray(live[s]["position_ned"])))) for s in common]
    span = 0.0 if first_us is None else (last_us - first_us) * 1e-6
    return dict(frames=core.counters["frames"] if core else 0, estimates=len(results), live_estimates=len(live),
                compared=len(common), max_position_difference_m=max(dpos) if dpos else None,
                only_live=len(set(live) - set(results)), only_replay=len(set(results) - set(live)) if live else None,
                flight_s=span, wall_s=wall, speedup=span / wall if wall > 0 else None, final_state=core.state if core else None,
                warnings=warnings)


def configure(parser) -> None:
    parser.add_argument("file", help="recording (.mcap or .tnrec) written by tagnav record or service.record")
    parser.add_argument("--mode", choices=["tie", "ekf", "schmidt", "augmented"], default=None, help="replay with another filter than the live one")
    parser.add_argument("--json", dest="json_out", default=None, help="write the summary as JSON here")


def run(args) -> int:
    try:
        out = replay(args.file, args.mode, warn=lambda m: print(f"warning: {m}", file=sys.stderr))
    except (RecordError, OSError, ValueError) as exc:
        msg = describe_os_error(exc, args.file) if isinstance(exc, OSError) else str(exc)
        return error(msg if str(args.file) in msg else f"{args.file}: {msg}", EXIT_USAGE)
    print(json.dumps(out, indent=1))
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(out, indent=1))
    return 0

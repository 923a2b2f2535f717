"""A flight's video rendered and encoded before take-off, and its content-addressed cache.

The frames of a pre-encoded flight are the camera's grid, frame k at flight time k / rate
up to the flight's duration. A frame in a scenario's video dropout is neither rendered nor
encoded (as live); one in a reboot's silence (the planned reboot to ``reboot_silence_s``
after it) neither, and the encoders restart after each reboot when the PTS follows the
vehicle clock (as live: a new IDR on the new clock). Each camera is encoded by an
:class:`~link.fakevehicle.streamer.H264Streamer` of the live path's settings, whose packets
are kept (:meth:`~link.fakevehicle.streamer.H264Streamer.encode`) and sent later with the
flight's own stamps (``send_encoded``): the encoder's output does not depend on the PTS.

Cache: one file per flight video in a folder, named by a SHA-256 of everything that
determines the pixels and the encoder's settings: the scenario's, map's and cameras' files,
the true tag poses and mounts, the seed, install level, noise, duration, rate, reboots and
dropouts, the encoder's name, options and FFmpeg/PyAV versions, and the source of the
renderer, the streamer and the modules they read. A file is written whole (a temporary file
renamed), so two flights filling the same entry do not read half of one.

libx264 with a VBV cap (``bitrate_kbit_s``) and sliced threads does not give the same bytes
twice for the same frames, live or not; without a cap (the streamer's default) it does.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import struct
import tempfile
import time
from pathlib import Path
from typing import Any

import av
import numpy as np

from link.fakevehicle.camera import PlannedFrame, PreEncodedVideo, VehicleCamera
from link.fakevehicle.scenario import in_intervals
from link.fakevehicle.streamer import EncodedPacket, H264Streamer, pick_h264_encoder

log = logging.getLogger("tagnav.fakevehicle")

#: Bumped when the cache file's layout changes.
CACHE_FORMAT = 1
_MAGIC = b"TNPREENC"

#: The modules whose code decides the pixels and the encoding (their source is in the key).
_CODE = ("link/fakevehicle/render.py", "link/fakevehicle/streamer.py", "link/fakevehicle/camera.py",
         "link/fakevehicle/prerender.py", "link/fakevehicle/scenario.py", "link/fakevehicle/trajectory.py",
         "estimator/camera.py", "estimator/tagfamily.py", "estimator/tagmap.py", "estimator/lie.py",
         "estimator/frames.py")


def frame_plan(fv: VehicleCamera) -> list[PlannedFrame]:
    """The flight's camera grid with what the scenario and the options drop (module doc)."""
    rate = fv.sc.rate_hz
    n = int(np.floor(fv.duration * rate + 1e-9))
    restarts = not fv.camera_clock.independent
    silence = fv.opt.reboot_silence_s
    out = []
    for k in range(n + 1):
        t = k / rate
        segment = sum(1 for r in fv.reboot_plan if r <= t) if restarts else 0
        dropped = None
        if in_intervals(fv.sc.faults.video_dropouts, t):
            dropped = "fault"
        elif any(r <= t < r + silence for r in fv.reboot_plan):
            dropped = "reboot"
        out.append(PlannedFrame(t, segment, dropped))
    return out


def _file_digest(path: Path | None) -> str | None:
    if path is None:
        return None
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def cache_key(fv: VehicleCamera) -> str:
    """SHA-256 of everything that determines a flight's pixels and encoding (module doc)."""
    sc, o = fv.sc, fv.opt
    root = Path(__file__).resolve().parents[2]
    h = hashlib.sha256()

    def add(name: str, value: Any) -> None:
        h.update(name.encode() + b"=" + json.dumps(value, sort_keys=True, default=str).encode() + b";")

    add("format", CACHE_FORMAT)
    add("files", [_file_digest(p) for p in (sc.path, sc.map_path, sc.camera_path)]
        + [_file_digest(c.camera_path) for c in sc.extra_cameras])
    add("code", {p: _file_digest(root / p) if (root / p).is_file() else None for p in _CODE})
    for k, stages in enumerate(fv._cam_renderers):
        for t_move, r in stages:
            h.update(np.float64(t_move).tobytes() + np.ascontiguousarray(r.T_cv, dtype=float).tobytes())
            for tag in r.tags:
                h.update(struct.pack("<qd", tag.tag_id, tag.size) + np.ascontiguousarray(tag.T_it, dtype=float).tobytes())
        add(f"camera{k}", dict(seed=o.seed + 1000 * k, size=fv.camera_sizes()[k]))
    add("flight", dict(scenario=sc.name, seed=o.seed, install=o.install_level, noise=o.noise_sigma,
                       duration=fv.duration, rate=sc.rate_hz, realism=repr(sc.camera_realism),
                       frames=[(f.t, f.segment, f.dropped) for f in frame_plan(fv)]))
    add("encoder", dict(name=pick_h264_encoder(), settings=fv.encoder_settings(), av=av.__version__,
                        libs={k: list(v) for k, v in sorted(av.library_versions.items())}))
    return h.hexdigest()


def encode_flight(fv: VehicleCamera, key: str = "") -> PreEncodedVideo:
    """Render and encode the whole flight's video, every camera, in the live path's order."""
    frames = frame_plan(fv)
    sizes = fv.camera_sizes()
    segments = 1 + max((f.segment for f in frames), default=0)
    packets: list[list[list[EncodedPacket]]] = [[[] for _ in frames] for _ in sizes]
    flush: list[list[list[EncodedPacket]]] = [[] for _ in sizes]
    render_ms: list[float] = []
    for seg in range(segments):
        encoders = [H264Streamer("udp://127.0.0.1:9", width=w, height=h, fps=fv.sc.rate_hz, **fv.encoder_settings())
                    for (w, h) in sizes]
        try:
            for i, fr in enumerate(frames):
                if fr.segment != seg or fr.dropped is not None:
                    continue
                T_vi = fv.truth(fr.t)["T_vi"]
                pts_us = int(round(fr.t * 1e6))
                for c, enc in enumerate(encoders):
                    t_r = time.perf_counter()
                    img = fv.image(c, fr.t, T_vi)
                    if c == 0:
                        render_ms.append((time.perf_counter() - t_r) * 1e3)
                    packets[c][i] = enc.encode(img, pts_us)
        finally:
            for c, enc in enumerate(encoders):
                flush[c].append(enc.flush_encoded())
    return PreEncodedVideo(key, frames, packets, flush, render_ms)


# ---------------------------------------------------------------- the cache file
def _write(path: Path, video: PreEncodedVideo) -> None:
    blob = bytearray()
    index: list[list[list[list[int]]]] = []

    def put(pkts: list[EncodedPacket]) -> list[list[int]]:
        rows = []
        for p in pkts:
            rows.append([len(blob), len(p.data), int(p.keyframe), p.pts_offset, p.dts_offset])
            blob.extend(p.data)
        return rows

    index = [[put(f) for f in cam] for cam in video.packets]
    flush = [[put(f) for f in cam] for cam in video.flush]
    header = json.dumps(dict(format=CACHE_FORMAT, key=video.key, render_ms=video.render_ms, blob_bytes=len(blob),
                             frames=[[f.t, f.segment, f.dropped] for f in video.frames],
                             packets=index, flush=flush)).encode()
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(_MAGIC + struct.pack("<Q", len(header)) + header + bytes(blob))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _read(path: Path, key: str) -> PreEncodedVideo | None:
    """The cached video of ``key``, or None when the file is not one (it is then encoded again)."""
    data = path.read_bytes()
    if data[:len(_MAGIC)] != _MAGIC or len(data) < len(_MAGIC) + 8:
        return None
    (n,) = struct.unpack_from("<Q", data, len(_MAGIC))
    start = len(_MAGIC) + 8
    try:
        header = json.loads(data[start:start + n])
    except ValueError:
        return None
    if header.get("format") != CACHE_FORMAT or header.get("key") != key or \
            header.get("blob_bytes") != len(data) - start - n:
        return None
    blob = memoryview(data)[start + n:]

    def get(rows: list[list[int]]) -> list[EncodedPacket]:
        return [EncodedPacket(bytes(blob[o:o + ln]), bool(kf), po, do) for o, ln, kf, po, do in rows]

    frames = [PlannedFrame(float(t), int(s), d) for t, s, d in header["frames"]]
    return PreEncodedVideo(key, frames, [[get(f) for f in cam] for cam in header["packets"]],
                           [[get(f) for f in cam] for cam in header["flush"]], list(header["render_ms"]))


def load_or_encode(fv: VehicleCamera, cache_dir: str | os.PathLike[str] | None) -> tuple[PreEncodedVideo, dict[str, Any]]:
    """The flight's pre-encoded video, from ``cache_dir`` when it holds it (else encoded and
    stored there; None: no cache), and what it took: dict(cache=hit|miss|off, seconds=, key=)."""
    t0 = time.perf_counter()
    key = cache_key(fv)
    path = None
    if cache_dir is not None:
        folder = Path(cache_dir)
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"fake vehicle video cache {str(cache_dir)!r}: cannot create the folder: {exc}") from None
        path = folder / f"{key}.tnvideo"
        if path.is_file():
            video = _read(path, key)
            if video is not None:
                return video, dict(cache="hit", seconds=round(time.perf_counter() - t0, 3), key=key)
    video = encode_flight(fv, key)
    if path is not None:
        _write(path, video)
    return video, dict(cache="off" if path is None else "miss", seconds=round(time.perf_counter() - t0, 3), key=key)

"""Flight recordings as MCAP: the estimation core's inputs and the live outputs, viewable in
Foxglove and replayable exactly (``service.record = "flight.mcap"``, ``tagnav replay``).

Channels (JSON message encoding, JSON-schema schemas; the ``foxglove.*`` ones are Foxglove's
well-known schemas, docs.foxglove.dev "Message schemas"):

- ``/camera/h264`` (``foxglove.CompressedVideo``): every H.264 access unit the service's
  decoder was fed (Annex B, format ``h264``);
- ``/tagnav/video/au`` (``tagnav.AccessUnit``): per access unit its index, the decoder epoch
  and the seqs of the frames it yielded;
- ``/camera/image`` (``foxglove.CompressedImage``): a processed frame as PNG, for sources that
  are not H.264 over UDP/RTP;
- ``/camera/annotations`` (``foxglove.ImageAnnotations``): the tags detected in each processed
  frame, in the video's (distorted) pixels (used: green, else red);
- ``/tagnav/pose`` (``foxglove.PoseInFrame``): each estimate sent, in frame ``ned``;
- ``/tagnav/estimate`` (``tagnav.Estimate``): the same with its 6x6 covariance and reset
  counter (the replay's reference);
- ``/tagnav/twist``, ``/tagnav/frame``, ``/tagnav/coast``: the core's inputs;
- ``/tagnav/status`` (``tagnav.Status``): the service status, 1 Hz;
- ``/mavlink/in`` (``tagnav.MavlinkBytes``): the MAVLink bytes received from the vehicle, as
  received (``MavlinkLink(on_raw=...)``).

The metadata record ``tagnav.meta`` carries the config (JSON) and the calibration and map
texts, also attached as files for a viewer. Messages are written in the order the core saw
them (log times strictly increasing); the replay reads the core's channels in file order
and decodes the video channel alongside with a decoder made as the live one
(``link.video.source._make_decoder``), so it feeds the core the very pixels it had live.

The channels and their checks are in gcs/mcap_schema.py, the reader in gcs/mcap_read.py (both
re-exported here).
"""
from __future__ import annotations

import base64
import json
import time
from pathlib import Path

import numpy as np

from gcs.mcap_read import (chunk_records, decompress_chunk, is_mcap, iter_messages, meta_from_metadata, records,
                           validate, video_frames)
from gcs.mcap_schema import (CORE_TOPICS, MAX_CHANNELS, MAX_CHUNK_UNCOMPRESSED, MAX_MESSAGE, MAX_RECORD,
                             MAX_SMALL_MESSAGE, MCAP_MAGIC, META_NAME, PROFILE, SCHEMAS, TOPICS, VIDEO_TOPICS,
                             check_message)
from gcs.recording import MAX_META_HEADER, QueuedWriter, RecordError, recorded_camera, recording_meta

__all__ = [  # the writer, and the channels and reader re-exported
    "McapRecorder",
    "CORE_TOPICS", "MAX_CHANNELS", "MAX_CHUNK_UNCOMPRESSED", "MAX_MESSAGE", "MAX_RECORD", "MAX_SMALL_MESSAGE",
    "MCAP_MAGIC", "META_NAME", "PROFILE", "SCHEMAS", "TOPICS", "VIDEO_TOPICS", "check_message",
    "chunk_records", "decompress_chunk", "is_mcap", "iter_messages", "meta_from_metadata", "records", "validate",
    "video_frames",
]


def _stamp(us: int | None, fallback_ns: int) -> dict:
    ns = fallback_ns if us is None else int(us) * 1000
    ns = max(ns, 0)
    return dict(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _quat_from_rpy(rpy) -> dict:
    """ZYX Euler angles (the MAVLink attitude convention) as a unit quaternion."""
    r, p, y = (float(a) / 2 for a in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return dict(w=cr * cp * cy + sr * sp * sy, x=sr * cp * cy - cr * sp * sy,
                y=cr * sp * cy + sr * cp * sy, z=cr * cp * sy - sr * sp * cy)


class McapRecorder(QueuedWriter):
    """The MCAP twin of ``gcs.record.Recorder`` (same calls, in the same places of the
    service), plus ``access_unit`` (the video source's hook), ``detections`` and ``status``.

    video: ``"h264"`` when the service's video source hands over its access units
    (``on_access_unit``), else ``"png"``: each processed frame is stored as a PNG image.
    All encoding and writing happens in the recorder's own thread, in call order."""

    def __init__(self, path, cfg, video: str = "h264", meta: dict | None = None):
        from mcap.writer import CompressionType, Writer

        if video not in ("h264", "png"):
            raise ValueError(f"McapRecorder video={video!r}: expected 'h264' or 'png'")
        self.path = Path(path)
        self.video = video
        if meta is None:
            meta = recording_meta(cfg)
        files = meta["files"]  # (a converted .tnrec hands over its checked meta record)
        self._meta = {"config": json.dumps(meta["config"])}
        for k, f in files.items():
            self._meta[f"{k}.path"] = f["path"]
            self._meta[f"{k}.text"] = f["text"]
        # the annotations are drawn on the video: the detections' ideal corners back to its pixels
        try:
            self._camera = recorded_camera(meta, source=files["camera.calibration"]["path"])
        except (KeyError, ValueError):   # the service refuses such a calibration before it records
            self._camera = None
        if sum(len(v.encode()) for v in self._meta.values()) > MAX_META_HEADER:
            raise RecordError(f"{self.path}: the calibration and map texts exceed {MAX_META_HEADER} bytes; "
                              "a recording cannot hold them")
        self._f = open(self.path, "wb")
        self._w = Writer(self._f, compression=CompressionType.ZSTD)
        self._w.start(profile=PROFILE, library="tagnav")
        self._channels = {}
        for topic, schema in TOPICS.items():
            sid = self._w.register_schema(schema, "jsonschema", json.dumps(SCHEMAS[schema]).encode())
            self._channels[topic] = self._w.register_channel(topic, "json", sid)
        # metadata and attachments first: the replay needs the meta before any message
        self._w.add_metadata(META_NAME, self._meta)
        now = time.time_ns()
        for k, f in files.items():
            self._w.add_attachment(now, now, f"{k}{Path(f['path']).suffix}", "text/plain", f["text"].encode())
        self._last_ns = 0
        self._seq = 0
        self._au_index = 0
        self.frames = 0
        self.errors = 0
        self._start_writer()

    # -- calls from the service's threads: stamp and queue ------------------------------------
    def _put(self, topic: str, msg, png=None) -> None:
        with self._lock:  # log times strictly increasing in queue order, across threads
            ns = max(time.time_ns(), self._last_ns + 1)
            self._last_ns = ns
            self._q.put((topic, msg, ns, png))

    def access_unit(self, data: bytes, pts, capture_time_us, seqs, epoch: int) -> None:
        """``link.video.VideoSource(on_access_unit=...)``: one AU fed to the live decoder."""
        if self.video != "h264":
            return
        with self._lock:
            index = self._au_index
            self._au_index += 1
        self._put("/camera/h264", dict(capture_time_us=capture_time_us, data=bytes(data)))
        self._put("/tagnav/video/au", dict(index=index, epoch=int(epoch), pts=None if pts is None else int(pts),
                                           seqs=[int(s) for s in seqs]))

    def twist(self, tw) -> None:
        self._put("/tagnav/twist", dict(time_us=int(tw.time_us), v_body=tw.v_body.tolist(),
                                        w_body=tw.w_body.tolist(), source=tw.source))

    def frame(self, frame) -> None:
        self.frames += 1
        h = dict(seq=int(frame.seq), capture_time_us=int(frame.capture_time_us), video=self.video)
        if self.video == "png":  # the image just before its frame record: the replay pairs them
            self._put("/camera/image", dict(capture_time_us=h["capture_time_us"]), png=frame.image)
        self._put("/tagnav/frame", h)

    def coast(self, time_us: int) -> None:
        self._put("/tagnav/coast", dict(time_us=int(time_us)))

    def estimate(self, seq: int, est) -> None:
        e = dict(seq=int(seq), time_us=int(est.time_us), position_ned=np.asarray(est.position_ned).tolist(),
                 rpy=np.asarray(est.rpy).tolist(), covariance=np.asarray(est.covariance).tolist(),
                 reset_counter=int(est.reset_counter))
        self._put("/tagnav/estimate", e)
        pos = e["position_ned"]
        self._put("/tagnav/pose", dict(timestamp=_stamp(e["time_us"], 0), frame_id="ned", pose=dict(
            position=dict(x=pos[0], y=pos[1], z=pos[2]), orientation=_quat_from_rpy(e["rpy"]))))

    def detections(self, res) -> None:
        """The tags detected in a processed frame, as image annotations on the video."""
        if res.seq < 0:
            return
        ts = _stamp(res.capture_time_us, 0)
        green, red = dict(r=0.1, g=0.9, b=0.2, a=1.0), dict(r=0.95, g=0.2, b=0.1, a=1.0)
        points, texts = [], []
        for d in res.detections:
            c = d["corners"] if self._camera is None else self._camera.distort(d["corners"]).tolist()
            col = green if d.get("used") else red
            points.append(dict(timestamp=ts, type=2, points=[dict(x=float(x), y=float(y)) for x, y in c],
                               outline_color=col, outline_colors=[], fill_color=dict(r=0, g=0, b=0, a=0),
                               thickness=2.0))
            texts.append(dict(timestamp=ts, position=dict(x=float(c[0][0]), y=float(c[0][1]) - 4.0),
                              text=f"tag {d['id']}", font_size=14.0, text_color=col,
                              background_color=dict(r=0, g=0, b=0, a=0.5)))
        self._put("/camera/annotations", dict(circles=[], points=points, texts=texts))

    def status(self, status: dict) -> None:
        self._put("/tagnav/status", status)

    def mavlink(self, data: bytes) -> None:
        """``link.mavlink.MavlinkLink(on_raw=...)``: bytes received from the vehicle."""
        self._put("/mavlink/in", dict(data=bytes(data)))

    # -- the writer thread ----------------------------------------------------------------
    def _writer(self) -> None:
        import cv2

        while True:
            item = self._q.get()
            if item is None:
                return
            topic, msg, ns, png = item
            try:
                if topic == "/mavlink/in":
                    msg = dict(timestamp=_stamp(None, ns), data=base64.b64encode(msg["data"]).decode("ascii"))
                elif topic in ("/camera/h264", "/camera/image"):
                    if png is not None:
                        ok, buf = cv2.imencode(".png", png, [cv2.IMWRITE_PNG_COMPRESSION, 1])
                        if not ok:
                            raise ValueError("PNG encoding failed")
                        data, fmt = buf.tobytes(), "png"
                    else:
                        data, fmt = msg["data"], "h264"
                    msg = dict(timestamp=_stamp(msg["capture_time_us"], ns), frame_id="camera",
                               data=base64.b64encode(data).decode("ascii"), format=fmt)
                raw = json.dumps(msg, default=str, allow_nan=False).encode()
            except (ValueError, TypeError):
                self.errors += 1   # e.g. a non-finite number in a status: that message only
                continue
            self._seq += 1
            self._w.add_message(self._channels[topic], log_time=ns, publish_time=ns, data=raw, sequence=self._seq)

    thread_name = "tagnav-mcap-recorder"
    unfinished = "the recording ends without its MCAP summary (replay reads it to its last complete chunk)"

    def _finish(self) -> None:
        self._w.finish()
        self._f.close()


# ---------------------------------------------------------------------------- reading



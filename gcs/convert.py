"""``tagnav convert SRC DST``: a ``.tnrec`` recording (gcs/record.py) as MCAP (gcs/mcap_record.py),
for Foxglove; the converted file replays like one recorded as MCAP. An MCAP recording is read
as well (gcs/recording_read.py), to re-encode its frames (``--video png`` or ``h264``).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from estimator.timebase import us_to_ticks

from gcs.cli import EXIT_USAGE, describe_os_error, error
from gcs.mcap_record import McapRecorder
from gcs.recording_read import read_recording
from gcs.recording import RecordError


def convert(src, dst, video: str = "h264", warn=None) -> dict:
    """A ``.tnrec`` recording as MCAP. ``video="h264"``: the frames re-encoded with libx264
    (PyAV), near-lossless (qp 4), so a replay is close to, not exactly, the live run; ``"png"``:
    the frames as lossless PNG, whose replay is exact."""
    from types import SimpleNamespace

    rec = enc = None
    counts = dict(frames=0, twists=0, estimates=0, coasts=0)
    try:
        for kind, h, img in read_recording(src, warn=warn):
            if kind == "M":
                rec = McapRecorder(dst, None, video=video, meta=h)
                continue
            assert rec is not None   # read_recording yields the meta record first
            if kind == "T":
                rec.twist(SimpleNamespace(time_us=h["time_us"], v_body=np.asarray(h["v_body"], float),
                                          w_body=np.asarray(h["w_body"], float), source=h["source"]))
                counts["twists"] += 1
            elif kind == "C":
                rec.coast(h["time_us"])
                counts["coasts"] += 1
            elif kind == "E":
                rec.estimate(h["seq"], SimpleNamespace(**{k: h[k] for k in ("time_us", "position_ned", "rpy",
                                                                           "covariance", "reset_counter")}))
                counts["estimates"] += 1
            elif kind == "F":
                frame = SimpleNamespace(seq=h["seq"], capture_time_us=h["capture_time_us"], image=img)
                if video == "h264":
                    enc = enc or _encoder(img.shape, src)
                    _encode(enc, rec, frame, src)
                rec.frame(frame)
                counts["frames"] += 1
    finally:
        if rec is not None:
            rec.close()
    assert rec is not None   # read_recording raises on a recording without a meta record
    return dict(counts, video=video, bytes_in=Path(src).stat().st_size, bytes_out=Path(dst).stat().st_size)


def _encoder(shape, src):
    from fractions import Fraction

    import av

    h, w = shape
    if w % 2 or h % 2:
        raise RecordError(f"{src}: frames of {w} x {h} pixels; H.264 needs even sides (use --video png)")
    enc = av.CodecContext.create("libx264", "w")
    enc.width, enc.height, enc.pix_fmt = w, h, "yuv420p"
    enc.time_base = Fraction(1, 90000)
    # one access unit out per frame in (no lookahead, no B-frames), a keyframe with its SPS each second
    enc.options = {"tune": "zerolatency", "preset": "veryfast", "qp": "4", "g": "30", "bf": "0"}
    enc.open()
    return enc


def _encode(enc, rec, frame, src) -> None:
    import av

    if frame.image.shape != (enc.height, enc.width):
        raise RecordError(f"{src}: frame {frame.seq} is {frame.image.shape[::-1]} pixels, the first was "
                          f"{(enc.width, enc.height)}; H.264 needs one size (use --video png)")
    vf = av.VideoFrame.from_ndarray(frame.image, format="gray").reformat(format="yuv420p")
    vf.pts = us_to_ticks(frame.capture_time_us)
    packets = enc.encode(vf)
    if len(packets) != 1:
        raise RecordError(f"{src}: frame {frame.seq}: the encoder gave {len(packets)} access units, expected 1")
    rec.access_unit(bytes(packets[0]), packets[0].pts, frame.capture_time_us, [frame.seq], 0)


def configure(parser) -> None:
    parser.add_argument("src", help="recording to convert (.tnrec)")
    parser.add_argument("dst", help="MCAP file to write (.mcap)")
    parser.add_argument("--video", choices=["h264", "png"], default="h264",
                        help="frames re-encoded as H.264 (small; replay close to the live run) or as lossless PNG "
                             "(replay exact); default h264")


def run(args) -> int:
    if Path(args.dst).suffix.lower() != ".mcap":
        return error(f"{args.dst}: expected a file ending in .mcap", EXIT_USAGE)
    try:
        out = convert(args.src, args.dst, args.video, warn=lambda m: print(f"warning: {m}", file=sys.stderr))
    except (RecordError, OSError, ValueError) as exc:
        msg = describe_os_error(exc, args.src) if isinstance(exc, OSError) else str(exc)
        return error(msg if str(args.src) in msg else f"{args.src}: {msg}", EXIT_USAGE)
    print(json.dumps(out, indent=1))
    return 0

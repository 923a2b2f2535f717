"""The MCAP recording's channels as TagNav writes them (topics, JSON schemas, the size bounds
of records and messages) and the check of a message read back against them, shared by the
writer (gcs/mcap_record.py) and the reader (gcs/mcap_read.py)."""
from __future__ import annotations

from gcs.recording import MAX_FRAME_PAYLOAD, MAX_HEADER, check_record, is_int

MCAP_MAGIC = b"\x89MCAP0\r\n"
PROFILE = ""          # no ROS profile: plain JSON channels
META_NAME = "tagnav.meta"

_TIME = {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                          "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_VEC2 = {"type": "object", "properties": {k: {"type": "number"} for k in "xy"}}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}}
_NUMS = {"type": "array", "items": {"type": "number"}}

SCHEMAS = {
    "foxglove.CompressedVideo": {"type": "object", "properties": {
        "timestamp": _TIME, "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"}, "format": {"type": "string"}}},
    "foxglove.CompressedImage": {"type": "object", "properties": {
        "timestamp": _TIME, "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"}, "format": {"type": "string"}}},
    "foxglove.PoseInFrame": {"type": "object", "properties": {
        "timestamp": _TIME, "frame_id": {"type": "string"},
        "pose": {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}}},
    "foxglove.ImageAnnotations": {"type": "object", "properties": {
        "circles": {"type": "array", "items": {"type": "object"}},
        "points": {"type": "array", "items": {"type": "object", "properties": {
            "timestamp": _TIME, "type": {"type": "integer"}, "points": {"type": "array", "items": _VEC2},
            "outline_color": _COLOR, "outline_colors": {"type": "array", "items": _COLOR},
            "fill_color": _COLOR, "thickness": {"type": "number"}}}},
        "texts": {"type": "array", "items": {"type": "object", "properties": {
            "timestamp": _TIME, "position": _VEC2, "text": {"type": "string"}, "font_size": {"type": "number"},
            "text_color": _COLOR, "background_color": _COLOR}}}}},
    "tagnav.AccessUnit": {"type": "object", "properties": {
        "index": {"type": "integer"}, "epoch": {"type": "integer"}, "pts": {"type": ["integer", "null"]},
        "seqs": {"type": "array", "items": {"type": "integer"}}}},
    "tagnav.Twist": {"type": "object", "properties": {
        "time_us": {"type": "integer"}, "v_body": _NUMS, "w_body": _NUMS, "source": {"type": "string"}}},
    "tagnav.Frame": {"type": "object", "properties": {
        "seq": {"type": "integer"}, "capture_time_us": {"type": "integer"},
        "video": {"type": "string", "enum": ["h264", "png"]}}},
    "tagnav.Coast": {"type": "object", "properties": {"time_us": {"type": "integer"}}},
    "tagnav.Estimate": {"type": "object", "properties": {
        "seq": {"type": "integer"}, "time_us": {"type": "integer"}, "position_ned": _NUMS, "rpy": _NUMS,
        "covariance": {"type": "array", "items": _NUMS}, "reset_counter": {"type": "integer"}}},
    "tagnav.Status": {"type": "object", "description": "the service status (docs/service.md)"},
    "tagnav.MavlinkBytes": {"type": "object", "description": "MAVLink bytes as the service received them "
                            "(one UDP datagram or serial read)", "properties": {
        "timestamp": _TIME, "data": {"type": "string", "contentEncoding": "base64"}}},
}

TOPICS = {
    "/camera/h264": "foxglove.CompressedVideo",
    "/tagnav/video/au": "tagnav.AccessUnit",
    "/camera/image": "foxglove.CompressedImage",
    "/camera/annotations": "foxglove.ImageAnnotations",
    "/tagnav/pose": "foxglove.PoseInFrame",
    "/tagnav/estimate": "tagnav.Estimate",
    "/tagnav/twist": "tagnav.Twist",
    "/tagnav/frame": "tagnav.Frame",
    "/tagnav/coast": "tagnav.Coast",
    "/tagnav/status": "tagnav.Status",
    "/mavlink/in": "tagnav.MavlinkBytes",
}
# the core's channels, with the .tnrec record kind whose checks (gcs.recording.check_record) they share
CORE_TOPICS = {"/tagnav/twist": b"T", "/tagnav/frame": b"F", "/tagnav/coast": b"C", "/tagnav/estimate": b"E"}
VIDEO_TOPICS = ("/camera/h264", "/tagnav/video/au")

# bounds on what a file may make the reader allocate
MAX_RECORD = MAX_FRAME_PAYLOAD + (1 << 20)      # one record (a chunk, an attachment, the metadata)
MAX_CHUNK_UNCOMPRESSED = 128 << 20
MAX_MESSAGE = 2 * MAX_FRAME_PAYLOAD              # base64 of a PNG or an access unit, plus JSON
MAX_SMALL_MESSAGE = MAX_HEADER                   # a core or access-unit message (a .tnrec header's bound)
MAX_CHANNELS = 256



def check_message(topic: str, msg) -> str | None:
    """What is wrong with a message TagNav reads back (None: nothing)."""
    if not isinstance(msg, dict):
        return f"message is a JSON {type(msg).__name__}, expected an object"
    kind = CORE_TOPICS.get(topic)
    if kind is not None:
        if kind == b"F" and msg.get("video") not in ("h264", "png"):
            return f"video: got {msg.get('video')!r}, expected 'h264' or 'png'"
        return check_record(kind, msg, None)
    if topic in ("/camera/h264", "/camera/image"):
        if not isinstance(msg.get("data"), str) or not isinstance(msg.get("format"), str):
            return "expected string 'data' (base64) and 'format'"
        want = "h264" if topic == "/camera/h264" else "png"
        if msg["format"] != want:
            return f"format: got {msg['format']!r}, expected {want!r}"
    elif topic == "/tagnav/video/au":
        seqs = msg.get("seqs")
        if not (is_int(msg.get("index")) and is_int(msg.get("epoch"))):
            return "expected integer 'index' and 'epoch'"
        if msg.get("pts") is not None and not is_int(msg["pts"]):
            return f"pts: got {_short(msg['pts'])}, expected null or a 64-bit integer (90 kHz ticks)"
        if not (isinstance(seqs, list) and len(seqs) <= 64 and all(is_int(s) for s in seqs)):
            return f"seqs: got {seqs!r}, expected a list of at most 64 integers"
    return None


def _short(value) -> str:
    r = repr(value)
    return r if len(r) <= 40 else r[:37] + "..."



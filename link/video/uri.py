"""Video source URIs: what a URI names and which timestamps it can have."""
from __future__ import annotations

from typing import Any
from urllib.parse import parse_qs, urlparse

from link.video.rtp import parse_sdp_payload_type
from link.video.rtsp import split_rtsp_uri

TIMESTAMPS = ("stream", "arrival", "mapped")
UDP_FORMATS = {"ts": "mpegts", "mpegts": "mpegts", "rtp": "rtp"}  # udp://...?format=


def default_timestamps(uri: str) -> str:
    """``timestamps`` when none is given: ``mapped`` for RTSP (a camera's own clock), else ``stream``."""
    return "mapped" if uri.startswith("rtsp://") else "stream"


def check_timestamps(uri: str, timestamps: str) -> None:
    """ValueError for a ``timestamps`` mode the source cannot have."""
    if uri.startswith("rtsp://") and timestamps == "stream":
        raise ValueError(f"video source {uri!r}: timestamps 'stream' cannot be used with RTSP: an RTSP session's "
                         f"RTP timestamps start at a random value (RFC 3550 section 5.1), never on the vehicle "
                         f"clock; use 'mapped' (the default for rtsp://) or 'arrival'")



def parse_uri(uri: str) -> tuple[str, Any, dict]:
    """(kind, target, query) of a video URI; ValueError naming the URI and what was expected."""
    if uri.startswith(("udp://", "rtp://")):
        u = urlparse(uri)
        try:
            port = u.port
        except ValueError:
            port = None
        if not u.hostname or port is None:
            raise ValueError(f"video uri {uri!r}: expected {u.scheme}://HOST:PORT (port 0..65535)")
        query = parse_qs(u.query)
        if u.scheme == "rtp" and "pt" in query:
            _rtp_payload_type({"pt": query["pt"]}, uri)
        if u.scheme == "udp" and "format" in query and query["format"][0].lower() not in UDP_FORMATS:
            raise ValueError(f"video uri {uri!r}: format={query['format'][0]!r}, expected ts or rtp (leave it out "
                             f"to tell them apart by the first datagrams)")
        rtcp_feedback(query, uri)
        return u.scheme, (u.hostname, port), query
    if uri.startswith("rtsp://"):
        _, transport, address, _, _ = split_rtsp_uri(uri)
        return "rtsp", address, {"transport": [transport]}
    if uri.startswith("v4l2:"):
        return "v4l2", uri[5:] or "/dev/video0", {}
    if uri.startswith("zenoh:"):
        key = uri[6:]
        if not key or any(chunk.startswith("@") for chunk in key.split("/")):
            raise ValueError(f"video uri {uri!r}: expected zenoh:KEY (no chunk starting with '@')")
        return "zenoh", key, {}
    if uri.startswith("file:"):
        return "file", uri[5:], {}
    if "://" in uri:
        raise ValueError(f"video uri {uri!r}: unknown scheme (udp://, rtp://, rtsp://, file:, v4l2:, zenoh:)")
    return "file", uri, {}


def rtcp_feedback(query: dict, uri: str) -> str | tuple[str, int]:
    """Where an RTP stream's receiver sends its key-frame requests (RTCP PLI, RFC 4585), from
    ``?rtcp=``: ``source`` (the default: the address the RTP comes from, symmetric RTP with
    RTCP on the same port, RFC 4961 and RFC 5761), ``source+1`` (the port above it, RFC 3550's
    pair), ``HOST:PORT``, or ``off``."""
    value = query.get("rtcp", ["source"])[0].strip().lower()
    if value in ("source", "source+1", "off"):
        return value
    host, _, port = value.rpartition(":")
    if host and port.isdigit() and 0 < int(port) < 65536:
        return host, int(port)
    raise ValueError(f"video uri {uri!r}: rtcp={query['rtcp'][0]!r}, expected source, source+1, HOST:PORT or off "
                     f"(where the RTP receiver sends its key-frame requests)")


def _rtp_payload_type(query: dict, uri: str) -> int | None:
    if "pt" in query:
        try:
            pt = int(query["pt"][0])
        except ValueError:
            pt = -1
        if not 0 <= pt <= 127:
            raise ValueError(f"video uri {uri!r}: pt={query['pt'][0]!r}, expected an RTP payload type 0..127")
        return pt
    if "sdp" in query:
        path = query["sdp"][0]
        try:
            text = open(path, encoding="utf-8").read()
        except OSError as exc:
            raise ValueError(f"video uri {uri!r}: cannot read sdp file {path!r}: {exc}") from exc
        return parse_sdp_payload_type(text, path)
    return None



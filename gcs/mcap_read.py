"""Reading an MCAP recording TagNav wrote (gcs/mcap_record.py): its messages in file order, the
core's records, the recorded video decoded as live, and a whole-file check.

A recording is input from outside: :func:`iter_messages` bounds every record before reading
it, checks chunk sizes before decompressing and decompresses no more than a chunk declares
(zstd or lz4), checks every channel's schema and every message against what TagNav writes, and
a file cut short ends after its last complete record with a warning. Nothing in a file is used
as a path.
"""
from __future__ import annotations

import base64
import io
import json
import logging
import struct
from pathlib import Path

import numpy as np

from gcs.mcap_schema import (CORE_TOPICS, MAX_CHANNELS, MAX_CHUNK_UNCOMPRESSED, MAX_MESSAGE, MAX_RECORD, MAX_SMALL_MESSAGE,
                            MCAP_MAGIC, META_NAME, SCHEMAS, TOPICS, VIDEO_TOPICS, check_message)
from gcs.recording import (
    MAX_FRAME_PAYLOAD,
    MAX_META_HEADER,
    META_FILES,
    RecordError,
    check_image,
    check_record,
    image_limits,
    reject_constant,
)
from link.video.gray import to_gray


def is_mcap(path) -> bool:
    with open(path, "rb") as f:
        return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC


def iter_messages(path, topics=None, warn=None):
    """Yield ``(topic, message, log_time_ns)`` in file order, ``message`` the parsed JSON,
    from an MCAP recording TagNav wrote; ``("meta", meta, 0)`` first, the meta in the shape
    of a ``.tnrec`` meta record (checked by ``gcs.recording.check_record``).

    Every record length is bounded before it is read and every chunk's size before it is
    decompressed; channels must carry TagNav's topics with their schemas. A file that ends
    inside a record ends the stream after the last complete one, with one ``warn(msg)``.
    Anything else malformed raises RecordError naming the file, the byte offset and what."""
    import zstandard
    from mcap import records as R
    from mcap.data_stream import ReadDataStream
    from mcap.exceptions import McapError

    path = Path(path)
    warn = warn or logging.getLogger("tagnav.record").warning
    size = path.stat().st_size
    parsers = {0x01: R.Header, 0x02: R.Footer, 0x03: R.Schema, 0x04: R.Channel, 0x05: R.Message,
               0x06: R.Chunk, 0x09: R.Attachment, 0x0C: R.Metadata, 0x0F: R.DataEnd}
    schemas: dict[int, object] = {}
    channels: dict[int, str] = {}
    meta_seen = False
    with open(path, "rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise RecordError(f"{path}: not an MCAP file (bad magic)")
        offset = len(MCAP_MAGIC)

        def fail(msg: str):
            raise RecordError(f"{path}: MCAP record at byte {offset}: {msg}") from None

        def message(rec):
            nonlocal meta_seen
            topic = channels.get(rec.channel_id)
            if topic is None:
                fail(f"message on channel {rec.channel_id}, which no channel record declared")
            if not meta_seen:
                fail(f"message on {topic} before the {META_NAME} metadata record")
            if topics is not None and topic not in topics:
                return None
            limit = MAX_SMALL_MESSAGE if topic in CORE_TOPICS or topic == "/tagnav/video/au" else MAX_MESSAGE
            if len(rec.data) > limit:
                fail(f"{topic}: message of {len(rec.data)} bytes; at most {limit} allowed")
            try:
                msg = json.loads(str(rec.data, "utf-8"), parse_constant=reject_constant)
            except (UnicodeDecodeError, ValueError, RecursionError) as exc:
                fail(f"{topic}: message is not valid JSON ({exc})")
            problem = check_message(topic, msg)
            if problem:
                fail(f"{topic}: {problem}")
            return topic, msg, int(rec.log_time)

        def parse(records):
            nonlocal meta_seen
            for rec in records:
                if isinstance(rec, R.Schema):
                    if rec.name not in SCHEMAS or rec.encoding != "jsonschema":
                        fail(f"schema {rec.name!r} ({rec.encoding!r}): not one TagNav writes")
                    schemas[rec.id] = rec.name
                elif isinstance(rec, R.Channel):
                    want = TOPICS.get(rec.topic)
                    if want is None or schemas.get(rec.schema_id) != want or rec.message_encoding != "json":
                        fail(f"channel {rec.topic!r} (schema {schemas.get(rec.schema_id)!r}, "
                             f"{rec.message_encoding!r}): expected one of TagNav's topics with its JSON schema")
                    if len(channels) >= MAX_CHANNELS and rec.id not in channels:
                        fail(f"more than {MAX_CHANNELS} channels")
                    channels[rec.id] = rec.topic
                elif isinstance(rec, R.Metadata) and rec.name == META_NAME:
                    if meta_seen:
                        fail(f"a second {META_NAME} metadata record")
                    meta = meta_from_metadata(rec.metadata, fail)
                    meta_seen = True
                    yield "meta", meta, 0
                elif isinstance(rec, R.Message):
                    out = message(rec)
                    if out is not None:
                        yield out

        while True:
            head = f.read(9)
            if not head:
                return warn(f"{path}: ends at byte {offset} without an MCAP footer: "
                            "the recording ends after the last complete record")
            if len(head) < 9:
                return _truncated(warn, path, offset, "record header")
            op, length = struct.unpack("<BQ", head)
            if length > MAX_RECORD:
                fail(f"record (opcode 0x{op:02x}) of {length} bytes; at most {MAX_RECORD} allowed")
            if length > size - offset - 9:
                return _truncated(warn, path, offset, f"record (opcode 0x{op:02x})")
            body = f.read(length)
            cls = parsers.get(op)
            try:
                if cls is R.Footer:
                    return
                if cls is None:     # indexes, statistics, summary offsets: not needed in file order
                    recs = []
                else:
                    stream = ReadDataStream(io.BytesIO(body))
                    rec = cls.read(stream, length) if cls is R.Message else cls.read(stream)
                    if isinstance(rec, R.Chunk):
                        if rec.compression not in ("", "zstd", "lz4"):
                            fail(f"chunk compression {rec.compression!r}; expected zstd, lz4 or none")
                        if rec.uncompressed_size > MAX_CHUNK_UNCOMPRESSED:
                            fail(f"chunk of {rec.uncompressed_size} bytes uncompressed; "
                                 f"at most {MAX_CHUNK_UNCOMPRESSED} allowed")
                        recs = chunk_records(rec, fail)
                    else:
                        recs = [rec]
                yield from parse(recs)
            except (McapError, struct.error, UnicodeDecodeError, zstandard.ZstdError,
                    ValueError, KeyError, IndexError) as exc:
                if isinstance(exc, RecordError):
                    raise
                fail(f"malformed (opcode 0x{op:02x}): {type(exc).__name__}: {exc}")
            offset += 9 + length


def decompress_chunk(rec, fail) -> bytes:
    """A chunk's records as bytes, decompressed with its declared size as the cap: at most that
    size + 1 bytes are ever produced (a zstd or lz4 frame header that declares more is not
    believed; neither library is asked to allocate what the frame says), and a chunk that
    decompresses to another size than it declares, or fails its CRC, is refused."""
    import zlib

    declared = rec.uncompressed_size
    if rec.compression == "":
        out = rec.data
    else:
        if rec.compression == "zstd":
            import zstandard

            # the window is what the decoder allocates: what the chunk's own size needs, or the
            # 8 MiB a streaming encoder (Go's mcap writer) declares whatever the size
            window = max(8 << 20, 1 << max(declared - 1, 1).bit_length())
            reader = zstandard.ZstdDecompressor(max_window_size=window).stream_reader(
                io.BytesIO(rec.data), read_across_frames=True)
        else:
            import lz4.frame

            reader = lz4.frame.LZ4FrameFile(io.BytesIO(rec.data), mode="rb")
        parts, n = [], 0
        try:
            with reader:
                while n <= declared:
                    part = reader.read(declared + 1 - n)
                    if not part:
                        break
                    parts.append(part)
                    n += len(part)
        except (RuntimeError, EOFError, OSError) as exc:   # lz4's errors (zstd's: zstandard.ZstdError)
            fail(f"{rec.compression} chunk does not decompress ({type(exc).__name__}: {exc})")
        out = b"".join(parts)
        del parts
    if len(out) > declared:
        fail(f"{rec.compression} chunk decompresses to more than the {declared} bytes it declares "
             "(its frame is not believed: the file is refused)")
    if len(out) != declared:
        fail(f"chunk decompresses to {len(out)} bytes; it declares {declared}")
    if rec.uncompressed_crc and zlib.crc32(out) != rec.uncompressed_crc:
        fail(f"chunk CRC mismatch (computed {zlib.crc32(out):#010x}, declared {rec.uncompressed_crc:#010x})")
    return out


def chunk_records(rec, fail):
    """The schema, channel and message records of a chunk, one at a time (a chunk of a million
    small messages is not a list of a million objects), each length checked against the chunk."""
    from mcap import records as R
    from mcap.data_stream import ReadDataStream

    data = memoryview(decompress_chunk(rec, fail))
    parsers = {0x03: R.Schema, 0x04: R.Channel, 0x05: R.Message}
    pos = 0
    while pos < len(data):
        if len(data) - pos < 9:
            fail(f"chunk ends inside a record header at chunk byte {pos}")
        op, length = struct.unpack_from("<BQ", data, pos)
        if length > len(data) - pos - 9:
            fail(f"record (opcode 0x{op:02x}) of {length} bytes at chunk byte {pos} runs past the chunk's end")
        cls = parsers.get(op)
        if cls is R.Message:   # its data a view into the chunk: not copied before its size is checked
            if length < 22:
                fail(f"message record of {length} bytes at chunk byte {pos}; expected at least 22")
            channel_id, sequence, log_time, publish_time = struct.unpack_from("<HIQQ", data, pos + 9)
            yield R.Message(channel_id=channel_id, log_time=log_time, data=data[pos + 31:pos + 9 + length],
                            publish_time=publish_time, sequence=sequence)
        elif cls is not None:
            yield cls.read(ReadDataStream(io.BytesIO(data[pos + 9:pos + 9 + length])))
        pos += 9 + length


def _truncated(warn, path, offset: int, what: str) -> None:
    warn(f"{path}: truncated at byte {offset} (inside a {what}): "
         "the recording ends after the last complete record")


def meta_from_metadata(md: dict, fail) -> dict:
    """The ``.tnrec``-shaped meta (config, files) from the ``tagnav.meta`` metadata, checked."""
    if sum(len(k) + len(v) for k, v in md.items()) > MAX_META_HEADER:
        fail(f"{META_NAME}: more than {MAX_META_HEADER} bytes")
    try:
        config = json.loads(md.get("config", ""), parse_constant=reject_constant)
    except (ValueError, RecursionError) as exc:
        fail(f"{META_NAME}: config is not valid JSON ({exc})")
    files = {}
    for k in META_FILES:
        if not (isinstance(md.get(f"{k}.path"), str) and isinstance(md.get(f"{k}.text"), str)):
            fail(f"{META_NAME}: expected the keys {k}.path and {k}.text")
        files[k] = dict(path=md[f"{k}.path"], text=md[f"{k}.text"])
    meta = dict(config=config, files=files)
    problem = check_record(b"M", meta, b"")
    if problem:
        fail(f"{META_NAME}: {problem}")
    return meta



def _decode_b64(s: str, what: str, limit: int) -> bytes:
    if len(s) > limit * 4 // 3 + 4:
        raise RecordError(f"{what}: more than {limit} bytes")
    try:
        return base64.b64decode(s, validate=True)
    except ValueError as exc:
        raise RecordError(f"{what}: data is not base64 ({exc})") from None


def video_frames(path, warn=None):
    """Yield ``(seq, grey image)`` for the frames of the recorded H.264, decoded in order with
    a decoder made as the live one, so the pixels are those the service processed."""
    import av

    from estimator.camera import MAX_IMAGE_SIDE
    from link.video.source import _make_decoder

    decoder, epoch, pending, n = None, None, None, 0
    size = pixels = None
    for topic, msg, _ in iter_messages(path, topics=VIDEO_TOPICS, warn=warn or (lambda m: None)):
        if topic == "meta":   # the frames the service used were of its calibration's size (if it has one)
            size, pixels = image_limits(msg, f"{path}: {META_NAME}")
            continue
        if topic == "/camera/h264":
            pending = _decode_b64(msg["data"], f"{path}: /camera/h264 message {n}", MAX_FRAME_PAYLOAD)
            continue
        if topic != "/tagnav/video/au":
            continue
        if pending is None:
            raise RecordError(f"{path}: /tagnav/video/au {msg['index']} without its /camera/h264 message")
        if decoder is None or msg["epoch"] != epoch:
            decoder, epoch = _make_decoder(av), msg["epoch"]
        packet = av.Packet(pending)
        packet.pts = msg["pts"]
        pending, n = None, n + 1
        try:
            frames = decoder.decode(packet)
        except av.FFmpegError:
            frames = []       # as live: an AU that does not decode yields nothing
        if msg["seqs"] and len(frames) < len(msg["seqs"]):
            raise RecordError(f"{path}: access unit {msg['index']} decodes to {len(frames)} frame(s); "
                              f"the live decoder yielded {len(msg['seqs'])} (seqs {msg['seqs']})")
        # frames beyond the seqs were refused live (late, stamps): decoded, not handed out
        for seq, fr in zip(msg["seqs"], frames[len(frames) - len(msg["seqs"]):] if msg["seqs"] else []):
            if not (0 < fr.width <= MAX_IMAGE_SIDE and 0 < fr.height <= MAX_IMAGE_SIDE):
                raise RecordError(f"{path}: frame {seq}: {fr.width} x {fr.height} pixels; expected each side "
                                  f"in [1, {MAX_IMAGE_SIDE}]")
            if size is not None and (fr.width, fr.height) != tuple(size):
                raise RecordError(f"{path}: frame {seq}: {fr.width} x {fr.height} pixels; expected the recorded "
                                  f"calibration's {size[0]} x {size[1]}")
            if fr.width * fr.height > pixels:
                raise RecordError(f"{path}: frame {seq}: {fr.width} x {fr.height} pixels; expected at most "
                                  f"video.max_image_pixels = {pixels}")
            yield seq, to_gray(fr)


def records(path, warn=None):
    """Yield ``(kind, header, image)`` like ``gcs.record.read_records`` (kinds M, T, F, C, E;
    image: the decoded grey frame of an F record, else None)."""
    import cv2

    warn = warn or logging.getLogger("tagnav.record").warning
    cut = []

    def on_warning(msg: str) -> None:
        cut.append(msg)
        warn(msg)

    frames = None
    png = None
    limits = None
    stream = iter_messages(path, topics=set(CORE_TOPICS) | {"/camera/image"}, warn=on_warning)
    for topic, msg, _ in stream:
        if topic == "meta":
            limits = image_limits(msg, f"{path}: {META_NAME}")
            yield "M", msg, None
        elif topic == "/camera/image":
            png = _decode_b64(msg["data"], f"{path}: /camera/image", MAX_FRAME_PAYLOAD)
        elif topic == "/tagnav/frame":
            seq = msg["seq"]
            if msg["video"] == "png":
                problem = None if png is None else check_image(png, limits)
                if problem:   # from the PNG header, before a byte of it is decoded
                    raise RecordError(f"{path}: frame {seq}: its /camera/image: {problem}")
                img = None if png is None else cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE)
                png = None
                if img is None:
                    raise RecordError(f"{path}: frame {seq}: no PNG image that decodes before it on /camera/image")
            else:
                if frames is None:
                    frames = video_frames(path)
                img = None
                for s, im in frames:
                    if s == seq:
                        img = im
                        break
                    if s > seq:
                        raise RecordError(f"{path}: frame {seq} is not in the recorded video (next: {s})")
                if img is None:  # the video ends first: a recording cut short, which the rest tells
                    for _ in stream:
                        pass
                    if not cut:
                        warn(f"{path}: the recorded video ends before frame {seq}: the replay ends there")
                    return
            yield "F", msg, img
        else:
            yield CORE_TOPICS[topic].decode(), msg, None


def validate(path) -> dict:
    """Read the whole file with the ``mcap`` package's own reader (the summary section and
    every message): counts per topic and schema; McapError/RecordError if it is not sound."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        if summary is None:
            raise RecordError(f"{path}: no MCAP summary section")
        counts: dict[str, int] = {}
        for schema, channel, _message in reader.iter_messages(log_time_order=False):
            if schema is None or TOPICS.get(channel.topic) != schema.name or channel.message_encoding != "json":
                raise RecordError(f"{path}: channel {channel.topic!r} with schema "
                                  f"{getattr(schema, 'name', None)!r}: not TagNav's")
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
        stats = summary.statistics
        metadata = [m.name for m in reader.iter_metadata()]
        attachments = [a.name for a in reader.iter_attachments()]
    return dict(messages=counts, message_count=stats.message_count if stats else None,
                channels={c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()},
                metadata=metadata, attachments=attachments)


"""Recordings (.tnrec) from outside: nothing in a file is a path, every length is bounded,
every malformed file is a clear error (exit 2), a truncated tail ends the stream cleanly,
and replay / audit leave no temporary files behind."""
from __future__ import annotations

import json
import struct
import subprocess
import sys
import tempfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from estimator.camera import load_camera
from gcs.cli import main
from gcs.config import load_config
from gcs.record import MAGIC, Recorder, read_records
from gcs.replay import replay
from tests.helpers import mcap_top_records
from link.types import Twist

ROOT = Path(__file__).resolve().parents[1]
N_FRAMES = 5


def record(path: Path, n_frames: int = N_FRAMES, recorder=None) -> Path:
    """A real recording through the Recorder (or ``recorder(path, cfg)``, e.g. the MCAP one):
    twists and grey frames of the camera's size."""
    cfg = load_config()
    cam = load_camera(cfg.resolve(cfg.camera.calibration))
    rng = np.random.default_rng(0)
    rec = (recorder or Recorder)(path, cfg)
    for i in range(n_frames):
        t = 1_000_000 + i * 66_000
        rec.twist(Twist(t - 1000, [0.1, 0.0, 0.0], [0.0, 0.0, 0.01], "LOCAL_POSITION_NED+ATTITUDE"))
        img = rng.integers(0, 255, (cam.height, cam.width), dtype=np.uint8)
        rec.frame(SimpleNamespace(seq=i, capture_time_us=t, image=img))
    rec.close()
    return path


def raw_records(path: Path) -> list[list]:
    """[[kind, header bytes, payload bytes], ...] of a well-formed recording."""
    data = path.read_bytes()
    assert data.startswith(MAGIC)
    out, i = [], len(MAGIC)
    while i < len(data):
        kind = data[i:i + 1]
        (hl,) = struct.unpack("<I", data[i + 1:i + 5])
        h = data[i + 5:i + 5 + hl]
        (pl,) = struct.unpack("<I", data[i + 5 + hl:i + 9 + hl])
        out.append([kind, h, data[i + 9 + hl:i + 9 + hl + pl]])
        i += 9 + hl + pl
    return out


def pack(kind: bytes, header: bytes, payload: bytes = b"", hl: int | None = None, pl: int | None = None) -> bytes:
    return (kind + struct.pack("<I", len(header) if hl is None else hl) + header
            + struct.pack("<I", len(payload) if pl is None else pl) + payload)


def write(path: Path, records: list, tail: bytes = b"", magic: bytes = MAGIC) -> Path:
    path.write_bytes(magic + b"".join(pack(*r) for r in records) + tail)
    return path


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    return record(tmp_path_factory.mktemp("rec") / "flight.tnrec")


@pytest.fixture
def private_tmp(tmp_path, monkeypatch) -> Path:
    """tempfile's directory for this test only, to see what replay/audit leave there."""
    t = tmp_path / "tmpdir"
    t.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(t))
    return t


def test_a_good_recording_replays_every_frame_and_leaves_no_temp_dir(good, private_tmp):
    out = replay(good)
    assert out["frames"] == N_FRAMES and out["warnings"] == []
    assert main(["replay", str(good)]) == 0
    assert list(private_tmp.iterdir()) == []


@pytest.mark.parametrize("bad_key", ["ABS", "../../escaped.yaml", "camera/../../../escaped2"])
def test_meta_file_keys_are_never_paths(good, tmp_path, private_tmp, capsys, bad_key):
    """A meta.files key (absolute, with ..) must not write anything anywhere."""
    target = tmp_path / "outside" / "pwned"
    key = str(target) if bad_key == "ABS" else bad_key
    recs = raw_records(good)
    meta = json.loads(recs[0][1])
    meta["files"][key] = dict(path="x.toml", text="written by a recording\n")
    recs[0][1] = json.dumps(meta).encode()
    bad = write(tmp_path / "hostile.tnrec", recs)
    for cmd in ("replay", "audit"):
        assert main([cmd, str(bad)]) == 2
        err = capsys.readouterr().err
        assert str(bad) in err and "meta record at byte 7: files" in err, err
    written = [p for p in tmp_path.rglob("*") if p.is_file() and p != bad]
    assert written == [], written
    assert not (tmp_path.parent / "escaped.yaml").exists()
    assert list(private_tmp.iterdir()) == []


def test_the_recorded_path_of_a_file_is_only_a_label(good, tmp_path, private_tmp):
    """The recorded calibration path points at a file that is not the recorded text: the text wins."""
    recs = raw_records(good)
    meta = json.loads(recs[0][1])
    meta["files"]["camera.calibration"]["path"] = str(tmp_path / "nonexistent" / "cam.yaml")
    meta["files"]["map.file"]["path"] = "/../../etc/lab3.toml"
    recs[0][1] = json.dumps(meta).encode()
    out = replay(write(tmp_path / "relabelled.tnrec", recs))
    assert out["frames"] == N_FRAMES
    assert not (tmp_path / "nonexistent").exists() and list(private_tmp.iterdir()) == []


def _mutations(recs):
    """name -> (records, tail, magic, what the error must say)."""
    meta = json.loads(recs[0][1])
    twist_i = next(i for i, r in enumerate(recs) if r[0] == b"T")
    frame_i = next(i for i, r in enumerate(recs) if r[0] == b"F")

    def with_meta(**change):
        m = json.loads(json.dumps(meta))
        for dotted, v in change.items():
            d = m
            *path, last = dotted.split("__")
            for p in path:
                d = d[p]
            d[last] = v
        return [[b"M", json.dumps(m).encode(), b""]] + recs[1:]

    def replace(i, header=None, payload=None, **lens):
        out = [list(r) for r in recs]
        if header is not None:
            out[i][1] = header
        if payload is not None:
            out[i][2] = payload
        out[i] = out[i] + [lens.get("hl"), lens.get("pl")]
        return out

    big_png = bytearray(recs[frame_i][2])
    big_png[16:24] = struct.pack(">II", 100_000, 100_000)
    return {
        "bad magic": (recs, b"", b"TNREC9\n", "not a TagNav recording"),
        "unknown record type": (recs, pack(b"Z", b"{}"), MAGIC, "unknown record type b'Z'"),
        "huge header length": (replace(twist_i, hl=0xFFFF_FFF0), b"", MAGIC, "at most 65536 allowed"),
        "huge payload length": (replace(frame_i, pl=0xFFFF_FFF0), b"", MAGIC, "at most 67108864 allowed"),
        "header not JSON": (replace(twist_i, header=b"\xff\xfe{not json"), b"", MAGIC, "twist record at byte"),
        "header a list": (replace(twist_i, header=b"[1, 2]"), b"", MAGIC, "header is a JSON list"),
        "NaN in a twist": (replace(twist_i, header=b'{"time_us": 1, "v_body": [NaN, 0, 0], "w_body": [0, 0, 0], '
                                                   b'"source": "x"}'), b"", MAGIC, "not a number JSON allows"),
        "twist without v_body": (replace(twist_i, header=b'{"time_us": 1, "w_body": [0, 0, 0], "source": "x"}'),
                                 b"", MAGIC, "v_body: got None"),
        "frame time a string": (replace(frame_i, header=b'{"seq": 1, "capture_time_us": "soon"}'), b"", MAGIC,
                                "capture_time_us: got 'soon'"),
        "frame not a PNG": (replace(frame_i, payload=b"\xff\xd8\xff\xe0JFIF" + bytes(100)), b"", MAGIC,
                            "payload is not a PNG image"),
        "frame PNG of 100000 x 100000": (replace(frame_i, payload=bytes(big_png)), b"", MAGIC,
                                         "image of 100000 x 100000 pixels"),
        "payload on a twist": (replace(twist_i, payload=b"xx"), b"", MAGIC, "carries no payload"),
        "meta without config": ([[b"M", json.dumps({"files": meta["files"]}).encode(), b""]] + recs[1:], b"", MAGIC,
                                "config: expected a table"),
        "meta config with a bad value": (with_meta(config__filter__sigma_px="one"), b"", MAGIC,
                                         "meta.config: filter.sigma_px: got 'one'"),
        "meta config missing a section": (with_meta(config__detector=7), b"", MAGIC, "detector: must be a table"),
        "calibration text garbage": (with_meta(**{"files__camera.calibration__text": "\x00\x01garbage: ["}), b"",
                                     MAGIC, "meta.files['camera.calibration']"),
        "map text wrong": (with_meta(**{"files__map.file__text": "family = 3\n"}), b"", MAGIC,
                           "meta.files['map.file']"),
        "first record not meta": (recs[1:], b"", MAGIC, "the first record must be the meta record"),
        "two meta records": (recs[:1] + recs, b"", MAGIC, "a second meta record"),
    }


MUTATIONS = ["bad magic", "unknown record type", "huge header length", "huge payload length", "header not JSON",
             "header a list", "NaN in a twist", "twist without v_body", "frame time a string", "frame not a PNG",
             "frame PNG of 100000 x 100000", "payload on a twist", "meta without config",
             "meta config with a bad value", "meta config missing a section", "calibration text garbage",
             "map text wrong", "first record not meta", "two meta records"]


@pytest.fixture(scope="module")
def mutations(good):
    m = _mutations(raw_records(good))
    assert sorted(m) == sorted(MUTATIONS)
    return m


@pytest.mark.parametrize("name", MUTATIONS)
def test_a_malformed_recording_is_a_clear_error_with_exit_2(mutations, tmp_path, private_tmp, capsys, name):
    recs, tail, magic, needle = mutations[name]
    bad = write(tmp_path / "bad.tnrec", recs, tail, magic)
    # one reader (gcs/recording_read.py) for every command; convert copies the meta record as it
    # is, so only the service's commands judge the meta record's contents
    reader_level = not name.startswith(("meta", "calibration", "map"))
    for cmd in ("replay", "audit") + (("convert",) if reader_level else ()):
        args = [cmd, str(bad)] + ([str(tmp_path / "out.mcap")] if cmd == "convert" else [])
        assert main(args) == 2, cmd
        err = capsys.readouterr().err
        assert err.startswith("tagnav: error: ") and str(bad) in err and needle in err, (cmd, err)
        assert "Traceback" not in err
    assert list(private_tmp.iterdir()) == []


@pytest.mark.parametrize("cut", ["kind only", "in header length", "in header", "in payload length", "in payload"])
def test_a_truncated_tail_ends_the_stream_cleanly_with_one_warning(good, tmp_path, capsys, cut):
    data = good.read_bytes()
    recs = raw_records(good)
    last = pack(*recs[-1])
    assert recs[-1][0] == b"F"
    start = len(data) - len(last)
    hl = len(recs[-1][1])
    at = {"kind only": 1, "in header length": 3, "in header": 5 + hl // 2, "in payload length": 5 + hl + 2,
          "in payload": len(last) - 10}[cut]
    short = tmp_path / "short.tnrec"
    short.write_bytes(data[:start + at])
    warnings = []
    kinds = [k for k, _, _ in read_records(short, warn=warnings.append)]
    assert kinds.count("F") == N_FRAMES - 1 and len(warnings) == 1
    assert str(short) in warnings[0] and f"truncated at byte {start}" in warnings[0]
    out = replay(short)
    assert out["frames"] == N_FRAMES - 1 and len(out["warnings"]) == 1
    assert main(["replay", str(short)]) == 0
    err = capsys.readouterr().err
    assert err.count("warning:") == 1 and "truncated" in err


def test_cli_exit_code_and_message_without_traceback(tmp_path):
    bad = tmp_path / "junk.tnrec"
    bad.write_bytes(MAGIC + b"T" + struct.pack("<I", 2) + b"[]" + struct.pack("<I", 0))
    for cmd in ("replay", "audit"):
        out = subprocess.run([sys.executable, "-m", "gcs.cli", cmd, str(bad)], capture_output=True, text=True,
                             timeout=120, cwd=ROOT)
        assert out.returncode == 2, out.stderr
        assert str(bad) in out.stderr and "Traceback" not in out.stderr


def test_random_damage_is_a_clean_replay_or_exit_2(good, tmp_path, private_tmp, capsys):
    """Flipped bytes anywhere (lengths, headers, meta texts, PNG data) and cuts anywhere:
    replay and audit either run or refuse with exit 2 and a message; never a traceback."""
    data = bytearray(good.read_bytes())
    rng = np.random.default_rng(13)
    outcomes = {0: 0, 1: 0, 2: 0}
    for i in range(40):
        bad = bytearray(data)
        if i % 4 == 3:
            bad = bad[:int(rng.integers(len(MAGIC), len(bad)))]
        else:
            for pos in rng.integers(len(MAGIC), len(bad), size=int(rng.integers(1, 4))):
                bad[pos] ^= int(rng.integers(1, 256))
        p = tmp_path / f"damaged{i}.tnrec"
        p.write_bytes(bytes(bad))
        cmd = "audit" if i % 5 == 0 else "replay"
        rc = main([cmd, str(p)])
        err = capsys.readouterr().err
        assert rc in ((0, 2) if cmd == "replay" else (0, 1, 2)), (i, cmd, rc, err)
        errors = [line for line in err.splitlines() if line.startswith("tagnav: error: ")]
        assert rc != 2 or (len(errors) == 1 and str(p) in errors[0]), (i, err)
        outcomes[rc] += 1
    assert outcomes[2] > 0 and outcomes[0] > 0, outcomes
    assert list(private_tmp.iterdir()) == []


# ------------------------------------------------------------------- tagnav init into a hostile folder
@pytest.mark.parametrize("force", [False, True])
def test_init_refuses_a_symbolic_link_where_a_site_file_goes(tmp_path, capsys, force):
    """A dangling link at DIR/site.toml (exists() is False for it) must not be written through,
    with or without --force; nothing is created at its target."""
    site = tmp_path / "site"
    site.mkdir()
    target = tmp_path / "elsewhere" / "written-through-the-link"
    target.parent.mkdir()
    (site / "site.toml").symlink_to(target)
    rc = main(["init", str(site)] + (["--force"] if force else []))
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("tagnav: error: ") and str(site / "site.toml") in err, err
    assert "symbolic link" in err and "Traceback" not in err, err
    assert not target.exists() and list(target.parent.iterdir()) == []
    assert (site / "site.toml").is_symlink() and not (site / "map.toml").exists()


# ------------------------------------------------------------------- MCAP: compressed chunks that lie
MCAP_FRAMES = 3
RSS_LIMIT = 256 << 20
# tagnav ARGV in a child that reports its own peak RSS in kB on stderr: VmHWM of its address
# space (ru_maxrss would carry the forking test process's size across the exec)
RSS_PROBE = ("import re, resource, sys\nfrom gcs.cli import main\nrc = main(sys.argv[1:])\n"
             "try:\n    kb = int(re.search(r'VmHWM:\\s*(\\d+)', open('/proc/self/status').read()).group(1))\n"
             "except (OSError, AttributeError):\n    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
             "print(f'maxrss_kb={kb}', file=sys.stderr)\nsys.exit(rc)\n")


def run_measured(*argv, timeout: float = 60) -> tuple[subprocess.CompletedProcess, int]:
    """(the finished ``tagnav ARGV``, its peak RSS in bytes); the timeout bounds its time."""
    import re

    out = subprocess.run([sys.executable, "-c", RSS_PROBE, *map(str, argv)], capture_output=True, text=True,
                         timeout=timeout, cwd=ROOT)
    m = re.search(r"maxrss_kb=(\d+)", out.stderr)
    assert m, out.stderr
    return out, int(m.group(1)) * 1024


def record_mcap(path: Path, n_frames: int = MCAP_FRAMES) -> Path:
    """A real MCAP recording through the McapRecorder (frames as PNG), like ``record``."""
    from gcs.mcap_record import McapRecorder

    return record(path, n_frames, recorder=lambda p, cfg: McapRecorder(p, cfg, video="png"))


@pytest.fixture(scope="module")
def good_mcap(tmp_path_factory) -> Path:
    return record_mcap(tmp_path_factory.mktemp("mcap") / "flight.mcap")


def chunk_record(compression: str, data: bytes, uncompressed_size: int, crc: int = 0) -> bytes:
    from mcap.data_stream import RecordBuilder
    from mcap.records import Chunk

    b = RecordBuilder()
    Chunk(compression=compression, data=data, message_start_time=0, message_end_time=0, uncompressed_crc=crc,
          uncompressed_size=uncompressed_size).write(b)
    return b.end()


def after_header(good: Path, record: bytes) -> tuple[bytes, int]:
    """The recording with ``record`` inserted after its header record, and its byte offset."""
    data = good.read_bytes()
    off, op, length = mcap_top_records(data)[0]
    assert op == 0x01
    at = off + 9 + length
    return data[:at] + record + data[at:], at


def zeros_compressed(compression: str, size: int) -> bytes:
    """``size`` zero bytes as one zstd or lz4 frame that declares its content size."""
    import io

    block = bytes(1 << 24)
    if compression == "zstd":
        import zstandard

        buf = io.BytesIO()
        w = zstandard.ZstdCompressor(level=1, write_content_size=True).stream_writer(buf, size=size, closefd=False)
        for _ in range(size // len(block)):
            w.write(block)
        w.close()
        return buf.getvalue()
    import lz4.frame

    c = lz4.frame.LZ4FrameCompressor(block_size=lz4.frame.BLOCKSIZE_MAX4MB)
    parts = [c.begin(source_size=size)] + [c.compress(block) for _ in range(size // len(block))] + [c.flush()]
    return b"".join(parts)


@pytest.fixture(scope="module")
def chunk_bombs() -> dict:
    """A zstd frame of 2 GiB of zeros (65 kB) and an lz4 frame of 512 MiB (2 MB), each in a chunk
    that declares 100 bytes uncompressed."""
    return {c: chunk_record(c, zeros_compressed(c, n), 100) for c, n in (("zstd", 2 << 30), ("lz4", 512 << 20))}


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_a_chunk_whose_frame_declares_gigabytes_is_refused_within_256_mb(good_mcap, chunk_bombs, tmp_path,
                                                                          compression):
    data, at = after_header(good_mcap, chunk_bombs[compression])
    bomb = tmp_path / "bomb.mcap"
    bomb.write_bytes(data)
    assert len(chunk_bombs[compression]) < 3 << 20   # a few MB at most on disk
    for argv in (["replay", bomb], ["audit", bomb], ["convert", bomb, tmp_path / "out.mcap"]):
        out, rss = run_measured(*argv)
        assert out.returncode == 2, (argv, out.returncode, out.stderr[-2000:])
        assert "Traceback" not in out.stderr and str(bomb) in out.stderr, out.stderr
        if argv[0] != "convert":   # convert reads .tnrec only: it refuses the magic
            assert f"MCAP record at byte {at}" in out.stderr and "more than the 100 bytes it declares" in out.stderr, \
                out.stderr
        assert rss < RSS_LIMIT, (argv, rss)


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_a_chunk_that_decompresses_short_of_its_declared_size_is_refused(good_mcap, tmp_path, capsys, compression):
    data, at = after_header(good_mcap, chunk_record(compression, _compress(compression, bytes(50)), 100))
    bad = tmp_path / "short.mcap"
    bad.write_bytes(data)
    assert main(["replay", str(bad)]) == 2
    err = capsys.readouterr().err
    assert f"MCAP record at byte {at}" in err and "decompresses to 50 bytes; it declares 100" in err, err


def _compress(compression: str, data: bytes) -> bytes:
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdCompressor().compress(data)
    import lz4.frame

    return lz4.frame.compress(data)


def _zstd_streamed(data: bytes) -> bytes:
    """zstd as a streaming encoder writes it (no content size; the window of its level, 8 MiB)."""
    import io

    import zstandard

    buf = io.BytesIO()
    w = zstandard.ZstdCompressor(level=19, write_content_size=False).stream_writer(buf, closefd=False)
    w.write(data)
    w.close()
    return buf.getvalue()


@pytest.mark.parametrize("compression", ["lz4", "zstd streamed"])
def test_a_recording_with_lz4_or_streamed_zstd_chunks_replays(good_mcap, tmp_path, compression):
    """lz4 is the other compression MCAP writers use (the mcap CLI, Foxglove), and a streaming zstd
    encoder declares no content size and an 8 MiB window: both read with the same cap."""
    import io
    import zlib

    import zstandard
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk

    data = good_mcap.read_bytes()
    out, last = [], 0
    n = 0
    for off, op, length in mcap_top_records(data):
        if op != 0x06:
            continue
        ch = Chunk.read(ReadDataStream(io.BytesIO(data[off + 9:off + 9 + length])))
        raw = zstandard.ZstdDecompressor().decompress(ch.data) if ch.compression == "zstd" else ch.data
        packed = _compress("lz4", raw) if compression == "lz4" else _zstd_streamed(raw)
        out += [data[last:off], chunk_record(compression.split()[0], packed, len(raw), zlib.crc32(raw))]
        last = off + 9 + length
        n += 1
    assert n > 0
    lz = tmp_path / "lz4.mcap"
    lz.write_bytes(b"".join(out) + data[last:])
    res = replay(lz)
    assert res["frames"] == MCAP_FRAMES and res["warnings"] == [], res


# ------------------------------------------------------------------- frames whose PNG header says too much
def rewrite_mcap(src: Path, dst: Path, edit) -> Path:
    """``src`` written again message by message (the metadata first), each message's JSON passed
    through ``edit(topic, msg, index on its topic)``, which returns the JSON to write."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    with open(src, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        metadata = [(m.name, m.metadata) for m in reader.iter_metadata()]
        messages = [(ch.topic, m.log_time, json.loads(m.data)) for _, ch, m in reader.iter_messages(log_time_order=False)]
    with open(dst, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="test")
        ids = {}
        for ch in summary.channels.values():
            s = summary.schemas[ch.schema_id]
            ids[ch.topic] = w.register_channel(ch.topic, ch.message_encoding, w.register_schema(s.name, s.encoding,
                                                                                             s.data))
        for name, md in metadata:
            w.add_metadata(name, md)
        seen: dict[str, int] = {}
        for topic, t, msg in messages:
            k = seen[topic] = seen.get(topic, -1) + 1
            data = json.dumps(edit(topic, msg, k)).encode()
            w.add_message(ids[topic], log_time=t, data=data, publish_time=t)
        w.finish()
    return dst


def png_of_zeros(width: int, height: int) -> bytes:
    """A valid 1-bit grey PNG of zeros (small on disk, ``width x height`` bytes once decoded)."""
    import zlib

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    z = zlib.compressobj(9)
    rows = (b"\x00" + bytes((width + 7) // 8)) * 1000
    idat = b"".join(z.compress(rows) for _ in range(height // 1000)) + z.compress(
        (b"\x00" + bytes((width + 7) // 8)) * (height % 1000)) + z.flush()
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0))
            + chunk(b"IDAT", idat) + chunk(b"IEND", b""))


def test_an_mcap_frame_of_30000_x_30000_is_refused_by_its_png_header_within_256_mb(good_mcap, tmp_path):
    import base64

    big = base64.b64encode(png_of_zeros(30000, 30000)).decode()

    def edit(topic, msg, k):
        return dict(msg, data=big) if topic == "/camera/image" and k == 1 else msg

    bad = rewrite_mcap(good_mcap, tmp_path / "big.mcap", edit)
    assert bad.stat().st_size < good_mcap.stat().st_size + (1 << 20)
    for cmd in ("replay", "audit"):
        out, rss = run_measured(cmd, bad)
        assert out.returncode == 2, (cmd, out.returncode, out.stderr[-2000:])
        assert str(bad) in out.stderr and "frame 1: its /camera/image: image of 30000 x 30000 pixels" in out.stderr, \
            out.stderr
        assert "Traceback" not in out.stderr and rss < RSS_LIMIT, (cmd, rss)


def test_a_frame_of_another_size_than_the_recorded_calibration_is_refused(good, tmp_path, capsys):
    """4000 x 3000 passes the per-side bound, but the recorded camera is 856 x 480: refused from
    the PNG header (.tnrec: replay, audit and convert; MCAP: replay)."""
    import base64

    import cv2

    png = cv2.imencode(".png", np.zeros((3000, 4000), np.uint8))[1].tobytes()
    recs = raw_records(good)
    frame_i = [i for i, r in enumerate(recs) if r[0] == b"F"][2]
    recs[frame_i][2] = png
    bad = write(tmp_path / "size.tnrec", recs)
    offset = len(MAGIC) + sum(len(pack(*r)) for r in recs[:frame_i])
    for argv in (["replay", bad], ["audit", bad], ["convert", bad, tmp_path / "out.mcap"]):
        assert main([str(a) for a in argv]) == 2, argv
        err = capsys.readouterr().err
        assert f"{bad}: frame record at byte {offset}: image of 4000 x 3000 pixels; expected the recorded " \
               "calibration's 856 x 480" in err, err
    mcap = tmp_path / "size.mcap"
    record_mcap(mcap)
    bad = rewrite_mcap(mcap, tmp_path / "size2.mcap", lambda topic, msg, k: dict(
        msg, data=base64.b64encode(png).decode()) if topic == "/camera/image" and k == 2 else msg)
    assert main(["replay", str(bad)]) == 2
    err = capsys.readouterr().err
    assert f"{bad}: frame 2: its /camera/image: image of 4000 x 3000 pixels; expected the recorded calibration's " \
           "856 x 480" in err, err


# ------------------------------------------------------------------- values that broke the exit-code contract
@pytest.mark.parametrize("pts", ["x", 2 ** 70, 1.5])
def test_an_access_unit_pts_that_is_not_a_64_bit_integer_is_a_clear_error(tmp_path, capsys, pts):
    from gcs.mcap_record import McapRecorder

    cfg = load_config()
    path = tmp_path / "h264.mcap"
    rec = McapRecorder(path, cfg, video="h264")
    for i in range(2):
        t = 1_000_000 + i * 66_000
        rec.twist(Twist(t - 1000, [0.1, 0.0, 0.0], [0.0, 0.0, 0.01], "LOCAL_POSITION_NED+ATTITUDE"))
        rec.access_unit(b"\x00\x00\x00\x01\x09\xf0", 90 * i, t, [i], 0)
        rec.frame(SimpleNamespace(seq=i, capture_time_us=t, image=np.zeros((480, 856), np.uint8)))
    rec.close()
    bad = rewrite_mcap(path, tmp_path / "pts.mcap",
                       lambda topic, msg, k: dict(msg, pts=pts) if topic == "/tagnav/video/au" and k == 0 else msg)
    for cmd in ("replay", "audit"):
        assert main([cmd, str(bad)]) == 2, cmd
        err = capsys.readouterr().err
        assert err.startswith("tagnav: error: ") and f"{bad}: MCAP record at byte " in err, err
        assert f"/tagnav/video/au: pts: got {pts!r}, expected null or a 64-bit integer" in err, err


DEEP = 50_000


def _site(tmp_path: Path, **files: str) -> Path:
    """A config (``site.toml``, its text ``config``) with the other files beside it."""
    for name, text in files.items():
        if name != "config":
            (tmp_path / name.replace("_", ".")).write_text(text)
    p = tmp_path / "site.toml"
    p.write_text(files.get("config", ""))
    return p


NESTED = {
    "calibration YAML": dict(cam_yaml="camera_matrix: " + "[" * DEEP + "]" * DEEP + "\n",
                             config="[camera]\ncalibration = 'cam.yaml'\n"),
    "calibration XML": dict(cam_xml='<?xml version="1.0"?>\n<opencv_storage>' + "<a>" * DEEP + "1" + "</a>" * DEEP
                            + "</opencv_storage>\n", config="[camera]\ncalibration = 'cam.xml'\n"),
    "map TOML": dict(map_toml="family = 'tag36h11'\n[[tags]]\nid = 0\nsize = 0.1\nposition = " + "[" * DEEP
                     + "]" * DEEP + "\n", config="[map]\nfile = 'map.toml'\n"),
    "map YAML": dict(map_yaml="layout: " + "[" * DEEP + "]" * DEEP + "\n", config="[map]\nfile = 'map.yaml'\n"),
    "config": dict(config="[camera]\nposition = " + "[" * DEEP + "]" * DEEP + "\n"),
}


@pytest.mark.parametrize("name", list(NESTED))
def test_50000_deep_nesting_is_a_clear_error(tmp_path, capsys, name):
    cfg = _site(tmp_path, **NESTED[name])
    assert main(["check-config", str(cfg)]) == 2
    err = capsys.readouterr().err
    file = {"calibration YAML": "cam.yaml", "calibration XML": "cam.xml", "map TOML": "map.toml",
            "map YAML": "map.yaml", "config": "site.toml"}[name]
    assert err.startswith("tagnav: error: ") and str(tmp_path / file) in err and "Traceback" not in err, err
    assert "nested" in err.lower(), err


def test_a_huge_calibration_or_matrix_is_refused_by_its_size(good, tmp_path):
    """A 15 MB calibration in a recording's meta and a 2.5 M-number matrix in a map file: PyYAML
    and tomllib took minutes; a size bound refuses them (the child's timeout bounds the time)."""
    recs = raw_records(good)
    meta = json.loads(recs[0][1])
    meta["files"]["camera.calibration"]["text"] = "camera_matrix: [" + "1.5, " * 3_000_000 + "1]\n"
    recs[0][1] = json.dumps(meta).encode()
    big = write(tmp_path / "bigcal.tnrec", recs)
    assert big.stat().st_size > 15_000_000
    out, rss = run_measured("replay", big)
    assert out.returncode == 2 and "meta.files['camera.calibration']" in out.stderr, out.stderr[-2000:]
    assert "characters; expected at most" in out.stderr and rss < RSS_LIMIT, (out.stderr, rss)
    cfg = _site(tmp_path, map_toml="family = 'tag36h11'\n[[tags]]\nid = 0\nsize = 0.1\nposition = [0, 0, 0]\n"
                "rpy_deg = [0, 0, 0]\ncovariance = { matrix = [" + "0," * 2_500_000 + "0] }\n",
                config="[map]\nfile = 'map.toml'\n")
    out, rss = run_measured("check-config", cfg)
    assert out.returncode == 2 and f"{tmp_path / 'map.toml'}: " in out.stderr, out.stderr[-2000:]
    assert "expected at most" in out.stderr and rss < RSS_LIMIT, (out.stderr, rss)


def test_an_h264_frame_of_another_size_than_the_recorded_calibration_is_refused(tmp_path, capsys):
    """The recorded video decodes to 320 x 240 while the recorded camera is 856 x 480: the
    service never used such frames, so a recording that has them is refused by name."""
    from fractions import Fraction

    import av

    from gcs.mcap_record import McapRecorder

    enc = av.CodecContext.create("libx264", "w")
    enc.width, enc.height, enc.pix_fmt, enc.time_base = 320, 240, "yuv420p", Fraction(1, 90000)
    enc.options = {"tune": "zerolatency", "preset": "veryfast", "bf": "0"}
    enc.open()
    path = tmp_path / "small.mcap"
    rec = McapRecorder(path, load_config(), video="h264")
    for i in range(2):
        t = 1_000_000 + i * 66_000
        rec.twist(Twist(t - 1000, [0.1, 0.0, 0.0], [0.0, 0.0, 0.01], "LOCAL_POSITION_NED+ATTITUDE"))
        vf = av.VideoFrame.from_ndarray(np.full((240, 320), 100, np.uint8), format="gray").reformat(format="yuv420p")
        vf.pts = t * 9 // 100
        (packet,) = enc.encode(vf)
        rec.access_unit(bytes(packet), packet.pts, t, [i], 0)
        rec.frame(SimpleNamespace(seq=i, capture_time_us=t, image=np.zeros((240, 320), np.uint8)))
    rec.close()
    assert main(["replay", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}: frame 0: 320 x 240 pixels; expected the recorded calibration's 856 x 480" in err, err


def test_a_core_message_of_64_mb_is_refused_before_it_is_parsed_within_256_mb(good_mcap, tmp_path):
    """A /tagnav/twist message of 64 MiB of zeros in a chunk that tells its size truthfully
    (a few kB compressed): parsed, its 32 M-number list alone took more than 256 MB."""
    import zlib

    from mcap.reader import make_reader

    with open(good_mcap, "rb") as f:
        channel = next(c.id for c in make_reader(f).get_summary().channels.values() if c.topic == "/tagnav/twist")
    body = b'{"time_us": 1, "v_body": [' + b"0," * (32 << 20) + b'0], "w_body": [0, 0, 0], "source": "x"}'
    record = struct.pack("<BQHIQQ", 0x05, 22 + len(body), channel, 1, 1, 1) + body
    chunk = chunk_record("zstd", _compress("zstd", record), len(record), zlib.crc32(record))
    n = len(body)
    del body, record
    data = good_mcap.read_bytes()
    off, op, length = next(r for r in mcap_top_records(data) if r[1] == 0x06)   # after the first chunk (its channels)
    at = off + 9 + length
    bad = tmp_path / "big-twist.mcap"
    bad.write_bytes(data[:at] + chunk + data[at:])
    out, rss = run_measured("replay", bad)
    assert out.returncode == 2, (out.returncode, out.stderr[-2000:])
    assert f"{bad}: MCAP record at byte {at}: /tagnav/twist: message of {n} bytes; at most 65536 allowed" \
        in out.stderr, out.stderr
    assert rss < RSS_LIMIT, rss

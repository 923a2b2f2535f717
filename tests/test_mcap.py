"""MCAP recordings of a real demo flight (gcs/mcap_record.py): the replay reproduces the live
estimates from the recorded H.264, the file reads back with the mcap package's own reader as
Foxglove's schemas, and a damaged file is a clear error (exit 2) or, cut short, a clean end."""
from __future__ import annotations

import base64
import json
import struct

import numpy as np
import pytest

from gcs.cli import main
from gcs.mcap_record import MCAP_MAGIC, TOPICS, iter_messages, validate
from gcs.recording import RecordError
from gcs.replay import replay
from link.fakevehicle.scenario import load_scenario
from tests.helpers import mcap_top_records

FLIGHT_S = 10.0


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    from gcs.demo import fly

    path = tmp_path_factory.mktemp("mcap") / "flight.mcap"
    res = fly("sls", duration=FLIGHT_S, seed=2, overrides={"service.record": str(path)}, log=lambda *_: None)
    return dict(path=path, res=res, live=replay(path))


def test_replay_of_the_recorded_h264_reproduces_the_live_estimates(flight):
    out = flight["live"]
    assert out["warnings"] == []
    assert out["compared"] == out["live_estimates"] > 50
    assert out["only_live"] == 0 and out["only_replay"] == 0
    assert out["max_position_difference_m"] < 1e-9
    # the core saw every frame it took live (the status was read just before the service stopped)
    assert out["frames"] >= flight["res"]["service"]["core"]["frames"] > 50


def test_the_mcap_reader_reads_every_message_as_foxglove_schemas(flight):
    from mcap.reader import make_reader

    path = flight["path"]
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()} == TOPICS
        assert all(s.encoding == "jsonschema" and json.loads(s.data)["type"] == "object"
                   for s in summary.schemas.values())
        msgs: dict[str, list] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert channel.message_encoding == "json" and schema.name == TOPICS[channel.topic]
            msgs.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = {a.name: a.data for a in reader.iter_attachments()}
    assert summary.statistics.message_count == sum(map(len, msgs.values()))
    log_times = sorted(t for v in msgs.values() for t, _ in v)
    assert len(set(log_times)) == len(log_times)  # strictly increasing in write order
    # the meta: config as JSON, calibration and map as texts, also attached
    m = meta["tagnav.meta"]
    assert json.loads(m["config"])["filter"]["mode"] == "tie"
    assert attachments["map.file.toml"].decode() == m["map.file.text"] and "tags" in m["map.file.text"]
    assert attachments["camera.calibration.yaml"].decode() == m["camera.calibration.text"]
    # video: Annex B access units; every keyframe carries its SPS; PyAV decodes them at 856 x 480
    import av

    aus = [base64.b64decode(v["data"]) for _, v in msgs["/camera/h264"]]
    assert all(v["format"] == "h264" and v["frame_id"] == "camera" for _, v in msgs["/camera/h264"])
    assert all(a.startswith((b"\x00\x00\x01", b"\x00\x00\x00\x01")) for a in aus)

    def nal_types(au):
        return {au[i + 3] & 0x1F for i in range(len(au) - 3) if au[i:i + 3] == b"\x00\x00\x01"}

    idr = [a for a in aus if 5 in nal_types(a)]
    assert idr and all(7 in nal_types(a) for a in idr)
    dec = av.CodecContext.create("h264", "r")
    shapes = {(fr.height, fr.width) for a in aus for fr in dec.decode(av.Packet(a))}
    cam = load_scenario("sls").camera   # the scenario's camera (scaled by --camera-scale)
    assert shapes == {(cam.height, cam.width)}
    # poses: the estimates sent, unit quaternions, in the NED frame
    est = {e["time_us"]: e for _, e in msgs["/tagnav/estimate"]}
    poses = [p for _, p in msgs["/tagnav/pose"]]
    assert len(poses) == len(est) == flight["live"]["live_estimates"]
    for p in poses:
        t_us = p["timestamp"]["sec"] * 1_000_000 + p["timestamp"]["nsec"] // 1000
        pos, q = p["pose"]["position"], p["pose"]["orientation"]
        assert p["frame_id"] == "ned" and [pos["x"], pos["y"], pos["z"]] == est[t_us]["position_ned"]
        assert abs(sum(q[k] ** 2 for k in "xyzw") - 1.0) < 1e-9
        assert np.asarray(est[t_us]["covariance"]).shape == (6, 6)
    # detections: one annotation set per processed frame, a closed quadrilateral per tag seen
    ann = [a for _, a in msgs["/camera/annotations"]]
    assert len(ann) == len(msgs["/tagnav/frame"])
    quads = [q for a in ann for q in a["points"]]
    assert quads and all(q["type"] == 2 and len(q["points"]) == 4 for q in quads)
    assert all(0 <= pt["x"] < 856 and 0 <= pt["y"] < 480 for q in quads for pt in q["points"])
    # the status at 1 Hz
    status = [s for _, s in msgs["/tagnav/status"]]
    assert FLIGHT_S - 3 <= len(status) and status[-1]["estimates_sent"] > 0
    # the MAVLink the service received: whole frames pymavlink parses, the vehicle's heartbeats among them
    from pymavlink.dialects.v20 import common as mavlink2

    mav = mavlink2.MAVLink(None)
    mav.robust_parsing = True
    types = [m.get_type() for _, r in msgs["/mavlink/in"] for m in mav.parse_buffer(base64.b64decode(r["data"])) or []]
    assert types.count("HEARTBEAT") >= FLIGHT_S - 3 and "ATTITUDE" in types and "BAD_DATA" not in types
    assert validate(path)["messages"] == {k: len(v) for k, v in msgs.items()}


def test_audit_reads_the_mcap_recording(flight, tmp_path, capsys):
    report = tmp_path / "audit.json"
    rc = main(["audit", str(flight["path"]), "--json", str(report)])
    out = capsys.readouterr().out
    assert rc == 0, out  # a clean flight over a perfect map: no tag flagged
    r = json.loads(report.read_text())
    assert r["frames"] > 50 and r["flagged"] == [] and r["tags"]


# ------------------------------------------------------------------ hostile files

@pytest.mark.parametrize("where", ["in a record header", "in a chunk", "in the last chunk", "in the summary"])
def test_a_truncated_mcap_ends_cleanly_at_its_last_complete_record(flight, tmp_path, capsys, where):
    data = flight["path"].read_bytes()
    recs = mcap_top_records(data)
    chunks = [r for r in recs if r[1] == 0x06]
    mid = chunks[len(chunks) // 2]
    off, _, length = {"in a record header": mid, "in a chunk": mid,
                      "in the last chunk": chunks[-1], "in the summary": recs[-1]}[where]
    cut = off + 5 if where == "in a record header" else off + 9 + length // 2
    short = tmp_path / "short.mcap"
    short.write_bytes(data[:cut])
    out = replay(short)
    assert len(out["warnings"]) == 1 and str(short) in out["warnings"][0]
    if where == "in the summary":  # every message survived
        assert out["compared"] == flight["live"]["compared"]
    elif where == "in the last chunk":   # it may hold telemetry only (what a loaded machine wrote last)
        assert 0 < out["compared"] <= flight["live"]["compared"]
    else:
        assert 0 < out["compared"] < flight["live"]["compared"]
    # the cut can fall between the last frame and its estimate: that one estimate is only in the replay
    assert out["only_replay"] <= (0 if where == "in the summary" else 1)
    assert (out["max_position_difference_m"] or 0.0) < 1e-9
    assert main(["replay", str(short)]) == 0
    err = capsys.readouterr().err
    assert err.count("warning:") == 1 and str(short) in err


def _patched(data: bytes, at: int, new: bytes) -> bytes:
    return data[:at] + new + data[at + len(new):]


def _mutations(data: bytes) -> dict:
    """name -> (bytes, what the error must say)."""
    recs = mcap_top_records(data)
    chunk = next(r for r in recs if r[1] == 0x06)
    meta = next(r for r in recs if r[1] == 0x0C)
    # a chunk's body: start, end times (8+8), uncompressed size (8), crc (4), compression (4 + n), records
    usize_at = chunk[0] + 9 + 16
    comp_len = struct.unpack("<I", data[usize_at + 12:usize_at + 16])[0]
    payload_at = usize_at + 16 + comp_len + 8
    return {
        "bad magic": (b"\x89MCAP9\r\n" + data[8:], "not an MCAP file"),
        "huge record length": (_patched(data, chunk[0] + 1, struct.pack("<Q", 1 << 40)), "at most"),
        "huge uncompressed chunk": (_patched(data, usize_at, struct.pack("<Q", 1 << 33)), "uncompressed"),
        "damaged chunk data": (_patched(data, payload_at + 40, bytes(16)), f"record at byte {chunk[0]}"),
        "damaged metadata": (_patched(data, meta[0] + 9, struct.pack("<I", 0xFFFF_FF00)), f"record at byte {meta[0]}"),
        "message before the meta": (data[:meta[0]] + data[meta[0] + 9 + meta[2]:], "before the tagnav.meta"),
    }


MUTATIONS = ["bad magic", "huge record length", "huge uncompressed chunk", "damaged chunk data", "damaged metadata",
             "message before the meta"]


@pytest.mark.parametrize("name", MUTATIONS)
def test_a_malformed_mcap_is_a_clear_error_with_exit_2(flight, tmp_path, capsys, name):
    data, needle = _mutations(flight["path"].read_bytes())[name]
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(data)
    with pytest.raises(RecordError, match="bad.mcap"):
        for _ in iter_messages(bad):
            pass
    for cmd in ("replay", "audit"):
        assert main([cmd, str(bad)]) == 2, cmd
        err = capsys.readouterr().err
        assert err.startswith("tagnav: error: ") and str(bad) in err and needle in err, (cmd, err)
        assert "Traceback" not in err


def test_a_foreign_mcap_is_refused_by_name(tmp_path, capsys):
    """An MCAP file that is not TagNav's (another schema on a TagNav topic) says so."""
    from mcap.writer import Writer

    p = tmp_path / "other.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("foxglove.Log", "jsonschema", b'{"type": "object"}')
        w.register_channel("/tagnav/twist", "json", sid)
        w.finish()
    assert main(["replay", str(p)]) == 2
    err = capsys.readouterr().err
    assert str(p) in err and "schema 'foxglove.Log'" in err


def test_random_damage_is_a_clean_replay_or_exit_2(flight, tmp_path, capsys):
    data = bytearray(flight["path"].read_bytes())
    rng = np.random.default_rng(5)
    outcomes = {0: 0, 2: 0}
    for i in range(12):
        bad = bytearray(data)
        if i % 3 == 2:
            bad = bad[:int(rng.integers(len(MCAP_MAGIC), len(bad)))]
        else:
            for pos in rng.integers(len(MCAP_MAGIC), len(bad), size=int(rng.integers(1, 4))):
                bad[pos] ^= int(rng.integers(1, 256))
        p = tmp_path / f"damaged{i}.mcap"
        p.write_bytes(bytes(bad))
        rc = main(["replay", str(p)])
        err = capsys.readouterr().err
        assert rc in (0, 2), (i, rc, err)
        errors = [line for line in err.splitlines() if line.startswith("tagnav: error: ")]
        assert rc != 2 or (len(errors) == 1 and str(p) in errors[0]), (i, err)
        assert "Traceback" not in err
        outcomes[rc] += 1
    assert outcomes[0] > 0 and outcomes[2] > 0, outcomes


# ------------------------------------------------------------------ tagnav convert

@pytest.fixture(scope="module")
def tnrec(tmp_path_factory):
    """A .tnrec of a few frames through its Recorder: textured grey images, twists, estimates."""
    from types import SimpleNamespace

    from estimator.camera import load_camera
    from gcs.config import load_config
    from gcs.record import Recorder
    from link.types import Twist

    cfg = load_config()
    cam = load_camera(cfg.resolve(cfg.camera.calibration))
    path = tmp_path_factory.mktemp("tnrec") / "old.tnrec"
    rec = Recorder(path, cfg)
    rng = np.random.default_rng(1)
    base = (rng.random((cam.height // 8, cam.width // 8)) * 255).astype(np.uint8)
    frames = []
    for i in range(12):
        t = 1_000_000 + i * 33_333
        rec.twist(Twist(t - 1000, [0.2, 0.0, 0.0], [0.0, 0.0, 0.01], "LOCAL_POSITION_NED+ATTITUDE"))
        img = np.kron(np.roll(base, i, axis=1), np.ones((8, 8), np.uint8))[:cam.height, :cam.width]
        frames.append(img)
        rec.frame(SimpleNamespace(seq=i, capture_time_us=t, image=img))
        rec.estimate(i, SimpleNamespace(time_us=t, position_ned=[1.0, 2.0, -1.5 - i * 0.01], rpy=[0.0, 0.1, 1.2],
                                        covariance=np.eye(6) * 1e-4, reset_counter=0))
    rec.coast(1_000_000 + 12 * 33_333)
    rec.close()
    return path, frames


@pytest.mark.parametrize("video", ["png", "h264"])
def test_convert_writes_the_tnrec_as_a_valid_mcap(tnrec, tmp_path, capsys, video):
    from gcs.mcap_record import records

    src, frames = tnrec
    dst = tmp_path / "old.mcap"
    assert main(["convert", str(src), str(dst), "--video", video]) == 0
    assert json.loads(capsys.readouterr().out)["frames"] == len(frames)
    v = validate(dst)
    assert v["messages"]["/tagnav/frame"] == len(frames) and v["messages"]["/tagnav/estimate"] == len(frames)
    assert v["messages"].get("/camera/h264", 0) == (len(frames) if video == "h264" else 0)
    got = [(h, img) for kind, h, img in records(dst) if kind == "F"]
    assert [h["seq"] for h, _ in got] == list(range(len(frames)))
    err = [np.abs(img.astype(int) - f.astype(int)) for (_, img), f in zip(got, frames)]
    if video == "png":  # lossless: the replay of the converted file is exact
        assert all(e.max() == 0 for e in err)
    else:               # re-encoded near-lossless (qp 4, and the grey <-> YUV range conversion)
        assert max(e.mean() for e in err) < 1.0 and max(e.max() for e in err) <= 12
    est = [h for kind, h, _ in records(dst) if kind == "E"]
    assert [e["position_ned"][2] for e in est] == [-1.5 - i * 0.01 for i in range(len(frames))]


def test_convert_refuses_what_it_cannot_write(tnrec, tmp_path, capsys):
    src, _ = tnrec
    assert main(["convert", str(src), str(tmp_path / "out.tnrec")]) == 2
    assert "expected a file ending in .mcap" in capsys.readouterr().err
    assert main(["convert", str(tmp_path / "missing.tnrec"), str(tmp_path / "out.mcap")]) == 2
    assert "missing.tnrec: no such file" in capsys.readouterr().err
    assert not (tmp_path / "out.mcap").exists()

"""PX4's ULog read as it is written (link/sitl_ulog.py).

The log is built here byte for byte in PX4's format (src/modules/logger/messages.h; the
message layouts of https://docs.px4.io/main/en/dev_log/ulog_file_format.html) and read back by
pyulog, PX4's own reader, as a check that it is the real format."""
from __future__ import annotations

import os
import random
import struct
import threading
import time

import numpy as np
from pyulog import ULog

from link.sitl_ulog import SYNC, ULogFollower, ULogParser, read_ulog

TOPICS = ("truth", "est")
VEC3 = "vec3:float x;float y;float z;"
TRUTH = ("truth:uint64_t timestamp;uint64_t timestamp_sample;float x;float y;float z;float[4] q;uint8_t flag;"
         "uint8_t[3] _padding0;vec3 acc;int16_t count;bool ok;char[2] tag;double heading;uint8_t[4] _padding1;")
EST = "est:uint64_t timestamp;float x;int32_t n;"
OTHER = "other:uint64_t timestamp;uint32_t v;"
TRUTH_ID, EST_ID, OTHER_ID = 3, 7, 9


def _msg(typ: str, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), ord(typ)) + payload


def _key(key: str) -> bytes:
    return bytes([len(key)]) + key.encode()


def _truth(k: int) -> dict:
    t = 1_000_000 + 20_000 * k
    f = [float(np.float32(v)) for v in (0.1 * k, -0.25 * k, -1.5 - 0.01 * k, 1.0, 0.0, 0.0, 0.0, 0.5, -0.5, -9.81)]
    d = {"timestamp": t + 150, "timestamp_sample": t, "x": f[0], "y": f[1], "z": f[2]}
    d.update({f"q[{i}]": f[3 + i] for i in range(4)})
    d.update({"flag": k % 256, "acc.x": f[7], "acc.y": f[8], "acc.z": f[9], "count": -k, "ok": k % 2 == 0,
              "tag[0]": 65, "tag[1]": -3, "heading": 0.001 * k})
    return d


def _truth_data(d: dict) -> bytes:   # written without the trailing padding, as PX4's logger does
    body = struct.pack("<QQfff4fB3xfffh?bbd", d["timestamp"], d["timestamp_sample"], d["x"], d["y"], d["z"],
                       *(d[f"q[{i}]"] for i in range(4)), d["flag"], d["acc.x"], d["acc.y"], d["acc.z"],
                       d["count"], d["ok"], d["tag[0]"], d["tag[1]"], d["heading"])
    return _msg("D", struct.pack("<H", TRUTH_ID) + body)


def _est(k: int) -> dict:
    return {"timestamp": 1_005_000 + 10_000 * k, "x": float(np.float32(0.3 * k)), "n": 1000 - k}


def _est_data(d: dict) -> bytes:
    return _msg("D", struct.pack("<HQfi", EST_ID, d["timestamp"], d["x"], d["n"]))


def _head() -> bytes:
    out = b"ULog\x01\x12\x35" + b"\x01" + struct.pack("<Q", 123456)
    out += _msg("B", bytes(40))   # flag bits: no flags, no appended data
    out += _msg("I", _key("char[7] sys_name") + b"PX4 SIH")
    out += _msg("M", b"\x00" + _key("char[3] perf") + b"abc")
    out += _msg("P", _key("float MPC_XY_P") + struct.pack("<f", 0.95))
    out += _msg("P", _key("int32_t SYS_HITL") + struct.pack("<i", 2))
    out += _msg("Q", b"\x01" + _key("float MPC_XY_P") + struct.pack("<f", 0.9))
    for f in (VEC3, TRUTH, EST, OTHER):
        out += _msg("F", f.encode())
    out += _msg("A", struct.pack("<BH", 0, TRUTH_ID) + b"truth")
    out += _msg("A", struct.pack("<BH", 1, EST_ID) + b"est")
    out += _msg("A", struct.pack("<BH", 0, OTHER_ID) + b"other")
    return out


def _log(n: int = 300, cut_at: int = -1, cut: bytes = b"") -> tuple[bytes, list]:
    """A log of n truth samples, an est sample each second one, other topics and messages between;
    ``cut`` goes in before a sync message after sample ``cut_at``. Returns the bytes and every
    (topic, multi_id, fields) in it."""
    out, sent = bytearray(_head()), []
    for k in range(n):
        d = _truth(k)
        out += _truth_data(d)
        sent.append(("truth", 0, d))
        if k % 2:
            e = _est(k)
            out += _est_data(e)
            sent.append(("est", 1, e))
        out += _msg("D", struct.pack("<HQI", OTHER_ID, 1_000_000 + k, k))
        if k == cut_at:
            out += cut
        if k % 25 == 0 or k == cut_at:
            out += _msg("S", SYNC)
        if k == 40:
            out += _msg("O", struct.pack("<H", 35))   # a dropout of 35 ms
            out += _msg("L", b"6" + struct.pack("<Q", 1_800_000) + b"[commander] Takeoff detected")
            out += _msg("C", b"6" + struct.pack("<HQ", 2, 1_800_000) + b"tagged")
            out += _msg("P", _key("float MPC_XY_P") + struct.pack("<f", 1.1))
            out += _msg("Z", b"from a newer PX4")   # an unknown message type: skipped by its size
    return bytes(out), sent


def _feed_in_pieces(data: bytes, seed: int, most: int) -> tuple[ULogParser, list]:
    parser, got, rng, i = ULogParser(TOPICS), [], random.Random(seed), 0
    while i < len(data):
        k = rng.randrange(1, most)
        got += parser.feed(data[i:i + k])
        i += k
    return parser, got


def test_the_parser_reads_what_pyulog_reads(tmp_path):
    data, sent = _log()
    path = tmp_path / "log.ulg"
    path.write_bytes(data)
    ref = ULog(str(path))   # PX4's reader takes these bytes as a ULog
    assert not ref.file_corruption and ref.start_timestamp == 123456
    assert ref.msg_info_dict["sys_name"] == "PX4 SIH" and ref.initial_parameters["SYS_HITL"] == 2
    assert [(p[1], round(p[2], 5)) for p in ref.changed_parameters] == [("MPC_XY_P", 1.1)]
    assert [d.duration for d in ref.dropouts] == [35] and ref.logged_messages[0].message.endswith("Takeoff detected")
    parser = ULogParser(TOPICS)
    got = parser.feed(data)
    assert got == sent
    assert (parser.skipped, parser.unknown, parser.dropouts) == (0, 1, 35)
    for name, multi in (("truth", 0), ("est", 1)):
        cols = ref.get_dataset(name, multi).data
        mine = [d for n, m, d in got if (n, m) == (name, multi)]
        assert set(cols) - set(mine[0]) == ({f"_padding0[{i}]" for i in range(3)} if name == "truth" else set())
        for key in mine[0]:   # every sample, exactly
            assert cols[key].tolist() == [d[key] for d in mine], key
    cols = read_ulog(path, TOPICS)
    assert set(cols) == {"truth", "est/1"}
    assert cols["truth"]["timestamp_sample"].dtype == np.uint64 and cols["truth"]["x"].dtype == np.float32
    assert np.array_equal(cols["truth"]["q[0]"], ref.get_dataset("truth").data["q[0]"])
    assert np.array_equal(cols["est/1"]["n"], ref.get_dataset("est", 1).data["n"])


def test_the_same_bytes_in_pieces_of_any_size_give_the_same_messages():
    data, sent = _log(120)
    for seed, most in ((1, 2), (2, 7), (3, 64), (4, 3000)):
        parser, got = _feed_in_pieces(data, seed, most)
        assert got == sent and parser.skipped == 0, (seed, most)
    parser = ULogParser(TOPICS)
    assert parser.feed(data[:5]) == [] and parser.feed(data[5:12]) == []   # the header too
    assert parser.feed(data[12:]) == sent


def test_bad_bytes_are_skipped_to_the_next_sync_and_counted():
    junk = b"\x00\x00\x00" + bytes(random.Random(5).randrange(256) for _ in range(997))   # a size of 0 first
    data, sent = _log(200, cut_at=60, cut=junk)
    parser = ULogParser(TOPICS)
    assert parser.feed(data) == sent   # nothing before the junk lost, nothing after it
    assert parser.skipped == len(junk) + 3   # the junk and the sync's own header
    stray = _msg("D", struct.pack("<H", 99) + bytes(20))   # data of a msg_id no 'A' message named
    data, sent = _log(100, cut_at=10, cut=stray)
    parser = ULogParser(TOPICS)
    assert parser.feed(data) == sent and (parser.unknown, parser.skipped) == (2, 0)
    huge = struct.pack("<HB", 0xFFFF, ord("D")) + b"\x03\x00" + bytes(50)   # a size that makes no sense
    data, sent = _log(200, cut_at=60, cut=huge)
    parser, got = _feed_in_pieces(data, 9, 40)
    assert got == sent and parser.skipped == len(huge) + 3
    for seed in range(20):   # random junk, fed in pieces: every sample but ones it hides, none invented
        rng = random.Random(seed)
        junk = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 400)))
        data, sent = _log(100, cut_at=30, cut=junk)
        parser, got = _feed_in_pieces(data, seed, 500)
        assert got == sent and parser.skipped > 0, seed


def test_a_log_split_at_any_byte_reads_the_same():
    data, sent = _log(6)
    for c in range(len(data) + 1):   # a message or the header cut short waits for its rest
        parser = ULogParser(TOPICS)
        first = parser.feed(data[:c])
        assert first == sent[:len(first)] and first + parser.feed(data[c:]) == sent, c


def test_bytes_changed_cut_or_inserted_anywhere_never_raise():
    base, sent = _log(80)
    for seed in range(300):
        rng, data = random.Random(seed), bytearray(base)
        for _ in range(rng.randrange(1, 30)):
            k = rng.randrange(16, len(data))
            if rng.random() < 0.5:
                data[k] = rng.randrange(256)
            else:
                data[k:k + rng.randrange(0, 40)] = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 40)))
        if seed % 10 == 0:   # a format whose array size is a digit int() does not take
            data[16:16] = _msg("F", "x:uint8_t[²] a;".encode())
        parser, got = _feed_in_pieces(bytes(data), seed, 900)
        assert parser.messages > 0 and len(got) <= 2 * len(sent)


def _wait(cond, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.02)


def test_the_follower_reads_the_newest_log_as_it_is_written(tmp_path):
    log = tmp_path / "log"
    (log / "2026-12-23").mkdir(parents=True)
    old = log / "2026-12-23" / "09_00_00.ulg"
    old.write_bytes(_log(30)[0])
    os.utime(old, (time.time() - 60, time.time() - 60))
    got: list = []
    follower = ULogFollower(log, lambda n, m, d: got.append((n, m, d)), TOPICS, since=time.time() - 5).start()
    data, sent = _log(1500)
    new = log / "2026-12-24" / "16_22_57.ulg"

    def writer():   # 4 kB chunks, as LogWriterFile::run writes
        new.parent.mkdir()
        with open(new, "wb") as f:
            for i in range(0, len(data), 4096):
                f.write(data[i:i + 4096])
                f.flush()
                time.sleep(0.005)

    w = threading.Thread(target=writer)
    w.start()
    w.join(30)
    _wait(lambda: len(got) >= len(sent))
    t0 = time.monotonic()
    follower.stop()
    assert time.monotonic() - t0 < 2.5 and not follower._thread.is_alive()
    assert follower.path == new and follower.error is None
    assert got == sent and follower.samples == len(sent)
    assert follower.last_t == sent[-1][2]["timestamp"] * 1e-6   # est has no timestamp_sample


def test_a_file_that_is_not_ulog_is_reported_by_the_follower(tmp_path):
    bad = tmp_path / "log" / "2026-12-24" / "10_00_00.ulg"
    bad.parent.mkdir(parents=True)
    bad.write_bytes(b"\xa3\x95\x80" + bytes(100))   # an ArduPilot dataflash log by another name
    follower = ULogFollower(tmp_path / "log", lambda n, m, d: None, TOPICS, since=time.time() - 5).start()
    _wait(lambda: follower.error is not None)
    follower.stop()
    assert follower.error is not None and str(bad) in follower.error and "not a ULog file" in follower.error
    try:
        ULogParser(TOPICS).feed(b"ULog\x01\x12\x99")
    except ValueError as e:
        assert "not a ULog file" in str(e) and "ULog" in str(e)
    else:
        raise AssertionError("a bad header must raise")

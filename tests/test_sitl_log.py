"""The SITL's exact truth from its dataflash log (link/sitl_log.py) and how TruthTrack uses it.

The log is built here byte for byte in ArduPilot's format (libraries/AP_Logger/LogStructure.h:
0xA3 0x95, a type byte, the fields packed little-endian; FMT messages define the types), and
read back by pymavlink's own DFReader as a check that it is the real format."""
from __future__ import annotations

import random
import struct
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from link.sitl import Home
from link.sitl_truth import LATLON_TO_M, TruthTrack
from link.sitl_log import DataflashParser, SimLogFollower

SIM2_TYPE, ATT_TYPE = 201, 35


def _fmt(typ: int, name: str, fmt: str, cols: str, length: int) -> bytes:
    return b"\xa3\x95\x80" + struct.pack("<BB4s16s64s", typ, length, name.encode(), fmt.encode(), cols.encode())


def _log_head() -> bytes:
    return (_fmt(128, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns", 89)
            + _fmt(ATT_TYPE, "ATT", "QccC", "TimeUS,Roll,Pitch,Yaw", 3 + 8 + 2 + 2 + 2)
            + _fmt(SIM2_TYPE, "SIM2", "QdddfffffI", "TimeUS,PN,PE,PD,VN,VE,VD,As,ASpdU,UFC", 3 + 8 + 24 + 20 + 4))


def _sim2(t_us: int, p, v) -> bytes:
    return b"\xa3\x95" + bytes([SIM2_TYPE]) + struct.pack("<Qdddfffffi", t_us, *p, *v, 0.0, 1.0, 0)


def _att(t_us: int) -> bytes:
    return b"\xa3\x95" + bytes([ATT_TYPE]) + struct.pack("<QhhH", t_us, 10, -20, 3000)


def _truth(t: float):
    p = (1.5 + 0.4 * np.sin(t), -1.0 + 2.0 * np.sin(0.5 * t), -0.8 + 0.01 * t)
    v = (0.4 * np.cos(t), 1.0 * np.cos(0.5 * t), 0.01)
    return p, v


def _log_bytes(n: int, garbage_every: int = 0) -> tuple[bytes, list]:
    out = bytearray(_log_head())
    sent = []
    rng = random.Random(29)
    for k in range(n):
        t_us = 12_000_000 + 2500 * k
        p, v = _truth(t_us * 1e-6)
        out += _sim2(t_us, p, v)
        sent.append((t_us * 1e-6, p, v))
        if k % 3 == 0:
            out += _att(t_us)
        if garbage_every and k % garbage_every == 7:
            out += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40)))
    return bytes(out), sent


def test_the_parser_reads_every_sim2_of_a_log_fed_in_pieces(tmp_path):
    data, sent = _log_bytes(2000)
    path = tmp_path / "00000001.BIN"
    path.write_bytes(data)
    from pymavlink import DFReader

    ref = DFReader.DFReader_binary(str(path))   # pymavlink reads the same bytes as this log
    read = []
    while (m := ref.recv_match(type="SIM2")) is not None:
        read.append((m.TimeUS * 1e-6, m.PN, m.PE, m.VD))
    assert len(read) == len(sent)
    assert read[-1] == pytest.approx((sent[-1][0], sent[-1][1][0], sent[-1][1][1], sent[-1][2][2]), abs=1e-6)
    parser = DataflashParser()
    got = []
    rng = random.Random(7)
    i = 0
    while i < len(data):   # the file grows in pieces of any size, mid-message included
        k = rng.randrange(1, 700)
        got += parser.feed(data[i:i + k])
        i += k
    assert len(got) == len(sent) and parser.skipped == 0
    for (t, p, v), (ts, ps, vs) in zip(got, sent):
        assert t == pytest.approx(ts, abs=1e-9)
        assert np.allclose(p, ps, atol=1e-12) and np.allclose(v, vs, atol=1e-6)


def test_bytes_that_are_no_message_are_skipped_and_counted():
    data, sent = _log_bytes(600, garbage_every=50)
    parser = DataflashParser()
    got = parser.feed(data)
    assert parser.skipped > 0
    # a garbage byte run can only hide the message it runs into, never invent one
    assert len(sent) - 12 <= len(got) <= len(sent)
    exact = {round(t, 6): p for t, p, _ in sent}
    assert all(np.allclose(p, exact[round(t, 6)]) for t, p, _ in got)


def test_the_follower_reads_the_newest_log_as_it_is_written(tmp_path):
    logs = tmp_path / "logs"
    logs.mkdir()
    old = logs / "00000001.BIN"
    old.write_bytes(_log_bytes(50)[0])
    since = time.time() + 0.01
    time.sleep(0.05)
    got: list = []
    follower = SimLogFollower(logs, lambda t, p, v: got.append(t), since=since).start()
    data, sent = _log_bytes(3000)
    new = logs / "00000002.BIN"

    def writer():   # 4 kB chunks every 20 ms, as AP_Logger_File::io_timer writes
        with open(new, "wb") as f:
            for i in range(0, len(data), 4096):
                f.write(data[i:i + 4096])
                f.flush()
                time.sleep(0.02)

    w = threading.Thread(target=writer)
    w.start()
    w.join(30)
    deadline = time.monotonic() + 10
    while len(got) < len(sent) and time.monotonic() < deadline:
        time.sleep(0.05)
    follower.stop()
    assert follower.path == new and follower.error is None
    assert got == [s[0] for s in sent]


def _sim_state(home: Home, t: float):
    (n, e, d), (vn, ve, vd) = _truth(t)
    return SimpleNamespace(lat_int=home.lat_e7 + int(n / LATLON_TO_M),
                           lon_int=home.lon_e7 + int(e / (LATLON_TO_M * home.lon_scale)),
                           alt=np.float32(int(round(home.alt_m * 100) - d * 100) / 100.0),
                           vn=vn, ve=ve, vd=vd, q1=1.0, q2=0.0, q3=0.0, q4=0.0)


def test_the_truth_is_exact_where_the_log_is_and_carried_on_the_velocity_beyond_it():
    home = Home(47.397742, 8.545594, 488.0)
    track = TruthTrack(home)
    lag_s = 0.15   # SIM2 reaches the file this late
    for k in range(1000):   # 20 s of SIM_STATE at 50 Hz, SIM2 at 400 Hz up to lag_s before it
        t = 0.02 * k
        track.add(t, _sim_state(home, t))
        for j in range(8):
            tx = t - lag_s + 0.0025 * j
            if tx >= 0:
                track.add_exact(tx, *_truth(tx))
        if k > 100 and k % 7 == 0:   # the camera asks 30 ms in the past: beyond the log, inside SIM_STATE
            tc = t - 0.03
            assert track.exact_until() < tc
            p, v, _ = track.at(tc)
            assert np.abs(p - np.array(_truth(tc)[0])).max() < 0.2e-3
            assert np.abs(v - np.array(_truth(tc)[1])).max() < 5e-3
    track.finalise()
    t_all = np.array(track.t)
    inside = (t_all >= track.xt[0]) & (t_all <= track.exact_until())
    rebuilt = np.array(track.p)[inside]
    assert np.abs(rebuilt - np.array([_truth(t)[0] for t in t_all[inside]])).max() < 1e-6
    assert track.rebuilt_error["samples"] == int(inside.sum())
    # what SIM_STATE alone gave, measured against the exact truth: inside its steps, not exact
    assert 0.05 < max(track.rebuilt_error["rmse_mm"][:2]) < 6.0


def test_without_the_log_the_truth_is_rebuilt_from_sim_state_alone():
    home = Home(47.397742, 8.545594, 488.0)
    track = TruthTrack(home)
    for k in range(500):
        track.add(0.02 * k, _sim_state(home, 0.02 * k))
    track.finalise()
    assert track.rebuilt_error is None
    err = np.array([track.at(t)[0] - np.array(_truth(t)[0]) for t in np.arange(2.0, 9.9, 0.1)])
    assert np.abs(err).max() < 6e-3   # within the steps; not exact

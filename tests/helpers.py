"""The suite's one test-support module: the finite-difference Jacobian checker of the project,
the loopback plumbing the socket tests share (a free port, waiting for a condition, busy
loops beside a test), the local clocks the video tests stamp with and the textured scene they
stream, the RTP packet builder the depacketizer and pinning tests craft datagrams with, and
the manual clock that moves a time-based rule on instead of a sleep.

Every analytic Jacobian (Lie group, measurement model, covariance transforms) is checked
with :func:`numerical_jacobian`, on vector spaces or on SE(3) through a left perturbation.
"""
from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
import time

import numpy as np

from estimator import lie
from estimator.timebase import ns_to_us


def numerical_jacobian(f, x, eps: float = 1e-6, perturb=None) -> np.ndarray:
    """Central-difference Jacobian of ``f`` at ``x``.

    ``perturb(x, d)`` applies a tangent step ``d`` (default: ``x + d``); for a pose use
    :func:`left_se3` so that the Jacobian is over the left perturbation ``exp(d^) T``.
    ``f`` returns an array; its flattened output gives the rows.
    """
    perturb = perturb or (lambda x0, d: x0 + d)
    x = np.asarray(x, dtype=float)
    n = 6 if (x.shape[-2:] == (4, 4)) else x.size
    cols = []
    for k in range(n):
        d = np.zeros(n)
        d[k] = eps
        fp = np.asarray(f(perturb(x, d)), dtype=float).ravel()
        fm = np.asarray(f(perturb(x, -d)), dtype=float).ravel()
        cols.append((fp - fm) / (2 * eps))
    return np.stack(cols, axis=-1)


def left_se3(T, d):
    """Left perturbation of a pose: exp(d^) T."""
    return lie.se3_exp(d) @ T


def right_se3(T, d):
    """Right perturbation of a pose: T exp(d^)."""
    return T @ lie.se3_exp(d)


def random_pose(rng, trans_scale: float = 2.0) -> np.ndarray:
    xi = np.concatenate([rng.normal(scale=trans_scale, size=3), rng.uniform(-1, 1, 3)])
    return lie.se3_exp(xi)


def free_port() -> int:
    """A port on 127.0.0.1 that nothing uses right now, for TCP and for UDP alike: tests hand
    these to UDP sockets (MAVLink, video) as well as to Zenoh's TCP endpoints, and a port free
    for TCP can still be held by a UDP socket (seen: a service refusing its MAVLink port)."""
    for _ in range(100):
        t = socket.socket()
        u = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            t.bind(("127.0.0.1", 0))
            port = t.getsockname()[1]
            u.bind(("127.0.0.1", port))
            return port
        except OSError:
            continue
        finally:
            t.close()
            u.close()
    raise RuntimeError("no port free for both TCP and UDP on 127.0.0.1 in 100 tries")


def wait_for(pred, timeout: float = 5.0, step: float = 0.02):
    """Poll ``pred`` until it is true or ``timeout`` s passed; returns its last value, for the
    test to assert on (a loaded machine is late, not never: wait on a condition, not a sleep)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(step)
    return pred()


def now_us() -> int:
    """The local monotonic clock in µs: the "vehicle clock" of the loopback video tests."""
    return int(time.monotonic() * 1e6)


class ManualClock:
    """A ``estimator.timebase.MonotonicClock`` for a time-based rule under test: this host's
    monotonic clock plus what the test moved it on by (:meth:`advance`). A silence the rule
    waits for (a video stream's relock, a vehicle's silence, a resend period) is skipped, not
    slept; the peers on the other end of the socket (a real sender, a real vehicle) keep their
    own real time, so everything else the code reads (its socket timeouts, the TIMESYNC
    stamps) is unchanged. It only goes forward, as a monotonic clock does. :meth:`freeze`
    stops it (then only :meth:`advance` moves it): a window the rule must not see pass on a
    loaded machine stays open until the test moves on."""

    def __init__(self) -> None:
        self.offset_ns = 0
        self._frozen_ns: int | None = None

    def advance(self, seconds: float) -> None:
        if seconds < 0:
            raise ValueError(f"ManualClock.advance({seconds}): a monotonic clock does not go back")
        self.offset_ns += int(round(seconds * 1e9))

    def freeze(self) -> None:
        if self._frozen_ns is None:
            self._frozen_ns = time.monotonic_ns()

    def monotonic_ns(self) -> int:
        return (time.monotonic_ns() if self._frozen_ns is None else self._frozen_ns) + self.offset_ns

    def monotonic(self) -> float:
        return self.monotonic_ns() / 1e9


class LocalClock:
    """A vehicle clock that is this host's monotonic clock (µs), for a video source's ``clock``."""

    def to_vehicle_us(self, local_monotonic_ns: int) -> int:
        return ns_to_us(local_monotonic_ns)


def scene(i: int, width: int, height: int, seed: int = 7) -> np.ndarray:
    """Frame ``i`` of a textured gray scene that moves 3 px a frame (blocks of 8 px and a white
    rectangle), like a render: what the video tests encode, stream and compare after decoding."""
    rng = np.random.default_rng(seed)
    tex = np.kron(rng.integers(0, 255, (height // 8 + 2, (width + 400) // 8 + 2)).astype(np.uint8),
                  np.ones((8, 8), np.uint8))
    k = i % 100
    img = tex[:height, 3 * k: 3 * k + width].copy()
    img[height // 8: height // 4, 40 + k: 120 + k] = 255
    return img


def emulation_prevention(payload: bytes) -> bytes:
    """An H.264 RBSP as its NAL unit carries it: 03 after every 00 00 that a byte 00-03 follows."""
    out, zeros = bytearray(), 0
    for b in payload:
        if zeros >= 2 and b <= 3:
            out.append(3)
            zeros = 0
        out.append(b)
        zeros = zeros + 1 if b == 0 else 0
    return bytes(out)


def rtp_packet(seq: int, ts: int, payload: bytes, ssrc: int = 1234, marker: bool = False, pt: int = 96) -> bytes:
    """An RTP datagram (RFC 3550, version 2, no CSRC or extension): 12 header bytes, then ``payload``."""
    return (bytes((0x80, (0x80 if marker else 0) | pt)) + (seq & 0xFFFF).to_bytes(2, "big")
            + (ts & 0xFFFFFFFF).to_bytes(4, "big") + ssrc.to_bytes(4, "big") + payload)


@contextlib.contextmanager
def busy_loops(n: int):
    """``n`` processes that spin while the block runs: the slow end of machine speed for one
    test (``--busy-loops`` does it for the whole session). Stopped on exit, whatever happens."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(max(0, n))]
    try:
        yield procs
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait(timeout=5)


def scaled_camera_yaml(text: str, scale: float) -> str:
    """A camera calibration (OpenCV FileStorage YAML, as configs/cameras/) with its image and
    intrinsics scaled by ``scale`` per axis, the distortion unchanged: the same lens at another
    resolution. Pixel centres map as ``(u + 0.5) * scale - 0.5``."""
    import re

    def field(k: str) -> int:
        m = re.search(rf"^{k}: (\d+)$", text, re.M)
        if m is None:
            raise ValueError(f"camera calibration: no {k}")
        return int(m.group(1))

    w, h = field("image_width"), field("image_height")
    m = re.search(r"(camera_matrix:[^\[]*\[)([^\]]*)\]", text)
    if m is None:
        raise ValueError("camera calibration: no camera_matrix data")
    k = [float(x) for x in m.group(2).split(",")]
    if len(k) != 9:
        raise ValueError(f"camera calibration: camera_matrix has {len(k)} numbers, not 9")
    fx, cx, fy, cy = k[0] * scale, (k[2] + 0.5) * scale - 0.5, k[4] * scale, (k[5] + 0.5) * scale - 0.5
    out = text.replace(f"image_width: {w}", f"image_width: {round(w * scale)}")
    out = out.replace(f"image_height: {h}", f"image_height: {round(h * scale)}")
    return out[:m.start(2)] + f" {fx!r}, {k[1]!r}, {cx!r}, {k[3]!r}, {fy!r}, {cy!r}, {k[6]!r}, {k[7]!r}, {k[8]!r} " \
        + out[m.end(2):]


def shipped_scenario(name: str) -> str:
    """The shipped scenario file configs/scenarios/NAME.toml, whatever ``--camera-scale`` (which
    makes a named scenario read from a copy with scaled cameras): for the flights whose checks
    are set by the shipped camera's resolution, not by the CPU."""
    from tagnav_configs import shipped

    return str(shipped("scenarios") / f"{name}.toml")


def scaled_configs(folder, scale: float):
    """A copy of configs/ in ``folder`` whose cameras (configs/cameras/*.yaml) are scaled by
    ``scale`` (:func:`scaled_camera_yaml`) and whose scenarios refer to them, as the shipped
    ones do (``../cameras/``); every other file is the shipped one (a symbolic link). Returns
    the copy's scenarios folder, for ``link.fakevehicle.scenario.SCENARIO_DIR``."""
    from pathlib import Path

    from tagnav_configs import shipped

    src, dst = Path(shipped("scenarios")).parent, Path(folder)
    for entry in src.iterdir():
        if entry.name == "cameras":
            (dst / "cameras").mkdir(parents=True, exist_ok=True)
            for cam in entry.iterdir():
                target = dst / "cameras" / cam.name
                if cam.suffix in (".yaml", ".yml"):
                    target.write_text(scaled_camera_yaml(cam.read_text(), scale))
                else:
                    target.symlink_to(cam.resolve())
        elif entry.name == "scenarios":
            (dst / "scenarios").mkdir(parents=True, exist_ok=True)
            for f in entry.iterdir():
                if f.is_file():
                    (dst / "scenarios" / f.name).write_text(f.read_text())
        else:
            (dst / entry.name).symlink_to(entry.resolve())
    return dst / "scenarios"


#: A fake vehicle whose camera paused this long was not run by the machine (its camera and
#: its telemetry both stopped: a starved process), not failed by the service.
VEHICLE_STALL_S = 1.0


def fly_steady(*args, **kw):
    """``gcs.demo.fly`` for the flights whose accuracy and tracking checks assume a steady vehicle.

    A flight in which the fake vehicle itself stalled (its camera's longest pause above
    VEHICLE_STALL_S, from its own report) fails here, loudly and with the vehicle's own numbers:
    it is not flown again. On two cores a vehicle starved of CPU is what a CPU regression of the
    service looks like, so a second flight accepted in its place would hide one. Scenarios with
    a scheduled video dropout are not for this helper."""
    import pytest

    from gcs.demo import fly

    res = fly(*args, **kw)
    v = res["vehicle"]
    gap = v.get("camera_gap_max_s") or 0.0
    if gap > VEHICLE_STALL_S:
        pytest.fail(f"the fake vehicle's camera paused {gap:.1f} s at t = {v.get('camera_gap_at_s')} s "
                    f"(> {VEHICLE_STALL_S} s): the machine did not run the vehicle; the service ended "
                    f"{res.get('service', {}).get('state', '?')}", pytrace=False)
    return res


def assert_frames_accounted(res: dict, slack: int = 3) -> None:
    """Nothing vanishes between the decoder and the autopilot without a counter, whatever the
    CPU: every decoded frame was processed by the core, superseded in the hand-off slot
    (``video.dropped``: the pipeline was behind) or refused, by the video source (late, future,
    no clock, a refused timestamp step) or by the core (older than its filter, repeated, of
    the wrong size); every estimate the
    core made went out or was counted not sent (too old, no clock, the radio's budget). These
    are what an estimate ratio stands for on a machine of any speed (the ratio itself is the
    CPU left: tools/bench_service.py). ``slack``: the frames and estimates in flight when the
    status was read: a frame counted decoded that the video thread is still handing over, one in
    the hand-off slot and one the estimator thread has taken but not yet counted (estimates: one
    made and not yet judged by the link, one in its hold)."""
    s = res["service"]
    vid, core = s["video"], s["core"]
    refused = ("dropped", "late", "frames_future", "no_clock", "pts_refused")
    core_refused = ("frames_late", "frames_repeated", "frames_wrong_size")   # not in core["frames"]
    handled = core["frames"] + sum(vid[k] for k in refused) + sum(core[k] for k in core_refused)
    assert 0 <= vid["decoded"] - handled <= slack, dict(decoded=vid["decoded"], frames=core["frames"],
                                                         **{k: vid[k] for k in refused},
                                                         **{k: core[k] for k in core_refused})
    out = s["estimates_sent"] + sum(v for k, v in s["estimates_not_sent"].items() if k != "lost")
    assert 0 <= core["estimates"] - out <= slack, dict(estimates=core["estimates"], sent=s["estimates_sent"],
                                                       not_sent=s["estimates_not_sent"])


def mcap_top_records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of the top-level records of an MCAP file."""
    import struct

    from gcs.mcap_record import MCAP_MAGIC

    out, i = [], len(MCAP_MAGIC)
    while i + 9 <= len(data) - len(MCAP_MAGIC):
        op, length = struct.unpack("<BQ", data[i:i + 9])
        out.append((i, op, length))
        i += 9 + length
    return out


TX_WITHHELD = ("tx_too_old", "tx_vehicle_silent", "tx_future", "tx_old_clock", "tx_missed_slot", "tx_dropped",
               "tx_no_vehicle", "tx_decimated")


def tx_withheld(mavlink_status: dict) -> int:
    """Estimates the link withheld and counted (its last checks before the wire)."""
    return sum(int(mavlink_status.get(k) or 0) for k in TX_WITHHELD)


def trace_within_k_sigma(trace: dict, k: float, settle_s: float = 1.0) -> float:
    """Share of a flight's estimates (after ``settle_s``) whose NED error is within k sigma on every axis."""
    from estimator.stats import within_k_sigma

    use = np.asarray(trace["t"]) >= settle_s
    err = np.asarray(trace["est"]) - np.asarray(trace["truth"])
    return float(within_k_sigma(err[use], np.asarray(trace["sigma"])[use], k))


def frame_estimates_within_k_sigma(trace: dict, frame_times: set[int], k: float, settle_s: float = 1.0) -> tuple[float, int]:
    """Share of a flight's frame estimates (those stamped with a processed frame's capture time,
    after ``settle_s``) whose NED error is within k sigma on every axis, and how many there were."""
    from estimator.stats import within_k_sigma

    t = np.asarray(trace["t"])
    use = (t >= settle_s) & np.array([int(u) in frame_times for u in trace["usec"]], dtype=bool)
    err = np.asarray(trace["est"]) - np.asarray(trace["truth"])
    n = int(use.sum())
    return (float(within_k_sigma(err[use], np.asarray(trace["sigma"])[use], k)) if n else float("nan")), n

"""The user examples run against the real thing: examples/subscribe_pose.py receives, from a
real Zenoh session on 127.0.0.1, the pose payload the service builds, and prints its numbers."""
from __future__ import annotations

import math
import re
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from gcs.service import Service
from link.bus import Bus, loopback_config
from tests.helpers import free_port

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "subscribe_pose.py"


def _service_pose_payload(k: int) -> dict:
    """The service's own payload builder (``Service._pose_payload``) on a made-up estimate."""
    yaw = math.radians(10.0 + k)
    cov = np.diag([0.02 ** 2, 0.03 ** 2, 0.01 ** 2, 1e-4, 1e-4, 1e-4])
    res = SimpleNamespace(
        capture_time_us=5_000_000 + 50_000 * k, seq=k, state="tracking", estimate=object(),
        detections=[dict(id=0, used=True), dict(id=7, used=False), dict(id=2, used=True)],
        pose=dict(position_map=[0.1, 0.2, 1.0], position_ned=[1.25 + k, -0.5, -1.5],
                  rpy_ned=[0.0, 0.0, yaw], q_ned=[math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)],
                  cov_xyz_rpy_ned=cov))
    return Service._pose_payload(SimpleNamespace(core=SimpleNamespace(reset_counter=3)), res)


@pytest.mark.parametrize("session", ["connect", "zenoh_config"])
def test_subscribe_pose_example_prints_the_published_pose(session, tmp_path):
    port = free_port()
    pub = Bus(loopback_config(listen_port=port), "uav7")
    if session == "connect":
        how = ["--connect", f"tcp/127.0.0.1:{port}"]
    else:   # a whole Zenoh config file, as for a secured bus
        cfg = tmp_path / "zenoh.json5"
        cfg.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:%d"] }, '
                       'scouting: { multicast: { enabled: false } } }' % port)
        how = ["--zenoh-config", str(cfg)]
    proc = subprocess.Popen([sys.executable, str(EXAMPLE), *how, "--vehicle", "uav7", "--count", "3"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        k = 0
        deadline = time.monotonic() + 60.0   # bounded: the example is killed below if it hangs
        while proc.poll() is None and time.monotonic() < deadline:
            pub.publish("pose", _service_pose_payload(k % 5))
            k += 1
            time.sleep(0.05)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        pub.close()
    assert proc.returncode == 0, err
    lines = out.strip().splitlines()
    assert len(lines) == 3, (out, err)
    for line in lines:
        m = re.match(r"uav7 t=(\S+)s tracking N=(\S+) E=(\S+) D=(\S+) m yaw=(\S+) deg sigma=(\S+) m "
                     r"sent=True tags=\[0, 2\]$", line)
        assert m, line
        t, n, e, d, yaw, sigma = map(float, m.groups())
        j = round((t - 5.0) / 0.05)          # which of the published poses this line is
        assert 0 <= j < 5 and math.isclose(t, 5.0 + 0.05 * j, abs_tol=1e-6), line
        assert (n, e, d) == (1.25 + j, -0.5, -1.5), line
        assert math.isclose(yaw, 10.0 + j, abs_tol=0.05), line
        assert math.isclose(sigma, 0.03, abs_tol=5e-4), line   # the largest position sigma (east)


@pytest.mark.parametrize("fmt, scheme, query", [("mpegts", "udp", "?pkt_size=1316"), ("rtp", "rtp", "?pkt_size=1200")])
def test_ffmpeg_senders_of_the_video_docs_decode_in_mapped_mode(fmt, scheme, query):
    """docs/video-pipelines.md's FFmpeg senders (H.264, no B-frames, GOP 30; MPEG-TS to
    ``udp://...?pkt_size=1316``, or RTP) through FFmpeg's own muxers and UDP protocol (PyAV):
    every frame decodes in ``mapped`` mode, on FFmpeg's timestamp epoch (MPEG-TS from 1.4 s, RTP
    from a random value), not the vehicle's."""
    import threading

    import av

    from link.video.source import VideoSource

    port = free_port()
    src = VideoSource(f"{scheme}://127.0.0.1:{port}", timestamps="mapped", latency_ms=20.0).start()
    n_frames = 60

    def send() -> None:
        out = av.open(f"{scheme}://127.0.0.1:{port}{query}", "w", format=fmt)
        st = out.add_stream("libx264", rate=30)
        st.width, st.height, st.pix_fmt = 640, 360, "yuv420p"
        st.options = {"tune": "zerolatency", "preset": "ultrafast", "g": "30", "bf": "0"}
        t0 = time.monotonic()
        for i in range(n_frames):
            img = np.zeros((360, 640, 3), np.uint8)
            img[:, (i * 7) % 640:] = 255
            frame = av.VideoFrame.from_ndarray(img, format="rgb24")
            frame.pts = i
            for pkt in st.encode(frame):
                out.mux(pkt)
            time.sleep(max(0.0, t0 + (i + 1) / 30 - time.monotonic()))
        for pkt in st.encode(None):
            out.mux(pkt)
        out.close()

    sender = threading.Thread(target=send, daemon=True)
    sender.start()
    captures = []
    deadline = time.monotonic() + 30.0
    try:
        while time.monotonic() < deadline and (sender.is_alive() or len(captures) == 0):
            fr = src.latest(0.2)
            if fr is not None:
                captures.append(fr.capture_time_us)
        sender.join(10)
        time.sleep(0.3)   # the last datagrams
    finally:
        src.stop()
    c = src.counters()
    assert c["corrupt"] == 0 and c["gaps"] == 0, c
    assert c["decoded"] >= n_frames - 2, c      # the encoder may hold the last one or two at close
    assert c["clock_map"]["offset_s"] is not None, c
    assert captures and all(b > a for a, b in zip(captures, captures[1:])), captures

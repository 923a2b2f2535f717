"""Video link latency on loopback: capture -> decoded frame available, H.264 over UDP.

    python tools/bench_video.py [--frames 300] [--size 856x480]

The fake vehicle's streamer encodes textured frames at 30 fps; link.video decodes them. The
"vehicle clock" is this host's monotonic clock, so latency = frame.arrival_time - capture.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from link.fakevehicle.streamer import H264Streamer
from link.video import open_video


def scene(i: int, w: int, h: int) -> np.ndarray:
    rng = np.random.default_rng(7)
    tex = np.kron(rng.integers(0, 255, (h // 8 + 2, (w + 1200) // 8 + 2)).astype(np.uint8), np.ones((8, 8), np.uint8))
    img = tex[:h, 3 * (i % 300): 3 * (i % 300) + w].copy()
    img[h // 4: h // 2, 100 + i % 300: 260 + i % 300] = 255
    return img


def run(container: str, frames: int, w: int, h: int) -> dict:
    scheme = "udp" if container == "mpegts" else "rtp"
    lat = []
    with open_video(f"{scheme}://127.0.0.1:0") as src:
        with H264Streamer(f"udp://127.0.0.1:{src.local_address[1]}", w, h, container=container) as st:
            t_next = time.monotonic()
            for i in range(frames):
                st.send(scene(i, w, h), int(time.monotonic() * 1e6))
                f = src.latest(0.2)
                if f is not None and i > 0:
                    lat.append(f.arrival_time * 1e3 - f.capture_time_us / 1e3)
                t_next += 1 / 30
                time.sleep(max(0.0, t_next - time.monotonic()))
            kbps = st.bytes_sent * 8 / 1000 / (frames / 30)
    lat = np.array(lat)
    return dict(container=container, frames=frames, got=len(lat) + 1, p50=np.median(lat), p95=np.percentile(lat, 95),
                max=lat.max(), kbps=kbps, counters=src.counters())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--size", default="856x480")
    a = ap.parse_args()
    w, h = map(int, a.size.split("x"))
    print(f"{'container':10} {'frames':>6} {'decoded':>7} {'p50 ms':>7} {'p95 ms':>7} {'max ms':>7} {'kbit/s':>7}  corrupt/late/dropped")
    for c in ("mpegts", "rtp"):
        r = run(c, a.frames, w, h)
        k = r["counters"]
        print(f"{c:10} {r['frames']:6d} {k['decoded']:7d} {r['p50']:7.1f} {r['p95']:7.1f} {r['max']:7.1f} {r['kbps']:7.0f}"
              f"  {k['corrupt']}/{k['late']}/{k['dropped']}")


if __name__ == "__main__":
    main()

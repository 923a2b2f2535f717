"""How many frames of the fake camera's stream survive datagram loss, by key-frame interval and bitrate.

    python tools/bench_keyframes.py [--scenario sls] [--frames 120] [--loss 0.01] [--trials 400]

Renders ``--frames`` frames of the scenario's flight (from t = 2 s), encodes them with the fake
vehicle's H.264 streamer (RTP, 1400-byte datagrams) for each key-frame interval and bitrate,
and counts the datagrams of every frame. A frame is usable when it and every frame back to its
IDR arrived whole (what TagNav's decoder gate requires, ``link/video/rtp.py``); with independent
loss ``--loss`` per datagram, the share of usable frames is averaged over ``--trials`` draws.
"""
from __future__ import annotations

import argparse
import socket
import sys

import numpy as np


def usable_share(sizes: np.ndarray, gop: int, loss: float, trials: int, seed: int = 1) -> float:
    rng = np.random.default_rng(seed)
    # frame k of n datagrams arrived whole with probability (1 - loss)^n
    whole = rng.random((trials, len(sizes))) < (1.0 - loss) ** np.asarray(sizes, dtype=float)
    out = np.zeros(trials)
    for start in range(0, len(sizes), gop):
        run = np.cumprod(whole[:, start:start + gop], axis=1)   # whole back to the IDR
        out += run.sum(axis=1)
    return float(np.mean(out / len(sizes)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="sls")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--loss", type=float, default=0.01)
    ap.add_argument("--trials", type=int, default=400)
    ap.add_argument("--keyframes", default="1,0.5,0.333", help="seconds between IDRs, comma-separated")
    ap.add_argument("--bitrates", default="default,2000", help="kbit/s ('default': the streamer's 4 Mbit/s)")
    args = ap.parse_args(argv)

    from link.fakevehicle.scenario import load_scenario
    from link.fakevehicle.streamer import H264Streamer
    from link.fakevehicle.vehicle import FakeVehicle, VehicleOptions

    sc = load_scenario(args.scenario)
    renderer = FakeVehicle(sc, VehicleOptions(duration=sc.duration))._renderers[0][1]
    print(f"rendering {args.frames} frames of {sc.name} ...", file=sys.stderr)
    imgs = [renderer.render(sc.trajectory.pose(min(sc.duration, 2.0 + k / sc.rate_hz))) for k in range(args.frames)]
    width, height = sc.camera.width, sc.camera.height
    if width is None or height is None:
        raise ValueError(f"{sc.name}: the camera needs its image size")
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    print(f"\n{sc.name}, {sc.camera.width}x{sc.camera.height} at {sc.rate_hz:.0f} fps, {args.loss * 100:.1f} % "
          f"independent datagram loss\n")
    print(f"{'key frame s':>11} {'kbit/s':>7} {'IDR dgrams':>10} {'P dgrams':>8} {'usable':>7}")
    try:
        for key_s in (float(x) for x in args.keyframes.split(",")):
            gop = max(1, round(key_s * sc.rate_hz))
            for br in args.bitrates.split(","):
                rate = None if br == "default" else float(br)
                st = H264Streamer(f"udp://127.0.0.1:{rx.getsockname()[1]}", width=width,
                                  height=height, fps=sc.rate_hz, gop=gop, bitrate_kbit_s=rate,
                                  container="rtp")
                sizes = []
                for k, im in enumerate(imgs):
                    d0 = st.datagrams_sent
                    st.send(im, 1_000_000 + int(k * 1e6 / sc.rate_hz))
                    sizes.append(st.datagrams_sent - d0)
                    try:
                        while True:
                            rx.recv(65536, socket.MSG_DONTWAIT)
                    except BlockingIOError:
                        pass
                st.close()
                sz = np.array(sizes)
                idr = sz[::gop]
                p = np.delete(sz, np.arange(0, len(sz), gop))
                share = usable_share(sz, gop, args.loss, args.trials)
                print(f"{key_s:11.3f} {br:>7} {idr.mean():10.1f} {p.mean():8.1f} {share * 100:6.0f}%", flush=True)
    finally:
        rx.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

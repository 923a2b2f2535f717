"""The estimator core's CPU per frame on a recorded flight, with and without direct tracking.

    python tools/bench_replay.py [RECORDING] [--passes 3] [--gap-ms 0]

Without a recording it first flies and records one (``tagnav demo --duration 20 --record``,
SLS at 856x480). The recorded frames are decoded once, then fed through
``EstimatorCore.process_frame`` (``gcs.replay.core_events``: the core the live service built,
the recorded twists) in passes alternating ``detector.direct_tracking`` off and on; per pass
it prints the thread CPU per frame, and for the last pass of each the detector's counters.
Then how far the estimates of the two differ, and how far the corners the filter predicted
(``EstimatorCore.predicted_corners``, before the update) were from the ones direct tracking
refined (pixels, the largest of a tag's four). ``--gap-ms``: sleep this long before each frame,
as the service idles between frames (its cost per frame grows with the gap: the core comes
back to cold caches; ``docs/service.md`` "CPU per vehicle"); negative: busy-wait instead.
``--sweep-mb``: read through that many MB of memory before each frame instead (what other
threads do to the caches between two frames).
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _frames(rec: str) -> dict:
    from gcs.replay import core_events

    return {h["seq"]: img for _, kind, h, img in core_events(rec) if kind == "F"}


def run_pass(rec: str, images: dict, direct: bool, gap_s: float = 0.0, corner_errors: list | None = None,
             sweep: np.ndarray | None = None):
    """One pass: (ms of thread CPU a frame, counters, {seq: position NED}). With
    ``corner_errors`` (a list), appends for each tracked view how far the predicted corners
    were from the refined ones (px, the worst corner)."""
    import cv2

    import gcs.replay as replay
    from estimator.core import EstimatorCore

    decode = cv2.imdecode
    cv2.imdecode = lambda *a, **k: np.zeros((1, 1), np.uint8)   # the frames are decoded already
    predicted: dict = {}
    original = EstimatorCore.predicted_corners

    def spy(self, ids, camera=0, border=None):   # what the filter predicted, for the comparison
        out = original(self, ids, camera, border)
        predicted.update({i: uv for i, uv in (out or [])})
        return out

    patched: Any = EstimatorCore   # the spy goes in for the run and out after it
    if corner_errors is not None:
        patched.predicted_corners = spy
    cpu, n, est, core = 0.0, 0, {}, None
    try:
        for core, kind, h, _ in replay.core_events(rec):
            core.direct_tracking = direct
            if kind == "F":
                if sweep is not None:
                    sweep.sum()
                if gap_s > 0:
                    time.sleep(gap_s)
                elif gap_s < 0:
                    end = time.perf_counter() - gap_s
                    while time.perf_counter() < end:
                        pass
                predicted.clear()
                t0 = time.thread_time()
                res = core.process_frame(images[h["seq"]], h["capture_time_us"], h["seq"])
                core.search_new_tags(images[h["seq"]])   # as the service does after each frame
                cpu += time.thread_time() - t0
                n += 1
                if res.estimate is not None:
                    est[h["seq"]] = res.estimate.position_ned.copy()
                if corner_errors is not None:
                    corner_errors.extend(_corner_errors(core.channels[0].camera, predicted, res))
            elif kind == "C":
                core.coast(h["time_us"])
    finally:
        cv2.imdecode = decode
        patched.predicted_corners = original
    return 1e3 * cpu / max(n, 1), dict(core.counters) if core else {}, est


def _corner_errors(cam, predicted: dict, res) -> list:
    out = []
    for d in res.known or []:
        if d.tag_id in predicted:    # ideal pixels back to raw ones, where the prediction is
            raw = cam.distort(d.corners)
            out.append(float(np.linalg.norm(predicted[d.tag_id] - raw, axis=1).max()))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording", nargs="?", help=".tnrec or .mcap (default: fly and record 20 s of SLS)")
    ap.add_argument("--passes", type=int, default=3, help="passes of each (the fastest counts)")
    ap.add_argument("--gap-ms", type=float, default=0.0, help="sleep before each frame (negative: busy-wait)")
    ap.add_argument("--sweep-mb", type=float, default=0.0, help="read through this much memory before each frame")
    args = ap.parse_args(argv)
    rec = args.recording
    if rec is None:
        rec = str(Path(tempfile.mkdtemp(prefix="tagnav-bench-replay-")) / "sls20.tnrec")
        print(f"recording 20 s of SLS to {rec} ...", file=sys.stderr)
        subprocess.run([sys.executable, "-m", "gcs.cli", "demo", "--duration", "20", "--record", rec, "--plot", ""],
                       check=True, stdout=subprocess.DEVNULL)
    images = _frames(rec)
    sweep = np.ones(int(args.sweep_mb * 2 ** 20) // 8) if args.sweep_mb > 0 else None
    print(f"{rec}: {len(images)} frames; gap before each frame {args.gap_ms:g} ms, memory read before each "
          f"{args.sweep_mb:g} MB\n")
    print(f"{'direct tracking':>15} {'CPU ms/frame':>12} {'full':>5} {'boxes':>5} {'tracked':>7} {'detections':>10} "
          f"{'estimates':>9}")
    best: dict = {}
    for _p in range(args.passes):
        for direct in (False, True):
            ms, c, est = run_pass(rec, images, direct, args.gap_ms * 1e-3, sweep=sweep)
            best[direct] = (min(ms, best[direct][0]) if direct in best else ms, c, est)
            print(f"{str(direct):>15} {ms:12.2f} {c.get('detect_full', 0):5d} {c.get('detect_boxes', 0):5d} "
                  f"{c.get('detect_tracked', 0):7d} {c.get('detections', 0):10d} {c.get('estimates', 0):9d}")
    a, b = best[False][2], best[True][2]
    common = sorted(set(a) & set(b))
    if common:
        d = np.array([np.abs(a[s] - b[s]).max() for s in common])
        print(f"\nfastest: {best[False][0]:.2f} ms a frame with the box search, {best[True][0]:.2f} ms with direct tracking")
        print(f"estimates of the two: {len(common)} in common, position difference max {d.max() * 1e3:.2f} mm, "
              f"median {np.median(d) * 1e3:.3f} mm")
    errs: list = []
    run_pass(rec, images, True, 0.0, corner_errors=errs)
    if errs:
        e = np.array(errs)
        print(f"predicted -> refined corners, {len(e)} tracked views (px, the worst corner of each): "
              f"p50 {np.percentile(e, 50):.2f}, p90 {np.percentile(e, 90):.2f}, p99 {np.percentile(e, 99):.2f}, "
              f"max {e.max():.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Benchmark of the TIE-EKF, the EKF and the Schmidt filter: predict and update (1 and 3 tags), single and batched.

    python tools/bench_filter.py [--batch 200] [--repeat 2000]

Prints a table of microseconds per call (median of 5 rounds). Targets on a 2-core machine:
predict <= 30 us and a 3-tag update <= 200 us single; 200 batched 3-tag updates <= 20x one.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from estimator import lie
from estimator.camera import load_camera
from estimator.ekf import FilterConfig, TagEKF, measurement_model

ROOT = Path(__file__).resolve().parents[1]


def _time(fn, repeat: int) -> float:
    rounds = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(repeat):
            fn()
        rounds.append((time.perf_counter() - t0) / repeat)
    return float(np.median(rounds)) * 1e6


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=2000)
    args = ap.parse_args(argv)
    from estimator.tagmap import load_tagmap

    cam = load_camera(ROOT / "configs" / "cameras" / "bebop2.yaml")
    tm = load_tagmap(ROOT / "configs" / "maps" / "lab3.toml").with_sigma(
        np.diag([0.02, 0.02, 0.0, 0.0, 0.0, np.deg2rad(2.0)]) ** 2, frame="tag")
    T_cv = lie.make_transform(np.array([[0.0, 1, 0], [0, 0, 1], [1, 0, 0]]), np.zeros(3))
    T_vi = lie.se3_inverse(lie.make_transform(np.column_stack([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]]), [0, -2, 1.5]))
    T_it, _, sizes = tm.arrays([0, 1, 2])
    y = measurement_model(T_vi, T_cv, cam, T_it, sizes)[0]
    Sw = np.eye(6) * 1e-4
    rows = []
    for mode in ("tie", "ekf", "schmidt"):
        res = {}
        for B in (1, args.batch):
            f = TagEKF(cam, tm, T_cv, FilterConfig(mode=mode, gating=True), batch=B)
            f.initialize(T_vi, np.eye(6) * 1e-4)
            rep = max(20, args.repeat // (1 if B == 1 else 20))
            v, w = np.zeros((B, 3)), np.zeros((B, 3))
            res[B, "predict"] = _time(lambda: f.predict(0.05, v, w, Sw), rep)
            res[B, "update 1 tag"] = _time(lambda: f.update([1], y[1:2]), rep)
            res[B, "update 3 tags"] = _time(lambda: f.update([0, 1, 2], y), rep)
        for op in ("predict", "update 1 tag", "update 3 tags"):
            s, b = res[1, op], res[args.batch, op]
            rows.append((mode, op, s, b, b / s))
    print(f"{'mode':<5} {'operation':<14} {'single us':>10} {f'batch {args.batch} us':>14} {'batch/single':>13}")
    for mode, op, s, b, r in rows:
        print(f"{mode:<5} {op:<14} {s:>10.1f} {b:>14.1f} {r:>13.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

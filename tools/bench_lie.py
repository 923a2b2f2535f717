"""Benchmark the SE(3) toolkit: time per exp, log and adjoint, single and batched.

    python tools/bench_lie.py [--repeats 30]

Prints median wall time per call over repeated runs. Target: a batch of 10 000 costs less
than 50 single calls.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from estimator import lie


def _median_time(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=30)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    ops = {
        "exp": lambda x, T: lie.se3_exp(x),
        "log": lambda x, T: lie.se3_log(T),
        "adjoint": lambda x, T: lie.adjoint(T),
    }
    print(f"{'op':8s} {'batch':>7s} {'median/call':>12s} {'per element':>12s} {'batch / single':>15s}")
    for name, op in ops.items():
        single = 1.0   # the n = 1 time, measured first
        for n in (1, 100, 10_000):
            xi = rng.normal(size=(n, 6)) if n > 1 else rng.normal(size=6)
            T = lie.se3_exp(xi)
            t = _median_time(lambda op=op, xi=xi, T=T: op(xi, T), args.repeats)
            if n == 1:
                single = t
            print(f"{name:8s} {n:7d} {t * 1e6:10.1f} us {t / n * 1e6:10.3f} us {t / single:13.1f}x")
    print("target: batch of 10 000 < 50 x single call")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

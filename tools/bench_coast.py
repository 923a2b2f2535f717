"""Benchmark the service's liveness through a video dropout against the fake vehicle.

    python tools/bench_coast.py [--flights 3] [--duration 14]

Flies the `faults` scenario (a 3 s video dropout from t = 8 s; telemetry keeps coming)
and reads what the autopilot side received: how long after the last frame estimate the
first forecast arrived (gcs.pacing: inside ArduPilot's 300 ms and PX4's 400 ms), the rate
of forecasts in the gap, when the service stopped sending (``filter.max_coast_s``), and
whether the forecasts' covariance covered their error (share within 3 sigma per axis).
Prints a row per flight and the median.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from estimator.stats import within_k_sigma  # noqa: E402


def measure(res: dict, t0: float = 8.0, t1: float = 11.0) -> dict:
    tr = res["trace"]
    t = np.asarray(tr["t"])
    err = np.abs(np.asarray(tr["est"]) - np.asarray(tr["truth"]))
    sig = np.asarray(tr["sigma"])
    before = t[t < t0 + 0.05]        # frames in flight when the camera stops still arrive
    gap = t[(t > before.max()) & (t < t1)] if len(before) else np.array([])
    if not len(before) or not len(gap):
        return dict(first_ms=None, rate_hz=None, sending_s=None, within_3sigma=None, forecasts=0)
    in_gap = (t > before.max()) & (t < t1)
    return dict(first_ms=(gap[0] - before.max()) * 1e3,
                rate_hz=(len(gap) - 1) / max(1e-9, gap[-1] - gap[0]),
                sending_s=gap[-1] - before.max(),
                within_3sigma=float(within_k_sigma(err[in_gap], sig[in_gap], 3)),
                forecasts=int(len(gap)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--flights", type=int, default=3, help="flights to fly (default 3)")
    ap.add_argument("--duration", type=float, default=14.0, help="seconds per flight (default 14)")
    args = ap.parse_args(argv)
    from gcs.demo import fly

    rows = []
    print(f"{'flight':>6} {'first forecast ms':>18} {'forecast Hz':>12} {'sending s':>10} {'within 3 sigma':>15} {'n':>4}")
    for k in range(args.flights):
        print(f"flying {k + 1}/{args.flights} ...", file=sys.stderr)
        m = measure(fly("faults", duration=args.duration, seed=k, log=lambda *_: None))
        rows.append(m)

        def f(x, fmt):
            return "n/a" if x is None else fmt.format(x)

        print(f"{k + 1:>6} {f(m['first_ms'], '{:.0f}'):>18} {f(m['rate_hz'], '{:.1f}'):>12} "
              f"{f(m['sending_s'], '{:.2f}'):>10} {f(m['within_3sigma'], '{:.0%}'):>15} {m['forecasts']:>4}")
    ok = [r for r in rows if r["first_ms"] is not None]
    if ok:
        med = {k: float(np.median([r[k] for r in ok])) for k in ("first_ms", "rate_hz", "sending_s", "within_3sigma")}
        print(f"{'median':>6} {med['first_ms']:>18.0f} {med['rate_hz']:>12.1f} {med['sending_s']:>10.2f} "
              f"{med['within_3sigma']:>15.0%}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Benchmark of the Monte Carlo study: time per cell, filter steps per second, scaling.

    python tools/bench_montecarlo.py                     # the 13 paper cells (EKF + TIE-EKF), then 50/200/800 iterations
    python tools/bench_montecarlo.py --filters schmidt   # the same for the consider filter alone
    python tools/bench_montecarlo.py --quick             # 10 s trajectories instead of the scenarios' 60 s
    python tools/bench_montecarlo.py --propagation --iterations 30   # the propagation study's cells (Schmidt)

A filter step is one predict + one update of one filter of one iteration (every filter run
counts). Cells run in this process, one after the other; ``tagnav montecarlo --paper`` runs
them on ``--workers`` processes, so its wall time is about this table's total divided by the
workers (printed as the estimate for 2 workers; the paper's target is 120 s for EKF + TIE).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gcs.study import montecarlo as mc  # noqa: E402


def _run(spec):
    t0 = time.perf_counter()
    res = mc.run_cell(spec)
    return time.perf_counter() - t0, res["filter_steps"]


def _propagation(a) -> int:
    # --quick: 10 s trajectories; else each scenario's own duration (CellSpec's default)
    short: dict[str, Any] = {"duration": 10.0} if a.quick else {}
    print(f"propagation study, filter {a.propagation_filter}, {a.iterations} iterations per cell")
    print(f"{'cell':<18} {'steps':>6} {'time (s)':>9} {'s per run':>10} {'k filter-steps/s':>17}")
    total = 0.0
    for e in mc.EXPERIMENTS:
        spec = mc.CellSpec(e, "all-high", a.iterations, 7, **short, filters=(a.propagation_filter,),
                           propagation=("twist", "twist-bias", "imu"))
        dt, steps = _run(spec)
        total += dt
        print(f"{spec.key:<18} {steps // (len(spec.runs) * a.iterations):>6} {dt:9.2f} {dt / len(spec.runs):10.2f} "
              f"{steps / dt / 1e3:17.1f}", flush=True)
    print(f"4 levels x 3 experiments on 2 workers: about {4 * total / 2:.0f} s")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="10 s trajectories")
    p.add_argument("--skip-cells", action="store_true", help="only the scaling table")
    p.add_argument("--scaling", default="50,200,800", help="iteration counts of the scaling table")
    p.add_argument("--filters", default="ekf,tie", help="filters per cell (default the paper's pair ekf,tie)")
    p.add_argument("--propagation", action="store_true",
                   help="time the propagation study instead: one all-high cell per experiment, the five runs "
                        "(twist, twist-bias on both inputs, imu) of the filter --propagation-filter")
    p.add_argument("--propagation-filter", default="schmidt", help="filter of the propagation study")
    p.add_argument("--iterations", type=int, default=30, help="iterations per cell of --propagation")
    a = p.parse_args(argv)
    if a.propagation:
        return _propagation(a)
    duration = 10.0 if a.quick else None
    short: dict[str, Any] = {"duration": duration} if duration is not None else {}
    filters = tuple(x.strip() for x in a.filters.split(",") if x.strip())
    nf = len(filters)
    print(f"filters: {', '.join(filters)}")
    total_t = total_s = 0.0
    if not a.skip_cells:
        print(f"{'cell':<18} {'N':>4} {'steps':>6} {'time (s)':>9} {'k filter-steps/s':>17}")
        for spec in mc.paper_cells(duration=duration, filters=filters):
            dt, steps = _run(spec)
            total_t += dt
            total_s += steps
            print(f"{spec.key:<18} {spec.iterations:>4} {steps // (nf * spec.iterations):>6} {dt:9.2f} "
                  f"{steps / dt / 1e3:17.1f}", flush=True)
        print(f"{'total':<18} {'':>4} {'':>6} {total_t:9.2f} {total_s / total_t / 1e3:17.1f}")
        print(f"--paper on 2 workers: about {total_t / 2:.0f} s (total / 2, cells balanced biggest first)\n")
    print(f"{'SLS/all-high N':<18} {'time (s)':>9} {'s per 100 it':>13} {'k filter-steps/s':>17}")
    for n in (int(x) for x in a.scaling.split(",")):
        dt, steps = _run(mc.CellSpec("SLS", "all-high", n, 7, **short, filters=filters))
        print(f"{n:<18} {dt:9.2f} {100 * dt / n:13.2f} {steps / dt / 1e3:17.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The paper's Monte Carlo study (sections 6-7): TIE-EKF vs EKF (and, beyond the paper, the
consider / Schmidt TIE filter) on common random numbers.

``tagnav montecarlo --experiment SLS --scenario all-high --iterations 200 --seed 7 --out DIR``
runs one cell; ``tagnav montecarlo --paper --out DIR`` runs every experiment x scenario of
the paper plus the extreme case (12 x 200 + 400 iterations). Each cell runs all its
iterations as one batch through :class:`estimator.filter.TagEKF` (the filter the service runs),
once per filter of ``--filters`` (default ``ekf,tie,schmidt``): ``mode="ekf"`` (Sigma_tau = 0),
``mode="tie"`` (Sigma_tau = the scenario's true installation covariance) and ``mode="schmidt"``
(the same map as the TIE-EKF and, where the scenario has a camera-mount error, that error as a
consider state: :func:`mount_covariance`; docs/schmidt.md), all from the same initial state and on the
same twist inputs and corner measurements. The filter list is not part of the random stream:
``--filters ekf,tie`` gives the same EKF and TIE-EKF numbers as the default.

Per iteration: the tags' true poses are sampled once from eq. [16]; the vehicle flies the
scenario's trajectory (``link.fakevehicle.scenario``); the filters get noisy body twists
(motion model eqs. [8]-[9]) and noisy ideal-pixel corners of the visible tags (eqs. [10]-[12a]).

Outputs in DIR: ``results.json`` (schema in docs/design/results.md), ``results.csv`` (one row per
cell x iteration x filter), ``series.npz`` (per-step averages for the figures) and the
figures of :mod:`gcs.study.figures`. The same seed gives the same numbers, whatever the number
of worker processes: every cell draws from its own stream, keyed by (seed, experiment, scenario).

The propagation study (``--propagation twist,twist-bias,imu``, docs/results.md;
:func:`run_propagation_cell`) runs one filter with each model of ``FilterConfig.propagation`` on
the same truth, the twist models on the paper's twist and on a GPS-denied autopilot's (its INS
fed by the simulated IMU and the estimates: :mod:`estimator.imusim`), the "imu" model on that
IMU; it writes ``results.json`` (schema ``tagnav-montecarlo-propagation/1``), ``results.csv``,
``series.npz`` and its own figures.
"""
from __future__ import annotations

import csv
import json
import os
import sys
import time
from pathlib import Path


from gcs.study.mc_cell import (CHUNK, DEFAULT_FILTERS, DIVERGENCE_M, EXPERIMENTS, FILTER_LABELS, FILTERS, PAPER_LEVELS,
                               SCHEMA, SCHEMA_PROPAGATION, TWIST_INPUTS, CellSpec, _load, _position, _TruthCorners,
                               cell_record, draw_mounts, improvement_pct, mount_covariance, paper_cells, run_filter_cell,
                               summarize, sweep_cells)
from gcs.study.mc_propagation import (_Autopilot, autopilot_ins, print_propagation_table, propagation_markdown,
                                      propagation_record, run_propagation_cell, write_propagation_outputs,
                                      write_series_and_figures)

__all__ = [  # the study's command, and the cell and propagation parts re-exported
    "CHUNK", "DEFAULT_FILTERS", "DIVERGENCE_M", "EXPERIMENTS", "FILTER_LABELS", "FILTERS", "PAPER_LEVELS", "SCHEMA",
    "SCHEMA_PROPAGATION", "TWIST_INPUTS", "CellSpec", "Progress", "_Autopilot", "_TruthCorners", "_position",
    "autopilot_ins", "cell_record", "configure", "draw_mounts", "improvement_pct", "markdown_table",
    "mount_covariance", "paper_cells", "print_propagation_table", "print_table", "propagation_markdown",
    "propagation_record", "run", "run_cell", "run_cells", "run_propagation_cell", "summarize", "sweep_cells",
    "write_outputs", "write_propagation_outputs",
]

# =========================================================================== running
def run_cell(spec: CellSpec, progress=None) -> dict:
    """Run one cell, of the filter study or (``spec.propagation``) of the propagation study;
    returns per-iteration metrics and per-step series (see docs/design/results.md).

    ``progress(n_steps)`` is called as filter steps complete (for the progress bar).
    """
    if spec.propagation:
        return run_propagation_cell(spec, progress)
    return run_filter_cell(spec, progress)


class Progress:
    """A plain stderr progress bar (filter steps done / total, rate, ETA)."""

    def __init__(self, total: int, enabled: bool = True, stream=sys.stderr):
        self.total, self.done, self.enabled, self.stream = max(int(total), 1), 0, enabled, stream
        self.t0 = time.perf_counter()
        self._last = -1.0

    def __call__(self, n: int) -> None:
        self.done += int(n)
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self._last < 0.5 and self.done < self.total:
            return
        self._last = now
        frac = min(self.done / self.total, 1.0)
        el = now - self.t0
        rate = self.done / el if el > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        bar = "#" * int(30 * frac)
        self.stream.write(f"\rmontecarlo [{bar:<30}] {100 * frac:5.1f}%  {rate / 1e3:7.1f} k filter-steps/s  "
                          f"elapsed {el:5.0f} s  eta {eta:5.0f} s")
        if self.done >= self.total:
            self.stream.write("\n")
        self.stream.flush()


_QUEUE = None


def _init_worker(q):
    global _QUEUE
    _QUEUE = q


def _worker(spec: CellSpec) -> dict:
    return run_cell(spec, progress=(lambda n: _QUEUE.put(n)) if _QUEUE is not None else None)


def _cell_work(spec: CellSpec) -> int:
    sc = _load(spec)
    duration = sc.duration if spec.duration is None else spec.duration
    return int(round(duration * sc.rate_hz)) * spec.iterations * (len(spec.runs) if spec.propagation
                                                                  else len(spec.filters))


def run_cells(cells: list[CellSpec], workers: int = 1, show_progress: bool = True) -> list[dict]:
    """Run cells (in parallel processes when ``workers`` > 1); results in the order of ``cells``."""
    for c in cells:
        _load(c)                       # fail fast on a bad experiment / scenario name
    prog = Progress(sum(_cell_work(c) for c in cells), enabled=show_progress)
    if workers <= 1 or len(cells) == 1:
        return [run_cell(c, progress=prog) for c in cells]
    import multiprocessing as mp
    import queue as _q
    from concurrent.futures import ProcessPoolExecutor, wait, FIRST_COMPLETED

    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    q = ctx.Queue()
    order = sorted(range(len(cells)), key=lambda i: -_cell_work(cells[i]))   # biggest first balances the load
    results: dict[int, dict] = {}
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker, initargs=(q,)) as ex:
        futs = {ex.submit(_worker, cells[i]): i for i in order}
        pending = set(futs)
        while pending:
            done, pending = wait(pending, timeout=0.3, return_when=FIRST_COMPLETED)
            while True:
                try:
                    prog(q.get_nowait())
                except _q.Empty:
                    break
            for fu in done:
                results[futs[fu]] = fu.result()
    return [results[i] for i in range(len(cells))]


def write_outputs(results: list[dict], out: Path, command: str, seed: int, figures: bool = True) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    doc = {"schema": SCHEMA, "command": command, "seed": seed, "divergence_threshold_m": DIVERGENCE_M,
           "rmse": "3D position RMSE over the steps k = 1..K (after the first update), metres",
           "nees": "6-dof pose NEES e^T P^-1 e, e = log(T_true T_est^-1) (vehicle-frame left error), "
                   "averaged over the steps k = 1..K",
           "improvement_pct": "100 (EKF - TIE) / EKF",
           "improvement_schmidt_pct": "100 (TIE - Schmidt) / TIE",
           "cells": [cell_record(r) for r in results]}
    (out / "results.json").write_text(json.dumps(doc, indent=1, allow_nan=False))
    with open(out / "results.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["experiment", "scenario", "tag", "iteration", "filter", "rmse_m", "diverged", "nees"])
        for r in results:
            for m, d in r["per_iteration"].items():
                for n in range(r["iterations"]):
                    w.writerow([r["experiment"], r["scenario"], r["spec"]["tag"], n, m, f"{d['rmse'][n]:.6g}",
                                int(d["diverged"][n]), f"{d['nees'][n]:.6g}"])
    return write_series_and_figures(out, results, doc, figures, "make_figures")


def print_table(doc: dict, stream=sys.stdout) -> None:
    """Console table: med/max/IQR RMSE (m) per filter, improvements, divergences."""
    filters = [m for m in FILTERS if any(m in c["summary"] for c in doc["cells"])]
    head = f"{'cell':<34} {'N':>4}"
    for m in filters:
        head += f"  {FILTER_LABELS[m] + ' med/max/IQR (m)':>24}"
    head += f"  {'TIE/EKF %':>9}  {'Sch/TIE %':>9}  {'diverged':>10}\n"
    stream.write(head)
    for c in doc["cells"]:
        row = f"{c['key']:<34} {c['iterations']:>4}"
        for m in filters:
            e = c["summary"].get(m)
            row += (f"  {e['median']:7.3f} {e['max']:7.3f} {e['iqr']:7.3f} " if e else f"  {'-':>24}")
        i, j = c.get("improvement_pct"), c.get("improvement_schmidt_pct")
        row += f"  {i['median'] if i else float('nan'):9.1f}  {j['median'] if j else float('nan'):9.1f}"
        row += "  " + "/".join(str(c["summary"][m]["diverged"]) for m in filters if m in c["summary"]) + "\n"
        stream.write(row)


# =========================================================================== CLI
def configure(parser) -> None:
    parser.add_argument("--paper", action="store_true",
                        help="every experiment x scenario of the paper plus the extreme case (12 x 200 + 400 iterations)")
    parser.add_argument("--experiment", default="SLS", help="SLS, 3DC, SLL (comma-separated), 'all', or a scenario file")
    parser.add_argument("--scenario", default="all-high",
                        help="installation-error level(s): single-low, single-high, all-low, all-high, extreme "
                             "(comma-separated) or 'all' (the paper's four)")
    parser.add_argument("--iterations", type=int, default=200, help="Monte Carlo iterations per cell")
    parser.add_argument("--extreme-iterations", type=int, default=400, help="iterations of the extreme case (--paper)")
    parser.add_argument("--seed", type=int, default=7, help="random seed (same seed, same numbers)")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--duration", type=float, default=None, help="override the trajectories' duration (s)")
    parser.add_argument("--gating", action="store_true", help="enable the filters' chi-square gate (off in the paper)")
    parser.add_argument("--sigma-px-assumed", type=float, default=None,
                        help="pixel noise the filters assume (default: the true 1 px)")
    parser.add_argument("--sweep", action="store_true",
                        help="beyond the paper: also run single-low and all-high with filters assuming sigma_px = 1, 3, 8")
    parser.add_argument("--pnp", action="store_true", help="beyond the paper: also run the per-frame PnP baseline")
    parser.add_argument("--filters", default=None,
                        help="filters to run, comma-separated out of ekf, tie, schmidt, augmented, or 'all' "
                             "(default ekf,tie,schmidt; 'ekf,tie' is the paper's pair; with --propagation one "
                             "filter, default tie)")
    parser.add_argument("--propagation", default=None,
                        help="the propagation study: models out of twist, twist-bias, imu (comma-separated, or "
                             "'all') on the same truth, the twist models on each --twist-input (docs/results.md)")
    parser.add_argument("--twist-input", default=",".join(TWIST_INPUTS),
                        help="with --propagation: what the twist models are fed, ideal (truth + white noise, the "
                             "paper's) and/or gps-denied (the velocity of an INS fed the estimates; default both)")
    parser.add_argument("--imu-rate", type=float, default=200.0, help="with --propagation: simulated IMU rate (Hz)")
    parser.add_argument("--imu-bias-scale", type=float, default=0.25,
                        help="with --propagation: IMU turn-on biases as a multiple of the datasheet tolerances "
                             "(0.5 deg/s, 20 mg; default 0.25 as the fake vehicle's, 1 is the raw sensor)")
    parser.add_argument("--no-mount-consider", action="store_true",
                        help="Schmidt filter without the camera-mount consider state (by default it gets "
                             "Sigma_mount = diag(mount_error^2) where the scenario has a mount error)")
    parser.add_argument("--mount-draws", action="store_true",
                        help="truth: a camera-mount error per iteration from N(0, diag(mount_error^2)) (the "
                             "Schmidt filter's Sigma_mount unless --no-mount-consider) instead of the scenario's "
                             "one fixed error (docs/design/results.md)")
    parser.add_argument("--schmidt-consider", choices=("corners", "pose"), default="corners",
                        help="Schmidt filter's tag consider states: the corners' displacements with the moments "
                             "of the exact map (default) or eps_tau to first order (docs/schmidt.md)")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="worker processes")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _split(s: str, all_values) -> list[str]:
    items = [x.strip() for x in s.split(",") if x.strip()]
    return list(all_values) if items == ["all"] else items


def run(args) -> int:
    from estimator.filter import PROPAGATIONS

    propagation = tuple(_split(args.propagation, PROPAGATIONS)) if args.propagation is not None else ()
    default_filters = ("tie",) if propagation else DEFAULT_FILTERS
    try:
        filters = tuple(_split(args.filters, FILTERS)) if args.filters is not None else default_filters
        kw = dict(duration=args.duration, gating=args.gating, sigma_px_assumed=args.sigma_px_assumed, pnp=args.pnp,
                  filters=filters, mount_consider=not args.no_mount_consider,
                  schmidt_consider=args.schmidt_consider, mount_draws=args.mount_draws)
        CellSpec("SLS", "all-high", filters=filters)          # validates the filter names
    except ValueError as exc:
        print(f"tagnav: error: --filters: {exc}", file=sys.stderr)
        return 2
    if args.propagation is not None:
        return _run_propagation(args, propagation, kw)
    if args.paper:
        cells = paper_cells(args.seed, args.iterations, args.extreme_iterations, **kw)
    else:
        cells = [CellSpec(e, lv, args.iterations, args.seed, **kw)
                 for e in _split(args.experiment, EXPERIMENTS) for lv in _split(args.scenario, PAPER_LEVELS)]
    if args.sweep:
        skw = dict(kw, sigma_px_assumed=None)
        cells += sweep_cells(args.seed, args.iterations, **{k: v for k, v in skw.items() if k != "sigma_px_assumed"})
    try:
        t0 = time.perf_counter()
        results = run_cells(cells, workers=args.workers, show_progress=not args.quiet)
        elapsed = time.perf_counter() - t0
    except (ValueError, KeyError) as exc:
        print(f"tagnav: error: {exc}", file=sys.stderr)
        return 2
    command = "tagnav montecarlo " + " ".join(sys.argv[2:] if len(sys.argv) > 2 and sys.argv[1] == "montecarlo"
                                              else sys.argv[1:])
    doc = write_outputs(results, Path(args.out), command, args.seed, figures=not args.no_figures)
    print_table(doc)
    steps = sum(r["filter_steps"] for r in results)
    print(f"{len(cells)} cells, {steps} filter steps in {elapsed:.1f} s ({steps / elapsed / 1e3:.0f} k steps/s); "
          f"results in {args.out}")
    return 0


def _command() -> str:
    return "tagnav montecarlo " + " ".join(sys.argv[2:] if len(sys.argv) > 2 and sys.argv[1] == "montecarlo"
                                           else sys.argv[1:])


def _run_propagation(args, propagation: tuple, kw: dict) -> int:
    if args.paper or args.sweep or args.pnp:
        print("tagnav: error: --propagation: not with --paper, --sweep or --pnp", file=sys.stderr)
        return 2
    if not propagation:
        print("tagnav: error: --propagation: expected models out of twist, twist-bias, imu", file=sys.stderr)
        return 2
    kw = dict(kw, pnp=False, propagation=propagation, twist_inputs=tuple(_split(args.twist_input, TWIST_INPUTS)),
              imu_rate_hz=float(args.imu_rate), imu_bias_scale=float(args.imu_bias_scale))
    try:
        cells = [CellSpec(e, lv, args.iterations, args.seed, **kw)
                 for e in _split(args.experiment, EXPERIMENTS) for lv in _split(args.scenario, PAPER_LEVELS)]
        t0 = time.perf_counter()
        results = run_cells(cells, workers=args.workers, show_progress=not args.quiet)
        elapsed = time.perf_counter() - t0
    except (ValueError, KeyError) as exc:
        print(f"tagnav: error: --propagation: {exc}", file=sys.stderr)
        return 2
    doc = write_propagation_outputs(results, Path(args.out), _command(), args.seed, figures=not args.no_figures)
    print_propagation_table(doc)
    steps = sum(r["filter_steps"] for r in results)
    print(f"{len(cells)} cells, {steps} filter steps in {elapsed:.1f} s ({steps / elapsed / 1e3:.0f} k steps/s); "
          f"results in {args.out}")
    return 0


def markdown_table(doc: dict) -> str:
    """The results table of docs/design/results.md: RMSE in metres per filter, improvement of TIE-EKF
    over EKF and of Schmidt over TIE-EKF in %, divergences and average NEES."""
    filters = [m for m in FILTERS if any(m in c["summary"] for c in doc["cells"])]
    has_pnp = any("pnp" in c["summary"] for c in doc["cells"])
    L = FILTER_LABELS
    names = " / ".join(L[m] for m in filters)
    head = "| experiment | scenario | N |"
    for m in filters:
        head += f" {L[m]} median | {L[m]} max | {L[m]} IQR |"
    head += f" min {names} |"
    if "ekf" in filters and "tie" in filters:
        head += " TIE/EKF impr. median % | max % | IQR % |"
    if "tie" in filters and "schmidt" in filters:
        head += " Schmidt/TIE impr. median % | max % | IQR % |"
    head += f" diverged {names} | NEES {names} |" + (" PnP median |" if has_pnp else "")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]

    def pct(i):
        return f" {i['median']:.1f} | {i['max']:.1f} | {i['iqr']:.1f} |" if i else " | | |"

    for c in doc["cells"]:
        sm = c["summary"]
        name = c["scenario"] + (f" ({c['tag']})" if c["tag"] else "")
        row = f"| {c['experiment']} | {name} | {c['iterations']} |"
        for m in filters:
            row += f" {sm[m]['median']:.3f} | {sm[m]['max']:.3f} | {sm[m]['iqr']:.3f} |"
        row += " " + " / ".join(f"{sm[m]['min']:.3f}" for m in filters) + " |"
        if "ekf" in filters and "tie" in filters:
            row += pct(c.get("improvement_pct"))
        if "tie" in filters and "schmidt" in filters:
            row += pct(c.get("improvement_schmidt_pct"))
        row += " " + " / ".join(str(sm[m]["diverged"]) for m in filters) + " |"
        row += " " + " / ".join(f"{sm[m]['nees_mean']:.3g}" for m in filters) + " |"
        if has_pnp:
            row += f" {sm['pnp']['median']:.3f} |" if "pnp" in sm else " |"
        lines.append(row)
    return "\n".join(lines) + "\n"

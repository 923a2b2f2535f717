"""Benchmark the whole service against the fake vehicle on loopback.

    python tools/bench_service.py [--duration 30] [--resolutions 856x480,1280x720]

Per resolution, one SLS flight at 30 fps: per-frame processing time in the service
(frame taken -> estimate sent: detect, predict, update, send; and decoded frame available
-> sent), end-to-end latency (capture at the fake vehicle -> estimate received by its
autopilot side, on the vehicle clock), the estimate rate, and the service process's memory
(RSS) at the start and end of the steady part of the flight, and the service's CPU (its
process's CPU time / wall time; the fake vehicle runs in a process of its own). Use ``--duration 600`` for
the 10-minute soak. Targets on a 2-core machine: processing <= 8 ms median, end to end
<= 50 ms median, sustained 30 fps, no memory growth. ``--trace-memory`` also traces Python's
own allocations (tracemalloc, which slows the service down: timings are then not
representative) and prints the traced heap at 25 % and 95 % of the flight and where it grew,
to tell growth of Python objects from growth in native libraries.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _rss_mb() -> float:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def thread_cpu() -> dict:
    """CPU seconds (user + system) of this process's threads so far, by thread name: Python's
    names where Python started the thread, the kernel's (``comm``) for the others (OpenCV's
    pool, Zenoh's runtime, FFmpeg)."""
    import os
    import threading

    tick = os.sysconf("SC_CLK_TCK")
    names = {t.native_id: t.name for t in threading.enumerate()}
    out: dict[str, float] = {}
    for task in Path("/proc/self/task").iterdir():
        try:
            stat = (task / "stat").read_text()
            comm = (task / "comm").read_text().strip()
        except OSError:
            continue  # the thread ended
        f = stat[stat.rfind(")") + 2:].split()
        name = names.get(int(task.name), comm)
        name = "video" if name.startswith("video:") else name
        out[name] = out.get(name, 0.0) + (int(f[11]) + int(f[12])) / tick
    return out


def scenario_at(width: int, height: int, work: Path) -> str:
    """SLS with the Bebop 2 camera scaled to width x height (same field of view)."""
    from estimator.camera import load_camera

    sls = (ROOT / "configs" / "scenarios" / "sls.toml").read_text()
    if (width, height) == (856, 480):
        return str(ROOT / "configs" / "scenarios" / "sls.toml")
    cam = load_camera(ROOT / "configs" / "cameras" / "bebop2.yaml")
    if cam.width is None:
        raise ValueError("configs/cameras/bebop2.yaml: expected the image size")
    K = cam.K.copy()
    K[:2] *= width / cam.width
    dist = cam.dist.tolist()
    cam_file = work / f"cam{width}x{height}.yaml"
    cam_file.write_text(
        "%YAML:1.0\n---\n"
        f"image_width: {width}\nimage_height: {height}\n"
        f"camera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: {K.ravel().tolist()}\n"
        f"distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: {len(dist)}\n   dt: d\n   data: {list(dist)}\n")
    sc = sls.replace('map = "../maps/lab3.toml"', f'map = "{ROOT / "configs" / "maps" / "lab3.toml"}"')
    sc = sc.replace('camera = "../cameras/bebop2.yaml"', f'camera = "{cam_file}"')
    path = work / f"sls{width}x{height}.toml"
    path.write_text(sc)
    return str(path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--resolutions", default="856x480,1280x720")
    ap.add_argument("--mode", default="tie")
    ap.add_argument("--trace-memory", action="store_true", help="trace Python allocations (tracemalloc)")
    args = ap.parse_args(argv)
    if args.trace_memory:
        import tracemalloc

        tracemalloc.start()
    from gcs.demo import fly

    rows = []
    work = Path(tempfile.mkdtemp(prefix="tagnav-bench-"))
    for res_s in args.resolutions.split(","):
        w, h = (int(x) for x in res_s.lower().split("x"))
        mem: list[tuple[float, float]] = []
        cpu: list[tuple[float, float, float]] = []
        elapsed = [0.0]
        snaps: dict[float, Any] = {}

        threads: dict[str, tuple[float, dict]] = {}

        def monitor(_svc, elapsed=elapsed, mem=mem, cpu=cpu, threads=threads, snaps=snaps):
            elapsed[0] += 0.5
            mem.append((elapsed[0], _rss_mb()))
            cpu.append((elapsed[0], time.monotonic(), time.process_time()))
            if min(5.0, args.duration / 4) <= elapsed[0] <= args.duration - 0.5:
                threads.setdefault("first", (time.monotonic(), thread_cpu()))
                threads["last"] = (time.monotonic(), thread_cpu())
            if args.trace_memory:
                for mark in (0.25 * args.duration, 0.95 * args.duration):
                    if mark not in snaps and elapsed[0] >= mark:
                        snaps[mark] = tracemalloc.take_snapshot()

        print(f"flying {args.duration:.0f} s at {w}x{h} ...", file=sys.stderr)
        r = fly(scenario_at(w, h, work), duration=args.duration, mode=args.mode, log=lambda *_: None, monitor=monitor)
        t = r["timing"]
        v = r["vehicle"]
        if len(snaps) == 2:
            (t0, a), (t1, b) = sorted(snaps.items())
            traced = [sum(st.size for st in x.statistics("filename")) / 1e6 for x in (a, b)]
            print(f"\n{w}x{h}: Python heap (tracemalloc) {traced[0]:.1f} MB at {t0:.0f} s, {traced[1]:.1f} MB at "
                  f"{t1:.0f} s; largest changes:")
            own = [tracemalloc.Filter(False, tracemalloc.__file__)]        # not tracemalloc's own records
            for st in b.filter_traces(own).compare_to(a.filter_traces(own), "lineno")[:5]:
                print(f"  {st.size_diff / 1e3:+8.0f} kB  {st.traceback[0]}")
        steady = [m for (tt, m) in mem if tt >= min(10.0, args.duration / 3)]
        # the service's CPU (this process: the fake vehicle is another) over the flight after 5 s
        busy = [(w, c) for (tt, w, c) in cpu if min(5.0, args.duration / 4) <= tt <= args.duration - 0.5]
        cpu_pct = 100 * (busy[-1][1] - busy[0][1]) / (busy[-1][0] - busy[0][0]) if len(busy) > 1 else float("nan")
        rows.append(dict(
            res=f"{w}x{h}", frames=v["frames_sent"], est=v.get("estimates", 0), rate=v.get("rate_hz", 0.0),
            proc50=np.median(t["proc_ms"]), proc95=np.percentile(t["proc_ms"], 95),
            pipe50=np.median(t["pipeline_ms"]), det50=np.median(t["detect_ms"]),
            e2e50=v.get("latency_ms_p50"), e2e95=v.get("latency_ms_p95"),
            mem0=steady[0] if steady else float("nan"), mem1=steady[-1] if steady else float("nan"),
            mem_half=steady[len(steady) // 2] if steady else float("nan"),
            slope=(steady[-1] - steady[len(steady) // 2]) / max(1e-9, (len(steady) - 1 - len(steady) // 2) * 0.5 / 60)
            if len(steady) > 4 else float("nan"),
            rmse=v.get("position_rmse_m"), cpu=cpu_pct, threads=threads))
    print(f"\nservice benchmark, SLS, {args.duration:.0f} s per resolution, filter {args.mode}\n")
    hdr = (f"{'resolution':>10} {'frames':>6} {'estim.':>6} {'rate Hz':>7} {'detect ms':>9} {'proc ms p50/p95':>15} "
           f"{'decoded->sent':>13} {'e2e ms p50/p95':>14} {'RSS MB start/mid/end':>20} {'MB/min 2nd half':>15} {'RMSE m':>7} "
           f"{'CPU %':>6}")
    print(hdr)
    for r in rows:
        print(f"{r['res']:>10} {r['frames']:6d} {r['est']:6d} {r['rate']:7.1f} {r['det50']:9.2f} "
              f"{r['proc50']:7.2f}/{r['proc95']:<7.2f} {r['pipe50']:13.2f} {r['e2e50']:6.1f}/{r['e2e95']:<7.1f} "
              f"{r['mem0']:7.0f}/{r['mem_half']:.0f}/{r['mem1']:<7.0f} {r['slope']:15.2f} {r['rmse']:7.4f} {r['cpu']:6.1f}")
    for r in rows:
        th = r["threads"]
        if "first" in th and th["last"][0] > th["first"][0]:
            (w0, a), (w1, b) = th["first"], th["last"]
            per = sorted(((100 * (b[k] - a.get(k, 0.0)) / (w1 - w0), k) for k in b), reverse=True)
            print(f"{r['res']} CPU by thread: " + ", ".join(f"{k} {p:.1f} %" for p, k in per if p >= 0.05))
    print(f"\nCPU: the service's process CPU time / wall time after the first 5 s (100 % = one core); "
          f"load average {' '.join(Path('/proc/loadavg').read_text().split()[:3])}")
    print("targets: proc <= 8 ms median, e2e <= 50 ms median, 30 fps sustained, RSS flat")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Run the suite's timed tests at the ends of machine speed and print which hold where.

    python tools/speed_ends.py [--marker flight] [--ends fast,slow] [-k EXPR] [--output DIR] [-- PYTEST ARGS]

Each end runs ``pytest -m MARKER`` once (``tests/conftest.py`` has the options):

- ``fast``: the pipeline of a much faster machine. ``--video-cache``: every fake vehicle
  pre-encodes its flight's video (into pytest's cache, kept between runs) and only sends it
  during the flight, so the service has the CPU the vehicle's renderer and encoder took;
  ``--camera-scale 0.5``: the flights' camera at a quarter of the pixels, so the decoder and
  the detector do about a quarter of the work. On this 2-core machine that is several times
  the CPU a flight's service has in the plain suite: what a machine 3x faster gives it. The
  flights whose checks are set by the shipped camera's resolution (the e2e perfect-map and
  all-high flights, the survey demo on the SLS wall) fly the shipped camera
  (``tests.helpers.shipped_scenario``).
- ``slow``: ``--busy-loops 2``: two processes spin beside the tests for the whole session;
  on two cores the service, the fake vehicle and the test share what they leave (a machine
  about half as fast).
- a number N: ``--busy-loops N``.

A test that passes at one end and fails at the other asserts something the CPU decides (a
rate, a latency, a count of frames, a flight's RMSE), not what the code does; the table names
them. Its bounds belong in the model that produces the number, or in a benchmark. The load
average before and after each run is printed with it: every number of a run is that load's.
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from xml.etree import ElementTree

ROOT = Path(__file__).resolve().parents[1]

#: pytest's options for each named end (see the module docstring)
ENDS = {"fast": ["--video-cache", "--camera-scale", "0.5"], "slow": ["--busy-loops", "2"]}


def end_args(end: str) -> list[str]:
    if end in ENDS:
        return list(ENDS[end])
    if end.isdigit():
        return ["--busy-loops", end]
    raise SystemExit(f"speed_ends: --ends: expected fast, slow or a number of busy loops, got {end!r}")


def run(marker: str, end: str, k: str | None, extra: list[str], output: Path | None = None) -> tuple[dict, float, str]:
    with tempfile.TemporaryDirectory() as tmp:
        xml = Path(tmp) / "junit.xml"
        cmd = [sys.executable, "-m", "pytest", "-q", "-m", marker, *end_args(end), f"--junitxml={xml}", *extra]
        if end != "fast":     # the fast end keeps pytest's cache: its pre-encoded videos live there
            cmd[3:3] = ["-p", "no:cacheprovider"]
        if k:
            cmd += ["-k", k]
        load0 = os.getloadavg()[0]
        t0 = time.monotonic()
        print(f"[{end}] {' '.join(cmd[1:])}", flush=True)
        if output is None:
            subprocess.run(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        else:
            output.mkdir(parents=True, exist_ok=True)
            with open(output / f"{end}.txt", "w") as f:
                subprocess.run(cmd + ["-rfE"], cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)
        wall = time.monotonic() - t0
        load = f"load {load0:.1f} -> {os.getloadavg()[0]:.1f}"
        out: dict[str, tuple[str, float]] = {}
        if xml.exists():
            for case in ElementTree.parse(xml).getroot().iter("testcase"):
                name = f"{case.get('classname', '').split('.')[-1]}::{case.get('name')}"
                state = "pass"
                for child in case:
                    if child.tag in ("failure", "error"):
                        state = "FAIL"
                    elif child.tag == "skipped":
                        state = "skip"
                out[name] = (state, float(case.get("time") or 0.0))
        print(f"[{end}] {sum(s == 'pass' for s, _ in out.values())} passed, "
              f"{sum(s == 'FAIL' for s, _ in out.values())} failed in {wall:.0f} s, {load}", flush=True)
        return out, wall, load


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--marker", default="flight", help="pytest marker expression (default: flight)")
    ap.add_argument("--ends", default="fast,slow",
                    help="the runs, comma-separated: fast, slow or a number of busy loops (default: fast,slow)")
    ap.add_argument("--loads", default=None, help="busy loops per run, comma-separated (as --ends with numbers)")
    ap.add_argument("-k", default=None, help="pytest -k expression")
    ap.add_argument("--output", default=None, metavar="DIR", help="keep each run's pytest output as DIR/END.txt")
    args = ap.parse_args(argv)
    ends = [x for x in re.split(r"[,\s]+", (args.loads or args.ends).strip()) if x]
    for end in ends:
        end_args(end)
    runs = {n: run(args.marker, n, args.k, extra, Path(args.output) if args.output else None) for n in ends}
    names = sorted(set().union(*(r[0].keys() for r in runs.values())))
    width = max([len(n) for n in names] + [10])
    print("\n" + f"{'test':<{width}} " + " ".join(f"{n:>14}" for n in ends))
    differ = 0
    for name in names:
        cells = [runs[n][0].get(name, ("-", 0.0)) for n in ends]
        if len({s for s, _ in cells}) > 1:
            differ += 1
        print(f"{name:<{width}} " + " ".join(f"{s:>5} {t:6.1f} s " for s, t in cells))
    print(f"\n{differ} test(s) whose verdict depends on the end; wall: "
          + ", ".join(f"{n} {runs[n][1]:.0f} s ({runs[n][2]})" for n in ends))
    return 1 if differ or any(s == "FAIL" for r in runs.values() for s, _ in r[0].values()) else 0


if __name__ == "__main__":
    sys.exit(main())

"""Run the suite's timed tests at the ends of machine speed and print which hold where.

    python tools/speed_ends.py [--marker flight] [--loads 0,2] [-k EXPR]

Each load runs ``pytest -m MARKER`` once with that many busy loops beside it for the whole
session (``tests/conftest.py``, ``--busy-loops``): 0 is this machine as it is, 2 on two cores
leaves the service, the fake vehicle and the test about half of what they had. A test that
passes at one end and fails at the other asserts something the CPU decides (a rate, a
latency, a count of frames), not what the code does; the table names them. Its bounds belong
in the model that produces the number, or in a benchmark.
"""
from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from xml.etree import ElementTree

ROOT = Path(__file__).resolve().parents[1]


def run(marker: str, loads: int, k: str | None) -> tuple[dict, float]:
    with tempfile.TemporaryDirectory() as tmp:
        xml = Path(tmp) / "junit.xml"
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", marker,
               f"--busy-loops={loads}", f"--junitxml={xml}"]
        if k:
            cmd += ["-k", k]
        t0 = time.monotonic()
        print(f"[{loads} busy loop(s)] {' '.join(cmd[1:])}", flush=True)
        subprocess.run(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wall = time.monotonic() - t0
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
        print(f"[{loads} busy loop(s)] {sum(s == 'pass' for s, _ in out.values())} passed, "
              f"{sum(s == 'FAIL' for s, _ in out.values())} failed in {wall:.0f} s", flush=True)
        return out, wall


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--marker", default="flight", help="pytest marker expression (default: flight)")
    ap.add_argument("--loads", default="0,2", help="busy loops per run, comma-separated (default: 0,2)")
    ap.add_argument("-k", default=None, help="pytest -k expression")
    args = ap.parse_args(argv)
    loads = [int(x) for x in re.split(r"[,\s]+", args.loads.strip()) if x]
    runs = {n: run(args.marker, n, args.k) for n in loads}
    names = sorted(set().union(*(r[0].keys() for r in runs.values())))
    width = max([len(n) for n in names] + [10])
    print("\n" + f"{'test':<{width}} " + " ".join(f"{f'{n} loops':>14}" for n in loads))
    differ = 0
    for name in names:
        cells = [runs[n][0].get(name, ("-", 0.0)) for n in loads]
        if len({s for s, _ in cells}) > 1:
            differ += 1
        print(f"{name:<{width}} " + " ".join(f"{s:>5} {t:6.1f} s " for s, t in cells))
    print(f"\n{differ} test(s) whose verdict depends on the load; wall: "
          + ", ".join(f"{n} loops {runs[n][1]:.0f} s" for n in loads))
    return 1 if differ or any(s == "FAIL" for r in runs.values() for s, _ in r[0].values()) else 0


if __name__ == "__main__":
    sys.exit(main())

"""Where a start and a stop of ``tagnav run`` go (a service restarted in flight waits on both).

Starts ``python -m gcs.cli run`` N times with no vehicle (free loopback ports, the shipped camera
and map) and reads its log: the interpreter and the imports (``starting: ... X s after the
process started``), the build (``service built in``), the time to ``service started`` from the
spawn, then SIGINT -> ``stopped in`` -> the process gone. ``--tree DIR`` runs another source
tree (PYTHONPATH) in alternation with this one, so that both see the same load.

    python tools/bench_start.py --runs 8
    python tools/bench_start.py --runs 8 --tree /tmp/tagnav-before
"""
from __future__ import annotations

import argparse
import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from gcs.sitl_config import free_port

ROOT = Path(__file__).resolve().parents[1]


def _config(work: Path) -> Path:
    cfg = work / "svc.toml"
    cfg.write_text(f'[mavlink]\nurl = "udpin:127.0.0.1:{free_port()}"\n'
                   f'[video]\nsource = "udp://127.0.0.1:{free_port()}"\n'
                   f'[bus]\nlisten = ["tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"]\n')
    return cfg


def one(tree: Path | None, cfg: Path) -> dict[str, float]:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    if tree is not None:
        env["PYTHONPATH"] = str(tree)
    t0 = time.monotonic()
    p = subprocess.Popen([sys.executable, "-m", "gcs.cli", "run", "--config", str(cfg)], stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True, env=env, cwd=str(cfg.parent))
    out: dict[str, float] = {}
    assert p.stdout is not None
    for line in p.stdout:
        if m := re.search(r"starting: pid \d+, ([\d.]+) s after", line):
            out["imports"] = float(m.group(1))
        if m := re.search(r"service built .* in ([\d.]+) s", line):
            out["built"] = float(m.group(1))
        if "service started" in line:
            out["to_started"] = time.monotonic() - t0
            break
    time.sleep(1.0)
    t1 = time.monotonic()
    p.send_signal(signal.SIGINT)
    for line in p.stdout:
        if "stopped in" in line:
            out["to_stopped"] = time.monotonic() - t1
    p.wait(30)
    out["to_exit"] = time.monotonic() - t1
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--tree", type=Path, default=None, help="another source tree to time in alternation")
    args = ap.parse_args()
    trees: list[Path | None] = [None] + ([args.tree] if args.tree else [])
    res: dict[Path | None, list[dict[str, float]]] = {t: [] for t in trees}
    with tempfile.TemporaryDirectory() as d:
        for _ in range(args.runs):
            for t in trees:
                res[t].append(one(t, _config(Path(d))))
    print(f"tagnav run, no vehicle: median (min-max) of {args.runs} runs, load {os.getloadavg()[0]:.2f}\n")
    cols = [("imports", "interpreter + imports"), ("built", "service built"), ("to_started", "spawn -> started"),
            ("to_stopped", "SIGINT -> stopped"), ("to_exit", "SIGINT -> exit")]
    print(f"| tree | {' | '.join(c[1] for c in cols)} |")
    print("|---" * (len(cols) + 1) + "|")
    for t, rows in res.items():
        cells = []
        for key, _ in cols:
            v = [r[key] for r in rows if key in r]
            cells.append(f"{statistics.median(v):.2f} ({min(v):.2f}-{max(v):.2f}) s" if v else "n/a")
        print(f"| {t or ROOT} | {' | '.join(cells)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

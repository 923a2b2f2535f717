"""Replay a recorded `tagnav sitl` flight through the estimation core with other filter settings,
and score each against the SITL's exact truth (SIM2 of its log).

Fly with a recording, then replay it as often as you like:

    tagnav sitl --speed 2 --pattern-s 40 --param WPNAV_ACCEL=500 --param PSC_JERK_XY=20 \\
        --set service.record=/tmp/pass/pass.mcap --workdir /tmp/pass/work --json /tmp/pass/result.json
    python tools/sitl_replay.py /tmp/pass/pass.mcap --result /tmp/pass/result.json \\
        --variant filter.sigma_w_deg=0.5 --variant filter.sigma_w_deg=3 \\
        --variant "filter.sigma_w_deg=3,filter.rates_delay_ms=0"

A variant is SECTION.KEY=VALUE[,...] over the recorded service config (values as JSON:
numbers, true/false, "strings"), replayed by gcs.replay with those settings; "live" replays it
as recorded. The table gives, for the pattern and for the hold after it, the estimates' mean
error north / east / down and their horizontal and vertical RMSE against SIM2 at their time of
validity.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def overrides_of(variant: str) -> dict:
    """{section: {key: value}} of a variant (empty for "live")."""
    out: dict = {}
    if variant == "live":
        return out
    for part in variant.split(","):
        key, sep, val = part.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot:
            raise SystemExit(f"--variant {variant!r}: {part!r} is not SECTION.KEY=VALUE")
        out.setdefault(section, {})[name] = _value(val.strip())
    return out


def replay_estimates(recording: Path, variant: str) -> np.ndarray:
    """(t_s, n, e, d) of every estimate the core makes from the recording under ``variant``."""
    from gcs.replay import replay

    out: list[tuple] = []

    def keep(res) -> None:
        if res.estimate is not None:
            out.append((res.estimate.time_us * 1e-6, *res.estimate.position_ned))

    replay(recording, on_result=keep, overrides=overrides_of(variant))
    return np.array(out, dtype=float).reshape(-1, 4)


def main(argv=None) -> int:
    from link.sitl_log import read_sim2

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording", type=Path, help="the flight's service.record file")
    ap.add_argument("--result", type=Path, required=True, help="the flight's tagnav sitl --json file")
    ap.add_argument("--log", type=Path, help="the SITL's log (default: the one the result names)")
    ap.add_argument("--variant", action="append", default=None, help="SECTION.KEY=VALUE[,...] or live (repeatable)")
    a = ap.parse_args(argv)
    res = json.loads(a.result.read_text())
    log = a.log or Path((res.get("truth") or {}).get("log") or "")
    if not log.is_file():
        raise SystemExit(f"{a.result}: names no SITL log ({log}); give --log")
    S = read_sim2(log)
    if not len(S):
        raise SystemExit(f"{log}: no SIM2 in this log")
    marks = res["marks"]
    phases = {"pattern": (marks["pattern"] + 2.0, marks["hold"]), "hold": (marks["hold"], marks["land"])}
    print(f"{a.recording}; truth {log} ({len(S)} SIM2)")
    print(f"{'variant':44s} {'phase':8s} {'n':>5s}  {'mean N / E / D (mm)':>24s}  {'h / v RMSE (mm)':>16s}")
    for variant in a.variant or ["live"]:
        est = replay_estimates(a.recording, variant)
        for name, (t0, t1) in phases.items():
            sel = (est[:, 0] > t0) & (est[:, 0] < t1)
            if not sel.any():
                print(f"{variant:44s} {name:8s} {0:5d}")
                continue
            truth = np.stack([np.interp(est[sel, 0], S[:, 0], S[:, 1 + k]) for k in range(3)], axis=1)
            err = 1000 * (est[sel, 1:4] - truth)
            m = err.mean(axis=0)
            h = float(np.sqrt(np.mean(err[:, 0] ** 2 + err[:, 1] ** 2)))
            v = float(np.sqrt(np.mean(err[:, 2] ** 2)))
            print(f"{variant:44s} {name:8s} {int(sel.sum()):5d}  {m[0]:+7.2f} / {m[1]:+6.2f} / {m[2]:+6.2f}  "
                  f"{h:7.2f} / {v:6.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

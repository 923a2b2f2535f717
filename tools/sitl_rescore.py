"""Rescore a `tagnav sitl` flight's series against the SITL's exact truth (SIM2 of its log).

Flights before the exact truth (link/sitl_log.py) were scored against SIM_STATE rebuilt from
its 1.1 cm steps; their work directory still holds the SITL's log. This prints, from the
pattern's start to the landing as the summary does, EKF3's (LOCAL_POSITION_NED) and TagNav's
horizontal and vertical RMSE against the truth the flight was scored with and against SIM2,
and how far the two truths were apart:

    python tools/sitl_rescore.py RUN/result.json [RUN2/result.json ...]

(the series is read from the result's ``work`` directory: ``series.json`` and ``logs/*.BIN``).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _rms_h_v(err: np.ndarray) -> tuple[float, float]:
    return float(np.sqrt(np.mean(err[:, 0] ** 2 + err[:, 1] ** 2))), float(np.sqrt(np.mean(err[:, 2] ** 2)))


def rescore(result_path: Path) -> dict:
    from link.sitl_log import read_sim2

    res = json.loads(result_path.read_text())
    work = Path(res["work"])
    series = json.loads((work / "series.json").read_text())
    logs = sorted((work / "logs").glob("*.BIN"), key=lambda p: p.stat().st_mtime)
    if not logs:
        raise SystemExit(f"{work}/logs: no SITL log")
    S = read_sim2(logs[-1])[:, :4]
    if not len(S):
        raise SystemExit(f"{logs[-1]}: no SIM2")
    tt, tp = np.array(series["truth_t"]), np.array(series["truth_p"]).reshape(-1, 3)
    a0, a1 = res["marks"]["pattern"], res["marks"]["land"]

    def at(t, ts, ps):
        return np.stack([np.interp(t, ts, ps[:, k]) for k in range(3)], axis=1)

    out: dict = {}
    for name, key, cols in (("EKF3", "ekf", slice(1, 4)), ("TagNav", "vision", slice(2, 5))):
        rows = np.array(series[key], dtype=float)
        t = rows[:, 0]
        sel = (t >= a0) & (t <= a1) & (t >= S[0, 0]) & (t <= S[-1, 0])
        p = rows[sel, cols]
        out[name] = dict(scored=_rms_h_v(p - at(t[sel], tt, tp)), sim2=_rms_h_v(p - at(t[sel], S[:, 0], S[:, 1:4])))
    sel = (tt >= a0) & (tt <= a1) & (tt >= S[0, 0]) & (tt <= S[-1, 0])
    d = 1000 * (tp[sel] - at(tt[sel], S[:, 0], S[:, 1:4]))
    out["truths_apart_mm"] = [float(np.sqrt(np.mean(d[:, k] ** 2))) for k in range(3)]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", nargs="+", type=Path, help="tagnav sitl --json files")
    a = ap.parse_args(argv)
    print(f"{'flight':28s} {'EKF3 h / v (cm): scored, SIM2':>34s} {'TagNav h / v (mm): scored, SIM2':>36s}"
          f" {'truths apart N / E / D (mm)':>28s}")
    for r in a.results:
        o = rescore(r)
        e, v = o["EKF3"], o["TagNav"]
        print(f"{r.parent.name:28s} {100 * e['scored'][0]:6.2f} / {100 * e['scored'][1]:4.2f}, "
              f"{100 * e['sim2'][0]:5.2f} / {100 * e['sim2'][1]:4.2f}      "
              f"{1000 * v['scored'][0]:5.1f} / {1000 * v['scored'][1]:4.1f}, {1000 * v['sim2'][0]:5.1f} / "
              f"{1000 * v['sim2'][1]:4.1f}      " + " / ".join(f"{x:.1f}" for x in o["truths_apart_mm"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

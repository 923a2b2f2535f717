"""What the live audit's frame rate costs and what it finds: one audit run per simulated flight.

    python tools/bench_audit.py [--rates 15,5] [--seeds 4] [--duration 30] [--move-cm 3,0,2]

SLS flown without video (``gcs.study.audit.simulated_flight``: ideal corners + the scenario's
pixel noise, twists + noise) with tag 1 moved by ``--move-cm`` (map frame), audited as the
live service does over a window of ``--duration`` seconds (``audit_flight`` at level 0.001,
the map's 1 cm / 1 deg tolerance) with the frames taken at each of ``--rates`` a second
(``audit.rate_hz``). Per rate and seed: the CPU of the run, and per tag its d2, whether it is
flagged and the estimated displacement (cm).
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from estimator import lie
from estimator.smoother import audit_flight
from gcs.study.audit import simulated_flight
from link.fakevehicle.scenario import load_scenario, tagmap_with_install


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rates", default="15,5", help="frames a second the audit takes, comma-separated")
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--duration", type=float, default=30.0, help="the audit's window, seconds")
    ap.add_argument("--move-cm", default="3,0,2", help="tag 1's displacement, cm (map frame)")
    args = ap.parse_args(argv)
    sc = load_scenario("sls")
    tagmap = tagmap_with_install(sc.tagmap, sc.install["all-low"])   # 1 cm / 1 deg stated tolerance
    ids = sc.tagmap.ids
    T_tags = sc.tagmap.arrays(ids)[0].copy()
    move = np.array([float(x) for x in args.move_cm.split(",")]) / 100.0
    T_tags[1] = lie.make_transform(T_tags[1][:3, :3], T_tags[1][:3, 3] + move)
    print(f"SLS, tag {ids[1]} moved by {np.round(move * 100, 2).tolist()} cm, {args.duration:g} s window, "
          f"level 0.001\n")
    print(f"{'rate Hz':>7} {'seed':>4} {'frames':>6} {'CPU s':>6}  " +
          "  ".join(f"{'tag ' + str(i) + ' d2 / flag / cm':>30}" for i in ids))
    for rate in (float(r) for r in args.rates.split(",")):
        for seed in range(args.seeds):
            frames, _ = simulated_flight(sc, T_tags, duration=args.duration, rate=rate, seed=seed)
            t0 = time.process_time()
            res = audit_flight(sc.camera, tagmap, sc.T_cv, frames, sc.Sigma_twist, sc.sigma_px, level=0.001)
            cpu = time.process_time() - t0
            cells = []
            for i in ids:
                tg = res.tags[i]
                d = np.round(np.asarray(tg.displacement) * 100, 1).tolist()
                cells.append(f"{tg.d2:6.1f} / {'yes' if tg.flagged else 'no':>3} / {str(d):>14}")
            print(f"{rate:7g} {seed:4d} {len(frames):6d} {cpu:6.2f}  " + "  ".join(f"{c:>30}" for c in cells))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

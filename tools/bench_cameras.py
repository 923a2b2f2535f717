"""Several cameras on one vehicle: both cameras against each one alone, on the same flight.

The scenario's flight (default ``two-cameras``: a forward camera for the wall tags, a
downward one for floor tags, flying past the wall's end) is rendered for every camera at
each frame time by the fake vehicle's renderer (sensor noise as the fake vehicle's) and
detected once by the service's detector; the same detections and the same noisy twists
then go to three estimation cores (estimator.core.EstimatorCore, the service's): both
cameras, the first alone, the second alone. Printed per run: position RMSE of the
estimates the service would send (against the truth at their capture time), the worst
error, the share of the flight's frame times tracking (a tag accepted in the latest frame
of some camera) and with an estimate sent, and the initialisations.

``--live`` flies the real loop instead, three times (``gcs.demo.fly``: the fake vehicle's
H.264 streams and MAVLink against the service): the scenario with all its cameras, then
rewritten with only its first camera, then only its second. Printed: the position RMSE the
autopilot side measured, the share of the flight the service was tracking (its state
changes on the flight's time axis) and the estimates received.

    python tools/bench_cameras.py [--scenario two-cameras] [--duration S] [--seed N] [--live]
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from estimator.detect import Detector  # noqa: E402
from gcs.config import SCHEMA  # noqa: E402
from estimator.core import TRACKING, EstimatorCore  # noqa: E402
from estimator.frames import ned_from_config  # noqa: E402
from estimator.timebase import s_to_us  # noqa: E402
from link.fakevehicle.render import Renderer  # noqa: E402
from link.fakevehicle.scenario import load_scenario  # noqa: E402
from link.types import Twist  # noqa: E402


def filter_config(sc) -> dict:
    """The service's [filter] defaults with the scenario's noise levels."""
    cfg = {k: o.default for k, o in SCHEMA["filter"].items()}
    cfg.update(sigma_v=sc.sigma_v, sigma_w_deg=float(np.degrees(sc.sigma_w)), sigma_px=sc.sigma_px)
    return cfg


def cameras_of(sc) -> list[tuple]:
    """(name, Camera, nominal T_cv, true T_cv) of the scenario's cameras, the first first."""
    return [(sc.camera_name, sc.camera, sc.T_cv, sc.T_cv_true)] + [
        (c.name, c.camera, c.T_cv, c.T_cv_true) for c in sc.extra_cameras]


def detect_flight(sc, duration: float, seed: int, noise_sigma: float = 2.0, log=print):
    """Frame times (s), per camera the detections of every frame, and the render/detect time."""
    cams = cameras_of(sc)
    tags = [(i, sc.tagmap[i].size, sc.tagmap[i].T_it) for i in sc.tagmap.ids]
    renderers = [Renderer(cam, tags, family=sc.tagmap.family, T_cv=T_true, seed=seed + 1000 * k, noise_sigma=noise_sigma)
                 for k, (_, cam, _, T_true) in enumerate(cams)]
    det = Detector(family=sc.tagmap.family)
    times = np.arange(int(round(duration * sc.rate_hz)) + 1) / sc.rate_hz
    dets: list[list] = [[] for _ in cams]
    t0 = time.perf_counter()
    for n, t in enumerate(times):
        T_vi = sc.trajectory.pose(t)
        for k, (_, cam, _, _) in enumerate(cams):
            dets[k].append(det.detect(renderers[k].render(T_vi), camera=cam))
        if log and n and n % 150 == 0:
            log(f"  rendered and detected {n}/{len(times)} frame times ({time.perf_counter() - t0:.0f} s)")
    return times, dets, time.perf_counter() - t0


def twists(sc, duration: float, seed: int) -> list[Twist]:
    """The autopilot's body twists at twist_rate_hz: the truth plus the scenario's white noise."""
    rng = np.random.default_rng([seed, 2])
    out = []
    for t in np.arange(int(round(duration * sc.twist_rate_hz)) + 1) / sc.twist_rate_hz:
        v, w = sc.trajectory.twist(t)
        out.append(Twist(time_us=s_to_us(t), v_body=v + rng.normal(scale=sc.sigma_v, size=3),
                         w_body=w + rng.normal(scale=sc.sigma_w, size=3), source="bench"))
    return out


def run_core(sc, use: list[int], times, dets, tws, cfg: dict) -> dict:
    """One core fed the frames of cameras ``use`` (indices into cameras_of) in capture order."""
    cams = cameras_of(sc)
    first, rest = cams[use[0]], [cams[k] for k in use[1:]]
    core = EstimatorCore(first[1], sc.tagmap, first[2], ned_from_config(
        {k: o.default for k, o in SCHEMA["map"].items()}), cfg, detector=None,
        extra_cameras=[(n, c, T) for n, c, T, _ in rest], camera_name=first[0])
    err, tracking, sent, events = {}, 0, 0, 0
    i_tw = 0
    for n, t in enumerate(times):
        t_us = s_to_us(t)
        while i_tw < len(tws) and tws[i_tw].time_us <= t_us:
            core.add_twist(tws[i_tw])
            i_tw += 1
        for j, k in enumerate(use):
            res = core.process_frame(None, t_us, seq=n, detections=dets[k][n], camera=j)
            events += len(res.events)
            if res.estimate is not None and res.pose is not None and j == len(use) - 1:
                T_vi = sc.trajectory.pose(t)
                p_true = -T_vi[:3, :3].T @ T_vi[:3, 3]
                p_est = np.asarray(res.pose["position_map"], dtype=float)
                err[n] = p_est - p_true
        tracking += core.state == TRACKING
        sent += res.estimate is not None
    e = np.linalg.norm(np.asarray(list(err.values())), axis=1) if err else np.array([np.nan])
    return dict(cameras=" + ".join(cams[k][0] for k in use), rmse_m=float(np.sqrt(np.mean(e ** 2))), err=err,
                max_m=float(np.max(e)), tracking=tracking / len(times), sent=sent / len(times),
                inits=core.counters["inits"], events=events,
                tags_used={ch.name: ch.counters["tags_used"] for ch in core.channels})


def _toml(d: dict, prefix: str = "") -> list[str]:
    """TOML lines of a scenario table (strings, numbers, lists, tables, arrays of tables)."""
    lines, tables, arrays = [], [], []
    for k, v in d.items():
        if isinstance(v, dict):
            tables.append((k, v))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            arrays.append((k, v))
        else:
            lines.append(f"{k} = {json.dumps(v)}")
    for k, v in tables:
        lines += ["", f"[{prefix}{k}]"] + _toml(v, f"{prefix}{k}.")
    for k, v in arrays:
        for e in v:
            lines += ["", f"[[{prefix}{k}]]"] + _toml(e, f"{prefix}{k}.")
    return lines


def one_camera_scenarios(path: Path, out: Path) -> list[tuple[str, Path]]:
    """The scenario file with all its cameras, and rewritten with each camera alone (files in ``out``)."""
    data = tomllib.loads(path.read_text())
    base = path.parent
    for key in ("map", "camera"):
        data[key] = str((base / data[key]).resolve())
    extra = data.pop("cameras", [])
    runs = []
    for k, cam in enumerate([None] + extra):
        d = json.loads(json.dumps(data))
        if cam is not None:   # the extra camera becomes the only one
            d["camera_name"] = cam["name"]
            if "camera" in cam:
                d["camera"] = str((base / cam["camera"]).resolve())
            d["mount"] = {m: cam[m] for m in ("position", "rpy_deg", "error_xyz", "error_rpy_deg") if m in cam}
        f = out / f"{path.stem}-{k}.toml"
        f.write_text("\n".join(_toml(d)) + "\n")
        runs.append((d.get("camera_name", "camera"), f))
    both = out / f"{path.stem}-all.toml"
    both.write_text("\n".join(_toml(dict(data, cameras=extra))) + "\n")
    return [(" + ".join(n for n, _ in runs), both)] + runs


def tracking_share(states: list, duration: float) -> float:
    """Share of [0, duration] the service was tracking, from its state changes (flight time, "a -> b: why")."""
    state, t_prev, total = "waiting_for_link", 0.0, 0.0
    for t, ev in sorted(states):
        t = min(max(float(t), 0.0), duration)
        total += (t - t_prev) * (state == TRACKING)
        state, t_prev = ev.split(" -> ", 1)[1].split(":", 1)[0], t
    return (total + (duration - t_prev) * (state == TRACKING)) / duration


def live(args, sc) -> int:
    from gcs.demo import fly
    from link.fakevehicle.scenario import scenario_path

    duration = float(args.duration or sc.duration)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-cameras-") as tmp:
        for name, f in one_camera_scenarios(scenario_path(args.scenario).resolve(), Path(tmp)):
            print(f"  flying {name} ({duration:g} s) ...", flush=True)
            res = fly(str(f), duration=duration, seed=args.seed, log=lambda *_: None)
            v, st = res["vehicle"], res["service"]
            rows.append((name, v.get("position_rmse_m"), tracking_share(res.get("states") or [], duration),
                         v.get("estimates", 0), v.get("first_estimate_t"),
                         sum(c["core"]["frames_late"] for c in st.get("cameras") or [])))
    print()
    print("| cameras (live) | position RMSE (autopilot side) | time tracking | estimates received | first estimate "
          "| frames late |")
    print("|---|---|---|---|---|---|")
    for name, rmse, share, n, first, late in rows:
        print(f"| {name} | {'n/a' if rmse is None else f'{100 * rmse:.2f} cm'} | {100 * share:.0f} % | {n} "
              f"| {'n/a' if first is None else f'{first:.1f} s'} | {late} |")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="two-cameras")
    ap.add_argument("--duration", type=float, default=None, help="seconds of flight (default: the scenario's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--live", action="store_true", help="fly the real loop (fake vehicle + service) three times")
    args = ap.parse_args(argv)
    sc = load_scenario(args.scenario)
    if not sc.extra_cameras:
        print(f"scenario {sc.name} has one camera; this compares several", file=sys.stderr)
        return 2
    if args.live:
        return live(args, sc)
    duration = float(args.duration or sc.duration)
    print(f"{sc.name}: {duration:g} s at {sc.rate_hz:g} Hz, cameras "
          + ", ".join(n for n, *_ in cameras_of(sc)) + f", seed {args.seed}")
    times, dets, wall = detect_flight(sc, duration, args.seed)
    print(f"  rendered and detected {len(times)} frame times x {len(dets)} cameras in {wall:.0f} s")
    tws = twists(sc, duration, args.seed)
    cfg = filter_config(sc)
    runs = [list(range(len(dets)))] + [[k] for k in range(len(dets))]
    rows = [run_core(sc, use, times, dets, tws, cfg) for use in runs]
    print()
    both = rows[0]["err"]
    print("| cameras | position RMSE | max error | time tracking | time with an estimate | inits "
          "| all cameras' RMSE at these estimates' times |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        same = [np.linalg.norm(both[n]) for n in r["err"] if n in both]
        print(f"| {r['cameras']} | {100 * r['rmse_m']:.2f} cm | {100 * r['max_m']:.1f} cm | {100 * r['tracking']:.0f} % "
              f"| {100 * r['sent']:.0f} % | {r['inits']} | {100 * np.sqrt(np.mean(np.square(same))):.2f} cm |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

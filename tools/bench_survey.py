"""Time of the survey's bundle adjustment (estimator/survey.py) for a walk-through of N
keyframes around a room of M tags (link.fakevehicle.survey_site, all-high installation).

    python tools/bench_survey.py                      # 300 keyframes, 20 tags
    python tools/bench_survey.py --keyframes 100 300 --tags 20 --render
    python tools/bench_survey.py --keyframes 120 --tags 20 --render --resolution 1280 960 --seed 1
    python tools/bench_survey.py --flight --seed 0 1 2     # tagnav demo --survey's survey flight, offline
    python tools/bench_survey.py --fly DIR --seed 1 --repeat 3   # the demo flight again on DIR's maps
    python tools/bench_survey.py --walk --seed 0 1 2     # tagnav demo --survey --scenario room20's survey, offline
    python tools/bench_survey.py --fly DIR --scenario room20 --seed 1 --flight-duration 30

Corners: the installed tags projected with Gaussian noise (``--sigma-px``), or with
``--render`` rendered and detected (the detector's time is printed apart). Prints per run the
adjustment's time, the worst tag error and the NEES of the tag errors: the sum of each tag's
against its Sigma_tau, and all tags' against their joint covariance.

``--flight``: the survey flight of ``tagnav demo --survey`` (SLS wall, all-high) rendered
offline by gcs.survey_demo.render_survey_flight, with the camera level and facing the wall
(``level``) and turned toward the tags and tilting (``tilted``, the demo's), raw and through
H.264; per tag its error against the installed pose and its NEES (6 dof, 99 % band 0.68-18.5),
and per survey the position error its map alone causes along the 20 s demo flight
(gcs.survey_demo.map_induced_rmse), of the whole map and of its positions or rotations alone.

``--walk``: the survey of ``tagnav demo --survey --scenario room20`` (the 20-tag room at
all-high, ``--seed``): survey_site's walk-through rendered at 1280x960 (gcs.survey_demo.survey_walk's
frames) and surveyed with tag 0 (``--anchor``) the anchor; per seed the worst tag, the NEES of the 19 free tags
(the sum of each tag's against its Sigma_tau, and all tags' against their joint covariance; 114
dof, 99 % band 79-157) and the position error the surveyed and the design map alone cause
along the room20 demo flight of ``--flight-duration`` s (gcs.survey_demo.map_induced_rmse).

``--fly DIR``: the 20 s demo flight (``--scenario``, default SLS, all-high, ``--seed``) flown ``--repeat`` times on
each map of a ``tagnav demo --survey`` folder (its ``surveyed.toml`` and ``installed.toml``,
``--maps``; ``surveyed-no-sigma``: the surveyed map with Sigma_tau = 0), the maps in turn,
printing each flight's RMSE and per map the mean and standard deviation: real-time flights,
whose RMSE varies from run to run with the machine's load (``--preencode``: the fake vehicle
renders and encodes the video before take-off, so that its flight does not share the CPU with
the service).
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np

from estimator import lie
from estimator.survey import SIGMA_PX_FLOOR, Prior, survey
from link.fakevehicle import survey_site as ss
from link.fakevehicle.survey_site import simulated_keyframes


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--keyframes", type=int, nargs="+", default=[300])
    p.add_argument("--tags", type=int, nargs="+", default=[20])
    p.add_argument("--sigma-px", type=float, default=0.1)
    p.add_argument("--render", action="store_true", help="render and detect instead of simulating corners")
    p.add_argument("--seed", type=int, nargs="+", default=[0])
    p.add_argument("--sigma-px-floor", type=float, default=SIGMA_PX_FLOOR,
                   help="with --render: the least corner noise the covariance assumes (default %(default)s px)")
    p.add_argument("--resolution", type=int, nargs=2, default=[640, 480], metavar=("W", "H"),
                   help="camera image size (the survey flight's is 1280 960)")
    p.add_argument("--flight", action="store_true", help="the survey flight of tagnav demo --survey, rendered offline")
    p.add_argument("--duration", type=float, default=40.0, help="with --flight: its length (s; the demo's is 40)")
    p.add_argument("--video", nargs="+", choices=("raw", "h264"), default=["raw", "h264"],
                   help="with --flight: the rendered frames as they are, and through H.264")
    p.add_argument("--fly", default=None, metavar="DIR", help="fly the demo on the maps of a tagnav demo --survey folder")
    p.add_argument("--maps", nargs="+", default=["surveyed", "installed"],
                   choices=("surveyed", "installed", "design", "surveyed-no-sigma"), help="with --fly: the maps")
    p.add_argument("--repeat", type=int, default=3, help="with --fly: flights per map")
    p.add_argument("--flight-duration", type=float, default=20.0, help="with --fly or --walk: seconds per flight")
    p.add_argument("--scenario", default="sls", help="with --fly: the demo's scenario (sls, room20)")
    p.add_argument("--walk", action="store_true", help="the room20 demo's survey walk, offline")
    p.add_argument("--anchor", type=int, default=0, help="with --walk: the anchor tag (default %(default)s)")
    p.add_argument("--preencode", action="store_true",
                   help="with --fly: the fake vehicle renders and encodes each flight's video before take-off")
    a = p.parse_args(argv)
    if a.fly:
        return fly_maps(a.fly, a.maps, a.repeat, a.seed[0], a.flight_duration, a.scenario, a.preencode)
    if a.walk:
        return walk(a.seed, a.flight_duration, a.anchor)
    if a.flight:
        return flight(a.seed, a.duration, a.video)
    cam = ss.survey_camera(*a.resolution)
    print(f"{'keyframes':>9} {'tags':>4} {'corners':>7} {'detect s':>8} {'survey s':>8} {'nfev':>5} "
          f"{'max err mm':>10} {'max err deg':>11} {'NEES':>7} {'joint':>7} {'dof':>4}")
    for n_tags in a.tags:
        design = ss.design_map(n_tags)
        inst = ss.installed_map(design, seed=a.seed[0])
        for n_kf in a.keyframes:
            T_ci = ss.walk(n_kf, seed=a.seed[0] + 1)
            t_det = 0.0
            if a.render:
                from estimator.detect import Detector

                frames = ss.render_walk(cam, inst, T_ci, seed=a.seed[0])
                det = Detector("tag36h11")
                t0 = time.perf_counter()
                keys = [{d.tag_id: d.corners for d in det.detect(f, camera=cam)} for f in frames]
                t_det = time.perf_counter() - t0
            else:
                keys = simulated_keyframes(cam, inst, T_ci, a.sigma_px, np.random.default_rng(a.seed[0]))
            t0 = time.perf_counter()
            res = survey(cam.K, keys, ss.TAG_SIZE, {0: Prior(inst[0].T_it, fixed=True)},
                         sigma_px_floor=a.sigma_px_floor if a.render else 0.0)
            dt = time.perf_counter() - t0
            worst_mm, worst_deg, nees = 0.0, 0.0, 0.0
            for i, t in res.tags.items():
                eps = lie.se3_log(inst[i].T_it @ lie.se3_inverse(t.T_it))
                worst_mm = max(worst_mm, 1000 * float(np.linalg.norm(inst[i].T_it[:3, 3] - t.T_it[:3, 3])))
                worst_deg = max(worst_deg, math.degrees(float(np.linalg.norm(eps[3:]))))
                if t.role != "anchor":
                    nees += float(eps @ np.linalg.solve(t.Sigma, eps))
            e = np.concatenate([lie.se3_log(inst[i].T_it @ lie.se3_inverse(res.tags[i].T_it)) for i in res.joint_ids])
            joint = float(e @ np.linalg.solve(res.joint_cov, e))
            print(f"{n_kf:9d} {n_tags:4d} {res.n_corners:7d} {t_det:8.2f} {dt:8.2f} {res.nfev:5d} "
                  f"{worst_mm:10.2f} {worst_deg:11.3f} {nees:7.1f} {joint:7.1f} {6 * (len(res.tags) - 1):4d}", flush=True)
    return 0


def flight(seeds, duration: float, videos=("raw", "h264")) -> int:
    from gcs.survey_demo import render_survey_flight, survey_frames, through_h264
    from link.fakevehicle.scenario import load_scenario

    rate_hz = load_scenario("sls").rate_hz

    print(f"{'seed':>4} {'path':>6} {'video':>5} {'keyframes':>9} {'sigma_px':>8} {'tag':>3} {'err mm':>6} "
          f"{'err deg':>7} {'sigma deg (tag x, y)':>20} {'NEES':>6}")
    for seed in seeds:
        for tilt in (False, True):
            cam, truth, raw = render_survey_flight(seed=seed, duration=duration, tilt=tilt, h264=False)
            for video in videos:
                frames = raw if video == "raw" else through_h264(raw, rate_hz)
                res, err = survey_frames(cam, truth, frames)
                cost = map_cost(truth, res.tagmap())
                for i, e in err.items():
                    sd = res.tags[i].sigma_deg
                    print(f"{seed:4d} {'tilted' if tilt else 'level':>6} {video:>5} {len(res.T_ci):9d} {res.sigma_px:8.3f} "
                          f"{i:3d} {e['error_mm']:6.2f} {e['error_deg']:7.3f} {sd[0]:9.3f} {sd[1]:9.3f}  {e['nees']:6.1f}",
                          flush=True)
                print(f"{'':>22} the map's own error along the demo flight: {cost[0]:.2f} mm (positions only "
                      f"{cost[1]:.2f}, rotations only {cost[2]:.2f})", flush=True)
    return 0


def walk(seeds, duration: float, anchor: int = 0) -> int:
    from gcs.survey_demo import WALK_KEYFRAMES, installed_tags, map_induced_rmse, survey_frames
    from link.fakevehicle.scenario import load_scenario, tagmap_with_install

    sc = load_scenario("room20")
    design = tagmap_with_install(sc.tagmap, sc.install["all-high"])
    cam = ss.survey_camera(*ss.SURVEY_RESOLUTION)
    print(f"{'seed':>4} {'keyframes':>9} {'sigma_px':>8} {'worst mm':>8} {'worst deg':>9} {'NEES':>6} {'joint':>6} {'dof':>4} "
          f"{'map error mm, surveyed':>22} {'design':>7}")
    for seed in seeds:
        truth = installed_tags(sc, "all-high", seed)
        frames = ss.render_walk(cam, truth, ss.walk(WALK_KEYFRAMES, seed=seed + 1), seed=seed)
        res, err = survey_frames(cam, truth, frames, anchor=anchor)
        worst_mm = max(e["error_mm"] for e in err.values())
        worst_deg = max(e["error_deg"] for e in err.values())
        nees = sum(e["nees"] for e in err.values())
        e = np.concatenate([lie.se3_log(truth[i].T_it @ lie.se3_inverse(res.tags[i].T_it)) for i in res.joint_ids])
        joint = float(e @ np.linalg.solve(res.joint_cov, e))
        surveyed = map_induced_rmse(sc, truth, res.tagmap(), duration)
        print(f"{seed:4d} {len(res.T_ci):9d} {res.sigma_px:8.3f} {worst_mm:8.2f} {worst_deg:9.3f} {nees:6.1f} {joint:6.1f} "
              f"{6 * len(err):4d} {surveyed:22.2f} {map_induced_rmse(sc, truth, design, duration):7.1f}", flush=True)
    return 0


def fly_maps(folder: str, maps, repeat: int, seed: int, duration: float, scenario: str = "sls",
             preencode: bool = False) -> int:
    from pathlib import Path

    from estimator.tagmap import Tag, TagMap, load_tagmap, tagmap_to_toml
    from gcs.demo import fly

    work = Path(folder)
    files = {}
    for name in maps:
        if name == "surveyed-no-sigma":
            m = load_tagmap(work / "surveyed.toml")
            files[name] = work / "surveyed-no-sigma.toml"
            files[name].write_text(tagmap_to_toml(TagMap(m.family, {i: Tag(i, m[i].size, m[i].T_it) for i in m.ids}, m.name)))
        else:
            files[name] = work / f"{name}.toml"
    rmse: dict[str, list[float]] = {name: [] for name in maps}
    for n in range(repeat):
        for name in maps:
            res = fly(scenario, duration, "tie", "all-high", None, seed, log=lambda *a, **k: None,
                      overrides={"map.file": str(files[name])}, vehicle_args=("--preencode",) if preencode else ())
            v = res["vehicle"]
            rmse[name].append(1000 * v["position_rmse_m"])
            print(f"flight {n + 1} on {name}: RMSE {rmse[name][-1]:.2f} mm, largest error "
                  f"{1000 * v['position_error_max_m']:.1f} mm", flush=True)
    for name, r in rmse.items():
        sd = float(np.std(r, ddof=1)) if len(r) > 1 else float("nan")
        print(f"{name}: RMSE {np.mean(r):.2f} +- {sd:.2f} mm over {len(r)} flights (median {np.median(r):.2f})")
    return 0


def map_cost(truth, surveyed) -> tuple[float, float, float]:
    """gcs.survey_demo.map_induced_rmse along the SLS demo flight (20 s) of the surveyed map, of
    the true map with the surveyed positions and of the true map with the surveyed rotations (mm)."""
    from estimator.tagmap import Tag, TagMap
    from gcs.survey_demo import map_induced_rmse
    from link.fakevehicle.scenario import load_scenario

    sc = load_scenario("sls")

    def mix(position: bool, rotation: bool) -> TagMap:
        tags = {}
        for i in truth.ids:
            T = truth[i].T_it.copy()
            if position:
                T[:3, 3] = surveyed[i].T_it[:3, 3]
            if rotation:
                T[:3, :3] = surveyed[i].T_it[:3, :3]
            tags[i] = Tag(i, truth[i].size, T)
        return TagMap(truth.family, tags, "mixed")

    return (map_induced_rmse(sc, truth, mix(True, True), 20.0), map_induced_rmse(sc, truth, mix(True, False), 20.0),
            map_induced_rmse(sc, truth, mix(False, True), 20.0))


if __name__ == "__main__":
    raise SystemExit(main())

"""``tagnav demo --survey``: a survey of the site, ``tagnav survey`` on it, then the demo
flown on the surveyed, the true installed and the design map (docs/site-survey.md, "From
printed tags to a flight on a surveyed map").

The survey is one of two routes. On the survey site's room (configs/scenarios/room20.toml,
link.fakevehicle.survey_site) it is a walk-through filmed with a 1280x960 camera, as a user
surveys a room (:func:`survey_walk`: survey_site's walk rendered offline, written as photos
with their calibration). On a wall (SLS) it is a survey flight of the fake vehicle recorded by
the service: :func:`survey_scenario` is that flight (the demo's line closer to the wall, the
camera turned toward the tags and tilting); :func:`render_survey_flight` renders its frames
offline (the fake vehicle's renderer, through H.264 as its camera streams them), for the tests
and tools/bench_survey.py to survey without a real-time flight.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np


def installed_tags(scenario, install: str, seed: int):
    """The tags as the fake vehicle installs them for ``--install install --seed seed``
    (link.fakevehicle.vehicle: one draw of eq. [16] from ``numpy.random.default_rng(seed)``):
    the true map of that flight, Sigma_tau = 0."""
    from estimator.tagmap import Tag, TagMap
    from link.fakevehicle.scenario import sample_tag_poses

    sc = scenario
    ids = sc.tagmap.ids
    Sig = np.stack([sc.install[install].Sigma_of(i) for i in ids])
    T = sample_tag_poses(sc.tagmap, ids, Sig, np.random.default_rng(seed), 1)[0]
    return TagMap(sc.tagmap.family, {i: Tag(i, sc.tagmap[i].size, T[k]) for k, i in enumerate(ids)}, "installed")


#: The survey flight's airframe roll and pitch (degrees, amplitude) and their period (s). A
#: camera held level at one height sees the horizontal edges of a tag it passes at the same
#: sub-pixel phase in every frame; the edge fit's error at that phase (a few hundredths of a
#: pixel, the renderer's and any real sensor's pixel grid) is then the same in every keyframe and
#: does not average out: on the SLS wall the survey's tags came out 2-3 mm and 0.06-0.12 deg off,
#: 3-5 times their sigma. Tilting the camera moves every edge across the pixel grid
#: (docs/site-survey.md, "How to walk").
SURVEY_WOBBLE_DEG = (5.0, 5.0)
SURVEY_WOBBLE_PERIOD_S = 3.0


def survey_scenario(scenario: str, work: Path, closer: float = 0.6, tilt: bool = True) -> str:
    """The survey flight's scenario: ``scenario``'s file with its files' paths made absolute
    and, for a ``line`` trajectory along a wall, the line ``closer`` times as far from the
    wall (the map's tags, their mean position) as the demo flies it: the tags larger in the
    image, as a surveyor walks closer than a drone flies; the camera turned toward the tags'
    centre (``look_at``: each tag seen from the side as well as head-on) and the airframe
    rolling and pitching by :data:`SURVEY_WOBBLE_DEG` (every edge across the pixel grid);
    ``tilt=False``: neither, the camera level and facing the wall as the demo flies. Other
    trajectories are flown as they are. Returns the path of the written scenario file."""
    import re
    import tomllib

    from link.fakevehicle.scenario import load_scenario, scenario_path

    src = scenario_path(scenario)
    text = src.read_text()
    sc = load_scenario(scenario)
    doc = tomllib.loads(text)
    for key, path in (("map", sc.map_path), ("camera", sc.camera_path)):
        if path is not None:
            text = re.sub(rf'(?m)^{key}\s*=\s*"[^"]*"', f'{key} = "{Path(path).resolve()}"', text, count=1)
    traj = doc.get("trajectory", {})
    if traj.get("kind") == "line":
        centre = np.mean([sc.tagmap[i].T_it[:3, 3] for i in sc.tagmap.ids], axis=0)
        head, _, tail = text.partition("[trajectory]")
        for key in ("start", "end"):
            p = np.asarray(traj[key], float)
            q = p.copy()
            q[:2] = centre[:2] + closer * (p[:2] - centre[:2])
            tail = re.sub(rf"(?m)^{key}\s*=\s*\[[^\]]*\]", f"{key} = [{', '.join(f'{v:.4f}' for v in q)}]", tail,
                          count=1)
        if tilt:
            look = f"look_at = [{', '.join(f'{v:.4f}' for v in centre)}]"
            tail = re.sub(r"(?m)^look_at\s*=.*$", look, tail, count=1) if "look_at" in traj else f"\n{look}{tail}"
            amp = f"amplitude_deg = [{SURVEY_WOBBLE_DEG[0]:g}, {SURVEY_WOBBLE_DEG[1]:g}]"
            if "wobble" in traj:      # the scenario's own [trajectory.wobble] table: the survey's amplitude and period
                tail = re.sub(r"(?m)^amplitude_deg\s*=.*$", amp, tail, count=1)
                tail = re.sub(r"(?m)^period\s*=.*$", f"period = {SURVEY_WOBBLE_PERIOD_S:g}", tail, count=1)
                if "period" not in traj["wobble"]:
                    tail = tail.replace(amp, f"{amp}\nperiod = {SURVEY_WOBBLE_PERIOD_S:g}", 1)
            else:
                tail = f"\nwobble = {{ {amp}, period = {SURVEY_WOBBLE_PERIOD_S:g} }}{tail}"
        text = head + "[trajectory]" + tail
    out = work / f"survey-{src.stem}.toml"
    out.write_text(text)
    return str(out)


def render_survey_flight(scenario: str = "sls", install: str = "all-high", seed: int = 0, duration: float = 40.0,
                         work: Path | None = None, tilt: bool = True, h264: bool = True, noise_sigma: float = 2.0):
    """The survey flight of ``tagnav demo --survey`` rendered offline: ``scenario``'s tags
    installed at ``install`` (:func:`installed_tags`, seed ``seed``), the fake vehicle's
    renderer (link.fakevehicle.render, sensor noise ``noise_sigma``) along
    :func:`survey_scenario`'s trajectory at the scenario's frame rate for ``duration`` s, and
    with ``h264`` every frame encoded and decoded as the fake camera streams it (libx264
    through PyAV, link.fakevehicle.streamer's encoder settings: 4 Mbit/s, an IDR a second).
    Returns (camera, installed TagMap, list of grey frames)."""
    import tempfile

    from link.fakevehicle.render import Renderer
    from link.fakevehicle.scenario import load_scenario

    base = load_scenario(scenario)
    truth = installed_tags(base, install, seed)
    sc = load_scenario(survey_scenario(scenario, Path(work or tempfile.mkdtemp(prefix="tagnav-survey-")), tilt=tilt))
    tags = [(i, truth[i].size, truth[i].T_it) for i in truth.ids]
    renderer = Renderer(sc.camera, tags, family=truth.family, T_cv=sc.T_cv_true, seed=seed + 1, noise_sigma=noise_sigma)
    n = int(round(duration * sc.rate_hz))
    frames = [renderer.render(np.asarray(sc.trajectory.pose(k / sc.rate_hz))) for k in range(n)]
    return sc.camera, truth, through_h264(frames, sc.rate_hz) if h264 else frames


def through_h264(frames: list, rate_hz: float) -> list:
    """``frames`` (grey) encoded and decoded as the fake camera streams them: libx264 through
    PyAV with link.fakevehicle.streamer's encoder settings (4 Mbit/s, low delay, an IDR a second)."""
    from fractions import Fraction

    import av
    from av.video.codeccontext import VideoCodecContext

    from link.fakevehicle.streamer import encoder_options, pick_h264_encoder

    name = pick_h264_encoder()
    enc = av.CodecContext.create(name, "w")
    if not isinstance(enc, VideoCodecContext):
        raise RuntimeError(f"{name}: not a video encoder")
    rate = Fraction(rate_hz).limit_denominator(1001)
    enc.width, enc.height, enc.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
    enc.time_base, enc.framerate = 1 / rate, rate
    enc.bit_rate, enc.options = encoder_options(name)
    enc.gop_size, enc.max_b_frames = int(round(rate_hz)), 0
    dec = av.CodecContext.create("h264", "r")
    out: list[np.ndarray] = []
    for k, img in enumerate([*frames, None]):
        vf = None
        if img is not None:
            vf = av.VideoFrame.from_ndarray(img, format="gray").reformat(format="yuv420p")
            vf.pts = k
        for packet in enc.encode(vf):
            out.extend(f.to_ndarray(format="gray") for f in dec.decode(packet))
    out.extend(f.to_ndarray(format="gray") for f in dec.decode(None))
    if len(out) != len(frames):
        raise RuntimeError(f"H.264 round trip: {len(frames)} frames encoded, {len(out)} decoded")
    return out


def survey_frames(camera, truth, frames, anchor: int | None = None, min_motion_px: float = 15.0):
    """``tagnav survey``'s keyframes and adjustment on ``frames`` (grey images of ``camera``),
    the gauge ``anchor`` (default the middle tag of ``truth``) held at its pose in ``truth``.
    Returns (SurveyResult, {tag id: dict(error_mm, error_deg, nees)} of the free tags against
    ``truth``)."""

    from estimator import lie
    from estimator.detect import Detector
    from estimator.survey import Prior, survey
    from gcs.survey import select_keyframes

    ids = truth.ids
    anchor = ids[len(ids) // 2] if anchor is None else int(anchor)
    keys, _, _, cam = select_keyframes(enumerate(frames), Detector(family=truth.family), camera, min_motion_px)
    res = survey(cam.K, keys, {i: truth[i].size for i in ids}, {anchor: Prior(truth[anchor].T_it, fixed=True)},
                 family=truth.family)
    errors = {}
    for i, t in res.tags.items():
        if t.role == "anchor":
            continue
        eps = lie.se3_log(truth[i].T_it @ lie.se3_inverse(t.T_it))
        errors[i] = dict(error_mm=1000 * float(np.linalg.norm(truth[i].T_it[:3, 3] - t.T_it[:3, 3])),
                         error_deg=math.degrees(float(np.linalg.norm(eps[3:]))),
                         nees=float(eps @ np.linalg.solve(t.Sigma, eps)))
    return res, errors


def is_survey_site(scenario) -> bool:
    """Whether ``scenario``'s map (a link.fakevehicle.scenario.Scenario) is the survey site's
    room, link.fakevehicle.survey_site.design_map (configs/maps/room20.toml): then its survey is
    the walk-through (:func:`survey_walk`)."""
    from link.fakevehicle import survey_site as ss

    tm = scenario.tagmap
    design = ss.design_map(len(tm.ids))
    return tm.ids == design.ids and tm.family == design.family and all(
        tm[i].size == design[i].size and np.allclose(tm[i].T_it, design[i].T_it, rtol=0, atol=1e-9) for i in tm.ids)


#: The survey walk of the room: keyframes (two laps, link.fakevehicle.survey_site.walk).
WALK_KEYFRAMES = 120


def survey_walk(truth, folder: Path, seed: int = 0, frames=None) -> tuple[Path, Path]:
    """The walk-through of the survey site's room as a surveyor films it: the tags installed at
    ``truth``, link.fakevehicle.survey_site's walk (:data:`WALK_KEYFRAMES` views, two laps 1.6 m
    from the walls, seed ``seed + 1``) rendered (sensor noise seed ``seed``) by its 1280x960
    camera (``SURVEY_RESOLUTION``, radtan lens), written to ``folder`` as ``frames/NNNN.png`` and
    the camera's calibration ``camera.yaml``. ``frames``: the rendered images, if already made
    (the same walk). Returns (frames folder, calibration file)."""
    import cv2

    from link.fakevehicle import survey_site as ss

    cam = ss.survey_camera(*ss.SURVEY_RESOLUTION)
    if frames is None:
        frames = ss.render_walk(cam, truth, ss.walk(WALK_KEYFRAMES, seed=seed + 1), seed=seed)
    (folder / "frames").mkdir(parents=True, exist_ok=True)
    for k, img in enumerate(frames):
        cv2.imwrite(str(folder / "frames" / f"{k:04d}.png"), img)
    ss.write_calibration(cam, folder / "camera.yaml")
    return folder / "frames", folder / "camera.yaml"


def map_induced_rmse(scenario, truth, tagmap, duration: float) -> float:
    """The position error (RMS, mm) that ``tagmap``'s error alone causes along ``scenario``'s
    flight (a link.fakevehicle.scenario.Scenario) of ``duration`` s: at each frame the camera
    posed from the exact ideal-pixel corners of the tags installed at ``truth`` that it sees whole,
    against ``tagmap``'s corners (OpenCV's Levenberg-Marquardt from the true pose). No pixel
    noise, no filter: what a map costs, apart from the flight's own error."""
    import cv2

    from estimator import lie
    from estimator.tagmap import tag_corners

    cam, K = scenario.camera, scenario.camera.K
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-12)
    sq = []
    for k in range(int(round(duration * scenario.rate_hz))):
        T_ci = scenario.T_cv_true @ np.asarray(scenario.trajectory.pose(k / scenario.rate_hz))
        obj, img = [], []
        for i in truth.ids:
            p = lie.transform_points(T_ci @ truth[i].T_it, tag_corners(truth[i].size))
            if np.any(p[:, 2] <= 0):
                continue
            uv = (p[:, :2] / p[:, 2:]) @ K[:2, :2].T + K[:2, 2]
            if i in tagmap and np.all((uv >= 0) & (uv <= [cam.width - 1, cam.height - 1])):
                obj.append(lie.transform_points(tagmap[i].T_it, tag_corners(tagmap[i].size)))
                img.append(uv)
        if not obj:
            continue
        rvec, _ = cv2.Rodrigues(T_ci[:3, :3])
        rvec, tvec = cv2.solvePnPRefineLM(np.concatenate(obj), np.concatenate(img), K, None, rvec,
                                          T_ci[:3, 3].reshape(3, 1).copy(), crit)
        R, _ = cv2.Rodrigues(rvec)
        c = -R.T @ np.ravel(tvec)
        sq.append(float(np.sum((c - lie.se3_inverse(T_ci, validate=False)[:3, 3]) ** 2)))
    return 1000 * math.sqrt(float(np.mean(sq))) if sq else math.nan


def demo_on_surveyed_map(fly, scenario: str = "sls", install: str = "all-high", duration: float = 20.0,
                         survey_duration: float | None = None, anchor: int | None = None, seed: int = 0,
                         mode: str = "tie", config: str | None = None, log=print, work=None,
                         maps=("surveyed", "true", "design"), walk_frames=None) -> dict:
    """``tagnav demo --survey`` (``fly``: gcs.demo.fly, one demo flight): a survey of the site
    (tags off their design by ``install``, drawn with ``seed``), ``tagnav survey`` on it (the
    gauge: ``anchor`` at its installed pose, the tag that defines the map frame), then the demo
    flight once per map of ``maps``, the service given the surveyed map, the true installed map
    (Sigma_tau = 0) and the design map (with the level's Sigma_tau, what a user without a survey
    writes). Returns {"surveyed"|"true"|"design": the flight's summary, "survey": per tag its
    error against the installed pose (mm, deg), sigma (mm) and NEES, "map_error_mm": per map
    its own error along the flight (:func:`map_induced_rmse`), "route": "walk" | "flight"}.

    On the survey site's room (:func:`is_survey_site`) the survey is the walk-through
    (:func:`survey_walk`, ``walk_frames`` its rendered images if already made) surveyed as
    photos with their calibration, ``anchor`` default tag 0. Elsewhere it is a survey flight
    of the fake vehicle recorded by the service and surveyed from that recording (
    :func:`survey_scenario`: the scenario's line at 0.6 times its distance from the wall, for
    ``survey_duration``, default twice ``duration``), ``anchor`` default the middle tag."""
    import tempfile

    from estimator import lie
    from estimator.tagmap import load_tagmap, tagmap_to_toml
    from gcs.cli import main as tagnav
    from link.fakevehicle.scenario import load_scenario, tagmap_with_install

    sc = load_scenario(scenario)
    if install not in sc.install:
        raise ValueError(f"scenario {sc.name}: no install level {install!r}; expected one of {', '.join(sc.install)}")
    bad = [m for m in maps if m not in ("surveyed", "true", "design")]
    if bad:
        raise ValueError(f"maps: expected surveyed, true or design, got {', '.join(bad)}")
    work = Path(work or tempfile.mkdtemp(prefix="tagnav-survey-demo-"))
    work.mkdir(parents=True, exist_ok=True)
    ids = sc.tagmap.ids
    walk = is_survey_site(sc)
    anchor = (ids[0] if walk else ids[len(ids) // 2]) if anchor is None else int(anchor)
    if anchor not in ids:
        raise ValueError(f"scenario {sc.name}: anchor tag {anchor} is not in its map (ids {ids})")
    truth = installed_tags(sc, install, seed)
    files = {"true": work / "installed.toml", "design": work / "design.toml", "surveyed": work / "surveyed.toml"}
    files["true"].write_text(tagmap_to_toml(truth))
    files["design"].write_text(tagmap_to_toml(tagmap_with_install(sc.tagmap, sc.install[install])))
    T = truth[anchor].T_it
    pose = [*T[:3, 3], *np.degrees(lie.rotation_to_euler_zyx(T[:3, :3]))]
    if walk:
        frames, calibration = survey_walk(truth, work / "walk", seed, walk_frames)
        log(f"survey walk: {sc.name}, tags installed at {install} (seed {seed}), {WALK_KEYFRAMES} photos at "
            f"1280x960 in {frames}")
        sizes = {truth[i].size for i in ids}
        if len(sizes) != 1:
            raise ValueError(f"scenario {sc.name}: the walk's survey takes one tag size, the map has {sorted(sizes)}")
        source = [str(frames), "--calibration", str(calibration), "--size", f"{sizes.pop():g}",
                  "--family", truth.family]
    else:
        rec = work / "survey-flight.tnrec"
        log(f"survey flight: {sc.name}, tags installed at {install} (seed {seed}), recorded to {rec}")
        fly(survey_scenario(scenario, work), survey_duration or 2 * duration, mode, install, config, seed, log=log,
            overrides={"service.record": str(rec), "map.file": str(files["design"])})
        source = [str(rec)]
    argv = ["survey", *source, "--out", str(files["surveyed"]), "--anchor", str(anchor),
            "--anchor-pose", *[f"{v:.12f}" for v in pose], "--report", str(work / "survey.json")]
    log("tagnav " + " ".join(argv))
    rc = tagnav(argv)
    if rc not in (0, 1):          # 1: a tag is reported moved against the design (it is: all-high)
        raise RuntimeError(f"tagnav survey failed (exit {rc})")
    surveyed = load_tagmap(files["surveyed"])
    missing = [i for i in ids if i not in surveyed]
    if missing:
        raise RuntimeError(f"tagnav survey: tag ids {missing} not surveyed (seen too little on the survey "
                           f"{'walk' if walk else 'flight'})")
    out: dict = {"survey": {}, "anchor": anchor, "work": str(work), "route": "walk" if walk else "flight"}
    for i in ids:
        eps = lie.se3_log(truth[i].T_it @ lie.se3_inverse(surveyed[i].T_it))
        sd = np.sqrt(np.clip(np.diag(surveyed[i].Sigma)[:3], 0, None))
        out["survey"][i] = dict(error_mm=1000 * float(np.linalg.norm(truth[i].T_it[:3, 3] - surveyed[i].T_it[:3, 3])),
                                error_deg=math.degrees(float(np.linalg.norm(eps[3:]))),
                                sigma_mm=(1000 * sd).tolist(),
                                nees=float(eps @ np.linalg.solve(surveyed[i].Sigma, eps)) if i != anchor else None)
    out["map_error_mm"] = {name: map_induced_rmse(sc, truth, load_tagmap(files[name]), duration) for name in ("surveyed", "design")}
    for name in maps:
        log(f"demo flight on the {name} map")
        res = fly(scenario, duration, mode, install, config, seed, log=log, overrides={"map.file": str(files[name])})
        out[name] = res["vehicle"]
    return out


def survey_demo_table(res: dict) -> str:
    """The three flights side by side, and the survey's error per tag."""
    def f(x, fmt):
        return "n/a" if x is None else fmt.format(x)

    rows = [f"  {'map':<10} {'position RMSE':>14} {'max error':>10} {'yaw RMS':>9} {'within 2 sigma':>15}"]
    for name in ("surveyed", "true", "design"):
        if name not in res:
            continue
        v = res[name]
        rows.append(f"  {name:<10} {f(v.get('position_rmse_m'), '{:.4f} m'):>14} "
                    f"{f(v.get('position_error_max_m'), '{:.3f} m'):>10} {f(v.get('yaw_error_rms_deg'), '{:.2f} deg'):>9} "
                    f"{f(v.get('within_2sigma'), '{:.0%}'):>15}")
    s, t, d = (res.get(k, {}).get("position_rmse_m") for k in ("surveyed", "true", "design"))
    if s is not None and t and d:
        rows.append(f"  surveyed / true RMSE {s / t:.2f}; surveyed / design {s / d:.2f}")
    me = res.get("map_error_mm", {})
    if me:
        rows.append(f"  the map's own error along the flight (exact corners, no filter): surveyed "
                    f"{me['surveyed']:.2f} mm, design {me['design']:.1f} mm")
    route = "the walk's photos" if res.get("route") == "walk" else "recording"
    rows.append(f"  survey (anchor tag {res['anchor']}; maps, {route} and report in {res['work']}), "
                "error against the installed pose:")
    for i, e in res["survey"].items():
        nees = "" if e.get("nees") is None else f", NEES {e['nees']:.1f} (6 dof)"
        rows.append(f"    tag {i}: {e['error_mm']:.2f} mm, {e['error_deg']:.3f} deg "
                    f"(sigma x, y, z {', '.join(f'{x:.2f}' for x in e['sigma_mm'])} mm{nees})")
    return "\n".join(rows)


def run_demo(args, fly) -> int:
    """``tagnav demo --survey`` (gcs/demo.py hands its arguments and its ``fly`` here)."""
    from gcs.cli import EXIT_FAILURE, EXIT_USAGE, error

    if getattr(args, "map", None):
        return error("--map: tagnav demo --survey flies on the maps it makes (surveyed, true, design); "
                     "fly a map of your own with tagnav demo --map", EXIT_USAGE)
    try:
        res = demo_on_surveyed_map(fly, args.scenario, args.install or "all-high", args.duration, seed=args.seed,
                                   mode=args.mode, config=args.config)
    except ValueError as exc:
        return error(str(exc), EXIT_USAGE)
    except RuntimeError as exc:
        return error(str(exc), EXIT_FAILURE)
    print(f"\nTagNav demo on a surveyed map: {args.scenario}, tags at {args.install or 'all-high'}, "
          f"{args.duration:g} s, filter {args.mode}\n")
    print(survey_demo_table(res))
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(res, indent=1, default=str))
        print(f"  summary JSON: {args.json_out}")
    return 0

"""``tagnav demo``: the fake vehicle and the service against each other on loopback.

The fake vehicle runs as its own process (MAVSDK autopilot side, rendered H.264 video);
the service runs here with the default config pointed at free loopback ports. At the end
it prints what the autopilot saw (errors against the truth, rates, latency) and what the
service did, and draws the flight.
"""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from estimator.core import StateChange


def configure(parser) -> None:
    from gcs.cli import positive_float

    parser.add_argument("--scenario", default="sls", help="sls, 3dc, sll, room20 or a scenario TOML file")
    parser.add_argument("--duration", type=positive_float, default=20.0, help="seconds to fly (> 0, default 20)")
    parser.add_argument("--mode", choices=["tie", "ekf", "schmidt"], default="tie",
                        help="filter: TIE-EKF, the plain EKF, or the Schmidt consider TIE filter")
    parser.add_argument("--install", default=None, help="perturb the tags with an install level of the scenario (e.g. all-high)")
    parser.add_argument("--config", default=None, help="service config to start from (default: configs/default.toml)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the fake vehicle's noise and tag perturbation (same seed, same flight; default 0)")
    parser.add_argument("--json", dest="json_out", default=None, help="also write the summary as JSON to this file")
    parser.add_argument("--plot", default="tagnav-demo.png", help="PNG of the flight (empty string: no plot)")
    parser.add_argument("--link", choices=["none", "wifi", "radio", "lossy"], default="none",
                        help="emulated link between vehicle and service: wifi (30 +/- 8 ms, 1 %% loss), radio "
                             "(57.6 kbit/s telemetry, 150 ms, 3 %% loss; video on 20 ms WiFi), lossy (10 %% bursts)")
    parser.add_argument("--flavour", choices=["ardupilot", "px4"], default=None,
                        help="fake autopilot with this autopilot's time rules (default: ArduPilot heartbeat, "
                             "estimates fused at their own timestamp)")
    parser.add_argument("--autopilot", choices=["ideal", "gps-denied"], default="ideal",
                        help="fake autopilot: ideal (truth + white noise, default) or gps-denied (its INS fed "
                             "by its IMU and the estimates it receives)")
    parser.add_argument("--propagation", choices=["twist", "twist-bias", "imu"], default=None,
                        help="the service's filter.propagation (default: the config's)")
    parser.add_argument("--preencode", action="store_true",
                        help="the fake vehicle renders and encodes the whole video before take-off (tagnav "
                             "fake-vehicle --preencode), so its flight does not share the CPU with the service")
    parser.add_argument("--map", default=None,
                        help="the service's tag map (default: the scenario's, with --install's Sigma_tau), e.g. a "
                             "surveyed one; the fake vehicle's tags are the scenario's, installed as --install says")
    parser.add_argument("--record", default=None,
                        help="record the service side to this file (.mcap or .tnrec; replay it with tagnav replay)")
    # tagnav demo --survey: gcs/survey_demo.py (run_demo) flies it
    parser.add_argument("--survey", action="store_true",
                        help="first a survey (on the room20 site the walk-through filmed at 1280x960, elsewhere a "
                             "survey flight recorded by the service) and tagnav survey on it, then the flight on the "
                             "surveyed map, the true installed map and the design map (--install, default all-high)")


def free_port(kind=socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


#: How long a fake vehicle may take before take-off (rendering and encoding a pre-encoded
#: flight's video on a loaded machine: up to a few seconds per second of flight).
PREPARE_TIMEOUT_S = 600.0


def frame_capture_times() -> tuple[set[int], Any]:
    """``(times, monitor)``: pass ``monitor`` to :func:`fly`; ``times`` then holds the capture
    time (vehicle us) of every frame the service's core processed, so that a flight's estimates
    made from a frame can be told from its forecasts (the service's coast between frames, whose
    covariance grows with the gap: their share is the CPU left)."""
    times: set[int] = set()
    hooked: list[bool] = []

    def monitor(svc) -> None:   # called from the first second on: hook the core once
        if hooked:
            return
        hooked.append(True)
        process = svc.core.process_frame

        def process_frame(image, capture_time_us, *args, **kw):
            times.add(int(capture_time_us))
            return process(image, capture_time_us, *args, **kw)

        svc.core.process_frame = process_frame

    return times, monitor


def fly(scenario: str = "sls", duration: float = 20.0, mode: str = "tie", install: str | None = None,
        config: str | None = None, seed: int = 0, overrides: dict | None = None, vehicle_args=(),
        startup_timeout: float = 30.0, log=print, monitor=None, subscribe=(), link: str | None = None,
        flavour: str | None = None, autopilot: str = "ideal", propagation: str | None = None) -> dict:
    """Run one demo flight; returns dict(vehicle=summary, trace=..., service=status, ...).

    ``link``: an emulated link profile (link.fakevehicle.netem) between vehicle and service;
    ``flavour``: the fake autopilot's heartbeat and time rules (None: ideal time rules);
    ``autopilot``: ``ideal`` or ``gps-denied`` (link.fakevehicle.vehicle.AUTOPILOTS);
    ``propagation``: the service's ``filter.propagation`` (None: the config's).

    ``subscribe``: bus topics to collect, from a separate Zenoh client session connected to
    the service, as ``result["bus"][topic]`` (lists of payloads).

    The service gets the scenario's nominal camera, mount and map; with ``install`` the map
    carries that level's Sigma_tau (what a TIE-EKF user would write into the site map),
    while the fake vehicle's camera sees tags perturbed by a sample of it.
    """
    from estimator.frames import mount_parameters
    from estimator.tagmap import tagmap_to_toml
    from gcs.config import load_config
    from gcs.service import Service
    from link.fakevehicle.scenario import load_scenario, tagmap_with_install

    sc = load_scenario(scenario)
    work = Path(tempfile.mkdtemp(prefix="tagnav-demo-"))
    if install and install not in sc.install:
        raise ValueError(f"scenario {sc.name}: no install level {install!r}; expected one of {', '.join(sc.install)}")
    map_file = work / "map.toml"
    map_file.write_text(tagmap_to_toml(tagmap_with_install(sc.tagmap, sc.install[install] if install else None)))
    position, rpy_deg = mount_parameters(sc.T_cv)
    mav_port, video_port, bus_port = free_port(), free_port(), free_port(socket.SOCK_STREAM)
    ov: dict[str, Any] = {"mavlink.url": f"udpin:127.0.0.1:{mav_port}", "video.source": f"udp://127.0.0.1:{video_port}",
          "filter.mode": mode, "bus.listen": [f"tcp/127.0.0.1:{bus_port}"], "map.file": str(map_file),
          "camera.position": [float(x) for x in position], "camera.rpy_deg": [float(x) for x in rpy_deg]}
    ov["camera.calibration"] = str(sc.camera_path)
    if sc.extra_cameras:   # several cameras: one [[camera]] entry each, streaming to its port
        ov["camera"] = sc.service_cameras(video_port)
    if propagation:
        ov["filter.propagation"] = propagation
    if link and link != "none":
        from link.fakevehicle.netem import profile

        rate = profile(link).mavlink_down.rate_bps
        if rate:   # a telemetry radio: the service is told its capacity, as a user sets it
            ov["mavlink.link_kbit_s"] = rate / 1000.0
    ov.update(overrides or {})
    cfg = load_config(config, overrides=ov)
    svc = Service(cfg)
    state_log: list[tuple[int | None, str]] = []   # (vehicle time us, "a -> b: why") for the plot

    def log_events(events: Sequence[StateChange]) -> None:
        vnow = svc.link.vehicle_time_us() if svc.link is not None else None
        state_log.extend((vnow, str(ev)) for ev in events)

    svc.event_hooks.append(log_events)
    svc.start()
    heard: dict[str, list] = {t: [] for t in subscribe}
    listener = None
    if subscribe:
        from link.bus import Bus, BusConfig

        listener = Bus(BusConfig(mode="client", connect=[f"tcp/127.0.0.1:{bus_port}"]), cfg.service.vehicle_id)
        for topic in subscribe:
            def hear(key: str, payload: Any, _t: str = topic) -> None:
                heard[_t].append(payload)

            listener.subscribe(topic, hear)
    report = work / "vehicle.json"
    cmd = [sys.executable, "-m", "gcs.cli", "fake-vehicle", "--scenario", scenario, "--duration", str(duration),
           "--mavlink", f"udpout:127.0.0.1:{mav_port}", "--video", f"udp://127.0.0.1:{video_port}",
           "--seed", str(seed), "--report", str(report), "--vehicle-id", cfg.service.vehicle_id,
           "--bus-connect", f"tcp/127.0.0.1:{bus_port}", *vehicle_args]
    if install:
        cmd += ["--install", install]
    if link and link != "none":
        cmd += ["--link", link]
    if flavour:
        cmd += ["--flavour", flavour, "--time-rules", flavour]
    if autopilot != "ideal":
        cmd += ["--autopilot", autopilot]
    ready = work / "vehicle.ready"
    cmd += ["--ready-file", str(ready)]
    log(f"flying {scenario} for {duration:.0f} s with the {mode} filter ... "
        f"(watch it: tagnav echo --connect tcp/127.0.0.1:{bus_port} pose)")
    t0 = time.monotonic()
    out_f, err_f = open(work / "vehicle.out", "w+"), open(work / "vehicle.err", "w+")
    proc = subprocess.Popen(cmd, stdout=out_f, stderr=err_f, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    # the flight's time runs from the vehicle's take-off (its ready file): a vehicle that
    # pre-encodes its video renders the whole flight first, for up to PREPARE_TIMEOUT_S
    deadline = t0 + PREPARE_TIMEOUT_S + startup_timeout
    flying = False
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.5)
            if not flying and ready.exists():
                flying = True
                deadline = time.monotonic() + duration + startup_timeout
            if monitor is not None:
                monitor(svc)
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
            raise RuntimeError(f"fake vehicle did not finish within {deadline - t0:.0f} s:\n"
                               f"{(work / 'vehicle.err').read_text()[-2000:]}")
        status = svc.status()
        timing = dict(proc_ms=list(svc.proc_ms), pipeline_ms=list(svc.pipeline_ms), detect_ms=list(svc.detect_ms))
    finally:
        svc.stop()
        if listener is not None:
            listener.close()
        out_f.close()
        err_f.close()
    if proc.returncode != 0 or not report.is_file():
        raise RuntimeError(f"fake vehicle failed (exit {proc.returncode}):\n{(work / 'vehicle.err').read_text()[-3000:]}")
    data = json.loads(report.read_text())
    return dict(vehicle=data["summary"], trace=data["trace"], service=status, wall_s=time.monotonic() - t0,
                states=state_changes(state_log, data["trace"]),
                scenario=scenario, mode=mode, install=install, duration=duration, timing=timing, bus=heard,
                autopilot=autopilot, propagation=cfg.filter.propagation)


def state_changes(log: list[tuple[int | None, str]], trace: dict) -> list[tuple[float, str]]:
    """The service's state changes on the flight's time axis: (flight time s, "a -> b: why").
    Vehicle time maps to flight time by the estimates' pairs (``usec``, ``t``) of the trace
    (the median offset; a reboot or clock jump moves the later ones)."""
    if not trace.get("t"):
        return []
    offset_s = float(np.median(np.array(trace["usec"]) / 1e6 - np.array(trace["t"])))
    return [(vnow / 1e6 - offset_s, ev) for vnow, ev in log if vnow is not None]


def mount_note(sc, install: str | None) -> str | None:
    """One line for a scenario whose camera mount is off while the map is perfect: the filter
    is not told of the mount error, so its sigma does not cover it (docs/design/results.md)."""
    err = np.asarray(sc.mount_error, dtype=float)
    if install or not np.any(err):
        return None
    xyz_cm = ", ".join(f"{100 * x:g}" for x in np.round(err[:3], 4))
    rpy_deg = ", ".join(f"{x:g}" for x in np.round(np.degrees(err[3:]), 2))
    return (f"note: {sc.name}'s camera mount is off by [{xyz_cm}] cm and [{rpy_deg}] deg (its [mount] error_xyz, "
            "error_rpy_deg) and the filter is not told, so few estimates within 2 sigma is expected "
            "(docs/design/results.md)")


def summary_table(res: dict) -> str:
    v, s = res["vehicle"], res["service"]
    vid = s.get("video") or {}

    def f(x, fmt="{:.3f}"):
        return "n/a" if x is None else fmt.format(x)

    # The vehicle's ratio (all estimates received / frames streamed from the first estimate's
    # time of validity on) is not bounded by 1: 3 s flights have printed 104 %. A share of the
    # frames is at most 100 %.
    after_init = v.get("estimate_ratio_after_init")
    after_init = None if after_init is None else min(1.0, after_init)
    ratio = min(1.0, v.get("estimate_ratio", 0))

    rows = [
        ("scenario / filter", f"{res['scenario']} / {res['mode']}" + (f" (tags: {res['install']})" if res["install"] else "")),
        ("position RMSE (autopilot side)", f(v.get("position_rmse_m"), "{:.3f} m")),
        ("position error max", f(v.get("position_error_max_m"), "{:.3f} m")),
        ("yaw error RMS / max", f"{f(v.get('yaw_error_rms_deg'), '{:.2f}')} / {f(v.get('yaw_error_max_deg'), '{:.2f}')} deg"),
        ("estimates sent / received", f"{s['estimates_sent']} / {v.get('estimates', 0)} "
                                      f"({100 * ratio:.0f} % of {v['frames_sent']} frames)"),
        ("first estimate / frames with one after it", f"{f(v.get('first_estimate_t'), '{:.1f} s')} / "
                                                      f"{f(after_init, '{:.0%}')}"),
        ("estimate rate", f(v.get("rate_hz"), "{:.1f} Hz")),
        ("latency capture -> autopilot p50 / p95", f"{f(v.get('latency_ms_p50'), '{:.1f}')} / {f(v.get('latency_ms_p95'), '{:.1f}')} ms"),
        ("estimates within 2 / 3 sigma (all axes)", f"{f(v.get('within_2sigma'), '{:.0%}')} / "
                                                    f"{f(v.get('within_3sigma'), '{:.0%}')}"),
        ("frames decoded / dropped / corrupt", f"{vid.get('decoded', 'n/a')} / {vid.get('dropped', 'n/a')} / {vid.get('corrupt', 'n/a')}"),
        ("tags used / gated / unknown", f"{s['core']['tags_used']} / {s['core']['tags_gated']} / {s['core']['tags_unknown']}"),
        ("state after the last frame, resets", f"{s['state']}, reset_counter {s['reset_counter']}"),
    ]
    if res.get("propagation") is not None:
        rows.insert(1, ("autopilot / propagation", f"{res.get('autopilot', 'ideal')} / {res.get('propagation')}"))
    ins = v.get("ins")
    if ins and ins.get("velocity_rmse_m_s") is not None:
        rows.append(("autopilot INS velocity / position RMSE", f"{ins['velocity_rmse_m_s']:.3f} m/s / "
                                                               f"{ins['position_rmse_m']:.3f} m"))
    ap, ln = v.get("autopilot") or {}, v.get("link")
    if ap and ap.get("time_rules") != "ideal":
        rows.append((f"at the autopilot's time ({ap['time_rules']}): RMSE / wrong time",
                     f"{f(ap.get('position_rmse_m'), '{:.3f} m')} / {ap.get('wrong_time')} of {v.get('estimates', 0)}"))
    if ln:
        m = ln["mavlink"]
        rows.append((f"link {ln['profile']}: telemetry up / down", f"{m['up']['bytes_per_s_in']:.0f} / "
                     f"{m['down']['bytes_per_s_in']:.0f} B/s, lost {m['up']['lost'] + m['down']['lost']}"))
    w = max(len(r[0]) for r in rows)
    return "\n".join(f"  {k.ljust(w)}  {val}" for k, val in rows)


STATE_COLOURS = {"tracking": "C2", "coasting": "C1", "lost": "C3"}


def timeline_marks(states, faults) -> list[tuple[float, float | None, str, str]]:
    """What the error plots mark, as (t0, t1 or None for a line, label, colour): the service's
    state changes (``states``: (flight time, "a -> b: why")) and the scenario's faults."""
    marks = [(float(t), None, "→ " + ev.split(" -> ", 1)[-1].split(":", 1)[0],
              STATE_COLOURS.get(ev.split(" -> ", 1)[-1].split(":", 1)[0], "0.4")) for t, ev in states]
    if faults is not None:
        marks += [(a, b, "video dropout", "C4") for a, b in faults.video_dropouts]
        marks += [(a, b, "telemetry lost", "C5") for a, b in faults.telemetry_losses]
        marks += [(t, None, f"tag {tag} moved", "k") for t, tag, _ in faults.tag_moves]
        marks += [(t, None, f"clock jump {dt:+g} s", "k") for t, dt in faults.clock_jumps]
        marks += [(t, None, "autopilot reboot", "k") for t in faults.reboots]
    return sorted(marks, key=lambda m: m[0])


def settled_time(t: np.ndarray, sigma: np.ndarray) -> float:
    """End of the start-up: the first estimate whose largest sigma is within twice the
    flight's median (before it, the initialisation's wide sigma would set the y range)."""
    s = sigma.max(axis=1)
    return float(t[int(np.argmax(s <= 2.0 * np.median(s)))])


def plot(res: dict, path: str) -> dict:
    """Draw the flight to ``path``; returns what the error panels show (``marks``: labels of
    the state changes and faults, ``settled_s``, ``ylim_cm`` per NED axis)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from estimator.frames import map_to_ned
    from link.fakevehicle.scenario import load_scenario

    tr = res["trace"]
    if not tr["t"]:
        return dict(marks=[], settled_s=None, ylim_cm=[])
    t = np.array(tr["t"])
    est, truth, sig = np.array(tr["est"]), np.array(tr["truth"]), np.array(tr["sigma"])
    sc = load_scenario(res["scenario"])
    R_nm = map_to_ned()[:3, :3]
    fig = plt.figure(figsize=(12, 6.5))
    ax = fig.add_subplot(1, 2, 1)
    # top view in the map frame (x east along the wall, y toward the wall)
    e_map, t_map = est @ R_nm, truth @ R_nm
    ax.plot(t_map[:, 0], t_map[:, 1], "k-", lw=1.5, label="truth")
    ax.plot(e_map[:, 0], e_map[:, 1], "C1.", ms=2, label="estimate (sent to the autopilot)")
    for tag in sc.tagmap.tags.values():
        c = tag.corners_map()
        ax.plot(c[[0, 1], 0], c[[0, 1], 1], "C0-", lw=4)
        ax.annotate(f"tag {tag.id}", (float(tag.T_it[0, 3]), float(tag.T_it[1, 3])), textcoords="offset points", xytext=(0, 6), ha="center")
    ax.set_xlabel("map x [m]")
    ax.set_ylabel("map y [m]")
    ax.set_aspect("equal")
    ax.set_title(f"{res['scenario']} top view")
    ax.legend(loc="center", fontsize=8)  # the middle of the view is empty (between wall and path)
    t_settled = settled_time(t, sig)
    settled = t >= t_settled
    marks = timeline_marks(res.get("states") or [], sc.faults)
    ylims = []
    for k, name in enumerate("NED"):
        a = fig.add_subplot(3, 2, 2 * (k + 1))
        e = (est[:, k] - truth[:, k]) * 100
        a.plot(t, e, "C1", lw=1, label="error")
        a.fill_between(t, -200 * sig[:, k], 200 * sig[:, k], color="C0", alpha=0.25, label="±2σ sent")
        if t_settled > t[0]:   # the y range is the settled part's: the start-up's wide sigma is cut off
            a.axvspan(t[0], t_settled, color="0.88", zorder=0, label="start-up (y range set after it)")
        lim = 1.2 * max(float(np.abs(e[settled]).max()), float(np.percentile(200 * sig[settled, k], 95)), 0.5)
        a.set_ylim(-lim, lim)
        ylims.append((-lim, lim))
        for t0, t1, _label, colour in marks:
            if t1 is None:
                a.axvline(t0, color=colour, ls="--", lw=0.8)
            else:
                a.axvspan(t0, t1, color=colour, alpha=0.15, lw=0)
        if k == 0:   # labels once, along the top panel's lines; marks close together share one
            groups: list[list] = []
            for t0, _, label, colour in marks:
                if groups and t0 - groups[-1][0] < 0.02 * max(t[-1] - t[0], 1.0):
                    groups[-1][1].append(label)
                else:
                    groups.append([t0, [label], colour])
            for t0, labels, colour in groups:
                a.annotate(", ".join(dict.fromkeys(labels)), (t0, 0.97), xycoords=("data", "axes fraction"), rotation=90,
                           fontsize=6, va="top", ha="right", color=colour)
        a.set_ylabel(f"{name} error [cm]")
        if k == 0:
            a.set_title(f"errors as the autopilot saw them ({res['mode']})")
            handles, names = a.get_legend_handles_labels()
    a.set_xlabel("flight time [s]")
    a.legend(handles, names, loc="upper center", bbox_to_anchor=(0.5, -0.45), ncol=3, fontsize=7, frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return dict(marks=[m[2] for m in marks], settled_s=t_settled, ylim_cm=ylims)


def demo_overrides(args) -> dict | None:
    """The service's config overrides of ``tagnav demo``'s ``--record`` and ``--map``."""
    ov = {}
    if args.record:
        ov["service.record"] = str(Path(args.record).resolve())
    if args.map:
        if not Path(args.map).is_file():
            raise ValueError(f"--map: no such file {args.map}")
        ov["map.file"] = str(Path(args.map).resolve())
    return ov or None


def run(args) -> int:
    import logging

    from gcs.cli import EXIT_FAILURE, EXIT_START, EXIT_USAGE, describe_os_error, error
    from link.bus import BusError
    from link.mavlink import MavlinkError

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.survey:
        from gcs.survey_demo import run_demo

        return run_demo(args, fly)
    try:
        res = fly(args.scenario, args.duration, args.mode, args.install, args.config, args.seed,
                  link=args.link, flavour=args.flavour, autopilot=args.autopilot, propagation=args.propagation,
                  vehicle_args=("--preencode",) if args.preencode else (),
                  overrides=demo_overrides(args))
    except ValueError as exc:        # a scenario, install level or config that does not load
        return error(str(exc), EXIT_USAGE)
    except OSError as exc:           # a port or device the service cannot open
        return error(f"cannot start: {describe_os_error(exc)}", EXIT_START)
    except (BusError, MavlinkError) as exc:
        return error(f"cannot start: {exc}", EXIT_START)
    except RuntimeError as exc:      # the flight itself failed (the fake vehicle's stderr follows)
        return error(str(exc), EXIT_FAILURE)
    print(f"\nTagNav demo: {res['scenario']}, {res['duration']:g} s, filter {res['mode']}\n")
    print(summary_table(res))
    from link.fakevehicle.scenario import load_scenario

    note = mount_note(load_scenario(res["scenario"]), res["install"])
    if note:
        print(f"\n  {note}")
    if args.plot:
        plot(res, args.plot)
        print(f"\n  flight plot: {args.plot}")
    if args.record:
        print(f"  recording: {args.record} (tagnav replay {args.record})")
    if args.json_out:
        keys = dict(res)
        keys.pop("trace")
        keys.pop("timing")
        keys.pop("bus")
        Path(args.json_out).write_text(json.dumps(keys, indent=1, default=str))
        print(f"  summary JSON: {args.json_out}")
    return 0

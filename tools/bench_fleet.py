"""Benchmark a fleet on one ground station: N vehicles, N services, a Zenoh router, a fleet subscriber.

    python tools/bench_fleet.py --vehicles 8 --duration 30 [--resolution 856x480] [--scenario sls]

The vehicles' video is rendered and encoded once, before the clock starts (their own rendering
does not count): each vehicle is a process of its own that replays the recorded H.264 datagrams
at their capture times and runs the fake autopilot (MAVLink telemetry from the ground truth,
interpolated in a 1 kHz table computed with the frames; its own system id and ports) in real time. Each vehicle has its own service (``tagnav run``, one
process per vehicle as ``configs/tagnav@.service`` deploys it, with ``OPENCV_FOR_THREADS_NUM=1``
as the unit sets it), connected as a Zenoh client to one router (``tagnav router``); a fleet
subscriber in client mode reads every vehicle's pose on ``tagnav/v1/*/pose``.

Per vehicle it prints the service process's CPU (CPU time / wall time over the steady part of
the flight, after the first 5 s), the vehicle process's CPU (the replay and its fake autopilot:
load on the same cores, not counted per vehicle), the position RMSE and the estimate rate as the vehicle's
autopilot saw them, the end-to-end latency capture -> autopilot (p50/p95, vehicle clock) and
capture -> fleet subscriber (p95, through the router), and the poses the subscriber got; the
last line is ``fleet: N vehicles, X % CPU per vehicle, worst RMSE Y m, worst p95 Z ms`` (the
worse of the two latencies). Targets on a 2-core machine: 8 vehicles at <= 15 % CPU each
(856x480, 30 fps) and <= 50 ms worst p95. The load average before and after is printed: other
work on the machine shows in the latencies.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import pickle
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BASE_S = 3.0          # vehicle clock at the first frame: the vehicle process is up well before
SETTLE_S = 5.0        # CPU is measured from this long after the first frame
TRUTH_DT = 1e-3       # step of the truth table the vehicles interpolate


def free_port(kind=socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ------------------------------------------------------------------ pre-encoded flight
class _Capture:
    """Stands in for the streamer's socket: keeps each frame's datagrams."""

    def __init__(self):
        self.frames: list[list[bytes]] = []

    def sendto(self, data, _addr) -> int:
        self.frames[-1].append(bytes(data))
        return len(data)


def encode_flight(scenario: str, duration: float, seed: int, out: Path) -> dict:
    """Render and encode the flight once, as the fake vehicle would stream it with its first frame
    at vehicle time BASE_S; writes [(flight time, [datagrams])] to ``out``."""
    from link.fakevehicle.scenario import load_scenario
    from link.fakevehicle.vehicle import FakeVehicle, VehicleOptions

    sc = load_scenario(scenario)
    fv = FakeVehicle(sc, VehicleOptions(seed=seed, duration=duration))
    fv._video_url = fv.opt.video_url
    cap: Any = _Capture()   # a socket's sendto, recorded
    streamer = fv._new_streamer(cap)
    period = 1.0 / sc.rate_hz
    frames = []
    t0 = time.perf_counter()
    for k in range(int(duration / period) + 1):
        t = k * period
        cap.frames.append([])
        renderer = [r for (tm, r) in fv._renderers if tm <= t][-1]
        streamer.send(renderer.render(fv.truth(t)["T_vi"]), int(round((BASE_S + t) * 1e6)))
        frames.append((t, cap.frames[-1]))
    streamer.close()   # what the encoder flushes goes with the last frame
    # the truth at 1 kHz, for the vehicles to interpolate: the scenario's trajectory costs a
    # vehicle ~10 % of a core at the autopilot's 150 messages/s, and the interpolation error
    # (< 1e-6 m, < 1e-6 rad) is far below what is measured
    ts = np.arange(0.0, duration + 2 * TRUTH_DT, TRUTH_DT)
    rows = []
    for t in ts:
        tr = fv.truth(t)
        rows.append(np.concatenate([tr["position_ned"], tr["velocity_ned"], tr["rpy"], tr["rates"], tr["v_body"]]))
    table = np.array(rows)
    table[:, 6:9] = np.unwrap(table[:, 6:9], axis=0)
    with open(out, "wb") as f:
        pickle.dump(dict(frames=frames, truth=table), f)
    return dict(frames=len(frames), seconds=time.perf_counter() - t0,
                megabytes=sum(len(d) for _, ds in frames for d in ds) / 1e6)


def _replay_vehicle_class():
    from link.fakevehicle.vehicle import FakeVehicle

    class ReplayVehicle(FakeVehicle):
        """A fake vehicle whose camera sends pre-encoded datagrams at their capture times, with
        its autopilot on ``system_id``; its first frame is at vehicle time BASE_S."""

        def __init__(self, scenario, options, frames, system_id: int, truth_table=None):
            super().__init__(scenario, options)
            self.replay_frames = frames
            self.system_id = int(system_id)
            self._ready = threading.Event()
            self._truth_table = truth_table

        def truth(self, t: float) -> dict:
            """The flight's truth, interpolated in the table (no T_vi: the frames are rendered)."""
            tab = self._truth_table
            if tab is None:
                return super().truth(t)
            t = float(np.clip(t, 0.0, self.duration))
            i = min(int(t / TRUTH_DT), len(tab) - 2)
            f = t / TRUTH_DT - i
            row = tab[i] * (1.0 - f) + tab[i + 1] * f
            rpy = (row[6:9] + np.pi) % (2 * np.pi) - np.pi
            return dict(t=t, T_vi=None, position_ned=row[0:3], velocity_ned=row[3:6], rpy=rpy, rates=row[9:12],
                        v_body=row[12:15])

        def start(self) -> None:
            import link.fakevehicle.autopilot as ap

            base, sid = ap.FakeAutopilot, self.system_id

            class Pinned(ap.FakeAutopilot):
                def __init__(self, *a, **k):
                    k["system_id"] = sid
                    super().__init__(*a, **k)

            self._boot = time.monotonic()
            # flight time is negative until the first frame: not a reboot's silence (the radio stays up)
            self._silent_until = -math.inf
            module: Any = ap   # the vehicle builds its autopilot by this name: patched for the start
            module.FakeAutopilot = Pinned
            try:
                super().start()
            finally:
                module.FakeAutopilot = base
            if time.monotonic() > self._boot + BASE_S - 0.2:
                raise RuntimeError(f"vehicle start took more than {BASE_S - 0.2:.1f} s")
            self._t0 = self._boot + BASE_S    # the recorded frames' clock
            self._ready.set()

        def _camera_loop(self) -> None:
            self._ready.wait()
            from link.fakevehicle.vehicle import _url_target

            target = _url_target(self.opt.video_url, "video")
            for t, datagrams in self.replay_frames:
                if self._stop.is_set() or t > self.duration:
                    break
                delay = self._t0 + t - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                for d in datagrams:
                    try:
                        self._video_sock.sendto(d, target)
                    except OSError:
                        pass
                self.frames_sent += 1
                with self._lock:
                    self.frame_times.append(t)

    return ReplayVehicle


def vehicle_main(spec_file: str) -> int:
    """One vehicle process (``--vehicle-process SPEC``): fly, then write the summary and trace."""
    import logging

    from link.fakevehicle.scenario import load_scenario
    from link.fakevehicle.vehicle import VehicleOptions

    logging.basicConfig(level=logging.WARNING)
    spec = json.loads(Path(spec_file).read_text())
    with open(spec["frames"], "rb") as f:
        flight = pickle.load(f)
    sc = load_scenario(spec["scenario"])
    opts = VehicleOptions(mavlink_url=spec["mavlink"], video_url=spec["video"], seed=spec["seed"],
                          duration=spec["duration"], vehicle_id=spec["vehicle_id"])
    fv = _replay_vehicle_class()(sc, opts, flight["frames"], spec["system_id"], flight["truth"])
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    fv.start()
    while not stop.is_set() and not fv.wait(timeout=0.2):
        pass
    time.sleep(0.3)   # the last estimates in flight
    fv.stop()
    fv.write_report(spec["report"])
    return 0


# ------------------------------------------------------------------ services
def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML for {v!r}")


def service_config(path: Path, scenario: str, vehicle_id: str, system_id: int, mav_port: int, video_port: int,
                   router: str, work: Path, extra: dict | None = None) -> Path:
    """A service config for one vehicle: default.toml with its ports, system id and the router."""
    from estimator.frames import mount_parameters
    from estimator.tagmap import tagmap_to_toml
    from link.fakevehicle.scenario import load_scenario

    sc = load_scenario(scenario)
    map_file = work / "map.toml"
    if not map_file.exists():
        map_file.write_text(tagmap_to_toml(sc.tagmap))
    position, rpy_deg = mount_parameters(sc.T_cv)
    cfg = tomllib.loads((ROOT / "configs" / "default.toml").read_text())
    cfg["service"]["vehicle_id"] = vehicle_id
    cfg["mavlink"].update(url=f"udpin:127.0.0.1:{mav_port}", vehicle_system_id=system_id)
    cfg["video"]["source"] = f"udp://127.0.0.1:{video_port}"
    cfg["camera"].update(calibration=str(sc.camera_path), position=[float(x) for x in position],
                         rpy_deg=[float(x) for x in rpy_deg])
    cfg["map"]["file"] = str(map_file)
    cfg["bus"].update(mode="client", connect=[router], listen=[])
    for dotted, value in (extra or {}).items():
        sect, key = dotted.split(".", 1)
        cfg.setdefault(sect, {})[key] = value
    path.write_text("".join(f"[{s}]\n" + "".join(f"{k} = {_toml_value(v)}\n" for k, v in body.items()) + "\n"
                            for s, body in cfg.items()))
    return path


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process (its threads included), seconds."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def load_average() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def _not_sent(log_file: Path) -> str:
    """Estimates the service did not send as too old (its final status, logged at exit)."""
    for line in reversed(log_file.read_text(errors="replace").splitlines()):
        if "final status" in line:
            try:
                status = json.loads(line.split("final status: ", 1)[1])
            except ValueError:
                break
            return str(status.get("estimates_not_sent", {}).get("too_old", "?"))
    return "?"


# ------------------------------------------------------------------ the bench
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=8)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--resolution", default="856x480")
    ap.add_argument("--scenario", default="sls", help="sls, 3dc, sll (at 856x480) or a scenario TOML file")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                    help="a service config key for every vehicle, e.g. audit.enabled=false (repeatable)")
    ap.add_argument("--keep", action="store_true", help="keep the work directory (configs, logs, reports)")
    ap.add_argument("--vehicle-process", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.vehicle_process:
        return vehicle_main(args.vehicle_process)
    if not 1 <= args.vehicles <= 200:
        ap.error(f"--vehicles {args.vehicles}: expected 1..200")
    extra = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep or "." not in key:
            ap.error(f"--set {item!r}: expected SECTION.KEY=JSON, e.g. audit.enabled=false")
        extra[key] = json.loads(value)
    work = Path(tempfile.mkdtemp(prefix="tagnav-fleet-"))
    w, h = (int(x) for x in args.resolution.lower().split("x"))
    scenario = args.scenario
    if (w, h) != (856, 480):
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from bench_service import scenario_at

        scenario = scenario_at(w, h, work)
    load_before = load_average()
    frames_file = work / "flight.pkl"
    print(f"encoding the flight once ({args.scenario}, {w}x{h}, {args.duration:.0f} s) ...", file=sys.stderr)
    enc = encode_flight(scenario, args.duration, args.seed, frames_file)
    print(f"  {enc['frames']} frames, {enc['megabytes']:.1f} MB in {enc['seconds']:.1f} s", file=sys.stderr)

    from link.bus import Bus, BusConfig

    router_port = free_port(socket.SOCK_STREAM)
    router = f"tcp/127.0.0.1:{router_port}"
    env = dict(os.environ, PYTHONUNBUFFERED="1", OPENCV_FOR_THREADS_NUM="1")
    procs: list[subprocess.Popen] = []
    logs = []

    def spawn(cmd, name):
        out = open(work / f"{name}.log", "w")
        logs.append(out)
        p = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
        procs.append(p)
        return p

    router_proc = spawn([sys.executable, "-m", "gcs.cli", "router", "--listen", router], "router")
    ids = [f"drone{k + 1}" for k in range(args.vehicles)]
    heard: dict[str, list[tuple[float, int, bool]]] = {v: [] for v in ids}
    alive: set[str] = set()
    sub = None
    try:
        deadline = time.monotonic() + 20
        while sub is None:
            try:
                sub = Bus(BusConfig(mode="client", connect=[router]), "fleet")
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.3)
        def on_pose(key: str, p: dict | bytes) -> None:
            if isinstance(p, dict):   # a JSON topic
                heard.get(key.split("/")[2], []).append((time.monotonic(), int(p["time_us"]), bool(p.get("sent"))))

        sub.subscribe("tagnav/v1/*/pose", on_pose)
        sub.watch_liveliness("tagnav/v1/*/alive/service", lambda key, up: (alive.add if up else alive.discard)(
            key.split("/")[2]))
        services = {}
        ports = {}
        for k, vid in enumerate(ids):
            ports[vid] = (free_port(), free_port())
            cfg = service_config(work / f"{vid}.toml", scenario, vid, k + 2, *ports[vid], router, work, extra)
            services[vid] = spawn([sys.executable, "-m", "gcs.cli", "run", "--config", str(cfg)], f"service-{vid}")
        deadline = time.monotonic() + 30 + 3 * args.vehicles
        while len(alive) < len(ids):
            if time.monotonic() > deadline or any(p.poll() is not None for p in services.values()):
                raise RuntimeError(f"services up: {sorted(alive)} of {ids}; logs in {work}")
            time.sleep(0.2)
        vehicles = {}
        for k, vid in enumerate(ids):
            spec = dict(frames=str(frames_file), scenario=scenario, mavlink=f"udpout:127.0.0.1:{ports[vid][0]}",
                        video=f"udp://127.0.0.1:{ports[vid][1]}", seed=args.seed, duration=args.duration,
                        vehicle_id=vid, system_id=k + 2, report=str(work / f"{vid}.json"))
            (work / f"{vid}.spec.json").write_text(json.dumps(spec))
            vehicles[vid] = spawn([sys.executable, str(Path(__file__).resolve()), "--vehicle-process",
                                   str(work / f"{vid}.spec.json")], f"vehicle-{vid}")
        t_start = time.monotonic()
        print(f"flying {args.vehicles} vehicles for {args.duration:.0f} s ...", file=sys.stderr)
        t_first = t_start + BASE_S + 1.0     # vehicles take ~1 s to start, then BASE_S to the first frame
        cpu0 = cpu1 = None
        end = t_first + args.duration + 60
        while any(p.poll() is None for p in vehicles.values()):
            now = time.monotonic()
            if cpu0 is None and now >= t_first + SETTLE_S:
                cpu0 = (now, {v: cpu_seconds(p.pid) for v, p in services.items()},
                        {v: cpu_seconds(p.pid) for v, p in vehicles.items()})
            if cpu0 is not None and now <= t_first + args.duration - 1.0:
                cpu1 = (now, {v: cpu_seconds(p.pid) for v, p in services.items()},
                        {v: cpu_seconds(p.pid) for v, p in vehicles.items()})
            if now > end:
                raise RuntimeError(f"vehicles did not finish; logs in {work}")
            time.sleep(0.25)
        load_after = load_average()
        router_cpu = cpu_seconds(router_proc.pid)
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
        if sub is not None:
            sub.close()
        for f in logs:
            f.close()
    if cpu0 is None or cpu1 is None or cpu1[0] - cpu0[0] < 1.0:
        print(f"flight too short for a CPU window (--duration > {SETTLE_S + 2:.0f} s)", file=sys.stderr)
        return 1
    rows = []
    for vid in ids:
        rep = work / f"{vid}.json"
        if not rep.is_file():
            print(f"{vid}: no report (log: {work / f'vehicle-{vid}.log'})", file=sys.stderr)
            return 1
        data = json.loads(rep.read_text())
        s = data["summary"]
        boot = s["clock"]["boot_monotonic_s"]
        bus_lat = [(t_arr - boot - tu * 1e-6) * 1e3 for (t_arr, tu, sent) in heard[vid] if sent]
        rows.append(dict(vid=vid, cpu=100 * (cpu1[1][vid] - cpu0[1][vid]) / (cpu1[0] - cpu0[0]),
                         vcpu=100 * (cpu1[2][vid] - cpu0[2][vid]) / (cpu1[0] - cpu0[0]),
                         not_sent=_not_sent(work / f"service-{vid}.log"),
                         rmse=s.get("position_rmse_m", float("nan")), rate=s.get("rate_hz", 0.0),
                         est=s.get("estimates", 0), frames=s["frames_sent"],
                         p50=s.get("latency_ms_p50", float("nan")), p95=s.get("latency_ms_p95", float("nan")),
                         bus_n=len(heard[vid]), bus95=float(np.percentile(bus_lat, 95)) if bus_lat else float("nan")))
    window = cpu1[0] - cpu0[0]
    print(f"\nfleet benchmark: {args.vehicles} vehicles, {args.scenario} {w}x{h}, {args.duration:.0f} s, one service "
          f"process each, router + fleet subscriber; CPU over {window:.0f} s; load average {load_before} before, "
          f"{load_after} after ({os.cpu_count()} cores)\n")
    print(f"{'vehicle':>8} {'sysid':>5} {'CPU %':>6} {'frames':>6} {'estim.':>6} {'est/s':>6} {'RMSE m':>7} "
          f"{'e2e ms p50/p95':>14} {'bus poses':>9} {'bus p95 ms':>10} {'too old':>7} {'vehicle CPU %':>13}")
    for k, r in enumerate(rows):
        print(f"{r['vid']:>8} {k + 2:5d} {r['cpu']:6.1f} {r['frames']:6d} {r['est']:6d} {r['rate']:6.1f} "
              f"{r['rmse']:7.4f} {r['p50']:6.1f}/{r['p95']:<7.1f} {r['bus_n']:9d} {r['bus95']:10.1f} "
              f"{r['not_sent']:>7} {r['vcpu']:13.1f}")
    print(f"\nrouter CPU: {100 * router_cpu / max(1e-9, time.monotonic() - t_start):.1f} % over the run")
    cpu = float(np.mean([r["cpu"] for r in rows]))
    worst_rmse = max(r["rmse"] for r in rows)
    worst95 = max(max(r["p95"], r["bus95"]) for r in rows)
    if args.keep:
        (work / "fleet-poses.json").write_text(json.dumps(heard))
        print(f"work directory: {work}")
    print(f"fleet: {args.vehicles} vehicles, {cpu:.1f} % CPU per vehicle, worst RMSE {worst_rmse:.4f} m, "
          f"worst p95 {worst95:.1f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

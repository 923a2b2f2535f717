"""What ``tagnav sitl`` does the same whatever the autopilot (gcs/sitl.py for ArduPilot,
gcs/sitl_px4.py for PX4): ``tagnav run`` as a subprocess, its status and poses from the bus,
the flown pattern, and the small waits between."""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import IO, Callable

import numpy as np

from gcs.sitl_config import _parse_value


def latest(status: list, *keys):
    """The newest value at ``keys`` in the service's statuses (None: none has it)."""
    for s in reversed(status):
        v = s
        for k in keys:
            v = v.get(k) if isinstance(v, dict) else None
        if v is not None:
            return v
    return None


def wait_until(pred, timeout: float, what: str, *procs) -> None:
    """Wait for ``pred()`` up to ``timeout`` s; RuntimeError(what) on the timeout or when one of
    ``procs`` (anything with ``alive()``) has exited."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        for p in procs:
            if not p.alive():
                raise RuntimeError(f"{what}: {type(p).__name__} exited")
        time.sleep(0.2)
    raise RuntimeError(what)


class TagnavRun:
    """``tagnav run`` as a subprocess (its own process: the renderer here does not share its GIL)."""

    def __init__(self, config: Path, work: Path):
        self.config = config
        self.log_path = work / "tagnav.log"
        self.state_path = work / "tagnav-state.json"   # reset_counter across a restart
        self.proc: subprocess.Popen | None = None
        self._log: IO[str] | None = None

    def start(self) -> None:
        self._log = open(self.log_path, "a")
        self.proc = subprocess.Popen([sys.executable, "-m", "gcs.cli", "run", "--config", str(self.config),
                                      "--state", str(self.state_path)],
                                     stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True)

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self) -> dict | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if self._log is not None:
            self._log.close()
        for line in reversed(self.log_path.read_text(errors="replace").splitlines()):
            if "final status: " in line:
                try:
                    return json.loads(line.split("final status: ", 1)[1])
                except ValueError:
                    return None
        return None

    def restart(self) -> dict:
        """Stop it as systemd's restart does (SIGINT, wait for the exit), start it again; the
        wall-clock times (s) of the signal, the exit and the new process's start."""
        t_signal = time.time()
        self.stop()
        t_exited = time.time()
        self.start()
        return dict(signal=t_signal, exited=t_exited, spawned=time.time())


def pairs(items: list, what: str) -> dict:
    """``NAME=VALUE`` items (``--param``, ``--set``) as a dict, each value read as TOML."""
    out = {}
    for it in items:
        if "=" not in it:
            raise ValueError(f"{what} {it!r}: expected NAME=VALUE")
        k, v = it.split("=", 1)
        out[k.strip()] = _parse_value(v.strip())
    return out


class ServiceWatch:
    """The service's bus, seen as a consumer: its statuses and its poses (those it marked
    sent, on the SITL's clock: the autopilot may route none of its VISION_POSITION_ESTIMATEs
    back). Connects once the service's listener is up (a few seconds after its start)."""

    def __init__(self, bus_port: int, vehicle_id: str, link, tagnav: "TagnavRun", timeout: float = 30.0):
        from link.bus import Bus, BusConfig

        self.status: list[dict] = []
        self.poses: list[tuple] = []
        t_end = time.monotonic() + timeout
        bus = None
        while bus is None:
            try:
                bus = Bus(BusConfig(mode="client", connect=[f"tcp/127.0.0.1:{bus_port}"]), vehicle_id)
            except Exception:
                if time.monotonic() > t_end or not tagnav.alive():
                    raise
                time.sleep(1.0)
        self.bus = bus
        bus.subscribe("status", lambda key, p: self.status.append(p) if isinstance(p, dict) else None)

        def on_pose(key, payload):
            if isinstance(payload, dict) and payload.get("sent"):
                c = np.asarray(payload["covariance_ned"], dtype=float)
                sig = np.sqrt(np.clip(np.diag(c)[:3], 0, None)) if c.shape == (6, 6) else [math.nan] * 3
                self.poses.append((payload["time_us"] * 1e-6, link.boot_now(), *payload["position_ned"],
                                   *payload["rpy_ned"], *sig, payload["reset_counter"]))

        bus.subscribe("pose", on_pose)

    def close(self) -> None:
        self.bus.close()


def fly_pattern(link, pat, yaw_ned: float, pattern_s: float, speed: float | None, commanded: list,
                restart_at: float | None = None, restart: Callable[[], None] | None = None) -> None:
    """Fly the pattern: its whole kinematic target (position, velocity, and in a pass the
    acceleration) at 20 Hz in a pass, 10 Hz in the figure; ``restart()`` beside it at
    ``restart_at`` s (the targets go on at their rate while the old run stops)."""
    h0 = time.monotonic()
    restarter: threading.Thread | None = None
    while (t := time.monotonic() - h0) <= pattern_s:
        p, v, acc = pat.state(t)
        link.goto_ned(p, v, yaw_ned, acc if speed else None)
        commanded.append((link.boot_now(), *p))
        if restart is not None and restart_at is not None and restarter is None and t >= restart_at:
            restarter = threading.Thread(target=restart, name="tagnav-restart", daemon=True)
            restarter.start()
        time.sleep(0.05 if speed else 0.1)
    if restarter is not None:
        restarter.join(30)


def arm_in(link, mode: str, tagnav: "TagnavRun", timeout: float = 90.0) -> None:
    """Set ``mode`` and arm, every 2.5 s until armed (the autopilot's pre-flight checks may hold
    the first tries); RuntimeError with its last texts if it does not arm in ``timeout`` s."""
    t_end = time.monotonic() + timeout
    while not link.armed() and time.monotonic() < t_end:
        link.set_mode(mode)
        time.sleep(0.5)
        link.arm()
        time.sleep(2.0)
        if not tagnav.alive():
            code = None if tagnav.proc is None else tagnav.proc.returncode
            raise RuntimeError(f"tagnav run exited ({code}); its log: {tagnav.log_path}")
    if not link.armed():
        raise RuntimeError(f"the vehicle did not arm in {timeout:.0f} s: " + "; ".join(link.texts()[-8:]))


def pattern_and_hold(link, camera_sim, tagnav: "TagnavRun", pat, yaw_ned: float, pattern_s: float,
                     speed: float | None, commanded: list, marks: dict, result: dict, video_gap=None,
                     restart_at: float | None = None, log=print) -> None:
    """The mission's middle, whatever the autopilot: the pattern (with the camera paused for
    ``video_gap`` = (at s, length s) into it, ``tagnav run`` restarted ``restart_at`` s into it),
    then 5 s holding its end. Sets marks ``pattern``, ``hold`` (``gap``, ``restart``)."""
    marks["pattern"] = link.boot_now()
    log(f"pattern {pattern_s:.0f} s from {np.round(pat.at(0.0)[0], 2).tolist()} (NED)")
    if video_gap is not None:
        b0 = marks["pattern"] + video_gap[0]
        marks["gap"] = (b0, b0 + video_gap[1])
        camera_sim.paused.append(marks["gap"])

    def restart() -> None:
        wall_to_boot = (link.boot_now() or math.nan) - time.time()
        walls = tagnav.restart()
        marks["restart"] = link.boot_now()
        result["restart"] = dict(wall_to_boot_s=wall_to_boot, **{k: v + wall_to_boot for k, v in walls.items()})
        log("tagnav run restarted")

    fly_pattern(link, pat, yaw_ned, pattern_s, speed, commanded, restart_at, restart)
    marks["hold"] = link.boot_now()
    hold_at(link, pat.at(pattern_s)[0], yaw_ned, 5.0, commanded)


def wait_landed(link, marks: dict, result: dict, timeout: float = 40.0) -> None:
    """Until the vehicle disarms (landed) or ``timeout`` s; sets ``result['landed']``, marks ``end``."""
    t_end = time.monotonic() + timeout
    while link.armed() and time.monotonic() < t_end:
        time.sleep(0.5)
    result["landed"] = not link.armed()
    marks["end"] = link.boot_now()


def wind_down(camera_sim, tagnav: "TagnavRun", watch, link, sitl, marks: dict) -> dict | None:
    """After the flight, in this order: the camera, ``tagnav run`` (its final status, returned)
    and the bus watch stop; then up to 3 s for the SITL's log to reach the landing (``marks['end']``:
    its exact truth is written 0.1-2 s late), while the SITL (``sitl.alive()``) runs."""
    if camera_sim is not None:
        camera_sim.stop()
    final = tagnav.stop()
    if watch is not None:
        watch.close()
    t_log = time.monotonic() + 3.0
    while ("end" in marks and sitl.alive() and time.monotonic() < t_log
           and (link.truth.exact_until() or 0.0) < marks["end"]):
        time.sleep(0.1)
    return final


def score(result: dict, link, camera_sim, commanded: list, marks: dict, tagnav: "TagnavRun", watch,
          final: dict | None, work: Path) -> dict:
    """The flight's result: TagNav's estimates (routed back by the autopilot, else the bus's
    poses), the scoring of gcs/sitl_report.py, the restart's timeline, ``series.json``."""
    from gcs.sitl_report import analyse, restart_timeline

    status = watch.status if watch is not None else []
    poses = watch.poses if watch is not None else []
    result["marks"] = marks
    result["sitl_clock_rate"] = link.clock.rate()
    result["tagnav_final_status"] = final
    result["status_last"] = status[-1] if status else None
    if not link.rec.vision and poses:
        link.rec.vision.extend(poses)
        result["tagnav_estimates_from"] = "bus pose (the autopilot routed no VISION_POSITION_ESTIMATE)"
    else:
        result["tagnav_estimates_from"] = "VISION_POSITION_ESTIMATE routed by the autopilot"
    result.update(analyse(link, camera_sim, np.array(commanded, dtype=float).reshape(-1, 4), marks))
    if "restart" in result:
        result["restart"]["timeline"] = restart_timeline(tagnav.log_path.read_text(errors="replace").splitlines(),
                                                         result["restart"], link.rec.vision)
    if result.get("series"):
        (work / "series.json").write_text(json.dumps(result["series"]))
    return result


def hold_at(link, p, yaw_ned: float, seconds: float, commanded: list | None = None) -> None:
    """Hold position ``p`` (NED) for ``seconds``, its target sent at 10 Hz."""
    for _ in range(int(round(seconds * 10))):
        link.goto_ned(p, yaw_rad=yaw_ned)
        if commanded is not None:
            commanded.append((link.boot_now(), *p))
        time.sleep(0.1)

"""``tagnav run`` stopped and restarted: a signal that stops it whenever it lands, and, against
the fake vehicle (real UDP video and MAVLink, two processes one after the other, the autopilot
side counting what it is sent), a restart in flight.

ArduPilot takes a change of ``reset_counter`` as a position reset (AP_VisualOdom_Backend
``get_reset_timestamp_ms`` -> NavEKF3_core ``writeExtNavData`` ``posReset`` -> ``ResetPositionNE``):
a restarted service that counted from 0 again after its predecessor had re-initialised would
reset the autopilot's position on its first estimate. With ``--state`` the count carries over.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from estimator.frames import mount_parameters
from estimator.tagmap import tagmap_to_toml
from link.fakevehicle.scenario import load_scenario
from tests.helpers import free_port

FLIGHT_S = 16.0


def _service_toml(work: Path, mav_port: int, video_port: int, bus_port: int) -> Path:
    sc = load_scenario("sls")
    (work / "map.toml").write_text(tagmap_to_toml(sc.tagmap))
    position, rpy_deg = mount_parameters(sc.T_cv)
    cfg = work / "svc.toml"
    cfg.write_text(f'[mavlink]\nurl = "udpin:127.0.0.1:{mav_port}"\n'
                   f'[video]\nsource = "udp://127.0.0.1:{video_port}"\n'
                   f'[bus]\nlisten = ["tcp/127.0.0.1:{bus_port}"]\n'
                   f'[map]\nfile = "{work / "map.toml"}"\n'
                   f'[camera]\ncalibration = "{sc.camera_path.resolve()}"\n'
                   f'position = {[float(x) for x in position]}\nrpy_deg = {[float(x) for x in rpy_deg]}\n')
    return cfg


def _run(cfg: Path, state: Path, log: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "gcs.cli", "run", "--config", str(cfg), "--state", str(state)],
                            stdout=open(log, "w"), stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))


def _wait_for_line(log: Path, text: str, proc: subprocess.Popen, timeout: float) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if text in log.read_text(errors="replace"):
            return
        assert proc.poll() is None, f"tagnav run exited ({proc.returncode}):\n{log.read_text()[-2000:]}"
        time.sleep(0.1)
    raise AssertionError(f"no {text!r} in {timeout:.0f} s:\n{log.read_text()[-2000:]}")


def _stop(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            return proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return proc.returncode


def test_a_restart_keeps_the_reset_counter_its_predecessor_left(tmp_path):
    mav_port, video_port, bus_port = free_port(), free_port(), free_port()
    cfg = _service_toml(tmp_path, mav_port, video_port, bus_port)
    state = tmp_path / "state.json"
    state.write_text(json.dumps(dict(reset_counter=2)))   # a run that re-initialised twice
    report, ready = tmp_path / "vehicle.json", tmp_path / "vehicle.ready"
    first, second = tmp_path / "first.log", tmp_path / "second.log"
    svc = _run(cfg, state, first)
    vehicle = None
    try:
        _wait_for_line(first, "service started", svc, 60)
        vehicle = subprocess.Popen(
            [sys.executable, "-m", "gcs.cli", "fake-vehicle", "--scenario", "sls", "--duration", str(FLIGHT_S),
             "--mavlink", f"udpout:127.0.0.1:{mav_port}", "--video", f"udp://127.0.0.1:{video_port}",
             "--autopilot", "gps-denied", "--report", str(report), "--ready-file", str(ready)],
            stdout=subprocess.DEVNULL, stderr=open(tmp_path / "vehicle.err", "w"))
        _wait_for_line(first, "initialised from", svc, 60)
        time.sleep(3.0)
        assert _stop(svc) == 0, first.read_text()[-2000:]
        assert json.loads(state.read_text()) == dict(reset_counter=2)
        svc = _run(cfg, state, second)
        _wait_for_line(second, "initialised from", svc, 30)
        vehicle.wait(FLIGHT_S + 60)
    finally:
        _stop(svc)
        if vehicle is not None and vehicle.poll() is None:
            vehicle.kill()
            vehicle.wait(5)
    assert vehicle.returncode == 0, (tmp_path / "vehicle.err").read_text()[-2000:]
    assert "reset_counter 2 carried over" in second.read_text()
    data = json.loads(report.read_text())
    t = data["trace"]["t"]
    gaps = [b - a for a, b in zip(t, t[1:])]
    k = max(range(len(gaps)), key=gaps.__getitem__)
    assert gaps[k] > 0.5 and len(t) - k > 30, f"no restart gap with estimates after it: longest {gaps[k]:.2f} s"
    s = data["summary"]
    # every estimate of both runs carried the predecessor's count: the autopilot saw no change
    assert s["reset_counter_max"] == 2
    assert s["ins"]["counters"]["vision_resets"] == 0


# The signal lands while the main loop's wait still holds its condition's lock (Event.wait
# re-takes it as its timeout ends): a handler that takes that lock (Event.set) waits for ever.
_SIGNAL_INSIDE_THE_WAIT = """
import os, signal, sys, threading, types
import gcs.daemon
from gcs.cli import main

class SignalInsideTheWait(threading.Event):
    sent = False

    def wait(self, timeout=None):
        with self._cond:
            ok = self._flag or self._cond.wait(timeout)
            if not SignalInsideTheWait.sent:
                SignalInsideTheWait.sent = True
                os.kill(os.getpid(), signal.SIGINT)   # its handler runs here, this lock held
            return ok

gcs.daemon.threading = types.SimpleNamespace(**{**vars(threading), "Event": SignalInsideTheWait})
sys.exit(main(["run", "--config", sys.argv[1]]))
"""


def test_a_signal_that_lands_inside_the_main_loops_wait_stops_the_service(tmp_path):
    cfg = tmp_path / "svc.toml"
    cfg.write_text(f'[mavlink]\nurl = "udpin:127.0.0.1:{free_port()}"\n[video]\nsource = "udp://127.0.0.1:{free_port()}"\n'
                   f'[bus]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n')
    proc = subprocess.Popen([sys.executable, "-c", _SIGNAL_INSIDE_THE_WAIT, str(cfg)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        _, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
        raise AssertionError(f"tagnav run still running 30 s after its SIGINT:\n{err[-2000:]}") from None
    assert proc.returncode == 0, err[-2000:]
    assert "signal SIGINT: shutting down" in err and "final status" in err


def _udp_port_free(port: int) -> bool:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def test_the_service_closes_its_ports_without_waiting_for_an_audit_run():
    import threading

    from gcs.config import load_config
    from gcs.service import Service
    from gcs.service_audit import AuditItem
    from tests.helpers import wait_for

    video_port = free_port()
    cfg = load_config(overrides={"mavlink.url": f"udpin:127.0.0.1:{free_port()}",
                                 "video.source": f"udp://127.0.0.1:{video_port}",
                                 "bus.listen": [f"tcp/127.0.0.1:{free_port()}"]})
    svc = Service(cfg)
    assert svc.audit is not None and svc.audit_feed is not None   # the shipped config audits
    svc.start()
    running, seen = threading.Event(), {}
    real_run = svc.audit.add_frame

    def a_long_run(*args, **kw):   # an audit run that lasts until the video port is free again
        running.set()
        seen["port_freed_during_the_run"] = wait_for(lambda: _udp_port_free(video_port), timeout=20)
        return real_run(*args, **kw)

    svc.audit.add_frame = a_long_run
    try:
        svc.audit_feed._q.put(AuditItem(1.0, [], [], False, []))
        assert running.wait(10)
    finally:
        svc.stop(timeout=30)
    assert svc._audit_thread is not None
    svc._audit_thread.join(30)
    # a restarted service binds the port while the old one's audit run is still going
    assert seen["port_freed_during_the_run"]

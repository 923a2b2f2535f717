"""A fleet on one ground station: 3 vehicles, 3 services, a Zenoh router, a fleet subscriber.

Each vehicle has its own MAVLink system id and ports and flies its own part of the SLS
trajectory (0, 2.5 and 5 s into it, so that no two are at the same place); its video was
rendered and encoded once before the flight and is replayed at the capture times. Every
service is a Zenoh client of the router, and so is the subscriber, on a session of its own:
every vehicle's pose must reach it on ``tagnav/v1/*/pose`` under that vehicle's id, and match
that vehicle's truth; each autopilot must get estimates of its own flight only.
"""
from __future__ import annotations

import math
import threading
import time

import numpy as np

from estimator.stats import within_k_sigma
from tests.helpers import free_port, wait_for

FPS = 15.0            # every other frame of the 30 fps scenario: a light test
FLIGHT_S = 8.0           # each vehicle: time sync, initialisation and tracking, also on a starved machine
SHIFTS_S = (0.0, 2.5, 5.0)
BASE_S = 1.5          # vehicle clock at the first frame


class _Capture:
    def __init__(self):
        self.frames: list[list[bytes]] = []

    def sendto(self, data, _addr) -> int:
        self.frames[-1].append(bytes(data))
        return len(data)


def encode_flight(sc, until_s: float):
    """[(flight time, datagrams)] of the scenario's camera at FPS, PTS = BASE_S + flight time."""
    from link.fakevehicle.vehicle import FakeVehicle, VehicleOptions

    fv = FakeVehicle(sc, VehicleOptions(duration=until_s))
    fv._video_url = fv.opt.video_url
    cap = _Capture()
    streamer = fv._new_streamer(cap)
    out = []
    for k in range(int(until_s * FPS) + 1):
        t = k / FPS
        cap.frames.append([])
        streamer.send(fv._renderers[0][1].render(fv.truth(t)["T_vi"]), int(round((BASE_S + t) * 1e6)))
        out.append((t, cap.frames[-1]))
    streamer.close()
    return out


def replay_vehicle(sc, options, frames, system_id: int, shift_s: float):
    """A fake vehicle on ``system_id`` that starts ``shift_s`` into the trajectory and sends the
    pre-encoded frames at their capture times."""
    import link.fakevehicle.autopilot as ap
    from link.fakevehicle.vehicle import FakeVehicle, _url_target

    class ReplayVehicle(FakeVehicle):
        def start(self):
            base = ap.FakeAutopilot

            class Pinned(base):
                def __init__(self, *a, **k):
                    k["system_id"] = system_id
                    super().__init__(*a, **k)

            self._ready = threading.Event()
            # the vehicle clock reads shift_s at start: frame t (PTS BASE_S + t) is due at t - shift_s
            self._boot = time.monotonic() - shift_s
            self._silent_until = -math.inf   # flight time < 0 before the first frame: the radio stays up
            ap.FakeAutopilot = Pinned
            try:
                super().start()
            finally:
                ap.FakeAutopilot = base
            self._t0 = self._boot + BASE_S
            self._ready.set()

        def _camera_loop(self):
            self._ready.wait()
            target = _url_target(self.opt.video_url, "video")
            for t, datagrams in frames:
                if t < shift_s:
                    continue
                if self._stop.is_set() or t > self.duration:
                    break
                delay = self._t0 + t - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                for d in datagrams:
                    self._video_sock.sendto(d, target)
                self.frames_sent += 1
                with self._lock:
                    self.frame_times.append(t)

    return ReplayVehicle(sc, options)


def test_three_vehicles_through_one_router(tmp_path):
    from estimator.frames import mount_parameters
    from estimator.tagmap import tagmap_to_toml
    from gcs.config import load_config
    from gcs.service import Service
    from link.bus import Bus, BusConfig, router_session
    from link.fakevehicle.scenario import load_scenario
    from link.fakevehicle.vehicle import VehicleOptions

    sc = load_scenario("sls")
    frames = encode_flight(sc, max(SHIFTS_S) + FLIGHT_S)
    map_file = tmp_path / "map.toml"
    map_file.write_text(tagmap_to_toml(sc.tagmap))
    position, rpy_deg = mount_parameters(sc.T_cv)
    router_ep = f"tcp/127.0.0.1:{free_port()}"
    router = router_session([router_ep])
    heard: list[tuple[str, dict]] = []
    sub = Bus(BusConfig(mode="client", connect=[router_ep]), "fleet")
    sub.subscribe("tagnav/v1/*/pose", lambda key, p: heard.append((key, p)))
    ids = ["alpha", "bravo", "charlie"]
    sysids = [11, 12, 13]
    services, vehicles = [], []
    try:
        for k, vid in enumerate(ids):
            mav, video = free_port(), free_port()
            cfg = load_config(None, overrides={
                "service.vehicle_id": vid, "mavlink.url": f"udpin:127.0.0.1:{mav}",
                "mavlink.vehicle_system_id": sysids[k], "video.source": f"udp://127.0.0.1:{video}",
                "camera.calibration": str(sc.camera_path), "camera.position": [float(x) for x in position],
                "camera.rpy_deg": [float(x) for x in rpy_deg], "map.file": str(map_file),
                "bus.mode": "client", "bus.connect": [router_ep], "bus.listen": [], "audit.enabled": False})
            svc = Service(cfg)
            svc.start()
            services.append(svc)
            vehicles.append(replay_vehicle(sc, VehicleOptions(
                mavlink_url=f"udpout:127.0.0.1:{mav}", video_url=f"udp://127.0.0.1:{video}", seed=k,
                duration=SHIFTS_S[k] + FLIGHT_S, vehicle_id=vid), frames, sysids[k], SHIFTS_S[k]))
        for fv in vehicles:
            fv.start()
        for fv in vehicles:
            assert fv.wait(timeout=60)
        # the last estimates reach the subscriber through the router
        wait_for(lambda: all(any(k.split("/")[2] == v and p["sent"] for k, p in heard) for v in ids), timeout=10)
        time.sleep(0.3)
    finally:
        for fv in vehicles:
            fv.stop()
        status = [svc.status() for svc in services]
        for svc in services:
            svc.stop()
        sub.close()
        router.close()

    for k, (vid, fv) in enumerate(zip(ids, vehicles)):
        # MAVLink: each service pinned its own vehicle, each autopilot got estimates of its own flight
        assert status[k]["mavlink"]["vehicle"]["system_id"] == sysids[k]
        s = fv.summary()
        assert s["estimates"] > 0, (vid, s)
        # of its own flight: nearer its own truth than any other vehicle's at the same time (those
        # are 0.1-0.6 m apart along the flight). How near is the CPU left: a starved machine
        # forecasts longer between late frames (5.2 cm with the suite beside two busy loops, 13 cm
        # at a load of 12 on two cores).
        checks = [c for c in fv.checks if c.message == "VISION_POSITION_ESTIMATE"]
        own = np.median([np.linalg.norm(c.position_ned - c.true_position_ned) for c in checks])
        for j, other in enumerate(vehicles):
            if j != k:
                d = np.median([np.linalg.norm(c.position_ned - other.truth(c.usec * 1e-6 - BASE_S + SHIFTS_S[j]
                                                                           - SHIFTS_S[k])["position_ned"])
                               for c in checks])
                assert own < d, (vid, ids[j], own, d)
        # and honest about how near: each vehicle's error within 3 sigma of the covariance sent
        # with it (after its first second), as for a single vehicle; a starved service forecasts
        # longer, with the covariance grown to match, so this holds at any CPU speed
        settled = [c for c in checks if c.t >= checks[0].t + 1.0]
        err = np.array([c.position_ned - c.true_position_ned for c in settled])
        within = within_k_sigma(err, np.array([c.sigma_ned for c in settled]), 3.0)
        print(vid, f"{len(settled)} estimates, median error {own * 1e3:.1f} mm, {within:.0%} within 3 sigma")
        assert within >= 0.9, (vid, within, len(settled))
        # the bus: this vehicle's poses under its own id, at its own truth
        poses = [p for key, p in heard if key == f"tagnav/v1/{vid}/pose" and p["sent"]]
        assert poses, f"no pose of {vid} at the fleet subscriber ({len(heard)} samples in all)"
        # after the last frame the service forecasts on, while the truth stops at the flight's end
        poses = [p for p in poses if fv.flight_time(p["time_us"]) <= fv.duration - 0.1] or poses
        err = np.array([np.linalg.norm(np.asarray(p["position_ned"]) - fv.truth(fv.flight_time(p["time_us"]))
                                       ["position_ned"]) for p in poses])
        assert np.percentile(err, 90) < 0.15, (vid, np.percentile(err, [50, 90, 100]))
        # and not at another vehicle's place (0.1-0.6 m apart along the flight)
        for j, other in enumerate(vehicles):
            if j != k:
                d = [np.linalg.norm(np.asarray(p["position_ned"]) - other.truth(p["time_us"] * 1e-6 - BASE_S
                                                                              + SHIFTS_S[j] - SHIFTS_S[k])
                                    ["position_ned"]) for p in poses]
                assert np.median(d) > 0.2, (vid, ids[j], np.median(d))
    assert {key.split("/")[2] for key, _ in heard} == set(ids)


def test_echo_reads_every_vehicle_through_the_router_config(tmp_path):
    """``tagnav router --config configs/zenoh-router.json5`` (on a free port) and ``tagnav echo
    'tagnav/v1/*/pose'``: the poses of two vehicles, nothing of their other topics."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    from link.bus import Bus, BusConfig

    port = free_port()
    text = (Path(__file__).resolve().parents[1] / "configs" / "zenoh-router.json5").read_text()
    assert "tcp/127.0.0.1:7447" in text
    cfg = tmp_path / "router.json5"
    cfg.write_text(text.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}"))
    ep = f"tcp/127.0.0.1:{port}"

    def tagnav(*argv):
        return subprocess.Popen([sys.executable, "-m", "gcs.cli", *argv], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)

    router = tagnav("router", "--config", str(cfg), "--duration", "30")
    echo = pubs = None
    try:
        assert router.stdout.readline().startswith("router ")
        pubs = [Bus(BusConfig(mode="client", connect=[ep]), v) for v in ("uav1", "uav2")]
        echo = tagnav("echo", "tagnav/v1/*/pose", "--connect", ep, "--count", "6", "--duration", "25")
        deadline = time.monotonic() + 25
        n = 0
        while echo.poll() is None and time.monotonic() < deadline:
            for b in pubs:
                b.publish("pose", {"time_us": n})
                b.publish("status", {"state": "tracking"})   # another topic: not printed
            n += 1
            time.sleep(0.05)
        out, err = echo.communicate(timeout=5)
    finally:
        for p in (echo, router):
            if p is not None and p.poll() is None:
                p.terminate()
                p.communicate(timeout=5)
        for b in pubs or []:
            b.close()
    assert echo.returncode == 0, err
    keys = [line.split(" ", 1)[0] for line in out.strip().splitlines()]
    assert len(keys) == 6 and set(keys) == {"tagnav/v1/uav1/pose", "tagnav/v1/uav2/pose"}, out
    assert all("time_us" in json.loads(line.split(" ", 1)[1]) for line in out.strip().splitlines())

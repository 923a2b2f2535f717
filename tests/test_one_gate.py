"""One gate for what leaves, the service side: the core makes one estimate per time of validity
(two cameras capturing together give one), the link is the one gate that keeps estimates from a
silent vehicle (the service has none of its own), and a state change's STATUSTEXT reaches the
autopilot whole (the link splits it in chunks; the service does not cut it)."""
from __future__ import annotations

import contextlib
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

from estimator.core import COASTING, TRACKING, EstimatorCore
from estimator.frames import mount_parameters, ned_from_config
from estimator.tagmap import tagmap_to_toml
from gcs.config import SCHEMA, load_config
from gcs.service import Service
from link.fakevehicle.scenario import load_scenario, simulate_measurements
from link.mavlink import MavlinkLink
from tests.helpers import ManualClock, free_port, wait_for
from tests.mavlink_peer import PymavlinkAutopilot, RawVehicle
from tests.test_cameras import _Det, _synthetic_flight


def _defaults(section: str) -> dict:
    return {k: o.default for k, o in SCHEMA[section].items()}


def test_two_cameras_capturing_together_give_one_estimate_per_time_of_validity():
    sc = load_scenario("two-cameras")
    t, _, dets, tw = _synthetic_flight(sc, 3.0)
    for hold in (True, False):   # the service holds the first frame of a time; a caller may not
        core = EstimatorCore(sc.camera, sc.tagmap, sc.T_cv, ned_from_config(_defaults("map")), _defaults("filter"),
                             extra_cameras=[(c.name, c.camera, c.T_cv) for c in sc.extra_cameras],
                             camera_name=sc.camera_name)
        per_time, from_second, i = Counter(), 0, 0
        for n, tt in enumerate(t):
            t_us = int(round(tt * 1e6))
            while i < len(tw) and tw[i].time_us <= t_us:
                core.add_twist(tw[i])
                i += 1
            for k in (0, 1):
                res = core.process_frame(None, t_us, seq=n, detections=dets[k][n], camera=k,
                                         same_time_follows=hold and k == 0)
                if res.estimate is not None:
                    per_time[res.estimate.time_us] += 1
                    from_second += k
        assert max(per_time.values()) == 1, per_time.most_common(3)
        assert sum(per_time.values()) == core.counters["estimates"] > 0.8 * len(t), core.counters
        assert core.counters["same_time"] > 0.8 * len(t)
        if hold:   # the estimate of a time is the one after both cameras' tags
            assert from_second == sum(per_time.values())


def _service(sc, port: int) -> Service:
    """The service as `tagnav run` builds it for scenario ``sc``'s cameras and map (nothing started)."""
    work = Path(tempfile.mkdtemp(prefix="tagnav-gate-"))
    (work / "map.toml").write_text(tagmap_to_toml(sc.tagmap))
    position, rpy_deg = mount_parameters(sc.T_cv)
    ov = {"mavlink.url": f"udpin:127.0.0.1:{port}", "map.file": str(work / "map.toml"),
          "camera.calibration": str(sc.camera_path), "camera.position": [float(x) for x in position],
          "camera.rpy_deg": [float(x) for x in rpy_deg], "audit.enabled": False}
    if sc.extra_cameras:
        ov["camera"] = sc.service_cameras(free_port())
    return Service(load_config(None, overrides=ov))


def _scene(sc, cameras, min_tags, seed: int = 1):
    """Detections ([_Det] per camera) of a pose of the flight where camera k sees min_tags[k] tags."""
    rng = np.random.default_rng(seed)
    ids = sc.tagmap.ids
    T_it = np.stack([sc.tagmap[i].T_it for i in ids])
    sizes = np.array([sc.tagmap[i].size for i in ids])
    for t_s in np.arange(0.0, 30.0, 0.25):
        T_vi = sc.trajectory.pose(t_s)
        seen = [simulate_measurements(cam, T_cv, T_vi, T_it, sizes, 0.3, rng) for cam, T_cv in cameras]
        if all(vis.sum() >= n for (_, vis), n in zip(seen, min_tags)):
            return [[_Det(ids[j], uv[j]) for j in np.flatnonzero(vis)] for uv, vis in seen]
    raise AssertionError(f"scenario {sc.name}: no pose where the cameras see {min_tags} tags")


def _talking(svc, veh):
    """One exchange of the vehicle with the service's link (heartbeat, telemetry, TIMESYNC)."""
    def talk():
        veh.heartbeat()
        veh.twist(v_ned=(0.0, 0.0, 0.0))
        veh.pump(0.02)
        svc._drain_twists()
        return svc.link.timesync_converged
    return talk


@contextlib.contextmanager
def _linked(scenario: str, local_clock=None):
    """The scenario's service on a real MAVLink link to a raw vehicle on loopback, the two
    talking (time sync converged): yields (scenario, service, vehicle, talk); stops both.
    ``local_clock``: the clock the link's rules read (a ``ManualClock`` skips a silence)."""
    sc = load_scenario(scenario)
    port = free_port()
    svc = _service(sc, port)
    svc.link = MavlinkLink(svc.cfg.mavlink.url, request_rates={}, on_twist=svc._on_twist,
                           **({} if local_clock is None else dict(local_clock=local_clock)))
    svc.link.start()
    veh = RawVehicle(port, offset_us=100_000_000)
    try:
        talk = _talking(svc, veh)
        assert wait_for(talk, 5.0), svc.link.counters()
        yield sc, svc, veh, talk
    finally:
        veh.close()
        svc.link.stop()


def test_one_estimate_per_time_of_validity_reaches_the_vehicle():
    """Two cameras capture together; whether the service fuses their frames in one step (the
    first held) or the second arrives in a later step, after the first one's estimate went out,
    the vehicle gets one VISION_POSITION_ESTIMATE per time of validity."""
    with _linked("two-cameras") as (sc, svc, veh, talk):
        svc._on_events(svc.core.link_ready("autopilot heartbeat and time sync"))
        # (the second camera's frame gives an estimate with or without tags: the first's keep it tracking)
        frames = _scene(sc, [(sc.camera, sc.T_cv)] + [(c.camera, c.T_cv) for c in sc.extra_cameras], min_tags=(2, 0))
        times = []
        for n in range(12):
            talk()
            t_us = svc.link.vehicle_time_us() - 20_000
            times.append(t_us)
            for k in (0, 1):   # n even: the service's order (first held); odd: two steps
                res = svc.core.process_frame(None, t_us, n, detections=frames[k], camera=k,
                                             same_time_follows=k == 0 and n % 2 == 0)
                svc._send(res, time.perf_counter())

        def vision():   # all the vehicle received (talk() pumps too)
            veh.pump(0.05)
            return [m for m in veh.received if m.get_type() == "VISION_POSITION_ESTIMATE"]
        assert wait_for(lambda: len(vision()) >= svc.sent, 5.0), (len(vision()), svc.sent)
        got = vision()
        usec = Counter(m.usec for m in got)
        assert svc.sent >= 10 and max(usec.values()) == 1 and set(usec) <= set(times), usec
        assert svc.core.counters["same_time"] >= 10


def _vision(veh: RawVehicle, seconds: float, answer_timesync: bool = True) -> list:
    return [m for m in veh.pump(seconds, answer_timesync=answer_timesync) if m.get_type() == "VISION_POSITION_ESTIMATE"]


def test_forecasts_to_a_silent_vehicle_are_withheld_by_the_link_alone():
    """The service tracks on a real link, then its vehicle falls silent: the core still forecasts
    (the state machine runs), and not one forecast reaches the vehicle: the link's gate holds them,
    counted there (tx_vehicle_silent); the service counts none of its own."""
    clock = ManualClock()
    with _linked("sls", clock) as (sc, svc, veh, talk):
        for _ in range(10):
            talk()
        assert [str(e) for e in svc.core.link_ready("autopilot heartbeat and time sync")] == [
            "waiting_for_link -> initializing: autopilot heartbeat and time sync"]
        # two frames of the scenario's tags (the second confirms the first's pose), stamped now
        (frame,) = _scene(sc, [(sc.camera, sc.T_cv)], min_tags=(2,))
        for seq in (1, 2):
            talk()
            res = svc.core.process_frame(None, svc.link.vehicle_time_us() - 20_000, seq, detections=frame)
            svc._send(res, time.perf_counter())
        assert res.state == TRACKING and res.estimate is not None
        assert wait_for(lambda: _vision(veh, 0.02), 5.0), svc.link.counters()
        # silent: no frame, no telemetry, TIMESYNC unanswered (skipped on the link's clock, not slept)
        clock.advance(0.6)
        veh.sock.settimeout(0.001)
        while veh.pump(0.0, answer_timesync=False):
            pass
        made = svc.core.counters["estimates"]
        for _ in range(5):   # the service's video gap rule, at the coast rate on the same clock
            clock.advance(0.05)
            svc._coast_if_video_gap(clock.monotonic())
        assert svc.core.state == COASTING and svc.core.counters["estimates"] - made >= 3, svc.core.counters
        assert wait_for(lambda: svc.link.counters()["tx_vehicle_silent"] >= 3, 2.0), svc.link.counters()
        assert not _vision(veh, 0.2, answer_timesync=False)
        assert set(svc.status()["estimates_not_sent"]) == {"too_old", "no_clock", "lost", "link_budget"}


def test_a_long_state_change_reaches_the_autopilot_whole():
    """A state change's STATUSTEXT longer than one message's 50 characters arrives whole at a
    MAVLink autopilot on loopback, in chunks of one id."""
    sc = load_scenario("sls")
    port = free_port()
    svc = _service(sc, port)
    svc.link = MavlinkLink(svc.cfg.mavlink.url, request_rates={})
    svc.link.start()
    peer = PymavlinkAutopilot(port).start()
    try:
        assert wait_for(lambda: svc.link.connected and svc.link.timesync_converged, 8.0), svc.link.counters()
        events = svc.core.reset("vehicle clock reset (its boot time went back 12.5 s: a reboot)")
        text = f"TagNav {events[0]}"
        assert len(text) > 50
        svc._on_events(events)
        assert wait_for(lambda: len(peer.of_type("STATUSTEXT")) >= 2, 10.0), svc.link.counters()
        chunks = peer.of_type("STATUSTEXT")
        assert len({c.id for c in chunks}) == 1 and [c.chunk_seq for c in chunks] == list(range(len(chunks)))
        assert "".join(c.text for c in chunks) == text
    finally:
        peer.stop()
        svc.link.stop()

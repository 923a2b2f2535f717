"""Several cameras per vehicle: the [[camera]] config, one filter fed by every camera's tags
(against the truth on synthetic corners), and one short flight with two real H.264 streams."""
from dataclasses import dataclass

import numpy as np
import pytest

from estimator.filter import FilterConfig, TagEKF
from gcs.config import SCHEMA, Config, ConfigError, load_config, validate
from estimator.core import COASTING, TRACKING, EstimatorCore
from estimator.frames import ned_from_config
from link.fakevehicle.scenario import load_scenario, simulate_measurements
from link.types import Twist

TWO = [{"name": "forward", "mount": {"position": [0.09, 0.0, 0.0]}, "video": {"source": "udp://127.0.0.1:5600"}},
       {"name": "down", "mount": {"position": [0.0, 0.0, 0.05], "rpy_deg": [0.0, -90.0, 0.0]},
        "video": {"source": "udp://127.0.0.1:5601", "timestamps": "arrival"}}]


# --------------------------------------------------------------------------- config
def test_camera_entries_parse_with_video_defaults_and_round_trip(tmp_path):
    f = tmp_path / "site.toml"
    f.write_text('[video]\nlatency_ms = 40.0\n\n'
                 '[[camera]]\nname = "forward"\nmount = { position = [0.09, 0.0, 0.0] }\n'
                 'video = { source = "udp://0.0.0.0:5600" }\n\n'
                 '[[camera]]\nname = "down"\n[camera.mount]\nrpy_deg = [0.0, -90.0, 0.0]\n'
                 '[camera.video]\nsource = "udp://0.0.0.0:5601"\ntimestamps = "mapped"\n')
    cfg = load_config(f)
    fwd, down = cfg.cameras
    assert (fwd.name, fwd.position, fwd.rpy_deg, fwd.video.source) == ("forward", [0.09, 0.0, 0.0], [0.0] * 3,
                                                                        "udp://0.0.0.0:5600")
    assert (down.name, down.rpy_deg, down.video.timestamps) == ("down", [0.0, -90.0, 0.0], "mapped")
    # a video key an entry leaves out is the [video] table's
    assert fwd.video.latency_ms == down.video.latency_ms == 40.0 and fwd.video.timestamps == "stream"
    # the first camera is also [camera] / [video] for what reads one camera
    assert cfg.camera.position == [0.09, 0.0, 0.0] and cfg.video.source == "udp://0.0.0.0:5600"
    again = Config(validate(cfg.as_dict(), check_files=False), None)
    assert [(c.name, c.rpy_deg, c.video.source) for c in again.cameras] == [
        (c.name, c.rpy_deg, c.video.source) for c in cfg.cameras]


def test_one_camera_form_is_one_entry():
    cfg = load_config()
    (cam,) = cfg.cameras
    assert cam.position == cfg.camera.position and cam.video.source == cfg.video.source
    assert cam.calibration == cfg.camera.calibration


@pytest.mark.parametrize("entries, where, what", [
    ([{"name": "a"}, {"name": "a", "video": {"source": "udp://127.0.0.1:1"}}], "camera[1].name", "also camera[0]'s"),
    ([{"mount": {}}], "camera[0].name", "missing"),
    ([{"name": "a", "position": [0, 0, 0]}], "camera[0].position", "did you mean 'mount'"),
    ([{"name": "a", "mount": {"positon": [0, 0, 0]}}], "camera[0].mount.positon", "did you mean 'position'"),
    ([{"name": "a"}, {"name": "b", "mount": {"rpy_deg": [0, -90]}, "video": {"source": "udp://127.0.0.1:1"}}],
     "camera[1].mount.rpy_deg", "expected a list of 3 numbers"),
    ([{"name": "a", "video": {"source": "udp://127.0.0.1:1"}}, {"name": "b", "video": {"source": "udp://127.0.0.1:1"}}],
     "camera[1].video.source", "one video source per camera"),
    ([{"name": "a", "video": {"source": "tcp://x"}}], "camera[0].video.source", "unknown scheme"),
    ([{"name": "a", "video": {"timestamp": "stream"}}], "camera[0].video.timestamp", "did you mean 'timestamps'"),
    ([{"name": "a", "video": "udp://127.0.0.1:1"}], "camera[0].video", "expected a table"),
    ([{"name": "a", "calibration": "no-such.yaml"}], "camera[0].calibration", "does not exist"),
    ([{"name": "a", "mount": {"mount_sigma_m": 0.01}}, {"name": "b", "video": {"source": "udp://127.0.0.1:1"}}],
     "camera[0].mount.mount_sigma_m", "one camera only"),
])
def test_camera_entry_errors_name_the_entry_and_key(entries, where, what):
    with pytest.raises(ConfigError) as exc:
        validate({"camera": entries}, source="site.toml")
    msg = str(exc.value)
    assert msg.startswith(f"site.toml: {where}:") and what in msg, msg


def test_several_cameras_refuse_a_recording():
    with pytest.raises(ConfigError, match=r"service\.record: a recording keeps one camera's video"):
        validate({"camera": TWO, "service": {"record": "flight.tnrec"}}, source="site.toml")


# --------------------------------------------------------------------------- filter
def test_update_through_another_camera_equals_a_filter_of_that_camera():
    sc = load_scenario("two-cameras")
    down = sc.extra_cameras[0]
    rng = np.random.default_rng(3)
    T_vi = sc.trajectory.pose(7.0)
    ids = [10, 11, 12]
    T_it = np.stack([sc.tagmap[i].T_it for i in ids])
    uv, vis = simulate_measurements(down.camera, down.T_cv, T_vi, T_it, np.array([0.2] * 3), 1.0, rng)
    assert vis.sum() >= 2
    P0 = np.diag([0.03 ** 2] * 3 + [np.radians(1.0) ** 2] * 3)
    T0 = T_vi.copy()
    T0[:3, 3] += [0.02, -0.01, 0.015]
    for mode in ("tie", "schmidt"):
        cfg = FilterConfig(mode=mode)
        own = TagEKF(down.camera, sc.tagmap, down.T_cv, cfg)
        via = TagEKF(sc.camera, sc.tagmap, sc.T_cv, cfg)   # the forward camera's filter
        for f in (own, via):
            f.initialize(T0, P0)
        r1 = own.update(ids, uv, vis)
        r2 = via.update(ids, uv, vis, camera=down.camera, T_cv=down.T_cv)
        assert np.array_equal(r1.used, r2.used)
        np.testing.assert_allclose(via.T_vi, own.T_vi, atol=1e-12)
        np.testing.assert_allclose(via.P_joint, own.P_joint, atol=1e-15)
        assert via.camera is sc.camera and np.array_equal(via.T_cv, sc.T_cv)   # its own again after


@dataclass
class _Det:
    tag_id: int
    corners: np.ndarray


def _synthetic_flight(sc, duration: float, seed: int = 0, delay_s: float = 0.0):
    """Per frame time: every camera's detections (ideal corners + 1 px noise); noisy twists.
    ``delay_s``: the second camera captures this long after the first (not synchronised)."""
    rng = np.random.default_rng(seed)
    ids = sc.tagmap.ids
    T_it = np.stack([sc.tagmap[i].T_it for i in ids])
    sizes = np.array([sc.tagmap[i].size for i in ids])
    t = np.arange(int(duration * sc.rate_hz) + 1) / sc.rate_hz
    T_vi = sc.trajectory.pose(t)
    dets = []
    for k, (cam, T_cv) in enumerate([(sc.camera, sc.T_cv)] + [(c.camera, c.T_cv) for c in sc.extra_cameras]):
        T_k = sc.trajectory.pose(t + delay_s) if k else T_vi
        uv, vis = simulate_measurements(cam, T_cv, T_k, T_it[None], sizes, sc.sigma_px, rng)
        dets.append([[_Det(ids[j], uv[n, j]) for j in np.flatnonzero(vis[n])] for n in range(len(t))])
    tw = []
    for tt in np.arange(int(duration * sc.twist_rate_hz) + 1) / sc.twist_rate_hz:
        v, w = sc.trajectory.twist(tt)
        tw.append(Twist(int(round(tt * 1e6)), v + rng.normal(scale=sc.sigma_v, size=3),
                        w + rng.normal(scale=sc.sigma_w, size=3), "test"))
    return t, T_vi, dets, tw


def _fly_core(sc, use, t, T_vi, dets, tw, delay_s: float = 0.0):
    cams = [(sc.camera_name, sc.camera, sc.T_cv)] + [(c.name, c.camera, c.T_cv) for c in sc.extra_cameras]
    cfg = {k: o.default for k, o in SCHEMA["filter"].items()}
    first = cams[use[0]]
    core = EstimatorCore(first[1], sc.tagmap, first[2], ned_from_config({k: o.default for k, o in SCHEMA["map"].items()}),
                         cfg, extra_cameras=[cams[k] for k in use[1:]], camera_name=first[0])
    errors, states, events, i = {}, [], [], 0
    for n, tt in enumerate(t):
        t_us = int(round(tt * 1e6))
        while i < len(tw) and tw[i].time_us <= t_us:
            core.add_twist(tw[i])
            i += 1
        for j, k in enumerate(use):
            res = core.process_frame(None, t_us + int(round(delay_s * 1e6)) * (k > 0), seq=n,
                                     detections=dets[k][n], camera=j,
                                     same_time_follows=delay_s == 0 and j < len(use) - 1)   # as the service
            events += res.events
            # scored after the frame time's last frame (synchronised), or at the first camera's
            # frames, whose capture time is t
            scored = j == len(use) - 1 if delay_s == 0 else k == 0
            if scored and res.estimate is not None:
                p_true = -T_vi[n, :3, :3].T @ T_vi[n, :3, 3]
                errors[n] = np.linalg.norm(np.asarray(res.pose["position_map"]) - p_true)
        states.append(core.state)
    return core, errors, float(np.mean(np.array(states) == TRACKING)), events


def _rms(errors: dict, at=None) -> float:
    return float(np.sqrt(np.mean(np.square([errors[n] for n in (errors if at is None else at)]))))


def test_one_filter_fuses_both_cameras_better_than_either_alone():
    sc = load_scenario("two-cameras")
    flight = _synthetic_flight(sc, sc.duration)
    both, e_both, track_both, events = _fly_core(sc, [0, 1], *flight)
    _, e_fwd, track_fwd, _ = _fly_core(sc, [0], *flight)
    _, e_down, track_down, _ = _fly_core(sc, [1], *flight)
    print(f"RMSE both {_rms(e_both):.4f} m; forward {_rms(e_fwd):.4f} (both then {_rms(e_both, e_fwd):.4f}), "
          f"down {_rms(e_down):.4f} (both then {_rms(e_both, e_down):.4f}); "
          f"tracking {track_both:.2f} {track_fwd:.2f} {track_down:.2f}")
    # each camera alone sees a tag about half the flight (the wall ends, the floor tags start)
    assert track_fwd < 0.75 and track_down < 0.75
    assert track_both >= 0.97 and len(e_both) >= 0.97 * len(flight[0])
    assert _rms(e_both) <= 0.02
    # at the times a camera alone gives an estimate, both give a better one (1 px corner noise:
    # the downward camera alone is the more accurate, 0.2 m tags at 1.45 m, but not all the time)
    assert _rms(e_both, e_fwd) < 0.9 * _rms(e_fwd)
    assert _rms(e_both, e_down) < 0.9 * _rms(e_down)
    # both cameras' tags went into the one filter; it never left tracking while one of them saw tags
    fwd, down = both.channels
    assert fwd.counters["tags_used"] > 100 and down.counters["tags_used"] > 100
    assert both.counters["inits"] == 1 and not any(e.new == COASTING for e in events)
    assert fwd.counters["frames_late"] == down.counters["frames_late"] == 0


def test_cameras_not_synchronised_are_fused_in_capture_order():
    sc = load_scenario("two-cameras")
    delay = 0.5 / sc.rate_hz                      # the downward camera half a frame after the forward one
    flight = _synthetic_flight(sc, 10.0, delay_s=delay)          # the leg out: wall, both, floor tags
    both, e_both, track_both, events = _fly_core(sc, [0, 1], *flight, delay_s=delay)
    fwd, down = both.channels
    assert fwd.counters["frames_late"] == down.counters["frames_late"] == 0
    assert fwd.counters["tags_used"] > 100 and down.counters["tags_used"] > 100
    assert track_both >= 0.97 and both.counters["inits"] == 1
    assert _rms(e_both) <= 0.02          # scored at the forward camera's frames (the truth is at t)


def test_a_frame_older_than_the_last_fused_is_late_for_its_camera():
    sc = load_scenario("two-cameras")
    t, T_vi, dets, tw = _synthetic_flight(sc, 3.0)
    core, *_ = _fly_core(sc, [0, 1], t, T_vi, dets, tw)
    n = len(t) - 1
    t_us = int(round(t[n] * 1e6))
    before = dict(core.channels[1].counters)
    res = core.process_frame(None, t_us - 10_000, seq=10_000, detections=dets[1][n], camera=1)
    assert res.estimate is None and core.channels[1].counters["frames_late"] == before["frames_late"] + 1
    assert core.channels[0].counters["frames_late"] == 0 and core.counters["frames_late"] == 1
    # the same capture time as the last frame fused, from the other camera, is used (and gives
    # the estimate of that time: the first frame's is held, as the service holds it)
    res = core.process_frame(None, t_us + 20_000, seq=10_001, detections=dets[0][n], camera=0, same_time_follows=True)
    assert res.estimate is None and res.pose is not None
    res = core.process_frame(None, t_us + 20_000, seq=10_001, detections=dets[1][n], camera=1)
    assert res.estimate is not None and core.channels[1].counters["frames_late"] == before["frames_late"] + 1


# --------------------------------------------------------------------------- end to end
def test_two_h264_streams_one_estimate_stream():
    """The fake vehicle renders and streams both cameras (two UDP ports), the service decodes
    both and fuses them: past x ~ 1.5 m the floor tags reach the downward camera."""
    from gcs.demo import fly

    res = fly("two-cameras", duration=6.0, log=lambda *_: None)
    v, s = res["vehicle"], res["service"]
    cams = {c["name"]: c for c in s["cameras"]}
    print(v.get("position_rmse_m"), {k: c["core"] for k, c in cams.items()})
    assert set(cams) == {"forward", "down"}
    for name, c in cams.items():
        assert c["video"]["decoded"] > 0 and c["core"]["frames"] > 0, name
        assert c["core"]["tags_used"] > 0, name
    assert v["frames_sent_by_camera"]["down"] > 0
    assert v["estimates"] > 0 and v["position_rmse_m"] <= 0.05
    assert v["reset_counter_max"] == 0


# --------------------------------------------------------------------------- scenario
@pytest.mark.parametrize("extra, key, what", [
    ('[[cameras]]\nname = "forward"\n', "cameras[0].name", "not used by another camera"),
    ('[[cameras]]\nname = "down"\nport_offset = 0\n', "cameras[0].port_offset", "expected 1..100"),
    ('[[cameras]]\nname = "a"\n[[cameras]]\nname = "b"\nport_offset = 1\n', "cameras[1].port_offset",
     "another camera's"),
    ('[[cameras]]\nname = "down"\npositon = [0, 0, 0]\n', "cameras[0].positon", "unknown key"),
    ('[[cameras]]\nname = "down"\ncamera = "no-such.yaml"\n', "cameras[0].camera", "file not found"),
])
def test_scenario_extra_camera_errors_name_the_key(tmp_path, extra, key, what):
    from link.fakevehicle.scenario import SCENARIO_DIR, ScenarioError, parse_scenario

    text = (SCENARIO_DIR / "two-cameras.toml").read_text()
    head, _, tail = text.partition("[[cameras]]")
    tail = tail.split("\n[noise]", 1)[1]
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(head + extra + "\n[noise]" + tail, SCENARIO_DIR / "two-cameras.toml")
    assert f"'{key}'" in str(exc.value) and what in str(exc.value), str(exc.value)


def test_fake_vehicle_extra_camera_streams():
    from link.fakevehicle.vehicle import FakeVehicle, VehicleOptions, extra_video_url

    sc = load_scenario("two-cameras")
    assert extra_video_url(sc, VehicleOptions(video_url="udp://127.0.0.1:5700"), 0) == "udp://127.0.0.1:5701"
    assert extra_video_url(sc, VehicleOptions(camera_videos={"down": "udp://127.0.0.1:6000"}), 0) == \
        "udp://127.0.0.1:6000"
    with pytest.raises(ValueError, match="no extra camera 'side'"):
        FakeVehicle(sc, VehicleOptions(camera_videos={"side": "udp://127.0.0.1:6000"}))
    # the service's entries: the nominal mounts, the first on the video port, the other on its offset
    fwd, down = sc.service_cameras(5700)
    assert (fwd["name"], fwd["video"]["source"]) == ("forward", "udp://127.0.0.1:5700")
    assert (down["name"], down["video"]["source"]) == ("down", "udp://127.0.0.1:5701")
    np.testing.assert_allclose(down["mount"]["rpy_deg"], [0.0, -90.0, 0.0], atol=1e-9)

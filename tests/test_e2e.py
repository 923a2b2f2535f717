"""End to end on loopback: the fake vehicle (MAVSDK autopilot, rendered H.264 over UDP, Zenoh)
against the service (pymavlink, PyAV decoding, TIE-EKF), errors measured by the vehicle's
autopilot side against its ground truth at each estimate's time of validity."""
import inspect
import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from estimator.core import EstimatorCore
from gcs.config import SCHEMA
from gcs.demo import fly, frame_capture_times
from gcs.replay import replay
from link.fakevehicle.scenario import load_scenario
from tests.helpers import (assert_frames_accounted, fly_steady, frame_estimates_within_k_sigma,
                           free_port, shipped_scenario, trace_within_k_sigma, tx_withheld)

ROOT = Path(__file__).resolve().parents[1]
SLS = shipped_scenario("sls")   # the perfect-map and all-high flights (their resolution: below)


@pytest.fixture(scope="module")
def perfect(tmp_path_factory):
    """The perfect-map flight, on the paper's motion model (``twist``: the body velocity as given),
    the reference the all-high TIE-EKF flight is compared with; the shipped default
    (``twist-bias``) flies in the link-profile, gps-denied and demo flights."""
    rec = tmp_path_factory.mktemp("rec") / "sls.tnrec"
    # the shipped camera, whatever --camera-scale: the all-high flights compare with this one, and
    # at a quarter of the pixels the all-high flight first sees a second tag too late to start
    # from two (it starts from one after filter.init_wait_s and goes lost on its sigma)
    res = fly_steady(SLS, duration=20.0, mode="tie", overrides={"service.record": str(rec)}, log=lambda *_: None,
                     subscribe=("pose", "status", "audit", "truth"), propagation="twist")
    res["recording"] = rec
    return res


_within = trace_within_k_sigma


def test_sls_perfect_map_accuracy_rate_and_frames(perfect):
    v, s = perfect["vehicle"], perfect["service"]
    print(json.dumps(v, indent=1))
    assert v["position_rmse_m"] <= 0.03
    assert v["yaw_error_max_deg"] <= 1.0
    # The service waits for two tags before its first estimate (single-tag PnP is ambiguous).
    assert v["first_estimate_t"] < 6.0
    # Every estimate sent reaches the autopilot, none too old on arrival. How many frames get
    # one depends on the CPU left over (the renderer and the service share this machine):
    # tools/bench_service.py measures the rate; a loaded machine still gives most frames one.
    # The vehicle stops listening at its flight's end while the service goes on sending what it
    # still has (23 of 171 on a starved machine), so: of the estimates the service handed to the
    # link (estimates_sent), all reach the autopilot except what the link withheld (counted:
    # too old, a silent vehicle, ...), those for a time in the last 0.5 s of the flight or after
    # (at most the poses the bus shows with an estimate there), and at most 2 % more.
    assert v["received"]["VISION_POSITION_ESTIMATE"] == v["estimates"]
    tr = perfect["trace"]
    off_us = float(np.median(np.asarray(tr["usec"], dtype=float) - np.asarray(tr["t"]) * 1e6))
    cut_us = off_us + (v["duration_s"] - 0.5) * 1e6
    tail = sum(1 for p in perfect["bus"]["pose"] if p["sent"] and p["time_us"] > cut_us)
    m = s["mavlink"]
    withheld = tx_withheld(m)
    n = s["estimates_sent"]
    assert n > 0 and v["estimates"] >= n - withheld - tail - 0.02 * n, (n, v["estimates"], withheld, tail)
    assert v["received"]["ODOMETRY"] == 0   # one message per estimate by default (mavlink.send_odometry off)
    # How many frames get an estimate is the CPU left (tools/bench_service.py measures the
    # rate); what holds at any speed: no frame and no estimate vanishes without a counter, and
    # after the first estimate every frame the core processed gave one (a perfect map, a tag
    # always in view), but for at most the frames the camera took before it (scenario rate x
    # first_estimate_t) and those held back as another camera's time of validity (same_time).
    assert_frames_accounted(perfect)
    core = s["core"]
    before_init = load_scenario("sls").rate_hz * v["first_estimate_t"] + 1
    assert core["estimates"] - core["coast_predictions"] >= core["frames"] - before_init - core["same_time"], core
    # The age at the vehicle (arrival - capture, measured by the vehicle): the service sends
    # nothing older than max_age_ms; the vehicle's own scheduling adds to some arrivals (a
    # CPU matter), not to most of them.
    max_age = SCHEMA["filter"]["max_age_ms"].default
    assert np.median(perfect["trace"]["latency_ms"]) <= max_age, np.median(perfect["trace"]["latency_ms"])
    assert min(perfect["trace"]["latency_ms"]) >= 0.0       # nothing stamped after its arrival
    assert v["reset_counter_max"] == 0 and s["state"] in ("tracking", "coasting")
    # The covariance sent is honest: 3 sigma per axis holds for nearly every estimate (the
    # 2-sigma share of a few hundred strongly correlated estimates is too noisy to test).
    assert _within(perfect["trace"], 3.0) >= 0.9


def test_bus_carries_pose_status_audit_and_truth(perfect):
    """A separate Zenoh session hears what the service and the fake vehicle publish."""
    bus, s = perfect["bus"], perfect["service"]
    poses = bus["pose"]
    assert len(poses) >= 0.9 * s["estimates_sent"]
    p = poses[-1]
    assert p["schema"] == "tagnav/pose/1" and len(p["covariance_ned"]) == 6 and p["state"] in ("tracking", "coasting")
    # the pose on the bus is the one the autopilot got: same time of validity, same NED
    # position (float32 on the MAVLink wire)
    got = dict(zip(perfect["trace"]["usec"], perfect["trace"]["est"]))
    both = [(p["position_ned"], got[p["time_us"]]) for p in poses if p["sent"] and p["time_us"] in got]
    assert len(both) >= 0.9 * len(got)
    assert max(max(abs(a - b) for a, b in zip(x, y)) for x, y in both) < 1e-5
    states = [m["state"] for m in bus["status"]]
    # the status on the bus is the service's, in order: its count of estimates sent only grows
    # (how many there are is the CPU left: the poses above are counted against it)
    heard_sent = [m["estimates_sent"] for m in bus["status"]]
    assert "tracking" in states and heard_sent[-1] > 0 and heard_sent == sorted(heard_sent)
    # the live audit ran on the clean flight and flagged nothing
    assert s["audit"]["runs"] >= 2 and s["audit"]["moved"] == [] and bus["audit"]
    assert all(a["moved"] == [] for a in bus["audit"])
    # the vehicle publishes its truth with each frame it sends whose index is a multiple of 3
    # (link/fakevehicle/camera.py; the frames a late camera skips fall on any index), and the
    # subscriber hears each on loopback: how many frames were sent is the vehicle's CPU, about a
    # third of them reaching the bus is not
    v = perfect["vehicle"]
    assert len(bus["truth"]) >= 0.9 * v["frames_sent"] / 3 - 2, (len(bus["truth"]), v["frames_sent"])
    assert len(bus["truth"][-1]["position_ned"]) == 3


def test_replay_reproduces_the_live_estimates(perfect):
    out = replay(perfect["recording"])
    core = perfect["service"]["core"]
    print({k: out[k] for k in ("frames", "estimates", "live_estimates", "compared")},
          dict(frames=core["frames"], estimates=core["estimates"], coasts=core["coast_predictions"]))
    # how many frames the live core processed is the CPU left; the recording holds each of them
    # (and those after the status was read), and the replay processes every one it holds
    assert out["frames"] >= core["frames"] - 2, (out["frames"], core["frames"])
    assert out["live_estimates"] >= core["estimates"] - core["coast_predictions"] - 2, (out, core)
    assert out["compared"] >= 0.9 * out["live_estimates"] > 0
    assert out["only_live"] == 0 and out["only_replay"] == 0
    assert out["max_position_difference_m"] < 1e-9  # (its speed: tools/bench_service.py)


def test_replay_with_other_settings_runs_them_and_refuses_a_bad_one(perfect):
    """``overrides`` (tools/sitl_replay.py's variants): the same frames under another rate noise
    give other estimates; a key the schema does not know is refused, named."""
    out = replay(perfect["recording"], overrides={"filter": {"sigma_w_deg": 5.0}})
    assert out["frames"] > 0 and out["compared"] > 0
    assert out["max_position_difference_m"] > 1e-6   # not the live run's filter
    with pytest.raises(ValueError, match="sigma_w_degg"):
        replay(perfect["recording"], overrides={"filter": {"sigma_w_degg": 5.0}})


def test_all_high_keeps_tracking_and_covariance_covers_error(perfect):
    # the paper's model (twist), as the reference: twist-bias's velocity-error state takes up
    # part of a misplaced tag's error as a velocity bias, and its covariance covers more of it
    # (66 % within 2 sigma against 12 % in `tagnav demo --install all-high --seed 3`)
    frames, monitor = frame_capture_times()
    res = fly_steady(SLS, duration=20.0, mode="tie", install="all-high", seed=3, log=lambda *_: None,
                     propagation="twist", monitor=monitor)
    v, p = res["vehicle"], perfect["vehicle"]
    print(json.dumps(dict(all_high=v, perfect=p), indent=1))
    assert_lost_only_by_coasting(res)
    # the share of frames estimated is the CPU left (the rate itself: tools/bench_service.py);
    # every frame and estimate is accounted for
    assert_frames_accounted(res)
    assert v["position_rmse_m"] < 0.5
    # Installation error makes the position worse, and the TIE-EKF's covariance grows with it
    # (eq. [19]); it does not grow enough to cover the error, because the TIE-EKF treats a
    # tag's fixed misplacement as fresh noise at every frame (see docs/service.md).
    assert v["position_rmse_m"] > 2 * p["position_rmse_m"]
    grow = sum(v["sigma_ned_median_m"]) / sum(p["sigma_ned_median_m"])
    print(f"all-high: RMSE {v['position_rmse_m']:.4f} m, sigma {v['sigma_ned_median_m']}, "
          f"within 2 sigma {v['within_2sigma']:.0%}; perfect: RMSE {p['position_rmse_m']:.4f} m, "
          f"sigma {p['sigma_ned_median_m']}, within 2 sigma {p['within_2sigma']:.0%}; sigma grew x{grow:.2f}")
    assert grow > 1.2
    # the TIE-EKF is over-confident here ... (judged on the estimates made from frames: the
    # forecasts between frames, whose number is the CPU left, carry a grown covariance)
    within, n = frame_estimates_within_k_sigma(res["trace"], frames, 2)
    print(f"frame estimates within 2 sigma {within:.0%} of {n}")
    assert n > 0 and within < 0.5


def test_all_high_schmidt_sends_a_covariance_that_covers_the_error():
    """... the consider (Schmidt) filter, which knows a misplaced tag stays misplaced, is not."""
    frames, monitor = frame_capture_times()
    res = fly_steady(SLS, duration=20.0, mode="schmidt", install="all-high", seed=3, log=lambda *_: None,
                     monitor=monitor)
    v = res["vehicle"]
    print(json.dumps(v, indent=1))
    assert_lost_only_by_coasting(res)
    assert_frames_accounted(res)      # (the share of frames estimated is the CPU left: tools/bench_service.py)
    assert v["position_rmse_m"] < 0.5
    within, n = frame_estimates_within_k_sigma(res["trace"], frames, 2)
    print(f"frame estimates within 2 sigma {within:.0%} of {n}")
    assert n > 0 and within >= 0.8


def assert_lost_only_by_coasting(res: dict) -> None:
    """Tracking holds: the filter never diverged nor let its sigma run past
    ``filter.max_position_sigma_m``. A service that processed no frame for ``filter.max_coast_s``
    (the CPU left it none) goes lost and re-initialises, which is right; any other loss fails."""
    core, texts = res["service"]["core"], res["vehicle"]["statustexts"]
    assert core["diverged"] == 0, core
    losses = [t for t in texts if "-> lost" in t]
    assert len(losses) >= min(1, core["lost"]), (core["lost"], texts)
    assert all("filter.max_coast_s" in t for t in losses), losses


def test_faults_dropout_telemetry_loss_moved_tag_junk():
    res = fly("faults", duration=30.0, mode="tie", log=lambda *_: None, subscribe=("audit",))
    v, s = res["vehicle"], res["service"]
    print(json.dumps(dict(vehicle=v, service=s), indent=1, default=str))
    texts = " | ".join(v["statustexts"])
    # 3 s video dropout: coasting on the twists, lost after max_coast_s, re-initialised
    # without a restart (reset_counter 1), and tracking again.
    assert "coasting: no video" in texts and "lost" in texts
    assert s["core"]["coast_predictions"] > 0 and s["reset_counter"] == 1 and v["reset_counter_max"] == 1
    # The moved tag (id 2, 15 cm at t = 18 s) is gated, counted and reported; the live audit
    # restarts its window when the gate starts rejecting it, and its next run names that tag
    # and only it (a window straddling the move would blame a neighbour too).
    # How many views are gated is how many frames the service processed after the move (the CPU
    # left); that tag 2 looks moved says at least how many: the core names a tag gated in more
    # than `share` of its last `min_seen` or more sightings, and the audit's window restarts on
    # that name (estimator/core.py, tags_looking_moved)
    rule = inspect.signature(EstimatorCore.tags_looking_moved).parameters
    least = math.floor(rule["share"].default * rule["min_seen"].default) + 1
    assert 2 in s["tags_looking_moved"] and s["core"]["tags_gated"] >= least, (s["core"]["tags_gated"], least)
    # Every run of the audit (published on the bus, at its time on the vehicle clock) before the
    # move flags nothing. After it, whether the last run had enough frames after the move to flag
    # it depends on the CPU left (tests/test_audit.py checks the flagging on simulated flights).
    assert s["audit"]["restarts"] >= 1 and set(s["audit"]["moved"]) <= {2}
    tr = res["trace"]
    offset_s = float(np.median(np.asarray(tr["usec"]) / 1e6 - np.asarray(tr["t"])))
    move_t = 18.0                    # configs/scenarios/faults.toml, tag_moves
    runs = [(a["time_s"] - offset_s, a) for a in res["bus"]["audit"]]
    print("audit runs (flight time, flagged, frames):", [(round(t, 1), a["flagged"], a["frames"]) for t, a in runs])
    before = [a["flagged"] for t, a in runs if t < move_t]
    assert before and all(f == [] for f in before), runs
    # Junk datagrams are counted, never fatal; telemetry loss made the twists stale.
    mav = s["mavlink"]
    assert v["corrupt_packets_sent"] > 100
    assert mav["rx_bad_crc"] + mav["rx_malformed"] + mav["rx_unknown"] > 0.5 * v["corrupt_packets_sent"]
    assert s["core"]["stale_predictions"] > 0
    # Through all of it the estimates stay good.
    assert v["position_rmse_m"] < 0.05
    assert_frames_accounted(res)      # (the share of frames estimated: the CPU left, and the dropout)


def test_bad_config_exits_with_the_documented_error(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[filter]\nmode = 'tie'\nsigma_pix = 2.0\n")
    out = subprocess.run([sys.executable, "-m", "gcs.cli", "run", "--config", str(bad)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert f"{bad}: filter.sigma_pix: unknown key (did you mean 'sigma_px'?)" in out.stderr


def test_daemon_stops_cleanly_on_sigterm(tmp_path):
    cfg = tmp_path / "svc.toml"
    base = (ROOT / "configs" / "default.toml").read_text()
    base = base.replace("calibration = \"cameras/bebop2.yaml\"", f"calibration = \"{ROOT}/configs/cameras/bebop2.yaml\"")
    base = base.replace("file = \"maps/lab3.toml\"", f"file = \"{ROOT}/configs/maps/lab3.toml\"")
    base = base.replace("udpin:127.0.0.1:14550", f"udpin:127.0.0.1:{free_port()}")
    base = base.replace("udp://127.0.0.1:5600", f"udp://127.0.0.1:{free_port()}")
    base = base.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{free_port()}")
    cfg.write_text(base)
    proc = subprocess.Popen([sys.executable, "-m", "gcs.cli", "run", "--config", str(cfg), "--log-format", "json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        line = ""
        while "service started" not in line and time.monotonic() < deadline:
            line = proc.stderr.readline()
        assert "service started" in line, line
        json.loads(line)  # JSON log lines
        # with no vehicle on the link, it says every 5 s what it is waiting for
        deadline = time.monotonic() + 30
        while "waiting for" not in line and time.monotonic() < deadline:
            line = proc.stderr.readline()
        msg = json.loads(line)["message"]
        assert "waiting_for_link: waiting for an autopilot heartbeat on udpin:127.0.0.1:" in msg, line
        assert "video on udp://127.0.0.1:" in msg, line
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=10)
        stopped_in = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert rc == 0
    assert stopped_in < 5.0, stopped_in  # the documented bound is 2 s; slack for a loaded CI machine


def test_audit_of_a_recorded_flight_finds_the_displaced_tag(tmp_path):
    """Tag 1 installed 10 cm / 5 deg off (configs/scenarios/displaced.toml), unknown to the
    service: ``tagnav audit`` of the recording flags that tag and only that tag (exit 1), its
    estimated displacement is within 2 cm of the truth, and it writes a corrected map and a
    PNG. (One audit: the command line's, at the level and tolerances of the live audit's tests.)"""
    from estimator.tagmap import load_tagmap

    rec = tmp_path / "displaced.tnrec"
    fly_steady("displaced", duration=20.0, mode="tie", overrides={"service.record": str(rec), "audit.enabled": False},
               log=lambda *_: None)
    out = subprocess.run([sys.executable, "-m", "gcs.cli", "audit", str(rec), "--level", "0.01",
                          "--tolerance-m", "0.01", "--tolerance-deg", "1.0", "--json", str(tmp_path / "a.json"),
                          "--out-map", str(tmp_path / "m.toml"), "--png", str(tmp_path / "a.png")],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 1, out.stderr
    rep = json.loads((tmp_path / "a.json").read_text())
    tags = {t["id"]: t for t in rep["tags"]}
    true_d = np.array([0.0564, 0.0, 0.0825])
    print({i: (np.round(np.asarray(t["displacement_m"]) * 100, 2).tolist(), round(t["rotation_deg"], 2), t["p_value"])
           for i, t in tags.items()})
    assert rep["flagged"] == [1]
    assert np.linalg.norm(np.asarray(tags[1]["displacement_m"]) - true_d) < 0.02
    assert abs(tags[1]["rotation_deg"] - 5.0) < 2.0
    assert "MOVED" in out.stdout and (tmp_path / "a.png").stat().st_size > 10_000
    nominal = load_tagmap(ROOT / "configs" / "maps" / "lab3.toml")
    fixed = load_tagmap(tmp_path / "m.toml")
    assert np.linalg.norm(fixed[1].T_it[:3, 3] - nominal[1].T_it[:3, 3] - true_d) < 0.02


def test_port_in_use_exits_with_the_start_error(tmp_path):
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        cfg = tmp_path / "busy.toml"
        cfg.write_text(f'[mavlink]\nurl = "udpin:127.0.0.1:{port}"\n[video]\nsource = "udp://127.0.0.1:{free_port()}"\n'
                       f'[bus]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n')
        out = subprocess.run([sys.executable, "-m", "gcs.cli", "run", "--config", str(cfg), "--duration", "5"],
                             capture_output=True, text=True, timeout=60)
    assert out.returncode == 3, out.stderr
    assert f"udpin:127.0.0.1:{port}" in out.stderr and "Address already in use" in out.stderr

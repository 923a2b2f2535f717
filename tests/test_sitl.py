"""``tagnav sitl``: the harness' own parts offline, and a real flight when a SITL binary is given.

The flight needs an ArduCopter SITL built from ArduPilot's source (docs/setup-ardupilot.md,
"Rehearsing in a real SITL"); CI cannot build it, so it runs only when ``TAGNAV_ARDUCOPTER``
names the binary.
"""
from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from gcs.config import load_config
from gcs.sitl import DEFAULT_SITE, Pattern, dump_toml, service_config
from gcs.sitl_mission import horizontal_limits
from link.sitl import Home, gps_denied_parameters
from link.sitl_truth import LATLON_TO_M, TruthTrack, quat_to_R

ROOT = Path(__file__).resolve().parents[1]
ARDUCOPTER = os.environ.get("TAGNAV_ARDUCOPTER")
PX4 = os.environ.get("TAGNAV_PX4")


def _sim_state(home: Home, t: float):
    """SIM_STATE as ArduPilot's SITL quantises it (SIM_Aircraft.cpp, Location::offset_latlng)."""
    n, e, up = 0.3 * t + 0.1 * np.sin(t), -0.2 * t, 0.5 + 0.05 * np.sin(2 * t)
    msg = SimpleNamespace(lat_int=home.lat_e7 + int(n / LATLON_TO_M),
                          lon_int=home.lon_e7 + int(e / (LATLON_TO_M * home.lon_scale)),
                          alt=np.float32(int(round(home.alt_m * 100) + up * 100) / 100.0),
                          vn=0.3 + 0.1 * np.cos(t), ve=-0.2, vd=-0.1 * np.cos(2 * t), q1=1.0, q2=0.0, q3=0.0, q4=0.0)
    return msg, np.array([n, e, -up])


def test_the_truth_is_rebuilt_inside_the_sitls_centimetre_steps():
    home = Home(47.397742, 8.545594, 488.0)
    track = TruthTrack(home)
    for k in range(500):
        track.add(0.02 * k, _sim_state(home, 0.02 * k)[0])
    err = np.array([track.at(t)[0] - _sim_state(home, t)[1] for t in np.arange(1.0, 9.9, 0.013)])
    # the steps are 1.1 cm north, 0.75 cm east, 1 cm down: rebuilt to about a millimetre
    assert np.abs(err.mean(axis=0)).max() < 0.5e-3
    assert np.abs(err).max() < 2e-3


def test_quaternion_is_body_to_ned():
    yaw = np.radians(30)
    R = quat_to_R([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
    assert np.allclose(R @ [1, 0, 0], [np.cos(yaw), np.sin(yaw), 0])


def test_the_parameters_are_the_gps_denied_ones_of_the_setup_guide():
    text = (ROOT / "docs" / "setup-ardupilot.md").read_text()
    p = gps_denied_parameters(80, 6)
    for name in ("EK3_SRC1_POSXY", "EK3_SRC1_YAW", "VISO_TYPE", "VISO_DELAY_MS", "GPS1_TYPE", "COMPASS_USE"):
        assert f"`{name}`" in text
    assert (p["EK3_SRC1_POSXY"], p["EK3_SRC1_YAW"], p["VISO_TYPE"], p["GPS1_TYPE"]) == (6, 6, 1, 0)
    assert gps_denied_parameters(80, 1)["EK3_SRC1_POSZ"] == 1


def test_the_sitls_serial_ports_date_a_datagram_within_a_millisecond():
    """ArduPilot dates a message on a serial port by its bytes' time at SERIALn_BAUD (10 bits a
    byte over the message and what is buffered behind it: AP_HAL_SITL UARTDriver::
    receive_time_constraint_us). Over the SITL's UDP a datagram arrives whole, so TIMESYNC's
    answer with a VISION_POSITION_ESTIMATE behind it must be dated within 1 ms (Copter's default
    57600 baud: 27 ms early); through a radio profile the port runs at the radio's rate."""
    from gcs.sitl import serial_bauds
    from link.fakevehicle.netem import PROFILES

    def bits_per_s(value):   # AP_SerialManager::map_baudrate
        table = {57: 57600, 115: 115200, 230: 230400, 460: 460800, 921: 921600, 1500: 1500000, 2000: 2000000}
        return value if value > 2000 else table.get(value, value * 1000)

    def early_us(baud_value, nbytes=28, behind=129):   # TIMESYNC, a VISION_POSITION_ESTIMATE behind it
        return 1e6 * 10 / bits_per_s(baud_value) * (nbytes + behind)

    assert early_us(57) > 25_000   # the default the SITL would take
    p = gps_denied_parameters(80, 6, serial_bauds())
    assert early_us(p["SERIAL1_BAUD"]) < 1000 and early_us(p["SERIAL0_BAUD"]) < 1000
    assert bits_per_s(serial_bauds("radio")["SERIAL1_BAUD"]) == PROFILES["radio"].mavlink_up.rate_bps
    assert early_us(serial_bauds("wifi")["SERIAL1_BAUD"]) < 1000


def test_the_service_config_written_for_a_run_validates(tmp_path):
    ports = dict(tagnav=14999, video=5999, bus=7999)
    data = service_config(DEFAULT_SITE, ports, (47.4, 8.5, 488.0), 100.0, {"filter.propagation": "twist-bias"})
    path = tmp_path / "tagnav.toml"
    path.write_text(dump_toml(data))
    assert tomllib.loads(path.read_text()) == data
    cfg = load_config(path)
    assert cfg.video.timestamps == "mapped" and cfg.video.latency_ms == 100.0
    assert cfg.mavlink.url == "udpin:127.0.0.1:14999" and cfg.mavlink.send_odometry is False
    assert cfg.filter.propagation == "twist-bias"


def test_the_pattern_starts_and_ends_at_its_centre_with_matching_velocity():
    pat = Pattern([1.5, 0.0, -0.8], 60.0, 0.0)
    for t in (0.0, 60.0):
        assert np.allclose(pat.at(t)[0], [1.5, 0.0, -0.8])
    ts = np.linspace(0, 60, 6001)
    p = np.array([pat.at(t)[0] for t in ts])
    v = np.array([pat.at(t)[1] for t in ts])
    assert np.allclose(np.gradient(p, ts, axis=0)[1:-1], v[1:-1], atol=2e-3)
    passes = Pattern([1.5, 0.0, -0.8], 20.0, 0.0, speed=2.0, limits=(5.0, 15.0))
    assert max(abs(passes.at(t)[1][1]) for t in np.linspace(0, 20, 2001)) == pytest.approx(2.0, rel=0.01)


def test_the_pass_is_a_target_guided_follows_within_its_limits():
    """The 2 m/s pass as ArduCopter's GUIDED takes it: position, velocity and acceleration agree
    (each the integral of the next), the acceleration and jerk stay within the shaping limits,
    it ends at rest, and a pass those limits cannot fly over its 2 m is refused, saying why."""
    accel, jerk = horizontal_limits({"WPNAV_ACCEL": 500, "PSC_JERK_XY": 10})
    assert (accel, jerk) == (5.0, 10.0)
    assert horizontal_limits({}) == pytest.approx((2.5, 5.0))   # ArduPilot's defaults
    assert horizontal_limits({"WPNAV_ACCEL": 500, "PSC_JERK_XY": 20})[1] == pytest.approx(15.34, abs=0.01)   # snap cap
    accel, jerk = horizontal_limits({"WPNAV_ACCEL": 500, "PSC_JERK_XY": 20})
    passes = Pattern([1.5, 0.0, -0.8], 40.0, 0.0, speed=2.0, limits=(accel, jerk))
    accel, jerk = Pattern.MARGIN * accel, Pattern.MARGIN * jerk
    dt = 1e-3
    ts = np.arange(0.0, 40.0, dt)
    st = [passes.state(t) for t in ts]
    p = np.array([x[0][1] for x in st])
    v = np.array([x[1][1] for x in st])
    a = np.array([x[2][1] for x in st])
    assert np.max(np.abs(np.cumsum(v[:-1]) * dt + p[0] - p[1:])) < 5e-3
    assert np.max(np.abs(np.cumsum(a[:-1]) * dt + v[0] - v[1:])) < 2e-2
    assert np.max(np.abs(v)) == pytest.approx(2.0, rel=1e-3)
    assert np.max(np.abs(a)) <= accel + 1e-9 and np.max(np.abs(np.diff(a))) / dt <= jerk * 1.001
    assert np.ptp(p) == pytest.approx(2.0, abs=1e-6)
    assert abs(v[-1]) < 1e-9 and abs(a[-1]) < 1e-9 and abs(p[-1]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="needs 3.67 m.*GUIDED.s 2.5 m.s\\^2 and 5 m.s\\^3"):   # the defaults: 0.6 x (2.5 m/s^2, 5 m/s^3)
        Pattern([1.5, 0.0, -0.8], 40.0, 0.0, speed=2.0, limits=horizontal_limits({}))


def test_sitl_without_a_binary_is_a_usage_error():
    env = {k: v for k, v in os.environ.items() if k != "TAGNAV_ARDUCOPTER"}
    out = subprocess.run([sys.executable, "-m", "gcs.cli", "sitl"], capture_output=True, text=True, timeout=60,
                         cwd=ROOT, env=env)
    assert out.returncode == 2
    assert "TAGNAV_ARDUCOPTER" in out.stderr


def test_sitl_px4_without_its_binary_or_with_ardupilots_options_is_a_usage_error(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "TAGNAV_PX4"}
    out = subprocess.run([sys.executable, "-m", "gcs.cli", "sitl", "--autopilot", "px4"], capture_output=True,
                         text=True, timeout=60, cwd=ROOT, env=env)
    assert out.returncode == 2 and "TAGNAV_PX4" in out.stderr
    out = subprocess.run([sys.executable, "-m", "gcs.cli", "sitl", "--autopilot", "px4", "--px4", str(tmp_path / "px4"),
                          "--link", "wifi", "--height-source", "baro"], capture_output=True, text=True, timeout=60,
                         cwd=ROOT, env=env)
    assert out.returncode == 2 and "--link" in out.stderr and "--height-source baro" in out.stderr
    out = subprocess.run([sys.executable, "-m", "gcs.cli", "sitl", "--autopilot", "px4", "--px4", str(tmp_path / "px4"),
                          "--workdir", str(tmp_path / "w")], capture_output=True, text=True, timeout=60, cwd=ROOT, env=env)
    assert out.returncode == 2 and "px4" in out.stderr and "not a file" in out.stderr, out.stderr


def test_px4s_truth_and_modes_on_the_wire():
    """HIL_STATE_QUATERNION (lat/lon in 1e-7 deg, altitude in mm, velocity in cm/s) lands in the
    truth in metres; ESTIMATOR_STATUS's ratios in the test-ratio records; PX4's mode numbers are
    its px4_custom_mode.h (main mode in byte 2, sub mode in byte 3)."""
    from pymavlink.dialects.v20 import ardupilotmega as apm

    from link.sitl_px4 import Px4Link, px4_custom_mode, sih_home

    home = sih_home(47.397742, 8.545594, 488.0)
    link = Px4Link(home, 18570)
    try:
        link.clock.observe(10.0, 100.0)   # boot 10 s at host 100 s
        n_e7 = 90   # 1.0 m north
        for k in range(3):
            m = apm.MAVLink_hil_state_quaternion_message(0, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, home.lat_e7 + n_e7,
                                                         home.lon_e7, int(home.alt_m * 1000) + 1500, 50, -20, 10,
                                                         0, 0, 0, 0, 0)
            link._handle(m, 100.0 + 0.02 * k)
        p, v, R = link.truth.at(10.02)
        assert p[0] == pytest.approx(n_e7 * LATLON_TO_M, abs=0.012) and p[2] == pytest.approx(-1.5, abs=0.011)
        assert v == pytest.approx([0.5, -0.2, 0.1]) and R == pytest.approx(np.eye(3))
        link._handle(apm.MAVLink_estimator_status_message(0, 831, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.0, 0.0), 100.1)
        assert link.rec.ekf_status[-1][1:] == (831, pytest.approx(0.1), pytest.approx(0.2), pytest.approx(0.3),
                                              pytest.approx(0.4), pytest.approx(0.5))
    finally:
        link.sock.close()
    assert px4_custom_mode("OFFBOARD") == 6 << 16 and px4_custom_mode("LAND") == (4 << 16) | (6 << 24)


@pytest.mark.skipif(not ARDUCOPTER, reason="TAGNAV_ARDUCOPTER (an ArduCopter SITL binary) not set")
def test_a_real_ekf3_flies_on_tagnav_alone(tmp_path):
    """The real-autopilot done-when, with TagNav up before the SITL boots (as in the field):
    EKF3 within 1 cm RMSE horizontally and 2 cm vertically of the truth, 5 cm at worst, the
    flown path within 5 cm RMSE of the command, no EKF3 alert, landed, the origin reported
    by the vehicle to the end, TagNav's airborne heights within 3 sigma and its pitch error
    not following the pitch rate."""
    from gcs.sitl import fly

    res = fly(ARDUCOPTER, order="tagnav-first", workdir=str(tmp_path), log=lambda *a: None)
    s = res["summary"]
    # scored against the SITL's exact state (SIM2 of its log) over the whole flight
    tr = res["truth"]
    assert tr["error"] is None and tr["sim2_samples"] > 1000
    assert tr["exact_from"] <= res["marks"]["extnav"] and tr["exact_until"] >= res["marks"]["end"]
    assert res["landed"]
    assert not s["ekf_alerts"]
    assert s["ekf_h_rmse_cm"] <= 1.0 and s["ekf_v_rmse_cm"] <= 2.0 and s["ekf_3d_max_cm"] <= 5.0
    assert s["path_rmse_cm"] <= 5.0 and s["path_cross_rmse_cm"] <= 5.0
    assert res["tagnav_final_status"]["mavlink"]["origin"] == "confirmed"
    assert s["tagnav_within_3sigma"][2] >= 0.99
    assert abs(s["tagnav_pitch_rate_corr"]) < 0.3


@pytest.mark.skipif(not PX4, reason="TAGNAV_PX4 (a PX4 px4_sitl_default binary) not set")
def test_a_real_px4_takes_tagnavs_estimates_at_their_capture_time(tmp_path):
    """PX4's own SITL (SIH) with TagNav up before it boots and restarted in the pattern: PX4's
    TIMESYNC converges (EKF2 dates each estimate at its capture, 100 ms and more before its
    arrival), what EKF2 was given is within 5 mm of SIH's truth at that time, its heights stay
    right through the restart's vision reset (no origin: docs/setup-px4.md section 4), TagNav
    within 1 cm, and the vehicle flies the pattern in OFFBOARD and lands. EKF2's own error is
    bounded at 10 cm: SIH's IMU noise (sih.cpp) sets it, docs/setup-px4.md section 6."""
    from gcs.sitl_px4 import fly_px4

    res = fly_px4(PX4, str(DEFAULT_SITE), pattern_s=30.0, restart_tagnav_at=15.0, workdir=str(tmp_path),
                  log=lambda *a: None)
    s = res["summary"]
    assert res["truth"]["error"] is None and res["truth"]["sim2_samples"] > 1000
    assert res["landed"] and not s["ekf_alerts"]
    assert res["ev_dated_before_arrival_ms_p50"] >= 100.0
    assert max(res["ekf2_given"]["rmse_mm"][:2]) <= 5.0
    assert s["tagnav_h_rmse_mm"] <= 10.0 and s["tagnav_v_rmse_mm"] <= 10.0
    assert s["ekf_h_rmse_cm"] <= 10.0 and abs(s["ekf_v_mean_cm"]) <= 2.0
    assert res["tagnav_final_status"]["mavlink"]["origin"] == "none"   # docs/setup-px4.md section 4
    assert res["restart"]["timeline"] and res["summary"]["tagnav_gap_max_ms"] <= 3000.0


def test_the_scoring_finds_an_ekf_height_offset_and_tagnavs_error(tmp_path):
    """The analysis on a synthetic recording: EKF3 4 cm low and 5 mm north, TagNav 2 mm off."""
    import math

    from gcs.sitl_report import analyse as _analyse, plot, summary_table
    from link.sitl import SitlLink, apm

    home = Home(47.397742, 8.545594, 488.0)
    link = SitlLink(home)
    link.close()

    def path(b):
        return np.array([1.5 + 0.2 * math.sin(b), 0.3 * math.sin(0.5 * b), -0.8 + 0.1 * math.sin(0.3 * b)])

    for i in range(3000):
        b = 10 + i * 0.02
        p = path(b)
        v = (path(b + 1e-4) - p) / 1e-4
        link._handle(apm.MAVLink_attitude_message(int(b * 1000), 0, 0, 0, 0, 0, 0), 100 + b + 0.001)
        m = apm.MAVLink_sim_state_message(1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, *v,
                                          home.lat_e7 + int(p[0] / LATLON_TO_M),
                                          home.lon_e7 + int(p[1] / (LATLON_TO_M * home.lon_scale)))
        m.alt = math.floor(48800 - p[2] * 100) / 100
        link._handle(m, 100 + b + 0.0015)
        link._handle(apm.MAVLink_local_position_ned_message(int(b * 1000), p[0] + 0.005, p[1], p[2] + 0.04, 0, 0, 0),
                     100 + b + 0.002)
        if i % 2 == 0:
            cov = [0.0] * 21
            cov[0] = cov[6] = cov[11] = 1e-5
            q = path(b - 0.1) + 0.002
            link._handle(apm.MAVLink_vision_position_estimate_message(int((b - 0.1) * 1e6), *q, 0, 0, 0, cov, 0),
                         100 + b)
        if i % 10 == 0:
            link._handle(apm.MAVLink_ekf_status_report_message(0x1FF, 0.1, 0.2, 0.3, 0.05, 0, 0), 100 + b)
    link._handle(apm.MAVLink_statustext_message(2, b"EKF3 lane switch 1", 0, 0), 100 + 30)
    marks = dict(extnav=12.0, armed=20.0, pattern=25.0, hold=60.0, land=65.0, end=70.0)
    cmd = np.array([(b, *path(b)) for b in np.arange(25, 60, 0.1)])
    res = dict(site="x", height_source="vision", order="sitl-first", params={}, service_overrides={},
               pattern_s=35, marks=marks, landed=True)
    res.update(_analyse(link, None, cmd, marks))
    s = res["summary"]
    assert s["ekf_v_mean_cm"] == pytest.approx(4.0, abs=0.1)
    assert s["ekf_h_rmse_cm"] == pytest.approx(0.5, abs=0.1)
    assert s["tagnav_h_rmse_mm"] == pytest.approx(2.0 * math.sqrt(2), abs=0.5)
    assert s["path_rmse_cm"] < 0.2 and s["path_cross_rmse_cm"] <= s["path_rmse_cm"] + 1e-9
    assert s["path_lag_ms"] == 0.0
    ahead = _analyse(link, None, np.array([(b, *path(b + 0.12)) for b in np.arange(25, 60, 0.1)]), marks)["summary"]
    assert ahead["path_lag_ms"] == pytest.approx(120.0) and ahead["path_rmse_cm"] > 3 * ahead["path_cross_rmse_cm"]
    assert s["ekf_alerts"] == ["EKF3 lane switch 1"]
    assert "4.00" in summary_table(res)
    plot(res, str(tmp_path / "f.png"))
    assert (tmp_path / "f.png").stat().st_size > 10_000


def test_the_time_of_validity_is_read_from_each_estimates_own_frame():
    """A 2 m/s pass along east, frames every 33 ms (30 Hz), TagNav's estimates right for the
    frame's capture but stamped 19 ms before it. The capture nearest to the stamp is the frame
    before (14 ms earlier): the report must find the frame each estimate was made from (-19 ms),
    the shift that makes them valid (+19 ms), and nothing left once it is applied."""
    import math

    from gcs.sitl_report import analyse as _analyse
    from link.sitl import SitlLink, apm

    home = Home(47.397742, 8.545594, 488.0)
    link = SitlLink(home)
    link.close()

    def path(b):   # back and forth over 2 m at up to 2 m/s, 1.5 m north, 0.8 m up
        return np.array([1.5, (2.0 / math.pi) * math.sin(math.pi * b), -0.8])

    for i in range(2000):
        b = 10 + i * 0.02
        p = path(b)
        v = (path(b + 1e-5) - path(b - 1e-5)) / 2e-5
        link._handle(apm.MAVLink_attitude_message(int(round(b * 1000)), 0, 0, 0, 0, 0, 0), 100 + b + 0.001)
        m = apm.MAVLink_sim_state_message(1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, *v,
                                          home.lat_e7 + int(p[0] / LATLON_TO_M),
                                          home.lon_e7 + int(p[1] / (LATLON_TO_M * home.lon_scale)))
        m.alt = math.floor(48800 - p[2] * 100) / 100
        link._handle(m, 100 + b + 0.0015)
    frames = [(10.5 + k / 30, k * 33333) for k in range(1000)]
    cov = [0.0] * 21
    cov[0] = cov[6] = cov[11] = 1e-6
    for cap, _ in frames:
        q = path(cap)
        link._handle(apm.MAVLink_vision_position_estimate_message(int(round((cap - 0.019) * 1e6)), *q, 0, 0, 0, cov, 0),
                     100 + cap + 0.1)
    camera = SimpleNamespace(frames=frames, render_ms=[], late=0)
    marks = dict(extnav=10.2, armed=10.4, pattern=11.0, hold=40.0, land=42.0, end=45.0)
    s = _analyse(link, camera, np.zeros((0, 4)), marks)["summary"]
    assert s["tagnav_usec_minus_capture_ms_median"] == pytest.approx(-19.0, abs=0.5)
    assert s["tagnav_valid_minus_usec_ms"] == pytest.approx(19.0, abs=1.0)
    assert s["tagnav_along_track_ms"] == pytest.approx(19.0, abs=1.0)
    assert s["tagnav_h_rmse_mm"] > 15.0   # 19 ms at up to 2 m/s, at the stamp
    # what is left is the truth's own rebuild inside SIM_STATE's 1 cm steps at 2 m/s
    assert s["tagnav_h_rmse_at_valid_mm"] < 0.2 * s["tagnav_h_rmse_mm"]
    assert s["tagnav_frame_estimates"] >= 0.95 * len([f for f in frames if 11.0 <= f[0] - 0.019 <= 42.0])


def test_the_attitude_lag_is_measured_against_the_true_rate():
    """TagNav's pitch 15 ms behind a 1 Hz pitch swing gives a lag of 15 ms and a correlation
    near -1; on time (noise only) it gives no correlation."""
    import math

    from gcs.sitl_report import attitude_lag

    def R_of(t):
        p = 0.1 * math.sin(2 * math.pi * t)
        r = 0.05 * math.sin(2 * math.pi * 0.7 * t)
        cr, sr, cp, sp = math.cos(r), math.sin(r), math.cos(p), math.sin(p)
        Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        return Ry @ Rx, (r, p)

    truth = SimpleNamespace(at=lambda t, max_extrapolate_s=0.0: (None, None, R_of(t)[0]))
    t = np.arange(0.0, 20.0, 1 / 15)
    late = np.array([R_of(tk - 0.015)[1] for tk in t])
    out = attitude_lag(truth, t, late)
    assert out["tagnav_pitch_lag_ms"] == pytest.approx(15.0, abs=1.0)
    assert out["tagnav_roll_lag_ms"] == pytest.approx(15.0, abs=1.0)
    assert out["tagnav_pitch_rate_corr"] < -0.95
    rng = np.random.default_rng(0)
    on_time = np.array([R_of(tk)[1] for tk in t]) + rng.normal(0, 0.002, (len(t), 2))
    out = attitude_lag(truth, t, on_time)
    assert abs(out["tagnav_pitch_rate_corr"]) < 0.2 and abs(out["tagnav_pitch_lag_ms"]) < 2.0


def test_baro_heights_are_moved_to_tagnavs_height_on_the_ground():
    """With the barometer as EKF3's height source the harness sets BARO_ALT_OFFSET to the
    height TagNav reads on the ground, after the field-elevation datum reset."""
    from gcs.sitl import _baro_alt_offset

    sent = []
    rec = SimpleNamespace(vision=[(10.0 + 0.05 * i, None, 0.0, 0.0, -0.105 + 0.001 * (i % 3 - 1)) for i in range(60)],
                          ekf_pos=[(13.0, 0.0, 0.0, -0.104)])
    link = SimpleNamespace(rec=rec, texts=lambda: ["Field Elevation Set: 488m"], boot_now=lambda: 13.0,
                           param_set=lambda name, value: sent.append((name, value)))
    h = _baro_alt_offset(link, log=lambda *a: None, settle_s=1.0)
    assert h == pytest.approx(0.105, abs=1e-6)
    assert sent == [("BARO_ALT_OFFSET", 0.105)]


def test_the_sitls_present_follows_its_lag_where_the_least_lag_does_not():
    """A SITL that falls 10 ms behind the wall clock: the least-lag mapping keeps its punctual
    moments, the present is where the SITL is."""
    from link.sitl import BootClock

    c = BootClock()
    for i in range(100):   # punctual: boot b arrives at host 100 + b
        c.observe(i * 0.02, 100.0 + i * 0.02)
    for i in range(100, 110):   # behind by 10 ms
        c.observe(i * 0.02, 100.01 + i * 0.02)
    h = 100.01 + 109 * 0.02 + 0.005
    assert c.to_boot(h) == pytest.approx(109 * 0.02 + 0.015, abs=1e-9)
    assert c.present(h) == pytest.approx(109 * 0.02 + 0.005, abs=1e-9)


def test_the_cameras_stamps_count_the_sitls_clock():
    """A SITL running 400 ppm slow against the host: the camera's stamps advance with the
    SITL's time, not the host's (a real camera and autopilot agree within 100 ppm, the bound
    of the service's clock map), and a frame whose SITL time did not advance gets none."""
    from link.sitl_camera import SitlCamera

    cam = SimpleNamespace(_pts0=None, frames=[])
    b = [5.0 + k * (1 / 15) * (1 - 400e-6) for k in range(900)]   # 60 s of host time at 15 Hz
    pts = []
    for bk in b:
        p = SitlCamera.pts_us(cam, bk)
        pts.append(p)
        cam.frames.append((bk, p))
    assert pts[-1] == pytest.approx((b[-1] - b[0]) * 1e6, abs=1)
    assert pts[-1] < 899 / 15 * 1e6 - 20_000   # the host's clock would be 24 ms further
    assert SitlCamera.pts_us(cam, b[-1]) is None


def test_cross_track_is_the_distance_to_the_paths_geometry_not_to_its_time():
    """A vehicle 0.4 s behind a 2 m/s pass and 1 cm beside it: 80 cm from the command at the
    same time, 1 cm from the commanded path (cross-track); off the ends, the distance to the end."""
    from gcs.sitl_report import cross_track

    t = np.arange(0.0, 1.0, 0.01)
    cmd = np.stack([np.zeros_like(t), -1.0 + 2.0 * t, np.full_like(t, -0.8)], axis=1)
    flown = np.stack([np.full_like(t, 0.01), -1.0 + 2.0 * np.clip(t - 0.4, 0, None), np.full_like(t, -0.8)], axis=1)
    assert np.linalg.norm(flown - cmd, axis=1)[50] == pytest.approx(0.8, abs=1e-3)
    assert np.allclose(cross_track(flown, cmd), 0.01, atol=1e-9)
    assert cross_track(np.array([[0.0, 1.98 + 0.03, -0.8]]), cmd)[0] == pytest.approx(0.03 + 1.98 - cmd[-1, 1], abs=1e-9)


def test_ctrl_c_ends_tagnav_sitl_with_its_sitl_and_its_service(tmp_path):
    """SIGINT to ``tagnav sitl`` (Ctrl-C: the SITL and ``tagnav run`` are in sessions of their own,
    so only the harness gets it) while it waits for the SITL: it stops the SITL and the service
    and exits with 130, leaving no process behind. The SITL is a stand-in that never speaks."""
    import signal
    import time

    fake = tmp_path / "arducopter"
    fake.write_text("#!/bin/sh\necho $$ > sitl.pid\nexec sleep 600\n")   # its cwd is the workdir
    fake.chmod(0o755)
    parm = tmp_path / "copter.parm"
    parm.write_text("")
    work = tmp_path / "work"
    # -X faulthandler: a harness that does not end is sent SIGABRT, and every thread's stack is in the failure.
    # Started with SIGINT ignored, as a background job of a script (or of this suite's runner) starts it
    proc = subprocess.Popen([sys.executable, "-X", "faulthandler", "-m", "gcs.cli", "sitl", "--arducopter", str(fake), "--defaults", str(parm),
                             "--workdir", str(work), "--plot", ""], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, cwd=ROOT, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        deadline = time.monotonic() + 90
        log = work / "tagnav.log"
        while time.monotonic() < deadline and not ((work / "sitl.pid").exists() and log.exists()
                                                     and "service started" in log.read_text()):
            assert proc.poll() is None, proc.communicate()[0]
            time.sleep(0.2)
        sitl_pid = int((work / "sitl.pid").read_text())
        tagnav_pid = int(log.read_text().split("starting: pid ", 1)[1].split(",", 1)[0])
        t_int = time.monotonic()
        proc.send_signal(signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGABRT)
            pytest.fail("tagnav sitl still running 60 s after SIGINT; its threads:\n" + proc.communicate(timeout=10)[0])
        print(f"tagnav sitl ended {time.monotonic() - t_int:.2f} s after SIGINT")
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, out
    assert "signal SIGINT: shutting down" in log.read_text()
    for pid in (sitl_pid, tagnav_pid):
        assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text(), pid


def test_a_restarts_timeline_runs_from_the_old_runs_last_estimate_to_the_new_runs_first():
    from datetime import datetime

    from gcs.sitl_report import restart_table, restart_timeline

    w2b = 100.0 - datetime(2026, 1, 2, 3, 4, 5).timestamp()   # wall 03:04:05.000 is boot 100 s

    def line(ms: int, text: str) -> str:
        return f"2026-01-02 03:04:{5 + ms // 1000:02d},{ms % 1000:03d} INFO {text}"

    log = [line(-60000, "tagnav: starting: pid 1, 0.70 s after the process started (interpreter and imports)"),
           line(-59000, "tagnav.service: state initializing -> tracking: initialised from 3 tag(s) by PnP"),
           line(20, "tagnav: signal SIGINT: shutting down"), line(140, "tagnav: stopped in 0.12 s; final status: {}"),
           line(1300, "tagnav: starting: pid 2, 0.90 s after the process started (interpreter and imports)"),
           line(1550, "tagnav: service built (camera, map, detector, filter) in 0.25 s"),
           line(1560, "tagnav.service: service started: video udp://127.0.0.1:1"),
           line(1590, "link.mavlink: mavlink: vehicle: system 1 component 1 at 127.0.0.1:2 (from its heartbeat; pinned)"),
           line(2300, "tagnav.video: video udp://127.0.0.1:1: MPEG-TS from 127.0.0.1:3"),
           line(2400, "tagnav.service: state initializing -> tracking: initialised from 3 tag(s) by PnP")]
    vision = [(99.80 + 0.066 * k, 99.92 + 0.066 * k) for k in range(3)] + [(102.33, 102.45), (102.40, 102.52)]
    restart = dict(wall_to_boot_s=w2b, signal=100.06, exited=100.35, spawned=100.40)
    tl = restart_timeline(log, restart, vision)
    names = [n for n, _ in tl]
    assert names[0] == "old run: last estimate, its capture (usec)" and names[-1] == "new run: first estimate, its arrival"
    at = dict(tl)
    assert at["old run: last estimate, its capture (usec)"] == 99.80 + 0.132
    assert abs(at["old run: service stopped (its log)"] - 100.14) < 1e-6   # the old run's first start is not its stop
    assert abs(at["new run: interpreter and imports done"] - 101.30) < 1e-6   # the second start, not the first
    assert abs(at["new run: filter initialised by PnP (a key frame decoded)"] - 102.40) < 1e-6
    assert at["new run: first estimate, its capture (usec)"] == 102.33
    assert [t for _, t in tl] == sorted(t for _, t in tl)
    table = restart_table(dict(restart=dict(restart, timeline=tl)))
    assert "new run: the first video datagram" in table and "2398 ms" in table   # 102.33 - 99.932


def test_the_attitude_rates_error_is_measured_per_axis_after_the_best_shift():
    """ATTITUDE's rates against the truth's body rates: a vehicle rolling at 1 rad/s x sin(2t),
    its rates reported 12 ms late with 0.02 rad/s of noise on the roll axis alone."""
    from gcs.sitl_report import body_rate_rms

    def R_of(tk):
        roll = -0.5 * np.cos(2 * tk)   # d roll / dt = sin(2 t)
        c, s = np.cos(roll), np.sin(roll)
        return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])

    truth = SimpleNamespace(at=lambda tk, max_extrapolate_s=0.0: (None, None, R_of(tk)))
    rng = np.random.default_rng(4)
    t = np.arange(1.0, 21.0, 0.02)
    pqr = np.column_stack([np.sin(2 * (t - 0.012)) + rng.normal(0, 0.02, len(t)), np.zeros(len(t)), np.zeros(len(t))])
    rms = body_rate_rms(truth, t, pqr, 0.012)
    assert rms[0] == pytest.approx(np.degrees(0.02), rel=0.15)
    assert rms[1] < 0.01 and rms[2] < 0.01
    late = body_rate_rms(truth, t, pqr, 0.0)   # the 12 ms not taken off: 0.012 x 2 cos(2 t) more
    assert late[0] == pytest.approx(np.hypot(rms[0], np.degrees(0.012 * 2 / np.sqrt(2))), rel=0.1)

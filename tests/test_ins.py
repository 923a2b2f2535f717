"""The gps-denied autopilot's navigation (link/fakevehicle/ins.py), in simulated time.

Its IMU is checked against the trajectory it samples, its dead reckoning against its own
covariance over seeds, and its vision fusion (time of validity, covariance) against the truth.
"""
import math

import numpy as np
import pytest

from estimator import lie
from estimator.frames import map_to_ned
from estimator.imu import GRAVITY, ICM42688P
from link.fakevehicle.ins import GpsDeniedIns, ImuSimulator, InsOptions
from link.fakevehicle.scenario import HoverTrajectory, load_scenario

T_NED_MAP = map_to_ned()


@pytest.fixture(scope="module")
def sls():
    return load_scenario("sls")


def truth_ned(traj, t):
    """(position, velocity, C_nb) in NED at flight time t."""
    T = traj.pose(t)
    v, _ = traj.twist(t)
    C_iv = T[:3, :3].T
    R = T_NED_MAP[:3, :3]
    return R @ (-C_iv @ T[:3, 3]) + T_NED_MAP[:3, 3], R @ C_iv @ v, R @ C_iv


def test_imu_reads_gravity_at_rest_and_integrates_to_the_trajectory(sls):
    hover = HoverTrajectory([0.0, -2.0, 1.5], duration=5.0)
    imu = ImuSimulator(hover, 5.0, noise=ICM42688P, bias_scale=0.0)
    t, acc, gyro = imu.next_samples(1.0)
    assert t.size == 201 and np.allclose(np.diff(t), 0.005)
    # level, still: specific force (0, 0, -g) in FRD, up to the white noise
    assert np.allclose(acc.mean(axis=0), [0.0, 0.0, -GRAVITY], atol=3e-3)   # 4 sigma of a mean of 201
    assert np.allclose(gyro.mean(axis=0), 0.0, atol=2.5e-4)
    # noise-free strapdown of the SLS flight's samples reproduces its velocity
    _, f, w = ImuSimulator(sls.trajectory, sls.duration).truth(np.arange(0, 4001) / 1000.0)
    p, v, C = truth_ned(sls.trajectory, 0.0)
    for k in range(4000):
        dt = 1e-3
        a = C @ (0.5 * (f[k] + f[k + 1])) + np.array([0, 0, GRAVITY])
        C = C @ lie.so3_exp(0.5 * dt * (w[k] + w[k + 1]))
        v = v + a * dt
    p_t, v_t, C_t = truth_ned(sls.trajectory, 4.0)
    assert np.linalg.norm(v - v_t) < 2e-3
    assert np.linalg.norm(lie.so3_log(C_t.T @ lie.project_to_rotation(C))) < 1e-3


def test_dead_reckoning_drifts_as_its_covariance_says(sls):
    """Without vision: metres after 5 s from the datasheet's zero-g tolerance (0.5 b_a t^2 ~ 2.5 m
    at 20 mg), and the error normalised by the covariance of an INS matched to its sensor (the
    datasheet's noise as process noise) is chi-square(3) over seeds."""
    opt = InsOptions(bias_scale=1.0, acc_process_noise=None, gyro_process_noise=None, acc_bias_process_noise=0,
                     gyro_bias_process_noise=0)
    nees, errs = [], []
    for seed in range(12):
        ins = GpsDeniedIns(sls.trajectory, sls.duration, T_NED_MAP, opt, seed=seed)
        ins.advance_to(5.0)
        s = ins.state()
        p, _, _ = truth_ned(sls.trajectory, s["t"])
        e = s["position_ned"] - p
        errs.append(np.linalg.norm(e))
        nees.append(float(e @ np.linalg.solve(s["P"][:3, :3], e)))
    expected = 0.5 * ICM42688P.accel_bias_sigma * 5.0 ** 2 * math.sqrt(3)
    assert 0.3 * expected < np.median(errs) < 3 * expected
    # 12 samples of chi-square(3): mean 3, the mean's 99.9 % band is about [1.3, 5.4]
    assert 1.0 < np.mean(nees) < 6.0


def fly_with_vision(sls, seed=3, seconds=20.0, rate=30.0, latency=0.06, sigma=0.01, error=None, opt=None):
    """Vision at ``rate`` valid ``latency`` before it is fused; ``error(t)`` added to its position."""
    rng = np.random.default_rng(seed)
    ins = GpsDeniedIns(sls.trajectory, sls.duration, T_NED_MAP, opt, seed=seed)
    cov = np.diag([sigma ** 2] * 3 + [math.radians(1.0) ** 2] * 3)
    out = dict(t=[], pos_err=[], vel_err=[], sent=[], sigma_v=[], results=[])
    for k in range(1, int(seconds * rate)):
        t = k / rate
        ins.advance_to(t)
        tv = t - latency
        if tv >= 0:
            p, _, C = truth_ned(sls.trajectory, tv)
            e = np.zeros(3) if error is None else error(tv)
            rpy = lie.rotation_to_euler_zyx(C) + rng.normal(scale=math.radians(1.0), size=3)
            out["results"].append(ins.fuse_vision(tv, p + e + rng.normal(scale=sigma, size=3), rpy, cov, 0))
            out["sent"].append(e)
        else:
            out["sent"].append(np.zeros(3))
        s = ins.state()
        p, v, _ = truth_ned(sls.trajectory, s["t"])
        out["t"].append(s["t"])
        out["pos_err"].append(s["position_ned"] - p)
        out["vel_err"].append(s["velocity_ned"] - v)
        out["sigma_v"].append(np.sqrt(np.diag(s["P"])[3:6]))
    return ins, {k: np.array(v) for k, v in out.items() if k != "results"} | {"results": out["results"]}


def test_vision_at_30_hz_bounds_the_error(sls):
    """1 cm vision at 30 Hz, 60 ms late, fused at its time of validity: the INS stays on the
    truth (a few mm) and its velocity too; none is refused."""
    ins, r = fly_with_vision(sls)
    after = r["t"] > 3.0
    pos = np.linalg.norm(r["pos_err"][after], axis=1)
    vel = np.linalg.norm(r["vel_err"][after], axis=1)
    assert np.sqrt(np.mean(pos ** 2)) < 0.015 and pos.max() < 0.05
    assert np.sqrt(np.mean(vel ** 2)) < 0.03
    assert set(r["results"]) == {"fused"} and ins.counters.vision_late == 0
    # the error is inside what the INS says (per axis, 3 sigma, most of the time)
    assert np.mean(np.abs(r["vel_err"][after]) <= 3 * r["sigma_v"][after]) > 0.9


def test_fusing_at_the_time_of_validity_beats_fusing_at_arrival(sls):
    """The same 150 ms late vision stamped with its arrival time instead: a moving vehicle's
    INS is pulled toward where it was, so its error is larger than with the time of validity."""
    _, good = fly_with_vision(sls, latency=0.15, seconds=12.0)
    lag = lambda t: truth_ned(sls.trajectory, t)[0] - truth_ned(sls.trajectory, t + 0.15)[0]  # noqa: E731
    _, bad = fly_with_vision(sls, latency=0.0, seconds=12.0, error=lambda t: lag(t - 0.15))
    after = good["t"] > 3.0
    rms = lambda e: float(np.sqrt(np.mean(np.sum(e[after] ** 2, axis=1))))  # noqa: E731
    assert rms(good["pos_err"]) < 0.5 * rms(bad["pos_err"])


def test_reported_velocity_error_follows_the_vision_it_receives(sls):
    """A vision error wandering by +-5 cm (period 4 s) drags the INS along: its velocity error
    is the error's rate of change (what a filter fed this velocity gets back of its own error)."""
    A, T = 0.05, 4.0
    err = lambda t: np.array([A * math.sin(2 * math.pi * t / T), 0.0, 0.0])  # noqa: E731
    _, r = fly_with_vision(sls, seconds=16.0, sigma=0.003, error=err)
    after = r["t"] > 4.0
    rate = A * 2 * math.pi / T * np.cos(2 * math.pi * (r["t"][after] - 0.06) / T)
    ve = r["vel_err"][after, 0]
    corr = float(np.corrcoef(ve, rate)[0, 1])
    assert corr > 0.7
    assert 0.3 < np.std(ve) / np.std(rate) < 1.5
    # and its position follows the vision's error, not the truth
    pe = r["pos_err"][after, 0]
    assert float(np.corrcoef(pe, r["sent"][after, 0])[0, 1]) > 0.8


def test_late_future_and_bad_vision_are_refused_and_counted(sls):
    ins = GpsDeniedIns(sls.trajectory, sls.duration, T_NED_MAP, seed=0)
    ins.advance_to(2.0)
    p, _, C = truth_ned(sls.trajectory, 1.0)
    rpy = lie.rotation_to_euler_zyx(C)
    assert ins.fuse_vision(1.0, p, rpy) == "late"          # older than the 0.5 s history
    assert ins.fuse_vision(2.5, p, rpy) == "future"
    assert ins.fuse_vision(1.9, [np.nan, 0, 0], rpy) == "bad"
    p, _, C = truth_ned(sls.trajectory, 1.9)
    assert ins.fuse_vision(1.9, p, lie.rotation_to_euler_zyx(C)) == "fused"
    assert ins.fuse_vision(1.95, p + [3.0, 0, 0], lie.rotation_to_euler_zyx(C)) == "gated"
    c = ins.counters
    assert (c.vision_late, c.vision_future, c.vision_bad, c.vision_fused, c.vision_gated) == (1, 1, 1, 1, 1)
    with pytest.raises(ValueError, match="InsOptions.history_s"):
        InsOptions(history_s=0)

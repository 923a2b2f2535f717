"""Scenarios: trajectories consistent with the motion model, eq. [16] sampling, measurements."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from estimator import lie
from estimator.camera import Camera
from estimator.tagmap import tag_corners
from link.fakevehicle.scenario import (
    CircleTrajectory, HoverTrajectory, LineTrajectory, ScenarioError, WaypointTrajectory,
    load_scenario, parse_scenario, sample_tag_poses, simulate_measurements, tagmap_with_install,
)

SHIPPED = ["sls", "sll", "3dc"]
REPO = Path(__file__).resolve().parents[1]


def _integrate(traj, t):
    """Motion model eq. [8]: T_vi(k) = exp(-dt varpi^) T_vi(k-1), twist sampled mid-interval."""
    dt = np.diff(t)
    v, w = traj.twist(t[:-1] + dt / 2)
    Xi = lie.se3_exp(-dt[:, None] * np.concatenate([v, w], axis=-1))
    T = traj.pose(t[0])
    out = [T]
    for k in range(len(dt)):
        T = Xi[k] @ T
        out.append(T)
    return np.stack(out)


def _max_pose_error(T_a, T_b):
    return np.abs(lie.se3_log(T_a @ lie.se3_inverse(T_b))).max()


EXTRA = {
    "hover": HoverTrajectory([0.3, -2.0, 1.4], 20.0, yaw_deg=10.0, wobble_deg=(2.0, 1.0), wobble_period=5.0),
    "waypoints": WaypointTrajectory([[0, -1, -2, 1.5, 0], [5, 0, -2.5, 1.2, 20], [12, 1, -1.8, 1.6, -15]],
                                    wobble_deg=(1.0, 1.0)),
    "circle-fixed-yaw": CircleTrajectory([0, -2.5, 1.5], 1.0, 1.0, 20.0, z_amplitude=0.2, z_cycles=2.0),
    "line-cosine": LineTrajectory([-1.5, -2, 1.5], [1.5, -2, 1.0], 2, 20.0, profile="cosine",
                                  look_at=[0, 0, 1.5]),
}


def _all_trajectories():
    out = {name: load_scenario(name).trajectory for name in SHIPPED}
    out.update(EXTRA)
    return out


@pytest.mark.parametrize("name", SHIPPED + list(EXTRA))
def test_twist_integrated_through_motion_model_reproduces_poses(name):
    traj = _all_trajectories()[name]
    D = traj.duration
    errs = []
    for rate in (30.0, 300.0):
        t = np.linspace(0.0, D, int(round(D * rate)) + 1)
        errs.append(_max_pose_error(_integrate(traj, t), traj.pose(t)))
    # At the filter's 30 Hz the whole flight drifts by well under a millimetre / milliradian,
    assert errs[0] < 1e-4, errs
    # and the error is the midpoint rule's O(dt^2), so the twist is the pose's exact derivative.
    assert errs[1] < max(errs[0] / 50.0, 1e-12), errs


@pytest.mark.parametrize("name", SHIPPED + list(EXTRA))
def test_twist_matches_central_difference_of_pose(name):
    traj = _all_trajectories()[name]
    t = np.linspace(0.05, traj.duration - 0.05, 97)
    h = 1e-4
    fd = lie.se3_log(lie.se3_inverse(traj.pose_iv(t - h)) @ traj.pose_iv(t + h)) / (2 * h)
    v, w = traj.twist(t)
    assert np.abs(fd - np.concatenate([v, w], axis=-1)).max() < 1e-7
    # body velocity is C_vi dr/dt: its norm is the speed along the path
    dr = (traj.position(t + h) - traj.position(t - h)) / (2 * h)
    np.testing.assert_allclose(np.linalg.norm(v, axis=-1), np.linalg.norm(dr, axis=-1), atol=1e-7)


def test_pose_is_map_to_vehicle_frd_facing_the_wall():
    sc = load_scenario("sls")
    T_vi = sc.trajectory.pose(0.0)
    C_iv = T_vi[:3, :3].T
    np.testing.assert_allclose(C_iv[:, 0], [0, 1, 0], atol=1e-12)   # forward = +y_map (the wall)
    np.testing.assert_allclose(C_iv[:, 2], [0, 0, -1], atol=1e-12)  # down = -z_map
    np.testing.assert_allclose(-C_iv @ T_vi[:3, 3], [-1.5, -2.0, 1.5], atol=1e-12)
    # the line: 4 legs of 3 m, turning at rest
    p = sc.trajectory.position(np.array([0.0, 15.0, 30.0, 45.0, 60.0]))
    np.testing.assert_allclose(p[:, 0], [-1.5, 1.5, -1.5, 1.5, -1.5], atol=1e-12)
    v, _ = sc.trajectory.twist(np.array([0.0, 15.0, 30.0]))
    np.testing.assert_allclose(v, 0.0, atol=1e-12)


def test_circle_radius_and_centre():
    sc = load_scenario("3dc")
    p = sc.trajectory.position(np.linspace(0, 60, 601))
    np.testing.assert_allclose(np.hypot(p[:, 0], p[:, 1] + 2.5), 1.0, atol=1e-12)
    assert p[:, 2].min() < 1.3 and p[:, 2].max() > 1.7


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_scenario_keeps_a_tag_in_view(name):
    """The paper's assumption, on the true mount, for the nominal map and all-high draws."""
    sc = load_scenario(name)
    t = sc.times()
    assert len(t) == int(round(sc.duration * sc.rate_hz)) + 1 and sc.rate_hz == 30.0
    assert 50.0 <= sc.duration <= 70.0
    T_vi = sc.trajectory.pose(t)
    ids = sc.tagmap.ids
    T_bar, _, sizes = sc.tagmap.arrays(ids)
    rng = np.random.default_rng(3)
    spec = sc.install["extreme" if "extreme" in sc.install else "all-high"]
    T_true = sample_tag_poses(sc.tagmap, spec.ids, spec.Sigma, rng, 10)
    tags = np.concatenate([T_bar[None], T_true])                       # (11, M, 4, 4)
    _, vis = simulate_measurements(sc.camera, sc.T_cv_true, T_vi[:, None], tags[None], sizes, 0.0, rng)
    assert vis.shape == (len(t), 11, 3)
    assert vis.any(axis=-1).all(), f"{name}: no tag in view at t = {t[~vis.any(-1).all(-1)][:3]}"


def test_sampled_installation_errors_have_the_configured_covariance():
    sc = load_scenario("3dc")
    rng = np.random.default_rng(11)
    n = 20000
    for level in ("single-high", "all-low", "extreme"):
        spec = sc.install[level]
        T = sample_tag_poses(sc.tagmap, spec.ids, spec.Sigma, rng, n)
        assert T.shape == (n, len(spec.ids), 4, 4)
        T_bar = np.stack([sc.tagmap[i].T_it for i in spec.ids])
        eps = lie.se3_log(T @ lie.se3_inverse(T_bar))                 # left, world frame: eq. [16]
        for m in range(len(spec.ids)):
            S = spec.Sigma[m]
            C = np.cov(eps[:, m].T)
            sd = np.sqrt(np.outer(np.diag(S), np.diag(S)) + S * S) / np.sqrt(n)   # std of a sample covariance
            assert np.all(np.abs(C - S) <= 5 * sd + 1e-15), (level, m, C, S)
            np.testing.assert_allclose(eps[:, m].mean(0), 0.0, atol=5 * np.sqrt(np.diag(S).max() / n) + 1e-15)
    # the paper's in-plane levels leave the wall normal (world y) and the other angles untouched
    spec = sc.install["all-high"]
    eps = lie.se3_log(sample_tag_poses(sc.tagmap, spec.ids, spec.Sigma, rng, 100)
                      @ lie.se3_inverse(np.stack([sc.tagmap[i].T_it for i in spec.ids])))
    np.testing.assert_allclose(eps[..., [1, 3, 5]], 0.0, atol=1e-12)
    np.testing.assert_allclose(np.degrees(eps[..., 4]).std(), 5.0, rtol=0.15)


def test_paper_levels_as_configured():
    sc = load_scenario("sls")
    assert {"all-high", "all-low", "single-high", "single-low"} <= set(sc.install)
    assert sc.install["single-low"].ids == (1,) and sc.install["all-high"].ids == (0, 1, 2)
    np.testing.assert_allclose(np.sqrt(np.diag(sc.install["all-high"].Sigma[0])),
                               [0.05, 0, 0.05, 0, np.radians(5), 0], atol=1e-15)
    tie_map = tagmap_with_install(sc.tagmap, sc.install["single-high"])
    assert np.all(tie_map[0].Sigma == 0) and tie_map[1].Sigma[0, 0] == pytest.approx(0.05 ** 2)
    assert np.all(sc.tagmap[1].Sigma == 0)      # the nominal map is not modified
    ext = load_scenario("3dc").install["extreme"]
    np.testing.assert_allclose(np.sqrt(np.diag(ext.Sigma[2])), [0.05] * 3 + [np.radians(5)] * 3)


def test_tag_frame_levels_are_about_the_tag_centre():
    """frame = "tag": sampled errors move each tag about its own centre, in its own axes."""
    sc = load_scenario("sls")
    spec = sc.install["all-high-tag"]
    T = sample_tag_poses(sc.tagmap, spec.ids, spec.Sigma, np.random.default_rng(0), 4000)
    for k, i in enumerate(spec.ids):
        T_bar = sc.tagmap[i].T_it
        eps_t = lie.se3_log(lie.se3_inverse(T_bar) @ T[:, k])      # right, tag-frame error
        sd = eps_t.std(axis=0)
        np.testing.assert_allclose(sd, [0.05, 0.05, 0, 0, 0, np.radians(5)], rtol=0.05, atol=1e-9)


def test_sll_truth_mount_differs_from_nominal():
    sll, sls = load_scenario("sll"), load_scenario("sls")
    assert np.all(sls.T_cv_true == sls.T_cv)
    d = lie.se3_log(sll.T_cv_true @ lie.se3_inverse(sll.T_cv))
    np.testing.assert_allclose(d, sll.mount_error, atol=1e-12)
    assert 0.005 < np.linalg.norm(d[:3]) < 0.05 and sll.sigma_v > sls.sigma_v
    # forward camera: the optical axis is the body x axis
    np.testing.assert_allclose(sls.T_cv[:3, :3].T[:, 2], [1, 0, 0], atol=1e-12)


def test_simulated_corners_are_the_pinhole_projection_with_pixel_noise():
    cam = Camera(np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]), 640, 480)
    T_cv = lie.se3_inverse(lie.make_transform(np.array([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]]), np.zeros(3)))
    R_iv = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])
    T_vi = lie.se3_inverse(lie.make_transform(R_iv, [0.0, -2.0, 1.5]))
    R_it = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])              # facing -y (lab3)
    T_it = np.stack([lie.make_transform(R_it, [x, 0.0, 1.5]) for x in (-1.0, 0.0, 5.0)])
    sizes = np.array([0.165, 0.2, 0.165])
    rng = np.random.default_rng(5)
    clean, vis = simulate_measurements(cam, T_cv, T_vi, T_it, sizes, 0.0, rng)
    assert vis.tolist() == [True, True, False]                           # x = 5 m is out of the image
    p_c = lie.transform_points((T_cv @ T_vi)[None, None], lie.transform_points(T_it[:2, None], np.stack(
        [tag_corners(s) for s in sizes[:2]])))
    uv = np.stack([500 * p_c[..., 0] / p_c[..., 2] + 320, 500 * p_c[..., 1] / p_c[..., 2] + 240], -1)
    np.testing.assert_allclose(clean[:2], uv, atol=1e-9)
    # corner 0 is top-left on the image: smallest u and v
    assert clean[1, 0, 0] < clean[1, 1, 0] and clean[1, 0, 1] < clean[1, 3, 1]
    assert np.all(clean[2] == 0.0)
    # pixel noise: batched over 4000 frames, std sigma_px per coordinate
    noisy, vis_n = simulate_measurements(cam, T_cv, np.broadcast_to(T_vi, (4000, 4, 4)), T_it, sizes, 2.0, rng)
    r = (noisy - clean)[:, :2]
    assert vis_n.shape == (4000, 3) and vis_n[:, :2].all()
    np.testing.assert_allclose(r.std(), 2.0, rtol=0.03)
    assert abs(r.mean()) < 0.03


def test_tags_behind_or_seen_from_the_back_are_not_visible():
    cam = Camera(np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]), 640, 480)
    T_cv = lie.se3_inverse(lie.make_transform(np.array([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]]), np.zeros(3)))
    R_iv = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])
    R_it = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    T_it = lie.make_transform(R_it, [0.0, 0.0, 1.5])[None]
    rng = np.random.default_rng(0)
    # in front of the wall looking at it: visible; behind the wall looking away from it: behind camera
    poses = [lie.make_transform(R_iv, [0.0, -2.0, 1.5]), lie.make_transform(R_iv, [0.0, 2.0, 1.5]),
             # behind the wall, turned around: in the image but the printed face points away
             lie.make_transform(np.diag([-1.0, -1.0, 1.0]) @ R_iv, [0.0, 2.0, 1.5])]
    T_vi = lie.se3_inverse(np.stack(poses))
    _, vis = simulate_measurements(cam, T_cv, T_vi, T_it, np.array([0.165]), 1.0, rng)
    assert vis[:, 0].tolist() == [True, False, False]


def test_scenario_files_resolve_relative_paths_and_reject_unknown_keys(tmp_path):
    d = tmp_path / "site"
    (d / "m").mkdir(parents=True)
    shutil.copy(REPO / "configs/maps/lab3.toml", d / "m/lab.toml")
    shutil.copy(REPO / "configs/cameras/bebop2.yaml", d / "cam.yaml")
    base = """map = "m/lab.toml"\ncamera = "cam.yaml"\nduration = 10.0\n
[trajectory]\nkind = "hover"\nposition = [0.0, -2.0, 1.5]\n"""
    f = d / "mine.toml"
    f.write_text(base + """
[faults]
video_dropouts = [[2.0, 2.5]]
telemetry_losses = [[3.0, 3.4], [5, 6]]
tag_moves = [{ t = 4.0, tag = 2, xi = [0.1, 0, 0, 0, 0, 0] }]
corrupt_packet_rate = 0.01
clock_jumps = [[6.0, -0.5]]
reboots = [7.5, 2]

[camera_clock]
start_s = 0
drift_ppm = 50
""")
    sc = load_scenario(f)
    assert sc.name == "MINE" and sc.tagmap.ids == [0, 1, 2] and sc.camera.width == 856
    assert sc.faults.video_dropouts == ((2.0, 2.5),) and sc.faults.telemetry_losses[1] == (5.0, 6.0)
    assert sc.faults.tag_moves[0][:2] == (4.0, 2) and sc.faults.clock_jumps == ((6.0, -0.5),)
    assert sc.faults.corrupt_packet_rate == 0.01
    assert sc.faults.reboots == (2.0, 7.5)
    assert (sc.camera_clock.offset_s, sc.camera_clock.start_s, sc.camera_clock.drift_ppm) == (0.0, 0.0, 50.0)
    assert load_scenario("sls").camera_clock.start_s is None     # default: PTS on the vehicle clock

    bad = {
        "unknown top key": (base + "speed = 3\n", "speed"),
        "unknown nested key": (base + "radius = 2\n", "trajectory.radius"),
        "unknown noise key": (base + "[noise]\nsigma_q = 1.0\n", "noise.sigma_q"),
        "tag id not in map": (base + "[install.x]\nids = [7]\nsigma_xyz = [0.01,0,0.01]\nsigma_rpy_deg = [0,1,0]\n",
                              "install.x.ids"),
        "bad interval": (base + "[faults]\nvideo_dropouts = [[3.0, 1.0]]\n", "faults.video_dropouts"),
        "bad rate": (base + "[faults]\ncorrupt_packet_rate = 2.0\n", "faults.corrupt_packet_rate"),
        "bad move": (base + "[faults]\ntag_moves = [{ t = 1.0, tag = 9, xi = [0,0,0,0,0,0] }]\n",
                     "faults.tag_moves[0].tag"),
        "reboot after the flight": (base + "[faults]\nreboots = [12.0]\n", "faults.reboots"),
        "negative camera start": (base + "[camera_clock]\nstart_s = -1\n", "camera_clock.start_s"),
        "absurd drift": (base + "[camera_clock]\ndrift_ppm = 5000\n", "camera_clock.drift_ppm"),
        "unknown camera clock key": (base + "[camera_clock]\nepoch = 3\n", "camera_clock.epoch"),
        "missing map": (base.replace("m/lab.toml", "nowhere.toml"), "map"),
        "bad kind": (base.replace('"hover"', '"zigzag"'), "trajectory.kind"),
        "short vector": (base.replace("[0.0, -2.0, 1.5]", "[0.0, -2.0]"), "trajectory.position"),
    }
    for what, (text, key) in bad.items():
        with pytest.raises(ScenarioError) as exc:
            parse_scenario(text, d / "bad.toml")
        assert "bad.toml" in str(exc.value) and key in str(exc.value), (what, str(exc.value))
    with pytest.raises(ScenarioError, match="no such file"):
        load_scenario("nonexistent")


def test_sample_tag_poses_rejects_bad_input():
    sc = load_scenario("sls")
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="tag id 9"):
        sample_tag_poses(sc.tagmap, [9], np.zeros((1, 6, 6)), rng, 2)
    with pytest.raises(ValueError, match="Sigma"):
        sample_tag_poses(sc.tagmap, [0, 1], np.zeros((1, 6, 6)), rng, 2)


def test_camera_clock_offset_own_epoch_and_drift():
    from link.fakevehicle.streamer import CameraClock

    vehicle = CameraClock()
    assert vehicle.pts_time_us(5_000_000, 77) == 5_000_000 and not vehicle.independent
    ahead = CameraClock(offset_s=3600.0)
    assert ahead.pts_time_us(5_000_000, 77) == 3_605_000_000
    gst = CameraClock(start_s=0.0, drift_ppm=50.0)
    assert gst.independent
    assert gst.pts_time_us(9_000_000, 1_000_000) == 0                       # first frame: its epoch
    # 100 s later the camera clock has gained 5 ms; vehicle clock jumps do not move it
    assert gst.pts_time_us(-1, 101_000_000) == 100_000_000 + 5_000
    with pytest.raises(ValueError, match="drift_ppm"):
        CameraClock(drift_ppm=2000)
    with pytest.raises(ValueError, match="start_s"):
        CameraClock(start_s=-1.0)

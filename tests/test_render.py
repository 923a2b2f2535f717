"""Renderer: exact geometry of the warped bitmap, effects, and bad input."""
from __future__ import annotations

import numpy as np
import pytest

from estimator.camera import Camera
from estimator.detect import Detector
from estimator.lie import make_transform
from estimator.tagfamily import tag_bitmap
from estimator.tagmap import Tag, TagMap
from link.fakevehicle.render import Renderer

K = np.array([[537.29, 0, 427.33], [0, 537.29, 240.18], [0, 0, 1]])
CAM = Camera(K=K, width=856, height=480)
# Forward camera on an FRD body: c_x = v_y, c_y = v_z, c_z = v_x.
T_CV = make_transform(np.array([[0.0, 1, 0], [0, 0, 1], [1, 0, 0]]), np.zeros(3))
R_IT = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])


def vehicle_facing_wall(x=0.0, dist=1.0, z=1.5):
    """T_vi of a level vehicle at (x, -dist, z) looking along +y_map (FRD: z down)."""
    R_iv = np.column_stack([[0.0, 1, 0], [1.0, 0, 0], [0, 0, -1.0]])   # v_x = +y, v_y = +x, v_z = -z
    return make_transform(R_iv.T, -R_iv.T @ np.array([x, -dist, z]))


def test_fronto_parallel_tag_is_the_bitmap_scaled():
    """Head-on at a distance where one cell = 8 px: the image shows the reference bitmap."""
    size = 0.2
    cell_m = size / 8
    dist = 537.29 * cell_m / 8.0
    tags = TagMap("tag36h11", {7: Tag(7, size, make_transform(R_IT, np.array([0.0, 0.0, 1.5])))})
    rend = Renderer(CAM, tags, T_cv=T_CV, background="flat")
    T_vi = vehicle_facing_wall(dist=dist)
    img = rend.render(T_vi)
    corners = rend.project_corners(T_vi)[7]
    # Corner order: TL has the smallest u and v, BR the largest.
    assert corners[0, 0] < corners[1, 0] and corners[0, 1] < corners[3, 1] and corners[2, 0] > corners[3, 0]
    np.testing.assert_allclose(corners[1, 0] - corners[0, 0], 64.0, atol=1e-6)
    # Sample the cell centres of the whole 10x10 bitmap (incl. the white ring).
    cell = (corners[1] - corners[0]) / 8
    down = (corners[3] - corners[0]) / 8
    origin = corners[0] - cell - down
    ref = tag_bitmap("tag36h11", 7)
    for r in range(10):
        for c in range(10):
            u, v = origin + (c + 0.5) * cell + (r + 0.5) * down
            value = img[int(round(v)), int(round(u))]
            assert (value > 127) == (ref[r, c] > 127), (r, c)


def test_effects_exposure_noise_blur_and_determinism():
    tags = [(1, 0.16, make_transform(R_IT, np.array([0.0, 0.0, 1.5])))]
    T_vi = vehicle_facing_wall(dist=1.2)
    base = Renderer(CAM, tags, T_cv=T_CV, seed=4)
    a = base.render(T_vi)
    assert a.shape == (480, 856) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, Renderer(CAM, tags, T_cv=T_CV, seed=4).render(T_vi))
    assert base.render(T_vi, exposure=0.5).mean() == pytest.approx(0.5 * a.mean(), abs=1.0)
    assert (base.render(T_vi, exposure=3.0) == 255).mean() > 0.5
    noisy = Renderer(CAM, tags, T_cv=T_CV, seed=4, noise_sigma=4.0).render(T_vi)
    assert 3.0 < np.std(noisy.astype(float) - a) < 5.0
    blurred = base.render(T_vi, motion_blur=(12.0, 0.0))
    # Horizontal motion blur smooths along x, not along y.
    assert np.abs(np.diff(blurred.astype(float), axis=1)).mean() < 0.6 * np.abs(np.diff(a.astype(float), axis=1)).mean()
    # Moderate noise and blur still detect, with lower quality.
    hard = Renderer(CAM, tags, T_cv=T_CV, seed=4, noise_sigma=3.0, blur=0.8).render(T_vi, motion_blur=(2, 1))
    d0, d1 = Detector().detect(a), Detector().detect(hard)
    assert [d.tag_id for d in d1] == [1] and d1[0].quality < d0[0].quality


def test_hidden_tags_are_not_drawn():
    tags = [(1, 0.16, make_transform(R_IT, np.array([0.0, 0.0, 1.5])))]
    rend = Renderer(CAM, tags, T_cv=T_CV, background="flat")
    flat = np.full((480, 856), 128, np.uint8)
    # Behind the wall looking at the back of the tag, and behind the camera.
    behind = vehicle_facing_wall(dist=-1.0)
    R_flip = make_transform(np.diag([-1.0, -1.0, 1.0]), np.zeros(3))
    np.testing.assert_array_equal(rend.render(R_flip @ behind), flat)
    np.testing.assert_array_equal(rend.render(R_flip @ vehicle_facing_wall(dist=1.0)), flat)


def test_bad_inputs():
    tags = [(1, 0.16, np.eye(4))]
    with pytest.raises(TypeError, match="Camera"):
        Renderer("cam", tags)
    with pytest.raises(ValueError, match="tag 1: size"):
        Renderer(CAM, [(1, -0.1, np.eye(4))])
    with pytest.raises(ValueError, match="twice"):
        Renderer(CAM, tags + tags)
    with pytest.raises(ValueError, match="tag 1: T_it"):
        Renderer(CAM, [(1, 0.16, np.ones((4, 4)))])
    with pytest.raises(ValueError, match="tags\\[0\\]"):
        Renderer(CAM, [(1, 0.16)])
    with pytest.raises(ValueError, match="out of range"):
        Renderer(CAM, [(900, 0.16, np.eye(4))])
    rend = Renderer(CAM, tags)
    with pytest.raises(ValueError, match="T_vi"):
        rend.render(np.eye(3))
    with pytest.raises(ValueError, match="exposure"):
        rend.render(np.eye(4), exposure=0)


# ---------------------------------------------------------------- camera realism (render_at, streamer bitrate)
CAM_K1 = Camera(K=K, width=856, height=480, dist=np.array([-0.15, 0.02, 0.0, 0.0, 0.0]), model="radtan")
TAG_1 = [(1, 0.16, make_transform(R_IT, np.array([0.0, 0.0, 1.5])))]


def _left_edge_u(img, v, u_guess, level):
    """Sub-pixel u where row v falls through ``level`` near u_guess (white ring -> black square)."""
    row = img[v].astype(float)
    for u in range(int(u_guess) - 4, int(u_guess) + 5):
        if row[u] > level >= row[u + 1]:
            return u + (row[u] - level) / (row[u] - row[u + 1])
    raise AssertionError(f"no edge near u={u_guess:.1f} in row {v}")


def _true_left_edge_u(rend, T_vi, v):
    """u of the distorted projection of the tag's left edge (P0 -> P3) at image row v."""
    T_ct = rend.T_ci(T_vi) @ rend.tags[0].T_it
    a = np.linspace(0, 1, 400)[:, None]
    h = 0.08
    P = (1 - a) * [-h, h, 0] + a * [-h, -h, 0]
    uv = rend.camera.project(P @ T_ct[:3, :3].T + T_ct[:3, 3])
    return float(np.interp(v, uv[:, 1], uv[:, 0]))


def test_rolling_shutter_rows_show_the_pose_at_their_time():
    rend = Renderer(CAM_K1, TAG_1, T_cv=T_CV, background="flat")
    still = vehicle_facing_wall(dist=1.0)
    # No motion: the rolling shutter image is the global-shutter one, bit for bit.
    np.testing.assert_array_equal(rend.render_at(lambda s: still, 3.0, line_time_s=80e-6), rend.render(still))
    np.testing.assert_array_equal(rend.render_at(lambda s: still, 3.0), rend.render(still))
    # Sideways at 1.5 m/s, 80 us a row (38 ms readout): row v shows the pose at t + (v - 239.5) 80 us.
    line, t = 80e-6, 3.0

    def pose_at(s):
        return vehicle_facing_wall(x=1.5 * (s - 3.0), dist=1.0)

    img = rend.render_at(pose_at, t, line_time_s=line)
    c = rend.project_corners(still)[1]
    errs, shear = [], []
    for v in np.linspace(c[0, 1] + 8, c[3, 1] - 8, 12).astype(int):
        t_row = t + (v - (CAM_K1.height - 1) / 2) * line
        u_true = _true_left_edge_u(rend, pose_at(t_row), v)
        errs.append(_left_edge_u(img, v, u_true, 125.0) - u_true)
        shear.append(u_true - _true_left_edge_u(rend, pose_at(t), v))
    assert np.abs(errs).max() < 0.15, errs   # measured <= 0.04 px
    assert max(shear) - min(shear) > 3.0      # the rows moved apart (4.5 px): the shutter matters here


def test_motion_blur_is_the_average_of_the_sub_exposures():
    rend = Renderer(CAM, TAG_1, T_cv=T_CV, background="flat")
    still = vehicle_facing_wall(dist=1.2)
    sharp = rend.render(still)
    np.testing.assert_array_equal(rend.render_at(lambda s: still, 1.0, exposure_s=0.01, subframes=8), sharp)

    def pose_at(s):
        return vehicle_facing_wall(x=2.0 * s, dist=1.2)

    blurred = rend.render_at(pose_at, 1.0, exposure_s=0.01, subframes=4)
    subs = [rend.render(pose_at(1.0 + o)) for o in (-0.00375, -0.00125, 0.00125, 0.00375)]
    assert np.abs(blurred.astype(float) - np.mean(subs, axis=0)).max() <= 0.5 + 1e-9
    # 2 m/s x 10 ms at 1.2 m: the edges smear over ~9 px along x, not along y.
    gx = lambda im: np.abs(np.diff(im.astype(float), axis=1)).max()   # noqa: E731
    assert gx(blurred) < 0.35 * gx(sharp)


def test_gain_scales_signal_and_noise_and_clips():
    rend = Renderer(CAM, TAG_1, T_cv=T_CV, seed=3)
    T_vi = vehicle_facing_wall(dist=1.2)
    a = rend.render_at(lambda s: T_vi, 0.0, noise_sigma=0.0).astype(float)
    half = rend.render_at(lambda s: T_vi, 0.0, gain=0.5, noise_sigma=0.0).astype(float)
    assert np.abs(half - 0.5 * a).max() <= 0.5 + 1e-9
    hot = rend.render_at(lambda s: T_vi, 0.0, gain=2.5, noise_sigma=0.0)
    assert hot.max() == 255 and (hot == 255).mean() > 0.3 and np.array_equal(hot, np.clip(np.rint(2.5 * a), 0, 255))
    noisy = rend.render_at(lambda s: T_vi, 0.0, gain=0.5, noise_sigma=4.0).astype(float)
    assert 1.7 < np.std(noisy - half) < 2.3          # read noise amplified with the signal
    from link.fakevehicle.render import CameraRealism

    cr = CameraRealism(gain_curve=[[0.0, 1.0], [10.0, 2.0]])
    assert (cr.gain_at(-1), cr.gain_at(5.0), cr.gain_at(20)) == (1.0, 1.5, 2.0) and cr.renders


def test_camera_realism_bad_input_and_scenario_keys():
    from link.fakevehicle.render import CameraRealism
    from link.fakevehicle.scenario import SCENARIO_DIR, ScenarioError, parse_scenario

    for kw, msg in ((dict(subframes=0), "subframes"), (dict(line_time_us=-1), "line_time_us"),
                    (dict(gain_curve=[[1, 1.0], [0, 2.0]]), "gain_curve"), (dict(bitrate_kbit_s=5), "bitrate_kbit_s")):
        with pytest.raises(ValueError, match=msg):
            CameraRealism(**kw)
    text = (SCENARIO_DIR / "sls.toml").read_text()
    sc = parse_scenario(text + "\n[camera_realism]\nline_time_us = 30.0\nbitrate_kbit_s = 2000\n", SCENARIO_DIR / "x.toml")
    assert sc.camera_realism.line_time_us == 30.0 and sc.camera_realism.bitrate_kbit_s == 2000
    assert not parse_scenario(text, SCENARIO_DIR / "x.toml").camera_realism.renders
    with pytest.raises(ScenarioError, match=r"x\.toml: camera_realism\.shutter: unknown key"):
        parse_scenario(text + "\n[camera_realism]\nshutter = 1\n", SCENARIO_DIR / "x.toml")
    rend = Renderer(CAM, TAG_1)
    with pytest.raises(TypeError, match="pose_at"):
        rend.render_at(np.eye(4), 0.0)
    with pytest.raises(ValueError, match="gain"):
        rend.render_at(lambda s: np.eye(4), 0.0, gain=0.0)


def test_encoder_bitrate_cap_holds_over_seconds():
    """3 s of SLS frames (sensor noise 2, as the fake vehicle renders them) at bitrate_kbit_s:
    the H.264 bytes produced are that rate within 30 %."""
    from link.fakevehicle.scenario import load_scenario
    from link.fakevehicle.streamer import H264Streamer

    sc = load_scenario("sls")
    rend = Renderer(sc.camera, sc.tagmap, T_cv=sc.T_cv_true, noise_sigma=2.0)
    frames = [rend.render(sc.trajectory.pose(5.0 + k / 30)) for k in range(90)]
    for kbit in (1000, 2500):
        st = H264Streamer("udp://127.0.0.1:9", width=856, height=480, fps=30, bitrate_kbit_s=kbit)
        try:
            for k, img in enumerate(frames):
                st.send(img, 1_000_000 + k * 33_333)
        finally:
            st.close()
        rate = st.encoded_bytes * 8 / 3.0 / 1e3
        assert 0.7 * kbit < rate < 1.3 * kbit, (kbit, rate)

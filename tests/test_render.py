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

"""Render -> detect round trips: ids, corner order vs the projection of P_n, corner errors."""
from __future__ import annotations

import numpy as np
import pytest

from estimator.camera import Camera
from estimator.detect import Detection, DetectionError, Detector, to_gray
from estimator.lie import make_transform
from estimator.tagfamily import FAMILIES, data_bits, tag_bitmap
from link.fakevehicle.render import Renderer

K = np.array([[537.29, 0, 427.33], [0, 537.29, 240.18], [0, 0, 1]])
CAM = Camera(K=K, width=856, height=480)
# Wall at y = 0 of a z-up map, tags facing -y: tag x = +x_map, y = +z_map, z = -y_map.
R_IT = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
SIZE = 0.16
TAGS = [(i, SIZE, make_transform(R_IT, np.array([0.4 * (k - 1), 0.0, 1.5]))) for k, i in enumerate((3, 17, 42))]


def look_at(cam_pos, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_ci of an optical frame at cam_pos looking at target, image x to the right."""
    z = target - cam_pos
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_ic = np.column_stack([x, y, z])
    return make_transform(R_ic.T, -R_ic.T @ cam_pos)


def random_views(n, seed=1, d_range=(0.5, 5.0), max_angle=60.0):
    """Camera poses T_ci at distances d_range from the middle tag, view angles up to max_angle."""
    rng = np.random.default_rng(seed)
    target = np.array([0.0, 0.0, 1.5])
    normal = np.array([0.0, -1.0, 0.0])
    for _ in range(n):
        d = rng.uniform(*d_range)
        ang = np.deg2rad(rng.uniform(0, max_angle))
        az = rng.uniform(0, 2 * np.pi)
        dirn = np.cos(ang) * normal + np.sin(ang) * (np.cos(az) * np.array([1.0, 0, 0]) + np.sin(az) * np.array([0, 0, 1.0]))
        yield d, np.rad2deg(ang), look_at(target + d * dirn, target + rng.uniform(-0.05, 0.05, 3))


def round_trip(detector, renderer, views, camera_arg=None, margin=4):
    """Per-corner errors vs the exact projection, for tags fully inside the image."""
    errors, missed = [], []
    ideal = camera_arg is not None
    for d, ang, T_ci in views:
        img = renderer.render(T_ci)
        truth = renderer.project_corners(T_ci, ideal=ideal)
        raw_truth = renderer.project_corners(T_ci)
        dets = {x.tag_id: x for x in detector.detect(img, camera=camera_arg)}
        assert set(dets) <= set(truth), f"unknown ids {set(dets) - set(truth)} at d={d:.2f} angle={ang:.0f}"
        for tag_id, uv in raw_truth.items():
            if not renderer.camera.in_image(uv, margin).all():
                continue
            if tag_id not in dets:
                missed.append((tag_id, d, ang))
                continue
            errors.append(np.linalg.norm(dets[tag_id].corners - truth[tag_id], axis=1))
    return np.concatenate(errors), missed


@pytest.fixture(scope="module")
def renderer():
    return Renderer(CAM, TAGS, T_cv=np.eye(4), seed=0)


def test_bitmaps_are_the_reference_images():
    """Our bitmaps = the reference library's code tables drawn as apriltag_to_image does."""
    pytest.importorskip("pupil_apriltags")
    import ctypes
    from pathlib import Path

    from pupil_apriltags import bindings

    lib_path = next((Path(bindings.__file__).parent / "lib64").glob("libapriltag.so*"), None) \
        or next((Path(bindings.__file__).parent / "lib").glob("libapriltag*"))
    lib = ctypes.CDLL(str(lib_path))
    for fam in ("tag16h5", "tag25h9", "tag36h11"):
        create = getattr(lib, fam + "_create")
        create.restype = ctypes.POINTER(bindings._ApriltagFamily)
        f = create().contents
        assert f.ncodes == FAMILIES[fam].ncodes
        assert (f.width_at_border, f.total_width) == (FAMILIES[fam].width_at_border, FAMILIES[fam].total_width)
        border = (f.total_width - f.width_at_border) // 2
        for idx in range(f.ncodes):
            ref = np.zeros((f.total_width, f.total_width), np.uint8)
            ref[:, :] = 0
            ref[[0, -1], :] = 255
            ref[:, [0, -1]] = 255
            code = f.codes[idx]
            for i in range(f.nbits):
                if code & (1 << (f.nbits - i - 1)):
                    ref[f.bit_y[i] + border, f.bit_x[i] + border] = 255
            assert np.array_equal(tag_bitmap(fam, idx), ref), f"{fam} id {idx}"


def test_round_trip_opencv_ids_order_and_accuracy(renderer):
    errors, missed = round_trip(Detector(), renderer, list(random_views(40)))
    print(f"\nopencv corner error px: median {np.median(errors):.3f} p90 {np.percentile(errors, 90):.3f} "
          f"p99 {np.percentile(errors, 99):.3f} max {errors.max():.3f} (n={errors.size}), missed {missed}")
    # Misses are only the smallest tags (~5 m at ~45-60 deg: cells of ~1.5 px).
    assert len(missed) <= 0.05 * (errors.size / 4 + len(missed))
    assert all(d > 4 or ang > 50 for _, d, ang in missed)
    assert np.median(errors) <= 0.25
    # A wrong corner order would put errors at the tag's size (tens of pixels).
    assert np.percentile(errors, 99) < 1.5


def test_round_trip_with_distortion_undistorts_once():
    cam = Camera(K=K, width=856, height=480, dist=np.array([-0.12, 0.05, 0.001, -0.0005]), model="radtan")
    rend = Renderer(cam, TAGS, T_cv=np.eye(4), seed=2)
    views = list(random_views(15, seed=3))
    errors, missed = round_trip(Detector(), rend, views, camera_arg=cam)
    assert len(missed) <= 1 and np.median(errors) <= 0.25
    # Raw pixels without a camera match the distorted projection instead.
    raw_errors, _ = round_trip(Detector(), rend, views)
    assert np.median(raw_errors) <= 0.25


def test_apriltag3_agrees_with_opencv(renderer):
    pytest.importorskip("pupil_apriltags")
    ours, at3 = Detector(), Detector(backend="apriltag3")
    errors3, missed3 = round_trip(at3, renderer, list(random_views(25, seed=5)))
    print(f"\napriltag3 corner error px: median {np.median(errors3):.3f} p99 {np.percentile(errors3, 99):.3f}")
    assert len(missed3) <= 2 and np.median(errors3) <= 0.25
    diffs = []
    for _d, _ang, T_ci in random_views(25, seed=5):
        img = renderer.render(T_ci)
        a = {x.tag_id: x.corners for x in ours.detect(img)}
        b = {x.tag_id: x.corners for x in at3.detect(img)}
        for tag_id in set(a) & set(b):
            if CAM.in_image(renderer.project_corners(T_ci)[tag_id], 4).all():
                diffs.append(np.linalg.norm(a[tag_id] - b[tag_id], axis=1))
    diffs = np.concatenate(diffs)
    assert diffs.size >= 100 and np.median(diffs) <= 0.5 and np.percentile(diffs, 95) <= 0.5


def test_quality_hamming_and_colour_input(renderer):
    T_ci = look_at(np.array([0.3, -1.5, 1.6]), np.array([0.0, 0.0, 1.5]))
    img = renderer.render(T_ci)
    gray = Detector().detect(img)
    assert [x.tag_id for x in gray] == [3, 17, 42]
    assert all(x.hamming == 0 and 0.4 < x.quality <= 1 for x in gray)
    bgr = np.repeat(img[..., None], 3, axis=2)
    colour = Detector().detect(bgr)
    assert [x.tag_id for x in colour] == [3, 17, 42]
    np.testing.assert_allclose(colour[0].corners, gray[0].corners, atol=1e-9)
    dim = Detector().detect(renderer.render(T_ci, exposure=0.3))
    assert [x.tag_id for x in dim] == [3, 17, 42] and dim[0].quality < gray[0].quality
    # Any size, including a crop that cuts all tags, or one with a single tag.
    assert Detector().detect(img[:50, :60]) == []
    assert isinstance(gray[0], Detection)


def test_other_families_round_trip():
    for fam in ("tag16h5", "tag25h9", "tag36h10"):
        rend = Renderer(CAM, [(1, SIZE, TAGS[1][2])], family=fam, seed=0)
        errors, missed = round_trip(Detector(family=fam), rend, list(random_views(6, seed=7, d_range=(0.5, 2.5))))
        assert not missed and np.median(errors) <= 0.25, fam


def test_bad_inputs_give_clear_errors():
    det = Detector()
    for bad, words in [(np.zeros((0, 0), np.uint8), "empty"), (b"", "empty"), (b"\xff\xd8\xff\xe0" + b"\0" * 20, "decoded"),
                       ("frame.png", "numpy array"), (np.zeros((10, 10, 2), np.uint8), "shape"),
                       (np.zeros((4, 4), np.int32), "dtype"), (np.full((20, 20), np.nan), "NaN"),
                       (np.full((20, 20), 3.0), "[0, 1]"), (np.zeros(100, np.uint8), "shape")]:
        with pytest.raises(DetectionError, match=None) as info:
            det.detect(bad)
        assert words in str(info.value), (words, str(info.value))
    with pytest.raises(DetectionError, match="calibrated for 856x480"):
        det.detect(np.zeros((100, 100), np.uint8), camera=CAM)
    with pytest.raises(ValueError, match="unknown tag family"):
        Detector(family="tag99h1")
    with pytest.raises(ValueError, match="backend"):
        Detector(backend="magic")
    with pytest.raises(ValueError, match="tag36h10"):
        Detector(family="tag36h10", backend="apriltag3")
    # Tiny, blank, noisy and uint16 / float frames are not errors: empty results.
    rng = np.random.default_rng(0)
    assert det.detect(np.zeros((3, 3), np.uint8)) == []
    assert det.detect(rng.integers(0, 256, (480, 856), dtype=np.uint8)) == []
    assert det.detect(np.zeros((120, 160), np.uint16)) == []
    assert det.detect(np.zeros((120, 160), np.float32)) == []
    assert to_gray(np.full((5, 5), 65535, np.uint16)).max() == 255


def test_data_bits_shape():
    assert data_bits("tag36h11", 0).shape == (6, 6)
    with pytest.raises(ValueError, match="out of range"):
        tag_bitmap("tag36h11", 587)


@pytest.mark.parametrize("backend", ["opencv", "apriltag3"])
def test_search_in_boxes_finds_the_same_corners(renderer, backend):
    """Detection restricted to boxes around the tags (what the service's tracker asks for)
    returns the full-frame corners exactly, and nothing outside the boxes."""
    if backend == "apriltag3":
        pytest.importorskip("pupil_apriltags")
    det = Detector(backend=backend)
    _, _, T_ci = next(random_views(1, seed=5, d_range=(1.5, 1.6), max_angle=10.0))
    img = renderer.render(T_ci)
    full = {d.tag_id: d for d in det.detect(img)}
    assert len(full) == 3
    truth = renderer.project_corners(T_ci)
    keep = sorted(full)[:2]
    boxes = []
    for i in keep:
        lo, hi = truth[i].min(axis=0), truth[i].max(axis=0)
        m = 0.5 * (hi - lo).max()
        boxes.append((lo[0] - m, lo[1] - m, hi[0] + m, hi[1] + m))
    boxed = {d.tag_id: d for d in det.detect(img, rois=boxes + [boxes[0]])}   # overlap: reported once
    assert sorted(boxed) == keep
    # OpenCV's corners are refined by our edge fit on the whole image: identical. AprilTag 3
    # refines edges inside what it is given, so a crop moves them by a few hundredths.
    tol = 1e-6 if backend == "opencv" else 0.1
    for i in keep:
        np.testing.assert_allclose(boxed[i].corners, full[i].corners, atol=tol)
    assert det.detect(img, rois=[(0, 0, 5, 5), (-50, -50, 10, 10)]) == []


@pytest.mark.parametrize("family, backend", [
    ("tagStandard41h12", "apriltag3"), ("tagStandard52h13", "apriltag3"), ("tagCircle21h7", "apriltag3"),
    ("DICT_4X4_250", "opencv"), ("DICT_6X6_1000", "opencv"), ("DICT_ARUCO_ORIGINAL", "opencv"),
])
def test_registry_families_round_trip_on_their_backend(family, backend):
    """Every family of the registry: rendered from its reference bitmap, found by the backend
    the registry names, with the right ids and corners in the conventions order."""
    if backend == "apriltag3":
        pytest.importorskip("pupil_apriltags")
    ids = (0, 7, 21)
    tags = [(i, SIZE, T) for i, (_, _, T) in zip(ids, TAGS)]
    rend = Renderer(CAM, tags, family=family, T_cv=np.eye(4), seed=5)
    det = Detector(family=family, backend=backend)
    errors, missed = round_trip(det, rend, list(random_views(12, seed=4, d_range=(0.6, 2.5), max_angle=45)))
    assert not missed
    # A wrong corner order or a half-pixel offset would show here (errors of a tag's size or 0.5 px).
    assert np.median(errors) < 0.25 and errors.max() < 1.5


@pytest.mark.parametrize("family, bits", [("tagStandard41h12", 2), ("tagStandard52h13", 1),
                                          ("tagCircle49h12", 1), ("tagCustom48h12", 1)])
def test_apriltag3_corrects_the_bits_it_says(family, bits):
    """The AprilTag 3 decoder of each family corrects ``corrected_bits`` flipped data cells and
    no more: 2, 1 for the big families (their 2-bit table took 21 s and 6 GB to build)."""
    pytest.importorskip("pupil_apriltags")
    det = Detector(family=family, backend="apriltag3")
    assert det.corrected_bits == bits
    a, b = tag_bitmap(family, 0, cell_px=16), tag_bitmap(family, 1, cell_px=16)
    ys, xs = np.nonzero(a[8::16, 8::16] != b[8::16, 8::16])   # cells where ids 0 and 1 differ: data
    for flips in range(bits + 2):
        img = a.copy()
        for y, x in zip(ys[:flips], xs[:flips]):
            img[16 * y:16 * y + 16, 16 * x:16 * x + 16] ^= 255
        found = det.detect(np.pad(img, 48, constant_values=255))
        if flips <= bits:
            assert [d.tag_id for d in found] == [0], (flips, found)
        else:
            assert found == [], (flips, found)


def test_backend_without_the_family_is_refused_with_the_one_that_has_it():
    with pytest.raises(ValueError, match=r"backend 'opencv' does not detect family 'tagStandard41h12'; use detector\.backend = \"apriltag3\""):
        Detector(family="tagStandard41h12", backend="opencv")
    with pytest.raises(ValueError, match=r"backend 'apriltag3' does not detect family 'DICT_4X4_250'; use detector\.backend = \"opencv\""):
        Detector(family="DICT_4X4_250", backend="apriltag3")
    with pytest.raises(ValueError, match=r"unknown tag family 'tag99h1'"):
        Detector(family="tag99h1")


def test_reference_library_geometry_matches_the_registry():
    pytest.importorskip("pupil_apriltags")
    from estimator.tagfamily import FAMILIES, reference_family

    for name, info in FAMILIES.items():
        if info.apriltag3:
            f = reference_family(name).contents
            assert (f.ncodes, f.width_at_border, f.total_width) == (info.ncodes, info.width_at_border, info.total_width)


def test_corners_outside_the_fisheye_field_are_dropped_and_counted():
    """A calibration whose valid field ends inside the image: tags there are not returned
    with made-up corners, they are counted in Detector.outside_model."""
    cam = Camera(K=K, width=856, height=480, dist=np.array([-0.05, -0.08, 0.0, 0.0]), model="fisheye")
    # Same projection, but a model that folds at a small radius (0.3 in normalised units).
    folded = Camera(K=K, width=856, height=480, dist=np.array([-3.0, 0.0, 0.0, 0.0]), model="fisheye")
    rend = Renderer(cam, TAGS, T_cv=np.eye(4), seed=2)
    det = Detector()
    img = rend.render(look_at(np.array([0.0, -1.2, 1.5]), np.array([0.0, 0.0, 1.5])))
    assert len(det.detect(img, camera=cam)) == 3
    kept = det.detect(img, camera=folded)
    assert det.outside_model >= 1 and len(kept) + det.outside_model == 3
    for d in kept:
        assert np.all(np.isfinite(d.corners))

"""Camera calibration loaders (OpenCV FileStorage, ROS camera_info, Kalibr) and undistortion."""
from pathlib import Path

import numpy as np
import pytest

from estimator.camera import Camera, CameraError, load_camera, parse_camera

BEBOP = Path(__file__).resolve().parents[1] / "configs" / "cameras" / "bebop2.yaml"

ROS = """image_width: 856
image_height: 480
camera_name: bebop2
camera_matrix:
  rows: 3
  cols: 3
  data: [537.29, 0.0, 427.33, 0.0, 537.29, 240.18, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.0030, -0.0095, 0.0, 0.0, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
"""

KALIBR = """cam0:
  cam_overlaps: []
  camera_model: pinhole
  distortion_coeffs: [0.0030, -0.0095, 0.0, 0.0]
  distortion_model: radtan
  intrinsics: [537.29, 537.29, 427.33, 240.18]
  resolution: [856, 480]
  rostopic: /bebop/image_raw
  T_cam_imu:
  - [1.0, 0.0, 0.0, 0.0]
  - [0.0, 1.0, 0.0, 0.0]
  - [0.0, 0.0, 1.0, 0.0]
  - [0.0, 0.0, 0.0, 1.0]
"""

XML = """<?xml version="1.0"?>
<opencv_storage>
<image_width>640</image_width>
<image_height>480</image_height>
<fisheye_model>1</fisheye_model>
<camera_matrix type_id="opencv-matrix"><rows>3</rows><cols>3</cols><dt>d</dt>
  <data>300. 0. 320. 0. 301. 240. 0. 0. 1.</data></camera_matrix>
<distortion_coefficients type_id="opencv-matrix"><rows>4</rows><cols>1</cols><dt>d</dt>
  <data>-0.01 0.02 -0.005 0.001</data></distortion_coefficients>
</opencv_storage>
"""


def test_bebop2_and_equivalent_formats(tmp_path):
    cam = load_camera(BEBOP)
    assert (cam.width, cam.height, cam.model) == (856, 480, "radtan")
    np.testing.assert_allclose(cam.K, [[537.29, 0, 427.33], [0, 537.29, 240.18], [0, 0, 1]])
    np.testing.assert_allclose(cam.dist[:5], [0.003, -0.0095, 0, 0, 0])
    for name, text in (("ros.yaml", ROS), ("camchain.yaml", KALIBR)):
        p = tmp_path / name
        p.write_text(text)
        other = load_camera(p)
        np.testing.assert_allclose(other.K, cam.K)
        np.testing.assert_allclose(other.dist, cam.dist)
        assert (other.width, other.height, other.model) == (856, 480, "radtan")


def test_opencv_xml_fisheye(tmp_path):
    p = tmp_path / "fish.xml"
    p.write_text(XML)
    cam = load_camera(p)
    assert cam.model == "fisheye" and (cam.width, cam.height) == (640, 480)
    np.testing.assert_allclose(cam.dist, [-0.01, 0.02, -0.005, 0.001])
    assert cam.K[1, 1] == 301.0


@pytest.mark.parametrize("cam", [
    load_camera(BEBOP),
    Camera(K=np.array([[300.0, 0, 320], [0, 301, 240], [0, 0, 1]]), width=640, height=480,
           dist=np.array([-0.01, 0.02, -0.005, 0.001]), model="fisheye"),
    Camera(K=np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]), width=640, height=480,
           dist=np.array([-0.2, 0.05, 0.001, -0.002, 0.01]), model="radtan"),
])
def test_undistort_inverts_projection(cam):
    rng = np.random.default_rng(0)
    p = np.column_stack([rng.uniform(-0.5, 0.5, 200), rng.uniform(-0.3, 0.3, 200), np.ones(200)]) * rng.uniform(1, 5, (200, 1))
    uv = cam.project(p)
    np.testing.assert_allclose(cam.undistort(uv), cam.project_ideal(p), atol=1e-6)
    assert cam.undistort(uv.reshape(10, 20, 2)).shape == (10, 20, 2)
    # distort: ideal pixels back to the sensor's, the projection's own model
    np.testing.assert_allclose(cam.distort(cam.project_ideal(p)), uv, atol=1e-9)
    np.testing.assert_allclose(cam.distort(cam.undistort(uv)), uv, atol=1e-6)


def test_projection_jacobian_fd():
    from tests.helpers import numerical_jacobian

    cam = load_camera(BEBOP)
    p = np.array([0.3, -0.2, 2.5])
    np.testing.assert_allclose(cam.projection_jacobian(p), numerical_jacobian(cam.project_ideal, p), atol=1e-5)


@pytest.mark.parametrize("text, match", [
    (ROS.replace("image_width: 856\n", ""), r"calib\.yaml: image_width: missing key"),
    (ROS.replace("plumb_bob", "omni"), r"calib\.yaml: distortion_model: unsupported distortion model 'omni'"),
    (ROS.replace("data: [537.29, 0.0, 427.33, 0.0, 537.29, 240.18, 0.0, 0.0, 1.0]", "data: [1, 2, 3]"),
     r"calib\.yaml: camera_matrix\.data: expected 9 numbers"),
    (ROS.replace("0.0030, -0.0095, 0.0, 0.0, 0.0", "0.1, 0.2, 0.3"), r"calib\.yaml: .*radtan needs 4, 5, 8, 12 or 14"),
    (KALIBR.replace("  intrinsics: [537.29, 537.29, 427.33, 240.18]\n", ""), r"calib\.yaml: cam0\.intrinsics: missing key"),
    (KALIBR.replace("pinhole", "omni"), r"cam0\.camera_model: unsupported camera model"),
    (KALIBR.replace("cam0", "cam7"), r"calib\.yaml: cam0: no camera 'cam0' in this camchain \(cameras: cam7\)"),
    ("calibration:\n  fx: 500\n", r"calib\.yaml: unknown calibration format: tried OpenCV.*ROS camera_info.*Kalibr.*ORB-SLAM"),
    ("%YAML:1.0\n---\nimage_width: 856\nimage_height: 480\n", r"calib\.yaml: unknown calibration format: tried"),
    (ROS.replace("data: [0.0030, -0.0095, 0.0, 0.0, 0.0]", "data: [0.003, -0.0095, 0, 0, 0, 0, 0, 0, 0.001, 0, 0, 0, 0, 0]"),
     r"calib\.yaml: .*thin-prism / tilted-sensor .*s1 = 0\.001"),
    (KALIBR, None),
    (BEBOP.read_text().replace("image_height: 480\n", ""), r"calib\.yaml: image_height: missing key"),
    (BEBOP.read_text().replace("537.29, 0., 427.33", "-537.29, 0., 427.33"), r"calib\.yaml: .*fx, fy > 0"),
    ("a: [1, 2\n", r"calib\.yaml: not valid YAML"),
])
def test_bad_calibration_names_file_and_key(tmp_path, text, match):
    p = tmp_path / "calib.yaml"
    p.write_text(text)
    if match is None:   # the unchanged text loads: the cases above fail for their edit only
        assert load_camera(p).K[0, 0] == 537.29
        return
    with pytest.raises(CameraError, match=match):
        load_camera(p)


def test_missing_file():
    with pytest.raises(CameraError, match="cannot read calibration"):
        load_camera("/nonexistent/cam.yaml")
    with pytest.raises(CameraError, match="<string>"):
        parse_camera("just: text\n")


TUTORIAL = """%YAML:1.0
calibration_Time: "08/19/11 20:44:38"
nrOfFrames: 8
image_Width: 640
image_Height: 480
Camera_Matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 6.5746697810243404e+002, 0., 3.1950000000000000e+002, 0.,
       6.5746697810243404e+002, 2.3950000000000000e+002, 0., 0., 1. ]
Distortion_Coefficients: !!opencv-matrix
   rows: 5
   cols: 1
   dt: d
   data: [ -4.1802327018241026e-001, 5.0715243805833121e-001, 0., 0.,
       -5.7843596847939704e-001 ]
"""   # the head of OpenCV's samples/cpp/tutorial_code/calib3d/camera_calibration/out_camera_data.yml


def test_opencv_tutorial_keys_and_optional_size():
    cam = parse_camera(TUTORIAL, "out_camera_data.yml")
    assert (cam.width, cam.height, cam.model) == (640, 480, "radtan")
    np.testing.assert_array_equal(cam.K[[0, 0, 1], [0, 2, 2]], [657.46697810243404, 319.5, 239.5])
    np.testing.assert_array_equal(cam.dist[:5], [-0.41802327018241026, 0.50715243805833121, 0, 0, -0.57843596847939704])
    nosize = parse_camera(TUTORIAL.replace("image_Width: 640\nimage_Height: 480\n", ""), "x.yml")
    assert not nosize.size_known and nosize.width is None
    sized = nosize.for_frame(640, 480)
    assert (sized.width, sized.height) == (640, 480) and sized.for_frame(640, 480) is sized
    np.testing.assert_array_equal(sized.K, cam.K)
    with pytest.raises(ValueError, match=r"frames are 1280x720 but the calibration is for 640x480"):
        sized.for_frame(1280, 720)


def test_xml_camera_name_with_spaces_and_name_choice():
    text = XML.replace("<image_width>", "<camera_name>\"front cam\"</camera_name>\n<image_width>")
    assert parse_camera(text, "c.xml").name == "front cam"
    bare = XML.replace("<image_width>", "<camera_name>front cam left</camera_name>\n<image_width>")
    assert parse_camera(bare, "c.xml").name == "front cam left"
    assert parse_camera(bare, "c.xml", name="front cam left").name == "front cam left"
    with pytest.raises(CameraError, match=r"c\.xml: camera\.name: this file holds one camera, named 'front cam left'"):
        parse_camera(bare, "c.xml", name="cam1")


def test_kalibr_directive_and_camera_choice():
    two = "%YAML:1.0 # OpenVINS writes this directive\n" + KALIBR + KALIBR.replace("cam0", "cam1").replace("537.29, 537.29", "600.5, 601.5")
    assert parse_camera(two, "chain.yaml").name == "cam0"
    cam1 = parse_camera(two, "chain.yaml", name="cam1")
    assert (cam1.name, cam1.K[0, 0], cam1.K[1, 1]) == ("cam1", 600.5, 601.5)
    with pytest.raises(CameraError, match=r"chain\.yaml: camera\.name: no camera 'cam2' in this camchain \(cameras: cam0, cam1\)"):
        parse_camera(two, "chain.yaml", name="cam2")


def test_orbslam_settings():
    v1 = """%YAML:1.0
File.version: "1.0"
Camera.type: "PinHole"
Camera1.fx: 458.654
Camera1.fy: 457.296
Camera1.cx: 367.215
Camera1.cy: 248.375
Camera1.k1: -0.28340811
Camera1.k2: 0.07395907
Camera1.p1: 0.00019359
Camera1.p2: 1.76187114e-05
Camera2.fx: 457.587
Camera2.fy: 456.134
Camera2.cx: 379.999
Camera2.cy: 255.238
Camera.width: 752
Camera.height: 480
Viewer.PointSize:2
"""
    c1 = parse_camera(v1, "s.yaml")
    assert (c1.name, c1.model, c1.width, c1.height) == ("Camera1", "radtan", 752, 480)
    np.testing.assert_array_equal(c1.dist[:5], [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05, 0])
    c2 = parse_camera(v1, "s.yaml", name="Camera2")
    assert (c2.K[0, 0], c2.model) == (457.587, "none")
    with pytest.raises(CameraError, match=r"s\.yaml: Camera.type: unsupported camera type 'Omni'"):
        parse_camera(v1.replace("PinHole", "Omni"), "s.yaml")
    with pytest.raises(CameraError, match=r"s\.yaml: Camera1\.cy: missing key"):
        parse_camera(v1.replace("Camera1.cy: 248.375\n", ""), "s.yaml")


def _grid(cam, step=4.0):
    u, v = np.meshgrid(np.arange(0, cam.width, step), np.arange(0, cam.height, step))
    return np.stack([u, v], axis=-1).reshape(-1, 2)


@pytest.mark.parametrize("cam", [
    # A strong fisheye: theta_d(theta) peaks at 77 deg, so the image corners are past the fold.
    Camera(K=np.array([[250.0, 0, 320], [0, 250.0, 240], [0, 0, 1]]), width=640, height=480,
           dist=np.array([-0.05, -0.08, 0.0, 0.0]), model="fisheye"),
    # Barrel radtan whose r * radial(r) folds at r = 0.91 (inside the image's corners).
    Camera(K=np.array([[300.0, 0, 320], [0, 300.0, 240], [0, 0, 1]]), width=640, height=480,
           dist=np.array([-0.4, 0.0, 0.0, 0.0]), model="radtan"),
])
def test_undistort_refuses_points_outside_the_valid_field(cam):
    uv = _grid(cam)
    ideal = cam.undistort(uv)
    ok = np.isfinite(ideal).all(axis=-1)
    assert 0.0 < ok.mean() < 1.0        # both kinds of pixel are in these images
    K = cam.K
    x, y = (ideal[ok, 0] - K[0, 2]) / K[0, 0], (ideal[ok, 1] - K[1, 2]) / K[1, 1]
    back = cam.project(np.stack([x, y, np.ones_like(x)], axis=-1))
    assert np.abs(back - uv[ok]).max() < 1e-3          # every accepted point is right
    # Every refused pixel is beyond the model's invertible radius.
    rd = np.hypot((uv[~ok, 0] - K[0, 2]) / K[0, 0], (uv[~ok, 1] - K[1, 2]) / K[1, 1])
    assert rd.min() >= 0.999 * cam.max_distorted_radius


@pytest.mark.parametrize("coeffs, model, n", [
    ("0.003, -0.0095, 0.001, 0.002", "plumb_bob", 4),
    ("0.003, -0.0095, 0.001, 0.002, 0.0004", "plumb_bob", 5),
    ("0.003, -0.0095, 0.001, 0.002, 0.0004, 0.1, -0.02, 0.003", "rational_polynomial", 8),
    ("0.003, -0.0095, 0.001, 0.002, 0.0004, 0.1, -0.02, 0.003, 0, 0, 0, 0", "rational_polynomial", 12),
    ("0.003, -0.0095, 0.001, 0.002, 0.0004, 0.1, -0.02, 0.003, 0, 0, 0, 0, 0, 0", "rational_polynomial", 14),
    ("0.003, -0.0095, 0.001, 0.002", "equidistant", 4),
])
def test_ros_coefficient_counts(coeffs, model, n):
    text = ROS.replace("plumb_bob", model).replace("0.0030, -0.0095, 0.0, 0.0, 0.0", coeffs).replace("cols: 5", f"cols: {n}")
    cam = parse_camera(text, "ros.yaml")
    given = np.array([float(v) for v in coeffs.split(",")])
    assert cam.model == ("fisheye" if model == "equidistant" else "radtan")
    np.testing.assert_array_equal(cam.dist[:min(n, 8)], given[:8])
    assert not np.any(cam.dist[min(n, 8):])

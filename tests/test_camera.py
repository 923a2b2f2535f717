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
    (ROS.replace("0.0030, -0.0095, 0.0, 0.0, 0.0", "0.1, 0.2, 0.3"), r"calib\.yaml: .*radtan needs 4, 5 or 8"),
    (KALIBR.replace("  intrinsics: [537.29, 537.29, 427.33, 240.18]\n", ""), r"calib\.yaml: cam0\.intrinsics: missing key"),
    (KALIBR.replace("pinhole", "omni"), r"cam0\.camera_model: unsupported camera model"),
    (KALIBR.replace("cam0", "cam7"), r"calib\.yaml: unknown calibration format"),
    ("%YAML:1.0\n---\nimage_width: 856\nimage_height: 480\n", r"calib\.yaml: camera_matrix: missing key"),
    (BEBOP.read_text().replace("image_height: 480\n", ""), r"calib\.yaml: image_height: missing key"),
    (BEBOP.read_text().replace("537.29, 0., 427.33", "-537.29, 0., 427.33"), r"calib\.yaml: .*fx, fy > 0"),
    ("a: [1, 2\n", r"calib\.yaml: not valid YAML"),
])
def test_bad_calibration_names_file_and_key(tmp_path, text, match):
    p = tmp_path / "calib.yaml"
    p.write_text(text)
    with pytest.raises(CameraError, match=match):
        load_camera(p)


def test_missing_file():
    with pytest.raises(CameraError, match="cannot read calibration"):
        load_camera("/nonexistent/cam.yaml")
    with pytest.raises(CameraError, match="<string>"):
        parse_camera("just: text\n")

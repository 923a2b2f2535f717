"""Real files from public projects (tests/data, origins in tests/data/SOURCES) read back equal
to the numbers in the files, maps load with the right family, the detectors agree on real
photos, and check-config refuses a backend that lacks the map's family."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from estimator.camera import CameraError, load_camera
from estimator.tagmap import TagMapError, load_tagmap, parse_tagmap_yaml

DATA = Path(__file__).resolve().parent / "data"
CAL = DATA / "calib"
MAPS = DATA / "maps"


def _kalibr(path, cam):
    text = path.read_text().split("\n", 1)[1]     # the %YAML:1.0 line is not YAML 1.1
    return yaml.safe_load(text)[cam]


def test_sources_lists_every_data_file():
    sources = (DATA / "SOURCES").read_text()
    for p in sorted(DATA.rglob("*")):
        if p.is_file() and p.name != "SOURCES":
            rel = str(p.relative_to(DATA))
            listed = rel in sources or (rel.startswith("real/test_image_") and "real/test_image_" in sources)
            assert listed, f"{rel} has no line in tests/data/SOURCES"
    assert sum(p.stat().st_size for p in DATA.rglob("*") if p.is_file()) < 5e6


@pytest.mark.parametrize("cam", ["cam0", "cam1"])
@pytest.mark.parametrize("chain, model", [("euroc_mav", "radtan"), ("tum_vi", "fisheye"), ("rs_t265", "fisheye")])
def test_openvins_kalibr_chains(chain, model, cam):
    path = CAL / f"openvins_{chain}_kalibr_imucam_chain.yaml"
    assert path.read_text().startswith("%YAML:1.0")
    c = load_camera(path, name=None if cam == "cam0" else cam)
    ref = _kalibr(path, cam)
    fu, fv, pu, pv = ref["intrinsics"]
    np.testing.assert_array_equal(c.K, [[fu, 0, pu], [0, fv, pv], [0, 0, 1]])
    np.testing.assert_array_equal(c.dist[:4], ref["distortion_coeffs"])
    assert (c.width, c.height) == tuple(ref["resolution"]) and c.model == model and c.name == cam


def test_clover_camera_info_with_14_coefficients():
    for name in ("clover_ov7251.yaml", "clover_fisheye_cam_320x240.yaml"):
        ref = yaml.safe_load((CAL / name).read_text())
        c = load_camera(CAL / name)
        d = np.asarray(ref["distortion_coefficients"]["data"], float)
        assert d.size == 14 and not np.any(d[8:]) and np.any(d[5:8])   # rational terms, zero prism/tilt
        np.testing.assert_array_equal(c.dist, d[:8])
        np.testing.assert_array_equal(c.K.ravel(), ref["camera_matrix"]["data"])
        assert (c.width, c.height, c.model) == (ref["image_width"], ref["image_height"], "radtan")


def test_orbslam_settings_files():
    tum = load_camera(CAL / "orbslam2_TUM1.yaml")       # ORB-SLAM2: Camera.fx, no image size
    np.testing.assert_array_equal([tum.K[0, 0], tum.K[1, 1], tum.K[0, 2], tum.K[1, 2]],
                                  [517.306408, 516.469215, 318.643040, 255.313989])
    np.testing.assert_array_equal(tum.dist[:5], [0.262383, -0.953104, -0.005358, 0.002628, 1.163314])
    assert not tum.size_known and tum.for_frame(640, 480).width == 640
    kb = load_camera(CAL / "orbslam3_TUM-VI.yaml")       # ORB-SLAM3 v1: Camera1.*, KannalaBrandt8
    assert (kb.model, kb.name, kb.width, kb.height) == ("fisheye", "Camera1", 512, 512)
    np.testing.assert_array_equal(kb.dist, [0.003482389402, 0.000715034845, -0.002053236141, 0.000202936736])
    # The same lens as OpenVINS' TUM-VI cam0 (ORB-SLAM3 rounded it to 9 digits).
    ov = load_camera(CAL / "openvins_tum_vi_kalibr_imucam_chain.yaml")
    np.testing.assert_allclose(kb.K, ov.K, rtol=1e-8)
    st = load_camera(CAL / "orbslam2_stereo_EuRoC.yaml")  # `data:[` needs OpenCV's own reader
    assert (st.model, st.width, st.K[0, 0]) == ("none", 752, 435.2046959714599)
    with pytest.raises(CameraError, match=r"camera\.name: no camera 'Camera2' in these ORB-SLAM settings"):
        load_camera(CAL / "orbslam3_TUM-VI.yaml", name="Camera2")


def test_real_fisheye_undistortion_is_right_or_refused():
    cam = load_camera(CAL / "openvins_rs_t265_kalibr_imucam_chain.yaml")   # T265: 163 deg field of view
    u, v = np.meshgrid(np.arange(0, cam.width, 3.0), np.arange(0, cam.height, 3.0))
    uv = np.stack([u, v], axis=-1).reshape(-1, 2)
    ideal = cam.undistort(uv)
    ok = np.isfinite(ideal).all(axis=-1)
    assert 0.5 < ok.mean() < 1.0      # pixels past 90 deg have no pinhole image: refused
    K = cam.K
    x, y = (ideal[ok, 0] - K[0, 2]) / K[0, 0], (ideal[ok, 1] - K[1, 2]) / K[1, 1]
    assert np.abs(cam.project(np.stack([x, y, np.ones_like(x)], -1)) - uv[ok]).max() < 1e-3


def test_clover_aruco_maps_need_their_dictionary():
    with pytest.raises(TagMapError, match=r"map\.family: a marker map \(\.txt\) does not name its tag family.*DICT_4X4_250"):
        load_tagmap(MAPS / "clover_map.txt")
    m = load_tagmap(MAPS / "clover_office_ceiling.txt", family="DICT_4X4_250")
    assert m.family == "DICT_4X4_250" and len(m) == 31 and m.warnings == ()
    rows = [line.split() for line in (MAPS / "clover_office_ceiling.txt").read_text().splitlines() if line.strip()]
    for r in rows:
        t = m[int(r[0])]
        assert t.size == float(r[1])
        np.testing.assert_array_equal(t.T_it[:3, 3], [float(r[2]), float(r[3]), float(r[4])])
    small = load_tagmap(MAPS / "clover_map.txt", family="DICT_4X4_250")
    assert small.ids == [1, 2, 3, 4] and small[4].size == 0.33


def test_apriltag_ros_bundle_and_standalone_files():
    m = load_tagmap(MAPS / "apriltag_ros_uav_tags.yaml")   # one bundle + standalone tags of other sizes
    ref = yaml.safe_load((MAPS / "apriltag_ros_uav_tags.yaml").read_text())["tag_bundles"][0]["layout"]
    assert m.family == "tag36h11" and m.ids == sorted(e["id"] for e in ref)
    from estimator import lie

    for e in ref:
        t = m[e["id"]]
        assert t.size == e["size"]
        np.testing.assert_array_equal(t.T_it[:3, 3], [e["x"], e["y"], e["z"]])
        q = np.array([e["qw"], e["qx"], e["qy"], e["qz"]])
        np.testing.assert_allclose(t.T_it[:3, :3], lie.quaternion_to_rotation(q / np.linalg.norm(q)), atol=1e-12)
    one = load_tagmap(MAPS / "apriltag_ros_uav_tags.yaml", bundle="tag_3")   # a standalone tag as the map
    assert one.ids == [3] and one[3].size == 0.055 and np.array_equal(one[3].T_it, np.eye(4))
    with pytest.raises(TagMapError, match="no bundles and no standalone tags"):
        load_tagmap(MAPS / "apriltag_ros_default_tags.yaml")


ROS2_BUNDLES = """/**:
    ros__parameters:
        family: Standard41h12
        size: 0.173
        tag:
            ids: [9, 14]
            frames: [base, object]
            sizes: [0.162, 0.162]
        tag_bundles:
            bundle_names: ['bundle1', 'bundle2']
            bundle1:
                ids: [0, 1]
                sizes: [0.1, 0.1]
                transforms:
                - "-0.25 0.0 0.0 0.0 0.0 0.0"
                - "0.25 0.0 0.0 0.0 0.0 0.0"
            bundle2:
                ids: [0]
                sizes: [0.1]
                transforms:
                - "+0.25 0.0 0.0 0.0 0.0 0.0"
"""   # christianrauch/apriltag_ros cfg/tags_36h11.yaml at 0236c88f, family changed to test the spelling


def test_apriltag_ros2_parameters():
    m = load_tagmap(MAPS / "apriltag_ros2_tags_36h11.yaml", bundle="object")
    assert (m.family, m.ids, m[14].size) == ("tag36h11", [14], 0.162)
    with pytest.raises(TagMapError, match=r"2 bundle or tag frames \(base, object\); choose one with map\.bundle"):
        load_tagmap(MAPS / "apriltag_ros2_tags_36h11.yaml")
    with pytest.raises(TagMapError, match=r"map\.family: the file says family '36h11' \(tag36h11\), the config 'tag25h9'"):
        load_tagmap(MAPS / "apriltag_ros2_tags_36h11.yaml", family="tag25h9", bundle="base")
    with pytest.raises(TagMapError, match=r"2 bundles \(bundle1, bundle2\); choose one with map\.bundle"):
        parse_tagmap_yaml(ROS2_BUNDLES, "p.yaml")
    b = parse_tagmap_yaml(ROS2_BUNDLES, "p.yaml", bundle="bundle1")
    assert b.family == "tagStandard41h12" and b.ids == [0, 1]
    np.testing.assert_array_equal(b[0].T_it[:3, 3], [-0.25, 0, 0])
    np.testing.assert_array_equal(b[1].T_it[:3, :3], np.eye(3))


def test_tagslam_noise_is_sigma_tau_in_the_tag_frame():
    m = load_tagmap(MAPS / "tagslam_example_tagslam.yaml")
    assert m.name.endswith(":grasp_lab") and m.ids == [0] and m[0].size == 0.12
    np.testing.assert_allclose(np.sqrt(np.diag(m[0].Sigma)), [1e-4] * 3 + [1e-5] * 3)
    # A rotated tag: the tag-frame noise comes out rotated into the world.
    text = """bodies:
 - lab:
     is_static: true
     default_tag_size: 0.2
     tags:
     - id: 4
       pose:
         position: {x: 1.0, y: 2.0, z: 0.5}
         rotation: {x: 0.0, y: 0.0, z: 1.5707963267948966}
         position_noise: {x: 0.01, y: 0.0, z: 0.0}
         rotation_noise: {x: 0.0, y: 0.0, z: 0.02}
"""
    t = parse_tagmap_yaml(text, "tagslam.yaml")[4]
    np.testing.assert_allclose(t.T_it[:3, 3], [1, 2, 0.5])
    np.testing.assert_allclose(t.T_it[:3, 0], [0, 1, 0], atol=1e-15)       # tag x = world y
    # The tag centre's world covariance, p = exp(eps^) p_bar ~ p_bar + rho - [p_bar]x phi, is
    # TagSLAM's 1 cm along the tag's x (= world y) and nothing else: the lever arm of the
    # left perturbation cancels exactly.
    from estimator.lie import so3_hat

    J = np.hstack([np.eye(3), -so3_hat(t.T_it[:3, 3])])
    np.testing.assert_allclose(J @ t.Sigma @ J.T, np.diag([0.0, 1e-4, 0.0]), atol=1e-15)
    assert abs(t.Sigma[5, 5] - 4e-4) < 1e-15     # 0.02 rad about the tag's z = world z


def test_real_photos_apriltag3_and_default_detector():
    pytest.importorskip("pupil_apriltags")
    import cv2

    from estimator.detect import Detector

    img = cv2.imread(str(DATA / "real" / "test_image_multiple_01.png"), cv2.IMREAD_GRAYSCALE)
    ref = {d.tag_id: d for d in Detector(backend="apriltag3").detect(img)}
    ours = {d.tag_id: d for d in Detector().detect(img)}
    assert len(ref) >= 5 and set(ours) <= set(ref)
    # Where both find a tag, the corners agree (order and the half-pixel convention included).
    err = np.concatenate([np.linalg.norm(ours[i].corners - ref[i].corners, axis=1) for i in ours])
    assert np.median(err) < 0.5 and err.max() < 2.0


def test_check_config_refuses_a_backend_without_the_family(tmp_path, capsys):
    import shutil

    from gcs.check_config import run
    from gcs.config import load_config

    shutil.copy(MAPS / "clover_map.txt", tmp_path / "map.txt")
    cfg = tmp_path / "site.toml"
    cfg.write_text('[map]\nfile = "map.txt"\nfamily = "DICT_4X4_250"\n[detector]\nbackend = "apriltag3"\n')
    load_config(cfg)   # the schema accepts the keys
    assert run(type("A", (), {"file": str(cfg)})) == 2
    err = capsys.readouterr().err
    assert "detector.backend: detector backend 'apriltag3' does not detect family 'DICT_4X4_250'" in err
    cfg.write_text('[map]\nfile = "map.txt"\nfamily = "DICT_4X4_250"\n')
    assert run(type("A", (), {"file": str(cfg)})) == 0
    assert "map 4 tags (DICT_4X4_250)" in capsys.readouterr().out


def test_tagslam_square_root_information_noise():
    # R with R^T R = Sigma^-1 in gtsam's [rot; pos] order: here sigmas rot 0.01..0.03, pos 0.1..0.3.
    sig = np.array([0.01, 0.02, 0.03, 0.1, 0.2, 0.3])
    R = np.diag(1 / sig)
    flat = ", ".join(repr(float(v)) for v in R.T.ravel())
    text = f"""bodies:
 - lab:
     is_static: true
     tags:
     - id: 1
       size: 0.1
       pose:
         position: {{x: 0, y: 0, z: 0}}
         rotation: {{x: 0, y: 0, z: 0}}
         R: [{flat}]
"""
    t = parse_tagmap_yaml(text, "poses.yaml")[1]
    np.testing.assert_allclose(np.sqrt(np.diag(t.Sigma)), [0.1, 0.2, 0.3, 0.01, 0.02, 0.03])


def test_opencv_sample_file_without_image_size():
    c = load_camera(CAL / "opencv_tutorial_camera_params.yml")
    np.testing.assert_array_equal(c.K, [[628.158, 0, 324.099], [0, 628.156, 260.908], [0, 0, 1]])
    np.testing.assert_array_equal(c.dist[:5], [0.0995485, -0.206384, 0.00754589, 0.00336531, 0])
    assert not c.size_known and c.for_frame(640, 480).size_known

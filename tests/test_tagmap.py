"""Tag map: native TOML, marker-map text, AprilTag bundle YAML, validation errors."""
from pathlib import Path

import numpy as np
import pytest

from estimator import lie
from estimator.tagmap import (TagMapError, covariance_tag_to_world, load_tagmap, parse_apriltag_bundle_yaml,
                              parse_marker_map, parse_tagmap_toml, tag_corners)

ROOT = Path(__file__).resolve().parents[1]
LAB3 = ROOT / "configs" / "maps" / "lab3.toml"

BASE = """
family = "tag36h11"
default_size = 0.165
{extra}
[[tags]]
id = 0
position = [-1.0, 0.0, 1.5]
rpy_deg = [90.0, 0.0, 0.0]
{tag0}
[[tags]]
id = 1
position = [0.0, 0.0, 1.5]
rpy_deg = [90.0, 0.0, 0.0]
{tag1}
"""


def toml(extra="", tag0="", tag1=""):
    return BASE.format(extra=extra, tag0=tag0, tag1=tag1)


def test_lab3_geometry():
    m = load_tagmap(LAB3)
    assert m.family == "tag36h11" and m.ids == [0, 1, 2]
    for i, x in zip(m.ids, (-1.0, 0.0, 1.0)):
        T = m[i].T_it
        np.testing.assert_allclose(T[:3, 3], [x, 0.0, 1.5])
        np.testing.assert_allclose(T[:3, :3] @ np.eye(3), np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]]), atol=1e-15)
        assert m[i].size == 0.165 and not np.any(m[i].Sigma)
    # top-left corner of tag 1: left (-x_map) and up (+z_map), on the wall
    np.testing.assert_allclose(m[1].corners_map()[0], [-0.0825, 0.0, 1.5825], atol=1e-15)
    T_it, Sigma, sizes = m.arrays([2, 0])
    assert T_it.shape == (2, 4, 4) and Sigma.shape == (2, 6, 6) and list(sizes) == [0.165, 0.165]
    assert T_it[0, 0, 3] == 1.0
    with pytest.raises(KeyError, match="tag id 7"):
        m.arrays([7])


def test_covariance_per_axis_default_and_override_tag_frame():
    text = toml(extra='[default_covariance]\nsigma_xyz = [0.01, 0.0, 0.01]\nsigma_rot_deg = [0.0, 1.0, 0.0]\n',
                tag1='covariance = { frame = "tag", sigma_xyz = [0.02, 0.02, 0.0], sigma_rot_deg = [0.0, 0.0, 2.0] }')
    m = parse_tagmap_toml(text)
    np.testing.assert_allclose(m[0].Sigma, np.diag([1e-4, 0, 1e-4, 0, np.deg2rad(1) ** 2, 0]))
    S_tag = np.diag([4e-4, 4e-4, 0, 0, 0, np.deg2rad(2) ** 2])
    np.testing.assert_allclose(m[1].Sigma, covariance_tag_to_world(m[1].T_it, S_tag), atol=1e-18)
    # in-wall-plane tag axes are world x and z; rotation about the tag normal is about world -y
    Ad = lie.adjoint(m[1].T_it)
    np.testing.assert_allclose(m[1].Sigma, Ad @ S_tag @ Ad.T)
    assert m[1].Sigma[4, 4] == pytest.approx(np.deg2rad(2) ** 2)
    # with_sigma copies, tag frame
    m2 = m.with_sigma(S_tag, ids=[0], frame="tag")
    np.testing.assert_allclose(m2[0].Sigma, covariance_tag_to_world(m[0].T_it, S_tag), atol=1e-18)


def test_tag_frame_covariance_matches_sampled_right_perturbations():
    rng = np.random.default_rng(3)
    T = load_tagmap(LAB3)[2].T_it
    S_tag = np.diag([1e-4, 4e-4, 0.0, 1e-4, 0.0, 3e-4])
    eps_t = rng.multivariate_normal(np.zeros(6), S_tag, size=4000)
    eps_w = lie.se3_log(T @ lie.se3_exp(eps_t) @ lie.se3_inverse(T))     # T exp(e_t) = exp(e_w) T
    np.testing.assert_allclose(np.cov(eps_w.T), covariance_tag_to_world(T, S_tag), atol=2e-5)


def test_matrix_covariance_and_formats_agree():
    S = np.diag([1e-4, 2e-4, 3e-4, 1e-5, 2e-5, 3e-5])
    S[0, 2] = S[2, 0] = 5e-5
    rows = ", ".join("[" + ", ".join(repr(float(v)) for v in r) + "]" for r in S)
    m = parse_tagmap_toml(toml(tag0=f"covariance = {{ matrix = [{rows}] }}"))
    np.testing.assert_allclose(m[0].Sigma, S)
    txt = "# id length x y z yaw pitch roll\n0 0.165 -1 0 1.5 0 0 1.5707963267948966\n\n1 0.165 0 0 1.5 0 0 1.5707963267948966 map # wall\n"
    mm = parse_marker_map(txt, family="tag36h11")
    c = float(np.cos(np.pi / 4))
    yml = f"""
standalone_tags: [{{id: 9, size: 0.1}}]
tag_bundles:
  [
    {{
      name: 'wall',
      layout:
        [
          {{id: 0, size: 0.165, x: -1.0, y: 0.0, z: 1.5, qw: {c!r}, qx: {c!r}, qy: 0.0, qz: 0.0}},
          {{id: 1, size: 0.165, x: 0.0, y: 0.0, z: 1.5, qw: {c!r}, qx: {c!r}, qy: 0.0, qz: 0.0}}
        ]
    }}
  ]
"""
    mb = parse_apriltag_bundle_yaml(yml)
    for other in (mm, mb):
        assert other.ids == [0, 1]
        for i in (0, 1):
            np.testing.assert_allclose(other[i].T_it, m[i].T_it, atol=1e-12)
            assert other[i].size == 0.165


def test_load_by_extension(tmp_path):
    p = tmp_path / "m.txt"
    p.write_text("5 0.2 1 2 3\n")
    with pytest.raises(TagMapError, match=r"m\.txt: map\.family: a marker map \(\.txt\) does not name its tag family"):
        load_tagmap(p)
    m = load_tagmap(p, family="4x4_250")
    assert m.family == "DICT_4X4_250"
    np.testing.assert_allclose(m[5].T_it, lie.make_transform(np.eye(3), [1, 2, 3]))
    with pytest.raises(TagMapError, match="unknown tag map format"):
        load_tagmap(tmp_path / "m.json")
    with pytest.raises(TagMapError, match="cannot read"):
        load_tagmap(tmp_path / "missing.toml")


@pytest.mark.parametrize("text, match", [
    (toml(tag1="").replace("id = 1", "id = 0"), r"tags\[1\] \(tag id 0\): duplicate tag id 0"),
    (toml(tag1="size = -0.1"), r"tags\[1\] \(tag id 1\)\.size: size must be > 0"),
    (toml(tag0="size = 0"), r"tag id 0\)\.size"),
    (toml(tag1="covariance = { matrix = [[1,2,0,0,0,0],[0,1,0,0,0,0],[0,0,1,0,0,0],[0,0,0,1,0,0],[0,0,0,0,1,0],[0,0,0,0,0,1]] }"),
     r"tag id 1\)\.covariance\.matrix: covariance is not symmetric"),
    (toml(tag1="covariance = { matrix = [[1,0,0,0,0,0],[0,-1,0,0,0,0],[0,0,1,0,0,0],[0,0,0,1,0,0],[0,0,0,0,1,0],[0,0,0,0,0,1]] }"),
     r"tag id 1\)\.covariance\.matrix: covariance is not positive semi-definite"),
    (toml(tag0='covariance = { frame = "wall", sigma_xyz = [0.01, 0, 0] }'), r"tag id 0\)\.covariance\.frame: unknown frame 'wall'"),
    (toml().replace('"tag36h11"', '"tag99h1"'), r"family: unknown tag family 'tag99h1'"),
    (toml(tag0="colour = 3"), r"tag id 0\)\.colour: unknown key"),
    (toml().replace("position = [0.0, 0.0, 1.5]", ""), r"tag id 1\)\.position: missing key"),
    (toml(tag0="quaternion = [1, 0, 0, 0]"), r"tag id 0\): give one orientation"),
    (toml(tag1='covariance = { sigma_xyz = [0.01, -0.01, 0] }'), r"tag id 1\)\.covariance: standard deviations must be >= 0"),
    ("family = 'tag36h11'\n[[tags]\n", "not valid TOML"),
])
def test_toml_errors_name_key_and_tag(text, match):
    with pytest.raises(TagMapError, match=match) as info:
        parse_tagmap_toml(text, source="site.toml")
    assert str(info.value).startswith("site.toml: ")


@pytest.mark.parametrize("text, match", [
    ("0 0.165 0 0 0\n# c\n0 0.165 1 0 0\n", r"line 3 \(tag id 0\): duplicate tag id 0 \(first defined at line 1"),
    ("0 0.165\n1 -0.1 0 0\n", r"line 2 \(tag id 1\): size must be > 0"),
    ("0 0.165 0 0 0 0 0 0 base_link\n", r"line 1 \(tag id 0\): unknown parent frame 'base_link'"),
    ("0 0.165 0 0 x\n", r"line 1 \(tag id 0\): expected numbers"),
    ("a 0.165\n", r"line 1: tag id must be an integer"),
    ("# nothing\n", "no tags found"),
])
def test_marker_map_errors_name_line(text, match):
    with pytest.raises(TagMapError, match=match):
        parse_marker_map(text, source="map.txt", family="DICT_4X4_250")


def test_bundle_errors_and_documented_defaults():
    # apriltag_ros documents x, y, z = 0 and qw = 1, qx = qy = qz = 0 when omitted.
    m = parse_apriltag_bundle_yaml("tag_bundles: [{name: a, layout: [{id: 3, size: 0.1, x: 0.5}, {id: 4, size: 0.1, y: 0.2, qw: 0, qz: 1}]}]")
    np.testing.assert_allclose(m[3].T_it, lie.make_transform(np.eye(3), [0.5, 0, 0]))
    np.testing.assert_allclose(m[4].T_it, lie.make_transform(np.diag([-1.0, -1.0, 1.0]), [0, 0.2, 0]), atol=1e-15)
    with pytest.raises(TagMapError, match=r"tag_bundles\[0\]\.layout\[0\] \(tag id 3\)\.size: missing key"):
        parse_apriltag_bundle_yaml("tag_bundles: [{name: a, layout: [{id: 3, x: 0}]}]")
    with pytest.raises(TagMapError, match="not a unit quaternion"):
        parse_apriltag_bundle_yaml("layout: [{id: 3, size: 0.1, x: 0, y: 0, z: 0, qw: 2, qx: 0, qy: 0, qz: 0}]")
    with pytest.raises(TagMapError, match=r"tag_bundles: 2 bundles \(a, b\); choose one with map\.bundle"):
        parse_apriltag_bundle_yaml("tag_bundles: [{name: a, layout: []}, {name: b, layout: []}]")
    with pytest.raises(TagMapError, match=r"map\.bundle: no bundle or standalone tag named 'c'"):
        parse_apriltag_bundle_yaml("tag_bundles: [{name: a, layout: []}, {name: b, layout: []}]", bundle="c")
    with pytest.raises(TagMapError, match="unknown tag family"):
        parse_apriltag_bundle_yaml("layout: []", family="aruco")


def test_shared_pose_warns():
    m = parse_marker_map("1 0.2 0 0 0\n2 0.2 1 0 0\n3 0.2 1 0 0.0004\n", family="DICT_4X4_50")
    assert len(m.warnings) == 1 and m.warnings[0].startswith("tags 2 and 3 share one pose (centres 0.4 mm apart")
    assert parse_marker_map("1 0.2 0 0 0\n2 0.2 1 0 0\n", family="DICT_4X4_50").warnings == ()


def test_family_spellings_and_config_agreement():
    assert parse_tagmap_toml(toml(), family="36h11").family == "tag36h11"
    with pytest.raises(TagMapError, match=r"map\.family: the map says family 'tag36h11', the config 'tag25h9'"):
        parse_tagmap_toml(toml(), source="site.toml", family="tag25h9")
    with pytest.raises(TagMapError, match=r"map\.bundle: a native TOML map has no bundles"):
        parse_tagmap_toml(toml(), source="site.toml", bundle="wall")


def test_tag_corners_order():
    np.testing.assert_allclose(tag_corners(2.0), [[-1, 1, 0], [1, 1, 0], [1, -1, 0], [-1, -1, 0]])


def test_toml_writer_round_trips_poses_and_covariances():
    from estimator.tagmap import Tag, TagMap, parse_tagmap_toml, tagmap_to_toml

    from tests.helpers import random_pose

    rng = np.random.default_rng(3)
    tags = {}
    for i in (4, 9):
        A = rng.normal(size=(6, 6))
        tags[i] = Tag(i, 0.1 + 0.05 * i, random_pose(rng), A @ A.T * 1e-4)
    m = TagMap("tag36h11", tags, "written")
    back = parse_tagmap_toml(tagmap_to_toml(m), "<written>")
    assert back.ids == m.ids and back.family == m.family
    for i in m.ids:
        np.testing.assert_allclose(back[i].T_it, m[i].T_it, atol=1e-12)
        np.testing.assert_allclose(back[i].Sigma, m[i].Sigma, atol=1e-15)
        assert back[i].size == m[i].size

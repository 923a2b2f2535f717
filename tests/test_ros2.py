"""ROS 2 messages over Zenoh (link/ros2.py), checked by an independent CDR implementation
(rosbags) on bytes received by a real Zenoh subscriber on 127.0.0.1."""
from __future__ import annotations

import json
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from estimator import lie
from estimator.outputs import pose_outputs
from link import ros2
from link.bus import Bus, loopback_config
from tests.helpers import free_port, wait_for

rosbags_typesys = pytest.importorskip("rosbags.typesys")
TS = rosbags_typesys.get_typestore(rosbags_typesys.Stores.ROS2_JAZZY)


def random_cov(rng, scales) -> np.ndarray:
    """An SPD 6x6 with cross terms, standard deviations about ``scales``."""
    L = np.diag(scales) @ (np.eye(6) + 0.4 * rng.standard_normal((6, 6)))
    return L @ L.T


def ned_pose(position_ned, rpy_ned_deg):
    R = Rotation.from_euler("ZYX", np.radians(rpy_ned_deg)[::-1]).as_matrix()  # yaw, pitch, roll (intrinsic)
    return np.asarray(position_ned, float), R


def q_wxyz(R) -> np.ndarray:
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


# ----------------------------------------------------------------------------- frames
def test_a_known_ned_pose_becomes_enu_flu():
    """10 m north, 5 m east, 2 m up, heading 30 deg (east of north), pitch 5 deg nose up,
    roll 3 deg left wing down: in ENU it is at (5, 10, 2), heading 60 deg from east, and
    base_link's axes are forward / left / up."""
    p_ned, R_ned_frd = ned_pose([10.0, 5.0, -2.0], [-3.0, 5.0, 30.0])
    cov_ned = random_cov(np.random.default_rng(1), [0.1, 0.2, 0.3, 0.01, 0.02, 0.03])
    p, q, cov = ros2.ned_to_ros(p_ned, q_wxyz(R_ned_frd), cov_ned)
    assert np.allclose(p, [5.0, 10.0, 2.0])
    R = Rotation.from_quat(q).as_matrix()  # scipy is (x, y, z, w), as ROS
    enu = lambda v_ned: np.array([v_ned[1], v_ned[0], -v_ned[2]])  # noqa: E731
    assert np.allclose(R @ [1, 0, 0], enu(R_ned_frd @ [1, 0, 0]))    # forward
    assert np.allclose(R @ [0, 1, 0], enu(R_ned_frd @ [0, -1, 0]))   # left = -right
    assert np.allclose(R @ [0, 0, 1], enu(R_ned_frd @ [0, 0, -1]))   # up = -down
    roll, pitch, yaw = Rotation.from_quat(q).as_euler("xyz")  # fixed axes X, Y, Z: ROS's covariance order
    assert np.allclose(np.degrees([roll, pitch, yaw]), [-3.0, -5.0, 60.0])
    # covariance element by element: x_enu = east, y_enu = north, z_enu = -down,
    # roll' = roll, pitch' = -pitch, yaw' = 90 deg - yaw
    sign = np.array([1, 1, -1, 1, -1, -1])
    perm = [1, 0, 2, 3, 4, 5]
    expected = sign[:, None] * sign[None, :] * cov_ned[np.ix_(perm, perm)]
    assert np.allclose(cov, expected)
    assert cov[0, 0] == cov_ned[1, 1] and cov[2, 5] == cov_ned[2, 5] and cov[0, 4] == -cov_ned[1, 4]
    back = ros2.ros_to_ned(p, q, cov)
    assert np.allclose(back[0], p_ned) and np.allclose(back[2], cov_ned)
    assert np.allclose(lie.quaternion_to_rotation(back[1]), R_ned_frd)


def test_the_converted_covariance_is_that_of_converted_samples():
    """Draw poses from the NED covariance, convert each through its rotation matrix and read
    ROS's fixed-axis roll, pitch, yaw back with scipy: their sample covariance is the one
    ned_to_ros gives (within sampling error), cross terms and signs included."""
    rng = np.random.default_rng(7)
    mean = np.array([3.0, -4.0, -1.5, np.radians(4), np.radians(-6), np.radians(120)])
    cov_ned = random_cov(rng, [0.05, 0.08, 0.03, 0.02, 0.03, 0.04])
    n = 20000
    s = rng.multivariate_normal(mean, cov_ned, size=n)
    Rs = Rotation.from_euler("ZYX", s[:, 5:2:-1]).as_matrix()
    A = ros2.A_ENU_NED
    R_ros = A @ Rs @ ros2.B_FRD_FLU
    rpy_ros = Rotation.from_matrix(R_ros).as_euler("xyz")
    x = np.hstack([s[:, :3] @ A.T, rpy_ros])
    x[:, 3:] = np.unwrap(x[:, 3:] - x[0, 3:], axis=0)
    emp = np.cov(x.T)
    _, _, cov = ros2.ned_to_ros(mean[:3], q_wxyz(Rotation.from_euler("ZYX", mean[5:2:-1]).as_matrix()), cov_ned)
    sd = np.sqrt(np.diag(cov))
    tol = 5 * np.sqrt((np.outer(sd, sd) ** 2 + cov ** 2) / n)  # 5 sigma of a sample covariance element
    assert np.all(np.abs(emp - cov) < tol), np.max(np.abs(emp - cov) / tol)


# ----------------------------------------------------------------------------- CDR
def test_cdr_bytes_decode_with_rosbags_and_are_its_own_encoding():
    rng = np.random.default_rng(3)
    cov = random_cov(rng, [0.1] * 6)
    q = Rotation.random(random_state=4).as_quat()
    stamp_ns = 1_765_000_000_123_456_789
    # frame names whose lengths leave the float64 fields to be padded to 8 bytes
    data = ros2.encode_pose_with_covariance_stamped(stamp_ns, "world", [1.5, -2.0, 3.25], q, cov)
    assert data[:4] == b"\x00\x01\x00\x00"
    msg = TS.deserialize_cdr(data, ros2.POSE_TYPE)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_765_000_000, 123_456_789)
    assert msg.header.frame_id == "world"
    pp = msg.pose.pose
    assert [pp.position.x, pp.position.y, pp.position.z] == [1.5, -2.0, 3.25]
    assert [pp.orientation.x, pp.orientation.y, pp.orientation.z, pp.orientation.w] == list(q)
    assert np.array_equal(msg.pose.covariance.reshape(6, 6), cov)
    assert TS.serialize_cdr(msg, ros2.POSE_TYPE) == data

    odom = ros2.encode_odometry(42_000_000_007, "odom", "base_footprint", [1.5, -2.0, 3.25], q, cov)
    m = TS.deserialize_cdr(odom, ros2.ODOM_TYPE)
    assert (m.header.stamp.sec, m.header.stamp.nanosec) == (42, 7)
    assert (m.header.frame_id, m.child_frame_id) == ("odom", "base_footprint")
    assert np.array_equal(m.pose.covariance.reshape(6, 6), cov)
    assert m.twist.covariance[0] == -1.0 and not m.twist.covariance[1:].any()
    assert TS.serialize_cdr(m, ros2.ODOM_TYPE) == odom


def test_bad_messages_are_refused_with_the_field_named():
    with pytest.raises(ros2.Ros2Error, match="pose.covariance"):
        ros2.encode_pose_with_covariance_stamped(0, "map", [0, 0, 0], [0, 0, 0, 1], np.full((6, 6), np.nan))
    with pytest.raises(ros2.Ros2Error, match="header.stamp"):
        ros2.encode_pose_with_covariance_stamped(2**40 * 10**9, "map", [0, 0, 0], [0, 0, 0, 1], np.eye(6))
    with pytest.raises(ros2.Ros2Error, match="ros2_namespace"):
        ros2.check_namespace("/uav-1")


# ----------------------------------------------------------------------------- names
def test_type_hashes_are_rihs01_of_the_ros2_definitions():
    for t in (ros2.POSE_TYPE, ros2.ODOM_TYPE):
        assert TS.hash_rihs01(t) == ros2.TYPE_HASH[t]
    # rosbags' REP-2016 hash reproduces the one rmw_zenoh's docs/design.md prints for chatter
    assert TS.hash_rihs01("std_msgs/msg/String") == \
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"


def test_key_expressions_of_the_bridge_and_of_rmw_zenoh():
    assert ros2.bridge_key("tagnav/pose") == "tagnav/pose"
    assert ros2.bridge_key("tagnav/pose", "/uav1") == "uav1/tagnav/pose"
    assert ros2.rmw_zenoh_key(0, "tagnav/odom", ros2.ODOM_TYPE) == (
        "0/tagnav/odom/nav_msgs::msg::dds_::Odometry_/" + ros2.TYPE_HASH[ros2.ODOM_TYPE])
    assert ros2.rmw_zenoh_key(2, "tagnav/pose", ros2.POSE_TYPE, "/fleet/uav1") == (
        "2/fleet/uav1/tagnav/pose/geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/"
        + ros2.TYPE_HASH[ros2.POSE_TYPE])
    node, pub = ros2.graph_tokens(0, "aac3178e", "tagnav", "/uav1", [(10, "tagnav/pose", ros2.POSE_TYPE)])
    assert node == "@ros2_lv/0/aac3178e/0/0/NN/%/%uav1/tagnav"
    assert pub == ("@ros2_lv/0/aac3178e/0/10/MP/%/%uav1/tagnav/%uav1%tagnav%pose/"
                   "geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/" + ros2.TYPE_HASH[ros2.POSE_TYPE]
                   + "/::,10:,:,:,,")


# ----------------------------------------------------------------------------- on the wire
def _pose_payload(T_vi, P) -> dict:
    """The service's pose payload (gcs.service._pose_payload fields) for a known pose."""
    o = pose_outputs(T_vi, P)
    return dict(time_us=12_345_678, frame_seq=3, state="tracking", reset_counter=0,
                position_map=o["position_map"].tolist(), position_ned=o["position_ned"].tolist(),
                rpy_ned=o["rpy_ned"].tolist(), q_ned=o["q_ned"].tolist(),
                covariance_ned=o["cov_xyz_rpy_ned"].tolist(), sent=True, tags_used=[1, 2])


def test_a_zenoh_subscriber_decodes_the_json_pose_as_ros2_messages():
    """Service side: a Bus publishing the JSON pose and, with the ROS 2 option, both messages
    on both key layouts. Consumer: a separate Zenoh session on 127.0.0.1 without scouting;
    rosbags decodes what arrives and it equals the JSON pose converted to ENU / FLU."""
    import zenoh
    import zenoh.ext as zext

    rng = np.random.default_rng(11)
    T_vi = lie.se3_exp(np.array([0.4, -1.2, 0.3, 0.05, -0.1, 2.0]))
    P = random_cov(rng, [0.02, 0.02, 0.03, 0.005, 0.005, 0.01])
    pose = _pose_payload(T_vi, P)
    port = free_port()
    bus = Bus(loopback_config(listen_port=port), "uav1")
    pub = ros2.Ros2Publisher(bus, ["pose", "odometry"], ["bridge", "rmw_zenoh"], namespace="/uav1", domain_id=3)
    sub = zenoh.open(loopback_config(connect_ports=[port]).zenoh_config())
    got: dict[str, tuple[bytes, str, bytes | None]] = {}
    tokens: list[str] = []

    def on_sample(s) -> None:
        att = s.attachment.to_bytes() if s.attachment is not None else None
        got.setdefault(str(s.key_expr), (s.payload.to_bytes(), str(s.encoding), att))

    handles = [sub.declare_subscriber(ke, on_sample) for ke in ("uav1/**", "3/**", "tagnav/v1/uav1/pose")]
    handles.append(sub.liveliness().declare_subscriber("@ros2_lv/3/**", lambda s: tokens.append(str(s.key_expr)),
                                                       history=True))
    try:
        keys = {k for ks in pub.info()["keys"].values() for k in ks}
        assert keys == {"uav1/tagnav/pose", "uav1/tagnav/odom",
                        ros2.rmw_zenoh_key(3, "tagnav/pose", ros2.POSE_TYPE, "uav1"),
                        ros2.rmw_zenoh_key(3, "tagnav/odom", ros2.ODOM_TYPE, "uav1")}
        stamp_ns = 1_765_432_100_250_000_000
        for _ in range(100):  # until the routes are up
            bus.publish("pose", pose)
            pub.publish(pose, stamp_ns)
            if wait_for(lambda: keys | {"tagnav/v1/uav1/pose"} <= set(got), 0.05):
                break
        assert keys | {"tagnav/v1/uav1/pose"} <= set(got), sorted(got)
        js = json.loads(got.pop("tagnav/v1/uav1/pose")[0])
        p_exp, q_exp, cov_exp = ros2.ned_to_ros(js["position_ned"], js["q_ned"], js["covariance_ned"])
        # the ROS heading is 90 deg minus the NED yaw, independently of the conversion code
        yaw_ros = Rotation.from_quat(q_exp).as_euler("xyz")[2]
        assert np.isclose(np.cos(yaw_ros - (np.pi / 2 - js["rpy_ned"][2])), 1.0)
        # with the default tag map (ENU -> NED swap) ROS's map is the tag map frame itself
        assert np.allclose(p_exp, js["position_map"])
        R_map_frd = np.linalg.inv(T_vi)[:3, :3]
        assert np.allclose(Rotation.from_quat(q_exp).as_matrix(), R_map_frd @ np.diag([1.0, -1.0, -1.0]))
        for key, (data, encoding, att) in got.items():
            ros_type = ros2.ODOM_TYPE if "odom" in key else ros2.POSE_TYPE
            assert encoding == f"application/cdr;{ros_type}"
            msg = TS.deserialize_cdr(data, ros_type)
            assert msg.header.stamp.sec == 1_765_432_100 and msg.header.stamp.nanosec == 250_000_000
            assert msg.header.frame_id == "map"
            pp = msg.pose.pose
            assert np.allclose([pp.position.x, pp.position.y, pp.position.z], p_exp, atol=1e-12)
            q = np.array([pp.orientation.x, pp.orientation.y, pp.orientation.z, pp.orientation.w])
            assert np.allclose(q, q_exp, atol=1e-12)
            assert np.allclose(msg.pose.covariance.reshape(6, 6), cov_exp, rtol=1e-12, atol=1e-18)
            back_p, back_q, back_cov = ros2.ros_to_ned([pp.position.x, pp.position.y, pp.position.z], q,
                                                       msg.pose.covariance)
            assert np.allclose(back_p, js["position_ned"]) and np.allclose(back_cov, js["covariance_ned"])
            assert np.isclose(abs(back_q @ np.asarray(js["q_ned"])), 1.0)
            if ros_type == ros2.ODOM_TYPE:
                assert msg.child_frame_id == "base_link"
            if key.startswith("3/"):  # rmw_zenoh: sequence number, UNIX source time, GID
                seq, ts_ns, gid = zext.z_deserialize(tuple[zext.Int64, zext.Int64, list[zext.UInt8]], zenoh.ZBytes(att))
                assert seq >= 1 and abs(ts_ns * 1e-9 - time.time()) < 60 and len(gid) == 16
            else:
                assert att is None
        assert wait_for(lambda: set(pub.tokens) <= set(tokens)), tokens
        assert any(t.endswith("/NN/%/%uav1/tagnav") for t in tokens)
        assert pub.counters["published"] >= 1 and pub.counters["no_stamp"] == 0
    finally:
        for h in handles:
            h.undeclare()
        sub.close()
        bus.close()


def test_the_service_publishes_ros2_from_its_config(tmp_path):
    """[bus] ros2 keys reach the service: its publisher, the vehicle-clock stamp, and with the
    UNIX stamp and no vehicle clock yet, no message (counted) rather than a wrong time."""
    from gcs.config import ConfigError, load_config
    from gcs.service import Service

    port = free_port()
    site = tmp_path / "site.toml"
    site.write_text(f'[bus]\nlisten = ["tcp/127.0.0.1:{port}"]\nros2 = ["pose"]\nros2_keys = ["bridge"]\n'
                    'ros2_stamp = "vehicle"\nros2_frame_id = "odom"\n[service]\nvehicle_id = "uav1"\n'
                    '[audit]\nenabled = false\n')
    svc = Service(load_config(site))
    svc._start_bus()
    assert svc.bus is not None and svc.ros2 is not None, svc.errors
    sub = zenoh_session(port)
    got = []
    h = sub.declare_subscriber("tagnav/pose", lambda s: got.append(s.payload.to_bytes()))
    try:
        pose = _pose_payload(lie.se3_exp(np.array([1.0, 2.0, 0.5, 0.0, 0.0, 0.3])), np.eye(6) * 1e-4)
        for _ in range(100):
            svc._publish_ros2(pose)
            if wait_for(lambda: got, 0.05):
                break
        msg = TS.deserialize_cdr(got[0], ros2.POSE_TYPE)
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (12, 345_678_000)  # time_us 12_345_678
        assert msg.header.frame_id == "odom"
        assert svc.status()["ros2"]["keys"] == {"pose": ["tagnav/pose"]}
        svc.cfg.bus.ros2_stamp = "unix"  # no MAVLink link: the vehicle clock is not mapped
        n = svc.ros2.counters["published"]
        svc._publish_ros2(pose)
        assert svc.ros2.counters["published"] == n and svc.ros2.counters["no_stamp"] == 1
    finally:
        h.undeclare()
        sub.close()
        svc.stop(timeout=2.0)
    site.write_text('[bus]\nros2 = ["pose", "twist"]\n')
    with pytest.raises(ConfigError, match=r"site.toml: bus.ros2: unknown 'twist'"):
        load_config(site)


def zenoh_session(port: int):
    import zenoh

    return zenoh.open(loopback_config(connect_ports=[port]).zenoh_config())


@pytest.mark.parametrize("withhold", [False, True])
def test_ros2_carries_only_the_poses_the_autopilot_got(withhold):
    """A flight (fake vehicle, service, real Zenoh subscriber on the bridge key): every
    PoseWithCovarianceStamped on ``tagnav/pose`` is an estimate the vehicle received over
    MAVLink, stamped with its time of validity. With every estimate withheld
    (``filter.max_position_sigma_m = 0.001``: lost), the JSON pose still tells each one
    (``sent`` false), and ROS 2 gets nothing, as the autopilot."""
    from gcs.demo import fly

    cdr: list[bytes] = []
    sub: dict = {}

    def monitor(svc) -> None:
        if not sub and svc.bus is not None:
            port = int(svc.cfg.bus.listen[0].rsplit(":", 1)[1])
            s = zenoh_session(port)
            sub.update(session=s, handle=s.declare_subscriber("tagnav/pose", lambda m: cdr.append(m.payload.to_bytes())))

    ov = {"bus.ros2": ["pose"], "bus.ros2_keys": ["bridge"], "bus.ros2_stamp": "vehicle", "audit.enabled": False}
    if withhold:
        ov["filter.max_position_sigma_m"] = 0.001
    try:
        res = fly("sls", duration=6.0, overrides=ov, subscribe=("pose",), monitor=monitor, log=lambda *a: None)
    finally:
        if sub:
            sub["handle"].undeclare()
            sub["session"].close()
    poses = res["bus"]["pose"]
    sent_us = {p["time_us"] for p in poses if p["sent"]}
    received_us = set(res["trace"]["usec"])  # what the vehicle got over MAVLink
    stamps_us = []
    for data in cdr:
        msg = TS.deserialize_cdr(data, ros2.POSE_TYPE)
        stamps_us.append(msg.header.stamp.sec * 1_000_000 + msg.header.stamp.nanosec // 1000)
    ros = res["service"]["ros2"]
    # how many poses and estimates there are is the CPU left; each check below is on every one
    assert poses, res["service"]["core"]
    if withhold:
        assert not sent_us and not received_us, (len(sent_us), len(received_us))
        # (the status is read before the service stops: a pose or two may come after it)
        assert not stamps_us and ros["published"] == 0 and ros["withheld"] >= len(poses) - 5, (len(stamps_us), ros)
    else:
        # how many depends on the load (too old ones are withheld); ROS 2 gets each estimate that
        # left on the MAVLink wire, so nearly every one the vehicle received
        assert stamps_us and len(set(stamps_us) & received_us) >= 0.9 * len(received_us), \
            (len(stamps_us), len(received_us), len(sent_us), ros)
        withheld_us = {p["time_us"] for p in poses if not p["sent"]}
        assert not set(stamps_us) & withheld_us, sorted(set(stamps_us) & withheld_us)[:5]
        # Published when TagNav hands the estimate to its MAVLink link; the link's own check as it
        # leaves (its age on the wire, a silent vehicle, a clock reset) may still drop one, counted;
        # and the vehicle stops listening at the end of its flight
        mav = res["service"]["mavlink"]
        dropped_on_the_wire = sum(mav.get(k, 0) for k in ("tx_too_old", "tx_vehicle_silent", "tx_old_clock",
                                                          "tx_future", "tx_missed_slot", "tx_decimated"))
        during = {t for t in stamps_us if t <= max(received_us)}
        assert len(during - received_us) <= dropped_on_the_wire, (sorted(during - received_us)[:5], mav)
        assert ros["withheld"] >= len(withheld_us) - 5, (ros, len(withheld_us))

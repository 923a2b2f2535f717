"""The pose as ROS 2 messages over Zenoh: CDR encoder, frame conversion, key expressions.

Two ROS 2 types, encoded here (no ROS installation, no serialization library):
``geometry_msgs/msg/PoseWithCovarianceStamped`` on ``/tagnav/pose`` and
``nav_msgs/msg/Odometry`` on ``/tagnav/odom``, in plain CDR as ROS 2 puts it on the wire
(XCDR1 little-endian: the 4-byte encapsulation header ``00 01 00 00``, then every primitive
aligned to its own size counted from the end of that header, strings as a uint32 length
that counts the terminating NUL).

Two key layouts (docs/bus.md, "ROS 2"):

- **zenoh-bridge-ros2dds**: the topic name without its leading '/', after the bridge's
  ``namespace`` option (``ros2_utils.rs`` ``ros2_name_to_key_expr``); the bridge writes the
  payload to DDS unchanged (``route_subscriber.rs`` ``route_zenoh_message_to_dds``) once a
  local ROS 2 subscriber exists.
- **rmw_zenoh**: ``<domain_id>/<fully qualified name without leading '/'>/<DDS type
  name>/<RIHS01 type hash>`` and an attachment of sequence number, source timestamp and
  publisher GID (ros2/rmw_zenoh ``docs/design.md``, "Topic and Service name mapping" and
  "Publishers"; ``liveliness_utils.cpp`` ``TopicInfo::TopicInfo``), plus the graph
  liveliness tokens of a node and its publishers (same document, "Graph Cache"), so that
  ``ros2 topic list`` / ``ros2 topic echo`` find the topic and its type.

Frames (REP 103 / REP 105): the pose is published in ``map`` = ENU (x east, y north, z up),
the autopilot's local NED frame with its axes relabelled, and ``base_link`` = FLU (x
forward, y left, z up) from the body FRD, the same convention as MAVROS. With the default
tag map (``map.ned_rotation = "enu"``, no yaw, no offset) this ``map`` is the tag map frame.
"""
from __future__ import annotations

import hashlib
import itertools
import struct
import time
from typing import Any, Iterable

import numpy as np

from estimator import lie

POSE_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
ODOM_TYPE = "nav_msgs/msg/Odometry"
TOPICS = {"pose": ("tagnav/pose", POSE_TYPE), "odometry": ("tagnav/odom", ODOM_TYPE)}
LAYOUTS = ("bridge", "rmw_zenoh")
STAMPS = ("unix", "vehicle")

# REP-2016 type hashes (RIHS01 = SHA-256 of the type description that
# rosidl_generator_type_description generates). Computed with rosbags'
# Typestore.hash_rihs01 for Humble to Kilted (the message definitions have not changed);
# the same function gives std_msgs/msg/String the hash of rmw_zenoh's docs/design.md
# example, and tests/test_ros2.py checks both against rosbags.
TYPE_HASH = {
    POSE_TYPE: "RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e",
    ODOM_TYPE: "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
}

CDR_LE = b"\x00\x01\x00\x00"  # encapsulation: CDR (XCDR1), little-endian, no options
ENCODING = "application/cdr"

# ENU <- NED (x_e = y_n, y_e = x_n, z_e = -z_n) and FRD <- FLU (y and z flip). Both are
# reflections, so an attitude R_ned_frd becomes R_enu_flu = A R B, and with
# A = Rz(90 deg) Rx(180 deg), B = Rx(180 deg) its ZYX Euler angles map exactly:
# roll -> roll, pitch -> -pitch, yaw -> pi/2 - yaw. The (x, y, z, roll, pitch, yaw)
# covariance is therefore transformed by the constant J = diag(A, diag(1, -1, -1)), exactly.
A_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
B_FRD_FLU = np.diag([1.0, -1.0, -1.0])
J_ROS_NED = np.zeros((6, 6))
J_ROS_NED[:3, :3] = A_ENU_NED
J_ROS_NED[3:, 3:] = np.diag([1.0, -1.0, -1.0])


class Ros2Error(ValueError):
    """A ROS 2 option or message that cannot be built (names the field)."""


# ---------------------------------------------------------------------------- frames
def ned_to_ros(position_ned, q_ned, cov_ned) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TagNav's pose (NED position, quaternion (w, x, y, z) of body FRD w.r.t. NED, 6x6
    covariance of (x, y, z, roll, pitch, yaw) in NED) -> ROS's (ENU position, quaternion
    (x, y, z, w) of base_link FLU w.r.t. map ENU, 6x6 covariance of (x, y, z, rotation
    about X, Y, Z: fixed-axis roll, pitch, yaw) in ENU/FLU)."""
    p = A_ENU_NED @ np.asarray(position_ned, dtype=float).reshape(3)
    R = A_ENU_NED @ lie.quaternion_to_rotation(np.asarray(q_ned, dtype=float).reshape(4)) @ B_FRD_FLU
    w, x, y, z = lie.rotation_to_quaternion(R, validate=False)
    cov = np.asarray(cov_ned, dtype=float).reshape(6, 6)
    return p, np.array([x, y, z, w]), J_ROS_NED @ cov @ J_ROS_NED.T


def ros_to_ned(position_enu, q_xyzw, cov_ros) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The inverse of :func:`ned_to_ros` (A, B and J are their own inverses)."""
    p = A_ENU_NED @ np.asarray(position_enu, dtype=float).reshape(3)
    x, y, z, w = np.asarray(q_xyzw, dtype=float).reshape(4)
    R = A_ENU_NED @ lie.quaternion_to_rotation(np.array([w, x, y, z])) @ B_FRD_FLU
    cov = np.asarray(cov_ros, dtype=float).reshape(6, 6)
    return p, lie.rotation_to_quaternion(R, validate=False), J_ROS_NED @ cov @ J_ROS_NED.T


# ---------------------------------------------------------------------------- CDR
class CdrWriter:
    """XCDR1 little-endian writer: alignment counted from after the encapsulation header."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def _align(self, n: int) -> None:
        self._buf += b"\x00" * (-len(self._buf) % n)

    def int32(self, v: int) -> None:
        self._align(4)
        self._buf += struct.pack("<i", v)

    def uint32(self, v: int) -> None:
        self._align(4)
        self._buf += struct.pack("<I", v)

    def float64s(self, values) -> None:
        self._align(8)
        a = np.asarray(values, dtype="<f8").reshape(-1)
        self._buf += a.tobytes()

    def string(self, s: str) -> None:
        data = s.encode("utf-8")
        if b"\x00" in data:
            raise Ros2Error(f"string {s!r}: contains NUL")
        self.uint32(len(data) + 1)
        self._buf += data + b"\x00"

    def time(self, sec: int, nanosec: int) -> None:  # builtin_interfaces/msg/Time
        self.int32(sec)
        self.uint32(nanosec)

    def data(self) -> bytes:
        return CDR_LE + bytes(self._buf)


def _stamp(stamp_ns: int) -> tuple[int, int]:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    if not -2**31 <= sec < 2**31:
        raise Ros2Error(f"header.stamp: {stamp_ns} ns does not fit builtin_interfaces/msg/Time (int32 seconds)")
    return sec, nsec


def _pose_with_covariance(w: CdrWriter, position, q_xyzw, cov) -> None:
    w.float64s(position)              # geometry_msgs/Point
    w.float64s(q_xyzw)                # geometry_msgs/Quaternion (x, y, z, w)
    cov = np.asarray(cov, dtype=float)
    if cov.shape != (6, 6) or not np.all(np.isfinite(cov)):
        raise Ros2Error(f"pose.covariance: expected a finite 6x6 matrix, got shape {cov.shape}")
    w.float64s(cov)                   # float64[36], row-major


def encode_pose_with_covariance_stamped(stamp_ns: int, frame_id: str, position, q_xyzw, cov) -> bytes:
    """``geometry_msgs/msg/PoseWithCovarianceStamped`` as CDR bytes (header included)."""
    w = CdrWriter()
    w.time(*_stamp(stamp_ns))
    w.string(frame_id)
    _pose_with_covariance(w, position, q_xyzw, cov)
    return w.data()


# The filter estimates the pose only: the twist is zero with covariance[0] = -1, ROS's
# convention (sensor_msgs/Imu) for "this part is not estimated".
NO_TWIST_COV = np.zeros((6, 6))
NO_TWIST_COV[0, 0] = -1.0


def encode_odometry(stamp_ns: int, frame_id: str, child_frame_id: str, position, q_xyzw, cov,
                    twist=None, twist_cov=NO_TWIST_COV) -> bytes:
    """``nav_msgs/msg/Odometry`` as CDR bytes; ``twist`` (linear, angular) in child_frame_id (None: zero)."""
    twist = np.zeros(6) if twist is None else twist
    w = CdrWriter()
    w.time(*_stamp(stamp_ns))
    w.string(frame_id)
    w.string(child_frame_id)
    _pose_with_covariance(w, position, q_xyzw, cov)
    w.float64s(np.asarray(twist, dtype=float).reshape(6))   # Twist: linear, angular
    w.float64s(np.asarray(twist_cov, dtype=float).reshape(36))
    return w.data()


# ---------------------------------------------------------------------------- names and keys
def check_namespace(namespace: str, where: str = "bus.ros2_namespace") -> str:
    """'' or '/a/b' style ROS namespace -> 'a/b' (no leading or trailing '/')."""
    ns = (namespace or "").strip("/")
    for tok in ns.split("/") if ns else []:
        if not tok or not (tok[0].isalpha() or tok[0] == "_") or not all(c.isalnum() or c == "_" for c in tok):
            raise Ros2Error(f"{where}: {namespace!r} is not a ROS namespace; expected names of letters, "
                            "digits and '_' separated by '/', e.g. '/uav1'")
    return ns


def dds_type_name(ros_type: str) -> str:
    """``pkg/msg/Name`` -> ``pkg::msg::dds_::Name_`` (the DDS name rmw_zenoh's keys carry)."""
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def fully_qualified_name(topic: str, namespace: str = "") -> str:
    """``/<namespace>/<topic>`` (ROS 2 fully qualified name)."""
    ns = check_namespace(namespace)
    return "/" + "/".join(p for p in (ns, topic.strip("/")) if p)


def bridge_key(topic: str, namespace: str = "") -> str:
    """zenoh-bridge-ros2dds key: the ROS name without its leading '/', after the bridge's
    ``namespace`` (whose local ROS 2 nodes see the topic as ``/<topic>``)."""
    return fully_qualified_name(topic, namespace)[1:]


def rmw_zenoh_key(domain_id: int, topic: str, ros_type: str, namespace: str = "") -> str:
    """``<domain_id>/<fully_qualified_name>/<type_name>/<type_hash>`` (rmw_zenoh design.md)."""
    return f"{int(domain_id)}/{fully_qualified_name(topic, namespace)[1:]}/{dds_type_name(ros_type)}/{TYPE_HASH[ros_type]}"


def rmw_attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's publication attachment (design.md "Publishers"; the zenoh-ext serializer
    of ``AttachmentData::serialize_to_zbytes``): int64 LE sequence number, int64 LE source
    timestamp (ns since the UNIX epoch), a 1-byte length (16) and the 16-byte GID."""
    if len(gid) != 16:
        raise Ros2Error(f"gid: expected 16 bytes, got {len(gid)}")
    return struct.pack("<qqB", sequence_number, source_timestamp_ns, 16) + bytes(gid)


def mangle(name: str) -> str:
    """rmw_zenoh's liveliness mangling: every '/' becomes '%' ('' -> '%')."""
    return name.replace("/", "%") if name else "%"


# QoS chunk of a liveliness token (liveliness_utils.cpp qos_to_keyexpr: fields equal to
# rmw_zenoh's defaults are left empty): reliable, volatile, keep-last with depth 10, the
# form design.md shows for a default rclcpp subscription (``::,10:,:,:,,``).
QOS_KEYEXPR = "::,10:,:,:,,"


def graph_tokens(domain_id: int, zid: str, node_name: str, namespace: str,
                 publishers: Iterable[tuple[int, str, str]]) -> list[str]:
    """Liveliness keys of one node (id 0) and its publishers ``(entity_id, topic, type)``
    (design.md "Graph Cache": ``@ros2_lv/<domain>/<zid>/<nid>/<eid>/<kind>/<enclave>/
    <namespace>/<node>[/<topic>/<type>/<hash>/<qos>]``)."""
    ns = check_namespace(namespace)
    base = f"@ros2_lv/{int(domain_id)}/{zid}/0"
    node_ns = mangle("/" + ns if ns else "")
    keys = [f"{base}/0/NN/%/{node_ns}/{node_name}"]
    for eid, topic, ros_type in publishers:
        keys.append(f"{base}/{eid}/MP/%/{node_ns}/{node_name}/{mangle(fully_qualified_name(topic, ns))}/"
                    f"{dds_type_name(ros_type)}/{TYPE_HASH[ros_type]}/{QOS_KEYEXPR}")
    return keys


# ---------------------------------------------------------------------------- publisher
class Ros2Publisher:
    """Publishes each pose payload (``gcs.service`` ``_pose_payload``) as ROS 2 messages on a
    ``link.bus.Bus``: ``messages`` of ``TOPICS``, ``layouts`` of ``LAYOUTS``.

    Only poses that went to the autopilot (``sent`` true) are published: neither message type
    has a field for TagNav's verdict, and a ROS consumer (MAVROS ``vision_pose``, a planner)
    takes whatever arrives as a measurement, so a pose TagNav withheld (lost, not confirmed,
    too old, no vehicle clock) is counted in ``withheld`` and not published, and ROS 2 sees
    what the autopilot sees. The JSON ``pose`` keeps every pose with its ``state`` and ``sent``.
    """

    def __init__(self, bus, messages: Iterable[str] = ("pose", "odometry"), layouts: Iterable[str] = LAYOUTS,
                 namespace: str = "", domain_id: int = 0, frame_id: str = "map",
                 child_frame_id: str = "base_link", node_name: str = "tagnav"):
        self.messages = list(dict.fromkeys(messages))
        self.layouts = list(dict.fromkeys(layouts))
        for m in self.messages:
            if m not in TOPICS:
                raise Ros2Error(f"bus.ros2: unknown message {m!r}; expected some of {sorted(TOPICS)}")
        for lay in self.layouts:
            if lay not in LAYOUTS:
                raise Ros2Error(f"bus.ros2_keys: unknown layout {lay!r}; expected some of {list(LAYOUTS)}")
        if not 0 <= int(domain_id) <= 232:
            raise Ros2Error(f"bus.ros2_domain_id: {domain_id}; expected 0..232")
        for what, v in (("ros2_frame_id", frame_id), ("ros2_child_frame_id", child_frame_id)):
            if not v or "\x00" in v:
                raise Ros2Error(f"bus.{what}: {v!r}; expected a non-empty frame name")
        self.bus = bus
        self.namespace = check_namespace(namespace)
        self.domain_id = int(domain_id)
        self.frame_id, self.child_frame_id = frame_id, child_frame_id
        self.keys: dict[str, list[tuple[str, str]]] = {}  # message -> [(layout, key)]
        for m in self.messages:
            topic, ros_type = TOPICS[m]
            self.keys[m] = [(lay, bridge_key(topic, self.namespace) if lay == "bridge"
                             else rmw_zenoh_key(self.domain_id, topic, ros_type, self.namespace))
                            for lay in self.layouts]
        self._seq = {m: itertools.count(1) for m in self.messages}  # per publisher, as rmw_zenoh
        zid = bus.zid
        # A GID per publisher, stable for this session (rmw_zenoh derives its own from the entity).
        self._gid = {m: hashlib.sha256(f"{zid}/{m}".encode()).digest()[:16] for m in self.messages}
        self.tokens: list[str] = []
        if "rmw_zenoh" in self.layouts:
            pubs = [(10 + i, TOPICS[m][0], TOPICS[m][1]) for i, m in enumerate(self.messages)]
            self.tokens = graph_tokens(self.domain_id, zid, node_name, self.namespace, pubs)
            for k in self.tokens:
                bus.declare_token(k)
        self.counters = {"published": 0, "withheld": 0, "no_stamp": 0, "errors": 0}

    def encode(self, pose: dict, stamp_ns: int) -> dict[str, bytes]:
        """The CDR bytes of each message for a pose payload (fields of docs/bus.md ``pose``)."""
        p, q, cov = ned_to_ros(pose["position_ned"], pose["q_ned"], pose["covariance_ned"])
        out = {}
        if "pose" in self.messages:
            out["pose"] = encode_pose_with_covariance_stamped(stamp_ns, self.frame_id, p, q, cov)
        if "odometry" in self.messages:
            out["odometry"] = encode_odometry(stamp_ns, self.frame_id, self.child_frame_id, p, q, cov)
        return out

    def publish(self, pose: dict, stamp_ns: int | None) -> None:
        """Publish ``pose`` with header stamp ``stamp_ns`` (None: no usable time, counted); a pose
        whose ``sent`` is not true (withheld from the autopilot, or not saying) is counted, not sent."""
        if pose.get("sent") is not True:
            self.counters["withheld"] += 1
            return
        if stamp_ns is None:
            self.counters["no_stamp"] += 1
            return
        now_ns = time.time_ns()
        for m, data in self.encode(pose, stamp_ns).items():
            ros_type = TOPICS[m][1]
            seq = next(self._seq[m])
            for lay, key in self.keys[m]:
                att = rmw_attachment(seq, now_ns, self._gid[m]) if lay == "rmw_zenoh" else None
                self.bus.publish_key(key, data, f"{ENCODING};{ros_type}", attachment=att)
        self.counters["published"] += 1

    def info(self) -> dict[str, Any]:
        return dict(keys={m: [k for _, k in ks] for m, ks in self.keys.items()}, **self.counters)

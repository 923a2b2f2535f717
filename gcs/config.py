"""Service configuration: one TOML file, validated strictly (``tagnav check-config FILE``).

The schema below is the single source of truth: defaults, types, and the text of
docs/configuration.md (``python -m gcs.config --markdown`` regenerates it). A key that is not
in the schema is an error (a typo must not be silently ignored); every error names the file,
the dotted key and what was expected. Relative paths resolve against the config file.
"""
from __future__ import annotations

import copy
import math
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tagnav_configs import shipped, shipped_dir

SHIPPED = shipped_dir()                  # the installed configs/ folder (package tagnav_configs)
DEFAULT_CONFIG = shipped("default.toml")
MAX_CONFIG_BYTES = 256 << 10   # a config is a few kB
MAX_CONFIG_ITEMS = 10_000      # values and lines (estimator.tagmap.size_problem)


def resolve_path(value: str, base: Path | None) -> Path:
    """A file named in a config: absolute as given; relative against ``base`` (the config
    file's folder), and where nothing of that name is there, the shipped file of that name
    (``cameras/bebop2.yaml`` of a copied default.toml) if there is one."""
    p = Path(value).expanduser()
    if p.is_absolute():
        return p
    beside = (base or SHIPPED) / p
    if not beside.exists() and (SHIPPED / p).is_file():
        return SHIPPED / p
    return beside


class ConfigError(ValueError):
    """A config problem: ``str(err)`` is '<file>: <key>: <what was wrong>; expected <what>'."""


@dataclass(frozen=True)
class Opt:
    kind: str          # "str", "int", "float", "bool", "path", "list[str]", "vec3", "choice", "table", "rates"
    default: Any
    doc: str
    choices: tuple = ()
    minimum: float | None = None
    maximum: float | None = None
    optional: bool = False  # None / "" allowed (feature off)


SCHEMA: dict[str, dict[str, Opt]] = {
    "service": {
        "vehicle_id": Opt("str", "drone1", "Name of this vehicle on the bus: keys are `tagnav/v1/<vehicle_id>/...`."),
        "log_format": Opt("choice", "plain", "Log lines on stderr: `plain` text or `json` (one object per line).", ("plain", "json")),
        "log_level": Opt("choice", "info", "Least severe level logged.", ("debug", "info", "warning", "error")),
        "record": Opt("path", "", "If set, record video frames and telemetry of the run to this file (see `tagnav record`).", optional=True),
    },
    "mavlink": {
        "url": Opt("str", "udpin:127.0.0.1:14550", "Connection to the autopilot: `udpin:HOST:PORT`, `udpout:HOST:PORT`, `tcp:HOST:PORT`, `tcpin:HOST:PORT` or a serial device `/dev/ttyUSB0,921600`."),
        "system_id": Opt("int", 0, "Our MAVLink system id; 0 takes the vehicle's own (learned from its heartbeat).", minimum=0, maximum=255),
        "component_id": Opt("int", 197, "Our component id (197 = MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY).", minimum=1, maximum=255),
        "signing_key_file": Opt("path", "", "File with the 32-byte MAVLink 2 signing key (raw or 64 hex characters). With a key set, unsigned input is rejected.", optional=True),
        "attitude_rate_hz": Opt("float", 50.0, "Rate requested for ATTITUDE (MAV_CMD_SET_MESSAGE_INTERVAL).", minimum=1.0, maximum=500.0),
        "local_position_rate_hz": Opt("float", 50.0, "Rate requested for LOCAL_POSITION_NED (body velocity input).", minimum=1.0, maximum=500.0),
        "imu_rate_hz": Opt("float", 0.0, "Rate requested for HIGHRES_IMU. Only `filter.propagation = \"imu\"` uses it, and then 0 (the default) requests 200 Hz (100-200 Hz is what it needs); with another propagation 0 requests nothing: at 50 Hz it alone is ~30 kbit/s, and with ATTITUDE and LOCAL_POSITION_NED at 50 Hz (~32 kbit/s) it would not fit a 57.6 kbit/s telemetry radio (the imu propagation needs a WiFi-class link).", minimum=0.0, maximum=1000.0),
        "vehicle_system_id": Opt("int", 0, "System id of the vehicle; 0 takes the first autopilot heartbeat's, then keeps it (shown in the status under `mavlink.vehicle`). Frames from any other system are counted and ignored.", minimum=0, maximum=255),
        "vehicle_component_id": Opt("int", 0, "Component id of the autopilot; 0 takes that heartbeat's. Frames from other components are counted and ignored.", minimum=0, maximum=255),
        "destinations": Opt("list[str]", [], "Extra UDP destinations (`IPV4:PORT`) that get a copy of everything sent to the vehicle. Nothing else is ever sent to a sender: with `udpin` the service writes only to the address the vehicle's heartbeat came from."),
        "timesync_max_rtt_ms": Opt("float", 1000.0, "Longest TIMESYNC round trip used for the clock offset (WiFi ~60 ms, telemetry radios 300 ms or more). The offset comes from the lowest-delay samples and its uncertainty (about half the best round trip) is in the status.", minimum=1.0, maximum=10000.0),
        "max_speed_m_s": Opt("float", 50.0, "Telemetry faster than this (|velocity|) is implausible: not used, counted and logged once.", minimum=0.1, maximum=1000.0),
        "max_rate_deg_s": Opt("float", 2000.0, "Body rates above this (any axis) are implausible: not used, counted and logged once.", minimum=1.0, maximum=10000.0),
        "origin_confirm_s": Opt("float", 30.0, "The origin is resent every second until the vehicle reports it back (GPS_GLOBAL_ORIGIN) or for this long; the status says `confirmed` or `unconfirmed`.", minimum=1.0, maximum=3600.0),
        "link_kbit_s": Opt("float", 0.0, "Capacity of the telemetry link (a SiK radio's air rate, e.g. 57.6 or 64), kbit/s; 0 = not limited. The requested streams are scaled to use at most half of it, the estimates limited to what fits in 60 % (ODOMETRY left out first), so nothing queues in the radio.", minimum=0.0, maximum=100000.0),
        "send_odometry": Opt("bool", False, "Also send ODOMETRY (331) for each estimate (PX4 prefers it)."),
        "send_delay_ms": Opt("float", 0.0, "Hold every estimate until its capture time + this (vehicle clock) before it is sent, so that it reaches the autopilot a constant time after the capture whatever the pipeline took (slower ones leave at once; status `mavlink.hold`). 0 = send at once. Over WiFi or a radio PX4 stamps estimates on arrival: set it to the pipeline's p95 (status `mavlink.queued_age_ms_p95`) and `EKF2_EV_DELAY` to what `mavlink.time_advice` says; ArduPilot needs less (its p50). Must be below `filter.max_age_ms` (docs/setup-px4.md, docs/setup-ardupilot.md).", minimum=0.0, maximum=1000.0),
        "origin_lat_deg": Opt("float", None, "If set (with lon/alt), send SET_GPS_GLOBAL_ORIGIN and SET_HOME_POSITION at start, until the vehicle confirms it (ArduPilot needs an origin without GPS).", optional=True, minimum=-90, maximum=90),
        "origin_lon_deg": Opt("float", None, "Origin longitude, degrees.", optional=True, minimum=-180, maximum=180),
        "origin_alt_m": Opt("float", None, "Origin altitude (AMSL), metres.", optional=True, minimum=-1000, maximum=10000),
    },
    "video": {
        "source": Opt("str", "udp://127.0.0.1:5600", "Video URI: `udp://HOST:PORT` (H.264 in MPEG-TS or RTP, told apart by the first datagrams; `?format=ts` or `?format=rtp` fixes it), `rtp://HOST:PORT`, `rtsp://[USER:PASS@]HOST[:PORT]/PATH[?transport=udp|tcp]` (an IP camera; TagNav is the RTSP client, UDP by default), `file:PATH`, `v4l2:/dev/video0`, `zenoh:KEY`."),
        "timestamps": Opt("choice", "stream", "Where a frame's capture time comes from. `stream`: the stream's timestamps are the vehicle's clock (the fake vehicle, a companion computer that stamps PTS with the autopilot's time). `mapped`: the stream's timestamps on the camera's own clock, any epoch (GStreamer's 0, an IP camera's), mapped onto the vehicle clock by the lower envelope of arrival - PTS, drift tracked, minus `latency_ms`; the mode for third-party cameras, and the default for an `rtsp://` source, which refuses `stream` (an RTSP session's RTP timestamps start at a random value). `arrival`: arrival time minus `latency_ms` (a stream without timestamps).", ("stream", "mapped", "arrival")),
        "latency_ms": Opt("float", 0.0, "With `timestamps = \"mapped\"` or `\"arrival\"`: the fixed part of the capture-to-arrival latency (exposure, encoding, the link's least delay); `mapped` measures everything above it.", minimum=0.0, maximum=2000.0),
        "max_image_pixels": Opt("int", 16777216, "`zenoh:` sources: a bus image whose header (or JPEG frame header) says more pixels is refused before decoding and counted (`oversize`). H.264 sources (`udp://`, `rtp://`, `rtsp://`): frames of more pixels are not used, counted (`oversize`) and named in `video_error`.", minimum=1, maximum=268435456),
    },
    "camera": {
        "calibration": Opt("path", "cameras/bebop2.yaml", "Camera calibration file: OpenCV FileStorage YAML/XML, ROS camera_info YAML, Kalibr / OpenVINS camchain YAML or ORB-SLAM2/3 settings (docs/calibration.md)."),
        "name": Opt("str", "", "Which camera of a multi-camera calibration: `cam1` of a Kalibr / OpenVINS chain, `Camera2` of ORB-SLAM3 settings. Unset: the first (`cam0`, `Camera1`).", optional=True),
        "position": Opt("vec3", [0.0, 0.0, 0.0], "Camera position in the vehicle body frame (FRD), metres.", minimum=-10, maximum=10),
        "rpy_deg": Opt("vec3", [0.0, 0.0, 0.0], "Camera orientation w.r.t. the vehicle as ZYX roll, pitch, yaw (degrees); zeros = looking forward, pitch -20 = tilted 20 degrees down.", minimum=-360, maximum=360),
        "mount_sigma_m": Opt("float", 0.0, "Uncertainty of the mount's position (1 sigma per axis of the camera frame), metres. With `filter.mode = \"schmidt\"` the filter carries it as a consider state, so a mount that is a little off does not make it over-confident (docs/schmidt.md).", minimum=0.0, maximum=0.5),
        "mount_sigma_deg": Opt("float", 0.0, "The same for the mount's orientation, degrees.", minimum=0.0, maximum=30.0),
    },
    "map": {
        "file": Opt("path", "maps/lab3.toml", "Tag map: native TOML, ArUco marker-map text (Clover `aruco_pose`), apriltag_ros 1/2 YAML or TagSLAM YAML, see docs/tag-map.md."),
        "family": Opt("str", "", "Tag family for maps that do not name it: an AprilTag family (`tag36h11`, `tagStandard41h12`, ...) or an OpenCV ArUco dictionary (`DICT_4X4_250`, Clover's). Required for marker-map text; for apriltag_ros 1 and TagSLAM the default is `tag36h11`; a map that names its family must agree.", optional=True),
        "bundle": Opt("str", "", "Which part of a YAML map is the map: an apriltag_ros bundle (or a standalone tag's name), a TagSLAM body. Unset: the only one (or TagSLAM's `default_body`).", optional=True),
        "ned_rotation": Opt("str", "enu", "Map -> NED rotation: `enu` (x_ned = y_map, y_ned = x_map, z_ned = -z_map) or `ned` (the map is already NED)."),
        "ned_offset": Opt("vec3", [0.0, 0.0, 0.0], "Position of the map origin in NED, metres.", minimum=-100000, maximum=100000),
        "yaw_deg": Opt("float", 0.0, "Extra rotation of the map about the vertical before the NED swap (map heading), degrees.", minimum=-360, maximum=360),
    },
    "detector": {
        "backend": Opt("choice", "opencv", "AprilTag detector: `opencv` (ArUco module) or `apriltag3` (pupil-apriltags, install `tagnav[apriltag3]`).", ("opencv", "apriltag3")),
        "refine": Opt("bool", True, "Sub-pixel corner refinement."),
        "roi_tracking": Opt("bool", True, "While tracking, search only around the tags where the filter predicts them (the whole frame every `full_frame_every` frames and after a miss)."),
        "direct_tracking": Opt("bool", True, "With `roi_tracking`: refine each tracked tag straight from the corners the filter predicts and check its code there, with no marker search (one in its box only when that fails); `python tools/bench_replay.py` gives the CPU a frame of both on a recorded flight (docs/service.md \"Per frame\")."),
        "full_frame_every": Opt("int", 15, "Search the whole frame at least every this many frames while tracking (new tags come into view).", minimum=1, maximum=1000),
    },
    "filter": {
        "mode": Opt("choice", "tie", "`tie`: TIE-EKF (tag installation error in the noise, eq. [19]); `ekf`: the plain EKF baseline (Sigma_tau = 0).", ("tie", "ekf", "schmidt", "augmented")),
        "sigma_px": Opt("float", 1.0, "Pixel noise of a detected corner, pixels (1 sigma).", minimum=0.01, maximum=50.0),
        "sigma_v": Opt("float", 0.05, "Noise of the body velocity input, m/s per axis.", minimum=0.0, maximum=10.0),
        "sigma_w_deg": Opt("float", 0.5, "Noise of the body rate input, deg/s per axis.", minimum=0.0, maximum=100.0),
        "rates_delay_ms": Opt("float", 0.0, "How far the autopilot's body rates lag the motion (its low-passed gyro; ArduPilot: a second-order filter at `INS_GYRO_FILTER` Hz delays by sqrt(2) / (2 pi INS_GYRO_FILTER), 11 ms at 20 Hz): the rates are integrated this much earlier than their time stamps. 0 = as stamped.", minimum=0.0, maximum=200.0),
        "gating": Opt("bool", True, "Reject a tag whose normalised innovation fails the chi-square test."),
        "gate_prob": Opt("float", 0.999, "Chi-square gate probability (8 degrees of freedom per tag).", minimum=0.5, maximum=0.999999),
        "init_min_tags": Opt("int", 2, "Initialise by PnP only from a frame with at least this many known tags: one small tag has two nearly equally good poses (the planar ambiguity).", minimum=1, maximum=20),
        "init_wait_s": Opt("float", 3.0, "After this long with fewer tags in view than `init_min_tags`, initialise from what is seen.", minimum=0.0, maximum=600.0),
        "max_age_ms": Opt("float", 150.0, "Never send an estimate older than this after the frame's capture.", minimum=1.0, maximum=1000.0),
        "max_coast_s": Opt("float", 2.0, "Coasting (no tag in view) longer than this -> lost: stop sending vision.", minimum=0.0, maximum=60.0),
        "max_position_sigma_m": Opt("float", 0.5, "Position 1-sigma (largest axis) above this -> lost.", minimum=0.001, maximum=100.0),
        "telemetry_timeout_s": Opt("float", 0.5, "Twist inputs older than this are not held: the prediction assumes no motion with inflated noise.", minimum=0.01, maximum=10.0),
        "stale_sigma_v": Opt("float", 1.0, "Velocity noise (m/s) used while telemetry is stale.", minimum=0.0, maximum=100.0),
        "propagation": Opt("choice", "twist-bias", "Motion model between frames: `twist` predicts with the autopilot's body velocity and rates as given (white noise `sigma_v`, `sigma_w_deg`); `twist-bias` also estimates the velocity input's error in the autopilot's local NED frame as a filter state (first-order Gauss-Markov, `velocity_bias_tau_s`, `velocity_bias_sigma`), for an autopilot whose velocity is its own estimate and drifts without GPS; `imu` propagates pose, velocity, gyro and accelerometer biases and the camera-IMU time offset with the vehicle's IMU samples (HIGHRES_IMU, else SCALED_IMU or RAW_IMU, requested at `mavlink.imu_rate_hz`), so it uses no velocity from the autopilot at all.", ("twist", "twist-bias", "imu")),
        "velocity_bias_tau_s": Opt("float", 20.0, "`twist-bias`: correlation time of the velocity input's error, seconds.", minimum=0.1, maximum=3600.0),
        "velocity_bias_sigma": Opt("float", 1.0, "`twist-bias`: standard deviation of the velocity input's error, m/s per NED axis (its prior at initialisation, and with `velocity_bias_tau_s` a random walk of sigma sqrt(2 / tau) m/s/sqrt(s) over short times).", minimum=0.001, maximum=20.0),
    },
    "audit": {
        "enabled": Opt("bool", True, "Live tag audit: every `every_s` seconds, re-estimate the installation error of the tags seen in the last `window_s` seconds (augmented filter + smoother, off the per-frame path), publish it on `tagnav/v1/<id>/audit` and list moved tags in the status."),
        "level": Opt("float", 0.001, "Significance level at which a tag is flagged as moved.", minimum=1e-9, maximum=0.5),
        "window_s": Opt("float", 30.0, "Length of flight the live audit looks at, seconds.", minimum=2.0, maximum=3600.0),
        "every_s": Opt("float", 5.0, "How often the live audit runs, seconds.", minimum=0.5, maximum=3600.0),
        "rate_hz": Opt("float", 3.0, "Frames a second the live audit takes (its run time grows with its window's frames: `python tools/bench_audit.py --rates 5,3,2 --seeds 3` gave 0.13-0.14 s a run at 3 against 0.27-0.36 s at 5, and 0.6-1.06 s at 15, for a 30 s window, with the same flags and displacements; consecutive views of a tag add little that the map and the motion do not fix). It needs about 5 s of frames before its first run (6 x `rate_hz` frames).", minimum=0.5, maximum=120.0),
        "tolerance_m": Opt("float", 0.01, "For tags whose map gives no installation covariance: the installation tolerance the audit tests against (1 sigma, each axis of the tag frame), metres.", minimum=1e-4, maximum=1.0),
        "tolerance_deg": Opt("float", 1.0, "The same, for rotation about each tag axis, degrees.", minimum=0.01, maximum=45.0),
    },
    "bus": {
        "enabled": Opt("bool", True, "Publish on Zenoh."),
        "mode": Opt("choice", "peer", "Zenoh session mode.", ("peer", "client", "router")),
        "listen": Opt("list[str]", [], "Zenoh listen endpoints, e.g. `tcp/127.0.0.1:7447` (`configs/default.toml`). Empty: no listener, the session only connects (never Zenoh's own default, every interface on a random port)."),
        "connect": Opt("list[str]", [], "Zenoh endpoints to connect to (a router, other peers)."),
        "multicast_scouting": Opt("bool", False, "Zenoh multicast scouting (off: only explicit endpoints)."),
        "tls_root_ca": Opt("path", "", "PEM certificate of the CA that signed the certificates of the sessions this one talks to (Zenoh `root_ca_certificate`). Setting it turns TLS on: every `listen`/`connect` endpoint must then be `tls/HOST:PORT`, and a certificate must name the host it is reached at (e.g. `IP:127.0.0.1`).", optional=True),
        "tls_certificate": Opt("path", "", "PEM certificate of this session, presented when it listens (and when it connects, with `tls_mutual`).", optional=True),
        "tls_private_key": Opt("path", "", "PEM private key of `tls_certificate`.", optional=True),
        "tls_mutual": Opt("bool", False, "Mutual TLS: sessions that connect must present a certificate signed by `tls_root_ca` (Zenoh `enable_mtls`)."),
        "user": Opt("str", "", "User name this session authenticates with to the sessions it connects to (Zenoh `usrpwd`; with `password`).", optional=True),
        "password": Opt("str", "", "Password for `user`.", optional=True),
        "users_file": Opt("path", "", "File of `user:password` lines: only these may connect to this session (Zenoh `dictionary_file`). Without it, and without `tls_mutual`, any process that reaches a listen endpoint joins the bus.", optional=True),
        "session_id": Opt("str", "", "Fixed Zenoh session id (1-32 hex digits, not starting with 0), so that consumers can pin the session that answers for this vehicle (docs/bus.md); unset: a random id, published in the status as `bus.zid`.", optional=True),
        "config_file": Opt("path", "", "A Zenoh JSON5 config file that is the whole session configuration (access control, QUIC, ...); the other session keys of this table must then be left unset.", optional=True),
        "publish_detections": Opt("bool", True, "Publish each frame's detections."),
        "publish_telemetry": Opt("bool", True, "Publish the twist inputs (decimated to 10 Hz)."),
        "ros2": Opt("list[str]", [], "ROS 2 messages published besides the JSON, CDR-encoded (docs/bus.md, \"ROS 2\"): `pose` (`geometry_msgs/msg/PoseWithCovarianceStamped` on `/tagnav/pose`), `odometry` (`nav_msgs/msg/Odometry` on `/tagnav/odom`). Empty: JSON only."),
        "ros2_keys": Opt("list[str]", ["bridge", "rmw_zenoh"], "Key layouts of the ROS 2 messages: `bridge` (zenoh-bridge-ros2dds: `<ros2_namespace>/tagnav/pose`), `rmw_zenoh` (`<ros2_domain_id>/<ros2_namespace>/tagnav/pose/<type>/<type hash>` with rmw_zenoh's attachment and graph tokens)."),
        "ros2_namespace": Opt("str", "", "ROS 2 namespace, e.g. `/uav1`: the bridge's `namespace` option (the bridge's ROS nodes see `/tagnav/pose`), and with rmw_zenoh the topic becomes `/uav1/tagnav/pose`.", optional=True),
        "ros2_domain_id": Opt("int", 0, "`ROS_DOMAIN_ID` of the rmw_zenoh keys.", minimum=0, maximum=232),
        "ros2_stamp": Opt("choice", "unix", "Clock of the ROS 2 header stamp, always the frame's capture time: `unix` (mapped from the vehicle clock to this host's UNIX time, what ROS tools and tf expect; no message before the clock mapping exists) or `vehicle` (the vehicle's boot clock, as MAVLink `usec`).", ("unix", "vehicle")),
        "ros2_frame_id": Opt("str", "map", "Header `frame_id`: the ENU frame of the autopilot's local NED (REP 103/105)."),
        "ros2_child_frame_id": Opt("str", "base_link", "Odometry `child_frame_id`: the body, FLU."),
    },
}


#: A ``[[camera]]`` entry (several cameras on one vehicle): its own keys, its ``mount`` table
#: (the keys of [camera] that place it on the vehicle) and its ``video`` table (the keys of
#: [video]; a key left out takes the [video] table's value).
CAMERA_ENTRY: dict[str, Opt] = {
    "name": Opt("str", "", "The camera's name in the status and logs (`forward`, `down`); unique among the entries. Required."),
    "calibration": SCHEMA["camera"]["calibration"],
    "calibration_name": Opt("str", "", "Which camera of a multi-camera calibration (what `camera.name` is in the one-camera form). Unset: the first.", optional=True),
}
CAMERA_MOUNT_KEYS = ("position", "rpy_deg", "mount_sigma_m", "mount_sigma_deg")


def _expected(opt: Opt) -> str:
    if opt.kind == "choice":
        return "one of " + ", ".join(repr(c) for c in opt.choices)
    rng = ""
    if opt.minimum is not None or opt.maximum is not None:
        rng = f" in [{opt.minimum if opt.minimum is not None else '-inf'}, {opt.maximum if opt.maximum is not None else 'inf'}]"
    return {"str": "a string", "path": "a file path (string)", "int": "an integer", "float": "a number",
            "bool": "true or false", "list[str]": "a list of strings", "vec3": "a list of 3 numbers"}[opt.kind] + rng


def _short(value) -> str:
    """``repr`` of a value from a file, bounded in length and depth (an error message must not
    be the file's megabytes, nor recurse through its nesting)."""
    import reprlib

    r = reprlib.Repr()
    r.maxlevel, r.maxlist, r.maxdict, r.maxstring, r.maxother = 3, 8, 8, 80, 80
    return r.repr(value)


def _coerce(value, opt: Opt, where: str):
    def fail(msg: str = ""):
        raise ConfigError(f"{where}: {msg or f'got {_short(value)}'}; expected {_expected(opt)}")

    if value is None or (opt.optional and value == ""):
        if opt.optional:
            return None
        fail()
    k = opt.kind
    if k in ("str", "path"):
        if not isinstance(value, str):
            fail()
        return value
    if k == "choice":
        if value not in opt.choices:
            fail()
        return value
    if k == "bool":
        if not isinstance(value, bool):
            fail()
        return value
    if k == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            fail()
    if k == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            fail()
        value = float(value)
    if k in ("int", "float"):
        if (opt.minimum is not None and value < opt.minimum) or (opt.maximum is not None and value > opt.maximum):
            fail(f"{value!r} is out of range")
        return value
    if k == "list[str]":
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            fail()
        return list(value)
    if k == "vec3":
        if (not isinstance(value, list) or len(value) != 3
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)):
            fail()
        if any((opt.minimum is not None and v < opt.minimum) or (opt.maximum is not None and v > opt.maximum)
               for v in value):
            fail(f"{value!r} is out of range")
        return [float(v) for v in value]
    raise AssertionError(k)  # pragma: no cover


class Config:
    """A validated config: ``cfg.section.key`` (attribute access) plus ``cfg.path``."""

    def __init__(self, values: dict, path: Path | None):
        self._values = values
        self.path = path
        for section, entries in values.items():
            if section != "cameras":
                setattr(self, section, _Section(entries))
        entries = values.get("cameras") or [dict(
            name=values["camera"]["name"] or "camera", calibration=values["camera"]["calibration"],
            calibration_name=values["camera"]["name"], mount={k: values["camera"][k] for k in CAMERA_MOUNT_KEYS},
            video=dict(values["video"]))]
        #: The vehicle's cameras: ``name``, ``calibration``, ``calibration_name``, the mount keys
        #: (``position``, ``rpy_deg``, ``mount_sigma_m``, ``mount_sigma_deg``) and ``video`` (the
        #: [video] keys); one entry for the one-camera form ([camera] + [video]).
        self.cameras = [_Section(dict({k: v for k, v in e.items() if k not in ("mount", "video")}, **e["mount"],
                                      video=_Section(dict(e["video"])))) for e in entries]

    def as_dict(self) -> dict:
        """The values as a config that validates again (several cameras as the [[camera]] list)."""
        out = copy.deepcopy(self._values)
        if "cameras" in out:
            out["camera"] = out.pop("cameras")
        return out

    def resolve(self, value: str | None) -> Path | None:
        """A path from the config, relative to the config file's folder."""
        if not value:
            return None
        return resolve_path(value, self.path.parent if self.path else None)


class _Section:
    def __init__(self, entries: dict):
        self.__dict__.update(entries)

    def __repr__(self):  # pragma: no cover
        return f"Section({self.__dict__})"


def validate(data: dict, source: str = "<config>", base: Path | None = None, check_files: bool = True) -> dict:
    """Merge ``data`` over the defaults, checking every key; returns the plain nested dict."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: the top level must be a table")
    data = dict(data)
    entries = data.pop("camera") if isinstance(data.get("camera"), list) else None
    out: dict[str, dict] = {}
    for section, opts in SCHEMA.items():
        out[section] = {k: copy.deepcopy(o.default) for k, o in opts.items()}
        for k, o in opts.items():  # default files are the shipped ones, wherever the config is
            if o.kind == "path" and o.default:
                out[section][k] = str(shipped(o.default))
    for section, table in data.items():
        if section not in SCHEMA:
            raise ConfigError(f"{source}: [{section}]: unknown section; expected one of {', '.join(SCHEMA)}")
        if not isinstance(table, dict):
            raise ConfigError(f"{source}: {section}: must be a table [{section}]")
        for key, value in table.items():
            where = f"{source}: {section}.{key}"
            opt = SCHEMA[section].get(key)
            if opt is None:
                close = [k for k in SCHEMA[section] if _similar(k, key)]
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                raise ConfigError(f"{where}: unknown key{hint}; expected one of {', '.join(SCHEMA[section])}")
            out[section][key] = _coerce(value, opt, where)
    if entries is not None:
        out["cameras"] = _camera_entries(entries, out, source)
        first = out["cameras"][0]
        out["camera"] = dict(calibration=first["calibration"], name=first["calibration_name"], **first["mount"])
        out["video"] = dict(first["video"])
    origin = [out["mavlink"][k] for k in ("origin_lat_deg", "origin_lon_deg", "origin_alt_m")]
    if any(v is not None for v in origin) and not all(v is not None for v in origin):
        raise ConfigError(f"{source}: mavlink.origin_lat_deg/origin_lon_deg/origin_alt_m: set all three or none")
    if out["mavlink"]["send_delay_ms"] and out["mavlink"]["send_delay_ms"] >= out["filter"]["max_age_ms"]:
        raise ConfigError(f"{source}: mavlink.send_delay_ms: {out['mavlink']['send_delay_ms']} ms would make every "
                          f"estimate older than filter.max_age_ms ({out['filter']['max_age_ms']} ms); expected less")
    _check_vehicle_id(out["service"]["vehicle_id"], source)
    if out["map"]["ned_rotation"] not in ("enu", "ned"):
        raise ConfigError(f"{source}: map.ned_rotation: got {out['map']['ned_rotation']!r}; expected 'enu' or 'ned'")
    _check_endpoints(out, source)
    _check_video_timestamps(out, data, source, entries)
    if check_files:
        base = base or SHIPPED
        files = [(f"{section}.{key}", out[section][key]) for section, key in (
            ("camera", "calibration"), ("map", "file"), ("mavlink", "signing_key_file"), *_extra_file_keys(out))]
        if "cameras" in out:
            files[0:1] = [(f"camera[{i}].calibration", e["calibration"]) for i, e in enumerate(out["cameras"])]
        for where, v in files:
            if v:
                p = resolve_path(v, base)
                if not p.is_file():
                    raise ConfigError(f"{source}: {where}: file {str(p)!r} does not exist; expected an existing file")
        if out["service"]["record"]:
            _check_record_path(resolve_path(out["service"]["record"], base), source)
        key_file = out["mavlink"]["signing_key_file"]
        if key_file:
            from link.mavlink import MavlinkError, load_signing_key

            try:
                load_signing_key(resolve_path(key_file, base))
            except MavlinkError as exc:
                raise ConfigError(f"{source}: mavlink.signing_key_file: {exc}") from None
    if out["bus"]["enabled"]:
        _check_bus(out["bus"], source, base or SHIPPED, check_files)
    return out


def _check_vehicle_id(vid: str, source: str) -> None:
    """One Zenoh key chunk (``tagnav/v1/<vehicle_id>/...``): the bus refuses anything else."""
    bad = [c for c in vid if c in "/*$?#@" or not c.isprintable() or c.isspace()]
    if not vid or bad or len(vid) > 64:
        got = f"{_short(vid)} holds {bad[0]!r}" if bad else f"{_short(vid)} ({len(vid)} characters)"
        raise ConfigError(f"{source}: service.vehicle_id: {got}; expected 1-64 printable characters without "
                          "spaces or / * $ ? # @ (one key chunk of tagnav/v1/<vehicle_id>/...)")


#: The recording formats ``service.record`` takes, by file extension (gcs/record.py, gcs/mcap_record.py).
RECORD_FORMATS = (".tnrec", ".mcap")


def _check_record_path(p: Path, source: str) -> None:
    """``service.record``: a recording file that ``run`` can create, checked before it starts."""
    import os

    def fail(msg: str):
        raise ConfigError(f"{source}: service.record: {msg}")

    if p.suffix.lower() not in RECORD_FORMATS:
        fail(f"{str(p)!r}: unknown recording format {p.suffix!r}; expected a file ending in "
             f"{' or '.join(RECORD_FORMATS)}")
    if not p.parent.is_dir():
        fail(f"{str(p)!r}: the folder {str(p.parent)!r} does not exist; expected a file in an existing folder")
    if p.exists() and not p.is_file():
        fail(f"{str(p)!r} exists and is not a regular file (a device or a folder); expected a file to write")
    if not os.access(p if p.exists() else p.parent, os.W_OK):
        fail(f"{str(p)!r}: not writable by this user; expected a file the service can write")


def _camera_entries(entries, out: dict, source: str) -> list[dict]:
    """The ``[[camera]]`` list, each entry complete: name, calibration, calibration_name,
    mount (the [camera] mount keys) and video (the [video] keys, defaulting to that table's)."""
    if not entries or not all(isinstance(e, dict) for e in entries):
        raise ConfigError(f"{source}: camera: got {entries!r}; expected one [camera] table or [[camera]] tables")
    sections = {"mount": {k: SCHEMA["camera"][k] for k in CAMERA_MOUNT_KEYS}, "video": SCHEMA["video"]}
    cams: list[dict] = []
    for i, entry in enumerate(entries):
        here = f"{source}: camera[{i}]"
        cam = {k: copy.deepcopy(o.default) for k, o in CAMERA_ENTRY.items()}
        cam["calibration"] = str(shipped(CAMERA_ENTRY["calibration"].default))
        cam["mount"] = {k: copy.deepcopy(o.default) for k, o in sections["mount"].items()}
        cam["video"] = copy.deepcopy(out["video"])
        for key, value in entry.items():
            if key in sections:
                if not isinstance(value, dict):
                    raise ConfigError(f"{here}.{key}: got {value!r}; expected a table ({key} = {{ ... }} or [camera.{key}])")
                for k, v in value.items():
                    opt = sections[key].get(k)
                    if opt is None:
                        close = [c for c in sections[key] if _similar(c, k)]
                        hint = f" (did you mean {close[0]!r}?)" if close else ""
                        raise ConfigError(f"{here}.{key}.{k}: unknown key{hint}; expected one of {', '.join(sections[key])}")
                    cam[key][k] = _coerce(v, opt, f"{here}.{key}.{k}")
                continue
            opt = CAMERA_ENTRY.get(key)
            if opt is None:
                allowed = [*CAMERA_ENTRY, *sections]
                close = [c for c in allowed if _similar(c, key)]
                if key in CAMERA_MOUNT_KEYS:
                    close = ["mount"]
                elif key in SCHEMA["video"]:
                    close = ["video"]
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                raise ConfigError(f"{here}.{key}: unknown key{hint}; expected one of {', '.join(allowed)}")
            cam[key] = _coerce(value, opt, f"{here}.{key}")
        if not cam["name"]:
            raise ConfigError(f"{here}.name: missing; expected the camera's name (a non-empty string, e.g. \"down\")")
        for j, other in enumerate(cams):
            if other["name"] == cam["name"]:
                raise ConfigError(f"{here}.name: {cam['name']!r} is also camera[{j}]'s; expected a unique name")
            if other["video"]["source"] == cam["video"]["source"]:
                raise ConfigError(f"{here}.video.source: {cam['video']['source']!r} is also camera[{j}]'s; "
                                  "expected one video source per camera")
        try:
            parse_video_uri(cam["video"]["source"])
        except ValueError as exc:
            raise ConfigError(f"{here}.video.source: {exc}") from None
        if len(entries) > 1:
            for k in ("mount_sigma_m", "mount_sigma_deg"):
                if cam["mount"][k]:
                    raise ConfigError(f"{here}.mount.{k}: the mount consider state is carried for one camera only; "
                                      "expected 0 with several cameras")
        cams.append(cam)
    if len(cams) > 1 and out["service"]["record"]:
        raise ConfigError(f"{source}: service.record: a recording keeps one camera's video; expected unset "
                          f"with several [[camera]] entries ({len(cams)})")
    return cams


BUS_FILE_KEYS = ("tls_root_ca", "tls_certificate", "tls_private_key", "users_file", "config_file")


def _extra_file_keys(out: dict) -> list[tuple[str, str]]:
    """File keys of [bus] (TLS certificates, Zenoh config file) that are set."""
    return [("bus", k) for k in BUS_FILE_KEYS if out["bus"].get(k)]


def bus_config(bus: dict, resolve=lambda v: v):
    """``link.bus.BusConfig`` from the ``[bus]`` values (``resolve``: config-relative paths)."""
    from link.bus import BusConfig

    tls = None
    if bus.get("tls_root_ca") or bus.get("tls_certificate"):
        tls = {}
        if bus.get("tls_root_ca"):
            tls["root_ca_certificate"] = str(resolve(bus["tls_root_ca"]))
        if bus.get("tls_certificate"):
            cert, key = str(resolve(bus["tls_certificate"])), str(resolve(bus["tls_private_key"]))
            tls.update(listen_certificate=cert, listen_private_key=key)
            if bus.get("tls_mutual"):
                tls.update(connect_certificate=cert, connect_private_key=key)
        if bus.get("tls_mutual"):
            tls["enable_mtls"] = True
    users = bus.get("users_file")
    cfile = bus.get("config_file")
    return BusConfig(mode=bus["mode"], listen=bus["listen"], connect=bus["connect"],
                     multicast_scouting=bus["multicast_scouting"], tls=tls, user=bus.get("user") or None,
                     password=bus.get("password") or None, users_file=str(resolve(users)) if users else None,
                     session_id=bus.get("session_id") or None, config_file=str(resolve(cfile)) if cfile else None)


def _check_bus(bus: dict, source: str, base: Path, check_files: bool) -> None:
    """[bus] as a whole: TLS and auth keys that belong together, endpoints, and with files
    checked, PEM files that are PEM and a Zenoh config file that Zenoh accepts."""
    def fail(key: str, msg: str):
        raise ConfigError(f"{source}: bus.{key}: {msg}")

    if bool(bus.get("tls_certificate")) != bool(bus.get("tls_private_key")):
        fail("tls_private_key" if bus.get("tls_certificate") else "tls_certificate",
             "tls_certificate and tls_private_key go together; expected both or neither")
    if bus.get("tls_certificate") and not bus.get("tls_root_ca"):
        fail("tls_root_ca", "a certificate without the CA that checks the other side; expected a PEM file")
    if bus.get("tls_mutual") and not bus.get("tls_certificate"):
        fail("tls_mutual", "mutual TLS needs this session's tls_certificate and tls_private_key")
    if bool(bus.get("user")) != bool(bus.get("password")):
        fail("password" if bus.get("user") else "user", "user and password go together; expected both or neither")
    from link import ros2

    for key, allowed in (("ros2", ros2.TOPICS), ("ros2_keys", ros2.LAYOUTS)):
        bad = [v for v in bus.get(key) or [] if v not in allowed]
        if bad:
            fail(key, f"unknown {bad[0]!r}; expected some of {', '.join(repr(a) for a in allowed)}")
    if bus.get("ros2") and not bus.get("ros2_keys"):
        fail("ros2_keys", "empty while bus.ros2 asks for messages; expected 'bridge' and/or 'rmw_zenoh'")
    try:
        ros2.check_namespace(bus.get("ros2_namespace") or "")
    except ValueError as exc:
        fail("ros2_namespace", str(exc).split(": ", 1)[1])
    import re

    for key in ("ros2_frame_id", "ros2_child_frame_id"):
        if not bus.get(key):
            fail(key, "empty; expected a frame name")
        if not re.fullmatch(r"[A-Za-z0-9_./-]{1,256}", bus[key]):
            fail(key, f"got {_short(bus[key])}; expected a frame name of 1-256 letters, digits, '_', '.', '/', '-'")
    if bus.get("config_file"):
        set_too = [k for k in ("listen", "connect", "tls_root_ca", "tls_certificate", "user", "users_file", "session_id")
                   if bus.get(k)] + (["mode"] if bus["mode"] != "peer" else []) \
            + (["multicast_scouting"] if bus["multicast_scouting"] else [])
        if set_too:
            fail(set_too[0], "set while bus.config_file is the whole Zenoh configuration; expected one or the other")

    def resolve(v):
        return resolve_path(v, base)

    if check_files:
        for key in ("tls_root_ca", "tls_certificate", "tls_private_key"):
            if bus.get(key):
                head = resolve(bus[key]).read_bytes()[:4096]
                if b"-----BEGIN " not in head:
                    fail(key, f"file {str(resolve(bus[key]))!r} is not PEM; expected a '-----BEGIN ...' block")
    elif bus.get("config_file"):
        return  # nothing to check without reading it
    try:
        bus_config(bus, resolve).zenoh_config()
    except ValueError as exc:
        msg = str(exc)
        key = msg.split(":", 1)[0]
        key = {"tls": "tls_root_ca", "extra": "config_file"}.get(key, key)
        fail(key, msg.split(":", 1)[1].strip() if ":" in msg else msg)


def parse_video_uri(uri: str):
    """(kind, target, query) of a video URI, by the parser VideoSource opens it with."""
    from link.video import parse_uri

    return parse_uri(uri)


def _check_endpoints(out: dict, source: str) -> None:
    """The MAVLink URL and the video URI through the parsers the service opens them with,
    so that check-config refuses exactly what ``run`` would (a port out of range, a missing
    port, an unknown scheme)."""
    from link.mavlink import MavlinkError, parse_destination, parse_url

    try:
        parse_url(out["mavlink"]["url"])
    except MavlinkError as exc:
        raise ConfigError(f"{source}: mavlink.url: {exc}") from None
    for i, dest in enumerate(out["mavlink"].get("destinations") or []):
        try:
            parse_destination(dest)
        except MavlinkError as exc:
            raise ConfigError(f"{source}: mavlink.destinations[{i}]: {exc}") from None
    try:
        parse_video_uri(out["video"]["source"])
    except ValueError as exc:
        raise ConfigError(f"{source}: video.source: {exc}") from None


def _check_video_timestamps(out: dict, data: dict, source: str, entries: list | None = None) -> None:
    """``timestamps`` for each video source: ``mapped`` for rtsp:// when not given, never ``stream``."""
    from link.video.source import check_timestamps, default_timestamps

    shared = "timestamps" in (data.get("video") or {})
    tables = [("video", out["video"], shared)]
    if out.get("cameras"):
        tables = [(f"camera[{i}].video", cam["video"], shared or "timestamps" in ((entries or [{}] * (i + 1))[i]
                                                                                   .get("video") or {}))
                  for i, cam in enumerate(out["cameras"])]
    for where, video, given in tables:
        if not given:
            video["timestamps"] = default_timestamps(video["source"])
        try:
            check_timestamps(video["source"], video["timestamps"])
        except ValueError as exc:
            raise ConfigError(f"{source}: {where}.timestamps: {exc}") from None
    if out.get("cameras"):
        out["video"] = dict(out["cameras"][0]["video"])


def _similar(a: str, b: str) -> bool:
    import difflib

    return difflib.SequenceMatcher(None, a, b).ratio() > 0.75


def load_config(path: str | Path | None = None, overrides: dict | None = None, check_files: bool = True) -> Config:
    """Read and validate a config file (default: configs/default.toml)."""
    p = Path(path) if path else DEFAULT_CONFIG
    try:
        with open(p, "rb") as f:   # bounded: a device or a huge file is refused, not read to its end
            raw = f.read(MAX_CONFIG_BYTES + 1)
        if len(raw) > MAX_CONFIG_BYTES:
            raise ConfigError(f"{p}: more than {MAX_CONFIG_BYTES} bytes; expected a TOML config (a few kB)")
        text = raw.decode("utf-8")
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read the config file ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not a text file (byte {exc.start} is not UTF-8); expected a TOML config") from None
    from estimator.tagmap import nesting_problem, size_problem

    problem = size_problem(text, MAX_CONFIG_BYTES, MAX_CONFIG_ITEMS) or nesting_problem(text)
    if problem:
        raise ConfigError(f"{p}: {problem} in a TOML config")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    except RecursionError:
        raise ConfigError(f"{p}: nested more deeply than the parser can follow; expected a TOML config") from None
    for dotted, value in (overrides or {}).items():
        if dotted == "camera" and isinstance(value, list):   # the whole [[camera]] list
            data["camera"] = value
            continue
        section, key = dotted.split(".", 1)
        if section == "camera" and isinstance(data.get(section), list):
            raise ConfigError(f"{p}: override camera.{key}: the file has [[camera]] entries; override the "
                              "whole list ('camera')")
        data.setdefault(section, {})[key] = value
    values = validate(data, source=str(p), base=p.parent, check_files=check_files)
    return Config(values, p.resolve())


def markdown() -> str:
    """docs/configuration.md, generated from the schema."""
    lines = ["# Configuration", "",
             "The service reads one TOML file (`tagnav run --config FILE`; default `configs/default.toml`).",
             "Every key is optional and has the default shown; an unknown key is an error. Relative paths",
             "resolve against the folder of the config file; a file key left unset is the shipped file",
             "under `configs/` (the Bebop 2 calibration, the lab map), and so is a relative name with no",
             "file of that name beside the config but a shipped one (`cameras/bebop2.yaml`, `maps/lab3.toml`),",
             "so a copy of `configs/default.toml` validates anywhere. The shipped files are installed with",
             "the package (`tagnav_configs`), so this holds for a wheel too. Validate a file without",
             "starting anything:",
             "", "```bash", "tagnav check-config my-site.toml", "```", "",
             "`tagnav init DIR` writes a site folder to start from: `site.toml` (these defaults) naming",
             "`camera.yaml` and `map.toml` beside it (copies of the shipped calibration and map), so the",
             "folder validates where it is and wherever it is copied.", "",
             "This page is generated from the schema in `gcs/config.py` (`python -m gcs.config --markdown`).", ""]
    def table(opts: dict) -> list[str]:
        rows = ["| key | default | meaning |", "|---|---|---|"]
        for k, o in opts.items():
            d = "(unset)" if o.default in (None, "") else repr(o.default).replace("'", '"').replace("True", "true").replace("False", "false")
            rows.append(f"| `{k}` | `{d}` | {o.doc} Expected: {_expected(o)}. |")
        return rows

    for section, opts in SCHEMA.items():
        lines += [f"## [{section}]", ""] + table(opts) + [""]
        if section == "camera":
            lines += _camera_entries_markdown(table)
    lines += ["## Autopilot parameters", "",
              "Every parameter, with why: `docs/setup-ardupilot.md` and `docs/setup-px4.md`. In short,",
              "ArduPilot (EKF3 with external vision): `VISO_TYPE = 1` (MAVLink), `EK3_SRC1_POSXY = 6`,",
              "`EK3_SRC1_POSZ = 6` (or 1 to keep the barometer), `EK3_SRC1_YAW = 6`, `VISO_DELAY_MS` = the",
              "status' `latency_ms_min` plus the link's one-way time (its jitter correction anchors on the",
              "least lag), and an origin (`mavlink.origin_*`). PX4 (EKF2): `EKF2_EV_CTRL = 11` (horizontal",
              "and vertical position, yaw), `EKF2_HGT_REF = 3` (vision), `EKF2_EV_DELAY` = 0 once PX4's",
              "TIMESYNC has converged (round trips under 10 ms), else `latency_ms_p50` plus the one-way time.",
              "Both autopilots drop vision that stops for 300-400 ms: the service sends at every processed",
              "frame and never sends data older than `filter.max_age_ms`.", ""]
    return "\n".join(lines)


def _camera_entries_markdown(table) -> list[str]:
    """The [[camera]] part of docs/configuration.md."""
    return ["## [[camera]]: several cameras", "",
            "A vehicle with more than one camera (a forward camera for wall tags, a downward one for floor",
            "tags, as Clover has) lists them as `[[camera]]` entries instead of the one `[camera]` table.",
            "One filter fuses the tags of all of them (docs/service.md, \"Several cameras\"). Each entry",
            "has the keys below, a `mount` table with the mount keys of [camera] (`position`, `rpy_deg`,",
            "`mount_sigma_m`, `mount_sigma_deg`) and a `video` table with the keys of [video]; a video key",
            "left out takes the [video] table's value, so [video] holds what the cameras share. Each",
            "camera needs a video source of its own. With several cameras `mount_sigma_m` and",
            "`mount_sigma_deg` stay 0 and `service.record` unset (both are for one camera), and the live",
            "tag audit does not run. Errors name the entry: `site.toml: camera[1].mount.rpy_deg: ...`.",
            "", "```toml",
            "[[camera]]",
            "name = \"forward\"",
            "calibration = \"cameras/bebop2.yaml\"",
            "mount = { position = [0.09, 0.0, 0.0], rpy_deg = [0.0, 0.0, 0.0] }",
            "video = { source = \"udp://0.0.0.0:5600\" }",
            "",
            "[[camera]]",
            "name = \"down\"",
            "calibration = \"cameras/bebop2.yaml\"",
            "mount = { position = [0.0, 0.0, 0.05], rpy_deg = [0.0, -90.0, 0.0] }   # looking down",
            "video = { source = \"udp://0.0.0.0:5601\" }",
            "```", ""] + table(CAMERA_ENTRY) + [
            "",
            "Measured on the fake vehicle's two-camera flight (`python tools/bench_cameras.py`: the",
            "`two-cameras` scenario rendered, 20 s, the same detections and twists for each run):",
            "",
            "| cameras | position RMSE | time tracking | time with an estimate |",
            "|---|---|---|---|",
            "| forward + down | 0.50 cm | 100 % | 100 % |",
            "| forward alone | 1.39 cm | 47 % | 57 % |",
            "| down alone | 1.03 cm | 53 % | 63 % |", ""]


if __name__ == "__main__":  # pragma: no cover
    if "--markdown" not in sys.argv:
        sys.exit("usage: python -m gcs.config --markdown   (tagnav check-config validates a config file)")
    print(markdown())

"""The config schema: every key of the service's TOML file with its kind, default, range and
help text (the source of docs/configuration.md), and the helpers every check shares (the error
type, the bounded repr of a bad value, the path resolution against the config's folder)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tagnav_configs import shipped_dir

SHIPPED = shipped_dir()                  # the installed configs/ folder (package tagnav_configs)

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
        "attitude_rate_hz": Opt("float", 50.0, "Rate requested for ATTITUDE (MAV_CMD_SET_MESSAGE_INTERVAL), Hz.", minimum=1.0, maximum=500.0),
        "local_position_rate_hz": Opt("float", 50.0, "Rate requested for LOCAL_POSITION_NED (body velocity input), Hz.", minimum=1.0, maximum=500.0),
        "imu_rate_hz": Opt("float", 0.0, "Rate requested for HIGHRES_IMU, Hz. Only `filter.propagation = \"imu\"` uses it, and then 0 (the default) requests 200 Hz (the propagation needs 100-200 Hz); with another propagation 0 requests nothing. The imu propagation needs a WiFi-class link: HIGHRES_IMU beside ATTITUDE and LOCAL_POSITION_NED does not fit a telemetry radio (\"Telemetry links\" below).", minimum=0.0, maximum=1000.0),
        "vehicle_system_id": Opt("int", 0, "System id of the vehicle; 0 takes the first autopilot heartbeat's, then keeps it (shown in the status under `mavlink.vehicle`). Frames from any other system are counted and ignored.", minimum=0, maximum=255),
        "vehicle_component_id": Opt("int", 0, "Component id of the autopilot; 0 takes that heartbeat's. Frames from other components are counted and ignored.", minimum=0, maximum=255),
        "destinations": Opt("list[str]", [], "Extra UDP destinations (`IPV4:PORT`) that get a copy of everything sent to the vehicle. Nothing else is ever sent to a sender: with `udpin` the service writes only to the address the vehicle's heartbeat came from."),
        "timesync_max_rtt_ms": Opt("float", 1000.0, "Longest TIMESYNC round trip used for the clock offset, ms: above the link's round trip (\"Telemetry links\" below). The offset comes from the lowest-delay samples and its uncertainty (about half the best round trip) is in the status.", minimum=1.0, maximum=10000.0),
        "max_speed_m_s": Opt("float", 50.0, "Telemetry faster than this (|velocity|, m/s) is implausible: not used, counted and logged once.", minimum=0.1, maximum=1000.0),
        "max_rate_deg_s": Opt("float", 2000.0, "Body rates above this (any axis, deg/s) are implausible: not used, counted and logged once.", minimum=1.0, maximum=10000.0),
        "origin_confirm_s": Opt("float", 30.0, "The origin is resent every second until the vehicle reports it back (GPS_GLOBAL_ORIGIN) or for this long (seconds); the status says `confirmed` or `unconfirmed`.", minimum=1.0, maximum=3600.0),
        "link_kbit_s": Opt("float", 0.0, "Capacity of the telemetry link (a SiK radio's air rate, e.g. 57.6 or 64), kbit/s; 0 = not limited. The requested streams are scaled to use at most half of it, the estimates limited to what fits in 60 % (ODOMETRY left out first), so nothing queues in the radio.", minimum=0.0, maximum=100000.0),
        "send_odometry": Opt("bool", False, "Also send ODOMETRY (331) for each estimate, with the same `usec`: ArduPilot's EKF3 and PX4's EKF2 each drop the second copy (docs/setup-ardupilot.md, docs/setup-px4.md), so off sends one message per estimate."),
        "viso_pos_m_nse": Opt("float", 0.1, "ArduPilot's `VISO_POS_M_NSE` as set on the vehicle (m): EKF3 fuses every estimate with at least this. The status `mavlink.noise_advice` says what EKF3 fuses, the value to set, and when this floor hides a degradation (docs/setup-ardupilot.md). ArduPilot documents 0.1-10 m but does not enforce it; EKF3 floors the horizontal noise at 0.01 m.", minimum=0.01, maximum=10.0),
        "viso_yaw_m_nse": Opt("float", 0.05, "ArduPilot's `VISO_YAW_M_NSE` as set on the vehicle (rad), for `mavlink.noise_advice`.", minimum=0.05, maximum=1.0),
        "ardupilot_err_norm": Opt("choice", "cbrt", "How the ArduPilot version turns the covariance diagonal into one error: `cbrt` (cube root of the summed squared variances: 4.5, 4.6) or `sqrt` (square root of their sum: later masters), for `mavlink.noise_advice`.", ("cbrt", "sqrt")),
        "send_delay_ms": Opt("float", 0.0, "Hold every estimate until its capture time + this (ms, vehicle clock) before it is sent, so that it reaches the autopilot a constant time after the capture whatever the pipeline took (slower ones leave at once; status `mavlink.hold`). 0 = send at once. Over WiFi or a radio PX4 stamps estimates on arrival: set it to the pipeline's p95 (status `mavlink.queued_age_ms_p95`) and `EKF2_EV_DELAY` to what `mavlink.time_advice` says; ArduPilot needs less (its p50). Must be below `filter.max_age_ms` (docs/setup-px4.md, docs/setup-ardupilot.md).", minimum=0.0, maximum=1000.0),
        "origin_lat_deg": Opt("float", None, "Origin latitude, degrees. If set (with lon/alt), send SET_GPS_GLOBAL_ORIGIN and SET_HOME_POSITION at start, until the vehicle confirms it (ArduPilot needs an origin without GPS).", optional=True, minimum=-90, maximum=90),
        "origin_lon_deg": Opt("float", None, "Origin longitude, degrees.", optional=True, minimum=-180, maximum=180),
        "origin_alt_m": Opt("float", None, "Origin altitude (AMSL), metres.", optional=True, minimum=-1000, maximum=10000),
    },
    "video": {
        "source": Opt("str", "udp://127.0.0.1:5600", "Video URI: `udp://HOST:PORT` (H.264 in MPEG-TS or RTP, told apart by the first datagrams; `?format=ts` or `?format=rtp` fixes it), `rtp://HOST:PORT` (over RTP, `udp://` or `rtp://`, a lost datagram sends the camera a key-frame request, RTCP PLI, to the RTP's source address; `?rtcp=source+1`, `?rtcp=HOST:PORT` or `?rtcp=off` changes that: docs/video-pipelines.md), `rtsp://[USER:PASS@]HOST[:PORT]/PATH[?transport=udp|tcp]` (an IP camera; TagNav is the RTSP client, UDP by default), `file:PATH`, `v4l2:/dev/video0`, `zenoh:KEY`."),
        "timestamps": Opt("choice", "stream", "Where a frame's capture time comes from. `stream`: the stream's timestamps are the vehicle's clock (the fake vehicle, a companion computer that stamps PTS with the autopilot's time). `mapped`: the stream's timestamps on the camera's own clock, any epoch (GStreamer's 0, an IP camera's), mapped onto the vehicle clock by the lower envelope of arrival - PTS, drift tracked, minus `latency_ms`; the mode for third-party cameras, and the default for an `rtsp://` source, which refuses `stream` (an RTSP session's RTP timestamps start at a random value). `arrival`: arrival time minus `latency_ms` (a stream without timestamps).", ("stream", "mapped", "arrival")),
        "latency_ms": Opt("float", 0.0, "With `timestamps = \"mapped\"` or `\"arrival\"`: the fixed part of the capture-to-arrival latency, ms (exposure, encoding, the link's least delay); `mapped` measures everything above it.", minimum=0.0, maximum=2000.0),
        "max_image_pixels": Opt("int", 16777216, "Largest image, pixels (width x height). `zenoh:` sources: a bus image whose header (or JPEG frame header) says more pixels is refused before decoding and counted (`oversize`). H.264 sources (`udp://`, `rtp://`, `rtsp://`): frames of more pixels are not used, counted (`oversize`) and named in `video_error`.", minimum=1, maximum=268435456),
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
        "direct_tracking": Opt("bool", True, "With `roi_tracking`: refine each tracked tag straight from the corners the filter predicts and check its code there, with no marker search (one in its box only when that fails) (the CPU a frame of both: docs/service.md \"Per frame\")."),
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
        "init_wait_s": Opt("float", 3.0, "After this long (seconds) with fewer tags in view than `init_min_tags`, initialise from what is seen.", minimum=0.0, maximum=600.0),
        "max_age_ms": Opt("float", 150.0, "Never send an estimate older than this after the frame's capture, ms.", minimum=1.0, maximum=1000.0),
        "max_coast_s": Opt("float", 2.0, "Coasting (no tag in view) longer than this (seconds) -> lost: stop sending vision.", minimum=0.0, maximum=60.0),
        "max_position_sigma_m": Opt("float", 0.5, "Position 1-sigma (largest axis, metres) above this -> lost.", minimum=0.001, maximum=100.0),
        "telemetry_timeout_s": Opt("float", 0.5, "Twist inputs older than this (seconds) are not held: the prediction assumes no motion with inflated noise.", minimum=0.01, maximum=10.0),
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
        "rate_hz": Opt("float", 3.0, "Frames a second the live audit takes, Hz. Its run time grows with its window's frames, and consecutive views of a tag add little that the map and the motion do not fix (\"The audit's frame rate\" below). It needs about 5 s of frames before its first run (6 x `rate_hz` frames).", minimum=0.5, maximum=120.0),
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


def expected(opt: Opt) -> str:
    if opt.kind == "choice":
        return "one of " + ", ".join(repr(c) for c in opt.choices)
    rng = ""
    if opt.minimum is not None or opt.maximum is not None:
        rng = f" in [{opt.minimum if opt.minimum is not None else '-inf'}, {opt.maximum if opt.maximum is not None else 'inf'}]"
    return {"str": "a string", "path": "a file path (string)", "int": "an integer", "float": "a number",
            "bool": "true or false", "list[str]": "a list of strings", "vec3": "a list of 3 numbers"}[opt.kind] + rng


def short(value) -> str:
    """``repr`` of a value from a file, bounded in length and depth (an error message must not
    be the file's megabytes, nor recurse through its nesting)."""
    import reprlib

    r = reprlib.Repr()
    r.maxlevel, r.maxlist, r.maxdict, r.maxstring, r.maxother = 3, 8, 8, 80, 80
    return r.repr(value)


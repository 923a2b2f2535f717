"""Service configuration: one TOML file, validated strictly (``tagnav check-config FILE``).

The schema (gcs/config_schema.py) is the single source of truth: defaults, types, and the text
of docs/configuration.md (``python -m gcs.config --markdown`` regenerates it). A key that is not
in the schema is an error (a typo must not be silently ignored); every error names the file,
the dotted key and what was expected. Relative paths resolve against the config file. A
validated config is a :class:`Config` of typed sections (``cfg.filter.max_age_ms: float``).
"""
from __future__ import annotations

import copy
import difflib
import math
import os
import sys
import tomllib
from pathlib import Path
from typing import Any

from gcs.config_bus import BUS_FILE_KEYS, bus_config, check_bus, extra_file_keys
from gcs.config_docs import markdown
from gcs.config_schema import (CAMERA_ENTRY, CAMERA_MOUNT_KEYS, SCHEMA, SHIPPED, ConfigError, Opt, expected,
                               resolve_path, short)
from tagnav_configs import shipped

__all__ = ["CAMERA_ENTRY", "CAMERA_MOUNT_KEYS", "DEFAULT_CONFIG", "RECORD_FORMATS", "SCHEMA", "SHIPPED", "BUS_FILE_KEYS",
           "Config", "ConfigError", "Opt", "bus_config", "load_config", "markdown", "parse_video_uri", "resolve_path",
           "validate"]

DEFAULT_CONFIG = shipped("default.toml")
MAX_CONFIG_BYTES = 256 << 10   # a config is a few kB
MAX_CONFIG_ITEMS = 10_000      # values and lines (estimator.tagmap.size_problem)


def _coerce(value, opt: Opt, where: str):
    def fail(msg: str = ""):
        raise ConfigError(f"{where}: {msg or f'got {short(value)}'}; expected {expected(opt)}")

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


class _Section:
    """A table of the config: its keys as attributes (typed in the subclasses below)."""

    def __init__(self, entries: dict[str, Any]):
        self.__dict__.update(entries)

    def __repr__(self):  # pragma: no cover
        return f"{type(self).__name__}({self.__dict__})"


class ServiceSection(_Section):
    """[service]."""

    vehicle_id: str
    log_format: str
    log_level: str
    record: str | None


class MavlinkSection(_Section):
    """[mavlink]."""

    url: str
    system_id: int
    component_id: int
    signing_key_file: str | None
    attitude_rate_hz: float
    local_position_rate_hz: float
    imu_rate_hz: float
    vehicle_system_id: int
    vehicle_component_id: int
    destinations: list[str]
    timesync_max_rtt_ms: float
    max_speed_m_s: float
    max_rate_deg_s: float
    origin_confirm_s: float
    link_kbit_s: float
    send_odometry: bool
    viso_pos_m_nse: float
    viso_yaw_m_nse: float
    ardupilot_err_norm: str
    send_delay_ms: float
    origin_lat_deg: float | None
    origin_lon_deg: float | None
    origin_alt_m: float | None


class VideoSection(_Section):
    """[video]."""

    source: str
    timestamps: str
    latency_ms: float
    max_image_pixels: int


class CameraSection(_Section):
    """[camera]."""

    calibration: str
    name: str | None
    position: list[float]
    rpy_deg: list[float]
    mount_sigma_m: float
    mount_sigma_deg: float


class MapSection(_Section):
    """[map]."""

    file: str
    family: str | None
    bundle: str | None
    ned_rotation: str
    ned_offset: list[float]
    yaw_deg: float


class DetectorSection(_Section):
    """[detector]."""

    backend: str
    refine: bool
    roi_tracking: bool
    direct_tracking: bool
    full_frame_every: int


class FilterSection(_Section):
    """[filter]."""

    mode: str
    sigma_px: float
    sigma_v: float
    sigma_w_deg: float
    rates_delay_ms: float
    gating: bool
    gate_prob: float
    init_min_tags: int
    init_wait_s: float
    max_age_ms: float
    max_coast_s: float
    max_position_sigma_m: float
    telemetry_timeout_s: float
    stale_sigma_v: float
    propagation: str
    velocity_bias_tau_s: float
    velocity_bias_sigma: float


class AuditSection(_Section):
    """[audit]."""

    enabled: bool
    level: float
    window_s: float
    every_s: float
    rate_hz: float
    tolerance_m: float
    tolerance_deg: float


class BusSection(_Section):
    """[bus]."""

    enabled: bool
    mode: str
    listen: list[str]
    connect: list[str]
    multicast_scouting: bool
    tls_root_ca: str | None
    tls_certificate: str | None
    tls_private_key: str | None
    tls_mutual: bool
    user: str | None
    password: str | None
    users_file: str | None
    session_id: str | None
    config_file: str | None
    publish_detections: bool
    publish_telemetry: bool
    ros2: list[str]
    ros2_keys: list[str]
    ros2_namespace: str | None
    ros2_domain_id: int
    ros2_stamp: str
    ros2_frame_id: str
    ros2_child_frame_id: str


class CameraEntry(_Section):
    """One of the vehicle's cameras: a ``[[camera]]`` entry, or [camera] + [video] in the
    one-camera form."""

    name: str
    calibration: str
    calibration_name: str | None
    position: list[float]
    rpy_deg: list[float]
    mount_sigma_m: float
    mount_sigma_deg: float
    video: VideoSection


#: The class of each section of :data:`SCHEMA` (tests/test_config.py checks they name the same keys).
SECTIONS: dict[str, type[_Section]] = {
    "service": ServiceSection, "mavlink": MavlinkSection, "video": VideoSection, "camera": CameraSection,
    "map": MapSection, "detector": DetectorSection, "filter": FilterSection, "audit": AuditSection,
    "bus": BusSection,
}


class Config:
    """A validated config: ``cfg.section.key`` (typed attributes) plus ``cfg.path``."""

    service: ServiceSection
    mavlink: MavlinkSection
    video: VideoSection
    camera: CameraSection
    map: MapSection
    detector: DetectorSection
    filter: FilterSection
    audit: AuditSection
    bus: BusSection

    def __init__(self, values: dict, path: Path | None):
        self._values = values
        self.path = path
        for section, cls in SECTIONS.items():
            setattr(self, section, cls(values[section]))
        entries = values.get("cameras") or [dict(
            name=values["camera"]["name"] or "camera", calibration=values["camera"]["calibration"],
            calibration_name=values["camera"]["name"], mount={k: values["camera"][k] for k in CAMERA_MOUNT_KEYS},
            video=dict(values["video"]))]
        #: The vehicle's cameras: ``name``, ``calibration``, ``calibration_name``, the mount keys
        #: (``position``, ``rpy_deg``, ``mount_sigma_m``, ``mount_sigma_deg``) and ``video`` (the
        #: [video] keys); one entry for the one-camera form ([camera] + [video]).
        self.cameras = [CameraEntry(dict({k: v for k, v in e.items() if k not in ("mount", "video")}, **e["mount"],
                                         video=VideoSection(dict(e["video"])))) for e in entries]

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


def validate(data: dict, source: str = "<config>", base: Path | None = None, check_files: bool = True) -> dict:
    """Merge ``data`` over the defaults, checking every key; returns the plain nested dict."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: the top level must be a table")
    data = dict(data)
    entries = data.pop("camera") if isinstance(data.get("camera"), list) else None
    out: dict[str, Any] = {}   # section -> values; "cameras" -> the [[camera]] entries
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
            ("camera", "calibration"), ("map", "file"), ("mavlink", "signing_key_file"), *extra_file_keys(out))]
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
        check_bus(out["bus"], source, base or SHIPPED, check_files)
    return out


def _check_vehicle_id(vid: str, source: str) -> None:
    """One Zenoh key chunk (``tagnav/v1/<vehicle_id>/...``): the bus refuses anything else."""
    bad = [c for c in vid if c in "/*$?#@" or not c.isprintable() or c.isspace()]
    if not vid or bad or len(vid) > 64:
        got = f"{short(vid)} holds {bad[0]!r}" if bad else f"{short(vid)} ({len(vid)} characters)"
        raise ConfigError(f"{source}: service.vehicle_id: {got}; expected 1-64 printable characters without "
                          "spaces or / * $ ? # @ (one key chunk of tagnav/v1/<vehicle_id>/...)")


#: The recording formats ``service.record`` takes, by file extension (gcs/record.py, gcs/mcap_record.py).
RECORD_FORMATS = (".tnrec", ".mcap")


def _check_record_path(p: Path, source: str) -> None:
    """``service.record``: a recording file that ``run`` can create, checked before it starts."""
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



if __name__ == "__main__":  # pragma: no cover
    if "--markdown" not in sys.argv:
        sys.exit("usage: python -m gcs.config --markdown   (tagnav check-config validates a config file)")
    print(markdown())

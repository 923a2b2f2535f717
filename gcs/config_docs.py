"""docs/configuration.md, generated from the schema (``python -m gcs.config --markdown``)."""
from __future__ import annotations

from gcs.config_schema import CAMERA_ENTRY, SCHEMA, expected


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
            rows.append(f"| `{k}` | `{d}` | {o.doc} Expected: {expected(o)}. |")
        return rows

    for section, opts in SCHEMA.items():
        lines += [f"## [{section}]", ""] + table(opts) + [""]
        if section == "camera":
            lines += _camera_entries_markdown(table)
        if section == "mavlink":
            lines += _telemetry_links_markdown()
        if section == "audit":
            lines += _audit_rate_markdown()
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


def _telemetry_links_markdown() -> list[str]:
    """What the [mavlink] rates and round trips come to on a link (the numbers of their help)."""
    return ["### Telemetry links", "",
            "Bandwidth of the streams, MAVLink 2 unsigned (`python -m gcs.link_budget`, from pymavlink's",
            "message sizes):", "",
            "| message | frame bytes | kbit/s at 50 Hz |", "|---|---|---|",
            "| ATTITUDE | 40 | 16.0 |", "| LOCAL_POSITION_NED | 40 | 16.0 |", "| HIGHRES_IMU | 75 | 30.0 |",
            "| VISION_POSITION_ESTIMATE | 129 | 51.6 |", "| ODOMETRY | 245 | 98.0 |", "",
            "ATTITUDE and LOCAL_POSITION_NED at 50 Hz are 32 kbit/s; HIGHRES_IMU at 50 Hz adds 30 kbit/s,",
            "more than a 57.6 kbit/s telemetry radio carries beside them, so `filter.propagation = \"imu\"`",
            "needs a WiFi-class link. With `mavlink.link_kbit_s` set, the service scales the streams down to",
            "fit (docs/service.md).", "",
            "TIMESYNC round trips of the emulated links (`tagnav demo --link`, `link/fakevehicle/netem.py`,",
            "`python tools/bench_link.py`): WiFi 30 ms each way (a 60 ms round trip), the telemetry radio",
            "150 ms each way (300 ms, more while its queue fills). `mavlink.timesync_max_rtt_ms` must be",
            "above the link's round trip.", ""]


def _audit_rate_markdown() -> list[str]:
    """Why `audit.rate_hz` is 3 (the numbers of its help)."""
    return ["### The audit's frame rate", "",
            "A run's time grows with the frames in its window: `python tools/bench_audit.py --rates 5,3,2",
            "--seeds 3` gave 0.13-0.14 s a run at 3 frames a second against 0.27-0.36 s at 5 (and",
            "0.6-1.06 s at 15), for a 30 s window, with the same flags and displacements.", ""]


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


"""``tagnav sitl``: rehearse a site against a real ArduCopter SITL (its own EKF3).

Given an ``arducopter`` SITL binary (``--arducopter`` or ``TAGNAV_ARDUCOPTER``) and a site
config (a service config: camera, mount, map, origin), this command

1. starts the SITL directly with the GPS-denied external-vision parameters of
   docs/setup-ardupilot.md (link/sitl.py ``gps_denied_parameters``), its home at the site's
   origin, SERIAL0 to this harness and SERIAL1 to TagNav, everything on 127.0.0.1;
2. renders the site's camera from the SITL's truth (SIM_STATE) with the fake vehicle's
   renderer and streams it on a camera clock of its own (``video.timestamps = "mapped"``);
3. runs ``tagnav run`` against it (a subprocess, the site config with the ports, the origin
   and the camera timing filled in);
4. flies a mission in GUIDED: arm, take off, a pattern in view of the tags (position targets
   with velocity feed-forward), a hold, land;
5. prints EKF3's position (LOCAL_POSITION_NED) against the truth, the flown path against the
   commanded one, TagNav's own error (its VISION_POSITION_ESTIMATEs, which the autopilot
   routes to the harness' channel), EKF_STATUS_REPORT's test ratios and the STATUSTEXTs, and
   draws a PNG.

Everything is compared on the SITL's boot clock: the harness maps it onto this host's by the
least arrival - ``time_boot_ms`` of ATTITUDE (link/sitl.py ``BootClock``).
"""
from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import IO, Any

import numpy as np

from gcs.sitl_config import _parse_value, dump_toml, free_port, service_config
from gcs.sitl_mission import Pattern, horizontal_limits, pattern_centre
from gcs.sitl_report import analyse, plot, restart_table, restart_timeline, summary_table

REPO = Path(__file__).resolve().parent.parent
DEFAULT_SITE = REPO / "configs" / "sites" / "sitl-wall.toml"


def configure(parser) -> None:
    from gcs.cli import positive_float

    parser.add_argument("--arducopter", default=os.environ.get("TAGNAV_ARDUCOPTER"),
                        help="the ArduCopter SITL binary (build/sitl/bin/arducopter; default: $TAGNAV_ARDUCOPTER)")
    parser.add_argument("--site", default=str(DEFAULT_SITE), help="site config (a service config: camera, mount, "
                        "map, origin; default configs/sites/sitl-wall.toml)")
    parser.add_argument("--defaults", default=None,
                        help="the SITL's copter defaults (default: Tools/autotest/default_params/copter.parm of the "
                             "binary's source tree)")
    parser.add_argument("--pattern-s", type=positive_float, default=60.0, help="length of the pattern (s, default 60)")
    parser.add_argument("--speed", type=positive_float, default=None,
                        help="fly the pattern as a pass along the wall at this speed (m/s) instead of the default "
                             "figure (0.2-0.4 m/s)")
    parser.add_argument("--height-source", choices=["vision", "baro"], default="vision",
                        help="EK3_SRC1_POSZ: 6 ExternalNav (vision) or 1 Baro")
    parser.add_argument("--viso-delay-ms", default="auto",
                        help="VISO_DELAY_MS: a number, or 'auto' (boot with 250 ms so that EKF3 sizes its buffer for "
                             "it, then set TagNav's mavlink.time_advice before arming)")
    parser.add_argument("--order", choices=["tagnav-first", "sitl-first"], default="tagnav-first",
                        help="start TagNav before the SITL boots, as in the field (default: EKF3's start discards an "
                             "origin sent before it, and TagNav sends it again), or after EKF3 has started")
    parser.add_argument("--field-elevation", action="store_true",
                        help="set BARO_FIELD_ELV to the origin altitude before TagNav sends the origin")
    parser.add_argument("--video-gap", type=float, nargs=2, metavar=("AT_S", "LENGTH_S"), default=None,
                        help="no camera frames for LENGTH_S seconds from AT_S into the pattern")
    parser.add_argument("--link", dest="link_profile", default="none",
                        choices=["none", *sorted(_link_profiles())],
                        help="a link profile of link/fakevehicle/netem.py between TagNav and the SITL (its MAVLink both "
                             "ways and the camera's video), e.g. wifi (default none: loopback)")
    parser.add_argument("--restart-tagnav-at", type=float, default=None, metavar="S",
                        help="restart tagnav run this many seconds into the pattern")
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="an extra SITL parameter (repeatable), e.g. EK3_OGN_HGT_MASK=4")
    parser.add_argument("--set", dest="service_set", action="append", default=[], metavar="KEY=VALUE",
                        help="a service config override (repeatable), e.g. filter.propagation=twist-bias")
    parser.add_argument("--camera-hz", type=positive_float, default=15.0,
                        help="camera frame rate (default 15: the renderer, the encoder and TagNav share this machine "
                             "with the SITL)")
    parser.add_argument("--keyframe-s", type=positive_float, default=None,
                        help="the camera's key-frame interval (s; default: the link profile's, else one a second): "
                             "a (re)started TagNav decodes from the next key frame")
    parser.add_argument("--instance", type=int, default=0, help="SITL instance (-I, moves its ports; default 0)")
    parser.add_argument("--plot", default="tagnav-sitl.png", help="PNG of the flight (empty: none)")
    parser.add_argument("--json", dest="json_out", default=None, help="write the summary as JSON here")
    parser.add_argument("--workdir", default=None, help="keep the SITL's and TagNav's files here (default: a temp dir)")


#: SERIALn_BAUD of a port whose bytes come over UDP at once (2 Mbaud: 5 us a byte)
UDP_BAUD = 2000


def serial_bauds(link_profile: str = "none") -> dict:
    """SERIAL0_BAUD (this harness) and SERIAL1_BAUD (TagNav) for the SITL.

    ArduPilot dates what arrives on a serial port by the time its bytes would take at the
    port's baud rate: ``UARTDriver::receive_time_constraint_us`` (AP_HAL_SITL/UARTDriver.cpp)
    is the read time less 10 bits a byte at ``SERIALn_BAUD`` over the message and all still
    buffered behind it. That dates TIMESYNC's answer (``GCS_MAVLINK::timesync_receive_timestamp_ns``,
    GCS_Common.cpp) and every estimate's arrival for the least-lag mapping
    (``correct_offboard_timestamp_usec_to_ms``). Right on a real UART; over the SITL's UDP
    socket, where a datagram arrives whole, Copter's default ``SERIAL1_BAUD`` 57 (57600) moves
    TIMESYNC's answer 5 ms (its own 28 bytes) to 27 ms (a VISION_POSITION_ESTIMATE buffered
    behind it) early: TagNav's clock then runs behind the vehicle's and its estimates are
    stamped that much before their capture. The ports are set to what the link carries: a link
    profile's byte rate where it has one (a radio's UART), 2 Mbaud where the bytes come at once.
    """
    mav_rate = 0.0
    if link_profile and link_profile != "none":
        prof = _link_profiles()[link_profile]
        mav_rate = max(prof.mavlink_up.rate_bps, prof.mavlink_down.rate_bps)
    # values above 2000 are taken as bits/s (AP_SerialManager::map_baudrate)
    return {"SERIAL0_BAUD": UDP_BAUD, "SERIAL1_BAUD": int(mav_rate) if mav_rate > UDP_BAUD else UDP_BAUD}


def _link_profiles() -> dict:
    from link.fakevehicle.netem import PROFILES

    return PROFILES


def fly(binary: str, site: str = str(DEFAULT_SITE), defaults: str | None = None, pattern_s: float = 60.0,
        speed: float | None = None, height_source: str = "vision", viso_delay_ms="auto", order: str = "tagnav-first",
        field_elevation: bool = False, video_gap=None, restart_tagnav_at: float | None = None,
        params: dict | None = None, service_overrides: dict | None = None, instance: int = 0,
        workdir: str | None = None, log=print, camera_hz: float = 15.0, link_profile: str = "none",
        keyframe_s: float | None = None) -> dict:
    """Fly the mission once; returns the result (``summary``, the series behind it, ``texts``)."""
    from estimator.frames import ned_from_config
    from gcs.assembly import load_cameras, load_map
    from gcs.config import load_config
    from link.sitl import Home, SitlLink, SitlProcess, default_parm_for, gps_denied_parameters, write_parm
    from link.sitl_camera import SitlCamera
    from link.sitl_log import SimLogFollower

    site_path = Path(site).resolve()
    cfg: Any = load_config(site_path)   # its sections are attributes made at load time
    m = cfg.mavlink
    if m.origin_lat_deg is None:
        raise ValueError(f"{site_path}: mavlink.origin_lat_deg/origin_lon_deg/origin_alt_m: the SITL's home; set them")
    home = Home(m.origin_lat_deg, m.origin_lon_deg, m.origin_alt_m, 0.0)
    binary_path = Path(binary)
    copter_parm = Path(defaults) if defaults else default_parm_for(binary_path)
    if copter_parm is None or not copter_parm.is_file():
        raise FileNotFoundError(f"copter defaults {copter_parm or '(none found beside the binary)'}: give --defaults "
                                "Tools/autotest/default_params/copter.parm")
    work = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="tagnav-sitl-"))
    work.mkdir(parents=True, exist_ok=True)
    auto_delay = str(viso_delay_ms) == "auto"
    # EKF3 sizes its buffers at start for the longest sensor delay (VISO capped at 250 ms,
    # NavEKF3_core::setup_core): booted with 250 it fuses every estimate up to 250 ms old at its
    # capture time, whatever VISO_DELAY_MS is set to before arming
    boot_delay = 250.0 if auto_delay else float(viso_delay_ms)
    # LOG_DISARMED: the SITL's log, and the exact truth in it (link/sitl_log.py), from its boot
    sitl_params = gps_denied_parameters(boot_delay, 6 if height_source == "vision" else 1,
                                        {**serial_bauds(link_profile), "LOG_DISARMED": 1, **(params or {})})
    extra = write_parm(work / "tagnav-extnav.parm", sitl_params)
    ports = dict(harness=free_port(), tagnav=free_port(), video=free_port(), bus=free_port(socket.SOCK_STREAM))
    _, camera, T_cv = load_cameras(cfg)[0]
    tagmap = load_map(cfg)
    T_ned_map = ned_from_config(vars(cfg.map))
    hold_ms = 100.0
    svc_data = service_config(site_path, ports, (home.lat_deg, home.lon_deg, home.alt_m), hold_ms, service_overrides or {})
    svc_toml = work / "tagnav.toml"
    svc_toml.write_text(dump_toml(svc_data))
    load_config(svc_toml)   # fail here, not in the subprocess
    result: dict = dict(site=str(site_path), work=str(work), binary=str(binary_path), height_source=height_source,
                        order=order, params={k: v for k, v in (params or {}).items()},
                        service_overrides=service_overrides or {}, pattern_s=pattern_s, speed=speed,
                        link_profile=link_profile, keyframe_s=keyframe_s)

    relays = _Relays(link_profile, ports)
    link = SitlLink(home, ports["harness"]).start()
    sitl = SitlProcess(binary_path, home, [copter_parm, extra], ports["harness"], relays.mavlink_port, work, instance)
    tagnav = _Tagnav(svc_toml, work)
    exact = SimLogFollower(work / "logs", link.truth.add_exact)
    status: list[dict] = []
    poses: list[tuple] = []
    bus = None
    camera_sim = None
    stop_hb = threading.Event()
    marks: dict = {}
    commanded: list = []   # (boot s, n, e, d)

    def heartbeats():
        while not stop_hb.wait(1.0):
            link.heartbeat()

    try:
        if order == "tagnav-first":
            tagnav.start()
            log(f"tagnav run started (log {tagnav.log_path})")
            time.sleep(2.0)
        sitl.start()
        exact.start()
        log(f"SITL started: {' '.join(sitl.command())}")
        _wait(lambda: link.rec.heartbeat, 60, "no HEARTBEAT from the SITL (its log: %s)" % sitl.log_path, sitl)
        threading.Thread(target=heartbeats, daemon=True).start()
        from link.sitl import apm

        for msg_id, hz in ((apm.MAVLINK_MSG_ID_ATTITUDE, 50), (apm.MAVLINK_MSG_ID_SIM_STATE, 50),
                           (apm.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50), (apm.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 5)):
            link.set_message_interval(msg_id, hz)
        if field_elevation:
            link.param_set("BARO_FIELD_ELV", home.alt_m)
        _wait(lambda: link.truth.latest_t() is not None, 30, "no SIM_STATE from the SITL", sitl)
        camera_sim = SitlCamera(link, camera, [(t.id, t.size, t.T_it) for t in tagmap.tags.values()], tagmap.family,
                                T_cv, T_ned_map, f"udp://127.0.0.1:{relays.video_port}", rate_hz=camera_hz,
                                hold_s=hold_ms / 1e3, keyframe_s=keyframe_s or relays.keyframe_s,
                                bitrate_kbit_s=relays.bitrate_kbit_s)
        camera_sim.start()
        if order == "sitl-first":
            _wait(lambda: any("EKF3 IMU0 initialised" in t for t in link.texts()), 60, "EKF3 did not start", sitl)
            tagnav.start()
            log(f"tagnav run started after EKF3 (log {tagnav.log_path})")
        from link.bus import Bus, BusConfig

        t_bus = time.monotonic() + 30
        while bus is None:   # the service's listener comes up a few seconds after its start
            try:
                bus = Bus(BusConfig(mode="client", connect=[f"tcp/127.0.0.1:{ports['bus']}"]), cfg.service.vehicle_id)
            except Exception:
                if time.monotonic() > t_bus or not tagnav.alive():
                    raise
                time.sleep(1.0)
        bus.subscribe("status", lambda key, payload: status.append(payload) if isinstance(payload, dict) else None)

        def on_pose(key, payload):   # TagNav's estimates as it published them (if the autopilot routes none)
            if isinstance(payload, dict) and payload.get("sent"):
                c = np.asarray(payload["covariance_ned"], dtype=float)
                sig = np.sqrt(np.clip(np.diag(c)[:3], 0, None)) if c.shape == (6, 6) else [math.nan] * 3
                poses.append((payload["time_us"] * 1e-6, link.boot_now(), *payload["position_ned"],
                              *payload["rpy_ned"], *sig, payload["reset_counter"]))

        bus.subscribe("pose", on_pose)
        _wait(lambda: any("is using external nav data" in t for t in link.texts()), 90,
              "EKF3 never said it uses external nav data", sitl, tagnav)
        marks["extnav"] = link.boot_now()
        log("EKF3 uses external nav data")
        time.sleep(5.0)
        if auto_delay:
            adv = _latest(status, "mavlink", "time_advice", "viso_delay_ms")
            if adv is not None:
                # to the millisecond the advice's note gives: at 2 m/s EKF3's along-track error moves
                # by 2 mm a millisecond of its fusion time
                value = int(round(adv))
                link.param_set("VISO_DELAY_MS", value)
                result["viso_delay_ms"] = value
                log(f"VISO_DELAY_MS = {value} (TagNav's advice {adv:.1f} ms)")
        else:
            result["viso_delay_ms"] = boot_delay
        if height_source == "baro":
            result["baro_alt_offset_m"] = _baro_alt_offset(link, log)
        # arm in GUIDED (the IMU consistency checks hold the first arm ~20 s after boot)
        t_end = time.monotonic() + 90
        while not link.armed() and time.monotonic() < t_end:
            link.set_mode("GUIDED")
            time.sleep(0.5)
            link.arm()
            time.sleep(2.0)
            if tagnav.proc is not None and tagnav.proc.poll() is not None:
                raise RuntimeError(f"tagnav run exited ({tagnav.proc.returncode}); its log: {tagnav.log_path}")
        if not link.armed():
            raise RuntimeError("the vehicle did not arm in 90 s: " + "; ".join(link.texts()[-8:]))
        marks["armed"] = link.boot_now()
        log("armed in GUIDED")
        # the pattern's centre: 1.5 m from the wall's middle tag, at its height
        centre_map, yaw_map = pattern_centre(tagmap)
        centre_ned = (T_ned_map @ np.append(centre_map, 1.0))[:3]
        R_nm = T_ned_map[:3, :3]
        f_ned = R_nm @ np.array([math.cos(yaw_map), math.sin(yaw_map), 0.0])
        yaw_ned = math.atan2(f_ned[1], f_ned[0])
        link.takeoff(-centre_ned[2])
        _wait(lambda: _ekf_z(link) is not None and _ekf_z(link) < centre_ned[2] + 0.15, 30, "take-off did not climb",
              sitl)
        time.sleep(2.0)
        # to the pattern's start, then the pattern with velocity feed-forward at 10 Hz
        pat = Pattern(centre_ned, pattern_s, yaw_ned, speed=speed, limits=horizontal_limits(sitl_params))
        p0, _ = pat.at(0.0)
        for _ in range(60):
            link.goto_ned(p0, yaw_rad=yaw_ned)
            time.sleep(0.1)
        marks["pattern"] = link.boot_now()
        log(f"pattern {pattern_s:.0f} s from {np.round(p0, 2).tolist()} (NED)")
        h0 = time.monotonic()
        gap = None
        if video_gap is not None:
            b0 = marks["pattern"] + video_gap[0]
            gap = (b0, b0 + video_gap[1])
            camera_sim.paused.append(gap)
        restarter: threading.Thread | None = None

        def restart() -> None:
            wall_to_boot = (link.boot_now() or math.nan) - time.time()
            walls = tagnav.restart()
            marks["restart"] = link.boot_now()
            result["restart"] = dict(wall_to_boot_s=wall_to_boot, **{k: v + wall_to_boot for k, v in walls.items()})
            log("tagnav run restarted")

        while (t := time.monotonic() - h0) <= pattern_s:
            p, v, acc = pat.state(t)
            # the pass: its whole kinematic target (GUIDED advances it between messages), at 20 Hz
            link.goto_ned(p, v, yaw_ned, acc if speed else None)
            commanded.append((link.boot_now(), *p))
            if restart_tagnav_at is not None and restarter is None and t >= restart_tagnav_at:
                # beside the targets: they go on at their rate while the old run stops
                restarter = threading.Thread(target=restart, name="tagnav-restart", daemon=True)
                restarter.start()
            time.sleep(0.05 if speed else 0.1)
        if restarter is not None:
            restarter.join(30)
        marks["hold"] = link.boot_now()
        p_end, _ = pat.at(pattern_s)
        for _ in range(50):
            link.goto_ned(p_end, yaw_rad=yaw_ned)
            commanded.append((link.boot_now(), *p_end))
            time.sleep(0.1)
        link.request_message(apm.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
        link.request_message(apm.MAVLINK_MSG_ID_HOME_POSITION)
        marks["land"] = link.boot_now()
        log("landing")
        link.set_mode("LAND")
        t_end = time.monotonic() + 40
        while link.armed() and time.monotonic() < t_end:
            time.sleep(0.5)
        result["landed"] = not link.armed()
        marks["end"] = link.boot_now()
        if gap is not None:
            marks["gap"] = gap
    finally:
        stop_hb.set()
        if camera_sim is not None:
            camera_sim.stop()
        final = tagnav.stop()
        if bus is not None:
            bus.close()
        # the log's last SIM2 reaches the file within 2 s (AP_Logger_File::io_timer)
        t_log = time.monotonic() + 3.0
        while ("end" in marks and sitl.alive() and time.monotonic() < t_log
               and (exact.last_t is None or exact.last_t < marks["end"])):
            time.sleep(0.1)
        sitl.stop()
        exact.stop()
        link.close()
        result["link_stats"] = relays.stop()
    link.truth.finalise()
    result["truth"] = dict(log=None if exact.path is None else str(exact.path), sim2_samples=exact.samples,
                           exact_from=link.truth.xt[0] if link.truth.xt else None,
                           exact_until=link.truth.exact_until(), error=exact.error,
                           rebuilt_error=link.truth.rebuilt_error)
    result["marks"] = marks
    result["sitl_clock_rate"] = link.clock.rate()
    result["tagnav_final_status"] = final
    result["status_last"] = status[-1] if status else None
    if not link.rec.vision and poses:
        link.rec.vision.extend(poses)
        result["tagnav_estimates_from"] = "bus pose (the autopilot routed no VISION_POSITION_ESTIMATE)"
    else:
        result["tagnav_estimates_from"] = "VISION_POSITION_ESTIMATE routed by the autopilot"
    result.update(analyse(link, camera_sim, np.array(commanded, dtype=float).reshape(-1, 4), marks))
    if "restart" in result:
        result["restart"]["timeline"] = restart_timeline(tagnav.log_path.read_text(errors="replace").splitlines(),
                                                         result["restart"], link.rec.vision)
    if result.get("series"):
        (work / "series.json").write_text(json.dumps(result["series"]))
    return result


class _Relays:
    """The link profile's relays between TagNav and the SITL (none: the SITL and the camera
    send to TagNav's ports directly)."""

    def __init__(self, name: str, ports: dict):
        self.keyframe_s = self.bitrate_kbit_s = None
        self.link = None
        self.mavlink_port, self.video_port = ports["tagnav"], ports["video"]
        if name and name != "none":
            from link.fakevehicle.netem import EmulatedLink

            prof = _link_profiles()[name]
            self.link = EmulatedLink(prof, ("127.0.0.1", ports["tagnav"]), ("127.0.0.1", ports["video"])).start()
            self.mavlink_port, self.video_port = self.link.mavlink_address[1], self.link.video_address[1]
            self.keyframe_s, self.bitrate_kbit_s = prof.camera_keyframe_s, prof.camera_bitrate_kbit_s

    def stop(self) -> dict | None:
        if self.link is None:
            return None
        stats = self.link.stats()
        self.link.stop()
        return stats


def _baro_alt_offset(link, log, settle_s: float = 30.0) -> float | None:
    """With the barometer as EKF3's height source its zero is where the body origin stood at
    the barometer's last calibration (the datum reset of the automatic field elevation,
    AP_Baro::update_field_elevation -> NavEKF3_core::resetHeightDatum), not the map's origin.
    ``BARO_ALT_OFFSET`` (added to every baro altitude, AP_Baro::update; zeroed at each boot
    calibration) moves it there: set to the height TagNav reads for the vehicle standing on
    the ground, after the datum reset and before arming. Returns the offset set (m)."""
    t_end = time.monotonic() + 15
    while not any("Field Elevation Set" in x for x in link.texts()) and time.monotonic() < t_end:
        time.sleep(0.2)
    time.sleep(2.0)
    now = link.boot_now() or 0.0
    z = [r[4] for r in link.rec.vision if r[0] is not None and r[0] > now - 2.0]
    if len(z) < 5:
        log("BARO_ALT_OFFSET not set: too few estimates from TagNav on the ground")
        return None
    h = -float(np.median(z))
    link.param_set("BARO_ALT_OFFSET", round(h, 3))
    log(f"BARO_ALT_OFFSET = {h:.3f} m (TagNav's height of the vehicle on the ground)")
    t_end = time.monotonic() + settle_s   # AP_Baro slews to it at 2 % a 10 Hz update, then steps
    while time.monotonic() < t_end:
        ez = _ekf_z(link)
        if ez is not None and abs(ez + h) < 0.005:
            break
        time.sleep(0.5)
    else:
        log(f"BARO_ALT_OFFSET: EKF3's height not within 5 mm of {h:.3f} m after {settle_s:.0f} s")
    return h


def _ekf_z(link):
    return link.rec.ekf_pos[-1][3] if link.rec.ekf_pos else None


def _latest(status: list, *keys):
    for s in reversed(status):
        v = s
        for k in keys:
            v = v.get(k) if isinstance(v, dict) else None
        if v is not None:
            return v
    return None


def _wait(pred, timeout: float, what: str, *procs) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        for p in procs:
            if not p.alive():
                raise RuntimeError(f"{what}: {type(p).__name__} exited")
        time.sleep(0.2)
    raise RuntimeError(what)


class _Tagnav:
    """``tagnav run`` as a subprocess (its own process: the renderer here does not share its GIL)."""

    def __init__(self, config: Path, work: Path):
        self.config = config
        self.log_path = work / "tagnav.log"
        self.state_path = work / "tagnav-state.json"   # reset_counter across a restart
        self.proc: subprocess.Popen | None = None
        self._log: IO[str] | None = None

    def start(self) -> None:
        self._log = open(self.log_path, "a")
        self.proc = subprocess.Popen([sys.executable, "-m", "gcs.cli", "run", "--config", str(self.config),
                                      "--state", str(self.state_path)],
                                     stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True)

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self) -> dict | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if self._log is not None:
            self._log.close()
        for line in reversed(self.log_path.read_text(errors="replace").splitlines()):
            if "final status: " in line:
                try:
                    return json.loads(line.split("final status: ", 1)[1])
                except ValueError:
                    return None
        return None

    def restart(self) -> dict:
        """Stop it as systemd's restart does (SIGINT, wait for the exit), start it again; the
        wall-clock times (s) of the signal, the exit and the new process's start."""
        t_signal = time.time()
        self.stop()
        t_exited = time.time()
        self.start()
        return dict(signal=t_signal, exited=t_exited, spawned=time.time())


def _pairs(items: list, what: str) -> dict:
    out = {}
    for it in items:
        if "=" not in it:
            raise ValueError(f"{what} {it!r}: expected NAME=VALUE")
        k, v = it.split("=", 1)
        out[k.strip()] = _parse_value(v.strip())
    return out


def run(args) -> int:
    import logging

    from gcs.cli import EXIT_FAILURE, EXIT_START, EXIT_USAGE, error

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if threading.current_thread() is threading.main_thread():
        # Ctrl-C (SIGINT) ends the flight, the SITL and the service however the harness was
        # started: a background job of a script inherits SIGINT ignored, and Python then never
        # raises KeyboardInterrupt (the harness waited out its 60 s for a heartbeat instead)
        signal.signal(signal.SIGINT, signal.default_int_handler)
    if not args.arducopter:
        return error("sitl: no ArduCopter SITL binary: give --arducopter or set TAGNAV_ARDUCOPTER", EXIT_USAGE)
    try:
        params = _pairs(args.param, "--param")
        overrides = _pairs(args.service_set, "--set")
        res = fly(args.arducopter, args.site, args.defaults, args.pattern_s, args.speed, args.height_source,
                  args.viso_delay_ms, args.order, args.field_elevation, args.video_gap, args.restart_tagnav_at,
                  params, overrides, args.instance, args.workdir, camera_hz=args.camera_hz,
                  link_profile=args.link_profile, keyframe_s=args.keyframe_s)
    except (ValueError, FileNotFoundError) as exc:
        return error(f"sitl: {exc}", EXIT_USAGE)
    except OSError as exc:
        return error(f"sitl: cannot start: {exc}", EXIT_START)
    except RuntimeError as exc:
        return error(f"sitl: {exc}", EXIT_FAILURE)
    print(f"\nTagNav against ArduCopter SITL: {Path(res['site']).name}, {res['pattern_s']:g} s pattern\n")
    print(summary_table(res))
    if (rt := restart_table(res)):
        print("\n  the restart of tagnav run (ms since the old run's last estimate was captured, + since the line before):")
        print(rt)
    print("\n  STATUSTEXT (s from 'using external nav data'):")
    for t, sev, text in res.get("texts", []):
        print(f"    {'' if t is None else f'{t:8.2f}'}  [{sev}] {text}")
    if args.plot and res.get("series"):
        plot(res, args.plot)
        print(f"\n  flight plot: {args.plot}")
    if args.json_out:
        keep = {k: v for k, v in res.items() if k != "series"}
        Path(args.json_out).write_text(json.dumps(keep, indent=1, default=str))
        print(f"  summary JSON: {args.json_out}")
    print(f"  files: {res['work']}")
    return 0

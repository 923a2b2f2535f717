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

``--autopilot px4`` flies the same mission against PX4's SITL (gcs/sitl_px4.py); the steps both
share (``tagnav run``, the bus, the pattern, the scoring) are gcs/sitl_service.py.
"""
from __future__ import annotations

import json
import math
import os
import signal
import socket
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from gcs.sitl_config import dump_toml, free_port, service_config
from gcs.sitl_mission import Pattern, horizontal_limits, pattern_centre
from gcs.sitl_report import plot, restart_table, summary_table
from gcs.sitl_service import (ServiceWatch, TagnavRun, arm_in, hold_at, latest, pairs, pattern_and_hold, score,
                              wait_landed, wait_until, wind_down)

REPO = Path(__file__).resolve().parent.parent
DEFAULT_SITE = REPO / "configs" / "sites" / "sitl-wall.toml"


def configure(parser) -> None:
    from gcs.cli import positive_float

    parser.add_argument("--autopilot", choices=["ardupilot", "px4"], default="ardupilot",
                        help="the SITL to fly against: ArduCopter (EKF3, default) or PX4 with SIH (EKF2)")
    parser.add_argument("--px4", default=os.environ.get("TAGNAV_PX4"),
                        help="the PX4 SITL binary (build/px4_sitl_default/bin/px4; default: $TAGNAV_PX4)")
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
                             "it, then set TagNav's mavlink.time_advice before arming); with --autopilot px4, "
                             "EKF2_EV_DELAY (auto: TagNav's advice, 0 once PX4's TIMESYNC has converged)")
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
    parser.add_argument("--instance", type=int, default=0,
                        help="SITL instance (ArduPilot -I, PX4 -i: moves its ports; default 0)")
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
    tagnav = TagnavRun(svc_toml, work)
    exact = SimLogFollower(work / "logs", link.truth.add_exact)
    status: list[dict] = []
    watch = None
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
        wait_until(lambda: link.rec.heartbeat, 60, "no HEARTBEAT from the SITL (its log: %s)" % sitl.log_path, sitl)
        threading.Thread(target=heartbeats, daemon=True).start()
        from link.sitl import apm

        for msg_id, hz in ((apm.MAVLINK_MSG_ID_ATTITUDE, 50), (apm.MAVLINK_MSG_ID_SIM_STATE, 50),
                           (apm.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50), (apm.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 5)):
            link.set_message_interval(msg_id, hz)
        if field_elevation:
            link.param_set("BARO_FIELD_ELV", home.alt_m)
        wait_until(lambda: link.truth.latest_t() is not None, 30, "no SIM_STATE from the SITL", sitl)
        camera_sim = SitlCamera(link, camera, [(t.id, t.size, t.T_it) for t in tagmap.tags.values()], tagmap.family,
                                T_cv, T_ned_map, f"udp://127.0.0.1:{relays.video_port}", rate_hz=camera_hz,
                                hold_s=hold_ms / 1e3, keyframe_s=keyframe_s or relays.keyframe_s,
                                bitrate_kbit_s=relays.bitrate_kbit_s)
        camera_sim.start()
        if order == "sitl-first":
            wait_until(lambda: any("EKF3 IMU0 initialised" in t for t in link.texts()), 60, "EKF3 did not start", sitl)
            tagnav.start()
            log(f"tagnav run started after EKF3 (log {tagnav.log_path})")
        watch = ServiceWatch(ports["bus"], cfg.service.vehicle_id, link, tagnav)
        status = watch.status
        wait_until(lambda: any("is using external nav data" in t for t in link.texts()), 90,
                   "EKF3 never said it uses external nav data", sitl, tagnav)
        marks["extnav"] = link.boot_now()
        log("EKF3 uses external nav data")
        time.sleep(5.0)
        if auto_delay:
            adv = latest(status, "mavlink", "time_advice", "viso_delay_ms")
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
        arm_in(link, "GUIDED", tagnav)
        marks["armed"] = link.boot_now()
        log("armed in GUIDED")
        # the pattern's centre: 1.5 m from the wall's middle tag, at its height
        centre_map, yaw_map = pattern_centre(tagmap)
        centre_ned = (T_ned_map @ np.append(centre_map, 1.0))[:3]
        R_nm = T_ned_map[:3, :3]
        f_ned = R_nm @ np.array([math.cos(yaw_map), math.sin(yaw_map), 0.0])
        yaw_ned = math.atan2(f_ned[1], f_ned[0])
        link.takeoff(-centre_ned[2])
        wait_until(lambda: _ekf_z(link) is not None and _ekf_z(link) < centre_ned[2] + 0.15, 30,
                   "take-off did not climb", sitl)
        time.sleep(2.0)
        # to the pattern's start, then the pattern with velocity feed-forward at 10 Hz
        pat = Pattern(centre_ned, pattern_s, yaw_ned, speed=speed, limits=horizontal_limits(sitl_params))
        p0, _ = pat.at(0.0)
        hold_at(link, p0, yaw_ned, 6.0)
        pattern_and_hold(link, camera_sim, tagnav, pat, yaw_ned, pattern_s, speed, commanded, marks, result,
                         video_gap, restart_tagnav_at, log)
        link.request_message(apm.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
        link.request_message(apm.MAVLINK_MSG_ID_HOME_POSITION)
        marks["land"] = link.boot_now()
        log("landing")
        link.set_mode("LAND")
        wait_landed(link, marks, result)
    finally:
        stop_hb.set()
        # the log's last SIM2 reaches the file within 2 s (AP_Logger_File::io_timer)
        final = wind_down(camera_sim, tagnav, watch, link, sitl, marks)
        sitl.stop()
        exact.stop()
        link.close()
        result["link_stats"] = relays.stop()
    link.truth.finalise()
    result["truth"] = dict(log=None if exact.path is None else str(exact.path), sim2_samples=exact.samples,
                           exact_from=link.truth.xt[0] if link.truth.xt else None,
                           exact_until=link.truth.exact_until(), error=exact.error,
                           rebuilt_error=link.truth.rebuilt_error)
    return score(result, link, camera_sim, commanded, marks, tagnav, watch, final, work)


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


def run(args) -> int:
    import logging

    from gcs.cli import EXIT_FAILURE, EXIT_START, EXIT_USAGE, error

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if threading.current_thread() is threading.main_thread():
        # Ctrl-C (SIGINT) ends the flight, the SITL and the service however the harness was
        # started: a background job of a script inherits SIGINT ignored, and Python then never
        # raises KeyboardInterrupt (the harness waited out its 60 s for a heartbeat instead)
        signal.signal(signal.SIGINT, signal.default_int_handler)
    px4 = args.autopilot == "px4"
    if px4:
        if not args.px4:
            return error("sitl: no PX4 SITL binary: give --px4 (build/px4_sitl_default/bin/px4) or set TAGNAV_PX4",
                         EXIT_USAGE)
        unsupported = [opt for opt, used in (("--link", args.link_profile != "none"),
                                             ("--order sitl-first", args.order != "tagnav-first"),
                                             ("--height-source baro", args.height_source != "vision"),
                                             ("--field-elevation", args.field_elevation),
                                             ("--defaults", args.defaults is not None)) if used]
        if unsupported:
            return error(f"sitl: {', '.join(unsupported)}: ArduPilot's only (--autopilot px4 flies the "
                         "vision-height set-up on loopback)", EXIT_USAGE)
    elif not args.arducopter:
        return error("sitl: no ArduCopter SITL binary: give --arducopter or set TAGNAV_ARDUCOPTER", EXIT_USAGE)
    try:
        params = pairs(args.param, "--param")
        overrides = pairs(args.service_set, "--set")
        if px4:
            from gcs.sitl_px4 import fly_px4

            res = fly_px4(args.px4, args.site, args.pattern_s, args.speed, args.viso_delay_ms, args.video_gap,
                          args.restart_tagnav_at, params, overrides, args.instance, args.workdir,
                          camera_hz=args.camera_hz, keyframe_s=args.keyframe_s)
        else:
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
    what = "PX4 SITL (SIH)" if px4 else "ArduCopter SITL"
    print(f"\nTagNav against {what}: {Path(res['site']).name}, {res['pattern_s']:g} s pattern\n")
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

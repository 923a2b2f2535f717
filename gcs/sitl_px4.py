"""``tagnav sitl --autopilot px4``: rehearse a site against a real PX4 SITL (SIH, its own EKF2).

The same flight as against ArduPilot (gcs/sitl.py), in PX4's terms:

1. starts ``px4`` (SIH quadx) with the external-vision parameters of docs/setup-px4.md
   (link/sitl_px4.py ``ev_parameters``), SIH's origin at the site's; this harness on PX4's
   ground-station port, TagNav on its Onboard link (``udpin`` on 14540 + instance);
2. renders the site's camera from SIH's truth (its ULog's ``vehicle_local_position_groundtruth``,
   carried over the log's delay on HIL_STATE_QUATERNION) and streams it on a camera clock of
   its own (``video.timestamps = "mapped"``);
3. runs ``tagnav run`` against it;
4. waits for PX4's TIMESYNC to converge (500 samples at 10 Hz: before that PX4 stamps every
   estimate on arrival, ``Timesync::sync_stamp``), seen in the log as EKF2's
   ``vehicle_visual_odometry`` samples dated before their arrival by the camera's latency;
5. flies the mission in OFFBOARD (position targets with velocity and, in a pass, acceleration
   feed-forward: take-off, a pattern in view of the tags, a hold), lands in AUTO.LAND;
6. prints EKF2's position (LOCAL_POSITION_NED) against the truth, the flown path, TagNav's own
   error (its bus poses: PX4 routes no VISION_POSITION_ESTIMATE to other links), ESTIMATOR_STATUS's
   test ratios and the STATUSTEXTs, and draws a PNG.
"""
from __future__ import annotations

import math
import socket
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from gcs.sitl_config import dump_toml, free_port, service_config
from gcs.sitl_mission import Pattern, horizontal_limits, pattern_centre
from gcs.sitl_service import (ServiceWatch, TagnavRun, arm_in, hold_at, latest, pattern_and_hold, score, wait_landed,
                              wait_until, wind_down)

#: The pass's limits (acceleration m/s^2, jerk m/s^3): OFFBOARD follows the whole kinematic
#: target as given (no shaping of its own), so the pass is the one flown against ArduPilot
#: with ``WPNAV_ACCEL=500`` and ``PSC_JERK_XY=20``.
PASS_LIMITS = horizontal_limits({"WPNAV_ACCEL": 500, "PSC_JERK_XY": 20})
#: The truth the harness reads from PX4's log, and EKF2's view of TagNav's estimates.
TRUTH_TOPIC = "vehicle_local_position_groundtruth"
EV_TOPIC = "vehicle_visual_odometry"


class _Px4Log:
    """PX4's ULog while it is written: the exact truth into ``link.truth``, and how long before
    its arrival EKF2 dates each external-vision sample (``timestamp - timestamp_sample``: 0
    while PX4 stamps on arrival, the capture-to-arrival time once its TIMESYNC converged)."""

    def __init__(self, log_dir: Path, truth):
        from link.sitl_ulog import ULogFollower

        self.truth = truth
        self.truth_samples = 0
        self.ev_age_ms: list[tuple[float, float]] = []   # (PX4 s, timestamp - timestamp_sample ms)
        self.follower = ULogFollower(log_dir, self._sink, topics=[TRUTH_TOPIC, EV_TOPIC])

    def _sink(self, name: str, multi_id: int, d: dict) -> None:
        if name == TRUTH_TOPIC and multi_id == 0:
            self.truth_samples += 1
            self.truth.add_exact(d["timestamp_sample"] * 1e-6, (d["x"], d["y"], d["z"]), (d["vx"], d["vy"], d["vz"]))
        elif name == EV_TOPIC:
            self.ev_age_ms.append((d["timestamp"] * 1e-6, (d["timestamp"] - d["timestamp_sample"]) * 1e-3))

    def synced(self, min_age_ms: float, n: int = 20) -> bool:
        last = self.ev_age_ms[-n:]
        return len(last) == n and all(a >= min_age_ms for _, a in last)


def fly_px4(binary: str, site: str, pattern_s: float = 60.0, speed: float | None = None,
            ev_delay_ms="auto", video_gap=None, restart_tagnav_at: float | None = None,
            params: dict | None = None, service_overrides: dict | None = None, instance: int = 0,
            workdir: str | None = None, log=print, camera_hz: float = 15.0, keyframe_s: float | None = None,
            sync_timeout_s: float = 120.0) -> dict:
    """Fly the mission once against PX4; returns the result (``summary``, the series behind it, ``texts``)."""
    from estimator.frames import ned_from_config
    from gcs.assembly import load_cameras, load_map
    from gcs.config import load_config
    from link.sitl import apm
    from link.sitl_camera import SitlCamera
    from link.sitl_px4 import Px4Link, Px4Process, ev_parameters, sih_home

    site_path = Path(site).resolve()
    cfg: Any = load_config(site_path)
    m = cfg.mavlink
    if m.origin_lat_deg is None:
        raise ValueError(f"{site_path}: mavlink.origin_lat_deg/origin_lon_deg/origin_alt_m: SIH's origin; set them")
    home = sih_home(m.origin_lat_deg, m.origin_lon_deg, m.origin_alt_m)
    work = (Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="tagnav-sitl-px4-"))).resolve()
    work.mkdir(parents=True, exist_ok=True)
    auto_delay = str(ev_delay_ms) == "auto"
    px4_params = ev_parameters(0.0 if auto_delay else float(ev_delay_ms), params)
    px4 = Px4Process(binary, home, px4_params, work, instance)
    ports = dict(video=free_port(), bus=free_port(socket.SOCK_STREAM))
    _, camera, T_cv = load_cameras(cfg)[0]
    tagmap = load_map(cfg)
    T_ned_map = ned_from_config(vars(cfg.map))
    hold_ms = 100.0
    # no origin for TagNav to send: with vision height, EKF2 puts every height it resets to the
    # vision off by the origin's altitude (docs/setup-px4.md section 4); --set can give one
    svc_data = service_config(site_path, ports, None, hold_ms,
                              service_overrides or {}, mavlink_url=f"udpin:127.0.0.1:{px4.onboard_port}")
    svc_toml = work / "tagnav.toml"
    svc_toml.write_text(dump_toml(svc_data))
    load_config(svc_toml)   # fail here, not in the subprocess
    result: dict = dict(autopilot="PX4", site=str(site_path), work=str(work), binary=str(px4.binary),
                        height_source="vision", order="tagnav-first", params=dict(params or {}),
                        service_overrides=service_overrides or {}, pattern_s=pattern_s, speed=speed,
                        link_profile="none", keyframe_s=keyframe_s)
    link = Px4Link(home, px4.gcs_port)
    tagnav = TagnavRun(svc_toml, work)
    px4log = _Px4Log(px4.log_dir, link.truth)
    watch = None
    camera_sim = None
    stop_hb = threading.Event()
    marks: dict = {}
    commanded: list = []

    def heartbeats():
        while not stop_hb.wait(1.0):
            link.heartbeat()

    try:
        tagnav.start()
        log(f"tagnav run started (log {tagnav.log_path})")
        time.sleep(2.0)
        px4.start()
        px4log.follower.start()
        link.start()
        threading.Thread(target=heartbeats, daemon=True).start()
        log(f"PX4 started: {' '.join(px4.command())} (console {px4.log_path})")
        wait_until(lambda: link.rec.heartbeat, 60, f"no HEARTBEAT from PX4 (its console: {px4.log_path})", px4)
        for msg_id, hz in ((apm.MAVLINK_MSG_ID_ATTITUDE, 50), (apm.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 50),
                           (apm.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50), (apm.MAVLINK_MSG_ID_ESTIMATOR_STATUS, 5)):
            link.set_message_interval(msg_id, hz)
        wait_until(lambda: link.truth.exact_until() is not None and link.truth.latest_t() is not None, 30,
                   f"no ground truth from PX4's log under {px4.log_dir} ({px4log.follower.error or 'none written'})",
                   px4)
        camera_sim = SitlCamera(link, camera, [(t.id, t.size, t.T_it) for t in tagmap.tags.values()], tagmap.family,
                                T_cv, T_ned_map, f"udp://127.0.0.1:{ports['video']}", rate_hz=camera_hz,
                                hold_s=hold_ms / 1e3, keyframe_s=keyframe_s or 1.0)
        camera_sim.start()
        watch = ServiceWatch(ports["bus"], cfg.service.vehicle_id, link, tagnav)
        wait_until(lambda: len(px4log.ev_age_ms) > 0, 90, "EKF2 got no external vision (vehicle_visual_odometry)",
                   px4, tagnav)
        marks["extnav"] = link.boot_now()
        log("EKF2 receives TagNav's estimates")
        # PX4 dates them on arrival until its TIMESYNC has 500 samples (50 s at 10 Hz)
        wait_until(lambda: px4log.synced(0.5 * hold_ms), sync_timeout_s,
                   f"PX4's TIMESYNC did not converge in {sync_timeout_s:.0f} s (EKF2 still dates TagNav's estimates "
                   "on arrival)", px4, tagnav)
        marks["synced"] = link.boot_now()
        log(f"PX4's TIMESYNC converged: EKF2 dates each estimate {px4log.ev_age_ms[-1][1]:.0f} ms before its arrival")
        time.sleep(5.0)
        if auto_delay:
            adv = latest(watch.status, "mavlink", "time_advice", "ekf2_ev_delay_ms")
            value = 0.0 if adv is None else float(adv)
            if value:
                link.param_set("EKF2_EV_DELAY", value)
            result["ev_delay_ms"] = value
            log(f"EKF2_EV_DELAY = {value:g} (TagNav's advice {adv})")
        else:
            result["ev_delay_ms"] = float(ev_delay_ms)
        centre_map, yaw_map = pattern_centre(tagmap)
        centre_ned = (T_ned_map @ np.append(centre_map, 1.0))[:3]
        f_ned = T_ned_map[:3, :3] @ np.array([math.cos(yaw_map), math.sin(yaw_map), 0.0])
        yaw_ned = math.atan2(f_ned[1], f_ned[0])
        pat = Pattern(centre_ned, pattern_s, yaw_ned, speed=speed, limits=PASS_LIMITS)
        p0, _ = pat.at(0.0)
        start = link.truth.at(link.boot_now() or 0.0)
        here = np.zeros(3) if start is None else start[0]
        climb = np.array([here[0], here[1], p0[2]])
        # OFFBOARD takes a target stream first; then arm (the preflight checks may hold it a while)
        hold_at(link, climb, yaw_ned, 1.0)
        arm_in(link, "OFFBOARD", tagnav)
        marks["armed"] = link.boot_now()
        log("armed in OFFBOARD")
        wait_until(lambda: bool(link.rec.ekf_pos) and link.rec.ekf_pos[-1][3] < p0[2] + 0.15, 30,
                   "take-off did not climb", px4)
        hold_at(link, climb, yaw_ned, 2.0)
        hold_at(link, p0, yaw_ned, 6.0)
        pattern_and_hold(link, camera_sim, tagnav, pat, yaw_ned, pattern_s, speed, commanded, marks, result,
                         video_gap, restart_tagnav_at, log)
        marks["land"] = link.boot_now()
        log("landing")
        link.release_targets()
        link.set_mode("LAND")
        wait_landed(link, marks, result)
    finally:
        stop_hb.set()
        final = wind_down(camera_sim, tagnav, watch, link, px4, marks)
        px4.stop()
        px4log.follower.stop()
        link.close()
    link.truth.finalise()
    fol = px4log.follower
    result["truth"] = dict(log=None if fol.path is None else str(fol.path), sim2_samples=px4log.truth_samples,
                           exact_from=link.truth.xt[0] if link.truth.xt else None,
                           exact_until=link.truth.exact_until(), error=fol.error,
                           rebuilt_error=link.truth.rebuilt_error, source=TRUTH_TOPIC)
    result["ev_dated_before_arrival_ms_p50"] = (float(np.median([a for t, a in px4log.ev_age_ms if t >= marks["synced"]]))
                                                if "synced" in marks else None)
    if px4log.follower.path is not None and "pattern" in marks and "land" in marks:
        result["ekf2_given"] = ev_given(px4log.follower.path, marks["pattern"], marks["land"])
    return score(result, link, camera_sim, commanded, marks, tagnav, watch, final, work)


def ev_given(ulog: Path, t0: float, t1: float) -> dict | None:
    """What EKF2 was given, from PX4's own log: each ``vehicle_visual_odometry`` sample (TagNav's
    estimate as PX4 took it, at the ``timestamp_sample`` PX4 dated it to) against SIH's truth at
    that time, between PX4 times ``t0`` and ``t1``: RMSE per axis (mm) and the shift (ms, within
    +-50) that fits them best. Where EKF2's own error is far above these, its error is its own."""
    from gcs.sitl_report import time_offset_fit, truth_positions
    from link.sitl_ulog import read_ulog

    d = read_ulog(ulog, [TRUTH_TOPIC, EV_TOPIC])
    if TRUTH_TOPIC not in d or EV_TOPIC not in d:
        return None
    gt, ev = d[TRUTH_TOPIC], d[EV_TOPIC]
    tg = gt["timestamp_sample"] * 1e-6
    p = np.stack([gt[k] for k in "xyz"], 1).astype(float)
    v = np.stack([gt[k] for k in ("vx", "vy", "vz")], 1).astype(float)
    te = ev["timestamp_sample"] * 1e-6
    sel = (te >= max(t0, tg[0])) & (te <= min(t1, tg[-1]))
    if sel.sum() < 10:
        return None
    pe = np.stack([ev[f"position[{k}]"] for k in range(3)], 1).astype(float)[sel]
    err = pe - truth_positions(tg, p, v, te[sel])
    fit = time_offset_fit(tg, p, v, te[sel], pe, max_s=0.05, step_s=0.001)
    return dict(samples=int(sel.sum()), rmse_mm=[1e3 * float(np.sqrt(np.mean(err[:, k] ** 2))) for k in range(3)],
                best_shift_ms=None if fit is None else round(1e3 * fit[0], 1))

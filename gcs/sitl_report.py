"""The scoring of a ``tagnav sitl`` flight (gcs/sitl.py, gcs/sitl_px4.py): EKF3 (EKF2) and TagNav against the SITL's
truth, the flown path against the commanded one, the attitude's lag, EKF3's test ratios and
STATUSTEXT alerts; the table ``tagnav sitl`` prints and the PNG it draws.

Everything is on the SITL's boot clock (link/sitl.py ``BootClock``).
"""
from __future__ import annotations

from typing import Any

import numpy as np

#: STATUSTEXTs that say EKF3 did not take the flight in its stride (AP_NavEKF3*.cpp, ArduCopter/ekf_check.cpp)
ALERTS = ("lane switch", "yaw reset", "forced reset", "stopped aiding", "fallback", "variance", "failsafe",
          "innovation")


def _rms(x) -> float:
    """Root mean square of a non-empty array (callers check that it has samples)."""
    x = np.asarray(x, dtype=float)
    return float(np.sqrt(np.mean(x * x)))


def cross_track(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance (m) of each of ``points`` (n, 3) to the polyline ``path`` (m, 3): the nearest
    point on any of its segments."""
    a, b = path[:-1], path[1:]
    ab = b - a
    L2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18)
    out = np.empty(len(points))
    for k in range(0, len(points), 256):
        p = points[k:k + 256, None, :]
        u = np.clip(np.einsum("nij,ij->ni", p - a[None], ab) / L2, 0.0, 1.0)
        out[k:k + 256] = np.linalg.norm(p - (a[None] + u[..., None] * ab[None]), axis=2).min(axis=1)
    return out


def truth_positions(tt: np.ndarray, tp: np.ndarray, tv: np.ndarray, t) -> np.ndarray:
    """The truth's position (n, 3) at the times ``t`` (inside ``tt``): the cubic Hermite of
    link/sitl_truth.py ``TruthTrack.at`` on its samples ``tt``, ``tp``, ``tv``, for many times at once."""
    from link.sitl_truth import hermite

    t = np.asarray(t, dtype=float)
    i = np.clip(np.searchsorted(tt, t, side="right") - 1, 0, len(tt) - 2)
    t0, h = tt[i], np.maximum(tt[i + 1] - tt[i], 1e-9)
    a = np.clip((t - t0) / h, 0.0, 1.0)[:, None]
    return hermite(a, h[:, None], tp[i], tv[i], tp[i + 1], tv[i + 1])


def time_offset_fit(tt: np.ndarray, tp: np.ndarray, tv: np.ndarray, t, pos, max_s: float = 0.08,
                    step_s: float = 0.0005) -> tuple[float, float] | None:
    """The shift d (s, within +-``max_s``) that makes positions ``pos`` (n, 3), stamped ``t``,
    best match the truth at ``t + d`` (least horizontal RMSE): the time they are valid at is
    their stamp + d. Returns (d, the horizontal RMSE at d, m), or None without samples inside
    the truth. In a pass at speed v an error of the time of validity is v d along the track,
    which the shift removes; at rest d is not observable (any shift fits)."""
    t, pos = np.asarray(t, dtype=float), np.asarray(pos, dtype=float).reshape(-1, 3)
    if len(tt) < 2:
        return None
    ok = (t - max_s >= tt[0]) & (t + max_s <= tt[-1]) & np.all(np.isfinite(pos), axis=1)
    if ok.sum() < 10:
        return None
    t, pos = t[ok], pos[ok]

    def misfit(d: float) -> float:
        e = pos[:, :2] - truth_positions(tt, tp, tv, t + d)[:, :2]
        return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))

    shifts = np.arange(-max_s, max_s + step_s / 2, step_s)
    errs = [misfit(d) for d in shifts]
    k = int(np.argmin(errs))
    return float(shifts[k]), float(errs[k])


def along_track_over_speed(tv_at: np.ndarray, err: np.ndarray, min_speed: float = 0.3) -> float | None:
    """The horizontal errors ``err`` (n, 2) along the track over the speed (s): the regression
    of the along-track error on the speed (true horizontal velocity ``tv_at`` (n, 2)), over
    samples faster than ``min_speed``; > 0: the estimate is where the truth is that long after
    its stamp (ahead along the track). None when too few samples move."""
    sp = np.hypot(tv_at[:, 0], tv_at[:, 1])
    m = sp > min_speed
    if m.sum() < 10:
        return None
    along = np.sum(err[m] * tv_at[m], axis=1) / sp[m]
    return float(np.sum(along * sp[m]) / np.sum(sp[m] ** 2))


def analyse(link, camera_sim, commanded: np.ndarray, marks: dict) -> dict:
    rec = link.rec
    truth = link.truth
    out: dict = {}
    a0, a1 = marks.get("pattern"), marks.get("land")
    if a0 is None or a1 is None:
        return dict(summary=None)
    take = marks.get("armed", a0)

    def truth_at(ts):
        rows = []
        for t in ts:
            s = truth.at(t, max_extrapolate_s=0.0)
            rows.append(s[0] if s is not None else (np.nan, np.nan, np.nan))
        return np.array(rows, dtype=float).reshape(-1, 3)

    ek = np.array(rec.ekf_pos, dtype=float).reshape(-1, 7)
    sel = (ek[:, 0] >= a0) & (ek[:, 0] <= a1)
    t_e = ek[sel, 0]
    err = ek[sel, 1:4] - truth_at(t_e)
    ok = np.all(np.isfinite(err), axis=1)
    t_e, err = t_e[ok], err[ok]
    sm: dict[str, Any] = {}
    if len(err):
        h = np.hypot(err[:, 0], err[:, 1])
        sm["ekf_h_rmse_cm"] = 100 * _rms(h)
        sm["ekf_h_max_cm"] = 100 * float(h.max())
        sm["ekf_v_rmse_cm"] = 100 * _rms(err[:, 2])
        sm["ekf_v_mean_cm"] = 100 * float(err[:, 2].mean())
        sm["ekf_v_max_cm"] = 100 * float(np.abs(err[:, 2]).max())
        sm["ekf_3d_max_cm"] = 100 * float(np.linalg.norm(err, axis=1).max())
        sm["ekf_samples"] = int(len(err))
        with truth._lock:
            tt_, tp_ = np.array(truth.t, dtype=float), np.array(truth.p, dtype=float).reshape(-1, 3)
            tv_ = np.array(truth.v, dtype=float).reshape(-1, 3)
        efit = time_offset_fit(tt_, tp_, tv_, t_e, ek[sel][ok, 1:4])
        if efit is not None:   # a fusion-time error of EKF3 shows as a shift that removes its error
            sm["ekf_valid_minus_time_ms"], sm["ekf_h_rmse_at_shift_cm"] = 1000 * efit[0], 100 * efit[1]
    # on the ground, armed or not, before take-off: the height datum
    gsel = (ek[:, 0] >= (marks.get("extnav") or 0) + 2.0) & (ek[:, 0] < take)
    if gsel.any():
        g = ek[gsel, 1:4] - truth_at(ek[gsel, 0])
        g = g[np.all(np.isfinite(g), axis=1)]
        if len(g):
            sm["ekf_ground_v_mean_cm"] = 100 * float(g[:, 2].mean())
    vi_all = np.array(rec.vision, dtype=float).reshape(-1, 12)
    gv = vi_all[(vi_all[:, 0] >= (marks.get("extnav") or 0) + 2.0) & (vi_all[:, 0] < take)]
    if len(gv):
        tg = truth_at(gv[:, 0])
        ok_g = np.all(np.isfinite(tg), axis=1)
        if ok_g.any():
            sm["true_ground_d_cm"] = 100 * float(tg[ok_g, 2].mean())
            sm["tagnav_ground_v_mean_cm"] = 100 * float((gv[ok_g, 4] - tg[ok_g, 2]).mean())
    # flown vs commanded (the pattern only)
    c = commanded[(commanded[:, 0] >= a0) & (commanded[:, 0] <= marks.get("hold", a1))] if len(commanded) else commanded
    if len(c):
        d = truth_at(c[:, 0]) - c[:, 1:4]
        d = d[np.all(np.isfinite(d), axis=1)]
        sm["path_rmse_cm"] = 100 * _rms(np.linalg.norm(d, axis=1))
        sm["path_max_cm"] = 100 * float(np.linalg.norm(d, axis=1).max())
        # how far behind the command the vehicle flies: the shift (0-500 ms, to 5 ms) that fits it best
        with truth._lock:
            tt, tp = np.array(truth.t, dtype=float), np.array(truth.p, dtype=float).reshape(-1, 3)

        def misfit(sh):   # the truth interpolated linearly between its 50 Hz samples (0.2 mm at 3 m/s^2)
            tq = c[:, 0] + sh
            ok = (tq >= tt[0]) & (tq <= tt[-1]) if len(tt) > 1 else np.zeros(len(tq), bool)
            if not ok.any():
                return np.inf
            dd = np.stack([np.interp(tq[ok], tt, tp[:, i]) for i in range(3)], axis=1) - c[ok, 1:4]
            return _rms(np.linalg.norm(dd, axis=1))

        coarse = min(np.arange(0.0, 0.501, 0.025), key=misfit)
        fine = np.arange(max(coarse - 0.025, 0.0), coarse + 0.0251, 0.005)
        sm["path_lag_ms"] = round(1e3 * float(min(fine, key=misfit)), 1)
        # cross-track: each flown (true) point's distance to the commanded path's geometry, lag aside
        tf = ek[(ek[:, 0] >= c[0, 0]) & (ek[:, 0] <= c[-1, 0]), 0]
        flown = truth_at(tf)
        flown = flown[np.all(np.isfinite(flown), axis=1)]
        if len(flown) and len(c) > 1:
            x = cross_track(flown, c[:, 1:4])
            sm["path_cross_rmse_cm"], sm["path_cross_max_cm"] = 100 * _rms(x), 100 * float(x.max())
    # TagNav's own estimates (routed to this channel), at their usec on the SITL clock
    vi = np.array(rec.vision, dtype=float).reshape(-1, 12)
    vsel = (vi[:, 0] >= a0) & (vi[:, 0] <= a1)
    v_t = vi[vsel, 0]
    verr = vi[vsel, 2:5] - truth_at(v_t)
    vsig = vi[vsel, 8:11]
    okv = np.all(np.isfinite(verr), axis=1)
    if okv.any():
        ve, vs = verr[okv], vsig[okv]
        h = np.hypot(ve[:, 0], ve[:, 1])
        sm["tagnav_h_rmse_mm"] = 1000 * _rms(h)
        sm["tagnav_v_rmse_mm"] = 1000 * _rms(ve[:, 2])
        sm["tagnav_3d_max_mm"] = 1000 * float(np.linalg.norm(ve, axis=1).max())
        sm["tagnav_within_3sigma"] = [float(np.mean(np.abs(ve[:, k]) <= 3 * vs[:, k])) for k in range(3)]
        sm["tagnav_sigma_median_mm"] = [1000 * float(np.nanmedian(vs[:, k])) for k in range(3)]
        sm["tagnav_estimates"] = int(okv.sum())
        sm["tagnav_rate_hz"] = float(okv.sum() / max(a1 - a0, 1e-3))
        gaps = np.diff(v_t)
        sm["tagnav_gap_max_ms"] = 1000 * float(gaps.max()) if len(gaps) else None
        lag = vi[vsel, 1] - vi[vsel, 0]
        lag = lag[np.isfinite(lag)]
        if len(lag):
            sm["tagnav_capture_to_autopilot_ms_min_p50"] = [1000 * float(lag.min()), 1000 * float(np.median(lag))]
        # the time TagNav's estimates are valid at against their usec: the shift that best
        # explains their error (along the track in a pass), then each estimate's own frame (the
        # capture nearest to usec + that shift: unambiguous, where the nearest to usec alone is
        # not once the stamp is off by more than half a frame interval)
        with truth._lock:
            tt = np.array(truth.t, dtype=float)
            tp, tv = np.array(truth.p, dtype=float).reshape(-1, 3), np.array(truth.v, dtype=float).reshape(-1, 3)
        fit = time_offset_fit(tt, tp, tv, v_t[okv], vi[vsel][okv, 2:5])
        shift = 0.0
        if fit is not None:
            shift = fit[0]
            sm["tagnav_valid_minus_usec_ms"] = 1000 * fit[0]
            sm["tagnav_h_rmse_at_valid_mm"] = 1000 * fit[1]
            lag = along_track_over_speed(np.array([np.interp(v_t[okv], tt, tv[:, k]) for k in range(2)]).T, ve[:, :2])
            sm["tagnav_along_track_ms"] = None if lag is None else 1000 * lag
        sm["tagnav_v_mean_mm"] = 1000 * float(ve[:, 2].mean())
        if camera_sim is not None and camera_sim.frames:
            fc = np.array([f[0] for f in camera_sim.frames])
            period = float(np.median(np.diff(fc))) if len(fc) > 1 else 1.0
            tv_ = v_t[okv] + shift
            j = np.clip(np.searchsorted(fc, tv_), 1, len(fc) - 1)
            own = np.where(np.abs(fc[j] - tv_) < np.abs(fc[j - 1] - tv_), fc[j], fc[j - 1])
            made = np.abs(own - tv_) < period / 4   # forecasts between frames belong to none
            if made.any():
                sm["tagnav_usec_minus_capture_ms_median"] = float(np.median(1000 * (v_t[okv][made] - own[made])))
                sm["tagnav_frame_estimates"] = int(made.sum())
        sm["tagnav_resets"] = int(np.ptp(vi[vsel, 11])) if vsel.any() else 0
        sm.update(attitude_lag(truth, v_t[okv], vi[vsel][okv, 5:7]))
    # EKF3's test ratios (EKF_STATUS_REPORT: the square roots of the innovation test ratios)
    es = np.array([r for r in rec.ekf_status if r[0] is not None], dtype=float).reshape(-1, 7)
    esel = (es[:, 0] >= take) & (es[:, 0] <= a1)
    if esel.any():
        names = ["velocity", "pos_horiz", "pos_vert", "compass(yaw)", "terrain"]
        sm["ekf_test_ratio_max"] = {n: float(es[esel, 2 + k].max()) for k, n in enumerate(names)}
        sm["ekf_test_ratio_p95"] = {n: float(np.percentile(es[esel, 2 + k], 95)) for k, n in enumerate(names)}
        sm["ekf_flags_last"] = int(es[esel, 1][-1])
    texts = [(t, s, x) for (t, s, x, _) in rec.statustext]
    bad = [x for (_, _, x) in texts if any(k in x.lower() for k in ALERTS)]
    sm["ekf_alerts"] = bad
    if camera_sim is not None:
        sm["camera_frames"] = len(camera_sim.frames)
        sm["camera_render_ms_p50"] = float(np.median(camera_sim.render_ms)) if camera_sim.render_ms else None
        sm["camera_late_frames"] = camera_sim.late
    att = np.array(rec.ekf_att, dtype=float).reshape(-1, 8)
    if len(att) > 100:   # the SITL's clock against this host's: arrival - boot beyond its least
        d = att[:, 4] - att[:, 0]
        beyond = d - np.array([d[(att[:, 4] >= h - 2.0) & (att[:, 4] <= h)].min() for h in att[:, 4]])
        sm["sitl_arrival_lag_ms_p50_p95"] = [1e3 * float(np.percentile(beyond, q)) for q in (50, 95)]
        # ATTITUDE's pitch rate (ArduPilot's filtered gyro) against the truth's, airborne: its lag
        asel = (att[:, 0] >= a0) & (att[:, 0] <= a1)
        sm.update(rate_lag(truth, att[asel, 0], att[asel, 6]))
        # what no delay takes off: the body rates' error at that shift, per axis (what
        # filter.sigma_w_deg has to cover), over the whole flight and over the pattern
        lag_s = 1e-3 * sm.get("attitude_rate_lag_ms", 0.0)
        sm["attitude_rates_rms_at_lag_deg_s"] = body_rate_rms(truth, att[asel, 0], att[asel, 5:8], lag_s)
    if rec.origin:
        sm["origin_reported_alt_m"] = rec.origin[-1][3] / 1000.0
    # the height datum reset of AP_Baro's automatic field elevation: EKF3's down position just
    # before it is what its heights are off by afterwards (docs/setup-ardupilot.md section 5)
    fe = [t for (t, _, x, _) in rec.statustext if t is not None and "Field Elevation Set" in x]
    if fe and len(ek):
        before = ek[ek[:, 0] < fe[0]]
        if len(before):
            tr = truth.at(before[-1, 0], max_extrapolate_s=0.0)
            sm["ekf_d_at_field_elevation_cm"] = 100 * float(before[-1, 3])
            sm["true_d_at_field_elevation_cm"] = None if tr is None else 100 * float(tr[0][2])
    out["summary"] = sm
    out["texts"] = [(None if t is None else round(t - (marks.get("extnav") or 0), 2), s, x) for t, s, x in texts]
    out["series"] = dict(ekf=ek.tolist(), vision=vi.tolist(), commanded=commanded.tolist(),
                         truth_t=truth.arrays()[0].tolist(), truth_p=truth.arrays()[1].tolist(),
                         truth_q=truth.arrays()[2].tolist(),
                         status=es.tolist(), att=att.tolist(),
                         frames=[] if camera_sim is None else [list(f) for f in camera_sim.frames])
    return out


def euler_of(R) -> tuple[float, float]:
    """(roll, pitch) of R_ned_body (ZYX Euler angles, MAVLink's ATTITUDE convention)."""
    return float(np.arctan2(R[2, 1], R[2, 2])), float(np.arcsin(np.clip(-R[2, 0], -1.0, 1.0)))


def attitude_lag(truth, t, roll_pitch, dt: float = 0.01) -> dict:
    """TagNav's roll and pitch against the truth's at the estimates' ``usec`` (t, SITL s), and
    their errors against the true rates: the correlation and the lag (ms) the regression of
    error on rate gives (a lag L makes the error -L x rate; L > 0: TagNav behind the truth)."""
    rows = []
    for k, tk in enumerate(t):
        a, b, c = (truth.at(tk + d, max_extrapolate_s=0.0) for d in (-dt, 0.0, dt))
        if a is None or b is None or c is None:
            continue
        (r0, p0), (r1, p1), (r2, p2) = euler_of(a[2]), euler_of(b[2]), euler_of(c[2])
        rows.append((roll_pitch[k, 0] - r1, roll_pitch[k, 1] - p1, (r2 - r0) / (2 * dt), (p2 - p0) / (2 * dt)))
    out: dict = {}
    if len(rows) < 10:
        return out
    e = np.array(rows, dtype=float)
    e[:, :2] = (e[:, :2] + np.pi) % (2 * np.pi) - np.pi
    for name, ke, kr in (("roll", 0, 2), ("pitch", 1, 3)):
        err, rate = e[:, ke] - e[:, ke].mean(), e[:, kr] - e[:, kr].mean()
        if np.std(rate) < 1e-6 or np.std(err) < 1e-12:
            continue
        out[f"tagnav_{name}_rate_corr"] = float(np.corrcoef(err, rate)[0, 1])
        out[f"tagnav_{name}_lag_ms"] = float(-1e3 * np.dot(err, rate) / np.dot(rate, rate))
        out[f"tagnav_{name}_rmse_deg"] = float(np.degrees(np.sqrt(np.mean(e[:, ke] ** 2))))
        out[f"tagnav_{name}_mean_err_deg"] = float(np.degrees(np.mean(e[:, ke])))
    return out


def rate_lag(truth, t, q_rate, dt: float = 0.01) -> dict:
    """The lag (ms) of ATTITUDE's pitch rate behind the truth's: the shift that best lines the
    two up (searched over -10..40 ms in 1 ms steps); ArduPilot's rates are its low-passed gyro
    (INS_GYRO_FILTER)."""
    def true_rate(tt):
        a, c = truth.at(tt - dt, max_extrapolate_s=0.0), truth.at(tt + dt, max_extrapolate_s=0.0)
        if a is None or c is None:
            return np.nan
        return (euler_of(c[2])[1] - euler_of(a[2])[1]) / (2 * dt)

    if len(t) < 50:
        return {}
    t, q_rate = np.asarray(t)[::2], np.asarray(q_rate)[::2]
    best = None
    for lag_ms in range(-10, 41):
        tr = np.array([true_rate(tk - lag_ms * 1e-3) for tk in t])
        ok = np.isfinite(tr)
        if ok.sum() < 20:
            continue
        r = float(np.sqrt(np.mean((q_rate[ok] - tr[ok]) ** 2)))
        if best is None or r < best[1]:
            best = (lag_ms, r)
    return {} if best is None else dict(attitude_rate_lag_ms=float(best[0]), attitude_rate_rms_at_lag=best[1])


def body_rate_rms(truth, t, pqr, lag_s: float, dt: float = 0.01) -> list[float] | None:
    """RMS (deg/s) per body axis of ATTITUDE's rates (roll, pitch, yaw speed) against the
    truth's body rates ``lag_s`` earlier (the log of R(t - dt)^T R(t + dt), over 2 dt)."""
    from estimator import lie

    errs = []
    for tk, w in zip(np.asarray(t)[::2], np.asarray(pqr)[::2]):
        a = truth.at(tk - lag_s - dt, max_extrapolate_s=0.0)
        c = truth.at(tk - lag_s + dt, max_extrapolate_s=0.0)
        if a is None or c is None:
            continue
        errs.append(w - lie.so3_log(a[2].T @ c[2]) / (2 * dt))
    if len(errs) < 20:
        return None
    e = np.degrees(np.array(errs))
    return [float(x) for x in np.sqrt(np.mean(e ** 2, axis=0))]


#: what the new ``tagnav run``'s log says on its way to the first estimate, in its order
RESTART_LOG_EVENTS = (
    ("starting: pid", "new run: interpreter and imports done"),
    ("service built", "new run: service built (camera, map, detector, filter)"),
    ("service started", "new run: MAVLink, bus and video open"),
    ("vehicle: system", "new run: the vehicle's heartbeat"),
    ("tagnav.video: video", "new run: the first video datagram"),
    ("initialised from", "new run: filter initialised by PnP (a key frame decoded)"),
)


def _log_wall_s(line: str) -> float | None:
    """The wall-clock time of a ``tagnav run`` log line (logging's asctime, local time)."""
    from datetime import datetime

    try:
        return datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp()
    except ValueError:
        return None


def restart_timeline(log_lines: list[str], restart: dict, vision: list) -> list[tuple[str, float]]:
    """Where a restart's gap in the estimates goes: (event, SITL boot s) in time order, from the
    last estimate of the old run to the first of the new one. ``restart`` holds the harness's
    ``signal`` / ``exited`` / ``spawned`` times on the boot clock and ``wall_to_boot_s``;
    ``vision``: the vehicle's (usec s, arrival boot s, ...) of every estimate."""
    w2b = float(restart["wall_to_boot_s"])
    t_sig, t_exit = float(restart["signal"]), float(restart["exited"])
    vi = np.array([r[:2] for r in vision], dtype=float).reshape(-1, 2)
    before, after = vi[vi[:, 1] <= t_sig], vi[vi[:, 1] > t_exit]
    events: list[tuple[str, float]] = []
    if len(before):
        last = before[np.argmax(before[:, 0])]
        events += [("old run: last estimate, its capture (usec)", float(last[0])),
                   ("old run: last estimate, its arrival", float(last[1]))]
    events.append(("harness: SIGINT to the old run", t_sig))
    starts = [i for i, ln in enumerate(log_lines) if "tagnav: starting: pid" in ln]
    new_at = starts[1] if len(starts) > 1 else len(log_lines)
    for ln in log_lines[:new_at]:
        if "tagnav: stopped in" in ln and (t := _log_wall_s(ln)) is not None and t + w2b >= t_sig - 1.0:
            events.append(("old run: service stopped (its log)", t + w2b))
    events += [("harness: the old run exited", t_exit), ("harness: new run spawned", float(restart["spawned"]))]
    seen = set()
    for ln in log_lines[new_at:]:
        for key, name in RESTART_LOG_EVENTS:
            if key in ln and name not in seen and (t := _log_wall_s(ln)) is not None:
                seen.add(name)
                events.append((name, t + w2b))
    if len(after):
        first = after[np.argmin(after[:, 0])]
        events += [("new run: first estimate, its capture (usec)", float(first[0])),
                   ("new run: first estimate, its arrival", float(first[1]))]
    return sorted(events, key=lambda e: e[1])


def restart_table(res: dict) -> str:
    """The restart's timeline, each event with the time since the previous one and since the
    old run's last estimate was captured."""
    tl = (res.get("restart") or {}).get("timeline") or []
    if not tl:
        return ""
    t0 = next((t for name, t in tl if name.startswith("old run: last estimate, its capture")), tl[0][1])
    w = max(len(name) for name, _ in tl)
    out, prev = [], None
    for name, t in tl:
        step = "" if prev is None else f"+{1000 * (t - prev):6.0f} ms"
        out.append(f"    {name.ljust(w)}  {1000 * (t - t0):7.0f} ms  {step}")
        prev = t
    return "\n".join(out)


def truth_line(tr: dict | None) -> str:
    """Where the truth came from: the SITL's log (exact: ArduPilot's SIM2, PX4's
    ``vehicle_local_position_groundtruth``) or its MAVLink truth alone (SIM_STATE /
    HIL_STATE_QUATERNION, rebuilt from 1.1 cm steps, link/sitl_truth.py TruthTrack)."""
    px4 = bool(tr and tr.get("source"))
    exact, sent = (f"{tr['source']} of PX4's ULog", "HIL_STATE_QUATERNION") if px4 and tr else ("SIM2 of the SITL's log",
                                                                                               "SIM_STATE")
    if not tr or not tr.get("sim2_samples"):
        why = (tr or {}).get("error") or f"no {exact}"
        return f"{sent} rebuilt from its 1.1 cm steps ({why})"
    out = f"{exact}, exact ({tr['sim2_samples']} samples from {tr['exact_from']:.1f} s)"
    rb = tr.get("rebuilt_error")
    if rb:
        out += f" / {sent} rebuilt off by N/E/D RMSE " + "/".join(f"{x:.1f}" for x in rb["rmse_mm"]) + " mm"
    return out


def summary_table(res: dict) -> str:
    s = res.get("summary") or {}
    px4 = res.get("autopilot") == "PX4"
    ekf = "EKF2" if px4 else "EKF3"

    def f(key, fmt="{:.2f}"):
        v = s.get(key)
        return "n/a" if v is None else fmt.format(v)

    rows = [
        ("height source / order", f"{res['height_source']} / {res['order']}"
         + (f" / link {res['link_profile']}" if res.get("link_profile", "none") != "none" else "")
         + (f" / params {res['params']}" if res["params"] else "")
         + (f" / service {res['service_overrides']}" if res["service_overrides"] else "")),
        ("EKF2_EV_DELAY" if px4 else "VISO_DELAY_MS", str(res.get("ev_delay_ms" if px4 else "viso_delay_ms"))),
        *([("EKF2 dates TagNav's estimates before their arrival (p50)",
            f"{res['ev_dated_before_arrival_ms_p50']:.1f} ms (PX4's TIMESYNC converged)")]
          if px4 and res.get("ev_dated_before_arrival_ms_p50") is not None else []),
        *([("what EKF2 was given: its EV samples - truth, N / E / D RMSE",
            " / ".join(f"{x:.1f}" for x in res["ekf2_given"]["rmse_mm"])
            + " mm at the time PX4 dated them"
            + (f" (best fit {res['ekf2_given']['best_shift_ms']:+.0f} ms)"
               if res["ekf2_given"].get("best_shift_ms") is not None else ""))]
          if px4 and res.get("ekf2_given") else []),
        ("truth", truth_line(res.get("truth"))),
        *([("BARO_ALT_OFFSET (TagNav's height on the ground)", f"{res['baro_alt_offset_m']:.3f} m")]
          if res.get("baro_alt_offset_m") is not None else []),
        (f"{ekf} vs truth, horizontal RMSE / max", f"{f('ekf_h_rmse_cm')} / {f('ekf_h_max_cm')} cm"),
        (f"{ekf} vs truth, vertical RMSE / mean / max", f"{f('ekf_v_rmse_cm')} / {f('ekf_v_mean_cm', '{:+.2f}')} / "
                                                      f"{f('ekf_v_max_cm')} cm"),
        (f"{ekf} vs truth, worst 3-D", f"{f('ekf_3d_max_cm')} cm"),
        (f"on the ground: true down / {ekf} - truth / TagNav - truth",
         f"{f('true_ground_d_cm', '{:+.2f}')} / {f('ekf_ground_v_mean_cm', '{:+.2f}')} / "
         f"{f('tagnav_ground_v_mean_cm', '{:+.2f}')} cm (down +)"),
        (f"{ekf} / true down at the field-elevation reset", f"{f('ekf_d_at_field_elevation_cm', '{:+.2f}')} / "
                                                          f"{f('true_d_at_field_elevation_cm', '{:+.2f}')} cm"),
        ("GPS_GLOBAL_ORIGIN altitude echoed", f"{f('origin_reported_alt_m', '{:.3f}')} m"),
        ("flown vs commanded RMSE / max (at the same time)", f"{f('path_rmse_cm')} / {f('path_max_cm')} cm"),
        ("flown off the commanded path RMSE / max (cross-track)",
         f"{f('path_cross_rmse_cm')} / {f('path_cross_max_cm')} cm"),
        ("the vehicle behind its command (best fit)", f"{f('path_lag_ms', '{:.0f}')} ms"),
        ("TagNav vs truth, horizontal / vertical RMSE", f"{f('tagnav_h_rmse_mm')} / {f('tagnav_v_rmse_mm')} mm, "
                                                        f"max 3-D {f('tagnav_3d_max_mm', '{:.1f}')} mm"),
        ("TagNav within 3 sigma N / E / D (airborne)", " / ".join(f"{100 * x:.1f} %" for x in s.get("tagnav_within_3sigma", []))
         or "n/a"),
        ("TagNav sigma median N / E / D", " / ".join(f"{x:.1f}" for x in s.get("tagnav_sigma_median_mm", [])) + " mm"),
        ("TagNav estimates, rate, longest gap", f"{s.get('tagnav_estimates', 'n/a')}, {f('tagnav_rate_hz', '{:.1f}')} Hz, "
                                                f"{f('tagnav_gap_max_ms', '{:.0f}')} ms"),
        ("TagNav pitch / roll error vs true rate: corr, lag",
         " / ".join(f"{f(f'tagnav_{a}_rate_corr', '{:+.2f}')}, {f(f'tagnav_{a}_lag_ms', '{:+.1f}')} ms"
                    for a in ("pitch", "roll"))),
        ("TagNav pitch / roll mean error", f"{f('tagnav_pitch_mean_err_deg', '{:+.3f}')} / "
                                           f"{f('tagnav_roll_mean_err_deg', '{:+.3f}')} deg"),
        ("ATTITUDE pitch rate behind the truth (best shift)", f"{f('attitude_rate_lag_ms', '{:.0f}')} ms"),
        ("ATTITUDE rates - truth at that shift, RMS roll / pitch / yaw",
         " / ".join(f"{x:.2f}" for x in s["attitude_rates_rms_at_lag_deg_s"]) + " deg/s (filter.sigma_w_deg covers it)"
         if s.get("attitude_rates_rms_at_lag_deg_s") else "n/a"),
        ("SITL arrival lag beyond its 2 s least p50 / p95",
         " / ".join(f"{x:.1f}" for x in s.get("sitl_arrival_lag_ms_p50_p95", [])) + " ms"),
        ("TagNav usec - true capture of its frame (median)", f"{f('tagnav_usec_minus_capture_ms_median', '{:+.1f}')} ms"),
        ("TagNav valid at usec + (best-fit shift) / h RMSE there", f"{f('tagnav_valid_minus_usec_ms', '{:+.1f}')} ms / "
                                                                   f"{f('tagnav_h_rmse_at_valid_mm')} mm"),
        ("TagNav along-track error / speed (moving) / vertical mean", f"{f('tagnav_along_track_ms', '{:+.1f}')} ms / "
                                                            f"{f('tagnav_v_mean_mm', '{:+.1f}')} mm (down +)"),
        (f"{ekf} best-fit shift / h RMSE there", f"{f('ekf_valid_minus_time_ms', '{:+.1f}')} ms / "
                                               f"{f('ekf_h_rmse_at_shift_cm')} cm"),
        (f"{ekf} test ratios max (vel, pos h, pos v, yaw)",
         ", ".join(f"{v:.2f}" for k, v in list((s.get("ekf_test_ratio_max") or {}).items())[:4]) or "n/a"),
        (f"{ekf} alerts in STATUSTEXT", "; ".join(s.get("ekf_alerts") or []) or "none"),
        ("landed (disarmed)", str(res.get("landed"))),
        ("SITL clock rate / camera frames / render p50",
         f"{res.get('sitl_clock_rate') or float('nan'):.5f} x real time / {s.get('camera_frames', 'n/a')} / "
         f"{f('camera_render_ms_p50', '{:.0f}')} ms"),
    ]
    w = max(len(r[0]) for r in rows)
    return "\n".join(f"  {k.ljust(w)}  {v}" for k, v in rows)


def plot(res: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    se = res["series"]
    mk = res["marks"]
    ek = np.array(se["ekf"]).reshape(-1, 7)
    vi = np.array(se["vision"]).reshape(-1, 12)
    cm = np.array(se["commanded"]).reshape(-1, 4)
    tt, tp = np.array(se["truth_t"]), np.array(se["truth_p"]).reshape(-1, 3)
    t0 = mk.get("armed", tt[0] if len(tt) else 0.0)
    fig = plt.figure(figsize=(13, 7))
    ax = fig.add_subplot(1, 2, 1)
    sel = (tt >= t0) & (tt <= mk.get("end", tt[-1]))
    ax.plot(tp[sel, 1], tp[sel, 0], "k-", lw=1.2, label="truth")
    if len(cm):
        ax.plot(cm[:, 2], cm[:, 1], "C2--", lw=1, label="commanded")
    es = ek[(ek[:, 0] >= t0)]
    ekf = "EKF2" if res.get("autopilot") == "PX4" else "EKF3"
    ax.plot(es[:, 2], es[:, 1], "C1.", ms=1.5, label=f"{ekf} (LOCAL_POSITION_NED)")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_aspect("equal")
    ax.legend(fontsize=8)
    ax.set_title("top view (NED from the origin)")

    def err_of(ts, ps):
        out = []
        for t, p in zip(ts, ps):
            i = np.searchsorted(tt, t)
            if 0 < i < len(tt):
                a = (t - tt[i - 1]) / (tt[i] - tt[i - 1])
                out.append(p - ((1 - a) * tp[i - 1] + a * tp[i]))
            else:
                out.append((np.nan,) * 3)
        return np.array(out).reshape(-1, 3)

    e_err = err_of(es[:, 0], es[:, 1:4]) * 100
    vs = vi[vi[:, 0] >= t0]
    v_err = err_of(vs[:, 0], vs[:, 2:5]) * 100
    for k, name in enumerate("NED"):
        a = fig.add_subplot(4, 2, 2 * (k + 1))
        a.plot(es[:, 0] - t0, e_err[:, k], "C1", lw=0.8, label=f"{ekf} - truth")
        a.plot(vs[:, 0] - t0, v_err[:, k], "C0", lw=0.6, alpha=0.8, label="TagNav - truth")
        a.set_ylabel(f"{name} [cm]")
        lim = np.nanpercentile(np.abs(np.concatenate([e_err[:, k], v_err[:, k]])), 99.5) * 1.3 + 0.2
        a.set_ylim(-lim, lim)
        for key in ("pattern", "hold", "land", "restart"):
            if key in mk:
                a.axvline(mk[key] - t0, color="0.5", ls="--", lw=0.7)
        if "gap" in mk:
            a.axvspan(mk["gap"][0] - t0, mk["gap"][1] - t0, color="C4", alpha=0.2)
        if k == 0:
            a.legend(fontsize=7, loc="upper right")
            a.set_title("errors against the SITL's truth (dashed: pattern, hold, land)")
    st = np.array(se["status"]).reshape(-1, 7)
    a = fig.add_subplot(4, 2, 8)
    st = st[st[:, 0] >= t0]
    for k, name in enumerate(["vel", "pos h", "pos v", "yaw"]):
        a.plot(st[:, 0] - t0, st[:, 2 + k], lw=0.8, label=name)
    a.set_ylabel("test ratio")
    a.set_xlabel("time from arming [s]")
    a.legend(fontsize=7, ncol=4)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)

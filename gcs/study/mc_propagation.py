"""The propagation study of the Monte Carlo (``tagnav montecarlo --propagation``, docs/results.md):
one filter with each motion model of ``FilterConfig.propagation`` on a cell's truth, the twist
models on the paper's twist and on a GPS-denied autopilot's (its INS fed by the simulated IMU
and the estimates: :mod:`estimator.imusim`), the "imu" model on that IMU; its record, outputs,
table and markdown."""
from __future__ import annotations

import csv
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from estimator.stats import nees_band, rms_norm, within_k_sigma
from gcs.study.mc_cell import (CHUNK, DIVERGENCE_M, SCHEMA_PROPAGATION, CellSpec, _jsonable, _state_metrics, _truth,
                               mount_covariance)

# =========================================================================== propagation study
def autopilot_ins(opts, imu, T_ned_map, T_vi0, v_body0, cal_draw):
    """The GPS-denied autopilots of a batch (:class:`estimator.imusim.BatchIns`), set up as
    ``link.fakevehicle.ins.GpsDeniedIns`` sets itself up with options ``opts`` (``InsOptions``):
    at the truth of t = 0 (pose ``T_vi0``, body velocity ``v_body0``), accelerometer bias 0, gyro
    bias from the boot calibration (the IMU's true bias at t = 0 plus gyro_cal_sigma times
    ``cal_draw`` (B, 3), standard normal draws), its process noise. ``imu``: the :class:`estimator.imusim.SimulatedImu`
    it reads (its sample 0 is the starting one)."""
    from estimator.imusim import BatchIns

    n = opts.noise
    R_nm = np.asarray(T_ned_map, dtype=float)[:3, :3]
    C_iv = np.asarray(T_vi0, dtype=float)[:3, :3].T
    p0 = R_nm @ (-C_iv @ np.asarray(T_vi0, dtype=float)[:3, 3]) + np.asarray(T_ned_map, dtype=float)[:3, 3]
    C0 = R_nm @ C_iv
    b_g0 = imu.b_g[0] + opts.gyro_cal_sigma * np.asarray(cal_draw, dtype=float)
    P0 = np.diag(np.concatenate([
        [opts.init_pos_sigma_m ** 2] * 3, [opts.init_vel_sigma_m_s ** 2] * 3,
        [opts.init_att_sigma_rad ** 2] * 2, [opts.init_yaw_sigma_rad ** 2],
        [max(opts.bias_scale * n.accel_bias_sigma, 1e-3) ** 2] * 3, [max(opts.gyro_cal_sigma, 1e-6) ** 2] * 3]))
    Qc, Qs = np.zeros(15), np.zeros(15)
    for sl, std, dens in ((slice(3, 6), opts.acc_process_noise, n.accel_noise),
                          (slice(6, 9), opts.gyro_process_noise, n.gyro_noise)):
        if std is None:
            Qc[sl] = dens ** 2
        else:
            Qs[sl] = std ** 2
    Qc[9:12], Qc[12:15] = n.accel_bias_walk ** 2, n.gyro_bias_walk ** 2
    Qs[9:12], Qs[12:15] = opts.acc_bias_process_noise ** 2, opts.gyro_bias_process_noise ** 2
    return BatchIns(float(imu.t[0]), imu.acc[0], imu.gyro[0], p0, C0 @ np.asarray(v_body0, dtype=float), C0,
                    np.zeros(3), b_g0, P0, Qc, Qs, opts.min_pos_sigma_m, opts.min_yaw_sigma_rad, opts.gate_sigma,
                    opts.gate_reset_s)


class _Autopilot:
    """One twist run's GPS-denied autopilot: its INS and the next IMU sample it has not read."""

    def __init__(self, ins, imu):
        self.ins, self.imu, self.j = ins, imu, 1

    def advance_to(self, t: float) -> None:
        imu, ins = self.imu, self.ins
        while self.j < imu.t.size and imu.t[self.j] <= t + 1e-9:
            ins.step(imu.t[self.j], imu.acc[self.j], imu.gyro[self.j])
            self.j += 1


def run_propagation_cell(spec: CellSpec, progress=None) -> dict:
    """The propagation study's cell: the filter ``spec.filters[0]`` with each propagation model
    of ``spec.propagation`` on the same truth (tags, initial state, pixel noise; the twist models
    on each input of ``spec.twist_inputs``):

    - ``ideal``: the paper's twist, truth + white noise (the filter study's draws: the twist model
      gives the filter study's numbers);
    - ``gps-denied``: the velocity and rates of the autopilot's INS (:func:`autopilot_ins`, the
      fake vehicle's ``InsOptions``) reading the simulated IMU and fusing, after every frame, the
      pose this run's filter sends it (``estimator.outputs.pose_outputs``, NED position, yaw and
      their covariance): a closed loop per run;
    - ``imu``: the simulated IMU (:func:`estimator.imusim.simulate_imu` at ``spec.imu_rate_hz``,
      ICM-42688-P noise, turn-on biases ``spec.imu_bias_scale`` x the datasheet tolerances), the
      same samples the INS reads.

    Per iteration and run: position RMSE (m) and yaw RMSE (deg) over k = 1..K, the share of steps
    with all three position errors within 3 sigma, the average 6-dof NEES; per twist run also the
    RMS error of its velocity and rate input."""
    from estimator import lie
    from estimator.filter import FilterConfig, TagEKF
    from estimator.frames import map_to_ned
    from estimator.imu import ICM42688P
    from estimator.imusim import simulate_imu
    from estimator.outputs import pose_outputs
    from link.fakevehicle.ins import InsOptions
    from link.fakevehicle.scenario import tagmap_with_install

    t_start = time.perf_counter()
    tr = _truth(spec)
    sc, N, K, dt, n_sub, t = tr.sc, tr.N, tr.K, tr.dt, tr.n_sub, tr.t
    mode = spec.filters[0]
    runs = spec.runs
    T_ned_map = map_to_ned()          # the fake vehicle's
    R_nm, t_nm = T_ned_map[:3, :3], T_ned_map[:3, 3]
    imu = simulate_imu(sc.trajectory, tr.duration, spec.imu_rate_hz, N, tr.child(5), ICM42688P,
                       spec.imu_bias_scale)
    samples = imu.samples()
    opts = InsOptions(imu_rate_hz=spec.imu_rate_hz, noise=ICM42688P, bias_scale=spec.imu_bias_scale)
    cal = tr.child(6).standard_normal((N, 3))        # one boot calibration per vehicle, common to its runs
    sigma_f = sc.sigma_px if spec.sigma_px_assumed is None else float(spec.sigma_px_assumed)
    tagmap = tagmap_with_install(sc.tagmap, tr.inst if mode != "ekf" else None)
    Sigma_mount = mount_covariance(sc) if (spec.mount_consider and mode == "schmidt") else None
    Sigma_w = sc.Sigma_twist
    filters, pilots = {}, {}
    for label, model, inp in runs:
        # set only when given: estimator.filter is typed without Optional narrowing
        given: dict[str, Any] = {k: v for k, v in (("Sigma_mount", Sigma_mount),
                                                   ("imu", ICM42688P if model == "imu" else None)) if v is not None}
        cfg = FilterConfig(mode=mode, sigma_px=sigma_f, gating=spec.gating, nis=spec.gating,
                           consider=spec.schmidt_consider, propagation=model, R_ned_map=R_nm, **given)
        f = TagEKF(sc.camera, tagmap, sc.T_cv, cfg, batch=N)
        f.initialize(tr.T0, np.broadcast_to(sc.P0, (N, 6, 6)))
        if model == "imu":
            f.predict_imu(float(t[0]), samples)                # anchors the state's IMU time at frame 0
        filters[label] = f
        if inp == "gps-denied":
            v0, _ = sc.trajectory.twist(np.array([0.0]))
            pilots[label] = _Autopilot(autopilot_ins(opts, imu, T_ned_map, tr.T_true[0], np.asarray(v0)[0], cal), imu)
    p_est = {m: np.empty((K + 1, N, 3)) for m in filters}
    sig_p = {m: np.empty((K + 1, N, 3)) for m in filters}
    nees = {m: np.empty((K + 1, N)) for m in filters}
    yaw_err = {m: np.empty((K + 1, N)) for m in filters}
    twist_err = {m: np.zeros((N, 2)) for m, _, inp in runs if inp}      # summed squared v, w input errors
    T_buf = {m: np.empty((CHUNK, N, 4, 4)) for m in filters}
    P_buf = {m: np.empty((CHUNK, N, 6, 6)) for m in filters}
    C_true = np.swapaxes(tr.T_true[:, :3, :3], -1, -2)                 # C_iv

    def record(k0, k1):
        for m in filters:
            T_b, P_b = T_buf[m][:k1 - k0], P_buf[m][:k1 - k0]
            p_est[m][k0:k1], sig_p[m][k0:k1], nees[m][k0:k1] = _state_metrics(T_b, P_b, tr.T_true[k0:k1, None])
            # heading error: the rotation error's component about the map's vertical
            dR = C_true[k0:k1, None] @ T_b[..., :3, :3]                    # C_iv,true C_vi,est
            yaw_err[m][k0:k1] = lie.so3_log(dR, validate=False)[..., 2]

    for m, f in filters.items():
        T_buf[m][0], P_buf[m][0] = f.T_vi, f.P
    record(0, 1)
    truth = tr.corners()
    for k0 in range(1, K + 1, CHUNK):
        k1 = min(k0 + CHUNK, K + 1)
        corners, vis = truth.measure(k0, k1, sc.sigma_px, tr.rng_px)
        for k in range(k0, k1):
            for label, model, inp in runs:
                f = filters[label]
                if model == "imu":
                    f.predict_imu(float(t[k]), samples)
                else:
                    for s in range(n_sub):
                        if inp == "ideal":
                            v, w = tr.v_meas[k - 1, s], tr.w_meas[k - 1, s]
                        else:
                            pilots[label].advance_to(tr.t_mid[k - 1, s])
                            v, w = pilots[label].ins.body_twist()
                        twist_err[label][:, 0] += np.sum((v - tr.v_true[k - 1, s]) ** 2, axis=-1)
                        twist_err[label][:, 1] += np.sum((w - tr.w_true[k - 1, s]) ** 2, axis=-1)
                        f.predict(dt / n_sub, v, w, Sigma_w)
                f.update(tr.ids, corners[k - k0], vis[k - k0])
                if inp == "gps-denied":
                    ap = pilots[label]
                    ap.advance_to(float(t[k]))
                    out = pose_outputs(f.T_vi, f.P, R_nm, t_nm)
                    ap.ins.fuse_vision(out["position_ned"], out["rpy_ned"][:, 2], out["cov_xyz_rpy_ned"])
                T_buf[label][k - k0], P_buf[label][k - k0] = f.T_vi, f.P
        record(k0, k1)
        if progress is not None:
            progress((k1 - k0) * N * len(runs))

    out = {"spec": asdict(spec), "key": spec.key, "experiment": sc.name, "scenario": spec.scenario,
           "iterations": N, "steps": K, "rate_hz": sc.rate_hz, "duration_s": tr.duration, "filter": mode,
           "sigma_px_true": sc.sigma_px, "sigma_px_assumed": sigma_f, "gating": spec.gating,
           "imu_rate_hz": spec.imu_rate_hz, "imu_bias_scale": spec.imu_bias_scale,
           "imperfections": list(sc.imperfections), "runs": [list(r) for r in runs],
           "per_iteration": {}, "series": {}}
    for m, _model, inp in runs:
        err = p_est[m][1:] - tr.p_true[1:, None]                          # (K, N, 3)
        rmse = rms_norm(err, axis=0)
        rmse = np.where(np.isfinite(rmse), rmse, np.inf)
        yaw = np.degrees(np.sqrt(np.mean(yaw_err[m][1:] ** 2, axis=0)))
        within = within_k_sigma(err, sig_p[m][1:], 3.0, axis=0)
        d = {"rmse": rmse, "yaw_rmse_deg": np.where(np.isfinite(yaw), yaw, np.inf), "within_3sigma": within,
             "diverged": rmse > DIVERGENCE_M, "nees": np.mean(nees[m][1:], axis=0)}
        if inp:
            d["twist_v_rms"] = np.sqrt(twist_err[m][:, 0] / (K * n_sub))
            d["twist_w_rms_deg"] = np.degrees(np.sqrt(twist_err[m][:, 1] / (K * n_sub)))
        if inp == "gps-denied":
            d["ins_fused"] = pilots[m].ins.fused.copy()
            d["ins_gated"] = pilots[m].ins.gated.copy()
        out["per_iteration"][m] = d
        full = p_est[m] - tr.p_true[:, None]
        out["series"][m] = {"pos_err_rms": rms_norm(full, axis=1),
                            "sigma_rms": rms_norm(sig_p[m], axis=1),
                            "yaw_err_rms_deg": np.degrees(np.sqrt(np.mean(yaw_err[m] ** 2, axis=1))),
                            "nees_mean": nees[m].mean(axis=1)}
    out["time_axis"] = t
    out["elapsed_s"] = time.perf_counter() - t_start
    out["filter_steps"] = K * N * len(runs)
    return out


def _summary_stats(x) -> dict:
    x = np.asarray(x, dtype=float)
    fin = x[np.isfinite(x)]
    q1, med, q3 = np.percentile(x, [25, 50, 75])
    return {"median": float(med), "mean": float(x.mean()) if fin.size == x.size else None, "q1": float(q1),
            "q3": float(q3), "max": float(x.max()), "min": float(x.min())}


def propagation_record(res: dict, with_iterations: bool = True) -> dict:
    """One propagation cell for results.json: per run, RMSE / yaw / within-3-sigma / NEES
    statistics over the iterations (and the twist input's RMS error for the twist runs)."""
    rec = {k: res[k] for k in ("key", "experiment", "scenario", "iterations", "steps", "rate_hz", "duration_s",
                               "filter", "sigma_px_true", "sigma_px_assumed", "gating", "imu_rate_hz",
                               "imu_bias_scale", "imperfections", "runs", "elapsed_s", "filter_steps")}
    rec["seed"] = res["spec"]["seed"]
    rec["nees_band_95"] = list(nees_band(6, res["iterations"]))
    rec["summary"] = {}
    for m, d in res["per_iteration"].items():
        s = {"rmse": _summary_stats(d["rmse"]), "yaw_rmse_deg": _summary_stats(d["yaw_rmse_deg"]),
             "within_3sigma": float(np.mean(d["within_3sigma"])), "nees_mean": float(np.mean(d["nees"]))
             if np.all(np.isfinite(d["nees"])) else None, "diverged": int(np.sum(d["diverged"]))}
        if "twist_v_rms" in d:
            s["twist_v_rms"] = float(np.sqrt(np.mean(d["twist_v_rms"] ** 2)))
            s["twist_w_rms_deg"] = float(np.sqrt(np.mean(d["twist_w_rms_deg"] ** 2)))
        if "ins_fused" in d:
            s["ins_fused"], s["ins_gated"] = int(d["ins_fused"].sum()), int(d["ins_gated"].sum())
        rec["summary"][m] = s
    if with_iterations:
        names = ("rmse", "yaw_rmse_deg", "within_3sigma", "nees")
        rec["per_iteration"] = [{"index": n, **{m: {k: _jsonable(float(d[k][n])) for k in names}
                                                for m, d in res["per_iteration"].items()}}
                                for n in range(res["iterations"])]
    return rec


def write_series_and_figures(out: Path, results: list[dict], doc: dict, figures: bool, make: str) -> dict:
    """series.npz (every cell's time series, keyed cell|run|name) and, with ``figures``, the
    PNGs that ``gcs.study.figures.<make>(out)`` draws from the files written (their names go
    into ``doc``)."""
    series = {"time": results[0]["time_axis"]} if results else {}
    for r in results:
        for m, s in r["series"].items():
            for name, arr in s.items():
                series[f"{r['key']}|{m}|{name}"] = arr
    np.savez_compressed(out / "series.npz", **series)
    if figures:
        from gcs.study import figures as figs

        doc["figures"] = [str(p.name) for p in getattr(figs, make)(out)]
    return doc


def write_propagation_outputs(results: list[dict], out: Path, command: str, seed: int, figures: bool = True) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    doc = {"schema": SCHEMA_PROPAGATION, "command": command, "seed": seed, "divergence_threshold_m": DIVERGENCE_M,
           "rmse": "3D position RMSE over the steps k = 1..K (after the first update), metres",
           "yaw_rmse_deg": "RMS over k = 1..K of the heading error (rotation error about the map's vertical), deg",
           "within_3sigma": "share of the steps k = 1..K with all three map-frame position errors within 3 sigma",
           "nees": "6-dof pose NEES e^T P^-1 e, e = log(T_true T_est^-1), averaged over the steps k = 1..K",
           "cells": [propagation_record(r) for r in results]}
    (out / "results.json").write_text(json.dumps(doc, indent=1, allow_nan=False))
    with open(out / "results.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["experiment", "scenario", "iteration", "run", "model", "twist_input", "rmse_m", "yaw_rmse_deg",
                    "within_3sigma", "nees", "diverged"])
        for r in results:
            for label, model, inp in r["runs"]:
                d = r["per_iteration"][label]
                for n in range(r["iterations"]):
                    w.writerow([r["experiment"], r["scenario"], n, label, model, inp, f"{d['rmse'][n]:.6g}",
                                f"{d['yaw_rmse_deg'][n]:.6g}", f"{d['within_3sigma'][n]:.4f}", f"{d['nees'][n]:.6g}",
                                int(d["diverged"][n])])
    return write_series_and_figures(out, results, doc, figures, "make_propagation_figures")


def print_propagation_table(doc: dict, stream=sys.stdout) -> None:
    """Console table: per cell and run, median position RMSE (cm), median yaw RMSE (deg), share
    within 3 sigma, average NEES, divergences."""
    stream.write(f"{'cell':<18} {'run':<22} {'N':>4} {'RMSE med (cm)':>13} {'yaw med (deg)':>13} "
                 f"{'within 3s':>9} {'NEES':>8} {'div':>4}\n")
    for c in doc["cells"]:
        for label in (r[0] for r in c["runs"]):
            s = c["summary"][label]
            nees = f"{s['nees_mean']:8.3g}" if s["nees_mean"] is not None else f"{'-':>8}"
            stream.write(f"{c['key']:<18} {label:<22} {c['iterations']:>4} {100 * s['rmse']['median']:13.2f} "
                         f"{s['yaw_rmse_deg']['median']:13.3f} {100 * s['within_3sigma']:8.1f}% {nees} "
                         f"{s['diverged']:>4}\n")


def propagation_markdown(doc: dict) -> str:
    """The table of docs/results.md: one row per cell x run."""
    lines = ["| experiment | scenario | model | twist input | N | position RMSE median (cm) | mean (cm) | max (cm) "
             "| yaw RMSE median (deg) | within 3σ | NEES | twist input error v (cm/s) / ω (deg/s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in doc["cells"]:
        for label, model, inp in c["runs"]:
            s = c["summary"][label]
            r = s["rmse"]
            mean = f"{100 * r['mean']:.2f}" if r["mean"] is not None else "inf"
            nees = f"{s['nees_mean']:.3g}" if s["nees_mean"] is not None else "-"
            tw = (f"{100 * s['twist_v_rms']:.1f} / {s['twist_w_rms_deg']:.2f}" if "twist_v_rms" in s
                  else "(IMU)")
            lines.append(f"| {c['experiment']} | {c['scenario']} | {model} | {inp or '-'} | {c['iterations']} | "
                         f"{100 * r['median']:.2f} | {mean} | {100 * r['max']:.2f} | "
                         f"{s['yaw_rmse_deg']['median']:.3f} | {100 * s['within_3sigma']:.1f} % | {nees} | {tw} |")
    return "\n".join(lines) + "\n"

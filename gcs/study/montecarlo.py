"""The paper's Monte Carlo study (sections 6-7): TIE-EKF vs EKF (and, beyond the paper, the
consider / Schmidt TIE filter) on common random numbers.

``tagnav montecarlo --experiment SLS --scenario all-high --iterations 200 --seed 7 --out DIR``
runs one cell; ``tagnav montecarlo --paper --out DIR`` runs every experiment x scenario of
the paper plus the extreme case (12 x 200 + 400 iterations). Each cell runs all its
iterations as one batch through :class:`estimator.filter.TagEKF` (the filter the service runs),
once per filter of ``--filters`` (default ``ekf,tie,schmidt``): ``mode="ekf"`` (Sigma_tau = 0),
``mode="tie"`` (Sigma_tau = the scenario's true installation covariance) and ``mode="schmidt"``
(the same map as the TIE-EKF and, where the scenario has a camera-mount error, that error as a
consider state: :func:`mount_covariance`; docs/schmidt.md), all from the same initial state and on the
same twist inputs and corner measurements. The filter list is not part of the random stream:
``--filters ekf,tie`` gives the same EKF and TIE-EKF numbers as the default.

Per iteration: the tags' true poses are sampled once from eq. [16]; the vehicle flies the
scenario's trajectory (``link.fakevehicle.scenario``); the filters get noisy body twists
(motion model eqs. [8]-[9]) and noisy ideal-pixel corners of the visible tags (eqs. [10]-[12a]).

Outputs in DIR: ``results.json`` (schema in docs/design/results.md), ``results.csv`` (one row per
cell x iteration x filter), ``series.npz`` (per-step averages for the figures) and the
figures of :mod:`gcs.study.figures`. The same seed gives the same numbers, whatever the number
of worker processes: every cell draws from its own stream, keyed by (seed, experiment, scenario).

The propagation study (``--propagation twist,twist-bias,imu``, docs/results.md;
:func:`run_propagation_cell`) runs one filter with each model of ``FilterConfig.propagation`` on
the same truth, the twist models on the paper's twist and on a GPS-denied autopilot's (its INS
fed by the simulated IMU and the estimates: :mod:`estimator.imusim`), the "imu" model on that
IMU; it writes ``results.json`` (schema ``tagnav-montecarlo-propagation/1``), ``results.csv``,
``series.npz`` and its own figures.
"""
from __future__ import annotations

import csv
import json
import math
import os
import sys
import time
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from estimator import stats
from estimator.stats import nees_band, rms_norm, within_k_sigma

EXPERIMENTS = {"SLS": "sls", "3DC": "3dc", "SLL": "sll"}
PAPER_LEVELS = ("single-low", "single-high", "all-low", "all-high")
DIVERGENCE_M = 5.0          # the paper's divergence threshold on the position RMSE
#: Filters a cell can run, in table order: the plain EKF (Sigma_tau = 0), the TIE-EKF (eq. [19])
#: and, beyond the paper, the consider (Schmidt) TIE filter and the fully augmented filter
#: (it estimates the tag errors, for the audit) of docs/schmidt.md.
FILTERS = ("ekf", "tie", "schmidt", "augmented")
#: What runs unless --filters says otherwise (the table of docs/design/results.md).
DEFAULT_FILTERS = ("ekf", "tie", "schmidt")
FILTER_LABELS = {"ekf": "EKF", "tie": "TIE", "schmidt": "Schmidt", "augmented": "Augmented", "pnp": "PnP"}
SCHEMA = "tagnav-montecarlo/1"
SCHEMA_PROPAGATION = "tagnav-montecarlo-propagation/1"
#: Twist inputs of the propagation study: the paper's (truth + white noise) and a GPS-denied
#: autopilot's (its INS, fed by its IMU and the estimates it is sent: estimator.imusim.BatchIns).
TWIST_INPUTS = ("ideal", "gps-denied")
CHUNK = 100                 # steps of measurements simulated at once (fixed: part of the RNG stream layout)


# =========================================================================== cells
@dataclass(frozen=True)
class CellSpec:
    """One cell of the study: an experiment (scenario file) x installation-error level."""

    experiment: str                 # "SLS" | "3DC" | "SLL" or a scenario file path
    scenario: str                   # installation-error level: single-low ... extreme
    iterations: int = 200
    seed: int = 7
    duration: float | None = None   # override the scenario's duration (tests)
    gating: bool = False            # the paper's filters have no outlier gate
    sigma_px_assumed: float | None = None   # what the filters assume (default: the true sigma_px)
    pnp: bool = False               # also run the per-frame PnP baseline
    tag: str = ""                   # extra label (sweeps), part of the cell's identity
    filters: tuple = DEFAULT_FILTERS    # which filters run (not part of the random stream: same truth)
    mount_consider: bool = True     # Schmidt: the scenario's mount error as a consider state (if it has one)
    schmidt_consider: str = "corners"   # Schmidt: tag consider states (FilterConfig.consider)
    mount_draws: bool = False       # truth: a mount error per iteration from N(0, diag(error^2)), not the fixed one
    # the propagation study (run_propagation_cell): models of FilterConfig.propagation, empty = the filter study
    propagation: tuple = ()
    twist_inputs: tuple = TWIST_INPUTS  # what the twist models are fed: the paper's ideal twist, a GPS-denied INS's
    imu_rate_hz: float = 200.0      # simulated IMU (the "imu" model's input and the INS's)
    imu_bias_scale: float = 0.25    # turn-on biases / datasheet tolerances (the fake vehicle's InsOptions.bias_scale)

    def __post_init__(self):
        bad = [m for m in self.filters if m not in FILTERS]
        if bad or not self.filters or len(set(self.filters)) != len(self.filters):
            raise ValueError(f"cell {self.key}: filters must be distinct names out of {', '.join(FILTERS)}, "
                             f"got {', '.join(self.filters) or 'none'}")
        from estimator.filter import CONSIDER

        if self.schmidt_consider not in CONSIDER:
            raise ValueError(f"cell {self.key}: schmidt_consider must be one of {', '.join(CONSIDER)}, "
                             f"got {self.schmidt_consider!r}")
        # canonical order, so tables and CSV rows do not depend on how the user listed them
        object.__setattr__(self, "filters", tuple(m for m in FILTERS if m in self.filters))
        if self.propagation:
            from estimator.filter import PROPAGATIONS

            bad = [m for m in self.propagation if m not in PROPAGATIONS]
            if bad or len(set(self.propagation)) != len(self.propagation):
                raise ValueError(f"cell {self.key}: propagation must be distinct names out of "
                                 f"{', '.join(PROPAGATIONS)}, got {', '.join(self.propagation)}")
            bad = [m for m in self.twist_inputs if m not in TWIST_INPUTS]
            if bad or not self.twist_inputs or len(set(self.twist_inputs)) != len(self.twist_inputs):
                raise ValueError(f"cell {self.key}: twist inputs must be distinct names out of "
                                 f"{', '.join(TWIST_INPUTS)}, got {', '.join(self.twist_inputs) or 'none'}")
            if len(self.filters) != 1 or self.filters[0] == "augmented":
                raise ValueError(f"cell {self.key}: the propagation study runs one filter out of ekf, tie, schmidt, "
                                 f"got {', '.join(self.filters)}")
            if not (math.isfinite(self.imu_rate_hz) and self.imu_rate_hz > 0):
                raise ValueError(f"cell {self.key}: imu_rate_hz must be > 0, got {self.imu_rate_hz!r}")
            if not (math.isfinite(self.imu_bias_scale) and self.imu_bias_scale >= 0):
                raise ValueError(f"cell {self.key}: imu_bias_scale must be >= 0, got {self.imu_bias_scale!r}")
            object.__setattr__(self, "propagation", tuple(m for m in PROPAGATIONS if m in self.propagation))
            object.__setattr__(self, "twist_inputs", tuple(m for m in TWIST_INPUTS if m in self.twist_inputs))

    @property
    def runs(self) -> list[tuple[str, str, str]]:
        """(label, propagation model, twist input) of the propagation study, in table order: the
        twist models once per input, "imu" once (it reads no velocity)."""
        out = [(f"{m}/{i}", m, i) for i in self.twist_inputs for m in self.propagation if m != "imu"]
        return out + ([("imu", "imu", "")] if "imu" in self.propagation else [])

    @property
    def key(self) -> str:
        return f"{self.experiment}/{self.scenario}" + (f"/{self.tag}" if self.tag else "")


def paper_cells(seed: int = 7, iterations: int = 200, extreme_iterations: int = 400, **kw) -> list[CellSpec]:
    cells = [CellSpec(e, lv, iterations, seed, **kw) for e in EXPERIMENTS for lv in PAPER_LEVELS]
    cells.append(CellSpec("3DC", "extreme", extreme_iterations, seed, **kw))
    return cells


def sweep_cells(seed: int = 7, iterations: int = 200, values=(1.0, 3.0, 8.0), **kw) -> list[CellSpec]:
    """Beyond the paper: filters assuming sigma_px in ``values`` (truth stays 1 px)."""
    return [CellSpec(e, lv, iterations, seed, sigma_px_assumed=float(s), tag=f"sigma_px={s:g}", **kw)
            for e in EXPERIMENTS for lv in ("single-low", "all-high") for s in values]


def _stream(spec: CellSpec) -> np.random.SeedSequence:
    """Per-cell random stream: independent of the other cells and of the worker count. The
    assumed sigma_px is deliberately not part of the key: a sweep sees the same truth."""
    name = spec.experiment.upper() if spec.experiment.upper() in EXPERIMENTS else Path(spec.experiment).stem.upper()
    return np.random.SeedSequence(int(spec.seed), spawn_key=(zlib.crc32(name.encode()),
                                                            zlib.crc32(spec.scenario.encode())))


def _load(spec: CellSpec):
    from link.fakevehicle.scenario import load_scenario

    sc = load_scenario(EXPERIMENTS.get(spec.experiment.upper(), spec.experiment))
    if spec.scenario not in sc.install:
        raise ValueError(f"experiment {spec.experiment}: unknown scenario {spec.scenario!r}; "
                         f"{sc.path} defines {sorted(sc.install)}")
    return sc


# =========================================================================== one cell
def _position(T_vi: np.ndarray) -> np.ndarray:
    """r_iv (..., 3) of T_vi (..., 4, 4): -C_vi^T r_vi."""
    return -np.einsum("...ji,...j->...i", T_vi[..., :3, :3], T_vi[..., :3, 3])


def _pnp_positions(camera, T_cv, tagmap, ids, corners, vis) -> np.ndarray:
    """Per-frame PnP baseline: vehicle position from the visible tags of one frame alone
    (OpenCV SQPNP for several tags, IPPE for one; no filter, no motion model). NaN if no tag."""
    import cv2

    from estimator import lie

    T_vc = lie.se3_inverse(T_cv)
    obj_all = np.stack([tagmap[i].corners_map() for i in ids])             # (M, 4, 3)
    out = np.full(corners.shape[:-3] + (3,), np.nan)
    flat_c = corners.reshape(-1, len(ids), 4, 2)
    flat_v = vis.reshape(-1, len(ids))
    flat_o = out.reshape(-1, 3)
    for n in range(flat_c.shape[0]):
        m = flat_v[n]
        if not m.any():
            continue
        obj = obj_all[m].reshape(-1, 3)
        img = flat_c[n][m].reshape(-1, 2)
        flag = cv2.SOLVEPNP_IPPE if m.sum() == 1 else cv2.SOLVEPNP_SQPNP
        ok, rvec, tvec = cv2.solvePnP(obj, img, camera.K, None, flags=flag)
        if not ok:
            continue
        R_ci, _ = cv2.Rodrigues(rvec)
        T_vi = T_vc @ lie.make_transform(R_ci, tvec.ravel())
        flat_o[n] = _position(T_vi)
    return out


def _state_metrics(T_est, P, T_true):
    """Map-frame position (..., 3), its per-axis sigma (..., 3) and the 6-dof NEES (...) of
    filter states T_est (..., 4, 4), P (..., 6, 6) against T_true (broadcast). The NEES uses the
    filter's own left, vehicle-frame error T_true = exp(e^) T_est: e^T P^-1 e."""
    from estimator import lie

    C_iv = np.swapaxes(T_est[..., :3, :3], -1, -2)
    p = -(C_iv @ T_est[..., :3, 3:])[..., 0]
    cov_p = C_iv @ P[..., :3, :3] @ T_est[..., :3, :3]                    # map-frame position covariance
    sig = np.sqrt(np.clip(np.diagonal(cov_p, axis1=-2, axis2=-1), 0, None))
    T_true = np.broadcast_to(T_true, T_est.shape)
    e = lie.se3_log(T_true @ lie.se3_inverse(T_est, validate=False), validate=False)
    return p, sig, stats.nees(e, P)


class _TruthCorners:
    """Noisy ideal-pixel corners of every tag of every iteration along the true trajectory,
    eqs. [10]-[12a]; what :func:`link.fakevehicle.scenario.simulate_measurements` computes
    (same visibility rule, same random draws), with the per-iteration tag geometry computed
    once per cell and one matrix product per step instead of one per step x iteration x tag."""

    MIN_DEPTH = 0.1          # as simulate_measurements

    def __init__(self, camera, T_cv_true, T_true, T_tags, sizes):
        """``T_cv_true`` (4, 4), or (N, 4, 4): one mount per iteration."""
        from estimator.tagmap import tag_corners

        self.camera = camera
        N, M = T_tags.shape[:2]
        P = np.stack([tag_corners(s) for s in np.asarray(sizes, dtype=float)])          # (M, 4, 3)
        p_map = np.einsum("nmij,mcj->nmci", T_tags[..., :3, :3], P) + T_tags[..., None, :3, 3]
        self.shape = (N, M, 4)
        self.p_flat = p_map.reshape(-1, 3)                                               # (N M 4, 3)
        self.normal = T_tags[..., :3, 2]                                                 # tag z in the map
        self.t_tag = T_tags[..., :3, 3]
        T_cv_true = np.asarray(T_cv_true, dtype=float)
        self.per_iteration = T_cv_true.ndim == 3
        if self.per_iteration:
            # one mount per iteration: the map points of iteration n seen through mount n
            self.p_map = p_map.reshape(N, M * 4, 3)
            T_ci = T_cv_true[None] @ T_true[:, None]                                     # (K+1, N, 4, 4)
            self.R_ci, self.t_ci = T_ci[..., :3, :3], T_ci[..., :3, 3]
            self.c_i = -np.einsum("knji,knj->kni", self.R_ci, self.t_ci)                 # (K+1, N, 3)
            return
        T_ci = T_cv_true @ T_true                                                        # (K+1, 4, 4)
        self.R_ci, self.t_ci = T_ci[:, :3, :3], T_ci[:, :3, 3]
        self.c_i = -np.einsum("kji,kj->ki", self.R_ci, self.t_ci)                        # camera in the map

    def measure(self, k0: int, k1: int, sigma_px: float, rng: np.random.Generator):
        """corners (C, N, M, 4, 2) with N(0, sigma_px^2) noise and visible (C, N, M), steps k0..k1-1."""
        C = k1 - k0
        if self.per_iteration:
            p_c = (self.p_map[None] @ np.swapaxes(self.R_ci[k0:k1], -1, -2) + self.t_ci[k0:k1, :, None]).reshape(
                (C,) + self.shape + (3,))
            c_i = self.c_i[k0:k1, :, None]                                               # (C, N, 1, 3)
        else:
            p_c = (self.p_flat @ np.swapaxes(self.R_ci[k0:k1], -1, -2) + self.t_ci[k0:k1, None]).reshape(
                (C,) + self.shape + (3,))
            c_i = self.c_i[k0:k1, None, None]
        Z = p_c[..., 2]
        front = Z > self.MIN_DEPTH
        iz = 1.0 / np.where(front, Z, 1.0)
        x, y = p_c[..., 0] * iz, p_c[..., 1] * iz
        K = self.camera.K
        uv = np.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]], axis=-1)
        # camera on the printed side: the tag's normal points toward the camera centre
        facing = np.einsum("nmi,cnmi->cnm", self.normal, c_i - self.t_tag) > 0.0
        visible = np.all(front & self.camera.in_image(uv), axis=-1) & facing
        uv += sigma_px * rng.standard_normal(uv.shape)
        return np.where(visible[..., None, None], uv, 0.0), visible


def mount_covariance(sc) -> np.ndarray | None:
    """Sigma_mount the Schmidt filter is given for scenario ``sc``: diag(mount_error^2), or None
    when the scenario has no mount error. The scenario's mount error is one fixed vector (the
    same in every iteration, not sampled), so this is a 1-sigma equal to the actual error per
    axis, not the distribution it was drawn from (docs/design/results.md)."""
    e = np.asarray(sc.mount_error, dtype=float)
    return np.diag(e * e) if np.any(e != 0) else None


def draw_mounts(sc, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` true mounts exp(e^) T_cv (n, 4, 4), e ~ N(0, :func:`mount_covariance`): the truth of
    ``--mount-draws``, where the mount error is drawn per iteration from the distribution the
    Schmidt filter is told, so the NEES band applies to it (a fixed error shared by all
    iterations is one draw the average cannot average out). No mount error: n nominal mounts."""
    from estimator import lie

    sigma = np.abs(np.asarray(sc.mount_error, dtype=float))      # mount_covariance = diag(sigma^2)
    e = rng.standard_normal((n, 6)) * sigma if np.any(sigma != 0) else np.zeros((n, 6))
    return lie.se3_exp(e) @ sc.T_cv


@dataclass
class _Truth:
    """What every filter of a cell shares (common random numbers): the tags' true poses
    (eq. [16]), the trajectory, the noisy twists of the ideal input, the initial state, the
    pixel-noise stream, and the streams of the IMU and the autopilot's INS. Child streams of
    :func:`_stream`: 0 tags, 1 initial state, 2 twist noise, 3 pixel noise, 4 mount draws,
    5 IMU, 6 INS (each used only by what needs it, so a run without them has the same numbers)."""

    spec: CellSpec
    sc: object
    inst: object
    N: int
    K: int
    dt: float
    n_sub: int
    duration: float
    t: np.ndarray
    t_mid: np.ndarray
    ids: list
    sizes: np.ndarray
    T_tags: np.ndarray
    T_true: np.ndarray
    p_true: np.ndarray
    v_true: np.ndarray
    w_true: np.ndarray
    v_meas: np.ndarray
    w_meas: np.ndarray
    T0: np.ndarray
    rng_px: np.random.Generator

    def child(self, i: int) -> np.random.Generator:
        return np.random.default_rng(_stream(self.spec).spawn(7)[i])

    def corners(self) -> "_TruthCorners":
        T_cv_true = draw_mounts(self.sc, self.N, self.child(4)) if self.spec.mount_draws else self.sc.T_cv_true
        return _TruthCorners(self.sc.camera, T_cv_true, self.T_true, self.T_tags, self.sizes)


def _truth(spec: CellSpec) -> _Truth:
    from estimator import lie
    from link.fakevehicle.scenario import sample_tag_poses

    sc = _load(spec)
    inst = sc.install[spec.scenario]
    N = int(spec.iterations)
    if N < 1:
        raise ValueError(f"cell {spec.key}: iterations must be >= 1, got {N}")
    duration = sc.duration if spec.duration is None else float(spec.duration)
    K = int(round(duration * sc.rate_hz))
    dt = 1.0 / sc.rate_hz
    n_sub = sc.twist_rate_hz / sc.rate_hz
    if abs(n_sub - round(n_sub)) > 1e-9 or n_sub < 1:
        raise ValueError(f"{sc.path}: twist_rate_hz must be an integer multiple of rate_hz for the Monte Carlo")
    n_sub = int(round(n_sub))
    t = np.arange(K + 1) * dt
    rng_tags, rng_init, rng_twist, rng_px = (np.random.default_rng(s) for s in _stream(spec).spawn(4))
    ids = sc.tagmap.ids
    T_bar, _, sizes = sc.tagmap.arrays(ids)
    T_tags = np.broadcast_to(T_bar, (N,) + T_bar.shape).copy()              # (N, M, 4, 4)
    cols = [ids.index(i) for i in inst.ids]
    T_tags[:, cols] = sample_tag_poses(sc.tagmap, inst.ids, inst.Sigma, rng_tags, N)   # eq. [16]
    T_true = sc.trajectory.pose(t)                                          # (K+1, 4, 4)
    p_true = _position(T_true)
    t_mid = t[:-1, None] + (np.arange(n_sub) + 0.5) * (dt / n_sub)           # (K, n_sub)
    v_true, w_true = sc.trajectory.twist(t_mid)
    noise = rng_twist.standard_normal((K, n_sub, N, 6))
    v_meas = v_true[:, :, None] + sc.sigma_v * noise[..., :3]
    w_meas = w_true[:, :, None] + sc.sigma_w * noise[..., 3:]
    w0, V0 = np.linalg.eigh(sc.P0)
    delta0 = rng_init.standard_normal((N, 6)) @ (V0 * np.sqrt(np.clip(w0, 0, None))).T
    T0 = lie.se3_exp(delta0) @ T_true[0]                                    # same start for every filter
    return _Truth(spec, sc, inst, N, K, dt, n_sub, duration, t, t_mid, ids, sizes, T_tags, T_true, p_true,
                  np.asarray(v_true), np.asarray(w_true), v_meas, w_meas, T0, rng_px)


def run_cell(spec: CellSpec, progress=None) -> dict:
    """Run one cell; returns per-iteration metrics and per-step series (see docs/design/results.md).

    ``progress(n_steps)`` is called as filter steps complete (for the progress bar).
    """
    from estimator.filter import FilterConfig, TagEKF
    from link.fakevehicle.scenario import tagmap_with_install

    if spec.propagation:
        return run_propagation_cell(spec, progress)
    t_start = time.perf_counter()
    tr = _truth(spec)
    sc, inst, N, K, dt, n_sub, t = tr.sc, tr.inst, tr.N, tr.K, tr.dt, tr.n_sub, tr.t
    duration, ids, T_true, p_true = tr.duration, tr.ids, tr.T_true, tr.p_true
    v_meas, w_meas, T0, rng_px = tr.v_meas, tr.w_meas, tr.T0, tr.rng_px

    # ---- filters: the Schmidt filter gets the TIE-EKF's map (same Sigma_tau), the EKF Sigma_tau = 0
    sigma_f = sc.sigma_px if spec.sigma_px_assumed is None else float(spec.sigma_px_assumed)
    tie_map = tagmap_with_install(sc.tagmap, inst)
    maps = {"tie": tie_map, "schmidt": tie_map, "augmented": tie_map, "ekf": tagmap_with_install(sc.tagmap, None)}
    Sigma_mount = mount_covariance(sc) if spec.mount_consider else None
    filters = {}
    for mode in spec.filters:
        # the per-tag NIS is only needed for the gate
        cfg = FilterConfig(mode=mode, sigma_px=sigma_f, gating=spec.gating, nis=spec.gating,
                           Sigma_mount=Sigma_mount if mode == "schmidt" else None,
                           consider=spec.schmidt_consider)
        f = TagEKF(sc.camera, maps[mode], sc.T_cv, cfg, batch=N)
        f.initialize(T0, np.broadcast_to(sc.P0, (N, 6, 6)))
        filters[mode] = f
    Sigma_w = sc.Sigma_twist
    p_est = {m: np.empty((K + 1, N, 3)) for m in filters}
    sig_p = {m: np.empty((K + 1, N, 3)) for m in filters}
    nees = {m: np.empty((K + 1, N)) for m in filters}
    n_used = {m: 0 for m in filters}
    n_gated = {m: 0 for m in filters}
    # per-chunk buffers of the filters' states; metrics are computed once per chunk, vectorised
    T_buf = {m: np.empty((CHUNK, N, 4, 4)) for m in filters}
    P_buf = {m: np.empty((CHUNK, N, 6, 6)) for m in filters}

    def record(k0, k1):
        for m in filters:
            p_est[m][k0:k1], sig_p[m][k0:k1], nees[m][k0:k1] = _state_metrics(
                T_buf[m][:k1 - k0], P_buf[m][:k1 - k0], T_true[k0:k1, None])

    for m, f in filters.items():
        T_buf[m][0], P_buf[m][0] = f.T_vi, f.P
    record(0, 1)
    # the 5th child stream exists only for --mount-draws: the default run's numbers are unchanged
    truth = tr.corners()
    pnp = np.full((K + 1, N, 3), np.nan) if spec.pnp else None
    for k0 in range(1, K + 1, CHUNK):
        k1 = min(k0 + CHUNK, K + 1)
        corners, vis = truth.measure(k0, k1, sc.sigma_px, rng_px)            # (C, N, M, 4, 2), (C, N, M)
        if pnp is not None:
            pnp[k0:k1] = _pnp_positions(sc.camera, sc.T_cv, sc.tagmap, ids, corners, vis)
        for k in range(k0, k1):
            for m, f in filters.items():
                for s in range(n_sub):
                    f.predict(dt / n_sub, v_meas[k - 1, s], w_meas[k - 1, s], Sigma_w)
                res = f.update(ids, corners[k - k0], vis[k - k0])
                n_used[m] += int(np.count_nonzero(res.used))
                n_gated[m] += int(np.count_nonzero(res.gated))
                T_buf[m][k - k0], P_buf[m][k - k0] = f.T_vi, f.P
        record(k0, k1)
        if progress is not None:
            progress((k1 - k0) * N * len(filters))

    # ---- metrics: RMSE over the steps after the first update (k = 1..K)
    out = {"spec": asdict(spec), "key": spec.key, "experiment": sc.name, "scenario": spec.scenario,
           "iterations": N, "steps": K, "rate_hz": sc.rate_hz, "duration_s": duration,
           "sigma_px_true": sc.sigma_px, "sigma_px_assumed": sigma_f, "gating": spec.gating,
           "imperfections": list(sc.imperfections), "per_iteration": {}, "series": {},
           "schmidt_mount_sigma": (np.sqrt(np.diag(Sigma_mount)).tolist()
                                   if Sigma_mount is not None and "schmidt" in filters else None)}
    for m in filters:
        err = p_est[m][1:] - p_true[1:, None]                                # (K, N, 3)
        rmse = rms_norm(err, axis=0)
        rmse = np.where(np.isfinite(rmse), rmse, np.inf)
        out["per_iteration"][m] = {"rmse": rmse, "diverged": rmse > DIVERGENCE_M,
                                   "nees": np.mean(nees[m][1:], axis=0)}
        full_err = p_est[m] - p_true[:, None]
        out["series"][m] = {"nees_mean": nees[m].mean(axis=1), "err_mean": full_err.mean(axis=1),
                            "err_std": full_err.std(axis=1), "sigma_rms": np.sqrt((sig_p[m] ** 2).mean(axis=1))}
        out[f"used_{m}"] = n_used[m]
        out[f"gated_{m}"] = n_gated[m]
    if pnp is not None:
        err = pnp[1:] - p_true[1:, None]
        ok = np.isfinite(err[..., 0])
        se = np.where(ok, np.sum(np.where(ok[..., None], err, 0.0) ** 2, axis=-1), 0.0)
        rmse = np.sqrt(se.sum(0) / np.maximum(ok.sum(0), 1))
        out["per_iteration"]["pnp"] = {"rmse": rmse, "diverged": rmse > DIVERGENCE_M,
                                       "nees": np.full(N, np.nan), "frames_without_tag": int((~ok).sum())}
    out["time_axis"] = t
    out["elapsed_s"] = time.perf_counter() - t_start
    out["filter_steps"] = K * N * len(filters)
    return out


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
        cfg = FilterConfig(mode=mode, sigma_px=sigma_f, gating=spec.gating, nis=spec.gating, Sigma_mount=Sigma_mount,
                           consider=spec.schmidt_consider, propagation=model, R_ned_map=R_nm,
                           imu=ICM42688P if model == "imu" else None)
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


def _write_series_and_figures(out: Path, results: list[dict], doc: dict, figures: bool, make: str) -> dict:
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
    return _write_series_and_figures(out, results, doc, figures, "make_propagation_figures")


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


# =========================================================================== statistics
def summarize(rmse: np.ndarray, diverged: np.ndarray, nees: np.ndarray) -> dict:
    r = np.asarray(rmse, dtype=float)
    q1, med, q3 = np.percentile(r, [25, 50, 75])
    finite_nees = nees[np.isfinite(nees)]
    return {"median": float(med), "max": float(r.max()), "min": float(r.min()), "q1": float(q1), "q3": float(q3),
            "iqr": float(q3 - q1), "mean": float(r.mean()), "diverged": int(np.sum(diverged)),
            "diverged_pct": 100.0 * float(np.mean(diverged)),
            "nees_mean": float(finite_nees.mean()) if finite_nees.size else None,
            "nees_median": float(np.median(finite_nees)) if finite_nees.size else None}


def improvement_pct(ref: dict, new: dict) -> dict:
    """100 (ref - new) / ref for the median, max, IQR and mean RMSE: > 0 means ``new`` is better
    (ref = EKF, new = TIE-EKF in the paper's comparison; ref = TIE-EKF, new = Schmidt beyond it)."""
    return {k: (100.0 * (ref[k] - new[k]) / ref[k] if ref[k] > 0 else 0.0) for k in ("median", "max", "iqr", "mean")}


def _jsonable(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def cell_record(res: dict, with_iterations: bool = True) -> dict:
    filters = list(res["per_iteration"])
    rec = {k: res[k] for k in ("key", "experiment", "scenario", "iterations", "steps", "rate_hz", "duration_s",
                               "sigma_px_true", "sigma_px_assumed", "gating", "imperfections", "elapsed_s",
                               "filter_steps", "schmidt_mount_sigma")}
    rec["seed"] = res["spec"]["seed"]
    rec["tag"] = res["spec"]["tag"]
    rec["summary"] = {m: summarize(res["per_iteration"][m]["rmse"], res["per_iteration"][m]["diverged"],
                                   res["per_iteration"][m]["nees"]) for m in filters}
    rec["filters"] = [m for m in filters if m in FILTERS]
    sm = rec["summary"]
    # improvement_pct: TIE-EKF over EKF (the paper's); improvement_schmidt_pct: Schmidt over TIE-EKF
    rec["improvement_pct"] = improvement_pct(sm["ekf"], sm["tie"]) if "ekf" in sm and "tie" in sm else None
    rec["improvement_schmidt_pct"] = (improvement_pct(sm["tie"], sm["schmidt"])
                                      if "tie" in sm and "schmidt" in sm else None)
    rec["nees_band_95"] = list(nees_band(6, res["iterations"]))
    rec["updates"] = {m: {"tags_used": res.get(f"used_{m}", 0), "tags_gated": res.get(f"gated_{m}", 0)}
                      for m in rec["filters"]}
    if with_iterations:
        its = []
        for n in range(res["iterations"]):
            its.append({"index": n, **{m: {"rmse": _jsonable(float(res["per_iteration"][m]["rmse"][n])),
                                           "diverged": bool(res["per_iteration"][m]["diverged"][n]),
                                           "nees": _jsonable(float(res["per_iteration"][m]["nees"][n]))}
                                       for m in filters}})
        rec["per_iteration"] = its
    return rec


# =========================================================================== running
class Progress:
    """A plain stderr progress bar (filter steps done / total, rate, ETA)."""

    def __init__(self, total: int, enabled: bool = True, stream=sys.stderr):
        self.total, self.done, self.enabled, self.stream = max(int(total), 1), 0, enabled, stream
        self.t0 = time.perf_counter()
        self._last = -1.0

    def __call__(self, n: int) -> None:
        self.done += int(n)
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self._last < 0.5 and self.done < self.total:
            return
        self._last = now
        frac = min(self.done / self.total, 1.0)
        el = now - self.t0
        rate = self.done / el if el > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        bar = "#" * int(30 * frac)
        self.stream.write(f"\rmontecarlo [{bar:<30}] {100 * frac:5.1f}%  {rate / 1e3:7.1f} k filter-steps/s  "
                          f"elapsed {el:5.0f} s  eta {eta:5.0f} s")
        if self.done >= self.total:
            self.stream.write("\n")
        self.stream.flush()


_QUEUE = None


def _init_worker(q):
    global _QUEUE
    _QUEUE = q


def _worker(spec: CellSpec) -> dict:
    return run_cell(spec, progress=(lambda n: _QUEUE.put(n)) if _QUEUE is not None else None)


def _cell_work(spec: CellSpec) -> int:
    sc = _load(spec)
    duration = sc.duration if spec.duration is None else spec.duration
    return int(round(duration * sc.rate_hz)) * spec.iterations * (len(spec.runs) if spec.propagation
                                                                  else len(spec.filters))


def run_cells(cells: list[CellSpec], workers: int = 1, show_progress: bool = True) -> list[dict]:
    """Run cells (in parallel processes when ``workers`` > 1); results in the order of ``cells``."""
    for c in cells:
        _load(c)                       # fail fast on a bad experiment / scenario name
    prog = Progress(sum(_cell_work(c) for c in cells), enabled=show_progress)
    if workers <= 1 or len(cells) == 1:
        return [run_cell(c, progress=prog) for c in cells]
    import multiprocessing as mp
    import queue as _q
    from concurrent.futures import ProcessPoolExecutor, wait, FIRST_COMPLETED

    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    q = ctx.Queue()
    order = sorted(range(len(cells)), key=lambda i: -_cell_work(cells[i]))   # biggest first balances the load
    results: dict[int, dict] = {}
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker, initargs=(q,)) as ex:
        futs = {ex.submit(_worker, cells[i]): i for i in order}
        pending = set(futs)
        while pending:
            done, pending = wait(pending, timeout=0.3, return_when=FIRST_COMPLETED)
            while True:
                try:
                    prog(q.get_nowait())
                except _q.Empty:
                    break
            for fu in done:
                results[futs[fu]] = fu.result()
    return [results[i] for i in range(len(cells))]


def write_outputs(results: list[dict], out: Path, command: str, seed: int, figures: bool = True) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    doc = {"schema": SCHEMA, "command": command, "seed": seed, "divergence_threshold_m": DIVERGENCE_M,
           "rmse": "3D position RMSE over the steps k = 1..K (after the first update), metres",
           "nees": "6-dof pose NEES e^T P^-1 e, e = log(T_true T_est^-1) (vehicle-frame left error), "
                   "averaged over the steps k = 1..K",
           "improvement_pct": "100 (EKF - TIE) / EKF",
           "improvement_schmidt_pct": "100 (TIE - Schmidt) / TIE",
           "cells": [cell_record(r) for r in results]}
    (out / "results.json").write_text(json.dumps(doc, indent=1, allow_nan=False))
    with open(out / "results.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["experiment", "scenario", "tag", "iteration", "filter", "rmse_m", "diverged", "nees"])
        for r in results:
            for m, d in r["per_iteration"].items():
                for n in range(r["iterations"]):
                    w.writerow([r["experiment"], r["scenario"], r["spec"]["tag"], n, m, f"{d['rmse'][n]:.6g}",
                                int(d["diverged"][n]), f"{d['nees'][n]:.6g}"])
    return _write_series_and_figures(out, results, doc, figures, "make_figures")


def print_table(doc: dict, stream=sys.stdout) -> None:
    """Console table: med/max/IQR RMSE (m) per filter, improvements, divergences."""
    filters = [m for m in FILTERS if any(m in c["summary"] for c in doc["cells"])]
    head = f"{'cell':<34} {'N':>4}"
    for m in filters:
        head += f"  {FILTER_LABELS[m] + ' med/max/IQR (m)':>24}"
    head += f"  {'TIE/EKF %':>9}  {'Sch/TIE %':>9}  {'diverged':>10}\n"
    stream.write(head)
    for c in doc["cells"]:
        row = f"{c['key']:<34} {c['iterations']:>4}"
        for m in filters:
            e = c["summary"].get(m)
            row += (f"  {e['median']:7.3f} {e['max']:7.3f} {e['iqr']:7.3f} " if e else f"  {'-':>24}")
        i, j = c.get("improvement_pct"), c.get("improvement_schmidt_pct")
        row += f"  {i['median'] if i else float('nan'):9.1f}  {j['median'] if j else float('nan'):9.1f}"
        row += "  " + "/".join(str(c["summary"][m]["diverged"]) for m in filters if m in c["summary"]) + "\n"
        stream.write(row)


# =========================================================================== CLI
def configure(parser) -> None:
    parser.add_argument("--paper", action="store_true",
                        help="every experiment x scenario of the paper plus the extreme case (12 x 200 + 400 iterations)")
    parser.add_argument("--experiment", default="SLS", help="SLS, 3DC, SLL (comma-separated), 'all', or a scenario file")
    parser.add_argument("--scenario", default="all-high",
                        help="installation-error level(s): single-low, single-high, all-low, all-high, extreme "
                             "(comma-separated) or 'all' (the paper's four)")
    parser.add_argument("--iterations", type=int, default=200, help="Monte Carlo iterations per cell")
    parser.add_argument("--extreme-iterations", type=int, default=400, help="iterations of the extreme case (--paper)")
    parser.add_argument("--seed", type=int, default=7, help="random seed (same seed, same numbers)")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--duration", type=float, default=None, help="override the trajectories' duration (s)")
    parser.add_argument("--gating", action="store_true", help="enable the filters' chi-square gate (off in the paper)")
    parser.add_argument("--sigma-px-assumed", type=float, default=None,
                        help="pixel noise the filters assume (default: the true 1 px)")
    parser.add_argument("--sweep", action="store_true",
                        help="beyond the paper: also run single-low and all-high with filters assuming sigma_px = 1, 3, 8")
    parser.add_argument("--pnp", action="store_true", help="beyond the paper: also run the per-frame PnP baseline")
    parser.add_argument("--filters", default=None,
                        help="filters to run, comma-separated out of ekf, tie, schmidt, augmented, or 'all' "
                             "(default ekf,tie,schmidt; 'ekf,tie' is the paper's pair; with --propagation one "
                             "filter, default tie)")
    parser.add_argument("--propagation", default=None,
                        help="the propagation study: models out of twist, twist-bias, imu (comma-separated, or "
                             "'all') on the same truth, the twist models on each --twist-input (docs/results.md)")
    parser.add_argument("--twist-input", default=",".join(TWIST_INPUTS),
                        help="with --propagation: what the twist models are fed, ideal (truth + white noise, the "
                             "paper's) and/or gps-denied (the velocity of an INS fed the estimates; default both)")
    parser.add_argument("--imu-rate", type=float, default=200.0, help="with --propagation: simulated IMU rate (Hz)")
    parser.add_argument("--imu-bias-scale", type=float, default=0.25,
                        help="with --propagation: IMU turn-on biases as a multiple of the datasheet tolerances "
                             "(0.5 deg/s, 20 mg; default 0.25 as the fake vehicle's, 1 is the raw sensor)")
    parser.add_argument("--no-mount-consider", action="store_true",
                        help="Schmidt filter without the camera-mount consider state (by default it gets "
                             "Sigma_mount = diag(mount_error^2) where the scenario has a mount error)")
    parser.add_argument("--mount-draws", action="store_true",
                        help="truth: a camera-mount error per iteration from N(0, diag(mount_error^2)) (the "
                             "Schmidt filter's Sigma_mount unless --no-mount-consider) instead of the scenario's "
                             "one fixed error (docs/design/results.md)")
    parser.add_argument("--schmidt-consider", choices=("corners", "pose"), default="corners",
                        help="Schmidt filter's tag consider states: the corners' displacements with the moments "
                             "of the exact map (default) or eps_tau to first order (docs/schmidt.md)")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="worker processes")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _split(s: str, all_values) -> list[str]:
    items = [x.strip() for x in s.split(",") if x.strip()]
    return list(all_values) if items == ["all"] else items


def run(args) -> int:
    from estimator.filter import PROPAGATIONS

    propagation = tuple(_split(args.propagation, PROPAGATIONS)) if args.propagation is not None else ()
    default_filters = ("tie",) if propagation else DEFAULT_FILTERS
    try:
        filters = tuple(_split(args.filters, FILTERS)) if args.filters is not None else default_filters
        kw = dict(duration=args.duration, gating=args.gating, sigma_px_assumed=args.sigma_px_assumed, pnp=args.pnp,
                  filters=filters, mount_consider=not args.no_mount_consider,
                  schmidt_consider=args.schmidt_consider, mount_draws=args.mount_draws)
        CellSpec("SLS", "all-high", filters=filters)          # validates the filter names
    except ValueError as exc:
        print(f"tagnav: error: --filters: {exc}", file=sys.stderr)
        return 2
    if args.propagation is not None:
        return _run_propagation(args, propagation, kw)
    if args.paper:
        cells = paper_cells(args.seed, args.iterations, args.extreme_iterations, **kw)
    else:
        cells = [CellSpec(e, lv, args.iterations, args.seed, **kw)
                 for e in _split(args.experiment, EXPERIMENTS) for lv in _split(args.scenario, PAPER_LEVELS)]
    if args.sweep:
        skw = dict(kw, sigma_px_assumed=None)
        cells += sweep_cells(args.seed, args.iterations, **{k: v for k, v in skw.items() if k != "sigma_px_assumed"})
    try:
        t0 = time.perf_counter()
        results = run_cells(cells, workers=args.workers, show_progress=not args.quiet)
        elapsed = time.perf_counter() - t0
    except (ValueError, KeyError) as exc:
        print(f"tagnav: error: {exc}", file=sys.stderr)
        return 2
    command = "tagnav montecarlo " + " ".join(sys.argv[2:] if len(sys.argv) > 2 and sys.argv[1] == "montecarlo"
                                              else sys.argv[1:])
    doc = write_outputs(results, Path(args.out), command, args.seed, figures=not args.no_figures)
    print_table(doc)
    steps = sum(r["filter_steps"] for r in results)
    print(f"{len(cells)} cells, {steps} filter steps in {elapsed:.1f} s ({steps / elapsed / 1e3:.0f} k steps/s); "
          f"results in {args.out}")
    return 0


def _command() -> str:
    return "tagnav montecarlo " + " ".join(sys.argv[2:] if len(sys.argv) > 2 and sys.argv[1] == "montecarlo"
                                           else sys.argv[1:])


def _run_propagation(args, propagation: tuple, kw: dict) -> int:
    if args.paper or args.sweep or args.pnp:
        print("tagnav: error: --propagation: not with --paper, --sweep or --pnp", file=sys.stderr)
        return 2
    if not propagation:
        print("tagnav: error: --propagation: expected models out of twist, twist-bias, imu", file=sys.stderr)
        return 2
    kw = dict(kw, pnp=False, propagation=propagation, twist_inputs=tuple(_split(args.twist_input, TWIST_INPUTS)),
              imu_rate_hz=float(args.imu_rate), imu_bias_scale=float(args.imu_bias_scale))
    try:
        cells = [CellSpec(e, lv, args.iterations, args.seed, **kw)
                 for e in _split(args.experiment, EXPERIMENTS) for lv in _split(args.scenario, PAPER_LEVELS)]
        t0 = time.perf_counter()
        results = run_cells(cells, workers=args.workers, show_progress=not args.quiet)
        elapsed = time.perf_counter() - t0
    except (ValueError, KeyError) as exc:
        print(f"tagnav: error: --propagation: {exc}", file=sys.stderr)
        return 2
    doc = write_propagation_outputs(results, Path(args.out), _command(), args.seed, figures=not args.no_figures)
    print_propagation_table(doc)
    steps = sum(r["filter_steps"] for r in results)
    print(f"{len(cells)} cells, {steps} filter steps in {elapsed:.1f} s ({steps / elapsed / 1e3:.0f} k steps/s); "
          f"results in {args.out}")
    return 0


def markdown_table(doc: dict) -> str:
    """The results table of docs/design/results.md: RMSE in metres per filter, improvement of TIE-EKF
    over EKF and of Schmidt over TIE-EKF in %, divergences and average NEES."""
    filters = [m for m in FILTERS if any(m in c["summary"] for c in doc["cells"])]
    has_pnp = any("pnp" in c["summary"] for c in doc["cells"])
    L = FILTER_LABELS
    names = " / ".join(L[m] for m in filters)
    head = "| experiment | scenario | N |"
    for m in filters:
        head += f" {L[m]} median | {L[m]} max | {L[m]} IQR |"
    head += f" min {names} |"
    if "ekf" in filters and "tie" in filters:
        head += " TIE/EKF impr. median % | max % | IQR % |"
    if "tie" in filters and "schmidt" in filters:
        head += " Schmidt/TIE impr. median % | max % | IQR % |"
    head += f" diverged {names} | NEES {names} |" + (" PnP median |" if has_pnp else "")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]

    def pct(i):
        return f" {i['median']:.1f} | {i['max']:.1f} | {i['iqr']:.1f} |" if i else " | | |"

    for c in doc["cells"]:
        sm = c["summary"]
        name = c["scenario"] + (f" ({c['tag']})" if c["tag"] else "")
        row = f"| {c['experiment']} | {name} | {c['iterations']} |"
        for m in filters:
            row += f" {sm[m]['median']:.3f} | {sm[m]['max']:.3f} | {sm[m]['iqr']:.3f} |"
        row += " " + " / ".join(f"{sm[m]['min']:.3f}" for m in filters) + " |"
        if "ekf" in filters and "tie" in filters:
            row += pct(c.get("improvement_pct"))
        if "tie" in filters and "schmidt" in filters:
            row += pct(c.get("improvement_schmidt_pct"))
        row += " " + " / ".join(str(sm[m]["diverged"]) for m in filters) + " |"
        row += " " + " / ".join(f"{sm[m]['nees_mean']:.3g}" for m in filters) + " |"
        if has_pnp:
            row += f" {sm['pnp']['median']:.3f} |" if "pnp" in sm else " |"
        lines.append(row)
    return "\n".join(lines) + "\n"

"""One cell of the Monte Carlo study (gcs/study/montecarlo.py): its spec and random stream, the
truth of its iterations (tag poses, mounts, trajectory, corner measurements), the filters run
on it as one batch, and the per-filter statistics and record of its results."""
from __future__ import annotations

import math
import time
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from estimator import stats
from estimator.stats import nees_band, rms_norm

if TYPE_CHECKING:
    from link.fakevehicle.scenario import InstallSpec, Scenario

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


def _load(spec: CellSpec) -> Scenario:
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


def mount_covariance(sc: Scenario) -> np.ndarray | None:
    """Sigma_mount the Schmidt filter is given for scenario ``sc``: diag(mount_error^2), or None
    when the scenario has no mount error. The scenario's mount error is one fixed vector (the
    same in every iteration, not sampled), so this is a 1-sigma equal to the actual error per
    axis, not the distribution it was drawn from (docs/design/results.md)."""
    e = np.asarray(sc.mount_error, dtype=float)
    return np.diag(e * e) if np.any(e != 0) else None


def draw_mounts(sc: Scenario, n: int, rng: np.random.Generator) -> np.ndarray:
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
    sc: Scenario
    inst: InstallSpec | None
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


def run_filter_cell(spec: CellSpec, progress=None) -> dict:
    """Run one cell of the filter study (``spec.propagation`` empty; ``gcs.study.montecarlo.run_cell``
    runs either study); returns per-iteration metrics and per-step series (see docs/design/results.md).

    ``progress(n_steps)`` is called as filter steps complete (for the progress bar).
    """
    from estimator.filter import FilterConfig, TagEKF
    from link.fakevehicle.scenario import tagmap_with_install

    if spec.propagation:
        raise ValueError("run_filter_cell: a propagation cell; expected gcs.study.mc_propagation.run_propagation_cell")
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
        # set only when given: estimator.filter is typed without Optional narrowing
        mount: dict[str, Any] = {} if Sigma_mount is None or mode != "schmidt" else dict(Sigma_mount=Sigma_mount)
        cfg = FilterConfig(mode=mode, sigma_px=sigma_f, gating=spec.gating, nis=spec.gating,
                           consider=spec.schmidt_consider, **mount)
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
    out: dict[str, Any] = {"spec": asdict(spec), "key": spec.key, "experiment": sc.name, "scenario": spec.scenario,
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

"""The tag installation error-aware on-manifold EKF (TIE-EKF, paper eqs. [8]-[20]).

State: ``T_vi`` (map -> vehicle) in SE(3) and the error-state covariance ``P_joint`` of
:mod:`estimator.filter.state`, whose first block is the 6x6 covariance ``P`` of the *left*
perturbation ``T_vi = exp(dxi^) T_bar_vi`` (vehicle frame, [rho; phi]; docs/conventions.md).
The propagation model (``FilterConfig.propagation``, :mod:`estimator.filter.propagation`)
moves the mean and that covariance between frames; the update below sees only the layout.

Measurements are the four corners of each visible tag in *ideal* pinhole pixels
(:mod:`estimator.filter.measurement`). Each tag contributes an 8x8 noise block
``R_j = E'_j Sigma_tau_j E'_j^T + sigma_px^2 1`` (eq. [19]) that keeps the correlation of its
corners through their common installation error; ``mode="ekf"`` is the plain EKF of
Kayhani et al. 2022 (Sigma_tau = 0) with the same code. In these modes the measurement acts
on the pose only, as the information (Lambda, beta) it adds to the pose block; the update
(:mod:`estimator.filter.update`) applies that information to the whole state.

Beyond the paper (docs/schmidt.md): ``mode="schmidt"`` augments the state with the
installation error eps_tau of each tag in view as a *consider* state (cross-covariances
propagated and updated, the tag errors' mean and covariance kept at the map's prior), so
repeated views of a misplaced tag are correlated; ``mode="augmented"`` estimates eps_tau as
well (full gain), for the tag audit. The measurement Jacobian is then H_j = [G_j, 0, E'_j, M_j]
over the layout, and the update the (Schmidt-)Kalman one of :mod:`estimator.filter.update`.

Everything is batched: ``TagEKF(batch=B)`` runs B independent filters (the Monte Carlo's
iterations) with per-filter visibility masks; B = 1 is the live service. Arrays are
``(B, ...)``; there is no Python loop over the batch.
"""
from __future__ import annotations

import contextlib
import math

import numpy as np

from estimator import lie
from estimator.camera import Camera
from estimator.filter.config import JOINT_MODES, FilterConfig, UpdateResult
from estimator.filter.consider import corner_displacement_moments
from estimator.filter.measurement import project_and_jacobian, project_flat
from estimator.filter.propagation import make_propagation
from estimator.filter.state import StateLayout
from estimator.filter.update import (information_update, information_update_sqrt, kalman_update,
                                     schmidt_update_sequential)
from estimator.imu import ImuSamples
from estimator.init import init_from_pnp
from estimator.linalg import cholesky, sym, whiten
from estimator.tagmap import TagMap, tag_corners

__all__ = ["TagEKF", "FAST_MIN_BATCH"]

_EYE6 = np.eye(6)
#: Smallest batch for the entry-wise (vectorised over the batch) update paths; below it the
#: np.linalg per-matrix path is faster (tools/bench_filter.py: single vs batched).
FAST_MIN_BATCH = 8


class TagEKF:
    """B independent TIE-EKFs over the same camera, mount and tag map (eqs. [8]-[20])."""

    def __init__(self, camera: Camera, tagmap: TagMap, T_cv, config: FilterConfig | None = None,
                 batch: int = 1):
        if int(batch) < 1:
            raise ValueError(f"TagEKF: batch must be >= 1, got {batch}")
        self.camera = camera
        self.tagmap = tagmap
        self.T_cv = lie.check_transform(T_cv, "T_cv").copy()
        self.config = config if config is not None else FilterConfig()
        self.batch = int(batch)
        self._gate = self.config.gate
        self.joint = self.config.mode in JOINT_MODES
        self.propagation = make_propagation(self.config)
        # A slot holds eps_tau (6) or, in "schmidt" with consider="corners", the world
        # displacements of the tag's four corners (12).
        self.corners = self.joint and self.config.mode == "schmidt" and self.config.consider == "corners"
        self.has_mount = self.joint and self.config.Sigma_mount is not None
        # Fixed-size state per filter (estimator.filter.state); empty slots hold zero
        # rows/columns, so every filter of the batch runs the same array code.
        self.layout = StateLayout(n_bias=self.propagation.n_states,
                                  n_slots=max(1, min(int(self.config.max_tags), len(tagmap))) if self.joint else 0,
                                  slot_dim=12 if self.corners else 6, n_mount=6 if self.has_mount else 0)
        D = self.layout.dim
        self.P_joint = np.broadcast_to(np.eye(D), (self.batch, D, D)).copy()
        self.bias = self.propagation.initial(self.batch)[0]
        if self.joint:
            self.n_slots = self.layout.n_slots
            self.slot_dim = self.layout.slot_dim
            self.mount_index = self.layout.mount_index
            # d y / d e_m = G Ad(T_cv)^-1, since exp(e_m^) T_cv = T_cv exp((Ad(T_cv)^-1 e_m)^)
            self._Ad_vc = lie.adjoint(lie.se3_inverse(self.T_cv))                     # see mount_jacobian
            self.P_joint[:] = 0.0
            self.slot_ids = np.full((self.batch, self.n_slots), -1, dtype=np.int64)
            self.slot_seen = np.zeros((self.batch, self.n_slots), dtype=np.int64)
            # Tag mean poses exp(eps_hat^) T_bar_it per slot (stay T_bar_it in "schmidt").
            self.T_it_hat = np.broadcast_to(np.eye(4), (self.batch, self.n_slots, 4, 4)).copy()
            self.n_marginalised = 0
            self.step_count = 0
        self.T_vi = np.broadcast_to(np.eye(4), (self.batch, 4, 4)).copy()
        self.initialized = False
        # counters of survived faults, for status reporting
        self.n_resets = 0
        self.n_updates = 0
        self.n_gated = 0
        self.n_unknown = 0
        self.n_behind = 0
        self._cache: dict[tuple, tuple] = {}
        self._moments: dict[int, tuple] = {}
        self._capture: tuple | None = None   # (u, t_d index, consider, var) while an update runs at capture time

    # ------------------------------------------------------------------ state
    @property
    def P(self) -> np.ndarray:
        """Pose covariance (B, 6, 6) of dxi: a view of the pose block of ``P_joint``."""
        return self.P_joint[:, :6, :6]

    @P.setter
    def P(self, value) -> None:
        self.P_joint[:, :6, :6] = value

    @property
    def n_est(self) -> int:
        """Estimated states (pose and propagation states); the consider part follows."""
        return self.layout.n_est

    def bias_state(self, b: int = 0) -> dict | None:
        """The propagation model's state of filter ``b``: ``dict(b (n,), Sigma_b (n, n),
        P_pb (6, n))``: for "twist-bias" the velocity input's error in local NED (m/s, n = 3),
        for "imu" [v; b_g; b_a; t_d] (n = 10; named in ``propagation.nav_state``); None for
        "twist"."""
        if not self.layout.n_bias:
            return None
        s = self.layout.bias
        return dict(b=self.bias[b].copy(), Sigma_b=self.P_joint[b, s, s].copy(), P_pb=self.P_joint[b, :6, s].copy())

    def initialize(self, T_vi, P) -> None:
        """Set the state: T_vi (B, 4, 4) or (4, 4), P (B, 6, 6) or (6, 6). In the joint modes
        the tag errors leave the state (they re-enter at their prior when next seen); the mount
        error (``Sigma_mount``) and the propagation model's states are reset to their priors,
        uncorrelated with the pose."""
        T = lie.check_transform(T_vi, "T_vi")
        Pm = np.asarray(P, dtype=float)
        if Pm.shape[-2:] != (6, 6) or Pm.ndim not in (2, 3) or not np.all(np.isfinite(Pm)):
            raise ValueError(f"initialize: P must be finite (6, 6) or (B, 6, 6), got shape {Pm.shape}")
        if T.ndim not in (2, 3) or (T.ndim == 3 and T.shape[0] != self.batch) or (
                Pm.ndim == 3 and Pm.shape[0] != self.batch):
            raise ValueError(f"initialize: expected leading batch {self.batch}, got T_vi {T.shape}, P {Pm.shape}")
        if np.abs(Pm - np.swapaxes(Pm, -1, -2)).max() > 1e-9 * max(np.abs(Pm).max(), 1e-300):
            raise ValueError("initialize: P is not symmetric")
        self.T_vi = np.broadcast_to(T, (self.batch, 4, 4)).copy()
        self.P_joint = np.zeros_like(self.P_joint)
        if self.layout.n_bias:
            self.bias, Sb = self.propagation.initial(self.batch)
            s = self.layout.bias
            self.P_joint[:, s, s] = Sb
        if self.joint:
            self.slot_ids[:] = -1
            self.slot_seen[:] = 0
            self.T_it_hat[:] = np.eye(4)
            if self.has_mount:
                m = self.mount_index
                self.P_joint[:, m:, m:] = self.config.Sigma_mount      # P_mm = prior, P_pm = 0
        self.P = np.broadcast_to(sym(Pm), (self.batch, 6, 6)).copy()
        self.initialized = True
        self.n_resets += 1

    # ------------------------------------------------------------------ predict
    def predict(self, dt: float, v, w, Sigma_w, measured: bool = True) -> None:
        """Motion model over ``dt`` (eqs. [8]-[9] and [20a]) by the propagation model of
        ``FilterConfig.propagation`` (:mod:`estimator.filter.propagation`).

        ``v``, ``w``: body-frame (FRD) linear velocity (m/s) and angular rate (rad/s), (3,)
        or (B, 3), constant over ``dt``; ``Sigma_w`` (6, 6) or (B, 6, 6) the white twist noise
        covariance in [v; w] order; Q = dt^2 Sigma_w (first order in dt; docs/conventions.md).
        ``measured`` False: the twist is a stand-in, not the autopilot's (stale telemetry), so
        a model of the input's error ("twist-bias") does not apply it.
        """
        dt = float(dt)
        if not (dt >= 0.0 and math.isfinite(dt)):
            raise ValueError(f"predict: dt must be finite and >= 0, got {dt}")
        v = np.asarray(v, dtype=float)
        w = np.asarray(w, dtype=float)
        B = self.batch
        if v.shape not in ((3,), (B, 3)) or w.shape not in ((3,), (B, 3)):
            raise ValueError(f"predict: v and w must be (3,) or ({B}, 3), got {v.shape} and {w.shape}")
        xi = np.empty((B, 6))
        xi[:, :3] = v
        xi[:, 3:] = w
        xi *= -dt
        if not np.isfinite(xi).all():
            raise ValueError("predict: v or w is not finite")
        Sw = np.asarray(Sigma_w, dtype=float)
        if Sw.shape not in ((6, 6), (B, 6, 6)):
            raise ValueError(f"predict: Sigma_w must be (6, 6) or ({B}, 6, 6), got {Sw.shape}")
        self.propagation.predict(self, dt, xi, Sw, bool(measured))

    def predict_imu(self, t_frame: float, samples: ImuSamples) -> None:
        """Propagate to the frame stamped ``t_frame`` (s) with IMU ``samples``
        (:class:`estimator.imu.ImuSamples`, same clock) by the "imu" model
        (:class:`estimator.filter.propagation.ImuPropagation`): each filter from the IMU time
        of its state to t_frame + its time-offset estimate. The samples should span that
        interval (the first and last are held beyond it). Before initialisation this records
        the frame's time only."""
        if not hasattr(self.propagation, "predict_imu"):
            raise ValueError(f"predict_imu: FilterConfig.propagation is {self.config.propagation!r}, not 'imu'")
        t = float(t_frame)
        if not math.isfinite(t):
            raise ValueError(f"predict_imu: t_frame must be finite, got {t_frame}")
        if not isinstance(samples, ImuSamples):
            raise ValueError(f"predict_imu: samples must be an estimator.imu.ImuSamples, got {type(samples).__name__}")
        for name, x in (("acc", samples.acc), ("gyro", samples.gyro)):
            if x.ndim == 3 and x.shape[1] != self.batch:
                raise ValueError(f"predict_imu: samples.{name} is for a batch of {x.shape[1]}, "
                                 f"this filter has batch {self.batch}")
        self.propagation.predict_imu(self, t, samples)

    def _shift_pose_error(self, u, c: int) -> None:
        """P <- B P B^T for the change of variables dxi' = dxi + u x_c (B = 1 + e_pose u^T e_c^T)."""
        Pj = self.P_joint
        Pj[:, :6, :] += u[:, :, None] * Pj[:, c:c + 1, :]
        Pj[:, :, :6] += Pj[:, :, c:c + 1] * u[:, None, :]

    # ------------------------------------------------------------------ update
    def _check_known(self, ids) -> None:
        missing = [i for i in ids if i not in self.tagmap]
        if missing:
            raise ValueError(f"update: tag id {missing[0]} is not in the tag map {self.tagmap.name!r}")

    def _tag_arrays(self, ids: tuple):
        """Map-frame corners (M, 4, 3) and Sigma_tau (M, 6, 6) of ``ids``, cached."""
        hit = self._cache.get(ids)
        if hit is None:
            self._check_known(ids)
            T_it, Sigma, sizes = self.tagmap.arrays(ids)
            P = tag_corners(1.0)[None] * sizes[:, None, None]
            p_map = np.einsum("mij,mnj->mni", T_it[:, :3, :3], P) + T_it[:, None, :3, 3]
            # Sigma_tau = L L^T (eigen-factor: PSD, possibly singular as in eq. [15])
            lam, V = np.linalg.eigh(Sigma)
            L_tau = V * np.sqrt(np.clip(lam, 0.0, None))[:, None, :]
            # The fast update only needs the r columns of L with non-zero eigenvalues (eigh sorts
            # them ascending): r = 3 at the paper's single/all levels, 6 in the extreme case.
            tol = 1e-12 * max(float(lam.max()), 1e-300)
            r = int((lam > tol).sum(-1).max()) if lam.size else 0
            L_r = np.ascontiguousarray(L_tau[..., 6 - r:])
            hit = (p_map, L_tau, bool(np.any(Sigma != 0)), p_map.reshape(-1, 3), L_r)
            if len(self._cache) > 256:
                self._cache.clear()
            self._cache[ids] = hit
        return hit

    @contextlib.contextmanager
    def viewpoint(self, camera: Camera | None = None, T_cv=None):
        """Within the block, measurements are those of ``camera`` mounted at ``T_cv`` (None: the
        filter's own): a vehicle with several cameras runs one filter and updates it with each
        camera's frames. The mount consider state (``Sigma_mount``) is the filter's own
        camera's, so another mount is refused while it is carried."""
        if camera is None and T_cv is None:
            yield
            return
        saved = self.camera, self.T_cv, getattr(self, "_Ad_vc", None)
        T = saved[1] if T_cv is None else lie.check_transform(T_cv, "T_cv")
        if self.has_mount and not np.array_equal(T, saved[1]):
            raise ValueError("update: the mount consider state (FilterConfig.Sigma_mount) is this filter's "
                             "camera's; an update through another mount would be charged to it")
        self.camera = saved[0] if camera is None else camera
        self.T_cv = T
        if self.joint:
            self._Ad_vc = lie.adjoint(lie.se3_inverse(T))
        try:
            yield
        finally:
            self.camera, self.T_cv = saved[0], saved[1]
            if self.joint:
                self._Ad_vc = saved[2]

    def update(self, ids, corners, mask=None, camera: Camera | None = None, T_cv=None) -> UpdateResult:
        """Correction with all visible tags at once, eqs. [10]-[20].

        ``camera``, ``T_cv``: the camera whose frame the corners come from and its mount
        (default: the filter's own; :meth:`viewpoint`).

        ``ids``: M tag ids (each must be in the map, else ValueError naming it; no repeats);
        ``corners``: (B, M, 4, 2) or (M, 4, 2) ideal pixels in convention order;
        ``mask``: (B, M) or (M,) visibility (default all visible). Entries not visible may
        hold anything (NaN included). A tag is used when visible, in front of the camera
        and, with gating, its NIS passes the 8-dof chi-square gate; the update equals that
        of each filter run alone with only its used tags. Joseph-form covariance.
        """
        with self.viewpoint(camera, T_cv):
            return self._update(ids, corners, mask)

    def _update(self, ids, corners, mask) -> UpdateResult:
        ids = tuple(int(i) for i in ids)
        B, M = self.batch, len(ids)
        if len(set(ids)) != M:
            dup = next(i for i in ids if ids.count(i) > 1)
            raise ValueError(f"update: tag id {dup} appears twice in one update")
        y_meas = np.asarray(corners, dtype=float)
        if y_meas.shape == (M, 4, 2):
            y_meas = np.broadcast_to(y_meas, (B, M, 4, 2))
        elif y_meas.shape != (B, M, 4, 2):
            raise ValueError(f"update: corners must be ({M}, 4, 2) or ({B}, {M}, 4, 2) for {M} tag ids, got {y_meas.shape}")
        if mask is None:
            vis = np.ones((B, M), dtype=bool)
        else:
            vis = np.asarray(mask)
            if vis.shape == (M,):
                vis = np.broadcast_to(vis, (B, M))
            if vis.shape != (B, M):
                raise ValueError(f"update: mask must be ({M},) or ({B}, {M}), got {vis.shape}")
            vis = vis.astype(bool)
        nan = np.full((B, M), np.nan)
        empty = np.zeros((B, M), dtype=bool)
        if M == 0:
            return UpdateResult(empty, empty, nan, empty, ids=list(ids))
        finite = np.isfinite(y_meas).all(axis=(-1, -2))
        bad = vis & ~finite
        if bad.any():
            b, j = np.argwhere(bad)[0]
            raise ValueError(f"update: corners of tag id {ids[j]} (filter {b}) are not finite")
        # A model with a camera time offset: the update runs on the frame's pose error
        # dxi' = dxi + u dt_d (a change of variables, undone in _apply_correction), whose
        # covariance also carries what the first-order term leaves out (kept: conservative).
        shift = self.propagation.capture_shift(self)
        if shift is not None:
            u, c, extra, consider = shift
            self._shift_pose_error(u, c)
            self.P_joint[:, :6, :6] += extra
            self._capture = (u, c, consider, self.P_joint[:, c, c].copy())
        try:
            if self.joint:
                return self.update_joint(ids, y_meas, vis)
            fast = self._update_fast(ids, y_meas, vis)
            if fast is not None:
                return fast
            return self.update_reference(ids, y_meas, vis)
        finally:
            if self._capture is not None:              # no correction was applied
                u, c = self._capture[:2]
                self._capture = None
                self._shift_pose_error(-u, c)

    def _apply_correction(self, dx, T) -> None:
        """Move the estimated states by the correction dx (B, >= n_est): the pose
        T <- exp(dxi^) T (the left perturbation) and the propagation states additively.
        After an update in capture-time coordinates (:meth:`update`), dx and the posterior
        ``P_joint`` are first mapped back to the state's time."""
        if self._capture is not None:
            u, c, consider, var_c = self._capture
            self._capture = None
            dx = dx.copy()
            # a consider t_d (Schmidt): the optimal update's other rows are the Schmidt gain's;
            # its own mean and variance go back to the prior
            dx[consider, c] = 0.0
            self.P_joint[consider, c, c] = var_c[consider]
            dx[:, :6] -= u * dx[:, c:c + 1]
            self._shift_pose_error(-u, c)
        self.T_vi = lie.se3_exp_adjoint(dx[:, :6], with_adjoint=False)[0] @ T
        if self.layout.n_bias:
            self.bias = self.bias + dx[:, self.layout.bias]

    def _update_fast(self, ids: tuple, y_meas, vis):
        """The update of :meth:`update` (eqs. [10]-[20], TIE-EKF / EKF) in square-root
        information form, all per-tag algebra on 6x6 (or r x r) SPD matrices solved by the
        batched Cholesky of :func:`estimator.linalg.cholesky_entries`:

        - R_j^-1 by Woodbury with Sigma_tau = L L^T (rank r) and U = G Ad(T_vi) L:
          W = s2 1_r + U^T U = L_w L_w^T, Y = L_w^-1 [U^T G | U^T nu]; then
          Lambda_j = G^T R_j^-1 G = (G^T G - Y_G^T Y_G) / s2, beta_j = G^T R_j^-1 nu likewise,
          nu^T R_j^-1 nu = (nu^T nu - |Y_nu|^2) / s2 (eq. [19]);
        - NIS_j = nu^T (G P G^T + R_j)^-1 nu = nu^T R_j^-1 nu - |L_n^-1 L_p^T beta_j|^2 with
          P = L_p L_p^T and 1 + L_p^T Lambda_j L_p = L_n L_n^T (Woodbury again);
        - with Lambda, beta summed over the used tags and 1 + L_p^T Lambda L_p = L_N L_N^T,
          X = L_N^-1 L_p^T: P+ = X^T X = (P^-1 + Lambda)^-1, which is what the Joseph form
          (1 - K G) P (1 - K G)^T + K R K^T of eq. [20c] equals with the optimal gain, and
          dxi = K nu = P+ beta (eq. [20b]);
        - with propagation states (D > 6) the last step runs on the whole state's factor
          P = L_x L_x^T, whose first six rows L_6 carry the pose: 1 + L_6^T Lambda L_6 (D x D).

        Returns None (the caller falls back to :meth:`update_reference`) when P is not
        positive definite, so a singular P takes the np.linalg path, and for batches smaller
        than ``FAST_MIN_BATCH`` (the live service's B = 1), where the entry-wise Cholesky's
        per-operation overhead costs more than np.linalg's per-matrix calls."""
        B, M = self.batch, len(ids)
        if B < FAST_MIN_BATCH:
            return None
        p_map, L_tau, has_sigma, p_flat, L_r = self._tag_arrays(ids)
        cfg = self.config
        Lp, ok = cholesky(self.P)
        if not ok:
            return None
        D = self.P_joint.shape[-1]
        if D > 6:   # the update acts on the whole state: its factor, whose first 6 rows are the pose's
            L_x, ok = cholesky(self.P_joint)
            if not ok:
                return None
        else:
            L_x = Lp
        T = self.T_vi
        y_pred, Zc, G = project_flat(T[:, :3, :3], T[:, :3, 3], p_flat, self.T_cv[:3, :3], self.T_cv[:3, 3],
                                     self.camera.K)
        front = (Zc.reshape(B, M, 4) > cfg.min_depth).all(axis=-1)        # (B, M)
        behind = vis & ~front
        cand = vis & front
        G = G.reshape(B, M, 8, 6) * cand[..., None, None]
        nu = np.where(cand[..., None], (y_meas - y_pred.reshape(B, M, 4, 2)).reshape(B, M, 8), 0.0)
        s2 = cfg.sigma_px ** 2
        Gt = np.ascontiguousarray(np.swapaxes(G, -1, -2))                 # contiguous: a faster matmul
        H = Gt @ G                                                          # G^T G (B, M, 6, 6)
        b = (Gt @ nu[..., None])[..., 0]                                    # G^T nu (B, M, 6)
        nn = np.einsum("bmi,bmi->bm", nu, nu)
        r = L_r.shape[-1]
        if cfg.mode == "tie" and has_sigma and r > 0:
            U = lie.adjoint(T, validate=False)[:, None] @ L_r[None]          # Ad L (B, M, 6, r)
            Ut = np.swapaxes(U, -1, -2)
            UH = Ut @ H                                                     # (G U)^T G
            W = s2 * np.eye(r) + UH @ U
            rhs = np.concatenate([UH, (Ut @ b[..., None])], axis=-1)        # (B, M, r, 7)
            Y, _ = whiten(W, rhs)
            YG, Yn = Y[..., :6], Y[..., 6]
            Lam = (H - np.swapaxes(YG, -1, -2) @ YG) / s2
            beta = (b - np.einsum("bmri,bmr->bmi", YG, Yn)) / s2
            nRn = (nn - np.einsum("bmr,bmr->bm", Yn, Yn)) / s2
        else:
            Lam, beta, nRn = H / s2, b / s2, nn / s2
        LpT = np.swapaxes(Lp, -1, -2)
        if cfg.gating or cfg.nis:
            Nj = _EYE6 + LpT[:, None] @ Lam @ Lp[:, None]
            z, _ = whiten(Nj, (LpT[:, None] @ beta[..., None]))
            nis_all = nRn - np.einsum("bmi,bmi->bm", z[..., 0], z[..., 0])
            nis = np.where(cand, nis_all, np.nan)
        else:
            nis = np.full((B, M), np.nan)
        gated = cand & (nis_all > self._gate) if cfg.gating else np.zeros((B, M), dtype=bool)
        used = cand & ~gated
        # Tags not used contribute exact zeros: the update equals that without them.
        Lam = np.where(used[..., None, None], Lam, 0.0).sum(1)
        beta = np.where(used[..., None], beta, 0.0).sum(1)
        self.P_joint, dx = information_update_sqrt(L_x, Lam, beta)
        self._apply_correction(dx, T)
        self.n_updates += 1
        self.n_gated += int(np.count_nonzero(gated))
        self.n_behind += int(np.count_nonzero(behind))
        return UpdateResult(used, gated, nis, behind, ids=list(ids))

    def update_reference(self, ids: tuple, y_meas, vis) -> UpdateResult:
        """The update of :meth:`update` with np.linalg solves (any PSD P, including singular);
        the reference the fast path is tested against."""
        B, M = self.batch, len(ids)
        empty = np.zeros((B, M), dtype=bool)
        p_map, L_tau, has_sigma = self._tag_arrays(ids)[:3]
        cfg = self.config

        # Predicted corners and Jacobians at the prior (eqs. [12]-[14]).
        T = self.T_vi
        y_pred, Zc, G = project_and_jacobian(T[:, None, None, :3, :3], T[:, None, None, :3, 3],
                                             p_map[None], self.T_cv[:3, :3], self.T_cv[:3, 3],
                                             self.camera.K)
        front = (Zc > cfg.min_depth).all(axis=-1)                       # (B, M)
        behind = vis & ~front
        cand = vis & front
        G = G.reshape(B, M, 8, 6) * cand[..., None, None]
        nu = np.where(cand[..., None, None], y_meas - y_pred, 0.0).reshape(B, M, 8)

        # Everything below works on 6x6 per-tag quantities: with R_j = s2 1 + (E'L)(E'L)^T,
        # E' = G Ad(T_vi) and Sigma_tau = L L^T, Woodbury turns the 8x8 inverses into 6x6 ones.
        s2 = cfg.sigma_px ** 2
        Gt = np.swapaxes(G, -1, -2)
        H = Gt @ G                                                       # G_j^T G_j (B, M, 6, 6)
        b = (Gt @ nu[..., None])[..., 0]                                 # G_j^T nu_j (B, M, 6)
        nn = (nu * nu).sum(-1)
        tie = cfg.mode == "tie" and has_sigma
        if tie:
            Ad = lie.adjoint(T, validate=False)
            Mj = Ad[:, None] @ L_tau[None]                               # Ad L (B, M, 6, 6)
            Sigma_v = Mj @ np.swapaxes(Mj, -1, -2)                       # Ad Sigma_tau Ad^T
            C = self.P[:, None] + Sigma_v
        else:
            C = np.broadcast_to(self.P[:, None], (B, M, 6, 6))
        # NIS_j = nu^T (G C G^T + s2 1)^-1 nu = (nu^T nu - b^T C (s2 1 + H C)^-1 b) / s2
        Snis = s2 * _EYE6 + H @ C
        if tie:
            # Per-tag information Lambda_j = G^T R_j^-1 G, beta_j = G^T R_j^-1 nu (eq. [19])
            # needs W^-1, W = s2 1 + M^T H M; one solve call serves both systems.
            MjT = np.swapaxes(Mj, -1, -2)
            HM = H @ Mj
            W = s2 * _EYE6 + MjT @ HM
            rhs = np.concatenate([np.swapaxes(HM, -1, -2), (MjT @ b[..., None])], axis=-1)
            rhs_nis = np.zeros_like(rhs)
            rhs_nis[..., 6] = b
            sol = np.linalg.solve(np.stack([Snis, W]), np.stack([rhs_nis, rhs]))
            X, Y = sol[0, ..., 6], sol[1]
        else:
            X = np.linalg.solve(Snis, b[..., None])[..., 0]
        nis_all = (nn - np.einsum("bmi,bmij,bmj->bm", b, C, X)) / s2
        nis = np.where(cand, nis_all, np.nan)
        gated = cand & (nis_all > self._gate) if cfg.gating else empty
        used = cand & ~gated

        if tie:
            Lam = (H - HM @ Y[..., :6]) / s2
            beta = (b - (HM @ Y[..., 6:])[..., 0]) / s2
        else:
            Lam = H / s2
            beta = b / s2
        # Tags not used contribute exact zeros: the update equals that without them.
        Lam = np.where(used[..., None, None], Lam, 0.0).sum(1)
        beta = np.where(used[..., None], beta, 0.0).sum(1)
        self.P_joint, dx = information_update(self.P_joint, Lam, beta)
        self._apply_correction(dx, T)
        self.n_updates += 1
        self.n_gated += int(gated.sum())
        self.n_behind += int(behind.sum())
        return UpdateResult(used, gated, nis, behind, ids=list(ids))

    # ------------------------------------------------------------------ joint (schmidt / augmented)
    def joint_tag_arrays(self, ids: tuple):
        """T_bar_it (M, 4, 4), the slot prior (M, d, d) (Sigma_tau, or the corner displacements'
        covariance with consider="corners"), corners in the tag frame (M, 4, 3) and the mean
        map-frame corners (M, 4, 3) the "schmidt" prediction uses (T_bar_it's, plus the mean
        displacement with consider="corners"), cached."""
        key = ("joint",) + ids
        hit = self._cache.get(key)
        if hit is None:
            self._check_known(ids)
            T_bar, Sigma, sizes = self.tagmap.arrays(ids)
            P_tag = tag_corners(1.0)[None] * sizes[:, None, None]
            p_mean = np.einsum("mij,mnj->mni", T_bar[:, :3, :3], P_tag) + T_bar[:, None, :3, 3]
            if self.corners:
                mu, Sigma = (np.stack(x) for x in zip(*(self.corner_moments(i) for i in ids)))
                p_mean = p_mean + mu
            hit = (T_bar, Sigma, P_tag, p_mean)
            if len(self._cache) > 256:
                self._cache.clear()
            self._cache[key] = hit
        return hit

    def corner_moments(self, tag_id: int):
        """Mean (4, 3) and covariance (12, 12) of tag ``tag_id``'s corner displacements, cached
        per tag (:func:`corner_displacement_moments`)."""
        hit = self._moments.get(tag_id)
        if hit is None:
            t = self.tagmap[tag_id]
            hit = self._moments[tag_id] = corner_displacement_moments(t.T_it, t.Sigma, t.size)
        return hit

    def find_slots(self, ids) -> np.ndarray:
        """Slot (B, M) of each tag in each filter's state, -1 if not in it."""
        match = self.slot_ids[:, :, None] == np.asarray(ids, dtype=np.int64).reshape(1, 1, -1)   # (B, S, M)
        return np.where(match.any(1), match.argmax(1), -1)

    def enter_tags(self, ids, slot, want, T_bar, Sigma) -> np.ndarray:
        """Give a slot to each wanted tag not yet in the state: an empty one, else that of the
        least recently seen tag not in this frame (marginalised out: its rows and columns are
        dropped). The new tag enters at its prior: P_ee = Sigma_tau, P_pe = 0, mean T_bar.
        Returns ``want`` restricted to tags that have a slot."""
        prot = np.zeros(self.slot_ids.shape, dtype=bool)
        for j, tid in enumerate(ids):
            prot |= (self.slot_ids == tid) & want[:, j:j + 1]
        rows = np.arange(self.batch)
        for j in range(len(ids)):
            need = want[:, j] & (slot[:, j] < 0)
            if not need.any():
                continue
            score = np.where(self.slot_ids < 0, -1.0, self.slot_seen.astype(float))
            score[prot] = np.inf
            s = score.argmin(1)
            ok = need & np.isfinite(score[rows, s])
            want[need & ~ok, j] = False              # more tags in view than slots: not used
            b, s = rows[ok], s[ok]
            if b.size == 0:
                continue
            self.n_marginalised += int((self.slot_ids[b, s] >= 0).sum())
            idx = self.layout.slot_columns(s)                                      # (n, d) state indices
            self.P_joint[b[:, None], idx, :] = 0.0
            self.P_joint[b[:, None], :, idx] = 0.0
            self.P_joint[b[:, None, None], idx[:, :, None], idx[:, None, :]] = Sigma[j]
            self.slot_ids[b, s] = ids[j]
            self.T_it_hat[b, s] = T_bar[j]
            slot[b, j] = s
            prot[b, s] = True
        return want

    def update_joint(self, ids: tuple, y_meas, vis) -> UpdateResult:
        """Consider (Schmidt) or fully augmented update on the joint error [dxi; eps_tau].

        For tag j: H_j = [G_j, E'_j] on (pose, slot of j) (eqs. [13], [18b]);
        S = H P H^T + sigma_px^2 1, K = P H^T S^-1 with, in "schmidt", the tag rows of K set
        to zero (the Schmidt-Kalman gain: the map's prior is never "corrected" by one flight);
        Joseph form P <- (1 - K H) P (1 - K H)^T + K R K^T with that gain, so P_ee stays at
        the prior and P_pe is updated. Per-tag NIS nu_j^T (H_j P H_j^T + R_j)^-1 nu_j for the
        8-dof gate, as in the TIE-EKF but with the pose-tag correlation.
        With ``Sigma_mount``, H_j = [G_j, E'_j, M_j] on (pose, slot of j, mount), M_j =
        d y / d e_m = S D^T (T_cv T_vi p)^odot = G_j Ad(T_cv)^-1 (eq. [13] with the camera-frame
        point); the mount rows of K are zero as well (a consider state like the tags).
        """
        B, M, N = self.batch, len(ids), self.n_slots
        cfg = self.config
        T_bar, Sigma, P_tag, p_mean = self.joint_tag_arrays(ids)
        slot = self.find_slots(ids)
        rows = np.arange(B)[:, None]
        # Tag mean poses: the state's where the tag is in it, the map's otherwise.
        T = self.T_vi
        if cfg.mode == "schmidt":
            # the tag means stay at the prior: one set of map points for the whole batch
            p_flat = p_mean.reshape(-1, 3)
            y_pred, Zc, G = project_flat(T[:, :3, :3], T[:, :3, 3], p_flat, self.T_cv[:3, :3], self.T_cv[:3, 3],
                                         self.camera.K)
            y_pred, Zc, G = y_pred.reshape(B, M, 4, 2), Zc.reshape(B, M, 4), G.reshape(B, M, 4, 2, 6)
        else:
            T_hat = np.where((slot >= 0)[..., None, None], self.T_it_hat[rows, np.maximum(slot, 0)], T_bar[None])
            p_map = np.einsum("bmij,mnj->bmni", T_hat[..., :3, :3], P_tag) + T_hat[..., None, :3, 3]
            y_pred, Zc, G = project_and_jacobian(T[:, None, None, :3, :3], T[:, None, None, :3, 3], p_map,
                                                 self.T_cv[:3, :3], self.T_cv[:3, 3], self.camera.K)
        front = (Zc > cfg.min_depth).all(axis=-1)
        behind = vis & ~front
        cand = self.enter_tags(ids, slot, vis & front, T_bar, Sigma)
        G = G.reshape(B, M, 8, 6) * cand[..., None, None]
        nu = np.where(cand[..., None, None], y_meas - y_pred, 0.0).reshape(B, M, 8)
        if self.corners:
            # d y / d d (B, M, 8, 12): corner k's 2x3 block d y_k / d p_k = G_k[:, :3] R_vi
            # (G's first three columns are d y / d q of the vehicle-frame point q = T_vi p).
            Ac = G.reshape(B, M, 4, 2, 6)[..., :3] @ T[:, None, None, :3, :3]
            blocks = np.zeros((B, M, 4, 2, 4, 3))
            for k in range(4):
                blocks[:, :, k, :, k] = Ac[:, :, k]
            Ep = blocks.reshape(B, M, 8, 12)
        else:
            Ep = G @ lie.adjoint(T, validate=False)[:, None]              # E' = G Ad(T_vi)
        Em = G @ self._Ad_vc if self.has_mount else None                  # d y / d e_m (B, M, 8, 6)
        D = self.P_joint.shape[-1]
        H = np.zeros((B, M, 8, D))
        H[..., :6] = G
        b_i, j_i = np.nonzero(cand)
        cols = self.layout.slot_columns(slot[b_i, j_i])                     # (n, ds)
        H[b_i[:, None, None], j_i[:, None, None], np.arange(8)[None, :, None], cols[:, None, :]] = Ep[b_i, j_i]
        if self.has_mount:
            H[..., self.mount_index:] = Em
        Pj = self.P_joint
        s2 = cfg.sigma_px ** 2
        eye8 = np.eye(8)
        empty = np.zeros((B, M), dtype=bool)
        if cfg.gating or cfg.nis or cfg.mode != "schmidt" or B < FAST_MIN_BATCH:
            PHt = Pj[:, None] @ np.swapaxes(H, -1, -2)                   # (B, M, D, 8)
            S_j = H @ PHt + s2 * eye8
            if B >= FAST_MIN_BATCH:
                w, _ = whiten(S_j, nu[..., None])                       # NIS = |L_S^-1 nu|^2
                nis_all = np.einsum("bmi,bmi->bm", w[..., 0], w[..., 0])
            else:
                nis_all = np.einsum("bmi,bmi->bm", nu, np.linalg.solve(S_j, nu[..., None])[..., 0])
            nis = np.where(cand, nis_all, np.nan)
        else:
            nis = np.full((B, M), np.nan)
        gated = cand & (nis_all > self._gate) if cfg.gating else empty
        used = cand & ~gated
        self.slot_seen[np.nonzero(cand)[0], slot[cand]] = self.step_count + 1
        self.step_count += 1
        if cfg.mode == "schmidt" and B >= FAST_MIN_BATCH:
            self._schmidt_sequential(G, Ep, Em, nu, slot, used, s2)
            self.n_updates += 1
            self.n_gated += int(gated.sum())
            self.n_behind += int(behind.sum())
            return UpdateResult(used, gated, nis, behind, ids=list(ids))

        # Stacked update over the used tags; unused tags have zero rows and zero innovation,
        # so they contribute nothing (each filter updates as if run alone).
        Hs = (H * used[..., None, None]).reshape(B, 8 * M, -1)
        nus = (nu * used[..., None]).reshape(B, 8 * M)
        self.P_joint, dx = kalman_update(Pj, Hs, nus, s2, consider_from=self.n_est if cfg.mode == "schmidt" else None)
        self._apply_correction(dx, T)
        if cfg.mode == "augmented":
            de = dx[:, self.layout.slot0:self.layout.mount_index].reshape(B * N, 6)
            self.T_it_hat = (lie.se3_exp(de) @ self.T_it_hat.reshape(B * N, 4, 4)).reshape(B, N, 4, 4)
        self.n_updates += 1
        self.n_gated += int(gated.sum())
        self.n_behind += int(behind.sum())
        return UpdateResult(used, gated, nis, behind, ids=list(ids))

    def _schmidt_sequential(self, G, Ep, Em, nu, slot, used, s2: float) -> None:
        """The stacked Schmidt update of :meth:`update_joint`, tag by tag
        (:func:`estimator.filter.update.schmidt_update_sequential`)."""
        cols = self.layout.slot_columns(np.maximum(slot, 0))                          # (B, M, ds)
        self.P_joint, dx = schmidt_update_sequential(self.P_joint, G, Ep, Em, nu, cols, used, s2, self.n_est,
                                                     self.mount_index)
        self._apply_correction(dx, self.T_vi)

    def tag_states(self, b: int = 0) -> dict:
        """The tag errors filter ``b`` holds: ``{tag_id: dict(eps (6,), Sigma_eps (6, 6),
        P_pe (6, 6), last_seen)}`` with eps = log(T_hat_it T_bar_it^-1) the world-frame left
        error of eq. [16] (zero in "schmidt") and Sigma_eps its covariance (the prior in
        "schmidt"). With consider="corners" the slot holds the corners' world displacements
        instead: ``dict(d (4, 3), Sigma_d (12, 12), P_pd (6, 12), last_seen)``, d their mean
        (the prior's). Empty outside the joint modes."""
        if not self.joint:
            return {}
        out = {}
        ds = self.slot_dim
        for s, tid in enumerate(self.slot_ids[b].tolist()):
            if tid < 0:
                continue
            i = self.layout.slot0 + ds * s
            cov, cross = self.P_joint[b, i:i + ds, i:i + ds].copy(), self.P_joint[b, :6, i:i + ds].copy()
            if self.corners:
                out[tid] = dict(d=self.corner_moments(tid)[0].copy(), Sigma_d=cov, P_pd=cross,
                                last_seen=int(self.slot_seen[b, s]))
                continue
            eps = lie.se3_log(self.T_it_hat[b, s] @ lie.se3_inverse(self.tagmap[tid].T_it), validate=False)
            out[tid] = dict(eps=eps, Sigma_eps=cov, P_pe=cross, last_seen=int(self.slot_seen[b, s]))
        return out

    def mount_state(self, b: int = 0) -> dict | None:
        """The camera-mount consider state of filter ``b``: ``dict(Sigma_m (6, 6), P_pm (6, 6))``
        (Sigma_m stays at ``FilterConfig.Sigma_mount``), or None without a mount state."""
        if not (self.joint and self.has_mount):
            return None
        m = self.mount_index
        return dict(Sigma_m=self.P_joint[b, m:, m:].copy(), P_pm=self.P_joint[b, :6, m:].copy())

    def update_detections(self, detections, camera: Camera | None = None, T_cv=None) -> UpdateResult:
        """Batch-1 update from detector output: objects with ``.tag_id`` and ``.corners``
        (4, 2) ideal pixels. Unknown ids are ignored and counted; an id seen twice in one
        frame is ambiguous and both are ignored. Before the filter is initialized, this
        initializes it by PnP (:func:`estimator.init.init_from_pnp`) instead of updating.
        ``camera``, ``T_cv``: the camera that took the frame (default: the filter's own)."""
        with self.viewpoint(camera, T_cv):
            return self._update_detections(detections)

    def _update_detections(self, detections) -> UpdateResult:
        if self.batch != 1:
            raise ValueError(f"update_detections: only for batch 1 (this filter has batch {self.batch})")
        seen: dict[int, np.ndarray] = {}
        dups: set[int] = set()
        n_unknown = 0
        for k, det in enumerate(detections):
            try:
                tid = int(det.tag_id)
                c = np.asarray(det.corners, dtype=float)
            except (AttributeError, TypeError, ValueError):
                raise ValueError(f"update_detections: detection {k} needs an integer .tag_id and "
                                 "(4, 2) .corners") from None
            if c.shape != (4, 2):
                raise ValueError(f"update_detections: tag id {tid}: corners must be (4, 2), got {c.shape}")
            if not np.all(np.isfinite(c)):
                raise ValueError(f"update_detections: tag id {tid}: corners are not finite")
            if tid not in self.tagmap:
                n_unknown += 1
                continue
            if tid in seen:
                dups.add(tid)
            seen[tid] = c
        for tid in dups:
            del seen[tid]
        self.n_unknown += n_unknown
        ids = sorted(seen)
        corners = np.stack([seen[i] for i in ids]) if ids else np.zeros((0, 4, 2))
        if not self.initialized:
            init = init_from_pnp(self.camera, self.tagmap, self.T_cv, ids, corners, self.config) if ids else None
            M = len(ids)
            res = UpdateResult(np.zeros((1, M), bool), np.zeros((1, M), bool), np.full((1, M), np.nan),
                               np.zeros((1, M), bool), n_unknown, len(dups), False, ids)
            if init is not None:
                self.initialize(*init)
                res.used[:] = True
                res.initialized = True
            return res
        res = self.update(ids, corners)
        res.n_unknown = n_unknown
        res.n_duplicate = len(dups)
        return res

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

import math

import numpy as np

from estimator import lie
from estimator.camera import Camera
from estimator.filter.config import UpdateResult
from estimator.filter.measurement import project_and_jacobian, project_flat
from estimator.filter.update import information_update, information_update_sqrt
from estimator.imu import ImuSamples
from estimator.init import init_from_pnp
from estimator.linalg import cholesky, whiten
from estimator.filter.base import _EYE6, FAST_MIN_BATCH, FilterBase
from estimator.filter.joint import JointUpdate

__all__ = ["TagEKF", "FAST_MIN_BATCH", "FilterBase", "JointUpdate"]


class TagEKF(JointUpdate):
    """B independent TIE-EKFs over the same camera, mount and tag map (eqs. [8]-[20])."""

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


    # ------------------------------------------------------------------ update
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


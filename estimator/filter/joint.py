"""The joint modes of the TIE-EKF (docs/schmidt.md): the tags in view as slots of the state,
entered at their prior, updated as consider ("schmidt") or estimated ("augmented") states;
the mount error as a consider state (``JointUpdate``)."""
from __future__ import annotations


import numpy as np

from estimator import lie
from estimator.filter.config import UpdateResult
from estimator.filter.consider import corner_displacement_moments
from estimator.filter.measurement import project_and_jacobian, project_flat
from estimator.filter.update import kalman_update, schmidt_update_sequential
from estimator.linalg import whiten
from estimator.tagmap import tag_corners
from estimator.filter.base import FAST_MIN_BATCH, FilterBase


class JointUpdate(FilterBase):
    """Slots, tag and mount states and the joint update of :class:`estimator.filter.tagekf.TagEKF`."""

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


"""The bundle adjustment's least-squares problem, its solver and its covariance (estimator/survey.py).

:class:`Problem` stacks the whitened residuals around reference poses, both kinds perturbed
on the left (``T = exp(d^) T_ref``, eq. [5]): the corner measurements of eq. [12] (ideal
pinhole pixels) over ``sigma_px``, the priors ``W (log(T T_bar^-1))`` of the tags of an
existing map and the measured points ``(T_it p_tag - p_map) / sigma``. Its :meth:`Problem.sparsity`
is the Jacobian's pattern (a corner depends on one camera and one tag only), from which
``scipy.optimize.least_squares`` takes finite differences in a dozen column groups
(:func:`solve`). :func:`tag_marginals` is the tags' block of ``(J^T J)^-1`` at the solution,
the cameras eliminated by their Schur complement: the surveyed tags' Sigma_tau.
"""
from __future__ import annotations

import math

import numpy as np

from estimator import lie
from estimator.smoother import PRIOR_FLOOR
from estimator.tagmap import tag_corners

#: Huber threshold of the whitened corner residual (in sigma_px).
HUBER_SCALE = 3.0

class Problem:
    """The stacked residual of the adjustment around reference poses (left perturbations)."""

    def __init__(self, K, keyframes, sizes, tag_ids, cam_ids, T_it0, T_ci0, priors, sigma_px, points=(),
                 aux_scale: float = 1.0):
        self.K = np.asarray(K, float)
        self.tag_ids = list(tag_ids)              # free tags (optimised), in parameter order
        self.cam_ids = list(cam_ids)
        self.tcol = {i: n for n, i in enumerate(self.tag_ids)}
        self.ccol = {k: n for n, k in enumerate(self.cam_ids)}
        self.T_it0 = {i: T_it0[i] for i in T_it0}     # every posed tag (fixed ones stay put)
        self.T_ci0 = {k: T_ci0[k] for k in self.cam_ids}
        self.sigma_px = float(sigma_px)
        # the prior and point rows times this: sigma_px is only the corners' assumed noise, and
        # these rows must weigh against the corners as their sigma against the corners' real one
        self.aux_scale = float(aux_scale)
        self.priors = {i: p for i, p in priors.items() if i in self.tcol and not p.fixed}
        rows_t, rows_c, P, y, obs_id = [], [], [], [], []
        for k in self.cam_ids:
            for i, c in keyframes[k].items():
                if i not in self.T_it0:
                    continue
                obs_id.append((k, i))
                rows_t.append(self.tcol.get(i, -1))
                rows_c.append(self.ccol[k])
                P.append(tag_corners(sizes[i]))
                y.append(c)
        self.obs = obs_id
        self.o_tag = np.array(rows_t, int)
        self.o_cam = np.array(rows_c, int)
        self.P = np.array(P).reshape(-1, 4, 3)
        self.y = np.array(y).reshape(-1, 4, 2)
        # The corners' fixed poses: tag -> map of each observation's tag at its reference.
        self.T_ref_tag = np.array([self.T_it0[i] for _, i in obs_id]).reshape(-1, 4, 4)
        self.T_ref_cam = np.array([self.T_ci0[k] for k in self.cam_ids]).reshape(-1, 4, 4)
        self.n_tag = 6 * len(self.tag_ids)
        self.n = self.n_tag + 6 * len(self.cam_ids)
        self.W_prior = {}
        for i, p in self.priors.items():
            S = p.Sigma + np.diag([PRIOR_FLOOR[0] ** 2] * 3 + [PRIOR_FLOOR[1] ** 2] * 3)
            L = np.linalg.cholesky(0.5 * (S + S.T))
            self.W_prior[i] = np.linalg.inv(L)       # whitening: r = L^-1 log(T T_bar^-1)
        self.m_corner = 8 * len(self.obs)
        self.points = [p for p in points if p.tag_id in self.tcol]
        self.pt_col = np.array([self.tcol[p.tag_id] for p in self.points], int)
        self.pt_local = np.array([p.p_tag for p in self.points], float).reshape(-1, 3)
        self.pt_map = np.array([p.p_map for p in self.points], float).reshape(-1, 3)
        self.pt_sigma = np.array([p.sigma for p in self.points], float)
        self.m = self.m_corner + 6 * len(self.priors) + 3 * len(self.points)

    def poses(self, x):
        dt = x[:self.n_tag].reshape(-1, 6)
        dc = x[self.n_tag:].reshape(-1, 6)
        T_tag = {i: self.T_it0[i] for i in self.T_it0}
        if len(self.tag_ids):
            Tt = lie.se3_exp(dt) @ np.array([self.T_it0[i] for i in self.tag_ids])
            for n, i in enumerate(self.tag_ids):
                T_tag[i] = Tt[n]
        Tc = lie.se3_exp(dc) @ self.T_ref_cam if len(self.cam_ids) else np.zeros((0, 4, 4))
        return T_tag, {k: Tc[n] for n, k in enumerate(self.cam_ids)}

    def residual(self, x):
        dt = x[:self.n_tag].reshape(-1, 6)
        dc = x[self.n_tag:].reshape(-1, 6)
        # one identity after the free tags' updates: the fixed tags' (index -1)
        Et = np.concatenate([lie.se3_exp(dt).reshape(-1, 4, 4), np.eye(4)[None]])
        Ec = lie.se3_exp(dc)
        T_it = Et[self.o_tag] @ self.T_ref_tag                    # (O, 4, 4)
        T_ci = Ec[self.o_cam] @ self.T_ref_cam[self.o_cam]       # (O, 4, 4)
        T_ct = T_ci @ T_it
        p = np.einsum("oij,onj->oni", T_ct[:, :3, :3], self.P) + T_ct[:, None, :3, 3]
        K = self.K
        u = K[0, 0] * p[..., 0] / p[..., 2] + K[0, 1] * p[..., 1] / p[..., 2] + K[0, 2]
        v = K[1, 1] * p[..., 1] / p[..., 2] + K[1, 2]
        r = (np.stack([u, v], axis=-1) - self.y).reshape(-1) / self.sigma_px
        parts = [r]
        for i, prior in self.priors.items():
            n = self.tcol[i]
            T = Et[n] @ self.T_it0[i]
            parts.append(self.aux_scale * (self.W_prior[i] @ lie.se3_log(T @ lie.se3_inverse(prior.T_it, validate=False),
                                                                          validate=False)))
        if self.points:
            T = Et[self.pt_col] @ np.array([self.T_it0[self.tag_ids[n]] for n in self.pt_col])
            q = np.einsum("pij,pj->pi", T[:, :3, :3], self.pt_local) + T[:, :3, 3]
            parts.append(self.aux_scale * ((q - self.pt_map) / self.pt_sigma[:, None]).reshape(-1))
        return np.concatenate(parts) if len(parts) > 1 else r

    def sparsity(self):
        from scipy.sparse import lil_matrix

        S = lil_matrix((self.m, self.n), dtype=np.int8)
        for o in range(len(self.obs)):
            rows = slice(8 * o, 8 * o + 8)
            c = self.n_tag + 6 * self.o_cam[o]
            S[rows, c:c + 6] = 1
            if self.o_tag[o] >= 0:
                t = 6 * self.o_tag[o]
                S[rows, t:t + 6] = 1
        for n, i in enumerate(self.priors):
            S[self.m_corner + 6 * n:self.m_corner + 6 * n + 6, 6 * self.tcol[i]:6 * self.tcol[i] + 6] = 1
        m0 = self.m_corner + 6 * len(self.priors)
        for n, c in enumerate(self.pt_col):
            S[m0 + 3 * n:m0 + 3 * n + 3, 6 * c:6 * c + 6] = 1
        return S.tocsr()


def solve(problem: Problem, progress=None, max_nfev: int = 200, loss: str = "huber"):
    from scipy.optimize import least_squares

    res = least_squares(problem.residual, np.zeros(problem.n), jac_sparsity=problem.sparsity(),
                        loss=loss, f_scale=HUBER_SCALE, x_scale="jac", tr_solver="lsmr",
                        method="trf", max_nfev=max_nfev, tr_options=dict(atol=1e-10, btol=1e-10), xtol=1e-8, ftol=1e-8, gtol=1e-8,
                        verbose=0)
    if progress:
        progress(f"adjustment: {res.nfev} evaluations, cost {res.cost:.1f}, {res.message}")
    return res


def tag_marginals(J, n_tag: int, n_cam: int, corner_rows: int, v: float, aux_scale: float = 1.0) -> np.ndarray:
    """Tag-block covariance (n_tag, n_tag) of the whitened Jacobian J (sparse, m x n), the
    corner rows' noise scaled by the variance factor v (the other rows, priors and points,
    divided by the ``aux_scale`` they were weighted with): the camera blocks eliminated by
    their Schur complement (the cameras are independent given the tags)."""
    from scipy import sparse

    J = sparse.csr_matrix(J)
    scale = np.full(J.shape[0], 1.0 / aux_scale)
    scale[:corner_rows] = 1.0 / math.sqrt(v)
    J = sparse.diags(scale) @ J
    H = (J.T @ J).tocsr()
    Htt = H[:n_tag, :n_tag].toarray()
    if n_cam == 0:
        return np.linalg.inv(Htt)
    Htc = H[:n_tag, n_tag:].toarray()                      # (n_tag, 6 n_cam)
    Hcc = H[n_tag:, n_tag:]
    blocks = np.empty((n_cam, 6, 6))
    for k in range(n_cam):
        blocks[k] = Hcc[6 * k:6 * k + 6, 6 * k:6 * k + 6].toarray()
    # pseudo-inverses: a keyframe whose corners the robust loss all but dropped has a
    # (numerically) singular block, and carries no information on the tags
    inv = np.linalg.pinv(blocks, rcond=1e-12, hermitian=True)
    Htc3 = Htc.reshape(n_tag, n_cam, 6)
    S = Htt - np.einsum("tki,kij,skj->ts", Htc3, inv, Htc3)
    S = 0.5 * (S + S.T)
    return np.linalg.pinv(S, rcond=1e-12, hermitian=True)

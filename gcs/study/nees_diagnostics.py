"""Where does the filters' remaining over-confidence come from? NEES by error kind.

The study behind ``tools/nees_diagnostics.py`` (its command line, :func:`main`):

    python tools/nees_diagnostics.py [--runs 100] [--steps 600] [--seed 5] [--modes ...]
    python tools/nees_diagnostics.py --variants [--scenario 3dc] [--level extreme] [--runs 100] [--steps 600]

(docs/design/results.md runs the variants with --runs 400 --steps 1800, the Monte Carlo's size.)

SLS flights (no video: simulated corners), B runs each, tags perturbed once per run by one
kind of installation error at a time (stated in each tag's own frame, about its centre),
then TIE-EKF, Schmidt with first-order tag consider states (``schmidt-pose``: eps_tau, eq.
[18b]), Schmidt with corner consider states (``schmidt``, the default: the moments of the
exact corner displacements) and the fully augmented filter on the same numbers (``FILTERS``).
Prints the average 6-dof NEES (95 % band 5.34-6.70 for 100 runs), its position and rotation
3-dof parts (expected 3 each) and the mean position RMSE.

``--variants``: one scenario and installation level, the truth or the filter changed one
way at a time to take one nonlinearity out (:func:`variant_flights`): the tags moved to first order
(corners p + A eps, the model of eq. [18b]); the corner pixels linear in the corners'
displacement at the true pose (no projection curvature in d); which tags are measured
decided from the nominal map (no selection by the displacement); the filter's Jacobians
taken at the true pose (an oracle: no linearisation error in the pose, nor in the pose x tag
cross term; diagnostics only: the oracle needs the truth); the linear pixels and the oracle
together, then also with the nominal map's visibility (a truth linear in pose and
displacement, measured regardless of the displacement). Two more rows keep the truth and
change the update: iterated in the pose (Gauss-Newton, :class:`_IteratedEKF`), the
second-order divided-difference update (:class:`_DividedDifferenceEKF`) and consider states
quadratic in the displacement (:class:`_QuadraticConsiderEKF`; both corner filter only).
"""
from __future__ import annotations

import argparse
import copy
from typing import Any
from dataclasses import replace

import numpy as np

from estimator import lie
from estimator.filter import (FilterConfig, TagEKF, UpdateResult, corner_displacement_moments,
                              corner_displacement_nodes, project_flat)
from estimator.linalg import sym
from estimator.tagmap import covariance_tag_to_world, tag_corners
from link.fakevehicle.scenario import (InstallSpec, install_sigma, load_scenario, sample_tag_poses,
                                       simulate_measurements, tagmap_with_install)


def simulate_flights(sc, install: InstallSpec, n_steps: int, B: int, seed: int = 0, t0: float = 0.0) -> dict:
    """Truth, noisy twists and corners of B flights of scenario ``sc`` whose tags are
    perturbed once per flight by ``install`` (eq. [16]); the TIE map carries its Sigma_tau."""
    rng = np.random.default_rng(seed)
    ids = sc.tagmap.ids
    T_bar, _, sizes = sc.tagmap.arrays(ids)
    dt = 1.0 / sc.rate_hz
    T_tags = np.broadcast_to(T_bar, (B,) + T_bar.shape).copy()
    cols = [ids.index(i) for i in install.ids]
    T_tags[:, cols] = sample_tag_poses(sc.tagmap, install.ids, install.Sigma, rng, B)
    t = t0 + np.arange(n_steps + 1) * dt
    T_true = sc.trajectory.pose(t)
    v, w = sc.trajectory.twist(t[:-1] + 0.5 * dt)
    v = v[:, None] + sc.sigma_v * rng.standard_normal((n_steps, B, 3))
    w = w[:, None] + sc.sigma_w * rng.standard_normal((n_steps, B, 3))
    c, vis = simulate_measurements(sc.camera, sc.T_cv, T_true[1:, None], T_tags[None], sizes, sc.sigma_px, rng)
    d0 = rng.standard_normal((B, 6)) @ np.linalg.cholesky(sc.P0).T
    return dict(T_true=T_true, T_tags=T_tags, v=v, w=w, c=c, vis=vis, T0=lie.se3_exp(d0) @ T_true[0],
                tagmap=tagmap_with_install(sc.tagmap, install))


class _OracleEKF(TagEKF):
    """A Schmidt filter whose update is linearised at the true pose ``T_star`` (B, 4, 4), set
    before each update: prediction h(T*) + G* log(T_hat T*^-1), Jacobians G*, E'* at T*, the
    correction applied to the filter's own pose. Diagnostics only (it needs the truth)."""

    T_star: np.ndarray | None = None

    def update_joint(self, ids, y_meas, vis):
        T_hat, Ts = self.T_vi.copy(), self.T_star
        B, M = self.batch, len(ids)
        p_mean = self.joint_tag_arrays(ids)[3]
        G = project_flat(Ts[:, :3, :3], Ts[:, :3, 3], p_mean.reshape(-1, 3), self.T_cv[:3, :3], self.T_cv[:3, 3],
                         self.camera.K)[2].reshape(B, M, 4, 2, 6)
        delta = lie.se3_log(T_hat @ lie.se3_inverse(Ts))
        self.T_vi = Ts.copy()
        res = super().update_joint(ids, y_meas - np.einsum("bmkij,bj->bmki", G, delta), vis)
        self.T_vi = lie.se3_exp(lie.se3_log(self.T_vi @ lie.se3_inverse(Ts))) @ T_hat
        return res


class _IteratedEKF(_OracleEKF):
    """A Schmidt filter whose update is iterated in the pose (Gauss-Newton, ``iterations``
    linearisations): each pass is :class:`_OracleEKF`'s update from the same prior, linearised
    at the previous pass's posterior pose instead of the truth; the corners stay at their
    prior mean (re-linearising them at one frame's posterior was tried: far worse)."""

    iterations = 3
    # everything the joint update changes (TagEKF.update_joint, enter_tags)
    _STATE = ("P_joint", "T_vi", "T_it_hat", "slot_ids", "slot_seen", "step_count", "n_updates", "n_gated",
              "n_behind", "n_marginalised")

    def update_joint(self, ids, y_meas, vis):
        if self.config.mode != "schmidt":
            raise ValueError(f"_IteratedEKF: a Schmidt filter, got mode {self.config.mode!r}")
        prior = {k: copy.deepcopy(getattr(self, k)) for k in self._STATE}
        self.T_star = self.T_vi.copy()
        for i in range(self.iterations):
            if i:
                for k, v in prior.items():
                    setattr(self, k, copy.deepcopy(v))
            res = super().update_joint(ids, y_meas, vis)
            self.T_star = self.T_vi.copy()
        return res


def _enter_frame(f: TagEKF, ids, vis, Sigma):
    """What the diagnostic Schmidt updates do before their algebra, as TagEKF.update_joint:
    the mean corners p_mean (M, 4, 3), the tags' slots (B, M) (tags entering take one, at
    prior ``Sigma``), which tags are in front of the camera and used, and the projection
    (y0 (B, M*4, 2), G (B, M*4, 2, 6)) at the filter's pose."""
    B, M = f.batch, len(ids)
    T_bar, _, _, p_mean = f.joint_tag_arrays(ids)
    slot = f.find_slots(ids)
    T = f.T_vi
    y0, Z, G = project_flat(T[:, :3, :3], T[:, :3, 3], p_mean.reshape(-1, 3), f.T_cv[:3, :3], f.T_cv[:3, 3],
                            f.camera.K)
    front = (Z.reshape(B, M, 4) > f.config.min_depth).all(-1)
    cand = f.enter_tags(ids, slot, vis & front, T_bar, Sigma)
    f.slot_seen[np.nonzero(cand)[0], slot[cand]] = f.step_count + 1
    f.step_count += 1
    return p_mean, slot, front, cand, (y0, G)


def _schmidt_step(f: TagEKF, Pxy, S, nu, used, behind, ids) -> UpdateResult:
    """The stacked Schmidt step of the diagnostic updates, given the joint state's cross
    covariance with the stacked pixels Pxy (B, D, m), their covariance S (B, m, m) and the
    innovation nu (B, m): the optimal update of P_pp and P_pe, P_ee put back to the prior, the
    pose moved by the gain's pose rows (the filter's left perturbation)."""
    K = np.swapaxes(np.linalg.solve(S, np.swapaxes(Pxy, -1, -2)), -1, -2)
    P = f.P_joint - K @ np.swapaxes(Pxy, -1, -2)
    c0 = f.n_est
    P[:, c0:, c0:] = f.P_joint[:, c0:, c0:]
    f.P_joint = sym(P)
    f.T_vi = lie.se3_exp((K[:, :6] @ nu[..., None])[..., 0]) @ f.T_vi
    f.n_updates += 1
    f.n_behind += int(behind.sum())
    return UpdateResult(used, np.zeros_like(used), np.full(used.shape, np.nan), behind, ids=list(ids))


class _DividedDifferenceEKF(TagEKF):
    """A Schmidt filter (corner consider states, no mount state) with the second-order
    divided-difference update (DD2, Norgaard et al. 2000) in place of the Jacobians: 2D + 1
    points x_0 +- h L_i (P_joint = L L^T, h^2 = 3) over the whole joint state, the pose
    perturbed as exp(dxi^) T_hat and the corners as p + E[d] + dd; predicted mean
    y_0 + sum_i (y_i+ + y_i- - 2 y_0) / (2 h^2), P_yy = S1 S1^T + S2 S2^T with
    S1_i = (y_i+ - y_i-) / (2h) and S2_i = sqrt(h^2 - 1) (y_i+ + y_i- - 2 y_0) / (2 h^2), P_xy = L S1.
    The Schmidt step as in the filter: the optimal update of P_pp and P_pe, P_ee put back to
    the prior, only the pose moved. Stacked over the tags, no gating (diagnostics only)."""

    h2 = 3.0

    def update_joint(self, ids, y_meas, vis):
        if not self.corners or self.has_mount or self.config.gating:
            raise ValueError("_DividedDifferenceEKF: corner consider states, no mount state, no gating only")
        B, M = self.batch, len(ids)
        p_mean, slot, front, cand, _ = _enter_frame(self, ids, vis, self.joint_tag_arrays(ids)[1])
        T = self.T_vi
        Pj = self.P_joint
        D = Pj.shape[-1]
        h = np.sqrt(self.h2)
        # a corner block has rank 6 of 12 (four corners of one rigid tag): 1e-12 (1 um^2) jitter
        Lt = np.swapaxes(np.linalg.cholesky(Pj + 1e-12 * np.eye(D)), -1, -2)          # rows: columns of L
        dev = np.concatenate([np.zeros((B, 1, D)), h * Lt, -h * Lt], axis=1)           # (B, 2D + 1, D)
        n = dev.shape[1]
        Tp = lie.se3_exp(dev[..., :6].reshape(-1, 6)).reshape(B, n, 4, 4) @ T[:, None]
        cols = self.layout.slot_columns(np.maximum(slot, 0))                           # (B, M, 12)
        dd = np.take_along_axis(dev[:, :, None, :], cols[:, None], axis=3).reshape(B, n, M, 4, 3)
        y = self.camera.project_ideal(lie.transform_points((self.T_cv @ Tp)[:, :, None, None],
                                                           p_mean + dd)).reshape(B, n, M, 8)
        y0, yp, ym = y[:, 0], y[:, 1:D + 1], y[:, D + 1:]
        c = cand[:, None, :, None]
        curv = yp + ym - 2.0 * y0[:, None]
        S1 = np.where(c, (yp - ym) / (2.0 * h), 0.0).reshape(B, D, 8 * M)
        S2 = np.where(c, curv * np.sqrt(self.h2 - 1.0) / (2.0 * self.h2), 0.0).reshape(B, D, 8 * M)
        y_bar = y0 + curv.sum(1) / (2.0 * self.h2)
        S = np.swapaxes(S1, -1, -2) @ S1 + np.swapaxes(S2, -1, -2) @ S2 + self.config.sigma_px ** 2 * np.eye(8 * M)
        nu = np.where(cand[..., None], y_meas.reshape(B, M, 8) - y_bar, 0.0).reshape(B, 8 * M)
        return _schmidt_step(self, np.swapaxes(Lt, -1, -2) @ S1, S, nu, cand, vis & ~front, ids)


#: vech order of a corner's 3x3 displacement outer product
_VECH = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


def quadratic_corner_moments(T_it, Sigma_tau, size, points: int = 5):
    """Per tag: E[d] (4, 3), the corners' displacement covariances S_k (4, 3, 3), and the
    covariance (36, 36) of s = [dd (12); z (24)], dd = d - E[d], z_k = vech(dd_k dd_k^T - S_k)
    (:data:`_VECH` order, corner by corner), on the exact map by the quadrature of
    :func:`estimator.filter.corner_displacement_nodes` (``points`` per axis: z is of degree 2)."""
    nodes = corner_displacement_nodes(T_it, Sigma_tau, size, points)
    if nodes is None:
        return np.zeros((4, 3)), np.zeros((4, 3, 3)), np.zeros((36, 36))
    d, wz = nodes
    mu = np.einsum("n,nki->ki", wz, d)
    dd = d - mu
    S_k = np.einsum("n,nki,nkj->kij", wz, dd, dd)
    z = np.stack([dd[..., a] * dd[..., b] - S_k[None, :, a, b] for a, b in _VECH], -1)       # (n, 4, 6)
    x = np.concatenate([dd.reshape(-1, 12), z.reshape(-1, 24)], axis=1)
    return mu, S_k, sym((x * wz[:, None]).T @ x)


def pinhole_hessian(K, T_ci, p) -> np.ndarray:
    """Second derivatives (..., 2, 3, 3) of the ideal pixel of world point p (..., 3) seen
    from T_ci (..., 4, 4) (broadcast): with c = R_ci p + t_ci, u = (fx c_x + s c_y) / c_z + cx
    and v = fy c_y / c_z + cy, H = R_ci^T (d^2 [u, v] / dc^2) R_ci."""
    T_ci = np.asarray(T_ci, dtype=float)
    R = T_ci[..., :3, :3]
    c = lie.transform_points(T_ci, p)
    iz2, iz3 = 1.0 / c[..., 2] ** 2, 1.0 / c[..., 2] ** 3
    H = np.zeros(c.shape[:-1] + (2, 3, 3))
    for r, terms in ((0, ((0, K[0, 0]), (1, K[0, 1]))), (1, ((1, K[1, 1]),))):
        for a, f in terms:                              # f c_a / c_z: d2 / dc_a dc_z and d2 / dc_z^2
            H[..., r, a, 2] -= f * iz2
            H[..., r, 2, a] -= f * iz2
            H[..., r, 2, 2] += 2.0 * f * c[..., a] * iz3
    return np.einsum("...ai,...rac,...cj->...rij", R, H, R)


class _QuadraticConsiderEKF(TagEKF):
    """A Schmidt filter whose consider slot carries, besides a tag's corner displacements dd
    (12), their squares z_k = vech(dd_k dd_k^T - S_k) (24; :func:`quadratic_corner_moments`):
    the pixels to second order in the displacement, y_k = pi(p_k + E[d_k]) + 1/2 tr(H_k S_k)
    + J_k dd_k + Hz_k z_k, with H_k = R_ci^T (d^2 pi / dc^2) R_ci the pinhole's Hessian in the
    world point, are linear in (dd, z), and z is as fixed over the flight as dd, so the
    curvature term is a consider state like the displacement instead of fresh noise. Stacked
    update, no gating, no mount state (diagnostics only)."""

    SLOT = 36

    def __init__(self, camera, tagmap, T_cv, config=None, batch: int = 1):
        super().__init__(camera, tagmap, T_cv, config, batch)
        if not self.corners or self.has_mount or self.config.gating:
            raise ValueError("_QuadraticConsiderEKF: corner consider states, no mount state, no gating only")
        self.slot_dim = self.SLOT
        self.layout = replace(self.layout, slot_dim=self.SLOT)
        D = self.layout.dim
        self.P_joint = np.zeros((self.batch, D, D))
        self._quad: dict[int, tuple] = {}

    def _quadratic(self, tag_id: int):
        hit = self._quad.get(tag_id)
        if hit is None:
            t = self.tagmap[tag_id]
            hit = self._quad[tag_id] = quadratic_corner_moments(t.T_it, t.Sigma, t.size)
        return hit

    def update_joint(self, ids, y_meas, vis):
        B, M = self.batch, len(ids)
        S_k = np.stack([self._quadratic(i)[1] for i in ids])           # (M, 4, 3, 3)
        Sigma = np.stack([self._quadratic(i)[2] for i in ids])         # (M, 36, 36)
        p_mean, slot, front, cand, (y0, G) = _enter_frame(self, ids, vis, Sigma)   # p_mean: nominal + E[d]
        T = self.T_vi
        Hp = pinhole_hessian(self.camera.K, (self.T_cv @ T)[:, None, None], p_mean[None])  # (B, M, 4, 2, 3, 3)
        y_pred = y0.reshape(B, M, 4, 2) + 0.5 * np.einsum("bmkrij,mkij->bmkr", Hp, S_k)
        J = G.reshape(B, M, 4, 2, 6)[..., :3] @ T[:, None, None, :3, :3]                  # d y_k / d p_k
        Hz = np.stack([(0.5 if a == b else 1.0) * Hp[..., a, b] for a, b in _VECH], -1)    # (B, M, 4, 2, 6)
        E = np.zeros((B, M, 4, 2, self.SLOT))
        for k in range(4):
            E[:, :, k, :, 3 * k:3 * k + 3] = J[:, :, k]
            E[:, :, k, :, 12 + 6 * k:18 + 6 * k] = Hz[:, :, k]
        D = self.P_joint.shape[-1]
        Hs = np.zeros((B, M, 8, D))
        Hs[..., :6] = G.reshape(B, M, 8, 6)
        b_i, j_i = np.nonzero(cand)
        cols = self.layout.slot_columns(slot[b_i, j_i])
        Hs[b_i[:, None, None], j_i[:, None, None], np.arange(8)[None, :, None], cols[:, None, :]] = \
            E.reshape(B, M, 8, self.SLOT)[b_i, j_i]
        Hs = (Hs * cand[..., None, None]).reshape(B, 8 * M, D)
        nu = np.where(cand[..., None], y_meas.reshape(B, M, 8) - y_pred.reshape(B, M, 8), 0.0).reshape(B, 8 * M)
        PHt = self.P_joint @ np.swapaxes(Hs, -1, -2)
        return _schmidt_step(self, PHt, Hs @ PHt + self.config.sigma_px ** 2 * np.eye(8 * M), nu, cand,
                             vis & ~front, ids)


#: Schmidt update variants of :func:`nees_and_rmse`: "linear" is the filter's own.
UPDATES = {"linear": TagEKF, "oracle": _OracleEKF, "iterated": _IteratedEKF, "dd2": _DividedDifferenceEKF,
           "quadratic": _QuadraticConsiderEKF}


def nees_and_rmse(sc, cfg: FilterConfig, fl: dict, split: bool = False, update: str = "linear"):
    """(average 6-dof NEES, mean position RMSE) of the B filters of ``fl``; with ``split``
    also the position and rotation 3-dof NEES; ``update`` (:data:`UPDATES`, all but "linear"
    "schmidt" only): "oracle" Jacobians at the true pose (:class:`_OracleEKF`), "iterated"
    Gauss-Newton in the pose (:class:`_IteratedEKF`), "dd2" the divided-difference update
    (:class:`_DividedDifferenceEKF`: corner consider states, no mount state, no gating),
    "quadratic" consider states quadratic in the displacement (:class:`_QuadraticConsiderEKF`,
    same restrictions)."""
    if update not in UPDATES:
        raise ValueError(f"nees_and_rmse: update must be one of {', '.join(UPDATES)}, got {update!r}")
    if update != "linear" and cfg.mode != "schmidt":
        raise ValueError(f"nees_and_rmse: the {update} update is a Schmidt filter's, got mode {cfg.mode!r}")
    oracle = update == "oracle"
    B = fl["T0"].shape[0]
    n = len(fl["v"])
    ids = sc.tagmap.ids
    dt = 1.0 / sc.rate_hz
    f = UPDATES[update](sc.camera, fl["tagmap"], sc.T_cv, cfg, batch=B)
    f.initialize(fl["T0"], np.broadcast_to(sc.P0, (B, 6, 6)))
    nees, nees_p, nees_r, se = np.zeros(B), np.zeros(B), np.zeros(B), np.zeros(B)

    def q(e, P):
        return np.einsum("bi,bi->b", e, np.linalg.solve(P, e[..., None])[..., 0])

    for k in range(n):
        f.predict(dt, fl["v"][k], fl["w"][k], sc.Sigma_twist)
        T = fl["T_true"][k + 1]
        if oracle and isinstance(f, _OracleEKF):
            f.T_star = np.broadcast_to(T, (B, 4, 4)).copy()
        f.update(ids, fl["c"][k], fl["vis"][k])
        e = lie.se3_log(T @ lie.se3_inverse(f.T_vi))
        P = f.P
        nees += q(e, P)
        if split:
            nees_p += q(e[:, :3], P[:, :3, :3])
            nees_r += q(e[:, 3:], P[:, 3:, 3:])
        p_est = -np.einsum("bji,bj->bi", f.T_vi[:, :3, :3], f.T_vi[:, :3, 3])
        se += ((p_est - (-T[:3, :3].T @ T[:3, 3])) ** 2).sum(-1)
    out: tuple[float, ...] = (float((nees / n).mean()), float(np.sqrt(se / n).mean()))
    if split:
        out += (float((nees_p / n).mean()), float((nees_r / n).mean()))
    return out


def tag_frame_level(sc, sigma_xyz, sigma_rpy_deg) -> InstallSpec:
    """All tags perturbed by the same per-axis sigmas in each tag's own frame."""
    S = install_sigma(sigma_xyz, sigma_rpy_deg)
    ids = tuple(sc.tagmap.ids)
    return InstallSpec("diag", ids, np.stack([covariance_tag_to_world(sc.tagmap[i].T_it, S) for i in ids]))


#: The filters compared, by name: FilterConfig keywords.
FILTERS: dict[str, dict[str, Any]] = {"tie": dict(mode="tie"), "schmidt-pose": dict(mode="schmidt", consider="pose"),
           "schmidt": dict(mode="schmidt"), "augmented": dict(mode="augmented")}

CASES = {
    "in-plane 5 cm": ([0.05, 0.05, 0.0], [0.0, 0.0, 0.0]),
    "out of plane 5 cm": ([0.0, 0.0, 0.05], [0.0, 0.0, 0.0]),
    "about the normal 5 deg": ([0.0, 0.0, 0.0], [0.0, 0.0, 5.0]),
    "about the normal 2.5 deg": ([0.0, 0.0, 0.0], [0.0, 0.0, 2.5]),
    "in-plane 2.5 cm + 2.5 deg": ([0.025, 0.025, 0.0], [0.0, 0.0, 2.5]),
    "in-plane 5 cm + 5 deg": ([0.05, 0.05, 0.0], [0.0, 0.0, 5.0]),
}


def _true_corners(sc, fl):
    """World corners (B, M, 4, 3) of the true tags of ``fl`` and their nominal ones (M, 4, 3)."""
    T_bar, _, sizes = sc.tagmap.arrays(sc.tagmap.ids)
    P = tag_corners(1.0)[None] * sizes[:, None, None]
    p_true = np.einsum("bmij,mnj->bmni", fl["T_tags"][..., :3, :3], P) + fl["T_tags"][..., None, :3, 3]
    return p_true, np.einsum("mij,mnj->mni", T_bar[:, :3, :3], P) + T_bar[:, None, :3, 3]


def _pixels(sc, T_vi, p):
    """Ideal pixels (..., 2) of map points p seen from T_vi (broadcast), as the simulator does."""
    return sc.camera.project_ideal(lie.transform_points(sc.T_cv @ T_vi, p))


def variant_flights(sc, fl: dict, seed: int = 0) -> dict:
    """The flights of ``fl`` with one nonlinearity taken out of the truth each (VARIANTS):
    name -> (flights, update), ``update`` a key of :data:`UPDATES`; the last rows keep the
    truth and change the filter's update instead."""

    rng = np.random.default_rng(seed + 17)
    T_true = fl["T_true"][1:, None, None, None]                                  # (n, 1, 1, 1, 4, 4)
    p_true, p_bar = _true_corners(sc, fl)
    out = {"as simulated": (fl, "linear")}
    # tags moved to first order: p + A eps (eps = log(T_it T_bar^-1)), the model of eq. [18b]
    T_bar = sc.tagmap.arrays(sc.tagmap.ids)[0]
    eps = lie.se3_log(fl["T_tags"] @ lie.se3_inverse(T_bar)[None])              # (B, M, 6)
    p_lin = p_bar + eps[..., None, :3] + np.cross(eps[..., None, 3:], p_bar)
    uv = _pixels(sc, T_true, p_lin[None])
    noise = sc.sigma_px * rng.standard_normal(uv.shape)
    out["tags moved to first order"] = (dict(fl, c=np.where(fl["vis"][..., None, None], uv + noise, 0.0)), "linear")
    # corner pixels linear in the displacement d at the true pose, about the filter's mean
    # corners: y(p + d) = y(p) + (d y / d q) R_vi d, d y / d q the first columns of the filter's G
    _, Sigma, sizes = fl["tagmap"].arrays(sc.tagmap.ids)
    pm = p_bar + corner_displacement_moments(T_bar, Sigma, sizes)[0]
    Tt = fl["T_true"][1:]
    y0, _, G = project_flat(Tt[:, :3, :3], Tt[:, :3, 3], pm.reshape(-1, 3), sc.T_cv[:3, :3], sc.T_cv[:3, 3],
                            sc.camera.K)
    n, M = len(Tt), len(p_bar)
    J = (G[..., :3] @ Tt[:, None, :3, :3]).reshape(n, M, 4, 2, 3)                 # d pixel / d p
    ylin = y0.reshape(n, 1, M, 4, 2) + np.einsum("nmkij,bmkj->nbmki", J, p_true - pm)
    out["pixels linear in d"] = (dict(fl, c=np.where(fl["vis"][..., None, None], ylin + noise, 0.0)), "linear")
    # which tags are measured decided by the nominal map (corners outside the image kept)
    _, vis_nom = simulate_measurements(sc.camera, sc.T_cv, fl["T_true"][1:, None], T_bar[None, None], sizes, 0.0, rng)
    uv = _pixels(sc, T_true, p_true[None])
    out["visibility from the nominal map"] = (dict(fl, c=uv + noise, vis=np.broadcast_to(vis_nom, fl["vis"].shape)),
                                              "linear")
    out["Jacobians at the true pose"] = (fl, "oracle")
    out["pixels linear in d + Jacobians at the true pose"] = (out["pixels linear in d"][0], "oracle")
    vis_n = out["visibility from the nominal map"][0]["vis"]
    out["... + visibility from the nominal map"] = (dict(fl, c=np.where(vis_n[..., None, None], ylin + noise, 0.0),
                                                         vis=vis_n), "oracle")
    out["update iterated in the pose (3 linearisations)"] = (fl, "iterated")
    out["divided-difference update (DD2)"] = (fl, "dd2")
    out["quadratic consider states (second order in d, fixed)"] = (fl, "quadratic")
    return out


def run_variants(args) -> int:
    sc = load_scenario(args.scenario)
    if args.level not in sc.install:
        print(f"nees_diagnostics: --level: {sc.path} has no level {args.level!r} (has {sorted(sc.install)})")
        return 2
    modes = [m for m in args.modes.split(",") if m in ("schmidt", "schmidt-pose")] or ["schmidt"]
    fl = simulate_flights(sc, sc.install[args.level], args.steps, args.runs, args.seed)
    print(f"{sc.name} {args.level}, {args.runs} runs x {args.steps} steps; "
          "NEES 6-dof (position 3-dof / rotation 3-dof), mean RMSE m")
    print(f"{'variant':48s}" + "".join(f"{m:>30s}" for m in modes))
    for name, (f, update) in variant_flights(sc, fl, args.seed).items():
        cells = []
        for m in modes:
            if update in ("dd2", "quadratic") and m != "schmidt":
                cells.append("-")
                continue
            n6, rmse, npos, nrot = nees_and_rmse(sc, FilterConfig(gating=False, nis=False, **FILTERS[m]), f,
                                                 split=True, update=update)
            cells.append(f"{n6:7.2f} ({npos:5.2f}/{nrot:5.2f}) {rmse:6.4f}")
        print(f"{name:48s}" + "".join(f"{c:>30s}" for c in cells), flush=True)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--modes", default=",".join(FILTERS),
                    help=f"comma-separated out of {', '.join(FILTERS)}")
    ap.add_argument("--variants", action="store_true",
                    help="one scenario and level, one nonlinearity taken out at a time (Schmidt filters only)")
    ap.add_argument("--scenario", default="3dc", help="with --variants: scenario name (default 3dc)")
    ap.add_argument("--level", default="extreme", help="with --variants: installation level (default extreme)")
    args = ap.parse_args(argv)
    if args.variants:
        return run_variants(args)
    sc = load_scenario("sls")
    modes = args.modes.split(",")
    bad = [m for m in modes if m not in FILTERS]
    if bad:
        ap.error(f"--modes: unknown filter {bad[0]!r}; expected some of {', '.join(FILTERS)}")
    print(f"SLS, {args.runs} runs x {args.steps} steps, errors in the tag frame; "
          "NEES 6-dof (position 3-dof / rotation 3-dof), mean RMSE m")
    print(f"{'error':28s}" + "".join(f"{m:>30s}" for m in modes))
    for name, (sx, sr) in CASES.items():
        fl = simulate_flights(sc, tag_frame_level(sc, sx, sr), args.steps, args.runs, args.seed)
        cells = []
        for m in modes:
            n6, rmse, npos, nrot = nees_and_rmse(sc, FilterConfig(gating=False, **FILTERS[m]), fl, split=True)
            cells.append(f"{n6:7.2f} ({npos:5.2f}/{nrot:5.2f}) {rmse:6.4f}")
        print(f"{name:28s}" + "".join(f"{c:>30s}" for c in cells), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Tag audit: installation errors of a site's tags from a flight (docs/schmidt.md).

Two estimators of each tag's installation error eps_tau (the world-frame left error of
eq. [16], ``T_it = exp(eps^) T_bar_it``):

- the fully augmented filter (:class:`estimator.filter.TagEKF` with ``mode="augmented"``), run
  forward over the flight; it also gives the linearisation point of
- a batch smoother: Gauss-Newton over all vehicle poses T_vi(k) and all tag errors at once,
  with the motion factors of eqs. [8]-[9] (Xi_k, Q_k), the corner factors of eqs. [10]-[18]
  (sigma_px^2 1 per corner coordinate) and the map's prior eps ~ N(0, Sigma_tau) per tag.
  The normal matrix is block tridiagonal over poses with an arrow to the tags; poses are
  eliminated by a block Cholesky in O(K) and the tags' marginal covariance is the inverse
  of the Schur complement.

A tag is flagged when its error is inconsistent with its stated Sigma_tau at level alpha:
d^2 = eps_hat^T (Sigma_a - P)^+ eps_hat with the prior in (P the posterior covariance,
Sigma_a the prior), which equals the leave-its-prior-out statistic
eps_L^T (Sigma_a + P_L)^-1 eps_L of the linear case. A moved tag would otherwise drag the
map frame (all tags' priors fix the gauge), so the most significant tag has its prior
released and the smoother is re-run, repeatedly, until no tag that keeps its prior is
significant (iterative outlier testing). Pure computation: the flight comes in as
:class:`AuditFrame` objects; reading recordings and writing files is gcs/study/audit.py.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from estimator import lie
from estimator.filter import FilterConfig, TagEKF, project_and_jacobian
from estimator.init import init_from_pnp
from estimator.lie import se3_exp_adjoint
from estimator.stats import chi2_sf
from estimator.tagmap import Tag, TagMap, tag_corners

#: Floor added to each tag's prior covariance in the audit (m, rad): the map's "exactly known"
#: axes (eq. [15]'s zeros) are exactly what an audit must be able to question.
PRIOR_FLOOR = (1e-3, math.radians(0.1))
#: Prior of a released tag (m, rad): effectively flat, keeps the normal matrix definite.
RELEASED_PRIOR = (1.0, 1.0)


# =============================================================================== statistics
def _psd_pinv(A: np.ndarray, rel: float = 1e-9):
    """Pseudo-inverse of a symmetric PSD matrix and its numerical rank."""
    lam, V = np.linalg.eigh(0.5 * (A + A.T))
    keep = lam > rel * max(float(lam.max()), 1e-300)
    inv = (V[:, keep] / lam[keep]) @ V[:, keep].T
    return inv, int(keep.sum())


def significance(eps, P, Sigma_prior, released: bool = False):
    """(d^2, dof, p-value) of H0 "the tag is where the map says, within Sigma_prior".

    With the prior in: d^2 = eps^T (Sigma_prior - P)^+ eps (the posterior mean's own covariance
    under H0); released: d^2 = eps^T (Sigma_prior + P)^-1 eps. eps (6,), P and Sigma_prior (6, 6).
    """
    eps = np.asarray(eps, dtype=float)
    M = np.asarray(Sigma_prior, dtype=float) + (1.0 if released else -1.0) * np.asarray(P, dtype=float)
    W, dof = _psd_pinv(M)
    if dof == 0:
        return 0.0, 0, 1.0
    d2 = float(eps @ W @ eps)
    return d2, dof, chi2_sf(d2, dof)


def tag_motion(T_bar_it, eps):
    """Displacement (3,) of the tag centre in the map (m) and rotation angle (deg) of
    T_it = exp(eps^) T_bar_it relative to T_bar_it."""
    T = lie.se3_exp(np.asarray(eps, dtype=float)) @ T_bar_it
    dR = T[:3, :3] @ T_bar_it[:3, :3].T
    return T[:3, 3] - T_bar_it[:3, 3], float(np.degrees(np.linalg.norm(lie.so3_log(dR, validate=False))))


# =============================================================================== input
@dataclass
class AuditFrame:
    """One camera frame of a flight: ``time`` (s), the prediction ``segments`` from the
    previous frame to this one (``(dt, v (3,), w (3,))``, body FRD twists as the filter's
    predict takes them) and ``detections``: ``(tag_id, corners (4, 2))`` pairs or objects
    with ``.tag_id`` / ``.corners``, corners in *ideal* pixels (undistorted)."""

    time: float
    segments: list = field(default_factory=list)
    detections: list = field(default_factory=list)


def _detections(frame: AuditFrame, k: int, tagmap: TagMap) -> dict:
    out: dict[int, np.ndarray] = {}
    dup: set[int] = set()
    for n, d in enumerate(frame.detections):
        try:
            tid, c = (d.tag_id, d.corners) if hasattr(d, "tag_id") else d
            tid = int(tid)
            c = np.asarray(c, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"audit: frame {k} (t = {frame.time}): detection {n} needs a tag id and (4, 2) corners") from None
        if c.shape != (4, 2) or not np.all(np.isfinite(c)):
            raise ValueError(f"audit: frame {k} (t = {frame.time}): tag id {tid}: corners must be finite (4, 2), "
                             f"got shape {c.shape}")
        if tid not in tagmap:
            continue
        if tid in out:
            dup.add(tid)
        out[tid] = c
    for tid in dup:       # ambiguous: same rule as the filter
        del out[tid]
    return out


def _motion(segments, Sigma_w, k: int):
    """Xi (4, 4) and Q (6, 6) over a frame interval: the filter's predict composed (eqs. [8]-[9])."""
    Xi, Q = np.eye(4), np.zeros((6, 6))
    for n, seg in enumerate(segments):
        try:
            dt, v, w = seg
            dt = float(dt)
            xi = -dt * np.concatenate([np.asarray(v, dtype=float).reshape(3), np.asarray(w, dtype=float).reshape(3)])
        except (TypeError, ValueError):
            raise ValueError(f"audit: frame {k}: segment {n} must be (dt, v (3,), w (3,))") from None
        if not (dt >= 0 and np.all(np.isfinite(xi))):
            raise ValueError(f"audit: frame {k}: segment {n} has a negative or non-finite dt, v or w")
        X, F = se3_exp_adjoint(xi[None])
        Q = F[0] @ Q @ F[0].T + dt * dt * Sigma_w
        Xi = X[0] @ Xi
    return Xi, Q


# =============================================================================== smoother
@dataclass
class SmootherResult:
    """Smoothed poses ``T_vi`` (K, 4, 4) at ``times`` (K,), per-tag errors ``eps`` {id: (6,)}
    and marginal covariances ``cov`` {id: (6, 6)}, the final ``cost`` (chi-square of all
    factors), ``iterations`` and whether GN ``converged``."""

    times: np.ndarray
    T_vi: np.ndarray
    eps: dict
    cov: dict
    cost: float
    iterations: int
    converged: bool


def _solve_arrow(A, E, C, Dm, gp, gt):
    """Solve [[A, C], [C^T, Dm]] [x_p; x_t] = [gp; gt] with A block tridiagonal: diagonal
    blocks A (K, 6, 6), sub-diagonal blocks E[k] = H[k, k-1] (K, 6, 6); C (K, 6, n).
    Returns x_p (K, 6), x_t (n,) and the tags' marginal covariance (n, n)."""
    K = A.shape[0]
    X = np.concatenate([gp[..., None], C], axis=-1)                      # (K, 6, 1 + n)
    Linv = np.empty((K, 6, 6))
    W = np.zeros((K, 6, 6))
    Y = np.empty_like(X)
    for k in range(K):
        if k:
            W[k] = E[k] @ Linv[k - 1].T
            Mk = A[k] - W[k] @ W[k].T
            y = X[k] - W[k] @ Y[k - 1]
        else:
            Mk, y = A[0], X[0]
        Li = np.linalg.inv(np.linalg.cholesky(Mk))
        Linv[k] = Li
        Y[k] = Li @ y
    Z = np.empty_like(X)
    Z[K - 1] = Linv[K - 1].T @ Y[K - 1]
    for k in range(K - 2, -1, -1):
        Z[k] = Linv[k].T @ (Y[k] - W[k + 1].T @ Z[k + 1])
    S = Dm - np.einsum("kin,kim->nm", C, Z[..., 1:])
    rt = gt - np.einsum("kin,ki->n", C, Z[..., 0])
    cov = np.linalg.inv(0.5 * (S + S.T))
    x_t = cov @ rt
    x_p = Z[..., 0] - Z[..., 1:] @ x_t
    return x_p, x_t, cov


def smooth_flight(camera, tagmap: TagMap, T_cv, times, motions, observations, T_vi_init, Sigma_prior: dict,
                  sigma_px: float = 1.0, eps_init: dict | None = None, released=(), iterations: int = 10,
                  tol: float = 1e-9) -> SmootherResult:
    """Gauss-Newton batch smoother over poses and tag errors (see the module docstring).

    ``times`` (K,); ``motions``: K-1 pairs (Xi_k (4, 4), Q_k (6, 6)) from frame k-1 to k;
    ``observations``: list of (k, tag_id, corners (4, 2) ideal px); ``T_vi_init`` (K, 4, 4);
    ``Sigma_prior`` {id: (6, 6)} full-rank priors of the tags to estimate (every observed
    tag must have one); ``released``: ids whose prior is replaced by RELEASED_PRIOR.
    Linearisation: T_vi(k) = exp(d_k^) T_hat(k) (vehicle frame, as the filter) and
    T_it = exp(e_j^) exp(eps_hat_j^) T_bar_it; motion residual log(T_k (Xi_k T_{k-1})^-1)
    with Jacobians (1, -Ad(T_hat_k T_hat_{k-1}^-1)), corner Jacobians G and E' of eq. [18b].
    """
    T_cv = np.asarray(T_cv, dtype=float)
    T = np.array(T_vi_init, dtype=float)
    K = T.shape[0]
    if len(motions) != K - 1:
        raise ValueError(f"smooth_flight: need {K - 1} motion factors for {K} poses, got {len(motions)}")
    tag_ids = sorted({int(o[1]) for o in observations})
    for i in tag_ids:
        if i not in Sigma_prior:
            raise ValueError(f"smooth_flight: tag id {i} is observed but has no prior")
    n_t = len(tag_ids)
    col = {i: c for c, i in enumerate(tag_ids)}
    obs_k = np.array([int(o[0]) for o in observations], dtype=np.int64)
    obs_j = np.array([col[int(o[1])] for o in observations], dtype=np.int64)
    y_obs = np.array([np.asarray(o[2], dtype=float).reshape(8) for o in observations]).reshape(-1, 8)
    T_bar = np.stack([tagmap[i].T_it for i in tag_ids]) if n_t else np.zeros((0, 4, 4))
    sizes = np.array([tagmap[i].size for i in tag_ids])
    eps_hat = np.zeros((n_t, 6))
    if eps_init:
        for i, e in eps_init.items():
            if i in col:
                eps_hat[col[i]] = e
    W_prior = np.zeros((n_t, 6, 6))
    rel = set(int(i) for i in released)
    for i in tag_ids:
        S = (np.diag([RELEASED_PRIOR[0] ** 2] * 3 + [RELEASED_PRIOR[1] ** 2] * 3) if i in rel
             else np.asarray(Sigma_prior[i], dtype=float))
        W_prior[col[i]] = np.linalg.inv(S)
    Xi = np.stack([m[0] for m in motions]) if K > 1 else np.zeros((0, 4, 4))
    WQ = np.stack([np.linalg.inv(m[1] + 1e-12 * np.eye(6)) for m in motions]) if K > 1 else np.zeros((0, 6, 6))
    s2 = float(sigma_px) ** 2
    P_tag = tag_corners(1.0)[None] * sizes[:, None, None]

    def linearise():
        T_tag = lie.se3_exp(eps_hat) @ T_bar if n_t else T_bar
        A = np.zeros((K, 6, 6))
        E = np.zeros((K, 6, 6))
        C = np.zeros((K, 6, 6 * n_t))
        Dm = np.zeros((n_t, 6, n_t, 6))
        gp = np.zeros((K, 6))
        gt = np.zeros((n_t, 6))
        cost = 0.0
        if len(obs_k):
            Tk, Tj = T[obs_k], T_tag[obs_j]
            p_map = np.einsum("oij,onj->oni", Tj[:, :3, :3], P_tag[obs_j]) + Tj[:, None, :3, 3]
            y, _, G = project_and_jacobian(Tk[:, None, :3, :3], Tk[:, None, :3, 3], p_map, T_cv[:3, :3],
                                           T_cv[:3, 3], camera.K)
            G = G.reshape(-1, 8, 6)
            Ep = G @ lie.adjoint(Tk, validate=False)
            nu = y_obs - y.reshape(-1, 8)
            cost += float((nu * nu).sum()) / s2
            Gt, Et = np.swapaxes(G, -1, -2), np.swapaxes(Ep, -1, -2)
            np.add.at(A, obs_k, Gt @ G / s2)
            np.add.at(gp, obs_k, (Gt @ nu[..., None])[..., 0] / s2)
            GE = Gt @ Ep / s2
            EE = Et @ Ep / s2
            for c in range(n_t):
                sel = obs_j == c
                np.add.at(C[:, :, 6 * c:6 * c + 6], obs_k[sel], GE[sel])
                Dm[c, :, c, :] += EE[sel].sum(0)
                gt[c] += (Et[sel] @ nu[sel][..., None])[..., 0].sum(0) / s2
        if K > 1:
            D_rel = T[1:] @ lie.se3_inverse(T[:-1], validate=False)           # T_hat_k T_hat_{k-1}^-1
            r0 = lie.se3_log(D_rel @ lie.se3_inverse(Xi, validate=False), validate=False)
            Ad = lie.adjoint(D_rel, validate=False)
            cost += float(np.einsum("ki,kij,kj->", r0, WQ, r0))
            AdT = np.swapaxes(Ad, -1, -2)
            A[1:] += WQ
            A[:-1] += AdT @ WQ @ Ad
            E[1:] = -WQ @ Ad
            gp[1:] -= (WQ @ r0[..., None])[..., 0]
            gp[:-1] += (AdT @ (WQ @ r0[..., None]))[..., 0]
        for c in range(n_t):
            # prior residual eps_hat + e (first order in e)
            cost += float(eps_hat[c] @ W_prior[c] @ eps_hat[c])
            Dm[c, :, c, :] += W_prior[c]
            gt[c] -= W_prior[c] @ eps_hat[c]
        return A, E, C, Dm.reshape(6 * n_t, 6 * n_t), gp, gt.reshape(-1), cost

    converged = False
    it = 0
    cov = np.zeros((6 * n_t, 6 * n_t))
    for it in range(1, iterations + 1):  # noqa: B007 (the count is read after the loop)
        A, E, C, Dm, gp, gt, cost = linearise()
        # A pose seen by nothing but its motion factors is still definite; a tiny diagonal
        # keeps the Cholesky defined for a pose with no factor at all (K = 1, no tag).
        A = A + 1e-12 * np.eye(6)
        x_p, x_t, cov = _solve_arrow(A, E, C, Dm, gp, gt)
        T = se3_exp_adjoint(x_p, with_adjoint=False)[0] @ T if K > 1 else lie.se3_exp(x_p) @ T
        if n_t:
            T_new = lie.se3_exp(x_t.reshape(n_t, 6)) @ lie.se3_exp(eps_hat) @ T_bar
            eps_hat = lie.se3_log(T_new @ lie.se3_inverse(T_bar, validate=False), validate=False)
        step = max(float(np.abs(x_p).max(initial=0.0)), float(np.abs(x_t).max(initial=0.0)))
        if step < tol:
            converged = True
            break
    cost = linearise()[-1]
    return SmootherResult(np.asarray(times, dtype=float), T, {i: eps_hat[col[i]].copy() for i in tag_ids},
                          {i: cov[6 * col[i]:6 * col[i] + 6, 6 * col[i]:6 * col[i] + 6].copy() for i in tag_ids},
                          cost, it, converged)


# =============================================================================== audit
@dataclass
class TagAudit:
    """One tag's verdict: the smoother's ``eps`` (6,) and ``cov`` (6, 6) (world-frame left
    error, eq. [16]), the augmented filter's ``eps_filter`` / ``cov_filter``, the centre
    ``displacement`` (3,) m and ``rotation_deg`` they imply, ``d2``/``dof``/``p_value`` of
    :func:`significance`, ``flagged`` (p < level), ``released`` (prior released by the
    outlier loop) and ``frames`` (how many frames saw it)."""

    id: int
    eps: np.ndarray
    cov: np.ndarray
    eps_filter: np.ndarray
    cov_filter: np.ndarray
    displacement: np.ndarray
    rotation_deg: float
    d2: float
    dof: int
    p_value: float
    flagged: bool
    released: bool
    frames: int

    def as_dict(self) -> dict:
        return dict(id=self.id, eps=self.eps.tolist(), sigma=np.sqrt(np.diag(self.cov)).tolist(),
                    eps_filter=self.eps_filter.tolist(), displacement_m=self.displacement.tolist(),
                    displacement_norm_m=float(np.linalg.norm(self.displacement)), rotation_deg=self.rotation_deg,
                    d2=self.d2, dof=self.dof, p_value=self.p_value, flagged=self.flagged,
                    released=self.released, frames=self.frames)


@dataclass
class AuditResult:
    tags: dict                 # {id: TagAudit} of every observed tag
    level: float
    smoother: SmootherResult
    n_frames: int
    n_observations: int
    released: list

    @property
    def flagged(self) -> list:
        return sorted(i for i, t in self.tags.items() if t.flagged)

    def corrected_map(self, tagmap: TagMap) -> TagMap:
        """The map with each observed tag at exp(eps^) T_bar and Sigma_tau its posterior
        covariance (world frame, around the corrected pose); unobserved tags unchanged."""
        tags = dict(tagmap.tags)
        for i, a in self.tags.items():
            t = tags[i]
            tags[i] = Tag(t.id, t.size, lie.se3_exp(a.eps) @ t.T_it, 0.5 * (a.cov + a.cov.T))
        return TagMap(tagmap.family, tags, tagmap.name + "-audited")

    def as_dict(self) -> dict:
        return dict(level=self.level, flagged=self.flagged, released=self.released, frames=self.n_frames,
                    observations=self.n_observations, smoother=dict(cost=self.smoother.cost,
                                                                    iterations=self.smoother.iterations,
                                                                    converged=self.smoother.converged),
                    tags=[self.tags[i].as_dict() for i in sorted(self.tags)])


def audit_prior(tag: Tag) -> np.ndarray:
    """The audit's prior covariance of a tag: its Sigma_tau plus :data:`PRIOR_FLOOR`."""
    return tag.Sigma + np.diag([PRIOR_FLOOR[0] ** 2] * 3 + [PRIOR_FLOOR[1] ** 2] * 3)


def audit_flight(camera, tagmap: TagMap, T_cv, frames, Sigma_w, sigma_px: float = 1.0, level: float = 0.01,
                 max_released: int | None = None, iterations: int = 10, suspects=()) -> AuditResult:
    """Estimate every observed tag's installation error over a flight and flag the tags whose
    error is significant at ``level`` (see the module docstring).

    ``suspects``: tags other evidence says moved (the live filter's gate, which saw the site
    before the move): among the significant tags they get their prior released first. With
    two tags in view that disagree, the flight alone cannot tell which one moved.

    ``frames``: sequence of :class:`AuditFrame` in time order; ``Sigma_w`` (6, 6) twist noise
    as for :meth:`TagEKF.predict`. The augmented filter starts at the first frame whose tags
    give a PnP solution (:func:`estimator.init.init_from_pnp`); earlier frames are skipped.
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"audit_flight: level must be in (0, 1), got {level}")
    T_cv = lie.check_transform(T_cv, "T_cv")
    Sigma_w = np.asarray(Sigma_w, dtype=float)
    if Sigma_w.shape != (6, 6):
        raise ValueError(f"audit_flight: Sigma_w must be (6, 6), got {Sigma_w.shape}")
    cfg = FilterConfig(mode="augmented", sigma_px=sigma_px, max_tags=max(1, len(tagmap)))
    filt = TagEKF(camera, tagmap, T_cv, cfg, batch=1)
    times, poses, motions, observations = [], [], [], []
    seen: dict[int, int] = {}
    for k, fr in enumerate(frames):
        if not isinstance(fr, AuditFrame):
            raise ValueError(f"audit_flight: frame {k} is a {type(fr).__name__}, expected AuditFrame")
        dets = _detections(fr, k, tagmap)
        if not filt.initialized:
            if not dets:
                continue
            ids = sorted(dets)
            init = init_from_pnp(camera, tagmap, T_cv, ids, np.stack([dets[i] for i in ids]), cfg)
            if init is None:
                continue
            filt.initialize(*init)
            # the PnP frame's corners are in the filter's start already; the smoother uses them once
            for i in sorted(dets):
                observations.append((0, i, dets[i]))
                seen[i] = seen.get(i, 0) + 1
            times.append(float(fr.time))
            poses.append(filt.T_vi[0].copy())
            continue
        Xi, Q = _motion(fr.segments, Sigma_w, k)
        for dt, v, w in fr.segments:
            filt.predict(dt, v, w, Sigma_w)
        motions.append((Xi, Q))
        if dets:
            ids = sorted(dets)
            res = filt.update(ids, np.stack([dets[i] for i in ids])[None])
            for j, i in enumerate(ids):
                # gated views too: a moved tag is gated by the filter and is what we look for
                if res.used[0, j] or res.gated[0, j]:
                    observations.append((len(times), i, dets[i]))
                    seen[i] = seen.get(i, 0) + 1
        times.append(float(fr.time))
        poses.append(filt.T_vi[0].copy())
    if not times:
        raise ValueError("audit_flight: no frame with a known tag could initialise the filter")
    fstates = filt.tag_states()
    priors = {i: audit_prior(tagmap[i]) for i in seen}
    eps_init = {i: fstates[i]["eps"] for i in seen if i in fstates}
    released: list[int] = []
    sus = {int(i) for i in suspects}
    limit = max(0, len(seen) - 1) if max_released is None else min(int(max_released), max(0, len(seen) - 1))
    T_init = np.stack(poses)
    while True:
        sm = smooth_flight(camera, tagmap, T_cv, times, motions, observations, T_init, priors, sigma_px,
                           eps_init, released, iterations)
        stats = {i: significance(sm.eps[i], sm.cov[i], priors[i], released=i in released) for i in sm.eps}
        cand = [i for i in stats if i not in released and stats[i][2] < level]
        if not cand or len(released) >= limit:
            break
        released.append(min(cand, key=lambda i: (i not in sus, stats[i][2], -stats[i][0])))
        T_init, eps_init = sm.T_vi, sm.eps
    out = {}
    for i in sorted(sm.eps):
        d2, dof, p = stats[i]
        disp, rot = tag_motion(tagmap[i].T_it, sm.eps[i])
        fs = fstates.get(i, dict(eps=np.zeros(6), Sigma_eps=np.zeros((6, 6))))
        out[i] = TagAudit(i, sm.eps[i], sm.cov[i], fs["eps"], fs["Sigma_eps"], disp, rot, d2, dof, p,
                          p < level, i in released, seen[i])
    return AuditResult(out, level, sm, len(times), len(observations), released)


# =============================================================================== online
def with_tolerance(tagmap: TagMap, tolerance_m: float, tolerance_deg: float) -> TagMap:
    """The map to audit against: tags the map states as exact (Sigma_tau = 0) get the site's
    installation tolerance (1 sigma on each axis of the tag's own frame), so that "moved"
    means "off by more than the tolerance", not "off by anything at all"."""
    exact = [t.id for t in tagmap.tags.values() if not np.any(t.Sigma)]
    if not exact:
        return tagmap
    tol = np.diag([float(tolerance_m) ** 2] * 3 + [np.radians(float(tolerance_deg)) ** 2] * 3)
    return tagmap.with_sigma(tol, ids=exact, frame="tag")


class OnlineAudit:
    """Live tag audit for the service: the offline audit (:func:`audit_flight`, smoother and
    prior-release loop) re-run every ``every_s`` seconds over the last ``window_s`` seconds
    of frames, so a moved tag is told apart from the tags that hold the map frame exactly as
    offline. Pure computation; the service calls :meth:`add_frame` per processed frame with
    the prediction segments it used and the frame's detections (ideal pixels), and
    publishes the returned payload on ``tagnav/v1/<id>/audit`` when it is not None."""

    def __init__(self, camera, tagmap: TagMap, T_cv, Sigma_w, sigma_px: float = 1.0, level: float = 0.001,
                 window_s: float = 30.0, every_s: float = 5.0, min_frames: int = 30):
        if not 0.0 < level < 1.0:
            raise ValueError(f"OnlineAudit: level must be in (0, 1), got {level}")
        if not (window_s > 0 and every_s > 0):
            raise ValueError(f"OnlineAudit: window_s and every_s must be > 0, got {window_s}, {every_s}")
        self.camera, self.tagmap, self.T_cv = camera, tagmap, lie.check_transform(T_cv, "T_cv")
        self.Sigma_w = np.asarray(Sigma_w, dtype=float)
        self.sigma_px, self.level = float(sigma_px), float(level)
        self.window_s, self.every_s, self.min_frames = float(window_s), float(every_s), int(min_frames)
        self.frames: list[AuditFrame] = []
        self.last_run: float | None = None
        self.last: dict | None = None
        self.n_runs = 0
        self.n_failed = 0
        self.n_restarts = 0
        self.n_gaps = 0
        self._hint_seen: dict[int, float] = {}   # id -> last time it was in looking_moved
        self._suspects: list[int] = []

    def add_frame(self, time_s: float, segments, detections, looking_moved=()) -> dict | None:
        """Add one frame; returns a fresh payload when an audit ran, else None. A frame
        after a gap or reset simply starts a new window (its first frame re-initialises).

        ``looking_moved``: ids the filter's gate now rejects most of the time (the service's
        ``tags_looking_moved``). When a new id appears there, a tag has most likely just been
        moved: the smoother assumes tags that stay put within a window, and a window holding
        views from before and after the move spreads the move over the tags that hold the map
        frame. So the window restarts at this frame and the last result, which may blame a
        neighbour, is dropped; the next audit sees the site as it is now, with the ids of the
        latest frame as its first suspects (``audit_flight(suspects=...)``). An id that has not
        been there for ``window_s`` is forgotten, so its return restarts the window again.

        A frame whose ``segments`` do not span the time since the window's last frame (to 1 ms)
        also starts a new window (``n_gaps``): frames the service skipped, a re-initialisation
        or a coasting stretch in between would otherwise be read as an interval without motion."""
        cur = {int(i) for i in looking_moved}
        new = cur - set(self._hint_seen)
        for i in cur:
            self._hint_seen[i] = float(time_s)
        for i in [i for i, t in self._hint_seen.items() if t < time_s - self.window_s]:
            del self._hint_seen[i]
        self._suspects = sorted(cur)
        if new:
            self.frames.clear()
            self.last = None
            self.last_run = float(time_s)
            self.n_restarts += 1
        if self.frames and abs(sum(float(seg[0]) for seg in segments) - (time_s - self.frames[-1].time)) > 1e-3:
            # the segments do not cover the time since the window's last frame (frames the
            # service skipped, a re-initialisation, coasting in between): the smoother would
            # take the missing interval for no motion, so a new window starts here
            self.frames.clear()
            self.n_gaps += 1
        dets = [(d.tag_id, d.corners) if hasattr(d, "tag_id") else d for d in detections]
        self.frames.append(AuditFrame(float(time_s), list(segments), dets))
        while self.frames and self.frames[0].time < time_s - self.window_s:
            self.frames.pop(0)
        if self.last_run is None:
            self.last_run = float(time_s)
        if time_s - self.last_run < self.every_s or len(self.frames) < self.min_frames:
            return None
        self.last_run = float(time_s)
        try:
            res = audit_flight(self.camera, self.tagmap, self.T_cv, self.frames, self.Sigma_w, self.sigma_px,
                               self.level, suspects=self._suspects)
        except (ValueError, np.linalg.LinAlgError):
            self.n_failed += 1          # e.g. no tag in the window: survived, counted
            return None
        self.n_runs += 1
        self.last = dict(res.as_dict(), time_s=float(time_s), window_s=self.window_s, moved=res.flagged)
        return self.last

    @property
    def moved(self) -> list:
        """Ids of the tags the last audit flagged (for the service's status)."""
        last = self.last            # set by the audit thread, read by the service's threads
        return [] if last is None else list(last["moved"])

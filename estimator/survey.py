"""Site survey: every tag's pose and its installation covariance Sigma_tau from images.

Bundle adjustment over the camera poses T_ci(k) (map -> camera, one per keyframe) and the tag
poses T_it(j) (tag -> map) with the corner measurements of paper eq. [12] (ideal pinhole
pixels: the detections undistorted once), solved with ``scipy.optimize.least_squares``
(trust region, a robust loss, the Jacobian by finite differences over its sparsity: a corner
depends on one camera and one tag only, so the columns fall in a dozen groups).

Both kinds of pose are perturbed on the left, ``T = exp(d^) T_ref`` (eq. [5]); a tag's
``d`` is then exactly the world-frame installation error of eq. [16], so the marginal
covariance of a tag's ``d`` at the solution *is* its Sigma_tau in the map's own convention
(docs/tag-map.md: world frame, [rho; phi]). It is the tag block of (J^T J)^-1, with J the
whitened Jacobian at the solution (the robust loss' weights included), the camera poses
eliminated by their Schur complement, and the corner noise scaled by the variance factor
the residuals show (sigma_px estimated, not assumed).

The gauge (the map frame) is fixed by what is known: one anchor tag's pose (held fixed,
Sigma = 0), several tags of an existing map as priors ``N(T_bar, Sigma_tau)`` (their
Sigma floored, as the audit does, so an "exact" tag can still be questioned), or points
the user measured (tape, laser, total station): a point of a tag (a corner) at map
coordinates with their sigma, three or more of them not on a line, from two or more tags
(:class:`MeasuredPoint`; each adds the residual ``(T_it p_tag - p_map) / sigma``). A prior tag
that disagrees with the images beyond its Sigma (the audit's test, estimator.smoother
.significance) has its prior released and the adjustment is run again, the most significant
first, so one moved tag does not drag the map frame.

The least-squares problem, its solver and the covariance are estimator/survey_adjust.py.
Pure computation: keyframes come in as ``{tag_id: corners (4, 2)}`` dicts of ideal pixels;
reading videos and recordings and writing files is gcs/survey.py.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from estimator import lie
from estimator.smoother import PRIOR_FLOOR, significance, tag_motion
from estimator.survey_adjust import HUBER_SCALE, Problem, solve, tag_marginals
from estimator.tagmap import Tag, TagMap, tag_corners

#: A tag seen in fewer keyframes than this is reported (its pose rests on too few views).
MIN_VIEWS = 3
#: Least corner noise (px) the covariance assumes, against a residual that a few corners
#: make too small. On rendered walk-throughs at 1280x960 (tag edges 35-150 px, median 84;
#: tests/test_survey.py) the residuals give 0.045-0.047 px and the tag errors' NEES is
#: consistent with them. At 640x480 (tag edges 20-75 px, median 42) the corner errors exceed what the
#: residuals show (correlated along each edge fit, partly absorbed by the keyframe's pose):
#: there Sigma_tau is optimistic, by 2-4x in variance on the 20-tag room (docs/site-survey.md).
SIGMA_PX_FLOOR = 0.04


class SurveyError(ValueError):
    """The keyframes cannot give a survey (says what is missing: anchor, views, tag id)."""


@dataclass(frozen=True)
class Prior:
    """What is known of a tag before the survey: its pose ``T_it`` and covariance ``Sigma``
    (world frame, eq. [16]); ``fixed`` holds it exactly (the anchor)."""

    T_it: np.ndarray
    Sigma: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))
    fixed: bool = False


@dataclass(frozen=True)
class MeasuredPoint:
    """A point of tag ``tag_id`` (``p_tag`` (3,), tag frame: a corner is
    ``tag_corners(size)[k]``) that the user measured at ``p_map`` (3,) in the map frame, with
    standard deviation ``sigma`` (m, per axis)."""

    tag_id: int
    p_tag: np.ndarray
    p_map: np.ndarray
    sigma: float


def corner_point(tag_id: int, corner: int, size: float, p_map, sigma: float) -> MeasuredPoint:
    """A measured corner ``corner`` (0-3, the order of estimator.tagmap.tag_corners) of a tag
    of edge ``size``."""
    if corner not in (0, 1, 2, 3):
        raise SurveyError(f"survey: tag id {tag_id}: corner must be 0, 1, 2 or 3, got {corner}")
    return MeasuredPoint(int(tag_id), tag_corners(float(size))[corner], np.asarray(p_map, float), float(sigma))


def pose_from_points(points: list) -> np.ndarray | None:
    """T_it of one tag from three or more of its measured points (Kabsch, no scale), or None
    when they are fewer or on a line."""
    if len(points) < 3:
        return None
    P = np.array([p.p_tag for p in points], float)
    Q = np.array([p.p_map for p in points], float)
    pc, qc = P.mean(axis=0), Q.mean(axis=0)
    sv = np.linalg.svd(P - pc, compute_uv=False)
    if sv[1] < 1e-3 * max(sv[0], 1e-12):
        return None
    U, _, Vt = np.linalg.svd((P - pc).T @ (Q - qc))
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(Vt.T @ U.T)))])
    R = Vt.T @ D @ U.T
    return lie.make_transform(R, qc - R @ pc)


@dataclass
class SurveyTag:
    """One surveyed tag: pose ``T_it``, world-frame ``Sigma`` (eq. [16]), ``views`` (keyframes
    that saw it), ``rms_px`` (its corners' reprojection RMS), ``role`` ("anchor", "prior",
    "released", "measured" (points of it are in the gauge) or "free"), and against an existing map: ``displacement`` (3,) m,
    ``rotation_deg``, ``d2``/``dof``/``p_value`` and ``moved`` (None without a map entry)."""

    id: int
    size: float
    T_it: np.ndarray
    Sigma: np.ndarray
    views: int
    rms_px: float
    role: str = "free"
    displacement: np.ndarray | None = None
    rotation_deg: float | None = None
    d2: float | None = None
    dof: int | None = None
    p_value: float | None = None
    moved: bool | None = None

    @property
    def Sigma_tag(self) -> np.ndarray:
        """Sigma in the tag's own axes (right perturbation): Ad(T^-1) Sigma Ad(T^-1)^T."""
        A = lie.adjoint(lie.se3_inverse(self.T_it, validate=False), validate=False)
        return A @ self.Sigma @ A.T

    @property
    def sigma_mm(self) -> np.ndarray:
        """Standard deviations (3,) of the centre along the tag's x, y, z (mm)."""
        S = self.Sigma_tag
        return 1000.0 * np.sqrt(np.clip(np.diag(S)[:3], 0, None))

    @property
    def sigma_deg(self) -> np.ndarray:
        """Standard deviations (3,) of the rotation about the tag's x, y, z (degrees)."""
        S = self.Sigma_tag
        return np.degrees(np.sqrt(np.clip(np.diag(S)[3:], 0, None)))

    def as_dict(self) -> dict:
        d = dict(id=self.id, size=self.size, position=self.T_it[:3, 3].tolist(),
                 rotation=self.T_it[:3, :3].tolist(), views=self.views, rms_px=self.rms_px, role=self.role,
                 sigma_mm_tag_xyz=self.sigma_mm.tolist(), sigma_deg_tag_xyz=self.sigma_deg.tolist(),
                 Sigma_world=self.Sigma.tolist())
        if self.moved is not None and self.displacement is not None:
            d.update(displacement_m=self.displacement.tolist(), rotation_deg=self.rotation_deg, d2=self.d2,
                     dof=self.dof, p_value=self.p_value, moved=self.moved)
        return d


@dataclass
class SurveyResult:
    """The adjustment: ``tags`` {id: SurveyTag}, camera poses ``T_ci`` {keyframe index: (4, 4)},
    the estimated corner noise ``sigma_px`` (the variance factor times the assumed one),
    ``rms_px`` of all corners, ``outliers`` (corners beyond the Huber threshold),
    ``unreached`` (tags seen but not connected to the gauge by any chain of views, and
    keyframes likewise), ``few_views`` (tags under MIN_VIEWS), ``released`` (prior tags
    whose prior was dropped) and the solver's ``cost``, ``nfev``, ``status``."""

    tags: dict
    T_ci: dict
    sigma_px: float
    rms_px: float
    n_corners: int
    outliers: int
    unreached_tags: list
    unreached_keyframes: list
    few_views: list
    released: list
    cost: float
    nfev: int
    status: int
    family: str = "tag36h11"
    #: the joint covariance (6n, 6n) of the adjusted tags' errors in ``joint_ids`` order (the
    #: map keeps each tag's own block; their correlations are here)
    joint_ids: list = field(default_factory=list)
    joint_cov: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))

    def tagmap(self, name: str = "survey") -> TagMap:
        """The surveyed map: each tag at its adjusted pose with its Sigma_tau (world frame)."""
        tags = {i: Tag(i, t.size, t.T_it, 0.5 * (t.Sigma + t.Sigma.T)) for i, t in self.tags.items()}
        return TagMap(self.family, tags, name)

    @property
    def moved(self) -> list:
        return sorted(i for i, t in self.tags.items() if t.moved)

    def as_dict(self) -> dict:
        return dict(family=self.family, sigma_px=self.sigma_px, rms_px=self.rms_px, corners=self.n_corners,
                    outliers=self.outliers, keyframes=len(self.T_ci), unreached_tags=self.unreached_tags,
                    unreached_keyframes=self.unreached_keyframes, few_views=self.few_views,
                    released=self.released, moved=self.moved, cost=self.cost, nfev=self.nfev, status=self.status,
                    tags=[self.tags[i].as_dict() for i in sorted(self.tags)])


# =============================================================================== geometry
def _tag_pose_in_camera(K: np.ndarray, P: np.ndarray, y: np.ndarray):
    """T_ct (4, 4) of one tag from its four ideal-pixel corners (IPPE; of its two planar
    solutions the one with the smaller reprojection error), and that error (px RMS)."""
    import cv2

    n, rvecs, tvecs, errs = cv2.solvePnPGeneric(P.astype(np.float64), y.astype(np.float64), K, None,
                                               flags=cv2.SOLVEPNP_IPPE_SQUARE if _is_square(P) else cv2.SOLVEPNP_IPPE)
    if not n:
        return None, math.inf
    best = int(np.argmin(np.ravel(errs)))
    R, _ = cv2.Rodrigues(rvecs[best])
    return lie.make_transform(R, np.ravel(tvecs[best])), float(np.ravel(errs)[best])


def _is_square(P: np.ndarray) -> bool:
    h = abs(P[1, 0])
    return bool(np.allclose(P, tag_corners(2 * h)))


def _camera_from_known(K, known: dict, obs: dict, sizes: dict):
    """T_ci from every already-posed tag a keyframe sees (SQPnP over their map corners, IPPE
    for one), refined by OpenCV's Levenberg-Marquardt; None when it sees none."""
    import cv2

    ids = [i for i in obs if i in known]
    if not ids:
        return None
    obj = np.concatenate([lie.transform_points(known[i], tag_corners(sizes[i])) for i in ids])
    img = np.concatenate([obs[i] for i in ids])
    if len(ids) == 1:
        T_ct, _ = _tag_pose_in_camera(K, tag_corners(sizes[ids[0]]), obs[ids[0]])
        return None if T_ct is None else T_ct @ lie.se3_inverse(known[ids[0]], validate=False)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, None, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    return lie.make_transform(R, np.ravel(tvec))


def initial_poses(K, keyframes: list, sizes: dict, seeds: dict):
    """First guesses by chaining views outward from the gauge tags ``seeds`` {id: T_it}: a
    keyframe that sees posed tags gets its pose from them, a tag seen by posed keyframes gets
    its pose from the view where it looks largest. Returns (T_it {id}, T_ci {k}); what no
    chain reaches is absent."""
    tags = {i: np.asarray(T, float) for i, T in seeds.items()}
    cams: dict[int, np.ndarray] = {}
    area = {k: {i: abs(_area(c)) for i, c in obs.items()} for k, obs in enumerate(keyframes)}
    changed = True
    while changed:
        changed = False
        for k, obs in enumerate(keyframes):
            if k in cams:
                continue
            T = _camera_from_known(K, tags, obs, sizes)
            if T is not None:
                cams[k] = T
                changed = True
        best: dict[int, tuple[float, int]] = {}
        for k in cams:
            for i, a in area[k].items():
                if i not in tags and a > best.get(i, (-1.0, -1))[0]:
                    best[i] = (a, k)
        for i, (_, k) in best.items():
            T_ct, _ = _tag_pose_in_camera(K, tag_corners(sizes[i]), keyframes[k][i])
            if T_ct is not None:
                tags[i] = lie.se3_inverse(cams[k], validate=False) @ T_ct
                changed = True
    return tags, cams


def _area(c: np.ndarray) -> float:
    x, y = c[:, 0], c[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def survey(K, keyframes: list, sizes, gauge: dict, family: str = "tag36h11", sigma_px: float = 0.5,
           existing: TagMap | None = None, level: float = 0.01, max_released: int | None = None,
           sigma_px_floor: float = SIGMA_PX_FLOOR, progress=None, points=()) -> SurveyResult:
    """Bundle-adjust the tag poses of ``keyframes`` (a list of ``{tag_id: corners (4, 2)}``,
    ideal pixels of intrinsics ``K``).

    ``sizes``: {tag_id: edge (m)} or one edge for all; ``gauge``: {tag_id: Prior}, one fixed
    anchor or any number of priors (a tag of an existing map and its Sigma_tau);
    ``existing``: a map to compare with (its tags are reported moved at level ``level``, and
    prior tags that fail that test are released and the adjustment re-run, up to
    ``max_released`` of them, default all but one); ``sigma_px`` the corner noise assumed
    for the weights (the covariance uses the one the residuals show, at least
    ``sigma_px_floor``); ``progress(msg)`` is told what runs; ``points``: measured points
    (:class:`MeasuredPoint`), a gauge of their own or beside ``gauge`` (then ``gauge`` may
    be empty).
    """
    K = np.asarray(K, float)
    if K.shape != (3, 3):
        raise SurveyError(f"survey: K must be 3x3, got {K.shape}")
    frames = []
    for k, obs in enumerate(keyframes):
        f = {}
        for i, c in obs.items():
            c = np.asarray(c, float)
            if c.shape != (4, 2) or not np.all(np.isfinite(c)):
                raise SurveyError(f"survey: keyframe {k}: tag id {i}: corners must be finite (4, 2), got {c.shape}")
            f[int(i)] = c
        frames.append(f)
    seen = sorted({i for f in frames for i in f})
    if isinstance(sizes, dict):
        size_of = {int(i): float(s) for i, s in sizes.items()}
        missing = [i for i in seen if i not in size_of]
        if missing:
            raise SurveyError(f"survey: tag id {missing[0]}: no size (give it or a default size)")
    else:
        size_of = {i: float(sizes) for i in seen}
    points = list(points)
    for p in points:
        if not (np.shape(p.p_tag) == (3,) and np.shape(p.p_map) == (3,) and np.all(np.isfinite(p.p_map))
                and np.isfinite(p.sigma) and p.sigma > 0):
            raise SurveyError(f"survey: tag id {p.tag_id}: a measured point needs finite (3,) coordinates and a "
                              f"sigma > 0, got {p.p_map!r} with sigma {p.sigma!r}")
    if not gauge and not points:
        raise SurveyError("survey: no gauge: give one anchor tag's pose, tags of an existing map as priors or "
                          "measured points")
    gauge = {int(i): p for i, p in gauge.items()}
    if gauge and not any(i in seen for i in gauge) and not points:
        raise SurveyError(f"survey: none of the gauge tags {sorted(gauge)} is seen in any keyframe (seen: {seen})")
    if points:
        _check_points(points, seen, gauge)
    for i in gauge:
        size_of.setdefault(i, existing[i].size if existing is not None and i in existing else 0.1)
    views = {i: sum(1 for f in frames if i in f) for i in seen}
    released: list[int] = []
    limit = max(0, len([i for i, p in gauge.items() if not p.fixed and i in seen]) - 1) if max_released is None \
        else int(max_released)
    while True:
        active = {i: p for i, p in gauge.items() if i not in released}
        result = _adjust(K, frames, size_of, active, seen, views, sigma_px, sigma_px_floor, progress, points)
        result.family = family
        for i in released:
            if i in result.tags:
                result.tags[i].role = "released"
        if existing is None:
            return result
        _compare(result, existing, active, level)
        worst = sorted((t.p_value, i) for i, t in result.tags.items()
                       if t.moved and t.role == "prior" and not gauge[i].fixed)
        if not worst or len(released) >= limit:
            result.released = list(released)
            return result
        released.append(worst[0][1])
        if progress:
            progress(f"tag id {worst[0][1]}: disagrees with its prior (p = {worst[0][0]:.2g}); released, adjusting again")


def _check_points(points: list, seen: list, gauge: dict) -> None:
    """Measured points must fix the frame alone (or with the other gauge): three or more of
    them off a line on seen tags, one tag with three or more of its own to start from."""
    by_tag: dict[int, list] = {}
    for p in points:
        by_tag.setdefault(p.tag_id, []).append(p)
    unseen = sorted(i for i in by_tag if i not in seen)
    if unseen:
        raise SurveyError(f"survey: measured points on tag id {unseen[0]}, which no keyframe sees (seen: {seen})")
    if gauge:
        return
    Q = np.array([p.p_map for p in points], float)
    sv = np.linalg.svd(Q - Q.mean(axis=0), compute_uv=False) if len(Q) >= 3 else np.zeros(3)
    if len(Q) < 3 or sv[1] < 1e-3 * max(sv[0], 1e-12):
        raise SurveyError(f"survey: {len(Q)} measured points {'on a line ' if len(Q) >= 3 else ''}do not fix the map "
                          "frame: give three or more, not on a line (e.g. the corners of two tags)")
    if not any(pose_from_points(v) is not None for v in by_tag.values()):
        raise SurveyError("survey: no tag has three measured points off a line to start from (measure three or "
                          "four corners of one tag)")


def _adjust(K, frames, size_of, gauge, seen, views, sigma_px, floor, progress, points=()) -> SurveyResult:
    seeds = {i: np.asarray(p.T_it, float) for i, p in gauge.items()}
    by_tag: dict[int, list] = {}
    for p in points:
        by_tag.setdefault(p.tag_id, []).append(p)
    for i, pts in by_tag.items():
        T = pose_from_points(pts)
        if T is not None and i not in seeds:
            seeds[i] = T
    T_it0, T_ci0 = initial_poses(K, frames, size_of, seeds)
    unreached_tags = [i for i in seen if i not in T_it0]
    unreached_k = [k for k in range(len(frames)) if k not in T_ci0 and frames[k]]
    fixed = {i for i, p in gauge.items() if p.fixed}
    tag_ids = [i for i in sorted(T_it0) if i not in fixed and i in seen]
    cam_ids = sorted(T_ci0)
    if progress:
        progress(f"adjustment: {len(tag_ids)} tags, {len(cam_ids)} keyframes "
                 f"({len(unreached_tags)} tags and {len(unreached_k)} keyframes not connected to the gauge)")
    # Two rounds. The first without the robust loss: from first guesses many residuals are
    # beyond the Huber threshold, where the trust region (its LSMR steps) crawls; the second
    # with it, from the first's solution (where the inliers are in its quadratic part), and
    # re-centred there so that the Jacobian at its end is taken at d = 0 (the left
    # perturbation of the final poses, eq. [16]).
    # With priors or measured points beside the corners, the second round weighs them against
    # the corner noise the first round's residuals show (at least the floor), not the assumed one.
    aux = 1.0
    rounds = []
    for loss, max_nfev in (("linear", 100), ("huber", 50)):
        prob = Problem(K, frames, size_of, tag_ids, cam_ids, T_it0, T_ci0, gauge, sigma_px, points, aux)
        if prob.m < prob.n:
            raise SurveyError(f"survey: {prob.m} residuals for {prob.n} unknowns: too few views")
        res = solve(prob, progress, max_nfev, loss)
        rounds.append(res)
        T_it0, cams = prob.poses(res.x)
        T_ci0 = {k: cams[k] for k in cam_ids}
        if prob.m > prob.m_corner:
            rc = res.fun[:prob.m_corner]
            v1 = float(np.sum(np.minimum(rc ** 2, HUBER_SCALE ** 2)) / max(prob.m - prob.n, 1))
            aux = max(math.sqrt(v1), float(floor) / sigma_px)
    res = rounds[-1]
    prob = Problem(K, frames, size_of, tag_ids, cam_ids, T_it0, T_ci0, gauge, sigma_px, points, aux)
    r = prob.residual(np.zeros(prob.n))
    rc = r[:prob.m_corner]
    outliers = int(np.sum(np.abs(rc) > HUBER_SCALE))
    v = float(np.sum(np.minimum(rc ** 2, HUBER_SCALE ** 2)) / max(prob.m - prob.n, 1))
    v_cov = max(v, (float(floor) / sigma_px) ** 2)
    cov = tag_marginals(res.jac, prob.n_tag, len(cam_ids), prob.m_corner, v_cov, aux) if tag_ids else np.zeros((0, 0))
    per_obs = (rc.reshape(-1, 8) * sigma_px) ** 2
    tags = {}
    for i in sorted(T_it0):
        if i not in seen:
            continue
        sel = np.array([oi == i for _, oi in prob.obs])
        rms = float(np.sqrt(per_obs[sel].mean())) if sel.any() else math.nan
        if i in fixed:
            S, role = np.zeros((6, 6)), "anchor"
        else:
            n = prob.tcol[i]
            S = cov[6 * n:6 * n + 6, 6 * n:6 * n + 6]
            role = "prior" if i in gauge else ("measured" if i in by_tag else "free")
        tags[i] = SurveyTag(i, size_of[i], T_it0[i], 0.5 * (S + S.T), views[i], rms, role)
    return SurveyResult(tags=tags, T_ci=T_ci0, sigma_px=sigma_px * math.sqrt(v),
                        rms_px=float(np.sqrt(np.mean((rc * sigma_px) ** 2))) if rc.size else math.nan,
                        n_corners=prob.m_corner // 2, outliers=outliers, unreached_tags=unreached_tags,
                        unreached_keyframes=unreached_k,
                        few_views=sorted(i for i in seen if views[i] < MIN_VIEWS),
                        released=[], cost=float(res.cost), nfev=int(res.nfev), status=int(res.status),
                        joint_ids=list(tag_ids), joint_cov=0.5 * (cov + cov.T))


def _compare(result: SurveyResult, existing: TagMap, gauge: dict, level: float) -> None:
    """Mark each surveyed tag that is in ``existing`` moved or not (estimator.smoother
    .significance: with its prior in, (Sigma_prior - P)^+; released or free, (Sigma + P)^-1)."""
    for i, t in result.tags.items():
        if i not in existing:
            continue
        m = existing[i]
        eps = lie.se3_log(t.T_it @ lie.se3_inverse(m.T_it, validate=False), validate=False)
        prior = m.Sigma + np.diag([PRIOR_FLOOR[0] ** 2] * 3 + [PRIOR_FLOOR[1] ** 2] * 3)
        in_prior = i in gauge and not gauge[i].fixed
        if i in gauge and gauge[i].fixed:
            d2, dof, p = 0.0, 0, 1.0
        else:
            d2, dof, p = significance(eps, t.Sigma, prior, released=not in_prior)
        disp, rot = tag_motion(m.T_it, eps)
        t.displacement, t.rotation_deg, t.d2, t.dof, t.p_value = disp, rot, d2, dof, p
        t.moved = bool(p < level)


def corner_residuals(K, result: SurveyResult, keyframes: list) -> dict:
    """{tag_id: (n, 4, 2)} reprojection residuals (px) of every adjusted observation."""
    out: dict[int, list] = {}
    K = np.asarray(K, float)
    for k, T_ci in result.T_ci.items():
        for i, c in keyframes[k].items():
            if i not in result.tags:
                continue
            t = result.tags[i]
            p = lie.transform_points(T_ci @ t.T_it, tag_corners(t.size))
            uv = (p[:, :2] / p[:, 2:]) @ K[:2, :2].T + K[:2, 2]
            out.setdefault(i, []).append(uv - np.asarray(c, float))
    return {i: np.array(v) for i, v in out.items()}

"""Initialisation of the tag filter from one frame: PnP, refined on the filter's own residual."""
from __future__ import annotations

import numpy as np

from estimator import lie
from estimator.camera import Camera
from estimator.filter.config import FilterConfig
from estimator.filter.measurement import measurement_model, tag_noise_block
from estimator.linalg import sym
from estimator.stats import chi2_ppf
from estimator.tagmap import TagMap

__all__ = ["init_from_pnp"]


def init_from_pnp(camera: Camera, tagmap: TagMap, T_cv, ids, corners, config: FilterConfig | None = None,
                  iterations: int = 10, reject_ambiguous: bool = False):
    """Initial (T_vi (4, 4), P (6, 6)) from one frame, or None.

    PnP over the corners of all known tags among ``ids`` (corners (M, 4, 2) ideal pixels):
    OpenCV IPPE for a single tag (its two planar solutions are both tried), SQPNP for
    several; then Gauss-Newton on the same weighted residual as the filter, with the noise
    blocks R_j of eq. [19] (installation error included in "tie" mode), and
    P = (sum_j G_j^T R_j^-1 G_j)^-1. None when no known tag is given, PnP fails, a corner
    ends up behind the camera, or (with gating) the weighted residual fails the chi-square
    test with 8M - 6 degrees of freedom.

    ``reject_ambiguous``: also None when another PnP solution passes that test too (one
    small tag's planar ambiguity: two poses, often a metre apart, that both explain the
    corners); the caller then waits for a frame that tells them apart.
    """
    import cv2

    config = config if config is not None else FilterConfig()
    T_cv = lie.check_transform(T_cv, "T_cv")
    ids = [int(i) for i in ids]
    corners = np.asarray(corners, dtype=float)
    if corners.shape != (len(ids), 4, 2):
        raise ValueError(f"init_from_pnp: corners must be ({len(ids)}, 4, 2), got {corners.shape}")
    keep = [j for j, i in enumerate(ids) if i in tagmap]
    if not keep:
        return None
    ids_k = [ids[j] for j in keep]
    y_meas = corners[keep]
    if not np.all(np.isfinite(y_meas)):
        raise ValueError("init_from_pnp: corners are not finite")
    T_it, Sigma, sizes = tagmap.arrays(ids_k)
    if config.mode == "ekf":
        Sigma = np.zeros_like(Sigma)
    M = len(ids_k)
    obj = np.concatenate([tagmap[i].corners_map() for i in ids_k]).astype(np.float64)
    img = y_meas.reshape(-1, 2).astype(np.float64)
    flags = cv2.SOLVEPNP_IPPE if M == 1 else cv2.SOLVEPNP_SQPNP
    try:
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, camera.K, None, flags=flags)
    except cv2.error:
        n = 0
    if not n and M > 1:  # SQPNP can fail on degenerate layouts; all-coplanar tags suit IPPE
        try:
            n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, camera.K, None, flags=cv2.SOLVEPNP_IPPE)
        except cv2.error:
            n = 0
    if not n:
        return None
    if reject_ambiguous and M > 1 and flags != cv2.SOLVEPNP_IPPE:
        # tags on one plane (a wall) far away keep the planar ambiguity that one tag has;
        # SQPNP returns one pose, IPPE both: test them all
        centred = obj - obj.mean(axis=0)
        if np.linalg.svd(centred, compute_uv=False)[-1] < 1e-6 * max(1.0, float(np.abs(centred).max())):
            try:
                n2, rv2, tv2, _ = cv2.solvePnPGeneric(obj, img, camera.K, None, flags=cv2.SOLVEPNP_IPPE)
            except cv2.error:
                n2 = 0
            if n2:
                rvecs, tvecs = list(rvecs) + list(rv2), list(tvecs) + list(tv2)
    T_vc = lie.se3_inverse(T_cv)
    best = None
    costs = []
    for rvec, tvec in zip(rvecs, tvecs):
        R_ci, _ = cv2.Rodrigues(rvec)
        T_vi = T_vc @ lie.make_transform(R_ci, np.asarray(tvec, dtype=float).ravel())
        T_vi[:3, :3] = lie.project_to_rotation(T_vi[:3, :3])
        for _ in range(iterations):
            y, G, Ep = measurement_model(T_vi, T_cv, camera, T_it, sizes)
            R = tag_noise_block(Ep, Sigma, config.sigma_px)
            r = (y_meas - y).reshape(M, 8)
            W = np.linalg.inv(R)
            H = np.einsum("mki,mkl,mlj->ij", G, W, G)
            g = np.einsum("mki,mkl,ml->i", G, W, r)
            try:
                d = np.linalg.solve(H, g)
            except np.linalg.LinAlgError:
                break
            T_vi = lie.se3_exp(d) @ T_vi
            if np.linalg.norm(d) < 1e-12:
                break
        y, G, Ep = measurement_model(T_vi, T_cv, camera, T_it, sizes)
        z = lie.transform_points(T_cv @ T_vi, np.concatenate([tagmap[i].corners_map() for i in ids_k]))
        if np.any(z[:, 2] <= config.min_depth):
            continue
        R = tag_noise_block(Ep, Sigma, config.sigma_px)
        r = (y_meas - y).reshape(M, 8)
        W = np.linalg.inv(R)
        cost = float(np.einsum("mk,mkl,ml->", r, W, r))
        H = np.einsum("mki,mkl,mlj->ij", G, W, G)
        costs.append((cost, T_vi))
        if best is None or cost < best[0]:
            best = (cost, T_vi, H)
    if best is None:
        return None
    cost, T_vi, H = best
    gate = chi2_ppf(config.gate_prob, 8 * M - 6)
    if config.gating and cost > gate:
        return None
    if reject_ambiguous:
        # another pose, distinct from the best (5 cm or 2 degrees), that fits as well
        for c, T in costs:
            d = lie.se3_log(T @ lie.se3_inverse(T_vi))
            if c <= gate and (np.linalg.norm(d[:3]) > 0.05 or np.linalg.norm(d[3:]) > np.radians(2.0)):
                return None
    try:
        P = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(P)):
        return None
    return T_vi, sym(P)

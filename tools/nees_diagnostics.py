"""Where does the filters' remaining over-confidence come from? NEES by error kind.

    python tools/nees_diagnostics.py [--runs 100] [--steps 600] [--seed 5]

SLS flights (no video: simulated corners), B runs each, tags perturbed once per run by one
kind of installation error at a time (stated in each tag's own frame, about its centre),
then TIE-EKF, Schmidt with first-order tag consider states (``schmidt-pose``: eps_tau, eq.
[18b]), Schmidt with the corners' second-order moments (``schmidt``, the default) and the
fully augmented filter on the same numbers. Prints the average 6-dof NEES (95 % band about
5.5-6.5 for 100 runs), its position and rotation 3-dof parts (expected 3 each) and the mean
position RMSE.
"""
from __future__ import annotations

import argparse

import numpy as np

from estimator import lie
from estimator.ekf import FilterConfig, TagEKF
from estimator.tagmap import covariance_tag_to_world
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


def nees_and_rmse(sc, cfg: FilterConfig, fl: dict, split: bool = False):
    """(average 6-dof NEES, mean position RMSE) of the B filters of ``fl``; with ``split``
    also the position and rotation 3-dof NEES."""
    B = fl["T0"].shape[0]
    n = len(fl["v"])
    ids = sc.tagmap.ids
    dt = 1.0 / sc.rate_hz
    f = TagEKF(sc.camera, fl["tagmap"], sc.T_cv, cfg, batch=B)
    f.initialize(fl["T0"], np.broadcast_to(sc.P0, (B, 6, 6)))
    nees, nees_p, nees_r, se = np.zeros(B), np.zeros(B), np.zeros(B), np.zeros(B)

    def q(e, P):
        return np.einsum("bi,bi->b", e, np.linalg.solve(P, e[..., None])[..., 0])

    for k in range(n):
        f.predict(dt, fl["v"][k], fl["w"][k], sc.Sigma_twist)
        f.update(ids, fl["c"][k], fl["vis"][k])
        T = fl["T_true"][k + 1]
        e = lie.se3_log(T @ lie.se3_inverse(f.T_vi))
        P = f.P
        nees += q(e, P)
        if split:
            nees_p += q(e[:, :3], P[:, :3, :3])
            nees_r += q(e[:, 3:], P[:, 3:, 3:])
        p_est = -np.einsum("bji,bj->bi", f.T_vi[:, :3, :3], f.T_vi[:, :3, 3])
        se += ((p_est - (-T[:3, :3].T @ T[:3, 3])) ** 2).sum(-1)
    out = (float((nees / n).mean()), float(np.sqrt(se / n).mean()))
    if split:
        out += (float((nees_p / n).mean()), float((nees_r / n).mean()))
    return out


def tag_frame_level(sc, sigma_xyz, sigma_rpy_deg) -> InstallSpec:
    """All tags perturbed by the same per-axis sigmas in each tag's own frame."""
    S = install_sigma(sigma_xyz, sigma_rpy_deg)
    ids = tuple(sc.tagmap.ids)
    return InstallSpec("diag", ids, np.stack([covariance_tag_to_world(sc.tagmap[i].T_it, S) for i in ids]))


#: The filters compared, by name: FilterConfig keywords.
FILTERS = {"tie": dict(mode="tie"), "schmidt-pose": dict(mode="schmidt", consider="pose"),
           "schmidt": dict(mode="schmidt"), "augmented": dict(mode="augmented")}

CASES = {
    "in-plane 5 cm": ([0.05, 0.05, 0.0], [0.0, 0.0, 0.0]),
    "out of plane 5 cm": ([0.0, 0.0, 0.05], [0.0, 0.0, 0.0]),
    "about the normal 5 deg": ([0.0, 0.0, 0.0], [0.0, 0.0, 5.0]),
    "about the normal 2.5 deg": ([0.0, 0.0, 0.0], [0.0, 0.0, 2.5]),
    "in-plane 2.5 cm + 2.5 deg": ([0.025, 0.025, 0.0], [0.0, 0.0, 2.5]),
    "in-plane 5 cm + 5 deg": ([0.05, 0.05, 0.0], [0.0, 0.0, 5.0]),
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--modes", default=",".join(FILTERS),
                    help=f"comma-separated out of {', '.join(FILTERS)}")
    args = ap.parse_args(argv)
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

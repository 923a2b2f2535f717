"""How well a site's rendered camera can be solved at a standing pose, without the service.

Renders the site's camera (link.fakevehicle.render, as `tagnav sitl` and the fake vehicle do)
at a vehicle pose given in the site's NED frame, detects the tags (estimator.detect), and
solves the pose by PnP from every corner; over several noise seeds it prints each tag's mean
corner residual (detected - projected, px) and the PnP vehicle position error (NED, mm). A bias
here is the simulated camera's, not the filter's: what `tagnav sitl` and the fake vehicle can
resolve at that pose at best.

    python tools/render_pnp_bias.py                       # the SITL wall: on the ground at home
    python tools/render_pnp_bias.py --ned 1.5 0 -0.8      # the pattern's centre
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    import cv2

    from estimator.detect import Detector
    from estimator.frames import ned_from_config
    from gcs.assembly import load_cameras, load_map
    from gcs.config import load_config
    from link.fakevehicle.render import Renderer

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--site", default=str(ROOT / "configs" / "sites" / "sitl-wall.toml"))
    ap.add_argument("--ned", nargs=3, type=float, default=[0.0, 0.0, -0.1], metavar=("N", "E", "D"),
                    help="the vehicle's body origin in the site's NED frame, level, facing north (m)")
    ap.add_argument("--seeds", type=int, default=10, help="renders, each with its own pixel noise")
    ap.add_argument("--noise", type=float, default=2.0, help="pixel noise sigma (grey levels), as tagnav sitl")
    a = ap.parse_args(argv)

    cfg = load_config(a.site)
    _, camera, T_cv = load_cameras(cfg)[0]
    tagmap = load_map(cfg)
    T_ned_map = ned_from_config(vars(cfg.map))
    tags = [(t.id, t.size, t.T_it) for t in tagmap.tags.values()]
    T_ned_v = np.eye(4)
    T_ned_v[:3, 3] = a.ned
    T_map_v = np.linalg.inv(T_ned_map) @ T_ned_v
    T_vi = np.linalg.inv(T_map_v)
    det = Detector(tagmap.family)
    residual: dict[int, list] = {}
    errors = []
    for seed in range(a.seeds):
        r = Renderer(camera, tags, family=tagmap.family, T_cv=T_cv, seed=seed, noise_sigma=a.noise)
        img = r.render(T_vi)
        truth = r.project_corners(T_vi)
        ds = [d for d in det.detect(img, camera) if d.tag_id in tagmap.tags]
        if len(ds) < 2:
            print(f"seed {seed}: {len(ds)} tag(s) detected, no PnP")
            continue
        for d in ds:
            residual.setdefault(d.tag_id, []).append(d.corners - truth[d.tag_id])
        obj = np.concatenate([tagmap.tags[d.tag_id].corners_map() for d in ds])
        uv = camera.undistort(np.concatenate([d.corners for d in ds]))
        ok, rv, tv = cv2.solvePnP(obj, uv.astype(np.float64), camera.K, None, flags=cv2.SOLVEPNP_ITERATIVE)
        R, _ = cv2.Rodrigues(rv)
        T_cm = np.eye(4)
        T_cm[:3, :3], T_cm[:3, 3] = R, tv[:, 0]
        T_map_v_est = np.linalg.inv(T_cm) @ T_cv
        errors.append((T_ned_map @ T_map_v_est)[:3, 3] - np.asarray(a.ned))
    print(f"site {a.site}, vehicle at NED {a.ned} m, level, {a.seeds} renders with noise {a.noise:g}")
    print(f"{'tag':>4}  {'corner residual mean dx, dy (px)':>34}  renders")
    for tid in sorted(residual):
        m = np.mean(residual[tid], axis=(0, 1))
        print(f"{tid:>4}  {m[0]:+16.3f}, {m[1]:+.3f}{'':>10}  {len(residual[tid])}")
    if errors:
        e = 1000 * np.array(errors)
        print(f"PnP vehicle position error N / E / D: mean {e[:, 0].mean():+.2f} / {e[:, 1].mean():+.2f} / "
              f"{e[:, 2].mean():+.2f} mm, std {e[:, 0].std():.2f} / {e[:, 1].std():.2f} / {e[:, 2].std():.2f} mm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

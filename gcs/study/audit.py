"""``tagnav audit``: each tag's installation error from a recorded flight (docs/schmidt.md).

    tagnav audit flight.tnrec --level 0.001 --out-map audited.toml --png audit.png --json audit.json

Reads a recording (.tnrec: gcs/record.py; .mcap: gcs/mcap_record.py), rebuilds the camera, map,
mount and detector exactly as the live service had them (gcs.replay.core_from_meta), detects the tags of every frame, and runs
:func:`estimator.smoother.audit_flight` (augmented filter + batch smoother, prior-release loop).
Prints a table, writes the corrected tag map (TOML, world-frame posterior Sigma_tau), a PNG of
the map with the flagged tags and their error ellipses, and a JSON report. Exit code 0 when no
tag is flagged, 1 when some are, 2 on bad input.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from estimator import lie
from estimator.smoother import AuditFrame, AuditResult, audit_flight, with_tolerance
from estimator.tagmap import tagmap_to_toml


def simulated_flight(sc, T_tags, duration=30.0, rate=15.0, seed=0, n_sub=2):
    """AuditFrames of a scenario ``sc`` flown without video: ideal-pixel corners of the tags at
    ``T_tags`` (the map's order) + noise, twists + noise (``n_sub`` per frame interval);
    returns (frames, true poses)."""
    from link.fakevehicle.scenario import simulate_measurements

    ids = sc.tagmap.ids
    sizes = sc.tagmap.arrays(ids)[2]
    rng = np.random.default_rng(seed)
    dt = 1.0 / rate
    t = np.arange(int(duration * rate) + 1) * dt
    T_true = sc.trajectory.pose(t)
    c, vis = simulate_measurements(sc.camera, sc.T_cv, T_true[:, None], T_tags[None], sizes, sc.sigma_px, rng)
    frames = []
    for k in range(len(t)):
        segs = []
        if k:
            for s in range(n_sub):
                v, w = sc.trajectory.twist(t[k - 1] + (s + 0.5) * dt / n_sub)
                segs.append((dt / n_sub, v + sc.sigma_v * rng.standard_normal(3),
                             w + sc.sigma_w * rng.standard_normal(3)))
        dets = [(ids[j], c[k, 0, j]) for j in range(len(ids)) if vis[k, 0, j]]
        frames.append(AuditFrame(float(t[k]), segs, dets))
    return frames, T_true


def frames_from_recording(path, warn=None):
    """(camera, tagmap, T_cv, Sigma_w, sigma_px, [AuditFrame]) from a recording (``warn(msg)``:
    e.g. a truncated tail, after which the audit uses the frames before it)."""
    from gcs.replay import core_events

    core = None
    frames = []
    t_prev = None
    for core, kind, h, img in core_events(path, warn=warn):
        if kind != "F":
            continue
        t_us = int(h["capture_time_us"])
        if t_prev is not None and t_us <= t_prev:
            continue                                  # late or repeated frame, as the core does
        dets = core.detector.detect(img, camera=core.camera)
        segs = []
        if t_prev is not None:
            timeout = int(core.cfg["telemetry_timeout_s"] * 1e6)
            segs = [(dt, v, w) for dt, v, w, _ in core.twists.segments(t_prev, t_us, timeout)]
        core.twists.prune(t_us)
        frames.append(AuditFrame(t_us * 1e-6, segs, [(int(d.tag_id), np.asarray(d.corners)) for d in dets]))
        t_prev = t_us
    if not frames:
        from gcs.recording import RecordError

        raise RecordError(f"{path}: the recording holds no frames")
    return core.camera, core.tagmap, core.T_cv, core.Sigma_w, float(core.cfg["sigma_px"]), frames


def centre_covariance(T_bar_it, cov_eps) -> np.ndarray:
    """Covariance (3, 3) of the tag centre from that of eps: d c = rho + phi x t = [1, -t^] eps."""
    J = np.hstack([np.eye(3), -lie.so3_hat(T_bar_it[:3, 3])])
    return J @ cov_eps @ J.T


def plot_audit(result: AuditResult, tagmap, path, exaggerate: float = 10.0) -> None:
    """Map seen from the front (x-z) and from above (x-y): every tag, flagged tags in red with
    their estimated displacement and 2-sigma centre ellipse, both scaled by ``exaggerate``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    for ax, (a, b, name) in zip(axes, [(0, 2, "front (x-z)"), (0, 1, "top (x-y)")]):
        for i in tagmap.ids:
            t = tagmap[i]
            c = t.T_it[:3, 3]
            au = result.tags.get(i)
            color = "tab:red" if au is not None and au.flagged else ("tab:green" if au is not None else "0.6")
            ax.plot(c[a], c[b], "s", color=color, ms=8)
            ax.annotate(str(i), (c[a], c[b]), textcoords="offset points", xytext=(6, 6))
            if au is None:
                continue
            d = au.displacement * exaggerate
            ax.annotate("", (c[a] + d[a], c[b] + d[b]), (c[a], c[b]), arrowprops=dict(arrowstyle="->", color=color))
            C = centre_covariance(t.T_it, au.cov)[np.ix_([a, b], [a, b])] * exaggerate ** 2
            lam, V = np.linalg.eigh(C)
            ang = np.degrees(np.arctan2(V[1, 1], V[0, 1]))
            w, h = 2 * 2 * np.sqrt(np.clip(lam[::-1], 0, None))
            ax.add_patch(Ellipse((c[a] + d[a], c[b] + d[b]), w, h, angle=ang, fill=False, color=color))
        ax.set_title(f"{name}: displacement and 2-sigma, x{exaggerate:g}")
        ax.set_xlabel("xyz"[a] + " (m)")
        ax.set_ylabel("xyz"[b] + " (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    fig.suptitle(f"tag audit, level {result.level:g}: flagged {result.flagged or 'none'} (red)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def report_table(result: AuditResult) -> str:
    rows = [f"{'id':>4} {'frames':>7} {'|d| cm':>7} {'dx cm':>7} {'dy cm':>7} {'dz cm':>7} {'rot deg':>8} "
            f"{'d2':>9} {'p':>9} flag"]
    for i in sorted(result.tags):
        t = result.tags[i]
        d = t.displacement * 100
        rows.append(f"{i:>4} {t.frames:>7} {np.linalg.norm(d):7.2f} {d[0]:7.2f} {d[1]:7.2f} {d[2]:7.2f} "
                    f"{t.rotation_deg:8.2f} {t.d2:9.2f} {t.p_value:9.2e} {'MOVED' if t.flagged else ''}")
    return "\n".join(rows)


def write_outputs(result: AuditResult, tagmap, out_map=None, png=None, json_out=None) -> None:
    if out_map:
        Path(out_map).write_text(tagmap_to_toml(result.corrected_map(tagmap)))
    if png:
        plot_audit(result, tagmap, png)
    if json_out:
        Path(json_out).write_text(json.dumps(result.as_dict(), indent=1))


def configure(parser) -> None:
    from gcs.config import SCHEMA

    # the live audit's settings are the defaults: one source (gcs/config_schema.py SCHEMA, [audit])
    audit = SCHEMA["audit"]
    parser.add_argument("file", help="recording (.mcap or .tnrec) written by tagnav record or service.record")
    parser.add_argument("--level", type=float, default=audit["level"].default,
                        help=f"significance level of the per-tag test (default {audit['level'].default:g}, audit.level)")
    parser.add_argument("--tolerance-m", type=float, default=audit["tolerance_m"].default,
                        help="installation tolerance (1 sigma per tag axis, m) for tags the map gives as exact "
                             f"(default {audit['tolerance_m'].default:g}, audit.tolerance_m)")
    parser.add_argument("--tolerance-deg", type=float, default=audit["tolerance_deg"].default,
                        help=f"the same for rotation, degrees (default {audit['tolerance_deg'].default:g})")
    parser.add_argument("--out-map", default=None, help="write the corrected tag map (TOML) here")
    parser.add_argument("--png", default=None, help="write the map with flagged tags and error ellipses here")
    parser.add_argument("--json", dest="json_out", default=None, help="write the audit report as JSON here")


def run(args) -> int:
    from gcs.cli import EXIT_USAGE, describe_os_error, error
    from gcs.recording import RecordError

    if not Path(args.file).is_file():
        return error(f"{args.file}: {'not a file' if Path(args.file).exists() else 'no such file'}", EXIT_USAGE)
    try:
        camera, tagmap, T_cv, Sigma_w, sigma_px, frames = frames_from_recording(
            args.file, warn=lambda m: print(f"warning: {m}", file=sys.stderr))
        tagmap = with_tolerance(tagmap, args.tolerance_m, args.tolerance_deg)
        result = audit_flight(camera, tagmap, T_cv, frames, Sigma_w, sigma_px, level=args.level)
    except (RecordError, OSError, ValueError, KeyError) as exc:
        msg = describe_os_error(exc, args.file) if isinstance(exc, OSError) else str(exc)
        return error(msg if str(args.file) in msg else f"{args.file}: {msg}", EXIT_USAGE)
    print(f"{args.file}: {result.n_frames} frames, {result.n_observations} tag views, level {args.level:g}")
    print(report_table(result))
    write_outputs(result, tagmap, args.out_map, args.png, args.json_out)
    return 1 if result.flagged else 0

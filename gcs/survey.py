"""``tagnav survey``: the tag map of a site, and each tag's Sigma_tau, from a walk-through.

``tagnav survey SOURCE --out site.toml`` reads the frames of SOURCE (a TagNav recording,
.tnrec or MCAP, which carries its calibration and map; a video file or a folder of images
with ``--calibration``), keeps keyframes (a new tag in view, or the tags moved by
``--min-motion`` pixels since the last keyframe), detects the tags and bundle-adjusts
camera and tag poses (estimator/survey.py). The gauge, what fixes the map frame:

- ``--anchor ID``: that tag's pose is exact, from ``--anchor-pose X Y Z ROLL PITCH YAW``
  (m, degrees, ZYX) or from ``--map`` (default: the tag's frame is the map frame);
- ``--points FILE``: corners the user measured (CSV ``tag,corner,x,y,z,sigma``), three or
  more off a line, e.g. the corners of two or three tags (then no anchor is needed);
- otherwise the tags of ``--map`` (or of the recording's map) are priors with their Sigma_tau
  (``--priors ID ...`` picks some); a map tag the images disagree with is reported moved,
  and released from the gauge.

It writes the map (native TOML, docs/tag-map.md: every tag's pose and its Sigma_tau,
world frame), ``--report`` (JSON) and ``--png`` (top-down view with 3-sigma ellipses), and
prints a table: per tag its views, sigma in mm and degrees (tag axes), corner RMS, and
against the map its displacement and whether it moved. Exit 1 when a map tag moved.
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm")
RECORDING_EXTENSIONS = (".tnrec", ".mcap")


class SourceError(ValueError):
    """A frame source that cannot be read (names the file and what was wrong)."""


# ============================================================================ frame sources
def recording_source(path):
    """(meta, frames) of a recording (gcs/recording_read.py, either format): frames yields
    (index, grey image)."""
    from gcs.recording import RecordError
    from gcs.recording_read import read_meta, read_recording

    path = Path(path)
    try:
        meta = read_meta(path)
    except RecordError as exc:
        raise SourceError(str(exc)) from None

    def frames():
        n = 0
        try:
            for kind, _, img in read_recording(path):
                if kind == "F":
                    yield n, img
                    n += 1
        except RecordError as exc:
            raise SourceError(str(exc)) from None

    return meta, frames()


def file_frames(path, every: int = 1):
    """(index, grey image) of a video file or of an image folder (sorted by name), every
    ``every``-th frame."""
    import cv2

    path = Path(path)
    if path.is_dir():
        names = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
        if not names:
            raise SourceError(f"{path}: no images ({', '.join(IMAGE_EXTENSIONS)}) in this folder")
        for n, p in enumerate(names):
            if n % every:
                continue
            img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise SourceError(f"{p}: not an image OpenCV can read")
            yield n, img
        return
    if not path.exists():
        raise SourceError(f"{path}: no such file or folder")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise SourceError(f"{path}: not a video OpenCV can open (nor a recording, nor an image folder)")
    n = 0
    try:
        while True:
            ok, img = cap.read()
            if not ok:
                break
            if n % every == 0:
                yield n, (cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img)
            n += 1
    finally:
        cap.release()
    if n == 0:
        raise SourceError(f"{path}: the video has no frame OpenCV can decode")


def open_source(path, calibration=None, every: int = 1):
    """(camera, map text or None, map label, frames) of a recording, video or image folder;
    a video or a folder needs ``calibration`` (a file camera.calibration reads)."""
    from estimator.camera import load_camera

    path = Path(path)
    camera, map_text, map_label = None, None, None
    if path.suffix.lower() in RECORDING_EXTENSIONS:
        from gcs.recording import recorded_camera

        meta, frames = recording_source(path)
        camera = recorded_camera(meta, source=f"{path}: meta camera.calibration")
        m = meta["files"].get("map.file")
        if m:
            map_text, map_label = m["text"], m["path"]
        if every > 1:
            frames = ((n, img) for n, img in frames if n % every == 0)
    else:
        if path.is_dir() and not any(p.suffix.lower() in IMAGE_EXTENSIONS for p in path.iterdir()):
            raise SourceError(f"{path}: no images ({', '.join(IMAGE_EXTENSIONS)}) in this folder")
        if not path.exists():
            raise SourceError(f"{path}: no such file or folder")
        frames = file_frames(path, every)
    if calibration is not None:
        camera = load_camera(calibration)
    if camera is None:
        raise SourceError(f"{path}: a video or an image folder needs --calibration (the camera's calibration file)")
    return camera, map_text, map_label, frames


# ============================================================================ keyframes
def _detect(detector, img, cam):
    """(tag_id, ideal-pixel corners) of the tags in ``img``. A Kalibr aprilgrid's tags
    (``aprilgrid36h11``) are refined on the board's X-junctions, as ``tagnav calibrate`` does
    (estimator.calibboard): each tag corner touches a black corner square, which pulls the
    detector's line fit of the edges (on real photos, tags 80 px across: the board's spacing
    1.5 % long with the line fit, 0.1 % with the X-junctions, docs/calibration-howto.md)."""
    if detector.family != "aprilgrid36h11":
        return [(d.tag_id, d.corners) for d in detector.detect(img, camera=cam)]
    from estimator.calibboard import _refine_xcorners

    out = []
    for d in detector.detect(img):
        c = _refine_xcorners(img, d.corners)
        if np.all(np.isfinite(c)):
            out.append((d.tag_id, cam.undistort(c)))
    return out


def select_keyframes(frames, detector, camera, min_motion_px: float = 15.0, progress=None):
    """Detections ``{tag_id: ideal-pixel corners}`` of the keyframes: a frame is kept when it
    sees a tag the last keyframe did not, or its common tags moved by ``min_motion_px`` (the
    median corner displacement). Returns (keyframes, frame indices, frames read, camera)."""
    keys, index = [], []
    last: dict | None = None
    n_read = 0
    cam = camera
    for n, img in frames:
        n_read += 1
        if not cam.size_known or (cam.width, cam.height) != (img.shape[1], img.shape[0]):
            cam = cam.for_frame(img.shape[1], img.shape[0])
        obs: dict[int, np.ndarray] = {}
        dup = set()
        for tag_id, corners in _detect(detector, img, cam):
            if tag_id in obs:
                dup.add(tag_id)
            obs[tag_id] = corners
        for i in dup:                # one id twice in a frame: which is which is unknown
            del obs[i]
        if not obs:
            continue
        keep = last is None or bool(set(obs) - set(last))
        if not keep and last is not None:
            common = [i for i in obs if i in last]
            moved = np.median([np.linalg.norm(obs[i] - last[i], axis=1).mean() for i in common]) if common else 0
            keep = moved >= min_motion_px
        if keep:
            keys.append(obs)
            index.append(n)
            last = obs
        if progress and n_read % 100 == 0:
            progress(f"{n_read} frames read, {len(keys)} keyframes")
    return keys, index, n_read, cam


# ============================================================================ outputs
def report_lines(result, frame_index=None) -> list[str]:
    lines = [f"{len(result.tags)} tags from {len(result.T_ci)} keyframes, {result.n_corners} corners: "
             f"RMS {result.rms_px:.3f} px, corner noise {result.sigma_px:.3f} px, {result.outliers} beyond "
             f"the robust threshold",
             f"{'id':>4} {'role':>8} {'views':>5} {'rms px':>7} {'sigma x,y,z mm (tag axes)':>26} "
             f"{'sigma rx,ry,rz deg':>20} {'moved mm':>9} {'deg':>6} {'p':>8}"]
    for i in sorted(result.tags):
        t = result.tags[i]
        sm = ",".join(f"{v:.1f}" for v in t.sigma_mm)
        sd = ",".join(f"{v:.2f}" for v in t.sigma_deg)
        mv = "" if t.moved is None else \
            f"{1000 * np.linalg.norm(t.displacement):9.1f} {t.rotation_deg:6.2f} {t.p_value:8.1e}{' MOVED' if t.moved else ''}"
        lines.append(f"{i:4d} {t.role:>8} {t.views:5d} {t.rms_px:7.3f} {sm:>26} {sd:>20} {mv}")
    if result.few_views:
        lines.append(f"seen in fewer than 3 keyframes (walk past them again): tag ids {result.few_views}")
    if result.unreached_tags:
        lines.append(f"not connected to the gauge by any chain of views (not in the map): tag ids {result.unreached_tags}")
    if result.released:
        lines.append(f"released from the gauge (their map pose disagrees with the images): tag ids {result.released}")
    if result.moved:
        lines.append(f"moved against the map: tag ids {result.moved}")
    return lines


def draw_top_down(result, path, existing=None, title: str = "survey") -> None:
    """The map from above (x-y): each tag as a bar along its x axis with its centre's 3-sigma
    ellipse (x 10), the keyframes' camera positions, map tags in grey, moved ones in red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    from estimator import lie

    fig, ax = plt.subplots(figsize=(8, 7))
    cams = np.array([lie.se3_inverse(T, validate=False)[:3, 3] for T in result.T_ci.values()]).reshape(-1, 3)
    if len(cams):
        ax.plot(cams[:, 0], cams[:, 1], ".", color="tab:blue", ms=3, label="keyframes")
    if existing is not None:
        for i in existing.ids:
            t = existing[i]
            a = t.T_it[:3, 3] + np.outer([-0.5, 0.5], t.T_it[:3, 0] * t.size)
            ax.plot(a[:, 0], a[:, 1], "-", color="0.6", lw=3, alpha=0.6)
    for i, t in result.tags.items():
        c = t.T_it[:3, 3]
        a = c + np.outer([-0.5, 0.5], t.T_it[:3, 0] * t.size)
        color = "tab:red" if t.moved else ("black" if t.role == "anchor" else "tab:green")
        ax.plot(a[:, 0], a[:, 1], "-", color=color, lw=2)
        ax.annotate(str(i), c[:2], textcoords="offset points", xytext=(3, 3), fontsize=8)
        S = t.Sigma[:2, :2]
        lam, V = np.linalg.eigh(0.5 * (S + S.T))
        if lam.max() > 0:
            ang = math.degrees(math.atan2(V[1, 1], V[0, 1]))
            w, h = (2 * 3 * 10 * np.sqrt(np.clip(lam[::-1], 0, None)))
            ax.add_patch(Ellipse(c[:2], w, h, angle=ang, fill=False, color=color, lw=0.8))
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{title}: {len(result.tags)} tags (3-sigma ellipses x 10; red: moved, grey: map)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ============================================================================ command
def configure(parser) -> None:
    parser.add_argument("source", help="a recording (.tnrec, .mcap), a video file or a folder of images")
    parser.add_argument("--out", required=True, help="the surveyed map (native TOML, with each tag's Sigma_tau)")
    parser.add_argument("--calibration", default=None, help="camera calibration (needed for a video or images)")
    parser.add_argument("--family", default=None, help="tag family (default: the map's, else tag36h11)")
    parser.add_argument("--size", type=float, default=None,
                        help="edge of the black square (m) of tags not in the map (default: the map's default)")
    parser.add_argument("--map", default=None, help="an existing map: the gauge (its tags as priors) and what "
                        "moved tags are reported against (a recording's own map by default)")
    parser.add_argument("--no-map", action="store_true", help="ignore the recording's map")
    parser.add_argument("--priors", type=int, nargs="+", default=None, help="only these map tags are priors")
    parser.add_argument("--anchor", type=int, default=None, help="the tag whose pose fixes the map frame")
    parser.add_argument("--anchor-pose", type=float, nargs=6, default=None, metavar=("X", "Y", "Z", "ROLL", "PITCH", "YAW"),
                        help="the anchor's pose (m, degrees, ZYX; default: from --map, else the map frame)")
    parser.add_argument("--points", default=None,
                        help="measured points as the gauge (or beside it): a CSV of lines 'tag,corner,x,y,z,sigma' "
                             "(corner 0-3: top-left, top-right, bottom-right, bottom-left as you face the tag; map metres; sigma in m)")
    parser.add_argument("--every", type=int, default=1, help="read every N-th frame")
    parser.add_argument("--min-motion", type=float, default=15.0, help="pixels the tags move between keyframes")
    parser.add_argument("--sigma-px", type=float, default=0.5, help="corner noise assumed for the weights (px)")
    parser.add_argument("--level", type=float, default=0.01, help="significance of the moved-tag test")
    parser.add_argument("--report", default=None, help="JSON report here")
    parser.add_argument("--png", default=None, help="top-down view here")
    parser.add_argument("--name", default="survey", help="the map's name")


def read_points(path, size_of: dict) -> list:
    """Measured corners from a CSV (``tag,corner,x,y,z,sigma``; '#' comments, an optional
    header line): a list of estimator.survey.MeasuredPoint. Errors name the file and line."""
    from estimator.survey import SurveyError, corner_point

    pts = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line or (n == 1 and line.lower().startswith("tag")):
            continue
        parts = [x.strip() for x in line.split(",")]
        try:
            if len(parts) != 6:
                raise ValueError(f"expected 6 fields (tag,corner,x,y,z,sigma), got {len(parts)}")
            tag, corner = int(parts[0]), int(parts[1])
            x, y, z, sigma = (float(v) for v in parts[2:])
            if tag not in size_of:
                raise ValueError(f"tag id {tag} is not seen in any keyframe")
            if not (math.isfinite(sigma) and sigma > 0):
                raise ValueError(f"sigma must be > 0 (m), got {parts[5]}")
            pts.append(corner_point(tag, corner, size_of[tag], [x, y, z], sigma))
        except (ValueError, SurveyError) as exc:
            raise SourceError(f"{path}: line {n}: {exc}") from None
    if not pts:
        raise SourceError(f"{path}: no measured points")
    return pts


def _gauge(args, existing, size_of):
    from estimator import lie
    from estimator.survey import Prior

    if args.anchor is not None:
        if args.anchor_pose is not None:
            x, y, z, r, p, yw = args.anchor_pose
            R = lie.euler_zyx_to_rotation(math.radians(r), math.radians(p), math.radians(yw))
            T = lie.make_transform(R, np.array([x, y, z]))
        elif existing is not None and args.anchor in existing:
            T = existing[args.anchor].T_it
        else:
            T = np.eye(4)
        return {args.anchor: Prior(T, fixed=True)}
    if existing is None:
        return None
    ids = existing.ids if args.priors is None else args.priors
    bad = [i for i in ids if i not in existing]
    if bad:
        raise SourceError(f"--priors: tag id {bad[0]} is not in the map (ids {existing.ids})")
    return {i: Prior(existing[i].T_it, existing[i].Sigma) for i in ids}


def run(args) -> int:
    from estimator.camera import CameraError
    from estimator.detect import Detector
    from estimator.survey import SurveyError, corner_residuals, survey
    from estimator.tagmap import TagMapError, load_tagmap, parse_tagmap, tagmap_to_toml
    from gcs.cli import EXIT_FAILURE, EXIT_USAGE, describe_os_error, error

    try:
        import scipy  # noqa: F401
    except ImportError:
        return error("survey: needs scipy (pip install 'tagnav[survey]')", EXIT_USAGE)
    if args.every < 1:
        return error(f"survey: --every must be >= 1, got {args.every}")
    try:
        camera, map_text, map_label, frames = open_source(args.source, args.calibration, args.every)
        existing = None
        if args.map is not None:
            existing = load_tagmap(args.map, family=args.family)
        elif map_text is not None and not args.no_map:
            existing = parse_tagmap(map_text, Path(map_label).suffix, source=f"{args.source}: map {map_label}",
                                    family=args.family)
        family = args.family or (existing.family if existing is not None else "tag36h11")
        detector = Detector(family=family)
        keys, index, n_read, camera = select_keyframes(frames, detector, camera, args.min_motion,
                                                       progress=lambda m: print(m, flush=True))
    except (SourceError, CameraError, TagMapError, ValueError) as exc:
        return error(f"survey: {exc}")
    except OSError as exc:
        return error(f"survey: {describe_os_error(exc)}")
    print(f"{args.source}: {n_read} frames read, {len(keys)} keyframes", flush=True)
    if not keys:
        return error(f"survey: {args.source}: no {family} tag detected in any frame")
    seen = sorted({i for k in keys for i in k})
    default = args.size if args.size is not None else (
        float(np.median([existing[i].size for i in existing.ids])) if existing is not None and len(existing) else None)
    size_of = {}
    for i in seen:
        if existing is not None and i in existing:
            size_of[i] = existing[i].size
        elif default is not None:
            size_of[i] = default
        else:
            return error(f"survey: tag id {i} is not in a map: give its size with --size (m)")
    try:
        points = read_points(args.points, size_of) if args.points else []
        gauge = _gauge(args, existing, size_of) if (args.anchor is not None or not points) else {}
    except SourceError as exc:
        return error(f"survey: {exc}")
    except OSError as exc:
        return error(f"survey: {describe_os_error(exc)}")
    if gauge is None:
        return error("survey: nothing fixes the map frame: give --anchor ID (and --anchor-pose), --map or --points")
    try:
        result = survey(camera.K, keys, size_of, gauge, family=family, sigma_px=args.sigma_px, existing=existing,
                        level=args.level, progress=lambda m: print(m, flush=True), points=points)
    except SurveyError as exc:
        return error(str(exc))
    tm = result.tagmap(args.name)
    # a tag placed so loosely that a map may not hold it (estimator.tagmap's bounds on Sigma_tau,
    # world frame) is left out of the map, and said so
    from estimator.tagmap import MAX_INSTALL_SIGMA_DEG, MAX_INSTALL_SIGMA_M, TagMap

    sd = {i: np.sqrt(np.clip(np.diag(t.Sigma), 0, None)) for i, t in tm.tags.items()}
    loose = sorted(i for i, v in sd.items() if v[:3].max() > MAX_INSTALL_SIGMA_M
                   or np.degrees(v[3:]).max() > MAX_INSTALL_SIGMA_DEG)
    if loose:
        tm = TagMap(tm.family, {i: t for i, t in tm.tags.items() if i not in loose}, tm.name)
    out = Path(args.out)
    out.write_text(tagmap_to_toml(tm))
    for line in report_lines(result):
        print(line)
    if loose:
        print(f"left out of the map, their sigma beyond {MAX_INSTALL_SIGMA_M} m or {MAX_INSTALL_SIGMA_DEG:g} deg "
              f"(seen too little): tag ids {loose}")
    print(f"map: {out}")
    if args.report:
        res = corner_residuals(camera.K, result, keys)
        d = dict(source=str(args.source), frames_read=n_read, keyframe_frames=[index[k] for k in sorted(result.T_ci)],
                 camera=dict(K=camera.K.tolist(), width=camera.width, height=camera.height, model=camera.model),
                 result=result.as_dict(),
                 residual_p95_px={int(i): float(np.percentile(np.linalg.norm(r, axis=-1), 95)) for i, r in res.items()})
        Path(args.report).write_text(json.dumps(d, indent=1))
        print(f"report: {args.report}")
    if args.png:
        draw_top_down(result, args.png, existing, title=args.name)
        print(f"top-down view: {args.png}")
    return EXIT_FAILURE if result.moved else 0


def main(argv=None) -> int:  # pragma: no cover - `tagnav survey` is the entry point
    p = argparse.ArgumentParser(prog="tagnav survey")
    configure(p)
    return run(p.parse_args(argv))

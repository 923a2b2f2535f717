"""``tagnav calibrate``: the camera's intrinsics and lens distortion from views of a board.

``tagnav calibrate SOURCE --board aprilgrid --cols 6 --rows 6 --tag-size 0.088 --tag-spacing 0.3
--out camera.yaml`` (or ``--target april.yaml``, Kalibr's target file; ``--board chessboard
--cols 9 --rows 6 --square 0.0245``; ``--board charuco --cols 5 --rows 7 --square 0.04
--marker 0.03 --dictionary DICT_4X4_50``). SOURCE is a video file, a folder of images or a
TagNav recording (.tnrec, .mcap). The board is found in every ``--every``-th frame, blurred
views are dropped, up to ``--max-views`` views are chosen for coverage and pose diversity,
OpenCV calibrates (``--model radtan``: ``cv2.calibrateCameraExtended``; ``fisheye``:
``cv2.fisheye.calibrate``) and views far above the median error are rejected and the
calibration run again (estimator/calibboard.py).

Writes the OpenCV FileStorage YAML that ``camera.calibration`` reads (with the RMS error,
each parameter's standard deviation and the views used), ``--ros`` a ROS camera_info YAML,
``--png`` the coverage of the image by the used points and their residuals.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np


def configure(parser) -> None:
    parser.add_argument("source", help="a video file, a folder of images or a recording (.tnrec, .mcap)")
    parser.add_argument("--out", required=True, help="the calibration (OpenCV FileStorage YAML)")
    parser.add_argument("--board", choices=("aprilgrid", "chessboard", "charuco"), default=None,
                        help="the board (or --target)")
    parser.add_argument("--target", default=None, help="Kalibr's target yaml (aprilgrid or checkerboard)")
    parser.add_argument("--cols", type=int, default=None, help="aprilgrid: tags across; chessboard: inner corners "
                        "across; charuco: squares across")
    parser.add_argument("--rows", type=int, default=None, help="the same, down")
    parser.add_argument("--tag-size", type=float, default=None, help="aprilgrid: tagSize (m, measured)")
    parser.add_argument("--tag-spacing", type=float, default=0.3, help="aprilgrid: tagSpacing (gap / tagSize)")
    parser.add_argument("--square", type=float, default=None, help="chessboard, charuco: square edge (m, measured)")
    parser.add_argument("--marker", type=float, default=None, help="charuco: marker edge (m)")
    parser.add_argument("--dictionary", default="DICT_4X4_50", help="charuco: ArUco dictionary")
    parser.add_argument("--model", choices=("radtan", "fisheye"), default="radtan",
                        help="radtan (k1 k2 p1 p2 k3) or fisheye (equidistant, k1..k4)")
    parser.add_argument("--fix-k3", action="store_true", help="radtan: hold k3 at 0 (narrow lenses)")
    parser.add_argument("--every", type=int, default=1, help="look at every N-th frame")
    parser.add_argument("--max-views", type=int, default=40, help="views given to the calibration")
    parser.add_argument("--outlier-factor", type=float, default=3.0,
                        help="reject views whose RMS error is above this x the median")
    parser.add_argument("--name", default="camera", help="camera_name in the files")
    parser.add_argument("--ros", default=None, help="also write a ROS camera_info YAML here")
    parser.add_argument("--png", default=None, help="coverage and residuals here")
    parser.add_argument("--report", default=None, help="JSON report (per view) here")


def board_from_args(args):
    from estimator.calibboard import AprilGrid, Charuco, Chessboard, board_from_kalibr

    if args.target:
        import yaml

        text = Path(args.target).read_text()
        return board_from_kalibr(yaml.safe_load(text), source=args.target)
    if args.board is None:
        raise ValueError("--board or --target: say which board is in the frames")
    need = {"aprilgrid": ("cols", "rows", "tag_size"), "chessboard": ("cols", "rows", "square"),
            "charuco": ("cols", "rows", "square", "marker")}[args.board]
    missing = [f"--{n.replace('_', '-')}" for n in need if getattr(args, n) is None]
    if missing:
        raise ValueError(f"--board {args.board} needs {', '.join(missing)}")
    if args.board == "aprilgrid":
        return AprilGrid(args.cols, args.rows, args.tag_size, args.tag_spacing)
    if args.board == "chessboard":
        return Chessboard(args.cols, args.rows, args.square)
    return Charuco(args.cols, args.rows, args.square, args.marker, args.dictionary)


def frames_of(source, every: int):
    from gcs.survey import RECORDING_EXTENSIONS, file_frames, recording_source

    if Path(source).suffix.lower() in RECORDING_EXTENSIONS:
        _, frames = recording_source(source)
        return ((n, img) for n, img in frames if n % every == 0)
    return file_frames(source, every)


def write_opencv(path, cal, board) -> None:
    """OpenCV FileStorage YAML as estimator.camera reads it (camera_matrix,
    distortion_coefficients, distortion_model, image size) plus the calibration's figures."""
    import cv2

    cam = cal.camera
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_name", cam.name)
    fs.write("image_width", cam.width)
    fs.write("image_height", cam.height)
    fs.write("distortion_model", "fisheye" if cam.model == "fisheye" else "radtan")
    fs.write("camera_matrix", cam.K)
    d = cam.dist[:4] if cam.model == "fisheye" else cam.dist[:5]
    fs.write("distortion_coefficients", np.asarray(d, float).reshape(1, -1))
    fs.write("rms_reprojection_error_px", cal.rms_px)
    fs.write("std_deviations", np.array([cal.std[k] for k in cal.std], float).reshape(1, -1))
    fs.write("std_deviation_names", " ".join(cal.std))
    fs.write("views_used", len(cal.used))
    fs.write("board", f"{board}")
    fs.release()


def write_ros(path, cal) -> None:
    import yaml

    cam = cal.camera
    K = cam.K
    d = cam.dist[:4] if cam.model == "fisheye" else cam.dist[:5]
    P = np.zeros((3, 4))
    P[:, :3] = K
    doc = dict(image_width=cam.width, image_height=cam.height, camera_name=cam.name,
               camera_matrix=dict(rows=3, cols=3, data=[float(x) for x in K.ravel()]),
               distortion_model="equidistant" if cam.model == "fisheye" else "plumb_bob",
               distortion_coefficients=dict(rows=1, cols=len(d), data=[float(x) for x in d]),
               rectification_matrix=dict(rows=3, cols=3, data=[float(x) for x in np.eye(3).ravel()]),
               projection_matrix=dict(rows=3, cols=4, data=[float(x) for x in P.ravel()]))
    Path(path).write_text(yaml.safe_dump(doc, sort_keys=False))


def draw(cal, path) -> None:
    """Left: the used points over the image (coverage), coloured by view. Middle: residual
    vectors (x 50). Right: RMS per view, rejected views in red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cam = cal.camera
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.6))
    used = cal.used
    for n, v in enumerate(used):
        ax[0].plot(v.img[:, 0], v.img[:, 1], ".", ms=2, color=plt.cm.viridis(n / max(len(used) - 1, 1)))
    for v, r in zip(used, cal.residuals):
        ax[1].quiver(v.img[:, 0], v.img[:, 1], r[:, 0], r[:, 1], angles="xy", scale_units="xy", scale=1 / 50,
                     width=0.002, color="tab:blue")
    for a, t in zip(ax[:2], ("coverage: the used board points", "residuals x 50")):
        a.set_xlim(0, cam.width)
        a.set_ylim(cam.height, 0)
        a.set_aspect("equal")
        a.set_title(t)
    seen = [v for v in cal.views if not math.isnan(v.rms_px)]
    ax[2].bar(range(len(seen)), [v.rms_px for v in seen], color=["tab:blue" if v.used else "tab:red" for v in seen])
    ax[2].set_xlabel("view (red: rejected)")
    ax[2].set_ylabel("RMS px")
    ax[2].set_title(f"RMS {cal.rms_px:.3f} px over {len(used)} views")
    fig.suptitle(f"{cam.name}: {cam.width}x{cam.height}, fx {cam.K[0, 0]:.2f} fy {cam.K[1, 1]:.2f} "
                 f"cx {cam.K[0, 2]:.2f} cy {cam.K[1, 2]:.2f}, {cam.model}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run(args) -> int:
    from estimator.calibboard import BoardDetector, CalibrationError, calibrate
    from estimator.camera import load_camera
    from gcs.cli import EXIT_USAGE, describe_os_error, error
    from gcs.survey import SourceError

    if args.every < 1:
        return error(f"calibrate: --every must be >= 1, got {args.every}")
    try:
        board = board_from_args(args)
        det = BoardDetector(board)
        views, size, n = [], None, 0
        for idx, gray in frames_of(args.source, args.every):
            n += 1
            if size is None:
                size = (gray.shape[1], gray.shape[0])
            elif size != (gray.shape[1], gray.shape[0]):
                return error(f"calibrate: {args.source}: frame {idx} is {gray.shape[1]}x{gray.shape[0]}, "
                             f"the first was {size[0]}x{size[1]}: one camera, one resolution", EXIT_USAGE)
            v = det.detect(gray, idx)
            if v is not None:
                views.append(v)
            if n % 50 == 0:
                print(f"{n} frames read, the board in {len(views)}", flush=True)
        if size is None:
            return error(f"calibrate: {args.source}: no frames")
        print(f"{args.source}: {n} frames, the board ({board.kind}) found in {len(views)}", flush=True)
        cal = calibrate(views, size[0], size[1], model=args.model, max_views=args.max_views,
                        outlier_factor=args.outlier_factor, fix_k3=args.fix_k3, name=args.name,
                        progress=lambda m: print(m, flush=True))
    except (SourceError, CalibrationError, ValueError) as exc:
        return error(f"calibrate: {exc}")
    except OSError as exc:
        return error(f"calibrate: {describe_os_error(exc)}")
    write_opencv(args.out, cal, board)
    load_camera(args.out)          # what camera.calibration will read: fail here, not in flight
    K = cal.camera.K
    print(f"RMS reprojection error {cal.rms_px:.3f} px over {len(cal.used)} views "
          f"({sum(1 for v in cal.views if v.reason.startswith('outlier'))} rejected as outliers, "
          f"{sum(1 for v in cal.views if v.reason.startswith('blurred'))} blurred)")
    for name, value in (("fx", K[0, 0]), ("fy", K[1, 1]), ("cx", K[0, 2]), ("cy", K[1, 2])):
        print(f"  {name} = {value:10.3f} px  +- {cal.std[name]:.3f}")
    names = list(cal.std)[4:]
    for name, value in zip(names, cal.camera.dist):
        print(f"  {name} = {value:+.6f}  +- {cal.std[name]:.6f}")
    print(f"calibration: {args.out}")
    if args.ros:
        write_ros(args.ros, cal)
        load_camera(args.ros)
        print(f"ROS camera_info: {args.ros}")
    if args.png:
        draw(cal, args.png)
        print(f"coverage and residuals: {args.png}")
    if args.report:
        Path(args.report).write_text(json.dumps(dict(
            source=str(args.source), board=str(board), model=cal.camera.model, rms_px=cal.rms_px,
            K=K.tolist(), dist=cal.camera.dist.tolist(), std=cal.std,
            views=[dict(frame=v.frame, points=len(v.obj), sharpness=v.sharpness, rms_px=v.rms_px, used=v.used,
                        reason=v.reason) for v in cal.views]), indent=1))
    return 0

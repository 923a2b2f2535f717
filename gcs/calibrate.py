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
    vectors (magnified by a power of ten). Right: RMS per view, rejected views in red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cam = cal.camera
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.6))
    used = cal.used
    for n, v in enumerate(used):
        ax[0].plot(v.img[:, 0], v.img[:, 1], ".", ms=2, color=plt.cm.viridis(n / max(len(used) - 1, 1)))
    norms = np.concatenate([np.linalg.norm(r, axis=1) for r in cal.residuals]) if cal.residuals else np.ones(1)
    gain = float(10 ** np.floor(np.log10(20.0 / max(float(np.percentile(norms, 95)), 1e-6))))  # 95 % under ~20 px
    for v, r in zip(used, cal.residuals):
        ax[1].quiver(v.img[:, 0], v.img[:, 1], r[:, 0], r[:, 1], angles="xy", scale_units="xy", scale=1 / gain,
                     width=0.002, color="tab:blue")
    for a, t in zip(ax[:2], ("coverage: the used board points", f"residuals x {gain:g}")):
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


# ============================================================================ printing the board
#: Paper sizes (mm, portrait) of the printed boards and tag sheets (gcs/study/tag_sheets.py).
PAPER_MM = {"a4": (210.0, 297.0), "letter": (215.9, 279.4), "a3": (297.0, 420.0), "a2": (420.0, 594.0),
            "a1": (594.0, 841.0), "a0": (841.0, 1189.0)}
BOARD_MARGIN_MM = 8.0
BOARD_TEXT_MM = 22.0


def board_page_figure(board, paper: str = "a4"):
    """A matplotlib Figure of the board at its exact size (1 axis unit = 1 mm on paper),
    black parts as vector rectangles, with a 100 mm scale bar and the board's numbers
    (Kalibr's target yaml for an aprilgrid). ValueError when it does not fit on ``paper``."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    from estimator.calibboard import AprilGrid, Charuco, Chessboard
    from estimator.tagfamily import tag_bitmap

    if paper not in PAPER_MM:
        raise ValueError(f"paper must be one of {sorted(PAPER_MM)}, got {paper!r}")
    PW, PH = PAPER_MM[paper]
    if isinstance(board, AprilGrid):
        bw, bh = board.extent
        pad = board.tag_size * board.tag_spacing         # the corner squares reach this far out
        w, h = 1000 * (bw + 2 * pad), 1000 * (bh + 2 * pad)
        note = (f"target_type: 'aprilgrid'  tagCols: {board.cols}  tagRows: {board.rows}  "
                f"tagSize: {board.tag_size:g}  tagSpacing: {board.tag_spacing:g}")
    elif isinstance(board, Chessboard):
        w, h = 1000 * board.square * (board.cols + 1), 1000 * board.square * (board.rows + 1)
        pad = 0.0
        note = (f"chessboard {board.cols + 1} x {board.rows + 1} squares ({board.cols} x {board.rows} inner corners), "
                f"square {1000 * board.square:g} mm")
    elif isinstance(board, Charuco):
        w, h = 1000 * board.square * board.squares_x, 1000 * board.square * board.squares_y
        pad = 0.0
        note = (f"ChArUco {board.squares_x} x {board.squares_y}, square {1000 * board.square:g} mm, "
                f"marker {1000 * board.marker:g} mm, {board.dictionary}")
    else:
        raise TypeError(f"unknown board {board!r}")
    landscape = w > PW - 2 * BOARD_MARGIN_MM and w <= PH - 2 * BOARD_MARGIN_MM
    if landscape:
        PW, PH = PH, PW
    if w > PW - 2 * BOARD_MARGIN_MM or h + BOARD_TEXT_MM > PH - 2 * BOARD_MARGIN_MM:
        raise ValueError(f"board {w:.0f} x {h:.0f} mm does not fit on {paper.upper()} with {BOARD_MARGIN_MM:g} mm "
                         f"margins; use a larger --paper-size (a3 ... a0) or a smaller board")
    fig = Figure(figsize=(PW / 25.4, PH / 25.4))
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(0, PW)
    ax.set_ylim(0, PH)
    ax.set_axis_off()
    x0, y0 = (PW - w) / 2, PH - BOARD_MARGIN_MM - h     # lower-left of the board's extent

    def box(x, y, bw_, bh_):
        ax.add_patch(Rectangle((x, y), bw_, bh_, facecolor="black", edgecolor="none", linewidth=0))

    if isinstance(board, AprilGrid):
        ox, oy = x0 + 1000 * pad, y0 + 1000 * pad       # board origin: tag 0's lower-left corner
        cell = 1000 * board.tag_size / 10
        sq = 1000 * pad
        for i in range(board.cols * board.rows):
            c = board.tag_corners(i)[3] * 1000            # lower-left corner, mm
            bits = tag_bitmap("aprilgrid36h11", i)[1:-1, 1:-1]
            for r in range(10):
                cc = 0
                while cc < 10:
                    if bits[r, cc] < 128:
                        c1 = cc
                        while c1 < 10 and bits[r, c1] < 128:
                            c1 += 1
                        box(ox + c[0] + cc * cell, oy + c[1] + (9 - r) * cell, (c1 - cc) * cell, cell)
                        cc = c1
                    else:
                        cc += 1
            s = 1000 * board.tag_size
            for dx, dy in ((-sq, -sq), (s, -sq), (s, s), (-sq, s)):
                box(ox + c[0] + dx, oy + c[1] + dy, sq, sq)
    elif isinstance(board, Chessboard):
        s = 1000 * board.square
        for r in range(board.rows + 1):
            for c in range(board.cols + 1):
                if (r + c) % 2 == 0:
                    box(x0 + c * s, y0 + h - (r + 1) * s, s, s)
    else:
        px_per_mm = 10
        img = board.board().generateImage((int(round(w * px_per_mm)), int(round(h * px_per_mm))))
        ax.imshow(img, cmap="gray", vmin=0, vmax=255, extent=(x0, x0 + w, y0, y0 + h), interpolation="nearest")
    yb = y0 - 8
    xb = (PW - 100.0) / 2
    ax.plot([xb, xb + 100.0], [yb, yb], color="black", linewidth=0.8)
    for k in range(11):
        ax.plot([xb + 10 * k, xb + 10 * k], [yb, yb + (2 if k % 5 else 3.5)], color="black", linewidth=0.5)
    ax.text(PW / 2, yb - 3, "100 mm: check with a ruler (print at 100 %, no scaling); measure the printed "
            + ("tagSize" if isinstance(board, AprilGrid) else "square") + " and give that to tagnav calibrate",
            ha="center", va="top", fontsize=7)
    ax.text(PW / 2, yb - 8, note, ha="center", va="top", fontsize=7, family="monospace")
    return fig


def write_board_pdf(board, out, paper: str = "a4") -> None:
    from matplotlib.backends.backend_pdf import PdfPages

    fig = board_page_figure(board, paper)
    with PdfPages(out, metadata={"Title": f"TagNav calibration board: {board.kind}", "Creator": "tagnav tags"}) as pdf:
        pdf.savefig(fig)


def board_from_file(path):
    """A board from a Kalibr target yaml file."""
    import yaml

    from estimator.calibboard import board_from_kalibr

    return board_from_kalibr(yaml.safe_load(Path(path).read_text()), source=str(path))


def board_command(args) -> int:
    """``tagnav tags --board target.yaml --out board.pdf``."""
    from gcs.cli import EXIT_USAGE, describe_os_error, error

    try:
        board = board_from_file(args.board)
        write_board_pdf(board, args.out, args.paper_size)
    except OSError as exc:
        return error(f"tags: {describe_os_error(exc, args.board)}", EXIT_USAGE)
    except ValueError as exc:
        return error(f"tags: {exc}", EXIT_USAGE)
    print(f"wrote the {board.kind} board of {args.board} to {args.out} ({args.paper_size.upper()}, exact size)")
    return 0

"""Camera calibration from views of a board: the boards, their detection, the choice of views
and OpenCV's calibration (``cv2.calibrateCameraExtended``; ``cv2.fisheye.calibrate`` for the
equidistant model). Not a solver of our own: this module picks what OpenCV is given and
reads what it returns.

Boards (board frame: x right, y up the printed board, z out of its face, metres):
- :class:`AprilGrid`: Kalibr's aprilgrid (``kalibr_create_target_pdf --type apriltag``):
  ``cols`` x ``rows`` tag36h11 tags with a 2-cell black border (family ``aprilgrid36h11``),
  ids row by row from the bottom left, ``tag_size`` the outer edge of a tag's black square,
  ``tag_spacing`` the gap between tags as a fraction of it (GridCalibrationTargetAprilgrid
  ::createGridPoints; tests/test_aprilgrid.py). Each detected tag gives its four corners, so
  a partly seen board still counts.
- :class:`Chessboard`: ``cols`` x ``rows`` inner corners, ``square`` m (OpenCV's
  ``findChessboardCornersSB``, the whole board or nothing).
- :class:`Charuco`: OpenCV's ChArUco board (``squares_x`` x ``squares_y`` squares,
  ``square`` and ``marker`` m, an ArUco dictionary).

Choice of views: frames where the board is blurred (the variance of the Laplacian over the
board under half the median) are dropped; of the rest, farthest-point sampling over where the
board is in the image, how large and how tilted (the ratios of opposite sides of its outline)
picks ``max_views``; after a first calibration, views whose RMS error is above
``outlier_factor`` x the median are rejected and the calibration run again.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from estimator.camera import Camera

MIN_POINTS = 8             # a view with fewer board points is not used
POINT_OUTLIER_SIGMAS = 5.0


class CalibrationError(ValueError):
    """The views cannot give a calibration (says why: too few views, no board found)."""


# =============================================================================== boards
@dataclass(frozen=True)
class AprilGrid:
    cols: int
    rows: int
    tag_size: float
    tag_spacing: float
    kind: str = "aprilgrid"

    def __post_init__(self):
        if self.cols < 1 or self.rows < 1 or not self.tag_size > 0 or not self.tag_spacing >= 0:
            raise ValueError(f"aprilgrid: need cols, rows >= 1, tagSize > 0, tagSpacing >= 0; got {self}")

    @property
    def family(self) -> str:
        return "aprilgrid36h11"

    def tag_corners(self, tag_id: int) -> np.ndarray:
        """Board-frame corners (4, 3) of ``tag_id`` in the conventions order (top-left,
        top-right, bottom-right, bottom-left)."""
        step = self.tag_size * (1.0 + self.tag_spacing)
        x0, y0 = (tag_id % self.cols) * step, (tag_id // self.cols) * step
        s = self.tag_size
        return np.array([[x0, y0 + s, 0], [x0 + s, y0 + s, 0], [x0 + s, y0, 0], [x0, y0, 0]], float)

    @property
    def extent(self) -> tuple[float, float]:
        step = self.tag_size * (1.0 + self.tag_spacing)
        return (self.cols - 1) * step + self.tag_size, (self.rows - 1) * step + self.tag_size

    def tag_poses(self, T_wb=None) -> list:
        """(tag_id, tag_size, T_wt) of every tag, the board at ``T_wb`` (board -> world): the
        scene of a renderer (estimator.tagmap corner convention: tag centre, y up)."""
        T_wb = np.eye(4) if T_wb is None else np.asarray(T_wb, float)
        out = []
        for i in range(self.cols * self.rows):
            c = self.tag_corners(i).mean(axis=0)
            T = np.eye(4)
            T[:3, 3] = c
            out.append((i, self.tag_size, T_wb @ T))
        return out


@dataclass(frozen=True)
class Chessboard:
    cols: int              # inner corners along x
    rows: int              # inner corners along y
    square: float
    kind: str = "chessboard"

    def __post_init__(self):
        if self.cols < 2 or self.rows < 2 or not self.square > 0:
            raise ValueError(f"chessboard: need at least 2 x 2 inner corners and a square > 0; got {self}")

    def points(self) -> np.ndarray:
        """Inner corners (rows * cols, 3), OpenCV's order (row by row)."""
        g = np.mgrid[0:self.cols, 0:self.rows].T.reshape(-1, 2) * self.square
        return np.column_stack([g, np.zeros(len(g))])


@dataclass(frozen=True)
class Charuco:
    squares_x: int
    squares_y: int
    square: float
    marker: float
    dictionary: str = "DICT_4X4_50"
    kind: str = "charuco"

    def __post_init__(self):
        if self.squares_x < 2 or self.squares_y < 2 or not 0 < self.marker < self.square:
            raise ValueError(f"charuco: need at least 2 x 2 squares and 0 < marker < square; got {self}")

    def board(self):
        import cv2

        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square, self.marker, d)


def board_from_kalibr(doc: dict, source: str = "<target>"):
    """A board from Kalibr's target yaml (``target_type: aprilgrid`` with tagCols, tagRows,
    tagSize, tagSpacing; ``checkerboard`` with targetCols, targetRows, rowSpacingMeters,
    colSpacingMeters)."""
    if not isinstance(doc, dict) or "target_type" not in doc:
        raise ValueError(f"{source}: target_type: missing key (Kalibr target: aprilgrid or checkerboard)")
    kind = str(doc["target_type"]).strip("'\" ")

    def need(key, typ):
        if key not in doc:
            raise ValueError(f"{source}: {key}: missing key (target_type {kind})")
        try:
            return typ(doc[key])
        except (TypeError, ValueError):
            raise ValueError(f"{source}: {key}: expected a number, got {doc[key]!r}") from None

    try:
        if kind == "aprilgrid":
            return AprilGrid(need("tagCols", int), need("tagRows", int), need("tagSize", float), need("tagSpacing", float))
        if kind == "checkerboard":
            row, col = need("rowSpacingMeters", float), need("colSpacingMeters", float)
            if abs(row - col) > 1e-9 * max(row, col):
                raise ValueError(f"{source}: rowSpacingMeters {row} != colSpacingMeters {col}: square boards only")
            return Chessboard(need("targetCols", int), need("targetRows", int), col)
    except ValueError as exc:
        if str(exc).startswith(source):
            raise
        raise ValueError(f"{source}: {exc}") from None
    raise ValueError(f"{source}: target_type: {kind!r} is not supported; expected aprilgrid or checkerboard")


# =============================================================================== detection
@dataclass
class BoardView:
    """One view of the board: ``obj`` (N, 3) board points, ``img`` (N, 2) raw image pixels,
    ``frame`` (index in the source), ``sharpness`` (variance of the Laplacian over the board)."""

    frame: int
    obj: np.ndarray
    img: np.ndarray
    sharpness: float = 0.0
    rms_px: float = math.nan
    dropped: int = 0
    used: bool = False
    reason: str = ""


class BoardDetector:
    """Finds a board's points in grey frames (raw pixels: the distortion is what is fitted)."""

    def __init__(self, board):
        import cv2

        self.board = board
        if isinstance(board, AprilGrid):
            from estimator.detect import Detector

            self._det = Detector(family=board.family)
        elif isinstance(board, Charuco):
            self._det = cv2.aruco.CharucoDetector(board.board())
        elif not isinstance(board, Chessboard):
            raise TypeError(f"unknown board {board!r}")

    def detect(self, gray: np.ndarray, frame: int = 0) -> BoardView | None:
        import cv2

        b = self.board
        if isinstance(b, AprilGrid):
            dets = [d for d in self._det.detect(gray) if d.tag_id < b.cols * b.rows]
            if not dets:
                return None
            obj = np.concatenate([b.tag_corners(d.tag_id) for d in dets])
            img = np.concatenate([_refine_xcorners(gray, d.corners) for d in dets])
            ok = np.all(np.isfinite(img), axis=1)
            obj, img = obj[ok], img[ok]
        elif isinstance(b, Chessboard):
            ok, c = cv2.findChessboardCornersSB(gray, (b.cols, b.rows), flags=cv2.CALIB_CB_ACCURACY)
            if not ok:
                return None
            obj, img = b.points(), c.reshape(-1, 2).astype(float)
        else:
            cc, ids, _, _ = self._det.detectBoard(gray)
            if ids is None or len(ids) < MIN_POINTS:
                return None
            obj = b.board().getChessboardCorners()[ids.ravel()].astype(float)
            img = cc.reshape(-1, 2).astype(float)
        if len(obj) < MIN_POINTS:
            return None
        return BoardView(frame, obj, img, sharpness(gray, img))


def _refine_xcorners(gray: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """A tag's corners refined by cv2.cornerSubPix on the aprilgrid's X-junctions (each tag
    corner touches a black corner square diagonally), as Kalibr does: a saddle point, which a
    lens' curvature of the tag's edges cannot bias as it does the detector's line fit. The
    window spans 1.5 code cells (less than the 2-cell border and the 3-cell gaps); a corner
    that moves more than a cell is dropped (NaN)."""
    import cv2

    cell = float(np.mean(np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1))) / 10.0
    win = int(np.clip(round(1.5 * cell), 2, 8))
    pts = corners.astype(np.float32).reshape(-1, 1, 2).copy()
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
    try:
        cv2.cornerSubPix(gray, pts, (win, win), (-1, -1), crit)
    except cv2.error:
        return np.full((4, 2), np.nan)
    out = pts.reshape(4, 2).astype(float)
    out[np.linalg.norm(out - corners, axis=1) > max(cell, 1.0)] = np.nan
    return out


def sharpness(gray: np.ndarray, pts: np.ndarray) -> float:
    """Variance of the Laplacian inside the bounding box of ``pts``."""
    import cv2

    x0, y0 = np.floor(pts.min(axis=0)).astype(int)
    x1, y1 = np.ceil(pts.max(axis=0)).astype(int) + 1
    roi = gray[max(y0, 0):max(y1, 1), max(x0, 0):max(x1, 1)]
    if roi.size < 16:
        return 0.0
    return float(cv2.Laplacian(roi, cv2.CV_64F).var())


# =============================================================================== choice of views
def view_features(view: BoardView, width: int, height: int) -> np.ndarray:
    """Where the board is (centre), how large and how tilted it looks: (5,) numbers of order 1."""
    import cv2

    hull = cv2.convexHull(view.img.astype(np.float32)).reshape(-1, 2)
    # tilt: the homography of the board plane to the image, its perspective row (scaled)
    H, _ = cv2.findHomography(view.obj[:, :2], view.img)
    size = math.sqrt(max(cv2.contourArea(hull), 1.0) / (width * height))
    c = view.img.mean(axis=0)
    if H is None:
        tilt = np.zeros(2)
    else:
        H = H / H[2, 2]
        ext = np.ptp(view.obj[:, :2], axis=0).max()
        tilt = np.clip(H[2, :2] * ext * 3.0, -1.5, 1.5)
    return np.array([c[0] / width, c[1] / height, 2 * size, tilt[0], tilt[1]])


def choose_views(views: list, width: int, height: int, max_views: int = 40, blur_ratio: float = 0.5) -> list:
    """Drop blurred views (sharpness < ``blur_ratio`` x the median), then farthest-point
    sampling in :func:`view_features` space from the view that shows the most points."""
    if not views:
        return []
    med = float(np.median([v.sharpness for v in views]))
    for v in views:
        if v.sharpness < blur_ratio * med:
            v.reason = f"blurred (sharpness {v.sharpness:.0f} < {blur_ratio:g} x median {med:.0f})"
    sharp = [v for v in views if not v.reason]
    if len(sharp) <= max_views:
        return sharp
    F = np.array([view_features(v, width, height) for v in sharp])
    first = int(np.argmax([len(v.obj) for v in sharp]))
    chosen = [first]
    d = np.linalg.norm(F - F[first], axis=1)
    while len(chosen) < max_views:
        n = int(np.argmax(d))
        chosen.append(n)
        d = np.minimum(d, np.linalg.norm(F - F[n], axis=1))
    for n, v in enumerate(sharp):
        if n not in chosen:
            v.reason = "not chosen (a similar view was)"
    return [sharp[n] for n in sorted(chosen)]


# =============================================================================== calibration
RADTAN_NAMES = ("k1", "k2", "p1", "p2", "k3")
FISHEYE_NAMES = ("k1", "k2", "k3", "k4")


@dataclass
class Calibration:
    """The result: ``camera``; ``rms_px`` over all used points; ``std`` {name: standard
    deviation} of fx, fy, cx, cy and the distortion coefficients; ``views`` (every view, with
    its RMS, whether used, and why not)."""

    camera: Camera
    rms_px: float
    std: dict
    views: list
    residuals: list = field(default_factory=list)     # per used view: (N, 2) px

    @property
    def used(self) -> list:
        return [v for v in self.views if v.used]


def _run_opencv(views, size, model: str, fix_k3: bool):
    import cv2

    obj = [v.obj.astype(np.float32) for v in views]
    img = [v.img.astype(np.float32) for v in views]
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    if model == "fisheye":
        K0 = np.zeros((3, 3))
        D0 = np.zeros((4, 1))
        flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
        rms, K, D, rvecs, tvecs = cv2.fisheye.calibrate([o.reshape(-1, 1, 3) for o in obj],
                                                        [i.reshape(-1, 1, 2) for i in img], size, K0, D0,
                                                        flags=flags, criteria=crit)
        std = _fisheye_std(obj, img, K, D, rvecs, tvecs)
        return float(rms), K, D.ravel(), rvecs, tvecs, std
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    # without CALIB_USE_INTRINSIC_GUESS OpenCV starts from its own guess; these are only the outputs' shapes
    rms, K, D, rvecs, tvecs, sd_int, _, _ = cv2.calibrateCameraExtended(obj, img, size, np.eye(3), np.zeros(5),
                                                                         flags=flags, criteria=crit)
    sd = np.ravel(sd_int)
    std = dict(zip(("fx", "fy", "cx", "cy") + RADTAN_NAMES, (float(x) for x in sd[:9])))
    return float(rms), K, D.ravel()[:5], rvecs, tvecs, std


def _fisheye_std(obj, img, K, D, rvecs, tvecs) -> dict:
    """Standard deviations of (fx, fy, cx, cy, k1..k4) from cv2.fisheye.projectPoints' own
    Jacobian: the views' poses eliminated (Schur complement), the noise from the residuals."""
    import cv2

    H_ii = np.zeros((8, 8))
    S = np.zeros((8, 8))
    ss, m = 0.0, 0
    for o, i, r, t in zip(obj, img, rvecs, tvecs):
        p, J = cv2.fisheye.projectPoints(o.reshape(-1, 1, 3).astype(np.float64), r, t, K, D, alpha=0.0)
        res = p.reshape(-1, 2) - i.reshape(-1, 2)
        ss += float(np.sum(res ** 2))
        m += res.size
        Ji = J[:, :8]                      # f (2), c (2), k (4)
        Je = J[:, 8:14]                    # rvec (3), tvec (3)
        Hee = Je.T @ Je
        Hie = Ji.T @ Je
        H_ii += Ji.T @ Ji
        S += Hie @ np.linalg.solve(Hee, Hie.T)
    n = 8 + 6 * len(obj)
    sigma2 = ss / max(m - n, 1)
    cov = sigma2 * np.linalg.inv(H_ii - S)
    return dict(zip(("fx", "fy", "cx", "cy") + FISHEYE_NAMES, (float(x) for x in np.sqrt(np.diag(cov)))))


def _view_errors(views, K, D, rvecs, tvecs, model: str) -> list:
    import cv2

    out = []
    for v, r, t in zip(views, rvecs, tvecs):
        if model == "fisheye":
            p, _ = cv2.fisheye.projectPoints(v.obj.reshape(-1, 1, 3).astype(np.float64), r, t, K, D.reshape(4, 1))
        else:
            p, _ = cv2.projectPoints(v.obj.astype(np.float64), r, t, K, D)
        out.append(p.reshape(-1, 2) - v.img)
    return out


def calibrate(views: list, width: int, height: int, model: str = "radtan", max_views: int = 40,
              outlier_factor: float = 3.0, fix_k3: bool = False, name: str = "camera", progress=None) -> Calibration:
    """Calibrate from ``views`` (BoardView list of every frame where the board was found)."""
    if model not in ("radtan", "fisheye"):
        raise CalibrationError(f"calibrate: model must be 'radtan' or 'fisheye', got {model!r}")
    chosen = choose_views(views, width, height, max_views)
    if len(chosen) < 4:
        raise CalibrationError(f"calibrate: {len(chosen)} usable views of the board (of {len(views)} with a board); "
                               "need at least 4, better 20 or more at various distances and tilts")
    size = (int(width), int(height))
    for _ in range(6):
        rms, K, D, rvecs, tvecs, std = _run_opencv(chosen, size, model, fix_k3)
        res = _view_errors(chosen, K, D, rvecs, tvecs, model)
        # Points first: a corner refined onto the wrong feature (a steep view, a tag at the
        # border) is one point, not its view; beyond POINT_OUTLIER_SIGMAS of the corner noise
        # (the median residual of 2-D Gaussian noise is 1.18 sigma) it is dropped.
        norms = np.concatenate([np.linalg.norm(r, axis=1) for r in res])
        pt_limit = POINT_OUTLIER_SIGMAS * float(np.median(norms)) / 1.1774
        dropped = 0
        kept = []
        for v, r in zip(chosen, res):
            ok = np.linalg.norm(r, axis=1) <= pt_limit
            if not ok.all():
                dropped += int((~ok).sum())
                v.obj, v.img = v.obj[ok], v.img[ok]
                v.dropped += int((~ok).sum())
            if len(v.obj) >= MIN_POINTS:
                kept.append(v)
            else:
                v.reason = f"outlier (fewer than {MIN_POINTS} points left within {pt_limit:.2f} px)"
        per = np.array([math.sqrt(float(np.mean(np.sum(r ** 2, axis=1)))) for r in res])
        for v, e in zip(chosen, per):
            v.rms_px = float(e)
        limit = outlier_factor * float(np.median(per))
        bad = [v for v, e in zip(chosen, per) if e > limit and v in kept]
        if progress:
            progress(f"calibration: {len(chosen)} views, RMS {rms:.3f} px"
                     + (f"; {dropped} points beyond {pt_limit:.2f} px dropped" if dropped else "")
                     + (f"; {len(bad)} views above {limit:.2f} px rejected" if bad else ""))
        if (not bad and not dropped) or len(kept) - len(bad) < 4:
            break
        for v in bad:
            v.reason = f"outlier (RMS {v.rms_px:.2f} px > {outlier_factor:g} x median)"
        chosen = [v for v in kept if v not in bad]
    for v in chosen:
        v.used, v.reason = True, ""
    dist = D[:4] if model == "fisheye" else D[:5]
    cam = Camera(K=K, width=size[0], height=size[1], dist=dist, model=model, name=name)
    return Calibration(camera=cam, rms_px=float(rms), std=std, views=views, residuals=res)


def distortion_difference_px(a: Camera, b: Camera, n: int = 40) -> float:
    """Largest difference (px, at a's focal length) between the distortions of ``a`` and ``b``
    over a's image: both applied to the same normalised rays, the rays of a grid of a's pixels."""
    if a.width is None or a.height is None:
        raise ValueError(f"camera {a.name!r}: its image size is not known, so there is no image to compare over")
    u, v = np.meshgrid(np.linspace(0, a.width - 1, n), np.linspace(0, a.height - 1, n))
    ideal = a.undistort(np.stack([u, v], axis=-1).reshape(-1, 2))
    ok = np.all(np.isfinite(ideal), axis=1)
    K = a.K
    x = np.column_stack([(ideal[ok, 0] - K[0, 2]) / K[0, 0], (ideal[ok, 1] - K[1, 2]) / K[1, 1]])
    da = a.distort_normalized(x) - x
    db = b.distort_normalized(x) - x
    return float(np.max(np.linalg.norm((da - db) * [K[0, 0], K[1, 1]], axis=1)))

"""Camera model: pinhole intrinsics K plus lens distortion (paper eq. [12a], [14a]).

The filter works on *ideal pinhole pixels* (same K, no distortion): detected corners are
undistorted once with :meth:`Camera.undistort` and then the paper's model is exact.

Distortion models (OpenCV's definitions):
- ``"radtan"``: radial-tangential with OpenCV's rational terms, coefficients
  (k1, k2, p1, p2[, k3[, k4, k5, k6]]); OpenCV's 12 / 14 coefficient vectors add thin-prism
  (s1..s4) and tilt (taux, tauy) terms, accepted when those are zero, refused otherwise;
- ``"fisheye"``: equidistant (OpenCV fisheye = Kannala-Brandt with 4 terms), (k1, k2, k3, k4);
- ``"none"``: ideal pinhole.

A model is only invertible where its radial map r -> r_d increases: past that radius two
angles give the same pixel. :meth:`Camera.undistort` returns NaN for pixels outside that
field (and for pixels its iteration cannot invert to 1e-3 px) instead of a wrong point;
``np.isfinite`` is the mask.

The image size may be unknown (``width = height = None``, a calibration file without it):
the stream's first frame gives it through :meth:`Camera.for_frame`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from estimator.linalg import pair

DISTORTION_MODELS = ("none", "radtan", "fisheye")


# Plausible intrinsics: a focal length outside [0.04, 50] x the larger image side is a field
# of view beyond ~170 degrees or below ~1 degree, i.e. a unit mistake, not a camera.
MAX_IMAGE_SIDE = 16384
FOCAL_PER_SIDE = (0.04, 50.0)
#: A distortion coefficient beyond this is not a lens (OpenCV's rational model stays within tens)
MAX_DISTORTION = 1000.0


@dataclass(frozen=True)
class Camera:
    """Intrinsics ``K`` (3x3), distortion ``dist`` and image size in pixels (None: unknown
    until the first frame, see :meth:`for_frame`)."""

    K: np.ndarray
    width: int | None
    height: int | None
    dist: np.ndarray = field(default_factory=lambda: np.zeros(0))
    model: str = "none"
    name: str = "camera"

    def __post_init__(self):
        K = np.asarray(self.K, dtype=float)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"camera {self.name!r}: K must be a finite 3x3 matrix, got shape {K.shape}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1.0) > 1e-9 or np.any(K[2, :2] != 0) or K[1, 0] != 0:
            raise ValueError(f"camera {self.name!r}: K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
        if self.model not in DISTORTION_MODELS:
            raise ValueError(f"camera {self.name!r}: unknown distortion model {self.model!r}; expected one of {DISTORTION_MODELS}")
        d = np.asarray(self.dist, dtype=float).ravel()
        if not np.all(np.isfinite(d)):
            raise ValueError(f"camera {self.name!r}: distortion coefficients must be finite")
        if d.size and np.max(np.abs(d)) > MAX_DISTORTION:
            i = int(np.argmax(np.abs(d)))
            raise ValueError(f"camera {self.name!r}: distortion coefficient {i} = {d[i]:.6g} is out of range; expected "
                             f"each in [-{MAX_DISTORTION:g}, {MAX_DISTORTION:g}] (a lens model, not a calibration that diverged)")
        if self.model == "radtan":
            if d.size not in (4, 5, 8, 12, 14):
                raise ValueError(f"camera {self.name!r}: radtan needs 4, 5, 8, 12 or 14 coefficients "
                                 f"(k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [taux tauy]]]]), got {d.size}")
            extra = d[8:]
            if np.any(extra != 0):
                names = ("s1", "s2", "s3", "s4", "taux", "tauy")
                bad = ", ".join(f"{n} = {v:g}" for n, v in zip(names, extra) if v != 0)
                raise ValueError(f"camera {self.name!r}: thin-prism / tilted-sensor distortion terms are not "
                                 f"supported ({bad}); recalibrate without CALIB_THIN_PRISM_MODEL / CALIB_TILTED_MODEL")
            d = np.concatenate([d[:8], np.zeros(8 - min(d.size, 8))])
        elif self.model == "fisheye":
            if d.size != 4:
                raise ValueError(f"camera {self.name!r}: fisheye needs 4 coefficients (k1 k2 k3 k4), got {d.size}")
        else:
            if d.size and np.any(d != 0):
                raise ValueError(f"camera {self.name!r}: model 'none' takes no distortion coefficients")
            d = np.zeros(0)
        if (self.width is None) != (self.height is None):
            raise ValueError(f"camera {self.name!r}: give both image sides or neither, got {self.width}x{self.height}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", d)
        if self.width is None:
            return
        if not (0 < int(self.width) <= MAX_IMAGE_SIDE and 0 < int(self.height) <= MAX_IMAGE_SIDE):
            raise ValueError(f"camera {self.name!r}: image size {self.width}x{self.height} is out of range; "
                             f"expected each side in [1, {MAX_IMAGE_SIDE}] pixels")
        side = max(int(self.width), int(self.height))
        for name, f in (("fx", K[0, 0]), ("fy", K[1, 1])):  # field of view between ~1 and ~175 degrees
            if not FOCAL_PER_SIDE[0] * side <= f <= FOCAL_PER_SIDE[1] * side:
                raise ValueError(f"camera {self.name!r}: focal length {name} = {f:.6g} px is out of range for a "
                                 f"{self.width}x{self.height} image; expected [{FOCAL_PER_SIDE[0] * side:g}, "
                                 f"{FOCAL_PER_SIDE[1] * side:g}] px")
        for name, c, n in (("cx", K[0, 2], int(self.width)), ("cy", K[1, 2], int(self.height))):
            if not -0.5 * n <= c <= 1.5 * n:
                raise ValueError(f"camera {self.name!r}: principal point {name} = {c:.6g} px is out of range; "
                                 f"expected [{-0.5 * n:g}, {1.5 * n:g}] px (near the image)")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    # ---------------------------------------------------------------- image size
    @property
    def size_known(self) -> bool:
        return self.width is not None

    def for_frame(self, width: int, height: int) -> "Camera":
        """This camera for frames of ``width`` x ``height``: itself when the sizes agree, a copy
        with that size when the calibration gave none; ValueError when they disagree (a
        calibration made at another resolution would project every tag wrong)."""
        if self.size_known:
            if (self.width, self.height) != (int(width), int(height)):
                raise ValueError(f"camera {self.name!r}: frames are {int(width)}x{int(height)} but the calibration "
                                 f"is for {self.width}x{self.height}; calibrate at the stream's resolution")
            return self
        return Camera(K=self.K, width=int(width), height=int(height), dist=self.dist, model=self.model, name=self.name)

    # ---------------------------------------------------------------- projection
    @property
    def has_distortion(self) -> bool:
        cached = self.__dict__.get("_has_dist")
        if cached is None:
            cached = self.model != "none" and bool(np.any(self.dist != 0))
            object.__setattr__(self, "_has_dist", cached)
        return cached

    @property
    def dist_floats(self) -> tuple:
        """``dist`` as a tuple of Python floats (unpacked per call on the hot paths)."""
        cached = self.__dict__.get("_dist_floats")
        if cached is None:
            cached = tuple(float(v) for v in self.dist)
            object.__setattr__(self, "_dist_floats", cached)
        return cached

    @property
    def max_distorted_radius(self) -> float:
        """Largest distorted normalised radius the model inverts uniquely (inf: everywhere);
        for fisheye the angle is also kept below 90 degrees (in front of the camera)."""
        cached = self.__dict__.get("_rd_max")
        if cached is None:
            cached = _max_distorted_radius(self)
            object.__setattr__(self, "_rd_max", cached)
        return cached

    def project_ideal(self, p_c) -> np.ndarray:
        """Camera-frame points (..., 3) -> ideal pinhole pixels (..., 2): D_p K z / Z."""
        p = np.asarray(p_c, dtype=float)
        return self._pixels(pair(p[..., 0] / p[..., 2], p[..., 1] / p[..., 2]))

    def _normalized(self, uv) -> np.ndarray:
        """Pixels (..., 2) -> normalised image coordinates: K^-1 (skew included)."""
        K = self.K
        y = (uv[..., 1] - K[1, 2]) / K[1, 1]
        return pair((uv[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0], y)

    def _pixels(self, xn) -> np.ndarray:
        """Normalised image coordinates (..., 2) -> pixels: K."""
        K = self.K
        x, y = xn[..., 0], xn[..., 1]
        return pair(K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2])

    def distort_normalized(self, xn) -> np.ndarray:
        """Normalised image coordinates (..., 2) -> distorted normalised coordinates."""
        xn = np.asarray(xn, dtype=float)
        if not self.has_distortion:
            return xn
        x, y = xn[..., 0], xn[..., 1]
        if self.model == "radtan":
            k1, k2, p1, p2, k3, k4, k5, k6 = self.dist_floats
            r2 = x * x + y * y
            radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
            xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            return pair(xd, yd)
        k1, k2, k3, k4 = self.dist
        r = np.hypot(x, y)
        th = np.arctan(r)
        th2 = th * th
        thd = th * (1 + th2 * (k1 + th2 * (k2 + th2 * (k3 + th2 * k4))))
        scale = np.where(r > 1e-12, thd / np.where(r > 1e-12, r, 1.0), 1.0)
        return pair(x * scale, y * scale)

    def project(self, p_c) -> np.ndarray:
        """Camera-frame points (..., 3) -> distorted pixels (..., 2), what the sensor sees."""
        p = np.asarray(p_c, dtype=float)
        return self._pixels(self.distort_normalized(pair(p[..., 0] / p[..., 2], p[..., 1] / p[..., 2])))

    def distort(self, uv) -> np.ndarray:
        """Ideal pinhole pixels (..., 2) -> distorted pixels (same K): where a point of the
        undistorted image is in the sensor's image (the inverse of :meth:`undistort`)."""
        return self._pixels(self.distort_normalized(self._normalized(np.asarray(uv, dtype=float))))

    def undistort(self, uv) -> np.ndarray:
        """Distorted pixels (..., 2) -> ideal pinhole pixels (same K); NaN for pixels outside
        the model's valid field (module doc), so ``np.isfinite(out).all(-1)`` is the mask."""
        uv = np.asarray(uv, dtype=float)
        if not self.has_distortion:
            return uv.copy()
        K = self.K
        xdn = self._normalized(uv)
        xd, yd = xdn[..., 0], xdn[..., 1]
        rd = np.hypot(xd, yd)
        if self.model == "fisheye":
            xn = _undistort_fisheye(self.dist, xdn, rd, self.max_distorted_radius)
        else:
            xn = _undistort_radtan(self, xdn)
            # Inside the invertible field only: past it the iteration converges to the fold.
            r = np.hypot(xn[..., 0], xn[..., 1])
            r_max = self.__dict__.get("_r_max")
            xn[r > (_radtan_r_max(self) if r_max is None else r_max)] = np.nan
        # Accept only what maps back onto the input (1e-3 px): never a wrong point.
        back = self.distort_normalized(xn)
        err = np.hypot(back[..., 0] - xd, back[..., 1] - yd) * max(K[0, 0], K[1, 1])
        xn[~(err < 1e-3)] = np.nan
        return self._pixels(xn)

    def in_image(self, uv, margin: float = 0.0) -> np.ndarray:
        """Boolean mask (...,) of pixels inside the image, ``margin`` pixels from the border."""
        uv = np.asarray(uv, dtype=float)
        return ((uv[..., 0] >= margin) & (uv[..., 0] <= self.width - 1 - margin)
                & (uv[..., 1] >= margin) & (uv[..., 1] <= self.height - 1 - margin))

    def projection_jacobian(self, p_c) -> np.ndarray:
        """d(ideal pixel)/d(camera point) (..., 2, 3): S_k = D_p K S of eq. [14a]."""
        p = np.asarray(p_c, dtype=float)
        X, Y, Z = p[..., 0], p[..., 1], p[..., 2]
        iz = 1.0 / Z
        S = np.zeros(p.shape[:-1] + (3, 3))
        S[..., 0, 0] = iz
        S[..., 0, 2] = -X * iz * iz
        S[..., 1, 1] = iz
        S[..., 1, 2] = -Y * iz * iz
        return np.einsum("ij,...jk->...ik", self.K[:2, :], S)


# ============================================================================ valid field
_R_SCAN = np.linspace(0.0, 20.0, 20001)        # normalised radius up to ~87 deg off-axis
_TH_SCAN = np.linspace(0.0, np.pi / 2, 20001)


def _radtan_radial(dist, r):
    k1, k2, p1, p2, k3, k4, k5, k6 = dist
    r2 = r * r
    return r * (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))


def _radtan_r_max(cam: "Camera") -> float:
    """Undistorted radius where r * radial(r) stops increasing (the fold), or the scan's end."""
    rd = _radtan_radial(cam.dist, _R_SCAN)
    bad = np.flatnonzero((np.diff(rd) <= 0) | ~np.isfinite(rd[1:]))
    r_max = float(_R_SCAN[bad[0]]) if bad.size else float(_R_SCAN[-1])
    object.__setattr__(cam, "_r_max", r_max)
    return r_max


def _fisheye_theta_d(dist, th):
    k1, k2, k3, k4 = dist
    t2 = th * th
    return th * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))


def _max_distorted_radius(cam: "Camera") -> float:
    if not cam.has_distortion:
        return float("inf")
    if cam.model == "fisheye":
        td = _fisheye_theta_d(cam.dist, _TH_SCAN[:-1])    # theta < 90 deg: in front of the camera
        bad = np.flatnonzero(np.diff(td) <= 0)
        return float(td[bad[0]] if bad.size else td[-1])
    return float(_radtan_radial(cam.dist, np.array([_radtan_r_max(cam)]))[0])


def _undistort_fisheye(dist, xdn, rd, rd_max):
    """Equidistant inverse: solve theta_d(theta) = r_d by Newton on the increasing branch
    (cv2.fisheye.undistortPoints has no such guard and folds back past it)."""
    ok = rd <= rd_max
    th = np.where(ok, np.minimum(rd, np.pi / 2 - 1e-6), 0.0)
    k1, k2, k3, k4 = dist
    for _ in range(30):
        t2 = th * th
        f = _fisheye_theta_d(dist, th) - rd
        df = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
        th = np.clip(th - f / np.where(np.abs(df) > 1e-12, df, 1e-12), 0.0, np.pi / 2 - 1e-9)
    scale = np.where(rd > 1e-12, np.tan(th) / np.where(rd > 1e-12, rd, 1.0), 1.0)
    xn = xdn * scale[..., None]
    xn[~ok] = np.nan
    return xn


def _radtan_and_jacobian(dist, x, y):
    """The radtan model at normalised (x, y) (1-D arrays): distorted (xd, yd) and the entries
    of its Jacobian d(xd, yd)/d(x, y), which is symmetric: (jxx, jxy, jyy)."""
    k1, k2, p1, p2, k3, k4, k5, k6 = dist
    r2 = x * x + y * y
    num = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    den = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
    radial = num / den
    # d radial / d r2 (quotient rule), and d r2 / dx = 2 x, d r2 / dy = 2 y
    drad = ((k1 + r2 * (2 * k2 + 3 * k3 * r2)) - radial * (k4 + r2 * (2 * k5 + 3 * k6 * r2))) / den
    xy = x * y
    xd = x * radial + 2 * p1 * xy + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * xy
    jxx = radial + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x
    jxy = 2 * xy * drad + 2 * p1 * x + 2 * p2 * y
    jyy = radial + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x
    return xd, yd, jxx, jxy, jyy


def _undistort_radtan(cam: "Camera", xdn):
    """OpenCV's fixed-point start, then Newton steps on the full model (analytic Jacobian,
    all points at once) until no point moves by more than 1e-15 (at most 4 steps)."""
    import cv2

    flat = xdn.reshape(-1, 1, 2).astype(np.float64)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)
    start = cv2.undistortPoints(flat, np.eye(3), cam.dist, None, None, np.eye(3), crit).reshape(-1, 2)
    target = xdn.reshape(-1, 2)
    tx, ty = target[:, 0], target[:, 1]
    x, y = start[:, 0].copy(), start[:, 1].copy()
    dist = cam.dist_floats
    for _ in range(4):
        xd, yd, jxx, jxy, jyy = _radtan_and_jacobian(dist, x, y)
        fx, fy = xd - tx, yd - ty
        det = jxx * jyy - jxy * jxy
        good = np.abs(det) > 1e-12
        det = np.where(good, det, 1.0)
        dx = np.where(good, (jyy * fx - jxy * fy) / det, 0.0)
        dy = np.where(good, (jxx * fy - jxy * fx) / det, 0.0)
        x -= dx
        y -= dy
        if not ((np.abs(dx) > 1e-15) | (np.abs(dy) > 1e-15)).any():   # NaN counts as settled
            break
    return pair(x, y).reshape(xdn.shape)


# =============================================================================== loading
# Parsers take the file *text*; only :func:`load_camera` touches the file system. A text is
# read into a plain tree (PyYAML, then OpenCV FileStorage for what PyYAML refuses, such as
# ORB-SLAM's ``data:[`` or XML), then each known layout is tried on the tree in turn.

class CameraError(ValueError):
    """A calibration that cannot be used; the message names the file and the key."""


def _cfail(source: str, key: str, msg: str):
    raise CameraError(f"{source}: {key}: {msg}")


def _make_camera(source: str, K, width, height, dist, model, name) -> Camera:
    try:
        return Camera(K=K, width=width, height=height, dist=dist, model=model, name=name)
    except ValueError as exc:
        raise CameraError(f"{source}: {exc}") from None


#: What each layout is recognised by (named in the error when nothing matches).
FORMATS = (
    "OpenCV FileStorage YAML/XML (camera_matrix or Camera_Matrix)",
    "ROS camera_info (camera_matrix.data)",
    "Kalibr / OpenVINS camchain (cam0.intrinsics)",
    "ORB-SLAM2/3 settings (Camera.fx or Camera1.fx)",
)

_MODEL_ALIASES = {"radtan": "radtan", "plumb_bob": "radtan", "rational_polynomial": "radtan",
                  "pinhole": "radtan", "fisheye": "fisheye", "equidistant": "fisheye",
                  "kannala_brandt": "fisheye", "kannalabrandt8": "fisheye", "none": "none"}


def _model_from_name(name, source: str, key: str, n_coeffs: int) -> str:
    if not isinstance(name, str) or name.lower() not in _MODEL_ALIASES:
        _cfail(source, key, f"unsupported distortion model {name!r}; expected radtan/plumb_bob/"
               "rational_polynomial or equidistant/fisheye/kannala_brandt")
    model = _MODEL_ALIASES[name.lower()]
    if model == "radtan" and n_coeffs == 0:
        model = "none"
    return model


#: A calibration file is a few kB (OpenCV's sample output with per-view image points ~50 kB)
MAX_CALIBRATION_BYTES = 1 << 20
MAX_CALIBRATION_ITEMS = 20_000   # values and lines: what bounds the parse time (estimator.tagmap.size_problem)
MAX_FS_SEQUENCE = 2000           # items of one OpenCV FileStorage sequence (read in quadratic time)


def _yaml_tree(text: str):
    """PyYAML with OpenCV's dialect: the ``%YAML:1.0`` directive (not YAML 1.1 syntax, so it
    is dropped) and ``!!opencv-matrix`` nodes (read as arrays)."""
    import re

    import yaml

    base: type = getattr(yaml, "CSafeLoader", yaml.SafeLoader)   # libyaml's where installed: a large file in a fraction of the time

    class Loader(base):  # type: ignore[valid-type,misc]
        pass

    def cvmat(loader, node):
        m = loader.construct_mapping(node, deep=True)
        try:
            a = np.asarray(m.get("data", []), dtype=float)
            rows, cols = int(m.get("rows", 1)), int(m.get("cols", a.size))
            return a.reshape(rows, cols, -1).squeeze(-1) if a.size == rows * cols else a.reshape(rows, cols, -1)
        except (TypeError, ValueError) as exc:   # rows/cols/data that do not make a matrix
            raise yaml.constructor.ConstructorError(None, None, f"opencv-matrix: {exc}", node.start_mark) from None

    Loader.add_constructor("tag:yaml.org,2002:opencv-matrix", cvmat)
    body = re.sub(r"\A\s*%YAML[: ]\s*\d\.\d[^\n]*\n", "", text)
    return yaml.load(body, Loader=Loader)   # noqa: S506 - a SafeLoader subclass


def _fs_value(n, budget=None):
    """cv2.FileNode -> plain Python (dicts, lists, numbers, strings, arrays for matrices).
    ``budget``: the nodes left to read ([count]); the binding reaches a sequence's item i in
    O(i) steps, so sequences are bounded (MAX_FS_SEQUENCE) and so is the whole tree."""
    budget = [MAX_CALIBRATION_ITEMS] if budget is None else budget
    budget[0] -= max(1, n.size()) if n.isSeq() or n.isMap() else 1
    if budget[0] < 0:
        raise ValueError(f"more than {MAX_CALIBRATION_ITEMS} values")
    if n.isMap():
        keys = list(n.keys())
        if {"rows", "cols", "data"} <= set(keys):
            m = n.mat()
            if m is not None:
                return np.asarray(m, dtype=float)
        return {k: _fs_value(n.getNode(k), budget) for k in keys}
    if n.isSeq():
        if n.size() > MAX_FS_SEQUENCE:
            raise ValueError(f"a sequence of {n.size()} items; expected at most {MAX_FS_SEQUENCE} "
                             "(a matrix is an opencv-matrix with rows, cols, data)")
        return [_fs_value(n.at(i), budget) for i in range(n.size())]
    if n.isInt():
        return int(n.real())
    if n.isReal():
        return float(n.real())
    if n.isString():
        return n.string()
    return None


def _fs_tree(text: str, xml: bool):
    import cv2

    if not xml and not text.lstrip().startswith("%YAML"):
        text = "%YAML:1.0\n" + text
    flags = cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY | (
        cv2.FILE_STORAGE_FORMAT_XML if xml else cv2.FILE_STORAGE_FORMAT_YAML)
    fs = cv2.FileStorage(text, flags)
    try:
        if not fs.isOpened():
            raise ValueError("cannot be opened")
        return _fs_value(fs.root())
    finally:
        fs.release()


def _read_tree(text: str, source: str) -> dict:
    head = text.lstrip()
    errors: list[str] = []
    try:
        return _read_tree_checked(text, head, source, errors)
    except RecursionError:
        from estimator.tagmap import nesting_problem

        raise CameraError(f"{source}: {nesting_problem(text) or 'nested more deeply than the parser can follow'}; "
                          "expected a calibration") from None


def _read_tree_checked(text: str, head: str, source: str, errors: list) -> dict:
    import yaml

    if head.startswith("<"):
        try:
            tree = _fs_tree(text, xml=True)
        except Exception as exc:   # cv2.error or ValueError: say what the reader said
            why = exc.__cause__ or exc      # cv2's own error, under the binding's SystemError
            raise CameraError(f"{source}: not a valid OpenCV FileStorage XML file: {str(why).strip()[-200:]}") from None
    else:
        try:
            tree = _yaml_tree(text)
        except yaml.YAMLError as exc:
            errors.append(f"YAML: {str(exc).splitlines()[0]} {getattr(exc, 'problem_mark', '') or ''}".strip())
            try:
                tree = _fs_tree(text, xml=False)
            except Exception as exc2:   # noqa: BLE001 - cv2.error: report both readers
                errors.append(f"OpenCV FileStorage: {str(exc2).strip().splitlines()[-1][-160:]}")
                raise CameraError(f"{source}: not valid YAML ({'; '.join(errors)})") from None
    if not isinstance(tree, dict):
        raise CameraError(f"{source}: expected a YAML/XML mapping at the top level; "
                          f"tried {', '.join(FORMATS)}")
    return tree


def _numbers(value, source: str, key: str, n=None) -> np.ndarray:
    if isinstance(value, dict) and "data" in value:   # ROS {rows, cols, data}
        value = value["data"]
    try:
        a = np.asarray(value, dtype=float).ravel()
    except (TypeError, ValueError):
        _cfail(source, key, f"expected numbers, got {value!r}")
    if n is not None and a.size != n:
        _cfail(source, key, f"expected {n} numbers, got {a.size}")
    if not np.all(np.isfinite(a)):
        _cfail(source, key, "non-finite value")
    return a


def _text(value) -> str:
    """A name: OpenCV XML reads ``<camera_name>front cam</camera_name>`` as two words."""
    if isinstance(value, list) and all(isinstance(v, str) for v in value):
        return " ".join(value)
    return str(value)


def _int(tree: dict, key: str, source: str):
    v = tree.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not float(v).is_integer():
        _cfail(source, key, f"expected an integer, got {v!r}")
    return int(v)


def _size(tree: dict, wkey: str, hkey: str, source: str, where: str = ""):
    """(width, height), or (None, None) when the file gives neither: the stream's frames
    then give the size (Camera.for_frame)."""
    has_w, has_h = wkey in tree, hkey in tree
    if not has_w and not has_h:
        return None, None
    if has_w != has_h:
        _cfail(source, where + (hkey if has_w else wkey), "missing key (the other image side is given)")
    return _int(tree, wkey, source), _int(tree, hkey, source)


def _check_name(requested, found: str, source: str):
    """A one-camera file: ``camera.name`` may only repeat the file's own name."""
    if requested is not None and requested != found:
        _cfail(source, "camera.name", f"this file holds one camera, named {found!r}, not {requested!r}; "
               "leave camera.name unset or set it to that name")


def _camera_opencv_ros(tree: dict, source: str, name) -> Camera | None:
    """OpenCV FileStorage (calibration sample: ``camera_matrix``, ``distortion_coefficients``,
    ``image_width``; tutorial sample: ``Camera_Matrix``, ``Distortion_Coefficients``,
    ``image_Width``) and ROS camera_info (the same names, matrices as ``{rows, cols, data}``)."""
    keys = {k.lower(): k for k in tree if isinstance(k, str)}
    if "camera_matrix" not in keys:
        return None
    kK = keys["camera_matrix"]
    ros = isinstance(tree[kK], dict)
    if ros and "data" not in tree[kK]:
        _cfail(source, f"{kK}.data", "missing key")
    K = _numbers(tree[kK], source, f"{kK}.data" if ros else kK)
    if K.size != 9:
        _cfail(source, f"{kK}.data" if ros else kK, f"expected 9 numbers (a 3x3 matrix), got {K.size}")
    kd = keys.get("distortion_coefficients")
    if kd is None:
        _cfail(source, "distortion_coefficients", "missing key")
    if isinstance(tree[kd], dict) and "data" not in tree[kd]:
        _cfail(source, f"{kd}.data", "missing key")
    dist = _numbers(tree[kd], source, f"{kd}.data" if isinstance(tree[kd], dict) else kd)
    kw, kh = keys.get("image_width", "image_width"), keys.get("image_height", "image_height")
    width, height = _size(tree, kw, kh, source)
    if "distortion_model" in keys:
        model = _model_from_name(tree[keys["distortion_model"]], source, keys["distortion_model"], dist.size)
    elif "fisheye_model" in keys and tree[keys["fisheye_model"]]:
        model = "fisheye"
    else:
        model = "radtan" if dist.size else "none"
    if model == "radtan" and not np.any(dist):
        model, dist = "none", np.zeros(0)
    found = _text(tree[keys["camera_name"]]) if "camera_name" in keys else source
    _check_name(name, found, source)
    return _make_camera(source, K.reshape(3, 3), width, height, dist, model, found)


def _camera_kalibr(tree: dict, source: str, name) -> Camera | None:
    """Kalibr camchain / OpenVINS ``kalibr_imucam_chain.yaml``: ``camN: {camera_model: pinhole,
    intrinsics: [fu, fv, pu, pv], distortion_model, distortion_coeffs, resolution: [w, h]}``."""
    import re

    cams = sorted(k for k, v in tree.items() if isinstance(k, str) and re.fullmatch(r"cam\d+", k)
                  and isinstance(v, dict))
    if not cams:
        return None
    cam = "cam0" if name is None else name
    if cam not in cams:
        _cfail(source, "camera.name" if name is not None else cam,
               f"no camera {cam!r} in this camchain (cameras: {', '.join(cams)})")
    c = tree[cam]
    for key in ("camera_model", "intrinsics", "distortion_model", "distortion_coeffs"):
        if key not in c:
            _cfail(source, f"{cam}.{key}", "missing key")
    if c["camera_model"] != "pinhole":
        _cfail(source, f"{cam}.camera_model", f"unsupported camera model {c['camera_model']!r}; expected 'pinhole'")
    fu, fv, pu, pv = _numbers(c["intrinsics"], source, f"{cam}.intrinsics", 4)
    dist = _numbers(c["distortion_coeffs"], source, f"{cam}.distortion_coeffs")
    model = _model_from_name(c["distortion_model"], source, f"{cam}.distortion_model", dist.size)
    if "resolution" in c:
        w, h = _numbers(c["resolution"], source, f"{cam}.resolution", 2)
        w, h = int(w), int(h)
    else:
        w = h = None
    K = np.array([[fu, 0.0, pu], [0.0, fv, pv], [0.0, 0.0, 1.0]])
    return _make_camera(source, K, w, h, dist, model, cam)


def _camera_orbslam(tree: dict, source: str, name) -> Camera | None:
    """ORB-SLAM2 (``Camera.fx`` ... ``Camera.k1 k2 p1 p2 [k3]``) and ORB-SLAM3 settings, old
    (``Camera.*``) and ``File.version: "1.0"`` (``Camera1.*``, ``Camera2.*`` for the second
    camera of a stereo rig); ``Camera.type``: PinHole (radtan), KannalaBrandt8 (equidistant
    k1..k4, OpenCV's fisheye model), Rectified (no distortion). Reference:
    ORB_SLAM3 src/Settings.cc (readCamera1 / readCamera2)."""
    prefixes = [p for p in ("Camera1", "Camera2", "Camera") if f"{p}.fx" in tree]
    if not prefixes:
        return None
    if name is None:
        pre = "Camera1" if "Camera1" in prefixes else "Camera"
    elif name in prefixes:
        pre = name
    else:
        _cfail(source, "camera.name", f"no camera {name!r} in these ORB-SLAM settings (cameras: {', '.join(prefixes)})")
    ctype = tree.get("Camera.type", "PinHole")
    ctype = ctype.strip('"') if isinstance(ctype, str) else ctype
    if ctype not in ("PinHole", "KannalaBrandt8", "Rectified"):
        _cfail(source, "Camera.type", f"unsupported camera type {ctype!r}; expected PinHole, KannalaBrandt8 or Rectified")

    def num(key, default=None):
        full = f"{pre}.{key}"
        if full not in tree:
            if default is None:
                _cfail(source, full, "missing key")
            return default
        return float(_numbers(tree[full], source, full, 1)[0])

    K = np.array([[num("fx"), 0.0, num("cx")], [0.0, num("fy"), num("cy")], [0.0, 0.0, 1.0]])
    if ctype == "KannalaBrandt8":
        dist, model = np.array([num(k) for k in ("k1", "k2", "k3", "k4")]), "fisheye"
    elif ctype == "Rectified":
        dist, model = np.zeros(0), "none"
    else:
        dist = np.array([num("k1", 0.0), num("k2", 0.0), num("p1", 0.0), num("p2", 0.0), num("k3", 0.0)])
        model = "radtan" if np.any(dist) else "none"
    width, height = _size(tree, "Camera.width", "Camera.height", source)
    if width is None and f"{pre}.width" in tree:
        width, height = _size(tree, f"{pre}.width", f"{pre}.height", source)
    return _make_camera(source, K, width, height, dist, model, pre)


_LAYOUTS = (_camera_opencv_ros, _camera_kalibr, _camera_orbslam)


def parse_camera(text: str, source: str = "<string>", name: str | None = None) -> Camera:
    """Parse a calibration text of any known layout (``FORMATS``); ``name`` picks one camera
    of a multi-camera file (Kalibr ``cam1``, ORB-SLAM3 ``Camera2``)."""
    from estimator.tagmap import nesting_problem, size_problem

    problem = size_problem(text, MAX_CALIBRATION_BYTES, MAX_CALIBRATION_ITEMS) or nesting_problem(text)
    if problem:
        raise CameraError(f"{source}: {problem} in a calibration")
    tree = _read_tree(text, source)
    for layout in _LAYOUTS:
        cam = layout(tree, source, name)
        if cam is not None:
            return cam
    raise CameraError(f"{source}: unknown calibration format: tried {'; '.join(FORMATS)}; "
                      f"top-level keys are {', '.join(map(str, list(tree)[:8]))}")


# Kept as named entry points: each parses its own layout only.
def parse_camera_opencv(text: str, source: str = "<string>", fmt: str = "yaml") -> Camera:
    """OpenCV FileStorage YAML or XML (``fmt``)."""
    if fmt == "xml" and not text.lstrip().startswith("<"):
        raise CameraError(f"{source}: not a valid OpenCV FileStorage XML file (no XML markup)")
    tree = _read_tree(text, source)
    cam = _camera_opencv_ros(tree, source, None)
    if cam is None:
        _cfail(source, "camera_matrix", "missing key")
    return cam


def parse_camera_ros(text: str, source: str = "<string>") -> Camera:
    """ROS ``camera_info`` YAML (camera_calibration's output)."""
    return parse_camera_opencv(text, source)


def parse_camera_kalibr(text: str, source: str = "<string>", cam: str = "cam0") -> Camera:
    """Kalibr camchain YAML, camera ``cam``."""
    c = _camera_kalibr(_read_tree(text, source), source, cam)
    if c is None:
        _cfail(source, cam, "missing camera (no camN entries in the file)")
    return c


def load_camera(path, name: str | None = None) -> Camera:
    """Read a calibration file of any layout in ``FORMATS``; ``name``: see :func:`parse_camera`."""
    import os

    path = os.fspath(path)
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_CALIBRATION_BYTES + 1)   # more is refused by parse_camera
    except OSError as exc:
        raise CameraError(f"{path}: cannot read calibration: {exc.strerror}") from None
    if len(raw) > MAX_CALIBRATION_BYTES:
        raise CameraError(f"{path}: more than {MAX_CALIBRATION_BYTES} bytes; a calibration holds at most that")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise CameraError(f"{path}: not a text file (byte {exc.start} is not UTF-8); "
                          f"expected one of {'; '.join(FORMATS)}") from None
    return parse_camera(text, source=path, name=name)

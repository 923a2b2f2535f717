"""Camera model: pinhole intrinsics K plus lens distortion (paper eq. [12a], [14a]).

The filter works on *ideal pinhole pixels* (same K, no distortion): detected corners are
undistorted once with :meth:`Camera.undistort` and then the paper's model is exact.

Distortion models (OpenCV's definitions):
- ``"radtan"``: radial-tangential, coefficients (k1, k2, p1, p2[, k3]);
- ``"fisheye"``: equidistant, coefficients (k1, k2, k3, k4);
- ``"none"``: ideal pinhole.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

DISTORTION_MODELS = ("none", "radtan", "fisheye")


@dataclass(frozen=True)
class Camera:
    """Intrinsics ``K`` (3x3), distortion ``dist`` and image size in pixels."""

    K: np.ndarray
    width: int
    height: int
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
        if self.model == "radtan":
            if d.size not in (4, 5, 8):
                raise ValueError(f"camera {self.name!r}: radtan needs 4, 5 or 8 coefficients (k1 k2 p1 p2 [k3 [k4 k5 k6]]), got {d.size}")
            d = np.concatenate([d, np.zeros(8 - d.size)])
        elif self.model == "fisheye":
            if d.size != 4:
                raise ValueError(f"camera {self.name!r}: fisheye needs 4 coefficients (k1 k2 k3 k4), got {d.size}")
        else:
            if d.size and np.any(d != 0):
                raise ValueError(f"camera {self.name!r}: model 'none' takes no distortion coefficients")
            d = np.zeros(0)
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"camera {self.name!r}: image size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", d)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    # ---------------------------------------------------------------- projection
    @property
    def has_distortion(self) -> bool:
        return self.model != "none" and bool(np.any(self.dist != 0))

    def project_ideal(self, p_c) -> np.ndarray:
        """Camera-frame points (..., 3) -> ideal pinhole pixels (..., 2): D_p K z / Z."""
        p = np.asarray(p_c, dtype=float)
        x = p[..., 0] / p[..., 2]
        y = p[..., 1] / p[..., 2]
        K = self.K
        return np.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]], axis=-1)

    def distort_normalized(self, xn) -> np.ndarray:
        """Normalised image coordinates (..., 2) -> distorted normalised coordinates."""
        xn = np.asarray(xn, dtype=float)
        if not self.has_distortion:
            return xn
        x, y = xn[..., 0], xn[..., 1]
        if self.model == "radtan":
            k1, k2, p1, p2, k3, k4, k5, k6 = self.dist
            r2 = x * x + y * y
            radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
            xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            return np.stack([xd, yd], axis=-1)
        k1, k2, k3, k4 = self.dist
        r = np.hypot(x, y)
        th = np.arctan(r)
        th2 = th * th
        thd = th * (1 + th2 * (k1 + th2 * (k2 + th2 * (k3 + th2 * k4))))
        scale = np.where(r > 1e-12, thd / np.where(r > 1e-12, r, 1.0), 1.0)
        return np.stack([x * scale, y * scale], axis=-1)

    def project(self, p_c) -> np.ndarray:
        """Camera-frame points (..., 3) -> distorted pixels (..., 2), what the sensor sees."""
        p = np.asarray(p_c, dtype=float)
        xn = np.stack([p[..., 0] / p[..., 2], p[..., 1] / p[..., 2]], axis=-1)
        xd = self.distort_normalized(xn)
        K = self.K
        return np.stack([K[0, 0] * xd[..., 0] + K[0, 1] * xd[..., 1] + K[0, 2],
                         K[1, 1] * xd[..., 1] + K[1, 2]], axis=-1)

    def undistort(self, uv) -> np.ndarray:
        """Distorted pixels (..., 2) -> ideal pinhole pixels (same K), via OpenCV."""
        uv = np.asarray(uv, dtype=float)
        if not self.has_distortion:
            return uv.copy()
        import cv2

        pts = uv.reshape(-1, 1, 2).astype(np.float64)
        if self.model == "fisheye":
            out = cv2.fisheye.undistortPoints(pts, self.K, self.dist, P=self.K)
        else:
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
            out = cv2.undistortPoints(pts, self.K, self.dist, None, None, self.K, crit)  # cv2 5.x: no undistortPointsIter
        return out.reshape(uv.shape)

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


# =============================================================================== loading
# Parsers take the file *text*; only :func:`load_camera` touches the file system.

class CameraError(ValueError):
    """A calibration that cannot be used; the message names the file and the key."""


def _cfail(source: str, key: str, msg: str):
    raise CameraError(f"{source}: {key}: {msg}")


def _make_camera(source: str, K, width, height, dist, model, name) -> Camera:
    try:
        return Camera(K=K, width=width, height=height, dist=dist, model=model, name=name)
    except ValueError as exc:
        raise CameraError(f"{source}: {exc}") from None


def _model_from_name(name, source: str, key: str, n_coeffs: int) -> str:
    aliases = {"radtan": "radtan", "plumb_bob": "radtan", "rational_polynomial": "radtan",
               "pinhole": "radtan", "fisheye": "fisheye", "equidistant": "fisheye",
               "kannala_brandt": "fisheye", "none": "none"}
    if not isinstance(name, str) or name.lower() not in aliases:
        _cfail(source, key, f"unsupported distortion model {name!r}; expected radtan/plumb_bob/"
               "rational_polynomial or equidistant/fisheye")
    model = aliases[name.lower()]
    if model == "radtan" and n_coeffs == 0:
        model = "none"
    return model


def parse_camera_opencv(text: str, source: str = "<string>", fmt: str = "yaml") -> Camera:
    """OpenCV ``FileStorage`` YAML/XML (calibration sample's output): ``camera_matrix`` (3x3),
    ``distortion_coefficients`` (4, 5, 8 radtan or 4 fisheye), ``image_width``,
    ``image_height``; fisheye when ``distortion_model`` is fisheye/equidistant or
    ``fisheye_model`` is non-zero."""
    import cv2

    if fmt == "yaml" and not text.lstrip().startswith("%YAML"):
        text = "%YAML:1.0\n" + text
    try:
        fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY
                             | (cv2.FILE_STORAGE_FORMAT_XML if fmt == "xml" else cv2.FILE_STORAGE_FORMAT_YAML))
    except cv2.error as exc:
        raise CameraError(f"{source}: not a valid OpenCV FileStorage {fmt.upper()} file: {str(exc).strip()[-200:]}") from None
    try:
        if not fs.isOpened():
            raise CameraError(f"{source}: not a valid OpenCV FileStorage {fmt.upper()} file")

        def node(key):
            n = fs.getNode(key)
            return None if n.empty() or n.isNone() else n

        def mat(key, required=True):
            n = node(key)
            if n is None:
                if required:
                    _cfail(source, key, "missing key")
                return None
            m = n.mat()
            if m is None:
                if n.isSeq():
                    m = np.array([n.at(i).real() for i in range(n.size())])
                else:
                    _cfail(source, key, "expected an opencv-matrix")
            return np.asarray(m, dtype=float)

        def integer(key):
            n = node(key)
            if n is None:
                _cfail(source, key, "missing key")
            if not (n.isInt() or n.isReal()):
                _cfail(source, key, "expected an integer")
            return int(n.real())

        K = mat("camera_matrix")
        if K.shape != (3, 3):
            _cfail(source, "camera_matrix", f"expected a 3x3 matrix, got shape {K.shape}")
        dist = mat("distortion_coefficients")
        dist = dist.ravel()
        width, height = integer("image_width"), integer("image_height")
        model_node = node("distortion_model")
        if model_node is not None:
            model = _model_from_name(model_node.string(), source, "distortion_model", dist.size)
        else:
            fish = node("fisheye_model")
            model = "fisheye" if fish is not None and int(fish.real()) else ("radtan" if dist.size else "none")
        name_node = node("camera_name")
        name = name_node.string() if name_node is not None else source
    finally:
        fs.release()
    return _make_camera(source, K, width, height, dist, model, name)


def _yaml_doc(text: str, source: str) -> dict:
    import yaml

    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise CameraError(f"{source}: not valid YAML: {exc}") from None
    if not isinstance(doc, dict):
        raise CameraError(f"{source}: expected a YAML mapping at the top level")
    return doc


def _numbers(value, source: str, key: str, n=None) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float).ravel()
    except (TypeError, ValueError):
        _cfail(source, key, f"expected numbers, got {value!r}")
    if n is not None and a.size != n:
        _cfail(source, key, f"expected {n} numbers, got {a.size}")
    if not np.all(np.isfinite(a)):
        _cfail(source, key, "non-finite value")
    return a


def parse_camera_ros(text: str, source: str = "<string>") -> Camera:
    """ROS ``camera_info`` YAML (camera_calibration's output): ``image_width``,
    ``image_height``, ``camera_matrix.data`` (9), ``distortion_model`` (plumb_bob,
    rational_polynomial, equidistant), ``distortion_coefficients.data``."""
    doc = _yaml_doc(text, source)
    for key in ("image_width", "image_height", "camera_matrix", "distortion_coefficients"):
        if key not in doc:
            _cfail(source, key, "missing key")
    for key in ("camera_matrix", "distortion_coefficients"):
        if not isinstance(doc[key], dict) or "data" not in doc[key]:
            _cfail(source, f"{key}.data", "missing key")
    K = _numbers(doc["camera_matrix"]["data"], source, "camera_matrix.data", 9).reshape(3, 3)
    dist = _numbers(doc["distortion_coefficients"]["data"], source, "distortion_coefficients.data")
    model = _model_from_name(doc.get("distortion_model", "plumb_bob"), source, "distortion_model", dist.size)
    if model == "radtan" and dist.size in (5, 8) and not np.any(dist):
        model = "none"
    try:
        width, height = int(doc["image_width"]), int(doc["image_height"])
    except (TypeError, ValueError):
        _cfail(source, "image_width/image_height", "expected integers")
    return _make_camera(source, K, width, height, dist, model, str(doc.get("camera_name", source)))


def parse_camera_kalibr(text: str, source: str = "<string>", cam: str = "cam0") -> Camera:
    """Kalibr ``camchain`` YAML, camera ``cam`` (default cam0): ``camera_model: pinhole``,
    ``intrinsics: [fu, fv, pu, pv]``, ``distortion_model`` (radtan, equidistant),
    ``distortion_coeffs``, ``resolution: [w, h]``."""
    doc = _yaml_doc(text, source)
    if cam not in doc or not isinstance(doc[cam], dict):
        _cfail(source, cam, f"missing camera (cameras in file: {sorted(doc)})")
    c = doc[cam]
    for key in ("camera_model", "intrinsics", "distortion_model", "distortion_coeffs", "resolution"):
        if key not in c:
            _cfail(source, f"{cam}.{key}", "missing key")
    if c["camera_model"] != "pinhole":
        _cfail(source, f"{cam}.camera_model", f"unsupported camera model {c['camera_model']!r}; expected 'pinhole'")
    fu, fv, pu, pv = _numbers(c["intrinsics"], source, f"{cam}.intrinsics", 4)
    dist = _numbers(c["distortion_coeffs"], source, f"{cam}.distortion_coeffs")
    model = _model_from_name(c["distortion_model"], source, f"{cam}.distortion_model", dist.size)
    w, h = _numbers(c["resolution"], source, f"{cam}.resolution", 2)
    K = np.array([[fu, 0.0, pu], [0.0, fv, pv], [0.0, 0.0, 1.0]])
    return _make_camera(source, K, int(w), int(h), dist, model, f"{source}:{cam}")


def parse_camera(text: str, source: str = "<string>") -> Camera:
    """Detect the calibration format from the text and parse it."""
    head = text.lstrip()
    if head.startswith("<?xml") or head.startswith("<opencv_storage"):
        return parse_camera_opencv(text, source, "xml")
    if head.startswith("%YAML") or "!!opencv-matrix" in text:
        return parse_camera_opencv(text, source, "yaml")
    doc = _yaml_doc(text, source)
    if "cam0" in doc:
        return parse_camera_kalibr(text, source)
    if "camera_matrix" in doc:
        return parse_camera_ros(text, source)
    raise CameraError(f"{source}: unknown calibration format: expected OpenCV FileStorage "
                      "(camera_matrix as !!opencv-matrix), ROS camera_info (camera_matrix.data) "
                      "or Kalibr camchain (cam0)")


def load_camera(path) -> Camera:
    """Read a calibration file: OpenCV FileStorage YAML/XML, ROS camera_info YAML or Kalibr
    camchain YAML (its cam0)."""
    import os

    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    except OSError as exc:
        raise CameraError(f"{path}: cannot read calibration: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise CameraError(f"{path}: not a text file (byte {exc.start} is not UTF-8); expected a calibration") from None
    return parse_camera(text, source=path)

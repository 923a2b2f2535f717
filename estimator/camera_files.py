"""Camera calibration files: OpenCV / ROS camera_info YAML (and OpenCV FileStorage XML),
Kalibr camchain and ORB-SLAM settings, each read into a checked ``Camera``."""
from __future__ import annotations

from typing import NoReturn

import numpy as np

from estimator.camera_model import Camera


# Parsers take the file *text*; only :func:`load_camera` touches the file system. A text is
# read into a plain tree (PyYAML, then OpenCV FileStorage for what PyYAML refuses, such as
# ORB-SLAM's ``data:[`` or XML), then each known layout is tried on the tree in turn.

class CameraError(ValueError):
    """A calibration that cannot be used; the message names the file and the key."""


def _cfail(source: str, key: str, msg: str) -> NoReturn:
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


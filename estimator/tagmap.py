"""Tag map: the known AprilTags of a site, with their installation uncertainty (eq. [16]).

A tag's true pose is ``T_it = exp(eps^) T_bar_it`` with ``eps ~ N(0, Sigma_tau)`` in the
*world* (map) frame. Tag frame and corner order follow docs/conventions.md.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def tag_corners(size: float) -> np.ndarray:
    """Corners P_n (4, 3) in the tag frame: top-left, top-right, bottom-right, bottom-left."""
    h = 0.5 * float(size)
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass(frozen=True)
class Tag:
    """One installed tag: id, black-square edge ``size`` (m), mean pose ``T_it`` (tag -> map),
    and installation covariance ``Sigma`` (6x6, world frame, [rho; phi] order)."""

    id: int
    size: float
    T_it: np.ndarray
    Sigma: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))

    def __post_init__(self):
        T = np.asarray(self.T_it, dtype=float)
        S = np.asarray(self.Sigma, dtype=float)
        if T.shape != (4, 4) or S.shape != (6, 6):
            raise ValueError(f"tag id {self.id}: T_it must be 4x4 and Sigma 6x6, got {T.shape} and {S.shape}")
        object.__setattr__(self, "T_it", T)
        object.__setattr__(self, "Sigma", S)

    def corners_map(self) -> np.ndarray:
        """The four corners (4, 3) in the map frame at the mean pose."""
        P = tag_corners(self.size)
        return P @ self.T_it[:3, :3].T + self.T_it[:3, 3]


@dataclass(frozen=True)
class TagMap:
    family: str
    tags: dict[int, Tag]
    name: str = "map"

    def __contains__(self, tag_id: int) -> bool:
        return int(tag_id) in self.tags

    def __getitem__(self, tag_id: int) -> Tag:
        return self.tags[int(tag_id)]

    def __len__(self) -> int:
        return len(self.tags)

    @property
    def ids(self) -> list[int]:
        return sorted(self.tags)

    def arrays(self, ids) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Stacked mean poses T_it (M, 4, 4), world-frame Sigma_tau (M, 6, 6) and sizes (M,)
        for the tag ids ``ids`` in that order (the batched filter's inputs)."""
        ids = [int(i) for i in ids]
        missing = [i for i in ids if i not in self.tags]
        if missing:
            raise KeyError(f"tag map {self.name!r}: tag id {missing[0]} is not in the map (known ids {self.ids})")
        if not ids:
            return np.zeros((0, 4, 4)), np.zeros((0, 6, 6)), np.zeros(0)
        tags = [self.tags[i] for i in ids]
        return (np.stack([t.T_it for t in tags]), np.stack([t.Sigma for t in tags]),
                np.array([t.size for t in tags], dtype=float))

    def with_sigma(self, Sigma_tau, ids=None, frame: str = "world") -> "TagMap":
        """A copy with installation covariance ``Sigma_tau`` (6, 6) on ``ids`` (default all),
        stated in the world frame or in each tag's own frame (converted with the adjoint)."""
        if frame not in ("world", "tag"):
            raise ValueError(f"with_sigma: unknown frame {frame!r}; expected 'world' or 'tag'")
        S = check_covariance(Sigma_tau, f"tag map {self.name!r}", "Sigma_tau")
        ids = self.ids if ids is None else [int(i) for i in ids]
        tags = dict(self.tags)
        for i in ids:
            if i not in tags:
                raise KeyError(f"tag map {self.name!r}: tag id {i} is not in the map")
            t = tags[i]
            Sw = covariance_tag_to_world(t.T_it, S) if frame == "tag" else S
            tags[i] = Tag(t.id, t.size, t.T_it, 0.5 * (Sw + Sw.T))
        return TagMap(self.family, tags, self.name)


def tagmap_to_toml(tagmap: TagMap) -> str:
    """The native TOML text (docs/tag-map.md) of ``tagmap``; covariances as world-frame
    matrices. :func:`parse_tagmap_toml` reads it back to the same map."""
    lines = [f'family = "{tagmap.family}"', f'name = "{tagmap.name}"', ""]
    fmt = lambda a: "[" + ", ".join(f"{float(x):.17g}" for x in a) + "]"   # noqa: E731
    for i in tagmap.ids:
        t = tagmap[i]
        lines += ["[[tags]]", f"id = {i}", f"size = {t.size:.17g}", f"position = {fmt(t.T_it[:3, 3])}",
                  "rotation = [" + ", ".join(fmt(r) for r in t.T_it[:3, :3]) + "]   # rows of R_it"]
        if np.any(t.Sigma != 0):
            lines += ['covariance = { frame = "world", matrix = [' + ", ".join(fmt(r) for r in t.Sigma) + "] }"]
        lines.append("")
    return "\n".join(lines)


# =============================================================================== loading
# Everything below turns the text of a map file into a validated TagMap. Parsers take the
# file *text* (pure computation); only :func:`load_tagmap` reads a path.

#: AprilTag families the detectors we use know (AprilTag 3 reference names).
KNOWN_FAMILIES = ("tag36h11", "tag36h10", "tag25h9", "tag16h5", "tagCircle21h7", "tagCircle49h12",
                  "tagStandard41h12", "tagStandard52h13", "tagCustom48h12")
COVARIANCE_FRAMES = ("world", "tag")


class TagMapError(ValueError):
    """A tag map that cannot be used; the message names the file, the key or line, and the tag id."""


def _fail(source: str, where: str, msg: str):
    raise TagMapError(f"{source}: {where}: {msg}")


def _where(key: str, tag_id=None) -> str:
    return key if tag_id is None else f"{key} (tag id {tag_id})"


def _vector(value, n: int, source: str, where: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        _fail(source, where, f"expected {n} numbers, got {value!r}")
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        _fail(source, where, f"expected {n} finite numbers, got {value!r}")
    return a


def _matrix(value, shape: tuple[int, int], source: str, where: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        _fail(source, where, f"expected a {shape[0]}x{shape[1]} matrix of numbers")
    if a.shape != shape or not np.all(np.isfinite(a)):
        _fail(source, where, f"expected a finite {shape[0]}x{shape[1]} matrix, got shape {a.shape}")
    return a


def check_family(family, source: str = "<string>", where: str = "family") -> str:
    if not isinstance(family, str) or family not in KNOWN_FAMILIES:
        _fail(source, where, f"unknown tag family {family!r}; expected one of {', '.join(KNOWN_FAMILIES)}")
    return family


def check_covariance(Sigma, source: str, where: str) -> np.ndarray:
    """Sigma_tau must be a symmetric positive semi-definite 6x6 matrix (eq. [16])."""
    S = _matrix(Sigma, (6, 6), source, where)
    scale = max(float(np.abs(S).max()), 1e-300)
    asym = float(np.abs(S - S.T).max())
    if asym > 1e-9 * scale:
        _fail(source, where, f"covariance is not symmetric (max |S - S^T| = {asym:.3g})")
    S = 0.5 * (S + S.T)
    lam = float(np.linalg.eigvalsh(S).min())
    if lam < -1e-9 * scale:
        _fail(source, where, f"covariance is not positive semi-definite (smallest eigenvalue {lam:.3g})")
    return S


def covariance_tag_to_world(T_it, Sigma_tag) -> np.ndarray:
    """Sigma_world = Ad(T_it) Sigma_tag Ad(T_it)^T: a right (tag-frame) perturbation
    ``T_it exp(eps_t^)`` rewritten as the left one of eq. [16] (docs/conventions.md)."""
    from estimator.lie import adjoint

    A = adjoint(T_it)
    return A @ np.asarray(Sigma_tag, dtype=float) @ np.swapaxes(A, -1, -2)


def parse_covariance(spec, T_it, source: str = "<string>", where: str = "covariance") -> np.ndarray:
    """A covariance table -> world-frame Sigma_tau (6, 6).

    ``spec`` keys: ``frame`` ("world" default, or "tag"); either ``matrix`` (6x6, [rho; phi],
    m^2 and rad^2) or per-axis standard deviations ``sigma_xyz`` (m, 3) and
    ``sigma_rot_deg`` (degrees about the frame's x, y, z; 3), either of which may be omitted.
    """
    if not isinstance(spec, dict):
        _fail(source, where, f"expected a table with 'matrix' or 'sigma_xyz'/'sigma_rot_deg', got {spec!r}")
    unknown = set(spec) - {"frame", "matrix", "sigma_xyz", "sigma_rot_deg"}
    if unknown:
        _fail(source, f"{where}.{sorted(unknown)[0]}", "unknown key; expected frame, matrix, sigma_xyz, sigma_rot_deg")
    frame = spec.get("frame", "world")
    if frame not in COVARIANCE_FRAMES:
        _fail(source, f"{where}.frame", f"unknown frame {frame!r}; expected 'world' or 'tag'")
    if "matrix" in spec:
        if "sigma_xyz" in spec or "sigma_rot_deg" in spec:
            _fail(source, where, "give either 'matrix' or 'sigma_xyz'/'sigma_rot_deg', not both")
        S = check_covariance(spec["matrix"], source, f"{where}.matrix")
    else:
        sx = _vector(spec.get("sigma_xyz", [0.0, 0.0, 0.0]), 3, source, f"{where}.sigma_xyz")
        sr = _vector(spec.get("sigma_rot_deg", [0.0, 0.0, 0.0]), 3, source, f"{where}.sigma_rot_deg")
        if np.any(sx < 0) or np.any(sr < 0):
            _fail(source, where, "standard deviations must be >= 0")
        S = np.diag(np.concatenate([sx, np.deg2rad(sr)]) ** 2)
    if frame == "tag":
        S = covariance_tag_to_world(T_it, S)
        S = 0.5 * (S + S.T)
    return S


def _rotation_from_entry(entry: dict, source: str, where: str) -> np.ndarray:
    from estimator import lie

    given = [k for k in ("rotation", "quaternion", "rpy_deg") if k in entry]
    if len(given) > 1:
        _fail(source, where, f"give one orientation, not {' and '.join(given)}")
    if not given:
        _fail(source, where, "missing orientation: one of 'rotation' (3x3), 'quaternion' [w, x, y, z], 'rpy_deg' [roll, pitch, yaw]")
    key = given[0]
    if key == "rotation":
        R = _matrix(entry[key], (3, 3), source, f"{where}.rotation")
        try:
            return lie.check_rotation(R, "rotation", tol=1e-6)
        except ValueError as exc:
            _fail(source, f"{where}.rotation", str(exc))
    if key == "quaternion":
        q = _vector(entry[key], 4, source, f"{where}.quaternion")
        if abs(np.linalg.norm(q) - 1.0) > 1e-3:
            _fail(source, f"{where}.quaternion", f"not a unit quaternion (norm {np.linalg.norm(q):.6g})")
        return lie.quaternion_to_rotation(q)
    rpy = np.deg2rad(_vector(entry[key], 3, source, f"{where}.rpy_deg"))
    return lie.euler_zyx_to_rotation(*rpy)


def _check_size(size, source: str, where: str) -> float:
    try:
        s = float(size)
    except (TypeError, ValueError):
        _fail(source, where, f"size must be a number (m), got {size!r}")
    if not np.isfinite(s) or s <= 0:
        _fail(source, where, f"size must be > 0 (edge of the black square, m), got {size!r}")
    return s


def _check_id(value, source: str, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) and not (
            isinstance(value, float) and value.is_integer()):
        _fail(source, where, f"tag id must be a non-negative integer, got {value!r}")
    if int(value) < 0:
        _fail(source, where, f"tag id must be a non-negative integer, got {value!r}")
    return int(value)


def _entry_id(entry, source: str, where: str, expected: str) -> tuple[int, str]:
    """The tag id of one map entry (a table / mapping) and ``where`` with it, or a clear error."""
    if not isinstance(entry, dict):
        _fail(source, where, f"expected {expected}")
    if "id" not in entry:
        _fail(source, f"{where}.id", "missing key")
    tid = _check_id(entry["id"], source, f"{where}.id")
    return tid, _where(where, tid)


def _add_tag(tags: dict, tag: Tag, source: str, where: str, first_where: dict):
    if tag.id in tags:
        _fail(source, where, f"duplicate tag id {tag.id} (first defined at {first_where[tag.id]})")
    tags[tag.id] = tag
    first_where[tag.id] = where


def parse_tagmap_toml(text: str, source: str = "<string>") -> TagMap:
    """Parse the native TOML tag map (format in docs/tag-map.md)."""
    import tomllib

    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise TagMapError(f"{source}: not valid TOML: {exc}") from None
    top = {"family", "name", "default_size", "default_covariance", "tags"}
    unknown = set(doc) - top
    if unknown:
        _fail(source, sorted(unknown)[0], f"unknown key; expected {', '.join(sorted(top))}")
    if "family" not in doc:
        _fail(source, "family", "missing key (e.g. family = \"tag36h11\")")
    family = check_family(doc["family"], source)
    default_size = doc.get("default_size")
    if default_size is not None:
        default_size = _check_size(default_size, source, "default_size")
    default_cov = doc.get("default_covariance")
    entries = doc.get("tags")
    if not isinstance(entries, list) or not entries:
        _fail(source, "tags", "missing or empty: add [[tags]] tables with id, position and an orientation")
    tags: dict[int, Tag] = {}
    first: dict[int, str] = {}
    tag_keys = {"id", "size", "position", "rotation", "quaternion", "rpy_deg", "covariance"}
    for k, entry in enumerate(entries):
        tid, w = _entry_id(entry, source, f"tags[{k}]", "a table")
        bad = set(entry) - tag_keys
        if bad:
            _fail(source, f"{w}.{sorted(bad)[0]}", f"unknown key; expected {', '.join(sorted(tag_keys))}")
        if "size" in entry:
            size = _check_size(entry["size"], source, f"{w}.size")
        elif default_size is not None:
            size = default_size
        else:
            _fail(source, f"{w}.size", "missing key (and no default_size)")
        if "position" not in entry:
            _fail(source, f"{w}.position", "missing key [x, y, z] (m, map frame)")
        t = _vector(entry["position"], 3, source, f"{w}.position")
        R = _rotation_from_entry(entry, source, w)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        if "covariance" in entry:
            Sigma = parse_covariance(entry["covariance"], T, source, f"{w}.covariance")
        elif default_cov is not None:
            Sigma = parse_covariance(default_cov, T, source, f"default_covariance (applied to tag id {tid})")
        else:
            Sigma = np.zeros((6, 6))
        _add_tag(tags, Tag(tid, size, T, Sigma), source, w, first)
    name = doc.get("name", source)
    return TagMap(family, tags, str(name))


def _euler_T(x, y, z, yaw, pitch, roll) -> np.ndarray:
    from estimator import lie

    T = np.eye(4)
    T[:3, :3] = lie.euler_zyx_to_rotation(roll, pitch, yaw)
    T[:3, 3] = (x, y, z)
    return T


def parse_marker_map(text: str, source: str = "<string>", family: str = "tag36h11",
                     Sigma_tau=None) -> TagMap:
    """Parse the marker-map text format of the ArUco/PX4 tools (Clover's ``aruco_map``):
    one tag per line, ``id length x y z yaw pitch roll [frame]``; angles in **radians**,
    R = Rz(yaw) Ry(pitch) Rx(roll); x..roll may be omitted (0); ``#`` starts a comment.
    The optional frame column must be ``map`` (or absent). ``Sigma_tau`` (6x6, world) applies
    to every tag; the default is a perfect map."""
    check_family(family, source)
    Sigma = np.zeros((6, 6)) if Sigma_tau is None else check_covariance(Sigma_tau, source, "Sigma_tau")
    tags: dict[int, Tag] = {}
    first: dict[int, str] = {}
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        where = f"line {lineno}"
        fields = line.split()
        frame = fields.pop() if len(fields) == 9 else None   # the optional 9th column
        if len(fields) < 2 or len(fields) > 8:
            _fail(source, where, f"expected 'id length [x y z yaw pitch roll] [frame]', got {raw.strip()!r}")
        try:
            tid_f = float(fields[0])
        except ValueError:
            _fail(source, where, f"tag id must be an integer, got {fields[0]!r}")
        tid = _check_id(tid_f, source, where)
        where = f"line {lineno} (tag id {tid})"
        if frame is not None and frame != "map":
            _fail(source, where, f"unknown parent frame {frame!r}; only 'map' is supported")
        try:
            nums = [float(f) for f in fields[1:]]
        except ValueError:
            _fail(source, where, f"expected numbers after the id, got {' '.join(fields[1:])!r}")
        if not np.all(np.isfinite(nums)):
            _fail(source, where, "non-finite number")
        size = _check_size(nums[0], source, where)
        pose = nums[1:] + [0.0] * (6 - len(nums[1:]))
        _add_tag(tags, Tag(tid, size, _euler_T(*pose), Sigma.copy()), source, where, first)
    if not tags:
        _fail(source, "file", "no tags found")
    return TagMap(family, tags, source)


def parse_apriltag_bundle_yaml(text: str, source: str = "<string>", family: str = "tag36h11",
                               bundle: str | None = None, Sigma_tau=None) -> TagMap:
    """Parse an apriltag_ros ``tags.yaml`` bundle: ``tag_bundles: [{name, layout: [{id, size,
    x, y, z, qw, qx, qy, qz}]}]``; the bundle frame is taken as the map frame. With several
    bundles, ``bundle`` picks one by name. A top-level ``layout:`` list is accepted too;
    ``standalone_tags`` carry no pose and are not map tags (ignored). The family is not in
    the file (it is in apriltag_ros' settings.yaml), hence the argument."""
    import yaml

    check_family(family, source)
    Sigma = np.zeros((6, 6)) if Sigma_tau is None else check_covariance(Sigma_tau, source, "Sigma_tau")
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise TagMapError(f"{source}: not valid YAML: {exc}") from None
    if not isinstance(doc, dict):
        _fail(source, "file", "expected a mapping with 'tag_bundles'")
    if "layout" in doc:
        layout, key = doc["layout"], "layout"
    else:
        bundles = doc.get("tag_bundles")
        if not isinstance(bundles, list) or not bundles:
            _fail(source, "tag_bundles", "missing or empty list of bundles")
        if bundle is None:
            if len(bundles) > 1:
                names = [b.get("name") for b in bundles if isinstance(b, dict)]
                _fail(source, "tag_bundles", f"{len(bundles)} bundles ({names}); choose one with bundle=")
            idx = 0
        else:
            idx = next((i for i, b in enumerate(bundles) if isinstance(b, dict) and b.get("name") == bundle), None)
            if idx is None:
                _fail(source, "tag_bundles", f"no bundle named {bundle!r}")
        if not isinstance(bundles[idx], dict):
            _fail(source, f"tag_bundles[{idx}]", "expected a mapping with 'layout'")
        layout, key = bundles[idx].get("layout"), f"tag_bundles[{idx}].layout"
    if not isinstance(layout, list) or not layout:
        _fail(source, key, "missing or empty layout list")
    from estimator import lie

    tags: dict[int, Tag] = {}
    first: dict[int, str] = {}
    for k, e in enumerate(layout):
        tid, w = _entry_id(e, source, f"{key}[{k}]", "a mapping {id, size, x, y, z, qw, qx, qy, qz}")
        for need in ("size", "x", "y", "z", "qw", "qx", "qy", "qz"):
            if need not in e:
                _fail(source, f"{w}.{need}", "missing key")
        size = _check_size(e["size"], source, f"{w}.size")
        t = _vector([e["x"], e["y"], e["z"]], 3, source, f"{w}.x/y/z")
        q = _vector([e["qw"], e["qx"], e["qy"], e["qz"]], 4, source, f"{w}.qw/qx/qy/qz")
        if abs(np.linalg.norm(q) - 1.0) > 1e-3:
            _fail(source, f"{w}.qw/qx/qy/qz", f"not a unit quaternion (norm {np.linalg.norm(q):.6g})")
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = lie.quaternion_to_rotation(q), t
        _add_tag(tags, Tag(tid, size, T, Sigma.copy()), source, w, first)
    return TagMap(family, tags, source)


_PARSERS = {".toml": parse_tagmap_toml, ".txt": parse_marker_map, ".map": parse_marker_map,
            ".yaml": parse_apriltag_bundle_yaml, ".yml": parse_apriltag_bundle_yaml}


def parse_tagmap(text: str, ext: str, source: str = "<string>", **kwargs) -> TagMap:
    """Parse a tag map's text in the format its file extension names (``load_tagmap``)."""
    ext = str(ext).lower()
    if ext not in _PARSERS:
        raise TagMapError(f"{source}: unknown tag map format {ext!r}; expected .toml, .txt, .map, .yaml or .yml")
    return _PARSERS[ext](text, source=source, **kwargs)


def load_tagmap(path, **kwargs) -> TagMap:
    """Read a tag map file: ``.toml`` native, ``.txt``/``.map`` marker map, ``.yaml``/``.yml``
    AprilTag bundle. Keyword arguments go to the format's parser (e.g. ``family``)."""
    import os

    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in _PARSERS:
        raise TagMapError(f"{path}: unknown tag map format {ext!r}; expected .toml, .txt, .map, .yaml or .yml")
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    except OSError as exc:
        raise TagMapError(f"{path}: cannot read tag map: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise TagMapError(f"{path}: not a text file (byte {exc.start} is not UTF-8); expected a tag map") from None
    return parse_tagmap(text, ext, source=path, **kwargs)

"""Tag map: the known AprilTags of a site, with their installation uncertainty (eq. [16]).

A tag's true pose is ``T_it = exp(eps^) T_bar_it`` with ``eps ~ N(0, Sigma_tau)`` in the
*world* (map) frame. Tag frame and corner order follow docs/conventions.md.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NoReturn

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
    """The tags of a site in one family; ``warnings``: what the loader found suspicious but
    usable (tags sharing one pose), for the service to log and check-config to print."""

    family: str
    tags: dict[int, Tag]
    name: str = "map"
    warnings: tuple = ()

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
        return TagMap(self.family, tags, self.name, self.warnings)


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

def _known_families() -> tuple[str, ...]:
    from estimator.tagfamily import FAMILIES

    return tuple(FAMILIES)


#: Every family a map may name: the registry of estimator.tagfamily (the one source).
KNOWN_FAMILIES = _known_families()
COVARIANCE_FRAMES = ("world", "tag")


class TagMapError(ValueError):
    """A tag map that cannot be used; the message names the file, the key or line, and the tag id."""


def _fail(source: str, where: str, msg: str) -> NoReturn:
    raise TagMapError(f"{source}: {where}: {msg}")


def _fail_unknown(source: str, prefix: str, unknown: set, allowed) -> None:
    """Refuse the first unknown key, with the allowed key it was most likely meant to be."""
    import difflib

    key = sorted(unknown)[0]
    close = difflib.get_close_matches(key, sorted(allowed), n=1, cutoff=0.75)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    _fail(source, f"{prefix}{key}", f"unknown key{hint}; expected {', '.join(sorted(allowed))}")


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
    """The registry name of ``family`` (estimator.tagfamily.canonical_family), or a TagMapError."""
    from estimator.tagfamily import canonical_family

    try:
        return canonical_family(family)
    except ValueError as exc:
        _fail(source, where, str(exc))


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
        _fail_unknown(source, f"{where}.", unknown, ("frame", "matrix", "sigma_xyz", "sigma_rot_deg"))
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
    _check_sigma_bounds(S, source, where)
    if frame == "tag":
        S = covariance_tag_to_world(T_it, S)
        S = 0.5 * (S + S.T)
    return S


# An installation tolerance beyond these is not a tag map: the filter would weigh the tags
# as no information and, for larger values, overflow (checked in the frame the file states).
MAX_INSTALL_SIGMA_M = 0.5
MAX_INSTALL_SIGMA_DEG = 45.0


def _check_sigma_bounds(S, source: str, where: str) -> None:
    sd = np.sqrt(np.clip(np.diag(S), 0.0, None))
    for i, axis in enumerate("xyz"):
        if sd[i] > MAX_INSTALL_SIGMA_M:
            _fail(source, where, f"position sigma along {axis} = {sd[i]:.3g} m is out of range; "
                  f"expected at most {MAX_INSTALL_SIGMA_M} m (an installation tolerance)")
        if np.degrees(sd[3 + i]) > MAX_INSTALL_SIGMA_DEG:
            _fail(source, where, f"rotation sigma about {axis} = {np.degrees(sd[3 + i]):.3g} deg is out of range; "
                  f"expected at most {MAX_INSTALL_SIGMA_DEG} deg")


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


#: Bounds of a plausible site map: a tag's black square (m) and its distance from the map origin (m).
MIN_TAG_SIZE_M, MAX_TAG_SIZE_M = 1e-3, 100.0
MAX_POSITION_M = 1e5


def _check_size(size, source: str, where: str) -> float:
    try:
        s = float(size)
    except (TypeError, ValueError):
        _fail(source, where, f"size must be a number (m), got {size!r}")
    if not np.isfinite(s) or s <= 0:
        _fail(source, where, f"size must be > 0 (edge of the black square, m), got {size!r}")
    if not MIN_TAG_SIZE_M <= s <= MAX_TAG_SIZE_M:
        _fail(source, where, f"size {s:.6g} m is out of range; expected [{MIN_TAG_SIZE_M:g}, {MAX_TAG_SIZE_M:g}] m "
              "(edge of the black square)")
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


def _add_tag(tags: dict, tag: Tag, source: str, where: str, first_where: dict, family: str):
    from estimator.tagfamily import family_info

    ncodes = family_info(family).ncodes
    if not 0 <= tag.id < ncodes:
        _fail(source, where, f"tag id {tag.id} is out of range for {family}; expected 0..{ncodes - 1}")
    t = tag.T_it[:3, 3]
    if np.max(np.abs(t)) > MAX_POSITION_M:
        _fail(source, where, f"position [{t[0]:.6g}, {t[1]:.6g}, {t[2]:.6g}] m is out of range; expected each "
              f"coordinate in [-{MAX_POSITION_M:g}, {MAX_POSITION_M:g}] m (a site map)")
    if tag.id in tags:
        _fail(source, where, f"duplicate tag id {tag.id} (first defined at {first_where[tag.id]})")
    tags[tag.id] = tag
    first_where[tag.id] = where


def parse_tagmap_toml(text: str, source: str = "<string>", family: str | None = None,
                      bundle: str | None = None) -> TagMap:
    """Parse the native TOML tag map (format in docs/tag-map.md). ``family`` (map.family),
    if given, must agree with the file's."""
    import tomllib

    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise TagMapError(f"{source}: not valid TOML: {exc}") from None
    except RecursionError:
        raise TagMapError(f"{source}: nested more deeply than the parser can follow; expected a tag map") from None
    top = {"family", "name", "default_size", "default_covariance", "tags"}
    unknown = set(doc) - top
    if unknown:
        _fail_unknown(source, "", unknown, top)
    if "family" not in doc:
        _fail(source, "family", "missing key (e.g. family = \"tag36h11\")")
    wanted = family
    family = check_family(doc["family"], source)
    if wanted is not None and check_family(wanted, source, "map.family") != family:
        _fail(source, "map.family", f"the map says family {doc['family']!r}, the config {wanted!r}")
    _no_bundle(bundle, source, "native TOML map")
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
            _fail_unknown(source, f"{w}.", bad, tag_keys)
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
        _add_tag(tags, Tag(tid, size, T, Sigma), source, w, first, family)
    name = doc.get("name", source)
    return _finish(family, tags, str(name))


def _euler_T(x, y, z, yaw, pitch, roll) -> np.ndarray:
    from estimator import lie

    T = np.eye(4)
    T[:3, :3] = lie.euler_zyx_to_rotation(roll, pitch, yaw)
    T[:3, 3] = (x, y, z)
    return T


def _require_family(family, source: str, fmt: str, hint: str) -> str:
    if family is None:
        _fail(source, "map.family", f"a {fmt} does not name its tag family: set map.family ({hint})")
    return check_family(family, source, "map.family")


def _no_bundle(bundle, source: str, fmt: str):
    if bundle is not None:
        _fail(source, "map.bundle", f"a {fmt} has no bundles; leave map.bundle unset")


#: Two tags whose centres are closer than this share one pose: a copy-paste error in a map.
SHARED_POSE_M = 1e-3


def pose_warnings(tags: dict) -> tuple[str, ...]:
    """Warnings for tags that share one pose (centres within SHARED_POSE_M)."""
    ids = sorted(tags)
    if len(ids) < 2:
        return ()
    P = np.array([tags[i].T_it[:3, 3] for i in ids])
    D = np.linalg.norm(P[:, None, :] - P[None, :, :], axis=-1)
    out = []
    for a, b in zip(*np.nonzero(np.triu(D < SHARED_POSE_M, 1))):
        out.append(f"tags {ids[a]} and {ids[b]} share one pose (centres {1000 * D[a, b]:.1f} mm apart at "
                   f"[{P[a, 0]:.3f}, {P[a, 1]:.3f}, {P[a, 2]:.3f}] m): one of them is misplaced in the map")
    return tuple(out)


def _finish(family: str, tags: dict, name: str, warnings=()) -> TagMap:
    return TagMap(family, tags, name, tuple(warnings) + pose_warnings(tags))


def parse_marker_map(text: str, source: str = "<string>", family: str | None = None,
                     Sigma_tau=None, bundle: str | None = None) -> TagMap:
    """Parse the marker-map text format of the ArUco tools (Clover's ``aruco_pose/map/*.txt``):
    one tag per line, ``id length x y z yaw pitch roll [frame]``; angles in **radians**,
    R = Rz(yaw) Ry(pitch) Rx(roll); x..roll may be omitted (0); ``#`` starts a comment.
    The optional frame column must be ``map`` (or absent). The file does not name its
    dictionary, so ``family`` is required (Clover's aruco_pose uses ``DICT_4X4_250``).
    ``Sigma_tau`` (6x6, world) applies to every tag; the default is a perfect map."""
    family = _require_family(family, source, "marker map (.txt)", "Clover's aruco_pose: DICT_4X4_250")
    _no_bundle(bundle, source, "marker map")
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
        _add_tag(tags, Tag(tid, size, _euler_T(*pose), Sigma.copy()), source, where, first, family)
    if not tags:
        _fail(source, "file", "no tags found")
    return _finish(family, tags, source)


#: Bounds of a map file's text, checked before it is parsed (characters; all 587 tag36h11 tags
#: with covariances are ~0.6 MB).
MAX_TAGMAP_BYTES = 1 << 20
MAX_TAGMAP_ITEMS = 100_000   # values and lines (587 tags with 6x6 covariances are ~50 000)
MAX_NESTING = 32   # brackets in a map, calibration or config (a 6x6 matrix is two)


def nesting_problem(text: str, limit: int = MAX_NESTING) -> str | None:
    """What is wrong with a text whose brackets nest deeper than ``limit`` (and on which line),
    or None. Checked before parsing: PyYAML takes seconds on a few thousand nested flow
    sequences before it runs out of recursion, and no map, calibration or config nests more
    than a few levels."""
    import re

    depth = 0
    for m in re.finditer(r"[\[\]{}]", text):
        if m.group() in "[{":
            depth += 1
            if depth > limit:
                line = text.count("\n", 0, m.start()) + 1
                return f"line {line}: brackets nested more than {limit} levels deep"
        else:
            depth -= 1
    return None


def size_problem(text: str, max_chars: int, max_items: int) -> str | None:
    """What is wrong with a text too large to parse in a few seconds, or None. The parsers' time
    goes by the values (microseconds each in PyYAML and tomllib: a 2.5 M-number matrix ran for
    minutes), counted here as commas and lines, which every list item and key needs."""
    if len(text) > max_chars:
        return f"{len(text)} characters; expected at most {max_chars}"
    items = text.count(",") + text.count("\n")
    if items > max_items:
        return f"{items} values or lines (commas and line breaks); expected at most {max_items}"
    return None


def _check_nesting(text: str, source: str) -> None:
    problem = size_problem(text, MAX_TAGMAP_BYTES, MAX_TAGMAP_ITEMS) or nesting_problem(text)
    if problem:
        raise TagMapError(f"{source}: {problem} in a tag map")


def _yaml_load(text: str, source: str):
    import yaml

    try:
        return yaml.load(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))   # libyaml's when installed
    except yaml.YAMLError as exc:
        raise TagMapError(f"{source}: not valid YAML: {exc}") from None
    except RecursionError:
        raise TagMapError(f"{source}: nested more deeply than the parser can follow; expected a tag map") from None


def _choose(options: dict, bundle, source: str, key: str, what: str):
    """One entry of ``options`` (name -> value): the named one, or the only one."""
    if bundle is not None:
        if bundle not in options:
            _fail(source, "map.bundle", f"no {what} named {bundle!r} in {key} (choices: {', '.join(map(str, options))})")
        return bundle
    if len(options) == 1:
        return next(iter(options))
    _fail(source, key, f"{len(options)} {what}s ({', '.join(map(str, options))}); choose one with map.bundle")


def _unit_quaternion(q, source: str, where: str) -> np.ndarray:
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > 1e-3:
        _fail(source, where, f"not a unit quaternion (norm {n:.6g})")
    return q / n   # files round to 4 digits; normalise the rest away


def _ros1_tagmap(doc: dict, source: str, family, bundle, Sigma) -> TagMap:
    """apriltag_ros (ROS 1) ``tags.yaml`` (apriltag_ros/config/tags.yaml documents it):
    ``tag_bundles: [{name, layout: [{id, size, x, y, z, qw, qx, qy, qz}]}]`` with x, y, z
    defaulting to 0 and qw to 1, qx..qz to 0; ``standalone_tags: [{id, size, name}]``.
    A bundle's frame is the map frame. A standalone tag has no pose but its own frame, so
    one can be the whole map (that tag's frame is the map frame): map.bundle names a bundle
    or a standalone tag (its ``name``, default ``tag_<id>``)."""
    from estimator import lie

    family = check_family("tag36h11" if family is None else family, source, "map.family")
    bundles = doc.get("tag_bundles") or []
    standalone = doc.get("standalone_tags") or []
    if "layout" in doc:                      # a bare layout list: one unnamed bundle
        bundles = [{"name": "layout", "layout": doc["layout"]}]
    if not isinstance(bundles, list) or not isinstance(standalone, list):
        _fail(source, "tag_bundles", "expected lists 'tag_bundles' and 'standalone_tags'")
    options: dict[str, tuple] = {}
    for k, b in enumerate(bundles):
        if not isinstance(b, dict):
            _fail(source, f"tag_bundles[{k}]", "expected a mapping with 'layout'")
        options[str(b.get("name", f"bundle_{k}"))] = ("bundle", k, b)
    for k, e in enumerate(standalone):
        tid, w = _entry_id(e, source, f"standalone_tags[{k}]", "a mapping {id, size, name}")
        options.setdefault(str(e.get("name", f"tag_{tid}")), ("standalone", k, e))
    if not options:
        _fail(source, "tag_bundles", "no bundles and no standalone tags: nothing to map")
    if bundle is None and bundles:
        names = [n for n, v in options.items() if v[0] == "bundle"]
        choice = names[0] if len(names) == 1 else _choose(
            {n: None for n in names}, None, source, "tag_bundles", "bundle")
    else:
        choice = _choose(options, bundle, source, "tag_bundles/standalone_tags", "bundle or standalone tag")
    kind, idx, entry = options[choice]
    tags: dict[int, Tag] = {}
    first: dict[int, str] = {}
    if kind == "standalone":
        tid, w = _entry_id(entry, source, f"standalone_tags[{idx}]", "a mapping")
        if "size" not in entry:
            _fail(source, f"{w}.size", "missing key")
        _add_tag(tags, Tag(tid, _check_size(entry["size"], source, f"{w}.size"), np.eye(4), Sigma.copy()), source, w, first, family)
        return _finish(family, tags, f"{source}:{choice}")
    layout, key = entry.get("layout"), f"tag_bundles[{idx}].layout"
    if not isinstance(layout, list) or not layout:
        _fail(source, key, "missing or empty layout list")
    for k, e in enumerate(layout):
        tid, w = _entry_id(e, source, f"{key}[{k}]", "a mapping {id, size, x, y, z, qw, qx, qy, qz}")
        if "size" not in e:
            _fail(source, f"{w}.size", "missing key")
        size = _check_size(e["size"], source, f"{w}.size")
        t = _vector([e.get("x", 0.0), e.get("y", 0.0), e.get("z", 0.0)], 3, source, f"{w}.x/y/z")
        q = _vector([e.get("qw", 1.0), e.get("qx", 0.0), e.get("qy", 0.0), e.get("qz", 0.0)], 4, source, f"{w}.qw/qx/qy/qz")
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = lie.quaternion_to_rotation(_unit_quaternion(q, source, f"{w}.qw/qx/qy/qz")), t
        _add_tag(tags, Tag(tid, size, T, Sigma.copy()), source, w, first, family)
    return _finish(family, tags, f"{source}:{choice}")


def _ros2_tagmap(params: dict, source: str, family, bundle, Sigma) -> TagMap:
    """apriltag_ros for ROS 2 (christianrauch/apriltag_ros, cfg/tags_36h11.yaml): under
    ``<node>: ros__parameters:``, ``family`` (``36h11``), ``size``, ``tag: {ids, frames,
    sizes}`` and ``tag_bundles: {bundle_names, <name>: {ids, sizes, transforms}}`` with each
    transform the string ``"x y z roll pitch yaw"`` (m, rad; R = Rz(yaw) Ry(pitch) Rx(roll)).
    map.bundle names a bundle or a single tag's frame (``tag.frames``)."""
    where = "ros__parameters"
    fam_file = params.get("family")
    if fam_file is not None:
        fam_file = check_family(str(fam_file), source, f"{where}.family")
        if family is not None and check_family(family, source, "map.family") != fam_file:
            _fail(source, "map.family", f"the file says family {params.get('family')!r} ({fam_file}), the config {family!r}")
    family = fam_file or check_family("tag36h11" if family is None else family, source, "map.family")
    default_size = params.get("size")
    options: dict[str, tuple] = {}
    tb = params.get("tag_bundles") or {}
    if not isinstance(tb, dict):
        _fail(source, f"{where}.tag_bundles", "expected a mapping with bundle_names")
    for name in tb.get("bundle_names") or []:
        if not isinstance(tb.get(name), dict):
            _fail(source, f"{where}.tag_bundles.{name}", "missing bundle (listed in bundle_names)")
        options[str(name)] = ("bundle", tb[name])
    tag = params.get("tag") or {}
    ids = tag.get("ids") or []
    frames = tag.get("frames") or [f"tag_{i}" for i in ids]
    sizes = tag.get("sizes") or [default_size] * len(ids)
    if not (len(ids) == len(frames) == len(sizes)):
        _fail(source, f"{where}.tag", f"ids, frames and sizes differ in length ({len(ids)}, {len(frames)}, {len(sizes)})")
    for i, fr, sz in zip(ids, frames, sizes):
        options.setdefault(str(fr), ("tag", (i, sz)))
    if not options:
        _fail(source, where, "no tag_bundles and no tag.ids: nothing to map")
    if bundle is None and any(v[0] == "bundle" for v in options.values()):
        names = {n: None for n, v in options.items() if v[0] == "bundle"}
        choice = _choose(names, None, source, f"{where}.tag_bundles", "bundle")
    else:
        choice = _choose(options, bundle, source, f"{where}.tag_bundles/tag.frames", "bundle or tag frame")
    kind, val = options[choice]
    tags: dict[int, Tag] = {}
    first: dict[int, str] = {}
    if kind == "tag":
        tid = _check_id(val[0], source, f"{where}.tag.ids")
        w = f"{where}.tag (tag id {tid})"
        if val[1] is None:
            _fail(source, f"{w}.sizes", "no size for this tag and no default 'size'")
        _add_tag(tags, Tag(tid, _check_size(val[1], source, f"{w}.sizes"), np.eye(4), Sigma.copy()), source, w, first, family)
        return _finish(family, tags, f"{source}:{choice}")
    b = val
    key = f"{where}.tag_bundles.{choice}"
    bids, bsizes, btf = b.get("ids") or [], b.get("sizes") or [], b.get("transforms") or []
    if not bids or not (len(bids) == len(btf)) or (bsizes and len(bsizes) != len(bids)):
        _fail(source, key, f"ids, sizes and transforms must be lists of one length (got {len(bids)}, {len(bsizes)}, {len(btf)})")
    for k, (i, tf) in enumerate(zip(bids, btf)):
        tid = _check_id(i, source, f"{key}.ids[{k}]")
        w = f"{key} (tag id {tid})"
        sz = bsizes[k] if bsizes else default_size
        if sz is None:
            _fail(source, f"{w}.sizes", "no size for this tag and no default 'size'")
        try:
            nums = [float(v) for v in (tf.split() if isinstance(tf, str) else tf)]
        except (TypeError, ValueError):
            nums = []
        if len(nums) != 6 or not np.all(np.isfinite(nums)):
            _fail(source, f"{w}.transforms[{k}]", f"expected \"x y z roll pitch yaw\", got {tf!r}")
        x, y, z, roll, pitch, yaw = nums
        _add_tag(tags, Tag(tid, _check_size(sz, source, f"{w}.sizes"), _euler_T(x, y, z, yaw, pitch, roll), Sigma.copy()),
                 source, w, first, family)
    return _finish(family, tags, f"{source}:{choice}")


def _xyz(node, source: str, where: str, default=None) -> np.ndarray:
    if node is None and default is not None:
        return np.asarray(default, dtype=float)
    if not isinstance(node, dict) or not all(k in node for k in "xyz"):
        _fail(source, where, f"expected {{x, y, z}}, got {node!r}")
    return _vector([node["x"], node["y"], node["z"]], 3, source, where)


def _tagslam_pose(pose, source: str, where: str):
    """TagSLAM pose: position {x,y,z} (m), rotation {x,y,z} a rotation vector (rad, TagSLAM
    src/geometry.cpp make_transform: AngleAxis(|r|, r/|r|)), position_noise and
    rotation_noise {x,y,z}: standard deviations of a gtsam Pose3 prior (src/pose_noise.cpp
    PoseNoise::make squares them), or ``R``: its square-root information matrix (6x6,
    column-major, [rot; pos]). gtsam perturbs a Pose3 on the right, T exp(xi), so the
    noise is in the tag's own frame: Sigma_tag = diag(pos^2, rot^2) in our [rho; phi] order."""
    from estimator import lie

    if not isinstance(pose, dict):
        _fail(source, where, "expected a mapping with position and rotation")
    t = _xyz(pose.get("position"), source, f"{where}.position")
    r = _xyz(pose.get("rotation"), source, f"{where}.rotation")
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = lie.so3_exp(r), t
    Sigma_tag = None
    if "R" in pose:   # the square-root information form (TagSLAM src/xml.cpp, PoseNoise::makeFromR)
        Rsq = _vector(np.asarray(pose["R"], dtype=float).ravel(), 36, source, f"{where}.R").reshape(6, 6).T  # Eigen: column-major
        try:
            S_gtsam = np.linalg.inv(Rsq.T @ Rsq)
        except np.linalg.LinAlgError:
            _fail(source, f"{where}.R", "singular square-root information matrix")
        order = [3, 4, 5, 0, 1, 2]              # gtsam [rot; pos] -> our [rho; phi]
        Sigma_tag = check_covariance(S_gtsam[np.ix_(order, order)], source, f"{where}.R")
    elif "position_noise" in pose or "rotation_noise" in pose:
        pn = _xyz(pose.get("position_noise"), source, f"{where}.position_noise", default=[0, 0, 0])
        rn = _xyz(pose.get("rotation_noise"), source, f"{where}.rotation_noise", default=[0, 0, 0])
        if np.any(pn < 0) or np.any(rn < 0):
            _fail(source, where, "noise standard deviations must be >= 0")
        Sigma_tag = np.diag(np.concatenate([pn, rn]) ** 2)
    return T, Sigma_tag


def _tagslam_tagmap(doc: dict, source: str, family, bundle, Sigma) -> TagMap:
    """TagSLAM ``tagslam.yaml`` / its ``poses`` output: ``bodies: [{<name>: {is_static,
    default_tag_size, pose, tags: [{id, size, pose}]}}]``. A static body's frame posed in the
    world: T_world_tag = T_world_body T_body_tag. Each tag's noise (tag frame, see
    _tagslam_pose) becomes its Sigma_tau (world frame by the adjoint); the body's own prior
    noise is shared by all its tags, a map-frame offset rather than an installation error,
    and is not added. map.bundle picks the body (default: ``default_body`` or the only
    static body with tags)."""
    family = check_family("tag36h11" if family is None else family, source, "map.family")
    bodies = doc.get("bodies")
    if not isinstance(bodies, list):
        _fail(source, "bodies", "expected a list of bodies")
    options = {}
    for k, item in enumerate(bodies):
        if not isinstance(item, dict) or len(item) != 1:
            _fail(source, f"bodies[{k}]", "expected a one-key mapping {name: {...}}")
        (name, body), = item.items()
        if isinstance(body, dict) and body.get("tags"):
            options[str(name)] = (k, body)
    if not options:
        _fail(source, "bodies", "no body with tags")
    if bundle is None and str(doc.get("default_body")) in options:
        bundle = str(doc.get("default_body"))
    choice = _choose(options, bundle, source, "bodies", "body")
    k, body = options[choice]
    bw = f"bodies[{k}].{choice}"
    if not body.get("is_static", False):
        _fail(source, f"{bw}.is_static", "a moving body's tags are not a map; choose a static body with map.bundle")
    T_wb = np.eye(4) if "pose" not in body else _tagslam_pose(body["pose"], source, f"{bw}.pose")[0]
    default_size = body.get("default_tag_size")
    tags: dict[int, Tag] = {}
    first: dict[int, str] = {}
    for j, e in enumerate(body["tags"]):
        tid, w = _entry_id(e, source, f"{bw}.tags[{j}]", "a mapping {id, size, pose}")
        size = e.get("size", default_size)
        if size is None:
            _fail(source, f"{w}.size", "missing key (and no default_tag_size)")
        if "pose" not in e:
            _fail(source, f"{w}.pose", "missing key: TagSLAM's unposed tags are not map tags")
        T_bt, S_tag = _tagslam_pose(e["pose"], source, f"{w}.pose")
        T = T_wb @ T_bt
        S = Sigma.copy() if S_tag is None else covariance_tag_to_world(T, S_tag)
        _add_tag(tags, Tag(tid, _check_size(size, source, f"{w}.size"), T, 0.5 * (S + S.T)), source, w, first, family)
    return _finish(family, tags, f"{source}:{choice}")


def parse_tagmap_yaml(text: str, source: str = "<string>", family: str | None = None,
                      bundle: str | None = None, Sigma_tau=None) -> TagMap:
    """A YAML tag map, its layout recognised by its keys: TagSLAM (``bodies``), apriltag_ros
    for ROS 2 (``ros__parameters``) or ROS 1 (``tag_bundles`` / ``standalone_tags``).
    ``family`` is needed where the file does not name it (apriltag_ros 1 keeps it in
    settings.yaml, TagSLAM in its launch); default tag36h11, apriltag_ros' own default."""
    Sigma = np.zeros((6, 6)) if Sigma_tau is None else check_covariance(Sigma_tau, source, "Sigma_tau")
    doc = _yaml_load(text, source)
    if not isinstance(doc, dict):
        _fail(source, "file", "expected a mapping (apriltag_ros tags.yaml, ROS 2 parameters or TagSLAM bodies)")
    if "bodies" in doc:
        return _tagslam_tagmap(doc, source, family, bundle, Sigma)
    nodes = [v["ros__parameters"] for v in doc.values() if isinstance(v, dict) and "ros__parameters" in v]
    if nodes:
        if not isinstance(nodes[0], dict):
            _fail(source, "ros__parameters", "expected a mapping")
        return _ros2_tagmap(nodes[0], source, family, bundle, Sigma)
    if any(k in doc for k in ("tag_bundles", "standalone_tags", "layout")):
        return _ros1_tagmap(doc, source, family, bundle, Sigma)
    _fail(source, "file", "unknown YAML tag map: tried TagSLAM (bodies), apriltag_ros 2 (ros__parameters), "
          f"apriltag_ros 1 (tag_bundles / standalone_tags); top-level keys are {', '.join(map(str, list(doc)[:8]))}")


def parse_apriltag_bundle_yaml(text: str, source: str = "<string>", family: str | None = None,
                               bundle: str | None = None, Sigma_tau=None) -> TagMap:
    """apriltag_ros / TagSLAM YAML maps (:func:`parse_tagmap_yaml`)."""
    return parse_tagmap_yaml(text, source, family, bundle, Sigma_tau)


_PARSERS: dict[str, Callable[..., TagMap]] = {".toml": parse_tagmap_toml, ".txt": parse_marker_map, ".map": parse_marker_map,
            ".yaml": parse_tagmap_yaml, ".yml": parse_tagmap_yaml}


def parse_tagmap(text: str, ext: str, source: str = "<string>", **kwargs) -> TagMap:
    """Parse a tag map's text in the format its file extension names (``load_tagmap``)."""
    ext = str(ext).lower()
    if ext not in _PARSERS:
        raise TagMapError(f"{source}: unknown tag map format {ext!r}; expected .toml, .txt, .map, .yaml or .yml")
    _check_nesting(text, source)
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
            text = fh.read(MAX_TAGMAP_BYTES + 1)   # more is refused by parse_tagmap
    except OSError as exc:
        raise TagMapError(f"{path}: cannot read tag map: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise TagMapError(f"{path}: not a text file (byte {exc.start} is not UTF-8); expected a tag map") from None
    return parse_tagmap(text, ext, source=path, **kwargs)

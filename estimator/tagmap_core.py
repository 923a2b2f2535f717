"""Tag map: the known AprilTags of a site, with their installation uncertainty (eq. [16]):
the types (``Tag``, ``TagMap``) and the checks every map format shares.

A tag's true pose is ``T_it = exp(eps^) T_bar_it`` with ``eps ~ N(0, Sigma_tau)`` in the
*world* (map) frame. Tag frame and corner order follow docs/conventions.md.
"""
from __future__ import annotations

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



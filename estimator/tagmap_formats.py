"""Tag map file formats (docs/tag-map.md): TagNav's TOML, marker maps, and the YAML maps of
apriltag_ros (ROS 1 and 2) and TagSLAM, each parsed from its text into a checked ``TagMap``."""
from __future__ import annotations

import numpy as np

from estimator.tagmap_core import (check_covariance, check_family, covariance_tag_to_world, parse_covariance, Tag, TagMap, TagMapError,
                                   _add_tag, _check_id, _check_size, _choose, _entry_id, _euler_T, _fail, _fail_unknown, _finish,
                                   _no_bundle, _require_family, _rotation_from_entry, _unit_quaternion, _vector, _yaml_load)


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


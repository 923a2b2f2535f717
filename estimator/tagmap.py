"""Tag map: the known AprilTags of a site, with their installation uncertainty (eq. [16]).
The types and checks are in :mod:`estimator.tagmap_core`, the file formats in
:mod:`estimator.tagmap_formats`; this module reads and writes map files.

A tag's true pose is ``T_it = exp(eps^) T_bar_it`` with ``eps ~ N(0, Sigma_tau)`` in the
*world* (map) frame. Tag frame and corner order follow docs/conventions.md.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

from estimator.tagmap_core import (COVARIANCE_FRAMES, KNOWN_FAMILIES, MAX_INSTALL_SIGMA_DEG, MAX_INSTALL_SIGMA_M, MAX_NESTING,
                                   MAX_POSITION_M, MAX_TAGMAP_BYTES, MAX_TAGMAP_ITEMS, SHARED_POSE_M, Tag, TagMap, TagMapError,
                                   check_covariance, check_family, covariance_tag_to_world, nesting_problem, parse_covariance,
                                   pose_warnings, size_problem, tag_corners, _check_nesting)
from estimator.tagmap_formats import (parse_apriltag_bundle_yaml, parse_marker_map, parse_tagmap_toml, parse_tagmap_yaml)

__all__ = ["COVARIANCE_FRAMES", "KNOWN_FAMILIES", "MAX_INSTALL_SIGMA_DEG", "MAX_INSTALL_SIGMA_M", "MAX_NESTING", "MAX_POSITION_M", "MAX_TAGMAP_BYTES", "MAX_TAGMAP_ITEMS", "SHARED_POSE_M", "Tag", "TagMap", "TagMapError", "check_covariance", "check_family", "covariance_tag_to_world", "load_tagmap", "nesting_problem", "parse_apriltag_bundle_yaml", "parse_covariance", "parse_marker_map", "parse_tagmap", "parse_tagmap_toml", "parse_tagmap_yaml", "pose_warnings", "size_problem", "tag_corners", "tagmap_to_toml"]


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


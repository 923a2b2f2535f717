"""AprilTag family bitmaps, exactly as the AprilTag reference library draws them.

The reference library (``apriltag_to_image``) draws a tag as a ``total_width`` x
``total_width`` cell image: a 1-cell white ring, a 1-cell black ring, then the data bits.
The black square (the tag "size" s of docs/conventions.md) is ``width_at_border`` cells.
That image *is* the tag frame's orientation: row 0 is the top (tag +y), column 0 the left
(tag -x), and we look at the printed face (tag +z toward the viewer).

OpenCV's ``DICT_APRILTAG_*`` dictionaries hold the same codes with the same ids, but
``cv2.aruco.generateImageMarker`` draws each one rotated by 180 degrees relative to the
reference images (established against the reference library's code tables for every id of
tag16h5, tag25h9 and tag36h11 in tests/test_detect.py). So a reference bitmap is
OpenCV's marker rotated by 180 degrees plus the white ring, and OpenCV's detected corner
k is our corner (k + 2) mod 4.

Pure computation: no files, no I/O.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np


@dataclass(frozen=True)
class FamilyInfo:
    """Geometry of one AprilTag family (cells)."""

    name: str
    opencv_dict: str          # name of the cv2.aruco predefined dictionary
    data_width: int           # data bits per side (6 for 36h11)
    width_at_border: int      # black square edge in cells (8 for 36h11)
    total_width: int          # whole image incl. the white ring (10 for 36h11)
    ncodes: int


# The classic square families OpenCV knows. tag36h10 is not in AprilTag 3 (pupil-apriltags):
# its orientation is assumed to follow the same OpenCV convention as the other three.
FAMILIES: dict[str, FamilyInfo] = {
    "tag16h5": FamilyInfo("tag16h5", "DICT_APRILTAG_16h5", 4, 6, 8, 30),
    "tag25h9": FamilyInfo("tag25h9", "DICT_APRILTAG_25h9", 5, 7, 9, 35),
    "tag36h10": FamilyInfo("tag36h10", "DICT_APRILTAG_36h10", 6, 8, 10, 2320),
    "tag36h11": FamilyInfo("tag36h11", "DICT_APRILTAG_36h11", 6, 8, 10, 587),
}

# OpenCV corner k (clockwise from OpenCV's top-left) -> our corner index; see module doc.
OPENCV_TO_CONVENTION = (2, 3, 0, 1)


def family_info(family: str) -> FamilyInfo:
    """Look up a family by name; ValueError names the known families."""
    try:
        return FAMILIES[family]
    except KeyError:
        raise ValueError(f"unknown tag family {family!r}; expected one of {sorted(FAMILIES)}") from None


def check_tag_id(family: str, tag_id: int) -> int:
    info = family_info(family)
    if isinstance(tag_id, bool) or not isinstance(tag_id, (int, np.integer)):
        raise ValueError(f"{family}: tag id must be an integer, got {tag_id!r}")
    if not 0 <= int(tag_id) < info.ncodes:
        raise ValueError(f"{family}: tag id {tag_id} out of range 0..{info.ncodes - 1}")
    return int(tag_id)


@lru_cache(maxsize=8)
def opencv_dictionary(family: str):
    import cv2

    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, family_info(family).opencv_dict))


@lru_cache(maxsize=4096)
def _tag_cells(family: str, tag_id: int) -> np.ndarray:
    import cv2

    info = family_info(family)
    marker = cv2.aruco.generateImageMarker(opencv_dictionary(family), tag_id, info.width_at_border, borderBits=1)
    cells = np.pad(np.rot90(marker, 2), (info.total_width - info.width_at_border) // 2, constant_values=255)
    cells = np.ascontiguousarray(cells, dtype=np.uint8)
    cells.setflags(write=False)
    return cells


def tag_bitmap(family: str, tag_id: int, cell_px: int = 1) -> np.ndarray:
    """The reference image of ``tag_id``: (total_width*cell_px, total_width*cell_px) uint8,
    0 = black, 255 = white, one cell = ``cell_px`` x ``cell_px`` pixels (exact, no filtering)."""
    tag_id = check_tag_id(family, tag_id)
    if int(cell_px) < 1:
        raise ValueError(f"cell_px must be >= 1, got {cell_px}")
    cells = _tag_cells(family, tag_id)
    if cell_px == 1:
        return cells.copy()
    return np.kron(cells, np.ones((int(cell_px), int(cell_px)), dtype=np.uint8))


def data_bits(family: str, tag_id: int) -> np.ndarray:
    """The data cells (data_width, data_width) as bool (True = white), reference orientation."""
    info = family_info(family)
    cells = _tag_cells(family, check_tag_id(family, tag_id))
    b = (info.total_width - info.data_width) // 2
    return cells[b:b + info.data_width, b:b + info.data_width] > 127


def bitmap_width(family: str, size: float) -> float:
    """Edge (m) of the whole reference image (incl. the white ring) for black-square edge ``size``."""
    info = family_info(family)
    return float(size) * info.total_width / info.width_at_border

"""Tag families: the one registry of every family TagNav knows, which detector backend finds
it, and its bitmaps exactly as the family's reference draws them.

The map parsers, the detector, the tag sheets and ``tagnav check-config`` all ask this
module (:func:`family_info`, :func:`family_backends`, :func:`check_backend`).

AprilTag families. The reference library (``apriltag_to_image``) draws a tag as a
``total_width`` x ``total_width`` cell image; for the classic families a 1-cell white ring,
a 1-cell black ring, then the data bits. The square whose corners the detectors return (the
tag "size" s of docs/conventions.md) is ``width_at_border`` cells. That image *is* the tag
frame's orientation: row 0 is the top (tag +y), column 0 the left (tag -x), and we look at
the printed face (tag +z toward the viewer). The AprilTag 3 families (tagStandard41h12,
tagStandard52h13, tagCircle21h7, tagCircle49h12, tagCustom48h12) have data bits outside
that square too ("reversed border"); only the reference library (pupil-apriltags, backend
``apriltag3``) detects them, and their bitmaps come from that library's ``apriltag_to_image``.

OpenCV's ``DICT_APRILTAG_*`` dictionaries hold the classic codes with the same ids, but
``cv2.aruco.generateImageMarker`` draws each one rotated by 180 degrees relative to the
reference images (established against the reference library's code tables for every id of
tag16h5, tag25h9 and tag36h11 in tests/test_detect.py). So a reference bitmap is OpenCV's
marker rotated by 180 degrees plus the white ring, and OpenCV's detected corner k is our
corner (k + 2) mod 4.

Kalibr's aprilgrid (``aprilgrid36h11``): the calibration target of ethz-asl/kalibr
(``kalibr_create_target_pdf --type apriltag``) prints tag36h11 codes with a black border two
cells wide (``borderBits=2``, and its detector's ``blackTagBorder = 2``), so the black square
is 10 cells and the tag36h11 detectors (8-cell square) find none of them. Its ids are the
tag36h11 ids (the same code table, drawn upright: our reference bitmaps), and Kalibr's
``tagSize`` and corners are the *outer* edge of that 10-cell black square
(GridCalibrationTargetAprilgrid::createGridPoints), which is what this family detects:
``width_at_border`` 10, OpenCV's dictionary with ``markerBorderBits = 2``.

ArUco dictionaries (``DICT_4X4_50`` ... ``DICT_7X7_1000``, ``DICT_ARUCO_ORIGINAL``,
``DICT_ARUCO_MIP_36h12``) are OpenCV's own: the reference image is
``generateImageMarker`` (1-cell black border) plus a 1-cell white ring, unrotated, and
OpenCV's corner order (clockwise from the marker's top-left) is ours.

Pure computation: no files (the reference library is a shared object loaded with ctypes).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

BACKENDS = ("opencv", "apriltag3")


@dataclass(frozen=True)
class FamilyInfo:
    """One tag family: geometry in cells and the backends that detect it."""

    name: str
    kind: str                 # "apriltag" or "aruco"
    opencv_dict: str | None   # cv2.aruco predefined dictionary, None if OpenCV lacks it
    apriltag3: bool           # the AprilTag 3 reference library (pupil-apriltags) knows it
    data_width: int           # data bits per side of the classic layout (0: not a square grid)
    width_at_border: int      # edge of the detected square in cells (8 for 36h11)
    total_width: int          # whole image incl. the white ring (10 for 36h11)
    ncodes: int
    opencv_to_convention: tuple = (2, 3, 0, 1)   # OpenCV corner k -> our corner index
    border_bits: int = 1      # black border width in cells (2: Kalibr's aprilgrid)

    @property
    def backends(self) -> tuple[str, ...]:
        return tuple(b for b, ok in (("opencv", self.opencv_dict is not None), ("apriltag3", self.apriltag3)) if ok)


def _aruco(name: str, bits: int, n: int) -> FamilyInfo:
    return FamilyInfo(name, "aruco", name, False, bits, bits + 2, bits + 4, n, (0, 1, 2, 3))


# tag36h10 is not in AprilTag 3 (pupil-apriltags): its orientation is assumed to follow the
# same OpenCV convention as the other three classic families. The AprilTag 3 families'
# numbers are those of the reference library's tag*_create() (checked in tests/test_detect.py).
FAMILIES: dict[str, FamilyInfo] = {f.name: f for f in (
    FamilyInfo("tag16h5", "apriltag", "DICT_APRILTAG_16h5", True, 4, 6, 8, 30),
    FamilyInfo("tag25h9", "apriltag", "DICT_APRILTAG_25h9", True, 5, 7, 9, 35),
    FamilyInfo("tag36h10", "apriltag", "DICT_APRILTAG_36h10", False, 6, 8, 10, 2320),
    FamilyInfo("tag36h11", "apriltag", "DICT_APRILTAG_36h11", True, 6, 8, 10, 587),
    FamilyInfo("aprilgrid36h11", "apriltag", "DICT_APRILTAG_36h11", False, 6, 10, 12, 587, border_bits=2),
    FamilyInfo("tagCircle21h7", "apriltag", None, True, 0, 5, 9, 38),
    FamilyInfo("tagCircle49h12", "apriltag", None, True, 0, 5, 11, 65535),
    FamilyInfo("tagCustom48h12", "apriltag", None, True, 0, 6, 10, 42211),
    FamilyInfo("tagStandard41h12", "apriltag", None, True, 0, 5, 9, 2115),
    FamilyInfo("tagStandard52h13", "apriltag", None, True, 0, 6, 10, 48714),
    *(_aruco(f"DICT_{b}X{b}_{n}", b, n) for b in (4, 5, 6, 7) for n in (50, 100, 250, 1000)),
    _aruco("DICT_ARUCO_ORIGINAL", 5, 1024),
    _aruco("DICT_ARUCO_MIP_36h12", 6, 250),
)}

#: The classic AprilTag families' OpenCV corner map (kept for callers of the old name).
OPENCV_TO_CONVENTION = FAMILIES["tag36h11"].opencv_to_convention


def canonical_family(name) -> str:
    """The registry name of ``name``: exact, case-insensitive, or without the ``tag`` /
    ``DICT_`` prefix (apriltag_ros 2 writes ``36h11``, ArUco users ``4x4_250``). ValueError
    names the known families."""
    if isinstance(name, str):
        if name in FAMILIES:
            return name
        low = name.strip().lower()
        for k in FAMILIES:
            kl = k.lower()
            if low in (kl, kl.removeprefix("tag"), kl.removeprefix("dict_")):
                return k
    apriltag = [k for k, f in FAMILIES.items() if f.kind == "apriltag"]
    raise ValueError(f"unknown tag family {name!r}; expected an AprilTag family ({', '.join(apriltag)}) "
                     "or an OpenCV ArUco dictionary (DICT_4X4_50 ... DICT_7X7_1000, DICT_ARUCO_ORIGINAL, "
                     "DICT_ARUCO_MIP_36h12)")


def family_info(family: str) -> FamilyInfo:
    """Look up a family (any spelling :func:`canonical_family` accepts)."""
    return FAMILIES[canonical_family(family)]


def family_backends(family: str) -> tuple[str, ...]:
    """The detector backends that find ``family``."""
    return family_info(family).backends


def check_backend(family: str, backend: str) -> str:
    """ValueError unless ``backend`` detects ``family`` (the message says which one does)."""
    info = family_info(family)
    if backend not in BACKENDS:
        raise ValueError(f"unknown detector backend {backend!r}; expected one of {BACKENDS}")
    if backend not in info.backends:
        hint = {"apriltag3": "detector.backend = \"apriltag3\" (pupil-apriltags: pip install 'tagnav[apriltag3]')",
                "opencv": "detector.backend = \"opencv\""}[info.backends[0]]
        raise ValueError(f"detector backend {backend!r} does not detect family {info.name!r}; use {hint}")
    return info.name


def check_tag_id(family: str, tag_id: int) -> int:
    info = family_info(family)
    if isinstance(tag_id, bool) or not isinstance(tag_id, (int, np.integer)):
        raise ValueError(f"{info.name}: tag id must be an integer, got {tag_id!r}")
    if not 0 <= int(tag_id) < info.ncodes:
        raise ValueError(f"{info.name}: tag id {tag_id} out of range 0..{info.ncodes - 1}")
    return int(tag_id)


@lru_cache(maxsize=64)
def opencv_dictionary(family: str):
    import cv2

    info = family_info(family)
    if info.opencv_dict is None:
        raise ValueError(f"OpenCV has no dictionary for family {info.name!r} (backends: {', '.join(info.backends)})")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, info.opencv_dict))


# ------------------------------------------------------------------ reference library
@lru_cache(maxsize=1)
def _apriltag_lib():
    """The AprilTag 3 shared library inside pupil-apriltags (ImportError if absent)."""
    import ctypes
    from pathlib import Path

    from pupil_apriltags import bindings

    base = Path(bindings.__file__).parent
    path = next(iter(sorted((base / "lib64").glob("libapriltag.so*")) + sorted((base / "lib").glob("libapriltag*"))), None)
    if path is None:  # pragma: no cover - depends on the wheel
        raise ImportError("pupil-apriltags has no libapriltag shared library")
    lib = ctypes.CDLL(str(path))
    lib.apriltag_to_image.restype = ctypes.POINTER(bindings._ImageU8)
    lib.image_u8_destroy.argtypes = [ctypes.POINTER(bindings._ImageU8)]
    return lib, bindings


@lru_cache(maxsize=16)
def reference_family(family: str):
    """The reference library's ``apriltag_family_t`` of an AprilTag 3 family (ctypes struct)."""
    import ctypes

    info = family_info(family)
    if not info.apriltag3:
        raise ValueError(f"family {info.name!r} is not in the AprilTag 3 reference library")
    lib, bindings = _apriltag_lib()
    create = getattr(lib, info.name + "_create")
    create.restype = ctypes.POINTER(bindings._ApriltagFamily)
    return create()


@lru_cache(maxsize=4096)
def _tag_cells(family: str, tag_id: int) -> np.ndarray:
    info = family_info(family)
    if info.opencv_dict is not None:
        import cv2

        marker = cv2.aruco.generateImageMarker(opencv_dictionary(info.name), tag_id, info.width_at_border,
                                               borderBits=info.border_bits)
        if info.kind == "apriltag":
            marker = np.rot90(marker, 2)
        cells = np.pad(marker, (info.total_width - info.width_at_border) // 2, constant_values=255)
    else:
        try:
            lib, _ = _apriltag_lib()
        except ImportError as exc:
            raise ImportError(f"the bitmaps of {info.name} come from the AprilTag 3 library: "
                              "pip install 'tagnav[apriltag3]'") from exc
        im = lib.apriltag_to_image(reference_family(info.name), int(tag_id))
        try:
            c = im.contents
            buf = np.ctypeslib.as_array(c.buf, shape=(c.height * c.stride,))
            cells = buf.reshape(c.height, c.stride)[:, :c.width].copy()
        finally:
            lib.image_u8_destroy(im)
    cells = np.ascontiguousarray(cells, dtype=np.uint8)
    cells.setflags(write=False)
    return cells


def tag_bitmap(family: str, tag_id: int, cell_px: int = 1) -> np.ndarray:
    """The reference image of ``tag_id``: (total_width*cell_px, total_width*cell_px) uint8,
    0 = black, 255 = white, one cell = ``cell_px`` x ``cell_px`` pixels (exact, no filtering)."""
    tag_id = check_tag_id(family, tag_id)
    if int(cell_px) < 1:
        raise ValueError(f"cell_px must be >= 1, got {cell_px}")
    cells = _tag_cells(family_info(family).name, tag_id)
    if cell_px == 1:
        return cells.copy()
    return np.kron(cells, np.ones((int(cell_px), int(cell_px)), dtype=np.uint8))


def data_bits(family: str, tag_id: int) -> np.ndarray:
    """The data cells (data_width, data_width) as bool (True = white), reference orientation
    (classic square layouts only)."""
    info = family_info(family)
    if not info.data_width:
        raise ValueError(f"family {info.name!r} has no square data grid; use tag_bitmap")
    cells = _tag_cells(info.name, check_tag_id(family, tag_id))
    b = (info.total_width - info.data_width) // 2
    return cells[b:b + info.data_width, b:b + info.data_width] > 127


def bitmap_width(family: str, size: float) -> float:
    """Edge (m) of the whole reference image (incl. the white ring) for detected-square edge ``size``."""
    info = family_info(family)
    return float(size) * info.total_width / info.width_at_border

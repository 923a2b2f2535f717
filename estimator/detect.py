"""AprilTag detection: tag ids and the four corner pixels y_n of P_n (paper eqs. [10]-[12]).

Two backends behind one interface (which families each detects: estimator.tagfamily,
the one registry):
- ``"opencv"``: OpenCV's ArUco detector with its AprilTag dictionaries (tag16h5, tag25h9,
  tag36h10, tag36h11) and its ArUco dictionaries (DICT_4X4_50 ...), corners refined on the
  black-square edges (:func:`refine_corners`);
- ``"apriltag3"``: the AprilTag 3 reference library through ``pupil-apriltags`` (the
  ``tagnav[apriltag3]`` extra; tag16h5, tag25h9, tag36h11 and the AprilTag 3 families
  tagStandard41h12, tagStandard52h13, tagCircle21h7, tagCircle49h12, tagCustom48h12).

Corners are returned in the conventions order (docs/conventions.md): top-left, top-right,
bottom-right, bottom-left of the printed tag as the family's reference draws it. The
mappings from each backend's order (``FamilyInfo.opencv_to_convention`` in
estimator.tagfamily, ``APRILTAG3_TO_CONVENTION`` here, the same for every AprilTag 3 family)
are proven by tests/test_detect.py, which projects P_n of rendered tags and compares.

Undistortion happens here and only here: ``detect(image)`` returns raw image pixels (as in
the distorted image); ``detect(image, camera=cam)`` returns ideal pinhole pixels, undistorted
once by ``cam.undistort`` -- what the filter's measurement model (eq. [12]) expects.

The quality figure is computed identically for both backends: the corner homography samples
every cell centre of the reference bitmap; with the threshold halfway between the two rings
on either side of the detected square's edge (black and white), ``quality`` = mean
|data cell - threshold| / 127.5, in [0, 1] (high for a sharp, well exposed tag), and
``hamming`` = data cells that disagree with the decoded id's bitmap (0 for a clean decode;
the apriltag3 backend reports its own).

Undistorted corners outside the camera model's valid field (``Camera.undistort`` returns
NaN there) would be wrong measurements: such detections are dropped and counted in
``Detector.outside_model``.
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass

import cv2
import numpy as np

from estimator.camera import Camera
from estimator.linalg import pair
from estimator.tagfamily import BACKENDS, FAMILIES, check_backend, family_info, opencv_dictionary, tag_bitmap  # noqa: F401 (BACKENDS re-exported)

APRILTAG3_FAMILIES = tuple(k for k, f in FAMILIES.items() if f.apriltag3)
# pupil-apriltags corner k -> our corner index. Its corners follow the reference
# homography of the ideal tag (-1, 1), (1, 1), (1, -1), (-1, -1) with the tag's y axis
# pointing DOWN the printed image, i.e. bottom-left, bottom-right, top-right, top-left of
# the printed tag (counter-clockwise in the image, clockwise as seen with y up).
APRILTAG3_TO_CONVENTION = (3, 2, 1, 0)
APRILTAG3_PIXEL_OFFSET = 0.5   # measured: AprilTag 3 corners are (+0.5, +0.5) px off ours
EDGE_SAMPLES = 10      # samples along each side for the edge refinement
EDGE_STEPS = 9         # samples across each edge
MIN_IMAGE_SIDE = 8     # smaller frames cannot hold a tag: empty result
#: Largest AprilTag 3 quick-decode table (entries: every code with up to b bits flipped,
#: ncodes * sum_k<=b C(nbits, k)). pupil-apriltags always asks for b = 2, which for the three
#: big families (tagCircle49h12, tagStandard52h13, tagCustom48h12: 42-66 thousand codes,
#: 50-80 million entries) took 21 s and 6 GB to build here; they get the most bits under this
#: (1: 2.2-3.5 million entries, under a second). The others keep 2 (tagStandard41h12: 1.8 M).
QUICK_DECODE_MAX_ENTRIES = 5_000_000


def apriltag3_corrected_bits(family: str) -> int:
    """Bits the AprilTag 3 decoder corrects for ``family`` (2, or fewer where its quick-decode
    table would hold more than QUICK_DECODE_MAX_ENTRIES entries)."""
    import math
    import re

    info = family_info(family)
    m = re.search(r"(\d+)h\d+$", info.name)
    if m is None:
        raise ValueError(f"family {family!r}: no <bits>h<distance> in its name")
    nbits = int(m.group(1))
    for b in (2, 1):
        if info.ncodes * sum(math.comb(nbits, k) for k in range(b + 1)) <= QUICK_DECODE_MAX_ENTRIES:
            return b
    return 0


def _apriltag3_detector(family: str, bits: int, **kw):
    """pupil_apriltags.Detector for ``family`` correcting ``bits`` bits. pupil-apriltags adds
    its family with 2; for fewer, the detector is made with the smallest family (tag16h5,
    30 codes) and that one is swapped for ``family`` through the reference library's own
    calls (apriltag_detector_clear_families, <family>_create, apriltag_detector_add_family_bits),
    kept in its ``tag_families`` so that its __del__ frees it."""
    import ctypes

    import pupil_apriltags
    from pupil_apriltags import bindings

    if bits >= 2:
        return pupil_apriltags.Detector(families=family, **kw)
    at = pupil_apriltags.Detector(families="tag16h5", **kw)
    lib = at.libc
    lib.apriltag_detector_clear_families(at.tag_detector_ptr)
    lib.tag16h5_destroy.restype = None
    lib.tag16h5_destroy(at.tag_families.pop("tag16h5"))
    create = getattr(lib, f"{family}_create")
    create.restype = ctypes.POINTER(bindings._ApriltagFamily)
    at.tag_families[family] = create()
    at.params["families"] = [family]
    lib.apriltag_detector_add_family_bits(at.tag_detector_ptr, at.tag_families[family], int(bits))
    return at


def _clear_apriltag_families(at) -> None:
    ptr = getattr(at, "tag_detector_ptr", None)
    if ptr is not None:
        at.libc.apriltag_detector_clear_families(ptr)   # its __del__ then frees the families safely


class DetectionError(ValueError):
    """The input cannot be interpreted as an image (says what was wrong)."""


@dataclass(frozen=True)
class Detection:
    """One detected tag.

    ``corners``: (4, 2) float64 pixels of P_0..P_3 (top-left, top-right, bottom-right,
    bottom-left); raw image pixels, or ideal pinhole pixels when the detector was given a
    camera. ``quality`` in [0, 1] and ``hamming`` as in the module doc.
    """

    tag_id: int
    corners: np.ndarray
    quality: float
    hamming: int

    @property
    def center(self) -> np.ndarray:
        """Intersection of the diagonals (2,) (the projected tag centre)."""
        c = self.corners
        d1, d2 = c[2] - c[0], c[3] - c[1]
        A = np.column_stack([d1, -d2])
        if abs(np.linalg.det(A)) < 1e-12:
            return c.mean(axis=0)
        s = np.linalg.solve(A, c[1] - c[0])[0]
        return c[0] + s * d1


def to_gray(image) -> np.ndarray:
    """Any frame -> contiguous (H, W) uint8 grayscale.

    Accepts (H, W), (H, W, 1), BGR (H, W, 3) or BGRA (H, W, 4) arrays of uint8, uint16
    (scaled by 1/257) or float in [0, 1]; or encoded bytes (JPEG, PNG, ...) decoded with
    OpenCV. Anything else raises DetectionError naming the defect.
    """
    if isinstance(image, (bytes, bytearray, memoryview)):
        buf = np.frombuffer(image, dtype=np.uint8)
        if buf.size == 0:
            raise DetectionError("image: empty byte string")
        dec = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
        if dec is None:
            raise DetectionError(f"image: {buf.size} bytes could not be decoded as an image (truncated or not an image?)")
        return dec
    if not isinstance(image, np.ndarray):
        raise DetectionError(f"image: expected a numpy array or encoded bytes, got {type(image).__name__}")
    a = image
    if a.size == 0:
        raise DetectionError(f"image: empty array of shape {a.shape}")
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (3, 4)):
        raise DetectionError(f"image: expected shape (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), got {a.shape}")
    if a.dtype == np.uint8:
        pass
    elif a.dtype == np.uint16:
        a = (a.astype(np.uint32) // 257).astype(np.uint8)
    elif np.issubdtype(a.dtype, np.floating):
        if not np.all(np.isfinite(a)):
            raise DetectionError("image: float image contains NaN or inf")
        if a.min() < 0 or a.max() > 1:
            raise DetectionError(f"image: float images must be in [0, 1], got range [{a.min():.3g}, {a.max():.3g}]")
        a = np.round(a * 255).astype(np.uint8)
    else:
        raise DetectionError(f"image: unsupported dtype {a.dtype} (expected uint8, uint16 or float)")
    if a.ndim == 3:
        a = cv2.cvtColor(np.ascontiguousarray(a), cv2.COLOR_BGR2GRAY if a.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    return np.ascontiguousarray(a)


class _CellSampler:
    """Cell-centre sampling of a detected tag through its corner homography (module doc)."""

    def __init__(self, family: str):
        info = family_info(family)
        wb, n = info.width_at_border, info.total_width
        ring = (n - wb) // 2
        # Normalised tag plane: detected square = [-1, 1]^2, +y up; cell j of the whole image
        # has its centre at -1 + (j - ring + 0.5) * 2 / wb.
        c = -1 + (np.arange(n) - ring + 0.5) * 2.0 / wb
        X, Y = np.meshgrid(c, -c)
        self.points = np.stack([X, Y, np.ones_like(X)], axis=-1).reshape(-1, 3)
        j = np.arange(n)
        jj, ii = np.meshgrid(j, j)
        dist = np.minimum.reduce([ii, jj, n - 1 - ii, n - 1 - jj]).ravel()
        # The rings just outside and just inside the square's edge are fixed colours in every
        # family (white/black for the classic ones, black/white for the reversed-border
        # AprilTag 3 families); every other cell carries data.
        self.edge_rings = (dist == ring - 1) | (dist == ring)
        self.data = ~self.edge_rings
        self.family = info.name
        self.src = np.array([[-1, 1], [1, 1], [1, -1], [-1, -1]], np.float32)
        self._masks: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def measure(self, gray: np.ndarray, corners: np.ndarray, tag_id: int) -> tuple[float, int]:
        H = cv2.getPerspectiveTransform(self.src, corners.astype(np.float32))
        q = self.points @ H.T
        uv = (q[:, :2] / q[:, 2:]).astype(np.float32).reshape(1, -1, 2)
        v = cv2.remap(gray, uv, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).ravel().astype(float)
        masks = self._masks.get(tag_id)
        if masks is None:   # per tag: its black and white ring cells, its data bits
            expected = tag_bitmap(self.family, tag_id).ravel() > 127
            masks = self._masks[tag_id] = (self.edge_rings & ~expected, self.edge_rings & expected,
                                           expected[self.data])
        black_cells, white_cells, expected_data = masks
        black, white = _median(v[black_cells]), _median(v[white_cells])
        if white - black < 1:
            return 0.0, int(self.data.sum())
        thr = 0.5 * (black + white)
        data = v[self.data]
        quality = min(max(float(np.abs(data - thr).mean()) / 127.5, 0.0), 1.0)
        return quality, int(np.count_nonzero((data > thr) != expected_data))


def _median(x: np.ndarray) -> float:
    """``np.median`` of a 1-D array, by one sort (np.median's own checks cost more than the
    sort on the few dozen cells of a ring; the value is the same: the middle, or the mean of
    the two middle ones)."""
    s = np.sort(x)
    n = s.size
    return float(s[n // 2]) if n % 2 else 0.5 * (float(s[n // 2 - 1]) + float(s[n // 2]))


def _sample(gray: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``gray`` at pixel points (..., 2) (integer = pixel centre)."""
    flat = pts.reshape(1, -1, 2).astype(np.float32)
    v = cv2.remap(gray, flat, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return v.reshape(pts.shape[:-1]).astype(np.float64)


_NEXT, _PREV = [1, 2, 3, 0], [3, 0, 1, 2]   # corner / side k -> k + 1, k - 1 (np.roll by -1, 1)
_T_ALONG = np.linspace(0.12, 0.88, EDGE_SAMPLES)   # where along a side the profiles are
_U_ACROSS = np.linspace(-1.0, 1.0, EDGE_STEPS)     # samples across the edge, in half-widths


def refine_corners(gray: np.ndarray, corners: np.ndarray, width_at_border: int,
                   camera: Camera | None = None, iterations: int = 2, with_ok: bool = False):
    """Sub-pixel corners from the four black-square edges (the refine_edges idea of AprilTag).

    ``corners`` (n, 4, 2) in convention order, good to ~1 px. Along each side, profiles
    across the edge (within half a cell, where only the black ring / white ring edge is)
    give edge points as the centroid of the black-to-white gradient; a weighted line fit
    per side and the intersection of adjacent sides give the corners. With ``camera``, the
    edge points are undistorted first, so the lines are straight and the corners come out
    in ideal pixels directly (the only undistortion). Returns (raw (n, 4, 2), ideal or None),
    and with ``with_ok`` also (n,) booleans: every corner of the tag refined in every pass (a
    corner whose fit failed keeps its previous place, which is fine for a detector's corner but
    not for a predicted one, see Detector.track).
    """
    c = np.asarray(corners, dtype=np.float64).copy()
    ok_all = np.ones(c.shape[0], dtype=bool)
    t_along, u_across = _T_ALONG, _U_ACROSS
    ideal = None
    for it in range(iterations):
        P0, P1 = c, c[:, _NEXT]                                # side k: corner k -> k+1
        d = P1 - P0
        length = np.linalg.norm(d, axis=-1, keepdims=True)
        d = d / np.maximum(length, 1e-9)
        normal = pair(d[..., 1], -d[..., 0])                  # outward for clockwise TL,TR,BR,BL
        half = np.minimum(np.maximum(0.45 * length / width_at_border, 0.8), 4.0)   # (n, 4, 1) px
        base = P0[:, :, None, :] + t_along[None, None, :, None] * (P1 - P0)[:, :, None, :]
        offs = half[..., None] * u_across                      # (n, 4, 1, S)
        pts = base[:, :, :, None, :] + offs[:, :, :, :, None] * normal[:, :, None, None, :]
        prof = _sample(gray, pts)                               # (n, 4, A, S)
        grad = np.maximum(prof[..., 1:] - prof[..., :-1], 0.0)
        mid = 0.5 * (offs[..., 1:] + offs[..., :-1])
        wsum = grad.sum(axis=-1)
        edge = (grad * mid).sum(axis=-1) / np.maximum(wsum, 1e-9)   # (n, 4, A)
        q = base + edge[..., None] * normal[:, :, None, :]
        w = wsum
        last_ideal = camera is not None and it == iterations - 1
        if last_ideal and camera is not None:
            # one undistortion for the edge points and the corners it started from (it is
            # per point, and its fixed cost per call dominates at these sizes)
            both = camera.undistort(np.concatenate([q.reshape(-1, 2), c.reshape(-1, 2)]))
            q, prev = both[:q[..., 0].size].reshape(q.shape), both[q[..., 0].size:].reshape(c.shape)
            outside = ~np.all(np.isfinite(q), axis=-1)   # past the model's valid field: no weight
            w = np.where(outside, 0.0, w)
            q = np.where(outside[..., None], 0.0, q)
        # Weighted total-least-squares line per side: centroid + principal direction, the
        # eigenvector of the largest eigenvalue of the 2x2 scatter [[a, b], [b, c]], at the
        # angle 0.5 atan2(2b, a - c) (its sign does not matter to the intersection below).
        wsum_side = w.sum(axis=-1)
        W = w / np.maximum(wsum_side, 1e-9)[..., None]
        m = (W[..., None] * q).sum(axis=-2)
        r = q - m[..., None, :]
        rx, ry = r[..., 0], r[..., 1]
        a, b, cc = (W * rx * rx).sum(-1), (W * rx * ry).sum(-1), (W * ry * ry).sum(-1)
        ang = 0.5 * np.arctan2(2.0 * b, a - cc)
        dx, dy = np.cos(ang), np.sin(ang)
        # Corner k = side (k-1) x side k: m + s d = m_prev + t d_prev, by Cramer's rule.
        mx, my = m[..., 0], m[..., 1]
        px, py = dx[:, _PREV], dy[:, _PREV]
        det = px * dy - dx * py                                  # det [d, -d_prev]
        ok = (np.abs(det) > 1e-6) & (wsum_side > 0) & (wsum_side > 0)[:, _PREV]
        s_along = ((m[:, _PREV, 0] - mx) * -py + px * (m[:, _PREV, 1] - my)) / np.where(ok, det, 1.0)
        new = pair(mx + s_along * dx, my + s_along * dy)
        if not last_ideal:
            prev = c
        # A refinement that moves a corner by more than a cell is a failure: keep the old.
        moved = np.linalg.norm(new - prev, axis=-1)
        ok &= moved < np.maximum(length[..., 0] / width_at_border, 1.0)
        ok_all &= ok.all(axis=-1)
        if last_ideal and camera is not None:
            ideal = np.where(ok[..., None], new, prev)
            c = camera.distort(ideal)            # for the quality sampling in the raw image
        else:
            c = np.where(ok[..., None], new, c)
    return (c, ideal, ok_all) if with_ok else (c, ideal)


def _frame_gray(image, camera: Camera | None) -> np.ndarray:
    """``to_gray(image)``, of the camera's size when the camera knows its size."""
    gray = to_gray(image)
    if camera is not None and camera.size_known and gray.shape != (camera.height, camera.width):
        raise DetectionError(f"image is {gray.shape[1]}x{gray.shape[0]} but camera {camera.name!r} "
                             f"is calibrated for {camera.width}x{camera.height}")
    return gray


class Detector:
    """Detect one AprilTag family in frames (module doc).

    ``refine``: sub-pixel corner refinement (OpenCV: cornerSubPix; AprilTag 3: refine_edges).
    ``quad_decimate``: AprilTag 3 only; 1.0 = full resolution (most accurate).
    ``nthreads``: AprilTag 3 only. ``max_hamming``: detections whose sampled hamming distance
    exceeds this are dropped (opencv backend; AprilTag 3 applies its own limit,
    ``corrected_bits``: 2, 1 for its three biggest families, see QUICK_DECODE_MAX_ENTRIES).
    """

    def __init__(self, family: str = "tag36h11", backend: str = "opencv", refine: bool = True,
                 quad_decimate: float = 1.0, nthreads: int = 1, max_hamming: int = 2,
                 ):
        info = family_info(family)
        check_backend(info.name, backend)
        self.family, self.backend, self.refine = info.name, backend, bool(refine)
        self.max_hamming = int(max_hamming)
        self.outside_model = 0   # detections dropped: corners outside the camera model's valid field
        self.corrected_bits: int | None = None   # AprilTag 3: bits its decoder corrects
        self._sampler = _CellSampler(self.family)
        if backend == "opencv":
            params = cv2.aruco.DetectorParameters()
            # Corner refinement is ours (refine_corners): OpenCV's methods measured 0.35-0.8 px
            # median error on rendered tags, an edge fit ~0.1 px.
            params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
            # Two threshold windows cover tags of ~10-300 px; OpenCV's default of three
            # costs a third more for no gain on these tag sizes.
            params.adaptiveThreshWinSizeMin = 5
            params.adaptiveThreshWinSizeMax = 25
            params.adaptiveThreshWinSizeStep = 20
            # Small, blurred tags (10-20 px across) decode with 4-5 flipped bits: OpenCV's
            # default (0.6 of the family's correctable bits) lost 5 of the 60 tags AprilTag 3
            # finds on the real photos (tools/bench_detect.py --real), all of them (1.0) lose
            # one, with no wrong id: the sampled hamming check below (max_hamming on the
            # refined corners) still rejects what is not the tag.
            params.errorCorrectionRate = 1.0
            params.markerBorderBits = info.border_bits   # 2: Kalibr's aprilgrid (estimator.tagfamily)
            self._aruco = cv2.aruco.ArucoDetector(opencv_dictionary(self.family), params)
            self._params = params
            self._min_perimeter_rate = float(params.minMarkerPerimeterRate)
            self._order = np.array(info.opencv_to_convention)
        else:
            try:
                import pupil_apriltags  # noqa: F401 (installed?)
            except ImportError as exc:  # pragma: no cover - depends on the install
                raise ImportError("backend 'apriltag3' needs pupil-apriltags: pip install 'tagnav[apriltag3]'") from exc
            if not quad_decimate >= 1.0:
                raise ValueError(f"quad_decimate must be >= 1, got {quad_decimate}")
            self.corrected_bits = apriltag3_corrected_bits(self.family)
            self._at = _apriltag3_detector(self.family, self.corrected_bits, nthreads=int(nthreads),
                                           quad_decimate=float(quad_decimate), quad_sigma=0.0,
                                           refine_edges=int(self.refine))
            self._order = np.array(APRILTAG3_TO_CONVENTION)
            # pupil-apriltags' __del__ destroys the families before the detector, whose
            # destroy then un-initialises their decode tables (use after free: random aborts
            # once several families were used). Clearing them first, while alive, is the
            # reference library's own order (apriltag_detector_clear_families).
            weakref.finalize(self, _clear_apriltag_families, self._at)

    def detect(self, image, camera: Camera | None = None, rois=None) -> list[Detection]:
        """Detections in ``image`` (see to_gray for accepted inputs), sorted by tag id.

        With ``camera``, corners are undistorted once to ideal pinhole pixels; the frame
        must then have the camera's size. ``rois``: optional boxes (x0, y0, x1, y1) in image
        pixels; only they are searched (a tracker that knows where its tags are saves the
        full-frame search), corners are refined on the whole image as usual.
        """
        gray = _frame_gray(image, camera)
        if min(gray.shape) < MIN_IMAGE_SIDE:
            return []
        if rois is None:
            raw = self._detect_opencv(gray, camera) if self.backend == "opencv" else self._detect_apriltag3(gray)
        else:
            raw, seen = [], set()
            H, W = gray.shape
            for box in rois:
                x0, y0, x1, y1 = (int(round(v)) for v in box)
                x0, y0, x1, y1 = max(0, x0), max(0, y0), min(W, x1), min(H, y1)
                if x1 - x0 < MIN_IMAGE_SIDE or y1 - y0 < MIN_IMAGE_SIDE:
                    continue
                crop = np.ascontiguousarray(gray[y0:y1, x0:x1])
                found = (self._detect_opencv(crop, None, full=gray, offset=(x0, y0), refine=False)
                         if self.backend == "opencv" else self._detect_apriltag3(crop, offset=(x0, y0)))
                for item in found:
                    if item[0] not in seen:  # overlapping boxes: keep the first sighting
                        seen.add(item[0])
                        raw.append(item)
            if self.backend == "opencv" and self.refine and raw:
                # the tags of all boxes refined together on the whole image (per tag, the
                # same numbers as one at a time, for a fraction of the calls)
                c, c_ideal = refine_corners(gray, np.stack([k for _, k, _, _ in raw]),
                                            family_info(self.family).width_at_border, camera)
                raw = [(i, c[n], h, None if c_ideal is None else c_ideal[n]) for n, (i, _, h, _) in enumerate(raw)]
        out = []
        for tag_id, raw_corners, hamming, ideal_corners in raw:
            if camera is None:
                corners = raw_corners
            elif ideal_corners is not None:     # already undistorted by the edge refinement
                corners = ideal_corners
            else:
                corners = camera.undistort(raw_corners)
            if not (np.all(np.isfinite(corners)) and np.all(np.isfinite(raw_corners))):
                self.outside_model += 1
                continue
            quality, sampled_hamming = self._sampler.measure(gray, raw_corners, tag_id)
            if hamming is None:
                hamming = sampled_hamming
                if hamming > self.max_hamming:
                    continue
            out.append(Detection(int(tag_id), np.asarray(corners, dtype=np.float64), quality, int(hamming)))
        out.sort(key=lambda d: d.tag_id)
        return out

    def track(self, image, predicted: dict, camera: Camera | None = None) -> tuple[list[Detection], list[int]]:
        """Tags whose corners a tracker predicts, found without a marker search.

        ``predicted``: tag id -> (4, 2) raw image corners (convention order), good to a
        pixel or two, as a filter's prior at 30 fps gives them (p99 1.55 px, max 2.34 px on a
        20 s SLS flight: ``python tools/bench_replay.py``). The edge refinement starts from
        them as it would from OpenCV's corners, and a tag counts as found only if every corner
        refined in both passes and the cells sampled through the refined corners read that
        tag's code within ``max_hamming`` bits (36h11 codes are 11 bits apart), with the black
        and white rings told apart, and none refined past the image's border: a prediction that
        is off, an occluded or blurred tag fails that test. Returns (detections, ids not found), the latter for a marker search.
        Only the opencv backend with ``refine`` tracks; otherwise every id is returned as not
        found."""
        ids = sorted(int(i) for i in predicted)
        if self.backend != "opencv" or not self.refine or not ids:
            return [], ids
        gray = _frame_gray(image, camera)
        start = np.stack([np.asarray(predicted[i], dtype=np.float64).reshape(4, 2) for i in ids])
        c, c_ideal, ok = refine_corners(gray, start, family_info(self.family).width_at_border, camera,
                                        with_ok=True)
        out, missed = [], []
        for n, tag_id in enumerate(ids):
            corners = c[n] if c_ideal is None else c_ideal[n]
            if not (ok[n] and np.all(np.isfinite(corners)) and np.all(np.isfinite(c[n]))
                    and (c[n] >= 0).all() and (c[n][:, 0] <= gray.shape[1] - 1).all()
                    and (c[n][:, 1] <= gray.shape[0] - 1).all()):   # refined past the image's border
                missed.append(tag_id)
                continue
            quality, hamming = self._sampler.measure(gray, c[n], tag_id)
            if quality <= 0.0 or hamming > self.max_hamming:
                missed.append(tag_id)
                continue
            out.append(Detection(tag_id, np.asarray(corners, dtype=np.float64), quality, int(hamming)))
        return out, missed

    def _detect_opencv(self, gray: np.ndarray, camera: Camera | None, full=None, offset=(0, 0), camera_full=None,
                       refine: bool = True):
        """``gray`` may be a crop of ``full`` at ``offset``: corners come back in full-image pixels
        (``refine`` False: unrefined, for the caller to refine on the full image)."""
        if full is not None:
            # OpenCV's smallest marker is a fraction of the image's larger side: keep it the
            # full frame's in pixels, or a small crop searches every speck of texture (a
            # 150 px crop took as long as the whole 856x480 frame, 2.9 ms; scaled, 0.3 ms).
            self._params.minMarkerPerimeterRate = self._min_perimeter_rate * max(full.shape) / max(gray.shape)
            self._aruco.setDetectorParameters(self._params)
            try:
                corners, ids, _ = self._aruco.detectMarkers(gray)
            finally:
                self._params.minMarkerPerimeterRate = self._min_perimeter_rate
                self._aruco.setDetectorParameters(self._params)
        else:
            corners, ids, _ = self._aruco.detectMarkers(gray)
        if ids is None or len(ids) == 0:
            return []
        c = np.stack([np.asarray(k, dtype=np.float64).reshape(4, 2) for k in corners])[:, np.argsort(self._order)]
        if full is not None:
            c = c + np.asarray(offset, dtype=np.float64)
            gray, camera = full, camera_full
        ideal = [None] * len(c)
        if self.refine and refine:
            c, c_ideal = refine_corners(gray, c, family_info(self.family).width_at_border, camera)
            if c_ideal is not None:
                ideal = list(c_ideal)
        return [(int(i), k, None, kk) for k, kk, i in zip(c, ideal, ids.ravel())]

    def _detect_apriltag3(self, gray: np.ndarray, offset=(0, 0)):
        res = []
        for d in self._at.detect(gray):
            c = np.asarray(d.corners, dtype=np.float64).reshape(4, 2) + np.asarray(offset, dtype=np.float64)
            # The reference library puts pixel centres at half-integers; ours are integers.
            res.append((int(d.tag_id), c[np.argsort(self._order)] - APRILTAG3_PIXEL_OFFSET, int(d.hamming), None))
        return res

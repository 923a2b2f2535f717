"""Camera model: pinhole intrinsics K plus lens distortion (paper eq. [12a], [14a]).
The calibration files are read by :mod:`estimator.camera_files`; :mod:`estimator.camera`
holds both.

The filter works on *ideal pinhole pixels* (same K, no distortion): detected corners are
undistorted once with :meth:`Camera.undistort` and then the paper's model is exact.

Distortion models (OpenCV's definitions):
- ``"radtan"``: radial-tangential with OpenCV's rational terms, coefficients
  (k1, k2, p1, p2[, k3[, k4, k5, k6]]); OpenCV's 12 / 14 coefficient vectors add thin-prism
  (s1..s4) and tilt (taux, tauy) terms, accepted when those are zero, refused otherwise;
- ``"fisheye"``: equidistant (OpenCV fisheye = Kannala-Brandt with 4 terms), (k1, k2, k3, k4);
- ``"none"``: ideal pinhole.

A model is only invertible where its radial map r -> r_d increases: past that radius two
angles give the same pixel. :meth:`Camera.undistort` returns NaN for pixels outside that
field (and for pixels its iteration cannot invert to 1e-3 px) instead of a wrong point;
``np.isfinite`` is the mask.

The image size may be unknown (``width = height = None``, a calibration file without it):
the stream's first frame gives it through :meth:`Camera.for_frame`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from estimator.linalg import pair

DISTORTION_MODELS = ("none", "radtan", "fisheye")


# Plausible intrinsics: a focal length outside [0.04, 50] x the larger image side is a field
# of view beyond ~170 degrees or below ~1 degree, i.e. a unit mistake, not a camera.
MAX_IMAGE_SIDE = 16384
FOCAL_PER_SIDE = (0.04, 50.0)
#: A distortion coefficient beyond this is not a lens (OpenCV's rational model stays within tens)
MAX_DISTORTION = 1000.0


@dataclass(frozen=True)
class Camera:
    """Intrinsics ``K`` (3x3), distortion ``dist`` and image size in pixels (None: unknown
    until the first frame, see :meth:`for_frame`)."""

    K: np.ndarray
    width: int | None
    height: int | None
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
        if d.size and np.max(np.abs(d)) > MAX_DISTORTION:
            i = int(np.argmax(np.abs(d)))
            raise ValueError(f"camera {self.name!r}: distortion coefficient {i} = {d[i]:.6g} is out of range; expected "
                             f"each in [-{MAX_DISTORTION:g}, {MAX_DISTORTION:g}] (a lens model, not a calibration that diverged)")
        if self.model == "radtan":
            if d.size not in (4, 5, 8, 12, 14):
                raise ValueError(f"camera {self.name!r}: radtan needs 4, 5, 8, 12 or 14 coefficients "
                                 f"(k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [taux tauy]]]]), got {d.size}")
            extra = d[8:]
            if np.any(extra != 0):
                names = ("s1", "s2", "s3", "s4", "taux", "tauy")
                bad = ", ".join(f"{n} = {v:g}" for n, v in zip(names, extra) if v != 0)
                raise ValueError(f"camera {self.name!r}: thin-prism / tilted-sensor distortion terms are not "
                                 f"supported ({bad}); recalibrate without CALIB_THIN_PRISM_MODEL / CALIB_TILTED_MODEL")
            d = np.concatenate([d[:8], np.zeros(8 - min(d.size, 8))])
        elif self.model == "fisheye":
            if d.size != 4:
                raise ValueError(f"camera {self.name!r}: fisheye needs 4 coefficients (k1 k2 k3 k4), got {d.size}")
        else:
            if d.size and np.any(d != 0):
                raise ValueError(f"camera {self.name!r}: model 'none' takes no distortion coefficients")
            d = np.zeros(0)
        if (self.width is None) != (self.height is None):
            raise ValueError(f"camera {self.name!r}: give both image sides or neither, got {self.width}x{self.height}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", d)
        if self.width is None:
            return
        if not (0 < int(self.width) <= MAX_IMAGE_SIDE and 0 < int(self.height) <= MAX_IMAGE_SIDE):
            raise ValueError(f"camera {self.name!r}: image size {self.width}x{self.height} is out of range; "
                             f"expected each side in [1, {MAX_IMAGE_SIDE}] pixels")
        side = max(int(self.width), int(self.height))
        for name, f in (("fx", K[0, 0]), ("fy", K[1, 1])):  # field of view between ~1 and ~175 degrees
            if not FOCAL_PER_SIDE[0] * side <= f <= FOCAL_PER_SIDE[1] * side:
                raise ValueError(f"camera {self.name!r}: focal length {name} = {f:.6g} px is out of range for a "
                                 f"{self.width}x{self.height} image; expected [{FOCAL_PER_SIDE[0] * side:g}, "
                                 f"{FOCAL_PER_SIDE[1] * side:g}] px")
        for name, c, n in (("cx", K[0, 2], int(self.width)), ("cy", K[1, 2], int(self.height))):
            if not -0.5 * n <= c <= 1.5 * n:
                raise ValueError(f"camera {self.name!r}: principal point {name} = {c:.6g} px is out of range; "
                                 f"expected [{-0.5 * n:g}, {1.5 * n:g}] px (near the image)")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    # ---------------------------------------------------------------- image size
    @property
    def size_known(self) -> bool:
        return self.width is not None

    def for_frame(self, width: int, height: int) -> "Camera":
        """This camera for frames of ``width`` x ``height``: itself when the sizes agree, a copy
        with that size when the calibration gave none; ValueError when they disagree (a
        calibration made at another resolution would project every tag wrong)."""
        if self.size_known:
            if (self.width, self.height) != (int(width), int(height)):
                raise ValueError(f"camera {self.name!r}: frames are {int(width)}x{int(height)} but the calibration "
                                 f"is for {self.width}x{self.height}; calibrate at the stream's resolution")
            return self
        return Camera(K=self.K, width=int(width), height=int(height), dist=self.dist, model=self.model, name=self.name)

    # ---------------------------------------------------------------- projection
    @property
    def has_distortion(self) -> bool:
        cached = self.__dict__.get("_has_dist")
        if cached is None:
            cached = self.model != "none" and bool(np.any(self.dist != 0))
            object.__setattr__(self, "_has_dist", cached)
        return cached

    @property
    def dist_floats(self) -> tuple:
        """``dist`` as a tuple of Python floats (unpacked per call on the hot paths)."""
        cached = self.__dict__.get("_dist_floats")
        if cached is None:
            cached = tuple(float(v) for v in self.dist)
            object.__setattr__(self, "_dist_floats", cached)
        return cached

    @property
    def max_distorted_radius(self) -> float:
        """Largest distorted normalised radius the model inverts uniquely (inf: everywhere);
        for fisheye the angle is also kept below 90 degrees (in front of the camera)."""
        cached = self.__dict__.get("_rd_max")
        if cached is None:
            cached = _max_distorted_radius(self)
            object.__setattr__(self, "_rd_max", cached)
        return cached

    def project_ideal(self, p_c) -> np.ndarray:
        """Camera-frame points (..., 3) -> ideal pinhole pixels (..., 2): D_p K z / Z."""
        p = np.asarray(p_c, dtype=float)
        return self._pixels(pair(p[..., 0] / p[..., 2], p[..., 1] / p[..., 2]))

    def _normalized(self, uv) -> np.ndarray:
        """Pixels (..., 2) -> normalised image coordinates: K^-1 (skew included)."""
        K = self.K
        y = (uv[..., 1] - K[1, 2]) / K[1, 1]
        return pair((uv[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0], y)

    def _pixels(self, xn) -> np.ndarray:
        """Normalised image coordinates (..., 2) -> pixels: K."""
        K = self.K
        x, y = xn[..., 0], xn[..., 1]
        return pair(K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2])

    def distort_normalized(self, xn) -> np.ndarray:
        """Normalised image coordinates (..., 2) -> distorted normalised coordinates."""
        xn = np.asarray(xn, dtype=float)
        if not self.has_distortion:
            return xn
        x, y = xn[..., 0], xn[..., 1]
        if self.model == "radtan":
            k1, k2, p1, p2, k3, k4, k5, k6 = self.dist_floats
            r2 = x * x + y * y
            radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
            xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            return pair(xd, yd)
        k1, k2, k3, k4 = self.dist
        r = np.hypot(x, y)
        th = np.arctan(r)
        th2 = th * th
        thd = th * (1 + th2 * (k1 + th2 * (k2 + th2 * (k3 + th2 * k4))))
        scale = np.where(r > 1e-12, thd / np.where(r > 1e-12, r, 1.0), 1.0)
        return pair(x * scale, y * scale)

    def project(self, p_c) -> np.ndarray:
        """Camera-frame points (..., 3) -> distorted pixels (..., 2), what the sensor sees."""
        p = np.asarray(p_c, dtype=float)
        return self._pixels(self.distort_normalized(pair(p[..., 0] / p[..., 2], p[..., 1] / p[..., 2])))

    def distort(self, uv) -> np.ndarray:
        """Ideal pinhole pixels (..., 2) -> distorted pixels (same K): where a point of the
        undistorted image is in the sensor's image (the inverse of :meth:`undistort`)."""
        return self._pixels(self.distort_normalized(self._normalized(np.asarray(uv, dtype=float))))

    def undistort(self, uv) -> np.ndarray:
        """Distorted pixels (..., 2) -> ideal pinhole pixels (same K); NaN for pixels outside
        the model's valid field (module doc), so ``np.isfinite(out).all(-1)`` is the mask."""
        uv = np.asarray(uv, dtype=float)
        if not self.has_distortion:
            return uv.copy()
        K = self.K
        xdn = self._normalized(uv)
        xd, yd = xdn[..., 0], xdn[..., 1]
        rd = np.hypot(xd, yd)
        if self.model == "fisheye":
            xn = _undistort_fisheye(self.dist, xdn, rd, self.max_distorted_radius)
        else:
            xn = _undistort_radtan(self, xdn)
            # Inside the invertible field only: past it the iteration converges to the fold.
            r = np.hypot(xn[..., 0], xn[..., 1])
            r_max = self.__dict__.get("_r_max")
            xn[r > (_radtan_r_max(self) if r_max is None else r_max)] = np.nan
        # Accept only what maps back onto the input (1e-3 px): never a wrong point.
        back = self.distort_normalized(xn)
        err = np.hypot(back[..., 0] - xd, back[..., 1] - yd) * max(K[0, 0], K[1, 1])
        xn[~(err < 1e-3)] = np.nan
        return self._pixels(xn)

    def in_image(self, uv, margin: float = 0.0) -> np.ndarray:
        """Boolean mask (...,) of pixels inside the image, ``margin`` pixels from the border."""
        if self.width is None or self.height is None:
            raise ValueError(f"camera {self.name!r}: in_image needs the image size (Camera.for_frame gives it)")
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


# ============================================================================ valid field
_R_SCAN = np.linspace(0.0, 20.0, 20001)        # normalised radius up to ~87 deg off-axis
_TH_SCAN = np.linspace(0.0, np.pi / 2, 20001)


def _radtan_radial(dist, r):
    k1, k2, p1, p2, k3, k4, k5, k6 = dist
    r2 = r * r
    return r * (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))


def _radtan_r_max(cam: "Camera") -> float:
    """Undistorted radius where r * radial(r) stops increasing (the fold), or the scan's end."""
    rd = _radtan_radial(cam.dist, _R_SCAN)
    bad = np.flatnonzero((np.diff(rd) <= 0) | ~np.isfinite(rd[1:]))
    r_max = float(_R_SCAN[bad[0]]) if bad.size else float(_R_SCAN[-1])
    object.__setattr__(cam, "_r_max", r_max)
    return r_max


def _fisheye_theta_d(dist, th):
    k1, k2, k3, k4 = dist
    t2 = th * th
    return th * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))


def _max_distorted_radius(cam: "Camera") -> float:
    if not cam.has_distortion:
        return float("inf")
    if cam.model == "fisheye":
        td = _fisheye_theta_d(cam.dist, _TH_SCAN[:-1])    # theta < 90 deg: in front of the camera
        bad = np.flatnonzero(np.diff(td) <= 0)
        return float(td[bad[0]] if bad.size else td[-1])
    return float(_radtan_radial(cam.dist, np.array([_radtan_r_max(cam)]))[0])


def _undistort_fisheye(dist, xdn, rd, rd_max):
    """Equidistant inverse: solve theta_d(theta) = r_d by Newton on the increasing branch
    (cv2.fisheye.undistortPoints has no such guard and folds back past it)."""
    ok = rd <= rd_max
    th = np.where(ok, np.minimum(rd, np.pi / 2 - 1e-6), 0.0)
    k1, k2, k3, k4 = dist
    for _ in range(30):
        t2 = th * th
        f = _fisheye_theta_d(dist, th) - rd
        df = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
        th = np.clip(th - f / np.where(np.abs(df) > 1e-12, df, 1e-12), 0.0, np.pi / 2 - 1e-9)
    scale = np.where(rd > 1e-12, np.tan(th) / np.where(rd > 1e-12, rd, 1.0), 1.0)
    xn = xdn * scale[..., None]
    xn[~ok] = np.nan
    return xn


def _radtan_and_jacobian(dist, x, y):
    """The radtan model at normalised (x, y) (1-D arrays): distorted (xd, yd) and the entries
    of its Jacobian d(xd, yd)/d(x, y), which is symmetric: (jxx, jxy, jyy)."""
    k1, k2, p1, p2, k3, k4, k5, k6 = dist
    r2 = x * x + y * y
    num = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    den = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
    radial = num / den
    # d radial / d r2 (quotient rule), and d r2 / dx = 2 x, d r2 / dy = 2 y
    drad = ((k1 + r2 * (2 * k2 + 3 * k3 * r2)) - radial * (k4 + r2 * (2 * k5 + 3 * k6 * r2))) / den
    xy = x * y
    xd = x * radial + 2 * p1 * xy + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * xy
    jxx = radial + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x
    jxy = 2 * xy * drad + 2 * p1 * x + 2 * p2 * y
    jyy = radial + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x
    return xd, yd, jxx, jxy, jyy


def _undistort_radtan(cam: "Camera", xdn):
    """OpenCV's fixed-point start, then Newton steps on the full model (analytic Jacobian,
    all points at once) until no point moves by more than 1e-15 (at most 4 steps)."""
    import cv2

    flat = xdn.reshape(-1, 1, 2).astype(np.float64)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)
    start = cv2.undistortPoints(flat, np.eye(3), cam.dist, None, None, np.eye(3), crit).reshape(-1, 2)
    target = xdn.reshape(-1, 2)
    tx, ty = target[:, 0], target[:, 1]
    x, y = start[:, 0].copy(), start[:, 1].copy()
    dist = cam.dist_floats
    for _ in range(4):
        xd, yd, jxx, jxy, jyy = _radtan_and_jacobian(dist, x, y)
        fx, fy = xd - tx, yd - ty
        det = jxx * jyy - jxy * jxy
        good = np.abs(det) > 1e-12
        det = np.where(good, det, 1.0)
        dx = np.where(good, (jyy * fx - jxy * fy) / det, 0.0)
        dy = np.where(good, (jxx * fy - jxy * fx) / det, 0.0)
        x -= dx
        y -= dy
        if not ((np.abs(dx) > 1e-15) | (np.abs(dy) > 1e-15)).any():   # NaN counts as settled
            break
    return pair(x, y).reshape(xdn.shape)


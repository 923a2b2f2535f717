"""Camera model: pinhole intrinsics K plus lens distortion (paper eq. [12a], [14a]).

The filter works on *ideal pinhole pixels* (same K, no distortion): detected corners are
undistorted once with :meth:`Camera.undistort` and then the paper's model is exact.

Distortion models (OpenCV's definitions):
- ``"radtan"``: radial-tangential, coefficients (k1, k2, p1, p2[, k3]);
- ``"fisheye"``: equidistant, coefficients (k1, k2, k3, k4);
- ``"none"``: ideal pinhole.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

DISTORTION_MODELS = ("none", "radtan", "fisheye")


@dataclass(frozen=True)
class Camera:
    """Intrinsics ``K`` (3x3), distortion ``dist`` and image size in pixels."""

    K: np.ndarray
    width: int
    height: int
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
        if self.model == "radtan":
            if d.size not in (4, 5, 8):
                raise ValueError(f"camera {self.name!r}: radtan needs 4, 5 or 8 coefficients (k1 k2 p1 p2 [k3 [k4 k5 k6]]), got {d.size}")
            d = np.concatenate([d, np.zeros(8 - d.size)])
        elif self.model == "fisheye":
            if d.size != 4:
                raise ValueError(f"camera {self.name!r}: fisheye needs 4 coefficients (k1 k2 k3 k4), got {d.size}")
        else:
            if d.size and np.any(d != 0):
                raise ValueError(f"camera {self.name!r}: model 'none' takes no distortion coefficients")
            d = np.zeros(0)
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"camera {self.name!r}: image size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", d)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    # ---------------------------------------------------------------- projection
    @property
    def has_distortion(self) -> bool:
        return self.model != "none" and bool(np.any(self.dist != 0))

    def project_ideal(self, p_c) -> np.ndarray:
        """Camera-frame points (..., 3) -> ideal pinhole pixels (..., 2): D_p K z / Z."""
        p = np.asarray(p_c, dtype=float)
        x = p[..., 0] / p[..., 2]
        y = p[..., 1] / p[..., 2]
        K = self.K
        return np.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]], axis=-1)

    def distort_normalized(self, xn) -> np.ndarray:
        """Normalised image coordinates (..., 2) -> distorted normalised coordinates."""
        xn = np.asarray(xn, dtype=float)
        if not self.has_distortion:
            return xn
        x, y = xn[..., 0], xn[..., 1]
        if self.model == "radtan":
            k1, k2, p1, p2, k3, k4, k5, k6 = self.dist
            r2 = x * x + y * y
            radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
            xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            return np.stack([xd, yd], axis=-1)
        k1, k2, k3, k4 = self.dist
        r = np.hypot(x, y)
        th = np.arctan(r)
        th2 = th * th
        thd = th * (1 + th2 * (k1 + th2 * (k2 + th2 * (k3 + th2 * k4))))
        scale = np.where(r > 1e-12, thd / np.where(r > 1e-12, r, 1.0), 1.0)
        return np.stack([x * scale, y * scale], axis=-1)

    def project(self, p_c) -> np.ndarray:
        """Camera-frame points (..., 3) -> distorted pixels (..., 2), what the sensor sees."""
        p = np.asarray(p_c, dtype=float)
        xn = np.stack([p[..., 0] / p[..., 2], p[..., 1] / p[..., 2]], axis=-1)
        xd = self.distort_normalized(xn)
        K = self.K
        return np.stack([K[0, 0] * xd[..., 0] + K[0, 1] * xd[..., 1] + K[0, 2],
                         K[1, 1] * xd[..., 1] + K[1, 2]], axis=-1)

    def undistort(self, uv) -> np.ndarray:
        """Distorted pixels (..., 2) -> ideal pinhole pixels (same K), via OpenCV."""
        uv = np.asarray(uv, dtype=float)
        if not self.has_distortion:
            return uv.copy()
        import cv2

        pts = uv.reshape(-1, 1, 2).astype(np.float64)
        if self.model == "fisheye":
            out = cv2.fisheye.undistortPoints(pts, self.K, self.dist, P=self.K)
        else:
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
            out = cv2.undistortPointsIter(pts, self.K, self.dist, None, self.K, crit)
        return out.reshape(uv.shape)

    def in_image(self, uv, margin: float = 0.0) -> np.ndarray:
        """Boolean mask (...,) of pixels inside the image, ``margin`` pixels from the border."""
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

"""Synthetic camera frames of a tag scene, for the fake vehicle and the detector tests.

A camera at ``T_ci = T_cv T_vi`` sees tag j at ``T_ct = T_ci T_it``. A planar tag maps to
ideal pinhole pixels by the exact homography ``H = K [r1 r2 t]`` (paper eqs. [10]-[12]
restricted to the tag plane z = 0), so each tag's reference bitmap (estimator.tagfamily,
bit-for-bit the AprilTag reference image incl. its white ring) is warped by H into its
bounding box only. Lens distortion is applied afterwards by one precomputed ``cv2.remap``
from the ideal canvas to the distorted image (maps from ``Camera.undistort``), so a detected
corner undistorted once with the same camera lands on ``Camera.project_ideal`` of P_n.

Anti-aliasing: each tag keeps a power-of-two pyramid of exact bitmaps (k pixels per cell);
the level with k <= projected pixels per cell is sampled bilinearly, so edges are ramps of
1-2 px centred on the true edge (an unbiased edge, like a real lens' blur) without the
aliasing of minifying a large texture.

Pixel convention (OpenCV's, and Camera's): integer coordinates are pixel centres.

Camera realism (:meth:`Renderer.render_at`, off unless asked for; :meth:`Renderer.render` is
the global-shutter, zero-exposure camera): the scene is rendered from a pose *function of
time*. Each canvas pixel gets its time ``t + (row - (H-1)/2) * line_time + o``: ``row`` the
sensor row it lands on after distortion (a rolling shutter reads the rows one after the other;
the frame's time is the middle row's, so the shutter bends the image without delaying it), and
``o`` the offset of one of ``subframes`` sub-exposures spread evenly over ``exposure`` (centred
on the row's time); the frame is their average (motion blur from the true motion, not a
kernel). The pose is sampled at key times at most 1 ms apart over the span these times cover,
and each tag's inverse homography is interpolated linearly between keys per pixel (exact to
well below 1e-3 px at flight speeds). ``gain`` scales signal and sensor noise together, then
the sensor clips at 0 and 255.

Simplifications: the background is a fixed texture in image space (it does not move with
the camera); tags crossing the near plane or seen from behind are not drawn.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from estimator.camera import Camera
from estimator.tagfamily import bitmap_width, family_info, tag_bitmap
from estimator.tagmap import Tag, TagMap, tag_corners

NEAR_M = 0.05          # tags with any bitmap corner closer than this (camera z) are skipped
MAX_CELL_PX = 64       # finest pyramid level: pixels per cell
KEY_DT_S = 1e-3        # render_at: pose key times at most this far apart


def _texture_level(t, quad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mip level of tag ``t``'s texture for its image quad (4, 2), and A: texel (u, v, 1)
    -> tag plane (X, Y, 1). Texel centres at integers: texel u spans X in [u, u+1) * w/n - w/2,
    row 0 at the top (+Y)."""
    h = 0.5 * t.width
    edge = np.linalg.norm(np.roll(quad, -1, axis=0) - quad, axis=1).max()
    cell_px = edge / t.pyramid[0].shape[0]
    level = int(np.clip(np.floor(np.log2(max(cell_px, 1.0))), 0, len(t.pyramid) - 1))
    tex = t.pyramid[level]
    s = t.width / tex.shape[0]
    return tex, np.array([[s, 0, 0.5 * s - h], [0, -s, h - 0.5 * s], [0, 0, 1]])


@dataclass(frozen=True)
class CameraRealism:
    """What a real camera adds to the rendered frames and their stream (all off by default).

    ``bitrate_kbit_s``: the H.264 encoder's bitrate cap (None: the streamer's default rate
    control); ``keyframe_s``: seconds between IDR frames (None: one a second); ``intra_refresh``:
    no IDR after the first, a column of intra blocks sweeping the picture once per ``keyframe_s``
    instead, with a recovery point SEI where each sweep starts (x264's intra refresh, as many
    drone and FPV encoders send); ``line_time_us``: rolling-shutter row period (0: global shutter);
    ``exposure_ms`` and ``subframes``: the exposure averaged over that many sub-exposures
    (motion blur; ``subframes`` 1: none); ``gain_curve``: ``((t, gain), ...)`` sorted by flight
    time t (s), gain interpolated linearly between them and held outside (empty: gain 1).
    """

    bitrate_kbit_s: float | None = None
    keyframe_s: float | None = None
    intra_refresh: bool = False
    line_time_us: float = 0.0
    exposure_ms: float = 0.0
    subframes: int = 1
    gain_curve: tuple = ()

    def __post_init__(self):
        def num(name, v):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                raise ValueError(f"camera_realism.{name}: expected a finite number, got {v!r}")
            return float(v)

        if self.bitrate_kbit_s is not None and not 50 <= num("bitrate_kbit_s", self.bitrate_kbit_s) <= 100_000:
            raise ValueError(f"camera_realism.bitrate_kbit_s: expected 50..100000 kbit/s, got {self.bitrate_kbit_s!r}")
        if self.keyframe_s is not None and not 0.03 <= num("keyframe_s", self.keyframe_s) <= 60:
            raise ValueError(f"camera_realism.keyframe_s: expected 0.03..60 s between key frames, got {self.keyframe_s!r}")
        if not isinstance(self.intra_refresh, bool):
            raise ValueError(f"camera_realism.intra_refresh: expected true or false, got {self.intra_refresh!r}")
        if not 0 <= num("line_time_us", self.line_time_us) <= 1000:
            raise ValueError(f"camera_realism.line_time_us: expected 0..1000 us per row, got {self.line_time_us!r}")
        if not 0 <= num("exposure_ms", self.exposure_ms) <= 100:
            raise ValueError(f"camera_realism.exposure_ms: expected 0..100 ms, got {self.exposure_ms!r}")
        if isinstance(self.subframes, bool) or not isinstance(self.subframes, int) or not 1 <= self.subframes <= 64:
            raise ValueError(f"camera_realism.subframes: expected an integer 1..64, got {self.subframes!r}")
        try:
            curve = tuple((float(t), float(g)) for t, g in self.gain_curve)
        except (TypeError, ValueError):
            raise ValueError(f"camera_realism.gain_curve: expected a list of [t_s, gain] pairs, "
                             f"got {self.gain_curve!r}") from None
        ts = [t for t, _ in curve]
        if not all(np.isfinite(t) and np.isfinite(g) and 0 < g <= 16 for t, g in curve) or ts != sorted(set(ts)):
            raise ValueError(f"camera_realism.gain_curve: expected [t_s, gain] pairs with increasing t and "
                             f"0 < gain <= 16, got {self.gain_curve!r}")
        object.__setattr__(self, "gain_curve", curve)

    @classmethod
    def from_table(cls, table: dict) -> "CameraRealism":
        """From a scenario's ``[camera_realism]`` table (ValueError names the key)."""
        known = {f for f in cls.__dataclass_fields__}
        unknown = sorted(set(table) - known)
        if unknown:
            raise ValueError(f"camera_realism.{unknown[0]}: unknown key (expected {', '.join(sorted(known))})")
        return cls(**table)

    @property
    def renders(self) -> bool:
        """True when frames need :meth:`Renderer.render_at` (a shutter, exposure or gain effect)."""
        return self.line_time_us > 0 or self.subframes > 1 or bool(self.gain_curve)

    def gain_at(self, t: float) -> float:
        if not self.gain_curve:
            return 1.0
        ts, gs = zip(*self.gain_curve)
        return float(np.interp(t, ts, gs))

    def render(self, renderer: "Renderer", pose_at, t: float, noise_sigma: float | None = None) -> np.ndarray:
        """One frame at flight time ``t`` with these effects (``pose_at(t) -> T_vi``)."""
        return renderer.render_at(pose_at, t, line_time_s=self.line_time_us * 1e-6,
                                  exposure_s=self.exposure_ms * 1e-3, subframes=self.subframes,
                                  gain=self.gain_at(t), noise_sigma=noise_sigma)


@dataclass(frozen=True)
class _SceneTag:
    tag_id: int
    size: float
    T_it: np.ndarray
    pyramid: tuple      # pyramid[L]: bitmap with 2**L pixels per cell
    width: float        # edge of the whole bitmap (m)


def _as_pose(T, what: str) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{what}: expected a finite (4, 4) transform, got shape {T.shape}")
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(R) - 1) > 1e-6 or np.any(T[3] != [0, 0, 0, 1]):
        raise ValueError(f"{what}: not a rigid transform (rotation block not orthonormal or bad last row)")
    return T


def image_size(camera: Camera) -> tuple[int, int]:
    """(width, height) of a camera that renders frames: a calibration without an image size cannot."""
    if camera.width is None or camera.height is None:
        raise ValueError(f"camera {camera.name!r}: no image size (width, height); a rendered camera needs one")
    return int(camera.width), int(camera.height)


def _background(kind, height: int, width: int, rng: np.random.Generator) -> np.ndarray:
    if isinstance(kind, np.ndarray):
        bg = np.asarray(kind)
        if bg.shape != (height, width) or bg.dtype != np.uint8:
            raise ValueError(f"background image must be uint8 of shape {(height, width)}, got {bg.dtype} {bg.shape}")
        return bg.copy()
    if kind == "flat":
        return np.full((height, width), 128, np.uint8)
    if kind != "texture":
        raise ValueError(f"background must be 'texture', 'flat' or a uint8 image, got {kind!r}")
    # A wall-like texture: band-limited noise at a few scales, mid-grey, low contrast so that it
    # does not form tag-like quads.
    acc = np.zeros((height, width), np.float32)
    for sigma, weight in ((40.0, 1.0), (10.0, 0.6), (2.5, 0.35), (0.8, 0.2)):
        n = cv2.GaussianBlur(rng.standard_normal((height, width), dtype=np.float32), (0, 0), sigma)
        acc += weight * n / (n.std() + 1e-9)
    out = 125.0 + 25.0 * acc / (acc.std() + 1e-9)
    return np.clip(out, 50, 200).astype(np.uint8)


class Renderer:
    """Render what a camera at ``T_cv T_vi`` sees of a tag scene (see module doc).

    ``tags``: a TagMap, a list of Tag, or a list of ``(tag_id, size, T_it)`` with the TRUE tag
    poses (4, 4) (tag -> map). ``black``/``white`` are the printed ink and paper intensities
    at exposure 1. ``blur`` is the lens' Gaussian sigma (px); ``noise_sigma`` the sensor noise
    (grey levels, Gaussian).
    """

    def __init__(self, camera: Camera, tags, family: str = "tag36h11", T_cv=None, seed: int = 0,
                 background="texture", noise_sigma: float = 0.0, blur: float = 0.0,
                 black: int = 25, white: int = 225):
        if not isinstance(camera, Camera):
            raise TypeError(f"camera must be an estimator.camera.Camera, got {type(camera).__name__}")
        self.camera = camera
        self.size = image_size(camera)
        if isinstance(tags, TagMap):
            family = tags.family
            tags = list(tags.tags.values())
        family_info(family)
        self.family = family
        self.T_cv = np.eye(4) if T_cv is None else _as_pose(T_cv, "T_cv")
        self.noise_sigma = float(noise_sigma)
        self.blur = float(blur)
        if self.noise_sigma < 0 or self.blur < 0:
            raise ValueError("noise_sigma and blur must be >= 0")
        if not (0 <= black < white <= 255):
            raise ValueError(f"need 0 <= black < white <= 255, got black={black}, white={white}")
        self._rng = np.random.default_rng(seed)
        # The bitmaps are drawn in the "ink" grey levels directly: 0 -> black, 255 -> white.
        lut = np.where(np.arange(256) > 127, white, black).astype(np.uint8)
        self.tags: list[_SceneTag] = []
        seen = set()
        for k, t in enumerate(tags):
            if isinstance(t, Tag):
                tag_id, size, T_it = t.id, t.size, t.T_it
            else:
                try:
                    tag_id, size, T_it = t
                except (TypeError, ValueError):
                    raise ValueError(f"tags[{k}]: expected a Tag or (tag_id, size, T_it), got {t!r}") from None
            if int(tag_id) in seen:
                raise ValueError(f"tags[{k}]: tag id {tag_id} appears twice in the scene")
            seen.add(int(tag_id))
            if not (np.isfinite(size) and size > 0):
                raise ValueError(f"tag {tag_id}: size must be a positive length (m), got {size}")
            cells = lut[tag_bitmap(family, int(tag_id))]
            pyramid = []
            L = 0
            while 2 ** L <= MAX_CELL_PX:
                pyramid.append(np.kron(cells, np.ones((2 ** L, 2 ** L), np.uint8)) if L else cells)
                L += 1
            self.tags.append(_SceneTag(int(tag_id), float(size), _as_pose(T_it, f"tag {tag_id}: T_it"),
                                       tuple(pyramid), bitmap_width(family, size)))
        self._setup_canvas()
        self.background = _background(background, self._canvas_h, self._canvas_w, self._rng)

    # ------------------------------------------------------------------ geometry
    def _setup_canvas(self) -> None:
        cam = self.camera
        W, H = self.size
        if not cam.has_distortion:
            self._offset = np.zeros(2)
            self._canvas_w, self._canvas_h = W, H
            self._maps = None
            return
        # Each distorted output pixel samples the ideal canvas at undistort(pixel).
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        ideal = cam.undistort(np.stack([u, v], axis=-1))
        if not np.all(np.isfinite(ideal)):
            raise ValueError(f"camera {cam.name!r}: distortion model not invertible over the image")
        lo = np.floor(ideal.reshape(-1, 2).min(axis=0)) - 2
        hi = np.ceil(ideal.reshape(-1, 2).max(axis=0)) + 2
        # Guard against extreme fisheye corners producing a huge canvas.
        lo = np.maximum(lo, [-2 * W, -2 * H])
        hi = np.minimum(hi, [3 * W, 3 * H])
        self._offset = lo
        self._canvas_w, self._canvas_h = int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1
        self._maps = cv2.convertMaps((ideal[..., 0] - lo[0]).astype(np.float32),
                                     (ideal[..., 1] - lo[1]).astype(np.float32), cv2.CV_16SC2)

    def T_ci(self, T_vi) -> np.ndarray:
        """Map -> camera: T_cv T_vi (4, 4)."""
        return self.T_cv @ _as_pose(T_vi, "T_vi")

    def project_corners(self, T_vi, ideal: bool = False) -> dict[int, np.ndarray]:
        """Exact pixels (4, 2) of P_n (convention order) of every tag in front of the camera:
        distorted (what the sensor sees) unless ``ideal``. Tags behind the camera are omitted;
        corners may lie outside the image (check with Camera.in_image)."""
        T_ci = self.T_ci(T_vi)
        out = {}
        for t in self.tags:
            T_ct = T_ci @ t.T_it
            p = tag_corners(t.size) @ T_ct[:3, :3].T + T_ct[:3, 3]
            if np.any(p[:, 2] < NEAR_M):
                continue
            out[t.tag_id] = self.camera.project_ideal(p) if ideal else self.camera.project(p)
        return out

    def _canvas_rows(self) -> np.ndarray:
        """Sensor row (float32) each canvas pixel lands on: (canvas_h, 1) without distortion,
        (canvas_h, canvas_w) with (rows beyond the sensor clipped to it)."""
        rows = getattr(self, "_rows", None)
        if rows is not None:
            return rows
        cam = self.camera
        if self._maps is None:
            rows = np.arange(self._canvas_h, dtype=np.float32)[:, None]
        else:
            u, v = np.meshgrid(np.arange(self._canvas_w, dtype=float) + self._offset[0],
                               np.arange(self._canvas_h, dtype=float) + self._offset[1])
            K = cam.K
            xn = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
            with np.errstate(all="ignore"):
                r = cam.project(xn)[..., 1]
            H = self.size[1]
            rows = np.clip(np.nan_to_num(r, nan=(H - 1) / 2), 0, H - 1).astype(np.float32)
        self._rows = rows
        return rows

    def render_at(self, pose_at, t: float, line_time_s: float = 0.0, exposure_s: float = 0.0, subframes: int = 1,
                  gain: float = 1.0, noise_sigma: float | None = None) -> np.ndarray:
        """One frame (H, W) uint8 at time ``t`` of a moving camera: ``pose_at(time) -> T_vi``.

        Rolling shutter (``line_time_s`` per row, the middle row at ``t``), ``subframes``
        sub-exposures over ``exposure_s`` averaged (motion blur), then lens blur, sensor noise
        (``noise_sigma``, default the constructor's) and ``gain`` on both, clipped to 0..255.
        See the module doc.
        """
        if not callable(pose_at):
            raise TypeError(f"pose_at must be a function of time returning T_vi, got {type(pose_at).__name__}")
        for name, v in (("t", t), ("line_time_s", line_time_s), ("exposure_s", exposure_s), ("gain", gain)):
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating)) or not np.isfinite(v):
                raise ValueError(f"render_at {name}: expected a finite number, got {v!r}")
        if line_time_s < 0 or exposure_s < 0 or gain <= 0:
            raise ValueError(f"render_at: need line_time_s >= 0, exposure_s >= 0, gain > 0 "
                             f"(got {line_time_s}, {exposure_s}, {gain})")
        if isinstance(subframes, bool) or not isinstance(subframes, (int, np.integer)) or subframes < 1:
            raise ValueError(f"render_at subframes: expected an integer >= 1, got {subframes!r}")
        H = self.size[1]
        rows = self._canvas_rows()
        row_dt = ((rows - np.float32((H - 1) / 2)) * np.float32(line_time_s)) if line_time_s > 0 else None
        offsets = ((np.arange(subframes) + 0.5) / subframes - 0.5) * exposure_s if subframes > 1 else np.zeros(1)
        half_span = (H - 1) / 2 * line_time_s
        lo, hi = -half_span + offsets[0], half_span + offsets[-1]
        n_keys = max(2, int(np.ceil((hi - lo) / KEY_DT_S)) + 1)
        key_dt = (hi - lo) / (n_keys - 1)
        T_ci = [self.T_ci(pose_at(t + lo + k * key_dt)) for k in range(n_keys)]
        key_dt = key_dt if key_dt > 0 else 1.0     # one instant: every pixel on key 0
        K = self.camera.K.copy()
        K[0, 2] -= self._offset[0]
        K[1, 2] -= self._offset[1]
        draws = []
        mid = n_keys // 2
        for tg in self.tags:
            Ms, ok = [], True
            for T in T_ci:
                T_ct = T @ tg.T_it
                R, p = T_ct[:3, :3], T_ct[:3, 3]
                h = 0.5 * tg.width
                corners = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]]) @ R.T + p
                if R[:, 2] @ p >= 0 or np.any(corners[:, 2] < NEAR_M):
                    ok = False
                    break
                Ms.append(K @ np.column_stack([R[:, 0], R[:, 1], p]))
            if ok:
                draws.append(((T_ci[mid] @ tg.T_it)[2, 3], tg, np.stack(Ms)))
        draws.sort(key=lambda d: -d[0])
        canvas = self.background.copy()
        # Every sub-exposure draws the tags into the same boxes (they span all key times), so
        # only the union box differs from the background and is averaged.
        boxes = [self._draw_tag_timed(canvas, tg, Hs, lo, key_dt, rows, row_dt, float(offsets[0]))
                 for _, tg, Hs in draws]
        boxes = [b for b in boxes if b is not None]
        if subframes > 1 and boxes:
            x0, y0 = min(b[0] for b in boxes), min(b[1] for b in boxes)
            x1, y1 = max(b[2] for b in boxes), max(b[3] for b in boxes)
            acc = canvas[y0:y1, x0:x1].astype(np.float32)
            for o in offsets[1:]:
                canvas[y0:y1, x0:x1] = self.background[y0:y1, x0:x1]
                for _, tg, Hs in draws:
                    self._draw_tag_timed(canvas, tg, Hs, lo, key_dt, rows, row_dt, float(o))
                acc += canvas[y0:y1, x0:x1]
            canvas[y0:y1, x0:x1] = np.rint(acc / np.float32(subframes)).astype(np.uint8)
        img = cv2.remap(canvas, self._maps[0], self._maps[1], cv2.INTER_LINEAR) if self._maps is not None else canvas
        if self.blur > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur)
        sigma = self.noise_sigma if noise_sigma is None else float(noise_sigma)
        if gain != 1.0 or sigma > 0:
            f = img.astype(np.float32)
            if sigma > 0:
                f += self._rng.standard_normal(f.shape, dtype=np.float32) * np.float32(sigma)
            if gain != 1.0:
                f *= np.float32(gain)
            img = np.clip(np.rint(f), 0, 255).astype(np.uint8)
        return img

    def _draw_tag_timed(self, canvas, t: _SceneTag, Hs, t_lo: float, key_dt: float, rows, row_dt, offset: float):
        """Draw one tag whose canvas homography ``Hs[k]`` (tag plane -> canvas) holds at key time
        ``t_lo + k key_dt``; each pixel samples the texture through the inverse homography at
        its own time (row time + ``offset``), interpolated between keys. Returns the box drawn
        into, (x0, y0, x1, y1), the same for every offset (None: off the canvas)."""
        h = 0.5 * t.width
        quads = np.einsum("kij,nj->kni", Hs, np.array([[-h, h, 1], [h, h, 1], [h, -h, 1], [-h, -h, 1]]))
        quads = quads[..., :2] / quads[..., 2:]
        tex, A = _texture_level(t, quads[len(quads) // 2])
        H_ch, H_cw = canvas.shape
        x0 = max(int(np.floor(quads[..., 0].min())) - 1, 0)
        y0 = max(int(np.floor(quads[..., 1].min())) - 1, 0)
        x1 = min(int(np.ceil(quads[..., 0].max())) + 2, H_cw)
        y1 = min(int(np.ceil(quads[..., 1].max())) + 2, H_ch)
        if x1 <= x0 or y1 <= y0:
            return None
        Minv = np.linalg.inv(Hs @ A).astype(np.float64)          # canvas pixel -> texel, per key
        # time of each ROI pixel, as a fractional key index
        if row_dt is None:
            kf = np.full((1, 1), (offset - t_lo) / key_dt, np.float32)
        else:
            rd = row_dt[y0:y1] if row_dt.shape[1] == 1 else row_dt[y0:y1, x0:x1]
            kf = (rd + np.float32(offset - t_lo)) / np.float32(key_dt)
        k = np.clip(np.floor(kf), 0, len(Minv) - 2).astype(np.intp)
        w = (kf - k).astype(np.float32)
        u = np.arange(x0, x1, dtype=np.float32)[None, :]
        v = np.arange(y0, y1, dtype=np.float32)[:, None]
        out = []
        for i in range(3):
            a = [Minv[k, i, j].astype(np.float32) + w * (Minv[k + 1, i, j] - Minv[k, i, j]).astype(np.float32)
                 for j in range(3)]
            out.append(a[0] * u + a[1] * v + a[2])
        shape = (y1 - y0, x1 - x0)
        mapx = np.broadcast_to(out[0] / out[2], shape).astype(np.float32)
        mapy = np.broadcast_to(out[1] / out[2], shape).astype(np.float32)
        roi = canvas[y0:y1, x0:x1]
        warped = roi.copy()
        cv2.remap(tex, mapx, mapy, cv2.INTER_LINEAR, dst=warped, borderMode=cv2.BORDER_TRANSPARENT)
        roi[...] = warped
        return x0, y0, x1, y1

    # ------------------------------------------------------------------ rendering
    def render(self, T_vi, exposure: float = 1.0, motion_blur=None, noise_sigma: float | None = None) -> np.ndarray:
        """One frame (H, W) uint8 of the scene seen from vehicle pose ``T_vi`` (map -> vehicle).

        ``exposure`` scales all intensities (saturating at 255); ``motion_blur`` is the image
        motion during the exposure as a pixel vector ``(dx, dy)`` (a line kernel);
        ``noise_sigma`` overrides the constructor's sensor noise for this frame.
        """
        T_ci = self.T_ci(T_vi)
        if not (np.isfinite(exposure) and exposure > 0):
            raise ValueError(f"exposure must be a positive number, got {exposure}")
        canvas = self.background.copy()
        K = self.camera.K.copy()
        K[0, 2] -= self._offset[0]
        K[1, 2] -= self._offset[1]
        draws = []
        for t in self.tags:
            T_ct = T_ci @ t.T_it
            R, p = T_ct[:3, :3], T_ct[:3, 3]
            if R[:, 2] @ p >= 0:        # seen from behind: the printed face points away
                continue
            h = 0.5 * t.width
            corners = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]]) @ R.T + p
            if np.any(corners[:, 2] < NEAR_M):
                continue
            draws.append((p[2], t, R, p))
        # Far tags first so that nearer ones occlude them.
        for _, t, R, p in sorted(draws, key=lambda d: -d[0]):
            self._draw_tag(canvas, t, R, p, K)
        if self._maps is not None:
            img = cv2.remap(canvas, self._maps[0], self._maps[1], cv2.INTER_LINEAR)
        else:
            img = canvas
        if self.blur > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur)
        if motion_blur is not None:
            img = self._motion_blur(img, motion_blur)
        sigma = self.noise_sigma if noise_sigma is None else float(noise_sigma)
        if exposure != 1.0 or sigma > 0:
            f = img.astype(np.float32)
            if exposure != 1.0:
                f *= np.float32(exposure)
            if sigma > 0:
                f += self._rng.standard_normal(f.shape, dtype=np.float32) * np.float32(sigma)
            img = np.clip(f, 0, 255).astype(np.uint8) if sigma > 0 else cv2.convertScaleAbs(img, alpha=exposure)
        return img

    def _draw_tag(self, canvas: np.ndarray, t: _SceneTag, R: np.ndarray, p: np.ndarray, K: np.ndarray) -> None:
        # H_img_from_tag maps tag-plane (X, Y, 1) to canvas pixels: K [r1 r2 t].
        H_tag = K @ np.column_stack([R[:, 0], R[:, 1], p])
        h = 0.5 * t.width
        quad = np.array([[-h, h, 1], [h, h, 1], [h, -h, 1], [-h, -h, 1]]) @ H_tag.T
        quad = quad[:, :2] / quad[:, 2:]
        tex, A = _texture_level(t, quad)
        H_ch, H_cw = canvas.shape
        x0 = max(int(np.floor(quad[:, 0].min())) - 1, 0)
        y0 = max(int(np.floor(quad[:, 1].min())) - 1, 0)
        x1 = min(int(np.ceil(quad[:, 0].max())) + 2, H_cw)
        y1 = min(int(np.ceil(quad[:, 1].max())) + 2, H_ch)
        if x1 <= x0 or y1 <= y0:
            return
        M = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], float) @ H_tag @ A
        roi = canvas[y0:y1, x0:x1]
        # BORDER_TRANSPARENT keeps the background where the bitmap does not reach.
        warped = roi.copy()
        cv2.warpPerspective(tex, M, (x1 - x0, y1 - y0), dst=warped, flags=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_TRANSPARENT)
        roi[...] = warped

    @staticmethod
    def _motion_blur(img: np.ndarray, motion) -> np.ndarray:
        dx, dy = (float(v) for v in np.asarray(motion, dtype=float).ravel()[:2])
        length = float(np.hypot(dx, dy))
        if not np.isfinite(length):
            raise ValueError(f"motion_blur must be a finite pixel vector (dx, dy), got {motion!r}")
        if length < 0.5:
            return img
        r = int(np.ceil(length / 2)) + 1
        kernel = np.zeros((2 * r + 1, 2 * r + 1), np.float32)
        steps = max(int(np.ceil(length * 4)), 2)
        for a in np.linspace(-0.5, 0.5, steps):
            x, y = r + a * dx, r + a * dy
            xi, yi = int(np.floor(x)), int(np.floor(y))
            fx, fy = x - xi, y - yi
            kernel[yi, xi] += (1 - fx) * (1 - fy)
            kernel[yi, xi + 1] += fx * (1 - fy)
            kernel[yi + 1, xi] += (1 - fx) * fy
            kernel[yi + 1, xi + 1] += fx * fy
        kernel /= kernel.sum()
        return cv2.filter2D(img, -1, kernel, borderType=cv2.BORDER_REPLICATE)

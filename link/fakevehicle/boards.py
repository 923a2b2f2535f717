"""Rendered calibration boards: Kalibr's aprilgrid (with its black corner squares) and a
chessboard, printed as a texture and seen by a camera with a known K and lens distortion.

Each sensor pixel is traced back exactly: ``Camera.undistort`` to the ideal pinhole pixel,
the inverse homography of the board plane to board metres, then the texture (pixel centres
at integers, OpenCV's convention), averaged over ``supersample``² sub-pixel rays (an
anti-aliased edge, centred on the true one). Used by tests/test_calibrate.py and
``tagnav calibrate``'s documentation run. ``blur`` is the lens' Gaussian (px): without it the
aprilgrid's corner squares touch the tags' black squares in a point, their outlines merge
and the detector misses most tags (a real lens parts them, as Kalibr's prints assume).
"""
from __future__ import annotations

import cv2
import numpy as np

from estimator.camera import Camera
from estimator.tagfamily import tag_bitmap
from link.fakevehicle.render import image_size

PAPER, INK = 225, 25


def aprilgrid_texture(board, px_per_cell: int = 8, margin_cells: int = 6):
    """The printed aprilgrid as Kalibr draws it (tests/test_aprilgrid.py): image (H, W) uint8
    and A (3, 3) mapping texture pixel (col, row, 1) to board metres (x right, y up; origin
    the lower-left corner of tag 0's black square)."""
    cells_step = 10 * (1 + board.tag_spacing)
    sq = 10 * board.tag_spacing
    w_cells = 2 * margin_cells + 10 + (board.cols - 1) * cells_step
    h_cells = 2 * margin_cells + 10 + (board.rows - 1) * cells_step
    W, H = int(round(w_cells * px_per_cell)), int(round(h_cells * px_per_cell))
    img = np.full((H, W), PAPER, np.uint8)

    def box(x, y, w, h):       # cells, y up from the page bottom
        c0, c1 = int(round(x * px_per_cell)), int(round((x + w) * px_per_cell))
        r1, r0 = H - int(round(y * px_per_cell)), H - int(round((y + h) * px_per_cell))
        img[max(r0, 0):r1, max(c0, 0):c1] = INK

    for i in range(board.cols * board.rows):
        x0 = margin_cells + (i % board.cols) * cells_step
        y0 = margin_cells + (i // board.cols) * cells_step
        bits = tag_bitmap("aprilgrid36h11", i)[1:-1, 1:-1]      # 10 x 10 cells, 0 = black
        tile = np.kron(np.where(bits > 127, PAPER, INK).astype(np.uint8), np.ones((px_per_cell, px_per_cell), np.uint8))
        c0, r0 = int(round(x0 * px_per_cell)), H - int(round((y0 + 10) * px_per_cell))
        img[r0:r0 + tile.shape[0], c0:c0 + tile.shape[1]] = tile
    for i in range(board.cols * board.rows):
        x0 = margin_cells + (i % board.cols) * cells_step
        y0 = margin_cells + (i // board.cols) * cells_step
        for cx, cy in ((x0 - sq, y0 - sq), (x0 + 10, y0 - sq), (x0 + 10, y0 + 10), (x0 - sq, y0 + 10)):
            box(cx, cy, sq, sq)
    m = board.tag_size / 10 / px_per_cell           # metres per texture pixel
    A = np.array([[m, 0, (0.5 - margin_cells * px_per_cell) * m],
                  [0, -m, (H - 0.5 - margin_cells * px_per_cell) * m], [0, 0, 1]])
    return img, A


def chessboard_texture(board, px_per_square: int = 32, margin_squares: float = 1.0):
    """A chessboard of ``board.cols + 1`` x ``board.rows + 1`` squares; A maps texture pixels
    to board metres with the origin at the first inner corner (OpenCV's object points)."""
    nx, ny = board.cols + 1, board.rows + 1
    mpx = int(round(margin_squares * px_per_square))
    W, H = nx * px_per_square + 2 * mpx, ny * px_per_square + 2 * mpx
    img = np.full((H, W), PAPER, np.uint8)
    for r in range(ny):
        for c in range(nx):
            if (r + c) % 2 == 0:
                img[mpx + r * px_per_square:mpx + (r + 1) * px_per_square,
                    mpx + c * px_per_square:mpx + (c + 1) * px_per_square] = INK
    m = board.square / px_per_square
    o = mpx + px_per_square - 0.5            # texture pixel of the first inner corner
    # OpenCV's points run along x then y with y *down* the image of the board as found; here
    # board y is taken down the texture so that the object points are the board's own.
    A = np.array([[m, 0, -o * m], [0, m, -o * m], [0, 0, 1]])
    return img, A


class BoardRenderer:
    """Frames of a board texture (``img``, ``A``: texture px -> board m) seen at T_cb."""

    def __init__(self, camera: Camera, texture: np.ndarray, A, supersample: int = 2, seed: int = 0,
                 noise_sigma: float = 2.0, background: int = 128, blur: float = 0.8):
        self.camera = camera
        self.texture = texture
        self.A_inv = np.linalg.inv(np.asarray(A, float))
        self.noise_sigma = float(noise_sigma)
        self.blur = float(blur)
        self.background = int(background)
        self._rng = np.random.default_rng(seed)
        W, H = image_size(camera)
        self.size = (W, H)
        s = int(supersample)
        offs = (np.arange(s) + 0.5) / s - 0.5
        self._ideal = []
        for dy in offs:
            for dx in offs:
                u, v = np.meshgrid(np.arange(W, dtype=np.float64) + dx, np.arange(H, dtype=np.float64) + dy)
                self._ideal.append(camera.undistort(np.stack([u, v], axis=-1)))

    def render(self, T_cb) -> np.ndarray:
        K = self.camera.K
        T = np.asarray(T_cb, float)
        H_bi = np.linalg.inv(K @ np.column_stack([T[:3, 0], T[:3, 1], T[:3, 3]]))   # ideal px -> board
        M = self.A_inv @ H_bi
        acc = np.zeros((self.size[1], self.size[0]), np.float32)
        for ideal in self._ideal:
            x, y = ideal[..., 0], ideal[..., 1]
            w = M[2, 0] * x + M[2, 1] * y + M[2, 2]
            mx = ((M[0, 0] * x + M[0, 1] * y + M[0, 2]) / w).astype(np.float32)
            my = ((M[1, 0] * x + M[1, 1] * y + M[1, 2]) / w).astype(np.float32)
            bad = ~np.isfinite(mx) | ~np.isfinite(my) | (w <= 0)
            mx[bad], my[bad] = -1e4, -1e4
            acc += cv2.remap(self.texture, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                             borderValue=self.background).astype(np.float32)
        acc /= len(self._ideal)
        img = cv2.GaussianBlur(acc, (0, 0), self.blur) if self.blur > 0 else acc   # the lens' blur: also parts
        if self.noise_sigma > 0:                                  # the corner squares where they touch a tag
            img = img + self._rng.standard_normal(img.shape).astype(np.float32) * self.noise_sigma
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def charuco_texture(board, px_per_square: int = 80):
    """OpenCV's own drawing of a ChArUco board (``CharucoBoard.generateImage``, no margin); A
    maps texture pixels to OpenCV's object frame of the board (origin at its top-left corner,
    x right, y *down* the board, z into it: a camera sees it with R near identity)."""
    W, H = board.squares_x * px_per_square, board.squares_y * px_per_square
    img = board.board().generateImage((W, H), marginSize=0)
    m = board.square / px_per_square
    return img, np.array([[m, 0, 0.5 * m], [0, m, 0.5 * m], [0, 0, 1]])

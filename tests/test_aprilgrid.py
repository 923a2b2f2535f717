"""Kalibr's aprilgrid (ethz-asl/kalibr): a board drawn the way ``kalibr_create_target_pdf``
draws it (2-cell black border, tag ids row by row from the bottom left, the black corner
squares between tags), from Kalibr's own tag36h11 code table, is detected by family
``aprilgrid36h11`` with Kalibr's ids and Kalibr's corners (the outer edge of each black
square, GridCalibrationTargetAprilgrid::createGridPoints); the tag36h11 detectors find nothing."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from estimator.camera import Camera
from estimator.detect import Detector
from estimator.lie import make_transform

# The first tag36h11 codes of kalibr_create_target_pdf (AprilTagCodes.t36h11, from the
# AprilTags C++ library), ids 0..5.
KALIBR_T36H11 = (0xd5d628584, 0xd97f18b49, 0xdd280910e, 0xe479e9c98, 0xebcbca822, 0xf31dab3ac)
COLS, ROWS, SPACING = 3, 2, 0.3      # --nx 3 --ny 2 --tspace 0.3
TAG_SIZE = 0.08                       # --tsize 0.08 (m): Kalibr's tagSize
PX_PER_CELL = 8                       # the print: one code cell (tagSize / 10) = 8 px
MARGIN = 6                            # cells of white paper around the board


def kalibr_board() -> tuple[np.ndarray, float]:
    """The printed board as an image (row 0 at the top of the page) and its height in cells.
    Page coordinates in cells: x right, y up, tag (x, y) with its black square's lower-left
    corner at (13 x, 13 y) + MARGIN (tagSize 10 cells, spacing 3)."""
    step = 10 * (1 + SPACING)
    w_cells = MARGIN * 2 + 10 + (COLS - 1) * step
    h_cells = MARGIN * 2 + 10 + (ROWS - 1) * step
    page = np.ones((int(round(h_cells)), int(round(w_cells))), bool)   # True = white, row 0 = page bottom

    def fill(x, y, w, h):
        page[int(round(y)):int(round(y + h)), int(round(x)):int(round(x + w))] = False

    for ty in range(ROWS):
        for tx in range(COLS):
            code = KALIBR_T36H11[COLS * ty + tx]
            x0, y0 = MARGIN + tx * step, MARGIN + ty * step
            fill(x0, y0, 10, 2), fill(x0, y0 + 8, 10, 2), fill(x0, y0, 2, 10), fill(x0 + 8, y0, 2, 10)
            bits = np.array([[not code & (1 << (6 * i + j)) for j in range(6)] for i in range(6)])
            bits = np.rot90(bits, 2)                       # generateAprilTag(rotation=2)
            for i in range(6):
                for j in range(6):
                    if bits[i, j]:                          # black bit; row i drawn at y0 + (7 - i)
                        fill(x0 + j + 2, y0 + 7 - i, 1, 1)
            for cx, cy in ((x0 - 3, y0 - 3), (x0 + 10, y0 - 3), (x0 + 10, y0 + 10), (x0 - 3, y0 + 10)):
                fill(cx, cy, 3, 3)                          # symmCorners squares, tagSpacing * tagSize
    img = np.where(page[::-1], 230, 20).astype(np.uint8)   # image rows go down the page
    return np.kron(img, np.ones((PX_PER_CELL, PX_PER_CELL), np.uint8)), page.shape[0]


def kalibr_grid_points() -> np.ndarray:
    """GridCalibrationTargetAprilgrid::createGridPoints (metres, target frame: x right, y up)."""
    rows, cols = 2 * ROWS, 2 * COLS
    pts = np.zeros((rows * cols, 3))
    for r in range(rows):
        for c in range(cols):
            pts[r * cols + c] = [(c // 2) * (1 + SPACING) * TAG_SIZE + (c % 2) * TAG_SIZE,
                                 (r // 2) * (1 + SPACING) * TAG_SIZE + (r % 2) * TAG_SIZE, 0.0]
    return pts


def kalibr_tag_corners(tag_id: int) -> np.ndarray:
    """Kalibr's four grid points of a tag in our corner order (top-left, top-right,
    bottom-right, bottom-left of the printed tag); Kalibr's own is BL, BR, TR, TL (pIdx)."""
    cols = 2 * COLS
    base = (tag_id // (cols // 2)) * cols * 2 + (tag_id % (cols // 2)) * 2
    bl, br, tr, tl = base, base + 1, base + cols + 1, base + cols
    return kalibr_grid_points()[[tl, tr, br, bl]]


def test_kalibr_aprilgrid_ids_and_corners():
    board, h_cells = kalibr_board()
    cell = TAG_SIZE / 10
    # print pixel (col, row) -> target frame metres (origin: tag 0's lower-left black corner)
    A = np.array([[cell / PX_PER_CELL, 0, (0.5 / PX_PER_CELL - MARGIN) * cell],
                  [0, -cell / PX_PER_CELL, (h_cells - MARGIN - 0.5 / PX_PER_CELL) * cell],
                  [0, 0, 1]])
    cam = Camera(K=np.array([[700.0, 0, 640], [0, 700, 360], [0, 0, 1]]), width=1280, height=720)
    # The board seen obliquely: 0.6 m away, turned 25 deg about its vertical, 10 deg about x.
    ry, rx = np.deg2rad(25.0), np.deg2rad(10.0)
    R_y = np.array([[np.cos(ry), 0, np.sin(ry)], [0, 1, 0], [-np.sin(ry), 0, np.cos(ry)]])
    R_x = np.array([[1, 0, 0], [0, np.cos(rx), -np.sin(rx)], [0, np.sin(rx), np.cos(rx)]])
    flip = np.diag([1.0, -1.0, -1.0])            # target y up / z toward the camera -> camera y down / z ahead
    R_ct = R_y @ R_x @ flip
    centre = np.array([0.5 * (10 + 2 * 13) * cell, 0.5 * (10 + 13) * cell, 0.0])
    T_ct = make_transform(R_ct, np.array([0.0, 0.0, 0.6]) - R_ct @ centre)
    H = cam.K @ np.column_stack([T_ct[:3, 0], T_ct[:3, 1], T_ct[:3, 3]]) @ A
    img = cv2.warpPerspective(board, H, (cam.width, cam.height), flags=cv2.INTER_AREA | cv2.INTER_LINEAR,
                              borderValue=230)
    img = cv2.GaussianBlur(img, (0, 0), 0.7)

    found = {d.tag_id: d for d in Detector(family="aprilgrid36h11").detect(img)}
    assert sorted(found) == list(range(COLS * ROWS))
    errs = []
    for i, d in found.items():
        P = kalibr_tag_corners(i)
        truth = cam.project_ideal(P @ T_ct[:3, :3].T + T_ct[:3, 3])
        errs.append(np.linalg.norm(d.corners - truth, axis=1))
        assert d.hamming == 0
    errs = np.concatenate(errs)
    assert np.median(errs) < 0.1 and errs.max() < 0.25, errs   # on the outer edge (measured <= 0.1 px)
    # A cell inside would be 0.1 tagSize: several pixels here.
    one_cell = np.linalg.norm(cam.project_ideal(np.array([[0.0, 0, 0.6], [cell, 0, 0.6]]))[1] - [640, 360])
    assert one_cell > 5 * errs.max()
    # The tag36h11 detectors (8-cell black square) do not see aprilgrid tags.
    assert Detector(family="tag36h11").detect(img) == []
    try:
        assert Detector(family="tag36h11", backend="apriltag3").detect(img) == []
    except ImportError:
        pass


def test_aprilgrid_family_is_opencv_only():
    with pytest.raises(ValueError, match="does not detect family 'aprilgrid36h11'"):
        Detector(family="aprilgrid36h11", backend="apriltag3")

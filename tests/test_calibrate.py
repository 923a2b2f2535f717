"""tagnav calibrate on rendered truth: Kalibr's aprilgrid (with its corner squares) and a
chessboard waved in front of a camera with a known K and lens distortion, radtan and
equidistant (link/fakevehicle/boards.py traces every pixel through the true model).
fx, fy, cx, cy must come back within 0.2 %, the distortion within 0.1 px over the image,
and the written files must load through the project's calibration reader."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from estimator import lie
from estimator.calibboard import (AprilGrid, BoardDetector, Charuco, Chessboard, board_from_kalibr, calibrate,
                                  distortion_difference_px)
from estimator.camera import Camera, load_camera
from link.fakevehicle.boards import BoardRenderer, aprilgrid_texture, charuco_texture, chessboard_texture

W, H = 640, 480
CAMERAS = {
    "radtan": Camera(K=np.array([[420.0, 0, 322.5], [0, 421.3, 237.8], [0, 0, 1]]), width=W, height=H,
                     dist=np.array([-0.28, 0.09, 0.0012, -0.0007, -0.012]), model="radtan", name="truth"),
    "fisheye": Camera(K=np.array([[300.0, 0, 321.0], [0, 300.8, 241.5], [0, 0, 1]]), width=W, height=H,
                      dist=np.array([0.04, -0.012, 0.004, -0.001]), model="fisheye", name="truth"),
}
APRILGRID = AprilGrid(cols=6, rows=6, tag_size=0.04, tag_spacing=0.3)


def waved_board(cam: Camera, texture, A, extent, n: int, near: float, far: float, seed: int = 0,
                y_down: bool = False):
    """``n`` frames of the board held at ``near``-``far`` m, tilted up to 40 degrees about
    each axis, its centre anywhere over the image (``y_down``: a board frame with y down the
    board and z into it, OpenCV's ChArUco object frame)."""
    rng = np.random.default_rng(seed)
    rend = BoardRenderer(cam, texture, A, seed=seed)
    bw, bh = extent
    frames = []
    for _ in range(n):
        d = rng.uniform(near, far)
        R = lie.so3_exp(rng.uniform([-0.7, -0.7, -0.5], [0.7, 0.7, 0.5])) @ np.diag([1.0, 1.0, 1.0] if y_down
                                                                                    else [1.0, -1.0, -1.0])
        u, v = rng.uniform(0.1, 0.9) * W, rng.uniform(0.1, 0.9) * H
        ray = np.array([(u - cam.K[0, 2]) / cam.K[0, 0], (v - cam.K[1, 2]) / cam.K[1, 1], 1.0])
        T_cb = lie.make_transform(R, ray / np.linalg.norm(ray) * d - R @ np.array([bw / 2, bh / 2, 0]))
        frames.append(rend.render(T_cb))
    return frames


def check(truth: Camera, got: Camera, rel_tol: float = 0.002, dist_tol_px: float = 0.1):
    rel = [got.K[0, 0] / truth.K[0, 0] - 1, got.K[1, 1] / truth.K[1, 1] - 1,
           got.K[0, 2] / truth.K[0, 2] - 1, got.K[1, 2] / truth.K[1, 2] - 1]
    dd = distortion_difference_px(truth, got)
    print(f"fx fy cx cy off by {np.round(100 * np.array(rel), 4)} %, distortion {dd:.3f} px")
    assert np.all(np.abs(rel) < rel_tol), rel
    assert dd < dist_tol_px, dd


@pytest.mark.parametrize("model", ["radtan", "fisheye"])
def test_aprilgrid_calibration_through_the_command(model, tmp_path, capsys):
    from gcs.cli import main

    cam = CAMERAS[model]
    tex, A = aprilgrid_texture(APRILGRID)
    near, far = (0.35, 0.7) if model == "radtan" else (0.22, 0.45)
    frames = waved_board(cam, tex, A, APRILGRID.extent, 48, near, far)
    if model == "radtan":          # a video file (lossless FFV1), as ffmpeg records the stream
        folder = tmp_path / "calib.mkv"
        video = cv2.VideoWriter(str(folder), cv2.VideoWriter_fourcc(*"FFV1"), 10, (W, H), False)
        assert video.isOpened()
        for img in frames:
            video.write(img)
        video.release()
    else:                          # a folder of images
        folder = tmp_path / "frames"
        folder.mkdir()
        for k, img in enumerate(frames):
            cv2.imwrite(str(folder / f"{k:03d}.png"), img)
    (tmp_path / "april.yaml").write_text("target_type: 'aprilgrid'\ntagCols: 6\ntagRows: 6\ntagSize: 0.04\n"
                                         "tagSpacing: 0.3\n")
    out, ros, png = tmp_path / "camera.yaml", tmp_path / "camera_info.yaml", tmp_path / "calib.png"
    rc = main(["calibrate", str(folder), "--target", str(tmp_path / "april.yaml"), "--model", model,
               "--out", str(out), "--ros", str(ros), "--png", str(png), "--report", str(tmp_path / "r.json")])
    text = capsys.readouterr().out
    print(text)
    assert rc == 0, text
    got = load_camera(out)
    assert got.model == model and (got.width, got.height) == (W, H)
    check(cam, got)
    back = load_camera(ros)
    np.testing.assert_allclose(back.K, got.K, rtol=1e-12)
    np.testing.assert_allclose(back.dist, got.dist, rtol=1e-12, atol=1e-15)
    assert png.stat().st_size > 10_000
    assert "RMS reprojection error" in text and "+-" in text
    import json

    std = json.loads((tmp_path / "r.json").read_text())["std"]
    for n, (i, j) in {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2)}.items():
        assert 0 < std[n] < 0.5 and abs(got.K[i, j] - cam.K[i, j]) < 5 * std[n], (n, std[n])


def test_calibration_from_a_recording(tmp_path, capsys):
    """A .tnrec's frames (its meta carries some earlier calibration, which is not used)."""
    from gcs.cli import main
    from tests.test_survey import write_tnrec

    cam = CAMERAS["fisheye"]
    tex, A = aprilgrid_texture(APRILGRID)
    meta = dict(config=dict(camera=dict(name="")), files={
        "camera.calibration": dict(path="old.yaml", text="camera_matrix: [300, 0, 320, 0, 300, 240, 0, 0, 1]\n"
                                                         "distortion_coefficients: []\n"),
        "map.file": dict(path="map.toml", text='family = "tag36h11"\n')})
    write_tnrec(tmp_path / "calib.tnrec", meta, waved_board(cam, tex, A, APRILGRID.extent, 36, 0.22, 0.45, seed=5))
    out = tmp_path / "camera.yaml"
    assert main(["calibrate", str(tmp_path / "calib.tnrec"), "--board", "aprilgrid", "--cols", "6", "--rows", "6",
                 "--tag-size", "0.04", "--model", "fisheye", "--out", str(out)]) == 0, capsys.readouterr()
    check(cam, load_camera(out))


def test_chessboard_calibration():
    cam = CAMERAS["radtan"]
    board = Chessboard(cols=9, rows=6, square=0.045)
    tex, A = chessboard_texture(board)
    extent = (8 * 0.045, 5 * 0.045)
    det = BoardDetector(board)
    views = [v for k, f in enumerate(waved_board(cam, tex, A, extent, 40, 0.45, 0.9, seed=2))
             if (v := det.detect(f, k)) is not None]
    assert len(views) >= 25
    cal = calibrate(views, W, H, model="radtan")
    print(f"RMS {cal.rms_px:.3f} px over {len(cal.used)} views")
    # A chessboard counts only when all of it is in view, so the image's corners hold fewer
    # points than with the aprilgrid and the distortion there is extrapolated: measured
    # 0.04-0.12 % on K and 0.27 px of distortion at the corners (40 frames, this seed).
    check(cam, cal.camera, rel_tol=0.003, dist_tol_px=0.5)
    assert set(cal.std) == {"fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"}
    assert 0 < cal.std["fx"] < 1.0


def test_charuco_calibration():
    cam = CAMERAS["radtan"]
    board = Charuco(squares_x=7, squares_y=5, square=0.04, marker=0.03, dictionary="DICT_4X4_50")
    tex, A = charuco_texture(board)
    det = BoardDetector(board)
    views = [v for k, f in enumerate(waved_board(cam, tex, A, (0.28, 0.2), 30, 0.3, 0.6, seed=3, y_down=True))
             if (v := det.detect(f, k)) is not None]
    assert len(views) >= 25
    cal = calibrate(views, W, H, model="radtan")
    print(f"RMS {cal.rms_px:.3f} px over {len(cal.used)} views")
    # measured (30 frames, this seed): K within 0.08 %, distortion 0.94 px at the image's very
    # corners, which a 28 x 20 cm board at 0.3-0.6 m seldom reaches
    check(cam, cal.camera, rel_tol=0.002, dist_tol_px=2.0)


def test_kalibr_targets_and_board_errors(tmp_path, capsys):
    from gcs.cli import main

    assert board_from_kalibr(dict(target_type="aprilgrid", tagCols=6, tagRows=6, tagSize=0.088, tagSpacing=0.3)) \
        == AprilGrid(6, 6, 0.088, 0.3)
    assert board_from_kalibr(dict(target_type="checkerboard", targetCols=9, targetRows=6, rowSpacingMeters=0.03,
                                  colSpacingMeters=0.03)) == Chessboard(9, 6, 0.03)
    with pytest.raises(ValueError, match="t.yaml: tagSize: missing key"):
        board_from_kalibr(dict(target_type="aprilgrid", tagCols=6, tagRows=6, tagSpacing=0.3), source="t.yaml")
    with pytest.raises(ValueError, match="'circlegrid' is not supported"):
        board_from_kalibr(dict(target_type="circlegrid"), source="t.yaml")
    # Kalibr's grid points (tests/test_aprilgrid.py): tag 7 of a 6-wide grid is column 1, row 1
    np.testing.assert_allclose(APRILGRID.tag_corners(7)[3], [0.052, 0.052, 0.0])
    (tmp_path / "f").mkdir()
    cv2.imwrite(str(tmp_path / "f" / "0.png"), np.full((48, 64), 200, np.uint8))
    assert main(["calibrate", str(tmp_path / "f"), "--board", "aprilgrid", "--cols", "6", "--rows", "6",
                 "--out", str(tmp_path / "c.yaml")]) == 2
    assert "--tag-size" in capsys.readouterr().err
    assert main(["calibrate", str(tmp_path / "f"), "--board", "chessboard", "--cols", "9", "--rows", "6",
                 "--square", "0.03", "--out", str(tmp_path / "c.yaml")]) == 2
    assert "0 usable views" in capsys.readouterr().err


def test_tags_prints_the_board_at_exact_size(tmp_path, capsys):
    """tagnav tags --board: the PDF's page drawn at 20 px/mm is detected as the aprilgrid, and
    each tag's black square measures tagSize; the chessboard's squares likewise."""
    from gcs.calibrate import board_page_figure
    from gcs.cli import main

    (tmp_path / "april.yaml").write_text("target_type: 'aprilgrid'\ntagCols: 4\ntagRows: 3\ntagSize: 0.03\n"
                                         "tagSpacing: 0.3\n")
    assert main(["tags", "--board", str(tmp_path / "april.yaml"), "--out", str(tmp_path / "b.pdf")]) == 0
    assert (tmp_path / "b.pdf").read_bytes()[:5] == b"%PDF-"
    board = AprilGrid(4, 3, 0.03, 0.3)
    fig = board_page_figure(board, "a4")
    px_mm = 20
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig.set_dpi(25.4 * px_mm)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    img = cv2.cvtColor(np.asarray(canvas.buffer_rgba()), cv2.COLOR_RGBA2GRAY)
    v = BoardDetector(board).detect(cv2.GaussianBlur(img, (0, 0), 1.0))
    assert v is not None and len(v.obj) == 4 * 12
    d_img = np.linalg.norm(v.img[1:] - v.img[:-1], axis=1)
    d_obj = 1000 * px_mm * np.linalg.norm(v.obj[1:] - v.obj[:-1], axis=1)
    np.testing.assert_allclose(d_img, d_obj, atol=2.0)        # 0.1 mm at 20 px/mm, over 0.6-120 mm
    (tmp_path / "big.yaml").write_text("target_type: 'aprilgrid'\ntagCols: 6\ntagRows: 6\ntagSize: 0.088\n"
                                       "tagSpacing: 0.3\n")
    assert main(["tags", "--board", str(tmp_path / "big.yaml"), "--out", str(tmp_path / "c.pdf")]) == 2
    assert "does not fit on A4" in capsys.readouterr().err
    assert main(["tags", "--board", str(tmp_path / "big.yaml"), "--out", str(tmp_path / "c.pdf"),
                 "--paper-size", "a0"]) == 0        # 713 mm square
    assert main(["tags", "--out", str(tmp_path / "c.pdf")]) == 2


REAL_APRILGRID = Path(__file__).parent / "data" / "real" / "aprilgrid"


def test_real_photos_of_a_printed_aprilgrid(tmp_path, capsys):
    """Five real photos of a printed Kalibr aprilgrid (6x6 tags of nominally 0.088 m, tagSpacing 0.3;
    tests/data/SOURCES): ``tagnav calibrate`` fits them to under 0.5 px, and ``tagnav
    survey`` with that calibration, tag 0 the anchor, puts the neighbouring tags' centres
    1.3 x 0.088 = 114.4 mm apart, on average within 0.5 mm (each pair within 1.5 mm)."""
    from estimator.tagmap import load_tagmap
    from gcs.cli import main

    cal = tmp_path / "phone.yaml"
    assert main(["calibrate", str(REAL_APRILGRID), "--out", str(cal), "--board", "aprilgrid", "--cols", "6",
                 "--rows", "6", "--tag-size", "0.088", "--tag-spacing", "0.3"]) == 0
    text = capsys.readouterr().out
    print(text)
    rms = float(text.split("RMS reprojection error ")[1].split()[0])
    assert rms < 0.5
    cam = load_camera(cal)
    assert (cam.width, cam.height) == (768, 1020) and 600 < cam.K[0, 0] < 900
    out = tmp_path / "board.toml"
    rc = main(["survey", str(REAL_APRILGRID), "--calibration", str(cal), "--family", "aprilgrid36h11",
               "--size", "0.088", "--anchor", "0", "--min-motion", "0", "--out", str(out)])
    print(capsys.readouterr().out)
    assert rc == 0
    board = load_tagmap(out)
    assert board.ids == list(range(36))
    P = {i: board[i].T_it[:3, 3] for i in board.ids}
    pairs = [np.linalg.norm(P[i + step] - P[i]) for i in board.ids for step in (1, 6)
             if (step == 6 and i + 6 < 36) or (step == 1 and i % 6 < 5)]
    d = 1000 * np.array(pairs)
    print(f"{len(d)} neighbour spacings: mean {d.mean():.3f} mm, std {d.std():.3f}, "
          f"worst {np.abs(d - 114.4).max():.3f} mm off 114.4")
    assert len(d) == 60
    assert abs(d.mean() - 114.4) < 0.5 and np.abs(d - 114.4).max() < 1.5

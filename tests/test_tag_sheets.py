"""Printable tag sheets: exact printed size, reference bitmap, paper, CLI."""
from __future__ import annotations

import re

import numpy as np
import pytest

from estimator.lie import make_transform
from estimator.tagfamily import tag_bitmap
from estimator.tagmap import Tag, TagMap
from gcs.cli import main
from gcs.study.tag_sheets import tag_page_figure, write_sheets

R_IT = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])


def test_page_has_exact_size_and_reference_pattern():
    tag = Tag(5, 0.165, make_transform(R_IT, np.array([1.0, 0.0, 1.5])))
    fig = tag_page_figure(tag, "tag36h11", "a4", "lab")
    np.testing.assert_allclose(fig.get_size_inches() * 25.4, [210.0, 297.0])
    cells = [p for p in fig.axes[0].patches if p.get_gid() == "tagcell"]
    x = np.array([[p.get_x(), p.get_y(), p.get_x() + p.get_width(), p.get_y() + p.get_height()] for p in cells])
    # The black square is exactly 165 mm (8 of the 10 cells).
    assert x[:, 2].max() - x[:, 0].min() == pytest.approx(165.0, abs=1e-9)
    assert x[:, 3].max() - x[:, 1].min() == pytest.approx(165.0, abs=1e-9)
    # Rasterise the patches back into cells: it is the reference bitmap, top row first.
    cell = 165.0 / 8
    x0, top = x[:, 0].min() - cell, x[:, 3].max() + cell
    grid = np.full((10, 10), 255, np.uint8)
    for a, _b, c, d in x:
        r = int(round((top - d) / cell))
        grid[r, int(round((a - x0) / cell)):int(round((c - x0) / cell))] = 0
    np.testing.assert_array_equal(grid, tag_bitmap("tag36h11", 5))
    text = " ".join(t.get_text() for t in fig.axes[0].texts)
    assert "tag36h11  id 5" in text and "165.0 mm" in text and "x = 1.000" in text and "100 mm" in text


def test_too_large_tag_names_it():
    with pytest.raises(ValueError, match="tag 9: .* does not fit on LETTER"):
        tag_page_figure(Tag(9, 0.3, np.eye(4)), "tag36h11", "letter")


def test_cli_writes_pdf_of_lab3(tmp_path):
    out = tmp_path / "tags.pdf"
    assert main(["tags", "--map", "configs/maps/lab3.toml", "--out", str(out), "--paper", "letter"]) == 0
    data = out.read_bytes()
    assert data.startswith(b"%PDF")
    assert len(re.findall(rb"/Type\s*/Page\b", data)) == 3
    assert re.search(rb"/MediaBox\s*\[\s*0 0 612 792", data)
    assert main(["tags", "--map", str(tmp_path / "missing.toml"), "--out", str(out)]) == 2


def test_unknown_id_is_named(tmp_path):
    tm = TagMap("tag36h11", {1: Tag(1, 0.1, np.eye(4))}, name="m")
    with pytest.raises(ValueError, match="tag id 4 is not in map 'm'"):
        write_sheets(tm, tmp_path / "x.pdf", ids=[4])


@pytest.mark.parametrize("family", ["DICT_4X4_250", "tagStandard41h12"])
def test_registry_families_print_their_reference_bitmap(family):
    if family.startswith("tag"):
        pytest.importorskip("pupil_apriltags")
    from estimator.tagfamily import family_info

    info = family_info(family)
    tag = Tag(3, 0.1, np.eye(4))
    fig = tag_page_figure(tag, family, "a4", "site")
    cells = [p for p in fig.axes[0].patches if p.get_gid() == "tagcell"]
    x = np.array([[p.get_x(), p.get_y(), p.get_x() + p.get_width(), p.get_y() + p.get_height()] for p in cells])
    cell = 100.0 / info.width_at_border          # the detected square is the tag's 100 mm
    ref = tag_bitmap(family, 3)
    n = ref.shape[0]
    black_rows = np.flatnonzero((ref < 128).any(axis=1))
    black_cols = np.flatnonzero((ref < 128).any(axis=0))
    top = x[:, 3].max() + black_rows[0] * cell
    left = x[:, 0].min() - black_cols[0] * cell
    grid = np.full((n, n), 255, np.uint8)
    for a, _b, c, d in x:
        r = int(round((top - d) / cell))
        grid[r, int(round((a - left) / cell)):int(round((c - left) / cell))] = 0
    np.testing.assert_array_equal(grid, ref)


def test_cli_marker_map_needs_and_takes_the_family(tmp_path, capsys):
    from pathlib import Path

    clover = Path(__file__).resolve().parent / "data" / "maps" / "clover_map.txt"
    out = tmp_path / "aruco.pdf"
    assert main(["tags", "--map", str(clover), "--out", str(out)]) == 2
    assert "does not name its tag family" in capsys.readouterr().err
    assert main(["tags", "--map", str(clover), "--out", str(out), "--family", "DICT_4X4_250", "--ids", "1"]) == 2
    assert "tag 1: 440.0 mm image (black square 330.0 mm) does not fit on A4" in capsys.readouterr().err
    small = tmp_path / "m.txt"
    small.write_text("1 0.1 0 0 0\n2 0.1 1 0 0\n")
    assert main(["tags", "--map", str(small), "--out", str(out), "--family", "DICT_4X4_250", "--ids", "1"]) == 0
    assert len(re.findall(rb"/Type\s*/Page\b", out.read_bytes())) == 1


def test_a_room_tag_of_24_cm_prints_on_a2(tmp_path):
    """0.24 m tags (the room20 map): 300 mm with the white ring, wider than A4 and A3 (297 mm),
    printed on A2 at exact size."""
    for paper in ("a4", "a3"):
        with pytest.raises(ValueError, match=f"does not fit on {paper.upper()}"):
            tag_page_figure(Tag(0, 0.24, np.eye(4)), "tag36h11", paper)
    fig = tag_page_figure(Tag(0, 0.24, np.eye(4)), "tag36h11", "a2", "room20")
    np.testing.assert_allclose(fig.get_size_inches() * 25.4, [420.0, 594.0])
    cells = [p for p in fig.axes[0].patches if p.get_gid() == "tagcell"]
    x = np.array([[p.get_x(), p.get_x() + p.get_width()] for p in cells])
    assert x[:, 1].max() - x[:, 0].min() == pytest.approx(240.0, abs=1e-9)
    out = tmp_path / "room.pdf"
    assert main(["tags", "--map", "configs/maps/room20.toml", "--out", str(out), "--paper-size", "a2"]) == 0
    assert len(re.findall(rb"/Type\s*/Page\b", out.read_bytes())) == 20

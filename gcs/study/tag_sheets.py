"""Printable AprilTag sheets for a tag map: ``tagnav tags --map MAP --out tags.pdf``.

One page per tag (A4, Letter or A3 to A0), the tag at its exact printed size: the reference image
(estimator.tagfamily, the family registry: bit-for-bit the AprilTag reference library's
image incl. its white ring, or OpenCV's ArUco marker plus a white ring) drawn as vector squares, so no printer or viewer resampling can shift an edge. Each
page carries the id and family, the black-square edge s, a 100 mm scale bar to check the
printer (print at 100 % / "actual size"), a cutting outline outside the white ring, and
the map's intended pose of the tag as text for the installers.
"""
from __future__ import annotations

import argparse

import numpy as np

from estimator.tagfamily import bitmap_width, family_info, tag_bitmap
from gcs.calibrate import PAPER_MM

MARGIN_MM = 12.0        # left margin of the text
PRINT_MARGIN_MM = 5.0   # printers leave this unprinted: the black square must stay inside
TEXT_MM = 60.0          # space reserved below the tag for the scale bar and text
SCALE_BAR_MM = 100.0


def tag_page_figure(tag, family: str, paper: str = "a4", map_name: str = "map"):
    """A matplotlib Figure of one page (1 axis unit = 1 mm on paper, origin bottom-left).

    Raises ValueError naming the tag if it does not fit on the paper.
    """
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    from estimator.lie import rotation_to_euler_zyx

    if paper not in PAPER_MM:
        raise ValueError(f"paper must be one of {sorted(PAPER_MM)}, got {paper!r}")
    info = family_info(family)
    W, H = PAPER_MM[paper]
    edge = 1000.0 * bitmap_width(family, tag.size)            # whole image incl. white ring, mm
    black = 1000.0 * tag.size        # the detected square (the black square of the classic families)
    # The white ring may reach the unprintable margin (the paper is white), the black square not.
    gap = (W - edge) / 2                                      # paper left of the image
    if edge > W or black > W - 2 * PRINT_MARGIN_MM or max(gap, 0) + edge + TEXT_MM > H:
        raise ValueError(f"tag {tag.id}: {edge:.1f} mm image (black square {black:.1f} mm) does not fit "
                         f"on {paper.upper()} ({W:.0f}x{H:.0f} mm, black square >= {PRINT_MARGIN_MM:.0f} mm from the edge); "
                         "use a larger paper size or tile it by hand")
    fig = Figure(figsize=(W / 25.4, H / 25.4))
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(0, W)
    ax.set_ylim(0, H)
    ax.set_axis_off()
    x0 = (W - edge) / 2
    y0 = H - max(gap, PRINT_MARGIN_MM) - edge
    cells = tag_bitmap(family, tag.id)
    n = cells.shape[0]
    cell = edge / n
    # Black runs per row as vector rectangles; row 0 of the bitmap is the top of the tag.
    for r in range(n):
        c = 0
        while c < n:
            if cells[r, c] < 128:
                c1 = c
                while c1 < n and cells[r, c1] < 128:
                    c1 += 1
                ax.add_patch(Rectangle((x0 + c * cell, y0 + (n - 1 - r) * cell), (c1 - c) * cell, cell,
                                       facecolor="black", edgecolor="none", linewidth=0, gid="tagcell"))
                c = c1
            else:
                c += 1
    # Cutting outline 3 mm outside the white ring (the ring itself must stay on the tag).
    # (Omitted when it would fall off the paper: then the paper edge is the cut.)
    if gap >= 3:
        ax.add_patch(Rectangle((x0 - 3, y0 - 3), edge + 6, edge + 6, fill=False, edgecolor="0.6",
                               linewidth=0.3, linestyle=(0, (4, 4))))
    # Scale bar with 10 mm ticks.
    yb = y0 - 14
    xb = (W - SCALE_BAR_MM) / 2
    ax.plot([xb, xb + SCALE_BAR_MM], [yb, yb], color="black", linewidth=0.8)
    for k in range(11):
        ax.plot([xb + 10 * k, xb + 10 * k], [yb, yb + (3 if k % 5 else 5)], color="black", linewidth=0.5)
    ax.text(W / 2, yb - 4, f"{SCALE_BAR_MM:.0f} mm: check with a ruler (print at 100 %, no scaling)",
            ha="center", va="top", fontsize=7)
    T = tag.T_it
    rpy = np.rad2deg(rotation_to_euler_zyx(T[:3, :3]))
    sig = np.sqrt(np.clip(np.diag(tag.Sigma), 0, None)) if getattr(tag, "Sigma", None) is not None else np.zeros(6)
    lines = [
        f"{family}  id {tag.id}",
        f"{'black' if info.kind == 'aruco' or info.data_width else 'detected'} square s = {1000 * tag.size:.1f} mm  "
        f"(image with white ring {edge:.1f} mm, {info.total_width} cells)",
        f"map '{map_name}': centre at x = {T[0, 3]:.3f}, y = {T[1, 3]:.3f}, z = {T[2, 3]:.3f} m",
        f"orientation (ZYX, deg, tag -> map): roll {rpy[0]:.1f}, pitch {rpy[1]:.1f}, yaw {rpy[2]:.1f}",
        "tag axes in the map:  x (right) = [{:.2f} {:.2f} {:.2f}]   y (up) = [{:.2f} {:.2f} {:.2f}]   "
        "z (out of face) = [{:.2f} {:.2f} {:.2f}]".format(*T[:3, 0], *T[:3, 1], *T[:3, 2]),
        "installation sigma (world): x {:.0f} y {:.0f} z {:.0f} mm, rot {:.1f} {:.1f} {:.1f} deg".format(
            *(1000 * sig[:3]), *np.rad2deg(sig[3:])),
        "This side up: the top edge of the printed image is the tag's +y.",
    ]
    ax.text(MARGIN_MM, yb - 12, "\n".join(lines), ha="left", va="top", fontsize=8, family="monospace",
            linespacing=1.5)
    return fig


def write_sheets(tagmap, out, paper: str = "a4", ids=None) -> int:
    """Write one page per tag of ``tagmap`` (or of ``ids``) to the PDF ``out``; returns pages."""
    from matplotlib.backends.backend_pdf import PdfPages

    chosen = tagmap.ids if ids is None else list(ids)
    for i in chosen:
        if i not in tagmap:
            raise ValueError(f"tag id {i} is not in map {tagmap.name!r} (ids {tagmap.ids})")
    figs = [tag_page_figure(tagmap[i], tagmap.family, paper, tagmap.name) for i in chosen]
    with PdfPages(out, metadata={"Title": f"TagNav tags: {tagmap.name}", "Creator": "tagnav tags"}) as pdf:
        for fig in figs:
            pdf.savefig(fig)
    return len(figs)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--map", default=None, help="tag map file (e.g. configs/maps/lab3.toml)")
    parser.add_argument("--board", default=None, help="print a calibration board instead: Kalibr's target yaml "
                        "(aprilgrid or checkerboard), at exact size (gcs/calibrate.py; on a4 ... a0)")
    parser.add_argument("--out", required=True, help="output PDF")
    parser.add_argument("--paper-size", choices=sorted(PAPER_MM), default="a4",
                        help="paper the sheets are printed on, one tag a page (default a4)")
    # the earlier name, kept working (`tagnav montecarlo --paper` is the paper's study)
    parser.add_argument("--paper", dest="paper_size", choices=sorted(PAPER_MM), default=argparse.SUPPRESS,
                        help=argparse.SUPPRESS)
    parser.add_argument("--ids", type=int, nargs="*", help="only these tag ids (default: all)")
    parser.add_argument("--family", help="tag family for maps that do not name it (map.family, e.g. DICT_4X4_250)")
    parser.add_argument("--bundle", help="bundle / body of a YAML map (map.bundle)")


def run(args) -> int:
    from estimator.tagmap import load_tagmap
    from gcs.cli import EXIT_USAGE, describe_os_error, error

    if getattr(args, "board", None):
        from gcs.calibrate import board_command

        return board_command(args)
    if args.map is None:
        return error("tags: give --map (tag sheets) or --board (a calibration board)", EXIT_USAGE)
    try:
        tagmap = load_tagmap(args.map, family=getattr(args, "family", None), bundle=getattr(args, "bundle", None))
        pages = write_sheets(tagmap, args.out, args.paper_size, args.ids)
    except OSError as exc:
        return error(describe_os_error(exc, args.map), EXIT_USAGE)
    except ValueError as exc:
        return error(str(exc), EXIT_USAGE)
    print(f"wrote {pages} page(s) of {tagmap.family} tags from {args.map} to {args.out} ({args.paper_size.upper()})")
    return 0

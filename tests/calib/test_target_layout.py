"""Printable boards: exact scale on A4/A3 (parse the SVG; PDF page size)."""

import re
import xml.etree.ElementTree as ET

import pytest

from directfusion.calib.board import load_board
from directfusion.calib.target import board_pdf, board_svg, layout
from directfusion.errors import OutputError

NS = {"s": "http://www.w3.org/2000/svg"}


@pytest.mark.parametrize("spec,paper,page", [
    ("checkerboard-9x6-25mm", "A4", (297, 210)),
    ("checkerboard-14x9-15mm", "A4", (297, 210)),
    ("checkerboard-17x12-12mm", "A4", (297, 210)),
    ("checkerboard-7x10-25mm", "A3", (297, 420)),
])
def test_svg_geometry(spec, paper, page):
    b = load_board(spec)
    root = ET.fromstring(board_svg(b, paper))
    assert (root.get("width"), root.get("height")) == (f"{page[0]}mm", f"{page[1]}mm")
    assert root.get("viewBox") == f"0 0 {page[0]} {page[1]}"  # user units are millimetres
    squares = root.findall("s:g[@id='squares']/s:rect", NS)
    assert len(squares) == ((b.cols + 1) * (b.rows + 1) + 1) // 2
    xs = sorted({float(r.get("x")) for r in squares})
    ys = sorted({float(r.get("y")) for r in squares})
    sizes = {(float(r.get("width")), float(r.get("height"))) for r in squares}
    assert sizes == {(b.square * 1000, b.square * 1000)}
    assert len(xs) == b.cols + 1 and len(ys) == b.rows + 1
    assert all(x2 - x1 == pytest.approx(b.square * 1000, abs=1e-4) for x1, x2 in zip(xs, xs[1:]))
    # dark top-left square; the pattern and a margin fit on the page
    assert (min(xs), min(ys)) in {(float(r.get("x")), float(r.get("y"))) for r in squares}
    assert min(xs) >= 6 and max(xs) + b.square * 1000 <= page[0] - 6 and min(ys) >= 6
    bar = root.find("s:rect[@id='scale-100mm']", NS)
    assert float(bar.get("width")) == 100.0
    assert b.spec in ET.tostring(root, encoding="unicode")


def test_too_large_boards_are_refused():
    with pytest.raises(OutputError, match="does not fit on A4"):
        layout(load_board("checkerboard-7x10-25mm"), "A4")
    with pytest.raises(OutputError, match="unknown paper size"):
        layout(load_board("9x6@0.02"), "letter")


def test_pdf_page_is_the_paper_size():
    pdf = board_pdf(load_board("checkerboard-9x6-25mm"), "A4")
    assert pdf.startswith(b"%PDF")
    box = [float(v) for v in re.search(rb"/MediaBox \[ *([\d.]+) ([\d.]+) ([\d.]+) ([\d.]+) *\]", pdf).groups()]
    assert box[2] - box[0] == pytest.approx(297 / 25.4 * 72, abs=0.01) and box[3] - box[1] == pytest.approx(210 / 25.4 * 72, abs=0.01)


def test_shipped_printables_are_current():
    """targets/*-A4.svg / -A3.svg are what `directfusion target` writes today."""
    from pathlib import Path

    import directfusion.targets as t

    folder = Path(t.__file__).parent
    svgs = sorted(folder.glob("*.svg"))
    assert len(svgs) == 4
    for p in svgs:
        name, paper = p.stem.rsplit("-", 1)
        assert p.read_text() == board_svg(load_board(name), paper)

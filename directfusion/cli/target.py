"""``directfusion target BOARD -o board.svg|board.pdf [--paper A4|A3]``: a printable board at exact scale."""

from __future__ import annotations

from pathlib import Path

import typer

from directfusion.cli import common
from directfusion.errors import OutputError
from directfusion.io.atomic import atomic_write_bytes, atomic_write_text, check_output_file


def command(
    board: str = typer.Argument(..., help="Board file, shipped board name (e.g. checkerboard-9x6-25mm) or COLSxROWS@SQUARE."),
    out: Path = typer.Option(..., "--out", "-o", help="Output file: .svg or .pdf.", readable=False),
    paper: str = typer.Option("A4", "--paper", help="A4 or A3 (orientation chosen to fit)."),
) -> None:
    """Write a printable checkerboard (SVG or PDF) at exact scale."""
    # the calibration stage (OpenCV, scipy) is imported when the command runs, not at CLI start-up
    from directfusion.calib import load_board
    from directfusion.calib.target import board_pdf, board_svg, layout

    b = load_board(board)
    suffix = out.suffix.lower()
    if suffix not in (".svg", ".pdf"):
        raise OutputError("output must end in .svg or .pdf", out)
    lay = layout(b, paper)
    path = check_output_file(out)
    if suffix == ".svg":
        atomic_write_text(path, board_svg(b, paper))
    else:
        atomic_write_bytes(path, board_pdf(b, paper))
    common.print_summary("target", [
        ("board", b.spec),
        ("inner corners", f"{b.cols} x {b.rows}"),
        ("square mm", round(lay.square, 4)),
        ("pattern mm", f"{lay.pattern_w:g} x {lay.pattern_h:g}"),
        ("paper", f"{lay.paper} {lay.page_w:g} x {lay.page_h:g} mm"),
        ("file", str(path)),
    ])

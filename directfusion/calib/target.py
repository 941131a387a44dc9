"""Printable checkerboards at exact scale (SVG always, PDF via matplotlib).

The page is A4 or A3, portrait or landscape (whichever fits the board best); SVG user units are
millimetres (``viewBox`` in mm, ``width``/``height`` with ``mm`` units), so a printer at 100 %
reproduces the squares exactly. The pattern follows :mod:`directfusion.calib.board`: the
``(cols + 1) x (rows + 1)`` squares, the top-left one dark, seen from the front with x to the
right and y down; a white border of at least ``max(0.25 square, 6 mm)`` surrounds it (the
detectors need some white around the outer squares), and a 100 mm scale bar under the pattern
lets the user check the print.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

from directfusion.calib.board import Board
from directfusion.errors import OutputError

__all__ = ["PAPER_SIZES_MM", "Layout", "layout", "board_svg", "board_pdf"]

PAPER_SIZES_MM = {"A4": (210.0, 297.0), "A3": (297.0, 420.0)}
PRINT_MARGIN_MM = 6.0
CAPTION_MM = 9.0


@dataclass(frozen=True)
class Layout:
    """Page and pattern geometry in millimetres (origin top-left of the page, y down)."""

    paper: str
    page_w: float
    page_h: float
    x0: float
    y0: float
    square: float
    cols: int
    rows: int

    @property
    def pattern_w(self) -> float:
        return (self.cols + 1) * self.square

    @property
    def pattern_h(self) -> float:
        return (self.rows + 1) * self.square

    def squares(self):
        """Dark squares ``(x, y, size)`` in page millimetres."""
        for b in range(self.rows + 1):
            for a in range(self.cols + 1):
                if (a + b) % 2 == 0:
                    yield self.x0 + a * self.square, self.y0 + b * self.square, self.square


def layout(board: Board, paper: str = "A4") -> Layout:
    """Place ``board`` on the page; raise :class:`OutputError` when it does not fit."""
    key = paper.upper()
    if key not in PAPER_SIZES_MM:
        raise OutputError(f"unknown paper size {paper!r}; choose from {', '.join(PAPER_SIZES_MM)}")
    q = board.square * 1000.0
    pw, ph = (board.cols + 1) * q, (board.rows + 1) * q
    border = max(0.25 * q, PRINT_MARGIN_MM)
    need_w, need_h = pw + 2 * border, ph + 2 * border + CAPTION_MM
    short, long_ = PAPER_SIZES_MM[key]
    for W, H in ((short, long_), (long_, short)) if ph >= pw else ((long_, short), (short, long_)):
        if need_w <= W and need_h <= H:
            x0 = (W - pw) / 2
            y0 = (H - CAPTION_MM - ph) / 2
            return Layout(key, W, H, x0, y0, q, board.cols, board.rows)
    raise OutputError(
        f"board {board.spec} ({pw:.0f} x {ph:.0f} mm of squares plus a {border:.0f} mm white border and a caption) does not fit on {key}; "
        f"use a larger paper (--paper A3) or smaller squares"
    )


def _fmt(v: float) -> str:
    return f"{v:.4f}".rstrip("0").rstrip(".")


def _caption(board: Board) -> str:
    return (f"directfusion board {board.spec}: {board.cols} x {board.rows} inner corners, "
            f"{board.square * 1000:g} mm squares. Print at 100% (no scaling); the bar below is 100 mm.")


def board_svg(board: Board, paper: str = "A4") -> str:
    """The SVG text of a printable board."""
    L = layout(board, paper)
    parts = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{_fmt(L.page_w)}mm" height="{_fmt(L.page_h)}mm" '
        f'viewBox="0 0 {_fmt(L.page_w)} {_fmt(L.page_h)}" data-board="{board.spec}" data-square-mm="{_fmt(L.square)}">',
        f'<rect x="0" y="0" width="{_fmt(L.page_w)}" height="{_fmt(L.page_h)}" fill="#ffffff"/>',
        '<g id="squares" fill="#000000" shape-rendering="crispEdges">',
    ]
    for x, y, s in L.squares():
        parts.append(f'<rect x="{_fmt(x)}" y="{_fmt(y)}" width="{_fmt(s)}" height="{_fmt(s)}"/>')
    parts.append("</g>")
    ty = L.y0 + L.pattern_h + max(0.25 * L.square, PRINT_MARGIN_MM) + 3.2
    parts.append(f'<text x="{_fmt(PRINT_MARGIN_MM)}" y="{_fmt(ty)}" font-family="sans-serif" font-size="3.2">{_caption(board)}</text>')
    bar_y = ty + 1.5
    parts.append(f'<rect id="scale-100mm" x="{_fmt(PRINT_MARGIN_MM)}" y="{_fmt(bar_y)}" width="100" height="2" fill="#000000"/>')
    parts.append("</svg>")
    return "\n".join(parts) + "\n"


def board_pdf(board: Board, paper: str = "A4") -> bytes:
    """The PDF bytes of a printable board (matplotlib; the page is exactly the paper size)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    L = layout(board, paper)
    fig = plt.figure(figsize=(L.page_w / 25.4, L.page_h / 25.4))
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(0, L.page_w)
    ax.set_ylim(L.page_h, 0)
    ax.axis("off")
    for x, y, s in L.squares():
        ax.add_patch(Rectangle((x, y), s, s, facecolor="black", edgecolor="none", antialiased=False))
    ty = L.y0 + L.pattern_h + max(0.25 * L.square, PRINT_MARGIN_MM) + 3.2
    ax.text(PRINT_MARGIN_MM, ty, _caption(board), fontsize=8, va="baseline", family="sans-serif")
    ax.add_patch(Rectangle((PRINT_MARGIN_MM, ty + 1.5), 100, 2, facecolor="black", edgecolor="none"))
    buf = io.BytesIO()
    fig.savefig(buf, format="pdf", metadata={"Creator": "directfusion target", "CreationDate": None})
    plt.close(fig)
    return buf.getvalue()

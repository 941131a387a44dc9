"""Calibration boards: a plain checkerboard given by its inner corners and square size.

A board is addressed by

* a board file (YAML, schema ``directfusion.board/1``), e.g. ``targets/checkerboard-9x6-25mm.yaml``;
* the name of a board file shipped in :mod:`directfusion.targets` (``checkerboard-9x6-25mm``);
* an inline spec ``COLSxROWS@SQUARE`` (inner corners, square size in metres), e.g. ``9x6@0.025``.

Board frame: corner ``(i, j)`` (column ``i`` of ``cols``, row ``j`` of ``rows``) sits at
``(i * square, j * square, 0)``; corners are listed row by row, columns fastest, as OpenCV lists
them for ``patternSize = (cols, rows)``. The board's z axis points *into* the board, away from a
camera that sees its printed face. The square whose corners are ``0, 1, cols, cols + 1`` is dark
(that is how :func:`canonical_corner_order` resolves the board's 180° ambiguity).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import directfusion.targets as targets
from directfusion.errors import InputError, brief, positive_number
from directfusion.yamlfile import read_yaml_mapping

__all__ = ["Board", "BoardError", "load_board", "builtin_boards", "canonical_corner_order", "BOARD_SCHEMA"]

BOARD_SCHEMA = "directfusion.board/1"
_INLINE = re.compile(r"^\s*(\d+)\s*[xX]\s*(\d+)\s*@\s*([0-9]*\.?[0-9]+(?:[eE][-+]?\d+)?)\s*(mm|m)?\s*$")
_BOARD_KEYS = {"schema", "type", "name", "inner_corners", "square_m", "notes"}


# Inner corners a side: OpenCV's detectors need more than 2; more than 100 is no board anyone
# prints (the largest shipped is 17x12), and each extra corner costs every detection attempt.
CORNERS_RANGE = (3, 100)
# Square sizes: 1 mm (a board on a microscope slide is not what an RGB-D rig sees) to 1 m (a wall).
# A square outside these leaves the solver's scale ill-conditioned (1e-300 or 1e300 m is an SVD
# that does not converge) before it can say anything useful.
SQUARE_RANGE_M = (1e-3, 1.0)


class BoardError(InputError):
    """A board file or spec is malformed."""


@dataclass(frozen=True)
class Board:
    """A checkerboard with ``cols`` x ``rows`` inner corners and squares of ``square`` metres."""

    cols: int
    rows: int
    square: float
    name: str = ""

    def __post_init__(self):
        lo, hi = CORNERS_RANGE
        for k in ("cols", "rows"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise BoardError(f"board {k}: must be an integer (inner corners), got {brief(v)}")
            if not lo <= v <= hi:
                raise BoardError(f"board {k}: {v} inner corners; a checkerboard detector needs {lo} to {hi} a side")
            object.__setattr__(self, k, int(v))
        sq = positive_number(self.square, BoardError, "board square size must be a number in metres",
                             "board square size must be positive (metres)")
        lo_m, hi_m = SQUARE_RANGE_M
        if not lo_m <= sq <= hi_m:
            hint = f" (did you mean {sq:g}mm?)" if 1 < sq <= 1000 else ""
            raise BoardError(f"board square size {sq:g} m is outside {lo_m * 1000:g} mm to {hi_m:g} m{hint}")
        object.__setattr__(self, "square", sq)
        if not self.name:
            object.__setattr__(self, "name", self.spec)

    @property
    def n_corners(self) -> int:
        return self.cols * self.rows

    @property
    def pattern_size(self) -> tuple[int, int]:
        """``(cols, rows)``, OpenCV's ``patternSize``."""
        return (self.cols, self.rows)

    @property
    def spec(self) -> str:
        """The inline form ``COLSxROWS@SQUARE`` (metres)."""
        return f"{self.cols}x{self.rows}@{self.square:g}"

    @property
    def symmetric(self) -> bool:
        """True when a 180° turn of the board maps its colours onto themselves (cols + rows even).

        Such a board's corner order is ambiguous up to that turn; an asymmetric board (e.g. 9x6)
        fixes it from the square colours.
        """
        return (self.cols + self.rows) % 2 == 0

    @property
    def size_m(self) -> tuple[float, float]:
        """Width and height of the checkered area (all ``cols + 1`` x ``rows + 1`` squares), metres."""
        return ((self.cols + 1) * self.square, (self.rows + 1) * self.square)

    def object_points(self) -> np.ndarray:
        """Corner positions ``(cols * rows, 3)`` float64 in the board frame, row by row."""
        j, i = np.mgrid[0 : self.rows, 0 : self.cols]
        pts = np.stack([i.ravel() * self.square, j.ravel() * self.square, np.zeros(i.size)], axis=-1)
        return pts.astype(np.float64)

    def to_dict(self) -> dict[str, Any]:
        return {
            "schema": BOARD_SCHEMA,
            "type": "checkerboard",
            "name": self.name,
            "inner_corners": {"cols": self.cols, "rows": self.rows},
            "square_m": self.square,
        }


def _targets_dir() -> Path:
    return Path(targets.__file__).resolve().parent


def builtin_boards() -> dict[str, Path]:
    """Board files shipped in :mod:`directfusion.targets`, by name (file stem)."""
    return {p.stem: p for p in sorted(_targets_dir().glob("*.yaml"))}


def _board_from_file(path: Path) -> Board:
    doc = read_yaml_mapping(path, BoardError, "board file")
    if doc.get("schema") != BOARD_SCHEMA:
        raise BoardError(f"schema: expected {BOARD_SCHEMA!r}, got {brief(doc.get('schema'))}", path)
    unknown = set(doc) - _BOARD_KEYS
    if unknown:
        raise BoardError(f"unknown field(s) {', '.join(sorted(map(str, unknown)))}", path)
    if doc.get("type", "checkerboard") != "checkerboard":
        raise BoardError(f"type: only 'checkerboard' boards are supported, got {brief(doc.get('type'))}", path)
    ic = doc.get("inner_corners")
    if not isinstance(ic, dict) or "cols" not in ic or "rows" not in ic:
        raise BoardError("inner_corners: expected {cols: N, rows: M}", path)
    if "square_m" not in doc:
        raise BoardError("square_m: missing (square size in metres)", path)
    try:
        return Board(ic["cols"], ic["rows"], doc["square_m"], name=str(doc.get("name") or path.stem))
    except BoardError as e:
        raise BoardError(e.problem, path) from None


def load_board(spec: str | Path | Board) -> Board:
    """A :class:`Board` from a board file, a shipped board name or an inline ``COLSxROWS@SQUARE``."""
    if isinstance(spec, Board):
        return spec
    s = str(spec)
    m = _INLINE.match(s)
    if m:
        square = float(m.group(3)) * (0.001 if m.group(4) == "mm" else 1.0)
        return Board(int(m.group(1)), int(m.group(2)), square)
    p = Path(s).expanduser()
    if p.is_file():
        return _board_from_file(p)
    shipped = builtin_boards()
    if s in shipped:
        return _board_from_file(shipped[s])
    if p.suffix in (".yaml", ".yml") or "/" in s:
        raise BoardError("board file not found", p)
    raise BoardError(
        f"unknown board {s!r}: give a board file, COLSxROWS@SQUARE (inner corners, metres, e.g. 9x6@0.025) "
        f"or one of {', '.join(shipped) or '(none shipped)'}"
    )


def canonical_corner_order(corners: np.ndarray, board: Board, image: np.ndarray | None = None) -> np.ndarray:
    """Reorder detected corners ``(N, 2)`` into the board's canonical order.

    Detectors may start at any of the board's four outer corners. The canonical order has

    1. the board's front face towards the camera: the image of the column axis crossed with the
       image of the row axis is positive (``u`` right, ``v`` down); a mirrored order is flipped;
    2. for an asymmetric board, the squares with corners ``(i, j)``, ``i + j`` even dark; this needs
       the ``image`` (grey). For a symmetric board (or without an image) the order whose column
       axis points most to the right of the image is kept, consistent between nearby cameras.
    """
    c = np.asarray(corners, dtype=np.float64).reshape(board.rows, board.cols, 2)
    ex = c[:, -1] - c[:, 0]  # column axis, per row
    ey = c[-1, :] - c[0, :]  # row axis, per column
    a, b = ex.mean(0), ey.mean(0)
    if float(a[0] * b[1] - a[1] * b[0]) < 0:
        c = c[:, ::-1]
    if image is not None and not board.symmetric:
        centres = 0.25 * (c[:-1, :-1] + c[1:, :-1] + c[:-1, 1:] + c[1:, 1:])  # (rows-1, cols-1, 2)
        img = np.asarray(image)
        if img.ndim == 3:
            img = img.mean(axis=2)
        u = np.clip(np.round(centres[..., 0]).astype(int), 0, img.shape[1] - 1)
        v = np.clip(np.round(centres[..., 1]).astype(int), 0, img.shape[0] - 1)
        vals = img[v, u].astype(np.float64)
        jj, ii = np.mgrid[0 : board.rows - 1, 0 : board.cols - 1]
        even = (ii + jj) % 2 == 0
        if vals[even].mean() > vals[~even].mean():
            c = c[::-1, ::-1]
    elif (c[:, -1, 0] - c[:, 0, 0]).mean() < 0:
        c = c[::-1, ::-1]
    return c.reshape(-1, 2)

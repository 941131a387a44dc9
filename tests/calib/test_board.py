"""Boards: specs, files, shipped targets, canonical corner order."""

import numpy as np
import pytest

from directfusion.calib.board import Board, BoardError, builtin_boards, canonical_corner_order, load_board
from directfusion.fixtures.boards import render_board_image
from directfusion.camera import Intrinsics
from directfusion.geometry import make_T, so3_exp


def test_inline_specs():
    assert load_board("9x6@0.025") == Board(9, 6, 0.025)
    assert load_board("7X10@25mm").square == pytest.approx(0.025)
    assert load_board(" 9 x 6 @ 1 ").square == 1.0


def test_shipped_boards_load_by_name_and_file():
    shipped = builtin_boards()
    assert {"checkerboard-9x6-25mm", "checkerboard-7x10-25mm", "checkerboard-14x9-15mm", "checkerboard-17x12-12mm"} <= set(shipped)
    b = load_board("checkerboard-9x6-25mm")
    assert (b.cols, b.rows, b.square) == (9, 6, 0.025)
    assert load_board(shipped["checkerboard-7x10-25mm"]) == Board(7, 10, 0.025, name="checkerboard-7x10-25mm")


@pytest.mark.parametrize("spec,msg", [
    ("9x6", "unknown board"),
    ("1x6@0.02", "cols: 1 inner corners; a checkerboard detector needs 3 to 100 a side"),
    ("2x2@0.025", "cols: 2 inner corners"),
    ("9x101@0.025", "rows: 101 inner corners"),
    ("9x6@0", "square size must be positive"),
    ("9x6@1e-300", "square size 1e-300 m is outside 1 mm to 1 m"),
    ("9x6@1e300", r"square size 1e\+300 m is outside"),
    ("9x6@25", "did you mean 25mm?"),
    ("nosuch.yaml", "board file not found"),
])
def test_bad_specs(spec, msg):
    with pytest.raises(BoardError, match=msg):
        load_board(spec)


def test_bad_board_files(tmp_path):
    p = tmp_path / "b.yaml"
    p.write_text("schema: directfusion.board/1\ninner_corners: {cols: 9}\nsquare_m: 0.02\n")
    with pytest.raises(BoardError, match="inner_corners"):
        load_board(p)
    p.write_text("schema: directfusion.board/1\ninner_corners: {cols: 9, rows: 6}\nsquare_m: 0.02\ncolour: red\n")
    with pytest.raises(BoardError, match="unknown field"):
        load_board(p)
    p.write_text("schema: other\n")
    with pytest.raises(BoardError, match="schema"):
        load_board(p)


def test_object_points_row_major_cols_fastest():
    b = Board(3, 4, 0.1)
    np.testing.assert_allclose(b.object_points()[:6], [[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0, 0.1, 0], [0.1, 0.1, 0], [0.2, 0.1, 0]])
    np.testing.assert_allclose(b.object_points()[-1], [0.2, 0.3, 0])
    assert not Board(9, 6, 1).symmetric and Board(8, 6, 1).symmetric


def _view(board, T):
    k = Intrinsics(640, 480, 600, 600, 320, 240)
    img = render_board_image(k, board, T)
    p = board.object_points() @ T[:3, :3].T + T[:3, 3]
    return img, k.project(p)


@pytest.mark.parametrize("roll_deg", [0, 100, 180, 260])
def test_canonical_order_undoes_any_detector_start(roll_deg):
    board = Board(9, 6, 0.03)
    c = np.array([0.12, 0.075, 0])
    R = so3_exp([0.2, -0.3, np.radians(roll_deg)])
    T = make_T(R, np.array([0, 0, 0.7]) - R @ c)
    img, truth = _view(board, T)
    g = truth.reshape(board.rows, board.cols, 2)
    for variant in (g, g[::-1, ::-1], g[:, ::-1], g[::-1]):  # as found, 180°, and both mirrors
        out = canonical_corner_order(variant.reshape(-1, 2), board, img)
        np.testing.assert_allclose(out, truth)

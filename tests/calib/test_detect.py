"""Corner detection on rendered boards with exact corners, and its safety checks."""


import cv2
import numpy as np
import pytest

from directfusion.calib.board import load_board
from directfusion.calib.detect import (
    DetectionConfig,
    ImageRef,
    detect_corners,
    detect_images,
    find_any_board,
    irregular_corners,
)
from directfusion.fixtures.boards import render_board_views


@pytest.fixture(scope="module")
def views():
    return render_board_views(n_views=6, seed=5, noise=2.0, blur=0.6)


def _gray(img):
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


@pytest.mark.parametrize("detector", ["auto", "sb-first", "sb", "classic"])
def test_detected_corners_match_the_truth(views, detector):
    errs = []
    for cam in ("left", "rgb"):
        for k, img in enumerate(views.images[cam]):
            c, method, problem, win = detect_corners(_gray(img), views.board, DetectionConfig(detector=detector))
            if c is None:
                assert detector in ("sb", "classic"), problem  # one detector alone may miss a view
                continue
            errs.append(np.linalg.norm(c - views.corners[cam][k], axis=1))
    e = np.concatenate(errs)
    assert len(errs) >= 8
    assert np.sqrt(np.mean(e**2)) < 0.1 and e.max() < 0.35


def test_wide_subpixel_window_biases_small_squares():
    """OpenCV's tutorial window (11, 11), i.e. 23 x 23 px, reaches the neighbouring corners of a
    board seen at 0.8 m (13 px squares); the adapted window does not."""
    from directfusion.fixtures.boards import render_board_image
    from directfusion.geometry import make_T, so3_exp
    from directfusion.rig import load_rig

    k = load_rig("d415-paper").intrinsics("left")
    board = load_board("checkerboard-9x6-25mm")
    R = so3_exp([0.35, 0.3, 0.1])
    T = make_T(R, np.array([0.0, 0.0, 1.1]) - R @ np.array([0.1, 0.0625, 0]))
    g = render_board_image(k, board, T, noise=1.5, blur=0.5)
    ours, *_ = detect_corners(g, board)
    wide, *_ = detect_corners(g, board, DetectionConfig(subpix_window=11, check_larger=False))
    truth = k.project(board.object_points() @ T[:3, :3].T + T[:3, 3])
    e_ours = np.sqrt(np.mean(np.sum((ours - truth) ** 2, -1)))
    e_wide = np.inf if wide is None else np.sqrt(np.mean(np.sum((wide - truth) ** 2, -1)))
    assert e_ours < 0.1 and e_wide > 3 * e_ours


@pytest.mark.slow
def test_smaller_declared_board_is_refused(views):
    g = _gray(views.images["rgb"][0])
    b = views.board
    smaller = load_board(f"{b.cols - 1}x{b.rows}@{b.square}")
    c, _, problem, _ = detect_corners(g, smaller)
    assert c is None and problem  # with the board's white margin no sub-board is found at all
    assert find_any_board(g, smaller) == (b.cols, b.rows)
    squares = load_board(f"{b.cols + 1}x{b.rows + 1}@{b.square}")  # counted squares, not inner corners
    assert detect_corners(g, squares)[0] is None and find_any_board(g, squares) == (b.cols, b.rows)


def test_irregular_grid_is_flagged():
    b = load_board("9x6@0.02")
    j, i = np.mgrid[0:6, 0:9]
    c = np.stack([100 + 25.0 * i, 80 + 25.0 * j], -1).reshape(-1, 2)
    assert irregular_corners(c, b).size == 0
    c[20] += [7, -4]
    assert 20 in irregular_corners(c, b)


def test_parallel_detection_keeps_order_and_reports_problems(tmp_path, views):
    refs = []
    for k, img in enumerate(views.images["left"][:4]):
        p = tmp_path / f"v{k}.png"
        cv2.imwrite(str(p), img)
        refs.append(ImageRef("left", p.stem, p))
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((480, 640), 128, np.uint8))
    refs += [ImageRef("left", "broken", bad), ImageRef("left", "blank", blank)]
    dets = detect_images(refs, views.board, DetectionConfig(workers=2))
    assert [d.ref.key for d in dets] == [r.key for r in refs]
    assert all(d.ok for d in dets[:4])
    assert dets[4].problem.startswith("unreadable") and "broken.png" not in dets[4].problem
    assert "no 17x12 checkerboard found" in dets[5].problem
    for d, k in zip(dets[:4], range(4)):
        assert np.abs(d.corners - views.corners["left"][k]).max() < 0.35


def test_both_detectors_agree_after_refinement(views):
    """Where both find the board, SB's and the classic detector's refined corners coincide."""
    for cam in ("left", "rgb"):
        for img in views.images[cam]:
            g = _gray(img)
            a = detect_corners(g, views.board, DetectionConfig(detector="sb"))[0]
            b = detect_corners(g, views.board, DetectionConfig(detector="classic"))[0]
            if a is not None and b is not None:
                assert np.abs(a - b).max() < 0.06  # image noise 2 grey levels; 0.001 px on clean real images

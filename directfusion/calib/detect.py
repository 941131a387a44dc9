"""Checkerboard corner detection with OpenCV, in parallel over images.

Per image, two OpenCV detectors: ``cv2.findChessboardCornersSB`` (normalised image, then the
image as it is: each finds boards the other misses) and
``cv2.findChessboardCorners`` (adaptive threshold); whichever finds the board, its corners are
then refined with ``cv2.cornerSubPix``, whose half window adapts to the corner spacing in the
image unless fixed (a window reaching the neighbouring corners biases them: OpenCV's tutorial
``(11, 11)`` on 15 px squares moves corners by pixels). On rendered boards with exact corners, SB
alone is off by 0.2-0.3 px RMS; either detector followed by the adapted ``cornerSubPix`` by
0.05 px, and the two refined results agree where both find the board (to 0.001 px on OpenCV's
sample and the D435i set, to a few hundredths of a pixel on noisy renders). ``detector="auto"`` therefore runs the
classic detector first (an order of magnitude faster) and SB only where the classic one
fails or its refined grid is irregular; ``"sb-first"`` is the other order (same corners, slower).

Corners are returned in the board's canonical order (:func:`~directfusion.calib.board.canonical_corner_order`).
A detection is refused when the checkerboard visibly continues beyond the corners found (the
board has more inner corners than the board spec says). When no image shows the board, the
detector looks for *any* checkerboard so the error can name the size it saw.

OpenCV releases the GIL, so a thread pool parallelises detection.
"""

from __future__ import annotations

import logging
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

from directfusion.calib.board import Board, canonical_corner_order
from directfusion.calib.zhang import homographies
from directfusion.config import option, validated
from directfusion.errors import DirectFusionError
from directfusion.io.images import read_gray

log = logging.getLogger(__name__)

__all__ = ["DetectionConfig", "ImageRef", "Detection", "detect_corners", "detect_images", "find_any_board"]

_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 0.001)
#: detector option -> the order in which the OpenCV detectors are tried
DETECTORS = {"auto": ("classic", "sb"), "sb-first": ("sb", "classic"), "sb": ("sb",), "classic": ("classic",)}


@dataclass
@validated
class DetectionConfig:
    """Corner detection settings.

    Attributes:
        detector: ``auto`` (classic, then SB where it fails), ``sb-first`` (SB, then classic),
            ``sb`` or ``classic`` (one detector only).
        subpix_window: ``cornerSubPix`` half window in px (the window is ``2 w + 1`` wide); 0 adapts
            it to the corner spacing (0.3 x the smallest spacing, 3..10 px).
        workers: threads for detection (0: one per CPU core).
        check_larger: refuse detections where the checkerboard continues beyond the corners found.
    """

    detector: str = option("auto", choices=DETECTORS)
    subpix_window: int = option(0, ge=0)
    workers: int = option(0, ge=0)
    check_larger: bool = True


@dataclass(frozen=True)
class ImageRef:
    """One calibration image: its camera, its pairing key (file stem) and its path."""

    camera: str
    key: str
    path: Path


@dataclass
class Detection:
    """The outcome for one image.

    Attributes:
        ref: the image.
        size: ``(width, height)``, None when unreadable.
        corners: ``(N, 2)`` float64 canonical-order corners, None when rejected.
        method: ``sb`` or ``classic`` when found.
        problem: why the image gives no corners (unreadable, no board, ...), None when found.
        subpix_window: the ``cornerSubPix`` half window used.
    """

    ref: ImageRef
    size: tuple[int, int] | None = None
    corners: np.ndarray | None = None
    method: str | None = None
    problem: str | None = None
    subpix_window: int | None = None

    @property
    def ok(self) -> bool:
        return self.corners is not None


def _min_spacing(corners: np.ndarray, board: Board) -> float:
    c = corners.reshape(board.rows, board.cols, 2)
    dx = np.linalg.norm(np.diff(c, axis=1), axis=-1)
    dy = np.linalg.norm(np.diff(c, axis=0), axis=-1)
    return float(min(dx.min(), dy.min()))


def _continues_beyond(gray: np.ndarray, corners: np.ndarray, board: Board) -> list[str]:
    """Sides of the corner grid beyond which the checkerboard goes on (more inner corners than declared).

    The first ring of squares outside the inner corners is always checkered; on a board of the
    declared size the second ring is its white margin. The second ring's square centres are
    mapped into the image by the board-to-image homography of the corners; where their
    intensities alternate in phase with the checker pattern, with at least half the board's
    contrast, the board is larger than declared.
    """
    q = board.square
    obj = board.object_points()[:, :2] / q  # board units = squares
    H = homographies(obj[None], corners[None])[0]
    img = cv2.blur(gray, (3, 3)).astype(np.float32)
    h, w = gray.shape

    def sample(XY: np.ndarray) -> np.ndarray:
        p = np.column_stack([XY, np.ones(len(XY))]) @ H.T
        uv = p[:, :2] / p[:, 2:3]
        u = np.round(uv[:, 0]).astype(int)
        v = np.round(uv[:, 1]).astype(int)
        out = np.full(len(XY), np.nan, np.float32)
        inside = (p[:, 2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        out[inside] = img[v[inside], u[inside]]
        return out

    def dark_sign(XY: np.ndarray) -> np.ndarray:
        return np.where((np.floor(XY[:, 0]) + np.floor(XY[:, 1])) % 2 == 0, 1.0, -1.0)

    ii, jj = np.meshgrid(np.arange(board.cols - 1) + 0.5, np.arange(board.rows - 1) + 0.5)
    inner = np.column_stack([ii.ravel(), jj.ravel()])
    s_in, e_in = sample(inner), dark_sign(inner)
    ok = np.isfinite(s_in)
    if ok.sum() < 4:
        return []
    # signed: positive when the squares of even parity are dark (always, for an asymmetric board in
    # canonical order; either sign for a symmetric one); a continuation of the pattern has the same sign
    contrast = float(np.mean(-(s_in[ok] - s_in[ok].mean()) * e_in[ok]) * 2)
    if abs(contrast) < 10:
        return []
    xs = np.arange(board.cols - 1) + 0.5
    ys = np.arange(board.rows - 1) + 0.5
    rings = {
        "top": np.column_stack([xs, np.full_like(xs, -1.5)]),
        "bottom": np.column_stack([xs, np.full_like(xs, board.rows + 0.5)]),
        "left": np.column_stack([np.full_like(ys, -1.5), ys]),
        "right": np.column_stack([np.full_like(ys, board.cols + 0.5), ys]),
    }
    sides = []
    for name, XY in rings.items():
        s, e = sample(XY), dark_sign(XY)
        ok = np.isfinite(s)
        if ok.sum() < 3:
            continue
        amp = float(np.mean(-(s[ok] - s[ok].mean()) * e[ok]) * 2)
        if amp * np.sign(contrast) > 0.5 * abs(contrast):
            sides.append(name)
    return sides


def irregular_corners(corners: np.ndarray, board: Board, tol: float = 0.3) -> np.ndarray:
    """Indices of corners that break the grid: a second difference along a row or column larger than
    ``tol`` x the local corner spacing (perspective and lens distortion bend the grid far less)."""
    c = corners.reshape(board.rows, board.cols, 2)
    bad = np.zeros((board.rows, board.cols), dtype=bool)
    for axis in (0, 1):
        n = c.shape[axis]
        if n < 3:
            continue
        a = np.moveaxis(c, axis, 0)
        d2 = np.linalg.norm(a[:-2] - 2 * a[1:-1] + a[2:], axis=-1)
        spacing = 0.5 * (np.linalg.norm(a[1:-1] - a[:-2], axis=-1) + np.linalg.norm(a[2:] - a[1:-1], axis=-1))
        b = d2 > tol * np.maximum(spacing, 1e-9)
        m = np.zeros(a.shape[:2], dtype=bool)
        m[1:-1] |= b
        m[:-2] |= b
        m[2:] |= b
        bad |= np.moveaxis(m, 0, axis)
    return np.flatnonzero(bad.ravel())


def _find(gray: np.ndarray, board: Board, method: str):
    if method == "sb":
        # with and without normalisation: each finds boards the other misses (strong tilts, low contrast)
        for flags in (cv2.CALIB_CB_NORMALIZE_IMAGE, 0):
            ok, c = cv2.findChessboardCornersSB(gray, board.pattern_size, flags=flags)
            if ok:
                return c
        return None
    else:
        ok, c = cv2.findChessboardCorners(gray, board.pattern_size,
                                          flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    return c if ok else None


def _refine(gray: np.ndarray, found: np.ndarray, board: Board, config: DetectionConfig) -> tuple[np.ndarray, int]:
    corners = found.reshape(-1, 2).astype(np.float32)
    spacing = _min_spacing(corners.astype(np.float64), board)
    win = config.subpix_window or int(np.clip(np.floor(0.3 * spacing), 3, 10))
    refined = cv2.cornerSubPix(gray, corners.reshape(-1, 1, 2).copy(), (win, win), (-1, -1), _SUBPIX_CRITERIA)
    return refined.reshape(-1, 2).astype(np.float64), win


def detect_corners(gray: np.ndarray, board: Board, config: DetectionConfig = DetectionConfig()) -> tuple[np.ndarray | None, str | None, str | None, int | None]:
    """Corners of ``board`` in a grey image ``(H, W)`` uint8.

    Returns ``(corners (N, 2) | None, method, problem, subpix_window)``. A detection whose refined
    grid is irregular (:func:`irregular_corners`) is replaced by the other detector's, or refused.
    """
    if gray.ndim != 2 or gray.dtype != np.uint8:
        raise ValueError(f"detect_corners: expected a (H, W) uint8 image, got {gray.shape} {gray.dtype}")
    methods = DETECTORS[config.detector]
    problem = f"no {board.cols}x{board.rows} checkerboard found"
    for method in methods:
        found = _find(gray, board, method)
        if found is None:
            continue
        corners, win = _refine(gray, found, board, config)
        if not np.all(np.isfinite(corners)):
            problem = "corner refinement failed"
            continue
        bad = irregular_corners(corners, board)
        if bad.size:
            problem = f"irregular corner grid after refinement (corner {int(bad[0])} of {board.n_corners} misplaced)"
            continue
        return _checked(gray, corners, board, config, method, win)
    return None, None, problem, None


def _checked(gray: np.ndarray, corners: np.ndarray, board: Board, config: DetectionConfig, method: str, win: int):
    corners = canonical_corner_order(corners, board, gray)
    if config.check_larger:
        sides = _continues_beyond(gray, corners, board)
        if sides:
            return None, method, (
                f"the checkerboard continues beyond the {board.cols}x{board.rows} inner corners found "
                f"({', '.join(sides)}): the board has more inner corners than {board.spec} says"
            ), win
    return corners, method, None, win


def find_any_board(gray: np.ndarray, board: Board) -> tuple[int, int] | None:
    """Inner-corner size ``(cols, rows)`` of a board near ``board``'s size that the image shows.

    Only used to explain a board that was not found: tries the sizes one corner off in either
    direction (counting squares instead of inner corners gives ``cols + 1 x rows + 1``), largest
    first, with OpenCV's classic detector.
    """
    c0, r0 = board.cols, board.rows
    cands = {(c, r) for c in (c0 - 1, c0, c0 + 1) for r in (r0 - 1, r0, r0 + 1) if (c, r) != (c0, r0) and min(c, r) >= 2}
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    for c, r in sorted(cands, key=lambda s: (-s[0] * s[1], s)):
        ok, _ = cv2.findChessboardCorners(gray, (c, r), flags=flags)
        if ok:
            return (c, r)
    return None


def _detect_one(ref: ImageRef, board: Board, config: DetectionConfig) -> Detection:
    try:
        gray = read_gray(ref.path)
    except DirectFusionError as e:
        return Detection(ref, problem=f"unreadable: {e.problem}")
    det = Detection(ref, size=(int(gray.shape[1]), int(gray.shape[0])))
    corners, method, problem, win = detect_corners(gray, board, config)
    det.corners, det.method, det.problem, det.subpix_window = corners, method, problem, win
    return det


def detect_images(
    refs: Sequence[ImageRef],
    board: Board,
    config: DetectionConfig = DetectionConfig(),
    progress: Callable[[Detection], None] | None = None,
) -> list[Detection]:
    """Detect ``board`` in every image (thread pool); results in the order of ``refs``."""
    workers = config.workers or os.cpu_count() or 1
    workers = max(1, min(workers, len(refs)))
    out: list[Detection] = []
    if workers == 1:
        for r in refs:
            d = _detect_one(r, board, config)
            out.append(d)
            if progress:
                progress(d)
        return out
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for d in pool.map(lambda r: _detect_one(r, board, config), refs):
            out.append(d)
            if progress:
                progress(d)
    return out

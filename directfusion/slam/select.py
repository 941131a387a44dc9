"""Pixel selection: a fixed budget of high-gradient pixels with valid depth, spread over the image.

As DSO does, the image is cut into square cells, about one per point of the budget, and each cell
contributes its strongest pixel when that pixel is strong enough and has depth. The cells are
sized for the share of the image that has depth, so that the budget is met where depth is; when
more cells qualify than the budget allows, the strongest win. A pixel is never chosen twice.
"""

from __future__ import annotations

import cv2
import numpy as np

from directfusion.errors import TrackingError

__all__ = ["select_pixels", "cell_maxima"]


def cell_maxima(score: np.ndarray, cell: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-cell maxima of a ``(H, W)`` score: ``(flat_index, value)`` per cell, ``(C,)`` each.

    Cells are ``cell x cell`` from the top-left corner; the last row/column of cells may be
    partial (padded with ``-inf``, never chosen).
    """
    h, w = score.shape
    hc, wc = -(-h // cell), -(-w // cell)
    if hc * cell != h or wc * cell != w:
        padded = np.full((hc * cell, wc * cell), -np.inf, dtype=np.float32)
        padded[:h, :w] = score
    else:
        padded = score
    blocks = padded.reshape(hc, cell, wc, cell).transpose(0, 2, 1, 3).reshape(hc * wc, cell * cell)
    k = blocks.argmax(1)
    val = blocks[np.arange(len(k)), k]
    by, bx = np.divmod(np.arange(hc * wc), wc)
    ky, kx = np.divmod(k, cell)
    v = by * cell + ky
    u = bx * cell + kx
    inside = (v < h) & (u < w)
    flat = np.where(inside, np.minimum(v, h - 1) * w + np.minimum(u, w - 1), 0)
    return flat, np.where(inside, val, -np.inf).astype(np.float32)


def select_pixels(
    grad_mag: np.ndarray,
    valid: np.ndarray,
    budget: int,
    min_grad: float = 0.0,
    margin: int = 2,
    fill: float | None = None,
) -> np.ndarray:
    """Choose up to ``budget`` pixels of high gradient with valid depth, spread over the image.

    Args:
        grad_mag: ``(H, W)`` float32 gradient magnitude (any non-negative score).
        valid: ``(H, W)`` bool or uint8, pixels that may be chosen (valid depth).
        budget: maximum number of pixels.
        min_grad: pixels weaker than this are never chosen.
        margin: pixels closer than this to the border are never chosen.
        fill: expected share of cells that hold a valid pixel (default: the share of valid
            pixels); the cells are made smaller by that factor so that the budget is met.

    Returns:
        ``(N, 2)`` int64 pixel coordinates ``(u, v)``, ``N <= budget``, sorted by row then column.
    """
    if grad_mag.ndim != 2 or valid.shape != grad_mag.shape:
        raise TrackingError(f"select_pixels: expected matching (H, W) arrays, got {grad_mag.shape} and {valid.shape}")
    if budget <= 0:
        return np.zeros((0, 2), np.int64)
    h, w = grad_mag.shape
    mask = valid.view(np.uint8) if valid.dtype == np.bool_ else (valid != 0).astype(np.uint8)
    score = cv2.bitwise_and(grad_mag.astype(np.float32, copy=False), grad_mag.astype(np.float32, copy=False), mask=mask)
    if margin > 0:
        score[:margin] = 0.0
        score[-margin:] = 0.0
        score[:, :margin] = 0.0
        score[:, -margin:] = 0.0
    if fill is None:
        fill = float(cv2.countNonZero(mask)) / (h * w)
    fill = min(max(fill, 0.02), 1.0)
    cell = max(1, int(np.sqrt(h * w * fill / budget)))
    flat, val = cell_maxima(score, cell)
    keep = val > max(min_grad, 0.0)
    chosen, val = flat[keep], val[keep]
    if len(chosen) > budget:  # keep the strongest
        chosen = chosen[np.argpartition(-val, budget - 1)[:budget]]
    chosen = np.sort(chosen)
    v, u = np.divmod(chosen, w)
    return np.stack([u, v], axis=1).astype(np.int64)

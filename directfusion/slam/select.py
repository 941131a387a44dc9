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
from directfusion.jit import kernel

__all__ = ["select_pixels", "cell_maxima"]


@kernel
def cell_maxima(grad: np.ndarray, mask: np.ndarray, margin: int, cell: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-cell maxima of the score ``grad`` where ``mask`` is set: ``(flat_index, value)``, ``(C,)`` each.

    The score is ``grad`` (``(H, W)`` float32) where ``mask`` (``(H, W)`` uint8) is non-zero and
    at least ``margin`` pixels from the border, else 0. Cells are ``cell x cell`` from the
    top-left corner, in row-major order; the last row/column of cells may be partial. Each cell
    gives its first (row-major) strongest pixel; a cell holding a NaN score gives its first NaN,
    as ``argmax`` does, so it never passes a threshold. One pass over the image instead of a
    masked copy, a padded copy and a reshaped ``argmax``.
    """
    h, w = grad.shape
    hc, wc = -(-h // cell), -(-w // cell)
    flat = np.empty(hc * wc, np.int64)
    val = np.empty(hc * wc, np.float32)
    zero = np.float32(0.0)
    for by in range(hc):
        for bx in range(wc):
            best_i = by * cell * w + bx * cell
            best = np.float32(-np.inf)
            first = True
            for v in range(by * cell, min(by * cell + cell, h)):
                rim_v = v < margin or v >= h - margin
                for u in range(bx * cell, min(bx * cell + cell, w)):
                    if rim_v or u < margin or u >= w - margin or mask[v, u] == 0:
                        s = zero
                    else:
                        s = grad[v, u]
                    if s != s:  # NaN: argmax stops at the first one
                        best, best_i = s, v * w + u
                        break
                    if first or s > best:
                        best, best_i, first = s, v * w + u, False
                if best != best:
                    break
            c = by * wc + bx
            flat[c] = best_i
            val[c] = best
    return flat, val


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
    mask = np.ascontiguousarray(valid.view(np.uint8) if valid.dtype == np.bool_ else (valid != 0).astype(np.uint8))
    if fill is None:
        fill = float(cv2.countNonZero(mask)) / (h * w)
    fill = min(max(fill, 0.02), 1.0)
    cell = max(1, int(np.sqrt(h * w * fill / budget)))
    flat, val = cell_maxima(np.ascontiguousarray(grad_mag, dtype=np.float32), mask, margin, cell)
    keep = val > max(min_grad, 0.0)
    chosen, val = flat[keep], val[keep]
    if len(chosen) > budget:  # keep the strongest
        chosen = chosen[np.argpartition(-val, budget - 1)[:budget]]
    chosen = np.sort(chosen)
    v, u = np.divmod(chosen, w)
    return np.stack([u, v], axis=1).astype(np.int64)

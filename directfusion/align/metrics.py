"""Figures comparing registered depth images (criterion 2 of issue 4 and ``bench/align.py``)."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["agreement", "error_against_truth"]


def agreement(test: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    """How ``test`` (uint16, registered) agrees with ``ref`` (uint16, e.g. ``exact``), same grid.

    * ``equal``: share of all pixels with identical values (holes included);
    * ``equal_where_both``: share of pixels valid in both with identical values;
    * ``within_1mm_where_both``: share of those within 1 unit (1 mm at a D4xx's 0.001 m scale);
    * ``within_1px``: share of ``ref``'s valid pixels where ``test`` has a value within 1 unit at
      that pixel or one of its 8 neighbours (a position error of at most 1 pixel);
    * ``coverage_ratio``: valid pixels of ``test`` / valid pixels of ``ref``.
    """
    t = test.astype(np.int32)
    r = ref.astype(np.int32)
    both = (t > 0) & (r > 0)
    rv = r > 0
    near = np.zeros(r.shape, bool)
    padded = np.pad(t, 1)
    H, W = r.shape
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            s = padded[1 + dy : 1 + dy + H, 1 + dx : 1 + dx + W]
            near |= (s > 0) & (np.abs(s - r) <= 1)
    nb = max(int(both.sum()), 1)
    return {
        "equal": float((t == r).mean()),
        "equal_where_both": float((t[both] == r[both]).sum() / nb),
        "within_1mm_where_both": float((np.abs(t[both] - r[both]) <= 1).sum() / nb),
        "within_1px": float(near[rv].mean()) if rv.any() else 0.0,
        "coverage_ratio": float((t > 0).sum() / max(int(rv.sum()), 1)),
    }


def error_against_truth(registered: np.ndarray, truth_m: np.ndarray, depth_scale: float,
                        edge_px: int = 0) -> dict[str, float]:
    """Error (mm) of a registered depth image against the exact depth (metres) on the same grid.

    Statistics over pixels valid in both; ``edge_px`` > 0 leaves out pixels within that many
    pixels of a depth discontinuity in the truth (> 5 cm jump), where a 1-pixel shift dominates.
    """
    z = registered.astype(np.float64) * depth_scale
    tr = truth_m.astype(np.float64)
    valid = (registered > 0) & (tr > 0) & np.isfinite(tr)
    if edge_px:
        gy = np.abs(np.diff(tr, axis=0, prepend=tr[:1]))
        gx = np.abs(np.diff(tr, axis=1, prepend=tr[:, :1]))
        edge = ((gx > 0.05) | (gy > 0.05)).astype(np.uint8)
        edge = cv2.dilate(edge, np.ones((2 * edge_px + 1, 2 * edge_px + 1), np.uint8)) > 0
        valid &= ~edge
    e = np.abs(z[valid] - tr[valid]) * 1000.0
    if e.size == 0:
        return {"pixels": 0, "coverage": 0.0}
    return {
        "pixels": int(e.size),
        "coverage": float((registered > 0).sum() / max(int((tr > 0).sum()), 1)),
        "mean_mm": float(e.mean()),
        "median_mm": float(np.median(e)),
        "p95_mm": float(np.percentile(e, 95)),
        "within_1mm": float((e <= 1.0).mean()),
        "within_1cm": float((e <= 10.0).mean()),
    }

"""The z-buffer splatting equals a plain per-pixel loop (min depth wins, clipping, empty rectangles)."""

from __future__ import annotations

import numpy as np
import pytest

from directfusion.align.raster import INT32_MIN, ZBuffer


def _loop_rects(shape, x0, y0, x1, y1, d):
    H, W = shape
    out = np.zeros(shape, np.uint16)
    for a, b, c, e, z in zip(x0.tolist(), y0.tolist(), x1.tolist(), y1.tolist(), d.tolist()):
        if not z:
            continue
        for y in range(max(b, 0), min(e, H - 1) + 1):
            for x in range(max(a, 0), min(c, W - 1) + 1):
                out[y, x] = z if out[y, x] == 0 else min(out[y, x], z)
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rects_equal_a_pixel_loop(seed):
    rng = np.random.default_rng(seed)
    H, W, n = 23, 31, 400
    x0 = rng.integers(-6, W + 6, n).astype(np.int32)
    y0 = rng.integers(-6, H + 6, n).astype(np.int32)
    w = rng.choice([0, 1, 1, 2, 2, 3, 5, -1], n)
    h = rng.choice([0, 1, 1, 2, 2, 3, 7, -2], n)
    x1 = (x0 + w).astype(np.int32)
    y1 = (y0 + h).astype(np.int32)
    d = rng.integers(0, 65536, n).astype(np.uint16)
    d[:5] = 65535
    d[5:10] = 1
    # librealsense's NaN/overflow corner (INT32_MIN) on either side
    x0[10], x1[11], y0[12] = INT32_MIN, INT32_MIN, INT32_MIN
    want = _loop_rects((H, W), x0, y0, x1, y1, d)
    zb = ZBuffer(H, W, max_class=3)
    got = zb.rects(x0, y0, x1, y1, d, w_lo=1, h_lo=1, n_classes=2)
    assert np.array_equal(got, want)
    got0 = ZBuffer(H, W, max_class=3).rects(x0, y0, x1, y1, d, w_lo=0, h_lo=0, n_classes=3)
    assert np.array_equal(got0, want)


def test_points_min_wins_and_outside_is_dropped():
    zb = ZBuffer(4, 5)
    x = np.array([0, 0, 4, 5, -1, 2, 2])
    y = np.array([0, 0, 3, 0, 0, 9, 1])
    d = np.array([700, 300, 65535, 9, 9, 9, 0], np.uint16)
    out = zb.points(x, y, d)
    want = np.zeros((4, 5), np.uint16)
    want[0, 0], want[3, 4] = 300, 65535
    assert np.array_equal(out, want)
    # repeated calls reuse buffers without leaking values
    assert np.array_equal(zb.points(x[:0], y[:0], d[:0]), np.zeros((4, 5), np.uint16))

"""Pyramids (pixel-centre consistency, NaN depth), gradients, normals and pixel selection."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from directfusion.camera import Intrinsics
from directfusion.errors import TrackingError
from directfusion.slam.keyframe import refine_children, surface_normals
from directfusion.slam.pyramid import (
    PYRAMID_METHODS,
    block_spread,
    depth_pyramid,
    image_gradients,
    intensity_pyramid,
    pyramid_intrinsics,
)
from directfusion.slam.select import cell_maxima, select_pixels

K0 = Intrinsics(640, 480, 517.3, 516.5, 318.6, 255.3)


def ramp(h=480, w=640, a=0.001, b=0.0007, c=0.1):
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return (a * u + b * v + c).astype(np.float32), (a, b, c)


def test_pyramid_intrinsics_are_scaled_intrinsics():
    levels = pyramid_intrinsics(K0, 4)
    for l, k in enumerate(levels):
        ref = K0.scaled(0.5**l)
        assert (k.width, k.height) == (640 >> l, 480 >> l)
        np.testing.assert_allclose([k.fx, k.fy, k.cx, k.cy], [ref.fx, ref.fy, ref.cx, ref.cy], atol=1e-12)


@pytest.mark.parametrize("method", PYRAMID_METHODS)
def test_pyramid_levels_follow_the_pixel_centre_convention(method):
    """On a linear image, level-l pixel x holds I0 at 2^l x + (2^l - 1) / 2, what scaled() assumes."""
    img, (a, b, c) = ramp()
    pyr = intensity_pyramid(img, 4, method)
    for l, g in enumerate(pyr):
        assert g.shape == (480 >> l, 640 >> l) and g.dtype == np.float32
        s = 2.0**l
        v, u = np.mgrid[0 : g.shape[0], 0 : g.shape[1]].astype(np.float64)
        expect = a * (s * u + (s - 1) / 2) + b * (s * v + (s - 1) / 2) + c
        m = 3  # kornia blurs with reflected borders: compare the interior
        np.testing.assert_allclose(g[m:-m, m:-m], expect[m:-m, m:-m], atol=2e-5)


def test_unknown_pyramid_method_and_tiny_image():
    img, _ = ramp(32, 32)
    with pytest.raises(TrackingError, match="unknown pyramid method"):
        intensity_pyramid(img, 2, "magic")
    with pytest.raises(TrackingError, match="too small"):
        intensity_pyramid(img, 5)


def test_depth_pyramid_means_blocks_and_propagates_holes():
    d = np.full((8, 8), 2.0, np.float32)
    d[0:2, 0:2] = [[1.0, 2.0], [3.0, 4.0]]
    d[4, 5] = np.nan
    pyr = depth_pyramid(d, 3)
    assert pyr[1][0, 0] == pytest.approx(2.5)
    assert np.isnan(pyr[1][2, 2]) and np.isnan(pyr[2][1, 1])
    assert pyr[1][3, 3] == 2.0
    assert pyr[2][0, 0] == pytest.approx((2.5 + 3 * 2.0) / 4)
    spread = block_spread(pyr[0], np.array([[0, 0], [3, 3]]))
    np.testing.assert_allclose(spread, [3.0 / 2.5, 0.0])


def test_image_gradients_of_a_ramp():
    img, (a, b, _) = ramp(20, 30)
    gx, gy = image_gradients(img)
    np.testing.assert_allclose(gx[1:-1, 1:-1], a, rtol=1e-4)
    np.testing.assert_allclose(gy[1:-1, 1:-1], b, rtol=1e-4)
    assert np.all(gx[:, 0] == 0) and np.all(gy[0] == 0)


def test_surface_normals_of_a_tilted_plane():
    k = Intrinsics(80, 60, 60.0, 60.0, 39.5, 29.5)
    n_true = np.array([0.3, -0.2, -1.0])
    n_true /= np.linalg.norm(n_true)
    v, u = np.mgrid[0:60, 0:80].astype(np.float64)
    rays = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], -1)
    depth = (-2.0 / (rays @ n_true)).astype(np.float32)  # plane n . X = -2
    uv = np.array([[10, 10], [40, 30], [70, 50]])
    pts = rays[uv[:, 1], uv[:, 0]] * depth[uv[:, 1], uv[:, 0], None]
    n = surface_normals(pts, uv, depth, k)
    np.testing.assert_allclose(n, np.tile(n_true, (3, 1)), atol=2e-3)
    assert np.all((n * pts).sum(1) < 0)  # facing the camera
    depth[30, 41] = np.nan
    assert np.all(surface_normals(pts, uv, depth, k)[1] == 0)


def test_cell_maxima_partial_cells():
    s = np.arange(35, dtype=np.float32).reshape(5, 7)
    flat, val = cell_maxima(s, np.ones(s.shape, np.uint8), 0, 3)
    assert len(flat) == 2 * 3
    # the maximum of each cell is its bottom-right valid pixel on an increasing image
    expect = [2 * 7 + 2, 2 * 7 + 5, 2 * 7 + 6, 4 * 7 + 2, 4 * 7 + 5, 4 * 7 + 6]
    np.testing.assert_array_equal(flat, expect)
    np.testing.assert_array_equal(val, np.array(expect, np.float32))


def reference_cell_maxima(grad, mask, margin, cell):
    """The numpy code the kernel replaced: masked copy, zeroed rim, -inf padding, reshaped argmax."""
    score = cv2.bitwise_and(grad, grad, mask=mask)
    if margin > 0:
        score[:margin] = 0.0
        score[-margin:] = 0.0
        score[:, :margin] = 0.0
        score[:, -margin:] = 0.0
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


@pytest.mark.parametrize("shape,cell,margin", [((120, 160), 7, 2), ((61, 83), 5, 0), ((48, 64), 8, 3), ((30, 40), 1, 2)])
def test_cell_maxima_matches_the_numpy_reference_exactly(shape, cell, margin):
    """Bit-identical to the numpy code it replaced, ties, NaN, -inf, -0.0 and partial cells included."""
    rng = np.random.default_rng(cell)
    # quantised scores: many ties within a cell, where the first (row-major) must win
    grad = (np.round(rng.random(shape) * 8) / 8).astype(np.float32)
    grad[rng.random(shape) < 0.01] = np.nan
    grad[rng.random(shape) < 0.01] = -np.inf
    grad[rng.random(shape) < 0.01] = -0.0
    grad[:cell, :cell] = -np.inf  # a cell with nothing in it
    mask = (rng.random(shape) > 0.3).astype(np.uint8)
    flat, val = cell_maxima(grad, mask, margin, cell)
    ref_flat, ref_val = reference_cell_maxima(grad, mask, margin, cell)
    np.testing.assert_array_equal(flat, ref_flat)
    assert val.dtype == np.float32 and val.tobytes() == ref_val.tobytes()


def test_select_pixels_budget_validity_and_spread():
    rng = np.random.default_rng(0)
    h, w = 120, 160
    mag = rng.random((h, w)).astype(np.float32)
    valid = rng.random((h, w)) > 0.3
    valid[:, :40] = False  # no depth on the left quarter
    uv = select_pixels(mag, valid, 300, min_grad=0.05, margin=2)
    assert 200 < len(uv) <= 300
    u, v = uv[:, 0], uv[:, 1]
    assert np.all(valid[v, u]) and np.all(mag[v, u] >= 0.05)
    assert u.min() >= 40 and u.max() < w - 2 and v.min() >= 2 and v.max() < h - 2
    assert len(np.unique(v * w + u)) == len(uv)
    # spread: no 8x8 block holds more than a handful of points
    counts = np.bincount((v // 8) * (w // 8) + u // 8)
    assert counts.max() <= 4
    # the strongest pixel of the image (if valid and inside) is always chosen
    mag2 = mag.copy()
    mag2[60, 100] = 10.0
    uv2 = select_pixels(mag2, valid | (np.arange(w)[None] == 100), 300)
    assert any((uv2[:, 0] == 100) & (uv2[:, 1] == 60))


def test_select_pixels_textureless_image_gives_nothing():
    mag = np.zeros((60, 80), np.float32)
    assert len(select_pixels(mag, np.ones((60, 80), bool), 100, min_grad=0.01)) == 0
    with pytest.raises(TrackingError):
        select_pixels(mag, np.ones((10, 10), bool), 10)


def test_refine_children_picks_strongest_children_with_depth():
    gray = np.zeros((40, 40), np.float32)
    gray[:, 21:] = 1.0  # vertical edge between columns 20 and 21
    depth = np.full((40, 40), 2.0, np.float32)
    depth[11, 21] = np.nan
    parents = np.array([[10, 5], [10, 10]])  # cover columns 20-21
    uv, gx, gy = refine_children(parents, gray, depth, 1, 0.1, 10.0)
    # all four children of each parent sit on the edge (gx = 0.5); ties go to the first child
    assert uv.tolist() == [[20, 10], [20, 20]]
    assert np.all(gx == 0.5) and np.all(gy == 0)
    uv2, _, _ = refine_children(parents, gray, depth, 2, 0.1, 10.0)
    assert sorted(uv2.tolist()) == [[20, 10], [20, 20], [21, 10], [21, 20]]
    assert [21, 11] not in uv2.tolist()  # no depth there

"""Keyframe building: its kernels against the plain-numpy code they replaced (exact, bit for bit)."""

from __future__ import annotations

import numpy as np
import pytest

from directfusion.camera import Intrinsics
from directfusion.slam.keyframe import surface_normals

K0 = Intrinsics(640, 480, 517.3, 516.5, 318.6, 255.3)


def reference_surface_normals(points, uv, depth, intrinsics, step=1):
    """The numpy code :func:`surface_normals` was before its kernel (float32 with numpy's promotions)."""
    h, w = depth.shape
    u, v = uv[:, 0], uv[:, 1]
    inside = (u >= step) & (u < w - step) & (v >= step) & (v < h - step)
    if not inside.all():
        u, v = np.clip(u, step, w - 1 - step), np.clip(v, step, h - 1 - step)
    m = len(u)
    taps = depth[np.concatenate([v, v, v - step, v + step]), np.concatenate([u - step, u + step, u, u])]
    zl, zr, zu, zd = taps[:m], taps[m : 2 * m], taps[2 * m : 3 * m], taps[3 * m :]
    z = np.asarray(points[:, 2], dtype=np.float32)
    zx = (zr - zl) * np.float32(0.5 / step)
    zy = (zd - zu) * np.float32(0.5 / step)
    n = np.empty((len(uv), 3), np.float32)
    n[:, 0] = np.float32(intrinsics.fx) * zx
    n[:, 1] = np.float32(intrinsics.fy) * zy
    n[:, 2] = -(z + (u - np.float32(intrinsics.cx)) * zx + (v - np.float32(intrinsics.cy)) * zy)
    norm = np.sqrt((n * n).sum(1))
    lim = np.float32(0.1) * z
    with np.errstate(invalid="ignore"):
        ok = (np.minimum(np.minimum(zl, zr), np.minimum(zu, zd)) > 0) & (np.abs(zr - zl) < lim) & (np.abs(zd - zu) < lim)
    ok &= (norm > 0) & inside
    n /= np.where(ok, norm, np.float32(1.0))[:, None]
    n[~ok] = 0.0
    return n


def rough_depth(seed, h=120, w=160):
    """A tilted plane with noise, holes (NaN and 0) and a depth step: every branch of the normals."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:h, 0:w]
    depth = (1.5 + 0.004 * u - 0.003 * v + rng.normal(0, 0.01, (h, w))).astype(np.float32)
    depth[:, w // 2 :] += 0.5  # an edge: its neighbours disagree
    depth[rng.random((h, w)) < 0.03] = np.nan
    depth[rng.random((h, w)) < 0.02] = 0.0
    return depth


@pytest.mark.parametrize("seed,step", [(0, 1), (1, 1), (2, 2)])
def test_surface_normals_match_the_numpy_reference_exactly(seed, step):
    depth = rough_depth(seed)
    h, w = depth.shape
    k = K0.scaled(0.25)
    rng = np.random.default_rng(seed + 10)
    uv = np.stack([rng.integers(0, w, 3000), rng.integers(0, h, 3000)], 1).astype(np.int64)
    z = depth[uv[:, 1], uv[:, 0]]
    pts = np.stack([np.zeros_like(z), np.zeros_like(z), z], 1)  # only the depth is read
    got = surface_normals(pts, uv, depth, k, step)
    ref = reference_surface_normals(pts, uv, depth, k, step)
    assert got.dtype == np.float32 and got.shape == ref.shape
    assert got.tobytes() == ref.tobytes()
    assert (np.abs(got).sum(1) > 0).mean() > 0.5  # most pixels have a normal: the comparison is not of zeros


def test_surface_normals_inside_margin_only():
    depth = rough_depth(3)
    h, w = depth.shape
    uv = np.array([[20, 30], [100, 60]], np.int64)  # all inside: the path without clipping
    z = depth[uv[:, 1], uv[:, 0]]
    pts = np.stack([z, z, z], 1)
    assert surface_normals(pts, uv, depth, K0.scaled(0.25)).tobytes() == reference_surface_normals(pts, uv, depth, K0.scaled(0.25)).tobytes()

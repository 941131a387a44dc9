"""Keyframe building: its kernels against the plain-numpy code they replaced (exact, bit for bit)."""

from __future__ import annotations

import numpy as np
import pytest

from directfusion.camera import Intrinsics
from directfusion.slam.keyframe import _level_data, refine_children, surface_normals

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


_TAP_DX = np.array([[-1, 0, 1, 2, -1, 0, 1, 2, 0, 1, 0, 1]])
_TAP_DY = np.array([[0, 0, 0, 0, 1, 1, 1, 1, -1, -1, 2, 2]])
_TAP_CENTRE, _TAP_RIGHT, _TAP_LEFT, _TAP_DOWN, _TAP_UP = [1, 2, 5, 6], [2, 3, 6, 7], [0, 1, 4, 5], [5, 6, 10, 11], [8, 9, 1, 2]


def reference_refine_children(parent_uv, gray, depth, per_parent, min_depth, max_depth, margin=2):
    """The numpy code :func:`refine_children` was before its kernel (non-empty parents, with intensity)."""
    h, w = gray.shape
    n = len(parent_uv)
    u = (parent_uv[:, 0:1] * 2 + np.array([[0, 1, 0, 1]])).reshape(-1)
    v = (parent_uv[:, 1:2] * 2 + np.array([[0, 0, 1, 1]])).reshape(-1)
    inside = (u >= margin) & (u < w - margin) & (v >= margin) & (v < h - margin)
    tu = parent_uv[:, 0:1] * 2 + _TAP_DX
    tv = parent_uv[:, 1:2] * 2 + _TAP_DY
    if not inside.all():
        u, v = np.clip(u, 1, w - 2), np.clip(v, 1, h - 2)
        tu, tv = np.clip(tu, 0, w - 1), np.clip(tv, 0, h - 1)
    taps = gray[tv, tu]
    gx = ((taps[:, _TAP_RIGHT] - taps[:, _TAP_LEFT]) * np.float32(0.5)).reshape(-1)
    gy = ((taps[:, _TAP_DOWN] - taps[:, _TAP_UP]) * np.float32(0.5)).reshape(-1)
    z = depth[v, u]
    with np.errstate(invalid="ignore"):
        ok = inside & (z > min_depth) & (z < max_depth)
    score = np.where(ok, gx * gx + gy * gy, np.float32(-1.0)).reshape(n, 4)
    a01 = score[:, 1] > score[:, 0]
    a23 = score[:, 3] > score[:, 2]
    m01 = np.where(a01, score[:, 1], score[:, 0])
    m23 = np.where(a23, score[:, 3], score[:, 2])
    first = np.where(m23 > m01, 2 + a23, a01.astype(np.int64))
    base = np.arange(n) * 4
    rows = [base + first]
    if per_parent >= 2:
        sc2 = score.copy()
        sc2[np.arange(n), first] = -2.0
        rows.append(base + sc2.argmax(1))
    rows = np.concatenate(rows) if len(rows) > 1 else rows[0]
    rows = rows[score.reshape(-1)[rows] > 0]
    rows.sort()
    return np.stack([u[rows], v[rows]], 1).astype(np.int64), gx[rows], gy[rows], taps[:, _TAP_CENTRE].reshape(-1)[rows]


@pytest.mark.parametrize("per_parent", [0, 1, 2, 3])
@pytest.mark.parametrize("limits", [(0.1, 8.0), (np.float64(1.6), np.float64(2.2)), (1.6, 2.2)])
def test_refine_children_matches_the_numpy_reference_exactly(per_parent, limits):
    """Ties (quantised intensities), NaN intensities and depths, depth limits as Python and numpy
    floats (numpy compares those in different precisions) and parents on the border."""
    rng = np.random.default_rng(per_parent)
    h, w = 96, 128
    gray = (np.round(rng.random((h, w)) * 4) / 4).astype(np.float32)
    gray[rng.random((h, w)) < 0.02] = np.nan
    depth = rough_depth(per_parent, h, w)
    depth[10:20, 10:20] = np.float32(1.6)  # at a limit: the comparison's precision decides
    parents = np.stack([rng.integers(0, w // 2, 800), rng.integers(0, h // 2, 800)], 1).astype(np.int64)
    parents[:4] = [[0, 0], [w // 2 - 1, h // 2 - 1], [1, 5], [5, h // 2 - 1]]
    parents[4:40] = np.stack([rng.integers(5, 10, 36), rng.integers(5, 10, 36)], 1)
    got = refine_children(parents, gray, depth, per_parent, *limits, with_intensity=True)
    ref = reference_refine_children(parents, gray, depth, per_parent, *limits)
    assert len(got[0]) > 100
    for a, b in zip(got, ref):
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    inner = parents[(parents[:, 0] > 2) & (parents[:, 0] < w // 2 - 2) & (parents[:, 1] > 2) & (parents[:, 1] < h // 2 - 2)]
    got = refine_children(inner, gray, depth, per_parent, *limits)  # every child inside: no clipping
    ref = reference_refine_children(inner, gray, depth, per_parent, *limits)[:3]
    for a, b in zip(got, ref):
        assert a.tobytes() == b.tobytes()


def reference_level_data(K, uv, z, inten, gx, gy, depth, with_normals):
    """The numpy code :func:`_level_data` was before its kernels (the fields they make)."""
    n = len(uv)
    u, v = uv[:, 0], uv[:, 1]
    P = np.empty((4, n), np.float32)
    P[0] = (u - np.float32(K.cx)) * np.float32(1.0 / K.fx) * z
    P[1] = (v - np.float32(K.cy)) * np.float32(1.0 / K.fy) * z
    P[2] = z
    P[3] = 1.0
    geo = offset = None
    if with_normals and n:
        normals = reference_surface_normals(P[:3].T, uv, depth, K).T
        unknown = (normals[0] == 0) & (normals[1] == 0) & (normals[2] == 0)
        geo = np.zeros((6, n), np.float32)
        geo[:3] = normals
        geo[3] = P[1] * normals[2] - P[2] * normals[1]
        geo[4] = P[2] * normals[0] - P[0] * normals[2]
        geo[5] = P[0] * normals[1] - P[1] * normals[0]
        offset = (normals * P[:3]).sum(0)
        offset[unknown] = np.nan
        normals[:, unknown] = np.nan
    else:
        normals = np.full((3, n), np.nan, np.float32)
    return P, np.ascontiguousarray(normals, dtype=np.float32), geo, offset


@pytest.mark.parametrize("with_normals", [True, False])
@pytest.mark.parametrize("n", [0, 1, 2500])
def test_level_data_matches_the_numpy_reference_exactly(with_normals, n):
    depth = rough_depth(7)
    h, w = depth.shape
    k = K0.scaled(0.25)
    rng = np.random.default_rng(n)
    uv = np.stack([rng.integers(2, w - 2, n), rng.integers(2, h - 2, n)], 1).astype(np.int64)
    z = depth[uv[:, 1], uv[:, 0]]
    z = np.where(np.isfinite(z) & (z > 0), z, np.float32(1.25)).astype(np.float32)
    inten, gx, gy = (rng.random((3, n)) - 0.5).astype(np.float32)
    lv = _level_data(k, uv, z, inten, gx, gy, depth, with_normals)
    P, normals, geo, offset = reference_level_data(k, uv, z, inten, gx, gy, depth, with_normals)
    assert lv.points.tobytes() == P.tobytes() and lv.normals.tobytes() == normals.tobytes()
    assert lv.normals.flags.c_contiguous and lv.normals.dtype == np.float32
    if geo is None:
        assert lv.geo_system is None and lv.plane_offset is None
    else:
        assert lv.geo_system.tobytes() == geo.tobytes() and lv.plane_offset.tobytes() == offset.tobytes()
        assert n < 100 or np.isfinite(offset).mean() > 0.5  # most points have a plane: not a comparison of NaNs
    np.testing.assert_array_equal(lv.system[6], inten)

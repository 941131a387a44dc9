"""The alignment kernels against plain-numpy references of the same maths, on synthetic inputs.

The references compute in float64 from the same float32 inputs, as the kernels do; what differs
is only the order of the sums over points, so the normal equations agree to ~1e-12 relative
(checked at 1e-9). Bilinear sampling is also checked against ``cv2.remap`` (the engine before the
kernels), which interpolates in float32: 1e-6.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from directfusion.slam.align_kernels import ROBUST_CODES, bilinear, geometric_system, photometric_system, t_scale2

NO_MAP = np.zeros((0, 0), np.float32)


def ref_bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples, NaN when the 2x2 footprint is not inside the image (or touches a NaN)."""
    h, w = img.shape
    with np.errstate(invalid="ignore"):
        ok = (x >= 0) & (y >= 0) & (x < w - 1) & (y < h - 1)
    x0 = np.where(ok, np.floor(np.nan_to_num(x)), 0).astype(np.int64)
    y0 = np.where(ok, np.floor(np.nan_to_num(y)), 0).astype(np.int64)
    a, c = np.where(ok, x - x0, 0.0), np.where(ok, y - y0, 0.0)
    im = img.astype(np.float64)
    top = im[y0, x0] * (1 - a) + im[y0, x0 + 1] * a
    bot = im[y0 + 1, x0] * (1 - a) + im[y0 + 1, x0 + 1] * a
    return np.where(ok, top * (1 - c) + bot * c, np.nan)


def ref_t_scale2(rr: np.ndarray, nu: float) -> float:
    s2 = max(rr.mean(), 1e-10)
    for _ in range(5):
        s2 = max(float(np.mean((nu + 1.0) * rr / (nu + rr / s2))), 1e-10)
    return s2


def scene(seed=0, n=2000, h=120, w=160):
    """Points in front of a camera, a smooth image with a NaN hole, smooth lens maps, normals."""
    rng = np.random.default_rng(seed)
    K = np.array([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]])
    uv = rng.uniform([-5, -5], [w + 5, h + 5], (n, 2))
    z = rng.uniform(0.5, 3.0, n)
    P = np.ones((4, n), np.float32)
    P[0] = (uv[:, 0] - K[0, 2]) / K[0, 0] * z
    P[1] = (uv[:, 1] - K[1, 2]) / K[1, 1] * z
    P[2] = z
    P[2, :5] = 0.01  # behind the clamp
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    img = (0.5 + 0.3 * np.sin(uu / 7.0) * np.cos(vv / 5.0)).astype(np.float32)
    img[40:44, 60:70] = np.nan
    map_x = (uu + 1.5 * np.sin(vv / 30.0)).astype(np.float32)
    map_y = (vv + 1.2 * np.cos(uu / 40.0)).astype(np.float32)
    S = rng.normal(size=(8, n)).astype(np.float32)
    S[6] = rng.uniform(0, 1, n)
    S[7] = 1.0
    nrm = rng.normal(size=(3, n))
    nrm /= np.linalg.norm(nrm, axis=0)
    normals = nrm.astype(np.float32)
    normals[:, :50] = np.nan  # unknown normals
    offset = (normals.astype(np.float64) * P[:3]).sum(0).astype(np.float32)
    G = np.zeros((6, n), np.float32)
    G[:3] = np.nan_to_num(normals)
    G[3:] = np.cross(P[:3].T, np.nan_to_num(normals).T).T
    depth = (1.5 + 0.5 * np.sin(uu / 11.0)).astype(np.float32)
    depth[10:30, 10:30] = np.nan
    return K, P, S, img, map_x, map_y, normals, offset, G, depth


def pose(seed=1):
    rng = np.random.default_rng(seed)
    w = rng.normal(size=3) * 0.02
    R = cv2.Rodrigues(w)[0]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, rng.normal(size=3) * 0.02
    return T


def test_bilinear_follows_opencv_remap_and_its_nan_border():
    _, _, _, img, *_ = scene()
    h, w = img.shape
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.uniform(-2, w + 1, 3000), [w - 1.0, w - 1.0 - 1e-6, -1e-9, 0.0, np.nan, 1e30, -1e30]])
    y = np.concatenate([rng.uniform(-2, h + 1, 3000), [5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0]])
    got = np.array([bilinear(img, xi, yi) for xi, yi in zip(x, y)])
    want = ref_bilinear(img, x, y)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12, equal_nan=True)
    assert np.isnan(got[-7]) and not np.isnan(got[-6]) and np.isnan(got[-5]) and not np.isnan(got[-4])
    cv = cv2.remap(img, x.astype(np.float32)[None], y.astype(np.float32)[None], cv2.INTER_LINEAR,
                   borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)[0]
    same = ~np.isnan(cv) & ~np.isnan(got)
    assert same.sum() > 2000
    np.testing.assert_allclose(got[same], cv[same], atol=1e-6)


def test_t_scale2_is_the_fixed_point():
    rr = np.random.default_rng(0).standard_t(5, 500) ** 2 * 0.01
    assert t_scale2(rr, rr.size, 5.0) == pytest.approx(ref_t_scale2(rr, 5.0), rel=1e-12)
    assert t_scale2(rr, 0, 5.0) == 1.0


def ref_photometric(P, S, M, min_z, image, maps, g, b, robust, nu, huber_k, sigma2):
    X = M @ P.astype(np.float64)
    z = np.maximum(X[2], min_z)
    u, v = X[0] / z, X[1] / z
    if maps is not None:
        ud, vd = ref_bilinear(maps[0], u, v), ref_bilinear(maps[1], u, v)
        s = ref_bilinear(image, ud, vd)
    else:
        s = ref_bilinear(image, u, v)
    r = s - (S[6].astype(np.float64) * g + b)
    ok = ~np.isnan(r)
    if sigma2 <= 0:
        if robust == "huber":
            sigma2 = max((np.median(np.abs(r[ok])) * 1.4826) ** 2, 1e-10)
        else:
            sigma2 = ref_t_scale2(r[ok] ** 2, nu)
    if robust == "student_t":
        w = 1.0 / (nu + r * r / sigma2)
    elif robust == "huber":
        w = 1.0 / np.maximum(np.abs(r), huber_k * math.sqrt(sigma2))
    else:
        w = np.ones_like(r)
    rows = np.vstack([S.astype(np.float64), np.nan_to_num(r)[None]])[:, ok]
    return (rows * w[ok]) @ rows.T, r, u, v, int(ok.sum()), sigma2


@pytest.mark.parametrize("robust", ["student_t", "huber", "none"])
@pytest.mark.parametrize("lensed", [False, True])
@pytest.mark.parametrize("sigma2", [0.0, 0.02])
def test_photometric_system_matches_the_numpy_reference(robust, lensed, sigma2):
    K, P, S, img, map_x, map_y, *_ = scene()
    M = K @ pose()[:3]
    n = P.shape[1]
    u, v, ud, vd, r, HH = np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty((9, 9))
    mx, my = (map_x, map_y) if lensed else (NO_MAP, NO_MAP)
    n_valid, s2 = photometric_system(P, S, M, 0.05, img, mx, my, 1.1, -0.03, ROBUST_CODES[robust], 5.0, 1.345, sigma2,
                                     u, v, ud, vd, r, HH)
    HH_ref, r_ref, u_ref, v_ref, n_ref, s2_ref = ref_photometric(P, S, M, 0.05, img, (map_x, map_y) if lensed else None,
                                                                 1.1, -0.03, robust, 5.0, 1.345, sigma2)
    assert n_valid == n_ref and 0.5 * n < n_valid < n  # some points leave the image, hit the hole
    assert s2 == pytest.approx(s2_ref, rel=1e-12)
    np.testing.assert_allclose(u, u_ref, rtol=1e-12)
    np.testing.assert_allclose(v, v_ref, rtol=1e-12)
    np.testing.assert_allclose(r, r_ref, rtol=1e-9, atol=1e-12, equal_nan=True)
    np.testing.assert_allclose(HH, HH_ref, rtol=1e-9, atol=1e-9 * np.abs(HH_ref).max())
    np.testing.assert_array_equal(HH, HH.T)


def test_photometric_system_stops_with_too_few_points():
    K, P, S, img, *_ = scene(n=30)
    M = K @ pose()[:3]
    M[0, 3] += 1e4  # everything far outside the image
    n = P.shape[1]
    u, v, r = np.empty(n), np.empty(n), np.empty(n)
    n_valid, _ = photometric_system(P, S, M, 0.05, img, NO_MAP, NO_MAP, 1.0, 0.0, 0, 5.0, 1.345, 0.0, u, v, u, v, r,
                                    np.empty((9, 9)))
    assert n_valid == 0 and np.isnan(r).all()


def ref_geometric(P, M, u, v, scale, off, depth, maps, B, normals, offset, G, nu, sigma2, recompute, lens_uv):
    if recompute:
        X = M @ P.astype(np.float64)
        z = np.maximum(X[2], 0.05)
        u, v = X[0] / z, X[1] / z
    u0, v0 = u * scale + off, v * scale + off
    if maps is not None:
        xd, yd = lens_uv if lens_uv is not None else (ref_bilinear(maps[0], u0, v0), ref_bilinear(maps[1], u0, v0))
        zd = ref_bilinear(depth, xd, yd)
    else:
        zd = ref_bilinear(depth, u0, v0)
    abef = B @ normals.astype(np.float64)
    r = (abef[0] * u + abef[1] * v + abef[2]) * zd - abef[3] - offset
    ok = ~np.isnan(r)
    if sigma2 <= 0:
        if ok.sum() < 20:
            return None, int(ok.sum()), math.inf
        sigma2 = ref_t_scale2(r[ok] ** 2, nu)
    w = 1.0 / (nu + r[ok] ** 2 / sigma2)
    rows = np.vstack([G.astype(np.float64), np.nan_to_num(r)[None]])[:, ok]
    return (rows * w) @ rows.T, int(ok.sum()), sigma2


@pytest.mark.parametrize("case", ["pinhole_l0", "pinhole_l1", "lens_l0_reuse", "lens_l1", "recompute"])
@pytest.mark.parametrize("sigma2", [0.0, 1e-4])
def test_geometric_system_matches_the_numpy_reference(case, sigma2):
    K, P, S, img, map_x, map_y, normals, offset, G, depth = scene()
    T = pose()
    M = K @ T[:3]
    n = P.shape[1]
    u, v, ud, vd, r = (np.empty(n) for _ in range(5))
    lensed = case.startswith("lens")
    photometric_system(P, S, M, 0.05, img, map_x if lensed else NO_MAP, map_y if lensed else NO_MAP, 1.0, 0.0, 0, 5.0,
                       1.345, 0.0, u, v, ud, vd, r, np.empty((9, 9)))
    level = 1 if case.endswith("l1") else 0
    scale, off = float(1 << level), 0.5 * (1 << level) - 0.5
    B = np.array([[1 / K[0, 0], 0, 0], [0, 1 / K[1, 1], 0], [-K[0, 2] / K[0, 0], -K[1, 2] / K[1, 1], 1], list(T[:3, 3])])
    B = B @ T[:3, :3]
    recompute = case == "recompute"
    M2 = K @ (pose(7) @ T)[:3] if recompute else M
    reuse = case == "lens_l0_reuse"
    HH = np.empty((7, 7))
    maps = (map_x, map_y) if lensed else None
    n_ok, s2 = geometric_system(P, M2, recompute, u, v, ud, vd, reuse, scale, off, depth,
                                map_x if lensed else NO_MAP, map_y if lensed else NO_MAP, B, normals, offset, G, 5.0,
                                sigma2, HH)
    HH_ref, n_ref, s2_ref = ref_geometric(P, M2, u, v, scale, off, depth, maps, B, normals, offset, G, 5.0, sigma2,
                                          recompute, (ud, vd) if reuse else None)
    assert n_ok == n_ref and n_ok > 0.1 * n  # level 1: most of the doubled pixels leave the small depth image
    assert s2 == pytest.approx(s2_ref, rel=1e-12)
    np.testing.assert_allclose(HH, HH_ref, rtol=1e-9, atol=1e-9 * np.abs(HH_ref).max())


def test_geometric_system_without_enough_points_has_no_term():
    K, P, S, img, map_x, map_y, normals, offset, G, depth = scene(n=30)
    normals[:] = np.nan
    n = P.shape[1]
    u, v = np.full(n, 10.0), np.full(n, 10.0)
    n_ok, s2 = geometric_system(P, K @ np.eye(4)[:3], False, u, v, u, v, False, 1.0, 0.0, depth, NO_MAP, NO_MAP,
                                np.zeros((4, 3)), normals, offset, G, 5.0, 0.0, np.empty((7, 7)))
    assert n_ok == 0 and math.isinf(s2)

"""Per-frame measurements: vertex/normal maps, eq. 18 radii, Keller confidences, the stride grid."""

from __future__ import annotations

import math

import numpy as np
import pytest

from directfusion.camera import Intrinsics
from directfusion.errors import ImageError
from directfusion.surfel import FusionConfig
from directfusion.surfel.measurement import (
    check_frame,
    keller_confidence,
    measure,
    normal_map,
    surfel_radius,
    vertex_map,
)


def plane_depth(intr: Intrinsics, n: np.ndarray, d: float) -> np.ndarray:
    """Exact depth of the plane ``n . p = d`` (camera frame) at every pixel centre."""
    v, u = np.mgrid[0 : intr.height, 0 : intr.width].astype(np.float64)
    rays = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1)
    return (d / (rays @ n)).astype(np.float32)


def test_vertex_map_reprojects_to_pixel_centres(intr):
    depth = np.full(intr.shape, 2.5, np.float32)
    V = vertex_map(depth, intr)
    assert V.shape == intr.shape + (3,)
    uv = intr.project(V.reshape(-1, 3).astype(np.float64)).reshape(intr.shape + (2,))
    v, u = np.mgrid[0 : intr.height, 0 : intr.width]
    assert np.abs(uv[..., 0] - u).max() < 1e-4 and np.abs(uv[..., 1] - v).max() < 1e-4
    assert V[7, 11, 0] == pytest.approx((11 - intr.cx) / intr.fx * 2.5, rel=1e-6)
    with pytest.raises(ImageError, match="camera is 160x120"):
        vertex_map(np.zeros((10, 10), np.float32), intr)


def test_normal_map_of_a_tilted_plane_is_exact_and_faces_the_camera(intr):
    n_true = np.array([0.3, -0.2, -1.0])
    n_true /= np.linalg.norm(n_true)
    depth = plane_depth(intr, n_true, -2.0)  # n . p = -2: the plane is in front, normal towards us
    assert (depth > 0).all()
    n, ok = normal_map(depth, intr)
    assert not ok[0].any() and not ok[:, -1].any()  # borders have no central difference
    assert ok[1:-1, 1:-1].all()
    err = np.abs(n[ok] - n_true).max()
    assert err < 2e-3
    V = vertex_map(depth, intr)
    assert (np.einsum("...i,...i", n[ok], V[ok]) < 0).all()  # n . p < 0: facing the camera
    depth[50, 60] = 0  # a hole invalidates its neighbours' normals
    _, ok2 = normal_map(depth, intr)
    assert not ok2[50, 60] and not ok2[50, 61] and not ok2[49, 60] and ok2[48, 60]


def test_surfel_radius_is_eq18_clamped():
    f = 500.0
    assert surfel_radius(2.0, -1.0, f) == pytest.approx(2.0 * math.sqrt(2) / f)
    assert surfel_radius(2.0, 0.8, f) == pytest.approx(2.0 * math.sqrt(2) / (f * 0.8))
    # |n_z| = 0.2 would give 5x; clamped to max_factor = 2 (ElasticFusion)
    assert surfel_radius(2.0, 0.2, f, max_factor=2.0) == pytest.approx(2 * 2.0 * math.sqrt(2) / f)
    r = surfel_radius(np.array([1.0, 3.0]), np.array([-1.0, -1.0]), f)
    assert r.dtype == np.float32 and r[1] == pytest.approx(3 * r[0])


def test_keller_confidence():
    c = keller_confidence(np.array([100.0, 100.0 + 300.0]), np.array([50.0, 50.0 + 400.0]), 100.0, 50.0, 500.0, 0.6)
    assert c[0] == pytest.approx(1.0)
    assert c[1] == pytest.approx(math.exp(-1.0 / (2 * 0.36)), rel=1e-6)  # gamma = 500 / 500 = 1


def test_check_frame_validates_and_cleans(intr):
    H, W = intr.shape
    color = np.zeros((H, W, 3), np.uint8)
    d = np.full((H, W), 2.0, np.float32)
    d[0, 0] = np.nan
    d[0, 1] = np.inf
    out, _ = check_frame(d, color, intr)
    assert out[0, 0] == 0 and out[0, 1] == 0 and out[1, 1] == 2.0
    with pytest.raises(ImageError, match="float metres"):
        check_frame(np.zeros((H, W), np.uint16), color, intr)
    with pytest.raises(ImageError, match="depth is 10x12"):
        check_frame(np.zeros((12, 10), np.float32), color, intr)
    with pytest.raises(ImageError, match="colour must be"):
        check_frame(d, np.zeros((H, W), np.uint8), intr)


@pytest.mark.parametrize("stride, phase", [(2, 0), (2, 1), (1, 0), (3, 2)])
def test_measure_on_a_frontal_plane(intr, stride, phase):
    cfg = FusionConfig(stride=stride)
    depth = np.full(intr.shape, 2.0, np.float32)
    color = np.zeros(intr.shape + (3,), np.uint8)
    color[..., 0] = np.arange(intr.width, dtype=np.uint8)[None, :]
    m = measure(depth, color, intr, cfg, phase)
    Hs, Ws = m.grid_shape
    assert (Hs, Ws) == (intr.height // stride, intr.width // stride)
    cells = np.flatnonzero(m.valid)
    u, v = m.cell_pixels(cells)
    assert ((u - phase) % stride == 0).all() and ((v - phase) % stride == 0).all()
    # every cell whose four neighbouring blocks are inside the grid is fused
    i, j = np.divmod(cells, Ws)
    assert len(cells) == (Hs - 2) * (Ws - 2)
    assert i.min() == 1 and i.max() == Hs - 2 and j.min() == 1 and j.max() == Ws - 2
    P = m.points[:, cells]
    assert np.allclose(P[2], 2.0)
    assert np.allclose(P[0], (u - intr.cx) / intr.fx * 2.0, atol=1e-6)
    assert np.allclose(m.normals[:, cells].T, [0, 0, -1], atol=1e-5)
    f = 0.5 * (intr.fx + intr.fy)
    assert np.allclose(m.radius[cells], 2.0 * math.sqrt(2) / f, rtol=1e-5)
    assert np.allclose(m.color[0, cells], u)  # colour sampled at the cell's own pixel
    w = keller_confidence(u, v, intr.cx, intr.cy, math.hypot(intr.width / 2, intr.height / 2), cfg.confidence_sigma)
    assert np.allclose(m.weight[cells], w)


def test_measure_excludes_out_of_range_edges_and_grazing(intr):
    cfg = FusionConfig(stride=1, min_depth=0.5, max_depth=3.0)
    depth = np.full(intr.shape, 2.0, np.float32)
    depth[:, 100:] = 2.6  # a depth step: pixels within the filter window of it are edges
    depth[:10] = 3.5  # beyond max_depth
    color = np.zeros(intr.shape + (3,), np.uint8)
    m = measure(depth, color, intr, cfg, 0)
    valid = m.valid.reshape(intr.shape)
    assert not valid[:10].any()
    assert m.depth.reshape(intr.shape)[:10].max() == 0  # out of range reads as no depth
    half = cfg.normal_window // 2
    assert not valid[20:100, 100 - half : 100 + half].any()  # windows that hold both sides
    assert valid[20:100, 100 - half - 1].all() and valid[20:100, 100 + half].all()
    assert valid[20:100, 50].all() and valid[20:100, 130].all()
    # depth_min sees the nearer side of the step
    assert m.depth_min.reshape(intr.shape)[50, 101] == pytest.approx(2.0)
    # a plane seen at 80 degrees is grazing (|n . ray| < min_normal_z = 0.2)
    n = np.array([math.sin(math.radians(80)), 0.0, -math.cos(math.radians(80))])
    g = measure(plane_depth(intr, n, -0.3).clip(0, 10), color, intr, FusionConfig(stride=1, max_depth=10.0), 0)
    assert g.n_valid < 0.2 * intr.width * intr.height


def test_world_frame_measurement_and_depth_range(intr, room, scene):
    from directfusion.surfel.measurement import measure

    T = scene.yaw_pose(25, (0.2, -0.1, 0.3))
    depth, color, _ = room.render(T, intr)
    cfg = FusionConfig(min_depth=0.5, max_depth=2.5)
    depth[:5] = np.float32(2.5)  # max_depth itself is out of range, just below it is in
    depth[5:8] = np.nextafter(np.float32(2.5), np.float32(0))
    depth[8:10] = np.float32(0.5)
    m = measure(depth, color, intr, cfg, 1, T)
    assert m.depth_valid == int(np.count_nonzero((depth > 0.5) & (depth < 2.5)))
    ref = T[:3, :3] @ m.points.astype(np.float64) + T[:3, 3:4]
    np.testing.assert_allclose(m.points_w, ref, atol=1e-5)
    np.testing.assert_allclose(m.normals_w, T[:3, :3] @ m.normals.astype(np.float64), atol=1e-6)
    assert measure(depth, color, intr, cfg, 1).points_w is None


@pytest.mark.parametrize("stride", [2, 3, 4])
def test_grid_subsampling_picks_the_cells_pixels(stride):
    from directfusion.surfel.measurement import _subsample

    rng = np.random.default_rng(stride)
    img = rng.integers(0, 255, (121, 163, 3), dtype=np.uint8)
    Hs, Ws = 121 // stride, 163 // stride
    for phase in range(stride):
        ref = img[phase : phase + stride * Hs : stride, phase : phase + stride * Ws : stride]
        assert np.array_equal(_subsample(img, phase, stride, Hs, Ws), ref)


def test_measure_is_bitwise_repeatable():
    """Two identical runs must fuse identical maps: the same frame measures to the same bits
    every time, wherever its buffers happen to start in memory (OpenCV's magnitude did not: its
    vectorised and scalar paths round differently, and which elements take which depends on the
    buffers' alignment)."""
    intr = Intrinsics(640, 480, 525.0, 525.0, 319.5, 239.5)
    rng = np.random.default_rng(3)
    # a wall facing the camera: the normals' x and y components are exactly 0 at its centre
    depth = np.full(intr.shape, 1.8, np.float32)
    color = rng.integers(0, 255, intr.shape + (3,), dtype=np.uint8)
    T = np.eye(4)
    T[:3, 3] = (0.1, -0.2, 0.3)
    cfg = FusionConfig(stride=2)
    first = measure(depth, color, intr, cfg, 1, T)
    keep = []
    for k in range(16):
        keep.append(np.empty(300_000 + 16 * k, np.uint8))  # the next buffers start at other offsets
        m = measure(depth, color, intr, cfg, 1, T)
        for g in ("pc", "nt", "cr"):
            assert m.words[g].tobytes() == first.words[g].tobytes(), (k, g)


def test_measure_takes_the_colour_at_the_grid_pixels_only():
    intr = Intrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)
    rng = np.random.default_rng(5)
    depth = np.full(intr.shape, 1.5, np.float32)
    color = rng.integers(0, 255, intr.shape + (3,), dtype=np.uint8)
    cfg = FusionConfig(stride=2)
    for phase in (0, 1):
        full = measure(depth, color, intr, cfg, phase, np.eye(4))
        grid = measure(depth, np.ascontiguousarray(color[phase::2, phase::2]), intr, cfg, phase, np.eye(4))
        for g in ("pc", "nt", "cr"):
            assert full.words[g].tobytes() == grid.words[g].tobytes()
    d, c = check_frame(depth, color[::2, ::2], intr, stride=2)
    assert c.shape == (24, 32, 3)
    with pytest.raises(ImageError, match="at the stride grid"):
        check_frame(depth, color[::2, ::2], intr, stride=3)
    with pytest.raises(ImageError, match="colour must be"):
        check_frame(depth, color[::2, ::2], intr)


def _numpy_cells(dpad, dc, dmin, dmax, okc, xb, yb, inv_len_b, fx, fy, s, edge, min_nz, focal, max_factor, z0, sig2,
                 sig0, gs, gmin):
    """The numpy chain measure's per-cell kernel (_cells) replaced: the reference it must match bit for bit."""
    f32 = np.float32
    has = dc > 0
    ok = okc.view(bool) & has
    ok &= (dmax - dmin) <= f32(edge) * dc
    dl, dr, du, dd = dpad[1:-1, :-2], dpad[1:-1, 2:], dpad[:-2, 1:-1], dpad[2:, 1:-1]
    hb, he = dr + dl, dd + du
    nx = dr - dl
    nx *= he
    nx *= f32(fx)
    ny = dd - du
    ny *= hb
    ny *= f32(fy)
    eb = hb
    eb *= he
    eb *= f32(s)
    nz = nx * xb[None, :]
    nz += ny * yb[:, None]
    nz += eb
    np.negative(nz, out=nz)
    norm = nx * nx
    norm += ny * ny
    norm += nz * nz
    np.sqrt(norm, out=norm)
    ok &= norm > f32(1e-20)
    inv = f32(1) / np.maximum(norm, f32(1e-20))
    eb *= inv
    eb *= inv_len_b
    ok &= eb >= f32(min_nz)
    nx *= inv
    ny *= inv
    nz *= inv
    radius = surfel_radius(dc, nz, focal, max_factor)
    radius *= ok
    t = dc - f32(z0)
    t *= t
    t *= f32(sig2)
    t += f32(sig0)
    t *= f32(gs)
    t += f32(gmin)
    gate = t
    z_far = dc + gate
    z_far *= has
    z_near = dc - gate
    z_near[~ok] = np.inf
    z_free = np.minimum(dmin, dc)
    z_free -= gate
    z_free *= has
    return nx, ny, nz, ok, radius, gate, z_far, z_near, z_free


def test_cells_kernel_matches_numpy_reference():
    from directfusion.surfel.measurement import SQRT2, _cells

    rng = np.random.default_rng(5)
    Hs, Ws = 37, 53
    f32 = np.float32
    # smoothed depths with holes, window extremes around them (some edges), random erosion flags,
    # and rays of a 525-pixel camera; stride 2
    ds = rng.uniform(0.4, 4.0, (Hs, Ws)).astype(f32) * (rng.random((Hs, Ws)) > 0.1)
    dpad = np.pad(ds, 1).astype(f32)
    dc = (ds + rng.normal(0, 0.01, ds.shape).astype(f32)) * (rng.random((Hs, Ws)) > 0.1)
    dc = dc.astype(f32)
    dmin = np.where(rng.random((Hs, Ws)) > 0.05, dc - rng.uniform(0, 0.3, ds.shape), 1e6).astype(f32)
    dmax = (dc + rng.uniform(0, 0.3, ds.shape)).astype(f32)
    okc = (rng.random((Hs, Ws)) > 0.2).astype(np.uint8)
    xb = ((np.arange(Ws) * 2 + 0.5 - Ws) / 262.5).astype(f32)
    yb = ((np.arange(Hs) * 2 + 0.5 - Hs) / 262.5).astype(f32)
    inv_len_b = (1 / np.sqrt(xb[None, :] ** 2 + yb[:, None] ** 2 + 1)).astype(f32)
    fx, fy, s, edge, min_nz, max_factor = 525.0, 520.0, 2.0, 0.05, 0.3, 2.0
    z0, sig2, sig0, gs, gmin = 0.4, 0.0012, 0.0019, 3.0, 0.01
    focal = 0.5 * (fx + fy)
    want = _numpy_cells(dpad, dc, dmin, dmax, okc, xb, yb, inv_len_b, fx, fy, s, edge, min_nz, focal, max_factor,
                        z0, sig2, sig0, gs, gmin)
    got = [np.empty((Hs, Ws), f32) for _ in range(3)] + [np.empty((Hs, Ws), bool)] + [
        np.empty((Hs, Ws), f32) for _ in range(5)]
    _cells(dpad, dc, dmin, dmax, okc, xb, yb, inv_len_b, *map(f32, (fx, fy, s, edge, min_nz, SQRT2 / focal,
           1 / max_factor, z0, sig2, sig0, gs, gmin)), *got)
    assert 0 < want[3].sum() < Hs * Ws  # some cells valid, some not
    for g, w in zip(got, want):
        assert g.dtype == w.dtype and g.tobytes() == w.tobytes()

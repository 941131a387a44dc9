"""The paper's W matrix (eqs. 6-14) and the w-matrix registration against float64 geometry."""

from __future__ import annotations

import numpy as np
import pytest

from directfusion.align import DepthRegistrar, augmented_K, w_matrix, w_matrix_inverse
from directfusion.camera import Distortion, Intrinsics
from directfusion.geometry import transform_points
from directfusion.rig import Rig, load_rig


@pytest.fixture(scope="module")
def rig():
    return load_rig("d415-paper")


def test_augmented_K_and_W_follow_the_paper(rig):
    K = augmented_K(rig.depth)
    assert np.array_equal(K, [[594.123, 0, 328.46, 0], [0, 594.123, 221.199, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    W = w_matrix(rig.depth, rig.color, rig.T(rig.depth_camera, rig.color_camera))
    Wi = w_matrix_inverse(rig.depth, rig.color, rig.T_color_depth)
    assert np.allclose(W @ Wi, np.eye(4), atol=1e-12)
    assert np.array_equal(W[3], [0, 0, 0, 1])
    # eq. 11: W (u_rgb, v_rgb, 1, 1/d_rgb) = (d_rgb / d_d) (u_d, v_d, 1, 1/d_d), exactly
    rng = np.random.default_rng(0)
    pix = np.c_[rng.uniform(0, 640, 50), rng.uniform(0, 480, 50)]
    P_rgb = rig.color.unproject(pix) * rng.uniform(0.4, 5, 50)[:, None]
    P_d = transform_points(rig.T(rig.depth_camera, rig.color_camera), P_rgb)
    uv_rgb = rig.color.project(P_rgb)
    uv_d = rig.depth.project(P_d)
    lhs = (W @ np.c_[uv_rgb, np.ones(50), 1 / P_rgb[:, 2]].T).T
    ratio = P_d[:, 2] / P_rgb[:, 2]  # d_d / d_RGB
    assert np.allclose(lhs[:, 2], ratio, atol=1e-12)
    assert np.allclose(lhs[:, :2] / lhs[:, 2:3], uv_d, atol=1e-9)
    # eq. 14 (the paper's d_RGB ≈ d_d): off by (1 - ratio) x the coordinates, under 2 px here
    assert np.abs(lhs[:, :2] - uv_d).max() < 2.0


def _dots(intr: Intrinsics, step: int = 23, z0: float = 1.3, scale: float = 0.001):
    """A sparse depth image: isolated valid pixels at varying depth (no overlaps in the output)."""
    d = np.zeros(intr.shape, np.uint16)
    v, u = np.mgrid[3 : intr.height - 3 : step, 5 : intr.width - 5 : step]
    z = z0 + 0.9 * np.sin(u / 70.0) * np.cos(v / 55.0)
    d[v, u] = np.round(z / scale).astype(np.uint16)
    return d, u.ravel(), v.ravel()


def _truth(rig: Rig, d, u, v):
    z = d[v, u].astype(np.float64) * rig.depth_scale
    rays = rig.depth.unproject(np.c_[u, v].astype(np.float64))
    P = transform_points(rig.T_color_depth, rays * z[:, None])
    return rig.color.project(P), P[:, 2], z


CAMS = {
    "pinhole": lambda r: r,
    "colour-plumb-bob": lambda r: r.with_camera("rgb", Intrinsics(640, 480, 616.409, 615.933, 309.112, 235.685,
                                                                   Distortion("plumb_bob", (0.11, -0.21, 0.001, -0.0015, 0.05)))),
    "depth-plumb-bob": lambda r: r.with_camera("left", Intrinsics(640, 480, 594.123, 594.123, 328.46, 221.199,
                                                                   Distortion("plumb_bob", (-0.04, 0.03, 0.0005, 0.0002, 0.0)))),
}


@pytest.mark.parametrize("cams", list(CAMS))
def test_points_land_where_float64_geometry_puts_them(rig, cams):
    r = CAMS[cams](rig)
    d, u, v = _dots(r.depth)
    uv, z_rgb, z_d = _truth(r, d, u, v)
    # exact_z: exact projection, colour-frame depth
    out = DepthRegistrar(r, method="w-matrix", exact_z=True)(d)
    target = np.floor(uv + 0.5).astype(int)
    inside = (target[:, 0] >= 0) & (target[:, 0] < 640) & (target[:, 1] >= 0) & (target[:, 1] < 480)
    frac = np.abs(uv - np.floor(uv) - 0.5)
    clear = inside & (frac.min(axis=1) > 1e-3)  # not on a rounding boundary
    assert clear.sum() > 300
    got = out[target[clear, 1], target[clear, 0]]
    assert np.array_equal(got, np.round(z_rgb[clear] / r.depth_scale).astype(np.uint16))
    assert np.count_nonzero(out) == inside.sum()
    # the paper's form: same depth value carried (d_d), position off by the d_RGB ≈ d_d term
    paper = DepthRegistrar(r, method="w-matrix")(d)
    ys, xs = np.nonzero(paper)
    assert len(ys) >= clear.sum() - 5
    vals = paper[ys, xs]
    assert set(vals.tolist()) <= set(d[v, u].tolist())
    for val, y, x in zip(vals[:200], ys[:200], xs[:200]):
        k = np.flatnonzero(d[v, u] == val)
        assert np.min(np.abs(uv[k] - [x, y]).max(axis=1)) < 2.5


def test_footprint_covers_a_plane_without_holes(rig):
    d = np.full(rig.depth.shape, 1500, np.uint16)
    pt = DepthRegistrar(rig, method="w-matrix", splat="point")(d)
    fp = DepthRegistrar(rig, method="w-matrix", splat="footprint")(d)
    inner = (slice(40, 440), slice(60, 580))
    assert (fp[inner] == 0).sum() <= 2
    assert 0.85 < (pt[inner] > 0).mean() < 0.99  # 594 px -> 616 px focal length leaves regular holes
    assert set(np.unique(fp[inner]).tolist()) <= {0, 1500}


def test_zbuffer_keeps_the_nearest_surface(rig):
    d = np.full(rig.depth.shape, 3000, np.uint16)
    d[200:260, 300:360] = 600  # a box in front: its disparity is larger, it occludes the wall
    for kw in ({}, {"exact_z": True}, {"splat": "footprint"}):
        out = DepthRegistrar(rig, method="w-matrix", **kw)(d)
        box = (out > 0) & (out < 1500)
        ys, xs = np.nonzero(box)
        assert 3000 < box.sum() < 4500
        core = out[ys.min() + 3 : ys.max() - 2, xs.min() + 3 : xs.max() - 2]
        if kw.get("splat") == "footprint":
            assert (core < 1500).all()
        else:  # point splatting leaves regular holes, through which a few wall points show
            leaked = (core >= 1500).mean()
            assert leaked < 0.01 and (core > 0).mean() > 0.85


@pytest.mark.parametrize("kw", [{"method": "exact"}, {"method": "w-matrix"}, {"method": "w-matrix", "splat": "footprint"},
                                {"method": "w-matrix", "exact_z": True}])
def test_splitting_a_frame_over_threads_changes_nothing(rig, kw):
    rng = np.random.default_rng(5)
    d = (900 + rng.integers(0, 3000, rig.depth.shape)).astype(np.uint16)
    d[rng.random(d.shape) < 0.1] = 0
    one = DepthRegistrar(rig, threads=1, **kw)(d)
    two = DepthRegistrar(rig, threads=2, **kw)(d)
    assert np.array_equal(one, two) and np.count_nonzero(one) > 0.5 * one.size


def test_auto_splat_takes_the_footprint_when_the_colour_grid_is_finer():
    from directfusion.align import auto_splat

    d435_depth = Intrinsics(640, 480, 390.4, 390.4, 331.4, 242.2)
    d435_color = Intrinsics(640, 480, 613.2, 613.4, 319.9, 239.2)
    assert auto_splat(d435_depth, d435_color) == "footprint"  # 2.5 colour pixels per depth pixel
    r = load_rig("d415-paper")
    assert auto_splat(r.depth, r.color) == "point"  # 1.07: the point splat fills 93%
    assert DepthRegistrar(r, method="w-matrix").splat == "point"
    assert DepthRegistrar(r, method="exact").splat is None


@pytest.mark.parametrize("splat", ["point", "footprint"])
def test_identical_cameras_reproduce_the_depth_image(splat):
    """Same intrinsics, identity extrinsic: every depth pixel lands on itself (W^-1 = I).

    Footprints exactly one pixel wide sit on the rounding boundaries of both edges, which the
    fast path cannot prove to stay in its two size classes: the general path takes them.
    """
    cam = Intrinsics(320, 240, 300.0, 300.0, 160.0, 120.0)
    rig = Rig({"a": cam, "b": cam}, "a", "b", 0.001, {"b": np.eye(4)}, reference="a")
    rng = np.random.default_rng(1)
    d = (500 + rng.integers(0, 4000, cam.shape)).astype(np.uint16)
    d[rng.random(cam.shape) < 0.1] = 0
    reg = DepthRegistrar(rig, method="w-matrix", splat=splat)
    assert reg._impl.fast == (splat == "point")
    assert np.array_equal(reg(d), d)


def _random_rig(rng: np.random.Generator, coarse: bool) -> Rig:
    from scipy.spatial.transform import Rotation

    fd = rng.uniform(380, 420) if coarse else rng.uniform(560, 600)
    dist = Distortion("plumb_bob", (rng.uniform(-0.05, 0.05), 0.01, 0.0, 0.0, 0.0)) if rng.random() < 0.4 else Distortion("none")
    depth = Intrinsics(640, 480, fd, fd, 320 + rng.uniform(-15, 15), 240 + rng.uniform(-15, 15), dist)
    color = Intrinsics(640, 480, 615.0, 615.5, 320 + rng.uniform(-15, 15), 240 + rng.uniform(-15, 15))
    R = Rotation.from_euler("xyz", rng.uniform(-2, 2, 3), degrees=True).as_matrix()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, rng.uniform(-0.03, 0.03, 3)
    return Rig({"d": depth, "c": color}, "d", "c", 0.001, {"d": T}, reference="c")


# seeds 0, 1, 3: coarse depth grid + distortion + 1 thread, fine + none + 2 threads, fine +
# distortion + 2 threads (seed 2 repeated seed 0's combination with another random rig)
@pytest.mark.parametrize("seed", (0, 1, 3))
def test_the_fast_path_agrees_with_the_general_one(seed):
    """Fixed point (2^-12 px) against float32 then floor: identical except at the odd pixel whose
    coordinate lies within 2^-12 px of a rounding boundary."""
    rng = np.random.default_rng(seed)
    rig = _random_rig(rng, coarse=seed % 2 == 0)
    d = (600 + rng.integers(0, 5000, rig.depth.shape)).astype(np.uint16)
    d[rng.random(rig.depth.shape) < 0.05] = 0
    for splat in ("point", "footprint"):
        impl = DepthRegistrar(rig, method="w-matrix", splat=splat, threads=1 + seed % 2)._impl
        assert impl.fast
        fast, general = impl(d), impl.reference(d)
        assert np.mean(fast == general) > 0.9995, splat
        assert abs(np.count_nonzero(fast) - np.count_nonzero(general)) < 0.001 * d.size


def test_footprint_of_a_denser_depth_grid_leaves_no_holes():
    """Depth finer than colour (footprints of 0 or 1 colour pixel: the general path)."""
    depth = Intrinsics(640, 480, 600.0, 600.0, 320.0, 240.0)
    color = Intrinsics(320, 240, 300.0, 300.0, 160.0, 120.0)
    rig = Rig({"d": depth, "c": color}, "d", "c", 0.001, {"d": np.eye(4)}, reference="c")
    d = np.full(depth.shape, 1200, np.uint16)
    reg = DepthRegistrar(rig, method="w-matrix", splat="footprint")
    assert not reg._impl.fast
    out = reg(d)
    assert np.all(out[2:-2, 2:-2] == 1200)

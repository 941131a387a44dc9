"""Per-frame preparation: the lens sampler, lazy undistortion, level-1 resampling, NaN borders."""

from __future__ import annotations

import numpy as np
import pytest

from directfusion.errors import TrackingError
from directfusion.rig import load_rig
from directfusion.slam.prepare import DistortedImage, FramePreparer
from directfusion.slam.pyramid import intensity_pyramid

FR1 = load_rig("tum-fr1").color  # strong plumb-bob distortion (k1 0.26, k2 -0.95, k3 1.16)


def smooth_scene(h=480, w=640):
    """A smooth recorded image and a recorded depth with holes (uint16, TUM scale)."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    g = 0.5 + 0.25 * np.sin(u / 23.0) * np.cos(v / 17.0) + 0.1 * np.sin((u + v) / 41.0)
    color = np.repeat((g * 255).round().astype(np.uint8)[..., None], 3, axis=2)
    depth = (5000 * (1.0 + 0.3 * np.sin(u / 50.0) + 0.2 * np.cos(v / 40.0))).astype(np.uint16)
    depth[100:120, 200:260] = 0
    return color, depth


def test_lens_matches_the_exact_distortion_model():
    prep = FramePreparer(FR1, 3)
    rng = np.random.default_rng(0)
    u = rng.uniform(0, 639, 5000).astype(np.float32)[None]
    v = rng.uniform(0, 479, 5000).astype(np.float32)[None]
    ud, vd = prep.lens(u, v)
    xy = np.stack([(u[0] - FR1.cx) / FR1.fx, (v[0] - FR1.cy) / FR1.fy], -1)
    d = FR1.distortion.distort(xy)
    err = np.hypot(ud[0] - (d[:, 0] * FR1.fx + FR1.cx), vd[0] - (d[:, 1] * FR1.fy + FR1.cy))
    assert np.sqrt(np.mean(err**2)) < 5e-4 and err.max() < 5e-3  # measured 1.4e-4 RMS, 1.4e-3 max
    ud, vd = prep.lens(np.array([[-1.0, 700.0]], np.float32), np.array([[10.0, 10.0]], np.float32))
    assert np.isnan(ud).all() and np.isnan(vd).all()  # outside the pinhole image


def test_lazy_pyramid_is_the_undistorted_frame():
    color, depth = smooth_scene()
    prep = FramePreparer(FR1, 3, min_depth=0.1, max_depth=8.0)
    f = prep(color, depth, 0.0002)
    assert f.distorted and f._pyramid is None
    assert isinstance(f.images[0], DistortedImage) and isinstance(f.depth, DistortedImage)
    np.testing.assert_array_equal(f.pyramid.gray[0], prep.gray(color))
    np.testing.assert_array_equal(f.pyramid.depth, prep.depth(depth, 0.0002), strict=False)
    assert f.pyramid is f.pyramid  # made once
    # pinhole pixels that see no recorded pixel are NaN (never black), and ORB's copy has 0 there
    mx, my = FR1.undistort_maps()
    unseen = (mx < 0) | (my < 0) | (mx > 639) | (my > 479)
    assert unseen.mean() > 0.03 and np.isnan(f.pyramid.gray[0][unseen]).all()
    assert (f.gray8()[unseen] == 0).all()
    assert f.depth_valid_share == pytest.approx(np.count_nonzero(depth) / depth.size)


def test_sampling_through_the_lens_equals_sampling_the_undistorted_image():
    """Level-0 samples at pinhole points: one bilinear lookup of the recorded image through the
    lens, against bilinear samples of the fully undistorted image (two interpolations)."""
    import cv2

    color, depth = smooth_scene()
    prep = FramePreparer(FR1, 3)
    f = prep(color, depth, 0.0002)
    rng = np.random.default_rng(1)
    u = rng.uniform(80, 560, 3000).astype(np.float32)[None]
    v = rng.uniform(60, 420, 3000).astype(np.float32)[None]
    s = f.images[0].sample(u, v)
    ref = cv2.remap(f.pyramid.gray[0], u, v, cv2.INTER_LINEAR)[0]
    assert np.abs(s - ref).max() < 3e-3  # the scene's intensity changes by < 0.02 per pixel
    z = f.depth.sample(u, v)
    zr = cv2.remap(f.pyramid.depth, u, v, cv2.INTER_LINEAR)[0]
    ok = np.isfinite(z) & np.isfinite(zr)
    assert ok.mean() > 0.9 and np.abs(z[ok] - zr[ok]).max() < 0.02


def test_coarse_levels_follow_the_pinhole_pyramid():
    """Level 1 is resampled from the halved recorded image; it agrees with halving the undistorted
    image (the exact pyramid) to the smoothing of one extra interpolation."""
    color, depth = smooth_scene()
    prep = FramePreparer(FR1, 3)
    f = prep(color, depth, 0.0002)
    exact = intensity_pyramid(prep.gray(color), 3)
    for lvl in (1, 2):
        a, b = f.images[lvl], exact[lvl]
        assert a.shape == b.shape == (480 >> lvl, 640 >> lvl)
        m = 40 >> lvl
        d = np.abs(a - b)[m:-m, m:-m]
        assert np.nanmax(d) < 0.01 and np.sqrt(np.nanmean(d**2)) < 2e-3


def test_undistorted_camera_uses_the_recorded_images():
    color, depth = smooth_scene()
    prep = FramePreparer(FR1.pinhole(), 3)
    f = prep(color, depth, 0.0002)
    assert not f.distorted and f._pyramid is not None
    np.testing.assert_array_equal(f.images[0], f.pyramid.gray[0])


def test_prepare_rejects_mismatched_images():
    color, depth = smooth_scene()
    prep = FramePreparer(FR1, 3)
    with pytest.raises(TrackingError, match="depth image is 320x480"):
        prep(color, depth[:, :320], 0.0002)
    with pytest.raises(TrackingError, match="channels"):
        prep.gray_raw(np.zeros((480, 640, 4), np.uint8))


def test_lens_view_reads_the_undistorted_pixels():
    color, depth = smooth_scene()
    prep = FramePreparer(FR1, 3)
    f = prep(color, depth, 0.0002)
    view = f.keyframe_pyramid().gray[0]
    assert view.shape == (480, 640) and f._pyramid is None  # nothing resampled as a whole yet
    rng = np.random.default_rng(2)
    v, u = rng.integers(0, 480, (2, 7)), rng.integers(0, 640, (2, 7))
    full = prep.gray(color)
    np.testing.assert_allclose(view[v, u], full[v, u], atol=1e-6)
    np.testing.assert_allclose(view.full(), full, atol=1e-6, equal_nan=True)


def test_keyframe_levels_from_the_lens_view_equal_those_of_the_full_image():
    from directfusion.slam.keyframe import build_levels

    color, depth = smooth_scene()
    prep = FramePreparer(FR1, 3)
    f = prep(color, depth, 0.0002)
    a = build_levels(f.keyframe_pyramid(), (1500, 1500, 800), 0.01, 0.1, 8.0, 2)
    b = build_levels(f.pyramid, (1500, 1500, 800), 0.01, 0.1, 8.0, 2)
    for la, lb in zip(a, b):
        np.testing.assert_array_equal(la.uv, lb.uv)
        np.testing.assert_allclose(la.system[:8], lb.system[:8], atol=1e-5)
        np.testing.assert_allclose(la.points, lb.points, atol=1e-6)
    assert a[0].n > 500


def test_keyframe_gray_is_made_on_first_use():
    from directfusion.slam.keyframe import Keyframe

    color, depth = smooth_scene()
    prep = FramePreparer(FR1, 3)
    f = prep(color, depth, 0.0002)
    calls = []
    loader = f.gray8_loader()
    kf = Keyframe(0, 0, 0.0, np.eye(4), [], lambda: calls.append(1) or loader(), None, prep.intrinsics)
    assert not kf.evicted and not calls
    g = kf.gray
    assert calls == [1] and g.dtype == np.uint8 and g.shape == (480, 640)
    assert kf.gray is g and calls == [1]
    # the same image as the undistorted frame's (uint8 remap of the recorded uint8 image)
    seen = np.isfinite(f.pyramid.gray[0])  # the uint8 remap blends the image's edge with black
    assert np.abs(g.astype(int) - f.gray8().astype(int))[seen].max() <= 2
    kf.gray = None
    assert kf.evicted and kf.gray is None


@pytest.mark.parametrize("scale", [1 / 5000, 1e-3, 1 / 1000.5])
def test_uint16_depth_to_metres_matches_numpy(scale):
    """The one-pass kernel against numpy: ``float32(raw * scale)`` in range, NaN outside, and the count."""
    prep = FramePreparer(FR1, 3, min_depth=0.1, max_depth=8.0)
    rng = np.random.default_rng(1)
    raw = rng.integers(0, 65536, (480, 640)).astype(np.uint16)
    raw[:10] = 0
    metres = raw.astype(np.float64) * scale
    want = np.where((metres >= 0.1) & (metres <= 8.0), metres.astype(np.float32), np.float32(np.nan))
    lo, hi = np.flatnonzero((np.arange(65536) * scale >= 0.1) & (np.arange(65536) * scale <= 8.0))[[0, -1]]
    raw[10, :4] = (lo - 1, lo, hi, hi + 1)  # the range's edges
    want[10, :4] = (np.nan, np.float32(lo * scale), np.float32(hi * scale), np.nan)
    z, valid = prep._depth_raw_u16(raw, scale)
    np.testing.assert_array_equal(z, want)
    assert z.dtype == np.float32 and valid == int(np.count_nonzero(~np.isnan(want)))
    np.testing.assert_array_equal(prep.depth_raw(raw[::2, ::3], scale), want[::2, ::3])  # a strided view


def test_depth_undistortion_is_the_nearest_recorded_pixel():
    """The gather against a plain-numpy reference: each pinhole pixel takes the recorded pixel at
    its rounded undistortion-map position, NaN where that lies outside the recorded image."""
    prep = FramePreparer(FR1, 3)
    z = np.random.default_rng(2).uniform(0.5, 5.0, (480, 640)).astype(np.float32)
    z[200:210, 300:310] = np.nan
    mx, my = FR1.undistort_maps()
    nx, ny = np.rint(mx), np.rint(my)
    inside = (nx >= 0) & (nx <= 639) & (ny >= 0) & (ny <= 479)
    want = np.full((480, 640), np.nan, np.float32)
    want[inside] = z[ny[inside].astype(int), nx[inside].astype(int)]
    assert 0.9 < inside.mean() < 1.0
    np.testing.assert_array_equal(prep.undistort(z, linear=False), want)

"""Intrinsics and distortion against OpenCV (plumb_bob) and librealsense (Brown-Conrady family)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import pyrealsense2 as rs

from directfusion.camera import DISTORTION_MODELS, Distortion, Intrinsics
from directfusion.errors import RigError
from directfusion.fixtures.realsense import rs_intrinsics
from directfusion.rig import load_rig

COEFFS = (0.11, -0.23, 0.0017, -0.0011, 0.05)
RNG = np.random.default_rng(0)


def cam(model="plumb_bob", coeffs=COEFFS, w=640, h=480):
    return Intrinsics(w, h, 600.5, 601.25, 320.3, 240.7, Distortion(model, coeffs if model != "none" else ()))


def points_in_view(n=500, half_fov=0.45):
    xy = RNG.uniform(-half_fov, half_fov, (n, 2))
    z = RNG.uniform(0.3, 5.0, n)
    return np.c_[xy * z[:, None], z]


def test_project_equals_cv2_projectPoints_for_plumb_bob():
    K = cam("plumb_bob")
    P = points_in_view()
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K.K, K.distortion.as_array())
    np.testing.assert_allclose(K.project(P), ref[:, 0, :], atol=1e-9)
    # TUM fr1's real coefficients too
    tum = load_rig("tum-fr1").color
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), tum.K, tum.distortion.as_array())
    np.testing.assert_allclose(tum.project(P), ref[:, 0, :], atol=1e-9)


@pytest.mark.parametrize("model", ["brown_conrady", "modified_brown_conrady", "inverse_brown_conrady", "none"])
def test_project_equals_librealsense(model):
    K = cam(model)
    ri = rs_intrinsics(K)
    P = points_in_view(300)
    theirs = np.array([rs.rs2_project_point_to_pixel(ri, [float(v) for v in p]) for p in P])
    # librealsense computes in float32: ~1e-4 px at 640 px
    np.testing.assert_allclose(K.project(P), theirs, atol=2e-4)


@pytest.mark.parametrize("model", ["brown_conrady", "inverse_brown_conrady", "none"])
def test_unproject_equals_librealsense_deprojection(model):
    """librealsense deprojects brown_conrady and inverse_brown_conrady (not modified_brown_conrady)."""
    K = cam(model)
    ri = rs_intrinsics(K)
    uv = np.c_[RNG.uniform(0, 639, 300), RNG.uniform(0, 479, 300)]
    depth = RNG.uniform(0.3, 5.0, 300)
    theirs = np.array([rs.rs2_deproject_pixel_to_point(ri, [float(a), float(b)], float(d)) for (a, b), d in zip(uv, depth)])
    ours = K.unproject(uv) * depth[:, None]
    np.testing.assert_allclose(ours, theirs, atol=5e-6 * 5)


@pytest.mark.parametrize("model", [m for m in DISTORTION_MODELS])
def test_unproject_project_round_trip(model):
    K = cam(model)
    uv = np.stack(np.meshgrid(np.linspace(-0.5, 639.5, 41), np.linspace(-0.5, 479.5, 31)), -1).reshape(-1, 2)
    rays = K.unproject(uv)
    assert rays.shape == (len(uv), 3) and np.all(rays[:, 2] == 1)
    np.testing.assert_allclose(K.project(rays * 2.5), uv, atol=1e-8)
    P = points_in_view()
    np.testing.assert_allclose(K.unproject(K.project(P)) * P[:, 2:], P, atol=1e-9)


def test_strong_tum_distortion_round_trip_in_the_whole_image():
    K = load_rig("tum-fr1").color
    uv = np.stack(np.meshgrid(np.arange(0, 640, 8.0), np.arange(0, 480, 8.0)), -1).reshape(-1, 2)
    np.testing.assert_allclose(K.project(K.unproject(uv)), uv, atol=1e-7)
    ref = cv2.undistortPoints(uv[:, None, :], K.K, K.distortion.as_array(), criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14))
    np.testing.assert_allclose(K.unproject(uv)[:, :2], ref[:, 0, :], atol=1e-6)


def test_undistort_maps_equal_cv2_initUndistortRectifyMap():
    for K in (cam("plumb_bob"), load_rig("tum-fr1").color):
        mx, my = K.undistort_maps()
        rx, ry = cv2.initUndistortRectifyMap(K.K, K.distortion.as_array(), np.eye(3), K.K, K.size, cv2.CV_32FC1)
        assert mx.dtype == np.float32 and mx.shape == (K.height, K.width)
        np.testing.assert_allclose(mx, rx, atol=2e-3)
        np.testing.assert_allclose(my, ry, atol=2e-3)
    mx, my = cam("none").undistort_maps()
    v, u = np.mgrid[0:480, 0:640]
    assert np.array_equal(mx, u.astype(np.float32)) and np.array_equal(my, v.astype(np.float32))


def test_pixel_centres_and_matrices():
    K = Intrinsics(640, 480, 500.0, 510.0, 319.5, 239.5)
    np.testing.assert_allclose(K.project(np.array([0.0, 0.0, 2.0])), [319.5, 239.5])
    np.testing.assert_allclose(K.K @ K.K_inv, np.eye(3), atol=1e-15)
    assert K.size == (640, 480) and K.shape == (480, 640)
    half = K.scaled(0.5)
    assert (half.width, half.height) == (320, 240)
    # pixel centre convention: the image centre stays the image centre
    assert (half.cx, half.cy) == (159.5, 119.5) and half.fx == 250.0
    with pytest.raises(RigError, match="undistort first"):
        cam("plumb_bob").scaled(0.5)
    np.testing.assert_allclose(Intrinsics.from_K(K.K, 640, 480).K, K.K)
    with pytest.raises(RigError, match="no skew"):
        Intrinsics.from_K([[500, 1, 320], [0, 500, 240], [0, 0, 1]], 640, 480)
    pts = K.backproject_depth(np.full((480, 640), 2.0))
    np.testing.assert_allclose(pts[239, 319], [-0.5 / 500 * 2, -0.5 / 510 * 2, 2.0])
    with pytest.raises(RigError, match="depth image is 10x10"):
        K.backproject_depth(np.zeros((10, 10)))


@pytest.mark.parametrize(
    "kwargs,msg",
    [
        (dict(width=0), "width"),
        (dict(height=-3), "height"),
        (dict(width=640.5), "width"),
        (dict(fx=-1.0), "positive"),
        (dict(fy=0.0), "positive"),
        (dict(cx=float("nan")), "finite"),
        (dict(fx="a"), "number"),
    ],
)
def test_bad_intrinsics(kwargs, msg):
    base = dict(width=640, height=480, fx=500.0, fy=500.0, cx=320.0, cy=240.0)
    base.update(kwargs)
    with pytest.raises(RigError, match=msg):
        Intrinsics(**base)


def test_bad_distortion():
    with pytest.raises(RigError, match="unknown distortion model 'fisheye'"):
        Distortion("fisheye", (0.1,))
    with pytest.raises(RigError, match="takes no coefficients"):
        Distortion("none", (0.1,))
    with pytest.raises(RigError, match="at most 5"):
        Distortion("plumb_bob", (0.1,) * 6)
    with pytest.raises(RigError, match="finite"):
        Distortion("plumb_bob", (float("inf"),))
    d = Distortion("plumb_bob", (0.1, 0.2))
    assert d.coeffs == (0.1, 0.2, 0.0, 0.0, 0.0) and not d.is_identity
    assert Distortion("brown_conrady", (0, 0, 0, 0, 0)).is_identity

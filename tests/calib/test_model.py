"""The projection model and its analytic Jacobians: against OpenCV and float64 finite differences."""

import cv2
import numpy as np
import pytest

from directfusion.calib.model import INTRINSIC_NAMES, project_points, project_with_jacobians
from directfusion.camera import Distortion, Intrinsics
from directfusion.geometry import so3_exp


def _setup(seed=0, P=40):
    rng = np.random.default_rng(seed)
    theta = np.array([[600.0, 590.0, 320.0, 240.0, -0.25, 0.1, 0.002, -0.001, 0.03],
                      [520.0, 521.0, 310.0, 250.0, 0.26, -0.95, -0.005, 0.003, 1.16]])
    cam_pose = np.array([[0, 0, 0, 0, 0, 0], [0.01, -0.02, 0.005, -0.055, 0.001, 0.002]], float)
    view_pose = np.array([[0.3, -0.2, 0.1, -0.1, -0.05, 0.6], [1e-9, 2e-9, 0.0, 0.02, 0.01, 0.5]], float)
    X = np.column_stack([rng.uniform(0, 0.2, P), rng.uniform(0, 0.15, P), np.zeros(P)])
    cam = rng.integers(0, 2, P)
    view = rng.integers(0, 2, P)
    return theta, cam_pose, view_pose, cam, view, X


def test_projection_matches_cv2_projectPoints():
    theta, cam_pose, view_pose, cam, view, X = _setup()
    uv, *_ = project_with_jacobians(theta, cam_pose, view_pose, cam, view, X)
    for c in range(2):
        for v in range(2):
            m = (cam == c) & (view == v)
            if not m.any():
                continue
            R = so3_exp(cam_pose[c, :3]) @ so3_exp(view_pose[v, :3])
            t = so3_exp(cam_pose[c, :3]) @ view_pose[v, 3:] + cam_pose[c, 3:]
            K = np.array([[theta[c, 0], 0, theta[c, 2]], [0, theta[c, 1], theta[c, 3]], [0, 0, 1]])
            ref, _ = cv2.projectPoints(X[m], cv2.Rodrigues(R)[0], t, K, theta[c, 4:])
            np.testing.assert_allclose(uv[m], ref.reshape(-1, 2), atol=1e-9)


def test_projection_matches_directfusion_camera_model():
    theta, *_ = _setup()
    k = Intrinsics(640, 480, *theta[1, :4], distortion=Distortion("plumb_bob", tuple(theta[1, 4:])))
    p = np.array([[0.1, -0.05, 1.0], [-0.3, 0.2, 1.5], [0.0, 0.0, 2.0]])
    np.testing.assert_allclose(project_points(np.repeat(theta[1:2], 3, 0), p), k.project(p), atol=1e-10)


@pytest.mark.parametrize("block", ["theta", "cam", "view"])
def test_jacobians_match_central_differences(block):
    theta, cam_pose, view_pose, cam, view, X = _setup(seed=3)
    uv, Jt, Jc, Jv = project_with_jacobians(theta, cam_pose, view_pose, cam, view, X)
    arrays = {"theta": theta, "cam": cam_pose, "view": view_pose}
    J = {"theta": Jt, "cam": Jc, "view": Jv}[block]
    idx = {"theta": cam, "cam": cam, "view": view}[block]
    base = arrays[block]
    for row in range(base.shape[0]):
        for j in range(base.shape[1]):
            h = 1e-6 * max(1.0, abs(base[row, j]))
            plus, minus = {k: v.copy() for k, v in arrays.items()}, {k: v.copy() for k, v in arrays.items()}
            plus[block][row, j] += h
            minus[block][row, j] -= h
            up, *_ = project_with_jacobians(plus["theta"], plus["cam"], plus["view"], cam, view, X)
            um, *_ = project_with_jacobians(minus["theta"], minus["cam"], minus["view"], cam, view, X)
            num = (up - um) / (2 * h)
            m = idx == row
            np.testing.assert_allclose(J[m, :, j], num[m], rtol=1e-5, atol=1e-5 * max(1.0, np.abs(num).max()),
                                       err_msg=f"{block}[{row}, {j}]" + (f" ({INTRINSIC_NAMES[j]})" if block == "theta" else ""))


def test_shape_checks():
    theta, cam_pose, view_pose, cam, view, X = _setup()
    with pytest.raises(ValueError, match="theta"):
        project_with_jacobians(theta[:, :8], cam_pose, view_pose, cam, view, X)

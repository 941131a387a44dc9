"""The least-squares solver and its covariance, against OpenCV on the same corners."""

import cv2
import numpy as np
import pytest

from directfusion.calib import CalibrateConfig, SolverConfig, calibrate_observations
from directfusion.calib.board import load_board
from directfusion.camera import Distortion, Intrinsics
from directfusion.fixtures.boards import board_poses, project_corners
from directfusion.rig import Rig

FR1 = (0.262383, -0.953104, -0.005358, 0.002628, 1.163314)  # TUM freiburg1, strong and tangential


def _camera_views(dist=FR1, noise=0.2, seed=0, n=12):
    k = Intrinsics(640, 480, 517.3, 516.5, 318.6, 255.3, Distortion("plumb_bob", dist))
    rig = Rig({"cam": k}, "cam", "cam", 0.001)
    board = load_board("checkerboard-14x9-15mm")
    T = board_poses(rig, board, n_views=n, seed=seed)
    uv = project_corners(rig, board, T)["cam"]
    rng = np.random.default_rng(seed)
    return k, board, uv + rng.normal(0, noise, uv.shape)


@pytest.mark.slow
def test_single_camera_matches_cv2_calibrateCameraExtended():
    k, board, uv = _camera_views()
    cfg = CalibrateConfig(solver=SolverConfig(select_distortion=False, reject_outliers=False))
    res = calibrate_observations({"cam": (k.size, {f"v{i:02d}": c for i, c in enumerate(uv)})}, board, cfg)
    obj = board.object_points().astype(np.float32)
    rms, K, d, _, _, std, _, _ = cv2.calibrateCameraExtended([obj] * len(uv), [c.astype(np.float32) for c in uv], k.size, None, None)
    cr = res.cameras["cam"]
    assert cr.rms_px == pytest.approx(rms, abs=1e-5)
    np.testing.assert_allclose([cr.intrinsics.fx, cr.intrinsics.fy, cr.intrinsics.cx, cr.intrinsics.cy], [K[0, 0], K[1, 1], K[0, 2], K[1, 2]], rtol=1e-6)
    np.testing.assert_allclose(cr.intrinsics.distortion.as_array(), d.ravel(), rtol=1e-3, atol=1e-6)
    ours = np.array([cr.std[n] for n in ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")])
    np.testing.assert_allclose(ours, std.ravel()[:9], rtol=2e-3)


@pytest.mark.slow
def test_strong_distortion_recovered_within_its_uncertainty():
    k, board, uv = _camera_views(seed=4)
    res = calibrate_observations({"cam": (k.size, {f"v{i:02d}": c for i, c in enumerate(uv)})}, board)
    cr = res.cameras["cam"]
    assert cr.fixed == []  # every term of this lens is significant
    est = np.array([cr.intrinsics.fx, cr.intrinsics.fy, cr.intrinsics.cx, cr.intrinsics.cy, *cr.intrinsics.distortion.coeffs])
    true = np.array([k.fx, k.fy, k.cx, k.cy, *k.distortion.coeffs])
    std = np.array([cr.std[n] for n in ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")])
    assert np.all(np.abs(est - true) < 4 * std), (est - true) / std


def test_pinhole_camera_drops_every_distortion_term():
    k, board, uv = _camera_views(dist=(), seed=1)
    res = calibrate_observations({"cam": (k.size, {f"v{i:02d}": c for i, c in enumerate(uv)})}, board)
    cr = res.cameras["cam"]
    assert set(cr.fixed) == {"k1", "k2", "p1", "p2", "k3"}
    assert cr.intrinsics.distortion.model == "none"
    assert [t["dropped"] for t in cr.selection] == [True] * 4


@pytest.mark.slow
def test_fixed_parameters_stay_fixed():
    k, board, uv = _camera_views(dist=(0.1, -0.2, 0, 0, 0), seed=2)
    cfg = CalibrateConfig(solver=SolverConfig(fix=("k3", "p1", "p2"), select_distortion=False))
    cr = calibrate_observations({"cam": (k.size, {f"v{i:02d}": c for i, c in enumerate(uv)})}, board, cfg).cameras["cam"]
    c = cr.intrinsics.distortion.coeffs
    assert c[2] == c[3] == c[4] == 0.0 and cr.std["k3"] == 0.0
    assert c[0] == pytest.approx(0.1, abs=0.01)

"""Real data judges (issue 3, criteria 1 and 2).

1. OpenCV's stereo sample (9x6, square size unknown: 25 mm assumed, the same for OpenCV and us):
   in ``opencv`` mode the per-camera RMS is within 0.01 px of ``cv2.calibrateCamera`` on the same
   detections, K within 0.5 %, and the extrinsics within 0.5 mm / 0.05° of ``cv2.stereoCalibrate``.
2. The D435i set (7x10, 25 mm): fx, fy within 0.1 % of the author's 611.107 / 611.266.

The D435i images carry no licence: they are read from the shared data folder only.
"""

import cv2
import numpy as np
import pytest
from conftest import data_path

from directfusion.calib import CalibrateConfig, SolverConfig, calibrate
from directfusion.geometry import inv_T, so3_log

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def opencv_sample():
    d = data_path("opencv_stereo_chessboard")
    return {"left": f"{d}/left*.jpg", "right": f"{d}/right*.jpg"}


def _cv_reference(res):
    obj = res.board.object_points().astype(np.float32)
    out = {}
    for c, cr in res.cameras.items():
        rms, K, d, _, _ = cv2.calibrateCamera([obj] * len(cr.keys), [cr.corners[k].astype(np.float32) for k in cr.keys], cr.size, None, None)
        out[c] = (rms, K, d)
    L, R = res.cameras["left"], res.cameras["right"]
    shared = [k for k in L.keys if k in R.keys]
    st = cv2.stereoCalibrate([obj] * len(shared), [L.corners[k].astype(np.float32) for k in shared],
                             [R.corners[k].astype(np.float32) for k in shared], out["left"][1], out["left"][2],
                             out["right"][1], out["right"][2], L.size, flags=cv2.CALIB_FIX_INTRINSIC)
    return out, st[5], st[6].ravel()


def test_criterion1_opencv_mode_matches_opencv(opencv_sample):
    res = calibrate(opencv_sample, board="9x6@0.025", config=CalibrateConfig(board="9x6@0.025", solver=SolverConfig(mode="opencv")))
    assert len(res.cameras["left"].keys) == len(res.cameras["right"].keys) == 13  # left01..14 without 10
    assert res.extrinsics["right"].pairs == [f"{i:02d}" for i in (1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14)]
    cv, R, T = _cv_reference(res)
    for c, cr in res.cameras.items():
        rms, K, d = cv[c]
        assert abs(cr.rms_px - rms) < 0.01
        k = cr.intrinsics
        np.testing.assert_allclose([k.fx, k.fy, k.cx, k.cy], [K[0, 0], K[1, 1], K[0, 2], K[1, 2]], rtol=5e-3)
        np.testing.assert_allclose([k.fx, k.fy, k.cx, k.cy], [K[0, 0], K[1, 1], K[0, 2], K[1, 2]], rtol=1e-5)  # in fact exact
    T_right_left = inv_T(res.extrinsics["right"].T_ref_cam)
    assert np.linalg.norm(T_right_left[:3, 3] - T) < 0.5e-3
    assert np.degrees(np.linalg.norm(so3_log(R.T @ T_right_left[:3, :3]))) < 0.05


def test_joint_mode_on_the_opencv_sample(opencv_sample):
    """The joint solve (the default) stays close to OpenCV's separate solves on the same detections."""
    res = calibrate(opencv_sample, board="9x6@0.025")
    cv, R, T = _cv_reference(res)
    for c, cr in res.cameras.items():
        K = cv[c][1]
        np.testing.assert_allclose([cr.intrinsics.fx, cr.intrinsics.fy], [K[0, 0], K[1, 1]], rtol=5e-3)
        assert cr.intrinsics.distortion.coeffs[0] == pytest.approx(cv[c][2].ravel()[0], abs=0.01)  # k1 ~ -0.28
    T_right_left = inv_T(res.extrinsics["right"].T_ref_cam)
    assert np.linalg.norm(T_right_left[:3, 3] - T) < 1e-3
    assert np.degrees(np.linalg.norm(so3_log(R.T @ T_right_left[:3, :3]))) < 0.05


def test_criterion2_d435i_focal_lengths():
    res = calibrate({"rgb": data_path("realsense_d435i_checkerboard", "checker_images")}, board="checkerboard-7x10-25mm")
    cr = res.cameras["rgb"]
    assert len(cr.keys) == 30 and not res.rejections
    assert abs(cr.intrinsics.fx / 611.107 - 1) < 1e-3, cr.intrinsics
    assert abs(cr.intrinsics.fy / 611.266 - 1) < 1e-3, cr.intrinsics
    assert 0.1 < cr.rms_px < 0.3  # the author's 0.6 px comes from a 23 x 23 px cornerSubPix window
    # k3 = -6.5 with all terms free folds the radial profile over inside the image: dropped, with the reason
    assert "k3" in cr.fixed and any("folds over" in t.get("reason", "") for t in cr.selection)


def test_d435i_reference_calibration_file_agrees():
    """The author's npz holds the values criterion 2 quotes."""
    z = np.load(data_path("realsense_d435i_checkerboard", "reference_calibration_commit_4641850",
                          "camera1_935322072654_calibration.npz"))
    K = next(z[k] for k in z.files if z[k].shape == (3, 3))
    assert K[0, 0] == pytest.approx(611.107, abs=1e-3) and K[1, 1] == pytest.approx(611.266, abs=1e-3)


def test_smaller_declared_board_on_the_opencv_sample(opencv_sample):
    """8x6 for the 9x6 board: sub-board detections that visibly continue are refused with the reason."""
    res = calibrate({"left": opencv_sample["left"]}, board="8x6@0.025")
    reasons = [r.reason for r in res.rejections]
    assert any("continues beyond the 8x6 inner corners" in r for r in reasons)

"""One camera alone (calib/single.py): Zhang's start and refinement, the outlier loop, the
distortion model (Wald tests, the radial fold), on exact projected corners."""

import numpy as np
import pytest

from directfusion.calib.board import load_board
from directfusion.calib.findings import Findings
from directfusion.calib.observations import CameraObservations
from directfusion.calib.single import calibrate_alone, find_outlier, pose6, pose_T, radial_fold
from directfusion.calib.solver import SolverConfig
from directfusion.camera import Distortion, Intrinsics
from directfusion.fixtures.boards import board_poses, project_corners
from directfusion.geometry import make_T, so3_exp
from directfusion.rig import Rig


def _views(dist=(0.1, -0.2, 0.0, 0.0, 0.0), noise=0.1, n=12, seed=0):
    k = Intrinsics(640, 480, 600.0, 601.0, 321.0, 239.0, Distortion("plumb_bob", dist) if dist else Distortion())
    board = load_board("checkerboard-14x9-15mm")
    T = board_poses(Rig({"cam": k}, "cam", "cam", 0.001), board, n_views=n, seed=seed)
    uv = project_corners(Rig({"cam": k}, "cam", "cam", 0.001), board, T)["cam"]
    uv = uv + np.random.default_rng(seed).normal(0, noise, uv.shape)
    return k, board, CameraObservations("cam", k.size, {f"v{i:02d}": c for i, c in enumerate(uv)})


def test_a_misdetected_view_is_rejected_and_the_camera_recovered():
    k, board, obs = _views()
    obs.corners["v03"] = obs.corners["v03"] + np.random.default_rng(1).normal(0, 2.0, (board.n_corners, 2))
    findings = Findings()
    s = calibrate_alone(obs, board, SolverConfig(), 3, findings)
    assert [r.key for r in findings.rejections] == ["v03"] and findings.rejections[0].stage == "camera"
    assert "v03" not in obs.corners and "v03" not in s.keys and len(s.keys) == 11
    assert s.theta[:4] == pytest.approx([600.0, 601.0, 321.0, 239.0], rel=2e-3)
    assert s.rms < 0.2
    assert set(s.fixed) >= {"p1", "p2"}  # the tangential terms are not there: dropped by the Wald test


def test_find_outlier_keeps_min_views_and_takes_the_worst_group():
    cfg = SolverConfig(outlier_factor=3.0, outlier_min_px=0.5)
    rms = np.array([0.2, 0.2, 0.2, 0.2, 5.0, 0.3, 0.3, 0.3, 0.3, 2.0])
    keep = np.ones(10, bool)
    group = np.array([0] * 5 + [1] * 5)
    assert find_outlier(rms, keep, cfg, 3, group) == 4  # 5.0 / 0.6 beats 2.0 / 0.9
    keep[4] = False
    assert find_outlier(rms, keep, cfg, 3, group) == 9
    assert find_outlier(rms, keep, cfg, 5, group) is None  # a group of 5 keeps them all
    assert find_outlier(np.full(6, 0.4), np.ones(6, bool), cfg, 3) is None


def test_pose_layout_round_trip():
    T = make_T(so3_exp(np.array([0.3, -0.2, 0.1])), np.array([0.1, 0.2, 0.9]))
    np.testing.assert_allclose(pose_T(pose6(T)), T, atol=1e-12)


def test_radial_fold_detection():
    assert radial_fold(np.array([600, 600, 320, 240, 0.1, -0.2, 0, 0, 0.0]), (640, 480)) is None
    # the D435i fit with every term free: k2 = 1.67, k3 = -6.5 folds over near the image corners
    r = radial_fold(np.array([612.5, 612.9, 317.8, 238.2, -0.031, 1.67, 0, 0, -6.5]), (640, 480))
    assert r is not None and 0.5 < r < 0.66

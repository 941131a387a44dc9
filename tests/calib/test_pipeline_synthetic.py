"""The calibration pipeline on the synthetic D415 (exact ground truth), corner-level noise.

Issue 3, criterion 3: 12 views per camera, 0.2 px corner noise -> K within 0.1 %, baseline within
0.2 mm, rotations within 0.05°, and standard deviations consistent with the true errors.
"""

import numpy as np
import pytest

from directfusion.calib import CalibrateConfig, calibrate_observations
from directfusion.errors import CalibrationError
from directfusion.fixtures.boards import project_corners, render_board_views, synthetic_d415_rig
from directfusion.geometry import inv_T, make_T, so3_exp, so3_log
from directfusion.io.atomic import atomic_write_text


@pytest.fixture(scope="module")
def views():
    return render_board_views(render=False, seed=1)


def _obs(views, corners, cams=None, stems=None):
    stems = stems or views.stems
    return {c: (views.rig.intrinsics(c).size, {s: corners[c][views.stems.index(s)] for s in stems})
            for c in (cams or views.rig.cameras)}


def _errors(res, rig):
    out = {}
    for c, cr in res.cameras.items():
        k, t = cr.intrinsics, rig.intrinsics(c)
        for p in ("fx", "fy", "cx", "cy"):
            out[f"{c}.{p}"] = (getattr(k, p) - getattr(t, p), cr.std[p])
    for c, ex in res.extrinsics.items():
        T_true = rig.T_ref_cam[c]
        dt = ex.T_ref_cam[:3, 3] - T_true[:3, 3]
        dr = np.degrees(so3_log(ex.T_ref_cam[:3, :3] @ T_true[:3, :3].T))  # left error, reference axes
        for i, a in enumerate("xyz"):
            out[f"{c}.t{a}"] = (dt[i], ex.std_translation_m[i])
            out[f"{c}.r{a}"] = (dr[i], ex.std_rotation_deg[i])
    return out


@pytest.mark.slow
def test_criterion3_synthetic_d415(views):
    rig = views.rig
    for seed in (11, 12, 13):
        res = calibrate_observations(_obs(views, views.noisy_corners(0.2, seed)), views.board)
        assert not res.rejections and not res.warnings
        for c, cr in res.cameras.items():
            k, t = cr.intrinsics, rig.intrinsics(c)
            assert abs(k.fx / t.fx - 1) < 1e-3 and abs(k.fy / t.fy - 1) < 1e-3, (c, k, t)
            assert np.linalg.norm(k.K - t.K) / np.linalg.norm(t.K) < 1e-3
            assert max(abs(k.cx - t.cx), abs(k.cy - t.cy)) < 1.0
        for c, ex in res.extrinsics.items():
            T_true = rig.T_ref_cam[c]
            assert abs(np.linalg.norm(ex.T_ref_cam[:3, 3]) - np.linalg.norm(T_true[:3, 3])) < 0.2e-3
            assert np.degrees(np.linalg.norm(so3_log(ex.T_ref_cam[:3, :3] @ T_true[:3, :3].T))) < 0.05
        # the IR cameras are pinhole (a term the test keeps by chance, p = 0.001 per test, must be
        # harmless), the RGB camera keeps its radial terms
        for c in ("left", "right"):
            k = res.cameras[c].intrinsics
            xy = np.array([[-0.5, -0.5], [639.5, 479.5]]) - [k.cx, k.cy]
            xy = xy / [k.fx, k.fy]
            assert np.abs((k.distortion.distort(xy) - xy) * k.fx).max() < 0.5
        assert res.cameras["rgb"].intrinsics.distortion.coeffs[0] == pytest.approx(0.1, abs=0.01)


@pytest.mark.slow
def test_standard_deviations_match_the_spread_of_errors(views):
    """z = error / reported std over independent noise draws: RMS near 1, no wild outliers."""
    z: dict[str, list[float]] = {}
    for seed in range(100, 112):
        res = calibrate_observations(_obs(views, views.noisy_corners(0.2, seed)), views.board)
        for name, (err, std) in _errors(res, views.rig).items():
            z.setdefault(name, []).append(err / std)
    Z = np.array(list(z.values()))  # (parameters, draws)
    rms_all = float(np.sqrt(np.mean(Z**2)))
    assert 0.75 < rms_all < 1.3, rms_all
    per_param = np.sqrt(np.mean(Z**2, axis=1))
    assert np.all(per_param < 2.0), dict(zip(z, per_param.round(2)))
    assert np.mean(np.abs(Z) > 3) < 0.02


def test_outlier_view_is_rejected_with_the_reason(views):
    corners = views.noisy_corners(0.2, 3)
    rng = np.random.default_rng(0)
    corners["right"][4] = corners["right"][4] + rng.normal(0, 2.0, corners["right"][4].shape)
    res = calibrate_observations(_obs(views, corners), views.board)
    (rej,) = res.rejections
    assert (rej.camera, rej.key, rej.stage) == ("right", "view04", "camera") and "reprojection RMS" in rej.reason
    assert "view04" not in res.cameras["right"].keys and len(res.cameras["right"].keys) == 11
    assert abs(res.cameras["right"].intrinsics.fx / views.rig.intrinsics("right").fx - 1) < 1e-3


def test_views_not_taken_together_are_unpaired(views):
    """The board moved between the left and rgb shots of view 7: rgb keeps it for its intrinsics only."""
    corners = views.noisy_corners(0.2, 4)
    T = views.T_ref_board[7].copy()
    moved = make_T(so3_exp([0.0, 0.05, 0.0]) @ T[:3, :3], T[:3, 3] + [0.03, 0.01, 0.0])
    corners["rgb"][7] = project_corners(views.rig, views.board, moved[None], ["rgb"])["rgb"][0]
    res = calibrate_observations(_obs(views, corners), views.board)
    (rej,) = res.rejections
    assert (rej.camera, rej.key, rej.stage) == ("rgb", "view07", "pair") and "same moment" in rej.reason
    assert "view07" in res.cameras["rgb"].keys and "view07" not in res.extrinsics["rgb"].pairs
    ex = res.extrinsics["rgb"]
    T_true = views.rig.T_ref_cam["rgb"]
    assert np.linalg.norm(ex.T_ref_cam[:3, 3] - T_true[:3, 3]) < 0.5e-3


def test_cameras_are_chained_through_shared_views(views):
    """rgb never saw the board together with left, only with right: T_left_rgb = T_left_right T_right_rgb."""
    corners = views.noisy_corners(0.2, 5)
    obs = _obs(views, corners)
    for s in views.stems[:6]:
        del obs["rgb"][1][s]
    for s in views.stems[6:]:
        del obs["left"][1][s]
    res = calibrate_observations(obs, views.board)
    assert res.extrinsics["rgb"].parent == "right"
    T_true = views.rig.T_ref_cam["rgb"]
    assert np.linalg.norm(res.extrinsics["rgb"].T_ref_cam[:3, 3] - T_true[:3, 3]) < 0.5e-3
    assert any("only 6 usable views" in w for w in res.warnings)


def test_single_camera_gives_intrinsics_only(views):
    res = calibrate_observations(_obs(views, views.noisy_corners(0.2, 6), cams=["rgb"]), views.board)
    assert list(res.rig.cameras) == ["rgb"] and res.extrinsics == {}
    assert res.rig.depth_camera == res.rig.color_camera == "rgb"


def test_too_few_views_is_an_error_and_few_is_a_warning(views):
    corners = views.noisy_corners(0.2, 7)
    res = calibrate_observations(_obs(views, corners, stems=views.stems[:8]), views.board)
    assert sum("only 8 usable views (12 recommended)" in w for w in res.warnings) == 3
    with pytest.raises(CalibrationError, match="camera left: only 2 usable view"):
        calibrate_observations(_obs(views, corners, stems=views.stems[:2]), views.board)


def test_no_common_stems_is_an_error(views):
    corners = views.noisy_corners(0.2, 8)
    obs = _obs(views, corners, cams=["left", "rgb"])
    obs["rgb"] = (obs["rgb"][0], {f"other{k}": v for k, v in obs["rgb"][1].items()})
    with pytest.raises(CalibrationError, match="no common stems between camera"):
        calibrate_observations(obs, views.board)


def test_low_coverage_is_warned():
    rig = synthetic_d415_rig()
    from directfusion.calib.board import load_board

    board = load_board("checkerboard-9x6-25mm")
    c = np.array([0.1, 0.0625, 0.0])
    poses = []
    for k in range(12):
        R = so3_exp([0.3 * np.cos(k), 0.3 * np.sin(k), 0.1])
        poses.append(make_T(R, np.array([0.02 * np.cos(2 * k), 0.02 * np.sin(2 * k), 1.3]) - R @ c))
    corners = project_corners(rig, board, np.stack(poses), ["left"])["left"]
    res = calibrate_observations({"left": ((640, 480), {f"v{k}": x for k, x in enumerate(corners)})}, board,
                                 CalibrateConfig(min_coverage=0.3))
    assert any("cover only" in w for w in res.warnings)
    assert res.cameras["left"].coverage < 0.3


def test_rig_fields_follow_the_conventions(views, tmp_path):
    from directfusion.rig import Rig

    res = calibrate_observations(_obs(views, views.noisy_corners(0.2, 9)), views.board, CalibrateConfig(depth_scale=0.00025))
    rig = res.rig
    assert (rig.reference, rig.depth_camera, rig.color_camera, rig.depth_scale) == ("left", "left", "rgb", 0.00025)
    p = tmp_path / "rig.yaml"
    atomic_write_text(p, rig.to_yaml())
    back = Rig.load(p)
    for c in rig.cameras:
        cal = back.cameras[c].calibration
        assert set(cal) == {"rms_px", "views", "std"} and cal["views"] == 12
        assert set(cal["std"]) == {"fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"}
    assert set(back.extrinsics_std) == {"T_left_right", "T_left_rgb"}
    np.testing.assert_allclose(back.T_ref_cam["right"], rig.T_ref_cam["right"], atol=1e-12)
    assert inv_T(back.T_ref_cam["right"])[0, 3] == pytest.approx(-0.0550154, abs=2e-4)  # T_right_left, paper eq. 4

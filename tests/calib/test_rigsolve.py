"""The rig from cameras calibrated alone (calib/rigsolve.py): both solver modes on the synthetic
D415's projected corners (exact truth), pairing, coverage."""

import numpy as np
import pytest

from directfusion.calib.findings import Findings
from directfusion.calib.observations import CameraObservations
from directfusion.calib.rigsolve import coverage, initial_extrinsics, opencv_style, refine_jointly
from directfusion.calib.single import calibrate_alone
from directfusion.calib.solver import SolverConfig
from directfusion.fixtures.boards import project_corners, render_board_views
from directfusion.geometry import make_T, rotation_angle_deg, so3_exp


@pytest.fixture(scope="module")
def views():
    return render_board_views(render=False, seed=2)


def _solve_alone(views, corners, cfg):
    obs = {c: CameraObservations(c, views.rig.intrinsics(c).size, dict(zip(views.stems, corners[c])))
           for c in views.rig.cameras}
    singles = {c: calibrate_alone(o, views.board, cfg, 3, Findings()) for c, o in obs.items()}
    return obs, singles


def _extrinsic_errors(solution, rig):
    out = []
    for c, ex in solution.extrinsics.items():
        T = rig.T_ref_cam[c]
        out.append((np.linalg.norm(ex.T_ref_cam[:3, 3] - T[:3, 3]), rotation_angle_deg(ex.T_ref_cam[:3, :3] @ T[:3, :3].T)))
    return np.array(out)


def test_both_modes_recover_the_rig(views):
    corners = views.noisy_corners(0.1, 7)
    for mode in ("joint", "opencv"):
        cfg = SolverConfig(mode=mode)
        obs, singles = _solve_alone(views, corners, cfg)
        findings = Findings()
        sol = refine_jointly(obs, singles, views.board, cfg, 3, findings) if mode == "joint" else \
            opencv_style(obs, singles, views.board, cfg)
        assert list(sol.cameras) == ["left", "right", "rgb"] and set(sol.extrinsics) == {"right", "rgb"}
        e = _extrinsic_errors(sol, views.rig)
        # the opencv mode keeps every distortion term (no model selection): looser rotations
        assert e[:, 0].max() < 0.5e-3 and e[:, 1].max() < (0.05 if mode == "joint" else 0.1), (mode, e)
        for c, cr in sol.cameras.items():
            assert abs(cr.intrinsics.fx / views.rig.intrinsics(c).fx - 1) < 2e-3
            assert len(cr.keys) == len(views.stems) and cr.rms_px < 0.3
        assert not findings.rejections
        assert (sol.solver.get("mode") == "opencv") == (mode == "opencv")


def test_a_pair_not_taken_together_is_unpaired(views):
    corners = {c: v.copy() for c, v in views.noisy_corners(0.1, 8).items()}
    T = views.T_ref_board[5]
    moved = make_T(so3_exp([0.0, 0.06, 0.0]) @ T[:3, :3], T[:3, 3] + [0.03, 0.0, 0.0])
    corners["right"][5] = project_corners(views.rig, views.board, moved[None], ["right"])["right"][0]
    cfg = SolverConfig()
    obs, singles = _solve_alone(views, corners, cfg)
    findings = Findings()
    placed, details, unpaired = initial_extrinsics(obs, singles, views.board, cfg, findings)
    assert unpaired == {("right", views.stems[5])} and views.stems[5] not in details["right"]["pairs"]
    assert [r.stage for r in findings.rejections] == ["pair"]
    assert set(placed) == {"left", "right", "rgb"} and np.allclose(placed["left"], np.eye(4))


def test_coverage_is_the_share_of_the_image_under_the_boards(views):
    full = np.array([[0, 0], [640, 0], [640, 480], [0, 480]], float)
    assert coverage([full], (640, 480), views.board) == pytest.approx(1.0, abs=0.01)
    left_half = np.array([[0, 0], [320, 0], [320, 480], [0, 480]], float)
    assert coverage([left_half, left_half], (640, 480), views.board) == pytest.approx(0.5, abs=0.02)

"""Trajectory evaluation against evo (its Python API, on the shared TUM trajectories) and exact cases."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import data_path
from directfusion.errors import TrajectoryError
from directfusion.evaluation import (
    EvaluationConfig,
    Evaluator,
    apply_alignment,
    associate,
    render_plot,
    rpe_errors,
    statistics,
    umeyama,
)
from directfusion.geometry import make_T
from directfusion.io.trajectory import Trajectory, read_tum

evo_file = pytest.importorskip("evo.tools.file_interface")
from evo.core import metrics, sync  # noqa: E402
from evo.core.metrics import PoseRelation, Unit  # noqa: E402
from evo.core.trajectory import PoseTrajectory3D  # noqa: E402

EVO = ("evo_tum_trajectories", "test", "data")
STATS = ("rmse", "mean", "median", "std", "min", "max")


def evo_reference(gt_path, est_path, sim3: bool, delta: int, max_diff: float = 0.02):
    """evo_ape -a / evo_rpe -a (-as with sim3), --delta frames, consecutive pairs, via evo's API."""
    ref = evo_file.read_tum_trajectory_file(str(gt_path))
    est = evo_file.read_tum_trajectory_file(str(est_path))
    ref, est = sync.associate_trajectories(ref, est, max_diff=max_diff)
    est = copy.deepcopy(est)
    est.align(ref, correct_scale=sim3)
    out = {"matched": ref.num_poses, "timestamps": ref.timestamps}
    ape = metrics.APE(PoseRelation.translation_part)
    ape.process_data((ref, est))
    out["ate"] = ape.get_all_statistics()
    for key, rel in (("rpe_t", PoseRelation.translation_part), ("rpe_r", PoseRelation.rotation_angle_deg)):
        rpe = metrics.RPE(rel, delta, Unit.frames, all_pairs=False)
        rpe.process_data((ref, est))
        out[key] = rpe.get_all_statistics()
        out[key + "_n"] = len(rpe.error)
    return out


@pytest.mark.realdata
@pytest.mark.parametrize(
    "name,sim3,delta",
    [
        ("rgbdslam", False, 1),
        ("rgbdslam", True, 1),
        ("rgbdslam", False, 10),
        ("rgbdslam_drift", False, 1),
        ("rgbdslam_drift", True, 3),
        ("ORB_kf_mono", True, 1),
        ("ORB_kf_mono", False, 2),
    ],
)
def test_agrees_with_evo_on_the_shared_trajectories(name, sim3, delta):
    gt_path = data_path(*EVO, "freiburg1_xyz-groundtruth.txt")
    est_path = data_path(*EVO, f"freiburg1_xyz-{name}.txt")
    ref = evo_reference(gt_path, est_path, sim3, delta)
    res = Evaluator(EvaluationConfig(sim3=sim3, delta=delta)).run(read_tum(est_path), read_tum(gt_path))
    assert res.matched == ref["matched"]
    assert np.array_equal(res.timestamps, ref["timestamps"])
    for k in STATS:
        assert res.ate[k] == pytest.approx(ref["ate"][k], abs=1e-9), k
        assert res.rpe_translation[k] == pytest.approx(ref["rpe_t"][k], abs=1e-9), k
        assert res.rpe_rotation[k] == pytest.approx(ref["rpe_r"][k], abs=1e-7), k
    assert res.rpe_pairs == ref["rpe_t_n"]
    if name == "ORB_kf_mono" and sim3:
        assert 1.05 < res.scale < 1.15  # monocular: arbitrary scale, recovered by Sim(3)


@pytest.mark.realdata
def test_association_when_the_estimate_is_the_longer_trajectory():
    """evo matches from the shorter trajectory: here a ground truth thinned to 1 Hz."""
    gt = read_tum(data_path(*EVO, "freiburg1_xyz-groundtruth.txt"))
    est = read_tum(data_path(*EVO, "freiburg1_xyz-rgbdslam.txt"))
    thin = Trajectory(gt.timestamps[::100], gt.poses[::100])
    i_gt, i_est = associate(thin.timestamps, est.timestamps, 0.02)
    ref_gt = PoseTrajectory3D(poses_se3=list(thin.poses), timestamps=thin.timestamps)
    ref_est = PoseTrajectory3D(poses_se3=list(est.poses), timestamps=est.timestamps)
    a, b = sync.associate_trajectories(ref_gt, ref_est, max_diff=0.02)
    assert len(i_gt) == a.num_poses > 0
    assert np.array_equal(thin.timestamps[i_gt], a.timestamps)
    assert np.array_equal(est.timestamps[i_est], b.timestamps)


def test_association_matches_evo_on_random_timestamps():
    rng = np.random.default_rng(7)
    for trial in range(40):
        n1, n2 = rng.integers(1, 60, 2)
        t1 = np.sort(rng.choice(np.arange(0, 3, 0.005), n1, replace=False))
        t2 = np.sort(rng.choice(np.arange(0, 3, 0.005), n2, replace=False)) + rng.choice([0, 0.0025, 0.01])
        i1, i2 = associate(t1, t2, 0.02)
        T1 = PoseTrajectory3D(poses_se3=[np.eye(4)] * n1, timestamps=t1)
        T2 = PoseTrajectory3D(poses_se3=[np.eye(4)] * n2, timestamps=t2)
        try:
            a, b = sync.associate_trajectories(T1, T2, max_diff=0.02)
        except sync.SyncException:
            assert len(i1) == 0
            continue
        assert np.array_equal(t1[i1], a.timestamps) and np.array_equal(t2[i2], b.timestamps), trial


def test_association_hand_made():
    gt = np.array([0.0, 1.0, 2.0, 3.0])
    # est 0.99 and 1.01 both nearest gt 1.0 (the shorter one is matched, gt 1.0 serves twice);
    # 2.5 is 0.5 from both neighbours (outside max_diff); 3.02 is exactly max_diff away (kept)
    est = np.array([0.99, 1.01, 2.5, 3.02])
    i_gt, i_est = associate(gt, est, max_diff=0.02)
    # equal lengths: the estimate is the "shorter" side, as in evo (traj_2 unless traj_2 is longer)
    assert i_est.tolist() == [0, 1, 3] and i_gt.tolist() == [1, 1, 3]
    # a tie goes to the earlier pose
    i_gt, i_est = associate(np.array([0.0, 0.02, 5.0]), np.array([0.01, 4.0]), max_diff=0.02)
    assert list(zip(i_gt, i_est)) == [(0, 0)]
    assert associate(np.array([0.0, 1.0]), np.array([5.0]), 0.02)[0].size == 0


def _random_trajectory(n=60, seed=0):
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.03, 0.04, n))
    pos = np.cumsum(rng.normal(scale=0.02, size=(n, 3)), axis=0) + [1.0, 2.0, 0.5]
    rot = Rotation.from_rotvec(np.cumsum(rng.normal(scale=0.03, size=(n, 3)), axis=0)).as_matrix()
    return Trajectory(t, make_T(rot, pos))


def test_exact_sim3_and_se3_transforms_are_undone():
    gt = _random_trajectory()
    S = make_T(Rotation.from_rotvec([0.3, -1.1, 0.4]).as_matrix(), [3.0, -2.0, 0.7])
    s = 0.37
    P = gt.poses.copy()
    P[:, :3, 3] *= s
    est = Trajectory(gt.timestamps + 0.004, S[None] @ P)  # 4 ms clock offset: still associated
    res = Evaluator(EvaluationConfig(sim3=True)).run(est, gt)
    assert res.matched == len(gt)
    assert res.scale == pytest.approx(1 / s, rel=1e-12)
    assert res.ate["max"] < 1e-12 and res.rpe_translation["max"] < 1e-12 and res.rpe_rotation["max"] < 1e-6
    rigid = Trajectory(gt.timestamps, S[None] @ gt.poses)
    res = Evaluator().run(rigid, gt)
    assert res.scale == 1.0 and res.ate["max"] < 1e-12
    np.testing.assert_allclose(make_T(res.rotation, res.translation) @ S, np.eye(4), atol=1e-12)


def test_hand_computed_ate_and_rpe():
    # ground truth: 4 poses 1 m apart along x, no rotation; the estimate errs by +0.1 m in y at
    # pose 2 and turns 10 degrees about z at pose 3
    ts = np.arange(4.0)
    gt = make_T(np.eye(3)[None].repeat(4, 0), [[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
    est = gt.copy()
    est[2, 1, 3] = 0.1
    est[3, :3, :3] = Rotation.from_euler("z", 10, degrees=True).as_matrix()
    t_err, r_err = rpe_errors(gt, est, 1)
    # pairs (0,1): exact; (1,2): relative motion off by (0, 0.1, 0); (2,3): off by (0, -0.1, 0) and 10 deg
    np.testing.assert_allclose(t_err, [0.0, 0.1, 0.1], atol=1e-12)
    np.testing.assert_allclose(r_err, [0.0, 0.0, 10.0], atol=1e-9)
    t2, r2 = rpe_errors(gt, est, 2)  # pairs (0, 2) only
    np.testing.assert_allclose(t2, [0.1], atol=1e-12)
    assert statistics(np.array([3.0, 4.0])) == {"rmse": np.sqrt(12.5), "mean": 3.5, "median": 3.5, "std": 0.5, "min": 3.0, "max": 4.0}
    # ATE: the estimate is the ground-truth unit square scaled by 2 about its centre. SE(3)
    # alignment can only centre it (rotation identity), leaving each corner sqrt(0.5) m off;
    # Sim(3) undoes it exactly
    square = make_T(np.eye(3)[None].repeat(4, 0), [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    big = square.copy()
    big[:, :3, 3] = (square[:, :3, 3] - [0.5, 0.5, 0]) * 2 + [7, 8, 9]
    res = Evaluator().run(Trajectory(ts, big), Trajectory(ts, square))
    np.testing.assert_allclose(res.rotation, np.eye(3), atol=1e-12)
    assert res.ate["rmse"] == pytest.approx(np.sqrt(0.5), abs=1e-12)
    assert res.ate["max"] == pytest.approx(np.sqrt(0.5), abs=1e-12)
    res = Evaluator(EvaluationConfig(sim3=True)).run(Trajectory(ts, big), Trajectory(ts, square))
    assert res.scale == pytest.approx(0.5) and res.ate["max"] < 1e-12
    np.testing.assert_allclose(res.est_aligned, apply_alignment(big, res.rotation, res.translation, res.scale))


def test_umeyama_against_scipy_kabsch():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(50, 3))
    R_true = Rotation.random(random_state=3).as_matrix()
    y = 2.5 * x @ R_true.T + [1, 2, 3] + rng.normal(scale=1e-3, size=(50, 3))
    R, t, s = umeyama(x, y, with_scale=True)
    assert s == pytest.approx(2.5, rel=1e-3)
    est, _ = Rotation.align_vectors(y - y.mean(0), x - x.mean(0))
    np.testing.assert_allclose(R, est.as_matrix(), atol=1e-9)
    R1, _, s1 = umeyama(x, y, with_scale=False)
    assert s1 == 1.0 and np.allclose(R1, R, atol=1e-9)  # the rotation does not depend on the scale


def test_degenerate_and_insufficient_inputs():
    ts = np.arange(5.0)
    line = make_T(np.eye(3)[None].repeat(5, 0), np.outer(ts, [1.0, 0.0, 0.0]))
    with pytest.raises(TrajectoryError, match="degenerate"):
        Evaluator().run(Trajectory(ts, line), Trajectory(ts, line))
    gt = _random_trajectory(5)
    with pytest.raises(TrajectoryError, match="only 2 pose"):
        Evaluator().run(Trajectory(gt.timestamps[:2], gt.poses[:2]), gt)
    with pytest.raises(TrajectoryError, match="no timestamps of .* match .* within 0.02 s"):
        Evaluator().run(Trajectory(gt.timestamps + 100, gt.poses), gt)
    with pytest.raises(TrajectoryError, match="--delta 10 leaves no pose pairs among 5"):
        Evaluator(EvaluationConfig(delta=10)).run(gt, gt)
    for bad in (EvaluationConfig(delta=0), EvaluationConfig(max_diff=0.0), EvaluationConfig(max_diff=float("nan"))):
        with pytest.raises(TrajectoryError):
            Evaluator(bad)


def test_plot_is_a_top_view_image():
    import cv2

    gt = _random_trajectory(80, seed=4)
    res = Evaluator().run(gt, gt)
    png = render_plot(res, "png", title="t")
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 300
    red = (img[..., 2] > 150) & (img[..., 1] < 100) & (img[..., 0] < 100)
    assert red.sum() > 100  # the estimate is drawn
    assert render_plot(res, "svg").lstrip().startswith(b"<?xml")
    assert render_plot(res, "pdf").startswith(b"%PDF")

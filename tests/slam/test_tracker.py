"""The tracker end to end: TUM fr1/rpy accuracy (real data), synthetic room, robustness, API."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from directfusion.errors import CaptureError, TrackingError
from directfusion.fixtures import SyntheticCapture
from directfusion.geometry import inv_T, se3_exp
from directfusion.io import open_capture
from directfusion.io.trajectory import read_tum
from directfusion.rig import load_rig
from directfusion.slam import Tracker, TrackerConfig, track_capture
from directfusion.geometry import pose_delta
from conftest import data_path


def evo_metrics(ts, poses, gt_ts, gt_poses, max_diff=0.01):
    """evo's RPE (delta 1 frame, RMSE) and SE(3)-aligned ATE RMSE."""
    from evo.core import metrics, sync
    from evo.core.metrics import PoseRelation, Unit
    from evo.core.trajectory import PoseTrajectory3D

    est = PoseTrajectory3D(poses_se3=list(poses), timestamps=np.asarray(ts))
    gt = PoseTrajectory3D(poses_se3=list(gt_poses), timestamps=np.asarray(gt_ts))
    gt, est = sync.associate_trajectories(gt, est, max_diff=max_diff)
    out = {}
    for key, rel in (("t", PoseRelation.translation_part), ("r", PoseRelation.rotation_angle_deg)):
        m = metrics.RPE(rel, delta=1, delta_unit=Unit.frames, all_pairs=False)
        m.process_data((gt, est))
        out[key] = m.get_statistic(metrics.StatisticsType.rmse)
    e = copy.deepcopy(est)
    e.align(gt, correct_scale=False)
    m = metrics.APE(PoseRelation.translation_part)
    m.process_data((gt, e))
    out["ate"] = m.get_statistic(metrics.StatisticsType.rmse)
    return out


@pytest.fixture(scope="module")
def tum():
    path = data_path("tum_fr1_rpy")
    cap = open_capture(path, "tum-fr1")
    frames = [cap.frame(i) for i in range(len(cap))]
    gt = read_tum(path / "groundtruth.txt")
    return cap, frames, gt


def run(frames, config=None):
    tr = Tracker(load_rig("tum-fr1"), config or TrackerConfig())
    return tr, [tr.track(f) for f in frames]


@pytest.mark.slow
@pytest.mark.realdata
def test_tum_fr1_rpy_accuracy(tum):
    """Issue 5, done-when 1: per-frame RPE <= 5.0 mm and <= 0.40 deg (DVO's CPU reference: 6.1 mm /
    0.46 deg), evo's association (nearest ground truth within 10 ms). Measured 4.61 mm / 0.355 deg,
    ATE 27 mm; without the frame clock (poses at the exposure times reported at the jittery
    stamps) 4.56 mm / 0.431 deg."""
    cap, frames, gt = tum
    tr, res = run(frames)
    assert [r.state for r in res].count("ok") == len(res)
    m = evo_metrics([r.timestamp for r in res], [r.T_world_cam for r in res], gt.timestamps, gt.poses)
    assert m["t"] <= 5.0e-3
    assert m["r"] <= 0.40
    assert m["ate"] < 0.05
    assert 10 <= len(tr.keyframes) <= 110
    assert all(r.iterations[0] > 0 for r in res[1:])
    # the poses are the exposure poses moved to the stamps: by the stamps' jitter (+-4 ms on fr1)
    offsets = np.array([r.exposure_time - r.timestamp for r in res[10:]])
    assert np.abs(offsets).max() < 6e-3 and np.abs(offsets).mean() > 1e-3


@pytest.mark.slow
@pytest.mark.realdata
def test_tum_keyframe_reference_mode(tum):
    cap, frames, gt = tum
    tr, res = run(frames[:100], TrackerConfig(reference="keyframe", keyframe_max_rotation_deg=3.0))
    m = evo_metrics([r.timestamp for r in res], [r.T_world_cam for r in res], gt.timestamps, gt.poses)
    assert m["t"] < 7e-3 and m["r"] < 0.55
    assert sum(r.is_keyframe for r in res) < 80


def black(f):
    g = copy.copy(f)
    g.color = np.zeros_like(f.color)
    return g


def no_depth(f):
    g = copy.copy(f)
    g.depth = np.zeros_like(f.depth)
    return g


def pose_error(gt, frames, res, i, anchor=0):
    """Error of result i against the ground truth, both relative to frame ``anchor``."""
    G0, G = gt.lookup(frames[anchor].timestamp), gt.lookup(frames[i].timestamp)
    E0, E = res[anchor].T_world_cam, res[i].T_world_cam
    return pose_delta(inv_T(inv_T(G0) @ G) @ (inv_T(E0) @ E))


@pytest.mark.slow
@pytest.mark.realdata
def test_robust_to_black_frames(tum):
    """Done-when 4: ten black frames -> lost, then relocalised when the view returns; no NaN."""
    cap, frames, gt = tum
    seq = frames[:60] + [black(f) for f in frames[60:70]] + frames[70:100]
    tr, res = run(seq)
    states = [r.state for r in res]
    assert all(s == "lost" for s in states[60:70])
    assert all(np.all(np.isfinite(r.T_world_cam)) for r in res)
    assert all(np.allclose(res[i].T_world_cam, res[59].T_world_cam) for i in range(60, 70))  # held, not exploding
    first = next(i for i in range(70, 100) if res[i].relocalised)
    assert first <= 72
    assert all(s != "lost" for s in states[first:])
    # relocalised 10 frames (~20 deg) away from the last keyframe: measured +43 mm / +2.6 deg over
    # the uninterrupted run's drift at frame 99 (wide-baseline alignment on blurred rpy frames)
    dt, dr = pose_error(gt, seq, res, 99)
    dt_clean, dr_clean = pose_error(gt, frames, run(frames[:100])[1], 99)
    assert dt < dt_clean + 0.07 and dr < dr_clean + 4.0


@pytest.mark.slow
@pytest.mark.realdata
def test_robust_to_a_sudden_jump(tum):
    cap, frames, gt = tum
    seq = frames[:80] + frames[120:160]  # 40 frames (1.3 s, ~80 deg of rotation) missing
    tr, res = run(seq)
    assert res[80].relocalised and res[80].state != "lost"
    assert all(r.state != "lost" for r in res)
    assert all(np.all(np.isfinite(r.T_world_cam)) for r in res)
    dt, dr = pose_error(gt, seq, res, len(seq) - 1)
    assert dt < 0.08 and dr < 4.0


@pytest.mark.slow
@pytest.mark.realdata
def test_frames_without_depth(tum):
    """No depth at the start: lost until depth arrives; in the middle: tracked photometrically (weak
    at worst, never a keyframe), back to ok after."""
    cap, frames, gt = tum
    seq = [no_depth(f) for f in frames[:5]] + frames[5:40]
    tr, res = run(seq)
    assert [r.state for r in res[:5]] == ["lost"] * 5 and res[5].is_keyframe and res[5].state == "ok"
    assert all(np.allclose(r.T_world_cam, np.eye(4)) for r in res[:6])
    seq = frames[:30] + [no_depth(f) for f in frames[30:40]] + frames[40:70]
    tr, res = run(seq)
    assert all(not r.is_keyframe and r.depth_valid_share == 0 for r in res[30:40])
    assert all(r.state != "lost" for r in res)
    assert all(r.state == "ok" for r in res[45:])
    dt, dr = pose_error(gt, seq, res, 69)
    dt_clean, dr_clean = pose_error(gt, frames, run(frames[:70])[1], 69)
    assert dt < dt_clean + 0.03 and dr < dr_clean + 2.0


@pytest.fixture(scope="module")
def room():
    cap = SyntheticCapture(seed=0, form="registered", frames=300)
    return cap, [cap.frame(i) for i in range(75)]


@pytest.mark.slow
def test_synthetic_room_noise_free(room):
    """Done-when 2 (short): noise-free synthetic room, ATE far below 2 mm (bench/track.py: full loop)."""
    cap, frames = room
    tr = Tracker(cap.rig, TrackerConfig())
    res = [tr.track(f) for f in frames]
    assert all(r.state == "ok" for r in res)
    gt = cap.groundtruth
    m = evo_metrics([r.timestamp for r in res], [r.T_world_cam for r in res], gt.timestamps[:75], gt.poses[:75])
    assert m["ate"] < 1e-3 and m["t"] < 1e-4 and m["r"] < 0.01


def test_set_keyframe_poses_moves_tracking(room):
    cap, frames = room
    tr = Tracker(cap.rig, TrackerConfig())
    for f in frames[:20]:
        tr.track(f)
    C = se3_exp(np.array([0.1, -0.2, 0.05, 0.0, 0.0, 0.3]))
    kf = tr.last_keyframe
    before = tr.track(frames[20]).T_world_cam
    tr2 = Tracker(cap.rig, TrackerConfig())
    for f in frames[:20]:
        tr2.track(f)
    kf2 = tr2.last_keyframe
    tr2.set_keyframe_poses({kf2.id: C @ kf2.T_world_kf})
    after = tr2.track(frames[20]).T_world_cam
    np.testing.assert_allclose(after, C @ before, atol=1e-4)
    with pytest.raises(TrackingError, match="no keyframe with id 999"):
        tr2.set_keyframe_poses({999: np.eye(4)})
    assert kf.id == kf2.id


def test_keyframe_poses_are_repaired_in_one_batch_as_one_by_one():
    """The batched repair of a back end's poses gives as_rigid's matrices bit for bit, and its errors."""
    from directfusion.geometry import NonRigidError
    from directfusion.slam.tracker import _repaired, _repaired_keyframe_poses

    rng = np.random.default_rng(3)
    poses = {}
    for k in range(12):
        T = se3_exp(rng.normal(size=6))
        T[:3, :3] += rng.normal(size=(3, 3)) * (10.0 ** -rng.integers(4, 16))  # drift from 1e-4 to 1e-15
        poses[k] = T
    got = _repaired_keyframe_poses(poses)
    assert list(got) == list(poses)
    for k, T in poses.items():
        assert np.array_equal(got[k], _repaired(T, "x")), k
    bad = dict(poses)
    bad[7] = np.diag([1.0, 1.0, -1.0, 1.0])  # a reflection
    with pytest.raises(NonRigidError, match="T_world_kf of keyframe 7: rotation block has a non-positive determinant"):
        _repaired_keyframe_poses(bad)
    bad[7] = np.full((4, 4), np.nan)
    with pytest.raises(NonRigidError, match="T_world_kf of keyframe 7: contains NaN"):
        _repaired_keyframe_poses(bad)


def test_residual_jacobian_api_matches_autograd(room):
    cap, frames = room
    tr = Tracker(cap.rig, TrackerConfig())
    tr.track(frames[0])
    p = tr.prepare(frames[2].color, frames[2].depth, frames[2].depth_scale)
    T = inv_T(cap.groundtruth.poses[2]) @ cap.groundtruth.poses[0]
    r, valid, J = tr.residuals(p, T, level=1)
    xi = torch.zeros((1, 6), dtype=torch.float64, requires_grad=True)
    r2, _, _ = tr.residuals(p, T, level=1, xi=xi)
    idx = torch.nonzero(valid).flatten()[:30]
    J_auto = torch.stack([torch.autograd.grad(r2[i], xi, retain_graph=True)[0][0] for i in idx])
    np.testing.assert_allclose(J[idx].numpy(), J_auto.numpy(), rtol=1e-6, atol=1e-8)
    assert float(r[valid].abs().mean()) < 0.01  # at the true pose the photometric residuals are tiny


def test_unregistered_rig_is_refused():
    with pytest.raises(CaptureError, match="not registered to colour .*`directfusion align`"):
        Tracker(load_rig("d415-paper"))
    cap = SyntheticCapture(seed=0, form="d415", frames=10)
    with pytest.raises(CaptureError, match="directfusion align"):
        track_capture(cap)


def test_config_validation():
    from directfusion.config import ConfigError

    with pytest.raises(ConfigError, match=r"^reference: expected one of previous, keyframe, got 'nearest'$"):
        TrackerConfig(reference="nearest")
    with pytest.raises(ConfigError, match=r"^finest_level \(2\) must be below levels \(2\)$"):
        TrackerConfig(levels=2, finest_level=2)
    with pytest.raises(ConfigError, match=r"^pyramid: expected one of"):
        TrackerConfig(pyramid="gpu")
    with pytest.raises(ConfigError, match=r"^relocalise_min_inliers: expected an integer >= 6, got 3$"):
        TrackerConfig(relocalise_min_inliers=3)


def test_old_keyframes_are_evicted_to_bound_memory(room):
    cap, frames = room
    tr = Tracker(cap.rig, TrackerConfig(keyframe_images=2))
    res = [tr.track(f) for f in frames[:40]]
    kfs = tr.keyframes
    assert len(kfs) >= 5
    for kf in kfs[:-2]:
        assert kf.evicted and "orb" in kf.features
        assert all(lv.n == 0 for lv in kf.levels[:-1]) and kf.levels[-1].n > 100
    assert all(not kf.evicted for kf in kfs[-2:])
    assert all(r.state == "ok" for r in res)

"""fuse_capture: pose association, skipped frames, errors; real TUM data with ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import data_path  # noqa: F401  (tests/conftest.py is on the path under pytest)
from directfusion.errors import CaptureError
from directfusion.geometry import make_T, rotation_angle_deg, so3_exp
from directfusion.io import open_capture
from directfusion.io.trajectory import Trajectory, read_tum
from directfusion.rig import load_rig
from directfusion.surfel import FusionConfig, FusionError, fuse_capture, pose_at


def _traj(ts, poses):
    return Trajectory(np.asarray(ts, float), np.asarray(poses, float))


def test_pose_at_exact_nearest_and_interpolated():
    R1 = so3_exp(np.array([0.0, 0.2, 0.0]))
    T0, T1 = np.eye(4), make_T(R1, [1.0, 0.0, 0.0])
    tr = _traj([10.0, 10.01], [T0, T1])
    assert np.array_equal(pose_at(tr, 10.0), T0)
    mid = pose_at(tr, 10.005)
    assert np.allclose(mid[:3, 3], [0.5, 0, 0])
    assert rotation_angle_deg(mid[:3, :3]) == pytest.approx(np.degrees(0.1))
    assert np.array_equal(pose_at(tr, 10.004, interpolate=False), T0)  # nearest
    assert pose_at(tr, 10.04) is None and pose_at(tr, 9.97) is None
    assert np.array_equal(pose_at(tr, 10.025), T1)  # after the last pose, within 0.02 s
    # a gap wider than 2 x max_diff is not interpolated across: nearest only, if near enough
    gap = _traj([0.0, 1.0], [T0, T1])
    assert np.array_equal(pose_at(gap, 0.015), T0) and pose_at(gap, 0.5) is None
    # a NaN neighbour does not poison the interpolation of the other
    bad = T1.copy()
    bad[0, 3] = np.nan
    assert np.array_equal(pose_at(_traj([10.0, 10.01], [T0, bad]), 10.004), T0)


def _capture(scene, room, intr, n=12, zero_depth=()):
    poses = [scene.yaw_pose(3.0 * k) for k in range(n)]
    items = []
    for k, T in enumerate(poses):
        d, c, _ = room.render(T, intr)
        if k in zero_depth:
            d = np.zeros_like(d)
        items.append((100.0 + k / 30, d, c))
    return scene.ArrayCapture(intr, items), poses


def test_fuse_capture_skips_and_counts_bad_frames(scene, room, intr):
    cap, poses = _capture(scene, room, intr, n=12, zero_depth=(4,))
    ts = cap.timestamps()
    keep = [k for k in range(12) if k not in (2, 3)]  # frames 2 and 3 have no pose
    P = [poses[k] for k in keep]
    P[keep.index(7)] = np.full((4, 4), np.nan)  # frame 7: NaN pose
    P[keep.index(9)] = np.diag([2.0, 2.0, 2.0, 1.0])  # frame 9: scaled, not rigid
    tr = _traj(ts[keep], P)
    seen = []
    res = fuse_capture(cap, tr, FusionConfig(interpolate_poses=False, stable_confidence=3.0), progress=seen.append)
    assert res.skipped == {"no_pose": [2, 3], "bad_pose": [7, 9], "no_depth": [4]}
    assert [f.index for f in res.fused] == [0, 1, 5, 6, 8, 10, 11]
    assert len(seen) == 12 and sorted(res.poses) == [0, 1, 5, 6, 8, 10, 11]
    assert res.summary()["skipped"] == {"no_pose": 2, "bad_pose": 2, "no_depth": 1}
    assert len(res.cloud) == res.map.counts()["stable"] > 0
    assert room.distance_to_surface(res.cloud.positions).mean() < 2e-3
    t = res.timing()
    assert 0 < t["median_ms"] <= t["max_ms"]


def test_fuse_capture_with_a_foreign_trajectory_fails_clearly(scene, room, intr):
    cap, poses = _capture(scene, room, intr, n=4)
    tr = _traj(cap.timestamps() + 1000.0, poses)
    with pytest.raises(FusionError, match=r"no frame could be fused \(4 no trajectory pose"):
        fuse_capture(cap, tr)
    cap0, poses0 = _capture(scene, room, intr, n=3, zero_depth=(0, 1, 2))
    with pytest.raises(FusionError, match="3 no usable depth"):
        fuse_capture(cap0, _traj(cap0.timestamps(), poses0))


def test_unregistered_capture_needs_align(scene, intr):
    rig = load_rig("d415-paper")
    assert not rig.registered

    class Raw(scene.ArrayCapture):
        pass

    cap = Raw(intr, [])
    cap.rig = rig
    with pytest.raises(CaptureError, match="directfusion align"):
        fuse_capture(cap, _traj([0.0], [np.eye(4)]))


def test_continuing_into_an_existing_map(scene, room, intr):
    cap, poses = _capture(scene, room, intr, n=6)
    tr = _traj(cap.timestamps(), poses)
    first = fuse_capture(cap, tr)
    n1 = first.map.counts()["surfels"]
    again = fuse_capture(cap, tr, surfel_map=first.map)
    assert again.map is first.map and again.map.frames_fused == 12
    assert again.map.counts()["surfels"] < 1.05 * n1


@pytest.mark.slow
@pytest.mark.realdata
def test_tum_fr1_rpy_with_ground_truth():
    root = data_path("tum_fr1_rpy")
    cap = open_capture(root, "tum-fr1")
    gt = read_tum(root / "groundtruth.txt")
    res = fuse_capture(cap, gt, FusionConfig(), max_frames=25)
    assert len(res.frames) == 25 and not any(res.skipped.values())
    c = res.map.counts()
    assert c["stable"] > 20000
    # the map lies where the camera looked: depths of the first frame's view 0.5 - 4 m
    T0 = res.poses[0]
    pc = (res.cloud.positions - T0[:3, 3]) @ T0[:3, :3]
    assert np.percentile(pc[:, 2], 5) > 0.3 and np.percentile(pc[:, 2], 95) < 4.0
    # most surfels of the last frame were matched, not re-created (poses are consistent)
    last = res.fused[-1]
    assert last.matched > 3 * last.new

"""The full system on a synthetic room whose trajectory returns to its start (exact ground truth).

One lap of the room (150 frames at 15 fps, 320x240, sensor-like depth noise) is rendered once per
module and replayed from memory, so each run measures the system, not the renderer.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from directfusion.evaluation import Evaluator, EvaluationConfig
from directfusion.frame import Capture
from directfusion.geometry import inv_T, se3_exp
from directfusion.geometry import pose_delta
from directfusion.slam.mapping import FeaturesConfig
from directfusion.slam.system import Reconstruction, ReconstructConfig, reconstruct


class Replay(Capture):
    """Frames decoded once, replayed (random access, like a capture folder)."""

    kind = "replay"

    def __init__(self, source, frames):
        self.rig, self.path, self.metadata = source.rig, source.path, {}
        self._frames, self._ts = frames, source.timestamps()[: len(frames)]

    def __len__(self):
        return len(self._frames)

    def timestamps(self):
        return self._ts.copy()

    def frame(self, index):
        return self._frames[index]


@pytest.fixture(scope="module")
def lap():
    from directfusion.fixtures import SyntheticCapture, TrajectoryConfig
    from directfusion.fixtures.captures import registered_rig
    from directfusion.rig import Rig

    base = registered_rig()
    rig = Rig({"rgb": base.color.scaled(0.5)}, depth_camera="rgb", color_camera="rgb", depth_scale=base.depth_scale,
              name="synthetic 320x240")
    cap = SyntheticCapture(seed=0, form="registered", rig=rig, trajectory=TrajectoryConfig(frames=150, fps=15.0),
                           noise=True)
    return cap, Replay(cap, [cap.frame(i) for i in range(len(cap))])


@pytest.fixture(scope="module")
def spot():
    """A camera turning back and forth on the spot (yaw +-12 deg every 2.5 s, pitch and roll
    wobbles), as fr1/rpy does: it never leaves its place, so it never revisits one."""
    from directfusion.fixtures import SyntheticCapture
    from directfusion.fixtures.captures import registered_rig
    from directfusion.fixtures.trajectory import look_rotation
    from directfusion.geometry import make_T
    from directfusion.io.trajectory import Trajectory
    from directfusion.rig import Rig

    base = registered_rig()
    rig = Rig({"rgb": base.color.scaled(0.5)}, depth_camera="rgb", color_camera="rgb", depth_scale=base.depth_scale,
              name="synthetic 320x240")
    room = SyntheticCapture(seed=0, form="registered", rig=rig, frames=2).room
    lo, hi = room.free_region
    t = np.arange(90) / 15.0
    yaw = np.radians(30.0) + np.radians(12.0) * np.sin(2 * np.pi * t / 2.5)
    pitch = -np.radians(15.0) + np.radians(4.0) * np.sin(2 * np.pi * t / 3.3)
    fwd = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], axis=1)
    R = look_rotation(fwd, np.radians(2.0) * np.sin(2 * np.pi * t / 1.7))
    poses = make_T(R, np.repeat((0.5 * (lo + hi))[None], len(t), axis=0))
    cap = SyntheticCapture(seed=0, form="registered", rig=rig, trajectory=Trajectory(t, poses), noise=True)
    return cap, Replay(cap, [cap.frame(i) for i in range(len(cap))])


def _ate(result, cap) -> float:
    return Evaluator(EvaluationConfig()).run(result.trajectory, cap.groundtruth).ate["rmse"]


def _end_error(result, cap) -> tuple[float, float]:
    P, G = result.trajectory.poses, cap.groundtruth.poses
    return pose_delta(inv_T(inv_T(G[0]) @ G[-1]) @ (inv_T(P[0]) @ P[-1]))


def _surface_error_mm(result, cap) -> np.ndarray:
    T0 = cap.groundtruth.poses[0]  # the estimate's world is the first camera
    P = result.fusion.cloud.positions.astype(np.float64) @ T0[:3, :3].T + T0[:3, 3]
    return cap.room.distance_to_surface(P) * 1e3


@pytest.mark.slow
def test_synthetic_loop_is_detected_closed_and_the_map_stays_single(lap):
    cap, replay = lap
    res = reconstruct(replay, ReconstructConfig())
    s = res.stats
    assert s["summary"]["frames"] == 150 and s["summary"]["lost"] == 0
    # the end of the lap is matched to its beginning (features + PnP, refined, verified)
    first_kfs = {k for k, f in ((f.anchor, f) for f in res.frames if f.keyframe) if f.index < 20}
    late = [lc for lc in s["loop_closures"] if lc["candidate"] in first_kfs and lc["keyframe"] > 20]
    assert late, s["loop_closures"]
    assert all(lc["inliers"] >= 40 and lc["agreement_3d"] >= 0.6 for lc in late)
    assert s["graph"]["edges"]["loop"] >= len(late)
    ate = _ate(res, cap)
    assert ate < 0.003  # criterion: <= 1 cm with noise (measured ~0.7 mm)
    dt, dr = _end_error(res, cap)
    assert dt < 0.003 and dr < 0.1
    # the map: within the fuse bound (mean <= 5 mm), and no second layer: as many surfels as fusing
    # the same frames with the true poses gives
    d = _surface_error_mm(res, cap)
    assert d.mean() < 2.0 and np.percentile(d, 95) < 5.0
    from directfusion.io.trajectory import Trajectory
    from directfusion.surfel import FusionConfig, fuse_capture

    T0 = cap.groundtruth.poses[0]
    truth = Trajectory(cap.groundtruth.timestamps, np.stack([inv_T(T0) @ G for G in cap.groundtruth.poses]))
    ref = fuse_capture(replay, truth, FusionConfig())
    assert abs(len(res.fusion.cloud) - len(ref.cloud)) < 0.05 * len(ref.cloud)
    # every frame was fused, relative to its keyframe
    assert s["summary"]["fused"] == 150
    assert all(f.anchor >= 0 for f in res.frames)


@pytest.mark.slow
def test_no_loop_is_closed_without_a_revisit(spot):
    """Place recognition proposes the old keyframes of a camera turning on the spot (they look
    alike and verify geometrically), but the place never went out of view: not a loop. Without the
    revisit rule (overlap 1: every candidate counts as left) the same run closes several."""
    cap, replay = spot
    runs = {}
    for overlap in (0.5, 1.0):
        cfg = ReconstructConfig(map=False)
        cfg.loop.min_age_keyframes = 10
        cfg.loop.revisit_max_overlap = overlap
        runs[overlap] = reconstruct(replay, cfg).stats
    s = runs[0.5]
    assert s["summary"]["lost"] == 0
    assert s["summary"]["loop_closures"] == 0 and s["loop_closures"] == [], s["loop_closures"]
    assert s["loop"]["not_revisits"] > 0  # candidates were proposed and turned down
    assert runs[1.0]["summary"]["loop_closures"] >= 2  # the test can fail: the rule is what holds


@pytest.mark.slow
def test_loop_closure_removes_drift_and_moves_the_map(lap, monkeypatch):
    """Local mapping made to drift (a 0.2 deg bias on each of its constraints): without loop closing
    the lap does not close; with it the loop edge pulls the graph back and the map follows."""
    import directfusion.slam.mapping as mapping

    cap, replay = lap
    real = mapping.align
    bias = se3_exp(np.array([0.0005, 0.0, 0.0, 0.0, np.radians(0.2), 0.0]))

    def biased(*args, **kw):
        r = real(*args, **kw)
        r.T_cur_ref = bias @ r.T_cur_ref
        return r

    monkeypatch.setattr(mapping, "align", biased)
    runs = {}
    for loop in (False, True):
        cfg = ReconstructConfig()
        cfg.loop.enabled = loop
        runs[loop] = reconstruct(replay, cfg)
    off, on = runs[False], runs[True]
    assert off.stats["summary"]["loop_closures"] == 0
    assert _end_error(off, cap)[0] > 0.015  # the drift: ~2.5 cm and 3 deg over the lap
    assert on.stats["loop"]["optimised"] >= 1
    assert _ate(on, cap) < 0.25 * _ate(off, cap)
    assert _end_error(on, cap)[0] < 0.005
    assert on.stats["map_corrections"]["count"] >= 1 and on.stats["map_corrections"]["surfels_moved"] > 0
    d_on, d_off = _surface_error_mm(on, cap), _surface_error_mm(off, cap)
    assert d_on.mean() < 0.3 * d_off.mean()
    assert len(on.fusion.cloud) < len(off.fusion.cloud)  # the drifted second pass added a layer


@pytest.mark.slow
def test_stats_report_threads_stages_and_states(lap):
    cap, replay = lap
    res = Reconstruction(replay.rig, ReconstructConfig()).run(replay, max_frames=40)
    s = res.stats
    assert s["summary"]["frames"] == 40 and s["summary"]["frames_in_capture"] == 40
    for name in ("reader", "tracking", "local_mapping", "loop_closing", "dense_map", "other"):
        assert s["threads"][name]["cpu_s"] >= 0
    assert s["threads"]["tracking"]["cpu_s"] > 0 and s["threads"]["dense_map"]["cpu_s"] > 0
    assert s["threads"]["local_mapping"]["cpu_s"] > 0 and s["threads"]["loop_closing"]["cpu_s"] > 0
    for stage in ("decode", "prepare", "track", "fuse", "local_mapping", "loop_closing"):
        assert s["stages"][stage]["n"] > 0 and s["stages"][stage]["median_ms"] > 0
    assert s["stages"]["decode"]["n"] == 40 and s["stages"]["fuse"]["n"] == 40
    assert s["summary"]["keyframes"] == len(res.keyframes) == sum(f.keyframe for f in res.frames)
    assert s["summary"]["ok"] + s["summary"]["weak"] + s["summary"]["lost"] == 40
    assert s["summary"]["cpu_s"] > 0 and s["summary"]["wall_s"] > 0
    json.dumps(s, allow_nan=False)  # stats.json material


@pytest.mark.slow
def test_trajectory_follows_the_final_keyframe_poses(lap):
    cap, replay = lap
    res = reconstruct(replay, ReconstructConfig(map=False), max_frames=60)
    P = res.graph.poses()
    for f, T in zip(res.frames, res.trajectory.poses):
        np.testing.assert_allclose(T, P[f.anchor] @ f.T_kf_cam, atol=1e-12)
    kf_frames = [f for f in res.frames if f.keyframe]
    for f, T in zip(kf_frames, res.keyframes.poses):
        np.testing.assert_allclose(T, P[f.anchor] @ f.T_kf_cam, atol=1e-12)  # at its stamp
        dt, dr = pose_delta(f.T_kf_cam)  # a keyframe is its own anchor: only exposure -> stamp
        assert dt < 0.005 and dr < 0.5
    assert res.fusion is None and res.stats["summary"]["fused"] == 0


@pytest.mark.slow
def test_realtime_drops_frames_it_has_no_time_for(lap):
    cap, replay = lap
    cfg = ReconstructConfig(realtime=True, realtime_speed=8.0)  # a camera 8x faster than the data
    res = reconstruct(replay, cfg, max_frames=80)
    s = res.stats["summary"]
    assert s["dropped_realtime"] > 0
    assert s["frames"] + s["dropped_realtime"] == 80
    kept = [f.index for f in res.frames]
    assert kept == sorted(kept) and not set(kept) & set(res.stats["dropped_frames"])
    assert len(res.trajectory) == s["frames"] - s["lost"]  # a lost frame has no pose
    assert _ate(res, cap) < 0.02 or s["lost"] > 0  # fewer frames, larger motions: still tracked


@pytest.mark.slow
def test_bad_frames_are_skipped_and_reported_or_stop_the_run(lap):
    from directfusion.errors import DirectFusionError, ImageError

    cap, replay = lap

    class Broken(Replay):
        def frame(self, index):
            if index in (3, 4):
                raise ImageError("not a readable image (corrupt)", f"color/{index:06d}.png")
            return super().frame(index)

    bad = Broken(cap, replay._frames[:20])
    res = reconstruct(bad, ReconstructConfig(map=False))
    assert res.stats["summary"]["skipped_unreadable"] == 2
    assert [s["index"] for s in res.stats["skipped_frames"]] == [3, 4]
    assert "color/000003.png" in res.stats["skipped_frames"][0]["reason"]
    assert len(res.trajectory) == 18
    with pytest.raises(DirectFusionError, match="color/000003.png"):
        reconstruct(bad, ReconstructConfig(map=False, on_bad_frame="error"))


@pytest.mark.slow
def test_tracker_keyframes_are_bounded_and_ids_stay_unique(lap):
    cap, replay = lap
    cfg = ReconstructConfig(map=False, keep_tracker_keyframes=30)
    sysm = Reconstruction(replay.rig, cfg)
    res = sysm.run(replay)
    assert len(sysm.tracker.keyframes) <= 30
    ids = [f.anchor for f in res.frames if f.keyframe]
    assert len(ids) == len(set(ids)) == res.stats["summary"]["keyframes"] > 30
    assert _ate(res, cap) < 0.005


def test_unregistered_capture_is_refused():
    from directfusion.errors import CaptureError
    from directfusion.fixtures import SyntheticCapture

    raw = SyntheticCapture(seed=0, form="d415", frames=3)
    with pytest.raises(CaptureError, match="directfusion align"):
        Reconstruction(raw.rig)
    with pytest.raises(CaptureError, match="directfusion align"):
        reconstruct(raw)


def test_config_checks():
    from directfusion.config import ConfigError, from_mapping

    with pytest.raises(ConfigError, match=r"^on_bad_frame: expected one of skip, error, got 'ignore'$"):
        ReconstructConfig(on_bad_frame="ignore")
    with pytest.raises(ConfigError, match=r"^map_queue \(4\) must be larger than map_lag_frames \(10\)$"):
        ReconstructConfig(map_queue=4, map_lag_frames=10)
    with pytest.raises(ConfigError, match=r"^realtime_speed: expected a number > 0, got 0\.0$"):
        ReconstructConfig(realtime_speed=0)
    # a config file's options are named by their path
    with pytest.raises(ConfigError, match=r"^reconstruct\.mapping\.noise\.robust_scale: expected a number > 0, got -1\.0$"):
        from_mapping(ReconstructConfig, {"mapping": {"noise": {"robust_scale": -1}}}, "reconstruct")
    with pytest.raises(ConfigError, match=r"^reconstruct\.features\.orb_features: expected an integer >= 1, got 0$"):
        from_mapping(ReconstructConfig, {"features": {"orb_features": 0}}, "reconstruct")
    with pytest.raises(ConfigError, match=r"^reconstruct\.loop\.min_inliers: expected an integer >= 6, got 3$"):
        from_mapping(ReconstructConfig, {"loop": {"min_inliers": 3}}, "reconstruct")


def test_the_camera_chooses_features_and_strategy_and_the_run_records_it():
    from directfusion.rig import load_rig

    rolling = Reconstruction(load_rig("tum-fr1"), ReconstructConfig()).config
    assert rolling.features.readout_s == 0.025 and rolling.mapping.strategy == "rolling-shutter"
    glob = Reconstruction(load_rig("tum-fr1"), ReconstructConfig(features=FeaturesConfig(readout_s=0.0))).config
    assert glob.features.readout_s == 0.0 and glob.mapping.strategy == "global-shutter"
    assert glob.mapping.orb_neighbours == 0 and glob.mapping.neighbours == 8


@pytest.mark.slow
def test_a_run_that_fails_late_keeps_its_trajectory_marked_incomplete(lap, tmp_path, monkeypatch, cli):
    """The back end fails at its 6th keyframe (as the 694-frame fr1/rpy run once did at keyframe
    230): the command exits 1 with the error, and the folder holds the trajectory so far
    (trajectory.partial.tum, header INCOMPLETE), keyframes.tum and stats.json marked incomplete,
    and no trajectory.tum (which marks a complete run)."""
    import directfusion.slam.mapping as mapping
    from directfusion.errors import TrackingError
    from directfusion.io.capture_folder import CaptureWriter
    from directfusion.io.trajectory import read_tum

    cap, replay = lap
    src = tmp_path / "cap"
    w = CaptureWriter(src, cap.rig, name="lap")
    frames = [replay.frame(i) for i in range(40)]
    for f in frames:
        w.write_frame(f)
    w.finish([(f.index, f.timestamp) for f in frames])
    real = mapping.LocalMapper.process

    def failing(self, rec):
        if len(self.stats) >= 5:
            raise TrackingError(f"T_world_kf of keyframe {rec.id}: injected failure")
        return real(self, rec)

    monkeypatch.setattr(mapping.LocalMapper, "process", failing)
    out = tmp_path / "out"
    r = cli("reconstruct", src, "-o", out)
    assert r.code == 1 and "injected failure" in r.stderr and "kept what it had" in r.stderr
    assert not (out / "trajectory.tum").exists()
    part = read_tum(out / "trajectory.partial.tum")
    assert len(part) >= 6 and "INCOMPLETE" in (out / "trajectory.partial.tum").read_text()
    stats = json.loads((out / "stats.json").read_text())
    assert stats["summary"]["complete"] is False and "injected failure" in stats["summary"]["error"]
    assert len(stats["frames"]) == len(part) and (out / "keyframes.tum").is_file() and (out / "config.yaml").is_file()


def test_graph_poses_stay_rotations_when_corrections_drift():
    """Corrections composed thousands of times (each with a rotation block 1e-9 off SO(3), as
    rounding in a long run makes them) never make the graph store a non-rotation, and the tracker
    takes such a pose repaired instead of failing."""
    from directfusion.geometry import make_T
    from directfusion.slam.mapping import MapGraph
    from directfusion.slam.tracker import _repaired

    g = MapGraph()
    info = np.eye(6)
    g.add_keyframe(0, -1, np.eye(4), np.eye(4), info)
    step = se3_exp(np.array([0.01, 0.0, 0.0, 0.0, 0.01, 0.0]))
    step[:3, :3] *= 1 + 1e-9  # not quite a rotation
    for k in range(1, 3000):
        g.add_keyframe(k, k - 1, step, np.eye(4), info)
    R = g.pose(2999)[:3, :3]
    assert np.abs(R.T @ R - np.eye(3)).max() < 1e-12
    bad = make_T(g.pose(5)[:3, :3] * 1.02, [0, 0, 0])  # 2 % off: once fatal ("is not a rotation")
    fixed = _repaired(bad, "T_world_kf of keyframe 5")
    assert np.abs(fixed[:3, :3].T @ fixed[:3, :3] - np.eye(3)).max() < 1e-12


def test_identical_runs_give_identical_results_whatever_the_threads_timing(lap, monkeypatch):
    """Issue 18 item 7: the threads work in lockstep, so a run whose back end and dense map are
    slowed down (as a loaded host slows them, by different amounts in each run) gives bit for bit
    the trajectory, keyframes and map of an undisturbed run, loop closure included."""
    import time as _time

    import directfusion.slam.loop as loop_mod
    import directfusion.slam.mapfeed as mapfeed_mod
    import directfusion.slam.mapping as mapping_mod

    cap, replay = lap
    first = reconstruct(replay, ReconstructConfig())
    assert first.stats["summary"]["loop_closures"] >= 1
    rng = np.random.default_rng(1)

    def slowed(fn):
        def step(self, item):
            _time.sleep(float(rng.uniform(0.0, 0.03)))
            return fn(self, item)
        return step

    monkeypatch.setattr(mapping_mod.LocalMapper, "process", slowed(mapping_mod.LocalMapper.process))
    monkeypatch.setattr(loop_mod.LoopCloser, "process", slowed(loop_mod.LoopCloser.process))
    monkeypatch.setattr(mapfeed_mod.MapFeeder, "fuse", slowed(mapfeed_mod.MapFeeder.fuse))
    second = reconstruct(replay, ReconstructConfig())
    assert np.array_equal(first.trajectory.poses, second.trajectory.poses)
    assert np.array_equal(first.keyframes.poses, second.keyframes.poses)
    a, b = first.fusion.cloud, second.fusion.cloud
    assert np.array_equal(a.positions, b.positions) and np.array_equal(a.normals, b.normals)
    strip = lambda lcs: [{k: v for k, v in lc.items() if k != "ms"} for lc in lcs]  # noqa: E731 (times vary)
    assert strip(first.stats["loop_closures"]) == strip(second.stats["loop_closures"])

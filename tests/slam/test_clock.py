"""Timing of the tracker: the frame clock (exposure times from jittery timestamps) and the depth-time
model, on timestamps with known truth and on synthetic frames rendered at known times."""

from __future__ import annotations

import numpy as np
import pytest

from directfusion.fixtures import SyntheticCapture
from directfusion.fixtures.noise import quantize_depth
from directfusion.fixtures.trajectory import TrajectoryConfig
from directfusion.frame import Frame
from directfusion.geometry import inv_T
from directfusion.slam import Tracker, TrackerConfig
from directfusion.slam.clock import FrameClock
from directfusion.geometry import pose_delta

PERIOD = 1 / 30.0


def run_clock(stamps, **kw):
    clock = FrameClock(**kw)
    return clock, np.array([clock(t) for t in stamps])


def test_clock_recovers_the_exposure_clock_from_jittered_stamps():
    rng = np.random.default_rng(0)
    n = 200
    exposure = 1305031229.5 + PERIOD * np.arange(n)
    jitter = rng.uniform(-4e-3, 4e-3, n)
    clock, reg = run_clock(exposure + jitter)
    assert clock.restarts == 0 and clock.period == pytest.approx(PERIOD, abs=2e-5)
    # the line has no free offset: regular times equal the stamps on average, so they are the
    # exposure times up to the mean jitter of the window
    err = reg - exposure - jitter.mean()
    # jitter is +-4 ms (2.3 ms RMS); a line fitted to m frames is uncertain to ~2.3 ms * 2 / sqrt(m)
    assert np.abs(err[50:]).max() < 1.5e-3 and np.sqrt(np.mean(err[50:] ** 2)) < 0.5e-3
    np.testing.assert_array_equal(reg[:7], (exposure + jitter)[:7])  # before min_frames: the stamps


def test_clock_is_causal():
    rng = np.random.default_rng(1)
    stamps = 10.0 + PERIOD * np.arange(60) + rng.uniform(-3e-3, 3e-3, 60)
    _, full = run_clock(stamps)
    _, head = run_clock(stamps[:30])
    np.testing.assert_array_equal(full[:30], head)


def test_clock_counts_dropped_frames():
    rng = np.random.default_rng(2)
    k = np.r_[np.arange(20), np.arange(22, 40), np.arange(45, 80)]  # 2 and 5 frames dropped
    exposure = 5.0 + PERIOD * k
    jitter = rng.uniform(-3e-3, 3e-3, len(k))
    clock, reg = run_clock(exposure + jitter)
    assert clock.restarts == 0
    assert np.abs(reg - exposure - jitter.mean())[30:].max() < 1.5e-3
    assert clock._n_last == 79


def test_clock_restarts_after_a_pause_and_on_stamps_going_back():
    stamps = np.r_[PERIOD * np.arange(30), 100.0 + PERIOD * np.arange(30)]
    clock, reg = run_clock(stamps)
    assert clock.restarts == 1
    np.testing.assert_allclose(reg, stamps, atol=1e-9)  # exact stamps: the line is exact
    clock, reg = run_clock(np.r_[PERIOD * np.arange(20), PERIOD * np.arange(5)])
    assert clock.restarts == 1 and reg[20] == 0.0


def test_clock_keeps_the_stamps_of_an_irregular_stream():
    rng = np.random.default_rng(3)
    stamps = np.cumsum(rng.uniform(0.02, 0.06, 100))  # variable frame rate: no clock
    clock, reg = run_clock(stamps)
    assert clock.restarts >= 10 and np.mean(reg == stamps) > 0.8
    assert np.abs(reg - stamps).max() < 0.01  # where a line briefly holds, it moves stamps little


def test_clock_rejects_bad_settings():
    with pytest.raises(ValueError):
        FrameClock(max_jitter=0.6)


# -- synthetic frames rendered at known times --------------------------------------------------
N = 45
JITTER_MS = np.array([-3, 2, 1] * 15)  # a repeating transport pattern, as TUM fr1's 32/32/36 ms intervals
DELAY_MS = np.random.default_rng(1).integers(0, 14, N)  # depth taken 0..13 ms after colour, as in TUM fr1


@pytest.fixture(scope="module")
def timed():
    """Colour rendered at a regular 30 Hz (ground truth at 1 kHz, 60 deg/s gaze sweep); one sequence
    with jittered colour stamps, one with depth rendered (and stamped) 0-13 ms after its colour."""
    cap = SyntheticCapture(seed=0, form="registered",
                           trajectory=TrajectoryConfig(frames=1700, fps=1000.0, yaw_rate=60.0))
    gt, rig = cap.groundtruth, cap.rig
    idx = 100 + 33 * np.arange(N)
    jittered, delayed = [], []
    for k in range(N):
        color = cap.room.render(gt.poses[idx[k]], rig.color, color=True)
        depth_now = quantize_depth(color.depth, rig.depth_scale)
        later = cap.room.render(gt.poses[idx[k] + DELAY_MS[k]], rig.color, color=False).depth
        jittered.append(Frame(k, gt.timestamps[idx[k] + JITTER_MS[k]], color.color, depth_now, rig.depth_scale))
        delayed.append(Frame(k, gt.timestamps[idx[k]], color.color, quantize_depth(later, rig.depth_scale),
                             rig.depth_scale, gt.timestamps[idx[k] + DELAY_MS[k]]))
    return cap, idx, jittered, delayed


def rpe(cap, idx, res):
    """Per-frame RPE (translation m, rotation deg RMSE) against the ground truth at indices ``idx``."""
    G = cap.groundtruth.poses
    e = np.array([pose_delta(inv_T(inv_T(G[idx[k - 1]]) @ G[idx[k]]) @ (inv_T(res[k - 1].T_world_cam) @ res[k].T_world_cam))
                  for k in range(1, len(res))])
    return np.sqrt((e ** 2).mean(0))


@pytest.mark.slow
def test_regular_clock_reports_poses_at_the_stamps(timed):
    """Images exposed on a regular clock, stamped with +-3 ms of jitter: the tracker's pose at each
    stamp (exposure pose moved by the tracked velocity) matches the truth at the stamp; taking the
    exposure pose for the stamp's costs 60 deg/s x 3 ms per frame. Measured: 1.1 mm / 0.23 deg
    without the clock, 0.42 mm / 0.048 deg with it."""
    cap, idx, jittered, _ = timed
    at_stamps = idx + JITTER_MS
    t_none, r_none = rpe(cap, at_stamps, _track(cap, jittered, frame_clock="none"))
    t_reg, r_reg = rpe(cap, at_stamps, _track(cap, jittered))
    assert r_none > 0.18 and r_reg < 0.08
    assert t_reg < 0.6e-3 and t_none > 0.9e-3


def _track(cap, frames, **kw):
    tr = Tracker(cap.rig, TrackerConfig(**kw))
    res = [tr.track(f) for f in frames]
    assert all(r.state == "ok" for r in res)
    return res


@pytest.mark.slow
def test_depth_time_model(timed):
    """Depth taken 0-13 ms after colour (exact stamps): the geometric term constrains the pose at the
    depth's time; modelling it (``depth_time="constant_velocity"``) removes most of the error.
    Measured: 8.0 mm / 0.20 deg without, 2.9 mm / 0.071 deg with."""
    cap, idx, _, delayed = timed
    t_none, r_none = rpe(cap, idx, _track(cap, delayed, frame_clock="none", depth_time="none"))
    t_cv, r_cv = rpe(cap, idx, _track(cap, delayed, frame_clock="none", depth_time="constant_velocity"))
    assert r_none > 0.15 and t_none > 6e-3
    assert r_cv < 0.1 and t_cv < 4e-3
    # the depth pose each result offers for fusion is the colour pose moved to the depth's time
    res = _track(cap, delayed[:8], frame_clock="none", depth_time="constant_velocity")
    G = cap.groundtruth.poses
    for k in range(4, 8):  # measured: 0.5 deg of motion in 13 ms known to 0.1 deg
        got = inv_T(res[k].T_world_cam) @ res[k].T_world_depth
        want = inv_T(G[idx[k]]) @ G[idx[k] + DELAY_MS[k]]
        assert pose_delta(inv_T(want) @ got)[1] < 0.3 * pose_delta(want)[1] + 0.03


@pytest.mark.slow
def test_motion_prior_without_usable_timestamps(timed):
    """Stamps in milliseconds (or frame numbers) give no velocity in seconds: the prior falls back
    to the last frame's motion and the poses are reported as aligned (no extrapolation)."""
    cap, idx, _, delayed = timed
    frames = [Frame(f.index, f.index * 33.3, f.color, f.depth, f.depth_scale) for f in delayed[:20]]
    res = _track(cap, frames)
    t, r = rpe(cap, idx[:20], res)
    want_t, want_r = rpe(cap, idx[:20], _track(cap, [Frame(f.index, f.timestamp, f.color, f.depth, f.depth_scale)
                                                       for f in delayed[:20]]))
    assert r < want_r + 0.02 and t < want_t + 1e-3
    assert all(r_.exposure_time == r_.timestamp for r_ in res)

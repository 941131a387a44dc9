"""Tracking benchmark: directfusion's direct tracker against ORB + PnP and Open3D, same frames, one run.

    .venv/bin/python bench/track.py [--data ../shared/data/tum_fr1_rpy] [--frames 200] [--no-open3d]

All frames are decoded before timing (image decode excluded); every method's per-frame time
includes its own preprocessing of the decoded frame (grey conversion, undistortion, and for
directfusion the pyramid). Methods:

* ``directfusion``: :class:`directfusion.slam.Tracker`, default configuration (frame to keyframe,
  OpenCV on two threads), its frame-to-previous-frame variant (``reference="previous"``) and the
  default on one thread;
* ``orb+pnp``: ORB (1000 features) + BF Hamming ratio/mutual matching + PnP RANSAC, frame to
  frame (``bench/orb_pnp.py``, OpenCV);
* ``open3d``: ``open3d.t.pipelines.odometry.rgbd_odometry_multi_scale`` (hybrid photometric +
  geometric, its default; depth up to 8 m like directfusion), frame to frame, initialised with the
  previous relative motion (the constant-velocity prior directfusion uses; from the identity it is
  2.5x less accurate on these frames), when open3d is installed.

Accuracy uses evo's conventions: per-frame RPE (delta = 1 frame, translation and rotation-angle
RMSE) and ATE RMSE after SE(3) Umeyama alignment, ground truth associated by nearest timestamp
within 10 ms (evo's default). A pyramid table compares OpenCV, pure-torch and kornia pyramids.
The last line is one JSON object with all figures.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from directfusion.io import open_capture  # noqa: E402
from directfusion.io.trajectory import Trajectory, write_tum  # noqa: E402
from directfusion.slam.prepare import FramePreparer  # noqa: E402
from directfusion.slam.pyramid import intensity_pyramid  # noqa: E402
from directfusion.slam.tracker import Tracker, TrackerConfig  # noqa: E402


def stats_ms(t) -> dict:
    t = np.asarray(t, dtype=np.float64)
    return {"median_ms": float(np.median(t)), "p95_ms": float(np.percentile(t, 95)), "max_ms": float(t.max()),
            "mean_ms": float(t.mean())}


def evaluate(ts, poses, gt_path: Path) -> dict:
    """RPE (1 frame) and ATE (SE(3)) with evo's API, as ``evo_rpe`` / ``evo_ape`` compute them."""
    from evo.core import metrics, sync
    from evo.core.metrics import PoseRelation, Unit
    from evo.core.trajectory import PoseTrajectory3D
    from evo.tools import file_interface

    gt = file_interface.read_tum_trajectory_file(str(gt_path))
    est = PoseTrajectory3D(poses_se3=[np.asarray(p) for p in poses], timestamps=np.asarray(ts))
    gt_s, est_s = sync.associate_trajectories(gt, est, max_diff=0.01)
    out = {"matched": est_s.num_poses}
    for key, rel in (("rpe_t_mm", PoseRelation.translation_part), ("rpe_r_deg", PoseRelation.rotation_angle_deg)):
        m = metrics.RPE(rel, delta=1, delta_unit=Unit.frames, all_pairs=False)
        m.process_data((gt_s, est_s))
        out[key] = m.get_statistic(metrics.StatisticsType.rmse) * (1000.0 if key.endswith("mm") else 1.0)
    e = copy.deepcopy(est_s)
    e.align(gt_s, correct_scale=False)
    m = metrics.APE(PoseRelation.translation_part)
    m.process_data((gt_s, e))
    out["ate_mm"] = m.get_statistic(metrics.StatisticsType.rmse) * 1000.0
    return out


def time_pyramids(gray: np.ndarray, levels: int, n: int = 30) -> dict:
    out = {}
    for method in ("opencv", "torch", "kornia"):
        intensity_pyramid(gray, levels, method)
        ts = []
        for _ in range(n):
            t = time.perf_counter()
            intensity_pyramid(gray, levels, method)
            ts.append((time.perf_counter() - t) * 1e3)
        out[method] = float(np.median(ts))
    return out


def run_ours(frames, rig, config: TrackerConfig):
    tr = Tracker(rig, config)
    res = [tr.track(f) for f in frames]
    states = [r.state for r in res]
    return ([r.timestamp for r in res], [r.T_world_cam for r in res], [r.time_ms for r in res],
            {"keyframes": len(tr.keyframes), "lost": states.count("lost"), "weak": states.count("weak")})


def run_orb(frames, rig):
    from orb_pnp import OrbPnpTracker

    prep = FramePreparer(rig.color, 1)
    maps = (prep._mx, prep._my) if not prep.identity else None
    tr = OrbPnpTracker(prep.intrinsics.K)
    poses, times = [], []
    for f in frames:
        t = time.perf_counter()
        g = cv2.cvtColor(f.color, cv2.COLOR_RGB2GRAY)
        if maps is not None:
            g = cv2.remap(g, maps[0], maps[1], cv2.INTER_LINEAR)
        d = prep.depth(f.depth, f.depth_scale)
        poses.append(tr.track(g, d))
        times.append((time.perf_counter() - t) * 1e3)
    return [f.timestamp for f in frames], poses, times, {"failures": tr.failures}


def run_open3d(frames, rig):
    import open3d as o3d

    o3c = o3d.core
    prep = FramePreparer(rig.color, 1)
    K = o3c.Tensor(prep.intrinsics.K, o3c.float64)
    scale = 1.0 / rig.depth_scale
    T = np.eye(4)
    rel = np.eye(4)  # constant-velocity initialisation, the prior directfusion uses too
    prev = None
    poses, times, fails = [], [], 0
    crit = [o3d.t.pipelines.odometry.OdometryConvergenceCriteria(i) for i in (10, 5, 3)]
    for f in frames:
        t = time.perf_counter()
        color = f.color
        depth = f.depth
        if not prep.identity:
            color = cv2.remap(color, prep._mx, prep._my, cv2.INTER_LINEAR)
            depth = cv2.remap(depth, prep._nx, prep._ny, cv2.INTER_NEAREST)
        cur = o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(np.ascontiguousarray(color)),
                                       o3d.t.geometry.Image(np.ascontiguousarray(depth)))
        if prev is not None:
            try:
                r = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
                    cur, prev, K, o3c.Tensor(rel), scale, 8.0, crit, o3d.t.pipelines.odometry.Method.Hybrid)
                T_prev_cur = r.transformation.numpy()
                if not np.all(np.isfinite(T_prev_cur)):
                    raise RuntimeError("non-finite")
            except RuntimeError:
                T_prev_cur = rel
                fails += 1
            rel = T_prev_cur
            T = T @ T_prev_cur
        prev = cur
        poses.append(T.copy())
        times.append((time.perf_counter() - t) * 1e3)
    return [f.timestamp for f in frames], poses, times, {"failures": fails}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_data = Path(os.environ.get("DIRECTFUSION_DATA", HERE.parent.parent / "shared" / "data")) / "tum_fr1_rpy"
    ap.add_argument("--data", type=Path, default=default_data)
    ap.add_argument("--rig", default="tum-fr1")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--no-open3d", action="store_true")
    ap.add_argument("--out", type=Path, default=None, help="write the trajectories here (TUM files)")
    args = ap.parse_args(argv)

    cap = open_capture(args.data, args.rig)
    n = min(args.frames, len(cap))
    frames = [cap.frame(i) for i in range(n)]  # decode excluded from every timing
    gt = args.data / "groundtruth.txt"
    rig = cap.rig

    cfg = TrackerConfig()
    pyr = time_pyramids(FramePreparer(rig.color, cfg.levels).gray(frames[0].color), cfg.levels)

    results = {}
    runs = [("directfusion", lambda: run_ours(frames, rig, TrackerConfig())),
            ("directfusion-prev", lambda: run_ours(frames, rig, TrackerConfig(reference="previous"))),
            ("directfusion-1thr", lambda: run_ours(frames, rig, TrackerConfig(threads=1))),
            ("orb+pnp", lambda: run_orb(frames, rig))]
    if not args.no_open3d:
        try:
            import open3d  # noqa: F401

            runs.append(("open3d", lambda: run_open3d(frames, rig)))
        except ImportError:
            print("open3d not installed (pip install -e '.[bench]'): skipped", file=sys.stderr)
    for name, fn in runs:
        torch.set_num_threads(2)
        cv2.setNumThreads(2)  # every method gets the two cores (the trackers set their own)
        ts, poses, times, extra = fn()
        acc = evaluate(ts, poses, gt)
        results[name] = {**stats_ms(times), **acc, **extra}
        if args.out:
            args.out.mkdir(parents=True, exist_ok=True)
            write_tum(args.out / f"{name}.tum", Trajectory.from_poses(ts, poses))

    print(f"tracking benchmark: {args.data} ({n} frames, rig {args.rig}); times in ms per frame, decode excluded")
    print(f"{'method':20s} {'median':>8s} {'p95':>8s} {'max':>8s} {'RPE mm':>8s} {'RPE deg':>8s} {'ATE mm':>8s}  notes")
    for name, r in results.items():
        notes = ", ".join(f"{k}={v}" for k, v in r.items() if k in ("keyframes", "lost", "weak", "failures"))
        print(f"{name:20s} {r['median_ms']:8.2f} {r['p95_ms']:8.2f} {r['max_ms']:8.2f} {r['rpe_t_mm']:8.2f} "
              f"{r['rpe_r_deg']:8.3f} {r['ate_mm']:8.1f}  {notes}")
    print(f"pyramid ({cfg.levels} levels, 640x480, median ms): " + ", ".join(f"{k} {v:.3f}" for k, v in pyr.items()))
    ours = results["directfusion"]
    summary = {
        "frames": n,
        "ours_median_ms": ours["median_ms"], "ours_p95_ms": ours["p95_ms"], "ours_max_ms": ours["max_ms"],
        "ours_rpe_t_mm": ours["rpe_t_mm"], "ours_rpe_r_deg": ours["rpe_r_deg"], "ours_ate_mm": ours["ate_mm"],
        "prev_median_ms": results["directfusion-prev"]["median_ms"], "prev_rpe_t_mm": results["directfusion-prev"]["rpe_t_mm"],
        "prev_rpe_r_deg": results["directfusion-prev"]["rpe_r_deg"],
        "ours_1thread_median_ms": results["directfusion-1thr"]["median_ms"],
        "orb_median_ms": results["orb+pnp"]["median_ms"], "orb_rpe_t_mm": results["orb+pnp"]["rpe_t_mm"],
        "orb_rpe_r_deg": results["orb+pnp"]["rpe_r_deg"], "orb_ate_mm": results["orb+pnp"]["ate_mm"],
        "ratio_orb": results["orb+pnp"]["median_ms"] / ours["median_ms"],
        "pyramid_ms": pyr,
    }
    if "open3d" in results:
        o = results["open3d"]
        summary.update({"open3d_median_ms": o["median_ms"], "open3d_rpe_t_mm": o["rpe_t_mm"],
                        "open3d_rpe_r_deg": o["rpe_r_deg"], "open3d_ate_mm": o["ate_mm"],
                        "ratio_open3d": o["median_ms"] / ours["median_ms"]})
    print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in summary.items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Tracking benchmark: directfusion's direct tracker against ORB + PnP and Open3D, same frames, one run.

    .venv/bin/python bench/track.py [--data ../shared/data/tum_fr1_rpy] [--frames 200] [--no-open3d] [--synthetic 300]
                                    [--torch-compile]

All frames are decoded before timing (image decode excluded); every method's per-frame time
includes its own preprocessing of the decoded frame (grey conversion, undistortion, and for
directfusion the pyramid). Each method runs ``--repeats`` times, interleaved with the others, and
a frame's time is its best over the repeats (the load of a shared machine comes in bursts).
Methods:

* ``directfusion``: :class:`directfusion.slam.Tracker`, default configuration (frame to keyframe),
  on one thread and on two (``TrackerConfig.threads``: OpenCV's and torch's thread counts), and
  its frame-to-previous-frame variant (``reference="previous"``, one thread) and the default
  without the frame clock (``frame_clock="none"``: poses at the exposure times reported at the
  jittery stamps, what the timing analysis below is about);
* ``orb+pnp``: ORB (1000 features) + BF Hamming ratio/mutual matching + PnP RANSAC, frame to
  frame (``bench/orb_pnp.py``, OpenCV), on one thread and on two;
* ``open3d``: ``open3d.t.pipelines.odometry.rgbd_odometry_multi_scale`` (hybrid photometric +
  geometric, its default; depth up to 8 m like directfusion), frame to frame, initialised with the
  previous relative motion (the constant-velocity prior directfusion uses; from the identity it is
  2.5x less accurate on these frames), when open3d is installed; Open3D's own thread pool (all
  cores).

The speed-ups compare the same thread setting (``ratio_orb_1thread``: both on one thread,
``ratio_orb_2threads``: both on two). A table of torch against numpy for one Gauss-Newton
iteration (the reason the solver's hot path is numpy, see :mod:`directfusion.slam`) and the split
of directfusion's time into preparation, alignment and keyframe building follow.

Accuracy uses evo's conventions: per-frame RPE (delta = 1 frame, translation and rotation-angle
RMSE) and ATE RMSE after SE(3) Umeyama alignment, ground truth associated by nearest timestamp
within 10 ms (evo's default). A pyramid table compares OpenCV, pure-torch and kornia pyramids.
The last line is one JSON object with all figures.
"""

from __future__ import annotations

import argparse
import copy
import os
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
from directfusion.slam.align_kernels import photometric_system  # noqa: E402
from directfusion.slam.prepare import FramePreparer  # noqa: E402
from directfusion.slam.pyramid import intensity_pyramid  # noqa: E402
from directfusion.slam.tracker import Tracker, TrackerConfig  # noqa: E402

from results import emit  # bench/results.py: RESULTS.md and the JSON line


def stats_ms(t) -> dict:
    t = np.asarray(t, dtype=np.float64)
    return {"median_ms": float(np.median(t)), "p95_ms": float(np.percentile(t, 95)), "max_ms": float(t.max()),
            "mean_ms": float(t.mean())}


def median_time(fn, k: int, unit: float) -> float:
    """Median time of ``k`` calls of ``fn`` (after one warm-up call), in seconds times ``unit``."""
    fn()
    ts = []
    for _ in range(k):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * unit)
    return float(np.median(ts))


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


def time_kornia_parts(gray: np.ndarray, n: int = 20) -> dict:
    """What the issue suggests doing with kornia, against what the tracker uses (median ms)."""
    import kornia

    from directfusion.slam.pyramid import image_gradients
    from directfusion.geometry import exp6, se3_exp_torch

    t = torch.from_numpy(gray)[None, None]
    xi = torch.tensor([[0.01, -0.02, 0.03, 0.01, 0.02, -0.01]], dtype=torch.float64)

    def med(fn, k=n):
        return median_time(fn, k, 1e3)

    return {
        "kornia_spatial_gradient_ms": med(lambda: kornia.filters.spatial_gradient(t)),
        "opencv_central_difference_ms": med(lambda: image_gradients(gray)),
        "kornia_se3_exp_ms": med(lambda: kornia.geometry.liegroup.Se3.exp(xi).matrix()),
        "se3_exp_torch_ms": med(lambda: se3_exp_torch(xi)),
        "exp6_ms": med(lambda: exp6(xi[0].numpy()), 200),
    }


def timing_analysis(ts, poses, gt_path: Path) -> dict:
    """How much of the per-frame rotation RPE the data's timing explains.

    (a) the floor of evo's nearest-timestamp association: the ground truth itself, interpolated
    (SLERP) at the image timestamps, scored against the raw 100 Hz ground truth; (b) the same for
    a perfect tracker whose images were exposed ``dt`` before their timestamps; (c) this
    trajectory's RPE with its timestamps shifted by ``dt`` (evo's ``offset_2``).
    """
    from scipy.spatial.transform import Rotation, Slerp

    from directfusion.io.trajectory import read_tum

    gt = read_tum(gt_path)
    ts = np.asarray(ts)

    def gt_at(tq):
        i = np.clip(np.searchsorted(gt.timestamps, tq), 1, len(gt) - 1)
        out = []
        for k, t in enumerate(tq):
            a, b = i[k] - 1, i[k]
            s = (t - gt.timestamps[a]) / (gt.timestamps[b] - gt.timestamps[a])
            R = Slerp([0.0, 1.0], Rotation.from_matrix(gt.poses[[a, b], :3, :3]))(s).as_matrix()
            T = np.eye(4)
            T[:3, :3] = R
            T[:3, 3] = (1 - s) * gt.poses[a, :3, 3] + s * gt.poses[b, :3, 3]
            out.append(T)
        return out

    res = {"gt_interpolated_rpe_r_deg": evaluate(ts, gt_at(ts), gt_path)["rpe_r_deg"]}
    for dt in (0.005, 0.010, 0.015):
        res[f"perfect_latency_{int(dt * 1000)}ms_rpe_r_deg"] = evaluate(ts, gt_at(ts - dt), gt_path)["rpe_r_deg"]
    for dt in (-0.015, -0.010, -0.005):
        res[f"ours_shifted_{int(dt * 1000)}ms_rpe_r_deg"] = evaluate(ts + dt, poses, gt_path)["rpe_r_deg"]
    return res


def run_ours(frames, rig, config: TrackerConfig):
    tr = Tracker(rig, config)
    res = [tr.track(f) for f in frames]
    states = [r.state for r in res]
    return ([r.timestamp for r in res], [r.T_world_cam for r in res], [r.time_ms for r in res],
            {"keyframes": len(tr.keyframes), "lost": states.count("lost"), "weak": states.count("weak"),
             "_keyframe_mask": np.array([r.is_keyframe for r in res])})


def time_stages(frames, rig, n: int = 2) -> dict:
    """Median ms of the tracker's stages over the sequence (one thread, best of ``n`` passes per
    call): preparation (grey, lens, pyramid, depth), alignment (Gauss-Newton, all levels) and
    keyframe building."""
    import directfusion.slam.tracker as trk

    passes: list[dict[str, list]] = []

    def timed(fn, key):
        def w(*a, **k):
            t = time.perf_counter()
            out = fn(*a, **k)
            passes[-1][key].append((time.perf_counter() - t) * 1e3)
            return out
        return w

    align0, build0 = trk.align, trk.Tracker._make_reference
    trk.align = timed(align0, "align")
    trk.Tracker._make_reference = timed(build0, "build_keyframe")
    try:
        for _ in range(n):
            passes.append({"prepare": [], "align": [], "build_keyframe": []})
            tr = Tracker(rig, TrackerConfig(threads=1))
            tr.prepare = timed(tr.prepare, "prepare")
            for f in frames:
                tr.track(f)
    finally:
        trk.align, trk.Tracker._make_reference = align0, build0
    out = {}
    for k in passes[0]:  # the passes are deterministic: the same calls in the same order
        v = np.min(np.array([p[k] for p in passes]), axis=0)
        out[f"stage_{k}_ms"] = float(np.median(v))
    return out


def time_gn_iteration(frames, rig, compile_torch: bool = False, n: int = 300) -> dict:
    """One photometric Gauss-Newton iteration on a real keyframe's level 0 (warp, bilinear
    sample, residuals, Student-t weights, the 9x9 normal equations, the 8x8 solve), median us:
    the compiled kernel :func:`directfusion.slam.align.align` runs
    (:func:`~directfusion.slam.align_kernels.photometric_system`), the same as numpy array
    operations + cv2.remap (the engine before the kernel), and torch (eager, ``inference_mode``,
    tensors made once) and, with ``--torch-compile``, ``torch.compile``."""
    import torch.nn.functional as F

    tr = Tracker(rig, TrackerConfig(threads=1))
    for f in frames[:12]:
        tr.track(f)
    lv = tr.reference.levels[0]
    img = tr.prepare(frames[12].color, frames[12].depth, frames[12].depth_scale).pyramid.gray[0]
    img = np.nan_to_num(img)
    K = lv.intrinsics.K
    T = np.eye(4)
    T[:3, 3] = (0.002, -0.001, 0.003)
    P, I = lv.points, lv.intensity
    S = np.vstack([lv.system, np.zeros((1, lv.n), np.float32)])  # [J, I_ref, 1, r]: r filled per iteration
    h, w = img.shape
    N = lv.n

    def numpy_iter():
        uvw = (K @ T[:3, :]).astype(np.float32) @ P
        z = np.maximum(uvw[2], np.float32(0.05))
        u = uvw[0] / z
        v = uvw[1] / z
        s = cv2.remap(img, u[None], v[None], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)[0]
        r = s - I
        wt = r * r
        wt *= np.float32(100.0)
        wt += np.float32(5.0)
        np.reciprocal(wt, out=wt)
        S[8] = r
        HH = ((S * wt) @ S.T).astype(np.float64)
        return np.linalg.solve(HH[:8, :8] + np.eye(8) * 1e-6, HH[:8, 8])

    u, v, r, HH = np.empty(lv.n), np.empty(lv.n), np.empty(lv.n), np.empty((9, 9))
    no_map = np.zeros((0, 0), np.float32)

    def kernel_iter():
        photometric_system(P, lv.system, K @ T[:3, :], 0.05, img, no_map, no_map, 1.0, 0.0, 0, 5.0, 1.345, 0.01,
                           u, v, u, v, r, HH)
        return np.linalg.solve(HH[:8, :8] + np.eye(8) * 1e-6, HH[:8, 8])

    Pt, St, It = torch.from_numpy(P), torch.from_numpy(S.copy()), torch.from_numpy(I)
    imt = torch.from_numpy(img)[None, None]
    Mt = torch.from_numpy((K @ T[:3, :]).astype(np.float32))
    scale = torch.tensor([2.0 / w, 2.0 / h])[:, None]
    offset = torch.tensor([1.0 / w - 1.0, 1.0 / h - 1.0])[:, None]
    eye8 = torch.eye(8, dtype=torch.float64) * 1e-6

    def torch_iter(Mt, Pt, St, It, imt):
        uvw = Mt @ Pt
        uv = uvw[:2] / uvw[2:3].clamp_min(0.05)
        grid = (uv * scale + offset).T[None, None]
        s = F.grid_sample(imt, grid, mode="bilinear", padding_mode="zeros", align_corners=False)[0, 0, 0]
        r = s - It
        wt = 1.0 / (5.0 + 100.0 * r * r)
        S2 = torch.cat([St[:8], r[None]], 0)
        HH = ((S2 * wt) @ S2.T).double()
        return torch.linalg.solve(HH[:8, :8] + eye8, HH[:8, 8])

    def med(fn, k=n):
        return median_time(fn, k, 1e6)

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    out = {"gn_points": N}
    try:
        kernel_iter()  # compiled (or loaded from the cache) before timing
        out["gn_iteration_kernel_us"] = med(kernel_iter)
        out["gn_iteration_numpy_us"] = med(numpy_iter)
        with torch.inference_mode():
            out["gn_iteration_torch_us"] = med(lambda: torch_iter(Mt, Pt, St, It, imt))
            if compile_torch:
                t0 = time.perf_counter()
                fc = torch.compile(torch_iter, dynamic=False)
                fc(Mt, Pt, St, It, imt)
                out["torch_compile_s"] = time.perf_counter() - t0
                out["gn_iteration_torch_compiled_us"] = med(lambda: fc(Mt, Pt, St, It, imt))
    finally:
        torch.set_num_threads(threads)
    return out


def run_orb(frames, rig, threads: int = 2):
    from orb_pnp import OrbPnpTracker

    cv2.setNumThreads(threads)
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
            # the nearest recorded pixel, as our tracker resamples depth (0 where none is seen)
            depth = np.nan_to_num(prep.undistort(depth.astype(np.float32), linear=False)).astype(np.uint16)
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


def synthetic(n: int) -> dict:
    """Track the synthetic room (registered form, the full loop in ``n`` frames) with and without
    sensor noise; ATE/RPE against its exact ground truth (evo, SE(3) alignment)."""
    import tempfile

    from directfusion.fixtures import SyntheticCapture

    out = {}
    for noise in (False, True):
        cap = SyntheticCapture(seed=0, form="registered", frames=n, noise=True if noise else None)
        frames = [cap.frame(i) for i in range(len(cap))]
        ts, poses, times, extra = run_ours(frames, cap.rig, TrackerConfig())
        with tempfile.TemporaryDirectory() as tmp:
            gt = Path(tmp) / "gt.tum"
            write_tum(gt, cap.groundtruth)
            acc = evaluate(ts, poses, gt)
        tag = "noisy" if noise else "noise_free"
        print(f"synthetic room ({n} frames, {tag}): ATE {acc['ate_mm']:.3f} mm, RPE {acc['rpe_t_mm']:.3f} mm / "
              f"{acc['rpe_r_deg']:.4f} deg, lost {extra['lost']}, median {np.median(times):.2f} ms")
        out.update({f"synthetic_{tag}_ate_mm": acc["ate_mm"], f"synthetic_{tag}_rpe_t_mm": acc["rpe_t_mm"],
                    f"synthetic_{tag}_rpe_r_deg": acc["rpe_r_deg"]})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_data = Path(os.environ.get("DIRECTFUSION_DATA", HERE.parent.parent / "shared" / "data")) / "tum_fr1_rpy"
    ap.add_argument("--data", type=Path, default=default_data)
    ap.add_argument("--rig", default="tum-fr1")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--no-open3d", action="store_true")
    ap.add_argument("--repeats", type=int, default=3, help="runs per method; per-frame best time is reported")
    ap.add_argument("--out", type=Path, default=None, help="write the trajectories here (TUM files)")
    ap.add_argument("--torch-compile", action="store_true",
                    help="also time the Gauss-Newton iteration under torch.compile (compiles for ~30 s)")
    ap.add_argument("--synthetic", type=int, default=0, metavar="N",
                    help="also track N frames of the synthetic room (noise-free and noisy) and report ATE")
    args = ap.parse_args(argv)

    cap = open_capture(args.data, args.rig)
    n = min(args.frames, len(cap))
    frames = [cap.frame(i) for i in range(n)]  # decode excluded from every timing
    gt = args.data / "groundtruth.txt"
    rig = cap.rig

    cfg = TrackerConfig()
    torch.set_num_threads(1)  # small tensors: one thread is torch's best case
    gray0 = np.nan_to_num(FramePreparer(rig.color, cfg.levels).gray(frames[0].color))
    pyr = time_pyramids(gray0, cfg.levels)
    kparts = time_kornia_parts(gray0)
    gn = time_gn_iteration(frames, rig, args.torch_compile)
    traj_ours = None

    results = {}
    threads = {"directfusion": 1, "directfusion-2thr": 2, "directfusion-prev": 1, "directfusion-noclock": 1,
               "orb+pnp-1thr": 1, "orb+pnp": 2, "open3d": "all"}
    runs = [("directfusion", lambda: run_ours(frames, rig, TrackerConfig(threads=1))),
            ("directfusion-2thr", lambda: run_ours(frames, rig, TrackerConfig(threads=2))),
            ("directfusion-prev", lambda: run_ours(frames, rig, TrackerConfig(reference="previous", threads=1))),
            ("directfusion-noclock", lambda: run_ours(frames, rig, TrackerConfig(frame_clock="none", threads=1))),
            ("orb+pnp-1thr", lambda: run_orb(frames, rig, 1)),
            ("orb+pnp", lambda: run_orb(frames, rig, 2))]
    if not args.no_open3d:
        try:
            import open3d  # noqa: F401

            runs.append(("open3d", lambda: run_open3d(frames, rig)))
        except ImportError:
            print("open3d not installed (pip install -e '.[bench]'): skipped", file=sys.stderr)
    # every method runs `repeats` times, interleaved; a frame's time is its best over the repeats
    # (the shared machine's load comes in bursts), accuracy is that of the first run (all are
    # deterministic)
    times_all: dict[str, list] = {name: [] for name, _ in runs}
    for rep in range(args.repeats):
        for name, fn in runs:
            torch.set_num_threads(2)
            cv2.setNumThreads(2)  # open3d's run; directfusion's tracker and the ORB run set their own
            ts, poses, times, extra = fn()
            times_all[name].append(times)
            if rep:
                continue
            if name == "directfusion":
                traj_ours = (ts, poses)
            results[name] = {**evaluate(ts, poses, gt), **extra}
            if args.out:
                args.out.mkdir(parents=True, exist_ok=True)
                write_tum(args.out / f"{name}.tum", Trajectory.from_poses(ts, poses))
    for name, t in times_all.items():
        best = np.min(np.array(t), axis=0)
        results[name].update(stats_ms(best))
        kf = results[name].pop("_keyframe_mask", None)
        if kf is not None:
            results[name].update(keyframe_median_ms=float(np.median(best[kf])), other_median_ms=float(np.median(best[~kf])))
    stages = time_stages(frames, rig)

    print(f"tracking benchmark: {args.data} ({n} frames, rig {args.rig}); ms per frame (best of {args.repeats} "
          "interleaved runs), decode excluded")
    print(f"{'method':20s} {'threads':>7s} {'median':>8s} {'p95':>8s} {'max':>8s} {'RPE mm':>8s} {'RPE deg':>8s} "
          f"{'ATE mm':>8s}  notes")
    for name, r in results.items():
        notes = ", ".join(f"{k}={v}" for k, v in r.items() if k in ("keyframes", "lost", "weak", "failures"))
        print(f"{name:20s} {str(threads[name]):>7s} {r['median_ms']:8.2f} {r['p95_ms']:8.2f} {r['max_ms']:8.2f} "
              f"{r['rpe_t_mm']:8.2f} {r['rpe_r_deg']:8.3f} {r['ate_mm']:8.1f}  {notes}")
    ours1, ours2 = results["directfusion"], results["directfusion-2thr"]
    r1 = results["orb+pnp-1thr"]["median_ms"] / ours1["median_ms"]
    r2 = results["orb+pnp"]["median_ms"] / ours2["median_ms"]
    print(f"speed-up over orb+pnp at the same thread setting (median): 1 thread {r1:.2f}x, 2 threads {r2:.2f}x")
    print(f"directfusion (1 thread): keyframe frames median {ours1['keyframe_median_ms']:.2f} ms, other frames "
          f"{ours1['other_median_ms']:.2f} ms; stages (median ms): " + ", ".join(
              f"{k[6:-3]} {v:.3f}" for k, v in stages.items()))
    print(f"one Gauss-Newton iteration ({gn['gn_points']} points, one thread, median us): kernel "
          f"{gn['gn_iteration_kernel_us']:.1f}, numpy + cv2.remap {gn['gn_iteration_numpy_us']:.1f}, torch eager {gn['gn_iteration_torch_us']:.1f}" + (
              f", torch.compile {gn['gn_iteration_torch_compiled_us']:.1f} (compiled in {gn['torch_compile_s']:.1f} s)"
              if "torch_compile_s" in gn else ""))
    print(f"pyramid ({cfg.levels} levels, 640x480, median ms): " + ", ".join(f"{k} {v:.3f}" for k, v in pyr.items()))
    print("kornia vs used (median ms): " + ", ".join(f"{k[:-3]} {v:.3f}" for k, v in kparts.items()))
    timing = timing_analysis(*traj_ours, gt)
    print("timing: rotation RPE of the ground truth interpolated at the image timestamps "
          f"{timing['gt_interpolated_rpe_r_deg']:.3f} deg; of a perfect tracker whose images lag their timestamps "
          f"by 10/15 ms {timing['perfect_latency_10ms_rpe_r_deg']:.3f}/{timing['perfect_latency_15ms_rpe_r_deg']:.3f} deg; "
          f"ours with timestamps shifted -10/-15 ms {timing['ours_shifted_-10ms_rpe_r_deg']:.3f}/"
          f"{timing['ours_shifted_-15ms_rpe_r_deg']:.3f} deg")
    ours = results["directfusion"]
    summary = {
        "frames": n,
        "ours_median_ms": ours["median_ms"], "ours_p95_ms": ours["p95_ms"], "ours_max_ms": ours["max_ms"],
        "ours_2threads_p95_ms": ours2["p95_ms"], "ours_2threads_max_ms": ours2["max_ms"],
        "ratio_orb_1thread": r1, "ratio_orb_2threads": r2,
        "orb_1thread_median_ms": results["orb+pnp-1thr"]["median_ms"], "orb_2threads_median_ms": results["orb+pnp"]["median_ms"],
        "ours_keyframe_median_ms": ours["keyframe_median_ms"], "ours_other_median_ms": ours["other_median_ms"],
        "ours_rpe_t_mm": ours["rpe_t_mm"], "ours_rpe_r_deg": ours["rpe_r_deg"], "ours_ate_mm": ours["ate_mm"],
        "prev_median_ms": results["directfusion-prev"]["median_ms"], "prev_rpe_t_mm": results["directfusion-prev"]["rpe_t_mm"],
        "prev_rpe_r_deg": results["directfusion-prev"]["rpe_r_deg"],
        "noclock_rpe_t_mm": results["directfusion-noclock"]["rpe_t_mm"],
        "noclock_rpe_r_deg": results["directfusion-noclock"]["rpe_r_deg"],
        "ours_2threads_median_ms": results["directfusion-2thr"]["median_ms"],
        "orb_rpe_t_mm": results["orb+pnp"]["rpe_t_mm"],
        "orb_rpe_r_deg": results["orb+pnp"]["rpe_r_deg"], "orb_ate_mm": results["orb+pnp"]["ate_mm"],
        "ratio_orb": min(r1, r2),  # the smaller of the two same-thread speed-ups
        "pyramid_ms": pyr,
        **kparts,
        **stages,
        **gn,
        **timing,
    }
    if "open3d" in results:
        o = results["open3d"]
        summary.update({"open3d_median_ms": o["median_ms"], "open3d_rpe_t_mm": o["rpe_t_mm"],
                        "open3d_rpe_r_deg": o["rpe_r_deg"], "open3d_ate_mm": o["ate_mm"],
                        "ratio_open3d": o["median_ms"] / ours2["median_ms"]})  # both on both cores
    if args.synthetic:
        summary.update(synthetic(args.synthetic))
    emit("track", {k: (round(v, 4) if isinstance(v, float) else v) for k, v in summary.items()})
    return 0


if __name__ == "__main__":
    sys.exit(main())

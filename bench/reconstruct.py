"""Benchmark of ``directfusion reconstruct``: the full system on TUM fr1/rpy against chained odometry.

    .venv/bin/python bench/reconstruct.py [--data ../shared/data/tum_fr1_rpy] [--frames 200] [--repeats 1]
                                          [--shutter rig|global] [--no-open3d] [--no-anchor] [--out DIR]

``--shutter rig`` (default, what ``directfusion reconstruct`` does): the back end is chosen for the
rig's colour camera; the ``tum-fr1`` preset's Kinect is a rolling shutter (``readout_s`` 25 ms: what
PnP between fr1/rpy keyframe pairs agrees best with, error against the ground truth 15.6 mm /
0.77 deg at 0 ms, 9.0 mm / 0.54 deg at 25 ms, 10.2 mm / 0.57 deg at 35 ms; about one frame period
minus blanking), so keyframe ORB features are moved to the centre row's time and ORB + PnP keyframe
constraints are added (:meth:`directfusion.slam.mapping.MappingConfig.resolved`). ``--shutter
global``: the camera treated as a global shutter (direct keyframe constraints only).

Ours: :class:`directfusion.slam.system.Reconstruction` (what ``directfusion reconstruct`` runs) on the
capture folder as stored: PNG decoding (reader thread), tracking, local mapping, loop closing and
the dense surfel map, from the first read to the last surfel; ``ours_s`` is that wall time (the
writing of the outputs is timed apart). Real time means ``ours_s`` <= the video's duration
(``video_s``, from the stamps: 200 frames of fr1/rpy are 6.6 s). Per thread: CPU time
(``time.thread_time`` in each thread), busy time (wall time spent on items), and the overlap =
the sum of the threads' CPU time over the wall time (above 1: the threads really ran in parallel
on the 2 cores). ATE/RPE with :mod:`directfusion.evaluation`, exactly as ``directfusion evaluate``
computes them (SE(3) alignment, 20 ms association, 1-frame RPE).

Anchors, on the same frames in the same run, decoding included:

* ``orb+pnp``: chained ORB + PnP RANSAC odometry (``bench/orb_pnp.py``, what ORB-SLAM2's
  tracking does frame to frame, without its map), OpenCV on 2 threads;
* ``open3d``: Open3D's multi-scale hybrid RGB-D odometry, chained (when open3d is installed).

The machine's load average (``uptime``) is printed first: other engineers share the 2 cores, so
absolute times are inflated by their load; the last line is ONE JSON object with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from directfusion.evaluation import EvaluationConfig, Evaluator  # noqa: E402
from directfusion.io import open_capture  # noqa: E402
from directfusion.io.trajectory import Trajectory, read_tum  # noqa: E402
from directfusion.slam.system import Reconstruction, ReconstructConfig  # noqa: E402


def load() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "?"


def evaluate(traj: Trajectory, gt: Trajectory) -> dict:
    r = Evaluator(EvaluationConfig()).run(traj, gt)
    return {"ate_m": r.ate["rmse"], "rpe_t_m": r.rpe_translation["rmse"], "rpe_r_deg": r.rpe_rotation["rmse"],
            "matched": r.matched}


def run_ours(data: Path, rig: str, n: int, out: Path | None, map_max_hz: float | None = None,
             shutter: str = "rig") -> dict:
    cap = open_capture(data, rig=rig)
    cfg = ReconstructConfig()
    if map_max_hz is not None:
        cfg.map_max_hz = map_max_hz
    if shutter == "global":
        cfg.mapping.readout_s = 0.0
    t0 = time.perf_counter()
    res = Reconstruction(cap.rig, cfg).run(cap, max_frames=n)
    wall = time.perf_counter() - t0
    t1 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
        res.write(out if out is not None else Path(tmp), str(data))
    write_s = time.perf_counter() - t1
    return {"result": res, "wall_s": wall, "write_s": write_s, "capture": cap}


class LazyFrames:
    """Frames decoded as the consumer iterates (the anchors' timing includes decoding); iterated
    again, it gives the frames' timestamps without decoding them."""

    def __init__(self, cap, n: int):
        self.cap, self.n, self.done = cap, n, False
        self.ts = cap.timestamps()[:n]

    def __iter__(self):
        if self.done:
            yield from (_Stamp(t) for t in self.ts)
            return
        for i in range(self.n):
            yield self.cap.frame(i)
        self.done = True


class _Stamp:
    def __init__(self, t: float):
        self.timestamp = float(t)


def run_anchor(name: str, data: Path, rig: str, n: int) -> dict:
    import track as track_bench  # bench/track.py: the same anchors as the track benchmark

    cap = open_capture(data, rig=rig)
    cv2.setNumThreads(2)
    t0 = time.perf_counter()
    fn = track_bench.run_orb if name == "orb+pnp" else track_bench.run_open3d
    ts, poses, _, extra = fn(LazyFrames(cap, n), cap.rig) if name == "open3d" else fn(LazyFrames(cap, n), cap.rig, 2)
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "trajectory": Trajectory.from_poses(ts, poses), **extra}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_data = Path(os.environ.get("DIRECTFUSION_DATA", HERE.parent.parent / "shared" / "data")) / "tum_fr1_rpy"
    ap.add_argument("--data", type=Path, default=default_data)
    ap.add_argument("--rig", default="tum-fr1")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=1, help="runs of ours; the fastest is reported (all are listed)")
    ap.add_argument("--map-max-hz", type=float, default=None, help="frames fused per second of video at most (0: all; default: the config's 15)")
    ap.add_argument("--shutter", choices=("rig", "global"), default="rig",
                    help="rig: the back end chosen for the rig's colour camera (as directfusion reconstruct); global: readout 0")
    ap.add_argument("--no-open3d", action="store_true")
    ap.add_argument("--no-anchor", action="store_true", help="skip both anchors")
    ap.add_argument("--out", type=Path, default=None, help="write our outputs here (else a temporary folder)")
    args = ap.parse_args(argv)

    print(f"load average before: {load()}  (2 shared cores)")
    gt = read_tum(args.data / "groundtruth.txt")
    runs = []
    for rep in range(max(1, args.repeats)):
        r = run_ours(args.data, args.rig, args.frames, args.out if rep == 0 else None, args.map_max_hz, args.shutter)
        runs.append(r)
        print(f"  ours run {rep + 1}: {r['wall_s']:.2f} s (load {load()})")
    best = min(runs, key=lambda r: r["wall_s"])
    res = best["result"]
    s, th, st = res.stats["summary"], res.stats["threads"], res.stats["stages"]
    ts = res.trajectory.timestamps
    video_s = float(ts[-1] - ts[0]) + float(np.median(np.diff(ts))) if len(ts) > 1 else 0.0
    ev = evaluate(res.trajectory, gt)
    wall = best["wall_s"]
    named = {k: v for k, v in th.items() if k != "other"}
    overlap = sum(v["cpu_s"] for v in th.values()) / wall
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    print(f"\nreconstruct, {s['frames']} frames of {args.data.name} ({video_s:.2f} s of video), rig {args.rig}")
    print(f"  wall {wall:.2f} s  ({s['fps']:.1f} fps; real-time ratio video/wall {video_s / wall:.2f}); writing outputs {best['write_s']:.2f} s")
    print(f"  keyframes {s['keyframes']}, states ok/weak/lost {s['ok']}/{s['weak']}/{s['lost']}, loop closures {s['loop_closures']}, "
          f"fused {s['fused']}, surfels {s.get('surfels_exported', 0)} exported")
    print(f"  ATE {ev['ate_m'] * 1e3:.2f} mm   RPE {ev['rpe_t_m'] * 1e3:.2f} mm / {ev['rpe_r_deg']:.3f} deg  ({ev['matched']} matched)")
    print(f"  peak RSS {peak:.0f} MiB (process), CPU {s['cpu_s']:.2f} s, overlap (sum of thread CPU / wall) {overlap:.2f}")
    print(f"\n  {'thread':<15}{'CPU s':>8}{'busy s':>8}{'wall s':>8}")
    for k, v in th.items():
        busy = v.get("busy_s", v.get("wall_s", float("nan")))
        print(f"  {k:<15}{v['cpu_s']:>8.2f}{busy:>8.2f}{wall:>8.2f}")
    print(f"\n  {'stage':<20}{'n':>5}{'median ms':>11}{'p95 ms':>9}{'total s':>9}")
    for k, v in st.items():
        if v.get("n"):
            print(f"  {k:<20}{v['n']:>5}{v['median_ms']:>11.2f}{v['p95_ms']:>9.2f}{v['total_s']:>9.2f}")
    dm = th["dense_map"].get("waiting_for_backend_s")
    if dm is not None:
        print(f"  dense map waited {dm:.2f} s for the back end (map lag)")

    summary = {"shutter": args.shutter, "frames": s["frames"], "ours_s": wall, "video_s": video_s, "realtime_ratio": video_s / wall,
               "fps": s["frames"] / wall, "ate_m": ev["ate_m"], "rpe_t_m": ev["rpe_t_m"], "rpe_r_deg": ev["rpe_r_deg"],
               "loop_closures": s["loop_closures"], "keyframes": s["keyframes"], "peak_rss_mib": peak,
               "overlap": overlap, "thread_cpu_s": {k: v["cpu_s"] for k, v in named.items()},
               "ours_runs_s": [r["wall_s"] for r in runs], "fused": s["fused"], "load_avg": load()}

    if not args.no_anchor:
        names = ["orb+pnp"]
        if not args.no_open3d:
            try:
                import open3d  # noqa: F401

                names.append("open3d")
            except ImportError:
                print("open3d not installed (pip install -e '.[bench]'): skipped", file=sys.stderr)
        print(f"\n  {'method':<14}{'wall s':>8}{'fps':>7}{'ATE mm':>8}{'RPE mm':>8}{'RPE deg':>9}")
        print(f"  {'directfusion':<14}{wall:>8.2f}{s['frames'] / wall:>7.1f}{ev['ate_m'] * 1e3:>8.2f}"
              f"{ev['rpe_t_m'] * 1e3:>8.2f}{ev['rpe_r_deg']:>9.3f}   (full system, map included)")
        for name in names:
            a = run_anchor(name, args.data, args.rig, args.frames)
            ea = evaluate(a["trajectory"], gt)
            print(f"  {name:<14}{a['wall_s']:>8.2f}{args.frames / a['wall_s']:>7.1f}{ea['ate_m'] * 1e3:>8.2f}"
                  f"{ea['rpe_t_m'] * 1e3:>8.2f}{ea['rpe_r_deg']:>9.3f}   (odometry only, {a.get('failures', 0)} failures)")
            key = "anchor" if name == "orb+pnp" else "open3d"
            summary.update({f"{key}_s": a["wall_s"], f"{key}_ate_m": ea["ate_m"], f"{key}_rpe_t_m": ea["rpe_t_m"]})
    print(f"\nload average after: {load()}")
    print(json.dumps({k: (round(v, 5) if isinstance(v, float) else v) for k, v in summary.items()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Benchmark of ``directfusion reconstruct`` against ORB odometry alone, CPU time, same frames, same run.

    .venv/bin/python bench/reconstruct.py [--data ../shared/data/tum_fr1_rpy] [--rig tum-fr1]
                                          [--frames 200] [--repeats 2] [--out DIR] [--rerun]

Ours: the command itself, ``directfusion reconstruct DATA --rig RIG --max-frames N -o TMP`` in a
child process (start-up, imports and output writing included), its CPU time (all threads, user +
system, from ``resource.getrusage(RUSAGE_CHILDREN)``) and wall time. Start-up is a run of the same
command on the first 2 frames; per-frame CPU is ``(CPU(N frames) - CPU(2 frames)) / (N - 2)``.
The run's own ``stats.json`` gives the CPU per thread, the wall time from the first read to the
last surfel (``frames wall``: real time means it is below the video's duration), peak RSS and
the loop closures; ATE with :mod:`directfusion.evaluation` as ``directfusion evaluate`` computes it.

Anchor (issue 13): chained ORB odometry on the same frames, in this process: colour read by
``cv2.imread`` and converted to grey, depth by ``cv2.imread(IMREAD_UNCHANGED)``,
``cv2.ORB_create(1000)``, ``BFMatcher(NORM_HAMMING, crossCheck=True)`` between consecutive
frames, ``solvePnPRansac`` (100 iterations, 2 px) from the previous frame's 3-D keypoints,
OpenCV's default threads, CPU by ``time.process_time``. ``anchor_ms`` is its CPU per frame.

A first full run comes before the repeats and is reported apart: it compiles numba's kernels when
their cache is cold (the first run after an install or a change, :mod:`directfusion.jit`), and the
repeats then measure what every later run costs.

Each repeat runs ours and the anchor back to back, so both see the same load (the machine is
shared: ``uptime`` is printed with every figure); the ratio of each repeat is listed, the JSON
reports the median. The LAST line is one JSON object ``{"ours_ms", "anchor_ms", "ratio", ...}``.

``--rerun``: each repeat also runs the command with ``--rerun TMP/run.rrd`` (2 and N frames) right
after the plain runs; the recording's overhead is the ratio of the two N-frame runs' wall times
(whole command, the .rrd finished and renamed included; and the frames, first read to last
surfel) and CPU times (all threads, the SDK's own included), and of their CPU per frame with the
start-up excluded as above (the SDK's import and first use are start-up); medians over the repeats.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from directfusion.evaluation import EvaluationConfig, Evaluator  # noqa: E402
from directfusion.io import open_capture  # noqa: E402
from directfusion.io.trajectory import Trajectory, read_tum  # noqa: E402
from directfusion.io.tum import TumCapture  # noqa: E402

from results import emit  # bench/results.py: RESULTS.md and the JSON line


def load() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "?"


def run_command(data: Path, rig: str, n: int, out: Path, extra: tuple[str, ...] = ()) -> dict:
    """``directfusion reconstruct`` on the first ``n`` frames in a child process: CPU, wall, stats."""
    cmd = [sys.executable, "-m", "directfusion", "reconstruct", str(data), "--rig", rig, "--max-frames", str(n),
           "-o", str(out), *extra]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "COLUMNS": "200"})
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"reconstruct failed ({proc.returncode}): {proc.stderr.strip()[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    stats = json.loads((out / "stats.json").read_text())
    return {"wall_s": wall, "cpu_s": cpu, "stats": stats, "trajectory": read_tum(out / "trajectory.tum")}


def orb_odometry(data: Path, rig: str, n: int) -> dict:
    """The issue's anchor (module docstring): CPU (process time) of chained ORB + BF + PnP odometry."""
    cap = open_capture(data, rig=rig)
    if not isinstance(cap, TumCapture):
        raise SystemExit("the anchor reads the image files of a TUM folder (TumCapture.files)")
    paths = [cap.files(i) for i in range(min(n, len(cap)))]
    K, scale = cap.rig.color.K, cap.rig.depth_scale
    ts = cap.timestamps()[:n]
    orb = cv2.ORB_create(1000)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    T = np.eye(4)
    poses, failures = [T.copy()], 0
    c0 = time.process_time()
    t0 = time.perf_counter()
    prev = None
    for i, (cpath, dpath) in enumerate(paths):
        gray = cv2.cvtColor(cv2.imread(str(cpath), cv2.IMREAD_COLOR), cv2.COLOR_BGR2GRAY)
        depth = cv2.imread(str(dpath), cv2.IMREAD_UNCHANGED)
        kp, des = orb.detectAndCompute(gray, None)
        if prev is not None:
            pkp, pdes, pdepth = prev
            ok = False
            if des is not None and pdes is not None and len(kp) >= 6:
                m = bf.match(pdes, des)
                uv0 = np.array([pkp[x.queryIdx].pt for x in m], np.float64).reshape(-1, 2)
                uv1 = np.array([kp[x.trainIdx].pt for x in m], np.float64).reshape(-1, 2)
                ui = np.clip(np.rint(uv0).astype(int), 0, [pdepth.shape[1] - 1, pdepth.shape[0] - 1])
                z = pdepth[ui[:, 1], ui[:, 0]].astype(np.float64) * scale
                v = z > 0
                if v.sum() >= 6:
                    P = np.stack([(uv0[v, 0] - cx) * z[v] / fx, (uv0[v, 1] - cy) * z[v] / fy, z[v]], axis=1)
                    ok, rvec, tvec, inl = cv2.solvePnPRansac(P, uv1[v], K, None, iterationsCount=100,
                                                             reprojectionError=2.0)
                    if ok and inl is not None and len(inl) >= 6:
                        T_cur_prev = np.eye(4)
                        T_cur_prev[:3, :3] = cv2.Rodrigues(rvec)[0]
                        T_cur_prev[:3, 3] = tvec.ravel()
                        T = T @ np.linalg.inv(T_cur_prev)
                    else:
                        ok = False
            failures += not ok
            poses.append(T.copy())
        prev = (kp, des, depth)
    cpu = time.process_time() - c0
    return {"cpu_s": cpu, "wall_s": time.perf_counter() - t0, "failures": failures,
            "trajectory": Trajectory.from_poses(ts[: len(poses)], poses), "threads": cv2.getNumThreads()}


def ate(traj: Trajectory, gt: Trajectory) -> float:
    return Evaluator(EvaluationConfig()).run(traj, gt).ate["rmse"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_data = Path(os.environ.get("DIRECTFUSION_DATA", HERE.parent.parent / "shared" / "data")) / "tum_fr1_rpy"
    ap.add_argument("--data", type=Path, default=default_data)
    ap.add_argument("--rig", default="tum-fr1")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=2, help="pairs of (ours, anchor) runs; the median ratio is reported")
    ap.add_argument("--out", type=Path, default=None, help="keep the last full run's outputs here")
    ap.add_argument("--rerun", action="store_true", help="also time each full run with --rerun FILE.rrd (its overhead)")
    args = ap.parse_args(argv)
    if args.frames < 3:
        ap.error("--frames must be at least 3 (a 2-frame run is the start-up)")

    gt = read_tum(args.data / "groundtruth.txt")
    print(f"reconstruct vs ORB odometry, {args.frames} frames of {args.data.name}, rig {args.rig}; "
          f"2 shared cores, load average {load()}")
    reps = []
    with tempfile.TemporaryDirectory() as tmp:
        # numba compiles the kernels on the first run after an install or a change and caches them
        # (directfusion/jit.py): that run is timed apart, and every measured run below loads them
        first = run_command(args.data, args.rig, args.frames, Path(tmp) / "first")
        print(f"  first run (compiles the kernels if their cache is cold): {first['wall_s']:.2f} s wall, "
              f"{first['cpu_s']:.2f} s CPU; load {load()}")
        for rep in range(max(1, args.repeats)):
            start = run_command(args.data, args.rig, 2, Path(tmp) / f"s{rep}")
            full = run_command(args.data, args.rig, args.frames, Path(tmp) / f"f{rep}")
            anchor = orb_odometry(args.data, args.rig, args.frames)
            rr = None
            if args.rerun:
                rrd = Path(tmp) / f"r{rep}.rrd"
                rr_start = run_command(args.data, args.rig, 2, Path(tmp) / f"rs{rep}", ("--rerun", str(rrd)))
                rr = run_command(args.data, args.rig, args.frames, Path(tmp) / f"r{rep}", ("--rerun", str(rrd)))
                rr.update(mib=rrd.stat().st_size / 2**20, wall=rr["wall_s"] / full["wall_s"],
                          frames=rr["stats"]["summary"]["wall_s"] / full["stats"]["summary"]["wall_s"],
                          cpu=rr["cpu_s"] / full["cpu_s"], startup_cpu_s=rr_start["cpu_s"] - start["cpu_s"],
                          per_frame=(rr["cpu_s"] - rr_start["cpu_s"]) / (full["cpu_s"] - start["cpu_s"]))
                print(f"  repeat {rep + 1} with --rerun: wall x{rr['wall']:.3f} (frames x{rr['frames']:.3f}), "
                      f"CPU x{rr['cpu']:.3f}, CPU per frame x{rr['per_frame']:.3f}, start-up +{rr['startup_cpu_s']:.2f} s "
                      f"CPU, {rr['mib']:.0f} MiB .rrd; load {load()}")
            ours_ms = (full["cpu_s"] - start["cpu_s"]) / (args.frames - 2) * 1e3
            anchor_ms = anchor["cpu_s"] / args.frames * 1e3
            reps.append({"start": start, "full": full, "anchor": anchor, "ours_ms": ours_ms, "anchor_ms": anchor_ms,
                         "ratio": ours_ms / anchor_ms, "load": load(), "rerun": rr})
            print(f"  repeat {rep + 1}: ours {ours_ms:.1f} ms/frame, anchor {anchor_ms:.1f} ms/frame, ratio "
                  f"{ours_ms / anchor_ms:.3f}; start-up {start['wall_s']:.2f} s wall / {start['cpu_s']:.2f} s CPU; "
                  f"load {load()}")
        if args.out is not None:
            import shutil

            shutil.copytree(Path(tmp) / f"f{len(reps) - 1}", args.out, dirs_exist_ok=True)
    last = reps[-1]
    s = last["full"]["stats"]
    summ, threads = s["summary"], s["threads"]
    ts = last["full"]["trajectory"].timestamps
    video_s = float(ts[-1] - ts[0]) + float(np.median(np.diff(ts)))
    ours_ate = ate(last["full"]["trajectory"], gt)
    anchor_ate = ate(last["anchor"]["trajectory"], gt)
    print(f"\n  {'':<34}{'ours':>12}{'ORB odometry':>14}")
    print(f"  {'CPU, all threads (s)':<34}{last['full']['cpu_s']:>12.2f}{last['anchor']['cpu_s']:>14.2f}")
    print(f"  {'  of which start-up (2 frames)':<34}{last['start']['cpu_s']:>12.2f}{'-':>14}")
    print(f"  {'CPU per frame (ms)':<34}{last['ours_ms']:>12.1f}{last['anchor_ms']:>14.1f}")
    print(f"  {'wall, whole command (s)':<34}{last['full']['wall_s']:>12.2f}{last['anchor']['wall_s']:>14.2f}")
    print(f"  {'wall, frames (first read..end) (s)':<34}{summ['wall_s']:>12.2f}{'':>14}   video {video_s:.2f} s "
          f"(ratio {summ['wall_s'] / video_s:.2f})")
    print(f"  {'start-up wall (2-frame run) (s)':<34}{last['start']['wall_s']:>12.2f}")
    print(f"  {'ATE (mm)':<34}{ours_ate * 1e3:>12.2f}{anchor_ate * 1e3:>14.2f}")
    print(f"  {'peak RSS (MiB)':<34}{summ['peak_rss_mib']:>12.0f}")
    print(f"  {'loop closures':<34}{summ['loop_closures']:>12}   "
          + ", ".join(f"{lc['keyframe']}-{lc['candidate']}" for lc in s["loop_closures"]))
    print(f"  {'keyframes / fused frames':<34}{summ['keyframes']:>8} / {summ['fused']}")
    print(f"  OpenCV threads of the anchor: {last['anchor']['threads']}; anchor PnP failures: {last['anchor']['failures']}")
    print(f"\n  {'thread':<16}{'CPU s':>8}{'busy s':>8}")
    for k, v in threads.items():
        print(f"  {k:<16}{v['cpu_s']:>8.2f}{v.get('busy_s', v.get('wall_s', float('nan'))):>8.2f}")
    print(f"\n  {'stage':<20}{'n':>5}{'median ms':>11}{'p95 ms':>9}{'total s':>9}")
    for k, v in s["stages"].items():
        if v.get("n"):
            print(f"  {k:<20}{v['n']:>5}{v['median_ms']:>11.2f}{v['p95_ms']:>9.2f}{v['total_s']:>9.2f}")
    if args.rerun:
        lr = last["rerun"]
        print(f"\n  {'--rerun FILE.rrd':<34}{'plain':>12}{'with':>10}{'ratio':>8}   (median ratio of {len(reps)})")
        for name, key, get in (("wall, whole command (s)", "wall", lambda r: r["wall_s"]),
                               ("wall, frames (s)", "frames", lambda r: r["stats"]["summary"]["wall_s"]),
                               ("CPU, all threads (s)", "cpu", lambda r: r["cpu_s"])):
            print(f"  {name:<34}{get(last['full']):>12.2f}{get(lr):>10.2f}"
                  f"{statistics.median(r['rerun'][key] for r in reps):>8.3f}")
        print(f"  {'CPU per frame, start-up excluded':<34}{'':>22}{statistics.median(r['rerun']['per_frame'] for r in reps):>8.3f}")
        print(f"  recording: {lr['mib']:.1f} MiB; its start-up: +{lr['startup_cpu_s']:.2f} s CPU")
    ratios = [r["ratio"] for r in reps]
    print(f"\nratios per repeat: {', '.join(f'{r:.3f}' for r in ratios)}; load average after: {load()}")
    out = {"ours_ms": statistics.median(r["ours_ms"] for r in reps),
           "anchor_ms": statistics.median(r["anchor_ms"] for r in reps),
           "ratio": statistics.median(ratios), "ratios": ratios, "frames": args.frames,
           "startup_wall_s": [r["start"]["wall_s"] for r in reps], "startup_cpu_s": [r["start"]["cpu_s"] for r in reps],
           "frames_wall_s": summ["wall_s"], "video_s": video_s, "command_wall_s": last["full"]["wall_s"],
           "thread_cpu_s": {k: v["cpu_s"] for k, v in threads.items()}, "peak_rss_mib": summ["peak_rss_mib"],
           "ate_m": ours_ate, "anchor_ate_m": anchor_ate, "loop_closures": summ["loop_closures"],
           "load": [r["load"] for r in reps], "first_run_wall_s": first["wall_s"], "first_run_cpu_s": first["cpu_s"]}
    if args.rerun:
        out.update({f"rerun_overhead_{k}": statistics.median(r["rerun"][k] for r in reps)
                    for k in ("wall", "frames", "cpu", "per_frame")})
        out.update(rerun_overheads_wall=[r["rerun"]["wall"] for r in reps], rrd_mib=reps[-1]["rerun"]["mib"],
                   rerun_startup_cpu_s=statistics.median(r["rerun"]["startup_cpu_s"] for r in reps))
    emit("reconstruct", {k: (round(v, 5) if isinstance(v, float) else v) for k, v in out.items()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Benchmark of surfel fusion against Open3D's VoxelBlockGrid TSDF integration (1 cm voxels).

Same frames (TUM fr1_rpy, 640x480, undistorted once with the rig's remap), same ground-truth poses
(interpolated at the colour timestamps), same depth range. Times only the fusion call of each
system per frame (decoding and undistortion excluded for both). Open3D runs in child processes,
once with its default OpenMP threads and once with one thread; the faster is the anchor. The
surfel map's own figures: per-frame median / p90 (wall and CPU), surfels, map memory, peak RSS of
this process (Open3D never loads in it), and per-frame time while copies of the map far away grow
it to ~2.7 M surfels (cost follows the view, not the map). The Open3D children also run ours on
every frame, interleaved, and the speed-up is the ratio of the medians within a child (the
machine's load is the same for both); the headline ratio is the smaller of the two. Open3D's
per-frame time is spiky, so the ratios of the means and of the 90th percentiles are printed too.

    python bench/fuse.py [--data ../shared/data] [--frames 200]
    python bench/fuse.py --quality [--room-frames 300]   # done-when 1: the synthetic room

``--quality`` instead fuses the noisy synthetic room (``directfusion.fixtures``, registered form,
true poses) and reports the stable surfels' distance to the true surface, the coverage of the
surface seen (within 1 cm) and the growth when the same frames are fused a second time.

The last line of output is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from results import emit  # bench/results.py: RESULTS.md and the JSON line

ROOT = Path(__file__).resolve().parents[1]


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def frames(data: Path, n: int):
    """Yield ``(index, timestamp, depth_units uint16, colour, T_world_cam, depth_scale, intrinsics)``."""
    from directfusion.io import open_capture
    from directfusion.io.trajectory import read_tum
    from directfusion.preprocess import Undistorter
    from directfusion.surfel import pose_at

    root = data / "tum_fr1_rpy"
    cap = open_capture(root, "tum-fr1")
    gt = read_tum(root / "groundtruth.txt")
    und = Undistorter(cap.rig)
    for k, f in enumerate(cap):
        if k >= n:
            break
        T = pose_at(gt, f.timestamp, 0.02, True)
        if T is None:
            continue
        yield f.index, f.timestamp, und.depth(f.depth), und.color(f.color), T, cap.rig.depth_scale, und.intrinsics


def run_ours(data: Path, n: int):
    from directfusion.surfel import FusionConfig, SurfelMap

    cfg = FusionConfig()
    smap = None
    wall, cpu, stats = [], [], []
    for idx, ts, du, col, T, scale, intr in frames(data, n):
        if smap is None:
            smap = SurfelMap(intr, cfg)
        depth = du.astype(np.float32) * np.float32(scale)
        c0 = time.process_time()
        st = smap.integrate(depth, col, T, ts, idx)
        cpu.append((time.process_time() - c0) * 1e3)
        wall.append(st.ms)
        stats.append(st)
    return smap, np.array(wall), np.array(cpu), stats


def growth(smap, data: Path, copies: int = 10, views: int = 12):
    """Per-frame time of the first views with the map grown by far-away copies of itself."""
    from directfusion.io.ply import SurfelCloud

    base = smap.export(stable_only=False)
    fr = list(frames(data, views))
    rows = []
    for k in range(copies + 1):
        if k:
            shifted = SurfelCloud(base.positions + np.float32([50.0 * k, 0.0, 0.0]), base.normals, base.colors,
                                  base.radii, base.confidences)
            smap.add_surfels(shifted)
        ms, cand = [], []
        for idx, ts, du, col, T, scale, _ in fr:
            st = smap.integrate(du.astype(np.float32) * np.float32(scale), col, T, ts + 1000.0 * (k + 1), idx)
            ms.append(st.ms)
            cand.append(st.candidates)
        if k in (0, 1, copies // 2, copies):
            rows.append({"surfels": len(smap), "median_ms": float(np.median(ms)), "candidates": int(np.median(cand))})
    return rows


def o3d_worker(data: Path, n: int) -> None:
    """Child process: Open3D VoxelBlockGrid integration at 1 cm and ours, interleaved frame by
    frame (alternating which goes first), so that both see the same machine load. Prints one JSON
    line with both per-frame times."""
    import open3d as o3d
    import open3d.core as o3c

    from directfusion.geometry import inv_T
    from directfusion.surfel import FusionConfig, SurfelMap

    dev = o3c.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=0.01,
        block_resolution=16,
        block_count=20000,
        device=dev,
    )
    o3d_ms, our_ms = [], []
    intr_t = smap = None
    depth_max = 4.0
    for k, (idx, ts, du, col, T, scale, intr) in enumerate(frames(data, n)):
        if intr_t is None:
            intr_t = o3c.Tensor(intr.K, o3c.float64)
            smap = SurfelMap(intr, FusionConfig(max_depth=depth_max))
        depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(du)))
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(col)))
        ext = o3c.Tensor(inv_T(T), o3c.float64)
        depth_m = du.astype(np.float32) * np.float32(scale)

        def ours():
            our_ms.append(smap.integrate(depth_m, col, T, ts, idx).ms)

        def theirs():
            t0 = time.perf_counter()
            coords = vbg.compute_unique_block_coordinates(depth, intr_t, ext, 1.0 / scale, depth_max)
            vbg.integrate(coords, depth, color, intr_t, intr_t, ext, 1.0 / scale, depth_max)
            o3d_ms.append((time.perf_counter() - t0) * 1e3)

        for f in ((ours, theirs) if k % 2 else (theirs, ours)):
            f()
    print(json.dumps({"ms": o3d_ms, "ours_ms": our_ms, "blocks": int(vbg.hashmap().size()),
                      "peak_rss_mib": peak_rss_mib()}))


def run_o3d(data: Path, n: int, threads: int | None) -> dict:
    env = dict(os.environ)
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
    else:
        env.pop("OMP_NUM_THREADS", None)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--o3d-worker", "--data", str(data), "--frames", str(n)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def quality(frames: int, seed: int = 0) -> None:
    from directfusion.fixtures import SyntheticCapture
    from directfusion.surfel import FusionConfig, evaluate_synthetic, fuse_capture, surface_error

    cap = SyntheticCapture(seed=seed, form="registered", frames=frames, noise=True)
    res = fuse_capture(cap, cap.groundtruth, FusionConfig())
    ev = evaluate_synthetic(res, cap)
    before = res.map.counts()
    again = fuse_capture(cap, cap.groundtruth, FusionConfig(), surfel_map=res.map)
    after = again.map.counts()
    ev2 = surface_error(again.cloud, cap.room.distance_to_surface)
    grow_live = after["surfels"] / before["surfels"] - 1
    grow_stable = after["stable"] / before["stable"] - 1
    print(f"fuse quality: synthetic room seed {seed}, {frames} frames 640x480, true poses, D415-like depth noise")
    print(f"stable surfels           {ev['surfels']:>10d}")
    print(f"distance to the surface  mean {ev['mean_mm']:.2f} mm, median {ev['median_mm']:.2f}, p95 {ev['p95_mm']:.2f}")
    print(f"surface seen covered     {100 * ev['coverage']:.2f} % within {100 * ev['coverage_within_m']:.0f} cm "
          f"({ev['seen_points']} points)")
    print(f"same frames fused twice  live {before['surfels']} -> {after['surfels']} ({100 * grow_live:+.2f} %), "
          f"stable {before['stable']} -> {after['stable']} ({100 * grow_stable:+.2f} %); mean distance {ev2['mean_mm']:.2f} mm")
    emit("fuse_quality", {
        "frames": frames, "stable": ev["surfels"], "mean_mm": ev["mean_mm"], "median_mm": ev["median_mm"],
        "p95_mm": ev["p95_mm"], "coverage": ev["coverage"], "twice_live_growth": grow_live,
        "twice_stable_growth": grow_stable, "twice_mean_mm": ev2["mean_mm"],
    })


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("DIRECTFUSION_DATA", ROOT.parent / "shared" / "data")))
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--no-growth", action="store_true", help="skip the map-growth measurement")
    ap.add_argument("--quality", action="store_true", help="measure accuracy on the synthetic room instead")
    ap.add_argument("--room-frames", type=int, default=300)
    ap.add_argument("--o3d-worker", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.o3d_worker:
        o3d_worker(a.data, a.frames)
        return
    if a.quality:
        quality(a.room_frames)
        return

    from directfusion.surfel import FusionConfig

    smap, wall, cpu, stats = run_ours(a.data, a.frames)
    counts = smap.counts()
    ours_peak = peak_rss_mib()
    grow = [] if a.no_growth else growth(smap, a.data)
    o3d_def = run_o3d(a.data, a.frames, None)
    o3d_one = run_o3d(a.data, a.frames, 1)
    # each Open3D run is timed against ours in the same child, frame by frame: the ratio of the
    # medians there is immune to the load changing between runs
    runs = {"default_threads": o3d_def, "1_thread": o3d_one}
    ratios = {k: float(np.median(r["ms"]) / np.median(r["ours_ms"])) for k, r in runs.items()}
    mean_ratios = {k: float(np.mean(r["ms"]) / np.mean(r["ours_ms"])) for k, r in runs.items()}
    p90_ratios = {k: float(np.percentile(r["ms"], 90) / np.percentile(r["ours_ms"], 90)) for k, r in runs.items()}
    anchor_name = min(ratios, key=ratios.get)  # the harder comparison
    anchor = float(np.median(runs[anchor_name]["ms"]))
    ours_ms = float(np.median(wall))
    stage = {k: float(np.median([s.stage_ms.get(k, 0.0) for s in stats[1:]])) for k in stats[-1].stage_ms}

    print(f"fuse benchmark: tum_fr1_rpy, {len(wall)} frames 640x480, ground-truth poses, depth < 4 m")
    print("same frames (undistorted once), same poses, same depth truncation (4 m) for both; each Open3D run "
          "is timed frame by frame against ours in the same process, alternating which goes first; ours uses "
          f"its measurement thread (threads={FusionConfig().threads}), Open3D its OpenMP threads or one")
    def row(name: str, ms) -> None:
        ms = np.asarray(ms)
        print(f"{name:44s} {np.median(ms):10.2f} {np.percentile(ms, 10):7.2f} {np.percentile(ms, 90):8.2f} {ms.mean():8.2f}")

    print(f"{'':44s} {'median ms':>10s} {'p10 ms':>7s} {'p90 ms':>8s} {'mean ms':>8s}")
    row("ours alone: SurfelMap.integrate (wall)", wall)
    row("ours alone: CPU time (both threads)", cpu)
    for k, r in runs.items():
        row(f"Open3D VBG 1 cm, {k.replace('_', ' ')}", r["ms"])
        row("  ours, interleaved with it", r["ours_ms"])
        print(f"{'  speed-up (median Open3D / median ours)':44s} {ratios[k]:10.2f}x")
        print(f"{'  speed-up of the means / of the p90s':44s} {mean_ratios[k]:10.2f}x {p90_ratios[k]:8.2f}x")
    print("ours per stage (median ms): " + ", ".join(f"{k} {v:.2f}" for k, v in stage.items()))
    print(f"surfels: {counts['stable']} stable, {counts['surfels']} live; map arrays {counts['bytes'] / 2**20:.1f} MiB; "
          f"peak RSS {ours_peak:.0f} MiB (ours alone), Open3D child {o3d_def['peak_rss_mib']:.0f} MiB")
    for g in grow:
        print(f"map growth: {g['surfels']:>8d} surfels -> {g['median_ms']:6.2f} ms/frame, {g['candidates']} candidates")
    emit("fuse", {
        "frames": int(len(wall)),
        "ours_ms": ours_ms,
        "ours_p10_ms": float(np.percentile(wall, 10)),
        "ours_p90_ms": float(np.percentile(wall, 90)),
        "ours_cpu_ms": float(np.median(cpu)),
        "anchor_ms": anchor,
        "anchor": "open3d_vbg_1cm_" + anchor_name,
        "open3d_default_ms": float(np.median(o3d_def["ms"])),
        "open3d_1thread_ms": float(np.median(o3d_one["ms"])),
        "ours_interleaved_ms": float(np.median(runs[anchor_name]["ours_ms"])),
        "ratio": ratios[anchor_name],
        "ratio_default_threads": ratios["default_threads"],
        "ratio_1_thread": ratios["1_thread"],
        "ratio_mean": mean_ratios[anchor_name],
        "ratio_p90": p90_ratios[anchor_name],
        "ratio_mean_default_threads": mean_ratios["default_threads"],
        "ratio_mean_1_thread": mean_ratios["1_thread"],
        "stable": counts["stable"],
        "surfels": counts["surfels"],
        "map_mib": counts["bytes"] / 2**20,
        "peak_rss_mib": ours_peak,
        "growth": grow,
    })


if __name__ == "__main__":
    main()

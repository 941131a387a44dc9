"""Before / after / Open3D in one process: the fusion of a git revision against the working tree.

For each frame of TUM fr1_rpy (ground-truth poses, 4 m depth), Open3D's VoxelBlockGrid at 1 cm,
the surfel map of ``--ref`` (a git revision of this repository, exported to a temporary folder
under another package name) and the surfel map of the working tree are each timed, in an order
that rotates from frame to frame, so that all three see the same machine load. Runs once with
Open3D's default OpenMP threads and once with one thread (each in a child process).

    python bench/fuse_compare.py [--ref main] [--frames 200] [--data ../shared/data]

Note: the working tree's map raises glibc's malloc thresholds for the whole process
(``FusionConfig.keep_freed_memory``), so the revision and Open3D benefit from them too here.
The last line of output is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tarfile
import tempfile
import time
from io import BytesIO
from pathlib import Path

import numpy as np

from results import emit  # bench/results.py: RESULTS.md and the JSON line

ROOT = Path(__file__).resolve().parents[1]
REF_PKG = "dfref"


def export_ref(ref: str, dest: Path) -> None:
    """``directfusion/`` of git revision ``ref`` as package ``dfref`` in ``dest``."""
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", ref, "directfusion"], capture_output=True, check=True).stdout
    with tarfile.open(fileobj=BytesIO(tar)) as tf:
        tf.extractall(dest, filter="data")
    (dest / "directfusion").rename(dest / REF_PKG)
    for p in (dest / REF_PKG).rglob("*.py"):
        p.write_text(re.sub(r"\bdirectfusion\b", REF_PKG, p.read_text()))


def worker(data: Path, n: int, ref_dir: Path) -> None:
    import open3d as o3d
    import open3d.core as o3c

    sys.path.insert(0, str(ROOT / "bench"))
    sys.path.insert(0, str(ref_dir))
    import fuse as bench_fuse

    from directfusion.geometry import inv_T
    from directfusion.surfel import FusionConfig, SurfelMap

    ref = __import__(f"{REF_PKG}.surfel", fromlist=["SurfelMap"])
    ref_camera = __import__(f"{REF_PKG}.camera", fromlist=["Intrinsics"])
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)), voxel_size=0.01, block_resolution=16, block_count=20000,
        device=o3c.Device("CPU:0"))
    times = {"open3d": [], "before": [], "after": []}
    maps = {}
    intr_t = None
    for k, (idx, ts, du, col, T, scale, intr) in enumerate(bench_fuse.frames(data, n)):
        if intr_t is None:
            intr_t = o3c.Tensor(intr.K, o3c.float64)
            ri = ref_camera.Intrinsics(intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy)
            maps["before"] = ref.SurfelMap(ri, ref.FusionConfig(max_depth=4.0))
            maps["after"] = SurfelMap(intr, FusionConfig(max_depth=4.0))
        depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(du)))
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(col)))
        ext = o3c.Tensor(inv_T(T), o3c.float64)
        depth_m = du.astype(np.float32) * np.float32(scale)

        def open3d():
            t0 = time.perf_counter()
            coords = vbg.compute_unique_block_coordinates(depth, intr_t, ext, 1.0 / scale, 4.0)
            vbg.integrate(coords, depth, color, intr_t, intr_t, ext, 1.0 / scale, 4.0)
            times["open3d"].append((time.perf_counter() - t0) * 1e3)

        def ours(name):
            return lambda: times[name].append(maps[name].integrate(depth_m, col, T, ts, idx).ms)

        calls = [open3d, ours("before"), ours("after")]
        for j in range(3):
            calls[(k + j) % 3]()
    counts = {name: m.counts() for name, m in maps.items()}
    print(json.dumps({"ms": times, "counts": {k: {"stable": c["stable"], "surfels": c["surfels"]} for k, c in counts.items()}}))


def stats(v) -> dict:
    v = np.asarray(v)
    return {"median": float(np.median(v)), "p10": float(np.percentile(v, 10)), "p90": float(np.percentile(v, 90)),
            "mean": float(v.mean())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ref", default="main")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("DIRECTFUSION_DATA", ROOT.parent / "shared" / "data")))
    ap.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        worker(a.data, a.frames, a.worker)
        return
    out = {"ref": a.ref, "frames": a.frames}
    with tempfile.TemporaryDirectory() as tmp:
        export_ref(a.ref, Path(tmp))
        print(f"fuse before/after: {a.ref} vs the working tree vs Open3D VBG 1 cm, tum_fr1_rpy, {a.frames} frames, "
              "interleaved per frame in one process (rotating order)")
        print(f"{'':40s} {'median':>8s} {'p10':>7s} {'p90':>7s} {'mean':>7s}  ms")
        for label, threads in (("default threads", None), ("1 thread", "1")):
            env = dict(os.environ)
            env.pop("OMP_NUM_THREADS", None)
            if threads:
                env["OMP_NUM_THREADS"] = threads
            cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", tmp, "--data", str(a.data),
                   "--frames", str(a.frames)]
            res = json.loads(subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout.splitlines()[-1])
            s = {k: stats(v) for k, v in res["ms"].items()}
            names = {"open3d": f"Open3D VBG 1 cm, {label}", "before": f"  ours before ({a.ref})", "after": "  ours after (working tree)"}
            for k, name in names.items():
                print(f"{name:40s} {s[k]['median']:8.2f} {s[k]['p10']:7.2f} {s[k]['p90']:7.2f} {s[k]['mean']:7.2f}")
            sp = {w: {q: s["open3d"][q] / s[w][q] for q in ("median", "mean", "p90")} for w in ("before", "after")}
            print("  speed-up vs Open3D (median / mean / p90): " + "; ".join(
                f"{w} {sp[w]['median']:.2f}x / {sp[w]['mean']:.2f}x / {sp[w]['p90']:.2f}x" for w in sp))
            c = res["counts"]
            print(f"  surfels: before {c['before']['stable']} stable / {c['before']['surfels']} live, "
                  f"after {c['after']['stable']} / {c['after']['surfels']}")
            out[label.replace(" ", "_")] = {"ms": s, "speedup": sp, "counts": c,
                                            "after_over_before": s["after"]["median"] / s["before"]["median"]}
    emit("fuse_compare", out)


if __name__ == "__main__":
    main()

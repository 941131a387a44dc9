"""Benchmark of ``align`` against librealsense's ``rs.align`` on the same frames in the same run.

    .venv/bin/python bench/align.py [--reps 30] [--frames 60] [--quick]

1. Per-frame time, 640x480: ``rs.align(rs.stream.color).process(frameset)`` on framesets pushed
   through an ``rs.software_device`` (decode excluded) versus ``DepthRegistrar`` (``exact``,
   ``w-matrix`` and its options) on the same depth arrays. Interleaved, median of ``--reps``.
   Frames: the real D435 recording's depth (shared data) and a synthetic D415 room frame.
2. Agreement of ``w-matrix`` with ``exact`` on those frames, and the error of every method
   against the exact depth in the colour frame on the synthetic room (criterion 2).
3. Batch throughput (frames/s, decode + register + encode + write) of ``align_capture`` on a
   synthetic D415 capture folder with 1 and 2 workers.

The last line is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from directfusion.align import DepthRegistrar, RsExtrinsics, align_capture  # noqa: E402
from directfusion.align.metrics import agreement, error_against_truth  # noqa: E402
from directfusion.camera import Distortion, Intrinsics  # noqa: E402
from directfusion.geometry import inv_T, make_T  # noqa: E402
from directfusion.rig import Rig  # noqa: E402
from tests.align.rs_reference import SoftwareAlign  # noqa: E402

VARIANTS = {
    "exact": {"method": "exact"},
    "exact 1 thread": {"method": "exact", "threads": 1},
    "w-matrix": {"method": "w-matrix"},
    "w-matrix 1 thread": {"method": "w-matrix", "threads": 1},
    "w-matrix footprint": {"method": "w-matrix", "splat": "footprint"},
    "w-matrix exact-z": {"method": "w-matrix", "exact_z": True},
}


def d435_frame():
    import cv2

    data = Path(os.environ.get("DIRECTFUSION_DATA", ROOT.parent / "shared" / "data")) / "realsense_d435_bag" / "derived"
    if not data.is_dir():
        return None
    cal = json.loads((data / "calibration.json").read_text())

    def intr(d):
        return Intrinsics(d["width"], d["height"], d["fx"], d["fy"], d["ppx"], d["ppy"],
                          Distortion(d["model"].split(".")[-1], tuple(d["coeffs"])))

    e = cal["depth_to_color"]
    T = make_T(np.asarray(e["rotation_col_major"]).reshape(3, 3).T, e["translation_m"])
    rig = Rig({"depth": intr(cal["depth_intrinsics"]), "color": intr(cal["color_intrinsics"])}, "depth", "color",
              cal["depth_scale_m_per_unit"], {"color": inv_T(T)}, reference="depth", name="D435 recording")
    depth = cv2.imread(str(data / "depth.png"), cv2.IMREAD_UNCHANGED)
    return "D435 recording", rig, depth, None


def room_frame():
    from directfusion.fixtures.captures import SyntheticCapture

    cap = SyntheticCapture(seed=2, form="d415", frames=120, noise=None)
    f = cap.frame(0)  # boxes in front of the walls: occlusions and depth edges
    return "synthetic D415 room", cap.rig, f.depth, cap.depth_in_color(0)


def room_errors(results, frames=(0, 30, 90), noise=False):
    """Criterion 2 on several synthetic frames: every method against the exact colour-frame depth."""
    from directfusion.fixtures.captures import SyntheticCapture

    cap = SyntheticCapture(seed=2, form="d415", frames=120, noise=True if noise else None)
    shown = [k for k in VARIANTS if "thread" not in k]
    regs = {k: DepthRegistrar(cap.rig, **VARIANTS[k]) for k in shown}
    acc: dict = {k: {"all": [], "far": []} for k in shown}
    agree: dict = {k: [] for k in shown if k != "exact"}
    for i in frames:
        depth, truth = cap.frame(i).depth, cap.depth_in_color(i)
        outs = {k: r(depth) for k, r in regs.items()}
        for k in shown:
            acc[k]["all"].append(error_against_truth(outs[k], truth, cap.rig.depth_scale))
            acc[k]["far"].append(error_against_truth(outs[k], truth, cap.rig.depth_scale, edge_px=2))
            if k != "exact":
                agree[k].append(agreement(outs[k], outs["exact"]))
    mean = lambda rows, key: float(np.mean([r[key] for r in rows]))
    label = "with sensor noise" if noise else "noise-free (1 mm quantisation only)"
    print(f"\nsynthetic D415 room, frames {list(frames)}, {label}: error against the exact colour-frame depth")
    print(f"  {'':22s} {'mean mm':>8s} {'median':>7s} {'p95':>6s} {'<=1mm':>7s} {'<=1cm':>7s} {'cover':>6s} | away from edges: {'mean':>5s} {'<=1mm':>6s}")
    out = {}
    for k in shown:
        a, f = acc[k]["all"], acc[k]["far"]
        out[k] = {m: mean(a, m) for m in ("mean_mm", "median_mm", "p95_mm", "within_1mm", "within_1cm", "coverage")}
        out[k]["away_from_edges"] = {m: mean(f, m) for m in ("mean_mm", "within_1mm")}
        print(f"  {k:22s} {out[k]['mean_mm']:8.2f} {out[k]['median_mm']:7.2f} {out[k]['p95_mm']:6.1f} "
              f"{100 * out[k]['within_1mm']:6.1f}% {100 * out[k]['within_1cm']:6.1f}% {out[k]['coverage']:6.3f} | "
              f"{out[k]['away_from_edges']['mean_mm']:5.2f} {100 * out[k]['away_from_edges']['within_1mm']:5.1f}%")
    print(f"  agreement with exact: {'':12s} {'equal':>7s} {'eq|both':>8s} {'1mm|both':>9s} {'<=1px':>7s} {'cover':>6s}")
    ag = {}
    for k, rows in agree.items():
        ag[k] = {m: mean(rows, m) for m in rows[0]}
        a = ag[k]
        print(f"    {k:30s} {100 * a['equal']:6.2f}% {100 * a['equal_where_both']:7.2f}% "
              f"{100 * a['within_1mm_where_both']:8.2f}% {100 * a['within_1px']:6.2f}% {a['coverage_ratio']:6.3f}")
    results["room_errors_noisy" if noise else "room_errors"] = {"frames": list(frames), "error_vs_truth": out,
                                                                "agreement_with_exact": ag}


def time_frames(name, rig, depth, truth, reps, results):
    sw = SoftwareAlign(rig.depth, rig.color, RsExtrinsics.from_T(rig.T_color_depth).rotation,
                       RsExtrinsics.from_T(rig.T_color_depth).translation, rig.depth_scale)
    try:
        fs = sw.frameset(depth)
        ref = np.asanyarray(sw.align.process(fs).get_depth_frame().get_data()).copy()
        regs = {k: DepthRegistrar(rig, **v) for k, v in VARIANTS.items()}
        outs = {k: r(depth) for k, r in regs.items()}
        # blocks of 5 runs, rs.align and each method in turn, repeated: every method runs with its
        # buffers warm, and load from other processes hits all of them alike
        times = {k: [] for k in ["rs.align", *regs]}
        for _ in range(max(1, reps // 5)):
            for _ in range(5):
                t = time.perf_counter()
                sw.align.process(fs)
                times["rs.align"].append(time.perf_counter() - t)
            for k, r in regs.items():
                for _ in range(5):
                    t = time.perf_counter()
                    r(depth)
                    times[k].append(time.perf_counter() - t)
    finally:
        sw.close()
    med = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
    best = {k: 1e3 * float(np.min(v)) for k, v in times.items()}
    rs_ms, rs_best = med["rs.align"], best["rs.align"]
    print(f"\n{name} ({rig.depth.width}x{rig.depth.height} depth -> {rig.color.width}x{rig.color.height} colour), "
          f"{reps} runs of each, in blocks of 5")
    print(f"  {'':22s} {'median ms':>9s} {'x rs.align':>10s} {'best ms':>8s} {'x rs.align':>10s}")
    for k in med:
        print(f"  {k:22s} {med[k]:9.2f} {med[k] / rs_ms:10.2f} {best[k]:8.2f} {best[k] / rs_best:10.2f}")
    exact_ok = bool(np.array_equal(outs["exact"], ref))
    print(f"  exact == rs.align on {100 * float((outs['exact'] == ref).mean()):.3f}% of pixels")
    agree = {k: agreement(outs[k], outs["exact"]) for k in VARIANTS if not k.startswith("exact") and "thread" not in k}
    print(f"  agreement with exact: {'':14s} {'equal':>7s} {'eq|both':>8s} {'1mm|both':>9s} {'<=1px':>7s} {'cover':>6s}")
    for k, a in agree.items():
        print(f"    {k:32s} {100 * a['equal']:6.2f}% {100 * a['equal_where_both']:7.2f}% "
              f"{100 * a['within_1mm_where_both']:8.2f}% {100 * a['within_1px']:6.2f}% {a['coverage_ratio']:6.3f}")
    entry = {"ms": med, "ratio_to_rs_align": {k: v / rs_ms for k, v in med.items()},
             "best_ms": best, "best_ratio_to_rs_align": {k: v / rs_best for k, v in best.items()},
             "exact_identical": exact_ok,
             "agreement_with_exact": agree}
    if truth is not None:
        shown = [k for k in VARIANTS if "thread" not in k]
        err = {k: error_against_truth(outs[k], truth, rig.depth_scale) for k in shown}
        err_far = {k: error_against_truth(outs[k], truth, rig.depth_scale, edge_px=2) for k in shown}
        print("  error against the exact depth in the colour frame (mm; pixels valid in both):")
        print(f"    {'':22s} {'mean':>7s} {'median':>7s} {'p95':>7s} {'<=1mm':>7s} {'cover':>6s}   away from edges: mean, <=1mm")
        for k in shown:
            e, f = err[k], err_far[k]
            print(f"    {k:22s} {e['mean_mm']:7.2f} {e['median_mm']:7.2f} {e['p95_mm']:7.1f} {100 * e['within_1mm']:6.1f}% "
                  f"{e['coverage']:6.3f}   {f['mean_mm']:6.2f}, {100 * f['within_1mm']:5.1f}%")
        entry["error_vs_truth"] = err
        entry["error_vs_truth_away_from_edges"] = err_far
    results[name] = entry


def batch_throughput(frames: int, results):
    from directfusion.fixtures.captures import write_room_capture

    tmp = Path(tempfile.mkdtemp(prefix="df-bench-align-"))
    try:
        src = write_room_capture(tmp / "in", form="d415", frames=frames, seed=5, noise=True)
        out = {}
        print(f"\nbatch align_capture, synthetic D415 capture folder, {frames} frames, decode + register + encode")
        for method in ("w-matrix", "exact"):
            for w in (1, 2):
                stamps: list[float] = []
                t = time.perf_counter()
                s = align_capture(src, tmp / f"out-{method}-{w}", method=method, workers=w,
                                  progress=lambda done, total, **_: stamps.append(time.perf_counter()))
                dt = time.perf_counter() - t
                fps = s.written / dt
                # steady state: from the first finished frame to the last (pool start-up excluded)
                steady = (len(stamps) - 1) / (stamps[-1] - stamps[0]) if len(stamps) > 1 and stamps[-1] > stamps[0] else 0.0
                out[f"{method} workers={w}"] = {"fps": fps, "steady_fps": steady, "seconds": dt}
                print(f"  {method:9s} workers={w}: {fps:6.2f} frames/s overall ({dt:.1f} s incl. pool start-up), "
                      f"{steady:6.2f} frames/s steady")
        results["batch_fps"] = out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--quick", action="store_true", help="no batch throughput")
    a = ap.parse_args()
    results: dict = {}
    for make in (d435_frame, room_frame):
        item = make()
        if item is not None:
            time_frames(*item, a.reps, results)
    room_errors(results)
    room_errors(results, noise=True)
    if not a.quick:
        batch_throughput(a.frames, results)
    first = results.get("D435 recording") or results["synthetic D415 room"]
    frame_keys = ("D435 recording", "synthetic D415 room")
    summary = {
        "rs_align_ms": first["ms"]["rs.align"],
        "exact_ms": first["ms"]["exact"],
        "w_matrix_ms": first["ms"]["w-matrix"],
        "exact_ratio": first["ratio_to_rs_align"]["exact"],
        "w_matrix_speedup": first["ms"]["rs.align"] / first["ms"]["w-matrix"],
        "exact_ratio_best": first["best_ratio_to_rs_align"]["exact"],
        "w_matrix_speedup_best": first["best_ms"]["rs.align"] / first["best_ms"]["w-matrix"],
        "exact_identical": all(results[k]["exact_identical"] for k in frame_keys if k in results),
        "batch_fps": results.get("batch_fps"),
        "room_errors": results.get("room_errors"),
        "room_errors_noisy": results.get("room_errors_noisy"),
        "frames": {k: results[k] for k in frame_keys if k in results},
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()

"""Benchmark of ``align`` against librealsense's ``rs.align`` on the same frames in the same run.

    .venv/bin/python bench/align.py [--reps 60] [--frames 48] [--quick]

1. Per-frame time, 640x480: ``rs.align(rs.stream.color).process(frameset)`` on framesets pushed
   through an ``rs.software_device`` (``directfusion.fixtures.realsense.RsAligner``; decode
   excluded) versus ``DepthRegistrar`` (``exact``, ``w-matrix`` and its options, 1 and 2 threads)
   on the same depth arrays. Methods take turns in blocks of 5 runs, repeated ``--reps / 5``
   times, so that load from other processes hits all of them alike; medians and p95 are reported.
   Frames: the real D435 recording's depth (shared data) and a synthetic D415 room frame.
2. Agreement of ``w-matrix`` with ``exact`` on those frames, and the error of every method
   against the exact depth in the colour frame on the synthetic room (criterion 2), noise-free
   and with sensor noise.
3. PNG decode / encode cost of a frame, and batch throughput (frames/s, decode + register +
   encode + write) of ``align_capture`` on a synthetic D415 capture folder with 1 and 2 workers.

The last line is one JSON object: ``ours_ms`` (exact, default threads, D435 frame), ``anchor_ms``
(rs.align), ``ratio`` (ours / anchor), their p95, the w-matrix figures under ``w_matrix_*``, the
same for the synthetic frame under ``synthetic``, and the batch and accuracy figures.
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

from directfusion.align import DepthRegistrar  # noqa: E402
from directfusion.align.metrics import agreement, error_against_truth  # noqa: E402
from directfusion.align.parallel import default_threads  # noqa: E402
from directfusion.camera import Distortion, Intrinsics  # noqa: E402
from directfusion.fixtures.realsense import RsAligner  # noqa: E402
from directfusion.geometry import make_T  # noqa: E402
from directfusion.rig import Rig  # noqa: E402

from results import emit  # bench/results.py: RESULTS.md and the JSON line

VARIANTS = {
    "exact": {"method": "exact"},
    "exact 1 thread": {"method": "exact", "threads": 1},
    "exact 2 threads": {"method": "exact", "threads": 2},
    "w-matrix": {"method": "w-matrix"},
    "w-matrix 1 thread": {"method": "w-matrix", "threads": 1},
    "w-matrix 2 threads": {"method": "w-matrix", "threads": 2},
    "w-matrix point": {"method": "w-matrix", "splat": "point"},
    "w-matrix footprint": {"method": "w-matrix", "splat": "footprint"},
    "w-matrix exact-z": {"method": "w-matrix", "exact_z": True},
}
QUALITY = ["exact", "w-matrix point", "w-matrix footprint", "w-matrix exact-z"]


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
    # as the RealSense reader builds it: colour reference, librealsense's extrinsic kept as is
    rig = Rig({"depth": intr(cal["depth_intrinsics"]), "color": intr(cal["color_intrinsics"])}, "depth", "color",
              cal["depth_scale_m_per_unit"], {"depth": T}, reference="color", name="D435 recording")
    depth = cv2.imread(str(data / "depth.png"), cv2.IMREAD_UNCHANGED)
    return "D435 recording", rig, depth, None


def room_frame():
    from directfusion.fixtures.captures import SyntheticCapture

    cap = SyntheticCapture(seed=2, form="d415", frames=120, noise=None)
    f = cap.frame(0)  # boxes in front of the walls: occlusions and depth edges
    return "synthetic D415 room", cap.rig, f.depth, cap.depth_in_color(0)


def _stats(samples: list[float]) -> dict[str, float]:
    a = 1e3 * np.asarray(samples)
    return {"median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)), "best_ms": float(a.min())}


def time_frame(name, rig, depth, truth, reps, results):
    regs = {k: DepthRegistrar(rig, **v) for k, v in VARIANTS.items()}
    with RsAligner.from_rig(rig) as rs:
        fs = rs.frameset(depth)
        ref = np.asanyarray(rs.align_block.process(fs).get_depth_frame().get_data()).copy()
        outs = {k: r(depth) for k, r in regs.items()}  # (also builds every method's plans)
        times = {k: [] for k in ["rs.align", *regs]}
        for _ in range(max(1, reps // 5)):
            for _ in range(5):
                t = time.perf_counter()
                rs.align_block.process(fs)
                times["rs.align"].append(time.perf_counter() - t)
            for k, r in regs.items():
                for _ in range(5):
                    t = time.perf_counter()
                    r(depth)
                    times[k].append(time.perf_counter() - t)
    st = {k: _stats(v) for k, v in times.items()}
    rs_ms = st["rs.align"]["median_ms"]
    splat = regs["w-matrix"].splat
    print(f"\n{name} ({rig.depth.width}x{rig.depth.height} depth -> {rig.color.width}x{rig.color.height} colour), "
          f"{len(times['rs.align'])} runs of each in blocks of 5; default threads here: {default_threads()}, "
          f"w-matrix splat: {splat}")
    print(f"  {'':22s} {'median ms':>9s} {'p95 ms':>7s} {'x rs.align':>10s} {'rs.align / it':>13s}")
    for k, s in st.items():
        print(f"  {k:22s} {s['median_ms']:9.2f} {s['p95_ms']:7.2f} {s['median_ms'] / rs_ms:10.2f} "
              f"{rs_ms / s['median_ms']:13.2f}")
    same = {k: float((outs[k] == ref).mean()) for k in outs if k.startswith("exact")}
    print("  exact == rs.align on " + ", ".join(f"{k}: {100 * v:.3f}%" for k, v in same.items()) + " of pixels")
    agree = {k: agreement(outs[k], outs["exact"]) for k in QUALITY if k != "exact"}
    print(f"  agreement with exact: {'':14s} {'equal':>7s} {'eq|both':>8s} {'1mm|both':>9s} {'<=1px':>7s} {'cover':>6s}")
    for k, a in agree.items():
        print(f"    {k:32s} {100 * a['equal']:6.2f}% {100 * a['equal_where_both']:7.2f}% "
              f"{100 * a['within_1mm_where_both']:8.2f}% {100 * a['within_1px']:6.2f}% {a['coverage_ratio']:6.3f}")
    coverage = {k: float((outs[k] > 0).mean()) for k in QUALITY}
    print("  share of colour pixels with depth: " + ", ".join(f"{k} {100 * v:.1f}%" for k, v in coverage.items())
          + f", rs.align {100 * float((ref > 0).mean()):.1f}%")
    entry = {"times": st, "ratio_to_rs_align": {k: s["median_ms"] / rs_ms for k, s in st.items()},
             "exact_identical": all(v == 1.0 for v in same.values()), "w_matrix_splat": splat,
             "agreement_with_exact": agree, "coverage": coverage}
    if truth is not None:
        err = {k: error_against_truth(outs[k], truth, rig.depth_scale) for k in QUALITY}
        print("  error against the exact depth in the colour frame (mm; pixels valid in both):")
        print(f"    {'':22s} {'mean':>7s} {'median':>7s} {'p95':>7s} {'<=1mm':>7s} {'cover':>6s}")
        for k in QUALITY:
            e = err[k]
            print(f"    {k:22s} {e['mean_mm']:7.2f} {e['median_mm']:7.2f} {e['p95_mm']:7.1f} {100 * e['within_1mm']:6.1f}% "
                  f"{e['coverage']:6.3f}")
        entry["error_vs_truth"] = err
    results[name] = entry


def room_errors(results, frames=(0, 30, 90), noise=False):
    """Criterion 2 on several synthetic frames: every method against the exact colour-frame depth."""
    from directfusion.fixtures.captures import SyntheticCapture

    cap = SyntheticCapture(seed=2, form="d415", frames=120, noise=True if noise else None)
    regs = {k: DepthRegistrar(cap.rig, **VARIANTS[k]) for k in QUALITY}
    acc: dict = {k: {"all": [], "far": []} for k in QUALITY}
    agree: dict = {k: [] for k in QUALITY if k != "exact"}
    for i in frames:
        depth, truth = cap.frame(i).depth, cap.depth_in_color(i)
        outs = {k: r(depth) for k, r in regs.items()}
        for k in QUALITY:
            acc[k]["all"].append(error_against_truth(outs[k], truth, cap.rig.depth_scale))
            acc[k]["far"].append(error_against_truth(outs[k], truth, cap.rig.depth_scale, edge_px=2))
            if k != "exact":
                agree[k].append(agreement(outs[k], outs["exact"]))
    mean = lambda rows, key: float(np.mean([r[key] for r in rows]))  # noqa: E731
    label = "with sensor noise" if noise else "noise-free (1 mm quantisation only)"
    print(f"\nsynthetic D415 room, frames {list(frames)}, {label}: error against the exact colour-frame depth")
    print(f"  {'':22s} {'mean mm':>8s} {'median':>7s} {'p95':>6s} {'<=1mm':>7s} {'<=1cm':>7s} {'cover':>6s} | away from edges: {'mean':>5s} {'<=1mm':>6s}")
    out = {}
    for k in QUALITY:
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


def png_costs(results, reps=20):
    """Decode and encode of one frame's PNGs (colour 8-bit RGB, depth 16-bit, compression 1)."""
    import cv2

    from directfusion.fixtures.captures import SyntheticCapture

    f = SyntheticCapture(seed=5, form="d415", frames=2, noise=True).frame(0)
    depth, bgr = f.depth, np.ascontiguousarray(f.color[..., ::-1])
    params = [cv2.IMWRITE_PNG_COMPRESSION, 1]
    enc_d = cv2.imencode(".png", depth, params)[1]
    enc_c = cv2.imencode(".png", bgr, params)[1]
    t = {"encode depth": [], "decode depth": [], "encode colour": [], "decode colour": []}
    for _ in range(reps):
        for k, fn in (("encode depth", lambda: cv2.imencode(".png", depth, params)),
                      ("decode depth", lambda: cv2.imdecode(enc_d, cv2.IMREAD_UNCHANGED)),
                      ("encode colour", lambda: cv2.imencode(".png", bgr, params)),
                      ("decode colour", lambda: cv2.imdecode(enc_c, cv2.IMREAD_UNCHANGED))):
            s = time.perf_counter()
            fn()
            t[k].append(time.perf_counter() - s)
    st = {k: 1e3 * float(np.median(v)) for k, v in t.items()}
    print(f"\nPNG per 640x480 frame (OpenCV, compression 1, {cv2.getNumThreads()} OpenCV threads), median of {reps}: "
          + ", ".join(f"{k} {v:.1f} ms" for k, v in st.items())
          + f"; depth PNG {len(enc_d) / 1024:.0f} KiB, colour {len(enc_c) / 1024:.0f} KiB")
    results["png_ms"] = st


_BATCH_SCRIPT = r"""
import json, sys, time, threading
from directfusion.align import align_capture
src, out, method, workers = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
stamps = []
t = time.perf_counter()
s = align_capture(src, out, method=method, workers=workers,
                  progress=lambda done, total, **_: stamps.append(time.perf_counter()))
dt = time.perf_counter() - t
steady = (len(stamps) - 1) / (stamps[-1] - stamps[0]) if len(stamps) > 1 and stamps[-1] > stamps[0] else 0.0
print(json.dumps({"fps": s.written / dt, "steady_fps": steady, "seconds": dt, "workers": s.workers,
                  "threads_at_start": threading.active_count()}))
"""


def batch_throughput(frames: int, results):
    """``align_capture`` in a fresh process per run (as the CLI runs it: the pool forks)."""
    import subprocess

    from directfusion.fixtures.captures import write_room_capture

    tmp = Path(tempfile.mkdtemp(prefix="df-bench-align-"))
    try:
        src = write_room_capture(tmp / "in", form="d415", frames=frames, seed=5, noise=True)
        out = {}
        print(f"\nbatch align_capture, synthetic D415 capture folder, {frames} frames, decode + register + encode + write "
              "(fresh process per run)")
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        for method in ("w-matrix", "exact"):
            for w in (1, 2):
                r = subprocess.run([sys.executable, "-c", _BATCH_SCRIPT, str(src), str(tmp / f"out-{method}-{w}"),
                                    method, str(w)], capture_output=True, text=True, env=env, timeout=600)
                if r.returncode != 0:
                    raise RuntimeError(f"batch run failed: {r.stderr.strip().splitlines()[-1:]}")
                m = json.loads(r.stdout.strip().splitlines()[-1])
                out[f"{method} workers={w}"] = m
                print(f"  {method:9s} workers={w}: {m['fps']:6.2f} frames/s overall ({m['seconds']:.1f} s incl. pool "
                      f"start-up), {m['steady_fps']:6.2f} frames/s steady")
        results["batch_fps"] = out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _summary(entry: dict) -> dict:
    t, r = entry["times"], entry["ratio_to_rs_align"]
    s = {
        "ours_ms": t["exact"]["median_ms"], "anchor_ms": t["rs.align"]["median_ms"], "ratio": r["exact"],
        "ours_p95_ms": t["exact"]["p95_ms"], "anchor_p95_ms": t["rs.align"]["p95_ms"],
        "exact_identical": entry["exact_identical"],
        "w_matrix_splat": entry["w_matrix_splat"],
        "w_matrix_ms": t["w-matrix"]["median_ms"], "w_matrix_p95_ms": t["w-matrix"]["p95_ms"],
        "w_matrix_speedup": 1.0 / r["w-matrix"],
    }
    for k, key in (("exact 1 thread", "exact_1thread"), ("exact 2 threads", "exact_2threads")):
        s[f"{key}_ms"], s[f"{key}_ratio"] = t[k]["median_ms"], r[k]
    for k, key in (("w-matrix 1 thread", "w_matrix_1thread"), ("w-matrix 2 threads", "w_matrix_2threads"),
                   ("w-matrix point", "w_matrix_point"), ("w-matrix footprint", "w_matrix_footprint"),
                   ("w-matrix exact-z", "w_matrix_exact_z")):
        s[f"{key}_ms"], s[f"{key}_speedup"] = t[k]["median_ms"], 1.0 / r[k]
    s["coverage"] = entry["coverage"]
    return s


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=60)
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--quick", action="store_true", help="no accuracy tables, PNG costs or batch throughput")
    a = ap.parse_args()
    results: dict = {}
    for make in (d435_frame, room_frame):
        item = make()
        if item is not None:
            time_frame(*item, a.reps, results)
    if not a.quick:
        room_errors(results)
        room_errors(results, noise=True)
        png_costs(results)
        batch_throughput(a.frames, results)
    first = results.get("D435 recording") or results["synthetic D415 room"]
    summary = {"frame": "D435 recording" if "D435 recording" in results else "synthetic D415 room", **_summary(first)}
    if "D435 recording" in results:
        summary["synthetic"] = _summary(results["synthetic D415 room"])
    summary["exact_identical"] = all(results[k]["exact_identical"] for k in ("D435 recording", "synthetic D415 room")
                                     if k in results)
    summary["load_average"] = os.getloadavg()[0]
    for k in ("png_ms", "batch_fps", "room_errors", "room_errors_noisy"):
        if k in results:
            summary[k] = results[k]
    emit("align", summary)


if __name__ == "__main__":
    main()

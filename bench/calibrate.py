"""Benchmark: calibrate a D415 (3 cameras x 12 images) against a bare OpenCV script, same images, same run.

The images are the synthetic D415 board views of ``fixtures/boards.py`` (exact truth), written to
a temporary folder as PNGs. Both sides start from the files:

* ours: ``directfusion.calib.calibrate`` (parallel detection, per-camera solves, distortion-term
  selection, the joint solve and the covariance), ``--workers`` threads for detection;
* OpenCV: ``findChessboardCorners`` + ``cornerSubPix`` (11, 11) per image as OpenCV's tutorial does,
  then ``calibrateCamera`` x3 and ``stereoCalibrate`` (``CALIB_FIX_INTRINSIC``) x2 (left-right,
  left-rgb), one thread, as a plain script would; and the same script with a (5, 5) window
  (fairer to OpenCV on these 12 mm squares, whose spacing the tutorial window overlaps).

Each side runs ``--repeat`` times (best time kept). The table also shows each side's errors
against the truth. The last line is one JSON object.

    .venv/bin/python bench/calibrate.py [--repeat 3] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np


def opencv_script(folders: dict[str, Path], pattern: tuple[int, int], square: float, win: int = 11):
    """What a plain OpenCV calibration script does (the paper's approach)."""
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)
    obj = np.zeros((pattern[0] * pattern[1], 3), np.float32)
    obj[:, :2] = np.mgrid[0 : pattern[0], 0 : pattern[1]].T.reshape(-1, 2) * square
    corners: dict[str, dict[str, np.ndarray]] = {}
    size = None
    for cam, folder in folders.items():
        corners[cam] = {}
        for p in sorted(folder.glob("*.png")):
            g = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            size = g.shape[::-1]
            ok, c = cv2.findChessboardCorners(g, pattern, None)
            if ok:
                corners[cam][p.stem] = cv2.cornerSubPix(g, c, (win, win), (-1, -1), crit)
    K, D = {}, {}
    for cam, cs in corners.items():
        keys = sorted(cs)
        _, K[cam], D[cam], _, _ = cv2.calibrateCamera([obj] * len(keys), [cs[k] for k in keys], size, None, None)
    ext = {}
    for cam in list(folders)[1:]:
        keys = sorted(set(corners["left"]) & set(corners[cam]))
        r = cv2.stereoCalibrate([obj] * len(keys), [corners["left"][k] for k in keys], [corners[cam][k] for k in keys],
                                K["left"], D["left"], K[cam], D[cam], size, flags=cv2.CALIB_FIX_INTRINSIC)
        ext[cam] = (r[5], r[6].ravel())  # T_cam_left
    return K, ext, {c: len(v) for c, v in corners.items()}


def _errors(K: dict[str, np.ndarray], T_cam_left: dict[str, tuple[np.ndarray, np.ndarray]], truth) -> dict[str, float]:
    from directfusion.geometry import inv_T, so3_log

    out = {"fx_err_pct_max": 0.0, "baseline_err_mm_max": 0.0, "rot_err_deg_max": 0.0}
    for cam, k in K.items():
        t = truth.intrinsics(cam)
        out["fx_err_pct_max"] = max(out["fx_err_pct_max"], abs(k[0, 0] / t.fx - 1) * 100, abs(k[1, 1] / t.fy - 1) * 100)
    for cam, (R, t) in T_cam_left.items():
        T_true = inv_T(truth.T_ref_cam[cam])
        out["baseline_err_mm_max"] = max(out["baseline_err_mm_max"], abs(np.linalg.norm(t) - np.linalg.norm(T_true[:3, 3])) * 1000)
        out["rot_err_deg_max"] = max(out["rot_err_deg_max"], float(np.degrees(np.linalg.norm(so3_log(R @ T_true[:3, :3].T)))))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    logging.disable(logging.WARNING)
    from directfusion.calib import CalibrateConfig, DetectionConfig, calibrate
    from directfusion.fixtures.boards import render_board_views, write_board_folders
    from directfusion.geometry import inv_T

    views = render_board_views(seed=args.seed)
    board = views.board
    with tempfile.TemporaryDirectory(prefix="bench-calibrate-") as tmp:
        folders = write_board_folders(Path(tmp) / "boards", views)
        cfg = CalibrateConfig(board=board.spec, detection=DetectionConfig(workers=args.workers))
        calibrate(folders, config=cfg)  # warm-up: imports, caches
        ours_t, cv_t, cv5_t = [], [], []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            res = calibrate(folders, config=cfg)
            ours_t.append(time.perf_counter() - t0)
            cv2.setNumThreads(1)
            t0 = time.perf_counter()
            K_cv, ext_cv, found_cv = opencv_script(folders, board.pattern_size, board.square)
            cv_t.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            K_cv5, ext_cv5, found_cv5 = opencv_script(folders, board.pattern_size, board.square, win=5)
            cv5_t.append(time.perf_counter() - t0)
            cv2.setNumThreads(-1)
    K_ours = {c: cr.intrinsics.K for c, cr in res.cameras.items()}
    ext_ours = {c: (inv_T(ex.T_ref_cam)[:3, :3], inv_T(ex.T_ref_cam)[:3, 3]) for c, ex in res.extrinsics.items()}
    e_ours, e_cv = _errors(K_ours, ext_ours, views.rig), _errors(K_cv, ext_cv, views.rig)
    e_cv5 = _errors(K_cv5, ext_cv5, views.rig)
    ours, cv, cv5 = min(ours_t), min(cv_t), min(cv5_t)
    tm = res.timings
    rows = [
        ("images", "3 x 12", "3 x 12", "3 x 12"),
        ("boards found", " ".join(str(len(cr.keys)) for cr in res.cameras.values()), " ".join(str(v) for v in found_cv.values()),
         " ".join(str(v) for v in found_cv5.values())),
        ("detect + solve, s (best of %d)" % args.repeat, f"{ours:.3f}", f"{cv:.3f}", f"{cv5:.3f}"),
        ("  detection s", f"{tm['detect_s']:.3f}", "-", "-"),
        ("  per-camera solves s", f"{tm['alone_s']:.3f}", "-", "-"),
        ("  joint solve + covariance s", f"{tm['joint_s']:.3f}", "-", "-"),
        ("max |fx, fy error| %", f"{e_ours['fx_err_pct_max']:.4f}", f"{e_cv['fx_err_pct_max']:.4f}", f"{e_cv5['fx_err_pct_max']:.4f}"),
        ("max baseline error mm", f"{e_ours['baseline_err_mm_max']:.4f}", f"{e_cv['baseline_err_mm_max']:.4f}", f"{e_cv5['baseline_err_mm_max']:.4f}"),
        ("max rotation error deg", f"{e_ours['rot_err_deg_max']:.4f}", f"{e_cv['rot_err_deg_max']:.4f}", f"{e_cv5['rot_err_deg_max']:.4f}"),
        ("uncertainty reported", "yes", "no", "no"),
    ]
    w0 = max(len(r[0]) for r in rows)
    print(f"{'':{w0}}  {'directfusion':>14}  {'OpenCV (11,11)':>14}  {'OpenCV (5,5)':>14}")
    for a, b, c, d in rows:
        print(f"{a:{w0}}  {b:>14}  {c:>14}  {d:>14}")
    print(json.dumps({
        "ours_s": round(ours, 4), "opencv_s": round(cv, 4), "ratio": round(ours / cv, 3), "opencv_win5_s": round(cv5, 4),
        "opencv_win5_fx_err_pct_max": round(e_cv5["fx_err_pct_max"], 5), "opencv_win5_rot_err_deg_max": round(e_cv5["rot_err_deg_max"], 5),
        "ours_detect_s": round(tm["detect_s"], 4), "ours_solve_s": round(tm["alone_s"] + tm["joint_s"], 4),
        "target_s": 3.0, "workers": args.workers,
        "ours_fx_err_pct_max": round(e_ours["fx_err_pct_max"], 5), "opencv_fx_err_pct_max": round(e_cv["fx_err_pct_max"], 5),
        "ours_rot_err_deg_max": round(e_ours["rot_err_deg_max"], 5), "opencv_rot_err_deg_max": round(e_cv["rot_err_deg_max"], 5),
        "ours_baseline_err_mm_max": round(e_ours["baseline_err_mm_max"], 5), "opencv_baseline_err_mm_max": round(e_cv["baseline_err_mm_max"], 5),
    }))


if __name__ == "__main__":
    main()

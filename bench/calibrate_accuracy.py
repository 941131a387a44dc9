"""Accuracy figures of issue 3 (criteria 1-3), measured; a table, then one JSON line.

1. OpenCV's stereo sample (9x6, 25 mm assumed for both sides): ``--mode opencv`` against
   ``cv2.calibrateCamera`` / ``cv2.stereoCalibrate`` on the same detections (and the joint mode too).
2. The D435i set (7x10, 25 mm): fx, fy against the author's 611.107 / 611.266.
3. The synthetic D415 (``fixtures/boards.py``), 12 views, 0.2 px corner noise per coordinate, over
   ``--draws`` noise draws on each of 3 pose sets: pass rates and the spread of error / reported std.

    .venv/bin/python bench/calibrate_accuracy.py [--data ../shared/data] [--draws 10]
"""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

import cv2
import numpy as np

from results import emit  # bench/results.py: RESULTS.md and the JSON line


def opencv_sample(data: Path) -> dict:
    from directfusion.calib import CalibrateConfig, SolverConfig, calibrate
    from directfusion.geometry import inv_T, so3_log

    d = data / "opencv_stereo_chessboard"
    src = {"left": f"{d}/left*.jpg", "right": f"{d}/right*.jpg"}
    out = {}
    for mode in ("opencv", "joint"):
        res = calibrate(src, config=CalibrateConfig(board="9x6@0.025", solver=SolverConfig(mode=mode)))
        obj = res.board.object_points().astype(np.float32)
        cv = {}
        row = {}
        for c, cr in res.cameras.items():
            rms, K, D, _, _ = cv2.calibrateCamera([obj] * len(cr.keys), [cr.corners[k].astype(np.float32) for k in cr.keys], cr.size, None, None)
            cv[c] = (K, D)
            k = cr.intrinsics
            row[f"{c}_rms_diff_px"] = cr.rms_px - rms
            row[f"{c}_K_diff_pct_max"] = 100 * max(abs(k.fx / K[0, 0] - 1), abs(k.fy / K[1, 1] - 1), abs(k.cx / K[0, 2] - 1), abs(k.cy / K[1, 2] - 1))
        L, R = res.cameras["left"], res.cameras["right"]
        keys = [k for k in L.keys if k in R.keys]
        st = cv2.stereoCalibrate([obj] * len(keys), [L.corners[k].astype(np.float32) for k in keys], [R.corners[k].astype(np.float32) for k in keys],
                                 cv["left"][0], cv["left"][1], cv["right"][0], cv["right"][1], L.size, flags=cv2.CALIB_FIX_INTRINSIC)
        T = inv_T(res.extrinsics["right"].T_ref_cam)
        row["stereo_t_diff_mm"] = 1000 * float(np.linalg.norm(T[:3, 3] - st[6].ravel()))
        row["stereo_rot_diff_deg"] = float(np.degrees(np.linalg.norm(so3_log(st[5].T @ T[:3, :3]))))
        row["views"] = [len(L.keys), len(R.keys)]
        out[mode] = row
    return out


def d435i(data: Path) -> dict:
    from directfusion.calib import calibrate

    res = calibrate({"rgb": data / "realsense_d435i_checkerboard" / "checker_images"}, board="checkerboard-7x10-25mm")
    cr = res.cameras["rgb"]
    k = cr.intrinsics
    return {"views": len(cr.keys), "rms_px": cr.rms_px, "fx": k.fx, "fy": k.fy, "fx_std": cr.std["fx"], "fy_std": cr.std["fy"],
            "fx_err_pct": 100 * (k.fx / 611.107 - 1), "fy_err_pct": 100 * (k.fy / 611.266 - 1), "fixed": cr.fixed}


def synthetic(draws: int) -> dict:
    from directfusion.calib import calibrate_observations
    from directfusion.fixtures.boards import render_board_views
    from directfusion.geometry import so3_log

    rows, z = [], []
    for pose_seed in (0, 1, 2):
        v = render_board_views(render=False, seed=pose_seed)
        for d in range(draws):
            c = v.noisy_corners(0.2, 1000 + d)
            res = calibrate_observations({n: ((640, 480), {s: c[n][i] for i, s in enumerate(v.stems)}) for n in v.rig.cameras}, v.board)
            f = max(max(abs(cr.intrinsics.fx / v.rig.intrinsics(n).fx - 1), abs(cr.intrinsics.fy / v.rig.intrinsics(n).fy - 1)) for n, cr in res.cameras.items())
            b = max(abs(np.linalg.norm(ex.T_ref_cam[:3, 3]) - np.linalg.norm(v.rig.T_ref_cam[n][:3, 3])) for n, ex in res.extrinsics.items())
            r = max(np.degrees(np.linalg.norm(so3_log(ex.T_ref_cam[:3, :3] @ v.rig.T_ref_cam[n][:3, :3].T))) for n, ex in res.extrinsics.items())
            rows.append((100 * f, 1000 * b, r))
            for n, cr in res.cameras.items():
                t = v.rig.intrinsics(n)
                z += [(getattr(cr.intrinsics, p) - getattr(t, p)) / cr.std[p] for p in ("fx", "fy", "cx", "cy")]
            for n, ex in res.extrinsics.items():
                T = v.rig.T_ref_cam[n]
                z += list((ex.T_ref_cam[:3, 3] - T[:3, 3]) / ex.std_translation_m)
                z += list(np.degrees(so3_log(ex.T_ref_cam[:3, :3] @ T[:3, :3].T)) / ex.std_rotation_deg)
    A, Z = np.array(rows), np.array(z)
    return {"draws": len(A), "focal_err_pct_max_median": float(np.median(A[:, 0])), "focal_err_pct_max_worst": float(A[:, 0].max()),
            "baseline_err_mm_worst": float(A[:, 1].max()), "rotation_err_deg_max_median": float(np.median(A[:, 2])),
            "rotation_err_deg_worst": float(A[:, 2].max()),
            "pass_rate": float(np.mean((A[:, 0] < 0.1) & (A[:, 1] < 0.2) & (A[:, 2] < 0.05))),
            "z_rms": float(np.sqrt(np.mean(Z**2))), "z_abs_gt_3_fraction": float(np.mean(np.abs(Z) > 3)), "z_count": int(Z.size)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("DIRECTFUSION_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")))
    ap.add_argument("--draws", type=int, default=10)
    args = ap.parse_args()
    logging.disable(logging.WARNING)
    c1 = opencv_sample(args.data)
    c2 = d435i(args.data)
    c3 = synthetic(args.draws)
    print("criterion 1 (OpenCV stereo sample, same detections)")
    for mode, row in c1.items():
        print(f"  {mode:7s} " + "  ".join(f"{k} {v:.5f}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()))
    print("criterion 2 (D435i, author's fx 611.107 fy 611.266)")
    print(f"  fx {c2['fx']:.3f} ± {c2['fx_std']:.2f} ({c2['fx_err_pct']:+.3f}%)  fy {c2['fy']:.3f} ± {c2['fy_std']:.2f} "
          f"({c2['fy_err_pct']:+.3f}%)  RMS {c2['rms_px']:.3f} px  views {c2['views']}  fixed {' '.join(c2['fixed'])}")
    print(f"criterion 3 (synthetic D415, 0.2 px corner noise, {c3['draws']} calibrations)")
    print("  " + "  ".join(f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}" for k, v in c3.items()))
    emit("calibrate_accuracy", {"criterion1": c1, "criterion2": c2, "criterion3": c3}, default=float)


if __name__ == "__main__":
    main()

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

``--recording``: instead, a rendered board recording (``--frames`` 120 = 4 s at 30 fps; infrared 1,
infrared 2 and colour written through ``rs.software_device``; the board moving through 16 poses,
some frames motion-blurred, some partly out of view). Ours: ``calibrate --recording``'s work
(opening and playback, the board detected in every frame, view selection, the solve); the anchor,
in the same run: the same opening and playback and OpenCV's ``findChessboardCorners`` +
``cornerSubPix`` ((5, 5) window) on every frame. Beside it, not timed: OpenCV's ``calibrateCamera`` given every
frame it found the board in (and ``stereoCalibrate`` on them), the accuracy the issue compares with,
its RMS and worst view, and the same without the frames the fixture blurred.
``ratio`` is the CPU-time ratio (``time.process_time``; wall times are reported beside it).

    .venv/bin/python bench/calibrate.py [--repeat 3] [--workers 2]
    .venv/bin/python bench/calibrate.py --recording [--frames 120]
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from results import emit  # bench/results.py: RESULTS.md and the JSON line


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

    out = {"fx_err_pct_max": 0.0, "baseline_err_mm_max": 0.0, "rot_err_deg_max": 0.0, "baseline_err_mm": {},
           "translation_err_mm": {}}
    for cam, k in K.items():
        t = truth.intrinsics(cam)
        out["fx_err_pct_max"] = max(out["fx_err_pct_max"], abs(k[0, 0] / t.fx - 1) * 100, abs(k[1, 1] / t.fy - 1) * 100)
    for cam, (R, t) in T_cam_left.items():
        T_true = inv_T(truth.T_ref_cam[cam])
        out["baseline_err_mm"][cam] = abs(np.linalg.norm(t) - np.linalg.norm(T_true[:3, 3])) * 1000
        out["translation_err_mm"][cam] = float(np.linalg.norm(t - T_true[:3, 3]) * 1000)
        out["baseline_err_mm_max"] = max(out["baseline_err_mm_max"], out["baseline_err_mm"][cam])
        out["rot_err_deg_max"] = max(out["rot_err_deg_max"], float(np.degrees(np.linalg.norm(so3_log(R @ T_true[:3, :3].T)))))
    return out


def opencv_detect_recording(path: Path, pattern: tuple[int, int]
                            ) -> tuple[dict[str, dict[int, np.ndarray]], dict[str, tuple[int, int]]]:
    """The anchor: play the recording's infrared and colour streams and run OpenCV's detector +
    ``cornerSubPix`` on every frame (one thread), as a script looping over the frames would. The
    (5, 5) window: the tutorial's (11, 11) overlaps the neighbouring corners of these 12 mm squares
    and leaves 2.5 px RMS residuals (the folder bench above shows both).
    Returns per camera the corners by frame number, and its image size."""
    from directfusion.calib.recording import STREAM_CAMERAS
    from directfusion.io.realsense import RealSenseCapture

    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)
    cap = RealSenseCapture(path, rgbd=False)
    found: dict[str, dict[int, np.ndarray]] = {c: {} for c in STREAM_CAMERAS.values()}
    sizes: dict[str, tuple[int, int]] = {}
    try:
        for sf in cap.stream_frames([s for s in STREAM_CAMERAS if s in cap.streams], decode=True):
            g = cv2.cvtColor(sf.image, cv2.COLOR_RGB2GRAY) if sf.image.ndim == 3 else sf.image
            sizes[STREAM_CAMERAS[sf.stream]] = g.shape[::-1]
            ok, c = cv2.findChessboardCorners(g, pattern, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
            if ok:
                found[STREAM_CAMERAS[sf.stream]][sf.frame_number] = cv2.cornerSubPix(g, c, (5, 5), (-1, -1), crit)
    finally:
        cap.close()
    return found, sizes


def opencv_calibrate_all(found: dict[str, dict[int, np.ndarray]], sizes: dict[str, tuple[int, int]], pattern: tuple[int, int],
                         square: float, leave_out: frozenset[int] = frozenset()):
    """The accuracy reference of the issue: ``calibrateCamera`` given every frame OpenCV found the
    board in (no selection: blurred and repeated frames included) but ``leave_out``, then
    ``stereoCalibrate`` (``CALIB_FIX_INTRINSIC``) of each camera against ``left`` on every frame
    both found. Returns K, ``T_cam_left`` (R, t) and per camera (RMS px, worst view's RMS px)."""
    obj = np.zeros((pattern[0] * pattern[1], 3), np.float32)
    obj[:, :2] = np.mgrid[0 : pattern[0], 0 : pattern[1]].T.reshape(-1, 2) * square
    K, D, rms = {}, {}, {}
    use = {cam: {k: v for k, v in cs.items() if k not in leave_out} for cam, cs in found.items()}
    for cam, cs in use.items():
        keys = sorted(cs)
        r = cv2.calibrateCameraExtended([obj] * len(keys), [cs[k] for k in keys], sizes[cam], None, None)
        K[cam], D[cam] = r[1], r[2]
        rms[cam] = (float(r[0]), float(np.max(r[7])))
    ext = {}
    for cam in [c for c in use if c != "left"]:
        keys = sorted(set(use["left"]) & set(use[cam]))
        r = cv2.stereoCalibrate([obj] * len(keys), [use["left"][k] for k in keys], [use[cam][k] for k in keys],
                                K["left"], D["left"], K[cam], D[cam], sizes[cam], flags=cv2.CALIB_FIX_INTRINSIC)
        ext[cam] = (r[5], r[6].ravel())  # T_cam_left
    return K, ext, rms


def bench_recording(args) -> None:
    from directfusion.calib import CalibrateConfig, Calibrator
    from directfusion.calib.detect import DetectionConfig
    from directfusion.calib.recording import open_board_recording
    from directfusion.calib.selection import SelectionConfig
    from directfusion.fixtures.boards import board_motion
    from directfusion.fixtures.realsense import write_board_recording
    from directfusion.geometry import rotation_angle_deg

    t0 = time.perf_counter()
    motion = board_motion(frames=args.frames, seed=args.seed)
    board, truth = motion.board, motion.rig
    with tempfile.TemporaryDirectory(prefix="bench-calibrate-rec-") as tmp:
        path = write_board_recording(Path(tmp) / "board.db3", motion)
        render_s = time.perf_counter() - t0
        cfg = CalibrateConfig(board=board.spec, detection=DetectionConfig(detector="classic", workers=args.workers))
        ours_cpu, ours_wall, cv_cpu, cv_wall = [], [], [], []
        for _ in range(args.repeat):
            c0, w0 = time.process_time(), time.perf_counter()
            rec = open_board_recording(path)  # the index pass: inside both sides' clocks
            try:
                res = Calibrator(cfg, board).run_recording(rec, SelectionConfig(views=args.views))
                detections = rec.detections
            finally:
                rec.close()
            ours_cpu.append(time.process_time() - c0)
            ours_wall.append(time.perf_counter() - w0)
            cv2.setNumThreads(1)
            c0, w0 = time.process_time(), time.perf_counter()
            found_cv, size_cv = opencv_detect_recording(path, board.pattern_size)
            cv_cpu.append(time.process_time() - c0)
            cv_wall.append(time.perf_counter() - w0)
            cv2.setNumThreads(-1)
    t0 = time.perf_counter()
    K_cv, ext_cv, rms_cv = opencv_calibrate_all(found_cv, size_cv, board.pattern_size, board.square)
    cv_calib_s = time.perf_counter() - t0
    e_cv = _errors(K_cv, ext_cv, truth)
    # the same without the frames the fixture blurred (known from the truth, not a selection)
    K_sh, ext_sh, rms_sh = opencv_calibrate_all(found_cv, size_cv, board.pattern_size, board.square,
                                                frozenset(int(f) for f in np.flatnonzero(motion.blurred)))
    e_sh = _errors(K_sh, ext_sh, truth)
    err = {"focal_pct": 0.0, "rot_deg": 0.0}
    for c in res.rig.cameras:
        a, t = res.rig.intrinsics(c), truth.intrinsics(c)
        err["focal_pct"] = max(err["focal_pct"], abs(a.fx / t.fx - 1) * 100, abs(a.fy / t.fy - 1) * 100)
    for c in ("right", "rgb"):
        Ta, Tb = res.rig.T("left", c), truth.T("left", c)
        err[f"{c}_translation_mm"] = float(np.linalg.norm(Ta[:3, 3] - Tb[:3, 3]) * 1000)
        err[f"{c}_baseline_mm"] = float(abs(np.linalg.norm(Ta[:3, 3]) - np.linalg.norm(Tb[:3, 3])) * 1000)
        err["rot_deg"] = max(err["rot_deg"], float(rotation_angle_deg(Ta[:3, :3] @ Tb[:3, :3].T)))
    sel = res.recording["selection"]
    tm = res.timings
    ours_c, cv_c, ours_w, cv_w = min(ours_cpu), min(cv_cpu), min(ours_wall), min(cv_wall)
    rows = [
        ("frames (left, right, rgb)", " ".join(str(v) for v in res.recording["frames"].values()), "same"),
        ("boards found", " ".join(str(sum(d.corners is not None for d in v)) for v in detections.values()),
         " ".join(str(len(v)) for v in found_cv.values())),
        ("views chosen per camera", " ".join(str(len(cr.keys)) for cr in res.cameras.values()), "-"),
        ("CPU s (best of %d)" % args.repeat, f"{ours_c:.3f}", f"{cv_c:.3f}"),
        ("wall s", f"{ours_w:.3f}", f"{cv_w:.3f}"),
        ("  playback + detection s (wall)", f"{tm['detect_s']:.3f}", "-"),
        ("  selection s", f"{tm['select_s']:.3f}", "-"),
        ("  solves s", f"{tm['alone_s'] + tm['joint_s']:.3f}", "-"),
        ("max |fx, fy error| %", f"{err['focal_pct']:.4f}", f"{e_cv['fx_err_pct_max']:.4f}"),
        ("left-right baseline error mm", f"{err['right_baseline_mm']:.4f}", f"{e_cv['baseline_err_mm'].get('right', float('nan')):.4f}"),
        ("rgb translation error mm", f"{err['rgb_translation_mm']:.4f}", f"{e_cv['translation_err_mm'].get('rgb', float('nan')):.4f}"),
        ("max rotation error deg", f"{err['rot_deg']:.4f}", f"{e_cv['rot_err_deg_max']:.4f}"),
        ("OpenCV RMS px / worst view px (left right rgb)", "-",
         " ".join(f"{a:.2f}/{b:.1f}" for a, b in rms_cv.values())),
        ("OpenCV without the blurred frames: max |fx, fy error| %", "-", f"{e_sh['fx_err_pct_max']:.4f}"),
        ("  baseline / rgb translation error mm", "-",
         f"{e_sh['baseline_err_mm'].get('right', float('nan')):.4f} / {e_sh['translation_err_mm'].get('rgb', float('nan')):.4f}"),
        ("  max rotation error deg", "-", f"{e_sh['rot_err_deg_max']:.4f}"),
    ]
    w0 = max(len(r[0]) for r in rows)
    print(f"recording: {args.frames} frames rendered and written in {render_s:.1f} s")
    print(f"{'':{w0}}  {'calibrate --recording':>22}  {'OpenCV, every frame':>26}")
    print(f"(OpenCV's errors: calibrateCamera + stereoCalibrate on every frame it found the board in, "
          f"{cv_calib_s:.1f} s, not in its time)")
    for a, b, c in rows:
        print(f"{a:{w0}}  {b:>22}  {c:>26}")
    emit("calibrate_recording", {
        "ours_ms": round(ours_c * 1000, 1), "anchor_ms": round(cv_c * 1000, 1), "ratio": round(ours_c / cv_c, 3),
        "ours_wall_ms": round(ours_w * 1000, 1), "anchor_wall_ms": round(cv_w * 1000, 1), "wall_ratio": round(ours_w / cv_w, 3),
        "target_ratio": 1.5, "frames": args.frames, "views": [len(cr.keys) for cr in res.cameras.values()],
        "focal_err_pct_max": round(err["focal_pct"], 5), "baseline_err_mm": round(err["right_baseline_mm"], 5),
        "rgb_translation_err_mm": round(err["rgb_translation_mm"], 5), "rot_err_deg_max": round(err["rot_deg"], 5),
        "opencv_all_frames_focal_err_pct_max": round(e_cv["fx_err_pct_max"], 5),
        "opencv_all_frames_baseline_err_mm": round(e_cv["baseline_err_mm"].get("right", float("nan")), 5),
        "opencv_all_frames_rgb_translation_err_mm": round(e_cv["translation_err_mm"].get("rgb", float("nan")), 5),
        "opencv_all_frames_rot_err_deg_max": round(e_cv["rot_err_deg_max"], 5),
        "opencv_all_frames_rms_px": {c: round(v[0], 4) for c, v in rms_cv.items()},
        "opencv_all_frames_worst_view_px": {c: round(v[1], 3) for c, v in rms_cv.items()},
        "opencv_sharp_frames_focal_err_pct_max": round(e_sh["fx_err_pct_max"], 5),
        "opencv_sharp_frames_rot_err_deg_max": round(e_sh["rot_err_deg_max"], 5),
        "workers": args.workers,
    })


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--recording", action="store_true", help="benchmark calibrate --recording on a rendered board recording")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--views", type=int, default=12)
    args = ap.parse_args()
    logging.disable(logging.WARNING)
    if args.recording:
        return bench_recording(args)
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
    emit("calibrate", {
        "ours_s": round(ours, 4), "opencv_s": round(cv, 4), "ratio": round(ours / cv, 3), "opencv_win5_s": round(cv5, 4),
        "opencv_win5_fx_err_pct_max": round(e_cv5["fx_err_pct_max"], 5), "opencv_win5_rot_err_deg_max": round(e_cv5["rot_err_deg_max"], 5),
        "ours_detect_s": round(tm["detect_s"], 4), "ours_solve_s": round(tm["alone_s"] + tm["joint_s"], 4),
        "target_s": 3.0, "workers": args.workers,
        "ours_fx_err_pct_max": round(e_ours["fx_err_pct_max"], 5), "opencv_fx_err_pct_max": round(e_cv["fx_err_pct_max"], 5),
        "ours_rot_err_deg_max": round(e_ours["rot_err_deg_max"], 5), "opencv_rot_err_deg_max": round(e_cv["rot_err_deg_max"], 5),
        "ours_baseline_err_mm_max": round(e_ours["baseline_err_mm_max"], 5), "opencv_baseline_err_mm_max": round(e_cv["baseline_err_mm_max"], 5),
    })


if __name__ == "__main__":
    main()

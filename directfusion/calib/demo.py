"""The calibration step of ``directfusion demo``: synthetic D415 board images -> calibrated rig.

:func:`calibrate_synthetic_d415` renders the synthetic D415's checkerboard views
(:mod:`directfusion.fixtures.boards`: the ``d415-paper`` K and extrinsics, distorted RGB camera),
writes them as ``<out>/boards/{left,right,rgb}/viewNN.png``, calibrates them exactly as
``directfusion calibrate`` would, and writes ``<out>/rig.yaml`` and ``<out>/calibration_report/``.
The rest of the demo then uses ``<out>/rig.yaml`` (or ``result.rig``). :func:`errors_against_truth`
gives the figures to print.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from directfusion.calib.pipeline import CalibrateConfig, CalibrationResult, calibrate
from directfusion.calib.report import write_report
from directfusion.geometry import so3_log
from directfusion.io.atomic import atomic_write_text, prepare_output_dir
from directfusion.io.runconfig import write_config
from directfusion.rig import Rig

__all__ = ["calibrate_synthetic_d415", "errors_against_truth"]


def calibrate_synthetic_d415(out: str | Path, seed: int = 0, n_views: int = 12, noise: float = 1.5, blur: float = 0.5,
                             config: CalibrateConfig | None = None, report: bool = True) -> CalibrationResult:
    """Render, calibrate and save; returns the :class:`CalibrationResult` (``.rig`` is the rig)."""
    from directfusion.fixtures.boards import render_board_views, write_board_folders

    root = prepare_output_dir(out)
    views = render_board_views(n_views=n_views, seed=seed, noise=noise, blur=blur)
    folders = write_board_folders(root / "boards", views)
    config = config or CalibrateConfig(board=views.board.spec, name="synthetic D415, calibrated by directfusion demo")
    result = calibrate(folders, board=views.board, config=config)
    result.truth = views.rig  # type: ignore[attr-defined]
    atomic_write_text(root / "rig.yaml", result.rig.to_yaml())
    if report:
        rep = write_report(result, root / "calibration_report")
        write_config(rep, "demo calibrate", config, arguments={"seed": seed, "n_views": n_views, "noise": noise, "blur": blur})
    return result


def errors_against_truth(result: CalibrationResult, truth: Rig) -> dict[str, Any]:
    """Largest errors of a calibrated rig against the true one (focal %, principal point px,
    baseline mm, rotation °), plus the largest reported standard deviations for scale."""
    fx = max(max(abs(cr.intrinsics.fx / truth.intrinsics(n).fx - 1), abs(cr.intrinsics.fy / truth.intrinsics(n).fy - 1))
             for n, cr in result.cameras.items())
    pp = max(max(abs(cr.intrinsics.cx - truth.intrinsics(n).cx), abs(cr.intrinsics.cy - truth.intrinsics(n).cy))
             for n, cr in result.cameras.items())
    base = rot = 0.0
    for n, ex in result.extrinsics.items():
        T = truth.T_ref_cam[n]
        base = max(base, abs(np.linalg.norm(ex.T_ref_cam[:3, 3]) - np.linalg.norm(T[:3, 3])))
        rot = max(rot, float(np.degrees(np.linalg.norm(so3_log(ex.T_ref_cam[:3, :3] @ T[:3, :3].T)))))
    return {"focal_error_pct": 100 * fx, "principal_point_error_px": pp, "baseline_error_mm": 1000 * base,
            "rotation_error_deg": rot, "rms_px": result.rms_px}

"""Cross-check with mrcal: run ``mrcal-calibrate-cameras`` on our detections, read its models back.

The detections of the views our final solve used are written as a corners cache
(``# filename x y level`` vnlog, mrgingham's format) for files named
``cam<i>/frame<NNNN>.png`` (``NNNN`` the same number for the same pairing key in every camera), so
mrcal pairs views as we do. mrcal solves ``LENSMODEL_OPENCV5`` (our model) from its own seed,
with its own outlier rejection and regularisation; the result is reported beside ours (intrinsics,
extrinsics relative to the reference camera, RMS per corner as ours). mrcal fits one lens model for
every camera and keeps tangential terms our model selection may have dropped, so principal points
can differ by about their uncertainty. Both use the pixel-centre convention of
CONVENTIONS.md, so the numbers compare directly.
"""

from __future__ import annotations

import ast
import logging
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from directfusion.errors import CalibrationError, DependencyError
from directfusion.geometry import inv_T, make_T, so3_exp, so3_log

if TYPE_CHECKING:  # pragma: no cover
    from directfusion.calib.board import Board
    from directfusion.calib.observations import CameraObservations
    from directfusion.calib.pipeline import CalibrationResult

log = logging.getLogger(__name__)

__all__ = ["MRCAL_TOOL", "mrcal_available", "cross_check", "read_cameramodel"]

MRCAL_TOOL = "mrcal-calibrate-cameras"


def mrcal_available() -> str | None:
    """Path of ``mrcal-calibrate-cameras`` when installed."""
    return shutil.which(MRCAL_TOOL)


def read_cameramodel(path: str | Path) -> dict[str, Any]:
    """Parse a mrcal ``.cameramodel`` (a Python literal with ``#`` comments)."""
    text = Path(path).read_text(encoding="utf-8")
    lines = [ln for ln in text.splitlines() if not ln.lstrip().startswith("#")]
    return ast.literal_eval("\n".join(lines))


def cross_check(result: "CalibrationResult", observations: Mapping[str, "CameraObservations"], board: "Board",
                timeout_s: float = 600.0) -> dict[str, Any]:
    """Run mrcal on the views ``result`` used and return its figures beside ours."""
    tool = mrcal_available()
    if tool is None:
        raise DependencyError(f"--backend mrcal: {MRCAL_TOOL} not found on PATH (Debian/Ubuntu: apt install mrcal)")
    cams = list(result.cameras)
    keys = sorted({k for c in cams for k in result.cameras[c].keys})
    number = {k: 1000 + i for i, k in enumerate(keys)}
    sizes = {tuple(result.cameras[c].size) for c in cams}
    with tempfile.TemporaryDirectory(prefix="directfusion-mrcal-") as tmp:
        root = Path(tmp)
        rows = ["# filename x y level"]
        for i, c in enumerate(cams):
            (root / f"cam{i}").mkdir()
            for k in result.cameras[c].keys:
                name = root / f"cam{i}" / f"frame{number[k]}.png"
                if len(sizes) > 1:  # mrcal reads each camera's image size from a file
                    src = observations[c].paths.get(k)
                    if src is None:
                        raise CalibrationError("--backend mrcal: cameras of different sizes need the image files")
                    os.symlink(Path(src).resolve(), name)
                for x, y in result.cameras[c].corners[k]:
                    rows.append(f"{name} {x:.6f} {y:.6f} 0")
        cache = root / "corners.vnl"
        cache.write_text("\n".join(rows) + "\n", encoding="ascii")
        focal = ",".join(f"{result.cameras[c].intrinsics.fx:.3f}" for c in cams)
        cmd = [tool, "--corners-cache", str(cache), "--lensmodel", "LENSMODEL_OPENCV5", "--focal", focal,
               "--object-spacing", repr(board.square), "--object-width-n", str(board.cols),
               "--object-height-n", str(board.rows), "--outdir", str(root)]
        if len(sizes) == 1:
            w, h = next(iter(sizes))
            cmd += ["--imagersize", str(w), str(h)]
        cmd += [str(root / f"cam{i}" / "frame*.png") for i in range(len(cams))]
        log.info("running %s", " ".join(cmd))
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise CalibrationError(f"--backend mrcal: {MRCAL_TOOL} did not finish within {timeout_s:.0f} s") from None
        if proc.returncode != 0:
            last = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
            raise CalibrationError(f"--backend mrcal: {MRCAL_TOOL} failed (exit {proc.returncode}): {last}")
        rms = re.findall(r"## RMS error: ([0-9.eE+-]+)", proc.stderr)
        outliers = re.findall(r"Noutliers: (\d+) out of (\d+)", proc.stdout + proc.stderr)
        models = {c: read_cameramodel(root / f"camera-{i}.cameramodel") for i, c in enumerate(cams)}
    out: dict[str, Any] = {
        "tool": tool,
        "command": " ".join(cmd[:1] + ["..."] + cmd[2:3]),
        "lensmodel": "LENSMODEL_OPENCV5",
        # mrcal's RMS is over residual coordinates; ours (rms_px) is per corner: x sqrt(2)
        "rms_px_per_coordinate": float(rms[-1]) if rms else None,
        "rms_px": float(rms[-1]) * np.sqrt(2.0) if rms else None,
        "outliers": [int(v) for v in outliers[-1]] if outliers else None,
        "cameras": {},
        "extrinsics": {},
    }
    rt_ref = np.asarray(models[cams[0]]["extrinsics"], dtype=np.float64)
    T_ref_mref = make_T(so3_exp(rt_ref[:3]), rt_ref[3:])  # mrcal's reference frame -> our reference camera
    for c in cams:
        m = models[c]
        intr = [float(v) for v in m["intrinsics"]]
        ours = result.cameras[c].intrinsics
        out["cameras"][c] = {
            "fx": intr[0], "fy": intr[1], "cx": intr[2], "cy": intr[3], "distortion": intr[4:9],
            "diff_vs_ours": {"fx": intr[0] - ours.fx, "fy": intr[1] - ours.fy, "cx": intr[2] - ours.cx, "cy": intr[3] - ours.cy},
        }
        if c != cams[0]:
            rt = np.asarray(m["extrinsics"], dtype=np.float64)
            T_c_mref = make_T(so3_exp(rt[:3]), rt[3:])
            T_ref_c = T_ref_mref @ inv_T(T_c_mref)
            ours_T = result.extrinsics[c].T_ref_cam
            d = inv_T(ours_T) @ T_ref_c
            out["extrinsics"][c] = {
                "T_ref_cam": T_ref_c.tolist(),
                "translation_m": T_ref_c[:3, 3].tolist(),
                "diff_translation_mm": float(np.linalg.norm(T_ref_c[:3, 3] - ours_T[:3, 3]) * 1000),
                "diff_rotation_deg": float(np.degrees(np.linalg.norm(so3_log(d[:3, :3])))),
            }
    return out

"""The calibration report: ``report.json``, a short ``report.md`` and PNG plots.

Plots (matplotlib, Agg): ``residuals_per_view.png`` (RMS of every view, per camera, rejected
views marked), ``residuals_<camera>.png`` (residual vectors over the image, magnified) and
``coverage_<camera>.png`` (board outlines and corners over the image frame).
"""

from __future__ import annotations

import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from directfusion.calib.model import INTRINSIC_NAMES
from directfusion.config import to_plain
from directfusion.geometry import so3_log
from directfusion.io.atomic import atomic_write_bytes, atomic_write_text, prepare_output_dir

__all__ = ["report_dict", "write_report"]


def _f(v: float, nd: int = 4) -> float | None:
    v = float(v)
    return round(v, nd) if math.isfinite(v) else None


def report_dict(result) -> dict[str, Any]:
    """Everything the report shows, as plain JSON-able data."""
    ref = result.reference
    cams = {}
    for n, cr in result.cameras.items():
        k = cr.intrinsics
        cams[n] = {
            "size": list(cr.size),
            "intrinsics": k.to_dict(),
            "std": {p: _f(cr.std[p], 8) for p in INTRINSIC_NAMES},
            "fixed": cr.fixed,
            "distortion_selection": cr.selection,
            "rms_px": _f(cr.rms_px, 5),
            "images": cr.images or len(cr.keys),
            "views_used": len(cr.keys),
            "view_rms_px": {key: _f(v, 4) for key, v in cr.view_rms.items()},
            "coverage": _f(cr.coverage, 4),
            "k_init": cr.init,
            "alone": cr.alone,
        }
    ext = {}
    for n, ex in result.extrinsics.items():
        T = ex.T_ref_cam
        ext[f"T_{ref}_{n}"] = {
            "matrix": T.tolist(),
            "translation_m": T[:3, 3].tolist(),
            "baseline_m": float(np.linalg.norm(T[:3, 3])),
            "rotation_deg": float(np.degrees(np.linalg.norm(so3_log(T[:3, :3])))),
            "rotation_vector_deg": np.degrees(so3_log(T[:3, :3])).tolist(),
            "std_rotation_deg": ex.std_rotation_deg.tolist(),
            "std_translation_m": ex.std_translation_m.tolist(),
            "from": ex.parent,
            "paired_views": ex.pairs,
            "pair_spread_deg": _f(ex.spread_deg, 5),
            "pair_spread_m": _f(ex.spread_m, 7),
        }
    dets = [
        {"camera": d.ref.camera, "key": d.ref.key, "path": str(d.ref.path), "found": d.ok, "method": d.method,
         "subpix_window": d.subpix_window, "problem": d.problem}
        for d in result.detections
    ]
    return {
        "schema": "directfusion.calibration-report/1",
        "board": {"spec": result.board.spec, "name": result.board.name, "cols": result.board.cols,
                  "rows": result.board.rows, "square_m": result.board.square},
        "reference": ref,
        "mode": result.config.solver.mode,
        "rms_px": _f(result.rms_px, 5),
        "cameras": cams,
        "extrinsics": ext,
        "rejections": [r.to_dict() for r in result.rejections],
        "warnings": list(result.warnings),
        "solver": to_plain(result.solver),
        "timings_s": {k: _f(v, 4) for k, v in result.timings.items()},
        "cross_check": result.cross_check,
        "recording": result.recording,
        "detections": dets,
        "rig": result.rig.to_dict(),
        "config": to_plain(result.config),
    }


def _markdown(result, d: dict[str, Any], plots: list[str]) -> str:
    ref = result.reference
    L = [f"# Calibration report: {result.rig.name}", ""]
    L.append(f"Board {result.board.spec} ({result.board.cols}x{result.board.rows} inner corners, "
             f"{result.board.square * 1000:g} mm squares); mode {d['mode']}; joint RMS {result.rms_px:.3f} px; "
             f"reference camera `{ref}`.")
    L += ["", "## Cameras", "", "| camera | views used / images | RMS px | fx | fy | cx | cy | distortion (k1 k2 p1 p2 k3) | coverage |",
          "|---|---|---|---|---|---|---|---|---|"]
    for n, cr in result.cameras.items():
        k, s = cr.intrinsics, cr.std
        dist = " ".join(f"{v:.4g}" for v in k.distortion.as_array())
        fixed = f" (fixed: {' '.join(cr.fixed)})" if cr.fixed else ""
        L.append(f"| {n} | {len(cr.keys)} / {cr.images or len(cr.keys)} | {cr.rms_px:.3f} | {k.fx:.2f} ± {s['fx']:.2f} | "
                 f"{k.fy:.2f} ± {s['fy']:.2f} | {k.cx:.2f} ± {s['cx']:.2f} | {k.cy:.2f} ± {s['cy']:.2f} | {dist}{fixed} | "
                 f"{cr.coverage:.0%} |")
    if result.extrinsics:
        L += ["", "## Extrinsics (`T_ref_cam`, eq. 2)", "", "| | t (mm) | ± std (mm) | rotation (°) | ± std (°) | paired views |",
              "|---|---|---|---|---|---|"]
        for n, ex in result.extrinsics.items():
            t = ex.T_ref_cam[:3, 3] * 1000
            rv = np.degrees(so3_log(ex.T_ref_cam[:3, :3]))
            L.append(f"| T_{ref}_{n} | {t[0]:.2f} {t[1]:.2f} {t[2]:.2f} | "
                     f"{' '.join(f'{v * 1000:.3f}' for v in ex.std_translation_m)} | {np.linalg.norm(rv):.3f} "
                     f"({' '.join(f'{v:.3f}' for v in rv)}) | {' '.join(f'{v:.3f}' for v in ex.std_rotation_deg)} | {len(ex.pairs)} |")
    if result.cross_check:
        cc = result.cross_check
        L += ["", f"## Cross-check: mrcal ({cc['lensmodel']}, same detections)", "",
              f"mrcal RMS {cc['rms_px']} px (ours {result.rms_px:.3f} px); outliers {cc.get('outliers')}.", "",
              "| camera | fx (mrcal − ours) | fy | cx | cy |", "|---|---|---|---|---|"]
        for n, c in cc["cameras"].items():
            dd = c["diff_vs_ours"]
            L.append(f"| {n} | {c['fx']:.2f} ({dd['fx']:+.2f}) | {c['fy']:.2f} ({dd['fy']:+.2f}) | {c['cx']:.2f} ({dd['cx']:+.2f}) | "
                     f"{c['cy']:.2f} ({dd['cy']:+.2f}) |")
        for n, e in cc["extrinsics"].items():
            L.append(f"\nT_{ref}_{n}: mrcal − ours = {e['diff_translation_mm']:.3f} mm, {e['diff_rotation_deg']:.4f}°.")
    if result.recording:
        L += _recording_markdown(result.recording)
    L += ["", "## Rejected", ""]
    if result.rejections:
        L += [f"- {r.camera} `{r.key}` ({r.stage}): {r.reason}" for r in result.rejections]
    else:
        L.append("None.")
    L += ["", "## Warnings", ""]
    L += [f"- {w}" for w in result.warnings] if result.warnings else ["None."]
    L += ["", "## Plots", ""] + [f"![{p}]({p})" for p in plots] + [""]
    return "\n".join(L)


def _recording_markdown(rec: dict[str, Any]) -> list[str]:
    """The board recording's sections: chosen frames, coverage, why the others were not chosen,
    and ours beside the factory calibration."""
    sel = rec["selection"]
    c = sel["counts"]
    L = ["", "## Views chosen from the recording", "",
         f"`{rec['path']}`: " + ", ".join(f"{n} {cam} frames" for cam, n in rec["frames"].items())
         + f" at {rec['fps']:g} fps; {c['framesets']} framesets, {c['board_whole']} with the whole board in every camera, "
         f"{c['sharp']} sharp, {c['chosen']} chosen: {' '.join(sel['chosen'])}.", "",
         "Coverage reached (as ROS camera_calibration shows it):", "", "| camera | X | Y | size | skew |", "|---|---|---|---|---|"]
    for cam, cov in sel["coverage"].items():
        L.append(f"| {cam} | {cov['X']:.0%} | {cov['Y']:.0%} | {cov['size']:.0%} | {cov['skew']:.0%} |")
    L += ["", "Framesets not chosen:", ""]
    L += [f"- `{k}`: {why}" for k, why in sel["rejected"].items()] or ["None."]
    f = rec.get("factory")
    if f:
        L += ["", f"## Ours beside the factory calibration ({f['factory_rig']})", "",
              "| camera | fx | fy | cx | cy | ours − factory fx fy cx cy (px) |", "|---|---|---|---|---|---|"]
        for cam, d in f["cameras"].items():
            fa, dd = d["factory"], d["diff_px"]
            L.append(f"| {cam} | {fa['fx']:.2f} | {fa['fy']:.2f} | {fa['cx']:.2f} | {fa['cy']:.2f} | "
                     + " ".join(f"{dd[k]:+.3f}" for k in ("fx", "fy", "cx", "cy")) + " |")
        if f["extrinsics"]:
            L += ["", "| extrinsic | baseline ours (mm) | factory (mm) | translation difference (mm) | rotation difference (°) |",
                  "|---|---|---|---|---|"]
            for name, e in f["extrinsics"].items():
                L.append(f"| {name} | {e['baseline_mm']:.3f} | {e['factory_baseline_mm']:.3f} | {e['diff_translation_mm']:.3f} | "
                         f"{e['diff_rotation_deg']:.4f} |")
    return L


def _save(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    atomic_write_bytes(path, buf.getvalue())


def _image_plot(fig, ax, w: int, h: int, title: str, path: Path) -> str:
    """Finish a plot over a ``w`` x ``h`` image (pixel centres, y down), save it, return its name."""
    import matplotlib.pyplot as plt  # heavy (matplotlib): only when a report draws plots

    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
    return path.name


def _plots(result, folder: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    names = []
    rejected: dict[str, list[str]] = {}
    for r in result.rejections:
        if r.stage in ("camera", "joint"):
            rejected.setdefault(r.camera, []).append(r.key)
    # per-view RMS
    cams = list(result.cameras.values())
    fig, axes = plt.subplots(len(cams), 1, figsize=(9, 2.2 * len(cams) + 0.6), squeeze=False)
    for ax, cr in zip(axes[:, 0], cams):
        keys = list(cr.view_rms)
        ax.bar(range(len(keys)), [cr.view_rms[k] for k in keys], color="tab:blue")
        ax.axhline(cr.rms_px, color="k", lw=0.8, ls="--")
        ax.set_xticks(range(len(keys)))
        ax.set_xticklabels(keys, rotation=60, fontsize=7)
        ax.set_ylabel("RMS px")
        rj = rejected.get(cr.name, [])
        ax.set_title(f"{cr.name}: per-view RMS (dashed: camera RMS {cr.rms_px:.3f} px)"
                     + (f"; rejected: {', '.join(rj)}" if rj else ""), fontsize=9)
    fig.tight_layout()
    _save(fig, folder / "residuals_per_view.png")
    plt.close(fig)
    names.append("residuals_per_view.png")
    for cr in cams:
        w, h = cr.size
        uv = np.concatenate([cr.corners[k] for k in cr.keys]) if cr.keys else np.zeros((0, 2))
        r = np.concatenate([cr.residuals[k] for k in cr.keys]) if cr.keys else np.zeros((0, 2))
        fig, ax = plt.subplots(figsize=(8, 8 * h / w + 0.5))
        scale = 0.1 * max(w, h) / max(float(np.percentile(np.linalg.norm(r, axis=1), 95)) if len(r) else 1.0, 1e-6)
        ax.quiver(uv[:, 0], uv[:, 1], r[:, 0], r[:, 1], angles="xy", scale_units="xy", scale=1.0 / scale, width=0.002,
                  color="tab:red")
        names.append(_image_plot(fig, ax, w, h, f"{cr.name}: residuals (projected − observed) x{scale:.0f}; "
                                 f"RMS {cr.rms_px:.3f} px", folder / f"residuals_{cr.name}.png"))
        fig, ax = plt.subplots(figsize=(8, 8 * h / w + 0.5))
        for k in cr.keys:
            c = cr.corners[k].reshape(result.board.rows, result.board.cols, 2)
            outline = np.array([c[0, 0], c[0, -1], c[-1, -1], c[-1, 0], c[0, 0]])
            ax.plot(outline[:, 0], outline[:, 1], lw=0.8)
            ax.plot(c[..., 0].ravel(), c[..., 1].ravel(), ".", ms=1.5, color="k")
        ax.plot([-0.5, w - 0.5, w - 0.5, -0.5, -0.5], [-0.5, -0.5, h - 0.5, h - 0.5, -0.5], color="0.5")
        names.append(_image_plot(fig, ax, w, h, f"{cr.name}: corner coverage {cr.coverage:.0%} of the image "
                                 f"({len(cr.keys)} views)", folder / f"coverage_{cr.name}.png"))
    return names


def write_report(result, folder: str | Path, plots: bool = True) -> Path:
    """Write ``report.json``, ``report.md`` and the plots into ``folder`` (created); returns it."""
    out = prepare_output_dir(folder)
    d = report_dict(result)
    names = _plots(result, out) if plots else []
    atomic_write_text(out / "report.json", json.dumps(d, indent=1, default=to_plain) + "\n")
    atomic_write_text(out / "report.md", _markdown(result, d, names))
    return out

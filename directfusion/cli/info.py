"""``directfusion info PATH [--rig R] [--json]``: what a capture, recording or rig holds."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Optional

import numpy as np
import typer

from directfusion.cli import common
from directfusion.errors import DirectFusionError
from directfusion.geometry import rotation_angle_deg
from directfusion.io import REALSENSE_SUFFIXES, open_capture
from directfusion.rig import PRESETS, Rig, load_rig, resolve_rig


def rig_summary(rig: Rig) -> dict[str, Any]:
    cams = {}
    for name, cam in rig.cameras.items():
        k = cam.intrinsics
        d: dict[str, Any] = {
            "size": f"{k.width}x{k.height}",
            "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy,
            "distortion": k.distortion.model,
            "coeffs": list(k.distortion.coeffs),
        }
        if name != rig.reference:
            T = rig.T_ref_cam[name]

            d[f"T_{rig.reference}_{name}"] = {
                "translation_m": T[:3, 3].tolist(),
                "rotation_deg": float(rotation_angle_deg(T[:3, :3])),
            }
        if cam.calibration:
            d["calibration"] = dict(cam.calibration)
        cams[name] = d
    return {
        "name": rig.name,
        "reference": rig.reference,
        "depth_camera": rig.depth_camera,
        "color_camera": rig.color_camera,
        "depth_scale_m_per_unit": rig.depth_scale,
        "depth_units_per_m": 1.0 / rig.depth_scale,
        "registered": rig.registered,
        "cameras": cams,
    }


def _is_rig_spec(path: str) -> bool:
    p = Path(path)
    if path in PRESETS:
        return True
    if not p.exists() and "/" not in path and not p.suffix:
        return True  # a bare name: a preset, or load_rig says which presets exist
    if p.is_file() and p.suffix in (".yaml", ".yml") and p.name != "capture.yaml":
        return True
    return False


def frame_summary(frame) -> dict[str, Any]:
    """Depth statistics of one decoded frame (what ``info`` shows of the first frame)."""
    d = frame.depth_m()
    valid = d > 0
    return {
        "valid_depth_fraction": float(valid.mean()),
        "median_depth_m": float(np.median(d[valid])) if valid.any() else 0.0,
    }


def command(
    path: str = typer.Argument(..., help="Capture folder, TUM folder, RealSense .bag/.db3, rig file or preset name."),
    rig: Optional[str] = common.RIG_OPTION,
    fps: Optional[float] = common.FPS_OPTION,
    depth_scale: Optional[float] = common.DEPTH_SCALE_OPTION,
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of tables."),
    check: bool = typer.Option(False, "--check", help="Decode every frame (not only the first) to check the whole capture."),
) -> None:
    if _is_rig_spec(path):
        info: dict[str, Any] = {"rig": rig_summary(load_rig(path))}
    else:
        with _open(path, rig, fps, depth_scale) as cap:
            desc = cap.describe()
            ts = cap.timestamps()
            if len(ts):
                desc["first_timestamp"] = float(ts[0])
                desc["last_timestamp"] = float(ts[-1])
                desc["duration_s"] = float(ts[-1] - ts[0])
                if len(ts) > 1:
                    desc["fps"] = float((len(ts) - 1) / max(ts[-1] - ts[0], 1e-9))
            # decoding frames validates their files (sizes, bit depths) against the rig
            if check:
                n = 0
                for frame in common.track(cap, "checking frames", total=len(cap)):
                    if n == 0:
                        desc.update({f"first_frame_{k}": v for k, v in frame_summary(frame).items()})
                    n += 1
                desc["frames_checked"] = n
            elif len(cap):
                if cap.random_access:
                    first = cap.frame(0)
                else:
                    frames = iter(cap)
                    first = next(frames)
                    getattr(frames, "close", lambda: None)()  # stop the playback now
                desc.update({f"first_frame_{k}": v for k, v in frame_summary(first).items()})
            info = {"capture": desc, "rig": rig_summary(cap.rig)}
    if as_json:
        common.out.print_json(json.dumps(info, default=_json_default))
        return
    if "capture" in info:
        c = info["capture"]
        common.print_summary(f"capture: {c['path']}", [(k, v) for k, v in c.items() if k != "path"])
    r = info["rig"]
    common.print_summary(
        f"rig: {r['name'] or '(unnamed)'}",
        [
            ("reference", r["reference"]),
            ("depth camera", r["depth_camera"]),
            ("colour camera", r["color_camera"]),
            ("depth scale", f"{r['depth_scale_m_per_unit']:.6g} m/unit ({r['depth_units_per_m']:.6g} units/m)"),
        ],
    )
    rows = []
    for name, c in r["cameras"].items():
        ext = next((v for k, v in c.items() if k.startswith("T_")), None)
        rows.append((
            name, c["size"], f"{c['fx']:.3f}", f"{c['fy']:.3f}", f"{c['cx']:.3f}", f"{c['cy']:.3f}",
            c["distortion"] + ("" if not c["coeffs"] else " [" + ", ".join(f"{v:.4g}" for v in c["coeffs"]) + "]"),
            "-" if ext is None else "t=(" + ", ".join(f"{v * 1000:.2f}" for v in ext["translation_m"]) + ") mm, "
            + f"{ext['rotation_deg']:.3f}°",
        ))
    common.print_summary("cameras", rows, ("camera", "size", "fx", "fy", "cx", "cy", "distortion", f"pose in {r['reference']}"))


def _open(path: str, rig: Optional[str], fps: Optional[float], depth_scale: Optional[float]):
    """The capture at ``path``; a RealSense recording opens without depth or colour too (a board
    recording of the infrared and colour streams): ``info`` then lists its streams, frame counts
    and factory calibration."""
    p = Path(path)
    if p.is_file() and p.suffix.lower() in REALSENSE_SUFFIXES and fps is None and depth_scale is None:
        from directfusion.io.realsense import RealSenseCapture  # OpenCV, librealsense: recordings only

        return RealSenseCapture(p, rig=resolve_rig(rig), rgbd=False)
    return open_capture(path, rig=rig, fps=fps, depth_scale=depth_scale)


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.generic,)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


__all__ = ["command", "rig_summary", "DirectFusionError"]

"""Reading and writing captures, images, rigs, trajectories and maps (see CONVENTIONS.md)."""

from __future__ import annotations

from pathlib import Path

from directfusion.errors import CaptureError
from directfusion.frame import Capture
from directfusion.rig import Rig, resolve_rig

__all__ = ["open_capture", "REALSENSE_SUFFIXES"]

REALSENSE_SUFFIXES = (".bag", ".db3")


def open_capture(path: str | Path, rig: str | Path | Rig | None = None) -> Capture:
    """Open any capture directfusion reads, choosing the reader from what ``path`` holds.

    * a RealSense recording (``.bag`` / ``.db3``): factory calibration, unless ``rig`` is given;
    * a directfusion capture folder (``capture.yaml``);
    * a TUM RGB-D folder (``rgb.txt`` + ``depth.txt``): rig from ``rig`` or the freiburg headers;
    * an image folder with ``color/`` and ``depth/`` (``rig`` required).

    ``rig`` (a preset name, rig file or :class:`Rig`) wins over the capture's own calibration.
    """
    p = Path(path)
    rig_obj = resolve_rig(rig)
    if not p.exists():
        raise CaptureError("capture not found", p)
    if p.is_file():
        if p.suffix.lower() in REALSENSE_SUFFIXES:
            from directfusion.io.realsense import RealSenseCapture

            return RealSenseCapture(p, rig=rig_obj)
        raise CaptureError(f"unknown capture file type {p.suffix!r}; expected a RealSense .bag/.db3 or a folder", p)
    from directfusion.io.capture_folder import CaptureFolder, is_capture_folder
    from directfusion.io.image_folder import ImageFolderCapture, is_image_folder
    from directfusion.io.tum import TumCapture, is_tum_folder

    if is_capture_folder(p):
        return CaptureFolder(p, rig=rig_obj)
    if is_tum_folder(p):
        return TumCapture(p, rig=rig_obj)
    if (p / "frames.txt").is_file():  # before image folders: an unfinished capture folder has color/ + depth/
        raise CaptureError("incomplete capture folder: capture.yaml is missing (interrupted run? rerun it)", p)
    if is_image_folder(p):
        return ImageFolderCapture(p, rig=rig_obj)
    if not any(p.iterdir()):
        raise CaptureError("folder is empty", p)
    raise CaptureError(
        "not a capture: expected capture.yaml (directfusion), rgb.txt + depth.txt (TUM), or color/ + depth/ folders", p
    )

"""Reading and writing captures, images, rigs, trajectories and maps (see CONVENTIONS.md)."""

from __future__ import annotations

from pathlib import Path

from directfusion.errors import CaptureError
from directfusion.frame import Capture
from directfusion.rig import Rig, resolve_rig

__all__ = ["open_capture", "REALSENSE_SUFFIXES"]

REALSENSE_SUFFIXES = (".bag", ".db3")


def open_capture(
    path: str | Path, rig: str | Path | Rig | None = None, fps: float | None = None, depth_scale: float | None = None
) -> Capture:
    """Open any capture directfusion reads, choosing the reader from what ``path`` holds.

    * a RealSense recording (``.bag`` / ``.db3``): factory calibration, unless ``rig`` is given;
    * a directfusion capture folder (``capture.yaml``);
    * a TUM RGB-D folder (``rgb.txt`` + ``depth.txt``): rig from ``rig`` or the freiburg headers;
    * an Open3D recorder folder (``color/``, ``depth/``, ``camera_intrinsic.json``): rig from that file;
    * an image folder with ``color/`` and ``depth/`` (``rig`` required).

    ``rig`` (a preset name, rig file or :class:`Rig`) wins over the capture's own calibration.
    ``fps`` (frame rate of stems that are frame numbers, default 30) and ``depth_scale`` (metres
    per depth unit) apply to image folders only, whose files carry neither; the other captures
    carry their timestamps and depth units, and giving either for them is an error.
    """
    p = Path(path)
    rig_obj = resolve_rig(rig)
    if not p.exists():
        raise CaptureError("capture not found", p)
    if fps is not None or depth_scale is not None:
        # the readers (OpenCV's image codecs) are imported when a capture is opened, not with
        # directfusion.io: the CLI's start-up and io's light parts (atomic, trajectory) stay cheap
        from directfusion.io.capture_folder import is_capture_folder
        from directfusion.io.image_folder import is_image_folder
        from directfusion.io.tum import is_tum_folder

        if p.is_file() or not is_image_folder(p) or is_capture_folder(p) or is_tum_folder(p) or (p / "frames.txt").is_file():
            flag = "--fps" if fps is not None else "--depth-scale"
            raise CaptureError(f"{flag} applies to image folders (color/ + depth/) only; this capture carries its own "
                               f"{'timestamps' if fps is not None else 'depth units'}", p)
    if p.is_file():
        if p.suffix.lower() in REALSENSE_SUFFIXES:
            from directfusion.io.realsense import RealSenseCapture  # OpenCV, librealsense: see above

            return RealSenseCapture(p, rig=rig_obj)
        raise CaptureError(f"unknown capture file type {p.suffix!r}; expected a RealSense .bag/.db3 or a folder", p)
    # the readers (OpenCV's image codecs): imported here, not with directfusion.io (see above)
    from directfusion.io.capture_folder import CaptureFolder, is_capture_folder
    from directfusion.io.image_folder import ImageFolderCapture, RecorderFolderCapture, is_image_folder, is_recorder_folder
    from directfusion.io.tum import TumCapture, is_tum_folder

    if is_capture_folder(p):
        return CaptureFolder(p, rig=rig_obj)
    if is_tum_folder(p):
        return TumCapture(p, rig=rig_obj)
    if (p / "frames.txt").is_file():  # before image folders: an unfinished capture folder has color/ + depth/
        raise CaptureError("incomplete capture folder: capture.yaml is missing (interrupted run? rerun it)", p)
    if is_recorder_folder(p):
        return RecorderFolderCapture(p, rig=rig_obj, fps=fps, depth_scale=depth_scale)
    if is_image_folder(p):
        return ImageFolderCapture(p, rig=rig_obj, fps=fps, depth_scale=depth_scale)
    if not any(p.iterdir()):
        raise CaptureError("folder is empty", p)
    raise CaptureError(
        "not a capture: expected capture.yaml (directfusion), rgb.txt + depth.txt (TUM), or color/ + depth/ folders", p
    )

"""Calibration images from a RealSense recording (``.bag`` / ``.db3``) with IR and colour streams.

The recording is played back (not in real time) through a pipeline; every ``every``-th frameset
gives one view: infrared 1 -> ``left``, infrared 2 -> ``right``, colour -> ``rgb`` (the D4xx
names of issue 3), written as ``<out>/<camera>/f<NNNNNN>.png`` with the frameset number as the
shared file stem, so the views pair up as folder images do. Hold the board still for a moment at
each pose: the IR and colour sensors are not triggered together.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from directfusion.errors import CalibrationError, CaptureError, DependencyError
from directfusion.io.images import write_png

log = logging.getLogger(__name__)

__all__ = ["STREAM_CAMERAS", "extract_calibration_images"]

#: (stream, index) -> camera name
STREAM_CAMERAS = {("infrared", 1): "left", ("infrared", 2): "right", ("color", 0): "rgb"}


def _to_image(frame, rs) -> np.ndarray:
    fmt = frame.get_profile().format()
    a = np.asanyarray(frame.get_data())
    if fmt in (rs.format.y8, rs.format.rgb8):
        return a.copy()
    if fmt == rs.format.y16:
        return (a >> 8).astype(np.uint8)
    if fmt == rs.format.bgr8:
        return a[..., ::-1].copy()
    if fmt == rs.format.rgba8:
        return a[..., :3].copy()
    if fmt == rs.format.bgra8:
        return a[..., 2::-1].copy()
    if fmt == rs.format.yuyv:
        return cv2.cvtColor(a.reshape(a.shape[0], a.shape[1], 2), cv2.COLOR_YUV2RGB_YUY2)
    raise CaptureError(f"unsupported stream format {fmt}")


def extract_calibration_images(recording: str | Path, out_dir: str | Path, every: int = 15,
                               timeout_s: float = 2.0, max_views: int = 200) -> dict[str, Path]:
    """Write every ``every``-th frameset's IR and colour images; returns camera -> folder.

    Raises :class:`CalibrationError` when the recording has neither infrared nor colour streams,
    :class:`CaptureError` when it cannot be played back.
    """
    try:
        import pyrealsense2 as rs
    except ImportError as e:  # pragma: no cover - pyrealsense2 is a dependency
        raise DependencyError(f"pyrealsense2 is needed to read RealSense recordings ({e})") from None
    path = Path(recording)
    if not path.is_file():
        raise CaptureError("recording not found", path)
    if every < 1:
        raise CalibrationError(f"every must be at least 1, got {every}")
    cfg = rs.config()
    try:
        cfg.enable_device_from_file(str(path), repeat_playback=False)
        pipe = rs.pipeline()
        profile = pipe.start(cfg)
    except RuntimeError as e:
        raise CaptureError(f"not a readable RealSense recording: {e}", path) from None
    out = Path(out_dir)
    folders: dict[str, Path] = {}
    try:
        playback = profile.get_device().as_playback()
        playback.set_real_time(False)
        wanted = {}
        for sp in profile.get_streams():
            key = (sp.stream_type().name, sp.stream_index())
            if key in STREAM_CAMERAS:
                wanted[key] = STREAM_CAMERAS[key]
        if not wanted:
            kinds = sorted({sp.stream_type().name for sp in profile.get_streams()})
            raise CalibrationError(f"the recording has no infrared or colour stream (streams: {', '.join(kinds) or 'none'})", path)
        for name in sorted(wanted.values(), key=list(STREAM_CAMERAS.values()).index):
            folders[name] = out / name
            folders[name].mkdir(parents=True, exist_ok=True)
        n = views = 0
        while views < max_views:
            ok, fs = pipe.try_wait_for_frames(int(timeout_s * 1000))
            if not ok:
                break  # end of the recording
            n += 1
            if (n - 1) % every:
                continue
            wrote = False
            for (kind, idx), name in wanted.items():
                f = fs.get_infrared_frame(idx) if kind == "infrared" else fs.get_color_frame()
                if f:
                    write_png(folders[name] / f"f{n - 1:06d}.png", _to_image(f, rs))
                    wrote = True
            views += wrote
    finally:
        pipe.stop()
    if not any(any(f.iterdir()) for f in folders.values()):
        raise CalibrationError("no frames could be read from the recording", path)
    log.info("extracted %d views from %s into %s", views, path, out)
    return {n: f for n, f in folders.items() if any(f.iterdir())}

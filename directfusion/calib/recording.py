"""Calibrating straight from a board recording (``calibrate --recording REC.bag|REC.db3``).

A user records the board in realsense-viewer (emitter off) and gets the two infrared streams and
colour. This module

1. plays the recording's infrared 1, infrared 2 and colour streams (any subset; cameras
   ``left``, ``right``, ``rgb`` as in the ``d415-paper`` preset) and detects the board in every
   frame of every stream, in parallel, holding only a few decoded frames at a time;
2. groups the frames into framesets (one frame per camera, at most half a frame period apart,
   greedy by time difference as :func:`directfusion.io.tum.associate`);
3. chooses the views (:mod:`directfusion.calib.selection`) and solves as for image folders;
4. compares the result with the recording's factory calibration (focal lengths, principal
   points, baseline, rotations).
"""

from __future__ import annotations

import logging
import os
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np

from directfusion.calib.board import Board
from directfusion.calib.detect import DetectionConfig, detect_corners, find_any_board
from directfusion.calib.selection import Candidate, Selection, SelectionConfig, edge_sharpness, select_views
from directfusion.errors import CalibrationError, CaptureError, DirectFusionError
from directfusion.geometry import inv_T, rotation_angle_deg
from directfusion.io.realsense import RealSenseCapture
from directfusion.io.tum import associate
from directfusion.rig import Rig

log = logging.getLogger(__name__)

__all__ = ["STREAM_CAMERAS", "FrameDetection", "BoardRecording", "open_board_recording", "frame_key",
           "factory_comparison"]

#: recording stream -> camera name (the ``d415-paper`` preset's names)
STREAM_CAMERAS = {"infrared": "left", "infrared2": "right", "color": "rgb"}


def frame_key(frame_number: int) -> str:
    """The pairing key of a frameset: its reference camera's frame number (``f000042``)."""
    return f"f{frame_number:06d}"


@dataclass
class FrameDetection:
    """The board in one frame of one camera."""

    camera: str
    frame_number: int
    timestamp: float
    corners: np.ndarray | None
    problem: str | None
    sharpness: float | None


@dataclass
class BoardRecording:
    """An opened board recording: its cameras, frame counts and factory calibration.

    ``detect`` fills ``detections`` (per camera, in stream order) and ``sizes``.
    """

    path: Path
    cameras: list[str]
    frames: dict[str, int]
    fps: float
    factory_rig: Rig | None
    detections: dict[str, list[FrameDetection]] = field(default_factory=dict)
    sizes: dict[str, tuple[int, int]] = field(default_factory=dict)
    #: per camera, a few frames where no board was found (to name the board size they show)
    misses: dict[str, list[np.ndarray]] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    _capture: Any = None

    @property
    def total_frames(self) -> int:
        return sum(self.frames.values())

    def detect(self, board: Board, config: DetectionConfig = DetectionConfig(),
               progress: Callable[[], None] | None = None) -> None:
        """Detect ``board`` in every frame of every camera (thread pool, bounded in flight)."""
        streams = [s for s, c in STREAM_CAMERAS.items() if c in self.cameras]
        workers = max(1, config.workers or os.cpu_count() or 1)
        self.detections = {c: [] for c in self.cameras}
        pending: deque[Future] = deque()
        t0 = time.perf_counter()
        cpu0 = time.process_time()

        self.misses = {c: [] for c in self.cameras}

        def finish(fut: Future) -> None:
            d, gray = fut.result()
            self.detections[d.camera].append(d)
            if d.corners is None and len(self.misses[d.camera]) < 3:
                self.misses[d.camera].append(gray)
            if progress:
                progress()

        with ThreadPoolExecutor(max_workers=workers) as pool:
            try:
                for sf in self._capture.stream_frames(streams, decode=True):
                    cam = STREAM_CAMERAS[sf.stream]
                    img = sf.image
                    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
                    self.sizes.setdefault(cam, (int(gray.shape[1]), int(gray.shape[0])))
                    pending.append(pool.submit(_detect_frame, cam, sf.frame_number, sf.timestamp, gray, board, config))
                    while len(pending) > 2 * workers:
                        finish(pending.popleft())
                while pending:
                    finish(pending.popleft())
            except DirectFusionError as e:
                for f in pending:
                    f.cancel()
                raise CaptureError(f"cannot read the recording: {e.problem}", self.path) from None
        self.timings["read_detect_s"] = time.perf_counter() - t0
        self.timings["read_detect_cpu_s"] = time.process_time() - cpu0
        for cam, n in self.frames.items():
            got = len(self.detections[cam])
            if got < n:
                raise CaptureError(f"playback ended after {got} of {n} {cam} frames (truncated recording?)", self.path)

    def candidates(self, max_diff_frames: float = 0.5) -> list[Candidate]:
        """Framesets: each frame of the reference camera with the nearest frame of every other
        camera less than ``max_diff_frames`` frame periods away (each frame used once)."""
        ref = self.cameras[0]
        dets = self.detections
        ref_ts = np.array([d.timestamp for d in dets[ref]])
        match: dict[str, dict[int, FrameDetection]] = {}
        for cam in self.cameras[1:]:
            ts = np.array([d.timestamp for d in dets[cam]])
            pairs = associate(ref_ts, ts, max_diff_frames / self.fps) if len(ts) and len(ref_ts) else []
            match[cam] = {i: dets[cam][j] for i, j in pairs}
        out = []
        for i, d in enumerate(dets[ref]):
            corners = {ref: d.corners}
            sharp = {ref: d.sharpness}
            problems = {ref: d.problem}
            for cam in self.cameras[1:]:
                m = match[cam].get(i)
                corners[cam] = m.corners if m is not None else None
                sharp[cam] = m.sharpness if m is not None else None
                problems[cam] = (m.problem if m is not None else
                                 f"no {cam} frame within {max_diff_frames:g} frame periods (not simultaneous)")
            out.append(Candidate(frame_key(d.frame_number), d.timestamp, corners, sharp, problems))
        return out

    def close(self) -> None:
        if self._capture is not None:
            self._capture.close()


def _detect_frame(cam: str, number: int, ts: float, gray: np.ndarray, board: Board, config: DetectionConfig
                  ) -> tuple[FrameDetection, np.ndarray]:
    corners, _method, problem, _win = detect_corners(gray, board, config)
    sharp = edge_sharpness(gray, corners, board) if corners is not None else None
    return FrameDetection(cam, int(number), float(ts), corners, problem, sharp), gray


def open_board_recording(path: str | Path) -> BoardRecording:
    """Open a recording's infrared and colour streams (any subset) for calibration.

    Raises :class:`CalibrationError` when it has neither, :class:`CaptureError` when it cannot
    be read (missing, truncated, not a recording).
    """
    p = Path(path)
    cap = RealSenseCapture(p, rgbd=False)
    streams = [s for s in STREAM_CAMERAS if s in cap.streams and cap.stream_index.get(s)]
    if not streams:
        cap.close()
        have = ", ".join(f"{s.stream} {s.format}" for s in cap.streams.values()) or "none"
        raise CalibrationError(f"the recording has no infrared or colour frames to calibrate (streams: {have})", p)
    cameras = [STREAM_CAMERAS[s] for s in streams]
    fps = float(max(cap.streams[s].fps for s in streams)) or 30.0
    factory = _factory_rig(cap.factory_rig, streams)
    return BoardRecording(p, cameras, {STREAM_CAMERAS[s]: len(cap.stream_index[s]) for s in streams}, fps, factory,
                          _capture=cap)


def _factory_rig(rig: Rig, streams: list[str]) -> Rig | None:
    """The factory calibration with the cameras renamed (``infrared`` -> ``left`` ...), ``left``
    (or the first camera) the reference, as our calibration's rig."""
    names = [s for s in streams if s in rig.cameras]
    if not names:
        return None
    ref = names[0]
    cams = {STREAM_CAMERAS[s]: rig.cameras[s].intrinsics for s in names}
    T = {STREAM_CAMERAS[s]: rig.T(ref, s) for s in names[1:]}
    return Rig(cams, depth_camera=STREAM_CAMERAS[ref], color_camera="rgb" if "rgb" in cams else STREAM_CAMERAS[ref],
               depth_scale=rig.depth_scale, T_ref_cam=T, reference=STREAM_CAMERAS[ref], name=rig.name)


def factory_comparison(ours: Rig, factory: Rig | None) -> dict[str, Any] | None:
    """Ours minus factory: focal lengths and principal points per camera (px), and per extrinsic
    the baseline (mm), the translation difference (mm) and the rotation between the two (deg)."""
    if factory is None:
        return None
    cams = {}
    for n, cam in ours.cameras.items():
        if n not in factory.cameras:
            continue
        a, b = cam.intrinsics, factory.intrinsics(n)
        cams[n] = {"factory": {"fx": b.fx, "fy": b.fy, "cx": b.cx, "cy": b.cy, "distortion": b.distortion.model},
                   "diff_px": {k: round(getattr(a, k) - getattr(b, k), 4) for k in ("fx", "fy", "cx", "cy")},
                   "diff_focal_pct": round(100 * (a.fx / b.fx - 1), 4)}
    ext = {}
    ref = ours.reference
    for n in ours.cameras:
        if n == ref or n not in factory.cameras or ref not in factory.cameras:
            continue
        Ta, Tb = ours.T(ref, n), factory.T(ref, n)
        ext[f"T_{ref}_{n}"] = {
            "baseline_mm": round(float(np.linalg.norm(Ta[:3, 3])) * 1000, 4),
            "factory_baseline_mm": round(float(np.linalg.norm(Tb[:3, 3])) * 1000, 4),
            "diff_translation_mm": round(float(np.linalg.norm(Ta[:3, 3] - Tb[:3, 3])) * 1000, 4),
            "diff_rotation_deg": round(float(rotation_angle_deg(Ta[:3, :3] @ inv_T(Tb)[:3, :3])), 5),
        }
    return {"cameras": cams, "extrinsics": ext, "factory_rig": factory.name}


def choose_views(rec: BoardRecording, board: Board, config: SelectionConfig) -> Selection:
    """Framesets of ``rec`` chosen for calibration (:func:`~directfusion.calib.selection.select_views`)."""
    return select_views(rec.candidates(config.max_time_diff_frames), rec.cameras, rec.sizes, board, config)


def no_views_message(rec: BoardRecording, board: Board, selection: Selection) -> str:
    """Why nothing usable remains, with the board size the frames show when it is another one."""
    n = selection.counts.get("framesets", 0)
    found = {c: sum(d.corners is not None for d in rec.detections[c]) for c in rec.cameras}
    msg = (f"no usable view: {n} framesets, the whole {board.cols}x{board.rows} board found in "
           + ", ".join(f"{found[c]} of {rec.frames[c]} {c} frames" for c in rec.cameras))
    for cam in rec.cameras:
        for gray in rec.misses.get(cam, []):
            size = find_any_board(gray, board)
            if size:
                return msg + f"; the frames show a {size[0]}x{size[1]} board: wrong --board (it says {board.cols}x{board.rows})?"
    if not any(found.values()):
        return msg + f" (no board in the recording, or wrong --board? it says {board.cols}x{board.rows} inner corners)"
    return msg + f" ({sum(1 for r in selection.rejected.values() if r.startswith('blurred'))} framesets blurred)"

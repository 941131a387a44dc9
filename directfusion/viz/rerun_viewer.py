"""A :class:`~directfusion.viz.Viewer` that logs a Rerun recording (``--rerun FILE.rrd|spawn``).

Entities, on the ``frame`` timeline (the frame index; ``time``: seconds since the first frame):

==============================  =====================================================================
``world``                       view coordinates RDF (the first camera's optical frame, CONVENTIONS.md)
``world/camera``                ``Transform3D``: ``T_world_cam`` of the current frame
``world/camera/image``          ``Pinhole``: the undistorted colour camera (K, size), static
``world/camera/image/color``    ``EncodedImage``: the undistorted colour frame, JPEG
``world/camera/image/depth``    ``DepthImage``: the undistorted depth frame (raw units, ``meter``)
``world/path``                  ``LineStrips3D``: the camera's path so far (corrected after a loop)
``world/keyframes``             ``Points3D``: the keyframes' positions so far
``world/loops``                 ``LineStrips3D``: one segment per loop closure, between its keyframes
``world/map``                   ``Points3D``: the surfels (colours, radii) when the pipeline says so
==============================  =====================================================================

Logging never holds up the pipeline: calls only queue work for one logging thread (JPEG
encoding, undistortion and the SDK's serialisation happen there). A frame that arrives while
``MAX_PENDING_FRAMES`` are still waiting is not shown (its pose still joins the path; the count
is logged at the end), and of several map refreshes waiting only the newest is exported.

A file is written to a temporary name beside it and renamed into place by :meth:`close`;
:meth:`abort` (an error, Ctrl-C) removes it.
"""

from __future__ import annotations

import logging
import os
import queue
import tempfile
import threading
from pathlib import Path
from typing import Any, Callable, Mapping

import cv2
import numpy as np

from directfusion.errors import DependencyError, OutputError
from directfusion.frame import Frame
from directfusion.io.atomic import TMP_PREFIX
from directfusion.io.ply import SurfelCloud
from directfusion.rig import Rig

log = logging.getLogger(__name__)

__all__ = ["RerunViewer", "MAX_PENDING_FRAMES", "JPEG_QUALITY"]

#: frames waiting for the logging thread beyond which new frames are not shown
MAX_PENDING_FRAMES = 8
#: JPEG quality of the logged colour frames (OpenCV's scale, 0-100)
JPEG_QUALITY = 85

_END = object()
_KEYFRAME_COLOR = (255, 160, 0)
_LOOP_COLOR = (255, 0, 255)
_PATH_COLOR = (0, 200, 255)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


class RerunViewer:
    """Rerun recording of a run: to the file ``target`` (atomically), or to a spawned viewer when
    ``target`` is None. ``name`` is the recording's name in the viewer."""

    def __init__(self, target: Path | None, name: str = "directfusion"):
        # rerun-sdk is heavy (a Rust extension): imported here, only when a recording is made
        import rerun as rr

        self._rr = rr
        self.target = target
        self._tmp: str | None = None
        self._rec = rr.RecordingStream("directfusion")
        self._rec.set_log_time_enabled(False)  # the frame timeline only: the recording does not depend on
        self._rec.set_log_tick_enabled(False)  # how fast the machine was
        if target is None:
            try:
                self._rec.spawn(connect=True)
            except Exception as e:  # noqa: BLE001 - the SDK raises plain exceptions
                raise DependencyError(f"cannot start the Rerun viewer: {e}") from None
        else:
            try:
                fd, self._tmp = tempfile.mkstemp(prefix=TMP_PREFIX + target.name + ".", dir=target.parent)
                os.fchmod(fd, 0o666 & ~_umask())  # as open() would create it (mkstemp: 0600)
                os.close(fd)
            except OSError as e:
                raise OutputError(f"cannot write the Rerun recording: {e.strerror or e}", target) from None
            self._rec.save(self._tmp)
        self._rec.send_recording_name(name)
        self._rec.log("world", rr.ViewCoordinates.RDF, static=True)
        self._q: queue.Queue = queue.Queue()
        self._lock = threading.Lock()
        self._pending_frames = 0
        self._map_seq = 0
        self._path: dict[int, np.ndarray] = {}  # frame index -> camera position
        self._stamps: dict[int, float] = {}  # frame index -> timestamp
        self._keyframes: dict[int, np.ndarray] = {}  # keyframe id -> position
        self._loops: list[np.ndarray] = []
        self._undistort = None
        self._depth_meter = 1.0
        self._t0: float | None = None
        self.frames_logged = 0
        self.frames_not_shown = 0
        self.maps_logged = 0
        self.error: BaseException | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="rerun-viewer", daemon=True)
        self._thread.start()

    # -- the Viewer protocol (caller threads: only queue work) -------------------------------
    def camera(self, rig: Rig) -> None:
        self._q.put(("camera", rig))

    def frame(self, frame: Frame, T_world_cam: np.ndarray, keyframe_id: int | None = None) -> None:
        T = np.array(T_world_cam, np.float64)
        with self._lock:
            self._path[frame.index] = T[:3, 3].copy()
            self._stamps[frame.index] = frame.timestamp
            if keyframe_id is not None:
                self._keyframes[keyframe_id] = T[:3, 3].copy()
            if self._pending_frames >= MAX_PENDING_FRAMES:
                self.frames_not_shown += 1
                return
            self._pending_frames += 1
        self._q.put(("frame", frame, T, keyframe_id is not None))

    def loop_closure(self, index: int, T_world_a: np.ndarray, T_world_b: np.ndarray) -> None:
        seg = np.stack([np.asarray(T_world_a)[:3, 3], np.asarray(T_world_b)[:3, 3]]).astype(np.float32)
        self._q.put(("loop", index, seg))

    def correct(self, index: int, frame_poses: Mapping[int, np.ndarray],
                keyframe_poses: Mapping[int, np.ndarray]) -> None:
        with self._lock:
            for i, T in frame_poses.items():
                if i in self._path:
                    self._path[i] = np.asarray(T)[:3, 3].copy()
            for k, T in keyframe_poses.items():
                if k in self._keyframes:
                    self._keyframes[k] = np.asarray(T)[:3, 3].copy()
        self._q.put(("path", index))

    def surfels(self, index: int, export: Callable[[], SurfelCloud]) -> None:
        with self._lock:
            self._map_seq += 1
            seq = self._map_seq
        self._q.put(("map", index, export, seq))

    def close(self) -> None:
        """Log what is queued, finish the recording and (for a file) rename it into place."""
        if self._closed:
            return
        self._closed = True
        self._q.put(_END)
        self._thread.join()
        try:
            self._rec.flush()
        finally:
            self._rec.disconnect()
        if self.frames_not_shown:
            log.info("rerun: %d of %d frames not shown (the logging thread was behind)",
                     self.frames_not_shown, self.frames_not_shown + self.frames_logged)
        if self.error is not None:
            self._remove_tmp()
            where = self.target if self.target is not None else None
            raise OutputError(f"the Rerun recording failed: {self.error}", where) from self.error
        if self._tmp is not None:
            try:
                os.replace(self._tmp, self.target)
            except OSError as e:
                self._remove_tmp()
                raise OutputError(f"cannot write the Rerun recording: {e.strerror or e}", self.target) from None
            self._tmp = None

    def abort(self) -> None:
        """Stop logging and remove the temporary file."""
        if self._closed:
            return
        self._closed = True
        with self._lock:
            self._map_seq += 1 << 30  # queued map refreshes are skipped
        try:
            while True:
                self._q.get_nowait()
        except queue.Empty:
            pass
        self._q.put(_END)
        self._thread.join(timeout=10)
        try:
            self._rec.disconnect()
        finally:
            self._remove_tmp()

    def __enter__(self) -> "RerunViewer":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def _remove_tmp(self) -> None:
        if self._tmp is not None:
            try:
                os.unlink(self._tmp)
            except OSError:
                pass
            self._tmp = None

    # -- the logging thread ------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is _END:
                return
            if self.error is not None:
                continue  # keep draining; close() reports the error
            try:
                getattr(self, "_log_" + item[0])(*item[1:])
            except Exception as e:  # noqa: BLE001 - reported by close()
                log.warning("rerun: logging stopped: %s", e)
                self.error = e
            finally:
                if item[0] == "frame":
                    with self._lock:
                        self._pending_frames -= 1

    def _time(self, index: int) -> None:
        """Set both timelines to frame ``index`` (a frame the pipeline has shown already)."""
        self._rec.set_time("frame", sequence=int(index))
        with self._lock:
            t = self._stamps.get(index)
            if self._t0 is None and self._stamps:
                self._t0 = self._stamps[min(self._stamps)]
        if t is not None:
            self._rec.set_time("time", duration=float(t - self._t0))

    def _log_camera(self, rig: Rig) -> None:
        from directfusion.preprocess import Undistorter

        rr = self._rr
        self._undistort = Undistorter(rig)
        K = self._undistort.intrinsics
        self._depth_meter = 1.0 / rig.depth_scale
        self._rec.log("world/camera/image", rr.Pinhole(image_from_camera=K.K, resolution=[K.width, K.height],
                                                        camera_xyz=rr.ViewCoordinates.RDF), static=True)

    def _log_frame(self, frame: Frame, T: np.ndarray, is_keyframe: bool) -> None:
        rr, rec, und = self._rr, self._rec, self._undistort
        self._time(frame.index)
        color, depth = (und.color(frame.color), und.depth(frame.depth)) if und is not None else (frame.color, frame.depth)
        rec.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(color, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if ok:
            rec.log("world/camera/image/color", rr.EncodedImage(contents=jpg.tobytes(), media_type="image/jpeg"))
        rec.log("world/camera/image/depth", rr.DepthImage(depth, meter=self._depth_meter))
        self._log_path_now(is_keyframe)
        self.frames_logged += 1

    def _log_path_now(self, keyframes: bool) -> None:
        rr = self._rr
        with self._lock:
            path = np.array([self._path[i] for i in sorted(self._path)], np.float32)
            kfs = np.array(list(self._keyframes.values()), np.float32).reshape(-1, 3) if keyframes else None
        if len(path) >= 2:
            self._rec.log("world/path", rr.LineStrips3D([path], colors=[_PATH_COLOR], radii=[0.002]))
        if kfs is not None and len(kfs):
            self._rec.log("world/keyframes", rr.Points3D(kfs, colors=[_KEYFRAME_COLOR], radii=[0.01]))

    def _log_path(self, index: int) -> None:
        self._time(index)
        self._log_path_now(True)

    def _log_loop(self, index: int, seg: np.ndarray) -> None:
        self._time(index)
        self._loops.append(seg)
        self._rec.log("world/loops", self._rr.LineStrips3D(self._loops, colors=[_LOOP_COLOR], radii=[0.005]))

    def _log_map(self, index: int, export: Callable[[], SurfelCloud], seq: int) -> None:
        with self._lock:
            if seq < self._map_seq:  # a newer refresh is queued: show that one
                return
        cloud = export()
        self._time(index)
        self._rec.log("world/map", self._rr.Points3D(cloud.positions, colors=cloud.colors, radii=cloud.radii))
        self.maps_logged += 1

    def stats(self) -> dict[str, Any]:
        """What was logged: frames shown and not shown, map refreshes."""
        return {"frames_logged": self.frames_logged, "frames_not_shown": self.frames_not_shown,
                "maps_logged": self.maps_logged}

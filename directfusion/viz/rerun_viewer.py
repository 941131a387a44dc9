"""A :class:`~directfusion.viz.Viewer` that logs a Rerun recording (``--rerun FILE.rrd|spawn``).

Entities, on the ``frame`` timeline (the frame index; ``time``: seconds since the first frame):

==============================  =====================================================================
``world``                       view coordinates RDF (the first camera's optical frame, CONVENTIONS.md)
``world/camera``                ``Transform3D``: ``T_world_cam`` of the frame shown (``IMAGE_MAX_HZ``)
``world/camera/image``          ``Pinhole``: the undistorted colour camera at ``1/IMAGE_STEP`` size, static
``world/camera/image/color``    ``EncodedImage``: the undistorted colour frame, JPEG
``world/camera/image/depth``    ``DepthImage``: the undistorted depth frame (raw units, ``meter``)
``world/path``                  ``LineStrips3D``: the camera's path so far (corrected after a loop)
``world/keyframes``             ``Points3D``: the keyframes' positions so far
``world/loops``                 ``LineStrips3D``: one segment per loop closure, between its keyframes
``world/map``                   ``Points3D``: the surfels (colours, radii) when the pipeline says so
==============================  =====================================================================

A map of more than ``MAX_MAP_POINTS`` surfels is shown by every ``k``-th of them (the smallest
``k`` that fits), their radii times ``sqrt(k)`` so that the shown discs still cover the surface:
the surfels are stored block by block, so a stride thins the map evenly in space, and a viewer
redrawing a few hundred thousand points per refresh stays fluid while the recording stays small.

Logging never holds up the pipeline: calls only queue work for one logging thread, which
resamples and encodes the images and sends everything to a process of its own that imports the
SDK and writes the recording (:mod:`~directfusion.viz.rerun_writer`, which says why: the SDK's
Python code held the GIL the pipeline's threads need); it is started with the viewer, so its
import overlaps the run's start. The camera and its images
are shown at most ``IMAGE_MAX_HZ`` times per second of the capture's clock (a frame is shown when
it comes at least 3/4 of ``1 / IMAGE_MAX_HZ`` after the last one shown, and every keyframe is):
the images are most of the recording's cost, consecutive 30 Hz frames look nearly the same, and
the dense map takes frames at the same rate (``map_max_hz``); every frame's position joins the
path. A frame that arrives while
``MAX_PENDING_FRAMES`` are still waiting is not shown (its pose still joins the path; the count
is logged at the end), and of several map refreshes waiting only the newest is exported. The
images are resampled once, straight from the raw frame to the undistorted pinhole image at every
``IMAGE_STEP``-th pixel (pixel ``u'`` is the full-size undistorted pixel ``IMAGE_STEP * u'``, so
the logged camera is K with fx, fy, cx, cy divided by the step): a viewer needs no more, and it
keeps the recording's cost per frame small (``bench/reconstruct.py --rerun``).

A file is written to a temporary name beside it and renamed into place by :meth:`close`;
:meth:`abort` (an error, Ctrl-C) removes it.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import pickle
import queue
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable, Mapping

import cv2
import numpy as np

from directfusion.errors import DependencyError, OutputError
from directfusion.frame import Frame
from directfusion.io.atomic import remove_created_folders, temporary_beside
from directfusion.io.ply import SurfelCloud
from directfusion.rig import Rig

log = logging.getLogger(__name__)

__all__ = ["RerunViewer", "MAX_PENDING_FRAMES", "JPEG_QUALITY", "IMAGE_STEP", "IMAGE_MAX_HZ", "PATH_EVERY", "MAX_MAP_POINTS",
           "thin_cloud"]

#: frames waiting for the logging thread beyond which new frames are not shown (they hold no
#: copies: the frames' own arrays)
MAX_PENDING_FRAMES = 32
#: JPEG quality of the logged colour frames (OpenCV's scale, 0-100)
JPEG_QUALITY = 85
#: the images are logged at every IMAGE_STEP-th pixel in each direction
IMAGE_STEP = 2
#: the camera and its images are shown at most this many times per second of the capture's clock
IMAGE_MAX_HZ = 15.0
#: the path is logged every PATH_EVERY frames, at keyframes and after corrections
PATH_EVERY = 5
#: at most this many surfels are logged per map refresh (:func:`thin_cloud`)
MAX_MAP_POINTS = 150_000

_END = object()
#: the writer process's program, run by path (it imports no directfusion module)
_WRITER = str(Path(__file__).with_name("rerun_writer.py"))


def thin_cloud(positions: np.ndarray, colors: np.ndarray, radii: np.ndarray,
               max_points: int = MAX_MAP_POINTS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every ``k``-th point of a cloud larger than ``max_points`` (the smallest ``k`` that fits),
    radii times ``sqrt(k)``: ``k`` times fewer discs ``k`` times larger in area cover the same surface."""
    n = len(positions)
    if n <= max_points:
        return positions, colors, radii
    k = -(-n // max_points)
    return positions[::k], colors[::k], radii[::k] * np.float32(np.sqrt(k))


class _Resampler:
    """Raw frame -> undistorted pinhole image at every ``step``-th pixel, in one remap per image."""

    def __init__(self, rig: Rig, step: int):
        cam = rig.color
        mx, my = cam.undistort_maps()  # full-size pinhole pixel -> raw pixel
        mx, my = np.ascontiguousarray(mx[::step, ::step]), np.ascontiguousarray(my[::step, ::step])
        self.m1, self.m2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
        self.n1, self.n2 = cv2.convertMaps(np.rint(mx), np.rint(my), cv2.CV_16SC2, nninterpolation=True)
        self.width, self.height = mx.shape[1], mx.shape[0]
        self.K = np.array([[cam.fx / step, 0.0, cam.cx / step], [0.0, cam.fy / step, cam.cy / step], [0.0, 0.0, 1.0]])

    def color(self, rgb: np.ndarray) -> np.ndarray:
        return cv2.remap(rgb, self.m1, self.m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def depth(self, depth: np.ndarray) -> np.ndarray:
        return cv2.remap(depth, self.n1, self.n2, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


class RerunViewer:
    """Rerun recording of a run: to the file ``target`` (atomically), or to a spawned viewer when
    ``target`` is None. ``name`` is the recording's name in the viewer. The SDK runs in a process
    of its own (:mod:`~directfusion.viz.rerun_writer`), started here so that its import overlaps
    the run's start."""

    def __init__(self, target: Path | None, name: str = "directfusion"):
        if importlib.util.find_spec("rerun") is None:
            raise DependencyError("--rerun needs the rerun-sdk package (pip install rerun-sdk)")
        self.target = target
        self.name = name
        self._tmp: str | None = None
        self._created: Path | None = None  # the folders made for the file: removed again by abort()
        if target is not None:
            self._tmp, self._created = temporary_beside(target)
        self._stderr = tempfile.TemporaryFile()  # the writer's one-line error, read by close()
        # -P: the writer's folder (this package) is not put on its sys.path (Python >= 3.11)
        cmd = [sys.executable, *(["-P"] if sys.version_info >= (3, 11) else []), _WRITER, name,
               *([self._tmp] if self._tmp is not None else [])]
        try:
            self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=self._stderr)
        except OSError as e:
            self._stderr.close()
            self._remove_tmp()
            raise DependencyError(f"cannot start the Rerun recording process: {e.strerror or e}") from None
        self._q: queue.Queue = queue.Queue()
        self._lock = threading.Lock()
        self._pending_frames = 0
        self._map_seq = 0
        self._path: dict[int, np.ndarray] = {}  # frame index -> camera position
        self._stamps: dict[int, float] = {}  # frame index -> timestamp
        self._keyframes: dict[int, np.ndarray] = {}  # keyframe id -> position
        self._loops: list[np.ndarray] = []
        self._resample: _Resampler | None = None
        self._depth_meter = 1.0
        self._t0: float | None = None
        self._since_path = 0
        self._last_shown: float | None = None  # timestamp of the last frame shown (IMAGE_MAX_HZ)
        self.frames_logged = 0
        self.frames_not_shown = 0
        self.maps_logged = 0
        self.cpu_s = 0.0  # CPU time of the logging thread (the writer process's not included)
        self.error: BaseException | None = None
        self._closed = False
        self._aborted = False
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
            elif self._last_shown is not None and frame.timestamp - self._last_shown < 0.75 / IMAGE_MAX_HZ:
                return  # between frames shown (IMAGE_MAX_HZ)
            self._last_shown = frame.timestamp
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
        """Send what is queued, let the writer finish the recording and (for a file) rename it
        into place."""
        if self._closed:
            return
        self._closed = True
        with self._lock:
            last = max(self._path) if self._path else None
        if last is not None:
            self._q.put(("path", last))  # the whole path, whatever PATH_EVERY left out
        self._q.put(_END)
        self._thread.join()
        code = self._proc.wait()
        log.info("rerun: %d frames and %d maps logged, %d frames not shown (the logging thread was behind); "
                 "logging thread CPU %.2f s", self.frames_logged, self.maps_logged, self.frames_not_shown, self.cpu_s)
        failure = self._writer_error(code)
        if failure is not None:
            self._remove_tmp()
            if self.target is None:
                raise DependencyError(f"the Rerun viewer failed: {failure}") from self.error
            raise OutputError(f"the Rerun recording failed: {failure}", self.target) from self.error
        if self._tmp is not None:
            try:
                os.replace(self._tmp, self.target)
            except OSError as e:
                self._remove_tmp()
                raise OutputError(f"cannot write the Rerun recording: {e.strerror or e}", self.target) from None
            self._tmp = None

    def abort(self) -> None:
        """Stop logging, end the writer and remove the temporary file (and the folders made for
        it, when empty)."""
        if self._closed:
            return
        self._closed = True
        self._aborted = True
        with self._lock:
            self._map_seq += 1 << 30  # queued map refreshes are skipped
        try:
            while True:
                self._q.get_nowait()
        except queue.Empty:
            pass
        self._proc.kill()  # a write the logging thread is blocked in fails at once
        self._q.put(_END)
        self._thread.join(timeout=10)
        try:
            self._proc.wait(timeout=10)
        finally:
            self._stderr.close()
            self._remove_tmp()

    def __enter__(self) -> "RerunViewer":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def _writer_error(self, code: int) -> str | None:
        """What went wrong, if anything: the logging thread's own error, or the writer's line
        (a pipe that broke only says that the writer is gone)."""
        try:
            self._stderr.seek(0)
            lines = self._stderr.read().decode(errors="replace").strip().splitlines()
        finally:
            self._stderr.close()
        if self.error is not None and not isinstance(self.error, BrokenPipeError):
            return str(self.error)
        if code == 0 and self.error is None:
            return None
        return lines[-1] if lines else f"the recording process ended with exit code {code}"

    def _remove_tmp(self) -> None:
        """Remove the unfinished file and any folder made for it that is now empty."""
        if self._tmp is not None:
            try:
                os.unlink(self._tmp)
            except OSError:
                pass
            self._tmp = None
            if self.target is not None:
                remove_created_folders(self.target.parent, self._created)

    # -- the logging thread: prepares each item and sends it to the writer -------------------
    def _send(self, *msg: Any) -> None:
        pickle.dump(msg, self._proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
        self._proc.stdin.flush()  # a live viewer sees each item at once

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is _END:
                break
            try:
                if self.error is None:  # after an error: keep draining, close() reports it
                    getattr(self, "_log_" + item[0])(*item[1:])
            except Exception as e:  # noqa: BLE001 - reported by close()
                if not self._aborted and not isinstance(e, BrokenPipeError):  # the writer's own error: close()
                    log.warning("rerun: logging stopped: %s", e)
                self.error = e
            finally:
                if item[0] == "frame":
                    with self._lock:
                        self._pending_frames -= 1
        try:
            if self.error is None and not self._aborted:
                self._send("end")
            self._proc.stdin.close()
        except OSError as e:  # the writer is gone: close() reports why
            if self.error is None and not self._aborted:
                self.error = e
        self.cpu_s = time.thread_time()

    def _time(self, index: int) -> tuple[int, float | None]:
        """Frame ``index`` (one the pipeline has shown already) and its seconds since the first frame."""
        with self._lock:
            t = self._stamps.get(index)
            if self._t0 is None and self._stamps:
                self._t0 = self._stamps[min(self._stamps)]
        return index, (float(t - self._t0) if t is not None else None)

    def _log_camera(self, rig: Rig) -> None:
        self._resample = r = _Resampler(rig, IMAGE_STEP)
        self._depth_meter = 1.0 / rig.depth_scale
        self._send("camera", r.K, r.width, r.height)

    def _log_frame(self, frame: Frame, T: np.ndarray, is_keyframe: bool) -> None:
        r = self._resample
        jpeg = depth = None
        if r is not None:
            ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(r.color(frame.color), cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            jpeg = jpg.tobytes() if ok else None
            depth = r.depth(frame.depth)
        self._send("frame", *self._time(frame.index), T, jpeg, depth, self._depth_meter)
        self._since_path += 1
        if is_keyframe or self._since_path >= PATH_EVERY:
            self._log_path_now(frame.index, is_keyframe)
        self.frames_logged += 1

    def _log_path_now(self, index: int, keyframes: bool) -> None:
        self._since_path = 0
        with self._lock:
            path = np.array([self._path[i] for i in sorted(self._path)], np.float32).reshape(-1, 3)
            kfs = np.array(list(self._keyframes.values()), np.float32).reshape(-1, 3) if keyframes else None
        self._send("path", *self._time(index), path, kfs)

    def _log_path(self, index: int) -> None:
        self._log_path_now(index, True)

    def _log_loop(self, index: int, seg: np.ndarray) -> None:
        self._loops.append(seg)
        self._send("loops", *self._time(index), self._loops)

    def _log_map(self, index: int, export: Callable[[], SurfelCloud], seq: int) -> None:
        with self._lock:
            if seq < self._map_seq:  # a newer refresh is queued: show that one
                return
        cloud = export()
        positions, colors, radii = thin_cloud(cloud.positions, cloud.colors, cloud.radii, MAX_MAP_POINTS)
        self._send("map", *self._time(index), positions, colors, radii)
        self.maps_logged += 1

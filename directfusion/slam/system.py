"""The full real-time system: reader, tracking, local mapping, loop closing and dense-map threads.

:meth:`Reconstruction.run` reads like the paper's Fig. 6:

* **reader** thread: decodes frames ahead into a bounded queue (PNG decoding releases the GIL);
  with ``realtime`` it plays the capture at its own frame rate instead and the tracker always
  gets the newest frame, dropping the ones it had no time for, as with a live camera;
* **tracking** (the calling thread): the direct tracker (:class:`~directfusion.slam.tracker.Tracker`);
  each frame is stored relative to its reference keyframe (``T_kf_cam``), so later corrections of
  that keyframe move it; each new keyframe enters the pose graph at once (:class:`~.mapping.MapGraph`)
  and is queued for
* **local mapping** (:class:`~.mapping.LocalMapper`): direct constraints to nearby recent
  keyframes, windowed pose-graph optimisation, and
* **loop closing** (:class:`~.loop.LoopCloser`): place recognition, ORB + PnP verification, loop
  constraint, global optimisation;
* **dense map** thread: fuses the tracked frames (at most ``map_max_hz`` per second of video) into the surfel map
  (:class:`~directfusion.surfel.SurfelMap`) at ``T_world_kf(anchor) @ T_kf_depth`` (the pose of
  its depth image; the trajectory reports ``T_kf_cam``, the pose at the frame's timestamp), with its surfels
  anchored to the frame's keyframe; when optimisations move keyframes, the map's surfels move with
  their anchors (:meth:`~directfusion.surfel.SurfelMap.apply_anchor_corrections`) before the next
  frame is fused, so a closed loop does not leave doubled walls.

Corrected keyframe poses go back to the tracker between frames
(:meth:`~directfusion.slam.tracker.Tracker.set_keyframe_poses`): tracking continues in the corrected
map. After the last frame the back-end queues drain, the whole graph is optimised once more, the map
takes the final corrections and the trajectory is written from the final keyframe poses.

Threads overlap on two cores because the heavy work releases the GIL (OpenCV decoding, remaps
and PNG work, numpy on whole images in the fusion); ``stats["threads"]`` reports each thread's
CPU time next to the wall time (``bench/reconstruct.py``).
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable

import numpy as np

from directfusion.errors import DirectFusionError, TrackingError
from directfusion.frame import Capture, Frame
from directfusion.geometry import inv_T, pose_delta, se3_log
from directfusion.io.trajectory import Trajectory
from directfusion.slam.loop import LoopCloser, LoopConfig
from directfusion.slam.mapping import KeyframeRecord, LocalMapper, MapGraph, MappingConfig
from directfusion.slam.tracker import LOST, OK, WEAK, Tracker, TrackerConfig, TrackResult
from directfusion.surfel.config import FusionConfig

log = logging.getLogger(__name__)

__all__ = ["ReconstructConfig", "Reconstruction", "ReconstructionResult", "FrameRecord", "reconstruct"]

ON_BAD_FRAME = ("skip", "error")
_END = object()
#: the longest ``--realtime`` waits for one frame, in seconds (see ``_Reader._deliver``)
REALTIME_MAX_WAIT_S = 1.0


@dataclass
class ReconstructConfig:
    """Everything ``reconstruct`` does (written to ``config.yaml``).

    ``realtime``: play the capture at its frame rate (times ``realtime_speed``) and drop frames the
    system has no time for, as a live camera does (default: every frame). ``map``: run the dense
    map at all. ``map_correction_mm``: a keyframe correction moves its surfels once it would move a
    surfel 2 m away by more than this (smaller ones wait; loop closures and the end of the run move
    everything). ``keep_tracker_keyframes``: the tracker keeps at most this many keyframes (it
    relocalises against the 30 most recent; older ones live on in the pose graph), which bounds its
    memory. ``on_bad_frame``: ``skip`` (reported) or ``error``. ``map_lag_frames``: the dense map
    fuses a frame only once tracking is that many frames further and local mapping and loop closing
    have handled every keyframe made until then, so that a loop found a few frames later is closed
    before the frames that revisit the old surface are fused (fusing them with the drifted pose
    would blend the drift into the old surfels); ``map_queue`` must exceed it. ``map_max_hz``: the
    dense map integrates at most this many frames per second of the capture's clock (a frame is
    fused when it comes at least 3/4 of ``1 / map_max_hz`` after the last fused one; 0: every
    frame). At 15 Hz a 30 Hz camera has every second frame fused, a 15 Hz one every frame: the
    map is the dominant cost per frame, and consecutive 30 Hz frames see nearly the same surface.

    One default differs from the stand-alone ``track`` command's, because here the back end pays
    for every keyframe: ``tracker.keyframe_max_rotation_deg`` is 4 (``track``: 3). Each keyframe
    costs ORB features, PnP and direct constraints, an optimisation and a place query (~60 ms of
    CPU), and the back end's constraints make up for the wider spacing (TUM fr1/rpy, 200 frames:
    73 keyframes instead of 93, CPU 10-11.5 s instead of 12-13 s before the faster fusion, ATE
    12.0-12.5 mm as with 3 deg; at 4.5 deg the ATE rises to 14.4-15.3 mm).
    """

    tracker: TrackerConfig = field(default_factory=lambda: TrackerConfig(keyframe_max_rotation_deg=4.0))
    mapping: MappingConfig = field(default_factory=MappingConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    map: bool = True
    realtime: bool = False
    realtime_speed: float = 1.0
    reader_queue: int = 4
    map_queue: int = 16
    backend_queue: int = 32
    final_optimisation: bool = True
    map_correction_mm: float = 10.0
    map_lag_frames: int = 10
    map_max_hz: float = 15.0
    keep_tracker_keyframes: int = 150
    on_bad_frame: str = "skip"
    export_all: bool = False
    preview_pose: str = "overview"

    def __post_init__(self):
        if self.on_bad_frame not in ON_BAD_FRAME:
            raise TrackingError(f"reconstruct config: on_bad_frame must be skip or error, got {self.on_bad_frame!r}")
        if not (self.realtime_speed > 0 and math.isfinite(self.realtime_speed)):
            raise TrackingError(f"reconstruct config: realtime_speed must be positive, got {self.realtime_speed}")
        for name in ("reader_queue", "map_queue", "backend_queue"):
            if int(getattr(self, name)) < 1:
                raise TrackingError(f"reconstruct config: {name} must be at least 1")
        if not (self.map_max_hz >= 0 and math.isfinite(self.map_max_hz)):
            raise TrackingError(f"reconstruct config: map_max_hz must be >= 0 (0: every frame), got {self.map_max_hz}")
        if self.map_lag_frames < 0 or self.map_queue <= self.map_lag_frames:
            raise TrackingError("reconstruct config: map_queue must be larger than map_lag_frames (>= 0)")
        if self.keep_tracker_keyframes < self.tracker.relocalise_candidates:
            raise TrackingError("reconstruct config: keep_tracker_keyframes must cover the tracker's relocalise_candidates")


@dataclass
class FrameRecord:
    """One tracked frame: its pose relative to its anchor keyframe, state and timings."""

    index: int
    timestamp: float
    anchor: int
    T_kf_cam: np.ndarray
    state: str
    keyframe: bool
    relocalised: bool
    prepare_ms: float
    track_ms: float
    fused: bool = False
    fuse_ms: float = 0.0
    T_kf_depth: np.ndarray | None = field(default=None, repr=False)  # the depth image's pose (fusion)

    def to_dict(self) -> dict:
        return {"index": self.index, "timestamp": self.timestamp, "state": self.state, "keyframe": self.keyframe,
                "anchor": self.anchor, "relocalised": self.relocalised, "prepare_ms": round(self.prepare_ms, 3),
                "track_ms": round(self.track_ms, 3), "fused": self.fused, "fuse_ms": round(self.fuse_ms, 3)}


@dataclass
class _FuseItem:
    position: int  # order of the frame among the tracked frames
    index: int
    timestamp: float
    color: np.ndarray
    depth: np.ndarray  # as recorded (units of depth_scale; undistorted in the map thread)
    depth_scale: float
    anchor: int
    T_kf_depth: np.ndarray  # pose of the depth measurement relative to the anchor keyframe
    record: FrameRecord


class _Worker(threading.Thread):
    """A thread running ``step(item)`` for each queued item until the end marker; keeps its CPU time
    and the first exception (re-raised by the pipeline)."""

    def __init__(self, name: str, step: Callable[[Any], None], maxsize: int, stop: threading.Event):
        super().__init__(name=name, daemon=True)
        self.q: queue.Queue = queue.Queue(maxsize=maxsize)
        self.step = step
        self.stop_event = stop
        self.error: BaseException | None = None
        self.cpu_s = 0.0
        self.busy_s = 0.0
        self.items = 0
        self.done = 0  # items handled or skipped (in queue order)
        self.progress = threading.Condition()

    def mark_done(self, n: int = 1) -> None:
        with self.progress:
            self.done += n
            self.progress.notify_all()

    def run(self) -> None:
        try:
            while True:
                item = self.q.get()
                if item is _END or self.stop_event.is_set():
                    break
                t0 = time.perf_counter()
                self.step(item)
                self.busy_s += time.perf_counter() - t0
                self.items += 1
                self.mark_done()
        except BaseException as e:  # noqa: BLE001 - handed to the pipeline
            self.error = e
            self.stop_event.set()
        finally:
            self.cpu_s = time.thread_time()
            with self.progress:
                self.done = 1 << 60  # nothing more will come: nobody waits on this worker
                self.progress.notify_all()

    def put(self, item: Any, block: bool = True) -> bool:
        """Queue ``item``; False when it was dropped (non-blocking and full) or the run stops."""
        while not self.stop_event.is_set():
            try:
                self.q.put(item, block=block, timeout=0.1 if block else None)
                return True
            except queue.Full:
                if not block:
                    return False
        return False

    def finish(self) -> None:
        while self.is_alive():
            try:
                self.q.put(_END, timeout=0.1)
                break
            except queue.Full:
                if self.stop_event.is_set():
                    break
        self.join()


class _Reader(threading.Thread):
    """Decodes frames ahead (bounded queue), or plays them in real time (newest frame wins)."""

    def __init__(self, capture: Capture, limit: int | None, config: ReconstructConfig, stop: threading.Event):
        super().__init__(name="reader", daemon=True)
        self.capture, self.limit, self.config, self.stop_event = capture, limit, config, stop
        self.realtime = config.realtime
        self.q: queue.Queue = queue.Queue(maxsize=1 if config.realtime else config.reader_queue)
        self.error: BaseException | None = None
        self.skipped: list[tuple[int, str]] = []
        self.dropped: list[int] = []
        self.decode_ms: list[float] = []
        self.cpu_s = 0.0
        self.t0: float | None = None
        self._lock = threading.Lock()

    def _indices(self):
        n = len(self.capture)
        if self.limit is not None:
            n = min(n, self.limit)
        return n

    def run(self) -> None:
        try:
            n = self._indices()
            cap = self.capture
            ts = cap.timestamps()[:n] if n else np.zeros(0)
            self.t0 = time.perf_counter()
            speed = self.config.realtime_speed
            if cap.random_access:
                for i in range(n):
                    if self.stop_event.is_set():
                        break
                    if self.realtime and i + 1 < n and self._elapsed() * speed > ts[i + 1] - ts[0]:
                        self.dropped.append(i)  # the camera already delivered the next frame: never read
                        continue
                    t = time.perf_counter()
                    try:
                        frame = cap.frame(i)
                    except DirectFusionError as e:
                        if self.config.on_bad_frame == "error":
                            raise
                        self.skipped.append((i, str(e)))
                        log.info("frame %d skipped: %s", i, e)
                        continue
                    self.decode_ms.append((time.perf_counter() - t) * 1e3)
                    self._deliver(frame, ts[i] - ts[0] if n else 0.0)
            else:
                it = iter(cap)
                for i in range(n):
                    if self.stop_event.is_set():
                        break
                    t = time.perf_counter()
                    try:
                        frame = next(it)
                    except StopIteration:
                        break
                    self.decode_ms.append((time.perf_counter() - t) * 1e3)
                    self._deliver(frame, frame.timestamp - ts[0] if n else 0.0)
        except BaseException as e:  # noqa: BLE001 - handed to the tracking thread
            self.error = e
        finally:
            self.cpu_s = time.thread_time()
            self._put(_END, final=True)

    def _elapsed(self) -> float:
        return time.perf_counter() - (self.t0 or time.perf_counter())

    def _deliver(self, frame: Frame, due: float) -> None:
        if not self.realtime:
            self._put(frame)
            return
        wait = due / self.config.realtime_speed - self._elapsed()
        if wait > REALTIME_MAX_WAIT_S:
            # a gap in the capture's clock (a paused recording, a wrong stamp unit): wait no longer
            # than this, as a camera that resumes, and move the playback clock on by the rest so the
            # frames after the gap are not all late
            self.t0 -= wait - REALTIME_MAX_WAIT_S
            wait = REALTIME_MAX_WAIT_S
        if wait > 0:
            time.sleep(wait)
        with self._lock:  # newest frame wins: an unconsumed one is dropped
            try:
                old = self.q.get_nowait()
                if old is not _END:
                    self.dropped.append(old.index)
            except queue.Empty:
                pass
            self.q.put_nowait(frame)

    def _put(self, item: Any, final: bool = False) -> None:
        if self.realtime and final:
            while True:
                with self._lock:
                    try:
                        self.q.put_nowait(item)
                        return
                    except queue.Full:  # let the last frame be consumed first (lock released)
                        pass
                if self.stop_event.is_set():
                    try:
                        self.q.get_nowait()
                    except queue.Empty:
                        pass
                time.sleep(0.002)
        while not self.stop_event.is_set() or final:
            try:
                self.q.put(item, timeout=0.1)
                return
            except queue.Full:
                if final and self.stop_event.is_set():
                    try:
                        self.q.get_nowait()
                    except queue.Empty:
                        pass

    def get(self) -> Any:
        if self.realtime:
            while True:
                with self._lock:
                    try:
                        return self.q.get_nowait()
                    except queue.Empty:
                        pass
                time.sleep(0.0005)
        return self.q.get()


@dataclass
class ReconstructionResult:
    """What :meth:`Reconstruction.run` produced (see :meth:`write` for the files)."""

    trajectory: Trajectory
    keyframes: Trajectory
    frames: list[FrameRecord]
    fusion: Any  # directfusion.surfel.FusionResult (None without a map)
    stats: dict
    config: ReconstructConfig
    graph: MapGraph = field(repr=False, default=None)

    @property
    def summary(self) -> dict:
        return self.stats["summary"]

    def write(self, out_dir, source: str = "", extra: dict | None = None) -> dict:
        """Write ``keyframes.tum``, ``map.ply``, ``preview.png``, ``stats.json`` and, last,
        ``trajectory.tum`` (its presence marks a complete run) into ``out_dir``, atomically."""
        import json
        from pathlib import Path

        from directfusion.io.atomic import atomic_write_text
        from directfusion.io.images import write_color
        from directfusion.io.ply import write_surfel_ply
        from directfusion.io.trajectory import write_tum
        from directfusion.surfel.preview import render_preview

        out = Path(out_dir)
        paths = {k: out / n for k, n in (("trajectory", "trajectory.tum"), ("keyframes", "keyframes.tum"),
                                          ("map", "map.ply"), ("preview", "preview.png"), ("stats", "stats.json"))}
        header = "directfusion reconstruct: T_world_cam of the colour camera" + (f"\nsource: {source}" if source else "")
        write_tum(paths["keyframes"], self.keyframes, header + "\nkeyframes only (final pose-graph poses)")
        stats = {**(extra or {}), **self.stats}
        if self.fusion is not None:
            write_surfel_ply(paths["map"], self.fusion.cloud, comment="directfusion reconstruct surfel map")
            if len(self.fusion.poses):
                rgb, _, T_prev, what = render_preview(self.fusion, self.config.preview_pose)
                write_color(paths["preview"], rgb)
                stats["preview"] = {"view": what, "spec": self.config.preview_pose, "T_world_cam": T_prev.tolist()}
        # one line per section and per frame: readable and diff-friendly
        parts = [f" {json.dumps(k)}: {json.dumps(v, allow_nan=False)}" for k, v in stats.items()]
        frames = ",\n  ".join(json.dumps(f.to_dict(), allow_nan=False) for f in self.frames)
        parts.append(' "frames": [\n  ' + frames + "\n ]")
        atomic_write_text(paths["stats"], "{\n" + ",\n".join(parts) + "\n}\n")
        write_tum(paths["trajectory"], self.trajectory, header)  # last: marks a complete run
        return {k: p for k, p in paths.items() if p.exists()}


class Reconstruction:
    """The four-thread system (module docstring). ``run(capture)`` does one capture.

    Args:
        rig: the registered rig of the captures (its colour camera).
        config: :class:`ReconstructConfig`.
    """

    def __init__(self, rig, config: ReconstructConfig | None = None):
        rig.require_registered()
        self.rig = rig
        config = config or ReconstructConfig()
        # local mapping chosen for the colour camera's shutter (MappingConfig.resolved)
        readout = rig.cameras[rig.color_camera].readout_s
        self.config = replace(config, mapping=config.mapping.resolved(readout))

    # -- table of contents -------------------------------------------------------------------
    def run(self, capture: Capture, progress: Callable[[FrameRecord, dict], None] | None = None,
            max_frames: int | None = None) -> ReconstructionResult:
        """Reconstruct ``capture`` (see the module docstring); ``progress(frame, info)`` after each frame."""
        self._setup(capture)
        try:
            self._start_threads(capture, max_frames)
            self._track_all(progress)
            self._drain_backend()
            self._final_optimisation()
            self._drain_map()
            return self._result()
        finally:
            self._shutdown()

    # -- stages ------------------------------------------------------------------------------
    def _setup(self, capture: Capture) -> None:
        from directfusion.preprocess import Undistorter

        cfg = self.config
        capture.rig.require_registered(capture.path)
        self.capture = capture
        self.tracker = Tracker(capture.rig, cfg.tracker)
        self.intrinsics = self.tracker.intrinsics
        self.graph = MapGraph()
        self.mapper = LocalMapper(self.graph, cfg.mapping, self.tracker.options, self.intrinsics)
        self.closer = LoopCloser(self.graph, cfg.loop, self.intrinsics, self.tracker.options, cfg.mapping.readout_s)
        self.undistort = Undistorter(capture.rig)
        self.smap = None
        if cfg.map:
            from directfusion.surfel.map import SurfelMap

            self.smap = SurfelMap(self.intrinsics, cfg.fusion)
        self.frames: list[FrameRecord] = []
        self.stop = threading.Event()
        self._synced = 0
        self._applied: dict[int, np.ndarray] = {}  # anchor -> pose the map's surfels reflect
        self._pending: set[int] = set()
        self._map_seen = 0
        self._map_loop_seen = 0
        self.corrections: list[dict] = []
        self.fuse_dropped = 0
        self.map_wait_s = 0.0
        self.backend_skipped = 0
        self.fusion_frames: list = []
        self.fused_poses: dict[int, np.ndarray] = {}
        self.track_cpu_s = 0.0
        self._tracked = threading.Condition()
        self._kf_counts: list[int] = []  # keyframes in the graph after each tracked frame
        self._tracking_done = False
        self._last_map_t: float | None = None
        self._last_pose: tuple[float, np.ndarray] | None = None  # (timestamp, T_world_cam) of the last tracked frame
        self._held: tuple | None = None  # (record, T_world_cam and timestamp of the frame before) of the newest keyframe

    def _start_threads(self, capture: Capture, max_frames: int | None) -> None:
        cfg = self.config
        self.t_start = time.perf_counter()
        self.cpu_start = time.process_time()
        self.reader = _Reader(capture, max_frames, cfg, self.stop)
        self.mapping_thread = _Worker("local-mapping", self._map_keyframe, cfg.backend_queue, self.stop)
        self.loop_thread = _Worker("loop-closing", self._close_loops, cfg.backend_queue, self.stop)
        self.map_thread = _Worker("dense-map", self._fuse, cfg.map_queue, self.stop)
        self.reader.start()
        if cfg.mapping.enabled:
            self.mapping_thread.start()
        if cfg.loop.enabled:
            self.loop_thread.start()
        if self.smap is not None:
            self.map_thread.start()

    def _track_all(self, progress) -> None:
        t0 = time.perf_counter()
        cpu0 = time.thread_time()
        n = 0
        while True:
            item = self.reader.get()
            if item is _END:
                break
            self._check_workers()
            self._sync_tracker()
            rec = self._track(item)
            n += 1
            if progress is not None:
                el = max(time.perf_counter() - t0, 1e-9)
                progress(rec, {"fps": n / el, "keyframes": len(self.graph), "loops": len(self.closer.closures),
                               "dropped": len(self.reader.dropped)})
        if self._held is not None:  # the last keyframe: no frame after it
            self._submit(self._held[0])
            self._held = None
        self.track_wall_s = time.perf_counter() - t0
        self.track_cpu_s = time.thread_time() - cpu0
        with self._tracked:
            self._tracking_done = True
            self._tracked.notify_all()
        self.reader.join()
        if self.reader.error is not None:
            raise self.reader.error
        self._check_workers()
        if not self.frames:
            if self.reader.skipped:
                i, why = self.reader.skipped[0]
                raise TrackingError(f"no frame could be read ({len(self.reader.skipped)} unreadable; frame {i}: {why})")
            raise TrackingError("the capture holds no frames", self.capture.path)

    def _drain_backend(self) -> None:
        for w in (self.mapping_thread, self.loop_thread):
            if w.is_alive():
                w.finish()
        self._check_workers()
        self.mapper.finish()

    def _final_optimisation(self) -> None:
        self.final_opt = None
        counts = self.graph.edge_counts()
        if self.config.final_optimisation and (counts.get("local", 0) + counts.get("loop", 0)) > 0:
            self.graph.optimize(kind="final", iterations=self.config.loop.iterations, loop_scale=self.config.loop.robust_scale)
            self.final_opt = self.graph.log[-1]

    def _drain_map(self) -> None:
        if self.map_thread.is_alive():
            self.map_thread.finish()
        self._check_workers()
        if self.smap is not None:
            self._correct_map(force=True, everything=True)

    # -- tracking thread ---------------------------------------------------------------------
    def _sync_tracker(self) -> None:
        """Hand the tracker the keyframe poses the back end corrected since the last frame."""
        if self.graph.version == self._synced:
            return
        moved, v = self.graph.changed_since(self._synced)
        ids = {kf.id for kf in self.tracker.keyframes}
        poses = {k: T for k, T in moved.items() if k in ids}
        if poses:
            self.tracker.set_keyframe_poses(poses)
        self._synced = v

    def _tracker_kf(self, kf_id: int):
        for kf in reversed(self.tracker.keyframes):
            if kf.id == kf_id:
                return kf
        return None

    def _track(self, frame: Frame) -> FrameRecord:
        tr = self.tracker
        ref = tr.reference
        parent = ref.id if ref is not None and ref.id >= 0 else (tr.last_keyframe.id if tr.last_keyframe else -1)
        t0 = time.perf_counter()
        prepared = tr.prepare(frame.color, frame.depth, frame.depth_scale)
        t1 = time.perf_counter()
        res = tr.track_prepared(prepared, frame.index, frame.timestamp, frame.depth_timestamp)
        t2 = time.perf_counter()
        prev = self._last_pose
        good = res.state != LOST and not res.relocalised
        if self._held is not None:  # the keyframe of the frame before: its angular velocity, centred
            rec, T_before, t_before = self._held
            if good and T_before is not None and frame.timestamp > t_before:
                rec.angular_velocity = se3_log(inv_T(T_before) @ res.T_world_cam)[3:] / (frame.timestamp - t_before)
            self._submit(rec)
            self._held = None
        self._last_pose = (frame.timestamp, res.T_world_cam) if good else None
        if res.is_keyframe:
            rec = self._new_keyframe(res, parent, prepared)
            if prev is not None and good:
                rec.angular_velocity = se3_log(inv_T(prev[1]) @ res.T_world_cam)[3:] / max(frame.timestamp - prev[0], 1e-6)
            self._held = (rec, prev[1] if prev is not None and good else None, prev[0] if prev is not None else 0.0)
        anchor_kf = self._tracker_kf(res.keyframe_id) if res.keyframe_id >= 0 else None
        T_wd = res.T_world_depth if res.T_world_depth is not None else res.T_world_cam
        if anchor_kf is not None:
            T_kf_w = inv_T(anchor_kf.T_world_kf)
        elif res.keyframe_id in self.graph:
            T_kf_w = inv_T(self.graph.pose(res.keyframe_id))
        else:
            T_kf_w = np.eye(4)
        T_kf_cam = T_kf_w @ res.T_world_cam  # the pose at the timestamp (trajectory)
        T_kf_depth = T_kf_w @ T_wd  # the pose of the depth image (fusion)
        rec = FrameRecord(frame.index, frame.timestamp, res.keyframe_id, T_kf_cam, res.state, res.is_keyframe,
                          res.relocalised, (t1 - t0) * 1e3, (t2 - t1) * 1e3, T_kf_depth=T_kf_depth)
        self.frames.append(rec)
        with self._tracked:
            self._kf_counts.append(len(self.graph))
            self._tracked.notify_all()
        if (self.smap is not None and res.state != LOST and res.keyframe_id in self.graph
                and self._map_due(frame.timestamp)):
            item = _FuseItem(len(self.frames) - 1, frame.index, frame.timestamp, frame.color, frame.depth,
                             frame.depth_scale, res.keyframe_id, T_kf_depth, rec)
            if not self.map_thread.put(item, block=not self.config.realtime):
                self.fuse_dropped += 1
        return rec

    def _map_due(self, timestamp: float) -> bool:
        """Whether a tracked frame at ``timestamp`` goes to the dense map (``map_max_hz``)."""
        hz = self.config.map_max_hz
        if hz > 0 and self._last_map_t is not None and timestamp - self._last_map_t < 0.75 / hz:
            return False
        self._last_map_t = timestamp
        return True

    def _new_keyframe(self, res: TrackResult, parent: int, prepared) -> KeyframeRecord:
        """Add the new keyframe to the graph; its record goes to the back end one frame later
        (:meth:`_submit`), once its angular velocity can be centred on it (rolling shutter)."""
        tr = self.tracker
        kf = tr.keyframes[-1]
        pkf = self._tracker_kf(parent) if parent >= 0 else None
        T_parent_kf = inv_T(pkf.T_world_kf) @ kf.T_world_kf if pkf is not None else np.eye(4)
        c = self.config.mapping
        lvl = min(1, len(kf.levels) - 1)
        rec = KeyframeRecord(kf.id, res.index, res.timestamp, parent if pkf is not None else -1, T_parent_kf,
                             res.relocalised, levels=list(kf.levels), pyramid=prepared.pyramid,
                             loop_level=kf.levels[-1], gray8=lambda kf=kf: kf.gray, depth=kf.depth,
                             median_depth=float(kf.levels[lvl].median_depth))
        info = c.information(c.relocalised_weight if res.relocalised else 1.0)
        self.graph.add_keyframe(kf.id, rec.parent, T_parent_kf, kf.T_world_kf, info)
        excess = len(tr.keyframes) - self.config.keep_tracker_keyframes
        if excess > 0:
            del tr.keyframes[:excess]
        return rec

    def _submit(self, rec: KeyframeRecord) -> None:
        """Queue a keyframe record for local mapping and loop closing."""
        block = not self.config.realtime
        if self.config.mapping.enabled and not self.mapping_thread.put(rec, block=block):
            self.backend_skipped += 1
            self.mapping_thread.mark_done()
        if self.config.loop.enabled and not self.loop_thread.put(rec, block=block):
            self.backend_skipped += 1
            self.loop_thread.mark_done()
        if not self.config.mapping.enabled:
            rec.levels = rec.pyramid = None
        if not self.config.loop.enabled:
            rec.gray8 = rec.depth = None

    def _check_workers(self) -> None:
        for w in (self.mapping_thread, self.loop_thread, self.map_thread):
            if w.error is not None:
                raise w.error

    # -- back-end threads --------------------------------------------------------------------
    def _map_keyframe(self, rec: KeyframeRecord) -> None:
        self.mapper.process(rec)

    def _close_loops(self, rec: KeyframeRecord) -> None:
        self.closer.process(rec)

    # -- dense-map thread --------------------------------------------------------------------
    def _wait_for_backend(self, position: int) -> None:
        """Block until tracking is ``map_lag_frames`` past ``position`` (or done) and the back end has
        handled every keyframe made until then (see :class:`ReconstructConfig`)."""
        lag = self.config.map_lag_frames
        with self._tracked:
            while not self._tracking_done and len(self._kf_counts) <= position + lag and not self.stop.is_set():
                self._tracked.wait(0.1)
            k = self._kf_counts[min(position + lag, len(self._kf_counts) - 1)]
        for w, on in ((self.mapping_thread, self.config.mapping.enabled), (self.loop_thread, self.config.loop.enabled)):
            if not on:
                continue
            with w.progress:
                while w.done < k and not self.stop.is_set():
                    w.progress.wait(0.1)

    def _fuse(self, item: _FuseItem) -> None:
        t_wait = time.perf_counter()
        self._wait_for_backend(item.position)
        t0 = time.perf_counter()
        self.map_wait_s += t0 - t_wait
        self._correct_map()
        anchor = item.anchor
        A = self._applied.get(anchor)
        if A is None:
            A = self.graph.pose(anchor)
            self._applied[anchor] = A
        T = A @ item.T_kf_depth
        color = self.undistort.color(item.color)
        depth = self.undistort.depth(item.depth).astype(np.float32) * np.float32(item.depth_scale)
        st = self.smap.integrate(depth, color, T, item.timestamp, item.index, anchor=anchor)
        item.record.fused = st.status == "fused"
        item.record.fuse_ms = (time.perf_counter() - t0) * 1e3
        if item.record.fused:
            self.fused_poses[item.index] = T
        self.fusion_frames.append(st)

    def _correct_map(self, force: bool = False, everything: bool = False) -> None:
        """Move the surfels of keyframes the back end corrected (see ``map_correction_mm``)."""
        g = self.graph
        if g.version == self._map_seen and not everything:
            return
        moved, v = g.changed_since(self._map_seen)
        self._map_seen = v
        self._pending |= set(moved) & set(self._applied)
        if g.loop_version > self._map_loop_seen:
            self._map_loop_seen = g.loop_version
            force = True
        if everything:
            self._pending |= set(self._applied)
        if not self._pending:
            return
        t0 = time.perf_counter()
        P = g.poses(self._pending)
        thr = self.config.map_correction_mm * 1e-3
        corr = {}
        for k, Tn in P.items():
            C = Tn @ inv_T(self._applied[k])
            dt, dr = pose_delta(C)
            if dt + math.radians(dr) * 2.0 > (1e-9 if force else thr):
                corr[k] = C
        if not corr:
            return
        moved_surfels = self.smap.apply_anchor_corrections(corr)
        for k in corr:
            self._applied[k] = P[k]
            self._pending.discard(k)
        self.corrections.append({"anchors": len(corr), "surfels": moved_surfels, "forced": force,
                                 "ms": (time.perf_counter() - t0) * 1e3})

    # -- results -----------------------------------------------------------------------------
    def _result(self) -> ReconstructionResult:
        from directfusion.surfel.pipeline import FusionResult, peak_rss_mib

        cfg = self.config
        wall = time.perf_counter() - self.t_start
        cpu = time.process_time() - self.cpu_start
        P = self.graph.poses()
        poses = []
        for f in self.frames:
            base = P.get(f.anchor)
            poses.append(base @ f.T_kf_cam if base is not None else f.T_kf_cam)
        traj = Trajectory.from_poses([f.timestamp for f in self.frames], poses)
        # keyframes at their stamps (graph nodes are exposure poses; a keyframe's T_kf_cam moves
        # its exposure pose to its stamp, CONVENTIONS.md)
        kf_rec = {f.anchor: f for f in self.frames if f.keyframe}
        kf_ids = [k for k in sorted(P) if k in kf_rec]
        kfs = Trajectory.from_poses([kf_rec[k].timestamp for k in kf_ids], [P[k] @ kf_rec[k].T_kf_cam for k in kf_ids])
        fusion = None
        if self.smap is not None:
            final = {f.index: P[f.anchor] @ f.T_kf_depth for f in self.frames if f.fused and f.anchor in P}
            fusion = FusionResult(map=self.smap, cloud=self.smap.export(stable_only=not cfg.export_all),
                                  frames=self.fusion_frames, skipped={}, poses=final, intrinsics=self.intrinsics,
                                  wall_s=wall, config=cfg.fusion, stable_only=not cfg.export_all)
        stats = self._stats(wall, cpu, fusion, peak_rss_mib())
        return ReconstructionResult(traj, kfs, self.frames, fusion, stats, cfg, self.graph)

    def _stats(self, wall: float, cpu: float, fusion, peak) -> dict:
        def dist(v) -> dict:
            a = np.asarray(v, np.float64)
            if not len(a):
                return {"n": 0}
            return {"n": int(len(a)), "median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)),
                    "max_ms": float(a.max()), "total_s": float(a.sum() / 1e3)}

        fr = self.frames
        states = [f.state for f in fr]
        opt = self.graph.log
        threads = {
            "reader": {"cpu_s": self.reader.cpu_s},
            "tracking": {"cpu_s": self.track_cpu_s, "wall_s": getattr(self, "track_wall_s", 0.0)},
            "local_mapping": {"cpu_s": self.mapping_thread.cpu_s, "busy_s": self.mapping_thread.busy_s},
            "loop_closing": {"cpu_s": self.loop_thread.cpu_s, "busy_s": self.loop_thread.busy_s},
            "dense_map": {"cpu_s": self.map_thread.cpu_s, "busy_s": self.map_thread.busy_s,
                          "waiting_for_backend_s": self.map_wait_s},
        }
        named = sum(t["cpu_s"] for t in threads.values())
        threads["other"] = {"cpu_s": max(cpu - named, 0.0), "note": "OpenCV/numpy helper threads, surfel measurement worker, final steps"}
        summ = {
            "frames_in_capture": self.reader._indices(),
            "frames": len(fr),
            "dropped_realtime": len(self.reader.dropped),
            "skipped_unreadable": len(self.reader.skipped),
            "keyframes": len(self.graph),
            "ok": states.count(OK), "weak": states.count(WEAK), "lost": states.count(LOST),
            "relocalised": sum(f.relocalised for f in fr),
            "fused": sum(f.fused for f in fr),
            "map_dropped_realtime": self.fuse_dropped,
            "backend_skipped_realtime": self.backend_skipped,
            "loop_closures": len(self.closer.closures),
            "wall_s": wall,
            "fps": len(fr) / max(wall, 1e-9),
            "cpu_s": cpu,
            "cpu_per_wall": cpu / max(wall, 1e-9),
            "peak_rss_mib": peak,
        }
        if fusion is not None:
            counts = self.smap.counts()
            summ.update({"surfels_exported": len(fusion.cloud), "surfels": counts["surfels"], "stable": counts["stable"],
                         "map_bytes": counts["bytes"]})
        edges = self.graph.edge_counts()
        return {
            "summary": summ,
            "threads": threads,
            "stages": {
                "decode": dist(self.reader.decode_ms),
                "prepare": dist([f.prepare_ms for f in fr]),
                "track": dist([f.track_ms for f in fr]),
                "fuse": dist([f.fuse_ms for f in fr if f.fused]),
                "local_mapping": dist([s["ms"] for s in self.mapper.stats]),
                "loop_closing": dist([s["ms"] for s in self.closer.stats]),
                "optimisation_local": dist([o["ms"] for o in opt if o["kind"] == "local"]),
                "optimisation_loop": dist([o["ms"] for o in opt if o["kind"] in ("loop", "final")]),
                "map_corrections": dist([c["ms"] for c in self.corrections]),
            },
            "graph": {"keyframes": len(self.graph), "edges": edges, "optimisations": len(opt),
                      "final": getattr(self, "final_opt", None)},
            "loop_closures": [lc.to_dict() for lc in self.closer.closures],
            "loop": self.closer.summary(),
            "map_corrections": {"count": len(self.corrections), "surfels_moved": sum(c["surfels"] for c in self.corrections)},
            "skipped_frames": [{"index": i, "reason": r} for i, r in self.reader.skipped],
            "dropped_frames": list(self.reader.dropped),
        }

    def _shutdown(self) -> None:
        self.stop.set()
        for w in (getattr(self, n, None) for n in ("mapping_thread", "loop_thread", "map_thread")):
            if w is not None and w.is_alive():
                w.finish()
        r = getattr(self, "reader", None)
        if r is not None and r.is_alive():
            try:  # unblock a reader waiting on a full queue
                while True:
                    r.q.get_nowait()
            except queue.Empty:
                pass
            r.join(timeout=5)
        if getattr(self, "smap", None) is not None:
            self.smap.close()


def reconstruct(capture: Capture, config: ReconstructConfig | None = None,
                progress: Callable[[FrameRecord, dict], None] | None = None,
                max_frames: int | None = None) -> ReconstructionResult:
    """Reconstruct a registered capture with the full system (see :class:`Reconstruction`)."""
    return Reconstruction(capture.rig, config).run(capture, progress, max_frames)

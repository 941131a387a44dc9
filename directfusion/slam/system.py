"""The full real-time system: reader, tracking, local mapping, loop closing and dense-map threads.

:meth:`Reconstruction.run` reads like the paper's Fig. 6 (one method per stage):

* **reader** (:class:`~.threads.FrameReader`): decodes frames ahead into a bounded channel, or
  with ``realtime`` plays the capture at its own frame rate, the newest frame replacing one the
  tracker had no time for, as with a live camera;
* **tracking** (the calling thread): the direct tracker (:class:`~directfusion.slam.tracker.Tracker`);
  each frame is stored relative to its reference keyframe (``T_kf_cam``), so later corrections of
  that keyframe move it; each new keyframe enters the pose graph at once (:class:`~.mapping.MapGraph`)
  and is handed to
* **local mapping** (:class:`~.mapping.LocalMapper`): direct and ORB constraints to nearby recent
  keyframes, windowed pose-graph optimisation, and
* **loop closing** (:class:`~.loop.LoopCloser`): place recognition, ORB + PnP verification of
  revisits, loop constraint, global optimisation;
* **dense map** (:class:`~.mapfeed.MapFeeder`): fuses the tracked frames into the surfel map once
  the back end has caught up, at their anchors' corrected poses, and moves the surfels when the
  graph corrects their anchors.

Threads hand work to each other through channels and wait through progress counts
(:mod:`.threads`); the graph is the one shared state (thread-safe, versioned). Corrected keyframe
poses go back to the tracker between frames (:meth:`~directfusion.slam.tracker.Tracker.set_keyframe_poses`).
After the last frame the back-end channels drain, the whole graph is optimised once more, the map
takes the final corrections and the trajectory is made from the final keyframe poses.
:class:`~.runstats.RunStatistics` gathers what each part measured for ``stats.json``. A viewer
(:mod:`directfusion.viz`, the null viewer by default) is shown each tracked frame with its pose
(tracking thread), each loop closure with the path it corrected (tracking thread, at the next
frame), and the surfel map when the map thread fuses a frame of a keyframe newer than the map
shown last (at most every ``VIEW_MAP_EVERY_S`` of capture time) or has moved the surfels for a
loop closure, and at the end (the final poses and map).

Identical inputs and settings give byte-identical outputs (without ``realtime``, which drops
frames by the clock): the threads work in **lockstep**. Every hand-over is in frame order; local
mapping and loop closing take turns per keyframe (mapping of keyframe k, then its loop check, then
mapping of k + 1); the tracker adds a keyframe to the graph, and takes the back end's corrections,
only once the back end has handled every keyframe before it (it overlaps with the back end on the
frames in between); the dense map fuses a frame at the poses the graph had after a given number
of back-end steps (:meth:`~.mapfeed.MapFeeder.backend_step` records each step's changes), not at
whatever the graph holds when the map thread gets to it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable

import numpy as np

from directfusion.blas import blas_threads
from directfusion.config import ConfigError, option, validate
from directfusion.errors import TrackingError
from directfusion.frame import Capture, Frame
from directfusion.geometry import inv_T, se3_log
from directfusion.io.outputs import write_outputs
from directfusion.io.trajectory import Trajectory
from directfusion.preprocess import Undistorter
from directfusion.slam.loop import LoopCloser, LoopConfig
from directfusion.slam.mapfeed import FuseItem, KeyframeLog, MapFeeder
from directfusion.slam.mapping import FeaturesConfig, KeyframeFeatures, KeyframeRecord, LocalMapper, MapGraph, MappingConfig
from directfusion.slam.runstats import RunStatistics
from directfusion.slam.threads import END, FrameReader, Worker
from directfusion.slam.tracker import LOST, Tracker, TrackerConfig, TrackResult, report_lost
from directfusion.surfel.config import FusionConfig
from directfusion.surfel.map import SurfelMap
from directfusion.surfel.pipeline import FusionResult
from directfusion.surfel.render import render_previews
from directfusion.viz import NULL_VIEWER, VIEW_MAP_EVERY_S, Viewer

log = logging.getLogger(__name__)

__all__ = ["ReconstructConfig", "Reconstruction", "ReconstructionResult", "FrameRecord", "reconstruct"]

ON_BAD_FRAME = ("skip", "error")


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

    ``features``: the keyframes' ORB features, one setting for local mapping and loop closing
    (:class:`~directfusion.slam.mapping.FeaturesConfig`; its ``readout_s`` defaults to the rig's
    colour camera's, and so does ``mapping.strategy``).

    One default differs from the stand-alone ``track`` command's, because here the back end pays
    for every keyframe: ``tracker.keyframe_max_rotation_deg`` is 4 (``track``: 3). Each keyframe
    costs ORB features, PnP and direct constraints, an optimisation and a place query, and the
    back end's constraints make up for the wider spacing; the 4 degrees were chosen on TUM fr1/rpy
    frames 0-199 (fitted there; ``bench/reconstruct.py`` measures it, bench/RESULTS.md).
    """

    tracker: TrackerConfig = field(default_factory=lambda: TrackerConfig(keyframe_max_rotation_deg=4.0))
    mapping: MappingConfig = field(default_factory=MappingConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    map: bool = True
    realtime: bool = False
    realtime_speed: float = option(1.0, gt=0)
    reader_queue: int = option(4, ge=1)
    map_queue: int = option(16, ge=1)
    backend_queue: int = option(32, ge=1)
    final_optimisation: bool = True
    map_correction_mm: float = option(10.0, ge=0)
    map_lag_frames: int = option(10, ge=0)
    map_max_hz: float = option(15.0, ge=0)  # 0: every frame
    keep_tracker_keyframes: int = option(150, ge=1)
    on_bad_frame: str = option("skip", choices=ON_BAD_FRAME)
    export_all: bool = False
    preview_pose: str = "first"

    def __post_init__(self):
        validate(self)
        if self.map_queue <= self.map_lag_frames:
            raise ConfigError(f"map_queue ({self.map_queue}) must be larger than map_lag_frames ({self.map_lag_frames})")
        if self.keep_tracker_keyframes < self.tracker.relocalise_candidates:
            raise ConfigError(f"keep_tracker_keyframes ({self.keep_tracker_keyframes}) must cover the tracker's "
                              f"relocalise_candidates ({self.tracker.relocalise_candidates})")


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
class ReconstructionResult:
    """What :meth:`Reconstruction.run` produced (see :meth:`write` for the files).

    ``complete`` is False for the partial result of a run that failed (handed to ``on_failure``):
    the frames tracked until then at the graph's poses of that moment, and ``error``.
    """

    trajectory: Trajectory
    keyframes: Trajectory
    frames: list[FrameRecord]
    fusion: Any  # directfusion.surfel.FusionResult (None without a map)
    stats: dict  # {"summary": {...}, sections...} (the frames are in ``frames``)
    config: ReconstructConfig
    graph: MapGraph = field(repr=False, default=None)
    complete: bool = True
    error: str | None = None

    @property
    def summary(self) -> dict:
        return self.stats["summary"]

    def write(self, out_dir, source: str = "", extra: dict | None = None) -> dict:
        """Write ``keyframes.tum``, ``map.ply``, ``preview.png``, ``overview.png``, ``stats.json`` and, last,
        ``trajectory.tum`` (``trajectory.partial.tum`` for an incomplete run) into ``out_dir``
        (:func:`directfusion.io.outputs.write_outputs`)."""
        header = "directfusion reconstruct: T_world_cam of the colour camera" + (f"\nsource: {source}" if source else "")
        sections = {**(extra or {}), **{k: v for k, v in self.stats.items() if k != "summary"}}
        cloud = preview = overview = None
        if self.fusion is not None:
            cloud = self.fusion.cloud
            if len(self.fusion.poses):
                views, entries = render_previews(self.fusion, self.config.preview_pose)
                preview, overview = views["preview"], views["overview"]
                sections.update(entries)
        summary = dict(self.summary)
        if self.error is not None:
            summary["error"] = self.error
        return write_outputs(out_dir, summary=summary, frames=[f.to_dict() for f in self.frames], sections=sections,
                             trajectory=self.trajectory, keyframes=self.keyframes, cloud=cloud, preview=preview,
                             overview=overview, header=header, map_comment="directfusion reconstruct surfel map",
                             complete=self.complete)


class Reconstruction:
    """The four-thread system (module docstring). ``run(capture)`` does one capture.

    Args:
        rig: the registered rig of the captures (its colour camera).
        config: :class:`ReconstructConfig`.
        viewer: shown the frames, loop closures and map (:mod:`directfusion.viz`; nothing by default).
    """

    def __init__(self, rig, config: ReconstructConfig | None = None, viewer: Viewer = NULL_VIEWER):
        rig.require_registered()
        self.rig = rig
        config = config or ReconstructConfig()
        # the features' readout time and local mapping's strategy chosen for the colour camera's
        # shutter where the config leaves them open (written to config.yaml as chosen)
        f = config.features
        readout = rig.cameras[rig.color_camera].readout_s if f.readout_s is None else f.readout_s
        self.config = replace(config, features=replace(f, readout_s=float(readout)),
                              mapping=config.mapping.resolved(readout))
        self.viewer = viewer

    # -- table of contents -------------------------------------------------------------------
    def run(self, capture: Capture, progress: Callable[[FrameRecord, dict], None] | None = None,
            max_frames: int | None = None,
            on_failure: Callable[[ReconstructionResult], None] | None = None) -> ReconstructionResult:
        """Reconstruct ``capture`` (module docstring); ``progress(frame, info)`` after each frame.

        When the run fails after frames were tracked, ``on_failure`` gets the partial result
        (``complete`` False: the trajectory so far) before the error propagates.
        """
        self._setup(capture, max_frames)
        # one BLAS thread for the whole run: the back end's solves are small and every core is
        # taken by the pipeline's own threads (directfusion.blas)
        with blas_threads(1):
            return self._run(progress, on_failure)

    def _run(self, progress, on_failure) -> ReconstructionResult:
        try:
            self._start_threads()
            self._track_all(progress)
            self._drain_backend()
            self._final_optimisation()
            self._drain_map()
            self._show_final()
            return self._result()
        except BaseException as e:
            self._abort()
            if on_failure is not None and self.frames:
                on_failure(self._result(error=e))
            raise
        finally:
            self._shutdown()

    # -- stages ------------------------------------------------------------------------------
    def _setup(self, capture: Capture, max_frames: int | None) -> None:
        cfg = self.config
        capture.rig.require_registered(capture.path)
        self.capture = capture
        self.tracker = Tracker(capture.rig, cfg.tracker)
        self.viewer.camera(capture.rig)
        self.intrinsics = self.tracker.intrinsics
        self.graph = MapGraph()
        self.mapper = LocalMapper(self.graph, cfg.mapping, self.tracker.options, self.intrinsics)
        self.closer = LoopCloser(self.graph, cfg.loop, self.intrinsics, self.tracker.options)
        self.frames: list[FrameRecord] = []
        self.stop = threading.Event()
        n = len(capture) if max_frames is None else min(len(capture), max_frames)
        self.reader = FrameReader(capture, n, realtime=cfg.realtime, speed=cfg.realtime_speed,
                                  queue_size=cfg.reader_queue, on_bad_frame=cfg.on_bad_frame)
        # without realtime the threads hand over in a fixed order (module docstring: lockstep)
        self.lockstep = not cfg.realtime
        self.mapping_thread = Worker("local-mapping", self._map_step, cfg.backend_queue, self._on_error) \
            if cfg.mapping.enabled else None
        self.loop_thread = Worker("loop-closing", self._loop_step, cfg.backend_queue, self._on_error) \
            if cfg.loop.enabled else None
        self._mapped = self._closed = self._submitted = 0  # records mapped, loop-checked, handed over
        self._sync_due = True  # lockstep: the tracker takes the graph's corrections at the next frame
        self.keyframe_log = KeyframeLog()
        self.feeder = self.map_thread = None
        if cfg.map:
            backend = [w.done for w in (self.mapping_thread, self.loop_thread) if w is not None]
            self.feeder = MapFeeder(SurfelMap(self.intrinsics, cfg.fusion), self.graph, Undistorter(capture.rig),
                                    backend, self.keyframe_log, lag_frames=cfg.map_lag_frames,
                                    correction_mm=cfg.map_correction_mm, max_hz=cfg.map_max_hz,
                                    lockstep=self.lockstep)
            self.map_thread = Worker("dense-map", self._fuse, cfg.map_queue, self._on_error)
        self.stats = RunStatistics()
        self.map_dropped = 0
        self.backend_skipped = 0
        self.final_opt: dict | None = None
        self._synced = 0  # graph version the tracker's keyframe poses reflect
        self._last_pose: tuple[float, np.ndarray] | None = None  # (timestamp, T_world_cam) of the last tracked frame
        self._held: tuple | None = None  # (record, T_world_cam and timestamp of the frame before) of the newest keyframe
        self._loops_shown = 0  # loop closures the viewer was shown (tracking thread)
        self._map_shown: tuple[int, int, float] = (-1, 0, -math.inf)  # (anchor, map corrections, timestamp)
        # of the frame whose map the viewer last got

    def _workers(self) -> list[Worker]:
        return [w for w in (self.mapping_thread, self.loop_thread, self.map_thread) if w is not None]

    def _start_threads(self) -> None:
        self.stats.start()
        self.reader.start()
        for w in self._workers():
            w.start()

    def _track_all(self, progress) -> None:
        t0 = time.perf_counter()
        cpu0 = time.thread_time()
        try:
            while True:
                frame = self.reader.get()
                if frame is END:
                    break
                self._sync_tracker()
                rec, T_world_cam = self._track(frame)
                self.viewer.frame(frame, T_world_cam, rec.anchor if rec.keyframe else None)
                if len(self.closer.closures) > self._loops_shown:
                    self._show_loops(frame.index)
                if progress is not None:
                    el = max(time.perf_counter() - t0, 1e-9)
                    progress(rec, {"fps": len(self.frames) / el, "keyframes": len(self.graph),
                                   "loops": len(self.closer.closures), "dropped": len(self.reader.dropped)})
            self._raise_worker_error()
            if self._held is not None:  # the last keyframe: no frame after it
                self._submit(self._held[0])
                self._held = None
        finally:
            self.stats.tracking(time.perf_counter() - t0, time.thread_time() - cpu0)
            self.keyframe_log.close()
        self.reader.join()
        if self.reader.error is not None:
            raise self.reader.error
        if not self.frames:
            if self.reader.skipped:
                i, why = self.reader.skipped[0]
                raise TrackingError(f"no frame could be read ({len(self.reader.skipped)} unreadable; frame {i}: {why})")
            raise TrackingError("the capture holds no frames", self.capture.path)

    def _drain_backend(self) -> None:
        for w in (self.mapping_thread, self.loop_thread):
            if w is not None:
                w.finish()
        self._raise_worker_error()
        self.mapper.finish()

    def _final_optimisation(self) -> None:
        counts = self.graph.edge_counts()
        if self.config.final_optimisation and (counts.get("local", 0) + counts.get("loop", 0)) > 0:
            self.final_opt = self.graph.optimize(kind="final", iterations=self.config.loop.iterations,
                                                 loop_scale=self.config.loop.noise.robust_scale)

    def _drain_map(self) -> None:
        if self.map_thread is not None:
            self.map_thread.finish()
            self._raise_worker_error()
            self.feeder.correct(everything=True)

    def _show_final(self) -> None:
        """The viewer's last picture: every frame at its final pose, the final map."""
        if self.frames:
            last = self.frames[-1].index
            self._show_poses(last, self.graph.poses())
            if self.feeder is not None:
                self._show_map(last)

    # -- the viewer --------------------------------------------------------------------------
    def _show_loops(self, index: int) -> None:
        """Show the loops closed since the last frame and the path they corrected."""
        closures = self.closer.closures[self._loops_shown:]
        self._loops_shown += len(closures)
        P = self.graph.poses()
        for lc in closures:
            if lc.keyframe in P and lc.candidate in P:
                self.viewer.loop_closure(index, P[lc.keyframe], P[lc.candidate])
        self._show_poses(index, P)

    def _show_poses(self, index: int, P: dict[int, np.ndarray]) -> None:
        frames = [f for f in self.frames if f.anchor in P]
        self.viewer.correct(index, {f.index: P[f.anchor] @ f.T_kf_cam for f in frames},
                            {f.anchor: P[f.anchor] @ f.T_kf_cam for f in frames if f.keyframe})

    def _show_map(self, index: int) -> None:
        stable_only = not self.config.export_all
        self.viewer.surfels(index, lambda: self.feeder.smap.export(stable_only=stable_only))

    # -- map thread --------------------------------------------------------------------------
    def _fuse(self, item: FuseItem) -> None:
        """Fuse a frame (:meth:`.mapfeed.MapFeeder.fuse`); show the map when the frame's keyframe
        is newer than the map shown last and ``VIEW_MAP_EVERY_S`` passed since, or the surfels
        were moved for a loop closure."""
        self.feeder.fuse(item)
        corrections = self.feeder.corrections
        anchor, seen, t = self._map_shown
        if ((item.anchor != anchor and item.timestamp - t >= VIEW_MAP_EVERY_S)
                or any(c["forced"] for c in corrections[seen:])):
            self._map_shown = (item.anchor, len(corrections), item.timestamp)
            self._show_map(item.index)

    # -- tracking thread ---------------------------------------------------------------------
    def _sync_tracker(self) -> None:
        """Hand the tracker the keyframe poses the back end corrected since the last frame (in
        lockstep only at the frame after a keyframe was made, when the back end is idle)."""
        if self.lockstep:
            if not self._sync_due:
                return
            self._sync_due = False
        if self.graph.version == self._synced:
            return
        moved, v = self.graph.changed_since(self._synced)
        poses = {k: T for k, T in sorted(moved.items()) if self.tracker.keyframe(k) is not None}
        if poses:
            self.tracker.set_keyframe_poses(poses)
        self._synced = v

    def _track(self, frame: Frame) -> tuple[FrameRecord, np.ndarray]:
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
        anchor_kf = tr.keyframe(res.keyframe_id) if res.keyframe_id >= 0 else None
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
        self.keyframe_log.record(len(self.graph))
        if (self.feeder is not None and res.state != LOST and res.keyframe_id in self.graph
                and self.feeder.admit(frame.timestamp)):
            item = FuseItem(len(self.frames) - 1, frame.index, frame.timestamp, frame.color, frame.depth,
                            frame.depth_scale, res.keyframe_id, T_kf_depth, rec)
            if not self.map_thread.submit(item, block=not self.config.realtime):
                self.map_dropped += 1
        return rec, res.T_world_cam

    def _new_keyframe(self, res: TrackResult, parent: int, prepared) -> KeyframeRecord:
        """Add the new keyframe to the graph; its record goes to the back end one frame later
        (:meth:`_submit`), once its angular velocity can be centred on it (rolling shutter)."""
        tr = self.tracker
        kf = tr.last_keyframe
        pkf = tr.keyframe(parent) if parent >= 0 else None
        T_parent_kf = inv_T(pkf.T_world_kf) @ kf.T_world_kf if pkf is not None else np.eye(4)
        c = self.config.mapping
        lvl = min(1, len(kf.levels) - 1)
        rec = KeyframeRecord(kf.id, res.index, res.timestamp, parent if pkf is not None else -1, T_parent_kf,
                             res.relocalised, levels=list(kf.levels), pyramid=prepared.backend_pyramid(),
                             loop_level=kf.levels[-1], gray8=lambda kf=kf: kf.gray, depth=kf.depth,
                             median_depth=float(kf.levels[lvl].median_depth),
                             features=KeyframeFeatures(self.intrinsics, self.config.features.orb_features,
                                                       self.config.features.readout_s))
        info = c.information(c.relocalised_weight if res.relocalised else 1.0)
        if self.lockstep:  # the graph grows only while the back end is idle
            self._wait_backend()
            self._sync_due = True
        self.graph.add_keyframe(kf.id, rec.parent, T_parent_kf, kf.T_world_kf, info)
        tr.forget_keyframes(keep=self.config.keep_tracker_keyframes)
        return rec

    def _submit(self, rec: KeyframeRecord) -> None:
        """Hand a keyframe record to local mapping and loop closing (they own it from now on)."""
        block = not self.config.realtime
        self._submitted += 1
        for w in (self.mapping_thread, self.loop_thread):
            if w is not None and not w.submit(rec, block=block):
                self.backend_skipped += 1
        if self.mapping_thread is None:
            rec.levels = rec.pyramid = None
        if self.loop_thread is None:
            rec.gray8 = rec.depth = None

    # -- back-end threads (lockstep) ---------------------------------------------------------
    def _wait_backend(self) -> None:
        """Until local mapping and loop closing have handled every keyframe handed to them."""
        for w in (self.mapping_thread, self.loop_thread):
            if w is not None:
                w.done.wait_for(self._submitted)

    def _map_step(self, rec: KeyframeRecord) -> None:
        """Local mapping of one keyframe; in lockstep after loop closing handled the one before."""
        if self.lockstep and self.loop_thread is not None:
            self.loop_thread.done.wait_for(self._mapped)
        self.mapper.process(rec)
        self._mapped += 1
        if self.loop_thread is None:
            self._backend_step_done()

    def _loop_step(self, rec: KeyframeRecord) -> None:
        """Loop closing of one keyframe; in lockstep after local mapping handled it."""
        if self.lockstep and self.mapping_thread is not None:
            self.mapping_thread.done.wait_for(self._closed + 1)
        self.closer.process(rec)
        self._closed += 1
        self._backend_step_done()

    def _backend_step_done(self) -> None:
        if self.feeder is not None:
            self.feeder.backend_step()

    # -- failures and the end ----------------------------------------------------------------
    def _on_error(self, error: BaseException) -> None:
        """A worker failed: stop everything (the tracking thread re-raises the error)."""
        self._abort()

    def _abort(self) -> None:
        self.stop.set()
        self.reader.stop()
        self.keyframe_log.close()
        for w in self._workers():
            w.abort()

    def _raise_worker_error(self) -> None:
        for w in self._workers():
            if w.error is not None:
                raise w.error

    def _shutdown(self) -> None:
        if self.stop.is_set():
            self._abort()
        for w in self._workers():
            w.finish()
        if self.reader.is_alive():
            self.reader.stop()
            self.reader.join()
        if self.feeder is not None:
            self.feeder.smap.close()

    # -- results -----------------------------------------------------------------------------
    def _result(self, error: BaseException | None = None) -> ReconstructionResult:
        cfg = self.config
        P = self.graph.poses()
        if error is None:
            report_lost([f.index for f in self.frames if f.state == LOST], len(self.frames), self.capture.path)
        tracked = [f for f in self.frames if f.state != LOST]  # a lost frame has no pose (report_lost)
        poses = [P[f.anchor] @ f.T_kf_cam if f.anchor in P else f.T_kf_cam for f in tracked]
        traj = Trajectory.from_poses([f.timestamp for f in tracked], poses)
        # keyframes at their stamps (graph nodes are exposure poses; a keyframe's T_kf_cam moves
        # its exposure pose to its stamp, CONVENTIONS.md)
        kf_rec = {f.anchor: f for f in self.frames if f.keyframe}
        kf_ids = [k for k in sorted(P) if k in kf_rec]
        kfs = Trajectory.from_poses([kf_rec[k].timestamp for k in kf_ids], [P[k] @ kf_rec[k].T_kf_cam for k in kf_ids])
        fusion = None
        if self.feeder is not None:
            smap = self.feeder.smap
            final = {f.index: P[f.anchor] @ f.T_kf_depth for f in self.frames if f.fused and f.anchor in P}
            fusion = FusionResult(map=smap, cloud=smap.export(stable_only=not cfg.export_all),
                                  frames=self.feeder.frames, skipped={}, poses=final, intrinsics=self.intrinsics,
                                  wall_s=self.stats.wall_s(), config=cfg.fusion, stable_only=not cfg.export_all)
        stats = self.stats.collect(self, fusion)
        msg = None if error is None else (str(error) or type(error).__name__)
        return ReconstructionResult(traj, kfs, self.frames, fusion, stats, cfg, self.graph,
                                    complete=error is None, error=msg)


def reconstruct(capture: Capture, config: ReconstructConfig | None = None,
                progress: Callable[[FrameRecord, dict], None] | None = None,
                max_frames: int | None = None) -> ReconstructionResult:
    """Reconstruct a registered capture with the full system (see :class:`Reconstruction`)."""
    return Reconstruction(capture.rig, config).run(capture, progress, max_frames)

"""The dense map's side of ``reconstruct``: which tracked frames are fused, when, and at which pose.

:class:`MapFeeder` owns the surfel map (:class:`~directfusion.surfel.SurfelMap`) and everything
the map thread decides:

* **admission** (tracking thread, :meth:`MapFeeder.admit`): at most ``map_max_hz`` frames per
  second of the capture's clock are fused (a frame is taken when it comes at least 3/4 of
  ``1 / map_max_hz`` after the last one taken);
* **lag** (map thread): a frame is fused only once tracking is ``map_lag_frames`` frames further
  and the back end (local mapping, loop closing) has handled every keyframe made until then, so a
  loop found a few frames later is closed before the frames that revisit the old surface are
  fused (fusing them at the drifted pose would blend the drift into the old surfels). The
  tracking thread records the keyframe count after each frame in a :class:`KeyframeLog`; the
  back-end workers count what they have done (:class:`~.threads.Progress`): both are waited on,
  not polled;
* **pose**: a frame is fused at ``T_world_kf(anchor) @ T_kf_depth``, its depth image's pose
  relative to its keyframe, with the anchor's pose as the map last applied it; its surfels are
  anchored to that keyframe;
* **corrections**: when optimisations move keyframes, the surfels of the moved anchors move with
  them (:meth:`~directfusion.surfel.SurfelMap.apply_anchor_corrections`) before the next frame is
  fused, once a correction would move a surfel 2 m away by more than ``map_correction_mm`` (loop
  closures and the end of the run move everything), so a closed loop leaves no doubled walls;
* **lockstep** (``lockstep``, every run but ``realtime``): the poses a frame is fused at, and the
  corrections before it, are those the graph had after exactly the back-end steps the frame waited
  for, not whatever the graph holds when the map thread gets to it: the back end records the
  changes of each step (:meth:`MapFeeder.backend_step`) and the map thread applies them in order,
  so two identical runs fuse every frame at identical poses.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from directfusion.geometry import inv_T, pose_delta
from directfusion.slam.mapping import MapGraph
from directfusion.slam.threads import Progress

__all__ = ["FuseItem", "KeyframeLog", "MapFeeder"]


@dataclass
class FuseItem:
    """A tracked frame handed to the map thread (owned by it from then on)."""

    position: int  # order of the frame among the tracked frames
    index: int
    timestamp: float
    color: np.ndarray
    depth: np.ndarray  # as recorded (units of depth_scale; undistorted in the map thread)
    depth_scale: float
    anchor: int
    T_kf_depth: np.ndarray  # pose of the depth measurement relative to the anchor keyframe
    record: object = field(repr=False, default=None)  # the frame's FrameRecord (fused, fuse_ms set here)


class KeyframeLog:
    """Keyframes in the graph after each tracked frame: written by the tracking thread, waited on
    by the map thread (:meth:`keyframes_after`)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._counts: list[int] = []
        self._closed = False

    def record(self, keyframes: int) -> None:
        with self._cond:
            self._counts.append(int(keyframes))
            self._cond.notify_all()

    def close(self) -> None:
        """No more frames (the end of tracking, or the run stops)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def keyframes_after(self, position: int) -> int:
        """The keyframe count once frame ``position`` was tracked; waits until it was (or, when
        tracking ended before, the last count)."""
        with self._cond:
            while len(self._counts) <= position and not self._closed:
                self._cond.wait()
            if not self._counts:
                return 0
            return self._counts[min(position, len(self._counts) - 1)]


class MapFeeder:
    """Fuses tracked frames into ``smap`` (module docstring). :meth:`fuse` is the map thread's step.

    Args:
        smap: the surfel map (owned by the feeder from now on).
        graph: the keyframe pose graph (thread-safe; read only).
        undistort: the capture's :class:`~directfusion.preprocess.Undistorter`.
        backend: the back-end workers' :class:`~.threads.Progress` (keyframes handled, in order).
        keyframes: the tracking thread's :class:`KeyframeLog`.
        lag_frames, correction_mm, max_hz: ``map_lag_frames``, ``map_correction_mm``, ``map_max_hz``.
        lockstep: poses from the recorded back-end steps (module docstring); the back end then
            calls :meth:`backend_step` once per keyframe it handled, before counting it done.
    """

    def __init__(self, smap, graph: MapGraph, undistort, backend: list[Progress], keyframes: KeyframeLog, *,
                 lag_frames: int, correction_mm: float, max_hz: float, lockstep: bool = False):
        self.smap, self.graph, self.undistort = smap, graph, undistort
        self.backend, self.keyframes = backend, keyframes
        self.lag_frames, self.correction_m, self.max_hz = int(lag_frames), correction_mm * 1e-3, float(max_hz)
        self.frames: list = []  # FrameStats of every integrated frame, in order
        self.corrections: list[dict] = []
        self.wait_s = 0.0
        self._last_admitted: float | None = None  # tracking thread's
        self._applied: dict[int, np.ndarray] = {}  # anchor -> pose its surfels reflect (map thread's)
        self._pending: set[int] = set()  # anchors whose graph pose differs from the one applied
        self._dirty: set[int] = set()  # of them, those whose pose changed since correct() last looked
        self._seen = 0
        self._loop_seen = 0
        self.lockstep = bool(lockstep) and bool(backend)  # without a back end the graph poses never move
        self._steps: deque = deque()  # (poses changed, loop closed) per back-end step, not yet applied
        self._steps_lock = threading.Lock()
        self._step_version = self._step_nodes = self._step_loop = 0  # back-end thread's
        self._steps_taken = 0  # map thread's
        self._view: dict[int, np.ndarray] = {}  # keyframe poses after the steps taken (map thread's)
        self._view_loop = False

    # -- back-end thread ---------------------------------------------------------------------
    def backend_step(self) -> None:
        """Record what one back-end step changed in the graph (lockstep): the poses it moved and
        the keyframes added since the last step, and whether it closed a loop."""
        if not self.lockstep:
            return
        g = self.graph
        moved, self._step_version = g.changed_since(self._step_version)
        new, self._step_nodes = g.nodes_after(self._step_nodes)
        loop = g.loop_version > self._step_loop
        self._step_loop = max(self._step_loop, g.loop_version)
        with self._steps_lock:
            self._steps.append(({**new, **moved}, loop))

    def _take_steps(self, k: int) -> None:
        """Apply the recorded back-end steps up to ``k`` to the map thread's view of the poses."""
        with self._steps_lock:
            n = min(max(k - self._steps_taken, 0), len(self._steps))
            taken = [self._steps.popleft() for _ in range(n)]
        self._steps_taken += n
        for moved, loop in taken:
            self._view.update(moved)
            changed = set(moved) & set(self._applied)
            self._pending |= changed
            self._dirty |= changed
            self._view_loop |= loop

    def _pose(self, anchor: int) -> np.ndarray:
        if self.lockstep and anchor in self._view:
            return self._view[anchor].copy()
        return self.graph.pose(anchor)

    # -- tracking thread ---------------------------------------------------------------------
    def admit(self, timestamp: float) -> bool:
        """Whether a tracked frame at ``timestamp`` goes to the map (``map_max_hz``)."""
        hz = self.max_hz
        if hz > 0 and self._last_admitted is not None and timestamp - self._last_admitted < 0.75 / hz:
            return False
        self._last_admitted = timestamp
        return True

    # -- map thread --------------------------------------------------------------------------
    def fuse(self, item: FuseItem) -> None:
        t_wait = time.perf_counter()
        k = self.keyframes.keyframes_after(item.position + self.lag_frames)
        for done in self.backend:
            done.wait_for(k)
        t0 = time.perf_counter()
        self.wait_s += t0 - t_wait
        if self.lockstep:
            self._take_steps(k)
        self.correct()
        A = self._applied.get(item.anchor)
        if A is None:
            A = self._applied[item.anchor] = self._pose(item.anchor)
        T = A @ item.T_kf_depth
        # the colour is resampled at the pixels fusion samples only (a quarter of them at stride 2)
        color = self.undistort.color_at_grid(item.color, self.smap.config.stride, self.smap.next_phase)
        depth = self.undistort.depth(item.depth).astype(np.float32) * np.float32(item.depth_scale)
        st = self.smap.integrate(depth, color, T, item.timestamp, item.index, anchor=item.anchor)
        item.record.fused = st.status == "fused"
        item.record.fuse_ms = (time.perf_counter() - t0) * 1e3
        self.frames.append(st)

    def correct(self, everything: bool = False) -> None:
        """Move the surfels of the anchors the back end corrected (module docstring); with
        ``everything``, every anchor by any correction (the end of the run)."""
        g = self.graph
        if self.lockstep and not everything:  # the view of the steps taken (_take_steps)
            force, self._view_loop = self._view_loop, False
        else:
            if g.version == self._seen and not everything:
                return
            moved, v = g.changed_since(self._seen)
            self._seen = v
            changed = set(moved) & set(self._applied)
            self._pending |= changed
            self._dirty |= changed
            force = everything
            if g.loop_version > self._loop_seen:
                self._loop_seen = g.loop_version
                force = True
        if everything:
            self._pending |= set(self._applied)
        if not self._pending:
            return
        # a pending anchor whose pose did not change since the last look stays below the
        # threshold: only a forced correction looks at it again
        look = sorted(self._pending if force or everything else self._dirty & self._pending)
        self._dirty.clear()
        if not look:
            return
        t0 = time.perf_counter()
        if self.lockstep and not everything:
            P = {k: self._view[k] for k in look}
        else:
            P = g.poses(look)
        corr = {}
        for k in sorted(P):
            C = P[k] @ inv_T(self._applied[k])
            dt, dr = pose_delta(C)
            if dt + math.radians(dr) * 2.0 > (1e-9 if force else self.correction_m):
                corr[k] = C
        if not corr:
            return
        surfels = self.smap.apply_anchor_corrections(corr)
        for k in corr:
            self._applied[k] = P[k]
            self._pending.discard(k)
        self.corrections.append({"anchors": len(corr), "surfels": surfels, "forced": force,
                                 "ms": (time.perf_counter() - t0) * 1e3})

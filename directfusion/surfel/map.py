"""The surfel map: ElasticFusion-style fusion of depth and colour frames with known poses.

Each surfel has a position, normal, colour, radius (paper eq. 18), confidence, the tick (frame
count) when it was created and last updated (the map keeps each tick's timestamp, so the last-seen
time of every surfel is known), and the keyframe it is anchored to. Per frame
(:meth:`SurfelMap.integrate`):

1. measurements on a strided pixel grid (:func:`directfusion.surfel.measurement.measure`), in a
   worker thread while
2. the blocks whose bounds meet the view frustum give the surfels that can be visible; they are
   projected into the grid (the index map: one cell per grid pixel);
3. surfels whose depth and normal agree with their cell's measurement are candidates; the most
   confident one per cell is updated by confidence-weighted averaging (position, normal, colour,
   radius; the radius guard keeps far views from blurring close ones), in place;
   unstable candidates that lose to it are its duplicates and are merged into it (removed);
4. cells without a match (and not next to a matched cell of consistent depth) spawn new unstable
   surfels;
5. free-space violators (surfels the measurement sees through) are removed; unstable surfels not
   updated for ``unstable_timeout`` frames are removed and sparse blocks compacted by the frame's
   maintenance, which runs at the start of the next :meth:`integrate` (overlapping that frame's
   measurement) or before any read of the map, whichever comes first.

Every step is one pass over pixels or surfels (steps 2, 3 and the corrections are compiled
kernels, :mod:`directfusion.surfel.map_kernels`, reading and writing the map's 16-byte word
groups in place, see :mod:`directfusion.surfel.store`; the rest vectorised numpy), and its cost
depends on the surfels in view (plus a bounded sweep of ``storage.sweep_blocks`` blocks, and a test
of each block's box), not on the size of the map. The measurement arrives in the same word layout,
in world coordinates.

Thread safety: every public method (``integrate``, ``export``, ``render``, ``surfel_arrays``,
``counts``, ``add_surfels``, ``apply_anchor_corrections``) takes the map's lock, so a fusion thread
and, e.g., a loop closing thread are serialised; returned arrays are copies. Do not touch
``store`` from another thread.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from typing import Mapping

import cv2
import numpy as np

from directfusion.camera import Intrinsics
from directfusion.errors import DirectFusionError, RigError
from directfusion.geometry import as_rigid
from directfusion.io.ply import SurfelCloud
from directfusion.surfel import map_kernels as mk
from directfusion.surfel.alloc import keep_freed_memory
from directfusion.surfel.config import FusionConfig
from directfusion.surfel.measurement import Measurement, check_frame, measure
from directfusion.surfel.render import splat
from directfusion.surfel.store import SurfelStore

log = logging.getLogger(__name__)

__all__ = ["SurfelMap", "FrameStats", "FusionError", "frustum_planes", "NO_ANCHOR"]

NO_ANCHOR = -1


class FusionError(DirectFusionError):
    """Fusion cannot proceed with the data given (bad pose, no usable depth in any frame, ...)."""


@dataclass
class FrameStats:
    """What one :meth:`SurfelMap.integrate` call did."""

    index: int
    timestamp: float
    status: str = "fused"  # fused | no_depth
    ms: float = 0.0
    depth_pixels: int = 0  # pixels with depth in [min_depth, max_depth)
    cells: int = 0  # grid cells fused (valid measurements)
    blocks: int = 0  # blocks in the frustum
    candidates: int = 0  # live surfels in those blocks (what this frame touched)
    projected: int = 0  # of them, projecting into a grid cell with depth, not behind it (occluded)
    matched: int = 0
    new: int = 0
    removed_free_space: int = 0
    removed_unstable: int = 0  # by the maintenance done in this call (the previous frame's)
    removed_duplicate: int = 0  # unstable surfels agreeing with a cell's more confident winner
    compacted: int = 0  # surfels moved by that maintenance's compaction
    surfels: int = 0
    stable: int = 0
    #: milliseconds per stage: maintain (the previous frame's, while the measurement thread
    #: works), project, measure (with threads=2: the wait for the measurement thread after
    #: projecting, or the measurement itself if the thread had not started it), associate,
    #: update (the averaging), add (removals, coverage and the new surfels)
    stage_ms: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def _rows4(words: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Rows ``idx`` of an ``(M, 4)`` float32 array (C order) with one 16-byte-element gather."""
    return np.take(words.view(np.complex128).reshape(len(words)), idx).view(np.float32).reshape(len(idx), 4)


def frustum_planes(T_world_cam: np.ndarray, intrinsics: Intrinsics, near: float, far: float) -> np.ndarray:
    """The six planes ``(6, 4)`` ``(n, d)``, inside ``n . x + d >= 0``, of a camera's view in world.

    Side planes pass through the image borders (pixel edges at -0.5 and W - 0.5).
    """
    W, H = intrinsics.width, intrinsics.height
    xl = (-0.5 - intrinsics.cx) / intrinsics.fx
    xr = (W - 0.5 - intrinsics.cx) / intrinsics.fx
    yt = (-0.5 - intrinsics.cy) / intrinsics.fy
    yb = (H - 0.5 - intrinsics.cy) / intrinsics.fy
    cam = np.array(
        [
            [1.0, 0.0, -xl, 0.0],
            [-1.0, 0.0, xr, 0.0],
            [0.0, 1.0, -yt, 0.0],
            [0.0, -1.0, yb, 0.0],
            [0.0, 0.0, 1.0, -near],
            [0.0, 0.0, -1.0, far],
        ]
    )
    cam[:, :3] /= np.linalg.norm(cam[:, :3], axis=1, keepdims=True)
    cam[:4, 3] = 0.0
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    nw = cam[:, :3] @ R.T
    return np.concatenate([nw, (cam[:, 3] - nw @ t)[:, None]], axis=1)


class SurfelMap:
    """A surfel map fused from frames of one pinhole camera (see the module doc).

    Args:
        intrinsics: the pinhole camera of the depth and colour images given to :meth:`integrate`
            (undistorted, registered).
        config: fusion parameters.
    """

    def __init__(self, intrinsics: Intrinsics, config: FusionConfig | None = None):
        if not isinstance(intrinsics, Intrinsics):
            raise RigError("SurfelMap needs the camera's Intrinsics")
        if not intrinsics.distortion.is_identity:
            raise RigError("SurfelMap fuses undistorted images; pass the pinhole intrinsics (Undistorter.intrinsics)")
        self.intrinsics = intrinsics
        self.config = config or FusionConfig()
        c = self.config
        st = c.storage
        self.store = SurfelStore(st.block_size, st.initial_blocks, st.morton_cell, st.chunk_levels)
        self._lock = threading.RLock()
        self._tick = 0
        self._n_stable = 0
        self._cos_normal = np.float32(math.cos(math.radians(c.max_normal_angle_deg)))
        self._margin = c.gate_min + c.gate_sigmas * c.depth_noise.sigma(c.max_depth)
        self._pool = None
        self._pending = None  # the last frame's maintenance, see _maintain
        self._tick_time = np.full(1024, np.nan)  # timestamp of each tick (frame fused)
        if c.keep_freed_memory:
            keep_freed_memory()

    # -- counts ------------------------------------------------------------------------------
    @property
    def frames_fused(self) -> int:
        """Frames integrated so far (the map's clock, in ticks)."""
        return self._tick

    @property
    def next_phase(self) -> int:
        """The stride grid's phase of the next frame :meth:`integrate` fuses (the phase alternates
        from frame to frame, see :mod:`~directfusion.surfel.measurement`)."""
        return self._tick % self.config.stride

    def __len__(self) -> int:
        with self._lock:
            self._maintain()
            return self.store.n_alive

    def counts(self) -> dict[str, int]:
        """``surfels`` (live), ``stable``, ``unstable``, ``capacity`` (rows), ``blocks`` in use, ``bytes``."""
        with self._lock:
            self._maintain()
            s = self.store
            return {
                "surfels": s.n_alive,
                "stable": self._n_stable,
                "unstable": s.n_alive - self._n_stable,
                "capacity": s.capacity,
                "blocks": int(s.n_blocks_used - len(s.free_blocks)),
                "bytes": s.nbytes,
                "frames": self._tick,
            }

    # -- fusion ------------------------------------------------------------------------------
    def integrate(
        self,
        depth_m: np.ndarray,
        color: np.ndarray,
        T_world_cam: np.ndarray,
        timestamp: float,
        frame_index: int,
        anchor: int | None = None,
    ) -> FrameStats:
        """Fuse one frame.

        Args:
            depth_m: ``(H, W)`` float depth in metres on the map's camera grid, 0 = no measurement.
            color: ``(H, W, 3)`` uint8 RGB, registered to the depth; or only its pixels on this
                frame's stride grid, ``(H // stride, W // stride, 3)`` at phase :attr:`next_phase`
                (see :func:`~directfusion.surfel.measurement.measure`).
            T_world_cam: ``(4, 4)`` pose of the camera (``p_world = T @ p_cam``).
            timestamp: seconds (the last-seen time of the surfels this frame updates or creates).
            frame_index: the frame's index in its capture (reported in the stats).
            anchor: keyframe id the new surfels are anchored to (see :meth:`apply_anchor_corrections`).

        Raises :class:`~directfusion.geometry.NonRigidError` for a NaN or non-rigid pose and
        :class:`~directfusion.errors.ImageError` for images of the wrong shape or type; the map is
        unchanged then. A frame without usable depth changes nothing and returns
        ``status == "no_depth"``.
        """
        t0 = time.perf_counter()
        T = as_rigid(T_world_cam, f"frame {frame_index}: T_world_cam")
        depth, color = check_frame(depth_m, color, self.intrinsics, self.config.stride)
        ts = float(timestamp)
        if not math.isfinite(ts):
            raise FusionError(f"frame {frame_index}: timestamp {timestamp!r} is not finite")
        anchor_id = NO_ANCHOR if anchor is None else int(anchor)
        with self._lock:
            cfg = self.config
            phase = self._tick % cfg.stride
            # the measurement (pure, per pixel) runs in a worker thread while this one finds and
            # projects the surfels that can be visible (map only): numpy and OpenCV release the GIL
            pool = self._worker()
            job = pool.submit(measure, depth, color, self.intrinsics, cfg, phase, T) if pool else None
            st = FrameStats(index=int(frame_index), timestamp=ts)
            t1 = time.perf_counter()
            self._maintain(st)  # the previous frame's (while the measurement thread works)
            t2 = time.perf_counter()
            proj = self._project(T, phase)
            t3 = time.perf_counter()
            if job is not None and job.cancel():
                job = None  # the worker has not started it (no free core): measured here instead
            m = job.result() if job else measure(depth, color, self.intrinsics, cfg, phase, T)
            st.depth_pixels, st.cells = m.depth_valid, m.n_valid
            st.stage_ms["maintain"] = (t2 - t1) * 1e3
            st.stage_ms["project"] = (t3 - t2) * 1e3
            st.stage_ms["measure"] = (time.perf_counter() - t3) * 1e3
            if st.cells == 0:
                st.status = "no_depth"
                st.surfels, st.stable = self.store.n_alive, self._n_stable
                st.ms = (time.perf_counter() - t0) * 1e3
                log.info("frame %d: no usable depth (all zero or outside [%g, %g) m); skipped",
                            frame_index, cfg.min_depth, cfg.max_depth)
                return st
            tick = self._tick
            self._tick += 1
            self._set_tick_time(tick, ts)
            self._fuse(m, proj, T, tick, ts, anchor_id, st)
            st.surfels, st.stable = self.store.n_alive, self._n_stable
            st.ms = (time.perf_counter() - t0) * 1e3
            return st

    def _set_tick_time(self, tick: int, ts: float) -> None:
        if tick >= len(self._tick_time):
            self._tick_time = np.concatenate([self._tick_time, np.full(max(len(self._tick_time), 1024), np.nan)])
        self._tick_time[tick] = ts

    def tick_times(self, ticks: np.ndarray) -> np.ndarray:
        """Timestamps (s) of the frames fused at ``ticks`` (surfels keep ticks, not times)."""
        return self._tick_time[np.asarray(ticks, np.int64)]

    def _worker(self):
        """The measurement thread (None when ``config.threads == 1``)."""
        if self.config.threads <= 1:
            return None
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="surfel-measure")
        return self._pool

    def close(self) -> None:
        """Stop the measurement thread (also done when the map is garbage collected)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __getstate__(self):
        d = self.__dict__.copy()
        d["_lock"] = None
        d["_pool"] = None
        return d

    def __setstate__(self, d):
        self.__dict__.update(d)
        self._lock = threading.RLock()

    def _project(self, T: np.ndarray, phase: int) -> dict:
        """Surfels that can be visible from ``T``: blocks meeting the frustum, projected into the grid.

        Returns the blocks, their live rows, the indices ``sel`` of the rows projecting into the
        grid, their cells and depths, and the rows' confidences and last ticks (``conf``,
        ``last``, for the maintenance of this frame). Reads the map only (and needs no
        measurement: with threads=2 it runs while the frame is measured).
        """
        cfg, store, intr = self.config, self.store, self.intrinsics
        s = cfg.stride
        H, W = intr.shape
        Hs, Ws = H // s, W // s
        planes = frustum_planes(T, intr, max(cfg.min_depth * 0.5, 1e-3), cfg.max_depth)
        blocks = store.blocks_in_frustum(planes, self._margin)
        rows, _ = store.rows_of(blocks, segments=False)
        if not len(rows):
            e = np.zeros(0, np.int64)
            return {"blocks": blocks, "rows": rows, "sel": e, "cell": e, "z": np.zeros(0, np.float32)}
        # grid coordinates times depth, and depth: one 3x5 transform of the (position, confidence)
        # words, (u z, v z, z), u and v in cells (+ 0.5)
        Rt = T[:3, :3].T
        q = -Rt @ T[:3, 3]
        fu, cu = intr.fx / s, (intr.cx - phase) / s + 0.5
        fv, cv = intr.fy / s, (intr.cy - phase) / s + 0.5
        A = np.zeros((3, 5))
        A[0, :3], A[0, 4] = fu * Rt[0] + cu * Rt[2], fu * q[0] + cu * q[2]
        A[1, :3], A[1, 4] = fv * Rt[1] + cv * Rt[2], fv * q[1] + cv * q[2]
        A[2, :3], A[2, 4] = Rt[2], q[2]
        nt_bits = store.groups["nt"].view(np.int32)
        sel, cell, z, conf, last = mk.project(rows, store.groups["pc"], nt_bits, A.astype(np.float32), Ws, Hs)
        return {"blocks": blocks, "rows": rows, "sel": sel, "cell": cell, "z": z, "conf": conf, "last": last}

    def _fuse(self, m: Measurement, proj: dict, T: np.ndarray, tick: int, ts: float, anchor: int, st: FrameStats) -> None:
        cfg, store = self.config, self.store
        F = store.fields
        clock = [time.perf_counter()]

        def lap(name: str) -> None:
            now = time.perf_counter()
            st.stage_ms[name] = st.stage_ms.get(name, 0.0) + (now - clock[0]) * 1e3
            clock[0] = now

        R = T[:3, :3].astype(np.float32)
        Hs, Ws = m.grid_shape
        thr = np.float32(cfg.stable_confidence)
        blocks, rows = proj["blocks"], proj["rows"]
        st.blocks, st.candidates = len(blocks), len(rows)
        matched = np.zeros(Hs * Ws, bool)
        sel = cell = wj = dup = vj = np.zeros(0, np.int64)
        conf_all = last_all = None
        if len(rows):
            # 2. association (mk.associate): the surfels' cells, gated on depth and normal against
            #    the measurement's per-cell bounds; one winner per cell, the most confident. Surfels
            #    behind the measured surface (occluded) or in cells without depth neither match nor
            #    violate free space; indices j below are into the projected surfels ``sel``
            sel, cell, z = proj["sel"], proj["cell"], proj["z"]
            conf_all, last_all = proj["conf"], proj["last"]
            st.projected, wj, matched, dup, vj = mk.associate(
                rows, sel, cell, z, conf_all.view(np.int32), conf_all, store.groups["nt"], m.z_far, m.z_near,
                m.z_free, m.words["nt"], self._cos_normal, np.ascontiguousarray(R[:, 2]),
                np.float32(cfg.violation_min_normal_z), thr)
        lap("associate")

        # 3. update the winners in place (distinct rows, in row order): the averaging, the tick,
        #    their blocks' bounds
        swj = np.take(sel, wj)
        st.matched = len(wj)
        if len(wj):
            g = store.groups
            self._n_stable += mk.blend(g["pc"], g["nt"], g["nt"].view(np.int32), g["cr"], np.take(rows, swj),
                                       m.words["pc"], m.words["nt"], m.words["cr"], np.take(cell, wj),
                                       np.float32(cfg.radius_update_ratio), tick, thr, store.bmin, store.bmax,
                                       store.B)
        lap("update")
        # unstable surfels that agree with their cell's measurement but lost to a more confident
        # one are duplicates of it (they would never be updated again): merged into it, i.e. removed
        if len(dup) and cfg.merge_duplicates:
            st.removed_duplicate = store.remove(np.take(rows, dup), unique=True)

        # 4. free-space violators (in front of everything measured around the cell, and of the
        #    cell's own depth, by more than the gate, facing the camera): unstable ones go, stable
        #    ones lose that measurement's confidence
        if len(vj):
            svj = np.take(sel, vj)
            c = np.take(conf_all, svj)
            unstable = c < thr
            st.removed_free_space = store.remove(np.take(rows, svj[unstable]), unique=True)
            sj = vj[~unstable]
            if len(sj):
                cn = np.maximum(c[~unstable] - np.take(m.weight, np.take(cell, sj)), np.float32(0))
                F["confidence"][np.take(rows, np.take(sel, sj))] = cn
                self._n_stable -= int(np.count_nonzero(cn < thr))

        # 5. new surfels where no surfel matched
        nc = np.flatnonzero(m.valid & ~matched)
        if cfg.coverage > 0 and len(wj) and len(nc):
            nc = nc[~self._covered(m, matched, cfg.coverage, nc)]
        if len(nc):
            self._add(m, nc, tick, anchor)
        st.new = len(nc)
        lap("add")

        # 6. maintenance (see _maintain), deferred to the start of the next integrate, where it
        #    overlaps the next frame's measurement, or to the next read of the map
        updated = None
        if conf_all is not None:
            updated = np.zeros(len(rows), bool)
            updated[swj] = True
        self._pending = (tick, blocks, rows, updated, conf_all, last_all)

    def _maintain(self, st: FrameStats | None = None) -> None:
        """The pending maintenance of the last frame fused: its unstable surfels in view not updated
        for ``unstable_timeout`` frames go (from the arrays gathered then), plus a bounded sweep of
        other blocks (timeouts, exact bounds); sparse blocks are compacted. Counted in ``st``."""
        if self._pending is None:
            return
        tick, blocks, rows, updated, conf_all, last_all = self._pending
        self._pending = None
        cfg, store = self.config, self.store
        thr = np.float32(cfg.stable_confidence)
        removed = 0
        if conf_all is not None:
            old = ((tick - last_all) > cfg.unstable_timeout) & (conf_all < thr) & ~updated
            removed = store.remove(rows[old], unique=True)
        sweep = store.sweep(cfg.storage.sweep_blocks)
        if len(sweep):
            srow, _ = store.rows_of(sweep, segments=False)
            if len(srow):
                old = ((tick - store.take("last_tick", srow)) > cfg.unstable_timeout) & (store.take("confidence", srow) < thr)
                removed += store.remove(srow[old], unique=True)
            store.refresh_bounds(sweep)
        compacted = store.compact(np.concatenate([blocks, sweep]), cfg.storage.compact_below)
        if st is not None:
            st.removed_unstable, st.compacted = removed, compacted

    def _add(self, m: Measurement, cells: np.ndarray, tick: int, anchor: int) -> None:
        """New surfels from the measurements of ``cells`` (their words as they are, ticked now)."""
        words = {g: _rows4(m.words[g], cells) for g in ("pc", "nt", "cr")}
        words["nt"].view(np.int32)[:, 3] = tick
        self._n_stable += int(np.count_nonzero(words["pc"][:, 3] >= self.config.stable_confidence))
        self.store.append_words(words, {"init_tick": tick, "anchor": anchor})

    def _covered(self, m: Measurement, matched: np.ndarray, radius: int, cells: np.ndarray) -> np.ndarray:
        """Which of ``cells`` have a depth within the gate of the depth range of the matched cells
        in their ``(2 radius + 1)^2`` neighbourhood."""
        Hs, Ws = m.grid_shape
        d = m.depth.reshape(Hs, Ws)
        mm = matched.reshape(Hs, Ws)
        k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
        dm = d * mm  # the matched cells' depths, 0 elsewhere (and 1e6 elsewhere for the minimum)
        hi = np.take(cv2.dilate(dm, k).reshape(-1), cells)
        lo = np.take(cv2.erode(cv2.scaleAdd(cv2.threshold(dm, 0, 1, cv2.THRESH_BINARY_INV)[1], 1e6, dm), k).reshape(-1),
                     cells)
        dc, gate = np.take(m.depth, cells), np.take(m.gate, cells)
        return (dc <= hi + gate) & (dc >= lo - gate)

    def add_surfels(self, cloud: SurfelCloud, anchor: int | None = None, timestamp: float = 0.0) -> int:
        """Insert surfels as they are (e.g. a map read back from a PLY); returns how many.

        They count as created and last seen now (the map's current tick), anchored to ``anchor``.
        """
        n = len(cloud)
        if n == 0:
            return 0
        P = np.asarray(cloud.positions, np.float32).reshape(n, 3)
        N = np.asarray(cloud.normals, np.float32).reshape(n, 3)
        if not (np.isfinite(P).all() and np.isfinite(N).all()):
            raise FusionError("add_surfels: positions and normals must be finite")
        N = N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), np.float32(1e-12))
        conf = np.asarray(cloud.confidences, np.float32).reshape(n)
        with self._lock:
            self._maintain()
            tick = max(self._tick - 1, 0)
            if self._tick == 0:
                self._set_tick_time(0, float(timestamp))
            self.store.append({
                "position": np.ascontiguousarray(P.T),
                "normal": np.ascontiguousarray(N.T),
                "color": np.ascontiguousarray(np.asarray(cloud.colors, np.float32).reshape(n, 3).T),
                "radius": np.asarray(cloud.radii, np.float32).reshape(n),
                "confidence": conf,
                "init_tick": np.full(n, tick, np.int32),
                "last_tick": np.full(n, tick, np.int32),
                "anchor": np.full(n, NO_ANCHOR if anchor is None else int(anchor), np.int32),
            })
            self._n_stable += int(np.count_nonzero(conf >= self.config.stable_confidence))
        return n

    # -- loop closure -----------------------------------------------------------------------
    def apply_anchor_corrections(self, corrections: Mapping[int, np.ndarray]) -> int:
        """Move every surfel anchored to keyframe ``k`` rigidly by ``corrections[k]``.

        ``corrections[k]`` is ``T_new_world @ inv(T_old_world)`` of that keyframe, i.e. the
        transform taking the keyframe's old world coordinates to its new ones. Positions and normals
        move; the bounds of the blocks holding moved surfels are refreshed. Returns the number of
        surfels moved.

        One pass over the map's rows (:func:`~directfusion.surfel.map_kernels.move_anchored`): a
        table look-up from each live surfel's anchor to its correction, so the cost does not grow
        with the number of corrections; only the moved surfels are transformed, in place, and only
        their blocks' bounds are recomputed.
        """
        if not corrections:
            return 0
        keys = np.array(sorted(int(k) for k in corrections), np.int64)
        Ts = np.stack([as_rigid(corrections[k], f"anchor correction of keyframe {k}") for k in keys.tolist()])
        with self._lock:
            self._maintain()
            store = self.store
            lo = int(keys[0])
            lut = np.full(int(keys[-1]) - lo + 1, -1, np.int64)  # anchor - lo -> index into keys (-1: not corrected)
            lut[keys - lo] = np.arange(len(keys))
            coef = np.ascontiguousarray(Ts[:, :3, :].reshape(len(Ts), 12))  # R row-major (r00 r01 r02 t0 r10 ...)
            g = store.groups
            moved, touched = mk.move_anchored(store.fields["alive"], store.fields["anchor"], g["pc"], g["nt"],
                                              store.n_blocks_used * store.B, store.B, lo, lut, coef)
            if moved:
                store.refresh_bounds(np.flatnonzero(touched))
            return int(moved)

    # -- output ------------------------------------------------------------------------------
    def _select(self, stable_only: bool) -> np.ndarray:
        rows = self.store.all_rows()
        if stable_only:
            rows = rows[self.store.take("confidence", rows) >= self.config.stable_confidence]
        return rows

    def export(self, stable_only: bool = True) -> SurfelCloud:
        """The map as a :class:`~directfusion.io.ply.SurfelCloud` (world frame; stable surfels only
        unless ``stable_only=False``). Colours are rounded to uint8."""
        with self._lock:
            self._maintain()
            S = self.store
            rows = self._select(stable_only)
            return SurfelCloud(
                positions=np.ascontiguousarray(S.take("position", rows).T),
                normals=np.ascontiguousarray(S.take("normal", rows).T),
                colors=np.ascontiguousarray(np.clip(np.rint(S.take("color", rows)), 0, 255).astype(np.uint8).T),
                radii=S.take("radius", rows),
                confidences=S.take("confidence", rows),
            )

    def render(self, T_world_cam: np.ndarray, intrinsics: Intrinsics | None = None, stable_only: bool = True,
               **splat_options) -> tuple[np.ndarray, np.ndarray]:
        """Splat the map as seen from ``T_world_cam`` (default camera: the map's): ``(rgb, depth)``.

        Only the blocks meeting the view frustum are read (see :func:`directfusion.surfel.render.splat`
        for the rendering and its options).
        """
        K = intrinsics or self.intrinsics
        T = as_rigid(T_world_cam, "render pose")
        with self._lock:
            self._maintain()
            S = self.store
            planes = frustum_planes(T, K, 1e-3, 1e3)
            rows, _ = S.rows_of(S.blocks_in_frustum(planes, self._margin), segments=False)
            if stable_only:
                rows = rows[S.take("confidence", rows) >= self.config.stable_confidence]
            P = np.ascontiguousarray(S.take("position", rows).T)
            N = np.ascontiguousarray(S.take("normal", rows).T)
            C = np.ascontiguousarray(np.clip(np.rint(S.take("color", rows)), 0, 255).astype(np.uint8).T)
            r = S.take("radius", rows)
        return splat(P, N, C, r, T, K, **splat_options)

    def surfel_arrays(self, stable_only: bool = False) -> dict[str, np.ndarray]:
        """Copies of every per-surfel field (``position``, ..., ``init_tick``, ``last_tick``,
        ``anchor``) of the live (or stable) surfels, in the order of :meth:`export`, plus
        ``last_time`` (the timestamp of ``last_tick``); vectors as ``(N, 3)``."""
        with self._lock:
            self._maintain()
            rows = self._select(stable_only)
            out = {}
            for k in self.store.fields:
                if k != "alive":
                    v = self.store.take(k, rows)
                    out[k] = np.ascontiguousarray(v.T) if v.ndim == 2 else v
            out["last_time"] = self.tick_times(out["last_tick"])
            return out

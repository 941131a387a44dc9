"""Fusing a whole capture with a given trajectory: :func:`fuse_capture`.

Frames are matched to the trajectory by timestamp (nearest pose within ``pose_max_diff`` seconds,
interpolated between the two bracketing poses when ``interpolate_poses``), undistorted once
(:class:`directfusion.preprocess.Undistorter`) and integrated into a :class:`SurfelMap`. Frames
without a pose, with a NaN or non-rigid pose, or without usable depth are skipped and counted;
nothing else is lost.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from directfusion.camera import Intrinsics
from directfusion.errors import CaptureError
from directfusion.frame import Capture
from directfusion.geometry import NonRigidError, as_rigid, make_T, so3_exp, so3_log
from directfusion.io.images import write_color
from directfusion.io.ply import SurfelCloud, write_surfel_ply
from directfusion.io.stats import write_stats
from directfusion.io.trajectory import Trajectory
from directfusion.preprocess import Undistorter
from directfusion.surfel.config import FusionConfig
from directfusion.surfel.map import FrameStats, FusionError, SurfelMap
from directfusion.surfel.render import render_previews
from directfusion.viz import NULL_VIEWER, VIEW_MAP_EVERY_S, Viewer

log = logging.getLogger(__name__)

__all__ = ["FusionResult", "fuse_capture", "pose_at", "write_outputs", "peak_rss_mib", "SKIP_REASONS"]

#: why a frame was not fused
SKIP_REASONS = {
    "no_pose": "no trajectory pose within the time tolerance",
    "bad_pose": "NaN or non-rigid pose",
    "no_depth": "no usable depth (all zero or out of range)",
}


def _ranges(ix: list[int], limit: int = 6) -> str:
    """``[1, 2, 3, 7]`` -> ``"1-3, 7"`` (at most ``limit`` ranges)."""
    out: list[str] = []
    start = prev = ix[0]
    for i in ix[1:] + [None]:
        if i is not None and i == prev + 1:
            prev = i
            continue
        out.append(f"{start}" if start == prev else f"{start}-{prev}")
        if i is not None:
            start = prev = i
    return ", ".join(out[:limit]) + (", ..." if len(out) > limit else "")


def pose_at(trajectory: Trajectory, timestamp: float, max_diff: float = 0.02, interpolate: bool = True) -> np.ndarray | None:
    """The pose ``T_world_cam`` of ``trajectory`` at ``timestamp``, or None when none is within ``max_diff``.

    With ``interpolate``, a timestamp between two poses at most ``2 * max_diff`` apart (the nearer
    within ``max_diff``) gets the interpolated pose (linear translation, geodesic rotation);
    otherwise the nearest pose. Poses are returned as stored (validate with ``as_rigid``).
    """
    ts = trajectory.timestamps
    n = len(ts)
    if n == 0 or not np.isfinite(timestamp):
        return None
    i = int(np.searchsorted(ts, timestamp))
    cands = [j for j in (i - 1, i) if 0 <= j < n]
    near = min(cands, key=lambda j: abs(ts[j] - timestamp))
    if abs(ts[near] - timestamp) > max_diff:
        return None
    if abs(ts[near] - timestamp) < 1e-9 or not interpolate or len(cands) < 2:
        return trajectory.poses[near]
    j0, j1 = cands
    if ts[j1] - ts[j0] > 2 * max_diff:
        return trajectory.poses[near]
    T0, T1 = trajectory.poses[j0], trajectory.poses[j1]
    if not (np.all(np.isfinite(T0)) and np.all(np.isfinite(T1))):
        return trajectory.poses[near]
    a = (timestamp - ts[j0]) / (ts[j1] - ts[j0])
    try:
        R0, R1 = as_rigid(T0)[:3, :3], as_rigid(T1)[:3, :3]
    except NonRigidError:
        return trajectory.poses[near]
    R = R0 @ so3_exp(a * so3_log(R0.T @ R1))
    return make_T(R, (1 - a) * T0[:3, 3] + a * T1[:3, 3])


@dataclass
class FusionResult:
    """What :func:`fuse_capture` produced.

    ``frames`` has one :class:`FrameStats` per frame read (``status`` says fused or why skipped);
    ``skipped`` maps each reason of :data:`SKIP_REASONS` to the frame indices; ``poses`` holds the
    pose each fused frame was integrated with; ``cloud`` is the export requested.
    """

    map: SurfelMap
    cloud: SurfelCloud
    frames: list[FrameStats]
    skipped: dict[str, list[int]]
    poses: dict[int, np.ndarray]
    intrinsics: Intrinsics
    wall_s: float = 0.0
    config: FusionConfig = field(default_factory=FusionConfig)
    stable_only: bool = True

    @property
    def fused(self) -> list[FrameStats]:
        return [f for f in self.frames if f.status == "fused"]

    def timing(self) -> dict[str, float]:
        """Per-frame integration time (ms) over the fused frames: median, mean, p90, max."""
        ms = np.array([f.ms for f in self.fused]) if self.fused else np.zeros(1)
        return {
            "median_ms": float(np.median(ms)),
            "mean_ms": float(ms.mean()),
            "p90_ms": float(np.percentile(ms, 90)),
            "max_ms": float(ms.max()),
        }

    def summary(self) -> dict:
        counts = self.map.counts()
        return {
            "frames": len(self.frames),
            "fused": len(self.fused),
            "skipped": {k: len(v) for k, v in self.skipped.items()},
            "surfels_exported": len(self.cloud),
            "surfels": counts["surfels"],
            "stable": counts["stable"],
            "map_bytes": counts["bytes"],
            **self.timing(),
            "wall_s": self.wall_s,
        }


def fuse_capture(
    capture: Capture,
    trajectory: Trajectory,
    config: FusionConfig | None = None,
    progress: Callable[[FrameStats], None] | None = None,
    stable_only: bool = True,
    max_frames: int | None = None,
    surfel_map: SurfelMap | None = None,
    viewer: Viewer = NULL_VIEWER,
) -> FusionResult:
    """Fuse every frame of ``capture`` posed by ``trajectory`` (``T_world_cam`` of the colour camera).

    Args:
        capture: a registered capture (TUM folder, capture folder written by ``align``, ...);
            an unregistered one raises :class:`~directfusion.errors.CaptureError` (run ``align``).
        trajectory: poses keyed by the frames' (colour) timestamps.
        config: fusion parameters.
        progress: called with each frame's :class:`FrameStats` (skipped frames too).
        stable_only: what :attr:`FusionResult.cloud` holds.
        max_frames: stop after this many frames.
        surfel_map: continue fusing into an existing map (same camera) instead of a new one.
        viewer: shown every fused frame with its pose, and the map every ``VIEW_MAP_EVERY_S``
            seconds of capture time and at the end (:mod:`directfusion.viz`).

    Raises :class:`FusionError` when no frame at all could be fused (the message counts why).
    """
    cfg = config or FusionConfig()
    try:
        und = Undistorter(capture.rig)
    except CaptureError as e:
        if e.path is not None:
            raise
        raise CaptureError(e.problem, capture.path) from None
    intr = und.intrinsics
    smap = surfel_map if surfel_map is not None else SurfelMap(intr, cfg)
    if smap.intrinsics.shape != intr.shape:
        raise FusionError(f"the map's camera is {smap.intrinsics.width}x{smap.intrinsics.height}, the capture's {intr.width}x{intr.height}")
    frames: list[FrameStats] = []
    skipped: dict[str, list[int]] = {k: [] for k in SKIP_REASONS}
    poses: dict[int, np.ndarray] = {}
    scale = np.float32(capture.rig.depth_scale)
    viewer.camera(capture.rig)
    shown_map_t = -np.inf
    last_fused = None
    t0 = time.perf_counter()
    for n, frame in enumerate(capture):
        if max_frames is not None and n >= max_frames:
            break
        T = pose_at(trajectory, frame.timestamp, cfg.pose_max_diff, cfg.interpolate_poses)
        if T is None:
            st = FrameStats(index=frame.index, timestamp=frame.timestamp, status="no_pose")
        else:
            try:
                T = as_rigid(T, f"pose of frame {frame.index} (t={frame.timestamp:.6f})")
            except NonRigidError as e:
                log.info("%s; frame skipped", e)
                st = FrameStats(index=frame.index, timestamp=frame.timestamp, status="bad_pose")
            else:
                depth = und.depth(frame.depth).astype(np.float32) * scale
                st = smap.integrate(depth, und.color(frame.color), T, frame.timestamp, frame.index)
                if st.status == "fused":
                    poses[frame.index] = T
                    last_fused = frame.index
                    viewer.frame(frame, T)
                    if frame.timestamp - shown_map_t >= VIEW_MAP_EVERY_S:
                        shown_map_t = frame.timestamp
                        viewer.surfels(frame.index, lambda: smap.export(stable_only=stable_only))
        if st.status != "fused":
            skipped[st.status].append(frame.index)
        frames.append(st)
        if progress is not None:
            progress(st)
    if last_fused is not None:
        viewer.surfels(last_fused, lambda: smap.export(stable_only=stable_only))
    wall = time.perf_counter() - t0
    if not poses:
        why = ", ".join(f"{len(v)} {SKIP_REASONS[k]}" for k, v in skipped.items() if v) or "the capture has no frames"
        raise FusionError(f"no frame could be fused ({why}); does the trajectory belong to this capture?", capture.path)
    for k, v in skipped.items():
        if v:
            log.warning("%d frame(s) skipped: %s (frames %s)", len(v), SKIP_REASONS[k], _ranges(v))
    return FusionResult(
        map=smap,
        cloud=smap.export(stable_only=stable_only),
        frames=frames,
        skipped=skipped,
        poses=poses,
        intrinsics=intr,
        wall_s=wall,
        config=cfg,
        stable_only=stable_only,
    )


def peak_rss_mib() -> float | None:
    """Peak resident memory of this process so far (MiB), where the platform tells it."""
    try:
        import resource  # POSIX only: elsewhere the peak is not known
    except ImportError:  # pragma: no cover - not on POSIX
        return None
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def write_outputs(result: FusionResult, out_dir, preview_pose: str = "first", extra: dict | None = None,
                  name: str = "") -> dict:
    """Write ``map.ply``, ``preview.png``, ``overview.png`` and ``stats.json`` of a fusion into
    ``out_dir`` (atomically).

    ``preview_pose`` is the view of ``preview.png`` (see :func:`directfusion.surfel.render.preview_camera`);
    ``extra`` entries are added to the stats as sections (e.g. the input paths). ``stats.json`` has
    the one layout (:mod:`directfusion.io.stats`); returns what it holds.
    """
    out = Path(out_dir)
    cloud = result.cloud
    views, entries = render_previews(result, preview_pose)  # first: a bad view spec leaves no map behind
    write_surfel_ply(out / "map.ply", cloud, comment=f"directfusion surfel map{' of ' + name if name else ''}")
    for view, rgb in views.items():
        write_color(out / f"{view}.png", rgb)
    summ = {**result.summary(), "exported_kind": "stable" if result.stable_only else "all",
            "peak_rss_mib": peak_rss_mib()}
    sections = {
        **(extra or {}),
        "skipped_frames": result.skipped,
        "skip_reasons": SKIP_REASONS,
        **entries,
    }
    frames = [f.to_dict() for f in result.frames]
    write_stats(out / "stats.json", summ, frames, sections)
    return {"summary": summ, **sections, "frames": frames}

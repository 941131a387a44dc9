"""What a run shows while it runs: the :class:`Viewer` protocol, the :class:`NullViewer` and
:func:`open_viewer` (``--rerun FILE.rrd|spawn``).

The pipelines (:func:`~directfusion.slam.tracker.track_capture`,
:func:`~directfusion.surfel.pipeline.fuse_capture`, :class:`~directfusion.slam.system.Reconstruction`)
take a viewer and call it at fixed points: each frame with its pose, each loop closure, each
refresh of the surfel map. Without ``--rerun`` they get the :class:`NullViewer`, whose methods do
nothing (kiss-icp's stub visualiser), so a pipeline never asks whether anyone is watching and
costs nothing extra when nobody is. The Rerun viewer (:mod:`directfusion.viz.rerun_viewer`) is
imported only by :func:`open_viewer` when asked for; it runs the SDK in a process of its own
(:mod:`directfusion.viz.rerun_writer`), never in the pipeline's.

A viewer is a context manager: leaving the block normally finishes it (a ``.rrd`` file is
renamed into place complete), leaving it by an exception or Ctrl-C aborts it (the temporary file
is removed, nothing half-written is left).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Callable, Iterable, Mapping, Protocol

import numpy as np

from directfusion.errors import OutputError
from directfusion.frame import Frame
from directfusion.io.atomic import TMP_PREFIX, check_output_file
from directfusion.io.ply import SurfelCloud
from directfusion.rig import Rig

__all__ = ["Viewer", "NullViewer", "NULL_VIEWER", "open_viewer", "check_rerun_target", "SPAWN", "RERUN_HELP",
           "VIEW_MAP_EVERY_S"]

#: the ``--rerun`` value that starts the live viewer instead of writing a file
SPAWN = "spawn"
#: seconds of capture time between two refreshes of the map a pipeline shows its viewer for new
#: frames (``fuse``: fused frames; ``reconstruct``: new keyframes, which on a turning camera come
#: every few frames): each refresh sends the whole map (up to ``rerun_viewer.MAX_MAP_POINTS``
#: surfels), so refreshing at every keyframe made most of a recording's cost; loop closures and
#: the last frame refresh it too
VIEW_MAP_EVERY_S = 1.0
#: the help of every command's ``--rerun`` option
RERUN_HELP = ("Rerun recording of the run: FILE.rrd (open it with `rerun FILE.rrd`) or 'spawn' for the live "
              "viewer; frames, depth, camera, path, keyframes and the surfel map on a frame timeline.")


class Viewer(Protocol):
    """What a pipeline tells a viewer. Calls may come from several threads (tracking, dense map);
    none may block the caller for long."""

    def camera(self, rig: Rig) -> None:
        """The registered rig of the frames to come (its colour camera, depth scale)."""

    def frame(self, frame: Frame, T_world_cam: np.ndarray, keyframe_id: int | None = None) -> None:
        """A tracked (or posed) frame: its images, its pose, and the keyframe it made, if any."""

    def loop_closure(self, index: int, T_world_a: np.ndarray, T_world_b: np.ndarray) -> None:
        """A loop closed between two keyframes (their poses) while frame ``index`` was current."""

    def correct(self, index: int, frame_poses: Mapping[int, np.ndarray],
                keyframe_poses: Mapping[int, np.ndarray]) -> None:
        """Corrected poses of earlier frames and keyframes (by frame index and keyframe id)."""

    def surfels(self, index: int, export: Callable[[], SurfelCloud]) -> None:
        """The surfel map changed enough to be shown again; ``export()`` gives it (thread-safe)."""

    def close(self) -> None:
        """Finish: everything logged is delivered (a file is complete and in place)."""

    def abort(self) -> None:
        """Give up: nothing half-written is left behind."""

    def __enter__(self) -> "Viewer": ...

    def __exit__(self, *exc) -> None: ...


class NullViewer:
    """The viewer of a run nobody watches: every call does nothing."""

    def camera(self, rig: Rig) -> None:
        pass

    def frame(self, frame: Frame, T_world_cam: np.ndarray, keyframe_id: int | None = None) -> None:
        pass

    def loop_closure(self, index: int, T_world_a: np.ndarray, T_world_b: np.ndarray) -> None:
        pass

    def correct(self, index: int, frame_poses: Mapping[int, np.ndarray],
                keyframe_poses: Mapping[int, np.ndarray]) -> None:
        pass

    def surfels(self, index: int, export: Callable[[], SurfelCloud]) -> None:
        pass

    def close(self) -> None:
        pass

    def abort(self) -> None:
        pass

    def __enter__(self) -> "NullViewer":
        return self

    def __exit__(self, *exc) -> None:
        pass


#: the viewer pipelines get by default (it keeps no state, so one is shared)
NULL_VIEWER = NullViewer()


def check_rerun_target(spec: str, inputs: Iterable[str | Path] = ()) -> Path | None:
    """Check a ``--rerun`` value before any work: ``spawn`` (None is returned) or a ``.rrd`` file
    that may be written (not an input, its folder creatable and writable); its resolved path."""
    if spec == SPAWN:
        return None
    p = Path(spec).expanduser()
    if p.suffix.lower() != ".rrd":
        raise OutputError(f"--rerun expects a .rrd file or '{SPAWN}'", p)
    res = check_output_file(p, inputs)  # creates nothing: the recording makes its folder when it starts
    if not res.parent.is_dir():
        return res
    try:  # the real test in an existing folder (an ACL, a quota, a FUSE mount may still refuse)
        fd, probe = tempfile.mkstemp(prefix=TMP_PREFIX + res.name + ".", dir=res.parent)
    except OSError as e:
        raise OutputError(f"cannot write the Rerun recording here: {e.strerror or e}", res.parent) from None
    os.close(fd)
    os.unlink(probe)
    return res


def open_viewer(spec: str | None, inputs: Iterable[str | Path] = (), name: str = "directfusion") -> Viewer:
    """The viewer for a ``--rerun`` value: None -> :class:`NullViewer`; ``spawn`` -> a live Rerun
    viewer; a ``.rrd`` path -> a Rerun recording written there atomically. ``name`` labels the
    recording (the command and capture). Bad paths raise :class:`OutputError` at once."""
    if spec is None:
        return NullViewer()
    target = check_rerun_target(spec, inputs)
    # rerun-sdk is heavy (a Rust extension): imported only when a viewer is asked for
    from directfusion.viz.rerun_viewer import RerunViewer

    return RerunViewer(target, name)

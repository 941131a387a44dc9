"""``directfusion track CAPTURE [--rig RIG] -o OUT``: direct RGB-D tracking of a registered capture.

Writes ``OUT/trajectory.tum`` (``T_world_cam`` of the colour camera at every frame's timestamp),
``OUT/keyframes.tum``, ``OUT/stats.json`` (a summary and, per frame, time in ms, iterations per
pyramid level, final photometric RMS, inlier share, keyframe flag and tracking state) and
``OUT/config.yaml``. ``trajectory.tum`` is written last: a folder without it is an incomplete run.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Optional

import typer

from directfusion.cli import common
from directfusion.config import load_config_file
from directfusion.errors import Interrupted
from directfusion.io import open_capture
from directfusion.io.atomic import OutputFolder, fingerprint_of
from directfusion.io.runconfig import write_config
from directfusion.viz import RERUN_HELP, check_rerun_target, open_viewer

# The tracker (torch, kornia) is imported inside the functions: the command table stays cheap to
# build (tests/cli/test_startup.py).

__all__ = ["command", "load_tracker_config", "write_outputs"]


def load_tracker_config(path: str | Path | None, overrides: dict[str, Any] | None = None):
    """A :class:`~directfusion.slam.TrackerConfig` from an optional YAML file (a mapping of options,
    or a ``config.yaml`` written by ``track``, whose ``config`` section is used) and explicit overrides."""
    from directfusion.slam.tracker import TrackerConfig  # OpenCV: on use, not at CLI start-up

    return load_config_file(TrackerConfig, path, "track", "tracker", overrides)


def write_outputs(out: Path, result, source: str) -> dict[str, Path]:
    """Write ``trajectory.tum``, ``keyframes.tum`` and ``stats.json`` into ``out`` (``TrackOutput.write``)."""
    return result.write(out, source)


def command(
    capture: str = typer.Argument(..., help="Registered capture: capture folder (align output), TUM folder or image folder."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder (created if needed).", readable=False),
    rig: Optional[str] = common.RIG_OPTION,
    fps: Optional[float] = common.FPS_OPTION,
    depth_scale: Optional[float] = common.DEPTH_SCALE_OPTION,
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML file of tracker options (see config.yaml of a run).", readable=False),
    reference: Optional[str] = typer.Option(None, "--reference", help="Align each frame to the last 'keyframe' (default) or to the 'previous' frame."),
    max_frames: Optional[int] = typer.Option(None, "--max-frames", min=1, help="Track only the first N frames."),
    rerun: Optional[str] = typer.Option(None, "--rerun", metavar="FILE.rrd|spawn", help=RERUN_HELP),
) -> None:
    from directfusion.slam.tracker import track_capture  # OpenCV: on use, not at CLI start-up

    if rerun is not None:
        check_rerun_target(rerun, [capture])  # a bad path is refused before the long run
    overrides = {"reference": reference} if reference else {}
    cfg = load_tracker_config(config, overrides)
    with open_capture(capture, rig=rig, fps=fps, depth_scale=depth_scale) as cap:
        cap.rig.require_registered(cap.path)
        arguments = {"capture": str(cap.path), "rig": rig, "config": str(config) if config else None,
                     "max_frames": max_frames, "fps": fps, "depth_scale": depth_scale, "rerun": rerun}
        folder = OutputFolder.claim(out, "track", inputs=[cap.path], fingerprint=fingerprint_of([arguments, cfg]))
        out_dir = folder.path
        n = len(cap) if max_frames is None else min(max_frames, len(cap))
        view = _Limited(cap, n)
        t0 = time.perf_counter()
        with folder:
            if folder.holds(rerun):
                folder.begin()  # the recording is written during the run: the earlier set goes first
            try:
                with common.progress_bar("track", n, "{fps:.1f} fps  {state}") as bar, \
                        open_viewer(rerun, [cap.path], f"track {cap.path.name}") as viewer:
                    def progress(r) -> None:
                        elapsed = max(time.perf_counter() - t0, 1e-9)
                        bar.advance(1, fps=(r.index + 1) / elapsed, state=r.state)

                    with common.about(cap.path):
                        result = track_capture(view, cfg, progress, viewer=viewer)
            except KeyboardInterrupt:
                raise Interrupted(f"track stopped before the end; nothing written to {folder.display}; rerun the "
                                  "same command to start again") from None
            wall = time.perf_counter() - t0
            with common.writing_outputs("track", folder):
                folder.begin()
                write_config(out_dir, "track", cfg, {**arguments, "out": str(out_dir)})
                paths = write_outputs(out_dir, result, str(cap.path))  # trajectory.tum last: marks completion
                folder.finish()
    s = result.summary()
    common.print_summary(
        f"track: {cap.path}",
        [
            ("frames", s["frames"]),
            ("keyframes", s["keyframes"]),
            ("states ok / weak / lost", f"{s['ok']} / {s['weak']} / {s['lost']}"),
            ("relocalised", s["relocalised"]),
            ("frame clock", "timestamps as recorded" if s["frame_period_ms"] is None else
             f"{s['frame_period_ms']:.3f} ms per frame; stamps up to {s['max_exposure_offset_ms']:.1f} ms off it"),
            ("tracking ms median / p95 / max", f"{s['median_ms']:.2f} / {s['p95_ms']:.2f} / {s['max_ms']:.2f}"),
            ("wall time s (decode included)", f"{wall:.2f}"),
            ("trajectory", str(paths["trajectory"])),
            ("keyframes file", str(paths["keyframes"])),
            ("stats", str(paths["stats"])),
        ],
    )


class _Limited:
    """The first ``n`` frames of a capture, with the capture's rig and path (for track_capture)."""

    def __init__(self, cap, n: int):
        self._cap, self._n = cap, n
        self.rig, self.path = cap.rig, cap.path

    def __len__(self) -> int:
        return self._n

    def __iter__(self):
        for i, frame in enumerate(self._cap):
            if i >= self._n:
                break
            yield frame

"""``directfusion align CAPTURE [CAPTURE ...] -o OUT [--rig RIG] [--method w-matrix|exact] [--workers N] [--scheduler ADDRESS]``.

Registers the depth of each capture to its colour camera and writes a directfusion capture folder
(one capture: ``OUT``; several: ``OUT/<capture name>`` each). Resumable; ``--force`` redoes all.
``--scheduler`` sends chunks of frames to the workers of a Dask cluster
(:mod:`directfusion.cli.cluster`), with the same outputs; there a capture that fails is listed in the
summary while the others go on (exit code 1).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import List, Optional

import typer

from directfusion.cli import common
from directfusion.io import open_capture
from directfusion.rig import resolve_rig


def command(
    captures: List[str] = typer.Argument(..., metavar="CAPTURE...", help="RealSense .bag/.db3, capture folder, or image folder (with --rig)."),
    out: Path = typer.Option(..., "--out", "-o", help="Output capture folder (several captures: one sub-folder each).", readable=False),
    rig: Optional[str] = common.RIG_OPTION,
    fps: Optional[float] = common.FPS_OPTION,
    depth_scale: Optional[float] = common.DEPTH_SCALE_OPTION,
    method: str = typer.Option("w-matrix", "--method", "-m", help="w-matrix (the paper's W matrix, default) or exact (bit-identical to rs.align)."),
    workers: int = typer.Option(0, "--workers", "-j", min=0, help="Worker processes (0: one per core; a single process for short captures)."),
    force: bool = typer.Option(False, "--force", help="Redo every frame instead of resuming."),
    on_bad_frame: str = typer.Option("skip", "--on-bad-frame", help="skip (report and skip unreadable frames) or error (stop)."),
    splat: str = typer.Option("auto", "--splat", help="w-matrix: auto (footprint when the colour grid is finer, default), point (nearest pixel, the paper) or footprint (fill covered pixels)."),
    exact_z: bool = typer.Option(False, "--exact-z", help="w-matrix: exact projection and colour-frame depth instead of d_RGB ≈ d_d."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Run on a Dask cluster: tcp://HOST:PORT of a `dask scheduler`, or local:N for N local worker processes (--workers is then unused)."),
) -> None:
    # the align stage (torch, OpenCV) is imported inside the command: every other command's start-up stays fast
    from directfusion.align import METHODS, ON_BAD_FRAME, SPLATS, AlignConfig, RegisterConfig, align_capture
    from directfusion.align.register import AlignError

    if method not in METHODS:
        raise AlignError(f"--method: expected one of {', '.join(METHODS)}, got {method!r}")
    if on_bad_frame not in ON_BAD_FRAME:
        raise AlignError(f"--on-bad-frame: expected one of {', '.join(ON_BAD_FRAME)}, got {on_bad_frame!r}")
    if splat not in SPLATS:
        raise AlignError(f"--splat: expected one of {', '.join(SPLATS)}, got {splat!r}")
    cfg = AlignConfig(register=RegisterConfig(method=method, splat=splat, exact_z=exact_z), workers=workers,
                      on_bad_frame=on_bad_frame, force=force)
    outs = common.capture_out_dirs(captures, out)
    rig_obj = resolve_rig(rig)
    if scheduler is not None:
        # workers run elsewhere: paths relative to this folder are sent absolute
        captures, outs = [os.path.abspath(c) for c in captures], [Path(os.path.abspath(o)) for o in outs]
        with common.cluster_session(scheduler, captures, outs) as session:
            with common.progress_bar("align on the cluster", None, "{state}") as bar:
                results = session.align(captures, outs, rig_obj, cfg, progress=bar.advance,
                                        open_options={"fps": fps, "depth_scale": depth_scale})
        _print_cluster_summary(captures, results)
        return
    rows = []
    for cap, o in zip(captures, outs):
        with open_capture(cap, rig=rig_obj, fps=fps, depth_scale=depth_scale) as capture:
            with common.progress_bar(f"align {Path(cap).name}", len(capture), extra="{state}") as bar:
                def progress(done: int, total: int, **fields) -> None:
                    bar.advance(1, **fields)

                with common.about(cap):
                    summary = align_capture(capture, o, rig=rig_obj, config=cfg, progress=progress)
        for idx, reason in summary.skipped:
            common.warn(f"{cap}: frame {idx} skipped: {reason}")
        rows.append(summary)
    if len(rows) == 1:
        common.print_summary("align", rows[0].rows())
    else:
        common.print_summary("align", [
            (Path(s.source).name, str(s.out_dir), s.frames_out, s.written, s.reused, len(s.skipped), f"{s.fps:.2f}")
            for s in rows
        ], ("capture", "output", "frames", "registered now", "kept", "skipped", "frames/s"))


def _print_cluster_summary(captures: list[str], results: list) -> None:
    """The summary of ``--scheduler``: the single-capture table, or one row per capture with the
    reason of each failed one; exit code 1 when any failed."""
    failed = [r for r in results if isinstance(r, str)]
    for cap, s in zip(captures, results):
        if not isinstance(s, str):
            for idx, reason in s.skipped:
                common.warn(f"{cap}: frame {idx} skipped: {reason}")
    if len(results) == 1 and not failed:
        common.print_summary("align", results[0].rows())
        return
    rows = []
    for cap, s in zip(captures, results):
        if isinstance(s, str):
            rows.append((Path(cap).name, "-", f"failed: {s}", "-", "-", "-", "-"))
        else:
            rows.append((Path(cap).name, str(s.out_dir), s.frames_out, s.written, s.reused, len(s.skipped), f"{s.fps:.2f}"))
    common.print_summary("align", rows, ("capture", "output", "frames", "registered now", "kept", "skipped", "frames/s"))
    if failed:
        common.err.print(f"error: {len(failed)} of {len(results)} captures failed (see the summary)", highlight=False)
        raise typer.Exit(1)


__all__ = ["command"]

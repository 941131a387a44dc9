"""``directfusion fuse CAPTURE --trajectory T.tum [--rig RIG] -o OUT [--all] [--preview-pose P]``.

Fuses a registered capture with given poses into a surfel map and writes ``OUT/map.ply`` (binary
PLY, stable surfels unless ``--all``), ``OUT/preview.png`` (the map rendered from ``--preview-pose``,
by default the first fused frame's pose), ``OUT/overview.png`` (the map seen from outside),
``OUT/stats.json`` (counts, skipped frames, per-frame timings, memory) and ``OUT/config.yaml``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from directfusion.cli import common
from directfusion.config import load_config_file
from directfusion.errors import Interrupted
from directfusion.io import open_capture
from directfusion.io.atomic import OutputFolder, fingerprint_of
from directfusion.io.runconfig import write_config
from directfusion.io.trajectory import read_tum
from directfusion.viz import RERUN_HELP, check_rerun_target, open_viewer

__all__ = ["command", "load_fusion_config"]


def load_fusion_config(path: Path | None):
    """A :class:`FusionConfig` from a YAML file of its fields, or from a ``config.yaml`` that ``fuse``
    wrote (its ``config`` section); defaults when ``path`` is None."""
    from directfusion.surfel import FusionConfig  # OpenCV: on use, not at CLI start-up

    return load_config_file(FusionConfig, path, "fuse", "fusion")


def command(
    capture: str = typer.Argument(..., help="Registered capture: TUM folder or capture folder written by `align`."),
    trajectory: Path = typer.Option(..., "--trajectory", "-t", help="TUM trajectory, T_world_cam of the colour camera (from `track`, or ground truth).", readable=False),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder (map.ply, preview.png, overview.png, stats.json, config.yaml).", readable=False),
    rig: Optional[str] = common.RIG_OPTION,
    fps: Optional[float] = common.FPS_OPTION,
    depth_scale: Optional[float] = common.DEPTH_SCALE_OPTION,
    all_surfels: bool = typer.Option(False, "--all", help="Export every surfel, not only the stable ones."),
    preview_pose: str = typer.Option("first", "--preview-pose", help="Viewpoint of preview.png: first (default), last, frame:N, overview or 'tx,ty,tz,qx,qy,qz,qw' (T_world_cam)."),
    config_file: Optional[Path] = typer.Option(None, "--config", help="YAML of FusionConfig options (or a config.yaml written by fuse).", readable=False),
    max_frames: Optional[int] = typer.Option(None, "--max-frames", min=1, help="Fuse only the first N frames."),
    rerun: Optional[str] = typer.Option(None, "--rerun", metavar="FILE.rrd|spawn", help=RERUN_HELP),
) -> None:
    # the stage (OpenCV) is imported here, not at the top, so that building the command table stays cheap
    from directfusion.surfel import fuse_capture, parse_preview_pose
    from directfusion.surfel.pipeline import write_outputs

    parse_preview_pose(preview_pose)  # reject a bad value before the long run
    if rerun is not None:
        check_rerun_target(rerun, [capture, trajectory])
    cfg = load_fusion_config(config_file)
    traj = read_tum(trajectory)
    with open_capture(capture, rig=rig, fps=fps, depth_scale=depth_scale) as cap:
        arguments = {"capture": capture, "trajectory": trajectory, "rig": rig, "all": all_surfels,
                     "preview_pose": preview_pose, "config": config_file, "max_frames": max_frames,
                     "fps": fps, "depth_scale": depth_scale, "rerun": rerun}
        folder = OutputFolder.claim(out, "fuse", inputs=[capture, trajectory],
                                    fingerprint=fingerprint_of([arguments, cfg]))
        out_dir = folder.path
        with folder:
            if folder.holds(rerun):
                folder.begin()  # the recording is written during the run: the earlier set goes first
            try:
                with common.progress_bar("fusing", total=len(cap) if max_frames is None else min(len(cap), max_frames),
                                         extra="{surfels} surfels, {ms:.1f} ms/frame") as bar, \
                        open_viewer(rerun, [capture, trajectory], f"fuse {cap.path.name}") as viewer:
                    with common.about(cap.path):
                        result = fuse_capture(
                            cap, traj, cfg,
                            progress=lambda st: bar.advance(1, surfels=st.surfels, ms=st.ms),
                            stable_only=not all_surfels, max_frames=max_frames, viewer=viewer,
                        )
            except KeyboardInterrupt:
                raise Interrupted(f"fuse stopped before the end; nothing written to {folder.display}; rerun the "
                                  "same command to start again") from None
            cloud = result.cloud
            if len(cloud) == 0:
                common.warn(f"the map has no {'' if all_surfels else 'stable '}surfels after {len(result.fused)} "
                            "fused frames" + ("" if all_surfels else "; fuse more frames or pass --all"))
            with common.writing_outputs("fuse", folder):
                folder.begin()
                stats = write_outputs(result, out_dir, preview_pose, name=cap.path.name,
                                      extra={"capture": str(cap.path), "trajectory": str(trajectory)})
                write_config(out_dir, "fuse", cfg, arguments={**arguments, "out": out})
                folder.finish()
        summ, peak, what = result.summary(), stats["summary"]["peak_rss_mib"], stats["preview"]["view"]

    t = result.timing()
    skipped = ", ".join(f"{v} {k}" for k, v in summ["skipped"].items() if v) or "none"
    common.print_summary(
        f"fuse: {out_dir}",
        [
            ("frames fused", f"{summ['fused']} of {len(result.frames)}"),
            ("frames skipped", skipped),
            ("surfels written", f"{len(cloud)} ({'all' if all_surfels else 'stable'}; {summ['surfels']} live, {summ['stable']} stable)"),
            ("fusion time / frame", f"median {t['median_ms']:.1f} ms, p90 {t['p90_ms']:.1f} ms"),
            ("wall time", f"{result.wall_s:.1f} s (decoding included)"),
            ("map memory", f"{summ['map_bytes'] / 2**20:.1f} MiB" + (f" (peak RSS {peak:.0f} MiB)" if peak else "")),
            ("preview", f"{what}"),
            ("outputs", "map.ply, preview.png, overview.png, stats.json, config.yaml"),
        ],
    )


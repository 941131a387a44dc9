"""``directfusion reconstruct CAPTURE [--rig RIG] -o OUT [--realtime]``: the full real-time system.

Tracking, local mapping, loop closing and the dense surfel map run in their own threads
(:mod:`directfusion.slam.system`). Writes ``OUT/trajectory.tum`` (``T_world_cam`` of the colour
camera at every tracked frame, from the final keyframe poses), ``OUT/keyframes.tum``,
``OUT/map.ply`` (binary PLY, stable surfels unless ``--all``), ``OUT/preview.png``,
``OUT/stats.json`` (summary, per-thread CPU time, per-stage timings, loop closures, optimisations,
tracking state per frame) and ``OUT/config.yaml``; ``trajectory.tum`` comes last (a folder without
it is an incomplete run; rerunning the same command rewrites every file).

Captures: everything ``open_capture`` reads. Depth must be registered to colour (TUM folders, the
capture folders ``align`` writes, registered RealSense recordings); an unregistered capture (a raw
D415 capture folder or RealSense recording) is refused with a message to run ``directfusion
align`` first, which registers depth exactly once, with the rig's calibration, and keeps the
aligned frames for reuse.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any, Optional

import typer

from directfusion.cli import common
from directfusion.config import load_config_file, write_config
from directfusion.errors import DirectFusionError

__all__ = ["command", "load_reconstruct_config"]


def load_reconstruct_config(path: str | Path | None, overrides: dict[str, Any] | None = None):
    """A :class:`~directfusion.slam.system.ReconstructConfig` from an optional YAML file (a mapping
    of options, nested sections ``tracker``, ``mapping``, ``loop``, ``fusion``; or a ``config.yaml``
    written by ``reconstruct``, whose ``config`` section is used) and explicit overrides."""
    from directfusion.slam.system import ReconstructConfig

    return load_config_file(ReconstructConfig, path, "reconstruct", "reconstruct", overrides)


def command(
    capture: str = typer.Argument(..., help="Registered capture: capture folder (align output), TUM folder, image folder or registered RealSense recording."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder (trajectory.tum, keyframes.tum, map.ply, preview.png, stats.json, config.yaml)."),
    rig: Optional[str] = typer.Option(None, "--rig", "-r", help="Rig file or preset (tum-fr1|tum-fr2|tum-fr3|d415-paper)."),
    fps: Optional[float] = common.FPS_OPTION,
    depth_scale: Optional[float] = common.DEPTH_SCALE_OPTION,
    realtime: bool = typer.Option(False, "--realtime", help="Play the capture at its frame rate and drop frames the system has no time for, as a live camera would (default: every frame)."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML of options (sections tracker, mapping, loop, fusion; or a config.yaml of a run)."),
    max_frames: Optional[int] = typer.Option(None, "--max-frames", min=1, help="Reconstruct only the first N frames."),
    no_map: bool = typer.Option(False, "--no-map", help="Skip the dense map (trajectory and keyframes only)."),
    no_loop: bool = typer.Option(False, "--no-loop", help="Disable loop closing."),
    all_surfels: bool = typer.Option(False, "--all", help="Export every surfel, not only the stable ones."),
    preview_pose: Optional[str] = typer.Option(None, "--preview-pose", help="Preview viewpoint: overview (default), first, last, frame:N or 'tx,ty,tz,qx,qy,qz,qw'."),
    on_bad_frame: Optional[str] = typer.Option(None, "--on-bad-frame", help="skip (default: report and skip unreadable frames) or error (stop)."),
) -> None:
    from directfusion.io import open_capture
    from directfusion.io.atomic import prepare_output_dir
    from directfusion.surfel.preview import parse_preview_pose

    overrides: dict[str, Any] = {}
    if realtime:
        overrides["realtime"] = True
    if no_map:
        overrides["map"] = False
    if all_surfels:
        overrides["export_all"] = True
    if preview_pose is not None:
        parse_preview_pose(preview_pose)  # reject a bad value before the long run
        overrides["preview_pose"] = preview_pose
    if on_bad_frame is not None:
        overrides["on_bad_frame"] = on_bad_frame
    cfg = load_reconstruct_config(config, overrides)
    if no_loop:
        cfg.loop.enabled = False
    with open_capture(capture, rig=rig, fps=fps, depth_scale=depth_scale) as cap:
        cap.rig.require_registered(cap.path)
        from directfusion.slam.system import Reconstruction

        existed = Path(out).expanduser().exists()
        out_dir = prepare_output_dir(out, inputs=[cap.path])
        n = len(cap) if max_frames is None else min(max_frames, len(cap))
        try:
            with common.progress_bar("reconstruct", n, "{fps:.1f} fps  {state}  kf {kf}  loops {loops}") as bar:
                def progress(rec, info) -> None:
                    bar.advance(1, fps=info["fps"], state=rec.state, kf=info["keyframes"], loops=info["loops"])

                system = Reconstruction(cap.rig, cfg)
                cfg = system.config  # as chosen for the camera (written to config.yaml)
                result = system.run(cap, progress, max_frames=max_frames)
            for idx, reason in [(s["index"], s["reason"]) for s in result.stats["skipped_frames"]]:
                common.warn(f"{cap.path}: frame {idx} skipped: {reason}")
            if result.fusion is not None and len(result.fusion.cloud) == 0:
                common.warn(f"the map has no {'' if cfg.export_all else 'stable '}surfels after "
                            f"{result.summary['fused']} fused frames" + ("" if cfg.export_all else "; pass --all to export all"))
            write_config(out_dir, "reconstruct", cfg, {
                "capture": str(cap.path), "rig": rig, "out": str(out_dir), "realtime": realtime, "config": config,
                "max_frames": max_frames, "no_map": no_map, "no_loop": no_loop, "all": all_surfels,
                "preview_pose": preview_pose, "on_bad_frame": on_bad_frame, "fps": fps, "depth_scale": depth_scale,
            })
            paths = result.write(out_dir, str(cap.path), extra={"capture": str(cap.path)})
        except DirectFusionError:
            if not existed and out_dir.is_dir() and not any(out_dir.iterdir()):
                shutil.rmtree(out_dir, ignore_errors=True)  # leave nothing behind for a failed run
            raise
    s = result.summary
    th = result.stats["threads"]
    rows = [
        ("frames tracked", f"{s['frames']} of {s['frames_in_capture']}" + (f" ({s['dropped_realtime']} dropped, real time)" if realtime else "")),
        ("keyframes", s["keyframes"]),
        ("states ok / weak / lost", f"{s['ok']} / {s['weak']} / {s['lost']}" + (f", {s['relocalised']} relocalised" if s["relocalised"] else "")),
        ("loop closures", s["loop_closures"]),
        ("wall time (decode included)", f"{s['wall_s']:.2f} s, {s['fps']:.1f} frames/s"),
        ("CPU time per thread (s)", ", ".join(f"{k} {v['cpu_s']:.2f}" for k, v in th.items())),
        ("CPU / wall", f"{s['cpu_per_wall']:.2f}"),
    ]
    if result.fusion is not None:
        rows.append(("surfels written", f"{s['surfels_exported']} ({'all' if cfg.export_all else 'stable'}; {s['surfels']} live)"))
    if s.get("peak_rss_mib"):
        rows.append(("peak memory", f"{s['peak_rss_mib']:.0f} MiB"))
    rows.append(("outputs", ", ".join(p.name for p in paths.values()) + ", config.yaml"))
    common.print_summary(f"reconstruct: {out_dir}", rows)

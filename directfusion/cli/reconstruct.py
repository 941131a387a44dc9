"""``directfusion reconstruct CAPTURE... [--rig RIG] -o OUT [--realtime] [--scheduler ADDRESS]``: the full real-time system.

Tracking, local mapping, loop closing and the dense surfel map run in their own threads
(:mod:`directfusion.slam.system`). Writes ``OUT/trajectory.tum`` (``T_world_cam`` of the colour
camera at every tracked frame, from the final keyframe poses), ``OUT/keyframes.tum``,
``OUT/map.ply`` (binary PLY, stable surfels unless ``--all``), ``OUT/preview.png`` (first
frame's view), ``OUT/overview.png``, ``OUT/mesh.ply`` (``--mesh``),
``OUT/stats.json`` (summary, per-thread CPU time, per-stage timings, loop closures, optimisations,
tracking state per frame) and ``OUT/config.yaml``; ``trajectory.tum`` comes last (a folder without
it is an incomplete run; rerunning the same command rewrites every file). A run that fails after
frames were tracked still writes what it has: ``trajectory.partial.tum`` (the frames so far, at the
graph's poses of that moment), ``keyframes.tum``, ``stats.json`` (``"complete": false`` and the
error in its summary) and ``config.yaml``; the error is reported as usual.

Captures: everything ``open_capture`` reads. Depth must be registered to colour (TUM folders, the
capture folders ``align`` writes, registered RealSense recordings); an unregistered capture (a raw
D415 capture folder or RealSense recording) is refused with a message to run ``directfusion
align`` first, which registers depth exactly once, with the rig's calibration, and keeps the
aligned frames for reuse.

Several captures: ``OUT/<capture name>/`` each (names made unique as ``align`` does), one after
the other here or one task per capture on a Dask cluster (``--scheduler``, :mod:`directfusion.cli.cluster`).
A capture whose folder holds a complete run of the same arguments and options is kept; a capture
that fails is listed with its reason while the others go on (exit code 1). One capture without
``--scheduler`` rewrites its outputs every time, as it always has.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, List, Optional

import typer

from directfusion.cli import common
from directfusion.cli.mesh import write_mesh
from directfusion.config import load_config_file
from directfusion.errors import DirectFusionError, Interrupted
from directfusion.io import open_capture
from directfusion.io.atomic import OutputFolder, fingerprint_of
from directfusion.io.runconfig import write_config
from directfusion.viz import RERUN_HELP, check_rerun_target, open_viewer

__all__ = ["command", "load_reconstruct_config", "reconstruct_one"]


def load_reconstruct_config(path: str | Path | None, overrides: dict[str, Any] | None = None):
    """A :class:`~directfusion.slam.system.ReconstructConfig` from an optional YAML file (a mapping
    of options, nested sections ``tracker``, ``mapping``, ``loop``, ``fusion``; or a ``config.yaml``
    written by ``reconstruct``, whose ``config`` section is used) and explicit overrides."""
    from directfusion.slam.system import ReconstructConfig  # OpenCV: on use, not at CLI start-up

    return load_config_file(ReconstructConfig, path, "reconstruct", "reconstruct", overrides)


def reconstruct_one(capture: str, out: str | Path, rig: str | None, cfg, arguments: dict[str, Any],
                    max_frames: int | None = None, progress: Callable[..., None] | None = None,
                    keep_complete: bool = False, rerun: str | None = None) -> dict[str, Any]:
    """Reconstruct one capture into ``out`` (the work of one capture, here or on a cluster worker).

    ``arguments`` are the command's options (written to ``config.yaml`` with the capture and
    output; ``fps`` and ``depth_scale`` also open image folders). The output folder is claimed
    under the output-folder rule (:class:`~directfusion.io.atomic.OutputFolder`). ``keep_complete``:
    a folder whose marker records a complete run of the same arguments and options is left as it
    is (``"state": "kept"``). ``progress(total, rec, info)``
    is called per frame; ``rerun`` (``--rerun FILE.rrd|spawn``) records the run (:mod:`directfusion.viz`):
    the recording starts once the folder is claimed, so a folder it lies in is created as the
    output folder (and removed again when the run keeps nothing), and it is complete before the
    marker records the output set (one inside the folder is part of it; a rerun replaces it).
    Returns the summary rows, the warnings and the state.
    """
    with open_capture(capture, rig=rig, fps=arguments.get("fps"), depth_scale=arguments.get("depth_scale")) as cap:
        cap.rig.require_registered(cap.path)
        from directfusion.slam.system import Reconstruction  # OpenCV: on use, not at CLI start-up

        n = len(cap) if max_frames is None else min(max_frames, len(cap))
        system = Reconstruction(cap.rig, cfg)
        cfg = system.config  # as chosen for the camera (written to config.yaml)
        args = {"capture": str(cap.path), "rig": rig, **arguments}
        folder = OutputFolder.claim(out, "reconstruct", inputs=[cap.path], fingerprint=fingerprint_of([args, cfg]))
        out_dir = folder.path
        args["out"] = str(out_dir)
        if keep_complete and folder.complete_earlier_run:
            return {"state": "kept", "out": str(out_dir), "rows": [], "warnings": [], "frames": 0}
        warnings = []
        tracked = [0]

        def on_frame(rec, info) -> None:
            tracked[0] += 1
            if progress is not None:
                progress(n, rec, info)

        partial_frames: list[int] = []

        def keep_partial(partial) -> None:  # a failed or interrupted run keeps the trajectory so far
            if len(partial.trajectory) == 0:
                return  # every frame was lost: an empty trajectory is nothing worth keeping
            folder.begin()
            write_config(out_dir, "reconstruct", cfg, args)
            partial.write(out_dir, str(cap.path), extra={"capture": str(cap.path)})
            partial_frames.append(len(partial.frames))

        with folder, open_viewer(rerun, [cap.path], f"reconstruct {cap.path.name}") as viewer:
            system.viewer = viewer
            try:
                with common.about(cap.path):
                    result = system.run(cap, on_frame, max_frames=max_frames, on_failure=keep_partial)
            except KeyboardInterrupt:
                if partial_frames:
                    raise Interrupted(f"reconstruct stopped after {partial_frames[0]} of {n} frames; kept the "
                                      f"trajectory so far in {folder.display} (trajectory.partial.tum, keyframes.tum, "
                                      "stats.json); rerun the same command to start again") from None
                kept = "left unchanged" if folder.has_previous else "removed" if folder.created else "left empty"
                raise Interrupted(f"reconstruct stopped after {tracked[0]} of {n} frames; nothing written "
                                  f"({folder.display} {kept}); rerun the same command to start again") from None
            except Exception:
                if partial_frames:
                    common.warn(f"the run failed after {partial_frames[0]} frames; kept what it had in {out_dir} "
                                "(trajectory.partial.tum, keyframes.tum, stats.json)")
                raise
            for idx, reason in [(s["index"], s["reason"]) for s in result.stats["skipped_frames"]]:
                warnings.append(f"{cap.path}: frame {idx} skipped: {reason}")
            if result.fusion is not None and len(result.fusion.cloud) == 0:
                warnings.append(f"the map has no {'' if cfg.export_all else 'stable '}surfels after "
                                f"{result.summary['fused']} fused frames" + ("" if cfg.export_all else "; pass --all to export all"))
            with common.writing_outputs("reconstruct", folder):
                folder.begin()
                write_config(out_dir, "reconstruct", cfg, args)
                mesh_info = _write_mesh(result, out_dir, warnings) if arguments.get("mesh") else None
                paths = result.write(out_dir, str(cap.path), extra={"capture": str(cap.path)})
                # the recording is complete and in place before the output set is recorded: one inside
                # the folder (`--rerun OUT/run.rrd`) is listed in the marker, so a rerun replaces it
                viewer.close()
                folder.finish()
    s = result.summary
    th = result.stats["threads"]
    realtime = bool(arguments.get("realtime"))
    rows = [
        ("frames tracked", f"{s['frames']} of {s['frames_in_capture']}"),
        ("frames dropped (real time)", f"{s['dropped_realtime']} by the reader, {s['map_dropped_realtime']} by the map, "
                                       f"{s['backend_skipped_realtime']} keyframe hand-overs by the back end") if realtime
        else ("frames dropped", "none (every frame; --realtime drops frames the system has no time for)"),
        ("keyframes", s["keyframes"]),
        ("states ok / weak / lost", f"{s['ok']} / {s['weak']} / {s['lost']}" + (f", {s['relocalised']} relocalised" if s["relocalised"] else "")),
        ("loop closures", f"{s['loop_closures']}" + (" (keyframe-candidate: " + ", ".join(
            f"{lc['keyframe']}-{lc['candidate']}" for lc in result.stats["loop_closures"][:8])
            + (", ..." if s["loop_closures"] > 8 else "") + ")" if s["loop_closures"] else "")),
        ("wall time (decode included)", f"{s['wall_s']:.2f} s, {s['fps']:.1f} frames/s"),
        ("CPU time per thread (s)", ", ".join(f"{k} {v['cpu_s']:.2f}" for k, v in th.items())),
        ("CPU / wall", f"{s['cpu_per_wall']:.2f}"),
    ]
    if result.fusion is not None:
        rows.append(("surfels written", f"{s['surfels_exported']} ({'all' if cfg.export_all else 'stable'}; {s['surfels']} live)"))
    if s.get("peak_rss_mib"):
        rows.append(("peak memory", f"{s['peak_rss_mib']:.0f} MiB"))
    if mesh_info:
        rows.append(("mesh", f"{mesh_info['faces']} faces, {mesh_info['vertices']} vertices ({mesh_info['seconds']:.1f} s)"))
    names = [p.name for p in paths.values()] + (["mesh.ply"] if mesh_info else []) + ["config.yaml"]
    rows.append(("outputs", ", ".join(names)))
    return {"state": "done", "out": str(out_dir), "rows": rows, "warnings": warnings, "frames": s["frames"],
            "keyframes": s["keyframes"], "loops": s["loop_closures"], "fps": s["fps"]}


def _write_mesh(result, out_dir: Path, warnings: list[str]) -> dict | None:
    """``mesh.ply`` of the run's map, written before ``trajectory.tum`` (which marks a complete
    run); a map with no surface to mesh is a warning, not a failed reconstruction."""
    from directfusion.surfel.mesh import MeshError  # OpenCV: on use, not at CLI start-up

    if result.fusion is None or len(result.fusion.cloud) == 0:
        warnings.append("no mesh.ply: the map is empty")
        return None
    try:
        return write_mesh(result.fusion.cloud, out_dir / "mesh.ply", 0.01, source="reconstruct map")
    except MeshError as e:
        warnings.append(f"no mesh.ply: {e}")
        return None


def command(
    captures: List[str] = typer.Argument(..., metavar="CAPTURE...", help="Registered capture(s): capture folder (align output), TUM folder, image folder or registered RealSense recording."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder (trajectory.tum, keyframes.tum, map.ply, preview.png, overview.png, stats.json, config.yaml; several captures: one sub-folder each).", readable=False),
    rig: Optional[str] = common.RIG_OPTION,
    fps: Optional[float] = common.FPS_OPTION,
    depth_scale: Optional[float] = common.DEPTH_SCALE_OPTION,
    realtime: bool = typer.Option(False, "--realtime", help="Play the capture at its frame rate and drop frames the system has no time for, as a live camera would (default: every frame)."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML of options (sections tracker, mapping, loop, features, fusion; or a config.yaml of a run).", readable=False),
    max_frames: Optional[int] = typer.Option(None, "--max-frames", min=1, help="Reconstruct only the first N frames."),
    no_map: bool = typer.Option(False, "--no-map", help="Skip the dense map (trajectory and keyframes only)."),
    no_loop: bool = typer.Option(False, "--no-loop", help="Disable loop closing."),
    all_surfels: bool = typer.Option(False, "--all", help="Export every surfel, not only the stable ones."),
    preview_pose: Optional[str] = typer.Option(None, "--preview-pose", help="Viewpoint of preview.png: first (default), last, frame:N, overview or 'tx,ty,tz,qx,qy,qz,qw'."),
    on_bad_frame: Optional[str] = typer.Option(None, "--on-bad-frame", help="skip (default: report and skip unreadable frames) or error (stop)."),
    mesh: bool = typer.Option(False, "--mesh", help="Also write mesh.ply: a triangle mesh of the map (1 cm TSDF, as `directfusion mesh`)."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Run one task per capture on a Dask cluster: tcp://HOST:PORT of a `dask scheduler`, or local:N for N local worker processes."),
    rerun: Optional[str] = typer.Option(None, "--rerun", metavar="FILE.rrd|spawn", help=RERUN_HELP + " One capture, without --scheduler."),
) -> None:
    from directfusion.surfel.render import parse_preview_pose  # OpenCV: on use, not at CLI start-up

    if rerun is not None and (len(captures) > 1 or scheduler is not None):
        raise typer.BadParameter("records one capture run here, not several or on a cluster", param_hint="--rerun")

    if mesh and no_map:
        raise typer.BadParameter("--mesh needs the dense map; drop --no-map", param_hint="--mesh")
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
    arguments = {"realtime": realtime, "config": config, "max_frames": max_frames, "no_map": no_map, "no_loop": no_loop,
                 "all": all_surfels, "preview_pose": preview_pose, "on_bad_frame": on_bad_frame, "fps": fps,
                 "depth_scale": depth_scale, "mesh": mesh}
    if len(captures) == 1 and scheduler is None:
        if rerun is not None:
            arguments["rerun"] = rerun
            check_rerun_target(rerun, captures)  # a bad path is refused before any work
        with common.progress_bar("reconstruct", None, "{fps:.1f} fps  {state}  kf {kf}  loops {loops}") as bar:
            def progress(total, rec, info) -> None:
                bar.advance(1, total=total, fps=info["fps"], state=rec.state, kf=info["keyframes"], loops=info["loops"])

            res = reconstruct_one(captures[0], out, rig, cfg, arguments, max_frames, progress, rerun=rerun)
        for w in res["warnings"]:
            common.warn(w)
        common.print_summary(f"reconstruct: {res['out']}", res["rows"])
        return
    outs = common.capture_out_dirs(captures, out, always_subfolders=True)
    if scheduler is not None:
        # workers run elsewhere: paths relative to this folder are sent absolute
        captures, outs = [os.path.abspath(c) for c in captures], [Path(os.path.abspath(o)) for o in outs]
        readable = list(captures)
        if rig is not None and Path(rig).expanduser().exists():  # a rig file (else a preset name)
            rig = os.path.abspath(Path(rig).expanduser())
            readable.append(rig)
        with common.cluster_session(scheduler, readable, outs) as session:
            with common.progress_bar("reconstruct on the cluster", None, "{state}") as bar:
                results = session.reconstruct(reconstruct_one, captures, outs, rig, cfg, arguments, max_frames,
                                              progress=bar.advance)
    else:
        results = []
        for cap, o in zip(captures, outs):
            try:
                with common.progress_bar(f"reconstruct {Path(cap).name}", None, "{fps:.1f} fps  {state}") as bar:
                    def progress(total, rec, info) -> None:
                        bar.advance(1, total=total, fps=info["fps"], state=rec.state)

                    results.append(reconstruct_one(cap, o, rig, cfg, arguments, max_frames, progress, keep_complete=True))
            except DirectFusionError as e:
                results.append({"state": "failed", "out": str(o), "reason": str(e)})
    print_many(captures, results)


def print_many(captures: list[str], results: list[dict[str, Any]]) -> None:
    """Warnings, the summary table of several captures and, when any failed, exit code 1."""
    for r in results:
        for w in r.get("warnings", []):
            common.warn(w)
    rows = []
    for cap, r in zip(captures, results):
        if r["state"] == "done":
            rows.append((Path(cap).name, r["out"], "done", r["frames"], r["keyframes"], r["loops"], f"{r['fps']:.1f}"))
        elif r["state"] == "kept":
            rows.append((Path(cap).name, r["out"], "kept (complete earlier run)", "-", "-", "-", "-"))
        else:
            rows.append((Path(cap).name, r["out"], f"failed: {r['reason']}", "-", "-", "-", "-"))
    common.print_summary("reconstruct", rows, ("capture", "output", "state", "frames", "keyframes", "loops", "frames/s"))
    failed = [r for r in results if r["state"] == "failed"]
    if failed:
        common.err.print(f"error: {len(failed)} of {len(results)} captures failed (see the summary)", highlight=False)
        raise typer.Exit(1)

"""``directfusion calibrate --board BOARD --camera left=DIR [--camera right=DIR ...] -o rig.yaml``.

Writes ``rig.yaml`` (CONVENTIONS.md schema, with per-camera RMS, views and standard deviations
and ``extrinsics_std``), a report folder (``report.json``, ``report.md``, plots and
``config.yaml``; default ``<rig stem>_report/`` beside the rig) and, on request, exports next to
``rig.yaml``. A camera source is a folder (pairing key = file stem) or a quoted glob such as
``'data/left*.jpg'`` (key = what the wildcards matched). The first camera is the reference.

``--recording REC.bag|REC.db3`` takes a board recording instead (realsense-viewer, emitter off):
its infrared 1, infrared 2 and colour streams (any subset) become cameras ``left``, ``right``,
``rgb``; the board is detected in every frame and ``--views`` framesets are chosen
(:mod:`directfusion.calib.selection`: the whole board in every camera, sharp, spread over position,
distance and tilt); the report lists the chosen frames, why the others were not chosen, the
coverage reached and our rig beside the recording's factory calibration.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from directfusion.cli import common
from directfusion.errors import InputError, Interrupted
from directfusion.io.atomic import OutputFolder, atomic_write_text, check_output_file, fingerprint_of
from directfusion.io.runconfig import write_config


def recording_rows(rec: dict) -> list[tuple[str, object]]:
    """Summary rows of a calibration from a recording: frames, selection, coverage, factory differences."""
    sel = rec["selection"]
    c = sel["counts"]
    rows: list[tuple[str, object]] = [
        ("recording frames", ", ".join(f"{n} {cam}" for cam, n in rec["frames"].items())),
        ("framesets: whole board / sharp / chosen", f"{c['framesets']}: {c['board_whole']} / {c['sharp']} / {c['chosen']}"),
        ("chosen frames", " ".join(sel["chosen"])),
    ]
    for cam, cov in sel["coverage"].items():
        rows.append((f"{cam}: coverage X Y size skew", " ".join(f"{cov[k]:.0%}" for k in ("X", "Y", "size", "skew"))))
    f = rec.get("factory")
    if f:
        for cam, d in f["cameras"].items():
            dd = d["diff_px"]
            rows.append((f"{cam}: ours - factory fx fy cx cy px", " ".join(f"{dd[k]:+.2f}" for k in ("fx", "fy", "cx", "cy"))))
        for name, e in f["extrinsics"].items():
            rows.append((f"{name}: baseline ours / factory mm", f"{e['baseline_mm']:.2f} / {e['factory_baseline_mm']:.2f}"))
            rows.append((f"{name}: ours - factory", f"{e['diff_translation_mm']:.3f} mm, {e['diff_rotation_deg']:.4f}°"))
    return rows


def command(
    board: str = typer.Option(..., "--board", "-b", help="Board file in targets/, shipped board name, or COLSxROWS@SQUARE (inner corners, metres), e.g. 9x6@0.025."),
    camera: List[str] = typer.Option([], "--camera", "-c", help="NAME=FOLDER (or NAME='dir/glob*.png'); repeat per camera; the first is the reference (D415: left)."),
    recording: Optional[Path] = typer.Option(None, "--recording", help="A RealSense board recording (.bag/.db3) with infrared and/or colour streams, instead of --camera folders.", readable=False),
    views: int = typer.Option(12, "--views", min=3, max=1000, help="With --recording: views to choose (every camera gets each)."),
    out: Path = typer.Option(..., "--out", "-o", help="Rig file to write (rig.yaml).", readable=False),
    report: Optional[Path] = typer.Option(None, "--report", help="Report folder (default: <rig stem>_report beside the rig).", readable=False),
    export: List[str] = typer.Option([], "--export", "-e", help="Also write opencv | orbslam2 | mrcal files next to the rig (repeatable)."),
    backend: str = typer.Option("directfusion", "--backend", help="directfusion, or mrcal: also run mrcal-calibrate-cameras on the same detections and report both."),
    mode: str = typer.Option("joint", "--mode", help="joint (one solve of all cameras) or opencv (calibrateCamera per camera + stereoCalibrate with fixed intrinsics, for comparisons)."),
    fix: List[str] = typer.Option([], "--fix", help="Hold an intrinsic fixed (fx fy cx cy k1 k2 p1 p2 k3; distortion terms at 0); repeatable."),
    all_terms: bool = typer.Option(False, "--all-distortion-terms", help="Estimate k1 k2 p1 p2 k3 even where the data does not support them (no model selection)."),
    depth_scale: float = typer.Option(0.001, "--depth-scale", help="Metres per depth unit of the rig (RealSense: 0.001)."),
    workers: int = typer.Option(0, "--workers", help="Detection threads (0: one per CPU core)."),
    detector: Optional[str] = typer.Option(None, "--detector", help="auto (classic, then SB where it fails; default for folders), sb-first, sb or classic (default for recordings: a frame it misses is one of many)."),
    no_plots: bool = typer.Option(False, "--no-plots", help="Skip the PNG plots of the report."),
) -> None:
    """Calibrate a camera rig (intrinsics, distortion, extrinsics) from checkerboard images."""
    # the calibration stage (OpenCV, scipy) is imported when the command runs, not when the
    # command table is built: every other command's start-up stays fast (tests/cli/test_startup.py)
    from directfusion.calib import CalibrateConfig, Calibrator, SolverConfig, load_board
    from directfusion.calib.detect import DetectionConfig
    from directfusion.calib.export import EXPORT_FORMATS, export_rig
    from directfusion.calib.recording import open_board_recording
    from directfusion.calib.report import write_report
    from directfusion.calib.selection import SelectionConfig
    from directfusion.calib.sources import collect_images, parse_camera_option

    for e in export:
        if e not in EXPORT_FORMATS:
            raise typer.BadParameter(f"unknown format {e!r}; choose from {', '.join(EXPORT_FORMATS)}", param_hint="--export")
    if backend not in ("directfusion", "mrcal"):
        raise typer.BadParameter("choose directfusion or mrcal", param_hint="--backend")
    if mode not in ("joint", "opencv"):
        raise typer.BadParameter("choose joint or opencv", param_hint="--mode")
    if recording is not None and camera:
        raise typer.BadParameter("give either --camera folders or --recording, not both", param_hint="--recording")
    if recording is None and not camera:
        raise typer.BadParameter("give at least one --camera NAME=FOLDER (the first is the reference) or --recording", param_hint="--camera")
    # every option's bounds before any work (the configs check them when made)
    with common.option_errors(depth_scale="--depth-scale", workers="--workers", detector="--detector", fix="--fix",
                              mode="--mode", backend="--backend", board="--board"):
        solver = SolverConfig(mode=mode, fix=tuple(fix), select_distortion=not all_terms)
        detector = detector or ("classic" if recording is not None else "auto")
        config = CalibrateConfig(board=board, depth_scale=depth_scale, backend=backend,
                                 detection=DetectionConfig(workers=workers, detector=detector), solver=solver)
    b = load_board(board)

    sources: dict[str, object] = {}
    inputs: list[Path] = []
    rec = None
    if recording is not None:
        if not recording.exists():
            raise InputError("recording not found", recording)
        inputs.append(recording)
        rec = open_board_recording(recording)  # a file that is no recording fails before any output exists
    else:
        for text in camera:
            name, src = parse_camera_option(text)
            if name in sources:
                raise InputError(f"--camera {name} given twice")
            sources[name] = src
            p = Path(src)
            inputs.append(p if not any(ch in src for ch in "*?[") else p.parent)

    arguments = {"board": board, "camera": list(camera), "recording": str(recording) if recording else None,
                 "views": views, "export": list(export), "backend": backend, "mode": mode, "fix": list(fix),
                 "all_distortion_terms": all_terms, "depth_scale": depth_scale, "workers": workers, "detector": detector}
    try:
        out_file = check_output_file(out, inputs=inputs)
        report_dir = report if report is not None else out_file.parent / f"{out_file.stem}_report"
        arguments["out"] = str(out_file)
        folder = OutputFolder.claim(report_dir, "calibrate", inputs=inputs, fingerprint=fingerprint_of(arguments))
        report_dir = folder.path
        with folder:
            try:
                if rec is not None:
                    with common.progress_bar("detecting the board in every frame", total=rec.total_frames) as bar:
                        result = Calibrator(config, b, progress=lambda stage, done, total: bar.advance()).run_recording(
                            rec, SelectionConfig(views=views))
                else:
                    images = collect_images(sources)  # type: ignore[arg-type]
                    with common.progress_bar("detecting corners", total=sum(len(v) for v in images.values())) as bar:
                        result = Calibrator(config, b, progress=lambda stage, done, total: bar.advance()).run_images(images)
            except KeyboardInterrupt:
                raise Interrupted(f"calibrate stopped before the end; nothing written ({out_file} and "
                                  f"{folder.display} unchanged); rerun the same command to start again") from None
            # The report, config and exports first, the rig file last: a failure on the way (disk full)
            # leaves any earlier rig.yaml untouched, and a rig.yaml always comes with its report.
            folder.begin()
            write_report(result, report_dir, plots=not no_plots)
            write_config(report_dir, "calibrate", config, arguments={**arguments, "report": str(report_dir)})
            folder.finish()
    finally:
        if rec is not None:
            rec.close()
    written = export_rig(result.rig, out_file, export) if export else []
    atomic_write_text(out_file, result.rig.to_yaml())

    for r in result.rejections:
        common.warn(f"rejected {r.camera} {r.key}: {r.reason}")
    for w in result.warnings:
        common.warn(w)
    rows = result.summary_rows()
    if result.recording:
        rows += recording_rows(result.recording)
    if result.cross_check:
        cc = result.cross_check
        rows.append(("mrcal RMS px (same detections)", cc.get("rms_px")))
        for n, c in cc["cameras"].items():
            d = c["diff_vs_ours"]
            rows.append((f"mrcal - ours {n}: fx fy cx cy", " ".join(f"{d[k]:+.2f}" for k in ("fx", "fy", "cx", "cy"))))
        for n, e in cc["extrinsics"].items():
            rows.append((f"mrcal - ours T_{result.reference}_{n}", f"{e['diff_translation_mm']:.3f} mm, {e['diff_rotation_deg']:.4f}°"))
    rows.append(("rig", str(out_file)))
    rows.append(("report", str(report_dir)))
    for p in written:
        rows.append(("export", str(p)))
    rows.append(("time s", round(result.timings.get("total_s", 0.0), 2)))
    common.print_summary("calibrate", rows)

"""``directfusion calibrate --board BOARD --camera left=DIR [--camera right=DIR ...] -o rig.yaml``.

Writes ``rig.yaml`` (CONVENTIONS.md schema, with per-camera RMS, views and standard deviations
and ``extrinsics_std``), a report folder (``report.json``, ``report.md``, plots and
``config.yaml``; default ``<rig stem>_report/`` beside the rig) and, on request, exports next to
``rig.yaml``. A camera source is a folder (pairing key = file stem) or a quoted glob such as
``'data/left*.jpg'`` (key = what the wildcards matched); ``--recording rec.bag`` takes the IR and
colour streams of a RealSense recording instead. The first camera is the reference.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from directfusion.cli import common
from directfusion.config import ConfigError
from directfusion.errors import InputError


def command(
    board: str = typer.Option(..., "--board", "-b", help="Board file in targets/, shipped board name, or COLSxROWS@SQUARE (inner corners, metres), e.g. 9x6@0.025."),
    camera: List[str] = typer.Option([], "--camera", "-c", help="NAME=FOLDER (or NAME='dir/glob*.png'); repeat per camera; the first is the reference (D415: left)."),
    recording: Optional[Path] = typer.Option(None, "--recording", help="A RealSense recording (.bag/.db3) with IR and colour streams, instead of --camera folders."),
    every: int = typer.Option(15, "--every", help="With --recording: use every N-th frameset."),
    out: Path = typer.Option(..., "--out", "-o", help="Rig file to write (rig.yaml)."),
    report: Optional[Path] = typer.Option(None, "--report", help="Report folder (default: <rig stem>_report beside the rig)."),
    export: List[str] = typer.Option([], "--export", "-e", help="Also write opencv | orbslam2 | mrcal files next to the rig (repeatable)."),
    backend: str = typer.Option("directfusion", "--backend", help="directfusion, or mrcal: also run mrcal-calibrate-cameras on the same detections and report both."),
    mode: str = typer.Option("joint", "--mode", help="joint (one solve of all cameras) or opencv (calibrateCamera per camera + stereoCalibrate with fixed intrinsics, for comparisons)."),
    fix: List[str] = typer.Option([], "--fix", help="Hold an intrinsic fixed (fx fy cx cy k1 k2 p1 p2 k3; distortion terms at 0); repeatable."),
    all_terms: bool = typer.Option(False, "--all-distortion-terms", help="Estimate k1 k2 p1 p2 k3 even where the data does not support them (no model selection)."),
    depth_scale: float = typer.Option(0.001, "--depth-scale", help="Metres per depth unit of the rig (RealSense: 0.001)."),
    workers: int = typer.Option(0, "--workers", help="Detection threads (0: one per CPU core)."),
    detector: str = typer.Option("auto", "--detector", help="auto (classic, then SB where it fails), sb-first, sb or classic."),
    no_plots: bool = typer.Option(False, "--no-plots", help="Skip the PNG plots of the report."),
) -> None:
    """Calibrate a camera rig (intrinsics, distortion, extrinsics) from checkerboard images."""
    from directfusion.calib import CalibrateConfig, Calibrator, load_board
    from directfusion.calib.detect import DetectionConfig
    from directfusion.calib.export import EXPORT_FORMATS, export_rig
    from directfusion.calib.pipeline import SolverConfig
    from directfusion.calib.report import write_report
    from directfusion.calib.sources import collect_images, parse_camera_option
    from directfusion.config import write_config
    from directfusion.io.atomic import check_output_file, prepare_output_dir

    for e in export:
        if e not in EXPORT_FORMATS:
            raise typer.BadParameter(f"unknown format {e!r}; choose from {', '.join(EXPORT_FORMATS)}", param_hint="--export")
    if backend not in ("directfusion", "mrcal"):
        raise typer.BadParameter("choose directfusion or mrcal", param_hint="--backend")
    if mode not in ("joint", "opencv"):
        raise typer.BadParameter("choose joint or opencv", param_hint="--mode")
    if every < 1:
        raise typer.BadParameter("must be at least 1", param_hint="--every")
    if recording is not None and camera:
        raise typer.BadParameter("give either --camera folders or --recording, not both", param_hint="--recording")
    if recording is None and not camera:
        raise typer.BadParameter("give at least one --camera NAME=FOLDER (the first is the reference) or --recording", param_hint="--camera")
    try:
        solver = SolverConfig(mode=mode, fix=tuple(fix), select_distortion=not all_terms)
        config = CalibrateConfig(board=board, depth_scale=depth_scale, backend=backend,
                                 detection=DetectionConfig(workers=workers, detector=detector), solver=solver)
    except ConfigError as e:
        raise typer.BadParameter(str(e)) from None
    b = load_board(board)

    sources: dict[str, object] = {}
    inputs: list[Path] = []
    tmp = None
    if recording is not None:
        from directfusion.calib.realsense import extract_calibration_images

        if not recording.exists():
            raise InputError("recording not found", recording)
        inputs.append(recording)
    else:
        for text in camera:
            name, src = parse_camera_option(text)
            if name in sources:
                raise InputError(f"--camera {name} given twice")
            sources[name] = src
            p = Path(src)
            inputs.append(p if not any(ch in src for ch in "*?[") else p.parent)

    out_file = check_output_file(out, inputs=inputs)
    report_dir = report if report is not None else out_file.parent / f"{out_file.stem}_report"
    report_dir = prepare_output_dir(report_dir, inputs=inputs)

    if recording is not None:
        import tempfile

        tmp = tempfile.TemporaryDirectory(prefix="directfusion-calib-")
        sources = extract_calibration_images(recording, Path(tmp.name), every=every)

    try:
        images = collect_images(sources)  # type: ignore[arg-type]
        with common.progress_bar("detecting corners", total=sum(len(v) for v in images.values())) as bar:
            result = Calibrator(config, b, progress=lambda stage, done, total: bar.advance()).run_images(images)
        # The report, config and exports first, the rig file last: a failure on the way (disk full)
        # leaves any earlier rig.yaml untouched, and a rig.yaml always comes with its report.
        write_report(result, report_dir, plots=not no_plots)
        write_config(report_dir, "calibrate", config, arguments={
            "board": board, "camera": list(camera), "recording": str(recording) if recording else None, "every": every,
            "out": str(out_file), "report": str(report_dir), "export": list(export), "backend": backend, "mode": mode,
            "fix": list(fix), "all_distortion_terms": all_terms, "depth_scale": depth_scale, "workers": workers, "detector": detector,
        })
        written = export_rig(result.rig, out_file, export) if export else []
        result.rig.save(out_file)
    finally:
        if tmp is not None:
            tmp.cleanup()

    for r in result.rejections:
        common.warn(f"rejected {r.camera} {r.key}: {r.reason}")
    for w in result.warnings:
        common.warn(w)
    rows = result.summary_rows()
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

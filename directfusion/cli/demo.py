"""``directfusion demo [-o DIR]``: the whole chain on synthetic data with exact ground truth."""

from __future__ import annotations

from pathlib import Path
import typer

from directfusion.cli import common


def command(
    out: Path = typer.Option(Path("directfusion-demo"), "--out", "-o", help="Folder for the demo's files (boards, rig, captures, map).", readable=False),
    frames: int = typer.Option(150, "--frames", "-n", min=10, help="Frames of the synthetic room capture (30 fps)."),
    noise: bool = typer.Option(True, "--noise/--no-noise", help="Sensor-like depth noise on the room capture."),
    seed: int = typer.Option(0, "--seed", help="Seed of the synthetic scene and board poses."),
    workers: int = typer.Option(0, "--workers", "-j", min=0, help="Align worker processes (0: one per core)."),
) -> None:
    # the whole chain (torch, scipy, OpenCV) is imported when the command runs, not at CLI start-up
    from directfusion.demo import Demo, DemoConfig

    with common.option_errors(frames="--frames", seed="--seed", workers="--workers"):  # before any work
        cfg = DemoConfig(frames=frames, noise=noise, seed=seed, workers=workers)
    with common.StageProgress() as bars:
        results = Demo(out, cfg, progress=bars.update).run()
    rows = []
    for r in results:
        first = True
        for k, v in r.figures:
            rows.append((r.name if first else "", f"{r.seconds:.1f} s" if first else "", k, v))
            first = False
    common.print_summary("directfusion demo: synthetic D415, exact ground truth", rows, ("stage", "time", "figure", "value"))
    total = sum(r.seconds for r in results)
    common.out.print(f"total {total:.1f} s; files in {out}")
    cmds = [r.command for r in results if r.command]
    if cmds:
        common.out.print("rerun a stage by hand:")
        for c in cmds:
            common.out.print(f"  {c}", highlight=False)

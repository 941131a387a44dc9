"""``directfusion evaluate EST --gt GT``: ATE and RPE of a trajectory against a ground truth, as evo does."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from directfusion.cli import common
from directfusion.config import to_plain
from directfusion.evaluation import EvaluationConfig, Evaluator, plot_format, render_plot
from directfusion.errors import OutputError
from directfusion.io.atomic import atomic_write_bytes, atomic_write_text, check_output_file
from directfusion.io.trajectory import read_tum


def command(
    est: Path = typer.Argument(..., help="Estimated trajectory, TUM format (timestamp tx ty tz qx qy qz qw).", readable=False),
    gt: Path = typer.Option(..., "--gt", help="Ground-truth trajectory, TUM format.", readable=False),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Write a top view of both trajectories (PNG/PDF/SVG).", readable=False),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the figures as JSON.", readable=False),
    sim3: bool = typer.Option(False, "--sim3", help="Align with scale (Sim(3)), e.g. for monocular estimates."),
    max_diff: float = typer.Option(0.02, "--max-diff", help="Largest timestamp difference of associated poses (s)."),
    delta: int = typer.Option(1, "--delta", help="RPE pose-pair distance in frames."),
) -> None:
    config = EvaluationConfig(max_diff=max_diff, sim3=sim3, delta=delta)
    evaluator = Evaluator(config)
    inputs = [est, gt]
    outputs = [p for p in (plot, json_out) if p is not None]
    for out in outputs:
        check_output_file(out, inputs=inputs)
    if plot is not None and json_out is not None and plot.expanduser().resolve() == json_out.expanduser().resolve():
        raise OutputError("--plot and --json name the same file", plot)
    fmt = plot_format(plot) if plot is not None else None
    est_traj = read_tum(est)
    gt_traj = read_tum(gt)
    with common.about(est):  # an alignment that fails is about the estimate
        result = evaluator.run(est_traj, gt_traj, est_name=str(est), gt_name=str(gt))
    # everything is computed before the first file is written: an error leaves nothing behind
    image = render_plot(result, fmt, title=f"{est.name} vs {gt.name}") if plot is not None else None
    if json_out is not None:
        doc = {"estimate": str(est), "groundtruth": str(gt), "config": to_plain(config), **result.figures()}
        atomic_write_text(json_out, json.dumps(doc, indent=2) + "\n")
    if plot is not None:
        atomic_write_bytes(plot, image)
    ate, rt, rr = result.ate, result.rpe_translation, result.rpe_rotation
    rows = [
        ("matched poses", f"{result.matched} of {result.est_poses} (max diff {max_diff:g} s)"),
        ("alignment", ("Sim(3)" if sim3 else "SE(3)") + (f", scale {result.scale:.6g}" if sim3 else "")),
        ("ATE RMSE (m)", ate["rmse"]),
        ("ATE mean / median / max (m)", f"{_num(ate['mean'])} / {_num(ate['median'])} / {_num(ate['max'])}"),
        (f"RPE translation RMSE (m, delta {delta})", rt["rmse"]),
        (f"RPE rotation RMSE (deg, delta {delta})", rr["rmse"]),
        ("RPE pose pairs", result.rpe_pairs),
    ]
    rows += [(f"written: {p}", "") for p in outputs]
    common.print_summary(f"evaluate: {est}", [(k, _num(v) if isinstance(v, float) else v) for k, v in rows])


def _num(v: float) -> str:
    """Micrometres for ordinary figures; an exponent for huge ones (a table cell, not 300 digits)."""
    return f"{v:.6f}" if abs(v) < 1e9 else f"{v:.6e}"


__all__ = ["command"]

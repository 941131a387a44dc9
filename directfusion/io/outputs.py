"""The one place where ``track``, ``fuse`` and ``reconstruct`` write their output files.

:func:`write_outputs` writes whatever a run has, each file atomically, in a fixed order:
``keyframes.tum``, ``map.ply``, ``preview.png``, ``overview.png``, ``stats.json`` and, last, ``trajectory.tum``:
its presence marks a complete run (CONVENTIONS.md). A run that failed late writes what it has
with ``complete=False``: the trajectory so far goes to ``trajectory.partial.tum`` instead, and
``stats.json`` says ``"complete": false`` and why in its summary.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from directfusion.io.images import write_color
from directfusion.io.ply import write_surfel_ply
from directfusion.io.stats import write_stats
from directfusion.io.trajectory import Trajectory, write_tum

__all__ = ["OUTPUT_NAMES", "write_outputs"]

OUTPUT_NAMES = {"trajectory": "trajectory.tum", "keyframes": "keyframes.tum", "map": "map.ply",
                "preview": "preview.png", "overview": "overview.png", "stats": "stats.json", "partial": "trajectory.partial.tum"}


def write_outputs(out_dir: str | Path, *, summary: Mapping[str, Any], frames: Sequence[Mapping[str, Any]],
                  sections: Mapping[str, Any] | None = None, trajectory: Trajectory | None = None,
                  keyframes: Trajectory | None = None, cloud=None, preview: np.ndarray | None = None,
                  overview: np.ndarray | None = None, header: str = "", map_comment: str = "", complete: bool = True) -> dict[str, Path]:
    """Write a run's outputs into ``out_dir`` (module docstring); returns the paths by name.

    ``cloud``: a surfel cloud for ``map.ply`` (:func:`~directfusion.io.ply.write_surfel_ply`);
    ``preview``, ``overview``: ``(H, W, 3)`` uint8 RGB images; ``header``: the comment of the TUM files.
    """
    out = Path(out_dir)
    paths: dict[str, Path] = {}
    if keyframes is not None:
        write_tum(out / OUTPUT_NAMES["keyframes"], keyframes, header + "\nkeyframes only")
        paths["keyframes"] = out / OUTPUT_NAMES["keyframes"]
    if cloud is not None:
        write_surfel_ply(out / OUTPUT_NAMES["map"], cloud, comment=map_comment)
        paths["map"] = out / OUTPUT_NAMES["map"]
    for name, image in (("preview", preview), ("overview", overview)):
        if image is not None:
            write_color(out / OUTPUT_NAMES[name], image)
            paths[name] = out / OUTPUT_NAMES[name]
    summ = dict(summary)
    if not complete:
        summ["complete"] = False
    paths["stats"] = write_stats(out / OUTPUT_NAMES["stats"], summ, frames, sections)
    if trajectory is not None:
        name = "trajectory" if complete else "partial"
        note = "" if complete else "\nINCOMPLETE: the run failed before its end (stats.json says why)"
        write_tum(out / OUTPUT_NAMES[name], trajectory, header + note)  # last: marks a complete run
        paths[name] = out / OUTPUT_NAMES[name]
    return paths

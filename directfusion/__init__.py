"""directfusion: calibrated RGB-D rigs, aligned frames and dense surfel maps on a CPU.

The stages form a chain of plain files (see CONVENTIONS.md):

``calibrate`` (checkerboards -> rig.yaml) -> ``align`` (capture -> registered capture folder)
-> ``track`` / ``fuse`` / ``reconstruct`` (capture -> trajectory.tum + map.ply).
"""

__version__ = "0.1.0"

from directfusion.errors import DirectFusionError  # noqa: E402

__all__ = ["DirectFusionError", "__version__"]

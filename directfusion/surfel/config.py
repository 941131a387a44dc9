"""Typed configuration of surfel fusion (``FusionConfig``), written to ``config.yaml`` by ``fuse``."""

from __future__ import annotations

import math
from dataclasses import dataclass

from directfusion.config import ConfigError

__all__ = ["FusionConfig"]


@dataclass
class FusionConfig:
    """Parameters of :class:`directfusion.surfel.SurfelMap` (defaults follow ElasticFusion / Keller et al.).

    Measurement
        ``min_depth``/``max_depth`` (m) bound the depth used. ``stride`` fuses every stride-th pixel in
        both directions, with the phase alternating from frame to frame as ElasticFusion does (stride 2:
        a quarter of the pixels per frame, all of them every two frames). ``normal_window`` is the box
        filter (pixels, odd) applied to depth before central differences; ``edge_jump`` is the relative
        depth jump in a 3x3 window above which a pixel is an edge (not fused). ``min_normal_z`` drops
        grazing measurements (``|n . ray|`` below it). ``confidence_sigma`` is Keller's sigma in
        ``exp(-gamma^2 / 2 sigma^2)``, gamma the distance from the image centre over the half diagonal.
        ``radius_max_factor`` clamps eq. 18: ``r <= factor * sqrt(2) d / f``.

    Association
        A surfel matches the measurement of the pixel cell it projects into when its depth is within
        ``gate_min + gate_sigmas * sigma(z)`` (``sigma(z) = noise_sigma0 + noise_sigma2 (z - noise_z0)^2``,
        the Kinect/RealSense axial noise model) and its normal within ``max_normal_angle_deg``. Among
        matches the most confident surfel wins. A measurement updates position, normal, colour and
        radius only when its radius is below ``radius_update_ratio`` times the surfel's (a farther view
        does not blur a close one); the confidence always grows. ``coverage`` (cells) suppresses new
        surfels next to a matched cell of consistent depth. With ``merge_duplicates``, an unstable
        surfel that passes its cell's gates but loses to a more confident one is a duplicate of the
        winner (it would not be updated again and only time out): it is merged into it (removed),
        as ElasticFusion's clean-up merges redundant surfels. This keeps the live map near one
        surfel per cell of the surface (fewer candidates to project every frame).

    Map maintenance
        Surfels with confidence >= ``stable_confidence`` are stable. An unstable surfel not updated for
        ``unstable_timeout`` frames is removed; so is an unstable surfel that a measurement sees through
        (free-space violation: in front of the measured surface by more than the gate); a stable one
        loses that measurement's confidence instead. Surfels live in blocks of ``block_size`` rows,
        each block in one cubic chunk of side ``morton_cell * 2**chunk_levels`` (0.4 m), sorted in
        Morton order, with bounding boxes tested against the view frustum; a block less than
        ``compact_below`` full is emptied into its chunk's open block and recycled; ``sweep_blocks``
        blocks are checked per frame outside the view, so maintenance cost per frame is bounded.

    ``threads``: 2 measures a frame in a worker thread while the map's visible surfels are found
    and projected (1: all in the caller's thread). ``keep_freed_memory``: raise glibc's malloc
    thresholds once per process so that per-frame buffers are reused rather than page-faulted
    back in every frame (see :mod:`directfusion.surfel.alloc`; process-wide, Linux only).
    """

    min_depth: float = 0.2
    max_depth: float = 4.0
    stride: int = 2
    normal_window: int = 5
    edge_jump: float = 0.05
    min_normal_z: float = 0.2
    confidence_sigma: float = 0.6
    radius_max_factor: float = 2.0
    noise_sigma0: float = 0.0012
    noise_sigma2: float = 0.0019
    noise_z0: float = 0.4
    gate_min: float = 0.01
    gate_sigmas: float = 3.0
    max_normal_angle_deg: float = 45.0
    radius_update_ratio: float = 1.5
    coverage: int = 1
    merge_duplicates: bool = True
    stable_confidence: float = 6.0
    unstable_timeout: int = 20
    violation_min_normal_z: float = 0.5
    block_size: int = 512
    initial_blocks: int = 256
    compact_below: float = 0.25
    sweep_blocks: int = 8
    morton_cell: float = 0.05
    chunk_levels: int = 3
    threads: int = 2
    keep_freed_memory: bool = True
    interpolate_poses: bool = True
    pose_max_diff: float = 0.02

    def __post_init__(self) -> None:
        def positive(name: str, v: float) -> None:
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"fusion.{name}: must be a positive number, got {v!r}")

        for name in ("max_depth", "confidence_sigma", "radius_max_factor", "gate_sigmas", "stable_confidence",
                     "radius_update_ratio", "morton_cell", "pose_max_diff"):
            positive(name, getattr(self, name))
        for name in ("min_depth", "noise_sigma0", "noise_sigma2", "noise_z0", "gate_min", "edge_jump",
                     "min_normal_z", "violation_min_normal_z", "compact_below"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"fusion.{name}: must be a number >= 0, got {v!r}")
        if self.min_depth >= self.max_depth:
            raise ConfigError(f"fusion: min_depth {self.min_depth} must be below max_depth {self.max_depth}")
        for name in ("stride", "normal_window", "block_size", "initial_blocks", "unstable_timeout", "threads"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"fusion.{name}: must be an integer >= 1, got {v!r}")
        for name in ("coverage", "sweep_blocks", "chunk_levels"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ConfigError(f"fusion.{name}: must be an integer >= 0, got {v!r}")
        if self.normal_window % 2 == 0:
            raise ConfigError(f"fusion.normal_window: must be odd, got {self.normal_window}")
        if not 0 < self.max_normal_angle_deg <= 180:
            raise ConfigError(f"fusion.max_normal_angle_deg: must be in (0, 180], got {self.max_normal_angle_deg}")
        if self.min_normal_z >= 1 or self.violation_min_normal_z > 1 or self.compact_below >= 1:
            raise ConfigError("fusion: min_normal_z and compact_below must be below 1, violation_min_normal_z at most 1")

    def noise_sigma(self, z):
        """Axial depth noise ``sigma(z)`` in metres (``z`` array or float, metres)."""
        return self.noise_sigma0 + self.noise_sigma2 * (z - self.noise_z0) ** 2

    def depth_gate(self, z):
        """Association / free-space gate in metres at measured depth ``z``."""
        return self.gate_min + self.gate_sigmas * self.noise_sigma(z)

"""Typed configuration of surfel fusion (``FusionConfig`` and its sub-configs), written to ``config.yaml`` by ``fuse``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from directfusion.config import ConfigError, option, validate, validated

__all__ = ["FusionConfig", "AxialNoise", "SurfelStorage"]


@dataclass
@validated
class AxialNoise:
    """The depth sensor's axial noise, ``sigma(z) = sigma0 + sigma2 (z - z0)^2`` metres at depth ``z``
    (the quadratic Kinect / RealSense model of Khoshelham and Nguyen et al.; defaults of a D415 at
    its working range). It is one model of the sensor, so the association gate and the free-space
    test both scale with it."""

    sigma0: float = option(0.0012, ge=0)
    sigma2: float = option(0.0019, ge=0)
    z0: float = option(0.4, ge=0)

    def sigma(self, z):
        """Axial depth noise ``sigma(z)`` in metres (``z`` array or float, metres)."""
        return self.sigma0 + self.sigma2 * (z - self.z0) ** 2


@dataclass
@validated
class SurfelStorage:
    """How the map stores its surfels (:class:`~directfusion.surfel.store.SurfelStore`) and bounds
    its upkeep per frame; none of it changes which surfels the map holds.

    Surfels live in blocks of ``block_size`` rows (``initial_blocks`` allocated up front), each
    block in one cubic chunk of side ``morton_cell * 2**chunk_levels`` (0.4 m), sorted in Morton
    order, with bounding boxes tested against the view frustum; a block less than ``compact_below``
    full is emptied into its chunk's open block and recycled; ``sweep_blocks`` blocks are checked
    per frame outside the view, so maintenance cost per frame is bounded.
    """

    block_size: int = option(512, ge=1)
    initial_blocks: int = option(256, ge=1)
    compact_below: float = option(0.25, ge=0, lt=1)
    sweep_blocks: int = option(8, ge=0)
    morton_cell: float = option(0.05, gt=0)
    chunk_levels: int = option(3, ge=0)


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
        ``gate_min + gate_sigmas * sigma(z)`` (``sigma(z)`` the sensor's axial noise, ``depth_noise``:
        :class:`AxialNoise`) and its normal within ``max_normal_angle_deg``. Among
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
        loses that measurement's confidence instead. ``storage``: how the surfels are stored and
        how much upkeep a frame does (:class:`SurfelStorage`).

    ``threads``: 2 measures a frame in a worker thread while the map's visible surfels are found
    and projected (1: all in the caller's thread). ``keep_freed_memory``: raise glibc's malloc
    thresholds once per process so that per-frame buffers are reused rather than page-faulted
    back in every frame (see :mod:`directfusion.surfel.alloc`; process-wide, Linux only).
    """

    min_depth: float = option(0.2, ge=0)
    max_depth: float = option(4.0, gt=0)
    stride: int = option(2, ge=1)
    normal_window: int = option(5, ge=1, odd=True)
    edge_jump: float = option(0.05, ge=0)
    min_normal_z: float = option(0.2, ge=0, lt=1)
    confidence_sigma: float = option(0.6, gt=0)
    radius_max_factor: float = option(2.0, gt=0)
    depth_noise: AxialNoise = field(default_factory=AxialNoise)
    gate_min: float = option(0.01, ge=0)
    gate_sigmas: float = option(3.0, gt=0)
    max_normal_angle_deg: float = option(45.0, gt=0, le=180)
    radius_update_ratio: float = option(1.5, gt=0)
    coverage: int = option(1, ge=0)
    merge_duplicates: bool = True
    stable_confidence: float = option(6.0, gt=0)
    unstable_timeout: int = option(20, ge=1)
    violation_min_normal_z: float = option(0.5, ge=0, le=1)
    storage: SurfelStorage = field(default_factory=SurfelStorage)
    threads: int = option(2, ge=1)
    keep_freed_memory: bool = True
    interpolate_poses: bool = True
    pose_max_diff: float = option(0.02, gt=0)

    #: options of earlier config.yaml files that live in a sub-config now (read there, with a warning)
    MOVED_KEYS: ClassVar[dict[str, str]] = {
        "noise_sigma0": "depth_noise.sigma0", "noise_sigma2": "depth_noise.sigma2", "noise_z0": "depth_noise.z0",
        **{k: f"storage.{k}" for k in ("block_size", "initial_blocks", "compact_below", "sweep_blocks",
                                      "morton_cell", "chunk_levels")},
    }

    def __post_init__(self) -> None:
        validate(self)
        if self.min_depth >= self.max_depth:
            raise ConfigError(f"min_depth {self.min_depth} must be below max_depth {self.max_depth}")

"""Per-frame depth-to-colour registration: one entry point for both methods.

``DepthRegistrar(rig, config)`` is built once per rig (it precomputes the W matrix tables or
librealsense's corner maps and allocates its buffers); calling it registers one depth image::

    reg = DepthRegistrar(rig)                 # method "w-matrix" (the paper's), or "exact"
    depth_on_color = reg(frame.depth)         # (H_c, W_c) uint16, same depth scale, 0 = no data

``register_depth(depth, rig, method)`` does the same with a per-rig cache, for callers (tracker,
reconstruct) that register unaligned captures on the fly.
"""

from __future__ import annotations

import logging
import threading
import weakref
from dataclasses import dataclass
from typing import Any

import numpy as np

from directfusion.align.exact import ExactAligner, RsExtrinsics
from directfusion.align.wmatrix import SPLATS, WMatrixAligner
from directfusion.config import option, validated
from directfusion.errors import DirectFusionError
from directfusion.rig import Rig

__all__ = ["METHODS", "AlignError", "RegisterConfig", "DepthRegistrar", "register_depth", "check_rig"]

log = logging.getLogger(__name__)

METHODS = ("w-matrix", "exact")


class AlignError(DirectFusionError):
    """Registration is impossible with the rig or images given."""


@dataclass
@validated
class RegisterConfig:
    """How depth is registered to the colour camera.

    method: ``w-matrix`` (the paper's W^-1 product, default) or ``exact`` (bit-identical to rs.align).
    splat: w-matrix only: ``point`` (each depth pixel to its nearest RGB pixel), ``footprint``
        (the RGB pixels whose centres its projected footprint covers) or ``auto`` (footprint when
        the colour grid is finer than the depth grid, see :func:`~directfusion.align.wmatrix.auto_splat`).
    exact_z: w-matrix only: divide by W^-1's third row (exact projection) and carry the depth in
        the RGB frame instead of the paper's d_RGB ≈ d_d.
    threads: threads splitting one frame's element-wise work (0: the default, 1, see
        :func:`~directfusion.align.parallel.default_threads`; batch workers always use 1, they are
        one process per core already).
        Results do not depend on it.
    """

    method: str = option("w-matrix", choices=METHODS)
    splat: str = option("auto", choices=SPLATS)
    exact_z: bool = False
    threads: int = option(0, ge=0)  # threads splitting one frame's element-wise work (0: automatic, 1 or 2)


def check_rig(rig: Rig, source: str | None = None) -> None:
    """Raise :class:`AlignError` unless ``rig`` has a colour camera distinct from its depth camera."""
    if rig.registered:
        raise AlignError(
            f"rig has no colour camera apart from its depth camera ({rig.depth_camera!r}): the depth is already "
            "on the colour grid, nothing to align (give a rig whose color_camera is the RGB camera)", source)


class DepthRegistrar:
    """Registers depth images of ``rig.depth_camera`` onto the pixel grid of ``rig.color_camera``.

    ``exact`` uses ``rig.T_color_depth`` as librealsense's float32 ``depth_to_color`` extrinsic:
    bit-identical to ``rs.align`` when the rig keeps the device's values (a RealSense capture's
    factory rig, or that rig saved to a file; see CONVENTIONS.md, "Alignment").

    Not thread-safe (buffers are reused between calls); make one per thread or process.
    """

    def __init__(self, rig: Rig, config: RegisterConfig | None = None, **overrides: Any):
        cfg = config or RegisterConfig()
        if overrides:
            cfg = RegisterConfig(**{**cfg.__dict__, **overrides})
        check_rig(rig)
        self.rig = rig
        self.config = cfg
        self.method = cfg.method
        depth, color = rig.depth, rig.color
        self.depth_shape = depth.shape
        self.color_shape = color.shape
        if cfg.method == "exact":
            self._impl = ExactAligner(depth, color, RsExtrinsics.from_T(rig.T_color_depth), rig.depth_scale,
                                      threads=cfg.threads or None)
        else:
            self._impl = WMatrixAligner(depth, color, rig.T_color_depth, rig.depth_scale,
                                        exact_z=cfg.exact_z, splat=cfg.splat, threads=cfg.threads or None)

    @property
    def splat(self) -> str | None:
        """The w-matrix splat in use (``auto`` resolved), None for exact."""
        return getattr(self._impl, "splat", None)

    @property
    def W(self) -> np.ndarray | None:
        """The paper's W (eq. 13) for w-matrix, None for exact."""
        return getattr(self._impl, "W", None)

    @property
    def W_inv(self) -> np.ndarray | None:
        return getattr(self._impl, "W_inv", None)

    def __call__(self, depth: np.ndarray, source: str | None = None) -> np.ndarray:
        """``(H_d, W_d)`` or ``(B, H_d, W_d)`` uint16 depth -> same on the colour grid ``(H_c, W_c)``."""
        depth = np.asarray(depth)
        if depth.dtype != np.uint16:
            raise AlignError(f"depth must be uint16 raw units, got {depth.dtype}", source)
        if depth.ndim == 3:
            return np.stack([self(d, source) for d in depth])
        if depth.ndim != 2:
            raise AlignError(f"depth must be (H, W) or (B, H, W), got shape {depth.shape}", source)
        if depth.shape != self.depth_shape:
            raise AlignError(
                f"depth image is {depth.shape[1]}x{depth.shape[0]} but the rig's depth camera "
                f"{self.rig.depth_camera!r} is {self.depth_shape[1]}x{self.depth_shape[0]}", source)
        return self._impl(depth)


_cache: "weakref.WeakKeyDictionary[Rig, dict]" = weakref.WeakKeyDictionary()
_cache_lock = threading.Lock()


def register_depth(depth: np.ndarray, rig: Rig, method: str = "w-matrix", **options: Any) -> np.ndarray:
    """Register ``depth`` (uint16, rig's depth grid) to the rig's colour grid with ``method``.

    The :class:`DepthRegistrar` is cached per (rig object, thread, options), so calling this per
    frame costs only the per-frame work.
    """
    cfg = RegisterConfig(method=method, **options)
    key = (threading.get_ident(), cfg.method, cfg.splat, cfg.exact_z, cfg.threads)
    with _cache_lock:
        per_rig = _cache.setdefault(rig, {})
        reg = per_rig.get(key)
    if reg is None:
        reg = DepthRegistrar(rig, cfg)
        with _cache_lock:
            per_rig[key] = reg
    return reg(depth)

"""The per-frame path both fast aligners share (:class:`~directfusion.align.exact.ExactAligner`,
:class:`~directfusion.align.wmatrix.WMatrixAligner`).

A frame's smallest valid depth picks a *plan* (its crop of the colour grid and its tables, built
once per depth bucket, :func:`~directfusion.align.crop.depth_bucket`); frames without depth, or
whose depth maps outside the colour image, give an all-zero image; a plan that cannot take the fast
path (and ``fast=False``) hands the frame to the aligner's slow path.
"""

from __future__ import annotations

import numpy as np

from directfusion.align.crop import depth_bucket
from directfusion.align.raster import EMPTY_KEY, decode_keys, encode_values

__all__ = ["PlannedAligner"]


class PlannedAligner:
    """Mixin: :meth:`plan` and :meth:`register`. The aligner provides ``depth`` / ``color``
    (:class:`~directfusion.camera.Intrinsics`), ``fast``, ``_plans`` (a ``PlanCache``),
    ``_keys_full`` (the key buffer), ``_build_plan(z_lo)``, ``_fast(plan, keys)`` and
    ``_slow(depth, flat)``."""

    def plan(self, z_min: int):
        """The plan for frames whose smallest valid depth is ``z_min`` (cached per bucket)."""
        b, z_lo = depth_bucket(z_min)
        return self._plans.get(b, lambda: self._build_plan(z_lo))

    def register(self, depth: np.ndarray) -> np.ndarray:
        """Register one ``(H_d, W_d)`` uint16 depth image -> ``(H_c, W_c)`` uint16 on the colour grid."""
        if depth.shape != self.depth.shape or depth.dtype != np.uint16:
            raise ValueError(f"depth must be {self.depth.width}x{self.depth.height} uint16, got {depth.shape} {depth.dtype}")
        d = np.ascontiguousarray(depth).reshape(-1)
        if not self.fast:
            return self._slow(depth, d)
        keys_full = encode_values(d, out=self._keys_full)
        kmin = int(keys_full.min())
        if kmin == int(EMPTY_KEY):  # no valid depth at all
            return np.zeros(self.color.shape, np.uint16)
        plan = self.plan(int(decode_keys(np.array([kmin], np.int16))[0]))
        if plan.crop is None:  # the depth maps outside the colour image
            return np.zeros(self.color.shape, np.uint16)
        if not plan.fast:
            return self._slow(depth, d)
        return self._fast(plan, keys_full)

    __call__ = register

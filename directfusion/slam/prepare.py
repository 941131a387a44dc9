"""Per-frame preparation for tracking: intensity, undistortion, pyramid, metric depth.

Equivalent to :class:`directfusion.preprocess.Undistorter` followed by a grey conversion, but in
the cheaper order (grey first, then one single-channel float remap; depth by nearest neighbour
through the same maps rounded), which matters at a 5 ms per-frame budget: about 0.5 ms for a
640x480 frame on two cores, pyramid included.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from directfusion.camera import Intrinsics
from directfusion.errors import TrackingError
from directfusion.slam.pyramid import ImagePyramid, pyramid_intrinsics

__all__ = ["PreparedFrame", "FramePreparer"]


@dataclass
class PreparedFrame:
    """A frame ready for the tracker: its pyramid and the share of pixels with valid depth."""

    pyramid: ImagePyramid
    depth_valid_share: float

    def gray8(self) -> np.ndarray:
        """The undistorted level-0 intensities as ``(H, W)`` uint8 (for ORB features)."""
        return cv2.convertScaleAbs(self.pyramid.gray[0], alpha=255.0)

class FramePreparer:
    """Turns raw frames of one (registered) camera into :class:`PreparedFrame` objects.

    Args:
        intrinsics: the colour camera as recorded (distortion included); depth must lie on the
            same pixel grid (a registered capture).
        levels: pyramid levels.
        method: pyramid implementation (see :mod:`directfusion.slam.pyramid`).
        min_depth, max_depth: depths outside this range (metres) are treated as invalid.
    """

    def __init__(self, intrinsics: Intrinsics, levels: int, method: str = "opencv", min_depth: float = 0.1, max_depth: float = 10.0):
        self.source = intrinsics
        self.intrinsics = intrinsics.pinhole()
        self.levels = pyramid_intrinsics(self.intrinsics, levels)
        self.method = method
        self.min_depth, self.max_depth = float(min_depth), float(max_depth)
        self.identity = intrinsics.distortion.is_identity
        self._luts: dict[float, np.ndarray] = {}
        if not self.identity:
            self._mx, self._my = intrinsics.undistort_maps()
            self._nx = np.rint(self._mx).astype(np.float32)
            self._ny = np.rint(self._my).astype(np.float32)

    def gray(self, color: np.ndarray) -> np.ndarray:
        """``(H, W, 3)`` uint8 RGB (or ``(H, W)`` grey) -> undistorted ``(H, W)`` float32 in [0, 1]."""
        if color.ndim == 3:
            if color.shape[2] != 3:
                raise TrackingError(f"expected an RGB image, got {color.shape[2]} channels")
            g8 = cv2.cvtColor(color, cv2.COLOR_RGB2GRAY)
        elif color.ndim == 2:
            g8 = color
        else:
            raise TrackingError(f"expected an (H, W, 3) colour image, got shape {color.shape}")
        if g8.dtype == np.uint8:
            g = g8.astype(np.float32) * np.float32(1 / 255.0)
        else:
            g = g8.astype(np.float32)
        if not self.identity:
            g = cv2.remap(g, self._mx, self._my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return g

    def depth(self, depth: np.ndarray, depth_scale: float) -> np.ndarray:
        """Raw depth (units of ``depth_scale``) -> undistorted float32 metres, **NaN = invalid**.

        Zero and out-of-range depths become NaN, so that bilinear samples, area averages and
        comparisons touching a hole are invalid without a separate mask. uint16 depth goes
        through a 65536-entry lookup table (one gather, cheaper than scaling and masking).
        """
        d = depth
        if not self.identity:
            d = cv2.remap(d, self._nx, self._ny, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        if d.dtype == np.uint16:
            lut = self._luts.get(depth_scale)
            if lut is None:
                lut = np.arange(65536, dtype=np.float64) * depth_scale
                lut[(lut < self.min_depth) | (lut > self.max_depth)] = np.nan
                lut = self._luts.setdefault(depth_scale, lut.astype(np.float32))
            return np.take(lut, d)
        z = d.astype(np.float32) * np.float32(depth_scale)
        with np.errstate(invalid="ignore"):
            z[~((z >= self.min_depth) & (z <= self.max_depth))] = np.nan
        return z

    def __call__(self, color: np.ndarray, depth: np.ndarray, depth_scale: float) -> PreparedFrame:
        k = self.intrinsics
        if color.shape[:2] != k.shape:
            raise TrackingError(f"colour image is {color.shape[1]}x{color.shape[0]}, camera is {k.width}x{k.height}")
        if depth.shape[:2] != k.shape:
            raise TrackingError(
                f"depth image is {depth.shape[1]}x{depth.shape[0]}, colour camera is {k.width}x{k.height}; "
                "is the capture registered? run `directfusion align` first"
            )
        g = self.gray(color)
        z = self.depth(depth, depth_scale)
        pyr = ImagePyramid.build(g, z, self.levels, self.method)
        valid = z.size - int(np.count_nonzero(np.isnan(z))) if depth.dtype != np.uint16 else cv2.countNonZero(
            cv2.inRange(z, self.min_depth, self.max_depth))
        return PreparedFrame(pyr, float(valid) / z.size)

"""Per-frame preprocessing shared by tracking and fusion: undistortion to a pinhole camera.

TUM fr1/fr2 images (and some RealSense colour streams) are distorted. Tracking and fusion work on
pinhole images, so each frame is resampled once: colour bilinearly, depth with nearest-neighbour
(interpolating depth across an edge would invent surfaces). The maps are built once per rig.
"""

from __future__ import annotations

import cv2
import numpy as np

from directfusion.camera import Intrinsics
from directfusion.rig import Rig

__all__ = ["Undistorter"]


class Undistorter:
    """Resamples a registered capture's frames into the pinhole version of its colour camera.

    ``intrinsics`` is the pinhole camera of the outputs. Frames whose camera has no distortion
    pass through unchanged (no copy).
    """

    def __init__(self, rig: Rig):
        rig.require_registered()
        cam = rig.color
        self.source: Intrinsics = cam
        self.intrinsics: Intrinsics = cam.pinhole()
        self.identity = cam.distortion.is_identity
        self._grid_maps: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}  # (stride, phase) -> maps
        if not self.identity:
            mx, my = cam.undistort_maps()
            self._m1, self._m2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
            # nearest-neighbour maps for depth: round the float maps
            self._nx = np.rint(mx).astype(np.float32)
            self._ny = np.rint(my).astype(np.float32)
            self._n1, self._n2 = cv2.convertMaps(self._nx, self._ny, cv2.CV_16SC2, nninterpolation=True)

    def color(self, rgb: np.ndarray) -> np.ndarray:
        """``(H, W, 3)`` uint8 -> undistorted ``(H, W, 3)`` uint8 (bilinear)."""
        if self.identity:
            return rgb
        return cv2.remap(rgb, self._m1, self._m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def color_at_grid(self, rgb: np.ndarray, stride: int, phase: int) -> np.ndarray:
        """The undistorted colour at pixels ``(phase + stride j, phase + stride i)`` only,
        ``(H // stride, W // stride, 3)`` uint8: the same values as :meth:`color` there (the same
        interpolation maps, subsampled), for fusion, which samples colour on that grid only."""
        H, W = self.intrinsics.shape
        rows, cols = slice(phase, phase + stride * (H // stride), stride), slice(phase, phase + stride * (W // stride), stride)
        if self.identity:
            return np.ascontiguousarray(rgb[rows, cols])
        key = (int(stride), int(phase))
        maps = self._grid_maps.get(key)
        if maps is None:
            maps = self._grid_maps[key] = (np.ascontiguousarray(self._m1[rows, cols]),
                                           np.ascontiguousarray(self._m2[rows, cols]))
        return cv2.remap(rgb, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def depth(self, depth: np.ndarray) -> np.ndarray:
        """``(H, W)`` depth (any dtype) -> undistorted, nearest neighbour; outside the image -> 0."""
        if self.identity:
            return depth
        return cv2.remap(depth, self._n1, self._n2, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

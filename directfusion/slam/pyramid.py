"""Image and depth pyramids for coarse-to-fine tracking.

Level ``l`` halves the image ``l`` times. Every level follows the pixel-centre convention of
CONVENTIONS.md, so that its pinhole intrinsics are exactly ``Intrinsics.scaled(2**-l)``
(``c' = (c + 0.5) / 2 - 0.5``): a pixel of level ``l + 1`` is the mean of the 2x2 block of level ``l``
it covers. That is what OpenCV's ``INTER_AREA`` resize computes for a factor of 2 (and what DVO
uses); OpenCV's ``pyrDown`` instead keeps a Gaussian-blurred *even* pixel, which shifts the
centre by a quarter pixel per level, so it is not used.

Three interchangeable implementations build the intensity pyramid (``method``), fastest first
(``bench/track.py`` times them, bench/RESULTS.md):

* ``"opencv"`` (default): ``cv2.resize(..., INTER_AREA)``;
* ``"torch"``: ``F.avg_pool2d(x, 2)``, the same numbers, batch-first;
* ``"kornia"``: ``kornia.geometry.transform.build_pyramid`` (5x5 binomial blur + bilinear
  halving, centre-consistent too): by itself above the whole per-frame budget.

Likewise kornia's ``spatial_gradient`` is replaced by OpenCV central differences (an order of
magnitude faster, :func:`image_gradients`), computed only for reference frames.

Depth is float32 metres with NaN where invalid throughout the tracker: area averages, bilinear
samples and comparisons that touch a hole are then invalid by themselves, without masks.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from directfusion.camera import Intrinsics
from directfusion.errors import TrackingError

if TYPE_CHECKING:
    import torch

__all__ = [
    "PYRAMID_METHODS",
    "pyramid_intrinsics",
    "intensity_pyramid",
    "intensity_pyramid_torch",
    "depth_pyramid",
    "block_spread",
    "image_gradients",
    "ImagePyramid",
]

PYRAMID_METHODS = ("opencv", "torch", "kornia")


def pyramid_intrinsics(intrinsics: Intrinsics, levels: int) -> list[Intrinsics]:
    """Pinhole intrinsics of levels ``0 .. levels-1`` (level 0 is ``intrinsics`` itself)."""
    if levels < 1:
        raise TrackingError(f"pyramid levels must be >= 1, got {levels}")
    out = [intrinsics.pinhole()]
    for _ in range(1, levels):
        prev = out[-1]
        out.append(
            Intrinsics(
                prev.width // 2, prev.height // 2, prev.fx * 0.5, prev.fy * 0.5,
                (prev.cx + 0.5) * 0.5 - 0.5, (prev.cy + 0.5) * 0.5 - 0.5,
            )
        )
    return out


def _check_gray(gray: np.ndarray, levels: int) -> None:
    if gray.ndim != 2:
        raise TrackingError(f"expected a (H, W) intensity image, got shape {gray.shape}")
    h, w = gray.shape
    if (h >> (levels - 1)) < 4 or (w >> (levels - 1)) < 4:
        raise TrackingError(f"image {w}x{h} is too small for {levels} pyramid levels")


def intensity_pyramid(gray: np.ndarray, levels: int, method: str = "opencv") -> list[np.ndarray]:
    """Pyramid of a ``(H, W)`` float32 image: ``levels`` arrays, level ``l`` of size ``(H >> l, W >> l)``.

    ``method`` is one of :data:`PYRAMID_METHODS` (see the module docstring for what each costs).
    Odd sizes drop the last row/column, as ``H // 2`` does.
    """
    _check_gray(gray, levels)
    gray = np.ascontiguousarray(gray, dtype=np.float32)
    if method == "opencv":
        out = [gray]
        for _ in range(1, levels):
            g = out[-1]
            h, w = g.shape[0] // 2, g.shape[1] // 2
            out.append(cv2.resize(g[: 2 * h, : 2 * w], (w, h), interpolation=cv2.INTER_AREA))
        return out
    import torch  # heavy (~3 s): only for the torch and kornia pyramids, not the default

    t = torch.from_numpy(gray)[None, None]
    if method == "torch":
        return [x[0, 0].numpy() for x in intensity_pyramid_torch(t, levels)]
    if method == "kornia":
        import kornia

        pyr = kornia.geometry.transform.build_pyramid(t, levels)
        return [np.ascontiguousarray(x[0, 0].numpy()) for x in pyr]
    raise TrackingError(f"unknown pyramid method {method!r}; expected one of {', '.join(PYRAMID_METHODS)}")


def intensity_pyramid_torch(images: torch.Tensor, levels: int) -> list[torch.Tensor]:
    """Batch-first pure-torch pyramid: ``(B, C, H, W)`` -> list of ``(B, C, H >> l, W >> l)`` (2x2 means)."""
    import torch.nn.functional as F  # heavy (~3 s): imported by the torch pyramid only

    if images.ndim != 4:
        raise TrackingError(f"expected (B, C, H, W) images, got shape {tuple(images.shape)}")
    out = [images]
    for _ in range(1, levels):
        out.append(F.avg_pool2d(out[-1], 2))
    return out


def depth_pyramid(depth: np.ndarray, levels: int) -> list[np.ndarray]:
    """``levels`` depth images (level 0 is ``depth``, float32 metres, **NaN = invalid**).

    A pixel of level ``l`` is the mean of its ``2^l x 2^l`` block of level 0 (OpenCV area
    resize); a block with any invalid depth is NaN (NaN propagates through the average).
    :func:`block_spread` tells blocks that straddle a depth edge.
    """
    d = np.ascontiguousarray(depth, dtype=np.float32)
    out = [d]
    for _ in range(1, levels):
        h, w = d.shape[0] // 2, d.shape[1] // 2
        d = cv2.resize(d[: 2 * h, : 2 * w], (w, h), interpolation=cv2.INTER_AREA)
        out.append(d)
    return out


def block_spread(finer: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """``(N,)`` relative depth spread ``(max - min) / mean`` of the 2x2 children of level pixels.

    ``uv`` ``(N, 2)`` are pixels of a level whose next finer depth level is ``finer``; each
    covers ``finer[2v:2v+2, 2u:2u+2]``. A large spread marks a depth edge, where the block mean
    lies on no surface.
    """
    if len(uv) == 0:
        return np.zeros(0, np.float32)
    u2, v2 = uv[:, 0] * 2, uv[:, 1] * 2
    a, b = finer[v2, u2], finer[v2, u2 + 1]
    c, d = finer[v2 + 1, u2], finer[v2 + 1, u2 + 1]
    hi = np.maximum(np.maximum(a, b), np.maximum(c, d))
    lo = np.minimum(np.minimum(a, b), np.minimum(c, d))
    return (hi - lo) / np.maximum((a + b + c + d) * 0.25, 1e-6)


def image_gradients(gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference gradients ``(gx, gy)`` of a ``(H, W)`` float32 image (0 on the border).

    ``gx[v, u] = (I[v, u+1] - I[v, u-1]) / 2``: the derivative per pixel, as the tracker's
    Jacobians expect.
    """
    gx = cv2.filter2D(gray, cv2.CV_32F, _DX, borderType=cv2.BORDER_CONSTANT)
    gy = cv2.filter2D(gray, cv2.CV_32F, _DY, borderType=cv2.BORDER_CONSTANT)
    gx[:, 0] = gx[:, -1] = 0.0
    gy[0, :] = gy[-1, :] = 0.0
    return gx, gy


_DX = np.array([[-0.5, 0.0, 0.5]], np.float32)
_DY = _DX.T.copy()


@dataclass
class ImagePyramid:
    """A frame prepared for tracking: undistorted intensities per level and metric depth.

    Attributes:
        gray: per level ``(H_l, W_l)`` float32 intensities in [0, 1]. Level 0 of a distorted
            camera may instead be read through the lens: a
            :class:`~directfusion.slam.prepare.LensView` (keyframe building) or a
            :class:`~directfusion.slam.prepare.DistortedImage` (what the solver samples).
        depth: ``(H, W)`` float32 metres at level 0, NaN where invalid.
        intrinsics: per level pinhole intrinsics.
    """

    gray: list[np.ndarray]
    depth: np.ndarray
    intrinsics: list[Intrinsics]

    @property
    def levels(self) -> int:
        return len(self.gray)

    @classmethod
    def build(cls, gray: np.ndarray, depth: np.ndarray, intrinsics: list[Intrinsics], method: str = "opencv") -> "ImagePyramid":
        """From an undistorted ``(H, W)`` float32 intensity image and ``(H, W)`` depth in metres (NaN = invalid)."""
        return cls(intensity_pyramid(gray, len(intrinsics), method), depth, intrinsics)

    def tensors(self) -> list[torch.Tensor]:
        """The intensity levels as ``(1, 1, H_l, W_l)`` torch tensors (shared memory)."""
        import torch  # heavy (~3 s): only for callers that want tensors

        return [torch.from_numpy(g)[None, None] for g in self.gray]

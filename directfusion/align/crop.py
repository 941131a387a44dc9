"""Work only on the depth pixels that can reach the colour image (shared by both methods).

A depth pixel's projection into the colour image depends on its depth ``z`` (parallax), but only
through a monotonic function of ``z``: with its frame's smallest valid depth ``z_min`` known, the
pixel lands between its projections at ``z_min`` and at the largest depth. Depth pixels whose
range misses the colour image (plus a margin) write nothing, whatever their depth; the rest lie
in a rectangle of the depth image, and only that rectangle is processed. On a D435 (depth field
of view much wider than colour) that is about 40% of the pixels; on a D415 nearly all.

Per frame the cost is one reduction (``z_min``); the rectangle and everything derived from it
(cropped tables, error bounds) is a :class:`Plan` built once per *depth bucket*, the largest
``2^(b/4) <= z_min``, and kept in a small LRU cache. Results never depend on the bucket: it only
decides how much is skipped.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

__all__ = ["Crop", "Domain", "crop_of", "depth_bucket", "PlanCache", "MAX_DEPTH"]

#: the depth given to pixels without data (``d = 0``) in the fast paths: the key trick
#: ``float(key) + 32769`` maps them to 65536, just beyond the largest uint16 depth
MAX_DEPTH = 65536.0


@dataclass(frozen=True)
class Crop:
    """Rows ``[r0, r1)`` and columns ``[c0, c1)`` of an ``(H, W)`` depth image."""

    height: int
    width: int
    r0: int
    r1: int
    c0: int
    c1: int

    @property
    def full(self) -> bool:
        return (self.r0, self.r1, self.c0, self.c1) == (0, self.height, 0, self.width)

    @property
    def shape(self) -> tuple[int, int]:
        return self.r1 - self.r0, self.c1 - self.c0

    @property
    def n(self) -> int:
        return (self.r1 - self.r0) * (self.c1 - self.c0)

    def take(self, a: np.ndarray) -> np.ndarray:
        """The crop of a per-pixel array ``(H * W,)`` or ``(H, W)``, contiguous and flat."""
        a2 = np.asarray(a).reshape(self.height, self.width)
        return np.ascontiguousarray(a2[self.r0 : self.r1, self.c0 : self.c1]).reshape(-1)

    def view(self, a: np.ndarray) -> np.ndarray:
        """The ``(rows, cols)`` view of the crop of a per-pixel array (no copy)."""
        return np.asarray(a).reshape(self.height, self.width)[self.r0 : self.r1, self.c0 : self.c1]

    def global_index(self, local: np.ndarray) -> np.ndarray:
        """Flat depth-image indices of flat crop indices."""
        local = np.asarray(local, np.int64)
        cols = self.c1 - self.c0
        return (self.r0 + local // cols) * self.width + (self.c0 + local % cols)


@dataclass(frozen=True)
class Domain:
    """The flat pixel layout a fast path works on: the crop's rows, each followed by ``extra``
    junk pixels (no data).

    With ``extra = 1`` a per-sample table laid out on the ``(rows + 1) x (cols + 1)`` grid of
    sample points (:meth:`take_grid`) serves two neighbouring samples of every pixel with
    contiguous reads: the sample to the right is one element further, the one below
    ``cols + 1`` further (so a pixel's two corners, or two opposite edges, share one table).
    """

    crop: Crop
    extra: int = 0

    @property
    def rows(self) -> int:
        return self.crop.r1 - self.crop.r0

    @property
    def cols(self) -> int:
        return self.crop.c1 - self.crop.c0

    @property
    def stride(self) -> int:
        return self.cols + self.extra

    @property
    def n(self) -> int:
        return self.rows * self.stride

    def fill_keys(self, out: np.ndarray, keys_full: np.ndarray, empty: np.int16) -> np.ndarray:
        """The domain's keys ``(n,)`` from a full image's: the crop, then ``empty`` in the junk pixels."""
        o = out[: self.n].reshape(self.rows, self.stride)
        np.copyto(o[:, : self.cols], self.crop.view(keys_full))
        if self.extra:
            o[:, self.cols :] = empty
        return out[: self.n]

    def take(self, a: np.ndarray) -> np.ndarray:
        """A per-pixel array ``(H, W)`` on the domain (junk pixels repeat the row's last value)."""
        a2 = self.crop.view(a)
        if self.extra:
            a2 = np.concatenate([a2, np.repeat(a2[:, -1:], self.extra, axis=1)], axis=1)
        return np.ascontiguousarray(a2).reshape(-1)

    def take_grid(self, a: np.ndarray) -> np.ndarray:
        """A per-sample array on the ``(H + 1, W + 1)`` sample grid, laid out for the domain:
        ``(rows + 1) * (cols + 1) + 1`` values (needs ``extra = 1``)."""
        c = self.crop
        g = np.asarray(a).reshape(c.height + 1, c.width + 1)[c.r0 : c.r1 + 1, c.c0 : c.c1 + 1]
        flat = np.ascontiguousarray(g).reshape(-1)
        return np.concatenate([flat, flat[-1:]])

    def global_index(self, local: np.ndarray) -> np.ndarray:
        """Flat depth-image indices of domain indices (junk pixels map to their row's last pixel)."""
        local = np.asarray(local, np.int64)
        r, col = np.divmod(local, self.stride)
        col = np.minimum(col, self.cols - 1)
        return (self.crop.r0 + r) * self.crop.width + (self.crop.c0 + col)


def crop_of(relevant: np.ndarray, min_saving: float = 0.1) -> Crop | None:
    """The bounding rectangle of ``relevant`` ``(H, W)`` bool; the full image when it saves less
    than ``min_saving`` of the pixels; None when nothing is relevant."""
    H, W = relevant.shape
    rows = np.flatnonzero(relevant.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(relevant.any(axis=0))
    c = Crop(H, W, int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1)
    if c.n > (1.0 - min_saving) * H * W:
        return Crop(H, W, 0, H, 0, W)
    return c


def depth_bucket(z_min: int) -> tuple[int, float]:
    """``(b, z_lo)``: the bucket of a frame's smallest valid depth, ``z_lo = 2^(b/4) <= z_min``."""
    b = int(math.floor(4.0 * math.log2(max(int(z_min), 1))))
    while 2.0 ** (b / 4.0) > z_min:
        b -= 1
    return b, 2.0 ** (b / 4.0)


class PlanCache:
    """A small LRU cache of per-bucket plans: ``get(bucket, build)``."""

    def __init__(self, size: int = 4):
        self.size = int(size)
        self._d: OrderedDict[Any, Any] = OrderedDict()

    def get(self, key: Any, build: Callable[[], Any]) -> Any:
        if key in self._d:
            self._d.move_to_end(key)
            return self._d[key]
        value = build()
        self._d[key] = value
        while len(self._d) > self.size:
            self._d.popitem(last=False)
        return value

    def __len__(self) -> int:
        return len(self._d)

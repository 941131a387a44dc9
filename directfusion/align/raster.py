"""Z-buffered splatting of depth values onto a pixel grid (the scatter half of registration).

Both registration methods end the same way: every depth pixel has been mapped to integer pixel
coordinates on the colour grid and must be written there, the *smallest* depth winning where
several land on the same pixel (a z-buffer: the nearest surface hides the ones behind it), and
pixels nobody writes stay 0.

* :meth:`ZBuffer.points` writes each value to one pixel.
* :meth:`ZBuffer.rects` fills an inclusive rectangle ``[x0, x1] x [y0, y1]`` per value, clipped
  to the image, as librealsense's ``rs.align`` does.
* The registration fast paths drive the same machinery directly: they compute one flat *slot*
  per depth pixel (:meth:`ZBuffer.slot_layout`), :meth:`ZBuffer.scatter` them, and
  :meth:`ZBuffer.compose` the result.

How (all numpy / torch, vectorised):

* Depth values become int16 keys ``(d + 32767) mod 2^16`` (:func:`encode_values`): order-preserving
  for ``d >= 1``, and ``d = 0`` ("no data") becomes 32767, the largest key, which doubles as the
  "empty" marker, so an empty pixel never wins.
* One scatter-min (``torch.scatter_reduce_(..., "amin")``, one thread) writes every key to its
  slot. A slot is a pixel of one of several *class planes*: a rectangle of size class
  ``(w, h)`` (``x1 - x0 = w_lo + wc``, ``y1 - y0 = h_lo + hc``) is written at its top-left corner
  in plane ``hc * k + wc``; what must not be drawn goes to the dump.
* :meth:`ZBuffer.compose` erodes every class plane by its box and takes the minimum over planes
  (distributivity turns this into one shift-min per class step, evaluated Horner-style on flat
  arrays). Rectangles of other sizes (rare: depth discontinuities, extreme projections) are
  expanded explicitly (:meth:`ZBuffer.expand_into`).
* The dump: a region as large as all class planes together, placed after them and never drawn
  (nor cleared). A layout may also keep ``guard`` undrawn planes before the class planes, so
  that a fast path may compute a pixel's class off by one (for a pixel it then discards) without
  leaving the canvas.
* The canvas has a margin of ``pad`` pixels on every side; corners are clamped into it, so
  anything outside the image lands in the margin, which is cropped.
* ``fold=True`` (librealsense's truncation): the fast paths compute ``floor`` where librealsense
  computes ``trunc`` (toward zero). They differ only for ``-1 < p < 0``, where trunc gives 0; a
  rectangle whose floor-based end is -1 therefore reaches column (row) 0 in librealsense. Folding
  margin column -1 into column 0 (and row -1 into row 0) after composing does exactly that.

Buffers are allocated once per :class:`ZBuffer` (per output size), which makes a ``ZBuffer``
cheap to call per frame but not thread-safe: use one per thread.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch

from directfusion.align.parallel import run_parts, run_ranges

__all__ = ["ZBuffer", "SlotLayout", "encode_values", "decode_keys", "scatter_min", "INT32_MIN", "EMPTY_KEY"]

log = logging.getLogger(__name__)

INT32_MIN = np.iinfo(np.int32).min
EMPTY_KEY = np.int16(32767)  #: the key of depth 0 ("no data"), also the empty canvas value
_KEY_OFFSET = np.uint16(32767)
_DECODE_OFFSET = np.uint16(32769)


def encode_values(depth: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """uint16 depth ``(N,)`` -> int16 z-buffer keys ``(d + 32767) mod 2^16`` (0 -> 32767, the empty marker)."""
    d = np.asarray(depth)
    if d.dtype != np.uint16:
        raise TypeError(f"depth values must be uint16, got {d.dtype}")
    out16 = np.add(d, _KEY_OFFSET, out=None if out is None else out.view(np.uint16))
    return out16.view(np.int16)


def decode_keys(keys: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Inverse of :func:`encode_values`: int16 keys -> uint16 depth (the empty key -> 0)."""
    return np.add(np.asarray(keys).view(np.uint16), _DECODE_OFFSET, out=out)


def scatter_min(canvas: torch.Tensor, index: np.ndarray, keys: np.ndarray) -> None:
    """``canvas[index[i]] = min(canvas[index[i]], keys[i])`` (torch ``scatter_reduce_`` amin, one thread).

    ``index`` is an int64 numpy array inside ``[0, canvas.numel())``.
    """
    n = torch.get_num_threads()
    if n != 1:  # one thread: torch's per-operation parallelism stalls badly when the cores are shared
        torch.set_num_threads(1)
    try:
        canvas.scatter_reduce_(0, torch.from_numpy(index), torch.from_numpy(keys), "amin", include_self=True)
    finally:
        if n != 1:
            torch.set_num_threads(n)


@dataclass(frozen=True)
class SlotLayout:
    """Where the rectangles of one registration go on a :class:`ZBuffer` canvas.

    ``k`` size classes per axis (``x1 - x0`` in ``[w_lo, w_lo + k)``, ``y1 - y0`` in
    ``[h_lo, h_lo + k)``); ``fold``: librealsense's truncation at the left / top border.
    ``plane``: pixels per plane; ``origin``: where class plane 0 starts (after ``guard``
    planes); ``dump``: where the dump region starts (any in-plane index plus ``dump`` lies in it).
    """

    k: int
    w_lo: int
    h_lo: int
    fold: bool
    plane: int
    wp: int
    hp: int
    pad: int
    guard: int = 0

    @property
    def n_class_planes(self) -> int:
        return self.k * self.k

    @property
    def origin(self) -> int:
        return self.guard * self.plane

    @property
    def dump(self) -> int:
        return self.origin + self.n_class_planes * self.plane

    @property
    def size(self) -> int:
        """Canvas elements: guard planes, class planes and the dump region."""
        return self.dump + self.n_class_planes * self.plane

    def anchor(self, x0: np.ndarray, y0: np.ndarray) -> np.ndarray:
        """Flat in-plane index of image pixel ``(x0, y0)`` (int64; no clamping)."""
        return (y0.astype(np.int64) + self.pad) * self.wp + (x0.astype(np.int64) + self.pad)


class _Composer:
    """Shift-min composition of class planes on flat arrays of ``n`` pixels, rows of ``wp``
    (the whole canvas or a band of rows); three work buffers of its own."""

    def __init__(self, n: int, wp: int):
        self.wp = int(wp)
        self._bufs = [np.empty(n, np.int16) for _ in range(3)]

    def _is_buf(self, a: np.ndarray | None) -> bool:
        return a is not None and any(a is b for b in self._bufs)

    def _free(self, *busy: np.ndarray | None) -> np.ndarray:
        for b in self._bufs:
            if not any(b is x for x in busy):
                return b
        raise AssertionError("no free composition buffer")  # pragma: no cover - three buffers suffice

    def own(self, a: np.ndarray, *busy: np.ndarray | None) -> np.ndarray:
        """``a`` if it is a work buffer, else a copy in a free one (planes belong to the canvas)."""
        if self._is_buf(a):
            return a
        out = self._free(*busy)
        np.copyto(out, a)
        return out

    def _spread(self, a: np.ndarray, step: int, times: int, *busy: np.ndarray | None) -> np.ndarray:
        """``times`` shift-mins ``out[i] = min(a[i], a[i - step])`` on a flat plane.

        ``step = 1`` widens every written run by one pixel to the right (values wrap from a row's
        last margin column into the next row's first one, far from the image); ``step = wp``
        one pixel down. Returns a work buffer not in ``busy`` (or ``a`` itself when ``times`` is 0).
        """
        for _ in range(times):
            out = self._free(a, *busy)
            np.minimum(a[step:], a[:-step], out=out[step:])
            out[:step] = a[:step]
            a = out
        return a

    def _meet(self, a: np.ndarray | None, b: np.ndarray, *busy: np.ndarray | None) -> np.ndarray:
        """``min(a, b)`` (``a`` None: ``b``), written into ``a`` when ``a`` is a work buffer."""
        if a is None:
            return b
        out = a if self._is_buf(a) else self._free(a, b, *busy)
        np.minimum(a, b, out=out)
        return out

    def compose_classes(self, planes: np.ndarray, k: int, w_lo: int, h_lo: int) -> np.ndarray:
        """``min`` over classes ``(wc, hc)`` of the anchored erosion of plane ``hc * k + wc`` by a
        ``(h_lo + 1 + hc) x (w_lo + 1 + wc)`` box, evaluated Horner-style.

        With ``S_x`` / ``S_y`` the one-pixel shift-min to the right / down, the box erosion of size
        ``(h, w)`` is ``S_y^(h-1) S_x^(w-1)``; both distribute over ``min`` and commute, so the
        minimum over classes is ``S_x^w_lo S_y^h_lo M`` with ``M = R_0 ∧ S_x (R_1 ∧ S_x (...))``
        and ``R_wc = P_{0,wc} ∧ S_y (P_{1,wc} ∧ S_y (...))``: one shift-min and one minimum per
        class step (for two classes per axis: 6 operations, plus one per ``w_lo`` and ``h_lo``).
        """
        acc_w: np.ndarray | None = None
        for wc in reversed(range(k)):
            acc_h: np.ndarray | None = None
            for hc in reversed(range(k)):
                if acc_h is not None:
                    acc_h = self._spread(acc_h, self.wp, 1, acc_w)
                acc_h = self._meet(acc_h, planes[hc * k + wc], acc_w)
            if acc_w is None:
                acc_w = self.own(acc_h)
            else:
                acc_w = self._spread(acc_w, 1, 1, acc_h)
                acc_w = self._meet(acc_w, acc_h)
        return self._spread(self._spread(acc_w, self.wp, h_lo), 1, w_lo)


class ZBuffer:
    """Min-compositing of uint16 depth values onto an ``(H, W)`` grid.

    ``pad`` is the margin (pixels) added around the image for out-of-image writes; it is larger
    than the largest rectangle handled by the fast path (``max_class``) plus the folded column.
    """

    def __init__(self, height: int, width: int, max_class: int = 4):
        self.height = int(height)
        self.width = int(width)
        self.max_class = int(max_class)
        self.pad = self.max_class + 2
        self.hp = self.height + 2 * self.pad
        self.wp = self.width + 2 * self.pad
        self.plane = self.hp * self.wp
        self._canvases: torch.Tensor | None = None
        self._composer = _Composer(self.plane, self.wp)
        self._bands: list[tuple[int, int, _Composer]] | None = None
        self._result = np.empty(self.plane, np.int16)

    # -- layout and canvas ----------------------------------------------------------------------
    def slot_layout(self, k: int, w_lo: int, h_lo: int, fold: bool = False, guard: int = 0) -> SlotLayout:
        """The slot layout for rectangles ``x1 - x0`` in ``[w_lo, w_lo + k)`` (likewise y)."""
        if w_lo < 0 or h_lo < 0 or k < 1 or max(w_lo, h_lo) + k > self.max_class + 1:
            raise ValueError(f"size classes [{w_lo}, {w_lo + k}) x [{h_lo}, {h_lo + k}) exceed max_class={self.max_class}")
        return SlotLayout(int(k), int(w_lo), int(h_lo), bool(fold), self.plane, self.wp, self.hp, self.pad, int(guard))

    def clear(self, layout: SlotLayout, threads: int = 1) -> torch.Tensor:
        """The canvas for ``layout`` (flat int16 tensor, class planes empty, dump region as it is)."""
        n = layout.size
        if self._canvases is None or self._canvases.shape[0] < n:
            self._canvases = torch.empty(n, dtype=torch.int16)
        cv = self._canvases[:n]
        region = cv.numpy()[layout.origin : layout.dump]
        run_ranges(region.size, threads, lambda lo, hi: region[lo:hi].fill(EMPTY_KEY))
        return cv

    def scatter(self, canvas: torch.Tensor, slots: np.ndarray, keys: np.ndarray) -> None:
        """Write ``keys`` (int16) at ``slots`` (int64, from the layout), the smallest key winning."""
        if slots.size:
            scatter_min(canvas, slots, keys)

    def compose(self, canvas: torch.Tensor, layout: SlotLayout, threads: int = 1) -> np.ndarray:
        """Erode every class plane by its box, take the minimum over planes, fold if asked.

        Returns the composed padded canvas ``(hp, wp)`` int16 (a work buffer, or for single
        points the canvas plane itself). ``threads = 2`` composes two bands of rows at the same
        time (the lower band starts the number of downward shifts earlier: a pixel's result
        depends only on the rows that far above it).
        """
        planes = canvas.numpy()[layout.origin : layout.dump].reshape(layout.n_class_planes, self.plane)
        if layout.k == 1 and layout.w_lo == 0 and layout.h_lo == 0 and not layout.fold:
            return planes[0].reshape(self.hp, self.wp)  # points: the plane is the result (a view)
        k, w_lo, h_lo = layout.k, layout.w_lo, layout.h_lo
        if threads < 2:
            out = self._composer.own(self._composer.compose_classes(planes, k, w_lo, h_lo))
        else:
            halo = k - 1 + h_lo
            bands = self._band_composers(halo)
            out = self._result

            def band(r0: int, r1: int, skip: int, comp: _Composer) -> None:
                sub = planes[:, r0 * self.wp : r1 * self.wp]
                res = comp.compose_classes(sub, k, w_lo, h_lo)
                np.copyto(out[(r0 + skip) * self.wp : r1 * self.wp], res[skip * self.wp :])

            run_parts([lambda b=b: band(*b) for b in bands])
        result = out.reshape(self.hp, self.wp)
        if layout.fold:
            p = self.pad
            np.minimum(result[:, p], result[:, p - 1], out=result[:, p])
            np.minimum(result[p], result[p - 1], out=result[p])
        return result

    def _band_composers(self, halo: int) -> list[tuple[int, int, int, "_Composer"]]:
        mid = self.hp // 2
        if self._bands is None or self._bands[1][2] != halo:
            top = (0, mid, 0, _Composer(mid * self.wp, self.wp))
            low = (mid - halo, self.hp, halo, _Composer((self.hp - mid + halo) * self.wp, self.wp))
            self._bands = [top, low]
        return self._bands

    def finish(self, result: np.ndarray, threads: int = 1, other: np.ndarray | None = None) -> np.ndarray:
        """Crop the padding and decode keys back to uint16 depth (empty -> 0): a new array.

        ``other``: a second composed canvas to take the minimum with (two scatters in parallel).
        """
        p = self.pad
        out = np.empty((self.height, self.width), np.uint16)
        crop = result[p : p + self.height, p : p + self.width]
        oc = other[p : p + self.height, p : p + self.width] if other is not None else None

        def rows(lo: int, hi: int) -> None:
            src = crop[lo:hi]
            if oc is not None:
                src = np.minimum(src, oc[lo:hi])
            decode_keys(src, out=out[lo:hi])

        run_ranges(self.height, threads, rows, align=1, min_n=2)
        return out

    def expand_into(self, result: np.ndarray, x0, y0, x1, y1, keys) -> None:
        """Fill rectangles (image coordinates, inclusive, clipped to the image) pixel by pixel
        into a composed canvas, the smaller key winning. For the rare rectangles outside the
        size classes; vectorised (a plain loop for a handful)."""
        keys = np.asarray(keys)
        if keys.size <= 16:
            r = result.reshape(self.hp, self.wp)
            p, W, H = self.pad, self.width, self.height
            for a, b, c, e, kk in zip(np.asarray(x0).tolist(), np.asarray(y0).tolist(), np.asarray(x1).tolist(),
                                      np.asarray(y1).tolist(), keys.tolist()):
                a, b, c, e = max(a, 0), max(b, 0), min(c, W - 1), min(e, H - 1)
                if c >= a and e >= b and kk != EMPTY_KEY:
                    blk = r[b + p : e + p + 1, a + p : c + p + 1]
                    np.minimum(blk, np.int16(kk), out=blk)
            return
        x0 = np.maximum(np.asarray(x0).astype(np.int64), 0)
        y0 = np.maximum(np.asarray(y0).astype(np.int64), 0)
        x1 = np.minimum(np.asarray(x1).astype(np.int64), self.width - 1)
        y1 = np.minimum(np.asarray(y1).astype(np.int64), self.height - 1)
        w = x1 - x0 + 1
        h = y1 - y0 + 1
        ok = (w > 0) & (h > 0) & (keys != EMPTY_KEY)
        if not ok.any():
            return
        x0, y0, w, h, keys = x0[ok], y0[ok], w[ok], h[ok], keys[ok]
        area = w * h
        total = int(area.sum())
        log.debug("z-buffer: %d rectangles (%d pixels) outside the size classes", len(area), total)
        rid = np.repeat(np.arange(len(area)), area)
        start = np.cumsum(area) - area
        local = np.arange(total) - start[rid]
        px = x0[rid] + local % w[rid]
        py = y0[rid] + local // w[rid]
        flat = (py + self.pad) * self.wp + (px + self.pad)
        np.minimum.at(result.reshape(-1), flat, keys[rid])

    # -- slots from integer rectangles ----------------------------------------------------------
    def rect_slots(self, layout: SlotLayout, x0, y0, x1, y1, keys) -> tuple[np.ndarray, np.ndarray]:
        """Slots of integer rectangles (C int32 semantics, clipped to the image, never folded).

        Returns ``(slots, over)``: int64 slots and the indices of the rectangles outside the size
        classes (to :meth:`expand_into`). Rectangles entirely outside the image go to the dump.
        """
        x0 = np.asarray(x0, np.int64)
        y0 = np.asarray(y0, np.int64)
        x1 = np.asarray(x1, np.int64)
        y1 = np.asarray(y1, np.int64)
        keys = np.asarray(keys, np.int16)
        k = layout.k
        wc = x1 - x0 - layout.w_lo
        hc = y1 - y0 - layout.h_lo
        in_class = ((wc | hc) >= 0) & (wc < k) & (hc < k)
        outside = (x1 < 0) | (y1 < 0) | (x0 >= self.width) | (y0 >= self.height) | (keys == EMPTY_KEY)
        # a drawn rectangle has x1 >= 0 and x1 - x0 < pad - 1: its corner is inside the canvas
        slots = (y0 + self.pad) * self.wp + (x0 + self.pad) + layout.origin + (hc * k + wc) * self.plane
        bad = ~in_class | outside
        slots[bad] = layout.dump
        return slots, np.flatnonzero(~in_class & ~outside)

    # -- the general entry points ---------------------------------------------------------------
    def points(self, x: np.ndarray, y: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Write ``depth[i]`` (uint16, 0 = skip) at pixel ``(x[i], y[i])`` (ints, any range); min wins."""
        x = np.asarray(x, dtype=np.int64).reshape(-1)
        y = np.asarray(y, dtype=np.int64).reshape(-1)
        keys = encode_values(np.asarray(depth).reshape(-1))
        if not (x.shape == y.shape == keys.shape):
            raise ValueError(f"x, y and depth must have the same length, got {x.shape}, {y.shape}, {keys.shape}")
        return self.rects(x, y, x, y, np.asarray(depth).reshape(-1), w_lo=0, h_lo=0, n_classes=1)

    def rects(self, x0: np.ndarray, y0: np.ndarray, x1: np.ndarray, y1: np.ndarray, depth: np.ndarray,
              w_lo: int = 1, h_lo: int = 1, n_classes: int = 2, threads: int = 1) -> np.ndarray:
        """Fill ``[x0, x1] x [y0, y1]`` (inclusive, ints, clipped to the image) with ``depth`` (uint16).

        Where rectangles overlap the smaller depth wins; ``depth == 0`` writes nothing. Empty
        rectangles (``x1 < x0`` or ``y1 < y0``) write nothing. Rectangles with ``x1 - x0`` in
        ``[w_lo, w_lo + n_classes)`` and ``y1 - y0`` in ``[h_lo, h_lo + n_classes)`` take the class
        planes; the others are expanded explicitly. Corners follow C
        int32 semantics, so ``INT32_MIN`` corners (librealsense's result for NaN or overflow)
        are handled like librealsense's loops handle them. The inputs are not modified.
        ``threads`` is accepted for compatibility (this general path runs on one thread).
        """
        x0 = np.asarray(x0).astype(np.int64).reshape(-1)
        y0 = np.asarray(y0).astype(np.int64).reshape(-1)
        x1 = np.asarray(x1).astype(np.int64).reshape(-1)
        y1 = np.asarray(y1).astype(np.int64).reshape(-1)
        dep = np.asarray(depth).reshape(-1)
        n = x0.shape[0]
        if not (y0.shape[0] == x1.shape[0] == y1.shape[0] == dep.shape[0] == n):
            raise ValueError("x0, y0, x1, y1 and depth must have the same length")
        layout = self.slot_layout(n_classes, w_lo, h_lo)
        keys = encode_values(np.ascontiguousarray(dep))
        slots, over = self.rect_slots(layout, x0, y0, x1, y1, keys)
        canvas = self.clear(layout)
        self.scatter(canvas, slots, keys)
        result = self.compose(canvas, layout)
        if over.size:
            self.expand_into(result, x0[over], y0[over], x1[over], y1[over], keys[over])
        return self.finish(result)

"""Z-buffered splatting of depth values onto a pixel grid (the scatter half of registration).

Both registration methods end the same way: every depth pixel has been mapped to integer pixel
coordinates on the colour grid and must be written there, the *smallest* depth winning where
several land on the same pixel (a z-buffer: the nearest surface hides the ones behind it), and
pixels nobody writes stay 0.

* :meth:`ZBuffer.points` writes each value to one pixel.
* :meth:`ZBuffer.rects` fills an inclusive rectangle ``[x0, x1] x [y0, y1]`` per value, clipped
  to the image pixel by pixel, as librealsense's ``rs.align`` does.

Implementation (all vectorised, no Python loop over pixels):

* Values are stored as ``(d - 1) XOR 0x8000`` in int16, so that a plain signed ``amin`` orders
  them like the unsigned depths, 0 (no data) becomes the empty marker 32767, and the final
  ``XOR 0x8000, + 1`` maps the empty marker back to 0 by uint16 wrap-around. Invalid inputs
  therefore need no mask: they are written as "empty" and lose every z-test.
* One ``torch.scatter_reduce_(..., "amin")`` over a padded canvas does the z-test; coordinates
  outside the image land in the padding (or are clamped into it), which is cropped.
* Rectangles are grouped by size class ``(w, h)``: each class gets its own canvas where every
  rectangle is written once at its top-left corner, then a ``w x h`` erosion (a min filter)
  spreads it over the rectangle, and the classes are combined by ``min`` (evaluated as one
  nested sequence of one-pixel shift-mins, see :meth:`ZBuffer._spread_classes`). The minimum over
  the rectangles covering a pixel does not depend on how the rectangles are grouped, so this
  equals filling every rectangle pixel by pixel. The few rectangles outside the common size
  classes (depth edges, absurd projections) are expanded explicitly.
* The element-wise index arithmetic can be split over threads (``threads``); the scatter runs on
  one thread.

Buffers are allocated once per :class:`ZBuffer` (per output size), which makes a ``ZBuffer``
cheap to call per frame but not thread-safe: use one per thread.
"""

from __future__ import annotations

import logging

import numpy as np
import torch

from directfusion.align.parallel import run_ranges

__all__ = ["ZBuffer", "encode_values", "INT32_MIN"]

log = logging.getLogger(__name__)

INT32_MIN = np.iinfo(np.int32).min
_EMPTY16 = np.int16(32767)  # (0 - 1) XOR 0x8000 seen as int16


def encode_values(depth: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """uint16 depth ``(N,)`` -> int16 z-buffer keys ``(d - 1) ^ 0x8000`` (0 -> 32767, the empty marker)."""
    d = np.asarray(depth)
    if d.dtype != np.uint16:
        raise TypeError(f"depth values must be uint16, got {d.dtype}")
    out16 = np.subtract(d, np.uint16(1), out=None if out is None else out.view(np.uint16))
    np.bitwise_xor(out16, np.uint16(0x8000), out=out16)
    return out16.view(np.int16)


def _scatter_amin(canvas: torch.Tensor, index: np.ndarray, keys: np.ndarray, index64: torch.Tensor | None = None) -> None:
    """``canvas[index[i]] = min(canvas[index[i]], keys[i])`` (torch ``scatter_reduce_`` amin).

    ``index64``: a preallocated int64 tensor for int32 ``index`` (avoids a fresh 2.4 MB buffer,
    whose page faults cost as much as the scatter).
    """
    n = torch.get_num_threads()
    if n != 1:  # one thread: torch's per-operation parallelism stalls badly when the cores are shared
        torch.set_num_threads(1)
    try:
        idx = torch.from_numpy(index)
        if idx.dtype != torch.int64:
            if index64 is None or index64.shape[0] != idx.shape[0]:
                index64 = torch.empty(idx.shape[0], dtype=torch.int64)
            index64.copy_(idx)
            idx = index64
        canvas.scatter_reduce_(0, idx, torch.from_numpy(keys), "amin", include_self=True)
    finally:
        if n != 1:
            torch.set_num_threads(n)


class _Work:
    """Per-length work buffers (allocated once: fresh megabyte-sized temporaries page-fault)."""

    def __init__(self, n: int, wp: int, hp: int, pad: int):
        self.n = n
        self.i32 = [np.empty(n, np.int32) for _ in range(4)]
        self.b = [np.empty(n, bool) for _ in range(2)]
        self.keys = np.empty(n, np.int16)
        self.idx64 = torch.empty(n, dtype=torch.int64)


class ZBuffer:
    """Min-compositing of uint16 depth values onto an ``(H, W)`` grid.

    ``pad`` is the margin (pixels) added around the image for out-of-image writes; it is larger
    than the largest rectangle size handled by the fast path (``max_class``).
    """

    def __init__(self, height: int, width: int, max_class: int = 4):
        self.height = int(height)
        self.width = int(width)
        self.max_class = int(max_class)
        self.pad = self.max_class + 1
        self.hp = self.height + 2 * self.pad
        self.wp = self.width + 2 * self.pad
        self.plane = self.hp * self.wp
        self._canvas = torch.empty(self.plane, dtype=torch.int16)
        self._canvases: torch.Tensor | None = None
        self._result = np.empty((self.hp, self.wp), np.int16)
        self._tmp = [np.empty((self.hp, self.wp), np.int16) for _ in range(2)]
        self._scratch = np.empty((self.hp, self.wp), np.int16)
        self._work: _Work | None = None

    def _w(self, n: int) -> _Work:
        if self._work is None or self._work.n != n:
            self._work = _Work(n, self.wp, self.hp, self.pad)
        return self._work

    # -- helpers ------------------------------------------------------------------------------
    def _finish(self, canvas2d: np.ndarray) -> np.ndarray:
        """Crop the padding and decode keys back to uint16 depth (empty -> 0): a new array."""
        p = self.pad
        crop = canvas2d[p : p + self.height, p : p + self.width].view(np.uint16)
        out = np.empty((self.height, self.width), np.uint16)
        np.bitwise_xor(crop, np.uint16(0x8000), out=out)
        out += np.uint16(1)
        return out

    def _clamp_index(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Flat padded-canvas index ``(N,)`` int64 of pixel ``(x, y)`` (int64, image coordinates).

        Coordinates are shifted by the padding and clamped into the canvas; anything outside
        ``[-pad, size + pad)`` lands in the margin, which is cropped. (Slow path, allocates.)
        """
        p = self.pad
        xi = x + p
        np.clip(xi, 0, self.wp - 1, out=xi)
        yi = y + p
        np.clip(yi, 0, self.hp - 1, out=yi)
        yi *= self.wp
        yi += xi
        return yi

    def padded_index(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Flat padded-canvas index ``(N,)`` int32 of float32 coordinates already shifted by the
        padding (truncated: floor for the meaningful, positive values; NaN, infinity and anything
        outside the canvas are clamped into its margins). Returns a work buffer."""
        w = self._w(u.shape[0])
        xi, yi = w.i32[0], w.i32[1]
        with np.errstate(invalid="ignore"):
            np.copyto(xi, u, casting="unsafe")
            np.copyto(yi, v, casting="unsafe")
        np.clip(xi, np.int32(0), np.int32(self.wp - 1), out=xi)  # typed scalars: one fast pass
        np.clip(yi, np.int32(0), np.int32(self.hp - 1), out=yi)
        yi *= np.int32(self.wp)
        yi += xi
        return yi

    # -- points -------------------------------------------------------------------------------
    def points_padded(self, index: np.ndarray, keys: np.ndarray) -> np.ndarray:
        """Z-buffer of keys at flat *padded* canvas indices ``(N,)`` (int32 or int64) -> uint16 ``(H, W)``.

        The fast entry for callers that compute padded indices themselves (``index`` must lie in
        ``[0, hp * wp)``); ``keys`` come from :func:`encode_values`.
        """
        c = self._canvas
        c.numpy().fill(_EMPTY16)
        _scatter_amin(c, index, keys, self._w(index.shape[0]).idx64)
        return self._finish(c.numpy().reshape(self.hp, self.wp))

    def points(self, x: np.ndarray, y: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Write ``depth[i]`` (uint16, 0 = skip) at pixel ``(x[i], y[i])`` (ints, any range); min wins."""
        x = np.asarray(x, dtype=np.int64).reshape(-1)
        y = np.asarray(y, dtype=np.int64).reshape(-1)
        keys = encode_values(np.asarray(depth).reshape(-1))
        if not (x.shape == y.shape == keys.shape):
            raise ValueError(f"x, y and depth must have the same length, got {x.shape}, {y.shape}, {keys.shape}")
        inside = (x >= 0) & (x < self.width) & (y >= 0) & (y < self.height)
        x = np.where(inside, x, -self.pad)
        return self.points_padded(self._clamp_index(x, y), keys)

    # -- rectangles ---------------------------------------------------------------------------
    def rects(self, x0: np.ndarray, y0: np.ndarray, x1: np.ndarray, y1: np.ndarray, depth: np.ndarray,
              w_lo: int = 1, h_lo: int = 1, n_classes: int = 2, threads: int = 1) -> np.ndarray:
        """Fill ``[x0, x1] x [y0, y1]`` (inclusive, int32, clipped to the image) with ``depth`` (uint16).

        Where rectangles overlap the smaller depth wins; ``depth == 0`` writes nothing. Empty
        rectangles (``x1 < x0`` or ``y1 < y0``) write nothing. Rectangles with ``x1 - x0`` in
        ``[w_lo, w_lo + n_classes)`` and ``y1 - y0`` in ``[h_lo, h_lo + n_classes)`` take the fast
        path (one canvas per size class); the others are expanded explicitly. Corners follow C
        int32 semantics, so ``INT32_MIN`` corners (librealsense's result for NaN or overflow)
        are handled like librealsense's loops handle them. The inputs are not modified.
        ``threads`` splits the index arithmetic (see :mod:`directfusion.align.parallel`).
        """
        x0 = np.ascontiguousarray(x0, dtype=np.int32).reshape(-1)
        y0 = np.ascontiguousarray(y0, dtype=np.int32).reshape(-1)
        x1 = np.ascontiguousarray(x1, dtype=np.int32).reshape(-1)
        y1 = np.ascontiguousarray(y1, dtype=np.int32).reshape(-1)
        dep = np.asarray(depth).reshape(-1)
        n = x0.shape[0]
        if not (y0.shape[0] == x1.shape[0] == y1.shape[0] == dep.shape[0] == n):
            raise ValueError("x0, y0, x1, y1 and depth must have the same length")
        k = int(n_classes)
        if w_lo < 0 or h_lo < 0 or k < 1 or max(w_lo, h_lo) + k > self.max_class + 1:
            raise ValueError(f"size classes [{w_lo}, {w_lo + k}) x [{h_lo}, {h_lo + k}) exceed max_class={self.max_class}")
        w = self._w(n)
        keys = w.keys
        cw, ch, ax, ay = w.i32
        over, tmpb = w.b

        def index_range(lo: int, hi: int) -> None:
            encode_values(dep[lo:hi], out=keys[lo:hi])
            c_w, c_h, a_x, a_y = cw[lo:hi], ch[lo:hi], ax[lo:hi], ay[lo:hi]
            ov, tb = over[lo:hi], tmpb[lo:hi]
            # size class; anything outside [0, k) -- including the int32 wrap-around of absurd
            # corners -- is "over" and goes to the overflow slot k*k
            with np.errstate(over="ignore"):
                np.subtract(x1[lo:hi], x0[lo:hi], out=c_w)
                c_w -= np.int32(w_lo)
                np.subtract(y1[lo:hi], y0[lo:hi], out=c_h)
                c_h -= np.int32(h_lo)
            if k & (k - 1) == 0:  # k a power of two: both below k <=> their OR is (unsigned)
                np.bitwise_or(c_w, c_h, out=a_x)
                np.greater_equal(a_x.view(np.uint32), np.uint32(k), out=ov)
            else:
                np.greater_equal(c_w.view(np.uint32), np.uint32(k), out=ov)
                np.greater_equal(c_h.view(np.uint32), np.uint32(k), out=tb)
                ov |= tb
            c_h *= np.int32(k)
            c_h += c_w  # the slot
            np.copyto(c_h, np.int32(k * k), where=ov)  # (cheaper than putmask)
            # anchor = top-left corner in the padded canvas, clamped into the margins
            np.add(x0[lo:hi], np.int32(self.pad), out=a_x)
            np.clip(a_x, np.int32(0), np.int32(self.wp - 1), out=a_x)
            np.add(y0[lo:hi], np.int32(self.pad), out=a_y)
            np.clip(a_y, np.int32(0), np.int32(self.hp - 1), out=a_y)
            a_y *= np.int32(self.wp)
            a_y += a_x
            c_h *= np.int32(self.plane)
            c_h += a_y

        run_ranges(n, threads, index_range)
        slot = ch
        nslots = k * k + 1
        if self._canvases is None or self._canvases.shape[0] != nslots * self.plane:
            self._canvases = torch.empty(nslots * self.plane, dtype=torch.int16)
        cv = self._canvases
        cv.numpy().fill(_EMPTY16)
        _scatter_amin(cv, slot, keys, w.idx64)
        planes = cv.numpy().reshape(nslots, self.hp, self.wp)
        result = self._spread_classes(planes, k, w_lo, h_lo)
        if planes[k * k].min() != _EMPTY16:
            np.not_equal(dep, 0, out=tmpb)
            tmpb &= over
            sel = np.flatnonzero(tmpb)
            if sel.size:
                self._expand_into(result, x0[sel], y0[sel], x1[sel], y1[sel], keys[sel])
        return self._finish(result)

    def _spread_classes(self, planes: np.ndarray, k: int, w_lo: int, h_lo: int) -> np.ndarray:
        """``min`` over classes ``(wc, hc)`` of the anchored erosion of plane ``hc * k + wc`` by a
        ``(h_lo + 1 + hc) x (w_lo + 1 + wc)`` box, evaluated Horner-style.

        With ``S_x`` / ``S_y`` the one-pixel shift-min to the right / down, the box erosion of size
        ``(h, w)`` is ``S_y^(h-1) S_x^(w-1)``; both distribute over ``min``, so the sum over classes
        is ``S_x^w_lo (C_0 ∧ S_x (C_1 ∧ ...))`` with ``C_wc = S_y^h_lo (P_0 ∧ S_y (P_1 ∧ ...))``: one
        shift-min per class step instead of a full erosion per class.
        """
        bufs = self._tmp
        scratch = self._scratch

        def shift(a: np.ndarray | None, axis: int, times: int, out: np.ndarray) -> np.ndarray | None:
            if a is None:
                return None
            for _ in range(times):
                if axis == 1:
                    np.minimum(a[:, 1:], a[:, :-1], out=scratch[:, 1:])
                    scratch[:, 0] = a[:, 0]
                else:
                    np.minimum(a[1:], a[:-1], out=scratch[1:])
                    scratch[0] = a[0]
                np.copyto(out, scratch)
                a = out
            return a

        def meet(a: np.ndarray | None, b: np.ndarray | None, out: np.ndarray) -> np.ndarray | None:
            if a is None:
                return b
            if b is None:
                return a
            np.minimum(a, b, out=out)
            return out

        def nonempty(i: int) -> np.ndarray | None:
            pl = planes[i]
            return pl if pl.min() != _EMPTY16 else None

        acc_w = None
        for wc in reversed(range(k)):
            acc_h = None
            for hc in reversed(range(k)):
                acc_h = shift(acc_h, 0, 1, bufs[0]) if acc_h is not None else None
                acc_h = meet(nonempty(hc * k + wc), acc_h, bufs[0])
            col = shift(acc_h, 0, h_lo, bufs[0]) if acc_h is not None else None
            if col is not None and col is not bufs[0]:
                np.copyto(bufs[0], col)
                col = bufs[0]
            acc_w = shift(acc_w, 1, 1, bufs[1]) if acc_w is not None else None
            acc_w = meet(col, acc_w, bufs[1])
            if acc_w is bufs[0]:
                np.copyto(bufs[1], acc_w)
                acc_w = bufs[1]
        result = self._result
        if acc_w is None:
            result.fill(_EMPTY16)
            return result
        acc_w = shift(acc_w, 1, w_lo, bufs[1])
        np.copyto(result, acc_w)
        return result

    def _expand_into(self, canvas: np.ndarray, x0, y0, x1, y1, keys) -> None:
        """Fill the (rare) rectangles outside the size classes pixel by pixel, vectorised."""
        x0 = np.maximum(x0.astype(np.int64), 0)
        y0 = np.maximum(y0.astype(np.int64), 0)
        x1 = np.minimum(x1.astype(np.int64), self.width - 1)
        y1 = np.minimum(y1.astype(np.int64), self.height - 1)
        w = x1 - x0 + 1
        h = y1 - y0 + 1
        ok = (w > 0) & (h > 0)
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
        view = canvas.reshape(-1)
        np.minimum.at(view, flat, keys[rid])

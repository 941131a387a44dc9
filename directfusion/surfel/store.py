"""Capacity-managed struct of arrays of surfels, grouped into spatially coherent blocks.

Rows of every field array are grouped into blocks of ``block_size`` consecutive rows. Space is
divided into cubic *chunks* (``morton_cell * 2**chunk_levels`` on a side); every block belongs to
one chunk, and new surfels, sorted along a Morton (Z-order) curve, are appended to the open block
of their chunk (then to fresh or recycled blocks). So a block's surfels lie in one small region,
and each block keeps the bounding box of its live surfels' centres:
:meth:`SurfelStore.blocks_in_frustum` tests those boxes against a camera frustum, so finding the
surfels that can be visible touches block boxes, never the surfels of the rest of the map.

Removal only clears the ``alive`` flag. A full block whose live count falls below a threshold is
*compacted*: its live surfels are re-appended to their chunk's open block and the block goes back
on the free list. Capacity doubles when the free list is empty (amortised O(1) growth; no
per-frame copy of the map).

Row indices are only valid until the next :meth:`append` or :meth:`compact` call.

Memory layout: the fields fusion reads every frame are packed four 32-bit words to a 16-byte
*group* (``GROUPS``: position + confidence, normal + last tick, colour + radius), each group an
``(capacity, 4)`` float32 array (the tick as int32 bits). :meth:`gather` / :meth:`scatter` move a
group of many rows with one 16-byte-element gather / scatter (numpy's fast path), about three
times faster than gathering the four words from separate arrays. ``fields[name]`` are views into
the groups (``(3, capacity)`` / ``(capacity,)``, strided), so per-field access works as for
separate arrays (through :meth:`take` / :meth:`put` for many rows). ``init_tick``, ``anchor``
and ``alive`` are separate arrays.
"""

from __future__ import annotations

import numpy as np

from directfusion.jit import kernel

__all__ = ["SurfelStore", "FIELDS", "GROUPS", "morton_order"]

#: field name -> (dtype, leading shape). Vectors are stored component first, ``(3, capacity)``:
#: per-component arithmetic on contiguous rows is far faster than ``(N, 3)`` matrix products.
FIELDS: dict[str, tuple[np.dtype, tuple[int, ...]]] = {
    "position": (np.dtype(np.float32), (3,)),
    "normal": (np.dtype(np.float32), (3,)),
    "color": (np.dtype(np.float32), (3,)),
    "radius": (np.dtype(np.float32), ()),
    "confidence": (np.dtype(np.float32), ()),
    "init_tick": (np.dtype(np.int32), ()),
    "last_tick": (np.dtype(np.int32), ()),
    "anchor": (np.dtype(np.int32), ()),
    "alive": (np.dtype(bool), ()),
}

#: group -> its fields (a vector's three words then a scalar), see the module doc
GROUPS: dict[str, tuple[str, str]] = {"pc": ("position", "confidence"), "nt": ("normal", "last_tick"),
                                      "cr": ("color", "radius")}
_IN_GROUP = {f: (g, k) for g, fs in GROUPS.items() for k, f in enumerate(fs)}


@kernel
def _spread21(x):
    """The low 21 bits of ``x`` (uint64) spread so that there are two zero bits between each."""
    x &= np.uint64(0x1FFFFF)
    x = (x | (x << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
    x = (x | (x << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
    x = (x | (x << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    x = (x | (x << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    x = (x | (x << np.uint64(2))) & np.uint64(0x1249249249249249)
    return x


@kernel
def _radix_argsort(keys):
    """The stable argsort of uint64 ``keys`` (equal keys keep their order): a least significant
    digit radix sort, 11 bits a pass, skipping the passes whose digit is the same for every key
    (most of them: the new surfels of one frame lie in a few metres, a small part of the key
    range), so it costs a few passes over the keys instead of a comparison sort's log n."""
    n = keys.shape[0]
    bits, passes = 11, 6
    mask = np.uint64((1 << bits) - 1)
    hist = np.zeros((passes, 1 << bits), np.int64)
    for i in range(n):
        k = keys[i]
        for p in range(passes):
            hist[p, np.int64((k >> np.uint64(bits * p)) & mask)] += 1
    order = np.arange(n)
    tmp = np.empty(n, np.int64)
    pos = np.empty(1 << bits, np.int64)
    for p in range(passes):
        shift = np.uint64(bits * p)
        if n == 0 or hist[p, np.int64((keys[0] >> shift) & mask)] == n:
            continue
        start = 0
        for b in range(1 << bits):
            pos[b] = start
            start += hist[p, b]
        for i in range(n):
            j = order[i]
            d = np.int64((keys[j] >> shift) & mask)
            tmp[pos[d]] = j
            pos[d] += 1
        order, tmp = tmp, order
    return order


@kernel
def morton_order(pc, cell, chunk_shift):
    """Z-order of new surfels and their runs per chunk, in one pass plus a sort.

    ``pc`` ``(n, 4)`` float32 (position + confidence words, C order), ``cell`` the Morton cube
    side (m), ``chunk_shift`` the key bits below a chunk (``3 chunk_levels``). A point's key
    interleaves the bits of its cube coordinates ``floor(p / cell) + 2**20`` (float64 division,
    clipped to 21 bits; x lowest). Returns ``(keys (n,) uint64, order (n,) int64, chunks (k,)
    int64, counts (k,) int64)``: ``order`` sorts the keys stably (ties keep input order; :func:`_radix_argsort`), and the
    sorted surfels fall into ``k`` runs of equal chunk key ``key >> chunk_shift``, in that order.
    One compiled loop instead of some twenty numpy passes and their temporaries per frame.
    """
    n = pc.shape[0]
    keys = np.empty(n, np.uint64)
    for i in range(n):
        key = np.uint64(0)
        for a in range(3):
            q = np.int64(np.floor(np.float64(pc[i, a]) / cell)) + np.int64(1 << 20)
            q = min(max(q, np.int64(0)), np.int64((1 << 21) - 1))
            key |= _spread21(np.uint64(q)) << np.uint64(a)
        keys[i] = key
    order = _radix_argsort(keys)
    shift = np.uint64(chunk_shift)
    chunks = np.empty(n, np.int64)
    counts = np.empty(n, np.int64)
    k = 0
    for i in range(n):
        c = np.int64(keys[order[i]] >> shift)
        if k == 0 or c != chunks[k - 1]:
            chunks[k] = c
            counts[k] = 0
            k += 1
        counts[k - 1] += 1
    return keys, order, chunks[:k], counts[:k]


@kernel
def _alive_rows(alive, blocks, fill):
    """The live rows of ``blocks`` in block order and each block's first index in them, in one
    scan of the blocks' filled rows (``alive`` ``(n_blocks, B)``; rows past a block's fill are
    never alive), instead of a ``(k, B)`` copy of the flags, a flatnonzero and a repeat."""
    B = alive.shape[1]
    total = 0
    for b in blocks:
        total += fill[b]
    rows = np.empty(total, np.int64)
    seg = np.empty(len(blocks), np.int64)
    k = 0
    for i in range(len(blocks)):
        b = blocks[i]
        seg[i] = k
        base = b * B
        for r in range(fill[b]):
            rows[k] = base + r
            k += alive[b, r]
    return rows[:k], seg


class SurfelStore:
    """Struct of arrays (``FIELDS``) in blocks of ``block_size`` rows, with per-block bounds."""

    def __init__(self, block_size: int = 512, initial_blocks: int = 256, morton_cell: float = 0.05,
                 chunk_levels: int = 3):
        self.B = int(block_size)
        self.morton_cell = float(morton_cell)
        self.chunk_shift = 3 * int(chunk_levels)  # key bits below a chunk
        self.chunk_open: dict[int, int] = {}  # chunk key -> its open block
        self.block_chunk = np.zeros(0, np.int64)  # chunk key of each block (-1: free)
        self.n_blocks_cap = 0
        self.n_blocks_used = 0  # blocks ever handed out (ids < this)
        self.fields: dict[str, np.ndarray] = {}
        self.fill = np.zeros(0, np.int32)  # rows written in each block
        self.alive_count = np.zeros(0, np.int32)
        self.bmin = np.zeros((0, 3), np.float32)
        self.bmax = np.zeros((0, 3), np.float32)
        self.free_blocks: list[int] = []
        self.n_alive = 0
        self._sweep_next = 0
        self._grow(max(1, int(initial_blocks)))

    # -- capacity ---------------------------------------------------------------------------
    @property
    def capacity(self) -> int:
        return self.n_blocks_cap * self.B

    @property
    def nbytes(self) -> int:
        blocks = self.fill.nbytes + self.alive_count.nbytes + self.bmin.nbytes + self.bmax.nbytes
        own = sum(a.nbytes for name, a in self.fields.items() if name not in _IN_GROUP)
        return int(sum(a.nbytes for a in self.groups.values()) + own + blocks)

    def _grow(self, n_blocks: int) -> None:
        old = self.n_blocks_cap
        new = max(n_blocks, 2 * old)
        rows = new * self.B
        groups = {}
        for g in GROUPS:
            arr = np.zeros((rows, 4), np.float32)
            if old:
                arr[: old * self.B] = self.groups[g]
            groups[g] = arr
        fields = {}
        for name, (dt, shape) in FIELDS.items():
            if name in _IN_GROUP:
                continue
            arr = np.zeros(shape + (rows,), dt)
            if old:
                arr[..., : old * self.B] = self.fields[name]
            fields[name] = arr
        self.groups = groups
        self._views(fields)
        self.fill = np.concatenate([self.fill, np.zeros(new - old, np.int32)])
        self.alive_count = np.concatenate([self.alive_count, np.zeros(new - old, np.int32)])
        self.bmin = np.concatenate([self.bmin, np.full((new - old, 3), np.inf, np.float32)])
        self.bmax = np.concatenate([self.bmax, np.full((new - old, 3), -np.inf, np.float32)])
        self.block_chunk = np.concatenate([self.block_chunk, np.full(new - old, -1, np.int64)])
        self.n_blocks_cap = new

    def _views(self, fields: dict[str, np.ndarray]) -> None:
        """``fields`` (the separate arrays) plus views of the grouped fields, in ``FIELDS`` order."""
        self._g128 = {g: a.view(np.complex128).reshape(len(a)) for g, a in self.groups.items()}
        out = {}
        for name, (dt, shape) in FIELDS.items():
            if name in _IN_GROUP:
                a = self.groups[_IN_GROUP[name][0]]
                if dt == np.int32:
                    a = a.view(np.int32)
                out[name] = a[:, 0:3].T if shape else a[:, 3]
            else:
                out[name] = fields[name]
        self.fields = out

    def __getstate__(self):
        d = self.__dict__.copy()
        d["fields"] = {k: v for k, v in self.fields.items() if k not in _IN_GROUP}
        d.pop("_g128", None)
        return d

    def __setstate__(self, d):
        fields = d.pop("fields")
        self.__dict__.update(d)
        self._views(fields)

    def _take_blocks(self, k: int) -> np.ndarray:
        """``k`` empty blocks: recycled ones first, then fresh ones (growing once if needed)."""
        fb = self.free_blocks
        got = fb[len(fb) - min(k, len(fb)):]
        del fb[len(fb) - len(got):]
        need = k - len(got)
        if self.n_blocks_used + need > self.n_blocks_cap:
            self._grow(self.n_blocks_used + need)
        ids = np.concatenate([np.asarray(got[::-1], np.int64),
                              np.arange(self.n_blocks_used, self.n_blocks_used + need, dtype=np.int64)])
        self.n_blocks_used += need
        self.fill[ids] = 0
        self.alive_count[ids] = 0
        self.bmin[ids] = np.inf
        self.bmax[ids] = -np.inf
        return ids

    def _allocate_many(self, chunks: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Fresh rows for ``counts[i]`` surfels in each of the distinct ``chunks`` (in that order):
        the rest of each chunk's open block, then new blocks. Vectorised over chunks and blocks.

        Returns ``(rows, seg_start, seg_block)``: the rows are runs (segments) within one block
        each; ``seg_start`` indexes their first row in ``rows``, ``seg_block`` is their block."""
        B = self.B
        ob = np.fromiter((self.chunk_open.get(c, -1) for c in chunks.tolist()), np.int64, len(chunks))
        fill_ob = np.where(ob >= 0, self.fill[np.maximum(ob, 0)], B).astype(np.int64)
        first = np.minimum(counts, B - fill_ob)
        rest = counts - first
        nnew = -(-rest // B)
        new = self._take_blocks(int(nnew.sum()))
        nb_chunk = np.repeat(np.arange(len(chunks)), nnew)  # chunk (index) of each new block
        rank = np.arange(len(new)) - np.repeat(np.cumsum(nnew) - nnew, nnew)
        nb_len = np.minimum(B, rest[nb_chunk] - rank * B)
        # segments (first parts, then new blocks) ordered by chunk, first parts first
        hf = np.flatnonzero(first > 0)
        seg_chunk = np.concatenate([hf, nb_chunk])
        seg_base = np.concatenate([ob[hf] * B + fill_ob[hf], new * B])
        seg_len = np.concatenate([first[hf], nb_len])
        o = np.argsort(seg_chunk, kind="stable")
        seg_base, seg_len = seg_base[o], seg_len[o]
        total = int(seg_len.sum())
        seg_start = np.cumsum(seg_len) - seg_len
        rows = np.arange(total, dtype=np.int64) + np.repeat(seg_base - seg_start, seg_len)
        self.fill[ob[hf]] += first[hf].astype(np.int32)
        self.fill[new] = nb_len.astype(np.int32)
        self.block_chunk[new] = chunks[nb_chunk]
        if len(new):
            last = np.cumsum(nnew) - 1  # the last new block of each chunk that got some
            for i in np.flatnonzero(nnew).tolist():
                self.chunk_open[int(chunks[i])] = int(new[last[i]])
        return rows, seg_start, seg_base // B

    # -- field access -----------------------------------------------------------------------
    def gather(self, group: str, rows: np.ndarray) -> np.ndarray:
        """The ``(M, 4)`` float32 words of ``group`` (see ``GROUPS``) of ``rows`` (a copy, one gather)."""
        return np.take(self._g128[group], rows).view(np.float32).reshape(len(rows), 4)

    def scatter(self, group: str, rows: np.ndarray, words: np.ndarray) -> None:
        """Write ``(M, 4)`` float32 words (C order) of ``group`` into ``rows`` (unique; one scatter)."""
        w = np.ascontiguousarray(words, np.float32)
        self._g128[group][rows] = w.view(np.complex128).reshape(len(rows))

    def take(self, name: str, rows: np.ndarray) -> np.ndarray:
        """Field values of ``rows``: ``(3, M)`` for vectors, ``(M,)`` for scalars (contiguous copies)."""
        if name in _IN_GROUP:
            g, k = _IN_GROUP[name]
            w = self.gather(g, rows)
            if FIELDS[name][0] == np.int32:
                w = w.view(np.int32)
            return np.ascontiguousarray(w[:, 0:3].T if k == 0 else w[:, 3])
        return np.take(self.fields[name], rows, axis=-1)

    def put(self, name: str, rows: np.ndarray, values: np.ndarray) -> None:
        """Write field values ``(3, M)`` / ``(M,)`` into ``rows`` (unique)."""
        a = self.fields[name]
        dt = a.dtype
        if a.ndim == 2:
            for k in range(a.shape[0]):
                a[k][rows] = np.asarray(values[k], dt)
        else:
            a[rows] = np.asarray(values, dt)

    # -- writing ----------------------------------------------------------------------------
    def append(self, values: dict[str, np.ndarray]) -> np.ndarray:
        """Append surfels given as field arrays (``(3, n)`` / ``(n,)``; ``alive`` is set); returns rows.

        The new surfels are written in Morton order of their positions.
        """
        n = values["position"].shape[1]
        if n == 0:
            return np.zeros(0, np.int64)
        words = {}
        for g, (vec, sc) in GROUPS.items():
            w = np.empty((n, 4), np.float32)
            w[:, 0:3] = np.asarray(values[vec]).T
            (w.view(np.int32) if FIELDS[sc][0] == np.int32 else w)[:, 3] = values[sc]
            words[g] = w
        return self.append_words(words, {k: v for k, v in values.items() if k not in _IN_GROUP and k != "alive"})

    def append_words(self, words: dict[str, np.ndarray], other: dict[str, np.ndarray]) -> np.ndarray:
        """Append surfels given as their word groups (``words[g]`` ``(n, 4)`` float32 for every
        group of ``GROUPS``) and the other fields (``init_tick``, ``anchor``: ``(n,)`` or one value
        for all); returns the rows (Morton order of the positions, see :meth:`append`)."""
        n = len(words["pc"])
        if n == 0:
            return np.zeros(0, np.int64)
        _, order, chunks, counts = morton_order(np.ascontiguousarray(words["pc"], np.float32), self.morton_cell,
                                                self.chunk_shift)
        rows, seg, ub = self._allocate_many(chunks, counts)
        for g in GROUPS:  # one scatter per group
            w = np.take(np.ascontiguousarray(words[g]).view(np.complex128).reshape(n), order)
            self._g128[g][rows] = w
            if g == "pc":
                p = w.view(np.float32).reshape(n, 4)[:, 0:3].T
        for name in FIELDS:
            if name != "alive" and name not in _IN_GROUP:
                v = other[name]
                self.put(name, rows, np.take(v, order, axis=-1) if np.ndim(v) else v)
        self.fields["alive"][rows] = True
        self.n_alive += n
        # per block (each segment of the rows lies in one block, and each block in one segment)
        self.alive_count[ub] += np.diff(np.r_[seg, n]).astype(np.int32)
        self.bmin[ub] = np.minimum(self.bmin[ub], np.minimum.reduceat(p, seg, axis=1).T)
        self.bmax[ub] = np.maximum(self.bmax[ub], np.maximum.reduceat(p, seg, axis=1).T)
        return rows

    def remove(self, rows: np.ndarray, unique: bool = False) -> int:
        """Mark live ``rows`` dead (rows given twice count once, unless ``unique`` promises there are
        no repeats); returns how many died."""
        rows = np.asarray(rows, np.int64)
        if not len(rows):
            return 0
        if not unique:
            rows = np.unique(rows)
        rows = rows[self.fields["alive"][rows]]
        self.fields["alive"][rows] = False
        blocks = rows // self.B
        if len(rows) > 64:  # a histogram over the blocks in use beats ufunc.at on many rows
            n = int(blocks.max()) + 1
            self.alive_count[:n] -= np.bincount(blocks, minlength=n).astype(np.int32)
        else:
            np.subtract.at(self.alive_count, blocks, 1)
        self.n_alive -= len(rows)
        return int(len(rows))

    # -- queries ----------------------------------------------------------------------------
    def used_blocks(self) -> np.ndarray:
        """Ids of blocks holding at least one live surfel."""
        return np.flatnonzero(self.alive_count[: self.n_blocks_used] > 0)

    def blocks_in_frustum(self, planes: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Ids of live blocks whose bounds (grown by ``margin``) are not outside any plane.

        ``planes`` ``(P, 4)``: ``(n, d)`` with inside ``n . x + d >= 0`` (world frame).
        """
        ids = self.used_blocks()
        if not len(ids):
            return ids
        lo, hi = self.bmin[ids].astype(np.float64), self.bmax[ids].astype(np.float64)
        c = 0.5 * (lo + hi)  # centres (k, 3)
        h = 0.5 * (hi - lo) + margin  # half sizes
        P = np.asarray(planes, np.float64)
        N, A = P[:, :3].T, np.abs(P[:, :3]).T  # (3, P)
        # each plane's distance of the box's most-inside corner: (k, P), all planes at once
        s = c[:, 0:1] * N[0] + c[:, 1:2] * N[1]
        s += c[:, 2:3] * N[2]
        s += P[:, 3]
        s += h[:, 0:1] * A[0]
        s += h[:, 1:2] * A[1]
        s += h[:, 2:3] * A[2]
        return ids[(s >= 0).all(axis=1)]

    def rows_of(self, blocks: np.ndarray, alive_only: bool = True, segments: bool = True):
        """Rows of ``blocks`` in block order, and the start of each block's segment in them.

        Returns ``(rows (M,), seg_start (len(blocks),))`` (``seg_start`` is None unless
        ``segments``); with ``alive_only`` dead rows are dropped (a block without live rows then has
        an empty segment).
        """
        blocks = np.asarray(blocks, np.int64)
        if alive_only:
            rows, seg = _alive_rows(self.fields["alive"].reshape(-1, self.B), blocks, self.fill)
            return rows, (seg if segments else None)
        f = self.fill[blocks].astype(np.int64)
        total = int(f.sum())
        if total == 0:
            return np.zeros(0, np.int64), (np.zeros(len(blocks), np.int64) if segments else None)
        ends = np.cumsum(f)
        rows = np.arange(total, dtype=np.int64)
        rows += np.repeat(blocks * self.B - (ends - f), f)
        return rows, (ends - f if segments else None)

    def all_rows(self) -> np.ndarray:
        """Every live row (touches the whole map: for export and corrections, not per frame)."""
        n = self.n_blocks_used * self.B
        return np.flatnonzero(self.fields["alive"][:n])

    def sweep(self, k: int) -> np.ndarray:
        """The next ``k`` block ids in round-robin order (maintenance outside the view)."""
        if self.n_blocks_used == 0 or k <= 0:
            return np.zeros(0, np.int64)
        k = min(k, self.n_blocks_used)
        ids = (self._sweep_next + np.arange(k)) % self.n_blocks_used
        self._sweep_next = int((self._sweep_next + k) % self.n_blocks_used)
        return ids.astype(np.int64)

    # -- bounds and compaction --------------------------------------------------------------
    def refresh_bounds(self, blocks: np.ndarray, rows: np.ndarray | None = None, seg: np.ndarray | None = None) -> None:
        """Recompute the bounds of ``blocks`` from their live rows (as :meth:`rows_of` gives them)."""
        blocks = np.asarray(blocks, np.int64)
        if not len(blocks):
            return
        if rows is None or seg is None:
            rows, seg = self.rows_of(blocks)
        counts = np.diff(np.r_[seg, len(rows)])
        has = counts > 0
        self.bmin[blocks[~has]] = np.inf
        self.bmax[blocks[~has]] = -np.inf
        if has.any():
            p = self.take("position", rows)
            st = seg[has]
            self.bmin[blocks[has]] = np.minimum.reduceat(p, st, axis=1).T
            self.bmax[blocks[has]] = np.maximum.reduceat(p, st, axis=1).T

    def grow_bounds(self, rows: np.ndarray, positions) -> None:
        """Extend block bounds to new ``positions`` (``(3, n)``, or 3 component arrays) of increasing ``rows``."""
        self.extend_bounds(*self.block_bounds(rows, positions))

    def block_bounds(self, rows: np.ndarray, positions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The blocks of increasing ``rows`` and the bounds ``(k, 3)`` of ``positions`` (``(3, n)``,
        or 3 component arrays) in each: ``(blocks, lo, hi)``, for :meth:`extend_bounds` (reads
        nothing of the store: it may run in another thread)."""
        if not len(rows):
            return np.zeros(0, np.int64), np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
        blocks = rows // self.B
        starts = np.flatnonzero(np.r_[True, blocks[1:] != blocks[:-1]])
        P = positions if isinstance(positions, np.ndarray) and positions.ndim == 2 else np.stack(positions)
        return blocks[starts], np.minimum.reduceat(P, starts, axis=1).T, np.maximum.reduceat(P, starts, axis=1).T

    def extend_bounds(self, blocks: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
        """Grow the bounds of distinct ``blocks`` to contain boxes ``lo``/``hi`` ``(k, 3)``."""
        self.bmin[blocks] = np.minimum(self.bmin[blocks], lo)
        self.bmax[blocks] = np.maximum(self.bmax[blocks], hi)

    def refresh_all_bounds(self) -> None:
        self.refresh_bounds(np.arange(self.n_blocks_used))

    def compact(self, blocks: np.ndarray, below: float) -> int:
        """Empty the full, non-open ``blocks`` with fewer than ``below * block_size`` live surfels.

        Their live surfels move to their chunks' open blocks; the blocks are recycled. Returns
        surfels moved.
        """
        blocks = np.asarray(blocks, np.int64)
        if not len(blocks):
            return 0
        sel = blocks[(self.fill[blocks] == self.B) & (self.alive_count[blocks] < below * self.B)]
        if len(sel) > 1:
            sel = np.unique(sel)
        # not a chunk's open block (few candidates: a dict look-up each)
        open_of = self.chunk_open.get
        sel = np.array([b for b, c in zip(sel.tolist(), self.block_chunk[sel].tolist()) if open_of(c) != b], np.int64)
        if not len(sel):
            return 0
        rows, _ = self.rows_of(sel)
        words = {g: self.gather(g, rows) for g in GROUPS}
        other = {name: self.take(name, rows) for name in FIELDS if name not in _IN_GROUP and name != "alive"}
        self.fields["alive"][rows] = False
        self.n_alive -= len(rows)
        for b in sel.tolist():
            self.fill[b] = 0
            self.alive_count[b] = 0
            self.block_chunk[b] = -1
            self.bmin[b] = np.inf
            self.bmax[b] = -np.inf
            self.free_blocks.append(b)
        if len(rows):
            self.append_words(words, other)
        return int(len(rows))

"""The block-structured surfel store: Morton order, growth, removal, frustum culling, compaction."""

from __future__ import annotations

import numpy as np
import pytest

from directfusion.surfel.map import frustum_planes
from directfusion.surfel.store import FIELDS, SurfelStore, morton_order


def _values(pos: np.ndarray, tag: int = 0) -> dict[str, np.ndarray]:
    n = pos.shape[1]
    return {
        "position": pos.astype(np.float32),
        "normal": np.tile(np.float32([[0], [0], [-1]]), (1, n)),
        "color": np.full((3, n), 7, np.float32),
        "radius": np.full(n, 0.01, np.float32),
        "confidence": np.arange(n, dtype=np.float32),
        "init_tick": np.full(n, tag, np.int32),
        "last_tick": np.full(n, tag, np.int32),
        "anchor": np.full(n, tag, np.int32),
    }


def _naive_morton(q: np.ndarray) -> np.ndarray:
    out = np.zeros(len(q), np.uint64)
    for bit in range(21):
        for axis in range(3):
            out |= ((q[:, axis].astype(np.uint64) >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit + axis)
    return out


def _spread_bits(x: np.ndarray) -> np.ndarray:
    x = x & np.uint64(0x1FFFFF)
    x = (x | (x << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
    x = (x | (x << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
    x = (x | (x << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    x = (x | (x << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    x = (x | (x << np.uint64(2))) & np.uint64(0x1249249249249249)
    return x


_SPREAD11 = _spread_bits(np.arange(1 << 11, dtype=np.uint64))


def _numpy_morton_order(pc: np.ndarray, cell: float, chunk_shift: int):
    """The numpy chain morton_order replaced (the reference it must match bit for bit)."""
    q = np.floor(np.asarray(pc[:, 0:3].T, dtype=np.float64) / cell).astype(np.int64)
    q += 1 << 20
    np.clip(q, 0, (1 << 21) - 1, out=q)
    sp = np.take(_SPREAD11, q >> 11)
    sp <<= np.uint64(33)
    q &= 0x7FF
    sp |= np.take(_SPREAD11, q)
    sp[1] <<= np.uint64(1)
    sp[2] <<= np.uint64(2)
    sp[0] |= sp[1]
    sp[0] |= sp[2]
    keys = sp[0]
    order = np.argsort(keys, kind="stable")
    chunks = (np.take(keys, order) >> np.uint64(chunk_shift)).astype(np.int64)
    starts = np.flatnonzero(np.r_[True, chunks[1:] != chunks[:-1]])
    counts = np.diff(np.r_[starts, len(keys)])
    return keys, order, np.take(chunks, starts), counts


def _pc(pts: np.ndarray) -> np.ndarray:
    pc = np.zeros((pts.shape[1], 4), np.float32)
    pc[:, 0:3] = pts.T
    return pc


def test_morton_order_matches_numpy_reference():
    rng = np.random.default_rng(1)
    # spread points, clustered points with many equal keys (ties keep their input order), points
    # beyond the 21-bit range on both sides (clipped), cube faces exactly
    sets = [rng.uniform(-5, 5, (3, 5000)), rng.normal(0, 0.03, (3, 3000)).round(2),
            rng.uniform(-1e6, 1e6, (3, 500)), np.float32([[0, 0.05, -0.05, 0.1], [0.05, 0, 0, -0.1], [0] * 4])]
    for pts in sets:
        pc = _pc(pts)
        for cell, shift in ((0.05, 9), (0.013, 3), (0.5, 0)):
            got, want = morton_order(pc, cell, shift), _numpy_morton_order(pc, cell, shift)
            for g, w in zip(got, want):
                assert g.dtype == w.dtype and np.array_equal(g, w)
    assert [len(a) for a in morton_order(_pc(np.zeros((3, 0))), 0.05, 9)] == [0, 0, 0, 0]


def test_morton_keys_interleave_bits():
    rng = np.random.default_rng(1)
    pts = rng.uniform(-5, 5, (3, 500))
    cell = 0.05
    pc = _pc(pts)
    q = (np.floor(pc[:, 0:3].astype(np.float64) / cell).astype(np.int64) + (1 << 20))
    keys, order, chunks, counts = morton_order(pc, cell, 9)
    assert np.array_equal(keys, _naive_morton(q))
    assert np.all(np.diff(keys[order].astype(np.float64)) >= 0) and counts.sum() == 500
    # points in one cell share a key; the order is a Z-curve (x bit lowest)
    k = morton_order(_pc(np.array([[0.01, 0.02, 0.06, 0.0], [0.0, 0.01, 0.0, 0.06], [0.0, 0.0, 0.0, 0.0]])), cell, 9)[0]
    assert k[0] == k[1] and k[2] == k[0] + 1 and k[3] == k[0] + 2


def test_append_grow_remove_round_trip():
    rng = np.random.default_rng(2)
    st = SurfelStore(block_size=64, initial_blocks=2)
    pos = rng.uniform(-1, 1, (3, 1000))
    rows = st.append(_values(pos, 3))
    assert st.n_alive == 1000 and st.capacity >= 1000 and st.n_blocks_cap >= 16  # grew geometrically
    assert len(np.unique(rows)) == 1000
    # what went in comes out (in Morton order): compare as sets of rows
    got = st.take("position", st.all_rows()).T
    assert np.allclose(np.sort(got, axis=0), np.sort(pos.T.astype(np.float32), axis=0))
    assert (st.fields["anchor"][st.all_rows()] == 3).all()
    assert st.alive_count.sum() == 1000
    # every block lies in one 0.4 m chunk
    ext = (st.bmax[: st.n_blocks_used] - st.bmin[: st.n_blocks_used]).max(axis=1)
    assert ext.max() < 0.4
    dead = st.all_rows()[::3]
    assert st.remove(np.concatenate([dead, dead[:5]])) == len(dead)  # duplicates count once
    assert st.remove(dead) == 0
    assert st.n_alive == 1000 - len(dead) and st.alive_count.sum() == st.n_alive
    blocks = st.used_blocks()
    r, seg = st.rows_of(blocks)
    assert len(r) == st.n_alive and st.fields["alive"][r].all()
    assert np.array_equal(seg, np.r_[0, np.cumsum(st.alive_count[blocks])[:-1]])


def test_blocks_in_frustum_never_misses_a_visible_surfel(intr):
    rng = np.random.default_rng(3)
    st = SurfelStore(block_size=32, initial_blocks=4)
    pos = rng.uniform(-6, 6, (3, 20000))
    st.append(_values(pos))
    T = np.eye(4)
    T[:3, 3] = [0.5, -0.2, 0.1]
    planes = frustum_planes(T, intr, 0.1, 4.0)
    blocks = st.blocks_in_frustum(planes)
    rows, _ = st.rows_of(blocks)
    # brute force: every surfel inside the frustum lies in a returned block
    P = st.take("position", st.all_rows()).astype(np.float64)
    inside = (planes[:, :3] @ P + planes[:, 3:4] >= 0).all(axis=0)
    assert inside.sum() > 100
    assert set(st.all_rows()[inside].tolist()) <= set(rows.tolist())
    # and the culling is effective: far fewer candidates than surfels
    assert len(rows) < 0.5 * st.n_alive
    # projected pixels of the inside points are in the image (the planes are the image borders)
    pc = P[:, inside] - T[:3, 3:4]
    uv = intr.project(pc.T)
    assert (uv[:, 0] >= -0.5).all() and (uv[:, 0] <= intr.width - 0.5).all()


def test_compaction_recycles_sparse_blocks_and_keeps_every_live_surfel():
    rng = np.random.default_rng(4)
    st = SurfelStore(block_size=64, initial_blocks=4)  # chunks of 0.4 m: all of these are in one
    st.append(_values(rng.uniform(0.0, 0.39, (3, 640)), 1))
    assert len(st.chunk_open) == 1 and st.n_blocks_used == 10
    used0 = st.n_blocks_used
    rows = st.all_rows()
    keep = rng.random(len(rows)) < 0.15
    st.remove(rows[~keep])
    before = {tuple(p) for p in st.take("position", st.all_rows()).T.tolist()}
    moved = st.compact(st.used_blocks(), below=0.25)
    assert moved > 0
    after = {tuple(p) for p in st.take("position", st.all_rows()).T.tolist()}
    assert after == before and st.n_alive == len(before)
    assert len(st.free_blocks) > 0
    # new surfels reuse the recycled blocks instead of growing
    st.append(_values(rng.uniform(0.0, 0.39, (3, 64 * len(st.free_blocks) // 2))))
    assert st.n_blocks_used == used0
    for name, (dt, shape) in FIELDS.items():
        assert st.fields[name].dtype == dt and st.fields[name].shape[:-1] == shape


def test_bounds_follow_updates():
    st = SurfelStore(block_size=16, initial_blocks=2)
    st.append(_values(np.zeros((3, 16))))
    rows = st.all_rows()
    assert np.allclose(st.bmin[0], 0) and np.allclose(st.bmax[0], 0)
    newp = np.zeros((3, 16), np.float32)
    newp[0, 3] = 2.0
    st.put("position", rows, newp)
    st.grow_bounds(rows, newp)
    assert st.bmax[0, 0] == pytest.approx(2.0)
    st.remove(rows[3:4])
    st.refresh_bounds(np.array([0]))
    assert st.bmax[0, 0] == pytest.approx(0.0)
    st.remove(rows)
    st.refresh_bounds(np.array([0]))
    assert np.isinf(st.bmin[0]).all() and len(st.used_blocks()) == 0


def test_sweep_cycles_through_blocks():
    st = SurfelStore(block_size=8, initial_blocks=1)
    st.append(_values(np.random.default_rng(0).uniform(-1, 1, (3, 40))))
    seen = np.concatenate([st.sweep(2) for _ in range(st.n_blocks_used)])
    assert set(seen.tolist()) == set(range(st.n_blocks_used))


def test_rows_of_matches_the_alive_flags_after_churn():
    rng = np.random.default_rng(5)
    st = SurfelStore(block_size=32, initial_blocks=2, morton_cell=0.05, chunk_levels=1)
    for _ in range(12):
        st.append(_values(rng.uniform(-0.5, 0.5, (3, int(rng.integers(10, 200))))))
        rows = st.all_rows()
        st.remove(rows[rng.random(len(rows)) < 0.4])
        st.compact(st.used_blocks(), below=0.5)
        blocks = np.arange(st.n_blocks_used)
        rows, seg = st.rows_of(blocks)
        alive = st.fields["alive"][: st.n_blocks_used * st.B].reshape(-1, st.B)
        expect = np.flatnonzero(alive)
        np.testing.assert_array_equal(rows, expect)
        np.testing.assert_array_equal(seg, np.searchsorted(expect, blocks * st.B))
        sub = blocks[::3]
        np.testing.assert_array_equal(st.rows_of(sub, segments=False)[0], expect[np.isin(expect // st.B, sub)])
        assert (st.alive_count[: st.n_blocks_used] == alive.sum(axis=1)).all()


def test_appends_keep_every_block_in_one_chunk_and_fill_blocks_in_order():
    rng = np.random.default_rng(11)
    st = SurfelStore(block_size=16, initial_blocks=1, morton_cell=0.05, chunk_levels=1)  # chunks of 0.1 m
    seen = 0
    for step in range(15):
        pts = rng.uniform(-0.3, 0.3, (3, int(rng.integers(1, 120))))
        rows = st.append(_values(pts, step))
        assert len(np.unique(rows)) == len(rows) and st.fields["alive"][rows].all()
        seen += len(rows)
        if step % 4 == 3:
            live = st.all_rows()
            st.remove(live[rng.random(len(live)) < 0.7])
            st.compact(st.used_blocks(), below=0.5)
        assert (st.fill[: st.n_blocks_used] <= st.B).all()
        # each block's live surfels lie in its chunk (0.1 m cube)
        for b in st.used_blocks().tolist():
            r, _ = st.rows_of(np.array([b]))
            q = np.floor(st.take("position", r) / 0.1)
            assert (q == q[:, :1]).all()
            # rows past the fill are never alive
            assert not st.fields["alive"][b * st.B + st.fill[b]: (b + 1) * st.B].any()
        # every open block is its chunk's and is not full or was just filled
        for c, b in st.chunk_open.items():
            assert st.block_chunk[b] == c
    assert st.n_alive == len(st.all_rows())

"""map_kernels: each kernel against the numpy code it replaced (kept here as the reference), bit for bit.

The kernels do the same float32 (and float64) operations in the same order as the numpy chains, so
the comparisons are exact (``array_equal``), not within a tolerance.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from directfusion.geometry import make_T, so3_exp
from directfusion.surfel import map_kernels as mk


def _rows4(words, idx):
    return np.take(words.view(np.complex128).reshape(len(words)), idx).view(np.float32).reshape(len(idx), 4)


def _words(rng, n, conf_levels=None):
    """(n, 4) pc words (points in front of a camera at the origin, confidences), nt words (unit
    normals, ticks as int32 bits), cr words (colour, radius)."""
    pc = np.empty((n, 4), np.float32)
    pc[:, 0:2] = rng.uniform(-2, 2, (n, 2))
    pc[:, 2] = rng.uniform(-0.5, 4, n)
    c = rng.uniform(0, 10, n) if conf_levels is None else rng.choice(conf_levels, n)
    pc[:, 3] = c
    nt = np.empty((n, 4), np.float32)
    v = rng.normal(size=(n, 3))
    nt[:, 0:3] = v / np.linalg.norm(v, axis=1, keepdims=True)
    nt.view(np.int32)[:, 3] = rng.integers(0, 50, n)
    cr = np.empty((n, 4), np.float32)
    cr[:, 0:3] = rng.uniform(0, 255, (n, 3))
    cr[:, 3] = rng.uniform(1e-3, 1e-2, n)
    return pc, nt, cr


def _project_ref(rows, pc_words, A3, Ws, Hs):
    pc = _rows4(pc_words, rows)
    A = np.zeros((4, 5), np.float32)
    A[:3] = A3
    A[3, 3] = 1
    uvz = cv2.transform(pc.reshape(len(rows), 1, 4), A).reshape(len(rows), 4)
    z = uvz[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        iz = np.float32(1.0) / z
        u = uvz[:, 0] * iz
        v = uvz[:, 1] * iz
    inb = (z > np.float32(1e-6)) & (u >= 0) & (u < Ws) & (v >= 0) & (v < Hs)
    sel = np.flatnonzero(inb)
    cell = np.take(v, sel).astype(np.int64) * Ws + np.take(u, sel).astype(np.int64)
    return sel, cell, np.take(z, sel), np.ascontiguousarray(pc[:, 3])


def _A(T, fx=262.5, fy=262.5, cx=159.5, cy=119.5):
    Rt = T[:3, :3].T
    q = -Rt @ T[:3, 3]
    A = np.zeros((3, 5))
    A[0, :3], A[0, 4] = fx * Rt[0] + (cx + 0.5) * Rt[2], fx * q[0] + (cx + 0.5) * q[2]
    A[1, :3], A[1, 4] = fy * Rt[1] + (cy + 0.5) * Rt[2], fy * q[1] + (cy + 0.5) * q[2]
    A[2, :3], A[2, 4] = Rt[2], q[2]
    return A.astype(np.float32)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_project_is_the_transform_and_grid_test_it_replaced(seed):
    rng = np.random.default_rng(seed)
    pc, nt, _ = _words(rng, 20000)
    rows = np.sort(rng.choice(20000, 15000, replace=False)).astype(np.int64)
    T = make_T(so3_exp(rng.normal(0, 0.2, 3)), rng.normal(0, 0.1, 3))
    A = _A(T)
    sel, cell, z, conf, last = mk.project(rows, pc, nt.view(np.int32), A, 320, 240)
    rsel, rcell, rz, rconf = _project_ref(rows, pc, A, 320, 240)
    assert len(sel) > 1000
    assert np.array_equal(sel, rsel) and np.array_equal(cell, rcell)
    assert np.array_equal(z, rz) and np.array_equal(conf, rconf)
    assert np.array_equal(last, nt.view(np.int32)[rows, 3])


def test_project_rows_of_an_empty_view():
    pc = np.zeros((4, 4), np.float32)
    out = mk.project(np.zeros(0, np.int64), pc, pc.view(np.int32), np.zeros((3, 5), np.float32), 320, 240)
    assert [len(a) for a in out] == [0] * 5


def _associate_ref(rows, sel, cell, z, conf_all, nt_words, z_far, z_near, z_free, mnt_words, cos_min, R, vmin, thr):
    """The numpy association of SurfelMap._fuse before the kernel."""
    Ng = len(z_far)
    best = np.full(Ng, -1, np.int64)
    matched = np.zeros(Ng, bool)
    nt_all = _rows4(nt_words, rows)
    front = z < np.take(z_far, cell)
    projected = int(np.count_nonzero(front))
    front &= z > np.take(z_near, cell)
    dj = np.flatnonzero(front)
    cdj = np.take(cell, dj)
    ns = _rows4(nt_all, np.take(sel, dj))
    mn = _rows4(mnt_words, cdj)
    cosang = ns[:, 0] * mn[:, 0]
    cosang += ns[:, 1] * mn[:, 1]
    cosang += ns[:, 2] * mn[:, 2]
    okm = np.flatnonzero(cosang > cos_min)
    okj, cok = np.take(dj, okm), np.take(cdj, okm)
    sok = np.take(sel, okj)
    key = np.take(conf_all, sok).view(np.int32).astype(np.int64)
    key <<= 32
    key |= okj
    np.maximum.at(best, cok, key)
    won = np.take(best, cok) == key
    wj = okj[won]
    matched[cok[won]] = True
    lost = sok[~won]
    vj = np.flatnonzero(z < np.take(z_free, cell))
    if len(vj):
        nv = _rows4(nt_all, np.take(sel, vj))
        nz = nv[:, 0] * R[0, 2] + nv[:, 1] * R[1, 2] + nv[:, 2] * R[2, 2]
        vj = vj[-nz > vmin]
    dup = lost[np.take(conf_all, lost) < thr] if len(wj) else np.zeros(0, np.int64)
    return projected, wj, matched, dup, vj


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_associate_is_the_numpy_association_it_replaced(seed):
    rng = np.random.default_rng(seed)
    n, Ng = 30000, 4000
    # few confidence levels: many ties for the winner of a cell (the later surfel wins)
    pc, nt, _ = _words(rng, n, conf_levels=np.float32([0.5, 1.0, 3.0, 6.0, 8.0]))
    rows = np.sort(rng.choice(n, 20000, replace=False)).astype(np.int64)
    sel = np.sort(rng.choice(len(rows), 15000, replace=False)).astype(np.int64)
    cell = rng.integers(0, Ng, len(sel)).astype(np.int64)
    cell[:Ng] = np.arange(Ng)  # each cell's measured normal is near its first surfel's (many consistent)
    d = rng.uniform(0.5, 3, Ng).astype(np.float32)
    gate = np.float32(0.05)
    has = rng.random(Ng) < 0.9
    ok = has & (rng.random(Ng) < 0.9)
    z_far = ((d + gate) * has).astype(np.float32)
    z_near = np.where(ok, d - gate, np.inf).astype(np.float32)
    z_free = ((d - 3 * gate) * has).astype(np.float32)
    z = (np.take(d, cell) + rng.normal(0, 0.1, len(sel))).astype(np.float32)
    mnt = np.zeros((Ng, 4), np.float32)
    v = nt[np.take(rows, sel[:Ng]), 0:3]
    mnt[:, 0:3] = v + rng.normal(0, 0.5, v.shape)
    mnt[:, 0:3] /= np.linalg.norm(mnt[:, 0:3], axis=1, keepdims=True)
    R = so3_exp(rng.normal(0, 1, 3)).astype(np.float32)
    cos_min, vmin, thr = np.float32(np.cos(np.radians(45))), np.float32(0.5), np.float32(6.0)
    conf_all = np.ascontiguousarray(pc[rows, 3])
    got = mk.associate(rows, sel, cell, z, conf_all.view(np.int32), conf_all, nt, z_far, z_near, z_free, mnt, cos_min,
                       np.ascontiguousarray(R[:, 2]), vmin, thr)
    ref = _associate_ref(rows, sel, cell, z, conf_all, nt, z_far, z_near, z_free, mnt, cos_min, R, vmin, thr)
    assert got[0] == ref[0]
    for a, b in zip(got[1:], ref[1:]):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    assert len(ref[1]) > 100 and len(ref[3]) > 10 and len(ref[4]) > 100  # every outcome occurs


def _blend_ref(pc_w, nt_w, cr_w, urows, mpc_w, mnt_w, mcr_w, cells, ratio, tick, thr, bmin, bmax, B):
    """SurfelMap._blend on copies, then the scatter and the bounds' extension, as before the kernel."""
    pc, nt, cr = (np.take(w.view(np.complex128).reshape(len(w)), urows).view(np.float32).reshape(len(urows), 4)
                  for w in (pc_w, nt_w, cr_w))
    mnt = _rows4(mnt_w, cells)
    mpc, mcr = _rows4(mpc_w, cells), _rows4(mcr_w, cells)
    c = pc[:, 3].copy()
    a = mpc[:, 3]
    cn = c + a
    w = a / cn
    w[mcr[:, 3] > ratio * cr[:, 3]] = 0
    W = cv2.merge([w, w, w, w]).reshape(len(w), 4)
    for x, meas in ((pc, mpc), (nt, mnt), (cr, mcr)):
        meas -= x
        meas *= W
        x += meas
    inv = np.float32(1) / np.maximum(np.sqrt(nt[:, 0] * nt[:, 0] + nt[:, 1] * nt[:, 1] + nt[:, 2] * nt[:, 2]),
                                     np.float32(1e-12))
    for k in range(3):
        nt[:, k] *= inv
    pc[:, 3] = cn
    nt.view(np.int32)[:, 3] = tick
    for words, new in ((pc_w, pc), (nt_w, nt), (cr_w, cr)):
        words[urows] = new
    blocks = urows // B
    starts = np.flatnonzero(np.r_[True, blocks[1:] != blocks[:-1]])
    P = pc[:, 0:3].T
    b = blocks[starts]
    bmin[b] = np.minimum(bmin[b], np.minimum.reduceat(P, starts, axis=1).T)
    bmax[b] = np.maximum(bmax[b], np.maximum.reduceat(P, starts, axis=1).T)
    return int(np.count_nonzero((c < thr) & (cn >= thr)))


@pytest.mark.parametrize("seed", [0, 1])
def test_blend_is_the_averaging_it_replaced(seed):
    rng = np.random.default_rng(seed)
    n, Ng, B = 8192, 3000, 512
    pc, nt, cr = _words(rng, n)
    mpc, mnt, mcr = _words(rng, Ng)
    mpc[:, 3] = rng.uniform(0.1, 1, Ng)
    mcr[:, 3] = rng.uniform(1e-3, 2e-2, Ng)  # some beyond the radius guard
    urows = np.sort(rng.choice(n, 2500, replace=False)).astype(np.int64)
    cells = rng.integers(0, Ng, len(urows)).astype(np.int64)
    bmin = rng.uniform(-3, 0, (n // B, 3)).astype(np.float32)
    bmax = rng.uniform(0, 3, (n // B, 3)).astype(np.float32)
    ratio, thr, tick = np.float32(1.5), np.float32(6.0), 77
    ref = [a.copy() for a in (pc, nt, cr, bmin, bmax)]
    n_ref = _blend_ref(*ref[:3], urows, mpc, mnt, mcr, cells, ratio, tick, thr, ref[3], ref[4], B)
    n_got = mk.blend(pc, nt, nt.view(np.int32), cr, urows, mpc, mnt, mcr, cells, ratio, tick, thr, bmin, bmax, B)
    assert n_got == n_ref
    for a, b in zip((pc, nt, cr, bmin, bmax), ref):
        assert np.array_equal(a, b)
    assert (nt.view(np.int32)[urows, 3] == tick).all()


def _move_ref(alive, anchor, pc_w, nt_w, n_rows, keys, Ts):
    """SurfelMap.apply_anchor_corrections' numpy path before the kernel; returns the rows moved."""
    rows = np.flatnonzero(alive[:n_rows])
    anc = anchor[rows]
    lo, hi = int(anc.min()), int(anc.max())
    use = (keys >= lo) & (keys <= hi)
    lut = np.full(hi - lo + 1, -1, np.int32)
    lut[keys[use] - lo] = np.flatnonzero(use)
    idx = np.take(lut, anc - lo)
    hit = np.flatnonzero(idx >= 0)
    rows, idx = np.take(rows, hit), np.take(idx, hit)
    coef = Ts[:, :3, :].reshape(len(Ts), 12)
    c = [np.take(coef[:, k], idx) for k in range(12)]
    pc, nt = _rows4(pc_w, rows), _rows4(nt_w, rows)
    p = pc[:, 0:3].T.astype(np.float64)
    n = nt[:, 0:3].T.astype(np.float64)
    for k in range(3):
        r0, r1, r2, t = c[4 * k: 4 * k + 4]
        pc[:, k] = r0 * p[0] + r1 * p[1] + r2 * p[2] + t
        nt[:, k] = r0 * n[0] + r1 * n[1] + r2 * n[2]
    pc_w[rows] = pc
    nt_w[rows] = nt
    return rows


def test_move_anchored_is_the_correction_it_replaced():
    rng = np.random.default_rng(5)
    n, B = 4096, 256
    pc, nt, _ = _words(rng, n)
    alive = rng.random(n) < 0.8
    anchor = rng.integers(-1, 40, n).astype(np.int32)
    keys = np.array([0, 3, 4, 17, 39, 55], np.int64)  # 55: no surfel anchored to it
    Ts = np.stack([make_T(so3_exp(rng.normal(0, 0.05, 3)), rng.normal(0, 0.05, 3)) for _ in keys])
    rp, rn = pc.copy(), nt.copy()
    n_rows = n - 512  # rows past the blocks in use are not looked at
    rows = _move_ref(alive, anchor, rp, rn, n_rows, keys, Ts)
    lo = int(keys[0])
    lut = np.full(int(keys[-1]) - lo + 1, -1, np.int64)
    lut[keys - lo] = np.arange(len(keys))
    moved, touched = mk.move_anchored(alive, anchor, pc, nt, n_rows, B, lo, lut,
                                      np.ascontiguousarray(Ts[:, :3, :].reshape(len(Ts), 12)))
    assert moved == len(rows) > 200
    assert np.array_equal(pc, rp) and np.array_equal(nt, rn)
    assert np.array_equal(np.flatnonzero(touched), np.unique(rows // B))

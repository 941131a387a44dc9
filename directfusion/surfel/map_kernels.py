"""Compiled kernels of :class:`~directfusion.surfel.map.SurfelMap`: projection, association, averaging, corrections.

Why: per frame, fusion touches some 10^5 candidate surfels and 10^4-10^5 grid cells. Written as
numpy, every step (project, gate on depth, gate on normal, pick the winner per cell, split winners,
losers and free-space violators, average) was a chain of gathers, temporaries and boolean masks
over those arrays, some sixty calls per frame; here each is one pass over the candidates, reading
the map's word groups (:mod:`directfusion.surfel.store`) in place.

Every kernel computes what the numpy chain it replaced computed, in the same float32 operations in
the same order (no fastmath: no reassociation, no fused multiply-adds), so the fused map is the same
bit for bit; ``tests/surfel/test_map_kernels.py`` keeps the numpy references and checks that.
Arrays: ``(n, 4)`` float32 word groups (C order; ticks as the int32 bits of the fourth ``nt``
word, passed as an int32 view), int64 row and cell indices.
"""

from __future__ import annotations

import numpy as np

from directfusion.jit import kernel

__all__ = ["project", "associate", "blend", "move_anchored"]


@kernel
def project(rows, pc, nt_bits, A, Ws, Hs):
    """The surfels of ``rows`` (the map's ``pc`` words) projected into the ``Hs x Ws`` grid.

    ``A`` ``(3, 5)`` float32 maps a ``pc`` word ``(x, y, z, c)`` (and 1) to ``(u z, v z, z)``, ``u``,
    ``v`` in cells (+ 0.5), each row summed as ``(a0 x + a1 y) + (a2 z + a3 c) + a4`` (the order of
    OpenCV's ``cv2.transform``, which this replaced). Returns ``(sel, cell, z, conf, last)``: the
    indices into ``rows`` of the surfels in front of the camera (``z > 1e-6``) and inside the grid,
    their cells and depths, and the confidence and last tick (``nt_bits``: the int32 view of the
    map's ``nt`` words) of every row.
    """
    M = rows.shape[0]
    sel = np.empty(M, np.int64)
    cell = np.empty(M, np.int64)
    zs = np.empty(M, np.float32)
    conf = np.empty(M, np.float32)
    last = np.empty(M, np.int32)
    one, eps = np.float32(1.0), np.float32(1e-6)
    fW, fH = np.float32(Ws), np.float32(Hs)
    k = 0
    for i in range(M):
        r = rows[i]
        x, y, zz, c = pc[r, 0], pc[r, 1], pc[r, 2], pc[r, 3]
        conf[i] = c
        last[i] = nt_bits[r, 3]
        z = (A[2, 0] * x + A[2, 1] * y) + (A[2, 2] * zz + A[2, 3] * c) + A[2, 4]
        if not z > eps:
            continue
        iz = one / z
        u = ((A[0, 0] * x + A[0, 1] * y) + (A[0, 2] * zz + A[0, 3] * c) + A[0, 4]) * iz
        v = ((A[1, 0] * x + A[1, 1] * y) + (A[1, 2] * zz + A[1, 3] * c) + A[1, 4]) * iz
        if u >= 0 and u < fW and v >= 0 and v < fH:
            sel[k] = i
            cell[k] = np.int64(v) * Ws + np.int64(u)
            zs[k] = z
            k += 1
    return sel[:k].copy(), cell[:k].copy(), zs[:k].copy(), conf, last


@kernel
def associate(rows, sel, cell, z, conf_bits, conf, nt, z_far, z_near, z_free, mnt, cos_min, r_z, violation_nz, thr):
    """Association of the projected surfels (``sel``, ``cell``, ``z`` from :func:`project`) with the
    measurement's per-cell bounds (see :class:`~directfusion.surfel.measurement.Measurement`).

    A surfel in front of its cell's far bound counts as projected; within the cell's gate
    (``z_near < z < z_far``) and with its normal (the map's ``nt`` words) within ``cos_min`` of
    the cell's measured one (``mnt``) it is consistent. One winner per cell: the most confident
    consistent surfel, ties to the later one (the key ``conf bits << 32 | j``; the bits of floats
    >= 0 order like the floats). Free-space violators: in front of ``z_free`` and facing the camera
    (camera-frame normal z, ``nt . r_z``, below ``-violation_nz``).

    Returns ``(projected, wj, matched, dup, vj)``: the count, the winners (indices into ``sel``,
    increasing), the cells with a winner, the consistent losers that are unstable (confidence
    below ``thr``: duplicates of their cell's winner; indices into ``rows``) and the violators
    (indices into ``sel``).
    """
    K = sel.shape[0]
    Ng = z_far.shape[0]
    best = np.full(Ng, -1, np.int64)
    key = np.empty(K, np.int64)
    state = np.zeros(K, np.uint8)  # bit 0: consistent, bit 1: violates free space
    projected = 0
    n_cons = n_viol = 0
    for j in range(K):
        c = cell[j]
        zj = z[j]
        r = rows[sel[j]]
        if zj < z_far[c]:
            projected += 1
            if zj > z_near[c]:
                cs = nt[r, 0] * mnt[c, 0]
                cs += nt[r, 1] * mnt[c, 1]
                cs += nt[r, 2] * mnt[c, 2]
                if cs > cos_min:
                    kj = (np.int64(conf_bits[sel[j]]) << 32) | j
                    key[j] = kj
                    state[j] = 1
                    n_cons += 1
                    if kj > best[c]:
                        best[c] = kj
        if zj < z_free[c]:
            nz = nt[r, 0] * r_z[0] + nt[r, 1] * r_z[1] + nt[r, 2] * r_z[2]
            if -nz > violation_nz:
                state[j] |= 2
                n_viol += 1
    wj = np.empty(n_cons, np.int64)
    dup = np.empty(n_cons, np.int64)
    vj = np.empty(n_viol, np.int64)
    matched = np.zeros(Ng, np.bool_)
    nw = nd = nv = 0
    for j in range(K):
        s = state[j]
        if s & 1:
            c = cell[j]
            if best[c] == key[j]:
                wj[nw] = j
                nw += 1
                matched[c] = True
            elif conf[sel[j]] < thr:
                dup[nd] = sel[j]
                nd += 1
        if s & 2:
            vj[nv] = j
            nv += 1
    return projected, wj[:nw].copy(), matched, dup[:nd].copy(), vj


@kernel
def blend(pc, nt, nt_bits, cr, urows, mpc, mnt, mcr, ucells, radius_ratio, tick, thr, bmin, bmax, block):
    """Confidence-weighted averaging, in place, of the map's surfels ``urows`` (distinct) with the
    measurements of ``ucells`` (the measurement's word groups ``mpc``, ``mnt``, ``mcr``).

    ``x + w (x_meas - x)`` for the words of each group, ``w = a / (c + a)`` (``c`` the
    surfel's confidence, ``a`` the measurement's), ``w = 0`` when the measured radius exceeds
    ``radius_ratio`` times the surfel's (far views do not blur close ones); then the normal is
    renormalised, the confidence becomes ``c + a`` and the tick ``tick`` (``nt_bits``: the int32
    view of ``nt``), and the bounds ``bmin`` / ``bmax`` of each row's block (``block`` rows) grow
    to its new position. Returns how many surfels became stable (confidence crossing ``thr``).
    """
    K = urows.shape[0]
    zero, one, tiny = np.float32(0.0), np.float32(1.0), np.float32(1e-12)
    n_stable = 0
    for i in range(K):
        r = urows[i]
        m = ucells[i]
        c = pc[r, 3]
        a = mpc[m, 3]
        cn = c + a
        w = a / cn
        if mcr[m, 3] > radius_ratio * cr[r, 3]:
            w = zero
        for k in range(4):  # (the fourth nt word is the tick, set below through nt_bits only)
            x = pc[r, k]
            pc[r, k] = x + (mpc[m, k] - x) * w
            x = cr[r, k]
            cr[r, k] = x + (mcr[m, k] - x) * w
            if k < 3:
                x = nt[r, k]
                nt[r, k] = x + (mnt[m, k] - x) * w
        n0, n1, n2 = nt[r, 0], nt[r, 1], nt[r, 2]
        inv = one / max(np.sqrt(n0 * n0 + n1 * n1 + n2 * n2), tiny)
        nt[r, 0] = n0 * inv
        nt[r, 1] = n1 * inv
        nt[r, 2] = n2 * inv
        pc[r, 3] = cn
        nt_bits[r, 3] = tick
        if c < thr and cn >= thr:
            n_stable += 1
        b = r // block
        for k in range(3):
            p = pc[r, k]
            if p < bmin[b, k]:
                bmin[b, k] = p
            if p > bmax[b, k]:
                bmax[b, k] = p
    return n_stable


@kernel
def move_anchored(alive, anchor, pc, nt, n_rows, block, lo, lut, coef):
    """Move, in place, every live surfel (of the first ``n_rows``) whose anchor ``a`` has a
    correction (``lut[a - lo] >= 0``, an index into ``coef``: ``(n, 12)`` float64, the rows of
    ``[R | t]``): position ``R p + t`` and normal ``R n`` in float64, stored as float32.

    Returns ``(moved, touched)``: the number of surfels moved and, per block of ``block`` rows,
    whether it holds one (its bounds need refreshing).
    """
    touched = np.zeros((n_rows + block - 1) // block, np.bool_)
    L = lut.shape[0]
    moved = 0
    for r in range(n_rows):
        if not alive[r]:
            continue
        a = np.int64(anchor[r]) - lo
        if a < 0 or a >= L:
            continue
        k = lut[a]
        if k < 0:
            continue
        p0, p1, p2 = np.float64(pc[r, 0]), np.float64(pc[r, 1]), np.float64(pc[r, 2])
        n0, n1, n2 = np.float64(nt[r, 0]), np.float64(nt[r, 1]), np.float64(nt[r, 2])
        for i in range(3):
            c0, c1, c2, t = coef[k, 4 * i], coef[k, 4 * i + 1], coef[k, 4 * i + 2], coef[k, 4 * i + 3]
            pc[r, i] = np.float32(c0 * p0 + c1 * p1 + c2 * p2 + t)
            nt[r, i] = np.float32(c0 * n0 + c1 * n1 + c2 * n2)
        moved += 1
        touched[r // block] = True
    return moved, touched

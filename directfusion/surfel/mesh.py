"""A triangle mesh of a surfel map: a sparse TSDF built from the surfels, scikit-image's marching cubes.

Each surfel gives the grid corners near it the signed distance to its own plane, ``n . (x - p)``
(positive on the side its normal faces, where the camera was): every corner of the four grid
columns (along the normal's dominant axis) through the cell that holds its centre, within a
truncation band of ``band_for(voxel)`` of the plane and within ``LATERAL`` voxels of the centre
across the normal. A corner's value is the mean of its votes weighted by the surfels' confidence
and a Gaussian of the lateral distance (one voxel); along the normal every vote in the band counts
the same, as in Curless and Levoy's TSDF. Why a band and not just the cell's eight corners: a noisy
surface is fused into several sheets of surfels a centimetre or two apart along the normal (each
measurement outside a surfel's gate starts a new one); with votes only in each surfel's own cell,
each sheet got its own zero crossing and the mesh followed the sheets one by one, where the band lets
every corner near the surface hear all the sheets, so the zero crossing lands on their weighted
mean. The band is the cube diagonal (so every cube the plane crosses has all eight corners voted
on) plus fusion's ``gate_min`` (surfels the fusion cannot tell apart along the normal are averaged).

Only voted corners get values; every other voxel stays *unknown*, and a cube of the grid is meshed
only when all eight of its corners are known (the faces marching cubes puts into other cubes, where
the unknown corners were filled in, are dropped). The band runs along the normal only, so the
surface is extracted where surfels are, and a hole in the map wider than about two voxels stays a
hole: no face bridges it.

The known voxels are kept sparse (sorted keys) and meshed in blocks of ``BLOCK`` cubes, so memory
follows the surface, not the scene's bounding box. Vertices on the faces shared by two blocks come
out bit-identical from both (the same corner values, the same integer offsets) and are welded.
Vertex colours are the inverse-distance weighted colours of the four nearest surfels.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from directfusion.errors import DirectFusionError
from directfusion.surfel.config import FusionConfig

log = logging.getLogger(__name__)

__all__ = ["TriangleMesh", "MeshError", "mesh_from_surfels", "band_for", "BLOCK", "LATERAL"]

#: cubes per block edge (a block's dense arrays hold (BLOCK + 1)^3 voxels)
BLOCK = 16

#: how far across its normal (voxels) a surfel votes: the reach of the corners of the cell that
#: holds its centre, so a hole wider than about two voxels gets no votes and stays a hole
LATERAL = float(np.sqrt(2.0))

# the 21-bit fields of a voxel key: coordinates offset so that they are non-negative
_BITS = 21
_OFF = 1 << (_BITS - 1)


class MeshError(DirectFusionError):
    """A mesh cannot be made from this map (empty, or a voxel size out of range)."""


@dataclass
class TriangleMesh:
    """``vertices (V, 3)`` float32 metres, ``faces (F, 3)`` int32 (counter-clockwise seen from the
    side the surfels' normals face), ``colors (V, 3)`` uint8 RGB, ``normals (V, 3)`` float32."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    normals: np.ndarray

    def __len__(self) -> int:
        return len(self.faces)


def _unique_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(a, axis=0, return_inverse=True)`` of an ``(M, 3)`` array by one lexsort (numpy's
    axis=0 path sorts the rows as opaque byte strings, many times slower)."""
    order = np.lexsort((a[:, 2], a[:, 1], a[:, 0]))
    s = a[order]
    new = np.ones(len(s), bool)
    new[1:] = (s[1:] != s[:-1]).any(axis=1)
    inv = np.empty(len(a), np.int64)
    inv[order] = np.cumsum(new) - 1
    return s[new], inv


def _keys(ijk: np.ndarray) -> np.ndarray:
    """``(M, 3)`` int64 voxel coordinates -> ``(M,)`` int64 keys (sortable, one per voxel)."""
    g = ijk + _OFF
    return (g[:, 0] << (2 * _BITS)) | (g[:, 1] << _BITS) | g[:, 2]


def _sparse_tsdf(P: np.ndarray, N: np.ndarray, w0: np.ndarray, voxel: float, band_m: float):
    """Sorted voxel keys and their weighted mean signed distance (in voxels) and weight.

    A surfel votes on the corners of the four grid columns (along its normal's dominant axis) of
    the cell that holds its centre, within ``band_m`` of its plane and within ``LATERAL`` voxels
    of its centre across the normal. Each column holds at most one run of corners in the band, so
    no corner gets two votes from one surfel.
    """
    g = P / voxel
    tau = band_m / voxel
    a = np.argmax(np.abs(N), axis=1)  # the dominant axis: |n_a| >= 1/sqrt(3)
    u, v = (a + 1) % 3, (a + 2) % 3
    rows = np.arange(len(P))
    na, nu, nv = N[rows, a], N[rows, u], N[rows, v]
    ga, gu, gv = g[rows, a], g[rows, u], g[rows, v]
    half = tau / np.abs(na)  # the band's half length along the column
    steps = int(np.floor(2 * tau * np.sqrt(3.0))) + 1
    keys, sdf, wts = [], [], []
    for du in (0, 1):
        for dv in (0, 1):
            cu, cv = np.floor(gu) + du, np.floor(gv) + dv
            w_mid = ga - (nu * (cu - gu) + nv * (cv - gv)) / na  # where the plane crosses the column
            w_lo = np.ceil(w_mid - half)
            for j in range(steps):
                ca = w_lo + j
                h = na * (ca - ga) + nu * (cu - gu) + nv * (cv - gv)
                lat2 = (ca - ga) ** 2 + (cu - gu) ** 2 + (cv - gv) ** 2 - h * h
                ok = (np.abs(h) <= tau) & (lat2 <= LATERAL**2)
                c = np.empty((int(ok.sum()), 3), np.int64)
                c[np.arange(len(c)), a[ok]] = ca[ok]
                c[np.arange(len(c)), u[ok]] = cu[ok]
                c[np.arange(len(c)), v[ok]] = cv[ok]
                w = w0[ok] * np.exp(-lat2[ok])
                keys.append(_keys(c))
                sdf.append(h[ok] * w)
                wts.append(w)
    keys = np.concatenate(keys)
    uk, inv = np.unique(keys, return_inverse=True)
    W = np.bincount(inv, np.concatenate(wts), minlength=len(uk))
    S = np.bincount(inv, np.concatenate(sdf), minlength=len(uk)) / np.maximum(W, 1e-12)
    return uk, S.astype(np.float32), W


def band_for(voxel_m: float) -> float:
    """The default truncation band (metres) at ``voxel_m`` voxels: ``sqrt(3) voxel_m`` (every cube a
    plane crosses then has all eight corners within the band) plus fusion's ``gate_min`` (surfels
    closer than it along the normal are one surface to the fusion: averaged, not meshed apart)."""
    return float(np.sqrt(3.0) * voxel_m + FusionConfig().gate_min)


def mesh_from_surfels(cloud, voxel_m: float = 0.01, min_confidence: float = 0.0) -> TriangleMesh:
    """Triangle mesh of a :class:`~directfusion.io.ply.SurfelCloud` (module docstring).

    Args:
        cloud: the surfels (world frame).
        voxel_m: TSDF voxel edge (metres); faces are about this size.
        min_confidence: surfels below it are left out.

    Raises :class:`MeshError` for an empty map or a voxel size outside (0.5 mm, 1 m].
    """
    # scipy and scikit-image are heavy imports: only when a mesh is made (reconstruct starts without them)
    from scipy.spatial import cKDTree
    from skimage.measure import marching_cubes

    if not (5e-4 < voxel_m <= 1.0):
        raise MeshError(f"voxel size {voxel_m:g} m is outside (0.0005, 1] m")
    keep = np.asarray(cloud.confidences) >= min_confidence
    P = np.asarray(cloud.positions, np.float64)[keep]
    if len(P) == 0:
        raise MeshError("the map has no surfels to mesh" + (f" with confidence >= {min_confidence:g}" if min_confidence else ""))
    span = (P.max(axis=0) - P.min(axis=0)) / voxel_m
    if span.max() >= _OFF - 2 * BLOCK:
        raise MeshError(f"the map spans {span.max() * voxel_m:.0f} m, too many {voxel_m:g} m voxels; use a larger voxel")
    Nrm = np.asarray(cloud.normals, np.float64)[keep]
    Nrm /= np.maximum(np.linalg.norm(Nrm, axis=1, keepdims=True), 1e-12)
    conf = np.asarray(cloud.confidences, np.float64)[keep]
    uk, S, _ = _sparse_tsdf(P, Nrm, np.maximum(conf, 1e-3), voxel_m, band_for(voxel_m))
    # voxel coordinates of the known voxels, and the blocks that hold them
    ijk = np.stack([(uk >> (2 * _BITS)) & ((1 << _BITS) - 1), (uk >> _BITS) & ((1 << _BITS) - 1),
                    uk & ((1 << _BITS) - 1)], axis=1) - _OFF
    blocks = _unique_rows(np.floor_divide(ijk, BLOCK))[0]
    # every block's (BLOCK + 1)^3 corners looked up at once; unknown ones stay NaN
    a = np.arange(BLOCK + 1)
    local = np.stack(np.meshgrid(a, a, a, indexing="ij"), axis=-1).reshape(-1, 3)
    verts, faces = [], []
    n_v = 0
    chunk = 256
    for b0 in range(0, len(blocks), chunk):
        bl = blocks[b0 : b0 + chunk]
        q = _keys((bl[:, None, :] * BLOCK + local[None]).reshape(-1, 3))
        pos = np.minimum(np.searchsorted(uk, q), len(uk) - 1)
        found = uk[pos] == q
        vol = np.where(found, S[pos], np.nan).reshape(len(bl), BLOCK + 1, BLOCK + 1, BLOCK + 1)
        for b, V in zip(bl, vol):
            known = ~np.isnan(V)
            cube = (known[:-1, :-1, :-1] & known[1:, :-1, :-1] & known[:-1, 1:, :-1] & known[:-1, :-1, 1:]
                    & known[1:, 1:, :-1] & known[1:, :-1, 1:] & known[:-1, 1:, 1:] & known[1:, 1:, 1:])
            if not cube.any():
                continue
            vals = V[known]
            if vals.min() > 0 or vals.max() < 0:  # no sign change: no surface in this block
                continue
            Vf = np.where(known, V, np.float32(1.0))
            try:
                v, f, _, _ = marching_cubes(Vf, 0.0, allow_degenerate=False)
            except (ValueError, RuntimeError):  # no crossing in this block
                continue
            # a face lies in one cube (its centroid's); keep those of the fully known cubes
            ci = np.clip(np.floor(v[f].mean(axis=1)).astype(np.int64), 0, BLOCK - 1)
            f = f[cube[ci[:, 0], ci[:, 1], ci[:, 2]]]
            if not len(f):
                continue
            verts.append(v.astype(np.float64) + b * BLOCK)
            faces.append(f.astype(np.int64) + n_v)
            n_v += len(v)
    if not faces:
        raise MeshError(f"no surface found at {voxel_m:g} m voxels ({len(P)} surfels); try a larger voxel")
    Vx = np.concatenate(verts)
    F = np.concatenate(faces)
    # weld the vertices that two blocks share (bit-identical coordinates)
    uv, inv = _unique_rows(Vx)
    F = inv.reshape(-1)[F]
    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])]
    used, F = np.unique(F, return_inverse=True)  # drop the vertices of the dropped faces
    F = F.reshape(-1, 3)
    vertices = uv[used] * voxel_m
    dist, nn = cKDTree(P).query(vertices, k=min(4, len(P)))
    dist, nn = dist.reshape(len(vertices), -1), nn.reshape(len(vertices), -1)
    # faces towards the observed side (the side the surfels' normals face); marching cubes winds
    # them consistently, so one global test decides
    e = np.cross(vertices[F[:, 1]] - vertices[F[:, 0]], vertices[F[:, 2]] - vertices[F[:, 0]])
    if np.einsum("ij,ij->", e, Nrm[nn[F[:, 0], 0]]) < 0:
        F = F[:, ::-1]
        e = -e
    # vertex normals: area-weighted face normals (marching cubes' gradient normals are wrong next
    # to the unknown voxels)
    Nv = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(Nv, F[:, k], e)
    Nv /= np.maximum(np.linalg.norm(Nv, axis=1, keepdims=True), 1e-12)
    C = np.asarray(cloud.colors)[keep].astype(np.float64)
    wc = 1.0 / np.maximum(dist, 1e-6)
    colors = np.einsum("vk,vkc->vc", wc, C[nn]) / wc.sum(axis=1, keepdims=True)
    log.info("mesh: %d surfels -> %d known voxels, %d vertices, %d faces", len(P), len(uk), len(vertices), len(F))
    return TriangleMesh(
        vertices=vertices.astype(np.float32),
        faces=np.ascontiguousarray(F, np.int32),
        colors=np.clip(np.rint(colors), 0, 255).astype(np.uint8),
        normals=Nv.astype(np.float32),
    )

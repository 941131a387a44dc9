"""Keyframes: a tracked frame kept as the reference that later frames are aligned against.

Everything that depends only on the keyframe is computed once, when it is made: per pyramid
level, the selected pixels (:mod:`directfusion.slam.select`), their 3-D points and intensities,
surface normals (for the geometric term) and the inverse-compositional Jacobian
(:func:`directfusion.slam.photometric.inverse_compositional_jacobian`), stored in the layout the
Gauss-Newton loop multiplies directly. The keyframe also keeps its undistorted intensity and depth
images, for relocalisation and for a back end that verifies loop closures; ORB features are
computed only when relocalisation first needs them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from directfusion.camera import Intrinsics
from directfusion.jit import kernel
from directfusion.slam.pyramid import ImagePyramid, block_spread, depth_pyramid, image_gradients
from directfusion.slam.select import select_pixels

if TYPE_CHECKING:
    import torch

log = logging.getLogger(__name__)

__all__ = ["KeyframeLevel", "Keyframe", "grid_matrix", "build_levels", "surface_normals", "ic_jacobian"]


def grid_matrix(intrinsics: Intrinsics) -> np.ndarray:
    """``(3, 3)`` float64 ``A K``: maps camera points to homogeneous ``grid_sample`` coordinates.

    ``A`` takes pixels (centres at integers) to ``[-1, 1]`` with ``align_corners=False``. Because
    the pyramid levels share the pixel-centre convention (``c' = (c + 0.5) / 2 - 0.5``), ``A K`` is
    the same matrix for every level: one warp addresses them all.
    """
    w, h = intrinsics.width, intrinsics.height
    A = np.array([[2.0 / w, 0.0, 1.0 / w - 1.0], [0.0, 2.0 / h, 1.0 / h - 1.0], [0.0, 0.0, 1.0]])
    return A @ intrinsics.K


@dataclass
class KeyframeLevel:
    """Reference data of one pyramid level (``N`` selected pixels), stored channel-first.

    Attributes (numpy; ``torch.from_numpy`` views them without a copy):
        intrinsics: pinhole intrinsics of the level.
        uv: ``(N, 2)`` int64 selected pixels.
        points: ``(4, N)`` float32 homogeneous keyframe points ``(X, Y, Z, 1)``.
        intensity: ``(N,)`` float32 keyframe intensities.
        system: ``(8, N)`` float32 ``[J_pose (6), I_ref, 1]``: the inverse-compositional
            Jacobian and the brightness rows, the rows of the solver's normal equations.
        normals: ``(3, N)`` float32 unit surface normals (NaN where unknown or not computed,
            so that the geometric term drops those points without a test).
        median_depth: median depth of the points (metres).
        geo_system: ``(6, N)`` float32 ``[n, P x n]`` where normals are known: the point-to-plane
            Jacobian rows (linearised at the reference point); zero columns where the normal is
            unknown. None on levels without normals.
        plane_offset: ``(N,)`` float32 ``n . P`` (NaN where the normal is unknown).
    """

    intrinsics: Intrinsics
    uv: np.ndarray
    points: np.ndarray
    intensity: np.ndarray
    system: np.ndarray
    normals: np.ndarray
    median_depth: float = 1.0
    geo_system: np.ndarray | None = None
    plane_offset: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(self.points.shape[1])

    def points_tensor(self) -> torch.Tensor:
        """``(1, N, 3)`` float32 torch view-copy of the points, batch-first for :mod:`.photometric`."""
        import torch  # heavy (~3 s): only the differentiable residuals need it, never the frame path

        return torch.from_numpy(np.ascontiguousarray(self.points[:3].T))[None]


def surface_normals(points: np.ndarray, uv: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics, step: int = 1) -> np.ndarray:
    """Unit normals ``(N, 3)`` at pixels ``uv`` from central differences of the depth map.

    With ``z(u, v)`` the depth, the tangents ``dP/du``, ``dP/dv`` of the back-projected surface
    give (up to a positive factor ``z / (fx fy)``) the camera-facing normal
    ``n = (fx z_u, fy z_v, -(z + (u - cx) z_u + (v - cy) z_v))``, for which ``n . P = -z^2 < 0``.
    Zero where a neighbour has no depth (NaN or 0) or the neighbours disagree strongly (an edge).
    ``points`` ``(N, 3)`` are the points at ``uv`` (only their depth is used); pixels within
    ``step`` of the border get zero normals.
    """
    uv = np.ascontiguousarray(uv, dtype=np.int64)
    z = np.ascontiguousarray(points[:, 2], dtype=np.float32)
    K = intrinsics
    return _surface_normals(z, uv, np.ascontiguousarray(depth, dtype=np.float32), np.float32(K.fx), np.float32(K.fy),
                            float(np.float32(K.cx)), float(np.float32(K.cy)), step)


@kernel
def _surface_normals(z: np.ndarray, uv: np.ndarray, depth: np.ndarray, fx: np.float32, fy: np.float32, cx: float, cy: float,
                     step: int) -> np.ndarray:
    """One pass of :func:`surface_normals` per pixel, in the precision its numpy form had.

    The differences, their scaling, ``fx z_u`` and ``fy z_v`` and the norm are float32; the third
    component adds the float64 ``(u - cx) z_u`` terms (integer pixel minus a float32 centre is
    float64 in numpy) and is rounded to float32 once. ``cx, cy`` are the float32 centres widened.
    """
    h, w = depth.shape
    n = np.zeros((len(uv), 3), np.float32)
    half = np.float32(0.5 / step)
    tenth = np.float32(0.1)
    for i in range(len(uv)):
        u, v = uv[i, 0], uv[i, 1]
        if not (u >= step and u < w - step and v >= step and v < h - step):
            continue  # within step of the border: zero
        zl, zr = depth[v, u - step], depth[v, u + step]
        zu, zd = depth[v - step, u], depth[v + step, u]
        zx = (zr - zl) * half
        zy = (zd - zu) * half
        n0 = fx * zx
        n1 = fy * zy
        n2 = np.float32(-((np.float64(z[i]) + (u - cx) * np.float64(zx)) + (v - cy) * np.float64(zy)))
        norm = np.sqrt((n0 * n0 + n1 * n1) + n2 * n2)  # the order of numpy's sum(1) over three components
        lim = tenth * z[i]
        if zl > 0 and zr > 0 and zu > 0 and zd > 0 and abs(zr - zl) < lim and abs(zd - zu) < lim and norm > 0:
            n[i, 0] = n0 / norm
            n[i, 1] = n1 / norm
            n[i, 2] = n2 / norm
    return n


def ic_jacobian(P: np.ndarray, gx: np.ndarray, gy: np.ndarray, K: Intrinsics) -> np.ndarray:
    """Numpy twin of :func:`directfusion.slam.photometric.inverse_compositional_jacobian`.

    ``P`` ``(3, N)`` points, ``gx, gy`` ``(N,)`` image gradients -> ``(6, N)`` float32 (channel
    first, as the solver multiplies it). The tests check it against the torch function.
    """
    x, y, z = P[0], P[1], P[2]
    iz = 1.0 / np.maximum(z, 1e-6)
    gu = gx * np.float32(K.fx)
    gv = gy * np.float32(K.fy)
    J = np.empty((6, P.shape[1]), np.float32)
    J[0] = gu * iz
    J[1] = gv * iz
    J[2] = -(gu * x + gv * y) * iz * iz
    # rotation part: P x a
    J[3] = y * J[2] - z * J[1]
    J[4] = z * J[0] - x * J[2]
    J[5] = x * J[1] - y * J[0]
    return J


def _level_data(K: Intrinsics, uv: np.ndarray, z: np.ndarray, inten: np.ndarray, gx: np.ndarray, gy: np.ndarray,
                depth: np.ndarray, with_normals: bool) -> KeyframeLevel:
    n = len(uv)
    uv = np.ascontiguousarray(uv, dtype=np.int64)
    P = _back_project(uv, np.ascontiguousarray(z, dtype=np.float32), float(np.float32(K.cx)), float(np.float32(K.cy)),
                      float(np.float32(1.0 / K.fx)), float(np.float32(1.0 / K.fy)))
    system = np.empty((8, n), np.float32)
    if n:
        system[:6] = ic_jacobian(P, gx, gy, K)
        system[6] = inten
    system[7] = 1.0
    geo = offset = None
    if with_normals and n:
        geo, offset, normals = _plane_rows(P, surface_normals(P[:3].T, uv, depth, K))  # only the depth is read
    else:
        normals = np.full((3, n), np.nan, np.float32)
    return KeyframeLevel(
        intrinsics=K,
        uv=uv,
        points=P,
        intensity=system[6].copy(),
        system=system,
        normals=normals,
        median_depth=float(np.partition(z, n // 2)[n // 2]) if n else 1.0,
        geo_system=geo,
        plane_offset=offset,
    )


@kernel
def _back_project(uv: np.ndarray, z: np.ndarray, cx: float, cy: float, ifx: float, ify: float) -> np.ndarray:
    """``(4, N)`` float32 homogeneous points of pixels ``uv`` at depths ``z``. As numpy computed them:
    integer pixel minus the float32 centre is float64, times the float32 ``1/f`` and the depth,
    rounded to float32 once (``cx, cy, ifx, ify`` are those float32 values widened)."""
    n = len(uv)
    P = np.empty((4, n), np.float32)
    for i in range(n):
        zi = np.float64(z[i])
        P[0, i] = np.float32((uv[i, 0] - cx) * ifx * zi)
        P[1, i] = np.float32((uv[i, 1] - cy) * ify * zi)
        P[2, i] = z[i]
        P[3, i] = 1.0
    return P


@kernel
def _plane_rows(P: np.ndarray, nrm: np.ndarray):
    """The point-to-plane rows of a level from its points ``P`` ``(4, N)`` and normals ``nrm``
    ``(N, 3)`` (zero where unknown): ``geo`` ``(6, N)`` ``[n, P x n]`` (zero columns where unknown),
    ``offset`` ``(N,)`` ``n . P`` and the normals ``(3, N)``, both NaN where unknown (so that the
    geometric term drops those points without a test). All float32, in numpy's order of sums."""
    n = len(nrm)
    geo = np.empty((6, n), np.float32)
    offset = np.empty(n, np.float32)
    normals = np.empty((3, n), np.float32)
    for i in range(n):
        n0, n1, n2 = nrm[i, 0], nrm[i, 1], nrm[i, 2]
        x, y, z = P[0, i], P[1, i], P[2, i]
        geo[0, i], geo[1, i], geo[2, i] = n0, n1, n2
        geo[3, i] = y * n2 - z * n1
        geo[4, i] = z * n0 - x * n2
        geo[5, i] = x * n1 - y * n0
        if n0 == 0 and n1 == 0 and n2 == 0:
            offset[i] = np.nan
            normals[0, i] = normals[1, i] = normals[2, i] = np.nan
        else:
            offset[i] = (n0 * x + n1 * y) + n2 * z
            normals[0, i], normals[1, i], normals[2, i] = n0, n1, n2
    return geo, offset, normals


def refine_children(parent_uv: np.ndarray, gray: np.ndarray, depth: np.ndarray, per_parent: int, min_depth: float,
                    max_depth: float, margin: int = 2, with_intensity: bool = False):
    """Pixels of a level chosen among the 2x2 children of the coarser level's selected pixels.

    Each parent pixel ``(x, y)`` covers ``(2x + i, 2y + j)``, ``i, j in {0, 1}``; the
    ``per_parent`` (1 or 2) children with the strongest central-difference gradient and valid
    depth win. This gives the full-resolution level a well-spread, high-gradient selection for the
    cost of a few thousand gathers instead of a pass over the whole image. Returns ``uv (N, 2)``
    and the gradients ``gx, gy (N,)`` there (and the intensities ``(N,)`` with ``with_intensity``).
    ``gray`` may be any object indexed as ``gray[v, u]`` with integer arrays (a
    :class:`directfusion.slam.prepare.LensView`).
    """
    h, w = gray.shape
    if len(parent_uv) == 0:
        empty = (np.zeros((0, 2), np.int64), np.zeros(0, np.float32), np.zeros(0, np.float32))
        return empty + (np.zeros(0, np.float32),) if with_intensity else empty
    parent_uv = np.ascontiguousarray(parent_uv, dtype=np.int64)
    # one gather of the 12 distinct pixels the four children's central differences read (their
    # 2x2 block widened by one pixel left, right, up and down), not 5 taps per child; children
    # off the margin are never chosen: their taps need only exist
    tu = np.clip(parent_uv[:, 0:1] * 2 + _TAP_DX, 0, w - 1)
    tv = np.clip(parent_uv[:, 1:2] * 2 + _TAP_DY, 0, h - 1)
    taps = np.ascontiguousarray(gray[tv, tu], dtype=np.float32)
    uv, gx, gy, inten = _best_children(parent_uv, taps, np.ascontiguousarray(depth, dtype=np.float32), per_parent,
                                       _as_compared(min_depth), _as_compared(max_depth), margin)
    return (uv, gx, gy, inten) if with_intensity else (uv, gx, gy)


def _as_compared(limit: float) -> float:
    """``limit`` as a float32 depth is compared with it in numpy (a Python float is cast to float32,
    a numpy float64 widens the depth), as the float64 the kernel compares the widened depth with."""
    return float(np.asarray(limit, dtype=np.result_type(np.float32, limit)))


@kernel
def _best_children(parent_uv: np.ndarray, taps: np.ndarray, depth: np.ndarray, per_parent: int, lo: float, hi: float,
                   margin: int):
    """:func:`refine_children` after its gather: per parent, score the four children, keep the best
    one or two with a positive score, in child order (``np.argmax``'s ties and NaN: first wins)."""
    h, w = depth.shape
    n = len(parent_uv)
    cap = n * (2 if per_parent >= 2 else 1)
    uv = np.empty((cap, 2), np.int64)
    gxo = np.empty(cap, np.float32)
    gyo = np.empty(cap, np.float32)
    io = np.empty(cap, np.float32)
    half = np.float32(0.5)
    score = np.empty(4, np.float32)
    gx = np.empty(4, np.float32)
    gy = np.empty(4, np.float32)
    m = 0
    for p in range(n):
        for c in range(4):
            u = parent_uv[p, 0] * 2 + (c & 1)
            v = parent_uv[p, 1] * 2 + (c >> 1)
            gx[c] = (taps[p, _RIGHT[c]] - taps[p, _LEFT[c]]) * half
            gy[c] = (taps[p, _DOWN[c]] - taps[p, _UP[c]]) * half
            score[c] = np.float32(-1.0)
            if u >= margin and u < w - margin and v >= margin and v < h - margin:
                z = np.float64(depth[v, u])
                if z > lo and z < hi:
                    score[c] = gx[c] * gx[c] + gy[c] * gy[c]
        a01 = score[1] > score[0]
        a23 = score[3] > score[2]
        m01 = score[1] if a01 else score[0]
        m23 = score[3] if a23 else score[2]
        first = (2 + (1 if a23 else 0)) if m23 > m01 else (1 if a01 else 0)
        second = -1
        if per_parent >= 2:
            best = np.float32(0.0)
            for c in range(4):
                sc = np.float32(-2.0) if c == first else score[c]
                if sc != sc:  # NaN: argmax stops at the first one
                    second = c
                    break
                if c == 0 or sc > best:
                    best, second = sc, c
        for c in range(4):
            if (c == first or c == second) and score[c] > 0:
                uv[m, 0] = parent_uv[p, 0] * 2 + (c & 1)
                uv[m, 1] = parent_uv[p, 1] * 2 + (c >> 1)
                gxo[m], gyo[m], io[m] = gx[c], gy[c], taps[p, _CENTRE[c]]
                m += 1
    return uv[:m].copy(), gxo[:m].copy(), gyo[:m].copy(), io[:m].copy()


# refine_children's taps around a parent's children block (2x, 2y)..(2x+1, 2y+1): rows 2y and
# 2y+1 at columns 2x-1..2x+2 (taps 0-7), then (2x, 2y-1), (2x+1, 2y-1), (2x, 2y+2), (2x+1, 2y+2);
# and, per child (dx, dy) in (0, 0), (1, 0), (0, 1), (1, 1), which taps are it and its neighbours
_TAP_DX = np.array([[-1, 0, 1, 2, -1, 0, 1, 2, 0, 1, 0, 1]])
_TAP_DY = np.array([[0, 0, 0, 0, 1, 1, 1, 1, -1, -1, 2, 2]])
_CENTRE = np.array([1, 2, 5, 6])
_RIGHT = np.array([2, 3, 6, 7])
_LEFT = np.array([0, 1, 4, 5])
_DOWN = np.array([5, 6, 10, 11])
_UP = np.array([8, 9, 1, 2])


def build_levels(
    pyramid: ImagePyramid,
    budgets: tuple[int, ...],
    min_gradient: float,
    min_depth: float,
    max_depth: float,
    normal_levels: int = 0,
    max_spread: float = 0.05,
    first_level: int = 0,
    refine_finest: bool = True,
) -> list[KeyframeLevel]:
    """Select pixels and precompute the reference data of every level of ``pyramid``.

    ``pyramid.gray[0]`` may be a :class:`directfusion.slam.prepare.LensView` (level 0 read
    through the lens where :func:`refine_children` needs it).

    Args:
        budgets: points per level (level 0 first; the last value repeats).
        min_gradient: weakest gradient (intensity per pixel) a selected pixel may have.
        min_depth, max_depth: depth range of selected pixels (metres).
        normal_levels: surface normals are computed on the finest that many levels (the
            geometric term's); elsewhere they are NaN.
        max_spread: on coarse levels a pixel is dropped when the four depths under it (next finer
            level) differ by more than this fraction (a depth edge: its mean is on no surface).
        first_level: levels finer than this are left empty (the tracker does not use them).
        refine_finest: level 0 takes the best children of level 1's pixels
            (:func:`refine_children`) instead of its own full-resolution selection.
    """
    depths = depth_pyramid(pyramid.depth, pyramid.levels)
    L = pyramid.levels
    out: list[KeyframeLevel | None] = [None] * L
    for lvl in range(L - 1, -1, -1):
        gray, depth, K = pyramid.gray[lvl], depths[lvl], pyramid.intrinsics[lvl]
        budget = budgets[min(lvl, len(budgets) - 1)] if lvl >= first_level else 0
        inten = None
        if budget <= 0:
            uv = np.zeros((0, 2), np.int64)
            gxs = gys = np.zeros(0, np.float32)
        elif lvl == 0 and refine_finest and L > 1 and out[1] is not None and out[1].n:
            per = int(round(budget / max(out[1].n, 1)))
            uv, gxs, gys, inten = refine_children(out[1].uv, gray, depth, per, min_depth, max_depth, with_intensity=True)
            keep = np.hypot(gxs, gys) >= min_gradient
            uv, gxs, gys, inten = uv[keep], gxs[keep], gys[keep], inten[keep]
        else:
            if not isinstance(gray, np.ndarray):  # a LensView: this level needs the whole image
                gray = gray.full()
            gx, gy = image_gradients(gray)
            # numpy, not cv2.magnitude: OpenCV's vectorised and scalar paths round the last bit
            # differently and the split between them is not fixed, so identical runs could select
            # different pixels (surfel/measurement.py avoids it for the same reason)
            mag = gx * gx
            mag += gy * gy
            np.sqrt(mag, out=mag)
            mag = cv2.patchNaNs(mag, 0.0)  # NaN: pixels the camera does not see
            valid = cv2.inRange(depth, float(min_depth), float(max_depth))
            uv = select_pixels(mag, valid, budget, min_grad=min_gradient)
            if lvl > 0 and len(uv):
                uv = uv[block_spread(depths[lvl - 1], uv) <= max_spread]
            gxs, gys = gx[uv[:, 1], uv[:, 0]], gy[uv[:, 1], uv[:, 0]]
        if inten is None:
            inten = gray[uv[:, 1], uv[:, 0]]
        ok = np.isfinite(inten) & np.isfinite(gxs) & np.isfinite(gys)
        if not ok.all():
            uv, gxs, gys, inten = uv[ok], gxs[ok], gys[ok], inten[ok]
        u, v = uv[:, 0], uv[:, 1]
        out[lvl] = _level_data(K, uv, depth[v, u], inten, gxs, gys, depth, lvl < normal_levels)
    return out  # type: ignore[return-value]


@dataclass
class Keyframe:
    """A reference frame of the tracker.

    Attributes:
        id: keyframe number, from 0, in creation order.
        frame_index: index of the frame it was made from.
        timestamp: that frame's timestamp (seconds).
        T_world_kf: ``(4, 4)`` float64 pose of the keyframe (colour camera) in the world;
            a back end may correct it (:meth:`Tracker.set_keyframe_poses`).
        levels: per-level reference data (level 0 first).
        gray: ``(H, W)`` uint8 undistorted intensities (None once evicted to save memory, see
            :meth:`evict`). May be given as a function that makes them: they are made on first
            use (relocalisation, eviction, a back end), not for every keyframe.
        depth: ``(H, W)`` float32 undistorted depth in metres, NaN where invalid (None once evicted).
        intrinsics: level-0 pinhole intrinsics.
        features: cache for relocalisation (ORB keypoints, descriptors, 3-D points).
        T_color_depth: ``(4, 4)`` float64 pose of the camera at the depth image's time in the
            camera at the colour image's time (identity when both were taken together): the
            reference points live in the depth time's frame.
        T_exposure_stamp: ``(4, 4)`` float64 pose of the camera at the frame's timestamp in the
            camera at its colour exposure time (:mod:`.clock`; identity when they agree).
    """

    id: int
    frame_index: int
    timestamp: float
    T_world_kf: np.ndarray
    levels: list[KeyframeLevel]
    gray: np.ndarray | None = field(repr=False)
    depth: np.ndarray | None = field(repr=False)
    intrinsics: Intrinsics
    features: dict[str, Any] = field(default_factory=dict)
    T_color_depth: np.ndarray = field(default_factory=lambda: np.eye(4))
    T_exposure_stamp: np.ndarray = field(default_factory=lambda: np.eye(4))

    @property
    def n_points(self) -> int:
        return sum(l.n for l in self.levels)

    @property
    def evicted(self) -> bool:
        return self.__dict__.get("gray") is None

    def evict(self, relocaliser) -> None:
        """Keep only what relocalisation needs, to bound memory on long runs.

        The ORB features are computed (and cached) first; the images and every level but the
        coarsest are dropped (about 130 kB stay instead of ~2 MB). A relocalisation against this
        keyframe is refined on its coarsest level only.
        """
        relocaliser.keyframe_features(self)
        self.gray = self.depth = None
        coarse = len(self.levels) - 1
        for i in range(coarse):
            lv = self.levels[i]
            self.levels[i] = KeyframeLevel(lv.intrinsics, np.zeros((0, 2), np.int64), np.zeros((4, 0), np.float32),
                                           np.zeros(0, np.float32), np.zeros((8, 0), np.float32),
                                           np.zeros((3, 0), np.float32), lv.median_depth)


def _keyframe_gray(self) -> np.ndarray | None:
    g = self.__dict__.get("gray")
    if callable(g):
        g = self.__dict__["gray"] = g()
    return g


def _set_keyframe_gray(self, value) -> None:
    self.__dict__["gray"] = value


Keyframe.gray = property(_keyframe_gray, _set_keyframe_gray, doc="``(H, W)`` uint8 undistorted intensities, or None.")

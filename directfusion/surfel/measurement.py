"""Per-frame surfel measurements: vertex and normal maps, eq. 18 radii and Keller confidences.

The functions are numpy (float32 for per-pixel arrays); :func:`measure` runs OpenCV's filters, then
one compiled pass over the cells (``_cells``: the float32 operations of the numpy chain it replaced,
in the same order, so the results are the same bit for bit). Depth is in metres with 0 meaning
"no measurement"; the camera is the pinhole ``Intrinsics`` of the undistorted image; pixel centres
are at integer coordinates (CONVENTIONS.md). Camera frame: x right, y down, z forward; normals
point towards the camera (``n . p < 0``).

:func:`measure` builds the :class:`Measurement` of one frame on a strided pixel grid (ElasticFusion
fuses every other pixel, the phase alternating between frames): the grid has ``(H // s, W // s)``
cells, cell ``(i, j)`` is pixel ``(u, v) = (phase + s j, phase + s i)``, and the per-frame filters
(smoothing for normals, edges, minimum depth) run at that resolution on ``s x s`` block means.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from directfusion.camera import Intrinsics
from directfusion.errors import ImageError
from directfusion.jit import kernel
from directfusion.surfel.config import FusionConfig

__all__ = [
    "Measurement",
    "measure",
    "vertex_map",
    "normal_map",
    "normals_from_neighbours",
    "surfel_radius",
    "keller_confidence",
    "check_frame",
]

SQRT2 = math.sqrt(2.0)


def check_frame(depth_m, color, intrinsics: Intrinsics, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Validate one frame at the boundary; returns ``(depth (H, W) float32, color uint8)``.

    The colour is ``(H, W, 3)`` RGB, or with ``stride`` > 1 also ``(H // stride, W // stride, 3)``:
    the colour at the stride grid's pixels only (see :func:`measure`). Non-finite depths are
    treated as "no measurement" (0), as are negative ones.
    """
    depth = np.asarray(depth_m)
    color = np.asarray(color)
    H, W = intrinsics.shape
    if depth.ndim != 2 or depth.shape != (H, W):
        raise ImageError(f"depth is {'x'.join(map(str, depth.shape[::-1]))}, the camera is {W}x{H}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise ImageError(f"depth must be float metres, got {depth.dtype} (use Frame.depth_m())")
    grid = (H // stride, W // stride, 3)
    if color.shape not in ((H, W, 3), grid) or color.dtype != np.uint8:
        also = f" (or {grid} at the stride grid's pixels)" if stride > 1 else ""
        raise ImageError(f"colour must be ({H}, {W}, 3) uint8 RGB{also}, got {color.shape} {color.dtype}")
    depth = depth.astype(np.float32, copy=False)
    if not np.isfinite(depth).all():
        depth = np.where(np.isfinite(depth), depth, np.float32(0))
    return depth, color


def vertex_map(depth: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Camera-frame points ``(H, W, 3)`` float32 of a pinhole depth image ``(H, W)`` (metres)."""
    H, W = intrinsics.shape
    if depth.shape != (H, W):
        raise ImageError(f"depth is {depth.shape[1]}x{depth.shape[0]}, the camera is {W}x{H}")
    xn = ((np.arange(W, dtype=np.float32) - np.float32(intrinsics.cx)) / np.float32(intrinsics.fx))
    yn = ((np.arange(H, dtype=np.float32) - np.float32(intrinsics.cy)) / np.float32(intrinsics.fy))
    d = depth.astype(np.float32, copy=False)
    return np.stack([xn[None, :] * d, yn[:, None] * d, d], axis=-1)


def normals_from_neighbours(pl, pr, pu, pd) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals from the left/right/up/down neighbour points, **component first** ``(3, ...)``.

    ``n = (p_down - p_up) x (p_right - p_left)`` (central differences), which points towards the
    camera for a surface seen from it. Returns ``(normals (3, ...) float32, ok (...) bool)``; ``ok``
    is False where the differences are degenerate (normal undefined), and those normals are zero.
    """
    ux, uy, uz = pr[0] - pl[0], pr[1] - pl[1], pr[2] - pl[2]
    vx, vy, vz = pd[0] - pu[0], pd[1] - pu[1], pd[2] - pu[2]
    nx = vy * uz - vz * uy
    ny = vz * ux - vx * uz
    nz = vx * uy - vy * ux
    norm = np.sqrt(nx * nx + ny * ny + nz * nz)
    ok = norm > 1e-12
    inv = np.where(ok, np.float32(1) / np.where(ok, norm, np.float32(1)), np.float32(0)).astype(np.float32)
    return np.stack([nx * inv, ny * inv, nz * inv]).astype(np.float32, copy=False), ok


def normal_map(depth: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Normals ``(H, W, 3)`` by central differences of a depth image, and their validity ``(H, W)``.

    A normal is valid where the pixel and its four neighbours have depth. Borders are invalid.
    """
    V = np.moveaxis(vertex_map(depth, intrinsics), -1, 0)  # (3, H, W)
    valid = depth > 0
    n = np.zeros_like(V)
    ok = np.zeros(depth.shape, bool)
    inner, ok_inner = normals_from_neighbours(V[:, 1:-1, :-2], V[:, 1:-1, 2:], V[:, :-2, 1:-1], V[:, 2:, 1:-1])
    n[:, 1:-1, 1:-1] = inner
    ok[1:-1, 1:-1] = (
        ok_inner & valid[1:-1, 1:-1] & valid[1:-1, :-2] & valid[1:-1, 2:] & valid[:-2, 1:-1] & valid[2:, 1:-1]
    )
    n[:, ~ok] = 0
    return np.moveaxis(n, 0, -1), ok


def surfel_radius(depth, normal_z, focal: float, max_factor: float = 2.0) -> np.ndarray:
    """Paper eq. 18: ``r = d sqrt(2) / (f |n_z|)``, clamped to ``max_factor * d sqrt(2) / f``.

    ``depth`` and ``normal_z`` broadcast (any shape); ``focal`` in pixels. Returns float32 metres.
    """
    d = np.asarray(depth, dtype=np.float32)
    nz = np.maximum(np.abs(np.asarray(normal_z, dtype=np.float32)), np.float32(1.0 / max_factor))
    return (d * np.float32(SQRT2 / focal)) / nz


def keller_confidence(u, v, cx: float, cy: float, half_diagonal: float, sigma: float = 0.6) -> np.ndarray:
    """Keller et al. 2013 measurement confidence ``exp(-gamma^2 / (2 sigma^2))``.

    ``gamma`` is the distance of pixel ``(u, v)`` (arrays, broadcast) from the principal point
    divided by ``half_diagonal`` (ElasticFusion: the image's half diagonal). Float32 in (0, 1].
    """
    du = np.asarray(u, dtype=np.float32) - np.float32(cx)
    dv = np.asarray(v, dtype=np.float32) - np.float32(cy)
    g2 = (du * du + dv * dv) / np.float32(half_diagonal**2)
    return np.exp(-g2 / np.float32(2 * sigma * sigma)).astype(np.float32)


@dataclass
class Measurement:
    """One frame's measurements on the stride grid, flattened to ``Ng = Hs * Ws`` cells.

    ``valid`` marks the cells to fuse. ``depth`` (the raw depth in range, 0 = none), ``depth_min``
    (minimum valid depth around the cell, ``inf`` where none) and ``weight`` are defined at every
    cell, for association and free-space tests. Vector arrays are component first ``(3, Ng)``.
    """

    stride: int
    phase: int
    grid_shape: tuple[int, int]  # (Hs, Ws)
    depth: np.ndarray  # (Ng,) float32
    depth_min: np.ndarray  # (Ng,) float32
    valid: np.ndarray  # (Ng,) bool
    points: np.ndarray  # (3, Ng) float32, camera frame (component first)
    normals: np.ndarray  # (3, Ng) float32, camera frame, unit where valid
    radius: np.ndarray  # (Ng,) float32, 0 where not valid
    weight: np.ndarray  # (Ng,) float32, Keller confidence of every cell
    color: np.ndarray  # (3, Ng) uint8 RGB
    gate: np.ndarray  # (Ng,) float32 association / free-space gate at the cell's depth (m)
    depth_valid: int = 0  # pixels of the full image with usable depth
    #: association bounds per cell (m, along the optical axis): a surfel at depth z > 0 in the cell
    #: is not occluded when ``z < z_far`` (0 without depth), consistent with a valid cell's
    #: measurement when also ``z > z_near`` (``+inf`` unless valid), and violates free space
    #: when ``z < z_free`` (in front of the cell's neighbourhood by more than the gate; 0 without
    #: depth)
    z_far: np.ndarray | None = None
    z_near: np.ndarray | None = None
    z_free: np.ndarray | None = None
    points_w: np.ndarray | None = None  # (3, Ng) float32, world frame (when measured with a pose)
    normals_w: np.ndarray | None = None  # (3, Ng) float32, world frame
    #: with a pose, the cells as the map's word groups (``(Ng, 4)`` float32 each, see
    #: :mod:`directfusion.surfel.store`): ``pc`` world point + weight, ``nt`` world normal + 0,
    #: ``cr`` colour + radius; ``points_w`` and ``normals_w`` are views into them
    words: dict | None = None

    @property
    def n_valid(self) -> int:
        return int(np.count_nonzero(self.valid))

    def cell_pixels(self, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates ``(u, v)`` of flattened cell indices."""
        Ws = self.grid_shape[1]
        i, j = np.divmod(cells, Ws)
        return self.phase + self.stride * j, self.phase + self.stride * i


class _GridCache:
    """Per (intrinsics, stride, phase) constant grids: rays of the cells and blocks, confidences."""

    def __init__(self):
        self._cache: dict = {}

    def get(self, intr: Intrinsics, stride: int, phase: int, sigma: float):
        key = (intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy, stride, phase, sigma)
        hit = self._cache.get(key)
        if hit is None:
            H, W = intr.shape
            Hs, Ws = H // stride, W // stride
            fx, fy, cx, cy = (np.float32(v) for v in (intr.fx, intr.fy, intr.cx, intr.cy))
            us = phase + stride * np.arange(Ws, dtype=np.float32)  # cell pixels
            vs = phase + stride * np.arange(Hs, dtype=np.float32)
            ub = stride * np.arange(Ws, dtype=np.float32) + np.float32((stride - 1) / 2)  # block centres
            vb = stride * np.arange(Hs, dtype=np.float32) + np.float32((stride - 1) / 2)
            xb, yb = ((ub - cx) / fx)[None, :], ((vb - cy) / fy)[:, None]
            hit = {
                "xc": ((us - cx) / fx)[None, :],
                "yc": ((vs - cy) / fy)[:, None],
                "xb": xb,
                "yb": yb,
                "inv_len_b": (1.0 / np.sqrt(xb * xb + yb * yb + 1)).astype(np.float32),
                "conf": keller_confidence(us[None, :], vs[:, None], intr.cx, intr.cy, math.hypot(W / 2, H / 2),
                                          sigma).reshape(-1),
                "zero2": np.zeros((Hs, Ws), np.float32),
            }
            hit["conf2"] = hit["conf"].reshape(Hs, Ws)
            if len(self._cache) > 16:
                self._cache.clear()
            self._cache[key] = hit
        return hit


_GRIDS = _GridCache()


def _subsample(img: np.ndarray, phase: int, s: int, Hs: int, Ws: int) -> np.ndarray:
    """``img[phase::s, phase::s]`` cropped to ``(Hs, Ws)``, contiguous. OpenCV's nearest-neighbour
    resize picks exactly those pixels (source ``floor(x s)``) about five times faster than numpy's
    strided copy of 3-byte pixels; used when its output size is the grid's."""
    src = img[phase:, phase:]
    if s > 1:
        out = cv2.resize(src, None, fx=1.0 / s, fy=1.0 / s, interpolation=cv2.INTER_NEAREST)
        if out.shape[:2] == (Hs, Ws):
            return out
    return np.ascontiguousarray(img[phase : phase + s * Hs : s, phase : phase + s * Ws : s])


_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))


def _odd(k: float) -> int:
    k = max(1, int(round(k)))
    return k if k % 2 else k + 1


@kernel
def _cells(dpad, dc, dmin, dmax, okc, xb, yb, inv_len_b, fx, fy, s, edge, min_nz, rfac, rmin, z0, sig2, sig0, gs, gmin,
           nx_o, ny_o, nz_o, ok_o, rad_o, gate_o, zfar_o, znear_o, zfree_o):
    """Per cell of the ``(Hs, Ws)`` grid: unit normals, validity, eq. 18 radii, gate and bounds.

    Why one loop: these were some forty numpy passes over the grid, each a call and a temporary;
    here each cell's values stay in registers. The operations are those of the numpy chain, in its
    order and in float32 (no fused multiply-add: no fastmath), so the bytes are the same
    (``tests/surfel/test_measurement.py`` keeps that chain as the reference). ``dpad`` is the
    smoothed block depth with a one-cell zero border; ``okc`` the cross erosion of its validity;
    scalars are float32. Central differences, ``s`` pixels either side, of the pinhole points
    ``p = D (x, y, 1)`` around the block centre ``(x, y)``, in closed form: with ``a = Dr - Dl``,
    ``b = Dr + Dl``, ``c = Dd - Du``, ``e = Dd + Du``, ``(p_d - p_u) x (p_r - p_l) * fx fy / s =
    (a e fx, c b fy, -(x a e fx + y c b fy + s e b))``, whose dot product with the direction to the
    camera ``-(x, y, 1)`` is ``s e b > 0``. A cell is valid where it has depth, ``okc``, no jump
    above ``edge`` relative depth in its window, a defined normal and ``|n . ray| >= min_nz``.
    Bounds (see :class:`Measurement`): ``z_far = d + gate`` (0 without depth), ``z_near = d -
    gate`` (``+inf`` unless valid), ``z_free = min(window minimum, d) - gate`` (0 without depth).
    """
    Hs, Ws = dc.shape
    zero = np.float32(0)
    one = np.float32(1)
    tiny = np.float32(1e-20)
    inf = np.float32(np.inf)
    for i in range(Hs):
        ybi = yb[i]
        for j in range(Ws):
            dl = dpad[i + 1, j]
            dr = dpad[i + 1, j + 2]
            du = dpad[i, j + 1]
            dd = dpad[i + 2, j + 1]
            hb = dr + dl
            he = dd + du
            nx = (dr - dl) * he * fx
            ny = (dd - du) * hb * fy
            eb = hb * he * s
            nz = -((nx * xb[j] + ny * ybi) + eb)
            norm = np.sqrt((nx * nx + ny * ny) + nz * nz)
            d = dc[i, j]
            has = d > zero
            mn = dmin[i, j]
            ok = (okc[i, j] != 0) & has & ((dmax[i, j] - mn) <= edge * d) & (norm > tiny)
            inv = one / max(norm, tiny)
            ebn = eb * inv * inv_len_b[i, j]
            ok = ok & (ebn >= min_nz)
            nx *= inv
            ny *= inv
            nz *= inv
            nx_o[i, j] = nx
            ny_o[i, j] = ny
            nz_o[i, j] = nz
            ok_o[i, j] = ok
            rad_o[i, j] = (d * rfac) / max(abs(nz), rmin) * (one if ok else zero)
            t = d - z0
            t = ((t * t) * sig2 + sig0) * gs + gmin
            hf = one if has else zero
            gate_o[i, j] = t
            zfar_o[i, j] = (d + t) * hf
            znear_o[i, j] = (d - t) if ok else inf
            zfree_o[i, j] = (min(mn, d) - t) * hf


def measure(depth: np.ndarray, color: np.ndarray, intrinsics: Intrinsics, config: FusionConfig, phase: int = 0,
            T_world_cam: np.ndarray | None = None) -> Measurement:
    """Measurements of one frame on the stride grid (see module doc).

    Args:
        depth: ``(H, W)`` float32 metres, 0 = none (checked by :func:`check_frame`).
        color: ``(H, W, 3)`` uint8 RGB, or ``(H // s, W // s, 3)``: the colour at the grid's pixels
            only (for this ``phase``; an undistorting caller resamples only those, a quarter of
            the image at stride 2: :meth:`~directfusion.preprocess.Undistorter.color_at_grid`).
        intrinsics: pinhole camera of both images.
        config: fusion parameters (depth range, stride, smoothing, edge and grazing thresholds).
        phase: grid offset in pixels, ``0 <= phase < stride``.
        T_world_cam: ``(4, 4)`` camera pose; when given, ``points_w`` and ``normals_w`` hold the
            points and normals in the world frame too (the map fuses in world coordinates).

    The grid has ``(H // s, W // s)`` cells for every phase; cell ``(i, j)`` lies in the ``s x s``
    block of pixels ``[s j, s j + s) x [s i, s i + s)``. Vertices (and colours) are the raw depth
    at the cell's pixel. Normals (and hence eq. 18 radii) come from central differences of the
    block-mean depth box-filtered over about ``normal_window`` pixels (ElasticFusion filters depth
    for normals only), ``s`` pixels either side. A cell is fused when its pixel has depth, the four
    neighbouring blocks have some, no relative depth jump above ``edge_jump`` lies within the
    filter window, and the surface is not grazing (``|n . ray| >= min_normal_z``).
    """
    s = int(config.stride)
    if not 0 <= phase < s:
        raise ValueError(f"phase {phase} outside [0, {s})")
    H, W = intrinsics.shape
    Hs, Ws = H // s, W // s
    Ng = Hs * Ws
    f32 = np.float32
    # the depth in [min_depth, max_depth), 0 elsewhere (two OpenCV passes: d > min, then d < max)
    below_max = float(np.nextafter(f32(config.max_depth), f32(0)))
    dz = cv2.threshold(np.ascontiguousarray(depth, f32), float(f32(config.min_depth)), 0, cv2.THRESH_TOZERO)[1]
    dz = cv2.threshold(dz, below_max, 0, cv2.THRESH_TOZERO_INV, dst=dz)[1]
    n_depth = int(cv2.countNonZero(dz))
    g = _GRIDS.get(intrinsics, s, phase, config.confidence_sigma)
    big = f32(1e6)

    # block means of the valid depth (the grid's resolution), then a box filter over them (the
    # divisors clamped away from 0 where the dividends are 0: 0 / 0 is nan)
    if s > 1:
        dzc = dz[: Hs * s, : Ws * s]
        area = cv2.resize(dzc, (Ws, Hs), interpolation=cv2.INTER_AREA)
        frac = cv2.resize(cv2.threshold(dzc, 0, 1, cv2.THRESH_BINARY)[1], (Ws, Hs), interpolation=cv2.INTER_AREA)
        bvalid = frac > 0
        bmean = area / np.maximum(frac, f32(1e-30))
        # the block means with ``big`` where a block has no depth (for the window minimum)
        bmin_src = cv2.add(bmean, cv2.threshold(frac, 0, float(big), cv2.THRESH_BINARY_INV)[1])
    else:
        bvalid, bmean = dz > 0, dz
        bmin_src = cv2.add(dz, cv2.threshold(dz, 0, float(big), cv2.THRESH_BINARY_INV)[1])
    k = _odd(config.normal_window / s)
    if k > 1:
        ssum = cv2.boxFilter(bmean, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
        cnt = cv2.boxFilter(bvalid.view(np.uint8), cv2.CV_32F, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
        svalid = cnt > 0
        ds = ssum / np.maximum(cnt, f32(1))
    else:
        svalid, ds = bvalid, bmean
    kern = np.ones((max(k, 3), max(k, 3)), np.uint8)
    dmin = cv2.erode(bmin_src, kern, borderType=cv2.BORDER_CONSTANT, borderValue=float(big))
    dmax = cv2.dilate(bmean, kern, borderType=cv2.BORDER_CONSTANT, borderValue=0)

    dc = np.ascontiguousarray(dz[phase : phase + s * Hs : s, phase : phase + s * Ws : s])  # the cells' depth
    # the four neighbouring blocks' windows have depth: an erosion with a cross (the centre's
    # window has depth wherever the cell has)
    okc = cv2.erode(svalid.view(np.uint8), _CROSS, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    # the rest per cell in one pass (_cells): normals, validity, eq. 18 radii, gates and bounds
    dpad = cv2.copyMakeBorder(ds, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    noise = config.depth_noise
    focal = 0.5 * (intrinsics.fx + intrinsics.fy)
    nx, ny, nz, radius, gate, z_far, z_near, z_free = (np.empty((Hs, Ws), f32) for _ in range(8))
    ok = np.empty((Hs, Ws), bool)
    _cells(dpad, dc, dmin, dmax, okc, g["xb"].reshape(Ws), g["yb"].reshape(Hs), g["inv_len_b"], f32(intrinsics.fx),
           f32(intrinsics.fy), f32(s), f32(config.edge_jump), f32(config.min_normal_z), f32(SQRT2 / focal),
           f32(1.0 / config.radius_max_factor), f32(noise.z0), f32(noise.sigma2), f32(noise.sigma0),
           f32(config.gate_sigmas), f32(config.gate_min), nx, ny, nz, ok, radius, gate, z_far, z_near, z_free)
    okf = ok.reshape(Ng)
    dcf = dc.reshape(Ng)

    # the cells' colours (sampled as 4-byte pixels)
    if color.shape[:2] == (Hs, Ws):  # already the grid's pixels
        col_c = cv2.cvtColor(np.ascontiguousarray(color), cv2.COLOR_RGB2RGBA)
    else:
        rgba = cv2.cvtColor(color, cv2.COLOR_RGB2RGBA).view(np.uint32).reshape(H, W)
        col_c = np.ascontiguousarray(rgba[phase : phase + s * Hs : s, phase : phase + s * Ws : s]).view(np.uint8)
    cr = col_c.reshape(Ng, 4).astype(f32)
    cr[:, 3] = radius.reshape(Ng)
    col = col_c.reshape(Ng, 4)[:, 0:3].T  # (3, Ng) view

    dmin_g = dmin.reshape(Ng)
    dmin_g[dmin_g >= big] = np.inf

    # camera-frame points and normals, and with a pose the map's word groups by one 4x5 transform
    # each (OpenCV's 4-channel path; a matrix product would start BLAS threads that compete
    # with the fusion thread): world point + weight, world normal + 0, colour + radius
    cam = cv2.merge([g["xc"] * dc, g["yc"] * dc, dc, g["conf2"]]).reshape(Ng, 4)
    nrm = cv2.merge([nx, ny, nz, g["zero2"]]).reshape(Ng, 4)
    points, normals = cam[:, 0:3].T, nrm[:, 0:3].T
    points_w = normals_w = words = None
    if T_world_cam is not None:
        A = np.zeros((4, 5), f32)
        A[:3, :3] = np.asarray(T_world_cam[:3, :3], f32)
        A[:3, 4] = np.asarray(T_world_cam[:3, 3], f32)
        A[3, 3] = 1
        pc = cv2.transform(cam.reshape(Ng, 1, 4), A).reshape(Ng, 4)
        A[:3, 4] = 0
        A[3, 3] = 0
        nt = cv2.transform(nrm.reshape(Ng, 1, 4), A).reshape(Ng, 4)
        words = {"pc": pc, "nt": nt, "cr": cr}
        points_w, normals_w = pc[:, 0:3].T, nt[:, 0:3].T
    return Measurement(
        z_far=z_far.reshape(Ng),
        z_near=z_near.reshape(Ng),
        z_free=z_free.reshape(Ng),
        points_w=points_w,
        normals_w=normals_w,
        words=words,
        stride=s,
        phase=phase,
        grid_shape=(Hs, Ws),
        depth=dcf,
        depth_min=dmin_g,
        valid=okf,
        points=points,
        normals=normals,
        radius=cr[:, 3],
        weight=g["conf"],
        color=col,
        gate=gate.reshape(Ng),
        depth_valid=n_depth,
    )

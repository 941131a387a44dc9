"""``exact``: depth-to-colour registration bit-identical to librealsense's ``rs.align(rs.stream.color)``.

What ``rs.align`` does (pyrealsense2 2.59 on x86-64 runs the SSE path, ``src/proc/sse/sse-align.cpp``;
the steps below were checked against its output, see tests/align/test_exact.py):

1. Once per depth intrinsics: for every depth pixel ``(u, v)`` the normalised coordinates of its
   top-left and bottom-right corners, ``x = ((float)u ∓ 0.5 - ppx) / fx`` (float32). Only the
   ``inverse_brown_conrady`` model is applied here, in one forward step of the polynomial (not
   iterated); any other depth distortion is ignored.
2. Per frame, per corner, in float32 with this association:
   ``d = float(z) * depth_scale; px = d * x; py = d * y;``
   ``X = r0*px + (r3*py + (r6*d + t0))`` (``r`` column-major, likewise Y, Z), ``x' = X / Z``;
   the colour camera's ``modified_brown_conrady`` distortion is applied to ``x'`` (no other
   colour model: ``brown_conrady`` and ``inverse_brown_conrady`` coefficients are ignored);
   ``u' = x' * fx + ppx``, and the integer corner is ``trunc(u' + 0.5)`` (``cvttps2dq``:
   truncation toward zero; NaN and out-of-range give ``INT32_MIN``).
3. When the depth camera has fewer pixels per degree than the colour camera (``rs2_fov``), or for
   the "special" resolutions 640x480 -> 640x360 and 640x240 -> 320x180, both corners are used
   and the inclusive rectangle between them is filled; otherwise the top-left corner alone (one
   pixel) is.
4. Rectangles are clipped to the image pixel by pixel; overlaps keep the smaller depth. The value
   written is the depth camera's own z (not the z in the colour frame).

The public source we read (librealsense up to 2.57, ``sse-align.cpp``) rounds with
``_mm_cvtps_epi32`` and uses the x tangential term in y's ``modified_brown_conrady``
distortion; the 2.59.1 wheel truncates (its binary holds ``cvttps2dq``, no ``cvtps2dq``) and uses
the y term: that is what is reproduced, and what the tests check against ``rs.align`` itself.

How it is fast and still exact (the *guard band*)
-------------------------------------------------
Reproducing every float32 operation costs about 55 passes over the pixels. Most of that work
depends on the pixel only, not on its depth: with ``A, B, C`` the corner's ray turned into the
colour frame, ``u' + 0.5 = Pu + Qu / (z + E)`` with per-pixel constants ``Pu, Qu, E`` (float64,
stored as float32), and likewise ``v'``. The fast path evaluates that (one add, one divide, one
add per coordinate) in *fixed point*: the tables are scaled by ``S = 2^k`` and offset by the
"magic" constant ``1.5 * 2^23``, so the float32 result's bit pattern *is* the integer
``round(S * (u' + 0.5)) + m`` (no conversion pass), its high bits ``floor(u' + 0.5)`` and its low
bits the fraction.

Re-association changes float32 rounding, so the fast coordinate differs from librealsense's by
a few 1e-4 px. Where that matters is exactly where ``u' + 0.5`` lies close to an integer: a pixel
is *flagged* when any of its coordinates lies within ``m / S`` of an integer, ``m / S`` bounding
(per depth bucket, from the tables: :meth:`ExactAligner.error_bound`) the sum of both
computations' worst-case float32 errors with a 1.5x margin. Flagged pixels (about 1-2%) and
rectangles outside the size classes are recomputed with librealsense's exact operation order
(:func:`rs_corners`). Elsewhere the fast floor equals librealsense's truncation: exact by
construction. The one place where floor and truncation differ (``-1 < p < 0``) is the row and
column just before the image, handled by folding them into the first row and column
(:meth:`~directfusion.align.raster.ZBuffer.compose`). Rectangles are then drawn with one
scatter-min (:mod:`directfusion.align.raster`), and only the depth pixels that can reach the
colour image are processed (:mod:`directfusion.align.crop`).

The colour camera's ``modified_brown_conrady`` distortion does not fit the fast form: with it,
every corner takes the exact operation order (slower, equally exact).

Bit-identity needs the device's float32 calibration: intrinsics, depth scale and the
``depth_to_color`` extrinsic survive a rig file exactly when the rig keeps the extrinsic as given
(colour camera as reference, as the RealSense reader builds it); see CONVENTIONS.md.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch

from directfusion.align.crop import MAX_DEPTH, Crop, Domain, PlanCache, crop_of
from directfusion.align.planned import PlannedAligner
from directfusion.align.parallel import default_threads, one_torch_thread, run_ranges
from directfusion.align.raster import EMPTY_KEY, INT32_MIN, SlotLayout, ZBuffer, decode_keys, encode_values
from directfusion.camera import Intrinsics

__all__ = ["RsExtrinsics", "ExactAligner", "rs_fov", "uses_both_corners", "rs_corners"]

log = logging.getLogger(__name__)

f32 = np.float32
_U32 = 2.0 ** -24  # float32 unit roundoff
_MAGIC = 1.5 * 2.0 ** 23  # float32 values in [2^23, 2^24) are integers: adding this rounds to one
_MAGIC_BITS = 0x4B400000  # the bit pattern of _MAGIC (low 22 bits zero)
_MARGIN_PX = 4.0  # depth pixels whose rectangles stay this far outside the image are skipped


@dataclass(frozen=True)
class RsExtrinsics:
    """A librealsense ``rs2_extrinsics``: ``rotation`` 9 floats **column-major**, ``translation`` 3 floats (m).

    ``p_to = R p_from + t``.
    """

    rotation: tuple[float, ...]
    translation: tuple[float, ...]

    @classmethod
    def from_T(cls, T_to_from: np.ndarray) -> "RsExtrinsics":
        """From a 4x4 ``T_to_from`` (row-major rotation), as librealsense would hold it in float32."""
        T = np.asarray(T_to_from, dtype=np.float64)
        R = T[:3, :3]
        return cls(tuple(float(v) for v in R.T.reshape(-1)), tuple(float(v) for v in T[:3, 3]))

    def R_row_major(self) -> np.ndarray:
        return np.asarray(self.rotation, dtype=np.float64).reshape(3, 3).T

    def as_float32(self) -> tuple[list[np.float32], list[np.float32]]:
        return [f32(v) for v in self.rotation], [f32(v) for v in self.translation]


def _coeffs32(intr: Intrinsics) -> list[np.float32]:
    c = intr.distortion.coeffs if intr.distortion.coeffs else (0.0,) * 5
    return [f32(v) for v in c]


def rs_fov(intr: Intrinsics) -> tuple[np.float32, np.float32]:
    """librealsense ``rs2_fov`` (degrees), in float32."""
    ppx, ppy, fx, fy = f32(intr.cx), f32(intr.cy), f32(intr.fx), f32(intr.fy)
    h = f32(0.5)
    fov_x = (np.arctan2(ppx + h, fx) + np.arctan2(f32(intr.width) - (ppx + h), fx)) * f32(57.2957795)
    fov_y = (np.arctan2(ppy + h, fy) + np.arctan2(f32(intr.height) - (ppy + h), fy)) * f32(57.2957795)
    return f32(fov_x), f32(fov_y)


def uses_both_corners(depth: Intrinsics, color: Intrinsics) -> bool:
    """True when ``rs.align`` fills the corner rectangle (else it writes the top-left corner's pixel)."""
    fd, fc = rs_fov(depth), rs_fov(color)
    ppa_d = (f32(depth.width) / fd[0], f32(depth.height) / fd[1])
    ppa_c = (f32(color.width) / fc[0], f32(color.height) / fc[1])
    special = (depth.width, depth.height, color.width, color.height) in ((640, 240, 320, 180), (640, 480, 640, 360))
    return bool(ppa_d[0] < ppa_c[0] or ppa_d[1] < ppa_c[1] or special)


def _corner_maps(depth: Intrinsics, offset: float, grid: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """librealsense ``pre_compute_x_y_map`` for one corner: ``(N,)`` float32 x and y.

    ``grid``: on the ``(H + 1) x (W + 1)`` grid of pixel positions (one more row and column),
    where the ``-0.5`` corner of pixel ``(u + 1, v + 1)`` is, value for value, the ``+0.5`` corner
    of pixel ``(u, v)`` (``(float)(u + 1) - 0.5 == (float)u + 0.5``).
    """
    H, W = depth.height + int(grid), depth.width + int(grid)
    u = np.arange(W, dtype=np.float32) + f32(offset)
    v = np.arange(H, dtype=np.float32) + f32(offset)
    x1 = (u - f32(depth.cx)) / f32(depth.fx)
    y1 = (v - f32(depth.cy)) / f32(depth.fy)
    x = np.broadcast_to(x1[None, :], (H, W)).astype(np.float32)
    y = np.broadcast_to(y1[:, None], (H, W)).astype(np.float32)
    if depth.distortion.model == "inverse_brown_conrady" and not depth.distortion.is_identity:
        c = _coeffs32(depth)
        one, two = f32(1), f32(2)
        r2 = x * x + y * y
        f = one + c[0] * r2 + c[1] * r2 * r2 + c[4] * r2 * r2 * r2
        ux = x * f + two * c[2] * x * y + c[3] * (r2 + two * x * x)
        uy = y * f + two * c[3] * x * y + c[2] * (r2 + two * y * y)
        x, y = ux, uy
    return np.ascontiguousarray(x.reshape(-1)), np.ascontiguousarray(y.reshape(-1))


def _distort_modified_bc(x: np.ndarray, y: np.ndarray, c: list[np.float32], w: list[np.ndarray] | None = None
                         ) -> tuple[np.ndarray, np.ndarray]:
    """The SSE path's ``modified_brown_conrady`` distortion, same association, float32.

    ``x`` and ``y`` are overwritten with the result; ``w``: five work arrays like ``x`` (allocated
    when None). Operation by operation::

        r2 = x*x + y*y;  r3 = c1*(r2*r2) + c4*(r2*(r2*r2));  f = 1 + (c0*r2 + r3)
        xf = x*f;  yf = y*f
        dx = xf + (2*(c2*(xf*yf)) + c3*(r2 + 2*(xf*xf)))
        dy = yf + (2*(c3*(xf*yf)) + c2*(r2 + 2*(yf*yf)))
    """
    one, two = f32(1), f32(2)
    r2, a, b, xy, t = w if w is not None else [np.empty_like(x) for _ in range(5)]
    np.multiply(x, x, out=r2)
    np.multiply(y, y, out=a)
    r2 += a
    np.multiply(r2, r2, out=a)  # r2*r2
    np.multiply(r2, a, out=b)  # r2*(r2*r2)
    a *= c[1]
    b *= c[4]
    a += b  # r3
    np.multiply(r2, c[0], out=b)
    b += a  # c0*r2 + r3
    b += one  # f
    x *= b  # xf
    y *= b  # yf
    np.multiply(x, y, out=xy)
    _tangential(x, xy, r2, c[3], c[2], two, a, t)  # r4, then dx - xf
    _tangential(y, xy, r2, c[2], c[3], two, a, b)  # r5, then dy - yf
    x += t  # dx
    y += b  # dy
    return x, y


def _tangential(u, xy, r2, c_sq, c_xy, two, a, out) -> None:
    """``out = 2 c_xy xy + c_sq (r2 + 2 u²)``, one tangential term, in librealsense's float32
    operation order (``a``: scratch)."""
    np.multiply(u, u, out=a)
    a *= two
    a += r2
    a *= c_sq
    np.multiply(xy, c_xy, out=out)
    out *= two
    out += a


def _check_trunc_semantics() -> bool:
    """numpy's float32 -> int32 cast must give INT32_MIN for NaN / out of range (x86 cvttps2dq)."""
    probe = np.array([np.nan, np.inf, -np.inf, 3e9, -3e9, -0.7, 2.9] * 3, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        got = probe.astype(np.int32)
    want = np.array([INT32_MIN] * 5 + [0, 2], dtype=np.int32)
    return bool(np.array_equal(got, np.tile(want, 3)))


_FAST_TRUNC = _check_trunc_semantics()


def _trunc_i32(a: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """C-style ``cvttps2dq``: truncation toward zero, INT32_MIN for NaN and |a| >= 2^31."""
    if out is None:
        out = np.empty(a.shape, np.int32)
    with np.errstate(invalid="ignore"):
        np.copyto(out, a, casting="unsafe")
    if not _FAST_TRUNC:  # pragma: no cover - non-x86 platforms
        bad = ~(np.abs(a) < f32(2147483648.0))
        out[bad] = INT32_MIN
    return out


def rs_corners(z: np.ndarray, maps: list[tuple[np.ndarray, np.ndarray]], depth_to_color: RsExtrinsics,
               depth_scale: float, color: Intrinsics, work: np.ndarray | None = None,
               iwork: np.ndarray | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """librealsense's integer corners, operation for operation (float32).

    ``z``: ``(N,)`` uint16 depth; ``maps``: per corner the ``(N,)`` float32 ``x, y`` of those
    pixels (:func:`_corner_maps`). Returns per corner ``(x, y)`` int32 ``trunc(u' + 0.5)``.
    Works in place on fifteen float32 arrays of ``N`` (fresh temporaries per operation would
    page-fault): ``work`` ``(15, >= N)`` float32 and ``iwork`` ``(4, >= N)`` int32 to reuse
    (the results are then views of ``iwork``).
    """
    r, t = depth_to_color.as_float32()
    mbc = color.distortion.model == "modified_brown_conrady" and not color.distortion.is_identity
    coeffs = _coeffs32(color)
    fx, fy, ppx, ppy, half = f32(color.fx), f32(color.fy), f32(color.cx), f32(color.cy), f32(0.5)
    n = z.shape[0]
    if work is None:
        work = np.empty((15, n), np.float32)
    if iwork is None:
        iwork = np.empty((4, n), np.int32)
    dd, zr0, zr1, zr2, px, py, X, Y, Z, tmp = (work[i, :n] for i in range(10))
    dist_work = [work[i, :n] for i in range(10, 15)]
    out = []
    with np.errstate(all="ignore"):
        np.multiply(z, f32(depth_scale), out=dd)  # float(z) * depth_scale (the cast is exact)
        for zr, ri, ti in ((zr0, r[6], t[0]), (zr1, r[7], t[1]), (zr2, r[8], t[2])):
            np.multiply(dd, ri, out=zr)
            zr += ti
        for mx, my in maps:
            np.multiply(dd, mx, out=px)
            np.multiply(dd, my, out=py)
            for A, ra, rb, zr in ((X, r[3], r[0], zr0), (Y, r[4], r[1], zr1), (Z, r[5], r[2], zr2)):
                np.multiply(py, ra, out=A)  # (r3*py + zr) + r0*px
                A += zr
                np.multiply(px, rb, out=tmp)
                A += tmp
            X /= Z
            Y /= Z
            if mbc:
                _distort_modified_bc(X, Y, coeffs, dist_work)
            X *= fx
            X += ppx
            X += half
            Y *= fy
            Y += ppy
            Y += half
            c = len(out)
            out.append((_trunc_i32(X, iwork[2 * c, :n]), _trunc_i32(Y, iwork[2 * c + 1, :n])))
    return out


def _int32_ok(layout: SlotLayout, bias: int) -> bool:
    """Every partial sum of ``x + wp y + plane w + k plane h`` on biased pixels fits in int32."""
    big = bias + 2 * max(layout.wp, layout.hp)
    return layout.wp * big + big + (layout.k + 2) * layout.k * layout.plane < 2 ** 31 - 1


@dataclass
class _Plan:
    """Everything the fast path needs for one depth bucket (see :mod:`directfusion.align.crop`)."""

    crop: Crop | None  # None: no depth pixel can reach the image
    fast: bool  # False: the error bound is too large here; take the exact operation order
    domain: Domain | None = None
    bound_px: float = 0.0
    bits: int = 0  # fixed point: S = 2^bits units per pixel
    m: int = 0  # guard band half-width, in units of 1/S
    classes_ok: bool = False  # every rectangle's size is in the classes, for every depth (proved)
    tables: tuple[np.ndarray, ...] | None = None  # (E, Qu, Pu, Qv, Pv) float32 on the domain (both corners)
    bias: tuple[int, int] = (0, 0)  # (x, y): the fast integer coordinate is pixel + bias
    int32_ok: bool = False  # the slot chain cannot overflow int32 (torch's fused multiply-adds)


class ExactAligner(PlannedAligner):
    """``rs.align``-identical registration for one (depth, colour, extrinsic, depth scale) set.

    Built once; :meth:`__call__` registers one depth image ``(H_d, W_d)`` uint16 to the colour grid
    ``(H_c, W_c)`` uint16. ``fast=False`` takes librealsense's operation order for every pixel
    (the reference the fast path is tested against). Not thread-safe (it reuses buffers): one
    instance per thread.
    """

    def __init__(self, depth: Intrinsics, color: Intrinsics, depth_to_color: RsExtrinsics, depth_scale: float,
                 threads: int | None = None, fast: bool = True):
        self.threads = default_threads() if threads is None else max(1, int(threads))
        self.depth = depth
        self.color = color
        self.extrinsics = depth_to_color
        self.depth_scale = float(depth_scale)
        self.both_corners = uses_both_corners(depth, color)
        self._mbc = color.distortion.model == "modified_brown_conrady" and not color.distortion.is_identity
        self._maps = [_corner_maps(depth, -0.5)]
        self._maps_grid = None
        self._maps_rows: np.ndarray | None = None  # (N, 2 * corners) float32: one gather per pixel
        if self.both_corners:
            self._maps.append(_corner_maps(depth, 0.5))
            self._maps_grid = _corner_maps(depth, -0.5, grid=True)
            g = [m.reshape(depth.height + 1, depth.width + 1) for m in self._maps_grid]
            H, W = depth.height, depth.width
            if not all(np.array_equal(g[i][1:, 1:].reshape(-1), self._maps[1][i]) and
                       np.array_equal(g[i][:H, :W].reshape(-1), self._maps[0][i]) for i in (0, 1)):
                log.warning("exact: corner maps do not repeat on the pixel grid; exact operation order only")
                fast = False
        n = depth.width * depth.height
        self._n = n
        # Rectangle size classes: the corners of a depth pixel lie about s = fx_colour / fx_depth
        # colour pixels apart, so x1 - x0 is floor(s) or ceil(s) (another value: explicit fill).
        s = min(color.fx / depth.fx, color.fy / depth.fy)
        self._lo = max(0, int(np.floor(s))) if self.both_corners else 0
        self._k = 2 if self.both_corners else 1
        self._zbuf = ZBuffer(color.height, color.width, max_class=self._lo + self._k)
        # guard planes: a flagged pixel's fast class may be off by one in each axis
        self._layout = self._zbuf.slot_layout(self._k, self._lo, self._lo, fold=True,
                                              guard=self._k + 1 if self.both_corners else 0)
        self._reference_layout = self._zbuf.slot_layout(self._k, self._lo, self._lo)
        self._plain_layout = self._reference_layout  # truncated integers: no fold, no guard
        ignored = []
        if depth.distortion.model != "inverse_brown_conrady" and not depth.distortion.is_identity:
            ignored.append(f"depth {depth.distortion.model}")
        if color.distortion.model != "modified_brown_conrady" and not color.distortion.is_identity:
            ignored.append(f"colour {color.distortion.model}")
        self.ignored_distortion = ignored
        if ignored:
            log.warning("exact (rs.align) mode ignores the %s distortion coefficients, as rs.align does; "
                        "use method w-matrix to apply them", " and ".join(ignored))
        self.fast = bool(fast) and not self._mbc
        self._plans = PlanCache(4)
        self._geometry: list[dict[str, np.ndarray]] | None = None
        self._grid: dict[str, np.ndarray] | None = None
        self._keys_full = np.empty(n, np.int16)
        lay = self._layout
        self._slot_weights = np.array([1, lay.wp, lay.plane, lay.k * lay.plane], np.uint32)

        self._bufs: dict[str, np.ndarray] | None = None
        self._op_bufs: tuple[np.ndarray, ...] | None = None
        self.last_stats: dict[str, float] = {}

    # -- per-bucket plans -------------------------------------------------------------------------
    def _geometry_of(self, mx32: np.ndarray, my32: np.ndarray) -> dict[str, np.ndarray]:
        """Per sample point, float64: the colour-frame ray ``A, B, C``, ``E, Qu, Pu, Qv, Pv``."""
        r, t = (np.asarray(v, np.float64) for v in self.extrinsics.as_float32())
        s = float(f32(self.depth_scale))
        c = self.color
        fx, fy, ppx, ppy = (float(f32(v)) for v in (c.fx, c.fy, c.cx, c.cy))
        mx, my = mx32.astype(np.float64), my32.astype(np.float64)
        A = r[0] * mx + r[3] * my + r[6]
        B = r[1] * mx + r[4] * my + r[7]
        C = r[2] * mx + r[5] * my + r[8]
        with np.errstate(divide="ignore", invalid="ignore"):
            E = t[2] / (s * C)
            Pu = fx * A / C + ppx + 0.5
            Qu = fx * (t[0] - t[2] * A / C) / (s * C)
            Pv = fy * B / C + ppy + 0.5
            Qv = fy * (t[1] - t[2] * B / C) / (s * C)
        return dict(A=A, B=B, C=C, E=E, Pu=Pu, Qu=Qu, Pv=Pv, Qv=Qv,
                    aX=np.abs(r[0] * mx) + np.abs(r[3] * my) + abs(r[6]),
                    aY=np.abs(r[1] * mx) + np.abs(r[4] * my) + abs(r[7]),
                    aZ=np.abs(r[2] * mx) + np.abs(r[5] * my) + abs(r[8]))

    def _rays(self) -> list[dict[str, np.ndarray]]:
        """Per corner, per depth pixel (flat ``(H * W,)``): :meth:`_geometry_of` of its corner."""
        if self._geometry is not None:
            return self._geometry
        if self._maps_grid is None:
            self._geometry = [self._geometry_of(*self._maps[0])]
            return self._geometry
        H, W = self.depth.height, self.depth.width
        grid = self._geometry_of(*self._maps_grid)
        self._grid = grid
        corners = []
        for sl in ((slice(0, H), slice(0, W)), (slice(1, H + 1), slice(1, W + 1))):
            corners.append({k: np.ascontiguousarray(v.reshape(H + 1, W + 1)[sl]).reshape(-1) for k, v in grid.items()})
        self._geometry = corners
        return corners

    def error_bound(self, z_lo: float, relevant: np.ndarray | None = None, bits: int = 12) -> float:
        """Worst-case |fast - librealsense| of ``u' + 0.5``, ``v' + 0.5`` (px) for depths in
        ``[z_lo, 65536]``, over the ``relevant`` pixels (first-order float32 error analysis).

        librealsense's float32 chain rounds each term of a product sum at most five times, so its
        error is at most ``6u fx (sum|terms of X| + |x'| sum|terms of Z|) / |Z| + u (fx |x'| + 2 |u'|
        + 1)`` (one u of margin per term);
        the fast path's is the table and result roundings (``1 / S``), ``|parallax| (4u + u |E| /
        |z + E|)``, and for the second corner, which shares the first corner's denominator
        ``z + E_0``, ``|Q| |E_1 - E_0| / |(z + E_0)(z + E_1)|``. Every term is monotonic in ``z``,
        so the extremes sit at the interval's ends.
        """
        r, t = (np.asarray(v, np.float64) for v in self.extrinsics.as_float32())
        s = float(f32(self.depth_scale))
        c = self.color
        S = 2.0 ** bits
        rays = self._rays()
        E0 = rays[0]["E"]
        worst = 0.0
        for g in rays:
            for axis, P, Q, a, tc, focal in (("u", g["Pu"], g["Qu"], g["aX"], t[0], c.fx),
                                             ("v", g["Pv"], g["Qv"], g["aY"], t[1], c.fy)):
                terms = []
                with np.errstate(divide="ignore", invalid="ignore"):
                    for z in (z_lo, MAX_DEPTH):
                        d = z * s
                        Z = d * g["C"] + t[2]
                        N = d * (g["A"] if axis == "u" else g["B"]) + tc
                        xq = np.abs(N / Z)
                        ratio = (d * a + abs(tc)) / np.abs(Z) + xq * (d * g["aZ"] + abs(t[2])) / np.abs(Z)
                        U = np.abs(P + Q / (z + g["E"]))
                        e_exact = 6 * _U32 * focal * ratio + _U32 * (focal * xq + 2 * U + 1)
                        e_fast = 1.0 / S + np.abs(Q / (z + g["E"])) * (4 * _U32 + _U32 * np.abs(g["E"] / (z + g["E"])))
                        if g is not rays[0]:
                            e_fast = e_fast + np.abs(Q) * np.abs(g["E"] - E0) / np.abs((z + E0) * (z + g["E"]))
                        terms.append(e_exact + e_fast)
                e = np.maximum(terms[0], terms[1])
                if relevant is not None:
                    e = e[relevant.reshape(-1)]
                if e.size:
                    m = float(np.max(e))
                    worst = max(worst, m if np.isfinite(m) else np.inf)
        return worst

    def _ranges(self, z_lo: float) -> tuple[dict[str, np.ndarray], bool]:
        """Per depth pixel, over both corners and depths ``[z_lo, 65536]``: the ranges of
        ``u' + 0.5`` and ``v' + 0.5`` (``lo_u, hi_u, lo_v, hi_v``) and of the corner distances
        ``U_1 - U_0``, ``V_1 - V_0`` (``lo_du ... hi_dv``); and whether the projection is regular
        there (``z + E`` and ``C`` positive)."""
        n = self._n
        rays = self._rays()
        r = {k: np.full(n, v) for k, v in (("lo_u", np.inf), ("hi_u", -np.inf), ("lo_v", np.inf), ("hi_v", -np.inf))}
        regular = True
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for g in rays:
                if not (np.all(z_lo + g["E"] > 0) and np.all(g["C"] > 0)):
                    regular = False
                for z in (z_lo, MAX_DEPTH):
                    u = g["Pu"] + g["Qu"] / (z + g["E"])
                    v = g["Pv"] + g["Qv"] / (z + g["E"])
                    np.minimum(r["lo_u"], u, out=r["lo_u"])
                    np.maximum(r["hi_u"], u, out=r["hi_u"])
                    np.minimum(r["lo_v"], v, out=r["lo_v"])
                    np.maximum(r["hi_v"], v, out=r["hi_v"])
            if len(rays) == 2:
                # U_1 - U_0 = dP + (Q_1 - Q_0) q_0 + Q_1 (q_1 - q_0), q = 1 / (z + E): the middle
                # term is monotonic in z, the last one is bounded by its value at z_lo
                g0, g1 = rays
                q0 = [1.0 / (z + g0["E"]) for z in (z_lo, MAX_DEPTH)]
                small = np.abs(g1["E"] - g0["E"]) / ((z_lo + g0["E"]) * (z_lo + g1["E"]))
                for a in ("u", "v"):
                    dP = g1["P" + a] - g0["P" + a]
                    mid = [(g1["Q" + a] - g0["Q" + a]) * q for q in q0]
                    err = np.abs(g1["Q" + a]) * small
                    r["lo_d" + a] = dP + np.minimum(mid[0], mid[1]) - err
                    r["hi_d" + a] = dP + np.maximum(mid[0], mid[1]) + err
        return r, regular

    def _build_plan(self, z_lo: float) -> _Plan:
        H, W = self.depth.height, self.depth.width
        rng, regular = self._ranges(z_lo)
        if not regular:  # a pixel's ray meets the colour camera's focal plane in this depth range
            return _Plan(Crop(H, W, 0, H, 0, W), fast=False)
        c = self.color
        mg = _MARGIN_PX
        rel = (rng["hi_u"] >= -mg) & (rng["lo_u"] <= c.width + mg) & (rng["hi_v"] >= -mg) & (rng["lo_v"] <= c.height + mg)
        crop = crop_of(rel.reshape(H, W), min_saving=0.02)
        if crop is None:
            return _Plan(None, fast=True)
        take = {k: crop.take(v) for k, v in rng.items()}
        # fixed point: the largest S = 2^bits whose magic window (|S (p - centre)| < 2^22) holds
        # every crop pixel's coordinates at every depth
        cx, cy = c.width // 2, c.height // 2
        reach = max(np.max(np.abs(take["lo_u"] - cx)), np.max(np.abs(take["hi_u"] - cx)),
                    np.max(np.abs(take["lo_v"] - cy)), np.max(np.abs(take["hi_v"] - cy)))
        if not np.isfinite(reach):
            return _Plan(crop, fast=False)
        bits = int(np.floor(np.log2(2.0 ** 22 / (reach + 8.0))))
        bits = min(bits, 14)
        if bits < 6:
            return _Plan(crop, fast=False)
        S = 2 ** bits
        bound = self.error_bound(z_lo, rel, bits)
        # not flagged: the fraction of round(S p) + m is at least 2m, so p is at least
        # (m - 1/2) / S from an integer; that must exceed the bound (with a 1.5x margin)
        m = int(np.ceil(1.5 * bound * S + 0.5)) if np.isfinite(bound) else S
        if 2 * m > S // 8:
            log.debug("exact: error bound %.2g px at depth >= %g: exact operation order", bound, z_lo)
            return _Plan(crop, fast=False, bound_px=bound)
        classes_ok = True
        if self.both_corners:  # every rectangle's size in the classes (0.01 px from the class edges)
            lo, eps = self._lo, 0.01
            classes_ok = bool(np.all(take["lo_du"] >= lo + eps) and np.all(take["hi_du"] <= lo + 1 - eps)
                              and np.all(take["lo_dv"] >= lo + eps) and np.all(take["hi_dv"] <= lo + 1 - eps))
        # one table per quantity for both corners: corner 1 of a pixel is corner 0 of the pixel
        # below right, one domain row and one element further
        if self.both_corners:
            domain = Domain(crop, extra=1)
            g, take = self._grid, domain.take_grid
        else:
            domain = Domain(crop)
            g, take = self._rays()[0], domain.take
        tables = tuple(take(a).astype(np.float32) for a in (
            g["E"], S * g["Qu"], _MAGIC + S * (g["Pu"] - cx) + m, S * g["Qv"], _MAGIC + S * (g["Pv"] - cy) + m))
        b = _MAGIC_BITS >> bits
        return _Plan(crop, fast=True, domain=domain, bound_px=bound, bits=bits, m=m, classes_ok=classes_ok,
                     tables=tables, bias=(b - cx, b - cy), int32_ok=_int32_ok(self._layout, b))

    # -- per frame (PlannedAligner.register) -------------------------------------------------------
    def _slow(self, depth: np.ndarray, d: np.ndarray) -> np.ndarray:
        return self._operation_order(d)

    def _operation_order(self, d: np.ndarray) -> np.ndarray:
        """librealsense's operation order for every corner (colour ``modified_brown_conrady``, or
        depth ranges where the fast path's bound does not hold), rasterised like the fast path:
        the integers are truncated already, so nothing is folded."""
        layout = self._plain_layout
        n = d.shape[0]
        if self._op_bufs is None:
            self._op_bufs = (np.empty((15, n), np.float32), np.empty((4, n), np.int32), np.empty(n, np.int64),
                             np.empty(n, np.int16), np.empty((2, n), bool))
        work, iwork, slot, keys, masks = self._op_bufs
        corners = rs_corners(d, self._maps, self.extrinsics, self.depth_scale, self.color, work, iwork)
        (x0, y0), (x1, y1) = corners[0], corners[-1]
        encode_values(d, out=keys)
        zb = self._zbuf
        p = zb.pad
        over = None
        w, h = iwork[2], iwork[3]  # x1, y1 are not needed once the classes are known
        with np.errstate(over="ignore"):
            if self.both_corners:
                np.subtract(x1, x0, out=w)
                w -= np.int32(self._lo)
                np.subtract(y1, y0, out=h)
                h -= np.int32(self._lo)
                bad, tmp = masks
                np.greater_equal(w.view(np.uint32), np.uint32(self._k), out=bad)
                np.greater_equal(h.view(np.uint32), np.uint32(self._k), out=tmp)
                bad |= tmp
                if bad.any():  # (pixels without data included: their slots must stay on the canvas)
                    odd = np.flatnonzero(bad)
                    over = odd[keys[odd] != EMPTY_KEY]
                    over_rects = (x0[over].copy(), y0[over].copy(), (w[over] + x0[over] + self._lo),
                                  (h[over] + y0[over] + self._lo), keys[over].copy())
                    keys[over] = EMPTY_KEY
                    w[odd] = 0
                    h[odd] = 0
            np.clip(x0, np.int32(-p), np.int32(zb.width + p - 1), out=x0)
            np.clip(y0, np.int32(-p), np.int32(zb.height + p - 1), out=y0)
            np.add(y0, np.int64(p), out=slot)  # int64 from here: no overflow
            slot *= zb.wp
            slot += x0
            slot += p + layout.origin
            if self.both_corners:
                h *= np.int32(self._k)
                h += w
                slot += h.astype(np.int64) * zb.plane
        th = self.threads
        canvas = zb.clear(layout, th)
        zb.scatter(canvas, slot, keys)
        result = zb.compose(canvas, layout, th)
        if over is not None:
            zb.expand_into(result, *over_rects)
        return zb.finish(result, th)

    def _buffers(self) -> dict[str, np.ndarray]:
        if self._bufs is None:
            n = self.depth.height * (self.depth.width + 1)  # the largest domain
            self._bufs = {
                "keys": np.empty(n, np.int16), "zf": np.empty(n, np.float32),
                "g": np.empty((4, n), np.int32), "t0": np.empty(n, np.int32), "o": np.empty(n, np.int32),
                "slow": np.empty(n, bool), "slot": np.empty(n, np.int64),
            }
            self._tg = torch.from_numpy(self._bufs["g"])
            self._tt0 = torch.from_numpy(self._bufs["t0"])
        return self._bufs

    def _fast(self, plan: _Plan, keys_full: np.ndarray) -> np.ndarray:
        dom = plan.domain
        n = dom.n
        b = self._buffers()
        keys = dom.fill_keys(b["keys"], keys_full, EMPTY_KEY)  # a copy: flagged pixels' keys are blanked
        layout = self._layout
        with one_torch_thread():  # the frame is split by run_ranges already
            results = run_ranges(n, self.threads, lambda lo, hi: self._fast_range(plan, layout, keys, lo, hi))
        slot, slow = b["slot"][:n], b["slow"][:n]
        if any(results):  # rectangles outside the size classes: their slots are meaningless
            over = b["o"][:n].view(np.uint32) >= np.uint32(self._k)  # o = (w - lo) | (h - lo)
            slow |= over
            np.copyto(slot, layout.dump, where=over)
        # flagged pixels (and odd rectangles): librealsense's own operation order; their fast
        # slots stay, with an empty key (a no-op for the z-buffer)
        sel = np.flatnonzero(slow)
        ks = keys[sel]
        keys[sel] = EMPTY_KEY
        valid = ks != EMPTY_KEY
        sel, ks = sel[valid], ks[valid]
        over_rects = None
        s_x = None
        if sel.size:
            gi = dom.global_index(sel)
            if self._maps_rows is None:
                self._maps_rows = np.ascontiguousarray(np.stack([m for xy in self._maps for m in xy], axis=1))
            rows = self._maps_rows[gi]
            maps = [(rows[:, 2 * c], rows[:, 2 * c + 1]) for c in range(len(self._maps))]
            corners = rs_corners(decode_keys(ks), maps, self.extrinsics, self.depth_scale, self.color)
            (x0, y0), (x1, y1) = corners[0], corners[-1]
            s_x, over_idx = self._zbuf.rect_slots(layout, x0, y0, x1, y1, ks)
            if over_idx.size:
                over_rects = (x0[over_idx], y0[over_idx], x1[over_idx], y1[over_idx], ks[over_idx])
        self.last_stats = {"pixels": n, "exact_order": int(sel.size), "share": sel.size / max(n, 1)}
        zb = self._zbuf
        th = self.threads
        canvas = zb.clear(layout, th)
        zb.scatter(canvas, slot, keys)
        if s_x is not None:
            zb.scatter(canvas, s_x, ks)
        result = zb.compose(canvas, layout, th)
        if over_rects is not None:
            zb.expand_into(result, *over_rects)
        return zb.finish(result, th)

    def _fast_range(self, plan: _Plan, layout: SlotLayout, keys: np.ndarray, lo: int, hi: int) -> bool:
        """Slots and flags of domain pixels ``lo:hi``; True when a rectangle is outside the size classes."""
        b = self._bufs
        zf = b["zf"][lo:hi]
        g = b["g"][:, lo:hi]
        t0, o, slow, slot = b["t0"][lo:hi], b["o"][lo:hi], b["slow"][lo:hi], b["slot"][lo:hi]
        E, Qu, Pu, Qv, Pv = plan.tables
        np.copyto(zf, keys[lo:hi])  # the depth from its key; no data -> 65536 (harmless geometry)
        np.add(zf, f32(32769.0), out=zf)
        np.add(zf, E[lo:hi], out=zf)  # z + E_0, shared by both corners (in the bound)
        shifts = (0, plan.domain.stride + 1) if self.both_corners else (0,)
        for c, sh in enumerate(shifts):
            for j, (Q, P) in enumerate(((Qu, Pu), (Qv, Pv))):
                F = g[2 * c + j].view(np.float32)
                np.divide(Q[lo + sh : hi + sh], zf, out=F)
                np.add(F, P[lo + sh : hi + sh], out=F)  # rounds to an integer: the bits are round(S p) + m
        ncoord = 2 * len(shifts)
        frac = np.int32(2 ** plan.bits - 1)
        # guard band: flagged when any coordinate's fraction lies within m / S of an integer
        np.bitwise_and(g[0], frac, out=t0)
        for j in range(1, ncoord):
            np.bitwise_and(g[j], frac, out=o)
            np.minimum(t0, o, out=t0)
        np.less(t0, np.int32(2 * plan.m), out=slow)
        for j in range(ncoord):
            np.right_shift(g[j], plan.bits, out=g[j])  # pixel + bias
        lo_c = self._lo
        over = False
        if self.both_corners:
            # the junk pixel ending each domain row reads its second corner from the next row:
            # give it the base size (its key is empty, its slot must only stay on the canvas)
            stride = plan.domain.stride
            j0 = lo + (stride - 1 - lo) % stride
            np.add(g[0][j0 - lo :: stride], np.int32(lo_c), out=g[2][j0 - lo :: stride])
            np.add(g[1][j0 - lo :: stride], np.int32(lo_c), out=g[3][j0 - lo :: stride])
            np.subtract(g[2], g[0], out=g[2])  # x1 - x0
            np.subtract(g[3], g[1], out=g[3])
            if not plan.classes_ok:
                np.bitwise_or(g[2] - np.int32(lo_c), g[3] - np.int32(lo_c), out=o)
                over = bool(o.size) and int(o.view(np.uint32).max()) >= self._k
        p = layout.pad
        bx, by = plan.bias
        zb = self._zbuf
        np.clip(g[0], np.int32(bx - p), np.int32(bx + zb.width + p - 1), out=g[0])
        np.clip(g[1], np.int32(by - p), np.int32(by + zb.height + p - 1), out=g[1])
        # slot = (x0 + p) + wp (y0 + p) + plane ((w - lo) + k (h - lo)) + origin, modulo 2^32
        s32 = t0.view(np.uint32)
        if plan.int32_ok:  # torch fuses the multiply-adds; every partial sum stays below 2^31
            tg, ts = self._tg[:, lo:hi], self._tt0[lo:hi]
            torch.add(tg[0], tg[1], alpha=layout.wp, out=ts)
            if self.both_corners:
                ts.add_(tg[2], alpha=layout.plane)
                ts.add_(tg[3], alpha=layout.k * layout.plane)
        else:
            ncol = 4 if self.both_corners else 2
            np.einsum("i,in->n", self._slot_weights[:ncol], g[:ncol].view(np.uint32), out=s32)
        const = layout.origin - (bx - p) - layout.wp * (by - p)
        if self.both_corners:
            const -= lo_c * (1 + layout.k) * layout.plane
        np.add(s32, np.uint32(const % 2 ** 32), out=s32)
        np.copyto(slot, s32)  # (cheaper than adding into the int64 output)
        return over

    # -- the reference: librealsense's operation order for every pixel ---------------------------
    def corners(self, depth: np.ndarray) -> tuple[np.ndarray, ...]:
        """``(x0, y0, x1, y1)`` int32 ``(N,)``: the integer rectangle of every depth pixel."""
        z = np.ascontiguousarray(depth).reshape(-1)
        c = rs_corners(z, self._maps, self.extrinsics, self.depth_scale, self.color)
        (x0, y0), (x1, y1) = c[0], c[-1]
        return x0, y0, x1, y1

    def reference(self, depth: np.ndarray) -> np.ndarray:
        """Registration with librealsense's operation order for every corner (no guard band)."""
        x0, y0, x1, y1 = self.corners(depth)
        lay = self._reference_layout
        return self._zbuf.rects(x0, y0, x1, y1, np.ascontiguousarray(depth).reshape(-1),
                                w_lo=lay.w_lo, h_lo=lay.h_lo, n_classes=lay.k)

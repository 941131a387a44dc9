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

Every float32 operation above is reproduced in the same order with numpy float32 arithmetic
(IEEE single precision, round to nearest, no fused multiply-add), so the truncations agree bit
for bit. Bit-identity needs the device's float32 calibration: intrinsics and depth scale survive
a rig file exactly; the extrinsic can pick up 1-ulp differences through the rig's
re-orthonormalisation and inversion, so :class:`ExactAligner` also accepts the device's own
``depth_to_color`` extrinsic (``RsExtrinsics``), as RealSense captures carry it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from directfusion.align.parallel import default_threads, run_ranges
from directfusion.align.raster import INT32_MIN, ZBuffer
from directfusion.camera import Intrinsics

__all__ = ["RsExtrinsics", "ExactAligner", "rs_fov", "uses_both_corners"]

log = logging.getLogger(__name__)

f32 = np.float32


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


def _corner_maps(depth: Intrinsics, offset: float) -> tuple[np.ndarray, np.ndarray]:
    """librealsense ``pre_compute_x_y_map`` for one corner: ``(N,)`` float32 x and y."""
    H, W = depth.height, depth.width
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


def _distort_modified_bc(x: np.ndarray, y: np.ndarray, c: list[np.float32]) -> tuple[np.ndarray, np.ndarray]:
    """The SSE path's ``modified_brown_conrady`` distortion, same association, float32."""
    one, two = f32(1), f32(2)
    r2 = x * x + y * y
    r3 = c[1] * (r2 * r2) + c[4] * (r2 * (r2 * r2))
    f = one + (c[0] * r2 + r3)
    xf = x * f
    yf = y * f
    r4 = c[3] * (r2 + two * (xf * xf))
    dx = xf + (two * (c[2] * (xf * yf)) + r4)
    r5 = c[2] * (r2 + two * (yf * yf))
    dy = yf + (two * (c[3] * (xf * yf)) + r5)
    return dx, dy


def _check_trunc_semantics() -> bool:
    """numpy's float32 -> int32 cast must give INT32_MIN for NaN / out of range (x86 cvttps2dq)."""
    probe = np.array([np.nan, np.inf, -np.inf, 3e9, -3e9, -0.7, 2.9] * 3, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        got = probe.astype(np.int32)
    want = np.array([INT32_MIN] * 5 + [0, 2], dtype=np.int32)
    return bool(np.array_equal(got, np.tile(want, 3)))


_FAST_TRUNC = _check_trunc_semantics()


def _trunc_i32(a: np.ndarray, out: np.ndarray) -> np.ndarray:
    """C-style ``cvttps2dq``: truncation toward zero, INT32_MIN for NaN and |a| >= 2^31."""
    with np.errstate(invalid="ignore"):
        np.copyto(out, a, casting="unsafe")
    if not _FAST_TRUNC:  # pragma: no cover - non-x86 platforms
        bad = ~(np.abs(a) < f32(2147483648.0))
        out[bad] = INT32_MIN
    return out


class ExactAligner:
    """``rs.align``-identical registration for one (depth, colour, extrinsic, depth scale) set.

    Built once; :meth:`__call__` registers one depth image ``(H_d, W_d)`` uint16 to the colour grid
    ``(H_c, W_c)`` uint16. Not thread-safe (it reuses buffers): one instance per thread.
    """

    def __init__(self, depth: Intrinsics, color: Intrinsics, depth_to_color: RsExtrinsics, depth_scale: float,
                 threads: int | None = None):
        self.threads = default_threads() if threads is None else max(1, int(threads))
        self.depth = depth
        self.color = color
        self.extrinsics = depth_to_color
        self.depth_scale = float(depth_scale)
        self.both_corners = uses_both_corners(depth, color)
        self._r, self._t = depth_to_color.as_float32()
        self._scale = f32(depth_scale)
        self._cfx, self._cfy = f32(color.fx), f32(color.fy)
        self._cppx, self._cppy = f32(color.cx), f32(color.cy)
        self._mbc = color.distortion.model == "modified_brown_conrady" and not color.distortion.is_identity
        self._ccoef = _coeffs32(color)
        self._maps = [_corner_maps(depth, -0.5)]
        if self.both_corners:
            self._maps.append(_corner_maps(depth, 0.5))
        n = depth.width * depth.height
        self._n = n
        self._buf = [np.empty(n, np.float32) for _ in range(10)]
        self._ibuf = [np.empty(n, np.int32) for _ in range(4)]
        # Rectangle size classes for the z-buffer's fast path: the corners of a depth pixel lie
        # about s = fx_colour / fx_depth colour pixels apart, so x1 - x0 is floor(s) or ceil(s)
        # (rarely another value: those take the z-buffer's slow path).
        s = min(color.fx / depth.fx, color.fy / depth.fy)
        self._w_lo = max(0, int(np.floor(s))) if self.both_corners else 0
        self._k = 2 if self.both_corners else 1
        self._zbuf = ZBuffer(color.height, color.width, max_class=self._w_lo + self._k)
        ignored = []
        if depth.distortion.model != "inverse_brown_conrady" and not depth.distortion.is_identity:
            ignored.append(f"depth {depth.distortion.model}")
        if color.distortion.model != "modified_brown_conrady" and not color.distortion.is_identity:
            ignored.append(f"colour {color.distortion.model}")
        self.ignored_distortion = ignored
        if ignored:
            log.warning("exact (rs.align) mode ignores the %s distortion coefficients, as rs.align does; "
                        "use method w-matrix to apply them", " and ".join(ignored))

    # -- per frame ------------------------------------------------------------------------------
    def _corner(self, lo: int, hi: int, maps, ox: np.ndarray, oy: np.ndarray) -> None:
        """Integer colour-pixel coordinates ``trunc(u + 0.5)`` of one corner, pixels ``lo:hi``."""
        mx, my = maps[0][lo:hi], maps[1][lo:hi]
        b = [q[lo:hi] for q in self._buf]
        dd, zr = b[0], (b[1], b[2], b[3])
        px, py, X, Y, Z, tmp = b[4], b[5], b[6], b[7], b[8], b[9]
        r = self._r
        np.multiply(dd, mx, out=px)
        np.multiply(dd, my, out=py)
        # X = r0*px + (r3*py + zr0)   (float addition is commutative, so the order of adding is free)
        np.multiply(py, r[3], out=X)
        X += zr[0]
        np.multiply(px, r[0], out=tmp)
        X += tmp
        np.multiply(py, r[4], out=Y)
        Y += zr[1]
        np.multiply(px, r[1], out=tmp)
        Y += tmp
        np.multiply(py, r[5], out=Z)
        Z += zr[2]
        np.multiply(px, r[2], out=tmp)
        Z += tmp
        np.divide(X, Z, out=X)
        np.divide(Y, Z, out=Y)
        if self._mbc:
            dx, dy = _distort_modified_bc(X, Y, self._ccoef)
            X[...] = dx
            Y[...] = dy
        X *= self._cfx
        X += self._cppx
        X += f32(0.5)
        Y *= self._cfy
        Y += self._cppy
        Y += f32(0.5)
        _trunc_i32(X, ox[lo:hi])
        _trunc_i32(Y, oy[lo:hi])

    def _corners_range(self, d: np.ndarray, lo: int, hi: int) -> None:
        b = self._buf
        dd = b[0][lo:hi]
        np.multiply(d[lo:hi], self._scale, out=dd)
        r, t = self._r, self._t
        for q, ri, ti in ((b[1], r[6], t[0]), (b[2], r[7], t[1]), (b[3], r[8], t[2])):
            z = q[lo:hi]
            np.multiply(dd, ri, out=z)
            z += ti
        x0, y0, x1, y1 = self._ibuf
        with np.errstate(all="ignore"):
            self._corner(lo, hi, self._maps[0], x0, y0)
            if self.both_corners:
                self._corner(lo, hi, self._maps[1], x1, y1)
            else:
                x1[lo:hi] = x0[lo:hi]
                y1[lo:hi] = y0[lo:hi]

    def corners(self, depth: np.ndarray) -> tuple[np.ndarray, ...]:
        """``(x0, y0, x1, y1)`` int32 ``(N,)``: the integer rectangle of every depth pixel (work buffers)."""
        d = np.ascontiguousarray(depth).reshape(-1)
        run_ranges(d.shape[0], self.threads, lambda lo, hi: self._corners_range(d, lo, hi))
        return tuple(self._ibuf)

    def __call__(self, depth: np.ndarray) -> np.ndarray:
        if depth.shape != self.depth.shape or depth.dtype != np.uint16:
            raise ValueError(f"depth must be {self.depth.width}x{self.depth.height} uint16, got {depth.shape} {depth.dtype}")
        depth = np.ascontiguousarray(depth)
        x0, y0, x1, y1 = self.corners(depth)
        d = depth.reshape(-1)
        if self.both_corners:
            return self._zbuf.rects(x0, y0, x1, y1, d, w_lo=self._w_lo, h_lo=self._w_lo, n_classes=self._k,
                                    threads=self.threads)
        return self._zbuf.rects(x0, y0, x1, y1, d, w_lo=0, h_lo=0, n_classes=1, threads=self.threads)

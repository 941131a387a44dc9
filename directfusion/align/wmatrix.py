"""``w-matrix``: the seed paper's depth-to-RGB registration with one 4x4 matrix (Niu et al. 2021, eqs. 6-14).

With the augmented intrinsics of eqs. 6-7,

    K4 = [[fx, 0, cx, 0], [0, fy, cy, 0], [0, 0, 1, 0], [0, 0, 0, 1]],

and ``M' = [R t; 0 1]`` mapping RGB-camera points to depth-camera points (eq. 10; ``T_depth_rgb``
in our notation), the paper forms ``W = K_d M' K_RGB^-1`` (eq. 12-13) so that, assuming
``d_RGB ≈ d_d``, ``(u_d, v_d, 1, 1/d_d)^T = W (u_RGB, v_RGB, 1, 1/d_RGB)^T``.

We run it in the direction that needs no unknown depth: every depth pixel goes to the RGB image
through ``W^-1 = K_RGB T_rgb_depth K_d^-1``::

    (u_RGB, v_RGB, 1, 1/d_RGB)^T ≈ W^-1 (u_d, v_d, 1, 1/d_d)^T           (paper: d_RGB ≈ d_d)

Exactly, ``W^-1 (u_d, v_d, 1, 1/d_d)^T = (d_RGB/d_d) (u_RGB, v_RGB, 1, 1/d_RGB)^T``: the third
component is ``ρ = d_RGB / d_d``, so dividing by it gives the exact pinhole projection and
``d_d ρ`` the exact depth in the RGB frame (``exact_z``). The paper's form (the default) takes
rows 1-2 as they are, carries ``d_d`` into the RGB image, and so is off by ``(1 - ρ)`` times the
distance from the principal point (ρ - 1 ≈ (r31 x + r32 y + t_z / d); about 0.1-1 px on a D4xx).

Per frame the product is cheap: rows 1-2 of ``W^-1`` applied to ``(u, v, 1)`` do not depend on
the frame and are precomputed per pixel (including the depth camera's undistortion), so each
pixel costs ``u = base_u + w14 / d`` and ``v = base_v + w24 / d``. Lens distortion of the RGB
camera, when the rig has it, is applied to the result (full model, float32). The nearest surface
wins in a z-buffer (:class:`~directfusion.align.raster.ZBuffer`); pixels nothing maps to stay 0.

Splatting: ``point`` (default) writes each depth pixel to the RGB pixel nearest its centre;
``footprint`` maps the midpoints of the depth pixel's edges and fills the RGB pixels whose centres
lie inside ``(u_left, u_right] x (v_top, v_bottom]``, which covers the image without holes when the RGB grid is finer
than the depth grid (e.g. a D435: 390 px focal length depth, 613 px colour).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from directfusion.align.parallel import default_threads, run_ranges
from directfusion.align.raster import ZBuffer, encode_values
from directfusion.camera import Intrinsics

__all__ = ["augmented_K", "w_matrix", "w_matrix_inverse", "WMatrixAligner", "SPLATS"]

log = logging.getLogger(__name__)

SPLATS = ("point", "footprint")
f32 = np.float32


def augmented_K(intr: Intrinsics) -> np.ndarray:
    """The paper's 4x4 intrinsics (eqs. 6-7): ``[[fx, 0, cx, 0], [0, fy, cy, 0], [0, 0, 1, 0], [0, 0, 0, 1]]``."""
    K = np.eye(4)
    K[0, 0], K[0, 2], K[1, 1], K[1, 2] = intr.fx, intr.cx, intr.fy, intr.cy
    return K


def w_matrix(depth: Intrinsics, color: Intrinsics, T_depth_color: np.ndarray) -> np.ndarray:
    """``W = K_d M' K_RGB^-1`` (eq. 13), ``M' = T_depth_color`` (RGB-camera points to depth-camera points)."""
    return augmented_K(depth) @ np.asarray(T_depth_color, dtype=np.float64) @ np.linalg.inv(augmented_K(color))


def w_matrix_inverse(depth: Intrinsics, color: Intrinsics, T_color_depth: np.ndarray) -> np.ndarray:
    """``W^-1 = K_RGB T_color_depth K_d^-1``: takes ``(u_d, v_d, 1, 1/d_d)`` to the RGB image."""
    return augmented_K(color) @ np.asarray(T_color_depth, dtype=np.float64) @ np.linalg.inv(augmented_K(depth))


@dataclass
class _Tables:
    """Per-pixel, frame-independent parts of ``W^-1 (u, v, 1, ·)`` for one set of sample points."""

    base_u: np.ndarray  # (N,) float32, rows 1-2 of W^-1 applied to (u, v, 1)
    base_v: np.ndarray
    base_r: np.ndarray | None  # row 3 (ρ without the 1/d term), for exact_z


class WMatrixAligner:
    """Registers depth images with the paper's ``W^-1`` product; built once per rig.

    ``exact_z`` divides by the third row (exact projection) and carries the depth in the RGB
    frame instead of ``d_d``. ``splat`` is ``point`` or ``footprint``. Not thread-safe.
    """

    def __init__(self, depth: Intrinsics, color: Intrinsics, T_color_depth: np.ndarray, depth_scale: float,
                 exact_z: bool = False, splat: str = "point", threads: int | None = None):
        self.threads = default_threads() if threads is None else max(1, int(threads))
        if splat not in SPLATS:
            raise ValueError(f"splat must be one of {SPLATS}, got {splat!r}")
        self.depth = depth
        self.color = color
        self.depth_scale = float(depth_scale)
        self.exact_z = bool(exact_z)
        self.splat = splat
        self.W_inv = w_matrix_inverse(depth, color, T_color_depth)
        self.W = np.linalg.inv(self.W_inv)
        self._zbuf = ZBuffer(color.height, color.width, max_class=2)
        self._color_distorted = not color.distortion.is_identity
        # 1/d in the units of W^-1 (metres): inv = k / raw, k = 1 / depth_scale
        self._k = f32(1.0 / self.depth_scale)
        self._w14 = f32(self.W_inv[0, 3])
        self._w24 = f32(self.W_inv[1, 3])
        self._w34 = f32(self.W_inv[2, 3])
        n = depth.width * depth.height
        self._n = n
        self._buf = [np.empty(n, np.float32) for _ in range(6)]
        self._keys = np.empty(n, np.int16)
        self._idx32 = np.empty(n, np.int32)
        self._buf_extra = [np.empty(n, np.float32) for _ in range(2)]
        self._pad = self._zbuf.pad
        # plain paper form, no colour distortion: the rounding / padding offset goes into the tables
        self._fold = not (exact_z or self._color_distorted)
        if splat == "point":
            self._tables = [self._make_tables(0.0, 0.0, offset=0.5 + self._pad if self._fold else 0.0)]
        else:
            # x range from the left / right edge midpoints, y range from the top / bottom ones: a
            # pixel's right edge is its neighbour's left edge (same table value), so equal depths
            # tile the RGB image without gaps or double cover.
            off = self._pad if self._fold else 0.0
            self._tables = [self._make_tables(-0.5, 0.0, off), self._make_tables(0.0, -0.5, off),
                            self._make_tables(0.5, 0.0, off), self._make_tables(0.0, 0.5, off)]
            self._centre = self._make_tables(0.0, 0.0) if exact_z else None
            if self.W_inv[0, 0] < 0 or self.W_inv[1, 1] < 0:
                log.warning("w-matrix footprint: the rig flips the image axes; footprints may be empty")

    def _make_tables(self, du: float, dv: float, offset: float = 0.0) -> _Tables:
        """Tables for the sample points ``(u + du, v + dv)`` of every depth pixel (+ ``offset`` px)."""
        d = self.depth
        v, u = np.mgrid[0 : d.height, 0 : d.width].astype(np.float64)
        pix = np.stack([u + du, v + dv], axis=-1).reshape(-1, 2)
        if d.distortion.is_identity:
            uv = pix
        else:  # undistorted (pinhole) coordinates of the depth samples, once per rig
            rays = d.unproject(pix)
            uv = np.stack([rays[:, 0] * d.fx + d.cx, rays[:, 1] * d.fy + d.cy], axis=-1)
        A = self.W_inv
        bu = A[0, 0] * uv[:, 0] + A[0, 1] * uv[:, 1] + A[0, 2]
        bv = A[1, 0] * uv[:, 0] + A[1, 1] * uv[:, 1] + A[1, 2]
        br = A[2, 0] * uv[:, 0] + A[2, 1] * uv[:, 1] + A[2, 2]
        bu, bv = bu + offset, bv + offset
        return _Tables(bu.astype(np.float32), bv.astype(np.float32), br.astype(np.float32) if self.exact_z else None)

    # -- per frame ------------------------------------------------------------------------------
    def _project(self, inv: np.ndarray, t: _Tables, offset: np.float32, out_u: np.ndarray, out_v: np.ndarray,
                 rho: np.ndarray | None) -> None:
        """RGB pixel coordinates + ``offset`` (float32) of one set of samples; ``rho`` gets d_RGB/d_d."""
        np.multiply(inv, self._w14, out=out_u)
        out_u += t.base_u
        np.multiply(inv, self._w24, out=out_v)
        out_v += t.base_v
        if self.exact_z:
            np.multiply(inv, self._w34, out=rho)
            rho += t.base_r
            np.divide(out_u, rho, out=out_u)
            np.divide(out_v, rho, out=out_v)
        if self._color_distorted:
            c = self.color
            xn = (out_u - f32(c.cx)) * f32(1.0 / c.fx)
            yn = (out_v - f32(c.cy)) * f32(1.0 / c.fy)
            xy = c.distortion.distort(np.stack([xn, yn], axis=-1))
            np.multiply(xy[:, 0], c.fx, out=out_u, casting="unsafe")
            out_u += f32(c.cx)
            np.multiply(xy[:, 1], c.fy, out=out_v, casting="unsafe")
            out_v += f32(c.cy)
        if offset:
            out_u += offset
            out_v += offset

    def _keys_for(self, d: np.ndarray, rho: np.ndarray | None) -> np.ndarray:
        """z-buffer keys of the carried depth: d_d (paper) or d_d ρ rounded (exact_z)."""
        if not self.exact_z:
            return encode_values(d, out=self._keys)
        z = np.multiply(d, rho)
        z += f32(0.5)
        np.clip(z, f32(1), f32(65535), out=z)
        zi = z.astype(np.uint16)
        zi[d == 0] = 0
        return encode_values(zi, out=self._keys)

    def _paper_point(self, d: np.ndarray) -> np.ndarray:
        """The default path (paper's form, point splat, no colour distortion), split over threads."""
        zb = self._zbuf
        inv, u, v = self._buf[0], self._buf[1], self._buf[2]
        t = self._tables[0]
        idx, keys = self._idx32, self._keys
        wz = zb._w(d.shape[0])
        wp = np.int32(zb.wp)

        def part(lo: int, hi: int) -> None:
            iv, uu, vv = inv[lo:hi], u[lo:hi], v[lo:hi]
            with np.errstate(divide="ignore", invalid="ignore"):
                np.divide(self._k, d[lo:hi], out=iv)  # 1/d_d in 1/m; d = 0 gives inf, written as "empty"
                np.multiply(iv, self._w14, out=uu)
                uu += t.base_u[lo:hi]  # includes the rounding (+0.5) and canvas padding offsets
                np.multiply(iv, self._w24, out=vv)
                vv += t.base_v[lo:hi]
                xi, yi = wz.i32[0][lo:hi], idx[lo:hi]
                np.copyto(xi, uu, casting="unsafe")  # truncation = floor for every in-canvas value
                np.copyto(yi, vv, casting="unsafe")
            np.clip(xi, np.int32(0), np.int32(zb.wp - 1), out=xi)  # typed scalars: one fast pass
            np.clip(yi, np.int32(0), np.int32(zb.hp - 1), out=yi)
            yi *= wp
            yi += xi
            encode_values(d[lo:hi], out=keys[lo:hi])

        run_ranges(d.shape[0], self.threads, part)
        return zb.points_padded(idx, keys)

    def __call__(self, depth: np.ndarray) -> np.ndarray:
        """Register one ``(H_d, W_d)`` uint16 depth image -> ``(H_c, W_c)`` uint16 on the RGB grid."""
        if depth.shape != self.depth.shape or depth.dtype != np.uint16:
            raise ValueError(f"depth must be {self.depth.width}x{self.depth.height} uint16, got {depth.shape} {depth.dtype}")
        d = np.ascontiguousarray(depth).reshape(-1)
        if self.splat == "point" and self._fold:
            return self._paper_point(d)
        b = self._buf
        inv = b[0]
        zb, pad = self._zbuf, self._pad
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            np.divide(self._k, d, out=inv)  # 1/d_d in 1/m; d = 0 gives inf, written as "empty"
            if self.splat == "point":
                u, v = b[1], b[2]
                rho = b[3] if self.exact_z else None
                # nearest centre floor(u + 0.5), shifted by the canvas padding so that truncation is floor
                self._project(inv, self._tables[0], f32(0) if self._fold else f32(0.5 + pad), u, v, rho)
                keys = self._keys_for(d, rho)
                return zb.points_padded(zb.padded_index(u, v), keys)
            # footprint: the RGB pixels whose centres lie in (u_left, u_right] x (v_top, v_bottom]
            u0, v0, u1, v1 = b[1], b[2], b[3], b[4]
            rho = b[5] if self.exact_z else None
            scratch = self._buf_extra
            t = self._tables
            off = f32(0) if self._fold else f32(pad)
            self._project(inv, t[0], off, u0, scratch[0], rho)   # left edge: u
            self._project(inv, t[1], off, scratch[1], v0, rho)   # top edge: v
            self._project(inv, t[2], off, u1, scratch[0], rho)   # right edge: u
            self._project(inv, t[3], off, scratch[1], v1, rho)   # bottom edge: v
            if self.exact_z:  # the carried depth: ρ at the pixel centre
                self._project(inv, self._centre, f32(0), scratch[0], scratch[1], rho)
            keys = self._keys_for(d, rho)
            lim = f32(1 << 20)
            corners = []
            for a, first in ((u0, 1), (v0, 1), (u1, 0), (v1, 0)):
                np.clip(a, -lim, lim, out=a)
                ai = a.astype(np.int32)
                ai += np.int32(first - pad)
                corners.append(ai)
            return zb.rects(corners[0], corners[1], corners[2], corners[3], _decode_keys(keys),
                            w_lo=0, h_lo=0, n_classes=2)


def _decode_keys(keys: np.ndarray) -> np.ndarray:
    """Inverse of :func:`encode_values`: int16 keys -> uint16 depth."""
    out = np.bitwise_xor(keys.view(np.uint16), np.uint16(0x8000))
    out += np.uint16(1)
    return out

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

Splatting:

* ``point`` writes each depth pixel to the RGB pixel nearest its centre (the paper's form);
* ``footprint`` maps the midpoints of the depth pixel's edges and fills the RGB pixels whose
  centres lie inside ``(u_left, u_right] x (v_top, v_bottom]``: equal depths tile the RGB image
  without gaps or double cover, which matters when the RGB grid is finer than the depth grid
  (a D435: 390 px depth focal length, 613 px colour; the point splat fills 40% of the colour
  pixels there, the footprint 98%);
* ``auto`` (the default, :func:`auto_splat`): ``footprint`` when the point splat would leave a
  regular pattern of holes (the colour grid at least ``AUTO_FOOTPRINT_RATIO`` times finer in
  pixel area), else ``point``.

The fast path (paper form, no colour distortion) evaluates ``base + w / d`` in fixed point:
tables scaled by ``2^k`` and offset by the float32 "magic" constant ``1.5 * 2^23``, so the bits of
the float result are the integer ``round(2^k u)``; a shift gives the pixel (rounding to the nearest
centre, respectively the footprint's bounds, at a resolution of ``2^-k`` px). Only the depth pixels
that can reach the RGB image are processed (:mod:`directfusion.align.crop`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch

from directfusion.align.crop import MAX_DEPTH, Crop, Domain, PlanCache, crop_of
from directfusion.align.exact import _int32_ok
from directfusion.align.planned import PlannedAligner
from directfusion.align.parallel import default_threads, one_torch_thread, run_parts, run_ranges
from directfusion.align.raster import EMPTY_KEY, SlotLayout, ZBuffer
from directfusion.camera import Intrinsics

__all__ = ["augmented_K", "w_matrix", "w_matrix_inverse", "WMatrixAligner", "SPLATS", "auto_splat",
           "AUTO_FOOTPRINT_RATIO"]

log = logging.getLogger(__name__)

SPLATS = ("auto", "point", "footprint")
#: ``auto`` takes the footprint when (colour pixels per depth pixel, by area) exceeds this
AUTO_FOOTPRINT_RATIO = 1.2
f32 = np.float32
_MAGIC = 1.5 * 2.0 ** 23
_MAGIC_BITS = 0x4B400000
_POINT_PAD = 96  # the point splat's canvas margin: most crops land inside it, no clamping needed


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


def auto_splat(depth: Intrinsics, color: Intrinsics) -> str:
    """``footprint`` when the colour grid is at least :data:`AUTO_FOOTPRINT_RATIO` times finer
    than the depth grid (by pixel area: the point splat then leaves that share of holes), else ``point``."""
    ratio = (color.fx / depth.fx) * (color.fy / depth.fy)
    return "footprint" if ratio >= AUTO_FOOTPRINT_RATIO else "point"


@dataclass
class _Plan:
    """The fast path's tables for one depth bucket (see :mod:`directfusion.align.crop`)."""

    crop: Crop | None  # None: no depth pixel can reach the image
    fast: bool
    domain: Domain | None = None
    bits: int = 0
    clamp: bool = True  # False: every crop pixel lands inside the canvas margin at every depth
    tables: list[np.ndarray] | None = None  # point: (u, v) per pixel; footprint: (u, v) edge grids
    coef: tuple[float, float] = (0.0, 0.0)  # S * (w14, w24) / depth_scale: u += coef / z
    bias: tuple[int, int] = (0, 0)
    int32_ok: bool = False  # the slot chain cannot overflow int32 (torch's fused multiply-adds)


class WMatrixAligner(PlannedAligner):
    """Registers depth images with the paper's ``W^-1`` product; built once per rig.

    ``exact_z`` divides by the third row (exact projection) and carries the depth in the RGB
    frame instead of ``d_d``. ``splat`` is ``auto``, ``point`` or ``footprint``. ``fast=False``
    takes the general path everywhere (float32 projection, then integer rasterisation). Not
    thread-safe.
    """

    def __init__(self, depth: Intrinsics, color: Intrinsics, T_color_depth: np.ndarray, depth_scale: float,
                 exact_z: bool = False, splat: str = "auto", threads: int | None = None, fast: bool = True):
        self.threads = default_threads() if threads is None else max(1, int(threads))
        if splat not in SPLATS:
            raise ValueError(f"splat must be one of {SPLATS}, got {splat!r}")
        self.depth = depth
        self.color = color
        self.depth_scale = float(depth_scale)
        self.exact_z = bool(exact_z)
        self.splat = auto_splat(depth, color) if splat == "auto" else splat
        self.W_inv = w_matrix_inverse(depth, color, T_color_depth)
        self.W = np.linalg.inv(self.W_inv)
        self._color_distorted = not color.distortion.is_identity
        self._n = depth.width * depth.height
        # per-pixel bases of the sample points: point: centre; footprint: edge midpoints
        samples = [(0.0, 0.0)] if self.splat == "point" else [(-0.5, 0.0), (0.0, -0.5), (0.5, 0.0), (0.0, 0.5)]
        self._bases = [self._base(du, dv) for du, dv in samples]  # (base_u, base_v, base_r) float64
        self._grids = None
        if self.splat == "footprint":
            # the left (top) edge of pixel u + 1 (v + 1) is the right (bottom) edge of pixel u (v):
            # one grid of edge samples serves both
            self._grids = (self._base(-0.5, 0.0, grid=True)[0], self._base(0.0, -0.5, grid=True)[1])
            # footprint sizes: (u_right - u_left) does not depend on the depth in the paper form
            du = self._bases[2][0] - self._bases[0][0]
            dv = self._bases[3][1] - self._bases[1][1]
            lo = int(np.floor(min(np.min(du), np.min(dv)))) - 1
            self._lo = lo
            fits = lo >= 0 and np.max(du) < lo + 2 - 1e-3 and np.max(dv) < lo + 2 - 1e-3 \
                and np.min(du) > lo + 1 + 1e-3 and np.min(dv) > lo + 1 + 1e-3
            self._zbuf = ZBuffer(color.height, color.width, max_class=max(lo, 0) + 2)
            self._layout = self._zbuf.slot_layout(2, max(lo, 0), max(lo, 0)) if fits else None
        else:
            self._lo = 0
            fits = True
            self._zbuf = ZBuffer(color.height, color.width, max_class=_POINT_PAD - 2)
            self._layout = self._zbuf.slot_layout(1, 0, 0)
        self.fast = bool(fast) and not (exact_z or self._color_distorted) and fits
        if self.splat == "footprint" and W_axes_flipped(self.W_inv):
            log.warning("w-matrix footprint: the rig flips the image axes; footprints may be empty")
        self._plans = PlanCache(4)
        self._zbuf2: ZBuffer | None = None  # a second canvas for two parallel scatters
        self._keys_full = np.empty(self._n, np.int16)
        self._bufs: dict[str, np.ndarray] | None = None
        if self._layout is not None:
            lay = self._layout
            self._slot_weights = np.array([1, lay.wp, lay.plane, lay.k * lay.plane], np.uint32)


    # -- geometry -------------------------------------------------------------------------------
    def _base(self, du: float, dv: float, grid: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rows 1-3 of ``W^-1`` applied to the sample points ``(u + du, v + dv, 1)`` (undistorted),
        per depth pixel or (``grid``) on the ``(H + 1) x (W + 1)`` grid."""
        d = self.depth
        v, u = np.mgrid[0 : d.height + int(grid), 0 : d.width + int(grid)].astype(np.float64)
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
        return bu, bv, br

    # -- per-bucket plans -----------------------------------------------------------------------
    def _build_plan(self, z_lo: float) -> _Plan:
        H, W = self.depth.height, self.depth.width
        c = self.color
        cu, cv = self.W_inv[0, 3] / self.depth_scale, self.W_inv[1, 3] / self.depth_scale
        lo_u = np.full(self._n, np.inf)
        hi_u = np.full(self._n, -np.inf)
        lo_v, hi_v = lo_u.copy(), hi_u.copy()
        for bu, bv, _ in self._bases:
            for z in (z_lo, MAX_DEPTH):
                np.minimum(lo_u, bu + cu / z, out=lo_u)
                np.maximum(hi_u, bu + cu / z, out=hi_u)
                np.minimum(lo_v, bv + cv / z, out=lo_v)
                np.maximum(hi_v, bv + cv / z, out=hi_v)
        m = 2.0
        rel = (hi_u >= -m) & (lo_u <= c.width + m) & (hi_v >= -m) & (lo_v <= c.height + m)
        crop = crop_of(rel.reshape(H, W), min_saving=0.02)
        if crop is None:
            return _Plan(None, fast=True)
        t = {k: crop.take(a) for k, a in (("lo_u", lo_u), ("hi_u", hi_u), ("lo_v", lo_v), ("hi_v", hi_v))}
        cx, cy = c.width // 2, c.height // 2
        reach = max(np.max(np.abs(t["lo_u"] - cx)), np.max(np.abs(t["hi_u"] - cx)),
                    np.max(np.abs(t["lo_v"] - cy)), np.max(np.abs(t["hi_v"] - cy)))
        if not np.isfinite(reach):
            return _Plan(crop, fast=False)
        bits = min(12, int(np.floor(np.log2(2.0 ** 22 / (reach + 8.0)))))
        if bits < 4:
            return _Plan(crop, fast=False)
        S = 2.0 ** bits
        p = self._zbuf.pad
        clamp = True
        if self.splat == "point":  # inside the margin at every depth: no clamping needed
            clamp = not (np.min(t["lo_u"]) > 1.5 - p and np.max(t["hi_u"]) < c.width + p - 2.5
                         and np.min(t["lo_v"]) > 1.5 - p and np.max(t["hi_v"]) < c.height + p - 2.5)
        if self.splat == "point":
            domain = Domain(crop)
            bu, bv, _ = self._bases[0]
            # nearest centre: floor(u + 1/2)
            tables = [domain.take(_MAGIC + S * (bu + 0.5 - cx)), domain.take(_MAGIC + S * (bv + 0.5 - cy))]
        else:
            domain = Domain(crop, extra=1)
            gu, gv = self._grids
            tables = [domain.take_grid(_MAGIC + S * (gu - cx)), domain.take_grid(_MAGIC + S * (gv - cy))]
        b = _MAGIC_BITS >> bits
        return _Plan(crop, fast=True, domain=domain, bits=bits, clamp=clamp,
                     tables=[a.astype(np.float32) for a in tables], coef=(S * cu, S * cv), bias=(b - cx, b - cy),
                     int32_ok=_int32_ok(self._layout, b))

    # -- per frame (PlannedAligner.register) -------------------------------------------------------
    def _slow(self, depth: np.ndarray, d: np.ndarray) -> np.ndarray:
        return self.reference(depth)

    def _buffers(self) -> dict[str, np.ndarray]:
        if self._bufs is None:
            n = self.depth.height * (self.depth.width + 1)  # the largest domain
            self._bufs = {"keys": np.empty(n, np.int16), "zf": np.empty(n, np.float32),
                          "par": np.empty((2, n), np.float32), "g": np.empty((4, n), np.int32),
                          "slot": np.empty(n, np.int64)}
            self._tg = torch.from_numpy(self._bufs["g"])
            self._tpar0 = torch.from_numpy(self._bufs["par"][0].view(np.int32))
        return self._bufs

    def _fast(self, plan: _Plan, keys_full: np.ndarray) -> np.ndarray:
        dom = plan.domain
        n = dom.n
        b = self._buffers()
        keys = keys_full if (dom.crop.full and not dom.extra) else dom.fill_keys(b["keys"], keys_full, EMPTY_KEY)
        layout = self._layout
        with one_torch_thread():  # the frame is split by run_ranges already
            run_ranges(n, self.threads, lambda lo, hi: self._fast_range(plan, layout, keys, lo, hi))
        zb = self._zbuf
        th = self.threads
        slot = b["slot"][:n]
        if th > 1 and self.splat == "point" and n >= 8192:
            # two canvases filled at the same time, then their minimum (one plane each: cheap)
            if self._zbuf2 is None:
                self._zbuf2 = ZBuffer(self.color.height, self.color.width, max_class=zb.max_class)
            half = (n // 2 + 63) // 64 * 64

            def part(z: ZBuffer, lo: int, hi: int):
                cv = z.clear(layout)
                z.scatter(cv, slot[lo:hi], keys[lo:hi])
                return z.compose(cv, layout)

            r0, r1 = run_parts([lambda: part(zb, 0, half), lambda: part(self._zbuf2, half, n)])
            return zb.finish(r0, th, other=r1)
        canvas = zb.clear(layout, th)
        zb.scatter(canvas, slot, keys)
        return zb.finish(zb.compose(canvas, layout, th), th)

    def _fast_range(self, plan: _Plan, layout: SlotLayout, keys: np.ndarray, lo: int, hi: int) -> None:
        b = self._bufs
        zf, par, g, slot = b["zf"][lo:hi], b["par"][:, lo:hi], b["g"][:, lo:hi], b["slot"][lo:hi]
        np.copyto(zf, keys[lo:hi])  # the depth from its key; no data -> 65536 (harmless geometry)
        np.add(zf, f32(32769.0), out=zf)
        np.divide(f32(plan.coef[0]), zf, out=par[0])  # S w14 / d
        np.divide(f32(plan.coef[1]), zf, out=par[1])
        p = layout.pad
        bx, by = plan.bias
        zb = self._zbuf
        if self.splat == "point":
            reads = ((plan.tables[0], 0), (plan.tables[1], 0))
        else:  # left / top edges of the pixel, right / bottom ones from the next sample
            stride = plan.domain.stride
            reads = ((plan.tables[0], 0), (plan.tables[1], 0), (plan.tables[0], 1), (plan.tables[1], stride))
        for j, (T, sh) in enumerate(reads):
            F = g[j].view(np.float32)
            np.add(par[j % 2], T[lo + sh : hi + sh], out=F)  # rounds to an integer: the bits are round(S u)
            np.right_shift(g[j], plan.bits, out=g[j])  # floor(u) + bias
        u = g.view(np.uint32)
        if self.splat == "point":
            if plan.clamp:
                np.clip(g[0], np.int32(bx - p), np.int32(bx + zb.width + p - 1), out=g[0])
                np.clip(g[1], np.int32(by - p), np.int32(by + zb.height + p - 1), out=g[1])
            s32 = u[0]  # the slot, modulo 2^32 (the biases cancel in the constant)
            np.multiply(u[1], np.uint32(layout.wp), out=u[1])
            np.add(s32, u[1], out=s32)
            const = layout.origin - (bx - p) - layout.wp * (by - p)
        else:
            # centres in (u_l, u_r]: x0 = floor(u_l) + 1, x1 = floor(u_r); the junk pixel ending
            # each domain row reads its right edge from the next row: give it the base size
            j0 = lo + (stride - 1 - lo) % stride
            for a, c in ((2, 0), (3, 1)):
                np.add(g[c][j0 - lo :: stride], np.int32(1 + self._lo), out=g[a][j0 - lo :: stride])
            np.subtract(g[2], g[0], out=g[2])  # x1 - x0 + 1
            np.subtract(g[3], g[1], out=g[3])
            np.clip(g[0], np.int32(bx - 1 - p), np.int32(bx - 1 + zb.width + p - 1), out=g[0])
            np.clip(g[1], np.int32(by - 1 - p), np.int32(by - 1 + zb.height + p - 1), out=g[1])
            s32 = par[0].view(np.uint32)  # free again
            if plan.int32_ok:  # torch fuses the multiply-adds; every partial sum stays below 2^31
                tg, ts = self._tg[:, lo:hi], self._tpar0[lo:hi]
                torch.add(tg[0], tg[1], alpha=layout.wp, out=ts)
                ts.add_(tg[2], alpha=layout.plane)
                ts.add_(tg[3], alpha=layout.k * layout.plane)
            else:
                np.einsum("i,in->n", self._slot_weights, u, out=s32)
            const = (layout.origin - (bx - 1 - p) - layout.wp * (by - 1 - p)
                     - (1 + self._lo) * (1 + layout.k) * layout.plane)
        np.add(s32, np.uint32(const % 2 ** 32), out=s32)
        np.copyto(slot, s32)  # (cheaper than adding into the int64 output)

    # -- the general path -----------------------------------------------------------------------
    def _project(self, inv: np.ndarray, base: tuple[np.ndarray, np.ndarray, np.ndarray]):
        """RGB coordinates ``(u, v)`` float32 of samples with bases ``base``; ``rho`` = d_RGB / d_d."""
        bu, bv, br = (a.astype(np.float32) for a in base)
        u = bu + inv * f32(self.W_inv[0, 3])
        v = bv + inv * f32(self.W_inv[1, 3])
        rho = None
        if self.exact_z:
            rho = br + inv * f32(self.W_inv[2, 3])
            u = u / rho
            v = v / rho
        if self._color_distorted:
            c = self.color
            xn = (u - f32(c.cx)) * f32(1.0 / c.fx)
            yn = (v - f32(c.cy)) * f32(1.0 / c.fy)
            xy = c.distortion.distort(np.stack([xn, yn], axis=-1))
            u = (xy[:, 0] * c.fx + c.cx).astype(np.float32)
            v = (xy[:, 1] * c.fy + c.cy).astype(np.float32)
        return u, v, rho

    def _carried(self, d: np.ndarray, rho: np.ndarray | None) -> np.ndarray:
        """The depth written: d_d (paper) or d_d ρ rounded (exact_z)."""
        if rho is None:
            return d
        z = d * rho + f32(0.5)
        np.clip(z, f32(1), f32(65535), out=z)
        zi = z.astype(np.uint16)
        zi[d == 0] = 0
        return zi

    def reference(self, depth: np.ndarray) -> np.ndarray:
        """The general path: float32 projection of every depth pixel, then integer rasterisation."""
        d = np.ascontiguousarray(depth).reshape(-1)
        zb = ZBuffer(self.color.height, self.color.width, max_class=3)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            inv = f32(1.0 / self.depth_scale) / d.astype(np.float32)  # 1/d_d in 1/m; d = 0 gives inf
            if self.splat == "point":
                u, v, rho = self._project(inv, self._bases[0])
                x = _floor_i64(u + f32(0.5))
                y = _floor_i64(v + f32(0.5))
                return zb.points(x, y, self._carried(d, rho))
            # footprint: the RGB pixels whose centres lie in (u_left, u_right] x (v_top, v_bottom]
            ul, _, rho = self._project(inv, self._bases[0])
            _, vt, _ = self._project(inv, self._bases[1])
            ur, _, _ = self._project(inv, self._bases[2])
            _, vb, _ = self._project(inv, self._bases[3])
            if self.exact_z:  # the carried depth: ρ at the pixel centre
                _, _, rho = self._project(inv, self._base(0.0, 0.0))
            vals = self._carried(d, rho)
            return zb.rects(_floor_i64(ul) + 1, _floor_i64(vt) + 1, _floor_i64(ur), _floor_i64(vb), vals,
                            w_lo=0, h_lo=0, n_classes=2)


def _floor_i64(a: np.ndarray) -> np.ndarray:
    """``floor`` as int64; NaN and infinities become values far outside any image."""
    a = np.nan_to_num(np.floor(a), nan=-(2.0 ** 40), posinf=2.0 ** 40, neginf=-(2.0 ** 40))
    return np.clip(a, -(2.0 ** 40), 2.0 ** 40).astype(np.int64)


def W_axes_flipped(W_inv: np.ndarray) -> bool:
    """True when ``W^-1`` mirrors an image axis (footprint bounds then come out reversed)."""
    return bool(W_inv[0, 0] < 0 or W_inv[1, 1] < 0)

"""Coarse-to-fine inverse-compositional Gauss-Newton alignment of a frame against a reference.

Per level and iteration one compiled pass over the level's ``N`` selected points
(:func:`directfusion.slam.align_kernels.photometric_system`) does, per point:

1. the warp of the reference point into the current level's pixels (``K T_cur_ref P``);
2. its bilinear sample of the current level (NaN when the footprint leaves the image: such
   points need no separate test), through the lens on level 0 of a distorted camera
   (:class:`directfusion.slam.prepare.DistortedImage`);
3. the residual ``r = I_cur(w) - (g I_ref + b)`` and its robust weight (Student-t as DVO, or Huber);
4. its share of the 9x9 normal equations, the gradient and the weighted error at once
   (``sum w s s^T`` with ``s = [J, I_ref, 1, r]``, the reference's ``system`` rows and ``r``).

The 8x8 solve (pose + affine brightness, a Cholesky factorisation: the damped normal equations are
positive definite) and the pose update are float64. The Jacobian is the
reference's (inverse-compositional, :func:`directfusion.slam.keyframe.build_levels`); the increment
``delta`` found on the reference side is applied as ``T_cur_ref <- T_cur_ref exp(-delta)``, the
left-multiplicative update ``exp(xi) T_cur_ref`` of CONVENTIONS.md with
``xi = -Ad(T_cur_ref) delta``.

Why a kernel and not array operations or torch: the loop runs ~9 times per frame on ~1500 points,
where per-call overhead dominates: as numpy array operations + ``cv2.remap`` an iteration was ~55
calls, in torch (eager) more than twice that time (``bench/track.py`` times all three). The same
residuals and Jacobians are implemented in torch, batch-first and differentiable, in
:mod:`directfusion.slam.photometric`; the tests check that both agree.

An optional geometric term (projective point-to-plane distance of the current depth to the
reference surface: the joint RGB-D cost of DVO-SLAM / ElasticFusion) joins on the finest levels;
each term is normalised by its robust scale.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from directfusion.slam.align_kernels import ROBUST_CODES, geometric_system, photometric_system
from directfusion.slam.keyframe import KeyframeLevel
from directfusion.geometry import adjoint, exp6, inv_T

__all__ = ["AlignOptions", "AlignResult", "align", "warp_residuals"]

_NO_MAP = np.zeros((0, 0), np.float32)  # a pinhole image: no lens maps


@dataclass
class AlignOptions:
    """Solver settings (a subset of :class:`directfusion.slam.tracker.TrackerConfig`)."""

    iterations: tuple[int, ...] = (2, 3, 4)  # per level, level 0 first
    finest_level: int = 0
    robust: str = "student_t"
    student_t_nu: float = 5.0
    huber_k: float = 1.345
    brightness: bool = True
    gain_range: tuple[float, float] = (0.5, 2.0)
    bias_range: tuple[float, float] = (-0.5, 0.5)
    step_eps: float = 1e-5
    inlier_threshold: float = 0.1
    min_z: float = 0.05
    geometric_weight: float = 0.0
    geometric_levels: int = 2
    damping: float = 1e-6


@dataclass
class AlignResult:
    """Outcome of :func:`align`.

    Attributes:
        T_cur_ref: ``(4, 4)`` float64 estimated pose of the reference in the current camera.
        brightness: ``(g, b)``, ``I_cur ~ g I_ref + b``.
        iterations: iterations run per level (index = level; 0 for levels not run).
        rms: RMS photometric residual of the valid points at the finest level (intensity, 0..1).
        valid_share: share of the finest level's points that project into the image (overlap).
        inlier_share: share of the finest level's points with ``|r| <= inlier_threshold``.
        sigma: robust scale of the photometric residuals at the finest level.
        condition: condition number of the 6x6 pose Hessian at the finest level, translation
            scaled by the median scene depth (so that it does not depend on units).
        hessian: ``(6, 6)`` pose block of the photometric normal equations, per unit weight.
        finite: False when anything became NaN/inf (the pose is then the initial one).
    """

    T_cur_ref: np.ndarray
    brightness: tuple[float, float]
    iterations: list[int]
    rms: float
    valid_share: float
    inlier_share: float
    sigma: float
    condition: float
    hessian: np.ndarray = field(repr=False)
    finite: bool = True


def warp_residuals(lv: KeyframeLevel, image: np.ndarray, T_cur_ref: np.ndarray, brightness: tuple[float, float] = (1.0, 0.0),
                   min_z: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The solver's photometric residuals of one level: ``r (N,)`` (NaN = invalid), ``u, v (N,)``.

    ``r = I_cur(pi(T P)) - (g I_ref + b)`` with ``I_cur`` = ``image`` (the current frame's pinhole
    level, same intrinsics as ``lv``), bilinear, NaN where the bilinear footprint leaves the image.
    """
    N = lv.n
    u, v, r = np.empty(N), np.empty(N), np.empty(N)
    T = np.asarray(T_cur_ref, dtype=np.float64)
    photometric_system(lv.points, lv.system, lv.intrinsics.K @ T[:3, :], float(min_z),
                       np.ascontiguousarray(image, dtype=np.float32), _NO_MAP, _NO_MAP, float(brightness[0]),
                       float(brightness[1]), ROBUST_CODES["none"], 1.0, 1.0, 1.0, u, v, u, v, r, np.empty((9, 9)))
    return r, u, v


def align(
    levels: list[KeyframeLevel],
    images: list[np.ndarray],
    T_init: np.ndarray,
    brightness: tuple[float, float] = (1.0, 0.0),
    opt: AlignOptions | None = None,
    depth: np.ndarray | None = None,
    geo_pose: tuple[np.ndarray, np.ndarray] | None = None,
) -> AlignResult:
    """Align the current frame to a reference, coarse to fine.

    Args:
        levels: the reference's per-level data (level 0 first).
        images: the current frame's per-level ``(H_l, W_l)`` float32 intensities; level 0 may be
            a :class:`directfusion.slam.prepare.DistortedImage` (sampled through the lens).
        T_init: ``(4, 4)`` initial ``T_cur_ref`` (e.g. from the motion prior).
        brightness: initial affine brightness ``(g, b)``.
        opt: solver options.
        depth: ``(H, W)`` float32 level-0 depth of the current frame, NaN where invalid, or a
            :class:`directfusion.slam.prepare.DistortedImage` (:class:`directfusion.slam.prepare.FramePreparer`),
            needed when ``opt.geometric_weight > 0``.
        geo_pose: ``(L, R)``, ``(4, 4)`` each: the geometric term constrains ``L T R`` instead of
            ``T`` (the depth images' own times, see :meth:`directfusion.slam.tracker.Tracker`).
    """
    opt = opt or AlignOptions()
    T = np.array(T_init, dtype=np.float64)
    g, b = (float(brightness[0]), float(brightness[1])) if opt.brightness else (1.0, 0.0)
    n_levels = len(levels)
    iters_run = [0] * n_levels
    nb = 8 if opt.brightness else 6
    use_geo = opt.geometric_weight > 0 and depth is not None
    damp = np.eye(nb) * opt.damping
    eps2 = opt.step_eps * opt.step_eps
    nu, nu1 = opt.student_t_nu, opt.student_t_nu + 1.0
    student = opt.robust == "student_t"
    robust = ROBUST_CODES[opt.robust]
    min_z = float(opt.min_z)
    HH = np.empty((9, 9))
    finite = True
    last = None
    for lvl in range(n_levels - 1, opt.finest_level - 1, -1):
        lv = levels[lvl]
        N = lv.n
        if N < 10:
            continue
        image = images[lvl]
        if isinstance(image, np.ndarray):  # a pinhole level
            img, map_x, map_y = np.ascontiguousarray(image, dtype=np.float32), _NO_MAP, _NO_MAP
        else:  # a DistortedImage: the recorded level 0, sampled through the lens
            img, map_x, map_y = image.image, image.lens.map_x, image.lens.map_y
        K = lv.intrinsics.K
        max_it = opt.iterations[min(lvl, len(opt.iterations) - 1)]
        geo = (_GeoLevel(lv, lvl, opt, depth, geo_pose) if use_geo and lvl < opt.finest_level + opt.geometric_levels
               else None)
        u, v, ud, vd, r = (np.empty(N) for _ in range(5))
        sigma2 = 0.0  # estimated by the first evaluation
        n_valid = 0
        for it in range(max_it):
            n, s2 = photometric_system(lv.points, lv.system, K @ T[:3, :], min_z, img, map_x, map_y, g, b, robust, nu,
                                       opt.huber_k, sigma2, u, v, ud, vd, r, HH)
            if sigma2 <= 0.0:
                sigma2, n_valid = s2, n
                if n_valid < 10:
                    break
            H = HH[:nb, :nb] + damp * (HH[0, 0] + HH[3, 3] + 1e-12)
            gvec = HH[:nb, 8].copy()
            if student:
                sigma2 = max(nu1 * HH[8, 8] / n_valid, 1e-10)
            if geo is not None:
                Hg, gg, gs2 = geo.system(T, u, v, ud, vd, map_x.size > 0)
                if Hg is not None:
                    scale = opt.geometric_weight * sigma2 / gs2
                    H[:6, :6] += scale * Hg
                    gvec[:6] += scale * gg
            last = (lvl, HH.copy(), n_valid, N, sigma2, r)
            ok, theta = cv2.solve(H, gvec.reshape(nb, 1), flags=cv2.DECOMP_CHOLESKY)
            theta = theta[:, 0]
            if not ok or not math.isfinite(float(theta.sum())):
                if not ok and math.isfinite(float(H.sum())):
                    break  # not positive definite (no information on some direction): keep the pose
                finite = False
                break
            delta = theta[:6] / g
            T = T @ exp6(-delta)
            if opt.brightness:
                g = min(max(g + theta[6], opt.gain_range[0]), opt.gain_range[1])
                b = min(max(b + theta[7], opt.bias_range[0]), opt.bias_range[1])
            iters_run[lvl] = it + 1
            if float(delta @ delta) < eps2:
                break
        if not finite:
            break
    if not finite or last is None or not np.all(np.isfinite(T)):
        return AlignResult(np.array(T_init, dtype=np.float64), (g, b), iters_run, math.inf, 0.0, 0.0, math.inf,
                           math.inf, np.zeros((6, 6)), False)
    lvl, HH, n_valid, N, sigma2, r = last  # r: residuals of the last evaluation (NaN where invalid)
    ok = ~np.isnan(r)
    rms = math.sqrt(float(np.square(r[ok]).sum()) / max(n_valid, 1.0))
    inliers = float(np.count_nonzero(np.abs(r[ok]) <= opt.inlier_threshold))
    Hp = HH[:6, :6] / max(HH[7, 7], 1e-12)
    zmed = levels[lvl].median_depth
    D = np.array([zmed, zmed, zmed, 1.0, 1.0, 1.0])
    cond = math.inf
    if np.all(np.isfinite(Hp)):
        ev = np.linalg.eigvalsh(Hp * D[:, None] * D[None, :])
        cond = float(ev[-1] / ev[0]) if ev[0] > 0 else math.inf
    return AlignResult(T, (g, b), iters_run, rms, n_valid / N, inliers / N, math.sqrt(sigma2), cond, Hp, True)


class _GeoLevel:
    """Point-to-plane normal equations ``(6, 6), (6,)`` of one level, in the solver's ``delta``.

    The measured point ``Q = z ray(u, v)`` (current level-0 depth ``z``, bilinear, at the warped
    position, along the ray of that pixel) is compared with the reference tangent plane
    ``n . X = n . P`` in the reference frame: ``r = n . (T^-1 Q - P)``. With ``n' = R n`` this is
    ``r = z (n' . ray) - n' . t - n . P``: per point, four dot products of the normal with the
    rows of ``B R`` (:func:`~directfusion.slam.align_kernels.geometric_system`). Under
    ``T <- T exp(-delta)``, ``T^-1 Q <- exp(delta) T^-1 Q``, so
    ``d r / d delta = [n, q x n]`` with ``q = T^-1 Q``; it is linearised at the reference point
    (``q ~ P`` at convergence), ``[n, P x n]``, which the reference precomputes
    (``KeyframeLevel.geo_system``). Minimising ``(r + J delta)^2`` is the solver's
    ``(r - J' delta)^2`` with ``J' = -J``, hence the sign of the gradient. Points without depth,
    without a normal or outside the image are NaN and drop out.
    """

    def __init__(self, lv: KeyframeLevel, level: int, opt: AlignOptions, depth, geo_pose=None):
        self.lv = lv
        self.pose = None
        if geo_pose is not None:
            L, R = geo_pose
            self.pose = (np.asarray(L, np.float64), np.asarray(R, np.float64), adjoint(inv_T(R)))
        if isinstance(depth, np.ndarray):
            self.depth, self.map_x, self.map_y = np.ascontiguousarray(depth, dtype=np.float32), _NO_MAP, _NO_MAP
        else:  # a DistortedImage: the recorded depth, read through the lens
            self.depth, self.map_x, self.map_y = depth.image, depth.lens.map_x, depth.lens.map_y
        K = lv.intrinsics
        self.scale = float(1 << level)  # level pixel -> level-0 pixel: u0 = (u + 0.5) 2^l - 0.5
        self.off = 0.5 * (1 << level) - 0.5
        # B @ R gives the rows (a, b, e) of n'.ray = a u + b v + e, n' = R n, and (row 3 = t) f = n'.t
        self.B = np.array([[1.0 / K.fx, 0.0, 0.0], [0.0, 1.0 / K.fy, 0.0], [-K.cx / K.fx, -K.cy / K.fy, 1.0],
                           [0.0, 0.0, 0.0]])
        self.HH = np.empty((7, 7))
        self.nu = opt.student_t_nu
        self.sigma2 = 0.0  # estimated by the first evaluation; inf: too few points, no term
        self.n_ok = 0

    def system(self, T: np.ndarray, u: np.ndarray, v: np.ndarray, ud: np.ndarray, vd: np.ndarray, lensed: bool):
        """Normal equations at pose ``T`` for the points' warped level pixels ``u, v`` (and their
        lens positions ``ud, vd`` when the photometric term sampled through the lens, ``lensed``)."""
        lv = self.lv
        if lv.geo_system is None or math.isinf(self.sigma2):
            return None, None, 0.0
        Ad = None
        if self.pose is not None:
            L, Rt, Ad = self.pose
            T = L @ T @ Rt
        B = self.B
        B[3] = T[:3, 3]
        lens_uv = lensed and self.scale == 1 and self.pose is None and self.map_x.size > 0
        n_ok, used = geometric_system(lv.points, lv.intrinsics.K @ T[:3, :], self.pose is not None, u, v, ud, vd,
                                      lens_uv, self.scale, self.off, self.depth, self.map_x, self.map_y,
                                      B @ T[:3, :3], lv.normals, lv.plane_offset, lv.geo_system, self.nu,
                                      self.sigma2, self.HH)
        if self.sigma2 <= 0.0:
            self.n_ok = n_ok
        if math.isinf(used):
            self.sigma2 = used
            return None, None, 0.0
        HH = self.HH
        self.sigma2 = max((self.nu + 1.0) * HH[6, 6] / self.n_ok, 1e-10)
        H, g = HH[:6, :6], -HH[:6, 6]
        if Ad is not None:  # delta_geo = Ad delta
            H, g = Ad.T @ H @ Ad, Ad.T @ g
        return H.copy(), g, used

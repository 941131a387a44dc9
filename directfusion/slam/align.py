"""Coarse-to-fine inverse-compositional Gauss-Newton alignment of a frame against a reference.

Per level and iteration the work is a handful of vector operations on channel-first ``(C, N)``
float32 arrays (``N`` = the level's selected points):

1. one ``(3, 4) x (4, N)`` product warps the reference points into the current level's pixels;
2. one bilinear gather of the current level (``cv2.remap`` with a NaN border: points that leave
   the image come out NaN and need no separate test);
3. residuals ``r = I_cur(w) - (g I_ref + b)`` and their robust weights (Student-t as DVO, or Huber);
4. one ``(9, N) x (N, 9)`` product that yields the normal equations, the gradient and the
   weighted error at once (the reference's ``system`` rows are ``[J, I_ref, 1, r]``). The rows are
   scaled by the square roots of the weights, so that the product is ``A A^T`` of one array, which
   BLAS computes as a symmetric rank-k update: half the multiplications of a general product.

The 8x8 solve (pose + affine brightness, a Cholesky factorisation: the damped normal equations are
positive definite) and the pose update are float64. The Jacobian is the
reference's (inverse-compositional, :func:`directfusion.slam.keyframe.build_levels`); the increment
``delta`` found on the reference side is applied as ``T_cur_ref <- T_cur_ref exp(-delta)``, the
left-multiplicative update ``exp(xi) T_cur_ref`` of CONVENTIONS.md with
``xi = -Ad(T_cur_ref) delta``.

Why numpy/OpenCV here and not torch: the loop runs ~9 times per frame on ~1500 points, where
per-call overhead dominates. One photometric iteration on 1858 points of a TUM keyframe (one
thread, median, ``bench/track.py``) costs 37 us in numpy + ``cv2.remap`` (which is also exact
bilinear interpolation, 1e-7 from float64) and 87 us in torch (eager, ``inference_mode``, tensors
made once; ``torch.compile`` is slower still, see :mod:`directfusion.slam`). The same residuals
and Jacobians are implemented in torch, batch-first and differentiable, in
:mod:`directfusion.slam.photometric`; the tests check that both agree. Level 0 of a distorted
camera is sampled through the lens (:class:`directfusion.slam.prepare.DistortedImage`).

An optional geometric term (projective point-to-plane distance of the current depth to the
reference surface: the joint RGB-D cost of DVO-SLAM / ElasticFusion) joins on the finest levels;
each term is normalised by its robust scale.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from directfusion.slam.keyframe import KeyframeLevel
from directfusion.geometry import adjoint, exp6, inv_T

__all__ = ["AlignOptions", "AlignResult", "align", "warp_residuals"]

_NAN = float("nan")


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

    ``r = I_cur(pi(T P)) - (g I_ref + b)`` with ``I_cur`` = ``image`` (the current frame's level,
    same intrinsics as ``lv``), bilinear, NaN where the bilinear footprint leaves the image.
    """
    M = (lv.intrinsics.K @ np.asarray(T_cur_ref, dtype=np.float64)[:3, :]).astype(np.float32)
    uvw = M @ lv.points
    z = np.maximum(uvw[2], np.float32(min_z))
    u = uvw[0] / z
    v = uvw[1] / z
    s = cv2.remap(image, u[None], v[None], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=_NAN)[0]
    g, b = brightness
    return s - (lv.intensity * np.float32(g) + np.float32(b)), u, v


def _initial_scale2(r: np.ndarray, opt: AlignOptions) -> tuple[float, float]:
    """Robust scale^2 of residuals ``(N,)`` (NaN = invalid) and the number of valid ones."""
    rr = r[~np.isnan(r)].astype(np.float64)
    n = float(rr.size)
    if not n:
        return 1.0, 0.0
    rr *= rr
    if opt.robust == "huber":
        s = float(np.median(np.sqrt(rr))) * 1.4826
        return max(s * s, 1e-10), n
    return _t_scale2(rr, opt.student_t_nu), n


def _t_scale2(rr: np.ndarray, nu: float, iterations: int = 5) -> float:
    """DVO's fixed point for the Student-t scale: ``s^2 = mean((nu + 1) r^2 / (nu + r^2 / s^2))``."""
    n = max(float(rr.size), 1.0)
    s2 = max(rr.sum() / n, 1e-10)
    c = rr * ((nu + 1.0) / n)
    d = np.empty_like(rr)
    for _ in range(iterations):
        np.multiply(rr, 1.0 / s2, out=d)
        d += nu
        s2 = max(float(np.divide(c, d, out=d).sum()), 1e-10)
    return s2


def _weights(r: np.ndarray, sigma2: float, opt: AlignOptions) -> np.ndarray:
    """Robust weights up to a common factor (Gauss-Newton does not depend on it); 0 where r is NaN."""
    if opt.robust == "huber":
        k = np.float32(opt.huber_k * math.sqrt(sigma2))
        w = np.float32(1.0) / np.maximum(np.abs(r), k)
    elif opt.robust == "none":
        w = np.where(np.isnan(r), np.float32(0.0), np.float32(1.0))
    else:
        w = r * r
        w *= np.float32(1.0 / sigma2)
        w += np.float32(opt.student_t_nu)
        np.reciprocal(w, out=w)
    return np.fmax(w, np.float32(0.0), out=w)  # fmax drops NaN: weight 0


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
    nu1 = opt.student_t_nu + 1.0
    student = opt.robust == "student_t"
    min_z = np.float32(opt.min_z)
    finite = True
    last = None
    for lvl in range(n_levels - 1, opt.finest_level - 1, -1):
        lv = levels[lvl]
        N = lv.n
        if N < 10:
            continue
        P, S, Iref = lv.points, lv.system, lv.intensity
        image = images[lvl]
        lensed = not isinstance(image, np.ndarray)  # a DistortedImage: sample through the lens
        K = lv.intrinsics.K
        max_it = opt.iterations[min(lvl, len(opt.iterations) - 1)]
        geo = _GeoLevel(lv, lvl, opt, geo_pose) if use_geo and lvl < opt.finest_level + opt.geometric_levels else None
        A = np.empty_like(S)
        sigma2 = None
        n_valid = 0.0
        for it in range(max_it):
            uvw = (K @ T[:3, :]).astype(np.float32) @ P
            z = np.maximum(uvw[2], min_z)
            u = uvw[0] / z
            v = uvw[1] / z
            if lensed:
                lens_uv = image.lens(u[None], v[None])
                s = image.sample(None, None, lens_uv)
            else:
                lens_uv = None
                s = cv2.remap(image, u[None], v[None], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=_NAN)[0]
            r = s - Iref * np.float32(g)
            r -= np.float32(b)  # NaN where the point left the image
            if sigma2 is None:
                sigma2, n_valid = _initial_scale2(r, opt)
                if n_valid < 10:
                    break
            w = np.sqrt(_weights(r, sigma2, opt))
            np.copyto(S[8], r)
            np.copyto(S[8], np.float32(0.0), where=np.isnan(r))
            np.multiply(S, w, out=A)
            HH = (A @ A.T).astype(np.float64)  # = (S * w^2) @ S.T, by a symmetric rank-k update
            H = HH[:nb, :nb] + damp * (HH[0, 0] + HH[3, 3] + 1e-12)
            gvec = HH[:nb, 8]
            if student:
                sigma2 = max(nu1 * HH[8, 8] / n_valid, 1e-10)
            if geo is not None:
                Hg, gg, gs2 = geo.system(T, u, v, depth, lens_uv)
                if Hg is not None:
                    scale = opt.geometric_weight * sigma2 / gs2
                    H[:6, :6] += scale * Hg
                    gvec = gvec.copy()
                    gvec[:6] += scale * gg
            last = (lvl, HH, n_valid, N, sigma2)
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
    lvl, HH, n_valid, N, sigma2 = last
    r = levels[lvl].system[8]  # residuals of the last evaluation (0 where invalid)
    rms = math.sqrt(float(r @ r) / max(n_valid, 1.0))
    inliers = float(np.count_nonzero(np.abs(r) <= opt.inlier_threshold)) - (N - n_valid)
    Hp = HH[:6, :6] / max(HH[7, 7], 1e-12)
    zmed = levels[lvl].median_depth
    D = np.array([zmed, zmed, zmed, 1.0, 1.0, 1.0])
    cond = math.inf
    if np.all(np.isfinite(Hp)):
        ev = np.linalg.eigvalsh(Hp * D[:, None] * D[None, :])
        cond = float(ev[-1] / ev[0]) if ev[0] > 0 else math.inf
    return AlignResult(T, (g, b), iters_run, rms, n_valid / N, max(inliers, 0.0) / N, math.sqrt(sigma2), cond, Hp, True)


class _GeoLevel:
    """Point-to-plane normal equations ``(6, 6), (6,)`` of one level, in the solver's ``delta``.

    The measured point ``Q = z ray(u, v)`` (current level-0 depth ``z``, bilinear, at the warped
    position, along the ray of that pixel) is compared with the reference tangent plane
    ``n . X = n . P`` in the reference frame: ``r = n . (T^-1 Q - P)``. With ``n' = R n`` this is
    ``r = z (n' . ray) - n' . t - n . P``, one ``(4, 3) x (3, N)`` product and a few vector
    operations per iteration. Under ``T <- T exp(-delta)``, ``T^-1 Q <- exp(delta) T^-1 Q``, so
    ``d r / d delta = [n, q x n]`` with ``q = T^-1 Q``; it is linearised at the reference point
    (``q ~ P`` at convergence), ``[n, P x n]``, which the reference precomputes
    (``KeyframeLevel.geo_system``). Minimising ``(r + J delta)^2`` is the solver's
    ``(r - J' delta)^2`` with ``J' = -J``, hence the sign of the gradient. Points without depth,
    without a normal or outside the image are NaN and drop out.
    """

    def __init__(self, lv: KeyframeLevel, level: int, opt: AlignOptions, geo_pose=None):
        self.lv = lv
        self.pose = None
        if geo_pose is not None:
            L, R = geo_pose
            self.pose = (np.asarray(L, np.float64), np.asarray(R, np.float64), adjoint(inv_T(R)))
        self.G = lv.geo_system
        K = lv.intrinsics
        self.scale = np.float32(1 << level)  # level pixel -> level-0 pixel: u0 = (u + 0.5) 2^l - 0.5
        self.off = np.float32(0.5 * (1 << level) - 0.5)
        # B @ R gives the rows (a, b, e) of n'.ray = a u + b v + e, n' = R n, and (row 3 = t) f = n'.t
        self.B = np.array([[1.0 / K.fx, 0.0, 0.0], [0.0, 1.0 / K.fy, 0.0], [-K.cx / K.fx, -K.cy / K.fy, 1.0],
                           [0.0, 0.0, 0.0]])
        self.A = np.empty_like(self.G) if self.G is not None else None
        self.nu = opt.student_t_nu
        self.sigma2: float | None = None
        self.n_ok = 0.0

    def system(self, T: np.ndarray, u: np.ndarray, v: np.ndarray, depth, lens_uv=None):
        """Normal equations at pose ``T`` for the points' warped level pixels ``u, v``; ``depth`` is
        the level-0 depth (an array, or a :class:`~directfusion.slam.prepare.DistortedImage`) and
        ``lens_uv`` its recorded positions when the caller has them (level 0, same pose)."""
        lv, G = self.lv, self.G
        if G is None:
            return None, None, 0.0
        Ad = None
        if self.pose is not None:
            lens_uv = None
            L, Rt, Ad = self.pose
            T = L @ T @ Rt
            uvw = (lv.intrinsics.K @ T[:3, :]).astype(np.float32) @ lv.points
            z = np.maximum(uvw[2], np.float32(0.05))
            u = uvw[0] / z
            v = uvw[1] / z
        u0, v0 = (u * self.scale + self.off, v * self.scale + self.off) if self.scale != 1 else (u, v)
        if isinstance(depth, np.ndarray):
            z = cv2.remap(depth, u0[None], v0[None], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=_NAN)[0]
        else:
            z = depth.sample(u0[None], v0[None], lens_uv if self.scale == 1 else None)
        B = self.B
        B[3] = T[:3, 3]
        abef = (B @ T[:3, :3]).astype(np.float32) @ lv.normals
        r = abef[0] * u
        r += abef[1] * v
        r += abef[2]
        r *= z
        r -= abef[3]
        r -= lv.plane_offset  # NaN without depth or normal
        if self.sigma2 is None:
            rr = r[~np.isnan(r)].astype(np.float64)
            self.n_ok = float(rr.size)
            self.sigma2 = _t_scale2(rr * rr, self.nu) if rr.size >= 20 else math.inf
        if not math.isfinite(self.sigma2):
            return None, None, 0.0
        w = r * r
        w += np.float32(self.nu * self.sigma2)
        np.sqrt(w, out=w)
        np.reciprocal(w, out=w)
        np.fmax(w, np.float32(0.0), out=w)  # square roots of the weights, 0 where r is NaN
        np.copyto(G[6], r)
        np.copyto(G[6], np.float32(0.0), where=np.isnan(r))
        np.multiply(G, w, out=self.A)
        HH = (self.A @ self.A.T).astype(np.float64) * self.sigma2  # weights 1 / (nu + r^2 / s^2)
        used = self.sigma2
        self.sigma2 = max((self.nu + 1.0) * HH[6, 6] / self.n_ok, 1e-10)
        H, g = HH[:6, :6], -HH[:6, 6]
        if Ad is not None:  # delta_geo = Ad delta
            H, g = Ad.T @ H @ Ad, Ad.T @ g
        return H, g, used

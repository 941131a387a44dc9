"""Photometric and geometric residuals of RGB-D alignment, their Jacobians and robust weights.

All functions are pure and batch-first, in torch (float32 for tracking, float64 for checks), and
differentiable: the residuals work under autograd, and the analytic Jacobians here are checked
against autograd in the tests.

Notation (CONVENTIONS.md): ``T_cur_ref`` maps reference-keyframe points into the current camera;
a pose increment ``xi = (v, w)`` (translation first) acts by left multiplication,
``T_cur_ref <- exp(xi) @ T_cur_ref``. The photometric residual of reference pixel ``p`` with
depth ``Z(p)`` (paper eqs. 15-17, DVO) is::

    P = Z(p) K^-1 [p, 1]                          (reference point, eq. 15)
    r(xi) = I_cur(pi(exp(xi) T_cur_ref P)) - (g I_ref(p) + b)     (eqs. 16-17)

with affine brightness ``(g, b)``. Its Jacobian at ``xi = 0`` is ``dI/duv . dpi/dP' . [I, -[P']x]``
with ``P' = T_cur_ref P``. The tracker itself uses the *inverse-compositional* form, whose
Jacobian (:func:`inverse_compositional_jacobian`) depends only on the keyframe and is therefore
computed once per keyframe.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from directfusion.errors import TrackingError
from directfusion.geometry import se3_exp_torch

__all__ = [
    "check_shape",
    "transform_points",
    "backproject",
    "project",
    "pixel_to_grid",
    "bilinear_sample",
    "bilinear_sample_with_grad",
    "warp_points",
    "photometric_residuals",
    "photometric_jacobian",
    "inverse_compositional_jacobian",
    "point_to_plane_residuals",
    "point_to_plane_jacobian",
    "student_t_weights",
    "huber_weights",
]


def check_shape(name: str, t: torch.Tensor, shape: tuple) -> None:
    """Raise :class:`TrackingError` unless ``t`` has ``len(shape)`` dims matching ``shape``
    (``None`` entries are free)."""
    if not isinstance(t, torch.Tensor):
        raise TrackingError(f"{name}: expected a torch tensor, got {type(t).__name__}")
    if t.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise TrackingError(f"{name}: expected shape {want}, got {tuple(t.shape)}")


# -- geometry ----------------------------------------------------------------------------------
def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """``R p + t`` for poses ``(B, 4, 4)`` and points ``(B, N, 3)`` -> ``(B, N, 3)``."""
    check_shape("T", T, (None, 4, 4))
    check_shape("points", points, (T.shape[0], None, 3))
    return points @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]


def backproject(uv: torch.Tensor, z: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Points ``(B, N, 3)`` of pixels ``(B, N, 2)`` at depths ``(B, N)`` for pinhole ``K`` ``(B, 3, 3)``."""
    check_shape("uv", uv, (None, None, 2))
    check_shape("z", z, uv.shape[:2])
    check_shape("K", K, (uv.shape[0], 3, 3))
    fx, fy, cx, cy = K[:, 0, 0, None], K[:, 1, 1, None], K[:, 0, 2, None], K[:, 1, 2, None]
    x = (uv[..., 0] - cx) / fx * z
    y = (uv[..., 1] - cy) / fy * z
    return torch.stack([x, y, z], dim=-1)


def project(points: torch.Tensor, K: torch.Tensor, min_z: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixels ``(B, N, 2)`` and depths ``(B, N)`` of camera-frame points ``(B, N, 3)``.

    Depths below ``min_z`` are clamped for the division (such points are invalid anyway; callers
    test ``z > 0``), so that no NaN or infinity appears.
    """
    check_shape("points", points, (None, None, 3))
    check_shape("K", K, (points.shape[0], 3, 3))
    z = points[..., 2]
    zs = z.clamp_min(min_z)
    u = K[:, 0, 0, None] * points[..., 0] / zs + K[:, 0, 2, None]
    v = K[:, 1, 1, None] * points[..., 1] / zs + K[:, 1, 2, None]
    return torch.stack([u, v], dim=-1), z


def pixel_to_grid(uv: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Pixel coordinates ``(..., 2)`` to ``grid_sample``'s normalised ``[-1, 1]`` (align_corners=False).

    With pixel centres at integers, ``u = -0.5`` maps to -1 and ``u = W - 0.5`` to +1.
    """
    scale = uv.new_tensor([2.0 / width, 2.0 / height])
    offset = uv.new_tensor([1.0 / width - 1.0, 1.0 / height - 1.0])
    return uv * scale + offset


def bilinear_sample(image: torch.Tensor, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear samples ``(B, C, N)`` of images ``(B, C, H, W)`` at pixels ``(B, N, 2)``.

    ``valid`` ``(B, N)`` is True where all four taps lie inside the image
    (``0 <= u <= W - 1`` and ``0 <= v <= H - 1``); elsewhere the sample is not meaningful.
    Differentiable with respect to ``uv`` and ``image`` (``grid_sample``).
    """
    check_shape("image", image, (None, None, None, None))
    check_shape("uv", uv, (image.shape[0], None, 2))
    _, _, h, w = image.shape
    grid = pixel_to_grid(uv, h, w)[:, None]  # (B, 1, N, 2)
    out = F.grid_sample(image, grid, mode="bilinear", padding_mode="border", align_corners=False)[:, :, 0]
    valid = (uv[..., 0] >= 0) & (uv[..., 0] <= w - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= h - 1)
    return out, valid


def bilinear_sample_with_grad(image: torch.Tensor, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Bilinear samples, their exact spatial derivative and validity.

    Args:
        image: ``(B, C, H, W)``.
        uv: ``(B, N, 2)`` pixel coordinates.

    Returns:
        values ``(B, C, N)``, gradient ``(B, C, N, 2)`` (d/du, d/dv of the bilinear interpolant,
        what autograd of ``grid_sample`` gives away from pixel centres), valid ``(B, N)``.
    """
    check_shape("image", image, (None, None, None, None))
    check_shape("uv", uv, (image.shape[0], None, 2))
    b, c, h, w = image.shape
    u, v = uv[..., 0], uv[..., 1]
    valid = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    u0 = u.detach().floor().clamp(0, max(w - 2, 0))
    v0 = v.detach().floor().clamp(0, max(h - 2, 0))
    fu, fv = u - u0, v - v0
    iu, iv = u0.long(), v0.long()
    flat = image.reshape(b, c, h * w)

    def tap(dv: int, du: int) -> torch.Tensor:
        idx = ((iv + dv).clamp(0, h - 1) * w + (iu + du).clamp(0, w - 1))[:, None].expand(b, c, -1)
        return flat.gather(2, idx)

    i00, i01, i10, i11 = tap(0, 0), tap(0, 1), tap(1, 0), tap(1, 1)
    fu, fv = fu[:, None], fv[:, None]
    top = i00 + (i01 - i00) * fu
    bot = i10 + (i11 - i10) * fu
    val = top + (bot - top) * fv
    du = (i01 - i00) * (1 - fv) + (i11 - i10) * fv
    dv = bot - top
    return val, torch.stack([du, dv], dim=-1), valid


def _exp(xi: torch.Tensor) -> torch.Tensor:
    check_shape("xi", xi, (None, 6))
    return se3_exp_torch(xi)


def warp_points(xi: torch.Tensor | None, T_cur_ref: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """``exp(xi) T_cur_ref P``: reference points ``(B, N, 3)`` in the current camera (``xi`` may be None)."""
    T = T_cur_ref if xi is None else _exp(xi) @ T_cur_ref
    return transform_points(T, points)


# -- photometric term --------------------------------------------------------------------------
def photometric_residuals(
    xi: torch.Tensor | None,
    T_cur_ref: torch.Tensor,
    points: torch.Tensor,
    ref_intensity: torch.Tensor,
    cur_image: torch.Tensor,
    K: torch.Tensor,
    brightness: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Photometric residuals ``r (B, N)`` and validity ``(B, N)`` (paper eq. 17).

    Args:
        xi: ``(B, 6)`` increment applied on the left of ``T_cur_ref``, or None (zero).
        T_cur_ref: ``(B, 4, 4)`` pose of the reference keyframe in the current camera.
        points: ``(B, N, 3)`` reference points (keyframe camera frame, metres).
        ref_intensity: ``(B, N)`` keyframe intensities at those points.
        cur_image: ``(B, 1, H, W)`` current intensities (undistorted, same level as ``K``).
        K: ``(B, 3, 3)`` pinhole intrinsics of that level.
        brightness: ``(B, 2)`` affine brightness ``(g, b)``; default ``(1, 0)``.

    ``r = I_cur(pi(exp(xi) T P)) - (g I_ref + b)``; invalid where the point is behind the camera
    or its bilinear footprint leaves the image.
    """
    check_shape("cur_image", cur_image, (points.shape[0], 1, None, None))
    check_shape("ref_intensity", ref_intensity, points.shape[:2])
    Pc = warp_points(xi, T_cur_ref, points)
    uv, z = project(Pc, K)
    val, valid = bilinear_sample(cur_image, uv)
    ref = ref_intensity
    if brightness is not None:
        check_shape("brightness", brightness, (points.shape[0], 2))
        ref = ref * brightness[:, :1] + brightness[:, 1:]
    return val[:, 0] - ref, valid & (z > 0)


def _projection_chain(Pc: torch.Tensor, K: torch.Tensor, grad_uv: torch.Tensor) -> torch.Tensor:
    """``grad_uv (B, N, 2) . dpi/dP (P = Pc (B, N, 3)) . [I, -[P]x]`` -> ``(B, N, 6)``."""
    fx, fy = K[:, 0, 0, None], K[:, 1, 1, None]
    x, y, z = Pc[..., 0], Pc[..., 1], Pc[..., 2]
    iz = 1.0 / z.clamp_min(1e-6)
    gu = grad_uv[..., 0] * fx
    gv = grad_uv[..., 1] * fy
    a = torch.stack([gu * iz, gv * iz, -(gu * x + gv * y) * iz * iz], dim=-1)  # dI/dP
    return torch.cat([a, torch.linalg.cross(Pc, a, dim=-1)], dim=-1)


def photometric_jacobian(
    T_cur_ref: torch.Tensor,
    points: torch.Tensor,
    cur_image: torch.Tensor,
    K: torch.Tensor,
    brightness: torch.Tensor | None = None,
) -> torch.Tensor:
    """Analytic ``d r / d xi`` at ``xi = 0`` of :func:`photometric_residuals`: ``(B, N, 6)``.

    Image gradient (exact derivative of the bilinear interpolant) x projection derivative x
    ``[I, -[P']x]``. Brightness does not enter (it scales the reference, not the warp).
    """
    check_shape("cur_image", cur_image, (points.shape[0], 1, None, None))
    Pc = transform_points(T_cur_ref, points)
    uv, _ = project(Pc, K)
    _, grad, _ = bilinear_sample_with_grad(cur_image, uv)
    return _projection_chain(Pc, K, grad[:, 0])


def inverse_compositional_jacobian(points: torch.Tensor, grad_uv: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Inverse-compositional Jacobian ``(B, N, 6)`` of the reference image warped by ``exp(delta)``.

    ``d I_ref(pi(exp(delta) P)) / d delta`` at 0, from the keyframe's image gradient ``(B, N, 2)``
    at its points ``(B, N, 3)``. The tracker solves ``J delta = r`` for it and updates
    ``T_cur_ref <- T_cur_ref exp(-delta)``: the Jacobian depends on the keyframe only.
    """
    check_shape("points", points, (None, None, 3))
    check_shape("grad_uv", grad_uv, points.shape[:2] + (2,))
    return _projection_chain(points, K, grad_uv)


# -- geometric term ----------------------------------------------------------------------------
def point_to_plane_residuals(
    xi: torch.Tensor | None,
    T_cur_ref: torch.Tensor,
    points: torch.Tensor,
    normals: torch.Tensor,
    cur_depth: torch.Tensor,
    K: torch.Tensor,
    associate: bool = True,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Projective point-to-plane residuals of the current depth against the keyframe surface.

    The reference point ``P`` is moved into the current camera, ``P' = exp(xi) T P``, and the
    current depth map is read at its projection, giving the measured point ``Q``. The residual is
    the distance of ``Q`` from the keyframe's tangent plane, in the current frame:
    ``r = n' . (Q - P')`` with ``n' = R n``, ``R`` the rotation of ``exp(xi) T``.

    Args:
        normals: ``(B, N, 3)`` unit normals of the keyframe surface at ``points``.
        cur_depth: ``(B, 1, H, W)`` current depth in metres (0 = invalid).
        associate: when False the measured point ``Q`` is taken at the projection for ``xi = 0``
            (fixed data association, as ICP linearises), so that autograd gives what
            :func:`point_to_plane_jacobian` computes.

    Returns:
        ``r (B, N)`` metres, ``valid (B, N)``, ``Q (B, N, 3)``.
    """
    check_shape("normals", normals, tuple(points.shape))
    check_shape("cur_depth", cur_depth, (points.shape[0], 1, None, None))
    T = T_cur_ref if xi is None else _exp(xi) @ T_cur_ref
    Pc = transform_points(T, points)
    Pa = Pc if (associate or xi is None) else transform_points(T_cur_ref, points)
    uv, z = project(Pa.detach() if not associate else Pa, K)
    d, valid = bilinear_sample(cur_depth, uv)
    # the sample is trusted only where all four depth taps are valid (no edge blending)
    ones, _ = bilinear_sample((cur_depth > 0).to(cur_depth.dtype), uv)
    valid = valid & (ones[:, 0] > 0.999) & (z > 0)
    Q = backproject(uv, d[:, 0], K)
    n = normals @ T[:, :3, :3].transpose(1, 2)
    r = ((Q - Pc) * n).sum(-1)
    return r, valid, Q


def point_to_plane_jacobian(T_cur_ref: torch.Tensor, normals: torch.Tensor, measured: torch.Tensor) -> torch.Tensor:
    """``d r / d xi`` ``(B, N, 6)`` at 0 of :func:`point_to_plane_residuals` with fixed association.

    With the measured point ``Q`` fixed, ``r = (R n) . (Q - P')``. Moving by ``xi = (v, w)`` turns
    ``n' = R n`` into ``n' + w x n'`` and ``P'`` into ``P' + v + w x P'``, so
    ``dr/dv = -n'`` and ``dr/dw = n' x (Q - P') - P' x n' = n' x Q``.

    Args:
        T_cur_ref: ``(B, 4, 4)``; normals: ``(B, N, 3)`` keyframe normals; measured: ``(B, N, 3)`` ``Q``.
    """
    check_shape("normals", normals, (T_cur_ref.shape[0], None, 3))
    check_shape("measured", measured, tuple(normals.shape))
    n = normals @ T_cur_ref[:, :3, :3].transpose(1, 2)
    return torch.cat([-n, torch.linalg.cross(n, measured, dim=-1)], dim=-1)


# -- robust weights ----------------------------------------------------------------------------
def student_t_weights(
    r: torch.Tensor, valid: torch.Tensor, nu: float = 5.0, iterations: int = 5, sigma: float | None = None
) -> tuple[torch.Tensor, float]:
    """DVO's Student-t weights ``w = (nu + 1) / (nu + (r / sigma)^2)`` and the scale ``sigma``.

    ``r`` ``(N,)`` or ``(B, N)``; ``valid`` of the same shape (invalid entries get weight 0).
    ``sigma`` is re-estimated ``iterations`` times from ``sigma^2 = mean(w r^2)`` (Kerl et al. 2013)
    starting from ``sigma`` when given, else from the RMS of the valid residuals.
    """
    if r.shape != valid.shape:
        raise TrackingError(f"student_t_weights: r {tuple(r.shape)} and valid {tuple(valid.shape)} differ")
    m = valid.to(r.dtype)
    n = float(m.sum())
    if n == 0:
        return torch.zeros_like(r), 0.0
    r2 = r * r * m
    s2 = float(r2.sum()) / n if sigma is None else sigma * sigma
    s2 = max(s2, 1e-12)
    for _ in range(max(1, iterations)):
        w = (nu + 1.0) / (nu + r2 / s2)
        s2 = max(float((w * r2).sum()) / n, 1e-12)
    w = (nu + 1.0) / (nu + r2 / s2) * m
    return w, math.sqrt(s2)


def huber_weights(r: torch.Tensor, valid: torch.Tensor, k: float = 1.345, scale: float | None = None) -> tuple[torch.Tensor, float]:
    """Huber weights ``min(1, k s / |r|)`` with the scale ``s`` = 1.4826 MAD of the valid residuals."""
    if r.shape != valid.shape:
        raise TrackingError(f"huber_weights: r {tuple(r.shape)} and valid {tuple(valid.shape)} differ")
    if not bool(valid.any()):
        return torch.zeros_like(r), 0.0
    if scale is None:
        scale = float(r[valid].abs().median()) * 1.4826
    scale = max(scale, 1e-12)
    a = r.abs()
    w = torch.where(a <= k * scale, torch.ones_like(r), k * scale / a.clamp_min(1e-30))
    return w * valid.to(r.dtype), scale

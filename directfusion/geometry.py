"""Rigid-body geometry: poses, rotations, quaternions and the one home of the SO(3)/SE(3) exp/log maps.

Conventions (see CONVENTIONS.md): a pose ``T_a_b`` is a ``(4, 4)`` float64 array mapping points in
frame b to frame a; quaternions are Hamilton ``(qx, qy, qz, qw)``; SE(3) tangent vectors are
``(vx, vy, vz, wx, wy, wz)``, translation first. Functions accept a leading batch dimension where
their docstring shows ``(..., )`` shapes.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from directfusion.errors import DirectFusionError

__all__ = [
    "make_T",
    "inv_T",
    "transform_points",
    "hat",
    "so3_exp",
    "so3_log",
    "se3_exp",
    "se3_log",
    "so3_left_jacobian",
    "exp6",
    "log6",
    "se3_exp_torch",
    "adjoint",
    "pose_delta",
    "orthonormalise",
    "quat_to_R",
    "R_to_quat",
    "nearest_rotation",
    "as_rigid",
    "as_rigid_many",
    "rotation_angle_deg",
    "NonRigidError",
]


class NonRigidError(DirectFusionError):
    """A matrix that should be a rigid transform is not one."""


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Build ``(..., 4, 4)`` poses from rotations ``(..., 3, 3)`` and translations ``(..., 3)``."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Invert rigid transforms ``(..., 4, 4)`` exactly (transpose of the rotation)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_T(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a pose ``(4, 4)`` to points ``(..., 3)``: ``R p + t``."""
    T = np.asarray(T, dtype=np.float64)
    return np.asarray(points) @ T[:3, :3].T + T[:3, 3]


def hat(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrices ``(..., 3, 3)`` of vectors ``(..., 3)``: ``hat(w) @ x == cross(w, x)``.

    Filled in place rather than stacked: the pose-graph solver calls it on every iteration, where
    nested ``np.stack`` calls cost more than the arithmetic."""
    w = np.asarray(w, dtype=np.float64)
    W = np.zeros(w.shape[:-1] + (3, 3))
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    W[..., 0, 1], W[..., 0, 2] = -z, y
    W[..., 1, 0], W[..., 1, 2] = z, -x
    W[..., 2, 0], W[..., 2, 1] = -y, x
    return W


# Series thresholds of the coefficients below, shared by the batched, single-vector and torch maps
# (tests/test_geometry.py checks the three against each other across them). Below _SERIES_A the
# first omitted term of A's and B's series is < 1e-17 relative; below _SERIES_C that of C's and D's.
_SERIES_A = 1e-4
_SERIES_C = 1e-2


def _coeffs(t2, xp=np):
    """``A = sin θ/θ``, ``B = (1 - cos θ)/θ²``, ``C = (θ - sin θ)/θ³`` from ``t2 = θ²``.

    Written once for numpy and torch (``xp`` is the array module). ``1 - cos θ`` loses
    ~|log10 θ²| digits, so B is ``2 sin²(θ/2)/θ²``; ``θ - sin θ`` cancels, so C is its Taylor
    series below ``_SERIES_C``. θ is taken from θ² only where θ is not small, so that the torch
    map has finite gradients at ξ = 0 (the point where the tracker's Jacobians are taken).
    """
    small = t2 < _SERIES_A**2
    series = t2 < _SERIES_C**2
    th = xp.sqrt(xp.where(small, xp.ones_like(t2), t2))
    A = xp.where(small, 1 - t2 / 6, xp.sin(th) / th)
    half = xp.sin(0.5 * th) / th
    B = xp.where(small, 0.5 - t2 / 24, 2 * half * half)
    tc = xp.sqrt(xp.where(series, xp.ones_like(t2), t2))
    C = xp.where(series, 1 / 6 - t2 / 120 + t2 * t2 / 5040, (tc - xp.sin(tc)) / (tc * tc * tc))
    return A, B, C


def coeffs1(t2: float) -> tuple[float, float, float]:
    """:func:`_coeffs` for one float: the single-vector path (:func:`exp6`), and the compiled PnP
    refinement, which has numba compile this very function (math on floats only, no calls into the
    package), so that the core itself stays free of numba."""
    if t2 < _SERIES_A**2:
        A, B = 1 - t2 / 6, 0.5 - t2 / 24
    else:
        th = math.sqrt(t2)
        half = math.sin(0.5 * th) / th
        A, B = math.sin(th) / th, 2 * half * half
    if t2 < _SERIES_C**2:
        C = 1 / 6 - t2 / 120 + t2 * t2 / 5040
    else:
        th = math.sqrt(t2)
        C = (th - math.sin(th)) / (t2 * th)
    return A, B, C


def _log_D(theta, xp=np):
    """``D = (1 - A/(2B))/θ²`` of ``V⁻¹ = I - W/2 + D W²``; the difference cancels near 0, so D by
    its Taylor series below ``_SERIES_C`` (first omitted term < 1e-18)."""
    series = theta < _SERIES_C
    th = xp.where(series, xp.ones_like(theta), theta)
    t2 = theta * theta
    A = xp.sin(th) / th
    half = xp.sin(0.5 * th) / th
    B = 2 * half * half
    return xp.where(series, 1 / 12 + t2 / 720 + t2 * t2 / 30240, (1 - A / (2 * B)) / (th * th))


def _series_matrix(w: np.ndarray, i: int, j: int) -> np.ndarray:
    """``I + c_i W + c_j W²`` with ``W = hat(w)`` and ``(c_0, c_1, c_2) = (A, B, C)`` of
    :func:`_coeffs` (Rodrigues' exp is ``I + A W + B W²``, the left Jacobian ``I + B W + C W²``)."""
    w = np.asarray(w, dtype=np.float64)
    c = _coeffs(np.einsum("...i,...i->...", w, w))
    W = hat(w)
    return np.eye(3) + c[i][..., None, None] * W + c[j][..., None, None] * (W @ W)


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` from axis-angle vectors ``(..., 3)`` (Rodrigues)."""
    return _series_matrix(w, 0, 1)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Axis-angle vectors ``(..., 3)`` of rotation matrices ``(..., 3, 3)``; stable near 0 and π.

    The formula of :func:`log6`: θ from ``atan2(|R - Rᵀ|/2, (tr R - 1)/2)`` (exact at every angle),
    the axis from the antisymmetric part; rotations within 1e-3 of π take the quaternion route
    (:func:`_so3_log_quat`), because the axis needs the symmetric part of R there. The quaternion
    route everywhere costs several times more, and the pose-graph solver takes this log of every
    edge on every cost evaluation."""
    R = np.asarray(R, dtype=np.float64)
    a = R[..., 2, 1] - R[..., 1, 2]
    b = R[..., 0, 2] - R[..., 2, 0]
    d = R[..., 1, 0] - R[..., 0, 1]
    s2 = 0.5 * np.sqrt(a * a + b * b + d * d)  # sin θ
    th = np.arctan2(s2, (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0) * 0.5)
    small = th < _SERIES_A
    k = np.where(small, 0.5 + th * th / 12.0, th / (2.0 * np.where(small, 1.0, s2)))  # θ / (2 sin θ)
    w = np.stack([a * k, b * k, d * k], -1)
    near_pi = th > math.pi - 1e-3
    if np.any(near_pi):
        w[near_pi] = _so3_log_quat(R[near_pi])
    return w


def _so3_log_quat(R: np.ndarray) -> np.ndarray:
    """:func:`so3_log` through the quaternion (stable at every angle, π included)."""
    q = R_to_quat(R)  # (x, y, z, w), w >= 0
    v = q[..., :3]
    s = np.linalg.norm(v, axis=-1)
    w = q[..., 3]
    theta = 2.0 * np.arctan2(s, w)
    small = s < 1e-12
    scale = np.where(small, 2.0 / np.where(w == 0, 1.0, w), theta / np.where(small, 1.0, s))
    return v * scale[..., None]


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Poses ``(..., 4, 4)`` from tangent vectors ``(..., 6)`` ordered ``(v, w)``, translation first."""
    xi = np.asarray(xi, dtype=np.float64)
    v, w = xi[..., :3], xi[..., 3:]
    A, B, C = _coeffs(np.einsum("...i,...i->...", w, w))
    W = hat(w)
    W2 = W @ W
    I = np.eye(3)
    R = I + A[..., None, None] * W + B[..., None, None] * W2
    V = I + B[..., None, None] * W + C[..., None, None] * W2
    return make_T(R, np.einsum("...ij,...j->...i", V, v))


def se3_log(T: np.ndarray) -> np.ndarray:
    """Tangent vectors ``(..., 6)`` ``(v, w)`` of poses ``(..., 4, 4)``; inverse of :func:`se3_exp`."""
    T = np.asarray(T, dtype=np.float64)
    w = so3_log(T[..., :3, :3])
    W = hat(w)
    D = _log_D(np.linalg.norm(w, axis=-1))
    Vinv = np.eye(3) - 0.5 * W + D[..., None, None] * (W @ W)
    v = np.einsum("...ij,...j->...i", Vinv, T[..., :3, 3])
    return np.concatenate([v, w], axis=-1)


def exp6(xi) -> np.ndarray:
    """:func:`se3_exp` of one twist ``(6,)`` in plain floats: the tracker's Gauss-Newton loop applies
    one increment per iteration, where numpy's per-call overhead on 3x3 blocks would dominate."""
    vx, vy, vz, wx, wy, wz = (float(x) for x in xi)
    th2 = wx * wx + wy * wy + wz * wz
    A, B, C = coeffs1(th2)
    # W = hat(w); W^2 = w w^T - th2 I
    xx, yy, zz, xy, xz, yz = wx * wx, wy * wy, wz * wz, wx * wy, wx * wz, wy * wz
    r00, r11, r22 = 1.0 + B * (xx - th2), 1.0 + B * (yy - th2), 1.0 + B * (zz - th2)
    r01, r10 = B * xy - A * wz, B * xy + A * wz
    r02, r20 = B * xz + A * wy, B * xz - A * wy
    r12, r21 = B * yz - A * wx, B * yz + A * wx
    v00, v11, v22 = 1.0 + C * (xx - th2), 1.0 + C * (yy - th2), 1.0 + C * (zz - th2)
    v01, v10 = C * xy - B * wz, C * xy + B * wz
    v02, v20 = C * xz + B * wy, C * xz - B * wy
    v12, v21 = C * yz - B * wx, C * yz + B * wx
    return np.array([
        [r00, r01, r02, v00 * vx + v01 * vy + v02 * vz],
        [r10, r11, r12, v10 * vx + v11 * vy + v12 * vz],
        [r20, r21, r22, v20 * vx + v21 * vy + v22 * vz],
        [0.0, 0.0, 0.0, 1.0],
    ])


def log6(T: np.ndarray) -> np.ndarray:
    """:func:`se3_log` of one pose ``(4, 4)`` in plain floats (the tracker's velocity, per frame).

    θ comes from ``atan2(|R - Rᵀ|/2, (tr R - 1)/2)``, exact at every angle; rotations within 1e-3
    of π go to :func:`se3_log`, because the axis needs the symmetric part of R there.
    """
    R = T[:3, :3]
    a = float(R[2, 1] - R[1, 2])
    b = float(R[0, 2] - R[2, 0])
    d = float(R[1, 0] - R[0, 1])
    s2 = 0.5 * math.sqrt(a * a + b * b + d * d)  # sin θ
    th = math.atan2(s2, (float(R[0, 0] + R[1, 1] + R[2, 2]) - 1.0) * 0.5)
    if th > math.pi - 1e-3:
        return se3_log(np.asarray(T, dtype=np.float64))
    k = 0.5 + th * th / 12.0 if th < _SERIES_A else th / (2.0 * s2)  # θ / (2 sin θ)
    wx, wy, wz = k * a, k * b, k * d
    th2 = th * th
    if th < _SERIES_C:
        D = 1 / 12 + th2 / 720 + th2 * th2 / 30240
    else:
        half = math.sin(0.5 * th) / th
        D = (1.0 - (math.sin(th) / th) / (4 * half * half)) / th2
    tx, ty, tz = float(T[0, 3]), float(T[1, 3]), float(T[2, 3])
    # W t = w x t; W^2 t = w (w . t) - th2 t
    cx, cy, cz = wy * tz - wz * ty, wz * tx - wx * tz, wx * ty - wy * tx
    wt = wx * tx + wy * ty + wz * tz
    return np.array([
        tx - 0.5 * cx + D * (wx * wt - th2 * tx),
        ty - 0.5 * cy + D * (wy * wt - th2 * ty),
        tz - 0.5 * cz + D * (wz * wt - th2 * tz),
        wx, wy, wz,
    ])


def se3_exp_torch(xi):
    """:func:`se3_exp` in torch, differentiable (autograd through residuals): poses ``(B, 4, 4)``
    of twists ``(B, 6)``, in ``xi``'s dtype and device, with the coefficients of the numpy map."""
    import torch  # heavy: only the torch callers (slam/photometric.py, which checks shapes) pay for it

    v, w = xi[:, :3], xi[:, 3:]
    A, B, C = _coeffs((w * w).sum(-1), torch)
    z = torch.zeros_like(w[:, 0])
    W = torch.stack([
        torch.stack([z, -w[:, 2], w[:, 1]], -1),
        torch.stack([w[:, 2], z, -w[:, 0]], -1),
        torch.stack([-w[:, 1], w[:, 0], z], -1),
    ], -2)
    W2 = W @ W
    I = torch.eye(3, dtype=xi.dtype, device=xi.device)
    R = I + A[:, None, None] * W + B[:, None, None] * W2
    V = I + B[:, None, None] * W + C[:, None, None] * W2
    top = torch.cat([R, (V @ v[:, :, None])], -1)
    bottom = torch.zeros_like(top[:, :1]) + torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=xi.dtype, device=xi.device)
    return torch.cat([top, bottom], -2)


def so3_left_jacobian(w: np.ndarray) -> np.ndarray:
    """Left Jacobians ``(..., 3, 3)`` of SO(3) at rotation vectors ``(..., 3)``: ``I + B W + C W²``."""
    return _series_matrix(w, 1, 2)


def adjoint(T: np.ndarray) -> np.ndarray:
    """``(6, 6)`` adjoint of a pose for translation-first twists: ``T exp(ξ) T⁻¹ = exp(Ad_T ξ)``."""
    R, t = T[:3, :3], T[:3, 3]
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[:3, 3:] = hat(t) @ R
    Ad[3:, 3:] = R
    return Ad


def pose_delta(T: np.ndarray) -> tuple[float, float]:
    """``(translation_m, rotation_deg)`` of a relative pose ``(4, 4)``."""
    R = T[:3, :3]
    a, b, d = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]
    th = math.atan2(0.5 * math.sqrt(a * a + b * b + d * d), (float(R[0, 0] + R[1, 1] + R[2, 2]) - 1.0) * 0.5)
    return float(np.linalg.norm(T[:3, 3])), math.degrees(th)


def quat_to_R(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` from Hamilton quaternions ``(..., 4)`` ``(x, y, z, w)``.

    The quaternion is normalised first; callers validate the norm when it comes from a file.
    """
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def R_to_quat(R: np.ndarray) -> np.ndarray:
    """Hamilton quaternions ``(..., 4)`` ``(x, y, z, w)`` with ``w >= 0`` of rotations ``(..., 3, 3)``.

    Uses the numerically stable branch (largest diagonal element) for every input.
    """
    R = np.asarray(R, dtype=np.float64)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    # candidates: 4w², 4x², 4y², 4z²
    cand = np.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    k = np.argmax(cand, axis=-1)
    s = np.sqrt(np.maximum(np.take_along_axis(cand, k[..., None], -1)[..., 0], 1e-300)) * 2  # 4*comp
    r21_12 = R[..., 2, 1] - R[..., 1, 2]
    r02_20 = R[..., 0, 2] - R[..., 2, 0]
    r10_01 = R[..., 1, 0] - R[..., 0, 1]
    r01_10 = R[..., 0, 1] + R[..., 1, 0]
    r02p20 = R[..., 0, 2] + R[..., 2, 0]
    r12_21 = R[..., 1, 2] + R[..., 2, 1]
    q = np.empty(R.shape[:-2] + (4,))
    # branch w
    qw = np.stack([r21_12 / s, r02_20 / s, r10_01 / s, s / 4], -1)
    qx = np.stack([s / 4, r01_10 / s, r02p20 / s, r21_12 / s], -1)
    qy = np.stack([r01_10 / s, s / 4, r12_21 / s, r02_20 / s], -1)
    qz = np.stack([r02p20 / s, r12_21 / s, s / 4, r10_01 / s], -1)
    q = np.choose(k[..., None], [qw, qx, qy, qz])
    q = q * np.where(q[..., 3:4] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation closest to ``M`` ``(..., 3, 3)`` in Frobenius norm (SVD, det = +1)."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=np.float64))
    R = U @ Vt
    flip = np.linalg.det(R) < 0
    if np.any(flip):  # a reflection: turn the axis of the smallest singular value
        R = np.where(flip[..., None, None], (U * np.array([1.0, 1.0, -1.0])) @ Vt, R)
    return R


def orthonormalise(T: np.ndarray) -> np.ndarray:
    """A copy of the pose ``(..., 4, 4)`` with its rotation block replaced by the nearest rotation.

    Chained products of poses (the tracker's motion prior multiplies three per frame, the pose
    graph accumulates increments) lose orthonormality at a rate that compounds.
    """
    out = np.array(T, dtype=np.float64)
    out[..., :3, :3] = nearest_rotation(out[..., :3, :3])
    out[..., 3, :] = (0.0, 0.0, 0.0, 1.0)
    return out


#: rotation blocks this close (Frobenius) to a rotation are kept bit for bit: float32 factory
#: calibrations (librealsense: 1e-7 to 1e-6 away) must reach rs.align-exact code unchanged.
KEEP_EXACT_TOL = 1e-5


def as_rigid(T, what: str = "pose", tol: float = 1e-2) -> np.ndarray:
    """Validate a ``(4, 4)`` rigid transform and return it as float64, re-orthonormalised if needed.

    Raises :class:`NonRigidError` naming ``what`` when the shape is wrong, a value is not finite,
    the last row is not ``[0, 0, 0, 1]``, or the rotation block is farther than ``tol`` (Frobenius)
    from a rotation. Printed rotations pass and are replaced by the nearest rotation (the seed
    paper's RGB|left matrix is 3.4e-3 away); a scaled, sheared or reflected matrix fails. A rotation
    block within :data:`KEEP_EXACT_TOL` of a rotation (machine or float32 precision) is returned
    unchanged, so that exact values such as librealsense's factory extrinsics survive.
    """
    try:
        T = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError):
        raise NonRigidError(f"{what}: not a numeric 4x4 matrix") from None
    if T.shape != (4, 4):
        raise NonRigidError(f"{what}: expected a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise NonRigidError(f"{what}: contains NaN or infinite values")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise NonRigidError(f"{what}: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    if np.linalg.det(T[:3, :3]) <= 0:
        raise NonRigidError(f"{what}: rotation block has a non-positive determinant (a reflection or degenerate)")
    R = nearest_rotation(T[:3, :3])
    err = float(np.linalg.norm(R - T[:3, :3]))
    if err > tol:
        raise NonRigidError(
            f"{what}: rotation block is not a rotation (distance {err:.3g} from the nearest one)"
        )
    if err <= KEEP_EXACT_TOL:
        return make_T(T[:3, :3], T[:3, 3])
    return make_T(R, T[:3, 3])


def as_rigid_many(Ts, what_of: Callable[[int], str], tol: float = 1e-2) -> np.ndarray:
    """:func:`as_rigid` of ``N`` poses at once (one batched SVD): ``(N, 4, 4)``, bit for bit what
    :func:`as_rigid` returns for each. When one of them would be refused, :func:`as_rigid` runs
    pose by pose, so that the error is its own and names the pose (``what_of(i)``)."""
    try:
        T = np.array(Ts, dtype=np.float64)
    except (TypeError, ValueError):
        T = None
    ok = T is not None and T.ndim == 3 and T.shape[1:] == (4, 4)
    if ok and len(T):
        ok = bool(np.isfinite(T).all()) and np.abs(T[:, 3] - (0.0, 0.0, 0.0, 1.0)).max() <= 1e-9 \
            and bool((np.linalg.det(T[:, :3, :3]) > 0).all())
    if ok and len(T):
        R = nearest_rotation(T[:, :3, :3])
        err = np.linalg.norm(R - T[:, :3, :3], axis=(1, 2))
        ok = bool((err <= tol).all())
    if not ok:
        return np.array([as_rigid(t, what_of(i), tol) for i, t in enumerate(Ts)]).reshape(-1, 4, 4)
    if len(T):
        moved = err > KEEP_EXACT_TOL  # the others are kept exactly, as as_rigid keeps them
        T[moved, :3, :3] = R[moved]
        T[:, 3] = (0.0, 0.0, 0.0, 1.0)
    return T


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angles in degrees of ``(..., 3, 3)`` rotations (robust near 0 and 180°)."""
    return np.degrees(np.linalg.norm(so3_log(R), axis=-1))

"""Rigid-body geometry in float64 numpy: poses, rotations, quaternions, SE(3) exp/log.

Conventions (see CONVENTIONS.md): a pose ``T_a_b`` is a ``(4, 4)`` float64 array mapping points in
frame b to frame a; quaternions are Hamilton ``(qx, qy, qz, qw)``; SE(3) tangent vectors are
``(vx, vy, vz, wx, wy, wz)``, translation first. Functions accept a leading batch dimension where
their docstring shows ``(..., )`` shapes.
"""

from __future__ import annotations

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
    "quat_to_R",
    "R_to_quat",
    "nearest_rotation",
    "as_rigid",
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
    """Skew-symmetric matrices ``(..., 3, 3)`` of vectors ``(..., 3)``: ``hat(w) @ x == cross(w, x)``."""
    w = np.asarray(w, dtype=np.float64)
    z = np.zeros(w.shape[:-1])
    return np.stack(
        [
            np.stack([z, -w[..., 2], w[..., 1]], -1),
            np.stack([w[..., 2], z, -w[..., 0]], -1),
            np.stack([-w[..., 1], w[..., 0], z], -1),
        ],
        -2,
    )


def _exp_coeffs(theta: np.ndarray):
    """A = sin θ/θ, B = (1-cos θ)/θ², C = (θ - sin θ)/θ³, without cancellation near 0.

    B as 2 sin²(θ/2)/θ² (1 - cos θ loses ~|log10 θ²| digits); C by its Taylor series below 1e-2
    (θ - sin θ cancels; the first omitted term there is below 1e-17); A's series below 1e-4.
    """
    small = theta < 1e-4
    th = np.where(small, 1.0, theta)
    A = np.where(small, 1 - theta**2 / 6, np.sin(th) / th)
    half = np.sin(0.5 * th) / th
    B = np.where(small, 0.5 - theta**2 / 24, 2 * half * half)
    series = theta < 1e-2
    tc = np.where(series, 1.0, theta)
    t2 = theta * theta
    C = np.where(series, 1 / 6 - t2 / 120 + t2 * t2 / 5040, (tc - np.sin(tc)) / (tc * tc * tc))
    return A, B, C


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` from axis-angle vectors ``(..., 3)`` (Rodrigues)."""
    w = np.asarray(w, dtype=np.float64)
    theta = np.linalg.norm(w, axis=-1)
    A, B, _ = _exp_coeffs(theta)
    W = hat(w)
    return np.eye(3) + A[..., None, None] * W + B[..., None, None] * (W @ W)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Axis-angle vectors ``(..., 3)`` of rotation matrices ``(..., 3, 3)``; stable near 0 and π."""
    R = np.asarray(R, dtype=np.float64)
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
    theta = np.linalg.norm(w, axis=-1)
    A, B, C = _exp_coeffs(theta)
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
    theta = np.linalg.norm(w, axis=-1)
    W = hat(w)
    # V^-1 = I - W/2 + D W², D = (1/θ²)(1 - A/(2B)); 1 - A/(2B) cancels near 0, so D by its Taylor
    # series below 1e-2 (the first omitted term there is below 1e-18)
    series = theta < 1e-2
    th = np.where(series, 1.0, theta)
    t2 = theta * theta
    A = np.sin(th) / th
    half = np.sin(0.5 * th) / th
    B = 2 * half * half
    D = np.where(series, 1 / 12 + t2 / 720 + t2 * t2 / 30240, (1 - A / (2 * B)) / (th * th))
    Vinv = np.eye(3) - 0.5 * W + D[..., None, None] * (W @ W)
    v = np.einsum("...ij,...j->...i", Vinv, T[..., :3, 3])
    return np.concatenate([v, w], axis=-1)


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
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.ones(U.shape[:-1])
    D[..., -1] = d
    return (U * D[..., None, :]) @ Vt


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


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angles in degrees of ``(..., 3, 3)`` rotations (robust near 0 and 180°)."""
    return np.degrees(np.linalg.norm(so3_log(R), axis=-1))

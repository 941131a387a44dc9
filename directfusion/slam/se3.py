"""Small SE(3) helpers for the tracker's inner loop (one 6-vector at a time, float64).

``directfusion.geometry.se3_exp`` handles batches and costs about 40 us per call; kornia's
``Se3.exp`` (used where autograd is needed, :func:`directfusion.slam.photometric.se3_exp`) about
1.4 ms. The Gauss-Newton loop applies one increment per iteration, so it uses :func:`exp6`
(about 5 us), which agrees with both to 1e-15 (tests/slam/test_se3.py).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["exp6", "log6", "adjoint", "pose_delta", "orthonormalise"]


def exp6(xi) -> np.ndarray:
    """``(4, 4)`` float64 pose ``exp(xi)`` of a twist ``xi = (vx, vy, vz, wx, wy, wz)``."""
    vx, vy, vz, wx, wy, wz = (float(x) for x in xi)
    th2 = wx * wx + wy * wy + wz * wz
    if th2 < 1e-12:
        A, B, C = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0, 1.0 / 6.0 - th2 / 120.0
    else:
        th = math.sqrt(th2)
        s, c = math.sin(th), math.cos(th)
        A, B, C = s / th, (1.0 - c) / th2, (th - s) / (th2 * th)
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
    """``(6,)`` float64 twist ``(v, w)`` of a pose ``(4, 4)``: the inverse of :func:`exp6`.

    About 10 us (``directfusion.geometry.se3_log``, batched through quaternions, about 300 us);
    rotations within 1e-3 rad of pi go to the latter (the axis needs the symmetric part there).
    """
    R = T[:3, :3]
    c = (R[0, 0] + R[1, 1] + R[2, 2] - 1.0) * 0.5
    c = min(1.0, max(-1.0, c))
    th = math.acos(c)
    if th > math.pi - 1e-3:
        from directfusion.geometry import se3_log

        return se3_log(np.asarray(T, dtype=np.float64))
    a = R[2, 1] - R[1, 2]
    b = R[0, 2] - R[2, 0]
    d = R[1, 0] - R[0, 1]
    if th < 1e-6:
        k = 0.5 + th * th / 12.0
    else:
        k = th / (2.0 * math.sin(th))
    wx, wy, wz = k * a, k * b, k * d
    th2 = wx * wx + wy * wy + wz * wz
    # V^-1 = I - W / 2 + D W^2, D = (1 - A / (2 B)) / th^2 (A = sin th / th, B = (1 - cos th) / th^2)
    if th2 < 1e-8:
        D = 1.0 / 12.0 + th2 / 720.0
    else:
        A = math.sin(th) / th
        B = (1.0 - math.cos(th)) / th2
        D = (1.0 - A / (2.0 * B)) / th2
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


def adjoint(T: np.ndarray) -> np.ndarray:
    """``(6, 6)`` adjoint of a pose for translation-first twists: ``T exp(xi) T^-1 = exp(Ad_T xi)``."""
    R, t = T[:3, :3], T[:3, 3]
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[:3, 3:] = tx @ R
    Ad[3:, 3:] = R
    return Ad


def pose_delta(T: np.ndarray) -> tuple[float, float]:
    """``(translation_m, rotation_deg)`` of a relative pose."""
    c = (np.trace(T[:3, :3]) - 1.0) * 0.5
    return float(np.linalg.norm(T[:3, 3])), math.degrees(math.acos(max(-1.0, min(1.0, c))))


def orthonormalise(T: np.ndarray) -> np.ndarray:
    """A copy of the pose with its rotation block replaced by the nearest rotation (SVD).

    Chained products of poses (the motion prior multiplies three per frame) lose orthonormality
    at a rate that compounds; every pose the tracker keeps goes through this.
    """
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    out = np.array(T, dtype=np.float64)
    out[:3, :3] = R
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out

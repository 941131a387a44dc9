"""Robust averages of rigid transforms (extrinsics estimated from many paired views).

* :func:`rotation_median`: the geodesic L1 median on SO(3) (Weiszfeld iterations in the tangent
  space, Hartley et al. 2011), started from the chordal mean;
* :func:`geometric_median`: the L1 median of points (Weiszfeld);
* :func:`robust_mean_pose`: both, plus every input's deviation from the result.
"""

from __future__ import annotations

import numpy as np

from directfusion.geometry import make_T, nearest_rotation, so3_exp, so3_log

__all__ = ["rotation_median", "geometric_median", "robust_mean_pose"]


def rotation_median(R: np.ndarray, iterations: int = 50, tol: float = 1e-12) -> np.ndarray:
    """Geodesic L1 median ``(3, 3)`` of rotations ``(K, 3, 3)``."""
    R = np.asarray(R, dtype=np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or len(R) == 0:
        raise ValueError(f"rotation_median: expected (K, 3, 3), got {R.shape}")
    M = nearest_rotation(R.sum(axis=0))
    for _ in range(iterations):
        v = so3_log(R @ M.T)  # (K, 3), left residuals
        d = np.linalg.norm(v, axis=1)
        w = 1.0 / np.maximum(d, 1e-9)
        step = (v * w[:, None]).sum(0) / w.sum()
        M = so3_exp(step) @ M
        if np.linalg.norm(step) < tol:
            break
    return M


def geometric_median(x: np.ndarray, iterations: int = 100, tol: float = 1e-12) -> np.ndarray:
    """L1 (geometric) median ``(D,)`` of points ``(K, D)``."""
    x = np.asarray(x, dtype=np.float64)
    m = np.median(x, axis=0)
    for _ in range(iterations):
        d = np.linalg.norm(x - m, axis=1)
        w = 1.0 / np.maximum(d, 1e-12)
        new = (x * w[:, None]).sum(0) / w.sum()
        if np.linalg.norm(new - m) < tol:
            m = new
            break
        m = new
    return m


def robust_mean_pose(T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robust mean ``(4, 4)`` of poses ``(K, 4, 4)`` and each pose's rotation (deg) and translation deviation."""
    T = np.asarray(T, dtype=np.float64)
    R = rotation_median(T[:, :3, :3])
    t = geometric_median(T[:, :3, 3])
    ang = np.degrees(np.linalg.norm(so3_log(T[:, :3, :3] @ R.T), axis=1))
    dist = np.linalg.norm(T[:, :3, 3] - t, axis=1)
    return make_T(R, t), ang, dist

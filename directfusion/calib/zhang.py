"""Closed-form initialisation (Zhang 2000): homographies, K from them, board poses from K and H.

All functions are batch-first over views and float64:

* :func:`homographies` ``(V, N, 2) board xy, (V, N, 2) pixels -> (V, 3, 3)`` by the normalised DLT;
* :func:`intrinsics_from_homographies` ``(V, 3, 3) -> K (3, 3)`` with zero skew (Zhang's
  ``B = K^-T K^-1`` linear system); with fewer than 3 views, or when that system is degenerate, the
  principal point is fixed at the image centre and only the focal lengths are solved for (the
  initialisation OpenCV uses);
* :func:`poses_from_homographies` ``K, (V, 3, 3) -> (V, 4, 4)`` ``T_cam_board``.
"""

from __future__ import annotations

import logging

import numpy as np

from directfusion.geometry import make_T, nearest_rotation

log = logging.getLogger(__name__)

__all__ = ["homographies", "intrinsics_from_homographies", "poses_from_homographies"]


def _normaliser(pts: np.ndarray) -> np.ndarray:
    """Similarity transforms ``(V, 3, 3)`` moving points ``(V, N, 2)`` to zero mean, mean distance √2."""
    mean = pts.mean(axis=1)
    d = np.linalg.norm(pts - mean[:, None], axis=-1).mean(axis=1)
    s = np.sqrt(2) / np.maximum(d, 1e-12)
    T = np.zeros((pts.shape[0], 3, 3))
    T[:, 0, 0] = s
    T[:, 1, 1] = s
    T[:, 0, 2] = -s * mean[:, 0]
    T[:, 1, 2] = -s * mean[:, 1]
    T[:, 2, 2] = 1
    return T


def homographies(board_xy: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Homographies ``H`` ``(V, 3, 3)`` with ``pixels ~ H [X, Y, 1]`` for ``(V, N, 2)`` inputs (N >= 4).

    Normalised DLT (Hartley): both point sets are conditioned, the 2N x 9 system is solved by SVD,
    and ``H`` is scaled so that ``H[2, 2] = 1``.
    """
    A_pts = np.asarray(board_xy, dtype=np.float64)
    B_pts = np.asarray(pixels, dtype=np.float64)
    if A_pts.ndim != 3 or A_pts.shape != B_pts.shape or A_pts.shape[-1] != 2 or A_pts.shape[1] < 4:
        raise ValueError(f"homographies: expected two (V, N>=4, 2) arrays, got {A_pts.shape} and {B_pts.shape}")
    Ta, Tb = _normaliser(A_pts), _normaliser(B_pts)
    a = np.einsum("vij,vnj->vni", Ta[:, :2, :2], A_pts) + Ta[:, None, :2, 2]
    b = np.einsum("vij,vnj->vni", Tb[:, :2, :2], B_pts) + Tb[:, None, :2, 2]
    V, N, _ = a.shape
    X, Y = a[..., 0], a[..., 1]
    u, v = b[..., 0], b[..., 1]
    z, o = np.zeros_like(X), np.ones_like(X)
    r1 = np.stack([X, Y, o, z, z, z, -u * X, -u * Y, -u], axis=-1)
    r2 = np.stack([z, z, z, X, Y, o, -v * X, -v * Y, -v], axis=-1)
    M = np.concatenate([r1, r2], axis=1)  # (V, 2N, 9)
    _, _, Vt = np.linalg.svd(M, full_matrices=False)
    Hn = Vt[:, -1].reshape(V, 3, 3)
    H = np.linalg.inv(Tb) @ Hn @ Ta
    return H / H[:, 2:3, 2:3]


def _v(H: np.ndarray, i: int, j: int) -> np.ndarray:
    """Zhang's v_ij rows ``(V, 6)`` over (B11, B12, B22, B13, B23, B33)."""
    hi, hj = H[:, :, i], H[:, :, j]
    return np.stack(
        [
            hi[:, 0] * hj[:, 0],
            hi[:, 0] * hj[:, 1] + hi[:, 1] * hj[:, 0],
            hi[:, 1] * hj[:, 1],
            hi[:, 2] * hj[:, 0] + hi[:, 0] * hj[:, 2],
            hi[:, 2] * hj[:, 1] + hi[:, 1] * hj[:, 2],
            hi[:, 2] * hj[:, 2],
        ],
        axis=-1,
    )


def _zhang_zero_skew(Hn: np.ndarray) -> np.ndarray | None:
    """K of conditioned homographies, zero skew; None when degenerate."""
    V = np.concatenate([_v(Hn, 0, 1), _v(Hn, 0, 0) - _v(Hn, 1, 1)], axis=0)
    V = V[:, [0, 2, 3, 4, 5]]  # B12 = 0
    _, s, Vt = np.linalg.svd(V)
    if s[-2] < 1e-9 * s[0]:  # the null space is not one-dimensional
        return None
    B11, B22, B13, B23, B33 = Vt[-1]
    if B11 < 0:
        B11, B22, B13, B23, B33 = -B11, -B22, -B13, -B23, -B33
    if B11 <= 0 or B22 <= 0:
        return None
    cx, cy = -B13 / B11, -B23 / B22
    lam = B33 - B13 * B13 / B11 - B23 * B23 / B22
    if lam <= 0:
        return None
    fx, fy = np.sqrt(lam / B11), np.sqrt(lam / B22)
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def _focal_with_centre(Hc: np.ndarray) -> np.ndarray | None:
    """K with principal point at the origin of the (centred) pixel frame; only fx, fy solved for."""
    h1, h2 = Hc[:, :, 0], Hc[:, :, 1]
    # h1' B h2 = 0 and h1' B h1 = h2' B h2 with B = diag(a, b, 1): linear in (a, b)
    A = np.concatenate(
        [np.stack([h1[:, 0] * h2[:, 0], h1[:, 1] * h2[:, 1]], -1),
         np.stack([h1[:, 0] ** 2 - h2[:, 0] ** 2, h1[:, 1] ** 2 - h2[:, 1] ** 2], -1)]
    )
    rhs = -np.concatenate([h1[:, 2] * h2[:, 2], h1[:, 2] ** 2 - h2[:, 2] ** 2])
    sol, *_ = np.linalg.lstsq(A, rhs, rcond=None)
    a, b = sol
    if a > 0 and b > 0:
        fx, fy = 1 / np.sqrt(a), 1 / np.sqrt(b)
    elif a > 0 or b > 0:  # one usable: assume square pixels
        fx = fy = 1 / np.sqrt(a if a > 0 else b)
    else:
        return None
    return np.array([[fx, 0, 0], [0, fy, 0], [0, 0, 1.0]])


def intrinsics_from_homographies(H: np.ndarray, image_size: tuple[int, int]) -> tuple[np.ndarray, str]:
    """Initial ``K`` ``(3, 3)`` (zero skew) from board-to-image homographies ``(V, 3, 3)``.

    Returns ``(K, method)`` where method is ``"zhang"``, ``"centred"`` (principal point at the image
    centre) or ``"guess"`` (fx = fy = image width, when both fail).
    """
    H = np.asarray(H, dtype=np.float64)
    w, h = image_size
    c0 = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    s = 1.0 / max(w, h)
    N = np.array([[s, 0, -s * c0[0]], [0, s, -s * c0[1]], [0, 0, 1.0]])
    Hn = N @ H
    Hn = Hn / np.linalg.norm(Hn[:, :, :2], axis=(1, 2))[:, None, None]
    Ninv = np.linalg.inv(N)
    if H.shape[0] >= 3:
        Kn = _zhang_zero_skew(Hn)
        if Kn is not None:
            K = Ninv @ Kn
            ok = (0.05 * w < K[0, 2] < 0.95 * w and 0.05 * h < K[1, 2] < 0.95 * h and 0.5 < K[0, 0] / K[1, 1] < 2.0
                  and 0.1 * w < K[0, 0] < 20 * w)
            if ok:
                return K, "zhang"
            log.debug("Zhang's K %s rejected (implausible); fixing the principal point at the centre", K.tolist())
    Kn = _focal_with_centre(Hn)
    if Kn is not None:
        K = Ninv @ Kn
        if 0.1 * w < K[0, 0] < 20 * w and 0.1 * w < K[1, 1] < 20 * w:
            return K, "centred"
    return np.array([[float(w), 0, c0[0]], [0, float(w), c0[1]], [0, 0, 1.0]]), "guess"


def poses_from_homographies(K: np.ndarray, H: np.ndarray) -> np.ndarray:
    """Board poses ``T_cam_board`` ``(V, 4, 4)`` from ``K`` and homographies ``(V, 3, 3)``.

    ``[r1 r2 t] = λ K^-1 H`` with ``λ = 1 / |K^-1 h1|`` (sign chosen for a board in front of the
    camera), ``r3 = r1 x r2``, then the nearest rotation.
    """
    M = np.linalg.inv(K)[None] @ np.asarray(H, dtype=np.float64)
    lam = 2.0 / (np.linalg.norm(M[:, :, 0], axis=1) + np.linalg.norm(M[:, :, 1], axis=1))
    lam = np.where(M[:, 2, 2] < 0, -lam, lam)
    M = M * lam[:, None, None]
    r1, r2, t = M[:, :, 0], M[:, :, 1], M[:, :, 2]
    R = nearest_rotation(np.stack([r1, r2, np.cross(r1, r2)], axis=-1))
    return make_T(R, t)

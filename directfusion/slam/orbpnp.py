"""Relative-pose constraints between two keyframes from ORB features and PnP.

:func:`pnp_constraint` matches the ORB descriptors of a keyframe ``cur`` to the 3-D keypoints of a
keyframe ``ref`` (3-D from ``ref``'s depth), estimates ``T_cur_ref`` by EPnP RANSAC, refines it by
Levenberg-Marquardt on the inliers and returns it with its information matrix: the Gauss-Newton
approximation ``Σ Jᵢᵀ Jᵢ / σ²`` of the inliers' reprojection errors, ``σ²`` their residual variance
(at least ``min_sigma_px``²), expressed for the pose-graph edge ``ref -> cur`` (``T_ref_cur``,
right perturbation ``T_ref_cur ← T_ref_cur exp(δ)``, translation first; CONVENTIONS.md).

For a point ``X`` of ``ref`` seen in ``cur`` at ``Y = T_cur_ref X``, the perturbation gives
``Y(δ) = exp(-δ) Y ≈ Y - v + Y × ω``, so ``∂Y/∂v = -I`` and ``∂Y/∂ω = [Y]ₓ``; the pixel's Jacobian is
``∂π/∂Y ∂Y/∂δ`` with ``∂π/∂Y = [[fx/z, 0, -fx x/z²], [0, fy/z, -fy y/z²]]``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from directfusion.camera import Intrinsics
from directfusion.errors import TrackingError
from directfusion.geometry import hat, inv_T, make_T
from directfusion.slam.relocalise import OrbFeatures

log = logging.getLogger(__name__)

__all__ = ["PnPConstraint", "pnp_constraint", "guided_matches", "reprojection_information", "unroll_features"]


@dataclass
class PnPConstraint:
    """``T_ref_cur`` ``(4, 4)``, its ``(6, 6)`` information, the inlier count, matches and RMS reprojection error (px)."""

    T_ref_cur: np.ndarray
    information: np.ndarray
    inliers: int
    matches: int
    rms_px: float


def reprojection_information(Y: np.ndarray, intrinsics: Intrinsics, sigma_px: float) -> np.ndarray:
    """``(6, 6)`` information ``Σ JᵀJ / σ²`` of points ``Y`` ``(N, 3)`` (in ``cur``) for the edge ``ref -> cur``
    (module docstring)."""
    Y = np.asarray(Y, np.float64)
    if Y.ndim != 2 or Y.shape[1] != 3:
        raise TrackingError(f"reprojection_information: expected (N, 3) points, got shape {Y.shape}")
    x, y, z = Y[:, 0], Y[:, 1], Y[:, 2]
    iz = 1.0 / z
    P = np.zeros((len(Y), 2, 3))
    P[:, 0, 0] = intrinsics.fx * iz
    P[:, 0, 2] = -intrinsics.fx * x * iz * iz
    P[:, 1, 1] = intrinsics.fy * iz
    P[:, 1, 2] = -intrinsics.fy * y * iz * iz
    dY = np.concatenate([np.broadcast_to(-np.eye(3), (len(Y), 3, 3)), hat(Y)], axis=2)  # (N, 3, 6)
    J = P @ dY
    return np.einsum("nab,nac->bc", J, J) / float(sigma_px) ** 2


def unroll_features(features: OrbFeatures, angular_velocity: np.ndarray, readout_s: float, intrinsics: Intrinsics,
                    height: int) -> OrbFeatures:
    """Features of a rolling-shutter image moved to the camera at its centre row's time.

    Row ``v`` of an image read out top to bottom in ``readout_s`` is taken ``Δt = (v - cy) / height
    · readout_s`` after the centre row; a camera turning at ``angular_velocity`` ``ω`` (rad/s, body
    frame) has turned by ``R = exp(Δt ω)`` by then. Each keypoint's ray and 3-D point are rotated by
    its ``R`` (the translation during a readout is neglected): keypoints ``(M, 2)`` and points
    ``(M, 3)`` become those of a global-shutter camera at the centre row's pose. Depth measured by
    a rolling-shutter sensor registered to the same rows is corrected the same way.
    """
    w = np.asarray(angular_velocity, np.float64).reshape(3)
    if readout_s == 0 or not len(features.keypoints) or not np.all(np.isfinite(w)):
        return features
    from scipy.spatial.transform import Rotation

    uv = features.keypoints.astype(np.float64)
    dt = (uv[:, 1] - intrinsics.cy) / float(height) * float(readout_s)
    R = Rotation.from_rotvec(dt[:, None] * w[None, :]).as_matrix()
    ray = np.stack([(uv[:, 0] - intrinsics.cx) / intrinsics.fx, (uv[:, 1] - intrinsics.cy) / intrinsics.fy,
                    np.ones(len(uv))], axis=1)
    r = np.einsum("nab,nb->na", R, ray)
    kp = np.stack([r[:, 0] / r[:, 2] * intrinsics.fx + intrinsics.cx, r[:, 1] / r[:, 2] * intrinsics.fy + intrinsics.cy], 1)
    pts = np.einsum("nab,nb->na", R, features.points)
    return OrbFeatures(kp.astype(np.float32), features.descriptors, pts)


def guided_matches(ref: OrbFeatures, cur: OrbFeatures, T_cur_ref: np.ndarray, intrinsics: Intrinsics,
                   radius_px: float = 20.0, max_distance: int = 64, ratio: float = 0.9, candidates: int = 8) -> np.ndarray:
    """``(K, 2)`` pairs ``(i_ref, j_cur)``: each ``ref`` keypoint with a 3-D point, projected into ``cur``
    by the guess ``T_cur_ref``, matched to the ``cur`` keypoint within ``radius_px`` of lowest Hamming
    distance (at most ``max_distance``, below ``ratio`` times the second lowest); one ``ref`` point per
    ``cur`` keypoint (the closest in descriptor space wins)."""
    from scipy.spatial import cKDTree

    has3d = np.flatnonzero(np.isfinite(ref.points[:, 2]))
    if not len(has3d) or len(cur.keypoints) < 2:
        return np.zeros((0, 2), np.int64)
    Y = ref.points[has3d] @ T_cur_ref[:3, :3].T + T_cur_ref[:3, 3]
    front = Y[:, 2] > 0.05
    has3d, Y = has3d[front], Y[front]
    uv = Y[:, :2] / Y[:, 2:3] * [intrinsics.fx, intrinsics.fy] + [intrinsics.cx, intrinsics.cy]
    tree = cur.__dict__.get("_kdtree")  # built once per feature set (a keyframe is matched to several)
    if tree is None:
        tree = cur.__dict__["_kdtree"] = cKDTree(cur.keypoints.astype(np.float64))
    k = min(candidates, len(cur.keypoints))
    dist, nb = tree.query(uv, k=k, distance_upper_bound=radius_px)
    dist, nb = dist.reshape(len(uv), k), nb.reshape(len(uv), k)
    hit = np.isfinite(dist)
    if not hit.any():
        return np.zeros((0, 2), np.int64)
    qi = np.nonzero(hit)[0]
    cj = nb[hit]
    a = np.ascontiguousarray(ref.descriptors).view(np.uint64)  # (M, 4): 256 bits
    b = np.ascontiguousarray(cur.descriptors).view(np.uint64)
    d = np.bitwise_count(a[has3d[qi]] ^ b[cj]).sum(1, dtype=np.int64)
    # best and second best per ref point
    order = np.argsort(qi * 512 + d, kind="stable")  # by ref point, then distance (d <= 256)
    qi, cj, d = qi[order], cj[order], d[order]
    first = np.flatnonzero(np.r_[True, qi[1:] != qi[:-1]])
    second_d = np.full(len(first), 256)
    has2 = np.r_[first[1:], len(qi)] - first > 1
    second_d[has2] = d[first[has2] + 1]
    keep = (d[first] <= max_distance) & (d[first] < ratio * second_d)
    q, j, dd = qi[first[keep]], cj[first[keep]], d[first[keep]]
    if not len(q):
        return np.zeros((0, 2), np.int64)
    # one ref point per cur keypoint
    o = np.argsort(j * 512 + dd, kind="stable")
    q, j = q[o], j[o]
    uniq = np.r_[True, j[1:] != j[:-1]]
    return np.stack([has3d[q[uniq]], j[uniq]], axis=1)


def _project(X: np.ndarray, T: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    Y = X @ T[:3, :3].T + T[:3, 3]
    uv = np.full((len(X), 2), np.inf)
    ok = Y[:, 2] > 1e-3
    uv[ok] = Y[ok, :2] / Y[ok, 2:3] * [intrinsics.fx, intrinsics.fy] + [intrinsics.cx, intrinsics.cy]
    return Y, uv


def pnp_constraint(ref: OrbFeatures, cur: OrbFeatures, intrinsics: Intrinsics, T_cur_ref_guess: np.ndarray,
                   radius_px: float = 20.0, gates_px: tuple[float, ...] = (8.0, 4.0, 2.0),
                   min_inliers: int = 30, min_inlier_ratio: float = 0.3, min_sigma_px: float = 0.5,
                   ) -> PnPConstraint | None:
    """The relative pose of two keyframes from ORB + PnP (module docstring), or None when fewer than
    ``min_inliers`` matches (or under ``min_inlier_ratio`` of them) survive.

    Matching is guided by the guess ``T_cur_ref_guess`` (:func:`guided_matches`, the pose graph's
    current estimate); the pose is then refined by Levenberg-Marquardt on the matches within each
    reprojection gate in turn (``gates_px``, coarse to fine), from the guess.

    Args:
        ref: features of the keyframe whose 3-D points are used (``points`` finite where it had depth).
        cur: features of the keyframe whose keypoints observe them.
    """
    T_guess = np.asarray(T_cur_ref_guess, np.float64)
    if T_guess.shape != (4, 4):
        raise TrackingError(f"pnp_constraint: the guess must be a (4, 4) pose, got shape {T_guess.shape}")
    pairs = guided_matches(ref, cur, T_guess, intrinsics, radius_px)
    if len(pairs) < min_inliers:
        return None
    X = ref.points[pairs[:, 0]].astype(np.float64)
    u = cur.keypoints[pairs[:, 1]].astype(np.float64)
    rvec = cv2.Rodrigues(T_guess[:3, :3])[0]
    tvec = T_guess[:3, 3].reshape(3, 1).copy()
    T = T_guess
    idx = np.arange(len(X))
    for gate in gates_px:
        _, uv = _project(X, T, intrinsics)
        idx = np.flatnonzero(np.linalg.norm(uv - u, axis=1) < gate)
        if len(idx) < min_inliers:
            return None
        rvec, tvec = cv2.solvePnPRefineLM(X[idx], u[idx], intrinsics.K, None, rvec, tvec)
        if not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
            return None
        T = make_T(cv2.Rodrigues(rvec)[0], tvec.reshape(3))
    Y, uv = _project(X, T, intrinsics)
    idx = np.flatnonzero(np.linalg.norm(uv - u, axis=1) < gates_px[-1])
    if len(idx) < min_inliers or len(idx) < min_inlier_ratio * len(pairs):
        return None
    r2 = float(((uv[idx] - u[idx]) ** 2).sum())
    sigma = max(float(np.sqrt(r2 / max(2 * len(idx) - 6, 1))), min_sigma_px)
    info = reprojection_information(Y[idx], intrinsics, sigma)
    return PnPConstraint(inv_T(T), info, int(len(idx)), int(len(pairs)), float(np.sqrt(r2 / len(idx))))

"""Relative-pose constraints between two keyframes from ORB features and PnP.

:func:`pnp_constraint` matches the ORB descriptors of a keyframe ``cur`` to the 3-D keypoints of a
keyframe ``ref`` (3-D from ``ref``'s depth) guided by an estimate of ``T_cur_ref`` (the pose
graph's), refines it by Levenberg-Marquardt on the matches within shrinking reprojection gates
(compiled, :func:`_refine_pose`) and returns it with its information matrix: the Gauss-Newton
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

import numpy as np

from directfusion.camera import Intrinsics
from directfusion.errors import TrackingError
from directfusion.geometry import coeffs1, hat, inv_T, make_T, so3_exp
from directfusion.jit import kernel
from directfusion.slam.relocalise import OrbFeatures

log = logging.getLogger(__name__)

# Levenberg-Marquardt solves per gate at most (OpenCV's solvePnPRefineLM stops at 20 too; from a
# guided guess the refinement converges in a few)
_LM_ITERATIONS = 20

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
    uv = features.keypoints.astype(np.float64)
    dt = (uv[:, 1] - intrinsics.cy) / float(height) * float(readout_s)
    R = so3_exp(dt[:, None] * w[None, :])
    ray = np.stack([(uv[:, 0] - intrinsics.cx) / intrinsics.fx, (uv[:, 1] - intrinsics.cy) / intrinsics.fy,
                    np.ones(len(uv))], axis=1)
    r = np.einsum("nab,nb->na", R, ray)
    kp = np.stack([r[:, 0] / r[:, 2] * intrinsics.fx + intrinsics.cx, r[:, 1] / r[:, 2] * intrinsics.fy + intrinsics.cy], 1)
    pts = np.einsum("nab,nb->na", R, features.points)
    return OrbFeatures(kp.astype(np.float32), features.descriptors, pts)


class PointGrid:
    """2-D points bucketed in square cells as wide as ``radius``, for the up to ``k`` nearest
    points within ``radius`` of many queries at once (the answer of a KD-tree without importing
    scipy on the reconstruct path). A query's candidates are the points of the 3x3 cells around its
    own; the grid has two empty cells around the points, so that a query whose neighbourhood
    leaves the grid has no point within the radius and is dropped.
    """

    def __init__(self, points: np.ndarray, radius: float):
        self.points = np.asarray(points, np.float64).reshape(-1, 2)
        self.radius = float(radius)
        ij = np.floor(self.points / self.radius).astype(np.int64) if len(self.points) else np.zeros((0, 2), np.int64)
        self.origin = ij.min(axis=0) - 2 if len(ij) else np.zeros(2, np.int64)
        ij = ij - self.origin
        self.shape = (ij.max(axis=0) + 3) if len(ij) else np.ones(2, np.int64)
        flat = ij[:, 0] * self.shape[1] + ij[:, 1]
        self.order = np.argsort(flat, kind="stable")  # points by cell, by index within a cell
        self._x = self.points[self.order, 0].copy()  # coordinates in that order
        self._y = self.points[self.order, 1].copy()
        counts = np.bincount(flat, minlength=int(self.shape[0] * self.shape[1]))
        self.start, self.count = np.cumsum(counts) - counts, counts

    def nearest(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Pairs ``(query index, point index)``: for each query its up to ``k`` nearest points
        within ``radius`` (inclusive), grouped by query in increasing order, within a query nearest
        first (equal distances: the lower point index first). One compiled pass over the queries
        (:func:`_grid_nearest`)."""
        q = np.ascontiguousarray(np.asarray(queries, np.float64).reshape(-1, 2))
        if not len(q) or not len(self.points) or k < 1:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        return _grid_nearest(q, self._x, self._y, self.order, self.start, self.count,
                             float(self.origin[0]), float(self.origin[1]), int(self.shape[0]), int(self.shape[1]),
                             self.radius, int(k))


@kernel
def _grid_nearest(q, xs, ys, order, start, count, origin0, origin1, shape0, shape1, radius, k):
    """:meth:`PointGrid.nearest`'s search: per query, the candidates of its 3x3 cells within the
    radius, the ``k`` smallest by (squared distance, point index) kept sorted by insertion (ORB
    keypoints cluster: a query can have a hundred candidates, most of them rejected by one
    comparison with the k-th best so far)."""
    nq = q.shape[0]
    qi = np.empty(nq * k, np.int64)
    pj = np.empty(nq * k, np.int64)
    kd = np.empty(k, np.float64)  # one query's k best so far, by (squared distance, point index)
    kp = np.empty(k, np.int64)
    r2 = radius * radius
    n = 0
    for a in range(nq):
        qx, qy = q[a, 0], q[a, 1]
        c0 = np.floor(qx / radius) - origin0
        c1 = np.floor(qy / radius) - origin1
        # not finite (NaN fails every comparison), or too far from the points for any to be within the radius
        if not (c0 >= 1 and c0 <= shape0 - 2 and c1 >= 1 and c1 <= shape1 - 2):
            continue
        i0, i1 = int(c0), int(c1)
        m = 0
        for r0 in range(-1, 2):
            for r1 in range(-1, 2):
                cell = (i0 + r0) * shape1 + (i1 + r1)
                for pos in range(start[cell], start[cell] + count[cell]):
                    dx = xs[pos] - qx
                    dy = ys[pos] - qy
                    d2 = dx * dx + dy * dy
                    if d2 > r2:
                        continue
                    p = order[pos]
                    if m == k and (d2 > kd[k - 1] or (d2 == kd[k - 1] and p > kp[k - 1])):
                        continue  # not among the k best
                    t = m if m < k else k - 1  # insertion into the sorted k best, the worst dropped
                    while t > 0 and (d2 < kd[t - 1] or (d2 == kd[t - 1] and p < kp[t - 1])):
                        kd[t] = kd[t - 1]
                        kp[t] = kp[t - 1]
                        t -= 1
                    kd[t] = d2
                    kp[t] = p
                    if m < k:
                        m += 1
        for t in range(m):
            qi[n] = a
            pj[n] = kp[t]
            n += 1
    return qi[:n].copy(), pj[:n].copy()


# bits set in each byte value: Hamming distances of ORB descriptors byte by byte
_POPCOUNT = np.array([bin(v).count("1") for v in range(256)], np.int64)


@kernel
def _match_groups(qi, cj, rows, a, b, popcount, max_distance, ratio, n_cur):
    """The guided matcher's choice (:func:`guided_matches`) from the candidate pairs ``(qi, cj)``
    grouped by query, ``rows[qi]`` the query's descriptor row in ``a``: per query the candidate of
    lowest Hamming distance when at most ``max_distance``, unique and below ``ratio`` times the
    second lowest (256 when it is alone); then per ``cur`` keypoint the query of lowest distance
    (the first, i.e. lowest, query on a tie). Returns ``(query, j_cur)`` in increasing ``j_cur``."""
    owner = np.full(n_cur, -1, np.int64)
    dist = np.zeros(n_cur, np.int64)
    nbytes = a.shape[1]
    n = qi.shape[0]
    s = 0
    while s < n:
        e = s
        while e < n and qi[e] == qi[s]:
            e += 1
        row = rows[qi[s]]
        best, second, nbest, jbest = 257, 256, 0, -1
        for p in range(s, e):
            j = cj[p]
            d = 0
            for c in range(nbytes):
                d += popcount[a[row, c] ^ b[j, c]]
            if d < best:
                if nbest > 0:
                    second = best
                best, nbest, jbest = d, 1, j
            elif d == best:
                nbest += 1
            elif d < second:
                second = d
        if nbest > 1:
            second = best
        if best <= max_distance and best < ratio * second:
            if owner[jbest] < 0 or best < dist[jbest]:
                owner[jbest] = qi[s]
                dist[jbest] = best
        s = e
    m = 0
    for j in range(n_cur):
        if owner[j] >= 0:
            m += 1
    out = np.empty((m, 2), np.int64)
    m = 0
    for j in range(n_cur):
        if owner[j] >= 0:
            out[m, 0] = owner[j]
            out[m, 1] = j
            m += 1
    return out


def guided_matches(ref: OrbFeatures, cur: OrbFeatures, T_cur_ref: np.ndarray, intrinsics: Intrinsics,
                   radius_px: float = 20.0, max_distance: int = 64, ratio: float = 0.9, candidates: int = 8) -> np.ndarray:
    """``(K, 2)`` pairs ``(i_ref, j_cur)``: each ``ref`` keypoint with a 3-D point, projected into ``cur``
    by the guess ``T_cur_ref``, matched to the one of its ``candidates`` nearest ``cur`` keypoints
    within ``radius_px`` of lowest Hamming distance (at most ``max_distance``, below ``ratio``
    times the second lowest); one ``ref`` point per ``cur`` keypoint (the closest in descriptor
    space wins, the lower ``ref`` index on a tie), in increasing ``j_cur``.

    The best and second best distance of each ref point are minima over its group of candidates,
    not a sort: a tie for the best fails the ratio test whichever of the tied keypoints is taken,
    so the order within a group cannot change the result."""
    has3d = np.flatnonzero(np.isfinite(ref.points[:, 2]))
    if not len(has3d) or len(cur.keypoints) < 2:
        return np.zeros((0, 2), np.int64)
    Y = ref.points[has3d] @ T_cur_ref[:3, :3].T + T_cur_ref[:3, 3]
    front = Y[:, 2] > 0.05
    has3d, Y = has3d[front], Y[front]
    uv = Y[:, :2] / Y[:, 2:3] * [intrinsics.fx, intrinsics.fy] + [intrinsics.cx, intrinsics.cy]
    grid = cur.__dict__.get("_grid")  # built once per feature set (a keyframe is matched to several)
    if grid is None or grid.radius != radius_px:
        grid = cur.__dict__["_grid"] = PointGrid(cur.keypoints, radius_px)
    qi, cj = grid.nearest(uv, candidates)
    if not len(qi):
        return np.zeros((0, 2), np.int64)
    pairs = _match_groups(qi, cj, has3d, np.ascontiguousarray(ref.descriptors, np.uint8),
                          np.ascontiguousarray(cur.descriptors, np.uint8), _POPCOUNT, int(max_distance), float(ratio),
                          len(cur.keypoints))
    pairs[:, 0] = has3d[pairs[:, 0]]
    return pairs


@kernel
def _refine_pose(X, u, R, t, fx, fy, cx, cy, gates, min_inliers, iterations):
    """:func:`pnp_constraint`'s refinement: for each reprojection gate in turn, the matches within it
    at the current pose, then Levenberg-Marquardt on their squared reprojection errors from that
    pose (at most ``iterations`` solves; a step is kept when it lowers the cost). The update is
    ``R <- exp(w) R``, ``t <- exp(w) t + v`` (``Y <- Y + v + w x Y``): the cost is OpenCV's
    ``solvePnPRefineLM``'s, so is the optimum; it is solved to convergence (a step below 1e-12),
    one pass over the points per solve.

    Returns ``(R, t, inlier mask at the last gate, Y = R X + t, status)``; status 0, 1 (fewer than
    ``min_inliers`` within a gate) or 2 (a pose not finite)."""
    n = X.shape[0]
    R = R.copy()
    t = t.copy()
    Y = np.empty((n, 3))
    inl = np.zeros(n, np.bool_)
    H = np.empty((6, 6))
    g = np.empty(6)
    A = np.empty((6, 6))
    d = np.empty(6)
    J = np.empty((2, 6))
    for gi in range(gates.shape[0] + 1):  # one pass more: the last counts the inliers at the final pose
        gate = gates[min(gi, gates.shape[0] - 1)]
        m = 0
        for k in range(n):
            y0 = R[0, 0] * X[k, 0] + R[0, 1] * X[k, 1] + R[0, 2] * X[k, 2] + t[0]
            y1 = R[1, 0] * X[k, 0] + R[1, 1] * X[k, 1] + R[1, 2] * X[k, 2] + t[1]
            y2 = R[2, 0] * X[k, 0] + R[2, 1] * X[k, 1] + R[2, 2] * X[k, 2] + t[2]
            Y[k, 0], Y[k, 1], Y[k, 2] = y0, y1, y2
            inl[k] = False
            if y2 > 1e-3:
                e0 = y0 / y2 * fx + cx - u[k, 0]
                e1 = y1 / y2 * fy + cy - u[k, 1]
                if np.sqrt(e0 * e0 + e1 * e1) < gate:
                    inl[k] = True
                    m += 1
        if m < min_inliers:
            return R, t, inl, Y, 1
        if gi == gates.shape[0]:
            break
        lam = 1e-3
        cost = _reprojection_cost(X, u, inl, R, t, fx, fy, cx, cy)
        for _it in range(iterations):
            H[:] = 0.0
            g[:] = 0.0
            for k in range(n):
                if not inl[k]:
                    continue
                y0 = R[0, 0] * X[k, 0] + R[0, 1] * X[k, 1] + R[0, 2] * X[k, 2] + t[0]
                y1 = R[1, 0] * X[k, 0] + R[1, 1] * X[k, 1] + R[1, 2] * X[k, 2] + t[1]
                y2 = R[2, 0] * X[k, 0] + R[2, 1] * X[k, 1] + R[2, 2] * X[k, 2] + t[2]
                iz = 1.0 / y2
                e0 = y0 * iz * fx + cx - u[k, 0]
                e1 = y1 * iz * fy + cy - u[k, 1]
                # d(pixel)/d(v, w): dpi/dY (2x3) times [I, -[Y]x]
                a0, a2 = fx * iz, -fx * y0 * iz * iz
                b1, b2 = fy * iz, -fy * y1 * iz * iz
                J[0, 0], J[0, 1], J[0, 2] = a0, 0.0, a2
                J[0, 3], J[0, 4], J[0, 5] = a2 * y1, a0 * y2 - a2 * y0, -a0 * y1
                J[1, 0], J[1, 1], J[1, 2] = 0.0, b1, b2
                J[1, 3], J[1, 4], J[1, 5] = -b1 * y2 + b2 * y1, -b2 * y0, b1 * y0
                for r in range(6):
                    g[r] += J[0, r] * e0 + J[1, r] * e1
                    for c in range(r, 6):
                        H[r, c] += J[0, r] * J[0, c] + J[1, r] * J[1, c]
            for r in range(6):
                for c in range(r):
                    H[r, c] = H[c, r]
            moved = False
            step = 0.0
            for _attempt in range(10):
                A[:] = H
                for r in range(6):
                    A[r, r] += lam * H[r, r] + 1e-12
                if not _solve_spd6(A, g, d):
                    lam *= 10.0
                    continue
                Rn, tn = _apply_left(R, t, d)
                c_new = _reprojection_cost(X, u, inl, Rn, tn, fx, fy, cx, cy)
                if c_new <= cost:
                    for r in range(6):
                        step = max(step, abs(d[r]))
                    R, t, cost = Rn, tn, c_new
                    lam = max(lam * 0.1, 1e-12)
                    moved = True
                    break
                lam *= 10.0
            if not moved or step < 1e-12:  # no step lowers the cost (the optimum to rounding), or converged
                break
        for r in range(3):
            if not np.isfinite(t[r]):
                return R, t, inl, Y, 2
            for c in range(3):
                if not np.isfinite(R[r, c]):
                    return R, t, inl, Y, 2
    return R, t, inl, Y, 0


@kernel
def _reprojection_cost(X, u, inl, R, t, fx, fy, cx, cy):
    """Sum of the squared reprojection errors of the points ``inl`` marks (inf behind the camera)."""
    s = 0.0
    for k in range(X.shape[0]):
        if not inl[k]:
            continue
        y0 = R[0, 0] * X[k, 0] + R[0, 1] * X[k, 1] + R[0, 2] * X[k, 2] + t[0]
        y1 = R[1, 0] * X[k, 0] + R[1, 1] * X[k, 1] + R[1, 2] * X[k, 2] + t[1]
        y2 = R[2, 0] * X[k, 0] + R[2, 1] * X[k, 1] + R[2, 2] * X[k, 2] + t[2]
        if not y2 > 1e-3:
            return np.inf
        e0 = y0 / y2 * fx + cx - u[k, 0]
        e1 = y1 / y2 * fy + cy - u[k, 1]
        s += e0 * e0 + e1 * e1
    return s


@kernel
def _solve_spd6(A, g, d):
    """``d = -A⁻¹ g`` for a symmetric positive definite ``(6, 6)`` ``A`` by Cholesky (in place in
    ``A``); False when ``A`` is not positive definite (or not finite)."""
    for j in range(6):
        s = A[j, j]
        for k in range(j):
            s -= A[j, k] * A[j, k]
        if not s > 0.0:
            return False
        A[j, j] = np.sqrt(s)
        for i in range(j + 1, 6):
            s = A[i, j]
            for k in range(j):
                s -= A[i, k] * A[j, k]
            A[i, j] = s / A[j, j]
    for i in range(6):  # L z = -g
        s = -g[i]
        for k in range(i):
            s -= A[i, k] * d[k]
        d[i] = s / A[i, i]
    for i in range(5, -1, -1):  # Lᵀ d = z
        s = d[i]
        for k in range(i + 1, 6):
            s -= A[k, i] * d[k]
        d[i] = s / A[i, i]
    return True


#: geometry's own coefficients of the SO(3) exponential, compiled for the kernels below
_coeffs1 = kernel(coeffs1)


@kernel
def _apply_left(R, t, d):
    """``(exp(w) R, exp(w) t + v)`` for the step ``d = (v, w)``: ``exp(w)`` is
    :func:`directfusion.geometry.exp6`'s rotation, from the same coefficients (geometry's
    :func:`~directfusion.geometry.coeffs1`, compiled) and the same expressions, so the same bits
    (tests/slam/test_orbpnp.py checks it against exp6 from 1e-9 to pi)."""
    wx, wy, wz = d[3], d[4], d[5]
    th2 = wx * wx + wy * wy + wz * wz
    A, B, _ = _coeffs1(th2)
    xx, yy, zz, xy, xz, yz = wx * wx, wy * wy, wz * wz, wx * wy, wx * wz, wy * wz
    E = np.empty((3, 3))
    E[0, 0], E[1, 1], E[2, 2] = 1.0 + B * (xx - th2), 1.0 + B * (yy - th2), 1.0 + B * (zz - th2)
    E[0, 1], E[1, 0] = B * xy - A * wz, B * xy + A * wz
    E[0, 2], E[2, 0] = B * xz + A * wy, B * xz - A * wy
    E[1, 2], E[2, 1] = B * yz - A * wx, B * yz + A * wx
    Rn = np.empty((3, 3))
    tn = np.empty(3)
    for r in range(3):
        for c in range(3):
            Rn[r, c] = E[r, 0] * R[0, c] + E[r, 1] * R[1, c] + E[r, 2] * R[2, c]
        tn[r] = E[r, 0] * t[0] + E[r, 1] * t[1] + E[r, 2] * t[2] + d[r]
    return Rn, tn


def pnp_constraint(ref: OrbFeatures, cur: OrbFeatures, intrinsics: Intrinsics, T_cur_ref_guess: np.ndarray,
                   radius_px: float = 20.0, gates_px: tuple[float, ...] = (8.0, 4.0, 2.0),
                   min_inliers: int = 30, min_inlier_ratio: float = 0.3, min_sigma_px: float = 0.5,
                   ) -> PnPConstraint | None:
    """The relative pose of two keyframes from ORB + PnP (module docstring), or None when fewer than
    ``min_inliers`` matches (or under ``min_inlier_ratio`` of them) survive.

    Matching is guided by the guess ``T_cur_ref_guess`` (:func:`guided_matches`, the pose graph's
    current estimate); the pose is then refined by Levenberg-Marquardt on the matches within each
    reprojection gate in turn (``gates_px``, coarse to fine), from the guess (:func:`_refine_pose`).

    Args:
        ref: features of the keyframe whose 3-D points are used (``points`` finite where it had depth).
        cur: features of the keyframe whose keypoints observe them.
    """
    T_guess = np.asarray(T_cur_ref_guess, np.float64)
    if T_guess.shape != (4, 4):
        raise TrackingError(f"pnp_constraint: the guess must be a (4, 4) pose, got shape {T_guess.shape}")
    if not len(gates_px):
        raise TrackingError("pnp_constraint: at least one reprojection gate is needed")
    pairs = guided_matches(ref, cur, T_guess, intrinsics, radius_px)
    if len(pairs) < min_inliers:
        return None
    X = np.ascontiguousarray(ref.points[pairs[:, 0]], np.float64)
    u = np.ascontiguousarray(cur.keypoints[pairs[:, 1]], np.float64)
    R, t, inl, Y, status = _refine_pose(X, u, np.ascontiguousarray(T_guess[:3, :3]), T_guess[:3, 3].copy(),
                                        float(intrinsics.fx), float(intrinsics.fy), float(intrinsics.cx),
                                        float(intrinsics.cy), np.asarray(gates_px, np.float64), int(min_inliers),
                                        _LM_ITERATIONS)
    idx = np.flatnonzero(inl)
    if status or len(idx) < min_inlier_ratio * len(pairs):
        return None
    T = make_T(R, t)
    e = Y[idx, :2] / Y[idx, 2:3] * [intrinsics.fx, intrinsics.fy] + [intrinsics.cx, intrinsics.cy] - u[idx]
    r2 = float((e**2).sum())
    sigma = max(float(np.sqrt(r2 / max(2 * len(idx) - 6, 1))), min_sigma_px)
    info = reprojection_information(Y[idx], intrinsics, sigma)
    return PnPConstraint(inv_T(T), info, int(len(idx)), int(len(pairs)), float(np.sqrt(r2 / len(idx))))

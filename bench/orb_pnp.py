"""The feature-based baseline of ``bench/track.py``: ORB + PnP RANSAC frame-to-frame tracking (OpenCV).

What ORB-SLAM2's tracking thread does per frame, without its map: ORB (1000 features) detected
and described once per frame, brute-force Hamming matching against the previous frame with Lowe's
ratio test and a mutual (cross) check, and PnP RANSAC on the previous frame's keypoints lifted to
3-D by its depth, refined by Levenberg-Marquardt on the inliers. Images are undistorted exactly
as for the direct tracker (the same remap), so both methods see the same pixels.

Written for the benchmark only (not part of the package): it is the competitor, kept independent
of directfusion's own tracker code.
"""

from __future__ import annotations

import time

import cv2
import numpy as np


class OrbPnpTracker:
    """Frame-to-frame ORB + PnP RANSAC tracker; ``track(color, depth_m)`` returns ``T_world_cam``."""

    def __init__(self, K: np.ndarray, n_features: int = 1000, ratio: float = 0.8, reprojection_px: float = 3.0,
                 iterations: int = 100, min_inliers: int = 15):
        self.K = np.asarray(K, dtype=np.float64)
        self.orb = cv2.ORB_create(nfeatures=n_features)
        self.bf = cv2.BFMatcher(cv2.NORM_HAMMING)
        self.ratio, self.reproj, self.iterations, self.min_inliers = ratio, reprojection_px, iterations, min_inliers
        self.prev = None
        self.T_wc = np.eye(4)
        self.T_rel = np.eye(4)  # last relative motion T_prev_cur (constant-velocity fallback)
        self.failures = 0

    def _features(self, gray8: np.ndarray, depth_m: np.ndarray):
        kps, desc = self.orb.detectAndCompute(gray8, None)
        uv = np.array([k.pt for k in kps], dtype=np.float64).reshape(-1, 2)
        h, w = depth_m.shape
        iu = np.clip(np.rint(uv[:, 0]).astype(int), 0, w - 1)
        iv = np.clip(np.rint(uv[:, 1]).astype(int), 0, h - 1)
        z = depth_m[iv, iu].astype(np.float64) if len(uv) else np.zeros(0)
        z = np.where(np.isfinite(z), z, 0.0)
        K = self.K
        P = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], 1)
        return uv, desc, P, z > 0

    def track(self, gray8: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
        cur = self._features(gray8, depth_m)
        if self.prev is None or cur[1] is None or self.prev[1] is None:
            self.prev = cur
            return self.T_wc.copy()
        uv_p, d_p, P_p, ok_p = self.prev
        uv_c, d_c, _, _ = cur
        T_prev_cur = None
        if len(uv_p) >= 6 and len(uv_c) >= 6:
            knn = self.bf.knnMatch(d_c, d_p, k=2)
            back = self.bf.match(d_p, d_c)
            best_back = np.full(len(uv_p), -1)
            for m in back:
                best_back[m.queryIdx] = m.trainIdx
            pairs = [(m[0].queryIdx, m[0].trainIdx) for m in knn
                     if len(m) == 2 and m[0].distance < self.ratio * m[1].distance and best_back[m[0].trainIdx] == m[0].queryIdx]
            pairs = [(i, j) for i, j in pairs if ok_p[j]]
            if len(pairs) >= 6:
                pairs = np.array(pairs)
                obj = P_p[pairs[:, 1]]
                img = uv_c[pairs[:, 0]]
                ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, self.K, None, iterationsCount=self.iterations,
                                                         reprojectionError=self.reproj, confidence=0.99,
                                                         flags=cv2.SOLVEPNP_EPNP)
                if ok and inl is not None and len(inl) >= self.min_inliers:
                    rvec, tvec = cv2.solvePnPRefineLM(obj[inl[:, 0]], img[inl[:, 0]], self.K, None, rvec, tvec)
                    R, _ = cv2.Rodrigues(rvec)
                    T_cur_prev = np.eye(4)
                    T_cur_prev[:3, :3], T_cur_prev[:3, 3] = R, tvec.ravel()
                    T_prev_cur = np.linalg.inv(T_cur_prev)
        if T_prev_cur is None:
            self.failures += 1
            T_prev_cur = self.T_rel  # keep moving as before
        self.T_rel = T_prev_cur
        self.T_wc = self.T_wc @ T_prev_cur
        self.prev = cur
        return self.T_wc.copy()


def run(frames_gray8, frames_depth_m, K) -> tuple[list[np.ndarray], list[float], int]:
    """Track a sequence; returns poses, per-frame milliseconds (features + matching + PnP) and failures."""
    tr = OrbPnpTracker(K)
    poses, times = [], []
    for g, d in zip(frames_gray8, frames_depth_m):
        t = time.perf_counter()
        poses.append(tr.track(g, d))
        times.append((time.perf_counter() - t) * 1e3)
    return poses, times, tr.failures

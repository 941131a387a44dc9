"""Relocalisation after tracking loss: ORB features of the current frame against earlier keyframes.

Each candidate keyframe's ORB keypoints (computed the first time they are needed and cached on the
keyframe) carry 3-D points from its depth; the current frame's descriptors are matched to them
(brute-force Hamming, Lowe ratio test and mutual check) and ``cv2.solvePnPRansac`` estimates
``T_cur_kf``. Among the keyframes with enough RANSAC inliers, the one nearly as well supported as
the best and closest in viewpoint wins (the nearest view refines best); the tracker then refines
that pose by direct alignment before trusting it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Iterable

import cv2
import numpy as np

from directfusion.camera import Intrinsics
from directfusion.geometry import make_T, pose_delta

log = logging.getLogger(__name__)

__all__ = ["OrbFeatures", "orb_features", "match_descriptors", "pnp_pose", "Relocaliser", "RelocalisationResult"]


@dataclass
class OrbFeatures:
    """ORB keypoints ``(M, 2)`` float32 pixels, descriptors ``(M, 32)`` uint8, points ``(M, 3)`` (NaN without depth)."""

    keypoints: np.ndarray
    descriptors: np.ndarray
    points: np.ndarray


def orb_features(gray8: np.ndarray, depth: np.ndarray | None, intrinsics: Intrinsics, n_features: int = 1000,
                 orb: "cv2.ORB | None" = None) -> OrbFeatures:
    """Detect and describe ORB features of an undistorted ``(H, W)`` uint8 image.

    ``depth`` (metres, same grid, 0 or NaN = invalid) gives each keypoint its 3-D point in the camera
    frame (nearest pixel); without depth the points are NaN.
    """
    orb = orb or cv2.ORB_create(nfeatures=n_features)
    kps, desc = orb.detectAndCompute(gray8, None)
    if desc is None or not kps:
        return OrbFeatures(np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8), np.zeros((0, 3)))
    uv = np.array([k.pt for k in kps], dtype=np.float32)
    pts = np.full((len(uv), 3), np.nan)
    if depth is not None:
        h, w = depth.shape
        iu = np.clip(np.rint(uv[:, 0]).astype(int), 0, w - 1)
        iv = np.clip(np.rint(uv[:, 1]).astype(int), 0, h - 1)
        z = depth[iv, iu].astype(np.float64)
        ok = z > 0
        pts[ok, 0] = (uv[ok, 0] - intrinsics.cx) / intrinsics.fx * z[ok]
        pts[ok, 1] = (uv[ok, 1] - intrinsics.cy) / intrinsics.fy * z[ok]
        pts[ok, 2] = z[ok]
    return OrbFeatures(uv, desc, pts)


def match_descriptors(query: np.ndarray, train: np.ndarray, ratio: float = 0.8, mutual: bool = True) -> np.ndarray:
    """``(K, 2)`` index pairs ``(i_query, j_train)`` passing the ratio test (and the mutual check).

    Brute-force Hamming distances (``cv2.batchDistance``, which keeps the two nearest per row in C,
    without a Python object per match): a query's nearest train descriptor is taken when it is
    closer than ``ratio`` times the second nearest and, with ``mutual``, when that train
    descriptor's nearest query is this one.
    """
    if len(query) < 2 or len(train) < 2:
        return np.zeros((0, 2), np.int64)
    q, t = np.ascontiguousarray(query, np.uint8), np.ascontiguousarray(train, np.uint8)
    d, nn = cv2.batchDistance(q, t, cv2.CV_32S, normType=cv2.NORM_HAMMING, K=2)
    qi = np.flatnonzero((nn[:, 0] >= 0) & (nn[:, 1] >= 0) & (d[:, 0] < ratio * d[:, 1].astype(np.float64)))
    tj = nn[qi, 0].astype(np.int64)
    if mutual and len(qi):
        # the nearest query of only the train descriptors some query chose (a row's nearest does
        # not depend on the other rows; loop candidates match a few hundred of a thousand)
        hit, at = np.unique(tj, return_inverse=True)
        _, back = cv2.batchDistance(np.ascontiguousarray(t[hit]), q, cv2.CV_32S, normType=cv2.NORM_HAMMING, K=1)
        keep = back[at.reshape(-1), 0] == qi
        qi, tj = qi[keep], tj[keep]
    return np.stack([qi.astype(np.int64), tj], axis=1)


def pnp_pose(points: np.ndarray, pixels: np.ndarray, intrinsics: Intrinsics, reprojection_px: float = 3.0,
             iterations: int = 200) -> tuple[np.ndarray | None, int]:
    """``T_cam_points`` ``(4, 4)`` from 3-D points ``(K, 3)`` and their pixels ``(K, 2)`` by PnP RANSAC.

    Returns ``(None, 0)`` when there are fewer than 6 correspondences or RANSAC fails.
    """
    if len(points) < 6:
        return None, 0
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        points.astype(np.float64), pixels.astype(np.float64), intrinsics.K, None,
        iterationsCount=iterations, reprojectionError=reprojection_px, confidence=0.999, flags=cv2.SOLVEPNP_EPNP,
    )
    if not ok or inl is None or len(inl) < 6:
        return None, 0
    idx = inl[:, 0]
    ok, rvec, tvec = cv2.solvePnP(points[idx].astype(np.float64), pixels[idx].astype(np.float64), intrinsics.K, None,
                                  rvec, tvec, useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok or not np.all(np.isfinite(rvec)) or not np.all(np.isfinite(tvec)):
        return None, 0
    R, _ = cv2.Rodrigues(rvec)
    return make_T(R, tvec.reshape(3)), len(idx)


@dataclass
class RelocalisationResult:
    keyframe: object
    T_cur_kf: np.ndarray
    inliers: int
    matches: int


class Relocaliser:
    """ORB + PnP relocalisation against a set of keyframes (see the module docstring)."""

    def __init__(self, intrinsics: Intrinsics, n_features: int = 1000, ratio: float = 0.8, min_inliers: int = 25,
                 reprojection_px: float = 3.0, prefer_share: float = 0.6):
        self.intrinsics = intrinsics
        self.n_features = n_features
        self.ratio = ratio
        self.min_inliers = min_inliers
        self.reprojection_px = reprojection_px
        self.prefer_share = prefer_share
        self._orb = cv2.ORB_create(nfeatures=n_features)

    def keyframe_features(self, kf) -> OrbFeatures | None:
        """The keyframe's cached features (computed from its images on first use)."""
        f = kf.features.get("orb")
        if f is None:
            if kf.gray is None:
                return None
            f = orb_features(kf.gray, kf.depth, self.intrinsics, self.n_features, self._orb)
            kf.features["orb"] = f
        return f

    def relocalise(self, gray8: np.ndarray, keyframes: Iterable) -> RelocalisationResult | None:
        """The best ``(keyframe, T_cur_kf)`` for the current undistorted image, or None.

        Among the keyframes with at least ``prefer_share`` of the best inlier count, the one whose
        view is closest in rotation to the current one wins.
        """
        cur = orb_features(gray8, None, self.intrinsics, self.n_features, self._orb)
        if len(cur.descriptors) < self.min_inliers:
            return None
        found: list[RelocalisationResult] = []
        for kf in keyframes:
            f = self.keyframe_features(kf)
            if f is None:
                continue
            has3d = np.isfinite(f.points[:, 2])
            if has3d.sum() < self.min_inliers:
                continue
            idx3d = np.nonzero(has3d)[0]
            pairs = match_descriptors(cur.descriptors, f.descriptors[idx3d], self.ratio)
            if len(pairs) < self.min_inliers:
                continue
            T, n_in = pnp_pose(f.points[idx3d[pairs[:, 1]]], cur.keypoints[pairs[:, 0]], self.intrinsics, self.reprojection_px)
            if T is not None and n_in >= self.min_inliers:
                found.append(RelocalisationResult(kf, T, n_in, len(pairs)))
        best = None
        if found:
            # among the keyframes nearly as well supported as the best, the one seen from the most
            # similar viewpoint: the direct refinement that follows is most accurate for it
            most = max(r.inliers for r in found)
            good = [r for r in found if r.inliers >= self.prefer_share * most]
            best = min(good, key=lambda r: pose_delta(r.T_cur_kf)[1])
        if best is not None:
            log.info("relocalised against keyframe %d (%d PnP inliers of %d matches)", best.keyframe.id, best.inliers, best.matches)
        return best

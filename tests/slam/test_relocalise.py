"""ORB + PnP relocalisation against keyframes (synthetic room: exact ground truth)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from directfusion.fixtures import SyntheticCapture
from directfusion.geometry import inv_T
from directfusion.slam import Tracker, TrackerConfig
from directfusion.slam.relocalise import Relocaliser, match_descriptors, orb_features, pnp_pose
from directfusion.geometry import pose_delta


@pytest.fixture(scope="module")
def scene():
    cap = SyntheticCapture(seed=0, form="registered", frames=300)
    tr = Tracker(cap.rig, TrackerConfig())
    f0 = tr.prepare(*(lambda f: (f.color, f.depth, f.depth_scale))(cap.frame(0)))
    f1 = tr.prepare(*(lambda f: (f.color, f.depth, f.depth_scale))(cap.frame(15)))
    return cap, tr, f0, f1


def test_orb_features_lift_keypoints_with_depth(scene):
    cap, tr, f0, _ = scene
    feats = orb_features(f0.gray8(), f0.pyramid.depth, tr.intrinsics, 500)
    assert 200 < len(feats.keypoints) <= 500 and feats.descriptors.shape[1] == 32
    ok = np.isfinite(feats.points[:, 2])
    assert ok.mean() > 0.9
    # each 3-D point projects back onto its keypoint
    P = feats.points[ok]
    uv = tr.intrinsics.project(P)
    np.testing.assert_allclose(uv, feats.keypoints[ok], atol=0.71)


def test_pnp_recovers_the_true_pose_and_rejects_too_few():
    rng = np.random.default_rng(0)
    from directfusion.camera import Intrinsics
    from directfusion.geometry import se3_exp

    K = Intrinsics(640, 480, 500, 500, 320, 240)
    P = rng.uniform([-1, -1, 2], [1, 1, 4], (80, 3))
    T = se3_exp(np.array([0.05, -0.02, 0.1, 0.03, -0.05, 0.02]))
    uv = K.project(P @ T[:3, :3].T + T[:3, 3])
    uv[:10] += rng.uniform(-40, 40, (10, 2))  # outliers
    T_est, n = pnp_pose(P, uv, K)
    assert n >= 68
    np.testing.assert_allclose(T_est, T, atol=1e-6)
    assert pnp_pose(P[:5], uv[:5], K) == (None, 0)


def test_match_descriptors_mutual_ratio():
    rng = np.random.default_rng(1)
    a = rng.integers(0, 256, (50, 32), dtype=np.uint8)
    b = np.concatenate([a[:30], rng.integers(0, 256, (20, 32), dtype=np.uint8)])
    pairs = match_descriptors(a, b)
    assert len(pairs) >= 30 and all(i == j for i, j in pairs[:30])
    assert len(match_descriptors(a[:1], b)) == 0


def _bf_reference(query, train, ratio=0.8):
    """OpenCV's BFMatcher: knn ratio test, then the mutual check (the textbook form)."""
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    fwd = [(m[0].queryIdx, m[0].trainIdx) for m in bf.knnMatch(query, train, k=2)
           if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    back = {m.queryIdx: m.trainIdx for m in bf.match(train, query)}
    return {(i, j) for i, j in fwd if back[j] == i}


def test_match_descriptors_equals_bfmatcher():
    rng = np.random.default_rng(7)
    a = rng.integers(0, 256, (400, 32), dtype=np.uint8)
    b = np.concatenate([a[:250], rng.integers(0, 256, (300, 32), dtype=np.uint8)])
    flips = rng.integers(0, 256, (250, 32), dtype=np.uint8) & rng.integers(0, 256, (250, 32), dtype=np.uint8) \
        & rng.integers(0, 256, (250, 32), dtype=np.uint8) & rng.integers(0, 256, (250, 32), dtype=np.uint8)
    b[:250] ^= flips  # noisy copies: ~1/16 of the bits flipped
    b = b[rng.permutation(len(b))]
    for r in (0.6, 0.8, 0.95):
        got = {tuple(p) for p in match_descriptors(a, b, r).tolist()}
        assert got == _bf_reference(a, b, r)
    assert len(got) > 200
    assert match_descriptors(a, b).dtype == np.int64


def test_relocalise_against_keyframes(scene):
    cap, tr, f0, f1 = scene
    tr._track_prepared(f0, 0, 0.0)  # frame 0 becomes keyframe 0
    reloc = Relocaliser(tr.intrinsics)
    found = reloc.relocalise(f1.gray8(), tr.keyframes)
    assert found is not None and found.keyframe.id == 0 and found.inliers > 100
    truth = inv_T(cap.groundtruth.poses[15]) @ cap.groundtruth.poses[0]
    dt, dr = pose_delta(found.T_cur_kf @ inv_T(truth))
    assert dt < 0.01 and dr < 0.3
    # features are cached on the keyframe; a keyframe whose images were evicted keeps them
    kf = tr.keyframes[0]
    assert "orb" in kf.features
    kf.gray = kf.depth = None
    assert reloc.relocalise(f1.gray8(), tr.keyframes) is not None
    # a black image finds nothing
    assert reloc.relocalise(np.zeros_like(f1.gray8()), tr.keyframes) is None

"""ORB + PnP keyframe constraints (directfusion.slam.orbpnp): synthetic scenes with exact ground truth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from directfusion.camera import Intrinsics
from directfusion.errors import TrackingError
from directfusion.geometry import exp6, inv_T, make_T, pose_delta, se3_exp, se3_log, so3_exp
from directfusion.slam import orbpnp
from directfusion.slam.orbpnp import guided_matches, pnp_constraint, reprojection_information, unroll_features
from directfusion.slam.relocalise import OrbFeatures, orb_features

K = Intrinsics(320, 240, 308.2, 308.0, 154.3, 117.6)


@pytest.fixture(scope="module")
def views():
    """ORB features of a few views of the synthetic room (noisy depth) and their true poses."""
    from directfusion.fixtures import SyntheticCapture
    from directfusion.fixtures.captures import registered_rig
    from directfusion.rig import Rig
    from directfusion.slam.tracker import Tracker, TrackerConfig

    base = registered_rig()
    rig = Rig({"rgb": base.color.scaled(0.5)}, depth_camera="rgb", color_camera="rgb", depth_scale=base.depth_scale)
    cap = SyntheticCapture(seed=0, form="registered", rig=rig, frames=40, noise=True)
    K = Tracker(rig, TrackerConfig()).intrinsics
    orb = cv2.ORB_create(1000)
    feats, poses = [], []
    for i in (0, 6, 12):
        f = cap.frame(i)
        gray = f.color if f.color.ndim == 2 else cv2.cvtColor(f.color, cv2.COLOR_RGB2GRAY)
        depth = f.depth.astype(np.float32) * np.float32(f.depth_scale)
        depth[depth == 0] = np.nan
        feats.append(orb_features(gray, depth, K, 1000, orb))
        poses.append(cap.groundtruth.poses[i])
    return feats, poses, K


def test_pnp_constraint_recovers_a_known_relative_pose_from_a_perturbed_guess(views):
    feats, poses, K = views
    for a, b in ((0, 1), (1, 2), (0, 2)):
        Z = inv_T(poses[a]) @ poses[b]  # T_ref_cur
        guess = se3_exp(np.array([0.01, -0.008, 0.005, 0.004, -0.006, 0.003])) @ inv_T(Z)  # ~1.4 cm, 0.45 deg off
        pc = pnp_constraint(feats[a], feats[b], K, guess)
        assert pc is not None and pc.inliers >= 60 and pc.rms_px < 1.5
        r = se3_log(inv_T(pc.T_ref_cur) @ Z)
        # 5 to 9 cm and 2 to 3.4 deg apart: recovered to 2-5 mm / 0.08-0.15 deg
        assert np.linalg.norm(r[:3]) < 0.01 and np.degrees(np.linalg.norm(r[3:])) < 0.25, r
        # the error is consistent with its own information (chi-square of 6 dof: 5-6.4 measured)
        assert float(r @ pc.information @ r) < 30.0
        assert np.all(np.linalg.eigvalsh(pc.information) > 0)
    # the guess steers the matching: from far off, nothing is matched
    far = se3_exp(np.array([0.3, 0.0, 0.0, 0.0, 0.3, 0.0])) @ inv_T(inv_T(poses[0]) @ poses[1])
    assert pnp_constraint(feats[0], feats[1], K, far) is None
    with pytest.raises(TrackingError):
        pnp_constraint(feats[0], feats[1], K, np.eye(3))
    with pytest.raises(TrackingError):
        pnp_constraint(feats[0], feats[1], K, guess, gates_px=())


def test_guided_matches_pair_each_point_with_its_own_keypoint():
    rng = np.random.default_rng(0)
    n = 200
    X = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-0.7, 0.7, n), rng.uniform(1.5, 3.0, n)])
    desc = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    T = make_T(cv2.Rodrigues(np.array([0.02, -0.03, 0.01]))[0], np.array([0.05, 0.0, -0.02]))
    Y = X @ T[:3, :3].T + T[:3, 3]
    uv = Y[:, :2] / Y[:, 2:3] * [K.fx, K.fy] + [K.cx, K.cy]
    perm = rng.permutation(n)
    noisy = desc.copy()
    flip = rng.integers(0, 32, n)
    noisy[np.arange(n), flip] ^= 1  # one bit off
    ref = OrbFeatures(np.zeros((n, 2), np.float32), desc, X)
    cur = OrbFeatures(uv[perm].astype(np.float32), noisy[perm], np.full((n, 3), np.nan))
    pairs = guided_matches(ref, cur, T, K, radius_px=5.0)
    assert len(pairs) == n
    assert np.array_equal(perm[pairs[:, 1]], pairs[:, 0])


def test_reprojection_information_is_the_gauss_newton_hessian_of_the_edge():
    """Σ JᵀJ / σ² with J the derivative of the pixels with respect to the edge's right perturbation
    ``T_ref_cur exp(δ)`` (finite differences, float64)."""
    rng = np.random.default_rng(1)
    X = np.column_stack([rng.uniform(-1, 1, 30), rng.uniform(-1, 1, 30), rng.uniform(1, 3, 30)])
    T_ref_cur = make_T(cv2.Rodrigues(np.array([0.1, -0.05, 0.2]))[0], np.array([0.1, 0.05, -0.1]))

    def pixels(delta):
        T_cur_ref = inv_T(T_ref_cur @ se3_exp(delta))
        Y = X @ T_cur_ref[:3, :3].T + T_cur_ref[:3, 3]
        return (Y[:, :2] / Y[:, 2:3] * [K.fx, K.fy]).ravel()

    eps = 1e-6
    J = np.column_stack([(pixels(eps * e) - pixels(-eps * e)) / (2 * eps) for e in np.eye(6)])
    T_cur_ref = inv_T(T_ref_cur)
    Y = X @ T_cur_ref[:3, :3].T + T_cur_ref[:3, 3]
    info = reprojection_information(Y, K, 2.0)
    np.testing.assert_allclose(info, J.T @ J / 4.0, rtol=1e-5, atol=1e-6 * np.abs(info).max())
    with pytest.raises(TrackingError):
        reprojection_information(Y[:, :2], K, 1.0)


def test_unroll_features_moves_rolling_shutter_keypoints_to_the_centre_row_time():
    """A camera turning at ω, read out top to bottom in 30 ms: the unrolled keypoints are (to first
    order in the readout) where a global-shutter camera at the centre row's time sees the points."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(2)
    n, H, readout = 300, 240, 0.03
    w = np.radians([40.0, -80.0, 20.0])  # rad/s, body frame
    X = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-0.7, 0.7, n), rng.uniform(1.5, 3.0, n)])
    ideal = X[:, :2] / X[:, 2:3] * [K.fx, K.fy] + [K.cx, K.cy]
    # rolling-shutter image: the row v is taken at dt = (v - cy) / H * readout, by the camera
    # R(dt) = exp(dt ω) (camera to centre-row camera): it sees R(dt)ᵀ X; solve for v by iteration
    v = ideal[:, 1].copy()
    for _ in range(10):
        dt = (v - K.cy) / H * readout
        R = Rotation.from_rotvec(dt[:, None] * w).as_matrix()
        Y = np.einsum("nba,nb->na", R, X)
        uv = Y[:, :2] / Y[:, 2:3] * [K.fx, K.fy] + [K.cx, K.cy]
        v = uv[:, 1]
    feats = OrbFeatures(uv.astype(np.float32), np.zeros((n, 32), np.uint8), Y)
    shift = np.linalg.norm(uv - ideal, axis=1)
    assert shift.max() > 1.5  # the rolling shutter moves points by pixels
    out = unroll_features(feats, w, readout, K, H)
    err = np.linalg.norm(out.keypoints - ideal, axis=1)
    assert err.max() < 0.02 and err.max() < 0.02 * shift.max()
    np.testing.assert_allclose(out.points, X, atol=1e-4)
    assert unroll_features(feats, w, 0.0, K, H) is feats  # global shutter: unchanged


def test_point_grid_finds_the_k_nearest_within_the_radius_as_brute_force_does():
    """PointGrid (the guided matcher's neighbour search) against an exhaustive search: the same
    pairs, grouped by query in increasing order, nearest first, ties broken by the lower point
    index; queries outside the image or not finite have none."""
    from directfusion.slam.orbpnp import PointGrid

    rng = np.random.default_rng(3)
    for trial in range(10):
        P = rng.random((300, 2)) * [320, 240]
        if trial % 2:  # clusters with exact duplicates (ORB keeps one corner at several scales): ties
            P[150:] = P[rng.integers(0, 150, 150)]
        Q = rng.random((200, 2)) * [400, 320] - 40
        Q[:3] = [np.inf, 0], [np.nan, 5], [1e300, 1]
        qi, pj = PointGrid(P, 15.0).nearest(Q, 4)
        assert np.all(np.diff(qi) >= 0)
        got = {}
        for q, p in zip(qi.tolist(), pj.tolist()):
            got.setdefault(q, []).append(p)
        want = {}
        for i, q in enumerate(Q):
            if not np.all(np.isfinite(q)):
                continue
            dx, dy = P[:, 0] - q[0], P[:, 1] - q[1]
            with np.errstate(over="ignore"):  # the query at 1e300
                d2 = dx * dx + dy * dy
            near = np.flatnonzero(d2 <= 15.0 * 15.0)
            near = near[np.lexsort((near, d2[near]))][:4]  # nearest first, the lower index on a tie
            if len(near):
                want[i] = near.tolist()
        assert got == want
        assert len(qi) == sum(len(v) for v in want.values())
    assert PointGrid(np.zeros((0, 2)), 5.0).nearest(Q, 4)[0].size == 0


def _guided_matches_reference(ref, cur, T, K, radius_px=20.0, max_distance=64, ratio=0.9, candidates=8):
    """Plain numpy guided matching (the compiled matcher's reference): brute-force k nearest by
    (squared distance, index), then per ref point the best / second best Hamming distance by
    reductions over its group and one ref point per cur keypoint by a stable sort."""
    has3d = np.flatnonzero(np.isfinite(ref.points[:, 2]))
    if not len(has3d) or len(cur.keypoints) < 2:
        return np.zeros((0, 2), np.int64)
    Y = ref.points[has3d] @ T[:3, :3].T + T[:3, 3]
    front = Y[:, 2] > 0.05
    has3d, Y = has3d[front], Y[front]
    uv = Y[:, :2] / Y[:, 2:3] * [K.fx, K.fy] + [K.cx, K.cy]
    P = cur.keypoints.astype(np.float64)
    qi, cj = [], []
    for a, (x, y) in enumerate(uv):
        dx, dy = P[:, 0] - x, P[:, 1] - y
        d2 = dx * dx + dy * dy
        near = np.flatnonzero(d2 <= radius_px * radius_px)
        near = near[np.lexsort((near, d2[near]))][:candidates]
        qi += [a] * len(near)
        cj += near.tolist()
    qi, cj = np.array(qi, np.int64), np.array(cj, np.int64)
    if not len(qi):
        return np.zeros((0, 2), np.int64)
    a = np.ascontiguousarray(ref.descriptors).view(np.uint64)
    b = np.ascontiguousarray(cur.descriptors).view(np.uint64)
    d = np.bitwise_count(a[has3d[qi]] ^ b[cj]).sum(1, dtype=np.int64)
    first = np.flatnonzero(np.r_[True, qi[1:] != qi[:-1]])
    best = np.minimum.reduceat(d, first)
    g = np.repeat(np.arange(len(first)), np.diff(np.r_[first, len(qi)]))
    is_best = d == best[g]
    second = np.minimum.reduceat(np.where(is_best, 256, d), first)
    tied = np.add.reduceat(is_best.astype(np.int64), first) > 1
    second[tied] = best[tied]
    keep = (best <= max_distance) & (best < ratio * second)
    at = np.flatnonzero(is_best & keep[g])
    if not len(at):
        return np.zeros((0, 2), np.int64)
    q, j, dd = qi[at], cj[at], d[at]
    o = np.argsort(j * 512 + dd, kind="stable")
    q, j = q[o], j[o]
    uniq = np.r_[True, j[1:] != j[:-1]]
    return np.stack([has3d[q[uniq]], j[uniq]], axis=1)


def test_guided_matches_choose_as_the_numpy_reference_with_ties_everywhere():
    """The compiled matcher (grid search + Hamming selection) against the plain numpy reference,
    exactly, on scenes built for ties: cur keypoints are ref points seen again (a few bits off)
    among distractors drawn from a few descriptor prototypes (equal best distances, cur keypoints
    claimed by several ref points), some duplicated (ORB keeps a corner at several scales); ref
    points duplicated (equal claims: the lower index wins), behind the camera or without depth,
    projections off the image."""
    rng = np.random.default_rng(4)
    T = make_T(cv2.Rodrigues(np.array([0.02, -0.03, 0.01]))[0], np.array([0.05, 0.0, -0.02]))
    matched = 0
    for trial in range(12):
        n, m = int(rng.integers(50, 400)), int(rng.integers(2, 400))
        X = np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1, 1, n), rng.uniform(-0.5, 3.0, n)])
        X[rng.random(n) < 0.2, 2] = np.nan
        protos = rng.integers(0, 256, (6, 32), dtype=np.uint8)
        dref = protos[rng.integers(0, 6, n)]
        dref[np.arange(n), rng.integers(0, 32, n)] ^= rng.integers(0, 256, n).astype(np.uint8)
        if trial % 3 == 0:  # ref points twice, same point and descriptor: they claim the same cur keypoint
            to, src = rng.choice(n, n // 3, replace=False), rng.integers(0, n, n // 3)
            X[to], dref[to] = X[src], dref[src]
        seen = rng.choice(n, min(n, m), replace=False)  # the ref points cur sees again
        Y = X[seen] @ T[:3, :3].T + T[:3, 3]
        with np.errstate(invalid="ignore", divide="ignore"):
            kp = Y[:, :2] / Y[:, 2:3] * [K.fx, K.fy] + [K.cx, K.cy] + rng.normal(0, 1.0, (len(seen), 2))
        dcur = dref[seen].copy()
        dcur[np.arange(len(seen)), rng.integers(0, 32, len(seen))] ^= rng.integers(0, 4, len(seen)).astype(np.uint8)
        bad = ~np.all(np.isfinite(kp), axis=1)
        kp[bad] = rng.random((int(bad.sum()), 2)) * [320, 240]  # distractors where a point was not seen
        extra = m - len(seen)
        kp = np.vstack([kp, rng.random((extra, 2)) * [320, 240]]).astype(np.float32)
        dcur = np.vstack([dcur, protos[rng.integers(0, 6, extra)]])
        if trial % 2:  # duplicated keypoints, same descriptor
            dup = rng.integers(0, m, m // 4)
            kp[rng.integers(0, m, m // 4)] = kp[dup]
        ref = OrbFeatures(np.zeros((n, 2), np.float32), dref, X)
        cur = OrbFeatures(kp, dcur, np.full((m, 3), np.nan))
        radius, k, max_d = float(rng.choice([5.0, 20.0, 60.0])), int(rng.integers(1, 10)), int(rng.choice([2, 64]))
        got = guided_matches(ref, cur, T, K, radius_px=radius, max_distance=max_d, candidates=k)
        want = _guided_matches_reference(ref, cur, T, K, radius_px=radius, max_distance=max_d, candidates=k)
        assert got.dtype == np.int64 and np.array_equal(got, want), trial
        matched += len(want)
    assert matched > 300  # the scenes do match (the comparison is not between empty answers)


def _pnp_reference(ref, cur, K, T_guess, gates=(8.0, 4.0, 2.0), min_inliers=30, min_ratio=0.3, min_sigma=0.5):
    """The refinement of pnp_constraint in numpy and OpenCV (the compiled solver's reference):
    the matches within each gate, then cv2.solvePnPRefineLM on them (with criteria tighter than its
    default, which stops at a relative step of FLT_EPSILON); returns (T_cur_ref, inliers,
    information, the last refinement's cost as a function of a pose) or None."""
    pairs = guided_matches(ref, cur, T_guess, K)
    X = ref.points[pairs[:, 0]].astype(np.float64)
    u = cur.keypoints[pairs[:, 1]].astype(np.float64)

    def project(T):
        Y = X @ T[:3, :3].T + T[:3, 3]
        uv = np.full((len(X), 2), np.inf)
        ok = Y[:, 2] > 1e-3
        uv[ok] = Y[ok, :2] / Y[ok, 2:3] * [K.fx, K.fy] + [K.cx, K.cy]
        return Y, uv

    rvec, tvec, T = cv2.Rodrigues(T_guess[:3, :3])[0], T_guess[:3, 3].reshape(3, 1).copy(), T_guess
    tight = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    for gate in gates:
        fit = np.flatnonzero(np.linalg.norm(project(T)[1] - u, axis=1) < gate)
        if len(fit) < min_inliers:
            return None
        rvec, tvec = cv2.solvePnPRefineLM(X[fit], u[fit], K.K, None, rvec, tvec, criteria=tight)
        T = make_T(cv2.Rodrigues(rvec)[0], tvec.reshape(3))
    Y, uv = project(T)
    idx = np.flatnonzero(np.linalg.norm(uv - u, axis=1) < gates[-1])
    if len(idx) < min_inliers or len(idx) < min_ratio * len(pairs):
        return None
    r2 = float(((uv[idx] - u[idx]) ** 2).sum())
    sigma = max(float(np.sqrt(r2 / max(2 * len(idx) - 6, 1))), min_sigma)
    # the cost the last refinement minimised (over the matches within the last gate before it)
    return T, len(idx), reprojection_information(Y[idx], K, sigma), lambda P: float(((project(P)[1][fit] - u[fit]) ** 2).sum())


def test_pnp_refinement_reaches_opencvs_levenberg_marquardt_optimum(views):
    """The compiled gated Levenberg-Marquardt of pnp_constraint against the numpy + OpenCV chain it
    replaces, on synthetic matches with 0.5 px noise and 15 % gross outliers from guesses about
    1-2 cm and 0.3-0.9 deg off, and on the synthetic views (noisy depth, real ORB): the same
    inliers, the same optimum of the same squared reprojection errors, the same information.
    OpenCV's LM stops short of the optimum (its last steps fall below its threshold; up to 1.4e-6 m
    and 4e-5 deg away on these cases, even with the tight criteria); the compiled solver goes on
    while the cost falls, so its cost must be no higher, its pose within 1e-5 m and 1e-3 deg."""
    rng = np.random.default_rng(5)
    n = 250
    cases = []
    for trial in range(6):
        X = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-0.7, 0.7, n), rng.uniform(1.5, 3.0, n)])
        desc = rng.integers(0, 256, (n, 32), dtype=np.uint8)
        T = make_T(cv2.Rodrigues(rng.normal(0, 0.05, 3))[0], rng.normal(0, 0.05, 3))
        Y = X @ T[:3, :3].T + T[:3, 3]
        uv = Y[:, :2] / Y[:, 2:3] * [K.fx, K.fy] + [K.cx, K.cy] + rng.normal(0, 0.5, (n, 2))
        bad = rng.random(n) < 0.15
        uv[bad] += rng.uniform(3, 6, (int(bad.sum()), 2)) * rng.choice([-1, 1], (int(bad.sum()), 2))
        ref = OrbFeatures(np.zeros((n, 2), np.float32), desc, X)
        cur = OrbFeatures(uv.astype(np.float32), desc, np.full((n, 3), np.nan))
        scale = 1 + trial % 3
        guess = se3_exp(np.r_[rng.normal(0, 0.005 * scale, 3), np.radians(rng.normal(0, 0.3 * scale, 3))]) @ T
        cases.append((ref, cur, K, guess))
    feats, poses, Kv = views
    for a, b in ((0, 1), (1, 2), (0, 2)):
        guess = se3_exp(np.array([0.01, -0.008, 0.005, 0.004, -0.006, 0.003])) @ inv_T(poses[b]) @ poses[a]
        cases.append((feats[a], feats[b], Kv, guess))
    for ref, cur, Kc, guess in cases:
        pc, want = pnp_constraint(ref, cur, Kc, guess), _pnp_reference(ref, cur, Kc, guess)
        assert pc is not None and want is not None
        T_ref, inliers, info, cost = want
        assert pc.inliers == inliers
        assert cost(inv_T(pc.T_ref_cur)) <= cost(T_ref) * (1 + 1e-12)
        dt, dr = pose_delta(pc.T_ref_cur @ T_ref)
        assert dt < 1e-5 and dr < 1e-3, (dt, dr)
        np.testing.assert_allclose(pc.information, info, rtol=1e-4, atol=1e-9 * np.abs(info).max())


def test_the_refinements_rotation_update_is_exp6s_bit_for_bit():
    """The compiled solver writes geometry.exp6's rotation out (the core has no numba): it must stay
    the same map, to the bit, across the small-angle series and the closed form."""
    rng = np.random.default_rng(11)
    R0 = so3_exp(rng.normal(size=3))
    t0 = rng.normal(size=3)
    for theta in np.concatenate([np.geomspace(1e-9, np.pi, 60), [0.0, 1e-4, 1e-4 * (1 + 1e-12)]]):
        axis = rng.normal(size=3)
        w = axis / np.linalg.norm(axis) * theta
        d = np.concatenate([rng.normal(size=3), w])
        R, t = orbpnp._apply_left(R0.copy(), t0.copy(), d)
        E = exp6(np.concatenate([np.zeros(3), w]))[:3, :3]
        np.testing.assert_array_equal(R, _matmul_rows(E, R0))
        np.testing.assert_array_equal(t, _matmul_rows(E, t0[:, None])[:, 0] + d[:3])


def _matmul_rows(E, M):
    """``E @ M`` summed left to right per entry, as the kernel sums (numpy's matmul may use FMA)."""
    out = np.empty(M.shape)
    for r in range(3):
        for c in range(M.shape[1]):
            out[r, c] = E[r, 0] * M[0, c] + E[r, 1] * M[1, c] + E[r, 2] * M[2, c]
    return out

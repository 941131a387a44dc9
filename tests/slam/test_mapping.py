"""Local mapping: the fast pose-graph solver, the thread-safe MapGraph and the LocalMapper."""

from __future__ import annotations

import copy
import threading

import numpy as np
import pytest

from directfusion.config import ConfigError, from_mapping
from directfusion.geometry import inv_T, make_T, se3_exp, so3_exp
from directfusion.slam.mapping import (ConstraintGate, ConstraintNoise, KeyframeRecord, LocalMapper, MapGraph,
                                       MappingConfig, information)
from directfusion.slam.optimize import edge_residuals, optimize_pose_graph
from directfusion.slam.posegraph import PoseGraph
from directfusion.geometry import pose_delta


def _circle(n: int, radius: float = 1.0) -> list[np.ndarray]:
    out = []
    for k in range(n):
        a = 2 * np.pi * k / n
        out.append(make_T(so3_exp([0.0, -a, 0.0]), [radius * np.cos(a), 0.0, radius * np.sin(a)]))
    return out


def _noisy_graph(n: int = 30, seed: int = 0, wrong_loop: bool = False) -> tuple[PoseGraph, list[np.ndarray]]:
    """A circle of poses: biased noisy odometry, a few local edges, a loop edge (optionally a wrong one)."""
    rng = np.random.default_rng(seed)
    truth = _circle(n)
    g = PoseGraph()
    est = [truth[0]]
    g.add_node(0, truth[0])
    for k in range(1, n):
        Z = inv_T(truth[k - 1]) @ truth[k] @ se3_exp(np.concatenate([rng.normal(0, 0.003, 3),
                                                                     rng.normal(0, 0.003, 3) + [0, 0.01, 0]]))
        est.append(est[-1] @ Z)
        g.add_node(k, est[-1])
        g.add_edge(k - 1, k, Z, information(0.01, 0.5))
    for k in range(2, n, 3):
        Z = inv_T(truth[k - 2]) @ truth[k] @ se3_exp(rng.normal(0, 0.002, 6))
        g.add_edge(k - 2, k, Z, information(0.01, 0.5), "local", robust=True)
    g.add_edge(n - 1, 0, inv_T(truth[n - 1]) @ truth[0], information(0.005, 0.2), "loop", robust=True)
    if wrong_loop:
        g.add_edge(n // 2, 0, make_T(so3_exp([0, 1.0, 0]), [0.5, 0.2, -0.3]), information(0.005, 0.2), "loop", robust=True)
    return g, truth


def test_analytic_solver_reaches_the_scipy_optimum():
    g, _ = _noisy_graph()
    ref = copy.deepcopy(g)
    res_ref = ref.optimize(loop_scale=3.0, max_iterations=500)
    res = optimize_pose_graph(g, loop_scale=3.0, iterations=50)
    assert res.final_cost < 0.5 * res.initial_cost
    assert res.final_cost == pytest.approx(res_ref.final_cost, rel=1e-4)
    for k in g.nodes:
        dt, dr = pose_delta(inv_T(res_ref.poses[k]) @ res.poses[k])
        assert dt < 1e-5 and dr < 1e-4
    np.testing.assert_allclose(res.poses[0], ref.nodes[0], atol=1e-12)  # gauge: first node fixed


def test_sparse_and_dense_normal_equations_agree(monkeypatch):
    import directfusion.slam.optimize as opt

    g, _ = _noisy_graph(n=50)  # 294 unknowns: the sparse path
    dense = copy.deepcopy(g)
    monkeypatch.setattr(opt, "_DENSE_MAX", 10_000)
    r_dense = optimize_pose_graph(dense, loop_scale=3.0)
    monkeypatch.setattr(opt, "_DENSE_MAX", 0)
    r_sparse = optimize_pose_graph(g, loop_scale=3.0)
    assert r_sparse.final_cost == pytest.approx(r_dense.final_cost, rel=1e-6)
    for k in g.nodes:
        np.testing.assert_allclose(r_sparse.poses[k], r_dense.poses[k], atol=1e-7)


def _edge_blocks_reference(Ti, Tj, r, rw, L, w):
    """Plain numpy edge blocks of the normal equations (the compiled _edge_blocks' reference):
    Jⱼ = L (I + ½ ad(r)), Jᵢ = -Jⱼ Ad(Tⱼ⁻¹ Tᵢ), then w Jᵀ J and w Jᵀ r̃ by stacked products."""
    from directfusion.geometry import hat

    E = len(r)
    Jr = np.zeros((E, 6, 6))
    Jr[:, :3, :3] = Jr[:, 3:, 3:] = hat(0.5 * r[:, 3:])
    Jr[:, :3, 3:] = hat(0.5 * r[:, :3])
    Jr[:, np.arange(6), np.arange(6)] += 1.0
    T = np.linalg.inv(Tj) @ Ti
    R, t = T[:, :3, :3], T[:, :3, 3]
    Ad = np.zeros((E, 6, 6))
    Ad[:, :3, :3] = Ad[:, 3:, 3:] = R
    Ad[:, :3, 3:] = hat(t) @ R
    Jj = L @ Jr
    Ji = -(Jj @ Ad)
    JiwT = (Ji * w[:, None, None]).transpose(0, 2, 1)
    JjwT = (Jj * w[:, None, None]).transpose(0, 2, 1)
    return (JiwT @ Ji, JjwT @ Jj, JiwT @ Jj, (JiwT @ rw[:, :, None])[:, :, 0], (JjwT @ rw[:, :, None])[:, :, 0]), Ji, Jj


def test_edge_blocks_match_the_numpy_reference_and_finite_differences():
    """The compiled normal-equation blocks against the numpy products they replace (to rounding:
    1e-12 of the block's scale, the sums run in another order), and the Jacobians they are made
    of (first-order inverse right Jacobian) against central differences of the residual."""
    from directfusion.slam.optimize import _edge_blocks

    rng = np.random.default_rng(3)
    E = 20
    Ti = se3_exp(rng.normal(0, 0.5, (E, 6)))
    Tj = se3_exp(rng.normal(0, 0.5, (E, 6)))
    Z = np.linalg.inv(Ti) @ Tj @ se3_exp(rng.normal(0, 0.02, (E, 6)))  # near the optimum: small residual
    Zinv = np.linalg.inv(Z)
    A = rng.normal(0, 1, (E, 6, 6))
    L = np.ascontiguousarray(np.linalg.cholesky(A @ A.transpose(0, 2, 1) + 6 * np.eye(6)).transpose(0, 2, 1))
    w = rng.uniform(0.1, 1.0, E)
    r = edge_residuals(Ti, Tj, Zinv)
    rw = np.ascontiguousarray((L @ r[:, :, None])[:, :, 0])
    got = _edge_blocks(Ti, Tj, r, rw, L, w)
    want, Ji, Jj = _edge_blocks_reference(Ti, Tj, r, rw, L, w)
    for g_, w_ in zip(got, want):
        np.testing.assert_allclose(g_, w_, rtol=0, atol=1e-12 * np.abs(w_).max())
    h = 1e-6
    for e in range(3):
        for k in range(6):
            d = np.zeros(6)
            d[k] = h
            fd_j = (edge_residuals(Ti[e:e + 1], (Tj[e] @ se3_exp(d))[None], Zinv[e:e + 1])
                    - edge_residuals(Ti[e:e + 1], (Tj[e] @ se3_exp(-d))[None], Zinv[e:e + 1]))[0] / (2 * h)
            fd_i = (edge_residuals((Ti[e] @ se3_exp(d))[None], Tj[e:e + 1], Zinv[e:e + 1])
                    - edge_residuals((Ti[e] @ se3_exp(-d))[None], Tj[e:e + 1], Zinv[e:e + 1]))[0] / (2 * h)
            np.testing.assert_allclose(Jj[e][:, k], L[e] @ fd_j, atol=2e-4 * np.abs(L[e]).max())  # first order in |r| ~ 0.03
            np.testing.assert_allclose(Ji[e][:, k], L[e] @ fd_i, atol=2e-4 * np.abs(L[e]).max())


def test_window_optimisation_moves_only_free_nodes():
    g, _ = _noisy_graph()
    before = {k: v.copy() for k, v in g.nodes.items()}
    free = list(range(20, 30))
    res = optimize_pose_graph(g, free=free, loop_scale=3.0)
    for k in g.nodes:
        if k in free:
            continue
        np.testing.assert_array_equal(g.nodes[k], before[k])
    assert any(not np.allclose(g.nodes[k], before[k]) for k in free)
    assert all(e[0] in free or e[1] in free for e in res.edge_errors)


def test_robust_loss_limits_a_wrong_loop_closure():
    def worst(wrong: bool) -> float:
        g, truth = _noisy_graph(wrong_loop=wrong)
        res = optimize_pose_graph(g, loop_scale=3.0, iterations=50)
        return max(np.linalg.norm(res.poses[k][:3, 3] - truth[k][:3, 3]) for k in g.nodes)

    good, with_wrong = worst(False), worst(True)
    assert good < 0.03
    assert with_wrong < good + 0.005  # the wrong edge (0.6 m, 57 deg off) does not drag the graph


def test_map_graph_places_keyframes_after_their_parent_and_versions_changes():
    mg = MapGraph()
    T0 = make_T(so3_exp([0.1, 0.2, 0.0]), [1.0, 0.0, 0.5])
    Z = make_T(so3_exp([0.0, 0.05, 0.0]), [0.02, 0.0, 0.01])
    mg.add_keyframe(0, -1, np.eye(4), T0, None)
    p1 = mg.add_keyframe(1, 0, Z, np.eye(4), information(0.01, 0.5))  # tracker pose ignored: parent known
    np.testing.assert_allclose(p1, T0 @ Z, atol=1e-12)
    assert mg.edge_counts() == {"odometry": 1}
    moved, v = mg.changed_since(0)
    assert moved == {} and v == 0
    mg.add_keyframe(2, 1, Z, np.eye(4), information(0.01, 0.5))
    mg.add_edge(0, 2, Z @ Z @ se3_exp(np.array([0.01, 0, 0, 0, 0, 0])), information(0.01, 0.5), "local")
    mg.optimize(free=[0, 1, 2])  # 0 is the gauge and stays
    moved, v = mg.changed_since(0)
    assert v == 1 and set(moved) == {1, 2}
    np.testing.assert_array_equal(mg.pose(0), T0)
    assert mg.log[-1]["kind"] == "local" and mg.log[-1]["moved"] == 2
    with pytest.raises(Exception, match="already"):
        mg.add_keyframe(2, 1, Z, np.eye(4), None)


def test_keyframes_inserted_during_an_optimisation_move_with_their_parent(monkeypatch):
    import directfusion.slam.mapping as mapping

    mg = MapGraph()
    Z = make_T(np.eye(3), [0.1, 0.0, 0.0])
    mg.add_keyframe(0, -1, np.eye(4), np.eye(4), None)
    mg.add_keyframe(1, 0, Z, np.eye(4), information(0.01, 0.5))
    # a measurement that pulls keyframe 1 by 5 cm
    mg.add_edge(0, 1, make_T(np.eye(3), [0.15, 0.0, 0.0]), information(0.001, 0.5), "loop")
    real = mapping.optimize_pose_graph

    def during(graph, **kw):
        mg.add_keyframe(2, 1, Z, np.eye(4), information(0.01, 0.5))  # the tracker, meanwhile
        return real(graph, **kw)

    monkeypatch.setattr(mapping, "optimize_pose_graph", during)
    mg.optimize(kind="loop")
    p1, p2 = mg.pose(1), mg.pose(2)
    assert p1[0, 3] > 0.14  # moved toward the measurement
    np.testing.assert_allclose(p2, p1 @ Z, atol=1e-9)  # the new keyframe moved with its parent
    moved, _ = mg.changed_since(0)
    assert set(moved) == {1, 2} and mg.loop_version == mg.version


def test_map_graph_is_safe_under_concurrent_insertion():
    mg = MapGraph()
    mg.add_keyframe(0, -1, np.eye(4), np.eye(4), None)
    Z = make_T(so3_exp([0, 0.01, 0]), [0.01, 0, 0])
    stop = threading.Event()

    def inserter():
        k = 1
        while not stop.is_set() and k < 400:
            mg.add_keyframe(k, k - 1, Z, np.eye(4), information(0.01, 0.5))
            if k > 3:
                mg.add_edge(k - 3, k, Z @ Z @ Z, information(0.01, 0.5), "local")
            k += 1

    t = threading.Thread(target=inserter)
    t.start()
    for _ in range(20):
        mg.optimize(kind="local")
    stop.set()
    t.join()
    n = len(mg)
    P = mg.poses()
    for k in range(1, n):  # consistent chain: every relative pose is still Z
        dt, dr = pose_delta(inv_T(inv_T(P[k - 1]) @ P[k]) @ Z)
        assert dt < 1e-6 and dr < 1e-5


def _synthetic_keyframes(n: int = 6, step_deg: float = 3.0):
    """Keyframes of a small synthetic scene prepared as the tracker does (records + true poses)."""
    from directfusion.fixtures import SyntheticCapture
    from directfusion.fixtures.captures import registered_rig
    from directfusion.rig import Rig
    from directfusion.slam.keyframe import build_levels
    from directfusion.slam.tracker import Tracker, TrackerConfig

    base = registered_rig()
    rig = Rig({"rgb": base.color.scaled(0.5)}, depth_camera="rgb", color_camera="rgb", depth_scale=base.depth_scale)
    cap = SyntheticCapture(seed=1, form="registered", rig=rig, frames=60)
    c = TrackerConfig()
    tracker = Tracker(rig, c)
    recs, truth = [], []
    T0 = cap.groundtruth.poses[0]
    for i in range(0, 60, 4)[:n]:
        f = cap.frame(i)
        prep = tracker.prepare(f.color, f.depth, f.depth_scale)
        levels = build_levels(prep.pyramid, c.points_per_level, c.min_gradient, c.min_depth, c.max_depth,
                              c.geometric_levels)
        T = inv_T(T0) @ cap.groundtruth.poses[i]
        recs.append(KeyframeRecord(len(recs), i, f.timestamp, len(recs) - 1, np.eye(4), levels=levels,
                                   pyramid=prep.pyramid, loop_level=levels[-1], median_depth=levels[1].median_depth))
        truth.append(T)
    return recs, truth, tracker


def test_local_mapper_constrains_nearby_keyframes_and_removes_odometry_error():
    recs, truth, tracker = _synthetic_keyframes()
    mg = MapGraph()
    cfg = MappingConfig(window=4)
    lm = LocalMapper(mg, cfg, tracker.options)
    rng = np.random.default_rng(5)
    chain = [truth[0]]
    for k, r in enumerate(recs):
        if k == 0:
            mg.add_keyframe(0, -1, np.eye(4), truth[0], None)
        else:  # odometry with a 1 cm / 0.5 deg error per step
            Z = inv_T(truth[k - 1]) @ truth[k] @ se3_exp(np.concatenate([rng.normal(0, 0.01, 3), rng.normal(0, 0.009, 3)]))
            r.T_parent_kf = Z
            chain.append(chain[-1] @ Z)
            mg.add_keyframe(k, k - 1, Z, np.eye(4), cfg.information())
        lm.process(r)
    counts = mg.edge_counts()
    assert counts["local"] >= len(recs) - 2
    P = mg.poses()
    err = np.array([np.linalg.norm((inv_T(truth[k]) @ P[k])[:3, 3]) for k in sorted(P)])
    err_chain = np.array([np.linalg.norm((inv_T(truth[k]) @ chain[k])[:3, 3]) for k in range(len(recs))])
    assert np.sqrt((err ** 2).mean()) < 0.5 * np.sqrt((err_chain ** 2).mean()), (err, err_chain)
    # keyframes that left the window keep only their coarsest level
    assert recs[0].levels is None and recs[0].pyramid is None and recs[0].loop_level is not None
    assert recs[-1].levels is not None
    assert all(s["ms"] > 0 for s in lm.stats)


def test_mapping_strategy_is_chosen_for_the_camera_shutter():
    """``auto`` follows the camera: ORB + PnP constraints for a rolling shutter, direct constraints
    only for a global one; an explicit strategy and given values always win."""
    from directfusion.slam.mapping import STRATEGIES

    rolling = MappingConfig().resolved(0.025)
    assert rolling.strategy == "rolling-shutter"
    assert (rolling.orb_neighbours, rolling.neighbours, rolling.optimise_iterations) == (4, 4, 3)
    glob = MappingConfig().resolved(0.0)
    assert glob.strategy == "global-shutter"
    assert (glob.orb_neighbours, glob.neighbours, glob.optimise_iterations) == (0, 8, 5)
    for name, values in STRATEGIES.items():
        r = MappingConfig(strategy=name).resolved(0.025 if name == "global-shutter" else 0.0)  # the config wins
        assert r.strategy == name and all(getattr(r, k) == v for k, v in values.items())
    forced = MappingConfig(strategy="global-shutter", neighbours=6).resolved(0.025)
    assert (forced.orb_neighbours, forced.neighbours) == (0, 6)
    assert MappingConfig(orb_neighbours=2).resolved(0.03).orb_neighbours == 2
    assert rolling.resolved(0.0) == rolling  # resolving twice changes nothing
    with pytest.raises(ConfigError, match=r"^strategy: expected one of auto, rolling-shutter, global-shutter, got 'fast'$"):
        MappingConfig(strategy="fast")
    with pytest.raises(ConfigError, match=r"^optimise_iterations: expected an integer >= 1, got 0$"):
        MappingConfig(optimise_iterations=0)
    with pytest.raises(ConfigError, match=r"^sigma_translation: expected a number > 0"):
        MappingConfig(noise=ConstraintNoise(sigma_translation=0))


def test_the_constraint_gate_accepts_converged_small_corrections_only():
    from types import SimpleNamespace as Res

    g = ConstraintGate()
    assert (g.min_inlier_share, g.max_correction_m, g.max_correction_deg) == (0.5, 0.1, 5.0)  # local mapping's
    assert g.converged(Res(finite=True, inlier_share=0.5)) and g.converged(Res(finite=True, inlier_share=0.9))
    assert not g.converged(Res(finite=True, inlier_share=0.49)) and not g.converged(Res(finite=False, inlier_share=1.0))
    assert g.admits(0.1, 5.0) and g.admits(0.0, 0.0)  # the bounds themselves are inside
    assert not g.admits(0.1001, 0.0) and not g.admits(0.0, 5.01)
    with pytest.raises(ConfigError, match=r"^min_inlier_share: expected a number in \[0, 1\], got 1\.5$"):
        ConstraintGate(min_inlier_share=1.5)
    with pytest.raises(ConfigError, match=r"^mapping\.gate\.max_correction_deg: expected a number > 0, got 0\.0$"):
        from_mapping(MappingConfig, {"gate": {"max_correction_deg": 0}}, "mapping")


def test_an_earlier_mapping_section_with_flat_gate_options_still_loads(caplog):
    old = {"min_inlier_share": 0.6, "max_correction_m": 0.1, "max_correction_deg": 4.0, "window": 20}
    with caplog.at_level("WARNING", logger="directfusion.config"):
        cfg = from_mapping(MappingConfig, old, "mapping")
    assert cfg == MappingConfig(window=20, gate=ConstraintGate(min_inlier_share=0.6, max_correction_deg=4.0))
    assert caplog.records[0].getMessage() == (
        "mapping: options of an earlier layout read in their new places: min_inlier_share -> gate.min_inlier_share, "
        "max_correction_m -> gate.max_correction_m, max_correction_deg -> gate.max_correction_deg")
    with pytest.raises(ConfigError, match=r"^mapping\.max_correction_m: given twice, also as mapping\.gate\.max_correction_m"):
        from_mapping(MappingConfig, {"max_correction_m": 0.1, "gate": {"max_correction_m": 0.2}}, "mapping")


def test_keyframe_features_do_not_depend_on_who_asks():
    """A record's ORB features are made once, as its spec says, whichever thread asks first."""
    from directfusion.camera import Intrinsics
    from directfusion.slam.mapping import KeyframeFeatures

    rng = np.random.default_rng(3)
    gray = (rng.random((120, 160)) * 255).astype(np.uint8)
    gray = np.kron(gray[::8, ::8], np.ones((8, 8), np.uint8))  # blocky texture: corners to find
    depth = np.full(gray.shape, 1.5, np.float32)
    K = Intrinsics(160, 120, 150.0, 150.0, 80.0, 60.0)
    spec = KeyframeFeatures(K, n_features=200, readout_s=0.0)
    assert KeyframeRecord(0, 0, 0.0, -1, np.eye(4), gray8=gray, depth=depth).ensure_orb() is None  # no spec: none
    rec = KeyframeRecord(0, 0, 0.0, -1, np.eye(4), gray8=lambda: gray, depth=depth, features=spec)
    got = []
    threads = [threading.Thread(target=lambda: got.append(rec.ensure_orb())) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(got) == 4 and all(g is got[0] for g in got) and got[0] is not None
    assert 0 < len(got[0].keypoints) <= 200
    alone = KeyframeRecord(1, 0, 0.0, -1, np.eye(4), gray8=gray, depth=depth, features=spec).ensure_orb()
    np.testing.assert_array_equal(alone.keypoints, got[0].keypoints)



import numpy as np
import pytest

from directfusion.geometry import inv_T, make_T, se3_exp, so3_exp
from directfusion.slam.posegraph import PoseGraph


def _circle(n: int, radius: float = 1.0) -> list[np.ndarray]:
    """Poses on a circle, each turned to face along the path (a closed loop)."""
    out = []
    for k in range(n):
        a = 2 * np.pi * k / n
        out.append(make_T(so3_exp([0.0, -a, 0.0]), [radius * np.cos(a), 0.0, radius * np.sin(a)]))
    return out


def test_single_edge_moves_free_node_onto_measurement():
    g = PoseGraph()
    T0 = make_T(so3_exp([0.1, 0.2, 0.3]), [1.0, 2.0, 3.0])
    Z = make_T(so3_exp([0.0, 0.3, 0.0]), [0.5, 0.0, 0.1])
    g.add_node(0, T0)
    g.add_node(1, T0 @ se3_exp(np.array([0.1, -0.05, 0.02, 0.05, 0.0, -0.04])))  # perturbed start
    g.add_edge(0, 1, Z, 100.0)
    res = g.optimize()
    np.testing.assert_allclose(res.poses[0], T0, atol=1e-12)  # fixed gauge node untouched
    np.testing.assert_allclose(res.poses[1], T0 @ Z, atol=1e-8)
    assert res.final_cost < 1e-12 < res.initial_cost


def test_loop_closure_removes_drift():
    rng = np.random.default_rng(0)
    truth = _circle(24)
    # odometry with a small systematic yaw bias + noise, chained: drift grows around the loop
    est = [truth[0]]
    g = PoseGraph()
    g.add_node(0, truth[0])
    for k in range(1, len(truth)):
        Z_true = inv_T(truth[k - 1]) @ truth[k]
        noise = np.concatenate([rng.normal(0, 0.002, 3), rng.normal(0, 0.002, 3) + [0, 0.01, 0]])
        Z = Z_true @ se3_exp(noise)
        est.append(est[-1] @ Z)
        g.add_node(k, est[-1])
        g.add_edge(k - 1, k, Z, np.diag([1e4] * 3 + [1e4] * 3))
    drift_before = np.linalg.norm(est[-1][:3, 3] - truth[-1][:3, 3])
    g.add_edge(len(truth) - 1, 0, inv_T(truth[-1]) @ truth[0], np.diag([1e5] * 6), kind="loop", robust=True)
    res = g.optimize(loop_scale=10.0)
    err_after = max(np.linalg.norm(res.poses[k][:3, 3] - truth[k][:3, 3]) for k in range(len(truth)))
    assert drift_before > 0.1
    assert err_after < 0.25 * drift_before
    loop_err = [e for e in res.edge_errors if e[2] == "loop"][0]
    assert loop_err[3] < 0.01 and loop_err[4] < 0.5


def test_wrong_loop_closure_is_downweighted_by_robust_loss():
    truth = _circle(12)
    g = PoseGraph()
    for k, T in enumerate(truth):
        g.add_node(k, T)
    for k in range(1, len(truth)):
        g.add_edge(k - 1, k, inv_T(truth[k - 1]) @ truth[k], 1e4)
    bad = make_T(np.eye(3), [0.8, 0.0, 0.0])  # grossly wrong loop measurement
    g.add_edge(len(truth) - 1, 0, bad, 1e4, kind="loop", robust=True)
    res = g.optimize(loop_scale=1.0)
    worst = max(np.linalg.norm(res.poses[k][:3, 3] - truth[k][:3, 3]) for k in range(len(truth)))
    assert worst < 0.05


def test_residuals_are_zero_on_consistent_graph_and_information_whitens():
    truth = _circle(5)
    g = PoseGraph()
    for k, T in enumerate(truth):
        g.add_node(k, T)
    for k in range(1, 5):
        g.add_edge(k - 1, k, inv_T(truth[k - 1]) @ truth[k], np.diag([4.0] * 6))
    np.testing.assert_allclose(g.residuals(), 0, atol=1e-12)
    # one node displaced by 1 cm along x: whitened residual = sqrt(4) * error
    moved = dict(g.nodes)
    moved[4] = moved[4] @ make_T(np.eye(3), [0.01, 0, 0])
    r = g.residuals(moved)
    assert r[-1, 0] == pytest.approx(0.02, rel=1e-6)


def test_unknown_node_and_bad_information_rejected():
    g = PoseGraph()
    g.add_node(0, np.eye(4))
    with pytest.raises(KeyError):
        g.add_edge(0, 1, np.eye(4))
    g.add_node(1, np.eye(4))
    with pytest.raises(ValueError):
        g.add_edge(0, 1, np.eye(4), np.eye(3))

"""Poses, rotations, quaternions and the SO(3)/SE(3) exp/log maps (numpy batched, single-vector, torch)
against each other, scipy, kornia and the matrix exponential (translation first)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from directfusion.geometry import (
    KEEP_EXACT_TOL,
    NonRigidError,
    R_to_quat,
    adjoint,
    as_rigid,
    exp6,
    hat,
    inv_T,
    log6,
    make_T,
    nearest_rotation,
    orthonormalise,
    pose_delta,
    quat_to_R,
    rotation_angle_deg,
    se3_exp,
    se3_exp_torch,
    se3_log,
    so3_exp,
    so3_left_jacobian,
    so3_log,
    transform_points,
)
from directfusion.errors import DirectFusionError

RNG = np.random.default_rng(0)


def random_xi(n, max_angle=np.pi * 0.999, rng=RNG):
    w = rng.normal(size=(n, 3))
    w = w / np.linalg.norm(w, axis=1, keepdims=True) * rng.uniform(0, max_angle, (n, 1))
    v = rng.normal(size=(n, 3))
    return np.concatenate([v, w], axis=1)


def test_make_T_inv_T_and_transform_points():
    R = Rotation.random(5, random_state=1).as_matrix()
    t = RNG.normal(size=(5, 3))
    T = make_T(R, t)
    assert T.shape == (5, 4, 4) and T.dtype == np.float64
    np.testing.assert_array_equal(T[:, 3], np.tile([0, 0, 0, 1.0], (5, 1)))
    np.testing.assert_allclose(inv_T(T) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-14)
    np.testing.assert_allclose(inv_T(T), np.linalg.inv(T), atol=1e-13)
    p = RNG.normal(size=(7, 3))
    np.testing.assert_allclose(transform_points(T[0], p), (T[0] @ np.c_[p, np.ones(7)].T).T[:, :3], atol=1e-14)
    # composition convention: T_a_c = T_a_b @ T_b_c
    T_ab, T_bc = T[1], T[2]
    np.testing.assert_allclose(transform_points(T_ab @ T_bc, p), transform_points(T_ab, transform_points(T_bc, p)), atol=1e-13)


def test_hat_is_the_cross_product():
    w, x = RNG.normal(size=(4, 3)), RNG.normal(size=(4, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", hat(w), x), np.cross(w, x), atol=1e-14)


def test_so3_exp_log_against_scipy():
    xi = random_xi(200)
    w = xi[:, 3:]
    R = so3_exp(w)
    np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(so3_log(R), Rotation.from_matrix(R).as_rotvec(), atol=1e-9)
    np.testing.assert_allclose(rotation_angle_deg(R), np.degrees(np.linalg.norm(w, axis=1)), atol=1e-8)


def test_so3_near_zero_and_near_pi():
    for angle in (0.0, 1e-12, 1e-8, 1e-5, 1e-3):
        w = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]) * angle
        np.testing.assert_allclose(so3_log(so3_exp(w)), w, atol=1e-15 + 1e-9 * angle)
    for eps in (1e-3, 1e-6, 1e-9):
        axis = np.array([1.0, 2.0, -2.0]) / 3.0
        w = axis * (np.pi - eps)
        R = so3_exp(w)
        back = so3_log(R)
        np.testing.assert_allclose(so3_exp(back), R, atol=1e-9)
        assert np.linalg.norm(back) == pytest.approx(np.pi - eps, abs=1e-7)
    R_pi = Rotation.from_rotvec([0, 0, np.pi]).as_matrix()
    assert rotation_angle_deg(R_pi) == pytest.approx(180.0)


def test_se3_exp_log_round_trip():
    xi = random_xi(300)
    T = se3_exp(xi)
    assert T.shape == (300, 4, 4)
    np.testing.assert_allclose(T[:, :3, :3] @ np.swapaxes(T[:, :3, :3], 1, 2), np.broadcast_to(np.eye(3), (300, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(se3_log(T), xi, atol=1e-8)
    small = xi * 1e-6
    np.testing.assert_allclose(se3_log(se3_exp(small)), small, atol=1e-15)
    np.testing.assert_allclose(se3_exp(np.zeros(6)), np.eye(4), atol=0)


def test_se3_matches_kornia_translation_first():
    from kornia.geometry.liegroup import Se3

    xi = random_xi(50, max_angle=3.0)
    ours = se3_exp(xi)
    theirs = Se3.exp(torch.from_numpy(xi)).matrix().detach().numpy()
    np.testing.assert_allclose(ours, theirs, atol=1e-10)
    log_k = Se3.exp(torch.from_numpy(xi)).log().detach().numpy()
    np.testing.assert_allclose(se3_log(ours), log_k, atol=1e-8)
    # the order really is (v, w): a pure translation increment moves the origin by v
    T = se3_exp(np.array([0.1, 0.2, 0.3, 0, 0, 0]))
    np.testing.assert_allclose(T[:3, 3], [0.1, 0.2, 0.3]) and np.testing.assert_allclose(T[:3, :3], np.eye(3))


def test_se3_exp_matches_the_matrix_exponential():
    from scipy.linalg import expm

    for xi in random_xi(10, max_angle=2.5):
        X = np.zeros((4, 4))
        X[:3, :3] = hat(xi[3:])
        X[:3, 3] = xi[:3]
        np.testing.assert_allclose(se3_exp(xi), expm(X), atol=1e-11)


def test_se3_exp_gradient_matches_finite_differences_float64():
    """d exp(ξ)/dξ at 0 is the se(3) generator basis, translation first (what the tracker uses)."""
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)

    def f(x):
        return se3_exp_torch(x[None])[0].reshape(-1)

    assert torch.autograd.gradcheck(f, (xi,), eps=1e-6, atol=1e-8)
    h = 1e-7
    J = np.stack([(se3_exp(h * e) - se3_exp(-h * e)).reshape(-1) / (2 * h) for e in np.eye(6)], axis=1)
    G = torch.autograd.functional.jacobian(f, xi.detach()).numpy()
    np.testing.assert_allclose(J, G, atol=1e-8)
    # generators: translation columns first
    np.testing.assert_allclose(J.reshape(4, 4, 6)[:3, 3, :3], np.eye(3), atol=1e-8)
    np.testing.assert_allclose(J.reshape(4, 4, 6)[:3, :3, 3], hat(np.array([1.0, 0, 0])), atol=1e-8)


def test_quaternions_are_hamilton_xyzw_like_scipy():
    R = Rotation.random(500, random_state=2)
    q_sp = R.as_quat()  # scipy: (x, y, z, w), Hamilton
    q_sp = q_sp * np.where(q_sp[:, 3:] < 0, -1, 1)
    np.testing.assert_allclose(R_to_quat(R.as_matrix()), q_sp, atol=1e-12)
    np.testing.assert_allclose(quat_to_R(q_sp), R.as_matrix(), atol=1e-12)
    # a 90 degree turn about z: q = (0, 0, sin 45, cos 45), x -> y
    q = np.array([0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    np.testing.assert_allclose(quat_to_R(q) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    # R_to_quat picks w >= 0 and is stable for the 180 degree rotations (w = 0)
    for axis in np.eye(3):
        Rm = Rotation.from_rotvec(axis * np.pi).as_matrix()
        q = R_to_quat(Rm)
        assert q[3] == pytest.approx(0, abs=1e-12) and np.allclose(quat_to_R(q), Rm, atol=1e-12)
    # unnormalised input is normalised
    np.testing.assert_allclose(quat_to_R(2 * q_sp[0]), R[0].as_matrix(), atol=1e-12)


def test_nearest_rotation_and_as_rigid_on_printed_rotations():
    # the seed paper's RGB|left rotation (printed with 6 decimals, 3.4e-3 from a rotation)
    R_paper = np.array([[0.999983, -0.002377, -0.005385], [-0.002388, 0.999995, 0.002101], [0.005380, -0.002114, 0.999983]])
    T = as_rigid(make_T(R_paper, [0.014668, 0.0000698, -0.000152]), "paper")
    R = T[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
    assert np.linalg.norm(R - R_paper) == pytest.approx(0.0034, abs=2e-4)
    np.testing.assert_allclose(nearest_rotation(R_paper), R, atol=1e-15)
    # a matrix already (nearly) a rotation, as librealsense's float32 extrinsics, is kept bit for bit
    R32 = Rotation.from_rotvec([0.01, -0.02, 0.03]).as_matrix().astype(np.float32).astype(np.float64)
    assert np.linalg.norm(nearest_rotation(R32) - R32) < KEEP_EXACT_TOL
    assert np.array_equal(as_rigid(make_T(R32, [1, 2, 3]))[:3, :3], R32)


@pytest.mark.parametrize(
    "M,what",
    [
        (np.diag([1.1, 1.0, 1.0, 1.0]), "not a rotation"),  # scaled
        (np.diag([1.0, 1.0, -1.0, 1.0]), "determinant"),  # reflected
        (np.diag([0.0, 1.0, 1.0, 1.0]), "determinant"),  # degenerate
        (make_T(np.array([[1, 0.1, 0], [0, 1, 0], [0, 0, 1]]), [0, 0, 0]), "not a rotation"),  # sheared
    ],
)
def test_as_rigid_rejects_non_rigid_matrices(M, what):
    with pytest.raises(NonRigidError, match=what):
        as_rigid(M, "T_test")


def test_as_rigid_rejects_bad_shapes_and_values():
    bad_row = np.eye(4)
    bad_row[3, 0] = 0.5
    nan = np.eye(4)
    nan[0, 3] = np.nan
    inf = np.eye(4)
    inf[1, 1] = np.inf
    for M, msg in ((np.eye(3), "4x4"), (bad_row, "last row"), (nan, "NaN"), (inf, "NaN"), ([["a"] * 4] * 4, "numeric")):
        with pytest.raises(NonRigidError, match=msg) as e:
            as_rigid(M, "T_x")
        assert str(e.value).startswith("T_x") and isinstance(e.value, DirectFusionError)


def _twist(log10_theta, axis, v):
    theta = min(10.0**log10_theta, np.pi)
    axis = np.asarray(axis, dtype=np.float64)
    return np.concatenate([v, axis / np.linalg.norm(axis) * theta]), theta


# the series thresholds of the coefficients (1e-4, 1e-2), the single-vector log's hand-over to the
# batched one (pi - 1e-3), the ends of the range, and a former failure (1 - cos θ cancelled)
THRESHOLDS = [-9.0, np.log10(1e-4) - 1e-12, np.log10(1e-4) + 1e-12, -2.0 - 1e-12, -2.0 + 1e-12,
              np.log10(1.4e-4), np.log10(np.pi - 1e-3) - 1e-12, np.log10(np.pi - 1e-3) + 1e-12, np.log10(np.pi)]


@settings(max_examples=300, deadline=None)
@given(
    st.floats(-9.0, float(np.log10(np.pi))),
    st.lists(st.floats(-1, 1), min_size=3, max_size=3).filter(lambda a: np.linalg.norm(a) > 0.1),
    st.lists(st.floats(-2, 2), min_size=3, max_size=3),
)
@example(THRESHOLDS[0], [1.0, 0.0, 0.0], [0.3, -0.2, 1.0])
@example(THRESHOLDS[1], [0.3, 0.4, -0.5], [1.0, 1.0, -1.0])
@example(THRESHOLDS[2], [0.3, 0.4, -0.5], [1.0, 1.0, -1.0])
@example(THRESHOLDS[3], [-0.2, 0.9, 0.1], [2.0, -2.0, 0.5])
@example(THRESHOLDS[4], [-0.2, 0.9, 0.1], [2.0, -2.0, 0.5])
@example(THRESHOLDS[5], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0])
@example(THRESHOLDS[6], [0.5, -0.5, 0.7], [-1.0, 0.4, 0.2])
@example(THRESHOLDS[7], [0.5, -0.5, 0.7], [-1.0, 0.4, 0.2])
@example(THRESHOLDS[8], [0.6, 0.0, -0.8], [0.1, 0.2, 0.3])
def test_lie_maps_exact_from_1e9_to_pi(log10_theta, axis, v):
    """One property for every exp/log: round trips to 1e-12 for θ from 1e-9 to π, and the batched,
    single-vector and torch maps agree to ~1e-15 (thresholds included, where they switch formulas)."""
    xi, theta = _twist(log10_theta, axis, v)
    T = se3_exp(xi)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-15 * 10)
    np.testing.assert_allclose(exp6(xi), T, rtol=0, atol=4e-16 * 8)
    Tt = se3_exp_torch(torch.from_numpy(xi)[None])[0].numpy()
    np.testing.assert_allclose(Tt, T, rtol=0, atol=4e-16 * 8)
    np.testing.assert_allclose(so3_exp(xi[3:]), T[:3, :3], rtol=0, atol=0)
    if theta < np.pi:  # at π exactly ±axis are the same rotation
        np.testing.assert_allclose(se3_log(T), xi, rtol=0, atol=1e-12)
        np.testing.assert_allclose(log6(T), xi, rtol=0, atol=1e-12)
        np.testing.assert_allclose(so3_log(T[:3, :3]), xi[3:], rtol=0, atol=1e-12)
    np.testing.assert_allclose(se3_exp(se3_log(T)), T, rtol=0, atol=1e-12)
    np.testing.assert_allclose(se3_exp(log6(T)), T, rtol=0, atol=1e-12)
    assert pose_delta(T)[1] == pytest.approx(np.degrees(theta), rel=1e-12, abs=1e-13)


def test_so3_left_jacobian_is_the_derivative_of_exp():
    """exp(w + δ) ≈ exp(J_l(w) δ) exp(w): the Jacobian calibration's solver uses."""
    for w in random_xi(5, max_angle=3.0)[:, 3:]:
        h = 1e-6
        J = np.stack([so3_log(so3_exp(w + h * e) @ so3_exp(w).T) / h for e in np.eye(3)], axis=1)
        np.testing.assert_allclose(so3_left_jacobian(w), J, atol=1e-5)


def test_adjoint_moves_twists_across_poses():
    rng = np.random.default_rng(0)
    T = se3_exp(rng.normal(size=6) * 0.5)
    xi = rng.normal(size=6) * 0.1
    np.testing.assert_allclose(T @ se3_exp(xi) @ inv_T(T), se3_exp(adjoint(T) @ xi), atol=1e-12)


def test_orthonormalise_repairs_drift_and_keeps_translation():
    T = se3_exp(np.array([0.1, 0.2, 0.3, 0.2, -0.1, 0.4]))
    bad = T.copy()
    bad[:3, :3] *= 1.001
    bad[0, 1] += 1e-3
    bad[3, 0] = 1e-9
    fixed = orthonormalise(bad)
    np.testing.assert_allclose(fixed[:3, :3] @ fixed[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(fixed[:3, :3], nearest_rotation(bad[:3, :3]), atol=0)
    np.testing.assert_allclose(fixed[:3, 3], T[:3, 3])
    np.testing.assert_array_equal(fixed[3], [0, 0, 0, 1])
    assert np.abs(fixed[:3, :3] - T[:3, :3]).max() < 2e-3
    assert bad[3, 0] == 1e-9  # a copy
    np.testing.assert_allclose(orthonormalise(np.stack([bad, T])), np.stack([fixed, T]), atol=1e-15)


def test_pose_delta_hand_computed():
    T = se3_exp(np.array([0.3, 0.4, 0.0, 0.0, 0.0, np.radians(10.0)]))
    dt, dr = pose_delta(np.eye(4))
    assert dt == 0.0 and dr == 0.0
    dt, dr = pose_delta(T)
    assert dr == pytest.approx(10.0, abs=1e-9)
    assert dt == pytest.approx(np.linalg.norm(T[:3, 3]))


def test_as_rigid_many_is_as_rigid_of_each_and_names_the_refused_one():
    from directfusion.geometry import NonRigidError, as_rigid, as_rigid_many

    rng = np.random.default_rng(5)
    Ts = []
    for k in range(6):
        T = make_T(so3_exp(rng.normal(size=3)), rng.normal(size=3))
        if k % 3 == 1:
            T[:3, :3] += 3e-3 * rng.normal(size=(3, 3))  # printed: repaired
        elif k % 3 == 2:
            T = T.astype(np.float32).astype(np.float64)  # float32 factory values: kept exactly
        Ts.append(T)
    got = as_rigid_many(Ts, lambda i: f"pose {i}")
    want = np.stack([as_rigid(T, f"pose {i}") for i, T in enumerate(Ts)])
    assert got.tobytes() == want.tobytes()
    bad = list(Ts)
    bad[4] = 1.5 * bad[4]
    bad[4][3] = (0, 0, 0, 1)
    with pytest.raises(NonRigidError, match="^pose 4: rotation block is not a rotation"):
        as_rigid_many(bad, lambda i: f"pose {i}")
    assert as_rigid_many([], lambda i: "none").shape == (0, 4, 4)

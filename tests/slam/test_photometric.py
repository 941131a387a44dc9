"""Residuals and Jacobians: analytic against autograd and finite differences, gradcheck in float64."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from directfusion.errors import TrackingError
from directfusion.geometry import se3_exp_torch as se3_exp
from directfusion.slam.photometric import (
    backproject,
    bilinear_sample,
    bilinear_sample_with_grad,
    huber_weights,
    inverse_compositional_jacobian,
    photometric_jacobian,
    photometric_residuals,
    pixel_to_grid,
    point_to_plane_jacobian,
    point_to_plane_residuals,
    project,
    student_t_weights,
    transform_points,
)

K = torch.tensor([[[60.0, 0.0, 39.5], [0.0, 62.0, 29.5], [0.0, 0.0, 1.0]]], dtype=torch.float64)


def smooth_image(h=60, w=80, seed=0):
    """A smooth random image (sum of sinusoids) so that bilinear derivatives are well behaved."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.zeros((h, w))
    for _ in range(6):
        a, b, c, d = rng.uniform(0.05, 0.3), rng.uniform(0.05, 0.3), rng.uniform(0, 6), rng.uniform(0.05, 0.2)
        img += d * np.sin(a * u + b * v + c)
    return torch.from_numpy(img)[None, None]


def scene(n=200, seed=1):
    rng = np.random.default_rng(seed)
    uv = torch.from_numpy(np.stack([rng.uniform(10, 70, n), rng.uniform(10, 50, n)], -1))[None]
    z = torch.from_numpy(rng.uniform(1.0, 3.0, n))[None]
    return backproject(uv, z, K)


def test_project_backproject_round_trip_and_grid():
    P = scene()
    uv, z = project(P, K)
    np.testing.assert_allclose(backproject(uv, z, K).numpy(), P.numpy(), atol=1e-12)
    g = pixel_to_grid(torch.tensor([[[-0.5, -0.5], [79.5, 59.5]]], dtype=torch.float64), 60, 80)
    np.testing.assert_allclose(g.numpy(), [[[-1, -1], [1, 1]]])


def test_bilinear_sample_matches_hand_interpolation_and_flags_border():
    img = torch.arange(12, dtype=torch.float64).reshape(1, 1, 3, 4)
    uv = torch.tensor([[[1.25, 0.5], [0.0, 0.0], [3.0, 2.0], [3.2, 1.0], [-0.1, 1.0]]], dtype=torch.float64)
    val, valid = bilinear_sample(img, uv)
    # I(u, v) = 4 v + u for this image, exactly reproduced by bilinear interpolation inside
    np.testing.assert_allclose(val[0, 0, :3].numpy(), [1.25 + 2.0, 0.0, 11.0])
    assert valid[0].tolist() == [True, True, True, False, False]
    v2, grad, valid2 = bilinear_sample_with_grad(img, uv)
    np.testing.assert_allclose(v2[0, 0, :3].numpy(), val[0, 0, :3].numpy())
    np.testing.assert_allclose(grad[0, 0, 0].numpy(), [1.0, 4.0])
    assert valid2[0].tolist() == valid[0].tolist()


def test_bilinear_gradient_matches_autograd_of_grid_sample():
    img = smooth_image()
    rng = np.random.default_rng(3)
    uv = torch.from_numpy(np.stack([rng.uniform(2, 77, 50), rng.uniform(2, 57, 50)], -1))[None]
    uv = (uv + 0.37).requires_grad_()  # away from pixel centres (where the interpolant has kinks)
    val, _ = bilinear_sample(img, uv)
    (g_auto,) = torch.autograd.grad(val.sum(), uv)
    _, grad, _ = bilinear_sample_with_grad(img, uv.detach())
    np.testing.assert_allclose(grad[0, 0].numpy(), g_auto[0].numpy(), atol=1e-9)


@pytest.mark.slow
def test_photometric_jacobian_matches_autograd():
    img = smooth_image()
    P = scene()
    T = se3_exp(torch.tensor([[0.02, -0.01, 0.03, 0.01, -0.02, 0.015]], dtype=torch.float64))
    I_ref = torch.rand(P.shape[:2], dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    xi = torch.zeros((1, 6), dtype=torch.float64, requires_grad=True)
    r, valid = photometric_residuals(xi, T, P, I_ref, img, K)
    J_auto = torch.stack([torch.autograd.grad(r[0, i], xi, retain_graph=True)[0][0] for i in range(r.shape[1])])
    J = photometric_jacobian(T, P, img, K)[0]
    v = valid[0]
    assert v.sum() > 150
    np.testing.assert_allclose(J[v].numpy(), J_auto[v].numpy(), rtol=1e-7, atol=1e-9)


def test_photometric_residual_gradcheck_float64():
    img = smooth_image()
    P = scene(n=40)
    T = se3_exp(torch.tensor([[0.01, 0.02, -0.01, 0.02, 0.01, -0.01]], dtype=torch.float64))
    I_ref = torch.full(P.shape[:2], 0.2, dtype=torch.float64)
    xi = torch.tensor([[1e-3, -2e-3, 1e-3, 2e-3, -1e-3, 1e-3]], dtype=torch.float64, requires_grad=True)
    br = torch.tensor([[1.05, -0.02]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, b: photometric_residuals(x, T, P, I_ref, img, K, b)[0], (xi, br),
                                    eps=1e-7, atol=1e-5)


def test_inverse_compositional_jacobian_is_forward_jacobian_at_identity():
    """At T = I the reference-side derivative equals the current-side one (same image)."""
    img = smooth_image()
    P = scene()
    uv, _ = project(P, K)
    _, grad, _ = bilinear_sample_with_grad(img, uv)
    J_ic = inverse_compositional_jacobian(P, grad[:, 0], K)
    J_fc = photometric_jacobian(torch.eye(4, dtype=torch.float64)[None], P, img, K)
    np.testing.assert_allclose(J_ic.numpy(), J_fc.numpy(), atol=1e-12)


def test_point_to_plane_jacobian_matches_autograd_with_fixed_association():
    # a tilted plane seen by the current camera: depth image of the plane n.X = d
    h, w = 60, 80
    n_c = np.array([0.2, -0.1, -1.0])
    n_c /= np.linalg.norm(n_c)
    d = -2.0
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    Kn = K[0].numpy()
    rays = np.stack([(u - Kn[0, 2]) / Kn[0, 0], (v - Kn[1, 2]) / Kn[1, 1], np.ones_like(u)], -1)
    depth = torch.from_numpy(d / (rays @ n_c))[None, None]
    T = se3_exp(torch.tensor([[0.01, 0.02, -0.02, 0.01, -0.01, 0.02]], dtype=torch.float64))
    # reference points near (not on) the plane, their normals = the plane normal in the reference
    T_ref_cur = torch.linalg.inv(T)
    P_c = scene(n=100)
    P_c = P_c * (d / (P_c @ torch.from_numpy(n_c))).unsqueeze(-1) + 0.003
    P = transform_points(T_ref_cur, P_c)
    normals = (torch.from_numpy(n_c)[None, None] @ T[:, :3, :3]).expand_as(P).contiguous()
    xi = torch.zeros((1, 6), dtype=torch.float64, requires_grad=True)
    r, valid, Q = point_to_plane_residuals(xi, T, P, normals, depth, K, associate=False)
    J_auto = torch.stack([torch.autograd.grad(r[0, i], xi, retain_graph=True)[0][0] for i in range(r.shape[1])])
    J = point_to_plane_jacobian(T, normals, Q.detach())[0]
    v_ = valid[0]
    assert v_.sum() > 50
    np.testing.assert_allclose(J[v_].numpy(), J_auto[v_].numpy(), rtol=1e-6, atol=1e-9)
    # residual = distance of the measured surface from the reference tangent plane
    np.testing.assert_allclose(r[0, v_].detach().numpy(), np.full(int(v_.sum()), -0.003 * (n_c.sum())), atol=2e-5)  # bilinear depth of a plane: ~1e-5 off


def test_robust_weights_hand_values():
    r = torch.tensor([0.0, 1.0, -2.0, 10.0])
    valid = torch.tensor([True, True, True, False])
    w, s = huber_weights(r, valid, k=1.0, scale=1.0)
    np.testing.assert_allclose(w.numpy(), [1.0, 1.0, 0.5, 0.0])
    w, s = student_t_weights(r, valid, nu=5.0, iterations=1, sigma=1.0)
    # one fixed-point step from sigma = 1: sigma^2 = mean(6 r^2 / (5 + r^2)) over the valid ones
    s2 = np.mean([0.0, 6 * 1 / 6, 6 * 4 / 9])
    np.testing.assert_allclose(s, np.sqrt(s2), rtol=1e-6)
    np.testing.assert_allclose(w.numpy()[:3], 6.0 / (5.0 + np.array([0.0, 1.0, 4.0]) / s2), rtol=1e-6)
    assert w[3] == 0


def test_shape_checks_raise_tracking_errors():
    with pytest.raises(TrackingError, match="points: expected shape"):
        transform_points(torch.eye(4)[None], torch.zeros(5, 3))
    with pytest.raises(TrackingError, match="cur_image"):
        photometric_residuals(None, torch.eye(4)[None], torch.zeros(1, 5, 3), torch.zeros(1, 5), torch.zeros(1, 2, 4, 4),
                              torch.eye(3)[None])

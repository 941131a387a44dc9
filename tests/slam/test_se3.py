"""SE(3) helpers of the tracker's inner loop against the foundation's and kornia's exponentials."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from directfusion.geometry import inv_T, se3_exp, se3_log
from directfusion.slam.photometric import se3_exp as se3_exp_torch
from directfusion.slam.se3 import adjoint, exp6, log6, orthonormalise, pose_delta


@pytest.mark.parametrize("xi", [
    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    [0.01, -0.02, 0.03, 1e-9, 0.0, 0.0],
    [0.1, 0.2, -0.3, 0.1, -0.2, 0.3],
    [1.0, 2.0, 3.0, 2.5, -1.0, 0.3],
])
def test_exp6_matches_geometry_and_kornia(xi):
    xi = np.array(xi)
    T = exp6(xi)
    np.testing.assert_allclose(T, se3_exp(xi), atol=1e-14)
    Tk = se3_exp_torch(torch.from_numpy(xi)[None])[0].detach().numpy()
    np.testing.assert_allclose(T, Tk, atol=1e-12)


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
    fixed = orthonormalise(bad)
    np.testing.assert_allclose(fixed[:3, :3] @ fixed[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(fixed[:3, 3], T[:3, 3])
    assert np.abs(fixed[:3, :3] - T[:3, :3]).max() < 2e-3


def test_pose_delta_hand_computed():
    T = se3_exp(np.array([0.3, 0.4, 0.0, 0.0, 0.0, np.radians(10.0)]))
    dt, dr = pose_delta(np.eye(4))
    assert dt == 0.0 and dr == 0.0
    dt, dr = pose_delta(T)
    assert dr == pytest.approx(10.0, abs=1e-9)
    assert dt == pytest.approx(np.linalg.norm(T[:3, 3]))


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-5, 1e-3, 0.1, 1.0, 3.0, np.pi - 1e-4])
def test_log6_inverts_exp6_and_matches_geometry(angle):
    rng = np.random.default_rng(7)
    for _ in range(10):
        xi = rng.normal(size=6)
        w = rng.normal(size=3)
        xi[3:] = w / np.linalg.norm(w) * angle
        T = exp6(xi)
        np.testing.assert_allclose(log6(T), se3_log(T), atol=1e-9)
        if angle < np.pi - 1e-3:
            np.testing.assert_allclose(log6(T), xi, atol=1e-9)

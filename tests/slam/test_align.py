"""The Gauss-Newton engine: agreement with the torch reference functions, recovery of known motions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from directfusion.fixtures import SyntheticCapture
from directfusion.geometry import inv_T, rotation_angle_deg, se3_exp
from directfusion.slam.align import AlignOptions, align, warp_residuals
from directfusion.slam.keyframe import build_levels, ic_jacobian
from directfusion.slam.photometric import inverse_compositional_jacobian, photometric_residuals
from directfusion.slam.prepare import FramePreparer
from directfusion.geometry import pose_delta


@pytest.fixture(scope="module")
def synth():
    cap = SyntheticCapture(seed=0, form="registered", frames=300)
    prep = FramePreparer(cap.rig.color, 4)
    frames = {i: cap.frame(i) for i in (0, 3, 6)}
    prepared = {i: prep(f.color, f.depth, f.depth_scale) for i, f in frames.items()}
    return cap, prep, frames, prepared


def T_true(cap, i, j):
    """T_cam_i <- cam_j: the pose of frame j's camera frame in frame i's (T_i_j)."""
    return inv_T(cap.groundtruth.poses[i]) @ cap.groundtruth.poses[j]


def test_numpy_engine_matches_torch_residuals_and_jacobians(synth):
    cap, prep, frames, prepared = synth
    levels = build_levels(prepared[0].pyramid, (3000, 1500, 800, 400), 0.01, 0.1, 8.0, 2)
    T = T_true(cap, 3, 0)
    for lvl in (0, 2):
        lv = levels[lvl]
        r_np, _, _ = warp_residuals(lv, prepared[3].pyramid.gray[lvl], T, (1.1, -0.02))
        P = lv.points_tensor().double()
        img = torch.from_numpy(prepared[3].pyramid.gray[lvl])[None, None].double()
        K = torch.from_numpy(lv.intrinsics.K)[None]
        r_t, valid = photometric_residuals(None, torch.from_numpy(T)[None], P, torch.from_numpy(lv.intensity)[None].double(),
                                           img, K, torch.tensor([[1.1, -0.02]], dtype=torch.float64))
        v = valid[0].numpy() & ~np.isnan(r_np)
        assert v.mean() > 0.9
        np.testing.assert_allclose(r_np[v], r_t[0].numpy()[v], atol=2e-5)
        # points whose bilinear footprint leaves the image are NaN in the engine, invalid in torch
        assert np.all(np.isnan(r_np[~valid[0].numpy()]))
        # the precomputed Jacobian rows are the torch inverse-compositional Jacobian
        gx = lv.system[:6]
        uv = lv.uv
        from directfusion.slam.pyramid import image_gradients

        gxx, gyy = image_gradients(prepared[0].pyramid.gray[lvl])
        g = np.stack([gxx[uv[:, 1], uv[:, 0]], gyy[uv[:, 1], uv[:, 0]]], -1)
        J_t = inverse_compositional_jacobian(P, torch.from_numpy(g).double()[None], K)[0].numpy()
        if lvl > 0:  # level 0 takes its gradients from refine_children: the same central differences
            np.testing.assert_allclose(gx.T, J_t, rtol=1e-4, atol=1e-4 * np.abs(J_t).max())
        np.testing.assert_allclose(ic_jacobian(lv.points, g[:, 0].astype(np.float32), g[:, 1].astype(np.float32), lv.intrinsics).T,
                                   J_t, rtol=1e-4, atol=1e-4 * np.abs(J_t).max())


@pytest.mark.parametrize("geometric", [0.0, 3.0])
def test_align_recovers_synthetic_motion(synth, geometric):
    cap, prep, frames, prepared = synth
    levels = build_levels(prepared[0].pyramid, (3000, 1500, 800, 400), 0.01, 0.1, 8.0, 2)
    opt = AlignOptions(iterations=(4, 6, 8, 10), geometric_weight=geometric)
    truth = T_true(cap, 6, 0)  # T_cur_ref
    dt0, dr0 = pose_delta(truth)
    assert dr0 > 1.0 or dt0 > 0.02  # a real motion
    res = align(levels, prepared[6].pyramid.gray, np.eye(4), (1.0, 0.0), opt, prepared[6].pyramid.depth)
    dt, dr = pose_delta(res.T_cur_ref @ inv_T(truth))
    assert res.finite and dt < 1e-3 and dr < 0.05
    assert res.valid_share > 0.8 and res.inlier_share > 0.98 * res.valid_share  # noise-free: all visible points fit
    assert res.brightness[0] == pytest.approx(1.0, abs=0.02) and res.brightness[1] == pytest.approx(0.0, abs=0.01)


def test_align_compensates_affine_brightness(synth):
    cap, prep, frames, prepared = synth
    levels = build_levels(prepared[0].pyramid, (3000, 1500, 800, 400), 0.01, 0.1, 8.0, 0)
    f = frames[3]
    bright = np.clip(f.color.astype(np.float32) * 1.15 + 8.0, 0, 255).astype(np.uint8)
    p = prep(bright, f.depth, f.depth_scale)
    res = align(levels, p.pyramid.gray, np.eye(4), (1.0, 0.0), AlignOptions(iterations=(4, 6, 8, 10)))
    dt, dr = pose_delta(res.T_cur_ref @ inv_T(T_true(cap, 3, 0)))
    assert dt < 1.5e-3 and dr < 0.05
    assert res.brightness[0] == pytest.approx(1.15, abs=0.03)
    assert res.brightness[1] == pytest.approx(8.0 / 255, abs=0.015)


def test_align_on_black_frame_reports_not_finite_or_bad_fit(synth):
    cap, prep, frames, prepared = synth
    levels = build_levels(prepared[0].pyramid, (3000, 1500, 800, 400), 0.01, 0.1, 8.0, 0)
    f = frames[3]
    p = prep(np.zeros_like(f.color), f.depth, f.depth_scale)
    res = align(levels, p.pyramid.gray, np.eye(4), (1.0, 0.0), AlignOptions())
    assert np.all(np.isfinite(res.T_cur_ref))
    # the only way to explain a black image is the brightness model at its bound
    assert res.brightness[0] <= 0.5 + 1e-6 or res.inlier_share < 0.25


def test_align_never_returns_nan_for_a_far_initial_guess(synth):
    cap, prep, frames, prepared = synth
    levels = build_levels(prepared[0].pyramid, (3000, 1500, 800, 400), 0.01, 0.1, 8.0, 2)
    T0 = se3_exp(np.array([2.0, -1.0, 3.0, 1.5, 0.5, -2.0]))  # everything behind / outside the view
    res = align(levels, prepared[3].pyramid.gray, T0, (1.0, 0.0), AlignOptions(geometric_weight=3.0), prepared[3].pyramid.depth)
    assert np.all(np.isfinite(res.T_cur_ref))
    assert not res.finite or res.valid_share < 0.5 or rotation_angle_deg(res.T_cur_ref[:3, :3]) > 10

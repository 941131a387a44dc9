"""Closed-form initialisation: exact on noise-free pinhole views."""

import numpy as np

from directfusion.calib.board import load_board
from directfusion.calib.zhang import homographies, intrinsics_from_homographies, poses_from_homographies
from directfusion.fixtures.boards import board_poses, project_corners
from directfusion.rig import load_rig


def _views():
    rig = load_rig("d415-paper")
    board = load_board("9x6@0.025")
    T = board_poses(rig, board, n_views=8, seed=2, cameras=["left"])
    uv = project_corners(rig, board, T, ["left"])["left"]
    return rig.intrinsics("left"), board, T, uv


def test_homographies_are_exact():
    k, board, T, uv = _views()
    xy = board.object_points()[:, :2]
    H = homographies(np.broadcast_to(xy, (len(uv),) + xy.shape), uv)
    p = np.einsum("vij,nj->vni", H, np.column_stack([xy, np.ones(len(xy))]))
    np.testing.assert_allclose(p[..., :2] / p[..., 2:], uv, atol=1e-8)
    # H = K [r1 r2 t] up to scale
    for v in range(len(T)):
        M = k.K @ T[v][:3][:, [0, 1, 3]]
        np.testing.assert_allclose(H[v], M / M[2, 2], rtol=1e-8, atol=1e-10)


def test_zhang_recovers_K_and_poses():
    k, board, T, uv = _views()
    xy = board.object_points()[:, :2]
    H = homographies(np.broadcast_to(xy, (len(uv),) + xy.shape), uv)
    K, how = intrinsics_from_homographies(H, k.size)
    assert how == "zhang"
    np.testing.assert_allclose(K, k.K, rtol=1e-7, atol=1e-5)
    np.testing.assert_allclose(poses_from_homographies(K, H), T, atol=1e-8)


def test_two_views_fall_back_to_centred_principal_point():
    k, board, T, uv = _views()
    xy = board.object_points()[:, :2]
    H = homographies(np.broadcast_to(xy, (2,) + xy.shape), uv[1:3])
    K, how = intrinsics_from_homographies(H, k.size)
    assert how == "centred"
    np.testing.assert_allclose(K[:2, 2], [(k.width - 1) / 2, (k.height - 1) / 2], atol=1e-9)
    assert abs(K[0, 0] / k.fx - 1) < 0.1  # a rough start, refined by least squares

"""The projection model of calibration (paper eq. 1) and its analytic derivatives, batch-first.

A camera has 9 intrinsic parameters ``theta = (fx, fy, cx, cy, k1, k2, p1, p2, k3)`` (OpenCV's
radial-tangential model, ``plumb_bob``). A pose is 6 numbers ``(rx, ry, rz, tx, ty, tz)``: a
rotation vector (axis * angle, as OpenCV's ``rvec``) and a translation. A board corner ``X`` seen
by camera ``c`` in view ``v`` projects to

    p = R_c (R_v X + t_v) + t_c            (T_c_ref * T_ref_board_v * X)
    (x, y) = (p_x, p_y) / p_z
    r² = x² + y²,  f = 1 + k1 r² + k2 r⁴ + k3 r⁶
    xd = x f + 2 p1 x y + p2 (r² + 2 x²),   yd = y f + p1 (r² + 2 y²) + 2 p2 x y
    u = fx xd + cx,   v = fy yd + cy

Rotation derivatives use the left Jacobian of SO(3): ``d(R(r) q)/dr = -[R(r) q]x J_l(r)``.
Everything is float64 numpy over ``(P, ...)`` arrays of points.
"""

from __future__ import annotations

import numpy as np

from directfusion.geometry import hat, so3_exp, so3_left_jacobian

__all__ = ["INTRINSIC_NAMES", "POSE_NAMES", "rotate", "distort", "project_points", "project_with_jacobians"]

INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
POSE_NAMES = ("rx", "ry", "rz", "tx", "ty", "tz")


def rotate(poses: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``R p + t`` for poses ``(P, 6)`` and points ``(P, 3)`` (one pose per point)."""
    R = so3_exp(poses[:, :3])
    return np.einsum("pij,pj->pi", R, points) + poses[:, 3:]


def distort(theta: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Distorted normalised coordinates ``(P, 2)`` for intrinsics ``(P, 9)`` and ``xy`` ``(P, 2)``."""
    x, y = xy[:, 0], xy[:, 1]
    k1, k2, p1, p2, k3 = theta[:, 4], theta[:, 5], theta[:, 6], theta[:, 7], theta[:, 8]
    r2 = x * x + y * y
    f = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * f + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * f + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


def project_points(theta: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Pixels ``(P, 2)`` of camera-frame points ``p`` ``(P, 3)`` with intrinsics ``theta`` ``(P, 9)``."""
    xy = p[:, :2] / p[:, 2:3]
    d = distort(theta, xy)
    return np.stack([theta[:, 0] * d[:, 0] + theta[:, 2], theta[:, 1] * d[:, 1] + theta[:, 3]], axis=-1)


def project_with_jacobians(
    theta: np.ndarray,
    cam_pose: np.ndarray,
    view_pose: np.ndarray,
    cam: np.ndarray,
    view: np.ndarray,
    X: np.ndarray,
    need_cam: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Project board points through a view pose and a camera pose, with all derivatives.

    Args:
        theta: ``(C, 9)`` intrinsics of the cameras.
        cam_pose: ``(C, 6)`` ``T_c_ref`` of the cameras (zeros for the reference camera).
        view_pose: ``(V, 6)`` ``T_ref_board`` of the views.
        cam, view: ``(P,)`` camera and view index of every point.
        X: ``(P, 3)`` board points.
        need_cam: optional ``(C,)`` bool; cameras whose pose derivative is wanted (default all).

    Returns:
        ``uv`` ``(P, 2)``, ``d uv / d theta`` ``(P, 2, 9)``, ``d uv / d cam_pose`` ``(P, 2, 6)`` and
        ``d uv / d view_pose`` ``(P, 2, 6)``.
    """
    P = X.shape[0]
    C, V = theta.shape[0], view_pose.shape[0]
    for name, a, shape in (("theta", theta, (C, 9)), ("cam_pose", cam_pose, (C, 6)), ("view_pose", view_pose, (V, 6)),
                           ("X", X, (P, 3)), ("cam", cam, (P,)), ("view", view, (P,))):
        if a.shape != shape:
            raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
    Rv_all = so3_exp(view_pose[:, :3])
    Rc_all = so3_exp(cam_pose[:, :3])
    Rv, Rc = Rv_all[view], Rc_all[cam]
    RvX = np.einsum("pij,pj->pi", Rv, X)
    q = RvX + view_pose[view, 3:]
    Rcq = np.einsum("pij,pj->pi", Rc, q)
    p = Rcq + cam_pose[cam, 3:]
    th = theta[cam]

    z = p[:, 2]
    iz = 1.0 / z
    x, y = p[:, 0] * iz, p[:, 1] * iz
    fx, fy = th[:, 0], th[:, 1]
    k1, k2, p1, p2, k3 = th[:, 4], th[:, 5], th[:, 6], th[:, 7], th[:, 8]
    r2 = x * x + y * y
    r4 = r2 * r2
    r6 = r4 * r2
    f = 1 + k1 * r2 + k2 * r4 + k3 * r6
    df = k1 + 2 * k2 * r2 + 3 * k3 * r4  # d f / d r²
    xy = x * y
    xd = x * f + 2 * p1 * xy + p2 * (r2 + 2 * x * x)
    yd = y * f + p1 * (r2 + 2 * y * y) + 2 * p2 * xy
    uv = np.stack([fx * xd + th[:, 2], fy * yd + th[:, 3]], axis=-1)

    J_theta = np.zeros((P, 2, 9))
    J_theta[:, 0, 0] = xd
    J_theta[:, 1, 1] = yd
    J_theta[:, 0, 2] = 1.0
    J_theta[:, 1, 3] = 1.0
    J_theta[:, 0, 4] = fx * x * r2
    J_theta[:, 0, 5] = fx * x * r4
    J_theta[:, 0, 6] = fx * 2 * xy
    J_theta[:, 0, 7] = fx * (r2 + 2 * x * x)
    J_theta[:, 0, 8] = fx * x * r6
    J_theta[:, 1, 4] = fy * y * r2
    J_theta[:, 1, 5] = fy * y * r4
    J_theta[:, 1, 6] = fy * (r2 + 2 * y * y)
    J_theta[:, 1, 7] = fy * 2 * xy
    J_theta[:, 1, 8] = fy * y * r6

    # d(xd, yd)/d(x, y)
    dxx = f + 2 * x * x * df + 2 * p1 * y + 6 * p2 * x
    dxy = 2 * xy * df + 2 * p1 * x + 2 * p2 * y
    dyy = f + 2 * y * y * df + 6 * p1 * y + 2 * p2 * x
    # d uv / d p = diag(f) * D(xd, yd)/D(x, y) * D(x, y)/D p
    J_p = np.empty((P, 2, 3))
    J_p[:, 0, 0] = fx * dxx * iz
    J_p[:, 0, 1] = fx * dxy * iz
    J_p[:, 0, 2] = -fx * (dxx * x + dxy * y) * iz
    J_p[:, 1, 0] = fy * dxy * iz
    J_p[:, 1, 1] = fy * dyy * iz
    J_p[:, 1, 2] = -fy * (dxy * x + dyy * y) * iz

    J_cam = np.zeros((P, 2, 6))
    sel = np.ones(P, dtype=bool) if need_cam is None else np.asarray(need_cam, dtype=bool)[cam]
    if np.any(sel):
        Jl_c = so3_left_jacobian(cam_pose[:, :3])[cam[sel]]
        J_cam[sel, :, :3] = J_p[sel] @ (-hat(Rcq[sel]) @ Jl_c)
        J_cam[sel, :, 3:] = J_p[sel]
    J_pq = J_p @ Rc  # d uv / d q
    J_view = np.empty((P, 2, 6))
    J_view[:, :, :3] = J_pq @ (-hat(RvX) @ so3_left_jacobian(view_pose[:, :3])[view])
    J_view[:, :, 3:] = J_pq
    return uv, J_theta, J_cam, J_view

"""The joint least-squares refinement of a camera rig from board observations.

Unknowns: intrinsics ``theta`` ``(C, 9)`` of every camera (``fx fy cx cy k1 k2 p1 p2 k3``), the
extrinsics ``T_c_ref`` ``(C, 6)`` of every non-reference camera, and one board pose ``T_ref_board``
``(V, 6)`` per view (a moment at which one or several cameras saw the board). Residuals: projected
minus observed corner pixels, 2 per corner. The Jacobian is analytic and sparse (each corner
depends on one camera's intrinsics and extrinsics and one view's pose), so scipy's
``least_squares`` (trust region reflective) works on a ``scipy.sparse`` matrix.

Uncertainty (:func:`covariance`): ``cov = (J^T J)^-1 sigma²`` at the optimum with
``sigma² = |r|² / (m - n)`` (m residuals, n free parameters), as OpenCV's
``calibrateCameraExtended`` computes its standard deviations.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares

from directfusion.calib.model import INTRINSIC_NAMES, project_points, project_with_jacobians
from directfusion.config import option, validated
from directfusion.geometry import so3_exp

log = logging.getLogger(__name__)

__all__ = ["SolverConfig", "Problem", "State", "Free", "SolveInfo", "solve", "lm_solve", "residuals", "covariance", "observation_rms"]


@dataclass
@validated
class SolverConfig:
    """Solver settings.

    Attributes:
        mode: ``joint`` (one solve of every camera together) or ``opencv`` (per-camera
            ``calibrateCamera``, then ``stereoCalibrate`` with fixed intrinsics against the reference).
        fix: intrinsics held fixed, from ``fx fy cx cy k1 k2 p1 p2 k3`` (distortion terms at 0;
            e.g. ``[k3]`` as ROS's default two radial terms).
        reject_outliers: leave out views whose residual is far above the rest.
        outlier_factor: a view is an outlier above ``outlier_factor`` x the median view RMS of its
            camera (and above ``outlier_min_px``).
        outlier_min_px: RMS below which a view is never an outlier.
        pair_factor: a paired view is not simultaneous when its extrinsics estimate is more than
            ``pair_factor`` x the median deviation from the robust mean away (and beyond
            ``pair_min_deg`` / ``pair_min_squares`` board squares).
        select_distortion: per camera, drop the distortion terms the data does not support
            (backward elimination by Wald tests at ``selection_p``: first ``p1 p2`` together or
            ``k3``, then ``k2``, then ``k1``); off in ``opencv`` mode. A term that is not there
            (a pinhole IR camera's tangential terms) otherwise only adds variance: free ``p1 p2``
            trade off against the principal point and so against the extrinsic rotations.
        selection_p: significance level of those tests (0.001: a term that is not there survives one
            test in a thousand).
        max_evaluations: cap on function evaluations per least-squares solve.
    """

    mode: str = option("joint", choices=("joint", "opencv"))
    fix: tuple[str, ...] = option((), choices=INTRINSIC_NAMES)
    select_distortion: bool = True
    selection_p: float = option(0.001, gt=0, lt=1)
    reject_outliers: bool = True
    outlier_factor: float = option(3.0, gt=1)
    outlier_min_px: float = option(0.5, ge=0)
    pair_factor: float = option(6.0, gt=0)
    pair_min_deg: float = option(0.5, ge=0)
    pair_min_squares: float = option(0.25, ge=0)
    max_evaluations: int = option(100, ge=1)


@dataclass
class Problem:
    """Board observations of a rig.

    Attributes:
        board_points: ``(N, 3)`` corner positions in the board frame.
        obs_cam: ``(O,)`` camera index of each observation (0 = reference camera).
        obs_view: ``(O,)`` view index of each observation.
        obs_uv: ``(O, N, 2)`` observed corner pixels.
        n_cameras, n_views: sizes of the parameter blocks.
    """

    board_points: np.ndarray
    obs_cam: np.ndarray
    obs_view: np.ndarray
    obs_uv: np.ndarray
    n_cameras: int
    n_views: int

    def __post_init__(self):
        self.board_points = np.asarray(self.board_points, dtype=np.float64)
        self.obs_cam = np.asarray(self.obs_cam, dtype=np.int64)
        self.obs_view = np.asarray(self.obs_view, dtype=np.int64)
        self.obs_uv = np.asarray(self.obs_uv, dtype=np.float64)
        O, N = self.obs_cam.shape[0], self.board_points.shape[0]
        if self.board_points.shape != (N, 3) or self.obs_view.shape != (O,) or self.obs_uv.shape != (O, N, 2):
            raise ValueError(
                f"Problem: inconsistent shapes board {self.board_points.shape}, cams {self.obs_cam.shape}, "
                f"views {self.obs_view.shape}, uv {self.obs_uv.shape}"
            )
        if O and (self.obs_cam.max() >= self.n_cameras or self.obs_view.max() >= self.n_views):
            raise ValueError("Problem: observation index out of range")

    @property
    def n_obs(self) -> int:
        return int(self.obs_cam.shape[0])

    @property
    def n_points(self) -> int:
        return self.n_obs * self.board_points.shape[0]

    def subset(self, keep: np.ndarray) -> "Problem":
        """The problem with only the observations where ``keep`` ``(O,)`` is True (same indices)."""
        keep = np.asarray(keep, dtype=bool)
        return Problem(self.board_points, self.obs_cam[keep], self.obs_view[keep], self.obs_uv[keep],
                       self.n_cameras, self.n_views)


@dataclass
class State:
    """Parameter values: ``theta`` ``(C, 9)``, ``cam_pose`` ``(C, 6)`` (``T_c_ref``; row 0 zeros)
    and ``view_pose`` ``(V, 6)`` (``T_ref_board``), poses as ``(rotation vector, translation)``."""

    theta: np.ndarray
    cam_pose: np.ndarray
    view_pose: np.ndarray

    def copy(self) -> "State":
        return State(self.theta.copy(), self.cam_pose.copy(), self.view_pose.copy())


@dataclass
class Free:
    """Which parameters are estimated: ``theta`` ``(C, 9)``, ``cam`` ``(C,)``, ``view`` ``(V,)`` bools."""

    theta: np.ndarray
    cam: np.ndarray
    view: np.ndarray

    @classmethod
    def all(cls, problem: Problem, fix: tuple[str, ...] = ()) -> "Free":
        """Everything free except the reference camera's pose, unused views and the named intrinsics."""
        theta = np.ones((problem.n_cameras, 9), dtype=bool)
        for name in fix:
            theta[:, INTRINSIC_NAMES.index(name)] = False
        cam = np.zeros(problem.n_cameras, dtype=bool)
        cam[1:] = True
        cam &= np.isin(np.arange(problem.n_cameras), problem.obs_cam)
        view = np.isin(np.arange(problem.n_views), problem.obs_view)
        return cls(theta, cam, view)

    def layout(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """Column index of every parameter (-1 when fixed): ``theta (C, 9)``, ``cam (C, 6)``, ``view (V, 6)``; and n."""
        n = 0
        tcol = -np.ones(self.theta.shape, dtype=np.int64)
        k = int(self.theta.sum())
        tcol[self.theta] = np.arange(k)
        n += k
        ccol = -np.ones((self.cam.shape[0], 6), dtype=np.int64)
        k = int(self.cam.sum()) * 6
        ccol[self.cam] = n + np.arange(k).reshape(-1, 6)
        n += k
        vcol = -np.ones((self.view.shape[0], 6), dtype=np.int64)
        k = int(self.view.sum()) * 6
        vcol[self.view] = n + np.arange(k).reshape(-1, 6)
        n += k
        return tcol, ccol, vcol, n


@dataclass
class SolveInfo:
    """How a solve went: final RMS (px per corner), iterations, status text."""

    rms: float
    cost: float
    nfev: int
    njev: int
    status: int
    message: str
    success: bool
    extra: dict = field(default_factory=dict)


def _pack(state: State, free: Free) -> np.ndarray:
    return np.concatenate([state.theta[free.theta], state.cam_pose[free.cam].ravel(), state.view_pose[free.view].ravel()])


def _unpack(x: np.ndarray, base: State, free: Free) -> State:
    s = base.copy()
    k = int(free.theta.sum())
    s.theta[free.theta] = x[:k]
    nc = int(free.cam.sum()) * 6
    s.cam_pose[free.cam] = x[k : k + nc].reshape(-1, 6)
    s.view_pose[free.view] = x[k + nc :].reshape(-1, 6)
    return s


def _expand(problem: Problem, state: State):
    N = problem.board_points.shape[0]
    cam = np.repeat(problem.obs_cam, N)
    view = np.repeat(problem.obs_view, N)
    X = np.tile(problem.board_points, (problem.n_obs, 1))
    return cam, view, X


def residuals(problem: Problem, state: State) -> np.ndarray:
    """Projected minus observed pixels ``(O, N, 2)``."""
    cam, view, X = _expand(problem, state)
    R_c = so3_exp(state.cam_pose[:, :3])
    R_v = so3_exp(state.view_pose[:, :3])
    q = np.einsum("pij,pj->pi", R_v[view], X) + state.view_pose[view, 3:]
    p = np.einsum("pij,pj->pi", R_c[cam], q) + state.cam_pose[cam, 3:]
    uv = project_points(state.theta[cam], p)
    return uv.reshape(problem.obs_uv.shape) - problem.obs_uv


def observation_rms(problem: Problem, state: State) -> np.ndarray:
    """RMS reprojection error (px per corner) of every observation ``(O,)``."""
    r = residuals(problem, state)
    return np.sqrt((r**2).sum(-1).mean(-1))


def _jacobian(problem: Problem, state: State, free: Free, layout) -> tuple[np.ndarray, sp.csr_matrix]:
    tcol, ccol, vcol, n = layout
    cam, view, X = _expand(problem, state)
    uv, Jt, Jc, Jv = project_with_jacobians(state.theta, state.cam_pose, state.view_pose, cam, view, X, need_cam=free.cam)
    P = X.shape[0]
    cols = np.concatenate([tcol[cam], ccol[cam], vcol[view]], axis=1)  # (P, 21), ascending within a row
    vals = np.concatenate([Jt, Jc, Jv], axis=2)  # (P, 2, 21)
    C = np.broadcast_to(cols[:, None, :], vals.shape)
    m = C >= 0
    # rows are points x (u, v) in order and columns ascend within each row: the masked entries are
    # already in CSR order, so the matrix is built without sorting
    indptr = np.concatenate([[0], np.cumsum(m.reshape(2 * P, -1).sum(axis=1))])
    J = sp.csr_matrix((vals[m], C[m], indptr), shape=(2 * P, n))
    r = (uv.reshape(problem.obs_uv.shape) - problem.obs_uv).ravel()
    return r, J


def solve(problem: Problem, state: State, free: Free, max_nfev: int = 100, tol: float = 1e-10) -> tuple[State, SolveInfo]:
    """Minimise the squared reprojection error over the free parameters, from ``state``."""
    layout = free.layout()
    n = layout[3]
    m = 2 * problem.n_points
    if n == 0 or m < n:
        raise ValueError(f"solve: {m} residuals for {n} unknowns")
    cache: dict = {}

    def fun(x):
        s = _unpack(x, state, free)
        r, J = _jacobian(problem, s, free, layout)
        cache["x"], cache["J"] = x.copy(), J
        return r

    def jac(x):
        if "x" not in cache or not np.array_equal(cache["x"], x):
            fun(x)
        return cache["J"]

    x0 = _pack(state, free)
    # lsmr with tight tolerances: near-exact trust-region steps on the sparse Jacobian (the default
    # tolerances make the steps inexact and the solve crawl)
    res = least_squares(fun, x0, jac=jac, method="trf", x_scale="jac", tr_solver="lsmr",
                        tr_options={"atol": 1e-12, "btol": 1e-12}, ftol=tol, xtol=tol, gtol=tol, max_nfev=max_nfev)
    out = _unpack(res.x, state, free)
    rms = float(np.sqrt((res.fun**2).sum() / problem.n_points))
    info = SolveInfo(rms=rms, cost=float(res.cost), nfev=int(res.nfev), njev=int(res.njev or 0), status=int(res.status),
                     message=str(res.message), success=bool(res.status > 0))
    log.debug("solve: %d residuals, %d unknowns, rms %.4f px, %d evaluations (%s)", m, n, rms, res.nfev, res.message)
    return out, info


def lm_solve(problem: Problem, state: State, free: Free, max_iterations: int = 100, tol: float = 1e-10
             ) -> tuple[State, SolveInfo]:
    """Levenberg-Marquardt on the normal equations (``J^T J`` is small and dense: n <= a few hundred).

    Marquardt's diagonal damping with Nielsen's update of the damping factor; stops when the
    relative decrease of the cost or the relative step falls below ``tol``. Used for the
    per-camera solves; the joint refinement uses :func:`solve` (scipy).
    """
    layout = free.layout()
    n = layout[3]
    m = 2 * problem.n_points
    if n == 0 or m < n:
        raise ValueError(f"lm_solve: {m} residuals for {n} unknowns")
    x = _pack(state, free)
    r, J = _jacobian(problem, _unpack(x, state, free), free, layout)
    cost = float(r @ r)
    JtJ = (J.T @ J).toarray()
    g = J.T @ r
    mu = 1e-3  # relative to the diagonal (Marquardt scaling)
    nu = 2.0
    nfev = 1
    status, message = 0, "the maximum number of iterations was reached"
    for _ in range(max_iterations):
        D = np.maximum(np.diag(JtJ), 1e-12 * max(float(np.max(np.diag(JtJ))), 1e-300))
        try:
            dx = -np.linalg.solve(JtJ + mu * np.diag(D), g)
        except np.linalg.LinAlgError:
            mu *= nu
            nu *= 2
            continue
        x_new = x + dx
        r_new, J_new = _jacobian(problem, _unpack(x_new, state, free), free, layout)
        nfev += 1
        cost_new = float(r_new @ r_new)
        predicted = float(dx @ (mu * D * dx - g))  # cost decrease predicted by the damped model
        rho = (cost - cost_new) / predicted if predicted > 0 else -1.0
        if rho > 0:
            small_step = np.linalg.norm(dx) <= tol * (np.linalg.norm(x) + tol)
            small_gain = cost - cost_new <= tol * cost
            x, r, J, cost = x_new, r_new, J_new, cost_new
            JtJ = (J.T @ J).toarray()
            g = J.T @ r
            mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
            if small_step or small_gain:
                status, message = 1, "converged"
                break
        else:
            mu *= nu
            nu *= 2.0
            if nu > 1e12:
                status, message = 2, "no further decrease"
                break
    out = _unpack(x, state, free)
    rms = float(np.sqrt(cost / problem.n_points))
    log.debug("lm_solve: %d residuals, %d unknowns, rms %.4f px, %d evaluations (%s)", m, n, rms, nfev, message)
    return out, SolveInfo(rms=rms, cost=0.5 * cost, nfev=nfev, njev=nfev, status=status, message=message, success=status > 0)


def covariance(problem: Problem, state: State, free: Free) -> tuple[np.ndarray, float, tuple]:
    """Covariance ``(n, n)`` of the free parameters at ``state``, ``sigma²`` and the layout.

    ``cov = (J^T J)^-1 sigma²``, ``sigma² = |r|² / (m - n)``. A singular ``J^T J`` (a parameter
    the data does not constrain) gives infinite variances for the affected parameters.
    """
    layout = free.layout()
    n = layout[3]
    r, J = _jacobian(problem, state, free, layout)
    m = r.size
    dof = max(m - n, 1)
    sigma2 = float(r @ r) / dof
    JtJ = (J.T @ J).toarray()
    # scale for conditioning: columns of very different magnitude (fx vs k3)
    d = np.sqrt(np.maximum(np.diag(JtJ), 1e-300))
    A = JtJ / d[:, None] / d[None, :]
    try:
        Ainv = np.linalg.inv(A)
        if not np.all(np.isfinite(Ainv)) or np.linalg.cond(A) > 1e14:
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:
        Ainv = np.linalg.pinv(A, rcond=1e-12)
        bad = np.abs(np.diag(A @ Ainv) - 1) > 1e-3
        Ainv[bad, bad] = np.inf
    cov = Ainv / d[:, None] / d[None, :] * sigma2
    return cov, sigma2, layout

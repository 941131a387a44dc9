"""Step 3 of :mod:`~directfusion.calib.pipeline`: every camera calibrated alone, and its model chosen.

Zhang's closed-form K and board poses from the homographies, then a least-squares refinement of
K, distortion (k1 k2 p1 p2 k3) and poses; views whose residual is far above the others' are left
out one at a time (:func:`find_outlier`, shared with the joint solve) and the camera re-solved.
The distortion terms the data does not support are then dropped (:func:`select_distortion`,
Wald tests), and so are the high radial terms of a model that folds over inside the image
(:func:`require_monotonic`). The result seeds the joint solve of the rig.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from directfusion.calib.board import Board
from directfusion.calib.findings import Findings
from directfusion.calib.model import INTRINSIC_NAMES
from directfusion.calib.observations import CameraObservations
from directfusion.calib.solver import Free, Problem, SolverConfig, State, covariance, lm_solve, observation_rms
from directfusion.calib.zhang import homographies, intrinsics_from_homographies, poses_from_homographies
from directfusion.geometry import make_T, so3_exp, so3_log

log = logging.getLogger(__name__)

__all__ = ["SingleCamera", "calibrate_alone", "select_distortion", "require_monotonic", "find_outlier",
           "intrinsic_std", "build_problem", "radial_fold", "pose6", "pose_T", "theta_of"]


@dataclass
class SingleCamera:
    """One camera calibrated alone: intrinsics ``theta`` (9,), board pose per used view, RMS, the
    standard deviations of ``theta``, and the terms held fixed (``solver.fix`` plus dropped ones)."""

    theta: np.ndarray
    T_cam_board: dict[str, np.ndarray]
    view_rms: dict[str, float]
    rms: float
    init: str
    std: np.ndarray
    keys: list[str]
    fixed: tuple[str, ...] = ()
    selection: list[dict[str, Any]] = field(default_factory=list)


# -- parameter layouts ---------------------------------------------------------------------------
def pose6(T: np.ndarray) -> np.ndarray:
    """``(..., 4, 4)`` -> ``(..., 6)`` (rotation vector, translation)."""
    return np.concatenate([so3_log(T[..., :3, :3]), T[..., :3, 3]], axis=-1)


def pose_T(p: np.ndarray) -> np.ndarray:
    """``(..., 6)`` (rotation vector, translation) -> ``(..., 4, 4)``."""
    return make_T(so3_exp(p[..., :3]), p[..., 3:])


def theta_of(K: np.ndarray, dist: Sequence[float] = (0, 0, 0, 0, 0)) -> np.ndarray:
    """``fx fy cx cy k1 k2 p1 p2 k3`` of a camera matrix and its distortion."""
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], *dist], dtype=np.float64)


def build_problem(board: Board, cams: list[str], obs: Mapping[str, CameraObservations],
                  view_of: Mapping[tuple[str, str], int], n_views: int) -> tuple[Problem, list[tuple[str, str]]]:
    """The least-squares problem of the observations ``(camera, key)`` in ``view_of``, and their order."""
    items = [(c, k) for c in cams for k in obs[c].corners if (c, k) in view_of]
    prob = Problem(
        board.object_points(),
        np.array([cams.index(c) for c, _ in items], dtype=np.int64),
        np.array([view_of[(c, k)] for c, k in items], dtype=np.int64),
        np.array([obs[c].corners[k] for c, k in items]).reshape(len(items), board.n_corners, 2),
        len(cams),
        n_views,
    )
    return prob, items


def intrinsic_std(cov: np.ndarray, layout, cam: int) -> np.ndarray:
    """Standard deviations of camera ``cam``'s nine intrinsics (0 where fixed)."""
    tcol = layout[0]
    std = np.zeros(9)
    for j in range(9):
        c = tcol[cam, j]
        if c >= 0:
            std[j] = np.sqrt(max(cov[c, c], 0.0))
    return std


# -- outliers ------------------------------------------------------------------------------------
def find_outlier(rms: np.ndarray, keep: np.ndarray, cfg: SolverConfig, min_views: int,
                 group: np.ndarray | None = None) -> int | None:
    """Index of the worst observation if it is an outlier within its group (camera), else None.

    A group keeps at least ``min_views`` observations; the worst one is an outlier above
    ``outlier_factor`` x the median of the others (and above ``outlier_min_px``); of several
    groups, the one furthest above its limit.
    """
    group = np.zeros(len(rms), dtype=np.int64) if group is None else group
    best, best_ratio = None, 1.0
    for g in np.unique(group[keep]):
        idx = np.flatnonzero(keep & (group == g))
        if len(idx) <= min_views:
            continue
        i = idx[np.argmax(rms[idx])]
        others = np.median(rms[idx[idx != i]])
        limit = max(cfg.outlier_factor * others, cfg.outlier_min_px)
        if rms[i] > limit and rms[i] / limit > best_ratio:
            best, best_ratio = int(i), rms[i] / limit
    return best


# -- one camera ----------------------------------------------------------------------------------
def calibrate_alone(obs: CameraObservations, board: Board, cfg: SolverConfig, min_views: int,
                    findings: Findings) -> SingleCamera:
    """Zhang's initialisation and a least-squares refinement of one camera, rejecting outlier views.

    The views left out are removed from ``obs.corners`` (the joint solve uses the same ones).
    """
    keys = list(obs.corners)
    uv = np.array([obs.corners[k] for k in keys])
    obj = board.object_points()
    H = homographies(np.broadcast_to(obj[:, :2], (len(keys),) + obj[:, :2].shape), uv)
    K, how = intrinsics_from_homographies(H, obs.size)
    T = poses_from_homographies(K, H)
    view_of = {(obs.name, k): i for i, k in enumerate(keys)}
    prob, items = build_problem(board, [obs.name], {obs.name: obs}, view_of, len(keys))
    state = State(theta_of(K)[None], np.zeros((1, 6)), pose6(T))
    free = Free.all(prob, cfg.fix)
    state, info = lm_solve(prob, state, free, max_iterations=cfg.max_evaluations)
    keep = np.ones(prob.n_obs, dtype=bool)
    while cfg.reject_outliers:
        rms = observation_rms(prob, state)
        worst = find_outlier(rms, keep, cfg, min_views)
        if worst is None:
            break
        others = np.median(rms[keep & (np.arange(len(rms)) != worst)])
        findings.reject(
            obs.name, items[worst][1],
            f"reprojection RMS {rms[worst]:.2f} px, {rms[worst] / max(others, 1e-9):.1f}x the median "
            f"{others:.2f} px of the other views (blurred, moved or misdetected?)",
            "camera", str(obs.paths.get(items[worst][1], "")) or None)
        keep[worst] = False
        sub = prob.subset(keep)
        free = Free.all(sub, cfg.fix)
        state, info = lm_solve(sub, state, free, max_iterations=cfg.max_evaluations)
    sub = prob.subset(keep)
    fixed = tuple(cfg.fix)
    selection: list[dict[str, Any]] = []
    if cfg.select_distortion and cfg.mode == "joint":
        state, fixed, selection = select_distortion(sub, state, fixed, cfg)
        state, fixed = require_monotonic(sub, state, fixed, obs.size, selection, cfg)
    free = Free.all(sub, fixed)
    cov, _, layout = covariance(sub, state, free)
    std = intrinsic_std(cov, layout, 0)
    rms = observation_rms(prob, state)
    used = [items[i][1] for i in np.flatnonzero(keep)]
    for k in list(obs.corners):
        if k not in used:
            del obs.corners[k]
    T_cb = {k: pose_T(state.view_pose[view_of[(obs.name, k)]]) for k in used}
    n_pts = keep.sum() * board.n_corners
    total_rms = float(np.sqrt(np.sum(rms[keep] ** 2 * board.n_corners) / n_pts))
    log.info("camera %s alone: %d views, RMS %.3f px, K init %s", obs.name, len(used), total_rms, how)
    return SingleCamera(state.theta[0].copy(), T_cb, {items[i][1]: float(rms[i]) for i in np.flatnonzero(keep)},
                        total_rms, how, std, used, fixed, selection)


# -- the distortion model ------------------------------------------------------------------------
def select_distortion(prob: Problem, state: State, fixed: tuple[str, ...], cfg: SolverConfig
                      ) -> tuple[State, tuple[str, ...], list[dict[str, Any]]]:
    """Backward elimination of distortion terms by Wald tests (one camera).

    Candidates, in hierarchy: ``(p1, p2)`` together, ``k3``; ``k2`` once ``k3`` is out; ``k1``
    once ``k2`` is out. The candidate with the smallest Wald statistic
    ``theta_g^T Cov_gg^-1 theta_g`` (relative to its chi-square quantile at
    ``1 - selection_p``) is dropped while it is below that quantile. Between drops the
    estimate and covariance are updated by the linearised constraint ``theta_g = 0``
    (``theta -= C_.g C_gg^-1 theta_g``, ``C -= C_.g C_gg^-1 C_g.``); the camera is re-solved once
    with the terms that remain.
    """
    from scipy.special import chdtri  # chdtri(k, p) = chi-square quantile at 1 - p (scipy.stats is slow to import)

    fixed = tuple(fixed)
    free = Free.all(prob, fixed)
    cov, _, layout = covariance(prob, state, free)
    x = np.zeros(layout[3])
    tcol = layout[0][0]
    for j in range(9):
        if tcol[j] >= 0:
            x[tcol[j]] = state.theta[0, j]
    alive = np.ones(layout[3], dtype=bool)
    tests: list[dict[str, Any]] = []
    dropped: tuple[str, ...] = ()
    while True:
        out = set(fixed) | set(dropped)
        cands = []
        if not {"p1", "p2"} <= out:
            cands.append(tuple(n for n in ("p1", "p2") if n not in out))
        for n, needs in (("k3", None), ("k2", "k3"), ("k1", "k2")):
            if n not in out and (needs is None or needs in out):
                cands.append((n,))
        if not cands:
            break
        best = None
        for g in cands:
            cols = [int(tcol[INTRINSIC_NAMES.index(n)]) for n in g]
            C = cov[np.ix_(cols, cols)]
            try:
                W = float(x[cols] @ np.linalg.solve(C, x[cols]))
            except np.linalg.LinAlgError:
                W = 0.0
            limit = float(chdtri(len(g), cfg.selection_p))
            if best is None or W / limit < best[1] / best[2]:
                best = (g, W, limit, cols)
        g, W, limit, cols = best
        drop = W < limit
        tests.append({"terms": list(g), "wald": round(W, 3), "limit": round(limit, 3), "dropped": bool(drop)})
        if not drop:
            break
        # condition on theta_g = 0
        A = cov[:, cols] @ np.linalg.inv(cov[np.ix_(cols, cols)])
        x = x - A @ x[cols]
        cov = cov - A @ cov[cols, :]
        x[cols] = 0.0
        alive[cols] = False
        dropped = dropped + g
    if not dropped:
        return state, fixed, tests
    fixed = fixed + dropped
    new = state.copy()
    for j in range(9):
        if tcol[j] >= 0:
            new.theta[0, j] = x[tcol[j]]
    for n in dropped:
        new.theta[0, INTRINSIC_NAMES.index(n)] = 0.0
    new, _ = lm_solve(prob, new, Free.all(prob, fixed), max_iterations=cfg.max_evaluations)
    return new, fixed, tests


def radial_fold(theta: np.ndarray, size: tuple[int, int]) -> float | None:
    """Smallest normalised radius inside the image where ``r f(r²)`` stops increasing, or None.

    ``theta`` ``(9,)`` intrinsics; the image reaches radius ``max |((u, v) - c) / f|`` over its corners.
    """
    fx, fy, cx, cy, k1, k2, _p1, _p2, k3 = theta
    w, h = size
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])
    r_c = float(np.max(np.hypot((corners[:, 0] - cx) / fx, (corners[:, 1] - cy) / fy)))
    r = np.linspace(0.0, r_c, 200)
    r2 = r * r
    d = 1 + 3 * k1 * r2 + 5 * k2 * r2**2 + 7 * k3 * r2**3  # d/dr of r (1 + k1 r² + k2 r⁴ + k3 r⁶)
    bad = np.flatnonzero(d <= 0)
    return float(r[bad[0]]) if bad.size else None


def require_monotonic(prob: Problem, state: State, fixed: tuple[str, ...], size: tuple[int, int],
                      selection: list[dict[str, Any]], cfg: SolverConfig) -> tuple[State, tuple[str, ...]]:
    """Drop the highest radial terms (k3, then k2) while the fitted radial distortion folds over
    inside the image (``d(r f(r²))/dr <= 0`` somewhere up to the image corners): such a model is
    not invertible there, a sign of a polynomial fitted beyond the data (mrcal's "valid
    intrinsics region" problem)."""
    for term in ("k3", "k2"):
        r_max = radial_fold(state.theta[0], size)
        if r_max is None or term in fixed:
            if r_max is None:
                break
            continue
        selection.append({"terms": [term], "dropped": True,
                          "reason": f"radial distortion folds over at r = {r_max:.3f} inside the image (not invertible)"})
        fixed = fixed + (term,)
        state = state.copy()
        state.theta[0, INTRINSIC_NAMES.index(term)] = 0.0
        state, _ = lm_solve(prob, state, Free.all(prob, fixed), max_iterations=cfg.max_evaluations)
    return state, fixed

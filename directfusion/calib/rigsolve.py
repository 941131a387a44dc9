"""Steps 4-6 of :mod:`~directfusion.calib.pipeline`: the rig from the cameras calibrated alone.

Two solver modes, each a function from the observations and the per-camera solutions
(:class:`~directfusion.calib.single.SingleCamera`) to a :class:`RigSolution`:

* :func:`refine_jointly` (``mode: joint``): extrinsics ``T_c_ref`` from every view two cameras
  saw (eq. 2: ``T_c_board T_ref_board^-1``), combined robustly (:func:`initial_extrinsics`), then
  one least-squares refinement of all intrinsics, distortion, extrinsics and board poses,
  rejecting observations that disagree with the rest, and the covariance at the optimum;
* :func:`opencv_style` (``mode: opencv``): what a bare OpenCV script does (``calibrateCamera``
  per camera, then ``stereoCalibrate`` with the intrinsics fixed, per camera against the
  reference), for like-for-like comparisons.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import cv2
import numpy as np

from directfusion.calib.averaging import robust_mean_pose
from directfusion.calib.board import Board
from directfusion.calib.findings import Findings
from directfusion.calib.model import INTRINSIC_NAMES, project_points
from directfusion.calib.observations import CameraObservations
from directfusion.calib.single import SingleCamera, build_problem, find_outlier, intrinsic_std, pose6, pose_T
from directfusion.calib.solver import (Free, Problem, SolverConfig, State, covariance, lm_solve, observation_rms,
                                       residuals, solve)
from directfusion.camera import Distortion, Intrinsics
from directfusion.errors import CalibrationError
from directfusion.geometry import inv_T

__all__ = ["CameraResult", "ExtrinsicsResult", "RigSolution", "coverage", "initial_extrinsics", "refine_jointly",
           "opencv_style"]


@dataclass
class CameraResult:
    """One camera's calibration.

    Attributes:
        intrinsics: K and distortion (``plumb_bob``, OpenCV's model).
        std: standard deviation of each of ``fx fy cx cy k1 k2 p1 p2 k3`` (0 when fixed).
        rms_px: RMS reprojection error per corner in the final solve.
        keys: views used in the final solve.
        view_rms: RMS per used view.
        corners, residuals: per used view, ``(N, 2)`` observed corners and projected-minus-observed.
        coverage: fraction of the image covered by the union of the boards' outlines.
        init: how K was initialised (``zhang``, ``centred`` or ``guess``).
        alone: this camera calibrated by itself (intrinsics, std, rms_px), before the joint solve.
        images: number of images given for this camera.
        fixed: intrinsics held at their initial value / 0 (``solver.fix`` plus dropped terms).
        selection: the distortion-term tests (terms, Wald statistic, limit, dropped).
    """

    name: str
    size: tuple[int, int]
    intrinsics: Intrinsics
    std: dict[str, float]
    rms_px: float
    keys: list[str]
    view_rms: dict[str, float]
    corners: dict[str, np.ndarray]
    residuals: dict[str, np.ndarray]
    coverage: float
    init: str
    alone: dict[str, Any]
    images: int = 0
    fixed: list[str] = field(default_factory=list)
    selection: list[dict[str, Any]] = field(default_factory=list)


@dataclass
class ExtrinsicsResult:
    """``T_ref_cam`` of a non-reference camera, its standard deviations and the views that gave it.

    ``std_rotation_deg`` are the standard deviations of the rotation vector of ``T_ref_cam``
    (degrees, about the reference camera's axes), ``std_translation_m`` of its translation.
    ``spread_deg`` / ``spread_m`` are the median deviations of the per-view estimates (eq. 2)
    from their robust mean.
    """

    camera: str
    parent: str
    T_ref_cam: np.ndarray
    std_rotation_deg: np.ndarray
    std_translation_m: np.ndarray
    pairs: list[str]
    spread_deg: float
    spread_m: float


@dataclass
class RigSolution:
    """What a solver mode returns: per camera and per extrinsic, the overall RMS and solver figures."""

    cameras: dict[str, CameraResult]
    extrinsics: dict[str, ExtrinsicsResult]
    rms_px: float
    solver: dict[str, Any]


def coverage(corners: Sequence[np.ndarray], size: tuple[int, int], board: Board) -> float:
    """Fraction of the image inside the union of the outlines (convex hulls) of ``corners``."""
    w, h = size
    s = 4.0
    mask = np.zeros((int(np.ceil(h / s)), int(np.ceil(w / s))), np.uint8)
    for c in corners:
        hull = cv2.convexHull((np.asarray(c) / s).astype(np.float32)).astype(np.int32)
        cv2.fillConvexPoly(mask, hull, 1)
    return float(mask.mean())


def _intrinsics(theta: np.ndarray, size: tuple[int, int], fix: Sequence[str]) -> Intrinsics:
    coeffs = tuple(float(c) for c in theta[4:9])
    dist_fixed = all(n in fix for n in ("k1", "k2", "p1", "p2", "k3"))
    dist = Distortion() if dist_fixed and not any(coeffs) else Distortion("plumb_bob", coeffs)
    return Intrinsics(size[0], size[1], *(float(v) for v in theta[:4]), distortion=dist)


def _inv_pose_cov(p: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Covariance of ``inv(T(p))`` as (rotation vector, translation), by a central-difference Jacobian."""
    def f(q):
        return pose6(inv_T(pose_T(q)))

    A = np.zeros((6, 6))
    h = 1e-7
    for i in range(6):
        d = np.zeros(6)
        d[i] = h
        A[:, i] = (f(p + d) - f(p - d)) / (2 * h)
    return f(p), A @ cov @ A.T


# -- 4: extrinsics from pairs ----------------------------------------------------------------------
def initial_extrinsics(observations: Mapping[str, CameraObservations], singles: Mapping[str, SingleCamera],
                       board: Board, cfg: SolverConfig, findings: Findings
                       ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]], set[tuple[str, str]]]:
    """``T_c_ref`` for every camera from paired views, placing cameras one by one from the reference.

    Returns the poses, per camera the pairing details, and the (camera, key) observations that
    were unpaired (their pair disagreed with the others).
    """
    cams = list(observations)
    ref = cams[0]
    placed: dict[str, np.ndarray] = {ref: np.eye(4)}
    details: dict[str, dict[str, Any]] = {}
    unpaired: set[tuple[str, str]] = set()
    board_scale = board.square
    while len(placed) < len(cams):
        best = None
        for c in cams:
            if c in placed:
                continue
            for p in placed:
                shared = [k for k in singles[c].keys if k in singles[p].T_cam_board and (p, k) not in unpaired]
                if shared and (best is None or len(shared) > len(best[2])):
                    best = (c, p, shared)
        if best is None:
            missing = [c for c in cams if c not in placed]
            raise CalibrationError(
                f"no common stems between camera(s) {', '.join(missing)} and {', '.join(placed)}: "
                "images taken at the same moment must have the same file stem in every camera folder")
        c, p, shared = best
        Ts = np.stack([singles[c].T_cam_board[k] @ inv_T(singles[p].T_cam_board[k]) for k in shared])
        T_cp, ang, dist = robust_mean_pose(Ts)
        if len(shared) >= 3 and cfg.reject_outliers:
            med_a, med_d = np.median(ang), np.median(dist)
            bad = (ang > max(cfg.pair_factor * med_a, cfg.pair_min_deg)) | (dist > max(cfg.pair_factor * med_d, cfg.pair_min_squares * board_scale))
            if bad.any() and (~bad).sum() >= 1:
                for k, a, d in zip(np.array(shared)[bad], ang[bad], dist[bad]):
                    findings.reject(
                        c, str(k),
                        f"pair with {p} disagrees with the other pairs by {a:.2f}° / {d / board_scale:.2f} squares "
                        f"(not taken at the same moment?); used for {c}'s intrinsics only",
                        "pair", str(observations[c].paths.get(str(k), "")) or None)
                    unpaired.add((c, str(k)))
                keep_k = [k for k, b in zip(shared, bad) if not b]
                Ts = Ts[~bad]
                T_cp, ang, dist = robust_mean_pose(Ts)
                shared = keep_k
        placed[c] = T_cp @ placed[p]
        details[c] = {"parent": p, "pairs": list(shared), "spread_deg": float(np.median(ang)), "spread_m": float(np.median(dist))}
        if len(shared) < 3:
            findings.warn(f"camera {c}: extrinsics from only {len(shared)} view(s) shared with {p} (3 or more recommended)")
    return placed, details, unpaired


# -- 5-6: the joint solve --------------------------------------------------------------------------
def refine_jointly(observations: Mapping[str, CameraObservations], singles: Mapping[str, SingleCamera], board: Board,
                   cfg: SolverConfig, min_views: int, findings: Findings) -> RigSolution:
    """One least-squares solve of every camera's intrinsics, the extrinsics and the board poses."""
    cams = list(observations)
    T_c_ref, details, unpaired = (
        initial_extrinsics(observations, singles, board, cfg, findings) if len(cams) > 1
        else ({cams[0]: np.eye(4)}, {}, set())
    )
    # one view per key; unpaired observations get views of their own
    view_of: dict[tuple[str, str], int] = {}
    keys: dict[str, int] = {}
    view_init: list[np.ndarray] = []
    for c in cams:
        for k in singles[c].keys:
            T_ref_board = inv_T(T_c_ref[c]) @ singles[c].T_cam_board[k]
            if (c, k) in unpaired:
                view_of[(c, k)] = len(view_init)
                view_init.append(T_ref_board)
                continue
            if k not in keys:
                keys[k] = len(view_init)
                view_init.append(T_ref_board)
            view_of[(c, k)] = keys[k]
    prob, items = build_problem(board, cams, observations, view_of, len(view_init))
    state = State(np.stack([singles[c].theta for c in cams]), np.stack([pose6(T_c_ref[c]) for c in cams]),
                  pose6(np.stack(view_init)))
    state.cam_pose[0] = 0.0
    fixed = [singles[c].fixed for c in cams]

    def free_of(p: Problem) -> Free:
        f = Free.all(p)
        for ci, names in enumerate(fixed):
            for n in names:
                f.theta[ci, INTRINSIC_NAMES.index(n)] = False
        return f

    free = free_of(prob)
    state, info = solve(prob, state, free, max_nfev=cfg.max_evaluations)
    keep = np.ones(prob.n_obs, dtype=bool)
    while cfg.reject_outliers and len(cams) > 1:
        rms = observation_rms(prob, state)
        worst = find_outlier(rms, keep, cfg, min_views, prob.obs_cam)
        if worst is None:
            break
        c, k = items[worst]
        idx = np.flatnonzero(keep & (prob.obs_cam == prob.obs_cam[worst]))
        others = np.median(rms[idx[idx != worst]])
        findings.reject(
            c, k, f"in the joint solve: RMS {rms[worst]:.2f} px, {rms[worst] / max(others, 1e-9):.1f}x the median "
                  f"{others:.2f} px of {c}'s other views (disagrees with the other cameras' view of the board)",
            "joint", str(observations[c].paths.get(k, "")) or None)
        keep[worst] = False
        sub = prob.subset(keep)
        state, info = solve(sub, state, free_of(sub), max_nfev=cfg.max_evaluations)
    sub = prob.subset(keep)
    free = free_of(sub)
    cov, sigma2, layout = covariance(sub, state, free)
    res = residuals(prob, state)
    rms_obs = observation_rms(prob, state)
    cam_results = {}
    for ci, c in enumerate(cams):
        idx = [i for i in np.flatnonzero(keep) if prob.obs_cam[i] == ci]
        used = [items[i][1] for i in idx]
        r = res[idx]
        cam_results[c] = CameraResult(
            name=c, size=observations[c].size,
            intrinsics=_intrinsics(state.theta[ci], observations[c].size, fixed[ci]),
            std=dict(zip(INTRINSIC_NAMES, map(float, intrinsic_std(cov, layout, ci)))),
            rms_px=float(np.sqrt(np.mean(np.sum(r**2, -1)))),
            keys=used,
            view_rms={items[i][1]: float(rms_obs[i]) for i in idx},
            corners={items[i][1]: prob.obs_uv[i] for i in idx},
            residuals={items[i][1]: res[i] for i in idx},
            coverage=coverage([prob.obs_uv[i] for i in idx], observations[c].size, board),
            init=singles[c].init,
            alone={"intrinsics": _intrinsics(singles[c].theta, observations[c].size, fixed[ci]).to_dict(),
                   "std": dict(zip(INTRINSIC_NAMES, map(float, singles[c].std))), "rms_px": singles[c].rms},
            fixed=list(fixed[ci]), selection=singles[c].selection,
        )
    extrinsics = {}
    for ci, c in enumerate(cams[1:], start=1):
        cols = layout[1][ci]
        p = state.cam_pose[ci]
        if cols[0] >= 0:
            p_inv, cov_inv = _inv_pose_cov(p, cov[np.ix_(cols, cols)])
            std = np.sqrt(np.maximum(np.diag(cov_inv), 0))
        else:  # pragma: no cover - a camera without observations has been rejected earlier
            p_inv, std = pose6(inv_T(pose_T(p))), np.full(6, np.inf)
        d = details.get(c, {})
        extrinsics[c] = ExtrinsicsResult(c, d.get("parent", cams[0]), pose_T(p_inv), np.degrees(std[:3]), std[3:],
                                         d.get("pairs", []), d.get("spread_deg", float("nan")), d.get("spread_m", float("nan")))
    total_rms = float(np.sqrt(np.mean(np.sum(res[keep] ** 2, -1))))
    return RigSolution(cam_results, extrinsics, total_rms,
                       {"evaluations": info.nfev, "status": info.message, "sigma_px": float(np.sqrt(sigma2)),
                        "residuals": int(2 * sub.n_points), "unknowns": int(layout[3])})


# -- mode opencv -------------------------------------------------------------------------------------
def opencv_style(observations: Mapping[str, CameraObservations], singles: Mapping[str, SingleCamera], board: Board,
                 cfg: SolverConfig) -> RigSolution:
    """Per-camera intrinsics (as ``calibrateCamera``), then each camera's ``T_c_ref`` with the
    intrinsics fixed from the views it shares with the reference (as ``stereoCalibrate`` with
    ``CALIB_FIX_INTRINSIC``)."""
    cams = list(observations)
    ref = cams[0]
    cam_results = {}
    for c in cams:
        s = singles[c]
        uv = [observations[c].corners[k] for k in s.keys]
        r = []
        for k in s.keys:
            T = s.T_cam_board[k]
            p = board.object_points() @ T[:3, :3].T + T[:3, 3]
            r.append(project_points(np.repeat(s.theta[None], len(p), 0), p) - observations[c].corners[k])
        cam_results[c] = CameraResult(
            name=c, size=observations[c].size, intrinsics=_intrinsics(s.theta, observations[c].size, cfg.fix),
            std=dict(zip(INTRINSIC_NAMES, map(float, s.std))), rms_px=s.rms, keys=list(s.keys),
            view_rms=dict(s.view_rms), corners={k: observations[c].corners[k] for k in s.keys},
            residuals=dict(zip(s.keys, r)), coverage=coverage(uv, observations[c].size, board), init=s.init,
            alone={"intrinsics": _intrinsics(s.theta, observations[c].size, cfg.fix).to_dict(),
                   "std": dict(zip(INTRINSIC_NAMES, map(float, s.std))), "rms_px": s.rms},
            fixed=list(s.fixed),
        )
    extrinsics = {}
    for c in cams[1:]:
        shared = [k for k in singles[c].keys if k in singles[ref].T_cam_board]
        if not shared:
            raise CalibrationError(f"no common stems between cameras {ref} and {c}: images taken at the same "
                                   "moment must have the same file stem in both folders")
        view_of = {(cc, k): i for i, k in enumerate(shared) for cc in (ref, c)}
        prob, items = build_problem(board, [ref, c], observations, view_of, len(shared))
        Ts = np.stack([singles[c].T_cam_board[k] @ inv_T(singles[ref].T_cam_board[k]) for k in shared])
        T_c_ref, ang, dist = robust_mean_pose(Ts)
        state = State(np.stack([singles[ref].theta, singles[c].theta]), np.stack([np.zeros(6), pose6(T_c_ref)]),
                      pose6(np.stack([singles[ref].T_cam_board[k] for k in shared])))
        free = Free.all(prob)
        free.theta[:] = False
        state, info = lm_solve(prob, state, free, max_iterations=cfg.max_evaluations)
        cov, _, layout = covariance(prob, state, free)
        cols = layout[1][1]
        p_inv, cov_inv = _inv_pose_cov(state.cam_pose[1], cov[np.ix_(cols, cols)])
        std = np.sqrt(np.maximum(np.diag(cov_inv), 0))
        extrinsics[c] = ExtrinsicsResult(c, ref, pose_T(p_inv), np.degrees(std[:3]), std[3:], shared,
                                         float(np.median(ang)), float(np.median(dist)))
    all_r = np.concatenate([np.concatenate(list(cr.residuals.values())) for cr in cam_results.values()])
    return RigSolution(cam_results, extrinsics, float(np.sqrt(np.mean(np.sum(all_r**2, -1)))), {"mode": "opencv"})

"""Trajectory evaluation: ATE after Horn/Umeyama alignment and RPE, numerically as evo computes them.

The pipeline (:meth:`Evaluator.run`) is evo's ``evo_ape -a`` / ``evo_rpe -a`` (``-as`` with Sim(3)):

1. **associate** (:func:`associate`): each pose of the trajectory with fewer poses is matched to
   the pose of the other nearest in time, at most ``max_diff`` seconds away (ties go to the earlier
   one; a pose of the longer trajectory may serve twice), as ``evo.core.sync.associate_trajectories``;
2. **align** (:func:`umeyama`): the estimate's positions are aligned to the ground truth's with
   Umeyama's least-squares method, a rotation and translation (SE(3)) or also a scale (Sim(3));
   the scale multiplies every estimated translation, then the rigid transform is applied;
3. **ATE** (:func:`ate_errors`): per pose, the distance between aligned estimated and true positions;
4. **RPE** (:func:`rpe_errors`): for index pairs ``(0, d), (d, 2d), ...`` (``d = delta`` frames of
   the associated trajectories, evo's ``all_pairs`` off), ``E = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j)``; the
   translation error is ``|t(E)|`` and the rotation error the angle of ``R(E)`` in degrees.

Statistics (:func:`statistics`) are rmse, mean, median, std, min and max, as evo reports them.
"""

from __future__ import annotations

import io
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from directfusion.errors import OutputError, TrajectoryError
from directfusion.geometry import inv_T, make_T, rotation_angle_deg
from directfusion.io.atomic import atomic_write_bytes
from directfusion.io.trajectory import Trajectory

log = logging.getLogger(__name__)

__all__ = [
    "EvaluationConfig",
    "EvaluationResult",
    "Evaluator",
    "associate",
    "umeyama",
    "apply_alignment",
    "ate_errors",
    "rpe_errors",
    "statistics",
    "render_plot",
    "plot_format",
    "plot_trajectories",
    "PLOT_FORMATS",
]


@dataclass
class EvaluationConfig:
    """How ``evaluate`` compares an estimated trajectory with the ground truth."""

    max_diff: float = 0.02  #: largest timestamp difference of an associated pose pair, seconds
    sim3: bool = False  #: align with scale (Sim(3)) instead of SE(3), e.g. for monocular estimates
    delta: int = 1  #: RPE pose-pair distance, in frames of the associated trajectories


# -- the steps ------------------------------------------------------------------------------------
def associate(t_gt: np.ndarray, t_est: np.ndarray, max_diff: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(i_gt, i_est)`` ``(M,)`` of associated poses, in the order of the shorter trajectory.

    Timestamps ``(N,)`` are seconds, sorted. The shorter trajectory's poses (ground truth when
    both are as long) are each matched to the nearest pose of the other within ``max_diff``.
    """
    t_gt = np.asarray(t_gt, dtype=np.float64).reshape(-1)
    t_est = np.asarray(t_est, dtype=np.float64).reshape(-1)
    est_longer = len(t_est) > len(t_gt)
    short, long_ = (t_gt, t_est) if est_longer else (t_est, t_gt)
    if not len(short) or not len(long_):
        return np.zeros(0, int), np.zeros(0, int)
    j = np.searchsorted(long_, short, side="right")
    j = np.minimum(j, len(long_) - 1)
    diff_ub = long_[j] - short
    diff_lb = np.where(j > 0, short - long_[np.maximum(j - 1, 0)], np.inf)
    in_range = (short >= long_[0] - max_diff) & (short <= long_[-1] + max_diff)
    take_ub = (diff_ub <= max_diff) & (diff_ub < diff_lb)
    take_lb = ~take_ub & (diff_lb <= max_diff) & (diff_lb <= diff_ub)
    ok = in_range & (take_ub | take_lb)
    i_short = np.nonzero(ok)[0]
    i_long = np.where(take_ub, j, j - 1)[ok]
    return (i_short, i_long) if est_longer else (i_long, i_short)


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """``(R, t, s)`` minimising ``sum |dst_i - (s R src_i + t)|²`` over points ``(N, 3)`` (Umeyama 1991).

    ``s = 1`` unless ``with_scale``. Raises :class:`TrajectoryError` when the points are degenerate
    (fewer than two independent directions: all on one line, or all the same).
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise TrajectoryError(f"alignment needs two (N, 3) point sets, got {src.shape} and {dst.shape}")
    n = len(src)
    mu_s, mu_d = _mean(src), _mean(dst)
    xs, xd = src - mu_s, dst - mu_d
    # The spreads are divided by their largest coordinate first: squares of huge coordinates would
    # overflow, and R and s do not depend on a common scale of both point sets.
    k = max(float(np.abs(xs).max(initial=0.0)), float(np.abs(xd).max(initial=0.0)))
    if not np.isfinite(k):
        raise TrajectoryError(f"cannot align: the {n} associated positions spread beyond double precision")
    if k > 0:
        xs, xd = xs / k, xd / k
    var_s = float((xs * xs).sum()) / n
    cov = xd.T @ xs / n
    U, d, Vt = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < 2:
        raise TrajectoryError(
            f"cannot align: the {n} associated positions are degenerate (on one line or all equal)")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    s = float(np.trace(np.diag(d) @ S) / var_s) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return R, t, s


def _mean(x: np.ndarray) -> np.ndarray:
    """Column means of ``x`` ``(N, 3)`` that do not overflow for coordinates near the float limit."""
    k = float(np.abs(x).max(initial=0.0))
    return x.mean(0) if not (np.isfinite(k) and k > 1e300 / max(len(x), 1)) else (x / k).mean(0) * k


def apply_alignment(poses: np.ndarray, R: np.ndarray, t: np.ndarray, s: float = 1.0) -> np.ndarray:
    """Poses ``(N, 4, 4)`` with translations scaled by ``s``, then mapped by ``[R t]`` (left)."""
    P = np.array(poses, dtype=np.float64, copy=True)
    P[:, :3, 3] *= s
    return make_T(R, t)[None] @ P


def ate_errors(gt_positions: np.ndarray, est_positions: np.ndarray) -> np.ndarray:
    """``(N,)`` distances between positions ``(N, 3)``."""
    return _length(np.asarray(est_positions) - np.asarray(gt_positions))


def _length(v: np.ndarray) -> np.ndarray:
    """Euclidean lengths of vectors ``(..., 3)`` by ``hypot``: no overflow of the squares of huge coordinates."""
    return np.hypot(np.hypot(v[..., 0], v[..., 1]), v[..., 2])


def rpe_errors(gt_poses: np.ndarray, est_poses: np.ndarray, delta: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Relative pose errors over pairs ``(0, d), (d, 2d), ...`` of poses ``(N, 4, 4)``.

    Returns translation errors ``(M,)`` (units of the poses) and rotation errors ``(M,)`` degrees.
    """
    if delta < 1:
        raise TrajectoryError(f"RPE delta must be a positive number of frames, got {delta}")
    ids = np.arange(0, len(gt_poses), delta)
    i, j = ids[:-1], ids[1:]
    if not len(i):
        return np.zeros(0), np.zeros(0)
    Q, P = np.asarray(gt_poses), np.asarray(est_poses)
    Q_rel = inv_T(Q[i]) @ Q[j]
    P_rel = inv_T(P[i]) @ P[j]
    E = inv_T(Q_rel) @ P_rel
    return _length(E[:, :3, 3]), rotation_angle_deg(E[:, :3, :3])


def statistics(errors: np.ndarray) -> dict[str, float]:
    """rmse, mean, median, std, min, max of ``errors`` ``(N,)`` (N > 0)."""
    e = np.asarray(errors, dtype=np.float64)
    k = float(np.max(e))  # squares are taken of e / max(e): no overflow for huge errors
    u = e / k if np.isfinite(k) and k > 0 else e
    return {
        "rmse": float(np.sqrt(np.mean(u * u)) * (k if u is not e else 1.0)),
        "mean": float(np.mean(u) * (k if u is not e else 1.0)),
        "median": float(np.median(e)),
        "std": float(np.std(u) * (k if u is not e else 1.0)),
        "min": float(np.min(e)),
        "max": float(np.max(e)),
    }


# -- the pipeline ---------------------------------------------------------------------------------
@dataclass
class EvaluationResult:
    """What :meth:`Evaluator.run` measured (metres and degrees)."""

    config: EvaluationConfig
    matched: int  #: associated pose pairs
    est_poses: int  #: poses in the estimate
    gt_poses: int  #: poses in the ground truth
    timestamps: np.ndarray  #: (M,) ground-truth timestamps of the associated pairs
    gt: np.ndarray  #: (M, 4, 4) associated ground-truth poses
    est_aligned: np.ndarray  #: (M, 4, 4) associated estimated poses after alignment
    rotation: np.ndarray  #: (3, 3) alignment rotation
    translation: np.ndarray  #: (3,) alignment translation
    scale: float  #: alignment scale (1 for SE(3))
    ate: dict[str, float] = field(default_factory=dict)  #: ATE statistics, m
    rpe_translation: dict[str, float] = field(default_factory=dict)  #: RPE translation statistics, m
    rpe_rotation: dict[str, float] = field(default_factory=dict)  #: RPE rotation statistics, degrees
    rpe_pairs: int = 0

    def figures(self) -> dict[str, Any]:
        """The figures as plain numbers (what ``--json`` writes)."""
        return {
            "matched_poses": self.matched,
            "estimate_poses": self.est_poses,
            "groundtruth_poses": self.gt_poses,
            "max_diff_s": self.config.max_diff,
            "alignment": "sim3" if self.config.sim3 else "se3",
            "alignment_scale": self.scale,
            "alignment_rotation": self.rotation.tolist(),
            "alignment_translation_m": self.translation.tolist(),
            "ate_m": dict(self.ate),
            "rpe_delta_frames": self.config.delta,
            "rpe_pairs": self.rpe_pairs,
            "rpe_translation_m": dict(self.rpe_translation),
            "rpe_rotation_deg": dict(self.rpe_rotation),
        }


class Evaluator:
    """Compares an estimated trajectory with a ground truth (see the module documentation)."""

    def __init__(self, config: EvaluationConfig | None = None):
        self.config = config or EvaluationConfig()
        if not self.config.max_diff > 0:
            raise TrajectoryError(f"--max-diff must be a positive number of seconds, got {self.config.max_diff}")
        if int(self.config.delta) != self.config.delta or self.config.delta < 1:
            raise TrajectoryError(f"--delta must be a positive whole number of frames, got {self.config.delta}")

    def run(self, est: Trajectory, gt: Trajectory, est_name: str = "estimate", gt_name: str = "ground truth") -> EvaluationResult:
        cfg = self.config
        i_gt, i_est = self.associate(est, gt, est_name, gt_name)
        gt_poses, est_poses = gt.poses[i_gt], est.poses[i_est]
        # Overflow in the pose algebra of coordinates near the float limit is found below, by the
        # figures it leaves non-finite, and reported as the input's fault, not as numpy warnings.
        with np.errstate(over="ignore", invalid="ignore"):
            R, t, s = umeyama(est_poses[:, :3, 3], gt_poses[:, :3, 3], with_scale=cfg.sim3)
            aligned = apply_alignment(est_poses, R, t, s)
            rpe_t, rpe_r = self.relative_errors(gt_poses, aligned, len(i_gt))
            result = EvaluationResult(
                config=cfg, matched=len(i_gt), est_poses=len(est), gt_poses=len(gt),
                timestamps=gt.timestamps[i_gt], gt=gt_poses, est_aligned=aligned,
                rotation=R, translation=t, scale=s,
                ate=statistics(ate_errors(gt_poses[:, :3, 3], aligned[:, :3, 3])),
                rpe_translation=statistics(rpe_t), rpe_rotation=statistics(rpe_r), rpe_pairs=len(rpe_t),
            )
        figures = [*result.ate.values(), *result.rpe_translation.values(), *result.rpe_rotation.values(), s,
                   *np.ravel(t)]
        if not np.all(np.isfinite(figures)):
            big_est = float(np.abs(est_poses[:, :3, 3]).max())
            big_gt = float(np.abs(gt_poses[:, :3, 3]).max())
            name, big = (est_name, big_est) if big_est >= big_gt else (gt_name, big_gt)
            raise TrajectoryError(f"positions up to {big:.3g} m are too large to evaluate (the errors overflow "
                                  "double precision)", name)
        return result

    def associate(self, est: Trajectory, gt: Trajectory, est_name: str, gt_name: str) -> tuple[np.ndarray, np.ndarray]:
        i_gt, i_est = associate(gt.timestamps, est.timestamps, self.config.max_diff)
        if len(i_gt) == 0:
            raise TrajectoryError(
                f"no timestamps of {est_name} ({est.timestamps[0]:.6f}..{est.timestamps[-1]:.6f} s) match "
                f"{gt_name} ({gt.timestamps[0]:.6f}..{gt.timestamps[-1]:.6f} s) within {self.config.max_diff:g} s")
        if len(i_gt) < 3:
            raise TrajectoryError(f"only {len(i_gt)} pose(s) of {est_name} match {gt_name} within "
                                  f"{self.config.max_diff:g} s; alignment needs at least 3")
        log.info("associated %d of %d estimated poses with the ground truth", len(i_gt), len(est))
        return i_gt, i_est

    def relative_errors(self, gt_poses: np.ndarray, est_aligned: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        rpe_t, rpe_r = rpe_errors(gt_poses, est_aligned, int(self.config.delta))
        if not len(rpe_t):
            raise TrajectoryError(f"--delta {self.config.delta} leaves no pose pairs among {n} associated poses")
        return rpe_t, rpe_r


# -- plot -----------------------------------------------------------------------------------------
PLOT_FORMATS = ("png", "pdf", "svg")


def render_plot(result: EvaluationResult, fmt: str = "png", title: str = "") -> bytes:
    """Top view of the true and the aligned estimated trajectory, as ``fmt`` (png, pdf, svg) bytes.

    The view is the plane of the two axes along which the ground truth spreads most (x-y for a
    camera carried around a room with z up; other planes for other world frames).
    """
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    if fmt not in PLOT_FORMATS:
        raise OutputError(f"unsupported plot format {fmt!r}; use one of {', '.join(PLOT_FORMATS)}")
    gt = result.gt[:, :3, 3]
    est = result.est_aligned[:, :3, 3]
    spread = gt.max(0) - gt.min(0)
    a, b = sorted(np.argsort(spread)[::-1][:2])
    names = "xyz"
    fig, ax = plt.subplots(figsize=(7, 6), dpi=110)
    try:
        ax.plot(gt[:, a], gt[:, b], "-", color="0.25", lw=1.6, label="ground truth")
        ax.plot(est[:, a], est[:, b], "-", color="tab:red", lw=1.2,
                label=f"estimate, aligned ({'Sim(3)' if result.config.sim3 else 'SE(3)'})")
        ax.plot(gt[0, a], gt[0, b], "o", color="0.25", ms=5)
        ax.plot(est[0, a], est[0, b], "o", color="tab:red", ms=4)
        ax.set_xlabel(f"{names[a]} (m)")
        ax.set_ylabel(f"{names[b]} (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, lw=0.4, alpha=0.5)
        ax.legend(loc="best", fontsize=9)
        ax.set_title((title + "\n" if title else "") +
                     f"ATE RMSE {result.ate['rmse'] * 100:.2f} cm over {result.matched} poses", fontsize=10)
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format=fmt)
    finally:
        plt.close(fig)
    return buf.getvalue()


def plot_format(path: str | Path) -> str:
    """The plot format a file name asks for (its suffix); :class:`OutputError` if unsupported."""
    fmt = Path(path).suffix.lstrip(".").lower()
    if fmt not in PLOT_FORMATS:
        raise OutputError(f"unsupported plot format {('.' + fmt) if fmt else '(no suffix)'}; use .png, .pdf or .svg", path)
    return fmt


def plot_trajectories(result: EvaluationResult, path: str | Path, title: str = "") -> None:
    """Write :func:`render_plot` to ``path`` atomically (format from the suffix)."""
    atomic_write_bytes(path, render_plot(result, plot_format(path), title))

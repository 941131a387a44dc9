"""Accuracy of a surfel map against a known surface (synthetic scenes).

* :func:`surface_error`: distances of surfel centres to the true surface (mean, median, p95).
* :func:`seen_surface_points`: points of the true surface that frames of a capture saw (pixels the
  sensor returned depth for, back-projected with the exact depth).
* :func:`coverage`: the fraction of those points within ``within`` metres of a surfel.
* :func:`evaluate_synthetic`: all of it for a :class:`~directfusion.surfel.FusionResult` of a
  ``directfusion.fixtures.SyntheticCapture`` (what ``directfusion demo`` prints).
"""

from __future__ import annotations

from typing import Callable, Iterable

import numpy as np

from directfusion.io.ply import SurfelCloud

__all__ = ["surface_error", "seen_surface_points", "coverage", "evaluate_synthetic"]


def surface_error(cloud: SurfelCloud, distance_to_surface: Callable[[np.ndarray], np.ndarray]) -> dict[str, float]:
    """Distances (mm) of the surfel centres to the surface: ``mean_mm``, ``median_mm``, ``p95_mm``,
    ``max_mm`` and ``surfels``. ``distance_to_surface`` maps ``(N, 3)`` world points to ``(N,)`` m."""
    if len(cloud) == 0:
        return {"surfels": 0, "mean_mm": float("nan"), "median_mm": float("nan"), "p95_mm": float("nan"),
                "max_mm": float("nan")}
    d = np.asarray(distance_to_surface(cloud.positions.astype(np.float64)), np.float64) * 1e3
    return {
        "surfels": int(len(d)),
        "mean_mm": float(d.mean()),
        "median_mm": float(np.median(d)),
        "p95_mm": float(np.percentile(d, 95)),
        "max_mm": float(d.max()),
    }


def seen_surface_points(capture, indices: Iterable[int], step: int = 4, min_depth: float = 0.2,
                        max_depth: float = 4.0) -> np.ndarray:
    """World points ``(N, 3)`` of the true surface seen by frames ``indices`` of a synthetic capture.

    ``capture`` provides ``depth_in_color(i)`` (exact depth on the colour grid), ``T_world_color(i)``,
    a pinhole ``rig.color`` and, for a registered capture, ``frame(i)``: then only the pixels the
    sensor measured count as seen (for a D415-form capture, every pixel with a surface in range).
    Every ``step``-th pixel in both directions, depth in ``[min, max)``.
    """
    K = capture.rig.color
    if not K.distortion.is_identity:
        raise ValueError("seen_surface_points expects a pinhole colour camera")
    out = []
    for i in indices:
        z = capture.depth_in_color(i)[::step, ::step].astype(np.float64)
        measured = capture.frame(i).depth[::step, ::step] > 0 if capture.rig.registered else z > 0
        v, u = np.mgrid[0 : K.height : step, 0 : K.width : step]
        ok = measured & (z >= min_depth) & (z < max_depth)
        zz = z[ok]
        P = np.stack([(u[ok] - K.cx) / K.fx * zz, (v[ok] - K.cy) / K.fy * zz, zz], axis=1)
        T = capture.T_world_color(i)
        out.append(P @ T[:3, :3].T + T[:3, 3])
    return np.concatenate(out) if out else np.zeros((0, 3))


def coverage(cloud: SurfelCloud, points: np.ndarray, within: float = 0.01) -> float:
    """Fraction of ``points`` ``(N, 3)`` with a surfel centre closer than ``within`` metres."""
    if len(points) == 0:
        return float("nan")
    if len(cloud) == 0:
        return 0.0
    from scipy.spatial import cKDTree

    d, _ = cKDTree(cloud.positions.astype(np.float64)).query(points, distance_upper_bound=within)
    return float(np.mean(d < within))


def evaluate_synthetic(result, capture, frame_step: int = 5, pixel_step: int = 4, within: float = 0.01) -> dict:
    """Surface error of ``result.cloud`` and coverage of the surface seen by the fused frames.

    ``result`` is a :class:`~directfusion.surfel.FusionResult` of ``capture`` (a
    ``directfusion.fixtures.SyntheticCapture``); every ``frame_step``-th fused frame defines the
    surface seen. Returns ``surface_error`` figures plus ``coverage`` (fraction within ``within``).
    """
    cfg = result.config
    frames = sorted(result.poses)[::frame_step]
    pts = seen_surface_points(capture, frames, pixel_step, cfg.min_depth, cfg.max_depth)
    out = surface_error(result.cloud, capture.room.distance_to_surface)
    out["coverage"] = coverage(result.cloud, pts, within)
    out["coverage_within_m"] = within
    out["seen_points"] = int(len(pts))
    return out

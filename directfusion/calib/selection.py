"""Choosing calibration views from a board recording: whole, sharp, simultaneous, spread out.

A recording holds hundreds of frames of a board carried around; a calibration wants a dozen views
that pin every parameter down. A frameset (one frame per camera, taken together) is a candidate
when every camera sees the whole board. Candidates are then

1. **sharp**: per camera, the board's edge sharpness (:func:`edge_sharpness`) is compared with
   the median of that camera's candidates: a frame far below the recording's own typical value
   was smeared by motion (or defocus). The threshold is relative because absolute sharpness
   depends on the camera, the lighting and the board;
2. **spread**: the coverage that ROS ``camera_calibration`` shows, per camera: X and Y (where
   the board is in the image), size (its distance) and skew (its tilt), plus the signed tilt about
   the image axes from the board outline's perspective (:func:`view_features`). Views are taken by
   farthest-point sampling in that space (each new view the one farthest from all chosen so
   far, sharper views preferred at equal distance): extremes first, then the space in between,
   never two views of nearly the same pose (a duplicate adds no constraint).

Every frameset that is not chosen gets its reason; the coverage reached is reported as ROS does
(``(max - min) / range`` of X and Y over ranges 0.7, size and skew as ``max / range`` over 0.4
and 0.5, capped at 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import cv2
import numpy as np

from directfusion.calib.board import Board
from directfusion.config import option, validated

__all__ = ["SelectionConfig", "Candidate", "Selection", "edge_sharpness", "view_features", "ros_parameters",
           "select_views", "ROS_RANGES"]

#: ROS camera_calibration's ranges of X, Y, size and skew for full coverage
ROS_RANGES = (0.7, 0.7, 0.4, 0.5)
#: scale of the signed tilt features (edge-length asymmetry of the board outline at about 40 deg)
_TILT_RANGE = 0.25


@dataclass
@validated
class SelectionConfig:
    """View selection settings.

    Attributes:
        views: views to choose (per camera: every chosen frameset gives one view to each camera).
        min_sharpness: a frame is blurred when its edge sharpness is below this share of the median
            sharpness of its camera's candidate frames.
        min_separation: two views closer than this in the normalised coverage space (each
            feature divided by its range; Euclidean) are the same pose.
        max_time_diff_frames: cameras' frames more than this many frame periods apart are not one frameset.
    """

    views: int = option(12, ge=3, le=1000)
    min_sharpness: float = option(0.7, gt=0, lt=1)
    min_separation: float = option(0.05, ge=0)
    max_time_diff_frames: float = option(0.5, gt=0)


@dataclass
class Candidate:
    """One frameset: its key, and per camera the corners (None: board not whole) and sharpness."""

    key: str
    timestamp: float
    corners: dict[str, np.ndarray | None]
    sharpness: dict[str, float | None]
    problems: dict[str, str | None] = field(default_factory=dict)


@dataclass
class Selection:
    """The chosen framesets and why every other one was not chosen."""

    chosen: list[str]
    rejected: dict[str, str]
    coverage: dict[str, dict[str, float]]
    features: dict[str, dict[str, list[float]]]
    counts: dict[str, int]

    def to_dict(self) -> dict[str, Any]:
        return {"chosen": list(self.chosen), "rejected": dict(self.rejected), "coverage": self.coverage,
                "counts": dict(self.counts), "ros_parameters": {k: self.features[k] for k in self.chosen}}


def edge_sharpness(gray: np.ndarray, corners: np.ndarray, board: Board) -> float:
    """How sharp the board's edges are: ``min over 4 directions d of p99(|dI/dd|) / contrast``.

    Motion blur along a direction lowers the derivative along it for every edge, whatever the
    edge's orientation; the other directions stay high, so the minimum over directions finds it.
    Dividing by the board's contrast (p95 - p5 inside its outline) makes the value independent
    of exposure. For a step edge blurred by a Gaussian of sigma px it is about
    ``cos(45°) / (sigma sqrt(2 pi))`` at worst; only its ratio to the recording's median is used.
    """
    c = corners.reshape(board.rows, board.cols, 2)
    outline = np.array([c[0, 0], c[0, -1], c[-1, -1], c[-1, 0]], np.float32)
    x0, y0 = np.floor(outline.min(0)).astype(int)
    x1, y1 = np.ceil(outline.max(0)).astype(int) + 1
    h, w = gray.shape
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return 0.0
    roi = gray[y0:y1, x0:x1].astype(np.float32)
    mask = np.zeros(roi.shape, np.uint8)
    cv2.fillConvexPoly(mask, np.rint(outline - [x0, y0]).astype(np.int32), 1)
    m = mask.astype(bool)
    if m.sum() < 64:
        return 0.0
    gx = cv2.Sobel(roi, cv2.CV_32F, 1, 0, ksize=3) / 8
    gy = cv2.Sobel(roi, cv2.CV_32F, 0, 1, ksize=3) / 8
    vals = roi[m]
    contrast = float(np.percentile(vals, 95) - np.percentile(vals, 5))
    if contrast <= 1:
        return 0.0
    gxm, gym = gx[m], gy[m]
    r = np.sqrt(0.5)
    dirs = (np.abs(gxm), np.abs(gym), np.abs(r * (gxm + gym)), np.abs(r * (gxm - gym)))
    return float(min(np.percentile(d, 99) for d in dirs) / contrast)


def ros_parameters(corners: np.ndarray, size: tuple[int, int], board: Board) -> tuple[float, float, float, float]:
    """ROS camera_calibration's ``(X, Y, size, skew)`` of one view (``calibrator.py: get_parameters``)."""
    c = corners.reshape(board.rows, board.cols, 2)
    ul, ur, dr, dl = c[0, 0], c[0, -1], c[-1, -1], c[-1, 0]
    a, b = ur - ul, dl - ul
    p, q = dr - ur, dl - dr
    area = 0.5 * abs(a[0] * b[1] - a[1] * b[0]) + 0.5 * abs(p[0] * q[1] - p[1] * q[0])
    border = np.sqrt(area)
    w, h = size
    mx, my = corners.mean(0)
    X = min(1.0, max(0.0, (mx - border / 2) / (w - border)))
    Y = min(1.0, max(0.0, (my - border / 2) / (h - border)))
    s = np.sqrt(area / (w * h))
    ab, cb = ul - ur, dr - ur
    ang = np.arccos(np.clip(ab @ cb / (np.linalg.norm(ab) * np.linalg.norm(cb)), -1, 1))
    skew = min(1.0, 2.0 * abs(np.pi / 2 - ang))
    return float(X), float(Y), float(s), float(skew)


def view_features(corners: np.ndarray, size: tuple[int, int], board: Board) -> np.ndarray:
    """``(6,)``: ROS's X, Y, size, skew and the signed tilts about the image's vertical and
    horizontal axes (relative length difference of the outline's opposite edges), each divided by
    its range so that one unit is full coverage."""
    X, Y, s, skew = ros_parameters(corners, size, board)
    c = corners.reshape(board.rows, board.cols, 2)
    left, right = np.linalg.norm(c[-1, 0] - c[0, 0]), np.linalg.norm(c[-1, -1] - c[0, -1])
    top, bottom = np.linalg.norm(c[0, -1] - c[0, 0]), np.linalg.norm(c[-1, -1] - c[-1, 0])
    # which image side is "left" depends on the board's roll; the signed pair still separates tilts
    tx = (right - left) / max(right + left, 1e-9)
    ty = (bottom - top) / max(bottom + top, 1e-9)
    return np.array([X / ROS_RANGES[0], Y / ROS_RANGES[1], s / ROS_RANGES[2], skew / ROS_RANGES[3],
                     tx / _TILT_RANGE, ty / _TILT_RANGE])


def _coverage(params: np.ndarray) -> dict[str, float]:
    lo, hi = params.min(0), params.max(0)
    lo[2:] = 0.0  # ROS: size and skew count from 0
    prog = np.minimum((hi - lo) / np.array(ROS_RANGES), 1.0)
    return {k: round(float(v), 3) for k, v in zip(("X", "Y", "size", "skew"), prog)}


def select_views(candidates: Sequence[Candidate], cameras: Sequence[str], sizes: Mapping[str, tuple[int, int]],
                 board: Board, config: SelectionConfig = SelectionConfig()) -> Selection:
    """Choose up to ``config.views`` framesets (see the module docstring)."""
    rejected: dict[str, str] = {}
    whole = []
    for c in candidates:
        missing = [cam for cam in cameras if c.corners.get(cam) is None]
        if missing:
            why = c.problems.get(missing[0]) or "no frame at this time"
            rejected[c.key] = f"{', '.join(missing)}: board not seen whole ({why})"
        else:
            whole.append(c)
    counts = {"framesets": len(candidates), "board_whole": len(whole)}
    sharp = []
    if whole:
        med = {cam: float(np.median([c.sharpness[cam] for c in whole])) for cam in cameras}
        for c in whole:
            ratios = {cam: c.sharpness[cam] / max(med[cam], 1e-12) for cam in cameras}
            blurred = [cam for cam in cameras if ratios[cam] < config.min_sharpness]
            if blurred:
                cam = min(blurred, key=lambda k: ratios[k])
                rejected[c.key] = (f"blurred ({cam}: edge sharpness {ratios[cam]:.0%} of the recording's median; "
                                   f"limit {config.min_sharpness:.0%})")
            else:
                sharp.append((c, min(ratios.values())))
    counts["sharp"] = len(sharp)
    feats = {c.key: np.concatenate([view_features(c.corners[cam], sizes[cam], board) for cam in cameras])
             for c, _ in sharp}
    ros = {c.key: {cam: [round(v, 4) for v in ros_parameters(c.corners[cam], sizes[cam], board)] for cam in cameras}
           for c, _ in sharp}
    chosen: list[str] = []
    if sharp:
        keys = [c.key for c, _ in sharp]
        F = np.stack([feats[k] for k in keys]) / np.sqrt(len(cameras))
        quality = np.array([min(r, 1.0) for _, r in sharp])
        # start at the extreme farthest from the mean pose, then farthest-point sampling
        d = np.linalg.norm(F - F.mean(0), axis=1) * (0.5 + 0.5 * quality)
        first = int(np.argmax(d))
        chosen_idx = [first]
        dmin = np.linalg.norm(F - F[first], axis=1)
        while len(chosen_idx) < min(config.views, len(keys)):
            score = dmin * (0.5 + 0.5 * quality)
            score[chosen_idx] = -1
            i = int(np.argmax(score))
            if dmin[i] < config.min_separation:
                break
            chosen_idx.append(i)
            dmin = np.minimum(dmin, np.linalg.norm(F - F[i], axis=1))
        chosen = [keys[i] for i in sorted(chosen_idx, key=lambda i: keys[i])]
        C = F[chosen_idx]
        for i, k in enumerate(keys):
            if i in chosen_idx:
                continue
            dist = np.linalg.norm(C - F[i], axis=1)
            j = int(np.argmin(dist))
            if dist[j] < config.min_separation:
                rejected[k] = f"duplicate: the same pose as chosen frame {keys[chosen_idx[j]]} (distance {dist[j]:.3f})"
            else:
                rejected[k] = (f"not needed: {len(chosen_idx)} views chosen, this pose is {dist[j]:.2f} from chosen "
                               f"frame {keys[chosen_idx[j]]} (less new coverage)")
    counts["chosen"] = len(chosen)
    coverage = {}
    for ci, cam in enumerate(cameras):
        if chosen:
            P = np.array([ros[k][cam] for k in chosen])
            coverage[cam] = _coverage(P)
    return Selection(chosen, dict(sorted(rejected.items())), coverage, ros, counts)

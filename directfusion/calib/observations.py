"""From images to board observations: detection, and which detections a solve may use.

Steps 1-2 of :mod:`~directfusion.calib.pipeline`: the corners of every image are detected in
parallel (:func:`~directfusion.calib.detect.detect_images`); an image that cannot be read, that has
another size than most images of its camera, or that shows no usable board is rejected with its
reason, and so is a view that repeats another (a copied file). A camera with no usable board at all is an error that says what the images show instead
(another board size, more inner corners than declared), because that is the usual mistake.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from directfusion.calib.board import Board
from directfusion.calib.detect import Detection, DetectionConfig, ImageRef, detect_images, find_any_board
from directfusion.calib.findings import Findings
from directfusion.errors import CalibrationError
from directfusion.io.images import read_gray

__all__ = ["CameraObservations", "SAME_VIEW_PX", "repeated_views", "detect_all", "usable_observations",
           "no_board_message", "check_views"]

#: two views whose corners all lie closer than this are one view: a hand-held board never returns
#: to within half a pixel, so such a pair is a copied file or two shots without moving anything
SAME_VIEW_PX = 0.5


@dataclass
class CameraObservations:
    """Detected boards of one camera: image size and corners ``(N, 2)`` per pairing key."""

    name: str
    size: tuple[int, int]
    corners: dict[str, np.ndarray]
    paths: dict[str, Path] = field(default_factory=dict)


def repeated_views(corners: Mapping[str, np.ndarray], tol_px: float = SAME_VIEW_PX) -> dict[str, tuple[str, float]]:
    """``key -> (earlier key, largest corner distance)`` for each view that repeats an earlier one.

    A repeated view adds weight but no constraint: twelve copies of one image solve like one view
    whose noise is trusted twelve times, and give a confident focal length far from the truth.
    """
    keys = sorted(corners)
    out: dict[str, tuple[str, float]] = {}
    kept: list[str] = []
    for k in keys:
        c = np.asarray(corners[k], dtype=np.float64)
        for f in kept:
            d = float(np.max(np.linalg.norm(c - corners[f], axis=-1)))
            if d < tol_px:
                out[k] = (f, d)
                break
        else:
            kept.append(k)
    return out


def detect_all(images: Mapping[str, list[ImageRef]], board: Board, config: DetectionConfig,
               progress: Callable[[str, int, int], None] | None = None) -> list[Detection]:
    """The board detected in every image of every camera, ``progress("detect", done, total)`` after each."""
    refs = [r for rs in images.values() for r in rs]
    total = len(refs)
    done = [0]

    def tick(_d: Detection) -> None:
        done[0] += 1
        if progress:
            progress("detect", done[0], total)

    return detect_images(refs, board, config, progress=tick)


def usable_observations(images: Mapping[str, list[ImageRef]], detections: list[Detection], board: Board,
                        findings: Findings) -> dict[str, CameraObservations]:
    """Per camera, the detections a solve may use; the others rejected into ``findings``.

    The camera's image size is the most common one among its readable images.
    """
    by_cam: dict[str, list[Detection]] = {c: [] for c in images}
    for d in detections:
        by_cam[d.ref.camera].append(d)
    out: dict[str, CameraObservations] = {}
    for cam, dets in by_cam.items():
        sizes = [d.size for d in dets if d.size is not None]
        if not sizes:
            raise CalibrationError(f"camera {cam}: none of the {len(dets)} images could be read "
                                   f"(first: {dets[0].problem})", dets[0].ref.path.parent)
        values, counts = np.unique(np.array(sizes), axis=0, return_counts=True)
        size = tuple(int(v) for v in values[np.argmax(counts)])
        obs = CameraObservations(cam, size, {}, {})
        for d in dets:
            if d.size is not None and tuple(d.size) != size:
                findings.reject(cam, d.ref.key,
                                f"image is {d.size[0]}x{d.size[1]}, the other images of camera {cam} are {size[0]}x{size[1]}",
                                "size", str(d.ref.path))
            elif d.size is None or d.problem is not None:
                findings.reject(cam, d.ref.key, d.problem or "unreadable", "detection", str(d.ref.path))
            else:
                obs.corners[d.ref.key] = d.corners
                obs.paths[d.ref.key] = d.ref.path
        if not obs.corners:
            raise CalibrationError(no_board_message(board, cam, dets), dets[0].ref.path.parent)
        for key, (first, dist) in repeated_views(obs.corners).items():
            findings.reject(cam, key, f"the same view as {first} (every corner within {dist:.2f} px): a copy adds no constraint",
                            "duplicate", str(obs.paths[key]))
            del obs.corners[key], obs.paths[key]
        out[cam] = obs
    return out


def no_board_message(board: Board, cam: str, dets: list[Detection]) -> str:
    """Why camera ``cam`` has no usable board, with the board size its images show when they show another."""
    b = board
    readable = [d for d in dets if d.size is not None]
    msg = f"camera {cam}: no usable {b.cols}x{b.rows} board in any of the {len(dets)} images"
    reasons = sorted({d.problem for d in dets if d.problem})
    if any("continues beyond" in r for r in reasons):
        return msg + f"; the board has more inner corners than {b.spec} (count the inner corners: cols x rows)"
    seen = []
    for d in readable[:4]:
        try:
            size = find_any_board(read_gray(d.ref.path), b)
        except Exception:  # noqa: BLE001 - only a hint
            size = None
        if size:
            seen.append(size)
    if seen:
        vals, counts = np.unique(np.array(seen), axis=0, return_counts=True)
        best = vals[np.argmax(counts)]
        hint = " (inner corners are one fewer than squares per side)" if best[0] < b.cols and best[1] < b.rows else ""
        return msg + (f"; the images show a {best[0]}x{best[1]} board: wrong --board (it says {b.cols}x{b.rows})?{hint}")
    if len(readable) < len(dets) and not readable:
        return msg + f" ({dets[0].problem})"
    return msg + f" (wrong --board? it says {b.cols}x{b.rows} inner corners)"


def check_views(observations: Mapping[str, CameraObservations], min_views: int, recommended_views: int,
                findings: Findings) -> None:
    """Too few views in a camera is an error (below ``min_views``) or a warning (below ``recommended_views``)."""
    for name, obs in observations.items():
        n = len(obs.corners)
        if n < min_views:
            copies = sum(1 for r in findings.rejections if r.camera == name and r.stage == "duplicate")
            why = f" ({copies} more image(s) repeat one of them: copies of one view)" if copies else ""
            raise CalibrationError(
                f"camera {name}: only {n} usable view(s){why}; at least {min_views} distinct views are needed "
                f"to solve for K and distortion ({recommended_views} recommended)",
                next(iter(obs.paths.values())).parent if obs.paths else None)
        if n < recommended_views:
            findings.warn(f"camera {name}: only {n} usable views ({recommended_views} recommended)")

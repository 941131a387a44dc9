"""``calibrate``: a camera rig from checkerboard images (paper eqs. 1-5), with uncertainty.

The pipeline (:meth:`Calibrator.run`) reads like its table of contents:

1. collect the images of every camera and their pairing keys (:mod:`~directfusion.calib.sources`);
2. detect the corners, in parallel (:mod:`~directfusion.calib.detect`); images without a usable
   board, unreadable ones and ones of another size than the rest of their camera are rejected
   with the reason;
3. calibrate every camera alone: homographies, Zhang's closed-form K, board poses, then a
   least-squares refinement of K, distortion (k1 k2 p1 p2 k3) and poses; views whose residual is
   far above the others' are rejected and the camera re-solved;
4. extrinsics ``T_c_ref`` from every view both cameras saw (eq. 2: ``T_c_board T_ref_board^-1``),
   combined robustly (geodesic L1 median of the rotations, geometric median of the translations);
   pairs far from that median (images not taken at the same moment) are unpaired and reported;
5. one joint least-squares refinement of all intrinsics, distortion, extrinsics and board poses
   (sparse analytic Jacobian), rejecting observations that disagree with the rest;
6. standard deviations of every parameter from ``(J^T J)^-1 sigma²`` at the optimum.

``mode="opencv"`` replaces 4-5 with what a bare OpenCV script does (``calibrateCamera`` per
camera, then ``stereoCalibrate`` with the intrinsics fixed, per camera against the reference),
for like-for-like comparisons.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import cv2
import numpy as np

from directfusion.calib._threads import blas_threads
from directfusion.calib.averaging import robust_mean_pose
from directfusion.calib.board import Board, load_board
from directfusion.calib.detect import Detection, DetectionConfig, ImageRef, detect_images, find_any_board
from directfusion.calib.model import INTRINSIC_NAMES, project_points
from directfusion.calib.recording import BoardRecording, choose_views, factory_comparison, no_views_message
from directfusion.calib.selection import SelectionConfig
from directfusion.calib.solver import Free, Problem, State, covariance, lm_solve, observation_rms, residuals, solve
from directfusion.calib.sources import collect_images
from directfusion.calib.zhang import homographies, intrinsics_from_homographies, poses_from_homographies
from directfusion.camera import Distortion, Intrinsics
from directfusion.config import option, validate
from directfusion.errors import CalibrationError
from directfusion.geometry import inv_T, make_T, so3_exp, so3_log
from directfusion.rig import Camera, Rig

log = logging.getLogger(__name__)

__all__ = [
    "SolverConfig",
    "CalibrateConfig",
    "CameraObservations",
    "Rejection",
    "CameraResult",
    "ExtrinsicsResult",
    "CalibrationResult",
    "Calibrator",
    "calibrate",
    "calibrate_observations",
]


# -- configuration -------------------------------------------------------------------------------
@dataclass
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

    def __post_init__(self):
        validate(self)


@dataclass
class CalibrateConfig:
    """Everything ``calibrate`` needs besides the images.

    Attributes:
        board: board file, shipped board name or ``COLSxROWS@SQUARE``.
        depth_scale: metres per depth unit of the rig (RealSense: 0.001).
        depth_camera, color_camera: roles in the rig; default: the reference is the depth camera,
            ``rgb`` (if present, else the reference) the colour camera.
        min_views: fewer usable views than this in a camera is an error.
        recommended_views: fewer than this is a warning.
        min_coverage: warn when the boards of a camera cover less of its image than this fraction.
        backend: ``directfusion``, or ``mrcal`` to also run ``mrcal-calibrate-cameras`` on the same
            detections as a cross-check (reported side by side).
        name: rig name (free text).
    """

    board: str = "checkerboard-9x6-25mm"
    depth_scale: float = option(0.001, gt=0)
    depth_camera: str = ""
    color_camera: str = ""
    min_views: int = option(3, ge=2)
    recommended_views: int = option(12, ge=1)
    min_coverage: float = option(0.35, ge=0, le=1)
    backend: str = option("directfusion", choices=("directfusion", "mrcal"))
    name: str = ""
    detection: DetectionConfig = field(default_factory=DetectionConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)

    def __post_init__(self):
        validate(self)


# -- data ----------------------------------------------------------------------------------------
@dataclass
class CameraObservations:
    """Detected boards of one camera: image size and corners ``(N, 2)`` per pairing key."""

    name: str
    size: tuple[int, int]
    corners: dict[str, np.ndarray]
    paths: dict[str, Path] = field(default_factory=dict)


@dataclass
class Rejection:
    """An image or view left out, and why (``stage``: detection, size, camera, pair or joint)."""

    camera: str
    key: str
    reason: str
    stage: str
    path: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"camera": self.camera, "key": self.key, "stage": self.stage, "reason": self.reason, "path": self.path}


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
class CalibrationResult:
    """What ``calibrate`` returns: the rig and everything the report shows."""

    rig: Rig
    board: Board
    reference: str
    cameras: dict[str, CameraResult]
    extrinsics: dict[str, ExtrinsicsResult]
    rms_px: float
    rejections: list[Rejection]
    warnings: list[str]
    config: CalibrateConfig
    timings: dict[str, float] = field(default_factory=dict)
    detections: list[Detection] = field(default_factory=list)
    solver: dict[str, Any] = field(default_factory=dict)
    cross_check: dict[str, Any] | None = None
    #: from a board recording: the view selection and the comparison with the factory calibration
    recording: dict[str, Any] | None = None

    def summary_rows(self) -> list[tuple[str, Any]]:
        rows: list[tuple[str, Any]] = [("board", self.board.spec), ("mode", self.config.solver.mode)]
        for name, cam in self.cameras.items():
            k = cam.intrinsics
            rows.append((f"{name}: views used / images", f"{len(cam.keys)} / {cam.images or len(cam.keys)}"))
            rows.append((f"{name}: fx fy (± std)", f"{k.fx:.2f} ± {cam.std['fx']:.2f}, {k.fy:.2f} ± {cam.std['fy']:.2f}"))
            rows.append((f"{name}: cx cy (± std)", f"{k.cx:.2f} ± {cam.std['cx']:.2f}, {k.cy:.2f} ± {cam.std['cy']:.2f}"))
            rows.append((f"{name}: RMS px", round(cam.rms_px, 4)))
            rows.append((f"{name}: coverage", f"{cam.coverage:.0%}"))
        for name, ex in self.extrinsics.items():
            t = ex.T_ref_cam[:3, 3]
            ang = float(np.degrees(np.linalg.norm(so3_log(ex.T_ref_cam[:3, :3]))))
            rows.append((f"T_{self.reference}_{name}: t mm", " ".join(f"{v * 1000:.2f}" for v in t)))
            rows.append((f"T_{self.reference}_{name}: t std mm", " ".join(f"{v * 1000:.3f}" for v in ex.std_translation_m)))
            rows.append((f"T_{self.reference}_{name}: rotation °", f"{ang:.3f} (std {max(ex.std_rotation_deg):.3f})"))
        rows.append(("joint RMS px", round(self.rms_px, 4)))
        rows.append(("rejected", len(self.rejections)))
        rows.append(("warnings", len(self.warnings)))
        return rows


# -- helpers -------------------------------------------------------------------------------------
def _pose6(T: np.ndarray) -> np.ndarray:
    """``(..., 4, 4)`` -> ``(..., 6)`` (rotation vector, translation)."""
    return np.concatenate([so3_log(T[..., :3, :3]), T[..., :3, 3]], axis=-1)


def _T(p: np.ndarray) -> np.ndarray:
    return make_T(so3_exp(p[..., :3]), p[..., 3:])


def _theta(K: np.ndarray, dist: Sequence[float] = (0, 0, 0, 0, 0)) -> np.ndarray:
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], *dist], dtype=np.float64)


def _intrinsics(theta: np.ndarray, size: tuple[int, int], fix: Sequence[str]) -> Intrinsics:
    coeffs = tuple(float(c) for c in theta[4:9])
    dist_fixed = all(n in fix for n in ("k1", "k2", "p1", "p2", "k3"))
    dist = Distortion() if dist_fixed and not any(coeffs) else Distortion("plumb_bob", coeffs)
    return Intrinsics(size[0], size[1], *(float(v) for v in theta[:4]), distortion=dist)


def coverage(corners: Sequence[np.ndarray], size: tuple[int, int], board: Board) -> float:
    """Fraction of the image inside the union of the outlines (convex hulls) of ``corners``."""
    w, h = size
    s = 4.0
    mask = np.zeros((int(np.ceil(h / s)), int(np.ceil(w / s))), np.uint8)
    for c in corners:
        hull = cv2.convexHull((np.asarray(c) / s).astype(np.float32)).astype(np.int32)
        cv2.fillConvexPoly(mask, hull, 1)
    return float(mask.mean())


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


def _inv_pose_cov(p: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Covariance of ``inv(T(p))`` as (rotation vector, translation), by a central-difference Jacobian."""
    def f(q):
        return _pose6(inv_T(_T(q)))

    A = np.zeros((6, 6))
    h = 1e-7
    for i in range(6):
        d = np.zeros(6)
        d[i] = h
        A[:, i] = (f(p + d) - f(p - d)) / (2 * h)
    return f(p), A @ cov @ A.T


@dataclass
class _Single:
    theta: np.ndarray
    T_cam_board: dict[str, np.ndarray]
    view_rms: dict[str, float]
    rms: float
    init: str
    std: np.ndarray
    keys: list[str]
    fixed: tuple[str, ...] = ()
    selection: list[dict[str, Any]] = field(default_factory=list)


#: a focal length known to no better than this (relative standard deviation) misplaces colour on
#: depth by as much of the distance from the image centre (16 px at the edge of a 640 px image):
#: such views are to be retaken, not used
MAX_FOCAL_STD = 0.05
#: two views whose corners all lie closer than this are one view: a hand-held board never returns
#: to within half a pixel, so such a pair is a copied file or two shots without moving anything
SAME_VIEW_PX = 0.5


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


# -- the pipeline --------------------------------------------------------------------------------
class Calibrator:
    """Builds a rig from checkerboard images per camera (see the module docstring)."""

    def __init__(self, config: CalibrateConfig | None = None, board: Board | None = None,
                 progress: Callable[[str, int, int], None] | None = None):
        self.config = config or CalibrateConfig()
        self.board = board or load_board(self.config.board)
        self.progress = progress
        self.rejections: list[Rejection] = []
        self.warnings: list[str] = []
        self.timings: dict[str, float] = {}

    # -- table of contents ---------------------------------------------------------------------
    def run(self, cameras: Mapping[str, str | Path | Sequence[str | Path]]) -> CalibrationResult:
        """Calibrate from image sources per camera (the first is the reference)."""
        return self.run_images(collect_images(cameras))

    def run_images(self, images: Mapping[str, list[ImageRef]]) -> CalibrationResult:
        """Calibrate from collected images (:func:`~directfusion.calib.sources.collect_images`)."""
        t0 = time.perf_counter()
        detections = self.detect(images)
        observations = self.usable_observations(images, detections)
        self.timings["detect_s"] = time.perf_counter() - t0
        result = self.solve(observations)
        result.detections = detections
        for cam, refs in images.items():
            result.cameras[cam].images = len(refs)
        result.timings["total_s"] = time.perf_counter() - t0
        return result

    def run_recording(self, recording: BoardRecording, selection: SelectionConfig | None = None) -> CalibrationResult:
        """Calibrate from a board recording (:func:`~directfusion.calib.recording.open_board_recording`):
        detect the board in every frame, choose the views, solve, compare with the factory calibration."""
        selection = selection or SelectionConfig()
        t0 = time.perf_counter()
        total = recording.total_frames
        done = [0]

        def tick() -> None:
            done[0] += 1
            if self.progress:
                self.progress("detect", done[0], total)

        recording.detect(self.board, self.config.detection, progress=tick)
        self.timings["detect_s"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        chosen = choose_views(recording, self.board, selection)
        self.timings["select_s"] = time.perf_counter() - t1
        if len(chosen.chosen) < self.config.min_views:
            raise CalibrationError(no_views_message(recording, self.board, chosen)
                                   + (f"; only {len(chosen.chosen)} distinct view(s) chosen, {self.config.min_views} needed"
                                      if chosen.chosen else ""), recording.path)
        if len(chosen.chosen) < selection.views:
            self.warn(f"only {len(chosen.chosen)} distinct sharp views of the whole board in every camera "
                      f"({selection.views} asked for): move the board through more poses")
        cand = {c.key: c for c in recording.candidates(selection.max_time_diff_frames)}
        observations = {
            cam: CameraObservations(cam, recording.sizes[cam], {k: cand[k].corners[cam] for k in chosen.chosen})
            for cam in recording.cameras
        }
        result = self.solve(observations)
        for cam in recording.cameras:
            result.cameras[cam].images = recording.frames[cam]
        result.recording = {"path": str(recording.path), "cameras": list(recording.cameras), "frames": dict(recording.frames),
                            "fps": recording.fps, "selection": chosen.to_dict(),
                            "factory": factory_comparison(result.rig, recording.factory_rig)}
        result.timings.update(self.timings)
        result.timings["total_s"] = time.perf_counter() - t0
        return result

    def solve(self, observations: Mapping[str, CameraObservations]) -> CalibrationResult:
        """Calibrate from detected corners (steps 3-6)."""
        with blas_threads(1):
            return self._solve(observations)

    def _solve(self, observations: Mapping[str, CameraObservations]) -> CalibrationResult:
        t0 = time.perf_counter()
        self.check_views(observations)
        singles = {name: self.calibrate_alone(obs) for name, obs in observations.items()}
        self.timings["alone_s"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        if len(observations) == 1 or self.config.solver.mode == "joint":
            result = self.refine_jointly(observations, singles)
        else:
            result = self.opencv_style(observations, singles)
        self.timings["joint_s"] = time.perf_counter() - t1
        self.check_determined(result, observations)
        self.check_coverage(result)
        result.timings.update(self.timings)
        if self.config.backend == "mrcal":
            from directfusion.calib.mrcal_backend import cross_check

            t2 = time.perf_counter()
            result.cross_check = cross_check(result, observations, self.board)
            result.timings["mrcal_s"] = time.perf_counter() - t2
        return result

    # -- 1-2: images and detections -------------------------------------------------------------
    def detect(self, images: Mapping[str, list[ImageRef]]) -> list[Detection]:
        refs = [r for rs in images.values() for r in rs]
        total = len(refs)
        done = [0]

        def tick(_d: Detection) -> None:
            done[0] += 1
            if self.progress:
                self.progress("detect", done[0], total)

        return detect_images(refs, self.board, self.config.detection, progress=tick)

    def usable_observations(self, images: Mapping[str, list[ImageRef]], detections: list[Detection]) -> dict[str, CameraObservations]:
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
                    self.rejections.append(Rejection(
                        cam, d.ref.key,
                        f"image is {d.size[0]}x{d.size[1]}, the other images of camera {cam} are {size[0]}x{size[1]}",
                        "size", str(d.ref.path)))
                elif d.size is None or d.problem is not None:
                    self.rejections.append(Rejection(cam, d.ref.key, d.problem or "unreadable", "detection", str(d.ref.path)))
                else:
                    obs.corners[d.ref.key] = d.corners
                    obs.paths[d.ref.key] = d.ref.path
            if not obs.corners:
                raise CalibrationError(self._no_board_message(cam, dets), dets[0].ref.path.parent)
            for key, (first, dist) in repeated_views(obs.corners).items():
                self.rejections.append(Rejection(
                    cam, key, f"the same view as {first} (every corner within {dist:.2f} px): a copy adds no constraint",
                    "duplicate", str(obs.paths[key])))
                del obs.corners[key], obs.paths[key]
            out[cam] = obs
        return out

    def _no_board_message(self, cam: str, dets: list[Detection]) -> str:
        b = self.board
        readable = [d for d in dets if d.size is not None]
        msg = f"camera {cam}: no usable {b.cols}x{b.rows} board in any of the {len(dets)} images"
        reasons = sorted({d.problem for d in dets if d.problem})
        if any("continues beyond" in r for r in reasons):
            return msg + f"; the board has more inner corners than {b.spec} (count the inner corners: cols x rows)"
        seen = []
        for d in readable[:4]:
            from directfusion.io.images import read_gray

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

    def check_views(self, observations: Mapping[str, CameraObservations]) -> None:
        cfg = self.config
        for name, obs in observations.items():
            n = len(obs.corners)
            if n < cfg.min_views:
                copies = sum(1 for r in self.rejections if r.camera == name and r.stage == "duplicate")
                why = f" ({copies} more image(s) repeat one of them: copies of one view)" if copies else ""
                raise CalibrationError(
                    f"camera {name}: only {n} usable view(s){why}; at least {cfg.min_views} distinct views are needed "
                    f"to solve for K and distortion ({cfg.recommended_views} recommended)",
                    next(iter(obs.paths.values())).parent if obs.paths else None)
            if n < cfg.recommended_views:
                self.warn(f"camera {name}: only {n} usable views ({cfg.recommended_views} recommended)")

    # -- 3: each camera alone ------------------------------------------------------------------
    def _problem(self, cams: list[str], obs: Mapping[str, CameraObservations], view_of: Mapping[tuple[str, str], int],
                 n_views: int) -> tuple[Problem, list[tuple[str, str]]]:
        items = [(c, k) for c in cams for k in obs[c].corners if (c, k) in view_of]
        prob = Problem(
            self.board.object_points(),
            np.array([cams.index(c) for c, _ in items], dtype=np.int64),
            np.array([view_of[(c, k)] for c, k in items], dtype=np.int64),
            np.array([obs[c].corners[k] for c, k in items]).reshape(len(items), self.board.n_corners, 2),
            len(cams),
            n_views,
        )
        return prob, items

    def calibrate_alone(self, obs: CameraObservations) -> _Single:
        """Zhang's initialisation and a least-squares refinement of one camera, rejecting outlier views."""
        cfg = self.config.solver
        keys = list(obs.corners)
        uv = np.array([obs.corners[k] for k in keys])
        obj = self.board.object_points()
        H = homographies(np.broadcast_to(obj[:, :2], (len(keys),) + obj[:, :2].shape), uv)
        K, how = intrinsics_from_homographies(H, obs.size)
        T = poses_from_homographies(K, H)
        view_of = {(obs.name, k): i for i, k in enumerate(keys)}
        prob, items = self._problem([obs.name], {obs.name: obs}, view_of, len(keys))
        state = State(_theta(K)[None], np.zeros((1, 6)), _pose6(T))
        free = Free.all(prob, cfg.fix)
        state, info = lm_solve(prob, state, free, max_iterations=cfg.max_evaluations)
        keep = np.ones(prob.n_obs, dtype=bool)
        while cfg.reject_outliers:
            rms = observation_rms(prob, state)
            worst = self._outlier(rms, keep)
            if worst is None:
                break
            others = np.median(rms[keep & (np.arange(len(rms)) != worst)])
            self.rejections.append(Rejection(
                obs.name, items[worst][1],
                f"reprojection RMS {rms[worst]:.2f} px, {rms[worst] / max(others, 1e-9):.1f}x the median "
                f"{others:.2f} px of the other views (blurred, moved or misdetected?)",
                "camera", str(obs.paths.get(items[worst][1], "")) or None))
            keep[worst] = False
            sub = prob.subset(keep)
            free = Free.all(sub, cfg.fix)
            state, info = lm_solve(sub, state, free, max_iterations=cfg.max_evaluations)
        sub = prob.subset(keep)
        fixed = tuple(cfg.fix)
        selection: list[dict[str, Any]] = []
        if cfg.select_distortion and cfg.mode == "joint":
            state, fixed, selection = self.select_distortion(sub, state, fixed)
            state, fixed = self.require_monotonic(sub, state, fixed, obs.size, selection)
        free = Free.all(sub, fixed)
        cov, _, layout = covariance(sub, state, free)
        std = self._intrinsic_std(cov, layout, 0)
        rms = observation_rms(prob, state)
        used = [items[i][1] for i in np.flatnonzero(keep)]
        for k in list(obs.corners):
            if k not in used:
                del obs.corners[k]
        T_cb = {k: _T(state.view_pose[view_of[(obs.name, k)]]) for k in used}
        n_pts = keep.sum() * self.board.n_corners
        total_rms = float(np.sqrt(np.sum(rms[keep] ** 2 * self.board.n_corners) / n_pts))
        log.info("camera %s alone: %d views, RMS %.3f px, K init %s", obs.name, len(used), total_rms, how)
        return _Single(state.theta[0].copy(), T_cb, {items[i][1]: float(rms[i]) for i in np.flatnonzero(keep)},
                       total_rms, how, std, used, fixed, selection)

    def select_distortion(self, prob: Problem, state: State, fixed: tuple[str, ...]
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

        cfg = self.config.solver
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

    def require_monotonic(self, prob: Problem, state: State, fixed: tuple[str, ...], size: tuple[int, int],
                          selection: list[dict[str, Any]]) -> tuple[State, tuple[str, ...]]:
        """Drop the highest radial terms (k3, then k2) while the fitted radial distortion folds over
        inside the image (``d(r f(r²))/dr <= 0`` somewhere up to the image corners): such a model is
        not invertible there, a sign of a polynomial fitted beyond the data (mrcal's "valid
        intrinsics region" problem)."""
        cfg = self.config.solver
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

    def _outlier(self, rms: np.ndarray, keep: np.ndarray, group: np.ndarray | None = None) -> int | None:
        """Index of the worst observation if it is an outlier within its group (camera), else None."""
        cfg = self.config.solver
        group = np.zeros(len(rms), dtype=np.int64) if group is None else group
        best, best_ratio = None, 1.0
        for g in np.unique(group[keep]):
            idx = np.flatnonzero(keep & (group == g))
            if len(idx) <= self.config.min_views:
                continue
            i = idx[np.argmax(rms[idx])]
            others = np.median(rms[idx[idx != i]])
            limit = max(cfg.outlier_factor * others, cfg.outlier_min_px)
            if rms[i] > limit and rms[i] / limit > best_ratio:
                best, best_ratio = int(i), rms[i] / limit
        return best

    def _intrinsic_std(self, cov: np.ndarray, layout, cam: int) -> np.ndarray:
        tcol = layout[0]
        std = np.zeros(9)
        for j in range(9):
            c = tcol[cam, j]
            if c >= 0:
                std[j] = np.sqrt(max(cov[c, c], 0.0))
        return std

    # -- 4: extrinsics from pairs --------------------------------------------------------------
    def initial_extrinsics(self, observations: Mapping[str, CameraObservations], singles: Mapping[str, _Single]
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
        cfg = self.config.solver
        board_scale = self.board.square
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
                        self.rejections.append(Rejection(
                            c, str(k),
                            f"pair with {p} disagrees with the other pairs by {a:.2f}° / {d / board_scale:.2f} squares "
                            f"(not taken at the same moment?); used for {c}'s intrinsics only",
                            "pair", str(observations[c].paths.get(str(k), "")) or None))
                        unpaired.add((c, str(k)))
                    keep_k = [k for k, b in zip(shared, bad) if not b]
                    Ts = Ts[~bad]
                    T_cp, ang, dist = robust_mean_pose(Ts)
                    shared = keep_k
            placed[c] = T_cp @ placed[p]
            details[c] = {"parent": p, "pairs": list(shared), "spread_deg": float(np.median(ang)), "spread_m": float(np.median(dist))}
            if len(shared) < 3:
                self.warn(f"camera {c}: extrinsics from only {len(shared)} view(s) shared with {p} (3 or more recommended)")
        return placed, details, unpaired

    # -- 5-6: the joint solve ------------------------------------------------------------------
    def refine_jointly(self, observations: Mapping[str, CameraObservations], singles: Mapping[str, _Single]) -> CalibrationResult:
        cfg = self.config.solver
        cams = list(observations)
        T_c_ref, details, unpaired = (
            self.initial_extrinsics(observations, singles) if len(cams) > 1 else ({cams[0]: np.eye(4)}, {}, set())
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
        prob, items = self._problem(cams, observations, view_of, len(view_init))
        state = State(np.stack([singles[c].theta for c in cams]), np.stack([_pose6(T_c_ref[c]) for c in cams]),
                      _pose6(np.stack(view_init)))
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
            worst = self._outlier(rms, keep, prob.obs_cam)
            if worst is None:
                break
            c, k = items[worst]
            idx = np.flatnonzero(keep & (prob.obs_cam == prob.obs_cam[worst]))
            others = np.median(rms[idx[idx != worst]])
            self.rejections.append(Rejection(
                c, k, f"in the joint solve: RMS {rms[worst]:.2f} px, {rms[worst] / max(others, 1e-9):.1f}x the median "
                      f"{others:.2f} px of {c}'s other views (disagrees with the other cameras' view of the board)",
                "joint", str(observations[c].paths.get(k, "")) or None))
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
                std=dict(zip(INTRINSIC_NAMES, map(float, self._intrinsic_std(cov, layout, ci)))),
                rms_px=float(np.sqrt(np.mean(np.sum(r**2, -1)))),
                keys=used,
                view_rms={items[i][1]: float(rms_obs[i]) for i in idx},
                corners={items[i][1]: prob.obs_uv[i] for i in idx},
                residuals={items[i][1]: res[i] for i in idx},
                coverage=coverage([prob.obs_uv[i] for i in idx], observations[c].size, self.board),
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
                p_inv, std = _pose6(inv_T(_T(p))), np.full(6, np.inf)
            d = details.get(c, {})
            extrinsics[c] = ExtrinsicsResult(c, d.get("parent", cams[0]), _T(p_inv), np.degrees(std[:3]), std[3:],
                                             d.get("pairs", []), d.get("spread_deg", float("nan")), d.get("spread_m", float("nan")))
        total_rms = float(np.sqrt(np.mean(np.sum(res[keep] ** 2, -1))))
        return self._result(cam_results, extrinsics, total_rms,
                            {"evaluations": info.nfev, "status": info.message, "sigma_px": float(np.sqrt(sigma2)),
                             "residuals": int(2 * sub.n_points), "unknowns": int(layout[3])})

    # -- mode opencv ---------------------------------------------------------------------------
    def opencv_style(self, observations: Mapping[str, CameraObservations], singles: Mapping[str, _Single]) -> CalibrationResult:
        """Per-camera intrinsics (as ``calibrateCamera``), then each camera's ``T_c_ref`` with the
        intrinsics fixed from the views it shares with the reference (as ``stereoCalibrate`` with
        ``CALIB_FIX_INTRINSIC``)."""
        cfg = self.config.solver
        cams = list(observations)
        ref = cams[0]
        cam_results = {}
        for c in cams:
            s = singles[c]
            uv = [observations[c].corners[k] for k in s.keys]
            r = []
            for k in s.keys:
                T = s.T_cam_board[k]
                p = self.board.object_points() @ T[:3, :3].T + T[:3, 3]
                r.append(project_points(np.repeat(s.theta[None], len(p), 0), p) - observations[c].corners[k])
            cam_results[c] = CameraResult(
                name=c, size=observations[c].size, intrinsics=_intrinsics(s.theta, observations[c].size, cfg.fix),
                std=dict(zip(INTRINSIC_NAMES, map(float, s.std))), rms_px=s.rms, keys=list(s.keys),
                view_rms=dict(s.view_rms), corners={k: observations[c].corners[k] for k in s.keys},
                residuals=dict(zip(s.keys, r)), coverage=coverage(uv, observations[c].size, self.board), init=s.init,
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
            prob, items = self._problem([ref, c], observations, view_of, len(shared))
            Ts = np.stack([singles[c].T_cam_board[k] @ inv_T(singles[ref].T_cam_board[k]) for k in shared])
            T_c_ref, ang, dist = robust_mean_pose(Ts)
            state = State(np.stack([singles[ref].theta, singles[c].theta]), np.stack([np.zeros(6), _pose6(T_c_ref)]),
                          _pose6(np.stack([singles[ref].T_cam_board[k] for k in shared])))
            free = Free.all(prob)
            free.theta[:] = False
            state, info = lm_solve(prob, state, free, max_iterations=cfg.max_evaluations)
            cov, _, layout = covariance(prob, state, free)
            cols = layout[1][1]
            p_inv, cov_inv = _inv_pose_cov(state.cam_pose[1], cov[np.ix_(cols, cols)])
            std = np.sqrt(np.maximum(np.diag(cov_inv), 0))
            extrinsics[c] = ExtrinsicsResult(c, ref, _T(p_inv), np.degrees(std[:3]), std[3:], shared,
                                             float(np.median(ang)), float(np.median(dist)))
            extrinsics[c].stereo_rms = info.rms  # type: ignore[attr-defined]
        all_r = np.concatenate([np.concatenate(list(cr.residuals.values())) for cr in cam_results.values()])
        return self._result(cam_results, extrinsics, float(np.sqrt(np.mean(np.sum(all_r**2, -1)))), {"mode": "opencv"})

    # -- assembly ------------------------------------------------------------------------------
    def _result(self, cams: dict[str, CameraResult], extrinsics: dict[str, ExtrinsicsResult], rms: float,
                solver_info: dict[str, Any]) -> CalibrationResult:
        cfg = self.config
        names = list(cams)
        ref = names[0]
        depth = cfg.depth_camera or ref
        color = cfg.color_camera or ("rgb" if "rgb" in cams else ref)
        for role, n in (("depth_camera", depth), ("color_camera", color)):
            if n not in cams:
                raise CalibrationError(f"{role}: {n!r} is not one of the cameras ({', '.join(names)})")
        rig_cams = {}
        for n, cr in cams.items():
            calib = {"rms_px": round(cr.rms_px, 6), "views": len(cr.keys),
                     "std": {k: float(f"{v:.6g}") for k, v in cr.std.items()}}
            rig_cams[n] = Camera(n, cr.intrinsics, calib)
        ext_std = {
            f"T_{ref}_{n}": {"rotation_deg": [float(f"{v:.6g}") for v in ex.std_rotation_deg],
                             "translation_m": [float(f"{v:.6g}") for v in ex.std_translation_m]}
            for n, ex in extrinsics.items()
        }
        rig = Rig(rig_cams, depth_camera=depth, color_camera=color, depth_scale=cfg.depth_scale,
                  T_ref_cam={n: ex.T_ref_cam for n, ex in extrinsics.items()}, reference=ref,
                  name=cfg.name or f"calibrated {'/'.join(names)} ({self.board.spec})", extrinsics_std=ext_std)
        return CalibrationResult(rig=rig, board=self.board, reference=ref, cameras=cams, extrinsics=extrinsics, rms_px=rms,
                                 rejections=list(self.rejections), warnings=list(self.warnings), config=cfg,
                                 timings=dict(self.timings), solver=solver_info)

    def check_determined(self, result: CalibrationResult, observations: Mapping[str, CameraObservations]) -> None:
        """Refuse a focal length the views do not determine (relative standard deviation above
        :data:`MAX_FOCAL_STD`): boards all seen face-on, or nearly so, constrain it barely at all
        (Zhang: parallel board planes are degenerate), and the solver then returns a confident-looking
        number far from the truth."""
        for n, cr in result.cameras.items():
            k = cr.intrinsics
            rel = max(cr.std["fx"] / k.fx, cr.std["fy"] / k.fy)
            if rel > MAX_FOCAL_STD:
                paths = observations[n].paths if n in observations else {}
                raise CalibrationError(
                    f"camera {n}: the {len(cr.keys)} views do not determine the focal length (fx {k.fx:.1f} ± "
                    f"{cr.std['fx']:.1f}, fy {k.fy:.1f} ± {cr.std['fy']:.1f}: more than {MAX_FOCAL_STD:.0%}); "
                    "tilt the board by 20 degrees or more in different directions between views",
                    next(iter(paths.values())).parent if paths else None)

    def check_coverage(self, result: CalibrationResult) -> None:
        for n, cr in result.cameras.items():
            if cr.coverage < self.config.min_coverage:
                self.warn(f"camera {n}: the boards cover only {cr.coverage:.0%} of the image "
                          f"(aim for {self.config.min_coverage:.0%}+: move the board into the corners and edges)")
        result.warnings = list(self.warnings)

    def warn(self, message: str) -> None:
        log.warning("%s", message)
        self.warnings.append(message)


def calibrate(
    cameras: Mapping[str, str | Path | Sequence[str | Path]],
    board: str | Path | Board | None = None,
    config: CalibrateConfig | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> CalibrationResult:
    """Calibrate a rig from checkerboard images.

    Args:
        cameras: camera name -> folder, glob pattern or list of image paths; the first camera is
            the reference (for a D415: ``left``, the depth camera). Images with the same pairing
            key (file stem) in different cameras were taken at the same moment.
        board: board file, shipped board name, ``COLSxROWS@SQUARE`` or :class:`Board`
            (default: ``config.board``).
        config: :class:`CalibrateConfig`.
        progress: optional ``callback(stage, done, total)``.

    Returns:
        :class:`CalibrationResult`; ``.rig`` is the calibrated :class:`~directfusion.rig.Rig`.
    """
    config = config or CalibrateConfig()
    b = load_board(board if board is not None else config.board)
    return Calibrator(config, b, progress).run(cameras)


def calibrate_observations(
    observations: Mapping[str, CameraObservations] | Mapping[str, tuple[tuple[int, int], Mapping[str, np.ndarray]]],
    board: str | Path | Board,
    config: CalibrateConfig | None = None,
) -> CalibrationResult:
    """Calibrate from corners already detected: camera -> :class:`CameraObservations` or
    ``(size, {key: corners (N, 2)})``."""
    obs = {}
    for name, o in observations.items():
        if isinstance(o, CameraObservations):
            obs[name] = CameraObservations(o.name, o.size, dict(o.corners), dict(o.paths))
        else:
            size, corners = o
            obs[name] = CameraObservations(name, tuple(size), {k: np.asarray(v, dtype=np.float64) for k, v in corners.items()})
    return Calibrator(config or CalibrateConfig(), load_board(board)).solve(obs)

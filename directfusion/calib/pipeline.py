"""``calibrate``: a camera rig from checkerboard images (paper eqs. 1-5), with uncertainty.

:class:`Calibrator` runs the stages, each in a module of its own, and hands every stage the one
:class:`~directfusion.calib.findings.Findings` of the run (what was left out and why, warnings):

1. collect the images of every camera and their pairing keys (:mod:`~directfusion.calib.sources`),
   or, from a board recording, detect the board in every frame and choose the views
   (:mod:`~directfusion.calib.recording`, :mod:`~directfusion.calib.selection`);
2. detect the corners, in parallel, and keep the usable ones (:mod:`~directfusion.calib.observations`):
   images without a usable board, unreadable ones and ones of another size than the rest of their
   camera are rejected with the reason;
3. calibrate every camera alone and choose its distortion model (:mod:`~directfusion.calib.single`):
   Zhang's closed-form K, board poses, a least-squares refinement of K, distortion (k1 k2 p1 p2 k3)
   and poses; views whose residual is far above the others' are rejected and the camera re-solved;
4-6. the rig in one of two solver modes (:mod:`~directfusion.calib.rigsolve`): ``joint``
   (extrinsics ``T_c_ref`` from paired views combined robustly (eq. 2), one joint least-squares
   refinement of everything, rejecting observations that disagree with the rest, standard
   deviations from ``(J^T J)^-1 sigma²``), or ``opencv`` (what a bare OpenCV script does:
   ``calibrateCamera`` per camera, ``stereoCalibrate`` with the intrinsics fixed, for
   like-for-like comparisons);
7. with ``backend: mrcal``, mrcal on the same detections as a cross-check
   (:mod:`~directfusion.calib.mrcal_backend`).

The rig and the result are assembled here.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from directfusion.blas import blas_threads
from directfusion.calib.board import Board, load_board
from directfusion.calib.detect import Detection, DetectionConfig, ImageRef
from directfusion.calib.findings import Findings, Rejection
from directfusion.calib.mrcal_backend import cross_check
from directfusion.calib.observations import CameraObservations, check_views, detect_all, usable_observations
from directfusion.calib.recording import BoardRecording, choose_views, factory_comparison, no_views_message
from directfusion.calib.rigsolve import CameraResult, ExtrinsicsResult, RigSolution, opencv_style, refine_jointly
from directfusion.calib.selection import SelectionConfig
from directfusion.calib.single import calibrate_alone
from directfusion.calib.solver import SolverConfig
from directfusion.calib.sources import collect_images
from directfusion.config import option, validated
from directfusion.errors import CalibrationError
from directfusion.geometry import so3_log
from directfusion.rig import DEPTH_SCALE_RANGE, Camera, Rig

__all__ = [
    "MAX_FOCAL_STD",
    "CalibrateConfig",
    "CalibrationResult",
    "Calibrator",
    "calibrate",
    "calibrate_observations",
]


# -- configuration -------------------------------------------------------------------------------
@dataclass
@validated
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
    depth_scale: float = option(0.001, ge=DEPTH_SCALE_RANGE[0], le=DEPTH_SCALE_RANGE[1])  # the rig's bounds
    depth_camera: str = ""
    color_camera: str = ""
    min_views: int = option(3, ge=2)
    recommended_views: int = option(12, ge=1)
    min_coverage: float = option(0.35, ge=0, le=1)
    backend: str = option("directfusion", choices=("directfusion", "mrcal"))
    name: str = ""
    detection: DetectionConfig = field(default_factory=DetectionConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)


# -- data ----------------------------------------------------------------------------------------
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


#: a focal length known to no better than this (relative standard deviation) misplaces colour on
#: depth by as much of the distance from the image centre (16 px at the edge of a 640 px image):
#: such views are to be retaken, not used
MAX_FOCAL_STD = 0.05


# -- the pipeline --------------------------------------------------------------------------------
class Calibrator:
    """Builds a rig from checkerboard images per camera (see the module docstring).

    One instance is one run: its :class:`~directfusion.calib.findings.Findings` collect the
    rejections and warnings of every stage, and its ``timings`` the time of each.
    """

    def __init__(self, config: CalibrateConfig | None = None, board: Board | None = None,
                 progress: Callable[[str, int, int], None] | None = None):
        self.config = config or CalibrateConfig()
        self.board = board or load_board(self.config.board)
        self.progress = progress
        self.findings = Findings()
        self.timings: dict[str, float] = {}

    # -- table of contents ---------------------------------------------------------------------
    def run(self, cameras: Mapping[str, str | Path | Sequence[str | Path]]) -> CalibrationResult:
        """Calibrate from image sources per camera (the first is the reference)."""
        return self.run_images(collect_images(cameras))

    def run_images(self, images: Mapping[str, list[ImageRef]]) -> CalibrationResult:
        """Calibrate from collected images (:func:`~directfusion.calib.sources.collect_images`)."""
        t0 = time.perf_counter()
        detections = detect_all(images, self.board, self.config.detection, self.progress)
        observations = usable_observations(images, detections, self.board, self.findings)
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
            self.findings.warn(f"only {len(chosen.chosen)} distinct sharp views of the whole board in every camera "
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
        """Calibrate from detected corners (steps 3-7)."""
        with blas_threads(1):
            return self._solve(observations)

    def _solve(self, observations: Mapping[str, CameraObservations]) -> CalibrationResult:
        cfg = self.config
        t0 = time.perf_counter()
        check_views(observations, cfg.min_views, cfg.recommended_views, self.findings)
        singles = {name: calibrate_alone(obs, self.board, cfg.solver, cfg.min_views, self.findings)
                   for name, obs in observations.items()}
        self.timings["alone_s"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        if len(observations) == 1 or cfg.solver.mode == "joint":
            solution = refine_jointly(observations, singles, self.board, cfg.solver, cfg.min_views, self.findings)
        else:
            solution = opencv_style(observations, singles, self.board, cfg.solver)
        self.timings["joint_s"] = time.perf_counter() - t1
        self.check_determined(solution, observations)
        self.check_coverage(solution)
        result = self._result(solution)
        if cfg.backend == "mrcal":
            t2 = time.perf_counter()
            result.cross_check = cross_check(result, observations, self.board)
            result.timings["mrcal_s"] = time.perf_counter() - t2
        return result

    # -- assembly ------------------------------------------------------------------------------
    def _result(self, solution: RigSolution) -> CalibrationResult:
        cfg = self.config
        cams, extrinsics = solution.cameras, solution.extrinsics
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
        return CalibrationResult(rig=rig, board=self.board, reference=ref, cameras=cams, extrinsics=extrinsics,
                                 rms_px=solution.rms_px, rejections=list(self.findings.rejections),
                                 warnings=list(self.findings.warnings), config=cfg, timings=dict(self.timings),
                                 solver=solution.solver)

    def check_determined(self, solution: RigSolution, observations: Mapping[str, CameraObservations]) -> None:
        """Refuse a focal length the views do not determine (relative standard deviation above
        :data:`MAX_FOCAL_STD`): boards all seen face-on, or nearly so, constrain it barely at all
        (Zhang: parallel board planes are degenerate), and the solver then returns a confident-looking
        number far from the truth."""
        for n, cr in solution.cameras.items():
            k = cr.intrinsics
            rel = max(cr.std["fx"] / k.fx, cr.std["fy"] / k.fy)
            if rel > MAX_FOCAL_STD:
                paths = observations[n].paths if n in observations else {}
                raise CalibrationError(
                    f"camera {n}: the {len(cr.keys)} views do not determine the focal length (fx {k.fx:.1f} ± "
                    f"{cr.std['fx']:.1f}, fy {k.fy:.1f} ± {cr.std['fy']:.1f}: more than {MAX_FOCAL_STD:.0%}); "
                    "tilt the board by 20 degrees or more in different directions between views",
                    next(iter(paths.values())).parent if paths else None)

    def check_coverage(self, solution: RigSolution) -> None:
        """Warn about cameras whose boards cover too little of the image (distortion there is a guess)."""
        for n, cr in solution.cameras.items():
            if cr.coverage < self.config.min_coverage:
                self.findings.warn(f"camera {n}: the boards cover only {cr.coverage:.0%} of the image "
                                   f"(aim for {self.config.min_coverage:.0%}+: move the board into the corners and edges)")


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

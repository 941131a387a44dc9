"""``directfusion demo``: the whole chain on synthetic data with exact ground truth, offline.

:meth:`Demo.run` reads like the product's table of contents: render the synthetic D415's
checkerboard views and calibrate them; render a room as that D415 records it (depth in the left
IR camera, colour in the RGB camera); register the depth to colour with the calibrated rig;
reconstruct (tracking, loop closure, surfel fusion); evaluate everything against the truth.
Every stage writes its files into the demo folder exactly as the corresponding command would, so
each step can be rerun by hand on them (the summary lists the commands).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from directfusion.align import align_capture
from directfusion.calib.pipeline import CalibrateConfig, CalibrationResult, calibrate
from directfusion.calib.report import write_report
from directfusion.config import option, validated
from directfusion.evaluation import EvaluationConfig, Evaluator
from directfusion.fixtures import SyntheticCapture, write_synthetic_capture
from directfusion.fixtures.boards import render_board_views, write_board_folders
from directfusion.geometry import so3_log
from directfusion.io import open_capture
from directfusion.io.atomic import OutputFolder, atomic_write_text, fingerprint_of, prepare_output_dir
from directfusion.io.runconfig import write_config
from directfusion.rig import Rig
from directfusion.slam.system import Reconstruction, ReconstructConfig

log = logging.getLogger(__name__)

__all__ = ["DemoConfig", "Demo", "StageResult", "calibrate_synthetic_d415", "errors_against_truth"]

#: progress callback: (stage name, done, total)
Progress = Callable[[str, int, int], None]


@dataclass
@validated
class DemoConfig:
    frames: int = option(150, ge=10, le=3600)  # synthetic room frames (30 fps: 5 s of video; at most 2 minutes)
    board_views: int = option(12, ge=3)  # checkerboard views per camera
    noise: bool = True  # sensor-like depth noise on the room capture
    seed: int = option(0, ge=0, le=2**32 - 1)  # numpy's seeds: whole numbers of 32 bits
    align_method: str = option("w-matrix", choices=("w-matrix", "exact"))
    workers: int = option(0, ge=0)  # align worker processes (0: one per core)


@dataclass
class StageResult:
    name: str
    seconds: float
    figures: list[tuple[str, Any]] = field(default_factory=list)
    outputs: list[str] = field(default_factory=list)
    command: str = ""


class Demo:
    """The demo pipeline; ``run()`` returns one :class:`StageResult` per stage."""

    def __init__(self, out: str | Path, config: DemoConfig | None = None, progress: Progress | None = None):
        self.config = config or DemoConfig()
        self.folder = OutputFolder.claim(out, "demo", fingerprint=fingerprint_of(self.config))
        self.out = self.folder.path
        self.progress = progress or (lambda stage, done, total: None)
        self.results: list[StageResult] = []
        self.rig = None
        self.truth_rig = None
        self.raw_capture: Path | None = None
        self.aligned_capture: Path | None = None

    # -- table of contents ------------------------------------------------------------------
    def run(self) -> list[StageResult]:
        with self.folder.begin():
            write_config(self.out, "demo", self.config, arguments={"out": str(self.out)})
            self._stage("calibrate", self.calibrate)
            self._stage("render room", self.render_room)
            self._stage("align", self.align)
            self._stage("reconstruct", self.reconstruct)
            self._stage("evaluate", self.evaluate)
            self.folder.finish()
        return self.results

    # -- stages -----------------------------------------------------------------------------
    def calibrate(self) -> StageResult:
        out = self.out / "calibration"
        result = calibrate_synthetic_d415(out, seed=self.config.seed, n_views=self.config.board_views)
        self.rig = result.rig
        self.truth_rig = result.truth
        err = errors_against_truth(result, result.truth)
        figs = [
            ("views used per camera", ", ".join(f"{n} {len(c.keys)}/{c.images or len(c.keys)}" for n, c in result.cameras.items())),
            ("reprojection RMS", f"{err['rms_px']:.3f} px"),
            ("focal length error (max)", f"{err['focal_error_pct']:.3f} %"),
            ("principal point error (max)", f"{err['principal_point_error_px']:.2f} px"),
            ("baseline error (max)", f"{err['baseline_error_mm']:.3f} mm"),
            ("rotation error (max)", f"{err['rotation_error_deg']:.4f} °"),
        ]
        return StageResult("calibrate", 0.0, figs, [str(out / "rig.yaml")],
                           f"directfusion calibrate --board {out}/boards/board.yaml --camera left={out}/boards/left "
                           f"--camera right={out}/boards/right --camera rgb={out}/boards/rgb -o {out}/rig.yaml")

    def render_room(self) -> StageResult:
        out = self.out / "capture_d415"
        cap = SyntheticCapture(seed=self.config.seed, form="d415", frames=self.config.frames,
                               noise=self.config.noise, rig=self.truth_rig)
        self._synthetic = cap
        write_synthetic_capture(cap, out, progress=lambda d, t: self.progress("render room", d, t))
        self.raw_capture = out
        d = cap.rig.depth
        c = cap.rig.color
        return StageResult("render room", 0.0, [
            ("frames", len(cap)),
            ("depth camera", f"{cap.rig.depth_camera} {d.width}x{d.height}, fx {d.fx:.1f}"),
            ("colour camera", f"{cap.rig.color_camera} {c.width}x{c.height}, fx {c.fx:.1f}, {c.distortion.model}"),
            ("depth noise", "sensor-like" if self.config.noise else "none (quantisation only)"),
        ], [str(out)])

    def align(self) -> StageResult:
        out = self.out / "capture_aligned"
        with open_capture(self.raw_capture) as cap:
            summary = align_capture(cap, out, rig=self.rig, method=self.config.align_method,
                                    workers=self.config.workers or None, force=True,
                                    progress=lambda d, t, **_: self.progress("align", d, t))
        self.aligned_capture = out
        err = self._alignment_error(out)
        return StageResult("align", 0.0, [
            ("method", self.config.align_method),
            ("frames", summary.frames_out),
            ("throughput", f"{summary.fps:.1f} frames/s"),
            ("colour pixels with depth", f"{100 * summary.valid_share:.1f} %"),
            ("depth error vs truth (median)", f"{err['median_mm']:.2f} mm"),
            ("depth within 1 cm of truth", f"{100 * err['within_1cm']:.1f} %"),
        ], [str(out)], f"directfusion align {self.raw_capture} --rig {self.out}/calibration/rig.yaml -o {out}")

    def reconstruct(self) -> StageResult:
        out = self.out / "reconstruction"
        cfg = ReconstructConfig()
        with open_capture(self.aligned_capture) as cap:
            n = len(cap)
            out_dir = prepare_output_dir(out, inputs=[cap.path])
            done = [0]

            def progress(rec, info) -> None:
                done[0] += 1
                self.progress("reconstruct", done[0], n)

            system = Reconstruction(cap.rig, cfg)
            cfg = system.config  # as chosen for the camera (written to config.yaml)
            result = system.run(cap, progress)
            write_config(out_dir, "reconstruct", cfg, {"capture": str(cap.path), "out": str(out_dir)})
            result.write(out_dir, str(cap.path))
        self._reconstruction = result
        s = result.summary
        return StageResult("reconstruct", 0.0, [
            ("frames tracked", f"{s['frames']} ({s['ok']} ok, {s['weak']} weak, {s['lost']} lost)"),
            ("keyframes", s["keyframes"]),
            ("loop closures", s["loop_closures"]),
            ("frames fused", s["fused"]),
            ("surfels written", s.get("surfels_exported", 0)),
            ("throughput", f"{s['fps']:.1f} frames/s (CPU/wall {s['cpu_per_wall']:.2f})"),
        ], [str(out / n) for n in ("trajectory.tum", "keyframes.tum", "map.ply", "preview.png", "overview.png", "stats.json")],
            f"directfusion reconstruct {self.aligned_capture} -o {out}")

    def evaluate(self) -> StageResult:
        """ATE/RPE against the synthetic ground truth (as ``directfusion evaluate``) and the map's
        distance to the true room surfaces, the map taken into the room frame by the ATE's SE(3)
        alignment."""
        res = self._reconstruction
        truth = self._synthetic.groundtruth
        ev = Evaluator(EvaluationConfig()).run(res.trajectory, truth, "reconstruction", "ground truth")
        figs = [
            ("ATE (RMSE)", f"{ev.ate['rmse'] * 1e3:.2f} mm"),
            ("RPE per frame (RMSE)", f"{ev.rpe_translation['rmse'] * 1e3:.2f} mm, {ev.rpe_rotation['rmse']:.3f} °"),
        ]
        surf = self._surface_error(ev)
        if surf is not None:
            figs += [("surface error (mean)", f"{surf['mean_mm']:.2f} mm"),
                     ("surface error (95 %)", f"{surf['p95_mm']:.2f} mm"),
                     ("surfels within 1 cm", f"{100 * surf['within_1cm']:.1f} %")]
        else:
            figs.append(("surface error", f"n/a: no stable surfels after {res.summary['fused']} fused frames"))
        figs.append(("fps (reconstruct)", f"{res.summary['fps']:.1f} frames/s"))
        gt = self.raw_capture / "groundtruth.tum"
        return StageResult("evaluate", 0.0, figs, [],
                           f"directfusion evaluate {self.out}/reconstruction/trajectory.tum --gt {gt}")

    # -- helpers -----------------------------------------------------------------------------
    def _alignment_error(self, aligned: Path, samples: int = 5) -> dict[str, float]:
        """Registered depth against the exact depth in the colour camera, on a few frames."""
        errs = []
        with open_capture(aligned) as cap:
            for i in np.linspace(0, len(cap) - 1, min(samples, len(cap))).astype(int):
                got = cap.frame(int(i)).depth_m()
                truth = self._synthetic.depth_in_color(int(i))
                m = (got > 0) & (truth > 0)
                errs.append(np.abs(got[m] - truth[m]))
        e = np.concatenate(errs) if errs else np.zeros(1)
        return {"median_mm": float(np.median(e) * 1000), "within_1cm": float(np.mean(e < 0.01))}

    def _surface_error(self, ev) -> dict[str, float] | None:
        """Distance of the map's (stable) surfels to the room, in the ground-truth frame."""
        fusion = self._reconstruction.fusion
        if fusion is None or not len(fusion.cloud):
            return None
        P = fusion.cloud.positions.astype(np.float64)
        P = ev.scale * P @ ev.rotation.T + ev.translation
        d = self._synthetic.room.distance_to_surface(P)
        return {"mean_mm": float(d.mean() * 1e3), "p95_mm": float(np.percentile(d, 95) * 1e3),
                "within_1cm": float(np.mean(d < 0.01))}

    def _stage(self, name: str, fn: Callable[[], StageResult]) -> StageResult:
        log.info("demo: %s", name)
        t0 = time.perf_counter()
        res = fn()
        res.seconds = time.perf_counter() - t0
        self.results.append(res)
        return res


# -- the calibration step: synthetic D415 board images -> calibrated rig ------------------------
# calibrate_synthetic_d415 renders the synthetic D415's checkerboard views (directfusion.fixtures.boards:
# the d415-paper K and extrinsics, distorted RGB camera), writes them as <out>/boards/{left,right,rgb}/,
# calibrates them exactly as `directfusion calibrate` would and writes <out>/rig.yaml and
# <out>/calibration_report/; errors_against_truth gives the figures the demo prints.
def calibrate_synthetic_d415(out: str | Path, seed: int = 0, n_views: int = 12, noise: float = 1.5, blur: float = 0.5,
                             config: CalibrateConfig | None = None, report: bool = True) -> CalibrationResult:
    """Render, calibrate and save; returns the :class:`CalibrationResult` (``.rig`` is the rig)."""
    root = prepare_output_dir(out)
    views = render_board_views(n_views=n_views, seed=seed, noise=noise, blur=blur)
    folders = write_board_folders(root / "boards", views)
    config = config or CalibrateConfig(board=views.board.spec, name="synthetic D415, calibrated by directfusion demo")
    result = calibrate(folders, board=views.board, config=config)
    result.truth = views.rig  # type: ignore[attr-defined]
    atomic_write_text(root / "rig.yaml", result.rig.to_yaml())
    if report:
        rep = write_report(result, root / "calibration_report")
        write_config(rep, "demo calibrate", config, arguments={"seed": seed, "n_views": n_views, "noise": noise, "blur": blur})
    return result


def errors_against_truth(result: CalibrationResult, truth: Rig) -> dict[str, Any]:
    """Largest errors of a calibrated rig against the true one (focal %, principal point px,
    baseline mm, rotation °), plus the largest reported standard deviations for scale."""
    fx = max(max(abs(cr.intrinsics.fx / truth.intrinsics(n).fx - 1), abs(cr.intrinsics.fy / truth.intrinsics(n).fy - 1))
             for n, cr in result.cameras.items())
    pp = max(max(abs(cr.intrinsics.cx - truth.intrinsics(n).cx), abs(cr.intrinsics.cy - truth.intrinsics(n).cy))
             for n, cr in result.cameras.items())
    base = rot = 0.0
    for n, ex in result.extrinsics.items():
        T = truth.T_ref_cam[n]
        base = max(base, abs(np.linalg.norm(ex.T_ref_cam[:3, 3]) - np.linalg.norm(T[:3, 3])))
        rot = max(rot, float(np.degrees(np.linalg.norm(so3_log(ex.T_ref_cam[:3, :3] @ T[:3, :3].T)))))
    return {"focal_error_pct": 100 * fx, "principal_point_error_px": pp, "baseline_error_mm": 1000 * base,
            "rotation_error_deg": rot, "rms_px": result.rms_px}

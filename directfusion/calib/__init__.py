"""Calibration of camera rigs from checkerboard images (issue 3; paper eqs. 1-5).

Public API:

* :func:`calibrate` (images per camera -> :class:`CalibrationResult` with ``.rig``),
  :func:`calibrate_observations` (from detected corners), :class:`CalibrateConfig`;
* :func:`write_report` (report.json, report.md, PNG plots) and :func:`export_rig`
  (OpenCV FileStorage YAML, ORB-SLAM2 settings, mrcal ``.cameramodel``);
* boards: :class:`Board`, :func:`load_board`.
"""

from directfusion.calib.board import Board, load_board
from directfusion.calib.detect import DetectionConfig
from directfusion.calib.export import EXPORT_FORMATS, export_rig
from directfusion.calib.observations import CameraObservations
from directfusion.calib.pipeline import CalibrateConfig, CalibrationResult, Calibrator, calibrate, calibrate_observations
from directfusion.calib.solver import SolverConfig
from directfusion.calib.report import report_dict, write_report

__all__ = [
    "Board",
    "load_board",
    "DetectionConfig",
    "SolverConfig",
    "CalibrateConfig",
    "CalibrationResult",
    "CameraObservations",
    "Calibrator",
    "calibrate",
    "calibrate_observations",
    "write_report",
    "report_dict",
    "export_rig",
    "EXPORT_FORMATS",
]

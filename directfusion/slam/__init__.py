"""Direct RGB-D tracking (paper eqs. 15-17) and the SLAM back-end pieces.

Front end (issue 5): :class:`Tracker` (built from a :class:`TrackerConfig`) tracks frames by
inverse-compositional photometric Gauss-Newton on selected pixels, with an optional geometric
term, and reports a :class:`TrackResult` per frame; :func:`track_capture` runs it over a capture
and returns a :class:`TrackOutput` (trajectory, keyframes, per-frame stats). Modules:

* :mod:`.photometric` - batch-first, differentiable torch residuals, Jacobians, robust weights;
* :mod:`.align` - the coarse-to-fine Gauss-Newton engine (numpy/OpenCV inner loop);
* :mod:`.pyramid`, :mod:`.prepare`, :mod:`.select`, :mod:`.keyframe` - per-frame preparation
  (sampling through the lens instead of undistorting every frame), pixel selection and
  reference data;
* :mod:`.clock` - exposure times of a frame-rate camera from its jittery timestamps;
* :mod:`.relocalise` - ORB + PnP relocalisation;
* :mod:`.posegraph` - SE(3) pose-graph optimisation (back end).

Why numpy in the hot path
-------------------------
The issue asks for torch/kornia in the method. The differentiable residuals, Jacobians and robust
weights are torch (:mod:`.photometric`, with :func:`directfusion.geometry.se3_exp_torch` for the
exponential; the tests check the analytic Jacobians against autograd and ``gradcheck`` in float64,
and :meth:`Tracker.residuals` gives users ``d r / d xi``), and the pyramid can be built by torch or
kornia (``TrackerConfig.pyramid``). The Gauss-Newton loop that runs several times per frame on a
few thousand points is numpy + OpenCV, because at that size per-call overhead decides: a torch
iteration, eager or compiled, costs more than the numpy one, and kornia's pyramid, gradient and
``Se3.exp`` each cost more than their share of a frame's budget against ``cv2.resize`` area means,
OpenCV central differences and :func:`directfusion.geometry.exp6`. ``bench/track.py`` measures
each of these against the other in every run (figures in ``bench/RESULTS.md``).
"""

from directfusion.slam.keyframe import Keyframe
from directfusion.slam.tracker import LOST, OK, STATES, WEAK, Tracker, TrackerConfig, TrackOutput, TrackResult, track_capture

__all__ = ["Tracker", "TrackerConfig", "TrackResult", "TrackOutput", "track_capture", "Keyframe", "STATES", "OK", "WEAK", "LOST"]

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
* :mod:`.relocalise` - ORB + PnP relocalisation; :mod:`.se3` - small SE(3) helpers;
* :mod:`.posegraph` - SE(3) pose-graph optimisation (back end).

Why numpy in the hot path
-------------------------
The issue asks for torch/kornia in the method. The differentiable residuals, Jacobians and robust
weights are torch (:mod:`.photometric`, kornia's ``Se3`` for the exponential; the tests check
the analytic Jacobians against autograd and ``gradcheck`` in float64, and
:meth:`Tracker.residuals` gives users ``d r / d xi``), and the pyramid can be built by torch or
kornia (``TrackerConfig.pyramid``). The Gauss-Newton loop that runs ~9 times per frame on ~1500
points is numpy + OpenCV, because at that size per-call overhead decides: one photometric
iteration (warp, bilinear sample, residuals, Student-t weights, 9x9 normal equations, 8x8 solve)
measured on 1858 points of a TUM keyframe, one thread, median (``bench/track.py``, which prints
these figures every run): numpy + ``cv2.remap`` 37 us, torch eager under ``inference_mode`` with
tensors made once 87 us; ``torch.compile`` works offline (gcc is present) but took 32 s to
compile on first use (9 s from its cache) and ran at 112 us against numpy's 56 us in the same
loaded run (``bench/track.py --torch-compile``). kornia's pyramid (5-7 ms for three 640x480
levels), ``spatial_gradient`` (2-2.5 ms) and ``Se3.exp`` (0.7 ms per call) each cost more than
their share of a frame's budget, against 0.04 ms (``cv2.resize`` area means), 0.15 ms (OpenCV
central differences) and 6 us (:func:`.se3.exp6`, checked against kornia's ``Se3`` in the tests)
for what the tracker uses.
"""

from directfusion.slam.keyframe import Keyframe
from directfusion.slam.tracker import LOST, OK, STATES, WEAK, Tracker, TrackerConfig, TrackOutput, TrackResult, track_capture

__all__ = ["Tracker", "TrackerConfig", "TrackResult", "TrackOutput", "track_capture", "Keyframe", "STATES", "OK", "WEAK", "LOST"]

"""Direct RGB-D tracking (paper eqs. 15-17) and the SLAM back-end pieces.

Front end (issue 5): :class:`Tracker` (built from a :class:`TrackerConfig`) tracks frames by
inverse-compositional photometric Gauss-Newton on selected pixels, with an optional geometric
term, and reports a :class:`TrackResult` per frame; :func:`track_capture` runs it over a capture
and returns a :class:`TrackOutput` (trajectory, keyframes, per-frame stats). Modules:

* :mod:`.photometric` - batch-first, differentiable torch residuals, Jacobians, robust weights;
* :mod:`.align` - the coarse-to-fine Gauss-Newton engine (numpy/OpenCV inner loop);
* :mod:`.pyramid`, :mod:`.prepare`, :mod:`.select`, :mod:`.keyframe` - per-frame preparation,
  pixel selection and reference data;
* :mod:`.relocalise` - ORB + PnP relocalisation; :mod:`.se3` - small SE(3) helpers;
* :mod:`.posegraph` - SE(3) pose-graph optimisation (back end).
"""

from directfusion.slam.keyframe import Keyframe
from directfusion.slam.tracker import LOST, OK, STATES, WEAK, Tracker, TrackerConfig, TrackOutput, TrackResult, track_capture

__all__ = ["Tracker", "TrackerConfig", "TrackResult", "TrackOutput", "track_capture", "Keyframe", "STATES", "OK", "WEAK", "LOST"]

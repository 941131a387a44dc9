"""Long synthetic run (3,000 frames, 5 laps of the room): memory follows the surface, not the frames.

Deselected by default (about 6 minutes of rendering, tests/conftest.py); select with ``-m longrun``.
"""

from __future__ import annotations

import numpy as np
import pytest

from directfusion.fixtures import SyntheticCapture, TrajectoryConfig
from directfusion.preprocess import Undistorter
from directfusion.surfel import FusionConfig, SurfelMap, fuse_capture
from directfusion.surfel.evaluate import surface_error


@pytest.mark.longrun
def test_3000_frames_keep_the_map_bounded():
    """The surfel count follows the surface seen (surfels per covered area stays flat), not frames."""
    from scipy.spatial import cKDTree

    cap = SyntheticCapture(seed=1, form="registered", trajectory=TrajectoryConfig(frames=3000), noise=True)
    smap = SurfelMap(Undistorter(cap.rig).intrinsics, FusionConfig())
    samples = cap.room.sample_surface(0.03).points  # the room's exposed surface
    laps = []

    def progress(st):
        if st.index % 600 == 599:  # the end of each lap
            d, _ = cKDTree(smap.export(stable_only=False).positions).query(samples, distance_upper_bound=0.01)
            laps.append((st.surfels, float(np.mean(d < 0.01)), smap.counts()["bytes"]))

    res = fuse_capture(cap, cap.groundtruth, FusionConfig(), progress=progress, surfel_map=smap)
    assert len(res.fused) == 3000 and len(laps) == 5
    live, covered, mem = (np.array(x) for x in zip(*laps))
    density = live / covered  # surfels per unit of the room's surface seen
    assert density.max() < 1.2 * density.min()
    assert density[-1] <= 1.05 * density[0]
    assert mem[-1] < 2**27  # the arrays stay small (128 MiB)
    assert surface_error(res.cloud, cap.room.distance_to_surface)["mean_mm"] <= 5.0
    # per-frame cost follows the view: the last lap is not slower than the second
    ms = np.array([f.ms for f in res.frames])
    assert np.median(ms[2400:]) < 1.5 * np.median(ms[600:1200])

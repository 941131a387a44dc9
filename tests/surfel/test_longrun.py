"""Long synthetic run (3,000 frames, 5 laps of the room): memory follows the surface, not the frames.

Excluded by default (minutes of rendering); select with ``-m longrun``.
"""

from __future__ import annotations

import numpy as np
import pytest

from directfusion.fixtures import SyntheticCapture, TrajectoryConfig
from directfusion.preprocess import Undistorter
from directfusion.surfel import FusionConfig, SurfelMap, fuse_capture
from directfusion.surfel.evaluate import surface_error


@pytest.fixture(autouse=True)
def _only_when_selected(request):
    if "longrun" not in (request.config.getoption("-m") or ""):
        pytest.skip("long run: select with -m longrun")


@pytest.mark.longrun
def test_3000_frames_keep_the_map_bounded():
    cap = SyntheticCapture(seed=1, form="registered", trajectory=TrajectoryConfig(frames=3000), noise=True)
    smap = SurfelMap(Undistorter(cap.rig).intrinsics, FusionConfig())
    laps = []

    def progress(st):
        if st.index % 600 == 599:  # the end of each lap
            laps.append((st.surfels, st.stable, smap.counts()["bytes"]))

    res = fuse_capture(cap, cap.groundtruth, FusionConfig(), progress=progress, surfel_map=smap)
    assert len(res.fused) == 3000 and len(laps) == 5
    live = np.array([x[0] for x in laps])
    mem = np.array([x[2] for x in laps])
    # after the first laps the room is mapped: later laps add little (no growth with frames)
    assert live[-1] < 1.25 * live[1]
    assert mem[-1] <= 2 * mem[1]
    err = surface_error(res.cloud, cap.room.distance_to_surface)
    assert err["mean_mm"] <= 5.0
    # per-frame cost stays flat: the last lap is not slower than the second
    ms = np.array([f.ms for f in res.frames])
    assert np.median(ms[2400:]) < 1.5 * np.median(ms[600:1200])

"""Done-when 1: the synthetic room with true poses and sensor-like noise.

Mean distance of stable surfels to the true surface <= 5 mm; >= 95 % of the surface seen within
1 cm of a (stable) surfel; fusing the same frames twice grows the surfel count by < 5 %.
"""

from __future__ import annotations

import numpy as np
import pytest

from directfusion.fixtures import SyntheticCapture
from directfusion.surfel import FusionConfig, fuse_capture
from directfusion.surfel.evaluate import coverage, evaluate_synthetic, seen_surface_points, surface_error


@pytest.fixture(scope="module")
def noisy_room():
    cap = SyntheticCapture(seed=0, form="registered", frames=75, noise=True)
    res = fuse_capture(cap, cap.groundtruth, FusionConfig())
    return cap, res


@pytest.mark.slow
def test_stable_surfels_lie_on_the_surface_and_cover_what_was_seen(noisy_room):
    cap, res = noisy_room
    assert not any(res.skipped.values())
    # the incrementally kept stable count is exact
    conf = res.map.surfel_arrays()["confidence"]
    assert res.map.counts()["stable"] == int(np.count_nonzero(conf >= res.config.stable_confidence)) == len(res.cloud)
    ev = evaluate_synthetic(res, cap)
    assert ev["surfels"] > 50000
    assert ev["mean_mm"] <= 5.0
    assert ev["p95_mm"] <= 10.0
    assert ev["coverage"] >= 0.95
    # a raw (single) measurement is much worse than the fused map: fusion averages the noise
    raw = res.map.export(stable_only=False)
    assert surface_error(raw, cap.room.distance_to_surface)["mean_mm"] > ev["mean_mm"]


@pytest.mark.slow
def test_fusing_the_same_frames_twice_adds_no_layer(noisy_room):
    cap, res = noisy_room
    before = res.map.counts()
    again = fuse_capture(cap, cap.groundtruth, FusionConfig(), surfel_map=res.map)
    after = again.map.counts()
    assert after["surfels"] < 1.05 * before["surfels"]
    assert after["stable"] < 1.05 * before["stable"]
    assert surface_error(again.cloud, cap.room.distance_to_surface)["mean_mm"] <= 5.0


@pytest.mark.slow
def test_evaluation_helpers_on_exact_points(noisy_room):
    cap, res = noisy_room
    pts = seen_surface_points(cap, [0], step=16)
    assert len(pts) > 500
    assert np.abs(cap.room.distance_to_surface(pts)).max() < 1e-4  # exact depth: on the surface
    from directfusion.io.ply import SurfelCloud

    n = len(pts)
    cloud = SurfelCloud(pts.astype(np.float32), np.zeros((n, 3), np.float32), np.zeros((n, 3), np.uint8),
                        np.zeros(n, np.float32), np.ones(n, np.float32))
    assert coverage(cloud, pts) == 1.0
    assert coverage(cloud, pts + np.array([0.0, 0.0, 0.02])) < 0.05
    assert surface_error(cloud, cap.room.distance_to_surface)["max_mm"] < 0.1

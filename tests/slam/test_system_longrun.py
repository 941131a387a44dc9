"""A 3,000-frame reconstruction keeps its memory bounded (marked ``longrun``: ``pytest -m longrun``).

The synthetic room's long trajectory (``long_trajectory``: 3,000 frames = 100 s at 30 fps, five
laps whose gaze turns once around the room, sensor-like depth noise), rendered at 320x240 frame
by frame in the reader thread (nothing is held in memory but the frames in flight), reconstructed
with the default configuration. At 1,000, 2,000 and 3,000 frames the test records the process's
RSS, the live memory traced by ``tracemalloc`` (numpy reports its buffers to it), the surfel
map's size, the tracker's keyframes, the loop closer's kept places and the pose graph's size. The
map must grow with new surface, not with frames: the gaze turns once around the room over the
five laps, so the map keeps growing until the room is covered (about 2,000 frames), then stops.

The test prints its figures at each mark (``-s`` shows them).
"""

from __future__ import annotations

import gc
import tracemalloc

import numpy as np
import psutil
import pytest

from directfusion.frame import Capture

FRAMES = 3000
MARKS = (1000, 2000, 3000)


class Rendered(Capture):
    """A synthetic capture rendered on demand (random access; nothing cached)."""

    kind = "synthetic"

    def __init__(self, source):
        self.source, self.rig, self.path, self.metadata = source, source.rig, source.path, {}

    def __len__(self):
        return len(self.source)

    def timestamps(self):
        return self.source.timestamps()

    def frame(self, index):
        return self.source.frame(index)


@pytest.mark.longrun
def test_3000_frames_keep_memory_surfels_and_keyframes_bounded():
    from directfusion.evaluation import EvaluationConfig, Evaluator
    from directfusion.fixtures import SyntheticCapture, long_trajectory
    from directfusion.fixtures.captures import registered_rig
    from directfusion.rig import Rig
    from directfusion.slam.system import Reconstruction, ReconstructConfig

    base = registered_rig()
    rig = Rig({"rgb": base.color.scaled(0.5)}, depth_camera="rgb", color_camera="rgb", depth_scale=base.depth_scale,
              name="synthetic 320x240")
    probe = SyntheticCapture(seed=3, form="registered", rig=rig, frames=2)
    traj = long_trajectory(probe.room, frames=FRAMES, seed=3)
    cap = SyntheticCapture(seed=3, form="registered", rig=rig, trajectory=traj, noise=True)
    assert len(cap) == FRAMES
    cfg = ReconstructConfig()
    system = Reconstruction(rig, cfg)
    proc = psutil.Process()
    marks: dict[int, dict] = {}
    count = [0]

    def progress(rec, info) -> None:
        count[0] += 1
        if count[0] in MARKS:
            gc.collect()
            c = system.feeder.smap.counts()
            marks[count[0]] = {
                "rss_mib": proc.memory_info().rss / 2**20,
                "live_mib": tracemalloc.get_traced_memory()[0] / 2**20,
                "surfels": c["surfels"], "stable": c["stable"], "map_mib": c["bytes"] / 2**20,
                "tracker_keyframes": len(system.tracker.keyframes),
                "graph_keyframes": info["keyframes"],
                "places": sum(not r.culled for r in system.closer.records.values()),
                "loops": info["loops"],
            }

    tracemalloc.start(1)
    try:
        res = system.run(Rendered(cap), progress)
    finally:
        tracemalloc.stop()
    s = res.stats["summary"]
    for n in MARKS:
        print(f"{n} frames: " + ", ".join(f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}" for k, v in marks[n].items()))
    ate = Evaluator(EvaluationConfig()).run(res.trajectory, cap.groundtruth).ate["rmse"]
    print(f"wall {s['wall_s']:.1f} s ({s['fps']:.1f} fps), peak RSS {s['peak_rss_mib']:.0f} MiB, ATE {ate * 1e3:.2f} mm, "
          f"loop closures {s['loop_closures']}, lost {s['lost']}")

    assert s["frames"] == FRAMES and s["lost"] == 0
    a, b, c = (marks[n] for n in MARKS)
    # the map grows with new surface, not frames: frames 2,000-3,000 revisit the room
    assert c["surfels"] - b["surfels"] < 0.15 * b["surfels"]
    assert c["surfels"] - b["surfels"] < 0.5 * (b["surfels"] - a["surfels"])
    # the tracker keeps a bounded set of keyframes; the loop closer keeps places, not keyframes
    assert max(m["tracker_keyframes"] for m in marks.values()) <= cfg.keep_tracker_keyframes
    assert c["places"] - b["places"] < 0.5 * (c["graph_keyframes"] - b["graph_keyframes"])
    # memory: the last third adds little live memory (places, the graph's poses, per-frame
    # records); RSS also holds what the allocator keeps (measured +76 MiB over that third)
    assert c["live_mib"] - b["live_mib"] < 32
    assert c["rss_mib"] - b["rss_mib"] < 128
    assert ate < 0.02  # the loops keep the five laps together
    assert np.isfinite(res.trajectory.poses).all()

"""The per-frame path both fast aligners share: which frames take the plan's fast path, which the
slow path, which are empty, and one plan per depth bucket."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from directfusion.align.crop import PlanCache, depth_bucket
from directfusion.align.planned import PlannedAligner
from directfusion.camera import Intrinsics


class Recorder(PlannedAligner):
    """The mixin's contract with recording stand-ins for the aligner's own parts."""

    def __init__(self, fast=True, crop="all", plan_fast=True):
        self.depth = Intrinsics(8, 6, 5.0, 5.0, 4.0, 3.0)
        self.color = Intrinsics(10, 7, 5.0, 5.0, 5.0, 3.5)
        self.fast = fast
        self._plans = PlanCache()
        self._keys_full = np.empty(8 * 6, np.int16)
        self.crop, self.plan_fast = crop, plan_fast
        self.calls = []

    def _build_plan(self, z_lo):
        self.calls.append(("build", z_lo))
        return SimpleNamespace(crop=self.crop, fast=self.plan_fast, z_lo=z_lo)

    def _fast(self, plan, keys):
        self.calls.append(("fast", plan.z_lo))
        return np.full(self.color.shape, 1, np.uint16)

    def _slow(self, depth, flat):
        self.calls.append(("slow", int(flat.min())))
        return np.full(self.color.shape, 2, np.uint16)


def depth(values=None):
    d = np.zeros((6, 8), np.uint16)
    if values is not None:
        d[2:4, 3:6] = values
    return d


def test_the_smallest_valid_depth_picks_the_plan():
    a = Recorder()
    d = depth(3000)
    d[0, 0] = 1000  # the smallest valid depth: zeros do not count
    out = a(d)
    assert (out == 1).all()
    assert a.calls == [("build", depth_bucket(1000)[1]), ("fast", depth_bucket(1000)[1])]


def test_one_plan_per_depth_bucket():
    a = Recorder()
    assert depth_bucket(1000)[0] == depth_bucket(1001)[0] != depth_bucket(4000)[0]
    for z in (1000, 1001, 4000, 1000):
        a.register(depth(z))
    assert [c for c in a.calls if c[0] == "build"] == [("build", depth_bucket(1000)[1]), ("build", depth_bucket(4000)[1])]
    assert a.plan(1000) is a.plan(1001)


def test_no_valid_depth_or_no_overlap_gives_an_empty_image():
    a = Recorder()
    out = a(depth())
    assert out.shape == (7, 10) and out.dtype == np.uint16 and not out.any()
    assert a.calls == []  # no plan is built for an empty frame
    b = Recorder(crop=None)
    assert not b(depth(2000)).any()
    assert [c[0] for c in b.calls] == ["build"]


def test_frames_the_fast_path_cannot_take_go_the_slow_way():
    a = Recorder(plan_fast=False)
    assert (a(depth(2000)) == 2).all() and [c[0] for c in a.calls] == ["build", "slow"]
    b = Recorder(fast=False)
    assert (b(depth(2000)) == 2).all() and b.calls == [("slow", 0)]  # no plan at all


def test_the_depth_image_must_match_the_depth_camera():
    with pytest.raises(ValueError, match="depth must be 8x6 uint16"):
        Recorder().register(np.zeros((6, 8), np.float32))
    with pytest.raises(ValueError, match="depth must be 8x6 uint16"):
        Recorder().register(np.zeros((5, 8), np.uint16))

"""Frames and the Capture protocol; the once-per-frame undistortion of registered captures."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from directfusion.errors import CaptureError
from directfusion.frame import Capture, Frame
from directfusion.preprocess import Undistorter
from directfusion.rig import load_rig


def test_frame_depth_and_gray():
    rng = np.random.default_rng(0)
    color = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    depth = rng.integers(0, 65536, (24, 32), dtype=np.uint16)
    f = Frame(0, 1.0, color, depth, 1 / 5000)
    dm = f.depth_m()
    assert dm.dtype == np.float32 and np.allclose(dm, depth / 5000.0, rtol=1e-6) and np.all(dm[depth == 0] == 0)
    ref = cv2.cvtColor(color, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255
    # OpenCV rounds to integers with fixed-point BT.601 weights: within one grey level
    assert f.gray().dtype == np.float32 and np.abs(f.gray() - ref).max() <= 1 / 255


class Sequential(Capture):
    kind = "test sequence"

    def __init__(self, n):
        self.path, self.rig, self.metadata, self.n = None, load_rig("tum-fr3"), {}, n

    def __len__(self):
        return self.n

    def timestamps(self):
        return np.arange(self.n, dtype=float)

    def __iter__(self):
        for i in range(self.n):
            yield Frame(i, float(i), np.zeros((480, 640, 3), np.uint8), np.zeros((480, 640), np.uint16), 0.0002)


def test_sequential_captures_refuse_random_access():
    cap = Sequential(3)
    assert not cap.random_access and [f.index for f in cap] == [0, 1, 2]
    with pytest.raises(CaptureError, match="does not support random access"):
        cap.frame(1)
    with cap as c:
        assert c.describe()["frames"] == 3 and c.describe()["depth_units_per_m"] == pytest.approx(5000)


def test_undistorter_matches_cv2_undistort():
    rig = load_rig("tum-fr1")
    u = Undistorter(rig)
    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), (9, 9), 3)
    ref = cv2.undistort(img, rig.color.K, rig.color.distortion.as_array())
    out = u.color(img)
    inner = (slice(40, -40), slice(40, -40))
    assert np.abs(out[inner].astype(int) - ref[inner].astype(int)).max() <= 2
    depth = np.full((480, 640), 5000, np.uint16)
    d = u.depth(depth)
    assert d.dtype == np.uint16 and set(np.unique(d)) <= {0, 5000}  # nearest neighbour: no new values
    assert u.intrinsics.distortion.is_identity
    fr3 = Undistorter(load_rig("tum-fr3"))
    assert fr3.color(img) is img
    with pytest.raises(CaptureError, match="run `directfusion align`"):
        Undistorter(load_rig("d415-paper"))


def test_undistorter_colour_at_the_stride_grid_is_the_full_colour_subsampled():
    rng = np.random.default_rng(2)
    img = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    for name in ("tum-fr1", "tum-fr3"):  # distorted, and passed through
        u = Undistorter(load_rig(name))
        full = u.color(img)
        for stride, phase in ((2, 0), (2, 1), (3, 2)):
            g = u.color_at_grid(img, stride, phase)
            assert g.shape == (480 // stride, 640 // stride, 3)
            assert np.array_equal(g, full[phase : phase + stride * (480 // stride) : stride,
                                          phase : phase + stride * (640 // stride) : stride])

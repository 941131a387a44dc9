"""A small analytic scene for the surfel tests: a textured box room (six planes) ray-cast exactly.

Images are small (160x120 by default) so that every test stays fast. Depth is exact at pixel
centres (z along the optical axis); colours are a smooth function of the surface point, so the
same point has the same colour from every view; ``distance_to_surface`` is exact.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from directfusion.camera import Intrinsics
from directfusion.frame import Capture, Frame
from directfusion.geometry import make_T, so3_exp
from directfusion.rig import Rig


def small_intrinsics(width: int = 160, height: int = 120, f: float = 140.0) -> Intrinsics:
    return Intrinsics(width, height, f, f, (width - 1) / 2 + 0.3, (height - 1) / 2 - 0.2)


class BoxRoom:
    """The inside of the box ``[lo, hi]`` (metres), walls facing inwards, plus optional extra planes.

    ``extra``: list of ``(n, d)`` planes ``n . x = d`` seen from the side ``n . x < d`` is not used;
    the tests only need the room. Colour of a point: smooth sinusoids of its coordinates.
    """

    def __init__(self, lo=(-2.0, -1.2, -2.5), hi=(2.0, 1.2, 2.5)):
        self.lo = np.asarray(lo, np.float64)
        self.hi = np.asarray(hi, np.float64)

    def colour(self, p: np.ndarray) -> np.ndarray:
        c = np.stack(
            [
                128 + 100 * np.sin(3.1 * p[..., 0] + 1.7 * p[..., 2]),
                128 + 100 * np.sin(2.3 * p[..., 1] + 2.9 * p[..., 0] + 0.5),
                128 + 100 * np.sin(1.9 * p[..., 2] + 3.7 * p[..., 1] + 1.0),
            ],
            axis=-1,
        )
        return np.clip(np.rint(c), 0, 255).astype(np.uint8)

    def render(self, T_world_cam: np.ndarray, intr: Intrinsics):
        """``(depth (H, W) float32 m, colour (H, W, 3) uint8, normals_cam (H, W, 3) float32)``."""
        H, W = intr.shape
        v, u = np.mgrid[0:H, 0:W].astype(np.float64)
        d_cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1)
        R, o = T_world_cam[:3, :3], T_world_cam[:3, 3]
        d = d_cam @ R.T
        best = np.full((H, W), np.inf)
        nrm = np.zeros((H, W, 3))
        for axis in range(3):
            for bound, sign in ((self.lo[axis], 1.0), (self.hi[axis], -1.0)):
                with np.errstate(divide="ignore", invalid="ignore"):
                    t = (bound - o[axis]) / d[..., axis]
                hit = (t > 1e-9) & (t < best)
                best = np.where(hit, t, best)
                n = np.zeros(3)
                n[axis] = sign  # inward normal
                nrm[hit] = n
        p = o + d * best[..., None]
        depth = best.astype(np.float32)  # d_cam has z = 1, so t is the depth
        color = self.colour(p)
        n_cam = (nrm @ R).astype(np.float32)
        return depth, color, n_cam

    def distance_to_surface(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, np.float64)
        return np.min(np.concatenate([np.abs(p - self.lo), np.abs(self.hi - p)], axis=-1), axis=-1)


def yaw_pose(yaw_deg: float, position=(0.0, 0.0, 0.0), pitch_deg: float = 0.0) -> np.ndarray:
    """A camera at ``position`` looking along +z rotated by ``yaw`` about the room's y axis."""
    R = so3_exp(np.array([0.0, math.radians(yaw_deg), 0.0])) @ so3_exp(np.array([math.radians(pitch_deg), 0.0, 0.0]))
    return make_T(R, np.asarray(position, np.float64))


class ArrayCapture(Capture):
    """A registered capture built from lists of (timestamp, depth metres, colour)."""

    kind = "test capture"

    def __init__(self, intr: Intrinsics, items, depth_scale: float = 0.001, name: str = "test"):
        from pathlib import Path

        self.path = Path(name)
        self.rig = Rig({"cam": intr}, depth_camera="cam", color_camera="cam", depth_scale=depth_scale, name=name)
        self.metadata = {"name": name}
        self._items = list(items)
        self._scale = depth_scale

    def __len__(self):
        return len(self._items)

    def timestamps(self):
        return np.array([t for t, _, _ in self._items])

    def frame(self, index: int) -> Frame:
        t, depth, color = self._items[index]
        units = np.clip(np.rint(np.asarray(depth, np.float64) / self._scale), 0, 65535).astype(np.uint16)
        return Frame(index, float(t), color, units, self._scale)


@pytest.fixture
def room() -> BoxRoom:
    return BoxRoom()


@pytest.fixture
def intr() -> Intrinsics:
    return small_intrinsics()


@pytest.fixture
def scene():
    """The helpers of this module (tests cannot import a conftest under importlib mode)."""
    import types

    return types.SimpleNamespace(BoxRoom=BoxRoom, yaw_pose=yaw_pose, ArrayCapture=ArrayCapture,
                                 small_intrinsics=small_intrinsics)

"""Test helper: librealsense's own ``rs.align`` run on frames pushed through ``rs.software_device``.

This is the reference the ``exact`` method is judged against. Frames go through a software device
(with the chosen intrinsics, distortion models, extrinsic and depth units) and a syncer, exactly
as frames played back from a recording would, and ``rs.align(rs.stream.color)`` processes the
frameset. (When ``fixtures/realsense.py`` lands on main with recordings written by
``rs.recorder``, these tests can take their frames from those files as well.)
"""

from __future__ import annotations

import time

import numpy as np

rs = __import__("pyrealsense2")

MODELS = {
    "none": rs.distortion.none,
    "brown_conrady": rs.distortion.brown_conrady,
    "modified_brown_conrady": rs.distortion.modified_brown_conrady,
    "inverse_brown_conrady": rs.distortion.inverse_brown_conrady,
}


def rs_intrinsics(intr) -> "rs.intrinsics":
    """A ``rs.intrinsics`` from a :class:`directfusion.camera.Intrinsics`."""
    i = rs.intrinsics()
    i.width, i.height = intr.width, intr.height
    i.fx, i.fy, i.ppx, i.ppy = intr.fx, intr.fy, intr.cx, intr.cy
    i.model = MODELS[intr.distortion.model]
    i.coeffs = list(intr.distortion.coeffs) if intr.distortion.coeffs else [0.0] * 5
    return i


class SoftwareAlign:
    """A software depth + colour device whose framesets are aligned by ``rs.align``."""

    def __init__(self, depth_intr, color_intr, rotation_colmajor, translation, depth_units: float):
        self.dev = rs.software_device()
        self.ds = self.dev.add_sensor("Depth")
        self.cs = self.dev.add_sensor("Color")
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid = rs.stream.depth, 0, 0
        vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = depth_intr.width, depth_intr.height, 30, 2, rs.format.z16
        vs.intrinsics = rs_intrinsics(depth_intr)
        self.dp = self.ds.add_video_stream(vs)
        self.ds.add_read_only_option(rs.option.depth_units, float(depth_units))
        cv = rs.video_stream()
        cv.type, cv.index, cv.uid = rs.stream.color, 0, 1
        cv.width, cv.height, cv.fps, cv.bpp, cv.fmt = color_intr.width, color_intr.height, 30, 3, rs.format.rgb8
        cv.intrinsics = rs_intrinsics(color_intr)
        self.cp = self.cs.add_video_stream(cv)
        e = rs.extrinsics()
        e.rotation = [float(v) for v in rotation_colmajor]
        e.translation = [float(v) for v in translation]
        self.dp.register_extrinsics_to(self.cp, e)
        self.dev.create_matcher(rs.matchers.default)
        self.sync = rs.syncer()
        self.ds.open(self.dp)
        self.cs.open(self.cp)
        self.ds.start(self.sync)
        self.cs.start(self.sync)
        self.align = rs.align(rs.stream.color)
        self.n = 0
        self.color_shape = (color_intr.height, color_intr.width, 3)

    def extrinsics_as_held(self):
        """``(rotation column-major, translation)`` float32 lists as librealsense reports depth->colour."""
        e = self.dp.get_extrinsics_to(self.cp)
        return list(e.rotation), list(e.translation)

    def frameset(self, depth: np.ndarray, color: np.ndarray | None = None, timeout_s: float = 3.0):
        if color is None:
            color = np.zeros(self.color_shape, np.uint8)
        t_end = time.time() + timeout_s
        while time.time() < t_end:
            n = self.n
            self.n += 1
            for sens, prof, arr, bpp in ((self.ds, self.dp, depth, 2), (self.cs, self.cp, color, 3)):
                f = rs.software_video_frame()
                f.pixels = np.ascontiguousarray(arr)
                f.bpp = bpp
                f.stride = arr.shape[1] * bpp
                f.timestamp = n * 1000.0 / 30
                f.domain = rs.timestamp_domain.hardware_clock
                f.frame_number = n
                f.profile = prof.as_video_stream_profile()
                sens.on_video_frame(f)
            t_wait = time.time() + 0.5
            while time.time() < t_wait:
                ok, fs = self.sync.try_wait_for_frames(100)
                if ok and fs.size() == 2 and fs.get_depth_frame().get_frame_number() == n:
                    return fs
        raise RuntimeError("software device: no synchronised depth+colour frameset")

    def aligned(self, depth: np.ndarray) -> np.ndarray:
        """``rs.align(rs.stream.color)`` of ``depth`` (uint16 on the depth grid)."""
        fs = self.frameset(depth)
        out = self.align.process(fs)
        return np.asanyarray(out.get_depth_frame().get_data()).copy()

    def close(self) -> None:
        for s in (self.ds, self.cs):
            try:
                s.stop()
                s.close()
            except RuntimeError:
                pass

"""A plain image folder: ``color/`` and ``depth/`` images paired by file stem, plus a rig.

This is how many users dump RealSense streams (e.g. with ``rs-save-to-disk`` or their own
scripts). Timestamps come from the stems when they are numbers (seconds, or milliseconds when
larger than 1e11), otherwise frames are spaced at ``fps``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from directfusion.errors import CaptureError, RigError
from directfusion.frame import Capture, Frame
from directfusion.io.images import read_color, read_depth
from directfusion.rig import Rig

__all__ = ["ImageFolderCapture", "is_image_folder"]

_COLOR_EXT = (".png", ".jpg", ".jpeg")


def is_image_folder(path: str | Path) -> bool:
    p = Path(path)
    return (p / "color").is_dir() and (p / "depth").is_dir()


class ImageFolderCapture(Capture):
    kind = "image folder"

    def __init__(self, path: str | Path, rig: Rig | None, fps: float = 30.0):
        self.path = Path(path)
        if rig is None:
            raise RigError("an image folder carries no calibration; pass --rig (a rig file or preset)", self.path)
        self.rig = rig
        colors = {p.stem: p for p in sorted((self.path / "color").iterdir()) if p.suffix.lower() in _COLOR_EXT}
        depths = {p.stem: p for p in sorted((self.path / "depth").iterdir()) if p.suffix.lower() == ".png"}
        stems = sorted(set(colors) & set(depths))
        if not stems:
            raise CaptureError("no colour/depth image pairs with the same file stem in color/ and depth/", self.path)
        missing = sorted(set(colors) ^ set(depths))
        if missing:
            raise CaptureError(f"{len(missing)} image(s) without a partner of the same stem, e.g. {missing[0]!r}", self.path)
        try:
            ts = np.array([float(s) for s in stems])
            if np.all(ts > 1e11):
                ts = ts / 1000.0
            order = np.argsort(ts, kind="stable")
            stems = [stems[i] for i in order]
            ts = ts[order]
            if np.any(np.diff(ts) <= 0):
                raise CaptureError("duplicate timestamps in file stems", self.path)
        except ValueError:
            ts = np.arange(len(stems)) / float(fps)
        self._stems = stems
        self._ts = ts
        self._colors = colors
        self._depths = depths
        self.metadata = {"name": self.path.name}

    def __len__(self) -> int:
        return len(self._stems)

    def timestamps(self) -> np.ndarray:
        return self._ts.copy()

    def frame(self, index: int) -> Frame:
        s = self._stems[index]
        color = read_color(self._colors[s], self.rig.color.shape)
        depth = read_depth(self._depths[s], self.rig.depth.shape)
        return Frame(index, float(self._ts[index]), color, depth, self.rig.depth_scale)

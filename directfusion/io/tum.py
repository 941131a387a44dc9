"""TUM RGB-D benchmark folders (``rgb.txt``, ``depth.txt``, optional associations file).

Frames pair each RGB image with the depth image nearest in time, at most 0.02 s apart, each depth
image used at most once (TUM's ``associate.py``), unless an associations file
(``rgbd_assoc.txt`` / ``associations.txt``: ``rgb_ts rgb_path depth_ts depth_path``) is present.
"""

from __future__ import annotations

import logging
import math
import re
from pathlib import Path

import numpy as np

from directfusion.errors import CaptureError, RigError
from directfusion.frame import Capture, Frame
from directfusion.io.images import read_color, read_depth
from directfusion.io.text import file_problem, read_text
from directfusion.rig import Rig, load_rig

log = logging.getLogger(__name__)

__all__ = ["TumCapture", "is_tum_folder", "read_tum_list", "associate", "ASSOCIATION_FILES", "MAX_DIFF"]

ASSOCIATION_FILES = ("rgbd_assoc.txt", "associations.txt", "associate.txt")
MAX_DIFF = 0.02


def is_tum_folder(path: str | Path) -> bool:
    p = Path(path)
    return (p / "rgb.txt").is_file() and (p / "depth.txt").is_file()


def read_tum_list(path: Path, columns: int = 2) -> list[list[str]]:
    """Rows of a TUM list file (``#`` comments skipped); each row has at least ``columns`` fields."""
    text = read_text(path, CaptureError)
    rows = []
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) < columns:
            raise CaptureError(f"line {lineno}: expected {columns} fields, got {len(parts)}", path)
        for k in range(0, columns, 2):
            try:
                v = float(parts[k])
            except ValueError:
                raise CaptureError(f"line {lineno}: timestamp {parts[k]!r} is not a number", path) from None
            if not math.isfinite(v):
                raise CaptureError(f"line {lineno}: timestamp is not finite", path)
        rows.append(parts)
    return rows


def associate(first: np.ndarray, second: np.ndarray, max_diff: float = MAX_DIFF) -> list[tuple[int, int]]:
    """Pairs ``(i, j)`` matching timestamps ``first[i]`` and ``second[j]`` as TUM's ``associate.py``.

    Candidate pairs closer than ``max_diff`` (strictly, as ``associate.py``) are taken greedily by
    increasing time difference, each element used once; the result is sorted by ``i``.
    """
    first = np.asarray(first, dtype=np.float64)
    second = np.asarray(second, dtype=np.float64)
    cand = []
    order = np.argsort(second)
    s_sorted = second[order]
    for i, t in enumerate(first):
        lo = np.searchsorted(s_sorted, t - max_diff, "left")
        hi = np.searchsorted(s_sorted, t + max_diff, "right")
        for k in range(lo, hi):
            d = abs(s_sorted[k] - t)
            if d < max_diff:
                cand.append((d, i, int(order[k])))
    cand.sort()
    used_i, used_j, pairs = set(), set(), []
    for _, i, j in cand:
        if i not in used_i and j not in used_j:
            used_i.add(i)
            used_j.add(j)
            pairs.append((i, j))
    pairs.sort()
    return pairs


def _guess_preset(folder: Path) -> str | None:
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt"):
        p = folder / name
        if p.is_file():
            head = p.read_text(encoding="utf-8", errors="replace")[:512]
            m = re.search(r"freiburg([123])", head)
            if m:
                return f"tum-fr{m.group(1)}"
    m = re.search(r"freiburg([123])", folder.name)
    return f"tum-fr{m.group(1)}" if m else None


class TumCapture(Capture):
    """A TUM RGB-D folder. ``rig`` defaults to the freiburg preset named in the files' headers."""

    kind = "TUM RGB-D folder"

    def __init__(self, path: str | Path, rig: Rig | None = None, max_diff: float = MAX_DIFF):
        self.path = Path(path)
        if not self.path.is_dir():
            raise CaptureError("folder not found", self.path)
        if rig is None:
            preset = _guess_preset(self.path)
            if preset is None:
                raise RigError("cannot tell which TUM camera recorded this folder; pass --rig tum-fr1|tum-fr2|tum-fr3", self.path)
            log.info("%s: using rig preset %s (from the file headers)", self.path, preset)
            rig = load_rig(preset)
        if not rig.registered:
            raise RigError(f"TUM depth is registered to the colour camera; rig {rig.name or ''} has depth camera "
                           f"{rig.depth_camera!r} and colour camera {rig.color_camera!r}", self.path)
        self.rig = rig
        self.metadata = {"name": self.path.name}
        assoc = next((self.path / a for a in ASSOCIATION_FILES if (self.path / a).is_file()), None)
        if assoc is not None:
            rows = read_tum_list(assoc, columns=4)
            self._rgb = [(float(r[0]), r[1]) for r in rows]
            self._depth = [(float(r[2]), r[3]) for r in rows]
            self.metadata["association"] = assoc.name
            self._index_files = (assoc,)
        else:
            rgb = [(float(r[0]), r[1]) for r in read_tum_list(self.path / "rgb.txt")]
            dep = [(float(r[0]), r[1]) for r in read_tum_list(self.path / "depth.txt")]
            for name, lst in (("rgb.txt", rgb), ("depth.txt", dep)):  # association would drop duplicates silently
                ts = np.array([t for t, _ in lst])
                bad = np.nonzero(np.diff(ts) <= 0)[0]
                if len(bad):
                    raise CaptureError(f"entry {bad[0] + 2}: timestamp {float(ts[bad[0] + 1])!r} is not after the previous one "
                                       "(timestamps must increase)", self.path / name)
            pairs = associate(np.array([t for t, _ in rgb]), np.array([t for t, _ in dep]), max_diff)
            self._rgb = [rgb[i] for i, _ in pairs]
            self._index_files = (self.path / "rgb.txt", self.path / "depth.txt")
            self._depth = [dep[j] for _, j in pairs]
            self.metadata["association"] = f"nearest timestamp, max {max_diff} s"
        if not self._rgb:
            raise CaptureError("no RGB-D frames (empty lists or no RGB/depth pair within 0.02 s)", self.path)
        ts = np.array([t for t, _ in self._rgb])
        bad = np.nonzero(np.diff(ts) <= 0)[0]
        if len(bad):
            raise CaptureError(f"RGB timestamps are not increasing at frame {bad[0] + 1} ({float(ts[bad[0] + 1])!r})", self.path)
        for (_, rp), (_, dp) in zip(self._rgb, self._depth):
            for rel in (rp, dp):
                problem = file_problem(self.path / rel)
                if problem is not None:
                    raise CaptureError(f"file {rel} listed in the index is {problem}", self.path)
        gt = self.path / "groundtruth.txt"
        if gt.is_file():
            self.metadata["groundtruth"] = str(gt)

    def __len__(self) -> int:
        return len(self._rgb)

    def timestamps(self) -> np.ndarray:
        return np.array([t for t, _ in self._rgb], dtype=np.float64)

    def files(self, index: int) -> tuple[Path, Path]:
        """The colour and depth image files of frame ``index`` (for tools that decode them their own way)."""
        return self.path / self._rgb[index][1], self.path / self._depth[index][1]

    def frame_files(self, index: int) -> tuple[Path, ...]:
        return (*self.files(index), *self._index_files)

    def frame(self, index: int) -> Frame:
        (ts, rp), (dts, dp) = self._rgb[index], self._depth[index]
        color = read_color(self.path / rp, self.rig.color.shape)
        depth = read_depth(self.path / dp, self.rig.depth.shape)
        return Frame(index, ts, color, depth, self.rig.depth_scale, dts, {"color_path": rp, "depth_path": dp})

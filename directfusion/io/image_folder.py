"""Plain image folders: ``color/`` and ``depth/`` images paired by file stem.

This is how many users dump RealSense streams (``rs-save-to-disk``, Open3D's RealSense recorder,
their own scripts). Two kinds:

* a plain image folder, which carries no calibration: ``--rig`` is required;
* an Open3D recorder folder (``camera_intrinsic.json`` beside ``color/`` and ``depth/``, as Open3D's
  ``realsense_recorder.py`` writes it): the rig comes from that file, one pinhole camera whose
  depth is already registered to colour, 1 mm per depth unit unless ``depth_scale`` says otherwise.

File stems give the frame times by the rule in CONVENTIONS.md (:func:`stem_times`): a frame
number is not a timestamp, so ``000000``, ``000001`` … are frames at ``fps``; only stems that look
like times since an epoch (seconds, milliseconds, microseconds or nanoseconds, told apart by their
magnitude) or that carry a fractional part (seconds) are read as times.
"""

from __future__ import annotations

import json
import logging
import math
import re
from pathlib import Path

import numpy as np

from directfusion.camera import Intrinsics
from directfusion.errors import CaptureError, RigError
from directfusion.frame import Capture, Frame
from directfusion.io.images import read_color, read_depth
from directfusion.rig import Rig

log = logging.getLogger(__name__)

__all__ = [
    "ImageFolderCapture", "RecorderFolderCapture", "is_image_folder", "is_recorder_folder", "stem_times",
    "recorder_rig", "RECORDER_INTRINSICS", "DEFAULT_FPS", "RECORDER_DEPTH_SCALE",
]

_COLOR_EXT = (".png", ".jpg", ".jpeg")
DEFAULT_FPS = 30.0
#: the file Open3D's RealSense recorder writes beside color/ and depth/
RECORDER_INTRINSICS = "camera_intrinsic.json"
#: metres per depth unit of a recorder folder: the recorder saves the device's raw units (1 mm on D4xx)
RECORDER_DEPTH_SCALE = 0.001

_NUMBER = re.compile(r"^(\d+)(?:\.(\d+))?$")
#: integer stems below this are frame numbers (1e8 s after the epoch is March 1973)
_FRAME_NUMBER_LIMIT = 10**8
#: an epoch time's unit from its magnitude: below 1e11 seconds (year 5138), then ms, us, ns
_UNITS = ((10**11, 1, "s"), (10**14, 10**3, "ms"), (10**17, 10**6, "us"), (10**20, 10**9, "ns"))


def is_image_folder(path: str | Path) -> bool:
    p = Path(path)
    return (p / "color").is_dir() and (p / "depth").is_dir()


def is_recorder_folder(path: str | Path) -> bool:
    return is_image_folder(path) and (Path(path) / RECORDER_INTRINSICS).is_file()


def _check_fps(fps: float, path: Path) -> float:
    try:
        f = float(fps)
    except (TypeError, ValueError):
        raise CaptureError(f"--fps: must be a number of frames per second, got {fps!r}", path) from None
    if not (math.isfinite(f) and 1e-3 <= f <= 1e5):
        raise CaptureError(f"--fps: must be between 0.001 and 100000 frames per second, got {fps!r}", path)
    return f


def stem_times(stems: list[str], fps: float = DEFAULT_FPS, path: str | Path | None = None) -> tuple[list[str], np.ndarray, str]:
    """The stems sorted by time, their times in seconds, and how the times were read.

    * every stem an integer below 1e8 (``000000``, ``42``): frame numbers, frame ``n`` at ``n / fps``
      (a missing number stays a gap);
    * every stem a number with a fractional part below 1e11 (``1305031102.175304``): seconds;
    * every stem a number of 1e8 or more: a time since an epoch whose unit its magnitude tells
      (below 1e11 seconds, below 1e14 milliseconds, below 1e17 microseconds, below 1e20
      nanoseconds), the same unit for all;
    * any other stem (``frame_a``): frames at ``fps`` in natural order (``f2`` before ``f10``).

    Returns ``(stems, times, basis)`` with ``basis`` one of ``frame numbers at F fps``,
    ``timestamps (s|ms|us|ns)``, ``file order at F fps``. Raises :class:`CaptureError` on stems
    that mix frame numbers and timestamps or units, on stems too large for any unit, and on two
    stems with the same time.
    """
    where = Path(path) if path is not None else None
    fps = _check_fps(fps, where or Path("."))
    parsed = [_NUMBER.match(s) for s in stems]
    if not stems or not all(parsed):
        order = sorted(range(len(stems)), key=lambda i: _natural_key(stems[i]))
        return [stems[i] for i in order], np.arange(len(stems)) / fps, f"file order at {fps:g} fps"
    classes: dict[str, list[int]] = {}
    for i, m in enumerate(parsed):
        classes.setdefault(_stem_class(m, stems[i], where), []).append(i)
    if len(classes) > 1:
        example = ", ".join(f"{stems[idx[0]]!r} ({cls})" for cls, idx in sorted(classes.items()))
        raise CaptureError(f"file stems mix frame numbers and timestamps of different units: {example}", where)
    cls = next(iter(classes))
    if cls == "frame number":
        times = np.array([int(m.group(1)) / fps for m in parsed])
        basis = f"frame numbers at {fps:g} fps"
    else:
        div = next(d for _, d, unit in _UNITS if unit == cls)
        times = np.array([_exact_ratio(m, div) for m in parsed])
        basis = f"timestamps ({cls})"
    order = np.argsort(times, kind="stable")
    times = times[order]
    dup = np.flatnonzero(np.diff(times) <= 0)
    if dup.size:
        a, b = stems[order[dup[0]]], stems[order[dup[0] + 1]]
        raise CaptureError(f"duplicate timestamps in file stems ({a!r} and {b!r} are the same time)", where)
    return [stems[i] for i in order], times, basis


def _stem_class(m: re.Match, stem: str, where: Path | None) -> str:
    whole = int(m.group(1))
    if m.group(2) is None and whole < _FRAME_NUMBER_LIMIT:
        return "frame number"
    for limit, _, unit in _UNITS:
        if whole < limit:
            return unit
    raise CaptureError(f"file stem {stem!r} is too large for a timestamp (nanoseconds since the epoch stop at 1e20)", where)


def _exact_ratio(m: re.Match, div: int) -> float:
    """``stem / div`` correctly rounded (a nanosecond stem has more digits than a float64 holds)."""
    frac = m.group(2) or ""
    return (int(m.group(1) + frac)) / (div * 10 ** len(frac))


def _natural_key(s: str) -> list:
    return [(0, int(t), "") if t.isdigit() else (1, 0, t) for t in re.split(r"(\d+)", s) if t]


def recorder_rig(path: str | Path, depth_scale: float = RECORDER_DEPTH_SCALE) -> Rig:
    """The rig of an Open3D recorder folder from its ``camera_intrinsic.json``.

    Open3D stores the 3x3 pinhole matrix column-major (``[fx, 0, 0, 0, fy, 0, cx, cy, 1]``); a
    row-major matrix (``cx`` at index 2) is rejected rather than read transposed. The recorder
    writes no distortion: the colour stream's model is pinhole (a D4xx colour stream reports
    Brown-Conrady with zero coefficients). Depth is registered to colour (``rs.align``), so the
    rig has the one camera ``color`` as both depth and colour camera.
    """
    p = Path(path) / RECORDER_INTRINSICS
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as e:
        raise RigError(f"cannot read: {getattr(e, 'strerror', None) or e}", p) from None
    except (json.JSONDecodeError, RecursionError) as e:
        raise RigError(f"not valid JSON: {str(e).splitlines()[0] if str(e) else type(e).__name__}", p) from None
    if not isinstance(d, dict):
        raise RigError("expected a JSON object with width, height and intrinsic_matrix", p)
    missing = [k for k in ("width", "height", "intrinsic_matrix") if k not in d]
    if missing:
        raise RigError(f"missing {', '.join(missing)} (Open3D's camera_intrinsic.json has width, height, intrinsic_matrix)", p)
    size = []
    for key in ("width", "height"):
        v = d[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or v != int(v) or not 1 <= v <= 100000:
            raise RigError(f"{key}: must be a whole number of pixels from 1 to 100000, got {v!r}", p)
        size.append(int(v))
    m = d["intrinsic_matrix"]
    if not isinstance(m, list) or len(m) != 9 or not all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in m
    ):
        raise RigError("intrinsic_matrix: expected 9 finite numbers (3x3, column-major)", p)
    fx, fy, cx, cy = float(m[0]), float(m[4]), float(m[6]), float(m[7])
    if m[2] or m[5] or m[8] != 1:
        raise RigError("intrinsic_matrix: not Open3D's column-major layout [fx, 0, 0, 0, fy, 0, cx, cy, 1] "
                       "(row-major, with cx at index 2?)", p)
    if m[1] or m[3]:
        raise RigError("intrinsic_matrix: non-zero skew is not supported", p)
    try:
        intr = Intrinsics(size[0], size[1], fx, fy, cx, cy)
    except (ValueError, RigError) as e:
        raise RigError(f"intrinsic_matrix: {e}", p) from None
    try:
        return Rig({"color": intr}, depth_camera="color", color_camera="color", depth_scale=depth_scale,
                   name=f"Open3D recorder ({RECORDER_INTRINSICS})")
    except RigError as e:
        raise RigError(f"--depth-scale: {e.problem}", p) from None


class ImageFolderCapture(Capture):
    """``color/`` + ``depth/`` images paired by stem, with a rig given by the caller.

    ``depth_scale`` (metres per unit), when given, replaces the rig's.
    """

    kind = "image folder"

    def __init__(self, path: str | Path, rig: Rig | None, fps: float | None = None, depth_scale: float | None = None):
        self.path = Path(path)
        if rig is None:
            raise RigError("an image folder carries no calibration; pass --rig (a rig file or preset)", self.path)
        if depth_scale is not None and depth_scale != rig.depth_scale:
            try:
                rig = Rig(rig.cameras, rig.depth_camera, rig.color_camera, depth_scale, rig.T_ref_cam,
                          rig.reference, rig.name, rig.extrinsics_std)
            except RigError as e:
                raise CaptureError(f"--depth-scale: {e.problem}", self.path) from None
        self.rig = rig
        colors = {p.stem: p for p in sorted((self.path / "color").iterdir()) if p.suffix.lower() in _COLOR_EXT}
        depths = {p.stem: p for p in sorted((self.path / "depth").iterdir()) if p.suffix.lower() == ".png"}
        stems = sorted(set(colors) & set(depths))
        if not stems:
            raise CaptureError("no colour/depth image pairs with the same file stem in color/ and depth/", self.path)
        missing = sorted(set(colors) ^ set(depths))
        if missing:
            raise CaptureError(f"{len(missing)} image(s) without a partner of the same stem, e.g. {missing[0]!r}", self.path)
        self._stems, self._ts, self.time_basis = stem_times(stems, DEFAULT_FPS if fps is None else fps, self.path)
        if fps is not None and not self.time_basis.endswith("fps"):
            log.warning("%s: --fps %g ignored: the file stems are %s", self.path, fps, self.time_basis)
        self._colors = colors
        self._depths = depths
        self.metadata = {"name": self.path.name, "timestamps_from": self.time_basis}

    def __len__(self) -> int:
        return len(self._stems)

    def timestamps(self) -> np.ndarray:
        return self._ts.copy()

    def frame_files(self, index: int) -> tuple[Path, ...]:
        s = self._stems[index]  # the timestamps come from the names
        return self._colors[s], self._depths[s]

    def frame(self, index: int) -> Frame:
        s = self._stems[index]
        color = read_color(self._colors[s], self.rig.color.shape)
        depth = read_depth(self._depths[s], self.rig.depth.shape)
        return Frame(index, float(self._ts[index]), color, depth, self.rig.depth_scale)


class RecorderFolderCapture(ImageFolderCapture):
    """An Open3D RealSense recorder folder: an image folder whose rig is ``camera_intrinsic.json``.

    A ``rig`` given by the caller wins over the file (``--rig``), as for every capture.
    """

    kind = "Open3D recorder folder"

    def __init__(self, path: str | Path, rig: Rig | None = None, fps: float | None = None, depth_scale: float | None = None):
        if rig is None:
            rig = recorder_rig(path, RECORDER_DEPTH_SCALE if depth_scale is None else depth_scale)
        super().__init__(path, rig, fps=fps, depth_scale=depth_scale)

"""directfusion's own capture folder: what ``align`` writes and ``reconstruct`` reads.

Layout (CONVENTIONS.md)::

    capture.yaml   schema directfusion.capture/1; written last, so its presence marks completion
    rig.yaml       the rig; its depth_camera names the grid of the depth PNGs
    frames.txt     "index timestamp color_path depth_path [depth_timestamp]" per line
    color/NNNNNN.png, depth/NNNNNN.png
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from directfusion.errors import CaptureError, ImageError, brief
from directfusion.frame import Capture, Frame
from directfusion.io.atomic import atomic_write_text, clean_stale_temporaries, prepare_output_dir
from directfusion.yamlfile import dump_yaml, read_yaml_mapping
from directfusion.io.images import read_color, read_depth, write_color, write_depth
from directfusion.io.text import file_problem, is_file, read_text
from directfusion.rig import Rig

log = logging.getLogger(__name__)

__all__ = ["CAPTURE_SCHEMA", "CaptureFolder", "CaptureWriter", "FrameRecord", "is_capture_folder", "parse_frames_txt", "write_capture"]

CAPTURE_SCHEMA = "directfusion.capture/1"


class FrameRecord(tuple):
    """``(index, timestamp, color_path, depth_path, depth_timestamp)`` of one line of frames.txt."""

    __slots__ = ()

    def __new__(cls, index: int, timestamp: float, color: str, depth: str, depth_timestamp: float | None = None):
        return super().__new__(cls, (index, timestamp, color, depth, depth_timestamp))

    def __getnewargs__(self):  # picklable (process pools): tuple's default passes one argument
        return tuple(self)

    index = property(lambda s: s[0])
    timestamp = property(lambda s: s[1])
    color = property(lambda s: s[2])
    depth = property(lambda s: s[3])
    depth_timestamp = property(lambda s: s[4])


def is_capture_folder(path: str | Path) -> bool:
    return (Path(path) / "capture.yaml").is_file()


def parse_frames_txt(text: str, source: str = "frames.txt") -> list[FrameRecord]:
    """Parse frames.txt; errors name the line. Indices must be 0..N-1 in order, timestamps increase."""
    out: list[FrameRecord] = []
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) not in (4, 5):
            raise CaptureError(f"line {lineno}: expected 'index timestamp color_path depth_path [depth_timestamp]'", source)
        try:
            idx = int(parts[0])
            ts = float(parts[1])
            dts = float(parts[4]) if len(parts) == 5 else None
        except ValueError:
            raise CaptureError(f"line {lineno}: bad index or timestamp in {line[:60]!r}", source) from None
        if not math.isfinite(ts) or (dts is not None and not math.isfinite(dts)):
            raise CaptureError(f"line {lineno}: timestamp is not finite", source)
        if idx != len(out):
            raise CaptureError(f"line {lineno}: frame index {idx}, expected {len(out)} (indices run 0, 1, 2, ...)", source)
        if out and ts <= out[-1].timestamp:
            raise CaptureError(f"line {lineno}: timestamp {brief(ts)} is not after the previous one (timestamps must increase)", source)
        for p in (parts[2], parts[3]):
            if Path(p).is_absolute() or ".." in Path(p).parts:
                raise CaptureError(f"line {lineno}: path {brief(p)} must be relative and inside the folder", source)
        out.append(FrameRecord(idx, ts, parts[2], parts[3], dts))
    return out


class CaptureFolder(Capture):
    """Reader of a directfusion capture folder; ``rig`` overrides the folder's ``rig.yaml``."""

    kind = "directfusion capture folder"

    def __init__(self, path: str | Path, rig: Rig | None = None):
        self.path = Path(path)
        meta_path = self.path / "capture.yaml"
        if not self.path.is_dir():
            raise CaptureError("capture folder not found", self.path)
        if not meta_path.is_file():
            raise CaptureError("not a complete capture folder: capture.yaml is missing (interrupted run? rerun it)", self.path)
        meta = read_yaml_mapping(meta_path, CaptureError, "capture file")
        if meta.get("schema") != CAPTURE_SCHEMA:
            raise CaptureError(f"schema: expected {CAPTURE_SCHEMA!r}, got {brief(meta.get('schema'))}", meta_path)
        extra = meta.get("metadata") or {}
        if not isinstance(extra, dict):
            raise CaptureError(f"metadata: expected a mapping, got {brief(extra)}", meta_path)
        names = {}
        for key, default in (("rig", "rig.yaml"), ("index", "frames.txt")):
            v = meta.get(key, default)
            if not isinstance(v, str) or not v or Path(v).is_absolute() or ".." in Path(v).parts:
                raise CaptureError(f"{key}: expected a file name inside the folder, got {brief(v)}", meta_path)
            names[key] = v
        self.metadata: dict[str, Any] = dict(extra)
        self.metadata["name"] = meta.get("name", self.path.name)
        if "source" in meta:
            self.metadata["source"] = meta["source"]
        rig_file = self.path / names["rig"]
        if rig is None:
            if not is_file(rig_file):
                raise CaptureError(f"rig file {rig_file.name} is missing", self.path)
            rig = Rig.load(rig_file)
        self.rig = rig
        index_file = self.path / names["index"]
        text = read_text(index_file, CaptureError, "frame index is missing")
        self.records = parse_frames_txt(text, str(index_file))
        self._index_file = index_file
        n_meta = meta.get("frames")
        if n_meta is not None and n_meta != len(self.records):
            raise CaptureError(f"frames: capture.yaml says {n_meta}, {index_file.name} lists {len(self.records)}", meta_path)
        for r in self.records:
            for rel in (r.color, r.depth):
                problem = file_problem(self.path / rel)
                if problem is not None:
                    raise CaptureError(f"frame {r.index}: file {rel} named in {index_file.name} is {problem}", self.path)

    def __len__(self) -> int:
        return len(self.records)

    def timestamps(self) -> np.ndarray:
        return np.array([r.timestamp for r in self.records], dtype=np.float64)

    def frame_files(self, index: int) -> tuple[Path, ...]:
        r = self.records[index]
        return self.path / r.color, self.path / r.depth, self._index_file

    def frame(self, index: int) -> Frame:
        r = self.records[index]
        color = read_color(self.path / r.color, self.rig.color.shape)
        depth = read_depth(self.path / r.depth, self.rig.depth.shape)
        return Frame(r.index, r.timestamp, color, depth, self.rig.depth_scale, r.depth_timestamp)


class CaptureWriter:
    """Writes a capture folder frame by frame, atomically, and resumably.

    ``write_frame`` writes ``color/NNNNNN.png`` and ``depth/NNNNNN.png`` atomically. ``finish``
    writes ``rig.yaml``, ``frames.txt`` and last ``capture.yaml``. Re-opening an unfinished folder
    keeps the frames already written: :meth:`has_frame` tells whether a frame is complete and
    readable, so a killed run can continue where it stopped.
    """

    def __init__(self, out_dir: str | Path, rig: Rig, inputs: Iterable[str | Path] = (), name: str | None = None,
                 source: str = "", metadata: Mapping[str, Any] | None = None):
        self.path = prepare_output_dir(out_dir, inputs)
        self.rig = rig
        self.name = name or self.path.name
        self.source = source
        self.metadata = dict(metadata or {})
        (self.path / "color").mkdir(exist_ok=True)
        (self.path / "depth").mkdir(exist_ok=True)
        for sub in ("", "color", "depth"):
            clean_stale_temporaries(self.path / sub)
        # An unfinished state: remove a stale capture.yaml first so the folder never claims to be
        # complete while frames are being (re)written.
        meta = self.path / "capture.yaml"
        if meta.exists():
            meta.unlink()
        # Mark the folder as an unfinished capture folder (finish() replaces this index), so that
        # readers report "incomplete" instead of taking color/ + depth/ for a plain image folder.
        atomic_write_text(self.path / "frames.txt", "# incomplete capture folder: frames are being written; "
                                                    "capture.yaml is written last\n")

    @staticmethod
    def relpaths(index: int) -> tuple[str, str]:
        return f"color/{index:06d}.png", f"depth/{index:06d}.png"

    def has_frame(self, index: int, verify: bool = True) -> bool:
        """True when both images of frame ``index`` exist and decode at the rig's sizes."""
        c, d = (self.path / p for p in self.relpaths(index))
        if not (c.is_file() and d.is_file()):
            return False
        if not verify:
            return True
        try:
            read_color(c, self.rig.color.shape)
            read_depth(d, self.rig.depth.shape)
        except ImageError:
            return False
        return True

    def write_frame(self, frame: Frame) -> None:
        if frame.color.shape[:2] != self.rig.color.shape:
            raise ImageError(f"frame {frame.index}: colour is {frame.color.shape[1]}x{frame.color.shape[0]}, rig says {self.rig.color.width}x{self.rig.color.height}")
        if frame.depth.shape != self.rig.depth.shape:
            raise ImageError(f"frame {frame.index}: depth is {frame.depth.shape[1]}x{frame.depth.shape[0]}, rig says {self.rig.depth.width}x{self.rig.depth.height}")
        c, d = self.relpaths(frame.index)
        write_color(self.path / c, frame.color)
        write_depth(self.path / d, frame.depth)

    def finish(self, records: Iterable[tuple[int, float] | tuple[int, float, float | None]]) -> Path:
        """Write the index and metadata for frames ``(index, timestamp[, depth_timestamp[, file_index]])``.

        ``file_index`` (default: ``index``) names the images written by :meth:`write_frame` for a
        frame whose ``Frame.index`` was ``file_index``: a writer that skips bad input frames keeps
        the input numbering in its file names while frames.txt indices run 0..N-1.
        """
        lines = ["# index timestamp color_path depth_path [depth_timestamp]"]
        n = 0
        for rec in records:
            idx, ts = int(rec[0]), float(rec[1])
            dts = rec[2] if len(rec) > 2 else None
            fidx = int(rec[3]) if len(rec) > 3 and rec[3] is not None else idx
            if idx != n:
                raise CaptureError(f"frame indices must run 0..N-1, got {idx} at position {n}")
            c, d = self.relpaths(fidx)
            if not self.has_frame(fidx, verify=False):
                raise CaptureError(f"frame {fidx} was not written", self.path)
            line = f"{idx} {ts:.6f} {c} {d}"
            if dts is not None:
                line += f" {float(dts):.6f}"
            lines.append(line)
            n += 1
        if n == 0:
            raise CaptureError("no frames to write", self.path)
        atomic_write_text(self.path / "rig.yaml", self.rig.to_yaml())
        atomic_write_text(self.path / "frames.txt", "\n".join(lines) + "\n")
        meta = {
            "schema": CAPTURE_SCHEMA,
            "name": self.name,
            "frames": n,
            "rig": "rig.yaml",
            "index": "frames.txt",
            "source": self.source,
            "metadata": self.metadata,
        }
        atomic_write_text(self.path / "capture.yaml", dump_yaml(meta))
        return self.path


def write_capture(out_dir: str | Path, rig: Rig, frames: Iterable[Frame], **kw) -> Path:
    """Write a whole capture folder from frames (indices must run 0..N-1)."""
    w = CaptureWriter(out_dir, rig, **kw)
    recs = []
    for f in frames:
        w.write_frame(f)
        recs.append((f.index, f.timestamp, f.depth_timestamp))
    return w.finish(recs)


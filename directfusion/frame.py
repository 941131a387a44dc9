"""Frames and captures: the in-memory form of an RGB-D sequence.

A :class:`Capture` is a lazy sequence of :class:`Frame` objects plus the :class:`~directfusion.rig.Rig`
that describes its cameras. Readers (``directfusion.io``) decode one frame at a time, so memory does
not grow with the length of a sequence.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from directfusion.errors import CaptureError
from directfusion.rig import Rig

__all__ = ["Frame", "Capture"]


@dataclass
class Frame:
    """One RGB-D frame.

    Attributes:
        index: position in its capture, from 0.
        timestamp: seconds; the colour image's time (the key of trajectories).
        color: ``(H, W, 3)`` uint8 RGB on the rig's colour camera grid.
        depth: ``(H', W')`` uint16 raw depth units on the rig's depth camera grid; 0 = no data.
        depth_scale: metres per depth unit.
        depth_timestamp: seconds, when it differs from ``timestamp`` (TUM, RealSense).
    """

    index: int
    timestamp: float
    color: np.ndarray
    depth: np.ndarray
    depth_scale: float
    depth_timestamp: float | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def depth_m(self) -> np.ndarray:
        """Depth in metres, ``(H', W')`` float32, 0 where there is no measurement."""
        return self.depth.astype(np.float32) * np.float32(self.depth_scale)

    def gray(self) -> np.ndarray:
        """Intensity ``(H, W)`` float32 in [0, 1] (ITU-R BT.601 luma, as OpenCV's RGB2GRAY)."""
        c = self.color.astype(np.float32)
        return (c[..., 0] * 0.299 + c[..., 1] * 0.587 + c[..., 2] * 0.114) * np.float32(1 / 255.0)


class Capture(abc.ABC):
    """A sequence of RGB-D frames and the rig that recorded them.

    Subclasses implement :meth:`__len__`, :meth:`timestamps` and :meth:`frame` (random access) or
    override :meth:`__iter__` (sequential readers such as RealSense playback).
    """

    #: where the capture was read from
    path: Path
    #: the cameras; ``rig.depth_camera`` is the grid of ``Frame.depth``
    rig: Rig
    #: free-form description (source, device, ...)
    metadata: dict[str, Any]

    kind: str = "capture"

    @abc.abstractmethod
    def __len__(self) -> int: ...

    @abc.abstractmethod
    def timestamps(self) -> np.ndarray:
        """``(N,)`` float64 seconds, the frame timestamps, without decoding any image."""

    def frame(self, index: int) -> Frame:
        """Decode frame ``index``. Raises :class:`CaptureError` where the reader is sequential-only."""
        raise CaptureError(f"{self.kind} does not support random access; iterate over it", self.path)

    def frame_files(self, index: int) -> tuple[Path, ...] | None:
        """The files frame ``index`` is made from (its images and the index giving its timestamps),
        without reading them; None when the reader cannot say (a recording, a synthetic capture).
        A resume compares their size, mtime and inode to skip decoding frames that did not change
        (``align``, :func:`directfusion.align.batch.file_facts`)."""
        return None

    @property
    def random_access(self) -> bool:
        return type(self).frame is not Capture.frame

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.frame(i)

    def close(self) -> None:
        """Release resources (files, playback devices)."""

    def __enter__(self) -> "Capture":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def describe(self) -> dict[str, Any]:
        """What ``directfusion info`` prints: kind, frames, sizes, depth scale, streams."""
        rig = self.rig
        return {
            "kind": self.kind,
            "path": str(self.path),
            "frames": len(self),
            "color": f"{rig.color.width}x{rig.color.height}",
            "depth": f"{rig.depth.width}x{rig.depth.height}",
            "depth_scale_m_per_unit": rig.depth_scale,
            "depth_units_per_m": 1.0 / rig.depth_scale,
            "registered": rig.registered,
            **{k: v for k, v in self.metadata.items() if isinstance(v, (str, int, float, bool))},
        }

"""What a calibration left out and what it warns about, collected by every stage.

Detection, the per-camera solves, the pairing of views and the joint solve each leave out images
or views for a reason; the report lists them all. One :class:`Findings` is handed to every stage
of a run (:class:`~directfusion.calib.pipeline.Calibrator`) so that the stages share no other state.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger(__name__)

__all__ = ["Rejection", "Findings"]


@dataclass
class Rejection:
    """An image or view left out, and why (``stage``: detection, size, camera, pair or joint)."""

    camera: str
    key: str
    reason: str
    stage: str
    path: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"camera": self.camera, "key": self.key, "stage": self.stage, "reason": self.reason, "path": self.path}


@dataclass
class Findings:
    """The rejections and warnings of one calibration run, in the order they were made."""

    rejections: list[Rejection] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def reject(self, camera: str, key: str, reason: str, stage: str, path: str | None = None) -> None:
        self.rejections.append(Rejection(camera, key, reason, stage, path))

    def warn(self, message: str) -> None:
        log.warning("%s", message)
        self.warnings.append(message)

"""Domain exceptions.

Every error a user can cause by what they feed a command is a :class:`DirectFusionError`. Its
message is one line that names the file (or field) and the problem, and where possible says what
to do about it. The CLI prints it as ``error: <message>`` and exits with code 1.
"""

from __future__ import annotations

import math

import reprlib
from pathlib import Path
from typing import Any

MAX_MESSAGE = 1000  # characters of a message; longer ones keep their start and end

_BRIEF = reprlib.Repr()
_BRIEF.maxstring = _BRIEF.maxother = 60
_BRIEF.maxlist = _BRIEF.maxtuple = _BRIEF.maxdict = _BRIEF.maxset = 6
_BRIEF.maxlevel = 3


def brief(value: Any) -> str:
    """``repr(value)`` shortened for a message: a few items, a few levels, strings cut at 60 characters.

    A value read from a file can be huge (a list of a million numbers, a YAML alias expanded
    many times over); a message quotes enough of it to recognise, never all of it.
    """
    return _BRIEF.repr(value)


def positive_number(value: Any, error: type, not_number: str, not_positive: str) -> float:
    """``float(value)`` when it is a finite number above 0; else ``error(f"{not_number}, got …")``
    (not a number) or ``error(f"{not_positive}, got …")`` (0, negative, inf, nan)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise error(f"{not_number}, got {brief(value)}") from None
    if not math.isfinite(v) or v <= 0:
        raise error(f"{not_positive}, got {brief(value)}")
    return v


class DirectFusionError(Exception):
    """Base class of all errors caused by input, configuration or environment."""

    def __init__(self, message: str, path: str | Path | None = None):
        self.path = Path(path) if path is not None else None
        self.problem = message
        text = " ".join((f"{path}: {message}" if path is not None else message).split())  # always one line
        if len(text) > MAX_MESSAGE:
            text = f"{text[:MAX_MESSAGE * 2 // 3]} ... {text[-MAX_MESSAGE // 3:]}"
        super().__init__(text)

    def about(self, path: str | Path) -> "DirectFusionError":
        """This error, naming ``path`` when it names no file yet (a stage's error about the command's input)."""
        if self.path is not None:
            return self
        new = type(self).__new__(type(self))
        DirectFusionError.__init__(new, self.problem, path)
        return new


class InputError(DirectFusionError):
    """A file or folder is missing, unreadable, truncated or of the wrong kind."""


class ImageError(InputError):
    """An image is unreadable, truncated, or of the wrong size, dtype or channel count."""


class RigError(DirectFusionError):
    """A rig file or preset is malformed, inconsistent or unknown."""


class CaptureError(InputError):
    """A capture (TUM folder, capture folder, RealSense recording) is malformed or incomplete."""


class TrajectoryError(InputError):
    """A trajectory file is malformed (bad numbers, non-monotonic timestamps, bad quaternions)."""


class CalibrationError(DirectFusionError):
    """Calibration cannot be done with the data given (no boards, too few views, ...)."""


class TrackingError(DirectFusionError):
    """Tracking cannot start or continue (e.g. no frame with valid depth)."""


class OutputError(DirectFusionError):
    """An output path is unusable: inside the input, a file where a folder is needed, not writable."""


class DependencyError(DirectFusionError):
    """An optional dependency or external tool needed for the requested feature is missing."""


class ClusterError(DirectFusionError):
    """A Dask scheduler cannot be reached, has no workers, or its workers cannot see a path."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C during a run, with one line saying what was kept and how to resume.

    A ``KeyboardInterrupt`` (not a :class:`DirectFusionError`): the user stopped the run, the input
    is not at fault. The CLI prints ``interrupted: <message>`` and exits with 130.
    """

    def __init__(self, message: str):
        super().__init__(" ".join(message.split()))

"""TUM trajectory files: ``timestamp tx ty tz qx qy qz qw`` per line, ``T_world_cam``.

:class:`Trajectory` holds timestamps ``(N,)`` and poses ``(N, 4, 4)`` float64. Reading validates
every line and names the line in its error; writing is atomic and uses full float precision.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from directfusion.errors import TrajectoryError
from directfusion.geometry import R_to_quat, make_T, quat_to_R
from directfusion.io.atomic import atomic_write_text
from directfusion.io.text import read_text

__all__ = ["Trajectory", "read_tum", "write_tum", "parse_tum"]

QUAT_NORM_TOL = 1e-3


@dataclass
class Trajectory:
    """Timestamped camera poses ``T_world_cam``."""

    timestamps: np.ndarray  # (N,) float64 seconds, strictly increasing
    poses: np.ndarray  # (N, 4, 4) float64

    def __post_init__(self):
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        self.poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 4, 4)
        if len(self.timestamps) != len(self.poses):
            raise TrajectoryError(f"{len(self.timestamps)} timestamps but {len(self.poses)} poses")

    def __len__(self) -> int:
        return len(self.timestamps)

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]

    @classmethod
    def from_poses(cls, timestamps: Iterable[float], poses: Iterable[np.ndarray]) -> "Trajectory":
        ts = np.asarray(list(timestamps), dtype=np.float64)
        P = np.asarray(list(poses), dtype=np.float64).reshape(-1, 4, 4)
        return cls(ts, P)

    def lookup(self, timestamp: float, max_diff: float = 0.02) -> np.ndarray | None:
        """The pose whose timestamp is nearest ``timestamp`` within ``max_diff`` seconds, else None."""
        if not len(self):
            return None
        i = int(np.searchsorted(self.timestamps, timestamp))
        best = None
        for j in (i - 1, i):
            if 0 <= j < len(self) and (best is None or abs(self.timestamps[j] - timestamp) < abs(self.timestamps[best] - timestamp)):
                best = j
        if best is None or abs(self.timestamps[best] - timestamp) > max_diff:
            return None
        return self.poses[best]


def parse_tum(text: str, source: str = "trajectory") -> Trajectory:
    """Parse TUM trajectory text; raises :class:`TrajectoryError` naming ``source`` and the line.

    Lines are split in one pass and checked as arrays (finite values, unit quaternions, increasing
    timestamps), so long trajectories cost a split and a float per value, not numpy calls per line;
    the error names the first bad line, as a line-by-line check would.
    """
    rows: list[list[float]] = []
    linenos: list[int] = []
    stamps: list[str] = []  # the timestamps as written, for messages
    syntax: TrajectoryError | None = None  # the first line that is not 8 numbers
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 8:
            syntax = TrajectoryError(f"line {lineno}: expected 8 values 'timestamp tx ty tz qx qy qz qw', got {len(parts)}", source)
            break
        try:
            rows.append([float(p) for p in parts])
        except ValueError:
            syntax = TrajectoryError(f"line {lineno}: not a number in {line[:60]!r}", source)
            break
        linenos.append(lineno)
        stamps.append(parts[0])
    vals = np.array(rows, dtype=np.float64).reshape(-1, 8)
    finite = np.isfinite(vals).all(axis=1)
    with np.errstate(over="ignore", invalid="ignore"):  # huge or non-finite values: rejected below
        norms = np.linalg.norm(vals[:, 4:], axis=1)
    unit = finite & (np.abs(norms - 1.0) <= QUAT_NORM_TOL)
    increasing = np.ones(len(vals), dtype=bool)
    increasing[1:] = vals[1:, 0] > vals[:-1, 0]
    bad = np.flatnonzero(~(finite & unit & increasing))
    if len(bad):  # the first bad line, with the first problem of that line
        k = int(bad[0])
        if not finite[k]:
            problem = "NaN or infinite value"
        elif not unit[k]:
            problem = f"quaternion norm {float(norms[k]):.6g} is not 1 (not a rotation)"
        else:
            problem = (f"timestamp {stamps[k]} is not after the previous one {float(vals[k - 1, 0])!r} "
                       "(timestamps must increase)")
        raise TrajectoryError(f"line {linenos[k]}: {problem}", source)
    if syntax is not None:
        raise syntax
    return Trajectory(vals[:, 0], make_T(quat_to_R(vals[:, 4:] / norms[:, None]), vals[:, 1:4]))


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM trajectory file (see :func:`parse_tum`)."""
    p = Path(path)
    text = read_text(p, TrajectoryError, "trajectory file not found", "cannot read trajectory file")
    traj = parse_tum(text, str(p))
    if not len(traj):
        raise TrajectoryError("trajectory file holds no poses", p)
    return traj


def format_tum(traj: Trajectory, header: str | None = None) -> str:
    lines = []
    if header:
        lines += [f"# {h}" for h in header.splitlines()]
    q = R_to_quat(traj.poses[:, :3, :3]) if len(traj) else np.zeros((0, 4))
    t = traj.poses[:, :3, 3]
    for i in range(len(traj)):
        lines.append(
            f"{traj.timestamps[i]:.6f} "
            + " ".join(f"{v:.9f}" for v in t[i])
            + " "
            + " ".join(f"{v:.9f}" for v in q[i])
        )
    return "\n".join(lines) + "\n"


def write_tum(path: str | Path, traj: Trajectory, header: str | None = None) -> None:
    """Atomically write a TUM trajectory file (``header`` lines become ``#`` comments)."""
    atomic_write_text(path, format_tum(traj, header))

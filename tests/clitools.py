"""Shared by the CLI tests: a failed command failed cleanly, wrote nothing, changed nothing; small captures."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Iterable


def checksums(*paths: str | Path) -> dict[str, str]:
    """SHA-256 of every file under ``paths`` (files or folders), keyed by path."""
    out: dict[str, str] = {}
    for p in map(Path, paths):
        files = [p] if p.is_file() else sorted(q for q in p.rglob("*") if q.is_file()) if p.is_dir() else []
        for f in files:
            out[str(f)] = hashlib.sha256(f.read_bytes()).hexdigest()
    return out


def align_sources_identity(data: bytes) -> bytes:
    """What two identical ``align`` runs share of an ``.align-sources`` file: each line's index,
    content hash and timestamps, not the file-system facts (inode, size, times of the files) it
    records so that a resume need not decode (CONVENTIONS.md, Reproducibility)."""
    rows = [ln.split() for ln in data.decode().splitlines()]  # index content inputs t t_depth outputs
    return "\n".join(" ".join(r[:2] + r[3:5]) for r in rows).encode()


def loop_start(form: str, n: int):
    """The first ``n`` frames of the synthetic room's 300-frame loop (a realistic 30 fps motion), as a
    :class:`~directfusion.fixtures.SyntheticCapture` of ``form`` (``registered`` or ``d415``)."""
    from directfusion.fixtures import SyntheticCapture
    from directfusion.io.trajectory import Trajectory

    gt = SyntheticCapture(seed=0, form=form, frames=300).groundtruth
    return SyntheticCapture(seed=0, form=form, trajectory=Trajectory(gt.timestamps[:n], gt.poses[:n]))


def listing(folder: str | Path) -> list[str]:
    """Every path under ``folder``, relative, sorted (to see that nothing was written)."""
    folder = Path(folder)
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*")) if folder.exists() else []


def assert_clean_error(result, *needles: str, code: int = 1) -> str:
    """The command failed with ``code`` and one line ``error: ...`` (containing ``needles``) on stderr."""
    assert result.code == code, (result.code, result.stdout, result.stderr)
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, result.stderr
    line = lines[0]
    assert line.startswith("error: "), line
    assert "Traceback" not in result.stderr and "Traceback" not in result.stdout
    assert "internal error" not in line, line
    for n in needles:
        assert n in line, (n, line)
    return line


def assert_unwritten(paths: Iterable[str | Path]) -> None:
    for p in paths:
        assert not Path(p).exists(), f"{p} was written"

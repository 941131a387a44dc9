"""Shared by the CLI tests: a failed command failed cleanly, wrote nothing, changed nothing; small captures;
what a Rerun recording holds."""

from __future__ import annotations

import hashlib
import subprocess
import sys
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


def rrd(*args: str | Path) -> subprocess.CompletedProcess:
    """Rerun's command line (``rerun rrd ...``) from this environment."""
    return subprocess.run([sys.executable, "-m", "rerun", "rrd", *map(str, args)], capture_output=True, text=True,
                          timeout=120)


def contents(path: Path) -> dict[str, set[str]]:
    """Entity path -> archetypes logged to it, from ``rerun rrd print``; ``rrd verify`` must pass first."""
    v = rrd("verify", path)
    assert v.returncode == 0, v.stdout + v.stderr
    p = rrd("print", path)
    assert p.returncode == 0, p.stderr
    out: dict[str, set[str]] = {}
    for line in p.stdout.splitlines():  # "Chunk(...) with 1 rows (2 KiB) - /world/map - data columns: [Points3D:colors ...]"
        if " - data columns: [" not in line:
            continue
        head, cols = line.split(" - data columns: [", 1)
        entity = head.rsplit(" - ", 1)[1]
        out.setdefault(entity, set()).update(c.split(":")[0] for c in cols.rstrip("]").split())
    return out


def rows(path: Path) -> dict[str, list[dict[str, str]]]:
    """Entity path -> its rows (column -> cell text), from ``rerun rrd print -vvv``."""
    out: dict[str, list[dict[str, str]]] = {}
    entity, header = None, None
    for line in rrd("print", "-vvv", path).stdout.splitlines():
        if line.startswith("Chunk("):
            entity, header = line.split(" - ")[1].strip(), None
            out.setdefault(entity, [])
            continue
        cells = [c.strip(" │") for c in line.split("┆")]
        if len(cells) < 2 or entity is None:
            continue
        if cells[0] == "RowId":
            header = cells
        elif header is not None and cells[0].startswith("row_"):
            out[entity].append(dict(zip(header, cells)))
    return out

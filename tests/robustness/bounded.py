"""Hostile inputs: run the real CLI in a subprocess and measure what it cost (issue 18, items 4, 5, 8, 10).

:func:`run_bounded` runs ``directfusion ARGS`` with stdout/stderr in files, waits with ``wait4`` so
that the child's own CPU time and peak resident set size are known, and kills it after a wall-clock
timeout. CPU time rather than wall time is the bound a test checks: the machine is shared and the
wall time of a 3-second command can be 15 seconds under load, its CPU time cannot.

``drop_dac=True`` runs the command without the capabilities that let root read any file
(``CAP_DAC_OVERRIDE``, ``CAP_DAC_READ_SEARCH``), so that a mode-000 file is unreadable even when the
tests run as root (as in CI's container).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from robustness.harness import _child_env, subprocess_argv

__all__ = ["Bounded", "run_bounded", "can_drop_dac", "tree_digest", "assert_clean_error",
           "CPU_LIMIT_S", "RSS_LIMIT_MIB"]

CPU_LIMIT_S = 15.0
RSS_LIMIT_MIB = 1024.0

# The command runs as the child of this small reaper, not of pytest: Linux carries a process's peak
# RSS across fork and exec (``ru_maxrss`` of a child forked from a 1.2 GB pytest reads 1.2 GB even
# for ``python -c pass``), so the command must be forked from a process that is small already. The
# reaper reports the command's own rusage in a file and exits as the command did.
_REAPER = """
import os, signal, sys
pid = os.fork()
if pid == 0:
    os.execvp(sys.argv[2], sys.argv[2:])
_, status, ru = os.wait4(pid, 0)
with open(sys.argv[1], "w") as f:
    f.write(f"{ru.ru_utime + ru.ru_stime} {ru.ru_maxrss}")
if os.WIFSIGNALED(status):
    signal.signal(os.WTERMSIG(status), signal.SIG_DFL)
    os.kill(os.getpid(), os.WTERMSIG(status))
sys.exit(os.waitstatus_to_exitcode(status))
"""


@dataclass
class Bounded:
    code: int | None  # None: killed at the timeout
    stdout: str
    stderr: str
    cpu_s: float
    wall_s: float
    peak_rss_mib: float

    @property
    def error_lines(self) -> list[str]:
        return [ln for ln in self.stderr.splitlines() if ln.strip()]


def can_drop_dac() -> bool:
    """Whether ``setpriv`` can drop root's file-access override here (or we are not root anyway)."""
    if os.geteuid() != 0:
        return True
    return shutil.which("setpriv") is not None


def run_bounded(argv: Sequence[str | os.PathLike], cwd: Path, timeout: float = 180.0, drop_dac: bool = False) -> Bounded:
    """Run ``directfusion argv`` in ``cwd``; CPU time and peak RSS of the command's process."""
    cwd = Path(cwd)
    cwd.mkdir(parents=True, exist_ok=True)
    cmd = list(subprocess_argv()) + [str(a) for a in argv]
    if drop_dac and os.geteuid() == 0:
        cmd = ["setpriv", "--bounding-set=-dac_override,-dac_read_search"] + cmd
    out_p, err_p, ru_p = cwd / ".bounded.stdout", cwd / ".bounded.stderr", cwd / ".bounded.rusage"
    cmd = [sys.executable, "-c", _REAPER, str(ru_p)] + cmd
    t0 = time.perf_counter()
    with open(out_p, "wb") as fo, open(err_p, "wb") as fe:
        proc = subprocess.Popen(cmd, cwd=cwd, env=_child_env(), stdout=fo, stderr=fe, start_new_session=True)
    code: int | None = None
    while True:
        pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            code = os.waitstatus_to_exitcode(status)
            break
        if time.perf_counter() - t0 > timeout:
            os.killpg(proc.pid, signal.SIGKILL)
            pid, status, ru = os.wait4(proc.pid, 0)
            break
        time.sleep(0.05)
    proc.returncode = code if code is not None else -9  # reaped by wait4; keep Popen from waiting again
    wall = time.perf_counter() - t0
    cpu, rss_kib = ru.ru_utime + ru.ru_stime, ru.ru_maxrss  # killed at the timeout: the reaper's (an upper bound)
    if ru_p.exists():
        cpu_s, rss_s = ru_p.read_text().split()
        cpu, rss_kib = float(cpu_s), int(rss_s)
        ru_p.unlink()
    res = Bounded(code, out_p.read_text(errors="replace"), err_p.read_text(errors="replace"), cpu, wall,
                  rss_kib / 1024.0)
    out_p.unlink()
    err_p.unlink()
    return res


def tree_digest(*paths: Path) -> dict[str, str]:
    """sha256 of every file (and the mode of every entry) under ``paths``: inputs must not change."""
    out: dict[str, str] = {}
    for root in map(Path, paths):
        entries = [root] + (sorted(root.rglob("*")) if root.is_dir() else [])
        for p in entries:
            st = p.lstat()
            key = str(p)
            if p.is_file() and not p.is_symlink():
                try:
                    out[key] = f"{st.st_mode:o} " + hashlib.sha256(p.read_bytes()).hexdigest()
                except PermissionError:
                    out[key] = f"{st.st_mode:o} unreadable {st.st_size}"
            else:
                out[key] = f"{st.st_mode:o}"
    return out


def assert_clean_error(res, *needles: str, code: int = 1) -> str:
    """Exit ``code`` with exactly one line ``error: ...`` holding every needle, within the bounds.

    ``res`` is a :class:`Bounded` (CPU time and memory are checked too) or an in-process CLI result.
    """
    if isinstance(res, Bounded):
        assert res.code is not None, f"killed after {res.wall_s:.0f} s (hung): {res.stderr[-500:]}"
        assert res.cpu_s < CPU_LIMIT_S, f"{res.cpu_s:.1f} s of CPU"
        assert res.peak_rss_mib < RSS_LIMIT_MIB, f"peak RSS {res.peak_rss_mib:.0f} MiB"
    assert res.code == code, (res.code, res.stdout[-2000:], res.stderr[-2000:])
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    line = lines[0]
    assert line.startswith("error: "), line
    assert "internal error" not in line and "Traceback" not in res.stderr, line
    assert len(line) < 1200, f"a {len(line)}-character error line"
    for n in needles:
        assert n in line, (n, line)
    return line

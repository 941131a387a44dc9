"""Memory of a long run: sample the resident set size of a command (and its children) over time.

:func:`profile_rss` runs a command in a subprocess and samples RSS with psutil every ``interval``
seconds; :meth:`MemoryProfile.growth_mib` is the growth from the end of the warm-up to the end of
the run (medians of short windows, so one transient peak does not count). A run has bounded memory
when that growth stays small while the work done keeps growing (frames read, fused, tracked).
"""

from __future__ import annotations

import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import psutil

from robustness.harness import _child_env, subprocess_argv

__all__ = ["MemoryProfile", "profile_rss"]


@dataclass
class MemoryProfile:
    seconds: np.ndarray  # (N,) since start
    rss_mib: np.ndarray  # (N,) resident set size of the process tree
    returncode: int
    stderr: str

    def window(self, start: float, end: float) -> float:
        """Median RSS (MiB) over the fraction ``[start, end)`` of the run."""
        n = len(self.rss_mib)
        a, b = int(start * n), max(int(start * n) + 1, int(end * n))
        return float(np.median(self.rss_mib[a:b]))

    def growth_mib(self, warmup: float = 0.3) -> float:
        """RSS at the end (last 10 %) minus RSS right after the warm-up fraction."""
        return self.window(0.9, 1.0) - self.window(warmup, warmup + 0.1)

    @property
    def peak_mib(self) -> float:
        return float(self.rss_mib.max()) if len(self.rss_mib) else 0.0


def _tree_rss(p: psutil.Process) -> int:
    total = 0
    for q in [p] + p.children(recursive=True):
        try:
            total += q.memory_info().rss
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            pass
    return total


def profile_rss(argv: Sequence[str], cwd: Path, base: Sequence[str] | None = None, interval: float = 0.1,
                timeout: float = 1800.0) -> MemoryProfile:
    """Run ``base + argv`` (default: the directfusion entry point) and sample its RSS."""
    cmd = list(base if base is not None else subprocess_argv()) + [str(a) for a in argv]
    err = Path(cwd) / "memory.stderr"
    with open(err, "wb") as f:
        proc = subprocess.Popen(cmd, cwd=cwd, env=_child_env(), stdout=subprocess.DEVNULL, stderr=f)
    ps = psutil.Process(proc.pid)
    t0 = time.perf_counter()
    ts, rss = [], []
    while proc.poll() is None:
        try:
            r = _tree_rss(ps)
        except psutil.NoSuchProcess:
            break
        ts.append(time.perf_counter() - t0)
        rss.append(r / 2**20)
        if ts[-1] > timeout:
            proc.kill()
            break
        time.sleep(interval)
    proc.wait()
    return MemoryProfile(np.array(ts), np.array(rss), proc.returncode, err.read_text(errors="replace"))

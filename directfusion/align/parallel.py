"""Splitting one frame's element-wise work over a few threads.

numpy releases the GIL inside its loops, so the element-wise stages of registration (corner
projection, z-buffer indices) run in parallel when the pixel range is split into contiguous
parts, one per thread, with a single join per stage. Unlike per-operation parallelism (OpenMP in
torch), a busy core only slows its own part: there is no barrier after every operation.

``threads`` is the number of parts; 1 runs inline.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

__all__ = ["default_threads", "run_ranges"]

_pool: ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()
_MAX = 4


def default_threads() -> int:
    """Cores available to this process, at most 2 (the registration is memory-bound)."""
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - non-Linux
        n = os.cpu_count() or 1
    return max(1, min(2, n))


def _executor() -> ThreadPoolExecutor:
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max_workers=_MAX, thread_name_prefix="directfusion-align")
        return _pool


def run_ranges(n: int, threads: int, fn: Callable[[int, int], None], align: int = 64) -> None:
    """Call ``fn(lo, hi)`` over ``threads`` contiguous parts of ``range(n)`` (parts aligned to ``align``)."""
    threads = max(1, min(int(threads), _MAX))
    if threads == 1 or n < 4096:
        fn(0, n)
        return
    step = -(-n // threads)
    step = -(-step // align) * align
    bounds = [(lo, min(lo + step, n)) for lo in range(0, n, step)]
    futs = [_executor().submit(fn, lo, hi) for lo, hi in bounds[1:]]
    fn(*bounds[0])
    for f in futs:
        f.result()

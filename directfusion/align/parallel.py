"""Splitting one frame's element-wise work over a few threads.

numpy releases the GIL inside its loops, so the element-wise stages of registration (corner
projection, z-buffer indices) run in parallel when the pixel range is split into contiguous
parts, one per thread, with a single join per stage. Unlike per-operation parallelism (OpenMP in
torch), a busy core only slows its own part: there is no barrier after every operation.

``threads`` is the number of parts; 1 runs inline.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Callable, Iterator, TypeVar

import torch

T = TypeVar("T")

__all__ = ["default_threads", "run_ranges", "run_parts", "one_torch_thread"]

_pool: ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()
_MAX = 4


def default_threads() -> int:
    """Threads that split one frame by default: 1.

    At 640x480 a frame's parts are too small for a second thread to pay for the wait on it (on
    2 cores one thread is faster: ``bench/align.py``, bench/RESULTS.md), and batch runs already
    use a process per core. Pass ``threads=2`` to split a frame anyway (large frames, an
    otherwise idle machine).
    """
    return 1


@contextmanager
def one_torch_thread() -> Iterator[None]:
    """Run torch operations on one thread inside the block (restored after).

    Registration splits a frame itself (:func:`run_ranges`); torch's own per-operation
    parallelism on top of that stalls badly when the cores are shared.
    """
    n = torch.get_num_threads()
    if n != 1:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        if n != 1:
            torch.set_num_threads(n)


def _executor() -> ThreadPoolExecutor:
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max_workers=_MAX, thread_name_prefix="directfusion-align")
        return _pool


def run_ranges(n: int, threads: int, fn: Callable[[int, int], T], align: int = 64, min_n: int = 4096) -> list[T]:
    """Call ``fn(lo, hi)`` over ``threads`` contiguous parts of ``range(n)`` (parts aligned to ``align``);
    the results in order. Fewer than ``min_n`` items run inline."""
    threads = max(1, min(int(threads), _MAX))
    if threads == 1 or n < min_n:
        return [fn(0, n)]
    step = -(-n // threads)
    step = -(-step // align) * align
    bounds = [(lo, min(lo + step, n)) for lo in range(0, n, step)]
    futs = [_executor().submit(fn, lo, hi) for lo, hi in bounds[1:]]
    first = fn(*bounds[0])
    return [first] + [f.result() for f in futs]


def run_parts(fns: list[Callable[[], T]]) -> list[T]:
    """Run the callables at the same time (the first on this thread); their results in order."""
    if len(fns) == 1:
        return [fns[0]()]
    futs = [_executor().submit(f) for f in fns[1:]]
    first = fns[0]()
    return [first] + [f.result() for f in futs]

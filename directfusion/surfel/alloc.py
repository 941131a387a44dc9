"""Keep freed per-frame buffers in the process instead of handing them back to the OS (glibc).

Fusion allocates some tens of MB of short-lived arrays per frame (full-resolution depth masks,
per-cell and per-candidate temporaries), in two threads. glibc's defaults return large freed
blocks to the kernel (``munmap`` for blocks above the mmap threshold, heap trimming above the
trim threshold; the measurement thread's arena trims on nearly every frame), so the next frame
page-faults the same memory back in, and the measurement thread spends as much time in the
kernel as in numpy (``bench/fuse.py`` shows the two-thread pipeline losing to one thread then).

:func:`keep_freed_memory` raises both thresholds once per process (``mallopt``; Linux/glibc
only, a no-op elsewhere). The cost is that up to ``trim_mib`` of freed memory may stay mapped.
"""

from __future__ import annotations

import ctypes
import logging
import sys
import threading

log = logging.getLogger(__name__)

__all__ = ["keep_freed_memory"]

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_done: bool | None = None
_lock = threading.Lock()


def keep_freed_memory(mmap_mib: int = 32, trim_mib: int = 256) -> bool:
    """Set glibc's mmap threshold to ``mmap_mib`` (its maximum on 64-bit) and trim threshold to
    ``trim_mib``, once per process. Returns whether the setting is in force."""
    global _done
    with _lock:
        if _done is not None:
            return _done
        _done = False
        if not sys.platform.startswith("linux"):
            return False
        try:
            libc = ctypes.CDLL("libc.so.6")
            ok = bool(libc.mallopt(_M_MMAP_THRESHOLD, int(mmap_mib) << 20)) and bool(
                libc.mallopt(_M_TRIM_THRESHOLD, int(trim_mib) << 20))
        except (OSError, AttributeError):
            ok = False
        _done = ok
        log.debug("glibc malloc thresholds %s (mmap %d MiB, trim %d MiB)", "set" if ok else "not set", mmap_mib, trim_mib)
        return ok

"""Run small linear algebra on one BLAS thread.

Used by the calibration solvers and by ``reconstruct`` (:meth:`directfusion.slam.system.Reconstruction.run`),
whose back end solves pose graphs of some hundred unknowns while four other threads keep the cores
busy: OpenBLAS's threads then spin waiting for a core and cost more CPU than the solve itself.

The calibration solvers' vectors (10-20 thousand residuals) cross OpenBLAS's threading threshold, and on a
loaded 2-core machine a multithreaded ``ddot`` of that size waits milliseconds for its threads:
``np.linalg.norm`` inside scipy's ``lsmr`` made one joint solve 15 s instead of 0.9 s. This
context manager sets the thread count of every OpenBLAS loaded in the process (numpy's and
scipy's bundled ones) to ``n`` and restores it afterwards, as threadpoolctl would (not a
dependency). Without OpenBLAS (or off Linux) it does nothing.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import re
from typing import Iterator

log = logging.getLogger(__name__)

_SYMBOLS = (
    ("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
    ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
    ("openblas_set_num_threads64_", "openblas_get_num_threads64_"),
    ("openblas_set_num_threads", "openblas_get_num_threads"),
)
_cache: list[tuple[object, object]] | None = None


def _openblas() -> list[tuple[object, object]]:
    global _cache
    if _cache is not None:
        return _cache
    found = []
    try:
        with open("/proc/self/maps", encoding="utf-8", errors="replace") as f:
            paths = sorted({m for m in re.findall(r"(/\S+\.so[.\d]*)", f.read()) if "openblas" in m.lower()})
    except OSError:
        paths = []
    for p in paths:
        try:
            lib = ctypes.CDLL(p)
        except OSError:
            continue
        for set_name, get_name in _SYMBOLS:
            s, g = getattr(lib, set_name, None), getattr(lib, get_name, None)
            if s is not None and g is not None:
                s.argtypes, s.restype, g.restype = [ctypes.c_int], None, ctypes.c_int
                found.append((s, g))
                break
    _cache = found
    return found


@contextlib.contextmanager
def blas_threads(n: int = 1) -> Iterator[None]:
    """Limit every loaded OpenBLAS to ``n`` threads inside the block."""
    libs = _openblas()
    before = []
    for s, g in libs:
        try:
            before.append(g())
            s(n)
        except Exception:  # noqa: BLE001 - never fail a computation over a thread setting
            before.append(None)
    try:
        yield
    finally:
        for (s, _g), b in zip(libs, before):
            if b is not None:
                try:
                    s(b)
                except Exception:  # noqa: BLE001
                    pass

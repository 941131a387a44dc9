"""Compiled kernels: the one place that says how directfusion compiles its hot loops.

Why: the per-frame stages (direct alignment, guided matching, fusion) are chains of many small array
operations. In numpy each one is a call, a temporary and a pass over memory, and on 640x480 frames
with a few thousand selected pixels or features the calls, not the arithmetic, dominate. A kernel is
the same computation written as one loop over the elements and compiled by numba: one pass, no
temporaries. Every kernel keeps a plain-numpy reference in its tests, which it must match.

Decorate with :func:`kernel`. Its settings, and why:

- ``cache=True``: the machine code is stored beside the module (in ``__pycache__``, or numba's user
  cache where the package is read-only) and loaded by later runs, so compiling (seconds) happens on
  the first run after an install or a code change, not on every start-up.
- ``nogil=True``: a kernel releases the GIL, so the tracker, local mapper and map threads run theirs
  on both cores at once.
- ``error_model="numpy"``: a division by zero gives inf/nan as numpy does, with no per-division check;
  kernels guard their own denominators where that matters.
- no ``fastmath`` and no ``parallel``: results do not depend on the host's vector width or thread
  count (two runs of ``reconstruct`` give the same bytes), and the CPU a kernel reports is the CPU it
  used.

A kernel may call a plain function of another module that numba can compile (math on numbers,
nothing of the package), wrapped by :func:`kernel` in the caller's module, as slam/orbpnp.py does
with :func:`directfusion.geometry.coeffs1`: one definition, the core left free of numba. numba checks
only the calling kernel's own file for changes, so after editing such a function delete the
caller's cached files (``__pycache__/*.nbi``, ``*.nbc``) or touch its module; a clean clone has none.

Kernels take and return numpy arrays of explicit dtypes (float64 unless a test says float32 is
exact enough) and contiguous layouts; callers convert once, outside loops.
"""

from __future__ import annotations

from typing import Callable

import numba

_KERNELS: list = []


def kernel(fn: Callable) -> Callable:
    """``fn`` compiled with the settings above (a numba dispatcher, called as ``fn`` is)."""
    dispatcher = numba.njit(cache=True, nogil=True, error_model="numpy")(fn)
    _KERNELS.append(dispatcher)
    return dispatcher


def compiled() -> dict[str, float]:
    """``{module.name: seconds}`` of the kernels this process compiled rather than loaded from the cache.

    Empty on every run but the first after an install or a change of a kernel's module; the CLI logs
    it so that a slow first run explains itself."""
    out: dict[str, float] = {}
    for d in _KERNELS:
        if not sum(d.stats.cache_misses.values()):
            continue
        secs = sum((c.metadata or {}).get("timers", {}).get("compiler_lock", 0.0) for c in d.overloads.values())
        out[f"{d.py_func.__module__}.{d.py_func.__qualname__}"] = secs
    return out

"""directfusion.blas: the thread count is set inside the block and restored after it."""

from __future__ import annotations

import numpy as np
import pytest

from directfusion import blas


def test_blas_threads_sets_and_restores():
    np.linalg.solve(np.eye(3), np.ones(3))  # numpy's OpenBLAS is loaded
    libs = blas._openblas()
    if not libs:
        pytest.skip("no OpenBLAS loaded in this process (not Linux, or numpy built without it)")
    before = [g() for _s, g in libs]
    with blas.blas_threads(1):
        assert [g() for _s, g in libs] == [1] * len(libs)
        x = np.linalg.solve(np.eye(200) * 2.0, np.ones(200))
    assert np.allclose(x, 0.5)
    assert [g() for _s, g in libs] == before

"""directfusion.jit: the house's kernel settings hold for every kernel decorated with it."""

import os
import subprocess
import sys

import numpy as np

from directfusion.jit import kernel


@kernel
def _ratio(a, b):
    out = np.empty_like(a)
    for i in range(a.size):
        out[i] = a[i] / b[i]
    return out


def test_kernel_settings():
    opts = _ratio.targetoptions
    assert opts["nogil"] is True
    assert opts.get("fastmath", False) is False and opts.get("parallel", False) is False
    assert opts["error_model"] == "numpy"
    assert _ratio._cache is not None and type(_ratio._cache).__name__ == "FunctionCache"


def test_division_by_zero_behaves_as_numpy():
    a = np.array([1.0, -1.0, 0.0, 6.0])
    b = np.array([0.0, 0.0, 0.0, 3.0])
    with np.errstate(divide="ignore", invalid="ignore"):
        want = a / b
    np.testing.assert_array_equal(_ratio(a, b), want)


_MODULE = '''
import numpy as np
from directfusion.jit import kernel, compiled

@kernel
def twice(a):
    return a * 2.0

twice(np.ones(3))
print(sorted(compiled()))
'''


def test_compiled_lists_what_this_process_compiled_not_what_it_loaded(tmp_path):
    (tmp_path / "fresh_kernels.py").write_text(_MODULE)
    run = lambda: subprocess.run([sys.executable, "-c", "import fresh_kernels"], cwd=tmp_path, check=True,
                                 capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(tmp_path)}).stdout
    assert run().strip() == "['fresh_kernels.twice']"  # cold cache: compiled
    assert run().strip() == "[]"  # the second process loads it

"""The CLI starts fast: importing the command table must not import torch, kornia or open3d.

Each command module imports its stage (and with it torch) inside the command function, so that
``directfusion info`` or ``--help`` do not pay for the heavy stages (about 3 s for torch).
"""

import subprocess
import sys


def test_cli_import_pulls_no_heavy_modules():
    code = (
        "import sys, directfusion.cli.app as a; "
        "heavy = [m for m in ('torch', 'kornia', 'open3d', 'scipy.optimize', 'rerun') if m in sys.modules]; "
        "print(','.join(heavy))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"imported at CLI start-up: {out.stdout.strip()}"


#: what ``import scipy`` alone loads (numba's import does it to check scipy's version, ~50 ms);
#: scipy's solvers, sparse matrices and the rest (~1 s) are what must stay off the frame path
_SCIPY_PACKAGE = "('scipy', 'scipy.__config__', 'scipy.version', 'scipy._distributor_init', 'scipy._cyutility')"


def test_reconstruct_stack_imports_no_torch_or_scipy():
    """``reconstruct``'s frame path is numpy + OpenCV + numba kernels: its modules must not pull
    torch (~3 s) or scipy's solvers (~1 s) at import; the pieces that need them import them where
    they are used."""
    code = (
        "import sys, directfusion.cli.reconstruct, directfusion.slam.system, directfusion.surfel.map, "
        "directfusion.surfel.render; "
        "heavy = [m for m in ('torch', 'kornia', 'open3d') if m in sys.modules]; "
        f"heavy += [m for m in sys.modules if m.split('.')[0] == 'scipy' and m not in {_SCIPY_PACKAGE} "
        "and not m.startswith('scipy._lib')]; "
        "print(','.join(heavy))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"imported with the reconstruct stack: {out.stdout.strip()}"

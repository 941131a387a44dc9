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


def test_reconstruct_stack_imports_no_torch_or_scipy():
    """``reconstruct``'s frame path is numpy + OpenCV: its modules must not pull torch (~3 s) or
    scipy (~1 s) at import; the pieces that need them import them where they are used."""
    code = (
        "import sys, directfusion.cli.reconstruct, directfusion.slam.system, directfusion.surfel.map, "
        "directfusion.surfel.render; "
        "heavy = [m for m in ('torch', 'kornia', 'open3d', 'scipy') if m in sys.modules]; "
        "print(','.join(heavy))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"imported with the reconstruct stack: {out.stdout.strip()}"

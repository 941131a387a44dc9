"""Depth-to-colour registration (issue 4): the paper's W matrix and an rs.align-identical mode.

* :class:`DepthRegistrar` / :func:`register_depth`: per-frame registration of a depth image to
  the colour camera's pixel grid (``method="w-matrix"`` or ``"exact"``).
* :func:`align_capture`: batch registration of a whole capture into a directfusion capture
  folder, parallel and resumable.
* :func:`w_matrix`, :func:`w_matrix_inverse`, :func:`augmented_K`: the paper's matrices (eqs. 6-14);
  :func:`auto_splat`: the default w-matrix splat of a rig.

See CONVENTIONS.md, "Alignment", for what each method does.
"""

from directfusion.align.exact import ExactAligner, RsExtrinsics
from directfusion.align.batch import ON_BAD_FRAME, AlignConfig, AlignSummary, align_capture, default_workers
from directfusion.align.register import METHODS, AlignError, DepthRegistrar, RegisterConfig, check_rig, register_depth
from directfusion.align.wmatrix import SPLATS, WMatrixAligner, augmented_K, auto_splat, w_matrix, w_matrix_inverse

__all__ = [
    "METHODS",
    "ON_BAD_FRAME",
    "AlignConfig",
    "AlignSummary",
    "align_capture",
    "default_workers",
    "SPLATS",
    "auto_splat",
    "AlignError",
    "RegisterConfig",
    "DepthRegistrar",
    "register_depth",
    "check_rig",
    "ExactAligner",
    "RsExtrinsics",
    "WMatrixAligner",
    "augmented_K",
    "w_matrix",
    "w_matrix_inverse",
]

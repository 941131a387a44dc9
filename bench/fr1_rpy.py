"""Shared set-up of the benches on TUM fr1/rpy: their options (:func:`arguments`) for ``bench/decode.py``,
``bench/render.py`` and ``bench/mesh.py``, and for the last two (issue 15, done-when 1 and 2) the fused map:

The first ``n`` frames of TUM fr1/rpy fused by ``fuse_capture`` (what ``directfusion fuse`` runs,
default ``FusionConfig``; its stable surfels and all of them) at the ground-truth poses, and Open3D's TSDF
(``VoxelBlockGrid``, 1 cm voxels) of the same frames undistorted with the rig's remap, at the very
poses the surfel fusion used (ground truth interpolated at the colour timestamps). Both systems see
the same undistorted pinhole frames; nothing here is tuned to this sequence.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
VOXEL_M = 0.01
DEPTH_MAX_M = 4.0


def data_dir(arg: str | None) -> Path:
    return Path(arg or os.environ.get("DIRECTFUSION_DATA") or ROOT.parent / "shared" / "data")


def arguments(doc: str, frames: int, png: str | None = None) -> argparse.ArgumentParser:
    """The options every fr1/rpy bench takes: ``--data`` (see :func:`data_dir`), ``--frames`` (default
    ``frames``), and ``--png`` (help ``png``) for a bench that also draws a picture for the README."""
    ap = argparse.ArgumentParser(description=doc.split("\n")[0])
    ap.add_argument("--data", default=None, help="shared data folder (default: $DIRECTFUSION_DATA or ../shared/data)")
    ap.add_argument("--frames", type=int, default=frames)
    if png is not None:
        ap.add_argument("--png", default=None, help=png)
    return ap


@dataclass
class Fr1Rpy:
    cloud: object  # SurfelCloud of the stable surfels (what `fuse` writes)
    cloud_all: object  # every surfel (what `fuse --all` writes)
    poses: dict  # frame index -> T_world_cam used by both fusions
    frames: dict  # frame index -> (depth metres float32, colour uint8), undistorted
    intrinsics: object  # the colour camera's pinhole intrinsics (undistorted frames)
    depth_scale: float
    rig: object
    fuse_s: float


def load(data: Path, n: int = 100) -> Fr1Rpy:
    """Fuse frames ``0 .. n-1`` of fr1/rpy at the ground-truth poses; keep the undistorted frames."""
    from directfusion.io import open_capture
    from directfusion.io.trajectory import read_tum
    from directfusion.preprocess import Undistorter
    from directfusion.surfel import FusionConfig, fuse_capture

    root = data / "tum_fr1_rpy"
    cap = open_capture(root, "tum-fr1")
    gt = read_tum(root / "groundtruth.txt")
    t0 = time.perf_counter()
    res = fuse_capture(cap, gt, FusionConfig(), max_frames=n)
    fuse_s = time.perf_counter() - t0
    und = Undistorter(cap.rig)
    frames = {}
    for k, f in enumerate(open_capture(root, "tum-fr1")):
        if k >= n:
            break
        if f.index in res.poses:
            frames[f.index] = (und.depth(f.depth).astype(np.float32) * np.float32(cap.rig.depth_scale), und.color(f.color))
    return Fr1Rpy(res.cloud, res.map.export(stable_only=False), res.poses, frames, und.intrinsics, cap.rig.depth_scale, cap.rig, fuse_s)


def open3d_tsdf(s: Fr1Rpy, trunc_voxels: float = 8.0):
    """Open3D's VoxelBlockGrid (tsdf, weight, colour; 1 cm, 16^3 blocks) of the same frames and
    poses; returns ``(vbg, integrate_seconds)``. ``trunc_voxels``: the truncation in voxels
    (Open3D's ``trunc_voxel_multiplier``; 8, its default, is the reference of issue 15)."""
    import open3d as o3d  # heavy: only the benches load it
    import open3d.core as o3c

    from directfusion.geometry import inv_T

    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=VOXEL_M,
        block_resolution=16,
        block_count=40000,
        device=o3c.Device("CPU:0"),
    )
    K = o3c.Tensor(s.intrinsics.K, o3c.float64)
    t = 0.0
    for i in sorted(s.frames):
        dm, col = s.frames[i]
        du = np.rint(dm / s.depth_scale).astype(np.uint16)
        depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(du)))
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(col)))
        ext = o3c.Tensor(inv_T(s.poses[i]), o3c.float64)
        t0 = time.perf_counter()
        coords = vbg.compute_unique_block_coordinates(depth, K, ext, 1.0 / s.depth_scale, DEPTH_MAX_M, trunc_voxels)
        vbg.integrate(coords, depth, color, K, K, ext, 1.0 / s.depth_scale, DEPTH_MAX_M, trunc_voxels)
        t += time.perf_counter() - t0
    return vbg, t


def timed(fn, repeats: int):
    """``(fn(), median wall ms over repeats)``: the last call's result and the median time."""
    out, ts = None, []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return out, float(np.median(ts))

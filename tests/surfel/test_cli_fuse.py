"""``directfusion fuse``: outputs, PLY readable by trimesh and Open3D, bad input, real TUM data."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import data_path
from directfusion.frame import Frame
from directfusion.io.capture_folder import write_capture
from directfusion.io.images import read_color, write_depth
from directfusion.io.ply import SURFEL_DTYPE, read_surfel_ply
from directfusion.io.trajectory import Trajectory, write_tum
from directfusion.rig import load_rig


def _write_scene(tmp: Path, scene, room, intr, n=16, drop=()):
    cap = tmp / "cap"
    poses = [scene.yaw_pose(2.0 * k, (0.02 * k, 0.0, 0.0)) for k in range(n)]
    frames = []
    rig = scene.ArrayCapture(intr, []).rig
    for k, T in enumerate(poses):
        d, c, _ = room.render(T, intr)
        units = np.rint(d / rig.depth_scale).astype(np.uint16)
        frames.append(Frame(k, 50.0 + k / 30, c, units, rig.depth_scale))
    write_capture(cap, rig, frames)
    keep = [k for k in range(n) if k not in drop]
    traj = tmp / "traj.tum"
    write_tum(traj, Trajectory(np.array([50.0 + k / 30 for k in keep]), np.stack([poses[k] for k in keep])))
    return cap, traj


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_fuse_writes_every_output(cli, tmp_path, scene, room, intr):
    cap, traj = _write_scene(tmp_path, scene, room, intr, drop=(5, 6))
    before = _digest(cap)
    out = tmp_path / "out"
    r = cli("fuse", cap, "--trajectory", traj, "-o", out, "--preview-pose", "first")
    assert r.code == 0, r.stderr
    assert "frames fused" in r.stdout and "14 of 16" in r.stdout and "2 no_pose" in r.stdout
    for name in ("map.ply", "preview.png", "overview.png", "stats.json", "config.yaml"):
        assert (out / name).is_file()
    assert _digest(cap) == before  # the input is untouched
    stats = json.loads((out / "stats.json").read_text())
    assert list(stats) == ["schema", "summary", "capture", "trajectory", "skipped_frames", "skip_reasons", "preview", "overview",
                           "frames"]  # the one layout of track, fuse and reconstruct (CONVENTIONS.md)
    assert stats["summary"]["fused"] == 14 and stats["skipped_frames"]["no_pose"] == [5, 6]
    assert stats["summary"]["exported_kind"] == "stable"
    assert len(stats["frames"]) == 16 and stats["summary"]["median_ms"] > 0
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["command"] == "fuse" and cfg["config"]["stride"] == 2
    cloud = read_surfel_ply(out / "map.ply")
    assert len(cloud) == stats["summary"]["surfels_exported"] > 1000
    assert room.distance_to_surface(cloud.positions).mean() < 2e-3
    # --all writes more (the unstable ones too); the config file is read back
    r2 = cli("fuse", cap, "-t", traj, "-o", tmp_path / "out2", "--all", "--config", out / "config.yaml")
    assert r2.code == 0, r2.stderr
    assert len(read_surfel_ply(tmp_path / "out2" / "map.ply")) > len(cloud)
    preview = read_color(out / "preview.png")
    assert preview.shape == (intr.height, intr.width, 3)
    assert (preview != 40).any(axis=2).mean() > 0.4  # the stable part of the first view


@pytest.mark.slow
def test_map_ply_opens_in_trimesh_and_open3d_with_every_field(cli, tmp_path, scene, room, intr):
    trimesh = pytest.importorskip("trimesh")
    o3d = pytest.importorskip("open3d")
    cap, traj = _write_scene(tmp_path, scene, room, intr, n=10)
    out = tmp_path / "out"
    assert cli("fuse", cap, "-t", traj, "-o", out).code == 0
    ours = read_surfel_ply(out / "map.ply")
    n = len(ours)
    header = (out / "map.ply").read_bytes().split(b"end_header")[0].decode()
    assert "format binary_little_endian 1.0" in header
    assert [ln.split()[-1] for ln in header.splitlines() if ln.startswith("property")] == list(SURFEL_DTYPE.names)
    pc = trimesh.load(out / "map.ply")
    assert len(pc.vertices) == n and np.allclose(pc.vertices, ours.positions)
    attrs = pc.metadata["_ply_raw"]["vertex"]["data"]
    for name in SURFEL_DTYPE.names:
        assert name in attrs.dtype.names
    assert np.allclose(attrs["radius"], ours.radii) and np.allclose(attrs["confidence"], ours.confidences)
    assert np.array_equal(np.stack([attrs["red"], attrs["green"], attrs["blue"]], 1), ours.colors)
    t = o3d.t.io.read_point_cloud(str(out / "map.ply"))
    assert np.allclose(t.point.positions.numpy(), ours.positions)
    assert np.allclose(t.point.normals.numpy(), ours.normals)
    assert np.allclose(t.point.colors.numpy().reshape(-1, 3), ours.colors / 255.0, atol=1 / 255) or np.array_equal(
        t.point.colors.numpy(), ours.colors)
    assert np.allclose(t.point.radius.numpy().ravel(), ours.radii)
    assert np.allclose(t.point.confidence.numpy().ravel(), ours.confidences)
    legacy = o3d.io.read_point_cloud(str(out / "map.ply"))
    assert legacy.has_normals() and legacy.has_colors() and len(legacy.points) == n


def test_bad_inputs_give_one_line_errors_and_no_output(cli, tmp_path, scene, room, intr):
    cap, traj = _write_scene(tmp_path, scene, room, intr, n=4)
    before = _digest(cap)
    # a trajectory of another recording: nothing to fuse
    other = tmp_path / "other.tum"
    write_tum(other, Trajectory(np.array([900.0, 900.1]), np.stack([np.eye(4)] * 2)))
    r = cli("fuse", cap, "-t", other, "-o", tmp_path / "o1")
    assert r.code == 1 and "no frame could be fused (4 no trajectory pose" in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o1").exists()
    # NaN in the trajectory file: the reader names the line
    bad = tmp_path / "nan.tum"
    bad.write_text("50.0 0 0 0 0 0 0 1\n50.1 nan 0 0 0 0 0 1\n")
    r = cli("fuse", cap, "-t", bad, "-o", tmp_path / "o2")
    assert r.code == 1 and "nan.tum: line 2: NaN" in r.stderr
    # a missing trajectory, an output inside the input, a bad preview pose
    r = cli("fuse", cap, "-t", tmp_path / "missing.tum", "-o", tmp_path / "o3")
    assert r.code == 1 and "trajectory file not found" in r.stderr
    r = cli("fuse", cap, "-t", traj, "-o", cap / "inside")
    assert r.code == 1 and "inside the input" in r.stderr
    r = cli("fuse", cap, "-t", traj, "-o", tmp_path / "o4", "--preview-pose", "frame:x")
    assert r.code == 1 and "--preview-pose" in r.stderr
    r = cli("fuse", cap, "-t", traj, "-o", tmp_path / "o5", "--preview-pose", "frame:99")
    assert r.code == 1 and "frame:99: that frame was not fused" in r.stderr
    assert not (tmp_path / "o5").exists()
    # a pose that is not a rotation (unnormalised quaternion) is refused with its line
    scaled = tmp_path / "scaled.tum"
    scaled.write_text("50.0 0 0 0 0 0 0 1.5\n")
    r = cli("fuse", cap, "-t", scaled, "-o", tmp_path / "o7")
    assert r.code == 1 and "scaled.tum: line 1: quaternion norm 1.5" in r.stderr
    # a raw (unregistered) capture needs `align` first
    raw = tmp_path / "raw"
    rig = load_rig("d415-paper")
    frames = [Frame(0, 50.0, np.zeros(rig.color.shape + (3,), np.uint8), np.zeros(rig.depth.shape, np.uint16), rig.depth_scale)]
    write_capture(raw, rig, frames)
    r = cli("fuse", raw, "-t", traj, "-o", tmp_path / "o6")
    assert r.code == 1 and "directfusion align" in r.stderr and "raw: depth (camera 'left')" in r.stderr
    assert _digest(cap) == before


def test_depth_all_zero(cli, tmp_path, scene, room, intr):
    """Frames without depth are skipped and counted; a capture without any depth fails clearly."""
    cap, traj = _write_scene(tmp_path, scene, room, intr, n=12)
    for k in (3, 4):  # two frames lose their depth
        p = cap / "depth" / f"{k:06d}.png"
        write_depth(p, np.zeros((intr.height, intr.width), np.uint16))
    r = cli("fuse", cap, "-t", traj, "-o", tmp_path / "out")
    assert r.code == 0, r.stderr
    stats = json.loads((tmp_path / "out" / "stats.json").read_text())
    assert stats["skipped_frames"]["no_depth"] == [3, 4] and stats["summary"]["fused"] == 10
    assert "2 no_depth" in r.stdout
    for k in range(12):
        write_depth(cap / "depth" / f"{k:06d}.png", np.zeros((intr.height, intr.width), np.uint16))
    r = cli("fuse", cap, "-t", traj, "-o", tmp_path / "none")
    assert r.code == 1 and "no frame could be fused (12 no usable depth" in r.stderr
    assert not (tmp_path / "none").exists()


@pytest.mark.slow
@pytest.mark.realdata
def test_fuse_tum_fr1_rpy_cli(cli, tmp_path):
    root = data_path("tum_fr1_rpy")
    out = tmp_path / "tum"
    r = cli("fuse", root, "-t", root / "groundtruth.txt", "-o", out, "--max-frames", "30")
    assert r.code == 0, r.stderr
    stats = json.loads((out / "stats.json").read_text())
    assert stats["summary"]["fused"] == 30 and sum(stats["summary"]["skipped"].values()) == 0
    cloud = read_surfel_ply(out / "map.ply")
    assert len(cloud) > 30000
    preview = read_color(out / "preview.png")
    assert (preview != 40).any(axis=2).mean() > 0.1


def test_identical_runs_write_byte_identical_maps(cli, tmp_path, scene, room, intr):
    """Issue 18 item 7: the same fuse twice writes the same map.ply and preview.png bytes."""
    cap, traj = _write_scene(tmp_path, scene, room, intr)
    outs = [tmp_path / "a", tmp_path / "b"]
    for out in outs:
        r = cli("fuse", cap, "--trajectory", traj, "-o", out)
        assert r.code == 0, r.stderr
    for name in ("map.ply", "preview.png"):
        assert (outs[0] / name).read_bytes() == (outs[1] / name).read_bytes(), name

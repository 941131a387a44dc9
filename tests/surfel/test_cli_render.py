"""``directfusion render``: colour and depth of a fused synthetic room at a known pose, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from directfusion.geometry import R_to_quat
from directfusion.io.atomic import atomic_write_text
from directfusion.io.images import read_color, read_depth
from directfusion.io.ply import write_surfel_ply
from directfusion.io.trajectory import Trajectory, write_tum
from directfusion.surfel import FusionConfig, SurfelMap


@pytest.fixture
def scene_files(tmp_path, room, intr, scene):
    """A fused room map, the rig of its camera and a trajectory of three poses."""
    m = SurfelMap(intr, FusionConfig(stride=1, stable_confidence=0.5))
    poses = [scene.yaw_pose(yaw, (0.05, 0.0, 0.1)) for yaw in (0, 10, 20)]
    for k, T in enumerate(poses):
        depth, color, _ = room.render(T, intr)
        for j in range(3):
            m.integrate(depth, color, T, float(3 * k + j), 3 * k + j)
    write_surfel_ply(tmp_path / "map.ply", m.export())
    rig = scene.ArrayCapture(intr, []).rig
    atomic_write_text(tmp_path / "rig.yaml", rig.to_yaml())
    write_tum(tmp_path / "traj.tum", Trajectory(np.arange(3.0), np.stack(poses)))
    return tmp_path, poses, rig


def _pose_arg(T):
    q = R_to_quat(T[:3, :3])
    return " ".join(f"{v:.9f}" for v in (*T[:3, 3], *q))


def test_render_colour_and_depth_match_the_true_view(cli, scene_files, room, intr, scene):
    tmp, poses, rig = scene_files
    T = scene.yaw_pose(5, (0.1, 0.0, 0.05))
    r = cli("render", tmp / "map.ply", "--rig", tmp / "rig.yaml", "--pose", _pose_arg(T),
            "-o", tmp / "view.png", "--depth", tmp / "view_depth.png")
    assert r.code == 0, r.stderr
    assert "pixels covered" in r.stdout
    true_depth, true_color, _ = room.render(T, intr)
    rgb = read_color(tmp / "view.png")
    units = read_depth(tmp / "view_depth.png")
    assert rgb.shape == true_color.shape and units.dtype == np.uint16
    inner = (slice(3, -3), slice(3, -3))
    got = units[inner] > 0
    assert got.mean() > 0.97
    d = units[inner].astype(np.float64) * rig.depth_scale
    assert np.median(np.abs(d - true_depth[inner])[got]) < 0.005
    assert np.abs(rgb[inner].astype(int) - true_color[inner])[got].mean() < 6
    # the same view from the trajectory: pose 1 is yaw 10
    r = cli("render", tmp / "map.ply", "-r", tmp / "rig.yaml", "-t", tmp / "traj.tum", "--frame", "1", "-o", tmp / "t1.png")
    assert r.code == 0, r.stderr
    true_depth, true_color, _ = room.render(poses[1], intr)
    rgb = read_color(tmp / "t1.png")
    got = (rgb != 40).any(axis=2)[inner]
    assert got.mean() > 0.97 and np.abs(rgb[inner].astype(int) - true_color[inner])[got].mean() < 6


@pytest.mark.parametrize("args, message", [
    (("--pose", "0 0 0 0 0 0 1", "--map", "missing.ply"), "missing.ply: cannot read PLY"),
    (("--pose", "0 0 zero 0 0 0 1"), "--pose '0 0 zero 0 0 0 1': expected seven numbers"),
    (("--pose", "0 0 0 0 0 0 3"), "quaternion norm 3 is not 1"),
    (("--pose", "0 0 0 0 0 0"), "expected seven numbers"),
    (("-t", "traj.tum", "--frame", "3"), "traj.tum: --frame 3: the trajectory has 3 poses (0..2)"),
    (("-t", "traj.tum", "--frame", "-1"), "--frame -1: the trajectory has 3 poses"),
    (("-t", "traj.tum",), "--trajectory needs --frame N"),
    (("--frame", "1",), "give the camera pose either as --pose"),
    (("--pose", "0 0 0 0 0 0 1", "-t", "traj.tum", "--frame", "1"), "give the camera pose either as --pose"),
    (("-t", "nope.tum", "--frame", "0"), "nope.tum"),
    (("--pose", "0 0 0 0 0 0 1", "--map", "rig.yaml"), "rig.yaml: not a PLY file"),
    (("--pose", "0 0 0 0 0 0 1", "--rig", "no-such-preset"), "unknown rig preset 'no-such-preset'"),
    (("--pose", "0 0 0 0 0 0 1", "--out", "map.ply"), "would overwrite the input"),
    (("--pose", "0 0 0 0 0 0 1", "--depth", "view.png"), "-o and --depth name the same file"),
])
def test_render_bad_input_is_one_line(cli, scene_files, args, message):
    tmp = scene_files[0]
    opts = {"--map": "map.ply", "--rig": "rig.yaml", "--out": "view.png"}
    rest = []
    it = iter(args)
    for a in it:
        if a in opts:
            opts[a] = next(it)
        else:
            rest.append(a)
    rest = [str(tmp / a) if a.endswith((".tum", ".png")) else a for a in rest]
    rig = opts["--rig"] if opts["--rig"].startswith("no-") else str(tmp / opts["--rig"])
    r = cli("render", tmp / opts["--map"], "--rig", rig, "-o", tmp / opts["--out"], *rest)
    assert r.code == 1, (r.code, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], lines
    assert not (tmp / "view.png").exists() or opts["--out"] != "view.png"

"""``directfusion track``: outputs, stats, config, and the errors a user can cause."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from clitools import checksums, loop_start
from directfusion.fixtures import write_synthetic_capture
from directfusion.io.trajectory import read_tum
from directfusion.rig import load_rig


@pytest.fixture(scope="module")
def room_folder(tmp_path_factory) -> Path:
    return write_synthetic_capture(loop_start("registered", 24), tmp_path_factory.mktemp("cap") / "room")


@pytest.mark.slow
def test_track_writes_trajectory_keyframes_stats_and_config(cli, room_folder, tmp_path):
    before = checksums(room_folder)
    out = tmp_path / "out"
    res = cli("track", room_folder, "-o", out)
    assert res.code == 0, res.stderr
    assert "keyframes" in res.stdout and "states ok / weak / lost" in res.stdout
    traj = read_tum(out / "trajectory.tum")
    kfs = read_tum(out / "keyframes.tum")
    assert len(traj) == 24 and 1 <= len(kfs) <= 24
    np.testing.assert_allclose(traj.poses[0], np.eye(4), atol=1e-12)  # world = first camera
    # the trajectory is the ground truth expressed in the first camera's frame
    gt = read_tum(room_folder / "groundtruth.tum")
    rel_gt = np.linalg.inv(gt.poses[0]) @ gt.poses[-1]
    err = np.linalg.inv(rel_gt) @ traj.poses[-1]
    assert np.linalg.norm(err[:3, 3]) < 2e-3
    stats = json.loads((out / "stats.json").read_text())
    assert stats["summary"]["frames"] == 24 and stats["summary"]["lost"] == 0
    f = stats["frames"][5]
    for key in ("time_ms", "iterations", "rms", "inlier_share", "keyframe", "state"):
        assert key in f
    assert len(f["iterations"]) == 3 and f["state"] == "ok" and f["rms"] < 0.02
    assert sum(s["keyframe"] for s in stats["frames"]) == len(kfs)
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["command"] == "track" and cfg["config"]["reference"] == "keyframe"
    assert checksums(room_folder) == before  # inputs untouched


@pytest.mark.slow
def test_track_options_config_file_and_max_frames(cli, room_folder, tmp_path):
    conf = tmp_path / "tracker.yaml"
    conf.write_text("levels: 4\niterations: [2, 3, 4, 6]\npoints_per_level: [1000, 500, 250, 120]\n")
    out = tmp_path / "out"
    res = cli("track", room_folder, "-o", out, "--config", conf, "--max-frames", "10", "--reference", "keyframe")
    assert res.code == 0, res.stderr
    assert len(read_tum(out / "trajectory.tum")) == 10
    stats = json.loads((out / "stats.json").read_text())
    assert len(stats["frames"][3]["iterations"]) == 4
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["config"]["levels"] == 4 and cfg["config"]["reference"] == "keyframe"
    # a config.yaml written by a previous run is accepted as --config
    out2 = tmp_path / "out2"
    assert cli("track", room_folder, "-o", out2, "--config", out / "config.yaml", "--max-frames", "3").code == 0
    assert yaml.safe_load((out2 / "config.yaml").read_text())["config"]["levels"] == 4


def test_unregistered_capture_asks_for_align(cli, tmp_path):
    folder = write_synthetic_capture(loop_start("d415", 2), tmp_path / "raw")
    res = cli("track", folder, "-o", tmp_path / "out")
    assert res.code == 1
    assert "directfusion align" in res.stderr and "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out" / "trajectory.tum").exists()


@pytest.mark.slow
@pytest.mark.parametrize("content, message", [
    ("levels: many\n", "expected an integer"),
    ("speed: 3\n", "unknown option"),
    ("reference: nearest\n", "tracker.reference: expected one of previous, keyframe"),
    ("[1, 2]\n", "expected a YAML mapping"),
])
def test_bad_tracker_config(cli, room_folder, tmp_path, content, message):
    conf = tmp_path / "bad.yaml"
    conf.write_text(content)
    res = cli("track", room_folder, "-o", tmp_path / "out", "--config", conf)
    assert res.code == 1 and message in res.stderr and "Traceback" not in res.stderr


@pytest.mark.slow
def test_missing_capture_and_output_inside_input(cli, room_folder, tmp_path):
    res = cli("track", tmp_path / "nope", "-o", tmp_path / "out")
    assert res.code == 1 and "not found" in res.stderr
    res = cli("track", room_folder, "-o", room_folder / "out")
    assert res.code == 1 and "inside the input" in res.stderr
    assert not (room_folder / "out").exists()


def test_tum_folder_needs_no_rig_flag_when_headers_name_it(cli, tmp_path):
    from conftest import data_path

    path = data_path("tum_fr1_xyz_pair")
    res = cli("track", path, "-o", tmp_path / "out")
    assert res.code == 0, res.stderr
    traj = read_tum(tmp_path / "out" / "trajectory.tum")
    assert len(traj) == 2
    # ground truth: 3.7 cm and 2.2 deg between the two frames (SOURCES.md)
    gt = read_tum(path / "groundtruth.txt")
    G = [gt.lookup(t) for t in traj.timestamps]
    rel_gt = np.linalg.inv(G[0]) @ G[1]
    err = np.linalg.inv(rel_gt) @ traj.poses[1]
    assert np.linalg.norm(rel_gt[:3, 3]) > 0.03
    assert np.linalg.norm(err[:3, 3]) < 0.01
    assert load_rig("tum-fr1").name

"""Open3D recorder folders and frame-number stems through every command, with no ``--rig``."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from clitools import assert_clean_error, checksums, loop_start
from conftest import data_path
from directfusion.fixtures import write_recorder_folder
from directfusion.fixtures.captures import registered_rig
from directfusion.fixtures import SyntheticCapture
from directfusion.io.atomic import atomic_write_text
from directfusion.io.images import write_color, write_depth
from directfusion.io.ply import read_surfel_ply
from directfusion.io.trajectory import read_tum


@pytest.fixture(scope="module")
def recorder(tmp_path_factory) -> Path:
    """20 frames of the synthetic room's loop as Open3D's recorder writes them (1 mm depth units)."""
    start = loop_start("registered", 20)
    cap = SyntheticCapture(seed=0, rig=registered_rig(0.001), trajectory=start.groundtruth)
    return write_recorder_folder(tmp_path_factory.mktemp("rec") / "o3d", cap)


@pytest.mark.slow
def test_info_needs_no_rig(cli, recorder):
    r = cli("info", recorder, "--json")
    assert r.code == 0, r.stderr
    c = json.loads(r.stdout)["capture"]
    assert c["kind"] == "Open3D recorder folder" and c["frames"] == 20
    assert c["fps"] == pytest.approx(30.0) and c["timestamps_from"] == "frame numbers at 30 fps"
    assert c["registered"] and c["depth_scale_m_per_unit"] == 0.001
    r = cli("info", recorder, "--json", "--fps", "15")
    assert json.loads(r.stdout)["capture"]["fps"] == pytest.approx(15.0)


@pytest.mark.slow
def test_track_fuse_align_reconstruct_need_no_rig(cli, recorder, tmp_path):
    before = checksums(recorder)
    r = cli("track", recorder, "-o", tmp_path / "t")
    assert r.code == 0, r.stderr
    traj = read_tum(tmp_path / "t" / "trajectory.tum")
    np.testing.assert_allclose(np.diff(traj.timestamps), 1 / 30, atol=1e-6)
    r = cli("fuse", recorder, "--trajectory", tmp_path / "t" / "trajectory.tum", "-o", tmp_path / "f")
    assert r.code == 0, r.stderr
    assert len(read_surfel_ply(tmp_path / "f" / "map.ply")) > 1000
    # align opens it too, and says that its depth is already on the colour grid
    assert_clean_error(cli("align", recorder, "-o", tmp_path / "a"), "depth is already on the colour grid")
    r = cli("reconstruct", recorder, "-o", tmp_path / "r", "--max-frames", "12", "--fps", "30", "--depth-scale", "0.001")
    assert r.code == 0, r.stderr
    traj = read_tum(tmp_path / "r" / "trajectory.tum")
    assert len(traj) == 12
    np.testing.assert_allclose(np.diff(traj.timestamps), 1 / 30, atol=1e-6)
    assert (tmp_path / "r" / "map.ply").is_file()
    cfg = yaml.safe_load((tmp_path / "r" / "config.yaml").read_text())
    assert cfg["arguments"]["fps"] == 30 and cfg["arguments"]["depth_scale"] == 0.001
    assert checksums(recorder) == before


@pytest.mark.slow
def test_bad_options_are_one_line_errors(cli, recorder, tmp_path):
    assert_clean_error(cli("info", recorder, "--fps", "0"), "--fps: must be between")
    assert_clean_error(cli("track", recorder, "-o", tmp_path / "x", "--depth-scale", "-1"), "--depth-scale")
    assert not (tmp_path / "x").exists()
    bad = tmp_path / "bad"
    bad.mkdir()
    for sub in ("color", "depth"):
        (bad / sub).mkdir()
        for p in (recorder / sub).iterdir():
            (bad / sub / p.name).write_bytes(p.read_bytes())
    (bad / "camera_intrinsic.json").write_text('{"width": 640, "height": 480, "intrinsic_matrix": [1, 0, 320, 0, 1, 240, 0, 0, 1]}')
    assert_clean_error(cli("info", bad), "camera_intrinsic.json", "column-major")


@pytest.mark.slow
def test_realtime_nanosecond_stems_and_clock_gaps_do_not_hang(cli, tmp_path):
    """ns stems are read as ns (not 1.7e18 s), and a 1000 s gap in a capture's clock is waited out
    for at most a second (``REALTIME_MAX_WAIT_S``), so ``--realtime`` ends."""
    cap = loop_start("registered", 4)
    for name, stems in (("ns", [str(1_700_000_000_000_000_000 + i * 33_333_333) for i in range(4)]),
                        ("gap", ["0.0", "0.033", "1000.0", "1000.033"])):
        folder = tmp_path / name
        (folder / "color").mkdir(parents=True)
        (folder / "depth").mkdir()
        for i, s in enumerate(stems):
            f = cap.frame(i)
            write_color(folder / "color" / f"{s}.png", f.color)
            write_depth(folder / "depth" / f"{s}.png", f.depth)
        atomic_write_text(folder / "rig.yaml", cap.rig.to_yaml())
        t = time.perf_counter()
        r = cli("reconstruct", folder, "--rig", folder / "rig.yaml", "-o", tmp_path / f"out-{name}", "--realtime", "--no-map")
        assert r.code == 0, r.stderr
        assert time.perf_counter() - t < 30
    traj = read_tum(tmp_path / "out-ns" / "trajectory.tum")
    assert traj.timestamps[0] == pytest.approx(1.7e9)


@pytest.mark.realdata
def test_real_recorder_folder_info_and_reconstruct(cli, tmp_path):
    folder = data_path("realsense_d435_o3d_recorder")
    before = checksums(folder)
    r = cli("info", folder, "--json")
    assert r.code == 0, r.stderr
    c = json.loads(r.stdout)["capture"]
    assert c["frames"] == 99 and c["fps"] == pytest.approx(30.0) and c["duration_s"] == pytest.approx(98 / 30)
    r = cli("reconstruct", folder, "-o", tmp_path / "r", "--max-frames", "30")
    assert r.code == 0, r.stderr
    traj = read_tum(tmp_path / "r" / "trajectory.tum")
    assert len(traj) == 30
    np.testing.assert_allclose(np.diff(traj.timestamps), 1 / 30, atol=1e-6)
    assert len(read_surfel_ply(tmp_path / "r" / "map.ply")) > 10000
    assert checksums(folder) == before

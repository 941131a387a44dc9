"""``directfusion reconstruct``: outputs, stats, config, the errors a user can cause, and fr1/rpy."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import data_path
from clitools import checksums, loop_start
from directfusion.fixtures import write_synthetic_capture
from directfusion.io.ply import read_surfel_ply
from directfusion.io.trajectory import read_tum


@pytest.fixture(scope="module")
def room_folder(tmp_path_factory) -> Path:
    return write_synthetic_capture(loop_start("registered", 40), tmp_path_factory.mktemp("cap") / "room")


@pytest.mark.slow
def test_reconstruct_writes_every_output_and_leaves_the_input_alone(cli, room_folder, tmp_path):
    before = checksums(room_folder)
    out = tmp_path / "out"
    res = cli("reconstruct", room_folder, "-o", out, "--mesh")
    assert res.code == 0, res.stderr
    for row in ("mesh", "frames tracked", "keyframes", "loop closures", "wall time", "CPU time per thread", "surfels written"):
        assert row in res.stdout
    assert checksums(room_folder) == before
    traj, kfs = read_tum(out / "trajectory.tum"), read_tum(out / "keyframes.tum")
    assert len(traj) == 40 and 1 <= len(kfs) < 40
    gt = read_tum(room_folder / "groundtruth.tum")
    rel_gt = np.linalg.inv(gt.poses[0]) @ gt.poses[-1]
    rel = np.linalg.inv(traj.poses[0]) @ traj.poses[-1]
    assert np.linalg.norm((np.linalg.inv(rel_gt) @ rel)[:3, 3]) < 3e-3
    cloud = read_surfel_ply(out / "map.ply")
    assert len(cloud) > 1000 and np.isfinite(cloud.positions).all()
    assert (out / "preview.png").stat().st_size > 1000 and (out / "overview.png").stat().st_size > 1000
    import trimesh
    from scipy.spatial import cKDTree

    mesh = trimesh.load(out / "mesh.ply", process=False)
    assert len(mesh.faces) > 500 and mesh.visual.vertex_colors.shape == (len(mesh.vertices), 4)
    assert np.median(cKDTree(cloud.positions).query(mesh.vertices)[0]) < 0.01  # on the map's surface
    stats = json.loads((out / "stats.json").read_text())
    s = stats["summary"]
    assert s["frames"] == 40 and s["lost"] == 0 and s["keyframes"] == len(kfs)
    assert s["fused"] == len([f for f in stats["frames"] if f["fused"]]) > 0
    for name in ("reader", "tracking", "local_mapping", "loop_closing", "dense_map"):
        assert stats["threads"][name]["cpu_s"] >= 0
    for stage in ("decode", "track", "fuse", "local_mapping"):
        assert stats["stages"][stage]["n"] > 0
    assert isinstance(stats["loop_closures"], list) and len(stats["frames"]) == 40
    assert stats["frames"][0]["state"] == "ok" and "anchor" in stats["frames"][0]
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["command"] == "reconstruct" and cfg["config"]["map_max_hz"] == 15.0
    # a rerun into the same folder rewrites everything
    again = cli("reconstruct", room_folder, "-o", out, "--no-map", "--max-frames", "10")
    assert again.code == 0, again.stderr
    assert len(read_tum(out / "trajectory.tum")) == 10


@pytest.mark.slow
def test_reconstruct_reuses_a_config_file(cli, room_folder, tmp_path):
    out = tmp_path / "a"
    conf = tmp_path / "c.yaml"
    conf.write_text("map: false\nloop:\n  enabled: false\ntracker:\n  keyframe_max_rotation_deg: 5.0\n")
    res = cli("reconstruct", room_folder, "-o", out, "-c", conf, "--max-frames", "12")
    assert res.code == 0, res.stderr
    cfg = yaml.safe_load((out / "config.yaml").read_text())["config"]
    assert cfg["map"] is False and cfg["loop"]["enabled"] is False
    assert not (out / "map.ply").exists() and len(read_tum(out / "trajectory.tum")) == 12
    # the config.yaml of that run reproduces it
    res2 = cli("reconstruct", room_folder, "-o", tmp_path / "b", "-c", out / "config.yaml", "--max-frames", "12")
    assert res2.code == 0, res2.stderr
    np.testing.assert_allclose(read_tum(tmp_path / "b" / "trajectory.tum").poses, read_tum(out / "trajectory.tum").poses,
                               atol=1e-9)


def test_reconstruct_errors_are_one_line(cli, tmp_path):
    raw = write_synthetic_capture(loop_start("d415", 3), tmp_path / "raw")
    res = cli("reconstruct", raw, "-o", tmp_path / "o")
    assert res.code == 1
    err = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
    assert len(err) == 1 and "directfusion align" in err[0] and str(raw) in err[0]
    assert not (tmp_path / "o").exists()
    bad = tmp_path / "bad.yaml"
    bad.write_text("map_queue: 2\nmap_lag_frames: 5\n")
    res = cli("reconstruct", raw, "-o", tmp_path / "o2", "-c", bad)
    assert res.code == 1 and "map_queue" in res.stderr
    res = cli("reconstruct", tmp_path / "missing", "-o", tmp_path / "o3")
    assert res.code == 1 and res.stderr.count("error:") == 1


def _earlier_config_yaml(path: Path) -> Path:
    """The defaults as ``reconstruct`` wrote them to ``config.yaml`` before the shared sub-configs:
    local mapping's and loop closing's gates, fusion's noise model and storage as flat options."""
    from directfusion.config import to_plain
    from directfusion.slam.system import ReconstructConfig

    cfg = to_plain(ReconstructConfig())
    m, lo, fu = cfg["mapping"], cfg["loop"], cfg["fusion"]
    del m["gate"], lo["refine_gate"], fu["depth_noise"], fu["storage"]
    m.update(min_inlier_share=0.5, max_correction_m=0.1, max_correction_deg=5.0)
    lo.update(min_refine_inliers=0.5, max_refine_disagreement_m=0.05, max_refine_disagreement_deg=3.0)
    fu.update(noise_sigma0=0.0012, noise_sigma2=0.0019, noise_z0=0.4, block_size=512, initial_blocks=256,
              compact_below=0.25, sweep_blocks=8, morton_cell=0.05, chunk_levels=3)
    path.write_text(yaml.safe_dump({"directfusion": "0.1.0", "command": "reconstruct", "arguments": {}, "config": cfg},
                                   sort_keys=False))
    return path


def test_a_config_yaml_of_an_earlier_layout_reproduces_the_same_settings(cli, tmp_path):
    from directfusion.cli.reconstruct import load_reconstruct_config
    from directfusion.slam.system import ReconstructConfig

    old = _earlier_config_yaml(tmp_path / "config.yaml")
    assert load_reconstruct_config(old) == ReconstructConfig()
    # the command says where the options live now; a capture that needs align still stops at that
    raw = write_synthetic_capture(loop_start("d415", 3), tmp_path / "raw")
    res = cli("reconstruct", raw, "-o", tmp_path / "o", "-c", old)
    assert res.code == 1 and res.stderr.count("error:") == 1 and "directfusion align" in res.stderr
    assert "reconstruct.fusion: options of an earlier layout read in their new places: noise_sigma0 -> " \
           "depth_noise.sigma0" in " ".join(res.stderr.split())
    # an option given in its old and its new place is refused in one line naming the new place
    both = tmp_path / "both.yaml"
    both.write_text("loop:\n  max_refine_disagreement_m: 0.05\n  refine_gate:\n    max_correction_m: 0.04\n")
    res = cli("reconstruct", raw, "-o", tmp_path / "o2", "-c", both)
    err = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
    assert res.code == 1 and err == [f"error: {both}: reconstruct.loop.max_refine_disagreement_m: given twice, also as "
                                     "reconstruct.loop.refine_gate.max_correction_m (its place now); keep only "
                                     "reconstruct.loop.refine_gate.max_correction_m"]
    assert not (tmp_path / "o").exists() and not (tmp_path / "o2").exists()


@pytest.mark.slow
@pytest.mark.realdata
def test_fr1_rpy_full_system_meets_the_ate_target(tmp_path, cli):
    """200 frames of TUM fr1/rpy (the issue's criterion 1 data) with the ``tum-fr1`` preset, whose
    Kinect colour camera is a rolling shutter (25 ms readout): the back end unrolls the keyframes' ORB
    features and adds ORB + PnP keyframe constraints. Measured 11.1-12.6 mm over 6 full-system runs
    (bench/reconstruct.py; chained ORB+PnP 64 mm, Open3D 76 mm); the issue's target is 15 mm, the
    bound here leaves room for the thread interleaving of a loaded CI machine."""
    from directfusion.evaluation import EvaluationConfig, Evaluator

    data = data_path("tum_fr1_rpy")
    out = tmp_path / "o"
    res = cli("reconstruct", data, "--rig", "tum-fr1", "-o", out, "--max-frames", "200")
    assert res.code == 0, res.stderr
    st = json.loads((out / "stats.json").read_text())
    s = st["summary"]
    assert s["frames"] == 200 and s["lost"] == 0 and s["loop_closures"] >= 5
    used = yaml.safe_load((out / "config.yaml").read_text())["config"]
    assert used["features"]["readout_s"] == 0.025  # chosen for the camera, and recorded
    assert used["mapping"]["strategy"] == "rolling-shutter" and used["mapping"]["orb_neighbours"] == 4
    assert st["graph"]["edges"].get("orb", 0) >= 100
    ev = Evaluator(EvaluationConfig()).run(read_tum(out / "trajectory.tum"), read_tum(data / "groundtruth.txt"))
    assert ev.matched == 200
    assert ev.ate["rmse"] < 0.0165
    assert ev.rpe_rotation["rmse"] < 0.45


@pytest.mark.slow
@pytest.mark.realdata
def test_fr1_rpy_as_a_global_shutter_camera_has_direct_constraints_only(tmp_path, cli):
    """The same frames with the camera declared a global shutter (``features: {readout_s: 0}``):
    direct keyframe constraints only, no ORB edges; measured 22.3-23.7 mm (the tracker alone: 27.3 mm)."""
    from directfusion.evaluation import EvaluationConfig, Evaluator

    data = data_path("tum_fr1_rpy")
    cfg = tmp_path / "global.yaml"
    cfg.write_text(yaml.safe_dump({"features": {"readout_s": 0.0}}))
    out = tmp_path / "o"
    res = cli("reconstruct", data, "--rig", "tum-fr1", "-o", out, "--max-frames", "200", "--config", cfg, "--no-map")
    assert res.code == 0, res.stderr
    used = yaml.safe_load((out / "config.yaml").read_text())["config"]
    assert used["features"]["readout_s"] == 0.0 and used["mapping"]["strategy"] == "global-shutter"
    assert used["mapping"]["orb_neighbours"] == 0 and used["mapping"]["neighbours"] == 8
    st = json.loads((out / "stats.json").read_text())
    assert st["summary"]["lost"] == 0 and st["graph"]["edges"].get("orb", 0) == 0
    ev = Evaluator(EvaluationConfig()).run(read_tum(out / "trajectory.tum"), read_tum(data / "groundtruth.txt"))
    assert ev.matched == 200
    assert ev.ate["rmse"] < 0.027
    assert ev.rpe_rotation["rmse"] < 0.40


def test_identical_runs_write_byte_identical_outputs(cli, room_folder, tmp_path):
    """Issue 18 item 7: two runs of the same command on the same input write the same bytes
    (trajectory, keyframes, map, preview); stats.json and config.yaml hold times and the output
    path, so only their reproducible parts are compared."""
    outs = [tmp_path / "a", tmp_path / "b"]
    for out in outs:
        res = cli("reconstruct", room_folder, "-o", out)
        assert res.code == 0, res.stderr
    for name in ("trajectory.tum", "keyframes.tum", "map.ply", "preview.png"):
        assert (outs[0] / name).read_bytes() == (outs[1] / name).read_bytes(), name
    sa, sb = (json.loads((o / "stats.json").read_text()) for o in outs)
    keep = ("frames", "keyframes", "ok", "weak", "lost", "fused", "loop_closures", "surfels", "surfels_exported")
    assert {k: sa["summary"][k] for k in keep} == {k: sb["summary"][k] for k in keep}
    assert sa["loop_closures"] == sb["loop_closures"]
    assert [(f["index"], f["state"], f["anchor"], f["fused"]) for f in sa["frames"]] == \
        [(f["index"], f["state"], f["anchor"], f["fused"]) for f in sb["frames"]]

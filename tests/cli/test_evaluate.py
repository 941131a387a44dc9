"""``directfusion evaluate``: figures equal evo's, outputs, and every malformed input as a clean error."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from clitools import assert_clean_error, assert_unwritten, checksums, listing
from conftest import data_path

EVO = ("evo_tum_trajectories", "test", "data")


@pytest.fixture
def evo_files(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    for name in ("groundtruth", "rgbdslam", "ORB_kf_mono"):
        shutil.copy(data_path(*EVO, f"freiburg1_xyz-{name}.txt"), src / f"{name}.txt")
    return src


@pytest.mark.realdata
@pytest.mark.parametrize("name,sim3", [("rgbdslam", False), ("ORB_kf_mono", True)])
def test_evaluate_matches_evo_and_writes_json_and_plot(cli, evo_files, tmp_path, name, sim3):
    from test_evaluation import evo_reference

    out = tmp_path / "out"
    args = ["evaluate", evo_files / f"{name}.txt", "--gt", evo_files / "groundtruth.txt",
            "--json", out / "figures.json", "--plot", out / "top.png", "--delta", "1"]
    before = checksums(evo_files)
    r = cli(*args, *(["--sim3"] if sim3 else []))
    assert r.code == 0, r.stderr
    assert checksums(evo_files) == before
    ref = evo_reference(evo_files / "groundtruth.txt", evo_files / f"{name}.txt", sim3, 1)
    fig = json.loads((out / "figures.json").read_text())
    assert fig["matched_poses"] == ref["matched"]
    assert fig["alignment"] == ("sim3" if sim3 else "se3")
    for k in ("rmse", "mean", "median", "max"):
        assert abs(fig["ate_m"][k] - ref["ate"][k]) < 1e-6
        assert abs(fig["rpe_translation_m"][k] - ref["rpe_t"][k]) < 1e-6
        assert abs(fig["rpe_rotation_deg"][k] - ref["rpe_r"][k]) < 1e-6
    assert fig["config"] == {"max_diff": 0.02, "sim3": sim3, "delta": 1}
    img = cv2.imread(str(out / "top.png"))
    assert img is not None and min(img.shape[:2]) > 300
    assert sorted(listing(out)) == ["figures.json", "top.png"]  # no temporaries left
    # the summary table
    assert "ATE RMSE (m)" in r.stdout and f"{ref['ate']['rmse']:.6f}" in r.stdout
    assert "RPE rotation RMSE (deg, delta 1)" in r.stdout and f"{ref['rpe_r']['rmse']:.6f}" in r.stdout
    assert f"{ref['matched']} of" in r.stdout


GOOD = "\n".join(f"{t:.2f} {0.1 * t:.3f} {0.05 * t * t:.4f} {np.sin(t):.4f} 0 0 0 1" for t in np.arange(0, 3, 0.1)) + "\n"
BAD_TRAJECTORIES = {
    "non_numeric.txt": ("1.0 a 0 0 0 0 0 1\n", "line 1: not a number"),
    "columns.txt": ("1.0 0 0 0 0 0 1\n", "line 1: expected 8 values"),
    "nan.txt": ("1.0 nan 0 0 0 0 0 1\n", "line 1: NaN or infinite"),
    "inf.txt": ("1.0 0 0 inf 0 0 0 1\n", "line 1: NaN or infinite"),
    "quaternion.txt": ("1.0 0 0 0 0 0 0 2\n", "line 1: quaternion norm 2"),
    "zero_quaternion.txt": ("1.0 0 0 0 0 0 0 0\n", "quaternion norm 0"),
    "order.txt": ("2.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n", "line 2: timestamp 1.0 is not after"),
    "repeat.txt": ("1.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n", "line 2: timestamp"),
    "empty.txt": ("", "holds no poses"),
    "comments.txt": ("# only a comment\n\n", "holds no poses"),
    "binary.txt": (b"\x89PNG\r\n\x1a\n\xff\xfe\x00garbage", "cannot read trajectory file"),
}


@pytest.mark.parametrize("name", sorted(BAD_TRAJECTORIES))
@pytest.mark.parametrize("role", ["est", "gt"])
def test_malformed_trajectories_are_one_line_errors(cli, tmp_path, name, role):
    content, needle = BAD_TRAJECTORIES[name]
    ind = tmp_path / "in"
    ind.mkdir()
    bad = ind / name
    bad.write_bytes(content if isinstance(content, bytes) else content.encode())
    good = ind / "good.txt"
    good.write_text(GOOD)
    est, gt = (bad, good) if role == "est" else (good, bad)
    before = checksums(ind)
    out = tmp_path / "out"
    r = cli("evaluate", est, "--gt", gt, "--json", out / "f.json", "--plot", out / "p.png")
    assert_clean_error(r, str(bad), needle)
    assert checksums(ind) == before
    assert_unwritten([out / "f.json", out / "p.png"])
    assert not [p for p in listing(tmp_path) if "tmp" in p and p.startswith("out")]


def test_no_overlap_missing_files_and_bad_outputs(cli, tmp_path):
    ind = tmp_path / "in"
    ind.mkdir()
    (ind / "good.txt").write_text(GOOD)
    later = "\n".join(line.replace(line.split()[0], f"{float(line.split()[0]) + 100:.2f}", 1) for line in GOOD.splitlines())
    (ind / "later.txt").write_text(later + "\n")
    before = checksums(ind)
    out = tmp_path / "out"
    r = cli("evaluate", ind / "later.txt", "--gt", ind / "good.txt", "--json", out / "f.json")
    assert_clean_error(r, str(ind / "later.txt"), "match", "within 0.02 s")
    r = cli("evaluate", ind / "missing.txt", "--gt", ind / "good.txt", "--json", out / "f.json")
    assert_clean_error(r, str(ind / "missing.txt"), "not found")
    r = cli("evaluate", ind, "--gt", ind / "good.txt")
    assert_clean_error(r, str(ind), "cannot read")
    # outputs that would overwrite an input, or of an unknown kind
    r = cli("evaluate", ind / "good.txt", "--gt", ind / "good.txt", "--json", ind / "good.txt")
    assert_clean_error(r, "overwrite the input")
    r = cli("evaluate", ind / "good.txt", "--gt", ind / "good.txt", "--plot", out / "p.bmp", "--json", out / "f.json")
    assert_clean_error(r, "p.bmp", "unsupported plot format")
    r = cli("evaluate", ind / "good.txt", "--gt", ind / "good.txt", "--delta", "0", "--json", out / "f.json")
    assert_clean_error(r, "--delta")
    r = cli("evaluate", ind / "good.txt", "--gt", ind / "good.txt", "--delta", "100", "--json", out / "f.json")
    assert_clean_error(r, "--delta 100 leaves no pose pairs among 30")
    assert checksums(ind) == before
    assert listing(out) == []


def test_usage_errors_exit_2(cli, tmp_path):
    (tmp_path / "t.txt").write_text(GOOD)
    r = cli("evaluate", tmp_path / "t.txt")  # --gt missing
    assert r.code == 2 and "Traceback" not in r.stderr and "--gt" in r.stderr
    r = cli("evaluate", tmp_path / "t.txt", "--gt", tmp_path / "t.txt", "--delta", "one")
    assert r.code == 2


def test_identical_trajectories_evaluate_to_zero(cli, tmp_path):
    (tmp_path / "t.txt").write_text(GOOD)
    r = cli("evaluate", tmp_path / "t.txt", "--gt", tmp_path / "t.txt", "--json", tmp_path / "f.json")
    assert r.code == 0, r.stderr
    fig = json.loads((tmp_path / "f.json").read_text())
    assert fig["matched_poses"] == 30 and fig["ate_m"]["max"] < 1e-12 and fig["rpe_translation_m"]["max"] < 1e-12

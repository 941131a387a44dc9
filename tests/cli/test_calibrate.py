"""``directfusion calibrate`` end to end, and every bad input of issue 3 (criterion 5) through the CLI:
one-line errors or reported rejections with the reason, non-zero exit where nothing usable remains,
inputs byte-identical afterwards."""

import hashlib
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from directfusion.fixtures.boards import render_board_views, write_board_folders
from directfusion.geometry import so3_log
from directfusion.rig import Rig

BOARD = "checkerboard-17x12-12mm"


@pytest.fixture(scope="module")
def d415(tmp_path_factory):
    root = tmp_path_factory.mktemp("boards")
    views = render_board_views(seed=2)
    write_board_folders(root, views)
    return root, views


def _checksums(*folders):
    out = {}
    for f in folders:
        for p in sorted(Path(f).rglob("*")):
            if p.is_file():
                out[str(p)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _subset(src: Path, dst: Path, cams=("left", "rgb"), n=8) -> Path:
    for c in cams:
        (dst / c).mkdir(parents=True)
        for p in sorted((src / c).glob("*.png"))[:n]:
            shutil.copy(p, dst / c / p.name)
    return dst


def _one_line_error(r, *fragments):
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, r.stderr
    assert "Traceback" not in r.stderr
    for f in fragments:
        assert f in errors[0], errors[0]
    return errors[0]


@pytest.mark.slow
def test_calibrate_the_synthetic_d415(cli, d415, tmp_path):
    root, views = d415
    before = _checksums(root)
    out = tmp_path / "out" / "rig.yaml"
    r = cli("calibrate", "--board", BOARD, "--camera", f"left={root / 'left'}", "--camera", f"right={root / 'right'}",
            "--camera", f"rgb={root / 'rgb'}", "-o", out, "--export", "opencv", "--export", "orbslam2", "--export", "mrcal")
    assert r.code == 0, r.stderr
    assert _checksums(root) == before
    rig = Rig.load(out)
    truth = views.rig
    for c in ("left", "right", "rgb"):
        k, t = rig.intrinsics(c), truth.intrinsics(c)
        assert abs(k.fx / t.fx - 1) < 1e-3 and abs(k.cx - t.cx) < 1.0
        assert rig.cameras[c].calibration["views"] == 12
    for c in ("right", "rgb"):
        assert np.linalg.norm(rig.T_ref_cam[c][:3, 3] - truth.T_ref_cam[c][:3, 3]) < 0.3e-3
        assert np.degrees(np.linalg.norm(so3_log(rig.T_ref_cam[c][:3, :3] @ truth.T_ref_cam[c][:3, :3].T))) < 0.05
    rep = out.parent / "rig_report"
    for name in ("report.json", "report.md", "config.yaml", "residuals_per_view.png", "residuals_left.png", "coverage_rgb.png"):
        assert (rep / name).is_file(), name
    assert yaml.safe_load((rep / "config.yaml").read_text())["command"] == "calibrate"
    for name in ("rig.opencv.yaml", "rig.orbslam2-stereo.yaml", "rig.orbslam2-rgbd.yaml", "rig.left.cameramodel"):
        assert (out.parent / name).is_file(), name
    assert "T_left_right: t mm" in r.stdout and "joint RMS px" in r.stdout


@pytest.mark.slow
def test_glob_sources_pair_by_the_wildcard_part(cli, d415, tmp_path):
    """OpenCV-sample style: left01.png / right01.png in one folder, given as quoted globs."""
    root, _ = d415
    flat = tmp_path / "flat"
    flat.mkdir()
    for c in ("left", "right"):
        for p in sorted((root / c).glob("*.png"))[:6]:
            shutil.copy(p, flat / f"{c}{p.stem[-2:]}.png")
    out = tmp_path / "rig.yaml"
    r = cli("calibrate", "--board", BOARD, "--camera", f"left={flat}/left*.png", "--camera", f"right={flat}/right*.png", "-o", out)
    assert r.code == 0, r.stderr
    rep = yaml.safe_load((tmp_path / "rig_report" / "report.json").read_text())
    assert rep["extrinsics"]["T_left_right"]["paired_views"] == ["00", "01", "02", "03", "04", "05"]
    assert "only 6 usable views" in r.stderr


@pytest.mark.slow
def test_no_board_in_any_image(cli, tmp_path):
    for c in ("left", "rgb"):
        (tmp_path / c).mkdir()
        for k in range(2):
            img = np.random.default_rng(k).integers(0, 255, (480, 640), dtype=np.uint8)
            cv2.imwrite(str(tmp_path / c / f"v{k}.png"), img)
    before = _checksums(tmp_path)
    r = cli("calibrate", "--board", BOARD, "--camera", f"left={tmp_path / 'left'}", "--camera", f"rgb={tmp_path / 'rgb'}",
            "-o", tmp_path / "out" / "rig.yaml")
    assert r.code == 1
    _one_line_error(r, "camera left: no usable 17x12 board in any of the 2 images")
    assert not (tmp_path / "out" / "rig.yaml").exists()
    assert {k: v for k, v in _checksums(tmp_path).items() if "/out/" not in k} == before


@pytest.mark.slow
def test_wrong_board_size_names_the_size_seen(cli, d415, tmp_path):
    root, _ = d415
    data = _subset(root, tmp_path / "in", n=2)
    before = _checksums(data)
    r = cli("calibrate", "--board", "18x13@0.012", "--camera", f"left={data / 'left'}", "--camera", f"rgb={data / 'rgb'}",
            "-o", tmp_path / "rig.yaml")
    assert r.code == 1
    _one_line_error(r, "no usable 18x13 board", "the images show a 17x12 board", "inner corners are one fewer than squares")
    assert _checksums(data) == before and not (tmp_path / "rig.yaml").exists()


@pytest.mark.slow
def test_mixed_resolutions_and_unreadable_images_are_rejected_with_the_reason(cli, d415, tmp_path):
    root, _ = d415
    data = _subset(root, tmp_path / "in", n=8)
    small = cv2.resize(cv2.imread(str(data / "left" / "view03.png"), cv2.IMREAD_UNCHANGED), (320, 240))
    cv2.imwrite(str(data / "left" / "view03.png"), small)
    good = (data / "rgb" / "view05.png").read_bytes()
    (data / "rgb" / "view05.png").write_bytes(good[: len(good) // 2])  # truncated
    before = _checksums(data)
    out = tmp_path / "rig.yaml"
    r = cli("calibrate", "--board", BOARD, "--camera", f"left={data / 'left'}", "--camera", f"rgb={data / 'rgb'}", "-o", out)
    assert r.code == 0, r.stderr
    assert "rejected left view03: image is 320x240, the other images of camera left are 640x480" in r.stderr
    assert "rejected rgb view05: unreadable: truncated PNG" in r.stderr
    rep = yaml.safe_load((tmp_path / "rig_report" / "report.json").read_text())
    stages = {(x["camera"], x["key"]): x["stage"] for x in rep["rejections"]}
    assert stages == {("left", "view03"): "size", ("rgb", "view05"): "detection"}
    assert Rig.load(out).cameras["left"].calibration["views"] == 7
    assert _checksums(data) == before


@pytest.mark.slow
def test_empty_folder(cli, d415, tmp_path):
    root, _ = d415
    (tmp_path / "empty").mkdir()
    r = cli("calibrate", "--board", BOARD, "--camera", f"left={root / 'left'}", "--camera", f"rgb={tmp_path / 'empty'}",
            "-o", tmp_path / "rig.yaml")
    assert r.code == 1
    _one_line_error(r, "camera rgb: folder is empty", str(tmp_path / "empty"))
    r = cli("calibrate", "--board", BOARD, "--camera", f"left={tmp_path / 'nope'}", "-o", tmp_path / "rig.yaml")
    assert r.code == 1
    _one_line_error(r, "camera left: folder not found")


@pytest.mark.slow
def test_no_common_stems(cli, d415, tmp_path):
    root, _ = d415
    data = _subset(root, tmp_path / "in", n=5)
    for p in sorted((data / "rgb").glob("*.png")):
        p.rename(p.with_name("rgb_" + p.name))
    before = _checksums(data)
    r = cli("calibrate", "--board", BOARD, "--camera", f"left={data / 'left'}", "--camera", f"rgb={data / 'rgb'}",
            "-o", tmp_path / "rig.yaml")
    assert r.code == 1
    _one_line_error(r, "no common stems between camera(s) rgb and left")
    assert _checksums(data) == before and not (tmp_path / "rig.yaml").exists()


@pytest.mark.slow
def test_usage_errors(cli, d415, tmp_path):
    root, _ = d415
    r = cli("calibrate", "--board", BOARD, "--camera", str(root / "left"), "-o", tmp_path / "rig.yaml")
    assert r.code == 1
    _one_line_error(r, "expected NAME=FOLDER")
    r = cli("calibrate", "--board", BOARD, "--camera", f"left={root / 'left'}", "-o", tmp_path / "rig.yaml", "--export", "kalibr")
    assert r.code == 2 and "unknown format 'kalibr'" in r.stderr
    r = cli("calibrate", "--board", "9x6", "--camera", f"left={root / 'left'}", "-o", tmp_path / "rig.yaml")
    assert r.code == 1
    _one_line_error(r, "unknown board '9x6'")
    r = cli("calibrate", "--board", BOARD, "--camera", f"left={root / 'left'}", "-o", root / "left" / "rig.yaml")
    assert r.code == 1
    _one_line_error(r, "inside the input folder")

"""``directfusion info``: the real captures, and every bad input as a clean one-line error."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from clitools import assert_clean_error, checksums, listing
from conftest import ROOT, data_path
from directfusion.camera import Intrinsics
from directfusion.fixtures.realsense import RecordingWriter, write_recording
from directfusion.io.atomic import atomic_write_text
from directfusion.io.images import write_color, write_depth
from directfusion.rig import Rig

BAG = ("realsense_d435_bag", "unit-tests", "resources", "single_depth_color_640x480.bag")


def info_json(cli, *args):
    r = cli("info", *args, "--json")
    assert r.code == 0, r.stderr
    return json.loads(r.stdout)


@pytest.mark.realdata
def test_info_tum_fr1_rpy(cli):
    folder = data_path("tum_fr1_rpy")
    before = checksums(folder / "rgbd_assoc.txt", folder / "rgb.txt", folder / "depth.txt")
    r = cli("info", folder, "--rig", "tum-fr1")
    assert r.code == 0, r.stderr
    out = r.stdout
    assert "│ frames " in out and " 200 │" in out
    assert "640x480" in out and "5000 units/m" in out
    d = info_json(cli, folder, "--rig", "tum-fr1")
    c = d["capture"]
    assert c["frames"] == 200 and c["color"] == c["depth"] == "640x480"
    assert c["depth_units_per_m"] == pytest.approx(5000) and c["registered"] is True
    assert 0.69 < c["first_frame_valid_depth_fraction"] < 0.73
    assert d["rig"]["cameras"]["rgb"]["fx"] == 517.306408
    assert checksums(folder / "rgbd_assoc.txt", folder / "rgb.txt", folder / "depth.txt") == before


@pytest.mark.realdata
def test_info_d435_bag_reports_the_calibration_json(cli):
    cal = json.loads(data_path("realsense_d435_bag", "derived", "calibration.json").read_text())
    d = info_json(cli, data_path(*BAG))
    cams = d["rig"]["cameras"]
    for cam, key in (("depth", "depth_intrinsics"), ("color", "color_intrinsics")):
        ref = cal[key]
        assert cams[cam]["size"] == f"{ref['width']}x{ref['height']}"
        assert [cams[cam][k] for k in ("fx", "fy", "cx", "cy")] == [ref["fx"], ref["fy"], ref["ppx"], ref["ppy"]]
        assert cams[cam]["distortion"] == "brown_conrady" and cams[cam]["coeffs"] == ref["coeffs"]
    # the depth camera's pose in the colour camera is the depth->colour extrinsic
    assert cams["depth"]["T_color_depth"]["translation_m"] == cal["depth_to_color"]["translation_m"]
    R = np.array(cal["depth_to_color"]["rotation_col_major"]).reshape(3, 3).T
    angle = np.degrees(np.arccos((np.trace(R) - 1) / 2))
    assert cams["depth"]["T_color_depth"]["rotation_deg"] == pytest.approx(angle, abs=1e-4)  # float32 matrix
    assert d["capture"]["depth_scale_m_per_unit"] == cal["depth_scale_m_per_unit"]
    assert d["capture"]["device"] == "Intel RealSense D435" and d["capture"]["frames"] == 1
    r = cli("info", data_path(*BAG))
    assert r.code == 0 and "613.204" in r.stdout and "390.431" in r.stdout and "t=(14.31, 0.60, 0.61) mm" in r.stdout


def test_info_on_rigs_and_presets(cli, tmp_path):
    d = info_json(cli, "d415-paper")
    assert set(d["rig"]["cameras"]) == {"left", "right", "rgb"}
    assert d["rig"]["cameras"]["right"]["T_left_right"]["translation_m"] == pytest.approx([0.0550154, 0, 0])
    atomic_write_text(tmp_path / "my_rig.yaml", small_rig().to_yaml())
    d = info_json(cli, tmp_path / "my_rig.yaml")
    assert d["rig"]["cameras"]["rgb"]["size"] == "32x24"
    r = cli("info", "tum-fr2")
    assert r.code == 0 and "520.909" in r.stdout


# -- bad input through the CLI -----------------------------------------------------------------------
def small_rig():
    return Rig({"rgb": Intrinsics(32, 24, 30.0, 30.0, 15.5, 11.5)}, "rgb", "rgb", 1 / 5000, name="small")


def make_tum(folder, n=3):
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    rl, dl = [], []
    for i in range(n):
        t = 10 + i / 30
        write_color(folder / f"rgb/{i}.png", np.full((24, 32, 3), 9 * i, np.uint8))
        write_depth(folder / f"depth/{i}.png", np.full((24, 32), 5000 + i, np.uint16))
        rl.append(f"{t:.6f} rgb/{i}.png")
        dl.append(f"{t + 0.002:.6f} depth/{i}.png")
    (folder / "rgb.txt").write_text("# freiburg1\n" + "\n".join(rl) + "\n")
    (folder / "depth.txt").write_text("# freiburg1\n" + "\n".join(dl) + "\n")
    atomic_write_text(folder.parent / "rig.yaml", small_rig().to_yaml())
    return folder


def _break_tum(t: Path, what: str) -> Path:
    """Damage a small TUM folder; return the file the error must name."""
    if what == "missing listed file":
        (t / "rgb" / "0.png").unlink()
        return t
    if what == "truncated png":
        p = t / "depth" / "0.png"
        p.write_bytes(p.read_bytes()[:50])
    elif what == "zero-byte png":
        p = t / "rgb" / "0.png"
        p.write_bytes(b"")
    elif what == "garbage png":
        p = t / "rgb" / "0.png"
        p.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100) + b"IEND\xaeB`\x82")
    elif what == "8-bit depth":
        p = t / "depth" / "0.png"
        cv2.imwrite(str(p), np.ones((24, 32), np.uint8))
    elif what == "16-bit colour":
        p = t / "rgb" / "0.png"
        cv2.imwrite(str(p), np.ones((24, 32, 3), np.uint16))
    elif what == "depth of the wrong size":
        p = t / "depth" / "0.png"
        write_depth(p, np.ones((12, 16), np.uint16))
    elif what == "colour and depth of different sizes":
        p = t / "rgb" / "0.png"
        write_color(p, np.ones((48, 64, 3), np.uint8))
    else:
        raise AssertionError(what)
    return p


TUM_CASES = {
    "missing listed file": "file rgb/0.png listed in the index is missing",
    "truncated png": "truncated PNG",
    "zero-byte png": "empty file (0 bytes)",
    "garbage png": "not a readable image",
    "8-bit depth": "is an 8-bit image, expected 16-bit depth",
    "16-bit colour": "is a 16-bit image, expected 8-bit colour",
    "depth of the wrong size": "depth image is 16x12, expected 32x24",
    "colour and depth of different sizes": "colour image is 64x48, expected 32x24",
}


@pytest.mark.parametrize("case", sorted(TUM_CASES))
def test_bad_tum_folders(cli, tmp_path, case):
    t = make_tum(tmp_path / "tum")
    named = _break_tum(t, case)
    before, files = checksums(tmp_path), listing(tmp_path)
    r = cli("info", t, "--rig", tmp_path / "rig.yaml")
    assert_clean_error(r, str(named), TUM_CASES[case])
    assert checksums(tmp_path) == before and listing(tmp_path) == files  # nothing changed, nothing written
    assert r.stdout == ""


def test_check_decodes_every_frame(cli, tmp_path):
    t = make_tum(tmp_path / "tum", n=4)
    d = info_json(cli, t, "--rig", tmp_path / "rig.yaml", "--check")
    assert d["capture"]["frames_checked"] == 4
    p = t / "depth" / "2.png"
    p.write_bytes(p.read_bytes()[:40])  # a corrupt frame in the middle
    before = checksums(tmp_path)
    assert cli("info", t, "--rig", tmp_path / "rig.yaml").code == 0  # only the first frame is decoded
    r = cli("info", t, "--rig", tmp_path / "rig.yaml", "--check")
    assert_clean_error(r, str(p), "truncated PNG")
    assert checksums(tmp_path) == before


def test_missing_empty_and_unknown_inputs(cli, tmp_path):
    (tmp_path / "empty").mkdir()
    assert_clean_error(cli("info", tmp_path / "missing"), str(tmp_path / "missing"), "capture not found")
    assert_clean_error(cli("info", tmp_path / "empty"), str(tmp_path / "empty"), "folder is empty")
    t = make_tum(tmp_path / "tum")
    assert_clean_error(cli("info", t, "--rig", "tum-fr9"), "unknown rig preset 'tum-fr9'")
    assert_clean_error(cli("info", "kinect-v1"), "unknown rig preset 'kinect-v1'")


RIG_CASES = {
    "not yaml": ("schema: [oops\n", "not valid YAML at line"),
    "unknown version": ("schema: directfusion.rig/7\n", "schema: unsupported version 'directfusion.rig/7'"),
    "no version": ("name: x\n", "schema: missing"),
    "not a mapping": ("- 1\n", "not a rig file"),
    "bad field": (None, "cameras.rgb.fx: must be positive, got -30.0"),
}


@pytest.mark.parametrize("case", sorted(RIG_CASES))
def test_bad_rig_files(cli, tmp_path, case):
    text, msg = RIG_CASES[case]
    t = make_tum(tmp_path / "tum")
    rig = tmp_path / "rig.yaml"
    if text is None:
        rig.write_text(rig.read_text().replace("fx: 30.0", "fx: -30.0"))
    else:
        rig.write_text(text)
    before = checksums(tmp_path)
    assert_clean_error(cli("info", t, "--rig", rig), str(rig), msg)  # as a capture's rig
    assert_clean_error(cli("info", rig), str(rig), msg)  # on its own
    assert checksums(tmp_path) == before


def test_bad_recordings(cli, tmp_path):
    intr = Intrinsics(32, 24, 30.0, 30.0, 15.5, 11.5)
    no_depth = tmp_path / "no_depth.db3"
    with RecordingWriter(no_depth, intr, intr, with_depth=False) as w:
        w.color(0.0, np.zeros((24, 32, 3), np.uint8), 0)
    good = write_recording(tmp_path / "good.db3", [(0.0, np.zeros((24, 32, 3), np.uint8), np.ones((24, 32), np.uint16))], intr, intr)
    data = good.read_bytes()
    (tmp_path / "truncated.db3").write_bytes(data[: len(data) // 3])
    (tmp_path / "text.bag").write_text("not a bag\n")
    before, files = checksums(tmp_path), listing(tmp_path)
    r = cli("info", no_depth, "--json")  # a recording without depth is described, not refused
    assert r.code == 0, r.stderr
    assert json.loads(r.stdout)["capture"]["depth"].startswith("none (no depth (Z16) stream")
    assert_clean_error(cli("info", tmp_path / "truncated.db3"), "truncated.db3", "corrupt recording")
    assert_clean_error(cli("info", tmp_path / "text.bag"), "text.bag", "not a readable RealSense recording")
    assert_clean_error(cli("info", good, "--rig", "d415-paper"), "good.db3", "colour camera is 640x480 but the recording's colour stream is 32x24")
    assert checksums(tmp_path) == before and listing(tmp_path) == files
    assert cli("info", good).code == 0


def test_usage_errors(cli):
    r = cli("info")
    assert r.code == 2 and "Missing argument" in r.stderr and "Traceback" not in r.stderr
    r = cli("nosuchcommand")
    assert r.code == 2 and "No such command" in r.stderr


def _entry_point() -> Path:
    for p in (ROOT / ".venv" / "bin" / "directfusion", Path(sys.executable).parent / "directfusion"):
        if p.is_file():
            return p
    pytest.fail("the directfusion entry point is not installed in .venv/bin (pip install -e .)")


@pytest.mark.slow
def test_the_installed_entry_point(tmp_path):
    exe = _entry_point()
    t = make_tum(tmp_path / "tum")
    env = dict(os.environ, DIRECTFUSION_NO_PROGRESS="1")
    ok = subprocess.run([str(exe), "info", str(t), "--rig", str(tmp_path / "rig.yaml"), "--json"],
                        capture_output=True, text=True, env=env, timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["capture"]["frames"] == 3
    (t / "depth" / "0.png").write_bytes(b"")
    bad = subprocess.run([str(exe), "info", str(t), "--rig", str(tmp_path / "rig.yaml")],
                         capture_output=True, text=True, env=env, timeout=120)
    assert bad.returncode == 1 and bad.stdout == ""
    lines = bad.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "empty file (0 bytes)" in lines[0]
    assert "Traceback" not in bad.stderr
    dbg = subprocess.run([str(exe), "--debug", "info", str(t), "--rig", str(tmp_path / "rig.yaml")],
                         capture_output=True, text=True, env=env, timeout=120)
    assert dbg.returncode == 1 and "Traceback" in dbg.stderr  # --debug shows it
    ver = subprocess.run([str(exe), "--version"], capture_output=True, text=True, timeout=60)
    assert ver.returncode == 0 and ver.stdout.startswith("directfusion ")


def test_info_on_a_board_recording_without_depth(cli, tmp_path):
    """A realsense-viewer board recording (emitter off): two infrared streams and colour, no depth.
    ``info`` lists the streams, formats, frame counts and the factory calibration of all three."""
    from directfusion.fixtures.boards import synthetic_d415_rig

    rig = synthetic_d415_rig()
    L, R, C = rig.intrinsics("left"), rig.intrinsics("right"), rig.intrinsics("rgb")
    path = tmp_path / "board.db3"
    with RecordingWriter(path, L, C, rig.T("rgb", "left"), infrared=[(L, np.eye(4)), (R, rig.T("right", "left"))],
                         with_depth=False) as w:
        for n in range(4):
            w.infrared(1, n / 30, np.zeros((480, 640), np.uint8), n)
            w.infrared(2, n / 30, np.zeros((480, 640), np.uint8), n)
            w.color(n / 30, np.zeros((480, 640, 3), np.uint8), n)
    before = checksums(tmp_path)
    d = info_json(cli, path)
    c = d["capture"]
    assert c["frames"] == 0 and c["depth"].startswith("none")
    assert c["recorded_infrared_frames"] == c["recorded_infrared2_frames"] == c["recorded_color_frames"] == 4
    assert c["stream infrared"].startswith("infrared 1 y8 640x480@30: 4 frames")
    cams = d["rig"]["cameras"]
    assert set(cams) == {"color", "infrared", "infrared2"} and d["rig"]["depth_camera"] == "infrared"
    t = np.array(cams["infrared2"]["T_color_infrared2"]["translation_m"]) - np.array(cams["infrared"]["T_color_infrared"]["translation_m"])
    np.testing.assert_allclose(t, rig.T("rgb", "right")[:3, 3] - rig.T("rgb", "left")[:3, 3], atol=1e-6)
    r = cli("info", path)
    assert r.code == 0 and "infrared2" in r.stdout
    assert checksums(tmp_path) == before

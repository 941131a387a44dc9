"""``calibrate --recording``: board recordings written through ``rs.software_device`` (faster than
real time) from a three-camera rig of known intrinsics, distortion and extrinsics; the board moves
through poses, some frames blurred, some partly out of view."""

from __future__ import annotations

import json

import numpy as np
import pytest

from clitools import assert_clean_error, checksums
from directfusion.calib.board import load_board
from directfusion.calib.selection import Candidate, SelectionConfig, edge_sharpness, select_views
from directfusion.fixtures.boards import board_motion, motion_blur, project_corners, render_board_image, synthetic_d415_rig
from directfusion.fixtures.realsense import RecordingWriter, write_board_recording
from directfusion.geometry import inv_T, rotation_angle_deg
from directfusion.rig import Rig

BOARD = "checkerboard-17x12-12mm"


@pytest.fixture(scope="session")
def motion():
    return board_motion(frames=36, key_poses=12, seed=1)


@pytest.fixture(scope="session")
def recording(motion, tmp_path_factory):
    return write_board_recording(tmp_path_factory.mktemp("boardrec") / "board.db3", motion)


def _errors(rig: Rig, truth: Rig) -> dict[str, float]:
    out = {"focal_pct": 0.0, "rot_deg": 0.0}
    for c in rig.cameras:
        a, t = rig.intrinsics(c), truth.intrinsics(c)
        out["focal_pct"] = max(out["focal_pct"], abs(a.fx / t.fx - 1) * 100, abs(a.fy / t.fy - 1) * 100)
    for c in rig.cameras:
        if c == rig.reference:
            continue
        Ta, Tb = rig.T("left", c), truth.T("left", c)
        out[f"{c}_translation_mm"] = float(np.linalg.norm(Ta[:3, 3] - Tb[:3, 3]) * 1000)
        out[f"{c}_baseline_mm"] = float(abs(np.linalg.norm(Ta[:3, 3]) - np.linalg.norm(Tb[:3, 3])) * 1000)
        out["rot_deg"] = max(out["rot_deg"], float(rotation_angle_deg(Ta[:3, :3] @ Tb[:3, :3].T)))
    return out


def test_calibrate_from_a_board_recording(cli, motion, recording, tmp_path):
    before = checksums(recording)
    r = cli("calibrate", "--board", BOARD, "--recording", recording, "-o", tmp_path / "rig.yaml", "--no-plots")
    assert r.code == 0, r.stderr
    assert checksums(recording) == before
    rig = Rig.load(tmp_path / "rig.yaml")
    assert list(rig.cameras) == ["left", "right", "rgb"] and rig.reference == "left" and rig.color_camera == "rgb"
    e = _errors(rig, motion.rig)
    assert e["focal_pct"] < 0.2 and e["right_baseline_mm"] < 0.3 and e["rgb_translation_mm"] < 0.5 and e["rot_deg"] < 0.1, e
    rep = json.loads((tmp_path / "rig_report" / "report.json").read_text())
    sel = rep["recording"]["selection"]
    assert len(sel["chosen"]) == 12 and all(rep["cameras"][c]["views_used"] == 12 for c in rig.cameras)
    chosen = {int(k[1:]) for k in sel["chosen"]}
    assert not chosen & set(np.flatnonzero(motion.blurred)) and not chosen & set(np.flatnonzero(motion.partial))
    for f in np.flatnonzero(motion.partial):
        assert "board not seen whole" in sel["rejected"][f"f{f:06d}"]
    reasons = set(sel["rejected"].values())
    assert any(r.startswith("blurred") for r in reasons) and any(r.startswith(("not needed", "duplicate")) for r in reasons)
    assert len(sel["chosen"]) + len(sel["rejected"]) == 36
    assert set(sel["coverage"]["left"]) == {"X", "Y", "size", "skew"} and sel["coverage"]["left"]["size"] > 0.5
    fac = rep["recording"]["factory"]  # the recording's factory calibration is the truth here
    assert abs(fac["cameras"]["rgb"]["diff_px"]["fx"]) < 1.0
    assert fac["extrinsics"]["T_left_right"]["factory_baseline_mm"] == pytest.approx(55.0154, abs=1e-3)
    md = (tmp_path / "rig_report" / "report.md").read_text()
    assert "## Views chosen from the recording" in md and "## Ours beside the factory calibration" in md
    assert "chosen frames" in r.stdout and "ours - factory" in r.stdout


def test_one_camera_recording_calibrates_that_camera(cli, motion, tmp_path):
    path = write_board_recording(tmp_path / "left.db3", board_motion(frames=12, key_poses=6, seed=2), cameras=("left",))
    r = cli("calibrate", "--board", BOARD, "--recording", path, "-o", tmp_path / "rig.yaml", "--no-plots", "--views", "6")
    assert r.code == 0, r.stderr
    rig = Rig.load(tmp_path / "rig.yaml")
    assert list(rig.cameras) == ["left"]
    assert abs(rig.intrinsics("left").fx / motion.rig.intrinsics("left").fx - 1) < 0.005


@pytest.fixture(scope="session")
def small_recording(tmp_path_factory):
    """Six frames, left and rgb only: what the bad-input cases start from."""
    m = board_motion(frames=6, key_poses=3, seed=6)
    return write_board_recording(tmp_path_factory.mktemp("smallrec") / "small.db3", m, cameras=("left", "rgb"))


def test_bad_recordings(cli, small_recording, tmp_path):
    recording = small_recording
    rig = synthetic_d415_rig()
    blank = tmp_path / "blank.db3"
    with RecordingWriter(blank, rig.intrinsics("left"), rig.intrinsics("rgb"), rig.T("rgb", "left"),
                         infrared=[(rig.intrinsics("left"), np.eye(4))], with_depth=False) as w:
        for n in range(4):
            w.infrared(1, n / 30, np.full((480, 640), 60, np.uint8), n)
            w.color(n / 30, np.full((480, 640, 3), 90, np.uint8), n)
    data = recording.read_bytes()
    (tmp_path / "truncated.db3").write_bytes(data[: len(data) // 3])
    (tmp_path / "text.bag").write_text("not a bag\n")
    before = checksums(tmp_path, recording)
    out = tmp_path / "out" / "rig.yaml"
    assert_clean_error(cli("calibrate", "--board", BOARD, "--recording", blank, "-o", out), "blank.db3", "no usable view",
                       "0 of 4 left frames")
    assert_clean_error(cli("calibrate", "--board", "16x12@0.012", "--recording", recording, "-o", out), "small.db3",
                       "the frames show a 17x12 board: wrong --board")
    assert_clean_error(cli("calibrate", "--board", BOARD, "--recording", tmp_path / "truncated.db3", "-o", out), "truncated.db3")
    assert_clean_error(cli("calibrate", "--board", BOARD, "--recording", tmp_path / "text.bag", "-o", out), "text.bag")
    assert_clean_error(cli("calibrate", "--board", BOARD, "--recording", tmp_path / "none.db3", "-o", out), "recording not found")
    assert checksums(tmp_path, recording) == before
    assert not out.exists()


def test_selection_rejects_blur_duplicates_and_partial_views():
    """Selection alone, on exact corners (no rendering): duplicates are never chosen twice, the
    blurred frame is named, partial views are reasons, the spread covers the poses."""
    m = board_motion(frames=24, key_poses=8, seed=4)
    board = m.board
    cams = ["left", "rgb"]
    corners = project_corners(m.rig, board, m.T_ref_board, cams)
    sizes = {c: (640, 480) for c in cams}
    cands = []
    for f in range(24):
        cs = {c: corners[c][f] for c in cams}
        inside = all(np.all((cs[c] >= 0) & (cs[c] < [640, 480])) for c in cams)
        sharp = {c: (0.2 if f == 5 else 1.0) for c in cams}
        cands.append(Candidate(f"f{f:06d}", f / 30, cs if inside else {c: None for c in cams}, sharp,
                               {c: None if inside else "no board found" for c in cams}))
    sel = select_views(cands, cams, sizes, board, SelectionConfig(views=6))
    assert len(sel.chosen) == 6 and "f000005" not in sel.chosen
    assert sel.rejected["f000005"].startswith("blurred (left: edge sharpness 20%")
    for f in np.flatnonzero(m.partial):
        assert "board not seen whole" in sel.rejected[f"f{f:06d}"]
    poses = [m.T_ref_board[int(k[1:])] for k in sel.chosen]
    for i in range(len(poses)):
        for j in range(i):
            assert np.linalg.norm(poses[i][:3, 3] - poses[j][:3, 3]) > 1e-3 or \
                rotation_angle_deg(poses[i][:3, :3] @ poses[j][:3, :3].T) > 0.1
    # held frames repeat a pose: asking for every frame stops at the distinct ones
    sel = select_views(cands, cams, sizes, board, SelectionConfig(views=24))
    assert len(sel.chosen) < 24 and any(r.startswith("duplicate") for r in sel.rejected.values())


def test_edge_sharpness_sees_motion_blur():
    board = load_board(BOARD)
    m = board_motion(frames=3, key_poses=3, seed=5)
    cam = m.rig.intrinsics("left")
    T = inv_T(m.rig.T_ref_cam["left"]) @ m.T_ref_board[0]
    img = render_board_image(cam, board, T, noise=1.5, blur=0.5)
    c = project_corners(m.rig, board, m.T_ref_board[:1], ["left"])["left"][0]
    s = edge_sharpness(img, c, board)
    for angle in (0, 45, 90, 130):
        assert edge_sharpness(motion_blur(img, 9, angle), c, board) < 0.6 * s
    assert edge_sharpness(img, c, board) == pytest.approx(s)


@pytest.mark.longrun
def test_120_frame_recording_accuracy(cli, tmp_path):
    """The issue's figure: 4 s (120 frames), 12 views per camera, focal < 0.2 %, baseline < 0.3 mm,
    colour translation < 0.5 mm, rotations < 0.1 deg (also measured by ``bench/calibrate.py --recording``).
    Opt-in (``-m longrun``, the slowest case CI had): CI checks the same bounds on 12 views chosen
    from a 36-frame recording with blurred and partial frames (test_calibrate_from_a_board_recording)."""
    m = board_motion(frames=120, seed=0)
    path = write_board_recording(tmp_path / "board120.db3", m)
    r = cli("calibrate", "--board", BOARD, "--recording", path, "-o", tmp_path / "rig.yaml", "--no-plots")
    assert r.code == 0, r.stderr
    e = _errors(Rig.load(tmp_path / "rig.yaml"), m.rig)
    assert e["focal_pct"] < 0.2 and e["right_baseline_mm"] < 0.3 and e["rgb_translation_mm"] < 0.5 and e["rot_deg"] < 0.1, e

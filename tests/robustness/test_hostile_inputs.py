"""Hostile inputs beyond YAML (issue 18, items 4, 5, 8): sizes and scales bounded before use, copies
of one calibration view refused, paths the system refuses reported as the user's.

Cases that cost time or memory before the fix run through :func:`run_bounded` (a subprocess whose
CPU time and peak memory are measured: a 1.1 MB PNG claiming 20000x20000 cost 2.4 GB and 10-25 s,
``target 9999x9999@0.00001`` and 8000x6000 calibration images minutes); the others in-process.
Every case: exit 1, one ``error: <file>: <problem>`` line, inputs byte-identical.
"""

from __future__ import annotations

import os
import shutil

import cv2
import numpy as np
import pytest

from robustness.bounded import assert_clean_error, run_bounded, tree_digest
from robustness.corpus import png_claiming


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


# -- item 4 / 8: image headers ----------------------------------------------------------------------
def test_png_header_claiming_60000_squared_fails_fast(pristine, tmp_path):
    """(20000x20000 in every capture reader: fault ``png-header-huge`` of the matrix.)"""
    side = 60000
    cap = _copy(pristine.capture, tmp_path / "in" / "capture")
    bad = cap / "color" / "000003.png"
    bad.write_bytes(png_claiming(side, side))
    before = tree_digest(tmp_path / "in", pristine.root)
    res = run_bounded(("track", cap, "-o", tmp_path / "out"), tmp_path / "cwd")
    assert_clean_error(res, str(bad), f"{side}x{side}")
    assert tree_digest(tmp_path / "in", pristine.root) == before


def test_calibration_image_header_is_bounded_before_decoding(pristine, tmp_path):
    """``calibrate`` reads images of any size (no rig yet): the header alone says 60000² is too big."""
    if pristine.board is None:
        pytest.skip(pristine.unavailable["board"])
    boards = _copy(pristine.board, tmp_path / "in" / "rgb")
    for p in sorted(boards.iterdir()):
        p.write_bytes(png_claiming(60000, 60000, payload=200_000))
    before = tree_digest(tmp_path / "in")
    res = run_bounded(("calibrate", "--board", "9x6@0.025", "--camera", f"rgb={boards}", "-o", tmp_path / "rig.yaml"),
                      tmp_path / "cwd")
    assert_clean_error(res, str(boards), "60000x60000", "longer than")
    assert tree_digest(tmp_path / "in") == before


def test_calibrate_on_48_megapixel_images_is_refused_quickly(pristine, tmp_path):
    """8000x6000 images (real ones, not just a header) ran for minutes; refused from the header."""
    if pristine.board is None:
        pytest.skip(pristine.unavailable["board"])
    src = cv2.imread(str(sorted(pristine.board.iterdir())[0]), cv2.IMREAD_GRAYSCALE)
    big = cv2.resize(src, (8000, 6000), interpolation=cv2.INTER_NEAREST)
    ok, buf = cv2.imencode(".png", big, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    assert ok
    d = tmp_path / "in" / "big"
    d.mkdir(parents=True)
    for i in range(4):
        (d / f"view{i:02d}.png").write_bytes(buf.tobytes())
    before = tree_digest(tmp_path / "in")
    res = run_bounded(("calibrate", "--board", "9x6@0.025", "--camera", f"rgb={d}", "-o", tmp_path / "rig.yaml"),
                      tmp_path / "cwd")
    assert_clean_error(res, str(d), "8000x6000", "megapixels")
    assert tree_digest(tmp_path / "in") == before


@pytest.mark.parametrize("ext", [".png", ".jpg", ".bmp", ".tif", ".pgm", ".ppm"])
def test_image_size_reads_the_header_of_every_format_calibrate_takes(tmp_path, ext):
    from directfusion.io.images import image_size

    img = np.random.default_rng(1).integers(0, 255, (37, 53, 1 if ext == ".pgm" else 3), dtype=np.uint8)
    ok, buf = cv2.imencode(ext, img)
    assert ok
    assert image_size(buf.tobytes()) == (53, 37)


def test_image_size_refuses_what_it_cannot_read():
    from directfusion.errors import ImageError
    from directfusion.io.images import image_size

    with pytest.raises(ImageError, match="unsupported format"):
        image_size(b"GIF89a" + bytes(100))
    with pytest.raises(ImageError, match="no frame header"):
        image_size(b"\xff\xd8\xff\xd9")


# -- item 8: rigs whose numbers are out of any camera's range -----------------------------------------
@pytest.mark.parametrize("old,new,needles", [
    ("  rgb:\n    width: 160\n    height: 120", "  rgb:\n    width: 100000\n    height: 100000",
     ("cameras.rgb", "100000x100000", "longer than")),
    ("depth_scale: 0.001", "depth_scale: 1e-300", ("depth_scale", "1e-300", "outside")),
    ("fx: 154.10225", "fx: 1e-300", ("cameras.rgb.fx", "1e-300", "not a focal length")),
    ("fx: 154.10225", "fx: 1e300", ("cameras.rgb.fx", "not a focal length")),
    ("cx: 76.903", "cx: 1e300", ("cameras.rgb.cx", "outside the image")),
])
def test_rig_values_out_of_range(pristine, tmp_path, cli, old, new, needles):
    text = pristine.rig.read_text()
    assert old in text
    rig = tmp_path / "rig.yaml"
    rig.write_text(text.replace(old, new, 1))
    assert_clean_error(cli("info", rig), str(rig), *needles)
    assert_clean_error(cli("track", pristine.capture, "--rig", rig, "-o", tmp_path / "out"), str(rig), *needles)
    assert not (tmp_path / "out").exists()


def test_rig_of_100000_squared_pixels_is_not_a_memory_error(pristine, tmp_path):
    text = pristine.rig.read_text().replace("width: 160\n    height: 120", "width: 100000\n    height: 100000")
    rig = tmp_path / "rig.yaml"
    rig.write_text(text)
    res = run_bounded(("track", pristine.capture, "--rig", rig, "-o", tmp_path / "out"), tmp_path / "cwd")
    assert_clean_error(res, str(rig), "100000x100000")


# -- item 4 / 8: boards ---------------------------------------------------------------------------------
@pytest.mark.parametrize("spec,needle", [
    ("2x2@0.025", "cols: 2 inner corners"),
    ("9x6@1e-300", "square size 1e-300 m is outside 1 mm to 1 m"),
    ("9x6@1e300", "square size 1e+300 m is outside"),
    ("9999x9999@0.00001", "cols: 9999 inner corners"),
    ("9x6@25", "did you mean 25mm?"),
])
def test_board_specs_out_of_range(pristine, tmp_path, cli, spec, needle):
    """In a subprocess for the board that ran for minutes (bounded CPU time and memory), in-process else."""
    if pristine.board is None:
        pytest.skip(pristine.unavailable["board"])
    before = tree_digest(pristine.root)

    def run(*argv):
        return run_bounded(argv, tmp_path / "cwd") if spec.startswith("9999") else cli(*argv)

    assert_clean_error(run("calibrate", "--board", spec, "--camera", f"rgb={pristine.board}", "-o", tmp_path / "rig.yaml"),
                       needle)
    assert_clean_error(run("target", spec, "-o", tmp_path / "board.pdf"), needle)
    assert tree_digest(pristine.root) == before
    assert not (tmp_path / "rig.yaml").exists() and not (tmp_path / "board.pdf").exists()


def test_board_file_of_2x2_names_the_file(pristine, tmp_path, cli):
    if pristine.board is None:
        pytest.skip(pristine.unavailable["board"])
    b = tmp_path / "board.yaml"
    b.write_text("schema: directfusion.board/1\ntype: checkerboard\ninner_corners: {cols: 2, rows: 2}\nsquare_m: 0.025\n")
    res = cli("calibrate", "--board", b, "--camera", f"rgb={pristine.board}", "-o", tmp_path / "rig.yaml")
    assert_clean_error(res, str(b), "cols: 2 inner corners")


# -- item 5: calibration views that determine nothing -----------------------------------------------------
def test_one_image_copied_twelve_times_is_refused(pristine, tmp_path, cli):
    """Before: exit 0, fx 331.6 ± 924.4 against a truth of 616 (and only a coverage warning)."""
    if pristine.board is None:
        pytest.skip(pristine.unavailable["board"])
    d = tmp_path / "in" / "copies"
    d.mkdir(parents=True)
    src = sorted(pristine.board.iterdir())[0]
    for i in range(12):
        shutil.copyfile(src, d / f"view{i:02d}.png")
    before = tree_digest(tmp_path / "in")
    res = cli("calibrate", "--board", "9x6@0.025", "--camera", f"rgb={d}", "-o", tmp_path / "rig.yaml")
    assert_clean_error(res, str(d), "only 1 usable view", "11 more image(s) repeat one of them")
    assert not (tmp_path / "rig.yaml").exists()
    assert tree_digest(tmp_path / "in") == before


def test_repeated_views_are_found_and_distinct_ones_kept():
    from directfusion.calib.observations import repeated_views

    rng = np.random.default_rng(3)
    a, b = rng.uniform(0, 640, (54, 2)), rng.uniform(0, 640, (54, 2))
    views = {"v0": a, "v1": a + 0.1, "v2": b, "v3": a + np.array([0.6, 0.0]), "v4": b.copy()}
    rep = repeated_views(views)
    assert set(rep) == {"v1", "v4"}
    assert rep["v1"][0] == "v0" and rep["v4"][0] == "v2"


@pytest.mark.parametrize("tilt_deg,refused", [(0.0, True), (2.0, True), (20.0, False)])
def test_views_that_do_not_determine_the_focal_length_are_refused(tilt_deg, refused):
    """Twelve distinct views of a board held face-on (parallel planes: Zhang's degenerate case)
    give a focal length of any value with a huge uncertainty; tilted views pin it down."""
    from directfusion.calib.board import Board
    from directfusion.calib.pipeline import calibrate_observations
    from directfusion.camera import Intrinsics
    from directfusion.errors import CalibrationError
    from directfusion.geometry import so3_exp

    k, board, rng = Intrinsics(640, 480, 600, 600, 320, 240), Board(9, 6, 0.025), np.random.default_rng(0)
    views = {}
    for i in range(12):
        R = so3_exp(np.radians(tilt_deg) * rng.uniform(-1, 1, 3) * [1, 1, 0] + [0, 0, rng.uniform(-0.3, 0.3)])
        t = np.array([rng.uniform(-0.15, 0.05), rng.uniform(-0.1, 0.02), rng.uniform(0.5, 0.9)])
        views[f"v{i:02d}"] = k.project(board.object_points() @ R.T + t) + rng.normal(0, 0.1, (board.n_corners, 2))
    if refused:
        with pytest.raises(CalibrationError, match="do not determine the focal length"):
            calibrate_observations({"rgb": ((640, 480), views)}, board)
    else:
        res = calibrate_observations({"rgb": ((640, 480), views)}, board)
        assert abs(res.cameras["rgb"].intrinsics.fx - 600) < 10


# -- item 8: paths the system refuses ------------------------------------------------------------------------
def test_output_that_is_a_symlink_loop(pristine, tmp_path, cli):
    loop = tmp_path / "loop"
    os.symlink(loop, loop)
    for out in (loop, loop / "sub"):
        assert_clean_error(cli("track", pristine.capture, "-o", out), str(out), "symlink loop")
    assert_clean_error(cli("evaluate", pristine.estimate, "--gt", pristine.trajectory, "--json", loop / "ate.json"), "symlink loop")


@pytest.mark.parametrize("where", ["name", "path"])
def test_names_and_paths_too_long(pristine, tmp_path, cli, where):
    long = tmp_path / ("x" * 300) if where == "name" else tmp_path.joinpath(*["y" * 200] * 25)
    line = assert_clean_error(cli("track", pristine.capture, "-o", long), "too long")
    assert line.startswith(f"error: {str(long)[:200]}")
    assert_clean_error(cli("info", long), "too long")
    assert_clean_error(cli("track", long, "-o", tmp_path / "out"), "too long")
    assert not (tmp_path / "out").exists()


def _unreadable(kind: str, pristine, base):
    """``(argv, path made mode 000)`` of one unreadable-input case."""
    base.mkdir(parents=True)
    if kind == "recording":
        if pristine.recording_db3 is None:
            pytest.skip(pristine.unavailable["recording_db3"])
        target = base / "rec.db3"
        shutil.copyfile(pristine.recording_db3, target)
        return ("info", target), target
    if kind == "board folder":
        if pristine.board is None:
            pytest.skip(pristine.unavailable["board"])
        target = _copy(pristine.board, base / "rgb")
        return ("calibrate", "--board", "9x6@0.025", "--camera", f"rgb={target}", "-o", base.parent / "rig.yaml"), target
    src, rel = {"capture folder": (pristine.capture, ""), "frames.txt": (pristine.capture, "frames.txt"),
                "capture.yaml": (pristine.capture, "capture.yaml"), "tum rgb.txt": (pristine.tum, "rgb.txt")}[kind]
    cap = _copy(src, base / "cap")
    return ("track", cap, "-o", base.parent / "out"), cap / rel if rel else cap


@pytest.mark.parametrize("kind", ["capture folder", "frames.txt", "capture.yaml", "tum rgb.txt", "recording",
                                  "board folder"])
def test_unreadable_inputs_are_input_errors(pristine, tmp_path, kind):
    """Mode 000 (run without root's override of file modes): exit 1 naming the file, not exit 3."""
    from robustness.bounded import can_drop_dac

    if not can_drop_dac():
        pytest.skip("root without setpriv: a mode-000 file stays readable")
    argv, target = _unreadable(kind, pristine, tmp_path / "in")
    before, mode = tree_digest(tmp_path / "in"), target.stat().st_mode & 0o7777
    target.chmod(0)
    try:
        res = run_bounded(argv, tmp_path / "cwd", drop_dac=True)
    finally:
        target.chmod(mode)
    line = assert_clean_error(res, str(target))
    assert "ermission denied" in line, line
    assert tree_digest(tmp_path / "in") == before
    assert not (tmp_path / "out").exists() and not (tmp_path / "rig.yaml").exists()


# -- item 5: a lost frame is reported, not given an invented pose --------------------------------------
def _blank(cap, indices, which=("depth",)):
    for i in indices:
        for k in which:
            f = cap / k / f"{i:06d}.png"
            img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            assert cv2.imwrite(str(f), np.zeros_like(img))


@pytest.mark.parametrize("command", ["track", "reconstruct"])
def test_all_zero_depth_writes_no_identity_poses(pristine, tmp_path, cli, command):
    """Before: exit 0 and a pose (the identity) for every frame, none of which was tracked."""
    cap = _copy(pristine.capture, tmp_path / "in" / "capture")
    _blank(cap, range(len(list((cap / "depth").iterdir()))))
    before = tree_digest(tmp_path / "in")
    res = cli(command, cap, "-o", tmp_path / "out")
    assert res.code == 1, res.stderr
    assert res.stderr.strip().splitlines()[-1].startswith(f"error: {cap}: no frame could be tracked: all 6 frames were lost")
    assert not (tmp_path / "out" / "trajectory.tum").exists()
    partial = tmp_path / "out" / "trajectory.partial.tum"  # reconstruct keeps what a failed run has
    assert not partial.exists() or not [ln for ln in partial.read_text().splitlines() if not ln.startswith("#")]
    assert tree_digest(tmp_path / "in") == before


def test_lost_frames_are_reported_not_given_a_pose(pristine, tmp_path, cli):
    import json

    from directfusion.io.trajectory import read_tum

    cap = _copy(pristine.capture, tmp_path / "in" / "capture")
    _blank(cap, (2, 3), ("depth", "color"))  # nothing to align: black and without depth
    res = cli("track", cap, "-o", tmp_path / "out")
    assert res.code == 0, res.stderr
    warning = [ln for ln in res.stderr.splitlines() if ln.startswith("WARNING")]
    assert len(warning) == 1 and f"{cap}: 2 of 6 frames lost" in warning[0], res.stderr
    frames = json.loads((tmp_path / "out" / "stats.json").read_text())["frames"]
    lost = {round(f["timestamp"], 6) for f in frames if f["state"] == "lost"}
    assert len(lost) == 2
    traj = read_tum(tmp_path / "out" / "trajectory.tum")
    assert len(traj) == 4 and not lost & {round(t, 6) for t in traj.timestamps}


# -- item 8: config values null or [0, 0, 0] ------------------------------------------------------------
@pytest.mark.parametrize("text,needles", [
    ("levels: null\n", ("tracker.levels: expected an integer", "got null")),
    ("levels: [0, 0, 0]\n", ("tracker.levels: expected an integer", "got [0, 0, 0]")),
    ("min_depth: null\n", ("tracker.min_depth: expected a number", "got null")),
    ("max_depth: [0, 0, 0]\n", ("tracker.max_depth: expected a number", "got [0, 0, 0]")),
    ("iterations: null\n", ("tracker.iterations: expected a list", "got null")),
    ("iterations: [0, 0, 0]\n", ("no pyramid level to align on",)),
    ("points_per_level: [0, 0, 0]\n", ("no pyramid level to align on",)),
])
def test_tracker_config_values_null_or_zeros(pristine, tmp_path, cli, text, needles):
    cfg = tmp_path / "config.yaml"
    cfg.write_text(text)
    assert_clean_error(cli("track", pristine.capture, "-o", tmp_path / "out", "--config", cfg), str(cfg), *needles)
    assert not (tmp_path / "out").exists()

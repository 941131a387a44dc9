"""Numeric command-line options are checked before any work (issue 18, leftover of items 8 and 10).

``calibrate --depth-scale 1e-300`` was refused only after the board had been detected in every
image, by the rig it was about to write, and the message named no option (``depth_scale: ...``);
``demo --seed -5`` was an internal error (exit 3), ``demo --frames 100000000000`` a MemoryError after
23 s. Every case here: exit 1 within seconds, one line ``error: --option: <problem>``, nothing
written, even where the inputs do not exist (the option is checked first, so it cannot be their
fault that is reported).
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import pytest

MISSING = "/nonexistent/input"


def _cases():
    cal = ["calibrate", "--board", "9x6@0.025", "--camera", f"rgb={MISSING}", "-o", "{out}/rig.yaml"]
    for v in ("1e-300", "0", "-1", "nan", "inf", "1e300", "2"):
        yield pytest.param(cal + ["--depth-scale", v], "--depth-scale", id=f"calibrate-depth-scale-{v}")
    yield pytest.param(cal + ["--workers", "-1"], "--workers", id="calibrate-workers--1")
    yield pytest.param(cal + ["--detector", "zz"], "--detector", id="calibrate-detector")
    yield pytest.param(cal + ["--fix", "zz"], "--fix", id="calibrate-fix")
    for v in ("-5", str(2**32), "9" * 30):
        yield pytest.param(["demo", "-o", "{out}/demo", "--seed", v], "--seed", id=f"demo-seed-{v[:6]}")
    yield pytest.param(["demo", "-o", "{out}/demo", "--frames", "100000000000"], "--frames", id="demo-frames-huge")
    for v in ("0", "-1", "nan", "1e-300", "2"):
        yield pytest.param(["mesh", MISSING, "-o", "{out}/m.ply", "--voxel", v], "--voxel", id=f"mesh-voxel-{v}")
    for v in ("0", "-1", "nan"):
        yield pytest.param(["evaluate", MISSING, "--gt", MISSING, "--max-diff", v], "--max-diff", id=f"evaluate-max-diff-{v}")
    for v in ("0", "-3"):
        yield pytest.param(["evaluate", MISSING, "--gt", MISSING, "--delta", v], "--delta", id=f"evaluate-delta-{v}")


@pytest.mark.parametrize("argv, option", list(_cases()))
def test_a_bad_numeric_option_is_refused_first_naming_it(argv, option, tmp_path, cli):
    out = tmp_path / "out"
    t0 = time.perf_counter()
    res = cli(*[a.replace("{out}", str(out)) for a in argv])
    assert time.perf_counter() - t0 < 10
    assert res.code == 1, (res.code, res.stderr)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"error: {option}"), res.stderr
    assert MISSING not in lines[0]  # the option, not the (missing) input, is reported
    assert not out.exists()


@pytest.fixture(scope="module")
def image_folder(pristine, tmp_path_factory):
    """The pristine capture as a plain image folder (colour/ and depth/ only), which takes --fps and --depth-scale."""
    dst = tmp_path_factory.mktemp("imgs") / "imgs"
    for sub in ("color", "depth"):
        shutil.copytree(pristine.capture / sub, dst / sub)
    return dst


@pytest.mark.parametrize("command", ["track", "reconstruct", "fuse", "align", "info"])
@pytest.mark.parametrize("option, value", [("--depth-scale", "1e-300"), ("--depth-scale", "nan"), ("--fps", "0"),
                                           ("--fps", "1e300")])
def test_capture_options_are_checked_on_opening(command, option, value, image_folder, pristine, tmp_path, cli):
    """``--fps`` and ``--depth-scale`` are checked when the capture is opened, before any frame is read."""
    out = tmp_path / "out"
    argv = {"track": ["track", image_folder, "--rig", pristine.rig, "-o", out],
            "reconstruct": ["reconstruct", image_folder, "--rig", pristine.rig, "-o", out],
            "fuse": ["fuse", image_folder, "--rig", pristine.rig, "--trajectory", pristine.trajectory, "-o", out],
            "align": ["align", image_folder, "--rig", pristine.rig, "-o", out, "-j", "1"],
            "info": ["info", image_folder, "--rig", pristine.rig]}[command]
    res = cli(*argv, option, value)
    assert res.code == 1, (res.code, res.stderr)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and f"{option}:" in lines[0], res.stderr
    assert not out.exists()


def test_calibrate_depth_scale_is_refused_before_detection(pristine, tmp_path, cli):
    """With real board images the option is still refused first: no detection, no report folder."""
    if pristine.board is None:
        pytest.skip(pristine.unavailable.get("board", "no board images"))
    out = tmp_path / "rig.yaml"
    res = cli("calibrate", "--board", "9x6@0.025", "--camera", f"rgb={pristine.board}", "-o", out,
              "--depth-scale", "1e-300")
    assert res.code == 1
    assert res.stderr.strip() == "error: --depth-scale: expected a number in [1e-06, 1], got 1e-300", res.stderr
    assert list(Path(tmp_path).iterdir()) == []

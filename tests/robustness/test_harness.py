"""The harness catches what it must: fake commands that break each promise are flagged.

A reliability suite that cannot fail proves nothing; here each check is shown to fire on a command
that misbehaves in exactly that way, and the sandboxes (injected ENOSPC, full and read-only tmpfs)
are shown to produce the real error conditions.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

from robustness.corpus import Sandbox, fault_by_name
from robustness.harness import (
    Case,
    CliResult,
    Command,
    Variant,
    can_unshare,
    enospc_after,
    run_case,
    run_subprocess,
    tree_state,
    validate_file,
    validate_tree,
)

CAPTURE_CMD = Command("fake", (Variant("", ("fake", "{capture}", "-o", "{out}")),), markers=("{out}/done.txt",))
FILE_CMD = Command("fakefile", (Variant("", ("fakefile", "{trajectory}", "--json", "{out_file:json}")),),
                   markers=("{out_file}",))


def _case(cmd, fault_name):
    f = fault_by_name(fault_name)
    var = cmd.variants[0]
    from robustness.corpus import PLACEHOLDER_KINDS

    target = next(p for p, _ in var.placeholders if PLACEHOLDER_KINDS[p] in f.kinds)
    return Case(cmd, var, f, target)


def _good_error(args):
    """What a correct command prints for the png-truncated fault."""
    capture = Path(args[1])
    bad = capture / "color" / "000002.png"
    return CliResult(1, "", f"error: {bad}: truncated PNG (100 bytes, no IEND chunk)\n")


def test_a_correct_command_passes(pristine, tmp_path):
    oc = run_case(_case(CAPTURE_CMD, "png-truncated"), pristine, tmp_path / "c", runner=lambda *a: _good_error(a),
                  in_process=True)
    assert oc.passed, oc.violations
    assert oc.result == "error" and oc.code == 1


@pytest.mark.parametrize("misbehaviour, expected", [
    ("modify-input", "input modified"),
    ("traceback", "traceback in the output"),
    ("internal", "internal error"),
    ("exit0", "exit 0 on bad input"),
    ("vague", "does not name the file"),
    ("wrong-problem", "does not state the problem"),
    ("two-errors", "expected one 'error:' line"),
    ("multiline", "not the last line"),
    ("noise", "other output on stderr"),
    ("tmp-left", "temporary files left"),
    ("half-file", "invalid output"),
    ("marker", "completion marker"),
    ("cwd", "working directory"),
    ("wrote-on-open", "files were written"),
    ("escapes", "escaped the CLI's main()"),
])
def test_each_broken_promise_is_flagged(pristine, tmp_path, misbehaviour, expected):
    fault = "png-truncated" if misbehaviour != "wrote-on-open" else "capture-yaml-corrupt"

    def runner(*args):
        capture, out = Path(args[1]), Path(args[3])
        good = _good_error(args)
        if misbehaviour == "wrote-on-open":
            out.mkdir(parents=True)
            (out / "config.yaml").write_text("a: 1\n")
            return CliResult(1, "", f"error: {capture / 'capture.yaml'}: cannot parse: bad\n")
        if misbehaviour == "escapes":
            raise SystemExit(2)
        if misbehaviour == "modify-input":
            (capture / "frames.txt").write_text("# rewritten\n")
            return good
        if misbehaviour == "traceback":
            return CliResult(1, "", "Traceback (most recent call last):\n  File x\nValueError: boom\n" + good.stderr)
        if misbehaviour == "internal":
            return CliResult(3, "", "error: internal error (ValueError: boom); rerun with --debug\n")
        if misbehaviour == "exit0":
            return CliResult(0, "done\n", "")
        if misbehaviour == "vague":
            return CliResult(1, "", "error: truncated PNG somewhere\n")
        if misbehaviour == "wrong-problem":
            return CliResult(1, "", f"error: {capture}/color/000002.png: something went wrong\n")
        if misbehaviour == "two-errors":
            return CliResult(1, "", good.stderr + good.stderr)
        if misbehaviour == "multiline":
            return CliResult(1, "", good.stderr + "  (while reading frame 2)\n")
        if misbehaviour == "noise":
            return CliResult(1, "", "libpng error: bad adaptive filter value\n" + good.stderr)
        out.mkdir(parents=True)
        if misbehaviour == "tmp-left":
            (out / ".tmp-000000.png.abc").write_bytes(b"\x89PNG")
        elif misbehaviour == "half-file":
            data = (pristine.capture / "color" / "000000.png").read_bytes()
            (out / "000000.png").write_bytes(data[: len(data) // 3])
        elif misbehaviour == "marker":
            (out / "done.txt").write_text("complete\n")
        elif misbehaviour == "cwd":
            Path("stray.txt").write_text("oops\n")
        return good

    oc = run_case(_case(CAPTURE_CMD, fault), pristine, tmp_path / "c", runner=runner, in_process=True)
    assert not oc.passed
    assert any(expected in v for v in oc.violations), oc.violations


def test_skip_policy_needs_a_warning_naming_the_file(pristine, tmp_path):
    cmd = Command("fakeskip", CAPTURE_CMD.variants, frame_faults="skip-or-error", markers=("{out}/done.txt",))

    def runner(warn):
        def run(*args):
            out = Path(args[3])
            out.mkdir(parents=True)
            (out / "done.txt").write_text("complete\n")
            msg = f"warning: frame 2 skipped: {Path(args[1]) / 'color' / '000002.png'}: truncated PNG\n" if warn else ""
            return CliResult(0, "", msg)
        return run

    ok = run_case(Case(cmd, cmd.variants[0], fault_by_name("png-truncated"), "capture"), pristine, tmp_path / "a",
                  runner=runner(True), in_process=True)
    assert ok.passed and ok.result == "skip", ok.violations
    silent = run_case(Case(cmd, cmd.variants[0], fault_by_name("png-truncated"), "capture"), pristine, tmp_path / "b",
                      runner=runner(False), in_process=True)
    assert any("silent hole" in v for v in silent.violations)


def test_output_faults_repoint_the_output(pristine, tmp_path):
    seen = {}

    def runner(*args):
        seen["out"] = Path(args[3])
        return CliResult(1, "", f"error: {args[3]}: output folder is inside the input {args[1]}; choose a folder outside it\n")

    oc = run_case(_case(CAPTURE_CMD, "out-inside-input"), pristine, tmp_path / "c", runner=runner)
    assert oc.passed, oc.violations
    assert seen["out"].parent.name == "capture"


def test_validate_file(tmp_path, pristine):
    from directfusion.io.ply import SurfelCloud, write_surfel_ply

    rng = np.random.default_rng(0)
    cloud = SurfelCloud(rng.random((5, 3), dtype=np.float32), rng.random((5, 3), dtype=np.float32),
                        rng.integers(0, 255, (5, 3), dtype=np.uint8), np.ones(5, np.float32), np.ones(5, np.float32))
    write_surfel_ply(tmp_path / "map.ply", cloud)
    assert validate_file(tmp_path / "map.ply") is None
    data = (tmp_path / "map.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[:-7])
    assert "PLY body" in validate_file(tmp_path / "cut.ply")
    png = (pristine.capture / "color" / "000000.png").read_bytes()
    (tmp_path / "a.png").write_bytes(png[:100])
    assert validate_file(tmp_path / "a.png")
    (tmp_path / "a.json").write_text('{"a": ')
    assert validate_file(tmp_path / "a.json")
    (tmp_path / "t.tum").write_text("0 0 0 0 0 0 0 2\n")
    assert "quaternion" in validate_file(tmp_path / "t.tum")
    assert validate_tree(pristine.capture) == []


def test_tree_state_sees_every_change(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "f").write_bytes(b"1")
    s0 = tree_state(tmp_path)
    (tmp_path / "a" / "f").write_bytes(b"2")
    s1 = tree_state(tmp_path)
    (tmp_path / "b").mkdir()
    s2 = tree_state(tmp_path)
    assert s0 != s1 and set(s2) - set(s1) == {"b"}


def test_injected_enospc_reaches_the_product_as_a_clean_error(tmp_path):
    from directfusion.errors import OutputError
    from directfusion.io.atomic import atomic_write_bytes

    (tmp_path / "disk").mkdir()
    with enospc_after(tmp_path / "disk", 100):
        atomic_write_bytes(tmp_path / "elsewhere.bin", b"x" * 1000)  # other filesystems are not full
        atomic_write_bytes(tmp_path / "disk" / "small.bin", b"x" * 60)
        with pytest.raises(OutputError, match="no space left on device"):
            atomic_write_bytes(tmp_path / "disk" / "big.bin", b"x" * 1000)
    assert (tmp_path / "elsewhere.bin").stat().st_size == 1000
    assert sorted(p.name for p in (tmp_path / "disk").iterdir()) == ["small.bin"]  # no .tmp-* left


_WRITER = """
import sys
from pathlib import Path
from directfusion.errors import DirectFusionError
from directfusion.io.atomic import atomic_write_bytes, prepare_output_dir
try:
    out = prepare_output_dir(sys.argv[1])
    for i in range(4):
        atomic_write_bytes(out / f"part{i}.bin", bytes(20000))
except DirectFusionError as e:
    print(f"error: {e}", file=sys.stderr)
    sys.exit(1)
"""


@pytest.mark.skipif(not can_unshare(), reason="no private mount namespace (unshare -rm) on this machine")
@pytest.mark.parametrize("mode, problem", [("full", "no space left on device"),
                                           ("readonly-mount", "permission denied (read-only")])
def test_tmpfs_sandboxes_give_real_errors(tmp_path, mode, problem):
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    (tmp_path / "cwd").mkdir()
    res = run_subprocess([str(mnt / "out")], tmp_path / "cwd", Sandbox(mode, mnt), tmp_path,
                         timeout=60, base=[sys.executable, "-c", _WRITER])
    assert res.code == 1, res.stderr
    assert problem in res.stderr
    assert not (tmp_path / ".observed").exists()
    left = sorted(str(p.relative_to(mnt)) for p in mnt.rglob("*"))
    assert all(not Path(p).name.startswith(".tmp-") for p in left), left
    if mode == "readonly-mount":
        assert left == []


@pytest.mark.skipif(os.geteuid() != 0, reason="only as root: chmod stops writes for other users")
def test_root_ignores_chmod_hence_the_mount_sandbox(tmp_path):
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o555)
    try:
        (d / "x").write_text("root writes anyway\n")
        assert (d / "x").exists()
    finally:
        d.chmod(0o755)

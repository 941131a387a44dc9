"""Messages, exit codes and file modes (issue 18 item 10, the output side and unreadable inputs).

* outputs get the permissions of any new file (``0666`` less the umask), not ``0600``;
* an unreadable ``--config`` or trajectory is an input error (exit 1, ``error: <file>: <problem>``),
  not a usage error (exit 2);
* an index naming files in a ``depth/`` of mode 000 reports them "not readable", not "missing";
* an error a stage raises without a file names the command's input.

Unreadable files need a process without the capabilities that let root read anything
(``CAP_DAC_OVERRIDE``, ``CAP_DAC_READ_SEARCH``): as root the CLI runs in a subprocess that drops
them from its bounding set before ``exec`` (``prctl(PR_CAPBSET_DROP)``); as another user, chmod
alone does it.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import stat
import subprocess
import time
from pathlib import Path

import pytest

from clitools import checksums
from robustness.harness import _child_env, subprocess_argv

PR_CAPBSET_DROP = 24
CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH = 1, 2


def _drop_read_override() -> None:  # runs in the child between fork and exec
    if os.geteuid() == 0:
        libc = ctypes.CDLL(None, use_errno=True)
        for cap in (CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH):
            if libc.prctl(PR_CAPBSET_DROP, cap, 0, 0, 0) != 0:
                raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP)")


def _run_unprivileged(argv: list, cwd: Path) -> subprocess.CompletedProcess:
    t0 = time.perf_counter()
    res = subprocess.run([*subprocess_argv(), *map(str, argv)], cwd=cwd, env=_child_env(), capture_output=True,
                         text=True, timeout=120, preexec_fn=_drop_read_override)
    res.seconds = time.perf_counter() - t0  # type: ignore[attr-defined]
    return res


@pytest.fixture
def unreadable_works(tmp_path):
    probe = tmp_path / "probe"
    probe.write_text("x")
    probe.chmod(0)
    try:
        r = subprocess.run(["cat", str(probe)], capture_output=True, preexec_fn=_drop_read_override)
    except OSError as e:
        pytest.skip(f"cannot drop the read capabilities here: {e}")
    finally:
        probe.chmod(0o644)
    if r.returncode == 0:
        pytest.skip("a mode-000 file is readable here even without CAP_DAC_OVERRIDE")


def _one_error(res, *needles: str, code: int = 1) -> str:
    assert res.returncode == code, (res.returncode, res.stderr[-800:])
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


@pytest.mark.parametrize("umask", [0o022, 0o027, 0o077])
def test_outputs_follow_the_umask(umask, pristine, tmp_path, cli):
    out = tmp_path / "out"
    old = os.umask(umask)
    try:
        res = cli("track", pristine.capture, "-o", out)
    finally:
        os.umask(old)
    assert res.code == 0, res.stderr
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in out.iterdir() if p.is_file()}
    assert modes and set(modes.values()) == {0o666 & ~umask}, {k: oct(v) for k, v in modes.items()}


@pytest.mark.parametrize("which", ["track --config", "reconstruct --config", "fuse --trajectory", "fuse --config",
                                   "evaluate EST", "evaluate --gt"])
def test_an_unreadable_config_or_trajectory_is_an_input_error(which, pristine, tmp_path, unreadable_works):
    cfg = tmp_path / "options.yaml"
    cfg.write_text("{}\n")
    traj = tmp_path / "trajectory.tum"
    shutil.copy(pristine.trajectory, traj)
    out = tmp_path / "out"
    argv = {
        "track --config": (["track", pristine.capture, "-o", out, "--config", cfg], cfg),
        "reconstruct --config": (["reconstruct", pristine.capture, "-o", out, "--config", cfg], cfg),
        "fuse --trajectory": (["fuse", pristine.capture, "--trajectory", traj, "-o", out], traj),
        "fuse --config": (["fuse", pristine.capture, "--trajectory", traj, "-o", out, "--config", cfg], cfg),
        "evaluate EST": (["evaluate", traj, "--gt", pristine.trajectory], traj),
        "evaluate --gt": (["evaluate", pristine.estimate, "--gt", traj], traj),
    }[which]
    args, bad = argv
    bad.chmod(0)
    try:
        res = _run_unprivileged(args, tmp_path)
    finally:
        bad.chmod(0o644)
    assert "permission denied" in _one_error(res, f"error: {bad}: ").lower()
    assert not out.exists()
    assert res.seconds < 60  # bounded (the 15 s budget is for an idle 2-core machine; imports dominate)


def test_a_mode_000_depth_folder_is_not_readable_not_missing(pristine, tmp_path, unreadable_works):
    cap = tmp_path / "capture"
    shutil.copytree(pristine.capture, cap)
    before = checksums(cap)
    (cap / "depth").chmod(0)
    try:
        for argv in (["info", cap], ["track", cap, "-o", tmp_path / "out"]):
            res = _run_unprivileged(argv, tmp_path)
            msg = _one_error(res, str(cap), "depth/000000.png", "not readable")
            assert "missing" not in msg
    finally:
        (cap / "depth").chmod(0o755)
    assert checksums(cap) == before and not (tmp_path / "out").exists()


def test_stage_errors_name_the_input(pristine, tmp_path, cli):
    """An error raised deep in a stage without a file (here: no frame can be fused) names the capture."""
    from directfusion.io.trajectory import Trajectory, read_tum, write_tum

    gt = read_tum(pristine.trajectory)
    far = tmp_path / "elsewhere.tum"  # poses at other times: nothing of the capture matches them
    write_tum(far, Trajectory(gt.timestamps + 1000.0, gt.poses))
    res = cli("fuse", pristine.capture, "--trajectory", far, "-o", tmp_path / "out")
    assert res.code == 1, res.stderr
    line = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")][-1]
    assert str(pristine.capture) in line or str(far) in line, line

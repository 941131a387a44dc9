"""Messages, exit codes and file modes (issue 18 item 10, the output side and unreadable inputs).

* outputs get the permissions of any new file (``0666`` less the umask), not ``0600``;
* an unreadable ``--config`` or trajectory is an input error (exit 1, ``error: <file>: <problem>``),
  not a usage error (exit 2);
* an index naming files in a ``depth/`` of mode 000 reports them "not readable", not "missing";
* an error a stage raises without a file names the command's input.

* ``evaluate`` on huge coordinates gives finite figures or exit 1 naming the file, never ATE inf
  with exit 0, and no numpy warning reaches stderr; 40 000 poses are evaluated within the bounds.

Unreadable files need a process without the capabilities that let root read anything: the CLI
runs through :func:`robustness.bounded.run_bounded` with ``drop_dac=True``.
"""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
from pathlib import Path

import numpy as np
import pytest

from clitools import checksums
from robustness.bounded import assert_clean_error, can_drop_dac, run_bounded, tree_digest


@pytest.fixture
def unreadable_works(tmp_path):
    if not can_drop_dac():
        pytest.skip("cannot drop root's file-access override here (no setpriv)")
    probe = tmp_path / "probe.yaml"
    probe.write_text("x")
    probe.chmod(0)
    drop = ["setpriv", "--bounding-set=-dac_override,-dac_read_search"] if os.geteuid() == 0 else []
    try:
        res = subprocess.run([*drop, "cat", str(probe)], capture_output=True)
    finally:
        probe.chmod(0o644)
    if res.returncode == 0:
        pytest.skip("a mode-000 file is readable here even without CAP_DAC_OVERRIDE")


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
        res = run_bounded(args, tmp_path, drop_dac=True)
    finally:
        bad.chmod(0o644)
    assert "permission denied" in assert_clean_error(res, f"error: {bad}: ").lower()
    assert not out.exists()


def test_a_mode_000_depth_folder_is_not_readable_not_missing(pristine, tmp_path, unreadable_works):
    cap = tmp_path / "capture"
    shutil.copytree(pristine.capture, cap)
    before = checksums(cap)
    (cap / "depth").chmod(0)
    try:
        for argv in (["info", cap], ["track", cap, "-o", tmp_path / "out"]):
            res = run_bounded(argv, tmp_path, drop_dac=True)
            msg = assert_clean_error(res, str(cap), "depth/000000.png", "not readable")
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


def _write_tum(path: Path, t: np.ndarray, p: np.ndarray, q: np.ndarray) -> Path:
    path.write_text("".join(f"{a!r} {x!r} {y!r} {z!r} {qx!r} {qy!r} {qz!r} {qw!r}\n"
                            for a, (x, y, z), (qx, qy, qz, qw) in zip(t.tolist(), p.tolist(), q.tolist())))
    return path


@pytest.mark.parametrize("scale", [1e150, 1e200, 1e300])
def test_evaluate_on_huge_coordinates_is_finite_or_an_error(scale, tmp_path):
    """Squares of such coordinates overflow: figures are computed without them, or refused (exit 1)."""
    rng = np.random.default_rng(1)
    n = 50
    t = np.arange(n) / 30.0
    p = rng.uniform(-1, 1, (n, 3)) * scale
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    gt = _write_tum(tmp_path / "gt.tum", t, p, q)
    est = _write_tum(tmp_path / "est.tum", t, p + rng.normal(size=(n, 3)) * scale * 1e-3, q)
    before = tree_digest(gt, est)
    res = run_bounded(["evaluate", est, "--gt", gt, "--json", tmp_path / "e.json"], tmp_path)
    assert tree_digest(gt, est) == before
    if res.code == 0:
        assert res.stderr.strip() == "", res.stderr  # no numpy warning
        import json

        doc = json.loads((tmp_path / "e.json").read_text())
        ate = doc["ate_m"]["rmse"]
        assert np.isfinite(ate) and 0 < ate < scale * 1e-2, ate  # the noise, not the spread
        assert all(np.isfinite(v) for v in doc["rpe_translation_m"].values())
    else:
        assert_clean_error(res, "too large")
        assert not (tmp_path / "e.json").exists()


def test_evaluate_40k_poses_within_the_bounds(tmp_path):
    """A 22-minute trajectory at 30 Hz: parsed and evaluated as arrays (it took 25 s line by line)."""
    rng = np.random.default_rng(2)
    n = 40_000
    t = np.arange(n) / 30.0
    p = np.cumsum(rng.normal(size=(n, 3)) * 0.01, axis=0)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    gt = _write_tum(tmp_path / "gt.tum", t, p, q)
    est = _write_tum(tmp_path / "est.tum", t, p + 0.01, q)
    res = run_bounded(["evaluate", est, "--gt", gt], tmp_path)
    assert res.code == 0, res.stderr
    assert res.cpu_s < 15 and res.peak_rss_mib < 1024, (res.cpu_s, res.peak_rss_mib)
    assert "40000 of 40000" in res.stdout and res.stderr.strip() == ""

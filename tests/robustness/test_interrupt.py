"""Ctrl-C (issue 18 item 9): a real subprocess sent SIGINT mid-run exits 130 with one line saying
what was kept and how to resume; nothing half-written; no empty ``-o`` folder left by a run that
wrote nothing; a resumed ``align`` completes from what was kept."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from directfusion.io.atomic import MARKER
from robustness.harness import TMP_PREFIX, _child_env, subprocess_argv, validate_tree

FRAMES = 40


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    """``(registered, d415)``: 40 frames of each form at 160x120 (long enough to be stopped mid-way)."""
    from directfusion.fixtures import SyntheticCapture
    from directfusion.fixtures.captures import write_synthetic_capture
    from robustness.corpus import small_rigs

    d415, reg = small_rigs()
    root = tmp_path_factory.mktemp("interrupt")
    return (write_synthetic_capture(SyntheticCapture(seed=6, form="registered", rig=reg, frames=FRAMES), root / "reg"),
            write_synthetic_capture(SyntheticCapture(seed=6, form="d415", rig=d415, frames=FRAMES), root / "d415"))


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _interrupt_when(argv: list[str], cwd: Path, ready, timeout: float = 120.0) -> tuple[int, str, bool]:
    """Run the CLI, send SIGINT once ``ready(pid)`` holds; returns (exit code, stderr, whether it was sent mid-run)."""
    # the child gets Ctrl-C's default disposition: a test run started in the background of a
    # non-interactive shell ignores SIGINT, and a child inherits that (Python then never raises it)
    p = subprocess.Popen([*subprocess_argv(), *argv], cwd=cwd, env=_child_env(), stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, preexec_fn=_default_sigint)
    sent = False
    t0 = time.monotonic()
    try:
        while p.poll() is None and time.monotonic() - t0 < timeout:
            if ready(p.pid):
                p.send_signal(signal.SIGINT)
                sent = True
                break
            time.sleep(0.02)
        _, err = p.communicate(timeout=timeout)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return p.returncode, err.decode("utf-8", "replace"), sent


def _one_line(stderr: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, stderr
    return lines[0]


def test_ctrl_c_in_align_keeps_finished_frames_and_says_how_to_resume(captures, tmp_path):
    _, d415 = captures
    out = tmp_path / "aligned"
    depth = out / "depth"

    def two_frames_done(_pid: int) -> bool:  # a third depth image: two frames are recorded (-j 1: one in flight)
        try:
            return sum(1 for p in os.scandir(depth) if not p.name.startswith(TMP_PREFIX)) >= 3
        except OSError:
            return False

    code, err, sent = _interrupt_when(["align", str(d415), "-o", str(out), "-j", "1"], tmp_path, two_frames_done)
    if not sent:
        pytest.skip("the run ended before it could be interrupted")
    assert code == 130, err
    line = _one_line(err)
    assert line.startswith("interrupted: align stopped;") and "rerun the same command to resume" in line, line
    assert str(out) in line
    kept = int(line.split("; ")[1].split(" of ")[0])
    assert 2 <= kept < FRAMES
    assert not list(out.rglob(TMP_PREFIX + "*"))  # nothing half-written
    assert validate_tree(out) == []
    assert not (out / "capture.yaml").exists()  # and not marked complete
    res = subprocess.run([*subprocess_argv(), "align", str(d415), "-o", str(out), "-j", "1"], cwd=tmp_path,
                         env=_child_env(), capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    row = next(ln for ln in res.stdout.splitlines() if "kept from an earlier run" in ln)
    assert int(row.split("│")[2]) >= kept
    assert len(list(depth.glob("*.png"))) == FRAMES and (out / "capture.yaml").is_file()


def _threads(pid: int) -> int:
    try:
        return len(os.listdir(f"/proc/{pid}/task"))
    except OSError:
        return 0


def test_ctrl_c_in_reconstruct_leaves_no_empty_folder(captures, tmp_path):
    """Stopped while tracking (its reader and back-end threads are running, nothing is written yet):
    nothing written and no folder left; stopped while writing: the whole files written are kept,
    and the run is not marked finished."""
    reg, _ = captures
    for phase in ("tracking", "writing"):
        out = tmp_path / phase / "m" / "rec"

        def ready(pid: int) -> bool:
            if phase == "writing":  # the first output beside the folder's marker
                return out.is_dir() and any(q.name != MARKER for q in out.iterdir())
            return _threads(pid) >= 6  # main, reader, tracking, local mapping, loop closing, dense map

        code, err, sent = _interrupt_when(["reconstruct", str(reg), "-o", str(out)], tmp_path, ready)
        if not sent:
            pytest.skip("the run ended before it could be interrupted")
        assert code == 130, err
        line = _one_line(err)
        assert not list(out.parent.parent.rglob(TMP_PREFIX + "*"))  # nothing half-written
        if (out / "trajectory.tum").exists():
            continue  # the run finished writing before the signal arrived
        assert line.startswith("interrupted: reconstruct stopped "), (line, list(out.parent.parent.rglob("*")))
        assert "rerun the same command" in line, line
        if "while writing its outputs" in line:
            assert out.is_dir() and validate_tree(out) == []
        elif "kept the trajectory so far" in line:  # frames were tracked: what the run had is kept, marked partial
            assert (out / "trajectory.partial.tum").is_file()
            assert '"complete": false' in (out / "stats.json").read_text()
        else:
            assert phase == "tracking" and "nothing written" in line, line
            assert not out.exists() and not out.parent.exists(), list(out.parent.parent.rglob("*"))


def test_a_ctrl_c_while_writing_says_what_is_kept(tmp_path):
    """track, fuse and reconstruct write their outputs inside ``writing_outputs``: the line names the
    command and the folder and says the files are whole and the run unfinished; an ``Interrupted``
    with its own line passes through unchanged."""
    from directfusion.cli.common import writing_outputs
    from directfusion.errors import Interrupted
    from directfusion.io.atomic import OutputFolder

    folder = OutputFolder.claim(tmp_path / "out", "fuse")
    with pytest.raises(Interrupted) as e:
        with writing_outputs("fuse", folder):
            raise KeyboardInterrupt
    assert str(e.value).startswith("fuse stopped while writing its outputs; the files written so far are kept whole in ")
    assert str(folder.display) in str(e.value) and str(e.value).endswith("rerun the same command to start again")
    with pytest.raises(Interrupted, match="^own line$"):
        with writing_outputs("fuse", folder):
            raise Interrupted("own line")

"""Crash-resume: SIGKILL at random points, rerun with the same arguments (see robustness/crash.py).

* the capture writer every resumable command builds on (CaptureWriter + atomic writes): after a kill
  at a random frame and a rerun, the folder is byte-identical to an uninterrupted one;
* ``align`` (issue 4): byte-identical to an uninterrupted run (config.yaml aside: it holds the time);
* ``reconstruct`` (issue 7): outputs complete and valid.

The command tests skip until the command is registered on the branch under test.
"""

from __future__ import annotations

import numpy as np
import pytest

from robustness.crash import capture_writer_base, count_files, crash_resume
from robustness.harness import available_commands


def _assert_resumed(rep, identical=True):
    assert rep.clean_code == 0, rep.clean_stderr[-500:]
    assert rep.killed.killed, f"the run ended before the kill point ({rep.killed.progress} files)"
    assert rep.killed.returncode == -9
    assert rep.resume_code == 0, rep.summary()
    assert rep.leftovers == [], rep.summary()
    assert rep.invalid == [], rep.summary()
    if identical:
        assert rep.identical, rep.summary()


def test_capture_writer_survives_sigkill_at_random_frames(tmp_path):
    frames = 12
    rng = np.random.default_rng(20)
    base = capture_writer_base()
    first = None
    for k, at in enumerate(sorted(rng.choice(np.arange(2, 2 * frames - 6), 3, replace=False))):
        rep = crash_resume(lambda out: [str(out), str(frames)], tmp_path / f"run{k}", count_files("*/*.png"),
                           kill_after=int(at), base=base, ignore=(), seed=k, clean=first)
        if first is None:
            first = tmp_path / "run0" / "clean" / "out"
        _assert_resumed(rep)


@pytest.fixture(scope="module")
def long_d415_capture(tmp_path_factory):
    """24 frames of the d415 form at 160x120: long enough for align to be killed mid-way."""
    from directfusion.fixtures import SyntheticCapture
    from directfusion.fixtures.captures import write_synthetic_capture
    from robustness.corpus import small_rigs

    d415, _ = small_rigs()
    cap = SyntheticCapture(seed=5, form="d415", rig=d415, frames=24)
    return write_synthetic_capture(cap, tmp_path_factory.mktemp("long") / "d415")


@pytest.mark.slow
@pytest.mark.skipif("align" not in available_commands(), reason="command align is not on this branch yet (issue 4)")
def test_align_killed_and_rerun_is_byte_identical(tmp_path, long_d415_capture):
    """Killed inline (-j 1) and with its default process pool; both resumed runs must equal one
    uninterrupted inline run byte for byte (so the output does not depend on the worker count)."""
    rng = np.random.default_rng(4)
    clean = None
    for k, workers in enumerate(("1", None)):
        at = int(rng.integers(2, 22))
        extra = ["-j", workers] if workers else []
        rep = crash_resume(lambda out: ["align", str(long_d415_capture), "-o", str(out), *extra], tmp_path / f"run{k}",
                           count_files("depth/*.png"), kill_after=at, seed=k, clean=clean)
        clean = clean or tmp_path / "run0" / "clean" / "out"
        _assert_resumed(rep)


@pytest.mark.skipif("reconstruct" not in available_commands(),
                    reason="command reconstruct is not on this branch yet (issue 7)")
def test_reconstruct_killed_and_rerun_completes(tmp_path, pristine):
    from directfusion.fixtures import SyntheticCapture
    from directfusion.fixtures.captures import write_synthetic_capture
    from robustness.corpus import small_rigs

    cap = SyntheticCapture(seed=6, form="registered", rig=small_rigs()[1], frames=60)
    capture = write_synthetic_capture(cap, tmp_path / "capture")
    rep = crash_resume(lambda out: ["reconstruct", str(capture), "-o", str(out)], tmp_path / "run",
                       count_files("**/*"), kill_after=1, seed=1)
    _assert_resumed(rep, identical=False)

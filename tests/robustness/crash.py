"""Crash-resume: SIGKILL a run once it shows progress, rerun it, compare with an uninterrupted run.

:func:`crash_resume` does the whole experiment for any command line that takes an output folder:

1. an uninterrupted run into ``work/clean/<name>``;
2. the same command into ``work/crashed/<name>``, SIGKILLed (its whole process group: workers
   too) as soon as ``progress(out)`` reaches ``kill_after`` (plus a random delay of up to
   ``jitter`` seconds, to land inside a write as often as between two);
3. the same command again, to completion;

then reports whether the kill happened, the exit codes, the differences between the two output
trees (sha256 of every file; ``ignore`` lists volatile files such as ``config.yaml``, whose
``created`` stamp differs), leftovers (``.tmp-*``) and files that do not read back
(:func:`robustness.harness.validate_tree`). Both output folders have the same name, so outputs that
embed it (a capture's name) still compare equal.
"""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from clitools import align_sources_identity
from robustness.harness import TMP_PREFIX, _child_env, subprocess_argv, tree_state, validate_tree

__all__ = ["KilledRun", "ResumeReport", "start", "kill_when", "count_files", "crash_resume", "compare_trees"]


@dataclass
class KilledRun:
    killed: bool  # False: the run ended before showing enough progress
    progress: int  # progress measured at the kill
    returncode: int | None
    seconds: float
    stderr: str = ""


@dataclass
class ResumeReport:
    clean_code: int
    killed: KilledRun
    resume_code: int
    differences: list[str] = field(default_factory=list)
    leftovers: list[str] = field(default_factory=list)
    invalid: list[str] = field(default_factory=list)
    clean_stderr: str = ""
    resume_stderr: str = ""

    @property
    def identical(self) -> bool:
        return not self.differences

    def summary(self) -> str:
        return (f"clean exit {self.clean_code}; killed={self.killed.killed} at progress {self.killed.progress} "
                f"after {self.killed.seconds:.2f} s; resume exit {self.resume_code}; "
                f"{len(self.differences)} differences {self.differences[:3]}; leftovers {self.leftovers[:3]}; "
                f"invalid {self.invalid[:3]}; resume stderr: {self.resume_stderr.strip()[-300:]}")


def start(argv: Sequence[str], cwd: Path, base: Sequence[str] | None = None, log: Path | None = None) -> subprocess.Popen:
    """Start ``base + argv`` (default base: the directfusion entry point) in its own process group."""
    cmd = list(base if base is not None else subprocess_argv()) + [str(a) for a in argv]
    err = open(log, "wb") if log is not None else subprocess.DEVNULL
    try:
        return subprocess.Popen(cmd, cwd=cwd, env=_child_env(), stdout=subprocess.DEVNULL, stderr=err,
                                start_new_session=True)
    finally:
        if log is not None:
            err.close()


def kill_when(proc: subprocess.Popen, progress: Callable[[], int], at_least: int, timeout: float = 120.0,
              jitter: float = 0.0, rng: np.random.Generator | None = None, poll: float = 0.002) -> KilledRun:
    """SIGKILL ``proc``'s process group once ``progress() >= at_least`` (then a random delay < ``jitter``)."""
    t0 = time.perf_counter()
    rng = rng or np.random.default_rng()
    while True:
        p = progress()
        if p >= at_least:
            if jitter > 0:
                time.sleep(float(rng.uniform(0, jitter)))
            if proc.poll() is not None:
                return KilledRun(False, progress(), proc.returncode, time.perf_counter() - t0)
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait()
            return KilledRun(True, progress(), proc.returncode, time.perf_counter() - t0)
        if proc.poll() is not None:
            return KilledRun(False, p, proc.returncode, time.perf_counter() - t0)
        if time.perf_counter() - t0 > timeout:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            raise TimeoutError(f"no progress {at_least} within {timeout} s (progress {p})")
        time.sleep(poll)


def count_files(pattern: str = "**/*.png") -> Callable[[Path], int]:
    """Progress measure: how many files matching ``pattern`` (not ``.tmp-*``) the output holds."""

    def measure(out: Path) -> int:
        if not out.exists():
            return 0
        return sum(1 for p in out.glob(pattern) if not p.name.startswith(TMP_PREFIX))

    return measure


def compare_trees(a: Path, b: Path, ignore: Sequence[str] = ()) -> list[str]:
    """Differences between two output trees (files and folders, by sha256); ``ignore``: relative paths."""
    sa = {k: v for k, v in tree_state(a).items() if k not in ignore}
    sb = {k: v for k, v in tree_state(b).items() if k not in ignore}
    for root, state in ((a, sa), (b, sb)):  # what identical runs share of a resume record
        for k in [k for k in state if Path(k).name == ".align-sources"]:
            state[k] = hashlib.sha256(align_sources_identity((root / k).read_bytes())).hexdigest()
    out = []
    for k in sorted(set(sa) | set(sb)):
        if k not in sb:
            out.append(f"only in the uninterrupted run: {k}")
        elif k not in sa:
            out.append(f"only in the resumed run: {k}")
        elif sa[k] != sb[k]:
            out.append(f"differs: {k}")
    return out


def _run(argv: Sequence[str], cwd: Path, base: Sequence[str] | None, timeout: float) -> subprocess.CompletedProcess:
    cmd = list(base if base is not None else subprocess_argv()) + [str(a) for a in argv]
    return subprocess.run(cmd, cwd=cwd, env=_child_env(), capture_output=True, text=True, timeout=timeout)


def crash_resume(argv_for: Callable[[Path], Sequence[str]], work: Path, progress: Callable[[Path], int],
                 kill_after: int, name: str = "out", base: Sequence[str] | None = None, timeout: float = 300.0,
                 ignore: Sequence[str] = ("config.yaml",), jitter: float = 0.02, seed: int = 0,
                 clean: Path | None = None) -> ResumeReport:
    """The experiment described in the module docs; ``argv_for(out)`` builds the command line.

    ``clean``: an uninterrupted output made earlier (reused across several kill points).
    """
    work = Path(work)
    cwd = work / "cwd"
    cwd.mkdir(parents=True, exist_ok=True)
    clean_code, clean_err = 0, ""
    if clean is None:
        clean = work / "clean" / name
        clean.parent.mkdir(parents=True, exist_ok=True)
        r = _run(argv_for(clean), cwd, base, timeout)
        clean_code, clean_err = r.returncode, r.stderr
    crashed = work / "crashed" / name
    crashed.parent.mkdir(parents=True, exist_ok=True)
    log = work / "killed.stderr"
    proc = start(argv_for(crashed), cwd, base, log=log)
    killed = kill_when(proc, lambda: progress(crashed), kill_after, timeout=timeout, jitter=jitter,
                       rng=np.random.default_rng(seed))
    killed.stderr = log.read_text(errors="replace") if log.exists() else ""
    r = _run(argv_for(crashed), cwd, base, timeout)
    rep = ResumeReport(clean_code, killed, r.returncode, clean_stderr=clean_err, resume_stderr=r.stderr)
    rep.differences = compare_trees(clean, crashed, ignore)
    rep.leftovers = sorted(str(p.relative_to(crashed)) for p in crashed.rglob(TMP_PREFIX + "*"))
    rep.invalid = validate_tree(crashed)
    return rep


# A resumable writer used by the helper's own test: CaptureWriter, a synthetic capture, slowly.
CAPTURE_WRITER_SCRIPT = r"""
import sys, time
sys.path.insert(0, {tests!r})
from directfusion.fixtures import SyntheticCapture
from directfusion.io.capture_folder import CaptureWriter
from robustness.corpus import small_rigs
out, frames = sys.argv[1], int(sys.argv[2])
reg = small_rigs()[1]
cap = SyntheticCapture(seed=3, form="registered", rig=reg, frames=frames)
w = CaptureWriter(out, reg, name="resumable")
for i in range(len(cap)):
    if not w.has_frame(i):
        w.write_frame(cap.frame(i))
        time.sleep(0.02)
w.finish([(i, t) for i, t in enumerate(cap.timestamps())])
"""


def capture_writer_base() -> list[str]:
    """``base`` for :func:`crash_resume` running :data:`CAPTURE_WRITER_SCRIPT` (argv: out, frames)."""
    tests = str(Path(__file__).resolve().parents[1])
    return [sys.executable, "-c", CAPTURE_WRITER_SCRIPT.format(tests=tests)]

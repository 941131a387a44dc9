"""The matrix: every declared command x every fault of a kind it takes (see robustness/__init__.py).

Each case runs the real CLI on a broken copy of a good input and checks exit code, the one-line
message (file and problem named), no traceback, no partial output, inputs byte-identical. Good-input
cases check that the same command succeeds on the unbroken inputs, so a fault's error is the fault's.
"""

from __future__ import annotations

import os

import pytest

from robustness.commands import COMMANDS
from robustness.corpus import FAULTS
from robustness.harness import CaseNotRunnable, available_commands, cases, run_case

FORCE_SUBPROCESS = os.environ.get("DIRECTFUSION_ROBUST_SUBPROCESS", "") == "1"
CASES = cases(COMMANDS, FAULTS)


def _params(all_cases) -> list:
    """The cases as parameters: the default run keeps each command's good-input cases, each
    fault's subprocess representative and the first fault of every (command, input kind, fault
    level); the rest of the matrix is marked ``slow`` (``pytest -m slow``, CI's second step)."""
    seen: set = set()
    out = []
    for c in all_cases:
        key = (c.command.name, c.fault.kinds[0], c.fault.level) if c.fault else None
        keep = c.fault is None or c.subprocess or key not in seen
        seen.add(key)
        out.append(pytest.param(c, id=c.id, marks=() if keep else pytest.mark.slow))
    return out


def test_corpus_is_large_enough():
    assert len(FAULTS) >= 25
    assert len({f.name for f in FAULTS}) == len(FAULTS)
    kinds = {k for f in FAULTS for k in f.kinds}
    assert kinds == {"capture", "tum", "rig", "trajectory", "recording", "board", "out_dir", "out_file"}


def test_every_registered_command_is_declared():
    declared = {c.name for c in COMMANDS}
    missing = available_commands() - declared
    assert not missing, f"commands registered in the CLI but not declared in robustness/commands.py: {missing}"


def test_the_table_lists_every_fault():
    """bench/robustness_table.md is regenerated whenever faults or commands change."""
    from pathlib import Path

    from robustness.commands import COMMANDS as cmds

    table = (Path(__file__).resolve().parents[2] / "bench" / "robustness_table.md").read_text()
    faults = table.split("## Faults", 1)[1]
    missing = [f.name for f in FAULTS if f"| {f.name} |" not in faults]
    assert not missing, f"rerun bench/robustness_table.py: the table lacks {missing}"
    header = table.split("## Summary", 1)[1].splitlines()[2]
    assert all(f" {c.name} |" in header for c in cmds), "rerun bench/robustness_table.py: commands changed"


@pytest.mark.parametrize("case", _params(CASES))
def test_case(case, pristine, tmp_path, cli):
    if case.command.name not in available_commands():
        pytest.skip(f"command {case.command.name} is not on this branch yet ({case.command.issue})")
    try:
        oc = run_case(case, pristine, tmp_path / "case", runner=cli, force_subprocess=FORCE_SUBPROCESS)
    except CaseNotRunnable as e:
        pytest.skip(str(e))
    if oc.result == "n/a":
        pytest.skip(f"fault does not apply: {oc.reason}")
    assert oc.passed, (
        f"{case.id} ({oc.mode}): exit {oc.code}, expected {oc.expect}\n  problems: "
        + "\n  - ".join(oc.violations) + f"\n  stderr: {oc.stderr.strip()[-600:]}"
    )

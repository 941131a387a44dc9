"""The README's two set-up commands are the product's front door: keep them true."""

from __future__ import annotations

import re

from conftest import ROOT


def _commands() -> list[str]:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    return re.findall(r"```sh\n(python3 -m venv \.venv[^\n]*)\n```", text)


def test_readme_has_the_two_setup_commands():
    cmds = _commands()
    assert len(cmds) == 2, cmds
    demo, tests = cmds
    for c in cmds:
        assert "-c constraints.txt" in c, "every install must use the torch pin"
    assert demo.endswith(".venv/bin/directfusion demo")
    assert '".[dev]"' in tests and "pytest" in tests


def test_ci_runs_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    assert _commands()[1] in ci
    # the slow tests the README's command leaves out run as a separate step after it
    assert ci.index(_commands()[1]) < ci.index(".venv/bin/python -m pytest -q -m slow")
    assert "DIRECTFUSION_REQUIRE_DATA=1" in ci
    assert "libusb-1.0-0" in ci


def test_constraints_pin_cpu_torch():
    lines = [ln.strip() for ln in (ROOT / "constraints.txt").read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    assert "torch==2.13.0" in lines

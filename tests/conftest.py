"""Shared test fixtures: the real-data path setting and an in-process CLI runner.

Real data lives in ``DIRECTFUSION_DATA`` (default ``../shared/data`` beside the project root).
Tests that need it use :func:`data_path`; they skip with a reason when it is absent, and fail
instead when ``DIRECTFUSION_REQUIRE_DATA=1`` (CI sets it, because CI has the data).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import settings

# Property tests draw the same examples on every run (a red CI must be reproducible; the example
# that failed is then the one a developer gets); HYPOTHESIS_PROFILE=explore draws new ones.
settings.register_profile("repeatable", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "repeatable"))

ROOT = Path(__file__).resolve().parents[1]
def _data_root() -> Path:
    """DIRECTFUSION_DATA (a relative path counts from the working directory, else the project root)."""
    p = Path(os.environ.get("DIRECTFUSION_DATA", ROOT.parent / "shared" / "data")).expanduser()
    if not p.is_absolute():
        p = Path.cwd() / p if (Path.cwd() / p).exists() else ROOT / p
    return p.resolve()


DATA = _data_root()
REQUIRE_DATA = os.environ.get("DIRECTFUSION_REQUIRE_DATA", "") == "1"

os.environ.setdefault("DIRECTFUSION_NO_PROGRESS", "1")


#: markers whose tests the default run leaves out; ``-m`` naming the marker selects them
#: (``pytest -m slow``: the long cases CI runs as a separate step; ``pytest -m longrun``: the long
#: memory runs)
OPT_IN_MARKERS = ("slow", "longrun")


def pytest_collection_modifyitems(config, items):
    """Deselect the tests of each :data:`OPT_IN_MARKERS` marker unless the ``-m`` expression names it."""
    expr = config.getoption("markexpr", "") or ""
    left_out = [m for m in OPT_IN_MARKERS if m not in expr]
    if not left_out:
        return
    dropped = [it for it in items if any(it.get_closest_marker(m) is not None for m in left_out)]
    if dropped:
        config.hook.pytest_deselected(items=dropped)
        gone = set(map(id, dropped))
        items[:] = [it for it in items if id(it) not in gone]


def data_path(*parts: str) -> Path:
    """Path of a real-data item; skips (or fails under DIRECTFUSION_REQUIRE_DATA=1) when absent."""
    p = DATA.joinpath(*parts)
    if not p.exists():
        msg = f"real data {p} not found (set DIRECTFUSION_DATA to the shared data folder)"
        if REQUIRE_DATA:
            pytest.fail(msg + "; DIRECTFUSION_REQUIRE_DATA=1 makes this a failure")
        pytest.skip(msg)
    return p


@dataclass
class CliResult:
    code: int
    stdout: str
    stderr: str


@pytest.fixture
def cli(capsys):
    """Run ``directfusion ARGS`` in-process; returns :class:`CliResult`."""
    from directfusion.cli.app import main

    def run(*args: str) -> CliResult:
        capsys.readouterr()
        code = main([str(a) for a in args])
        o = capsys.readouterr()
        return CliResult(code, o.out, o.err)

    return run

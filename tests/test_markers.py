"""The default run leaves the ``slow`` and ``longrun`` tests out; ``-m`` naming a marker selects them."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

import conftest


class Item:
    def __init__(self, name: str, *markers: str):
        self.name, self.markers = name, set(markers)

    def get_closest_marker(self, name: str):
        return SimpleNamespace(name=name) if name in self.markers else None


def select(markexpr: str) -> tuple[list[str], list[str]]:
    deselected: list[str] = []
    config = SimpleNamespace(getoption=lambda name, default=None: markexpr,
                             hook=SimpleNamespace(pytest_deselected=lambda items: deselected.extend(i.name for i in items)))
    items = [Item("fast"), Item("slow", "slow"), Item("long", "longrun"), Item("data", "realdata"), Item("both", "slow", "realdata")]
    conftest.pytest_collection_modifyitems(config, items)
    return [i.name for i in items], deselected


@pytest.mark.parametrize("markexpr,kept,dropped", [
    ("", ["fast", "data"], ["slow", "long", "both"]),
    ("slow", ["fast", "slow", "data", "both"], ["long"]),  # then -m slow itself keeps only the slow ones
    ("not slow", ["fast", "slow", "data", "both"], ["long"]),
    ("longrun", ["fast", "long", "data"], ["slow", "both"]),
    ("slow or longrun", ["fast", "slow", "long", "data", "both"], []),
])
def test_opt_in_markers_are_left_out_unless_named(markexpr, kept, dropped):
    assert select(markexpr) == (kept, dropped)


def test_the_markers_are_declared():
    from conftest import ROOT

    text = (ROOT / "pyproject.toml").read_text(encoding="utf-8")
    for m in conftest.OPT_IN_MARKERS:
        assert f'"{m}: ' in text

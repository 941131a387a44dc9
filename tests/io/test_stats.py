"""The one stats.json layout (io/stats.py): schema, summary first, sections, frames last, one line each."""

from __future__ import annotations

import json
import math

import pytest

from directfusion.io.stats import STATS_SCHEMA, format_stats, write_stats


def test_layout_order_and_lines(tmp_path):
    p = write_stats(tmp_path / "stats.json", {"frames": 2, "wall_s": 0.5}, [{"index": 0}, {"index": 1}],
                    {"threads": {"reader": {"cpu_s": 0.1}}})
    text = p.read_text()
    d = json.loads(text)
    assert list(d) == ["schema", "summary", "threads", "frames"] and d["schema"] == STATS_SCHEMA
    assert d["frames"] == [{"index": 0}, {"index": 1}] and d["summary"]["frames"] == 2
    lines = text.splitlines()
    assert lines[0] == "{" and lines[-1] == "}" and '  {"index": 1}' in lines  # one frame per line
    assert format_stats({"a": 1}, [], None).count("\n") == 5  # no frames: still a list
    assert json.loads(format_stats({"a": 1}, [], None))["frames"] == []


def test_identical_inputs_give_identical_bytes():
    a = format_stats({"x": 0.1, "y": [1, 2]}, [{"i": 0, "s": "ok"}], {"z": {"k": None}})
    b = format_stats({"x": 0.1, "y": [1, 2]}, [{"i": 0, "s": "ok"}], {"z": {"k": None}})
    assert a == b


def test_not_json_values_and_reserved_sections_are_refused():
    with pytest.raises(ValueError):
        format_stats({"x": math.nan}, [])
    with pytest.raises(ValueError):
        format_stats({}, [], {"frames": []})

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


#: the top-level keys each command's stats.json has, in order (CONVENTIONS.md, "Run statistics")
LAYOUTS = {
    "track": ["schema", "summary", "frames"],
    "fuse": ["schema", "summary", "capture", "trajectory", "skipped_frames", "skip_reasons", "preview", "overview",
             "frames"],
    "reconstruct": ["schema", "summary", "capture", "threads", "stages", "graph", "loop_closures", "loop",
                    "map_corrections", "skipped_frames", "dropped_frames", "preview", "overview", "frames"],
}


def test_track_fuse_and_reconstruct_write_the_documented_layout(cli, tmp_path):
    """The three commands' files share the layout, and CONVENTIONS.md names every section they write."""
    from clitools import loop_start
    from conftest import ROOT
    from directfusion.fixtures import write_synthetic_capture

    cap = write_synthetic_capture(loop_start("registered", 4), tmp_path / "room")
    runs = {"track": ("track", cap, "-o", tmp_path / "track"),
            "fuse": ("fuse", cap, "-t", cap / "groundtruth.tum", "-o", tmp_path / "fuse"),
            "reconstruct": ("reconstruct", cap, "-o", tmp_path / "reconstruct")}
    doc = ROOT.joinpath("CONVENTIONS.md").read_text(encoding="utf-8")
    doc = doc[doc.index("### Run statistics"):]
    doc = doc[:doc.index("\n### ", 1)]
    for name, args in runs.items():
        res = cli(*args)
        assert res.code == 0, res.stderr
        stats = json.loads((tmp_path / name / "stats.json").read_text())
        assert list(stats) == LAYOUTS[name], name
        assert stats["schema"] == STATS_SCHEMA and isinstance(stats["summary"], dict)
        assert len(stats["frames"]) == 4 and [f["index"] for f in stats["frames"]] == [0, 1, 2, 3]
        for key in LAYOUTS[name][1:-1]:
            assert f"`{key}`" in doc or f'"{key}"' in doc, f"{name}: section {key!r} is not in CONVENTIONS.md"

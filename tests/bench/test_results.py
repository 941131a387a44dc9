"""bench/results.py: each bench replaces its own section of RESULTS.md from its JSON line."""

from __future__ import annotations

import importlib.util
import json

import pytest

from conftest import ROOT


@pytest.fixture(scope="module")
def results():
    spec = importlib.util.spec_from_file_location("bench_results", ROOT / "bench" / "results.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_a_bench_replaces_only_its_own_section(results, tmp_path):
    path = tmp_path / "RESULTS.md"
    results.record("track", {"ours_ms": 2.81234567, "anchor_ms": 19.1, "ratio": 6.8}, ["--frames", "200"], path)
    results.record("align", {"fps": 120.0, "per_method": {"exact": 1.8}}, [], path)
    text = path.read_text()
    assert text.startswith(results.HEADER)
    assert text.index("## align") < text.index("## track")  # sorted by bench
    assert "`bench/track.py --frames 200`" in text and "| ours_ms | 2.81235 |" in text
    assert '| per_method | `{"exact": 1.8}` |' in text
    results.record("track", {"ours_ms": 3.0, "anchor_ms": 20.0, "ratio": 6.7}, [], path)
    again = path.read_text()
    assert again.count("## track") == 1 and "| ours_ms | 3 |" in again and "2.81235" not in again
    assert again[again.index("<!-- bench:align -->"):again.index("<!-- /bench:align -->")] == \
        text[text.index("<!-- bench:align -->"):text.index("<!-- /bench:align -->")]
    assert [p.name for p in tmp_path.iterdir()] == ["RESULTS.md"]  # atomic, no lock or temporary left


def test_the_last_json_object_line_of_a_run_is_its_figures(results):
    log = "table\n| a | b |\n" + json.dumps({"x": 1}) + "\nnoise {not json\n" + json.dumps({"ratio": 2.5}) + "\n"
    assert results.last_json_line(log) == {"ratio": 2.5}
    with pytest.raises(ValueError, match="no JSON object"):
        results.last_json_line("no figures here\n[1, 2]\n")

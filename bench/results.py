"""bench/RESULTS.md: the measured figures, one section per bench, written by the benches themselves.

Every bench ends with one JSON line (its figures, printed by :func:`emit`); :func:`record` writes the same object into that
bench's section of ``RESULTS.md`` with when, where and how it ran, so that the figures quoted
anywhere come from one file a bench wrote, not from a docstring. Sections of other benches are
kept as they are. ``python bench/results.py NAME [ARGS...] < run.log`` records the last JSON line
of a saved run (a run made on another machine, or before a bench recorded itself).
"""

from __future__ import annotations

import datetime as _dt
import fcntl
import json
import os
import platform
import re
import sys
from pathlib import Path
from typing import Any, Mapping, Sequence

from directfusion.io.atomic import atomic_write_text

RESULTS = Path(__file__).resolve().with_name("RESULTS.md")
HEADER = """# Benchmark results

Written by the scripts in `bench/` from their last output line (one JSON object): each bench
replaces its own section when it runs (`bench/results.py`). Do not edit by hand; rerun the bench.
Figures depend on the machine: each section says where and when it ran, and with which arguments.
"""
_SECTION = re.compile(r"^<!-- bench:(?P<name>[\w.-]+) -->\n.*?^<!-- /bench:(?P=name) -->\n", re.S | re.M)


def _value(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (dict, list)):
        return "`" + json.dumps(v, separators=(", ", ": "), default=str) + "`"
    return str(v)


def _rows(summary: Mapping[str, Any], prefix: str = "") -> list[tuple[str, str]]:
    rows: list[tuple[str, str]] = []
    for k, v in summary.items():
        if isinstance(v, Mapping) and len(json.dumps(v, default=str)) > 80:
            rows += _rows(v, f"{prefix}{k}.")
        else:
            rows.append((f"{prefix}{k}", _value(v)))
    return rows


def section(name: str, summary: Mapping[str, Any], argv: Sequence[str], when: _dt.datetime | None = None) -> str:
    """The Markdown section of bench ``name`` for ``summary`` (its JSON line) run with ``argv``."""
    when = when or _dt.datetime.now(_dt.timezone.utc)
    cmd = " ".join([f"bench/{name}.py", *argv])
    lines = [f"<!-- bench:{name} -->", f"## {name}", "",
             f"`{cmd}` on {when:%Y-%m-%d %H:%M} UTC, {platform.machine()} {os.cpu_count()} cores "
             f"(load average {os.getloadavg()[0]:.1f} at the end: timings on a busy machine are slower), "
             f"Python {platform.python_version()}", "", "| figure | value |", "|---|---|"]
    lines += [f"| {k} | {v.replace('|', '/')} |" for k, v in _rows(summary)]
    return "\n".join(lines + ["", f"<!-- /bench:{name} -->", ""])


def record(name: str, summary: Mapping[str, Any], argv: Sequence[str] | None = None, path: Path = RESULTS) -> None:
    """Replace bench ``name``'s section of ``path`` (``RESULTS.md``) by ``summary`` (other benches' kept)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    new = section(name, summary, argv)
    fd = os.open(path.parent, os.O_RDONLY)  # benches may finish at once: one writer at a time
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        old = path.read_text(encoding="utf-8") if path.exists() else HEADER
        parts = {m.group("name"): m.group(0) for m in _SECTION.finditer(old)}
        parts[name] = new
        atomic_write_text(path, HEADER + "\n" + "\n".join(parts[k] for k in sorted(parts)))
    finally:
        os.close(fd)


def emit(name: str, summary: Mapping[str, Any], **dumps: Any) -> None:
    """A bench's last step: record ``summary`` in RESULTS.md (unless ``BENCH_RECORD=0``) and print it
    as the run's last line, one JSON object (``dumps``: :func:`json.dumps` options)."""
    line = json.dumps(summary, **dumps)
    if os.environ.get("BENCH_RECORD", "1") != "0":
        record(name, json.loads(line))
    print(line, flush=True)


def last_json_line(text: str) -> dict[str, Any]:
    """The last line of ``text`` that is a JSON object (a bench's figures)."""
    for line in reversed(text.splitlines()):
        line = line.strip()
        if line.startswith("{"):
            try:
                doc = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(doc, dict):
                return doc
    raise ValueError("no JSON object line in the input")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit("usage: python bench/results.py NAME [ARGS OF THAT RUN...] < run.log")
    record(sys.argv[1], last_json_line(sys.stdin.read()), sys.argv[2:])

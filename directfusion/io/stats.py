"""The one ``stats.json`` layout of ``track``, ``fuse`` and ``reconstruct`` (CONVENTIONS.md).

``{"schema": "directfusion.stats/1", "summary": {...}, <sections>, "frames": [...]}``: ``summary``
is a flat mapping of the run's figures (counts, times, memory), each further section is a JSON
value a command adds (e.g. per thread CPU, loop closures), and ``frames`` (always last) holds one mapping per input frame, in
frame order. One line per section and per frame, so that the file reads and diffs line by line
and two identical runs give identical bytes (the keys keep their insertion order).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Sequence

from directfusion.io.atomic import atomic_write_text

__all__ = ["STATS_SCHEMA", "format_stats", "write_stats"]

STATS_SCHEMA = "directfusion.stats/1"


def format_stats(summary: Mapping[str, Any], frames: Sequence[Mapping[str, Any]],
                 sections: Mapping[str, Any] | None = None) -> str:
    """The text of a ``stats.json`` (module docstring); NaN and infinity are refused (not JSON)."""
    extra = dict(sections or {})
    for reserved in ("schema", "summary", "frames"):
        if reserved in extra:
            raise ValueError(f"stats section {reserved!r} is reserved")
    parts = [f' "schema": {json.dumps(STATS_SCHEMA)}', f' "summary": {json.dumps(dict(summary), allow_nan=False)}']
    parts += [f" {json.dumps(k)}: {json.dumps(v, allow_nan=False)}" for k, v in extra.items()]
    body = ",\n  ".join(json.dumps(dict(f), allow_nan=False) for f in frames)
    parts.append(' "frames": [' + (f"\n  {body}\n ]" if frames else "]"))
    return "{\n" + ",\n".join(parts) + "\n}\n"


def write_stats(path: str | Path, summary: Mapping[str, Any], frames: Sequence[Mapping[str, Any]],
                sections: Mapping[str, Any] | None = None) -> Path:
    """Write ``stats.json`` at ``path`` atomically (:func:`format_stats`); returns the path."""
    p = Path(path)
    atomic_write_text(p, format_stats(summary, frames, sections))
    return p

"""Reading a text input file with the caller's error: one place for what "missing" and
"unreadable" mean (a name the file system refuses counts as missing, bytes that are not UTF-8 as
unreadable), so that every reader reports them the same way."""

from __future__ import annotations

from pathlib import Path

from directfusion.errors import DirectFusionError

__all__ = ["is_file", "read_text"]


def is_file(p: Path) -> bool:
    """``Path.is_file()`` that treats unusable names (too long, ...) from an index as absent files."""
    try:
        return p.is_file()
    except (OSError, ValueError):
        return False


def read_text(path: Path, error: type[DirectFusionError], missing: str = "file not found",
              unreadable: str = "cannot read") -> str:
    """The UTF-8 text of ``path``; ``error(missing, path)`` when it does not exist,
    ``error(f"{unreadable}: <reason>", path)`` when it cannot be read or decoded."""
    try:
        return Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(missing, path) from None
    except (OSError, UnicodeDecodeError) as e:
        raise error(f"{unreadable}: {e}", path) from None

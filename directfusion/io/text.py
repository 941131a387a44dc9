"""Reading a text input file with the caller's error: one place for what "missing" and
"unreadable" mean (a name the file system refuses counts as missing, bytes that are not UTF-8 as
unreadable), so that every reader reports them the same way."""

from __future__ import annotations

import os
import stat
from pathlib import Path

from directfusion.errors import DirectFusionError

__all__ = ["file_problem", "is_file", "read_text"]


def is_file(p: Path) -> bool:
    """``Path.is_file()`` that treats unusable names (too long, ...) from an index as absent files."""
    try:
        return p.is_file()
    except (OSError, ValueError):
        return False


def file_problem(p: Path) -> str | None:
    """What keeps the file ``p`` (named by an index) from being read, or None: ``missing``, ``not
    readable (permission denied)`` (the file or a folder on its way, e.g. a ``depth/`` of mode 000),
    ``not a file``, or the system's reason."""
    try:
        st = os.stat(p)
    except (FileNotFoundError, NotADirectoryError):
        return "missing"
    except PermissionError:
        return "not readable (permission denied)"
    except (OSError, ValueError) as e:
        return f"not usable ({getattr(e, 'strerror', None) or e})"
    if not stat.S_ISREG(st.st_mode):
        return "not a file"
    if not os.access(p, os.R_OK):
        return "not readable (permission denied)"
    return None


def read_text(path: Path, error: type[DirectFusionError], missing: str = "file not found",
              unreadable: str = "cannot read") -> str:
    """The UTF-8 text of ``path``; ``error(missing, path)`` when it does not exist,
    ``error(f"{unreadable}: <reason>", path)`` when it cannot be read or decoded."""
    try:
        return Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(missing, path) from None
    except (OSError, UnicodeDecodeError) as e:
        raise error(f"{unreadable}: {getattr(e, 'strerror', None) or e}", path) from None

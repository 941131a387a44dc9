"""Atomic file output and output-path safety.

Every file a command writes goes through :func:`atomic_write_bytes` (or a helper built on it):
the bytes land in a temporary file in the destination folder, which is then renamed over the
destination. A reader therefore sees either the old file or the complete new one, never half a
file; a killed run leaves at most a ``.tmp-*`` file, which the next run ignores and cleans up.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import tempfile
from pathlib import Path
from typing import Iterable, Iterator

from directfusion.errors import InputError, OutputError

log = logging.getLogger(__name__)

TMP_PREFIX = ".tmp-"

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_open",
    "prepare_output_dir",
    "check_output_file",
    "clean_stale_temporaries",
]


def _describe_os_error(e: OSError) -> str:
    if e.errno == errno.ENOSPC:
        return "no space left on device"
    if e.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return "permission denied (read-only or not writable)"
    return e.strerror or str(e)


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "wb", fsync: bool = False) -> Iterator:
    """Open a temporary file beside ``path``; on clean exit rename it over ``path``.

    On any exception the temporary file is removed and ``path`` is left as it was. ``OSError`` is
    turned into :class:`OutputError` naming the path (disk full, read-only folder, ...).
    """
    path = Path(path)
    if "w" not in mode:
        raise ValueError("atomic_open writes only")
    try:
        fd, tmp = tempfile.mkstemp(prefix=TMP_PREFIX + path.name + ".", dir=path.parent)
    except OSError as e:
        raise OutputError(f"cannot write here: {_describe_os_error(e)}", path) from e
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            if fsync:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        _silent_unlink(tmp)
        raise OutputError(f"cannot write: {_describe_os_error(e)}", path) from e
    except BaseException:
        _silent_unlink(tmp)
        raise


def _silent_unlink(p: str | Path) -> None:
    try:
        os.unlink(p)
    except OSError:
        pass


def atomic_write_bytes(path: str | Path, data: bytes, fsync: bool = False) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_open(path, "wb", fsync=fsync) as f:
        f.write(data)


def atomic_write_text(path: str | Path, text: str, fsync: bool = False) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"), fsync=fsync)


def clean_stale_temporaries(folder: str | Path) -> int:
    """Remove ``.tmp-*`` files left by a killed run in ``folder`` (not recursive); return how many."""
    n = 0
    folder = Path(folder)
    if folder.is_dir():
        for p in folder.glob(TMP_PREFIX + "*"):
            _silent_unlink(p)
            n += 1
    return n


def _is_within(child: Path, parent: Path) -> bool:
    try:
        child.relative_to(parent)
        return True
    except ValueError:
        return False


def _resolved(p: Path, what: str) -> Path:
    """``p.resolve()``, or an error naming ``p`` (:class:`OutputError` for the ``output``, else
    :class:`InputError`) when it cannot be: a symlink loop (Python 3.11 raises RuntimeError), a
    name longer than the filesystem takes."""
    error = OutputError if what == "output" else InputError
    try:
        return p.resolve()
    except RuntimeError:
        raise error(f"{what} path is a symlink loop (a link that points back to itself)", p) from None
    except OSError as e:
        raise error(f"unusable {what} path: {_describe_os_error(e)}", p) from None


def prepare_output_dir(out: str | Path, inputs: Iterable[str | Path] = ()) -> Path:
    """Check that ``out`` can be an output folder for ``inputs`` and create it.

    Refuses (with :class:`OutputError`) an output that is an existing file, that is an input or lies
    inside one, or that contains an input (writing there could overwrite it). Returns the resolved
    path. Existing folders are accepted: commands either resume in them or overwrite their own
    outputs atomically; ``.tmp-*`` files a killed run left in the folder are removed
    (:func:`clean_stale_temporaries`; subfolders are their writers' business).
    """
    out_p = Path(out).expanduser()
    res = _resolved(out_p, "output")
    for inp in inputs:
        inp_r = _resolved(Path(inp).expanduser(), "input")
        if res == inp_r or (inp_r.is_dir() and _is_within(res, inp_r)):
            raise OutputError(f"output folder is inside the input {inp}; choose a folder outside it", out_p)
        if _is_within(inp_r, res) and res.exists():
            raise OutputError(f"output folder contains the input {inp}; choose an empty or new folder", out_p)
    if res.exists() and not res.is_dir():
        raise OutputError("output path exists and is not a folder", out_p)
    try:
        res.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"cannot create output folder: {_describe_os_error(e)}", out_p) from e
    if not os.access(res, os.W_OK):
        raise OutputError("output folder is not writable", out_p)
    clean_stale_temporaries(res)
    return res


def check_output_file(out: str | Path, inputs: Iterable[str | Path] = ()) -> Path:
    """Check that the file ``out`` may be written: not an input, parent folder creatable."""
    out_p = Path(out).expanduser()
    res = _resolved(out_p, "output")
    for inp in inputs:
        inp_r = _resolved(Path(inp).expanduser(), "input")
        if res == inp_r:
            raise OutputError(f"output would overwrite the input {inp}", out_p)
        if inp_r.is_dir() and _is_within(res, inp_r):
            raise OutputError(f"output file is inside the input folder {inp}", out_p)
    if res.is_dir():
        raise OutputError("output path is a folder, expected a file", out_p)
    try:
        res.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"cannot create folder: {_describe_os_error(e)}", out_p.parent) from e
    return res

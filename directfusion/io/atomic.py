"""Atomic file output and the output-folder rule.

Every file a command writes goes through :func:`atomic_write_bytes` (or a helper built on it):
the bytes land in a temporary file in the destination folder, which is then renamed over the
destination. A reader therefore sees either the old file or the complete new one, never half a
file. Temporary files are named ``.tmp-df<pid>-<name>.<random>``: a later run removes only such
files whose process has ended (a killed run's), never another program's ``.tmp-*`` file nor one a
live run is still writing. Outputs get the permissions of any new file (``0666`` less the umask),
not the ``0600`` of a bare temporary file.

The output-folder rule (:class:`OutputFolder`): a command writes only into a folder that is new,
empty, or holds its own earlier output, recognised by the marker file ``.directfusion-output``
(JSON: the command, a fingerprint of its inputs and settings, and the files that run wrote). A
folder holding anything else (the user's files, another command's output) is refused. A rerun
replaces the whole earlier output set (every file the marker lists), so no file of an earlier run
with other inputs or settings is left beside the new ones; a resumable command (``align``) keeps
the earlier files when the fingerprint matches, and refuses a different one unless forced.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import logging
import os
import re
import tempfile
from pathlib import Path
from typing import Any, Iterable, Iterator

from directfusion.errors import InputError, OutputError

log = logging.getLogger(__name__)

TMP_PREFIX = ".tmp-"
MARKER = ".directfusion-output"
MARKER_SCHEMA = "directfusion.output/1"
_OWN_TMP = re.compile(r"^\.tmp-df(\d+)-")

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_open",
    "prepare_output_dir",
    "check_output_file",
    "clean_stale_temporaries",
    "temporary_beside",
    "make_folders",
    "remove_created_folders",
    "OutputFolder",
    "MARKER",
    "read_marker",
    "fingerprint_of",
]


def _tmp_prefix(name: str) -> str:
    """This process's temporary-file prefix for ``name`` (the pid read now: workers are forked)."""
    return f"{TMP_PREFIX}df{os.getpid()}-{name}."


def _umask() -> int:
    """The process umask, read from /proc (thread-safe; ``os.umask`` must set it to read it)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)  # pragma: no cover - no /proc (not Linux)
    os.umask(mask)
    return mask


def _temporary_beside(path: Path) -> tuple[int, str, Path | None]:
    """A new temporary file beside ``path`` named for this process, with the permissions of a new
    file (mkstemp's 0600 would make every output private): ``(fd, its path, the outermost folder
    created for it or None)``. A missing parent folder is created here, at the first write, not
    when the path was checked (:func:`check_output_file`): a command that fails before writing
    leaves no empty folder behind."""
    created = None
    try:
        try:
            fd, tmp = tempfile.mkstemp(prefix=_tmp_prefix(path.name), dir=path.parent)
        except FileNotFoundError:
            created = make_folders(path.parent)
            fd, tmp = tempfile.mkstemp(prefix=_tmp_prefix(path.name), dir=path.parent)
        os.fchmod(fd, 0o666 & ~_umask())
    except OSError as e:
        remove_created_folders(path.parent, created)
        raise OutputError(f"cannot write here: {_describe_os_error(e)}", path) from e
    return fd, tmp, created


def temporary_beside(path: str | Path) -> tuple[str, Path | None]:
    """A new, empty temporary file beside ``path`` for a writer that renames it into place itself
    (e.g. the Rerun recording), named and permitted as :func:`atomic_open`'s: ``(its path, the
    outermost folder created for it or None)``; a writer that gives up removes the file and then
    the folders with :func:`remove_created_folders`."""
    fd, tmp, created = _temporary_beside(Path(path))
    os.close(fd)
    return tmp, created


def make_folders(folder: str | Path) -> Path | None:
    """Create ``folder`` and its missing parents; the outermost one created (None if it existed)."""
    folder = Path(folder)
    top = None
    p = folder
    while not p.exists() and p.parent != p:
        top, p = p, p.parent
    folder.mkdir(parents=True, exist_ok=True)
    return top


def remove_created_folders(folder: str | Path, top: Path | None) -> None:
    """Remove ``folder`` and its parents up to ``top`` (what :func:`make_folders` created), each
    only while empty: a failed writer leaves no empty folder it made, and never removes anything else."""
    if top is None:
        return
    p, top = Path(folder), Path(top)
    while p == top or top in p.parents:
        try:
            p.rmdir()
        except OSError:
            return
        p = p.parent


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
    fd, tmp, created = _temporary_beside(path)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            if fsync:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        _silent_unlink(tmp)
        remove_created_folders(path.parent, created)
        raise OutputError(f"cannot write: {_describe_os_error(e)}", path) from e
    except BaseException:
        _silent_unlink(tmp)
        remove_created_folders(path.parent, created)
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


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, owned by someone else
        return True
    return True


def _is_stale_temporary(name: str) -> bool:
    """A temporary file of :func:`atomic_open` whose process has ended (a killed run's)."""
    m = _OWN_TMP.match(name)
    return m is not None and not _pid_alive(int(m.group(1)))


def clean_stale_temporaries(folder: str | Path) -> int:
    """Remove the temporary files killed runs of directfusion left in ``folder`` (not recursive).

    Only ``.tmp-df<pid>-*`` files of processes that no longer run are removed: another program's
    ``.tmp-*`` files, and those of a run still writing, stay. Returns how many were removed.
    """
    n = 0
    folder = Path(folder)
    try:
        names = os.listdir(folder)
    except OSError:
        return 0
    for name in names:
        if _is_stale_temporary(name):
            _silent_unlink(folder / name)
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
    path. Existing folders are accepted (commands decide through :class:`OutputFolder` whether
    they may write there); temporary files a killed run of directfusion left in the folder are
    removed (:func:`clean_stale_temporaries`; subfolders are their writers' business).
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
    """Check that the file ``out`` may be written: not an input, its folder writable or creatable.

    Nothing is created here: a missing folder is made by the first write into it (:func:`atomic_open`),
    so a command refused or failing before its output leaves no empty folder. Returns the resolved path.
    """
    out_p = Path(out).expanduser()
    res = _resolved(out_p, "output")
    for inp in inputs:
        inp_r = _resolved(Path(inp).expanduser(), "input")
        if res == inp_r:
            raise OutputError(f"output would overwrite the input {inp}", out_p)
        if inp_r.is_dir() and _is_within(res, inp_r):
            raise OutputError(f"output file is inside the input folder {inp}", out_p)
    _check_creatable(res, out_p)
    if res.is_dir():
        raise OutputError("output path is a folder, expected a file", out_p)
    return res


def _check_creatable(res: Path, display: Path) -> None:
    """Check, creating nothing, that the file ``res`` can be made: the nearest existing folder
    above it is a writable folder on a writable file system, and no name is too long for it."""
    base = res.parent
    missing = False
    while True:
        try:
            os.stat(base)
            break
        except (FileNotFoundError, NotADirectoryError):  # not there (yet), or below a file: look higher
            missing, base = True, base.parent
        except OSError as e:  # a name too long, a symlink loop, a folder that cannot be searched
            raise OutputError(f"cannot write: {_describe_os_error(e)}", display) from None
    if not base.is_dir():
        raise OutputError(f"cannot create folder: {base} is not a folder", display.parent)
    try:
        name_max = os.pathconf(base, "PC_NAME_MAX")
        read_only = bool(os.statvfs(base).f_flag & os.ST_RDONLY)
    except OSError as e:
        raise OutputError(f"cannot write: {_describe_os_error(e)}", display) from None
    if len(os.fsencode(res.name)) > name_max:
        raise OutputError(f"cannot write: the file name is too long ({len(os.fsencode(res.name))} bytes; the file "
                          f"system takes {name_max})", display)
    if read_only or not os.access(base, os.W_OK | os.X_OK):
        where = f"folder {base} (to create {display.parent} in)" if missing else "folder"
        raise OutputError(f"cannot write: the {where} is not writable (permission denied or read-only)", display)


# -- the output-folder rule ----------------------------------------------------------------------
def _files_under(root: Path) -> list[str]:
    """Every file (or symlink) below ``root`` as a POSIX path relative to it, without following
    symlinked folders; the marker and temporary files are left out."""
    found: list[str] = []
    for d, dirs, files in os.walk(root, onerror=None, followlinks=False):
        rel = Path(d).relative_to(root)
        for name in files + [x for x in dirs if os.path.islink(os.path.join(d, x))]:
            if (rel == Path(".") and name == MARKER) or name.startswith(TMP_PREFIX):
                continue
            found.append((rel / name).as_posix())
    return sorted(found)


def _dirs_under(root: Path) -> list[Path]:
    """Every folder below ``root`` (symlinked folders not followed)."""
    return [Path(d) / x for d, dirs, _ in os.walk(root, followlinks=False) for x in dirs
            if not os.path.islink(os.path.join(d, x))]


def _safe_relpath(rel: Any) -> bool:
    """A marker's file name is trusted only when it stays inside the folder."""
    if not isinstance(rel, str) or not rel or "\0" in rel or rel.startswith("/") or "\\" in rel:
        return False
    return all(part not in ("", ".", "..") for part in rel.split("/"))


class OutputFolder:
    """An output folder a command has claimed under the output-folder rule (module docstring).

    ``OutputFolder.claim(out, command, inputs, fingerprint)`` checks and creates the folder and
    refuses one that holds anything but this command's earlier output; ``begin()``, just before the
    first write, removes the earlier output set (unless it resumes it) and writes the marker in
    state ``running``; ``finish()`` records the files of the complete output in the marker. Used as a context manager, a run that fails or is
    interrupted before writing anything leaves no trace: a folder it created is removed again, and
    a folder that was empty is left empty.

    ``resume=True`` (``align``): an earlier output with the same fingerprint is kept for the run to
    resume; one with another fingerprint is refused unless ``force``; ``force`` replaces it.
    Other commands replace an earlier output of theirs whatever its fingerprint.
    """

    def __init__(self, path: Path, command: str, fingerprint: str, created: bool, resumed: bool,
                 foreign: list[str], display: Path):
        self.path = path
        self.command = command
        self.fingerprint = fingerprint
        self.created = created  # this run created the folder
        self.resumed = resumed  # the earlier output is kept (align resume)
        self._foreign = foreign  # files the user added to an earlier output: never ours to remove
        self._display = display  # the path as the user gave it, for messages
        self._finished = False
        self._top: Path | None = None  # the outermost parent folder the claim created, if any
        self._previous: list[str] = []  # the earlier output set, removed by begin() unless resumed
        self._begun = False
        self.complete_earlier_run = False  # the folder holds a complete run with the same fingerprint
        self._dirs_before = set(_dirs_under(path))  # sub-folders that were there: never this run's to remove

    # -- claiming -------------------------------------------------------------------------------
    @classmethod
    def claim(cls, out: str | Path, command: str, inputs: Iterable[str | Path] = (), fingerprint: str = "",
              resume: bool = False, force: bool = False) -> "OutputFolder":
        """Check ``out`` for ``command`` and create it; nothing in it changes before :meth:`begin`."""
        display = Path(out).expanduser()
        top = display.absolute()  # the outermost folder this claim creates
        while not top.parent.exists() and top.parent != top:
            top = top.parent
        existed = top.exists()
        path = prepare_output_dir(out, inputs)
        prev = read_marker(path)
        everything = _files_under(path)
        if prev is None:
            if everything:
                raise OutputError(
                    f"output folder is not empty and holds no earlier `{command}` output ({len(everything)} "
                    f"file{'s' if len(everything) != 1 else ''}, e.g. {everything[0]}); choose a new or empty folder",
                    display)
            folder = cls(path, command, fingerprint, not existed, False, [], display)
            folder._top = top.resolve() if not existed else None
            return folder
        if prev.get("command") != command:
            raise OutputError(f"holds the output of `{prev.get('command')}` ({MARKER}); choose another folder "
                              f"for `{command}`", display)
        if prev.get("state") == "complete":
            listed = {f for f in prev.get("files", []) if _safe_relpath(f)}
            ours = [f for f in everything if f in listed]
        else:  # an unfinished run: everything but what the user had added before it is ours
            kept = {f for f in prev.get("foreign", []) if _safe_relpath(f)}
            ours = [f for f in everything if f not in kept]
        foreign = [f for f in everything if f not in set(ours)]
        same = prev.get("fingerprint") == fingerprint
        if resume and not force and not same:
            raise OutputError(f"holds a `{command}` run with other inputs or options; rerun with --force to "
                              "replace it, or choose another folder", display)
        folder = cls(path, command, fingerprint, False, resume and same and not force, foreign, display)
        folder._previous = ours
        folder.complete_earlier_run = same and prev.get("state") == "complete"
        return folder

    def begin(self) -> "OutputFolder":
        """Start writing: remove the earlier output set (unless resumed) and mark the folder unfinished.

        Commands call this just before their first write, so that a run stopped earlier (bad input
        found late, Ctrl-C during a long computation) leaves an earlier output untouched.
        """
        if not self._begun:
            if not self.resumed:
                self._remove(self._previous)
            try:
                self._write_marker("running", [])
            except BaseException:  # (disk full) before the context is entered: leave no folder it made
                self.abandon()
                raise
            self._begun = True
        return self

    def _remove(self, files: Iterable[str]) -> None:
        """Remove the earlier output set (files named relative to the folder, never outside it)."""
        root = self.path
        dirs: set[Path] = set()
        for rel in files:
            p = root / rel
            try:
                if not (p.parent.resolve() == root or root in p.parent.resolve().parents):
                    continue  # a symlinked folder leading outside: not ours to touch
                os.unlink(p)
            except OSError:
                continue
            dirs.update(q for q in p.parents if q != root and root in q.parents)
        for d in sorted(dirs, key=lambda q: len(q.parts), reverse=True):
            with contextlib.suppress(OSError):
                d.rmdir()  # only when empty

    def _write_marker(self, state: str, files: list[str]) -> None:
        doc = {"schema": MARKER_SCHEMA, "command": self.command, "fingerprint": self.fingerprint, "state": state,
               "files": files, "foreign": self._foreign}
        atomic_write_text(self.path / MARKER, json.dumps(doc, indent=1) + "\n")

    # -- finishing --------------------------------------------------------------------------------
    def finish(self) -> None:
        """Record the complete output set in the marker (every file below the folder but the user's)."""
        self.begin()
        foreign = set(self._foreign)
        self._write_marker("complete", [f for f in _files_under(self.path) if f not in foreign])
        self._finished = True

    @property
    def has_previous(self) -> bool:
        """An earlier output (or the user's files) is in the folder and untouched so far."""
        return bool(self._previous or self._foreign) and not self._begun

    def holds(self, file: str | Path | None) -> bool:
        """Whether ``file`` (an output named on the command line, e.g. ``--rerun run.rrd``; None or
        a word like ``spawn`` are not files) lies inside this folder."""
        if file is None or not Path(file).suffix:
            return False
        res = Path(file).expanduser().resolve()
        return self.path in res.parents

    @property
    def display(self) -> Path:
        """The folder as the user named it (for messages)."""
        return self._display

    def discard(self) -> None:
        """Remove everything this run wrote (and the folder, if it created it): a run that kept nothing."""
        foreign = set(self._foreign)
        self._remove([f for f in _files_under(self.path) if f not in foreign])
        self.abandon()

    def wrote_nothing(self) -> bool:
        return not [f for f in _files_under(self.path) if f not in set(self._foreign)]

    def abandon(self) -> None:
        """After a failed run: remove what claiming added when the run wrote nothing."""
        if self._finished or not self.wrote_nothing() or self._foreign or (self._previous and not self._begun):
            return
        _silent_unlink(self.path / MARKER)
        for d, _, _ in sorted(os.walk(self.path), key=lambda t: len(t[0]), reverse=True):
            if (Path(d) != self.path or self.created) and Path(d) not in self._dirs_before:  # one that existed stays
                with contextlib.suppress(OSError):
                    os.rmdir(d)  # only empty ones
        if self.created and self._top is not None:  # and the parents `-o a/b/c` created
            p = self.path.parent
            while p != self._top.parent and (p == self._top or self._top in p.parents):
                with contextlib.suppress(OSError):
                    p.rmdir()
                p = p.parent

    def __enter__(self) -> "OutputFolder":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abandon()
            self._prune()

    def _prune(self) -> None:
        """After a failed run that kept something: remove the sub-folders it created and left empty
        (writers that made a folder each and failed together: nothing of the run is in them)."""
        if not self.path.is_dir():
            return
        for d in sorted(_dirs_under(self.path), key=lambda q: len(q.parts), reverse=True):
            if d not in self._dirs_before:
                with contextlib.suppress(OSError):
                    d.rmdir()  # only when empty


def fingerprint_of(doc: Any) -> str:
    """A short hash of a JSON-able description of a run's inputs and settings (for the marker)."""
    text = json.dumps(doc, sort_keys=True, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def read_marker(folder: str | Path) -> dict[str, Any] | None:
    """The marker of an output folder (a dict), or None when there is none or it is not ours."""
    p = Path(folder) / MARKER
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as e:
        raise OutputError(f"cannot read the output marker: {getattr(e, 'strerror', None) or e}; remove it or "
                          "choose another folder", p) from None
    if not isinstance(doc, dict) or doc.get("schema") != MARKER_SCHEMA:
        raise OutputError(f"not a directfusion output marker (schema {MARKER_SCHEMA} expected); choose another folder", p)
    return doc

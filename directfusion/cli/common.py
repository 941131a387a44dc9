"""What every command shares: consoles, progress bars, summary tables, option types.

Output policy: results and summary tables go to stdout; progress bars, warnings and errors go to
stderr, so that ``directfusion info --json ... > out.json`` stays clean.
"""

from __future__ import annotations

import logging
import os
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence, TypeVar

from rich.console import Console
from rich.logging import RichHandler
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table
import typer

from directfusion.config import ConfigError
from directfusion.errors import DirectFusionError, InputError, Interrupted

T = TypeVar("T")

#: ``--rig`` of every command that reads captures (``open_capture``: the rig wins over the capture's own calibration)
RIG_OPTION = typer.Option(None, "--rig", "-r", help="Rig file or preset (tum-fr1|tum-fr2|tum-fr3|d415-paper) to read the capture with, in place of its own calibration (e.g. a calibrate result).")
#: ``--fps`` and ``--depth-scale`` of every command that reads captures: only image folders take
#: them (their files carry neither; ``open_capture`` refuses them for other captures)
FPS_OPTION = typer.Option(None, "--fps", help="Image folders whose file stems are frame numbers: frames per second (default 30).")
DEPTH_SCALE_OPTION = typer.Option(None, "--depth-scale", help="Image folders: metres per depth unit (Open3D recorder folders: 0.001, 1 mm).")

def _console(stderr: bool) -> Console:
    c = Console(stderr=stderr, soft_wrap=True)
    if not c.is_terminal:  # files and pipes: wide enough for the summary tables
        c = Console(stderr=stderr, soft_wrap=True, width=max(140, int(os.environ.get("COLUMNS", "0") or 0)))
    return c


out = _console(False)
err = _console(True)


def setup_logging(verbose: int) -> None:
    level = logging.WARNING if verbose <= 0 else logging.INFO if verbose == 1 else logging.DEBUG
    root = logging.getLogger("directfusion")
    root.handlers[:] = [RichHandler(console=err, show_time=False, show_path=verbose > 1, markup=False)]
    root.setLevel(level)
    root.propagate = False
    warnings.showwarning = _show_warning


_SHOW_WARNING = warnings.showwarning


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """numpy's floating-point RuntimeWarnings (overflow, invalid value) go to the debug log (``-vv``),
    not to stderr: code that can overflow checks the results it uses (non-finite figures are errors
    naming the file), so the warning tells a user nothing. Other warnings are shown as Python shows them."""
    if issubclass(category, RuntimeWarning):
        logging.getLogger("directfusion").debug("%s:%s: %s: %s", filename, lineno, category.__name__, message)
        return
    _SHOW_WARNING(message, category, filename, lineno, file, line)


def progress_enabled() -> bool:
    return os.environ.get("DIRECTFUSION_NO_PROGRESS", "") in ("", "0")


@contextmanager
def progress_bar(description: str, total: int | None, extra: str = "") -> Iterator["ProgressHandle"]:
    """A rich progress bar on stderr; ``handle.advance(n, **fields)`` updates it.

    ``extra`` is a format string over fields given to ``advance`` (e.g. ``"{fps:.1f} fps {state}"``).
    """
    columns = [
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TaskProgressColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    ]
    if extra:
        columns.append(TextColumn("{task.fields[extra]}"))
    prog = Progress(*columns, console=err, transient=False, disable=not progress_enabled() or not err.is_terminal)
    with prog:
        task = prog.add_task(description, total=total, extra="")
        yield ProgressHandle(prog, task, extra)


class ProgressHandle:
    def __init__(self, prog: Progress, task: int, extra: str):
        self._prog, self._task, self._extra = prog, task, extra

    def advance(self, n: int = 1, total: int | None = None, **fields: Any) -> None:
        """Add ``n`` done; ``total`` (when given) replaces the bar's total (work found on the way)."""
        kw: dict[str, Any] = {} if total is None else {"total": total}
        if self._extra and fields:
            try:
                kw["extra"] = self._extra.format(**fields)
            except (KeyError, ValueError):
                pass
        self._prog.update(self._task, advance=n, **kw)


class StageProgress:
    """One progress display with a bar per named stage: ``update(stage, done, total)``.

    For pipelines (the demo) whose stages report ``(done, total)`` through a callback.
    """

    def __init__(self) -> None:
        self._prog = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
            console=err, transient=False, disable=not progress_enabled() or not err.is_terminal,
        )
        self._tasks: dict[str, int] = {}

    def __enter__(self) -> "StageProgress":
        self._prog.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._prog.__exit__(*exc)

    def update(self, stage: str, done: int, total: int) -> None:
        if stage not in self._tasks:
            self._tasks[stage] = self._prog.add_task(stage, total=total)
        self._prog.update(self._tasks[stage], completed=done, total=total)


def track(iterable: Iterable[T], description: str, total: int | None = None) -> Iterator[T]:
    """Iterate with a progress bar."""
    if total is None and hasattr(iterable, "__len__"):
        total = len(iterable)  # type: ignore[arg-type]
    with progress_bar(description, total) as bar:
        for item in iterable:
            yield item
            bar.advance()


def summary_table(title: str, rows: Sequence[tuple[Any, ...]], columns: Sequence[str] = ("", "value")) -> Table:
    table = Table(title=title, title_justify="left", show_header=any(columns))
    for i, c in enumerate(columns):
        table.add_column(c, justify="left" if i == 0 else "right")
    for r in rows:
        table.add_row(*[_fmt(v) for v in r])
    return table


def print_summary(title: str, rows: Sequence[tuple[Any, ...]], columns: Sequence[str] = ("", "value")) -> None:
    out.print(summary_table(title, rows, columns))


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        if v == 0:
            return "0"
        a = abs(v)
        if 1e5 <= a < 1e12:  # timestamps and large counts: keep the digits
            return f"{v:.6f}".rstrip("0").rstrip(".")
        if a >= 1e12:
            return f"{v:.4e}"
        if a < 1e-3:
            return f"{v:.4g}"
        if a >= 100:
            return f"{v:.1f}"
        return f"{v:.4g}"
    return str(v)


def capture_out_dirs(captures: Sequence[str], out: Path, always_subfolders: bool = False) -> list[Path]:
    """The output folder of each capture: ``out`` for a single one (unless ``always_subfolders``),
    else ``out/<capture name>``: the file stem or folder name of the capture's resolved path
    (``dir/sub/..`` is ``dir``), never ``..``, absolute or hidden, unique regardless of case
    (repeated names get ``-2``, ``-3``, ...); every one lies inside ``out``."""
    if len(captures) == 1 and not always_subfolders:
        return [out]
    names: list[str] = []
    for c in captures:
        p = Path(c).expanduser().resolve()
        base = p.stem if p.is_file() else p.name
        base = "".join(ch if ch.isalnum() or ch in "-_.+@" else "_" for ch in base).strip(".") or "capture"
        name, k = base, 2
        while name.lower() in {x.lower() for x in names}:
            name, k = f"{base}-{k}", k + 1
        names.append(name)
    return [out / n for n in names]


@contextmanager
def cluster_session(address: str, readable: Sequence[str | Path], writable: Sequence[str | Path]) -> Iterator[Any]:
    """A :class:`directfusion.cli.cluster.Session` on ``address`` whose workers were checked to see the
    paths; prints the scheduler and its dashboard (stderr) once that is known to be fine."""
    # only for --scheduler: the cluster's Session code stays off every other command's start-up
    # (-X importtime: its module costs about as much as hashlib); it imports dask itself, in connect()
    from directfusion.cli import cluster

    with cluster.connect(address) as session:
        session.check_paths(readable, writable)
        err.print(f"Dask scheduler {address}: {session.threads} worker thread(s); dashboard "
                  f"{session.dashboard or 'off (the scheduler runs without one)'}", highlight=False)
        yield session


@contextmanager
def about(path: Any) -> Iterator[None]:
    """Errors raised inside that name no file are about ``path``, the command's input: the message
    names it (``error: <file>: <problem>``)."""
    try:
        yield
    except DirectFusionError as e:
        if e.path is None and str(path) not in str(e):
            raise e.about(path) from None
        raise


@contextmanager
def option_errors(**flags: str) -> Iterator[None]:
    """A config made from command-line options names the option at fault, not its field:
    ``option_errors(depth_scale="--depth-scale")`` turns ``depth_scale: expected a number >= 1e-06``
    into ``error: --depth-scale: expected a number >= 1e-06, got 1e-300`` (exit 1, one line).
    Configs check their declared bounds when they are made, so the command calls this before any work."""
    try:
        yield
    except ConfigError as e:
        if e.field in flags:
            raise InputError(f"{flags[e.field]}: {e.problem}") from None
        raise


@contextmanager
def writing_outputs(command: str, folder: Any) -> Iterator[None]:
    """The write phase of ``command`` into ``folder`` (an :class:`~directfusion.io.atomic.OutputFolder`).
    Each file is written atomically, so a Ctrl-C here leaves whole files and no temporary; the
    folder's marker still says the run is unfinished. The one line says so, and how to resume."""
    try:
        yield
    except Interrupted:
        raise
    except KeyboardInterrupt:
        raise Interrupted(f"{command} stopped while writing its outputs; the files written so far are kept whole in "
                          f"{folder.display}, not marked as a finished run; rerun the same command to start again") from None


def warn(message: str) -> None:
    err.print(f"[yellow]warning:[/] {message}", highlight=False)

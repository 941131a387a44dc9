"""``directfusion`` entry point: the command table and the one error handler.

Domain errors (:class:`~directfusion.errors.DirectFusionError`) become ``error: <message>`` on stderr
and exit code 1; usage errors exit with 2; anything unexpected is reported in one line as an
internal error (exit 3). ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import atexit
import errno
import functools
import logging
import os
import sys
import threading
import traceback

import typer
from rich.markup import escape

from directfusion import __version__
from directfusion.cli import common
from directfusion.errors import DirectFusionError, InputError, Interrupted

try:  # typer >= 0.20 vendors click as typer._click (click itself need not be installed)
    from typer._click.exceptions import ClickException as _ClickException
except ImportError:  # pragma: no cover - older typer builds on click itself
    from click import ClickException as _ClickException

app = typer.Typer(
    name="directfusion",
    help="RealSense / RGB-D captures to calibrated rigs, aligned frames and dense surfel maps, on a CPU.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)

log = logging.getLogger(__name__)

_state: dict = {"debug": False, "interrupt": None}

# usage errors (exit 2), typer.Exit / typer.Abort (click's own classes in older typer)
_CLICK_ERRORS = (_ClickException,)
_EXIT = (typer.Exit,)
_ABORT = (typer.Abort,)
_PATH_ERRNOS = {errno.ENAMETOOLONG, errno.ELOOP, errno.EACCES, errno.EPERM, errno.ENOTDIR, errno.EROFS}


def _version(value: bool) -> None:
    if value:
        common.out.print(f"directfusion {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    verbose: int = typer.Option(0, "--verbose", "-v", count=True, help="More log output (-vv for debug)."),
    debug: bool = typer.Option(False, "--debug", help="Show tracebacks for errors."),
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
) -> None:
    _state["debug"] = debug
    common.setup_logging(2 if debug and verbose < 2 else verbose)


def _guard(fn):
    """Keep a command's Ctrl-C account (:class:`Interrupted`): typer swallows the exception itself."""

    @functools.wraps(fn)
    def run(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except KeyboardInterrupt as e:
            _state["interrupt"] = e
            raise

    return run


def _register() -> None:
    # Command modules import their stage (torch, scipy, ...) inside the command function, so this
    # table stays cheap to build (tests/cli/test_startup.py).
    from directfusion.cli import align, calibrate, demo, evaluate, fuse, info, mesh, reconstruct, render, target, track

    # in the order of the chain: calibrate -> align -> track / fuse / reconstruct -> render -> evaluate
    app.command("demo", help="Run the whole chain on a synthetic D415 capture with exact ground truth (offline).")(_guard(demo.command))
    app.command("calibrate", help="Calibrate a rig (intrinsics, distortion, extrinsics) from checkerboard images.")(_guard(calibrate.command))
    app.command("target", help="Write a printable checkerboard (SVG/PDF) at exact scale.")(_guard(target.command))
    app.command("align", help="Register depth to the colour camera (the paper's W matrix, or exactly as rs.align).")(_guard(align.command))
    app.command("track", help="Track a registered capture with direct photometric Gauss-Newton: trajectory, keyframes, stats.")(_guard(track.command))
    app.command("fuse", help="Fuse a registered capture with given poses into a surfel map (map.ply, preview.png).")(_guard(fuse.command))
    app.command("reconstruct", help="The full real-time system (tracking, local mapping, loop closing, dense map): trajectory and surfel map.")(_guard(reconstruct.command))
    app.command("render", help="Render a surfel map as the rig's colour camera sees it from a pose (colour and depth PNG).")(_guard(render.command))
    app.command("mesh", help="Make a triangle mesh with vertex colours of a surfel map (binary PLY for MeshLab, Blender, Open3D).")(_guard(mesh.command))
    app.command("evaluate", help="ATE and RPE of an estimated trajectory against a ground truth (as evo).")(_guard(evaluate.command))
    app.command("info", help="Show what a capture, recording or rig holds.")(_guard(info.command))

_register()


def _interrupted(e: KeyboardInterrupt) -> int:
    """Ctrl-C: one line, what the command kept and how to resume (:class:`~directfusion.errors.Interrupted`)."""
    what = str(e) if isinstance(e, Interrupted) and str(e) else "stopped before the end; nothing half-written"
    common.err.print(f"interrupted: {escape(what)}", highlight=False, soft_wrap=True)
    return 130


def _log_compiles() -> None:
    """Say where a first run's extra seconds went: kernels compiled (then cached) by this run."""
    jit = sys.modules.get("directfusion.jit")  # only commands that ran kernels imported it
    done = jit.compiled() if jit is not None else {}
    if done:
        log.info("compiled %d kernels in %.1f s (the first run after an install or a change; later runs load "
                 "them from numba's cache)", len(done), sum(done.values()))


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    _state["debug"] = "--debug" in args
    try:
        _state["interrupt"] = None
        rv = app(args=args, prog_name="directfusion", standalone_mode=False)
        _log_compiles()
        if rv == 130:  # typer returns Ctrl-C as exit code 130; the command's account is kept by _guard
            return _interrupted(_state["interrupt"] or KeyboardInterrupt())
        return int(rv) if isinstance(rv, int) else 0
    except _EXIT as e:
        return e.exit_code
    except _ABORT as e:  # click turns Ctrl-C into Abort; the command's own account is the cause
        cause = e.__cause__ or e.__context__
        if isinstance(cause, KeyboardInterrupt):
            return _interrupted(cause)
        common.err.print("aborted", highlight=False)
        return 130
    except _CLICK_ERRORS as e:
        e.show(file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt as e:
        return _interrupted(e)
    except DirectFusionError as e:
        if _state["debug"]:
            traceback.print_exc()
        common.err.print(f"[bold red]error:[/] {escape(str(e))}", highlight=False, soft_wrap=True)
        return 1
    except Exception as e:  # noqa: BLE001 - the one place that turns surprises into a clean message
        if _state["debug"]:
            traceback.print_exc()
        if isinstance(e, OSError) and e.filename is not None and e.errno in _PATH_ERRNOS:
            # the system refused a path for what it is (too long, a symlink loop, no permission):
            # wherever in the code that surfaced, the path came from the user and is theirs to fix
            common.err.print(f"[bold red]error:[/] {escape(str(InputError(e.strerror, e.filename)))}",
                             highlight=False, soft_wrap=True)
            return 1
        msg = " ".join(f"{type(e).__name__}: {e}".split())
        common.err.print(
            f"[bold red]error:[/] internal error ({escape(msg)}); rerun with --debug for the traceback and please report it",
            highlight=False, soft_wrap=True,
        )
        return 3


def entry() -> None:
    """The ``directfusion`` command and ``python -m directfusion``: :func:`main`, then the process ends.

    Why not a plain return: once numba has loaded kernels, the interpreter's teardown frees its LLVM
    state object by object, a few tenths of a second of every run's wall time that no output needs
    (``bench/reconstruct.py`` counts it in the start-up). So when the command is done -- every output
    written, closed and renamed, no other thread and no child process alive -- the exit handlers run
    (logging's flush among them), the standard streams are flushed and the process ends with the
    command's exit code. Otherwise (numba never loaded, or something still running) it exits as usual.
    """
    rc = main()
    alive = [t for t in threading.enumerate() if t is not threading.main_thread() and not t.daemon]
    children = sys.modules.get("multiprocessing")
    if "numba" in sys.modules and not alive and not (children and children.active_children()):
        atexit._run_exitfuncs()
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):  # a closed pipe (``| head``) or stream: nothing left to say
                pass
        os._exit(rc)
    sys.exit(rc)


if __name__ == "__main__":  # pragma: no cover
    entry()

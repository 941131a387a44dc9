"""``directfusion`` entry point: the command table and the one error handler.

Domain errors (:class:`~directfusion.errors.DirectFusionError`) become ``error: <message>`` on stderr
and exit code 1; usage errors exit with 2; anything unexpected is reported in one line as an
internal error (exit 3). ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import errno
import sys
import traceback

import typer
from rich.markup import escape

from directfusion import __version__
from directfusion.cli import common
from directfusion.errors import DirectFusionError, InputError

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

_state = {"debug": False}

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


def _register() -> None:
    # Command modules import their stage (torch, scipy, ...) inside the command function, so this
    # table stays cheap to build (tests/cli/test_startup.py).
    from directfusion.cli import align, calibrate, demo, evaluate, fuse, info, reconstruct, render, target, track

    # in the order of the chain: calibrate -> align -> track / fuse / reconstruct -> render -> evaluate
    app.command("demo", help="Run the whole chain on a synthetic D415 capture with exact ground truth (offline).")(demo.command)
    app.command("calibrate", help="Calibrate a rig (intrinsics, distortion, extrinsics) from checkerboard images.")(calibrate.command)
    app.command("target", help="Write a printable checkerboard (SVG/PDF) at exact scale.")(target.command)
    app.command("align", help="Register depth to the colour camera (the paper's W matrix, or exactly as rs.align).")(align.command)
    app.command("track", help="Track a registered capture with direct photometric Gauss-Newton: trajectory, keyframes, stats.")(track.command)
    app.command("fuse", help="Fuse a registered capture with given poses into a surfel map (map.ply, preview.png).")(fuse.command)
    app.command("reconstruct", help="The full real-time system (tracking, local mapping, loop closing, dense map): trajectory and surfel map.")(reconstruct.command)
    app.command("render", help="Render a surfel map as the rig's colour camera sees it from a pose (colour and depth PNG).")(render.command)
    app.command("evaluate", help="ATE and RPE of an estimated trajectory against a ground truth (as evo).")(evaluate.command)
    app.command("info", help="Show what a capture, recording or rig holds.")(info.command)

_register()


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    _state["debug"] = "--debug" in args
    try:
        rv = app(args=args, prog_name="directfusion", standalone_mode=False)
        return int(rv) if isinstance(rv, int) else 0
    except _EXIT as e:
        return e.exit_code
    except _ABORT:
        common.err.print("aborted", highlight=False)
        return 130
    except _CLICK_ERRORS as e:
        e.show(file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        common.err.print("interrupted", highlight=False)
        return 130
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


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

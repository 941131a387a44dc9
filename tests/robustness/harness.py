"""Run one (command, fault) case and check everything the reliability issue promises.

A case copies the pristine inputs its command variant names into a fresh case folder, lets the
fault break one of them, checksums every input, runs the real CLI (in-process through a runner
such as ``tests/conftest.py::cli``, or in a subprocess, or in a subprocess inside a private mount
namespace for read-only folders and full disks) and then checks:

* no traceback, no "internal error", exit code not 3 (and no death by signal or timeout);
* an error (exit != 0) leaves exactly one ``error: ...`` line, the last line of stderr, naming the
  file (one of the fault's names) and matching the fault's problem; stderr holds nothing but that
  line and warnings;
* a reported skip (exit 0 where the command's policy is to skip bad frames) warns naming the file;
* every input byte-identical (sha256 of every file and the set of files/folders under the inputs);
* no ``.tmp-*`` file left anywhere, nothing written to the working directory;
* every file the run left in its outputs is complete and valid for its type (PNG decodes, YAML /
  JSON parse, TUM trajectories parse, PLY sizes add up, a capture folder with ``capture.yaml``
  opens and decodes every frame); after a failure the command's completion markers are absent,
  and a fault detected when opening the inputs (``level="open"``) leaves no new file at all.
"""

from __future__ import annotations

import builtins
import contextlib
import errno
import hashlib
import io
import json
import os
import re
import shlex
import shutil
import stat
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

import numpy as np

from robustness.corpus import (
    FAULTS,
    PLACEHOLDER_KINDS,
    Effect,
    Fault,
    FaultContext,
    Inputs,
    NotApplicable,
    Sandbox,
)

__all__ = [
    "Variant",
    "Command",
    "Case",
    "Outcome",
    "CliResult",
    "InProcessRunner",
    "available_commands",
    "cases",
    "run_case",
    "CaseNotRunnable",
    "tree_state",
    "validate_file",
    "validate_tree",
    "enospc_after",
    "can_unshare",
    "subprocess_argv",
    "run_subprocess",
    "render_markdown",
]

TMP_PREFIX = ".tmp-"
ESCAPED = 99  # pseudo exit code: an exception (or sys.exit) escaped main() in-process
_PH = re.compile(r"\{(\w+)(?::(\w+))?\}")
_ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")
TESTS_DIR = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------------------------
# declarations
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Variant:
    """One way of calling a command: ``argv`` with placeholders (``{capture}``, ``{out_file:json}``)."""

    label: str
    argv: tuple[str, ...]
    requires: tuple[str, ...] = ()  # modules that must be importable (e.g. a reader on another branch)
    faults: tuple[str, ...] | None = None  # only these faults (slow variants); None: every fault of its kinds

    def missing(self) -> str | None:
        """Why this variant cannot run on this branch, or None."""
        import importlib.util

        for mod in self.requires:
            try:
                if importlib.util.find_spec(mod) is None:
                    return f"{mod} is not on this branch yet"
            except ImportError:
                return f"{mod} is not on this branch yet"
        return None

    @property
    def placeholders(self) -> list[tuple[str, str | None]]:
        seen, out = set(), []
        for a in self.argv:
            for m in _PH.finditer(a):
                if m.group(1) not in seen:
                    seen.add(m.group(1))
                    out.append((m.group(1), m.group(2)))
        return out

    @property
    def inputs(self) -> list[str]:
        return [p for p, _ in self.placeholders if PLACEHOLDER_KINDS[p] not in ("out_dir", "out_file")]


@dataclass(frozen=True)
class Command:
    """A CLI command under test (see ``robustness/commands.py``).

    ``reads_frames``: whether it decodes frame pixels (``info`` does not: frame-level faults may
    pass unnoticed). ``frame_faults``: ``"error"`` or ``"skip-or-error"`` (its documented policy
    skips bad frames with a warning). ``markers``: output paths (templates) that announce a complete
    run and must not exist after a failure. ``tolerate``: fault name -> reason, for faults this
    command legitimately does not notice (the case then only has to stay clean).
    """

    name: str
    variants: tuple[Variant, ...]
    reads_frames: bool = True
    frame_faults: str = "error"
    markers: tuple[str, ...] = ()
    tolerate: dict[str, str] = field(default_factory=dict)
    baseline: bool = True
    issue: str = ""

    def __hash__(self) -> int:
        return hash(self.name)


def available_commands() -> set[str]:
    """Names of the commands registered in the CLI on this branch."""
    from directfusion.cli.app import app

    return {c.name or c.callback.__name__ for c in app.registered_commands}


@dataclass(frozen=True)
class Case:
    command: Command
    variant: Variant
    fault: Fault | None
    target: str | None
    subprocess: bool = False  # run in a real subprocess (the fault's representative case for this command)

    @property
    def id(self) -> str:
        v = f"[{self.variant.label}]" if self.variant.label else ""
        return f"{self.command.name}{v}::{self.fault.name if self.fault else 'good-input'}"

    def expectation(self) -> str:
        """``ok`` | ``error`` | ``skip-or-error`` | ``any`` (clean error or success)."""
        f = self.fault
        if f is None:
            return "ok"
        if f.name in self.command.tolerate:
            return "any"
        if f.level == "frames":
            if not self.command.reads_frames:
                return "any"
            return self.command.frame_faults
        return "error"


def cases(commands: Iterable[Command], faults: Sequence[Fault] = FAULTS, baseline: bool = True) -> list[Case]:
    """Every (command variant, fault) pair where the variant takes an input of the fault's kind.

    Output faults (``level="write"``) run once per command, on its first variant with that output
    (how a command writes does not depend on which input variant it read). A fault marked
    ``subprocess`` runs in a subprocess on the first variant it applies to, in-process elsewhere.
    """
    out = []
    for cmd in commands:
        seen_write: set[str] = set()
        seen_sub: set[str] = set()
        for var in cmd.variants:
            if baseline and cmd.baseline:
                out.append(Case(cmd, var, None, None))
            for f in faults:
                if var.faults is not None and f.name not in var.faults:
                    continue
                target = next((p for p, _ in var.placeholders if PLACEHOLDER_KINDS[p] in f.kinds), None)
                if target is None:
                    continue
                if f.level == "write":
                    if f.name in seen_write:
                        continue
                    seen_write.add(f.name)
                sub = f.subprocess and f.name not in seen_sub
                if sub:
                    seen_sub.add(f.name)
                out.append(Case(cmd, var, f, target, sub))
    return out


# ------------------------------------------------------------------------------------------------
# runners
# ------------------------------------------------------------------------------------------------
@dataclass
class CliResult:
    code: int
    stdout: str
    stderr: str


class InProcessRunner:
    """``directfusion ARGS`` in this process (what ``tests/conftest.py::cli`` does, without pytest)."""

    def __call__(self, *args: str) -> CliResult:
        from directfusion.cli.app import main

        o, e = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(o), contextlib.redirect_stderr(e):
            code = main([str(a) for a in args])
        return CliResult(code, o.getvalue(), e.getvalue())


def subprocess_argv() -> list[str]:
    """The real entry point: ``.venv/bin/directfusion`` beside this interpreter, else ``python -m``."""
    exe = Path(sys.executable).parent / "directfusion"
    if exe.is_file() and os.access(exe, os.X_OK):
        return [str(exe)]
    return [sys.executable, "-m", "directfusion"]


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["DIRECTFUSION_NO_PROGRESS"] = "1"
    env["COLUMNS"] = "200"
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    env.pop("PYTEST_CURRENT_TEST", None)
    return env


_UNSHARE: bool | None = None


def can_unshare() -> bool:
    """Whether ``unshare -rm`` may mount a tmpfs here (a private user + mount namespace)."""
    global _UNSHARE
    if _UNSHARE is None:
        if shutil.which("unshare") is None:
            _UNSHARE = False
        else:
            try:
                r = subprocess.run(["unshare", "-rm", "sh", "-c", "d=$(mktemp -d) && mount -t tmpfs -o size=4k tmpfs $d "
                                    "&& umount $d; rc=$?; rmdir $d; exit $rc"],
                                   capture_output=True, timeout=20)
                _UNSHARE = r.returncode == 0
            except (OSError, subprocess.SubprocessError):
                _UNSHARE = False
    return _UNSHARE


_ENOSPC_SHIM = """
import sys
sys.path.insert(0, {tests!r})
from robustness.harness import enospc_after
from directfusion.cli.app import main
with enospc_after({base!r}, {free!r}):
    rc = main(sys.argv[1:])
sys.exit(rc)
"""


def run_subprocess(argv: Sequence[str], cwd: Path, sandbox: Sandbox | None = None, case_dir: Path | None = None,
                   timeout: float = 180.0, base: Sequence[str] | None = None) -> CliResult:
    """Run ``base + argv`` (default: the ``directfusion`` entry point) in a subprocess, in ``sandbox``.

    ``full`` and ``readonly-mount`` sandboxes run inside ``unshare -rm`` with a tmpfs mounted at
    ``sandbox.path``; what the command left there is copied back to ``sandbox.path`` afterwards
    (the tmpfs vanishes with the namespace) so that the usual checks see it.
    """
    case_dir = Path(case_dir if case_dir is not None else cwd)
    cmd = list(base if base is not None else subprocess_argv()) + list(argv)
    if sandbox is not None and sandbox.mode == "enospc":
        cmd = [sys.executable, "-c", _ENOSPC_SHIM.format(tests=str(TESTS_DIR), base=str(sandbox.path),
                                                           free=sandbox.free)] + list(argv)
    observed = None
    if sandbox is not None and sandbox.mode in ("full", "readonly-mount"):
        observed = case_dir / ".observed"
        observed.mkdir()
        mnt = shlex.quote(str(sandbox.path))
        if sandbox.mode == "full":
            setup = (f"mount -t tmpfs -o size=64k tmpfs {mnt} || exit 97; "
                     f"head -c 1048576 /dev/zero > {mnt}/.filler 2>/dev/null; ")
        else:
            setup = f"mount -t tmpfs -o size=64k,ro tmpfs {mnt} || exit 97; "
        script = (setup + '"$@"; rc=$?; '
                  f"cp -a {mnt}/. {shlex.quote(str(observed))}/ 2>/dev/null; rm -f {shlex.quote(str(observed))}/.filler; "
                  "exit $rc")
        cmd = ["unshare", "-rm", "sh", "-c", script, "sh"] + cmd
    try:
        r = subprocess.run(cmd, cwd=cwd, env=_child_env(), capture_output=True, text=True, timeout=timeout)
        res = CliResult(r.returncode, r.stdout, r.stderr)
    except subprocess.TimeoutExpired as e:
        res = CliResult(-9, _text(e.stdout), _text(e.stderr) + f"\n<timeout after {timeout:.0f} s>")
    if observed is not None:
        if res.code == 97:
            raise RuntimeError(f"sandbox set-up failed: {res.stderr.strip()}")
        shutil.copytree(observed, sandbox.path, dirs_exist_ok=True, symlinks=True)
        shutil.rmtree(observed)
    return res


def _text(b: Any) -> str:
    if b is None:
        return ""
    return b.decode("utf-8", "replace") if isinstance(b, bytes) else str(b)


# ------------------------------------------------------------------------------------------------
# an injected full disk (in-process)
# ------------------------------------------------------------------------------------------------
class _Budget:
    def __init__(self, base: Path, free: int):
        self.base = str(Path(base).resolve())
        self.free = int(free)
        self.exhausted = False

    def covers(self, path: Any) -> bool:
        try:
            p = os.path.realpath(os.fspath(path))
        except (TypeError, ValueError):
            return False
        return p == self.base or p.startswith(self.base + os.sep)

    def take(self, n: int) -> int:
        """How many of ``n`` bytes fit; raises ENOSPC when none do."""
        if n and self.free <= 0:
            self.exhausted = True
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        k = min(n, self.free)
        self.free -= k
        return k


class _FullFile:
    """A writable file object whose writes stop with ENOSPC when the budget runs out."""

    def __init__(self, f: Any, budget: _Budget):
        self._f, self._b = f, budget

    def write(self, data):
        k = self._b.take(len(data))
        if k < len(data):
            self._f.write(data[:k])
            self._b.exhausted = True
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return self._f.write(data)

    def writelines(self, lines):
        for ln in lines:
            self.write(ln)

    def __enter__(self):
        self._f.__enter__()
        return self

    def __exit__(self, *exc):
        return self._f.__exit__(*exc)

    def __iter__(self):
        return iter(self._f)

    def __getattr__(self, name):
        return getattr(self._f, name)


@contextlib.contextmanager
def enospc_after(base: str | Path, free: int) -> Iterator[_Budget]:
    """Within the block, files written under ``base`` fail with ENOSPC after ``free`` bytes.

    Patches ``open`` (``builtins``, ``io``; ``os.fdopen`` goes through ``io.open``) and ``os.write``: every write the
    product makes from Python in this process. Writers in C (``cv2.imwrite``) and worker processes
    started with ``spawn`` are not covered (``budget.exhausted`` tells whether a write was refused);
    the tmpfs sandbox covers both.
    """
    budget = _Budget(Path(base), free)
    real_open, real_io_open, real_write = builtins.open, io.open, os.write

    def writing(mode: str) -> bool:
        return any(c in mode for c in "wax+")

    def fake_open(file, mode="r", *a, **kw):
        f = real_open(file, mode, *a, **kw)
        if writing(mode) and not isinstance(file, int) and budget.covers(file):
            return _FullFile(f, budget)
        if writing(mode) and isinstance(file, int) and budget.covers(f"/proc/self/fd/{file}"):
            return _FullFile(f, budget)
        return f

    def fake_write(fd, data):
        if budget.covers(f"/proc/self/fd/{fd}"):
            k = budget.take(len(data))
            return real_write(fd, bytes(data[:k]))
        return real_write(fd, data)

    builtins.open, io.open, os.write = fake_open, fake_open, fake_write  # os.fdopen calls io.open
    try:
        yield budget
    finally:
        builtins.open, io.open, os.write = real_open, real_io_open, real_write


# ------------------------------------------------------------------------------------------------
# file-tree state and validity
# ------------------------------------------------------------------------------------------------
def _sha256(p: Path) -> str:
    h = hashlib.sha256()
    with open(p, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def tree_state(root: Path, skip: Callable[[Path], bool] | None = None) -> dict[str, str]:
    """``relative path -> sha256`` of every file under ``root`` (``"<dir>"`` for folders)."""
    root = Path(root)
    out: dict[str, str] = {}
    if not root.exists() and not root.is_symlink():
        return out
    if root.is_file():
        return {".": _sha256(root)}
    for dirpath, dirnames, filenames in os.walk(root):
        d = Path(dirpath)
        for n in dirnames:
            p = d / n
            if skip and skip(p):
                continue
            out[str(p.relative_to(root))] = "<link>" if p.is_symlink() else "<dir>"
        for n in filenames:
            p = d / n
            if skip and skip(p):
                continue
            try:
                out[str(p.relative_to(root))] = "<link>" if p.is_symlink() else _sha256(p)
            except OSError as e:
                out[str(p.relative_to(root))] = f"<unreadable: {e.strerror}>"
    return out


def diff_states(before: dict[str, str], after: dict[str, str]) -> list[str]:
    d = []
    for k in sorted(set(before) | set(after)):
        if k not in after:
            d.append(f"removed {k}")
        elif k not in before:
            d.append(f"added {k}")
        elif before[k] != after[k]:
            d.append(f"changed {k}")
    return d


_PLY_TYPES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
              "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}


def validate_file(p: Path) -> str | None:
    """None when ``p`` is complete and valid for its type, else the problem."""
    import cv2
    import yaml

    suffix = p.suffix.lower()
    try:
        data = p.read_bytes()
    except OSError as e:
        return f"unreadable ({e.strerror})"
    try:
        if suffix in (".png", ".jpg", ".jpeg"):
            from directfusion.io.images import read_image_bytes

            read_image_bytes(p)
            if cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) is None:
                return "image does not decode"
        elif suffix in (".yaml", ".yml"):
            if yaml.safe_load(data.decode("utf-8")) is None:
                return "empty YAML"
        elif suffix == ".json":
            json.loads(data.decode("utf-8"))
        elif suffix == ".tum":
            from directfusion.io.trajectory import parse_tum

            parse_tum(data.decode("utf-8"), str(p))
        elif suffix == ".ply":
            return _validate_ply(data)
        elif suffix in (".txt", ".md", ".csv"):
            data.decode("utf-8")
    except Exception as e:  # noqa: BLE001 - any failure to read back is the finding
        return f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
    return None


def _validate_ply(data: bytes) -> str | None:
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        return "PLY header incomplete"
    header = data[:end].decode("ascii", "replace").splitlines()
    fmt = next((ln.split()[1] for ln in header if ln.startswith("format")), "")
    if fmt != "binary_little_endian":
        return None  # ascii PLY: header complete is all we check
    size, count, stride = 0, 0, 0
    for ln in header + ["element end 0"]:
        parts = ln.split()
        if parts[:1] == ["element"]:
            size += count * stride
            count, stride = int(parts[2]), 0
        elif parts[:1] == ["property"]:
            if parts[1] == "list":
                return None  # variable size: not checked
            stride += _PLY_TYPES.get(parts[1], 0)
    body = len(data) - (end + len(b"end_header\n"))
    if body != size:
        return f"PLY body is {body} bytes, header says {size}"
    return None


def validate_tree(root: Path, only: set[str] | None = None) -> list[str]:
    """Problems of the files under ``root`` (restricted to the relative paths ``only`` if given)."""
    problems = []
    root = Path(root)
    if not root.exists():
        return problems
    files = [root] if root.is_file() else [p for p in root.rglob("*") if p.is_file()]
    for p in files:
        rel = "." if p == root else str(p.relative_to(root))
        if only is not None and rel not in only:
            continue
        if p.name.startswith(TMP_PREFIX):
            continue  # reported separately
        prob = validate_file(p)
        if prob:
            problems.append(f"{rel}: {prob}")
    if root.is_dir():
        for d in [root] + [p for p in root.rglob("*") if p.is_dir()]:
            meta = d / "capture.yaml"
            if meta.is_file() and (only is None or str(meta.relative_to(root)) in only):
                prob = _validate_capture(d)
                if prob:
                    problems.append(f"{d.relative_to(root) if d != root else '.'}: {prob}")
    return problems


def _validate_capture(folder: Path) -> str | None:
    from directfusion.errors import DirectFusionError
    from directfusion.io.capture_folder import CaptureFolder

    try:
        cap = CaptureFolder(folder)
        for i in range(len(cap)):
            cap.frame(i)
    except DirectFusionError as e:
        return f"capture folder does not read back: {e}"
    return None


# ------------------------------------------------------------------------------------------------
# running a case
# ------------------------------------------------------------------------------------------------
@dataclass
class Outcome:
    case: str
    command: str
    variant: str
    fault: str
    expect: str
    mode: str = ""
    code: int | None = None
    result: str = ""  # error | skip | ok | not read | tolerated | n/a | not run
    message: str = ""
    stderr: str = ""
    violations: list[str] = field(default_factory=list)
    seconds: float = 0.0
    reason: str = ""

    @property
    def passed(self) -> bool:
        return not self.violations

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in ("case", "command", "variant", "fault", "expect", "mode", "code",
                                             "result", "message", "violations", "seconds", "reason")}


class CaseNotRunnable(Exception):
    """The case cannot run here (missing pristine input, no sandbox); the message says why."""


def _materialise(case: Case, inputs: Inputs, case_dir: Path) -> dict[str, str]:
    values: dict[str, str] = {}
    ind = case_dir / "in"
    ind.mkdir(parents=True, exist_ok=True)
    for ph, arg in case.variant.placeholders:
        kind = PLACEHOLDER_KINDS[ph]
        if kind == "out_dir":
            values[ph] = str(case_dir / "out")
            continue
        if kind == "out_file":
            values[ph] = str(case_dir / "outputs" / f"result.{arg or 'out'}")
            continue
        src = inputs.path(ph)
        if src is None:
            if case.fault is not None and case.target == ph and case.fault.kind == "board":
                dst = ind / ph
                values[ph] = str(dst)  # the fault makes this input itself
                continue
            why = inputs.unavailable.get(ph, "not available on this branch/machine")
            raise CaseNotRunnable(f"pristine input {ph}: {why}")
        dst = ind / ph / src.name
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.is_dir():
            shutil.copytree(src, dst)
        else:
            shutil.copyfile(src, dst)
        values[ph] = str(dst)
    return values


@contextlib.contextmanager
def _chdir(path: Path) -> Iterator[None]:
    old = os.getcwd()
    os.chdir(path)
    try:
        yield
    finally:
        os.chdir(old)


def _render_argv(variant: Variant, values: dict[str, str]) -> list[str]:
    return [_PH.sub(lambda m: values[m.group(1)], a) for a in variant.argv]


def _stderr_lines(text: str) -> list[str]:
    return [ln.rstrip() for ln in _ANSI.sub("", text).splitlines() if ln.strip()]


_WARN = re.compile(r"^(warning:|WARNING\s)")


def run_case(case: Case, inputs: Inputs, case_dir: Path, runner: Callable[..., Any] | None = None,
             force_subprocess: bool = False, timeout: float = 180.0, seed: int = 0,
             in_process: bool = False) -> Outcome:
    """Run ``case`` in the empty folder ``case_dir``; returns its :class:`Outcome` (violations listed).

    ``runner(*args)`` runs the CLI in-process (default :class:`InProcessRunner`); subprocess mode is
    used when the fault asks for it, for sandboxes, or when ``force_subprocess``; ``in_process``
    keeps faults that ask for a subprocess in-process (for fake commands in the harness's own tests).
    Raises :class:`CaseNotRunnable` (with the reason) when the case cannot run here.
    """
    case_dir = Path(case_dir)
    case_dir.mkdir(parents=True, exist_ok=True)
    why = case.variant.missing()
    if why:
        raise CaseNotRunnable(why)
    oc = Outcome(case.id, case.command.name, case.variant.label, case.fault.name if case.fault else "good-input",
                 case.expectation())
    values = _materialise(case, inputs, case_dir)
    effect = Effect(())
    if case.fault is not None:
        for need in case.fault.needs:
            if need == "unshare" and not can_unshare():
                raise CaseNotRunnable("needs a private mount namespace (unshare -rm), not available here")
        ctx = FaultContext(case_dir, case.target, values, inputs, (case.variant.inputs or [None])[0],
                           np.random.default_rng(seed))
        try:
            effect = case.fault.make(ctx)
        except NotApplicable as e:
            oc.result, oc.reason = "n/a", str(e)
            return oc
    argv = _render_argv(case.variant, values)
    cwd = case_dir / "cwd"
    cwd.mkdir()
    in_dir = case_dir / "in"
    sandbox = effect.sandbox
    wants = case.subprocess and not in_process
    mode = "subprocess" if (force_subprocess or wants) else "in-process"
    restore: Callable[[], None] | None = None
    if sandbox is not None and sandbox.mode == "readonly":
        if os.geteuid() != 0:
            sandbox.path.chmod(stat.S_IRUSR | stat.S_IXUSR | stat.S_IRGRP | stat.S_IXGRP)
            restore = lambda: sandbox.path.chmod(0o755)  # noqa: E731
        elif can_unshare():
            sandbox = Sandbox("readonly-mount", sandbox.path)
            mode = "subprocess+ro-tmpfs"
        else:
            raise CaseNotRunnable("running as root (chmod does not stop writes) and no mount namespace for a "
                                  "read-only tmpfs")
    elif sandbox is not None and sandbox.mode == "full":
        mode = "subprocess+full-tmpfs"
    elif sandbox is not None and sandbox.mode == "enospc" and mode == "subprocess":
        mode = "subprocess+enospc"
    elif sandbox is not None and sandbox.mode == "enospc":
        mode = "in-process+enospc"
    oc.mode = mode

    def outside_inputs(p: Path) -> bool:
        return p == in_dir or in_dir in p.parents

    in_before = tree_state(in_dir)
    out_before = tree_state(case_dir, skip=outside_inputs)
    injected: bool | None = None  # in-process ENOSPC: whether a write was refused
    t0 = time.perf_counter()
    try:
        if mode.startswith("subprocess"):
            res = run_subprocess(argv, cwd, sandbox if sandbox is not None and sandbox.mode != "readonly" else None,
                                  case_dir, timeout)
        else:
            run = runner or InProcessRunner()
            with _chdir(cwd):
                try:
                    if sandbox is not None and sandbox.mode == "enospc":
                        with enospc_after(sandbox.path, sandbox.free) as budget:
                            res = run(*argv)
                        injected = budget.exhausted
                    else:
                        res = run(*argv)
                except (Exception, SystemExit) as e:  # main() must turn everything into an exit code
                    res = CliResult(ESCAPED, "", f"<{type(e).__name__} escaped main(): {e}>")
    finally:
        if restore is not None:
            restore()
    oc.seconds = time.perf_counter() - t0
    oc.code = res.code
    if res.code == 0 and sandbox is not None and sandbox.mode == "enospc" and not injected:
        # the command's writes never went through this process's patched I/O (worker processes)
        oc.result, oc.reason = "n/a", "the injected ENOSPC was not reached (writes happen in worker processes); disk-full covers it"
        return oc
    oc.stderr = _ANSI.sub("", res.stderr)
    _check(case, oc, res, effect, values, case_dir, in_dir, in_before, out_before, outside_inputs)
    return oc


def _check(case: Case, oc: Outcome, res: Any, effect: Effect, values: dict[str, str], case_dir: Path, in_dir: Path,
           in_before: dict[str, str], out_before: dict[str, str], outside_inputs: Callable[[Path], bool]) -> None:
    v = oc.violations
    lines = _stderr_lines(res.stderr)
    errors = [ln for ln in lines if ln.startswith("error:")]
    warnings = [ln for ln in lines if _WARN.match(ln)]
    oc.message = errors[-1] if errors else (warnings[0] if warnings else "")
    both = res.stdout + res.stderr
    if "Traceback (most recent call last)" in both:
        v.append("traceback in the output")
    if "internal error" in res.stderr or res.code == 3:
        v.append("internal error (exit 3): an unexpected exception escaped")
    if res.code == ESCAPED:
        v.append(f"an exception escaped the CLI's main(): {res.stderr.strip()[:200]}")
    elif res.code is not None and res.code < 0:
        v.append(f"killed by signal {-res.code} or timed out")
    # data safety
    in_after = tree_state(in_dir)
    for d in diff_states(in_before, in_after):
        v.append(f"input modified: {d}")
    leftovers = [str(p.relative_to(case_dir)) for p in case_dir.rglob(TMP_PREFIX + "*")]
    if leftovers:
        v.append(f"temporary files left: {', '.join(sorted(leftovers)[:3])}")
    if any((case_dir / "cwd").iterdir()):
        v.append(f"wrote into the working directory: {', '.join(p.name for p in (case_dir / 'cwd').iterdir())}")
    out_after = tree_state(case_dir, skip=outside_inputs)
    new = {k for k in out_after if out_after[k] != "<dir>" and out_before.get(k) != out_after[k]}
    new = {k for k in new if not Path(k).name.startswith(TMP_PREFIX) and not k.startswith("cwd")}
    for prob in validate_tree(case_dir, only=new):
        v.append(f"invalid output {prob}")
    markers = [_PH.sub(lambda m: values.get(m.group(1), m.group(0)), t) for t in case.command.markers]
    markers_rel = {str(Path(m).relative_to(case_dir)) for m in markers if Path(m).is_relative_to(case_dir)}
    exp = oc.expect
    if res.code == 0:
        oc.result = "ok"
        if exp == "error":
            v.append("exit 0 on bad input")
        if exp == "skip-or-error" or (exp == "any" and warnings):
            named = [w for w in warnings if any(n in w for n in effect.names)]
            if exp == "skip-or-error" and not named:
                v.append("exit 0 without a warning naming the bad file (a silent hole)")
            elif named:
                oc.result, oc.message = "skip", named[0]
        if exp in ("ok", "skip-or-error"):
            for m in markers_rel:
                if m not in out_after:
                    v.append(f"exit 0 but {m} is missing")
        if exp == "ok" and errors:
            v.append("exit 0 with an error line")
        if exp == "any" and oc.result == "ok" and case.fault is not None:
            # the command legitimately did not look at the broken part (info decodes no pixels)
            oc.result = "not read" if case.fault.level == "frames" and not case.command.reads_frames else "tolerated"
            oc.reason = case.command.tolerate.get(case.fault.name, "the command decodes no frames")
        return
    oc.result = "error"
    if exp == "ok":
        v.append(f"good input failed: {oc.message or lines[-1:] }")
        return
    if len(errors) != 1:
        v.append(f"expected one 'error:' line on stderr, got {len(errors)}")
    elif lines[-1] != errors[0]:
        v.append("the error is not the last line of stderr (multi-line message?)")
    others = [ln for ln in lines if not ln.startswith("error:") and not _WARN.match(ln)]
    if others:
        v.append(f"other output on stderr: {others[0][:120]!r}")
    if errors:
        msg = errors[-1]
        if effect.names and not any(n in msg for n in effect.names):
            v.append(f"message does not name the file (any of {list(effect.names)[:2]})")
        if case.fault is not None and not re.search(case.fault.problem, msg, re.IGNORECASE):
            v.append(f"message does not state the problem (/{case.fault.problem}/)")
    for m in markers_rel:
        if m in out_after and out_before.get(m) != out_after[m]:
            v.append(f"failed run left the completion marker {m}")
    # a folder the failed run created holds something useful (a late failure's partial output), or is gone
    made = [k for k, h in out_after.items() if h == "<dir>" and k not in out_before and not k.startswith("cwd")]
    empty = [k for k in made if not any(out_after[f] != "<dir>" and Path(f).is_relative_to(k) for f in out_after)]
    if empty:
        v.append(f"failed run left an empty folder it created: {', '.join(sorted(empty)[:3])}")
    # what was there before (an earlier output, the user's files) is byte-identical after a failure
    changed = [k for k, h in out_before.items() if not k.startswith("cwd") and out_after.get(k) != h]
    if changed:
        v.append(f"failed run changed what was there before: {', '.join(sorted(changed)[:3])}")
    if case.fault is not None and case.fault.level == "open":
        if new:
            v.append(f"bad input detected on opening, yet files were written: {', '.join(sorted(new)[:3])}")


# ------------------------------------------------------------------------------------------------
# the table
# ------------------------------------------------------------------------------------------------
def _md(s: str) -> str:
    return s.replace("|", "\\|").replace("\n", " ")


def render_markdown(outcomes: Sequence[Outcome], faults: Sequence[Fault], commands: Sequence[Command],
                    header: str = "") -> str:
    """The fault x command x observed outcome table (``bench/robustness_table.md``)."""
    lines = [header.rstrip(), ""] if header else []
    by_fault: dict[str, list[Outcome]] = {}
    for o in outcomes:
        by_fault.setdefault(o.fault, []).append(o)
    names = [c.name for c in commands]
    lines += ["## Summary: fault x command", "",
              "| fault | kind | " + " | ".join(names) + " |",
              "|---|---|" + "---|" * len(names)]
    for f in [None, *faults]:
        fname = "good-input" if f is None else f.name
        row = [fname, "-" if f is None else ", ".join(f.kinds)]
        for c in names:
            cell = [o for o in by_fault.get(fname, []) if o.command == c]
            row.append(" ".join(_cell(o) for o in cell) if cell else "")
        lines.append("| " + " | ".join(_md(x) for x in row) + " |")
    lines += ["", "Cell: `exit code` + result per command variant; **FAIL** marks a broken promise, "
              "`n/a` a fault that does not apply, `skipped` a case that could not run here (see reasons).", "",
              "## Every case", "",
              "| case | mode | expected | exit | result | message (stderr) | problems |",
              "|---|---|---|---|---|---|---|"]
    for o in outcomes:
        lines.append("| " + " | ".join(_md(x) for x in (
            o.case, o.mode or "-", o.expect, "-" if o.code is None else str(o.code), o.result,
            o.message[:160] or o.reason[:160], "; ".join(o.violations)[:240] or "none")) + " |")
    lines += ["", "## Faults", "", "| fault | kind | level | what | message must match |", "|---|---|---|---|---|"]
    for f in faults:
        lines.append("| " + " | ".join(_md(x) for x in (f.name, ", ".join(f.kinds), f.level, f.description,
                                                          f"`{f.problem}`")) + " |")
    return "\n".join(lines) + "\n"


def _cell(o: Outcome) -> str:
    tag = f"[{o.variant}]" if o.variant else ""
    if o.result in ("n/a", "not run"):
        return f"{tag}{'n/a' if o.result == 'n/a' else 'skipped'}"
    res = f"{tag}{o.code} {o.result}"
    return res if o.passed else res + " **FAIL**"

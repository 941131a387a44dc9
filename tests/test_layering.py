"""The package's layering, computed from the source: no import cycle between its rooms, the core
depends on nothing above it, ``io/`` on the core alone (and the kernel decorator, ``jit``).

A room is a subpackage (``slam``, ``io``, ...; ``fixtures`` and ``targets`` too, installed as
``directfusion.fixtures`` / ``directfusion.targets`` from the repository's top level) or a
top-level module (``rig``, ``config``, ...).
Every ``import`` counts, function-local ones and ``TYPE_CHECKING`` ones included: a cycle hidden
inside a function is still a cycle for the reader and for the next refactor.
"""

from __future__ import annotations

import ast
import io
import tokenize
from collections import defaultdict
from pathlib import Path

from conftest import ROOT

PKG = ROOT / "directfusion"
#: the package's other folders: installed as ``directfusion.<name>`` (pyproject.toml's package-dir)
EXTRA = ("fixtures", "targets")

#: the core: plain data types and maths every stage shares; imports only itself
CORE = {"directfusion", "errors", "camera", "geometry", "rig", "frame", "config", "yamlfile", "preprocess"}


def _sources() -> dict[str, Path]:
    """``{package name: folder}`` of the package and its extra folders."""
    return {"directfusion": PKG, **{f"directfusion.{n}": PKG.parent / n for n in EXTRA if (PKG.parent / n).is_dir()}}


def _module(name: str, root: Path, path: Path) -> str:
    parts = [name, *path.relative_to(root).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _room(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def _is_module(name: str) -> bool:
    for pkg, root in _sources().items():
        if name == pkg or name.startswith(pkg + "."):
            p = root.joinpath(*name[len(pkg):].split(".")[1:])
            if p.is_dir() or p.with_suffix(".py").is_file():
                return True
    return False


def imports() -> dict[tuple[str, str], list[str]]:
    """``{(room, imported room): ["module:line imports name", ...]}`` over the whole package."""
    edges: dict[tuple[str, str], list[str]] = defaultdict(list)
    files = [(name, root, p) for name, root in _sources().items() for p in sorted(root.rglob("*.py"))]
    for name, root, path in files:
        mod = _module(name, root, path)
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(up + ([node.module] if node.module else []))
                # ``from directfusion import rig`` imports the module directfusion.rig
                targets = [f"{base}.{a.name}" if _is_module(f"{base}.{a.name}") else base for a in node.names]
            else:
                continue
            for t in dict.fromkeys(targets):
                if t == "directfusion" or t.startswith("directfusion."):
                    a, b = _room(mod), _room(t)
                    if a != b:
                        edges[(a, b)].append(f"{mod}:{node.lineno} imports {t}")
    return dict(edges)


def cycles(edges) -> list[list[str]]:
    """The strongly connected components of more than one room (Tarjan), each sorted."""
    graph: dict[str, set[str]] = defaultdict(set)
    for a, b in edges:
        graph[a].add(b)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted({r for e in edges for r in e}):
        if v not in index:
            visit(v)
    return found


def _report(edges, pairs) -> str:
    return "\n".join(f"{a} -> {b}: {'; '.join(edges[(a, b)][:3])}" for a, b in pairs)


def test_the_analysis_sees_function_local_and_relative_imports(tmp_path, monkeypatch):
    pkg = tmp_path / "directfusion"
    (pkg / "io").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "rig.py").write_text("def load():\n    from directfusion.io import yamlfile\n")
    (pkg / "io" / "__init__.py").write_text("from ..rig import load\n")
    (pkg / "io" / "yamlfile.py").write_text("")
    monkeypatch.setitem(globals(), "PKG", pkg)
    e = imports()
    assert set(e) == {("rig", "io"), ("io", "rig")}
    assert cycles(e) == [["io", "rig"]]


def test_no_import_cycle_between_rooms():
    edges = imports()
    found = cycles(edges)
    assert not found, "\n".join(
        f"cycle {' <-> '.join(c)}:\n" + _report(edges, [(a, b) for a, b in edges if a in c and b in c]) for c in found)


def test_the_core_imports_nothing_above_it():
    edges = imports()
    bad = sorted((a, b) for a, b in edges if a in CORE and b not in CORE)
    assert not bad, _report(edges, bad)


#: what io/ may import besides the core: the kernel decorator (it imports nothing of the package;
#: io/png.py's unfilter is a kernel)
IO_ALSO = {"jit"}


def test_io_imports_only_the_core():
    edges = imports()
    bad = sorted((a, b) for a, b in edges if a == "io" and b not in CORE | IO_ALSO)
    assert not bad, _report(edges, bad)


#: third-party modules that are slow to import (torch ~3 s, scipy's solvers ~0.5 s, Open3D, Dask,
#: the Rerun SDK...; tests/cli/test_startup.py keeps them off the CLI's start-up and reconstruct's
#: frame path): a function-local import of one of these is its own reason
HEAVY = frozenset({"torch", "kornia", "open3d", "dask", "distributed", "rerun", "skimage", "scipy", "matplotlib",
                   "pyrealsense2", "mrcal"})
_NOT_A_REASON = ("noqa", "type:", "pragma", "fmt:")


def _comments(text: str) -> dict[int, str]:
    """``{line: comment text}`` of ``text`` (tokenize: a ``#`` inside a string is no comment)."""
    out: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        if tok.type == tokenize.COMMENT:
            body = tok.string.lstrip("#").strip()
            if body and not body.startswith(_NOT_A_REASON):
                out[tok.start[0]] = body
    return out


def unexplained_local_imports() -> list[str]:
    """Function-local imports in the package that are neither of a :data:`HEAVY` module nor explained
    by a comment: on the statement's own line(s), or on the comment line just above the run of
    import statements it belongs to. Everything else belongs at the module's top."""
    bad = []
    for name, root in _sources().items():
        for path in sorted(root.rglob("*.py")):
            text = path.read_text(encoding="utf-8")
            lines = text.splitlines()
            comments = _comments(text)
            tree = ast.parse(text)
            ends = {n.end_lineno: n for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom))}
            local = [n for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
                     for n in ast.walk(f) if isinstance(n, (ast.Import, ast.ImportFrom))]
            for node in dict.fromkeys(local):
                mods = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
                if getattr(node, "level", 0) == 0 and all(m.split(".")[0] in HEAVY for m in mods):
                    continue
                if any(i in comments for i in range(node.lineno, node.end_lineno + 1)):
                    continue
                above = node.lineno - 1  # the line above the run of imports this one is part of
                while above in ends:
                    above = ends[above].lineno - 1
                if above in comments and lines[above - 1].lstrip().startswith("#"):
                    continue
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno}: {lines[node.lineno - 1].strip()}")
    return bad


def test_the_local_import_check_sees_reasons_and_heavy_modules(tmp_path, monkeypatch):
    pkg = tmp_path / "directfusion"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text(
        "import os\n\n\n"
        "def f():\n"
        "    import torch\n"                                   # heavy: fine
        "    import json\n"                                    # no reason: flagged
        "    import re  # noqa: F401\n"                        # a linter pragma is no reason: flagged
        "    s = '# not a comment'; import csv\n"              # '#' in a string: flagged
        "    # the stage pulls OpenCV: on use only\n"
        "    from directfusion import b\n"                     # the comment above: fine
        "    from directfusion.b import (\n        c,\n    )\n"  # the run the comment heads: fine
        "\n"
        "    from directfusion.b import d  # why: here\n"      # its own comment: fine
        "    import scipy.sparse, pickle\n"                    # not all heavy: flagged
    )
    monkeypatch.setitem(globals(), "ROOT", tmp_path)
    monkeypatch.setitem(globals(), "PKG", pkg)
    monkeypatch.setitem(globals(), "EXTRA", ())
    got = [line.split(": ", 1)[1] for line in unexplained_local_imports()]
    assert got == ["import json", "import re  # noqa: F401", "s = '# not a comment'; import csv",
                   "import scipy.sparse, pickle"]


def test_function_local_imports_are_heavy_or_explained():
    """Function-local imports only for heavy modules or with a comment saying why (issue 17):
    a local import hides a dependency from the reader and from the layering checks above."""
    bad = unexplained_local_imports()
    assert not bad, "move these to the module's top, or say why they are local:\n" + "\n".join(bad)

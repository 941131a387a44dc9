"""Reading the YAML files directfusion uses (rigs, capture.yaml, configs, boards, scenes).

One loader, so that every such file reads the same numbers and fails the same way: a one-line
error of the caller's domain class that names the file and says whether it is missing,
unreadable, not YAML (with the line), or not a mapping.

The loader is PyYAML's safe loader with four changes (see CONVENTIONS.md, "YAML files"):

* **Numbers as YAML 1.2 reads them.** PyYAML resolves plain scalars by YAML 1.1, where a float
  needs a dot (``1e-3`` and ``2e-4`` are strings there, ``1.0e-3`` a float, ``1.5e3`` a string).
  A user who writes ``depth_scale: 2e-4`` means a number; so does YAML 1.2. Floats here are every
  1.1 float plus ``[-+]?(\\.[0-9]+|[0-9]+(\\.[0-9]*)?)([eE][-+]?[0-9]+)?``.
* **Duplicate keys are errors** naming the key and both lines (PyYAML keeps the last silently,
  so a second ``fx:`` further down a rig would quietly win).
* **Bounded documents.** Aliases share one parsed node, but whatever walks the result (an error
  message's ``repr``, a copy, a YAML dump) expands them: nine levels of nine aliases are 9⁹
  values from a few hundred bytes. A document whose aliases expand to more than
  :data:`MAX_VALUES` values, that nests deeper than :data:`MAX_DEPTH` (PyYAML composes
  recursively: 5000 levels exhaust Python's stack), that refers to itself, or that uses more than
  :data:`MAX_ALIASES` aliases is rejected before anything is built from it.
* **Integers of at most** :data:`MAX_INT_DIGITS` digits (Python refuses to convert more than 4300
  digits, with a ``ValueError`` PyYAML does not turn into a YAML error).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import yaml
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

from directfusion.errors import DirectFusionError

__all__ = ["read_yaml_mapping", "load_yaml", "dump_yaml", "YamlLimitError", "MAX_VALUES", "MAX_DEPTH", "MAX_ALIASES",
           "MAX_INT_DIGITS"]

MAX_VALUES = 100_000  # scalars, lists and mappings of the document with every alias expanded
MAX_DEPTH = 64  # nested lists/mappings, aliases expanded
MAX_ALIASES = 1_000
MAX_INT_DIGITS = 64

_FLOAT_1_2 = re.compile(r"""^(?:
      [-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    | [-+]?(?:[0-9][0-9_]*)[eE][-+]?[0-9]+
    | [-+]?\.[0-9_]+(?:[eE][-+]?[0-9]+)?
    | [-+]?[0-9][0-9_]*(?::[0-5]?[0-9])+\.[0-9_]*
    | [-+]?\.(?:inf|Inf|INF)
    | \.(?:nan|NaN|NAN))$""", re.X)


class YamlLimitError(yaml.MarkedYAMLError):
    """A valid YAML document that exceeds a bound of this loader (or repeats a key)."""


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader with YAML 1.2 floats, duplicate-key errors and bounded documents."""

    def __init__(self, stream):
        super().__init__(stream)
        self._aliases = 0
        self._nodes = 0
        self._depth = 0

    # -- scanning: PyYAML's scanner reads ahead over nested openings (each may start a key) in
    # quadratic time, so the depth is bounded already here, before any token is parsed ----------
    def fetch_flow_collection_start(self, TokenClass):
        if self.flow_level >= MAX_DEPTH:
            raise YamlLimitError(None, None, f"nested more than {MAX_DEPTH} levels deep", self.get_mark())
        super().fetch_flow_collection_start(TokenClass)

    def add_indent(self, column):
        if len(self.indents) >= MAX_DEPTH and self.indent < column:
            raise YamlLimitError(None, None, f"nested more than {MAX_DEPTH} levels deep", self.get_mark())
        return super().add_indent(column)

    # -- composing: depth and alias count while parsing, expansion after -------------------------
    def compose_node(self, parent, index):
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent):
            self._aliases += 1
            if self._aliases > MAX_ALIASES:
                raise YamlLimitError(None, None, f"more than {MAX_ALIASES} aliases (*name)", event.start_mark)
        else:
            self._nodes += 1
            if self._nodes > MAX_VALUES:
                raise YamlLimitError(None, None, f"more than {MAX_VALUES} values", event.start_mark)
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                raise YamlLimitError(None, None, f"nested more than {MAX_DEPTH} levels deep", event.start_mark)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def compose_document(self):
        node = super().compose_document()
        _check_expansion(node)
        return node

    # -- constructing ---------------------------------------------------------------------------
    def construct_mapping(self, node, deep=False):
        if isinstance(node, MappingNode):
            seen: dict[Any, Node] = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    first = seen.setdefault(key, key_node)
                except TypeError:  # an unhashable key: SafeConstructor reports it
                    continue
                if first is not key_node:
                    raise YamlLimitError(None, None, f"duplicate key {_brief(key)} (first at line {first.start_mark.line + 1})",
                                         key_node.start_mark)
        return super().construct_mapping(node, deep=deep)

    def construct_yaml_int(self, node):
        digits = sum(ch.isdigit() for ch in node.value)
        if digits > MAX_INT_DIGITS:
            raise YamlLimitError(None, None, f"integer of {digits} digits (at most {MAX_INT_DIGITS})", node.start_mark)
        return super().construct_yaml_int(node)


_Loader.add_constructor("tag:yaml.org,2002:int", _Loader.construct_yaml_int)
_Loader.yaml_implicit_resolvers = {
    ch: [(tag, rx) for tag, rx in resolvers if tag != "tag:yaml.org,2002:float"]
    for ch, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_Loader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT_1_2, list("-+0123456789."))
for _ch in list("-+0123456789."):  # floats before ints, as PyYAML orders them
    _res = _Loader.yaml_implicit_resolvers[_ch]
    _res.sort(key=lambda r: r[0] != "tag:yaml.org,2002:float")


class _Dumper(yaml.SafeDumper):
    """PyYAML's safe dumper resolving plain scalars as :class:`_Loader` does.

    So a string that reads as a 1.2 float (a capture named ``1e5``) is written quoted and reads
    back as the same string.
    """


_Dumper.yaml_implicit_resolvers = _Loader.yaml_implicit_resolvers


def dump_yaml(doc: Any, **kwargs: Any) -> str:
    """``doc`` as YAML text that :func:`load_yaml` reads back identically (``yaml.dump`` options)."""
    kwargs.setdefault("sort_keys", False)
    return yaml.dump(doc, Dumper=_Dumper, **kwargs)


def _brief(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _children(node: Node) -> list[Node]:
    if isinstance(node, SequenceNode):
        return node.value
    if isinstance(node, MappingNode):
        return [n for pair in node.value for n in pair]
    return []


def _check_expansion(root: Node | None) -> None:
    """Reject a node graph that refers to itself or whose aliases expand beyond the bounds.

    Iterative (the graph may be as deep as the composer allowed) and linear in the number of
    distinct nodes: each node's expanded size and depth are computed once.
    """
    if root is None:
        return
    size: dict[int, int] = {}
    depth: dict[int, int] = {}
    open_: set[int] = {id(root)}
    stack: list[tuple[Node, Any]] = [(root, iter(_children(root)))]
    while stack:
        node, it = stack[-1]
        child = next(it, None)
        if child is None:
            stack.pop()
            open_.discard(id(node))
            kids = _children(node)
            size[id(node)] = min(MAX_VALUES + 1, 1 + sum(size[id(k)] for k in kids))
            depth[id(node)] = 1 + max((depth[id(k)] for k in kids), default=0) if not isinstance(node, ScalarNode) else 0
            if size[id(node)] > MAX_VALUES:
                raise YamlLimitError(None, None, f"its aliases expand to more than {MAX_VALUES} values", node.start_mark)
            if depth[id(node)] > MAX_DEPTH:
                raise YamlLimitError(None, None, f"its aliases nest it more than {MAX_DEPTH} levels deep", node.start_mark)
        elif id(child) in open_:
            raise YamlLimitError(None, None, "an alias refers to the list or mapping that contains it", child.start_mark)
        elif id(child) not in size:
            open_.add(id(child))
            stack.append((child, iter(_children(child))))


def load_yaml(text: str) -> Any:
    """The YAML document ``text`` by this module's loader; raises :class:`yaml.YAMLError`."""
    loader = _Loader(text)
    try:
        return loader.get_single_data()
    finally:
        loader.dispose()


def read_yaml_mapping(path: str | Path, error: type[DirectFusionError], what: str, empty_ok: bool = False) -> dict[str, Any]:
    """The mapping at the top of the YAML file ``path``; ``{}`` for an empty file when ``empty_ok``.

    Raises ``error`` (a :class:`DirectFusionError` subclass) naming ``path``; ``what`` names the
    kind of file in messages (``"rig file"``, ``"config file"``...).
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{what} not found", p) from None
    except IsADirectoryError:
        raise error(f"is a folder, expected a {what}", p) from None
    except (OSError, UnicodeDecodeError) as e:
        raise error(f"cannot read {what}: {getattr(e, 'strerror', None) or e}", p) from None
    try:
        doc = load_yaml(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        if isinstance(e, YamlLimitError):
            raise error(f"line {mark.line + 1}: {problem}" if mark is not None else problem, p) from None
        raise error(f"not valid YAML{where}: {problem}", p) from None
    if doc is None and empty_ok:
        return {}
    if not isinstance(doc, dict):
        raise error(f"not a {what}: expected a YAML mapping", p)
    return doc

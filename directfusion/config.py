"""Typed configurations: dataclasses built from plain dicts / YAML, their bounds and their one validator.

Every command builds its components from one config dataclass and writes it, as it ran, to
``config.yaml`` beside its outputs (kiss-icp style), so that a run can be reproduced from its
output folder alone.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import re
from pathlib import Path
from typing import Any, Mapping, TypeVar

from directfusion.errors import DirectFusionError, brief
from directfusion.yamlfile import read_yaml_mapping

__all__ = ["ConfigError", "Bounds", "option", "check_value", "validate", "validated", "to_plain", "from_mapping",
           "load_config_file"]

log = logging.getLogger(__name__)

T = TypeVar("T")


class ConfigError(DirectFusionError):
    """A configuration value is unknown, of the wrong type or out of its bounds.

    ``field`` is the option's name when one option is at fault (``None`` for a rule between
    options); :func:`from_mapping` uses it to name the option by its full path.
    """

    def __init__(self, message: str, path: str | Path | None = None, field: str | None = None,
                 problem: str | None = None):
        super().__init__(message, path)
        self.field = field
        if problem is not None:
            self.problem = problem


# -- declared bounds and the one validator -----------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Bounds:
    """What values one option admits (declared with :func:`option`, checked by :func:`validate`)."""

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    choices: tuple | None = None  # allowed values (for a tuple option: allowed items)
    odd: bool = False
    none: bool = False  # None (YAML null) allowed
    finite: bool = True  # floats must be finite

    def describe(self) -> str:
        if self.choices is not None:
            return "one of " + ", ".join(str(c) for c in self.choices)
        lo = _bound(self.ge if self.ge is not None else self.gt)
        hi = _bound(self.le if self.le is not None else self.lt)
        if lo is not None and hi is not None:
            return f"in {'[' if self.ge is not None else '('}{lo}, {hi}{']' if self.le is not None else ')'}"
        if lo is not None:
            return f"{'>=' if self.ge is not None else '>'} {lo}"
        if hi is not None:
            return f"{'<=' if self.le is not None else '<'} {hi}"
        return ""

    def admits(self, v) -> bool:
        return not ((self.ge is not None and not v >= self.ge) or (self.gt is not None and not v > self.gt)
                    or (self.le is not None and not v <= self.le) or (self.lt is not None and not v < self.lt))


_NO_BOUNDS = Bounds()


def _bound(x: float | None) -> str | None:
    """A bound as the user would type it: whole numbers in full (``4294967295``, not ``4.29497e+09``)."""
    if x is None:
        return None
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"


def option(default: Any = dataclasses.MISSING, *, default_factory: Any = dataclasses.MISSING,
           ge: float | None = None, gt: float | None = None, le: float | None = None, lt: float | None = None,
           choices=None, odd: bool = False, none: bool = False, finite: bool = True) -> Any:
    """A dataclass field whose bounds are declared once, here, and checked by :func:`validate`.

    ``ge``/``gt``/``le``/``lt`` bound a number, ``choices`` lists the values of a text option (or
    the items of a tuple option), ``odd`` asks for an odd integer, ``none`` admits YAML ``null``.
    """
    b = Bounds(ge, gt, le, lt, None if choices is None else tuple(choices), odd, none, finite)
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata={"bounds": b})
    return dataclasses.field(default=default, metadata={"bounds": b})


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _kind(default: Any) -> str:
    if isinstance(default, bool):
        return "true/false"
    if isinstance(default, int):
        return "an integer"
    if isinstance(default, float):
        return "a number"
    if isinstance(default, str):
        return "text"
    if isinstance(default, Path):
        return "a path"
    return "a list"


def check_value(name: str, value: Any, default: Any, bounds: Bounds = _NO_BOUNDS) -> Any:
    """``value`` of option ``name`` converted to the type of its ``default`` and checked against
    ``bounds``; raises :class:`ConfigError` (``field`` = ``name``) naming what is expected.

    Ints are accepted for floats, lists for tuples and text for paths; ``null`` only where the
    default is ``None`` or the bounds admit it. Options whose default is ``None``, a mapping or a
    nested config are not checked here.
    """
    def bad(what: str) -> ConfigError:
        problem = f"expected {what}, got {'null' if value is None else brief(value)}"
        return ConfigError(f"{name}: {problem}", field=name, problem=problem)

    if default is None or isinstance(default, Mapping) or dataclasses.is_dataclass(default):
        return value
    if value is None:
        if bounds.none:
            return None
        raise bad(_kind(default))
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise bad("true/false")
        return value
    if isinstance(default, (int, float)):
        is_int = isinstance(value, int) and not isinstance(value, bool)
        if isinstance(default, int):
            if not is_int:
                raise bad("an integer" + (f" {bounds.describe()}" if bounds.describe() else ""))
        else:
            if not (is_int or isinstance(value, float)):
                raise bad("a number" + (f" {bounds.describe()}" if bounds.describe() else ""))
            value = float(value)
            if bounds.finite and not math.isfinite(value):
                raise bad("a finite number")
        if not bounds.admits(value):
            raise bad(("an integer " if isinstance(default, int) else "a number ") + bounds.describe())
        if bounds.odd and value % 2 == 0:
            raise bad("an odd integer")
        return value
    if isinstance(default, str):
        if not isinstance(value, str):
            raise bad("text")
        if bounds.choices is not None and value not in bounds.choices:
            raise bad(bounds.describe())
        return value
    if isinstance(default, Path):
        if not isinstance(value, (str, Path)):
            raise bad("a path")
        return Path(value)  # config.yaml stores paths as text
    if isinstance(default, (tuple, list)):
        if not isinstance(value, (tuple, list)):
            raise bad("a list")
        if bounds.choices is not None:
            wrong = [v for v in value if v not in bounds.choices]
            if wrong:
                raise bad(f"items from {', '.join(str(c) for c in bounds.choices)} ({brief(wrong[0])} is not one)")
        return tuple(value) if isinstance(default, tuple) else list(value)
    return value


def _prototype(f: dataclasses.Field) -> Any:
    """A value of the type an option whose default is ``None`` holds when set (from its
    annotation, ``int | None`` -> 0), or None when the annotation does not say."""
    ann = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    kinds = {k for k in ("bool", "int", "float", "str") if re.search(rf"\b{k}\b", ann)}
    if len(kinds) == 1:
        return {"bool": False, "int": 0, "float": 0.0, "str": ""}[kinds.pop()]
    return None


def validate(obj: Any) -> None:
    """Check every option of the config dataclass ``obj`` against its declared type and bounds
    (:func:`option`), converting in place (ints to floats, lists to tuples, text to paths).

    Called by each config's ``__post_init__``; rules between options stay there, raising
    :class:`ConfigError` too.
    """
    for f in dataclasses.fields(obj):
        if not f.init:
            continue
        value = getattr(obj, f.name)
        default = _default(f)
        if default is None and value is not None:
            default = _prototype(f)  # an option left open by default: checked once it is given
        new = check_value(f.name, value, default, f.metadata.get("bounds", _NO_BOUNDS))
        if new is not value:
            object.__setattr__(obj, f.name, new)


def validated(cls: type[T]) -> type[T]:
    """Class decorator for a config whose options have no rules between them: its
    ``__post_init__`` is :func:`validate`. Put it under ``@dataclass`` (applied first, so that the
    generated ``__init__`` calls it); a config with such rules writes its own ``__post_init__``."""
    if "__post_init__" in cls.__dict__:
        raise TypeError(f"{cls.__name__} has its own __post_init__: call validate(self) there")

    def __post_init__(self) -> None:
        validate(self)

    cls.__post_init__ = __post_init__
    return cls


def to_plain(obj: Any) -> Any:
    """Dataclasses, paths, tuples and numpy scalars to YAML-friendly Python values."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, Mapping):
        return {str(k): to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if hasattr(obj, "item") and callable(obj.item) and getattr(obj, "shape", None) == ():
        return obj.item()
    return obj


def from_mapping(cls: type[T], data: Mapping[str, Any] | None, where: str = "config", base: T | None = None) -> T:
    """Build dataclass ``cls`` from ``data``; nested dataclass fields recurse; unknown keys are errors.

    Options ``data`` does not give keep their defaults, or the values of ``base`` when given. A
    nested section starts from the enclosing class's default for it (e.g. ``ReconstructConfig``'s
    own ``tracker`` defaults), not from the nested class's bare defaults. Every value is checked by
    :func:`check_value` (the validator each config's ``__post_init__`` runs too), and every error
    names the option by its path from ``where``.

    Options that moved into a sub-config are listed by the class in ``MOVED_KEYS`` (a ``ClassVar``
    ``{"old_name": "section.new_name"}``): such a key of an earlier ``config.yaml`` is read in its
    new place, with one warning naming each, so that the files earlier runs wrote still load; one
    given in both places is refused.
    """
    data = dict(data or {})
    fields = {f.name: f for f in dataclasses.fields(cls)}
    _move_keys(data, getattr(cls, "MOVED_KEYS", {}), fields, where)
    unknown = set(data) - set(fields)
    if unknown:
        raise ConfigError(f"{where}: unknown option(s) {', '.join(sorted(unknown))}; known: {', '.join(fields)}")
    kwargs = {}
    if base is not None:
        kwargs = {f.name: getattr(base, f.name) for f in dataclasses.fields(cls) if f.init}
    for name, value in data.items():
        f = fields[name]
        ftype = f.type if not isinstance(f.type, str) else None
        default = getattr(base, name) if base is not None else _default(f)
        if dataclasses.is_dataclass(default) and isinstance(value, Mapping):
            kwargs[name] = from_mapping(type(default), value, f"{where}.{name}", base=default)
        elif ftype is not None and dataclasses.is_dataclass(ftype) and isinstance(value, Mapping):
            kwargs[name] = from_mapping(ftype, value, f"{where}.{name}")
        elif dataclasses.is_dataclass(default):
            raise ConfigError(f"{where}.{name}: expected a mapping of options, got {'null' if value is None else brief(value)}")
        else:
            if default is None and value is not None:
                default = _prototype(f)
            try:
                kwargs[name] = check_value(name, value, default, f.metadata.get("bounds", _NO_BOUNDS))
            except ConfigError as e:
                raise ConfigError(f"{where}.{name}: {e.problem}") from None
    try:
        return cls(**kwargs)
    except ConfigError as e:
        if e.field is not None:
            raise ConfigError(f"{where}.{e.field}: {e.problem}") from None
        raise ConfigError(f"{where}: {e.problem}") from None
    except DirectFusionError as e:  # a check of a domain value the config holds (already one line)
        raise ConfigError(str(e)) from None
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {e}") from None


def _move_keys(data: dict, moved: Mapping[str, str], fields: Mapping[str, Any], where: str) -> None:
    """Put the keys of ``data`` that ``moved`` lists (a class's ``MOVED_KEYS``) into their sub-config
    sections, in place; one warning lists them. A key given in both places is a :class:`ConfigError`
    naming the new one."""
    found = [k for k in data if k in moved and k not in fields]
    for old in found:
        section, _, key = moved[old].partition(".")
        sub = data.get(section, {})
        if not isinstance(sub, Mapping):
            raise ConfigError(f"{where}.{section}: expected a mapping of options, got {'null' if sub is None else brief(sub)}")
        if key in sub:
            raise ConfigError(f"{where}.{old}: given twice, also as {where}.{moved[old]} (its place now); keep only "
                              f"{where}.{moved[old]}")
        data[section] = {**sub, key: data.pop(old)}
    if found:
        log.warning("%s: options of an earlier layout read in their new places: %s", where,
                    ", ".join(f"{old} -> {moved[old]}" for old in found))


def load_config_file(cls: type[T], path: str | Path | None, command: str, section: str,
                     overrides: Mapping[str, Any] | None = None) -> T:
    """A ``cls`` config from an optional YAML file and explicit ``overrides`` (applied last).

    The file is a mapping of ``cls``'s fields or a ``config.yaml`` that ``command`` wrote (its
    ``config`` section is used); an empty file means the defaults. Every problem is a one-line
    :class:`ConfigError` naming the option by its path from ``section``, and the file when the
    value came from it.
    """
    cfg = None
    if path is not None:
        doc = read_yaml_mapping(path, ConfigError, f"config file of {section} options", empty_ok=True)
        if doc.get("command") == command and isinstance(doc.get("config"), dict):
            doc = doc["config"]
        try:
            cfg = from_mapping(cls, doc, section)
        except ConfigError as e:
            raise ConfigError(e.problem, path) from None
    return from_mapping(cls, overrides or {}, section, base=cfg) if (overrides or cfg is None) else cfg

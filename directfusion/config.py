"""Typed configurations: dataclasses that read from and write to plain dicts / YAML.

Every command builds its components from one config dataclass and writes it, as it ran, to
``config.yaml`` beside its outputs (kiss-icp style), so that a run can be reproduced from its
output folder alone.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import platform
import sys
from pathlib import Path
from typing import Any, Mapping, TypeVar

from directfusion.errors import DirectFusionError
from directfusion.io.atomic import atomic_write_text

__all__ = ["ConfigError", "to_plain", "from_mapping", "load_config_file", "write_config", "read_config"]

T = TypeVar("T")


class ConfigError(DirectFusionError):
    """A configuration value is unknown or of the wrong type."""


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
    own ``tracker`` defaults), not from the nested class's bare defaults.
    """
    data = dict(data or {})
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(fields)
    if unknown:
        raise ConfigError(f"{where}: unknown option(s) {', '.join(sorted(unknown))}; known: {', '.join(fields)}")
    kwargs = {}
    if base is not None:
        kwargs = {f.name: getattr(base, f.name) for f in dataclasses.fields(cls) if f.init}
    for name, value in data.items():
        f = fields[name]
        ftype = f.type if not isinstance(f.type, str) else None
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        if base is not None:
            default = getattr(base, name)
        if dataclasses.is_dataclass(default) and isinstance(value, Mapping):
            kwargs[name] = from_mapping(type(default), value, f"{where}.{name}", base=default)
        elif ftype is not None and dataclasses.is_dataclass(ftype) and isinstance(value, Mapping):
            kwargs[name] = from_mapping(ftype, value, f"{where}.{name}")
        else:
            if default is not None and not isinstance(default, (list, tuple, dict)) and value is not None:
                want = type(default)
                if want is float and isinstance(value, int) and not isinstance(value, bool):
                    value = float(value)
                elif want is bool and not isinstance(value, bool):
                    raise ConfigError(f"{where}.{name}: expected true/false, got {value!r}")
                elif want in (int, float) and (isinstance(value, bool) or not isinstance(value, (int, float))):
                    raise ConfigError(f"{where}.{name}: expected a number, got {value!r}")
                elif want is str and not isinstance(value, str):
                    raise ConfigError(f"{where}.{name}: expected text, got {value!r}")
                elif isinstance(default, Path):
                    if not isinstance(value, (str, Path)):
                        raise ConfigError(f"{where}.{name}: expected a path, got {value!r}")
                    value = Path(value)  # config.yaml stores paths as text
            kwargs[name] = tuple(value) if isinstance(default, tuple) and isinstance(value, list) else value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {e}") from None


def load_config_file(cls: type[T], path: str | Path | None, command: str, section: str,
                     overrides: Mapping[str, Any] | None = None, where: str | None = None) -> T:
    """A ``cls`` config from an optional YAML file and explicit ``overrides`` (applied last).

    The file is a mapping of ``cls``'s fields or a ``config.yaml`` that ``command`` wrote (its
    ``config`` section is used); an empty file means the defaults. Every problem, including a
    field check in ``cls.__post_init__``, is a one-line :class:`ConfigError`; ``section`` names the
    options in messages, ``where`` (default ``section``) prefixes field errors.
    """
    from directfusion.io.yamlfile import read_yaml_mapping

    data: dict[str, Any] = {}
    if path is not None:
        doc = read_yaml_mapping(path, ConfigError, f"config file of {section} options", empty_ok=True)
        if doc.get("command") == command and isinstance(doc.get("config"), dict):
            doc = doc["config"]
        data.update(doc)
    data.update(overrides or {})
    try:
        return from_mapping(cls, data, where or section)
    except ConfigError:
        raise
    except DirectFusionError as e:  # a __post_init__ check (already one line)
        raise ConfigError(str(e)) from None


def write_config(out_dir: str | Path, command: str, config: Any, arguments: Mapping[str, Any] | None = None) -> Path:
    """Write ``config.yaml``: the command, its arguments, the typed config and the environment."""
    from directfusion import __version__
    from directfusion.io.yamlfile import dump_yaml

    doc = {
        "directfusion": __version__,
        "command": command,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "arguments": to_plain(dict(arguments or {})),
        "config": to_plain(config),
    }
    path = Path(out_dir) / "config.yaml"
    atomic_write_text(path, dump_yaml(doc))
    return path


def read_config(path: str | Path) -> dict[str, Any]:
    from directfusion.io.yamlfile import read_yaml_mapping

    return read_yaml_mapping(path, ConfigError, "config file")

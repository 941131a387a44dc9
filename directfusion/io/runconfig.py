"""A run's ``config.yaml``: the command, its arguments, the typed configuration it ran with and the
environment, written beside the outputs so that a run can be reproduced from its folder alone
(the typed configurations themselves live in :mod:`directfusion.config`)."""

from __future__ import annotations

import datetime as _dt
import platform
import sys
from pathlib import Path
from typing import Any, Mapping

from directfusion import __version__
from directfusion.config import ConfigError, to_plain
from directfusion.io.atomic import atomic_write_text
from directfusion.yamlfile import dump_yaml, read_yaml_mapping

__all__ = ["write_config", "read_config"]


def write_config(out_dir: str | Path, command: str, config: Any, arguments: Mapping[str, Any] | None = None) -> Path:
    """Write ``out_dir/config.yaml`` (atomically) and return its path."""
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
    """A run's ``config.yaml`` as a mapping (:class:`ConfigError` naming the file otherwise)."""
    return read_yaml_mapping(path, ConfigError, "config file")

"""Reading the YAML files directfusion uses (rigs, capture.yaml, configs, boards, scenes).

One function, so that every such file fails the same way: a one-line error of the caller's
domain class that names the file and says whether it is missing, unreadable, not YAML (with the
line), or not a mapping.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from directfusion.errors import DirectFusionError

__all__ = ["read_yaml_mapping"]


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
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise error(f"not valid YAML{where}: {problem}", p) from None
    if doc is None and empty_ok:
        return {}
    if not isinstance(doc, dict):
        raise error(f"not a {what}: expected a YAML mapping", p)
    return doc

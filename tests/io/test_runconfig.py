"""A run's config.yaml: written atomically with the command, arguments and environment, read back."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pytest

from directfusion import __version__
from directfusion.config import ConfigError, from_mapping
from directfusion.io.runconfig import read_config, write_config


@dataclass
class Pyramid:
    levels: int = 3


@dataclass
class TrackConfig:
    huber: float = 4.0
    sizes: tuple = (80, 60)
    out: Path = Path("out")
    pyramid: Pyramid = field(default_factory=Pyramid)


def test_write_and_read_config(tmp_path):
    cfg = TrackConfig(huber=2.5, pyramid=Pyramid(levels=4))
    path = write_config(tmp_path, "track", cfg, {"capture": Path("/data/x"), "rig": "tum-fr1"})
    assert path == tmp_path / "config.yaml"
    doc = read_config(path)
    assert doc["directfusion"] == __version__ and doc["command"] == "track"
    assert doc["arguments"] == {"capture": "/data/x", "rig": "tum-fr1"}
    assert doc["config"] == {"huber": 2.5, "sizes": [80, 60], "out": "out", "pyramid": {"levels": 4}}
    assert from_mapping(TrackConfig, doc["config"]) == cfg
    assert {"created", "python", "platform"} <= set(doc)
    assert [p.name for p in tmp_path.iterdir()] == ["config.yaml"]  # written atomically, no temporaries


def test_read_config_errors(tmp_path):
    with pytest.raises(ConfigError, match=r"missing\.yaml: config file not found"):
        read_config(tmp_path / "missing.yaml")
    (tmp_path / "bad.yaml").write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml: not valid YAML at line 2") as e:
        read_config(tmp_path / "bad.yaml")
    assert "\n" not in str(e.value)
    (tmp_path / "list.yaml").write_text("- 1\n")
    with pytest.raises(ConfigError, match="expected a YAML mapping"):
        read_config(tmp_path / "list.yaml")

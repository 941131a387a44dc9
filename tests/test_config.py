"""Typed configurations: dataclass <-> YAML, validation with the field named, config.yaml."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import yaml

from directfusion import __version__
from directfusion.config import ConfigError, from_mapping, read_config, to_plain, write_config
from directfusion.errors import DirectFusionError


@dataclass
class Pyramid:
    levels: int = 3
    scale: float = 0.5


@dataclass
class TrackConfig:
    name: str = "dvo"
    robust: bool = True
    huber: float = 4.0
    iterations: int = 20
    sizes: tuple = (80, 60)
    pyramid: Pyramid = field(default_factory=Pyramid)
    out: Path = Path("out")


def test_round_trip_through_yaml(tmp_path):
    cfg = TrackConfig(name="x", huber=2.5, sizes=(4, 5), pyramid=Pyramid(levels=5), out=tmp_path)
    plain = to_plain(cfg)
    assert plain == {"name": "x", "robust": True, "huber": 2.5, "iterations": 20, "sizes": [4, 5],
                     "pyramid": {"levels": 5, "scale": 0.5}, "out": str(tmp_path)}
    back = from_mapping(TrackConfig, yaml.safe_load(yaml.safe_dump(plain)))
    assert back.pyramid == Pyramid(levels=5) and back.sizes == (4, 5) and back.huber == 2.5
    assert to_plain({"a": np.float64(1.5), "b": np.int32(3), "c": (1, 2)}) == {"a": 1.5, "b": 3, "c": [1, 2]}
    assert from_mapping(TrackConfig, None) == TrackConfig()


@dataclass
class SystemConfig:
    track: TrackConfig = field(default_factory=lambda: TrackConfig(huber=2.0, pyramid=Pyramid(levels=4)))


def test_a_nested_section_starts_from_the_enclosing_default():
    # the system's own defaults for its tracker stay unless the section overrides them
    cfg = from_mapping(SystemConfig, {"track": {"iterations": 7, "pyramid": {"scale": 0.25}}})
    assert cfg.track == TrackConfig(huber=2.0, iterations=7, pyramid=Pyramid(levels=4, scale=0.25))
    assert from_mapping(SystemConfig, {}) == SystemConfig()
    assert from_mapping(SystemConfig, {"track": {"huber": 4}}).track.huber == 4.0
    # a class's bare defaults when it is built on its own
    assert from_mapping(TrackConfig, {"iterations": 7}).pyramid == Pyramid()


def test_ints_are_accepted_for_floats():
    cfg = from_mapping(TrackConfig, {"huber": 3})
    assert cfg.huber == 3.0 and isinstance(cfg.huber, float)


@pytest.mark.parametrize(
    "data,msg",
    [
        ({"hubr": 1.0}, r"track: unknown option\(s\) hubr; known: name, robust"),
        ({"robust": "yes"}, r"track\.robust: expected true/false, got 'yes'"),
        ({"huber": "4"}, r"track\.huber: expected a number, got '4'"),
        ({"iterations": True}, r"track\.iterations: expected a number"),
        ({"name": 3}, r"track\.name: expected text, got 3"),
        ({"pyramid": {"levls": 2}}, r"track\.pyramid: unknown option\(s\) levls"),
        ({"pyramid": {"scale": "half"}}, r"track\.pyramid\.scale: expected a number"),
    ],
)
def test_bad_values_name_the_option(data, msg):
    with pytest.raises(ConfigError, match=msg) as e:
        from_mapping(TrackConfig, data, "track")
    assert isinstance(e.value, DirectFusionError)


def test_write_and_read_config(tmp_path):
    path = write_config(tmp_path, "track", TrackConfig(), {"capture": Path("/data/x"), "rig": "tum-fr1"})
    assert path == tmp_path / "config.yaml"
    doc = read_config(path)
    assert doc["directfusion"] == __version__ and doc["command"] == "track"
    assert doc["arguments"] == {"capture": "/data/x", "rig": "tum-fr1"}
    assert from_mapping(TrackConfig, doc["config"]) == TrackConfig(out=Path("out"))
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


def test_paths_come_back_as_paths():
    cfg = from_mapping(TrackConfig, {"out": "/tmp/x"})
    assert cfg.out == Path("/tmp/x") and isinstance(cfg.out, Path)
    with pytest.raises(ConfigError, match=r"config\.out: expected a path, got 3"):
        from_mapping(TrackConfig, {"out": 3})


@dataclass
class Checked:
    levels: int = 3

    def __post_init__(self):
        if self.levels < 1:
            raise DirectFusionError(f"levels must be >= 1, got {self.levels}")


def test_load_config_file_reads_options_or_a_runs_config_and_applies_overrides(tmp_path):
    from directfusion.config import load_config_file

    assert load_config_file(TrackConfig, None, "track", "tracker") == TrackConfig()
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    assert load_config_file(TrackConfig, empty, "track", "tracker") == TrackConfig()
    opts = tmp_path / "opts.yaml"
    opts.write_text("huber: 2.0\npyramid: {levels: 4}\n")
    got = load_config_file(TrackConfig, opts, "track", "tracker", {"iterations": 7})
    assert (got.huber, got.pyramid.levels, got.iterations) == (2.0, 4, 7)
    (tmp_path / "run").mkdir()
    write_config(tmp_path / "run", "track", got)
    again = load_config_file(TrackConfig, tmp_path / "run" / "config.yaml", "track", "tracker")
    assert again == got  # a run's config.yaml reproduces the run
    with pytest.raises(ConfigError, match="config file of tracker options not found"):
        load_config_file(TrackConfig, tmp_path / "missing.yaml", "track", "tracker")
    bad = tmp_path / "bad.yaml"
    bad.write_text("levels: 0\n")
    with pytest.raises(ConfigError, match="levels must be >= 1") as e:
        load_config_file(Checked, bad, "track", "tracker")
    assert "\n" not in str(e.value)
    bad.write_text("- a list\n")
    with pytest.raises(ConfigError, match="expected a YAML mapping"):
        load_config_file(Checked, bad, "track", "tracker")

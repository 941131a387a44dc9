"""Typed configurations: dataclass <-> YAML, declared bounds, validation with the option named."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest
import yaml

from directfusion.config import ConfigError, from_mapping, option, to_plain, validate
from directfusion.errors import DirectFusionError
from directfusion.io.runconfig import write_config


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
        ({"iterations": True}, r"track\.iterations: expected an integer, got True"),
        ({"iterations": 2.5}, r"track\.iterations: expected an integer, got 2\.5"),
        ({"huber": None}, r"track\.huber: expected a number, got null"),
        ({"huber": [0, 0, 0]}, r"track\.huber: expected a number, got \[0, 0, 0\]"),
        ({"name": None}, r"track\.name: expected text, got null"),
        ({"sizes": 3}, r"track\.sizes: expected a list, got 3"),
        ({"pyramid": None}, r"track\.pyramid: expected a mapping of options, got null"),
        ({"pyramid": [0, 0, 0]}, r"track\.pyramid: expected a mapping of options"),
        ({"name": 3}, r"track\.name: expected text, got 3"),
        ({"pyramid": {"levls": 2}}, r"track\.pyramid: unknown option\(s\) levls"),
        ({"pyramid": {"scale": "half"}}, r"track\.pyramid\.scale: expected a number"),
    ],
)
def test_bad_values_name_the_option(data, msg):
    with pytest.raises(ConfigError, match=msg) as e:
        from_mapping(TrackConfig, data, "track")
    assert isinstance(e.value, DirectFusionError)


@dataclass
class Regrouped:
    """A config whose ``pyramid_levels`` and ``scale`` moved into ``pyramid`` (as ``levels`` and ``scale``)."""

    name: str = "dvo"
    pyramid: Pyramid = field(default_factory=lambda: Pyramid(levels=4))

    MOVED_KEYS: ClassVar[dict[str, str]] = {"pyramid_levels": "pyramid.levels", "scale": "pyramid.scale"}


def test_options_that_moved_into_a_sub_config_are_read_there_with_a_warning(caplog):
    with caplog.at_level("WARNING", logger="directfusion.config"):
        cfg = from_mapping(Regrouped, {"name": "x", "pyramid_levels": 5}, "track")
    assert cfg == Regrouped(name="x", pyramid=Pyramid(levels=5))
    assert [r.getMessage() for r in caplog.records] == [
        "track: options of an earlier layout read in their new places: pyramid_levels -> pyramid.levels"]
    # the section's other options keep the enclosing class's defaults for it (levels 4, not 3)
    assert from_mapping(Regrouped, {"scale": 0.25}, "track").pyramid == Pyramid(levels=4, scale=0.25)
    assert from_mapping(Regrouped, {"scale": 0.25, "pyramid": {"levels": 2}}, "track").pyramid == Pyramid(2, 0.25)
    caplog.clear()
    with caplog.at_level("WARNING", logger="directfusion.config"):
        assert from_mapping(Regrouped, {"pyramid": {"levels": 6}}, "track").pyramid == Pyramid(levels=6)
    assert not caplog.records  # the current layout: nothing to say
    # checked in the new place, and named by it
    with pytest.raises(ConfigError, match=r"^track\.pyramid\.scale: expected a number, got 'half'$"):
        from_mapping(Regrouped, {"scale": "half"}, "track")


@pytest.mark.parametrize("data,msg", [
    ({"pyramid_levels": 5, "pyramid": {"levels": 6}},
     "track.pyramid_levels: given twice, also as track.pyramid.levels (its place now); keep only track.pyramid.levels"),
    ({"scale": 0.5, "pyramid": None}, "track.pyramid: expected a mapping of options, got null"),
    ({"levels": 5}, "track: unknown option(s) levels; known: name, pyramid"),  # only what the class lists moves
])
def test_a_moved_option_given_in_both_places_is_refused_in_one_line(data, msg):
    with pytest.raises(ConfigError) as e:
        from_mapping(Regrouped, data, "track")
    assert str(e.value) == msg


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


@dataclass
class Bounded:
    depth: float = option(4.0, gt=0)
    share: float = option(0.25, ge=0, lt=1)
    angle: float = option(45.0, gt=0, le=180)
    window: int = option(5, ge=1, odd=True)
    mode: str = option("joint", choices=("joint", "opencv"))
    fix: tuple = option((), choices=("fx", "fy", "k1"))
    limit: float | None = option(None, none=True)
    count: int | None = option(None, ge=1, none=True)
    scale: float = option(1.0, ge=0, none=True)
    enabled: bool = True

    def __post_init__(self):
        validate(self)
        if self.share * self.depth > 10:
            raise ConfigError(f"share x depth must be at most 10, got {self.share * self.depth:g}")


@pytest.mark.parametrize(
    "data,msg",
    [
        ({"depth": 0}, r"^sec\.depth: expected a number > 0, got 0\.0$"),
        ({"depth": -1.5}, r"^sec\.depth: expected a number > 0, got -1\.5$"),
        ({"depth": float("inf")}, r"^sec\.depth: expected a finite number, got inf$"),
        ({"depth": float("nan")}, r"^sec\.depth: expected a finite number, got nan$"),
        ({"depth": None}, r"^sec\.depth: expected a number, got null$"),
        ({"depth": [0, 0, 0]}, r"^sec\.depth: expected a number > 0, got \[0, 0, 0\]$"),
        ({"share": 1}, r"^sec\.share: expected a number in \[0, 1\), got 1\.0$"),
        ({"angle": 181}, r"^sec\.angle: expected a number in \(0, 180\], got 181\.0$"),
        ({"window": 4}, r"^sec\.window: expected an odd integer, got 4$"),
        ({"window": 0}, r"^sec\.window: expected an integer >= 1, got 0$"),
        ({"mode": "fast"}, r"^sec\.mode: expected one of joint, opencv, got 'fast'$"),
        ({"fix": ["fx", "k9"]}, r"^sec\.fix: expected items from fx, fy, k1 \('k9' is not one\)"),
        ({"enabled": None}, r"^sec\.enabled: expected true/false, got null$"),
        ({"depth": 100.0, "share": 0.5}, r"^sec: share x depth must be at most 10, got 50$"),
    ],
)
def test_declared_bounds_give_one_line_naming_the_option(data, msg):
    with pytest.raises(ConfigError, match=msg) as e:
        from_mapping(Bounded, data, "sec")
    assert "\n" not in str(e.value)


def test_declared_bounds_admit_and_convert_good_values():
    cfg = from_mapping(Bounded, {"depth": 2, "fix": ["fx", "k1"], "limit": None, "scale": None, "window": 7}, "sec")
    assert cfg.depth == 2.0 and isinstance(cfg.depth, float) and cfg.fix == ("fx", "k1")
    assert cfg.limit is None and cfg.scale is None and cfg.window == 7
    assert from_mapping(Bounded, {"limit": 3.5}, "sec").limit == 3.5
    assert from_mapping(Bounded, {"limit": 3}, "sec").limit == 3.0  # typed by its annotation, float | None
    # an option left open (None) by default is checked once given, by its annotation and bounds
    with pytest.raises(ConfigError, match=r"^sec\.limit: expected a number, got 'x'$"):
        from_mapping(Bounded, {"limit": "x"}, "sec")
    with pytest.raises(ConfigError, match=r"^sec\.count: expected an integer >= 1, got 0$"):
        from_mapping(Bounded, {"count": 0}, "sec")
    with pytest.raises(ConfigError, match=r"^count: expected an integer >= 1, got 1\.5$"):
        Bounded(count=1.5)
    # built directly (Python API) the same validator runs: the option is named, the section is not known
    with pytest.raises(ConfigError, match=r"^depth: expected a number > 0, got -1\.0$"):
        Bounded(depth=-1)
    assert Bounded(depth=3).depth == 3.0 and isinstance(Bounded(depth=3).depth, float)


def test_load_config_file_names_the_file_of_a_bad_value(tmp_path):
    from directfusion.config import load_config_file

    f = tmp_path / "opts.yaml"
    f.write_text("depth: null\n")
    with pytest.raises(ConfigError) as e:
        load_config_file(Bounded, f, "fuse", "fusion")
    assert str(e.value) == f"{f}: fusion.depth: expected a number, got null"
    f.write_text("depth: [0, 0, 0]\n")
    with pytest.raises(ConfigError, match=r"opts\.yaml: fusion\.depth: expected a number > 0, got \[0, 0, 0\]"):
        load_config_file(Bounded, f, "fuse", "fusion")
    # an override (a command-line flag) is not blamed on the file
    f.write_text("depth: 2.0\n")
    with pytest.raises(ConfigError) as e:
        load_config_file(Bounded, f, "fuse", "fusion", {"window": 2})
    assert str(e.value) == "fusion.window: expected an odd integer, got 2"
    assert load_config_file(Bounded, f, "fuse", "fusion", {"window": 3}) == Bounded(depth=2.0, window=3)


@pytest.mark.parametrize("cls_path,data,msg", [
    ("directfusion.surfel.config:FusionConfig", {"max_depth": None}, r"max_depth: expected a number, got null"),
    ("directfusion.surfel.config:FusionConfig", {"normal_window": 4}, r"normal_window: expected an odd integer"),
    ("directfusion.surfel.config:FusionConfig", {"min_depth": 5.0}, r"min_depth 5\.0 must be below max_depth 4\.0"),
    ("directfusion.align.register:RegisterConfig", {"method": "nearest"}, r"method: expected one of w-matrix, exact"),
    ("directfusion.align.batch:AlignConfig", {"workers": -1}, r"workers: expected an integer >= 0, got -1"),
    ("directfusion.align.batch:AlignConfig", {"register": {"threads": None}}, r"register\.threads: expected an integer"),
    ("directfusion.calib.pipeline:CalibrateConfig", {"min_views": 1}, r"min_views: expected an integer >= 2, got 1"),
    ("directfusion.calib.pipeline:CalibrateConfig", {"solver": {"fix": ["k4"]}}, r"solver\.fix: expected items from fx"),
    ("directfusion.calib.pipeline:CalibrateConfig", {"detection": {"detector": "x"}}, r"detection\.detector: expected one of auto"),
    ("directfusion.demo:DemoConfig", {"frames": 5}, r"frames: expected an integer in \[10, 3600\], got 5"),
])
def test_the_command_configs_declare_their_bounds(cls_path, data, msg):
    import importlib

    mod, name = cls_path.split(":")
    cls = getattr(importlib.import_module(mod), name)
    with pytest.raises(ConfigError, match=r"^cfg\." + msg if not msg.startswith("min_depth") else "^cfg: " + msg):
        from_mapping(cls, data, "cfg")
    assert from_mapping(cls, {}, "cfg") == cls()


def test_validated_configs_run_the_validator_and_nothing_else():
    from directfusion.config import validated

    @dataclass
    @validated
    class Small:
        n: int = option(2, ge=1)

    assert Small(n=3).n == 3
    with pytest.raises(ConfigError, match=r"^n: expected an integer >= 1, got 0$"):
        Small(n=0)
    with pytest.raises(TypeError, match="own __post_init__"):
        validated(Bounded)

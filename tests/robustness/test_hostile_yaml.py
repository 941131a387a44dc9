"""Hostile YAML (issue 18, items 4, 8, 10): alias bombs, deep nesting, huge integers, duplicate keys, 1.2 floats.

Every YAML file directfusion reads goes through ``directfusion.yamlfile``; each case is tried
in a rig (``info``), a config (``track --config``) and a board file (``calibrate --board``), through
the real CLI. The alias bomb runs in a subprocess whose CPU time and peak memory are measured (before
the fix: minutes and gigabytes); the other cases run in-process.
"""

from __future__ import annotations

import re
import shutil

import pytest
import yaml

from robustness.bounded import assert_clean_error, run_bounded, tree_digest

BOMB = "\n".join(
    ["lol0: &l0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    + [f"lol{i}: &l{i} [{', '.join([f'*l{i - 1}'] * 9)}]" for i in range(1, 9)]
)  # 9 levels of 9: 9^9 = 387 million strings once expanded, 700 bytes on disk


def _rig_text(pristine) -> str:
    return pristine.rig.read_text()


def _board_text() -> str:
    return "schema: directfusion.board/1\ntype: checkerboard\ninner_corners: {cols: 9, rows: 6}\nsquare_m: 0.025\n"


def _files(pristine, tmp_path, body_rig: str, body_config: str, body_board: str):
    tmp_path.mkdir(parents=True, exist_ok=True)
    (tmp_path / "rig.yaml").write_text(body_rig)
    (tmp_path / "config.yaml").write_text(body_config)
    (tmp_path / "board.yaml").write_text(body_board)
    return tmp_path / "rig.yaml", tmp_path / "config.yaml", tmp_path / "board.yaml"


def _commands(pristine, rig, config, board, out):
    return {
        "rig": ("info", rig),
        "config": ("track", pristine.capture, "-o", out / "track", "--config", config),
        "board": ("calibrate", "--board", board, "--camera", f"rgb={pristine.board}", "-o", out / "rig.yaml"),
    }


@pytest.mark.parametrize("kind", ["rig", "config", "board"])
def test_alias_bomb_is_refused_quickly_and_small(pristine, tmp_path, kind):
    rig_text = _rig_text(pristine).replace("name: robustness registered 160x120", BOMB + "\nname: *l8")
    rig, config, board = _files(pristine, tmp_path / "in", rig_text, BOMB + "\nlevels: *l8\n",
                                _board_text() + BOMB + "\nname: *l8\n")
    before = tree_digest(tmp_path / "in", pristine.root)
    res = run_bounded(_commands(pristine, rig, config, board, tmp_path / "out")[kind], tmp_path / "cwd")
    target = {"rig": rig, "config": config, "board": board}[kind]
    line = assert_clean_error(res, str(target), "aliases expand to more than")
    assert re.search(r"line \d+", line), line
    assert tree_digest(tmp_path / "in", pristine.root) == before
    assert not (tmp_path / "out").exists()


NESTED = "[" * 5000 + "]" * 5000


@pytest.mark.parametrize("kind", ["rig", "config", "board"])
@pytest.mark.parametrize("case,needle", [
    ("nesting", "nested more than 64 levels deep"),
    ("digits", "integer of 5000 digits"),
    ("recursive", "alias refers to the list or mapping that contains it"),
    ("duplicate", "duplicate key"),
])
def test_hostile_yaml_values(pristine, tmp_path, cli, kind, case, needle):
    value = {"nesting": NESTED, "digits": "9" * 5000, "recursive": "&r [1, *r]"}.get(case)
    if case == "duplicate":
        rig_text = _rig_text(pristine).replace("    fx: 154.10225\n", "    fx: 154.10225\n    fx: 200.0\n")
        cfg_text, board_text = "levels: 3\nmax_iterations: 10\nlevels: 4\n", _board_text() + "square_m: 0.03\n"
        needle_extra = {"rig": "'fx'", "config": "'levels' (first at line 1)", "board": "'square_m' (first at line 4)"}[kind]
    else:
        rig_text = _rig_text(pristine).replace("    width: 160\n", f"    width: {value}\n", 1)
        cfg_text = f"levels: {value}\n"
        board_text = _board_text().replace("cols: 9", f"cols: {value}")
        needle_extra = "line"
    rig, config, board = _files(pristine, tmp_path / "in", rig_text, cfg_text, board_text)
    before = tree_digest(tmp_path / "in", pristine.root)
    res = cli(*_commands(pristine, rig, config, board, tmp_path / "out")[kind])
    target = {"rig": rig, "config": config, "board": board}[kind]
    assert_clean_error(res, str(target), needle, needle_extra)
    assert tree_digest(tmp_path / "in", pristine.root) == before
    assert not (tmp_path / "out").exists()


def test_duplicate_key_names_its_line(pristine, tmp_path, cli):
    text = _rig_text(pristine)
    lines = text.splitlines()
    first = next(i for i, ln in enumerate(lines) if ln.strip() == "fx: 154.10225")
    lines.insert(first + 2, "    fx: 200.0")  # after fy
    (tmp_path / "rig.yaml").write_text("\n".join(lines) + "\n")
    line = assert_clean_error(cli("info", tmp_path / "rig.yaml"), "rig.yaml")
    assert f"line {first + 3}: duplicate key 'fx' (first at line {first + 1})" in line, line


@pytest.mark.parametrize("text,value", [("2e-4", 2e-4), ("1e-3", 1e-3), ("25e-4", 25e-4), ("1.0e-3", 1e-3),
                                        ("0.0002", 2e-4), ("5E-4", 5e-4)])
def test_depth_scale_in_exponent_form_is_a_number(pristine, tmp_path, cli, text, value):
    """YAML 1.1 (PyYAML's default) reads ``2e-4`` as a string; YAML 1.2 and every user read a number."""
    from directfusion.rig import Rig

    p = tmp_path / "rig.yaml"
    p.write_text(_rig_text(pristine).replace("depth_scale: 0.001", f"depth_scale: {text}"))
    assert Rig.load(p).depth_scale == value
    res = cli("info", p)
    assert res.code == 0, res.stderr


def test_one_reader_for_floats_in_every_file(pristine, tmp_path, cli):
    """The same exponent forms in a board file and a config: read as numbers everywhere."""
    from directfusion.calib.board import load_board
    from directfusion.config import load_config_file
    from directfusion.slam.tracker import TrackerConfig

    b = tmp_path / "board.yaml"
    b.write_text(_board_text().replace("square_m: 0.025", "square_m: 25e-3"))
    assert load_board(b).square == 0.025
    c = tmp_path / "cfg.yaml"
    field = next(f for f, v in vars(TrackerConfig()).items() if isinstance(v, float) and not isinstance(v, bool))
    c.write_text(f"{field}: 2e-4\n")
    assert getattr(load_config_file(TrackerConfig, c, "track", "tracker"), field) == 2e-4


def test_written_yaml_reads_back_identically(pristine, tmp_path):
    """What we write reads back unchanged: a string that reads as a 1.2 float (``1e-3``) is quoted."""
    from directfusion.io.atomic import atomic_write_text
    from directfusion.rig import Rig
    from directfusion.yamlfile import dump_yaml, load_yaml

    doc = {"a": [1e-300, 2e-4, 1.5e3, 1e300, 0.1, -0.0, 12, "1e-3", "2E5", ".5", "yes", True, None, float("inf")]}
    assert load_yaml(dump_yaml(doc)) == doc
    assert "'1e-3'" in dump_yaml(doc)
    assert load_yaml(_rig_text(pristine)) == yaml.safe_load(_rig_text(pristine))
    rig = Rig.load(pristine.rig)
    rig.name = "1e5"
    atomic_write_text(tmp_path / "rig.yaml", rig.to_yaml())
    assert Rig.load(tmp_path / "rig.yaml").name == "1e5"

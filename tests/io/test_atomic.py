"""Atomic writes and output-path safety."""

from __future__ import annotations

import os

import pytest

from directfusion.errors import OutputError
from directfusion.io.atomic import (
    atomic_open,
    atomic_write_bytes,
    atomic_write_text,
    check_output_file,
    clean_stale_temporaries,
    prepare_output_dir,
)


def test_atomic_write_replaces_whole_files_only(tmp_path):
    p = tmp_path / "f.txt"
    atomic_write_text(p, "old")
    with pytest.raises(RuntimeError):
        with atomic_open(p, "wb") as f:
            f.write(b"half of the new")
            raise RuntimeError("killed")
    assert p.read_text() == "old"  # untouched
    assert os.listdir(tmp_path) == ["f.txt"]  # and no temporary left behind
    atomic_write_bytes(p, b"new")
    assert p.read_bytes() == b"new"
    with pytest.raises(ValueError):
        with atomic_open(p, "rb"):
            pass


def test_unwritable_places_raise_output_error(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="cannot write here"):
        atomic_write_text(tmp_path / "file" / "inside.txt", "x")  # parent is a file
    with pytest.raises(OutputError, match="cannot create output folder"):
        prepare_output_dir(tmp_path / "file" / "sub")


def test_clean_stale_temporaries(tmp_path):
    (tmp_path / ".tmp-a.png.123").write_bytes(b"")
    (tmp_path / ".tmp-b").write_bytes(b"")
    (tmp_path / "keep.png").write_bytes(b"")
    assert clean_stale_temporaries(tmp_path) == 2
    assert os.listdir(tmp_path) == ["keep.png"]
    assert clean_stale_temporaries(tmp_path / "missing") == 0


def test_prepare_output_dir_protects_inputs(tmp_path):
    src = tmp_path / "capture"
    src.mkdir()
    (src / "a.png").write_bytes(b"x")
    for out, msg in ((src, "inside the input"), (src / "out", "inside the input"), (tmp_path, "contains the input")):
        with pytest.raises(OutputError, match=msg):
            prepare_output_dir(out, inputs=[src])
    f = tmp_path / "x.txt"
    f.write_text("x")
    with pytest.raises(OutputError, match="exists and is not a folder"):
        prepare_output_dir(f)
    out = prepare_output_dir(tmp_path / "new" / "deep", inputs=[src])
    assert out.is_dir() and out.is_absolute()
    assert prepare_output_dir(out, inputs=[src]) == out  # existing folders are fine (resume)


def test_prepare_output_dir_removes_what_a_killed_run_left(tmp_path):
    out = tmp_path / "out"
    (out / "sub").mkdir(parents=True)
    (out / ".tmp-stats.json.ab12cd").write_bytes(b"half a file")  # SIGKILL during an atomic write
    (out / "sub" / ".tmp-x").write_bytes(b"")
    (out / "map.ply").write_bytes(b"ply")
    prepare_output_dir(out)
    assert sorted(p.name for p in out.iterdir()) == ["map.ply", "sub"]
    assert (out / "sub" / ".tmp-x").exists()  # subfolders belong to their writers


def test_check_output_file(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    (src / "est.txt").write_text("x")
    with pytest.raises(OutputError, match="would overwrite the input"):
        check_output_file(src / "est.txt", inputs=[src / "est.txt"])
    with pytest.raises(OutputError, match="inside the input folder"):
        check_output_file(src / "new.json", inputs=[src])
    with pytest.raises(OutputError, match="is a folder, expected a file"):
        check_output_file(src)
    out = check_output_file(tmp_path / "a" / "b" / "f.json", inputs=[src])
    assert out.parent.is_dir() and not out.exists()

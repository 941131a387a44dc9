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
    remove_created_folders,
    temporary_beside,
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


def _dead_pid() -> int:
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_clean_stale_temporaries_removes_only_those_of_ended_runs(tmp_path):
    dead = _dead_pid()
    (tmp_path / f".tmp-df{dead}-a.png.123").write_bytes(b"")
    (tmp_path / f".tmp-df{dead}-b.ab").write_bytes(b"")
    (tmp_path / f".tmp-df{os.getpid()}-c.png.1").write_bytes(b"")  # this (live) process is writing it
    (tmp_path / ".tmp-b").write_bytes(b"")  # another program's
    (tmp_path / "keep.png").write_bytes(b"")
    assert clean_stale_temporaries(tmp_path) == 2
    assert sorted(os.listdir(tmp_path)) == [".tmp-b", f".tmp-df{os.getpid()}-c.png.1", "keep.png"]
    assert clean_stale_temporaries(tmp_path / "missing") == 0


def test_outputs_get_the_permissions_of_new_files(tmp_path):
    old = os.umask(0o027)
    try:
        atomic_write_text(tmp_path / "a.txt", "x")
        assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o640
    finally:
        os.umask(old)
    atomic_write_text(tmp_path / "b.txt", "x")
    assert (tmp_path / "b.txt").stat().st_mode & 0o777 == 0o666 & ~old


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
    dead = _dead_pid()
    (out / f".tmp-df{dead}-stats.json.ab12cd").write_bytes(b"half a file")  # SIGKILL during an atomic write
    (out / "sub" / f".tmp-df{dead}-x").write_bytes(b"")
    (out / ".tmp-draft.txt").write_bytes(b"not ours")
    (out / "map.ply").write_bytes(b"ply")
    prepare_output_dir(out)
    assert sorted(p.name for p in out.iterdir()) == [".tmp-draft.txt", "map.ply", "sub"]
    assert (out / "sub" / f".tmp-df{dead}-x").exists()  # subfolders belong to their writers


def test_output_folder_rule(tmp_path):
    from directfusion.io.atomic import MARKER, OutputFolder, read_marker

    out = tmp_path / "a" / "b" / "out"
    with pytest.raises(RuntimeError):
        with OutputFolder.claim(out, "track", fingerprint="f1").begin():
            raise RuntimeError("failed before writing anything")
    assert not (tmp_path / "a").exists()  # the folders the claim created are gone again

    with OutputFolder.claim(out, "track", fingerprint="f1").begin() as folder:
        (out / "x.txt").write_text("1")
        (out / "sub").mkdir()
        (out / "sub" / "y.txt").write_text("2")
        folder.finish()
    assert read_marker(out)["files"] == ["sub/y.txt", "x.txt"]
    (out / "mine.txt").write_text("the user's")
    with pytest.raises(OutputError, match="holds the output of `track`"):
        OutputFolder.claim(out, "fuse")
    # a rerun replaces the earlier set at begin(), not before: a run stopped earlier leaves it
    folder = OutputFolder.claim(out, "track", fingerprint="f2")
    assert (out / "x.txt").exists() and folder.has_previous
    with folder.begin():
        assert sorted(p.name for p in out.iterdir()) == [MARKER, "mine.txt"]
        (out / "z.txt").write_text("3")
        folder.finish()
    assert read_marker(out)["files"] == ["z.txt"] and (out / "mine.txt").read_text() == "the user's"
    # resumable commands: same fingerprint keeps, another one is refused unless forced
    with OutputFolder.claim(out, "track", fingerprint="f2", resume=True).begin() as folder:
        assert folder.resumed and (out / "z.txt").exists()
        folder.finish()
    with pytest.raises(OutputError, match="--force"):
        OutputFolder.claim(out, "track", fingerprint="f3", resume=True)
    with OutputFolder.claim(out, "track", fingerprint="f3", resume=True, force=True).begin() as folder:
        assert not (out / "z.txt").exists()
        folder.finish()
    # a hostile marker cannot make a rerun delete anything outside the folder
    victim = tmp_path / "victim.txt"
    victim.write_text("keep")
    (out / MARKER).write_text('{"schema": "directfusion.output/1", "command": "track", "state": "complete", '
                              '"files": ["../victim.txt", "/etc/hostname", "mine.txt/../../victim.txt"]}')
    OutputFolder.claim(out, "track").begin()
    assert victim.read_text() == "keep" and (out / "mine.txt").exists()
    (out / MARKER).write_text("{not json")
    with pytest.raises(OutputError, match="output marker"):
        OutputFolder.claim(out, "track")


def test_output_folder_refuses_foreign_files(tmp_path):
    from directfusion.io.atomic import OutputFolder

    out = tmp_path / "mine"
    out.mkdir()
    (out / "config.yaml").write_text("mine")
    with pytest.raises(OutputError, match="not empty and holds no earlier `track` output"):
        OutputFolder.claim(out, "track")
    assert os.listdir(out) == ["config.yaml"]
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(KeyboardInterrupt):
        with OutputFolder.claim(empty, "track").begin():
            raise KeyboardInterrupt
    assert empty.is_dir() and os.listdir(empty) == []  # an empty folder the user made stays, empty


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
    assert not (tmp_path / "a").exists()  # checked, not created: the first write makes the folders
    atomic_write_text(out, "{}")
    assert out.read_text() == "{}"
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="is not a folder"):
        check_output_file(tmp_path / "file" / "sub" / "f.json")
    with pytest.raises(OutputError, match="too long"):
        check_output_file(tmp_path / ("n" * 300) / "f.json")
    with pytest.raises(OutputError, match="file name is too long"):
        check_output_file(tmp_path / ("n" * 300 + ".json"))
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        if not os.access(ro, os.W_OK):  # root writes anyway (the read-only mount cases run elsewhere)
            with pytest.raises(OutputError, match="not writable"):
                check_output_file(ro / "new" / "f.json")
    finally:
        ro.chmod(0o755)


def test_a_failed_write_removes_the_folders_it_created(tmp_path):
    target = tmp_path / "a" / "b" / "f.txt"
    with pytest.raises(RuntimeError):
        with atomic_open(target) as f:
            f.write(b"half")
            raise RuntimeError("stop")
    assert os.listdir(tmp_path) == []
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "keep.txt").write_text("mine")
    with pytest.raises(RuntimeError):
        with atomic_open(target) as f:
            raise RuntimeError("stop")
    assert sorted(os.listdir(tmp_path / "a")) == ["keep.txt"]  # only what the write created goes


def test_temporary_beside_reports_the_folders_it_made(tmp_path):
    tmp, created = temporary_beside(tmp_path / "x" / "y" / "run.rrd")
    assert created == tmp_path / "x" and os.path.isfile(tmp)
    os.unlink(tmp)
    remove_created_folders(tmp_path / "x" / "y", created)
    assert os.listdir(tmp_path) == []
    tmp, created = temporary_beside(tmp_path / "run.rrd")
    assert created is None
    os.unlink(tmp)


def test_a_failed_run_removes_the_empty_sub_folders_it_made_and_only_those(tmp_path):
    from directfusion.io.atomic import OutputFolder

    out = tmp_path / "out"
    out.mkdir()
    (out / "mine-empty").mkdir()  # the user's empty folder: stays
    with pytest.raises(RuntimeError):
        with OutputFolder.claim(out, "demo").begin() as folder:
            atomic_write_text(folder.path / "config.yaml", "x: 1\n")
            (folder.path / "calibration" / "boards" / "left").mkdir(parents=True)  # writers that then failed
            raise RuntimeError("disk full")
    assert sorted(p.name for p in out.iterdir()) == [".directfusion-output", "config.yaml", "mine-empty"]
    with pytest.raises(RuntimeError):
        with OutputFolder.claim(tmp_path / "empty", "track") as folder:
            (tmp_path / "empty").mkdir(exist_ok=True)
            raise RuntimeError("before any write")
    assert not (tmp_path / "empty").exists()
    (tmp_path / "e2" / "sub").mkdir(parents=True)  # an empty folder holding an empty folder: both stay
    with pytest.raises(RuntimeError):
        with OutputFolder.claim(tmp_path / "e2", "track").begin():
            raise RuntimeError("stopped")
    assert (tmp_path / "e2" / "sub").is_dir() and os.listdir(tmp_path / "e2") == ["sub"]

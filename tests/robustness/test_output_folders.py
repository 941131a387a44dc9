"""Existing output folders (issue 18 items 1, 2, 3, 6): nothing of the user's is lost, nothing stale is left.

The output-folder rule (``directfusion.io.atomic.OutputFolder``, README "Output folders"): a command
writes only into a folder that is new, empty, or holds its own earlier output (the marker
``.directfusion-output``); it removes only temporary files a killed run of directfusion left; a
rerun replaces the whole earlier output set, or (``align`` with other inputs or options) refuses
unless ``--force``. Each case checks the exit code, the one-line message, and that the inputs and
every file not the command's own are byte-identical afterwards.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from clitools import checksums, listing
from robustness.harness import subprocess_argv

MARKER = ".directfusion-output"


def _one_error(res, *needles: str, code: int = 1) -> str:
    assert res.code == code, (res.code, res.stdout[-400:], res.stderr[-800:])
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("error:")]
    assert len(errors) == 1 and lines[-1] == errors[0], res.stderr
    for n in needles:
        assert n in errors[0], (n, errors[0])
    return errors[0]


def _user_folder(path: Path) -> Path:
    """A folder of the user's own files, named like outputs (the issue's data-loss case)."""
    path.mkdir(parents=True)
    (path / "config.yaml").write_text("my: own settings\n")
    (path / "trajectory.tum").write_text("# my hand-made trajectory\n0 0 0 0 0 0 0 1\n")
    (path / ".tmp-draft.txt").write_text("a draft another program keeps here\n")
    (path / "notes").mkdir()
    (path / "notes" / "a.txt").write_text("x")
    return path


def _commands(p, out: Path) -> dict[str, list[str]]:
    return {
        "align": ["align", p.capture_d415, "-o", out, "-j", "1"],
        "track": ["track", p.capture, "-o", out],
        "fuse": ["fuse", p.capture, "--trajectory", p.trajectory, "-o", out],
        "reconstruct": ["reconstruct", p.capture, "-o", out, "--no-loop"],
        "demo": ["demo", "-o", out, "--frames", "10"],
    }


@pytest.mark.parametrize("command", ["align", "track", "fuse", "reconstruct", "demo", "calibrate"])
def test_a_folder_of_user_files_is_refused_and_kept(command, pristine, tmp_path, cli):
    out = _user_folder(tmp_path / "mine")
    before = checksums(out, pristine.root)
    if command == "calibrate":
        if pristine.board is None:
            pytest.skip(pristine.unavailable.get("board", "no board images"))
        argv = ["calibrate", "--board", "9x6@0.025", "--camera", f"rgb={pristine.board}", "-o", tmp_path / "rig.yaml",
                "--report", out]
    else:
        argv = _commands(pristine, out)[command]
    t0 = time.perf_counter()
    res = cli(*argv)
    assert time.perf_counter() - t0 < 15
    _one_error(res, str(out), "not empty", "choose a new or empty folder")
    assert checksums(out, pristine.root) == before
    assert not (out / MARKER).exists() and not (tmp_path / "rig.yaml").exists()


def test_track_into_an_align_output_refuses_and_align_still_resumes(pristine, tmp_path, cli):
    out = tmp_path / "aligned"
    assert cli("align", pristine.capture_d415, "-o", out, "-j", "1").code == 0
    before = checksums(out)
    res = cli("track", pristine.capture, "-o", out)
    _one_error(res, str(out), "holds the output of `align`")
    assert checksums(out) == before  # its config.yaml is not replaced
    res = cli("align", pristine.capture_d415, "-o", out, "-j", "1")
    assert res.code == 0, res.stderr
    assert "kept from an earlier run" in res.stdout and checksums(out).keys() == before.keys()
    res = cli("align", pristine.capture_d415, "-o", out, "-j", "1", "--force")
    assert res.code == 0, res.stderr
    assert checksums(out).keys() == before.keys()


def test_only_temporaries_of_ended_runs_are_removed(pristine, tmp_path, cli):
    """A killed run's ``.tmp-df<pid>-*`` goes; another program's ``.tmp-*`` and a live run's stay."""
    out = tmp_path / "out"
    assert cli("track", pristine.capture, "-o", out).code == 0
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (out / f".tmp-df{dead.pid}-stats.json.abc123").write_text("half a file")
    (out / f".tmp-df{os.getpid()}-live.txt.abc123").write_text("being written")
    (out / ".tmp-draft.txt").write_text("someone else's")
    (out / "my-notes.txt").write_text("added by the user after the run")
    res = cli("track", pristine.capture, "-o", out)
    assert res.code == 0, res.stderr
    names = {p.name for p in out.iterdir()}
    assert f".tmp-df{dead.pid}-stats.json.abc123" not in names
    assert {f".tmp-df{os.getpid()}-live.txt.abc123", ".tmp-draft.txt", "my-notes.txt"} <= names
    assert (out / "my-notes.txt").read_text() == "added by the user after the run"


def test_reconstruct_rerun_with_other_inputs_replaces_the_whole_output(pristine, tmp_path, cli):
    out = tmp_path / "X"
    res = cli("reconstruct", pristine.capture, "-o", out, "--no-loop")
    assert res.code == 0, res.stderr
    assert (out / "map.ply").is_file() and (out / "preview.png").is_file()
    (out / "my-notes.txt").write_text("mine")
    res = cli("reconstruct", pristine.tum, "--rig", pristine.rig, "--no-map", "--no-loop", "-o", out)
    assert res.code == 0, res.stderr
    names = set(listing(out))
    assert "map.ply" not in names and "preview.png" not in names, names
    assert {"trajectory.tum", "keyframes.tum", "stats.json", "config.yaml", "my-notes.txt"} <= names
    assert str(pristine.tum) in (out / "config.yaml").read_text()
    marker = json.loads((out / MARKER).read_text())
    assert marker["command"] == "reconstruct" and marker["state"] == "complete"
    assert "my-notes.txt" not in marker["files"] and "trajectory.tum" in marker["files"]


@pytest.fixture(scope="module")
def d415_30(tmp_path_factory):
    """30 frames of the d415 form at 160x120."""
    from directfusion.fixtures import SyntheticCapture
    from directfusion.fixtures.captures import write_synthetic_capture
    from robustness.corpus import small_rigs

    cap = SyntheticCapture(seed=3, form="d415", rig=small_rigs()[0], frames=30)
    return write_synthetic_capture(cap, tmp_path_factory.mktemp("d415_30") / "d415")


def test_align_force_with_fewer_frames_leaves_no_orphans(pristine, d415_30, tmp_path, cli):
    out = tmp_path / "aligned"
    assert cli("align", d415_30, "-o", out, "-j", "1").code == 0
    assert len(list((out / "depth").glob("*.png"))) == 30
    before = checksums(out)
    res = cli("align", pristine.capture_d415, "-o", out, "-j", "1")
    _one_error(res, str(out), "other inputs or options", "--force")
    assert checksums(out) == before
    res = cli("align", pristine.capture_d415, "-o", out, "-j", "1", "--force")
    assert res.code == 0, res.stderr
    assert sorted(p.name for p in (out / "depth").iterdir()) == [f"{i:06d}.png" for i in range(6)]
    assert sorted(p.name for p in (out / "color").iterdir()) == [f"{i:06d}.png" for i in range(6)]
    from directfusion.io import open_capture

    with open_capture(out) as cap:
        assert len(cap) == 6


def test_align_resume_registers_a_frame_changed_under_the_same_name(pristine, tmp_path, cli):
    src = tmp_path / "in"
    shutil.copytree(pristine.capture_d415, src)
    out = tmp_path / "aligned"
    assert cli("align", src, "-o", out, "-j", "1").code == 0
    old = (out / "color" / "000002.png").read_bytes()
    # new pixels, same name, same size and mtime (a resume by path, size or mtime would keep the old frame)
    from directfusion.io.images import read_color, write_color

    f = src / "color" / "000002.png"
    st = f.stat()
    img = read_color(f)
    write_color(f, np.ascontiguousarray(255 - img))
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))
    res = cli("align", src, "-o", out, "-j", "1")
    assert res.code == 0, res.stderr
    rows = {ln.split("│")[1].strip(): ln.split("│")[2].strip() for ln in res.stdout.splitlines() if ln.count("│") >= 3}
    assert rows["registered now"] == "1" and rows["kept from an earlier run"] == "5", res.stdout
    assert (out / "color" / "000002.png").read_bytes() != old
    fresh = tmp_path / "fresh"
    assert cli("align", src, "-o", fresh, "-j", "1").code == 0
    for sub in ("color", "depth"):
        for p in sorted((fresh / sub).iterdir()):
            assert (out / sub / p.name).read_bytes() == p.read_bytes(), p


def test_align_several_captures_stay_inside_out(pristine, tmp_path, cli):
    """``align dir/sub/.. other -o m/out``: every capture under ``m/out``, names safe and unique."""
    w = tmp_path / "w"
    shutil.copytree(pristine.capture_d415, w / "dir")
    (w / "dir" / "sub").mkdir()
    shutil.copytree(pristine.capture_d415, w / "other")
    shutil.copytree(pristine.capture_d415, w / "x" / "DIR")
    shutil.copytree(pristine.capture_d415, w / "..hidden")
    before = checksums(w)
    m = tmp_path / "m"
    res = cli("align", f"{w}/dir/sub/..", w / "other", w / "x" / "DIR", w / "..hidden", "-o", m / "out", "-j", "1")
    assert res.code == 0, res.stderr
    assert [p.name for p in m.iterdir()] == ["out"]  # nothing beside -o
    subs = sorted(p.name for p in (m / "out").iterdir())
    assert subs == ["DIR-2", "dir", "hidden", "other"], subs
    for s in subs:
        assert (m / "out" / s / "capture.yaml").is_file()
    assert checksums(w) == before


@pytest.mark.parametrize("command", ["track", "fuse", "reconstruct"])
def test_a_recording_inside_out_is_part_of_the_output_set(command, pristine, tmp_path, cli):
    """``--rerun OUT/run.rrd``: the recording is listed in the marker and replaced by a rerun like
    the other outputs (a later run does not take it for a file of the user's)."""
    pytest.importorskip("rerun")
    out = tmp_path / "out"
    argv = _commands(pristine, out)[command]
    res = cli(*argv, "--rerun", out / "run.rrd")
    assert res.code == 0, res.stderr
    marker = json.loads((out / MARKER).read_text())
    assert marker["state"] == "complete" and "run.rrd" in marker["files"], marker
    assert marker["foreign"] == []
    # the same run again replaces it (a user file would make the folder refused or be kept)
    res = cli(*argv, "--rerun", out / "run.rrd")
    assert res.code == 0, res.stderr
    assert "run.rrd" in json.loads((out / MARKER).read_text())["files"]
    # a rerun without --rerun removes the earlier recording with the rest of the earlier output set
    res = cli(*argv)
    assert res.code == 0, res.stderr
    assert not (out / "run.rrd").exists()
    assert "run.rrd" not in json.loads((out / MARKER).read_text())["files"]


def test_a_recording_outside_out_stays_the_users(pristine, tmp_path, cli):
    pytest.importorskip("rerun")
    out = tmp_path / "out"
    rrd = tmp_path / "run.rrd"
    argv = _commands(pristine, out)["track"]
    assert cli(*argv, "--rerun", rrd).code == 0
    assert rrd.is_file()
    assert cli(*argv).code == 0
    assert rrd.is_file()  # not part of the output set: a rerun leaves it


# -- a failed run leaves no empty folder it created, and what was there before as it was ---------------
def _all_depth_zero(src: Path, dst: Path) -> Path:
    import cv2

    shutil.copytree(src, dst)
    for f in sorted((dst / "depth").iterdir()):
        img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        assert cv2.imwrite(str(f), np.zeros_like(img))
    return dst


def _failing(command: str, p, tmp_path: Path, out: Path) -> tuple[list, str]:
    """argv of a run of ``command`` that fails after claiming its output, and the expected message."""
    if command in ("track", "reconstruct"):
        cap = _all_depth_zero(p.capture, tmp_path / "in" / "zero")
        return [command, cap, "-o", out], "no frame could be tracked"
    if command == "fuse":  # poses nowhere near the frames' timestamps: nothing to fuse
        traj = tmp_path / "in" / "far.tum"
        traj.parent.mkdir(parents=True, exist_ok=True)
        traj.write_text("".join(f"{1e6 + i} 0 0 0 0 0 0 1\n" for i in range(3)))
        return ["fuse", p.capture, "--trajectory", traj, "-o", out], "no frame"
    if command == "calibrate":  # images without a board
        return ["calibrate", "--board", "9x6@0.025", "--camera", f"rgb={p.capture / 'color'}", "-o",
                out / "rig.yaml"], "board"
    if command == "mesh":  # a map with no surface to mesh
        from directfusion.io.ply import read_surfel_ply, write_surfel_ply

        cloud = read_surfel_ply(p.surfel_map)
        one = tmp_path / "in" / "one.ply"
        one.parent.mkdir(parents=True, exist_ok=True)
        write_surfel_ply(one, cloud[:1] if hasattr(cloud, "__getitem__") else cloud)
        return ["mesh", one, "-o", out / "mesh.ply"], str(one)
    raise AssertionError(command)


@pytest.mark.parametrize("command", ["track", "reconstruct", "fuse", "calibrate"])
@pytest.mark.parametrize("where", ["new", "existing"])
def test_a_failed_run_leaves_no_folder_it_created(command, where, pristine, tmp_path, cli):
    """A run that fails after claiming its output (all frames lost, no board found) removes the
    folders it created (``-o a/b/c``: all three) and leaves a folder that was there byte-identical."""
    base = tmp_path / "w"
    base.mkdir()
    if where == "existing":
        (base / "a").mkdir()
        (base / "a" / "mine.txt").write_text("the user's")
    out = base / "a" / "b" / "c"
    argv, needle = _failing(command, pristine, tmp_path, out)
    if command == "calibrate" and pristine.board is None:
        pytest.skip(pristine.unavailable.get("board", "no board images"))
    before = checksums(base)
    res = cli(*argv)
    _one_error(res, needle)
    after = sorted(str(p.relative_to(base)) for p in base.rglob("*"))
    assert after == ([] if where == "new" else ["a", "a/mine.txt"]), after
    assert checksums(base) == before


@pytest.mark.parametrize("command", ["track", "reconstruct"])
def test_a_failed_run_with_a_recording_leaves_no_folder(command, pristine, tmp_path, cli):
    """``--rerun`` into -o or into a new folder elsewhere: a failed run leaves neither folder."""
    pytest.importorskip("rerun")
    out = tmp_path / "w" / "out"
    argv, needle = _failing(command, pristine, tmp_path, out)
    for rrd in (out / "run.rrd", tmp_path / "w" / "rec" / "deep" / "run.rrd"):
        res = cli(*argv, "--rerun", rrd)
        _one_error(res, needle)
        assert not (tmp_path / "w").exists() or not any((tmp_path / "w").iterdir()), list((tmp_path / "w").rglob("*"))


def test_a_failed_rerun_keeps_the_earlier_output(pristine, tmp_path, cli):
    """A run into its own earlier output that fails before writing leaves that output byte-identical."""
    out = tmp_path / "out"
    assert cli("track", pristine.capture, "-o", out).code == 0
    before = checksums(out)
    argv, needle = _failing("track", pristine, tmp_path, out)
    _one_error(cli(*argv), needle)
    assert checksums(out) == before


def test_align_failing_late_keeps_what_it_registered_for_a_resume(pristine, tmp_path, cli):
    """``--on-bad-frame error`` stops at a bad frame: the frames registered before it are kept,
    marked incomplete (no capture.yaml), and a rerun after the input is fixed resumes them."""
    src = tmp_path / "in"
    shutil.copytree(pristine.capture_d415, src)
    bad = src / "depth" / "000003.png"
    good = bad.read_bytes()
    bad.write_bytes(b"")
    out = tmp_path / "aligned"
    _one_error(cli("align", src, "-o", out, "-j", "1", "--on-bad-frame", "error"), str(bad), "frame 3")
    assert not (out / "capture.yaml").exists() and (out / ".align-sources").is_file()
    bad.write_bytes(good)
    res = cli("align", src, "-o", out, "-j", "1", "--on-bad-frame", "error")
    assert res.code == 0, res.stderr
    rows = {ln.split("│")[1].strip(): ln.split("│")[2].strip() for ln in res.stdout.splitlines() if ln.count("│") >= 3}
    assert rows["kept from an earlier run"] == "3" and rows["registered now"] == "3", res.stdout


# -- align's resume: file facts first, content when they differ ------------------------------------------
def _resume_rows(res) -> dict[str, str]:
    return {ln.split("│")[1].strip(): ln.split("│")[2].strip() for ln in res.stdout.splitlines() if ln.count("│") >= 3}


def test_align_resume_of_unchanged_files_decodes_nothing(pristine, tmp_path, cli, monkeypatch):
    """A resume whose inputs and outputs have the recorded size, mtime, ctime and inode keeps every
    frame without decoding one (it decoded each kept frame's input and output before)."""
    from directfusion.io import images

    src = tmp_path / "in"
    shutil.copytree(pristine.capture_d415, src)
    out = tmp_path / "aligned"
    assert cli("align", src, "-o", out, "-j", "1").code == 0
    decoded = []
    for name in ("read_color", "read_depth"):
        real = getattr(images, name)
        monkeypatch.setattr(images, name, lambda *a, _real=real, **k: decoded.append(a[0]) or _real(*a, **k))
    import directfusion.io.capture_folder as cf
    for name in ("read_color", "read_depth"):
        monkeypatch.setattr(cf, name, getattr(images, name))
    from directfusion.align import batch

    monkeypatch.setattr(batch, "frame_signature", lambda f: pytest.fail("a kept frame was hashed"))
    res = cli("align", src, "-o", out, "-j", "1")
    assert res.code == 0, res.stderr
    assert _resume_rows(res)["kept from an earlier run"] == "6"
    kept_reads = [p for p in decoded if "in" in Path(p).parts or "aligned" in Path(p).parts]
    assert len(kept_reads) <= 2, kept_reads  # the first frame's check before any work (_preflight), nothing per frame


@pytest.mark.parametrize("how", ["rewritten, mtime restored", "in place, same size, mtime restored",
                                 "touched, same content"])
def test_align_resume_checks_content_when_the_facts_differ(how, pristine, tmp_path, cli):
    """A frame changed under the same name is registered again whatever was kept of its file's
    facts (size and mtime restored: the inode or the ctime differ, so its content is hashed); a
    file only touched is hashed, found unchanged and kept."""
    import cv2

    src = tmp_path / "in"
    shutil.copytree(pristine.capture_d415, src)
    f = src / "color" / "000002.png"
    img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
    stored = [cv2.IMWRITE_PNG_COMPRESSION, 0]  # zlib's stored blocks: any pixels give the same file size
    assert cv2.imwrite(str(f), img, stored)
    out = tmp_path / "aligned"
    assert cli("align", src, "-o", out, "-j", "1").code == 0
    st = f.stat()
    if how.startswith("rewritten"):  # a new file renamed over it: a new inode
        tmp = f.with_name("new.png")
        assert cv2.imwrite(str(tmp), 255 - img)
        os.replace(tmp, f)
    elif how.startswith("in place"):  # same inode, same size: only the ctime tells
        ok, enc = cv2.imencode(".png", 255 - img, stored)
        assert ok and len(enc) == st.st_size
        with open(f, "r+b") as fh:
            fh.write(enc.tobytes())
    else:
        os.utime(f, None)
    if not how.startswith("touched"):
        os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))
        assert f.stat().st_mtime_ns == st.st_mtime_ns
        if how.startswith("in place"):
            assert (f.stat().st_size, f.stat().st_ino) == (st.st_size, st.st_ino)
    res = cli("align", src, "-o", out, "-j", "1")
    assert res.code == 0, res.stderr
    rows = _resume_rows(res)
    again = "0" if how.startswith("touched") else "1"
    assert rows["registered now"] == again and rows["kept from an earlier run"] == str(6 - int(again)), res.stdout
    fresh = tmp_path / "fresh"
    assert cli("align", src, "-o", fresh, "-j", "1").code == 0
    for sub in ("color", "depth"):
        for p in sorted((fresh / sub).iterdir()):
            assert (out / sub / p.name).read_bytes() == p.read_bytes(), p
    if how.startswith("touched"):  # the new facts are recorded: the next resume is cheap again
        from directfusion.align.batch import file_facts
        from directfusion.io import open_capture

        lines = {ln.split()[0]: ln.split() for ln in (out / ".align-sources").read_text().splitlines()
                 if not ln.startswith("#")}
        with open_capture(src) as cap:
            assert lines["2"][2] == file_facts(cap.frame_files(2))


def test_align_resume_rechecks_an_output_frame_changed_behind_its_back(pristine, tmp_path, cli):
    src = tmp_path / "in"
    shutil.copytree(pristine.capture_d415, src)
    out = tmp_path / "aligned"
    assert cli("align", src, "-o", out, "-j", "1").code == 0
    (out / "depth" / "000004.png").write_bytes(b"truncated")
    res = cli("align", src, "-o", out, "-j", "1")
    assert res.code == 0, res.stderr
    assert _resume_rows(res)["registered now"] == "1"
    fresh = tmp_path / "fresh"
    assert cli("align", src, "-o", fresh, "-j", "1").code == 0
    assert (out / "depth" / "000004.png").read_bytes() == (fresh / "depth" / "000004.png").read_bytes()


def test_align_resume_of_an_older_run_checks_content_and_records_the_facts(pristine, tmp_path, cli):
    """``.align-sources`` of a run before the facts were recorded (``index content``): checked by content."""
    src = tmp_path / "in"
    shutil.copytree(pristine.capture_d415, src)
    out = tmp_path / "aligned"
    assert cli("align", src, "-o", out, "-j", "1").code == 0
    sources = out / ".align-sources"
    lines = [ln.split() for ln in sources.read_text().splitlines() if not ln.startswith("#")]
    sources.write_text("".join(f"{p[0]} {p[1]}\n" for p in lines))
    res = cli("align", src, "-o", out, "-j", "1")
    assert res.code == 0, res.stderr
    assert _resume_rows(res)["kept from an earlier run"] == "6"
    assert [ln.split()[:4] for ln in sources.read_text().splitlines() if not ln.startswith("#")] == \
        [p[:4] for p in lines]

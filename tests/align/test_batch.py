"""Batch ``align``: capture folders, resumability after SIGKILL, parallel workers, bad input (criteria 4, 5)."""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from clitools import align_sources_identity
from directfusion.align import DepthRegistrar, align_capture
from directfusion.io import open_capture
from directfusion.io.images import read_depth

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def d415_capture(tmp_path_factory):
    from directfusion.fixtures.captures import write_room_capture

    out = tmp_path_factory.mktemp("cap") / "room-d415"
    write_room_capture(out, form="d415", frames=24, seed=3, noise=True)
    return out


def _checksums(folder: Path) -> dict[str, str]:
    """Every file's SHA-256; ``.align-sources`` by what identical runs share of it."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            data = p.read_bytes()
            out[str(p.relative_to(folder))] = hashlib.sha256(
                align_sources_identity(data) if p.name == ".align-sources" else data).hexdigest()
    return out


def _outputs(folder: Path) -> dict[str, str]:
    """Every output file's checksum except config.yaml (it records when it was created)."""
    return {k: v for k, v in _checksums(folder).items() if k != "config.yaml"}


@pytest.mark.slow
def test_align_writes_a_registered_capture_folder(d415_capture, tmp_path):
    before = _checksums(d415_capture)
    out = tmp_path / "aligned"
    s = align_capture(d415_capture, out, workers=1)
    assert (s.frames_in, s.frames_out, s.written, s.reused, s.skipped) == (24, 24, 24, 0, [])
    assert _checksums(d415_capture) == before
    cap = open_capture(out)
    src = open_capture(d415_capture)
    assert cap.rig.registered and cap.rig.depth_camera == "rgb" and cap.rig.depth_scale == src.rig.depth_scale
    assert np.array_equal(cap.timestamps(), src.timestamps())
    reg = DepthRegistrar(src.rig)
    for i in (0, 13):
        f, g = cap.frame(i), src.frame(i)
        assert np.array_equal(f.color, g.color)
        assert np.array_equal(f.depth, reg(g.depth))
    # colour passes through: the input's 8-bit RGB PNGs are copied byte for byte
    assert (out / "color" / "000005.png").read_bytes() == (d415_capture / "color" / "000005.png").read_bytes()
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["command"] == "align" and cfg["config"]["register"]["method"] == "w-matrix"
    # a rerun keeps everything and changes nothing
    outputs = _outputs(out)
    s2 = align_capture(d415_capture, out, workers=1)
    assert (s2.written, s2.reused) == (0, 24)
    assert _outputs(out) == outputs


@pytest.mark.slow
def test_two_workers_give_the_same_bytes_as_one(d415_capture, tmp_path):
    a = align_capture(d415_capture, tmp_path / "one", workers=1, method="exact")
    b = align_capture(d415_capture, tmp_path / "two", workers=2, method="exact")
    assert b.workers == 2 and a.frames_out == b.frames_out == 24
    assert _outputs(tmp_path / "one") == _outputs(tmp_path / "two")


@pytest.mark.slow
def test_sigkill_halfway_then_rerun_is_byte_identical_to_a_clean_run(d415_capture, tmp_path):
    clean, killed = tmp_path / "clean", tmp_path / "killed"
    align_capture(d415_capture, clean, workers=1, method="exact")
    cmd = [sys.executable, "-m", "directfusion", "align", str(d415_capture), "-o", str(killed),
           "--method", "exact", "--workers", "1"]
    env = {**os.environ, "DIRECTFUSION_NO_PROGRESS": "1"}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 120
        while time.time() < deadline:
            n = len(list((killed / "depth").glob("*.png"))) if (killed / "depth").is_dir() else 0
            if n >= 10 or proc.poll() is not None:
                break
            time.sleep(0.01)
        assert proc.poll() is None, "the run ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    written = len(list((killed / "depth").glob("*.png")))
    assert 10 <= written < 24
    assert not (killed / "capture.yaml").exists()  # the folder does not claim to be complete
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert _outputs(killed) == _outputs(clean)


@pytest.mark.slow
def test_corrupt_frame_in_the_middle_is_skipped_and_reported_or_an_error(d415_capture, tmp_path, cli):
    bad = tmp_path / "bad"
    shutil.copytree(d415_capture, bad)
    p = bad / "depth" / "000007.png"
    p.write_bytes(p.read_bytes()[:300])  # truncated
    before = _checksums(bad)
    r = cli("align", bad, "-o", tmp_path / "out", "--workers", "1")
    assert r.code == 0, r.stderr
    assert "frame 7 skipped" in r.stderr and "000007.png" in r.stderr and "truncated" in r.stderr
    cap = open_capture(tmp_path / "out")
    assert len(cap) == 23
    meta = yaml.safe_load((tmp_path / "out" / "capture.yaml").read_text())["metadata"]
    assert [s["index"] for s in meta["skipped_frames"]] == [7]
    src_ts = open_capture(bad).timestamps()
    assert np.array_equal(cap.timestamps(), np.delete(src_ts, 7))
    r = cli("align", bad, "-o", tmp_path / "out2", "--workers", "1", "--on-bad-frame", "error")
    assert r.code == 1 and r.stderr.startswith("error:") and "000007.png" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert not (tmp_path / "out2" / "capture.yaml").exists()
    assert _checksums(bad) == before


def _one_line_error(r, *needles):
    assert r.code == 1, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "Traceback" not in r.stderr, r.stderr
    for n in needles:
        assert n in lines[0], lines[0]


@pytest.mark.slow
def test_bad_input_gives_one_line_errors_and_loses_nothing(d415_capture, tmp_path, cli):
    before = _checksums(d415_capture)
    # a rig without a colour camera apart from the depth camera
    r = cli("align", d415_capture, "-o", tmp_path / "a", "--rig", "tum-fr1")
    _one_line_error(r, "nothing to align")
    assert not (tmp_path / "a").exists()
    # depth images and rig of different sizes
    rig = yaml.safe_load((d415_capture / "rig.yaml").read_text())
    rig["cameras"]["left"].update(width=1280, height=720)
    (tmp_path / "big.yaml").write_text(yaml.safe_dump(rig))
    r = cli("align", d415_capture, "-o", tmp_path / "b", "--rig", tmp_path / "big.yaml")
    _one_line_error(r, "640x480", "1280x720")
    assert not (tmp_path / "b").exists()
    # the output folder is the input folder
    r = cli("align", d415_capture, "-o", d415_capture)
    _one_line_error(r, "inside the input")
    # an unknown method
    r = cli("align", d415_capture, "-o", tmp_path / "c", "--method", "nearest")
    _one_line_error(r, "--method")
    # a folder that is not an earlier align run
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "notes.txt").write_text("mine")
    r = cli("align", d415_capture, "-o", tmp_path / "d")
    _one_line_error(r, "not empty")
    assert (tmp_path / "d" / "notes.txt").read_text() == "mine"
    assert _checksums(d415_capture) == before


@pytest.mark.slow
def test_changed_arguments_need_force(d415_capture, tmp_path, cli):
    out = tmp_path / "o"
    assert cli("align", d415_capture, "-o", out, "-j", "1").code == 0
    r = cli("align", d415_capture, "-o", out, "-j", "1", "--method", "exact")
    _one_line_error(r, "--force")
    r = cli("align", d415_capture, "-o", out, "-j", "1", "--method", "exact", "--force")
    assert r.code == 0, r.stderr
    assert "exact" in r.stdout
    d0 = read_depth(out / "depth" / "000000.png")
    src = open_capture(d415_capture)
    assert np.array_equal(d0, DepthRegistrar(src.rig, method="exact")(src.frame(0).depth))


@pytest.mark.slow
def test_a_different_capture_at_the_same_path_needs_force(d415_capture, tmp_path, cli):
    """Resume keeps finished frames only for the same input: new timestamps (another recording copied
    to the same place) make the fingerprint differ."""
    src = tmp_path / "cap"
    shutil.copytree(d415_capture, src)
    out = tmp_path / "o"
    assert cli("align", src, "-o", out, "-j", "1").code == 0
    lines = (src / "frames.txt").read_text().splitlines()
    shifted = [ln if ln.startswith("#") else " ".join([ln.split()[0], f"{float(ln.split()[1]) + 100:.6f}", *ln.split()[2:]])
               for ln in lines]
    (src / "frames.txt").write_text("\n".join(shifted) + "\n")
    _one_line_error(cli("align", src, "-o", out, "-j", "1"), "--force")
    r = cli("align", src, "-o", out, "-j", "1", "--force")
    assert r.code == 0, r.stderr
    assert open_capture(out).timestamps()[0] == pytest.approx(open_capture(src).timestamps()[0])


class _Sequential:
    """A sequential-only view of a capture (like RealSense playback): iteration, no frame(i)."""

    def __init__(self, inner, fail_at=None):
        from directfusion.frame import Capture

        class Seq(Capture):
            kind = "sequential test capture"

            def __init__(s):
                s.path, s.rig, s.metadata = inner.path, inner.rig, {"name": "seq"}

            def __len__(s):
                return len(inner)

            def timestamps(s):
                return inner.timestamps()

            def __iter__(s):
                from directfusion.errors import CaptureError

                for i in range(len(inner)):
                    if i == fail_at:
                        raise CaptureError(f"frame {i}: corrupt message", inner.path)
                    yield inner.frame(i)

        self.capture = Seq()


@pytest.mark.slow
def test_sequential_capture_and_capture_objects_with_a_rig_override(d415_capture, tmp_path):
    src = open_capture(d415_capture)
    seq = _Sequential(src).capture
    assert not seq.random_access
    a = align_capture(seq, tmp_path / "seq", workers=1)
    b = align_capture(d415_capture, tmp_path / "ref", workers=1)
    assert a.frames_out == b.frames_out == 24
    assert _outputs(tmp_path / "seq") == _outputs(tmp_path / "ref") | {
        k: v for k, v in _outputs(tmp_path / "seq").items() if k == "capture.yaml"}
    # two workers fed by the main process (sequential reader), and resume
    shutil.rmtree(tmp_path / "seq" / "depth")
    (tmp_path / "seq" / "depth").mkdir()
    c = align_capture(_Sequential(src).capture, tmp_path / "seq", workers=2)
    assert (c.written, c.reused) == (24, 0)
    assert _outputs(tmp_path / "seq")["depth/000005.png"] == _outputs(tmp_path / "ref")["depth/000005.png"]
    # a read error in a sequential reader ends the recording early: reported, not a silent hole
    d = align_capture(_Sequential(src, fail_at=20).capture, tmp_path / "cut", workers=1)
    assert d.frames_out == 20 and [i for i, _ in d.skipped] == [20, 21, 22, 23]
    # a calibrate-style rig (distortion on both cameras) replaces the capture's own
    from directfusion.camera import Distortion, Intrinsics

    rig = src.rig.with_camera("rgb", Intrinsics(640, 480, 616.0, 616.0, 309.0, 235.0, Distortion("plumb_bob", (0.01, -0.02, 0, 0, 0))))
    e = align_capture(src, tmp_path / "rig", rig=rig, workers=1)
    out_rig = open_capture(tmp_path / "rig").rig
    assert e.frames_out == 24 and out_rig.depth_camera == "rgb" and out_rig.color.distortion.model == "plumb_bob"


@pytest.mark.slow
def test_several_captures_go_to_one_sub_folder_each(d415_capture, tmp_path, cli):
    other = tmp_path / "room-d415"
    shutil.copytree(d415_capture, other)
    r = cli("align", d415_capture, other, "-o", tmp_path / "out", "-j", "1")
    assert r.code == 0, r.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["room-d415", "room-d415-2"]
    for sub in ("room-d415", "room-d415-2"):
        assert len(open_capture(tmp_path / "out" / sub)) == 24

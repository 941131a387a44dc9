"""directfusion's capture folder: round trip, atomic and resumable writing, malformed folders, fuzzing."""

from __future__ import annotations

import subprocess
import sys

import tempfile
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from directfusion.camera import Intrinsics
from directfusion.errors import CaptureError, DirectFusionError, ImageError, OutputError, RigError
from directfusion.frame import Frame
from directfusion.io import open_capture
from directfusion.io.capture_folder import CAPTURE_SCHEMA, CaptureFolder, CaptureWriter, parse_frames_txt, write_capture
from directfusion.geometry import make_T
from directfusion.rig import Rig

RNG = np.random.default_rng(0)


def two_camera_rig():
    return Rig(
        {"left": Intrinsics(40, 30, 35.0, 35.0, 19.5, 14.5), "rgb": Intrinsics(48, 36, 42.0, 42.5, 23.5, 17.5)},
        depth_camera="left", color_camera="rgb", depth_scale=0.001,
        T_ref_cam={"rgb": make_T(np.eye(3), [0.015, 0, 0])}, reference="left", name="test",
    )


def frames(n=4, rig=None):
    rig = rig or two_camera_rig()
    out = []
    for i in range(n):
        c = RNG.integers(0, 256, rig.color.shape + (3,), dtype=np.uint8)
        d = RNG.integers(0, 60000, rig.depth.shape, dtype=np.uint16)
        out.append(Frame(i, 100.0 + i / 30, c, d, rig.depth_scale, 100.0 + i / 30 - 0.002 if i % 2 else None))
    return out


@pytest.fixture
def folder(tmp_path):
    rig = two_camera_rig()
    fr = frames(4, rig)
    path = write_capture(tmp_path / "cap", rig, fr, source="unit test", metadata={"note": "x"})
    return path, rig, fr


def test_round_trip(folder):
    path, rig, fr = folder
    cap = open_capture(path)
    assert isinstance(cap, CaptureFolder) and len(cap) == 4 and cap.random_access
    assert cap.rig.to_dict() == rig.to_dict()
    np.testing.assert_allclose(cap.timestamps(), [f.timestamp for f in fr], atol=1e-6)
    for got, want in zip(cap, fr):
        assert np.array_equal(got.color, want.color) and np.array_equal(got.depth, want.depth)
        assert got.depth_scale == 0.001
        if want.depth_timestamp is None:
            assert got.depth_timestamp is None
        else:
            assert got.depth_timestamp == pytest.approx(want.depth_timestamp, abs=1e-6)
    meta = yaml.safe_load((path / "capture.yaml").read_text())
    assert meta["schema"] == CAPTURE_SCHEMA and meta["frames"] == 4 and meta["source"] == "unit test"
    assert cap.metadata["note"] == "x" and cap.metadata["source"] == "unit test"
    lines = (path / "frames.txt").read_text().splitlines()
    assert lines[0].startswith("#") and lines[1] == "0 100.000000 color/000000.png depth/000000.png"
    assert lines[2].split()[4] == f"{100 + 1 / 30 - 0.002:.6f}"
    assert sorted(p.name for p in path.iterdir()) == ["capture.yaml", "color", "depth", "frames.txt", "rig.yaml"]
    assert not list(path.rglob(".tmp-*"))
    # a rig given to the reader wins over rig.yaml (sizes are checked when decoding)
    other = Rig({"c": Intrinsics(48, 36, 1.0, 1.0, 0, 0), "d": Intrinsics(40, 30, 1.0, 1.0, 0, 0)}, "d", "c", 0.002,
                T_ref_cam={"d": np.eye(4)}, reference="c")
    assert open_capture(path, rig=other).frame(0).depth_scale == 0.002


def test_writer_is_resumable_and_writes_capture_yaml_last(tmp_path):
    rig = two_camera_rig()
    fr = frames(3, rig)
    w = CaptureWriter(tmp_path / "out", rig)
    w.write_frame(fr[0])
    w.write_frame(fr[1])
    assert not (tmp_path / "out" / "capture.yaml").exists()  # unfinished: not a capture yet
    with pytest.raises(CaptureError, match="incomplete capture folder: capture.yaml is missing"):
        (tmp_path / "out" / "frames.txt").write_text("")
        open_capture(tmp_path / "out")
    (tmp_path / "out" / "frames.txt").unlink()
    killed = subprocess.Popen([sys.executable, "-c", "pass"])
    killed.wait()
    (tmp_path / "out" / "color" / f".tmp-df{killed.pid}-000002.png.abc").write_bytes(b"half")  # a killed run's leftover
    w2 = CaptureWriter(tmp_path / "out", rig)  # resume
    assert not list((tmp_path / "out").rglob(".tmp-*"))
    assert w2.has_frame(0) and w2.has_frame(1) and not w2.has_frame(2)
    (tmp_path / "out" / "depth" / "000001.png").write_bytes(b"\x89PNG\r\n\x1a\ntruncated")
    assert not w2.has_frame(1) and w2.has_frame(1, verify=False)
    w2.write_frame(fr[1])
    w2.write_frame(fr[2])
    w2.finish([(f.index, f.timestamp, f.depth_timestamp) for f in fr])
    cap = open_capture(tmp_path / "out")
    assert [np.array_equal(a.depth, b.depth) for a, b in zip(cap, fr)] == [True] * 3
    # rewriting a finished folder removes capture.yaml first
    CaptureWriter(tmp_path / "out", rig)
    assert not (tmp_path / "out" / "capture.yaml").exists()


def test_writer_errors(tmp_path):
    rig = two_camera_rig()
    fr = frames(2, rig)
    w = CaptureWriter(tmp_path / "out", rig)
    bad = Frame(0, 0.0, np.zeros((30, 40, 3), np.uint8), fr[0].depth, 0.001)
    with pytest.raises(ImageError, match="frame 0: colour is 40x30, rig says 48x36"):
        w.write_frame(bad)
    bad = Frame(0, 0.0, fr[0].color, np.zeros((36, 48), np.uint16), 0.001)
    with pytest.raises(ImageError, match="frame 0: depth is 48x36, rig says 40x30"):
        w.write_frame(bad)
    w.write_frame(fr[0])
    with pytest.raises(CaptureError, match="frame indices must run 0..N-1, got 1 at position 0"):
        w.finish([(1, 0.0)])
    with pytest.raises(CaptureError, match="frame 1 was not written"):
        w.finish([(0, 0.0), (1, 0.1)])
    with pytest.raises(CaptureError, match="no frames to write"):
        w.finish([])
    assert not (tmp_path / "out" / "capture.yaml").exists()
    # an output folder that is (inside) the input is refused before anything is written
    src = tmp_path / "src"
    src.mkdir()
    (src / "keep.txt").write_text("x")
    with pytest.raises(OutputError, match="inside the input"):
        CaptureWriter(src, rig, inputs=[src])
    with pytest.raises(OutputError, match="inside the input"):
        CaptureWriter(src / "sub", rig, inputs=[src])
    assert sorted(p.name for p in src.iterdir()) == ["keep.txt"]
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="exists and is not a folder"):
        CaptureWriter(tmp_path / "file", rig)


def _break(path: Path, what: str):
    if what == "schema":
        d = yaml.safe_load((path / "capture.yaml").read_text())
        d["schema"] = "directfusion.capture/9"
        (path / "capture.yaml").write_text(yaml.safe_dump(d))
    elif what == "count":
        d = yaml.safe_load((path / "capture.yaml").read_text())
        d["frames"] = 7
        (path / "capture.yaml").write_text(yaml.safe_dump(d))
    elif what == "yaml":
        (path / "capture.yaml").write_text("schema: [oops\n")
    elif what == "list":
        (path / "capture.yaml").write_text("- a\n")
    elif what == "rig":
        (path / "rig.yaml").unlink()
    elif what == "rigbad":
        (path / "rig.yaml").write_text("schema: directfusion.rig/1\ncameras: 3\n")
    elif what == "index":
        (path / "frames.txt").unlink()
    elif what == "image":
        (path / "color" / "000002.png").unlink()
    elif what == "order":
        lines = (path / "frames.txt").read_text().splitlines()
        lines[1], lines[2] = lines[2], lines[1]
        (path / "frames.txt").write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    "what,err,msg",
    [
        ("schema", CaptureError, r"capture\.yaml: schema: expected 'directfusion\.capture/1', got 'directfusion\.capture/9'"),
        ("count", CaptureError, r"capture\.yaml: frames: capture\.yaml says 7, frames\.txt lists 4"),
        ("yaml", CaptureError, r"capture\.yaml: not valid YAML at line \d+"),
        ("list", CaptureError, r"capture\.yaml: not a capture file: expected a YAML mapping"),
        ("rig", CaptureError, r"rig file rig\.yaml is missing"),
        ("rigbad", RigError, r"rig\.yaml: cameras: must be a non-empty mapping"),
        ("index", CaptureError, r"frames\.txt: frame index is missing"),
        ("image", CaptureError, r"frame 2: file color/000002\.png named in frames\.txt is missing"),
        ("order", CaptureError, r"frames\.txt: line 2: frame index 1, expected 0"),
    ],
)
def test_malformed_capture_folders(folder, what, err, msg):
    path = folder[0]
    _break(path, what)
    with pytest.raises(err, match=msg) as e:
        open_capture(path)
    assert "\n" not in str(e.value)


def test_decoding_checks_sizes_against_the_rig(folder):
    path, rig, fr = folder
    from directfusion.io.images import write_depth

    write_depth(path / "depth" / "000001.png", np.zeros((36, 48), np.uint16))  # colour-sized depth
    cap = open_capture(path)
    cap.frame(0)
    with pytest.raises(ImageError, match=r"000001\.png: depth image is 48x36, expected 40x30"):
        cap.frame(1)


@pytest.mark.parametrize(
    "text,msg",
    [
        ("0 1.0 c.png\n", "line 1: expected 'index timestamp color_path depth_path"),
        ("0 1.0 c.png d.png 2.0 extra\n", "line 1: expected"),
        ("x 1.0 c.png d.png\n", "line 1: bad index or timestamp"),
        ("0 one c.png d.png\n", "line 1: bad index or timestamp"),
        ("0 nan c.png d.png\n", "line 1: timestamp is not finite"),
        ("0 1.0 c.png d.png inf\n", "line 1: timestamp is not finite"),
        ("1 1.0 c.png d.png\n", "line 1: frame index 1, expected 0"),
        ("0 1.0 c.png d.png\n1 1.0 c.png d.png\n", "line 2: timestamp 1.0 is not after the previous one"),
        ("0 1.0 /etc/passwd d.png\n", "line 1: path '/etc/passwd' must be relative and inside the folder"),
        ("0 1.0 ../x.png d.png\n", "line 1: path '../x.png' must be relative"),
    ],
)
def test_parse_frames_txt_errors(text, msg):
    with pytest.raises(CaptureError, match=msg.replace("(", r"\(").replace("[", r"\[")):
        parse_frames_txt(text, "frames.txt")


def test_parse_frames_txt_accepts_comments_and_blank_lines():
    recs = parse_frames_txt("# header\n\n0 1.5 c/0.png d/0.png\n  # indented comment\n1 1.6 c/1.png d/1.png 1.59\n")
    assert [(r.index, r.timestamp, r.color, r.depth, r.depth_timestamp) for r in recs] == [
        (0, 1.5, "c/0.png", "d/0.png", None), (1, 1.6, "c/1.png", "d/1.png", 1.59)]


token = st.one_of(
    st.sampled_from(["0", "1", "2", "-1", "1.5", "nan", "inf", "1e400", "c.png", "../x", "/abs", "#", "d/0.png"]),
    st.text(alphabet="0123456789.-e/#ab", min_size=1, max_size=6),
)


@pytest.mark.slow
@settings(max_examples=400, deadline=None)
@given(st.lists(st.lists(token, max_size=7).map(" ".join), max_size=6).map("\n".join))
def test_fuzz_parse_frames_txt(text):
    try:
        recs = parse_frames_txt(text, "frames.txt")
    except DirectFusionError as e:
        assert isinstance(e, CaptureError) and "\n" not in str(e)
        return
    assert [r.index for r in recs] == list(range(len(recs)))
    ts = [r.timestamp for r in recs]
    assert all(np.isfinite(ts)) and all(a < b for a, b in zip(ts, ts[1:]))


values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-5, 10), st.floats(), st.text(max_size=10),
              st.sampled_from([CAPTURE_SCHEMA, "rig.yaml", "frames.txt", "../rig.yaml", "/etc/hosts", "color"])),
    lambda inner: st.one_of(st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=10,
)


@pytest.mark.slow
@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.dictionaries(st.sampled_from(["schema", "name", "frames", "rig", "index", "source", "metadata", "extra"]), values, max_size=8),
       st.booleans())
def test_fuzz_capture_yaml(doc, keep_valid_core):
    """A capture.yaml of any content opens as a capture or raises the project's own error."""
    rig = two_camera_rig()
    with tempfile.TemporaryDirectory() as tmp:
        path = write_capture(Path(tmp) / "cap", rig, frames(2, rig))
        if keep_valid_core:
            doc = {"schema": CAPTURE_SCHEMA, "frames": 2, **{k: v for k, v in doc.items() if k not in ("schema",)}}
        (path / "capture.yaml").write_text(yaml.safe_dump(doc), encoding="utf-8")
        try:
            cap = open_capture(path)
            assert len(cap) == 2
            cap.frame(1)
        except DirectFusionError as e:
            assert "\n" not in str(e)

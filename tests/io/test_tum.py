"""TUM RGB-D folders: association (TUM's algorithm), the real fr1/rpy folder, malformed folders."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import data_path
from directfusion.errors import CaptureError, DirectFusionError, ImageError, RigError
from directfusion.io import open_capture
from directfusion.io.images import write_color
from directfusion.io.tum import TumCapture, associate, read_tum_list
from directfusion.rig import load_rig


def tum_associate_py(first: dict, second: dict, offset=0.0, max_difference=0.02):
    """TUM's associate.py (rgbd_benchmark_tools), verbatim in behaviour."""
    first_keys = list(first)
    second_keys = list(second)
    potential = [(abs(a - (b + offset)), a, b) for a in first_keys for b in second_keys if abs(a - (b + offset)) < max_difference]
    potential.sort()
    matches = []
    for _, a, b in potential:
        if a in first_keys and b in second_keys:
            first_keys.remove(a)
            second_keys.remove(b)
            matches.append((a, b))
    matches.sort()
    return matches


def _pairs_as_times(first, second, pairs):
    return [(first[i], second[j]) for i, j in pairs]


def test_association_hand_made():
    rgb = np.array([1.000, 1.033, 1.066, 1.100, 1.500])
    depth = np.array([1.005, 1.030, 1.031, 1.090, 1.120, 1.520])
    # 1.000-1.005 (5 ms); 1.033 takes 1.031 (2 ms; 1.030 is 3 ms); 1.066: nearest left is 1.090 (24 ms, too far)
    # -> none; 1.100 takes 1.090 (10 ms, 1.120 is 20 ms: not *strictly* closer than 0.02); 1.500 - 1.520 is
    # exactly 0.02 apart: not associated (TUM uses a strict <)
    pairs = associate(rgb, depth, 0.02)
    assert _pairs_as_times(rgb, depth, pairs) == [(1.000, 1.005), (1.033, 1.031), (1.100, 1.090)]
    assert _pairs_as_times(rgb, depth, pairs) == tum_associate_py(dict.fromkeys(rgb), dict.fromkeys(depth))
    # greedy by difference, each used once: the depth frame goes to the closer RGB frame
    assert associate(np.array([0.0, 0.011]), np.array([0.01]), 0.02) == [(1, 0)]
    assert associate(np.array([]), np.array([1.0])) == []


def test_association_equals_tum_associate_py_on_random_lists():
    rng = np.random.default_rng(0)
    for _ in range(30):
        a = np.sort(rng.choice(np.arange(0, 5, 0.001), rng.integers(1, 80), replace=False))
        b = np.sort(rng.choice(np.arange(0, 5, 0.001), rng.integers(1, 80), replace=False))
        ours = _pairs_as_times(a, b, associate(a, b, 0.02))
        assert ours == tum_associate_py(dict.fromkeys(a.tolist()), dict.fromkeys(b.tolist()))


@pytest.mark.realdata
def test_fr1_rpy_folder():
    folder = data_path("tum_fr1_rpy")
    cap = open_capture(folder, rig="tum-fr1")
    assert isinstance(cap, TumCapture) and len(cap) == 200
    assert cap.metadata["association"] == "rgbd_assoc.txt"
    assert (cap.rig.color.width, cap.rig.color.height) == (640, 480) and cap.rig.depth_scale == 1 / 5000
    rows = [ln.split() for ln in (folder / "rgbd_assoc.txt").read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    np.testing.assert_array_equal(cap.timestamps(), [float(r[0]) for r in rows])
    f = cap.frame(0)
    ref_c = cv2.cvtColor(cv2.imread(str(folder / rows[0][1])), cv2.COLOR_BGR2RGB)
    ref_d = cv2.imread(str(folder / rows[0][3]), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(f.color, ref_c) and np.array_equal(f.depth, ref_d) and f.depth.dtype == np.uint16
    assert f.depth_timestamp == float(rows[0][2]) and f.timestamp == float(rows[0][0])
    valid = f.depth > 0
    assert 0.69 < valid.mean() < 0.73  # SOURCES.md: about 71 % valid, median about 1.2 m
    assert np.median(f.depth_m()[valid]) == pytest.approx(1.2, abs=0.05)
    # the rig is guessed from the file headers ("freiburg1") when not given
    assert open_capture(folder).rig.name == load_rig("tum-fr1").name


@pytest.mark.realdata
def test_fr1_rpy_lists_associate_like_the_shipped_association_file(tmp_path):
    """Without rgbd_assoc.txt the folder is associated from rgb.txt + depth.txt as associate.py does."""
    src = data_path("tum_fr1_rpy")
    for name in ("rgb.txt", "depth.txt"):
        shutil.copy(src / name, tmp_path / name)
    (tmp_path / "rgb").symlink_to(src / "rgb")
    (tmp_path / "depth").symlink_to(src / "depth")
    cap = open_capture(tmp_path, rig="tum-fr1")
    assert cap.metadata["association"].startswith("nearest timestamp")
    rgb = {float(r[0]): r[1] for r in read_tum_list(src / "rgb.txt")}
    dep = {float(r[0]): r[1] for r in read_tum_list(src / "depth.txt")}
    ref = tum_associate_py(rgb, dep)
    assert cap.timestamps().tolist() == [a for a, _ in ref]
    shipped = [(float(r[0]), float(r[2])) for r in read_tum_list(src / "rgbd_assoc.txt", columns=4)]
    assert ref == shipped  # the shipped file is associate.py's output
    assert len(cap) == 200


def make_tum(folder, n=3, size=(64, 48), header="# freiburg1 test\n", depth_size=None, depth_dtype=np.uint16):
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    w, h = size
    dw, dh = depth_size or size
    rgb_lines, depth_lines = [header], [header]
    for i in range(n):
        t = 10 + i / 30
        write_color(folder / f"rgb/{t:.6f}.png", np.full((h, w, 3), 10 * i, np.uint8))
        d = np.full((dh, dw), (1000 + i) % np.iinfo(depth_dtype).max, depth_dtype)
        cv2.imwrite(str(folder / f"depth/{t + 0.001:.6f}.png"), d)
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png\n")
        depth_lines.append(f"{t + 0.001:.6f} depth/{t + 0.001:.6f}.png\n")
    (folder / "rgb.txt").write_text("".join(rgb_lines))
    (folder / "depth.txt").write_text("".join(depth_lines))
    return folder


def small_rig():
    from directfusion.camera import Intrinsics
    from directfusion.rig import Rig

    return Rig({"rgb": Intrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)}, "rgb", "rgb", 1 / 5000, name="small")


def test_small_tum_folder_reads(tmp_path):
    cap = open_capture(make_tum(tmp_path / "t"), rig=small_rig())
    assert len(cap) == 3
    frames = list(cap)
    assert [int(f.depth[0, 0]) for f in frames] == [1000, 1001, 1002]
    assert [int(f.color[0, 0, 0]) for f in frames] == [0, 10, 20]
    np.testing.assert_allclose([f.depth_timestamp - f.timestamp for f in frames], 0.001, atol=1e-9)


def test_tum_folder_errors(tmp_path):
    rig = small_rig()
    # rgb.txt naming a missing file
    t = make_tum(tmp_path / "missing")
    (t / "rgb" / "10.033333.png").unlink()
    with pytest.raises(CaptureError, match=r"missing: file rgb/10\.033333\.png listed in the index is missing"):
        open_capture(t, rig=rig)
    # empty lists
    t = make_tum(tmp_path / "empty", n=0)
    with pytest.raises(CaptureError, match="no RGB-D frames"):
        open_capture(t, rig=rig)
    # nothing within 0.02 s
    t = make_tum(tmp_path / "far")
    (t / "depth.txt").write_text("100.0 depth/10.001000.png\n")
    with pytest.raises(CaptureError, match="no RGB-D frames"):
        open_capture(t, rig=rig)
    # no header naming the camera and no rig
    t = make_tum(tmp_path / "norig", header="# nothing\n")
    with pytest.raises(RigError, match="pass --rig tum-fr1"):
        open_capture(t)
    # a rig whose depth is not registered to colour
    with pytest.raises(RigError, match="registered"):
        open_capture(make_tum(tmp_path / "d415"), rig="d415-paper")
    # malformed lines
    t = make_tum(tmp_path / "badline")
    (t / "rgb.txt").write_text("10.0\n")
    with pytest.raises(CaptureError, match=r"rgb\.txt: line 1: expected 2 fields, got 1"):
        open_capture(t, rig=rig)
    (t / "rgb.txt").write_text("# c\nabc rgb/x.png\n")
    with pytest.raises(CaptureError, match=r"rgb\.txt: line 2: timestamp 'abc' is not a number"):
        open_capture(t, rig=rig)
    (t / "rgb.txt").write_text("nan rgb/x.png\n")
    with pytest.raises(CaptureError, match="not finite"):
        open_capture(t, rig=rig)
    (t / "rgb.txt").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(CaptureError, match=r"rgb\.txt: cannot read"):
        open_capture(t, rig=rig)
    # an associations file wins and is validated
    t = make_tum(tmp_path / "assoc")
    (t / "associations.txt").write_text("10.0 rgb/10.000000.png 10.001\n")
    with pytest.raises(CaptureError, match=r"associations\.txt: line 1: expected 4 fields, got 3"):
        open_capture(t, rig=rig)
    (t / "associations.txt").write_text("10.0 rgb/10.000000.png 10.001 depth/10.001000.png\n9.0 rgb/10.000000.png 10.001 depth/10.001000.png\n")
    with pytest.raises(CaptureError, match="RGB timestamps are not increasing"):
        open_capture(t, rig=rig)


def test_images_of_the_wrong_kind_fail_when_decoded(tmp_path):
    rig = small_rig()
    cap = open_capture(make_tum(tmp_path / "a", depth_dtype=np.uint8), rig=rig)
    with pytest.raises(ImageError, match=r"is an 8-bit image, expected 16-bit depth"):
        cap.frame(0)
    cap = open_capture(make_tum(tmp_path / "b", depth_size=(32, 24)), rig=rig)
    with pytest.raises(ImageError, match=r"depth image is 32x24, expected 64x48"):
        cap.frame(0)
    cap = open_capture(make_tum(tmp_path / "c", size=(32, 24), depth_size=(64, 48)), rig=rig)
    with pytest.raises(ImageError, match=r"colour image is 32x24, expected 64x48"):
        cap.frame(0)


@pytest.mark.slow
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.one_of(
    st.text(alphabet=" \t#,.-+e0123456789abcnaif/\x00", max_size=40),
    st.sampled_from(["1.0 rgb/a.png", "# comment", "", "1e308 x", "-inf a", "1,2,3,4", "nan nan nan nan"]),
), max_size=8), st.sampled_from([2, 4]))
def test_fuzz_read_tum_list(tmp_path, lines, columns):
    p = tmp_path / "list.txt"
    p.write_text("\n".join(lines), encoding="utf-8")
    try:
        rows = read_tum_list(p, columns=columns)
    except DirectFusionError as e:
        assert isinstance(e, CaptureError) and "\n" not in str(e)
        return
    for r in rows:
        assert len(r) >= columns
        for k in range(0, columns, 2):
            assert np.isfinite(float(r[k]))

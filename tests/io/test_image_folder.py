"""Plain colour/ + depth/ image folders (with a rig)."""

from __future__ import annotations

import numpy as np
import pytest

from directfusion.camera import Intrinsics
from directfusion.errors import CaptureError, RigError
from directfusion.io import open_capture
from directfusion.io.image_folder import ImageFolderCapture
from directfusion.io.images import write_color, write_depth
from directfusion.rig import Rig

RIG = Rig({"rgb": Intrinsics(32, 24, 30.0, 30.0, 15.5, 11.5)}, "rgb", "rgb", 0.001)


def make(folder, stems):
    (folder / "color").mkdir(parents=True)
    (folder / "depth").mkdir()
    for i, s in enumerate(stems):
        write_color(folder / "color" / f"{s}.png", np.full((24, 32, 3), i, np.uint8))
        write_depth(folder / "depth" / f"{s}.png", np.full((24, 32), 100 + i, np.uint16))
    return folder


def test_stems_in_seconds_milliseconds_or_names(tmp_path):
    cap = open_capture(make(tmp_path / "s", ["10.5", "10.25", "11.0"]), rig=RIG)
    assert isinstance(cap, ImageFolderCapture)
    assert cap.timestamps().tolist() == [10.25, 10.5, 11.0]  # sorted by time
    assert [int(f.depth[0, 0]) for f in cap] == [101, 100, 102]
    cap = open_capture(make(tmp_path / "ms", ["1600000000000", "1600000000033"]), rig=RIG)
    np.testing.assert_allclose(cap.timestamps(), [1.6e9, 1.6e9 + 0.033])
    cap = open_capture(make(tmp_path / "n", ["frame_a", "frame_b", "frame_c"]), rig=RIG)
    np.testing.assert_allclose(cap.timestamps(), [0, 1 / 30, 2 / 30])


def test_frame_number_stems_are_frames_at_fps(tmp_path):
    """``000000`` is frame 0, not second 0: an Open3D recorder's 99 frames are 3.3 s, not 98 s."""
    folder = make(tmp_path / "f", [f"{i:06d}" for i in (0, 1, 2, 4)])  # frame 3 was dropped: a gap
    cap = open_capture(folder, rig=RIG)
    np.testing.assert_allclose(cap.timestamps(), [0, 1 / 30, 2 / 30, 4 / 30])
    assert cap.describe()["timestamps_from"] == "frame numbers at 30 fps"
    cap = open_capture(folder, rig=RIG, fps=15)
    np.testing.assert_allclose(cap.timestamps(), [0, 1 / 15, 2 / 15, 4 / 15])
    # numerically, not lexicographically: 9 before 10
    cap = open_capture(make(tmp_path / "g", ["9", "10", "11"]), rig=RIG)
    assert [int(f.depth[0, 0]) for f in cap] == [100, 101, 102]


@pytest.mark.parametrize("unit, div", [("s", 1), ("ms", 10**3), ("us", 10**6), ("ns", 10**9)])
def test_epoch_stems_in_every_unit(tmp_path, unit, div):
    """A stem's magnitude tells its unit; nanoseconds keep their precision (more digits than a float)."""
    t0 = 1_700_000_000
    step = max(div // 30, 1)  # a 30 fps camera's period in the stem's unit (whole seconds: 1 s)
    stems = [str(t0 * div + k * step) for k in range(3)]
    cap = open_capture(make(tmp_path / unit, stems), rig=RIG)
    assert cap.describe()["timestamps_from"] == f"timestamps ({unit})"
    np.testing.assert_allclose(cap.timestamps() - t0, [0, step / div, 2 * step / div], atol=1e-6)


def test_ns_stems_exact(tmp_path):
    from directfusion.io.image_folder import stem_times

    stems, ts, basis = stem_times(["1700000000000000001", "1700000000033333334"])
    assert basis == "timestamps (ns)"
    assert ts[0] == 1700000000000000001 / 10**9 and ts[1] == 1700000000033333334 / 10**9


def test_stem_errors(tmp_path):
    with pytest.raises(CaptureError, match=r"mix frame numbers and timestamps.*'000001' \(frame number\)"):
        open_capture(make(tmp_path / "a", ["000001", "1700000000.5"]), rig=RIG)
    with pytest.raises(CaptureError, match=r"mix .*\(ms\).*\(s\)"):
        open_capture(make(tmp_path / "b", ["1700000000", "1700000000033"]), rig=RIG)
    with pytest.raises(CaptureError, match="too large for a timestamp"):
        open_capture(make(tmp_path / "c", ["1" + "0" * 20, "2" + "0" * 20]), rig=RIG)
    for bad in (0, -1, float("nan"), 1e9):
        with pytest.raises(CaptureError, match="--fps: must be between"):
            open_capture(make(tmp_path / f"fps{bad}", ["1", "2"]), rig=RIG, fps=bad)


def test_fps_and_depth_scale_only_for_image_folders(tmp_path):
    from directfusion.io.capture_folder import write_capture

    folder = make(tmp_path / "i", ["1", "2"])
    cap = open_capture(folder, rig=RIG, depth_scale=0.0005)
    assert cap.rig.depth_scale == 0.0005 and cap.frame(0).depth_scale == 0.0005
    with pytest.raises(CaptureError, match="--depth-scale: .*positive"):
        open_capture(folder, rig=RIG, depth_scale=-1)
    # timestamped stems: --fps has nothing to space, said in a warning
    cap = open_capture(make(tmp_path / "t", ["10.5", "11.0"]), rig=RIG, fps=10)
    assert cap.timestamps().tolist() == [10.5, 11.0]
    tum = tmp_path / "tum"
    tum.mkdir()
    (tum / "rgb.txt").write_text("1.0 rgb/1.png\n")
    (tum / "depth.txt").write_text("1.0 depth/1.png\n")
    with pytest.raises(CaptureError, match="--fps applies to image folders"):
        open_capture(tum, rig=RIG, fps=30)
    with pytest.raises(CaptureError, match="--depth-scale applies to image folders"):
        open_capture(tum, rig=RIG, depth_scale=0.001)


def test_image_folder_errors(tmp_path):
    with pytest.raises(RigError, match="an image folder carries no calibration; pass --rig"):
        open_capture(make(tmp_path / "a", ["1", "2"]))
    f = make(tmp_path / "b", ["1", "2"])
    (f / "depth" / "2.png").unlink()
    with pytest.raises(CaptureError, match=r"1 image\(s\) without a partner of the same stem, e.g. '2'"):
        open_capture(f, rig=RIG)
    f = make(tmp_path / "c", [])
    with pytest.raises(CaptureError, match="no colour/depth image pairs"):
        open_capture(f, rig=RIG)
    f = make(tmp_path / "d", ["1.0", "01.0"])
    with pytest.raises(CaptureError, match=r"duplicate timestamps in file stems \('01.0' and '1.0'|duplicate timestamps"):
        open_capture(f, rig=RIG)

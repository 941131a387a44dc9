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
    f = make(tmp_path / "d", ["1.0", "1"])
    with pytest.raises(CaptureError, match="duplicate timestamps"):
        open_capture(f, rig=RIG)

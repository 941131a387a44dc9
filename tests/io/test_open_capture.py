"""open_capture: the right reader for each kind of input, clear errors for everything else."""

from __future__ import annotations

import numpy as np
import pytest

from directfusion.errors import CaptureError, RigError
from directfusion.io import open_capture
from directfusion.io.capture_folder import CaptureWriter
from directfusion.rig import load_rig


def test_missing_empty_and_unknown(tmp_path):
    with pytest.raises(CaptureError, match=r"missing: capture not found"):
        open_capture(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CaptureError, match=r"empty: folder is empty"):
        open_capture(tmp_path / "empty")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("x")
    with pytest.raises(CaptureError, match=r"other: not a capture: expected capture.yaml \(directfusion\), rgb.txt \+ depth.txt \(TUM\)"):
        open_capture(tmp_path / "other")
    (tmp_path / "video.mp4").write_bytes(b"x")
    with pytest.raises(CaptureError, match=r"video\.mp4: unknown capture file type '\.mp4'"):
        open_capture(tmp_path / "video.mp4")
    with pytest.raises(RigError, match="unknown rig preset"):
        open_capture(tmp_path / "empty", rig="kinect")


def test_interrupted_outputs_are_not_mistaken_for_image_folders(tmp_path):
    rig = load_rig("tum-fr3")
    w = CaptureWriter(tmp_path / "out", rig)
    from directfusion.frame import Frame

    w.write_frame(Frame(0, 0.0, np.zeros((480, 640, 3), np.uint8), np.zeros((480, 640), np.uint16), rig.depth_scale))
    (tmp_path / "out" / "config.yaml").write_text("command: align\n")
    with pytest.raises(CaptureError, match="incomplete capture folder: capture.yaml is missing"):
        open_capture(tmp_path / "out", rig="tum-fr3")

"""Open3D RealSense recorder folders: ``color/*.jpg``, ``depth/*.png``, ``camera_intrinsic.json``."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import data_path
from directfusion.camera import Intrinsics
from directfusion.errors import CaptureError, RigError
from directfusion.fixtures import SyntheticCapture
from directfusion.fixtures import write_recorder_folder
from directfusion.io import open_capture
from directfusion.io.image_folder import RECORDER_INTRINSICS, RecorderFolderCapture
from directfusion.rig import Rig

SMALL = Rig({"rgb": Intrinsics(160, 120, 154.1, 153.9, 79.3, 60.2)}, "rgb", "rgb", 0.001, name="small")


@pytest.fixture(scope="module")
def recorder(tmp_path_factory):
    """A synthetic recorder folder written as Open3D's recorder writes one, and the capture it holds."""
    cap = SyntheticCapture(seed=3, rig=SMALL, frames=6)
    return write_recorder_folder(tmp_path_factory.mktemp("rec") / "o3d", cap), cap


def test_rig_times_and_frames_from_the_folder(recorder):
    folder, truth = recorder
    cap = open_capture(folder)
    assert isinstance(cap, RecorderFolderCapture) and cap.kind == "Open3D recorder folder"
    k = cap.rig.color
    assert (k.width, k.height, k.fx, k.fy, k.cx, k.cy) == (160, 120, 154.1, 153.9, 79.3, 60.2)
    assert k.distortion.model == "none"
    assert cap.rig.registered and cap.rig.depth_scale == 0.001
    np.testing.assert_allclose(cap.timestamps(), np.arange(6) / 30)
    f, t = cap.frame(2), truth.frame(2)
    np.testing.assert_array_equal(f.depth, t.depth)
    assert np.abs(f.color.astype(int) - t.color).mean() < 4  # JPEG
    assert f.depth_scale == 0.001


def test_rig_and_depth_scale_options_win(recorder):
    folder, _ = recorder
    cap = open_capture(folder, depth_scale=0.0001, fps=15)
    assert cap.rig.depth_scale == 0.0001 and cap.frame(0).depth_scale == 0.0001
    np.testing.assert_allclose(cap.timestamps(), np.arange(6) / 15)
    other = Rig({"c": Intrinsics(160, 120, 100.0, 100.0, 80.0, 60.0)}, "c", "c", 0.002)
    cap = open_capture(folder, rig=other)
    assert cap.rig.color.fx == 100.0 and cap.rig.depth_scale == 0.002


@pytest.mark.parametrize("text, message", [
    ("{", "not valid JSON"),
    ("[1, 2]", "expected a JSON object"),
    ('{"width": 160, "height": 120}', "missing intrinsic_matrix"),
    ('{"width": 0, "height": 120, "intrinsic_matrix": [1, 0, 0, 0, 1, 0, 80, 60, 1]}', "width: must be a whole number"),
    ('{"width": true, "height": 120, "intrinsic_matrix": [1, 0, 0, 0, 1, 0, 80, 60, 1]}', "width: must be a whole number"),
    ('{"width": 160, "height": 120, "intrinsic_matrix": [1, 0, 0, 0, 1, 0, 80, 60]}', "expected 9 finite numbers"),
    ('{"width": 160, "height": 120, "intrinsic_matrix": [1, 0, 0, 0, 1, 0, 80, "a", 1]}', "expected 9 finite numbers"),
    ('{"width": 160, "height": 120, "intrinsic_matrix": [154, 0, 80, 0, 154, 60, 0, 0, 1]}', "column-major"),
    ('{"width": 160, "height": 120, "intrinsic_matrix": [154, 0, 0, 2, 154, 0, 80, 60, 1]}', "skew"),
    ('{"width": 160, "height": 120, "intrinsic_matrix": [-154, 0, 0, 0, 154, 0, 80, 60, 1]}', "focal lengths must be positive"),
])
def test_malformed_intrinsics(recorder, tmp_path, text, message):
    folder, _ = recorder
    bad = tmp_path / "bad"
    (bad / "color").mkdir(parents=True)
    (bad / "depth").mkdir()
    for sub in ("color", "depth"):
        for p in (folder / sub).iterdir():
            (bad / sub / p.name).write_bytes(p.read_bytes())
    (bad / RECORDER_INTRINSICS).write_text(text)
    with pytest.raises(RigError, match=message) as e:
        open_capture(bad)
    assert RECORDER_INTRINSICS in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(RigError, match="--depth-scale"):
        (bad / RECORDER_INTRINSICS).write_text((folder / RECORDER_INTRINSICS).read_text())
        open_capture(bad, depth_scale=0.0)


def test_recorder_fixture_needs_a_registered_capture(tmp_path):
    with pytest.raises(CaptureError, match="registered"):
        write_recorder_folder(tmp_path / "x", SyntheticCapture(form="d415", frames=2))


@pytest.mark.realdata
def test_real_recorder_folder():
    """The D435 recording of Open3D's recorder: 99 frames at 30 fps (not 98 s), its own colour K."""
    cap = open_capture(data_path("realsense_d435_o3d_recorder"))
    assert len(cap) == 99
    ts = cap.timestamps()
    np.testing.assert_allclose(np.diff(ts), 1 / 30)
    k = cap.rig.color
    np.testing.assert_allclose([k.fx, k.fy, k.cx, k.cy], [615.2316284179688, 615.45654296875, 321.2477111816406,
                                                         244.24676513671875])
    f = cap.frame(0)
    assert f.color.shape == (480, 640, 3) and f.depth.shape == (480, 640)
    d = f.depth_m()
    assert 0.5 < np.median(d[d > 0]) < 4.0  # metres: 1 mm units


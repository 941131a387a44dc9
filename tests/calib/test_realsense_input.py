"""Calibration from a RealSense recording with IR and colour streams (instead of folders).

The recording is written through a librealsense software device by the io stage's
``directfusion.fixtures.realsense.RecordingWriter``; the test skips until that module exists.
"""

import numpy as np
import pytest

from directfusion.calib.realsense import extract_calibration_images
from directfusion.fixtures.boards import render_board_views

realsense_fixture = pytest.importorskip("directfusion.fixtures.realsense", reason="needs fixtures/realsense.py (io branch)")


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    v = render_board_views(n_views=6, seed=3)
    rig = v.rig
    path = tmp_path_factory.mktemp("rec") / "board.db3"
    ir = [(rig.intrinsics("left"), np.eye(4)), (rig.intrinsics("right"), rig.T("right", "left"))]
    w = realsense_fixture.RecordingWriter(path, rig.intrinsics("left"), rig.intrinsics("rgb"), rig.T("rgb", "left"),
                                          0.001, 30, "rgb8", ir)
    for k in range(6):
        for rep in range(3):  # the board held still for three frames per pose
            n = 3 * k + rep
            w.depth(n / 30, np.zeros((480, 640), np.uint16), n)
            w.infrared(1, n / 30, v.images["left"][k], n)
            w.infrared(2, n / 30, v.images["right"][k], n)
            w.color(n / 30, v.images["rgb"][k], n)
    w.close()
    return path, v


def test_extracted_views_are_the_recorded_images(recording, tmp_path):
    path, v = recording
    folders = extract_calibration_images(path, tmp_path, every=3)
    assert list(folders) == ["left", "right", "rgb"]
    import cv2

    for cam, f in folders.items():
        files = sorted(f.iterdir())
        assert [p.stem for p in files] == [f"f{3 * k:06d}" for k in range(6)]
        img = cv2.imread(str(files[2]), cv2.IMREAD_UNCHANGED)
        ref = v.images[cam][2] if cam != "rgb" else v.images[cam][2][..., ::-1]
        np.testing.assert_array_equal(img, ref)


def test_calibrate_from_a_recording(cli, recording, tmp_path):
    path, v = recording
    r = cli("calibrate", "--board", "checkerboard-17x12-12mm", "--recording", path, "--every", "3", "-o", tmp_path / "rig.yaml")
    assert r.code == 0, r.stderr
    from directfusion.rig import Rig

    rig = Rig.load(tmp_path / "rig.yaml")
    assert list(rig.cameras) == ["left", "right", "rgb"]
    assert abs(rig.T_ref_cam["right"][0, 3] - v.rig.T_ref_cam["right"][0, 3]) < 0.5e-3
    r = cli("calibrate", "--board", "checkerboard-17x12-12mm", "--recording", tmp_path / "none.db3", "-o", tmp_path / "r2.yaml")
    assert r.code == 1 and "recording not found" in r.stderr

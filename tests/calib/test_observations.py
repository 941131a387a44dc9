"""From detections to usable observations (calib/observations.py): sizes, rejections, messages."""

from pathlib import Path

import numpy as np
import pytest

from directfusion.calib.board import load_board
from directfusion.calib.detect import Detection, ImageRef
from directfusion.calib.findings import Findings
from directfusion.calib.observations import CameraObservations, check_views, usable_observations
from directfusion.errors import CalibrationError

BOARD = load_board("9x6@0.025")


def _det(cam, key, size=(640, 480), problem=None):
    ref = ImageRef(cam, key, Path(f"/nowhere/{cam}/{key}.png"))
    corners = None if problem or size is None else np.full((BOARD.n_corners, 2), 10.0 * ord(key))
    return ref, Detection(ref, size, corners, "classic" if corners is not None else None, problem)


def test_usable_observations_reject_odd_sizes_and_failed_detections():
    pairs = [_det("left", "a"), _det("left", "b"), _det("left", "c", size=(1280, 720)),
             _det("left", "d", problem="no board found"), _det("left", "e", size=None, problem="unreadable image")]
    images = {"left": [r for r, _ in pairs]}
    findings = Findings()
    obs = usable_observations(images, [d for _, d in pairs], BOARD, findings)
    assert obs["left"].size == (640, 480) and sorted(obs["left"].corners) == ["a", "b"]
    assert obs["left"].paths["a"] == Path("/nowhere/left/a.png")
    got = {r.key: (r.stage, r.reason) for r in findings.rejections}
    assert got["c"] == ("size", "image is 1280x720, the other images of camera left are 640x480")
    assert got["d"] == ("detection", "no board found") and got["e"] == ("detection", "unreadable image")


def test_a_camera_without_a_board_is_one_error_naming_the_board():
    ref, det = _det("rgb", "a", problem="no board found")
    with pytest.raises(CalibrationError, match=r"camera rgb: no usable 9x6 board in any of the 1 images"):
        usable_observations({"rgb": [ref]}, [det], BOARD, Findings())


def test_check_views_errors_below_min_and_warns_below_recommended():
    obs = {"left": CameraObservations("left", (640, 480), {str(i): np.zeros((54, 2)) for i in range(5)})}
    findings = Findings()
    check_views(obs, 3, 12, findings)
    assert findings.warnings == ["camera left: only 5 usable views (12 recommended)"]
    with pytest.raises(CalibrationError, match="only 5 usable view"):
        check_views(obs, 6, 12, Findings())


def test_a_copied_image_is_one_view():
    pairs = [_det("left", "a"), _det("left", "b"), _det("left", "c")]
    dets = [d for _, d in pairs]
    dets[2].corners = dets[0].corners + 0.2  # "c" is "a" again, within half a pixel
    findings = Findings()
    obs = usable_observations({"left": [r for r, _ in pairs]}, dets, BOARD, findings)
    assert sorted(obs["left"].corners) == ["a", "b"]
    (rej,) = findings.rejections
    assert (rej.key, rej.stage) == ("c", "duplicate") and rej.reason.startswith("the same view as a")
    with pytest.raises(CalibrationError, match=r"only 2 usable view\(s\) \(1 more image\(s\) repeat one of them"):
        check_views(obs, 3, 12, findings)

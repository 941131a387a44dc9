"""``--backend mrcal``: mrcal-calibrate-cameras on the same detections, reported beside ours."""

import numpy as np
import pytest

from directfusion.calib import CalibrateConfig, calibrate_observations
from directfusion.calib.mrcal_backend import mrcal_available
from directfusion.errors import DependencyError
from directfusion.fixtures.boards import render_board_views

needs_mrcal = pytest.mark.skipif(mrcal_available() is None, reason="Debian's mrcal tools (mrcal-calibrate-cameras) are not installed")


def _obs(seed=3):
    v = render_board_views(render=False, seed=1)
    c = v.noisy_corners(0.2, seed)
    return v, {cam: ((640, 480), {s: c[cam][i] for i, s in enumerate(v.stems)}) for cam in v.rig.cameras}


@pytest.mark.slow
@needs_mrcal
def test_mrcal_cross_check_agrees_with_us_and_the_truth():
    v, obs = _obs()
    res = calibrate_observations(obs, v.board, CalibrateConfig(backend="mrcal"))
    cc = res.cross_check
    assert cc["lensmodel"] == "LENSMODEL_OPENCV5" and set(cc["cameras"]) == {"left", "right", "rgb"}
    assert cc["rms_px"] == pytest.approx(res.rms_px, rel=0.05)  # same residual definition (per corner)
    for cam, c in cc["cameras"].items():
        t = v.rig.intrinsics(cam)
        assert abs(c["fx"] / t.fx - 1) < 2e-3 and abs(c["fy"] / t.fy - 1) < 2e-3
        assert abs(c["diff_vs_ours"]["fx"]) < 1.0 and abs(c["diff_vs_ours"]["cx"]) < 2.0
    for cam, e in cc["extrinsics"].items():
        np.testing.assert_allclose(e["translation_m"], v.rig.T_ref_cam[cam][:3, 3], atol=1e-3)
        assert e["diff_translation_mm"] < 0.5 and e["diff_rotation_deg"] < 0.1


def test_missing_mrcal_is_a_clear_error(monkeypatch):
    import directfusion.calib.mrcal_backend as mb

    monkeypatch.setattr(mb, "mrcal_available", lambda: None)
    v, obs = _obs()
    with pytest.raises(DependencyError, match="mrcal-calibrate-cameras not found"):
        calibrate_observations(obs, v.board, CalibrateConfig(backend="mrcal"))

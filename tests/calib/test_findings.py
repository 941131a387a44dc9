"""The rejections and warnings of one run (calib/findings.py)."""

import logging

from directfusion.calib.findings import Findings, Rejection


def test_findings_keep_order_and_log_warnings(caplog):
    f = Findings()
    f.reject("left", "v01", "blurred", "camera", "/x/v01.png")
    f.reject("rgb", "v02", "moved", "pair")
    with caplog.at_level(logging.WARNING, logger="directfusion.calib.findings"):
        f.warn("camera left: only 5 usable views")
    assert [r.key for r in f.rejections] == ["v01", "v02"]
    assert f.rejections[0] == Rejection("left", "v01", "blurred", "camera", "/x/v01.png")
    assert f.rejections[1].to_dict() == {"camera": "rgb", "key": "v02", "stage": "pair", "reason": "moved", "path": None}
    assert f.warnings == ["camera left: only 5 usable views"] and "only 5 usable views" in caplog.text

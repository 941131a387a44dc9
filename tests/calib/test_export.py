"""Exports read back by the tools they are for: OpenCV FileStorage, ORB-SLAM2's reader (OpenCV), mrcal."""

import json
import shutil
import subprocess

import cv2
import numpy as np
import pytest

from directfusion.calib.export import export_rig, mrcal_cameramodel
from directfusion.camera import Distortion, Intrinsics
from directfusion.fixtures.boards import synthetic_d415_rig
from directfusion.rig import Camera, Rig


@pytest.fixture()
def rig():
    r = synthetic_d415_rig()
    rgb = r.intrinsics("rgb")
    rgb = Intrinsics(rgb.width, rgb.height, rgb.fx, rgb.fy, rgb.cx, rgb.cy, Distortion("plumb_bob", (0.1, -0.2, 0.001, -0.002, 0.03)))
    cams = {n: (Camera(n, rgb) if n == "rgb" else c) for n, c in r.cameras.items()}
    return Rig(cams, r.depth_camera, r.color_camera, r.depth_scale, r.T_ref_cam, r.reference, name="test rig")


def _read(path):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    assert fs.isOpened()
    return fs


def test_opencv_filestorage(rig, tmp_path):
    (p,) = export_rig(rig, tmp_path / "rig.yaml", ["opencv"])
    assert p.name == "rig.opencv.yaml"
    fs = _read(p)
    for n in rig.cameras:
        np.testing.assert_allclose(fs.getNode(f"camera_matrix_{n}").mat(), rig.intrinsics(n).K)
        np.testing.assert_allclose(fs.getNode(f"distortion_coefficients_{n}").mat().ravel(), rig.intrinsics(n).distortion.as_array())
        assert int(fs.getNode(f"image_width_{n}").real()) == 640
    T = rig.T("right", "left")  # stereoCalibrate's (R, T): left points into the right camera
    np.testing.assert_allclose(fs.getNode("R_right").mat(), T[:3, :3], atol=1e-12)
    np.testing.assert_allclose(fs.getNode("T_right").mat().ravel(), T[:3, 3], atol=1e-12)
    np.testing.assert_allclose(fs.getNode("T").mat().ravel(), [-0.0550154, 0, 0], atol=1e-9)
    np.testing.assert_allclose(fs.getNode("M2").mat(), rig.intrinsics("right").K)


def test_orbslam2_settings(rig, tmp_path):
    paths = export_rig(rig, tmp_path / "d415.yaml", ["orbslam2"])
    assert [p.name for p in paths] == ["d415.orbslam2-stereo.yaml", "d415.orbslam2-rgbd.yaml"]
    stereo, rgbd = (_read(p) for p in paths)
    fx = stereo.getNode("Camera.fx").real()
    assert stereo.getNode("Camera.bf").real() == pytest.approx(0.0550154 * fx, rel=1e-6)
    assert stereo.getNode("Camera.k1").real() == 0.0  # rectified images
    np.testing.assert_allclose(stereo.getNode("LEFT.K").mat(), rig.intrinsics("left").K)
    assert stereo.getNode("RIGHT.P").mat().shape == (3, 4)
    assert stereo.getNode("LEFT.R").mat().shape == (3, 3)
    c = rig.intrinsics("rgb")
    assert rgbd.getNode("Camera.fx").real() == pytest.approx(c.fx)
    assert rgbd.getNode("Camera.p2").real() == pytest.approx(-0.002)
    assert rgbd.getNode("Camera.bf").real() == pytest.approx(0.0550154 * c.fx, rel=1e-6)
    assert rgbd.getNode("DepthMapFactor").real() == pytest.approx(1000.0)
    assert int(rgbd.getNode("Camera.width").real()) == 640
    mono = Rig({"rgb": c}, "rgb", "rgb", 0.001)
    (p,) = export_rig(mono, tmp_path / "mono.yaml", ["orbslam2"])
    assert p.name == "mono.orbslam2.yaml" and _read(p).getNode("Camera.bf").empty()


MRCAL_PY = shutil.which("python3", path="/usr/bin")


@pytest.mark.skipif(not MRCAL_PY or subprocess.run([MRCAL_PY or "false", "-c", "import mrcal"], capture_output=True).returncode != 0,
                    reason="Debian's python3-mrcal is not installed")
def test_mrcal_cameramodels_project_like_us(rig, tmp_path):
    paths = export_rig(rig, tmp_path / "rig.yaml", ["mrcal"])
    assert sorted(p.name for p in paths) == ["rig.left.cameramodel", "rig.rgb.cameramodel", "rig.right.cameramodel"]
    p_ref = np.array([[0.1, -0.05, 0.8], [-0.2, 0.1, 1.2], [0.0, 0.0, 2.0]])
    script = (
        "import sys, json, numpy as np, mrcal\n"
        "p_ref = np.array(json.loads(sys.argv[2]))\n"
        "m = mrcal.cameramodel(sys.argv[1])\n"
        "p_cam = mrcal.transform_point_rt(m.extrinsics_rt_fromref(), p_ref)\n"
        "print(json.dumps(mrcal.project(p_cam, *m.intrinsics()).tolist()))\n"
    )
    for p in paths:
        cam = p.name.split(".")[1]
        out = subprocess.run([MRCAL_PY, "-c", script, str(p), json.dumps(p_ref.tolist())], capture_output=True, text=True, check=True)
        uv_mrcal = np.array(json.loads(out.stdout))
        T_cam_ref = rig.T(cam, "left")
        uv_ours = rig.intrinsics(cam).project(p_ref @ T_cam_ref[:3, :3].T + T_cam_ref[:3, 3])
        np.testing.assert_allclose(uv_mrcal, uv_ours, atol=1e-6)
    assert "LENSMODEL_PINHOLE" in mrcal_cameramodel(rig, "left") and "LENSMODEL_OPENCV5" in mrcal_cameramodel(rig, "rgb")

"""Exports of a rig to other tools' calibration files.

* ``opencv``: one OpenCV FileStorage YAML (``<stem>.opencv.yaml``) with every camera's
  ``camera_matrix_<name>``, ``distortion_coefficients_<name>``, image size and, for the other
  cameras, ``R_<name>`` / ``T_<name>`` as ``cv2.stereoCalibrate`` returns them (they map points of
  the reference camera into that camera: ``T_<name>_<reference>``). For the reference and the
  first other camera it also writes ``M1 D1 M2 D2 R T`` as OpenCV's ``stereo_calib`` sample does.
* ``orbslam2``: ORB-SLAM2 settings. With two or more cameras, ``<stem>.orbslam2-stereo.yaml`` for
  the reference and its stereo partner (rectified with ``cv2.stereoRectify``; ``LEFT.*`` /
  ``RIGHT.*`` hold the rectification, ``Camera.bf`` = baseline x rectified fx); when the rig has
  a colour camera besides that pair, ``<stem>.orbslam2-rgbd.yaml`` for it (its own K and
  distortion, ``Camera.bf`` = stereo baseline x its fx, ``DepthMapFactor`` = 1 / depth_scale).
  A one-camera rig gets ``<stem>.orbslam2.yaml`` (monocular).
* ``mrcal``: one ``<stem>.<camera>.cameramodel`` per camera (``LENSMODEL_OPENCV5``, or
  ``LENSMODEL_PINHOLE`` without distortion), extrinsics ``rt_cam_ref`` relative to the reference.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import cv2
import numpy as np

from directfusion.errors import OutputError
from directfusion.geometry import inv_T, so3_log
from directfusion.io.atomic import atomic_write_text
from directfusion.rig import Rig

__all__ = ["EXPORT_FORMATS", "export_rig", "opencv_yaml", "orbslam2_settings", "mrcal_cameramodel"]

EXPORT_FORMATS = ("opencv", "orbslam2", "mrcal")


def _fs_text(write) -> str:
    fs = cv2.FileStorage("out.yaml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY | cv2.FILE_STORAGE_FORMAT_YAML)
    write(fs)
    return fs.releaseAndGetString()


def opencv_yaml(rig: Rig) -> str:
    """The OpenCV FileStorage YAML text of ``rig`` (see the module docstring)."""
    names = list(rig.cameras)
    ref = rig.reference

    def write(fs):
        fs.write("calibration_tool", "directfusion calibrate")
        fs.write("reference_camera", ref)
        fs.write("camera_names", ",".join(names))
        for n in names:
            k = rig.intrinsics(n)
            fs.write(f"image_width_{n}", k.width)
            fs.write(f"image_height_{n}", k.height)
            fs.write(f"camera_matrix_{n}", k.K)
            fs.write(f"distortion_coefficients_{n}", k.distortion.as_array().reshape(1, 5))
            if n != ref:
                T = rig.T(n, ref)
                fs.write(f"R_{n}", T[:3, :3])
                fs.write(f"T_{n}", T[:3, 3].reshape(3, 1))
        others = [n for n in names if n != ref]
        if others:
            o = others[0]
            T = rig.T(o, ref)
            fs.write("M1", rig.intrinsics(ref).K)
            fs.write("D1", rig.intrinsics(ref).distortion.as_array().reshape(1, 5))
            fs.write("M2", rig.intrinsics(o).K)
            fs.write("D2", rig.intrinsics(o).distortion.as_array().reshape(1, 5))
            fs.write("R", T[:3, :3])
            fs.write("T", T[:3, 3].reshape(3, 1))

    return _fs_text(write)


def _stereo_partner(rig: Rig) -> str | None:
    others = [n for n in rig.cameras if n != rig.reference]
    if not others:
        return None
    non_color = [n for n in others if n != rig.color_camera]
    cands = non_color or others
    return max(cands, key=lambda n: abs(rig.T_ref_cam[n][0, 3]))


class _OrbWriter:
    """Writes ORB-SLAM2's settings YAML (``%YAML:1.0``, dotted keys, ``!!opencv-matrix``).

    OpenCV's own FileStorage writer refuses dotted keys such as ``Camera.fx``, which ORB-SLAM2
    needs; its reader accepts them.
    """

    def __init__(self) -> None:
        self.lines = ["%YAML:1.0", "---"]

    def write(self, key: str, value) -> None:
        if isinstance(value, np.ndarray):
            m = np.atleast_2d(np.asarray(value, dtype=np.float64))
            data = ", ".join(repr(float(v)) for v in m.ravel())
            self.lines += [f"{key}: !!opencv-matrix", f"   rows: {m.shape[0]}", f"   cols: {m.shape[1]}", "   dt: d",
                           f"   data: [ {data} ]"]
        elif isinstance(value, str):
            self.lines.append(f'{key}: "{value}"')
        elif isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            self.lines.append(f"{key}: {int(value)}")
        else:
            self.lines.append(f"{key}: {float(value)!r}")

    def text(self) -> str:
        return "\n".join(self.lines) + "\n"


def _orb_text(write) -> str:
    w = _OrbWriter()
    write(w)
    return w.text()


#: ORB-SLAM2's own defaults for the extractor and viewer (its example settings files), written
#: after the camera so that a settings file runs as it is
_ORB_DEFAULTS = {
    "ORBextractor.nFeatures": 1000, "ORBextractor.scaleFactor": 1.2, "ORBextractor.nLevels": 8,
    "ORBextractor.iniThFAST": 20, "ORBextractor.minThFAST": 7,
    "Viewer.KeyFrameSize": 0.05, "Viewer.KeyFrameLineWidth": 1, "Viewer.GraphLineWidth": 0.9,
    "Viewer.PointSize": 2, "Viewer.CameraSize": 0.08, "Viewer.CameraLineWidth": 3,
    "Viewer.ViewpointX": 0, "Viewer.ViewpointY": -0.7, "Viewer.ViewpointZ": -1.8, "Viewer.ViewpointF": 500,
}


def _orb_common(fs, fps: float) -> None:
    fs.write("Camera.fps", float(fps))
    fs.write("Camera.RGB", 1)
    for key, value in _ORB_DEFAULTS.items():
        fs.write(key, value)


def _orb_camera(fs, K: np.ndarray, dist: np.ndarray, width: int, height: int) -> None:
    fs.write("Camera.fx", float(K[0, 0]))
    fs.write("Camera.fy", float(K[1, 1]))
    fs.write("Camera.cx", float(K[0, 2]))
    fs.write("Camera.cy", float(K[1, 2]))
    for name, v in zip(("k1", "k2", "p1", "p2", "k3"), dist):
        fs.write(f"Camera.{name}", float(v))
    fs.write("Camera.width", int(width))
    fs.write("Camera.height", int(height))


def orbslam2_settings(rig: Rig, fps: float = 30.0) -> dict[str, str]:
    """ORB-SLAM2 settings texts by file suffix (``orbslam2-stereo``, ``orbslam2-rgbd`` or ``orbslam2``)."""
    out: dict[str, str] = {}
    partner = _stereo_partner(rig)
    ref = rig.reference
    if partner is None:
        k = rig.intrinsics(ref)

        def mono(fs):
            fs.write("Settings.source", "directfusion calibrate (monocular)")
            _orb_camera(fs, k.K, k.distortion.as_array(), k.width, k.height)
            _orb_common(fs, fps)

        out["orbslam2"] = _orb_text(mono)
        return out
    kl, kr = rig.intrinsics(ref), rig.intrinsics(partner)
    T = rig.T(partner, ref)  # maps reference points into the partner camera (stereoCalibrate's R, T)
    size = (kl.width, kl.height)
    R1, R2, P1, P2, _Q, _r1, _r2 = cv2.stereoRectify(kl.K, kl.distortion.as_array(), kr.K, kr.distortion.as_array(), size,
                                                     T[:3, :3], T[:3, 3].reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    baseline = float(np.linalg.norm(T[:3, 3]))
    bf = float(-P2[0, 3]) if abs(P2[0, 3]) > 0 else baseline * float(P1[0, 0])

    def stereo(fs):
        fs.write("Settings.source", f"directfusion calibrate (stereo {ref}/{partner}, rectified)")
        _orb_camera(fs, P1[:3, :3], np.zeros(5), kl.width, kl.height)
        fs.write("Camera.bf", bf)
        fs.write("ThDepth", 35)
        for side, k, R, P in (("LEFT", kl, R1, P1), ("RIGHT", kr, R2, P2)):
            fs.write(f"{side}.height", k.height)
            fs.write(f"{side}.width", k.width)
            fs.write(f"{side}.D", k.distortion.as_array().reshape(1, 5))
            fs.write(f"{side}.K", k.K)
            fs.write(f"{side}.R", R)
            fs.write(f"{side}.P", P)
        _orb_common(fs, fps)

    out["orbslam2-stereo"] = _orb_text(stereo)
    color = rig.color_camera
    if color not in (ref, partner):
        kc = rig.intrinsics(color)

        def rgbd(fs):
            fs.write("Settings.source", f"directfusion calibrate (RGB-D: {color}, depth registered to it by align)")
            _orb_camera(fs, kc.K, kc.distortion.as_array(), kc.width, kc.height)
            fs.write("Camera.bf", baseline * kc.fx)
            fs.write("ThDepth", 40.0)
            fs.write("DepthMapFactor", 1.0 / rig.depth_scale)
            _orb_common(fs, fps)

        out["orbslam2-rgbd"] = _orb_text(rgbd)
    return out


def _num(v: float) -> str:
    return repr(float(v))


def mrcal_cameramodel(rig: Rig, camera: str) -> str:
    """mrcal ``.cameramodel`` text of one camera (extrinsics ``rt_cam_ref``, reference = the rig's)."""
    k = rig.intrinsics(camera)
    if k.distortion.is_identity:
        lens, intr = "LENSMODEL_PINHOLE", [k.fx, k.fy, k.cx, k.cy]
    else:
        if k.distortion.model not in ("plumb_bob", "brown_conrady"):
            raise OutputError(f"camera {camera}: distortion model {k.distortion.model!r} has no mrcal equivalent")
        lens, intr = "LENSMODEL_OPENCV5", [k.fx, k.fy, k.cx, k.cy, *k.distortion.coeffs]
    T_cam_ref = inv_T(rig.T_ref_cam[camera])
    rt = list(so3_log(T_cam_ref[:3, :3])) + list(T_cam_ref[:3, 3])
    return (
        f"# directfusion calibrate: camera {camera!r} of rig {rig.name!r}; extrinsics are rt_cam_ref with "
        f"reference = camera {rig.reference!r}\n"
        "{\n"
        f"    'lensmodel':  '{lens}',\n"
        f"    'intrinsics': [ {', '.join(_num(v) for v in intr)}, ],\n"
        f"    'extrinsics': [ {', '.join(_num(v) for v in rt)}, ],\n"
        f"    'imagersize': [ {k.width}, {k.height} ],\n"
        "}\n"
    )


def export_rig(rig: Rig, rig_path: str | Path, formats: Iterable[str]) -> list[Path]:
    """Write the requested exports next to ``rig_path``; returns the files written."""
    rig_path = Path(rig_path)
    stem = rig_path.with_suffix("")
    written: list[Path] = []
    for fmt in formats:
        if fmt not in EXPORT_FORMATS:
            raise OutputError(f"unknown export format {fmt!r}; choose from {', '.join(EXPORT_FORMATS)}")
        if fmt == "opencv":
            p = Path(f"{stem}.opencv.yaml")
            atomic_write_text(p, opencv_yaml(rig))
            written.append(p)
        elif fmt == "orbslam2":
            for suffix, text in orbslam2_settings(rig).items():
                p = Path(f"{stem}.{suffix}.yaml")
                atomic_write_text(p, text)
                written.append(p)
        else:
            for cam in rig.cameras:
                p = Path(f"{stem}.{cam}.cameramodel")
                atomic_write_text(p, mrcal_cameramodel(rig, cam))
                written.append(p)
    return written

"""``exact`` equals librealsense's ``rs.align`` bit for bit (criterion 1)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from directfusion.align import DepthRegistrar, RsExtrinsics
from directfusion.align.exact import uses_both_corners
from directfusion.camera import Distortion, Intrinsics
from directfusion.geometry import inv_T, make_T
from directfusion.rig import Rig
from tests.conftest import data_path

from .rs_reference import SoftwareAlign

D435 = ("realsense_d435_bag", "derived")


def _intr(d: dict) -> Intrinsics:
    model = d["model"].split(".")[-1]
    return Intrinsics(d["width"], d["height"], d["fx"], d["fy"], d["ppx"], d["ppy"], Distortion(model, tuple(d["coeffs"])))


def _device_rig(depth: Intrinsics, color: Intrinsics, R_colmajor, t, scale: float) -> Rig:
    """The rig a RealSense reader builds: reference = depth, T_depth_color = inverse of depth->colour."""
    T_color_depth = make_T(np.asarray(R_colmajor, dtype=np.float64).reshape(3, 3).T, t)
    return Rig({"depth": depth, "color": color}, "depth", "color", scale, {"color": inv_T(T_color_depth)},
               reference="depth", name="device")


@pytest.fixture(scope="module")
def d435():
    folder = data_path(*D435)
    cal = json.loads((folder / "calibration.json").read_text())
    depth = cv2.imread(str(folder / "depth.png"), cv2.IMREAD_UNCHANGED)
    ref = cv2.imread(str(folder / "depth_aligned_to_color.png"), cv2.IMREAD_UNCHANGED)
    return cal, depth, ref


@pytest.mark.realdata
def test_exact_equals_rs_align_on_the_real_d435_recording(d435):
    cal, depth, ref = d435
    e = cal["depth_to_color"]
    rig = _device_rig(_intr(cal["depth_intrinsics"]), _intr(cal["color_intrinsics"]), e["rotation_col_major"],
                      e["translation_m"], cal["depth_scale_m_per_unit"])
    out = DepthRegistrar(rig, method="exact")(depth)
    assert out.dtype == np.uint16 and out.shape == ref.shape
    assert np.count_nonzero(ref) > 0.8 * ref.size
    assert np.array_equal(out, ref), f"{np.count_nonzero(out != ref)} pixels differ"
    dev = RsExtrinsics(tuple(e["rotation_col_major"]), tuple(e["translation_m"]))
    assert np.array_equal(DepthRegistrar(rig, method="exact", device_extrinsics=dev)(depth), ref)


@pytest.mark.realdata
def test_software_device_reproduces_the_stored_reference(d435):
    """The reference helper itself: rs.align on pushed frames gives the stored rs.align output."""
    cal, depth, ref = d435
    e = cal["depth_to_color"]
    sw = SoftwareAlign(_intr(cal["depth_intrinsics"]), _intr(cal["color_intrinsics"]), e["rotation_col_major"],
                       e["translation_m"], cal["depth_scale_m_per_unit"])
    try:
        assert np.array_equal(sw.aligned(depth), ref)
    finally:
        sw.close()


def _scene_depth(intr: Intrinsics, seed: int) -> np.ndarray:
    """Walls, a slanted floor, two boxes in front (occlusions), holes; uint16 mm."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0 : intr.height, 0 : intr.width].astype(np.float64)
    d = 2500 + 600 * np.sin(u / intr.width * 3.1) + 400 * (v / intr.height)
    for _ in range(2):
        x0, y0 = rng.integers(0, intr.width * 3 // 4), rng.integers(0, intr.height * 3 // 4)
        w, h = rng.integers(intr.width // 10, intr.width // 4), rng.integers(intr.height // 10, intr.height // 3)
        d[y0 : y0 + h, x0 : x0 + w] = rng.uniform(450, 1200)
    d = d + rng.normal(0, 3, d.shape)
    d[rng.random(d.shape) < 0.03] = 0
    d[: intr.height // 12, : intr.width // 9] = 0
    return np.clip(d, 0, 65535).astype(np.uint16)


def _R(rx, ry, rz) -> np.ndarray:
    return Rotation.from_euler("xyz", [rx, ry, rz], degrees=True).as_matrix()


I = Intrinsics
CASES = {
    # name: depth intrinsics, colour intrinsics, rotation (deg), translation (m), depth units
    "d435-rotated": (I(640, 480, 390.4, 390.4, 331.4, 242.2), I(640, 480, 613.2, 613.4, 319.9, 239.2),
                     (2.0, -5.0, 3.0), (0.015, 0.001, -0.002), 0.001),
    "d415-paper-like": (I(640, 480, 594.123, 594.123, 328.46, 221.199), I(640, 480, 616.409, 615.933, 309.112, 235.685),
                        (0.12, -0.31, 0.14), (0.014668, 0.0000698, -0.000152), 0.001),
    "848x480-to-1280x720": (I(848, 480, 421.0, 421.0, 424.5, 239.0), I(1280, 720, 910.0, 909.0, 640.5, 360.2),
                            (-1.0, 4.0, -2.0), (-0.059, 0.0002, 0.0011), 0.0001),
    "denser-depth-1280x720-to-640x480": (I(1280, 720, 640.0, 640.0, 640.5, 360.2), I(640, 480, 380.0, 380.0, 320.0, 240.0),
                                         (3.0, 1.0, -10.0), (0.05, -0.01, 0.0), 0.001),
    "special-640x480-to-640x360": (I(640, 480, 600.0, 600.0, 320.0, 240.0), I(640, 360, 300.0, 300.0, 320.0, 180.0),
                                   (1.0, 1.0, 1.0), (0.02, 0.0, 0.0), 0.001),
    "colour-modified-brown-conrady": (
        I(640, 480, 390.4, 390.4, 331.4, 242.2),
        I(640, 480, 613.2, 613.4, 319.9, 239.2, Distortion("modified_brown_conrady", (0.12, -0.25, 0.003, -0.002, 0.09))),
        (2.0, -5.0, 3.0), (0.015, 0.001, -0.002), 0.001),
    "colour-brown-conrady-ignored": (
        I(640, 480, 390.4, 390.4, 331.4, 242.2),
        I(640, 480, 613.2, 613.4, 319.9, 239.2, Distortion("brown_conrady", (0.12, -0.25, 0.003, -0.002, 0.09))),
        (2.0, -5.0, 3.0), (0.015, 0.001, -0.002), 0.001),
    "depth-inverse-brown-conrady": (
        I(640, 480, 390.4, 390.4, 331.4, 242.2, Distortion("inverse_brown_conrady", (-0.05, 0.02, 0.001, -0.002, 0.01))),
        I(640, 480, 613.2, 613.4, 319.9, 239.2), (0.5, 0.5, 0.5), (0.015, 0.0, 0.0), 0.00025),
}


@pytest.mark.parametrize("name", list(CASES))
def test_exact_equals_rs_align_on_software_device_frames(name):
    di, ci, angles, t, units = CASES[name]
    sw = SoftwareAlign(di, ci, _R(*angles).T.reshape(-1), t, units)
    try:
        R_cm, t_held = sw.extrinsics_as_held()
        for seed in (0, 1):
            depth = _scene_depth(di, seed)
            if units < 0.001:
                depth = np.clip(depth.astype(np.int64) * int(round(0.001 / units)), 0, 65535).astype(np.uint16)
            ref = sw.aligned(depth)
            assert np.count_nonzero(ref) > 0.3 * ref.size
            # the device's own float32 extrinsic: bit-identical on 100% of pixels
            reg = DepthRegistrar(_device_rig(di, ci, R_cm, t_held, units), method="exact",
                                 device_extrinsics=RsExtrinsics(tuple(R_cm), tuple(t_held)))
            out = reg(depth)
            assert np.array_equal(out, ref), f"{name}: {np.count_nonzero(out != ref)} of {ref.size} pixels differ"
            # the rig alone (float64 extrinsic rebuilt from the rig file values)
            rig_only = DepthRegistrar(_device_rig(di, ci, R_cm, t_held, units), method="exact")(depth)
            assert np.count_nonzero(rig_only != ref) <= 2
    finally:
        sw.close()


def test_corner_branch_follows_pixels_per_degree():
    d435_depth, d435_color = CASES["d435-rotated"][:2]
    assert uses_both_corners(d435_depth, d435_color)
    dense = CASES["denser-depth-1280x720-to-640x480"]
    assert not uses_both_corners(dense[0], dense[1])
    special = CASES["special-640x480-to-640x360"]
    assert uses_both_corners(special[0], special[1])

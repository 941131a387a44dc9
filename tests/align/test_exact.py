"""``exact`` equals librealsense's ``rs.align`` bit for bit (criterion 1), and its fast path equals
librealsense's operation order everywhere."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from directfusion.align import DepthRegistrar, ExactAligner, RsExtrinsics
from directfusion.align.exact import rs_corners, uses_both_corners
from directfusion.camera import Distortion, Intrinsics
from directfusion.fixtures.realsense import RsAligner
from directfusion.geometry import inv_T, make_T
from directfusion.rig import Rig
from tests.conftest import data_path

D435 = ("realsense_d435_bag", "derived")


def _intr(d: dict) -> Intrinsics:
    model = d["model"].split(".")[-1]
    return Intrinsics(d["width"], d["height"], d["fx"], d["fy"], d["ppx"], d["ppy"], Distortion(model, tuple(d["coeffs"])))


def _f32(T: np.ndarray) -> np.ndarray:
    """A transform as librealsense holds it (float32 values)."""
    return np.asarray(T, np.float32).astype(np.float64)


def _device_rig(depth: Intrinsics, color: Intrinsics, T_color_depth: np.ndarray, scale: float) -> Rig:
    """The rig the RealSense reader builds: colour reference, ``T_color_depth`` kept as given."""
    return Rig({"depth": depth, "color": color}, "depth", "color", scale, {"depth": T_color_depth},
               reference="color", name="device")


def _depth_referenced_rig(depth: Intrinsics, color: Intrinsics, T_color_depth: np.ndarray, scale: float) -> Rig:
    return Rig({"depth": depth, "color": color}, "depth", "color", scale, {"color": inv_T(T_color_depth)},
               reference="depth", name="depth-referenced")


@pytest.fixture(scope="module")
def d435():
    folder = data_path(*D435)
    cal = json.loads((folder / "calibration.json").read_text())
    depth = cv2.imread(str(folder / "depth.png"), cv2.IMREAD_UNCHANGED)
    ref = cv2.imread(str(folder / "depth_aligned_to_color.png"), cv2.IMREAD_UNCHANGED)
    e = cal["depth_to_color"]
    T = make_T(np.asarray(e["rotation_col_major"], np.float64).reshape(3, 3).T, e["translation_m"])
    return _intr(cal["depth_intrinsics"]), _intr(cal["color_intrinsics"]), T, cal["depth_scale_m_per_unit"], depth, ref


@pytest.mark.realdata
def test_exact_equals_rs_align_on_the_real_d435_recording(d435):
    di, ci, T, scale, depth, ref = d435
    rig = _device_rig(di, ci, T, scale)
    assert np.array_equal(rig.T_color_depth, T)  # the rig keeps librealsense's values
    for threads in (1, 2):
        reg = DepthRegistrar(rig, method="exact", threads=threads)
        out = reg(depth)
        assert out.dtype == np.uint16 and out.shape == ref.shape
        assert np.count_nonzero(ref) > 0.8 * ref.size
        assert np.array_equal(out, ref), f"{np.count_nonzero(out != ref)} pixels differ"
    aligner = reg._impl
    assert aligner.last_stats["exact_order"] > 0  # the guard band recomputed some pixels
    assert aligner.last_stats["pixels"] < 0.6 * depth.size  # only what can reach the colour image
    assert np.array_equal(aligner.reference(depth), ref)


@pytest.mark.realdata
def test_rs_aligner_reproduces_the_stored_reference(d435):
    """The reference itself: rs.align on frames pushed through a software device gives the
    rs.align output stored with the recording."""
    di, ci, T, scale, depth, ref = d435
    with RsAligner(di, ci, T, scale) as aligner:
        assert np.array_equal(aligner.align(depth), ref)


def _scene_depth(intr: Intrinsics, seed: int, holes: float = 0.03) -> np.ndarray:
    """Walls, a slanted floor, two boxes in front (occlusions), holes; uint16 mm."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0 : intr.height, 0 : intr.width].astype(np.float64)
    d = 2500 + 600 * np.sin(u / intr.width * 3.1) + 400 * (v / intr.height)
    for _ in range(2):
        x0, y0 = rng.integers(0, intr.width * 3 // 4), rng.integers(0, intr.height * 3 // 4)
        w, h = rng.integers(intr.width // 10, intr.width // 4), rng.integers(intr.height // 10, intr.height // 3)
        d[y0 : y0 + h, x0 : x0 + w] = rng.uniform(450, 1200)
    d = d + rng.normal(0, 3, d.shape)
    d[rng.random(d.shape) < holes] = 0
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


def _case_T(angles, t) -> np.ndarray:
    return _f32(make_T(_R(*angles), t))


@pytest.mark.parametrize("name", list(CASES))
def test_exact_equals_rs_align_on_software_device_frames(name):
    di, ci, angles, t, units = CASES[name]
    T = _case_T(angles, t)
    rig = _device_rig(di, ci, T, units)
    reg = DepthRegistrar(rig, method="exact")
    with RsAligner(di, ci, T, units) as aligner:
        for seed in (0, 1):
            depth = _scene_depth(di, seed)
            if units < 0.001:
                depth = np.clip(depth.astype(np.int64) * int(round(0.001 / units)), 0, 65535).astype(np.uint16)
            ref = aligner.align(depth)
            assert np.count_nonzero(ref) > 0.3 * ref.size
            out = reg(depth)
            assert np.array_equal(out, ref), f"{name}: {np.count_nonzero(out != ref)} of {ref.size} pixels differ"
            # a depth-referenced rig inverts the extrinsic (float64), which can move a float32 value
            # by an ulp: then a pixel or two may differ
            other = DepthRegistrar(_depth_referenced_rig(di, ci, T, units), method="exact")(depth)
            assert np.count_nonzero(other != ref) <= 2


def _random_case(rng: np.random.Generator):
    """A random but plausible RGB-D rig: resolutions, focal lengths, rotations up to 6 degrees."""
    dw, dh = [(640, 480), (848, 480), (424, 240), (1280, 720)][rng.integers(4)]
    cw, ch = [(640, 480), (1280, 720), (640, 360), (960, 540)][rng.integers(4)]
    fd = dw * rng.uniform(0.55, 1.0)
    fc = cw * rng.uniform(0.6, 1.1)
    di = Intrinsics(dw, dh, fd, fd * rng.uniform(0.995, 1.005), dw / 2 + rng.uniform(-15, 15), dh / 2 + rng.uniform(-15, 15))
    dist = Distortion("inverse_brown_conrady", tuple(rng.uniform(-0.05, 0.05, 5) * [1, 0.5, 0.05, 0.05, 0.2])) \
        if rng.random() < 0.3 else Distortion("none")
    di = Intrinsics(di.width, di.height, di.fx, di.fy, di.cx, di.cy, dist)
    ci = Intrinsics(cw, ch, fc, fc * rng.uniform(0.995, 1.005), cw / 2 + rng.uniform(-15, 15), ch / 2 + rng.uniform(-15, 15))
    T = _f32(make_T(_R(*rng.uniform(-6, 6, 3)), rng.uniform(-0.06, 0.06, 3) * [1, 0.2, 0.2]))
    units = [0.001, 0.0001, 0.00025][rng.integers(3)]
    return di, ci, T, units


@pytest.mark.parametrize("seed", range(8))
def test_the_fast_path_equals_librealsense_operation_order(seed):
    """Random rigs and depths, including near-zero and huge depths: the guard band keeps the fast
    path identical to the operation-for-operation reference on every pixel."""
    rng = np.random.default_rng(100 + seed)
    di, ci, T, units = _random_case(rng)
    fast = ExactAligner(di, ci, RsExtrinsics.from_T(T), units, threads=1 + seed % 2)
    depth = _scene_depth(di, seed, holes=0.1)
    scale = 0.001 / units
    depth = np.clip(depth * scale, 0, 65535).astype(np.uint16)
    depth[rng.random(depth.shape) < 0.01] = rng.integers(1, 40, 1)[0]  # a few absurdly near points
    depth[rng.random(depth.shape) < 0.01] = 65535
    ref = fast.reference(depth)
    out = fast(depth)
    assert np.array_equal(out, ref), f"{np.count_nonzero(out != ref)} pixels differ"


def test_fast_coordinates_are_within_the_bound_of_librealsense_ones():
    """The fixed-point coordinates (before flagging) differ from librealsense's float32 values by
    less than the analytic bound, and the bound is not absurdly loose."""
    di, ci, angles, t, units = CASES["d435-rotated"]
    T = _case_T(angles, t)
    ea = ExactAligner(di, ci, RsExtrinsics.from_T(T), units, threads=1)
    depth = _scene_depth(di, 3, holes=0.0)
    plan = ea.plan(int(depth[depth > 0].min()))
    assert plan.fast and plan.classes_ok and 0 < plan.bound_px < 2e-3
    dom = plan.domain
    z = dom.take(depth).astype(np.float64)
    valid = z > 0
    S = 2.0 ** plan.bits
    E, Qu, Pu, Qv, Pv = (a.astype(np.float64) for a in plan.tables)
    n = dom.n
    worst = 0.0
    gi = dom.global_index(np.arange(n))
    junk = (np.arange(n) % dom.stride) >= dom.cols
    for c, sh in enumerate((0, dom.stride + 1)):
        den = (z + E[:n]).astype(np.float32)
        for Q, P, axis, ppc in ((Qu, Pu, 0, ci.width // 2), (Qv, Pv, 1, ci.height // 2)):
            F = (np.float32(1) * Q[sh : sh + n].astype(np.float32) / den + P[sh : sh + n].astype(np.float32)).astype(np.float64)
            fast_p = (F - 1.5 * 2 ** 23 - plan.m) / S + ppc
            # librealsense's float32 value of u' + 0.5 (before truncation)
            mx, my = ea._maps[c]
            dd = depth.reshape(-1)[gi].astype(np.float32) * np.float32(units)
            r, tt = RsExtrinsics.from_T(T).as_float32()
            px, py = dd * mx[gi], dd * my[gi]
            X = (py * r[3] + (dd * r[6] + tt[0])) + px * r[0]
            Y = (py * r[4] + (dd * r[7] + tt[1])) + px * r[1]
            Z = (py * r[5] + (dd * r[8] + tt[2])) + px * r[2]
            f, pp = (np.float32(ci.fx), np.float32(ci.cx)) if axis == 0 else (np.float32(ci.fy), np.float32(ci.cy))
            exact = ((((X if axis == 0 else Y) / Z) * f + pp) + np.float32(0.5)).astype(np.float64)
            inside = valid & ~junk & (exact > -4) & (exact < (ci.width if axis == 0 else ci.height) + 4)
            worst = max(worst, float(np.max(np.abs(fast_p - exact)[inside])))
    assert worst < plan.bound_px, (worst, plan.bound_px)
    assert worst > plan.bound_px / 6  # the bound is honest but not wildly pessimistic


def test_corner_branch_follows_pixels_per_degree():
    d435_depth, d435_color = CASES["d435-rotated"][:2]
    assert uses_both_corners(d435_depth, d435_color)
    dense = CASES["denser-depth-1280x720-to-640x480"]
    assert not uses_both_corners(dense[0], dense[1])
    special = CASES["special-640x480-to-640x360"]
    assert uses_both_corners(special[0], special[1])


def test_rs_corners_truncates_toward_zero_like_cvttps2dq():
    """The operation-order reference on hand-picked corners: truncation toward zero."""
    ci = Intrinsics(4, 1, 1.0, 1.0, 0.0, 0.0)
    ext = RsExtrinsics((1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0), (-1.7, 0.0, 0.0))
    z = np.array([1000, 1000, 1000, 1000], np.uint16)
    mx = np.array([0.0, 0.5, 1.0, 3.0], np.float32)
    my = np.zeros(4, np.float32)
    (x, y), = rs_corners(z, [(mx, my)], ext, 0.001, ci)
    # u' + 0.5 = x - 1.7 / 1 + 0.5 = x - 1.2 -> -1.2, -0.7, -0.2, 1.8
    assert x.tolist() == [-1, 0, 0, 1] and y.tolist() == [0, 0, 0, 0]

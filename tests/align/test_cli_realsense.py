"""``directfusion align REC --method exact`` without ``--rig`` is bit-identical to ``rs.align`` on
RealSense recordings: the capture's factory rig keeps librealsense's float32 extrinsic."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from directfusion.camera import Distortion, Intrinsics
from directfusion.fixtures.realsense import rs_align_capture, write_recording
from directfusion.geometry import make_T
from directfusion.io import open_capture
from directfusion.io.images import read_depth
from tests.conftest import data_path

I = Intrinsics
RECORDINGS = {
    # name: depth, colour, rotation (deg), translation (m), depth units
    "d435-like-distorted": (
        I(640, 480, 390.4, 390.4, 331.4, 242.2, Distortion("inverse_brown_conrady", (-0.04, 0.02, 0.001, -0.001, 0.0))),
        I(640, 480, 613.2, 613.4, 319.9, 239.2, Distortion("modified_brown_conrady", (0.1, -0.2, 0.002, -0.001, 0.05))),
        (1.5, -3.0, 2.0), (0.015, 0.0006, -0.0007), 0.001),
    "848x480-to-1280x720": (
        I(848, 480, 421.0, 421.0, 424.5, 239.0),
        I(1280, 720, 910.0, 909.0, 640.5, 360.2, Distortion("brown_conrady", (0.1, -0.2, 0.0, 0.0, 0.0))),
        (-0.7, 2.0, -1.0), (-0.059, 0.0002, 0.0011), 0.0001),
}


def _frames(depth: Intrinsics, color: Intrinsics, units: float, n: int, seed: int):
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0 : depth.height, 0 : depth.width].astype(np.float64)
    for i in range(n):
        z = 1.6 + 0.5 * np.sin(u / depth.width * 4 + i) + 0.3 * v / depth.height
        z[depth.height // 3 : depth.height // 2, depth.width // 3 : depth.width // 2] = 0.7 + 0.05 * i
        d = np.round(z / units + rng.normal(0, 2, z.shape)).clip(0, 65535).astype(np.uint16)
        d[rng.random(d.shape) < 0.05] = 0
        rgb = rng.integers(0, 256, color.shape + (3,), dtype=np.uint8)
        yield (i / 30.0, rgb, d)


@pytest.mark.parametrize("name", list(RECORDINGS))
def test_exact_through_the_cli_equals_rs_align_on_recordings(name, tmp_path, cli):
    di, ci, angles, t, units = RECORDINGS[name]
    T = make_T(Rotation.from_euler("xyz", angles, degrees=True).as_matrix(), t)
    rec = write_recording(tmp_path / f"{name}.db3", list(_frames(di, ci, units, 3, seed=len(name))), di, ci, T, units)
    out = tmp_path / "out"
    workers = "2" if name.startswith("848") else "1"
    r = cli("align", rec, "-o", out, "--method", "exact", "--workers", workers)
    assert r.code == 0, r.stderr
    with open_capture(rec) as cap:
        refs = [d for _, d in rs_align_capture(cap)]
    aligned = open_capture(out)
    assert len(aligned) == len(refs) == 3
    for k, ref in enumerate(refs):
        got = read_depth(out / aligned.records[k].depth)
        assert np.count_nonzero(ref) > 0.3 * ref.size
        assert np.array_equal(got, ref), f"frame {k}: {np.count_nonzero(got != ref)} pixels differ"


@pytest.mark.realdata
def test_exact_through_the_cli_on_the_real_d435_bag(tmp_path, cli):
    bag = data_path("realsense_d435_bag", "unit-tests", "resources", "single_depth_color_640x480.bag")
    out = tmp_path / "out"
    r = cli("align", bag, "-o", out, "--method", "exact")
    assert r.code == 0, r.stderr
    with open_capture(bag) as cap:
        refs = [d for _, d in rs_align_capture(cap)]
    aligned = open_capture(out)
    assert len(aligned) == len(refs) == 1
    got = read_depth(out / aligned.records[0].depth)
    assert np.count_nonzero(ref := refs[0]) > 0.5 * ref.size
    assert np.array_equal(got, ref)

"""RealSense recordings: the real D435 bag, recordings written through rs.software_device, rs.align.

The reference values come from librealsense itself (playback profiles, rs.align through a
pipeline) and from the DERIVED files of ../shared/data/realsense_d435_bag (SOURCES.md).
"""

from __future__ import annotations

import gc
import json
import tracemalloc

import cv2
import numpy as np
import pytest
import pyrealsense2 as rs
from scipy.spatial.transform import Rotation

from conftest import data_path
from directfusion.camera import Distortion, Intrinsics
from directfusion.errors import CaptureError, OutputError, RigError
from directfusion.fixtures.realsense import (
    RecordingWriter,
    RsAligner,
    rgb_to_yuyv,
    rs_align_capture,
    rs_align_recording,
    write_recording,
    write_rig_recording,
)
from directfusion.frame import Frame
from directfusion.geometry import inv_T, make_T
from directfusion.io import open_capture
from directfusion.io.atomic import atomic_write_text
from directfusion.io.realsense import RealSenseCapture
from directfusion.rig import Rig, load_rig

BAG = ("realsense_d435_bag", "unit-tests", "resources", "single_depth_color_640x480.bag")
DERIVED = ("realsense_d435_bag", "derived")


def f32(a) -> np.ndarray:
    return np.asarray(a, dtype=np.float64).astype(np.float32)


def rs_T(e) -> np.ndarray:
    return make_T(np.array(e.rotation).reshape(3, 3).T, e.translation)


def smooth_depth(h: int, w: int, seed: int, holes: float = 0.05) -> np.ndarray:
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:h, 0:w]
    d = 900 + 300 * np.sin(u / (w / 16) + seed) + 200 * np.cos(v / (h / 16))
    d = d.astype(np.uint16)
    d[rng.random(d.shape) < holes] = 0
    return d


def make_frames(n: int, color_size=(640, 480), depth_size=(640, 480), seed=0, t0=100.0, fps=30.0, dt_depth=-0.004):
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n):
        ts = t0 + i / fps
        color = rng.integers(0, 256, (color_size[1], color_size[0], 3), dtype=np.uint8)
        depth = smooth_depth(depth_size[1], depth_size[0], seed + i)
        frames.append(Frame(i, ts, color, depth, 0.001, ts + dt_depth))
    return frames


D_INTR = Intrinsics(640, 480, 385.25, 385.25, 321.75, 238.5, Distortion("brown_conrady", (0, 0, 0, 0, 0)))
C_INTR = Intrinsics(848, 480, 611.5, 612.25, 425.125, 243.375,
                    Distortion("inverse_brown_conrady", (0.11, -0.21, 0.0012, -0.0008, 0.031)))
T_CD = make_T(Rotation.from_rotvec([0.012, -0.031, 0.007]).as_matrix(), [0.0152, -0.0004, 0.0011])


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A 6-frame recording: 640x480 depth, 848x480 colour with inverse Brown-Conrady, a rotated
    extrinsic, 0.1 mm depth units, colour 4 ms after depth."""
    path = tmp_path_factory.mktemp("rec") / "six.db3"
    frames = make_frames(6, color_size=(848, 480))
    write_recording(path, frames, D_INTR, C_INTR, T_CD, depth_scale=0.0001)
    return path, frames


# -- the real D435 recording --------------------------------------------------------------------
@pytest.mark.realdata
def test_d435_bag_calibration_matches_librealsense_json():
    cal = json.loads(data_path(*DERIVED, "calibration.json").read_text())
    with open_capture(data_path(*BAG)) as cap:
        assert isinstance(cap, RealSenseCapture)
        rig = cap.rig
        assert set(rig.cameras) == {"color", "depth"} and rig.reference == "color"
        for cam, key in (("depth", "depth_intrinsics"), ("color", "color_intrinsics")):
            k, ref = rig.intrinsics(cam), cal[key]
            assert (k.width, k.height) == (ref["width"], ref["height"])
            assert (k.fx, k.fy, k.cx, k.cy) == (ref["fx"], ref["fy"], ref["ppx"], ref["ppy"])  # exact
            assert k.distortion.model == ref["model"].split(".")[-1] == "brown_conrady"
            assert list(k.distortion.coeffs) == ref["coeffs"]
        d2c = cal["depth_to_color"]
        R = np.array(d2c["rotation_col_major"]).reshape(3, 3).T
        T = rig.T_color_depth
        assert np.array_equal(T[:3, :3], R) and np.array_equal(T[:3, 3], d2c["translation_m"])  # bit-exact
        c2d = cal["color_to_depth"]
        assert np.allclose(rig.T("depth", "color")[:3, 3], c2d["translation_m"], atol=1e-9)
        assert rig.depth_scale == cal["depth_scale_m_per_unit"]
        assert cap.metadata["device"] == cal["device"] and cap.metadata["serial"] == cal["serial"]
        assert cap.metadata["firmware"] == cal["firmware"]


@pytest.mark.realdata
def test_d435_bag_frames_decode_identical_to_the_derived_pngs():
    color_png = cv2.cvtColor(cv2.imread(str(data_path(*DERIVED, "color.png"))), cv2.COLOR_BGR2RGB)
    depth_png = cv2.imread(str(data_path(*DERIVED, "depth.png")), cv2.IMREAD_UNCHANGED)
    with open_capture(data_path(*BAG)) as cap:
        # 1 colour frame (162, 360.713523 s) and 2 depth frames (169 at 360.815089, 170 at 360.981765):
        # the colour frame pairs with the nearer depth frame 169 (0.10 s < one period at 6 fps)
        assert len(cap) == 1
        assert cap.timestamps().tolist() == [360.713523]
        assert cap.depth_timestamps().tolist() == [360.815089]
        (frame,) = list(cap)
        assert frame.meta == {"color_frame_number": 162, "depth_frame_number": 169}
        assert frame.color.dtype == np.uint8 and frame.color.shape == (480, 640, 3)
        assert np.array_equal(frame.color, color_png)  # SOURCES.md: identical to the bag's colour message
        depth = [(s.frame_number, s.timestamp, s.image) for s in cap.stream_frames(["depth"])]
        assert [d[:2] for d in depth] == [(169, 360.815089), (170, 360.981765)]
        assert depth[1][2].dtype == np.uint16
        assert np.array_equal(depth[1][2], depth_png)  # SOURCES.md: identical to the second depth message
        assert cap.metadata["recorded_depth_frames"] == 2 and cap.metadata["unpaired_color_frames"] == 0


@pytest.mark.realdata
def test_rs_align_reference_reproduces_the_derived_rs_align_output():
    depth_png = cv2.imread(str(data_path(*DERIVED, "depth.png")), cv2.IMREAD_UNCHANGED)
    aligned_png = cv2.imread(str(data_path(*DERIVED, "depth_aligned_to_color.png")), cv2.IMREAD_UNCHANGED)
    # rs.align through librealsense's own pipeline on the recording
    out = list(rs_align_recording(data_path(*BAG)))
    assert [(d, c) for d, c, _ in out] == [(170, 162)]
    assert np.array_equal(out[0][2], aligned_png)
    # rs.align on frames pushed through a software device with the capture's rig
    with open_capture(data_path(*BAG)) as cap, RsAligner.from_rig(cap.rig) as aligner:
        assert np.array_equal(aligner.align(depth_png), aligned_png)
        ((index, first),) = list(rs_align_capture(cap))
        assert index == 0 and first.shape == (480, 640) and 0.9 < (first > 0).mean() < 1.0


# -- written recordings: round trips ------------------------------------------------------------
@pytest.mark.slow
def test_written_recording_round_trip(recording):
    path, frames = recording
    cap = open_capture(path)
    assert len(cap) == 6 and not cap.random_access
    np.testing.assert_allclose(cap.timestamps(), [f.timestamp for f in frames], atol=1e-9, rtol=0)
    np.testing.assert_allclose(cap.depth_timestamps(), [f.depth_timestamp for f in frames], atol=1e-9, rtol=0)
    rig = cap.rig
    for cam, intr in (("depth", D_INTR), ("color", C_INTR)):
        k = rig.intrinsics(cam)
        assert (k.width, k.height) == (intr.width, intr.height)
        assert np.array_equal(f32([k.fx, k.fy, k.cx, k.cy]), f32([intr.fx, intr.fy, intr.cx, intr.cy]))
        assert k.distortion.model == intr.distortion.model
        assert np.array_equal(f32(k.distortion.coeffs), f32(intr.distortion.coeffs))
    # librealsense stores the extrinsics as a quaternion: equal to float32 precision
    np.testing.assert_allclose(rig.T_color_depth, T_CD, atol=2e-6, rtol=0)
    assert rig.depth_scale == float(np.float32(0.0001))
    out = list(cap)
    assert [f.index for f in out] == list(range(6))
    for got, want in zip(out, frames):
        assert got.color.dtype == np.uint8 and np.array_equal(got.color, want.color)
        assert got.depth.dtype == np.uint16 and np.array_equal(got.depth, want.depth)
        assert got.depth_scale == rig.depth_scale
    assert cap.describe()["frames"] == 6


def test_factory_rig_is_librealsense_bit_for_bit_and_survives_yaml(recording, tmp_path):
    path, _ = recording
    cap = open_capture(path)
    dev = rs.context().load_device(str(path))
    prof = {p.stream_type(): p for s in dev.query_sensors() for p in s.get_stream_profiles()}
    d2c = rs_T(prof[rs.stream.depth].get_extrinsics_to(prof[rs.stream.color]))
    assert np.array_equal(cap.rig.T_color_depth, d2c)
    assert np.array_equal(cap.factory_extrinsics[("depth", "color")], d2c)
    # a rig file written and read back keeps it (rotations this close to orthonormal are kept as they are)
    atomic_write_text(tmp_path / "rig.yaml", cap.rig.to_yaml())
    back = Rig.load(tmp_path / "rig.yaml")
    assert np.array_equal(back.T_color_depth, d2c)
    assert back.intrinsics("color") == cap.rig.intrinsics("color")


@pytest.mark.parametrize("fmt", ["rgb8", "bgr8", "rgba8", "bgra8", "yuyv"])
def test_colour_formats_decode_to_rgb(tmp_path, fmt):
    rng = np.random.default_rng(3)
    intr = Intrinsics(64, 48, 60.0, 60.0, 31.5, 23.5)
    # horizontal pixel pairs share their colour, which YUYV (4:2:2) can represent
    color = np.repeat(rng.integers(20, 236, (48, 32, 3), dtype=np.uint8), 2, axis=1)
    depth = smooth_depth(48, 64, 1)
    path = write_recording(tmp_path / f"{fmt}.db3", [(1.0, color, depth)], intr, intr, color_format=fmt)
    cap = open_capture(path)
    assert cap.streams["color"].format == fmt
    (frame,) = list(cap)
    assert frame.color.shape == (48, 64, 3) and frame.color.dtype == np.uint8
    if fmt == "yuyv":
        ref = cv2.cvtColor(rgb_to_yuyv(color), cv2.COLOR_YUV2RGB_YUYV)  # OpenCV's BT.601 decoder
        assert np.abs(frame.color.astype(int) - ref.astype(int)).max() <= 2
        assert np.abs(frame.color.astype(int) - color.astype(int)).max() <= 3
    else:
        assert np.array_equal(frame.color, color)
    assert np.array_equal(frame.depth, depth)


@pytest.mark.parametrize("model", ["none", "brown_conrady", "modified_brown_conrady", "inverse_brown_conrady"])
def test_distortion_models_and_resolutions_round_trip(tmp_path, model):
    coeffs = () if model == "none" else (0.091, -0.27, 0.0011, -0.0007, 0.11)
    color = Intrinsics(1280, 720, 915.5, 914.75, 641.25, 359.5, Distortion(model, coeffs))
    depth = Intrinsics(424, 240, 211.5, 211.5, 212.25, 119.75, Distortion("brown_conrady", (0,) * 5))
    frames = make_frames(1, color_size=(1280, 720), depth_size=(424, 240))
    path = write_recording(tmp_path / "r.db3", frames, depth, color, T_CD, depth_scale=0.00025, fps=15)
    cap = open_capture(path)
    assert cap.rig.intrinsics("color").distortion.model == model
    assert np.array_equal(f32(cap.rig.intrinsics("color").distortion.as_array()), f32(Distortion(model, coeffs).as_array()))
    assert (cap.rig.depth.width, cap.rig.depth.height) == (424, 240)
    assert cap.streams["depth"].fps == 15
    assert cap.rig.depth_scale == float(np.float32(0.00025))
    (got,) = list(cap)
    assert np.array_equal(got.depth, frames[0].depth) and np.array_equal(got.color, frames[0].color)


def test_infrared_streams_join_the_rig(tmp_path):
    ir = Intrinsics(640, 480, 385.25, 385.25, 321.75, 238.5)
    T_ir2_depth = make_T(np.eye(3), [-0.055, 0.0, 0.0])
    frames = make_frames(2, color_size=(848, 480))
    for f in frames:
        f.meta["infrared"] = [np.full((480, 640), 10 + f.index, np.uint8), np.full((480, 640), 200, np.uint8)]
    path = write_recording(tmp_path / "ir.db3", frames, D_INTR, C_INTR, T_CD, infrared=[(ir, np.eye(4)), (ir, T_ir2_depth)])
    cap = open_capture(path)
    assert list(cap.rig.cameras) == ["color", "depth", "infrared", "infrared2"]
    np.testing.assert_allclose(cap.rig.T("infrared2", "depth"), T_ir2_depth, atol=2e-6)
    np.testing.assert_allclose(cap.rig.T("infrared", "depth"), np.eye(4), atol=2e-6)
    ir_frames = [(s.stream, s.frame_number, int(s.image[0, 0])) for s in cap.stream_frames(["infrared", "infrared2"])]
    assert sorted(ir_frames) == [("infrared", 0, 10), ("infrared", 1, 11), ("infrared2", 0, 200), ("infrared2", 1, 200)]
    assert len(list(cap)) == 2


def test_user_rig_replaces_the_factory_calibration(recording, tmp_path):
    path, frames = recording
    user = Rig({"color": C_INTR.pinhole(), "depth": D_INTR}, depth_camera="depth", color_camera="color",
               depth_scale=0.0001, T_ref_cam={"depth": inv_T(T_CD)}, reference="color", name="calibrated")
    cap = open_capture(path, rig=user)
    assert cap.rig is user and cap.metadata["calibration"] == "user rig"
    assert cap.factory_rig.intrinsics("color").distortion.model == "inverse_brown_conrady"
    assert np.array_equal(next(iter(cap)).depth, frames[0].depth)


def test_pairing_depth_at_twice_the_colour_rate_and_dropped_frames(tmp_path):
    """Colour at 30 fps, depth at 60 fps; colour frame 3 and the depth frames near colour 5 are lost."""
    intr = Intrinsics(32, 24, 30.0, 30.0, 15.5, 11.5)
    path = tmp_path / "rates.db3"
    d_ts = [k / 60 + 0.001 for k in range(20) if k not in (9, 10, 11)]  # no depth near 10/60 .. 11/60
    c_ts = [k / 30 for k in range(10) if k != 3]
    events = sorted([(t, "d", n) for n, t in enumerate(d_ts)] + [(t, "c", n) for n, t in enumerate(c_ts)])
    with RecordingWriter(path, intr, intr, fps=30) as w:
        for t, kind, n in events:
            if kind == "d":
                w.depth(t, np.full((24, 32), 1000 + n, np.uint16), n)
            else:
                w.color(t, np.full((24, 32, 3), n, np.uint8), n)
    cap = RealSenseCapture(path)
    assert cap.max_diff == pytest.approx(1 / 30)
    # colour k (t = k/30) pairs with depth 2k (1 ms later); colour 5 has none within 1/30 s: depth 8
    # (32 ms before) already went to colour 4, depth 12 is 34 ms after; colour 5 is skipped.
    got = [(int(f.color[0, 0, 0]), int(f.depth[0, 0]) - 1000) for f in cap]
    c_index = {round(t * 30): n for n, t in enumerate(c_ts)}
    d_index = {round((t - 0.001) * 60): n for n, t in enumerate(d_ts)}
    want = [(c_index[k], d_index[2 * k]) for k in (0, 1, 2, 4, 6, 7, 8, 9)]
    assert got == want
    assert cap.metadata["unpaired_color_frames"] == 1
    assert np.all(np.diff(cap.timestamps()) > 0)
    # a tolerance too small for the 1 ms offset pairs nothing
    with pytest.raises(CaptureError, match="no colour frame has a depth frame within"):
        RealSenseCapture(path, max_diff=0.0005)


@pytest.mark.slow
def test_reading_is_lazy_memory_does_not_grow_with_length(tmp_path):
    intr = Intrinsics(320, 240, 300.0, 300.0, 159.5, 119.5)
    frame_bytes = 320 * 240 * 5
    peaks = {}
    for n in (8, 48):
        path = write_recording(tmp_path / f"n{n}.db3", make_frames(n, (320, 240), (320, 240)), intr, intr)
        cap = open_capture(path)
        assert len(cap) == n
        gc.collect()
        tracemalloc.start()
        count = 0
        for f in cap:
            count += 1
            del f
        peaks[n] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert count == n
    # a handful of frames in flight at most, whatever the length
    assert peaks[48] < 12 * frame_bytes, peaks
    assert peaks[48] < peaks[8] + 4 * frame_bytes, peaks


def test_stopping_early_releases_the_playback(recording):
    path, frames = recording
    cap = open_capture(path)
    for f in cap:
        if f.index == 1:
            break
    it = iter(cap)
    next(it)
    it.close()
    del it
    gc.collect()
    # close() stops a playback left running
    it = iter(cap)
    next(it)
    cap.close()
    assert next(it, None) is None
    # the recording plays again from the start, completely
    assert [f.index for f in cap] == list(range(6))
    with open_capture(path) as again:
        assert np.array_equal(next(iter(again)).depth, frames[0].depth)


# -- rs.align reference on written recordings ---------------------------------------------------
@pytest.mark.parametrize("seed,model", [(0, "inverse_brown_conrady"), (1, "brown_conrady"), (2, "modified_brown_conrady")])
def test_rs_align_on_pushed_frames_equals_rs_align_on_playback(tmp_path, seed, model):
    rng = np.random.default_rng(seed)
    T = make_T(Rotation.from_rotvec(rng.normal(size=3) * 0.05).as_matrix(), rng.normal(size=3) * 0.02)
    color = Intrinsics(640, 360, 460.5, 461.25, 322.0, 178.5, Distortion(model, (0.05, -0.1, 0.001, 0.0005, 0.02)))
    frames = make_frames(4, color_size=(640, 360), seed=seed, dt_depth=0.0)
    path = write_recording(tmp_path / "al.db3", frames, D_INTR, color, T, pace=True)
    cap = open_capture(path)
    depth_by_number = {s.frame_number: s.image for s in cap.stream_frames(["depth"])}
    played = list(rs_align_recording(path))
    assert len(played) >= 2  # the pipeline's syncer drops the first frameset
    with RsAligner.from_rig(cap.rig) as aligner:
        for depth_number, _, aligned in played:
            assert aligned.shape == (360, 640)
            assert 0.5 < (aligned > 0).mean()
            assert np.array_equal(aligner.align(depth_by_number[depth_number]), aligned)


def test_rs_aligner_is_reusable_and_checks_sizes():
    rig = load_rig("d415-paper")
    depth = smooth_depth(480, 640, 5, holes=0.0)
    with RsAligner.from_rig(rig) as aligner:
        first = aligner.align(depth)
        for _ in range(5):
            assert np.array_equal(aligner.align(depth), first)
        assert not np.array_equal(aligner.align(np.zeros_like(depth)), first)
        with pytest.raises(CaptureError, match="depth is 320x240"):
            aligner.align(np.zeros((240, 320), np.uint16))
    # what rs.align does is what the rig says: the depth pixel (320, 240) lands where the colour
    # camera sees its 3-D point
    v, u = 240, 320
    p = rig.T_color_depth @ np.array([*(rig.depth.unproject(np.array([u, v], float)) * depth[v, u] * rig.depth_scale), 1.0])
    uc, vc = np.rint(rig.color.project(p[:3])).astype(int)
    assert abs(int(first[vc, uc]) - int(depth[v, u])) <= 30


# -- bad recordings -----------------------------------------------------------------------------
def test_recording_without_depth_stream(tmp_path):
    intr = Intrinsics(32, 24, 30.0, 30.0, 15.5, 11.5)
    path = tmp_path / "colour_only.db3"
    with RecordingWriter(path, intr, intr, with_depth=False) as w:
        w.color(0.0, np.zeros((24, 32, 3), np.uint8), 0)
    with pytest.raises(CaptureError, match=r"colour_only\.db3: recording has no depth \(Z16\) stream"):
        open_capture(path)


def test_recording_without_colour_stream(tmp_path):
    intr = Intrinsics(32, 24, 30.0, 30.0, 15.5, 11.5)
    path = tmp_path / "depth_only.db3"
    with RecordingWriter(path, intr, None) as w:
        w.depth(0.0, np.zeros((24, 32), np.uint16), 0)
    with pytest.raises(CaptureError, match=r"depth_only\.db3: recording has no colour stream"):
        open_capture(path)


def test_recording_without_frames(tmp_path):
    intr = Intrinsics(32, 24, 30.0, 30.0, 15.5, 11.5)
    path = tmp_path / "empty_rec.db3"
    RecordingWriter(path, intr, intr).close()  # librealsense records a stream with its first frame
    with pytest.raises(CaptureError, match=r"empty_rec\.db3: recording has no depth \(Z16\) stream \(recorded streams: none\)"):
        open_capture(path)


def _bad_files(tmp_path, good):
    data = good.read_bytes()
    cases = {
        "zero.db3": b"",
        "text.bag": b"hello, this is not a rosbag\n",
        "text.db3": b"SQLite format 3\x00 but not really",
        "truncated.db3": data[: len(data) // 3],
        "truncated_header.db3": data[:100],
    }
    corrupt = bytearray(data)
    corrupt[4096: len(data) // 2: 3] = bytes(len(corrupt[4096: len(data) // 2: 3]))
    cases["corrupt.db3"] = bytes(corrupt)
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
    return cases


def test_bad_recording_files_give_one_line_errors(tmp_path, recording):
    for name in _bad_files(tmp_path, recording[0]):
        with pytest.raises(CaptureError) as e:
            cap = open_capture(tmp_path / name)
            list(cap)
        msg = str(e.value)
        assert "\n" not in msg and msg.startswith(str(tmp_path / name)), msg
    with pytest.raises(CaptureError, match="not found"):
        open_capture(tmp_path / "missing.bag")
    (tmp_path / "folder.bag").mkdir()
    with pytest.raises(CaptureError):
        RealSenseCapture(tmp_path / "folder.bag")


@pytest.mark.realdata
def test_truncated_bag(tmp_path):
    data = data_path(*BAG).read_bytes()
    for n in (1000, len(data) // 2, len(data) - 10):
        p = tmp_path / f"t{n}.bag"
        p.write_bytes(data[:n])
        with pytest.raises(CaptureError, match=r"not a readable RealSense recording"):
            open_capture(p)


def test_user_rig_of_the_wrong_size(recording):
    path, _ = recording
    with pytest.raises(RigError, match=r"six\.db3: rig .*colour camera is 640x480 but the recording's colour stream is 848x480"):
        open_capture(path, rig="d415-paper")
    with pytest.raises(RigError, match="registered"):
        RealSenseCapture(path, rig=Rig({"c": C_INTR}, "c", "c", 0.001))


def test_writer_rejects_what_librealsense_cannot_write(tmp_path):
    intr = Intrinsics(32, 24, 30.0, 30.0, 15.5, 11.5)
    with pytest.raises(OutputError, match=r"\.db3"):
        RecordingWriter(tmp_path / "x.bag", intr, intr)
    with pytest.raises(CaptureError, match="even"):
        RecordingWriter(tmp_path / "odd.db3", intr, Intrinsics(33, 24, 30.0, 30.0, 15.5, 11.5), color_format="yuyv")
    with RecordingWriter(tmp_path / "ok.db3", intr, intr) as w:
        with pytest.raises(CaptureError, match="depth frame is 16x24, the stream is 32x24"):
            w.depth(0.0, np.zeros((24, 16), np.uint16), 0)
        with pytest.raises(CaptureError, match="uint16"):
            w.depth(0.0, np.zeros((24, 32), np.float32), 0)


def test_write_rig_recording_uses_the_rig(tmp_path):
    rig = load_rig("d415-paper")
    frames = make_frames(1)
    cap = open_capture(write_rig_recording(tmp_path / "d415.db3", frames, rig))
    np.testing.assert_allclose(cap.rig.T_color_depth, rig.T("rgb", "left"), atol=2e-6)
    k = cap.rig.intrinsics("color")
    assert np.array_equal(f32([k.fx, k.fy, k.cx, k.cy]), f32([616.409, 615.933, 309.112, 235.685]))


def test_damage_that_librealsense_plays_through_quietly_is_caught(tmp_path, recording):
    """librealsense stops at data it cannot read as if the file ended: the file's index tells."""
    import sqlite3

    from directfusion.io.realsense import stored_frame_counts

    good = recording[0]
    assert stored_frame_counts(good) == {"depth": 6, "color": 6}
    # bit rot in the middle of the file (4 KiB inverted): SQLite's own check finds it
    b = bytearray(good.read_bytes())
    mid = len(b) // 2
    b[mid: mid + 4096] = bytes(x ^ 0xFF for x in b[mid: mid + 4096])
    rot = tmp_path / "rot.db3"
    rot.write_bytes(bytes(b))
    with pytest.raises(CaptureError, match=r"rot\.db3: corrupt recording: SQLite finds it damaged"):
        open_capture(rot)
    # a damaged frame message in an intact database: playback ends there, 3 of 6 colour frames
    msg = tmp_path / "msg.db3"
    msg.write_bytes(good.read_bytes())
    con = sqlite3.connect(msg)
    ids = [r[0] for r in con.execute("SELECT m.id FROM messages m JOIN topics t ON m.topic_id = t.id "
                                     "WHERE t.name LIKE '%Color_0/image/data%' ORDER BY m.timestamp")]
    con.execute("UPDATE messages SET data = ? WHERE id = ?", (b"\x00garbage", ids[3]))
    con.commit()
    con.close()
    with pytest.raises(CaptureError, match=r"msg\.db3: damaged recording: only 3 of its 6 colour frames could be played back"):
        open_capture(msg)


@pytest.mark.realdata
def test_stored_frame_counts_of_the_d435_bag():
    from directfusion.io.realsense import stored_frame_counts

    assert stored_frame_counts(data_path(*BAG)) == {"depth": 2, "color": 1}

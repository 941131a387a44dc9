"""Rigs: YAML round trip, presets with their published values, every malformed rig file, fuzzing."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from directfusion.camera import Distortion, Intrinsics
from directfusion.errors import DirectFusionError, RigError
from directfusion.geometry import make_T
from directfusion.io.atomic import atomic_write_text
from directfusion.rig import PRESETS, SCHEMA, Rig, load_rig, resolve_rig


def d415_dict() -> dict:
    return copy.deepcopy(load_rig("d415-paper").to_dict())


def write(tmp_path, doc, name="rig.yaml"):
    p = tmp_path / name
    p.write_text(doc if isinstance(doc, str) else yaml.safe_dump(doc, sort_keys=False))
    return p


# -- presets --------------------------------------------------------------------------------------
def test_d415_paper_preset_has_the_papers_values():
    rig = load_rig("d415-paper")
    assert list(rig.cameras) == ["left", "right", "rgb"]
    assert (rig.reference, rig.depth_camera, rig.color_camera, rig.depth_scale) == ("left", "left", "rgb", 0.001)
    K_ir = np.array([[594.123, 0, 328.46], [0, 594.123, 221.199], [0, 0, 1]])
    assert np.array_equal(rig.intrinsics("left").K, K_ir) and np.array_equal(rig.intrinsics("right").K, K_ir)
    assert np.array_equal(rig.intrinsics("rgb").K, np.array([[616.409, 0, 309.112], [0, 615.933, 235.685], [0, 0, 1]]))
    for c in rig.cameras.values():
        assert (c.intrinsics.width, c.intrinsics.height) == (640, 480) and c.intrinsics.distortion.model == "none"
    # the paper's (R, t)_{right|left} is T_right_left; rig files hold T_left_right
    T_rl = rig.T("right", "left")
    np.testing.assert_allclose(T_rl[:3, :3], np.eye(3), atol=1e-15)
    np.testing.assert_allclose(T_rl[:3, 3], [-0.0550154, 0, 0], atol=1e-15)
    np.testing.assert_allclose(rig.T_ref_cam["right"][:3, 3], [0.0550154, 0, 0], atol=1e-15)
    R_printed = np.array([[0.999983, -0.002377, -0.005385], [-0.002388, 0.999995, 0.002101], [0.005380, -0.002114, 0.999983]])
    T_cl = rig.T("rgb", "left")
    np.testing.assert_allclose(T_cl[:3, 3], [0.014668, 0.0000698, -0.000152], atol=1e-15)
    R = T_cl[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)  # re-orthonormalised on load
    assert np.linalg.norm(R - R_printed) < 3.6e-3
    np.testing.assert_allclose(R, R_printed, atol=3e-3)
    assert rig.T_color_depth is not None and np.allclose(rig.T_color_depth, T_cl)
    assert not rig.registered


def test_require_registered_names_the_capture_and_the_fix():
    from directfusion.errors import CaptureError

    raw = load_rig("d415-paper")
    with pytest.raises(CaptureError) as e:
        raw.require_registered("/data/cap")
    msg = str(e.value)
    assert msg.startswith("/data/cap: ") and "'left'" in msg and "'rgb'" in msg and "`directfusion align`" in msg
    assert "\n" not in msg
    raw.registered_to_color().require_registered("/data/cap")  # no error
    load_rig("tum-fr1").require_registered()


@pytest.mark.parametrize(
    "name,fx,fy,cx,cy,coeffs",
    [
        ("tum-fr1", 517.306408, 516.469215, 318.643040, 255.313989, (0.262383, -0.953104, -0.005358, 0.002628, 1.163314)),
        ("tum-fr2", 520.908620, 521.007327, 325.141442, 249.701764, (0.231222, -0.784899, -0.003257, -0.000105, 0.917205)),
        ("tum-fr3", 535.4, 539.2, 320.1, 247.6, ()),
    ],
)
def test_tum_presets_have_the_published_values(name, fx, fy, cx, cy, coeffs):
    rig = load_rig(name)
    k = rig.color
    assert rig.registered and rig.depth is k
    assert (k.width, k.height, k.fx, k.fy, k.cx, k.cy) == (640, 480, fx, fy, cx, cy)
    assert k.distortion.model == ("plumb_bob" if coeffs else "none")
    assert k.distortion.coeffs == coeffs
    assert rig.depth_scale == 1 / 5000 and 1 / rig.depth_scale == pytest.approx(5000)


def test_every_preset_loads_by_name_and_unknown_presets_fail():
    for name in PRESETS:
        assert isinstance(load_rig(name), Rig) and resolve_rig(name).name == load_rig(name).name
    with pytest.raises(RigError, match=r"unknown rig preset 'tum-fr9'; presets: tum-fr1, tum-fr2, tum-fr3, d415-paper"):
        load_rig("tum-fr9")
    assert resolve_rig(None) is None
    rig = load_rig("tum-fr3")
    assert resolve_rig(rig) is rig


# -- YAML round trip ------------------------------------------------------------------------------
def test_yaml_round_trip_keeps_everything(tmp_path):
    rig = load_rig("d415-paper")
    cams = dict(rig.cameras)
    rgb = Intrinsics(640, 480, 616.4, 615.9, 309.1, 235.7, Distortion("plumb_bob", (0.1, -0.2, 0.001, 0.002, 0.05)))
    rig = rig.with_camera("rgb", rgb)
    rig.cameras["rgb"] = type(cams["rgb"])("rgb", rgb, {"rms_px": 0.21, "views": 24, "std": {"fx": 0.3, "k1": 0.01}})
    rig.extrinsics_std = {"T_left_rgb": {"rotation_deg": [0.01, 0.02, 0.03], "translation_m": [1e-4, 2e-4, 3e-4]}}
    atomic_write_text(tmp_path / "rig.yaml", rig.to_yaml())
    text = (tmp_path / "rig.yaml").read_text()
    assert text.startswith("# directfusion rig file") and f"schema: {SCHEMA}" in text
    back = Rig.load(tmp_path / "rig.yaml")
    assert back.to_dict() == rig.to_dict()
    for name in rig.cameras:
        assert back.intrinsics(name) == rig.intrinsics(name)
        assert np.array_equal(back.T_ref_cam[name], rig.T_ref_cam[name])  # bit for bit
    assert back.cameras["rgb"].calibration["rms_px"] == 0.21
    assert back.extrinsics_std == rig.extrinsics_std
    # a folder holding rig.yaml is accepted wherever a rig file is
    assert load_rig(tmp_path).to_dict() == rig.to_dict()


def test_rolling_shutter_readout_is_a_camera_property(tmp_path):
    """``readout_s``: 25 ms for the TUM Kinects' colour camera, 0 (global shutter) unless a rig says
    otherwise; kept through YAML, registration to colour and a change of intrinsics."""
    for name in ("tum-fr1", "tum-fr2", "tum-fr3"):
        assert load_rig(name).cameras["rgb"].readout_s == 0.025
    paper = load_rig("d415-paper")
    assert all(c.readout_s == 0.0 for c in paper.cameras.values())
    assert "readout_s" not in yaml.safe_dump(paper.to_dict())  # global shutter: not written
    p = tmp_path / "rig.yaml"
    atomic_write_text(p, load_rig("tum-fr1").to_yaml())
    assert yaml.safe_load(p.read_text())["cameras"]["rgb"]["readout_s"] == 0.025
    back = Rig.load(p)
    assert back.cameras["rgb"].readout_s == 0.025
    assert back.registered_to_color().cameras["rgb"].readout_s == 0.025
    assert back.with_camera("rgb", back.cameras["rgb"].intrinsics).cameras["rgb"].readout_s == 0.025


def test_rig_api():
    rig = load_rig("d415-paper")
    T_right_rgb = rig.T("right", "rgb")
    np.testing.assert_allclose(T_right_rgb, rig.T("right", "left") @ rig.T("left", "rgb"), atol=1e-15)
    np.testing.assert_allclose(rig.T("rgb", "right") @ T_right_rgb, np.eye(4), atol=1e-15)
    reg = rig.registered_to_color()
    assert reg.registered and reg.depth_camera == "rgb" and reg.depth is reg.color
    with pytest.raises(RigError, match="rig has no camera 'ir'"):
        rig.T("ir", "left")
    with pytest.raises(RigError, match="rig has no camera 'ir'"):
        rig.intrinsics("ir")
    with pytest.raises(RigError, match="depth_scale"):
        Rig({"a": rig.color}, "a", "a", 0.0)
    with pytest.raises(RigError, match="reference camera 'a' must have the identity"):
        Rig({"a": rig.color}, "a", "a", 0.001, T_ref_cam={"a": make_T(np.eye(3), [1, 0, 0])})
    with pytest.raises(RigError, match="T_a_b is missing"):
        Rig({"a": rig.color, "b": rig.color}, "a", "b", 0.001)
    with pytest.raises(RigError, match="unknown cameras: z"):
        Rig({"a": rig.color}, "a", "a", 0.001, T_ref_cam={"z": np.eye(4)})


# -- malformed rig files --------------------------------------------------------------------------
def _set(d, path, value):
    *head, last = path
    for k in head:
        d = d[k]
    if value is _DEL:
        del d[last]
    else:
        d[last] = value


_DEL = object()
MALFORMED = {
    "schema missing": (("schema",), _DEL, r"schema: missing"),
    "schema version": (("schema",), "directfusion.rig/2", r"schema: unsupported version 'directfusion.rig/2'"),
    "schema other": (("schema",), "opencv", r"schema: unsupported version"),
    "unknown top field": (("colour_camera",), "rgb", r"unknown field\(s\) colour_camera"),
    "unknown camera field": (("cameras", "rgb", "focal"), 600, r"cameras\.rgb: unknown field\(s\) focal"),
    "missing fx": (("cameras", "rgb", "fx"), _DEL, r"cameras\.rgb\.fx: missing"),
    "missing width": (("cameras", "left", "width"), _DEL, r"cameras\.left\.width: missing"),
    "missing depth_scale": (("depth_scale",), _DEL, r"depth_scale: missing"),
    "missing depth_camera": (("depth_camera",), _DEL, r"depth_camera: missing"),
    "missing color_camera": (("color_camera",), _DEL, r"color_camera: missing"),
    "missing extrinsic": (("extrinsics", "T_left_rgb"), _DEL, r"extrinsics\.T_left_rgb: missing"),
    "missing cameras": (("cameras",), _DEL, r"cameras: must be a non-empty mapping"),
    "string fx": (("cameras", "rgb", "fx"), "616.4", r"cameras\.rgb\.fx: must be a number, got '616.4'"),
    "negative fx": (("cameras", "rgb", "fx"), -1.0, r"cameras\.rgb\.fx: must be positive, got -1\.0"),
    "bool fy": (("cameras", "rgb", "fy"), True, r"cameras\.rgb\.fy: must be a number"),
    "nan cx": (("cameras", "rgb", "cx"), float("nan"), r"cameras\.rgb\.cx: must be finite"),
    "inf depth_scale": (("depth_scale",), float("inf"), r"depth_scale: must be finite"),
    "zero depth_scale": (("depth_scale",), 0, r"depth_scale: must be positive"),
    "float width": (("cameras", "rgb", "width"), 640.5, r"cameras\.rgb\.width: must be a positive integer"),
    "zero height": (("cameras", "rgb", "height"), 0, r"cameras\.rgb\.height: must be a positive integer"),
    "distortion model": (("cameras", "rgb", "distortion"), {"model": "fisheye", "coeffs": [0.1]}, r"cameras\.rgb\.distortion: unknown distortion model 'fisheye'"),
    "distortion coeff": (("cameras", "rgb", "distortion"), {"model": "plumb_bob", "coeffs": [0.1, "x"]}, r"cameras\.rgb\.distortion\.coeffs\[1\]: must be a number"),
    "distortion nan": (("cameras", "rgb", "distortion"), {"model": "plumb_bob", "coeffs": [float("nan")]}, r"cameras\.rgb\.distortion\.coeffs\[0\]: must be finite"),
    "distortion not mapping": (("cameras", "rgb", "distortion"), "plumb_bob", r"cameras\.rgb\.distortion: must be a mapping"),
    "camera not mapping": (("cameras", "rgb"), [1, 2], r"cameras\.rgb: must be a mapping"),
    "scaled extrinsic": (("extrinsics", "T_left_rgb"), [[1.2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], r"extrinsics\.T_left_rgb: rotation block is not a rotation"),
    "reflected extrinsic": (("extrinsics", "T_left_rgb"), [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]], r"extrinsics\.T_left_rgb: rotation block has a non-positive determinant"),
    "extrinsic last row": (("extrinsics", "T_left_rgb"), [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]], r"extrinsics\.T_left_rgb: last row"),
    "extrinsic 3x4": (("extrinsics", "T_left_rgb"), [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]], r"extrinsics\.T_left_rgb: must be a 4x4 matrix"),
    "extrinsic nan": (("extrinsics", "T_left_rgb"), [[1, 0, 0, float("nan")], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], r"extrinsics\.T_left_rgb\[0\]\[3\]: must be finite"),
    "extrinsic string": (("extrinsics", "T_left_rgb"), [[1, 0, 0, "a"], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], r"extrinsics\.T_left_rgb\[0\]\[3\]: must be a number"),
    "extrinsic unknown camera": (("extrinsics", "T_left_ir"), np.eye(4).tolist(), r"extrinsics\.T_left_ir: expected keys T_left_<camera>"),
    "extrinsic wrong reference": (("extrinsics", "T_rgb_left"), np.eye(4).tolist(), r"extrinsics\.T_rgb_left: expected keys T_left_<camera>"),
    "unknown depth camera": (("depth_camera",), "ir", r"depth_camera: 'ir' is not one of the cameras \(left, right, rgb\)"),
    "unknown color camera": (("color_camera",), "color", r"color_camera: 'color' is not one of the cameras"),
    "unknown reference": (("reference",), "ir", r"reference: 'ir' is not one of the cameras"),
    "extrinsics not mapping": (("extrinsics",), [1, 2, 3], r"extrinsics: must be a mapping"),
    "negative readout": (("cameras", "rgb", "readout_s"), -0.01, r"cameras\.rgb\.readout_s: must be in \[0, 1\) seconds"),
    "readout in ms": (("cameras", "rgb", "readout_s"), 25, r"cameras\.rgb\.readout_s: must be in \[0, 1\) seconds"),
    "string readout": (("cameras", "rgb", "readout_s"), "25ms", r"cameras\.rgb\.readout_s: must be a number"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_rig_files_name_the_field(tmp_path, case):
    path, value, msg = MALFORMED[case]
    d = d415_dict()
    _set(d, path, value)
    p = write(tmp_path, d)
    with pytest.raises(RigError, match=msg) as e:
        Rig.load(p)
    text = str(e.value)
    assert text.startswith(str(p) + ": ") and "\n" not in text
    with pytest.raises(RigError, match=msg):  # the same through load_rig / presets-or-path
        load_rig(str(p))


@pytest.mark.parametrize(
    "text,msg",
    [
        ("schema: [unclosed\n", r"not valid YAML at line \d+"),
        ("a: b: c\n", r"not valid YAML"),
        ("\tcameras: {}\n", r"not valid YAML"),
        ("- just\n- a list\n", r"not a rig file: expected a YAML mapping"),
        ("", r"not a rig file"),
        ("42\n", r"not a rig file"),
    ],
)
def test_not_yaml_or_not_a_mapping(tmp_path, text, msg):
    p = write(tmp_path, text)
    with pytest.raises(RigError, match=msg) as e:
        Rig.load(p)
    assert str(e.value).startswith(str(p))


def test_missing_unreadable_and_folder_rig_files(tmp_path):
    with pytest.raises(RigError, match="rig file not found"):
        Rig.load(tmp_path / "nope.yaml")
    with pytest.raises(RigError, match="rig file not found"):
        load_rig(str(tmp_path / "nope.yaml"))
    with pytest.raises(RigError, match="is a folder without rig.yaml"):
        Rig.load(tmp_path)
    (tmp_path / "bin.yaml").write_bytes(b"\xff\xfe\x00\x81")
    with pytest.raises(RigError, match="cannot read rig file"):
        Rig.load(tmp_path / "bin.yaml")


# -- fuzzing: Rig.from_dict either builds a rig or raises RigError -------------------------------
scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-10, 2000), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8), st.sampled_from(["left", "rgb", "none", "plumb_bob", SCHEMA, "T_left_rgb"]),
)
structures = st.recursive(
    scalars, lambda inner: st.one_of(st.lists(inner, max_size=5), st.dictionaries(st.one_of(st.text(max_size=6), scalars), inner, max_size=5)),
    max_leaves=30,
)


def _only_rig_errors(d):
    try:
        rig = Rig.from_dict(d, "fuzz.yaml")
    except RigError as e:
        assert str(e).startswith("fuzz.yaml: ") and "\n" not in str(e)
        return None
    assert isinstance(rig, Rig)
    return rig


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(structures)
def test_fuzz_rig_from_random_structures(d):
    _only_rig_errors(d)


KEYS = ["schema", "name", "reference", "depth_camera", "color_camera", "depth_scale", "cameras", "extrinsics", "extrinsics_std"]


@st.composite
def mutated_rig(draw):
    d = d415_dict()
    for _ in range(draw(st.integers(1, 4))):
        where = draw(st.sampled_from(["top", "camera", "extrinsic", "distortion"]))
        value = draw(structures)
        if where == "top":
            key = draw(st.sampled_from(KEYS + ["extra"]))
            if draw(st.booleans()):
                d.pop(key, None)
            else:
                d[key] = value
        elif where == "camera" and isinstance(d.get("cameras"), dict) and d["cameras"]:
            cam = draw(st.sampled_from(sorted(map(str, d["cameras"]))))
            c = d["cameras"].get(cam)
            if isinstance(c, dict):
                key = draw(st.sampled_from(["width", "height", "fx", "fy", "cx", "cy", "distortion", "rms_px", "std", "zz"]))
                c[key] = value
        elif where == "extrinsic" and isinstance(d.get("extrinsics"), dict):
            key = draw(st.sampled_from(["T_left_rgb", "T_left_right", "T_rgb_left", "T_left_x"]))
            m = np.eye(4).tolist()
            i, j = draw(st.integers(0, 3)), draw(st.integers(0, 3))
            m[i][j] = value if not isinstance(value, (int, float)) or isinstance(value, bool) else value
            d["extrinsics"][key] = m if draw(st.booleans()) else value
        elif where == "distortion" and isinstance(d.get("cameras"), dict) and isinstance(d["cameras"].get("rgb"), dict):
            d["cameras"]["rgb"]["distortion"] = {"model": draw(st.sampled_from(["none", "plumb_bob", "inverse_brown_conrady", "x"])),
                                                 "coeffs": draw(st.lists(st.one_of(st.floats(), st.text(max_size=2)), max_size=7))}
    return d


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated_rig())
def test_fuzz_rig_from_mutated_valid_documents(d):
    rig = _only_rig_errors(d)
    if rig is not None:  # whatever parsed is a consistent rig that round-trips
        back = Rig.from_dict(yaml.safe_load(rig.to_yaml()))
        assert back.to_dict() == rig.to_dict()
        for T in rig.T_ref_cam.values():
            assert np.all(np.isfinite(T)) and abs(np.linalg.det(T[:3, :3]) - 1) < 1e-6
        assert math.isfinite(rig.depth_scale) and rig.depth_scale > 0


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=200))
def test_fuzz_rig_yaml_text(tmp_path_factory, text):
    p = tmp_path_factory.getbasetemp() / "fuzz_rig.yaml"
    p.write_text(text, encoding="utf-8")
    try:
        Rig.load(p)
    except DirectFusionError as e:
        assert isinstance(e, RigError) and "\n" not in str(e)

"""Property-based fuzzing of every text parser: it parses, or raises DirectFusionError; never else.

Inputs are mutated *real* files (the shared TUM lists and trajectories via ``data_path``, the
corpus's rig, frames.txt and capture.yaml, the presets' YAML) plus random YAML structures. Mutations
work on text (delete / insert / truncate / duplicate / swap lines / evil tokens such as ``nan``,
``1e400``, ``٣``, NUL) and on parsed structures (replace, delete or add a field anywhere). When a
parse succeeds, its result must also be sane (finite, ordered, rigid).

(The io engineer's tests/io fuzz the same parsers with generated documents; these focus on
mutations of real files and go through the readers as the CLI does: Rig.load, CaptureFolder,
TumCapture.)
"""

from __future__ import annotations

import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import data_path
from directfusion.errors import DirectFusionError
from directfusion.geometry import KEEP_EXACT_TOL
from directfusion.io.capture_folder import CaptureFolder, parse_frames_txt
from directfusion.io.trajectory import parse_tum
from directfusion.io.tum import TumCapture, read_tum_list
from directfusion.rig import Rig, load_rig

# DIRECTFUSION_FUZZ_EXAMPLES=5000 for a longer campaign (CI: 120 per parser)
pytestmark = pytest.mark.filterwarnings("ignore::hypothesis.errors.HypothesisWarning")  # long drawn texts

FUZZ = settings(max_examples=int(os.environ.get("DIRECTFUSION_FUZZ_EXAMPLES", "120")), deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                          HealthCheck.function_scoped_fixture])

EVIL_TOKENS = ["nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e400", "-1e400", "1e-400", "-0", "0", "", "0x10",
               "1_0", "٣", "١٢.٥", "𝟙", "+", "-", ".", "e5", "1e", "True", "null", "~", "[]", "{}", "'", '"', "\x00",
               "9" * 400, "-" + "9" * 30, "1.5", "2", "-1", "0.0", "3.0e308", "#", ",", "\t", "\r", "\u2028",
               "\ufeff", "../x.png", "/abs.png", "a b", "é.png"]
SPECIAL = list(":{}[]&*!|>'\"%@`#,-?\n\t\r\x00 ") + ["\u2028", "\ufeff", "é", "٣"]


@st.composite
def mutated(draw, text: str, max_ops: int = 4) -> str:
    """``text`` after 1..max_ops random edits."""
    for _ in range(draw(st.integers(1, max_ops))):
        op = draw(st.sampled_from(["delete", "insert", "token", "dupline", "swaplines", "truncate", "dropline",
                                   "joinlines"]))
        n = len(text)
        if op == "delete" and n:
            i = draw(st.integers(0, n - 1))
            text = text[:i] + text[i + draw(st.integers(1, 12)):]
        elif op == "insert":
            i = draw(st.integers(0, n))
            ins = draw(st.one_of(st.sampled_from(SPECIAL), st.sampled_from(EVIL_TOKENS), st.text(max_size=6)))
            text = text[:i] + ins + text[i:]
        elif op == "token":
            toks = text.split(" ")
            if toks:
                k = draw(st.integers(0, len(toks) - 1))
                toks[k] = draw(st.sampled_from(EVIL_TOKENS))
                text = " ".join(toks)
        elif op in ("dupline", "swaplines", "dropline", "joinlines"):
            lines = text.split("\n")
            if len(lines) >= 2:
                a = draw(st.integers(0, len(lines) - 1))
                b = draw(st.integers(0, len(lines) - 1))
                if op == "dupline":
                    lines.insert(b, lines[a])
                elif op == "swaplines":
                    lines[a], lines[b] = lines[b], lines[a]
                elif op == "dropline":
                    del lines[a]
                elif a + 1 < len(lines):
                    lines[a:a + 2] = [lines[a] + " " + lines[a + 1]]
            text = "\n".join(lines)
        elif op == "truncate" and n:
            text = text[: draw(st.integers(0, n))]
    return text


def _text_of(p: Path, lines: int = 40) -> str:
    return "\n".join(p.read_text().splitlines()[:lines]) + "\n"


# ------------------------------------------------------------------------------------------------
# rigs
# ------------------------------------------------------------------------------------------------
def _check_rig(r: Rig) -> None:
    assert r.depth_scale > 0 and math.isfinite(r.depth_scale)
    for name, T in r.T_ref_cam.items():
        assert np.all(np.isfinite(T))
        # a rotation block within KEEP_EXACT_TOL (Frobenius) of a rotation is kept bit for bit
        # (factory float32 extrinsics, as_rigid); then |R R^T - I| <= 2 tol + tol^2 per element
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=2 * KEEP_EXACT_TOL + KEEP_EXACT_TOL**2 + 1e-12)
    for cam in r.cameras.values():
        k = cam.intrinsics
        assert k.width > 0 and k.height > 0 and k.fx > 0 and k.fy > 0


RIG_KEYS = ["schema", "name", "reference", "depth_camera", "color_camera", "depth_scale", "cameras", "extrinsics",
            "extrinsics_std", "notes", "width", "height", "fx", "fy", "cx", "cy", "distortion", "model", "coeffs",
            "rms_px", "views", "std", "left", "rgb", "right", "T_left_rgb", "T_left_right", "T_rgb_left"]
LEAVES = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True),
                   st.text(max_size=8), st.sampled_from(["directfusion.rig/1", "none", "plumb_bob", "left", "rgb",
                                                         "inverse_brown_conrady"]))
STRUCTS = st.recursive(LEAVES, lambda c: st.one_of(
    st.lists(c, max_size=5),
    st.dictionaries(st.one_of(st.sampled_from(RIG_KEYS), st.text(max_size=5), st.integers(0, 3)), c, max_size=6)),
    max_leaves=40)


@FUZZ
@given(STRUCTS)
def test_rig_from_random_structures(d):
    try:
        _check_rig(Rig.from_dict(d, "fuzz.yaml"))
    except DirectFusionError:
        pass


def _paths(obj, prefix=()):
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, prefix + (i,))


@st.composite
def mutated_rig_dict(draw):
    import copy

    from robustness.corpus import small_rigs

    base = draw(st.sampled_from(["small", "d415-paper", "tum-fr1"]))
    rig = small_rigs()[0] if base == "small" else load_rig(base)
    d = copy.deepcopy(rig.to_dict())
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(d) if p]
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent = d
        for k in path[:-1]:
            parent = parent[k]
        op = draw(st.sampled_from(["replace", "delete", "add"]))
        if op == "replace":
            parent[path[-1]] = draw(STRUCTS)
        elif op == "delete":
            del parent[path[-1]]
        elif isinstance(parent, dict):
            parent[draw(st.one_of(st.sampled_from(RIG_KEYS), st.text(max_size=5)))] = draw(STRUCTS)
        else:
            parent.append(draw(STRUCTS))
    return d


@FUZZ
@given(mutated_rig_dict())
def test_rig_from_mutated_documents(d):
    try:
        _check_rig(Rig.from_dict(d, "fuzz.yaml"))
    except DirectFusionError:
        pass


RIG_TEXTS = [load_rig(n).to_yaml() for n in ("d415-paper", "tum-fr1")]


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


@FUZZ
@given(st.data())
def test_rig_load_on_mutated_text(scratch, pristine, data):
    texts = RIG_TEXTS + [pristine.rig.read_text(), pristine.rig_d415.read_text()]
    text = data.draw(mutated(data.draw(st.sampled_from(texts))))
    f = scratch / "rig.yaml"
    f.write_text(text, encoding="utf-8", errors="surrogatepass")
    try:
        _check_rig(Rig.load(f))
    except DirectFusionError as e:
        assert "\n" not in str(e)


# ------------------------------------------------------------------------------------------------
# TUM trajectories
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def trajectory_texts(pristine):
    evo = data_path("evo_tum_trajectories", "test", "data")
    return [_text_of(evo / "freiburg1_xyz-groundtruth.txt"), _text_of(evo / "freiburg1_xyz-rgbdslam.txt"),
            _text_of(data_path("tum_fr1_rpy", "traj.txt.orig")), pristine.trajectory.read_text()]


@FUZZ
@given(st.data())
def test_parse_tum_on_mutated_trajectories(trajectory_texts, data):
    text = data.draw(mutated(data.draw(st.sampled_from(trajectory_texts))))
    try:
        traj = parse_tum(text, "fuzz.tum")
    except DirectFusionError as e:
        assert "\n" not in str(e)
        return
    assert np.all(np.isfinite(traj.timestamps)) and np.all(np.diff(traj.timestamps) > 0)
    assert np.all(np.isfinite(traj.poses))
    R = traj.poses[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)


# ------------------------------------------------------------------------------------------------
# TUM lists and association files
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def list_texts():
    return {2: [_text_of(data_path("tum_fr1_rpy", "rgb.txt")), _text_of(data_path("tum_fr1_rpy", "depth.txt"))],
            4: [_text_of(data_path("tum_fr1_rpy", "rgbd_assoc.txt")),
                data_path("tum_fr1_xyz_pair", "associations.txt").read_text()]}


@FUZZ
@given(st.data())
def test_read_tum_list_on_mutated_lists(scratch, list_texts, data):
    columns = data.draw(st.sampled_from([2, 4]))
    text = data.draw(mutated(data.draw(st.sampled_from(list_texts[columns]))))
    f = scratch / "list.txt"
    f.write_text(text, encoding="utf-8", errors="surrogatepass")
    try:
        rows = read_tum_list(f, columns=columns)
    except DirectFusionError:
        return
    for r in rows:
        assert len(r) >= columns
        assert all(math.isfinite(float(r[k])) for k in range(0, columns, 2))


@FUZZ
@given(st.data())
def test_tum_folder_with_mutated_lists(scratch, pristine, data):
    """TumCapture (as ``info``/``track`` open it): association, ordering and file checks."""
    folder = scratch / "tum"
    if not folder.exists():
        shutil.copytree(pristine.tum, folder)
    which = data.draw(st.sampled_from(["rgb.txt", "depth.txt", "associations.txt"]))
    for name in ("rgb.txt", "depth.txt"):
        shutil.copyfile(pristine.tum / name, folder / name)
    (folder / "associations.txt").unlink(missing_ok=True)
    if which == "associations.txt":
        rgb = [ln.split() for ln in (pristine.tum / "rgb.txt").read_text().splitlines() if ln[:1].isdigit()]
        dep = [ln.split() for ln in (pristine.tum / "depth.txt").read_text().splitlines() if ln[:1].isdigit()]
        base = "".join(f"{a[0]} {a[1]} {b[0]} {b[1]}\n" for a, b in zip(rgb, dep))
    else:
        base = (pristine.tum / which).read_text()
    (folder / which).write_text(data.draw(mutated(base)), encoding="utf-8", errors="surrogatepass")
    try:
        cap = TumCapture(folder, rig=Rig.load(pristine.rig))
    except DirectFusionError as e:
        assert "\n" not in str(e)
        return
    ts = cap.timestamps()
    assert len(ts) >= 1 and np.all(np.diff(ts) > 0)


# ------------------------------------------------------------------------------------------------
# capture folders: frames.txt and capture.yaml
# ------------------------------------------------------------------------------------------------
@FUZZ
@given(st.data())
def test_parse_frames_txt_on_mutated_index(pristine, data):
    text = data.draw(mutated((pristine.capture / "frames.txt").read_text()))
    try:
        recs = parse_frames_txt(text, "frames.txt")
    except DirectFusionError as e:
        assert "\n" not in str(e)
        return
    assert [r.index for r in recs] == list(range(len(recs)))
    ts = [r.timestamp for r in recs]
    assert all(math.isfinite(t) for t in ts) and all(b > a for a, b in zip(ts, ts[1:]))
    for r in recs:
        assert not Path(r.color).is_absolute() and ".." not in Path(r.color).parts


CAPTURE_KEYS = ["schema", "name", "frames", "rig", "index", "source", "metadata"]


@st.composite
def capture_yaml(draw, base: str):
    if draw(st.booleans()):
        return draw(mutated(base))
    d = yaml.safe_load(base)
    for _ in range(draw(st.integers(1, 3))):
        key = draw(st.sampled_from(CAPTURE_KEYS + ["extra"]))
        if draw(st.booleans()) and key in d:
            del d[key]
        else:
            d[key] = draw(st.one_of(STRUCTS, st.sampled_from(["frames.txt", "rig.yaml", "../rig.yaml", "color",
                                                              "/etc/hostname", "color/000000.png", "nope.txt"])))
    return yaml.safe_dump(d, sort_keys=False)


@FUZZ
@given(st.data())
def test_capture_folder_with_mutated_metadata(scratch, pristine, data):
    folder = scratch / "capture"
    if not folder.exists():
        shutil.copytree(pristine.capture, folder)
    for name in ("capture.yaml", "frames.txt"):
        shutil.copyfile(pristine.capture / name, folder / name)
    which = data.draw(st.sampled_from(["capture.yaml", "frames.txt"]))
    base = (pristine.capture / which).read_text()
    text = data.draw(capture_yaml(base)) if which == "capture.yaml" else data.draw(mutated(base))
    (folder / which).write_text(text, encoding="utf-8", errors="surrogatepass")
    try:
        cap = CaptureFolder(folder)
    except DirectFusionError as e:
        assert "\n" not in str(e)
        return
    assert len(cap) == len(cap.timestamps())
    for i in range(len(cap)):
        try:
            cap.frame(i)
        except DirectFusionError:
            pass

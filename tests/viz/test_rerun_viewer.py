"""``--rerun FILE.rrd``: what the recording holds (checked by Rerun's own ``rrd verify`` / ``rrd print``),
that it is written atomically, and the errors a bad path gives before any work."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from clitools import assert_clean_error, contents, listing, loop_start, rows
from directfusion.fixtures import write_synthetic_capture
from directfusion.frame import Frame
from directfusion.io.trajectory import write_tum
from directfusion.viz import open_viewer

pytest.importorskip("rerun")

FRAMES = 10


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> Path:
    return write_synthetic_capture(loop_start("registered", FRAMES), tmp_path_factory.mktemp("cap") / "room")


def no_temporaries(folder: Path) -> bool:
    return not [p for p in folder.iterdir() if p.name.startswith(".tmp-")]


@pytest.mark.slow
def test_track_recording_has_images_camera_path_and_keyframes(cli, room, tmp_path):
    out, rec = tmp_path / "out", tmp_path / "track.rrd"
    r = cli("track", room, "-o", out, "--rerun", rec)
    assert r.code == 0, r.stderr
    c = contents(rec)
    assert c["/world/camera/image"] == {"Pinhole"}
    assert "Transform3D" in c["/world/camera"]
    assert "EncodedImage" in c["/world/camera/image/color"] and "DepthImage" in c["/world/camera/image/depth"]
    assert "LineStrips3D" in c["/world/path"] and "Points3D" in c["/world/keyframes"]
    assert no_temporaries(tmp_path)


@pytest.mark.slow
def test_fuse_recording_has_the_surfel_map(cli, room, tmp_path):
    out, rec = tmp_path / "out", tmp_path / "sub" / "fuse.rrd"  # its folder is created
    r = cli("fuse", room, "--trajectory", room / "groundtruth.tum", "-o", out, "--rerun", rec, "--max-frames", "6")
    assert r.code == 0, r.stderr
    c = contents(rec)
    assert "Points3D" in c["/world/map"] and "Pinhole" in c["/world/camera/image"]
    assert "EncodedImage" in c["/world/camera/image/color"] and "LineStrips3D" in c["/world/path"]


def test_reconstruct_recording_has_map_image_path_and_pinhole(cli, room, tmp_path):
    """What ``reconstruct ... --rerun out.rrd`` must show (issue 15): Points3D, an image, LineStrips3D, Pinhole."""
    out, rec = tmp_path / "out", tmp_path / "out.rrd"
    r = cli("reconstruct", room, "-o", out, "--rerun", rec)
    assert r.code == 0, r.stderr
    c = contents(rec)
    assert "Points3D" in c["/world/map"] and "Points3D" in c["/world/keyframes"]
    assert "EncodedImage" in c["/world/camera/image/color"] and "DepthImage" in c["/world/camera/image/depth"]
    assert "LineStrips3D" in c["/world/path"] and c["/world/camera/image"] == {"Pinhole"}
    assert "Transform3D" in c["/world/camera"]
    frames = {e: [x.get("frame") for x in rs] for e, rs in rows(rec).items()}
    shown = sorted({int(i) for i in frames["/world/camera"]})  # 30 Hz frames at IMAGE_MAX_HZ (15): every 2nd or so
    assert shown[0] == 0 and len(shown) < FRAMES and all(b - a <= 2 for a, b in zip(shown, shown[1:]))
    assert frames["/world/path"][-1] == str(FRAMES - 1)  # the whole path at the end
    assert frames["/world/map"][-1] == str(FRAMES - 1)  # the final map, after the final optimisation
    assert (out / "trajectory.tum").is_file() and no_temporaries(tmp_path)


@pytest.mark.slow
@pytest.mark.realdata
def test_reconstruct_fr1_rpy_recording_verifies_and_shows_map_image_path_and_pinhole(cli, tmp_path):
    """Issue 15's check: ``reconstruct`` of 60 frames of fr1/rpy with ``--rerun out.rrd``; Rerun's own
    ``rrd verify`` passes and ``rrd print`` shows Points3D, an image, LineStrips3D and Pinhole."""
    from conftest import data_path

    seq = data_path("tum_fr1_rpy")
    out, rec = tmp_path / "out", tmp_path / "out.rrd"
    r = cli("reconstruct", seq, "--rig", "tum-fr1", "--max-frames", "60", "-o", out, "--rerun", rec)
    assert r.code == 0, r.stderr
    c = contents(rec)
    assert "Points3D" in c["/world/map"] and "EncodedImage" in c["/world/camera/image/color"]
    assert "DepthImage" in c["/world/camera/image/depth"] and "LineStrips3D" in c["/world/path"]
    assert c["/world/camera/image"] == {"Pinhole"} and "Transform3D" in c["/world/camera"]
    maps = [x.get("frame") for x in rows(rec)["/world/map"]]
    assert int(maps[0]) < 59 and maps[-1] == "59"  # refreshed during the run (VIEW_MAP_EVERY_S), and the final map
    assert (out / "map.ply").is_file() and no_temporaries(tmp_path)


@pytest.mark.slow
def test_reconstruct_of_a_lap_records_its_loop_closures(cli, tmp_path):
    """End to end (issue 15): ``reconstruct --rerun`` of a synthetic lap that comes back to its start
    closes a loop, and the recording shows it on ``/world/loops`` from the frame it was closed on."""
    import json

    from directfusion.fixtures import SyntheticCapture, TrajectoryConfig
    from directfusion.fixtures.captures import registered_rig
    from directfusion.rig import Rig

    base = registered_rig()
    rig = Rig({"rgb": base.color.scaled(0.5)}, depth_camera="rgb", color_camera="rgb", depth_scale=base.depth_scale,
              name="synthetic 320x240")  # the lap of tests/slam/test_system.py, written as a capture folder
    lap = write_synthetic_capture(SyntheticCapture(seed=0, form="registered", rig=rig, noise=True,
                                                   trajectory=TrajectoryConfig(frames=150, fps=15.0)),
                                  tmp_path / "lap")
    out, rec = tmp_path / "out", tmp_path / "lap.rrd"
    r = cli("reconstruct", lap, "-o", out, "--rerun", rec)
    assert r.code == 0, r.stderr
    stats = json.loads((out / "stats.json").read_text())
    closures = stats["loop_closures"]
    assert closures, "the lap closed no loop"
    c = contents(rec)
    assert "LineStrips3D" in c["/world/loops"]
    logged = sorted(int(x["frame"]) for x in rows(rec)["/world/loops"])
    # one row per closing step (all segments so far), each at a frame after the closure's keyframe
    made = {f["anchor"]: f["index"] for f in stats["frames"] if f["keyframe"]}
    assert 1 <= len(logged) <= len(closures) and logged[-1] <= 149
    assert logged[0] >= min(made[lc["keyframe"]] for lc in closures)


@pytest.mark.slow
def test_the_recording_holds_what_was_logged(room, tmp_path):
    """Frames, poses, a loop closure and the map as given, on the frame timeline."""
    from directfusion.io import open_capture
    from directfusion.io.ply import SurfelCloud

    path = tmp_path / "v.rrd"
    cloud = SurfelCloud(np.random.default_rng(0).random((500, 3), np.float32), np.zeros((500, 3), np.float32),
                        np.full((500, 3), 200, np.uint8), np.full(500, 0.004, np.float32), np.ones(500, np.float32))
    with open_capture(room) as cap, open_viewer(str(path), name="test") as v:
        v.camera(cap.rig)
        for k in range(3):
            f = cap.frame(k)
            T = np.eye(4)
            T[:3, 3] = (0.1 * k, 0.0, 0.0)
            v.frame(f, T, keyframe_id=k if k != 1 else None)
        v.loop_closure(2, np.eye(4), T)
        v.surfels(2, lambda: cloud)
    assert path.stat().st_mode & 0o777 == 0o666 & ~_umask()
    c = contents(path)
    assert "LineStrips3D" in c["/world/loops"] and "Points3D" in c["/world/map"]
    frames = {e: [r.get("frame") for r in rs] for e, rs in rows(path).items()}  # None: static
    assert frames["/world/camera"] == ["0", "2"]  # frame 1 (33 ms after 0, no keyframe): not shown at 15 Hz
    assert sorted(set(frames["/world/keyframes"])) == ["0", "2"]  # frame 1 made no keyframe
    assert frames["/world/map"] == ["2"] and frames["/world/loops"] == ["2"]
    assert all("log_time" not in r for rs in rows(path).values() for r in rs)  # the frame timeline only


def _umask() -> int:
    import os

    m = os.umask(0o022)
    os.umask(m)
    return m


@pytest.mark.parametrize("stop", [KeyboardInterrupt, RuntimeError])
def test_an_interrupted_run_leaves_no_file(room, tmp_path, stop):
    from directfusion.io import open_capture

    path = tmp_path / "run.rrd"
    with pytest.raises(stop):
        with open_capture(room) as cap, open_viewer(str(path)) as v:
            v.camera(cap.rig)
            v.frame(cap.frame(0), np.eye(4))
            assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".tmp-") and "-run.rrd." in p.name]  # being written
            raise stop()
    assert listing(tmp_path) == []


@pytest.mark.parametrize("target, needle", [
    ("out.txt", "expects a .rrd file or 'spawn'"),
    ("afile/x.rrd", "cannot create folder"),
    ("/proc/x.rrd", "cannot write the Rerun recording here"),
])
def test_bad_rerun_path_is_one_line_before_any_work(cli, room, tmp_path, target, needle):
    (tmp_path / "afile").write_text("a file, not a folder\n")
    target = target if target.startswith("/") else str(tmp_path / target)
    out = tmp_path / "out"
    r = cli("track", room, "-o", out, "--rerun", target)
    assert_clean_error(r, needle)
    assert not out.exists()  # refused before the output folder was made


def test_reconstruct_refuses_a_bad_rerun_path_before_any_work(cli, room, tmp_path):
    out = tmp_path / "out"
    assert_clean_error(cli("reconstruct", room, "-o", out, "--rerun", tmp_path / "out.txt"), "expects a .rrd file")
    assert not out.exists()


def test_reconstruct_records_one_capture_only(cli, room, tmp_path):
    r = cli("reconstruct", room, room, "-o", tmp_path / "out", "--rerun", tmp_path / "x.rrd")
    assert r.code == 2 and "--rerun" in r.stderr and "one capture" in r.stderr
    assert listing(tmp_path) == []


def test_an_input_is_never_the_recording(cli, room, tmp_path):
    r = cli("fuse", room, "--trajectory", room / "groundtruth.tum", "-o", tmp_path / "o", "--rerun", room / "x.rrd")
    assert_clean_error(r, "inside the input folder")
    assert not (room / "x.rrd").exists()


@pytest.mark.slow
def test_without_rerun_nothing_imports_it(room, tmp_path):
    """The null viewer: a pipeline run without ``--rerun`` never loads the SDK."""
    code = (
        "import sys\n"
        "from directfusion.cli.app import main\n"
        f"code = main(['track', {str(room)!r}, '-o', {str(tmp_path / 'o')!r}, '--max-frames', '2'])\n"
        "print(code, 'rerun' in sys.modules)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={"DIRECTFUSION_NO_PROGRESS": "1", "PATH": "/usr/bin:/bin"})
    assert res.stdout.split()[-2:] == ["0", "False"], res.stdout + res.stderr


def test_null_viewer_takes_every_call():
    v = open_viewer(None)
    with v:
        v.frame(Frame(0, 0.0, np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2), np.uint16), 0.001), np.eye(4), 0)
        v.loop_closure(0, np.eye(4), np.eye(4))
        v.correct(0, {0: np.eye(4)}, {})
        v.surfels(0, lambda: pytest.fail("the null viewer exports nothing"))


def test_the_rerun_command_is_installed_beside_python():
    """``pip install -e .`` puts Rerun's viewer and CLI in the environment: ``.venv/bin/rerun``."""
    exe = Path(sys.executable).parent / "rerun"
    assert exe.is_file(), exe
    res = subprocess.run([str(exe), "--version"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and "rerun" in res.stdout, res.stdout + res.stderr


def test_a_big_map_is_thinned_evenly_with_wider_discs():
    from directfusion.viz.rerun_viewer import thin_cloud

    rng = np.random.default_rng(1)
    pos, col, rad = rng.random((1000, 3), np.float32), rng.integers(0, 255, (1000, 3), np.uint8), np.full(1000, 0.004, np.float32)
    p, c, r = thin_cloud(pos, col, rad, max_points=1000)
    assert p is pos and c is col and r is rad  # small enough: as it is
    p, c, r = thin_cloud(pos, col, rad, max_points=300)  # every 4th: 250 points, radii x2
    assert len(p) == len(c) == len(r) == 250 and np.array_equal(p, pos[::4]) and np.array_equal(c, col[::4])
    np.testing.assert_allclose(r, 0.008)
    assert np.isclose((r ** 2).sum(), (rad ** 2).sum())  # the same disc area in all


def test_frames_are_shown_at_most_image_max_hz_and_every_keyframe(room, tmp_path):
    """IMAGE_MAX_HZ = 15: a frame less than 3/4 of 1/15 s after the last one shown is left out,
    unless it made a keyframe; every frame still joins the path."""
    from directfusion.io import open_capture
    from directfusion.viz.rerun_viewer import IMAGE_MAX_HZ

    assert IMAGE_MAX_HZ == 15.0
    path = tmp_path / "hz.rrd"
    stamps = [(0.0, None), (0.02, 1), (0.04, None), (0.09, None), (0.12, None), (0.16, None)]  # kf at 0.02
    with open_capture(room) as cap, open_viewer(str(path)) as v:
        v.camera(cap.rig)
        f0 = cap.frame(0)
        for i, (t, kf) in enumerate(stamps):
            v.frame(Frame(i, t, f0.color, f0.depth, f0.depth_scale), np.eye(4), kf)
    frames = {e: [r.get("frame") for r in rs] for e, rs in rows(path).items()}
    assert frames["/world/camera"] == ["0", "1", "3", "5"]  # 2: 20 ms after 1; 4: 30 ms after 3
    assert frames["/world/path"][-1] == "5"

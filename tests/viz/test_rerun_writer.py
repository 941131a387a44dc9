"""The Rerun writer process (:mod:`directfusion.viz.rerun_writer`): what it is sent ends up in the
recording (Rerun's own ``rrd verify`` / ``rrd print``), input that stops without ``end`` leaves no
file, a bad message is one line on stderr; pandas is never loaded in it."""

from __future__ import annotations

import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from clitools import contents
from directfusion.viz import rerun_writer

pytest.importorskip("rerun")

WRITER = rerun_writer.__file__


def run_writer(messages: list[tuple], *args: str | Path, probe: bool = False) -> subprocess.CompletedProcess:
    """The writer as the viewer runs it, fed ``messages``; ``probe``: run ``main`` in a small
    script instead that prints its exit code and whether pandas was imported."""
    data = b"".join(pickle.dumps(m, protocol=pickle.HIGHEST_PROTOCOL) for m in messages)
    if probe:
        code = ("import runpy, sys\n"
                f"m = runpy.run_path({WRITER!r})\n"
                "code = m['main'](sys.argv[1:])\n"
                "print(code, 'pandas' in sys.modules)\n")
        cmd = [sys.executable, "-c", code, *map(str, args)]
    else:
        cmd = [sys.executable, "-P", WRITER, *map(str, args)]
    return subprocess.run(cmd, input=data, capture_output=True, timeout=120)


def frame_messages() -> list[tuple]:
    K = np.array([[260.0, 0.0, 160.0], [0.0, 260.0, 120.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    import cv2

    ok, jpg = cv2.imencode(".jpg", np.full((240, 320, 3), 128, np.uint8))
    rng = np.random.default_rng(0)
    return [("camera", K, 320, 240),
            ("frame", 0, 0.0, T, jpg.tobytes(), np.full((240, 320), 5000, np.uint16), 5000.0),
            ("path", 0, 0.0, np.zeros((2, 3), np.float32), np.zeros((1, 3), np.float32)),
            ("loops", 0, 0.0, [np.zeros((2, 3), np.float32)]),
            ("map", 0, 0.0, rng.random((100, 3), dtype=np.float32), np.full((100, 3), 200, np.uint8),
             np.full(100, 0.004, np.float32))]


def test_the_writer_records_what_it_is_sent_without_pandas(tmp_path):
    path = tmp_path / "w.rrd"
    r = run_writer([*frame_messages(), ("end",)], "test", path, probe=True)
    assert r.returncode == 0 and r.stdout.split() == [b"0", b"False"], r.stdout + r.stderr
    c = contents(path)
    assert c["/world/camera/image"] == {"Pinhole"} and "Transform3D" in c["/world/camera"]
    assert "EncodedImage" in c["/world/camera/image/color"] and "DepthImage" in c["/world/camera/image/depth"]
    assert "LineStrips3D" in c["/world/path"] and "Points3D" in c["/world/keyframes"]
    assert "LineStrips3D" in c["/world/loops"] and "Points3D" in c["/world/map"]


def test_input_that_stops_without_end_leaves_no_file(tmp_path):
    path = tmp_path / "w.rrd"
    r = run_writer(frame_messages(), "test", path)
    assert r.returncode == 1, r.stderr
    assert not path.exists()


def test_a_bad_message_is_one_line_and_no_file(tmp_path):
    path = tmp_path / "w.rrd"
    r = run_writer([("no such kind", 1), ("end",)], "test", path)
    assert r.returncode == 2 and len(r.stderr.decode().strip().splitlines()) == 1, r.stderr
    assert not path.exists()

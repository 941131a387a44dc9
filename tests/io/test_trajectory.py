"""TUM trajectory files: round trip, against evo's reader, every malformed line, fuzzing."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from conftest import data_path
from directfusion.errors import DirectFusionError, TrajectoryError
from directfusion.geometry import make_T
from directfusion.io.trajectory import Trajectory, format_tum, parse_tum, read_tum, write_tum


def random_traj(n=50, seed=0):
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=seed).as_matrix()
    return Trajectory(1305031102.0 + np.cumsum(rng.uniform(0.01, 0.05, n)), make_T(R, rng.normal(size=(n, 3))))


def test_round_trip(tmp_path):
    traj = random_traj()
    write_tum(tmp_path / "t.txt", traj, header="estimated by a test\nsecond line")
    text = (tmp_path / "t.txt").read_text()
    assert text.startswith("# estimated by a test\n# second line\n")
    back = read_tum(tmp_path / "t.txt")
    np.testing.assert_allclose(back.timestamps, traj.timestamps, atol=1e-6)
    np.testing.assert_allclose(back.poses, traj.poses, atol=1e-8)
    assert [p.name for p in tmp_path.iterdir()] == ["t.txt"]
    # columns: timestamp tx ty tz qx qy qz qw with qw >= 0
    cols = np.array(text.splitlines()[2].split(), float)
    q = Rotation.from_matrix(traj.poses[0, :3, :3]).as_quat()
    q *= np.sign(q[3])
    np.testing.assert_allclose(cols[4:], q, atol=1e-9)
    np.testing.assert_allclose(cols[1:4], traj.poses[0, :3, 3], atol=1e-9)


@pytest.mark.realdata
def test_reads_like_evo():
    from evo.tools import file_interface

    path = data_path("evo_tum_trajectories", "test", "data", "freiburg1_xyz-groundtruth.txt")
    ours = read_tum(path)
    theirs = file_interface.read_tum_trajectory_file(str(path))
    assert len(ours) == theirs.num_poses == 3000
    np.testing.assert_array_equal(ours.timestamps, theirs.timestamps)
    np.testing.assert_allclose(ours.poses, np.array(theirs.poses_se3), atol=1e-12)


def test_quaternions_close_to_unit_are_normalised_and_lookup():
    traj = parse_tum("1.0 0 0 0 0 0 0 1.0005\n2.0 1 2 3 0 0 0.7071068 0.7071068\n")
    np.testing.assert_allclose(traj.poses[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(traj.poses[1][:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-6)
    assert traj.lookup(1.01) is traj.poses[0] or np.array_equal(traj.lookup(1.01), traj.poses[0])
    assert np.array_equal(traj.lookup(1.99), traj.poses[1])
    assert traj.lookup(1.5) is None and traj.lookup(5.0) is None
    assert parse_tum("1,0,0,0,0,0,0,1\n").positions.shape == (1, 3)  # comma separated is accepted


@pytest.mark.parametrize(
    "text,msg",
    [
        ("1.0 a 0 0 0 0 0 1\n", "line 1: not a number"),
        ("1.0 0 0 0 0 0 1\n", "line 1: expected 8 values 'timestamp tx ty tz qx qy qz qw', got 7"),
        ("1.0 0 0 0 0 0 0 1 9\n", "got 9"),
        ("# ok\n1.0 nan 0 0 0 0 0 1\n", "line 2: NaN or infinite value"),
        ("1.0 0 0 0 0 0 0 1.01\n", "line 1: quaternion norm 1.01 is not 1"),
        ("1.0 0 0 0 0 0 0 0\n", "quaternion norm 0"),
        ("2.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n", "line 2: timestamp 1.0 is not after the previous one 2.0"),
    ],
)
def test_malformed_lines(text, msg):
    with pytest.raises(TrajectoryError, match=msg.replace("(", r"\(")) as e:
        parse_tum(text, "est.txt")
    assert str(e.value).startswith("est.txt: ")


def test_file_errors(tmp_path):
    with pytest.raises(TrajectoryError, match="trajectory file not found"):
        read_tum(tmp_path / "none.txt")
    (tmp_path / "empty.txt").write_text("# nothing\n")
    with pytest.raises(TrajectoryError, match="holds no poses"):
        read_tum(tmp_path / "empty.txt")
    (tmp_path / "bin.txt").write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(TrajectoryError, match="cannot read trajectory file"):
        read_tum(tmp_path / "bin.txt")
    with pytest.raises(TrajectoryError, match="3 timestamps but 2 poses"):
        Trajectory(np.arange(3.0), np.stack([np.eye(4)] * 2))
    assert format_tum(Trajectory(np.zeros(0), np.zeros((0, 4, 4)))) == "\n"


number = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers(-3, 3).map(str),
                   st.sampled_from(["0", "1", "0.7071068", "-0", "1e-3", "x", "", "#", ","]))


@pytest.mark.slow
@settings(max_examples=400, deadline=None)
@given(st.lists(st.lists(number, min_size=0, max_size=10).map(" ".join), max_size=6).map("\n".join))
def test_fuzz_parse_tum(text):
    try:
        traj = parse_tum(text, "fuzz.txt")
    except DirectFusionError as e:
        assert isinstance(e, TrajectoryError) and "\n" not in str(e)
        return
    assert np.all(np.isfinite(traj.poses)) and np.all(np.diff(traj.timestamps) > 0)
    R = traj.poses[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3), st.floats(-1e3, 1e3)), min_size=1, max_size=5),
       st.integers(0, 2**31))
def test_fuzz_write_read_round_trip(tmp_path_factory, positions, seed):
    n = len(positions)
    R = Rotation.random(n, random_state=seed % 1000).as_matrix().reshape(n, 3, 3)
    traj = Trajectory(np.arange(n) * 0.5 + 1e9, make_T(R, np.array(positions)))
    back = parse_tum(format_tum(traj))
    np.testing.assert_allclose(back.poses[:, :3, 3], traj.poses[:, :3, 3], atol=1e-8)
    np.testing.assert_allclose(back.poses[:, :3, :3], R, atol=1e-8)

"""Trajectory formats: exact round trips, malformed lines, and agreement with evo."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from evo.tools import file_interface
from scipy.spatial.transform import Rotation

from slam.errors import TrajectoryFormatError
from slam.io.trajectory import (
    format_tum,
    pose_to_tum,
    read_kitti,
    read_log,
    read_tum,
    write_kitti,
    write_log,
    write_tum,
)
from slam.types import Trajectory


def _random_trajectory(n: int = 25, seed: int = 3, rate_hz: float | None = None) -> Trajectory:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    poses[:, :3, 3] = rng.normal(scale=3.0, size=(n, 3))
    if rate_hz is None:
        stamps = 1305031102.175304 + np.cumsum(rng.uniform(0.01, 0.05, size=n))
    else:
        stamps = np.arange(n) / rate_hz
    return Trajectory(stamps, poses)


# -- round trips ------------------------------------------------------------------------------
def test_tum_round_trip():
    original = _random_trajectory()
    buffer = io.StringIO()
    write_tum(original, buffer)
    back = read_tum(io.StringIO(buffer.getvalue()))
    np.testing.assert_array_equal(back.timestamps, original.timestamps)
    np.testing.assert_array_equal(back.positions, original.positions)
    np.testing.assert_allclose(back.poses, original.poses, rtol=0, atol=1e-12)
    # and once more through the file format: the second trip is exact
    again = read_tum(io.StringIO(format_tum(back)))
    np.testing.assert_allclose(again.poses, back.poses, rtol=0, atol=1e-15)


def test_tum_round_trip_through_a_file(tmp_path):
    original = _random_trajectory(n=5)
    path = tmp_path / "out" / "trajectory.tum"
    write_tum(original, path)
    assert path.read_text().startswith("# timestamp tx ty tz qx qy qz qw\n")
    assert list(path.parent.iterdir()) == [path]  # the atomic temp file is gone
    np.testing.assert_allclose(read_tum(path).poses, original.poses, rtol=0, atol=1e-12)


def test_kitti_round_trip_with_and_without_times():
    original = _random_trajectory()
    poses, times = io.StringIO(), io.StringIO()
    write_kitti(original, poses, times)
    back = read_kitti(io.StringIO(poses.getvalue()), io.StringIO(times.getvalue()))
    np.testing.assert_array_equal(back.poses, original.poses)  # exact: matrices are written
    np.testing.assert_array_equal(back.timestamps, original.timestamps)
    no_times = read_kitti(io.StringIO(poses.getvalue()))
    np.testing.assert_array_equal(no_times.timestamps, np.arange(len(original), dtype=float))
    np.testing.assert_array_equal(no_times.poses, original.poses)


def test_log_round_trip():
    original = _random_trajectory(rate_hz=30.0)
    buffer = io.StringIO()
    write_log(original, buffer)
    back = read_log(io.StringIO(buffer.getvalue()))
    np.testing.assert_array_equal(back.poses, original.poses)
    np.testing.assert_allclose(back.timestamps, original.timestamps, rtol=0, atol=1e-12)
    at_10hz = read_log(io.StringIO(buffer.getvalue()), rate_hz=10.0)
    np.testing.assert_allclose(at_10hz.timestamps, np.arange(len(original)) / 10.0)


def test_pose_to_tum_gives_a_non_negative_qw():
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_quat([0.1, 0.2, 0.3, -0.9]).as_matrix()
    assert pose_to_tum(pose)[6] > 0


def test_unnormalised_quaternion_is_normalised():
    trajectory = read_tum(io.StringIO("0.0 1 2 3 0 0 0 2\n1.0 0 0 0 0 0 3 0\n"))
    expected = np.eye(4)
    expected[:3, 3] = [1, 2, 3]
    np.testing.assert_allclose(trajectory.poses[0], expected, atol=1e-15)
    # qz = 3: a half turn about z
    np.testing.assert_allclose(trajectory.poses[1][:3, :3], np.diag([-1.0, -1, 1]), atol=1e-15)


# -- malformed input --------------------------------------------------------------------------
TUM_OK = "# timestamp tx ty tz qx qy qz qw\n0.0 0 0 0 0 0 0 1\n"


@pytest.mark.parametrize(
    "bad_line, message",
    [
        ("0.1 0 0 0 0 0 1", "expected 8 numbers"),
        ("0.1 0 0 0 0 0 0 1 5", "expected 8 numbers"),
        ("0.1 0 0 zero 0 0 0 1", "not a number"),
        ("0.1 0 0 nan 0 0 0 1", "NaN or infinite"),
        ("0.1 0 0 0 0 0 0 inf", "NaN or infinite"),
        ("0.1 0 0 0 0 0 0 0", "zero-length quaternion"),
    ],
)
def test_malformed_tum_line(bad_line, message):
    stream = io.StringIO(TUM_OK + "\n" + bad_line + "\n")
    with pytest.raises(TrajectoryFormatError, match=message) as err:
        read_tum(stream)
    assert "<stream>:4:" in str(err.value)  # the line number, counting comment and blank lines


def test_malformed_tum_file_names_the_file(tmp_path):
    path = tmp_path / "groundtruth.txt"
    path.write_text(TUM_OK + "0.1 0 0 0\n")
    with pytest.raises(TrajectoryFormatError, match=f"{path}:3: expected 8 numbers"):
        read_tum(path)


def test_missing_trajectory_file(tmp_path):
    with pytest.raises(TrajectoryFormatError, match="file not found"):
        read_tum(tmp_path / "nope.txt")


@pytest.mark.parametrize(
    "bad_line, message",
    [("1 0 0 0 0 1 0 0 0 0 1", "expected 12 numbers"), ("1 0 0 0 0 1 0 0 0 0 1 x", "not a number"),
     ("1 0 0 0 0 1 0 0 0 0 1 nan", "NaN")],
)
def test_malformed_kitti_line(bad_line, message):
    good = "1 0 0 0 0 1 0 0 0 0 1 0\n"
    with pytest.raises(TrajectoryFormatError, match=message) as err:
        read_kitti(io.StringIO(good + good + bad_line + "\n"))
    assert ":3:" in str(err.value)


def test_kitti_times_of_another_length():
    good = "1 0 0 0 0 1 0 0 0 0 1 0\n"
    with pytest.raises(TrajectoryFormatError, match="2 timestamps but the poses file 3 poses"):
        read_kitti(io.StringIO(good * 3), io.StringIO("0.0\n0.1\n"))
    with pytest.raises(TrajectoryFormatError, match=":2: expected 1 numbers"):
        read_kitti(io.StringIO(good * 2), io.StringIO("0.0\n0.1 0.2\n"))


def _log_text(n: int = 3) -> list[str]:
    buffer = io.StringIO()
    write_log(_random_trajectory(n=n, rate_hz=30.0), buffer)
    return buffer.getvalue().splitlines()


def test_log_not_a_multiple_of_5_lines():
    lines = _log_text(3)[:-2]  # the last frame has 2 of its 4 matrix rows
    with pytest.raises(TrajectoryFormatError, match="not a multiple of 5") as err:
        read_log(io.StringIO("\n".join(lines) + "\n"))
    assert "<stream>:11:" in str(err.value) and "2 of 4 matrix rows" in str(err.value)


def test_log_missing_row_in_the_middle():
    lines = _log_text(3)
    del lines[7]  # frame 1 loses a row: its block swallows the next header
    with pytest.raises(TrajectoryFormatError, match="expected 4 numbers") as err:
        read_log(io.StringIO("\n".join(lines) + "\n"))
    assert "<stream>:10:" in str(err.value)


@pytest.mark.parametrize(
    "index, replacement, message",
    [(5, "1 1", "expected a frame header"), (5, "a b c", "expected a frame header"),
     (2, "0 1 0 x", "not a number"), (4, "0 0 0.5 1", "last matrix row must be '0 0 0 1'"),
     (3, "0 0 1", "expected 4 numbers")],
)
def test_malformed_log_line(index, replacement, message):
    lines = _log_text(2)
    lines[index] = replacement
    with pytest.raises(TrajectoryFormatError, match=message) as err:
        read_log(io.StringIO("\n".join(lines) + "\n"))
    assert f"<stream>:{index + 1}:" in str(err.value)


# -- evo agrees -------------------------------------------------------------------------------
def test_read_tum_matches_evo_on_fr2_desk(data_dir: Path):
    path = data_dir / "tum_fr2_desk_gt_only" / "groundtruth.txt"
    ours = read_tum(path)
    theirs = file_interface.read_tum_trajectory_file(str(path))
    assert len(ours) == theirs.num_poses == 20957
    np.testing.assert_array_equal(ours.timestamps, theirs.timestamps)
    np.testing.assert_array_equal(ours.positions, theirs.positions_xyz)
    # quaternions: ours from the rotation matrix (qw >= 0), evo's as written (w first)
    ours_q = np.array([pose_to_tum(p)[3:] for p in ours.poses])
    theirs_q = theirs.orientations_quat_wxyz[:, [1, 2, 3, 0]]
    theirs_q = theirs_q / np.linalg.norm(theirs_q, axis=1, keepdims=True)
    theirs_q[theirs_q[:, 3] < 0] *= -1
    np.testing.assert_allclose(ours_q, theirs_q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ours.poses, np.array(theirs.poses_se3), rtol=0, atol=1e-12)


def test_evo_reads_what_write_tum_writes(tmp_path):
    original = _random_trajectory(n=40)
    path = tmp_path / "estimate.tum"
    write_tum(original, path)
    theirs = file_interface.read_tum_trajectory_file(str(path))
    np.testing.assert_array_equal(theirs.timestamps, original.timestamps)
    np.testing.assert_array_equal(theirs.positions_xyz, original.positions)
    np.testing.assert_allclose(np.array(theirs.poses_se3), original.poses, rtol=0, atol=1e-12)


def test_poses_within_interpolates_only_between_close_samples():
    from slam.io.trajectory import poses_within

    stamps = np.array([0.0, 0.01, 0.02, 0.5, 0.51])  # a 0.48 s gap in the middle
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, 0, 3] = [0.0, 1.0, 2.0, 3.0, 4.0]
    found, out = poses_within(stamps, poses, np.array([-0.001, 0.005, 0.01, 0.2, 0.505, 0.6]), 0.02)
    assert found.tolist() == [1, 2, 4]  # before the start, inside the gap and after the end: none
    np.testing.assert_allclose(out[:, 0, 3], [0.5, 1.0, 3.5])

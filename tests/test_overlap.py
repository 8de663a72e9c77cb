"""view_overlap / view_angle_deg on analytic scenes: planes in front of known cameras."""

import numpy as np
import pytest

from slam.eval.overlap import view_angle_deg, view_overlap
from slam.types import Intrinsics

K = Intrinsics(width=640, height=480, fx=525.0, fy=525.0, cx=319.5, cy=239.5)


def _plane(z: float) -> np.ndarray:
    return np.full((K.height, K.width), z, np.float32)


def _yaw(deg: float) -> np.ndarray:
    """Camera rotated about its own y (down) axis: turning right for positive degrees."""
    a = np.radians(deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    return T


def test_identical_frames_overlap_fully():
    depth = _plane(2.0)
    assert view_overlap(depth, np.eye(4), np.eye(4), K, depth_j=depth) == pytest.approx(1.0)


def test_camera_turned_around_sees_nothing():
    depth = _plane(2.0)
    assert view_overlap(depth, np.eye(4), _yaw(180.0), K) == 0.0
    assert view_overlap(depth, np.eye(4), _yaw(180.0), K, depth_j=depth) == 0.0


@pytest.mark.parametrize("shift", [0.25, 0.55, 0.9])  # no pixel lands exactly on .5
def test_sideways_shift_gives_the_expected_fraction(shift):
    z, stride = 2.0, 4
    T_j = np.eye(4)
    T_j[0, 3] = shift  # camera j moved right: the plane moves left by fx * shift / z pixels
    expected_cols = np.arange(stride // 2, K.width, stride)
    landed = np.rint(expected_cols - K.fx * shift / z)
    expected = float(np.mean((landed >= 0) & (landed <= K.width - 1)))
    got = view_overlap(_plane(z), np.eye(4), T_j, K, depth_j=_plane(z), stride=stride)
    assert got == pytest.approx(expected, abs=1e-9)
    assert got == pytest.approx(1.0 - K.fx * shift / z / K.width, abs=0.01)


def test_occluded_points_do_not_count_with_depth_j():
    depth_i = _plane(2.0)
    occluder = _plane(1.0)  # camera j sees something much nearer at every pixel
    assert view_overlap(depth_i, np.eye(4), np.eye(4), K, depth_j=occluder) == 0.0
    assert view_overlap(depth_i, np.eye(4), np.eye(4), K) == pytest.approx(1.0)


def test_depth_tolerance_is_relative():
    depth_i = _plane(4.0)
    assert view_overlap(depth_i, np.eye(4), np.eye(4), K, depth_j=_plane(3.7), depth_tolerance=0.1) == 1.0
    assert view_overlap(depth_i, np.eye(4), np.eye(4), K, depth_j=_plane(3.5), depth_tolerance=0.1) == 0.0


def test_holes_in_either_frame_are_handled():
    depth_i = _plane(2.0)
    depth_i[:, : K.width // 2] = 0.0  # left half invalid: not counted at all
    depth_i[0, -1] = np.nan
    depth_j = _plane(2.0)
    depth_j[K.height // 2 :, :] = 0.0  # a hole in j: those points are not confirmed
    got = view_overlap(depth_i, np.eye(4), np.eye(4), K, depth_j=depth_j)
    assert got == pytest.approx(0.5, abs=0.01)
    assert view_overlap(np.zeros((K.height, K.width)), np.eye(4), np.eye(4), K) == 0.0


def test_pure_rotation_matches_field_of_view():
    # turning right by half the horizontal field of view keeps about half of the picture
    half_fov = np.degrees(np.arctan(K.width / 2 / K.fx))
    got = view_overlap(_plane(3.0), np.eye(4), _yaw(half_fov), K, stride=2)
    assert 0.4 < got < 0.6


def test_shape_mismatch_raises():
    with pytest.raises(ValueError, match="intrinsics"):
        view_overlap(np.ones((10, 10)), np.eye(4), np.eye(4), K)
    with pytest.raises(ValueError, match="depth_j"):
        view_overlap(_plane(1.0), np.eye(4), np.eye(4), K, depth_j=np.ones((10, 10)))


def test_view_angle():
    assert view_angle_deg(np.eye(4), np.eye(4)) == pytest.approx(0.0, abs=1e-6)
    assert view_angle_deg(np.eye(4), _yaw(180.0)) == pytest.approx(180.0)
    assert view_angle_deg(np.eye(4), _yaw(-40.0)) == pytest.approx(40.0)

"""TUM RGB-D reader: the real fr1 sequences in the test data, options, and every bad input."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from slam.config import DatasetConfig
from slam.errors import DatasetError
from slam.io import open_dataset
from slam.types import Intrinsics

FR1 = Intrinsics(640, 480, 517.3, 516.5, 318.6, 255.3)  # TUM's published fr1 calibration


@pytest.fixture(scope="module")
def rpy(data_dir: Path):
    return open_dataset(data_dir / "tum_fr1_rpy")


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines()


def _drop_depth(root: Path, frames: list[int]) -> None:
    """Remove the depth images of the given frames (and their depth.txt lines)."""
    header = [line for line in _lines(root / "depth.txt") if line.startswith("#")]
    entries = [line for line in _lines(root / "depth.txt") if not line.startswith("#")]
    for k in frames:
        (root / entries[k].split()[1]).unlink()
    kept = [e for k, e in enumerate(entries) if k not in frames]
    (root / "depth.txt").write_text("\n".join(header + kept) + "\n")


def _color_path(root: Path, k: int) -> Path:
    entries = [line for line in _lines(root / "rgb.txt") if not line.startswith("#")]
    return root / entries[k].split()[1]


def _depth_path(root: Path, k: int) -> Path:
    entries = [line for line in _lines(root / "depth.txt") if not line.startswith("#")]
    return root / entries[k].split()[1]


# -- the real data ----------------------------------------------------------------------------
def test_fr1_rpy_frames_intrinsics_and_ground_truth(rpy):
    assert rpy.layout == "tum"
    assert len(rpy) == 331
    assert (rpy.intrinsics.width, rpy.intrinsics.height) == (640, 480)
    assert rpy.intrinsics == FR1
    assert rpy.has_ground_truth.sum() >= 329
    assert np.all(np.diff(rpy.timestamps) > 0)
    assert 14.0 < rpy.rate_hz < 16.0  # the subset keeps every 2nd frame of 30 Hz
    poses = rpy.frame_poses[rpy.has_ground_truth]
    np.testing.assert_allclose(poses[:, 3, :], np.tile([0, 0, 0, 1.0], (len(poses), 1)))


@pytest.fixture(scope="module")
def rpy_raw(data_dir: Path):
    return open_dataset(data_dir / "tum_fr1_rpy", DatasetConfig(undistort=False))


def test_fr1_rpy_depth_in_metres_and_rgb_order(rpy_raw):
    rpy = rpy_raw
    frame = rpy[100]
    assert frame.index == 100 and frame.timestamp == rpy.timestamps[100]
    assert frame.depth.dtype == np.float32 and frame.depth.shape == (480, 640)
    valid = frame.depth[frame.depth > 0]
    assert 0.5 < float(np.median(valid)) < 4.0
    raw = cv2.imread(str(rpy.records[100].depth_path), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(frame.depth, raw / 5000.0, atol=1e-6)
    assert frame.rgb.dtype == np.uint8 and frame.rgb.shape == (480, 640, 3)
    bgr = cv2.imread(str(rpy.records[100].color_path), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(frame.rgb, bgr[:, :, ::-1])
    assert not np.array_equal(frame.rgb[:, :, 0], frame.rgb[:, :, 2])  # so the order matters


def test_fr1_frames_are_undistorted_by_default(rpy, rpy_raw):
    assert rpy.distortion is not None and rpy.distortion[0] == pytest.approx(0.2624)
    raw, undistorted = rpy_raw[100], rpy[100]
    k = rpy.intrinsics.matrix
    expected = cv2.undistort(raw.rgb, k, np.array(rpy.distortion), None, k)
    # Same K before and after: only the lens model changes. Borders differ by interpolation.
    inner = (slice(40, -40), slice(40, -40))
    diff = np.abs(undistorted.rgb[inner].astype(int) - expected[inner].astype(int))
    assert np.mean(diff) < 2.0
    assert np.mean(np.abs(undistorted.rgb[inner].astype(int) - raw.rgb[inner].astype(int))) > 5.0
    # Depth is resampled by nearest neighbour: every undistorted value is a raw value.
    values = set(np.unique(raw.depth).tolist())
    assert set(np.unique(undistorted.depth).tolist()) <= values


def test_fr3_has_no_distortion(data_dir):
    ds = open_dataset(data_dir / "tum_fr3_cabinet_keyframes")
    assert ds.distortion is None


def test_fr1_xyz_two_frames(data_dir):
    ds = open_dataset(data_dir / "tum_fr1_xyz_2frames")
    assert len(ds) == 2
    assert ds.intrinsics == FR1
    assert ds.has_ground_truth.all()
    assert [f.index for f in ds] == [0, 1]


# -- options ----------------------------------------------------------------------------------
def test_stride_first_last(data_dir, rpy):
    root = data_dir / "tum_fr1_rpy"
    strided = open_dataset(root, DatasetConfig(stride=10))
    assert len(strided) == 34
    np.testing.assert_array_equal(strided.timestamps, rpy.timestamps[::10])
    window = open_dataset(root, DatasetConfig(first=5, last=14))
    assert len(window) == 10
    np.testing.assert_array_equal(window.timestamps, rpy.timestamps[5:15])
    assert window[0].timestamp == rpy.timestamps[5]
    np.testing.assert_array_equal(window.frame_poses, rpy.frame_poses[5:15])
    combined = open_dataset(root, DatasetConfig(first=300, last=1000, stride=7))
    np.testing.assert_array_equal(combined.timestamps, rpy.timestamps[300::7])
    with pytest.raises(DatasetError, match="first=400"):
        open_dataset(root, DatasetConfig(first=400))


def test_max_depth(data_dir, rpy):
    limited = open_dataset(data_dir / "tum_fr1_rpy", DatasetConfig(max_depth=1.0, last=0))
    full, cut = rpy[0].depth, limited[0].depth
    assert cut.max() <= 1.0
    assert (full > 1.0).sum() > 1000  # the limit removed something
    np.testing.assert_array_equal(cut[full <= 1.0], full[full <= 1.0])
    assert np.all(cut[full > 1.0] == 0)


# -- missing, empty and unknown folders ------------------------------------------------------
def test_missing_folder(tmp_path):
    with pytest.raises(DatasetError, match="no such folder") as err:
        open_dataset(tmp_path / "nowhere")
    assert str(tmp_path / "nowhere") in str(err.value)


def test_a_file_is_not_a_folder(tmp_path):
    (tmp_path / "rgb.txt").write_text("")
    with pytest.raises(DatasetError, match="is a file"):
        open_dataset(tmp_path / "rgb.txt")


def test_empty_folder(tmp_path):
    with pytest.raises(DatasetError, match="empty") as err:
        open_dataset(tmp_path)
    assert "rgb.txt" in str(err.value)


def test_unknown_layout_shows_expected_trees(tmp_path):
    (tmp_path / "notes.md").write_text("hello")
    (tmp_path / "pictures").mkdir()
    with pytest.raises(DatasetError, match="no known dataset layout") as err:
        open_dataset(tmp_path)
    message = str(err.value)
    for tree in ("[tum]", "rgb.txt", "[icl_nuim]", "associations.txt", "[seven_scenes]",
                 "frame-000000.pose.txt", "[redwood]", "camera_intrinsic.json", "[generic]",
                 "intrinsics.json"):
        assert tree in message


def test_forcing_an_unknown_format(tiny_dataset):
    root, _ = tiny_dataset("tum")
    with pytest.raises(DatasetError, match="unknown format 'kinect'"):
        open_dataset(root, DatasetConfig(format="kinect"))


# -- colour without depth, unreadable images ---------------------------------------------------
def test_colour_without_depth_is_skipped_and_counted(tiny_dataset):
    root, scene = tiny_dataset("tum", n=30)
    _drop_depth(root, [4, 17])
    ds = open_dataset(root)
    assert len(ds) == 28
    assert ds.report.skipped == {"colour without depth": 2}
    assert any("has no depth" in p for p in ds.report.problems)
    # the frames after a dropped one keep their own depth (not shifted by one)
    np.testing.assert_allclose(ds[4].depth, scene.depth[5], atol=1e-6)


def test_colour_without_depth_above_threshold_is_an_error(tiny_dataset):
    root, _ = tiny_dataset("tum", n=30)
    _drop_depth(root, [1, 5, 9, 13])
    with pytest.raises(DatasetError, match="unusable") as err:
        open_dataset(root)
    assert "colour without depth" in str(err.value)
    assert "max_skipped_fraction" in str(err.value)
    assert len(open_dataset(root, DatasetConfig(max_skipped_fraction=0.2))) == 26


def test_skipped_fraction_does_not_depend_on_stride(tiny_dataset):
    root, _ = tiny_dataset("tum", n=40)
    _drop_depth(root, [3, 20, 33])  # 3 of 40: 7.5 %, under the 10 % limit
    assert len(open_dataset(root)) == 37
    strided = open_dataset(root, DatasetConfig(stride=4))
    assert len(strided) == 10
    assert strided.report.skipped == {"colour without depth": 3}


def test_no_depth_within_the_window(tiny_dataset):
    root, _ = tiny_dataset("tum", n=4)
    depth_txt = root / "depth.txt"
    shifted = []
    for line in _lines(depth_txt):
        if line.startswith("#"):
            shifted.append(line)
        else:
            stamp, path = line.split()
            shifted.append(f"{float(stamp) + 100:.6f} {path}")
    depth_txt.write_text("\n".join(shifted) + "\n")
    with pytest.raises(DatasetError, match="no colour frame has a depth frame"):
        open_dataset(root)


def test_truncated_png_and_jpeg_and_garbage_are_skipped(tiny_dataset):
    root, _ = tiny_dataset("tum", n=30)
    png = _color_path(root, 3)
    png.write_bytes(png.read_bytes()[:-40])
    # frame 7's colour becomes a truncated JPEG
    jpg = _color_path(root, 7).with_suffix(".jpg")
    ok, data = cv2.imencode(".jpg", np.full((48, 64, 3), 128, np.uint8))
    jpg.write_bytes(data.tobytes()[: len(data) // 2])
    rgb_txt = (root / "rgb.txt").read_text().replace(_color_path(root, 7).name, jpg.name)
    (root / "rgb.txt").write_text(rgb_txt)
    garbage = _depth_path(root, 12)
    garbage.write_bytes(b"this is not a PNG")
    ds = open_dataset(root)
    assert len(ds) == 27
    assert ds.report.skipped == {"unreadable image": 3}
    problems = "\n".join(ds.report.problems)
    assert png.name in problems and "truncated PNG" in problems
    assert jpg.name in problems and "truncated JPEG" in problems
    assert garbage.name in problems


def test_all_frames_unreadable(tiny_dataset):
    root, _ = tiny_dataset("tum", n=3)
    for k in range(3):
        _color_path(root, k).write_bytes(b"")
    with pytest.raises(DatasetError, match="none of the 3 frames is readable"):
        open_dataset(root)


# -- wrong image formats -----------------------------------------------------------------------
def test_8bit_depth_is_an_error(tiny_dataset):
    root, _ = tiny_dataset("tum", n=5)
    depth = _depth_path(root, 2)
    cv2.imwrite(str(depth), np.full((48, 64), 200, np.uint8))
    with pytest.raises(DatasetError, match="16-bit single-channel") as err:
        open_dataset(root)
    assert depth.name in str(err.value) and "8-bit" in str(err.value)


def test_3_channel_depth_is_an_error(tiny_dataset):
    root, _ = tiny_dataset("tum", n=5)
    depth = _depth_path(root, 0)
    cv2.imwrite(str(depth), np.full((48, 64, 3), 5000, np.uint16))
    with pytest.raises(DatasetError, match="3 channel") as err:
        open_dataset(root)
    assert depth.name in str(err.value)


def test_colour_and_depth_of_different_sizes(tiny_dataset):
    root, _ = tiny_dataset("tum", n=5)
    depth = _depth_path(root, 1)
    cv2.imwrite(str(depth), np.full((24, 32), 5000, np.uint16))
    with pytest.raises(DatasetError, match="same resolution") as err:
        open_dataset(root)
    assert depth.name in str(err.value) and _color_path(root, 1).name in str(err.value)
    assert "64x48" in str(err.value) and "32x24" in str(err.value)


def test_images_not_matching_the_intrinsics(tiny_dataset):
    root, _ = tiny_dataset("tum", n=3)
    (root / "intrinsics.json").write_text(
        '{"width": 640, "height": 480, "fx": 500, "fy": 500, "cx": 320, "cy": 240}'
    )
    with pytest.raises(DatasetError, match="intrinsics") as err:
        open_dataset(root)
    assert "640x480" in str(err.value) and "intrinsics.json" in str(err.value)


# -- list files -------------------------------------------------------------------------------
def test_unsorted_timestamps(tiny_dataset):
    root, _ = tiny_dataset("tum", n=5)
    lines = _lines(root / "rgb.txt")
    lines[2], lines[3] = lines[3], lines[2]
    (root / "rgb.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match="goes backwards") as err:
        open_dataset(root)
    assert "rgb.txt" in str(err.value) and "sort" in str(err.value)


def test_duplicate_timestamps(tiny_dataset):
    root, _ = tiny_dataset("tum", n=5)
    lines = _lines(root / "depth.txt")
    lines.insert(3, lines[3])
    (root / "depth.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match="repeats") as err:
        open_dataset(root)
    assert "depth.txt" in str(err.value)


@pytest.mark.parametrize(
    "bad_line, expected",
    [("1305031100.5", "expected 2 columns"), ("frame rgb/x.png", "not a timestamp")],
)
def test_malformed_rgb_txt_line(tiny_dataset, bad_line, expected):
    root, _ = tiny_dataset("tum", n=3)
    lines = _lines(root / "rgb.txt")
    lines.insert(2, bad_line)
    (root / "rgb.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=expected) as err:
        open_dataset(root)
    assert "rgb.txt:3" in str(err.value)


def test_empty_rgb_txt(tiny_dataset):
    root, _ = tiny_dataset("tum", n=3)
    (root / "rgb.txt").write_text("# color images\n")
    with pytest.raises(DatasetError, match="lists no images") as err:
        open_dataset(root)
    assert "rgb.txt" in str(err.value)


# -- ground truth -----------------------------------------------------------------------------
def test_ground_truth_is_associated_by_timestamp(tiny_dataset):
    root, scene = tiny_dataset("tum", n=8)
    ds = open_dataset(root)
    assert ds.has_ground_truth.all()
    np.testing.assert_allclose(ds.frame_poses, scene.poses, atol=1e-12)


def test_ground_truth_covering_none_of_the_frames(tiny_dataset):
    root, _ = tiny_dataset("tum", n=5)
    gt = root / "groundtruth.txt"
    shifted = []
    for line in _lines(gt):
        if line.startswith("#"):
            continue
        values = line.split()
        shifted.append(" ".join([f"{float(values[0]) + 1000:.6f}", *values[1:]]))
    gt.write_text("\n".join(shifted) + "\n")
    with pytest.raises(DatasetError, match="covers none of the 5 frames") as err:
        open_dataset(root)
    assert "groundtruth.txt" in str(err.value)


def test_malformed_ground_truth(tiny_dataset):
    root, _ = tiny_dataset("tum", n=5)
    gt = root / "groundtruth.txt"
    gt.write_text(gt.read_text() + "1305031200.0 1 2 3 0 0 0\n")
    with pytest.raises(DatasetError, match="expected 8 numbers") as err:
        open_dataset(root)
    assert "groundtruth.txt:" in str(err.value)


def test_partial_ground_truth_is_reported(tiny_dataset):
    root, _ = tiny_dataset("tum", n=6)
    gt = root / "groundtruth.txt"
    lines = [line for line in _lines(gt) if not line.startswith("#")]
    gt.write_text("\n".join(lines[:4]) + "\n")
    ds = open_dataset(root)
    assert ds.has_ground_truth.tolist() == [True] * 4 + [False] * 2
    assert "2 of 6 frames have no ground-truth pose" in ds.report.problems


# -- depth scale and time gaps ----------------------------------------------------------------
def _rewrite_depth(root: Path, n: int, convert) -> None:
    for k in range(n):
        path = _depth_path(root, k)
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float64)
        cv2.imwrite(str(path), convert(raw).astype(np.uint16))


def test_millimetre_depth_in_a_tum_folder_is_flagged(tiny_dataset):
    root, _ = tiny_dataset("tum", n=4)
    _rewrite_depth(root, 4, lambda raw: np.round(raw / 5))  # 1/5000 m -> mm
    ds = open_dataset(root)  # 1.0-1.5 m read as 0.2-0.3 m: plausible for a close scene, flagged
    assert any("unusual for an RGB-D camera" in p and "depth_scale" in p for p in ds.report.problems)
    fixed = open_dataset(root, DatasetConfig(depth_scale=1000))
    assert not any("unusual" in p for p in fixed.report.problems)
    assert 1.0 < float(np.median(fixed[0].depth[fixed[0].depth > 0])) < 1.5


def test_implausible_depth_scale_is_an_error(tiny_dataset):
    root, _ = tiny_dataset("tum", n=4)
    _rewrite_depth(root, 4, lambda raw: np.round(raw / 50))  # centimetres
    with pytest.raises(DatasetError, match="median depth") as err:
        open_dataset(root)
    assert "depth_scale" in str(err.value)
    good, _ = tiny_dataset("tum", n=4, name="good")
    with pytest.raises(DatasetError, match="implausible"):
        open_dataset(good, DatasetConfig(depth_scale=1))  # metres as the scale: km of depth


def test_time_gap_is_reported(tiny_dataset):
    root, _ = tiny_dataset("tum", n=20)
    for name in ("rgb.txt", "depth.txt"):
        lines = _lines(root / name)
        header = [line for line in lines if line.startswith("#")]
        entries = [line for line in lines if not line.startswith("#")]
        (root / name).write_text("\n".join(header + entries[:8] + entries[14:]) + "\n")
    ds = open_dataset(root)
    assert len(ds) == 14
    gaps = [p for p in ds.report.problems if "time gap" in p]
    assert len(gaps) == 1 and "between frames 7 and 8" in gaps[0]


def test_ground_truth_at_the_depth_time(data_dir):
    """ground_truth_at: depth interpolates the ground truth at the depth stamp plus the depth
    latency (slerp + linear), instead of the sample nearest the colour stamp."""
    from scipy.spatial.transform import Rotation, Slerp

    from slam.io.trajectory import read_tum

    folder = data_dir / "tum_fr1_xyz_2frames"
    colour = open_dataset(folder)
    depth = open_dataset(folder, DatasetConfig(ground_truth_at="depth", depth_time_offset=-0.03))
    gt = read_tum(folder / "groundtruth.txt")
    for k, stamp in enumerate([1305031102.160407 - 0.03, 1305031102.262886 - 0.03]):
        b = int(np.searchsorted(gt.timestamps, stamp))
        a = b - 1
        w = (stamp - gt.timestamps[a]) / (gt.timestamps[b] - gt.timestamps[a])
        assert 0 < w < 1
        expected_t = (1 - w) * gt.poses[a][:3, 3] + w * gt.poses[b][:3, 3]
        expected_r = Slerp([0, 1], Rotation.from_matrix(gt.poses[[a, b], :3, :3]))([w]).as_matrix()[0]
        np.testing.assert_allclose(depth.frame_poses[k][:3, 3], expected_t, atol=1e-9)
        np.testing.assert_allclose(depth.frame_poses[k][:3, :3], expected_r, atol=1e-9)
        # the colour convention keeps the sample nearest the colour stamp
        nearest = int(np.argmin(np.abs(gt.timestamps - colour.timestamps[k])))
        np.testing.assert_array_equal(colour.frame_poses[k], gt.poses[nearest])
        assert np.linalg.norm(depth.frame_poses[k][:3, 3] - colour.frame_poses[k][:3, 3]) > 1e-4

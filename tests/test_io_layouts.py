"""ICL-NUIM, 7-Scenes, Redwood and generic readers, on hand-made fixtures (and rendered data)."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from slam.config import DatasetConfig
from slam.errors import DatasetError
from slam.io import LAYOUTS, guess_layout, open_dataset
from slam.io.icl_nuim import ICL_INTRINSICS
from slam.io.redwood import PRIMESENSE_DEFAULT_INTRINSICS
from slam.io.seven_scenes import DEFAULT_INTRINSICS as SEVEN_SCENES_INTRINSICS

OTHER_LAYOUTS = ["icl_nuim", "seven_scenes", "redwood", "generic"]
DEPTH_SCALES = {"tum": 5000.0, "icl_nuim": 5000.0, "seven_scenes": 1000.0, "redwood": 1000.0,
                "generic": 1000.0}


def _frame_of(depth: np.ndarray) -> int:
    """Which hand-made frame a depth image is: frame k's plane starts at 1.0 + 0.1 * k metres."""
    return int(round((float(depth[depth > 0].min()) - 1.0) / 0.1))


# -- every layout reads back what was written -------------------------------------------------
@pytest.mark.parametrize("layout", ["tum", *OTHER_LAYOUTS])
def test_reads_back_what_was_written(tiny_dataset, layout):
    root, scene = tiny_dataset(layout, n=5)
    ds = open_dataset(root)
    assert ds.layout == layout
    assert len(ds) == 5
    assert ds.intrinsics == scene.intrinsics
    assert ds.depth_scale == DEPTH_SCALES[layout]
    assert ds.has_ground_truth.all()
    np.testing.assert_allclose(ds.frame_poses, scene.poses, rtol=0, atol=1e-12)
    if layout != "tum":
        np.testing.assert_allclose(ds.timestamps, np.arange(5) / 30.0, rtol=0, atol=1e-12)
    for k, frame in enumerate(ds):
        np.testing.assert_array_equal(frame.rgb, scene.rgb[k])
        assert frame.depth.dtype == np.float32
        np.testing.assert_allclose(frame.depth, scene.depth[k], rtol=0, atol=0.5 / ds.depth_scale)
        assert np.array_equal(frame.depth == 0, scene.depth[k] == 0)
    assert ds.report.problems == [] and ds.report.skipped == {}


@pytest.mark.parametrize("layout", ["tum", *OTHER_LAYOUTS])
def test_guess_and_forced_format(tiny_dataset, layout):
    root, _ = tiny_dataset(layout, n=3)
    assert guess_layout(root).name == layout
    assert open_dataset(root, DatasetConfig(format=layout)).layout == layout


@pytest.mark.parametrize(
    "layout, forced",
    [("tum", "seven_scenes"), ("icl_nuim", "tum"), ("seven_scenes", "generic"),
     ("redwood", "icl_nuim"), ("generic", "redwood"), ("seven_scenes", "redwood")],
)
def test_forcing_the_wrong_format_is_an_error(tiny_dataset, layout, forced):
    root, _ = tiny_dataset(layout, n=3)
    with pytest.raises(DatasetError, match=f"does not look like the {forced} layout") as err:
        open_dataset(root, DatasetConfig(format=forced))
    assert LAYOUTS[forced].tree in str(err.value)


def test_stride_and_selection_apply_to_every_layout(tiny_dataset):
    for layout in OTHER_LAYOUTS:
        root, scene = tiny_dataset(layout, n=7)
        ds = open_dataset(root, DatasetConfig(first=1, last=5, stride=2))
        assert len(ds) == 3
        np.testing.assert_allclose(ds.timestamps, np.array([1, 3, 5]) / 30.0)
        assert [_frame_of(f.depth) for f in ds] == [1, 3, 5]
        np.testing.assert_allclose(ds.frame_poses, scene.poses[[1, 3, 5]], atol=1e-12)


# -- ICL-NUIM ---------------------------------------------------------------------------------
def test_icl_nuim_column_order_is_read_from_the_folder_names(tiny_dataset):
    root, scene = tiny_dataset("icl_nuim", n=4)
    swapped = []
    for line in (root / "associations.txt").read_text().splitlines():
        t1, depth, t2, rgb = line.split()
        swapped.append(f"{t2} {rgb} {t1} {depth}")
    (root / "associations.txt").write_text("\n".join(swapped) + "\n")
    ds = open_dataset(root)
    assert [_frame_of(f.depth) for f in ds] == [0, 1, 2, 3]
    np.testing.assert_array_equal(ds[2].rgb, scene.rgb[2])


def test_icl_nuim_unknown_column_order(tiny_dataset):
    root, _ = tiny_dataset("icl_nuim", n=3)
    (root / "associations.txt").write_text("0 a/0.png 0 b/0.png\n")
    with pytest.raises(DatasetError, match="cannot tell which column is depth") as err:
        open_dataset(root)
    assert "associations.txt" in str(err.value)


def test_icl_nuim_mixed_column_order(tiny_dataset):
    root, _ = tiny_dataset("icl_nuim", n=3)
    lines = (root / "associations.txt").read_text().splitlines()
    t1, depth, t2, rgb = lines[1].split()
    lines[1] = f"{t2} {rgb} {t1} {depth}"
    (root / "associations.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match="entry 2") as err:
        open_dataset(root)
    assert "associations.txt" in str(err.value)


def test_icl_nuim_ground_truth_from_frame_1_and_default_intrinsics(tiny_dataset):
    # The real release: 640x480, no intrinsics file, ground truth starting at frame 1.
    root, scene = tiny_dataset("icl_nuim", n=3, width=640, height=480, intrinsics=False)
    gt = root / "livingRoom0.gt.freiburg"
    lines = [line for line in gt.read_text().splitlines() if not line.startswith("#")]
    gt.write_text("\n".join(lines[1:]) + "\n")
    ds = open_dataset(root)
    assert ds.intrinsics == ICL_INTRINSICS
    assert (ds.intrinsics.fx, ds.intrinsics.fy, ds.intrinsics.cx, ds.intrinsics.cy) == (
        481.20, 480.0, 319.5, 239.5)
    assert ds.has_ground_truth.tolist() == [False, True, True]
    np.testing.assert_allclose(ds.frame_poses[1:], scene.poses[1:], atol=1e-12)
    assert ds.ground_truth_source == gt


def test_icl_nuim_several_ground_truth_files(tiny_dataset):
    root, _ = tiny_dataset("icl_nuim", n=3)
    shutil.copy(root / "livingRoom0.gt.freiburg", root / "livingRoom1.gt.freiburg")
    with pytest.raises(DatasetError, match="several ground-truth files") as err:
        open_dataset(root)
    assert "livingRoom1.gt.freiburg" in str(err.value)


def test_icl_nuim_missing_image_is_skipped(tiny_dataset):
    root, _ = tiny_dataset("icl_nuim", n=12)
    (root / "depth" / "5.png").unlink()
    ds = open_dataset(root)
    assert len(ds) == 11
    assert ds.report.skipped == {"unreadable image": 1}
    assert any("5.png: file not found" in p for p in ds.report.problems)


# -- 7-Scenes ---------------------------------------------------------------------------------
def test_seven_scenes_invalid_depth_and_jpeg_colour(tiny_dataset):
    root, scene = tiny_dataset("seven_scenes", n=3, color_ext=".jpg")
    raw = cv2.imread(str(root / "frame-000001.depth.png"), cv2.IMREAD_UNCHANGED)
    assert (raw == 65535).any()  # the fixture marks its holes the 7-Scenes way
    ds = open_dataset(root)
    depth = ds[1].depth
    assert np.array_equal(depth == 0, scene.depth[1] == 0)
    assert depth.max() < 2.0
    decoded = cv2.imread(str(root / "frame-000001.color.jpg"), cv2.IMREAD_COLOR)[:, :, ::-1]
    np.testing.assert_array_equal(ds[1].rgb, decoded)
    error = [np.abs(ds[1].rgb.astype(int) - scene.rgb[k]).mean() for k in range(3)]
    assert error[1] < min(error[0], error[2]) - 10  # lossy, but frame 1's image
    assert ds.name.endswith("-seven_scenes")


def test_seven_scenes_default_intrinsics(tiny_dataset):
    root, _ = tiny_dataset("seven_scenes", n=2, width=640, height=480, intrinsics=False)
    ds = open_dataset(root)
    assert ds.intrinsics == SEVEN_SCENES_INTRINSICS
    assert (ds.intrinsics.fx, ds.intrinsics.fy, ds.intrinsics.cx, ds.intrinsics.cy) == (
        585.0, 585.0, 320.0, 240.0)


@pytest.mark.parametrize(
    "text, message",
    [("1 0 0 0\n0 1 0 0\n0 0 1 0\n", r"16 numbers\), found 12"),
     ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 one\n", "not a number"),
     ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 nan\n", "NaN"),
     ("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "not a rigid transform")],
)
def test_seven_scenes_malformed_pose(tiny_dataset, text, message):
    root, _ = tiny_dataset("seven_scenes", n=3)
    (root / "frame-000002.pose.txt").write_text(text)
    with pytest.raises(DatasetError, match=message) as err:
        open_dataset(root)
    assert "frame-000002.pose.txt" in str(err.value)


def test_seven_scenes_missing_pose_and_depth(tiny_dataset):
    root, scene = tiny_dataset("seven_scenes", n=12)
    (root / "frame-000003.pose.txt").unlink()
    (root / "frame-000007.depth.png").unlink()
    ds = open_dataset(root)
    assert len(ds) == 11
    assert ds.report.skipped == {"colour without depth": 1}
    assert ds.has_ground_truth.sum() == 10 and not ds.has_ground_truth[3]
    assert _frame_of(ds[7].depth) == 8  # frame 7 is gone, nothing shifted
    np.testing.assert_allclose(ds.timestamps[7], 8 / 30.0)
    np.testing.assert_allclose(ds.frame_poses[7], scene.poses[8], atol=1e-12)


def test_seven_scenes_scene_folder_with_several_sequences(tiny_dataset, tmp_path):
    tiny_dataset("seven_scenes", n=2, name="chess/seq-01")
    tiny_dataset("seven_scenes", n=2, name="chess/seq-02", seed=1)
    (tmp_path / "chess" / "TrainSplit.txt").write_text("sequence1\n")
    with pytest.raises(DatasetError, match="2 sequences") as err:
        open_dataset(tmp_path / "chess")
    message = str(err.value)
    assert "seq-01" in message and "seq-02" in message and "give one sequence folder" in message


def test_seven_scenes_scene_folder_with_one_sequence(tiny_dataset, tmp_path):
    tiny_dataset("seven_scenes", n=2, name="heads/seq-02")
    ds = open_dataset(tmp_path / "heads")
    assert ds.layout == "seven_scenes" and len(ds) == 2
    assert ds.name == "heads-seq-02"
    assert any("only sequence seq-02" in p for p in ds.report.problems)


# -- Redwood ----------------------------------------------------------------------------------
def test_redwood_pairs_by_stem_not_by_position(tiny_dataset):
    root, scene = tiny_dataset("redwood", n=12)
    (root / "depth" / "000002.png").unlink()
    ds = open_dataset(root)
    assert len(ds) == 11
    assert ds.report.skipped == {"colour without depth": 1}
    assert any("000002.png has no depth" in p for p in ds.report.problems)
    assert [_frame_of(f.depth) for f in ds] == [0, 1, 3, 4, 5, 6, 7, 8, 9, 10, 11]
    np.testing.assert_array_equal(ds[2].rgb, scene.rgb[3])
    np.testing.assert_allclose(ds.timestamps[2], 3 / 30.0)
    np.testing.assert_allclose(ds.frame_poses[2], scene.poses[3], atol=1e-12)


def test_redwood_jpeg_colour_png_depth_same_stem(tiny_dataset):
    root, _ = tiny_dataset("redwood", n=3, color_ext=".jpg")
    ds = open_dataset(root)
    assert len(ds) == 3 and ds.records[1].color_path.name == "000001.jpg"
    assert ds.records[1].depth_path.name == "000001.png"


def test_redwood_image_folder_and_default_intrinsics(tiny_dataset):
    root, scene = tiny_dataset("redwood", n=2, width=640, height=480, intrinsics=False)
    (root / "color").rename(root / "image")
    ds = open_dataset(root)
    assert ds.layout == "redwood"
    assert ds.intrinsics == PRIMESENSE_DEFAULT_INTRINSICS
    assert (ds.intrinsics.fx, ds.intrinsics.fy, ds.intrinsics.cx, ds.intrinsics.cy) == (
        525.0, 525.0, 319.5, 239.5)
    assert any("no camera_intrinsic.json" in p and "525" in p for p in ds.report.problems)
    np.testing.assert_allclose(ds.frame_poses, scene.poses, atol=1e-12)


def test_redwood_without_ground_truth(tiny_dataset):
    root, _ = tiny_dataset("redwood", n=3, ground_truth=False)
    ds = open_dataset(root)
    assert ds.layout == "redwood" and ds.ground_truth is None and not ds.has_ground_truth.any()


def test_redwood_several_trajectories(tiny_dataset):
    root, _ = tiny_dataset("redwood", n=3)
    (root / "odometry.log").write_text("garbage\n")  # trajectory.log is preferred: never read
    ds = open_dataset(root)
    assert ds.ground_truth_source == root / "trajectory.log"
    shutil.move(root / "trajectory.log", root / "a.log")
    with pytest.raises(DatasetError, match="several trajectory files") as err:
        open_dataset(root)
    assert "a.log" in str(err.value) and "odometry.log" in str(err.value)


def test_redwood_malformed_log(tiny_dataset):
    root, _ = tiny_dataset("redwood", n=3)
    log = root / "trajectory.log"
    lines = log.read_text().splitlines()
    log.write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(DatasetError, match="ground truth") as err:
        open_dataset(root)
    assert "trajectory.log:11" in str(err.value)


def test_redwood_no_matching_names(tiny_dataset):
    root, _ = tiny_dataset("redwood", n=3)
    for k, path in enumerate(sorted((root / "depth").iterdir())):
        path.rename(root / "depth" / f"d{k}_{k}.png")  # two digit groups: not frame numbers
    with pytest.raises(DatasetError, match="no colour image has a depth image of the same name"):
        open_dataset(root)


# -- generic ----------------------------------------------------------------------------------
def test_generic_without_intrinsics_is_an_error(tiny_dataset):
    root, _ = tiny_dataset("generic", n=3, intrinsics=False)
    with pytest.raises(DatasetError, match="intrinsics are missing") as err:
        open_dataset(root)
    message = str(err.value)
    assert "intrinsics.json" in message and '"fx"' in message and '"depth_scale"' in message
    assert "no known dataset layout" not in message


def test_generic_forced_on_a_redwood_folder_points_to_redwood(tiny_dataset):
    root, _ = tiny_dataset("redwood", n=3)
    with pytest.raises(DatasetError, match="--format redwood"):
        open_dataset(root, DatasetConfig(format="generic"))


def test_generic_open3d_intrinsics_depth_scale_and_fps(tiny_dataset):
    root, scene = tiny_dataset("generic", n=4, depth_scale=5000.0, fps=10.0)
    data = json.loads((root / "intrinsics.json").read_text())
    open3d_form = {**scene.intrinsics.to_open3d_json(), "depth_scale": data["depth_scale"],
                   "fps": data["fps"]}
    (root / "intrinsics.json").write_text(json.dumps(open3d_form))
    ds = open_dataset(root)
    assert ds.intrinsics == scene.intrinsics
    assert ds.depth_scale == 5000.0
    np.testing.assert_allclose(ds.timestamps, np.arange(4) / 10.0)
    np.testing.assert_allclose(ds[3].depth, scene.depth[3], atol=1e-4)
    np.testing.assert_allclose(ds.frame_poses, scene.poses, atol=1e-12)


def test_generic_bad_and_unknown_intrinsics_keys(tiny_dataset):
    root, scene = tiny_dataset("generic", n=3)
    path = root / "intrinsics.json"
    data = json.loads(path.read_text())
    path.write_text(json.dumps({**data, "depth_sacle": 5000}))
    ds = open_dataset(root)
    assert any("unknown key 'depth_sacle'" in p for p in ds.report.problems)
    path.write_text(json.dumps({**data, "depth_scale": -3}))
    with pytest.raises(DatasetError, match="depth_scale must be positive") as err:
        open_dataset(root)
    assert "intrinsics.json" in str(err.value)
    path.write_text(json.dumps({k: v for k, v in data.items() if k != "fy"}))
    with pytest.raises(DatasetError, match="bad intrinsics"):
        open_dataset(root)
    path.write_text("{not json")
    with pytest.raises(DatasetError, match="not valid JSON"):
        open_dataset(root)


def test_generic_pairs_by_frame_number_when_no_stem_matches(tiny_dataset):
    root, scene = tiny_dataset("generic", n=12)
    for folder, prefix in (("color", "rgb_"), ("depth", "depth_")):
        for path in sorted((root / folder).iterdir()):
            path.rename(path.with_name(prefix + path.name))
    # drop one depth and add an unrelated one, so that position would pair wrongly
    (root / "depth" / "depth_0004.png").rename(root / "depth" / "depth_0099.png")
    ds = open_dataset(root)
    assert len(ds) == 11
    assert ds.report.skipped == {"colour without depth": 1}
    assert [_frame_of(f.depth) for f in ds] == [0, 1, 2, 3, 5, 6, 7, 8, 9, 10, 11]
    assert any("1 depth image(s) have no colour image" in p for p in ds.report.problems)


def test_generic_unnumbered_names_use_the_sorted_position(tiny_dataset):
    root, _ = tiny_dataset("generic", n=3)
    names = ["apple", "banana", "cherry"]
    for folder in ("color", "depth"):
        for name, path in zip(names, sorted((root / folder).iterdir())):
            path.rename(path.with_name(name + ".png"))
    ds = open_dataset(root)
    np.testing.assert_allclose(ds.timestamps, np.arange(3) / 30.0)
    assert [_frame_of(f.depth) for f in ds] == [0, 1, 2]


def test_bare_folder_pair_is_not_an_unknown_layout(tmp_path):
    for folder in ("rgb", "depth"):
        (tmp_path / folder).mkdir()
    cv2.imwrite(str(tmp_path / "rgb" / "0.png"), np.zeros((4, 4, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "depth" / "0.png"), np.zeros((4, 4), np.uint16))
    with pytest.raises(DatasetError, match="intrinsics are missing"):
        open_dataset(tmp_path)


# -- rendered data (slam.synth) written with slam.io.writers ----------------------------------
RENDER_SIZE = (160, 120)
RENDER_FRAMES = 4
PNG_LAYOUTS = ("tum", "icl_nuim", "seven_scenes", "generic")  # redwood writes JPEG colour


@pytest.fixture(scope="module")
def rendered():
    """A few frames of the synthetic room at 160x120: (intrinsics, trajectory, frames)."""
    from slam.synth import Renderer, build_scene, camera_intrinsics, frame_rng
    from slam.types import Frame

    scene = build_scene("room", seed=0)
    trajectory = scene.trajectory(RENDER_FRAMES, start_time=1_600_000_000.0)
    intrinsics = camera_intrinsics(*RENDER_SIZE)
    renderer = Renderer(scene, intrinsics)
    frames = []
    for i, (stamp, pose) in enumerate(zip(trajectory.timestamps, trajectory.poses)):
        view = renderer.render(pose, frame_rng(0, i))
        frames.append(Frame(index=i, timestamp=float(stamp), rgb=view.rgb, depth=view.depth_noisy))
    return intrinsics, trajectory, frames


@pytest.mark.parametrize("layout", ["tum", *OTHER_LAYOUTS])
def test_reads_rendered_data_written_by_write_dataset(rendered, tmp_path, layout):
    from slam.io.writers import write_dataset

    intrinsics, trajectory, frames = rendered
    root = write_dataset(tmp_path / f"room_{layout}", frames, intrinsics, trajectory.poses,
                         layout=layout)
    ds = open_dataset(root)
    assert ds.layout == layout
    assert len(ds) == RENDER_FRAMES
    assert ds.intrinsics == intrinsics
    assert ds.report.skipped == {} and ds.report.problems == []
    scale = DEPTH_SCALES[layout]
    assert ds.depth_scale == scale
    for written, read in zip(frames, ds):
        stored = (written.depth > 0) & (written.depth * scale < 65534.5)
        assert stored.mean() > 0.5  # the room fills most of the view
        np.testing.assert_allclose(read.depth[stored], written.depth[stored], rtol=0,
                                   atol=0.5 / scale + 1e-6)
        assert np.all(read.depth[~stored] == 0)
        if layout in PNG_LAYOUTS:
            np.testing.assert_array_equal(read.rgb, written.rgb)
        else:
            assert np.abs(read.rgb.astype(int) - written.rgb).mean() < 4.0  # JPEG quality 95
    if layout == "tum":
        np.testing.assert_allclose(ds.timestamps, trajectory.timestamps, rtol=0, atol=1e-6)
    else:
        np.testing.assert_allclose(ds.timestamps, np.arange(RENDER_FRAMES) / 30.0, atol=1e-9)
    if layout == "generic":  # the generic writer stores no poses
        assert ds.ground_truth is None
    else:
        assert ds.has_ground_truth.all()
        np.testing.assert_allclose(ds.frame_poses, trajectory.poses, rtol=0, atol=1e-12)


@pytest.mark.parametrize("layout", ["tum", *OTHER_LAYOUTS])
def test_render_dataset_output_opens_in_every_layout(tmp_path, layout):
    from slam.synth import render_dataset

    result = render_dataset(tmp_path / layout, scene="room", seed=1, width=160, height=120,
                            n_frames=3, layout=layout, progress=False)
    ds = open_dataset(result.out_dir)
    assert ds.layout == layout and len(ds) == result.n_frames == 3
    assert ds.intrinsics == result.intrinsics
    assert ds.has_ground_truth.all() == (layout != "generic")
    assert open_dataset(result.out_dir, DatasetConfig(format=layout, stride=2)).records == [
        ds.records[0], ds.records[2]]
    depth = ds[1].depth
    assert 0.5 < float(np.median(depth[depth > 0])) < 6.0

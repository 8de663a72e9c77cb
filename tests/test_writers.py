"""write_dataset: every layout's files, names, dtypes, depth units and text files, parsed back."""

import json
import os
import stat

import cv2
import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from slam.errors import SlamError
from slam.io.writers import LAYOUTS, depth_to_uint16, write_dataset
from slam.types import Frame, Intrinsics

K = Intrinsics(width=32, height=24, fx=26.25, fy=26.25, cx=15.5, cy=11.5)
N = 3
T0 = 1305031229.528748


def _frames(n: int = N) -> list[Frame]:
    rng = np.random.default_rng(3)
    frames = []
    for i in range(n):
        rgb = cv2.GaussianBlur(rng.integers(0, 256, (K.height, K.width, 3), dtype=np.uint8), (0, 0), 1.5)
        rgb[0, 0] = (255, 0, 0)  # pure red: catches an RGB/BGR mix-up
        depth = rng.uniform(0.5, 5.0, (K.height, K.width)).astype(np.float32)
        depth[1, 1] = 0.0
        depth[1, 2] = np.nan
        depth[1, 3] = 20.0  # beyond what 5000 units/m fits in uint16
        frames.append(Frame(index=i, timestamp=T0 + i / 30.0, rgb=rgb, depth=depth))
    return frames


def _poses(n: int = N) -> np.ndarray:
    rot = Rotation.random(n, random_state=5).as_matrix()
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = rot
    poses[:, :3, 3] = np.random.default_rng(6).uniform(-3, 3, (n, 3))
    return poses


def _data_lines(path):
    return [line.split() for line in path.read_text().splitlines() if line and not line.startswith("#")]


def _pose_from_tum(values) -> np.ndarray:
    t, q = np.array(values[:3], float), np.array(values[3:], float)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q).as_matrix()
    T[:3, 3] = t
    return T


def _read_rgb(path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _read_depth(path) -> np.ndarray:
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.ndim == 2
    return raw


def _intrinsics(path) -> Intrinsics:
    return Intrinsics.from_open3d_json(json.loads(path.read_text()))


def test_tum(tmp_path):
    frames, poses = _frames(), _poses()
    out = write_dataset(tmp_path / "tum", frames, K, poses, layout="tum")
    rgb_txt, depth_txt = (out / "rgb.txt").read_text(), (out / "depth.txt").read_text()
    assert rgb_txt.startswith("# color images\n") and "# timestamp filename\n" in rgb_txt
    assert depth_txt.startswith("# depth maps\n") and "# timestamp filename\n" in depth_txt
    rgb_rows, depth_rows = _data_lines(out / "rgb.txt"), _data_lines(out / "depth.txt")
    assert [r[0] for r in rgb_rows] == [f"{f.timestamp:.6f}" for f in frames]
    assert all(r[1] == f"rgb/{r[0]}.png" for r in rgb_rows)
    assert all(r[1] == f"depth/{r[0]}.png" for r in depth_rows)
    rgb_ts = np.array([float(r[0]) for r in rgb_rows])
    depth_ts = np.array([float(r[0]) for r in depth_rows])
    assert np.all(np.diff(depth_ts) > 0)
    assert np.all((np.abs(depth_ts - rgb_ts) >= 0.0019) & (np.abs(depth_ts - rgb_ts) <= 0.0121))
    for (_, rgb_name), (_, depth_name), frame in zip(rgb_rows, depth_rows, frames):
        assert np.array_equal(_read_rgb(out / rgb_name), frame.rgb)
        raw = _read_depth(out / depth_name)
        assert raw[1, 1] == 0 and raw[1, 2] == 0 and raw[1, 3] == 0
        ok = raw > 0
        assert np.abs(raw[ok] / 5000.0 - frame.depth[ok]).max() <= 1.0 / 10000 + 1e-7
    gt_text = (out / "groundtruth.txt").read_text()
    assert "# timestamp tx ty tz qx qy qz qw\n" in gt_text
    gt_rows = _data_lines(out / "groundtruth.txt")
    assert [r[0] for r in gt_rows] == [r[0] for r in rgb_rows]
    for row, pose in zip(gt_rows, poses):
        assert len(row) == 8
        assert np.allclose(_pose_from_tum(row[1:]), pose, atol=1e-12)
    assert _intrinsics(out / "intrinsics.json") == K
    assert not list(out.rglob("*.tmp"))


def test_icl_nuim(tmp_path):
    frames, poses = _frames(), _poses()
    out = write_dataset(tmp_path / "living0", frames, K, poses, layout="icl_nuim")
    rows = _data_lines(out / "associations.txt")
    assert rows == [[str(n), f"depth/{n}.png", str(n), f"rgb/{n}.png"] for n in range(N)]
    for n, frame in enumerate(frames):
        assert np.array_equal(_read_rgb(out / f"rgb/{n}.png"), frame.rgb)
        raw = _read_depth(out / f"depth/{n}.png")
        assert raw[5, 5] == round(float(frame.depth[5, 5]) * 5000)
    gt = _data_lines(out / "living0.gt.freiburg")
    assert [r[0] for r in gt] == [str(n) for n in range(N)]
    for row, pose in zip(gt, poses):
        assert np.allclose(_pose_from_tum(row[1:]), pose, atol=1e-12)


def test_redwood(tmp_path):
    frames, poses = _frames(), _poses()
    out = write_dataset(tmp_path / "rw", frames, K, poses, layout="redwood")
    for n, frame in enumerate(frames):
        jpg = out / f"color/{n:06d}.jpg"
        assert jpg.read_bytes()[:2] == b"\xff\xd8"
        assert np.abs(_read_rgb(jpg).astype(int) - frame.rgb).mean() < 6
        raw = _read_depth(out / f"depth/{n:06d}.png")
        assert raw[5, 5] == round(float(frame.depth[5, 5]) * 1000)
        assert raw[1, 1] == 0 and raw[1, 2] == 0 and raw[1, 3] == 20000
    assert _intrinsics(out / "camera_intrinsic.json") == K
    lines = (out / "trajectory.log").read_text().splitlines()
    assert len(lines) == 5 * N
    for i in range(N):
        assert lines[5 * i].split() == [str(i), str(i), str(i + 1)]
        matrix = np.array([[float(v) for v in lines[5 * i + k].split()] for k in range(1, 5)])
        assert np.allclose(matrix, poses[i], atol=1e-12)
    # Open3D reads it as a camera trajectory whose extrinsics are the inverse poses
    traj = o3d.io.read_pinhole_camera_trajectory(str(out / "trajectory.log"))
    assert len(traj.parameters) == N
    assert np.allclose(np.linalg.inv(traj.parameters[1].extrinsic), poses[1], atol=1e-9)


def test_seven_scenes(tmp_path):
    frames, poses = _frames(), _poses()
    out = write_dataset(tmp_path / "7s", frames, K, poses, layout="seven_scenes")
    for n, frame in enumerate(frames):
        assert np.array_equal(_read_rgb(out / f"frame-{n:06d}.color.png"), frame.rgb)
        raw = _read_depth(out / f"frame-{n:06d}.depth.png")
        assert raw[1, 1] == 65535 and raw[1, 2] == 65535 and raw[1, 3] == 20000
        assert raw[5, 5] == round(float(frame.depth[5, 5]) * 1000)
        pose = np.loadtxt(out / f"frame-{n:06d}.pose.txt")
        assert pose.shape == (4, 4) and np.allclose(pose, poses[n], atol=1e-12)


def test_generic(tmp_path):
    frames = _frames()
    out = write_dataset(tmp_path / "gen", frames, K, None, layout="generic")
    data = json.loads((out / "intrinsics.json").read_text())
    assert data["depth_scale"] == 1000.0 and data["fps"] == pytest.approx(30.0)
    assert Intrinsics.from_open3d_json(data) == K
    assert sorted(p.name for p in (out / "color").iterdir()) == [f"{n:06d}.png" for n in range(N)]
    raw = _read_depth(out / "depth/000002.png")
    assert raw[5, 5] == round(float(frames[2].depth[5, 5]) * 1000)
    assert not list(out.rglob("*.txt")) and not list(out.rglob("*.log"))


def test_unknown_layout_lists_the_valid_names(tmp_path):
    with pytest.raises(ValueError) as info:
        write_dataset(tmp_path / "x", _frames(), K, None, layout="kitti")
    assert all(name in str(info.value) for name in LAYOUTS)


def test_non_empty_folder_is_refused_unless_overwrite(tmp_path):
    out = write_dataset(tmp_path / "d", _frames(3), K, _poses(3), layout="seven_scenes")
    with pytest.raises(SlamError, match="not empty"):
        write_dataset(out, _frames(2), K, _poses(2), layout="seven_scenes")
    (out / "notes.md").write_text("keep me")
    write_dataset(out, _frames(2), K, _poses(2), layout="seven_scenes", overwrite=True)
    assert len(list(out.glob("frame-*.color.png"))) == 2  # the stale third frame is gone
    assert len(list(out.glob("frame-*.pose.txt"))) == 2
    assert (out / "notes.md").read_text() == "keep me"


def test_frame_and_pose_counts_must_agree(tmp_path):
    with pytest.raises(ValueError, match="poses"):
        write_dataset(tmp_path / "a", _frames(3), K, _poses(2), layout="tum")
    with pytest.raises(ValueError, match="poses"):
        write_dataset(tmp_path / "b", iter(_frames(2)), K, _poses(3), layout="tum")


def test_frame_size_must_match_intrinsics(tmp_path):
    bad = Intrinsics(width=64, height=48, fx=50, fy=50, cx=31.5, cy=23.5)
    with pytest.raises(ValueError, match="intrinsics"):
        write_dataset(tmp_path / "c", _frames(1), bad, None, layout="generic")


def test_depth_to_uint16_units():
    depth = np.array([[0.0, 1.0, np.nan, -1.0, 13.2, 0.00001]], np.float32)
    assert depth_to_uint16(depth, 5000.0).tolist() == [[0, 5000, 0, 0, 0, 0]]
    assert depth_to_uint16(depth, 1000.0, invalid=65535).tolist() == [[65535, 1000, 65535, 65535, 13200, 65535]]


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_every_written_file_follows_the_umask(tmp_path, layout):
    """Text files were once written through mkstemp alone and left at 0600 (a rendered folder
    another user or a container could not read), while the images got the umask's 0644."""
    old = os.umask(0o022)
    try:
        out = write_dataset(tmp_path / layout, _frames(), K, _poses(), layout=layout)
    finally:
        os.umask(old)
    files = [p for p in out.rglob("*") if p.is_file()]
    assert any(p.suffix in (".txt", ".json", ".log", ".freiburg") for p in files), files
    modes = {p.relative_to(out).as_posix(): oct(stat.S_IMODE(p.stat().st_mode)) for p in files}
    assert set(modes.values()) == {oct(0o644)}, modes

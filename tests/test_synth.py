"""The synthetic scenes: determinism, geometric truth of depth, consistency of poses and depth,
honest revisits (same and opposite direction, with real view overlap), texture richness, and the
sensor presets (misregistration, time offset, depth bias, rolling shutter)."""

import json
from dataclasses import asdict, replace

import cv2
import numpy as np
import open3d as o3d
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from slam.cli import cli
from slam.errors import SlamError
from slam.eval.overlap import view_angle_deg, view_overlap
from slam.io.writers import depth_to_uint16
from slam.synth import (SCENES, SENSORS, KinectNoise, Renderer, Scene, SensorModel, SensorRenderer, build_scene,
                        camera_intrinsics, frame_rng, interpolate_poses, render_dataset)
from slam.synth.geometry import Room, SceneBuilder
from slam.synth.render import SYNTH_START_TIME
from slam.synth.trajectories import Leg, look_rotation
from slam.types import Trajectory

SMALL = camera_intrinsics(160, 120)
QVGA = camera_intrinsics(320, 240)


@pytest.fixture(scope="module")
def scenes() -> dict[str, Scene]:
    return {name: build_scene(name, 0) for name in SCENES}


def _box_scene(size=(4.0, 3.0, 2.5)) -> Scene:
    b = SceneBuilder("box", 0)
    b.room(Room("box", 0.0, 0.0, *size), {s: "plaster" for s in "nsew"}, floor="tiles")
    return Scene("box", 0, b, [Leg(((1.0, 1.0), (2.0, 1.0)))], "an empty box room")


def _pose(position, forward) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = look_rotation(np.asarray(forward, float)[None])[0]
    T[:3, 3] = position
    return T


def test_camera_defaults_and_scaling():
    k = camera_intrinsics()
    assert (k.width, k.height, k.fx, k.fy, k.cx, k.cy) == (640, 480, 525.0, 525.0, 319.5, 239.5)
    assert camera_intrinsics(320, 240) == k.scaled(0.5)


def test_unknown_scene_lists_the_valid_names():
    with pytest.raises(SlamError) as info:
        build_scene("castle", 0)
    assert all(name in str(info.value) for name in ("room", "office", "apartment"))


def test_render_is_deterministic_for_a_seed(scenes):
    again, other = build_scene("room", 0), build_scene("room", 1)
    pose = scenes["room"].trajectory().poses[40]
    a = Renderer(scenes["room"], SMALL).render(pose, frame_rng(0, 40))
    b = Renderer(again, SMALL).render(pose, frame_rng(0, 40))
    assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth_noisy, b.depth_noisy)
    assert np.array_equal(scenes["room"].trajectory().poses, again.trajectory().poses)
    c = Renderer(other, SMALL).render(pose, frame_rng(1, 40))
    assert np.abs(a.rgb.astype(int) - c.rgb).mean() > 10  # other textures and layout
    assert not np.allclose(other.trajectory().poses[:50], scenes["room"].trajectory().poses[:50])


def test_clean_depth_equals_the_box_geometry():
    scene = _box_scene()
    renderer = Renderer(scene, QVGA, noise=None)
    k = QVGA
    for position, forward in (((1.0, 1.5, 1.2), (1, 0, 0)), ((1.3, 1.1, 1.4), (np.cos(0.5), np.sin(0.5), -0.3))):
        T = _pose(position, forward)
        depth = renderer.render(T).depth_clean
        # expected z-depth: the nearest positive hit on the six box planes, ray by ray
        u, v = np.meshgrid(np.arange(k.width), np.arange(k.height))
        d_cam = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u, float)], -1)
        d = d_cam @ T[:3, :3].T
        o = np.asarray(position)
        t_best = np.full(u.shape, np.inf)
        for axis, lo, hi in ((0, 0.0, 4.0), (1, 0.0, 3.0), (2, 0.0, 2.5)):
            for plane in (lo, hi):
                with np.errstate(divide="ignore", invalid="ignore"):
                    t = (plane - o[axis]) / d[..., axis]
                t_best = np.where((t > 0) & (t < t_best), t, t_best)
        assert np.abs(depth - t_best).max() < 1e-3
    # facing the east wall squarely from 3 m: every wall pixel has depth 3 (z-depth, not range)
    depth = renderer.render(_pose((1.0, 1.5, 1.25), (1, 0, 0))).depth_clean
    centre = depth[k.height // 2 - 40 : k.height // 2 + 40, k.width // 2 - 80 : k.width // 2 + 80]
    assert np.abs(centre - 3.0).max() < 1e-3


def test_rendered_depth_agrees_with_direct_ray_casting(scenes):
    scene = scenes["apartment"]
    pose = scene.trajectory().poses[300]
    depth = Renderer(scene, QVGA, noise=None).render(pose).depth_clean
    rng = np.random.default_rng(0)
    us, vs = rng.integers(0, QVGA.width, 200), rng.integers(0, QVGA.height, 200)
    rays_cam = np.stack([(us - QVGA.cx) / QVGA.fx, (vs - QVGA.cy) / QVGA.fy, np.ones(200)], 1)
    unit = rays_cam / np.linalg.norm(rays_cam, axis=1, keepdims=True)
    rays = np.concatenate([np.tile(pose[:3, 3], (200, 1)), unit @ pose[:3, :3].T], 1).astype(np.float32)
    t_range = scene.raycaster.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    assert np.abs(depth[vs, us] - t_range * unit[:, 2]).max() < 1e-3  # depth = range * cos


def _reprojection_stats(view_i, view_j, T_i, T_j, k):
    """Colour difference and depth agreement of frame i's pixels reprojected into frame j."""
    v, u = np.mgrid[0 : k.height : 2, 0 : k.width : 2]
    z = view_i.depth_clean[v, u]
    ok = z > 0
    u, v, z = u[ok], v[ok], z[ok]
    p = np.stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z], 1)
    T = np.linalg.inv(T_j) @ T_i
    q = p @ T[:3, :3].T + T[:3, 3]
    uj = np.rint(k.fx * q[:, 0] / q[:, 2] + k.cx).astype(int)
    vj = np.rint(k.fy * q[:, 1] / q[:, 2] + k.cy).astype(int)
    inside = (q[:, 2] > 0) & (uj >= 0) & (uj < k.width) & (vj >= 0) & (vj < k.height)
    zj = view_j.depth_clean[vj[inside], uj[inside]]
    consistent = np.abs(zj - q[inside, 2]) < 0.02 * q[inside, 2]
    a = view_i.rgb[v[inside], u[inside]][consistent].astype(int)
    b = view_j.rgb[vj[inside], uj[inside]][consistent].astype(int)
    return float(np.median(np.abs(a - b))), float(consistent.mean())


def test_depth_and_poses_agree_by_reprojection(scenes):
    scene = scenes["room"]
    poses = scene.trajectory().poses
    renderer = Renderer(scene, QVGA, noise=None)
    i, j = 100, 112
    vi, vj = renderer.render(poses[i]), renderer.render(poses[j])
    diff, consistent = _reprojection_stats(vi, vj, poses[i], poses[j], QVGA)
    assert consistent > 0.8 and diff < 8, (consistent, diff)
    # the same check against a pose 5 cm and 2 degrees off must be clearly worse
    a = np.radians(2.0)
    nudge = np.eye(4)
    nudge[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    nudge[:3, 3] = [0.05, 0.0, 0.0]
    wrong = poses[j] @ nudge
    bad_diff, bad_consistent = _reprojection_stats(vi, vj, poses[i], wrong, QVGA)
    assert bad_consistent < consistent - 0.2 or bad_diff > 2 * diff + 4, (bad_consistent, bad_diff)


def _revisit_pairs(scene: Scene, step: int = 10):
    traj = scene.trajectory()
    renderer = Renderer(scene, SMALL, noise=None)
    idx = np.arange(0, len(traj), step)
    poses, stamps = traj.poses[idx], traj.timestamps[idx]
    depths = [renderer.render_depth(p) for p in poses]
    pairs = []
    for a in range(len(idx)):
        for b in range(a + 1, len(idx)):
            dist = float(np.linalg.norm(poses[a][:3, 3] - poses[b][:3, 3]))
            if stamps[b] - stamps[a] <= 5.0 or dist > 4.0:
                continue
            overlap = min(view_overlap(depths[a], poses[a], poses[b], SMALL, depths[b], stride=2),
                          view_overlap(depths[b], poses[b], poses[a], SMALL, depths[a], stride=2))
            pairs.append((dist, view_angle_deg(poses[a], poses[b]), overlap))
    return np.array(pairs)


# minimum counts of pairs > 5 s apart, centres within 2.5 m, overlap >= 0.2 both ways (sampled at 3 Hz)
_REVISITS = {"room": (100, 4), "office": (15, 40), "apartment": (50, 40)}


@pytest.mark.parametrize("name", sorted(SCENES))
def test_walks_revisit_places_from_the_same_and_the_opposite_direction(scenes, name):
    pairs = _revisit_pairs(scenes[name])
    near, real = pairs[:, 0] <= 2.5, pairs[:, 2] >= 0.2
    same = int(np.sum(near & real & (pairs[:, 1] < 30)))
    opposite = int(np.sum(near & real & (pairs[:, 1] > 90)))
    min_same, min_opposite = _REVISITS[name]
    assert same >= min_same, f"{name}: only {same} same-direction revisits"
    assert opposite >= min_opposite, f"{name}: only {opposite} opposite-direction revisits"
    if name == "office":  # out and back along the corridor: cameras facing each other
        facing = int(np.sum(real & (pairs[:, 1] > 150)))
        assert facing >= 5, f"only {facing} revisits at > 150 degrees"


@pytest.mark.parametrize("name", sorted(SCENES))
def test_walks_are_smooth_collision_free_and_return_to_the_start(scenes, name):
    scene = scenes[name]
    traj = scene.trajectory()
    assert np.allclose(np.diff(traj.timestamps), 1 / 30.0)
    speed = np.linalg.norm(np.diff(traj.positions, axis=0), axis=1) * 30.0
    assert 0.3 <= np.median(speed) <= 0.8 and speed.max() < 1.0
    rel = np.einsum("nji,njk->nik", traj.poses[:-1, :3, :3], traj.poses[1:, :3, :3])
    turn = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1))) * 30.0
    assert turn.max() < 75.0
    assert 1.25 <= traj.positions[:, 2].min() and traj.positions[:, 2].max() <= 1.65
    assert scene.distance_to_surfaces(traj.positions).min() > 0.3
    assert np.linalg.norm(traj.positions[-1] - traj.positions[0]) < 0.15
    assert view_angle_deg(traj.poses[0], traj.poses[-1]) < 10.0
    R = traj.poses[:, :3, :3]
    assert np.allclose(np.einsum("nij,nik->njk", R, R), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)


def test_trajectory_length_can_be_cut(scenes):
    scene = scenes["room"]
    head = scene.trajectory(20, start_time=5.0)
    assert len(head) == 20 and head.timestamps[0] == 5.0
    assert np.array_equal(head.poses, scene.trajectory().poses[:20])
    with pytest.raises(ValueError, match="n_frames"):
        scene.trajectory(scene.n_frames + 1)


@pytest.mark.parametrize("name", sorted(SCENES))
def test_textures_are_rich_enough_for_sift(scenes, name):
    scene = scenes[name]
    traj = scene.trajectory()
    renderer = Renderer(scene, QVGA)
    sift = cv2.SIFT_create()
    counts = []
    for i in np.linspace(0, len(traj) - 1, 6).astype(int):
        grey = cv2.cvtColor(renderer.render(traj.poses[i], frame_rng(0, i)).rgb, cv2.COLOR_RGB2GRAY)
        counts.append(len(sift.detect(grey, None)))
    assert min(counts) >= 100, counts
    if name == "room":
        full = Renderer(scene, camera_intrinsics()).render(traj.poses[0], frame_rng(0, 0)).rgb
        assert len(sift.detect(cv2.cvtColor(full, cv2.COLOR_RGB2GRAY), None)) >= 300


def test_places_look_different_except_the_deliberate_twins(scenes):
    keys = [s.key for s in scenes["apartment"].surfaces]
    assert len(set(k for k in keys if not k.startswith("twin-"))) == sum(not k.startswith("twin-") for k in keys)
    twins = [k for k in keys if k.startswith("twin-cabinet/front")]
    assert len(twins) == 2  # the same cabinet in two rooms
    posters = [d for s in scenes["apartment"].surfaces for d in s.decals if d.key == "twin-poster"]
    assert len(posters) == 2


def test_depth_noise_is_kinect_like():
    scene = _box_scene((8.0, 6.0, 2.6))
    renderer = Renderer(scene, QVGA, noise=KinectNoise())
    T = _pose((5.0, 3.0, 1.3), (1, 0, 0))  # 3 m from the east wall
    view = renderer.render(T, frame_rng(0, 0))
    wall = view.depth_clean > 2.99
    err = (view.depth_noisy - view.depth_clean)[wall & (view.depth_noisy > 0)]
    sigma = KinectNoise().sigma(3.0)
    assert 0.5 * sigma < err.std() < 3.0 * sigma
    holes = float(np.mean(view.depth_noisy == 0))
    assert 0.001 < holes < 0.3
    values = np.unique(view.depth_noisy[wall & (view.depth_noisy > 0)])
    assert len(values) < 20  # disparity quantisation: a handful of depth levels near 3 m
    far = renderer.render(_pose((0.5, 3.0, 1.3), (1, 0, 0)), frame_rng(0, 1))
    assert np.all(far.depth_noisy[far.depth_clean > 6.2] == 0)  # beyond the sensor's range


def test_render_dataset_writes_a_consistent_tum_folder(tmp_path):
    result = render_dataset(tmp_path / "room", scene="room", seed=0, width=160, height=120, n_frames=6,
                            layout="tum", progress=False)
    out = result.out_dir
    assert result.n_frames == 6 and result.intrinsics == SMALL and result.frames_per_second > 0
    assert len(list((out / "rgb").glob("*.png"))) == 6 and len(list((out / "depth").glob("*.png"))) == 6
    meta = json.loads((out / "synth.json").read_text())
    assert meta["scene"] == "room" and meta["n_frames"] == 6
    gt = [line.split() for line in (out / "groundtruth.txt").read_text().splitlines() if not line.startswith("#")]
    depth_rows = [line.split() for line in (out / "depth.txt").read_text().splitlines() if not line.startswith("#")]
    scene = build_scene("room", 0)
    pose = scene.trajectory(6).poses[3]
    assert np.allclose([float(v) for v in gt[3][1:4]], pose[:3, 3], atol=1e-9)
    raw = cv2.imread(str(out / depth_rows[3][1]), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    clean = Renderer(scene, SMALL, noise=None).render_depth(pose)
    ok = raw > 0
    assert ok.mean() > 0.8
    assert np.median(np.abs(raw[ok] / 5000.0 - clean[ok])) < 0.02  # same metric frame as the GT


def test_render_dataset_stride_keeps_every_nth_pose_of_the_walk(tmp_path):
    result = render_dataset(tmp_path / "room", scene="room", seed=0, width=80, height=60, n_frames=9, stride=3,
                            progress=False)
    assert result.n_frames == 3
    meta = json.loads((result.out_dir / "synth.json").read_text())
    assert meta["rate_hz"] == pytest.approx(10.0)
    gt = [line.split() for line in (result.out_dir / "groundtruth.txt").read_text().splitlines()
          if not line.startswith("#")]
    walk = build_scene("room", 0).trajectory(9, start_time=SYNTH_START_TIME)
    for k in range(3):
        assert float(gt[k][0]) == pytest.approx(walk.timestamps[3 * k], abs=1e-6)
        assert np.allclose([float(v) for v in gt[k][1:4]], walk.poses[3 * k][:3, 3], atol=1e-9)
    with pytest.raises(ValueError, match="stride"):
        render_dataset(tmp_path / "bad", scene="room", width=80, height=60, n_frames=3, stride=0, progress=False)


# -- sensor presets ----------------------------------------------------------------------------

TINY = camera_intrinsics(80, 60)


def _walk(scene: Scene) -> Trajectory:
    return scene.trajectory(None, start_time=SYNTH_START_TIME)


def _backproject(depth: np.ndarray, k, T_world_cam: np.ndarray) -> np.ndarray:
    """World points (N, 3) of the valid pixels of ``depth`` seen with intrinsics k from T_world_cam."""
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    p = np.stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z], 1)
    return p @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]


def _fit_correction(scene: Scene, points_cam: np.ndarray, T_world_cam: np.ndarray, iters: int = 12) -> np.ndarray:
    """The rigid C (4x4) that puts T_world_cam @ C @ points_cam onto the scene's surfaces
    (point-to-plane Gauss-Newton against the true mesh)."""
    C = np.eye(4)
    for _ in range(iters):
        p = points_cam @ C[:3, :3].T + C[:3, 3]
        w = p @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
        closest = scene.raycaster.compute_closest_points(o3d.core.Tensor(w.astype(np.float32)))
        n_world = closest["primitive_normals"].numpy().astype(np.float64)
        r = np.einsum("ij,ij->i", w - closest["points"].numpy(), n_world)
        n = n_world @ T_world_cam[:3, :3]
        keep = np.abs(r) < 0.1
        x = np.linalg.lstsq(np.concatenate([np.cross(p, n), n], 1)[keep], -r[keep], rcond=None)[0]
        step = np.eye(4)
        step[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix()
        step[:3, 3] = x[3:]
        C = step @ C
    return C


def _angle_deg(T: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(T[:3, :3]).as_rotvec())))


def test_ideal_sensor_renders_exactly_what_the_renderer_did(tmp_path, scenes):
    scene = scenes["room"]
    walk = _walk(scene)
    assert SENSORS["ideal"].ideal and SensorModel("neutral").ideal
    assert not any(SENSORS[name].ideal for name in SENSORS if name != "ideal")
    # the sensor path with a neutral model degenerates to the plain renderer, bit for bit
    plain = list(Renderer(scene, TINY).render_sequence(walk.poses[:3], 0))
    neutral = list(SensorRenderer(scene, SensorModel("neutral"), 80, 60).render_sequence(walk, walk.timestamps[:3], 0))
    for a, b in zip(plain, neutral):
        assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth_clean, b.depth_clean)
        assert np.array_equal(a.depth_noisy, b.depth_noisy)
    # and render_dataset's default and sensor="ideal" write exactly the renderer's images
    default = render_dataset(tmp_path / "default", "room", width=80, height=60, n_frames=3, progress=False).out_dir
    ideal = render_dataset(tmp_path / "ideal", "room", width=80, height=60, n_frames=3, progress=False,
                           sensor="ideal").out_dir
    files = sorted(p.relative_to(default) for p in default.rglob("*.*") if p.name != "synth.json")
    assert len(files) == 10 and all((default / f).read_bytes() == (ideal / f).read_bytes() for f in files)
    rgb = sorted((ideal / "rgb").glob("*.png"))
    depth = sorted((ideal / "depth").glob("*.png"))
    for view, rgb_file, depth_file in zip(plain, rgb, depth):
        assert np.array_equal(cv2.cvtColor(cv2.imread(str(rgb_file)), cv2.COLOR_BGR2RGB), view.rgb)
        assert np.array_equal(cv2.imread(str(depth_file), cv2.IMREAD_UNCHANGED), depth_to_uint16(view.depth_noisy, 5000.0))


def test_unregistered_depth_is_the_depth_cameras_not_the_colour_cameras(scenes):
    scene = scenes["office"]
    walk = _walk(scene)
    i = 200
    t = walk.timestamps[i]
    preset = SENSORS["kinect-unregistered"]
    model = replace(preset, depth_bias_per_m=0.0)  # geometry and timing only
    rig = SensorRenderer(scene, model, 80, 60, noise=None)
    poses = rig.camera_poses(walk, t)
    assert np.array_equal(poses.colour, walk.poses[i])  # the ground truth is the colour camera
    late = interpolate_poses(walk.timestamps, walk.poses, t + preset.depth_time_offset_s)
    assert np.allclose(poses.depth, late @ model.extrinsic(), atol=1e-12)
    assert np.allclose(model.extrinsic()[:3, 3], preset.depth_position_m)
    assert rig.colour_intrinsics == TINY and rig.depth_intrinsics.fx == pytest.approx(TINY.fx * preset.depth_focal_scale)
    depth = rig.render(walk, t).depth_noisy
    assert np.mean(depth > 0) > 0.95
    # with the depth camera's own pose and intrinsics the pixels lie on the surfaces ...
    right = scene.distance_to_surfaces(_backproject(depth, rig.depth_intrinsics, poses.depth))
    assert np.median(right) < 1e-4 and np.percentile(right, 99) < 1e-3
    # ... with what the dataset claims (colour intrinsics, colour pose) they do not
    wrong = scene.distance_to_surfaces(_backproject(depth, TINY, poses.colour))
    assert np.median(wrong) > 0.005
    # with equal intrinsics and no time offset, the error is exactly the configured extrinsic
    rigid_only = replace(model, depth_focal_scale=1.0, depth_principal_offset_px=(0.0, 0.0), depth_time_offset_s=0.0)
    depth = SensorRenderer(scene, rigid_only, 80, 60, noise=None).render(walk, t).depth_noisy
    C = _fit_correction(scene, _backproject(depth, TINY, np.eye(4)), poses.colour)
    error = np.linalg.inv(preset.extrinsic()) @ C
    assert np.linalg.norm(error[:3, 3]) < 0.001 and _angle_deg(error) < 0.02, (C[:3, 3], _angle_deg(C))
    assert np.linalg.norm(C[:3, 3]) == pytest.approx(0.025, abs=0.001) and _angle_deg(C) > 0.4


def test_registered_depth_is_reprojected_into_the_colour_camera_imperfectly(scenes):
    scene = scenes["room"]
    walk = _walk(scene)
    i = 100
    k = camera_intrinsics(160, 120)
    ideal = Renderer(scene, k, noise=None).render_depth(walk.poses[i])
    geometry_only = {"depth_time_offset_s": 0.0, "depth_bias_per_m": 0.0}

    def error(model: SensorModel):
        depth = SensorRenderer(scene, model, 160, 120, noise=None).render(walk, walk.timestamps[i]).depth_noisy
        ok = (depth > 0) & (ideal > 0)
        return float(np.median(np.abs(depth - ideal)[ok])), float(np.mean(depth == 0))

    registered = replace(SENSORS["kinect-registered"], **geometry_only)
    perfect = replace(registered, registration_position_error_m=(0.0, 0.0, 0.0),
                      registration_rotation_error_deg=(0.0, 0.0, 0.0))
    unregistered = replace(SENSORS["kinect-unregistered"], **geometry_only)
    e_perfect, holes = error(perfect)
    e_registered, _ = error(registered)
    e_unregistered, unregistered_holes = error(unregistered)
    assert e_perfect < 0.004  # only the nearest-pixel splatting
    assert e_perfect + 0.001 < e_registered < 0.008  # the miscalibrated extrinsic shows
    assert e_unregistered > 0.01
    assert 0.01 < holes < 0.15 and unregistered_holes == 0.0  # shadows and borders nothing lands on


def test_a_calibrated_unregistered_render_is_registered_by_the_reader(tmp_path):
    """kinect-unregistered-calibrated writes its depth camera (with the registration's
    miscalibration) into intrinsics.json; the TUM reader then registers depth on load, so frames
    read from it pair colour with depth about as well as the driver-registered preset's do, and far
    better than the same render read as one camera."""
    from slam.config import DatasetConfig
    from slam.io import open_dataset

    def frames(sensor: str):
        result = render_dataset(tmp_path / sensor, scene="room", seed=0, width=160, height=120, n_frames=12,
                                sensor=sensor, progress=False)
        return open_dataset(result.out_dir, DatasetConfig())

    calibrated = frames("kinect-unregistered-calibrated")
    data = json.loads((calibrated.root / "intrinsics.json").read_text())
    assert set(data["depth_camera"]) >= {"width", "height", "intrinsic_matrix", "T_color_depth"}
    assert calibrated.depth_registration is not None
    truth = frames("kinect-registered")  # the same defects, registered by the "driver"
    # the same depth read as one camera: the calibration dropped from a copy of intrinsics.json
    del data["depth_camera"]
    (calibrated.root / "intrinsics.json").write_text(json.dumps(data))
    as_one = open_dataset(calibrated.root, DatasetConfig())

    def median_error(ds) -> float:
        errors = []
        for k in (3, 8):
            d, t = ds[k].depth, truth[k].depth
            ok = (d > 0) & (t > 0)
            errors.append(np.median(np.abs(d - t)[ok]))
        return float(np.mean(errors))

    e_registered, e_one = median_error(calibrated), median_error(as_one)
    assert e_registered < 0.5 * e_one, (e_registered, e_one)


def test_depth_is_sampled_later_at_the_interpolated_pose(scenes):
    scene = scenes["room"]
    walk = _walk(scene)
    i, dt = 150, 0.02
    a = dt * 30.0 % 1.0  # 0.6 of the way to the next sample
    mid = interpolate_poses(walk.timestamps, walk.poses, walk.timestamps[i] + dt)
    assert np.allclose(mid[:3, 3], (1 - a) * walk.poses[i + 0][:3, 3] + a * walk.poses[i + 1][:3, 3])
    step = _angle_deg(walk.poses[i].T @ walk.poses[i + 1])
    assert _angle_deg(walk.poses[i].T @ mid) == pytest.approx(a * step, rel=1e-3)
    assert _angle_deg(mid.T @ walk.poses[i + 1]) == pytest.approx((1 - a) * step, rel=1e-3)
    assert np.array_equal(interpolate_poses(walk.timestamps, walk.poses, walk.timestamps[7]), walk.poses[7])
    ends = interpolate_poses(walk.timestamps, walk.poses, [walk.timestamps[0] - 1.0, walk.timestamps[-1] + 1.0])
    assert np.array_equal(ends, walk.poses[[0, -1]])  # held at the ends
    rig = SensorRenderer(scene, SensorModel("late", depth_time_offset_s=dt), 80, 60, noise=None)
    view = rig.render(walk, walk.timestamps[i])
    plain = Renderer(scene, TINY, noise=None)
    assert np.array_equal(view.rgb, plain.render(walk.poses[i]).rgb)  # colour at the stamp
    at_late, at_stamp = plain.render_depth(mid), plain.render_depth(walk.poses[i])
    assert np.abs(view.depth_clean - at_late).max() < 1e-4
    assert np.abs(view.depth_clean - at_stamp).mean() > 20 * np.abs(view.depth_clean - at_late).mean() + 1e-3


def test_rolling_shutter_exposes_each_row_at_its_own_time(scenes):
    scene = scenes["room"]
    walk = _walk(scene)
    i, readout = 150, 0.03
    rig = SensorRenderer(scene, SensorModel("rs", rolling_shutter_s=readout), 80, 60, noise=None)
    poses = rig.camera_poses(walk, walk.timestamps[i])
    assert poses.colour.shape == (60, 4, 4)
    for row, offset in ((0, -readout / 2), (59, readout / 2)):
        assert np.allclose(poses.colour[row], interpolate_poses(walk.timestamps, walk.poses, walk.timestamps[i] + offset))
    view = rig.render(walk, walk.timestamps[i])
    plain = Renderer(scene, TINY, noise=None)
    for row in (0, 30, 59):
        assert np.abs(view.depth_clean[row] - plain.render_depth(poses.colour[row])[row]).max() < 1e-4
    assert np.abs(view.depth_clean[0] - plain.render_depth(walk.poses[i])[0]).max() > 0.01


def test_depth_bias_grows_with_range():
    scene = _box_scene((9.0, 6.0, 2.6))
    T = _pose((0.4, 3.0, 1.4), (1, 0, -0.35))  # along the long axis, tilted down: floor from 1.5 to 8 m
    still = Trajectory([0.0, 1.0], [T, T])
    model = SENSORS["kinect-unregistered"]
    view = SensorRenderer(scene, model, 160, 120).render(still, 0.5, frame_rng(0, 0))
    ok = (view.depth_noisy > 0) & (view.depth_clean > 0)
    z, ratio = view.depth_clean[ok], view.depth_noisy[ok] / view.depth_clean[ok]
    means = []
    for lo, hi in ((1.0, 2.0), (2.0, 3.0), (3.0, 4.5)):
        sel = (z >= lo) & (z < hi)
        assert sel.sum() > 500
        expected = model.depth_scale * (1 + model.depth_bias_per_m * z[sel].mean())
        assert ratio[sel].mean() == pytest.approx(expected, abs=0.002)
        means.append((z[sel].mean(), ratio[sel].mean()))
    slope = (means[-1][1] - means[0][1]) / (means[-1][0] - means[0][0])
    assert slope == pytest.approx(model.depth_bias_per_m, rel=0.3)  # 0.5 % per metre
    ideal = SensorRenderer(scene, replace(model, depth_bias_per_m=0.0), 160, 120).render(still, 0.5, frame_rng(0, 0))
    ok = (ideal.depth_noisy > 0) & (ideal.depth_clean > 4.0)
    assert abs(np.mean(ideal.depth_noisy[ok] / ideal.depth_clean[ok]) - 1.0) < 0.003


def test_synth_json_records_the_sensor_and_its_conventions(tmp_path):
    result = render_dataset(tmp_path / "reg", "room", width=80, height=60, n_frames=3, progress=False,
                            sensor="kinect-registered")
    assert result.sensor == "kinect-registered"
    meta = json.loads((result.out_dir / "synth.json").read_text())
    model = SENSORS["kinect-registered"]
    recorded = meta["sensor"]
    assert recorded["name"] == "kinect-registered"
    for key, value in asdict(model).items():
        assert recorded[key] == (list(value) if isinstance(value, tuple) else value), key
    assert np.allclose(recorded["T_color_depth"], model.extrinsic())
    assert np.allclose(recorded["T_color_depth_registration"], model.registration_extrinsic())
    assert "colour camera" in recorded["conventions"]["ground_truth"]
    # what a reader sees: the colour camera's intrinsics and poses
    assert json.loads((result.out_dir / "intrinsics.json").read_text()) == TINY.to_open3d_json()
    gt = [line.split() for line in (result.out_dir / "groundtruth.txt").read_text().splitlines() if line[0] != "#"]
    walk = build_scene("room", 0).trajectory(3)
    assert np.allclose([[float(v) for v in row[1:4]] for row in gt], walk.poses[:, :3, 3], atol=1e-9)
    ideal_meta = json.loads((render_dataset(tmp_path / "ideal", "room", width=80, height=60, n_frames=1,
                                            progress=False).out_dir / "synth.json").read_text())
    assert ideal_meta["sensor"]["name"] == "ideal"
    with pytest.raises(SlamError, match="kinect-unregistered"):
        render_dataset(tmp_path / "bad", "room", width=80, height=60, n_frames=1, sensor="kinect-v9")


def test_cli_rejects_an_unknown_sensor_listing_the_presets(tmp_path):
    result = CliRunner().invoke(cli, ["synth", str(tmp_path / "out"), "--sensor", "bad"], obj={})
    assert result.exit_code == 2, result.output
    assert "'bad'" in result.output and all(name in result.output for name in SENSORS)
    assert not (tmp_path / "out").exists()
    for command in ("synth", "demo"):  # the hand-written help lists every preset
        text = " ".join(CliRunner().invoke(cli, [command, "--help"], obj={}).output.split()).replace("- ", "-")
        assert all(name in text for name in SENSORS), command

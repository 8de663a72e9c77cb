"""TSDF fusion on a rendered synthetic room with exact poses and clean depth."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from slam.backend.mapping import MappingConfig, TSDFMap, fuse
from slam.synth import Renderer, Scene, build_scene, camera_intrinsics
from slam.types import Intrinsics

VOXEL = 0.02


@dataclass
class Views:
    scene: Scene
    intrinsics: Intrinsics
    rgb: list[np.ndarray]
    depth: list[np.ndarray]
    poses: np.ndarray

    def frames(self, poses: np.ndarray | None = None):
        poses = self.poses if poses is None else poses
        return list(zip(self.rgb, self.depth, poses))


@pytest.fixture(scope="module")
def views() -> Views:
    """8 views, half a second apart, of the synthetic room at 320x240, noise-free."""
    scene = build_scene("room", seed=0)
    intrinsics = camera_intrinsics(320, 240)
    renderer = Renderer(scene, intrinsics, noise=None, rgb_noise=0.0)
    poses = scene.trajectory(120).poses[::15]
    rendered = [renderer.render(T) for T in poses]
    return Views(scene, intrinsics, [v.rgb for v in rendered], [v.depth_clean for v in rendered], poses)


def config(**overrides) -> MappingConfig:
    return MappingConfig(**{"voxel_size": VOXEL, "depth_max": 4.5, **overrides})


def surface_error(views: Views, mesh: o3d.geometry.TriangleMesh) -> np.ndarray:
    """Distance (m) of each mesh vertex to the true scene surface."""
    return views.scene.distance_to_surfaces(np.asarray(mesh.vertices))


def test_fused_mesh_lies_on_the_true_surface(views: Views):
    tsdf = fuse(views.frames(), views.intrinsics, config())
    assert tsdf.frames_integrated == len(views.poses)
    mesh = tsdf.extract_mesh()
    assert len(mesh.vertices) > 5000 and len(mesh.triangles) > 5000
    assert mesh.has_vertex_colors() and mesh.has_vertex_normals()
    error = surface_error(views, mesh)
    assert np.median(error) < 0.5 * VOXEL
    assert np.percentile(error, 95) < 2 * VOXEL


def test_wrong_poses_give_a_worse_surface(views: Views):
    rng = np.random.default_rng(0)
    shifted = views.poses.copy()
    for T in shifted[1::2]:  # every other frame 3 deg / 5 cm off
        T[:3, :3] = T[:3, :3] @ Rotation.from_rotvec(np.radians(3.0) * rng.normal(size=3) / np.sqrt(3)).as_matrix()
        T[:3, 3] += 0.05 * rng.normal(size=3) / np.sqrt(3)
    good = surface_error(views, fuse(views.frames(), views.intrinsics, config()).extract_mesh())
    bad = surface_error(views, fuse(views.frames(shifted), views.intrinsics, config()).extract_mesh())
    assert np.percentile(bad, 90) > 2.0 * np.percentile(good, 90)
    assert np.mean(bad) > 1.5 * np.mean(good)


def test_mesh_colours_match_the_images(views: Views):
    """Project the mesh into a fused view: its vertex colours are that image's colours there."""
    mesh = fuse(views.frames(), views.intrinsics, config()).extract_mesh()
    k = views.intrinsics
    T = views.poses[3]
    p = (np.asarray(mesh.vertices) - T[:3, 3]) @ T[:3, :3]  # world -> camera
    z = p[:, 2]
    front = z > 0.3
    u = np.round(k.fx * p[front, 0] / z[front] + k.cx).astype(int)
    v = np.round(k.fy * p[front, 1] / z[front] + k.cy).astype(int)
    inside = (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)
    u, v, zf = u[inside], v[inside], z[front][inside]
    visible = np.abs(views.depth[3][v, u] - zf) < VOXEL  # not hidden behind another surface
    assert visible.sum() > 2000
    colours = np.asarray(mesh.vertex_colors)[front][inside][visible]
    seen = views.rgb[3][v[visible], u[visible]] / 255.0
    assert np.median(np.abs(colours - seen)) < 0.08
    assert colours.std() > 0.05  # not one flat colour
    # Channel order: the red-blue contrast of the mesh follows the image's (RGB, not BGR).
    red_blue_mesh, red_blue_image = colours[:, 0] - colours[:, 2], seen[:, 0] - seen[:, 2]
    assert red_blue_image.std() > 0.02
    assert np.corrcoef(red_blue_mesh, red_blue_image)[0, 1] > 0.8


def test_weight_threshold_counts_views(views: Views):
    """Each fused frame adds 1 to the weight of the voxels it sees, and Open3D meshes a voxel only
    when its weight is strictly above the threshold: Open3D's default 3.0 needs 4 views, the
    default 1.0 needs 2, 0.5 meshes a single view."""
    def vertices(n_frames: int, threshold: float) -> int:
        tsdf = fuse(views.frames()[:n_frames], views.intrinsics, config(weight_threshold=threshold))
        return len(tsdf.extract_mesh().vertices)

    assert MappingConfig().weight_threshold == 1.0
    assert vertices(1, 0.5) > 2000
    assert vertices(1, 1.0) == 0
    assert vertices(2, 1.0) > 2000
    assert vertices(3, 3.0) == 0
    assert vertices(4, 3.0) > 2000


def test_hash_map_grows_from_a_small_block_count(views: Views):
    small = fuse(views.frames(), views.intrinsics, config(block_count=16))
    large = fuse(views.frames(), views.intrinsics, config(block_count=4000))
    assert small.allocated_blocks > 16 and small.active_blocks > 16
    assert small.active_blocks == large.active_blocks
    assert abs(len(small.extract_mesh().vertices) - len(large.extract_mesh().vertices)) <= 10
    # float32 tsdf, uint16 weight, uint16 RGB: 12 bytes a voxel
    assert small.memory_bytes == small.allocated_blocks * MappingConfig().block_resolution**3 * 12


def test_integrate_every_scale_and_missing_poses(views: Views):
    frames = views.frames()
    frames[2] = (frames[2][0], frames[2][1], np.full((4, 4), np.nan))  # no pose for this frame
    tsdf = fuse(frames, views.intrinsics, config(integrate_every=2))  # frames 0, 2, 4, 6; 2 skipped
    assert tsdf.frames_integrated == 3

    half = fuse(views.frames(), views.intrinsics, config(scale=0.5, voxel_size=0.03))
    assert half.fusion_intrinsics.width == 160
    error = surface_error(views, half.extract_mesh())
    assert len(error) > 1000 and np.percentile(error, 95) < 2 * 0.03


def test_bad_input_is_refused(views: Views):
    tsdf = TSDFMap(views.intrinsics, config())
    with pytest.raises(ValueError, match="expected rgb"):
        tsdf.integrate(views.rgb[0][:100], views.depth[0][:100], views.poses[0])
    with pytest.raises(ValueError, match="finite"):
        tsdf.integrate(views.rgb[0], views.depth[0], np.full((4, 4), np.nan))
    assert tsdf.frames_integrated == 0 and len(tsdf.extract_mesh().vertices) == 0


def test_write_mesh_gives_a_ply_open3d_reads(views: Views, tmp_path: Path):
    tsdf = fuse(views.frames()[:3], views.intrinsics, config())
    path = tmp_path / "out" / "mesh.ply"
    mesh = tsdf.write_mesh(path)
    assert [p.name for p in path.parent.iterdir()] == ["mesh.ply"]  # no temp file left
    back = o3d.io.read_triangle_mesh(str(path))
    assert len(back.vertices) == len(mesh.vertices) > 0
    assert len(back.triangles) == len(mesh.triangles)
    assert back.has_vertex_colors()
    np.testing.assert_allclose(np.asarray(back.vertices), np.asarray(mesh.vertices), atol=1e-6)
    np.testing.assert_allclose(np.asarray(back.vertex_colors), np.asarray(mesh.vertex_colors), atol=1 / 255)
    with pytest.raises(ValueError):
        tsdf.write_mesh(tmp_path / "mesh.obj")


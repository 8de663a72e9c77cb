"""Fusion: time and mesh quality of MappingConfig variants on the same frames and poses.

Each variant (``key=value`` MappingConfig overrides, several separated by commas; the empty
variant is the default) fuses the same preloaded frames at the same poses: the ground truth of
a rendered dataset, or a trajectory file given with ``--poses`` (e.g. a run's trajectory.tum on
real data). Printed per variant: frames fused, integration time (ms a frame, Open3D on every
core as ``TSDFMap.integrate`` runs it), mesh extraction time, vertices, and

- on a rendered scene, accuracy: the distance from the mesh's vertices to the scene's true
  surfaces (median, 90th and 99th percentile, mm); and completeness: the share of the true
  surface the camera saw (every 10th frame's depth pixels on a 8-pixel grid, back-projected at
  the ground truth and moved to the nearest point of the scene's triangles) within 1 cm / 2 cm
  of the mesh;
- agreement with the first variant: the share of its vertices within 1 cm / 2 cm of this
  variant's mesh (the first variant against itself is 1.0);
- colour against the first variant: the mean absolute RGB difference (0-255) between each of
  its vertices and the nearest vertex of this mesh;
- on any data, how well the mesh explains the depth it was fused from: every 10th frame's depth
  against the mesh's depth cast from the same pose (Open3D's RaycastingScene), the share of
  its valid pixels whose cast depth is within 2 cm, and the median |difference| of those (mm).
  A truncation band too thin for the poses' errors leaves holes and double surfaces, which
  lower the share.

    python benchmarks/fusion_quality.py synth:office:300:kinect-registered
    python benchmarks/fusion_quality.py ../shared/data/tum_fr1_rpy --poses OUT/trajectory.tum \
        --variant "" --variant integrate_every=2

Prints one table; nothing is asserted.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import commit, format_table, machine_line, parse_synthetic, parse_variant, render_synthetic

DEFAULT_VARIANTS = ["", "integrate_every=2", "integrate_every=3", "trunc_voxel_multiplier=4",
                    "scale=0.5"]


def fuse_variant(frames, poses, intrinsics, overrides: dict):
    """(frames fused, integration s, extraction s, legacy mesh) for one variant."""
    from slam.backend.mapping import TSDFMap
    from slam.config import MappingConfig

    config = MappingConfig(**overrides)
    tsdf = TSDFMap(intrinsics, config)
    picks = range(0, len(frames), config.integrate_every)
    start = time.perf_counter()
    for k in picks:
        tsdf.integrate(frames[k].rgb, frames[k].depth, poses[k])
    integrated = time.perf_counter() - start
    start = time.perf_counter()
    mesh = tsdf.extract_mesh()
    return len(picks), integrated, time.perf_counter() - start, mesh


def raycasting_scene(mesh):
    """Open3D's RaycastingScene of a legacy mesh (distances and cast depth against it)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return scene


def distance_to(scene, points: np.ndarray) -> np.ndarray:
    """Distance (m) from points (N, 3) to the triangles of a :func:`raycasting_scene`."""
    import open3d as o3d

    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()

def seen_surface(scene, frames, poses, intrinsics, step: int = 10, grid: int = 8) -> np.ndarray:
    """Points (N, 3) of the scene's true surfaces that the frames saw (see the module doc)."""
    import open3d as o3d

    k = intrinsics
    points = []
    for f in range(0, len(frames), step):
        depth = frames[f].depth[::grid, ::grid]
        v, u = np.nonzero(depth > 0)
        z = depth[v, u]
        cam = np.stack([(u * grid - k.cx) * z / k.fx, (v * grid - k.cy) * z / k.fy, z], axis=1)
        points.append(cam @ poses[f][:3, :3].T + poses[f][:3, 3])
    query = o3d.core.Tensor(np.concatenate(points).astype(np.float32))
    return scene.raycaster.compute_closest_points(query)["points"].numpy()


def depth_explained(scene, frames, poses, intrinsics, step: int = 10) -> tuple[float, float]:
    """(share of valid depth pixels the cast depth of a :func:`raycasting_scene` is within 2 cm of, median |difference|
    of those in mm) over every ``step``-th frame."""
    import open3d as o3d

    k = intrinsics
    K = o3d.core.Tensor(k.matrix, o3d.core.float64)
    near, diffs, total = 0, [], 0
    for f in range(0, len(frames), step):
        rays = scene.create_rays_pinhole(K, o3d.core.Tensor(np.linalg.inv(poses[f]), o3d.core.float64), k.width, k.height)
        t = scene.cast_rays(rays)["t_hit"].numpy()
        direction = rays.numpy()[..., 3:]
        # t_hit is along unit-less ray directions: the depth is t times the direction's z in the camera
        z_dir = (direction @ np.linalg.inv(poses[f])[:3, :3].T)[..., 2]
        cast = t * z_dir
        depth = frames[f].depth
        valid = depth > 0
        total += int(valid.sum())
        diff = np.abs(cast - depth)[valid & np.isfinite(cast)]
        close = diff <= 0.02
        near += int(close.sum())
        diffs.append(diff[close])
    return near / max(total, 1), float(np.median(np.concatenate(diffs)) * 1000.0) if near else float("nan")


def colour_difference(reference, mesh) -> float:
    """Mean absolute RGB difference (0-255) of each reference vertex to the nearest vertex of mesh."""
    from scipy.spatial import cKDTree

    _, nearest = cKDTree(np.asarray(mesh.vertices)).query(np.asarray(reference.vertices))
    diff = np.abs(np.asarray(reference.vertex_colors) - np.asarray(mesh.vertex_colors)[nearest])
    return float(diff.mean() * 255.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", help="a folder or synth:SCENE[:FRAMES[:SENSOR]] (rendered at 640x480)")
    parser.add_argument("--poses", type=Path, default=None,
                        help="a TUM trajectory with a pose for every frame (default: the ground truth)")
    parser.add_argument("--variant", action="append", default=None, help="MappingConfig overrides")
    parser.add_argument("--synth-dir", type=Path, default=None, help="where rendered datasets are kept")
    args = parser.parse_args()

    from slam.io import open_dataset
    from slam.io.trajectory import read_tum

    scene = None
    if parse_synthetic(args.dataset):
        folder = render_synthetic(args.dataset, args.synth_dir or Path(tempfile.mkdtemp(prefix="slam-fusion-")))
        from slam.synth import build_scene

        scene = build_scene(parse_synthetic(args.dataset)[0], seed=0)
    else:
        folder = Path(args.dataset)
    dataset = open_dataset(folder)
    frames = [dataset[k] for k in range(len(dataset))]
    if args.poses is not None:
        trajectory = read_tum(args.poses)
        if len(trajectory.poses) != len(frames):
            raise SystemExit(f"{args.poses} has {len(trajectory.poses)} poses, the dataset {len(frames)} frames")
        poses = trajectory.poses
    else:
        if dataset.ground_truth is None or len(dataset.ground_truth.poses) != len(frames):
            raise SystemExit(f"{folder}: no ground-truth pose for every frame; give --poses")
        poses = dataset.ground_truth.poses

    print(machine_line(), flush=True)
    print(f"# commit {commit()}; {folder.name}, {len(frames)} frames, poses from "
          f"{args.poses or 'the ground truth'}", flush=True)
    seen = None if scene is None else seen_surface(scene, frames, poses, dataset.intrinsics)
    header = ["variant", "fused", "integrate ms/frame", "integrate s", "extract s", "vertices",
              "accuracy median / p90 / p99 (mm)", "true surface @1 / 2 cm", "first variant's @1 / 2 cm",
              "colour diff", "depth explained @2 cm / median (mm)"]
    rows = []
    reference = None
    for text in args.variant if args.variant is not None else DEFAULT_VARIANTS:
        fused, integrated, extracted, mesh = fuse_variant(frames, poses, dataset.intrinsics, parse_variant(text))
        vertices = np.asarray(mesh.vertices)
        cast = raycasting_scene(mesh)  # one per mesh, for every measure against it
        accuracy = completeness = "-"
        if scene is not None:
            d = scene.distance_to_surfaces(vertices) * 1000.0
            accuracy = " / ".join(f"{v:.1f}" for v in np.percentile(d, [50, 90, 99]))
            covered = distance_to(cast, seen)
            completeness = f"{np.mean(covered <= 0.01):.3f} / {np.mean(covered <= 0.02):.3f}"
        if reference is None:
            reference = mesh
        near = distance_to(cast, np.asarray(reference.vertices))
        rows.append([text or "default", fused, 1000.0 * integrated / fused, integrated, extracted, len(vertices),
                     accuracy, completeness, f"{np.mean(near <= 0.01):.3f} / {np.mean(near <= 0.02):.3f}",
                     colour_difference(reference, mesh),
                     "{:.3f} / {:.2f}".format(*depth_explained(cast, frames, poses, dataset.intrinsics))])
        print(f"# {text or 'default'} done", flush=True)
    print(format_table(header, rows))


if __name__ == "__main__":
    main()

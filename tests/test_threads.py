"""slam.threads: TSDF integration gives the same voxels on one thread and on two, so the
tracker may integrate on every core inside a deterministic run."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import open3d.core as o3c

from slam.threads import open3d_all_threads


def _integrated_voxels(threads: int) -> tuple[np.ndarray, dict]:
    """A 1 cm grid fused from 12 noisy views of a tilted plane, on ``threads`` Open3D threads;
    its block keys and voxels sorted by key (the buffer order may differ)."""
    rng = np.random.default_rng(3)
    h, w = 120, 160
    K = o3c.Tensor(np.array([[130.0, 0, 80], [0, 130.0, 60], [0, 0, 1]]))
    v, u = np.mgrid[0:h, 0:w]
    grid = o3d.t.geometry.VoxelBlockGrid(("tsdf", "weight", "color"), (o3c.float32,) * 3, ((1), (1), (3)),
                                         voxel_size=0.01, block_resolution=8, block_count=4000)
    previous = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    try:
        for k in range(12):
            depth = 1.2 + 0.002 * u + 0.001 * v + rng.normal(0, 0.004, (h, w))
            depth_mm = o3d.t.geometry.Image(o3c.Tensor(np.round(depth * 1000).astype(np.uint16)))
            colour = o3d.t.geometry.Image(o3c.Tensor(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)))
            pose = np.eye(4)
            pose[:3, 3] = [0.02 * k, -0.01 * k, 0.005 * k]
            extrinsic = o3c.Tensor(np.linalg.inv(pose))
            blocks = grid.compute_unique_block_coordinates(depth_mm, K, extrinsic, 1000.0, 3.0, 4.0)
            o3d.utility.set_max_threads(threads)
            grid.integrate(blocks, depth_mm, colour, K, extrinsic, 1000.0, 3.0, 4.0)
            o3d.utility.set_max_threads(1)
    finally:
        o3d.utility.set_max_threads(previous)
    hashmap = grid.hashmap()
    active = hashmap.active_buf_indices().numpy()
    keys = hashmap.key_tensor().numpy()[active]
    order = np.lexsort(keys.T)
    return keys[order], {n: grid.attribute(n).numpy()[active][order] for n in ("tsdf", "weight", "color")}


def test_integration_gives_the_same_voxels_on_one_thread_and_on_two():
    keys_1, voxels_1 = _integrated_voxels(1)
    keys_2, voxels_2 = _integrated_voxels(2)
    assert len(keys_1) > 100 and np.array_equal(keys_1, keys_2)
    for name in voxels_1:
        assert np.count_nonzero(voxels_1[name]) > 0, name
        assert np.array_equal(voxels_1[name], voxels_2[name]), name


def test_all_threads_lifts_only_a_one_thread_limit_and_restores_it():
    previous = o3d.utility.get_max_threads()
    try:
        o3d.utility.set_max_threads(0)
        default = o3d.utility.get_max_threads()   # every core
        o3d.utility.set_max_threads(1)
        with open3d_all_threads():
            assert o3d.utility.get_max_threads() == default
        assert o3d.utility.get_max_threads() == 1
        o3d.utility.set_max_threads(2)
        with open3d_all_threads():   # a limit the user chose is kept
            assert o3d.utility.get_max_threads() == 2
        o3d.utility.set_max_threads(1)
        try:
            with open3d_all_threads():
                raise KeyError("inside")
        except KeyError:
            pass
        assert o3d.utility.get_max_threads() == 1   # restored on error too
    finally:
        o3d.utility.set_max_threads(previous)

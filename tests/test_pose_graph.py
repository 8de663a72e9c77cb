"""Pose graph: edge convention, robust optimisation on a real trajectory, propagation, files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from slam.backend.pose_graph import (
    OdometryEdge,
    PoseGraphConfig,
    build_pose_graph,
    chain_edges,
    edge_residuals,
    graph_poses,
    loop_shares,
    optimise_keyframes,
    propagate_to_frames,
    read_g2o,
    write_g2o,
    write_pose_graph_json,
)
from slam.eval.metrics import absolute_trajectory_error
from slam.io.trajectory import read_tum
from slam.types import LoopEdge, Trajectory

_reg = o3d.pipelines.registration


def information_from_points(rng: np.random.Generator, n: int) -> np.ndarray:
    """Open3D-style information ``sum [-[p]x | I]^T [-[p]x | I]`` of n points 0.8-3 m in front."""
    z = rng.uniform(0.8, 3.0, n)
    p = np.stack([rng.uniform(-0.5, 0.5, n) * z, rng.uniform(-0.4, 0.4, n) * z, z], axis=1)
    s = p.sum(axis=0)
    skew = np.array([[0, -s[2], s[1]], [s[2], 0, -s[0]], [-s[1], s[0], 0]])
    info = np.zeros((6, 6))
    info[:3, :3] = (p**2).sum() * np.eye(3) - p.T @ p
    info[:3, 3:] = skew
    info[3:, :3] = skew.T
    info[3:, 3:] = n * np.eye(3)
    return info


def perturb(T: np.ndarray, rng: np.random.Generator, rot_deg: float, trans_m: float) -> np.ndarray:
    """T @ a random motion (per-axis Gaussian rotation vector in degrees, translation in m)."""
    delta = np.eye(4)
    delta[:3, :3] = Rotation.from_rotvec(np.radians(rng.normal(0.0, rot_deg, 3))).as_matrix()
    delta[:3, 3] = rng.normal(0.0, trans_m, 3)
    return T @ delta


def random_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.6, (n, 3))).as_matrix()
    poses[:, :3, 3] = rng.normal(0, 1.0, (n, 3))
    return poses


def relative(poses: np.ndarray, i: int, j: int) -> np.ndarray:
    return np.linalg.inv(poses[i]) @ poses[j]


def consistent_graph(seed: int = 0, n: int = 12):
    rng = np.random.default_rng(seed)
    poses = random_poses(rng, n)
    odometry = chain_edges(poses, information_from_points(rng, 500))
    loops = [LoopEdge(i, j, relative(poses, i, j), information_from_points(rng, 300))
             for i, j in [(0, n - 5), (2, n - 1), (4, n - 3)]]
    return poses, odometry, loops


# -- convention -----------------------------------------------------------------------------------


def test_consistent_graph_has_zero_residual_in_open3d():
    poses, odometry, loops = consistent_graph()
    graph = build_pose_graph(poses, odometry, loops)
    assert len(graph.nodes) == len(poses) and len(graph.edges) == len(odometry) + len(loops)
    edge = graph.edges[len(odometry)]
    assert (edge.target_node_id, edge.source_node_id, edge.uncertain) == (0, 7, True)
    assert not graph.edges[0].uncertain
    assert np.abs(edge_residuals(graph)).max() < 1e-12

    # Open3D's own optimiser on the raw graph: a consistent graph is its optimum, nothing moves
    # and no loop is pruned. With the edges reversed (T_ij as target->source) it is not.
    option = _reg.GlobalOptimizationOption(0.07, 0.25, 1.0, 0)
    criteria = _reg.GlobalOptimizationConvergenceCriteria()
    method = _reg.GlobalOptimizationLevenbergMarquardt()
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        _reg.global_optimization(graph, method, criteria, option)
    assert len(graph.edges) == len(odometry) + len(loops)
    assert np.abs(graph_poses(graph) - poses).max() < 1e-9

    reversed_graph = build_pose_graph(poses, odometry, loops)
    for e in reversed_graph.edges:
        e.source_node_id, e.target_node_id = e.target_node_id, e.source_node_id
    assert np.abs(edge_residuals(reversed_graph)).max() > 0.1
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        _reg.global_optimization(reversed_graph, method, criteria, option)
    assert np.abs(graph_poses(reversed_graph) - poses).max() > 0.05


def test_consistent_graph_stays_put_and_keeps_loops():
    poses, odometry, loops = consistent_graph(seed=1)
    result = optimise_keyframes(poses, odometry, loops)
    np.testing.assert_array_equal(result.poses, poses)
    assert result.kept_loops == [(0, 7), (2, 11), (4, 9)] and result.pruned_loops == []
    assert result.seconds >= 0.0


def test_graph_without_loops_returns_input_poses():
    rng = np.random.default_rng(2)
    poses = random_poses(rng, 30)
    segments = [0] * 12 + [1] * 18  # a tracking break between keyframes 11 and 12
    edges = chain_edges(poses, information_from_points(rng, 400), segments)
    assert [e.kind for e in edges].count("segment_link") == 1 and edges[11].kind == "segment_link"
    result = optimise_keyframes(poses, edges, [])
    assert np.abs(result.poses - poses).max() <= 1e-9
    assert result.kept_loops == [] and result.pruned_loops == []


def test_disconnected_graph_is_refused():
    rng = np.random.default_rng(3)
    poses = random_poses(rng, 6)
    edges = [e for e in chain_edges(poses, np.eye(6)) if e.i != 2]  # no edge 2-3
    with pytest.raises(ValueError, match="not connected"):
        optimise_keyframes(poses, edges, [])


# -- optimisation on a real trajectory ----------------------------------------------------------


@pytest.fixture(scope="module")
def desk_keyframes(data_dir: Path) -> Trajectory:
    """About 100 keyframes, one per second, of TUM fr2_desk (one loop around a desk)."""
    gt = read_tum(data_dir / "tum_fr2_desk_gt_only" / "groundtruth.txt")
    idx = np.linspace(0, len(gt) - 1, 100).round().astype(int)
    return Trajectory(gt.timestamps[idx], gt.poses[idx])


def drifting_odometry(truth: np.ndarray, rng: np.random.Generator, rot_deg: float, trans_m: float):
    """Odometry edges = true relative motion + per-step noise, and the poses they chain to."""
    odometry, chained = [], [truth[0]]
    for k in range(len(truth) - 1):
        T = perturb(relative(truth, k, k + 1), rng, rot_deg, trans_m)
        odometry.append(OdometryEdge(k, k + 1, T, information_from_points(rng, 3000)))
        chained.append(chained[-1] @ T)
    return odometry, np.array(chained)


def revisit_pairs(truth: np.ndarray) -> list[tuple[int, int]]:
    """Keyframe pairs > 30 keyframes apart, within 0.4 m and 25 degrees of each other."""
    centres, n = truth[:, :3, 3], len(truth)
    return [(i, j) for i in range(n) for j in range(i + 30, n)
            if np.linalg.norm(centres[i] - centres[j]) < 0.4
            and Rotation.from_matrix(relative(truth, i, j)[:3, :3]).magnitude() < np.radians(25)]


def test_loops_fix_drift_and_wrong_loops_are_pruned(desk_keyframes: Trajectory):
    rng = np.random.default_rng(0)
    truth = desk_keyframes.poses
    # Odometry: true relative motion + 1 deg / 2 cm noise per keyframe step, so the chain drifts.
    odometry, chained = drifting_odometry(truth, rng, 1.0, 0.02)

    # Correct loops between revisits, measured with 0.3 deg / 5 mm noise; wrong loops claim
    # that distant keyframes (3-4 m apart) coincide.
    centres = truth[:, :3, 3]
    revisits = revisit_pairs(truth)
    assert len(revisits) > 20
    chosen = [revisits[k] for k in sorted(rng.choice(len(revisits), 15, replace=False))]
    loops = [LoopEdge(i, j, perturb(relative(truth, i, j), rng, 0.3, 0.005), information_from_points(rng, 1500))
             for i, j in chosen]
    wrong = [(5, 40), (20, 70), (45, 95)]
    assert min(np.linalg.norm(centres[i] - centres[j]) for i, j in wrong) > 2.0
    loops += [LoopEdge(i, j, perturb(np.eye(4), rng, 10.0, 0.3), information_from_points(rng, 1500))
              for i, j in wrong]

    result = optimise_keyframes(chained, odometry, loops, PoseGraphConfig())

    def ate(poses: np.ndarray) -> float:
        return absolute_trajectory_error(Trajectory(desk_keyframes.timestamps, poses), desk_keyframes).stats.rmse

    before, after = ate(chained), ate(result.poses)
    assert before > 0.08, "the noisy chain should drift"
    assert after < 0.7 * before, f"ATE {before:.3f} m -> {after:.3f} m"
    # Wrong loops are refused before optimisation (inconsistent) or pruned by it, never kept.
    assert set(wrong) <= set(result.pruned_loops) | set(result.rejected_loops)
    assert not set(wrong) & set(result.kept_loops)
    assert len(set(result.kept_loops) & set(chosen)) >= 10
    assert sorted(result.kept_loops + result.pruned_loops + list(result.rejected_loops)) == sorted((e.i, e.j) for e in loops)
    assert all(0.25 < c <= 1.0 for c in result.loop_confidence.values())
    np.testing.assert_allclose(result.poses[0], chained[0], atol=1e-9)  # reference node fixed
    assert len(result.graph.edges) == len(odometry) + len(result.kept_loops)


def test_a_moderately_wrong_loop_the_line_process_keeps_is_removed_by_the_residual_check(desk_keyframes):
    """A loop off by 8 cm / 4 deg passes the line process (as the rendered room's two wrong
    registrations, 8-13 cm / 5 deg off, did); the post-optimisation residual check removes it
    and keeps the correct ones."""
    rng = np.random.default_rng(1)
    truth = desk_keyframes.poses
    odometry, chained = drifting_odometry(truth, rng, 0.5, 0.01)
    revisits = revisit_pairs(truth)
    chosen = [revisits[k] for k in sorted(rng.choice(len(revisits), 12, replace=False))]
    loops = [LoopEdge(i, j, perturb(relative(truth, i, j), rng, 0.2, 0.003), information_from_points(rng, 1500))
             for i, j in chosen]
    bad = next(p for p in revisits if p not in chosen)
    off = np.eye(4)
    off[:3, :3] = Rotation.from_rotvec(np.radians([0.0, 0.0, 4.0])).as_matrix()
    off[:3, 3] = [0.08, 0.0, 0.0]
    loops.append(LoopEdge(*bad, relative(truth, *bad) @ off, information_from_points(rng, 1500)))

    # The residual check alone (no acceptance), on point-count information as Open3D's
    # reconstruction system weighs edges: there the line process keeps the wrong loop.
    config = PoseGraphConfig(loop_consistency="none", information="correspondences")
    lenient = config.model_copy(update={"max_loop_residual_m": 10.0, "max_loop_residual_deg": 180.0})
    assert bad in optimise_keyframes(chained, odometry, loops, lenient).kept_loops  # the line process keeps it
    result = optimise_keyframes(chained, odometry, loops, config)
    assert bad in result.pruned_loops and bad not in result.kept_loops
    assert len(set(result.kept_loops) & set(chosen)) >= 10
    assert len(result.graph.edges) == len(odometry) + len(result.kept_loops)


def circle_poses(n: int, radius: float) -> np.ndarray:
    """n poses on a circle of ``radius`` metres, each turned to follow it."""
    truth = np.tile(np.eye(4), (n, 1, 1))
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    truth[:, 0, 3], truth[:, 1, 3] = radius * np.cos(angles), radius * np.sin(angles)
    truth[:, :3, :3] = Rotation.from_euler("z", angles[:, None]).as_matrix()
    return truth


def test_segment_link_lets_loops_place_a_segment():
    """A tracking break with a badly predicted link: correct loops across it must win."""
    rng = np.random.default_rng(4)
    truth = circle_poses(20, 1.5)
    info = information_from_points(rng, 2000)
    edges = chain_edges(truth, info, segments=[0] * 10 + [1] * 10)
    bad_link = perturb(edges[9].T_ij, rng, 8.0, 0.4)
    edges[9] = OdometryEdge(9, 10, bad_link, info, kind="segment_link")
    tracked = [truth[0]]
    for e in edges:
        tracked.append(tracked[-1] @ e.T_ij)
    tracked = np.array(tracked)
    loops = [LoopEdge(i, j, relative(truth, i, j), info) for i, j in [(5, 12), (8, 15), (0, 19), (3, 17)]]
    result = optimise_keyframes(tracked, edges, loops)
    assert np.abs(tracked[:, :3, 3] - truth[:, :3, 3]).max() > 0.3
    assert np.abs(result.poses[:, :3, 3] - truth[:, :3, 3]).max() < 0.02
    assert result.pruned_loops == []


def test_loop_shares_count_the_loops_between_the_same_places():
    I = np.eye(4)
    loops = [LoopEdge(10, 50, I, I), LoopEdge(52, 12, I, I), LoopEdge(13, 55, I, I), LoopEdge(30, 80, I, I)]
    # (10, 50) ~ (12, 52); (12, 52) ~ both others of the three; (13, 55) is 5 keyframes from (10, 50)
    np.testing.assert_allclose(loop_shares(loops, 3), [1 / 2, 1 / 3, 1 / 2, 1.0])
    np.testing.assert_allclose(loop_shares(loops, 0), [1.0] * 4)
    np.testing.assert_allclose(loop_shares(loops, 100), [1 / 4] * 4)
    assert len(loop_shares([], 3)) == 0


def test_a_cluster_of_loops_with_one_bias_weighs_as_one_loop():
    """Eight loop edges between one stretch walked out and eight keyframes of it walked back,
    all 6 cm off the same way (as the unregistered Kinect's corridor edges were): counted as
    independent they drag the graph to their bias; shared (loop_share_radius) they weigh what
    one of them does, and the graph stays nearer the truth."""
    rng = np.random.default_rng(3)
    truth = circle_poses(40, 2.0)
    # odometry ~2 mm a step: one loop and the chain it closes are about as certain
    odometry = chain_edges(truth, information_from_points(rng, 3000) * 100)
    bias = np.eye(4)
    bias[:3, 3] = [0.06, 0.0, 0.0]
    cluster = [LoopEdge(2 + k, 30 + k, relative(truth, 2 + k, 30 + k) @ bias, information_from_points(rng, 1500))
               for k in range(8)]
    lenient = PoseGraphConfig(loop_consistency="none", max_loop_residual_m=10.0, max_loop_residual_deg=180.0)

    def error(radius: int) -> float:
        result = optimise_keyframes(truth, odometry, cluster, lenient.model_copy(update={"loop_share_radius": radius}))
        assert len(result.kept_loops) == len(cluster)
        return float(np.abs(result.poses[:, :3, 3] - truth[:, :3, 3]).max())

    independent, shared = error(0), error(8)
    one = float(np.abs(optimise_keyframes(truth, odometry, cluster[:1], lenient).poses[:, :3, 3]
                       - truth[:, :3, 3]).max())
    assert independent > 0.03, "eight independent biased loops should bend the graph"
    assert shared < 0.6 * independent, f"shared {shared:.4f} m vs independent {independent:.4f} m"
    assert shared <= 1.1 * one, f"the shared cluster {shared:.4f} m pulls further than one of its loops {one:.4f} m"


# -- frames ------------------------------------------------------------------------------------------


def test_propagate_to_frames_keeps_relative_poses():
    rng = np.random.default_rng(5)
    kf_tracked = random_poses(rng, 5)
    kf_optimised = np.array([perturb(T, rng, 5.0, 0.2) for T in kf_tracked])
    frames = random_poses(rng, 40)
    owner = rng.integers(-1, 5, 40)
    owner[:5] = np.arange(5)
    frames[:5] = kf_tracked  # a keyframe's own frame
    out = propagate_to_frames(frames, owner, kf_tracked, kf_optimised)
    assert out.shape == (40, 4, 4)
    for f in range(40):
        k = owner[f]
        if k < 0:
            np.testing.assert_array_equal(out[f], frames[f])
        else:
            np.testing.assert_allclose(np.linalg.inv(kf_optimised[k]) @ out[f],
                                       np.linalg.inv(kf_tracked[k]) @ frames[f], atol=1e-10)
    np.testing.assert_allclose(out[:5], kf_optimised, atol=1e-10)
    assert np.abs(out[owner >= 0] - frames[owner >= 0]).max() > 0.01
    with pytest.raises(ValueError):
        propagate_to_frames(frames, np.full(40, 7), kf_tracked, kf_optimised)


# -- files -------------------------------------------------------------------------------------------


def test_g2o_round_trip(tmp_path: Path):
    poses, odometry, loops = consistent_graph(seed=6, n=8)
    odometry[3] = OdometryEdge(3, 4, odometry[3].T_ij, odometry[3].information, kind="segment_link")
    path = write_g2o(poses, odometry, loops, tmp_path / "graph.g2o")
    lines = path.read_text().splitlines()
    assert sum(line.startswith("VERTEX_SE3:QUAT ") for line in lines) == 8
    edge_lines = [line.split() for line in lines if line.startswith("EDGE_SE3:QUAT ")]
    assert len(edge_lines) == len(odometry) + len(loops)
    assert all(len(parts) == 1 + 2 + 7 + 21 for parts in edge_lines)

    graph = read_g2o(path)
    np.testing.assert_allclose(graph.poses, poses, atol=1e-12)
    assert graph.fixed == [0]
    for (i, j, T, info), edge in zip(graph.edges, [*odometry, *loops]):
        assert (i, j) == (edge.i, edge.j)
        np.testing.assert_allclose(T, edge.T_ij, atol=1e-12)
        np.testing.assert_allclose(info, edge.information, rtol=1e-12, atol=1e-9)


def test_g2o_information_order(tmp_path: Path):
    """Open3D (rotation, translation) -> g2o (translation, quaternion): diag r1 r2 r3 t1 t2 t3
    becomes t1 t2 t3 4r1 4r2 4r3 (a quaternion's vector part is half the rotation angle)."""
    poses = np.tile(np.eye(4), (2, 1, 1))
    info = np.diag([1.0, 2.0, 3.0, 10.0, 20.0, 30.0])
    write_g2o(poses, [OdometryEdge(0, 1, np.eye(4), info)], [], tmp_path / "g.g2o")
    edge = next(line for line in (tmp_path / "g.g2o").read_text().splitlines() if line.startswith("EDGE"))
    upper = np.array(edge.split()[10:], dtype=float)
    g2o = np.zeros((6, 6))
    g2o[np.triu_indices(6)] = upper
    np.testing.assert_allclose(np.diag(g2o), [10, 20, 30, 4, 8, 12])


def test_pose_graph_json_is_readable_by_open3d(tmp_path: Path):
    poses, odometry, loops = consistent_graph(seed=7, n=10)
    graph = build_pose_graph(poses, odometry, loops)
    path = write_pose_graph_json(graph, tmp_path / "pose_graph.json")
    assert [p.name for p in tmp_path.iterdir()] == ["pose_graph.json"]  # no temp file left
    back = o3d.io.read_pose_graph(str(path))
    assert len(back.nodes) == 10 and len(back.edges) == len(graph.edges)
    np.testing.assert_allclose(graph_poses(back), poses, atol=1e-9)
    assert sum(e.uncertain for e in back.edges) == len(loops)

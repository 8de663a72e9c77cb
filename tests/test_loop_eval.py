"""Loop-closure evaluation: the ground-truth definition on rendered boxes and real data, and
precision / recall / AP on hand-computed numbers."""

from __future__ import annotations

import json

import cv2
import numpy as np
import open3d as o3d
import pytest
from sklearn.metrics import average_precision_score

from conftest import png_size
from slam.config import LoopEvalConfig, SlamConfig
from slam.eval.loops import (
    LoopGroundTruth,
    evaluate_candidates,
    format_loop_table,
    ground_truth_loops,
    plot_loops_on_trajectory,
    plot_pr_curves,
    plot_view_angle_histogram,
)
from slam.eval.overlap import view_overlap
from slam.io import open_dataset
from slam.synth import camera_intrinsics
from slam.types import Keyframe, LoopCandidate

K = camera_intrinsics(160, 120)  # small images keep the rendered cases fast
BINS = ["0-30", "30-60", "60-90", "90-180"]


# -- rendered scenes ---------------------------------------------------------------------------------


def _box(size: tuple[float, float, float]) -> o3d.t.geometry.RaycastingScene:
    """An axis-aligned box from the origin to ``size`` (metres), seen from inside."""
    mesh = o3d.t.geometry.TriangleMesh.from_legacy(o3d.geometry.TriangleMesh.create_box(*size))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    return scene


def _look(position, forward) -> np.ndarray:
    """T_world_cam of a level camera at ``position`` looking along ``forward`` (world z up)."""
    f = np.asarray(forward, dtype=np.float64)
    f /= np.linalg.norm(f)
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, np.cross(f, right), f], axis=1)  # x right, y down, z forward
    T[:3, 3] = position
    return T


def _render(scene: o3d.t.geometry.RaycastingScene, T_world_cam: np.ndarray) -> np.ndarray:
    """z-depth (HxW float32 metres, 0 = no hit): ray directions have camera-z component 1."""
    v, u = np.mgrid[0:K.height, 0:K.width]
    dirs = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones(u.shape)], axis=-1).reshape(-1, 3)
    world = dirs @ T_world_cam[:3, :3].T
    rays = np.hstack([np.broadcast_to(T_world_cam[:3, 3], world.shape), world]).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return np.where(np.isfinite(t), t, 0.0).reshape(K.height, K.width).astype(np.float32)


def _keyframe(kf_id: int, timestamp: float, depth: np.ndarray) -> Keyframe:
    h, w = depth.shape
    return Keyframe(id=kf_id, frame_index=kf_id, timestamp=timestamp, pose=np.eye(4),
                    rgb=np.zeros((h, w, 3), np.uint8), depth=depth, intrinsics=K)


def _pair_gt(scene, pose_a, pose_b, dt: float, config: LoopEvalConfig = LoopEvalConfig()) -> LoopGroundTruth:
    keyframes = [_keyframe(0, 100.0, _render(scene, pose_a)), _keyframe(1, 100.0 + dt, _render(scene, pose_b))]
    return ground_truth_loops(keyframes, np.stack([pose_a, pose_b]), config)


@pytest.fixture(scope="module")
def room():
    return _box((6.0, 6.0, 3.0))


@pytest.fixture(scope="module")
def corridor():
    return _box((12.0, 1.5, 2.5))  # 1.5 m wide, like the office scene's corridor


# -- the ground-truth definition ---------------------------------------------------------------------


def test_identical_keyframes_20_s_apart_are_a_loop(room):
    pose = _look([2.0, 3.0, 1.5], [1.0, 0.2, 0.0])
    gt = _pair_gt(room, pose, pose, dt=20.0)
    assert gt.pairs == {(0, 1)}
    assert gt.overlap[(0, 1)] == pytest.approx(1.0)
    assert gt.angle(0, 1) == pytest.approx(0.0, abs=1e-6)
    assert gt.pairs_by_view_angle() == {"0-30": 1, "30-60": 0, "60-90": 0, "90-180": 0}


def test_identical_keyframes_5_s_apart_are_excluded(room):
    pose = _look([2.0, 3.0, 1.5], [1.0, 0.2, 0.0])
    gt = _pair_gt(room, pose, pose, dt=5.0)
    assert gt.pairs == set()
    assert not gt.is_eligible(0, 1)
    # it is the exclusion window, nothing else, that rules the pair out
    assert _pair_gt(room, pose, pose, dt=5.0, config=LoopEvalConfig(exclusion_s=4.0)).pairs == {(0, 1)}


def test_camera_turned_around_in_a_room_is_not_a_loop(room):
    a = _look([3.0, 3.0, 1.5], [1.0, 0.0, 0.0])
    b = _look([3.0, 3.0, 1.5], [-1.0, 0.0, 0.0])
    gt = _pair_gt(room, a, b, dt=20.0)
    assert gt.is_eligible(0, 1)
    assert gt.pairs == set()
    assert gt.angle(0, 1) == pytest.approx(180.0)
    # nothing of one view is in the other (pruned by the bound or measured as 0)
    assert gt.overlap.get((0, 1), 0.0) == 0.0


def test_cameras_facing_each_other_in_a_corridor_at_3_5_m_are_a_180_degree_loop(corridor):
    a = _look([4.0, 0.75, 1.4], [1.0, 0.0, 0.0])
    b = _look([7.5, 0.75, 1.4], [-1.0, 0.0, 0.0])
    gt = _pair_gt(corridor, a, b, dt=30.0)
    assert gt.pairs == {(0, 1)}
    assert min(gt.directed_overlap[(0, 1)]) >= 0.2
    assert gt.angle(0, 1) == pytest.approx(180.0, abs=1.0)
    assert gt.pairs_by_view_angle()["90-180"] == 1
    # closer than ~3 m they share (almost) no view: why the radius must not be small
    near = _look([5.0, 0.75, 1.4], [-1.0, 0.0, 0.0])
    assert _pair_gt(corridor, a, near, dt=30.0).pairs == set()


def test_cameras_beyond_the_radius_are_not_a_loop(corridor):
    a = _look([3.0, 0.75, 1.4], [1.0, 0.0, 0.0])
    b = _look([8.0, 0.75, 1.4], [-1.0, 0.0, 0.0])  # 5 m apart, facing: they do see each other's view
    assert _pair_gt(corridor, a, b, dt=30.0).pairs == set()
    assert _pair_gt(corridor, a, b, dt=30.0, config=LoopEvalConfig(radius=6.0)).pairs == {(0, 1)}


def test_keyframes_without_gt_take_no_part(room):
    pose = _look([2.0, 3.0, 1.5], [1.0, 0.0, 0.0])
    depth = _render(room, pose)
    keyframes = [_keyframe(k, 20.0 * k, depth) for k in range(3)]
    poses = np.stack([pose, np.full((4, 4), np.nan), pose])
    gt = ground_truth_loops(keyframes, poses)
    assert gt.pairs == {(0, 2)}
    assert not gt.is_eligible(0, 1) and not gt.is_eligible(1, 2)
    assert gt.stats["keyframes_with_gt"] == 2


def test_mismatched_inputs_raise(room):
    pose = _look([2.0, 3.0, 1.5], [1.0, 0.0, 0.0])
    depth = _render(room, pose)
    keyframes = [_keyframe(0, 0.0, depth), _keyframe(1, 20.0, depth)]
    with pytest.raises(ValueError, match="ground-truth poses"):
        ground_truth_loops(keyframes, np.stack([pose]))
    other = Keyframe(id=1, frame_index=1, timestamp=20.0, pose=np.eye(4), rgb=np.zeros((240, 320, 3), np.uint8),
                     depth=np.ones((240, 320), np.float32), intrinsics=camera_intrinsics(320, 240))
    with pytest.raises(ValueError, match="share one camera"):
        ground_truth_loops([keyframes[0], other], np.stack([pose, pose]))


@pytest.mark.parametrize("mode", ["min", "max"])
def test_ground_truth_equals_brute_force_view_overlap(room, mode):
    # random cameras in the room: many pairs look away from each other, so the overlap bound
    # prunes a lot; the result must still be exactly what view_overlap says for every pair
    rng = np.random.default_rng(7)
    n = 24
    poses, keyframes = [], []
    for k in range(n):
        yaw = rng.uniform(-np.pi, np.pi)
        position = [rng.uniform(0.8, 5.2), rng.uniform(0.8, 5.2), rng.uniform(1.0, 2.0)]
        pose = _look(position, [np.cos(yaw), np.sin(yaw), rng.uniform(-0.3, 0.3)])
        poses.append(pose)
        keyframes.append(_keyframe(k, 11.0 * k, _render(room, pose)))
    poses = np.stack(poses)
    config = LoopEvalConfig(overlap_mode=mode, radius=3.0)
    gt = ground_truth_loops(keyframes, poses, config)
    expected = set()
    for i in range(n):
        for j in range(i + 1, n):
            if np.linalg.norm(poses[i, :3, 3] - poses[j, :3, 3]) > config.radius:
                continue
            a = view_overlap(keyframes[i].depth, poses[i], poses[j], K, keyframes[j].depth)
            b = view_overlap(keyframes[j].depth, poses[j], poses[i], K, keyframes[i].depth)
            if (min(a, b) if mode == "min" else max(a, b)) >= config.min_overlap:
                expected.add((i, j))
            if (i, j) in gt.directed_overlap:  # a direction not needed for the decision is NaN
                got = np.array(gt.directed_overlap[(i, j)])
                computed = np.isfinite(got)
                assert computed.any()
                np.testing.assert_allclose(got[computed], np.array([a, b])[computed], atol=1e-3)
    assert gt.pairs == expected
    assert 0 < len(expected) < gt.stats["within_radius"]  # a real test: loops and non-loops
    assert gt.stats["passed_bound"] < gt.stats["within_radius"]  # and the bound pruned some


# -- tum_fr1_rpy -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tum_keyframes(data_dir):
    """Every 10th frame of tum_fr1_rpy at half resolution, with GT poses (NaN where none)."""
    ds = open_dataset(data_dir / "tum_fr1_rpy")
    intrinsics = ds.intrinsics.scaled(0.5)
    keyframes, poses = [], []
    for n, index in enumerate(range(0, len(ds), 10)):
        frame = ds[index]
        size = (intrinsics.width, intrinsics.height)
        keyframes.append(Keyframe(
            id=n, frame_index=frame.index, timestamp=frame.timestamp, pose=np.eye(4),
            rgb=cv2.resize(frame.rgb, size, interpolation=cv2.INTER_AREA),
            depth=cv2.resize(frame.depth, size, interpolation=cv2.INTER_NEAREST), intrinsics=intrinsics))
        poses.append(ds.frame_poses[index])
    return keyframes, np.stack(poses)


def test_tum_fr1_rpy_has_revisits_outside_the_exclusion_window(tum_keyframes):
    keyframes, poses = tum_keyframes
    config = LoopEvalConfig()
    gt = ground_truth_loops(keyframes, poses, config)
    assert len(gt.pairs) >= 20
    by_id = {kf.id: kf for kf in keyframes}
    for i, j in gt.pairs:
        assert abs(by_id[j].timestamp - by_id[i].timestamp) > config.exclusion_s
        # SOURCE.md: frames 153..328 of the subset revisit earlier views (15 Hz, so > 150 apart)
        assert by_id[j].frame_index > 150
    bins = gt.pairs_by_view_angle()
    assert bins["0-30"] > 0
    assert bins["90-180"] == 0  # SOURCE.md: no pair sees the same place from > 90 degrees apart
    assert sum(bins.values()) == len(gt.pairs)


def test_tum_fr1_rpy_ground_truth_equals_brute_force(tum_keyframes):
    keyframes, poses = tum_keyframes
    gt = ground_truth_loops(keyframes, poses)
    k = keyframes[0].intrinsics
    expected = set()
    for i in range(len(keyframes)):
        for j in range(i + 1, len(keyframes)):
            if not gt.eligible[i, j] or np.linalg.norm(poses[i, :3, 3] - poses[j, :3, 3]) > 4.0:
                continue
            a = view_overlap(keyframes[i].depth, poses[i], poses[j], k, keyframes[j].depth)
            if a < 0.2:
                continue
            if view_overlap(keyframes[j].depth, poses[j], poses[i], k, keyframes[i].depth) >= 0.2:
                expected.add((keyframes[i].id, keyframes[j].id))
    assert gt.pairs == expected


# -- candidate metrics on hand-computed numbers --------------------------------------------------------


def _yaw_pose(deg: float) -> np.ndarray:
    a = np.radians(deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]]
    return T


@pytest.fixture
def hand_gt() -> LoopGroundTruth:
    """10 keyframes 5 s apart (pairs 3+ apart are eligible); GT loops (0,5) (1,6) (2,7) (3,8)
    with view angles 10, 45, 75 and 20 degrees."""
    yaw = {5: 10.0, 6: 45.0, 7: 75.0, 8: 20.0}
    poses = np.stack([_yaw_pose(yaw.get(k, 0.0)) for k in range(10)])
    return LoopGroundTruth.from_pairs(range(10), 5.0 * np.arange(10), poses,
                                      [(0, 5), (1, 6), (2, 7), (8, 3)])


def test_pr_curve_ap_and_max_recall_on_hand_computed_numbers(hand_gt):
    # ranked: T, F, T, T, F
    candidates = [LoopCandidate(0, 5, 0.9), LoopCandidate(0, 6, 0.8), LoopCandidate(1, 6, 0.7),
                  LoopCandidate(2, 7, 0.6), LoopCandidate(4, 9, 0.5)]
    m = evaluate_candidates(candidates, hand_gt)
    np.testing.assert_allclose(m.thresholds, [0.9, 0.8, 0.7, 0.6, 0.5])
    np.testing.assert_allclose(m.precision_curve, [1 / 1, 1 / 2, 2 / 3, 3 / 4, 3 / 5])
    np.testing.assert_allclose(m.recall_curve, [1 / 4, 1 / 4, 2 / 4, 3 / 4, 3 / 4])
    # AP = (precision at each true positive's rank) summed / number of GT pairs
    assert m.average_precision == pytest.approx((1.0 + 2 / 3 + 3 / 4) / 4)  # 29/48 = 0.6042
    assert m.max_recall_at_100_precision == pytest.approx(0.25)
    assert (m.candidates, m.true_positives, m.false_positives, m.gt_pairs) == (5, 3, 2, 4)
    assert m.precision == pytest.approx(0.6)
    assert m.recall == pytest.approx(0.75)
    # sklearn's AP counts recall of the proposed positives only; rescaled, it must agree
    labels = [1, 0, 1, 1, 0]
    scores = [c.score for c in candidates]
    assert m.average_precision == pytest.approx(average_precision_score(labels, scores) * 3 / 4)
    # bins: GT 0-30 has (0,5) at 10 deg and (3,8) at 20 deg, found one; 90-180 has none
    assert m.gt_pairs_by_view_angle == {"0-30": 2, "30-60": 1, "60-90": 1, "90-180": 0}
    assert m.recall_by_view_angle == {"0-30": 0.5, "30-60": 1.0, "60-90": 1.0, "90-180": None}
    np.testing.assert_allclose(m.true_positive_view_angles, [10.0, 45.0, 75.0], atol=1e-9)


def test_tied_scores_are_one_threshold_and_a_false_top_gives_zero_max_recall(hand_gt):
    candidates = [LoopCandidate(0, 6, 0.9), LoopCandidate(0, 5, 0.5), LoopCandidate(1, 9, 0.5),
                  LoopCandidate(1, 6, 0.5)]
    m = evaluate_candidates(candidates, hand_gt)
    np.testing.assert_allclose(m.thresholds, [0.9, 0.5])
    np.testing.assert_allclose(m.precision_curve, [0.0, 2 / 4])
    np.testing.assert_allclose(m.recall_curve, [0.0, 2 / 4])
    assert m.average_precision == pytest.approx(0.5 * 0.5)
    assert m.max_recall_at_100_precision == 0.0


def test_duplicates_reversed_and_ineligible_candidates(hand_gt):
    candidates = [
        LoopCandidate(5, 0, 0.2),  # reversed, and a duplicate of the next one
        LoopCandidate(0, 5, 0.9),  # the kept score
        LoopCandidate(6, 1, 0.8),  # reversed true loop
        LoopCandidate(0, 1, 0.95),  # 5 s apart: inside the exclusion window -> false positive
    ]
    m = evaluate_candidates(candidates, hand_gt)
    assert m.candidates == 3
    assert m.duplicate_candidates == 1
    assert m.ineligible_candidates == 1
    assert (m.true_positives, m.false_positives) == (2, 1)
    np.testing.assert_allclose(m.thresholds, [0.95, 0.9, 0.8])
    np.testing.assert_allclose(m.precision_curve, [0.0, 1 / 2, 2 / 3])
    assert m.max_recall_at_100_precision == 0.0
    assert m.average_precision == pytest.approx((1 / 2 + 2 / 3) / 4)


def test_no_candidates_gives_zero_not_a_crash(hand_gt, tmp_path):
    m = evaluate_candidates([], hand_gt)
    assert (m.average_precision, m.recall, m.max_recall_at_100_precision) == (0.0, 0.0, 0.0)
    assert m.precision is None and m.candidates == 0
    assert m.recall_by_view_angle == {"0-30": 0.0, "30-60": 0.0, "60-90": 0.0, "90-180": None}
    json.dumps(m.to_dict(), allow_nan=False)
    assert "| none | 0 | 0 | – | 0.000 | 0.000 | 0.000 |" in format_loop_table({"none": m})
    plot_pr_curves({"none": m}, tmp_path / "pr.png")
    width, height = png_size(tmp_path / "pr.png")
    assert width >= 300 and height >= 200


def test_no_gt_pairs_is_reported_without_division_by_zero(tmp_path):
    poses = np.stack([_yaw_pose(0.0)] * 4)
    gt = LoopGroundTruth.from_pairs(range(4), [0.0, 20.0, 40.0, 60.0], poses, [])
    m = evaluate_candidates([LoopCandidate(0, 2, 0.7), LoopCandidate(1, 3, 0.4)], gt)
    assert m.gt_pairs == 0
    assert m.recall is None and m.average_precision is None and m.max_recall_at_100_precision is None
    assert m.precision == 0.0 and m.false_positives == 2
    assert m.recall_by_view_angle == dict.fromkeys(BINS)
    assert m.gt_pairs_by_view_angle == dict.fromkeys(BINS, 0)
    json.dumps(m.to_dict(), allow_nan=False)
    table = format_loop_table({"retrieval": m})
    assert table.count("– (0 GT)") == 4
    plot_pr_curves({"retrieval": m}, tmp_path / "pr.png")
    plot_view_angle_histogram({"retrieval": m}, gt, tmp_path / "angles.png")


def test_bad_candidates_and_mismatched_config_raise(hand_gt):
    with pytest.raises(ValueError, match="unknown"):
        evaluate_candidates([LoopCandidate(0, 42, 0.5)], hand_gt)
    with pytest.raises(ValueError, match="NaN"):
        evaluate_candidates([LoopCandidate(0, 5, float("nan"))], hand_gt)
    with pytest.raises(ValueError, match="exclusion_s"):
        evaluate_candidates([], hand_gt, LoopEvalConfig(exclusion_s=3.0))
    with pytest.raises(ValueError, match="not eligible"):
        LoopGroundTruth.from_pairs(range(3), [0.0, 1.0, 2.0], np.stack([np.eye(4)] * 3), [(0, 1)])


def test_to_dict_keys_table_and_plots(hand_gt, tmp_path):
    modes = {
        "hierarchical": evaluate_candidates([LoopCandidate(0, 5, 0.9), LoopCandidate(2, 7, 0.8),
                                             LoopCandidate(0, 9, 0.1)], hand_gt, seconds=1.5),
        "retrieval": evaluate_candidates([LoopCandidate(1, 6, 0.3), LoopCandidate(0, 4, 0.9)], hand_gt,
                                         seconds=0.25),
    }
    d = json.loads(json.dumps(modes["hierarchical"].to_dict(), allow_nan=False))
    for key in ("average_precision", "max_recall_at_100_precision", "recall_by_view_angle", "candidates",
                "precision", "recall", "true_positives", "gt_pairs", "gt_pairs_by_view_angle"):
        assert key in d
    assert list(d["recall_by_view_angle"]) == BINS and list(d["gt_pairs_by_view_angle"]) == BINS
    assert d["average_precision"] == pytest.approx((1 + 1) / 4)
    assert d["pr_curve"]["precision"] == pytest.approx([1.0, 1.0, 2 / 3])

    table = format_loop_table(modes)
    lines = table.strip().splitlines()
    assert len(lines) == 4 and "max recall @100% P" in lines[0] and "recall 90-180°" in lines[0]
    assert lines[2].startswith("| hierarchical | 3 | 2 | 0.667 | 0.500 | 0.500 | 0.500 | 0.50 (1/2) |")
    assert lines[2].endswith("| – (0 GT) | 1.50 |")

    positions = np.stack([[float(k), float(k % 3), 0.0] for k in range(10)])
    paths = [plot_pr_curves(modes, tmp_path / "pr.png"),
             plot_view_angle_histogram(modes, hand_gt, tmp_path / "angles.png"),
             plot_loops_on_trajectory(positions, {"hierarchical": [LoopCandidate(0, 5, 0.9)],
                                                  "pairs": [(1, 6), (0, 4)]}, hand_gt, tmp_path / "top.png")]
    for path in paths:
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["angles.png", "pr.png", "top.png"]  # no temp files


def test_loop_eval_config_lives_in_the_root_config():
    assert SlamConfig().loop_eval == LoopEvalConfig()
    assert LoopEvalConfig().angle_bins == ((0, 30), (30, 60), (60, 90), (90, 180))
    with pytest.raises(ValueError):
        LoopEvalConfig(angle_bins=((0, 90), (60, 180)))
    with pytest.raises(ValueError):
        LoopEvalConfig(overlap_mode="mean")

"""Loop verification on rendered keyframes with known relative poses."""

from __future__ import annotations

import numpy as np
import pytest

from slam.config import VerifyConfig
from slam.frontend.tracking import rotation_angle_deg
from slam.frontend.verify import Verifier, match_descriptors
from slam.synth import Renderer, build_scene, camera_intrinsics
from slam.types import Keyframe, LoopCandidate, LoopEdge, Rejection


@pytest.fixture(scope="module")
def keyframes():
    """Keyframe 0 and its revisit 1 (~20 s later, 0.5 m and 16 degrees away); 2 looks the other
    way from keyframe 0's position; 3 is 10 frames after 0."""
    scene = build_scene("room", 0)
    poses = scene.trajectory().poses
    intrinsics = camera_intrinsics(320, 240)
    renderer = Renderer(scene, intrinsics)
    a = 100
    distance = np.linalg.norm(poses[:, :3, 3] - poses[a, :3, 3], axis=1)
    b = next(k for k in range(a + 300, len(poses)) if distance[k] < 0.5)
    away = poses[a].copy()
    away[:3, :3] = away[:3, :3] @ np.diag([-1.0, 1.0, -1.0])  # turned 180 degrees about y
    result = []
    for kid, pose in enumerate([poses[a], poses[b], away, poses[a + 10]]):
        rgb, _, depth = renderer.render(pose, np.random.default_rng(kid))
        result.append(Keyframe(kid, kid, float(kid), pose, rgb, depth, intrinsics))
    return result


@pytest.fixture(scope="module")
def verifier(keyframes):
    return Verifier(keyframes, VerifyConfig())


@pytest.mark.parametrize("j", [1, 3])
def test_recovers_known_relative_pose(keyframes, verifier, j):
    edge = verifier.verify(LoopCandidate(0, j, 0.9))
    assert isinstance(edge, LoopEdge), edge
    truth = np.linalg.inv(keyframes[0].pose) @ keyframes[j].pose
    error = np.linalg.inv(truth) @ edge.T_ij
    assert np.linalg.norm(error[:3, 3]) < 0.02
    assert rotation_angle_deg(error[:3, :3]) < 1.0
    assert edge.information.shape == (6, 6)
    assert np.allclose(edge.information, edge.information.T)
    assert edge.stats["inliers"] >= VerifyConfig().min_inliers


def test_rejects_non_overlapping_pair_and_counts_it(verifier):
    before = sum(verifier.rejections.values())
    result = verifier.verify(LoopCandidate(0, 2, 0.9))
    assert isinstance(result, Rejection)
    assert result.reason.startswith("matches")
    assert sum(verifier.rejections.values()) == before + 1


def test_features_are_cached_per_keyframe(keyframes, verifier):
    first = verifier.features(keyframes[0])
    assert verifier.features(keyframes[0]) is first
    assert len(first.keypoints) > 200  # ASIFT on a textured room


def test_mutual_ratio_matching():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(50, 128)).astype(np.float32)
    b = np.concatenate([a[:30] + rng.normal(0, 0.01, (30, 128)).astype(np.float32),
                        rng.normal(size=(20, 128)).astype(np.float32)])
    pairs = match_descriptors(a, b, 0.8)
    assert set(map(tuple, pairs)) == {(k, k) for k in range(30)}
    assert len(match_descriptors(a[:1], b, 0.8)) == 0


def test_a_pair_is_verified_once_and_charged_as_if_alone(keyframes):
    verifier = Verifier(keyframes, VerifyConfig())
    first = verifier.verify(LoopCandidate(0, 1, 0.9))
    assert set(verifier.feature_seconds) == {0, 1} and (0, 1) in verifier.pair_seconds
    # A second mode proposing the same pair gets the same edge (with its own score), at no cost...
    again = verifier.verify(LoopCandidate(0, 1, 0.4))
    assert isinstance(again, LoopEdge) and np.array_equal(again.T_ij, first.T_ij) and again.score == 0.4
    # ...but is charged what the pair cost: its matching plus both keyframes' features, once each.
    expected = verifier.pair_seconds[(0, 1)] + verifier.feature_seconds[0] + verifier.feature_seconds[1]
    assert verifier.cost([(0, 1)]) == pytest.approx(expected)
    verifier.verify(LoopCandidate(0, 3, 0.5))
    assert verifier.cost([(0, 1), (0, 3)]) == pytest.approx(
        expected + verifier.pair_seconds[(0, 3)] + verifier.feature_seconds[3])


def test_edge_trust_follows_the_cross_check_and_a_wide_gap_is_refused(keyframes):
    # The verified edge is trusted no better than the floors or the gap between its coloured
    # and depth-only refinements; a gap beyond max_cross_check_* is a rejection, not an edge.
    edge = Verifier(keyframes, VerifyConfig()).verify(LoopCandidate(0, 1, 0.9))
    assert isinstance(edge, LoopEdge), edge
    assert edge.stats["sigma_m"] == max(VerifyConfig().edge_sigma_m, edge.stats["cross_check_m"])
    covariance = np.linalg.inv(edge.information)
    assert np.sqrt(np.linalg.eigvalsh(covariance[3:, 3:])[0]) >= edge.stats["sigma_m"] * 0.999
    gap = edge.stats["cross_check_m"]
    assert 0 < gap < VerifyConfig().max_cross_check_m
    strict = VerifyConfig(max_cross_check_m=gap / 2)
    refused = Verifier(keyframes, strict).verify(LoopCandidate(0, 1, 0.9))
    assert isinstance(refused, Rejection) and refused.reason.startswith("cross-check")


def test_point_to_plane_conditioning_flags_a_single_wall():
    import open3d as o3d

    from slam.frontend.verify import point_to_plane_conditioning

    rng = np.random.default_rng(0)

    def cloud(planes: int) -> o3d.geometry.PointCloud:
        parts = []
        for axis in range(planes):  # points on the planes x=0, y=0, z=0 of a 1 m corner
            p = rng.uniform(0, 1, (2000, 3))
            p[:, axis] = 0.0
            parts.append(p)
        c = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(parts)))
        c.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
        return c

    wall, corner = cloud(1), cloud(3)
    assert point_to_plane_conditioning(wall, wall, np.eye(4), 0.02) < 1e-3  # slides along the wall
    assert point_to_plane_conditioning(corner, corner, np.eye(4), 0.02) > VerifyConfig().min_plane_conditioning * 5
    far = np.eye(4)
    far[:3, 3] = 10.0
    assert point_to_plane_conditioning(corner, corner, far, 0.02) == 0.0  # no correspondence at all

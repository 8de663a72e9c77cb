"""Loop verification on rendered keyframes with known relative poses."""

from __future__ import annotations

import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam.config import VerifyConfig
from slam.frontend.tracking import rotation_angle_deg
from slam.frontend.verify import Verifier, free_space_violation, match_descriptors
from slam.synth import Renderer, build_scene, camera_intrinsics
from slam.types import Keyframe, LoopCandidate, LoopEdge, Rejection


def _room_revisit():
    """The room's poses, a 320x240 renderer, frame a = 100 and b, its first revisit >= 300
    frames later within 0.5 m."""
    scene = build_scene("room", 0)
    poses = scene.trajectory().poses
    intrinsics = camera_intrinsics(320, 240)
    a = 100
    distance = np.linalg.norm(poses[:, :3, 3] - poses[a, :3, 3], axis=1)
    b = next(k for k in range(a + 300, len(poses)) if distance[k] < 0.5)
    return poses, intrinsics, Renderer(scene, intrinsics), a, b


@pytest.fixture(scope="module")
def keyframes():
    """Keyframe 0 and its revisit 1 (~20 s later, 0.5 m and 16 degrees away); 2 looks the other
    way from keyframe 0's position; 3 is 10 frames after 0."""
    poses, intrinsics, renderer, a, b = _room_revisit()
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
    assert edge.stats["free_space_violation"] < 0.05


def test_depth_only_refinement_on_its_own_levels(keyframes, monkeypatch):
    """verify.refine_iterations gives the depth-only ICP its own pyramid levels, the hybrid one
    keeping icp_iterations (read from the calls Open3D receives: two verifiers' edges differ in
    the last digits anyway); the finest level alone still recovers the revisit."""
    import open3d as o3d

    odometry = o3d.t.pipelines.odometry
    real = odometry.rgbd_odometry_multi_scale
    calls = []

    def recording(source, target, K, init, scale, depth_max, criteria, method, loss):
        calls.append((method == odometry.Method.Hybrid, [c.max_iteration for c in criteria]))
        return real(source, target, K, init, scale, depth_max, criteria, method, loss)

    monkeypatch.setattr(odometry, "rgbd_odometry_multi_scale", recording)
    fine = Verifier(keyframes, VerifyConfig(refine_iterations=[3])).verify(LoopCandidate(0, 1, 0.9))
    assert isinstance(fine, LoopEdge)
    assert calls and {tuple(c) for hybrid, c in calls if hybrid} == {tuple(VerifyConfig().icp_iterations)}
    assert {tuple(c) for hybrid, c in calls if not hybrid} == {(3,)}
    calls.clear()
    Verifier(keyframes, VerifyConfig()).verify(LoopCandidate(0, 1, 0.9))
    assert {tuple(c) for _, c in calls} == {tuple(VerifyConfig().icp_iterations)}  # empty: the same levels
    truth = np.linalg.inv(keyframes[0].pose) @ keyframes[1].pose
    error = np.linalg.inv(truth) @ fine.T_ij
    assert np.linalg.norm(error[:3, 3]) < 0.02 and rotation_angle_deg(error[:3, :3]) < 1.0


def test_free_space_violation_tells_a_correct_pose_from_a_wrong_one(keyframes):
    """Keyframe 1's depth moved into keyframe 0's camera by the true pose lies on what 0 sees;
    moved 30 cm further toward 0's camera (or turned 20 degrees) most of it floats in front of
    0's surfaces, where 0's camera sees empty space. Pixels 0 cannot see (behind its surfaces,
    outside its image) are no evidence either way: a view from the far side that shares little
    is not penalised for what it does not share."""
    k0, k1 = keyframes[0], keyframes[1]
    truth = np.linalg.inv(k0.pose) @ k1.pose

    def violation(T):
        return free_space_violation(k1.depth, k0.depth, k1.intrinsics, T, 0.02, 0.03, 4.0)

    assert violation(truth) < 0.02
    closer = np.eye(4)
    closer[2, 3] = -0.30  # along 0's optical axis, toward its camera
    assert violation(closer @ truth) > 0.5
    turned = np.eye(4)
    turned[:3, :3] = Rotation.from_euler("y", 20, degrees=True).as_matrix()
    assert violation(truth @ turned) > 0.3
    # No pixel known to both: no evidence of agreement
    away = np.eye(4)
    away[2, 3] = -20.0
    assert violation(away @ truth) == 1.0


def test_hidden_surfaces_are_no_violation_and_floating_ones_are():
    """Target i sees a wall 2 m away with a box 1 m away over its left third. A source view of the
    bare wall (the box not in its view) is hidden behind the box there, and consistent elsewhere:
    nothing violates. A source that puts a box 1.5 m away over the right third, where i sees the
    wall through it, violates with exactly those pixels."""
    k = camera_intrinsics(320, 240)
    target = np.full((240, 320), 2.0)
    target[:, :100] = 1.0
    wall = np.full((240, 320), 2.0)
    assert free_space_violation(wall, target, k, np.eye(4), 0.02, 0.03, 4.0) == 0.0
    floating = wall.copy()
    floating[:, 220:] = 1.5
    ratio = free_space_violation(floating, target, k, np.eye(4), 0.02, 0.03, 4.0)
    assert ratio == pytest.approx(100 / 220, abs=0.01)  # box columns / (box + the consistent wall)


def test_rejects_non_overlapping_pair_and_counts_it(verifier):
    before = sum(verifier.rejections.values())
    result = verifier.verify(LoopCandidate(0, 2, 0.9))
    assert isinstance(result, Rejection)
    assert result.reason.startswith("matches")
    assert sum(verifier.rejections.values()) == before + 1


def test_features_are_cached_per_keyframe(keyframes, verifier):
    first = verifier.features(keyframes[0])
    assert verifier.features(keyframes[0]) is first
    assert len(first.keypoints) > 200  # RootSIFT on a textured room
    fallback = verifier.features(keyframes[0], fallback=True)
    assert verifier.features(keyframes[0], fallback=True) is fallback and fallback is not first
    assert len(first.keypoints) < len(fallback.keypoints) <= VerifyConfig().fallback_max_features  # ASIFT, capped


def test_affine_features_take_over_where_the_first_ones_fail(keyframes):
    # Eight RootSIFT features a keyframe cannot give 12 PnP inliers: the ASIFT fallback then
    # verifies the pair, and says so; without the fallback the pair is refused at matching.
    starved = VerifyConfig(max_features=8)
    edge = Verifier(keyframes, starved).verify(LoopCandidate(0, 3, 0.9))
    assert isinstance(edge, LoopEdge), edge
    assert edge.stats["features"] == "asift" and edge.stats["inliers"] >= starved.min_inliers
    truth = np.linalg.inv(keyframes[0].pose) @ keyframes[3].pose
    assert np.linalg.norm((np.linalg.inv(truth) @ edge.T_ij)[:3, 3]) < 0.02
    refused = Verifier(keyframes, starved.model_copy(update={"fallback": "none"})).verify(LoopCandidate(0, 3, 0.9))
    assert isinstance(refused, Rejection) and refused.reason.startswith("matches")


def test_the_description_stages_features_are_used_not_recomputed(keyframes):
    from slam.frontend.features import extract

    given = {k.id: extract(k.rgb, "rootsift", max_features=500) for k in keyframes}
    verifier = Verifier(keyframes, VerifyConfig(), local_features=given)
    first = verifier.features(keyframes[0])
    assert np.array_equal(first.descriptors, given[0][1]) and len(first.keypoints) == len(given[0][0])
    edge = verifier.verify(LoopCandidate(0, 1, 0.9))
    assert isinstance(edge, LoopEdge) and edge.stats["features"] == "rootsift"
    # what the verifier would extract itself (max_features 1000) differs from what it was given
    assert len(Verifier(keyframes, VerifyConfig()).features(keyframes[0]).keypoints) != len(given[0][0])


def test_mutual_ratio_matching():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(50, 128)).astype(np.float32)
    b = np.concatenate([a[:30] + rng.normal(0, 0.01, (30, 128)).astype(np.float32),
                        rng.normal(size=(20, 128)).astype(np.float32)])
    pairs = match_descriptors(a, b, 0.8)
    assert set(map(tuple, pairs)) == {(k, k) for k in range(30)}
    assert len(match_descriptors(a[:1], b, 0.8)) == 0


def _mutual_ratio_reference(a, b, ratio):
    """The mutual ratio test over the whole matrix both ways (numpy's argmin down the columns)."""
    a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
    d = a @ b.T
    d *= -2.0
    d += (a * a).sum(1)[:, None]
    d += (b * b).sum(1)[None, :]
    out = []
    for axis in (1, 0):
        m = d if axis == 1 else d.T.copy()
        best = np.argmin(m, axis=1)
        first = m[np.arange(len(best)), best].copy()
        m = m.copy()
        m[np.arange(len(best)), best] = np.inf
        second = m.min(axis=1)
        out.append(np.where(np.maximum(first, 0) < ratio**2 * np.maximum(second, 0), best, -1))
    ab, ba = out
    return {(i, int(ab[i])) for i in range(len(a)) if ab[i] >= 0 and ba[ab[i]] == i}


def test_mutual_matching_is_the_whole_matrix_test_ties_included():
    rng = np.random.default_rng(1)
    for shape_a, shape_b, values in [(2, 5, 4), (7, 2, 4), (40, 60, 3), (300, 200, 2), (500, 700, 256)]:
        # few distinct values: many ties in rows and columns; 256: SIFT-like uint8 descriptors
        a = rng.integers(0, values, size=(shape_a, 128)).astype(np.float32)
        b = np.concatenate([a[: min(shape_a, shape_b) // 2], rng.integers(0, values, size=(shape_b - min(shape_a, shape_b) // 2, 128))]).astype(np.float32)
        b[: len(b) // 4] += rng.integers(0, 2, size=(len(b) // 4, 128))  # near copies, some exact
        pairs = {tuple(map(int, p)) for p in match_descriptors(a, b, 0.8)}
        assert pairs == _mutual_ratio_reference(a, b, 0.8), (shape_a, shape_b, values)
    assert len(match_descriptors(rng.normal(size=(5, 128)), rng.normal(size=(1, 128)), 0.8)) == 0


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


def test_release_drops_the_caches_but_keeps_the_outcomes(keyframes):
    verifier = Verifier(keyframes, VerifyConfig())
    first = verifier.verify(LoopCandidate(0, 1, 0.9))
    assert verifier._features and verifier._images
    cost = verifier.cost([(0, 1)])
    verifier.release()
    assert not verifier._features and not verifier._images and verifier.local_features is None
    again = verifier.verify(LoopCandidate(0, 1, 0.5))   # answered from the outcome, charged the same
    assert isinstance(again, LoopEdge) and np.array_equal(again.T_ij, first.T_ij)
    assert verifier.cost([(0, 1)]) == cost and not verifier._features
    fresh = Verifier(keyframes, VerifyConfig()).verify(LoopCandidate(0, 3, 0.5))
    after = verifier.verify(LoopCandidate(0, 3, 0.5))   # a new pair still verifies, recomputing
    assert isinstance(fresh, LoopEdge) and isinstance(after, LoopEdge), (fresh, after)  # pair (0, 3) verifies
    # to Open3D's heap-dependent digits (see _same_on_two_threads)
    np.testing.assert_allclose(after.T_ij, fresh.T_ij, rtol=0, atol=5e-4)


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
    from slam.frontend.verify import point_to_plane_conditioning
    from slam.synth import camera_intrinsics

    k = camera_intrinsics(160, 120)
    u, v = np.meshgrid(np.arange(160), np.arange(120))
    rays = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones(u.shape)], axis=-1)

    def depth(planes) -> np.ndarray:  # depth image of the nearest of the planes n . p = c in front
        z = np.full(u.shape, np.inf)
        for n, c in planes:
            t = c / (rays @ np.asarray(n, float))
            z = np.where((t > 0) & (t < z), t, z)
        return np.where(np.isfinite(z), z, 0.0).astype(np.float32)

    wall = depth([((0.1, 0.0, 1.0), 1.5)])
    # two walls meeting in an edge 1.4 m ahead, and the floor 0.3 m below the camera
    corner = depth([((1.0, 0.0, 1.0), 1.0), ((-1.0, 0.0, 1.0), 1.0), ((0.0, 1.0, 0.0), 0.3)])
    assert point_to_plane_conditioning(wall, wall, k, np.eye(4), 0.02) < 1e-3  # slides along the wall
    assert point_to_plane_conditioning(corner, corner, k, np.eye(4), 0.02) > VerifyConfig().min_plane_conditioning * 2
    far = np.eye(4)
    far[:3, 3] = [0.0, 0.0, 10.0]
    assert point_to_plane_conditioning(corner, corner, k, far, 0.02) == 0.0  # no correspondence at all


def test_two_threads_give_the_same_results_and_compute_each_keyframe_once(keyframes, monkeypatch):
    """verify_queue on two threads: the same outcomes, in queue order, as one after another (to
    Open3D's last digits); each keyframe's features extracted once although both threads need them."""
    import open3d as o3d

    import slam.frontend.verify as verify_module

    # One Open3D thread, as a deterministic run holds it (slam.pipeline.prepare): its sums
    # reorder on two threads.
    threads = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    try:
        _same_on_two_threads(keyframes, monkeypatch, verify_module)
    finally:
        o3d.utility.set_max_threads(threads)


def _count_extractions(monkeypatch, verify_module) -> list:
    """The kinds of features the verifier extracts from now on, one entry per call."""
    calls: list = []
    extract = verify_module.extract

    def counted(rgb, **kwargs):
        calls.append(kwargs["kind"])
        return extract(rgb, **kwargs)

    monkeypatch.setattr(verify_module, "extract", counted)
    return calls


def _same_on_two_threads(keyframes, monkeypatch, verify_module) -> None:
    queue = [LoopCandidate(0, 1, 0.9), LoopCandidate(0, 3, 0.8), LoopCandidate(1, 3, 0.7),
             LoopCandidate(0, 2, 0.6), LoopCandidate(2, 3, 0.5)]
    serial = Verifier(keyframes, VerifyConfig()).verify_queue(queue, workers=1)
    calls = _count_extractions(monkeypatch, verify_module)
    verifier = Verifier(keyframes, VerifyConfig())
    start = time.perf_counter()
    parallel = verifier.verify_queue(queue, workers=2)
    wall = time.perf_counter() - start
    assert [c for c, _ in parallel] == queue and len(serial) == len(queue)
    for (_, a), (_, b) in zip(serial, parallel):
        assert type(a) is type(b)
        if isinstance(a, LoopEdge):
            # Not bit for bit: Open3D's hybrid odometry gives other last digits for the same
            # pixels where its buffers land elsewhere in memory, which differs between two
            # verifiers whether one thread or two ran them; on this pair that grows to ~0.1 mm
            # (benchmarks/README.md, session 15). Wrong features or a mixed-up pair are cm off.
            np.testing.assert_allclose(a.T_ij, b.T_ij, rtol=0, atol=5e-4)
            np.testing.assert_allclose(a.information, b.information, rtol=0.02,
                                       atol=1e-6 * np.abs(a.information).max())
        else:
            assert a.reason == b.reason
    assert sum(isinstance(r, LoopEdge) for _, r in parallel) >= 2
    assert calls.count("rootsift") == 4  # keyframes 0-3, once each
    assert len(calls) == len(set(verifier._features)) and set(verifier.feature_seconds) == {0, 1, 2, 3}
    # what was charged is a share of the wall clock: each thread's seconds / 2, so no more than
    # the call took (charging each thread's seconds whole would count the overlap twice)
    assert 0 < verifier.cost([(c.i, c.j) for c in queue]) <= wall


def test_fallback_features_computed_ahead_are_used_and_charged(keyframes, monkeypatch):
    """ASIFT extracted by KeyframeFeatures' background worker (as while tracking runs): the
    verifier takes the finished ones at its first queue and extracts none of them again, the
    outcomes are those of a verifier that extracted everything itself, and each keyframe is
    charged the worker's CPU seconds; OpenCV's thread count is restored once the worker stops."""
    import cv2

    import slam.frontend.verify as verify_module
    from slam.frontend.descriptors import KeyframeFeatures
    from slam.frontend.verify import fallback_extractor

    config = VerifyConfig()
    assert fallback_extractor(config.model_copy(update={"fallback": "none"})) is None
    queue = [LoopCandidate(0, 2, 0.9), LoopCandidate(1, 2, 0.8)]  # 2 looks away: the fallback is tried
    alone = Verifier(keyframes, config).verify_queue(queue, workers=1)
    assert all(r.stats.get("features") == "asift" for _, r in alone)

    threads = cv2.getNumThreads()
    ahead = KeyframeFeatures(1000, fallback_extractor(config))
    for kf in keyframes[:3]:
        ahead.submit(kf)
    from concurrent.futures import wait

    wait(list(ahead._fallback_futures.values()))  # as if tracking had left the time to finish them
    calls = _count_extractions(monkeypatch, verify_module)
    verifier = Verifier(keyframes, config, background=ahead)
    tried = verifier.verify_queue(queue, workers=1)
    ahead.close()
    assert cv2.getNumThreads() == threads
    assert "asift" not in calls and verifier.background is None
    for (_, a), (_, b) in zip(alone, tried):
        assert type(a) is type(b) and a.reason == b.reason and a.stats == b.stats
    stored = fallback_extractor(config)(keyframes[2].rgb)[1]
    assert stored.dtype == np.uint8  # whole-number SIFT values kept in a quarter of the memory
    assert all(verifier.feature_seconds[k] > 0 for k in (0, 1, 2))


@pytest.fixture(scope="module")
def two_places():
    """Keyframes 0, 1 (5 frames apart) and their revisit 2, 3 (~20 s later, 5 frames apart), the
    revisit's tracked poses off the truth by one drift (6 cm, 3 degrees), as odometry leaves a
    second pass: the link prior must carry a verified edge across it."""
    poses, intrinsics, renderer, a, b = _room_revisit()
    drift = np.eye(4)
    drift[:3, :3] = Rotation.from_euler("z", 3, degrees=True).as_matrix()
    drift[:3, 3] = [0.06, -0.02, 0.01]
    result, truth = [], []
    for kid, frame in enumerate([a, a + 5, b, b + 5]):
        rgb, _, depth = renderer.render(poses[frame], np.random.default_rng(kid))
        tracked = poses[frame] if kid < 2 else drift @ poses[frame]
        result.append(Keyframe(kid, frame, float(kid), tracked, rgb, depth, intrinsics))
        truth.append(poses[frame])
    return result, truth


def _off(T, truth_i, truth_j):
    error = np.linalg.inv(np.linalg.inv(truth_i) @ truth_j) @ T
    return float(np.linalg.norm(error[:3, 3])), rotation_angle_deg(error[:3, :3])


def test_link_prior_verifies_the_links_other_pairs_without_features(two_places, monkeypatch):
    """The first pair of a link is verified from its features; the link's next pair starts from
    that edge carried along the tracked poses: no features extracted, the pose right to 2 cm /
    1 deg (the drift of the revisit cancels within it), charged its ICP alone. A pair of no
    link, and the same pair with link_prior off, use their features."""
    import slam.frontend.verify as verify_module

    keyframes, truth = two_places
    link = {"sequences": (0, 1)}
    queue = [LoopCandidate(0, 2, 0.9, link), LoopCandidate(1, 3, 0.8, link)]
    verifier = Verifier(keyframes, VerifyConfig())
    calls = _count_extractions(monkeypatch, verify_module)
    (_, first), (_, second) = verifier.verify_queue(queue, workers=1)
    assert isinstance(first, LoopEdge) and "prior" not in first.stats
    assert isinstance(second, LoopEdge), second
    assert second.stats["prior"] == [0, 2] and "matches" not in second.stats
    metres, degrees = _off(second.T_ij, truth[1], truth[3])
    assert metres < 0.02 and degrees < 1.0
    assert sorted(calls) == ["rootsift", "rootsift"]  # keyframes 0 and 2 only
    assert set(verifier.pair_seconds) == {(0, 2), (1, 3, 0, 2)}
    assert verifier.cost_of([(queue[1], second)]) == pytest.approx(verifier.pair_seconds[(1, 3, 0, 2)])
    assert verifier.cost_of(list(zip(queue, [first, second]))) == pytest.approx(
        verifier.pair_seconds[(0, 2)] + verifier.pair_seconds[(1, 3, 0, 2)]
        + verifier.feature_seconds[0] + verifier.feature_seconds[2])

    off = Verifier(keyframes, VerifyConfig(link_prior=False)).verify_queue(queue, workers=1)
    assert all("prior" not in r.stats for _, r in off)
    seen = []
    refused = Verifier(keyframes, VerifyConfig(), prior_ok=lambda edge: seen.append((edge.i, edge.j)) or False)
    assert all("prior" not in r.stats for _, r in refused.verify_queue(queue, workers=1))
    assert seen == [(0, 2), (1, 3)]  # an edge prior_ok refuses seeds no other pair
    unlinked = [LoopCandidate(0, 2, 0.9), LoopCandidate(1, 3, 0.8)]
    assert all("prior" not in r.stats for _, r in Verifier(keyframes, VerifyConfig()).verify_queue(unlinked))


def test_a_wrong_link_prior_gives_no_edge(two_places):
    """A prior 25 cm off the truth (a false edge of the same link) is refused by the geometric
    gates, not turned into a second false edge."""
    keyframes, truth = two_places
    bad = np.linalg.inv(truth[0]) @ truth[2]
    bad[:3, 3] += [0.25, 0.0, 0.0]
    result = Verifier(keyframes, VerifyConfig()).verify(LoopCandidate(1, 3, 0.8, {"sequences": (0, 1)}),
                                                        LoopEdge(0, 2, bad, np.eye(6), 0.9, {}))
    assert isinstance(result, Rejection), result
    assert result.stats["prior"] == [0, 2]


def test_link_priors_are_the_same_on_two_threads(two_places):
    """A candidate waits for its link's earlier ones, so its prior, and so its outcome, is the
    same on two threads as on one; other candidates fill the second thread meanwhile."""
    import open3d as o3d

    keyframes, _ = two_places
    link, other = {"sequences": (0, 1)}, {"sequences": (2, 3)}
    queue = [LoopCandidate(0, 2, 0.9, link), LoopCandidate(1, 3, 0.8, link), LoopCandidate(0, 1, 0.7, other),
             LoopCandidate(1, 2, 0.6, link), LoopCandidate(2, 3, 0.5, other), LoopCandidate(0, 3, 0.4, link)]
    threads = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    try:
        serial = Verifier(keyframes, VerifyConfig()).verify_queue(queue, workers=1)
        parallel = Verifier(keyframes, VerifyConfig()).verify_queue(queue, workers=2)
    finally:
        o3d.utility.set_max_threads(threads)
    assert [c for c, _ in parallel] == queue
    priors = [r.stats.get("prior") for _, r in serial]
    assert priors == [r.stats.get("prior") for _, r in parallel]
    assert priors[0] is None and priors[2] is None and priors[1] == [0, 2]
    for (_, a), (_, b) in zip(serial, parallel):
        assert type(a) is type(b)
        if isinstance(a, LoopEdge):
            np.testing.assert_allclose(a.T_ij, b.T_ij, rtol=0, atol=5e-4)


def test_a_pair_from_a_prior_must_fit_as_tightly_as_its_chains_root(two_places):
    """A pair from a prior must fit about as tightly as the pair from features its chain started
    at (link_prior_rmse_ratio, link_prior_rmse_slack_m): a looser fit is refused (a slide along
    a corridor fits loosely), and a derived edge passes its root's RMSE on to the pairs it seeds."""
    import dataclasses

    keyframes, _ = two_places
    link = {"sequences": (0, 1)}
    queue = [LoopCandidate(0, 2, 0.9, link), LoopCandidate(1, 3, 0.8, link), LoopCandidate(2, 3, 0.7, link)]
    # without the retry from features, which would take over a pair the gate refuses
    verifier = Verifier(keyframes, VerifyConfig(link_prior_retry_fit=False))
    (_, root), (_, derived), (_, third) = verifier.verify_queue(queue, workers=1)
    assert "prior" not in root.stats
    assert derived.stats["prior"] == [0, 2] and derived.stats["prior_rmse"] == root.stats["rmse"]
    # (2, 3) is nearer to (1, 3) than to (0, 2): seeded by the derived edge, judged by the root
    assert third.stats["prior"] == [1, 3] and third.stats["prior_rmse"] == root.stats["rmse"]

    # stricter than this derived pair fits (its RMSE is within a few % of its root's here)
    ratio = 0.5 * derived.stats["rmse"] / root.stats["rmse"]
    strict = VerifyConfig(link_prior_rmse_ratio=ratio, link_prior_rmse_slack_m=0.0, link_prior_retry_fit=False)
    refused = Verifier(keyframes, strict).verify(queue[1], root)
    assert isinstance(refused, Rejection) and "from the link prior's pose" in refused.reason, refused
    # the same pose from a derived prior is judged by that prior's root, not by its own fit
    loose = dataclasses.replace(derived, stats={**derived.stats, "rmse": 1.0})
    again = Verifier(keyframes, strict).verify(queue[1], dataclasses.replace(loose, i=0, j=2, T_ij=root.T_ij))
    assert isinstance(again, Rejection) and "from the link prior's pose" in again.reason, again


def test_a_pair_whose_prior_fits_too_loosely_is_verified_from_its_features(two_places):
    """link_prior_retry_fit: where the ICP from the carried pose converges but fails the fit gate,
    the pair is verified again from its own features (as retrieval would verify it), named after
    the prior, with both attempts charged; without the retry it stays refused."""
    keyframes, truth = two_places
    link = {"sequences": (0, 1)}
    queue = [LoopCandidate(0, 2, 0.9, link), LoopCandidate(1, 3, 0.8, link)]
    (_, root), (_, derived) = Verifier(keyframes, VerifyConfig()).verify_queue(queue, workers=1)
    assert derived.stats["prior"] == [0, 2]
    strict = dict(link_prior_rmse_ratio=0.5 * derived.stats["rmse"] / root.stats["rmse"], link_prior_rmse_slack_m=0.0)

    verifier = Verifier(keyframes, VerifyConfig(**strict))
    (_, first), (_, second) = verifier.verify_queue(queue, workers=1)
    assert isinstance(second, LoopEdge), second
    assert second.stats["retried_after_prior"] == [0, 2] and "prior" not in second.stats
    assert "matches" in second.stats  # from its features
    metres, degrees = _off(second.T_ij, truth[1], truth[3])
    assert metres < 0.02 and degrees < 1.0
    assert set(verifier.pair_seconds) == {(0, 2), (1, 3, 0, 2), (1, 3)}
    assert verifier.cost_of([(queue[1], second)]) == pytest.approx(
        verifier.pair_seconds[(1, 3, 0, 2)] + verifier.pair_seconds[(1, 3)]
        + verifier.feature_seconds[1] + verifier.feature_seconds[3])
    assert verifier.rejections.get("rmse") == 1  # the prior's attempt is counted as refused

    off = Verifier(keyframes, VerifyConfig(**strict, link_prior_retry_fit=False)).verify_queue(queue, workers=1)
    assert isinstance(off[1][1], Rejection) and "from the link prior's pose" in off[1][1].reason


def test_a_link_prior_with_nothing_near_its_pose_is_refused_not_searched_wider(two_places, monkeypatch):
    """Where the hybrid ICP finds nothing near the starting pose, a PnP pose is searched again by
    depth alone at 4x the distance (unregistered cameras leave it a few cm off), but a carried
    link prior is refused: a wider search from it is how a corridor's slide passed the gates
    (the demo's false edge of session 23, 10.8 cm off)."""
    keyframes, truth = two_places
    calls = []
    real = Verifier._dense_icp

    def nothing_near_the_start(self, source, target, kf_source, init, hybrid, widen=1.0):
        calls.append((hybrid, widen))
        if len(calls) == 1:  # the first hybrid ICP, from the starting pose
            return None
        return real(self, source, target, kf_source, init, hybrid, widen)

    monkeypatch.setattr(Verifier, "_dense_icp", nothing_near_the_start)
    candidate = LoopCandidate(1, 3, 0.8, {"sequences": (0, 1)})
    from_pnp = Verifier(keyframes, VerifyConfig()).verify(candidate)
    assert isinstance(from_pnp, LoopEdge) and from_pnp.stats["icp_fallback"], from_pnp
    assert (False, 4.0) in calls
    metres, degrees = _off(from_pnp.T_ij, truth[1], truth[3])
    assert metres < 0.02 and degrees < 1.0

    calls.clear()
    prior = LoopEdge(0, 2, np.linalg.inv(truth[0]) @ truth[2], np.eye(6), 0.9, {"rmse": 0.002})
    from_prior = Verifier(keyframes, VerifyConfig()).verify(candidate, prior)
    assert isinstance(from_prior, Rejection), from_prior
    assert from_prior.reason == "icp: no correspondences near the link prior's pose"
    assert calls == [(True, 1.0)] and "icp_fallback" not in from_prior.stats
    assert from_prior.stats["prior"] == [0, 2]


def test_a_loosely_fitting_pair_from_features_seeds_no_link_prior(two_places):
    """link_prior_max_root_rmse_m: a pair verified from its features whose ICP RMSE is above the
    limit is kept as an edge but gives its link no prior, so the link's next pair is verified from
    its own features; above the root's RMSE the prior is used as before."""
    keyframes, _ = two_places
    link = {"sequences": (0, 1)}
    queue = [LoopCandidate(0, 2, 0.9, link), LoopCandidate(1, 3, 0.8, link)]
    (_, root), (_, second) = Verifier(keyframes, VerifyConfig()).verify_queue(queue, workers=1)
    assert isinstance(root, LoopEdge) and second.stats["prior"] == [0, 2]
    rmse = root.stats["rmse"]

    tight = VerifyConfig(link_prior_max_root_rmse_m=0.5 * rmse)
    (_, root2), (_, second2) = Verifier(keyframes, tight).verify_queue(queue, workers=1)
    assert isinstance(root2, LoopEdge) and root2.stats["rmse"] == pytest.approx(rmse, rel=1e-3)  # still an edge
    assert isinstance(second2, LoopEdge) and "prior" not in second2.stats, second2.stats
    assert "matches" in second2.stats  # from its own features

    enough = VerifyConfig(link_prior_max_root_rmse_m=1.5 * rmse)
    (_, _), (_, second3) = Verifier(keyframes, enough).verify_queue(queue, workers=1)
    assert second3.stats["prior"] == [0, 2]

"""Loop acceptance: uncertainty propagation along the odometry and the consistency tests."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam.backend.acceptance import (
    UNBOUNDED,
    OdometryChain,
    accept_loops,
    adjoint,
    capped_covariance,
    compose,
    covariance_of,
    inverse,
    information_of,
    log_se3_approx,
    odometry_test,
    step_covariance,
)
from slam.backend.pose_graph import OdometryEdge, optimise_keyframes
from slam.config import PoseGraphConfig
from slam.types import LoopEdge


def se3(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def exp_small(xi: np.ndarray) -> np.ndarray:
    return se3(xi[:3], xi[3:])


def test_adjoint_moves_a_perturbation_across_a_pose():
    rng = np.random.default_rng(0)
    T = se3(rng.normal(size=3), rng.normal(size=3))
    xi = rng.normal(size=6) * 1e-4
    left = T @ exp_small(xi) @ np.linalg.inv(T)
    np.testing.assert_allclose(log_se3_approx(left), adjoint(T) @ xi, atol=1e-7)  # first order in xi


def test_chain_covariance_matches_monte_carlo():
    rng = np.random.default_rng(1)
    steps = [se3(rng.normal(size=3) * 0.2, rng.normal(size=3) * 0.3) for _ in range(8)]
    sigmas = [np.diag(rng.uniform(0.5, 2.0, 6) * 1e-3) ** 2 for _ in steps]
    T_mean, predicted = compose(list(zip(steps, sigmas)))
    samples = []
    for _ in range(4000):
        T = np.eye(4)
        for step, sigma in zip(steps, sigmas):
            T = T @ step @ exp_small(rng.multivariate_normal(np.zeros(6), sigma))
        samples.append(log_se3_approx(np.linalg.inv(T_mean) @ T))
    empirical = np.cov(np.array(samples).T)
    # Diagonal within 10 %, and the whole matrix close in norm (first order, small noise).
    np.testing.assert_allclose(np.diag(empirical), np.diag(predicted), rtol=0.1)
    assert np.linalg.norm(empirical - predicted) < 0.1 * np.linalg.norm(predicted)


def test_inverse_chain_and_break():
    rng = np.random.default_rng(2)
    steps = [(se3(rng.normal(size=3) * 0.1, rng.normal(size=3) * 0.1), np.eye(6) * 1e-4) for _ in range(4)]
    chain = OdometryChain(steps)
    T_03, S_03 = chain.between(0, 3)
    T_30, S_30 = chain.between(3, 0)
    np.testing.assert_allclose(T_30 @ T_03, np.eye(4), atol=1e-12)
    A = adjoint(T_03)
    np.testing.assert_allclose(S_30, A @ S_03 @ A.T, atol=1e-15)
    broken = OdometryChain(steps[:2] + [(steps[2][0], covariance_of(np.zeros((6, 6))))] + steps[3:])
    assert broken.between(0, 4)[1].max() >= UNBOUNDED


def test_prepared_pairs_are_the_composed_chain_and_read_only():
    """The chain walks forward from the earlier keyframe and remembers what it found; the values
    are compose()'s (its sum taken from the other end) to rounding, in either order, across a
    break too, whether prepared in bulk or asked one by one."""
    rng = np.random.default_rng(4)
    steps = [(se3(rng.normal(size=3) * 0.1, rng.normal(size=3) * 0.3), np.diag(rng.uniform(1e-6, 1e-3, 6)))
             for _ in range(40)]
    steps[25] = (steps[25][0], covariance_of(np.zeros((6, 6))))   # a tracking break
    pairs = [(0, 39), (3, 17), (17, 3), (20, 30), (5, 5), (12, 13), (0, 26)]
    prepared, asked = OdometryChain(steps), OdometryChain(steps)
    prepared.prepare(pairs)
    for i, j in pairs:
        a, b = min(i, j), max(i, j)
        T, S = compose(steps[a:b]) if a != b else (np.eye(4), np.zeros((6, 6)))
        if i > j:
            T, S = inverse(T, S)
        for chain in (prepared, asked):
            T_c, S_c = chain.between(i, j)
            np.testing.assert_allclose(T_c, T, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(S_c, S, rtol=1e-9, atol=1e-13 * np.abs(S).max() + 1e-18)
    T_known, _ = prepared.between(0, 39)
    with pytest.raises(ValueError):
        T_known[0, 0] = 2.0   # remembered values are shared: nobody may change them


def test_capped_covariance_keeps_the_shape_and_caps_the_trust():
    info = np.diag([1e6, 1e6, 1e2, 4e6, 4e6, 4e6])  # one rotation axis weakly constrained
    cov = capped_covariance(info, np.radians(0.5), 0.01)
    sigmas = np.sqrt(np.diag(cov))
    assert sigmas[3:].min() == pytest.approx(0.01, rel=1e-3)  # best translation: exactly the cap
    assert sigmas[:2].min() >= np.radians(0.5) * 0.999  # rotation no better than its cap
    assert sigmas[2] > 50 * sigmas[0]  # the weak direction stays weak
    np.testing.assert_allclose(information_of(cov) @ cov, np.eye(6), atol=1e-6)
    assert np.diag(covariance_of(np.zeros((6, 6)))).min() >= UNBOUNDED


def test_step_covariance_grows_with_motion():
    config = PoseGraphConfig()
    info = np.eye(6) * 1e8
    small = step_covariance(se3([0, 0, 0.01], [0.01, 0, 0]), info, config)
    large = step_covariance(se3([0, 0, 0.3], [0.5, 0, 0]), info, config)
    assert np.all(np.diag(large) > np.diag(small))
    expected_t = config.odometry_sigma_m + config.odometry_sigma_per_m * 0.5
    assert np.sqrt(large[3, 3]) == pytest.approx(expected_t, rel=1e-3)


# -- the consistency tests ------------------------------------------------------------------------


def straight_walk(n: int = 30) -> np.ndarray:
    """Keyframes 8 cm and 4 degrees apart along a gentle arc (T_world_cam)."""
    poses = [np.eye(4)]
    step = se3([0, np.radians(4.0), 0], [0.08, 0, 0.0])
    for _ in range(n - 1):
        poses.append(poses[-1] @ step)
    return np.array(poses)


# The shape of a depth registration's information: points ~2 m away constrain rotation 4x more
# (per radian) than translation (per metre).
TRACKER_INFORMATION = np.diag([4e8] * 3 + [1e8] * 3)


def odometry_of(poses: np.ndarray, config: PoseGraphConfig) -> list[OdometryEdge]:
    edges = []
    for k in range(len(poses) - 1):
        T = np.linalg.inv(poses[k]) @ poses[k + 1]
        edges.append(OdometryEdge(k, k + 1, T, information_of(step_covariance(T, TRACKER_INFORMATION, config))))
    return edges


def loop(poses: np.ndarray, i: int, j: int, metres: float, degrees: float, sigma_m=0.005, sigma_deg=0.25) -> LoopEdge:
    """A loop edge (i, j) off the true relative pose by ``metres`` and ``degrees`` (about and
    along skewed axes), with the information of a verified edge of that accuracy."""
    truth = np.linalg.inv(poses[i]) @ poses[j]
    axis = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
    off = se3(axis * np.radians(degrees), np.array([1.0, 0.5, -0.4]) / np.linalg.norm([1.0, 0.5, -0.4]) * metres)
    cov = np.diag([np.radians(sigma_deg) ** 2] * 3 + [sigma_m**2] * 3)
    return LoopEdge(i, j, truth @ off, information_of(cov), 1.0)


def test_a_loop_3cm_and_1_5deg_off_accurate_odometry_is_refused():
    # The real-data failure of issue 9: a loop that passes verification (it looks right) but is
    # 3 cm / 1.5 deg off, between keyframes whose odometry is known to be more accurate than that
    # (an odometry model of 1 mm + 1 % and 0.05 deg + 0.5 % per step).
    config = PoseGraphConfig(loop_consistency="odometry", odometry_sigma_m=0.001, odometry_sigma_per_m=0.01,
                             odometry_sigma_deg=0.05, odometry_sigma_per_deg=0.005)
    truth = straight_walk(20)
    odometry = odometry_of(truth, config)
    chain = OdometryChain([(e.T_ij, covariance_of(e.information)) for e in odometry])
    good, bad = loop(truth, 2, 14, 0.004, 0.2), loop(truth, 3, 15, 0.03, 1.5)
    result = accept_loops([good, bad], chain, [covariance_of(good.information), covariance_of(bad.information)], config)
    assert result.accepted == [0]
    assert "inconsistent with odometry" in result.reasons[1]
    assert result.odometry_d2[1] > result.threshold > result.odometry_d2[0]


def test_one_loop_odometry_test_is_the_acceptances_first_test():
    """odometry_test (which edges may seed a link prior) says of each loop what accept_loops'
    odometry test says of it, and lets everything through with loop_consistency none."""
    config = PoseGraphConfig(loop_consistency="odometry", odometry_sigma_m=0.001, odometry_sigma_per_m=0.01,
                             odometry_sigma_deg=0.05, odometry_sigma_per_deg=0.005)
    truth = straight_walk(20)
    odometry = odometry_of(truth, config)
    loops = [loop(truth, 2, 14, 0.004, 0.2), loop(truth, 3, 15, 0.03, 1.5), loop(truth, 0, 19, 1.0, 40.0)]
    chain = OdometryChain([(e.T_ij, covariance_of(e.information)) for e in odometry])
    accepted = accept_loops(loops, chain, [covariance_of(l.information) for l in loops], config).accepted
    consistent = odometry_test(odometry, config)
    assert [consistent(l) for l in loops] == [k in accepted for k in range(len(loops))] == [True, False, False]
    anything = odometry_test(odometry, config.model_copy(update={"loop_consistency": "none"}))
    assert all(anything(l) for l in loops)


def test_pcm_keeps_the_largest_set_of_loops_that_agree():
    # The default odometry model over 22 keyframes is too uncertain to refuse a loop that is
    # 3 cm / 1.5 deg off, but three correct loops at the same revisit disagree with it.
    config = PoseGraphConfig()
    assert config.loop_consistency == "pcm"
    truth = straight_walk(30)
    odometry = odometry_of(truth, config)
    chain = OdometryChain([(e.T_ij, covariance_of(e.information)) for e in odometry])
    loops = [loop(truth, 3, 26, 0.003, 0.1), loop(truth, 3, 24, 0.003, 0.1), loop(truth, 2, 25, 0.004, 0.15),
             loop(truth, 4, 25, 0.003, 0.1), loop(truth, 3, 25, 0.03, 1.5)]
    covs = [covariance_of(e.information) for e in loops]
    odometry_only = config.model_copy(update={"loop_consistency": "odometry"})
    assert accept_loops(loops, chain, covs, odometry_only).accepted == [0, 1, 2, 3, 4]
    result = accept_loops(loops, chain, covs, config)
    assert result.accepted == [0, 1, 2, 3]
    assert "largest consistent set" in result.reasons[4]


def test_no_consistent_loop_leaves_the_odometry_trajectory_exactly():
    config = PoseGraphConfig()
    truth = straight_walk(20)
    odometry = odometry_of(truth, config)
    result = optimise_keyframes(truth, odometry, [loop(truth, 1, 16, 0.3, 10.0)], config)
    assert result.kept_loops == [] and list(result.rejected_loops) == [(1, 16)]
    np.testing.assert_array_equal(result.poses, truth)


def test_correct_loops_remove_drift():
    # Odometry noise as the default model expects it (random, per step), so the chain drifts;
    # two correct loops back to the start pass both tests and pull the end back.
    config = PoseGraphConfig()
    rng = np.random.default_rng(4)
    truth = straight_walk(30)
    tracked, odometry = [truth[0]], []
    for k in range(29):
        T_true = np.linalg.inv(truth[k]) @ truth[k + 1]
        cov = step_covariance(T_true, TRACKER_INFORMATION, config)
        T = T_true @ exp_small(rng.multivariate_normal(np.zeros(6), cov))
        tracked.append(tracked[-1] @ T)
        odometry.append(OdometryEdge(k, k + 1, T, information_of(step_covariance(T, TRACKER_INFORMATION, config))))
    tracked = np.array(tracked)
    loops = [loop(truth, 0, 29, 0.003, 0.1), loop(truth, 1, 28, 0.003, 0.1)]
    result = optimise_keyframes(tracked, odometry, loops, config)
    assert sorted(result.kept_loops) == [(0, 29), (1, 28)] and not result.rejected_loops

    def end_error(poses):
        return np.linalg.norm(poses[-1][:3, 3] - truth[-1][:3, 3])

    assert end_error(tracked) > 0.03, "the chain should drift"
    assert end_error(result.poses) < 0.3 * end_error(tracked)


# -- the pairwise test in batches and the maximum consistent set ----------------------------------


def test_batched_pairwise_test_is_the_pair_by_pair_one_across_a_break_and_both_orders():
    from slam.backend.acceptance import pairwise_d2

    config = PoseGraphConfig()
    truth = straight_walk(40)
    odometry = odometry_of(truth, config)
    steps = [(e.T_ij, covariance_of(e.information)) for e in odometry]
    steps[20] = (steps[20][0], np.eye(6) * UNBOUNDED)  # a tracking break between keyframes 20 and 21
    chain = OdometryChain(steps)
    rng = np.random.default_rng(3)
    loops = []
    for _ in range(25):  # loops either side of the break and across it, in any keyframe order
        i, j = (int(v) for v in rng.choice(40, size=2, replace=False))
        loops.append(loop(truth, i, j, float(rng.uniform(0, 0.05)), float(rng.uniform(0, 3))))
    covs = [covariance_of(e.information) for e in loops]
    d2 = pairwise_d2(loops, OdometryChain(steps), covs, chunk=7)  # several batches
    assert d2.shape == (25, 25) and np.all(np.diag(d2) == 0) and np.array_equal(d2, d2.T)
    for a in range(25):
        for b in range(a + 1, 25):
            A, B = loops[a], loops[b]
            T_ik, S_ik = chain.between(A.i, B.i)
            T_lj, S_lj = chain.between(B.j, A.j)
            T_pred, S_pred = compose([(T_ik, S_ik), (B.T_ij, covs[b]), (T_lj, S_lj)])
            e = log_se3_approx(np.linalg.inv(T_pred) @ A.T_ij)
            expected = float(e @ np.linalg.solve(S_pred + covs[a], e))
            assert d2[a, b] == pytest.approx(expected, rel=1e-9, abs=1e-9)


def test_largest_compatible_set_is_a_maximum_clique_and_prefers_earlier_items():
    import networkx as nx

    from slam.backend.acceptance import largest_compatible_set

    rng = np.random.default_rng(5)
    for trial in range(30):
        n = int(rng.integers(2, 40))
        compatible = rng.random((n, n)) < rng.uniform(0.5, 0.98)
        compatible = np.triu(compatible, 1)
        compatible = compatible | compatible.T
        np.fill_diagonal(compatible, True)
        chosen = largest_compatible_set(compatible)
        assert np.all(compatible[np.ix_(chosen, chosen)]), "not a clique"
        graph = nx.Graph()
        graph.add_nodes_from(range(n))
        graph.add_edges_from(zip(*np.nonzero(np.triu(compatible, 1))))
        best, _ = nx.max_weight_clique(graph, weight=None)
        assert len(chosen) == len(best), f"trial {trial}: {len(chosen)} items, the maximum is {len(best)}"
    # Ties go to the earlier items: 1 and 3 conflict with each other only.
    compatible = np.ones((5, 5), bool)
    compatible[1, 3] = compatible[3, 1] = False
    assert largest_compatible_set(compatible) == [0, 1, 2, 4]
    assert largest_compatible_set(np.ones((4, 4), bool)) == [0, 1, 2, 3]


def test_pcm_over_hundreds_of_loops_keeps_the_good_ones_and_drops_the_bad():
    # 300 loops over 400 keyframes, 10 % of them wrong (a twin place: 0.3 m and 10 deg off, each
    # its own way): the pairwise test in batches and the exact set (the former pure-Python clique
    # search took minutes at this size).
    config = PoseGraphConfig()
    truth = straight_walk(400)
    chain = OdometryChain([(e.T_ij, covariance_of(e.information)) for e in odometry_of(truth, config)])
    rng = np.random.default_rng(0)
    loops, bad = [], []
    for k in range(300):
        i = int(rng.integers(0, 340))
        j = int(rng.integers(i + 30, 400))
        edge = loop(truth, i, j, 0.003, 0.1)
        if rng.random() < 0.1:
            axis = rng.normal(size=3)
            off = se3(axis / np.linalg.norm(axis) * np.radians(10.0), rng.normal(size=3) / np.sqrt(3) * 0.3)
            edge = LoopEdge(i, j, edge.T_ij @ off, edge.information, 1.0)
            bad.append(k)
        loops.append(edge)
    result = accept_loops(loops, chain, [covariance_of(e.information) for e in loops], config)
    assert 20 <= len(bad) <= 40
    assert sorted(set(range(300)) - set(bad)) == result.accepted

"""Trajectory metrics (slam.eval.metrics): hand-checked cases, then agreement with evo.

evo is GPL-3 and only ever imported here, in the tests, as a second implementation of the same
definitions (association within 20 ms, SE(3) Umeyama alignment, APE translation part, RPE).
"""

from __future__ import annotations

import copy
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam.eval.metrics import (
    ErrorStats,
    absolute_trajectory_error,
    associate_trajectories,
    relative_pose_error,
    umeyama_alignment,
)
from slam.io.trajectory import read_tum, write_tum
from slam.types import Trajectory

T0 = 1311868163.8697  # a TUM-like Unix time, so that float64 precision is exercised too


def _se3(rotvec, translation) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    pose[:3, 3] = translation
    return pose


def _random_walk(n: int = 60, seed: int = 0, rate_hz: float = 30.0) -> Trajectory:
    """A smooth, non-planar hand-held-like trajectory (T_world_cam) at ``rate_hz``."""
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(np.cumsum(rng.normal(scale=0.03, size=(n, 3)), axis=0)).as_matrix()
    poses[:, :3, 3] = np.cumsum(rng.normal(scale=0.02, size=(n, 3)) + [0.01, 0.005, 0.002], axis=0)
    return Trajectory(T0 + np.arange(n) / rate_hz, poses)


def _rotation_deg(rotation: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(rotation).magnitude()))


# -- Umeyama ----------------------------------------------------------------------------------
def test_umeyama_recovers_a_known_rigid_transform():
    rng = np.random.default_rng(1)
    source = rng.uniform(-2.0, 2.0, size=(40, 3))
    truth = _se3([0.4, -1.1, 2.0], [1.5, -0.3, 0.8])
    target = source @ truth[:3, :3].T + truth[:3, 3]
    np.testing.assert_allclose(umeyama_alignment(source, target), truth, atol=1e-12)


def test_umeyama_on_coplanar_points_is_still_a_rotation():
    # A planar trajectory makes the covariance rank 2: the reflection fix must pick det = +1.
    rng = np.random.default_rng(2)
    source = np.c_[rng.uniform(-1, 1, size=(30, 2)), np.zeros(30)]
    truth = _se3([2.5, 0.3, -0.7], [0.0, 2.0, -1.0])
    target = source @ truth[:3, :3].T + truth[:3, 3]
    found = umeyama_alignment(source, target)
    assert np.linalg.det(found[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(found, truth, atol=1e-12)


def test_umeyama_never_returns_a_reflection():
    rng = np.random.default_rng(3)
    source = rng.normal(size=(25, 3))
    mirrored = source * [1.0, 1.0, -1.0]  # no rotation maps a point set onto its mirror image
    found = umeyama_alignment(source, mirrored)
    np.testing.assert_allclose(found[:3, :3] @ found[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(found[:3, :3]) == pytest.approx(1.0)


def test_umeyama_with_two_points_only_translates():
    source = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    target = source[:, ::-1] + [0.5, 0.5, 0.5]
    found = umeyama_alignment(source, target)
    np.testing.assert_array_equal(found[:3, :3], np.eye(3))
    np.testing.assert_allclose(found[:3, 3], target.mean(0) - source.mean(0))


# -- ATE --------------------------------------------------------------------------------------
def test_ate_of_a_rigidly_moved_copy_is_zero_and_the_alignment_undoes_the_move():
    gt = _random_walk()
    world_change = _se3([0.3, -0.5, 1.9], [4.0, -2.0, 0.7])  # the estimate lives in another world frame
    estimate = Trajectory(gt.timestamps, world_change @ gt.poses)
    ate = absolute_trajectory_error(estimate, gt)
    assert ate.stats.count == len(gt)
    assert ate.stats.rmse < 1e-9 and ate.stats.max < 1e-9
    np.testing.assert_allclose(ate.alignment, np.linalg.inv(world_change), atol=1e-9)
    np.testing.assert_allclose(ate.aligned_positions, gt.positions, atol=1e-9)
    # without alignment the move itself is the error
    assert absolute_trajectory_error(estimate, gt, align=False).stats.rmse > 1.0


def test_ate_of_an_offset_on_half_the_poses_unaligned():
    gt = _random_walk(n=40)
    poses = gt.poses.copy()
    poses[20:, :3, 3] += [0.0, 0.1, 0.0]  # the second half is 0.1 m off
    stats = absolute_trajectory_error(Trajectory(gt.timestamps, poses), gt, align=False).stats
    # errors: 20 x 0.0 and 20 x 0.1 -> rmse sqrt(0.01 / 2), mean and median 0.05
    assert stats.rmse == pytest.approx(np.sqrt(0.005), rel=1e-9)
    assert stats.mean == pytest.approx(0.05, rel=1e-9)
    assert stats.median == pytest.approx(0.05, rel=1e-9)
    assert stats.max == pytest.approx(0.1, rel=1e-9)
    assert stats.min == pytest.approx(0.0, abs=1e-12)
    assert stats.std == pytest.approx(0.05, rel=1e-9)
    assert stats.count == 40


def test_ate_of_an_offset_on_half_the_poses_aligned():
    # The camera pauses: every ground-truth position appears twice and one copy is 0.1 m off.
    # The cross-covariance is then symmetric positive definite, so the best rotation is the
    # identity and the best translation is half the offset: every error is exactly 0.05 m.
    walk = _random_walk(n=30)
    offset = np.array([0.06, 0.0, -0.08])  # |offset| = 0.1 m
    gt_poses = np.repeat(walk.poses, 2, axis=0)
    est_poses = gt_poses.copy()
    est_poses[1::2, :3, 3] += offset
    stamps = T0 + np.arange(len(gt_poses)) / 30.0
    ate = absolute_trajectory_error(Trajectory(stamps, est_poses), Trajectory(stamps, gt_poses))
    np.testing.assert_allclose(ate.alignment[:3, :3], np.eye(3), atol=1e-9)
    np.testing.assert_allclose(ate.alignment[:3, 3], -offset / 2, atol=1e-9)
    np.testing.assert_allclose(ate.errors, 0.05, atol=1e-9)
    assert ate.stats.rmse == pytest.approx(0.05, rel=1e-7)
    assert ate.stats.std == pytest.approx(0.0, abs=1e-7)


def test_ate_needs_two_associated_poses():
    gt = _random_walk(n=10)
    far = Trajectory(gt.timestamps + 100.0, gt.poses)
    with pytest.raises(ValueError, match="0 estimated poses"):
        absolute_trajectory_error(far, gt)
    one = Trajectory(gt.timestamps[:1], gt.poses[:1])
    with pytest.raises(ValueError, match="1 estimated poses"):
        absolute_trajectory_error(one, gt)


def test_error_stats_of_nothing_is_nan_with_count_zero():
    stats = ErrorStats.of(np.array([]))
    assert stats.count == 0 and np.isnan(stats.rmse) and np.isnan(stats.max)
    assert ErrorStats.of(np.array([3.0, 4.0])).to_dict()["rmse"] == pytest.approx(np.sqrt(12.5))


# -- association ------------------------------------------------------------------------------
def _marked(stamps) -> Trajectory:
    """Poses whose x coordinate is their index, so that pairs can be read back."""
    poses = np.tile(np.eye(4), (len(stamps), 1, 1))
    poses[:, 0, 3] = np.arange(len(stamps))
    return Trajectory(np.asarray(stamps, dtype=float), poses)


def test_association_drops_poses_farther_than_max_dt():
    gt = _marked(T0 + np.arange(5.0))  # ground truth once a second
    estimate = _marked(T0 + np.array([0.0, 1.019, 1.9785, 3.025, 5.5]))
    est, ref = associate_trajectories(estimate, gt, max_dt=0.02)
    # kept: 0 -> 0, 1.019 -> 1 (19 ms), 1.9785 -> 2 (21.5 ms is too far: dropped), 3.025 dropped,
    # 5.5 is past the end
    np.testing.assert_array_equal(est[:, 0, 3], [0, 1])
    np.testing.assert_array_equal(ref[:, 0, 3], [0, 1])
    # a looser threshold keeps the 21.5 and 25 ms ones
    est, ref = associate_trajectories(estimate, gt, max_dt=0.03)
    np.testing.assert_array_equal(est[:, 0, 3], [0, 1, 2, 3])
    np.testing.assert_array_equal(ref[:, 0, 3], [0, 1, 2, 3])


def test_association_is_one_to_one_and_the_closest_wins():
    gt = _marked(T0 + np.arange(3.0))
    # estimates 1 and 2 both want ground-truth pose 1; estimate 2 is closer (4 ms vs 12 ms)
    estimate = _marked(T0 + np.array([0.0, 0.988, 1.004, 2.0]))
    est, ref = associate_trajectories(estimate, gt)
    np.testing.assert_array_equal(est[:, 0, 3], [0, 2, 3])
    np.testing.assert_array_equal(ref[:, 0, 3], [0, 1, 2])
    assert len(np.unique(ref[:, 0, 3])) == len(ref)


def test_association_sorts_unsorted_input_by_time():
    gt = _marked(T0 + np.array([2.0, 0.0, 1.0]))
    estimate = _marked(T0 + np.array([1.005, 2.003, 0.001]))
    est, ref = associate_trajectories(estimate, gt)
    np.testing.assert_array_equal(est[:, 0, 3], [2, 0, 1])  # time order
    np.testing.assert_array_equal(ref[:, 0, 3], [1, 2, 0])


def test_ate_counts_only_associated_poses():
    gt = _random_walk(n=30)
    stamps = gt.timestamps.copy()
    stamps[::3] += 0.05  # every third estimate is 50 ms late: no ground truth within 20 ms
    ate = absolute_trajectory_error(Trajectory(stamps, gt.poses), gt)
    assert ate.stats.count == 20
    assert ate.stats.rmse < 1e-9


# -- RPE --------------------------------------------------------------------------------------
def _with_one_bad_step(gt: Trajectory, step: int, error: np.ndarray) -> Trajectory:
    """The estimate equals ``gt`` except that the relative motion from ``step`` to ``step + 1``
    is ``rel_gt @ error``; the error is carried along (chained) by every later pose."""
    rel = np.linalg.inv(gt.poses[:-1]) @ gt.poses[1:]
    rel[step] = rel[step] @ error
    poses = [gt.poses[0]]
    for r in rel:
        poses.append(poses[-1] @ r)
    return Trajectory(gt.timestamps, np.array(poses))


def test_rpe_by_frames_finds_the_one_bad_step():
    gt = _random_walk(n=50, seed=4)
    error = _se3(np.radians(2.0) * np.array([0.0, 0.6, 0.8]), [0.03, 0.0, -0.04])  # 2 deg, 5 cm
    estimate = _with_one_bad_step(gt, 20, error)
    # the chained error makes the ATE large, but RPE sees a single bad step
    assert absolute_trajectory_error(estimate, gt, align=False).stats.max > 0.05
    rpe = relative_pose_error(estimate, gt, delta=1, unit="frames")
    n_pairs = len(gt) - 1
    assert rpe.translation.count == n_pairs and rpe.rotation_deg.count == n_pairs
    assert rpe.translation.max == pytest.approx(0.05, rel=1e-6)
    assert rpe.rotation_deg.max == pytest.approx(2.0, rel=1e-6)
    assert rpe.translation.rmse == pytest.approx(0.05 / np.sqrt(n_pairs), rel=1e-6)
    assert rpe.rotation_deg.mean == pytest.approx(2.0 / n_pairs, rel=1e-4)
    assert rpe.translation.median < 1e-9
    # RPE needs no alignment: the same estimate in another world frame gives the same errors
    moved = Trajectory(estimate.timestamps, _se3([1.0, 2.0, 0.5], [3.0, 0.0, -1.0]) @ estimate.poses)
    again = relative_pose_error(moved, gt, delta=1, unit="frames")
    assert again.translation.rmse == pytest.approx(rpe.translation.rmse, rel=1e-6)
    # 5 frames apart, the 5 pairs that span the bad step carry its error
    rpe5 = relative_pose_error(estimate, gt, delta=5, unit="frames")
    assert rpe5.translation.count == len(gt) - 5
    assert rpe5.rotation_deg.max == pytest.approx(2.0, rel=1e-6)
    assert rpe5.rotation_deg.rmse == pytest.approx(2.0 * np.sqrt(5 / (len(gt) - 5)), rel=1e-4)


def test_rpe_by_metres_pairs_poses_one_metre_of_path_apart():
    # A straight walk of 0.125 m per frame (exact in binary): 1 m is exactly 8 frames.
    n = 40
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = 0.125 * np.arange(n)
    gt = Trajectory(T0 + np.arange(n) / 30.0, poses)
    estimate = _with_one_bad_step(gt, 10, _se3([0, 0, 0], [0.0, 0.05, 0.0]))
    rpe = relative_pose_error(estimate, gt, delta=1.0, unit="m")
    assert rpe.unit == "m" and rpe.delta == 1.0
    assert rpe.translation.count == n - 8  # pairs (i, i + 8)
    # the 8 pairs (3..10, +8) that contain the step 10 -> 11 are 5 cm off, the others exact
    assert rpe.translation.max == pytest.approx(0.05, rel=1e-9)
    assert rpe.translation.rmse == pytest.approx(0.05 * np.sqrt(8 / (n - 8)), rel=1e-9)
    assert rpe.rotation_deg.max < 1e-6
    # longer than the whole path: no pair at all
    assert relative_pose_error(estimate, gt, delta=10.0, unit="m").translation.count == 0


def test_rpe_rejects_a_bad_delta_or_unit():
    gt = _random_walk(n=10)
    with pytest.raises(ValueError, match=">= 1"):
        relative_pose_error(gt, gt, delta=0, unit="frames")
    with pytest.raises(ValueError, match="unknown RPE unit"):
        relative_pose_error(gt, gt, delta=1, unit="seconds")


# -- agreement with evo on a real ground truth ------------------------------------------------
def _perturbed_estimate(gt: Trajectory, seed: int = 7) -> Trajectory:
    """A plausible SLAM output: a 30 Hz camera clock over the ground truth's time span (so some
    frames fall into the ground truth's gaps: fr2_desk has 135 over 20 ms), timestamps jittered
    by up to 9 ms, the pose of the nearest ground-truth sample with per-pose noise (5 mm,
    0.3 deg), a slowly growing drift (rotation about z and translation), all in a world frame
    rigidly offset from the ground truth's. Three extra poses before the ground truth starts
    have nothing to associate with."""
    rng = np.random.default_rng(seed)
    clock = np.arange(gt.timestamps[0], gt.timestamps[-1], 1.0 / 30.0)
    m = len(clock)
    nearest = np.clip(np.searchsorted(gt.timestamps, clock), 0, len(gt) - 1)
    stamps = clock + rng.uniform(-0.009, 0.009, size=m)
    noise = np.array([_se3(r, t) for r, t in zip(rng.normal(scale=np.radians(0.3), size=(m, 3)),
                                                 rng.normal(scale=0.005, size=(m, 3)))])
    progress = np.linspace(0.0, 1.0, m)
    drift = np.array([_se3([0.0, 0.0, np.radians(4.0) * s], [0.15 * s, -0.05 * s, 0.02 * s]) for s in progress])
    offset = _se3([0.2, -0.4, 1.3], [2.0, -1.0, 0.5])
    poses = offset @ drift @ gt.poses[nearest] @ noise
    early = gt.timestamps[0] - 10.0 + np.arange(3)
    return Trajectory(np.r_[early, stamps], np.concatenate([poses[:3], poses]))


def _drop_shared_matches(estimate: Trajectory, gt: Trajectory, max_dt: float) -> Trajectory:
    """``estimate`` without the poses that evo would pair with a ground-truth pose already
    claimed by a closer estimate (evo's association is not one-to-one, ours is)."""
    from evo.core import sync

    est_idx, gt_idx = sync.matching_time_indices(estimate.timestamps, gt.timestamps, max_dt)
    est_idx, gt_idx = np.asarray(est_idx), np.asarray(gt_idx)
    dt = np.abs(estimate.timestamps[est_idx] - gt.timestamps[gt_idx])
    keep = np.ones(len(estimate), dtype=bool)
    for g in np.unique(gt_idx[np.bincount(gt_idx)[gt_idx] > 1]):
        claimants = np.flatnonzero(gt_idx == g)
        keep[est_idx[claimants[claimants != claimants[np.argmin(dt[claimants])]]]] = False
    return Trajectory(estimate.timestamps[keep], estimate.poses[keep])


@pytest.fixture(scope="module")
def evo_files(data_dir: Path, tmp_path_factory) -> dict[str, Path]:
    """fr2_desk's ground truth and perturbed estimates, all written by our TUM writer:
    ``gt``, ``raw`` (the estimate) and ``est`` (the estimate without the few poses that share
    a ground-truth pose with a closer one, where evo and we associate differently)."""
    folder = tmp_path_factory.mktemp("evo")
    gt = read_tum(data_dir / "tum_fr2_desk_gt_only" / "groundtruth.txt")
    raw = _perturbed_estimate(gt)
    paths = {"gt": folder / "groundtruth.tum", "raw": folder / "raw.tum", "est": folder / "estimate.tum"}
    write_tum(gt, paths["gt"])  # our writer, so that evo reads our files on both sides
    write_tum(raw, paths["raw"])
    write_tum(_drop_shared_matches(raw, gt, 0.02), paths["est"])
    return paths


@pytest.fixture(scope="module")
def evo_trajectories(evo_files: dict[str, Path]) -> dict[str, Trajectory]:
    """The files of ``evo_files`` read back by our reader (once: the ground truth is 21k lines)."""
    return {key: read_tum(path) for key, path in evo_files.items()}


def _evo_pair(gt_path: Path, est_path: Path):
    from evo.core import sync
    from evo.tools import file_interface

    ref = file_interface.read_tum_trajectory_file(str(gt_path))
    est = file_interface.read_tum_trajectory_file(str(est_path))
    return sync.associate_trajectories(ref, est, max_diff=0.02)


def _assert_stats_match(ours: ErrorStats, theirs: dict, count: int) -> None:
    assert ours.count == count
    for key in ("rmse", "mean", "median", "max", "min", "std"):
        assert getattr(ours, key) == pytest.approx(theirs[key], rel=1e-6, abs=1e-12), key


def test_ate_matches_evo(evo_files, evo_trajectories):
    from evo.core import metrics

    gt_path, est_path = evo_files["gt"], evo_files["est"]
    ref, est = _evo_pair(gt_path, est_path)
    aligned = copy.deepcopy(est)
    aligned.align(ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, aligned))

    ours = absolute_trajectory_error(evo_trajectories["est"], evo_trajectories["gt"], max_dt=0.02)
    # the test is only meaningful if the estimate is really off and gaps in the ground truth
    # (fr2_desk has 135 gaps over 20 ms) and the early poses really drop estimates
    assert 0.02 < ours.stats.rmse < 0.5
    assert ours.stats.count < len(evo_trajectories["est"]) - 3 - 100
    _assert_stats_match(ours.stats, ape.get_all_statistics(), est.num_poses)
    np.testing.assert_allclose(ours.aligned_positions, aligned.positions_xyz, atol=1e-9)


def test_rpe_one_frame_matches_evo(evo_files, evo_trajectories):
    from evo.core import metrics

    gt_path, est_path = evo_files["gt"], evo_files["est"]
    ref, est = _evo_pair(gt_path, est_path)
    ours = relative_pose_error(evo_trajectories["est"], evo_trajectories["gt"], delta=1, unit="frames", max_dt=0.02)
    assert ours.rotation_deg.mean > 0.1  # the per-pose noise is 0.3 deg per axis
    for relation, stats in ((metrics.PoseRelation.translation_part, ours.translation),
                            (metrics.PoseRelation.rotation_angle_deg, ours.rotation_deg)):
        rpe = metrics.RPE(relation, delta=1, delta_unit=metrics.Unit.frames, all_pairs=False)
        rpe.process_data((ref, est))
        _assert_stats_match(stats, rpe.get_all_statistics(), est.num_poses - 1)


def _evo_ape_command() -> str:
    # The console script installed beside this interpreter, else whatever is on PATH.
    beside = Path(sys.executable).with_name("evo_ape")
    return str(beside) if beside.is_file() else (shutil.which("evo_ape") or "evo_ape")


@pytest.mark.parametrize("extra_args, max_dt", [([], 0.01), (["--t_max_diff", "0.02"], 0.02)],
                         ids=["evo_default_10ms", "our_20ms"])
def test_evo_ape_command_reads_our_tum_files(evo_files, evo_trajectories, extra_args, max_dt):
    # evo_ape's default --t_max_diff is 10 ms (ours is 20 ms): the plain command and one at
    # our threshold, each against our ATE at the same threshold.
    command = [_evo_ape_command(), "tum", str(evo_files["gt"]), str(evo_files["est"]), "-a", *extra_args]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr + done.stdout
    printed = dict(re.findall(r"^\s*(rmse|max|mean)\s+([-+0-9.eE]+)\s*$", done.stdout, re.MULTILINE))
    assert set(printed) == {"rmse", "max", "mean"}, f"unexpected evo_ape output:\n{done.stdout}"
    est, gt = evo_trajectories["est"], evo_trajectories["gt"]
    ours = absolute_trajectory_error(est, gt, max_dt=max_dt)
    for key, value in printed.items():  # evo prints 6 decimals
        assert float(value) == pytest.approx(getattr(ours.stats, key), rel=1e-4, abs=2e-6), key
    if max_dt == 0.01:  # the thresholds really select different poses here
        assert ours.stats.count < absolute_trajectory_error(est, gt, max_dt=0.02).stats.count


def test_association_differs_from_evo_only_by_being_one_to_one(evo_files, evo_trajectories):
    # Where a ground-truth gap makes two estimates nearest to the same ground-truth pose, evo
    # pairs both with it and we keep the closer one (as TUM's associate.py does). Dropping the
    # farther ones beforehand changes nothing for us: that is the whole difference.
    gt, raw, cleaned = evo_trajectories["gt"], evo_trajectories["raw"], evo_trajectories["est"]
    ref, est = _evo_pair(evo_files["gt"], evo_files["raw"])
    ours_raw = absolute_trajectory_error(raw, gt, max_dt=0.02)
    ours_cleaned = absolute_trajectory_error(cleaned, gt, max_dt=0.02)
    shared = len(raw) - len(cleaned)
    assert shared > 0  # the data really has such cases
    assert ours_raw.stats.count == est.num_poses - shared
    assert ours_raw.stats == ours_cleaned.stats

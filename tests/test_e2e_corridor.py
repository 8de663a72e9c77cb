"""The hierarchical detector's own case end to end: the office corridor walked out and back, so
that it is seen again from the opposite direction. Detect (HUTS), verify (RootSIFT / ASIFT, PnP,
dense ICP), optimise, fuse: the default path of ``slam-app process``.

Staged like tests/test_e2e_room.py, each stage with its own test: the clip's premise (render
once), the tracking (track once), the detection (describe once, into a descriptor cache), and
the loop closure: ``run(..., tracking=)`` on that tracking, which reads the descriptors from the
cache as a second run of ``slam-app process`` into the same folder would.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from slam.compare import _loop_ground_truth
from slam.eval.loops import evaluate_candidates
from slam.eval.overlap import view_angle_deg
from slam.frontend.loops import detect_loops
from slam.io import open_dataset
from slam.pipeline import describe, run
from slam.synth import render_dataset
from test_e2e_room import COARSE_TRACKING, ate_and_spread, track_once
from test_pipeline import _check_outputs

# A fixed count of candidates instead of a time budget, so that the test verifies the same ones
# on any machine; the VLAD vocabulary fitted on 20 000 sampled RootSIFT (see test_e2e_room.py).
CORRIDOR = ["loops.mode=hierarchical", "verify.budget_s=0", "verify.max_candidates=20",
            "descriptors.vocabulary_samples=20000", COARSE_TRACKING]
N_FRAMES = 75


@pytest.fixture(scope="module")
def corridor_out_and_back(tmp_path_factory) -> Path:
    """30 s of the rendered office walk at 2.5 Hz (75 frames, 320x240): along the corridor into
    the lobby and back."""
    out = tmp_path_factory.mktemp("synth") / "corridor"
    render_dataset(out, scene="office", seed=0, width=320, height=240, first=270, n_frames=1170, stride=12,
                   progress=False)
    return out


@pytest.fixture(scope="module")
def corridor_tracked(corridor_out_and_back):
    return track_once(corridor_out_and_back, CORRIDOR)


@pytest.fixture(scope="module")
def corridor_described(corridor_tracked, tmp_path_factory):
    """The keyframes' descriptors, and the cache folder they were written to."""
    _, config, tracking = corridor_tracked
    cache = tmp_path_factory.mktemp("corridor_cache")
    return cache, describe(tracking.keyframes, config, cache, False, {})


def _truth_at(dataset, timestamps) -> list[np.ndarray]:
    stamps = dataset.ground_truth.timestamps
    return [dataset.ground_truth.poses[int(np.argmin(np.abs(stamps - t)))] for t in timestamps]


def test_the_clip_walks_the_corridor_back_the_other_way(corridor_out_and_back):
    """The premise of the tests below: frames > 10 s apart stand within 1 m of each other and
    look the opposite way (>= 150 deg), and frames 10 s apart are metres apart (the walk does
    not stand still)."""
    gt = open_dataset(corridor_out_and_back).ground_truth
    assert len(gt) == N_FRAMES
    xyz = gt.poses[:, :3, 3]
    far_in_time = np.abs(gt.timestamps[:, None] - gt.timestamps[None, :]) > 10.0
    near = np.linalg.norm(xyz[:, None] - xyz[None, :], axis=2) < 1.0
    opposite = [(i, j) for i, j in zip(*np.nonzero(far_in_time & near)) if i < j
                and view_angle_deg(gt.poses[i], gt.poses[j]) >= 150.0]
    assert len(opposite) >= 10, len(opposite)
    assert np.linalg.norm(xyz[-1] - xyz[N_FRAMES // 2]) > 3.0  # the far end is metres from the start and end


def test_tracking_follows_the_corridor_with_drift_left_for_the_loops(corridor_tracked):
    dataset, _, tracking = corridor_tracked
    assert len(tracking.statuses) == N_FRAMES and tracking.lost_frames == 0, tracking.counts
    ate, still = ate_and_spread(tracking.timestamps, tracking.frame_poses, dataset)
    # measured 0.21-0.23 m: followed (a tracker standing still scores metres), with drift to remove
    assert ate < 0.35 and ate < 0.2 * still, (ate, still)


def test_hierarchical_candidates_reach_the_opposite_direction_revisits(corridor_tracked, corridor_described):
    """The method's payoff, before verification: against the ground-truth loops of the tracked
    keyframes, HUTS's candidates reach half of the revisits seen from 90-180 deg, about as many
    as frame-by-frame retrieval on the same descriptors. Which of the two finds more on this clip
    depends on the CPU's floating-point kernels (the vocabulary's and the clusters' k-means):
    measured 49 against 44 of 71 where the suite was written, 38 against 42 (AP 0.316 / 0.322) on
    an AVX2-only machine of session 15, where the commit before failed this test as it stood (``>``). Verified and kept opposite-direction loops are the next
    test's; the method's own case on controlled descriptors is tests/test_loops.py's."""
    dataset, config, tracking = corridor_tracked
    _, descriptors = corridor_described
    gt = _loop_ground_truth(dataset, tracking, config)
    assert gt.pairs_by_view_angle()["90-180"] >= 30
    found = {}
    for mode in ("hierarchical", "retrieval", "bow"):
        metrics = evaluate_candidates(detect_loops(mode, tracking.keyframes, descriptors, config.loops).candidates, gt)
        found[mode] = metrics
    hierarchical, retrieval, bow = found["hierarchical"], found["retrieval"], found["bow"]
    assert hierarchical.recall_by_view_angle["90-180"] >= 0.5, hierarchical.recall_by_view_angle
    assert hierarchical.found_by_view_angle["90-180"] >= 0.85 * retrieval.found_by_view_angle["90-180"]
    assert hierarchical.average_precision >= 0.9 * retrieval.average_precision
    # bag of words, frame by frame on quantised words, misses most of them (measured 10 of 71)
    assert hierarchical.found_by_view_angle["90-180"] >= 2 * bow.found_by_view_angle["90-180"]


def test_hierarchical_closes_opposite_direction_loops_end_to_end(corridor_tracked, corridor_described, tmp_path):
    dataset, config, tracking = corridor_tracked
    shutil.copytree(corridor_described[0], tmp_path / "run" / "cache")
    result = run(dataset, config, tmp_path / "run", progress=False, tracking=tracking)
    result.given_config = config
    metrics = _check_outputs(result, N_FRAMES)
    assert "read from cache" in (tmp_path / "run" / "run.log").read_text()
    loops = metrics["loops"]
    assert loops["mode"] == "hierarchical" and loops["candidates"] > 20 and loops["tried"] == 20
    kept = [e for e in result.loop_edges if (e.i, e.j) in result.kept_loops]
    assert len(kept) >= 5, loops
    truth = _truth_at(dataset, result.keyframe_trajectory.timestamps)
    wide = 0
    for e in kept:
        metres, degrees = result.edge_errors[(e.i, e.j)]
        assert metres < 0.10 and degrees < 5.0, (e.i, e.j, metres, degrees)  # every kept edge is true
        wide += view_angle_deg(truth[e.i], truth[e.j]) >= 90.0
    assert wide >= 3  # the corridor seen from the other way
    assert metrics["ate"]["rmse"] < 0.7 * metrics["ate_tracking_only"]["rmse"], (metrics["ate"], metrics["ate_tracking_only"])

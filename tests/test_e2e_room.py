"""Loop closure end to end on sensor-like data: the default loop closure (hierarchical, verified,
tested for consistency) on the rendered room walk seen by a Kinect-like sensor whose colour and
depth cameras are not registered, with false candidates injected.

The run is staged over the module's tests so that each says what broke: the walk is rendered
once (module fixture), tracked once (checked by the tracking test), and the loop-closure test
runs ``slam.pipeline.run`` on that tracking (``run(..., tracking=)``), which then describes,
detects, verifies, optimises, fuses and writes the run folder as ``slam-app process`` does.
Its own module (and the corridor its own) so that pytest-xdist (``--dist loadscope``) can run
the two walks on the two workers side by side.

Tracking runs at a 2 cm model voxel here (half the tracking time of the default 1 cm): more
drift for the loops to remove, and loop closure is what these tests are about. The walk is
rendered at 2.5 frames a second (every 12th frame of 30 Hz): 71 frames for once around the
room, nearly all keyframes.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from slam.config import load_config
from slam.eval.metrics import absolute_trajectory_error
from slam.eval.overlap import view_angle_deg
from slam.io import open_dataset
from slam.pipeline import prepare, run, track
from slam.synth import render_dataset
from slam.types import Trajectory
from test_pipeline import FAST, _check_outputs

COARSE_TRACKING = "tracking.voxel_size=0.02"
# The loops' sizes: at most 16 candidates verified (plus the injected ones) whatever the
# machine's speed, and the VLAD vocabulary fitted on 20 000 sampled RootSIFT instead of 50 000
# (the fit is the description's longest step; these assertions hold with either).
ROOM = ["loops.inject_false_fraction=0.5", "verify.max_candidates=16", "descriptors.vocabulary_samples=20000",
        COARSE_TRACKING]
N_FRAMES = 71


@pytest.fixture(scope="module")
def room_walk_unregistered(tmp_path_factory) -> Path:
    """The whole room walk (28 s: once around the room, back to the start) at 2.5 Hz, seen by
    a Kinect-like sensor whose colour and depth cameras are not registered (2.5 cm apart, depth
    15 ms late, a depth bias growing with range): the defects that make real loop edges less
    accurate than rendered ones."""
    out = tmp_path_factory.mktemp("synth_walk") / "room"
    render_dataset(out, scene="room", seed=0, width=320, height=240, stride=12, sensor="kinect-unregistered",
                   progress=False)
    return out


def track_once(folder: Path, overrides: list[str]):
    """(dataset, config, tracking): the folder tracked as ``run`` would with these overrides,
    for the module's tests to share (``run(..., tracking=)`` takes it up)."""
    config = load_config(None, [*FAST, *overrides])
    dataset = open_dataset(folder, config.dataset)
    prepare(config)
    return dataset, config, track(dataset, config, False, {})


@pytest.fixture(scope="module")
def room_tracked(room_walk_unregistered):
    return track_once(room_walk_unregistered, ROOM)


def ate_and_spread(timestamps, poses, dataset) -> tuple[float, float]:
    """ATE RMSE (m, aligned) of ``poses`` against the dataset's ground truth, and that of a
    tracker that never moved from the first pose (the baseline a broken tracker scores)."""
    gt = Trajectory(dataset.timestamps, dataset.frame_poses)
    ate = absolute_trajectory_error(Trajectory(timestamps, poses), gt).stats.rmse
    still = absolute_trajectory_error(Trajectory(timestamps, np.repeat(poses[:1], len(poses), axis=0)), gt)
    return ate, still.stats.rmse


def test_the_clip_goes_once_around_the_room_and_back_through_the_sensor(room_walk_unregistered):
    """The premise of the tests below: the walk ends where it started, looking the same way
    (so there are loops to close), and synth.json records the unregistered Kinect-like sensor:
    depth from a camera beside the colour one, sampled later, biased with range."""
    dataset = open_dataset(room_walk_unregistered)
    synth = json.loads((room_walk_unregistered / "synth.json").read_text())
    sensor = synth["sensor"]
    assert sensor["name"] == "kinect-unregistered" and not sensor["registered"], sensor
    assert sensor["depth_time_offset_s"] > 0 and sensor["depth_bias_per_m"] > 0 and any(sensor["depth_position_m"])
    gt = dataset.ground_truth
    assert len(gt) == N_FRAMES and gt.timestamps[-1] - gt.timestamps[0] > 25.0
    first, last = gt.poses[0], gt.poses[-1]
    assert np.linalg.norm(last[:3, 3] - first[:3, 3]) < 0.5 and view_angle_deg(first, last) < 30.0
    path = np.linalg.norm(np.diff(gt.poses[:, :3, 3], axis=0), axis=1).sum()
    assert path > 5.0, path  # around the room, not on the spot


def test_tracking_follows_the_unregistered_sensor_around_the_room(room_tracked):
    dataset, _, tracking = room_tracked
    assert len(tracking.statuses) == len(dataset) == N_FRAMES
    assert tracking.lost_frames == 0, tracking.counts
    ate, still = ate_and_spread(tracking.timestamps, tracking.frame_poses, dataset)
    # measured 0.055 m; a tracker that stands still scores ~0.7 m on this walk
    assert ate < 0.08 and ate < 0.15 * still, (ate, still)
    assert len(tracking.keyframes) >= 0.8 * N_FRAMES  # 2.5 Hz: nearly every frame is a keyframe


def test_default_loop_closure_on_unregistered_sensor_data(room_tracked, tmp_path):
    """Issue 9 end to end, with the default loop closure plus issue 5's false-loop experiment:
    random keyframe pairs > 10 s apart are added to the candidates. Loops are kept, none of
    them wrong or injected, and the trajectory is no worse than tracking alone."""
    dataset, config, tracking = room_tracked
    result = run(dataset, config, tmp_path / "run", progress=False, tracking=tracking)
    result.given_config = config
    metrics = _check_outputs(result, N_FRAMES)
    assert metrics["time_s"]["tracking"] == pytest.approx(tracking.seconds, abs=1e-3)  # reused, not redone
    loops = metrics["loops"]
    assert loops["mode"] == "hierarchical" and loops["injected"] >= 4
    assert loops["accepted"] >= 3, loops
    assert loops["accepted_false"] == 0 and not loops["tracking_only"]
    rows = list(csv.DictReader(io.StringIO((tmp_path / "run" / "loops.csv").read_text())))
    injected = [r for r in rows if "injected" in r["reason"]]
    assert len(injected) == loops["injected"]
    # A random pair > 10 s apart can be a real revisit of the room: it may be kept only if it is
    # as close to the truth as every other kept edge (checked below with them).
    accepted = [r for r in rows if r["fate"] == "accepted"]
    assert sum(r in accepted for r in injected) < len(injected)
    assert len(accepted) == loops["accepted"]
    for r in accepted:  # every kept edge is close to the truth and trusted no further than measured
        assert float(r["gt_error_m"]) < 0.05 and float(r["gt_error_deg"]) < 2.0, r
        assert float(r["sigma_m"]) >= 0.005 and float(r["sigma_deg"]) >= 0.25
    graph = o3d.io.read_pose_graph(str(tmp_path / "run" / "pose_graph.json"))
    assert sum(e.uncertain for e in graph.edges) == loops["accepted"]
    ate, tracking_only = metrics["ate"]["rmse"], metrics["ate_tracking_only"]["rmse"]
    assert ate <= tracking_only, (ate, tracking_only)
    assert tracking_only == pytest.approx(ate_and_spread(tracking.timestamps, tracking.frame_poses, dataset)[0])

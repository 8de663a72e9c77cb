"""Loop closure end to end in the SLAM (describe, detect, verify, accept, optimise, fuse) on
rendered walks with real revisits. Its own module so that pytest-xdist (``--dist loadscope``)
runs these two longest tests beside test_pipeline.py, not after it.

Tracking runs at a 2 cm model voxel here (half the tracking time of the default 1 cm): more
drift for the loops to remove, and loop closure is what these tests are about. The walks are
rendered at 2.5-3.3 frames a second (every 9th or 12th frame of 30 Hz): a 30 s walk is 75-93
frames, nearly all keyframes. The tracker still follows them (tracking-only ATE measured at
0.05 m on the room and 0.23 m on the corridor, against 0.06 and 0.21 m at 5 Hz; the tests
assert that loop closure lowers it), and the tests take 24-28 s instead of 38-51 s.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from slam.eval.overlap import view_angle_deg
from slam.io import open_dataset
from slam.synth import render_dataset
from test_pipeline import _check_outputs, _run

COARSE_TRACKING = "tracking.voxel_size=0.02"


@pytest.fixture(scope="module")
def room_walk_unregistered(tmp_path_factory) -> Path:
    """The whole room walk (28 s: once around the room, back to the start) at 3.3 Hz, seen by a
    Kinect-like sensor whose colour and depth cameras are not registered (2.5 cm apart, depth
    15 ms late, a depth bias growing with range): the defects that make real loop edges less
    accurate than rendered ones."""
    out = tmp_path_factory.mktemp("synth_walk") / "room"
    render_dataset(out, scene="room", seed=0, width=320, height=240, stride=9, sensor="kinect-unregistered",
                   progress=False)
    return out


def test_default_loop_closure_on_unregistered_sensor_data(room_walk_unregistered, tmp_path):
    """Issue 9 end to end, with the default loop closure (hierarchical, verified, tested for
    consistency) plus issue 5's false-loop experiment: random keyframe pairs > 10 s apart are
    added to the candidates. Loops are kept, none of them wrong or injected, and the trajectory
    is no worse than tracking alone."""
    result = _run(room_walk_unregistered, tmp_path / "run", "loops.inject_false_fraction=0.5",
                  "verify.max_candidates=16", COARSE_TRACKING)
    loops = result.metrics["loops"]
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
    ate, tracking_only = result.metrics["ate"]["rmse"], result.metrics["ate_tracking_only"]["rmse"]
    assert ate <= tracking_only, (ate, tracking_only)


@pytest.fixture(scope="module")
def corridor_out_and_back(tmp_path_factory) -> Path:
    """30 s of the rendered office walk at 2.5 Hz (75 frames, 320x240): along the corridor into
    the lobby and back, so the corridor is seen again from the opposite direction (~170 deg)."""
    out = tmp_path_factory.mktemp("synth") / "corridor"
    render_dataset(out, scene="office", seed=0, width=320, height=240, first=270, n_frames=1170, stride=12,
                   progress=False)
    return out


def test_hierarchical_closes_opposite_direction_loops_end_to_end(corridor_out_and_back, tmp_path):
    # Detect (HUTS), verify (RootSIFT / ASIFT, PnP, dense ICP), optimise, fuse: the default path
    # of `slam-app process`, with a fixed count of candidates instead of a time budget so that
    # the test verifies the same ones on any machine.
    result = _run(corridor_out_and_back, tmp_path / "run", "loops.mode=hierarchical", "verify.budget_s=0",
                  "verify.max_candidates=30", COARSE_TRACKING)
    metrics = _check_outputs(result, 75)
    loops = metrics["loops"]
    assert loops["mode"] == "hierarchical" and loops["candidates"] > 30 and loops["tried"] == 30
    kept = [e for e in result.loop_edges if (e.i, e.j) in result.kept_loops]
    assert len(kept) >= 5, loops
    ds = open_dataset(corridor_out_and_back)
    stamps = ds.ground_truth.timestamps
    truth = {}
    for k, t in enumerate(result.keyframe_trajectory.timestamps):
        truth[k] = ds.ground_truth.poses[int(np.argmin(np.abs(stamps - t)))]
    wide = 0
    for e in kept:
        metres, degrees = result.edge_errors[(e.i, e.j)]
        assert metres < 0.10 and degrees < 5.0, (e.i, e.j, metres, degrees)  # every kept edge is true
        wide += view_angle_deg(truth[e.i], truth[e.j]) >= 90.0
    assert wide >= 3  # the corridor seen from the other way
    assert metrics["ate"]["rmse"] < 0.7 * metrics["ate_tracking_only"]["rmse"], (metrics["ate"], metrics["ate_tracking_only"])

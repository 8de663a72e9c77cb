"""`slam-app loops` end to end on real data: every mode on the same keyframes, judged."""

from __future__ import annotations

import json

from click.testing import CliRunner

from slam.cli import cli

REQUIRED = {"average_precision", "max_recall_at_100_precision", "recall_by_view_angle", "candidates", "time_s"}


def test_loops_command_on_fr1_rpy_with_ground_truth_poses(data_dir, tmp_path):
    out = tmp_path / "loops"
    result = CliRunner().invoke(cli, ["loops", str(data_dir / "tum_fr1_rpy"), "-o", str(out), "--poses", "gt",
                                      "--stride", "2", "--modes", "hierarchical,retrieval,bow,none",
                                      "--no-progress"], obj={})
    assert result.exit_code == 0, result.output
    report = json.loads((out / "loop_eval.json").read_text())
    assert set(report) >= {"hierarchical", "retrieval", "bow", "none", "_run"}
    for mode in ("hierarchical", "retrieval", "bow", "none"):
        assert REQUIRED <= set(report[mode]), mode
        assert set(report[mode]["recall_by_view_angle"]) == {"0-30", "30-60", "60-90", "90-180"}
    assert report["none"]["candidates"] == 0
    # fr1_rpy revisits its views (SOURCE.md: frames 153..328): the ground truth has loops, and
    # every mode's candidates were judged against the same ground truth.
    assert report["_run"]["ground_truth"]["gt_pairs"] > 50
    assert len({report[m]["gt_pairs"] for m in ("hierarchical", "retrieval", "bow")}) == 1
    topology = json.loads((out / "hierarchical" / "topology.json").read_text())
    assert topology["k"] >= 1 and topology["sequences"]
    for name in ("loops.md", "pr_curves.png", "view_angles.png", "loops_trajectory.png",
                 "hierarchical/topology.png", "hierarchical/candidates.csv", "config.yaml"):
        assert (out / name).is_file(), name
    assert "| hierarchical |" in (out / "loops.md").read_text()


def test_loops_command_needs_ground_truth(tmp_path, tiny_dataset):
    folder, _ = tiny_dataset("tum")
    (folder / "groundtruth.txt").unlink()
    result = CliRunner().invoke(cli, ["loops", str(folder), "-o", str(tmp_path / "out")], obj={})
    assert result.exit_code == 1
    assert "ground truth" in result.output

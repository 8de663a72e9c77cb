"""Every command's success path through the command line, at the smallest sizes that still mean
something, and the options every dataset command shares (--format, --first, --max-depth,
--config, --set, --max-frames), -v and Ctrl-C's exit code.

One rendered room clip (160x120, every 2nd of 48 frames, made by `slam-app synth` itself) serves them all.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from conftest import png_size
from slam import pipeline
from slam.cli import cli
from slam.io.trajectory import read_tum

SMALL = ["tracking.scale=1.0", "tracking.keyframe_scale=1.0", "tracking.keyframe_max_gap=5",
         "mapping.voxel_size=0.02"]


def run(*args: str):
    return CliRunner().invoke(cli, list(args), obj={})


def _sets(items: list[str]) -> list[str]:
    return [a for item in items for a in ("--set", item)]


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "room"
    result = run("synth", str(out), "--scene", "room", "--frames", "48", "--stride", "2", "--width", "160",
                 "--height", "120")
    assert result.exit_code == 0, result.output
    return out


def test_synth_writes_a_tum_folder_that_info_describes_as_text(clip):
    assert len(list((clip / "rgb").iterdir())) == len(list((clip / "depth").iterdir())) == 24
    truth = read_tum(clip / "groundtruth.txt")
    assert len(truth) == 24
    assert np.diff(truth.timestamps) == pytest.approx(np.full(23, 2 / 30), abs=1e-4)   # every 2nd frame at 30 Hz
    result = run("info", str(clip))
    assert result.exit_code == 0, result.output
    lines = dict(line.split(None, 1) for line in result.output.splitlines() if line and not line.startswith(" "))
    assert lines["layout"] == "tum"
    assert lines["frames"].startswith("24 (of 24 listed)")
    assert lines["resolution"] == "160x120"
    assert lines["ground"] == f"truth 24 of 24 frames ({clip / 'groundtruth.txt'})"


@pytest.fixture(scope="module")
def processed(clip, tmp_path_factory):
    """process with every shared dataset option and a config file."""
    folder = tmp_path_factory.mktemp("cli-process")
    config = folder / "my.yaml"
    assert run("config", *_sets(SMALL), "-o", str(config)).exit_code == 0
    out = folder / "run"
    result = run("process", str(clip), "-o", str(out), "--format", "tum", "--first", "2", "--max-frames", "16",
                 "--max-depth", "4.5", "--config", str(config), "--set", "pose_graph.preference_loop_closure=0.5",
                 "--loops", "none", "--no-progress")
    return out, result


def test_process_success_path_with_the_shared_options(processed, clip):
    out, result = processed
    assert result.exit_code == 0, result.output
    assert f"run folder   {out}" in result.output
    saved = yaml.safe_load((out / "config.yaml").read_text())
    assert saved["dataset"]["format"] == "tum" and saved["dataset"]["first"] == 2
    assert saved["dataset"]["last"] == 17 and saved["dataset"]["max_depth"] == 4.5       # 2 + 16 - 1
    assert saved["tracking"]["scale"] == 1.0                                             # from --config
    assert saved["pose_graph"]["preference_loop_closure"] == 0.5                        # from --set
    assert saved["loops"]["mode"] == "none"                                              # from --loops
    trajectory = read_tum(out / "trajectory.tum")
    truth = read_tum(clip / "groundtruth.txt")
    assert len(trajectory) == 16
    assert trajectory.timestamps[0] == pytest.approx(truth.timestamps[2], abs=1e-6)    # --first 2
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["dataset"]["frames"] == 16 and metrics["dataset"]["layout"] == "tum"
    assert sum(metrics["tracking"]["statuses"].values()) == 16
    assert 100 < metrics["peak_rss_mb"] < 16000
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True, text=True)
    assert metrics["versions"]["git"] == head.stdout.strip() and len(metrics["versions"]["git"]) == 40


def test_evaluate_with_an_explicit_ground_truth_writes_plots(processed, clip):
    out, _ = processed
    result = run("evaluate", str(out), "--gt", str(clip / "groundtruth.txt"))
    assert result.exit_code == 0, result.output
    assert f"ground truth {clip / 'groundtruth.txt'}" in result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert 0 < metrics["ate"]["rmse"] < 0.05
    for name in ("trajectory_top.png", "trajectory_side.png"):
        width, height = png_size(out / name)
        assert width >= 300 and height >= 200
    bad = run("evaluate", str(out), "--gt", str(clip / "missing.txt"))
    assert bad.exit_code == 1 and "missing.txt" in bad.output


def test_compare_with_two_modes_and_no_mesh(clip, tmp_path):
    out = tmp_path / "cmp"
    result = run("compare", str(clip), "-o", str(out), "--modes", "none,retrieval", "--no-mesh", "--max-frames", "20",
                 *_sets([*SMALL, "loops.retrieval.temporal_window_s=0.2"]), "--no-progress")
    assert result.exit_code == 0, result.output
    assert "| retrieval |" in result.output and f"report:    {out / 'report.html'}" in result.output
    assert json.loads((out / "comparison.json").read_text()).keys() == {"none", "retrieval"}
    for mode in ("none", "retrieval"):
        assert (out / mode / "trajectory.tum").is_file()
        assert not (out / mode / "mesh.ply").exists()                                  # --no-mesh


def test_loops_on_tracked_poses(clip, tmp_path):
    out = tmp_path / "loops"
    result = run("loops", str(clip), "-o", str(out), "--poses", "tracked", "--modes", "retrieval",
                 *_sets([*SMALL, "loops.retrieval.temporal_window_s=0.2"]), "--no-progress")
    assert result.exit_code == 0, result.output
    assert "| retrieval |" in result.output
    saved = json.loads((out / "loop_eval.json").read_text())
    assert saved["_run"]["poses"] == "tracked"                    # not the ground-truth keyframes
    assert saved["_run"]["keyframes"] >= 3 and "retrieval" in saved
    assert saved["_run"]["ground_truth"]["keyframes_with_gt"] == saved["_run"]["keyframes"]
    assert "| retrieval |" in (out / "loops.md").read_text()


def test_experiment_options_reach_the_config_and_the_table(clip, tmp_path):
    out = tmp_path / "exp"
    result = run("experiment", "noisy-odometry", str(clip), "-o", str(out), "--modes", "retrieval",
                 "--translation-sigma", "0.01", "--rotation-sigma", "0.5", "--translation-mean", "0.001",
                 "--seeds", "2", "--no-real-odometry", *_sets(SMALL), "--no-progress")
    assert result.exit_code == 0, result.output
    noise = yaml.safe_load((out / "config.yaml").read_text())["experiment"]["noisy_odometry"]
    assert (noise["translation_sigma"], noise["rotation_sigma_deg"], noise["translation_mean"], noise["seeds"]) == \
        (0.01, 0.5, 0.001, 2)
    tables = json.loads((out / "noisy_odometry.json").read_text())
    assert set(tables) == {"noisy_odometry"}                                             # --no-real-odometry
    assert tables["noisy_odometry"]["retrieval"]["runs"] == 2
    assert "N(0.001, 0.01) m" in result.output


def test_ctrl_c_exits_130_and_says_what_is_kept(clip, tmp_path, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "run", interrupted)
    result = run("process", str(clip), "-o", str(tmp_path / "r"), "--no-progress")
    assert result.exit_code == 130
    assert "interrupted: outputs finished so far are kept" in result.output


def test_verbose_shows_debug_logging_and_the_traceback_of_a_known_error(tmp_path):
    # In a fresh process: pytest's own log handlers would make logging.basicConfig a no-op here.
    def cli_process(*args):
        return subprocess.run([sys.executable, "-m", "slam.cli", *args], capture_output=True, text=True, timeout=120)

    quiet = cli_process("info", str(tmp_path / "nowhere"))
    loud = cli_process("-v", "info", str(tmp_path / "nowhere"))
    assert quiet.returncode == loud.returncode == 1
    assert quiet.stderr.strip().splitlines() == [loud.stderr.strip().splitlines()[-1]]   # the same one-line error
    assert "no such folder" in quiet.stderr and "Traceback" not in quiet.stderr
    assert "Traceback (most recent call last)" in loud.stderr and "ERROR slam: failed" in loud.stderr

"""`evaluate_run` on a fake run folder: merged metrics, two real PNGs, and clean errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import png_size
from slam.errors import SlamError
from slam.eval.evaluate import evaluate_run, format_evaluation, plot_trajectory
from slam.eval.metrics import absolute_trajectory_error
from slam.io.trajectory import read_tum, write_tum
from slam.types import Trajectory

EARLIER_METRICS = {"tracking": {"keyframes": 42}, "time_s": {"tracking": 12.5}}


@pytest.fixture(scope="module")
def fr2_desk(data_dir: Path) -> Path:
    """The TUM folder of fr2_desk (ground truth only): a run's metrics.json names it."""
    return data_dir / "tum_fr2_desk_gt_only"


@pytest.fixture(scope="module")
def fr2_gt(fr2_desk: Path) -> Trajectory:
    return read_tum(fr2_desk / "groundtruth.txt")


@pytest.fixture(scope="module")
def desk_part(fr2_gt: Trajectory, tmp_path_factory) -> Path:
    """A TUM folder holding 40 s of fr2_desk's ground truth (poses 4000..11999, around the
    estimates' poses 6000..8990): a quarter of the reading time of the whole file."""
    folder = tmp_path_factory.mktemp("fr2_desk_part")
    write_tum(Trajectory(fr2_gt.timestamps[4000:12000], fr2_gt.poses[4000:12000]), folder / "groundtruth.txt")
    return folder


def _estimate(gt: Trajectory, first: int = 6000, count: int = 300, seed: int = 5) -> Trajectory:
    """Every 10th ground-truth pose from ``first`` (about 30 Hz, ~10 s), with 1 cm of noise per
    axis, 0.2 deg of rotation noise, and in another world frame."""
    rng = np.random.default_rng(seed)
    picks = first + 10 * np.arange(count)
    noise = np.tile(np.eye(4), (count, 1, 1))
    noise[:, :3, :3] = Rotation.from_rotvec(rng.normal(scale=np.radians(0.2), size=(count, 3))).as_matrix()
    world = np.eye(4)
    world[:3, :3] = Rotation.from_rotvec([0.1, 0.2, 1.0]).as_matrix()
    world[:3, 3] = [1.0, 2.0, -0.5]
    poses = world @ gt.poses[picks] @ noise
    poses[:, :3, 3] += rng.normal(scale=0.01, size=(count, 3))
    return Trajectory(gt.timestamps[picks], poses)


def _make_run(run_dir: Path, estimate: Trajectory | None, dataset: Path | None) -> Path:
    run_dir.mkdir(parents=True, exist_ok=True)
    if estimate is not None:
        write_tum(estimate, run_dir / "trajectory.tum")
    if dataset is not None:
        metrics = {"dataset": {"path": str(dataset), "layout": "tum", "frames": 300}, **EARLIER_METRICS}
        (run_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return run_dir


def test_evaluate_run_merges_metrics_and_draws_two_plots(tmp_path, fr2_desk, fr2_gt):
    estimate = _estimate(fr2_gt)
    run_dir = _make_run(tmp_path / "run", estimate, fr2_desk)

    result = evaluate_run(run_dir)  # the ground truth is found through metrics.json

    assert result.ground_truth == fr2_desk / "groundtruth.txt"
    saved = json.loads((run_dir / "metrics.json").read_text())
    for key, value in EARLIER_METRICS.items():  # what the run wrote is kept
        assert saved[key] == value
    evaluation = saved["evaluation"]
    assert evaluation == json.loads(json.dumps(result.metrics))
    assert evaluation["ground_truth"] == str(fr2_desk / "groundtruth.txt")
    assert evaluation["max_dt"] == 0.02
    # the numbers are those of the metrics module on the same files ...
    expected = absolute_trajectory_error(read_tum(run_dir / "trajectory.tum"), fr2_gt).stats.to_dict()
    assert evaluation["ate"] == pytest.approx(expected, rel=1e-12)
    # ... and plausible for 1 cm per axis of noise (sqrt(3) cm expected) on all 300 poses
    assert evaluation["ate"]["count"] == 300
    assert 0.012 < evaluation["ate"]["rmse"] < 0.025
    r1 = evaluation["rpe_1_frame"]
    assert r1["translation_m"]["count"] == 299
    assert 0.015 < r1["translation_m"]["rmse"] < 0.035  # two poses' noise: sqrt(6) cm
    assert 0.1 < r1["rotation_deg"]["rmse"] < 1.0
    rm = evaluation["rpe_1_m"]
    assert 0 < rm["translation_m"]["count"] < 299
    assert rm["translation_m"]["rmse"] < 0.05  # RPE ignores the world frame offset

    assert [p.name for p in result.plots] == ["trajectory_top.png", "trajectory_side.png"]
    assert evaluation["plots"] == ["trajectory_top.png", "trajectory_side.png"]
    for path in result.plots:
        assert path.parent == run_dir and path.is_file()
        width, height = png_size(path)
        assert 300 <= width <= 3000 and 300 <= height <= 3000
    # nothing half-written is left behind
    assert sorted(p.name for p in run_dir.iterdir()) == [
        "metrics.json", "trajectory.tum", "trajectory_side.png", "trajectory_top.png"]


def test_plots_decode_and_show_something(tmp_path, fr2_gt):
    import matplotlib.image

    ate = absolute_trajectory_error(_estimate(fr2_gt, count=120), fr2_gt)
    paths = plot_trajectory(ate, tmp_path)
    images = [matplotlib.image.imread(p) for p in paths]
    for image in images:
        assert image.ndim == 3 and image.shape[2] in (3, 4)
        assert image.shape[0] >= 300 and image.shape[1] >= 300
        assert np.std(image[..., :3]) > 0.05  # not a blank canvas
    assert not np.array_equal(images[0], images[1])  # top and side views differ


def test_explicit_ground_truth_needs_no_metrics_file(tmp_path, desk_part, fr2_gt):
    run_dir = _make_run(tmp_path / "run", _estimate(fr2_gt, count=60), dataset=None)
    result = evaluate_run(run_dir, desk_part / "groundtruth.txt")
    saved = json.loads((run_dir / "metrics.json").read_text())
    assert list(saved) == ["evaluation"]
    assert saved["evaluation"]["ate"]["count"] == 60
    assert result.metrics["ate"]["rmse"] == saved["evaluation"]["ate"]["rmse"]


def test_evaluating_twice_replaces_the_evaluation(tmp_path, desk_part, fr2_gt):
    run_dir = _make_run(tmp_path / "run", _estimate(fr2_gt, count=60), desk_part)
    evaluate_run(run_dir)
    write_tum(_estimate(fr2_gt, count=60, seed=6), run_dir / "trajectory.tum")
    second = evaluate_run(run_dir)
    saved = json.loads((run_dir / "metrics.json").read_text())
    assert saved["evaluation"]["ate"] == pytest.approx(second.metrics["ate"], rel=1e-12)
    assert saved["tracking"] == EARLIER_METRICS["tracking"]


def test_format_evaluation_is_a_table_of_the_metrics(tmp_path, desk_part, fr2_gt):
    run_dir = _make_run(tmp_path / "run", _estimate(fr2_gt, count=100), desk_part)
    metrics = evaluate_run(run_dir).metrics
    text = format_evaluation(metrics)
    lines = text.splitlines()
    assert len(lines) == 6
    assert lines[0].split() == ["metric", "rmse", "mean", "median", "max", "n"]
    ate_row = next(line for line in lines if line.startswith("ATE"))
    assert f"{metrics['ate']['rmse']:.4f}" in ate_row and ate_row.split()[-1] == "100"
    assert any(line.startswith("RPE 1 m (deg)") for line in lines)


# -- errors: a SlamError with a message that says what to do -----------------------------------
def _assert_untouched(run_dir: Path, before: dict[str, bytes]) -> None:
    after = {p.name: p.read_bytes() for p in run_dir.iterdir()}
    assert after == before, "a failed evaluation must not change the run folder"


def _snapshot(run_dir: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in run_dir.iterdir()}


def test_missing_trajectory_is_a_slam_error(tmp_path, fr2_desk):
    run_dir = _make_run(tmp_path / "not_a_run", estimate=None, dataset=fr2_desk)
    before = _snapshot(run_dir)
    with pytest.raises(SlamError, match=r"no trajectory\.tum.*run folder"):
        evaluate_run(run_dir)
    _assert_untouched(run_dir, before)


def test_run_folder_that_does_not_exist_is_a_slam_error(tmp_path):
    with pytest.raises(SlamError, match="trajectory.tum"):
        evaluate_run(tmp_path / "nowhere")


def test_unknown_ground_truth_asks_for_gt(tmp_path, fr2_gt):
    # no metrics.json, and a metrics.json whose dataset folder has no groundtruth.txt
    bare = _make_run(tmp_path / "bare", _estimate(fr2_gt, count=30), dataset=None)
    with pytest.raises(SlamError, match="--gt"):
        evaluate_run(bare)
    no_gt = _make_run(tmp_path / "no_gt", _estimate(fr2_gt, count=30), dataset=tmp_path / "empty_dataset")
    before = _snapshot(no_gt)
    with pytest.raises(SlamError, match="no ground truth found.*--gt"):
        evaluate_run(no_gt)
    _assert_untouched(no_gt, before)


def test_missing_ground_truth_file_is_a_slam_error(tmp_path, fr2_gt):
    run_dir = _make_run(tmp_path / "run", _estimate(fr2_gt, count=30), dataset=None)
    missing = tmp_path / "elsewhere" / "groundtruth.txt"
    with pytest.raises(SlamError, match=r"groundtruth\.txt: file not found"):
        evaluate_run(run_dir, missing)


def test_malformed_ground_truth_names_the_line(tmp_path, fr2_gt):
    run_dir = _make_run(tmp_path / "run", _estimate(fr2_gt, count=30), dataset=None)
    bad = tmp_path / "bad_gt.txt"
    bad.write_text("# timestamp tx ty tz qx qy qz qw\n1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n")
    with pytest.raises(SlamError, match=r"bad_gt\.txt:3: expected 8 numbers"):
        evaluate_run(run_dir, bad)


def test_ground_truth_of_another_time_is_a_slam_error(tmp_path, desk_part, fr2_gt):
    # The ground truth of another sequence (or a clock offset): no frame has a pose within 20 ms.
    run_dir = _make_run(tmp_path / "run", _estimate(fr2_gt, count=50), desk_part)
    shifted = tmp_path / "other_groundtruth.txt"
    span = slice(5000, 10000)  # around the estimate's poses 6000..6490, 1000 s later
    write_tum(Trajectory(fr2_gt.timestamps[span] + 1000.0, fr2_gt.poses[span]), shifted)
    before = _snapshot(run_dir)
    with pytest.raises(SlamError) as caught:
        evaluate_run(run_dir, shifted)
    message = str(caught.value)
    assert "other_groundtruth.txt" in message
    assert "0 estimated poses" in message and "0.02 s" in message
    assert "ground truth of this sequence" in message
    _assert_untouched(run_dir, before)

"""`slam-app batch`: Ray tasks over many datasets, error rows, reruns, the fallback without Ray.

Two tiny rendered clips (the room and the office, 160x120, 12 frames) and one folder that is no
dataset; the point is the wiring around :func:`slam.compare.compare_modes`, which tests/test_compare.py checks.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from slam import batch
from slam.batch import BatchTask, dataset_paths, make_tasks, run_batch, summarise
from slam.cli import cli
from slam.config import load_config
from slam.errors import SlamError
from slam.experiment import noisy_odometry_experiment
from slam.io import open_dataset
from slam.synth import render_dataset

SMALL = ["tracking.scale=1.0", "tracking.keyframe_scale=1.0", "tracking.keyframe_max_gap=5"]
MODES = ["none", "hierarchical"]
CLIPS = [("room", 0), ("office", 0)]


@pytest.fixture(scope="module")
def folders(tmp_path_factory) -> list[Path]:
    root = tmp_path_factory.mktemp("batch-data")
    paths = []
    for scene, seed in CLIPS:
        path = root / f"{scene}{seed}"
        render_dataset(path, scene=scene, seed=seed, width=160, height=120, n_frames=12, progress=False)
        paths.append(path)
    broken = root / "broken"
    broken.mkdir()
    (broken / "notes.txt").write_text("not a dataset\n")
    return [*paths, broken]


@pytest.fixture(scope="module")
def ray_batch(folders, tmp_path_factory):
    try:
        import ray  # noqa: F401
    except ImportError:
        pytest.fail("Ray is missing: install.sh installs it (pip install -e '.[test,cluster]')", pytrace=False)
    out = tmp_path_factory.mktemp("batch") / "out"
    result = run_batch(folders, out, load_config(None, SMALL), MODES, mesh=False, cpus=2, progress=False)
    return result


def _figures(summary: dict) -> dict:
    return {name: {mode: row["ate_rmse"] for mode, row in entry["modes"].items()}
            for name, entry in summary["datasets"].items()}


# First in the module: it renders the clips (the folders fixture), so that the Ray batch's own
# setup below is Ray's start and the tasks alone.
def test_dataset_list_names_and_task_keys(folders, tmp_path):
    listing = tmp_path / "l.txt"
    (tmp_path / "a" / "room0").mkdir(parents=True)
    listing.write_text(f"a/room0   # relative to the list\n\n{folders[0]}\n{folders[0]}\n")
    paths = dataset_paths([], listing)
    assert paths == [tmp_path / "a" / "room0", folders[0]]          # repeats dropped, order kept
    tasks = make_tasks(paths, tmp_path / "out", load_config(None), ["none"], experiment="noisy-odometry", seeds=2)
    assert [t.key for t in tasks] == ["room0", "room0/seed-0", "room0/seed-1", "room0-2", "room0-2/seed-0",
                                      "room0-2/seed-1"]
    assert tasks[2].config.experiment.noisy_odometry.first_seed == 1
    assert tasks[2].config.experiment.noisy_odometry.seeds == 1
    assert len({t.fingerprint() for t in tasks}) == len(tasks)
    with pytest.raises(SlamError, match="no dataset given"):
        dataset_paths([], None)
    with pytest.raises(SlamError, match="cannot read the dataset list"):
        dataset_paths([], tmp_path / "missing.txt")
    with pytest.raises(SlamError, match="--seeds needs --experiment"):
        make_tasks(paths, tmp_path, load_config(None), ["none"], seeds=3)
    with pytest.raises(SlamError, match="inside the dataset folder"):
        make_tasks(paths, folders[0] / "runs", load_config(None), ["none"])


def test_local_ray_runs_every_dataset_and_the_broken_one_becomes_an_error_row(ray_batch, folders):
    data = json.loads((ray_batch.out_dir / "batch.json").read_text())
    assert data["backend"] == "ray"
    assert list(data["datasets"]) == ["room0", "office0", "broken"]
    for name in ("room0", "office0"):
        entry = data["datasets"][name]
        assert entry["status"] == "done" and entry["error"] is None, entry
        assert set(entry["modes"]) == set(MODES)
        for row in entry["modes"].values():
            assert set(batch.FIGURES) <= set(row)
            assert 0 < row["ate_rmse"] < 0.05
        # the figures are the dataset's own comparison.json, and its report exists
        own = json.loads((ray_batch.out_dir / name / "comparison.json").read_text())
        assert entry["modes"]["none"]["ate_rmse"] == own["none"]["ate_rmse"]
        assert (ray_batch.out_dir / entry["report"]).is_file()
    broken = data["datasets"]["broken"]
    assert broken["status"] == "error" and "no known dataset layout" in broken["error"]
    assert broken["modes"] == {}
    # none's ratio to itself is 1 over the two datasets with figures
    assert data["mean_ate_ratio_to_none"]["none"] == {"mean": pytest.approx(1.0), "datasets": 2}
    ratios = [e["modes"]["hierarchical"]["ate_rmse"] / e["modes"]["none"]["ate_rmse"]
              for e in data["datasets"].values() if e["modes"]]
    assert data["mean_ate_ratio_to_none"]["hierarchical"]["mean"] == pytest.approx(np.mean(ratios))


def test_batch_table_and_report_link_every_dataset(ray_batch):
    table = (ray_batch.out_dir / "batch.md").read_text()
    for name in ("room0", "office0", "broken"):
        assert f"| {name} |" in table
    assert "mean ATE / none's" in table
    page = (ray_batch.out_dir / "report.html").read_text()
    for name in ("room0", "office0"):
        assert f'<a href="{name}/report.html">{name}</a>' in page
    assert page.count("<tr>") == 1 + 3 + 1   # header, three datasets, the mean row


def test_rerun_skips_the_finished_datasets_and_redoes_the_failed_one(ray_batch, folders):
    out = ray_batch.out_dir
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("*/comparison.json")}
    stamps.update({p: p.stat().st_mtime_ns for p in out.glob("*/task.json")})
    assert len(stamps) == 4
    again = run_batch(folders, out, load_config(None, SMALL), MODES, mesh=False, serial=True, progress=False)
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps    # untouched
    entries = again.summary["datasets"]
    assert [entries[n]["reused"] for n in ("room0", "office0")] == [True, True]
    assert entries["broken"]["status"] == "error" and not entries["broken"]["reused"]
    assert _figures(again.summary) == _figures(ray_batch.summary)
    # a changed config is other work: that dataset is redone
    changed = run_batch(folders[:1], out, load_config(None, [*SMALL, "pose_graph.preference_loop_closure=0.5"]), ["none"],
                        mesh=False, serial=True, progress=False)
    assert not changed.summary["datasets"]["room0"]["reused"]
    assert (out / "room0" / "comparison.json").stat().st_mtime_ns != stamps[out / "room0" / "comparison.json"]


def test_without_ray_the_cli_runs_the_same_tasks_in_process_with_the_same_figures(ray_batch, folders, tmp_path,
                                                                                    monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)   # `import ray` raises ImportError
    listing = tmp_path / "datasets.txt"
    listing.write_text("# the two clips and the broken folder\n" + "\n".join(str(p) for p in folders) + "\n")
    out = tmp_path / "out"
    args = ["batch", "--list", str(listing), "-o", str(out), "--modes", ",".join(MODES), "--no-mesh",
            "--no-progress", *[a for s in SMALL for a in ("--set", s)]]
    res = CliRunner().invoke(cli, args, catch_exceptions=False)
    assert res.exit_code == 1, res.output     # one dataset failed
    assert "1 of 3 datasets failed: broken" in res.stderr
    assert "| room0 | done |" in res.stdout
    data = json.loads((out / "batch.json").read_text())
    assert data["backend"] == "serial"
    assert "Ray is not installed" in (out / "batch.log").read_text()
    assert _figures(data) == _figures(ray_batch.summary)


def test_experiment_seeds_as_tasks_average_like_one_experiment(folders, tmp_path):
    config = load_config(None, [*SMALL, "experiment.noisy_odometry.seeds=2"])
    result = run_batch(folders[:1], tmp_path / "out", config, ["none", "retrieval"], mesh=False,
                       experiment="noisy-odometry", serial=True, progress=False)
    entry = result.summary["datasets"]["room0"]
    assert entry["status"] == "done", entry
    assert entry["noisy_odometry"]["seeds"] == 2
    for seed in (0, 1):
        assert (tmp_path / "out" / "room0" / "noisy-odometry" / f"seed-{seed}" / "noisy_odometry.json").is_file()
    whole = noisy_odometry_experiment(open_dataset(folders[0], config.dataset), config, ["retrieval"],
                                      tmp_path / "whole", progress=False, real_odometry=False)
    for row, stats in whole.tables["noisy_odometry"].items():
        assert entry["noisy_odometry"]["ape_mean"][row] == pytest.approx(stats["ape_mean"], rel=1e-9)


def test_ctrl_c_keeps_what_finished_and_exits_130(folders, tmp_path, monkeypatch):
    calls = []

    def fake(task):
        calls.append(task.key)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return {"key": task.key, "name": task.name, "seed": None, "dataset": task.dataset, "status": "done",
                "error": None, "seconds": 0.5, "fingerprint": task.fingerprint(),
                "modes": {"none": {"ate_rmse": 0.01}}, "report": f"{task.name}/report.html"}

    monkeypatch.setattr(batch, "run_task", fake)
    out = tmp_path / "out"
    res = CliRunner().invoke(cli, ["batch", *map(str, folders[:3]), "-o", str(out), "--serial", "--no-progress"])
    assert res.exit_code == 130
    data = json.loads((out / "batch.json").read_text())
    assert [e["status"] for e in data["datasets"].values()] == ["done", "cancelled", "cancelled"]
    assert data["datasets"]["room0"]["modes"]["none"]["ate_rmse"] == 0.01


class _FakeRay:
    """Enough of Ray's API for the driver loop: tasks run at submit time; one worker 'dies'."""

    def __init__(self, crash: str):
        self.crash, self.cancelled, self.up, self.most_pending = crash, [], False, 0
        self.results: dict[int, object] = {}

    def is_initialized(self):
        return self.up

    def init(self, **kwargs):
        self.up = True

    def shutdown(self):
        self.up = False

    def cluster_resources(self):
        return {"CPU": 2.0}

    def remote(self, **options):
        def wrap(fn):
            fake = self

            class Remote:
                @staticmethod
                def remote(task):
                    ref = len(fake.results)
                    fake.results[ref] = RuntimeError("worker died") if task.name == fake.crash else fn(task)
                    return ref
            return Remote
        return wrap

    def wait(self, refs, num_returns=1, timeout=None):
        self.most_pending = max(self.most_pending, len(refs))
        return refs[:num_returns], refs[num_returns:]

    def get(self, ref):
        value = self.results[ref]
        if isinstance(value, Exception):
            raise value
        return value

    def cancel(self, ref, force=False):
        self.cancelled.append(ref)


def test_a_dead_worker_is_an_error_row_and_never_more_tasks_than_slots(folders, tmp_path, monkeypatch):
    fake_ray = _FakeRay(crash="office0")
    monkeypatch.setattr(batch, "_import_ray", lambda address: fake_ray)
    monkeypatch.setattr(batch, "run_task", lambda task: {
        "key": task.key, "name": task.name, "seed": None, "dataset": task.dataset, "status": "done", "error": None,
        "seconds": 0.1, "modes": {"none": {"ate_rmse": 0.02}}, "report": f"{task.name}/report.html"})
    result = run_batch(folders, tmp_path / "out", load_config(None), ["none"], mesh=False, progress=False)
    statuses = {n: (e["status"], e["error"]) for n, e in result.summary["datasets"].items()}
    assert statuses["office0"] == ("error", "the task's worker failed: RuntimeError: worker died")
    assert statuses["room0"] == statuses["broken"] == ("done", None)
    assert fake_ray.most_pending == 2      # two CPUs, one CPU a task
    assert not fake_ray.up                 # the embedded Ray is stopped again


def test_a_task_on_a_path_this_node_cannot_see_says_so(tmp_path):
    task = BatchTask("gone", str(tmp_path / "gone"), str(tmp_path / "out" / "gone"), load_config(None), ("none",))
    result = batch.run_task(task)
    assert result["status"] == "error"
    assert "does not exist on" in result["error"] and "every node" in result["error"]
    assert not (tmp_path / "out" / "gone" / "task.json").exists()
    assert summarise([task], {task.key: result})["datasets"]["gone"]["status"] == "error"


def test_address_without_ray_is_a_clear_error(monkeypatch, tmp_path, folders):
    monkeypatch.setitem(sys.modules, "ray", None)
    res = CliRunner().invoke(cli, ["batch", str(folders[0]), "-o", str(tmp_path / "o"), "--address", "auto"])
    assert res.exit_code == 1
    assert "needs Ray, which is not installed" in res.stderr


def test_mean_ate_ratio_to_none_averages_the_datasets_that_have_both():
    datasets = {
        "a": {"modes": {"none": {"ate_rmse": 0.10}, "hierarchical": {"ate_rmse": 0.05}}},
        "b": {"modes": {"none": {"ate_rmse": 0.20}, "hierarchical": {"ate_rmse": 0.20}, "bow": {"ate_rmse": 0.30}}},
        "c": {"modes": {"hierarchical": {"ate_rmse": 0.01}}},           # no none: no ratio
        "d": {"modes": {}, "status": "error"},
        "e": {"modes": {"none": {"ate_rmse": 0.10}, "hierarchical": {"ate_rmse": None}}},
    }
    ratios = batch.mean_ate_ratios(datasets)
    assert ratios["hierarchical"] == {"mean": pytest.approx(0.75), "datasets": 2}
    assert ratios["bow"] == {"mean": pytest.approx(1.5), "datasets": 1}
    assert ratios["none"] == {"mean": pytest.approx(1.0), "datasets": 3}

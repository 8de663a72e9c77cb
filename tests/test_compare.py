"""`slam-app compare` and `slam-app experiment noisy-odometry` on a short rendered clip: shared
tracking, the per-mode folders, the comparison files and report, and the experiment's maths."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from conftest import png_size
from slam.cli import cli
from slam.compare import compare_modes, parse_modes
from slam.config import NoisyOdometryConfig, load_config
from slam.errors import SlamError
from slam.experiment import INPUT_ROW, ape_stats, chain, noisy_odometry_experiment, noisy_steps
from slam.io import open_dataset
from slam.io.trajectory import read_tum
from slam.synth import render_dataset

FAST = ["tracking.scale=1.0", "tracking.keyframe_scale=1.0", "mapping.voxel_size=0.02"]
# A 1.5 s clip has no real loop; a 0.3 s temporal window lets the detectors propose nearby
# keyframes (one every 5 frames at least), so detection, verification and optimisation all
# have work to do.
NEAR = ["loops.retrieval.temporal_window_s=0.3", "loops.bow.temporal_window_s=0.3", "verify.max_candidates=3",
        "tracking.keyframe_max_gap=5"]
MODES = ["none", "retrieval", "bow", "hierarchical"]
# Every key comparison.json documents (README, slam.compare's docstring): scripts read these names.
REQUIRED = {"ate_rmse", "ate_mean", "ate_max", "ate_tracking_only", "candidates", "tried", "verified", "verified_true",
            "verified_false", "accepted", "accepted_false", "pruned", "inconsistent", "loop_precision", "loop_recall",
            "candidate_average_precision", "edges_by_view_angle", "time_s", "stage_s", "keyframes", "run_dir"}


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "room"
    render_dataset(out, scene="room", seed=0, width=320, height=240, n_frames=45, progress=False)
    return out


@pytest.fixture(scope="module")
def comparison(room, tmp_path_factory):
    config = load_config(None, [*FAST, *NEAR])
    out = tmp_path_factory.mktemp("compare") / "cmp"
    return compare_modes(open_dataset(room, config.dataset), config, MODES, out, progress=False)


def test_comparison_json_has_every_mode_and_the_required_keys(comparison):
    data = json.loads((comparison.out_dir / "comparison.json").read_text())
    assert list(data) == MODES
    for mode, row in data.items():
        assert REQUIRED <= set(row), mode
        assert row["ate_rmse"] is not None and 0 < row["ate_rmse"] < 0.1
        assert row["verified"] <= row["candidates"]
        assert row["verified_true"] + row["verified_false"] == row["verified"]
        # every verified edge is kept, pruned by the optimiser, or refused by the acceptance tests
        assert row["accepted"] + row["pruned"] + row["inconsistent"] == row["verified"], row
    # none's own time is its optimisation alone (no description, detection or verification charged)
    assert data["none"]["candidates"] == 0
    assert data["none"]["time_s"] == pytest.approx(data["none"]["stage_s"].get("optimisation", 0.0), abs=2e-3)
    assert data["retrieval"]["candidates"] >= 1 and data["retrieval"]["verified"] >= 1


def test_modes_share_one_tracking_and_differ_only_after_it(comparison):
    data = comparison.rows
    # Same tracked trajectory under every mode: the tracking-only ATE is identical.
    assert len({row["ate_tracking_only"] for row in data.values()}) == 1
    # Without loops the optimised trajectory is the tracked one.
    tracked = read_tum(comparison.out_dir / "tracking.tum")
    none = read_tum(comparison.out_dir / "none" / "trajectory.tum")
    assert np.allclose(tracked.poses, none.poses, atol=1e-9)
    assert data["none"]["ate_rmse"] == pytest.approx(data["none"]["ate_tracking_only"])
    # The shared stages are reported once and equally for every mode that used them.
    assert data["retrieval"]["stage_s"]["tracking"] == data["bow"]["stage_s"]["tracking"]
    assert data["retrieval"]["stage_s"]["description"] == data["bow"]["stage_s"]["description"]
    assert "description" not in data["none"]["stage_s"]


def test_each_mode_has_a_full_run_folder(comparison):
    for mode in ("none", "retrieval", "bow"):
        folder = comparison.out_dir / mode
        for name in ("trajectory.tum", "keyframes.tum", "loops.csv", "pose_graph.json", "metrics.json",
                     "config.yaml"):
            assert (folder / name).is_file(), (mode, name)
        assert load_config(folder / "config.yaml").loops.mode == mode
    rows = (comparison.out_dir / "retrieval" / "loops.csv").read_text().splitlines()
    assert len(rows) == 1 + comparison.rows["retrieval"]["candidates"]


def test_report_and_pictures(comparison):
    out = comparison.out_dir
    pictures = ("trajectories.png", "topology.png", "meshes.png", "pr_curves.png", "view_angles.png")
    for name in ("comparison.md", "report.html"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for name in pictures:
        width, height = png_size(out / name)
        assert width >= 400 and height >= 300, (name, width, height)
    page = (out / "report.html").read_text()
    assert page.count("data:image/png;base64,") == len(pictures)  # self-contained: every picture embedded
    assert "http://" not in page and "https://" not in page  # nothing fetched when opened offline
    for mode in MODES:
        assert f"<td>{mode}</td>" in page
    assert 'id="angles"' in page and "90-180&deg;" in page  # verified edges by view angle
    assert "by this mode only)" in page
    for mode, row in json.loads((out / "comparison.json").read_text()).items():
        for label, counts in row["edges_by_view_angle"].items():
            assert 0 <= counts["kept_only_here"] <= counts["kept_true"], (mode, label)
    table = (out / "comparison.md").read_text()
    assert "| retrieval |" in table and "ATE RMSE" in table


def test_verification_is_shared_and_charged_per_mode(comparison):
    data = comparison.rows
    # Both modes verified their own candidates and were charged for them (not zero because the
    # other mode happened to fill the caches first).
    for mode in ("retrieval", "bow"):
        tried = data[mode]["verified"] + sum(data[mode]["rejections"].values())
        assert tried >= 1, mode  # with NEAR both modes have candidates to verify
        # a pair verified here costs tens of milliseconds (features, matching, PnP, ICP); one
        # read from the other mode's cache and not charged would cost microseconds
        assert data[mode]["stage_s"]["verification"] > 0.01 * tried, mode


def test_kept_only_by_counts_the_places_no_other_mode_closed():
    from types import SimpleNamespace

    from slam.compare import kept_only_by
    from slam.config import LoopEvalConfig

    def run(edges, false=()):
        loop_edges = [SimpleNamespace(i=i, j=j) for i, j in edges]
        return SimpleNamespace(loop_edges=loop_edges, kept_loops={(i, j) for i, j in edges},
                               edge_errors={(i, j): (0.0, 0.0) for i, j in edges}, false_loops=set(false))

    angle = {(10, 50): 170.0, (11, 51): 170.0, (20, 80): 10.0, (30, 90): 120.0, (40, 95): 150.0}
    gt = SimpleNamespace(knows=lambda k: True, angle=lambda i, j: angle[(i, j)],
                         config=SimpleNamespace(angle_bins=LoopEvalConfig().angle_bins))
    runs = {
        "retrieval": run([(11, 51), (20, 80)]),
        # (10, 50) is retrieval's (11, 51) give or take a keyframe; (40, 95) is a false edge
        "hierarchical": run([(10, 50), (20, 80), (30, 90), (40, 95)], false=[(40, 95)]),
    }
    counts = kept_only_by(runs, gt)
    assert sum(counts["retrieval"].values()) == 0
    assert counts["hierarchical"]["90-180"] == 1 and sum(counts["hierarchical"].values()) == 1


def test_parse_modes_refuses_bad_lists():
    assert parse_modes("none, bow") == ["none", "bow"]
    for bad in ("nonsense", "", "bow,bow"):
        with pytest.raises(SlamError):
            parse_modes(bad)


def test_compare_cli_says_what_is_wrong(room, tmp_path):
    result = CliRunner().invoke(cli, ["compare", str(room), "-o", str(tmp_path / "x"), "--modes", "none,magic"])
    assert result.exit_code == 1 and "unknown loop mode" in result.output and "magic" in result.output
    result = CliRunner().invoke(cli, ["compare", str(room), "-o", str(room / "inside")])
    assert result.exit_code == 1 and "inside the dataset" in result.output


# -- the noisy-odometry experiment ----------------------------------------------------------------
def _walk(n: int = 12) -> np.ndarray:
    poses = []
    for k in range(n):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("z", 10 * k, degrees=True).as_matrix()
        T[:3, 3] = [np.cos(k / 3), np.sin(k / 3), 0.1 * k]
        poses.append(T)
    return np.array(poses)


def test_noiseless_steps_chain_back_to_the_ground_truth():
    gt = _walk()
    steps = noisy_steps(gt, NoisyOdometryConfig(translation_sigma=0, rotation_sigma_deg=0), seed=3)
    assert np.allclose(chain(gt[0], steps), gt, atol=1e-9)
    assert ape_stats(gt, gt).max < 1e-9


def test_noise_has_the_configured_mean_and_sigma():
    gt = np.repeat(np.eye(4)[None], 4001, axis=0)
    noise = NoisyOdometryConfig(translation_mean=0.01, translation_sigma=0.02, rotation_mean_deg=0.5,
                                rotation_sigma_deg=1.0)
    steps = np.array(noisy_steps(gt, noise, seed=0))
    t = steps[:, :3, 3]
    r = np.degrees(Rotation.from_matrix(steps[:, :3, :3]).as_rotvec())
    assert np.allclose(t.mean(0), 0.01, atol=0.002) and np.allclose(t.std(0), 0.02, rtol=0.05)
    assert np.allclose(r.mean(0), 0.5, atol=0.1) and np.allclose(r.std(0), 1.0, rtol=0.05)
    # Seeds give different, repeatable draws.
    assert np.array_equal(steps, np.array(noisy_steps(gt, noise, seed=0)))
    assert not np.array_equal(steps, np.array(noisy_steps(gt, noise, seed=1)))
    # Noise accumulates: the chained trajectory drifts away from the ground truth.
    assert ape_stats(chain(gt[0], list(steps)), gt).max > 0.5


def test_noisy_odometry_experiment_end_to_end(room, tmp_path):
    config = load_config(None, [*FAST, *NEAR, "experiment.noisy_odometry.seeds=2"])
    ds = open_dataset(room, config.dataset)
    result = noisy_odometry_experiment(ds, config, ["retrieval", "bow"], tmp_path / "exp", progress=False)
    noisy = result.tables["noisy_odometry"]
    assert list(noisy) == [INPUT_ROW, "retrieval", "bow"]
    for row in noisy.values():
        assert row["runs"] == 2 and 0 <= row["ape_min"] <= row["ape_mean"] <= row["ape_max"]
    assert noisy[INPUT_ROW]["ape_mean"] > 0.005  # 2 cm / 1 deg per step does move the keyframes
    assert "real_odometry" in result.tables
    saved = json.loads((tmp_path / "exp" / "noisy_odometry.json").read_text())
    assert saved["noisy_odometry"]["bow"]["ape_mean"] == pytest.approx(noisy["bow"]["ape_mean"])
    width, height = png_size(tmp_path / "exp" / "ape.png")
    assert width >= 400 and height >= 300
    assert len(read_tum(tmp_path / "exp" / "noisy_odometry" / "input.tum")) == len(
        read_tum(tmp_path / "exp" / "noisy_odometry" / "bow.tum"))
    assert "APE mean" in (tmp_path / "exp" / "noisy_odometry.md").read_text()


def test_noisy_odometry_verifies_every_candidate_unless_told_to_use_the_budget(room, tmp_path, monkeypatch):
    """The experiment compares the modes' loop sets: by default no time budget cuts them short
    (verify.budget_s 0 for its loops, on the ground-truth keyframes and on the tracked ones)."""
    import slam.experiment as experiment

    budgets = []

    def loops_per_mode(keyframes, modes, config, cache_dir, progress):
        budgets.append((config.verify.budget_s, config.verify.max_candidates))
        return {mode: [] for mode in modes}

    monkeypatch.setattr(experiment, "_loops_per_mode", loops_per_mode)
    common = [*FAST, "experiment.noisy_odometry.seeds=1", "verify.budget_s=7", "verify.max_candidates=9"]
    for verify_all in (True, False):
        budgets.clear()
        config = load_config(None, [*common, f"experiment.noisy_odometry.verify_all={str(verify_all).lower()}"])
        noisy_odometry_experiment(open_dataset(room, config.dataset), config, ["retrieval"],
                                  tmp_path / f"exp-{verify_all}", progress=False)
        expected = 0.0 if verify_all else 7.0  # no time limit, or the run's own; the count cap stays
        assert budgets == [(expected, 9)] * 2, (verify_all, budgets)
    assert "every candidate verified" in (tmp_path / "exp-True" / "noisy_odometry.md").read_text()
    assert "every candidate verified" not in (tmp_path / "exp-False" / "noisy_odometry.md").read_text()


def test_noisy_odometry_gives_no_link_prior_the_ground_truth(room, tmp_path, monkeypatch):
    """On the ground-truth keyframes a link prior would be carried along the true poses, so there
    every pair is verified from its features (verify.link_prior off); on the tracked keyframes
    the pipeline's own setting stands."""
    import slam.experiment as experiment

    priors = []

    def loops_per_mode(keyframes, modes, config, cache_dir, progress):
        priors.append(config.verify.link_prior)
        return {mode: [] for mode in modes}

    monkeypatch.setattr(experiment, "_loops_per_mode", loops_per_mode)
    config = load_config(None, [*FAST, "experiment.noisy_odometry.seeds=1"])
    noisy_odometry_experiment(open_dataset(room, config.dataset), config, ["hierarchical"], tmp_path / "exp",
                              progress=False)
    assert priors == [False, True]


def test_noisy_odometry_needs_ground_truth(room, tmp_path):
    import shutil

    copy = tmp_path / "room"
    shutil.copytree(room, copy)
    (copy / "groundtruth.txt").unlink()
    config = load_config(None, FAST)
    with pytest.raises(SlamError, match="ground-truth"):
        noisy_odometry_experiment(open_dataset(copy, config.dataset), config, ["bow"], tmp_path / "exp",
                                  progress=False)


def test_an_interrupted_comparison_keeps_the_modes_it_finished(room, tmp_path, monkeypatch):
    import slam.compare as compare

    real = compare.close_loops_and_map
    calls = []

    def interrupt_second(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(compare, "close_loops_and_map", interrupt_second)
    config = load_config(None, FAST)
    with pytest.raises(KeyboardInterrupt):
        compare_modes(open_dataset(room, config.dataset), config, ["none", "retrieval"], tmp_path / "cmp",
                      progress=False, mesh=False)
    saved = json.loads((tmp_path / "cmp" / "comparison.json").read_text())
    assert list(saved) == ["none"] and saved["none"]["ate_rmse"] is not None
    assert (tmp_path / "cmp" / "none" / "trajectory.tum").is_file()
    assert not list((tmp_path / "cmp").glob(".*tmp*"))


def test_experiment_cli_refuses_bad_noise_settings(room, tmp_path):
    result = CliRunner().invoke(cli, ["experiment", "noisy-odometry", str(room), "-o", str(tmp_path / "x"),
                                      "--seeds", "0"])
    assert result.exit_code == 1 and "seeds" in result.output
    result = CliRunner().invoke(cli, ["experiment", "noisy-odometry", str(room), "-o", str(tmp_path / "x"),
                                      "--translation-sigma", "-1"])
    assert result.exit_code == 1 and "translation_sigma" in result.output


def test_compare_without_ground_truth_reports_what_it_can(room, tmp_path):
    import shutil

    copy = tmp_path / "room"
    shutil.copytree(room, copy)
    (copy / "groundtruth.txt").unlink()
    config = load_config(None, [*FAST, *NEAR])
    result = compare_modes(open_dataset(copy, config.dataset), config, ["none", "retrieval"], tmp_path / "cmp",
                           progress=False, mesh=False)
    row = result.rows["retrieval"]
    assert row["ate_rmse"] is None and row["candidates"] >= 1
    assert row["verified_false"] is None if row["verified"] else row["verified_false"] == 0
    assert not (tmp_path / "cmp" / "pr_curves.png").exists()  # nothing to score candidates against
    page = (tmp_path / "cmp" / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 1 and "no ground truth" in page
    assert "| retrieval |" in (tmp_path / "cmp" / "comparison.md").read_text()


def test_verification_budget_skips_near_duplicates_first():
    from slam.pipeline import select_for_verification
    from slam.types import LoopCandidate

    # Scores fall along the list; (0, 50), (1, 51), (2, 50) are one place seen three times.
    pairs = [(0, 50), (1, 51), (2, 50), (10, 80), (30, 90), (11, 81)]
    candidates = [LoopCandidate(i, j, 1.0 - 0.1 * k) for k, (i, j) in enumerate(pairs)]
    best = select_for_verification(candidates, 3, 0)
    assert [(c.i, c.j) for c in best] == pairs[:3]
    spread = select_for_verification(candidates, 3, 2)
    assert [(c.i, c.j) for c in spread] == [(0, 50), (10, 80), (30, 90)]
    # When distinct places run out, the skipped near-duplicates fill the budget, best first.
    filled = select_for_verification(candidates, 5, 2)
    assert [(c.i, c.j) for c in filled] == [(0, 50), (10, 80), (30, 90), (1, 51), (2, 50)]
    assert len(select_for_verification(candidates, 10, 2)) == len(candidates)


def test_per_link_order_spreads_the_budget_over_sequence_links():
    from slam.pipeline import select_for_verification
    from slam.types import LoopCandidate

    link = {"a": (0, 5), "b": (1, 6), "c": (2, 7)}
    spec = [("a", 0.9), ("a", 0.8), ("a", 0.7), ("b", 0.6), ("c", 0.5), ("b", 0.4)]
    candidates = [LoopCandidate(k, 100 + k, score, {"mode": "hierarchical", "sequences": link[name]})
                  for k, (name, score) in enumerate(spec)]
    chosen = select_for_verification(candidates, 6, 0, "per_link")
    # best of a, best of b, best of c, then the rest by score (a's second and third before b's second)
    assert [c.score for c in chosen] == [0.9, 0.6, 0.5, 0.8, 0.7, 0.4]
    assert [c.score for c in select_for_verification(candidates, 4, 0, "per_link")] == [0.9, 0.6, 0.5, 0.8]
    # Candidates without a link (other modes) keep the score order.
    plain = [LoopCandidate(k, 100 + k, 1.0 - 0.1 * k) for k in range(5)]
    assert select_for_verification(plain, 3, 0, "per_link") == plain[:3]


def test_candidates_only_the_finer_sequences_reach_are_verified_after_all_the_others():
    from slam.pipeline import select_for_verification
    from slam.types import LoopCandidate

    def cand(k, score, link, finer=False):
        why = {"mode": "hierarchical", "sequences": link}
        if finer:
            why["finer"] = True
        return LoopCandidate(k, 100 + k, score, why)

    # The finer pairs score highest, and one of their links is new: still after every other pair.
    candidates = [cand(0, 0.95, (10, 11), True), cand(1, 0.9, (0, 5)), cand(2, 0.85, (12, 13), True),
                  cand(3, 0.8, (0, 5)), cand(4, 0.7, (1, 6)), cand(5, 0.6, (10, 11), True)]
    for order in ("per_link", "score"):
        chosen = select_for_verification(candidates, 6, 0, order)
        assert [c.i for c in chosen[:3]] == ([1, 4, 3] if order == "per_link" else [1, 3, 4])
        assert [c.i for c in chosen[3:]] == ([0, 2, 5] if order == "per_link" else [0, 2, 5])
        # A budget that ends within the others verifies none of the finer pairs.
        assert not any(c.why.get("finer") for c in select_for_verification(candidates, 3, 0, order))
        assert [c.i for c in select_for_verification(candidates, 4, 0, order)][-1] == 0
    # Near-duplicate suppression works inside each group, as before.
    assert [c.i for c in select_for_verification(candidates, 6, 2, "score")] == [1, 4, 3, 0, 5, 2]


def _timed_verifier(seconds: dict):
    """Stands in for the Verifier (its verify_queue, on any number of threads): every pair
    costs ``seconds`` (as recorded, not slept) and is rejected; ``cost`` charges what the pairs
    cost, like the Verifier's."""
    import threading

    from slam.config import VerifyConfig
    from slam.frontend.verify import Verifier
    from slam.types import Rejection

    class Timed(Verifier):
        def verify(self, candidate, prior=None):
            with lock:
                self.asked.append((candidate.i, candidate.j))
            return Rejection(candidate.i, candidate.j, "matches: 0 < 25", {})

        def cost(self, pairs):
            return sum(seconds[tuple(p)] for p in pairs)

    lock = threading.Lock()
    verifier = Timed([], VerifyConfig())
    verifier.asked = []
    return verifier



def test_time_budget_stops_verification_in_per_link_order(monkeypatch, caplog):
    import slam.frontend.loops as loops_pkg
    from slam.config import load_config
    from slam.frontend.loops import DetectionResult
    from slam.pipeline import find_loops
    from slam.types import LoopCandidate

    link = {"a": (0, 5), "b": (1, 6)}
    spec = [("a", 0.9), ("a", 0.8), ("a", 0.7), ("b", 0.6), ("b", 0.5)]
    candidates = [LoopCandidate(k, 100 + k, score, {"mode": "hierarchical", "sequences": link[name]})
                  for k, (name, score) in enumerate(spec)]
    monkeypatch.setattr(loops_pkg, "detect_loops",
                        lambda mode, kfs, desc, cfg: DetectionResult(mode, candidates, 0.0))
    keyframes = list(range(200))
    costs = {(c.i, c.j): 1.0 for c in candidates}
    # 2.5 s of budget at 1 s a pair: three pairs start (the third ends past the budget), in
    # per-link order a, b, a; the other two are listed as not verified, and the log says why.
    config = load_config(None, ["loops.mode=hierarchical", "verify.budget_s=2.5", "verify.workers=1"])
    verifier = _timed_verifier(costs)
    with caplog.at_level("WARNING", logger="slam"):
        _, report = find_loops(keyframes, object(), verifier, config, False, {})
    assert verifier.asked == [(0, 100), (3, 103), (1, 101)]
    assert report["tried"] == 3 and report["budget_s"] == 2.5
    assert "budget of 2.5 s (verify.budget_s=2.5, verify.budget_fraction=0.25 of the tracking time) " \
           "spent after 3 of 5" in caplog.text
    fates = {(c.i, c.j): (fate, why) for c, fate, why in report["rows"]}
    assert fates[(2, 102)] == ("not verified", "budget of 2.5 s spent")
    assert fates[(4, 104)][0] == "not verified"
    # A longer tracking stage gives a larger budget: a quarter of 14 s is 3.5 s, four pairs start.
    verifier = _timed_verifier(costs)
    _, report = find_loops(keyframes, object(), verifier, config, False, {"tracking": 14.0})
    assert report["budget_s"] == 3.5 and verifier.asked == [(0, 100), (3, 103), (1, 101), (2, 102)]
    # ... and a short one leaves budget_s.
    _, report = find_loops(keyframes, object(), _timed_verifier(costs), config, False, {"tracking": 4.0})
    assert report["budget_s"] == 2.5 and report["tried"] == 3
    # Score order, and no time limit: everything, best first.
    verifier = _timed_verifier(costs)
    config = load_config(None, ["loops.mode=hierarchical", "verify.budget_s=0", "verify.order=score",
                                "verify.workers=1"])
    _, report = find_loops(keyframes, object(), verifier, config, False, {})
    assert verifier.asked == [(c.i, c.j) for c in candidates] and report["tried"] == 5
    # Two threads: a new pair starts while the pairs done have spent less than the budget, and
    # the one under way when it runs out is finished (three or four start, as the threads
    # interleave); the rows stay in per-link order whatever order they finished in.
    config = load_config(None, ["loops.mode=hierarchical", "verify.budget_s=2.5", "verify.workers=2"])
    order = [(0, 100), (3, 103), (1, 101), (2, 102)]
    for _ in range(5):
        verifier = _timed_verifier(costs)
        _, report = find_loops(keyframes, object(), verifier, config, False, {})
        assert report["tried"] in (3, 4) and sorted(verifier.asked) == sorted(order[:report["tried"]])
        assert [(c.i, c.j) for c, fate, _ in report["rows"] if fate == "rejected"] == order[:report["tried"]]


def test_report_opens_in_a_real_browser(comparison):
    """Headless Chromium (Debian's ``chromium``, installed by install.sh) loads report.html:
    the page's own check finds every picture decoded, the tables are in the rendered DOM, and
    the screenshot (kept beside the report) is a full page, not a blank one."""
    import shutil
    import subprocess

    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    assert browser, "chromium is not installed: run install.sh (it installs Debian's chromium for this test)"
    page = comparison.out_dir / "report.html"
    flags = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
             "--virtual-time-budget=20000"]
    dom = subprocess.run([*flags, "--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-2000:]
    pictures = dom.stdout.count("<img ")
    assert pictures == 5 and f'data-images="{pictures}/{pictures}"' in dom.stdout, dom.stdout[-500:]
    for table in ("comparison", "angles", "stages"):
        assert f'<table id="{table}">' in dom.stdout
    assert dom.stdout.count("<tr>") >= 3 * (1 + len(MODES))
    shot = comparison.out_dir / "report.png"
    done = subprocess.run([*flags, "--window-size=1400,3000", f"--screenshot={shot}", page.as_uri()],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and shot.is_file(), done.stderr[-2000:]
    import cv2

    image = cv2.imread(str(shot))
    assert image is not None and image.shape[:2] == (3000, 1400)
    assert image.std() > 20  # text, tables and plots, not an empty page


def test_the_readme_documents_every_comparison_key_the_tests_require():
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    start = text.index("`comparison.json` (mode ->")
    documented = set(re.findall(r"`([a-z_]+)`", text[start:text.index("rewritten after each mode", start)]))
    assert REQUIRED <= documented, REQUIRED - documented


def test_top_view_shows_the_highest_point_of_each_pixel():
    from slam.compare import top_view

    # a red floor at z = 0 over 2 x 1 m, a green box top at z = 0.5 over one corner; z spreads least
    xs, ys = np.meshgrid(np.linspace(0, 2, 81), np.linspace(0, 1, 41))
    floor = np.c_[xs.ravel(), ys.ravel(), np.zeros(xs.size)]
    box = floor[(floor[:, 0] < 0.5) & (floor[:, 1] < 0.5)] + [0, 0, 0.5]
    points = np.r_[box, floor]  # the box first: the order given must not matter
    colours = np.r_[np.tile([0.0, 1.0, 0.0], (len(box), 1)), np.tile([1.0, 0.0, 0.0], (len(floor), 1))]
    image, extent, axes = top_view(points, colours, pixels=40)
    assert axes == (0, 1) and image.shape == (20, 40, 3)
    assert extent[0] == 0 and abs(extent[1] - 2) < 1e-9 and abs(extent[3] - 1) < 1e-9
    assert np.array_equal(image[2, 2], [0, 1, 0])      # over the box: its top, not the floor
    assert np.array_equal(image[15, 30], [1, 0, 0])    # elsewhere the floor
    assert not np.all(image == 1.0, axis=2).any()      # every pixel covered by this dense grid

"""`slam-app loops` end to end on real data: every mode on the same keyframes, judged."""

from __future__ import annotations

import json

from click.testing import CliRunner

from slam.cli import cli
from slam.config import load_config

REQUIRED = {"average_precision", "max_recall_at_100_precision", "recall_by_view_angle", "candidates", "time_s"}


def test_loops_command_on_fr1_rpy_with_ground_truth_poses(data_dir, tmp_path):
    out = tmp_path / "loops"
    result = CliRunner().invoke(cli, ["loops", str(data_dir / "tum_fr1_rpy"), "-o", str(out), "--poses", "gt",
                                      "--stride", "2", "--modes", "hierarchical,retrieval,bow,none",
                                      # wiring, not the descriptors' quality: a 250-word BoW
                                      # vocabulary instead of 1000 (this test alone 16.9 -> 12.9 s,
                                      # imports included) and the VLAD one fitted on 20 000
                                      # sampled RootSIFT instead of 50 000
                                      "--set", "descriptors.bow_vocabulary_size=250",
                                      "--set", "descriptors.vocabulary_samples=20000",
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
    # The topology is HUTS's: K clusters by the elbow within the K range, sequences that are runs
    # of consecutive keyframes inside one cluster, together covering every keyframe once, and
    # links only between sequences at or above the sequence threshold.
    ids = topology["keyframe_ids"]
    assert topology["k"] == len(topology["clusters"]) and topology["k"] in topology["k_range"]
    assert sorted(k for c in topology["clusters"] for k in c) == sorted(ids)
    hcfg = load_config(out / "config.yaml").loops.hierarchical
    every = topology["sequences"]
    sequences = [q for q in every if not q["finer"]]
    finer = [q for q in every if q["finer"]]
    assert every == sequences + finer   # the whole runs first, then the finer scale's parts
    assert sorted(k for q in sequences for k in q["keyframes"]) == sorted(ids)
    # The finer scale (max_sequence_s) cuts the same runs into parts no longer than that, which
    # again cover every keyframe once, each inside one whole run.
    assert finer and sorted(k for q in finer for k in q["keyframes"]) == sorted(ids)
    run_of = {k: n for n, q in enumerate(sequences) for k in q["keyframes"]}
    for q in finer:
        assert q["t_end"] - q["t_start"] <= hcfg.max_sequence_s + 1e-9, q
        assert len({run_of[k] for k in q["keyframes"]}) == 1, q
    position = {k: n for n, k in enumerate(ids)}
    max_gap = load_config(out / "config.yaml").loops.hierarchical.max_gap   # keyframes of other clusters a run may skip
    for q in sequences:
        assert set(q["keyframes"]) <= set(topology["clusters"][q["cluster"]]), q
        places = [position[k] for k in q["keyframes"]]
        assert all(0 < b - a <= max_gap + 1 for a, b in zip(places, places[1:])), q
    for c in range(topology["k"]):   # the runs are maximal: two runs of one cluster are further apart
        runs = sorted([position[k] for k in q["keyframes"]] for q in sequences if q["cluster"] == c)
        assert all(b[0] - a[-1] > max_gap + 1 for a, b in zip(runs, runs[1:])), (c, runs)
    assert 1 < len(sequences) < len(ids)
    links = topology["graph_edges"]
    n_whole = len(sequences)
    whole_links = [e for e in links if e["a"] < n_whole]
    finer_links = [e for e in links if e["a"] >= n_whole]
    assert whole_links and all(e["a"] != e["b"] and e["b"] < n_whole
                               and e["similarity"] >= topology["thresholds"]["sequence"] for e in whole_links)
    assert all(e["a"] != e["b"] and e["b"] >= n_whole and e["similarity"] >= topology["thresholds"]["sequence_finer"]
               for e in finer_links)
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

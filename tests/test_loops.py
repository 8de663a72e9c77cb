"""Loop-closure detectors (slam.frontend.loops) on small constructed inputs.

The descriptors are fakes with the fields of ``slam.frontend.descriptors.KeyframeDescriptors``.
Where the global descriptors are VLADs, they are computed from the fake local features by
:class:`FakeVlad` (a real VLAD: nearest centre, residual sums, signed square root, L2), the
same encoder that makes the SeqVLADs, so frame and sequence similarities stay consistent.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

import numpy as np
import pytest
import yaml
from sklearn.cluster import KMeans

from slam.config import (BowLoopConfig, HierarchicalConfig, LoopsConfig, RetrievalConfig, SlamConfig,
                         dump_config, load_config)
from slam.errors import ConfigError, SlamError
from slam.frontend.loops import LOOP_MODES, DetectionResult, detect_loops
from slam.frontend.loops import bow as bow_mode
from slam.frontend.loops import hierarchical as hier
from slam.frontend.loops.common import keyframe_table
from slam.synth.descriptors import clustered_traversal
from slam.types import Intrinsics, Keyframe

_INTRINSICS = Intrinsics(4, 4, 1.0, 1.0, 2.0, 2.0)
_RGB = np.zeros((1, 1, 3), np.uint8)
_DEPTH = np.zeros((1, 1), np.float32)


def make_keyframes(timestamps) -> list[Keyframe]:
    return [Keyframe(id=k, frame_index=k, timestamp=float(t), pose=np.eye(4), rgb=_RGB, depth=_DEPTH,
                     intrinsics=_INTRINSICS) for k, t in enumerate(timestamps)]


# The constructed descriptors of these tests live on an absolute cosine scale; the shipped
# defaults use percentile thresholds (calibrated on real and rendered VLADs), so the unit tests
# of each step pin the absolute thresholds they were written for.
# They also test the paper's whole runs alone (max_sequence_s=None); the finer scale of sequences
# that the default adds has tests of its own, which set it.
ABSOLUTE = dict(sequence_threshold=0.5, frame_threshold=0.3, sequence_percentile=None, frame_percentile=None,
                max_sequence_s=None)


def H(**overrides) -> HierarchicalConfig:
    return HierarchicalConfig(**{**ABSOLUTE, **overrides})


class FakeVlad:
    """VLAD over fixed centres (C, 128): residual sums per centre, signed sqrt, L2; zero if empty."""

    def __init__(self, centres):
        self.centres = np.asarray(centres, np.float32)
        self.calls = 0

    def encode(self, local):
        self.calls += 1
        local = np.asarray(local, np.float32).reshape(-1, 128)
        out = np.zeros_like(self.centres)
        if len(local):
            nearest = ((local[:, None, :] - self.centres[None]) ** 2).sum(-1).argmin(1)
            np.add.at(out, nearest, local - self.centres[nearest])
        out = (np.sign(out) * np.sqrt(np.abs(out))).reshape(-1)
        norm = np.linalg.norm(out)
        return out / norm if norm > 0 else out


class FakeBow:
    """tf-idf over W words (idf = 1), L1-normalised; DBoW2's L1 score."""

    def __init__(self, n_words):
        self.idf = np.ones(n_words)

    def vector(self, words):
        v = np.bincount(np.asarray(words, np.int64), minlength=len(self.idf)).astype(np.float64) * self.idf
        return v / v.sum() if v.sum() > 0 else v

    def score(self, v1, v2):
        return 1.0 - 0.5 * np.abs(v1 - v2).sum()


@dataclass
class FakeDescriptors:
    method: str
    global_descriptors: np.ndarray
    local_descriptors: list
    keypoints: list
    vlad: object
    words: list
    bow: object


class FeatureWorld:
    """A bank of local features: feature f = centre[w] + 0.5 * random unit offset, observed
    with a little noise, so VLAD residuals are specific to the feature."""

    def __init__(self, seed: int, n_centres: int = 4):
        self.rng = np.random.default_rng(seed)
        centres = self.rng.normal(size=(n_centres, 128))
        self.centres = 2.0 * centres / np.linalg.norm(centres, axis=1, keepdims=True)
        self.vlad = FakeVlad(self.centres)
        self.bank: list[np.ndarray] = []

    def new(self, n: int) -> list[int]:
        start = len(self.bank)
        for _ in range(n):
            u = self.rng.normal(size=128)
            self.bank.append(self.centres[self.rng.integers(len(self.centres))] + 0.5 * u / np.linalg.norm(u))
        return list(range(start, start + n))

    def descriptors(self, seen: list[list[int]]) -> FakeDescriptors:
        local = []
        for ids in seen:
            d = np.array([self.bank[i] for i in ids]).reshape(-1, 128)
            local.append((d + 0.01 * self.rng.normal(size=d.shape)).astype(np.float32))
        g = np.stack([self.vlad.encode(d) for d in local]).astype(np.float32)
        return FakeDescriptors("vlad", g, local, [np.zeros((len(d), 2)) for d in local], self.vlad,
                               [np.asarray(ids, np.int32) for ids in seen], FakeBow(len(self.bank)))


def clustered_descriptors(n_keyframes: int, seed: int = 0, dim: int = 64, n_local: int = 8):
    """A synthetic traversal: visits of 5..30 keyframes to random places (so places recur);
    global descriptor = place centre + per-visit view offset + noise; local features drawn
    from the place's bank. Timestamps 1 s apart."""
    t = clustered_traversal(n_keyframes, dim, n_local, seed)
    place, g, local, bank = t.place, t.global_descriptors, t.local, t.bank
    # Centres trained on the features, like a real vocabulary: residuals have no common offset.
    vlad = FakeVlad(KMeans(4, n_init=1, random_state=seed).fit(bank.reshape(-1, 128)).cluster_centers_)
    d = FakeDescriptors("vlad", g, local, [np.zeros((n_local, 2))] * n_keyframes, vlad, t.words,
                        FakeBow(t.bank.shape[0] * 40))
    return make_keyframes(np.arange(n_keyframes, dtype=float)), d, place


def blobs(n_per: int = 30, k: int = 3, dim: int = 32, seed: int = 0, spread: float = 0.05):
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(k, dim))
    x = np.concatenate([c + spread * rng.normal(size=(n_per, dim)) for c in centres])
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return x.astype(np.float32), np.repeat(np.arange(k), n_per)


def pairs(result: DetectionResult) -> set[tuple[int, int]]:
    return {(c.i, c.j) for c in result.candidates}


# --- step 1: K selection ---------------------------------------------------------------------

def test_elbow_on_hand_made_curves():
    ks = list(range(1, 9))
    assert hier.elbow_k(ks, [100, 40, 10, 8, 7, 6.5, 6, 5.8]) == 3
    assert hier.elbow_k(ks, [100, 20, 15, 12, 10, 9, 8, 7.5]) == 2
    # A straight line has no elbow; too short a curve has none either: the first K.
    assert hier.elbow_k(ks, [80, 70, 60, 50, 40, 30, 20, 10]) == 1
    assert hier.elbow_k([2, 3], [10, 5]) == 2
    assert hier.elbow_k([4, 5, 6], [3, 3, 3]) == 4


def test_elbow_picks_three_blobs_and_recovers_them():
    x, truth = blobs()
    clustering = hier.cluster_keyframes(x, H(k_min=1, k_max=10))
    assert clustering.k == 3
    assert clustering.k_range == list(range(1, 11)) and len(clustering.inertia) == 10
    assert all(a >= b - 1e-6 for a, b in zip(clustering.inertia, clustering.inertia[1:]))
    # Each blob is exactly one cluster (labels are renumbered by first appearance).
    assert np.array_equal(clustering.labels, truth)
    sil = hier.cluster_keyframes(x, H(k_selection="silhouette", k_min=2, k_max=8))
    assert sil.k == 3 and np.array_equal(sil.labels, truth)
    fixed = hier.cluster_keyframes(x, H(k_selection=5))
    assert fixed.k == 5 and fixed.k_range == [5] and len(fixed.inertia) == 1


def test_k_selection_on_a_sample_still_labels_every_keyframe():
    x, truth = blobs(n_per=200, seed=3)
    clustering = hier.cluster_keyframes(x, H(k_min=1, k_max=8, selection_sample=100,
                                                              minibatch_above=300))
    assert clustering.k == 3 and clustering.sample_size == 100
    assert np.array_equal(clustering.labels, truth)


# --- step 2: sequences -----------------------------------------------------------------------

def test_split_runs_known_splits():
    ids = [0, 1, 2, 5, 6, 9]
    assert hier.split_runs(ids, max_gap=1) == [[0, 1, 2], [5, 6], [9]]
    assert hier.split_runs(ids, max_gap=2) == [[0, 1, 2, 5, 6, 9]]
    assert hier.split_runs([0, 2, 3], max_gap=0) == [[0], [2, 3]]
    assert hier.split_runs([0, 2, 3], max_gap=1) == [[0, 2, 3]]
    assert hier.split_runs([], max_gap=1) == []
    assert hier.cut_fixed([[0, 1, 2, 3, 4], [7, 8]], 2) == [[0, 1], [2, 3], [4], [7, 8]]


def test_cut_long_splits_only_runs_longer_than_the_span_into_equal_time_parts():
    times = {0: 0.0, 1: 0.5, 2: 1.0, 3: 1.2, 4: 3.0, 5: 3.9, 7: 10.0, 8: 10.4}
    # 0..5 spans 3.9 s: two parts of 1.95 s (cut at 1.95 s); 7..8 spans 0.4 s and stays whole.
    assert hier.cut_long([[0, 1, 2, 3, 4, 5], [7, 8]], times, 2.0) == [[0, 1, 2, 3], [4, 5], [7, 8]]
    # Three parts of 1.3 s: [0, 1.3), [1.3, 2.6), [2.6, 3.9]; the empty middle part is not a sequence.
    assert hier.cut_long([[0, 1, 2, 3, 4, 5]], times, 1.5) == [[0, 1, 2, 3], [4, 5]]
    assert hier.cut_long([[0, 1, 2, 3, 4, 5]], times, 3.9) == [[0, 1, 2, 3, 4, 5]]
    assert hier.cut_long([[4]], times, 0.1) == [[4]]
    # At least min_keyframes a part: 6 keyframes, 3 a part at most -> 2 parts, not 3.
    assert hier.cut_long([[0, 1, 2, 3, 4, 5]], times, 1.5, min_keyframes=3) == [[0, 1, 2, 3], [4, 5]]
    assert hier.cut_long([[0, 1, 2, 3, 4, 5]], times, 1.0, min_keyframes=4) == [[0, 1, 2, 3, 4, 5]]
    # Every part spans at most the limit, and nothing is lost or reordered.
    rng = np.random.default_rng(0)
    stamps = np.cumsum(rng.uniform(0.05, 0.6, 200))
    run = list(range(200))
    parts = hier.cut_long([run], dict(enumerate(stamps)), 2.0)
    assert sum(parts, []) == run
    assert all(stamps[p[-1]] - stamps[p[0]] <= 2.0 for p in parts)
    assert len(parts) == int(np.ceil((stamps[-1] - stamps[0]) / 2.0))


def test_build_sequences_per_cluster_with_min_length():
    keyframes = make_keyframes(np.arange(10) * 2.0)
    labels = np.array([0, 0, 0, 1, 1, 0, 0, 1, 1, 0])
    d = FakeDescriptors("vlad", np.eye(10, dtype=np.float32), [], [], None, [], None)
    table = keyframe_table(keyframes, d, [])
    notes: list[str] = []
    seqs = hier.build_sequences(table, np.arange(10), labels, H(max_gap=0), notes)
    assert [r.tolist() for r in seqs.rows] == [[0, 1, 2], [3, 4], [5, 6], [7, 8], [9]]
    assert seqs.cluster.tolist() == [0, 1, 0, 1, 0]
    assert seqs.t_start.tolist() == [0, 6, 10, 14, 18] and seqs.t_end.tolist() == [4, 8, 12, 16, 18]
    seqs = hier.build_sequences(table, np.arange(10), labels, H(max_gap=2, min_length=4), notes)
    assert [r.tolist() for r in seqs.rows] == [[0, 1, 2, 5, 6, 9], [3, 4, 7, 8]]
    seqs = hier.build_sequences(table, np.arange(10), labels,
                                H(max_gap=2, min_length=2, sequence_descriptor="fixed",
                                                   fixed_length=4), notes)
    assert [r.tolist() for r in seqs.rows] == [[0, 1, 2, 5], [3, 4, 7, 8], [6, 9]]
    assert notes == []
    seqs = hier.build_sequences(table, np.arange(10), labels, H(max_gap=0, min_length=3), notes)
    assert [r.tolist() for r in seqs.rows] == [[0, 1, 2]]
    assert notes == ["4 sequence(s) shorter than min_length=3 dropped"]


# --- step 3: sequence descriptors ------------------------------------------------------------

def test_seqvlad_is_the_vlad_of_the_concatenated_local_features():
    world = FeatureWorld(1)
    seen = [world.new(5 + k) for k in range(6)]
    d = world.descriptors(seen)
    seqs = hier.Sequences([np.array([0, 1, 2]), np.array([3, 4, 5])], np.array([0, 1]),
                          np.array([0.0, 3.0]), np.array([2.0, 5.0]))
    desc = hier.sequence_descriptors(seqs, d, d.global_descriptors, "seqvlad", [])
    for s, rows in enumerate(seqs.rows):
        expected = d.vlad.encode(np.concatenate([d.local_descriptors[r] for r in rows]))
        np.testing.assert_allclose(desc[s], expected, atol=1e-6)
    mean = hier.sequence_descriptors(seqs, d, d.global_descriptors, "mean", [])
    m = d.global_descriptors[:3].mean(axis=0)
    np.testing.assert_allclose(mean[0], m / np.linalg.norm(m), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(mean, axis=1), 1.0, atol=1e-6)


def test_sequence_without_local_features_gets_a_zero_descriptor():
    world = FeatureWorld(2)
    d = world.descriptors([world.new(4), [], []])
    seqs = hier.Sequences([np.array([0]), np.array([1, 2])], np.array([0, 1]), np.array([0.0, 1.0]),
                          np.array([0.0, 2.0]))
    notes: list[str] = []
    desc = hier.sequence_descriptors(seqs, d, d.global_descriptors, "seqvlad", notes)
    assert np.linalg.norm(desc[0]) == pytest.approx(1.0) and not desc[1].any()
    assert any("empty descriptor" in n for n in notes)


def test_fixed_mode_cuts_sequences_into_chunks_and_pca_reduces():
    keyframes, d, _ = clustered_descriptors(300, seed=4)
    cfg = LoopsConfig(hierarchical=H(sequence_descriptor="fixed", fixed_length=3, pca_dim=16))
    result = detect_loops("hierarchical", keyframes, d, cfg)
    lengths = [len(s["keyframes"]) for s in result.topology["sequences"]]
    assert max(lengths) == 3 and min(lengths) >= 1
    variable = detect_loops("hierarchical", keyframes, d, LoopsConfig(hierarchical=H()))
    assert max(len(s["keyframes"]) for s in variable.topology["sequences"]) > 3
    assert len(result.topology["sequences"]) > len(variable.topology["sequences"])
    x = np.random.default_rng(0).normal(size=(40, 64)).astype(np.float32)
    reduced = hier.reduce_pca(x, 8, seed=0, notes=[])
    assert reduced.shape == (40, 8)
    np.testing.assert_allclose(np.linalg.norm(reduced, axis=1), 1.0, atol=1e-5)


# --- steps 4 and 5: the sequence graph and its frame pairs ------------------------------------

def test_sequence_graph_links_similar_distant_sequences_only():
    rng = np.random.default_rng(0)
    place = rng.normal(size=32)
    other = rng.normal(size=32)
    desc = np.stack([place, place + 0.2 * rng.normal(size=32), other, place + 0.1 * rng.normal(size=32)])
    desc = (desc / np.linalg.norm(desc, axis=1, keepdims=True)).astype(np.float32)
    # 0: t 0-4; 1: t 50-54 (a revisit); 2: t 100-104 (another place); 3: t 8-12, similar to 0
    # but only 4 s after it (the same passage, cut by a cluster change): never linked to 0.
    seqs = hier.Sequences([np.array([0])] * 4, np.array([0, 1, 2, 0]), np.array([0.0, 50, 100, 8]),
                          np.array([4.0, 54, 104, 12]))
    edges = hier.sequence_graph(desc, seqs, threshold=0.8, temporal_window_s=10.0)
    assert {(a, b) for a, b, _ in edges} == {(0, 1), (1, 3)}
    assert all(s >= 0.8 for _, _, s in edges)
    assert hier.sequence_graph(desc, seqs, 0.8, temporal_window_s=60.0) == []


def test_sequence_graph_link_cap_keeps_each_sequences_best_links():
    rng = np.random.default_rng(1)
    place = rng.normal(size=32)
    desc = np.stack([place + 0.05 * k * rng.normal(size=32) for k in range(6)])
    desc = (desc / np.linalg.norm(desc, axis=1, keepdims=True)).astype(np.float32)
    n = len(desc)
    seqs = hier.Sequences([np.array([0])] * n, np.zeros(n, dtype=int), np.arange(n) * 100.0,
                          np.arange(n) * 100.0 + 5)
    full = hier.sequence_graph(desc, seqs, threshold=-1.0, temporal_window_s=10.0)
    assert len(full) == n * (n - 1) // 2  # every pair is linked without a cap
    capped = hier.sequence_graph(desc, seqs, threshold=-1.0, temporal_window_s=10.0, max_links=1)
    assert len(capped) < len(full)
    sims = desc @ desc.T
    np.fill_diagonal(sims, -np.inf)
    kept = {(a, b) for a, b, _ in capped}
    # Every sequence keeps (at least) its single most similar link.
    for a in range(n):
        b = int(np.argmax(sims[a]))
        assert (min(a, b), max(a, b)) in kept


def _greedy_cap(edges, n, max_links):
    """The link cap as first written: edges best first (ties in list order), each kept while
    either end has fewer than max_links kept edges."""
    count = np.zeros(n, dtype=np.int64)
    keep = []
    for e in sorted(range(len(edges)), key=lambda e: -edges[e][2]):
        a, b, _ = edges[e]
        if count[a] < max_links or count[b] < max_links:
            keep.append(e)
            count[a] += 1
            count[b] += 1
    return [edges[e] for e in sorted(keep)]


@pytest.mark.parametrize("n, dim, rounded, cache_cells", [(60, 8, False, None), (60, 3, True, None),
                                                        (2300, 6, True, None), (2300, 6, True, 0)])
def test_the_link_cap_keeps_what_the_greedy_keeps(n, dim, rounded, cache_cells, monkeypatch):
    """The ranked cap (and, above 2000 sequences, the first pass that leaves out edges below both
    ends' max_links-th best, its blocks kept for the second pass or, too many to keep, computed
    again) keeps exactly the greedy's edges, ties included."""
    if cache_cells is not None:
        monkeypatch.setattr(hier, "_GRAPH_CACHE_CELLS", cache_cells)
    else:
        assert n * n <= hier._GRAPH_CACHE_CELLS
    rng = np.random.default_rng(n + dim)
    desc = rng.normal(size=(n, dim))
    if rounded:  # many equal cosines
        desc = np.round(desc)
    desc = (desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-9)).astype(np.float32)
    t0 = np.sort(rng.uniform(0, 20 * n, n))
    seqs = hier.Sequences([np.array([0])] * n, np.zeros(n, dtype=int), t0, t0 + rng.uniform(0, 5, n))
    full = hier.sequence_graph(desc, seqs, threshold=0.0, temporal_window_s=10.0)
    assert len(full) > 10 * n
    for max_links in (1, 3, 10):
        capped = hier.sequence_graph(desc, seqs, threshold=0.0, temporal_window_s=10.0, max_links=max_links)
        assert capped == _greedy_cap(full, n, max_links)
        assert len(capped) < len(full)


def _two_passes(seed: int = 0):
    """Place A seen at t 0..5 and again at t 40..45 (same local features, noisy global
    descriptors); place B, unrelated, at t 20..25. Returns keyframes, descriptors, rows of A1, A2, B."""
    world = FeatureWorld(seed)
    a, b = world.new(60), world.new(60)
    rng = np.random.default_rng(seed + 100)
    seen = [list(rng.choice(a, 30, replace=False)) for _ in range(6)]
    seen += [list(rng.choice(b, 30, replace=False)) for _ in range(6)]
    seen += [list(rng.choice(a, 30, replace=False)) for _ in range(6)]
    d = world.descriptors(seen)
    times = np.concatenate([np.arange(6), 20 + np.arange(6), 40 + np.arange(6)]).astype(float)
    return make_keyframes(times), d, np.arange(6), np.arange(6, 12), np.arange(12, 18)


def test_linked_sequences_give_their_frame_pairs_above_t_g():
    keyframes, d, a1, b, a2 = _two_passes()
    cfg = H(k_selection=2, sequence_threshold=0.5, frame_threshold=0.3)
    result = detect_loops("hierarchical", keyframes, d, LoopsConfig(hierarchical=cfg))
    topo = result.topology
    assert topo["k"] == 2
    assert [s["keyframes"] for s in topo["sequences"]] == [a1.tolist(), b.tolist(), a2.tolist()]
    assert [(e["a"], e["b"]) for e in topo["graph_edges"]] == [(0, 2)]
    g = d.global_descriptors
    expected = {(int(i), int(j)) for i in a1 for j in a2 if g[i] @ g[j] >= 0.3}
    assert len(expected) >= 20
    assert pairs(result) == expected
    for c in result.candidates:
        assert c.score == pytest.approx(float(g[c.i] @ g[c.j]), abs=1e-5)
        assert c.why["mode"] == "hierarchical" and c.why["sequences"] == (0, 2)
        assert c.why["clusters"] == (0, 0) and c.why["sequence_similarity"] >= 0.5
    assert [c.score for c in result.candidates] == sorted((c.score for c in result.candidates), reverse=True)
    json.dumps(topo)


def test_a_pair_reached_through_several_links_is_kept_once_with_its_best_score():
    g = np.eye(4, dtype=np.float32)
    g[3] = g[0]
    table = keyframe_table(make_keyframes([0.0, 1.0, 50.0, 51.0]),
                           FakeDescriptors("vlad", g, [], [], None, [], None), [])
    seqs = hier.Sequences([np.array([0, 1]), np.array([2, 3]), np.array([0]), np.array([3])],
                          np.zeros(4, int), np.array([0.0, 50, 0, 51]), np.array([1.0, 51, 0, 51]))
    edges = [(0, 1, 0.6), (2, 3, 0.9)]
    row_i, row_j, score, edge = hier.frame_pairs(edges, seqs, table, threshold=0.5, temporal_window_s=10)
    assert list(zip(row_i.tolist(), row_j.tolist())) == [(0, 3)]
    assert score.tolist() == [1.0] and edge.tolist() == [0]
    assert len(hier.frame_pairs(edges, seqs, table, 0.5, temporal_window_s=100)[0]) == 0
    # Spans 49 s apart: with a 49.5 s window each pair is judged by its own times (51 s apart).
    assert hier.frame_pairs(edges, seqs, table, 0.5, temporal_window_s=49.5)[0].tolist() == [0]
    assert len(hier.frame_pairs(edges, seqs, table, 0.5, temporal_window_s=51)[0]) == 0


# --- the payoff: a revisit from the opposite direction ----------------------------------------

def _opposite_revisit(seed: int = 4):
    """A corridor walked forwards (keyframes 0-11), a room (12-23), the corridor walked back
    (24-35), one keyframe a second.

    The corridor has 12 positions; each has 25 features visible from both directions and 3 seen
    only facing forwards (or backwards). A keyframe sees the 3 positions ahead of it. Walking
    forwards, each visible feature is detected with probability 0.6; walking back (the other
    viewpoint, other scale) only 0.35 of the shared features are re-detected, a different
    random third in every keyframe. So no single keyframe pair shares much (frame cosine stays
    below retrieval's 0.5), but over a whole pass the detections add up to nearly the same
    set of features: the two passes' SeqVLADs agree. Corridor and room each have a pool of
    generic features (wall texture, floor) shared by their own keyframes. The room holds a
    copy of an object at corridor position 4 (perceptual aliasing): its keyframes resemble the
    corridor keyframes that see it about as much as the revisit does.
    """
    world = FeatureWorld(seed)
    rng = np.random.default_rng(seed + 1)
    corridor_pool, room_pool = world.new(30), world.new(30)
    shared = [world.new(25) for _ in range(12)]
    front = [world.new(3) for _ in range(12)]
    back = [world.new(3) for _ in range(12)]
    room = [world.new(28) for _ in range(12)]
    copy = world.new(100)
    front[4] = front[4] + copy
    room[6] = room[6] + copy

    def detect_some(ids, p):
        return [i for i in ids if rng.random() < p]

    seen = []
    for p in range(12):
        ids = sum((detect_some(shared[s], 0.6) + detect_some(front[s], 0.6) for s in range(p, min(12, p + 3))), [])
        seen.append(ids + list(rng.choice(corridor_pool, 20, replace=False)))
    for r in range(12):
        ids = sum((detect_some(room[s], 0.6) for s in range(r, min(12, r + 3))), [])
        seen.append(ids + list(rng.choice(room_pool, 20, replace=False)))
    for p in reversed(range(12)):
        ids = sum((detect_some(shared[s], 0.35) + detect_some(back[s], 0.6) for s in range(max(0, p - 2), p + 1)), [])
        seen.append(ids + list(rng.choice(corridor_pool, 20, replace=False)))
    d = world.descriptors(seen)
    # Forward keyframe p sees positions p..p+2, backward keyframe 35 - q sees q-2..q.
    overlapping = {(p, 35 - q) for p in range(12) for q in range(12) if 0 <= q - p <= 4}
    return make_keyframes(np.arange(36, dtype=float)), d, overlapping


def _revisit_inside_one_run(seed: int = 5):
    """30 keyframes 0.2 s apart (the rendered walks' rate) that all look alike (one cluster: K is
    fixed at 1), each seeing 8 of the 12 features of its place: places 0-5 five keyframes each,
    except that keyframes 20-24 see place 0 again instead of place 4, 4 s after keyframes 0-4."""
    world = FeatureWorld(seed)
    rng = np.random.default_rng(seed)
    places = [world.new(12) for _ in range(6)]
    place_of = [k // 5 for k in range(30)]
    place_of[20:25] = [0] * 5
    seen = [list(rng.choice(places[p], 8, replace=False)) for p in place_of]
    return make_keyframes(np.arange(30) * 0.2), world.descriptors(seen)


def test_a_revisit_inside_one_long_run_is_found_only_at_the_finer_scale():
    keyframes, d = _revisit_inside_one_run()
    cfg = dict(k_selection=1, temporal_window_s=2.0)
    whole = detect_loops("hierarchical", keyframes, d, LoopsConfig(hierarchical=H(**cfg)))
    # One cluster, one run: the paper's graph has nothing to link the revisit to.
    assert len(whole.topology["sequences"]) == 1 and whole.candidates == []
    assert any("single sequence" in n for n in whole.notes)
    assert whole.topology["thresholds"]["sequence_finer"] is None
    finer = detect_loops("hierarchical", keyframes, d, LoopsConfig(hierarchical=H(**cfg, max_sequence_s=1.0)))
    seqs = finer.topology["sequences"]
    assert [s["finer"] for s in seqs] == [False] + [True] * (len(seqs) - 1)
    assert all(s["t_end"] - s["t_start"] <= 1.0 for s in seqs[1:])
    assert sorted(sum((s["keyframes"] for s in seqs[1:]), [])) == list(range(30))
    pairs = {(c.i, c.j) for c in finer.candidates}
    first, again = set(range(5)), set(range(20, 25))
    assert pairs and all(i in first and j in again for i, j in pairs)
    assert (0, 20) in pairs or (1, 21) in pairs
    for c in finer.candidates:  # a candidate names the finer link it came from, whose ends hold it
        a, b = c.why["sequences"]
        assert seqs[a]["finer"] and seqs[b]["finer"]
        assert c.i in seqs[a]["keyframes"] and c.j in seqs[b]["keyframes"]
    assert finer.topology["thresholds"]["sequence_finer"] == pytest.approx(0.5)
    json.dumps(finer.topology)
    # Keyframes a second apart: the parts still hold 5 keyframes each (longer than the limit).
    slow = make_keyframes(np.arange(30, dtype=float))
    slow_finer = detect_loops("hierarchical", slow, d, LoopsConfig(hierarchical=H(k_selection=1, max_sequence_s=1.0)))
    assert [len(s["keyframes"]) for s in slow_finer.topology["sequences"][1:]] == [5] * 6


def test_the_finer_scale_only_adds_candidates():
    keyframes, d, _ = clustered_descriptors(300, seed=4)
    base = detect_loops("hierarchical", keyframes, d, LoopsConfig(hierarchical=H()))
    both = detect_loops("hierarchical", keyframes, d, LoopsConfig(hierarchical=H(max_sequence_s=4.0)))
    old = {(c.i, c.j): (c.score, c.why) for c in base.candidates}
    new = {(c.i, c.j): (c.score, c.why) for c in both.candidates}
    assert old and set(old) <= set(new) and len(new) > len(old)
    # The whole runs' candidates are exactly the paper's (a pair both scales reach stays with the
    # whole runs' link, score and all); only the others are marked finer.
    assert all(new[p] == old[p] for p in old)
    assert all(new[p][1]["finer"] for p in set(new) - set(old))
    # The whole runs are as before, numbered first; the links among them too.
    n_whole = len(base.topology["sequences"])
    assert [s["keyframes"] for s in both.topology["sequences"][:n_whole]] == \
        [s["keyframes"] for s in base.topology["sequences"]]
    whole_links = [e for e in both.topology["graph_edges"] if e["a"] < n_whole and e["b"] < n_whole]
    assert whole_links == base.topology["graph_edges"]
    assert all(e["a"] >= n_whole and e["b"] >= n_whole for e in both.topology["graph_edges"][len(whole_links):])
    # With no run longer than the finer span there is no finer scale at all.
    same = detect_loops("hierarchical", keyframes, d, LoopsConfig(hierarchical=H(max_sequence_s=1000.0)))
    assert [(c.i, c.j, c.score, c.why) for c in same.candidates] == [(c.i, c.j, c.score, c.why) for c in base.candidates]
    assert not any(s["finer"] for s in same.topology["sequences"])


def test_opposite_direction_revisit_found_by_hierarchical_not_by_retrieval():
    keyframes, d, overlapping = _opposite_revisit()
    forward, room, backward = range(0, 12), range(12, 24), range(24, 36)
    g = d.global_descriptors
    # The constructed descriptors live on the scale these thresholds were set for (the shipped
    # defaults are calibrated on rendered VLADs, whose cosines are far smaller).
    cfg = LoopsConfig(
        retrieval=RetrievalConfig(top_k=1, similarity_threshold=0.5),
        hierarchical=H(sequence_threshold=0.5, frame_threshold=0.3),
    )
    # The construction does what it says: no frame pair of the two passes reaches retrieval's
    # threshold, while their SeqVLADs are far above t_s and the room's is far below.
    assert max(g[i] @ g[j] for i in forward for j in backward) < cfg.retrieval.similarity_threshold
    seq = {name: d.vlad.encode(np.concatenate([d.local_descriptors[k] for k in rows]))
           for name, rows in [("forward", forward), ("room", room), ("backward", backward)]}
    assert seq["forward"] @ seq["backward"] > cfg.hierarchical.sequence_threshold + 0.15
    assert seq["forward"] @ seq["room"] < cfg.hierarchical.sequence_threshold - 0.3

    retrieval = detect_loops("retrieval", keyframes, d, cfg)
    assert not {(i, j) for i, j in pairs(retrieval) if i in forward and j in backward}

    hierarchical = detect_loops("hierarchical", keyframes, d, cfg)
    found = pairs(hierarchical)
    assert len(found & overlapping) >= 5
    assert found <= overlapping  # every candidate is a real view overlap of the two passes

    # It is the sequence gate, not just a lower frame threshold: retrieval run at the
    # hierarchical frame threshold finds the revisit too, but also the aliased room keyframes,
    # which the hierarchical mode never proposes (room and corridor sequences are not linked).
    low = LoopsConfig(retrieval=RetrievalConfig(top_k=1, similarity_threshold=cfg.hierarchical.frame_threshold))
    low_pairs = pairs(detect_loops("retrieval", keyframes, d, low))
    assert low_pairs & overlapping
    assert {(i, j) for i, j in low_pairs if i in forward and j in room}
    assert not {(i, j) for i, j in found if i in room or j in room}


# --- retrieval ---------------------------------------------------------------------------------

def test_retrieval_respects_temporal_window_and_top_k():
    keyframes, d, place = clustered_descriptors(400, seed=1)
    g = d.global_descriptors
    times = np.array([kf.timestamp for kf in keyframes])
    for top_k in (1, 3):
        cfg = LoopsConfig(retrieval=RetrievalConfig(top_k=top_k, similarity_threshold=0.3, temporal_window_s=15))
        result = detect_loops("retrieval", keyframes, d, cfg)
        assert result.candidates
        per_query: dict[int, list] = {}
        for c in result.candidates:
            assert times[c.j] - times[c.i] > 15
            assert c.score >= 0.3 and c.score == pytest.approx(float(g[c.i] @ g[c.j]), abs=1e-5)
            per_query.setdefault(c.j, []).append(c)
        assert max(len(v) for v in per_query.values()) == top_k
        # The best earlier match outside the window is the one proposed with rank 1.
        for j, cands in list(per_query.items())[:50]:
            earlier = np.flatnonzero(times < times[j] - 15)
            best = earlier[np.argmax(g[earlier] @ g[j])]
            assert [c.i for c in cands if c.why["rank"] == 1] == [best]
        correct = np.mean([place[c.i] == place[c.j] for c in result.candidates])
        assert correct > 0.9


def test_retrieval_threshold_and_block_size_do_not_change_the_answer():
    keyframes, d, _ = clustered_descriptors(300, seed=2)
    big = detect_loops("retrieval", keyframes, d, LoopsConfig(retrieval=RetrievalConfig(block_size=1000)))
    small = detect_loops("retrieval", keyframes, d, LoopsConfig(retrieval=RetrievalConfig(block_size=7)))
    # The same candidates with the same scores; near-equal scores may come out in another order
    # (the blocks' products round differently: seen on an AVX2-only machine).
    a = {(c.i, c.j): c.score for c in big.candidates}
    b = {(c.i, c.j): c.score for c in small.candidates}
    assert a.keys() == b.keys() and len(a) == len(big.candidates) == len(small.candidates) > 0
    np.testing.assert_allclose([a[k] for k in sorted(a)], [b[k] for k in sorted(a)], atol=1e-6)
    none = detect_loops("retrieval", keyframes, d, LoopsConfig(retrieval=RetrievalConfig(similarity_threshold=1.0)))
    assert none.candidates == [] and any("no keyframe pair" in n for n in none.notes)


# --- bow ---------------------------------------------------------------------------------------

def test_bow_score_is_normalised_by_the_previous_keyframe():
    # Words: keyframe 0 and its neighbour 1 share a place; 2..5 elsewhere; 6 revisits 0 and 5
    # is its predecessor. Timestamps 5 s apart, window 12 s: 6 may match 0..3.
    words = [[0, 1, 2, 3, 4, 5], [0, 1, 2, 3, 6, 7], [10, 11, 12, 13], [14, 15, 16, 17],
             [18, 19, 20, 21], [0, 22, 23, 24], [0, 1, 2, 3, 4, 9]]
    bow = FakeBow(30)
    d = FakeDescriptors("bow", np.eye(7, 8, dtype=np.float32), [], [], None,
                        [np.array(w, np.int32) for w in words], bow)
    keyframes = make_keyframes(np.arange(7) * 5.0)
    cfg = BowLoopConfig(alpha=0.3, temporal_window_s=12.0, top_k=1, island_gap=None)
    result = detect_loops("bow", keyframes, d, LoopsConfig(bow=cfg))
    v = [bow.vector(np.array(w)) for w in words]
    s = bow.score(v[6], v[0])
    normaliser = bow.score(v[6], v[5])
    best = [c for c in result.candidates if c.j == 6]
    assert len(best) == 1 and best[0].i == 0
    assert best[0].score == pytest.approx(s / normaliser)
    assert best[0].why["raw_score"] == pytest.approx(s) and best[0].why["normaliser"] == pytest.approx(normaliser)
    assert best[0].score > 1.0  # 6 is more like 0 than like its own predecessor
    for c in result.candidates:
        assert keyframes[c.j].timestamp - keyframes[c.i].timestamp > 12.0
    # The sparse L1 score equals the vocabulary's own score for every pair.
    matrix = bow_mode.bow_matrix(d, np.arange(7))
    norms = np.asarray(matrix.sum(axis=1)).reshape(-1)
    scores = bow_mode.l1_scores(matrix.tocsc(), norms, matrix[6], 7)
    np.testing.assert_allclose(scores, [bow.score(v[6], v[k]) for k in range(7)], atol=1e-12)
    wide = detect_loops("bow", keyframes, d, LoopsConfig(bow=cfg.model_copy(update={"temporal_window_s": 40.0})))
    assert wide.candidates == []


def test_bow_islands_group_neighbouring_matches():
    assert bow_mode.islands(np.array([1, 2, 3, 9, 10]), np.array([0.5, 0.9, 0.4, 0.8, 0.7]), gap=1) == [
        (3, 4, pytest.approx(1.5), 3), (0, 2, pytest.approx(1.8), 1)][::-1]
    assert len(bow_mode.islands(np.array([1, 2, 3]), np.ones(3), gap=None)) == 3
    keyframes, d, place = clustered_descriptors(400, seed=3)
    result = detect_loops("bow", keyframes, d, LoopsConfig(hierarchical=H()))
    assert result.candidates
    assert max(np.bincount([c.j for c in result.candidates])) == 1  # top_k = 1 island per query
    assert np.mean([place[c.i] == place[c.j] for c in result.candidates]) > 0.9


# --- degenerate input --------------------------------------------------------------------------

@pytest.mark.parametrize("mode", sorted(LOOP_MODES))
@pytest.mark.parametrize("n", [0, 1])
def test_zero_or_one_keyframe(mode, n):
    keyframes, d, _ = clustered_descriptors(max(n, 1))
    if n == 0:
        keyframes, d = [], FakeDescriptors("vlad", np.zeros((0, 64), np.float32), [], [], d.vlad, [], d.bow)
    result = detect_loops(mode, keyframes, d, LoopsConfig(hierarchical=H()))
    assert result.candidates == [] and result.notes
    if mode == "hierarchical":
        json.dumps(result.topology)


def test_fewer_keyframes_than_k_min_gives_one_cluster():
    keyframes, d, _ = clustered_descriptors(4)
    result = detect_loops("hierarchical", keyframes, d, LoopsConfig(hierarchical=H(k_min=5, k_max=9)))
    assert result.topology["k"] == 1 and result.topology["clusters"] == [[0, 1, 2, 3]]
    assert any("fewer than k_min" in n for n in result.notes)


def test_identical_descriptors_collapse_to_one_cluster():
    world = FeatureWorld(5)
    feats = world.new(20)
    d = world.descriptors([feats] * 30)
    d.global_descriptors[:] = d.global_descriptors[0]
    keyframes = make_keyframes(np.arange(30) * 1.0)
    result = detect_loops("hierarchical", keyframes, d, LoopsConfig(hierarchical=H()))
    assert result.topology["k"] == 1
    assert any("identical" in n for n in result.notes)
    assert any("single sequence" in n for n in result.notes)
    assert result.candidates == []


def test_nan_descriptors_are_left_out_with_a_note():
    keyframes, d, *_ = _two_passes()
    clean = detect_loops("hierarchical", keyframes, d, LoopsConfig(hierarchical=H(k_selection=2)))
    d.global_descriptors[[3, 14]] = np.nan
    for mode in LOOP_MODES:
        result = detect_loops(mode, keyframes, d, LoopsConfig(hierarchical=H(k_selection=2)))
        if mode != "none":
            assert any("non-finite" in n and "3, 14" in n for n in result.notes)
        assert all(3 not in (c.i, c.j) and 14 not in (c.i, c.j) for c in result.candidates)
        assert all(np.isfinite(c.score) for c in result.candidates)
    result = detect_loops("hierarchical", keyframes, d, LoopsConfig(hierarchical=H(k_selection=2)))
    assert pairs(result) == {p for p in pairs(clean) if 3 not in p and 14 not in p}
    assert pairs(result)


def test_no_candidates_gives_a_note():
    keyframes, d, *_ = _two_passes()
    cfg = LoopsConfig(hierarchical=H(k_selection=2, sequence_threshold=0.99))
    result = detect_loops("hierarchical", keyframes, d, cfg)
    assert result.candidates == [] and any("no sequence pair reaches" in n for n in result.notes)
    cfg = LoopsConfig(hierarchical=H(k_selection=2, frame_threshold=0.99))
    result = detect_loops("hierarchical", keyframes, d, cfg)
    assert result.candidates == [] and any("no frame pair reaches" in n for n in result.notes)


def test_descriptors_of_other_keyframes_raise():
    keyframes, d, _ = clustered_descriptors(20)
    for mode in ("retrieval", "bow", "hierarchical"):
        with pytest.raises(SlamError, match="descriptor cache"):
            detect_loops(mode, keyframes[:10], d, LoopsConfig(hierarchical=H()))


def test_percentile_thresholds_raise_but_never_lower_the_absolute_ones():
    keyframes, d, _ = clustered_descriptors(500, seed=6)
    base = detect_loops("hierarchical", keyframes, d, LoopsConfig(hierarchical=H()))
    cfg = H(sequence_percentile=99.0, frame_percentile=99.0)
    strict = detect_loops("hierarchical", keyframes, d, LoopsConfig(hierarchical=cfg))
    t0, t1 = base.topology["thresholds"], strict.topology["thresholds"]
    assert t1["sequence"] > t0["sequence"] and t1["frame"] > t0["frame"]
    assert pairs(strict) < pairs(base)
    # The 0th percentile is the least similar pair, far below the absolute thresholds here.
    loose = H(sequence_percentile=0.0, frame_percentile=0.0)
    same = detect_loops("hierarchical", keyframes, d, LoopsConfig(hierarchical=loose))
    assert same.topology["thresholds"] == t0 and pairs(same) == pairs(base)


# --- determinism, registry, config, picture, scale ----------------------------------------------

def test_every_mode_is_deterministic():
    keyframes, d, _ = clustered_descriptors(500, seed=7)
    for mode in LOOP_MODES:
        a = detect_loops(mode, keyframes, d, LoopsConfig(hierarchical=H()))
        b = detect_loops(mode, keyframes, d, LoopsConfig(hierarchical=H()))
        assert [(c.i, c.j, c.score, c.why) for c in a.candidates] == [(c.i, c.j, c.score, c.why) for c in b.candidates]
        assert a.topology == b.topology
        assert all(c.i < c.j for c in a.candidates)
    other = detect_loops("hierarchical", keyframes, d, LoopsConfig(hierarchical=H(seed=1)))
    assert other.topology["k"] >= 1  # another seed runs too (its clusters may differ)


def test_hierarchical_candidates_come_ranked_as_detect_loops_orders_them():
    """The detector returns its candidates best first, ties by (i, j), and says so, so that
    detect_loops does not sort a million of them again; many equal scores here."""
    keyframes, d, _ = clustered_descriptors(400, seed=12)
    g = d.global_descriptors.copy()
    g[1::2] = g[0::2]  # keyframes 2k and 2k+1 alike: pairs tie in twos and fours
    d.global_descriptors = g
    # Ids in another order than time, so that ties are not already in row order.
    ids = np.random.default_rng(0).permutation(len(keyframes)) + 1000
    keyframes = [dataclasses.replace(kf, id=int(i)) for kf, i in zip(keyframes, ids)]
    out = hier.detect(keyframes, d, H())
    assert out.ranked and len(out.candidates) > 100
    scores = [c.score for c in out.candidates]
    assert len(set(scores)) < 0.6 * len(scores)
    key = lambda c: (-c.score, c.i, c.j)  # noqa: E731
    assert [key(c) for c in out.candidates] == sorted(key(c) for c in out.candidates)
    result = detect_loops("hierarchical", keyframes, d, LoopsConfig(hierarchical=H()))
    assert [(c.i, c.j) for c in result.candidates] == [(c.i, c.j) for c in out.candidates]


def test_topology_is_plain_json():
    keyframes, d, _ = clustered_descriptors(300, seed=8)
    topo = detect_loops("hierarchical", keyframes, d, LoopsConfig(hierarchical=H())).topology
    assert json.loads(json.dumps(topo)) == json.loads(json.dumps(topo, default=lambda o: pytest.fail(repr(o))))
    assert set(topo) >= {"k", "k_selection", "inertia", "k_range", "clusters", "sequences", "graph_edges", "thresholds"}
    assert sorted(i for c in topo["clusters"] for i in c) == list(range(300))
    assert sorted(i for s in topo["sequences"] for i in s["keyframes"]) == list(range(300))
    assert len(topo["inertia"]) == len(topo["k_range"]) and topo["k"] in topo["k_range"]
    assert topo["graph_edges"] and {"a", "b", "similarity"} == set(topo["graph_edges"][0])


def test_registry_resolves_every_mode_and_rejects_unknown_ones():
    keyframes, d, _ = clustered_descriptors(200, seed=9)
    for name, entry in LOOP_MODES.items():
        assert entry.name == name
        assert entry.config_field is None or hasattr(LoopsConfig(hierarchical=H()), entry.config_field)
        result = detect_loops(name, keyframes, d, LoopsConfig(hierarchical=H()))
        assert isinstance(result, DetectionResult) and result.mode == name and result.seconds >= 0
    assert detect_loops("none", keyframes, d, LoopsConfig(hierarchical=H())).candidates == []
    with pytest.raises(SlamError, match="known modes: none, retrieval, bow, hierarchical"):
        detect_loops("hierachical", keyframes, d, LoopsConfig(hierarchical=H()))


def test_loops_config_is_closed_and_round_trips(tmp_path):
    config = load_config(None, ["loops.mode=retrieval", "loops.hierarchical.k_selection=4",
                                "loops.retrieval.top_k=3"])
    assert config.loops.mode == "retrieval" and config.loops.hierarchical.k_selection == 4
    path = tmp_path / "c.yaml"
    path.write_text(dump_config(config))
    assert load_config(path) == config
    # process closes loops with the paper's detector unless told otherwise (issue 9).
    assert yaml.safe_load(dump_config(SlamConfig()))["loops"]["mode"] == "hierarchical"
    for bad, fragment in [("loops.mode=foo", "unknown loop mode"), ("loops.bow.alfa=1", "unknown key"),
                          ("loops.hierarchical.k_min=50", "k_max"), ("loops.hierarchical.k_selection=knee", "k_selection")]:
        with pytest.raises(ConfigError, match=fragment):
            load_config(None, [bad])


def test_plot_topology_writes_a_png(tmp_path):
    keyframes, d, place = clustered_descriptors(300, seed=10)
    topo = detect_loops("hierarchical", keyframes, d, LoopsConfig(hierarchical=H())).topology
    rng = np.random.default_rng(0)
    positions = np.column_stack([np.cos(place), rng.normal(0, 0.01, 300), np.sin(place)]) * 3
    out = hier.plot_topology(positions, topo, tmp_path / "topology.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 5000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["topology.png"]
    with pytest.raises(ValueError):
        hier.plot_topology(positions[:10], topo, tmp_path / "bad.png")


@pytest.mark.parametrize("max_sequence_s", [None, 6.0])
def test_scaling_smoke_2000_keyframes(max_sequence_s):
    keyframes, d, place = clustered_descriptors(2000, seed=11)
    result = detect_loops("hierarchical", keyframes, d, LoopsConfig(hierarchical=H(max_sequence_s=max_sequence_s)))
    assert result.candidates and result.topology["k"] >= 2
    assert len([q for q in result.topology["sequences"] if not q["finer"]]) < 2000 / 3
    assert np.mean([place[c.i] == place[c.j] for c in result.candidates]) > 0.9

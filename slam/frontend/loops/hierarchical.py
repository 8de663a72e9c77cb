"""Mode ``hierarchical``: the paper's hierarchical unsupervised topological loop detection.

Five steps, each a function below:

1. :func:`cluster_keyframes` — KMeans (k-means++, seeded) over the keyframe global
   descriptors, K chosen over k_min..k_max by the elbow of the inertia curve
   (:func:`elbow_k`, the "kneedle" point), by the best silhouette, or fixed.
2. :func:`split_runs` / :func:`build_sequences` — every cluster is split into sequences,
   maximal runs of temporally consecutive keyframes allowing ``max_gap`` keyframes of other
   clusters in between; variable length; optionally cut into fixed-length chunks
   (:func:`cut_fixed`, the paper's ablation) and short ones dropped. With
   ``max_sequence_s`` steps 2-4 run at a second, finer scale too (:func:`_sequence_scales`):
   runs longer than that are also cut into equal-time parts (:func:`cut_long`) with their own
   sequence graph, so a place that one part of a long run shares with another run, or that a
   long run revisits itself, is linked.
3. :func:`sequence_descriptors` — one descriptor per sequence: SeqVLAD (one VLAD over all
   local features of the sequence), or the L2-normalised mean of its frames' global
   descriptors; optionally PCA (:func:`reduce_pca`).
4. :func:`sequence_graph` — sequences are linked when their descriptor cosine is >= t_s,
   within and across clusters, unless their time spans are closer than the temporal window.
5. :func:`frame_pairs` — inside every linked sequence pair, all frame pairs with global
   cosine >= t_g outside the temporal window become candidates; a pair reached through
   several links is kept once, with its highest score.

Thresholds (defaults, for L2-normalised descriptors, cosine = dot):
t_g = ``frame_threshold`` = 0.3 is deliberately lower than retrieval's 0.5: a frame pair here
is only looked at because the two sequences around it were already linked, so a modest frame
similarity (a revisit from another direction, a partial view) is enough, and verification
decides. t_s = ``sequence_threshold`` = 0.5: a SeqVLAD sums the residuals of every feature seen
along the sequence, so per-frame detection noise averages out and two passes through the same
place score higher than any of their single frame pairs, while unrelated places do not gain.
How they were set: on VLADs made from constructed local features (tests/test_loops.py, a real
VLAD encoder: residuals to trained centres, signed square root, L2), unrelated sequences score
below 0.15, sequence pairs of a revisit 0.5-0.8 (short sequences at the low end), and the frame
pairs of an opposite-direction revisit 0.3-0.5, their aliased look-alikes 0.3-0.36; 0.5 / 0.3
separate those. They are not yet calibrated on the project's real descriptors. Absolute
thresholds move with the descriptor (vlad, cnn-gem, PCA or not) and, for SeqVLAD, with
sequence length (a VLAD vocabulary whose centres are not the data's means gives every long
sequence the same offset, so unrelated long sequences drift together), so both can be raised
relatively: ``sequence_percentile`` / ``frame_percentile`` set the threshold to max(absolute
value, that percentile of the cosines of temporally separated pairs), the frame one estimated
on a seeded sample of pairs so nothing quadratic is built.

Cost: KMeans on a bounded sample for the K range, then one fit (MiniBatchKMeans above
``minibatch_above`` keyframes); sequences O(K); the sequence graph is S x S in blocks, S the
number of sequences (much smaller than K when clusters are temporally coherent); frame pairs
only inside linked sequences. No K x K keyframe matrix is ever built.

Degenerate input never raises: 0 or 1 keyframe, fewer keyframes than k_min (one cluster),
identical descriptors (K = 1), non-finite descriptors (rows left out, see
``common.keyframe_table``), a single sequence, no links — each gives a note in the result.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from slam.frontend.loops.common import DetectorOutput, KeyframeTable, block_rows, gc_paused, keyframe_table
from slam.types import Keyframe, LoopCandidate

if TYPE_CHECKING:
    from slam.config import HierarchicalConfig

log = logging.getLogger(__name__)

# Random pairs drawn to estimate a percentile threshold.
_PERCENTILE_SAMPLE = 200_000
_DOT_CHUNK = 1024  # pairs per chunk of percentile_threshold's dot products
# sequence_graph's first pass bounds the link cap from below by this much less than each
# sequence's max_links-th best cosine (float32 products of the same pair in two blocks differ
# by ~1e-7), so no edge the cap keeps is left out.
_FLOOR_MARGIN = 1e-4
# ... and runs only for graphs of more sequences than this (a few hundred thousand edges at most
# below it, which _link_cap ranks in well under a second; above it a second pass of products).
_FLOOR_PASS_ABOVE = 2000
# Similarity cells (sequences squared) up to which the sequence graph's first-pass blocks are
# kept for its second pass: ~6 bytes a cell (the cosines, the two masks), so ~240 MB at most.
_GRAPH_CACHE_CELLS = 40_000_000
# The finer scale's parts hold at least this many keyframes (cut_long's min_keyframes): a 2 s part
# is ~10 keyframes on the rendered walks (5 a second), 2 where keyframes come once a second.
_MIN_PART_KEYFRAMES = 5


# --- step 1: clusters ----------------------------------------------------------------------

def elbow_k(ks: Sequence[int], inertia: Sequence[float]) -> int:
    """The elbow of an inertia curve (the "kneedle" point).

    Both axes are normalised to [0, 1]; the elbow is the K whose normalised point lies
    farthest from the straight line joining the curve's first and last points. Returns
    ``ks[0]`` when the curve has fewer than 3 points or is a straight line (no elbow).
    """
    ks = np.asarray(ks, dtype=np.float64)
    y = np.asarray(inertia, dtype=np.float64)
    if len(ks) < 3 or np.ptp(y) <= 0 or np.ptp(ks) <= 0:
        return int(ks[0])
    x = (ks - ks[0]) / (ks[-1] - ks[0])
    y = (y - y.min()) / np.ptp(y)
    start, end = np.array([x[0], y[0]]), np.array([x[-1], y[-1]])
    direction = (end - start) / np.linalg.norm(end - start)
    rel = np.stack([x, y], axis=1) - start
    distance = np.abs(rel[:, 0] * direction[1] - rel[:, 1] * direction[0])
    if distance.max() < 1e-9:
        return int(ks[0])
    return int(ks[int(np.argmax(distance))])


@dataclass
class Clustering:
    """Step 1's result. labels: (n,) int cluster of each input row (numbered by first
    appearance in time); k: number of clusters; k_range: the K values tried; inertia: KMeans
    inertia per K of k_range (on ``sample_size`` rows); selection: how K was chosen."""

    labels: np.ndarray
    k: int
    k_range: list[int]
    inertia: list[float]
    selection: str
    sample_size: int
    notes: list[str] = field(default_factory=list)


def _kmeans(x: np.ndarray, k: int, config: HierarchicalConfig, minibatch: bool = False, n_init: int | None = None):
    """A seeded k-means++ fit on one thread.

    One thread because KMeans' OpenMP threads spin-wait: on this 2-core machine shared with
    other jobs (load 12) a 2000 x 64 fit took 1.8 s threaded and 0.15 s on one thread; one
    thread also keeps the result independent of the core count.
    """
    from sklearn.cluster import KMeans, MiniBatchKMeans
    from sklearn.exceptions import ConvergenceWarning
    from threadpoolctl import threadpool_limits

    n_init = config.kmeans_n_init if n_init is None else n_init

    if minibatch:
        model = MiniBatchKMeans(n_clusters=k, init="k-means++", n_init=n_init,
                                random_state=config.seed, batch_size=4096)
    else:
        model = KMeans(n_clusters=k, init="k-means++", n_init=n_init, random_state=config.seed)
    with warnings.catch_warnings(), threadpool_limits(limits=1):
        # Fewer distinct points than k: KMeans warns and returns duplicate centres; the
        # caller counts the clusters actually used.
        warnings.simplefilter("ignore", ConvergenceWarning)
        model.fit(x)
    return model


def _n_distinct(x: np.ndarray, cap: int) -> int:
    """Number of distinct rows of x, counted exactly up to ``cap``."""
    rows = np.ascontiguousarray(x).view(np.dtype((np.void, x.dtype.itemsize * x.shape[1])))
    return int(min(len(np.unique(rows.reshape(-1))), cap))


def cluster_keyframes(x: np.ndarray, config: HierarchicalConfig) -> Clustering:
    """Step 1: KMeans over global descriptors x (n, D) float32, K chosen per config.

    K range = k_min..min(k_max, distinct rows of x). 'elbow' fits every K of the range (one
    k-means++ start each) on a seeded sample of at most ``selection_sample`` rows and takes
    :func:`elbow_k` of the inertia curve; 'silhouette' takes the K of best mean silhouette (sampled, seeded) on the
    same fits; an int is used as K. The chosen K is then fitted on all rows. Labels are
    renumbered by first appearance in row order, so they do not depend on KMeans' numbering.
    """
    n = len(x)
    notes: list[str] = []
    if n == 0:
        return Clustering(np.zeros(0, dtype=np.int64), 0, [], [], "none", 0, ["no keyframes to cluster"])
    distinct = _n_distinct(x, max(config.k_max, 2))
    fixed = config.k_selection if isinstance(config.k_selection, int) else None
    if n < config.k_min and fixed is None:
        notes.append(f"{n} keyframe(s), fewer than k_min={config.k_min}: one cluster")
        return Clustering(np.zeros(n, dtype=np.int64), 1, [1], [_inertia_one(x)], "too few keyframes", n, notes)
    if distinct == 1:
        notes.append("all global descriptors are identical: K = 1 (KMeans cannot split them)")
        return Clustering(np.zeros(n, dtype=np.int64), 1, [1], [0.0], "identical descriptors", n, notes)
    if fixed is not None:
        k = min(fixed, distinct)
        if k < fixed:
            notes.append(f"fixed K={fixed} capped to {k}, the number of distinct descriptors")
        if k > 1:
            model = _kmeans(x, k, config, minibatch=n > config.minibatch_above)
            labels, inertia = model.labels_, float(model.inertia_)
        else:
            labels, inertia = np.zeros(n, dtype=np.int64), _inertia_one(x)
        return _finish(labels, [k], [inertia], f"fixed {fixed}", n, notes)
    k_hi = min(config.k_max, distinct)
    k_lo = min(config.k_min, k_hi)
    if k_hi < config.k_max:
        notes.append(f"K range capped to {k_lo}..{k_hi} by the number of distinct descriptors")
    ks = list(range(k_lo, k_hi + 1))
    rng = np.random.default_rng(config.seed)
    sample = np.sort(rng.choice(n, config.selection_sample, replace=False)) if n > config.selection_sample else np.arange(n)
    xs = x[sample]
    # One k-means++ start per K for the curve (its shape is what counts); restarts for the final fit.
    fits = {k: (_kmeans(xs, k, config, n_init=1) if k > 1 else None) for k in ks}
    inertia = [float(fits[k].inertia_) if k > 1 else _inertia_one(xs) for k in ks]
    if config.k_selection == "silhouette":
        k = _best_silhouette(xs, ks, fits, config, notes)
    else:
        k = elbow_k(ks, inertia)
        if len(ks) < 3:
            notes.append(f"K range {ks} too short for an elbow: K = {k}")
    if k == 1:
        labels = np.zeros(n, dtype=np.int64)
    else:
        labels = _kmeans(x, k, config, minibatch=n > config.minibatch_above).labels_
    return _finish(labels, ks, inertia, str(config.k_selection), len(sample), notes)


def _inertia_one(x: np.ndarray) -> float:
    return float(((x - x.mean(axis=0)) ** 2).sum()) if len(x) else 0.0


def _best_silhouette(xs, ks, fits, config, notes) -> int:
    from sklearn.metrics import silhouette_score

    scores = {}
    for k in ks:
        if k < 2 or len(np.unique(fits[k].labels_)) < 2 or k >= len(xs):
            continue
        scores[k] = silhouette_score(xs, fits[k].labels_, sample_size=min(len(xs), 2000),
                                     random_state=config.seed)
    if not scores:
        notes.append("silhouette undefined for this K range: K = 1")
        return 1
    return max(scores, key=lambda k: (scores[k], -k))


def _finish(labels, ks, inertia, selection, sample_size, notes) -> Clustering:
    labels = np.asarray(labels, dtype=np.int64)
    _, first = np.unique(labels, return_index=True)
    renumber = {int(labels[f]): new for new, f in enumerate(sorted(first))}
    labels = np.array([renumber[int(v)] for v in labels], dtype=np.int64)
    k = len(renumber)
    return Clustering(labels, k, list(ks), list(inertia), selection, sample_size, notes)


# --- step 2: sequences ---------------------------------------------------------------------

def split_runs(positions: Sequence[int], max_gap: int) -> list[list[int]]:
    """Split sorted time positions into maximal runs.

    Two consecutive positions stay in one run when at most ``max_gap`` positions are missing
    between them (difference <= max_gap + 1). [0, 1, 2, 5, 6, 9] with max_gap 1 ->
    [[0, 1, 2], [5, 6], [9]]; with max_gap 2 -> one run.
    """
    positions = np.asarray(positions, dtype=np.int64)
    if len(positions) == 0:
        return []
    breaks = np.flatnonzero(np.diff(positions) > max_gap + 1) + 1
    return [chunk.tolist() for chunk in np.split(positions, breaks)]


def cut_long(runs: list[list[int]], times: dict[int, float], max_span_s: float,
             min_keyframes: int = 1) -> list[list[int]]:
    """Cut every run whose keyframes span more than ``max_span_s`` seconds into the fewest parts
    of equal time span no longer than that (``times``: position -> timestamp); the parts keep
    their variable keyframe counts. A run of 17 s with 10 s -> two runs of ~8.5 s each. Never
    into more parts than ``min_keyframes`` per part allows (then parts are longer than
    ``max_span_s``): where keyframes come slowly, a part of a few seconds would be a frame or two,
    which the frame pairs already are, and their number would make the graph quadratic."""
    out = []
    for run in runs:
        t = np.array([times[p] for p in run], dtype=np.float64)
        span = float(t[-1] - t[0]) if len(t) else 0.0
        parts = int(np.ceil(span / max_span_s)) if span > max_span_s else 1
        parts = max(1, min(parts, len(run) // max(min_keyframes, 1)))
        if parts == 1:
            out.append(run)
            continue
        part = np.minimum(((t - t[0]) / span * parts).astype(np.int64), parts - 1)
        out.extend([p for p, k in zip(run, part) if k == q] for q in range(parts) if np.any(part == q))
    return out


def cut_fixed(runs: list[list[int]], length: int) -> list[list[int]]:
    """Cut every run into consecutive chunks of ``length`` items (the last chunk may be shorter)."""
    return [run[s:s + length] for run in runs for s in range(0, len(run), length)]


@dataclass
class Sequences:
    """Step 2's result, sequences numbered by start time. rows: per sequence, its input rows
    in time order; cluster: (S,) cluster of each; t_start/t_end: (S,) time span (s); finer: (S,)
    bool, True for the sequences of the finer scale (``max_sequence_s``), numbered after the
    whole runs'."""

    rows: list[np.ndarray]
    cluster: np.ndarray
    t_start: np.ndarray
    t_end: np.ndarray
    finer: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.finer is None:
            self.finer = np.zeros(len(self.rows), dtype=bool)

    def __len__(self) -> int:
        return len(self.rows)


def build_sequences(table: KeyframeTable, rows: np.ndarray, labels: np.ndarray,
                    config: HierarchicalConfig, notes: list[str], max_span_s: float | None = None) -> Sequences:
    """Step 2: split each cluster into sequences.

    rows: (n,) input rows that were clustered, labels: (n,) their clusters. Gaps are counted in
    keyframes of the whole time-ordered keyframe list (a keyframe left out for a bad
    descriptor counts as a gap). ``max_span_s``: runs spanning more are cut into equal-time parts
    (:func:`cut_long`, the finer scale of ``max_sequence_s``). ``sequence_descriptor == 'fixed'``
    cuts every run into chunks of ``fixed_length``; sequences shorter than ``min_length`` are
    dropped (noted).
    """
    found = []
    for c in np.unique(labels):
        members = rows[labels == c]
        members = members[np.argsort(table.rank[members], kind="stable")]
        by_rank = {int(table.rank[m]): int(m) for m in members}
        runs = split_runs(sorted(by_rank), config.max_gap)
        if max_span_s is not None:
            runs = cut_long(runs, {p: float(table.timestamps[by_rank[p]]) for p in by_rank}, max_span_s,
                            _MIN_PART_KEYFRAMES)
        if config.sequence_descriptor == "fixed":
            runs = cut_fixed(runs, config.fixed_length)
        found.extend((int(c), np.array([by_rank[p] for p in run], dtype=np.int64)) for run in runs)
    dropped = sum(1 for _, r in found if len(r) < config.min_length)
    if dropped:
        notes.append(f"{dropped} sequence(s) shorter than min_length={config.min_length} dropped")
    found = [(c, r) for c, r in found if len(r) >= config.min_length]
    found.sort(key=lambda cr: (table.rank[cr[1][0]], cr[0]))
    return Sequences(
        rows=[r for _, r in found],
        cluster=np.array([c for c, _ in found], dtype=np.int64),
        t_start=np.array([table.timestamps[r].min() for _, r in found], dtype=np.float64),
        t_end=np.array([table.timestamps[r].max() for _, r in found], dtype=np.float64),
    )


# --- step 3: sequence descriptors ----------------------------------------------------------

def sequence_descriptors(sequences: Sequences, descriptors: Any, global_descriptors: np.ndarray,
                         method: str, notes: list[str]) -> np.ndarray:
    """Step 3: (S, D_seq) float32 descriptor per sequence, rows L2-normalised.

    'seqvlad' and 'fixed': ``descriptors.vlad.encode(concatenated local features of the
    sequence's keyframes)``, the VLAD of every local feature seen along the sequence, whatever
    its length (``vlad.encode_set(frames)``, the same without the copy, when the encoder has it). 'mean': the mean of the frames' global descriptors (rows of
    ``global_descriptors``), L2-normalised. A sequence without local features (or whose VLAD
    is not finite) gets a zero descriptor and is never linked (noted).
    """
    if len(sequences) == 0:
        return np.zeros((0, global_descriptors.shape[1]), dtype=np.float32)
    if method == "mean":
        out = np.stack([global_descriptors[r].mean(axis=0) for r in sequences.rows]).astype(np.float32)
    else:
        local = descriptors.local_descriptors
        # VladEncoder.encode_set(frames) == encode(concatenation), without the copy; plain
        # encoders (any object with .encode) get the concatenation.
        encode_set = getattr(descriptors.vlad, "encode_set", None)
        encoded = []
        for r in sequences.rows:
            parts = [np.asarray(local[i], dtype=np.float32).reshape(-1, 128) for i in r]
            v = encode_set(parts) if encode_set is not None else descriptors.vlad.encode(np.concatenate(parts, axis=0))
            encoded.append(np.asarray(v, dtype=np.float32).reshape(-1))
        out = np.stack(encoded)
    bad = ~np.isfinite(out).all(axis=1)
    out[bad] = 0.0
    norms = np.linalg.norm(out, axis=1)
    zero = norms <= 0
    out[~zero] /= norms[~zero, None]
    if zero.any():
        notes.append(f"{int(zero.sum())} sequence(s) have an empty descriptor (no local features) and are never linked")
    return out


def reduce_pca(x: np.ndarray, dim: int, seed: int, notes: list[str]) -> np.ndarray:
    """PCA (seeded, centred) of sequence descriptors x (S, D) to min(dim, S, D) dims, rows
    re-normalised. Skipped (noted) with fewer than 2 sequences."""
    from sklearn.decomposition import PCA

    if len(x) < 2:
        notes.append("PCA skipped: fewer than 2 sequences")
        return x
    n_components = min(dim, len(x), x.shape[1])
    reduced = PCA(n_components=n_components, random_state=seed).fit_transform(x).astype(np.float32)
    norms = np.linalg.norm(reduced, axis=1)
    reduced[norms > 0] /= norms[norms > 0, None]
    return reduced


# --- step 4: sequence graph ----------------------------------------------------------------

def time_gap(start_a, end_a, start_b, end_b):
    """Seconds between two time spans (0 when they overlap); works on arrays."""
    return np.maximum(0.0, np.maximum(start_b - end_a, start_a - end_b))


def sequence_graph(desc: np.ndarray, sequences: Sequences, threshold: float,
                   temporal_window_s: float, max_links: int | None = None) -> list[tuple[int, int, float]]:
    """Step 4: edges (a, b, cosine) with a < b, for every sequence pair whose descriptor
    cosine is >= threshold and whose time spans are more than ``temporal_window_s`` apart
    (temporally adjacent or overlapping sequences are one passage, not a loop). Within and
    across clusters alike. Computed in blocks of rows, so memory is bounded.

    max_links: if set, an edge survives only if it is among the ``max_links`` most similar
    edges of at least one of its two sequences (a mutual-or kNN graph), so the number of edges
    grows linearly with the number of sequences even when a relative threshold admits a fixed
    fraction of all pairs.
    """
    s = len(desc)
    step = block_rows(s, s)

    def blocks():
        for start in range(0, s, step):
            stop = min(s, start + step)
            sims = desc[start:stop] @ desc.T
            a = np.arange(start, stop)[:, None]
            b = np.arange(s)[None, :]
            gap = time_gap(sequences.t_start[a], sequences.t_end[a], sequences.t_start[b], sequences.t_end[b])
            yield start, stop, sims, (b != a) & (sims >= threshold) & (gap > temporal_window_s), b > a

    floor = None
    listed = blocks()
    if max_links is not None and s > max(max_links, _FLOOR_PASS_ABOVE):
        # First pass: each sequence's max_links-th best similarity over all its partners. An edge
        # below that at both its ends cannot survive the cap (_link_cap), so it is never listed:
        # at 20 000 keyframes the finer scale has millions of edges above the threshold. Where
        # the blocks fit in _GRAPH_CACHE_CELLS they are kept for the second pass, not recomputed
        # (the same products, so the same edges to the bit).
        floor = np.full(s, -np.inf)
        keep_blocks = s * s <= _GRAPH_CACHE_CELLS
        kept = []
        for block in listed:
            start, stop, sims, ok, _ = block
            masked = np.where(ok, sims, -np.inf)
            floor[start:stop] = -np.partition(-masked, max_links - 1, axis=1)[:, max_links - 1]
            if keep_blocks:
                kept.append(block)
        floor -= _FLOOR_MARGIN  # the same cosine from the other sequence's row may differ in its last bits
        listed = kept if keep_blocks else blocks()
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    for start, stop, sims, ok, upper in listed:
        keep = ok & upper
        if floor is not None:
            keep &= sims >= np.minimum(floor[start:stop, None], floor[None, :])
        ra, cb = np.nonzero(keep)
        parts.append(((start + ra).astype(np.int64), cb.astype(np.int64), sims[ra, cb]))
    if not parts or not sum(len(p[0]) for p in parts):
        return []
    ea, eb, es = (np.concatenate(x) for x in zip(*parts))  # row-major: a, then b, ascending
    if max_links is not None:
        kept = _link_cap(ea, eb, es, max_links)
        ea, eb, es = ea[kept], eb[kept], es[kept]
    return list(zip(ea.tolist(), eb.tolist(), es.astype(np.float64).tolist()))


def _link_cap(ea: np.ndarray, eb: np.ndarray, sims: np.ndarray, max_links: int) -> np.ndarray:
    """Which edges survive the ``max_links`` cap: taken best first (ties in edge order), an edge
    is kept while either end has fewer than ``max_links`` kept edges. That greedy keeps exactly
    the edges among the first ``max_links`` of either end's edges in that order (while an end has
    room every edge of it is kept, and once it has ``max_links`` it never has room again), so it is
    computed here by ranking each end's edges, without a loop over the edges. Leaving out edges
    below both ends' max_links-th best (sequence_graph's first pass) changes nothing: they come
    after every edge they could rank against."""
    n = len(ea)
    order = np.argsort(-sims, kind="stable")
    position = np.empty(n, dtype=np.int64)
    position[order] = np.arange(n)
    node = np.concatenate([ea, eb])
    edge = np.concatenate([np.arange(n), np.arange(n)])
    by_node = np.lexsort((position[edge], node))
    sorted_node = node[by_node]
    rank = np.arange(2 * n) - np.searchsorted(sorted_node, sorted_node, side="left")
    keep = np.zeros(n, dtype=bool)
    keep[edge[by_node[rank < max_links]]] = True
    return keep


# --- step 5: frame pairs -------------------------------------------------------------------

def frame_pairs(edges: list[tuple[int, int, float]], sequences: Sequences, table: KeyframeTable,
                threshold: float, temporal_window_s: float, max_pairs_per_link: int | None = None,
                edge_rank: np.ndarray | None = None):
    """Step 5: frame pairs inside linked sequences.

    For every edge (a, b, s), every (row in a, row in b) with global cosine >= threshold and
    more than ``temporal_window_s`` apart. Returns arrays (row_i, row_j, score, edge index),
    row_i having the smaller keyframe id, one entry per pair: a pair reached through several
    edges keeps its highest score (ties: the first edge). ``edge_rank`` (one int per edge): a
    pair goes to the edges of the lowest rank that reach it first, then by score (the whole runs'
    links before the finer scale's, so the paper's candidates are what they are without it).
    """
    g = table.global_descriptors
    # Two sequences whose spans are more than the window apart (every link of sequence_graph)
    # have all their frame pairs more than the window apart: the per-pair test is skipped there.
    ea = np.array([a for a, _, _ in edges], dtype=np.int64)
    eb = np.array([b for _, b, _ in edges], dtype=np.int64)
    apart = (time_gap(sequences.t_start[ea], sequences.t_end[ea], sequences.t_start[eb], sequences.t_end[eb])
             > temporal_window_s).tolist() if len(edges) else []
    parts = []
    for e, (a, b, _) in enumerate(edges):
        ra, rb = sequences.rows[a], sequences.rows[b]
        sims = g[ra] @ g[rb].T
        if apart[e]:
            ia, ib = np.nonzero(sims >= threshold)
        else:
            dt = np.abs(table.timestamps[ra][:, None] - table.timestamps[rb][None, :])
            ia, ib = np.nonzero((sims >= threshold) & (dt > temporal_window_s))
        score = sims[ia, ib]
        if max_pairs_per_link is not None and len(score) > max_pairs_per_link:
            keep = np.argsort(-score, kind="stable")[:max_pairs_per_link]
            ia, ib, score = ia[keep], ib[keep], score[keep]
        parts.append((ra[ia], rb[ib], score, np.full(len(score), e, dtype=np.int64)))
    if not parts:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, np.zeros(0, dtype=np.float32), empty
    row_a, row_b, score, edge = (np.concatenate(p) for p in zip(*parts))
    swap = table.ids[row_a] > table.ids[row_b]
    row_i = np.where(swap, row_b, row_a)
    row_j = np.where(swap, row_a, row_b)
    # Sort by pair, lowest edge rank and best score first within a pair, then keep the first of each pair.
    rank = np.zeros(len(edge), dtype=np.int64) if edge_rank is None else np.asarray(edge_rank, np.int64)[edge]
    order = np.lexsort((edge, -score, rank, row_j, row_i))
    row_i, row_j, score, edge = row_i[order], row_j[order], score[order], edge[order]
    first = np.ones(len(row_i), dtype=bool)
    first[1:] = (row_i[1:] != row_i[:-1]) | (row_j[1:] != row_j[:-1])
    return row_i[first], row_j[first], score[first], edge[first]


# --- thresholds ----------------------------------------------------------------------------

def percentile_threshold(x: np.ndarray, times_start: np.ndarray, times_end: np.ndarray,
                         percentile: float, temporal_window_s: float, seed: int) -> float | None:
    """The ``percentile`` of the cosines between rows of x (unit rows) over temporally separated
    pairs; all pairs when there are few, else a seeded sample of pairs. None if no pair."""
    n = len(x)
    if n < 2:
        return None
    if n * (n - 1) // 2 <= _PERCENTILE_SAMPLE:
        a, b = np.triu_indices(n, k=1)
    else:
        rng = np.random.default_rng(seed)
        a = rng.integers(0, n, _PERCENTILE_SAMPLE)
        b = rng.integers(0, n, _PERCENTILE_SAMPLE)
    keep = (a != b) & (time_gap(times_start[a], times_end[a], times_start[b], times_end[b]) > temporal_window_s)
    if not keep.any():
        return None
    a, b = a[keep], b[keep]
    # Row-wise dot products in chunks: gathering x[a] and x[b] whole took two (pairs x D) arrays,
    # ~1 GB each for 29 000 pairs of 8192-D VLADs, and most of the detection time. Each row's
    # product is computed exactly as before, so the threshold is the same to the bit.
    sims = np.empty(len(a), dtype=np.result_type(x.dtype, np.float32))
    for start in range(0, len(a), _DOT_CHUNK):
        rows = slice(start, start + _DOT_CHUNK)
        sims[rows] = np.einsum("ij,ij->i", x[a[rows]], x[b[rows]])
    return float(np.percentile(sims, percentile))


def _threshold(absolute: float, percentile: float | None, x, t0, t1, config, name, notes) -> float:
    if percentile is None:
        return float(absolute)
    relative = percentile_threshold(x, t0, t1, percentile, config.temporal_window_s, config.seed)
    if relative is None:
        notes.append(f"{name} percentile threshold undefined (no temporally separated pair): using {absolute:g}")
        return float(absolute)
    return float(max(absolute, relative))


# --- steps 2-4 at one or two scales ---------------------------------------------------------

def _sequence_scales(table: KeyframeTable, rows: np.ndarray, labels: np.ndarray, descriptors: Any,
                     config: HierarchicalConfig, notes: list[str]):
    """Steps 2-4: sequences, their descriptors and the sequence graph, for the whole runs (the
    paper) and, with ``max_sequence_s``, again for the runs cut into parts no longer than that.

    A whole run can be long (on the rendered apartment walk one cluster was one 17 s run of 98
    keyframes): its SeqVLAD then blurs every place along it, so a place it shares with one part
    of another run does not link the two, and a place it revisits itself cannot be linked at all
    (a sequence has no link to itself). The finer scale links the parts; its graph has its own
    t_s (the percentile over the parts' pairs) and links only sequences of its own scale, and the
    two graphs' frame pairs are merged in :func:`frame_pairs` (a pair the whole runs' links reach
    stays theirs, so their candidates are exactly what they are without the finer scale; the
    others are marked ``finer`` and verified after them). Returns (sequences of both scales,
    whole runs first; links as indices into them; the whole runs' t_s; the finer scale's t_s or
    None)."""
    empty = Sequences([], np.zeros(0, np.int64), np.zeros(0), np.zeros(0))
    whole = build_sequences(table, rows, labels, config, notes) if len(rows) else empty
    links, t_s = _scale_graph(whole, table, descriptors, config, notes)
    if config.max_sequence_s is None or not len(rows):
        return whole, links, t_s, None
    fine_notes: list[str] = []
    fine = build_sequences(table, rows, labels, config, fine_notes, config.max_sequence_s)
    if len(fine) == len(whole) and all(np.array_equal(a, b) for a, b in zip(fine.rows, whole.rows)):
        return whole, links, t_s, None  # no run is longer than the finer scale: it would repeat them
    fine_links, t_fine = _scale_graph(fine, table, descriptors, config, fine_notes)
    notes.extend(f"finer sequences (max_sequence_s={config.max_sequence_s:g}): {n}" for n in fine_notes)
    n = len(whole)
    both = Sequences(rows=whole.rows + fine.rows, cluster=np.concatenate([whole.cluster, fine.cluster]),
                     t_start=np.concatenate([whole.t_start, fine.t_start]),
                     t_end=np.concatenate([whole.t_end, fine.t_end]),
                     finer=np.concatenate([np.zeros(n, bool), np.ones(len(fine), bool)]))
    return both, links + [(a + n, b + n, sim) for a, b, sim in fine_links], t_s, t_fine


def _scale_graph(sequences: Sequences, table: KeyframeTable, descriptors: Any, config: HierarchicalConfig,
                 notes: list[str]) -> tuple[list[tuple[int, int, float]], float]:
    """Steps 3-4 for one scale's sequences: their descriptors, t_s and sequence graph."""
    desc = sequence_descriptors(sequences, descriptors, table.global_descriptors, config.sequence_descriptor, notes)
    if config.pca_dim is not None:
        desc = reduce_pca(desc, config.pca_dim, config.seed, notes)
    t_s = _threshold(config.sequence_threshold, config.sequence_percentile, desc, sequences.t_start,
                     sequences.t_end, config, "sequence", notes)
    return sequence_graph(desc, sequences, t_s, config.temporal_window_s, config.max_links_per_sequence), t_s


# --- the detector --------------------------------------------------------------------------

def detect(keyframes: Sequence[Keyframe], descriptors: Any, config: HierarchicalConfig) -> DetectorOutput:
    """Run the five steps (module docstring) on K keyframes and their descriptors.

    descriptors: KeyframeDescriptors — ``global_descriptors`` (K, D) float32 for clustering and
    frame pairs, ``local_descriptors`` (K arrays (N_i, 128)) and ``vlad.encode`` for SeqVLAD.
    Candidates: why = {"mode": "hierarchical", "sequences": (seq of i, seq of j), "clusters":
    (cluster of i, cluster of j), "sequence_similarity": s}, plus "finer": True for a pair that
    only the finer scale's links reach (``max_sequence_s``), score = frame cosine. The
    topology dict (see :func:`topology_dict`) is returned even when there are no candidates.
    """
    notes: list[str] = []
    if len(keyframes) == 0:
        notes.append("no keyframes: nothing to cluster")
        return DetectorOutput([], _empty_topology(config), notes)
    table = keyframe_table(keyframes, descriptors, notes)
    rows = np.flatnonzero(table.valid)
    if len(rows) < 2:
        notes.append(f"{len(rows)} usable keyframe(s): no loop possible")
    clustering = cluster_keyframes(table.global_descriptors[rows], config)
    notes.extend(clustering.notes)
    sequences, edges, t_s, t_fine = _sequence_scales(table, rows, clustering.labels, descriptors, config, notes)
    t_g = _threshold(config.frame_threshold, config.frame_percentile, table.global_descriptors[rows],
                     table.timestamps[rows], table.timestamps[rows], config, "frame", notes)
    link_finer = [bool(sequences.finer[a]) for a, _, _ in edges]  # the scale each link belongs to
    link_scale = np.array(link_finer, dtype=np.int64)
    row_i, row_j, score, edge = frame_pairs(edges, sequences, table, t_g, config.temporal_window_s,
                                            config.max_pairs_per_link, edge_rank=link_scale)
    # Best first, ties by keyframe ids: detect_loops' order, so it need not sort them again.
    order = np.lexsort((table.ids[row_j], table.ids[row_i], -score))
    row_i, row_j, score, edge = row_i[order], row_j[order], score[order], edge[order]
    # A keyframe is in one sequence per scale (two when runs are also cut finer): a candidate's
    # sequences are its link's two ends, found in the scale the link belongs to.
    seq_of = np.full((2, len(table)), -1, dtype=np.int64)
    for s, rs in enumerate(sequences.rows):
        seq_of[int(sequences.finer[s]), rs] = s
    # Built before the candidates: once ~1M of them are alive, every garbage collection the
    # topology's small objects trigger walks them all (1.4 s at 20 000 keyframes).
    topology = topology_dict(table, rows, clustering, sequences, edges, config, t_s, t_g, t_fine)
    cluster = sequences.cluster.tolist()
    ids = table.ids.tolist()
    link_sim = [sim for _, _, sim in edges]
    candidates = []
    # frame_pairs already puts the smaller keyframe id first. Plain lists, no numpy scalars, in
    # the loop: it runs once per candidate (1.3M at 20 000 keyframes).
    with gc_paused():
        scale = link_scale[edge]
        for ri, rj, sc, e, si, sj in zip(row_i.tolist(), row_j.tolist(), score.tolist(), edge.tolist(),
                                         seq_of[scale, row_i].tolist(), seq_of[scale, row_j].tolist()):
            why = {"mode": "hierarchical", "sequences": (si, sj), "clusters": (cluster[si], cluster[sj]),
                   "sequence_similarity": link_sim[e]}
            if link_finer[e]:
                why["finer"] = True  # only the finer scale reaches it: verified after the rest
            candidates.append(LoopCandidate(ids[ri], ids[rj], sc, why))
    whole = int((~sequences.finer).sum())
    if whole == 1:
        notes.append("a single sequence: the traversal never leaves and comes back, no loop to link")
    if len(sequences) > 1 and not edges:
        notes.append(f"no sequence pair reaches t_s={t_s:.3g} outside the {config.temporal_window_s:g} s window")
    elif edges and not candidates:
        notes.append(f"{len(edges)} linked sequence pair(s), but no frame pair reaches t_g={t_g:.3g}")
    log.debug("hierarchical: K=%d, %d sequences, %d links, %d candidates",
              clustering.k, len(sequences), len(edges), len(candidates))
    return DetectorOutput(candidates, topology, notes, ranked=True)


def topology_dict(table: KeyframeTable, rows: np.ndarray, clustering: Clustering, sequences: Sequences,
                  edges: list[tuple[int, int, float]], config: HierarchicalConfig,
                  t_s: float, t_g: float, t_fine: float | None = None) -> dict:
    """The JSON-serialisable topology (written as topology.json).

    {"k", "k_selection", "inertia" (per K of "k_range", on "inertia_sample_size" keyframes),
    "k_range", "keyframe_ids" (input order), "clusters": [[keyframe ids] per cluster],
    "sequences": [{"id", "cluster", "keyframes", "t_start", "t_end", "finer"}], "graph_edges":
    [{"a", "b", "similarity"}] (sequence ids), "thresholds": {"sequence", "frame",
    "temporal_window_s", "sequence_descriptor", "max_sequence_s", "sequence_finer"}}; "finer"
    marks the parts of the ``max_sequence_s`` scale, "sequence_finer" is their t_s (None without
    that scale). Only plain ints, floats, strings, bools, None and lists.
    """
    ids = table.ids
    clusters = [[int(ids[r]) for r in sorted(rows[clustering.labels == c], key=lambda r: table.rank[r])]
                for c in range(clustering.k)]
    return {
        "k": int(clustering.k),
        "k_selection": str(clustering.selection),
        "inertia": [float(v) for v in clustering.inertia],
        "k_range": [int(k) for k in clustering.k_range],
        "inertia_sample_size": int(clustering.sample_size),
        "keyframe_ids": [int(i) for i in ids],
        "clusters": clusters,
        "sequences": [
            {"id": s, "cluster": int(sequences.cluster[s]), "keyframes": ids[rs].tolist(),
             "t_start": float(sequences.t_start[s]), "t_end": float(sequences.t_end[s]),
             "finer": bool(sequences.finer[s])}
            for s, rs in enumerate(sequences.rows)
        ],
        "graph_edges": [{"a": int(a), "b": int(b), "similarity": float(sim)} for a, b, sim in edges],
        "thresholds": _thresholds(config, t_s, t_g, t_fine),
    }


def _thresholds(config: HierarchicalConfig, t_s: float, t_g: float, t_fine: float | None) -> dict:
    return {"sequence": float(t_s), "frame": float(t_g), "temporal_window_s": float(config.temporal_window_s),
            "sequence_descriptor": config.sequence_descriptor,
            "max_sequence_s": None if config.max_sequence_s is None else float(config.max_sequence_s),
            "sequence_finer": None if t_fine is None else float(t_fine)}


def _empty_topology(config: HierarchicalConfig) -> dict:
    return {"k": 0, "k_selection": str(config.k_selection), "inertia": [], "k_range": [],
            "inertia_sample_size": 0, "keyframe_ids": [], "clusters": [], "sequences": [],
            "graph_edges": [],
            "thresholds": _thresholds(config, config.sequence_threshold, config.frame_threshold, None)}


# --- picture -------------------------------------------------------------------------------

def plot_topology(positions: np.ndarray, topology: dict, path: Path | str) -> Path:
    """Top view of the trajectory: keyframes coloured by cluster, sequence-graph edges drawn
    between sequence centroids. Written atomically as PNG (or the suffix's format).

    positions: (K, 3) camera centres in the world frame (metres), row k = keyframe
    ``topology["keyframe_ids"][k]``. The view drops the world axis of least spread, so it is a
    top view whichever axis the dataset calls up.
    """
    import matplotlib
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from slam.io.atomic import atomic_path
    from matplotlib.figure import Figure

    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    ids = topology.get("keyframe_ids", [])
    if len(ids) != len(positions):
        raise ValueError(f"plot_topology: {len(positions)} positions for {len(ids)} keyframes")
    row_of = {int(i): r for r, i in enumerate(ids)}
    axes = np.sort(np.argsort(positions.std(axis=0))[1:]) if len(positions) else np.array([0, 1])
    xy = positions[:, axes]
    fig = Figure(figsize=(7, 6), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(xy[:, 0], xy[:, 1], color="0.8", linewidth=0.8, zorder=1)
    cmap = matplotlib.colormaps["tab20"]
    for c, members in enumerate(topology.get("clusters", [])):
        rows = [row_of[i] for i in members if i in row_of]
        ax.scatter(xy[rows, 0], xy[rows, 1], s=10, color=cmap(c % 20), label=f"cluster {c}", zorder=2)
    centroid, finer = {}, set()
    for seq in topology.get("sequences", []):
        rows = [row_of[i] for i in seq["keyframes"] if i in row_of]
        if rows:
            centroid[seq["id"]] = xy[rows].mean(axis=0)
        if seq.get("finer"):
            finer.add(seq["id"])
    n_finer_links = 0
    for edge in topology.get("graph_edges", []):
        if edge["a"] in centroid and edge["b"] in centroid:
            a, b = centroid[edge["a"]], centroid[edge["b"]]
            if edge["a"] in finer:  # the finer scale's links: thinner, dashed, under the whole runs'
                n_finer_links += 1
                ax.plot([a[0], b[0]], [a[1], b[1]], color="darkorange", linewidth=0.6, alpha=0.5,
                        linestyle="--", zorder=3)
            else:
                ax.plot([a[0], b[0]], [a[1], b[1]], color="crimson", linewidth=0.9, alpha=0.7, zorder=4)
    names = "xyz"
    ax.set_xlabel(f"{names[axes[0]]} (m)")
    ax.set_ylabel(f"{names[axes[1]]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    n_seq, n_links = len(topology.get("sequences", [])) - len(finer), len(topology.get("graph_edges", [])) - n_finer_links
    title = f"topology: K={topology.get('k')}, {n_seq} sequences, {n_links} sequence links"
    if finer:
        title += (f"\n(dashed: {n_finer_links} links of {len(finer)} parts <= "
                  f"{(topology.get('thresholds') or {}).get('max_sequence_s')} s)")
    ax.set_title(title, fontsize=10)
    if 0 < len(topology.get("clusters", [])) <= 12:
        ax.legend(fontsize=7, loc="best", markerscale=1.5)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=Path(path).suffix.lstrip(".") or "png")
    return Path(path)

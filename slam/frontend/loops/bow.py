"""Mode ``bow``: the DBoW2 / DLoopDetector-style bag-of-words baseline.

Each keyframe becomes the L1-normalised tf-idf vector ``descriptors.bow.vector(words)``. For a
query keyframe t (in time order):

1. s(v_t, v_j) = 1 - 0.5 * |v_t - v_j|_1 (DBoW2's L1 score, in [0, 1]) against every keyframe
   j taken earlier than ``timestamp_t - temporal_window_s``;
2. normalised by the score against the previous keyframe, DBoW2's normalised similarity
   eta = s(v_t, v_j) / s(v_t, v_{t-1}); queries whose normaliser is below ``min_normaliser``
   are skipped (the previous keyframe is too different to calibrate against);
3. matches with eta >= ``alpha`` are grouped into islands of keyframes at most ``island_gap``
   keyframes apart (DLoopDetector's max_intragroup_gap; ``island_gap=None`` turns islands off);
   islands are ranked by the sum of their eta and the best keyframe of each of the ``top_k``
   best islands becomes a candidate (without islands: the ``top_k`` best matches).

Candidate score = eta of the proposed pair (it can exceed 1 when the match is more similar
than the previous keyframe); why = {"mode": "bow", "raw_score": s, "normaliser": s(v_t, v_{t-1}),
"island": [first id, last id], "island_score": sum of eta}. DLoopDetector's temporal-consistency
check over consecutive queries and its geometric check are not done here (geometric
verification is ``frontend.verify``'s job for every mode).

Scores are computed with sparse vectors: for non-negative vectors (tf-idf weights are),
|a - b|_1 = |a|_1 + |b|_1 - 2 * sum(min(a, b)), so each query costs the non-zeros of the
database columns of its own words, not K x W.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Sequence

import numpy as np
from scipy import sparse

from slam.errors import SlamError
from slam.frontend.loops.common import DetectorOutput, candidate, keyframe_table
from slam.types import Keyframe

if TYPE_CHECKING:
    from slam.config import BowLoopConfig


def bow_matrix(descriptors: Any, rows: np.ndarray) -> sparse.csr_matrix:
    """(len(rows), W) sparse matrix of the tf-idf vectors ``descriptors.bow.vector(words[r])``.

    Accepts dense (W,) or scipy-sparse vectors from the vocabulary. Raises SlamError on a
    negative weight (the sparse L1 score assumes non-negative tf-idf).
    """
    vectors = [descriptors.bow.vector(np.asarray(descriptors.words[r])) for r in rows]
    stacked = [v.reshape(1, -1) if sparse.issparse(v) else sparse.csr_matrix(np.asarray(v, np.float64).reshape(1, -1))
               for v in vectors]
    if not stacked:
        return sparse.csr_matrix((0, 0))
    matrix = sparse.vstack(stacked, format="csr").astype(np.float64)
    if matrix.nnz and matrix.data.min() < 0:
        raise SlamError("bow: the vocabulary returned negative tf-idf weights; the L1 score needs non-negative vectors")
    return matrix


def l1_scores(matrix_csc: sparse.csc_matrix, norms: np.ndarray, query: sparse.csr_matrix, n_rows: int) -> np.ndarray:
    """DBoW2 L1 scores 1 - 0.5 * |q - v_r|_1 of one query row against database rows [0, n_rows).

    matrix_csc: (K, W) database in CSC; norms: (K,) L1 norms of its rows; query: (1, W) CSR.
    """
    words, values = query.indices, query.data
    sub = matrix_csc[:, words].tocoo()
    keep = sub.row < n_rows
    mins = np.minimum(sub.data[keep], values[sub.col[keep]])
    overlap = np.bincount(sub.row[keep], weights=mins, minlength=n_rows)[:n_rows]
    q_norm = float(np.abs(values).sum())
    return 1.0 - 0.5 * (q_norm + norms[:n_rows] - 2.0 * overlap)


def islands(positions: np.ndarray, eta: np.ndarray, gap: int | None) -> list[tuple[int, int, float, int]]:
    """Group matches into islands, best first.

    positions: (M,) sorted time positions of the matched keyframes; eta: (M,) their
    normalised scores; gap: largest position difference inside an island (None: every match
    its own island). Returns (first index, last index, island score = sum eta, index of the
    best match) per island, indices into ``positions``, sorted by island score descending.
    """
    if len(positions) == 0:
        return []
    if gap is None:
        breaks = np.arange(1, len(positions))
    else:
        breaks = np.flatnonzero(np.diff(positions) > gap + 1) + 1
    result = []
    for chunk in np.split(np.arange(len(positions)), breaks):
        best = int(chunk[np.argmax(eta[chunk])])
        result.append((int(chunk[0]), int(chunk[-1]), float(eta[chunk].sum()), best))
    result.sort(key=lambda island: (-island[2], island[0]))
    return result


def detect(keyframes: Sequence[Keyframe], descriptors: Any, config: BowLoopConfig) -> DetectorOutput:
    """DBoW2-style detection (see the module docstring).

    descriptors: KeyframeDescriptors with ``words`` (K arrays of int32 word ids) and ``bow``
    (``.vector(words)`` -> L1-normalised tf-idf). Keyframes with non-finite global descriptors
    are left out like in every mode, so all modes see the same keyframes.
    """
    notes: list[str] = []
    if len(keyframes) < 2:
        notes.append(f"{len(keyframes)} keyframe(s): nothing to match")
        return DetectorOutput(candidates=[], notes=notes)
    table = keyframe_table(keyframes, descriptors, notes)
    order = table.valid_time_order
    matrix = bow_matrix(descriptors, order)
    matrix_csc = matrix.tocsc()
    norms = np.asarray(abs(matrix).sum(axis=1)).reshape(-1)
    t = table.timestamps[order]
    limit = np.searchsorted(t, t - config.temporal_window_s, side="left")
    candidates = []
    skipped = 0
    for q in range(1, len(order)):
        if limit[q] == 0:
            continue
        query = matrix[q]
        overlap = float(query.minimum(matrix[q - 1]).sum())
        normaliser = 1.0 - 0.5 * (norms[q] + norms[q - 1] - 2.0 * overlap)
        if normaliser < config.min_normaliser or normaliser <= 0:
            skipped += 1
            continue
        scores = l1_scores(matrix_csc, norms, query, int(limit[q]))
        eta = scores / normaliser
        hits = np.flatnonzero(eta >= config.alpha)
        for first, last, island_score, best in islands(hits, eta[hits], config.island_gap)[:config.top_k]:
            col = int(hits[best])
            why = {"mode": "bow", "raw_score": float(scores[col]), "normaliser": normaliser,
                   "island": [int(table.ids[order[hits[first]]]), int(table.ids[order[hits[last]]])],
                   "island_score": island_score}
            candidates.append(candidate(table, order[col], order[q], eta[col], why))
    if skipped:
        notes.append(
            f"bow: {skipped} query keyframe(s) skipped, their score against the previous keyframe "
            f"is below min_normaliser={config.min_normaliser:g} (no visual words, or a sharp view change)"
        )
    if not candidates:
        notes.append(f"bow: no pair outside the {config.temporal_window_s:g} s window has eta >= {config.alpha:g}")
    return DetectorOutput(candidates=candidates, notes=notes)

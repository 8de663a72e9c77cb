"""Mode ``retrieval``: brute-force place recognition on global descriptors, the paper's
ResNet+GeM baseline run with whichever global descriptor is configured (vlad, cnn-gem, bow).

Every keyframe j is compared with every keyframe i taken earlier than
``timestamp_j - temporal_window_s``; its ``top_k`` most similar ones with cosine
``>= similarity_threshold`` become candidates, score = cosine (global descriptors are
L2-normalised, so cosine = dot product). top_k defaults to 1, the usual top-1 of place
recognition (Recall@1): one proposal per query, its strongest match.

Cost is quadratic in the number of keyframes, on purpose (it is the reference the hierarchical
mode is compared with); the similarity product runs in blocks of ``block_size`` queries so
memory stays at block_size x K floats.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from slam.frontend.loops.common import DetectorOutput, candidate, keyframe_table
from slam.types import Keyframe

if TYPE_CHECKING:
    from slam.config import RetrievalConfig


def detect(keyframes: Sequence[Keyframe], descriptors: Any, config: RetrievalConfig) -> DetectorOutput:
    """Top-k earlier matches of every keyframe (see the module docstring).

    keyframes: K keyframes (id, timestamp read); descriptors: KeyframeDescriptors with
    ``global_descriptors`` (K, D) float32. Returns candidates with why = {"mode": "retrieval",
    "rank": r} (r = 1 for the best match of the query).
    """
    notes: list[str] = []
    if len(keyframes) < 2:
        notes.append(f"{len(keyframes)} keyframe(s): nothing to match")
        return DetectorOutput(candidates=[], notes=notes)
    table = keyframe_table(keyframes, descriptors, notes)
    order = table.valid_time_order
    g = table.global_descriptors[order]
    t = table.timestamps[order]
    # Earlier keyframes usable by query q: time-sorted rows [0, limit[q]).
    limit = np.searchsorted(t, t - config.temporal_window_s, side="left")
    candidates = []
    queries = np.flatnonzero(limit > 0)
    block = max(1, min(config.block_size, 4_000_000 // max(len(g), 1)))
    for start in range(0, len(queries), block):
        q = queries[start:start + block]
        width = int(limit[q].max())
        sims = g[q] @ g[:width].T
        sims[np.arange(width)[None, :] >= limit[q][:, None]] = -np.inf
        k = min(config.top_k, width)
        top = np.argpartition(-sims, k - 1, axis=1)[:, :k] if k < width else np.tile(np.arange(width), (len(q), 1))
        for row, query in enumerate(q):
            cols = top[row][np.argsort(-sims[row, top[row]], kind="stable")]
            for rank, col in enumerate(cols[:k], start=1):
                score = sims[row, col]
                if score >= config.similarity_threshold:
                    candidates.append(candidate(table, order[col], order[query], score,
                                                {"mode": "retrieval", "rank": rank}))
    if not candidates:
        notes.append(
            f"retrieval: no keyframe pair outside the {config.temporal_window_s:g} s window has "
            f"cosine >= {config.similarity_threshold:g}"
        )
    return DetectorOutput(candidates=candidates, notes=notes)

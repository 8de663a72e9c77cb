"""What every loop detector shares: its output type and the checks on its input.

A detector is a pure function ``detect(keyframes, descriptors, config) -> DetectorOutput``:
``keyframes`` is the keyframe list (only ``id`` and ``timestamp`` are read), ``descriptors``
the ``slam.frontend.descriptors.KeyframeDescriptors`` of the same keyframes, row k of every
array belonging to ``keyframes[k]``. Nothing here is random.
"""

from __future__ import annotations

import contextlib
import gc
from dataclasses import dataclass, field
from typing import Any, Iterator, Sequence

import numpy as np

from slam.errors import SlamError
from slam.types import Keyframe, LoopCandidate


@dataclass
class DetectorOutput:
    """What one detector returns: candidates (any order, or ``ranked``: already best score
    first, ties by (i, j), so detect_loops need not sort them), an optional topology dict (JSON
    serialisable) and notes that explain degenerate input or dropped data."""

    candidates: list[LoopCandidate]
    topology: dict | None = None
    notes: list[str] = field(default_factory=list)
    ranked: bool = False


@dataclass
class KeyframeTable:
    """The keyframes as arrays, in input order (row k = ``keyframes[k]``).

    ids: (K,) int64 keyframe ids; timestamps: (K,) float64 seconds; rank: (K,) int64 position
    of each row in time order (sorted by timestamp, then id); valid: (K,) bool, False for rows
    whose global descriptor is not finite; global_descriptors: (K, D) float32, rows
    re-normalised to unit L2 norm (all-zero rows stay zero, invalid rows are zero).
    """

    ids: np.ndarray
    timestamps: np.ndarray
    rank: np.ndarray
    valid: np.ndarray
    global_descriptors: np.ndarray

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def time_order(self) -> np.ndarray:
        """Row indices sorted by time (timestamp, then id)."""
        return np.argsort(self.rank, kind="stable")

    @property
    def valid_time_order(self) -> np.ndarray:
        """The valid rows (finite global descriptor) in time order."""
        order = self.time_order
        return order[self.valid[order]]


def keyframe_table(keyframes: Sequence[Keyframe], descriptors: Any, notes: list[str]) -> KeyframeTable:
    """Check that keyframes and descriptors agree and turn them into a :class:`KeyframeTable`.

    Rows whose global descriptor holds NaN or inf are marked invalid (never matched) and a note
    names their keyframe ids: one corrupt descriptor should not cost the whole loop search.
    Raises SlamError when the row counts differ or keyframe ids repeat (a stale descriptor
    cache, not something a detector can repair).
    """
    n = len(keyframes)
    ids = np.fromiter((kf.id for kf in keyframes), dtype=np.int64, count=n)
    timestamps = np.fromiter((kf.timestamp for kf in keyframes), dtype=np.float64, count=n)
    if len(np.unique(ids)) != n:
        raise SlamError("loop detection: keyframe ids repeat; each keyframe needs its own id")
    if descriptors is None:
        raise SlamError("loop detection: this mode needs keyframe descriptors, got none")
    g = np.asarray(descriptors.global_descriptors, dtype=np.float32)
    if g.ndim != 2 or g.shape[0] != n:
        raise SlamError(
            f"loop detection: {n} keyframes but global descriptors of shape {g.shape}; the "
            f"descriptor cache does not belong to these keyframes (rebuild it)"
        )
    valid = np.isfinite(g).all(axis=1) if g.size else np.ones(n, dtype=bool)
    if not valid.all():
        bad = ids[~valid]
        shown = ", ".join(str(int(i)) for i in bad[:20]) + (" ..." if len(bad) > 20 else "")
        notes.append(
            f"{len(bad)} keyframe(s) have non-finite global descriptors and are left out of "
            f"loop detection: ids {shown}"
        )
    g = np.where(valid[:, None], g, 0.0).astype(np.float32) if g.size else g.reshape(n, -1)
    norms = np.linalg.norm(g, axis=1) if g.size else np.zeros(n, dtype=np.float32)
    nonzero = norms > 0
    g[nonzero] /= norms[nonzero, None]
    order = np.lexsort((ids, timestamps))
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n)
    return KeyframeTable(ids=ids, timestamps=timestamps, rank=rank, valid=valid, global_descriptors=g)


def candidate(table: KeyframeTable, row_a: int, row_b: int, score: float, why: dict) -> LoopCandidate:
    """The LoopCandidate of rows a and b, with i < j as keyframe ids."""
    id_a, id_b = int(table.ids[row_a]), int(table.ids[row_b])
    return LoopCandidate(i=min(id_a, id_b), j=max(id_a, id_b), score=float(score), why=why)


def block_rows(n_rows: int, n_cols: int, max_entries: int = 4_000_000) -> int:
    """How many rows of an (n_rows, n_cols) similarity block fit in ``max_entries`` floats."""
    return int(max(1, min(n_rows, max_entries // max(n_cols, 1))))


@contextlib.contextmanager
def gc_paused() -> Iterator[None]:
    """Pause the cyclic garbage collector while building many small objects.

    Creating ~800k LoopCandidates (with their why dicts) triggers repeated full collections:
    measured 3.4 s with the collector on, 1.3 s paused. Nothing built there holds cycles.
    """
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()

"""Synthetic keyframe descriptors for loop-detector tests and scaling benchmarks.

No images: a traversal of visits (5..30 keyframes each) to random places, so that places
recur; the global descriptor of a keyframe is its place's centre + a per-visit view offset +
noise, L2-normalised; its local features are drawn from its place's bank of 40 RootSIFT-sized
vectors, so revisits share local features.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ClusteredTraversal:
    """place: (N,) place id per keyframe; global_descriptors: (N, dim) float32, unit rows;
    local: N arrays (n_local, 128) float32; words: N arrays (n_local,) int32 ids into the
    banks (place * 40 + index); bank: (places, 40, 128) float32."""

    place: np.ndarray
    global_descriptors: np.ndarray
    local: list[np.ndarray]
    words: list[np.ndarray]
    bank: np.ndarray


def clustered_traversal(n: int, dim: int = 64, n_local: int = 8, seed: int = 0) -> ClusteredTraversal:
    """The traversal of the module docstring, ``n`` keyframes, deterministic for ``seed``."""
    rng = np.random.default_rng(seed)
    n_places = max(8, n // 100)
    centres = rng.normal(size=(n_places, dim))
    bank = rng.normal(size=(n_places, 40, 128)).astype(np.float32)
    visits: list[int] = []
    while len(visits) < n:
        visits += [int(rng.integers(n_places))] * int(rng.integers(5, 31))
    place = np.array(visits[:n])
    visit = np.concatenate([[0], np.cumsum(np.diff(place) != 0)])
    offsets = rng.normal(size=(visit.max() + 1, dim))
    g = centres[place] + 0.8 * offsets[visit] + 0.3 * rng.normal(size=(n, dim))
    g = (g / np.linalg.norm(g, axis=1, keepdims=True)).astype(np.float32)
    picks = rng.integers(0, 40, size=(n, n_local))
    local = [bank[p, k] for p, k in zip(place, picks)]
    words = [(p * 40 + k).astype(np.int32) for p, k in zip(place, picks)]
    return ClusteredTraversal(place, g, local, words, bank)

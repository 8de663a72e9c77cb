"""Loop-closure detectors, one module per mode, picked by name from :data:`LOOP_MODES`.

Every detector is a pure, deterministic function ``detect(keyframes, descriptors, config)``
of the keyframes (id and timestamp are read), their ``KeyframeDescriptors`` (row k belongs to
``keyframes[k]``) and its own config (``LoopsConfig.<config_field>``); the mode's seed lives in
that config. :func:`detect_loops` runs one by name and returns a :class:`DetectionResult`.

Modes: ``none`` (no loops), ``retrieval`` (brute-force global-descriptor top-k),
``bow`` (DBoW2-style normalised tf-idf score), ``hierarchical`` (the paper: clusters ->
sequences -> sequence graph -> frame pairs).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Optional, Sequence

from slam.errors import SlamError
from slam.frontend.loops import bow, hierarchical, none, retrieval
from slam.frontend.loops.common import DetectorOutput, gc_paused
from slam.types import Keyframe, LoopCandidate

if TYPE_CHECKING:
    from slam.config import LoopsConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LoopMode:
    """A registered detector: its name, the ``LoopsConfig`` field holding its config (None
    for a mode without one) and its ``detect(keyframes, descriptors, config) -> DetectorOutput``."""

    name: str
    config_field: Optional[str]
    detect: Callable[[Sequence[Keyframe], Any, Any], DetectorOutput]


LOOP_MODES: dict[str, LoopMode] = {
    "none": LoopMode("none", None, none.detect),
    "retrieval": LoopMode("retrieval", "retrieval", retrieval.detect),
    "bow": LoopMode("bow", "bow", bow.detect),
    "hierarchical": LoopMode("hierarchical", "hierarchical", hierarchical.detect),
}


@dataclass
class DetectionResult:
    """What :func:`detect_loops` returns.

    candidates: LoopCandidates (i < j keyframe ids) sorted by score, highest first (ties by
    (i, j)); seconds: wall time of the detection; topology: the hierarchical mode's
    JSON-serialisable topology (clusters, sequences, sequence graph), None for other modes;
    notes: plain-language messages about degenerate input or left-out data.
    """

    mode: str
    candidates: list[LoopCandidate]
    seconds: float
    topology: dict | None = None
    notes: list[str] = field(default_factory=list)


def detect_loops(mode: str, keyframes: Sequence[Keyframe], descriptors: Any,
                 loops_config: LoopsConfig) -> DetectionResult:
    """Run the loop detector ``mode`` on the keyframes and their descriptors.

    Raises SlamError for an unknown mode (listing the known ones), or when the descriptors do
    not belong to the keyframes.
    """
    entry = LOOP_MODES.get(mode)
    if entry is None:
        raise SlamError(f"unknown loop mode {mode!r}; known modes: {', '.join(LOOP_MODES)}")
    config = getattr(loops_config, entry.config_field) if entry.config_field else None
    start = time.perf_counter()
    output = entry.detect(keyframes, descriptors, config)
    seconds = time.perf_counter() - start
    if output.ranked:
        candidates = list(output.candidates)
    else:
        with gc_paused():
            candidates = sorted(output.candidates, key=lambda c: (-c.score, c.i, c.j))
    for note in output.notes:
        log.info("loops (%s): %s", mode, note)
    return DetectionResult(mode=mode, candidates=candidates, seconds=seconds,
                           topology=output.topology, notes=list(output.notes))


__all__ = ["LOOP_MODES", "DetectionResult", "LoopMode", "detect_loops"]

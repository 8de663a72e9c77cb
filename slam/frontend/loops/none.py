"""Mode ``none``: no loop closure (odometry only), the control of every comparison."""

from __future__ import annotations

from typing import Any, Sequence

from slam.frontend.loops.common import DetectorOutput
from slam.types import Keyframe


def detect(keyframes: Sequence[Keyframe], descriptors: Any = None, config: Any = None) -> DetectorOutput:
    """Return no candidates, whatever the input (descriptors and config are not read)."""
    return DetectorOutput(candidates=[], notes=["mode 'none': loop detection is off"])

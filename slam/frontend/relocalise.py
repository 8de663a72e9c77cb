"""Relocalisation: a frame the tracker cannot place is registered against the last frame it placed.

Frame-to-frame tracking (optical flow or SIFT + PnP, then the dense step) needs small motions and
texture. Where a recording is sparse (keyframes 0.7 s apart, 15-20 cm and 5-10 degrees between
them, as tum_fr3_cabinet_keyframes) or a frame comes after a dropped stretch, the flow finds no
pose and the dense step, on a low-texture scene, is ill-conditioned: the tracker would report the
frame lost and, after a few, start a new segment whose link to the old one only loop closure can
restore. Before it does, the frame is registered against the last placed frame with loop
verification's own pipeline (:class:`slam.frontend.verify.Verifier`: RootSIFT, ASIFT where that
finds too few matches, PnP with LO-RANSAC on depth, dense ICP and every verification gate), at
``relocalise_scale`` of the input resolution. Only a pair that passes the gates places the frame
(status "relocalised"); a pair that fails leaves it lost, as before.

Measured on tum_fr3_cabinet_keyframes (57 consecutive pairs, ground truth): at 640x480, 34 pairs
pass, 26 of them through ASIFT, 29 within 3 cm; at 320x240 only 22 pass. A registration costs
about 20 frame times of bare Open3D odometry there (the features of one or both frames, most of it, then the pair), paid
only by frames the tracker could not place: the cabinet's whole process took 3.0x as long.

Repeatability: the tracking must give the same trajectory run after run, so the verifier's dense
ICP runs here at one pyramid level (``relocalise_icp_iterations``): Open3D's hybrid odometry over
a pyramid returned one of two results ~1e-9 apart for the same inputs (2 distinct in 100 calls on
freshly made images; one level: 1), and the tracker grows such a difference frame by frame.
OpenCV and BLAS run on one thread here for the same reason.
"""

from __future__ import annotations

import logging
from typing import Optional

import numpy as np

from slam.config import VerifyConfig
from slam.frontend.tracking import images_at
from slam.frontend.verify import Verifier, one_library_thread_each
from slam.types import Frame, Intrinsics, Keyframe, LoopCandidate, LoopEdge

log = logging.getLogger(__name__)


class Relocaliser:
    """Registers a frame against the last frame the tracker placed (:meth:`remember`).

    The verifier's caches hold at most the remembered frame and the one being registered, so a
    long stretch of failed frames reuses the remembered frame's features and memory stays flat.
    """

    def __init__(self, intrinsics: Intrinsics, scale: float, config: VerifyConfig, max_gap: int = 2,
                 icp_iterations: Optional[list[int]] = None) -> None:
        self.intrinsics = intrinsics.scaled(scale) if scale != 1 else intrinsics
        self.max_gap = max_gap
        if icp_iterations is not None:
            config = config.model_copy(update={"icp_iterations": list(icp_iterations)})
        self._verifier = Verifier({}, config)  # keyframes by frame index
        self._last: Optional[tuple[Frame, np.ndarray]] = None  # the frame last placed, and its pose
        self.attempts = 0  # registrations tried (those placed are the tracker's "relocalised" frames)

    def remember(self, frame: Frame, pose: np.ndarray) -> None:
        """``frame`` was placed at ``pose`` (T_world_cam): later failures register against it.
        Its images are kept as they are (no copy; frames are not written to) and scaled only if
        a registration needs them."""
        self._last = (frame, pose.copy())

    def register(self, frame: Frame) -> Optional[tuple[np.ndarray, LoopEdge]]:
        """The pose (T_world_cam) of ``frame`` and the verified edge from the remembered frame,
        or None where there is nothing to register against, it lies more than ``max_gap`` frames
        back, or the pair fails a gate."""
        if self._last is None:
            return None
        last_frame, last_pose = self._last
        if not 0 < frame.index - last_frame.index <= self.max_gap:
            return None
        self.attempts += 1
        verifier = self._verifier
        for index in [k for k in verifier.keyframes if k not in (last_frame.index, frame.index)]:
            del verifier.keyframes[index]
            verifier.forget(index)
        for f, pose in ((last_frame, last_pose), (frame, np.eye(4))):
            if f.index not in verifier.keyframes:
                verifier.keyframes[f.index] = self._keyframe(f, pose)
        # OpenCV and BLAS on one thread: with the keyframe features' worker calling them at the
        # same time their thread pools made the matches (and so the trajectory) vary from run to run.
        with one_library_thread_each():
            result = verifier.verify(LoopCandidate(last_frame.index, frame.index, 1.0, {"why": "relocalisation"}))
        if not isinstance(result, LoopEdge):
            log.info("frame %d: relocalisation against frame %d failed (%s)", frame.index, last_frame.index,
                     result.reason)
            return None
        log.info("frame %d: relocalised against frame %d (%s, %s inliers, ICP RMSE %.1f mm)", frame.index,
                 last_frame.index, result.stats.get("features"), result.stats.get("inliers"),
                 1000 * result.stats.get("rmse", float("nan")))
        return last_pose @ result.T_ij, result

    def _keyframe(self, frame: Frame, pose: np.ndarray) -> Keyframe:
        rgb, depth = images_at(frame, self.intrinsics)
        return Keyframe(id=frame.index, frame_index=frame.index, timestamp=frame.timestamp, pose=pose,
                        rgb=rgb, depth=depth, intrinsics=self.intrinsics)

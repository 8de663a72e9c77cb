"""RGB-D tracking: a cheap motion guess, dense refinement against a raycast model, keyframes.

Per frame (online):
1. a motion guess: corners of the previous frame followed into this one by pyramidal
   Lucas-Kanade optical flow (or SIFT matches), back-projected with the previous depth and
   solved by PnP with RANSAC (OpenCV) — dense odometry alone under-rotates on fast turns
   (measured on tum_fr1_rpy: 0.46 m ATE without a guess, 0.03 m with it);
2. dense point-to-plane (or hybrid) refinement, Open3D's RGB-D odometry (at the tracking
   resolution alone by default: ``odometry_iterations``), from the guess against the
   *reference*: a raycast of the local TSDF tracking model taken at the last keyframe. The
   model is fused and raycast only when the reference is renewed (at every keyframe and every
   ``reference_max_gap`` frames), not at every frame: that was 70 % of the time per frame
   (raycast 57 ms + integration 54 ms against 13 ms of ICP, one thread). The model is
   :mod:`slam.frontend.tracking_model`'s, here or (``model_worker``) on a worker process;
3. a degeneracy check, once per reference: the translations its surfaces pin with less than
   ``min_conditioning`` of the strongest point-to-plane information (sum of n n^T: the two
   slides in front of a single wall, the one along a corridor) are taken from the feature
   guess, and with them the rotation, which such surfaces leave free about their normal
   (status "degenerate": the solution remapping of Zhang & Singh, ICRA 2016). Without a
   guess such a frame is *lost*, never silently slid along the wall;
4. a plausibility check: enough fitness, motion within what the frame rate allows, and dense
   refinement agreeing with the feature guess; otherwise the feature guess alone is taken;
5. relocalisation (``relocalise``): where there is no feature guess, or nothing plausible at
   all, the frame is registered against the last placed frame through loop verification's
   pipeline and gates (:mod:`slam.frontend.relocalise`: ASIFT reaches the wide jumps of sparse
   frames), first, since a dense step with no guess to agree with often stays near the
   prediction. When that fails too, tracking is *lost*: the step is never chained as
   identity; after ``max_lost_frames`` a new segment starts (its own model) and the break is
   recorded for the pose graph.

Keyframes are taken by motion (translation / rotation since the last keyframe) or after a
maximum number of frames; each keeps a downscaled copy of its images for loop closure.

Repeatability: with ``deterministic`` (the default) Open3D runs on one thread; on two its
odometry reductions race (measured: 0.6 mm over 59 frames; see :mod:`slam.threads` for the
raycast). Decoding runs on a second thread either way (see
:mod:`slam.io.prefetch`), and nothing in the tracker depends on timing.
"""

from __future__ import annotations

import collections
import logging
from dataclasses import dataclass, field
from typing import Callable, Optional

import cv2
import numpy as np
import open3d as o3d
import open3d.core as o3c
from slam.config import TrackingConfig, VerifyConfig
from slam.frontend.tracking_model import (  # noqa: F401  (the weak-direction helpers are part of this API)
    CastReference,
    ModelRenewals,
    point_to_plane_information,
    strong_translation_coupling,
    surface_samples,
    weak_direction_projector,
)
from slam.io.prefetch import prefetched
from slam.types import Frame, Intrinsics, Keyframe

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrackStep:
    """The outcome of tracking one frame.

    status: "first" (first frame), "dense" (feature guess + dense refinement accepted),
    "features" (dense rejected, feature guess kept), "dense_only" (no feature guess, dense
    accepted), "degenerate" (dense refinement ill-conditioned: its weak directions taken from the
    feature guess), "relocalised" (the tracker found nothing plausible, but the frame registers
    against the last placed frame through loop verification's pipeline: :mod:`slam.frontend.relocalise`),
    "lost" (nothing plausible: the pose is only a prediction, the frame is not
    fused, and the next frame is tracked against the same model), or "new_segment" (lost for
    more than ``max_lost_frames``: a new segment with its own model starts here), or
    "no_depth" (too little valid depth: localised by features only, not fused, not a keyframe).
    """

    index: int
    pose: np.ndarray
    status: str
    segment: int
    fitness: float = 0.0
    inliers: int = 0
    keyframe: Optional[Keyframe] = None


@dataclass
class _FeatureFrame:
    gray: np.ndarray
    depth: np.ndarray
    corners: Optional[np.ndarray] = None  # (N, 2) start points of the optical flow
    sift: Optional[tuple[np.ndarray, Optional[np.ndarray]]] = None  # (uv (N, 2), descriptors), lazily
    anchor_flow: Optional[tuple[np.ndarray, np.ndarray]] = None  # the anchor's tracks followed here: (uv, found)


@dataclass
class _Anchor:
    """One frame's corners followed through the frames after it (guess_anchor)."""

    points: np.ndarray  # (N, 3) back-projected, in the anchor frame's camera
    uv: np.ndarray  # (N, 2) float32, where the last remembered frame sees them
    pose: np.ndarray  # T_world_cam of the anchor frame
    start: int  # tracks when it was made


def rotation_angle_deg(rotation: np.ndarray) -> float:
    """Angle of a 3x3 rotation matrix, degrees."""
    cos = np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)))


def is_new_keyframe(last_keyframe_pose: np.ndarray, pose: np.ndarray, frames_since: int,
                    config: TrackingConfig) -> bool:
    """The keyframe policy: enough translation or rotation since the last keyframe (poses
    T_world_cam), or ``keyframe_max_gap`` frames since it."""
    motion = np.linalg.inv(last_keyframe_pose) @ pose
    return bool(
        np.linalg.norm(motion[:3, 3]) >= config.keyframe_translation
        or rotation_angle_deg(motion[:3, :3]) >= config.keyframe_rotation
        or frames_since >= config.keyframe_max_gap
    )


def images_at(frame: Frame, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """A frame's colour and depth at ``intrinsics``' size (area-averaged colour, nearest-neighbour
    depth: interpolated depth invents surfaces at edges); the frame's own arrays when already so."""
    size = (intrinsics.width, intrinsics.height)
    if (frame.rgb.shape[1], frame.rgb.shape[0]) == size:
        return frame.rgb, frame.depth
    return (cv2.resize(frame.rgb, size, interpolation=cv2.INTER_AREA),
            cv2.resize(frame.depth, size, interpolation=cv2.INTER_NEAREST))


def depth_millimetres(depth: np.ndarray) -> np.ndarray:
    """Depth in metres as the uint16 millimetres Open3D's odometry and TSDF take (0 = none)."""
    return np.clip(depth * 1000.0, 0, 65535).astype(np.uint16)


def backproject(uv: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """3-D points (camera frame, metres) of pixels ``uv`` (N, 2) with valid depth.

    Returns (points (M, 3), mask (N,) of the pixels used). Depth is looked up at the nearest pixel.
    """
    cols = np.clip(np.round(uv[:, 0]).astype(int), 0, depth.shape[1] - 1)
    rows = np.clip(np.round(uv[:, 1]).astype(int), 0, depth.shape[0] - 1)
    z = depth[rows, cols]
    mask = z > 0
    z = z[mask]
    x = (uv[mask, 0] - intrinsics.cx) * z / intrinsics.fx
    y = (uv[mask, 1] - intrinsics.cy) * z / intrinsics.fy
    return np.stack([x, y, z], axis=1), mask


def remap_weak_directions(dense: np.ndarray, guess: np.ndarray, projector: np.ndarray,
                          coupling: Optional[np.ndarray] = None, max_coupling_m: float = 0.0) -> np.ndarray:
    """``dense`` (T_ref_cur) with its motion along ``projector``'s directions replaced by that of
    ``guess``: the small left correction E = guess @ inv(dense) is projected and applied. With
    ``coupling`` (:func:`strong_translation_coupling`) the translations the surfaces pin follow the
    rotation taken from the guess, by at most ``max_coupling_m``: the correction turns the pose
    about the reference's origin, which swings the surfaces ahead off the position they pinned."""
    E = guess @ np.linalg.inv(dense)
    xi = np.concatenate([cv2.Rodrigues(E[:3, :3])[0][:, 0], E[:3, 3]])
    xi = projector @ xi
    if coupling is not None and max_coupling_m > 0:
        shift = coupling @ xi[:3]
        norm = float(np.linalg.norm(shift))
        xi[3:] += shift * min(1.0, max_coupling_m / norm) if norm > 0 else 0.0
    correction = np.eye(4)
    correction[:3, :3] = cv2.Rodrigues(xi[:3].reshape(3, 1))[0]
    correction[:3, 3] = xi[3:]
    return correction @ dense


class Tracker:
    """Online RGB-D tracker; call :meth:`track` with every frame in order."""

    # Statuses whose pose is a measurement of this frame: such a frame may renew the reference.
    _MEASURED = ("dense", "dense_only", "features", "degenerate", "relocalised")

    def __init__(self, intrinsics: Intrinsics, config: TrackingConfig, rate_hz: float,
                 verify_config: Optional[VerifyConfig] = None) -> None:
        """``verify_config``: the gates of relocalisation (``config.relocalise``), the loop
        verifier's (default: VerifyConfig's defaults)."""
        self.config = config
        self._relocaliser = None
        if config.relocalise:
            from slam.frontend.relocalise import Relocaliser  # here: slam.frontend.verify imports this module

            self._relocaliser = Relocaliser(intrinsics, config.relocalise_scale, verify_config or VerifyConfig(),
                                            config.relocalise_max_gap, config.relocalise_icp_iterations)
        self.full_intrinsics = intrinsics
        self.intrinsics = intrinsics.scaled(config.scale) if config.scale != 1 else intrinsics
        self.keyframe_intrinsics = (
            intrinsics.scaled(config.keyframe_scale) if config.keyframe_scale != 1 else intrinsics
        )
        self.rate_hz = rate_hz if rate_hz > 0 else 30.0
        self._K = o3c.Tensor(self.intrinsics.matrix, o3c.float64)
        self._method = {
            "point_to_plane": o3d.t.pipelines.odometry.Method.PointToPlane,
            "hybrid": o3d.t.pipelines.odometry.Method.Hybrid,
        }[config.method]
        self._criteria = [o3d.t.pipelines.odometry.OdometryConvergenceCriteria(int(n))
                          for n in config.odometry_iterations]
        # Open3D's defaults but for the correspondence distance, which the config sets. Below
        # Open3D's Huber delta of 5 cm the loss is least squares within the cut-off: the delta is
        # put at the cut-off, and Open3D's warning that the Huber norm "degenerates to L2", which
        # is the intent, kept off the terminal. A smaller delta was worse: tum_fr1_rpy tracking
        # only 0.031 -> 0.076 / 0.103 m at 2 / 1 cm (with the 7 cm cut-off).
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            self._loss = o3d.t.pipelines.odometry.OdometryLossParams(
                depth_outlier_trunc=config.odometry_distance,
                depth_huber_delta=min(0.05, config.odometry_distance), intensity_huber_delta=0.1
            )
        # SIFT is the guess (guess: sift) or the fallback where the flow finds no pose (a
        # jump too wide for it: sparse keyframes, a dropped frame).
        self._sift = cv2.SIFT_create(nfeatures=config.sift_features)
        self._matcher = cv2.BFMatcher(cv2.NORM_L2)
        # The local TSDF model, fused and raycast here or on a worker process; a renewal asked
        # for after frame k is used from frame k + 1 + reference_delay (slam.frontend.tracking_model).
        self._model = ModelRenewals(self.intrinsics, config, worker=config.model_worker)
        self._due: collections.deque = collections.deque()  # (index of the frame it is used from, colour)
        self._count = 0  # frames given to track()
        self._depth_mm: Optional[np.ndarray] = None  # the current frame's depth, as the model takes it
        self._rgb: Optional[np.ndarray] = None
        self._reference: Optional[o3d.t.geometry.RGBDImage] = None
        self._reference_pose = np.eye(4)
        self._weak: Optional[np.ndarray] = None  # projector onto the reference's weak directions
        self._coupling: Optional[np.ndarray] = None  # how its pinned translations follow a turn
        self._since_reference = 0
        self.references = 0
        self._source: Optional[o3d.t.geometry.RGBDImage] = None
        self._previous: Optional[_FeatureFrame] = None
        self._anchor: Optional[_Anchor] = None
        self._anchor_next: Optional[_Anchor] = None  # the anchor followed into the current frame
        self._previous_pose = np.eye(4)
        self._previous_timestamp = 0.0
        self._velocity = np.eye(4)  # last accepted motion, T_prev_cur
        self.segment = -1
        self._lost = 0
        self._keyframes = 0
        self._last_keyframe_pose: Optional[np.ndarray] = None
        self._last_keyframe_index = -1
        self.counts: dict[str, int] = {}

    # -- public -------------------------------------------------------------------------------
    def track(self, frame: Frame) -> TrackStep:
        """Track one frame; returns its pose (T_world_cam), status and, if any, its keyframe."""
        self._count += 1
        rgb, depth = images_at(frame, self.intrinsics)
        features = self._features(rgb, depth)
        self._anchor_next = None  # a lost frame's followed tracks are not where this one sees them
        if np.count_nonzero(depth) < self.config.min_valid_depth * depth.size:
            step = self._no_depth_step(frame, features)
        elif self._reference is None:
            self._set_input(rgb, depth)
            step = self._start_segment(frame, features, self._previous_pose)
        else:
            self._set_input(rgb, depth)
            step = self._track_step(frame, features)
        self.counts[step.status] = self.counts.get(step.status, 0) + 1
        keyframe = self._maybe_keyframe(frame, step)
        if keyframe is not None:
            step = TrackStep(**{**step.__dict__, "keyframe": keyframe})
        if self.config.guess_anchor and step.status in (*self._MEASURED, "first"):
            a = self._anchor
            if a is None or len(a.points) < max(3 * self.config.pnp_min_inliers, a.start // 2):
                self._anchor = self._new_anchor(features, step.pose)
        self._catch_up()
        if step.status in self._MEASURED:
            self._since_reference += 1
            # A relocalised frame is where the reference failed: the next frames track against it.
            if (keyframe is not None or self._since_reference >= self.config.reference_max_gap
                    or step.status == "relocalised"):
                self._renew_reference(step.pose)
        return step

    # -- internals ----------------------------------------------------------------------------
    def _features(self, rgb: np.ndarray, depth: np.ndarray) -> Optional[_FeatureFrame]:
        cfg = self.config
        if not cfg.features:
            return None
        features = _FeatureFrame(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), depth)
        if cfg.guess == "optical_flow":
            # Corners only where there is depth: the flow's start points are back-projected.
            corners = cv2.goodFeaturesToTrack(features.gray, cfg.features, 0.01, 7,
                                              mask=(depth > 0).astype(np.uint8))
            features.corners = np.zeros((0, 2), np.float32) if corners is None else corners.reshape(-1, 2)
        return features

    def _sift_of(self, features: _FeatureFrame) -> tuple[np.ndarray, Optional[np.ndarray]]:
        """SIFT keypoints (N, 2) and descriptors of a frame, computed once, when first asked."""
        if features.sift is None:
            keypoints, descriptors = self._sift.detectAndCompute(features.gray, None)
            uv = np.array([kp.pt for kp in keypoints], dtype=np.float64).reshape(-1, 2)
            features.sift = (uv, descriptors)
        return features.sift

    def _set_input(self, rgb: np.ndarray, depth: np.ndarray) -> None:
        depth_mm = depth_millimetres(depth)
        self._depth_mm, self._rgb = depth_mm, np.ascontiguousarray(rgb)
        self._source = o3d.t.geometry.RGBDImage(
            o3d.t.geometry.Image(o3c.Tensor(self._rgb)), o3d.t.geometry.Image(o3c.Tensor(depth_mm)),
        )

    @property
    def relocalisation_tries(self) -> int:
        """Frames registered through the verifier so far, placed or not."""
        return 0 if self._relocaliser is None else self._relocaliser.attempts

    def close(self) -> None:
        """Let the tracking model's worker go (to the next tracker of this process)."""
        self._due.clear()
        self._model.close()

    def _renew_reference(self, pose: np.ndarray) -> None:
        """Fuse the current frame into the tracking model at ``pose`` and raycast the model
        there: the reference the frames from ``reference_delay`` frames on are tracked against."""
        assert self._depth_mm is not None and self._source is not None
        hybrid = self.config.method == "hybrid"
        self._model.submit(self._depth_mm, self._rgb if hybrid else None, pose)
        self._due.append((self._count + self.config.reference_delay, self._source.color))
        self._since_reference = 0
        self.references += 1

    def _catch_up(self) -> None:
        """Track against the renewals due by this frame (asked for ``reference_delay`` + 1 or
        more frames ago): called where the reference is first needed in a frame, so that the
        worker's cast overlaps the motion guess, and at the end of every frame."""
        frame = self._count - 1
        while self._due and self._due[0][0] <= frame:
            self._use(self._model.next_result(), self._due.popleft()[1])

    def _use(self, cast: CastReference, colour) -> None:
        """Track against ``cast`` from now on (``colour``: the image point-to-plane ignores)."""
        if cast.colour is not None:
            colour = o3d.t.geometry.Image(o3c.Tensor(cast.colour))
        self._reference = o3d.t.geometry.RGBDImage(colour, o3d.t.geometry.Image(o3c.Tensor(cast.depth)))
        self._reference_pose = cast.pose.copy()
        self._weak = cast.weak
        self._coupling = cast.coupling

    def _start_segment(self, frame: Frame, features: Optional[_FeatureFrame], pose: np.ndarray) -> TrackStep:
        self.segment += 1
        self._model.reset()
        self._due.clear()
        self._renew_reference(pose)
        _, colour = self._due.pop()  # the first reference of a segment is used at once
        self._use(self._model.next_result(), colour)
        self._remember(frame, features, pose, np.eye(4))
        # A new segment always starts with a keyframe so that loop closure can reconnect it.
        self._last_keyframe_pose = None
        return TrackStep(frame.index, pose.copy(), "first", self.segment)

    def _remember(self, frame: Frame, features: Optional[_FeatureFrame], pose: np.ndarray, motion: np.ndarray) -> None:
        # The anchor's tracks must be where this frame sees them: followed here, or dropped.
        self._anchor, self._anchor_next = self._anchor_next, None
        self._previous = features
        self._previous_pose = pose.copy()
        self._previous_timestamp = frame.timestamp
        self._velocity = motion
        if self._relocaliser is not None:
            self._relocaliser.remember(frame, pose)

    def _track_step(self, frame: Frame, features: Optional[_FeatureFrame]) -> TrackStep:
        cfg = self.config
        dt = frame.timestamp - self._previous_timestamp
        if dt <= 0:
            dt = 1.0 / self.rate_hz
        guess, inliers = self._feature_guess(features)
        chained = self._previous_pose @ (guess if guess is not None else self._velocity_for(dt))
        anchored = self._anchored_pose(features) if cfg.guess_anchor and guess is not None else None
        # The anchored pose, where there is one, is the guess: its error does not grow frame by
        # frame (along a wall the dense step keeps the weak directions of the guess).
        base = anchored if anchored is not None else chained
        fitness, dense_pose = self._dense(frame, base)
        if dense_pose is None or fitness < cfg.min_fitness:
            # Too little overlap with the reference (a wide jump): raycast the model at the
            # guess instead, as a frame-to-model tracker does every frame, and try once more.
            assert self._depth_mm is not None and self._source is not None
            weak, coupling = self._weak, self._coupling
            self._use(self._model.cast(self._depth_mm, base), self._source.color)
            self._since_reference = 0
            if self._weak is None:
                # The same surfaces seen from a guessed pose pin nothing more (the cast's edges
                # only seem to): a weak reference stays weak.
                self._weak, self._coupling = weak, coupling
            fitness, dense_pose = self._dense(frame, base)

        pose, status = None, "lost"
        log.debug("frame %d: fitness %.2f, %d feature inliers, guess %s", frame.index, fitness, inliers,
                  guess is not None)
        if guess is None and self._relocaliser is not None:
            # No feature guess, so nothing to check the dense step against: a jump too wide for
            # the flow and SIFT, where the dense step, started from the damped velocity, often
            # stays near it (on tum_fr3_cabinet_keyframes such steps were 12-29 cm off, each as
            # wrong as the motion was long). Registration through the verifier's gates first.
            pose, status, inliers = self._relocalised(frame, dt, inliers)
        if pose is None and dense_pose is not None and fitness >= cfg.min_fitness:
            candidate, kind = dense_pose, ("dense" if guess is not None else "dense_only")
            if self._weak is not None:
                # The reference pins some directions only weakly (the dense step may slide
                # freely along them): those come from the guess, or nothing does.
                if guess is None:
                    candidate = None
                    log.info("frame %d: the dense step is ill-conditioned (a single plane?) and "
                             "there is no feature guess", frame.index)
                else:
                    inverse_reference = np.linalg.inv(self._reference_pose)
                    candidate = self._reference_pose @ remap_weak_directions(
                        inverse_reference @ dense_pose, inverse_reference @ base, self._weak,
                        self._coupling, cfg.remap_coupling_max_m,
                    )
                    kind = "degenerate"
            # A dense pose may disagree with an anchored guess whose tracks have gone bad (fast
            # turns): it is kept if it agrees with the chained guess instead. On a degenerate frame
            # the dense step's strong directions can slide too: optionally it must also explain the
            # anchor's feature tracks nearly as well as the guess does.
            if (candidate is not None and kind == "degenerate" and anchored is not None
                    and cfg.degenerate_max_reprojection_px > 0
                    and self._track_error(candidate) > self._track_error(anchored) + cfg.degenerate_max_reprojection_px):
                candidate = None
            if (candidate is not None and self._plausible(candidate, dt)
                    and (guess is None or self._agrees(candidate, base)
                         or (anchored is not None and self._agrees(candidate, chained)))):
                pose, status = candidate, kind
        if pose is None and guess is not None and self._plausible(base, dt):
            pose, status = base, "features"
        if pose is None and guess is not None and self._relocaliser is not None:  # (without a guess: tried above)
            pose, status, inliers = self._relocalised(frame, dt, inliers)
        if pose is None:
            return self._lost_step(frame, features, dt, fitness, inliers)
        motion = np.linalg.inv(self._previous_pose) @ pose
        # Relocalised after lost frames, the motion spans several frame times: no velocity to go on.
        self._remember(frame, features, pose, np.eye(4) if status == "relocalised" and self._lost else motion)
        self._lost = 0
        return TrackStep(frame.index, pose, status, self.segment, fitness, inliers)

    def _relocalised(self, frame: Frame, dt: float, inliers: int) -> tuple[Optional[np.ndarray], str, int]:
        """(pose, "relocalised", its PnP inliers) where the frame registers against the last placed
        one and the motion is plausible, else (None, "lost", ``inliers``)."""
        placed = self._relocaliser.register(frame)
        if placed is None or not self._plausible(placed[0], dt):
            return None, "lost", inliers
        pose, edge = placed
        return pose, "relocalised", int(edge.stats.get("inliers", 0))

    def _dense(self, frame: Frame, base: np.ndarray) -> tuple[float, Optional[np.ndarray]]:
        """Dense refinement of ``base`` (T_world_cam) against the reference: (fitness, pose)."""
        cfg = self.config
        self._catch_up()
        try:
            result = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
                self._source, self._reference, self._K,
                o3c.Tensor(np.linalg.inv(self._reference_pose) @ base),
                1000.0, cfg.depth_max, self._criteria, self._method, self._loss,
            )
        except RuntimeError as exc:  # Open3D raises on a singular system (no overlap)
            log.debug("frame %d: dense tracking failed: %s", frame.index, exc)
            return 0.0, None
        return float(result.fitness), self._reference_pose @ result.transformation.cpu().numpy()

    def _no_depth_step(self, frame: Frame, features: Optional[_FeatureFrame]) -> TrackStep:
        """Too little depth to fuse or to anchor anything: localise by features if possible."""
        if self._reference is not None:
            guess, inliers = self._feature_guess(features)
            dt = max(frame.timestamp - self._previous_timestamp, 1e-6)
            if guess is not None and self._plausible(self._previous_pose @ guess, dt):
                return TrackStep(frame.index, self._previous_pose @ guess, "no_depth", self.segment, 0.0, inliers)
            return self._lost_step(frame, features, dt, 0.0, inliers, can_restart=False)
        log.info("frame %d: no usable depth before tracking started; skipped", frame.index)
        return TrackStep(frame.index, self._previous_pose.copy(), "lost", self.segment)

    def _lost_step(self, frame: Frame, features: Optional[_FeatureFrame], dt: float,
                   fitness: float, inliers: int, can_restart: bool = True) -> TrackStep:
        """No plausible pose: report it, never chain it; after a few such frames start anew."""
        self._lost += 1
        predicted = self._previous_pose @ self._velocity_for(dt)
        if self._lost <= self.config.max_lost_frames or not can_restart:
            # Keep the model and the last good frame: the next frame may track again (blur passes).
            log.info("frame %d: tracking failed (fitness %.2f, %d feature inliers), %d in a row",
                     frame.index, fitness, inliers, self._lost)
            return TrackStep(frame.index, predicted, "lost", self.segment, fitness, inliers)
        log.warning(
            "frame %d (t=%.3f): tracking lost for %d frames; starting segment %d (its link to the "
            "previous one is left to loop closure)",
            frame.index, frame.timestamp, self._lost, self.segment + 1,
        )
        self._lost = 0
        step = self._start_segment(frame, features, predicted)
        return TrackStep(frame.index, step.pose, "new_segment", step.segment, fitness, inliers)

    def _track_error(self, pose: np.ndarray) -> float:
        """RMS reprojection error (px) of the anchor's inlier tracks in the current frame if the
        camera were at ``pose`` (T_world_cam)."""
        anchor = self._anchor_next
        T = np.linalg.inv(pose) @ anchor.pose
        p = anchor.points @ T[:3, :3].T + T[:3, 3]
        K = self.intrinsics
        z = np.maximum(p[:, 2], 1e-6)  # a point behind the camera counts as far off, not as a warning
        uv = np.column_stack([K.fx * p[:, 0] / z + K.cx, K.fy * p[:, 1] / z + K.cy])
        return float(np.sqrt(np.mean(np.sum((uv - anchor.uv) ** 2, axis=1))))

    def _agrees(self, a: np.ndarray, b: np.ndarray) -> bool:
        delta = np.linalg.inv(a) @ b
        return (
            np.linalg.norm(delta[:3, 3]) <= self.config.max_guess_translation
            and rotation_angle_deg(delta[:3, :3]) <= self.config.max_guess_rotation
        )

    def _velocity_for(self, dt: float) -> np.ndarray:
        # Constant velocity, but damped: a wrong guess costs more than no guess.
        motion = np.eye(4)
        motion[:3, 3] = 0.5 * self._velocity[:3, 3]
        return motion

    def _plausible(self, pose: np.ndarray, dt: float) -> bool:
        motion = np.linalg.inv(self._previous_pose) @ pose
        speed = np.linalg.norm(motion[:3, 3]) / dt
        turn = rotation_angle_deg(motion[:3, :3]) / dt
        return speed <= self.config.max_speed and turn <= self.config.max_angular_speed

    def _feature_guess(self, current: Optional[_FeatureFrame]) -> tuple[Optional[np.ndarray], int]:
        """T_prev_cur from PnP on the previous frame's back-projected features, or None: optical
        flow first (guess: optical_flow), SIFT matches where it finds no pose."""
        previous = self._previous
        if current is None or previous is None:
            return None, 0
        inliers = 0
        if previous.corners is not None:
            guess, inliers = self._pnp(previous, *self._flow(previous, current))
            if guess is not None:
                return guess, inliers
        guess, sift_inliers = self._pnp(previous, *self._sift_matches(previous, current))
        return guess, max(inliers, sift_inliers)

    def _new_anchor(self, features: Optional[_FeatureFrame], pose: np.ndarray) -> Optional[_Anchor]:
        if features is None or features.corners is None or len(features.corners) == 0:
            return None
        points, mask = backproject(features.corners.astype(np.float64), features.depth, self.intrinsics)
        if len(points) < self.config.pnp_min_inliers:
            return None
        return _Anchor(points, features.corners[mask].astype(np.float32), pose.copy(), len(points))

    def _anchored_pose(self, current: Optional[_FeatureFrame]) -> Optional[np.ndarray]:
        """T_world_cam of the current frame from PnP of the anchor's points, seen where the flow
        takes its tracks; the surviving inlier tracks become the anchor if the frame is kept."""
        anchor = self._anchor
        if anchor is None or current is None or current.anchor_flow is None:
            return None
        end, found = current.anchor_flow  # followed by _flow, with the previous frame's corners
        points, uv = anchor.points[found], end[found].astype(np.float64)
        T_cur_anchor, inl = self._solve_pnp(points, uv)
        if T_cur_anchor is None:
            return None
        self._anchor_next = _Anchor(points[inl], uv[inl].astype(np.float32), anchor.pose, anchor.start)
        return anchor.pose @ np.linalg.inv(T_cur_anchor)

    def _flow(self, previous: _FeatureFrame, current: _FeatureFrame) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (previous, current) of the previous frame's corners followed by pyramidal
        Lucas-Kanade flow. The anchor's tracks (guess_anchor) are followed in the same call (the
        flow of each point is independent of the others; the image pyramids are built once) and
        left in ``current.anchor_flow``."""
        anchor = self._anchor if self.config.guess_anchor else None
        n = len(previous.corners)
        start = previous.corners.astype(np.float32).reshape(-1, 2)
        if anchor is not None:
            start = np.concatenate([start, anchor.uv.reshape(-1, 2)])
        if len(start) == 0:
            return np.zeros((0, 2)), np.zeros((0, 2))
        end, found, _ = cv2.calcOpticalFlowPyrLK(
            previous.gray, current.gray, start.reshape(-1, 1, 2), None, winSize=(21, 21), maxLevel=3,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.03),
        )
        end, found = end.reshape(-1, 2), found.reshape(-1).astype(bool)
        if anchor is not None:
            current.anchor_flow = (end[n:], found[n:])
        end, found = end[:n], found[:n]
        return previous.corners[found].astype(np.float64), end[found].astype(np.float64)

    def _sift_matches(self, previous: _FeatureFrame, current: _FeatureFrame) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (previous, current) of ratio-test SIFT matches."""
        cfg = self.config
        none = np.zeros((0, 2)), np.zeros((0, 2))
        prev_uv, prev_desc = self._sift_of(previous)
        cur_uv, cur_desc = self._sift_of(current)
        if cur_desc is None or prev_desc is None or len(cur_desc) < cfg.pnp_min_inliers or len(prev_desc) < 2:
            return none
        matches = self._matcher.knnMatch(cur_desc, prev_desc, k=2)
        pairs = [
            (m[0].queryIdx, m[0].trainIdx)
            for m in matches
            if len(m) == 2 and m[0].distance < cfg.ratio_test * m[1].distance
        ]
        if len(pairs) < cfg.pnp_min_inliers:
            return none
        q_idx, t_idx = np.array(pairs).T
        return prev_uv[t_idx], cur_uv[q_idx]

    def _pnp(self, previous: _FeatureFrame, prev_uv: np.ndarray, cur_uv: np.ndarray) -> tuple[Optional[np.ndarray], int]:
        """T_prev_cur from PnP RANSAC on ``prev_uv`` back-projected with the previous depth and
        seen at ``cur_uv``, or None."""
        cfg = self.config
        if len(prev_uv) < cfg.pnp_min_inliers:
            return None, 0
        points3d, mask = backproject(prev_uv, previous.depth, self.intrinsics)
        T_cur_prev, inl = self._solve_pnp(points3d, cur_uv[mask])
        if T_cur_prev is None:
            return None, len(inl)
        return np.linalg.inv(T_cur_prev), len(inl)

    def _solve_pnp(self, points3d: np.ndarray, points2d: np.ndarray) -> tuple[Optional[np.ndarray], np.ndarray]:
        """T_cam_points (4x4) from PnP RANSAC then iterative refinement on the inliers, and the
        inlier indices; None (with what inliers there were) below pnp_min_inliers."""
        cfg = self.config
        none = np.zeros(0, np.int64)
        if len(points3d) < cfg.pnp_min_inliers:
            return None, none
        K = self.intrinsics.matrix
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            points3d, points2d, K, None, reprojectionError=cfg.pnp_reprojection_px,
            iterationsCount=200, flags=cv2.SOLVEPNP_EPNP,
        )
        if not ok or inliers is None or len(inliers) < cfg.pnp_min_inliers:
            return None, none if inliers is None else inliers[:, 0]
        inl = inliers[:, 0]
        ok, rvec, tvec = cv2.solvePnP(points3d[inl], points2d[inl], K, None, rvec, tvec,
                                      useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rvec)[0]
        T[:3, 3] = tvec[:, 0]
        return T, inl

    def _maybe_keyframe(self, frame: Frame, step: TrackStep) -> Optional[Keyframe]:
        cfg = self.config
        if step.status in ("lost", "no_depth"):  # no place to anchor the map
            return None
        if self._last_keyframe_pose is not None and not is_new_keyframe(
            self._last_keyframe_pose, step.pose, frame.index - self._last_keyframe_index, cfg
        ):
            return None
        k = self.keyframe_intrinsics
        rgb, depth = images_at(frame, k)
        if rgb is frame.rgb:  # a keyframe keeps its own images
            rgb, depth = rgb.copy(), depth.copy()
        keyframe = Keyframe(
            id=self._keyframes, frame_index=frame.index, timestamp=frame.timestamp,
            pose=step.pose.copy(), rgb=rgb, depth=depth, intrinsics=k, segment=step.segment,
        )
        self._keyframes += 1
        self._last_keyframe_pose = step.pose.copy()
        self._last_keyframe_index = frame.index
        return keyframe

@dataclass(frozen=True)
class KeyframeLink:
    """The tracked relative pose between consecutive keyframes i < j (T_ij = inv(T_i) @ T_j).

    kind: "odometry" (tracked through), or "segment_link" (tracking was lost in between, the
    relative pose is only a prediction, and information is left for the pose graph to weaken).
    """

    i: int
    j: int
    T_ij: np.ndarray
    information: np.ndarray
    kind: str


@dataclass
class TrackingOutput:
    """Everything tracking produced for a sequence.

    frame_poses: (N, 4, 4) T_world_cam of every frame; statuses: per-frame TrackStep.status;
    frame_keyframe: (N,) id of the keyframe each frame hangs from (its pose is kept relative
    to it after optimisation); keyframes and the links between consecutive ones.
    """

    frame_poses: np.ndarray
    timestamps: np.ndarray
    statuses: list[str]
    frame_keyframe: np.ndarray
    keyframes: list[Keyframe]
    links: list[KeyframeLink]
    counts: dict[str, int] = field(default_factory=dict)
    segments: int = 1
    seconds: float = 0.0
    references: int = 0  # how often the tracking model was fused and raycast
    relocalisation_tries: int = 0  # frames registered through the verifier (status "relocalised" where it passed)

    @property
    def lost_frames(self) -> int:
        return sum(s in ("lost", "new_segment") for s in self.statuses)


def keyframe_information(source: Keyframe, target: Keyframe, T_target_source: np.ndarray,
                         distance: float, depth_max: float) -> np.ndarray:
    """6x6 information matrix of the registration of ``source`` onto ``target`` (Open3D's
    ordering: rotation then translation), from their depth images and relative pose."""
    k = o3c.Tensor(source.intrinsics.matrix, o3c.float64)

    def image(depth: np.ndarray) -> o3d.t.geometry.Image:
        return o3d.t.geometry.Image(o3c.Tensor(depth_millimetres(depth)))

    try:
        info = o3d.t.pipelines.odometry.compute_odometry_information_matrix(
            image(source.depth), image(target.depth), k, o3c.Tensor(T_target_source), distance, 1000.0, depth_max
        ).numpy()
    except RuntimeError:
        info = np.zeros((6, 6))
    return info


def track_dataset(dataset, config: TrackingConfig, progress: bool = False, prefetch: int = 8,
                  on_keyframe: Optional[Callable[[Keyframe], None]] = None,
                  verify_config: Optional[VerifyConfig] = None) -> TrackingOutput:
    """Track every frame of ``dataset`` (the RGBDDataset contract) and link its keyframes,
    with ``prefetch`` frames decoded ahead on a second thread (0: none); ``on_keyframe`` is
    called with every new keyframe as it is made."""
    import time

    from tqdm import tqdm

    start = time.perf_counter()
    tracker = Tracker(dataset.intrinsics, config, dataset.rate_hz, verify_config)
    n = len(dataset)
    poses = np.zeros((n, 4, 4))
    statuses: list[str] = []
    frame_keyframe = np.full(n, -1, dtype=int)
    keyframes: list[Keyframe] = []
    frames = prefetched(dataset, prefetch)
    try:
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            for k, frame in enumerate(tqdm(frames, total=n, desc="tracking", unit="frame", disable=not progress)):
                step = tracker.track(frame)
                poses[k] = step.pose
                statuses.append(step.status)
                if step.keyframe is not None:
                    keyframes.append(step.keyframe)
                    if on_keyframe is not None:
                        on_keyframe(step.keyframe)
                frame_keyframe[k] = keyframes[-1].id if keyframes else -1
    finally:
        tracker.close()
    links = []
    for a, b in zip(keyframes, keyframes[1:]):
        T_ab = np.linalg.inv(a.pose) @ b.pose
        # A break anywhere between a and b means their relative pose is a guess, not a measurement.
        broken = b.segment != a.segment or any(
            s in ("lost", "new_segment") for s in statuses[a.frame_index + 1 : b.frame_index + 1]
        )
        info = np.zeros((6, 6)) if broken else keyframe_information(
            b, a, T_ab, config.odometry_distance, config.depth_max
        )
        links.append(KeyframeLink(a.id, b.id, T_ab, info, "segment_link" if broken else "odometry"))
    return TrackingOutput(
        frame_poses=poses,
        timestamps=np.asarray(dataset.timestamps, dtype=np.float64),
        statuses=statuses,
        frame_keyframe=frame_keyframe,
        keyframes=keyframes,
        links=links,
        counts=dict(tracker.counts),
        segments=tracker.segment + 1,
        seconds=time.perf_counter() - start,
        references=tracker.references,
        relocalisation_tries=tracker.relocalisation_tries,
    )

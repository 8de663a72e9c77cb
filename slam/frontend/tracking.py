"""RGB-D tracking: feature-based motion guess, dense frame-to-model refinement, keyframes.

Per frame (online):
1. a motion guess from SIFT matches of the previous frame back-projected with its depth and
   solved by PnP with RANSAC (OpenCV) — dense odometry alone under-rotates on fast turns
   (measured on tum_fr1_rpy: 0.46 m ATE without a guess, 0.03 m with it);
2. dense refinement against a raycast of the local TSDF model at the guessed pose
   (Open3D ``t.pipelines.slam.Model``, point-to-plane or hybrid);
3. a plausibility check: enough fitness, motion within what the frame rate allows, and dense
   refinement agreeing with the feature guess; otherwise the feature guess alone is taken,
   and when neither holds, tracking is *lost*: the step is never chained as identity; a new
   segment starts (its own model) and the break is recorded for the pose graph.

Keyframes are taken by motion (translation / rotation since the last keyframe) or after a
maximum number of frames; each keeps a downscaled copy of its images for loop closure.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Optional

import cv2
import numpy as np
import open3d as o3d
import open3d.core as o3c
from slam.config import TrackingConfig
from slam.types import Frame, Intrinsics, Keyframe

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrackStep:
    """The outcome of tracking one frame.

    status: "first" (first frame), "dense" (feature guess + dense refinement accepted),
    "features" (dense rejected, feature guess kept), "dense_only" (no feature guess, dense
    accepted), "lost" (nothing plausible: the pose is only a prediction, the frame is not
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
    keypoints: np.ndarray  # (N, 2) pixel coordinates at tracking scale
    descriptors: Optional[np.ndarray]
    depth: np.ndarray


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


class Tracker:
    """Online RGB-D tracker; call :meth:`track` with every frame in order."""

    def __init__(self, intrinsics: Intrinsics, config: TrackingConfig, rate_hz: float) -> None:
        self.config = config
        self.full_intrinsics = intrinsics
        self.intrinsics = intrinsics.scaled(config.scale) if config.scale != 1 else intrinsics
        self.keyframe_intrinsics = (
            intrinsics.scaled(config.keyframe_scale) if config.keyframe_scale != 1 else intrinsics
        )
        self.rate_hz = rate_hz if rate_hz > 0 else 30.0
        self._device = o3c.Device("CPU:0")
        self._K = o3c.Tensor(self.intrinsics.matrix, o3c.float64)
        self._method = {
            "point_to_plane": o3d.t.pipelines.odometry.Method.PointToPlane,
            "hybrid": o3d.t.pipelines.odometry.Method.Hybrid,
        }[config.method]
        self._sift = cv2.SIFT_create(nfeatures=config.features) if config.features else None
        self._matcher = cv2.BFMatcher(cv2.NORM_L2)
        self._frame = o3d.t.pipelines.slam.Frame(self.intrinsics.height, self.intrinsics.width, self._K, self._device)
        self._raycast = o3d.t.pipelines.slam.Frame(self.intrinsics.height, self.intrinsics.width, self._K, self._device)
        self._model: Optional[o3d.t.pipelines.slam.Model] = None
        self._model_frames = 0
        self._previous: Optional[_FeatureFrame] = None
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
        rgb, depth = self._resize(frame)
        features = self._features(rgb, depth)
        if np.count_nonzero(depth) < self.config.min_valid_depth * depth.size:
            step = self._no_depth_step(frame, features)
        elif self._model is None:
            self._set_input(rgb, depth)
            step = self._start_segment(frame, features, self._previous_pose)
        else:
            self._set_input(rgb, depth)
            step = self._track_step(frame, features)
        self.counts[step.status] = self.counts.get(step.status, 0) + 1
        keyframe = self._maybe_keyframe(frame, step)
        if keyframe is not None:
            step = TrackStep(**{**step.__dict__, "keyframe": keyframe})
        return step

    # -- internals ----------------------------------------------------------------------------
    def _resize(self, frame: Frame) -> tuple[np.ndarray, np.ndarray]:
        k = self.intrinsics
        if (frame.rgb.shape[1], frame.rgb.shape[0]) == (k.width, k.height):
            return frame.rgb, frame.depth
        rgb = cv2.resize(frame.rgb, (k.width, k.height), interpolation=cv2.INTER_AREA)
        depth = cv2.resize(frame.depth, (k.width, k.height), interpolation=cv2.INTER_NEAREST)
        return rgb, depth

    def _features(self, rgb: np.ndarray, depth: np.ndarray) -> Optional[_FeatureFrame]:
        if self._sift is None:
            return None
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        keypoints, descriptors = self._sift.detectAndCompute(gray, None)
        uv = np.array([kp.pt for kp in keypoints], dtype=np.float64).reshape(-1, 2)
        return _FeatureFrame(uv, descriptors, depth)

    def _set_input(self, rgb: np.ndarray, depth: np.ndarray) -> None:
        depth_mm = np.clip(depth * 1000.0, 0, 65535).astype(np.uint16)
        self._frame.set_data_from_image("depth", o3d.t.geometry.Image(o3c.Tensor(depth_mm)))
        self._frame.set_data_from_image("color", o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(rgb))))

    def _new_model(self, pose: np.ndarray) -> None:
        cfg = self.config
        self._model = o3d.t.pipelines.slam.Model(
            cfg.voxel_size, 16, cfg.block_count, o3c.Tensor(pose), self._device
        )
        self._model_frames = 0

    def _integrate(self, pose: np.ndarray) -> None:
        cfg = self.config
        assert self._model is not None
        self._model.update_frame_pose(self._model_frames, o3c.Tensor(pose))
        self._model.integrate(self._frame, 1000.0, cfg.depth_max, cfg.trunc_voxel_multiplier)
        self._model_frames += 1

    def _start_segment(self, frame: Frame, features: Optional[_FeatureFrame], pose: np.ndarray) -> TrackStep:
        self.segment += 1
        self._new_model(pose)
        self._integrate(pose)
        self._remember(frame, features, pose, np.eye(4))
        # A new segment always starts with a keyframe so that loop closure can reconnect it.
        self._last_keyframe_pose = None
        return TrackStep(frame.index, pose.copy(), "first", self.segment)

    def _remember(self, frame: Frame, features: Optional[_FeatureFrame], pose: np.ndarray, motion: np.ndarray) -> None:
        self._previous = features
        self._previous_pose = pose.copy()
        self._previous_timestamp = frame.timestamp
        self._velocity = motion

    def _track_step(self, frame: Frame, features: Optional[_FeatureFrame]) -> TrackStep:
        cfg = self.config
        dt = frame.timestamp - self._previous_timestamp
        if dt <= 0:
            dt = 1.0 / self.rate_hz
        guess, inliers = self._feature_guess(features)
        base = self._previous_pose @ (guess if guess is not None else self._velocity_for(dt))
        assert self._model is not None
        # Open3D's model counts frames from its own start: a fresh model given a first id of 2
        # or more raycasts nothing (measured in 0.20), so ids are per model, not dataset indices.
        self._model.update_frame_pose(self._model_frames, o3c.Tensor(base))
        self._model.synthesize_model_frame(
            self._raycast, 1000.0, cfg.depth_min, cfg.depth_max, cfg.trunc_voxel_multiplier,
            cfg.method == "hybrid",
        )
        fitness, dense_pose = 0.0, None
        try:
            result = self._model.track_frame_to_model(
                self._frame, self._raycast, 1000.0, cfg.depth_max, cfg.odometry_distance, self._method
            )
            fitness = float(result.fitness)
            dense_pose = base @ result.transformation.cpu().numpy()
        except RuntimeError as exc:  # Open3D raises on a singular system (no overlap)
            log.debug("frame %d: dense tracking failed: %s", frame.index, exc)

        pose, status = None, "lost"
        log.debug("frame %d: fitness %.2f, %d feature inliers, guess %s", frame.index, fitness, inliers,
                  guess is not None)
        if dense_pose is not None and fitness >= cfg.min_fitness and self._plausible(dense_pose, dt):
            agrees = guess is None or self._agrees(dense_pose, base)
            if agrees:
                pose, status = dense_pose, ("dense" if guess is not None else "dense_only")
        if pose is None and guess is not None and self._plausible(base, dt):
            pose, status = base, "features"
        if pose is None:
            return self._lost_step(frame, features, dt, fitness, inliers)
        self._lost = 0
        motion = np.linalg.inv(self._previous_pose) @ pose
        self._integrate(pose)
        self._remember(frame, features, pose, motion)
        return TrackStep(frame.index, pose, status, self.segment, fitness, inliers)

    def _no_depth_step(self, frame: Frame, features: Optional[_FeatureFrame]) -> TrackStep:
        """Too little depth to fuse or to anchor anything: localise by features if possible."""
        if self._model is not None:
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
        """T_prev_cur from PnP on the previous frame's back-projected features, or None."""
        cfg = self.config
        previous = self._previous
        if current is None or previous is None or current.descriptors is None or previous.descriptors is None:
            return None, 0
        if len(current.descriptors) < cfg.pnp_min_inliers or len(previous.descriptors) < 2:
            return None, 0
        matches = self._matcher.knnMatch(current.descriptors, previous.descriptors, k=2)
        pairs = [
            (m[0].queryIdx, m[0].trainIdx)
            for m in matches
            if len(m) == 2 and m[0].distance < cfg.ratio_test * m[1].distance
        ]
        if len(pairs) < cfg.pnp_min_inliers:
            return None, 0
        q_idx, t_idx = np.array(pairs).T
        points3d, mask = backproject(previous.keypoints[t_idx], previous.depth, self.intrinsics)
        points2d = current.keypoints[q_idx][mask]
        if len(points3d) < cfg.pnp_min_inliers:
            return None, 0
        K = self.intrinsics.matrix
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            points3d, points2d, K, None, reprojectionError=cfg.pnp_reprojection_px,
            iterationsCount=200, flags=cv2.SOLVEPNP_EPNP,
        )
        if not ok or inliers is None or len(inliers) < cfg.pnp_min_inliers:
            return None, 0 if inliers is None else len(inliers)
        inl = inliers[:, 0]
        ok, rvec, tvec = cv2.solvePnP(points3d[inl], points2d[inl], K, None, rvec, tvec,
                                      useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
        T_cur_prev = np.eye(4)
        T_cur_prev[:3, :3] = cv2.Rodrigues(rvec)[0]
        T_cur_prev[:3, 3] = tvec[:, 0]
        return np.linalg.inv(T_cur_prev), len(inl)

    def _maybe_keyframe(self, frame: Frame, step: TrackStep) -> Optional[Keyframe]:
        cfg = self.config
        if step.status in ("lost", "no_depth"):  # no place to anchor the map
            return None
        if self._last_keyframe_pose is not None and not is_new_keyframe(
            self._last_keyframe_pose, step.pose, frame.index - self._last_keyframe_index, cfg
        ):
            return None
        k = self.keyframe_intrinsics
        if (frame.rgb.shape[1], frame.rgb.shape[0]) != (k.width, k.height):
            rgb = cv2.resize(frame.rgb, (k.width, k.height), interpolation=cv2.INTER_AREA)
            depth = cv2.resize(frame.depth, (k.width, k.height), interpolation=cv2.INTER_NEAREST)
        else:
            rgb, depth = frame.rgb.copy(), frame.depth.copy()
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

    @property
    def lost_frames(self) -> int:
        return sum(s in ("lost", "new_segment") for s in self.statuses)


def keyframe_information(source: Keyframe, target: Keyframe, T_target_source: np.ndarray,
                         distance: float, depth_max: float) -> np.ndarray:
    """6x6 information matrix of the registration of ``source`` onto ``target`` (Open3D's
    ordering: rotation then translation), from their depth images and relative pose."""
    k = o3c.Tensor(source.intrinsics.matrix, o3c.float64)

    def image(depth: np.ndarray) -> o3d.t.geometry.Image:
        return o3d.t.geometry.Image(o3c.Tensor(np.clip(depth * 1000.0, 0, 65535).astype(np.uint16)))

    try:
        info = o3d.t.pipelines.odometry.compute_odometry_information_matrix(
            image(source.depth), image(target.depth), k, o3c.Tensor(T_target_source), distance, 1000.0, depth_max
        ).numpy()
    except RuntimeError:
        info = np.zeros((6, 6))
    return info


def track_dataset(dataset, config: TrackingConfig, progress: bool = False) -> TrackingOutput:
    """Track every frame of ``dataset`` (the RGBDDataset contract) and link its keyframes."""
    import time

    from tqdm import tqdm

    start = time.perf_counter()
    tracker = Tracker(dataset.intrinsics, config, dataset.rate_hz)
    n = len(dataset)
    poses = np.zeros((n, 4, 4))
    statuses: list[str] = []
    frame_keyframe = np.full(n, -1, dtype=int)
    keyframes: list[Keyframe] = []
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        for k, frame in enumerate(tqdm(dataset, total=n, desc="tracking", unit="frame", disable=not progress)):
            step = tracker.track(frame)
            poses[k] = step.pose
            statuses.append(step.status)
            if step.keyframe is not None:
                keyframes.append(step.keyframe)
            frame_keyframe[k] = keyframes[-1].id if keyframes else -1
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
    )

"""Loop verification: a candidate becomes a LoopEdge only after geometry agrees.

For a candidate (i, j):
1. affine-invariant keypoints (ASIFT: ``cv2.AffineFeature`` over SIFT) of both keyframes,
   computed once per keyframe and cached — ASIFT costs ~0.3 s at 320x240, so it runs only
   for keyframes that are loop candidates;
2. FLANN matching with Lowe's ratio test and a mutual check;
3. the matched keypoints of i back-projected with i's depth, and PnP with LO-RANSAC
   (pycolmap ``estimate_and_refine_absolute_pose``; COLMAP puts pixel centres at +0.5, so
   the principal point and the points are both shifted by half a pixel);
4. coloured ICP of the two RGB-D point clouds from the PnP pose (point-to-plane alone slides
   along walls), and its 6x6 information matrix;
5. gates: inlier count and ratio, ICP fitness and RMSE, how far ICP moved the PnP pose, and
   the conditioning of the information matrix (a degenerate view — one wall — is refused);
6. point-to-plane ICP on depth alone from the coloured result (``refine: depth``, the
   default): the edge then measures depth geometry, as the odometry does; colour misaligned
   with depth (two unregistered cameras, or depth stamped ~30 ms late as in TUM fr1) only
   guides the start. The gap between the two refinements is the cross-check;
7. the edge's accuracy: the information matrix scaled so that the edge is trusted no further
   than ``edge_sigma_*`` or the cross-check gap, whichever is larger
   (:func:`slam.backend.acceptance.capped_covariance`).

The result is a :class:`LoopEdge` with ``T_ij = inv(T_world_i) @ T_world_j`` or a
:class:`Rejection` naming the gate that failed; rejections are counted, never silent.
"""

from __future__ import annotations

import dataclasses
import logging
import re
import time
from dataclasses import dataclass, field
from typing import Optional, Union

import cv2
import numpy as np
import open3d as o3d
import pycolmap

from slam.backend.acceptance import capped_covariance, information_of
from slam.config import VerifyConfig
from slam.frontend.features import extract
from slam.frontend.tracking import backproject, rotation_angle_deg
from slam.types import Keyframe, LoopCandidate, LoopEdge, Rejection

log = logging.getLogger(__name__)


@dataclass
class _Features:
    keypoints: np.ndarray  # (N, 2) pixels at keyframe scale
    descriptors: np.ndarray  # (N, 128) float32


@dataclass
class Verifier:
    """Verifies candidates between keyframes; caches features and point clouds per keyframe
    and the outcome of every pair, so modes compared on the same keyframes verify a pair once.

    feature_seconds[keyframe id] and pair_seconds[(i, j)] record what the work cost when it was
    done, so :meth:`cost` can charge a set of pairs what it would cost without the caches.
    """

    keyframes: list[Keyframe]
    config: VerifyConfig
    _features: dict[int, _Features] = field(default_factory=dict)
    _clouds: dict[int, o3d.geometry.PointCloud] = field(default_factory=dict)
    _results: dict[tuple[int, int], Union[LoopEdge, Rejection]] = field(default_factory=dict)
    rejections: dict[str, int] = field(default_factory=dict)
    feature_seconds: dict[int, float] = field(default_factory=dict)
    pair_seconds: dict[tuple[int, int], float] = field(default_factory=dict)

    def verify(self, candidate: LoopCandidate) -> Union[LoopEdge, Rejection]:
        """LoopEdge (T_ij, information) for a candidate that passes every gate, else Rejection."""
        i, j = candidate.i, candidate.j
        result = self._results.get((i, j))
        if result is None:
            self.features(self.keyframes[i])
            self.features(self.keyframes[j])
            start = time.perf_counter()
            result = self._verify(self.keyframes[i], self.keyframes[j], candidate.score)
            self.pair_seconds[(i, j)] = time.perf_counter() - start
            self._results[(i, j)] = result
        elif isinstance(result, LoopEdge):
            result = dataclasses.replace(result, score=candidate.score)
        if isinstance(result, Rejection):
            gate = result.reason.split(":")[0]
            self.rejections[gate] = self.rejections.get(gate, 0) + 1
        return result

    def cost(self, pairs: list[tuple[int, int]]) -> float:
        """Seconds verifying ``pairs`` took, counting each keyframe's features once, as if no
        earlier caller had filled the caches (a fair time per loop mode)."""
        touched = {k for pair in pairs for k in pair}
        return (sum(self.pair_seconds.get(tuple(p), 0.0) for p in pairs)
                + sum(self.feature_seconds.get(k, 0.0) for k in touched))

    # -- steps ----------------------------------------------------------------------------------
    def features(self, keyframe: Keyframe) -> _Features:
        cached = self._features.get(keyframe.id)
        if cached is None:
            start = time.perf_counter()
            cfg = self.config
            rgb = keyframe.rgb
            if cfg.feature_scale != 1.0:
                size = (int(round(rgb.shape[1] * cfg.feature_scale)), int(round(rgb.shape[0] * cfg.feature_scale)))
                rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
            uv, desc = extract(rgb, kind=cfg.feature, max_features=cfg.max_features)
            if cfg.feature_scale != 1.0 and len(uv):
                uv = (uv + 0.5) / cfg.feature_scale - 0.5
            cached = _Features(np.asarray(uv, np.float64).reshape(-1, 2), np.asarray(desc, np.float32).reshape(-1, 128))
            self._features[keyframe.id] = cached
            self.feature_seconds[keyframe.id] = time.perf_counter() - start
        return cached

    def _verify(self, kf_i: Keyframe, kf_j: Keyframe, score: float) -> Union[LoopEdge, Rejection]:
        cfg = self.config
        fi, fj = self.features(kf_i), self.features(kf_j)
        pairs = match_descriptors(fi.descriptors, fj.descriptors, cfg.ratio_test)
        stats: dict = {"matches": len(pairs)}
        if len(pairs) < cfg.min_inliers:
            return Rejection(kf_i.id, kf_j.id, f"matches: {len(pairs)} < {cfg.min_inliers}", stats)
        points3d, used = backproject(fi.keypoints[pairs[:, 0]], kf_i.depth, kf_i.intrinsics)
        points2d = fj.keypoints[pairs[used, 1]]
        if len(points3d) < cfg.min_inliers:
            return Rejection(kf_i.id, kf_j.id, f"matches with depth: {len(points3d)} < {cfg.min_inliers}", stats)
        pnp = solve_pnp(points2d, points3d, kf_j, cfg)
        if pnp is None:
            return Rejection(kf_i.id, kf_j.id, "pnp: no pose found", stats)
        T_j_i, inliers = pnp
        stats.update(inliers=inliers, inlier_ratio=inliers / len(points3d))
        if inliers < cfg.min_inliers or inliers / len(points3d) < cfg.min_inlier_ratio:
            return Rejection(kf_i.id, kf_j.id, f"inliers: {inliers} ({inliers / len(points3d):.0%})", stats)
        T_ij_pnp = np.linalg.inv(T_j_i)

        source, target = self._cloud(kf_j), self._cloud(kf_i)
        if len(source.points) < 100 or len(target.points) < 100:
            return Rejection(kf_i.id, kf_j.id, "icp: too little depth", stats)
        try:
            icp = self._coloured_icp(source, target, T_ij_pnp)
        except RuntimeError as exc:
            # No correspondence within icp_max_distance of the PnP pose: with colour and depth
            # from two unregistered cameras the PnP pose can be a few centimetres off. Depth
            # alone at a wider distance brings it in, then coloured ICP as usual.
            try:
                icp = self._coloured_icp(source, target, self._depth_icp(source, target, T_ij_pnp, widen=4.0))
                stats["icp_fallback"] = True
            except RuntimeError:
                message = re.sub(r"\x1b\[[0-9;]*m", "", str(exc)).strip().splitlines()[0]
                return Rejection(kf_i.id, kf_j.id, f"icp: {message.split(': ')[-1][:120]}", stats)
        T_ij = np.asarray(icp.transformation)
        correction = np.linalg.inv(T_ij_pnp) @ T_ij
        stats.update(fitness=float(icp.fitness), rmse=float(icp.inlier_rmse),
                     icp_shift_m=float(np.linalg.norm(correction[:3, 3])),
                     icp_turn_deg=rotation_angle_deg(correction[:3, :3]))
        if icp.fitness < cfg.min_fitness:
            return Rejection(kf_i.id, kf_j.id, f"fitness: {icp.fitness:.2f} < {cfg.min_fitness}", stats)
        if icp.inlier_rmse > cfg.max_rmse:
            return Rejection(kf_i.id, kf_j.id, f"rmse: {icp.inlier_rmse:.3f} > {cfg.max_rmse}", stats)
        if stats["icp_shift_m"] > cfg.max_icp_shift or stats["icp_turn_deg"] > cfg.max_icp_turn:
            return Rejection(kf_i.id, kf_j.id, "icp moved the pnp pose: "
                             f"{stats['icp_shift_m']:.3f} m, {stats['icp_turn_deg']:.1f} deg", stats)
        # Depth alone from the coloured result: the edge then measures the depth geometry, as
        # the odometry does, and colour misaligned with depth (unregistered cameras, depth
        # stamped late: TUM fr1's depth is ~30 ms older than its colour) only guides the start.
        T_depth = self._depth_icp(source, target, T_ij) if (cfg.cross_check or cfg.refine == "depth") else T_ij
        gap = np.linalg.inv(T_ij) @ T_depth
        stats.update(cross_check_m=float(np.linalg.norm(gap[:3, 3])), cross_check_deg=rotation_angle_deg(gap[:3, :3]))
        if stats["cross_check_m"] > cfg.max_cross_check_m or stats["cross_check_deg"] > cfg.max_cross_check_deg:
            return Rejection(kf_i.id, kf_j.id, "cross-check: coloured and depth-only ICP disagree by "
                             f"{stats['cross_check_m']:.3f} m, {stats['cross_check_deg']:.1f} deg", stats)
        if cfg.refine == "depth":
            # Point-to-plane slides along a wall or a corridor: there depth alone cannot fix the
            # pose and the coloured result stands (the gap still widens its covariance).
            stats["plane_conditioning"] = point_to_plane_conditioning(source, target, T_depth, cfg.icp_max_distance)
            if stats["plane_conditioning"] >= cfg.min_plane_conditioning:
                T_ij = T_depth
        information = o3d.pipelines.registration.get_information_matrix_from_point_clouds(
            source, target, cfg.icp_max_distance, T_ij
        )
        eig = np.linalg.eigvalsh(information)
        conditioning = float(eig[0] / eig[-1]) if eig[-1] > 0 else 0.0
        stats["conditioning"] = conditioning
        if conditioning < cfg.min_conditioning:
            return Rejection(kf_i.id, kf_j.id, f"degenerate: conditioning {conditioning:.1e}", stats)
        sigma_m, sigma_rad = cfg.edge_sigma_m, np.radians(cfg.edge_sigma_deg)
        if cfg.cross_check:  # two refinements that disagree by X are no better than X
            sigma_m = max(sigma_m, stats["cross_check_m"])
            sigma_rad = max(sigma_rad, np.radians(stats["cross_check_deg"]))
        stats.update(sigma_m=sigma_m, sigma_deg=float(np.degrees(sigma_rad)))
        covariance = capped_covariance(information, sigma_rad, sigma_m)
        return LoopEdge(kf_i.id, kf_j.id, T_ij, information_of(covariance), score, stats)

    def _depth_icp(self, source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud,
                   init: np.ndarray, widen: float = 1.0) -> np.ndarray:
        """Point-to-plane ICP on depth alone from ``init`` (T_ij, 4x4), with correspondences up to
        ``widen`` times icp_max_distance: independent of the colour. ``init`` if it fails."""
        cfg = self.config
        try:
            result = o3d.pipelines.registration.registration_icp(
                source, target, cfg.icp_max_distance * widen, init,
                o3d.pipelines.registration.TransformationEstimationPointToPlane(),
                o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=cfg.icp_iterations),
            )
        except RuntimeError:
            return init
        return np.asarray(result.transformation)

    def _coloured_icp(self, source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud,
                      init: np.ndarray):
        """Coloured ICP from ``init`` at ``icp_voxel``. (Coarse-to-fine passes at 4x/2x the voxel
        diverged on the synthetic room's far, noisy depth; PnP already starts within ~1 cm.)"""
        cfg = self.config
        return o3d.pipelines.registration.registration_colored_icp(
            source, target, cfg.icp_max_distance, init,
            o3d.pipelines.registration.TransformationEstimationForColoredICP(),
            o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=cfg.icp_iterations),
        )

    def _cloud(self, keyframe: Keyframe) -> o3d.geometry.PointCloud:
        cached = self._clouds.get(keyframe.id)
        if cached is None:
            start = time.perf_counter()
            cfg = self.config
            k = keyframe.intrinsics
            rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
                o3d.geometry.Image(np.ascontiguousarray(keyframe.rgb)),
                o3d.geometry.Image(np.ascontiguousarray(keyframe.depth.astype(np.float32))),
                depth_scale=1.0, depth_trunc=cfg.depth_max, convert_rgb_to_intensity=False,
            )
            camera = o3d.camera.PinholeCameraIntrinsic(k.width, k.height, k.fx, k.fy, k.cx, k.cy)
            cloud = o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, camera)
            cloud = cloud.voxel_down_sample(cfg.icp_voxel)
            cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.icp_voxel * 4, max_nn=30))
            self._clouds[keyframe.id] = cloud
            cached = cloud
        return cached


def point_to_plane_conditioning(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud,
                                T: np.ndarray, max_distance: float) -> float:
    """How well point-to-plane ICP pins the translation of ``source`` (moved by T, 4x4) onto
    ``target`` (with normals): smallest / largest eigenvalue of ``sum n n^T`` over the
    correspondences within ``max_distance`` (m). Near 0 on one plane (a wall: the pose slides
    along it), larger where the normals span all three directions. 0 without correspondences."""
    from scipy.spatial import cKDTree

    points = np.asarray(source.points) @ T[:3, :3].T + T[:3, 3]
    distance, index = cKDTree(np.asarray(target.points)).query(points, distance_upper_bound=max_distance)
    found = np.isfinite(distance)
    if found.sum() < 10:
        return 0.0
    normals = np.asarray(target.normals)[index[found]]
    eig = np.linalg.eigvalsh(normals.T @ normals)
    return float(eig[0] / eig[-1]) if eig[-1] > 0 else 0.0


def match_descriptors(a: np.ndarray, b: np.ndarray, ratio: float) -> np.ndarray:
    """(M, 2) index pairs (into a, into b) that pass Lowe's ratio test both ways (mutual)."""
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2), dtype=int)
    flann = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 64})
    forward = flann.knnMatch(a, b, k=2)
    backward = flann.knnMatch(b, a, k=2)

    def good(matches):
        return {m[0].queryIdx: m[0].trainIdx for m in matches if len(m) == 2 and m[0].distance < ratio * m[1].distance}

    ab, ba = good(forward), good(backward)
    pairs = [(q, t) for q, t in ab.items() if ba.get(t) == q]
    return np.array(pairs, dtype=int).reshape(-1, 2)


def solve_pnp(points2d: np.ndarray, points3d: np.ndarray, keyframe: Keyframe,
              config: VerifyConfig) -> Optional[tuple[np.ndarray, int]]:
    """T_cam_points (4x4) and inlier count from 2-D pixels (OpenCV convention) of ``keyframe``
    and 3-D points, by pycolmap's LO-RANSAC + refinement; None when no pose is found."""
    k = keyframe.intrinsics
    # COLMAP's pixel centres are at +0.5 from OpenCV's: shift the camera and the points alike.
    camera = pycolmap.Camera(model="PINHOLE", width=k.width, height=k.height,
                             params=[k.fx, k.fy, k.cx + 0.5, k.cy + 0.5])
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = config.pnp_reprojection_px
    options.ransac.random_seed = config.seed
    result = pycolmap.estimate_and_refine_absolute_pose(
        np.ascontiguousarray(points2d + 0.5, dtype=np.float64),
        np.ascontiguousarray(points3d, dtype=np.float64), camera, options,
    )
    if result is None:
        return None
    pose = np.eye(4)
    pose[:3, :] = result["cam_from_world"].matrix()
    return pose, int(result["num_inliers"])

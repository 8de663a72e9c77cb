"""Loop-closure evaluation: ground-truth loop pairs from depth and poses, then precision/recall.

Definitions (``LoopEvalConfig`` in :mod:`slam.config` holds every number):

- **Ground-truth loop pair** (i, j), keyframe ids i < j: both keyframes have a ground-truth
  pose; ``|t_i - t_j| > exclusion_s``; the camera centres are within ``radius`` metres; and
  the view overlap is at least ``min_overlap``. The overlap of i in j is
  :func:`slam.eval.overlap.view_overlap` evaluated with the ground-truth poses and both depth
  images (every ``stride``-th pixel of i's depth is reprojected into j and must land inside
  j's image, in front of it, and agree with j's depth within ``depth_tolerance`` relative);
  ``overlap_mode`` "min" needs it in both directions, "max" in either.
- **Eligible pair**: both keyframes have a ground-truth pose and are more than ``exclusion_s``
  apart. A candidate on a pair that is not eligible because of the exclusion window is a false
  positive; a candidate touching a keyframe without ground truth cannot be judged and is left
  out (and counted in ``candidates_without_gt``).
- **View angle** of a pair: the angle between the two cameras' viewing directions (z axes),
  0..180 degrees; bins ``[lo, hi)``, the last bin closed.
- **Candidates** are normalised to (min id, max id); a pair proposed twice counts once, with its
  highest score.
- **PR curve**: for every distinct candidate score s (descending), the candidates with
  score >= s are accepted; precision = TP / accepted, recall = TP / (all ground-truth pairs),
  not only those some detector could reach.
- **Average precision** (step-wise area under the PR curve, as in sklearn's
  ``average_precision_score`` and the usual retrieval definition):
  ``AP = sum_k (R_k - R_{k-1}) P_k`` over the distinct thresholds, R_0 = 0. Without tied
  scores this is ``(1 / N_gt) * sum over true positives of precision at their rank``.
  Ground-truth pairs that no candidate proposes add no area, so AP <= final recall.
- **Max recall at 100 % precision**: the recall at the lowest threshold whose precision is still
  1.0; 0 if the best-scored candidate is false.
- **Recall by view angle**: for each bin, the fraction of ground-truth pairs in that bin that are
  among the candidates (any score); ``None`` when the bin holds no ground-truth pair.

Cost of the ground truth: pairs are pruned by GT availability, the exclusion window and the
radius (a k-d tree) first; then by an exact upper bound on each directed overlap (the stride
samples of each keyframe are grouped into image blocks with bounding spheres, and a block whose
sphere misses j's view frustum, or lies outside the depth range j could confirm, cannot count);
only the pairs left get the full vectorised reprojection, of the blocks that may count, the
direction more likely to decide the pair first ("min": the one with the lower bound; the other
direction is only computed if the first reaches ``min_overlap``). The pairs are the ones that
calling ``view_overlap`` on every pair gives (tested; the arithmetic order differs, so a
sample within rounding error of a .5 pixel boundary could round the other way).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np
from scipy.spatial import cKDTree

from slam.config import LoopEvalConfig
from slam.io.atomic import atomic_path
from slam.types import Intrinsics, Keyframe, LoopCandidate

log = logging.getLogger(__name__)

__all__ = [
    "LoopEvalConfig",
    "LoopGroundTruth",
    "LoopMetrics",
    "evaluate_candidates",
    "format_loop_table",
    "ground_truth_loops",
    "plot_loops_on_trajectory",
    "plot_pr_curves",
    "plot_view_angle_histogram",
]

Pair = tuple[int, int]

_BOUND_BLOCKS = (6, 8)  # rows x columns of image blocks for the overlap upper bound
# Chunk sizes keep temporaries to a few 100 kB: measured 1.5-3x faster here than one big array
# step (fresh multi-MB temporaries page-fault and leave the cache)
_PAIR_CHUNK = 1000  # pairs per vectorised bound step
_KEYFRAME_CHUNK = 8  # keyframes per vectorised sampling step
_POINT_BUDGET = 8192  # reprojected points per vectorised overlap step
_SLACK = 1e-6  # metres added to bounding spheres: rounding must never prune a real overlap
# LoopEvalConfig fields that change which pairs are loops (angle_bins only changes reporting)
_GT_FIELDS = ("exclusion_s", "radius", "min_overlap", "overlap_mode", "depth_tolerance", "stride")


def bin_label(lo: float, hi: float) -> str:
    """The key of a view-angle bin: (0, 30) -> "0-30"."""
    return f"{lo:g}-{hi:g}"


def bin_masks(angles: np.ndarray, bins: Sequence[tuple[float, float]]) -> dict[str, np.ndarray]:
    """Per bin label, which angles fall in it: [lo, hi), the last bin also takes hi."""
    angles = np.asarray(angles, dtype=np.float64)
    masks = {}
    for k, (lo, hi) in enumerate(bins):
        upper = angles <= hi if k == len(bins) - 1 else angles < hi
        masks[bin_label(lo, hi)] = (angles >= lo) & upper
    return masks


def _view_angles(poses: np.ndarray) -> np.ndarray:
    """(K, K) angle in degrees between viewing directions (camera z axes); NaN without a pose."""
    z = poses[:, :3, 2]
    z = z / np.linalg.norm(z, axis=1, keepdims=True)
    with np.errstate(invalid="ignore"):
        return np.degrees(np.arccos(np.clip(z @ z.T, -1.0, 1.0)))


def _eligible_mask(timestamps: np.ndarray, has_gt: np.ndarray, exclusion_s: float) -> np.ndarray:
    """(K, K) bool, symmetric: both have GT and are more than exclusion_s apart."""
    far_in_time = np.abs(timestamps[:, None] - timestamps[None, :]) > exclusion_s
    return far_in_time & has_gt[:, None] & has_gt[None, :]


@dataclass(frozen=True)
class LoopGroundTruth:
    """Ground-truth loop pairs of a keyframe set, and what was measured to decide them.

    ids: (K,) keyframe ids in keyframe-list order (index k of every array is keyframe ids[k]);
    timestamps: (K,) seconds; poses: (K, 4, 4) ground-truth T_world_cam, NaN rows where there
    is none; pairs: the loop pairs as (id_i, id_j) with id_i < id_j; directed_overlap:
    (id_i, id_j) -> (overlap of i in j, of j in i) of every pair whose overlap was computed,
    NaN for a direction that was not needed (the other already decided the pair); pairs not
    in it were pruned: no GT, too close in time, too far, or an exact upper bound below
    ``min_overlap``; overlap: (id_i, id_j) -> the combined overlap (``config.overlap_mode`` of
    the two directions) where both were computed; view_angle: (K, K) degrees between viewing
    directions, by keyframe index, NaN without GT; eligible: (K, K) bool by keyframe index,
    both have GT and lie more than ``exclusion_s`` apart; stats: counts of each pruning stage
    and seconds taken.
    """

    ids: np.ndarray
    timestamps: np.ndarray
    poses: np.ndarray
    pairs: set[Pair]
    overlap: dict[Pair, float]
    directed_overlap: dict[Pair, tuple[float, float]]
    view_angle: np.ndarray
    eligible: np.ndarray
    config: LoopEvalConfig
    stats: dict = field(default_factory=dict)
    _index: dict[int, int] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        index = {int(k): n for n, k in enumerate(self.ids)}
        if len(index) != len(self.ids):
            raise ValueError("keyframe ids must be unique")
        object.__setattr__(self, "_index", index)

    @classmethod
    def from_pairs(
        cls,
        ids: Sequence[int],
        timestamps: Sequence[float],
        poses: np.ndarray,
        pairs: Iterable[Pair],
        config: LoopEvalConfig = LoopEvalConfig(),
    ) -> LoopGroundTruth:
        """Ground truth with given loop pairs (from another source, or for tests): view angles
        and the eligible mask are computed from ``timestamps`` and ``poses`` (K, 4, 4)
        T_world_cam. Raises ValueError for a pair that is not eligible or names unknown ids."""
        ids = np.asarray(ids, dtype=np.int64)
        timestamps = np.asarray(timestamps, dtype=np.float64)
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        if not len(ids) == len(timestamps) == len(poses):
            raise ValueError("ids, timestamps and poses must have the same length")
        has_gt = np.isfinite(poses).all(axis=(1, 2))
        eligible = _eligible_mask(timestamps, has_gt, config.exclusion_s)
        gt = cls(ids, timestamps, poses, set(), {}, {}, _view_angles(poses), eligible, config,
                 {"source": "given pairs"})
        for a, b in pairs:
            pair = (min(int(a), int(b)), max(int(a), int(b)))
            if not gt.is_eligible(*pair):
                raise ValueError(f"pair {pair} is not eligible (no GT pose, or within the exclusion window)")
            gt.pairs.add(pair)
        gt.stats["gt_pairs"] = len(gt.pairs)
        return gt

    def index_of(self, keyframe_id: int) -> int:
        """Position of a keyframe id in the arrays; KeyError for an unknown id."""
        return self._index[int(keyframe_id)]

    def knows(self, keyframe_id: int) -> bool:
        return int(keyframe_id) in self._index

    @property
    def has_gt(self) -> np.ndarray:
        """(K,) bool: keyframe has a ground-truth pose."""
        return np.isfinite(self.poses).all(axis=(1, 2))

    def is_eligible(self, id_i: int, id_j: int) -> bool:
        """Both keyframes have GT and lie more than the exclusion window apart."""
        return bool(self.eligible[self.index_of(id_i), self.index_of(id_j)])

    def angle(self, id_i: int, id_j: int) -> float:
        """View angle (degrees) between two keyframes' ground-truth viewing directions."""
        return float(self.view_angle[self.index_of(id_i), self.index_of(id_j)])

    def sorted_pairs(self) -> list[Pair]:
        return sorted(self.pairs)

    def pair_angles(self) -> np.ndarray:
        """(N,) view angles (degrees) of the ground-truth pairs, in sorted-pair order."""
        return np.array([self.angle(i, j) for i, j in self.sorted_pairs()], dtype=np.float64)

    def pairs_by_view_angle(self) -> dict[str, int]:
        """Number of ground-truth pairs per view-angle bin label."""
        masks = bin_masks(self.pair_angles(), self.config.angle_bins)
        return {label: int(mask.sum()) for label, mask in masks.items()}

    def summary(self) -> dict:
        """JSON-ready counts: pairs, pairs per view-angle bin, pruning stages, seconds."""
        return {"gt_pairs": len(self.pairs), "gt_pairs_by_view_angle": self.pairs_by_view_angle(),
                **{k: v for k, v in self.stats.items() if k != "gt_pairs"},
                "config": self.config.model_dump(mode="json")}


# -- ground truth ----------------------------------------------------------------------------------


class _Samples:
    """The valid stride samples of every keyframe, as world points grouped by image block.

    points: (M, 4) homogeneous world points (ground-truth pose) of all valid samples, keyframe
    by keyframe and, inside one keyframe, block by block; offsets: (K, B + 1) where keyframe k's
    block b is points[offsets[k, b]:offsets[k, b + 1]]; n_valid: (K,) valid samples; per block a
    bounding sphere (world centre, radius) for the overlap bound; depth_range: (K, 2) min and
    max valid depth of the whole image (what j can confirm).
    """

    def __init__(self, depths: list[np.ndarray], poses: np.ndarray, intrinsics: Intrinsics, stride: int):
        h, w = intrinsics.height, intrinsics.width
        off = stride // 2
        vs, us = np.mgrid[off:h:stride, off:w:stride]
        gh, gw = vs.shape
        rows = np.minimum(np.arange(gh) * _BOUND_BLOCKS[0] // gh, _BOUND_BLOCKS[0] - 1)
        cols = np.minimum(np.arange(gw) * _BOUND_BLOCKS[1] // gw, _BOUND_BLOCKS[1] - 1)
        block_of = (rows[:, None] * _BOUND_BLOCKS[1] + cols[None, :]).reshape(-1)
        block_of = np.unique(block_of, return_inverse=True)[1]  # consecutive ids, none empty
        order = np.argsort(block_of, kind="stable")  # samples block by block
        block_of = block_of[order]
        n_blocks = int(block_of[-1]) + 1
        block_starts = np.flatnonzero(np.r_[True, np.diff(block_of) != 0])
        pixels = (vs * w + us).reshape(-1)[order]
        # the same rays as view_overlap: (u - cx) / fx * z, (v - cy) / fy * z, z
        rays = np.stack([(us.reshape(-1)[order] - intrinsics.cx) / intrinsics.fx,
                         (vs.reshape(-1)[order] - intrinsics.cy) / intrinsics.fy,
                         np.ones(len(order))], axis=1)
        k = len(depths)
        self.block_centre = np.zeros((k, n_blocks, 3))
        self.block_radius = np.zeros((k, n_blocks))
        self.block_count = np.zeros((k, n_blocks), dtype=np.int64)
        self.depth_range = np.array([_valid_range(d) for d in depths]).reshape(-1, 2)
        # homogeneous world points of the valid samples, (M, 4): the upper bound is allocated,
        # only the rows written are ever touched
        self.points = np.empty((k * len(order), 4))
        total = 0
        for c in range(0, k, _KEYFRAME_CHUNK):
            sl = slice(c, c + _KEYFRAME_CHUNK)
            z = np.stack([np.asarray(d).reshape(-1)[pixels] for d in depths[sl]]).astype(np.float64)
            valid = np.isfinite(z) & (z > 0)
            # world points of every sample (junk where invalid, masked below): (n, N, 3)
            rotations = poses[sl, :3, :3].transpose(0, 2, 1)
            points = np.matmul(np.where(valid, z, 0.0)[:, :, None] * rays, rotations)
            points += poses[sl, None, :3, 3]
            mask = valid[:, :, None]
            lo = np.minimum.reduceat(np.where(mask, points, np.inf), block_starts, axis=1)
            hi = np.maximum.reduceat(np.where(mask, points, -np.inf), block_starts, axis=1)
            count = np.add.reduceat(valid.astype(np.int64), block_starts, axis=1)
            filled = count > 0
            with np.errstate(invalid="ignore"):  # inf - inf of empty blocks
                centre = np.where(filled[:, :, None], (lo + hi) / 2.0, 0.0)
            dist = np.linalg.norm(points - centre[:, block_of], axis=2)
            radius = np.maximum.reduceat(np.where(valid, dist, 0.0), block_starts, axis=1)
            self.block_centre[sl] = centre
            self.block_radius[sl] = np.where(filled, radius + _SLACK, 0.0)
            self.block_count[sl] = count
            n = int(valid.sum())
            self.points[total:total + n, :3] = points[valid]  # keyframe by keyframe, block by block
            self.points[total:total + n, 3] = 1.0
            total += n
        self.points = self.points[:total]
        self.offsets = np.zeros((k, n_blocks + 1), dtype=np.int64)
        self.offsets[:, 1:] = np.cumsum(self.block_count.reshape(-1)).reshape(k, n_blocks)
        self.offsets[1:, 0] = self.offsets[:-1, -1]
        self.n_valid = self.block_count.sum(axis=1)


def _valid_range(depth: np.ndarray) -> tuple[float, float]:
    """(min, max) of the valid depth (finite, > 0); (inf, -inf) when there is none."""
    d = np.asarray(depth, dtype=np.float64)
    d = d[np.isfinite(d) & (d > 0)]
    return (float(d.min()), float(d.max())) if d.size else (math.inf, -math.inf)


def _overlap_bounds(samples: _Samples, poses: np.ndarray, src: np.ndarray, dst: np.ndarray,
                    intrinsics: Intrinsics, depth_tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """Upper bound of view_overlap(src -> dst) for index arrays src, dst (same length), and the
    (P, B) mask of source blocks that may contribute.

    A sample counts in view_overlap only if it lands in dst's image (rounded pixel inside, so the
    continuous pixel is within [-0.5, W - 0.5]), in front of dst, and within the depth
    tolerance of a valid dst depth, hence at a z between dmin / (1 + tol) and dmax / (1 - tol).
    Those are half-spaces in dst's camera; a block whose bounding sphere lies entirely outside
    one of them contributes nothing.
    """
    k = intrinsics
    # unit normals of the four side planes, inside = n . p >= 0 (camera coordinates of dst)
    normals = np.array([[k.fx, 0.0, k.cx + 0.5], [-k.fx, 0.0, k.width - 0.5 - k.cx],
                        [0.0, k.fy, k.cy + 0.5], [0.0, -k.fy, k.height - 0.5 - k.cy]])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    bounds = np.zeros(len(src))
    masks = np.zeros((len(src), samples.block_count.shape[1]), dtype=bool)
    for s in range(0, len(src), _PAIR_CHUNK):
        i, j = src[s:s + _PAIR_CHUNK], dst[s:s + _PAIR_CHUNK]
        centre = np.matmul(samples.block_centre[i] - poses[j, None, :3, 3], poses[j, :3, :3])  # in cam j
        radius = samples.block_radius[i]
        near = np.maximum(samples.depth_range[j, 0] / (1.0 + depth_tolerance), 0.0)
        far = samples.depth_range[j, 1] / (1.0 - depth_tolerance)
        inside = (centre[..., 2] + radius >= near[:, None]) & (centre[..., 2] - radius <= far[:, None])
        inside &= (centre @ normals.T >= -radius[..., None]).all(axis=-1)
        inside &= samples.block_count[i] > 0
        counted = (samples.block_count[i] * inside).sum(axis=1)
        n_valid = samples.n_valid[i]
        bounds[s:s + _PAIR_CHUNK] = np.where(n_valid > 0, counted / np.maximum(n_valid, 1), 0.0)
        masks[s:s + _PAIR_CHUNK] = inside
    return bounds, masks


def _directed_overlaps(samples: _Samples, depths: list[np.ndarray], poses: np.ndarray, src: np.ndarray,
                       dst: np.ndarray, masks: np.ndarray, intrinsics: Intrinsics,
                       depth_tolerance: float) -> np.ndarray:
    """view_overlap(depth[src], pose[src], pose[dst], intrinsics, depth[dst]) for index arrays
    src, dst, given the (P, B) masks of source blocks that may count (from _overlap_bounds).

    The test of :func:`slam.eval.overlap.view_overlap`, vectorised over the selected samples of
    all sources of one destination at a time. Samples go through the world frame (one transform
    per destination) instead of T_j_i, which only changes rounding (a pixel within ~1e-12 of a
    .5 boundary could round the other way).
    """
    h, w = intrinsics.height, intrinsics.width
    result = np.zeros(len(src))
    order = np.argsort(dst, kind="stable")
    group_starts = np.flatnonzero(np.r_[True, np.diff(dst[order]) != 0])
    for group in np.split(order, group_starts[1:]):
        if group.size == 0:
            continue
        j = int(dst[group[0]])
        depth_j = np.asarray(depths[j], dtype=np.float64).reshape(-1)
        # homogeneous world point -> pixel-homogeneous coordinates of j: K [R^T | -R^T t]
        projection = intrinsics.matrix @ np.linalg.inv(poses[j])[:3, :]
        # selected blocks of every source, as ranges into samples.points
        members, blocks = np.nonzero(masks[group])
        starts = samples.offsets[src[group][members], blocks]
        lengths = samples.offsets[src[group][members], blocks + 1] - starts
        # chunks of about _POINT_BUDGET points (whole blocks), to stay in cache
        chunk_of = (np.cumsum(lengths) - lengths) // _POINT_BUDGET
        for sel in np.split(np.arange(len(members)), np.flatnonzero(np.diff(chunk_of)) + 1):
            ln = lengths[sel]
            ends = np.cumsum(ln)
            n_pts = int(ends[-1]) if len(ends) else 0
            if n_pts == 0:
                continue
            # flat indices of all points of the selected ranges (repeat + arange)
            first = ends - ln
            index = np.repeat(starts[sel] - first, ln) + np.arange(n_pts)
            # np.take on rows is ~10x faster than fancy indexing here
            x = projection @ np.take(samples.points, index, axis=0).T  # (3, n), rows contiguous
            zj = x[2]
            with np.errstate(divide="ignore", invalid="ignore"):
                # behind the camera (zj <= 1e-6) gives junk pixels: masked by the zj test below
                uj = np.rint(x[0] / zj).astype(np.int64)
                vj = np.rint(x[1] / zj).astype(np.int64)
            # negative pixels wrap to huge unsigned values: one comparison per axis
            seen = (uj.view(np.uint64) < w) & (vj.view(np.uint64) < h) & (zj > 1e-6)
            flat = vj * w
            flat += uj
            flat[~seen] = 0
            dj = np.take(depth_j, flat)
            # a hole (0) or NaN in depth_j fails this test by itself, as zj > 0
            seen &= np.abs(zj - dj) < depth_tolerance * zj
            per_block = np.add.reduceat(seen.view(np.uint8), first, dtype=np.int64)
            result[group] += np.bincount(members[sel], weights=per_block, minlength=len(group))
    n_valid = samples.n_valid[src]
    return np.where(n_valid > 0, result / np.maximum(n_valid, 1), 0.0)


def ground_truth_loops(
    keyframes: Sequence[Keyframe],
    gt_poses: np.ndarray,
    config: LoopEvalConfig = LoopEvalConfig(),
) -> LoopGroundTruth:
    """The ground-truth loop pairs of ``keyframes`` (definition in the module docstring).

    keyframes: their ``depth`` (HxW float metres, 0/NaN invalid) at ``intrinsics`` (the same for
    every keyframe with GT), ``timestamp`` (s) and ``id`` are used, not their estimated pose;
    gt_poses: (K, 4, 4) ground-truth T_world_cam in keyframe order, a row of NaN = no GT.

    Cost: GT/exclusion/radius pruning, then an exact overlap upper bound per directed pair,
    then full reprojection of the pairs left; ``stats`` records each stage's pair count and the
    seconds taken. Measured on the synthetic office at 320x240 (one shared core): 100
    keyframes 0.2 s, 300 keyframes 0.7-1.4 s, 1000 keyframes 4.7-5.4 s (104k pairs within the
    radius, 34k past the bound, 16k loops); calling view_overlap on every pair is ~8x slower
    at 300 keyframes.
    Raises ValueError when shapes or intrinsics disagree.
    """
    start = time.perf_counter()
    poses = np.asarray(gt_poses, dtype=np.float64).reshape(-1, 4, 4)
    if len(poses) != len(keyframes):
        raise ValueError(f"{len(keyframes)} keyframes but {len(poses)} ground-truth poses")
    ids = np.array([kf.id for kf in keyframes], dtype=np.int64)
    timestamps = np.array([kf.timestamp for kf in keyframes], dtype=np.float64)
    has_gt = np.isfinite(poses).all(axis=(1, 2))
    eligible = _eligible_mask(timestamps, has_gt, config.exclusion_s)
    view_angle = _view_angles(poses)
    stats: dict = {"keyframes": len(keyframes), "keyframes_with_gt": int(has_gt.sum()),
                   "eligible_pairs": int(np.triu(eligible, 1).sum())}

    with_gt = np.flatnonzero(has_gt)
    intrinsics = keyframes[with_gt[0]].intrinsics if len(with_gt) else None
    for n in with_gt:
        kf = keyframes[n]
        if kf.intrinsics != intrinsics:
            raise ValueError(f"keyframe {kf.id} has intrinsics {kf.intrinsics}, keyframe "
                             f"{keyframes[with_gt[0]].id} {intrinsics}: all must share one camera")
        if np.shape(kf.depth) != (intrinsics.height, intrinsics.width):
            raise ValueError(f"keyframe {kf.id}: depth is {np.shape(kf.depth)[::-1]} but its "
                             f"intrinsics are {intrinsics.width}x{intrinsics.height}")

    # 1. exclusion window and radius (a k-d tree on the camera centres)
    if len(with_gt) >= 2:
        near = cKDTree(poses[with_gt, :3, 3]).query_pairs(config.radius, output_type="ndarray")
        a, b = with_gt[near[:, 0]], with_gt[near[:, 1]]
        keep = eligible[a, b]
        src, dst = a[keep], b[keep]
    else:
        src = dst = np.zeros(0, dtype=np.int64)
    stats["within_radius"] = len(src)
    t_prune = time.perf_counter()

    overlap: dict[Pair, float] = {}
    directed: dict[Pair, tuple[float, float]] = {}
    pairs: set[Pair] = set()
    if len(src):
        # compact arrays over the keyframes that appear in some pair
        used = np.unique(np.r_[src, dst])
        local = np.full(len(keyframes), -1, dtype=np.int64)
        local[used] = np.arange(len(used))
        depths = [keyframes[n].depth for n in used]
        sub_poses = poses[used]
        samples = _Samples(depths, sub_poses, intrinsics, config.stride)
        s, d = local[src], local[dst]
        t_samples = time.perf_counter()
        # 2. exact upper bound per direction
        bound_fwd, mask_fwd = _overlap_bounds(samples, sub_poses, s, d, intrinsics, config.depth_tolerance)
        bound_bwd, mask_bwd = _overlap_bounds(samples, sub_poses, d, s, intrinsics, config.depth_tolerance)
        combine = np.minimum if config.overlap_mode == "min" else np.maximum
        maybe = combine(bound_fwd, bound_bwd) >= config.min_overlap
        s, d, src_m, dst_m = s[maybe], d[maybe], src[maybe], dst[maybe]
        t_bound = time.perf_counter()
        # 3. full reprojection of the samples that may count: first the direction more likely
        # to decide the pair (min: the lower bound; max: the higher), the other only if needed
        thr = config.min_overlap
        minimum = config.overlap_mode == "min"
        bf, bb = bound_fwd[maybe], bound_bwd[maybe]
        mf, mb = mask_fwd[maybe], mask_bwd[maybe]
        fwd_first = bf <= bb if minimum else bf >= bb
        first = _directed_overlaps(samples, depths, sub_poses, np.where(fwd_first, s, d),
                                   np.where(fwd_first, d, s), np.where(fwd_first[:, None], mf, mb),
                                   intrinsics, config.depth_tolerance)
        second_bound = np.where(fwd_first, bb, bf)
        need = (first >= thr) if minimum else ((first < thr) & (second_bound >= thr))
        second = np.full(len(first), np.nan)
        second[need] = _directed_overlaps(
            samples, depths, sub_poses, np.where(fwd_first, d, s)[need], np.where(fwd_first, s, d)[need],
            np.where(fwd_first[:, None], mb, mf)[need], intrinsics, config.depth_tolerance)
        fwd, bwd = np.where(fwd_first, first, second), np.where(fwd_first, second, first)
        with np.errstate(invalid="ignore"):
            is_loop = (need & (second >= thr)) if minimum else ((first >= thr) | (need & (second >= thr)))
        combined = combine(fwd, bwd)  # NaN where a direction was not needed
        t_overlap = time.perf_counter()
        for n in range(len(s)):
            id_a, id_b = int(ids[src_m[n]]), int(ids[dst_m[n]])
            key = (id_a, id_b) if id_a < id_b else (id_b, id_a)
            directed[key] = (float(fwd[n]), float(bwd[n])) if id_a < id_b else (float(bwd[n]), float(fwd[n]))
            if np.isfinite(combined[n]):
                overlap[key] = float(combined[n])
            if is_loop[n]:
                pairs.add(key)
        stats["overlaps_computed"] = int(len(first) + need.sum())
        stats["passed_bound"] = int(maybe.sum())
        stats["seconds_by_stage"] = {
            "prune": t_prune - start, "samples": t_samples - t_prune, "bound": t_bound - t_samples,
            "overlap": t_overlap - t_bound}
    else:
        stats.update(passed_bound=0, overlaps_computed=0)
    stats["gt_pairs"] = len(pairs)
    stats["seconds"] = time.perf_counter() - start
    log.info("loop ground truth: %d keyframes, %d eligible pairs, %d within %.1f m, %d pass the overlap "
             "bound, %d loops, in %.2f s", len(keyframes), stats["eligible_pairs"], stats["within_radius"],
             config.radius, stats["passed_bound"], len(pairs), stats["seconds"])
    return LoopGroundTruth(ids, timestamps, poses, pairs, overlap, directed, view_angle, eligible, config,
                           stats)


# -- candidate metrics -----------------------------------------------------------------------------


@dataclass(frozen=True)
class LoopMetrics:
    """Precision/recall of a list of loop candidates against a :class:`LoopGroundTruth`.

    Counts are over distinct judged pairs. precision is None without candidates; recall,
    average_precision, max_recall_at_100_precision are None without ground-truth pairs;
    recall_by_view_angle[label] is None when that bin holds no ground-truth pair.
    thresholds / precision_curve / recall_curve: the PR curve, one entry per distinct score,
    descending. true_positive_view_angles: degrees, in descending score order.
    """

    candidates: int
    true_positives: int
    false_positives: int
    ineligible_candidates: int
    duplicate_candidates: int
    candidates_without_gt: int
    precision: float | None
    recall: float | None
    average_precision: float | None
    max_recall_at_100_precision: float | None
    gt_pairs: int
    gt_pairs_by_view_angle: dict[str, int]
    found_by_view_angle: dict[str, int]
    recall_by_view_angle: dict[str, float | None]
    thresholds: np.ndarray
    precision_curve: np.ndarray
    recall_curve: np.ndarray
    true_positive_view_angles: np.ndarray
    seconds: float | None = None

    def to_dict(self) -> dict:
        """JSON-ready dict; the key names are read by scripts, keep them stable."""
        return {
            "candidates": self.candidates,
            "true_positives": self.true_positives,
            "false_positives": self.false_positives,
            "ineligible_candidates": self.ineligible_candidates,
            "duplicate_candidates": self.duplicate_candidates,
            "candidates_without_gt": self.candidates_without_gt,
            "precision": self.precision,
            "recall": self.recall,
            "average_precision": self.average_precision,
            "max_recall_at_100_precision": self.max_recall_at_100_precision,
            "gt_pairs": self.gt_pairs,
            "gt_pairs_by_view_angle": dict(self.gt_pairs_by_view_angle),
            "found_by_view_angle": dict(self.found_by_view_angle),
            "recall_by_view_angle": dict(self.recall_by_view_angle),
            "pr_curve": {
                "thresholds": [float(v) for v in self.thresholds],
                "precision": [float(v) for v in self.precision_curve],
                "recall": [_json_float(v) for v in self.recall_curve],
            },
            "true_positive_view_angles": [float(v) for v in self.true_positive_view_angles],
            "seconds": self.seconds,
        }


def _json_float(value: float) -> float | None:
    return None if not np.isfinite(value) else float(value)


def _check_same_definition(config: LoopEvalConfig, gt: LoopGroundTruth) -> None:
    differs = [f for f in _GT_FIELDS if getattr(config, f) != getattr(gt.config, f)]
    if differs:
        raise ValueError(f"the ground truth was made with another loop definition ({', '.join(differs)} "
                         f"differ); rebuild it with this config")


def evaluate_candidates(
    candidates: Sequence[LoopCandidate],
    gt: LoopGroundTruth,
    config: LoopEvalConfig | None = None,
    seconds: float | None = None,
) -> LoopMetrics:
    """Score loop candidates against the ground truth (definitions in the module docstring).

    candidates: LoopCandidate(i, j, score) with keyframe ids; either order; duplicates keep the
    highest score; higher score = more confident. config: bins for recall by view angle (None =
    ``gt.config``); its loop-definition fields must match the ground truth's. seconds: the
    detector's run time, carried into the metrics and the table. Raises ValueError for an
    unknown keyframe id, a NaN score or a config that disagrees with the ground truth.
    """
    config = gt.config if config is None else config
    _check_same_definition(config, gt)
    best: dict[Pair, float] = {}
    duplicates = 0
    for c in candidates:
        for k in (c.i, c.j):
            if not gt.knows(k):
                raise ValueError(f"candidate ({c.i}, {c.j}) names keyframe {k}, unknown to the ground truth")
        score = float(c.score)
        if math.isnan(score):
            raise ValueError(f"candidate ({c.i}, {c.j}) has a NaN score")
        pair = (min(int(c.i), int(c.j)), max(int(c.i), int(c.j)))
        if pair in best:
            duplicates += 1
            best[pair] = max(best[pair], score)
        else:
            best[pair] = score

    has_gt = gt.has_gt
    judged, without_gt, ineligible = [], 0, 0
    for pair, score in best.items():
        a, b = gt.index_of(pair[0]), gt.index_of(pair[1])
        if not (has_gt[a] and has_gt[b]):
            without_gt += 1
            continue
        if not gt.eligible[a, b]:
            ineligible += 1
        judged.append((pair, score))
    judged.sort(key=lambda item: (-item[1], item[0]))  # deterministic order within tied scores

    n_gt = len(gt.pairs)
    scores = np.array([s for _, s in judged], dtype=np.float64)
    is_tp = np.array([p in gt.pairs for p, _ in judged], dtype=bool)
    tp_cum = np.cumsum(is_tp)
    # last index of each group of equal scores = one threshold of the PR curve
    ends = np.flatnonzero(np.r_[scores[1:] != scores[:-1], True]) if len(scores) else np.zeros(0, int)
    tp_at = tp_cum[ends].astype(np.float64)
    precision_curve = tp_at / (ends + 1)
    recall_curve = tp_at / n_gt if n_gt else np.full(len(ends), np.nan)
    true_positives = int(is_tp.sum())

    if n_gt:
        steps = np.diff(np.r_[0.0, recall_curve])
        average_precision = float(np.sum(steps * precision_curve))
        perfect = np.flatnonzero(precision_curve == 1.0)
        # precision can only return to 1.0 before the first false positive: use that prefix
        prefix = perfect[perfect == np.arange(len(perfect))]
        max_recall = float(recall_curve[prefix[-1]]) if len(prefix) else 0.0
        recall = true_positives / n_gt
    else:
        average_precision = max_recall = recall = None

    gt_pairs = gt.sorted_pairs()
    gt_masks = bin_masks(gt.pair_angles(), config.angle_bins)
    found = np.array([p in best for p in gt_pairs], dtype=bool)
    gt_by_bin = {label: int(m.sum()) for label, m in gt_masks.items()}
    found_by_bin = {label: int((m & found).sum()) for label, m in gt_masks.items()}
    recall_by_bin = {label: (found_by_bin[label] / gt_by_bin[label] if gt_by_bin[label] else None)
                     for label in gt_masks}
    tp_angles = np.array([gt.angle(*p) for (p, _), t in zip(judged, is_tp) if t], dtype=np.float64)

    return LoopMetrics(
        candidates=len(judged),
        true_positives=true_positives,
        false_positives=len(judged) - true_positives,
        ineligible_candidates=ineligible,
        duplicate_candidates=duplicates,
        candidates_without_gt=without_gt,
        precision=true_positives / len(judged) if judged else None,
        recall=recall,
        average_precision=average_precision,
        max_recall_at_100_precision=max_recall,
        gt_pairs=n_gt,
        gt_pairs_by_view_angle=gt_by_bin,
        found_by_view_angle=found_by_bin,
        recall_by_view_angle=recall_by_bin,
        thresholds=scores[ends],
        precision_curve=precision_curve,
        recall_curve=recall_curve,
        true_positive_view_angles=tp_angles,
        seconds=seconds,
    )


# -- table and plots -------------------------------------------------------------------------------


def _fmt(value: float | None, digits: int = 3) -> str:
    return "–" if value is None or not np.isfinite(value) else f"{value:.{digits}f}"


def format_loop_table(metrics: Mapping[str, LoopMetrics]) -> str:
    """A Markdown table, one row per mode: candidates, TP, precision, recall, AP, max recall at
    100 % precision, recall per view-angle bin as "recall (found/GT)" ("– (0 GT)" for an empty
    bin), and the detector's time when any metrics carry one."""
    if not metrics:
        return ""
    labels = list(next(iter(metrics.values())).gt_pairs_by_view_angle)
    with_time = any(m.seconds is not None for m in metrics.values())
    header = ["mode", "candidates", "TP", "precision", "recall", "AP", "max recall @100% P"]
    header += [f"recall {label}°" for label in labels] + (["time (s)"] if with_time else [])
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for mode, m in metrics.items():
        row = [mode, str(m.candidates), str(m.true_positives), _fmt(m.precision), _fmt(m.recall),
               _fmt(m.average_precision), _fmt(m.max_recall_at_100_precision)]
        for label in labels:
            n = m.gt_pairs_by_view_angle.get(label, 0)
            found = m.found_by_view_angle.get(label, 0)
            row.append(f"{_fmt(m.recall_by_view_angle.get(label), 2)} ({found}/{n})" if n else "– (0 GT)")
        if with_time:
            row.append(_fmt(m.seconds, 2))
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def _new_figure(width: float, height: float):
    # an Agg figure without pyplot: no global state, safe in threads and headless
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path | str) -> Path:
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip(".") or "png", bbox_inches="tight")
    return path


def plot_pr_curves(metrics: Mapping[str, LoopMetrics], path: Path | str) -> Path:
    """Precision-recall curves of every mode on one plot (AP in the legend), written atomically."""
    fig = _new_figure(6.0, 4.5)
    ax = fig.add_subplot()
    for mode, m in metrics.items():
        label = f"{mode} (AP {_fmt(m.average_precision)})"
        if len(m.recall_curve) and np.isfinite(m.recall_curve).all():
            recall = np.r_[0.0, m.recall_curve]
            precision = np.r_[m.precision_curve[0], m.precision_curve]
            ax.step(recall, precision, where="post", label=label)
        else:
            ax.plot([], [], label=label + (" no GT" if m.gt_pairs == 0 else " no candidates"))
    ax.set_xlim(0.0, 1.0)
    ax.set_ylim(0.0, 1.02)
    ax.set_xlabel("recall (of all ground-truth loops)")
    ax.set_ylabel("precision")
    ax.set_title("Loop candidates: precision-recall over the score threshold")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left")
    return _save(fig, path)


def plot_view_angle_histogram(metrics: Mapping[str, LoopMetrics], gt: LoopGroundTruth, path: Path | str,
                              bin_width: float = 10.0) -> Path:
    """Histogram of view angles of the true loops each mode found, with all ground-truth loops
    as a black outline; the evaluation bins are marked with dashed lines."""
    fig = _new_figure(7.0, 4.5)
    ax = fig.add_subplot()
    edges = np.arange(0.0, 180.0 + bin_width, bin_width)
    for mode, m in metrics.items():
        ax.hist(m.true_positive_view_angles, bins=edges, histtype="stepfilled", alpha=0.35,
                label=f"{mode}: {m.true_positives} found")
    ax.hist(gt.pair_angles(), bins=edges, histtype="step", color="black", linewidth=1.5,
            label=f"ground truth: {len(gt.pairs)}")
    for lo, hi in gt.config.angle_bins:
        for edge in (lo, hi):
            if 0.0 < edge < 180.0:
                ax.axvline(edge, color="grey", linestyle="--", linewidth=0.8)
    ax.set_xlim(0.0, 180.0)
    ax.set_xlabel("view angle between the two cameras (degrees)")
    ax.set_ylabel("loop pairs")
    ax.set_title("True loops found, by relative view angle")
    ax.legend()
    return _save(fig, path)


def plot_loops_on_trajectory(
    positions: np.ndarray,
    loops: Mapping[str, Iterable[LoopCandidate] | Iterable[Pair]],
    gt: LoopGroundTruth,
    path: Path | str,
    axes: tuple[int, int] = (0, 1),
) -> Path:
    """Top view of the trajectory, one panel per mode: true loops green, false ones red,
    ground-truth loops that were missed faint grey.

    positions: (K, 3) keyframe positions (metres, in keyframe order, e.g. GT or estimated
    camera centres); loops: per mode, LoopCandidates or (id_i, id_j) pairs; axes: the two world
    axes shown (default x, y: z up as in slam.synth scenes and TUM).
    """
    from matplotlib.collections import LineCollection

    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    if len(positions) != len(gt.ids):
        raise ValueError(f"{len(positions)} positions for {len(gt.ids)} keyframes")
    xy = positions[:, list(axes)]
    n = max(1, len(loops))
    fig = _new_figure(5.0 * n, 5.0)
    for k, (mode, items) in enumerate(loops.items()):
        ax = fig.add_subplot(1, n, k + 1)
        pairs = set()
        for item in items:
            a, b = (item.i, item.j) if isinstance(item, LoopCandidate) else item
            pairs.add((min(int(a), int(b)), max(int(a), int(b))))
        true = [p for p in pairs if p in gt.pairs]
        false = [p for p in pairs if p not in gt.pairs]
        missed = [p for p in gt.pairs if p not in pairs]

        def segments(ps):
            return [(xy[gt.index_of(a)], xy[gt.index_of(b)]) for a, b in ps]

        ax.add_collection(LineCollection(segments(missed), colors="0.85", linewidths=0.5))
        ax.plot(xy[:, 0], xy[:, 1], color="0.3", linewidth=1.0)
        ax.add_collection(LineCollection(segments(false), colors="tab:red", linewidths=0.8,
                                         label=f"false: {len(false)}"))
        ax.add_collection(LineCollection(segments(true), colors="tab:green", linewidths=0.8,
                                         label=f"true: {len(true)}"))
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("xyz"[axes[0]] + " (m)")
        ax.set_ylabel("xyz"[axes[1]] + " (m)")
        ax.set_title(f"{mode} ({len(missed)} GT loops missed)")
        ax.legend(loc="best", fontsize="small")
    return _save(fig, path)

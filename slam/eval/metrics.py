"""Trajectory metrics: absolute trajectory error (ATE) and relative pose error (RPE).

Definitions (checked against evo in tests/test_metrics.py; differences noted):
- Association: each estimated pose is paired with the ground-truth pose nearest in time,
  one-to-one, within ``max_dt`` seconds (default 20 ms). evo lets two estimated poses share one
  ground-truth pose across a gap in the ground truth; we keep only the closer one.
- ATE: the estimate is aligned to the ground truth with the least-squares SE(3) transform
  (Umeyama 1991, no scale); the error of a pose is the norm of its translation residual, in
  metres; RMSE, mean, median, max and std are over the associated poses.
- RPE: for pairs (i, k) of associated poses a fixed step apart — ``delta`` frames, or, by
  distance, the first pose at least ``delta`` metres of ground-truth path further — the error is
  ``inv(inv(G_i) G_k) inv(E_i) E_k``; translation part in metres, rotation part in degrees.
  Every pose starts a pair: for delta > 1 frame this is evo_rpe's ``--all_pairs``; by
  distance it matches evo's ``--all_pairs`` closely but not exactly (evo's default mode uses
  far fewer, non-overlapping pairs).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from slam.io.base import associate
from slam.types import Trajectory


@dataclass(frozen=True)
class ErrorStats:
    """Summary statistics of a vector of errors."""

    rmse: float
    mean: float
    median: float
    max: float
    min: float
    std: float
    count: int

    @classmethod
    def of(cls, errors: np.ndarray) -> ErrorStats:
        e = np.asarray(errors, dtype=np.float64)
        if e.size == 0:
            nan = float("nan")
            return cls(nan, nan, nan, nan, nan, nan, 0)
        return cls(
            rmse=float(np.sqrt(np.mean(e**2))),
            mean=float(e.mean()),
            median=float(np.median(e)),
            max=float(e.max()),
            min=float(e.min()),
            std=float(e.std()),
            count=int(e.size),
        )

    def to_dict(self) -> dict:
        """JSON-ready: NaN (no pairs to measure) becomes None, since JSON has no NaN."""
        return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in asdict(self).items()}


def umeyama_alignment(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The rigid 4x4 transform T minimising sum |T * source_k - target_k|^2 (no scale).

    source, target: (N, 3) points in metres, N >= 3 for a unique rotation (fewer gives a
    translation-only alignment).
    """
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    transform = np.eye(4)
    if len(source) >= 3:
        cov = (target - mu_t).T @ (source - mu_s) / len(source)
        u, _, vt = np.linalg.svd(cov)
        sign = np.eye(3)
        if np.linalg.det(u) * np.linalg.det(vt) < 0:
            sign[2, 2] = -1.0
        transform[:3, :3] = u @ sign @ vt
    transform[:3, 3] = mu_t - transform[:3, :3] @ mu_s
    return transform


def associate_trajectories(
    estimate: Trajectory, ground_truth: Trajectory, max_dt: float = 0.02
) -> tuple[np.ndarray, np.ndarray]:
    """Associated pose pairs: (estimate poses (M,4,4), ground-truth poses (M,4,4)), in time order."""
    e_order = np.argsort(estimate.timestamps, kind="stable")
    g_order = np.argsort(ground_truth.timestamps, kind="stable")
    e_idx, g_idx = associate(estimate.timestamps[e_order], ground_truth.timestamps[g_order], max_dt)
    return estimate.poses[e_order[e_idx]], ground_truth.poses[g_order[g_idx]]


@dataclass(frozen=True)
class AteResult:
    """ATE statistics (metres), the alignment used and the per-pose errors."""

    stats: ErrorStats
    alignment: np.ndarray
    errors: np.ndarray
    aligned_positions: np.ndarray
    reference_positions: np.ndarray


def absolute_trajectory_error(
    estimate: Trajectory, ground_truth: Trajectory, max_dt: float = 0.02, align: bool = True
) -> AteResult:
    """ATE of ``estimate`` against ``ground_truth`` after SE(3) Umeyama alignment.

    Raises ValueError when fewer than 2 poses associate.
    """
    est, ref = associate_trajectories(estimate, ground_truth, max_dt)
    if len(est) < 2:
        raise ValueError(
            f"only {len(est)} estimated poses have a ground-truth pose within {max_dt} s; "
            f"is the ground truth of this sequence?"
        )
    p_est, p_ref = est[:, :3, 3], ref[:, :3, 3]
    alignment = umeyama_alignment(p_est, p_ref) if align else np.eye(4)
    aligned = p_est @ alignment[:3, :3].T + alignment[:3, 3]
    errors = np.linalg.norm(aligned - p_ref, axis=1)
    return AteResult(ErrorStats.of(errors), alignment, errors, aligned, p_ref)


@dataclass(frozen=True)
class RpeResult:
    """RPE statistics: translation (metres) and rotation (degrees) per pair."""

    translation: ErrorStats
    rotation_deg: ErrorStats
    delta: float
    unit: str


def relative_pose_error(
    estimate: Trajectory,
    ground_truth: Trajectory,
    delta: float = 1,
    unit: str = "frames",
    max_dt: float = 0.02,
) -> RpeResult:
    """RPE over pairs ``delta`` frames apart (unit="frames") or ``delta`` metres apart ("m")."""
    est, ref = associate_trajectories(estimate, ground_truth, max_dt)
    pairs = _rpe_pairs(ref, delta, unit)
    t_err, r_err = [], []
    for i, k in pairs:
        rel_ref = np.linalg.inv(ref[i]) @ ref[k]
        rel_est = np.linalg.inv(est[i]) @ est[k]
        err = np.linalg.inv(rel_ref) @ rel_est
        t_err.append(np.linalg.norm(err[:3, 3]))
        cos = np.clip((np.trace(err[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
        r_err.append(np.degrees(np.arccos(cos)))
    return RpeResult(ErrorStats.of(np.array(t_err)), ErrorStats.of(np.array(r_err)), delta, unit)


def _rpe_pairs(ref: np.ndarray, delta: float, unit: str) -> list[tuple[int, int]]:
    n = len(ref)
    if unit == "frames":
        step = int(delta)
        if step < 1:
            raise ValueError("delta in frames must be >= 1")
        return [(i, i + step) for i in range(n - step)]
    if unit == "m":
        steps = np.linalg.norm(np.diff(ref[:, :3, 3], axis=0), axis=1)
        path = np.concatenate([[0.0], np.cumsum(steps)])
        pairs = []
        for i in range(n):
            k = int(np.searchsorted(path, path[i] + delta))
            if k < n:
                pairs.append((i, k))
        return pairs
    raise ValueError(f"unknown RPE unit {unit!r}: use 'frames' or 'm'")

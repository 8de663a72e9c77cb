"""`slam-app evaluate`: a run folder's trajectory against ground truth, numbers and pictures.

ATE after SE(3) Umeyama alignment and RPE over 1 frame and 1 m (definitions in
:mod:`slam.eval.metrics`); the figures go into the run's ``metrics.json`` under ``evaluation``
and two PNGs: ``trajectory_top.png`` (x-y) and ``trajectory_side.png`` (x-z), estimate vs
ground truth with the estimate coloured by its ATE.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from slam.errors import SlamError, TrajectoryFormatError
from slam.eval.metrics import AteResult, absolute_trajectory_error, relative_pose_error
from slam.io.atomic import atomic_path, atomic_write_text
from slam.io.trajectory import read_tum
from slam.types import Trajectory


@dataclass(frozen=True)
class Evaluation:
    """Metrics of one run against ground truth, and the files written."""

    metrics: dict
    plots: list[Path]
    ground_truth: Path


def find_ground_truth(run_dir: Path) -> Path:
    """The ground truth of the run's dataset: ``groundtruth.txt`` beside the dataset named in
    ``metrics.json`` (TUM layout), else SlamError asking for ``--gt``."""
    metrics_path = run_dir / "metrics.json"
    if metrics_path.is_file():
        recorded = _read_metrics(metrics_path).get("dataset", {}).get("path", "")
        if recorded and (Path(recorded) / "groundtruth.txt").is_file():
            return Path(recorded) / "groundtruth.txt"
    raise SlamError(f"{run_dir}: no ground truth found for this run; pass --gt FILE (TUM format)")


def evaluate_run(run_dir: Path | str, gt_path: Optional[Path] = None, max_dt: float = 0.02) -> Evaluation:
    """Evaluate ``run_dir/trajectory.tum`` against ``gt_path`` (TUM format; found if omitted)."""
    run_dir = Path(run_dir)
    est_path = run_dir / "trajectory.tum"
    if not est_path.is_file():
        raise SlamError(f"{run_dir}: no trajectory.tum; is this a slam-app run folder?")
    gt_path = Path(gt_path) if gt_path else find_ground_truth(run_dir)
    try:
        estimate, ground_truth = read_tum(est_path), read_tum(gt_path)
    except TrajectoryFormatError as exc:
        raise SlamError(str(exc)) from None
    try:
        ate = absolute_trajectory_error(estimate, ground_truth, max_dt)
    except ValueError as exc:
        raise SlamError(f"{gt_path}: {exc}") from None
    metrics = {
        "ground_truth": str(gt_path),
        "max_dt": max_dt,
        "ate": ate.stats.to_dict(),
        "rpe_1_frame": _rpe(estimate, ground_truth, 1, "frames", max_dt),
        "rpe_1_m": _rpe(estimate, ground_truth, 1.0, "m", max_dt),
    }
    plots = plot_trajectory(ate, run_dir)
    metrics["plots"] = [p.name for p in plots]
    _merge_metrics(run_dir / "metrics.json", {"evaluation": metrics})
    return Evaluation(metrics, plots, gt_path)


def _rpe(estimate: Trajectory, gt: Trajectory, delta: float, unit: str, max_dt: float) -> dict:
    result = relative_pose_error(estimate, gt, delta, unit, max_dt)
    return {"translation_m": result.translation.to_dict(), "rotation_deg": result.rotation_deg.to_dict()}


def _read_metrics(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SlamError(f"{path}: not a readable metrics file ({exc}); remove or repair it") from None
    if not isinstance(data, dict):
        raise SlamError(f"{path}: not a metrics file (expected a JSON object)")
    return data


def _merge_metrics(path: Path, update: dict) -> None:
    data = _read_metrics(path) if path.is_file() else {}
    data.update(update)
    atomic_write_text(path, json.dumps(data, indent=2))


def plot_trajectory(ate: AteResult, out_dir: Path) -> list[Path]:
    """Top (x-y) and side (x-z) views of the aligned estimate vs ground truth, as PNGs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for name, (a, b) in {"trajectory_top.png": (0, 1), "trajectory_side.png": (0, 2)}.items():
        fig, ax = plt.subplots(figsize=(6.4, 5.4), dpi=100)
        ref, est = ate.reference_positions, ate.aligned_positions
        ax.plot(ref[:, a], ref[:, b], "k--", lw=1.2, label="ground truth")
        points = ax.scatter(est[:, a], est[:, b], c=ate.errors, cmap="viridis", s=6, label="estimate")
        ax.plot(est[:, a], est[:, b], color="tab:blue", lw=0.5, alpha=0.5)
        fig.colorbar(points, ax=ax, label="ATE (m)")
        ax.set_xlabel("xyz"[a] + " (m)")
        ax.set_ylabel("xyz"[b] + " (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"ATE RMSE {ate.stats.rmse:.3f} m, max {ate.stats.max:.3f} m")
        ax.legend(loc="best", fontsize=8)
        fig.tight_layout()
        target = out_dir / name
        with atomic_path(target) as tmp:
            fig.savefig(tmp, format="png")
        plt.close(fig)
        paths.append(target)
    return paths


def format_evaluation(metrics: dict) -> str:
    """A short text table of the evaluation metrics."""
    ate, r1, rm = metrics["ate"], metrics["rpe_1_frame"], metrics["rpe_1_m"]
    rows = [
        ("ATE (m)", ate),
        ("RPE 1 frame (m)", r1["translation_m"]),
        ("RPE 1 frame (deg)", r1["rotation_deg"]),
        ("RPE 1 m (m)", rm["translation_m"]),
        ("RPE 1 m (deg)", rm["rotation_deg"]),
    ]
    lines = [f"{'metric':<18}{'rmse':>9}{'mean':>9}{'median':>9}{'max':>9}{'n':>6}"]
    for label, s in rows:
        cells = "".join(f"{'–':>9}" if s[k] is None else f"{s[k]:>9.4f}" for k in ("rmse", "mean", "median", "max"))
        lines.append(f"{label:<18}{cells}{s['count']:>6d}")
    return "\n".join(lines)


__all__ = ["Evaluation", "evaluate_run", "find_ground_truth", "format_evaluation", "plot_trajectory"]

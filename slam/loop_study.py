"""`slam-app loops`: every loop-closure mode on the same keyframes and descriptors, judged
against ground-truth loops.

Tracking (or the ground-truth poses, to judge detection alone) gives the keyframes once; they
are described once; each mode then runs on exactly the same input, so modes differ only in
what they are meant to differ in. Output folder:
``loop_eval.json`` (per mode: average_precision, max_recall_at_100_precision,
recall_by_view_angle, candidates, time_s, ...), ``loops.md`` (the table), ``pr_curves.png``,
``view_angles.png``, ``loops_trajectory.png``, ``<mode>/candidates.csv`` and, for the
hierarchical mode, ``hierarchical/topology.json`` and ``hierarchical/topology.png``.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from slam.config import SlamConfig, TrackingConfig, dump_config
from slam.errors import SlamError
from slam.eval.loops import (
    LoopMetrics,
    evaluate_candidates,
    format_loop_table,
    ground_truth_loops,
    plot_loops_on_trajectory,
    plot_pr_curves,
    plot_view_angle_histogram,
)
from slam.frontend.descriptors import describe_keyframes
from slam.frontend.loops import LOOP_MODES, DetectionResult, detect_loops
from slam.frontend.tracking import images_at, is_new_keyframe, track_dataset
from slam.io.atomic import atomic_write_text
from slam.io.base import RGBDDataset
from slam.types import Keyframe

log = logging.getLogger(__name__)


@dataclass
class LoopStudy:
    """Per-mode detections and metrics on one set of keyframes."""

    out_dir: Path
    keyframes: int
    ground_truth: dict
    detections: dict[str, DetectionResult]
    metrics: dict[str, LoopMetrics]
    table: str
    files: dict[str, Path] = field(default_factory=dict)


def keyframes_from_poses(dataset: RGBDDataset, poses: np.ndarray, config: TrackingConfig,
                         progress: bool = False) -> list[Keyframe]:
    """Keyframes chosen by the tracker's motion policy on given poses (e.g. ground truth).

    Frames without a pose (NaN) are skipped. Images are stored at ``config.keyframe_scale``.
    """
    from tqdm import tqdm

    k = dataset.intrinsics.scaled(config.keyframe_scale) if config.keyframe_scale != 1 else dataset.intrinsics
    keyframes: list[Keyframe] = []
    last_pose, last_index = None, -1
    for index in tqdm(range(len(dataset)), desc="keyframes", unit="frame", disable=not progress):
        pose = poses[index]
        if not np.isfinite(pose).all():
            continue
        if last_pose is not None and not is_new_keyframe(last_pose, pose, index - last_index, config):
            continue
        frame = dataset[index]
        rgb, depth = images_at(frame, k)
        if rgb is frame.rgb:  # a keyframe keeps its own images
            rgb, depth = rgb.copy(), depth.copy()
        keyframes.append(Keyframe(len(keyframes), index, frame.timestamp, pose.copy(), rgb, depth, k))
        last_pose, last_index = pose, index
    return keyframes


def study_loops(dataset: RGBDDataset, config: SlamConfig, modes: list[str], out_dir: Path,
                poses: Literal["tracked", "gt"] = "tracked", progress: bool = True) -> LoopStudy:
    """Run ``modes`` on the same keyframes/descriptors of ``dataset`` and evaluate each.

    Raises SlamError when the dataset has no ground truth (loops cannot be judged), for an
    unknown mode, or when there are too few keyframes.
    """
    unknown = [m for m in modes if m not in LOOP_MODES]
    if unknown:
        raise SlamError(f"unknown loop mode(s) {', '.join(unknown)}; known: {', '.join(LOOP_MODES)}")
    if dataset.ground_truth is None or dataset.has_ground_truth.sum() < 2:
        raise SlamError(f"{dataset.root}: no ground truth, so loops cannot be judged; "
                        f"use `slam-app process --loops MODE` to run loop closure without evaluation")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {"config": atomic_write_text(out_dir / "config.yaml", dump_config(config))}

    if poses == "gt":
        keyframes = keyframes_from_poses(dataset, dataset.frame_poses, config.tracking, progress)
    else:
        keyframes = track_dataset(dataset, config.tracking, progress=progress,
                                  prefetch=config.dataset.prefetch, verify_config=config.verify).keyframes
    if len(keyframes) < 3:
        raise SlamError(f"only {len(keyframes)} keyframes: too few to look for loops")
    gt_poses = np.array([dataset.frame_poses[kf.frame_index] for kf in keyframes])
    log.info("%d keyframes (%s poses)", len(keyframes), poses)

    start = time.perf_counter()
    descriptors = describe_keyframes(keyframes, config.descriptors, cache_dir=out_dir / "cache", progress=progress)
    describe_s = time.perf_counter() - start
    gt = ground_truth_loops(keyframes, gt_poses, config.loop_eval)
    log.info("ground truth: %s", gt.summary())

    detections, metrics = {}, {}
    for mode in modes:
        detection = detect_loops(mode, keyframes, descriptors, config.loops)
        detections[mode] = detection
        metrics[mode] = evaluate_candidates(detection.candidates, gt, config.loop_eval, detection.seconds)
        files[f"{mode}_candidates"] = _write_candidates(out_dir / mode / "candidates.csv", detection, gt)
        if detection.topology is not None:
            files["topology"] = atomic_write_text(out_dir / mode / "topology.json", json.dumps(detection.topology))
            from slam.frontend.loops.hierarchical import plot_topology

            positions = np.array([kf.pose[:3, 3] for kf in keyframes])
            files["topology_png"] = plot_topology(positions, detection.topology, out_dir / mode / "topology.png")

    summary = {
        "dataset": str(dataset.root),
        "poses": poses,
        "keyframes": len(keyframes),
        "descriptor": config.descriptors.method,
        "describe_s": describe_s,
        "ground_truth": gt.summary(),
        "loop_eval_config": config.loop_eval.model_dump(mode="json"),
    }
    report = {mode: {**m.to_dict(), "time_s": m.seconds} for mode, m in metrics.items()}
    files["loop_eval"] = atomic_write_text(out_dir / "loop_eval.json", json.dumps({**report, "_run": summary}, indent=2))
    table = format_loop_table(metrics)
    files["table"] = atomic_write_text(out_dir / "loops.md", table + "\n")
    positions = np.array([p[:3, 3] for p in gt_poses])
    files["pr"] = plot_pr_curves(metrics, out_dir / "pr_curves.png")
    files["angles"] = plot_view_angle_histogram(metrics, gt, out_dir / "view_angles.png")
    files["trajectory"] = plot_loops_on_trajectory(
        positions, {m: d.candidates for m, d in detections.items()}, gt, out_dir / "loops_trajectory.png"
    )
    return LoopStudy(out_dir, len(keyframes), summary["ground_truth"], detections, metrics, table, files)


def _write_candidates(path: Path, detection: DetectionResult, gt) -> Path:
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(["i", "j", "score", "true_loop", "view_angle_deg"])
    for c in detection.candidates:
        a, b = min(c.i, c.j), max(c.i, c.j)
        writer.writerow([c.i, c.j, f"{c.score:.6f}", int((a, b) in gt.pairs), f"{gt.angle(a, b):.1f}"])
    return atomic_write_text(path, buffer.getvalue())

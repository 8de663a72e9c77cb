"""The SLAM run, as a recipe: track, detect loops, optimise, fuse, write, evaluate.

The algorithm modules know nothing of files; this module knows nothing of the command line.
Every output is written atomically, and each stage's outputs are written as soon as the stage
ends, so an interrupted run (Ctrl-C, a crash in a later stage) leaves valid files for the
stages it finished.
"""

from __future__ import annotations

import json
import logging
import platform
import resource
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from slam import __version__
from slam.backend.mapping import TSDFMap
from slam.backend.pose_graph import (
    OdometryEdge,
    PoseGraphResult,
    build_pose_graph,
    optimise_pose_graph,
    propagate_to_frames,
    write_g2o,
    write_pose_graph_json,
)
from slam.config import SlamConfig, dump_config
from slam.errors import SlamError
from slam.frontend.tracking import TrackingOutput, track_dataset
from slam.io.atomic import atomic_write_text
from slam.io.base import RGBDDataset
from slam.io.trajectory import write_tum
from slam.types import LoopEdge, Trajectory

log = logging.getLogger(__name__)


@dataclass
class RunResult:
    """What a run produced: where, the trajectory of every frame, metrics and stage times."""

    out_dir: Path
    trajectory: Trajectory
    keyframe_trajectory: Trajectory
    metrics: dict
    files: dict[str, Path] = field(default_factory=dict)


def seed_everything(seed: int) -> None:
    """One seed for numpy, OpenCV (RANSAC), Open3D and torch (if installed)."""
    import cv2
    import open3d as o3d

    np.random.seed(seed)
    cv2.setRNGSeed(seed)
    o3d.utility.random.seed(seed)
    try:
        import torch

        torch.manual_seed(seed)
    except ImportError:  # torch is only needed by the CNN descriptor
        pass


def run(dataset: RGBDDataset, config: SlamConfig, out_dir: Path, progress: bool = True) -> RunResult:
    """Run the whole SLAM on ``dataset`` and write the run folder ``out_dir``.

    Returns the RunResult; raises SlamError for known problems (e.g. too few frames).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    timings: dict[str, float] = {}
    handler = _attach_run_log(out_dir / "run.log")
    try:
        seed_everything(config.seed)
        if config.deterministic:
            import open3d as o3d

            o3d.utility.set_max_threads(1)
        log.info("slam-app %s: %s (%d frames, %s layout) -> %s", __version__, dataset.root, len(dataset),
                 dataset.layout, out_dir)
        files["config"] = atomic_write_text(out_dir / "config.yaml", dump_config(config))
        if len(dataset) < 2:
            raise SlamError(f"{dataset.root}: {len(dataset)} frame(s) selected; tracking needs at least 2")

        tracking = _track(dataset, config, progress, timings)
        files.update(_write_trajectories(out_dir, tracking, tracking.frame_poses, _keyframe_poses(tracking)))

        loops, loop_report = _detect_loops(tracking, config, out_dir, progress, timings)
        graph_result = _optimise(tracking, loops, config, timings)
        loop_report.update(accepted=len(graph_result.kept_loops), pruned=len(graph_result.pruned_loops))
        files.update(_write_loops(out_dir, loop_report, graph_result))
        frame_poses = propagate_to_frames(
            tracking.frame_poses, tracking.frame_keyframe, _keyframe_poses(tracking), graph_result.poses
        )
        files.update(_write_trajectories(out_dir, tracking, frame_poses, graph_result.poses))
        files.update(_write_pose_graph(out_dir, tracking, loops, graph_result))

        files["mesh"] = _fuse(dataset, frame_poses, tracking, config, out_dir, progress, timings)

        trajectory = Trajectory(tracking.timestamps, frame_poses)
        keyframe_trajectory = Trajectory(
            np.array([kf.timestamp for kf in tracking.keyframes]), graph_result.poses
        )
        metrics = _metrics(dataset, tracking, graph_result, trajectory, timings)
        metrics["loops"] = {k: v for k, v in loop_report.items() if k not in ("rows", "topology")}
        files["metrics"] = atomic_write_text(out_dir / "metrics.json", json.dumps(metrics, indent=2))
        return RunResult(out_dir, trajectory, keyframe_trajectory, metrics, files)
    finally:
        logging.getLogger("slam").removeHandler(handler)
        handler.close()


# -- stages -------------------------------------------------------------------------------------
def _track(dataset: RGBDDataset, config: SlamConfig, progress: bool, timings: dict) -> TrackingOutput:
    tracking = track_dataset(dataset, config.tracking, progress=progress)
    timings["tracking"] = tracking.seconds
    log.info(
        "tracked %d frames in %.1f s (%.1f frames/s): %d keyframes, %d segment(s), statuses %s",
        len(tracking.statuses), tracking.seconds, len(tracking.statuses) / max(tracking.seconds, 1e-9),
        len(tracking.keyframes), tracking.segments, tracking.counts,
    )
    if tracking.lost_frames:
        log.warning("%d frame(s) could not be tracked; their poses are predictions", tracking.lost_frames)
    return tracking


def _detect_loops(tracking: TrackingOutput, config: SlamConfig, out_dir: Path, progress: bool,
                  timings: dict) -> tuple[list[LoopEdge], dict]:
    """Candidates of the configured mode, the best ``verify.max_candidates`` verified; returns
    the verified edges and a report of every candidate's fate (for loops.csv / metrics)."""
    from tqdm import tqdm

    report: dict = {"mode": config.loops.mode, "candidates": 0, "verified": 0, "rejections": {}, "rows": []}
    start = time.perf_counter()
    keyframes = tracking.keyframes
    if config.loops.mode == "none" or len(keyframes) < 3:
        timings["loops"] = time.perf_counter() - start
        return [], report
    from slam.frontend.descriptors import describe_keyframes
    from slam.frontend.loops import detect_loops
    from slam.frontend.verify import Verifier

    descriptors = describe_keyframes(keyframes, config.descriptors, cache_dir=out_dir / "cache", progress=progress)
    detection = detect_loops(config.loops.mode, keyframes, descriptors, config.loops)
    report["candidates"] = len(detection.candidates)
    report["topology"] = detection.topology
    verifier = Verifier(keyframes, config.verify)
    chosen = detection.candidates[: config.verify.max_candidates]
    injected = _false_candidates(keyframes, chosen, config)
    chosen = chosen + injected
    report["injected"] = len(injected)
    edges: list[LoopEdge] = []
    for candidate in tqdm(chosen, desc="verification", unit="candidate", disable=not progress):
        result = verifier.verify(candidate)
        if isinstance(result, LoopEdge):
            edges.append(result)
            report["rows"].append((candidate, "verified", ""))
        else:
            report["rows"].append((candidate, "rejected", result.reason))
    for candidate in detection.candidates[len(chosen):]:
        report["rows"].append((candidate, "not verified", f"beyond verify.max_candidates={config.verify.max_candidates}"))
    report["verified"] = len(edges)
    report["rejections"] = dict(verifier.rejections)
    timings["loops"] = time.perf_counter() - start
    log.info("loops (%s): %d candidates, %d verified of %d tried (rejections %s) in %.1f s",
             config.loops.mode, len(detection.candidates), len(edges), len(chosen), verifier.rejections,
             timings["loops"])
    return edges, report


def _false_candidates(keyframes, chosen, config: SlamConfig) -> list:
    """Random keyframe pairs outside the temporal window, for the false-loop experiment."""
    from slam.types import LoopCandidate

    count = int(round(config.loops.inject_false_fraction * max(len(chosen), 1))) if config.loops.inject_false_fraction else 0
    rng = np.random.default_rng(config.loops.inject_seed)
    taken = {(c.i, c.j) for c in chosen}
    window = config.loop_eval.exclusion_s
    pairs: list = []
    for _ in range(50 * count):
        if len(pairs) >= count:
            break
        i, j = sorted(int(v) for v in rng.choice(len(keyframes), 2, replace=False))
        if (i, j) in taken or abs(keyframes[j].timestamp - keyframes[i].timestamp) <= window:
            continue
        taken.add((i, j))
        pairs.append(LoopCandidate(i, j, 0.0, {"mode": "injected"}))
    return pairs


def _write_loops(out_dir: Path, report: dict, graph: PoseGraphResult) -> dict[str, Path]:
    """loops.csv: every candidate with its fate; topology.json for the hierarchical mode."""
    import csv
    import io

    kept, pruned = set(graph.kept_loops), set(graph.pruned_loops)
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(["i", "j", "score", "fate", "reason"])
    for candidate, fate, reason in report["rows"]:
        pair = (candidate.i, candidate.j)
        if fate == "verified":
            fate = "accepted" if pair in kept else "pruned by optimisation" if pair in pruned else fate
        if candidate.why.get("mode") == "injected":
            reason = f"injected false candidate; {reason}".rstrip("; ")
        writer.writerow([candidate.i, candidate.j, f"{candidate.score:.6f}", fate, reason])
    files = {"loops": atomic_write_text(out_dir / "loops.csv", buffer.getvalue())}
    if report.get("topology") is not None:
        files["topology"] = atomic_write_text(out_dir / "topology.json", json.dumps(report["topology"]))
    return files


def _optimise(tracking: TrackingOutput, loops: list[LoopEdge], config: SlamConfig, timings: dict) -> PoseGraphResult:
    start = time.perf_counter()
    edges = _odometry_edges(tracking)
    graph = build_pose_graph(_keyframe_poses(tracking), edges, loops, config.pose_graph)
    result = optimise_pose_graph(graph, config.pose_graph)
    timings["optimisation"] = time.perf_counter() - start
    return result


def _fuse(dataset: RGBDDataset, frame_poses: np.ndarray, tracking: TrackingOutput, config: SlamConfig,
          out_dir: Path, progress: bool, timings: dict) -> Path:
    from tqdm import tqdm

    start = time.perf_counter()
    tsdf = TSDFMap(dataset.intrinsics, config.mapping)
    usable = [k for k, s in enumerate(tracking.statuses) if s not in ("lost", "no_depth")]
    picks = usable[:: config.mapping.integrate_every]
    for k in tqdm(picks, desc="fusion", unit="frame", disable=not progress):
        frame = dataset[k]
        tsdf.integrate(frame.rgb, frame.depth, frame_poses[k])
    path = out_dir / "mesh.ply"
    mesh = tsdf.write_mesh(path)
    timings["fusion"] = time.perf_counter() - start
    log.info("fused %d frames into %d vertices, %d triangles in %.1f s", len(picks),
             len(mesh.vertices), len(mesh.triangles), timings["fusion"])
    return path


# -- outputs ------------------------------------------------------------------------------------
def _odometry_edges(tracking: TrackingOutput) -> list[OdometryEdge]:
    return [OdometryEdge(l.i, l.j, l.T_ij, l.information, l.kind) for l in tracking.links]


def _keyframe_poses(tracking: TrackingOutput) -> np.ndarray:
    return np.array([kf.pose for kf in tracking.keyframes]).reshape(-1, 4, 4)


def _write_trajectories(out_dir: Path, tracking: TrackingOutput, frame_poses: np.ndarray,
                        keyframe_poses: np.ndarray) -> dict[str, Path]:
    write_tum(Trajectory(tracking.timestamps, frame_poses), out_dir / "trajectory.tum")
    stamps = np.array([kf.timestamp for kf in tracking.keyframes])
    write_tum(Trajectory(stamps, keyframe_poses), out_dir / "keyframes.tum")
    return {"trajectory": out_dir / "trajectory.tum", "keyframes": out_dir / "keyframes.tum"}


def _write_pose_graph(out_dir: Path, tracking: TrackingOutput, loops: list[LoopEdge],
                      result: PoseGraphResult) -> dict[str, Path]:
    """The optimised graph (pruned loops removed) in Open3D's JSON and in g2o."""
    edges = _odometry_edges(tracking)
    kept = set(result.kept_loops)
    write_pose_graph_json(result.graph, out_dir / "pose_graph.json")
    write_g2o(result.poses, edges, [e for e in loops if (e.i, e.j) in kept], out_dir / "pose_graph.g2o")
    return {"pose_graph": out_dir / "pose_graph.json", "pose_graph_g2o": out_dir / "pose_graph.g2o"}


def _metrics(dataset: RGBDDataset, tracking: TrackingOutput, graph: PoseGraphResult,
             trajectory: Trajectory, timings: dict) -> dict:
    from slam.eval.metrics import absolute_trajectory_error, relative_pose_error

    n = len(tracking.statuses)
    total = sum(timings.values())
    metrics: dict = {
        "dataset": {"path": str(Path(dataset.root).resolve()), "layout": dataset.layout, "frames": n,
                    "rate_hz": dataset.rate_hz},
        "tracking": {"keyframes": len(tracking.keyframes), "segments": tracking.segments,
                     "statuses": tracking.counts, "lost_frames": tracking.lost_frames},
        "time_s": {**{k: round(v, 3) for k, v in timings.items()}, "total": round(total, 3)},
        "frames_per_second": {
            "tracking": n / max(timings.get("tracking", 0), 1e-9),
            "end_to_end": n / max(total, 1e-9),
        },
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "versions": _versions(),
    }
    if dataset.ground_truth is not None and dataset.has_ground_truth.sum() >= 2:
        gt = Trajectory(dataset.timestamps[dataset.has_ground_truth], dataset.frame_poses[dataset.has_ground_truth])
        tracked = Trajectory(tracking.timestamps, tracking.frame_poses)
        metrics["ate"] = absolute_trajectory_error(trajectory, gt).stats.to_dict()
        metrics["ate_tracking_only"] = absolute_trajectory_error(tracked, gt).stats.to_dict()
        metrics["rpe_1_frame"] = _rpe_dict(relative_pose_error(trajectory, gt, 1, "frames"))
        metrics["rpe_1_m"] = _rpe_dict(relative_pose_error(trajectory, gt, 1.0, "m"))
    return metrics


def _rpe_dict(result) -> dict:
    return {"translation_m": result.translation.to_dict(), "rotation_deg": result.rotation_deg.to_dict()}


def _versions() -> dict:
    import cv2
    import open3d as o3d

    versions = {"slam-app": __version__, "python": platform.python_version(), "numpy": np.__version__,
                "open3d": o3d.__version__, "opencv": cv2.__version__}
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True,
                                text=True, timeout=5)
        if commit.returncode == 0:
            versions["git"] = commit.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return versions


def _attach_run_log(path: Path) -> logging.Handler:
    handler = logging.FileHandler(path, mode="w")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    handler.setLevel(logging.DEBUG)
    logger = logging.getLogger("slam")
    logger.addHandler(handler)
    if logger.level == logging.NOTSET or logger.level > logging.INFO:
        logger.setLevel(logging.INFO)
    return handler


def default_out_dir(dataset_root: Path, cwd: Optional[Path] = None) -> Path:
    """``runs/<dataset>-<time>`` under the working directory — or under the home folder when
    the working directory is inside the dataset (outputs never go into a dataset folder)."""
    cwd = (cwd or Path.cwd()).resolve()
    base = cwd / "runs"
    if _inside(base, dataset_root):
        base = Path.home() / "slam-app-runs"
    return base / f"{Path(dataset_root).resolve().name}-{time.strftime('%Y%m%d-%H%M%S')}"


def check_out_dir(out_dir: Path, dataset_root: Path) -> None:
    """Refuse an output folder inside the dataset folder (it would mix outputs with data)."""
    if _inside(out_dir, dataset_root):
        raise SlamError(f"output folder {out_dir} is inside the dataset folder {dataset_root}; choose another -o")


def _inside(path: Path, root: Path) -> bool:
    path, root = Path(path).resolve(), Path(root).resolve()
    return path == root or root in path.parents

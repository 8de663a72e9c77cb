"""`slam-app experiment noisy-odometry`: the backend experiment of the HUTS paper.

The front end is taken out of the comparison: keyframes are chosen on the ground-truth poses,
their odometry is the ground-truth relative motion with Gaussian noise added per step
(``experiment.noisy_odometry``: mean and sigma of translation and rotation, ``seeds`` draws), and
each loop mode's *verified* loops (detected on the images, verified by ASIFT + PnP + ICP, so
independent of the noise) are added before the same robust optimisation. The odometry edges
carry the inverse of the injected covariance (``information: noise``, the default) or the
information the tracker would give from the depth images (``depth``). The table gives the APE
(absolute position error of the keyframes after SE(3) alignment) min / mean / max / RMSE per mode,
averaged over the seeds, next to the noisy input's. A second table does the same with the
dataset's real odometry (tracked keyframes), so the two settings can be compared.

Outputs: ``noisy_odometry.json`` (per table and mode: ape_min, ape_mean, ape_max, ape_rmse,
ape_mean_std over seeds, loops kept), ``noisy_odometry.md``, ``ape.png``, and the first seed's
keyframe trajectories as TUM files (``<table>/<mode>.tum``, evo-readable).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from slam.backend.pose_graph import OdometryEdge, optimise_keyframes
from slam.compare import parse_modes
from slam.config import NoisyOdometryConfig, SlamConfig, dump_config
from slam.errors import SlamError
from slam.eval.metrics import ErrorStats, umeyama_alignment
from slam.io.atomic import atomic_write_text
from slam.io.base import RGBDDataset
from slam.io.trajectory import write_tum
from slam.types import Keyframe, LoopEdge, Trajectory

log = logging.getLogger(__name__)

INPUT_ROW = "noisy input"
TRACKED_ROW = "tracking (no loops)"


@dataclass
class ExperimentResult:
    out_dir: Path
    tables: dict[str, dict[str, dict]]
    text: str
    files: dict[str, Path] = field(default_factory=dict)


def noisy_steps(gt_poses: np.ndarray, noise: NoisyOdometryConfig, seed: int) -> list[np.ndarray]:
    """Relative motions inv(G_k) G_{k+1} of ``gt_poses`` (K, 4, 4), each perturbed by
    translation ~ N(mean, sigma) per axis (m) and a rotation vector ~ N(mean, sigma) per axis
    (degrees) composed on the right."""
    rng = np.random.default_rng(seed)
    steps = []
    for a, b in zip(gt_poses[:-1], gt_poses[1:]):
        step = np.linalg.inv(a) @ b
        noise_T = np.eye(4)
        rotvec = np.radians(rng.normal(noise.rotation_mean_deg, noise.rotation_sigma_deg, 3))
        noise_T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
        noise_T[:3, 3] = rng.normal(noise.translation_mean, noise.translation_sigma, 3)
        steps.append(step @ noise_T)
    return steps


def chain(first: np.ndarray, steps: list[np.ndarray]) -> np.ndarray:
    """Poses from a first pose and relative steps T_k,k+1."""
    poses = [np.asarray(first, dtype=np.float64)]
    for step in steps:
        poses.append(poses[-1] @ step)
    return np.array(poses)


def ape_stats(poses: np.ndarray, gt_poses: np.ndarray) -> ErrorStats:
    """Position errors of ``poses`` against ``gt_poses`` (same order) after SE(3) alignment."""
    p, q = poses[:, :3, 3], gt_poses[:, :3, 3]
    alignment = umeyama_alignment(p, q)
    return ErrorStats.of(np.linalg.norm(p @ alignment[:3, :3].T + alignment[:3, 3] - q, axis=1))


def noisy_odometry_experiment(dataset: RGBDDataset, config: SlamConfig, modes: list[str], out_dir: Path,
                              progress: bool = True, real_odometry: bool = True) -> ExperimentResult:
    """Run the experiment on ``dataset`` (it needs ground truth); write and return the tables."""
    from slam.loop_study import keyframes_from_poses
    from slam.pipeline import attach_run_log, odometry_edges, prepare, track

    modes = [m for m in parse_modes(",".join(modes)) if m != "none"]
    if dataset.ground_truth is None or dataset.has_ground_truth.sum() < 3:
        raise SlamError(f"{dataset.root}: the noisy-odometry experiment needs ground-truth poses; this dataset has none")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    handler = attach_run_log(out_dir / "run.log")
    try:
        prepare(config)
        files = {"config": atomic_write_text(out_dir / "config.yaml", dump_config(config))}
        noise = config.experiment.noisy_odometry
        tables: dict[str, dict[str, dict]] = {}
        loop_config = config
        if noise.verify_all:
            loop_config = config.model_copy(update={"verify": config.verify.model_copy(update={"budget_s": 0.0})})
            log.info("noisy-odometry: every candidate verified (experiment.noisy_odometry.verify_all)")

        # 1. ground-truth keyframes, noisy odometry
        keyframes = keyframes_from_poses(dataset, dataset.frame_poses, config.tracking, progress)
        if len(keyframes) < 3:
            raise SlamError(f"only {len(keyframes)} keyframes on the ground-truth poses: too few for the experiment")
        gt = np.array([kf.pose for kf in keyframes])
        # These keyframes' poses are the ground truth: a link prior carried along them would
        # hand the loops the truth, so here every pair is verified from its own features.
        gt_loop_config = loop_config.model_copy(
            update={"verify": loop_config.verify.model_copy(update={"link_prior": False})})
        edges = _loops_per_mode(keyframes, modes, gt_loop_config, out_dir / "cache", progress)
        if noise.information == "noise":
            info = [noise_information(noise)] * (len(keyframes) - 1)
        else:
            info = [_information(a, b, config) for a, b in zip(keyframes, keyframes[1:])]
        rows: dict[str, list] = {INPUT_ROW: [], **{m: [] for m in modes}}
        kept: dict[str, list[int]] = {m: [] for m in modes}
        for draw, seed in enumerate(range(noise.first_seed, noise.first_seed + noise.seeds)):
            steps = noisy_steps(gt, noise, seed)
            noisy = chain(gt[0], steps)
            odometry = [OdometryEdge(k, k + 1, steps[k], info[k]) for k in range(len(steps))]
            rows[INPUT_ROW].append(ape_stats(noisy, gt))
            if draw == 0:
                _write_keyframes(out_dir / "noisy_odometry" / "input.tum", keyframes, noisy)
            for mode in modes:
                result = optimise_keyframes(noisy, odometry, edges[mode], config.pose_graph)
                rows[mode].append(ape_stats(result.poses, gt))
                kept[mode].append(len(result.kept_loops))
                if draw == 0:
                    _write_keyframes(out_dir / "noisy_odometry" / f"{mode}.tum", keyframes, result.poses)
        tables["noisy_odometry"] = _table(rows, {m: (len(edges[m]), kept[m]) for m in modes})
        files["noisy"] = atomic_write_text(out_dir / "noisy_odometry.json", json.dumps(tables, indent=2))

        # 2. the dataset's own odometry
        if real_odometry:
            timings: dict[str, float] = {}
            tracking = track(dataset, config, progress, timings)
            usable = [k for k, kf in enumerate(tracking.keyframes) if dataset.has_ground_truth[kf.frame_index]]
            if len(usable) >= 3:
                tracked = np.array([kf.pose for kf in tracking.keyframes])
                gt_tracked = np.array([dataset.frame_poses[kf.frame_index] for kf in tracking.keyframes])
                odometry = odometry_edges(tracking, config.pose_graph)
                tracked_edges = _loops_per_mode(tracking.keyframes, modes, loop_config, out_dir / "cache-tracked",
                                                progress)
                real_rows: dict[str, list] = {TRACKED_ROW: [ape_stats(tracked[usable], gt_tracked[usable])]}
                real_kept = {}
                _write_keyframes(out_dir / "real_odometry" / "tracking.tum", tracking.keyframes, tracked)
                for mode in modes:
                    result = optimise_keyframes(tracked, odometry, tracked_edges[mode], config.pose_graph)
                    real_rows[mode] = [ape_stats(result.poses[usable], gt_tracked[usable])]
                    real_kept[mode] = (len(tracked_edges[mode]), [len(result.kept_loops)])
                    _write_keyframes(out_dir / "real_odometry" / f"{mode}.tum", tracking.keyframes, result.poses)
                tables["real_odometry"] = _table(real_rows, real_kept)
            else:
                log.warning("real odometry: only %d tracked keyframes have ground truth; table skipped", len(usable))
        files["noisy"] = atomic_write_text(out_dir / "noisy_odometry.json", json.dumps(tables, indent=2))
        text = format_experiment(tables, noise, len(keyframes))
        files["table"] = atomic_write_text(out_dir / "noisy_odometry.md", text)
        files["plot"] = _plot(tables, out_dir / "ape.png")
        return ExperimentResult(out_dir, tables, text, files)
    finally:
        logging.getLogger("slam").removeHandler(handler)
        handler.close()


def _loops_per_mode(keyframes: list[Keyframe], modes: list[str], config: SlamConfig, cache_dir: Path,
                    progress: bool) -> dict[str, list[LoopEdge]]:
    """Each mode's verified loop edges on ``keyframes`` (one description, one shared verifier)."""
    from slam.pipeline import describe, find_loops, new_verifier

    descriptors = describe(keyframes, config, cache_dir, progress, {}, modes=modes)
    verifier = new_verifier(keyframes, config, descriptors)
    edges = {}
    for mode in modes:
        mode_config = config.model_copy(update={"loops": config.loops.model_copy(update={"mode": mode})})
        start = time.perf_counter()
        edges[mode], report = find_loops(keyframes, descriptors, verifier, mode_config, progress, {})
        log.info("%s: %d candidates, %d verified in %.1f s", mode, report["candidates"], len(edges[mode]),
                 time.perf_counter() - start)
    return edges


def noise_information(noise: NoisyOdometryConfig) -> np.ndarray:
    """Inverse covariance of the injected noise, Open3D order (rotation in rad, translation in m);
    a zero sigma is floored at 1e-4 so the matrix stays finite."""
    rot = max(np.radians(noise.rotation_sigma_deg), 1e-4)
    trans = max(noise.translation_sigma, 1e-4)
    return np.diag([1 / rot**2] * 3 + [1 / trans**2] * 3)


def _information(a: Keyframe, b: Keyframe, config: SlamConfig) -> np.ndarray:
    """The odometry information the tracker would give this keyframe step (from the depth images
    at the true relative pose), so the backend weighs odometry and loops as in a real run."""
    from slam.frontend.tracking import keyframe_information
    from slam.pipeline import odometry_information

    T_ab = np.linalg.inv(a.pose) @ b.pose
    raw = keyframe_information(b, a, T_ab, config.tracking.odometry_distance, config.tracking.depth_max)
    return odometry_information(T_ab, raw, config.pose_graph)


def _write_keyframes(path: Path, keyframes: list[Keyframe], poses: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_tum(Trajectory(np.array([kf.timestamp for kf in keyframes]), poses), path)


def _table(rows: dict[str, list[ErrorStats]], loops: dict[str, tuple[int, list[int]]]) -> dict[str, dict]:
    table = {}
    for name, stats in rows.items():
        means = np.array([s.mean for s in stats])
        entry = {
            "ape_min": float(np.mean([s.min for s in stats])),
            "ape_mean": float(means.mean()),
            "ape_max": float(np.mean([s.max for s in stats])),
            "ape_rmse": float(np.mean([s.rmse for s in stats])),
            "ape_mean_std": float(means.std()),
            "runs": len(stats),
        }
        if name in loops:
            entry["verified_loops"] = loops[name][0]
            entry["kept_loops_mean"] = float(np.mean(loops[name][1]))
        table[name] = entry
    return table


def _seed_text(noise: NoisyOdometryConfig) -> str:
    if noise.first_seed == 0:
        return f"{noise.seeds} seeds"
    last = noise.first_seed + noise.seeds - 1
    return f"seed {last}" if noise.seeds == 1 else f"seeds {noise.first_seed}-{last}"


def format_experiment(tables: dict[str, dict[str, dict]], noise: NoisyOdometryConfig, keyframes: int) -> str:
    titles = {"noisy_odometry": f"Ground-truth odometry + noise (translation N({noise.translation_mean}, "
                                f"{noise.translation_sigma}) m, rotation N({noise.rotation_mean_deg}, "
                                f"{noise.rotation_sigma_deg}) deg per step and axis; {_seed_text(noise)}; "
                                f"{keyframes} keyframes"
                                f"{'; every candidate verified' if noise.verify_all else ''})",
              "real_odometry": "The dataset's own (tracked) odometry"}
    lines = []
    for key, table in tables.items():
        lines += [f"### {titles[key]}", "", "| | APE min (m) | APE mean (m) | APE max (m) | APE RMSE (m) | verified loops |",
                  "|---|---|---|---|---|---|"]
        for name, e in table.items():
            spread = f" ± {e['ape_mean_std']:.4f}" if e["runs"] > 1 else ""
            loops = f"{e['verified_loops']} ({e['kept_loops_mean']:.0f} kept)" if "verified_loops" in e else "–"
            lines.append(f"| {name} | {e['ape_min']:.4f} | {e['ape_mean']:.4f}{spread} | {e['ape_max']:.4f} | "
                         f"{e['ape_rmse']:.4f} | {loops} |")
        lines.append("")
    return "\n".join(lines)


def _plot(tables: dict[str, dict[str, dict]], path: Path) -> Path:
    from slam.eval.loops import _new_figure, _save

    fig = _new_figure(5.5 * len(tables), 4.0)
    for k, (key, table) in enumerate(tables.items()):
        ax = fig.add_subplot(1, len(tables), k + 1)
        names = list(table)
        means = [table[n]["ape_mean"] for n in names]
        ax.bar(range(len(names)), means, yerr=[table[n]["ape_mean_std"] for n in names], color="tab:blue")
        ax.scatter(range(len(names)), [table[n]["ape_max"] for n in names], color="tab:red", marker="_", s=200,
                   label="max")
        ax.set_xticks(range(len(names)), names, rotation=20)
        ax.set_ylabel("APE mean (m)")
        ax.set_title(key.replace("_", " "))
        ax.legend()
    return _save(fig, path)


__all__ = ["ExperimentResult", "ape_stats", "chain", "format_experiment", "noisy_odometry_experiment", "noisy_steps"]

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
from typing import Optional, Sequence

import numpy as np

from slam import __version__
from slam.backend.mapping import TSDFMap
from slam.backend.pose_graph import (
    OdometryEdge,
    PoseGraphResult,
    optimise_keyframes,
    propagate_to_frames,
    write_g2o,
    write_pose_graph_json,
)
from slam.config import PoseGraphConfig, SlamConfig, dump_config
from slam.errors import SlamError
from slam.frontend.tracking import TrackingOutput, track_dataset
from slam.io.atomic import atomic_write_text
from slam.io.base import RGBDDataset
from slam.io.trajectory import write_tum
from slam.memory import return_freed_memory
from slam.types import LoopEdge, Trajectory

log = logging.getLogger(__name__)


@dataclass
class RunResult:
    """What a run produced: where, the trajectory of every frame, metrics and stage times.

    loop_edges: the verified loop edges; kept_loops: the (i, j) of those the optimiser kept;
    edge_errors[(i, j)]: (metres, degrees) of each verified edge against ground truth, when known;
    false_loops: the (i, j) of verified edges beyond the loop_eval.edge_max_error_* limits.
    """

    out_dir: Path
    trajectory: Trajectory
    keyframe_trajectory: Trajectory
    metrics: dict
    files: dict[str, Path] = field(default_factory=dict)
    loop_edges: list[LoopEdge] = field(default_factory=list)
    kept_loops: list[tuple[int, int]] = field(default_factory=list)
    candidates: list = field(default_factory=list)
    edge_errors: dict[tuple[int, int], tuple[float, float]] = field(default_factory=dict)
    false_loops: set[tuple[int, int]] = field(default_factory=set)


def seed_everything(seed: int) -> None:
    """One seed for numpy, OpenCV (RANSAC), Open3D and torch if it is loaded. torch is not
    imported for this: only the CNN descriptor uses it, and it seeds torch itself when it loads
    (slam.frontend.descriptors); importing it here cost every run ~170 MB of memory and ~2 s."""
    import sys

    import cv2
    import open3d as o3d

    np.random.seed(seed)
    cv2.setRNGSeed(seed)
    o3d.utility.random.seed(seed)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.manual_seed(seed)


def prepare(config: SlamConfig) -> None:
    """Seeds and, for a deterministic run, one Open3D thread (its parallel sums reorder)."""
    seed_everything(config.seed)
    if config.deterministic:
        import open3d as o3d

        o3d.utility.set_max_threads(1)


def run(dataset: RGBDDataset, config: SlamConfig, out_dir: Path, progress: bool = True,
        tracking: Optional[TrackingOutput] = None) -> RunResult:
    """Run the whole SLAM on ``dataset`` and write the run folder ``out_dir``.

    tracking: the output of an earlier :func:`track` of this dataset with this config, used
    instead of tracking again (several loop-closure runs over one tracking, as ``compare`` does
    in one call); its seconds are reported as the tracking stage's.
    Returns the RunResult; raises SlamError for known problems (e.g. too few frames).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    handler = attach_run_log(out_dir / "run.log")
    features = None  # the RootSIFT and ASIFT workers (keyframe_features), while there are any
    try:
        prepare(config)
        log.info("slam-app %s: %s (%d frames, %s layout) -> %s", __version__, dataset.root, len(dataset),
                 dataset.layout, out_dir)
        files = {"config": atomic_write_text(out_dir / "config.yaml", dump_config(config))}
        if tracking is None:
            features = keyframe_features(config) if config.loops.mode != "none" else None
            tracking = track(dataset, config, progress, timings, features)
        else:
            if len(tracking.statuses) != len(dataset):
                raise ValueError(f"the tracking given has {len(tracking.statuses)} frames, the dataset {len(dataset)}")
            timings["tracking"] = tracking.seconds
        files.update(_write_trajectories(out_dir, tracking, tracking.frame_poses, _keyframe_poses(tracking)))
        descriptors = None
        if config.loops.mode != "none":
            descriptors = describe(tracking.keyframes, config, out_dir / "cache", progress, timings, features,
                                   modes=(config.loops.mode,))
        verifier = new_verifier(tracking.keyframes, config, descriptors, features, tracking)
        result = close_loops_and_map(dataset, tracking, descriptors, verifier, config, out_dir, progress, timings,
                                     last_mode=True)
        result.files = {**files, **result.files}
        return result
    finally:
        if features is not None:
            features.close()
        logging.getLogger("slam").removeHandler(handler)
        handler.close()


def close_loops_and_map(dataset: RGBDDataset, tracking: TrackingOutput, descriptors, verifier, config: SlamConfig,
                        out_dir: Path, progress: bool, timings: dict, mesh: bool = True,
                        last_mode: bool = False) -> RunResult:
    """Everything after tracking, for one loop mode: detect (on ``descriptors``), verify (with
    ``verifier``, whose caches may be shared between modes), optimise, write the run folder,
    fuse the mesh (unless ``mesh`` is False) and the metrics. ``timings`` holds the stages
    already done (tracking, description) and receives this call's. ``last_mode``: no later
    call verifies with ``verifier`` or detects on ``descriptors``, so the verifier's caches and the
    descriptors' local features are released before fusion (which needs the memory: the peak of
    a long run is the fusion grid's mesh extraction)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    timings = dict(timings)
    files: dict[str, Path] = {}
    loops, loop_report = find_loops(tracking.keyframes, descriptors, verifier, config, progress, timings)
    if last_mode:
        verifier.release()
        if descriptors is not None:
            descriptors.release_local_features()
        return_freed_memory()
    errors = _edge_errors(loops, tracking, dataset)
    odometry = odometry_edges(tracking, config.pose_graph)
    graph_result = _optimise(tracking, odometry, loops, config, timings)
    loop_report.update(accepted=len(graph_result.kept_loops), pruned=len(graph_result.pruned_loops),
                       inconsistent=len(graph_result.rejected_loops),
                       tracking_only=bool(loops) and not graph_result.kept_loops)
    false_loops = false_edges(errors, config)
    loop_report.update(_judge_edges(loops, graph_result.kept_loops, errors, false_loops))
    drift = odometry_drift([(c.i, c.j) for c, _, _ in loop_report["rows"]], tracking, dataset)
    files.update(_write_loops(out_dir, loop_report, graph_result, errors, drift, loops))
    frame_poses = propagate_to_frames(
        tracking.frame_poses, tracking.frame_keyframe, _keyframe_poses(tracking), graph_result.poses
    )
    files.update(_write_trajectories(out_dir, tracking, frame_poses, graph_result.poses))
    files.update(_write_pose_graph(out_dir, odometry, loops, graph_result))
    if mesh:
        files["mesh"] = _fuse(dataset, frame_poses, tracking, config, out_dir, progress, timings)

    trajectory = Trajectory(tracking.timestamps, frame_poses)
    keyframe_trajectory = Trajectory(np.array([kf.timestamp for kf in tracking.keyframes]), graph_result.poses)
    metrics = _metrics(dataset, tracking, graph_result, trajectory, timings)
    metrics["loops"] = {k: v for k, v in loop_report.items() if k not in ("rows", "topology", "candidate_list")}
    files["metrics"] = atomic_write_text(out_dir / "metrics.json", json.dumps(metrics, indent=2))
    log.info("frames/s per stage: %s", ", ".join(f"{k} {v:.1f}" for k, v in metrics["frames_per_second"].items()))
    return RunResult(out_dir, trajectory, keyframe_trajectory, metrics, files, loops,
                     list(graph_result.kept_loops), loop_report.get("candidate_list", []), errors, false_loops)


# -- stages -------------------------------------------------------------------------------------
def keyframe_features(config: SlamConfig):
    """A :class:`slam.frontend.descriptors.KeyframeFeatures` for :func:`track` to fill and
    :func:`describe` to read: the description's RootSIFT extracted on the second core while tracking
    runs, and verification's fallback (ASIFT) features from what is left idle until the first
    candidate is verified (:func:`new_verifier` takes it). The caller closes it."""
    from slam.frontend.descriptors import KeyframeFeatures
    from slam.frontend.verify import fallback_extractor

    return KeyframeFeatures(config.descriptors.max_features, fallback_extractor(config.verify))


def track(dataset: RGBDDataset, config: SlamConfig, progress: bool, timings: dict,
          features=None) -> TrackingOutput:
    """Track ``dataset`` (at least 2 frames, else SlamError); its time goes to timings['tracking'].
    ``features`` (from :func:`keyframe_features`) is given every keyframe as it is made."""
    if len(dataset) < 2:
        raise SlamError(f"{dataset.root}: {len(dataset)} frame(s) selected; tracking needs at least 2")
    tracking = track_dataset(dataset, config.tracking, progress=progress, prefetch=config.dataset.prefetch,
                             on_keyframe=None if features is None else features.submit, verify_config=config.verify)
    timings["tracking"] = tracking.seconds
    log.info(
        "tracked %d frames in %.1f s (%.1f frames/s): %d keyframes, %d references, %d segment(s), "
        "statuses %s",
        len(tracking.statuses), tracking.seconds, len(tracking.statuses) / max(tracking.seconds, 1e-9),
        len(tracking.keyframes), tracking.references, tracking.segments, tracking.counts,
    )
    if tracking.relocalisation_tries:
        log.info("relocalisation: %d frame(s) the tracker could not place registered through the verifier, "
                 "%d placed", tracking.relocalisation_tries, tracking.counts.get("relocalised", 0))
    if tracking.lost_frames:
        log.warning("%d frame(s) could not be tracked; their poses are predictions", tracking.lost_frames)
    return tracking


def describe(keyframes: list, config: SlamConfig, cache_dir: Path, progress: bool, timings: dict,
             features=None, modes: Sequence[str] = ()):
    """Global/local descriptors of the keyframes (None below 3 keyframes: nothing to close),
    with the RootSIFT ``features`` extracted while tracking where given; where ``modes`` (the
    loop modes to run on them) include ``bow``, its vocabulary is fitted beside the VLAD one."""
    if len(keyframes) < 3:
        return None
    from slam.frontend.descriptors import describe_keyframes

    start = time.perf_counter()
    descriptors = describe_keyframes(keyframes, config.descriptors, cache_dir=cache_dir, progress=progress,
                                     precomputed=features, with_bow="bow" in modes)
    # a BoW fit beside the VLAD one is the bag-of-words detector's cost (find_loops), not the description's
    timings["description"] = time.perf_counter() - start - descriptors.bow_wait_seconds
    return descriptors


def new_verifier(keyframes: list, config: SlamConfig, descriptors=None, features=None, tracking=None):
    """The verifier of ``keyframes``, reusing the description stage's local features (when
    ``descriptors`` is given) and the fallback features ``features`` (from
    :func:`keyframe_features`) computed ahead: one per run, shared by every mode of a comparison.
    With ``tracking`` (whose keyframes these are), an edge serves as a link prior only if it
    agrees with the odometry (:func:`slam.backend.acceptance.odometry_test`): an edge the loop
    acceptance would refuse does not seed its link's other pairs."""
    from slam.frontend.verify import Verifier, local_features_of

    prior_ok = None
    if tracking is not None:
        from slam.backend.acceptance import odometry_test

        prior_ok = odometry_test(odometry_edges(tracking, config.pose_graph), config.pose_graph)
    return Verifier(keyframes, config.verify, local_features_of(descriptors), background=features, prior_ok=prior_ok)


def find_loops(keyframes: list, descriptors, verifier, config: SlamConfig, progress: bool,
               timings: dict) -> tuple[list[LoopEdge], dict]:
    """Candidates of the configured mode, verified in ``verify.order`` (at most
    ``verify.max_candidates``) until the budget (:func:`verification_budget`, from
    ``timings["tracking"]``) is spent; returns the verified edges and a report of every
    candidate's fate (for loops.csv / metrics)."""
    from tqdm import tqdm

    report: dict = {"mode": config.loops.mode, "candidates": 0, "verified": 0, "rejections": {}, "rows": []}
    if config.loops.mode == "none" or descriptors is None or len(keyframes) < 3:
        return [], report
    from slam.frontend.loops import detect_loops

    # a BoW vocabulary fitted beside the description (describe's modes) is still this detector's cost
    owed = (descriptors.bow_fit_seconds or 0.0) if config.loops.mode == "bow" else 0.0
    start = time.perf_counter()
    detection = detect_loops(config.loops.mode, keyframes, descriptors, config.loops)
    timings["detection"] = time.perf_counter() - start + owed
    report["candidates"] = len(detection.candidates)
    report["candidate_list"] = list(detection.candidates)
    report["topology"] = detection.topology
    vcfg = config.verify
    selected = select_for_verification(detection.candidates, vcfg.max_candidates or len(detection.candidates),
                                       vcfg.suppression_radius, vcfg.order)
    injected = _false_candidates(keyframes, selected, config)
    queue = interleave(selected, injected)  # injected ones spread evenly, so the budget reaches them alike
    report["injected"] = len(injected)
    edges: list[LoopEdge] = []
    rejections: dict[str, int] = {}
    budget = verification_budget(vcfg, timings.get("tracking", 0.0))
    report["budget_s"] = budget
    start = time.perf_counter()
    with tqdm(total=len(queue), desc="verification", unit="candidate", disable=not progress) as bar:
        tried = verifier.verify_queue(queue, budget, vcfg.workers, on_done=bar.update)
    wall = time.perf_counter() - start
    chosen = [candidate for candidate, _ in tried]
    if len(chosen) < len(queue):
        log.warning("loops (%s): verification budget of %.1f s (%s) spent after %d of %d candidates; "
                    "the rest are not verified (raise verify.budget_s, or 0 for no limit)",
                    config.loops.mode, budget, _budget_rule(vcfg), len(chosen), len(queue))
    for candidate, result in tried:
        if isinstance(result, LoopEdge):
            edges.append(result)
            report["rows"].append((candidate, "verified", _verified_how(result)))
        else:
            gate = result.reason.split(":")[0]
            rejections[gate] = rejections.get(gate, 0) + 1
            report["rows"].append((candidate, "rejected", result.reason))
    tried_pairs = {(c.i, c.j) for c in chosen}
    limit = f"budget of {budget:.1f} s spent" if len(chosen) < len(queue) else \
        f"beyond verify.max_candidates={vcfg.max_candidates}"
    for candidate in detection.candidates:
        if (candidate.i, candidate.j) not in tried_pairs:
            report["rows"].append((candidate, "not verified", limit))
    report["verified"] = len(edges)
    report["tried"] = len(chosen)
    report["rejections"] = rejections
    timings["verification"] = verifier.cost_of(tried)
    report["verification_wall_s"] = wall
    log.info("loops (%s): %d candidates, %d verified of %d tried (rejections %s); detection %.1f s, "
             "verification %.1f s (%.1f s wall on %d thread(s))", config.loops.mode, len(detection.candidates),
             len(edges), len(chosen), rejections, timings["detection"], timings["verification"], wall,
             vcfg.workers)
    return edges, report


def _verified_how(edge: LoopEdge) -> str:
    """What loops.csv says of a verified edge: from its features (""), from a link prior, or
    from its features after a link prior's fit failed."""
    prior, retried = edge.stats.get("prior"), edge.stats.get("retried_after_prior")
    if retried is not None:
        return f"from its features, after link prior {retried[0]}-{retried[1]} fit too loosely"
    return "" if prior is None else f"from link prior {prior[0]}-{prior[1]}"


def verification_budget(vcfg, tracking_s: float) -> float:
    """Seconds of verification a mode may spend: the larger of ``verify.budget_s`` and
    ``verify.budget_fraction`` of the tracking stage's time (0: no limit)."""
    if not vcfg.budget_s:
        return 0.0
    return max(vcfg.budget_s, vcfg.budget_fraction * tracking_s)


def _budget_rule(vcfg) -> str:
    return f"verify.budget_s={vcfg.budget_s:g}, verify.budget_fraction={vcfg.budget_fraction:g} of the tracking time"


def _edge_errors(edges: list[LoopEdge], tracking: TrackingOutput, dataset: RGBDDataset
                 ) -> dict[tuple[int, int], tuple[float, float]]:
    """(metres, degrees) between each edge's T_ij and the ground-truth relative pose, for the
    edges whose two keyframes have ground truth."""
    return relative_pose_errors({(e.i, e.j): e.T_ij for e in edges}, tracking.keyframes, dataset)


def odometry_drift(pairs, tracking: TrackingOutput, dataset: RGBDDataset) -> dict[tuple[int, int], tuple[float, float]]:
    """(metres, degrees) by which the *tracked* relative pose of each keyframe pair (i, j) is off
    the ground truth: the drift a loop edge between them is there to remove. A loop edge can
    only help where its own error is well below this."""
    poses = {k: kf.pose for k, kf in enumerate(tracking.keyframes)}
    return relative_pose_errors({(i, j): np.linalg.inv(poses[i]) @ poses[j] for i, j in pairs},
                                tracking.keyframes, dataset)


def relative_pose_errors(relative: dict, keyframes: list, dataset: RGBDDataset
                         ) -> dict[tuple[int, int], tuple[float, float]]:
    """relative[(i, j)] = T_ij (4x4, maps keyframe j's camera into i's) -> (metres, degrees) of
    ``inv(T_ij_true) @ T_ij``, for the pairs whose two keyframes have ground truth."""
    from slam.frontend.tracking import rotation_angle_deg

    if dataset.ground_truth is None:
        return {}
    errors = {}
    for (i, j), T_ij in relative.items():
        a, b = (keyframes[k].frame_index for k in (i, j))
        if not (dataset.has_ground_truth[a] and dataset.has_ground_truth[b]):
            continue
        truth = np.linalg.inv(dataset.frame_poses[a]) @ dataset.frame_poses[b]
        delta = np.linalg.inv(truth) @ T_ij
        errors[(i, j)] = (float(np.linalg.norm(delta[:3, 3])), rotation_angle_deg(delta[:3, :3]))
    return errors


def false_edges(errors: dict[tuple[int, int], tuple[float, float]], config: SlamConfig) -> set[tuple[int, int]]:
    """The judged edges off the ground truth by more than loop_eval.edge_max_error_m / _deg."""
    limit_m, limit_deg = config.loop_eval.edge_max_error_m, config.loop_eval.edge_max_error_deg
    return {pair for pair, (m, deg) in errors.items() if m > limit_m or deg > limit_deg}


def _judge_edges(edges: list[LoopEdge], kept: list[tuple[int, int]],
                 errors: dict[tuple[int, int], tuple[float, float]], false: set[tuple[int, int]]) -> dict:
    """Counts of verified / kept edges that agree with ground truth; None without ground truth."""
    if not errors and edges:
        return {"verified_true": None, "verified_false": None, "accepted_false": None, "judged": 0}
    kept_set = set(kept)
    return {
        "verified_true": len(errors) - len(false),
        "verified_false": len(false),
        "accepted_false": len(false & kept_set),
        "judged": len(errors),
    }


def select_for_verification(candidates: list, budget: int, radius: int, order: str = "score") -> list:
    """The candidates to verify: best score first, skipping (while the budget lasts) any whose
    two keyframes are both within ``radius`` keyframes of an already chosen pair — a near
    duplicate of a loop already being verified — so the budget covers more distinct places;
    skipped ones fill what is left of the budget. radius 0 = the best ``budget`` by score.

    order "per_link": candidates that name their sequence-graph link (``why["sequences"]``, the
    hierarchical mode) — the best pair of every link first (links by their best score), so
    every place the topology linked gets tried, then all the rest by score; candidates without
    a link keep the score order. (Round-robin over links instead — the second of every link
    before any third — verified 35 true edges of 221 tried on the rendered office walk at 5 Hz,
    against 108 of 241 for this order and 104 of 221 for score order: most links are weak, their
    second pairs rarely verify.)

    Either order, candidates marked ``why["finer"]`` (pairs only the hierarchical mode's finer
    scale of sequences reaches, ``loops.hierarchical.max_sequence_s``) come after all the others,
    in the same order among themselves: a budget spent before them verifies what the whole runs
    alone would have given, and one that reaches them adds the places those miss."""
    finer = [c for c in candidates if (c.why or {}).get("finer")]
    if not finer:
        return _select_group(candidates, budget, radius, order)
    others = [c for c in candidates if not (c.why or {}).get("finer")]
    return (_select_group(others, budget, radius, order)
            + _select_group(finer, max(budget - len(others), 0), radius, order))


def _select_group(candidates: list, budget: int, radius: int, order: str) -> list:
    """:func:`select_for_verification` within one group of candidates."""
    if order == "per_link":
        firsts, rest, seen = [], [], set()
        for k, c in enumerate(candidates):
            link = (c.why or {}).get("sequences", ("single", k))
            (rest if link in seen else firsts).append(c)
            seen.add(link)
        candidates = firsts + rest
    if radius <= 0:
        return list(candidates[:budget])
    chosen, skipped = [], []
    for c in candidates:
        if len(chosen) >= budget:
            break
        if any(abs(c.i - p.i) <= radius and abs(c.j - p.j) <= radius for p in chosen):
            skipped.append(c)
        else:
            chosen.append(c)
    return chosen + skipped[: max(budget - len(chosen), 0)]


def interleave(items: list, extra: list) -> list:
    """``items`` with ``extra`` spread evenly among them (the k-th extra after ~(k+1)/(n+1) of
    the items), both orders kept."""
    if not extra:
        return list(items)
    out, step = [], len(items) / (len(extra) + 1)
    at = [int(round(step * (k + 1))) for k in range(len(extra))]
    e = 0
    for k, item in enumerate(items):
        while e < len(extra) and at[e] <= k:
            out.append(extra[e])
            e += 1
        out.append(item)
    return out + extra[e:]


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


def _write_loops(out_dir: Path, report: dict, graph: PoseGraphResult,
                 errors: dict[tuple[int, int], tuple[float, float]],
                 drift: dict[tuple[int, int], tuple[float, float]], edges: list[LoopEdge]) -> dict[str, Path]:
    """loops.csv: every candidate with its fate; for a verified edge the standard deviations it
    is trusted to (``sigma_m``, ``sigma_deg``: see verify.edge_sigma_* and the cross-check); with
    ground truth the verified edge's error (metres, degrees) and the tracked odometry's error
    over the same keyframe pair (the drift the edge is there to remove); topology.json for the
    hierarchical mode."""
    import csv
    import io

    kept, pruned, inconsistent = set(graph.kept_loops), set(graph.pruned_loops), graph.rejected_loops
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    stats = {(e.i, e.j): e.stats for e in edges}
    writer.writerow(["i", "j", "score", "fate", "reason", "sigma_m", "sigma_deg", "gt_error_m", "gt_error_deg",
                     "odometry_error_m", "odometry_error_deg"])
    for candidate, fate, reason in report["rows"]:
        pair = (candidate.i, candidate.j)
        if fate == "verified" and pair in inconsistent:
            fate, reason = "inconsistent", "; ".join(filter(None, (inconsistent[pair], reason)))
        elif fate == "verified":
            fate = "accepted" if pair in kept else "pruned by optimisation" if pair in pruned else fate
        if candidate.why.get("mode") == "injected":
            reason = f"injected false candidate; {reason}".rstrip("; ")
        error = errors.get(pair) if fate != "rejected" else None
        sigma = stats.get(pair, {}) if fate != "rejected" else {}
        extra = [f"{sigma['sigma_m']:.4f}", f"{sigma['sigma_deg']:.2f}"] if "sigma_m" in sigma else ["", ""]
        extra += [f"{error[0]:.4f}", f"{error[1]:.2f}"] if error else ["", ""]
        odometry = drift.get(pair)
        extra += [f"{odometry[0]:.4f}", f"{odometry[1]:.2f}"] if odometry else ["", ""]
        writer.writerow([candidate.i, candidate.j, f"{candidate.score:.6f}", fate, reason, *extra])
    files = {"loops": atomic_write_text(out_dir / "loops.csv", buffer.getvalue())}
    if report.get("topology") is not None:
        files["topology"] = atomic_write_text(out_dir / "topology.json", json.dumps(report["topology"]))
    return files


def _optimise(tracking: TrackingOutput, odometry: list[OdometryEdge], loops: list[LoopEdge], config: SlamConfig,
              timings: dict) -> PoseGraphResult:
    start = time.perf_counter()
    result = optimise_keyframes(_keyframe_poses(tracking), odometry, loops, config.pose_graph)
    timings["optimisation"] = time.perf_counter() - start
    return result


def _fuse(dataset: RGBDDataset, frame_poses: np.ndarray, tracking: TrackingOutput, config: SlamConfig,
          out_dir: Path, progress: bool, timings: dict) -> Path:
    """Fuse the tracked frames at their final poses into mesh.ply, the frames decoded ahead on a
    second thread (the integration itself uses every core: TSDFMap.integrate)."""
    from tqdm import tqdm

    from slam.io.prefetch import prefetched

    start = time.perf_counter()
    tsdf = TSDFMap(dataset.intrinsics, config.mapping)
    usable = [k for k, s in enumerate(tracking.statuses) if s not in ("lost", "no_depth")]
    picks = usable[:: config.mapping.integrate_every]
    frames = prefetched((dataset[k] for k in picks), config.dataset.prefetch)
    for k, frame in zip(picks, tqdm(frames, total=len(picks), desc="fusion", unit="frame", disable=not progress)):
        tsdf.integrate(frame.rgb, frame.depth, frame_poses[k])
    path = out_dir / "mesh.ply"
    mesh = tsdf.write_mesh(path)
    timings["fusion"] = time.perf_counter() - start
    log.info("fused %d frames into %d vertices, %d triangles in %.1f s (%.1f frames/s)", len(picks),
             len(mesh.vertices), len(mesh.triangles), timings["fusion"],
             len(picks) / max(timings["fusion"], 1e-9))
    return path


# -- outputs ------------------------------------------------------------------------------------
def odometry_edges(tracking: TrackingOutput, config: PoseGraphConfig) -> list[OdometryEdge]:
    """The tracker's keyframe links as pose-graph odometry edges, their information calibrated
    by the odometry model (see :func:`odometry_information`)."""
    return [OdometryEdge(l.i, l.j, l.T_ij, odometry_information(l.T_ij, l.information, config), l.kind)
            for l in tracking.links]


def odometry_information(T_ij: np.ndarray, information: np.ndarray, config: PoseGraphConfig) -> np.ndarray:
    """The information of a tracked step: with ``information: calibrated`` the inverse of
    :func:`slam.backend.acceptance.step_covariance` (the tracker's shape, the model's scale);
    zero stays zero (a tracking break); else the tracker's own."""
    from slam.backend.acceptance import information_of, step_covariance

    info = np.asarray(information, dtype=np.float64)
    if config.information != "calibrated" or np.abs(info).max(initial=0.0) == 0.0:
        return info
    return information_of(step_covariance(T_ij, info, config))


def _keyframe_poses(tracking: TrackingOutput) -> np.ndarray:
    return np.array([kf.pose for kf in tracking.keyframes]).reshape(-1, 4, 4)


def _write_trajectories(out_dir: Path, tracking: TrackingOutput, frame_poses: np.ndarray,
                        keyframe_poses: np.ndarray) -> dict[str, Path]:
    write_tum(Trajectory(tracking.timestamps, frame_poses), out_dir / "trajectory.tum")
    stamps = np.array([kf.timestamp for kf in tracking.keyframes])
    write_tum(Trajectory(stamps, keyframe_poses), out_dir / "keyframes.tum")
    return {"trajectory": out_dir / "trajectory.tum", "keyframes": out_dir / "keyframes.tum"}


def _write_pose_graph(out_dir: Path, odometry: list[OdometryEdge], loops: list[LoopEdge],
                      result: PoseGraphResult) -> dict[str, Path]:
    """The optimised graph (pruned loops removed) in Open3D's JSON and in g2o."""
    kept = set(result.kept_loops)
    write_pose_graph_json(result.graph, out_dir / "pose_graph.json")
    write_g2o(result.poses, odometry, [e for e in loops if (e.i, e.j) in kept], out_dir / "pose_graph.g2o")
    return {"pose_graph": out_dir / "pose_graph.json", "pose_graph_g2o": out_dir / "pose_graph.g2o"}


def _metrics(dataset: RGBDDataset, tracking: TrackingOutput, graph: PoseGraphResult,
             trajectory: Trajectory, timings: dict) -> dict:
    from slam.eval.metrics import absolute_trajectory_error, relative_pose_error
    from slam.frontend.tracking_model import workers_peak_rss_mb

    n = len(tracking.statuses)
    total = sum(timings.values())
    metrics: dict = {
        "dataset": {"path": str(Path(dataset.root).resolve()), "layout": dataset.layout, "frames": n,
                    "rate_hz": dataset.rate_hz},
        "tracking": {"keyframes": len(tracking.keyframes), "references": tracking.references,
                     "segments": tracking.segments,
                     "statuses": tracking.counts, "lost_frames": tracking.lost_frames,
                     "relocalisation_tries": tracking.relocalisation_tries},
        "time_s": {**{k: round(v, 3) for k, v in timings.items()}, "total": round(total, 3)},
        # Frames of the sequence per second of each stage, and of the whole run.
        "frames_per_second": {
            **{stage: n / max(seconds, 1e-9) for stage, seconds in timings.items()},
            "end_to_end": n / max(total, 1e-9),
        },
        # This process's peak and the tracking model's worker's (slam.frontend.tracking_model),
        # summed: an upper bound of what the run held at once.
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0 + workers_peak_rss_mb(),
        "versions": _versions(),
    }
    if dataset.ground_truth is not None and dataset.has_ground_truth.sum() >= 2:
        gt = dataset.ground_truth_trajectory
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


def attach_run_log(path: Path, mode: str = "w", level: int = logging.DEBUG) -> logging.Handler:
    """The "slam" logger's records from ``level`` on into ``path`` (``mode`` "a" appends)."""
    handler = logging.FileHandler(path, mode=mode)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    handler.setLevel(level)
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

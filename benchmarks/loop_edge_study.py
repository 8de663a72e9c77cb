"""Loop-edge study: is every verified loop edge more accurate than the drift it is meant to remove?

Per dataset: the SLAM is tracked once (cached with --cache), then run without loop closure and
with one loop mode (the default config's, hierarchical unless --mode says otherwise) through
``slam.pipeline.close_loops_and_map``, the code path of ``slam-app process``. For every verified
edge it prints the edge's error against the ground-truth relative pose next to the tracked
odometry's error over the same keyframe pair (the drift), the view angle between the two
keyframes and the edge's fate (kept by acceptance and the optimiser, or why not); then one
summary row per dataset: medians and 90th percentiles of both errors, how many edges are well
below the drift (error < half the drift, in metres and in degrees), false edges kept, and the
ATE RMSE with and without loop closure.

An edge can only help where its error is well below that drift. This table is how loop-edge
changes are judged (issue 9).

    python benchmarks/loop_edge_study.py                          # fr1_rpy, cabinet, room, office, apartment
    python benchmarks/loop_edge_study.py tum_fr1_rpy synth:office:900:kinect-unregistered --cache /tmp/study
    python benchmarks/loop_edge_study.py tum_fr1_rpy --set verify.refine=none --edges

Datasets: folder names under the data folder ($SLAM_APP_DATA or ../shared/data), paths, or
``synth:SCENE[:FRAMES[:SENSOR]]`` (rendered at 320x240 into --out and tracked at full
resolution, like ``slam-app demo``). Overrides: --set KEY=VALUE (as ``slam-app process``).
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import numpy as np

from _common import cached_tracking, dataset_folder, format_table, machine_line

DEFAULT = ["tum_fr1_rpy", "tum_fr3_cabinet_keyframes", "synth:room:600", "synth:office:900", "synth:apartment:900"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("datasets", nargs="*", default=DEFAULT)
    parser.add_argument("--out", type=Path, default=Path("/tmp/slam-app-loop-study"))
    parser.add_argument("--cache", type=Path, default=None,
                        help="folder for tracking results, reused when dataset and tracking config match")
    parser.add_argument("--mode", default=None, help="loop mode (default: the config's loops.mode)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--edges", action="store_true", help="print every verified edge, not only the summary")
    args = parser.parse_args()

    from slam.config import load_config
    from slam.io import open_dataset

    print(machine_line(), flush=True)
    summary, edge_rows = [], []
    for spec in args.datasets:
        folder, overrides = dataset_folder(
            spec, args.out / "data", 320, 240, list(args.overrides) + ([f"loops.mode={args.mode}"] if args.mode else []))
        config = load_config(None, overrides)
        dataset = open_dataset(folder, config.dataset)
        name = spec.replace(":", "_").replace("/", "_")
        row, edges = study(dataset, config, args.out / name, args.cache, name)
        summary.append(row)
        edge_rows += edges
        print(f"# {name}: done", flush=True)
    if args.edges:
        print()
        print(format_table(["dataset", "i", "j", "view (deg)", "edge err (cm)", "edge err (deg)", "drift (cm)",
                            "drift (deg)", "sigma (cm / deg)", "fate"], edge_rows))
    print()
    print(format_table(["dataset", "mode", "verified", "inconsistent", "kept", "false kept", "edge err median (cm / deg)",
                        "edge err p90 (cm / deg)", "drift median (cm / deg)", "edges < drift/2 (m, deg)",
                        "vs depth camera (cm / deg)",
                        "ATE none (m)", "ATE loops (m)", "ratio"], summary))


def study(dataset, config, out_dir: Path, cache: Path | None, name: str) -> tuple[list, list]:
    from slam.pipeline import (
        close_loops_and_map,
        describe,
        new_verifier,
        odometry_drift,
        prepare,
    )

    prepare(config)
    timings: dict = {}
    tracking = cached_tracking(dataset, config, cache, name, timings)
    descriptors = describe(tracking.keyframes, config, out_dir / "cache", False, timings)
    verifier = new_verifier(tracking.keyframes, config, descriptors)
    none = config.model_copy(update={"loops": config.loops.model_copy(update={"mode": "none"})})
    base = close_loops_and_map(dataset, tracking, None, verifier, none, out_dir / "none", False, timings, mesh=False)
    start = time.perf_counter()
    result = close_loops_and_map(dataset, tracking, descriptors, verifier, config, out_dir / config.loops.mode,
                                 False, timings, mesh=False)
    seconds = time.perf_counter() - start
    pairs = [(e.i, e.j) for e in result.loop_edges]
    drift = odometry_drift(pairs, tracking, dataset)
    with open(result.out_dir / "loops.csv", newline="") as handle:
        table = {(int(r["i"]), int(r["j"])): r for r in csv.DictReader(handle)}
    depth_truth = _depth_camera_truth(dataset, tracking)
    rows, edge_err, drift_err, below, depth_err = [], [], [], 0, []
    for edge in result.loop_edges:
        pair = (edge.i, edge.j)
        error, odo = result.edge_errors.get(pair), drift.get(pair)
        if depth_truth is not None and pair[0] in depth_truth and pair[1] in depth_truth:  # none before the first stamp
            depth_err.append(_error(np.linalg.inv(depth_truth[pair[0]]) @ depth_truth[pair[1]], edge.T_ij))
        view = _view_angle(dataset, tracking, pair)
        fate = table.get(pair, {}).get("fate", "?")
        sigma = table.get(pair, {})
        trusted = f"{float(sigma['sigma_m']) * 100:.1f} / {float(sigma['sigma_deg']):.2f}" if sigma.get("sigma_m") else "-"
        if error and odo:
            edge_err.append(error)
            drift_err.append(odo)
            below += error[0] < odo[0] / 2 and error[1] < odo[1] / 2
        rows.append([name, edge.i, edge.j, view, *(_cm_deg(error) or ["-", "-"]), *(_cm_deg(odo) or ["-", "-"]),
                     trusted, fate])
    ate_none = base.metrics.get("ate", {}).get("rmse")
    ate_loops = result.metrics.get("ate", {}).get("rmse")
    loops = result.metrics["loops"]
    row = [name, config.loops.mode, loops.get("verified", 0), loops.get("inconsistent", 0), loops.get("accepted", 0),
           loops.get("accepted_false"), _pct(edge_err, 50), _pct(edge_err, 90), _pct(drift_err, 50),
           f"{below} of {len(edge_err)}", _pct(depth_err, 50), ate_none, ate_loops,
           (ate_loops / ate_none) if ate_none and ate_loops is not None else None]
    print(f"# {name}: {len(tracking.keyframes)} keyframes, loops stage {seconds:.1f} s", flush=True)
    return row, rows


def _depth_camera_truth(dataset, tracking) -> dict | None:
    """For a rendered dataset with a separate depth camera (synth.json's sensor), each
    keyframe's true depth-camera pose, T_world_color(t + depth_time_offset) @ T_color_depth:
    what an edge registered on depth measures. None for other data."""
    import json

    from slam.io.trajectory import poses_within

    meta = Path(dataset.root) / "synth.json"
    sensor = json.loads(meta.read_text()).get("sensor") if meta.is_file() else None
    if not sensor or "T_color_depth" not in sensor or dataset.ground_truth is None:
        return None
    gt = dataset.ground_truth
    times = np.array([kf.timestamp + sensor.get("depth_time_offset_s", 0.0) for kf in tracking.keyframes])
    found, poses = poses_within(gt.timestamps, gt.poses, times, 0.05)
    T_cd = np.asarray(sensor["T_color_depth"])
    return {int(k): pose @ T_cd for k, pose in zip(found, poses)}


def _error(truth: np.ndarray, measured: np.ndarray) -> tuple[float, float]:
    from slam.frontend.tracking import rotation_angle_deg

    delta = np.linalg.inv(truth) @ measured
    return float(np.linalg.norm(delta[:3, 3])), rotation_angle_deg(delta[:3, :3])


def _view_angle(dataset, tracking, pair) -> float | None:
    from slam.frontend.tracking import rotation_angle_deg

    a, b = (tracking.keyframes[k].frame_index for k in pair)
    if dataset.ground_truth is None or not (dataset.has_ground_truth[a] and dataset.has_ground_truth[b]):
        return None
    Ra, Rb = dataset.frame_poses[a][:3, :3], dataset.frame_poses[b][:3, :3]
    return rotation_angle_deg(Ra.T @ Rb)


def _cm_deg(error):
    return None if error is None else [error[0] * 100.0, error[1]]


def _pct(errors: list, q: float) -> str:
    if not errors:
        return "-"
    values = np.asarray(errors)
    return f"{np.percentile(values[:, 0], q) * 100:.1f} / {np.percentile(values[:, 1], q):.2f}"


if __name__ == "__main__":
    main()

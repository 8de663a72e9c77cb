"""Tracking ablation: ATE of ``track_dataset`` alone for a list of TrackingConfig variants.

A variant is a set of ``key=value`` TrackingConfig overrides (values parsed as YAML, several
keys separated by commas); the empty variant is the default config. For each: ATE RMSE / max
of the tracked trajectory (SE(3)-aligned, as in slam.eval.metrics) and the poses it counts,
the RMSE of the 1-frame rotation error (RPE, degrees), frames/s of tracking, the per-frame
statuses, the number of keyframes and of segments (restarts after lost tracking).

Default variants: the default config; features=0,relocalise=false (no feature motion guess, and no
relocalisation, which registers by features); method=hybrid;
scale=1.0; voxel_size=0.02; depth_max=3.0. Default dataset: ``$SLAM_APP_DATA/tum_fr1_rpy``
(``../shared/data/tum_fr1_rpy``).

    python benchmarks/tracking_ablation.py
    python benchmarks/tracking_ablation.py --dataset synth:room:300 --variant "" --variant "features=0,relocalise=false"
    python benchmarks/tracking_ablation.py --variant "method=hybrid,scale=1.0" --last 99

Prints one table; nothing is asserted.
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

from _common import data_dir, format_table, machine_line, parse_synthetic, parse_variant, render_synthetic

DEFAULT_VARIANTS = ["", "features=0,relocalise=false", "method=hybrid", "scale=1.0", "voxel_size=0.02", "depth_max=3.0"]


def _seed(seed: int) -> None:
    # The RANSAC in the feature guess draws from OpenCV's generator; Open3D and numpy for the rest.
    # Open3D on one thread, as `slam-app process` runs it (deterministic: true, slam.pipeline.prepare):
    # until session 19 this benchmark left it on every core, so its frames/s were those of the
    # non-repeatable two-thread tracker and its ATEs could differ from process's in the last digits.
    import cv2
    import numpy as np
    import open3d as o3d

    np.random.seed(seed)
    cv2.setRNGSeed(seed)
    o3d.utility.random.seed(seed)
    o3d.utility.set_max_threads(1)


def evaluate_variant(dataset, overrides: dict) -> list[object]:
    from slam.config import TrackingConfig
    from slam.eval.metrics import absolute_trajectory_error, relative_pose_error
    from slam.frontend.tracking import track_dataset
    from slam.types import Trajectory

    config = TrackingConfig(**overrides)
    _seed(0)
    start = time.perf_counter()
    output = track_dataset(dataset, config)
    seconds = time.perf_counter() - start
    tracked = Trajectory(output.timestamps, output.frame_poses)
    ate = absolute_trajectory_error(tracked, dataset.ground_truth).stats
    # fr1_rpy mostly rotates in place: its translation ATE says little about rotation drift
    rpe_deg = relative_pose_error(tracked, dataset.ground_truth, 1, "frames").rotation_deg.rmse
    counts = {}
    for status in output.statuses:
        counts[status] = counts.get(status, 0) + 1
    statuses = " ".join(f"{k}:{v}" for k, v in sorted(counts.items()))
    label = ", ".join(f"{k}={v}" for k, v in overrides.items()) or "default"
    return [label, ate.rmse, ate.max, ate.count, rpe_deg, len(output.statuses) / seconds, statuses, len(output.keyframes),
            output.segments]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", action="append", default=[],
                        help="dataset folder or synth:SCENE[:FRAMES] (repeatable; default tum_fr1_rpy)")
    parser.add_argument("--variant", action="append", default=None, metavar="KEY=VALUE[,KEY=VALUE]",
                        help='TrackingConfig overrides (repeatable; "" is the default config)')
    parser.add_argument("--last", type=int, default=None, help="only frames 0..LAST of each dataset")
    parser.add_argument("--first", type=int, default=0,
                        help="start at this frame (a chaotic walk judged from several first frames)")
    parser.add_argument("--synth-dir", help="render synthetic scenes here (kept and reused)")
    parser.add_argument("--verbose", action="store_true", help="show the tracker's warnings (lost tracking ...)")
    args = parser.parse_args()
    if not args.verbose:  # lost frames and new segments are counted in the table instead
        logging.getLogger("slam.frontend").setLevel(logging.ERROR)

    from slam.config import DatasetConfig
    from slam.io import open_dataset

    variants = [parse_variant(v) for v in (args.variant if args.variant is not None else DEFAULT_VARIANTS)]
    specs = args.dataset or [str(data_dir() / "tum_fr1_rpy")]
    print(machine_line(), flush=True)
    tables = []
    with tempfile.TemporaryDirectory(prefix="tracking_ablation_") as tmp:
        synth_dir = Path(args.synth_dir) if args.synth_dir else Path(tmp)
        for spec in specs:
            path = render_synthetic(spec, synth_dir) if parse_synthetic(spec) else Path(spec)
            dataset = open_dataset(path, DatasetConfig(first=args.first, last=args.last))
            if dataset.ground_truth is None:
                raise SystemExit(f"{path}: has no ground truth; the ablation needs it")
            rows = []
            for overrides in variants:
                rows.append(evaluate_variant(dataset, overrides))
                print(f"# {spec}: {rows[-1][0]} done ({rows[-1][1]:.3f} m, {rows[-1][5]:.1f} frames/s)", flush=True)
            tables.append((f"{spec} ({len(dataset)} frames)", rows))
    for title, rows in tables:
        print(f"\n{title}")
        print(format_table(["variant", "ATE RMSE (m)", "ATE max (m)", "poses", "RPE 1 frame (deg)", "frames/s", "statuses",
                            "keyframes", "segments"], rows))


if __name__ == "__main__":
    main()

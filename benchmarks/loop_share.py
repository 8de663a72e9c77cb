"""`pose_graph.loop_share_radius` on the same verified loops: ATE per mode and radius.

Per dataset (default config plus --set overrides), the pipeline's own stages as `slam-app
compare` runs them: one tracking, one description and one verifier shared by the modes, each
mode's loops detected and verified within its budget (`slam.pipeline.find_loops`); then every
mode's loops are optimised with each radius (:func:`slam.backend.pose_graph.optimise_keyframes`,
the pipeline's own call) and the ATE of the propagated trajectory, the loops kept and the kept
ones more than 10 cm / 5 deg off the ground truth are printed. Because the verification budget
is a time, two runs may verify different loops; the radii are compared on one run's loops.

    python benchmarks/loop_share.py tum_fr1_rpy
    python benchmarks/loop_share.py synth:office --size 320x240 --radii 0,3,6,10
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import commit, dataset_folder, machine_line, optimised_ate  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("datasets", nargs="+")
    parser.add_argument("--radii", default="0,3,6,10")
    parser.add_argument("--size", default="640x480", help="render size of synthetic scenes")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--out", type=Path, default=None, help="work folder (default: a temporary one)")
    args = parser.parse_args()

    from slam.config import load_config
    from slam.io import open_dataset
    from slam.pipeline import (describe, false_edges, find_loops, keyframe_features, new_verifier, odometry_edges,
                               prepare, relative_pose_errors, track)
    from slam.types import Trajectory

    print(machine_line(), f"commit {commit()}", flush=True)
    out = args.out or Path(tempfile.mkdtemp(prefix="loop_share-"))
    width, height = (int(v) for v in args.size.split("x"))
    radii = [int(r) for r in args.radii.split(",")]
    modes = ("retrieval", "bow", "hierarchical")
    print("| dataset | radius | " + " | ".join(f"{m} ATE (m) / kept / false kept" for m in modes) + " |")
    print("|---|---|---|---|---|")
    for spec in args.datasets:
        folder, overrides = dataset_folder(spec, out / "data", width, height, args.overrides)
        config = load_config(None, overrides)
        dataset = open_dataset(folder, config.dataset)
        prepare(config)
        timings: dict = {}
        features = keyframe_features(config)
        try:
            tracking = track(dataset, config, False, timings, features)
            descriptors = describe(tracking.keyframes, config, out / "cache" / spec.replace(":", "_"), False,
                                   timings, features)
            verifier = new_verifier(tracking.keyframes, config, descriptors, features)
            loops = {}
            for mode in modes:
                mode_config = config.model_copy(update={"loops": config.loops.model_copy(update={"mode": mode})})
                loops[mode], _ = find_loops(tracking.keyframes, descriptors, verifier, mode_config, False, dict(timings))
        finally:
            features.close()
        odometry = odometry_edges(tracking, config.pose_graph)
        gt = Trajectory(dataset.timestamps[dataset.has_ground_truth], dataset.frame_poses[dataset.has_ground_truth])
        false = {mode: false_edges(relative_pose_errors({(e.i, e.j): e.T_ij for e in loops[mode]},
                                                        tracking.keyframes, dataset), config) for mode in modes}

        for radius in radii:
            pose_graph = config.pose_graph.model_copy(update={"loop_share_radius": radius})
            cells = []
            for mode in modes:
                ate, result = optimised_ate(tracking, odometry, loops[mode], pose_graph, gt)
                kept = set(result.kept_loops)
                cells.append(f"{ate:.4f} / {len(kept)} / {len(kept & false[mode])}")
            print(f"| {spec} | {radius} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()

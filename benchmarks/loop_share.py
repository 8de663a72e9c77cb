"""`pose_graph.loop_share_radius` on the same verified loops: ATE per mode and radius.

Runs `slam.compare.compare_modes` once per dataset (default config plus --set overrides; the
loops each mode verified within its budget are captured as they reach the optimiser), then
re-optimises every mode's loops with each radius (:func:`slam.backend.pose_graph.optimise_keyframes`,
the pipeline's own call) and prints the ATE of the propagated trajectory, the loops kept and the
kept ones more than 10 cm / 5 deg off the ground truth. Because the verification budget is a
time, two runs may verify different loops; the radii are compared on one run's loops.

    python benchmarks/loop_share.py tum_fr1_rpy
    python benchmarks/loop_share.py synth:office --size 320x240 --radii 0,3,6,10
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import commit, data_dir, machine_line, parse_synthetic, render_synthetic  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("datasets", nargs="+")
    parser.add_argument("--radii", default="0,3,6,10")
    parser.add_argument("--size", default="640x480", help="render size of synthetic scenes")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--out", type=Path, default=None, help="work folder (default: a temporary one)")
    args = parser.parse_args()

    import slam.pipeline as pipeline
    from slam.backend.pose_graph import optimise_keyframes, propagate_to_frames
    from slam.compare import compare_modes
    from slam.config import load_config
    from slam.eval.metrics import absolute_trajectory_error
    from slam.frontend.tracking import rotation_angle_deg
    from slam.io import open_dataset
    from slam.synth import SMALL_RENDER_OVERRIDES
    from slam.types import Trajectory

    print(machine_line(), f"commit {commit()}", flush=True)
    out = args.out or Path(tempfile.mkdtemp(prefix="loop_share-"))
    width, height = (int(v) for v in args.size.split("x"))
    radii = [int(r) for r in args.radii.split(",")]
    print("| dataset | radius | " + " | ".join(f"{m} ATE (m) / kept / false kept" for m in
                                               ("retrieval", "bow", "hierarchical")) + " |")
    print("|---|---|---|---|---|")
    for spec in args.datasets:
        overrides = list(args.overrides)
        if parse_synthetic(spec):
            folder = render_synthetic(spec, out / "data", width, height)
            if width <= 320:
                overrides = [*SMALL_RENDER_OVERRIDES, *overrides]
        else:
            folder = Path(spec) if Path(spec).is_dir() else data_dir() / spec
        config = load_config(None, overrides)
        dataset = open_dataset(folder, config.dataset)
        captured = {}
        optimise = pipeline._optimise

        def capture(tracking, odometry, loops, mode_config, timings):
            captured[mode_config.loops.mode] = (tracking, odometry, list(loops))
            return optimise(tracking, odometry, loops, mode_config, timings)

        pipeline._optimise = capture
        try:
            compare_modes(dataset, config, ["retrieval", "bow", "hierarchical"], out / spec.replace(":", "_"),
                          progress=False, mesh=False)
        finally:
            pipeline._optimise = optimise
        gt = Trajectory(dataset.timestamps[dataset.has_ground_truth], dataset.frame_poses[dataset.has_ground_truth])

        def is_false(edge, tracking) -> bool:
            i, j = (tracking.keyframes[k].frame_index for k in (edge.i, edge.j))
            error = np.linalg.inv(np.linalg.inv(dataset.frame_poses[i]) @ dataset.frame_poses[j]) @ edge.T_ij
            return bool(np.linalg.norm(error[:3, 3]) > 0.10 or rotation_angle_deg(error[:3, :3]) > 5.0)

        for radius in radii:
            cells = []
            for mode in ("retrieval", "bow", "hierarchical"):
                tracking, odometry, loops = captured[mode]
                keyframe_poses = np.array([kf.pose for kf in tracking.keyframes])
                pose_graph = config.pose_graph.model_copy(update={"loop_share_radius": radius})
                result = optimise_keyframes(keyframe_poses, odometry, loops, pose_graph)
                frames = propagate_to_frames(tracking.frame_poses, tracking.frame_keyframe, keyframe_poses,
                                             result.poses)
                ate = absolute_trajectory_error(Trajectory(tracking.timestamps, frames), gt).stats.rmse
                kept = set(result.kept_loops)
                false_kept = sum((e.i, e.j) in kept and is_false(e, tracking) for e in loops)
                cells.append(f"{ate:.4f} / {len(kept)} / {false_kept}")
            print(f"| {spec} | {radius} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()

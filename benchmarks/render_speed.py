"""Speed of the synthetic renderer (slam.synth): scene build time and frames/s per size.

For every scene and image size: the time to build the scene (layout, meshes, texture atlas,
light maps), frames/s of rendering alone (ray casting + shading + sensor noise, nothing
written), and frames/s of ``render_dataset`` (the same, plus PNG encoding and writing a TUM
folder into a temporary directory, which is what ``slam-app synth`` does).

    python benchmarks/render_speed.py                       # all scenes, 640x480 and 320x240, 60 frames
    python benchmarks/render_speed.py --frames 30 --scenes room --sizes 320x240

Prints one table; nothing is asserted.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from _common import format_table, machine_line


def _size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 640x480, got {text!r}") from None
    return width, height


def main() -> None:
    from slam.synth import SCENES, Renderer, build_scene, camera_intrinsics, frame_rng, render_dataset

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", nargs="+", default=sorted(SCENES), choices=sorted(SCENES))
    parser.add_argument("--sizes", nargs="+", type=_size, default=[(640, 480), (320, 240)])
    parser.add_argument("--frames", type=int, default=60, help="frames rendered per scene and size")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    print(machine_line(), flush=True)
    rows = []
    with tempfile.TemporaryDirectory(prefix="render_speed_") as tmp:
        for scene_name in args.scenes:
            start = time.perf_counter()
            scene = build_scene(scene_name, args.seed)
            build_s = time.perf_counter() - start
            poses = scene.trajectory(args.frames).poses
            for width, height in args.sizes:
                renderer = Renderer(scene, camera_intrinsics(width, height))
                start = time.perf_counter()
                for i in range(len(poses)):  # in order, as render_sequence does, but one thread
                    renderer.render(poses[i], frame_rng(args.seed, i))
                render_fps = len(poses) / (time.perf_counter() - start)
                start = time.perf_counter()
                seq_count = sum(1 for _ in renderer.render_sequence(poses, args.seed))
                pipelined_fps = seq_count / (time.perf_counter() - start)
                result = render_dataset(Path(tmp) / f"{scene_name}_{width}x{height}", scene_name, seed=args.seed,
                                        width=width, height=height, n_frames=args.frames, progress=False)
                rows.append([scene_name, f"{width}x{height}", result.n_frames, build_s, render_fps,
                             pipelined_fps, result.frames_per_second])
                print(f"# {scene_name} {width}x{height} done", flush=True)
    print()
    print(format_table(
        ["scene", "size", "frames", "build (s)", "render frames/s", "render_sequence frames/s",
         "render + write frames/s"],
        rows,
    ))


if __name__ == "__main__":
    main()

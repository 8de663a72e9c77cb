"""Speed and accuracy of the whole SLAM run (``slam.pipeline.run``) on several datasets.

Each dataset runs in its own Python process, so that the peak resident memory is that of one
run. Printed per dataset: frames, ATE RMSE / max of the final trajectory, ATE RMSE of the
tracking-only trajectory (before the pose graph), frames/s of each stage (frames / stage
seconds) and end to end, and peak RSS.

Datasets are folders, or ``synth:SCENE[:FRAMES]`` for a synthetic scene rendered (640x480)
into a temporary folder (or into ``--synth-dir``, where a render is reused by later runs).
The default: ``$SLAM_APP_DATA/tum_fr1_rpy`` (``../shared/data/tum_fr1_rpy``), synth:room:300
and synth:office:300.

    python benchmarks/slam_speed_accuracy.py
    python benchmarks/slam_speed_accuracy.py ../shared/data/tum_fr1_rpy --set tracking.method=hybrid
    python benchmarks/slam_speed_accuracy.py synth:apartment:500 --synth-dir /tmp/synth --keep-runs /tmp/runs

Prints one table; nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import data_dir, format_table, machine_line, parse_synthetic, render_synthetic


def _child(dataset_path: str, out_dir: str, result_json: str, config_path: str | None, overrides: list[str]) -> None:
    """Run one dataset in this (fresh) process and write its metrics to ``result_json``."""
    from slam.config import load_config
    from slam.io import open_dataset
    from slam.pipeline import run

    config = load_config(Path(config_path) if config_path else None, overrides)
    dataset = open_dataset(dataset_path, config.dataset)
    start = time.perf_counter()
    result = run(dataset, config, Path(out_dir), progress=False)
    wall = time.perf_counter() - start
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kilobytes
    Path(result_json).write_text(json.dumps({"metrics": result.metrics, "wall_s": wall, "peak_rss_mb": peak_mb,
                                             "frames": len(dataset)}))


def _run_one(spec: str, path: Path, runs_dir: Path, args: argparse.Namespace) -> dict:
    name = spec if parse_synthetic(spec) else path.name
    out_dir = runs_dir / name.replace(":", "_")
    result_json = runs_dir / f"{out_dir.name}.result.json"
    command = [sys.executable, str(Path(__file__).resolve()), "--child", str(path), "--out-dir", str(out_dir),
               "--result-json", str(result_json)]
    if args.config:
        command += ["--config", args.config]
    for item in args.set:
        command += ["--set", item]
    print(f"# running {name} ...", flush=True)
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0 or not result_json.is_file():
        tail = "\n".join((done.stderr or done.stdout).strip().splitlines()[-8:])
        print(f"# {name} FAILED (exit {done.returncode}):\n{tail}", flush=True)
        return {"name": name, "error": tail.splitlines()[-1] if tail else f"exit {done.returncode}"}
    return {"name": name, **json.loads(result_json.read_text())}


def _rows(results: list[dict]) -> tuple[list[str], list[list[object]]]:
    stages: list[str] = []
    for r in results:
        for stage in r.get("metrics", {}).get("time_s", {}):
            if stage != "total" and stage not in stages:
                stages.append(stage)
    header = ["dataset", "frames", "ATE RMSE (m)", "ATE max (m)", "tracking-only ATE RMSE (m)",
              *[f"{s} frames/s" for s in stages], "end-to-end frames/s", "wall (s)", "peak RSS (MB)"]
    rows = []
    for r in results:
        if "error" in r:
            rows.append([r["name"], "FAILED: " + r["error"], *[None] * (len(header) - 2)])
            continue
        m = r["metrics"]
        frames = m.get("dataset", {}).get("frames", r["frames"])
        times = m.get("time_s", {})
        ate, tracked = m.get("ate", {}), m.get("ate_tracking_only", {})
        per_stage = [frames / times[s] if times.get(s) else None for s in stages]
        rows.append([r["name"], frames, ate.get("rmse"), ate.get("max"), tracked.get("rmse"), *per_stage,
                     m.get("frames_per_second", {}).get("end_to_end"), r["wall_s"],
                     m.get("peak_rss_mb", r["peak_rss_mb"])])
    return header, rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("datasets", nargs="*", help="dataset folders or synth:SCENE[:FRAMES]")
    parser.add_argument("--config", help="a YAML config (default: the built-in defaults)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="config override, e.g. dataset.last=99 (repeatable)")
    parser.add_argument("--synth-dir", help="render synthetic scenes here (kept and reused) instead of a temp folder")
    parser.add_argument("--keep-runs", help="write the run folders here (default: a temp folder, deleted)")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--out-dir", help=argparse.SUPPRESS)
    parser.add_argument("--result-json", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        _child(args.child, args.out_dir, args.result_json, args.config, args.set)
        return

    specs = args.datasets or [str(data_dir() / "tum_fr1_rpy"), "synth:room:300", "synth:office:300"]
    print(machine_line(), flush=True)
    if args.set:
        print(f"# overrides: {' '.join(args.set)}")
    with tempfile.TemporaryDirectory(prefix="slam_bench_") as tmp:
        synth_dir = Path(args.synth_dir) if args.synth_dir else Path(tmp) / "synth"
        runs_dir = Path(args.keep_runs) if args.keep_runs else Path(tmp) / "runs"
        runs_dir.mkdir(parents=True, exist_ok=True)
        results = []
        for spec in specs:
            path = render_synthetic(spec, synth_dir) if parse_synthetic(spec) else Path(spec)
            results.append(_run_one(spec, path, runs_dir, args))
    print()
    print(format_table(*_rows(results)))


if __name__ == "__main__":
    main()

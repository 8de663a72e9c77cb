"""`slam-app compare`: every loop-closure mode inside the full SLAM, on the same data.

The dataset is tracked once and its keyframes described once; each mode then detects,
verifies, optimises and fuses from exactly that input, so the modes differ only in their
loop candidates. Verification is shared: a pair proposed by two modes is verified once and
gets the same edge in both, and each mode is charged the verification time its own pairs
cost (:meth:`slam.frontend.verify.Verifier.cost`), as if it had run alone.

Output folder:
- ``<mode>/``: a full run folder per mode (trajectory.tum, keyframes.tum, loops.csv,
  pose_graph.json/.g2o, mesh.ply, metrics.json, config.yaml);
- ``tracking.tum``: the tracked trajectory before any loop closure;
- ``comparison.json``: mode -> ``ate_rmse``, ``ate_mean``, ``ate_max``, ``candidates``, ``tried``,
  ``verified``, ``verified_true``, ``verified_false``, ``accepted``, ``accepted_false``,
  ``pruned``, loop precision / recall, ``time_s`` (the mode's own loop-closure time:
  description + detection + verification + optimisation) and ``stage_s`` (every stage).
  Scripts read these names; keep them. It is rewritten after each mode, so an interrupted
  comparison keeps the modes it finished;
- ``comparison.md``, ``trajectories.png`` (aligned trajectories with the accepted loop edges,
  true green / false red), ``pr_curves.png``, ``view_angles.png``, ``report.html`` (one
  self-contained page with the table and every picture, readable offline), ``run.log``.

A verified edge is *true* when its relative pose is within ``loop_eval.edge_max_error_m`` and
``edge_max_error_deg`` of the ground truth; candidates are scored against the ground-truth loop
pairs of :mod:`slam.eval.loops` (overlap-based) on the tracked keyframes.
"""

from __future__ import annotations

import base64
import html
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from slam import __version__
from slam.config import SlamConfig, dump_config
from slam.errors import SlamError
from slam.eval.loops import LoopMetrics, bin_masks, evaluate_candidates, ground_truth_loops
from slam.frontend.loops import LOOP_MODES
from slam.io.atomic import atomic_write_text
from slam.io.base import RGBDDataset
from slam.io.trajectory import write_tum
from slam.pipeline import (
    RunResult,
    attach_run_log,
    close_loops_and_map,
    describe,
    keyframe_features,
    new_verifier,
    prepare,
    track,
)
from slam.types import Trajectory

log = logging.getLogger(__name__)

DEFAULT_MODES = ("none", "retrieval", "bow", "hierarchical")


@dataclass
class Comparison:
    """What :func:`compare_modes` produced."""

    out_dir: Path
    rows: dict[str, dict]
    table: str
    files: dict[str, Path] = field(default_factory=dict)
    runs: dict[str, RunResult] = field(default_factory=dict)


def parse_modes(text: str) -> list[str]:
    """``"none,bow"`` -> ["none", "bow"]; SlamError for an unknown or repeated mode or none."""
    modes = [m.strip() for m in text.split(",") if m.strip()]
    unknown = [m for m in modes if m not in LOOP_MODES]
    if unknown:
        raise SlamError(f"unknown loop mode(s) {', '.join(unknown)}; known: {', '.join(LOOP_MODES)}")
    if not modes:
        raise SlamError("no loop mode given; e.g. --modes none,retrieval,bow,hierarchical")
    if len(set(modes)) != len(modes):
        raise SlamError(f"a mode is named twice in {text!r}")
    return modes


def compare_modes(dataset: RGBDDataset, config: SlamConfig, modes: list[str], out_dir: Path,
                  progress: bool = True, mesh: bool = True) -> Comparison:
    """Run the SLAM once per loop mode on shared tracking and descriptors; write the comparison."""
    modes = parse_modes(",".join(modes))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    handler = attach_run_log(out_dir / "run.log")
    features = None
    try:
        prepare(config)
        log.info("slam-app %s compare: %s (%d frames) modes %s -> %s", __version__, dataset.root, len(dataset),
                 ",".join(modes), out_dir)
        files = {"config": atomic_write_text(out_dir / "config.yaml", dump_config(config))}
        shared: dict[str, float] = {}
        if any(m != "none" for m in modes):
            features = keyframe_features(config)
        tracking = track(dataset, config, progress, shared, features)
        write_tum(Trajectory(tracking.timestamps, tracking.frame_poses), out_dir / "tracking.tum")
        files["tracking"] = out_dir / "tracking.tum"
        descriptors = None
        if features is not None:
            descriptors = describe(tracking.keyframes, config, out_dir / "cache", progress, shared, features,
                                   modes=modes)
        verifier = new_verifier(tracking.keyframes, config, descriptors, features, tracking)
        gt = _loop_ground_truth(dataset, tracking, config)

        rows: dict[str, dict] = {}
        runs: dict[str, RunResult] = {}
        metrics: dict[str, LoopMetrics] = {}
        for k, mode in enumerate(modes):
            mode_config = config.model_copy(update={"loops": config.loops.model_copy(update={"mode": mode})})
            mode_dir = out_dir / mode
            mode_dir.mkdir(parents=True, exist_ok=True)
            atomic_write_text(mode_dir / "config.yaml", dump_config(mode_config))
            log.info("mode %s", mode)
            timings = dict(shared) if mode != "none" else {"tracking": shared["tracking"]}
            result = close_loops_and_map(dataset, tracking, descriptors if mode != "none" else None, verifier,
                                         mode_config, mode_dir, progress, timings, mesh=mesh,
                                         last_mode=k == len(modes) - 1)
            runs[mode] = result
            if gt is not None and mode != "none":
                metrics[mode] = evaluate_candidates(result.candidates, gt, config.loop_eval)
            rows[mode] = _row(result, metrics.get(mode), gt, tracking)
            files["comparison"] = atomic_write_text(out_dir / "comparison.json", json.dumps(rows, indent=2))

        if gt is not None:
            for mode, counts in kept_only_by(runs, gt).items():
                for label, n in counts.items():
                    rows[mode]["edges_by_view_angle"][label]["kept_only_here"] = n
            files["comparison"] = atomic_write_text(out_dir / "comparison.json", json.dumps(rows, indent=2))
        table = format_comparison(rows)
        files.update(_plots(out_dir, dataset, tracking, runs, metrics, gt))
        files["table"] = atomic_write_text(out_dir / "comparison.md", _markdown(dataset, tracking, rows, table, gt,
                                                                               _limits(config)))
        files["report"] = write_report(out_dir, dataset, tracking, rows, files, gt, _limits(config))
        return Comparison(out_dir, rows, table, files, runs)
    finally:
        if features is not None:
            features.close()
        logging.getLogger("slam").removeHandler(handler)
        handler.close()


def _loop_ground_truth(dataset: RGBDDataset, tracking, config: SlamConfig):
    """Ground-truth loop pairs over the tracked keyframes (None without ground truth)."""
    if dataset.ground_truth is None or dataset.has_ground_truth.sum() < 2 or len(tracking.keyframes) < 2:
        return None
    poses = np.full((len(tracking.keyframes), 4, 4), np.nan)
    for k, kf in enumerate(tracking.keyframes):
        if dataset.has_ground_truth[kf.frame_index]:
            poses[k] = dataset.frame_poses[kf.frame_index]
    return ground_truth_loops(tracking.keyframes, poses, config.loop_eval)


def _row(result: RunResult, metrics: Optional[LoopMetrics], gt, tracking) -> dict:
    m = result.metrics
    loops = m["loops"]
    stages = {k: v for k, v in m["time_s"].items() if k != "total"}
    own = sum(stages.get(k, 0.0) for k in ("description", "detection", "verification", "optimisation"))
    ate = m.get("ate", {})
    verified_true = loops.get("verified_true")
    gt_found = None
    by_angle = None
    if gt is not None:
        found = {(min(e.i, e.j), max(e.i, e.j)) for e in result.loop_edges
                 if (e.i, e.j) in result.kept_loops and _edge_is_true(result, e)}
        gt_found = len(found & gt.pairs)
        by_angle = edges_by_view_angle(result, gt)
    return {
        "ate_rmse": ate.get("rmse"),
        "ate_mean": ate.get("mean"),
        "ate_max": ate.get("max"),
        "ate_tracking_only": m.get("ate_tracking_only", {}).get("rmse"),
        "candidates": loops.get("candidates", 0),
        "tried": loops.get("tried", 0),
        "verified": loops.get("verified", 0),
        "verified_true": verified_true,
        "verified_false": loops.get("verified_false"),
        "accepted": loops.get("accepted", 0),
        "accepted_false": loops.get("accepted_false"),
        "pruned": loops.get("pruned", 0),
        "inconsistent": loops.get("inconsistent", 0),
        "injected": loops.get("injected", 0),
        "rejections": loops.get("rejections", {}),
        "loop_precision": (verified_true / loops["judged"]) if loops.get("judged") else None,
        "loop_recall": (gt_found / len(gt.pairs)) if gt is not None and len(gt.pairs) else None,
        "gt_loop_pairs": len(gt.pairs) if gt is not None else None,
        "candidate_precision": metrics.precision if metrics else None,
        "candidate_recall": metrics.recall if metrics else None,
        "candidate_average_precision": metrics.average_precision if metrics else None,
        "edges_by_view_angle": by_angle,
        "time_s": round(own, 3),
        "stage_s": stages,
        "keyframes": len(tracking.keyframes),
        "run_dir": result.out_dir.name,
    }


def edges_by_view_angle(result: RunResult, gt) -> dict[str, dict[str, int]]:
    """Per view-angle bin of ``gt.config.angle_bins`` (the ground-truth angle between the two
    keyframes' viewing directions): verified edges that are true, false, and true ones kept by
    the optimiser. Edges between keyframes without ground truth are left out."""
    edges = [e for e in result.loop_edges
             if gt.knows(e.i) and gt.knows(e.j) and (e.i, e.j) in result.edge_errors]
    angles = np.array([gt.angle(e.i, e.j) for e in edges], dtype=np.float64)
    true = np.array([_edge_is_true(result, e) for e in edges], dtype=bool)
    kept = np.array([(e.i, e.j) in result.kept_loops for e in edges], dtype=bool)
    return {label: {"true": int((mask & true).sum()), "false": int((mask & ~true).sum()),
                    "kept_true": int((mask & true & kept).sum())}
            for label, mask in bin_masks(angles, gt.config.angle_bins).items()}


def kept_only_by(runs: dict[str, RunResult], gt, radius: int = 2) -> dict[str, dict[str, int]]:
    """Per mode and view-angle bin: its true kept loop edges that no other mode closed, i.e. with
    no true kept edge of another mode whose two keyframes are both within ``radius`` keyframes of
    this one's (the same place, give or take a keyframe). What a mode alone brings."""
    kept = {mode: [e for e in result.loop_edges if (e.i, e.j) in result.kept_loops and _edge_is_true(result, e)]
            for mode, result in runs.items()}  # judged true: both keyframes have ground truth

    def near(a, b) -> bool:
        (a0, a1), (b0, b1) = sorted((a.i, a.j)), sorted((b.i, b.j))
        return abs(a0 - b0) <= radius and abs(a1 - b1) <= radius

    counts = {}
    for mode, edges in kept.items():
        others = [e for other, es in kept.items() if other != mode for e in es]
        alone = [e for e in edges if not any(near(e, o) for o in others)]
        angles = np.array([gt.angle(e.i, e.j) for e in alone], dtype=np.float64)
        counts[mode] = {label: int(mask.sum()) for label, mask in bin_masks(angles, gt.config.angle_bins).items()}
    return counts


def _edge_is_true(result: RunResult, edge) -> bool:
    pair = (edge.i, edge.j)
    return pair in result.edge_errors and pair not in result.false_loops


def format_cell(value, digits: int = 4) -> str:
    """A table cell: "–" for None, floats to ``digits`` decimals, anything else as text."""
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


COLUMNS = (  # (header, comparison.json key, decimals)
    ("ATE RMSE (m)", "ate_rmse", 4), ("ATE mean (m)", "ate_mean", 4), ("ATE max (m)", "ate_max", 4),
    ("candidates", "candidates", 0), ("tried", "tried", 0), ("verified", "verified", 0), ("true", "verified_true", 0),
    ("false", "verified_false", 0), ("inconsistent", "inconsistent", 0), ("kept", "accepted", 0),
    ("false kept", "accepted_false", 0),
    ("loop P", "loop_precision", 2), ("loop R", "loop_recall", 2), ("cand. AP", "candidate_average_precision", 2),
    ("time (s)", "time_s", 2),
)


def table_cells(rows: dict[str, dict]) -> tuple[list[str], list[list[str]]]:
    """Header and text cells of the comparison table, one row per mode (shared by the Markdown
    table and report.html)."""
    header = ["mode"] + [name for name, _, _ in COLUMNS]
    body = [[mode] + [format_cell(row.get(key), digits) for _, key, digits in COLUMNS] for mode, row in rows.items()]
    return header, body


def markdown_table(header: list[str], body: list[list[str]]) -> str:
    """A Markdown table of text cells (the comparison's and the batch's)."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cells) + " |" for cells in body]
    return "\n".join(lines) + "\n"


def format_comparison(rows: dict[str, dict]) -> str:
    """The comparison as a Markdown table, one row per mode."""
    return markdown_table(*table_cells(rows))


def _limits(config: SlamConfig) -> str:
    return f"{config.loop_eval.edge_max_error_m:.2f} m and {config.loop_eval.edge_max_error_deg:g}"


def _markdown(dataset: RGBDDataset, tracking, rows: dict, table: str, gt, limits: str) -> str:
    shared = next(iter(rows.values()))["stage_s"] if rows else {}
    parts = [
        f"# Loop-closure modes on {Path(dataset.root).name}",
        "",
        f"{len(tracking.statuses)} frames, {len(tracking.keyframes)} keyframes, tracked once in "
        f"{shared.get('tracking', 0.0):.1f} s; "
        + (f"{len(gt.pairs)} ground-truth loop pairs among the keyframes." if gt is not None
           else "no ground truth: ATE and loop truth not available."),
        "",
        table,
        "ATE after SE(3) alignment over every frame. *tried*: candidates verified within "
        "`verify.budget_s` per mode, in `verify.order`; *verified*: those that passed; *true* / *false*: "
        "verified edges within / beyond "
        f"{limits}° of the ground-truth relative pose; *inconsistent*: verified edges refused before "
        "optimisation (they disagree with the odometry or with the other loops); *kept*: edges "
        "the robust optimiser kept; *loop P*: true / verified; *loop R*: ground-truth loop pairs "
        "closed by a kept true edge / all; *cand. AP*: average precision of the raw candidates; "
        "*time*: the mode's own description + detection + verification + optimisation.",
        "",
    ]
    return "\n".join(parts)


# -- pictures and the report ------------------------------------------------------------------------
def _plots(out_dir: Path, dataset: RGBDDataset, tracking, runs: dict[str, RunResult],
           metrics: dict[str, LoopMetrics], gt) -> dict[str, Path]:
    from slam.eval.loops import plot_pr_curves, plot_view_angle_histogram

    files = {"trajectories": plot_trajectories(out_dir / "trajectories.png", dataset, tracking, runs)}
    if gt is not None and metrics:
        files["pr"] = plot_pr_curves(metrics, out_dir / "pr_curves.png")
        files["angles"] = plot_view_angle_histogram(metrics, gt, out_dir / "view_angles.png")
    hierarchical = runs.get("hierarchical")
    topology = hierarchical.out_dir / "topology.json" if hierarchical else None
    if topology is not None and topology.is_file():
        from slam.frontend.loops.hierarchical import plot_topology

        topo = json.loads(topology.read_text())
        positions = hierarchical.keyframe_trajectory.poses[np.asarray(topo.get("keyframe_ids", []), int), :3, 3]
        files["topology"] = plot_topology(positions, topo, out_dir / "topology.png")
    meshes = {mode: run.files["mesh"] for mode, run in runs.items() if run.files.get("mesh")}
    if meshes:
        files["meshes"] = plot_mesh_top_views(out_dir / "meshes.png", meshes)
    return files


def plot_mesh_top_views(path: Path, meshes: dict[str, Path], pixels: int = 400) -> Path:
    """A top view of each mode's fused mesh (its vertices in their colours, seen along the axis
    of least spread: in each pixel the vertex nearest the viewer), side by side on one PNG:
    where a loop closure doubled or bent a wall, it shows. Each view is an image of ``pixels``
    along its longer side, projected here (a scatter of the vertices drew the demo's four
    meshes in 3.9 s)."""
    import open3d as o3d
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from slam.io.atomic import atomic_path

    fig = Figure(figsize=(4.2 * len(meshes), 4.4), dpi=110)
    FigureCanvasAgg(fig)
    for n, (mode, mesh_path) in enumerate(meshes.items(), 1):
        ax = fig.add_subplot(1, len(meshes), n)
        mesh = o3d.io.read_triangle_mesh(str(mesh_path))
        v = np.asarray(mesh.vertices)
        ax.set_title(f"{mode}: {len(mesh.triangles)} triangles", fontsize=9)
        if len(v) == 0:
            ax.text(0.5, 0.5, "empty mesh", ha="center", transform=ax.transAxes)
            continue
        colours = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else np.full((len(v), 3), 0.5)
        image, extent, (a, b) = top_view(v, colours, pixels)
        ax.imshow(image, origin="lower", extent=extent, interpolation="nearest")
        ax.set_aspect("equal")
        ax.set_xlabel(f"{'xyz'[a]} (m)", fontsize=8)
        ax.set_ylabel(f"{'xyz'[b]} (m)", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return Path(path)


def top_view(points: np.ndarray, colours: np.ndarray, pixels: int) -> tuple[np.ndarray, list[float], tuple[int, int]]:
    """Points (N, 3) and colours (N, 3) in [0, 1] seen along their axis of least spread, from
    its high end: an RGB image (rows along the second remaining axis, white where no point
    falls) whose every pixel has the colour of its highest point; its extent [a0, a1, b0, b1]
    in metres and the two axes (a, b) it spans."""
    up = int(np.argmin(points.std(axis=0)))
    a, b = [k for k in range(3) if k != up]
    low, high = points[:, [a, b]].min(axis=0), points[:, [a, b]].max(axis=0)
    size = max(float((high - low).max()), 1e-6) / pixels
    shape = np.maximum(np.ceil((high - low) / size).astype(int), 1)  # (width, height)
    cell = np.minimum(((points[:, [a, b]] - low) / size).astype(int), shape - 1)
    index = cell[:, 1] * shape[0] + cell[:, 0]
    order = np.lexsort((points[:, up], index))  # by pixel, then height: each pixel's last is its top
    top = order[np.r_[index[order][1:] != index[order][:-1], True]]
    image = np.ones((shape[1] * shape[0], 3))
    image[index[top]] = np.clip(colours[top], 0.0, 1.0)
    extent = [float(low[0]), float(low[0] + shape[0] * size), float(low[1]), float(low[1] + shape[1] * size)]
    return image.reshape(shape[1], shape[0], 3), extent, (a, b)


def plot_trajectories(path: Path, dataset: RGBDDataset, tracking, runs: dict[str, RunResult]) -> Path:
    """Top view per mode: ground truth (dashed), the estimate aligned to it, and the kept loop
    edges between keyframes — green when within the error limits, red when not, blue unjudged."""
    from matplotlib.collections import LineCollection

    from slam.eval.loops import _new_figure, _save
    from slam.eval.metrics import umeyama_alignment

    has_gt = dataset.ground_truth is not None and dataset.has_ground_truth.sum() >= 3
    n = max(1, len(runs))
    fig = _new_figure(4.6 * n, 4.6)
    for k, (mode, result) in enumerate(runs.items()):
        ax = fig.add_subplot(1, n, k + 1)
        poses = result.trajectory.poses
        alignment = np.eye(4)
        if has_gt:
            mask = dataset.has_ground_truth[: len(poses)]
            ref = dataset.frame_poses[: len(poses)][mask][:, :3, 3]
            alignment = umeyama_alignment(poses[mask][:, :3, 3], ref)
            ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1.0, label="ground truth")
        xyz = poses[:, :3, 3] @ alignment[:3, :3].T + alignment[:3, 3]
        ax.plot(xyz[:, 0], xyz[:, 1], color="tab:blue", lw=1.0, label="estimate")
        kf_xyz = result.keyframe_trajectory.poses[:, :3, 3] @ alignment[:3, :3].T + alignment[:3, 3]
        kept = set(result.kept_loops)
        groups: dict[str, list] = {"true": [], "false": [], "unjudged": []}
        for edge in result.loop_edges:
            if (edge.i, edge.j) not in kept:
                continue
            error = result.edge_errors.get((edge.i, edge.j))
            key = "unjudged" if error is None else "true" if _edge_is_true(result, edge) else "false"
            groups[key].append((kf_xyz[edge.i, :2], kf_xyz[edge.j, :2]))
        for key, colour in (("true", "tab:green"), ("false", "tab:red"), ("unjudged", "tab:purple")):
            if groups[key]:
                ax.add_collection(LineCollection(groups[key], colors=colour, linewidths=1.0,
                                                 label=f"{key} loops: {len(groups[key])}"))
        ate = result.metrics.get("ate", {}).get("rmse")
        ax.set_title(f"{mode}" + (f": ATE {ate:.3f} m" if ate is not None else ""))
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.legend(loc="best", fontsize="x-small")
    return _save(fig, path)


def write_report(out_dir: Path, dataset: RGBDDataset, tracking, rows: dict, files: dict[str, Path], gt,
                 limits: str) -> Path:
    """report.html: the table and every picture (embedded, so the page is one offline file)."""
    header, body = table_cells(rows)
    body_rows = ["<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells) + "</tr>" for cells in body]
    pictures = []
    for key, title in (("trajectories", "Trajectories and kept loop edges"),
                       ("topology", "Hierarchical topology: clusters (colours), sequence links (red) over the trajectory"),
                       ("meshes", "Fused meshes, top view"),
                       ("pr", "Loop candidates: precision-recall"),
                       ("angles", "True loop candidates by view angle")):
        path = files.get(key)
        if path and Path(path).is_file():
            data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
            pictures.append(f"<h2>{html.escape(title)}</h2>\n<img alt=\"{html.escape(title)}\" "
                            f"src=\"data:image/png;base64,{data}\">")
    for mode in rows:
        topology = out_dir / mode / "topology.json"
        if topology.is_file():
            pictures.append(f"<p>Topology graph of the {html.escape(mode)} mode: "
                            f"<code>{html.escape(str(topology.relative_to(out_dir)))}</code></p>")
    angle_table = ""
    bins = next((list(r["edges_by_view_angle"]) for r in rows.values() if r.get("edges_by_view_angle")), None)
    if bins:
        def cell(counts):
            alone = counts.get("kept_only_here")
            return (f"{counts['true']} / {counts['false']} / {counts['kept_true']}"
                    + ("" if alone is None else f" ({alone} by this mode only)"))
        angle_rows = "".join(
            f"<tr><td>{html.escape(mode)}</td>"
            + "".join(f"<td>{cell(r['edges_by_view_angle'][b])}</td>" for b in bins) + "</tr>"
            for mode, r in rows.items() if r.get("edges_by_view_angle"))
        angle_table = ("<h2>Verified loop edges by view angle</h2>\n<p>Per bin of the ground-truth angle between "
                       "the two keyframes' viewing directions: true / false verified edges / true ones kept by the "
                       "optimiser, and in brackets how many of those no other mode closed (no kept true edge of "
                       "another mode within 2 keyframes at both ends). 90-180&deg; are places revisited from "
                       "another, even the opposite, direction.</p>\n"
                       "<table id=\"angles\"><tr><th>mode</th>"
                       + "".join(f"<th>{html.escape(b)}&deg;</th>" for b in bins) + f"</tr>{angle_rows}</table>")
    stage_rows = "".join(
        f"<tr><td>{html.escape(mode)}</td>"
        + "".join(f"<td>{row['stage_s'].get(s, 0.0):.2f}</td>" for s in _STAGES) + "</tr>"
        for mode, row in rows.items()
    )
    summary = (f"{len(tracking.statuses)} frames, {len(tracking.keyframes)} keyframes"
               + (f", {len(gt.pairs)} ground-truth loop pairs" if gt is not None else ", no ground truth"))
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>slam-app comparison: {html.escape(Path(dataset.root).name)}</title>
<style>
body {{ font-family: sans-serif; margin: 2em; max-width: 1400px; }}
table {{ border-collapse: collapse; margin: 1em 0; }}
td, th {{ border: 1px solid #bbb; padding: 4px 8px; text-align: right; }}
td:first-child, th:first-child {{ text-align: left; }}
img {{ max-width: 100%; border: 1px solid #ddd; }}
</style></head><body>
<h1>Loop-closure modes on {html.escape(Path(dataset.root).name)}</h1>
<p>{html.escape(str(dataset.root))}: {html.escape(summary)}. Generated by slam-app {__version__}
on {time.strftime('%Y-%m-%d %H:%M')}.</p>
<table id="comparison"><tr>{''.join(f'<th>{html.escape(h)}</th>' for h in header)}</tr>
{''.join(body_rows)}
</table>
<p>ATE after SE(3) alignment. <i>true</i> / <i>false</i>: verified edges within / beyond
{html.escape(limits)}&deg; of the ground-truth relative pose; <i>kept</i>: edges the
robust optimiser kept; <i>inconsistent</i>: verified edges refused before optimisation (they disagree with
the odometry or with the other loops); <i>loop P</i> = true / verified; <i>loop R</i>: ground-truth loop pairs closed by a kept
true edge; <i>time</i>: the mode's own description, detection, verification and optimisation.</p>
{angle_table}
<h2>Time per stage (s)</h2>
<table id="stages"><tr><th>mode</th>{''.join(f'<th>{s}</th>' for s in _STAGES)}</tr>{stage_rows}</table>
{chr(10).join(pictures)}
<p>Per-mode run folders (trajectory.tum, mesh.ply, loops.csv, pose_graph.json) are next to this page.</p>
<p id="check"></p>
<script>
// Self-check once everything has loaded: says on the page if a picture did not load.
window.addEventListener("load", function () {{
  var images = document.images, broken = 0;
  for (var k = 0; k < images.length; k++) if (!images[k].complete || images[k].naturalWidth === 0) broken++;
  document.body.dataset.images = (images.length - broken) + "/" + images.length;
  if (broken) document.getElementById("check").textContent = broken + " picture(s) failed to load.";
}});
</script>
</body></html>
"""
    return atomic_write_text(out_dir / "report.html", page)


_STAGES = ("tracking", "description", "detection", "verification", "optimisation", "fusion")


__all__ = ["Comparison", "DEFAULT_MODES", "compare_modes", "format_comparison", "parse_modes", "plot_trajectories",
           "write_report"]

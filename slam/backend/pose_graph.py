"""Keyframe pose graph: odometry chain + uncertain loop edges, robust global optimisation.

Conventions (see :mod:`slam.types`):
- nodes are keyframe poses ``T_world_cam`` (camera-to-world, 4x4 float64);
- our edges ``(i, j, T_ij)`` have ``T_ij = inv(T_world_i) @ T_world_j``: it maps points of
  keyframe j's camera into keyframe i's camera (:class:`~slam.types.LoopEdge`, :class:`OdometryEdge`);
- Open3D's ``PoseGraphEdge(source, target, transformation)`` is satisfied when
  ``T_world_source = T_world_target @ transformation``, i.e. the transformation maps source
  points into the target camera. So our ``(i, j, T_ij)`` becomes ``source = j, target = i,
  transformation = T_ij`` (``test_consistent_graph_has_zero_residual_in_open3d`` checks it with
  Open3D's own residual).
- information matrices are 6x6 in Open3D's order (rotation, translation), as returned by
  ``open3d.pipelines.registration.get_information_matrix_from_point_clouds``: ``[-[p]x | I]^T
  [-[p]x | I]`` summed over the correspondences, so ``information[5, 5]`` is their count.

Robustness (Open3D's line process, Choi et al. 2015): each uncertain (loop) edge carries a weight
``l = (mu / (mu + r))^2`` where ``r = e^T information e`` is the edge's squared residual and
``mu = preference_loop_closure * max_correspondence_distance^2 * mean(information[5, 5])``
over all edges. Open3D optimises twice and drops the uncertain edges with ``l <
edge_prune_threshold`` after each pass. With information from ``n`` correspondences a loop is
pruned (l < 0.25 means r > mu) roughly when it disagrees with the rest of the graph by more than
``sqrt(preference_loop_closure * mean_count / n) * max_correspondence_distance`` metres of
point displacement.

Graduated non-convexity (``graduated_steps``): Open3D computes the line-process weights from the
*initial* residuals, so correct loops that close a large drift start with tiny weights, barely
move the graph and are pruned. Measured on the fr2_desk setting of the tests (100 keyframes,
2 deg / 3 cm odometry noise per step, 0.3-0.6 m ATE, 15 correct + 3 wrong loops, 4 seeds): plain
Open3D left the ATE unchanged in 3 of 4 seeds; with 3 graduated steps the ATE fell to 0.11-0.25 m
in all 4, every wrong loop pruned. The graph is therefore first optimised with the correspondence
distance widened by ``graduated_factor**k`` (k = steps..1, pruning nothing), and finally with
Open3D's two-pass pruning at the configured distance. At small drift both give the same result.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from slam.config import PoseGraphConfig
from slam.io.atomic import atomic_path, atomic_write_text
from slam.types import LoopEdge

log = logging.getLogger(__name__)

_reg = o3d.pipelines.registration

# g2o orders its 6-vector (translation, rotation), Open3D (rotation, translation).
_O3D_TO_G2O = np.array([3, 4, 5, 0, 1, 2])



@dataclass
class OdometryEdge:
    """A certain edge of the keyframe chain, same convention as :class:`~slam.types.LoopEdge`.

    i, j: keyframe indices; T_ij = inv(T_world_i) @ T_world_j (4x4 float64, maps points of
    keyframe j's camera into keyframe i's); information: 6x6 (rotation, translation) order.
    kind: "odometry" (tracked motion) or "segment_link" (across a tracking break: the relative
    pose is only a prediction; its information is scaled by
    ``PoseGraphConfig.segment_link_information`` when the graph is built).
    """

    i: int
    j: int
    T_ij: np.ndarray
    information: np.ndarray
    kind: str = "odometry"

    def __post_init__(self) -> None:
        if self.kind not in ("odometry", "segment_link"):
            raise ValueError(f"OdometryEdge kind must be 'odometry' or 'segment_link', got {self.kind!r}")
        self.T_ij = np.asarray(self.T_ij, dtype=np.float64).reshape(4, 4)
        self.information = np.asarray(self.information, dtype=np.float64).reshape(6, 6)


@dataclass
class PoseGraphResult:
    """The outcome of :func:`optimise_pose_graph`.

    poses: (K, 4, 4) optimised T_world_cam; kept_loops / pruned_loops: (i, j) of the loop edges
    that survived / were pruned, in input order; loop_confidence: final line-process weight per
    kept loop (i, j) (1 = fully trusted); graph: the optimised Open3D graph (pruned loops removed,
    for ``pose_graph.json``); seconds: wall time; optimised: False if Open3D was skipped because
    every edge was already satisfied; rejected_loops: (i, j) -> reason for the loops that
    :func:`optimise_keyframes` kept out of the graph before optimising.
    """

    poses: np.ndarray
    kept_loops: list[tuple[int, int]]
    pruned_loops: list[tuple[int, int]]
    loop_confidence: dict[tuple[int, int], float] = field(default_factory=dict)
    graph: _reg.PoseGraph | None = None
    seconds: float = 0.0
    optimised: bool = True
    rejected_loops: dict[tuple[int, int], str] = field(default_factory=dict)


# -- building ----------------------------------------------------------------------------------


def chain_edges(
    keyframe_poses: np.ndarray,
    information: np.ndarray | Sequence[np.ndarray],
    segments: Sequence[int] | None = None,
) -> list[OdometryEdge]:
    """Edges between consecutive keyframes, from their tracked poses.

    keyframe_poses: (K, 4, 4) T_world_cam; information: one 6x6 matrix for all edges or one per
    edge (K-1); segments: (K,) tracking segment of each keyframe: a step that changes segment
    becomes a ``segment_link`` (its relative pose is the tracker's prediction), else ``odometry``.
    """
    poses = np.asarray(keyframe_poses, dtype=np.float64).reshape(-1, 4, 4)
    n = len(poses)
    infos = np.asarray(information, dtype=np.float64)
    infos = np.broadcast_to(infos, (max(n - 1, 0), 6, 6)) if infos.ndim == 2 else infos.reshape(-1, 6, 6)
    seg = np.zeros(n, int) if segments is None else np.asarray(segments, int)
    edges = []
    for k in range(n - 1):
        T = np.linalg.inv(poses[k]) @ poses[k + 1]
        kind = "segment_link" if seg[k] != seg[k + 1] else "odometry"
        edges.append(OdometryEdge(k, k + 1, T, infos[k].copy(), kind))
    return edges


def build_pose_graph(
    keyframe_poses: np.ndarray,
    odometry_edges: Sequence[OdometryEdge],
    loop_edges: Sequence[LoopEdge],
    config: PoseGraphConfig | None = None,
) -> _reg.PoseGraph:
    """An Open3D pose graph: one node per keyframe (pose T_world_cam), odometry and segment links
    as certain edges, loops as uncertain edges (Open3D may prune them).

    Each edge (i, j, T_ij) becomes ``PoseGraphEdge(source=j, target=i, transformation=T_ij)``.
    Segment links get ``information * config.segment_link_information``. Edges are added in the
    order odometry edges, then loop edges (``optimise_pose_graph`` relies on it only through
    ``uncertain``). Raises ValueError for a keyframe index out of range or a non-finite matrix.
    """
    config = config or PoseGraphConfig()
    poses = np.asarray(keyframe_poses, dtype=np.float64).reshape(-1, 4, 4)
    n = len(poses)
    if not np.all(np.isfinite(poses)):
        raise ValueError("keyframe poses contain non-finite values")
    graph = _reg.PoseGraph()
    for pose in poses:
        graph.nodes.append(_reg.PoseGraphNode(pose))
    for edge in odometry_edges:
        info = edge.information * (config.segment_link_information if edge.kind == "segment_link" else 1.0)
        graph.edges.append(_edge(edge.i, edge.j, edge.T_ij, info, uncertain=False, n=n, what=edge.kind))
    for loop in loop_edges:
        graph.edges.append(_edge(loop.i, loop.j, loop.T_ij, loop.information, uncertain=True, n=n, what="loop"))
    return graph


def _edge(i: int, j: int, T_ij: np.ndarray, info: np.ndarray, uncertain: bool, n: int, what: str) -> _reg.PoseGraphEdge:
    if not (0 <= i < n and 0 <= j < n) or i == j:
        raise ValueError(f"{what} edge ({i}, {j}) does not join two of the {n} keyframes")
    T = np.asarray(T_ij, dtype=np.float64).reshape(4, 4)
    info = np.asarray(info, dtype=np.float64).reshape(6, 6)
    if not (np.all(np.isfinite(T)) and np.all(np.isfinite(info))):
        raise ValueError(f"{what} edge ({i}, {j}) has non-finite values")
    return _reg.PoseGraphEdge(int(j), int(i), T, info, uncertain, 1.0)


def graph_poses(graph: _reg.PoseGraph) -> np.ndarray:
    """(K, 4, 4) node poses (T_world_cam) of an Open3D pose graph."""
    return np.array([np.asarray(node.pose) for node in graph.nodes], dtype=np.float64).reshape(-1, 4, 4)


def edge_residuals(graph: _reg.PoseGraph, poses: np.ndarray | None = None) -> np.ndarray:
    """(E, 6) misalignment of each edge as Open3D defines it, (rotation, translation) order.

    ``linearised(inv(X) @ inv(T_target) @ T_source)``: small-angle rotation vector (rad) and
    translation (m); zero when ``T_source = T_target @ X``.
    """
    poses = graph_poses(graph) if poses is None else np.asarray(poses, dtype=np.float64)
    out = np.zeros((len(graph.edges), 6))
    for k, e in enumerate(graph.edges):
        X = np.asarray(e.transformation)
        M = np.linalg.inv(X) @ np.linalg.inv(poses[e.target_node_id]) @ poses[e.source_node_id]
        out[k] = [(M[2, 1] - M[1, 2]) / 2, (M[0, 2] - M[2, 0]) / 2, (M[1, 0] - M[0, 1]) / 2, *M[:3, 3]]
    return out


# -- optimisation --------------------------------------------------------------------------------


def optimise_pose_graph(graph: _reg.PoseGraph, config: PoseGraphConfig | None = None,
                        shares: dict[tuple[int, int], float] | None = None) -> PoseGraphResult:
    """Optimise ``graph`` (from :func:`build_pose_graph`; not modified) with Open3D's
    Levenberg-Marquardt global optimisation; loop edges whose line-process weight falls below
    ``edge_prune_threshold`` are pruned.

    If every edge is already satisfied (residual below 1e-9) the graph is at its global minimum:
    Open3D is skipped and the input poses are returned exactly (Open3D would still perturb them
    by rounding). ``shares``: per loop ``(i, j)``, the fraction of its information the graph
    holds (:func:`loop_shares`); the residual check judges each loop by its own, undivided
    accuracy. Raises ValueError for a disconnected graph (Open3D would silently do nothing)
    or a reference node out of range.
    """
    config = config or PoseGraphConfig()
    start = time.perf_counter()
    n = len(graph.nodes)
    if config.reference_node >= max(n, 1):
        raise ValueError(f"reference_node {config.reference_node} is not one of the {n} keyframes")
    _check_connected(graph)
    loops = [(k, e) for k, e in enumerate(graph.edges) if e.uncertain]
    pairs = [(int(e.target_node_id), int(e.source_node_id)) for _, e in loops]

    if n == 0 or np.abs(edge_residuals(graph)).max(initial=0.0) < 1e-9:
        result_graph = _copy_graph(graph)
        return PoseGraphResult(
            poses=graph_poses(graph), kept_loops=pairs, pruned_loops=[],
            loop_confidence={p: 1.0 for p in pairs}, graph=result_graph,
            seconds=time.perf_counter() - start, optimised=False,
        )

    work = _copy_graph(graph)
    criteria = _reg.GlobalOptimizationConvergenceCriteria()
    criteria.max_iteration = config.max_iterations
    method = _reg.GlobalOptimizationLevenbergMarquardt()
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        if loops:
            for step in range(config.graduated_steps, 0, -1):
                # A wide kernel and a prune threshold of ~0: nothing is dropped, loops pull.
                option = _reg.GlobalOptimizationOption(
                    max_correspondence_distance=config.max_correspondence_distance * config.graduated_factor**step,
                    edge_prune_threshold=1e-12,
                    preference_loop_closure=config.preference_loop_closure,
                    reference_node=config.reference_node,
                )
                _reg.global_optimization(work, method, criteria, option)
                for e in work.edges:  # restart the line process from the new residuals
                    e.confidence = 1.0
        option = _reg.GlobalOptimizationOption(
            max_correspondence_distance=config.max_correspondence_distance,
            edge_prune_threshold=config.edge_prune_threshold,
            preference_loop_closure=config.preference_loop_closure,
            reference_node=config.reference_node,
        )
        _reg.global_optimization(work, method, criteria, option)
        work = _drop_inconsistent_loops(work, method, criteria, option, config, shares or {})

    kept_idx = _surviving_edges(graph, work)
    kept, pruned, confidence = [], [], {}
    for (k, _), pair in zip(loops, pairs):
        if k in kept_idx:
            kept.append(pair)
            confidence[pair] = float(work.edges[kept_idx[k]].confidence)
        else:
            pruned.append(pair)
    seconds = time.perf_counter() - start
    log.info("pose graph: %d keyframes, %d loops kept, %d pruned, in %.2f s", n, len(kept), len(pruned), seconds)
    return PoseGraphResult(graph_poses(work), kept, pruned, confidence, work, seconds, True)


def optimise_keyframes(
    keyframe_poses: np.ndarray,
    odometry_edges: Sequence[OdometryEdge],
    loop_edges: Sequence[LoopEdge],
    config: PoseGraphConfig | None = None,
) -> PoseGraphResult:
    """The loops that pass :func:`slam.backend.acceptance.accept_loops` (consistency with the
    odometry and with each other, ``config.loop_consistency``), then :func:`build_pose_graph` and
    :func:`optimise_pose_graph` with the same config. The loops that did not pass are in
    ``rejected_loops`` with the reason; when none passes, the graph is the odometry alone and the
    poses are the input poses exactly."""
    from slam.backend.acceptance import OdometryChain, accept_loops, covariance_of

    config = config or PoseGraphConfig()
    loop_edges = list(loop_edges)
    chain = OdometryChain([(e.T_ij, covariance_of(e.information)) for e in odometry_edges])
    acceptance = accept_loops(loop_edges, chain, [covariance_of(e.information) for e in loop_edges], config)
    accepted = [loop_edges[k] for k in acceptance.accepted]
    shares = {}
    if config.loop_share_radius:
        shares = {(e.i, e.j): float(s) for e, s in zip(accepted, loop_shares(accepted, config.loop_share_radius))}
        accepted = [dataclasses.replace(e, information=e.information * shares[(e.i, e.j)]) for e in accepted]
    result = optimise_pose_graph(build_pose_graph(keyframe_poses, odometry_edges, accepted, config), config, shares)
    result.rejected_loops = {(loop_edges[k].i, loop_edges[k].j): reason for k, reason in acceptance.reasons.items()}
    if loop_edges and not accepted:
        log.warning("none of the %d verified loops is consistent with the odometry: the trajectory is the "
                    "tracked one", len(loop_edges))
    return result


def loop_shares(loops: Sequence[LoopEdge], radius: int) -> np.ndarray:
    """Per loop edge, the share of its information it brings into the graph: 1/n, n = the loop
    edges (itself included) whose ends are both within ``radius`` keyframes of its own, in either
    orientation. Edges between the same two places measure the same surfaces with the same
    calibration and colour-depth errors: counting n of them as independent trusts that pair of
    places sqrt(n) times further than any one edge (on the rendered office with an unregistered
    Kinect, 30 edges between one corridor stretch walked out and back were all 6-13 cm off the
    same way). ``radius`` 0: all ones."""
    if not loops or radius <= 0:
        return np.ones(len(loops))
    ends = np.array([sorted((e.i, e.j)) for e in loops], dtype=np.int64)
    near = ((np.abs(ends[:, None, 0] - ends[None, :, 0]) <= radius)
            & (np.abs(ends[:, None, 1] - ends[None, :, 1]) <= radius))
    return 1.0 / near.sum(axis=1)


def _drop_inconsistent_loops(work: _reg.PoseGraph, method, criteria, option, config: PoseGraphConfig,
                             shares: dict[tuple[int, int], float]) -> _reg.PoseGraph:
    """RTAB-Map's check after optimisation (RGBD/OptimizeMaxError): a kept loop whose residual
    against the optimised poses exceeds ``max_loop_residual_m`` / ``max_loop_residual_deg`` and
    (with calibrated information) ``max_loop_residual_sigmas`` of its own standard deviation disagrees
    with the rest of the graph although the line process kept it; a loop trusted loosely that
    the graph rightly did not follow all the way is not one. The worst such loop is removed and
    the graph re-optimised, one at a time (a wrong loop bends its neighbours too), until all
    agree."""
    from slam.backend.acceptance import covariance_of

    while True:
        residuals = edge_residuals(work)
        worst, worst_ratio = -1, 1.0
        for k, e in enumerate(work.edges):
            if not e.uncertain:
                continue
            limit_m, limit_deg = config.max_loop_residual_m, config.max_loop_residual_deg
            if config.information == "calibrated":  # point counts are no standard deviation
                share = shares.get((int(e.target_node_id), int(e.source_node_id)), 1.0)
                cov = covariance_of(np.asarray(e.information) / share)
                sigma_m, sigma_rad = np.sqrt(np.trace(cov[3:, 3:]) / 3), np.sqrt(np.trace(cov[:3, :3]) / 3)
                limit_m = max(limit_m, config.max_loop_residual_sigmas * sigma_m)
                limit_deg = max(limit_deg, np.degrees(config.max_loop_residual_sigmas * sigma_rad))
            metres = float(np.linalg.norm(residuals[k, 3:]))
            degrees = float(np.degrees(np.linalg.norm(residuals[k, :3])))
            ratio = max(metres / limit_m, degrees / limit_deg)
            if ratio > worst_ratio:
                worst, worst_ratio = k, ratio
        if worst < 0:
            return work
        e = work.edges[worst]
        log.info("loop (%d, %d) disagrees with the optimised graph by %.3f m / %.2f deg: removed",
                 e.target_node_id, e.source_node_id, np.linalg.norm(residuals[worst, 3:]),
                 np.degrees(np.linalg.norm(residuals[worst, :3])))
        slimmer = _copy_graph(work)
        del slimmer.edges[worst]
        for edge in slimmer.edges:
            edge.confidence = 1.0
        _reg.global_optimization(slimmer, method, criteria, option)
        work = slimmer


def _copy_graph(graph: _reg.PoseGraph) -> _reg.PoseGraph:
    out = _reg.PoseGraph()
    for node in graph.nodes:
        out.nodes.append(_reg.PoseGraphNode(np.asarray(node.pose).copy()))
    for e in graph.edges:
        out.edges.append(_reg.PoseGraphEdge(
            e.source_node_id, e.target_node_id, np.asarray(e.transformation).copy(),
            np.asarray(e.information).copy(), e.uncertain, e.confidence,
        ))
    return out


def _surviving_edges(before: _reg.PoseGraph, after: _reg.PoseGraph) -> dict[int, int]:
    """Map edge index in ``before`` -> index in ``after``: Open3D only drops edges and keeps the
    order and the transformations of the survivors, so ``after`` is a subsequence of ``before``."""
    survivors, p = {}, 0
    for k, e in enumerate(before.edges):
        if p >= len(after.edges):
            break
        a = after.edges[p]
        if (a.source_node_id, a.target_node_id, a.uncertain) == (e.source_node_id, e.target_node_id, e.uncertain) \
                and np.array_equal(np.asarray(a.transformation), np.asarray(e.transformation)):
            survivors[k] = p
            p += 1
    if p != len(after.edges):
        raise RuntimeError("Open3D returned edges that are not in the input graph")
    return survivors


def _check_connected(graph: _reg.PoseGraph) -> None:
    n = len(graph.nodes)
    if n == 0:
        return
    parent = list(range(n))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for e in graph.edges:
        parent[find(e.source_node_id)] = find(e.target_node_id)
    roots = {find(a) for a in range(n)}
    if len(roots) > 1:
        alone = sorted(a for a in range(n) if find(a) != find(0))
        raise ValueError(
            f"the pose graph is not connected ({len(roots)} parts; keyframes not joined to 0: "
            f"{alone[:10]}{'...' if len(alone) > 10 else ''}); link segments with segment_link edges"
        )


# -- frames --------------------------------------------------------------------------------------


def propagate_to_frames(
    frame_poses: np.ndarray,
    frame_keyframe: np.ndarray,
    keyframe_poses_tracked: np.ndarray,
    keyframe_poses_optimised: np.ndarray,
) -> np.ndarray:
    """Move every frame with its keyframe: ``T_f_new = T_kf_opt @ inv(T_kf_tracked) @ T_f_tracked``.

    frame_poses: (N, 4, 4) tracked T_world_cam; frame_keyframe: (N,) index of the keyframe each
    frame hangs from, -1 for none (the frame keeps its tracked pose); keyframe poses: (K, 4, 4)
    tracked and optimised T_world_cam. Returns (N, 4, 4) float64.
    """
    frames = np.asarray(frame_poses, dtype=np.float64).reshape(-1, 4, 4)
    owner = np.asarray(frame_keyframe, dtype=np.int64).reshape(-1)
    tracked = np.asarray(keyframe_poses_tracked, dtype=np.float64).reshape(-1, 4, 4)
    optimised = np.asarray(keyframe_poses_optimised, dtype=np.float64).reshape(-1, 4, 4)
    if len(owner) != len(frames):
        raise ValueError(f"{len(frames)} frame poses but {len(owner)} keyframe indices")
    if len(tracked) != len(optimised):
        raise ValueError(f"{len(tracked)} tracked keyframe poses but {len(optimised)} optimised")
    if np.any((owner < -1) | (owner >= len(tracked))):
        raise ValueError(f"frame_keyframe must be -1 or 0..{len(tracked) - 1}")
    correction = optimised @ np.linalg.inv(tracked)  # (K, 4, 4): world correction per keyframe
    out = frames.copy()
    has = owner >= 0
    out[has] = correction[owner[has]] @ frames[has]
    return out


# -- files ---------------------------------------------------------------------------------------


def write_pose_graph_json(graph: _reg.PoseGraph, path: Path | str) -> Path:
    """Write ``graph`` in Open3D's JSON format (``o3d.io.read_pose_graph`` reads it), atomically."""
    path = Path(path)
    if path.suffix.lower() != ".json":
        raise ValueError(f"pose graph file must end in .json, got {path.name}")
    with atomic_path(path) as tmp:
        tmp.unlink()  # Open3D 0.20 returns None, not a success flag: check the file it leaves
        o3d.io.write_pose_graph(str(tmp), graph)
        if not tmp.is_file() or tmp.stat().st_size == 0:
            raise OSError(f"Open3D could not write the pose graph to {path}")
    return path


def _information_to_g2o(info: np.ndarray) -> np.ndarray:
    """Open3D (rotation vector, translation) information -> g2o EDGE_SE3:QUAT information.

    g2o's error vector is (translation, quaternion x y z) and a small rotation by angle theta has
    a quaternion vector part of theta / 2, so besides reordering the rotation rows and columns are
    scaled by 2 (the rotation block by 4)."""
    scale = np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0])
    g = np.asarray(info, dtype=np.float64)[np.ix_(_O3D_TO_G2O, _O3D_TO_G2O)]
    return g * scale[:, None] * scale[None, :]


def _information_from_g2o(info: np.ndarray) -> np.ndarray:
    scale = np.array([1.0, 1.0, 1.0, 0.5, 0.5, 0.5])
    g = np.asarray(info, dtype=np.float64) * scale[:, None] * scale[None, :]
    inverse = np.argsort(_O3D_TO_G2O)
    return g[np.ix_(inverse, inverse)]


def _pose_fields(T: np.ndarray) -> str:
    q = Rotation.from_matrix(T[:3, :3]).as_quat()  # x y z w
    if q[3] < 0:
        q = -q
    return " ".join(f"{v:.17g}" for v in (*T[:3, 3], *q))


def format_g2o(poses: np.ndarray, odometry_edges: Sequence[OdometryEdge], loop_edges: Sequence[LoopEdge]) -> str:
    """The g2o text of a pose graph (see :func:`write_g2o`)."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    lines = [f"VERTEX_SE3:QUAT {k} {_pose_fields(T)}" for k, T in enumerate(poses)]
    upper = np.triu_indices(6)
    for edge in [*odometry_edges, *loop_edges]:
        info = _information_to_g2o(edge.information)
        values = " ".join(f"{v:.17g}" for v in info[upper])
        lines.append(f"EDGE_SE3:QUAT {edge.i} {edge.j} {_pose_fields(np.asarray(edge.T_ij))} {values}")
    if len(poses):
        lines.append("FIX 0")
    return "\n".join(lines) + "\n"


def write_g2o(
    poses: np.ndarray, odometry_edges: Sequence[OdometryEdge], loop_edges: Sequence[LoopEdge], path: Path | str
) -> Path:
    """Write a g2o file, atomically: ``VERTEX_SE3:QUAT id x y z qx qy qz qw`` per keyframe
    (T_world_cam), ``EDGE_SE3:QUAT i j x y z qx qy qz qw`` + the 21 upper-triangular entries of the
    6x6 information per edge (odometry and segment links first, then loops), and ``FIX 0``.

    g2o's EDGE_SE3 measurement from i to j is ``inv(T_i) @ T_j``: our T_ij as it is. The
    information is converted from Open3D's (rotation, translation) order to g2o's (translation,
    quaternion vector) order, with the rotation part scaled for the quaternion's half angle (see
    ``_information_to_g2o``); :func:`read_g2o` undoes it. g2o has no edge kinds: segment links are
    written with the information given (before ``segment_link_information`` scaling).
    """
    return atomic_write_text(path, format_g2o(poses, odometry_edges, loop_edges))


@dataclass
class G2oGraph:
    """What :func:`read_g2o` returns: poses (K, 4, 4) T_world_cam by vertex id order, edges
    (i, j, T_ij, information in Open3D's order) in file order, and the fixed vertex ids."""

    poses: np.ndarray
    edges: list[tuple[int, int, np.ndarray, np.ndarray]]
    fixed: list[int]


def read_g2o(path: Path | str) -> G2oGraph:
    """Read a file of VERTEX_SE3:QUAT / EDGE_SE3:QUAT / FIX lines (as :func:`write_g2o` writes).

    Vertex ids must be 0..K-1. Raises ValueError naming the line for anything else.
    """
    vertices: dict[int, np.ndarray] = {}
    edges, fixed = [], []
    upper = np.triu_indices(6)
    for number, raw in enumerate(Path(path).read_text().splitlines(), 1):
        parts = raw.split()
        if not parts or parts[0].startswith("#"):
            continue
        try:
            if parts[0] == "VERTEX_SE3:QUAT" and len(parts) == 9:
                vertices[int(parts[1])] = _pose_from_fields([float(v) for v in parts[2:9]])
            elif parts[0] == "EDGE_SE3:QUAT" and len(parts) == 31:
                T = _pose_from_fields([float(v) for v in parts[3:10]])
                info = np.zeros((6, 6))
                info[upper] = [float(v) for v in parts[10:31]]
                info = info + np.triu(info, 1).T
                edges.append((int(parts[1]), int(parts[2]), T, _information_from_g2o(info)))
            elif parts[0] == "FIX":
                fixed.extend(int(v) for v in parts[1:])
            else:
                raise ValueError("unsupported record")
        except ValueError as exc:
            raise ValueError(f"{path}:{number}: cannot read {parts[0]!r} line ({exc})") from None
    if sorted(vertices) != list(range(len(vertices))):
        raise ValueError(f"{path}: vertex ids must be 0..K-1")
    poses = np.array([vertices[k] for k in range(len(vertices))]).reshape(-1, 4, 4)
    return G2oGraph(poses, edges, fixed)


def _pose_from_fields(values: list[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = values[:3]
    q = np.asarray(values[3:7])
    if np.linalg.norm(q) < 1e-12:
        raise ValueError("zero quaternion")
    T[:3, :3] = Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()
    return T

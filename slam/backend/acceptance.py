"""Which verified loops may enter the pose graph: consistency with the odometry and with each other.

A verified loop edge can still be wrong by a few centimetres and degrees (repeated structure,
colour misregistered from depth, a poor overlap). Where the odometry between its two keyframes
is more accurate than that, the loop makes the trajectory worse, and the robust optimiser
cannot tell: its line process only drops loops that disagree by many centimetres. So, before
optimisation, every loop is tested in the manner of Kimera-RPGO (Rosinol et al. 2020) and PCM
(Mangelson et al., ICRA 2018):

1. odometry consistency: the loop's T_ij against the tracked odometry chain from i to j, as a
   chi-square test of ``e^T (Sigma_chain + Sigma_loop)^-1 e`` with 6 degrees of freedom, where
   ``Sigma_chain`` is the odometry's uncertainty accumulated over the chain and ``Sigma_loop``
   the loop's own;
2. pairwise consistency: two loops (i, j) and (k, l) agree when the cycle loop a, odometry
   j -> l, loop b, odometry k -> i closes within its accumulated uncertainty (the same test);
   the largest set of mutually consistent loops (a maximum clique) is kept.

A loop across a tracking break has no odometry chain to be tested against (the chain's
covariance is unbounded there), so only the pairwise test can reject it.

Conventions: poses T_world_cam; a relative pose T_ij = inv(T_world_i) @ T_world_j; covariances
and information matrices 6x6 in Open3D's order (rotation vector in radians, then translation in
metres) for a perturbation on the right, ``T = T_mean @ exp(xi)``, as Open3D's pose-graph
residual ``inv(X) @ inv(T_target) @ T_source`` is.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from slam.config import PoseGraphConfig

log = logging.getLogger(__name__)

UNBOUNDED = 1e6
"""Variance (rad^2 and m^2) given to a step with no information: a tracking break."""


@dataclass
class AcceptanceResult:
    """accepted: indices of the loops that passed (input order); reasons[k]: why loop k did not
    (absent when accepted); odometry_d2[k]: its squared Mahalanobis distance to the odometry
    chain (None across a tracking break); threshold: the chi-square bound used."""

    accepted: list[int]
    reasons: dict[int, str] = field(default_factory=dict)
    odometry_d2: dict[int, float | None] = field(default_factory=dict)
    threshold: float = 0.0


def adjoint(T: np.ndarray) -> np.ndarray:
    """6x6 adjoint of T (4x4) for (rotation, translation) twists: Ad(T) xi = log(T exp(xi) T^-1)."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.zeros((6, 6))
    out[:3, :3] = R
    out[3:, 3:] = R
    out[3:, :3] = _skew(t) @ R
    return out


def log_se3_approx(T: np.ndarray) -> np.ndarray:
    """(rotation vector, translation) of T: the residual vector of a small misalignment."""
    return np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]])


def step_covariance(T_ij: np.ndarray, information: np.ndarray, config: PoseGraphConfig) -> np.ndarray:
    """The covariance of one tracked keyframe step: the tracker's information keeps its shape
    (weak directions stay weak), scaled so that its best-constrained direction is no more certain
    than the odometry model allows: sigma_t = odometry_sigma_m + odometry_sigma_per_m * distance,
    sigma_r = odometry_sigma_deg + odometry_sigma_per_deg * angle. A step with no information (a
    tracking break) gets an unbounded covariance."""
    distance = float(np.linalg.norm(T_ij[:3, 3]))
    angle = float(np.degrees(np.linalg.norm(Rotation.from_matrix(T_ij[:3, :3]).as_rotvec())))
    sigma_t = config.odometry_sigma_m + config.odometry_sigma_per_m * distance
    sigma_r = np.radians(config.odometry_sigma_deg + config.odometry_sigma_per_deg * angle)
    return capped_covariance(information, sigma_r, sigma_t)


def capped_covariance(information: np.ndarray, sigma_rotation: float, sigma_translation: float) -> np.ndarray:
    """inv(s * information) with the scale s chosen so that no direction is more certain than
    sigma_rotation (rad) and sigma_translation (m); a diagonal covariance of those sigmas when the
    information is missing or degenerate in every direction."""
    info = np.asarray(information, dtype=np.float64)
    if not np.all(np.isfinite(info)) or np.abs(info).max(initial=0.0) == 0.0:
        return covariance_of(info)
    top_r = np.linalg.eigvalsh(info[:3, :3])[-1]
    top_t = np.linalg.eigvalsh(info[3:, 3:])[-1]
    if top_r <= 0 or top_t <= 0:
        return np.diag([sigma_rotation**2] * 3 + [sigma_translation**2] * 3)
    return covariance_of(info * min(1.0 / (sigma_rotation**2 * top_r), 1.0 / (sigma_translation**2 * top_t)))


def covariance_of(information: np.ndarray) -> np.ndarray:
    """The covariance of an edge from its 6x6 information: unbounded where the information is
    zero (a link across a tracking break), the inverse otherwise (regularised in directions it
    does not constrain)."""
    info = np.asarray(information, dtype=np.float64)
    if not np.all(np.isfinite(info)) or np.abs(info).max(initial=0.0) == 0.0:
        return np.eye(6) * UNBOUNDED
    # A direction the information does not constrain at all is bounded, not infinite.
    cov = np.linalg.inv(info + np.eye(6) / UNBOUNDED)
    return 0.5 * (cov + cov.T)


def information_of(covariance: np.ndarray) -> np.ndarray:
    """The information matrix (inverse covariance, symmetrised) of a 6x6 covariance."""
    info = np.linalg.inv(covariance)
    return 0.5 * (info + info.T)


def compose(factors: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """The product T_1 @ ... @ T_n of independent uncertain poses (T_k, Sigma_k), each with a
    right perturbation, and its first-order covariance for a right perturbation of the product:
    ``sum_k Ad(B_k^-1) Sigma_k Ad(B_k^-1)^T`` with ``B_k = T_{k+1} @ ... @ T_n``."""
    T_total = np.eye(4)
    cov = np.zeros((6, 6))
    for T, sigma in reversed(factors):  # B grows from the right end
        A = adjoint(np.linalg.inv(T_total))
        cov += A @ sigma @ A.T
        T_total = T @ T_total
    return T_total, cov


def inverse(T: np.ndarray, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, Sigma) inverted: (T exp(xi))^-1 = T^-1 exp(-Ad(T) xi)."""
    A = adjoint(T)
    return np.linalg.inv(T), A @ sigma @ A.T


class OdometryChain:
    """The tracked keyframe chain as uncertain steps, for relative poses between any two keyframes.

    steps[k] = (T_k,k+1, Sigma_k) for k = 0..K-2. Relative poses are built by one pass along the
    chain from the earlier keyframe, ``T_s,t+1 = T_s,t @ T_t`` and ``Sigma_s,t+1 = Ad(T_t^-1)
    Sigma_s,t Ad(T_t^-1)^T + Sigma_t`` (the same sum as :func:`compose`), and remembered:
    :meth:`prepare` fills them for many pairs with one pass per earlier keyframe, so the
    pairwise test of n loops costs O(n K) steps instead of O(n^2 K).
    """

    def __init__(self, steps: Sequence[tuple[np.ndarray, np.ndarray]]) -> None:
        self.steps = list(steps)
        self._known: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._inverse_adjoints: list[np.ndarray] | None = None

    def between(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        """T_ij and its covariance from the odometry alone (i > j gives the inverse chain)."""
        if i == j:
            return np.eye(4), np.zeros((6, 6))
        if i > j:
            return inverse(*self.between(j, i))
        if (i, j) not in self._known:
            self._walk(i, {j})
        return self._known[(i, j)]

    def prepare(self, pairs) -> None:
        """Compute and remember ``between`` for every (i, j) of ``pairs`` (either order)."""
        targets: dict[int, set[int]] = {}
        for i, j in pairs:
            a, b = (i, j) if i < j else (j, i)
            if a != b and (a, b) not in self._known:
                targets.setdefault(a, set()).add(b)
        for start, ends in targets.items():
            self._walk(start, ends)

    def _walk(self, start: int, ends: set[int]) -> None:
        """Remember (T, Sigma) from ``start`` to every keyframe of ``ends`` (all later)."""
        if self._inverse_adjoints is None:
            self._inverse_adjoints = [adjoint(np.linalg.inv(T)) for T, _ in self.steps]
        T, S = np.eye(4), np.zeros((6, 6))
        for k in range(start, max(ends)):
            A = self._inverse_adjoints[k]
            S = A @ S @ A.T + self.steps[k][1]
            T = T @ self.steps[k][0]   # both new arrays each step: safe to keep
            if k + 1 in ends:
                T.flags.writeable = S.flags.writeable = False  # remembered: shared by every caller
                self._known[(start, k + 1)] = (T, S)


def mahalanobis2(T_expected: np.ndarray, T_measured: np.ndarray, covariance: np.ndarray) -> float:
    """Squared Mahalanobis distance of ``inv(T_expected) @ T_measured`` from the identity."""
    e = log_se3_approx(np.linalg.inv(T_expected) @ T_measured)
    return float(e @ np.linalg.solve(covariance, e))


def accept_loops(loops: Sequence, chain: OdometryChain, loop_covariances: Sequence[np.ndarray],
                 config: PoseGraphConfig) -> AcceptanceResult:
    """The loops (objects with i, j, T_ij) that pass the consistency tests of the module docstring.

    loop_covariances[k]: the 6x6 covariance of loop k. config.loop_consistency: "none" (all pass),
    "odometry" (test 1), "pcm" (tests 1 and 2); config.consistency_confidence sets the chi-square
    bound (6 degrees of freedom).
    """
    n = len(loops)
    threshold = float(chi2.ppf(config.consistency_confidence, 6))
    result = AcceptanceResult(accepted=list(range(n)), threshold=threshold)
    if config.loop_consistency == "none" or n == 0:
        return result
    chain.prepare([(loop.i, loop.j) for loop in loops])
    survivors = []
    for k, loop in enumerate(loops):
        T_odo, cov_odo = chain.between(loop.i, loop.j)
        if np.max(np.diag(cov_odo)) >= UNBOUNDED / 10:
            result.odometry_d2[k] = None  # across a tracking break: nothing to compare with
            survivors.append(k)
            continue
        d2 = mahalanobis2(T_odo, loop.T_ij, cov_odo + loop_covariances[k])
        result.odometry_d2[k] = d2
        if d2 <= threshold:
            survivors.append(k)
        else:
            result.reasons[k] = f"inconsistent with odometry: chi2 {d2:.1f} > {threshold:.1f}"
    if config.loop_consistency == "pcm" and len(survivors) > 1:
        clique = _largest_consistent_set(loops, survivors, chain, loop_covariances, threshold)
        for k in survivors:
            if k not in clique:
                result.reasons[k] = "inconsistent with the other loops (not in the largest consistent set)"
        survivors = [k for k in survivors if k in clique]
    result.accepted = survivors
    log.info("loop acceptance (%s, chi2 <= %.1f): %d of %d loops consistent", config.loop_consistency,
             threshold, len(survivors), n)
    return result


def pair_consistent(a, b, cov_a: np.ndarray, cov_b: np.ndarray, chain: OdometryChain, threshold: float) -> bool:
    """Whether loops a = (i, j) and b = (k, l) agree: T_ij measured by a against the path
    i -> k (odometry), k -> l (loop b), l -> j (odometry)."""
    T_ik, S_ik = chain.between(a.i, b.i)
    T_lj, S_lj = chain.between(b.j, a.j)
    T_pred, S_pred = compose([(T_ik, S_ik), (np.asarray(b.T_ij), cov_b), (T_lj, S_lj)])
    return mahalanobis2(T_pred, np.asarray(a.T_ij), S_pred + cov_a) <= threshold


def _largest_consistent_set(loops, candidates: list[int], chain: OdometryChain, covariances, threshold: float) -> set[int]:
    import networkx as nx

    graph = nx.Graph()
    graph.add_nodes_from(candidates)
    chain.prepare([pair for x, a in enumerate(candidates) for b in candidates[x + 1:]
                   for pair in ((loops[a].i, loops[b].i), (loops[b].j, loops[a].j))])
    for x, a in enumerate(candidates):
        for b in candidates[x + 1:]:
            if pair_consistent(loops[a], loops[b], covariances[a], covariances[b], chain, threshold):
                graph.add_edge(a, b)
    clique, _ = nx.max_weight_clique(graph, weight=None)
    return set(clique)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])

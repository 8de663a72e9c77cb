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
   the largest set of mutually consistent loops (a maximum clique) is kept. All pairs are tested
   in numpy batches (:func:`pairwise_d2`) and the clique is found exactly as a 0/1 program
   (:func:`largest_compatible_set`, scipy's HiGHS); among equally large sets the earliest-verified
   loops are preferred. (networkx's pure-Python clique search it replaces took 94 s for 300 loops
   over 400 keyframes, this 1.9 s; the rendered apartment walks verify 320-360 loops a mode.)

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
from typing import Any, Callable, Sequence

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
    """6x6 adjoint of T (4x4) for (rotation, translation) twists: Ad(T) xi = log(T exp(xi) T^-1);
    of a stack of poses (..., 4, 4) -> (..., 6, 6)."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    out = np.zeros(T.shape[:-2] + (6, 6))
    out[..., :3, :3] = R
    out[..., 3:, 3:] = R
    out[..., 3:, :3] = _skew(t) @ R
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


def odometry_d2(chain: OdometryChain, loop, loop_covariance: np.ndarray) -> float | None:
    """Test 1's statistic: the squared Mahalanobis distance of a loop (i, j, T_ij) from the
    odometry between its keyframes, under both covariances; None across a tracking break
    (nothing to compare with)."""
    T_odo, cov_odo = chain.between(loop.i, loop.j)
    if np.max(np.diag(cov_odo)) >= UNBOUNDED / 10:
        return None
    return mahalanobis2(T_odo, loop.T_ij, cov_odo + loop_covariance)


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
        d2 = odometry_d2(chain, loop, loop_covariances[k])
        result.odometry_d2[k] = d2
        if d2 is None or d2 <= threshold:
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


def odometry_test(odometry_edges: Sequence, config: PoseGraphConfig) -> Callable[[Any], bool]:
    """Test 1 of :func:`accept_loops` for one loop at a time: a callable telling whether a loop
    (i, j, T_ij, information) agrees with the odometry ``odometry_edges`` (i, j, T_ij,
    information along the keyframe chain). Always true where config.loop_consistency is "none"
    or across a tracking break. Used to keep a verified edge from serving as a link prior
    before the acceptance would refuse it."""
    if config.loop_consistency == "none":
        return lambda loop: True
    chain = OdometryChain([(e.T_ij, covariance_of(e.information)) for e in odometry_edges])
    threshold = float(chi2.ppf(config.consistency_confidence, 6))

    def consistent(loop) -> bool:
        d2 = odometry_d2(chain, loop, covariance_of(loop.information))
        return d2 is None or d2 <= threshold

    return consistent


def _transpose(A: np.ndarray) -> np.ndarray:
    return np.swapaxes(A, -1, -2)


def _chain_between(chain: OdometryChain, starts: np.ndarray, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``chain.between`` for many keyframe pairs at once: (T (N, 4, 4), Sigma (N, 6, 6)), each
    distinct pair walked once (in increasing order; a reversed one is inverted, as ``between`` does)."""
    lo, hi = np.minimum(starts, ends), np.maximum(starts, ends)
    keys, where = np.unique(np.stack([lo, hi], axis=1), axis=0, return_inverse=True)
    where = where.reshape(-1)
    chain.prepare([(int(i), int(j)) for i, j in keys if i != j])
    T = np.empty((len(keys), 4, 4))
    S = np.empty((len(keys), 6, 6))
    for n, (i, j) in enumerate(keys):
        T[n], S[n] = chain.between(int(i), int(j))
    T, S = T[where], S[where]
    flip = np.flatnonzero(starts > ends)
    if len(flip):  # inverse(): (T^-1, Ad(T) Sigma Ad(T)^T)
        A = adjoint(T[flip])
        S[flip] = A @ S[flip] @ _transpose(A)
        T[flip] = np.linalg.inv(T[flip])
    return T, S


def pairwise_d2(loops, chain: OdometryChain, covariances, chunk: int = 20000) -> np.ndarray:
    """(n, n) squared Mahalanobis distances of the pairwise test, in batches: entry [a, b] (a < b)
    tests loop a = (i, j) against the path i -> k (odometry), k -> l (loop b), l -> j (odometry):
    :func:`compose` of the three and :func:`mahalanobis2` of loop a's T_ij against it, per pair, with
    the same arithmetic; the lower triangle mirrors it and the diagonal is 0."""
    n = len(loops)
    d2 = np.zeros((n, n))
    if n < 2:
        return d2
    I = np.array([loop.i for loop in loops])
    J = np.array([loop.j for loop in loops])
    T_loop = np.array([np.asarray(loop.T_ij, dtype=np.float64) for loop in loops])
    C_loop = np.array([np.asarray(c, dtype=np.float64) for c in covariances])
    first, second = np.triu_indices(n, k=1)
    for s in range(0, len(first), chunk):
        a, b = first[s:s + chunk], second[s:s + chunk]
        T_ik, S_ik = _chain_between(chain, I[a], I[b])
        T_lj, S_lj = _chain_between(chain, J[b], J[a])
        # compose([(T_ik, S_ik), (T_b, cov_b), (T_lj, S_lj)]), from the right end as compose() does
        A = adjoint(np.linalg.inv(T_lj))
        T_tail = T_loop[b] @ T_lj
        cov = S_lj + A @ C_loop[b] @ _transpose(A)
        A = adjoint(np.linalg.inv(T_tail))
        cov = cov + A @ S_ik @ _transpose(A)
        T_pred = T_ik @ T_tail
        # mahalanobis2(T_pred, T_a, cov + cov_a)
        E = np.linalg.inv(T_pred) @ T_loop[a]
        e = np.concatenate([Rotation.from_matrix(E[:, :3, :3]).as_rotvec(), E[:, :3, 3]], axis=1)
        solved = np.linalg.solve(cov + C_loop[a], e[:, :, None])[:, :, 0]
        d2[a, b] = np.einsum("ij,ij->i", e, solved)
    return d2 + d2.T


def largest_compatible_set(compatible: np.ndarray, time_limit_s: float = 60.0) -> list[int]:
    """Indices of a largest set of mutually compatible items (a maximum clique of the graph
    ``compatible``, a symmetric boolean matrix), exactly, and of the largest sets the one that
    prefers earlier items (the lowest sum of indices: loops are given in verification order, best
    first). Items compatible with every other are in every maximum clique and are kept outright;
    among the rest, the largest set with no incompatible pair is a maximum independent set of the
    conflict graph, a 0/1 program (x_a + x_b <= 1 for each conflict) solved by scipy's HiGHS
    (``milp``), then again for the tie-break with its size fixed. Deterministic. If HiGHS stops at
    ``time_limit_s`` without proving its set largest, its best set is used, and that is logged."""
    conflict = ~np.asarray(compatible, dtype=bool)
    np.fill_diagonal(conflict, False)
    conflicted = np.flatnonzero(conflict.any(axis=1))
    free = [int(k) for k in np.flatnonzero(~conflict.any(axis=1))]
    if len(conflicted) == 0:
        return free
    from scipy.optimize import Bounds, LinearConstraint, milp
    from scipy.sparse import coo_matrix

    m = len(conflicted)
    a, b = np.nonzero(np.triu(conflict[np.ix_(conflicted, conflicted)], k=1))
    pairs = coo_matrix((np.ones(2 * len(a)), (np.repeat(np.arange(len(a)), 2), np.stack([a, b], axis=1).reshape(-1))),
                       shape=(len(a), m))
    options = {"time_limit": time_limit_s, "mip_rel_gap": 0.0}

    def solve(cost: np.ndarray, constraints: list):
        return milp(c=cost, constraints=constraints, integrality=np.ones(m), bounds=Bounds(0, 1), options=options)

    no_conflict = [LinearConstraint(pairs, -np.inf, 1.0)]
    largest = solve(-np.ones(m), no_conflict)
    if largest.x is None:  # nothing found in the time: keep the loops that conflict with none
        log.warning("loop acceptance: no consistent set among %d conflicting loops found in %.0f s; "
                    "only the %d loops without a conflict are kept", m, time_limit_s, len(free))
        return free
    size = int(round(largest.x.sum()))
    earliest = solve(conflicted.astype(np.float64),
                     [*no_conflict, LinearConstraint(np.ones((1, m)), size, size)])
    best = earliest if earliest.x is not None else largest
    if largest.status != 0 or best.status != 0:
        log.warning("loop acceptance: the largest consistent set among %d conflicting loops was not "
                    "proven within %.0f s (%s); the best set found is used", m, time_limit_s, best.message)
    chosen = [int(conflicted[k]) for k in np.flatnonzero(best.x > 0.5)]
    return sorted(free + chosen)


def _largest_consistent_set(loops, candidates: list[int], chain: OdometryChain, covariances, threshold: float) -> set[int]:
    d2 = pairwise_d2([loops[k] for k in candidates], chain, [covariances[k] for k in candidates])
    return {candidates[k] for k in largest_compatible_set(d2 <= threshold)}


def _skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices of vectors (..., 3) -> (..., 3, 3)."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return out

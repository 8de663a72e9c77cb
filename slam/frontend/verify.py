"""Loop verification: a candidate becomes a LoopEdge only after geometry agrees.

For a candidate (i, j):
1. local features of both keyframes: RootSIFT first — the description stage's own (loop
   detection computes them for every keyframe anyway), else extracted here and cached;
2. mutual ratio-test matching on one BLAS distance matrix (both directions from one product);
3. the matched keypoints of i back-projected with i's depth, and PnP with LO-RANSAC
   (pycolmap ``estimate_and_refine_absolute_pose``; COLMAP puts pixel centres at +0.5, so
   the principal point and the points are both shifted by half a pixel);
4. only where steps 2-3 find too few matches or inliers (a wide baseline: a place seen from
   another direction), the same with affine-invariant keypoints (ASIFT, ``cv2.AffineFeature``
   over SIFT) at ``fallback_scale``, capped at ``fallback_max_features`` spread over the image,
   computed once per keyframe and cached;
5. dense ICP from the PnP pose, projective data association on the keyframe images (Open3D's
   multi-scale RGB-D odometry): hybrid colour + depth (photometric terms guide it where
   point-to-plane alone slides along walls);
6. gates: inlier count and ratio, ICP fitness (fraction of j's depth pixels with a
   correspondence) and RMSE, how far ICP moved the PnP pose, free space (j's surfaces moved
   into i's view must not lie in front of what i sees: :func:`free_space_violation`, which
   lets a small but consistent overlap through, a place seen from the far side) and the
   conditioning of the information matrix (a degenerate view — one wall — is refused);
7. point-to-plane ICP on depth alone from the hybrid result (``refine: depth``, the default),
   kept where the surfaces' normals pin the translation: the edge then measures depth
   geometry, as the odometry does; colour misaligned with depth (two unregistered cameras, or
   depth stamped ~30 ms late as in TUM fr1) only guides the start. The gap between the two
   refinements is the cross-check;
8. the edge's accuracy: the information matrix scaled so that the edge is trusted no further
   than ``edge_sigma_*`` or the cross-check gap, whichever is larger
   (:func:`slam.backend.acceptance.capped_covariance`).

Profiled on tum_fr1_rpy (40 candidates, 30 keyframes at 320x240, one thread): the former
pipeline — ASIFT for every keyframe, FLANN both ways, coloured then point-to-plane ICP on 1 cm
voxel clouds — took 1.3 s a candidate, 85 % of it in the two point-cloud ICPs (0.64 + 0.55 s:
a k-d tree and colour gradients rebuilt for every call, ~30 iterations at 20k points).

Link priors (``link_prior``, the hierarchical mode): a sequence-graph link says two sequences
of keyframes are one place seen twice. Once one pair of a link is verified as above, the link's
other pairs skip steps 1-4: the dense ICP (5) starts from that edge carried to the pair along the
tracked poses (:func:`carried_pose`: a few keyframes of odometry at each end, so the drift
between the two visits cancels), and every gate of 6-8 applies as after PnP; a wrong prior is
refused by them (a prior 25 cm off fails the free-space test), and a carried pose with nothing
within ``icp_max_distance`` is refused rather than searched again wider, as a PnP pose is (that
wider search let a corridor's slide through, session 24). Such a pair costs its ICPs alone
(measured on the rendered office walk: 34 ms against 91 ms a pair from features, features
not counted), so the same budget reaches far more of a link's pairs.
Where the odometry between the keyframes is off by more than the ICP can pull in, and the
geometry is a corridor or a wall, the ICP from the carried pose settles on a slide that passes
the gates (measured on the demo's frames: kf 177 -> 179 tracked 7.9 cm / 2.7 deg off, the
derived edge 17 cm off with an RMSE of 8.6 mm, its seed's 1.7 mm), and as derived edges seed
the next pairs such slides add up along a chain. So a pair from a prior must fit about as
tightly as the pair verified from features at the root of its chain did
(``link_prior_rmse_ratio``, ``link_prior_rmse_slack_m``). A pair whose prior finds no overlap
is not retried from its features: most such pairs do not overlap, and retrying every failed prior
cost a third of the pairs the budget reached on the rendered office walk (benchmarks/README.md,
session 19). A pair whose ICP from the prior converged but fit looser than its root allows is
(``link_prior_retry_fit``): seen from another distance than the root, a true pair fits looser
(session 23: on the office walk 20 pairs retrieval verified from features and kept were refused
so, at 3.5-7.8 mm against a root's 0.7 mm).

The result is a :class:`LoopEdge` with ``T_ij = inv(T_world_i) @ T_world_j`` or a
:class:`Rejection` naming the gate that failed; rejections are counted, never silent.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator, Optional, Sequence, Union

import cv2
import numpy as np
import open3d as o3d
import open3d.core as o3c
import pycolmap

from slam.backend.acceptance import capped_covariance, information_of
from slam.config import VerifyConfig
from slam.frontend.features import extract
from slam.frontend.tracking import (backproject, depth_millimetres, keyframe_information, rotation_angle_deg,
                                    surface_samples)
from slam.types import Keyframe, LoopCandidate, LoopEdge, Rejection

log = logging.getLogger(__name__)


@dataclass
class _Features:
    keypoints: np.ndarray  # (N, 2) pixels at keyframe scale
    descriptors: np.ndarray  # (N, 128) float32, or uint8 where every value is a whole number (SIFT's, ASIFT's)


@dataclass
class _Images:
    """A keyframe's images as the dense ICP takes them, built once."""

    rgbd: o3d.t.geometry.RGBDImage  # colour uint8, depth uint16 millimetres
    valid: int  # depth pixels within (0, depth_max)


@dataclass
class Verifier:
    """Verifies candidates between keyframes; caches features and images per keyframe and the
    outcome of every pair, so modes compared on the same keyframes verify a pair once.

    local_features: optional {keyframe id: (keypoints (N, 2), RootSIFT (N, 128))} computed
    elsewhere on the same keyframe images (the description stage's, see :func:`local_features_of`);
    used for the first stage when ``config.feature`` is rootsift at scale 1.

    feature_seconds[keyframe id] and pair_seconds[(i, j)] record what the work cost when it was
    done (the fallback features are charged to their keyframe when first computed), so
    :meth:`cost` can charge a set of pairs what it would cost without the caches.

    Thread-safe: :meth:`verify_queue` verifies on several threads at once. A keyframe's features
    are computed by one thread while any other that needs them waits, and the time is charged once.
    """

    keyframes: Union[list[Keyframe], dict[int, Keyframe]]  # indexed by a candidate's i and j
    config: VerifyConfig
    local_features: Optional[dict[int, tuple[np.ndarray, np.ndarray]]] = None
    _features: dict[tuple[str, int], _Features] = field(default_factory=dict)
    _images: dict[int, _Images] = field(default_factory=dict)
    _results: dict[tuple[int, int], Union[LoopEdge, Rejection]] = field(default_factory=dict)
    rejections: dict[str, int] = field(default_factory=dict)
    feature_seconds: dict[int, float] = field(default_factory=dict)
    pair_seconds: dict[tuple[int, int], float] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _computing: dict[tuple[str, int], threading.Event] = field(default_factory=dict, repr=False)
    _thread: threading.local = field(default_factory=threading.local, repr=False)  # .feature_s: this thread's
    _sharing: int = 1  # threads verifying at once, which share the wall clock
    background: Any = None  # a KeyframeFeatures whose fallback_results() are taken at the first verify_queue
    _precomputed: dict[int, tuple[np.ndarray, np.ndarray, float]] = field(default_factory=dict, repr=False)
    prior_ok: Optional[Callable[[LoopEdge], bool]] = None  # which verified edges may serve as link priors (None: all)

    def _may_seed(self, edge: LoopEdge) -> bool:
        """Whether ``edge`` may give its link's other pairs their pose: it passes ``prior_ok``, and a
        pair from features fits within ``link_prior_max_root_rmse_m`` (a pair from a prior passed its
        root's fit already)."""
        limit = self.config.link_prior_max_root_rmse_m
        tight = limit is None or "prior" in edge.stats or edge.stats.get("rmse", np.inf) <= limit
        return tight and (self.prior_ok is None or self.prior_ok(edge))

    def verify(self, candidate: LoopCandidate, prior: Optional[LoopEdge] = None) -> Union[LoopEdge, Rejection]:
        """LoopEdge (T_ij, information) for a candidate that passes every gate, else Rejection.

        With ``prior`` (a verified edge between the same two places: the candidate's
        sequence-graph link) the appearance stages are skipped: the dense ICP starts from the
        prior's pose carried to (i, j) along the tracked keyframe poses (:func:`carried_pose`),
        and every geometric gate applies as after PnP. The outcome is cached per (pair, prior)
        and its stats name the prior; no features are computed or charged, unless the ICP from
        the prior converged but fit too loosely and ``link_prior_retry_fit`` verifies the pair
        again from its features (:meth:`_retried`)."""
        i, j = candidate.i, candidate.j
        key = pair_key(i, j, prior)
        result = self._results.get(key)
        if result is None:
            if prior is None:
                self.features(self.keyframes[i])
                self.features(self.keyframes[j])
            in_features = getattr(self._thread, "feature_s", 0.0)
            start = time.perf_counter()
            if prior is None:
                result = self._verify(self.keyframes[i], self.keyframes[j], candidate.score)
            else:
                result = self._register(self.keyframes[i], self.keyframes[j],
                                        carried_pose(prior, self.keyframes, i, j),
                                        # the fit of the pair from features its chain started at
                                        {"prior": [prior.i, prior.j],
                                         "prior_rmse": prior.stats.get("prior_rmse", prior.stats.get("rmse"))},
                                        candidate.score)
            # fallback features computed (or waited for) inside are charged to their keyframes
            elapsed = time.perf_counter() - start - (getattr(self._thread, "feature_s", 0.0) - in_features)
            seconds = elapsed / self._sharing
            with self._lock:
                self.pair_seconds[key] = seconds
                self._results[key] = result
        elif isinstance(result, LoopEdge):
            result = dataclasses.replace(result, score=candidate.score)
        if isinstance(result, Rejection):
            gate = result.reason.split(":")[0]
            with self._lock:
                self.rejections[gate] = self.rejections.get(gate, 0) + 1
            if prior is not None and result.stats.get("prior_fit_failed") and self.config.link_prior_retry_fit:
                return self._retried(candidate, prior)
        return result

    def _retried(self, candidate: LoopCandidate, prior: LoopEdge) -> Union[LoopEdge, Rejection]:
        """A pair whose ICP from its link prior's pose converged but fit looser than the prior's
        root allows, verified again from its own features (cached under (i, j), as any pair from
        features): where a link's pairs see the place from other distances than its root, their
        true fit is looser (measured on the rendered office walk: 20 pairs that retrieval verified
        and kept, from features, refused at 3.5-7.8 mm against a root's 0.7 mm). The result names
        the prior (``retried_after_prior``), so both attempts are charged to the budget."""
        retry = self.verify(candidate, None)
        stats = {**(retry.stats or {}), "retried_after_prior": [prior.i, prior.j]}
        return dataclasses.replace(retry, stats=stats)

    def verify_queue(self, queue: Sequence[LoopCandidate], budget_s: float = 0.0, workers: int = 1,
                     on_done: Optional[Callable[[], None]] = None, link_prior: Optional[bool] = None
                     ) -> list[tuple[LoopCandidate, Union[LoopEdge, Rejection]]]:
        """Verify ``queue`` in its order on ``workers`` threads until :meth:`cost` of the pairs
        done reaches ``budget_s`` (0: no limit); the ones under way then are finished. Returns
        (candidate, result) for every candidate tried, in queue order, so that the same
        candidates give the same list on any number of workers. ``on_done`` is called after each.

        ``link_prior`` (default ``config.link_prior``): a candidate that names its sequence-graph
        link (``why["sequences"]``, the hierarchical mode) is verified from the pose of an edge
        already verified in the same link (see :meth:`verify`; of those earlier in the queue,
        the nearest in keyframe index, and only edges ``prior_ok`` passes: the pipeline's agree
        with the odometry, as the loop acceptance tests them), else from its features. A
        candidate starts only once every earlier one of its link is done, so its prior is the
        same on any number of workers."""
        self.take_background()
        use_prior = self.config.link_prior if link_prior is None else link_prior
        tried: dict[int, tuple[LoopCandidate, Union[LoopEdge, Rejection]]] = {}
        done: list[tuple] = []
        # link -> its verified edges that may seed, in queue order: a link's candidates run one
        # after another (each waits for the earlier ones), so these are all before the next one
        verified: dict = {}

        def finish(k: int, candidate: LoopCandidate, result) -> None:
            tried[k] = (candidate, result)
            done.extend(result_keys(candidate, result))
            link = link_of(candidate) if use_prior else None
            if link is not None and isinstance(result, LoopEdge) and self._may_seed(result):
                verified.setdefault(link, []).append(result)
            if on_done is not None:
                on_done()

        def spent() -> bool:
            return bool(budget_s) and self.cost(done) >= budget_s

        def prior(candidate: LoopCandidate) -> Optional[LoopEdge]:
            link = link_of(candidate) if use_prior else None
            return nearest_edge(candidate, verified.get(link, ())) if link else None  # ties: the earliest

        if workers <= 1:
            for k, candidate in enumerate(queue):
                if spent():
                    break
                finish(k, candidate, self.verify(candidate, prior(candidate)))
        else:
            self._sharing = workers
            try:
                self._verify_on_threads(list(queue), workers, spent, finish, prior, use_prior)
            finally:
                self._sharing = 1
        return [tried[k] for k in sorted(tried)]

    def _verify_on_threads(self, queue: list[LoopCandidate], workers: int, spent: Callable[[], bool],
                           finish: Callable, prior: Callable, use_prior: bool, lookahead: int = 32) -> None:
        """The queue on ``workers`` threads. With link priors a candidate waits until every
        earlier candidate of its link is done; meanwhile the next ones (up to ``lookahead``
        places ahead) whose links are free start instead."""
        links = [link_of(c) if use_prior else None for c in queue]
        unfinished: dict = {}  # link -> queue positions not yet done
        for k, link in enumerate(links):
            if link is not None:
                unfinished.setdefault(link, []).append(k)
        started: set[int] = set()
        first = 0  # every position before this one has started
        with one_library_thread_each(), ThreadPoolExecutor(workers, thread_name_prefix="verify") as pool:
            running: dict = {}
            while True:
                while len(running) < workers and not spent():
                    while first < len(queue) and first in started:
                        first += 1
                    ready = next((k for k in range(first, min(first + lookahead, len(queue)))
                                  if k not in started and (links[k] is None or unfinished[links[k]][0] == k)), None)
                    if ready is None:
                        break
                    started.add(ready)
                    candidate = queue[ready]
                    running[pool.submit(self.verify, candidate, prior(candidate))] = (ready, candidate)
                if not running:
                    return
                finished, _ = wait(running, return_when=FIRST_COMPLETED)
                for future in sorted(finished, key=lambda f: running[f][0]):
                    k, candidate = running.pop(future)
                    if links[k] is not None:
                        unfinished[links[k]].remove(k)
                    finish(k, candidate, future.result())

    def take_background(self) -> None:
        """Stop the ``background`` worker and keep the fallback features it finished: each is
        used as if computed here and charged what it cost there (its thread's CPU seconds)."""
        if self.background is not None:
            done = self.background.fallback_results()
            self._precomputed.update(done)
            self.background = None
            if done:
                log.info("fallback (%s) features of %d of %d keyframes computed ahead, from idle CPU",
                         self.config.fallback, len(done), len(self.keyframes))

    def cost(self, pairs: list[tuple]) -> float:
        """Seconds verifying ``pairs`` took, counting each keyframe's features once, as if no
        earlier caller had filled the caches (a fair time per loop mode). Work done while
        ``workers`` threads verified at once is charged its thread's time / workers: its share
        of the wall clock. A pair is (i, j), or (i, j, prior i, prior j) where it was verified
        from a link prior (:func:`result_key`), which uses no features."""
        touched = {k for pair in pairs if len(pair) == 2 for k in pair}
        return (sum(self.pair_seconds.get(tuple(p), 0.0) for p in pairs)
                + sum(self.feature_seconds.get(k, 0.0) for k in touched))

    def cost_of(self, tried: Sequence[tuple[LoopCandidate, Union[LoopEdge, Rejection]]]) -> float:
        """:meth:`cost` of what :meth:`verify_queue` returned."""
        return self.cost([key for c, r in tried for key in result_keys(c, r)])

    def release(self) -> None:
        """Drop the per-keyframe features and images (the ASIFT ones are ~1.5 MB a keyframe) and
        the reference to the description's local features, once no more pairs will be verified;
        the outcomes and the times stay, so verified pairs are still answered and charged. A
        later new pair recomputes what it needs from the keyframe images."""
        self._features.clear()
        self._images.clear()
        self.local_features = None
        self.take_background()
        self._precomputed.clear()

    def forget(self, keyframe_id: int) -> None:
        """Drop everything held for one keyframe (one a relocaliser no longer registers against):
        its features, images, and its pairs' outcomes and times."""
        with self._lock:
            for key in [key for key in self._features if key[1] == keyframe_id]:
                del self._features[key]
            self._images.pop(keyframe_id, None)
            for key in [key for key in self._results if keyframe_id in key[:2]]:
                del self._results[key]
                self.pair_seconds.pop(key, None)
            self.feature_seconds.pop(keyframe_id, None)

    # -- steps ----------------------------------------------------------------------------------
    def features(self, keyframe: Keyframe, fallback: bool = False) -> _Features:
        """The keyframe's first-stage features (``config.feature``), or with ``fallback`` its
        ASIFT ones; computed once and cached (their time in feature_seconds)."""
        cfg = self.config
        kind = cfg.fallback if fallback else cfg.feature
        key = (kind, keyframe.id)
        while True:  # one thread computes a keyframe's features; the others wait for them
            with self._lock:
                cached = self._features.get(key)
                if cached is not None:
                    return cached
                busy = self._computing.get(key)
                if busy is None:
                    self._computing[key] = threading.Event()
                    break
            start = time.perf_counter()
            busy.wait()  # not the pair's time: the keyframe is charged for its features
            self._thread.feature_s = getattr(self._thread, "feature_s", 0.0) + time.perf_counter() - start
        cached, seconds = None, None
        start = time.perf_counter()
        try:
            cached, seconds = self._compute_features(keyframe, fallback, kind)
        finally:
            self._thread.feature_s = getattr(self._thread, "feature_s", 0.0) + time.perf_counter() - start
            seconds = (time.perf_counter() - start if seconds is None else seconds) / self._sharing
            with self._lock:
                if cached is not None:
                    self._features[key] = cached
                    self.feature_seconds[keyframe.id] = self.feature_seconds.get(keyframe.id, 0.0) + seconds
                self._computing.pop(key).set()
        return cached

    def _compute_features(self, keyframe: Keyframe, fallback: bool, kind: str) -> tuple[_Features, Optional[float]]:
        """The features and, for ones computed ahead by the background worker, the seconds
        they cost there (None: the time taken here)."""
        cfg = self.config
        given = self.local_features.get(keyframe.id) if self.local_features else None
        done = self._precomputed.pop(keyframe.id, None) if fallback else None
        seconds = None
        if done is not None:
            uv, desc, seconds = done
        elif not fallback and given is not None and kind == "rootsift" and cfg.feature_scale == 1.0:
            uv, desc = given
        elif fallback:
            uv, desc = fallback_features(keyframe.rgb, cfg)
        else:
            uv, desc = extract(keyframe.rgb, kind=kind, max_features=cfg.max_features, scale=cfg.feature_scale,
                               max_tilt=cfg.fallback_max_tilt, rotate_step=cfg.fallback_rotate_step)
        return _Features(np.asarray(uv, np.float64).reshape(-1, 2), compact(desc).reshape(-1, 128)), seconds

    def _pnp(self, kf_i: Keyframe, kf_j: Keyframe, fallback: bool) -> Union[tuple[np.ndarray, dict], Rejection]:
        """PnP from the matched features of one stage: (T_ij, stats) or the Rejection."""
        cfg = self.config
        fi, fj = self.features(kf_i, fallback), self.features(kf_j, fallback)
        pairs = match_descriptors(fi.descriptors, fj.descriptors, cfg.ratio_test)
        stats: dict = {"matches": len(pairs), "features": cfg.fallback if fallback else cfg.feature}
        if len(pairs) < cfg.min_inliers:
            return Rejection(kf_i.id, kf_j.id, f"matches: {len(pairs)} < {cfg.min_inliers}", stats)
        points3d, used = backproject(fi.keypoints[pairs[:, 0]], kf_i.depth, kf_i.intrinsics)
        points2d = fj.keypoints[pairs[used, 1]]
        if len(points3d) < cfg.min_inliers:
            return Rejection(kf_i.id, kf_j.id, f"matches with depth: {len(points3d)} < {cfg.min_inliers}", stats)
        pnp = solve_pnp(points2d, points3d, kf_j, cfg)
        if pnp is None:
            return Rejection(kf_i.id, kf_j.id, "pnp: no pose found", stats)
        T_j_i, inliers = pnp
        stats.update(inliers=inliers, inlier_ratio=inliers / len(points3d))
        if inliers < cfg.min_inliers or inliers / len(points3d) < cfg.min_inlier_ratio:
            return Rejection(kf_i.id, kf_j.id, f"inliers: {inliers} ({inliers / len(points3d):.0%})", stats)
        return np.linalg.inv(T_j_i), stats

    def _verify(self, kf_i: Keyframe, kf_j: Keyframe, score: float) -> Union[LoopEdge, Rejection]:
        cfg = self.config
        found = self._pnp(kf_i, kf_j, fallback=False)
        if isinstance(found, Rejection) and cfg.fallback not in ("none", cfg.feature):
            first = found
            found = self._pnp(kf_i, kf_j, fallback=True)
            if isinstance(found, Rejection):
                found.stats["first_stage"] = first.reason
                return found
        if isinstance(found, Rejection):
            return found
        T_ij_pnp, stats = found
        return self._register(kf_i, kf_j, T_ij_pnp, stats, score)

    def _register(self, kf_i: Keyframe, kf_j: Keyframe, T_ij_pnp: np.ndarray, stats: dict,
                  score: float) -> Union[LoopEdge, Rejection]:
        """Steps 5-8 from an initial pose T_ij (the PnP one, or a link prior's: ``stats["prior"]``):
        dense ICP, the gates, the edge."""
        cfg = self.config
        start = "link prior's" if "prior" in stats else "pnp"
        source, target = self._image(kf_j), self._image(kf_i)
        if source.valid < 100 or target.valid < 100:
            return Rejection(kf_i.id, kf_j.id, "icp: too little depth", stats)
        icp = self._dense_icp(source, target, kf_j, T_ij_pnp, hybrid=True)
        if icp is None:
            # No correspondence within icp_max_distance of the PnP pose: with colour and depth
            # from two unregistered cameras the PnP pose can be a few centimetres off. Depth
            # alone at a wider distance brings it in, then hybrid as usual. Not from a carried
            # pose: nothing near it means no overlap or off odometry, and a wider search from it
            # is how a corridor's slide passed the gates (the demo's one false edge, 10.8 cm off,
            # the only one of 335 pairs from priors that took it).
            wide = None if "prior" in stats else self._dense_icp(source, target, kf_j, T_ij_pnp,
                                                                 hybrid=False, widen=4.0)
            icp = None if wide is None else self._dense_icp(source, target, kf_j, wide[0], hybrid=True)
            if icp is None:
                return Rejection(kf_i.id, kf_j.id, f"icp: no correspondences near the {start} pose", stats)
            stats["icp_fallback"] = True
        T_ij, fitness, rmse = icp
        correction = np.linalg.inv(T_ij_pnp) @ T_ij
        stats.update(fitness=fitness, rmse=rmse, icp_shift_m=float(np.linalg.norm(correction[:3, 3])),
                     icp_turn_deg=rotation_angle_deg(correction[:3, :3]))
        if fitness < cfg.min_fitness:
            return Rejection(kf_i.id, kf_j.id, f"fitness: {fitness:.2f} < {cfg.min_fitness}", stats)
        if rmse > cfg.max_rmse:
            return Rejection(kf_i.id, kf_j.id, f"rmse: {rmse:.3f} > {cfg.max_rmse}", stats)
        seed_rmse = stats.get("prior_rmse")
        if seed_rmse is not None and rmse > cfg.link_prior_rmse_ratio * seed_rmse + cfg.link_prior_rmse_slack_m:
            # the same two places registered from features fit this tightly: a looser fit from a
            # carried pose is a slide (a corridor, a wall) or a pose the ICP did not pull in
            stats["prior_fit_failed"] = True
            return Rejection(kf_i.id, kf_j.id, f"rmse: {rmse:.4f} from the link prior's pose, its root "
                             f"{seed_rmse:.4f} (link_prior_rmse_ratio {cfg.link_prior_rmse_ratio})", stats)
        if stats["icp_shift_m"] > cfg.max_icp_shift or stats["icp_turn_deg"] > cfg.max_icp_turn:
            return Rejection(kf_i.id, kf_j.id, f"icp moved the {start} pose: "
                             f"{stats['icp_shift_m']:.3f} m, {stats['icp_turn_deg']:.1f} deg", stats)
        # Depth alone from the hybrid result: the edge then measures the depth geometry, as the
        # odometry does, and colour misaligned with depth (unregistered cameras, depth stamped
        # late: TUM fr1's depth is ~30 ms older than its colour) only guides the start.
        T_depth = T_ij
        if cfg.cross_check or cfg.refine == "depth":
            depth_only = self._dense_icp(source, target, kf_j, T_ij, hybrid=False)
            T_depth = T_ij if depth_only is None else depth_only[0]
        gap = np.linalg.inv(T_ij) @ T_depth
        stats.update(cross_check_m=float(np.linalg.norm(gap[:3, 3])), cross_check_deg=rotation_angle_deg(gap[:3, :3]))
        if stats["cross_check_m"] > cfg.max_cross_check_m or stats["cross_check_deg"] > cfg.max_cross_check_deg:
            return Rejection(kf_i.id, kf_j.id, "cross-check: hybrid and depth-only ICP disagree by "
                             f"{stats['cross_check_m']:.3f} m, {stats['cross_check_deg']:.1f} deg", stats)
        if cfg.refine == "depth":
            # Point-to-plane slides along a wall or a corridor: there depth alone cannot fix the
            # pose and the hybrid result stands (the gap still widens its covariance).
            stats["plane_conditioning"] = point_to_plane_conditioning(
                kf_j.depth, kf_i.depth, kf_j.intrinsics, T_depth, cfg.icp_max_distance)
            if stats["plane_conditioning"] >= cfg.min_plane_conditioning:
                T_ij = T_depth
        stats["free_space_violation"] = free_space_violation(
            kf_j.depth, kf_i.depth, kf_j.intrinsics, T_ij, cfg.icp_max_distance, cfg.free_space_margin, cfg.depth_max)
        if stats["free_space_violation"] > cfg.max_free_space_violation:
            return Rejection(kf_i.id, kf_j.id, "free space: "
                             f"{stats['free_space_violation']:.0%} of the overlap lies in front of what i sees", stats)
        information = keyframe_information(kf_j, kf_i, T_ij, cfg.icp_max_distance, cfg.depth_max)
        eig = np.linalg.eigvalsh(information)
        conditioning = float(eig[0] / eig[-1]) if eig[-1] > 0 else 0.0
        stats["conditioning"] = conditioning
        if conditioning < cfg.min_conditioning:
            return Rejection(kf_i.id, kf_j.id, f"degenerate: conditioning {conditioning:.1e}", stats)
        sigma_m, sigma_rad = cfg.edge_sigma_m, np.radians(cfg.edge_sigma_deg)
        if cfg.cross_check:  # two refinements that disagree by X are no better than X
            sigma_m = max(sigma_m, stats["cross_check_m"])
            sigma_rad = max(sigma_rad, np.radians(stats["cross_check_deg"]))
        stats.update(sigma_m=sigma_m, sigma_deg=float(np.degrees(sigma_rad)))
        covariance = capped_covariance(information, sigma_rad, sigma_m)
        return LoopEdge(kf_i.id, kf_j.id, T_ij, information_of(covariance), score, stats)

    def _dense_icp(self, source: _Images, target: _Images, kf_source: Keyframe, init: np.ndarray,
                   hybrid: bool, widen: float = 1.0) -> Optional[tuple[np.ndarray, float, float]]:
        """Open3D's multi-scale RGB-D odometry (projective ICP) of ``source`` onto ``target``
        from ``init`` (T_target_source), hybrid or point-to-plane, correspondences up to
        ``widen`` x icp_max_distance: (T, fitness over the source's valid depth pixels, RMSE),
        None when Open3D finds no correspondences."""
        cfg = self.config
        odometry = o3d.t.pipelines.odometry
        method = odometry.Method.Hybrid if hybrid else odometry.Method.PointToPlane
        distance = cfg.icp_max_distance * widen
        levels = cfg.refine_iterations if cfg.refine_iterations and not hybrid else cfg.icp_iterations
        try:
            # Huber at the cut-off, i.e. L2 within it: Open3D warns that it "degenerates to L2",
            # which is the intent, so its warnings are kept off the user's terminal.
            with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
                result = odometry.rgbd_odometry_multi_scale(
                    source.rgbd, target.rgbd, o3c.Tensor(kf_source.intrinsics.matrix, o3c.float64),
                    o3c.Tensor(init), 1000.0, cfg.depth_max,
                    [odometry.OdometryConvergenceCriteria(n) for n in levels],
                    method, odometry.OdometryLossParams(distance, distance, 0.1),
                )
        except RuntimeError as exc:  # a singular system: no correspondences
            log.debug("dense icp failed: %s", str(exc).splitlines()[0][:200])
            return None
        h, w = kf_source.depth.shape
        fitness = float(result.fitness) * h * w / max(source.valid, 1)
        if fitness <= 0:
            return None
        return result.transformation.cpu().numpy(), min(fitness, 1.0), float(result.inlier_rmse)

    def _image(self, keyframe: Keyframe) -> _Images:
        with self._lock:  # a few milliseconds: the other threads may wait
            return self._image_locked(keyframe)

    def _image_locked(self, keyframe: Keyframe) -> _Images:
        cached = self._images.get(keyframe.id)
        if cached is None:
            depth = np.where(keyframe.depth < self.config.depth_max, keyframe.depth, 0.0)
            rgbd = o3d.t.geometry.RGBDImage(
                o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(keyframe.rgb))),
                o3d.t.geometry.Image(o3c.Tensor(depth_millimetres(depth))),
            )
            cached = _Images(rgbd, int(np.count_nonzero(depth > 0)))
            self._images[keyframe.id] = cached
        return cached


def link_of(candidate: LoopCandidate) -> Optional[tuple]:
    """The sequence-graph link a hierarchical candidate came from (``why["sequences"]``), else None."""
    link = (candidate.why or {}).get("sequences")
    return None if link is None else tuple(link)


def pair_key(i: int, j: int, prior: Optional[LoopEdge]) -> tuple:
    """The key a pair's outcome and seconds are kept under: (i, j), or (i, j, prior i, prior j)."""
    return (i, j) if prior is None else (i, j, prior.i, prior.j)


def result_key(candidate: LoopCandidate, result: Union[LoopEdge, Rejection]) -> tuple:
    """:func:`pair_key` of a verified candidate, from its result's stats."""
    prior = (result.stats or {}).get("prior")
    return (candidate.i, candidate.j) if prior is None else (candidate.i, candidate.j, *prior)


def result_keys(candidate: LoopCandidate, result: Union[LoopEdge, Rejection]) -> list[tuple]:
    """The keys of the work a verified candidate took: its :func:`result_key`, and for a pair
    retried from its features after its link prior's fit failed, that first attempt's too."""
    keys = [result_key(candidate, result)]
    retried = (result.stats or {}).get("retried_after_prior")
    if retried is not None:
        keys.append((candidate.i, candidate.j, *retried))
    return keys


def nearest_edge(candidate: LoopCandidate, edges: Sequence[LoopEdge]) -> Optional[LoopEdge]:
    """Of ``edges``, the one nearest the candidate in keyframe index (|di| + |dj|; the first of equals)."""
    return min(edges, key=lambda e: abs(e.i - candidate.i) + abs(e.j - candidate.j), default=None)


def carried_pose(prior: LoopEdge, keyframes: Sequence[Keyframe], i: int, j: int) -> np.ndarray:
    """T_ij of keyframes i, j from a verified edge between two others of the same two places:
    ``inv(P_i) P_a T_ab inv(P_b) P_j`` with the tracked poses P, i.e. the edge carried along the
    odometry from a to i and from b to j (a few keyframes within one sequence each)."""
    pose = [keyframes[k].pose for k in (i, prior.i, prior.j, j)]  # keyframe ids are list positions
    return np.linalg.inv(pose[0]) @ pose[1] @ prior.T_ij @ np.linalg.inv(pose[2]) @ pose[3]


def fallback_features(rgb: np.ndarray, config: VerifyConfig) -> tuple[np.ndarray, np.ndarray]:
    """The fallback stage's features of a keyframe image (``config.fallback``, ASIFT): keypoints
    and descriptors as :func:`compact` keeps them."""
    uv, desc = extract(rgb, kind=config.fallback, max_features=config.fallback_max_features,
                       scale=config.fallback_scale, spread=True, max_tilt=config.fallback_max_tilt,
                       rotate_step=config.fallback_rotate_step)
    return uv, compact(desc)


def fallback_extractor(config: VerifyConfig) -> Optional[Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]]:
    """:func:`fallback_features` with ``config``, to run ahead of verification
    (:class:`slam.frontend.descriptors.KeyframeFeatures`); None where the config has no fallback."""
    if config.fallback in ("none", config.feature):
        return None
    return functools.partial(fallback_features, config=config)


def compact(descriptors: np.ndarray) -> np.ndarray:
    """Descriptors as uint8 where that holds them exactly (OpenCV's SIFT values are whole numbers
    up to 255: a quarter of float32's memory, 0.4 instead of 1.5 MB for 3000 ASIFT features;
    the matcher converts them per pair), else as float32 (RootSIFT)."""
    desc = np.asarray(descriptors, np.float32)
    small = desc.astype(np.uint8)
    return small if np.array_equal(small, desc) else desc


@contextmanager
def one_library_thread_each() -> Iterator[None]:
    """While candidates are verified on several threads: OpenCV and BLAS on one thread each
    (their own thread pools would only contend with the other verifiers: ASIFT on two OpenCV
    threads saved 2 % of a serial verification), and Open3D's log held at errors for the whole
    time, because each ICP's ``VerbosityContextManager`` sets and restores one global level,
    which threads entering and leaving it out of turn would leave changed."""
    from threadpoolctl import threadpool_limits

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with threadpool_limits(limits=1, user_api="blas"), \
                o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            yield
    finally:
        cv2.setNumThreads(threads)


def local_features_of(descriptors: Any) -> Optional[dict[int, tuple[np.ndarray, np.ndarray]]]:
    """{keyframe id: (keypoints, RootSIFT)} of a KeyframeDescriptors (None passes through)."""
    if descriptors is None or descriptors.keyframe_ids is None:
        return None
    return {int(k): (uv, desc) for k, uv, desc in
            zip(descriptors.keyframe_ids, descriptors.keypoints, descriptors.local_descriptors)}


def point_to_plane_conditioning(source_depth: np.ndarray, target_depth: np.ndarray, intrinsics,
                                T: np.ndarray, max_distance: float) -> float:
    """How well point-to-plane ICP pins the translation of the ``source`` depth image (metres)
    moved by T (T_target_source, 4x4) onto ``target``'s, both seen through ``intrinsics``:
    smallest / largest eigenvalue of ``sum n n^T`` over the source's surface samples that land
    within ``max_distance`` (m) of the target's depth along the ray. Near 0 on one plane (a
    wall: the pose slides along it), larger where the normals span all three directions;
    0 with fewer than 10 such samples."""
    # oblique surfaces (a floor, a side wall) change depth fast: allow 15 cm over the 8 pixels
    points, normals = surface_samples(source_depth, intrinsics, max_jump=0.15)
    if len(points) == 0:
        return 0.0
    points = points @ T[:3, :3].T + T[:3, 3]
    normals = normals @ T[:3, :3].T
    u, v, inside = _pixels(points, intrinsics, target_depth.shape)
    found = np.zeros(len(points), bool)
    d = target_depth[v[inside], u[inside]]
    found[inside] = (d > 0) & (np.abs(d - points[inside, 2]) < max_distance)
    if found.sum() < 10:
        return 0.0
    n = normals[found]
    eig = np.linalg.eigvalsh(n.T @ n)
    return float(eig[0] / eig[-1]) if eig[-1] > 0 else 0.0


def _pixels(points: np.ndarray, intrinsics, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest pixel (u, v) of camera-frame points (N, 3) seen through ``intrinsics``, and which
    of them lie in front of the camera and inside an image of ``shape`` (u, v are -1 elsewhere)."""
    k = intrinsics
    z = points[:, 2]
    front = z > 1e-6
    u = np.full(len(z), -1, np.int64)
    v = np.full(len(z), -1, np.int64)
    u[front] = np.round(points[front, 0] * k.fx / z[front] + k.cx)
    v[front] = np.round(points[front, 1] * k.fy / z[front] + k.cy)
    h, w = shape
    return u, v, front & (u >= 0) & (u < w) & (v >= 0) & (v < h)


def free_space_violation(source_depth: np.ndarray, target_depth: np.ndarray, intrinsics, T: np.ndarray,
                         consistent_m: float, margin_m: float, depth_max: float, step: int = 2) -> float:
    """How much of what two depth images agree on the ``source`` one contradicts, moved by T
    (T_target_source, 4x4; both images in metres, 0 = none, seen through ``intrinsics``).

    Every ``step``-th pixel of the source is moved into the target's camera. Where it lands on
    target depth it is *consistent* (within ``consistent_m`` of it along the ray), hidden behind
    it (no evidence either way), or a *violation*: more than ``margin_m`` in front of the
    nearest surface the target sees within a pixel (3x3 minimum, so that oblique surfaces and
    depth edges do not count), i.e. where the target's camera looks through empty space. A
    correct pose has few violations however small the overlap (a place seen from the far side
    shares 15-20 % of its pixels); a wrong one that ICP has pulled onto some surface has many.
    Returns violations / (violations + consistent), 1.0 where no pixel is known to either."""
    rows, cols = np.mgrid[0:source_depth.shape[0]:step, 0:source_depth.shape[1]:step]
    points, _ = backproject(np.stack([cols.ravel(), rows.ravel()], axis=1),
                            np.where(source_depth < depth_max, source_depth, 0.0), intrinsics)
    points = points @ T[:3, :3].T + T[:3, 3]
    u, v, inside = _pixels(points, intrinsics, target_depth.shape)
    u, v, zt = u[inside], v[inside], points[inside, 2]
    seen = target_depth[v, u]
    known = (seen > 0) & (seen < depth_max)
    nearest = np.where((target_depth > 0) & (target_depth < depth_max), target_depth, np.inf).astype(np.float32)
    nearest = cv2.erode(nearest, np.ones((3, 3), np.uint8))[v, u]
    consistent = int(np.count_nonzero(known & (np.abs(zt - seen) < consistent_m)))
    violations = int(np.count_nonzero(known & (zt < nearest - margin_m)))
    return violations / (violations + consistent) if violations + consistent else 1.0


def match_descriptors(a: np.ndarray, b: np.ndarray, ratio: float) -> np.ndarray:
    """(M, 2) index pairs (into a, into b) that pass Lowe's ratio test both ways (mutual):
    both nearest neighbours of every row from one distance matrix (one BLAS product; exact,
    unlike FLANN's approximate search), and of the columns only those some row chose: a pair is
    mutual only if its column's own test picks that row, so no other column's result is used.
    Those columns are copied out contiguous first (numpy reduces down the columns of a C-ordered
    matrix with a stride: the column pass over all of a 3000x3000 ASIFT matrix was half the time
    of a verification). Ties go to the lower index, as numpy's argmin gives them."""
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2), dtype=int)
    a = np.asarray(a, np.float32)
    b = np.asarray(b, np.float32)
    d2 = a @ b.T  # squared distances, in place: |a|^2 + |b|^2 - 2 a.b
    d2 *= -2.0
    d2 += (a * a).sum(1)[:, None]
    d2 += (b * b).sum(1)[None, :]
    r2 = ratio * ratio

    def nearest(d: np.ndarray) -> np.ndarray:  # each row's nearest column if its ratio test passes, else -1
        best = np.argmin(d, axis=1)
        index = (np.arange(len(best)), best)
        first = d[index].copy()
        d[index] = np.inf
        second = d.min(axis=1)
        d[index] = first
        return np.where(np.maximum(first, 0.0) < r2 * np.maximum(second, 0.0), best, -1)

    ab = nearest(d2)
    rows = np.flatnonzero(ab >= 0)
    if len(rows) == 0:
        return np.zeros((0, 2), dtype=int)
    columns = np.unique(ab[rows])
    ba = np.full(d2.shape[1], -1, dtype=np.intp)
    ba[columns] = nearest(np.ascontiguousarray(d2[:, columns].T))
    mutual = ba[ab[rows]] == rows
    return np.stack([rows[mutual], ab[rows[mutual]]], axis=1).astype(int).reshape(-1, 2)


def solve_pnp(points2d: np.ndarray, points3d: np.ndarray, keyframe: Keyframe,
              config: VerifyConfig) -> Optional[tuple[np.ndarray, int]]:
    """T_cam_points (4x4) and inlier count from 2-D pixels (OpenCV convention) of ``keyframe``
    and 3-D points, by pycolmap's LO-RANSAC + refinement; None when no pose is found."""
    k = keyframe.intrinsics
    # COLMAP's pixel centres are at +0.5 from OpenCV's: shift the camera and the points alike.
    camera = pycolmap.Camera(model="PINHOLE", width=k.width, height=k.height,
                             params=[k.fx, k.fy, k.cx + 0.5, k.cy + 0.5])
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = config.pnp_reprojection_px
    options.ransac.random_seed = config.seed
    result = pycolmap.estimate_and_refine_absolute_pose(
        np.ascontiguousarray(points2d + 0.5, dtype=np.float64),
        np.ascontiguousarray(points3d, dtype=np.float64), camera, options,
    )
    if result is None:
        return None
    pose = np.eye(4)
    pose[:3, :] = result["cam_from_world"].matrix()
    return pose, int(result["num_inliers"])
